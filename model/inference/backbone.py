"""Colour branch: PSPNet on a dilated ResNet-18, per-pixel features at crop resolution.

ResNet-18 BasicBlocks [2, 2, 2, 2]; layer3 and layer4 run at stride 1 with
dilation 2 and 4, so the output stride is 8. Pyramid pooling over bins
(1, 2, 3, 6), then three x2 bilinear upsampling stages back to full resolution
(method.md). Normalisation is GroupNorm: per instance, so a result never depends
on the other instances in a batch, and stable at batch 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F


@dataclass(frozen=True)
class ColorConfig:
    widths: tuple[int, int, int, int] = (64, 128, 256, 512)  # ResNet-18 stages
    psp_channels: int = 512  # per pyramid bin
    psp_out: int = 1024
    decoder: tuple[int, int, int] = (256, 64, 64)
    out_channels: int = 32
    bins: tuple[int, ...] = (1, 2, 3, 6)
    dropout: tuple[float, float, float] = (0.3, 0.15, 0.15)


def _norm(channels: int) -> nn.GroupNorm:
    groups = next(g for g in (32, 16, 8, 4, 2, 1) if (channels % g == 0 and channels // g >= 4) or g == 1)
    return nn.GroupNorm(groups, channels)


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False)
        self.n1 = _norm(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, padding=dilation, dilation=dilation, bias=False)
        self.n2 = _norm(cout)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), _norm(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.n1(self.conv1(x)))
        out = self.n2(self.conv2(out))
        return F.relu(out + (x if self.down is None else self.down(x)))


class DilatedResNet18(nn.Module):
    """Output stride 8: stem /4, layer2 /2, layer3 and layer4 dilated instead of strided."""

    def __init__(self, widths: tuple[int, int, int, int]):
        super().__init__()
        w1, w2, w3, w4 = widths
        self.stem = nn.Sequential(
            nn.Conv2d(3, w1, 7, 2, 3, bias=False), _norm(w1), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, 1)
        )
        self.layer1 = nn.Sequential(BasicBlock(w1, w1), BasicBlock(w1, w1))
        self.layer2 = nn.Sequential(BasicBlock(w1, w2, stride=2), BasicBlock(w2, w2))
        self.layer3 = nn.Sequential(BasicBlock(w2, w3, dilation=2), BasicBlock(w3, w3, dilation=2))
        self.layer4 = nn.Sequential(BasicBlock(w3, w4, dilation=4), BasicBlock(w4, w4, dilation=4))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layer4(self.layer3(self.layer2(self.layer1(self.stem(x)))))


class PyramidPooling(nn.Module):
    def __init__(self, cin: int, per_bin: int, cout: int, bins: tuple[int, ...]):
        super().__init__()
        self.bins = bins
        self.stages = nn.ModuleList(nn.Conv2d(cin, per_bin, 1, bias=False) for _ in bins)
        self.fuse = nn.Conv2d(cin + per_bin * len(bins), cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2:]
        pyramid = [x] + [
            F.interpolate(conv(F.adaptive_avg_pool2d(x, b)), size=(h, w), mode="bilinear", align_corners=False)
            for b, conv in zip(self.bins, self.stages, strict=True)
        ]
        return F.relu(self.fuse(torch.cat(pyramid, 1)))


class UpStage(nn.Module):
    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, padding=1)
        self.act = nn.PReLU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.conv(F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)))


class PSPNet(nn.Module):
    """B x 3 x S x S (S divisible by 8) -> B x out_channels x S x S."""

    def __init__(self, cfg: ColorConfig):
        super().__init__()
        self.backbone = DilatedResNet18(cfg.widths)
        self.psp = PyramidPooling(cfg.widths[3], cfg.psp_channels, cfg.psp_out, cfg.bins)
        d1, d2, d3 = cfg.decoder
        self.drop = nn.ModuleList(nn.Dropout2d(p) for p in cfg.dropout)
        self.up = nn.ModuleList([UpStage(cfg.psp_out, d1), UpStage(d1, d2), UpStage(d2, d3)])
        self.head = nn.Conv2d(d3, cfg.out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] % 8 or x.shape[-2] % 8:
            raise ValueError(f"PSPNet input size {tuple(x.shape[-2:])} must be divisible by 8 (output stride)")
        f = self.drop[0](self.psp(self.backbone(x)))
        f = self.drop[1](self.up[0](f))
        f = self.drop[2](self.up[1](f))
        return self.head(self.up[2](f))
