"""Segmentation: a SegNet encoder-decoder with pooling-index unpooling, and instance extraction.

Per-pixel logits cover background (class 0) plus the object classes. Instances
are the connected components of each class's argmax mask that pass a minimum
area; each gets its class, mask, box and score (the mean class probability over
the component). Several instances of one class come out as separate instances.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import NamedTuple

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


@dataclass(frozen=True)
class SegNetConfig:
    n_classes: int = 2  # background + objects
    # channels per encoder stage and convs per stage; the decoder mirrors them.
    stages: tuple[tuple[int, int], ...] = ((64, 2), (128, 2), (256, 3), (512, 3), (512, 3))  # SegNet-VGG16
    input_scale: float = 1.0  # run at this fraction of the image size; logits are upsampled back


PAPER = SegNetConfig()
LITE = SegNetConfig(stages=((16, 1), (32, 1), (64, 2), (64, 2)), input_scale=0.5)
CONFIGS = {"paper": PAPER, "lite": LITE}


def _block(cin: int, cout: int, n: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(n):
        layers += [nn.Conv2d(cin if i == 0 else cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout),
                   nn.ReLU(inplace=True)]  # fmt: skip
    return nn.Sequential(*layers)


class SegNet(nn.Module):
    """B x 3 x H x W (ImageNet-normalised RGB) -> B x n_classes x H x W logits, any H, W."""

    def __init__(self, cfg: SegNetConfig):
        super().__init__()
        self.cfg = cfg
        chans = [3] + [c for c, _ in cfg.stages]
        self.enc = nn.ModuleList(_block(chans[i], c, n) for i, (c, n) in enumerate(cfg.stages))
        dec = []
        for i in reversed(range(len(cfg.stages))):
            c, n = cfg.stages[i]
            out = chans[i] if i > 0 else cfg.stages[0][0]
            dec.append(_block(c, out, n))
        self.dec = nn.ModuleList(dec)
        self.classifier = nn.Conv2d(cfg.stages[0][0], cfg.n_classes, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        H, W = x.shape[-2:]
        if self.cfg.input_scale != 1.0:
            x = F.interpolate(x, scale_factor=self.cfg.input_scale, mode="bilinear", align_corners=False,
                              recompute_scale_factor=False)  # fmt: skip
        h, w = x.shape[-2:]
        m = 2 ** len(self.enc)
        pad_h, pad_w = (-h) % m, (-w) % m
        if pad_h or pad_w:  # pooling indices need sizes divisible by 2^depth
            x = F.pad(x, (0, pad_w, 0, pad_h), mode="replicate")
        indices, sizes = [], []
        for block in self.enc:
            x = block(x)
            sizes.append(x.shape[-2:])
            x, idx = F.max_pool2d(x, 2, 2, return_indices=True)
            indices.append(idx)
        for block, idx, size in zip(self.dec, reversed(indices), reversed(sizes), strict=True):
            x = block(F.max_unpool2d(x, idx, 2, 2, output_size=size))
        logits = self.classifier(x)[..., :h, :w]
        if (h, w) != (H, W):
            logits = F.interpolate(logits, size=(H, W), mode="bilinear", align_corners=False)
        return logits


def build_seg_net(config: str | SegNetConfig = "paper", n_classes: int = 2) -> SegNet:
    """SegNet of ``config`` ("paper" = SegNet-VGG16 widths, "lite") with background + objects classes."""
    if isinstance(config, str):
        if config not in CONFIGS:
            raise ValueError(f"build_seg_net: config {config!r} is not one of {sorted(CONFIGS)}")
        config = CONFIGS[config]
    if n_classes < 2:
        raise ValueError(f"build_seg_net: n_classes counts background too and must be >= 2, got {n_classes}")
    return SegNet(replace(config, n_classes=n_classes))


class Instance(NamedTuple):
    class_id: int  # 1..n_classes-1 (0 is background)
    mask: np.ndarray  # H x W bool
    box: tuple[int, int, int, int]  # x0, y0, x1, y1, exclusive ends
    score: float  # mean probability of class_id over the mask
    area: int


def extract_instances(logits: torch.Tensor, min_area: int = 100, classes=None) -> list[Instance]:
    """Instances of one image's C x H x W logits: 8-connected components per class, area >= min_area.

    Sorted by score, highest first. ``classes`` restricts the search to those ids.
    """
    if logits.ndim != 3:
        raise ValueError(f"extract_instances takes C x H x W logits of one image, got {tuple(logits.shape)}")
    logits_np = logits.detach().float().cpu().numpy()
    labels = logits_np.argmax(0).astype(np.int32)  # argmax of the logits = argmax of the softmax
    out = []
    wanted = range(1, logits.shape[0]) if classes is None else classes
    for c in wanted:
        class_mask = (labels == c).astype(np.uint8)
        if not class_mask.any():
            continue
        n, comp, stats, _ = cv2.connectedComponentsWithStats(class_mask, connectivity=8)
        for i in range(1, n):
            x, y, w, h, area = (int(v) for v in stats[i])
            if area < min_area:
                continue
            # work inside the component's box only: full-image passes per component cost ~1 ms each
            in_box = comp[y:y + h, x:x + w] == i
            mask = np.zeros(labels.shape, dtype=bool)
            mask[y:y + h, x:x + w] = in_box
            z = logits_np[:, y:y + h, x:x + w][:, in_box]  # C x area
            z = np.exp(z - z.max(axis=0, keepdims=True))
            score = float((z[c] / z.sum(axis=0)).mean())  # mean softmax probability of class c
            out.append(Instance(int(c), mask, (x, y, x + w, y + h), score, area))
    return sorted(out, key=lambda inst: -inst.score)


def instances_from_labels(labels: np.ndarray, class_of_label: dict[int, int], min_area: int = 100) -> list[Instance]:
    """Instances of an external segmenter's label image: 8-connected regions per label value.

    ``class_of_label`` maps a label value (e.g. a BOP obj_id) to the class id the
    pose network uses (1-based, as :class:`Instance`); other values, and 0, are
    ignored. Regions below ``min_area`` pixels are dropped. Score is 1.
    """
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise ValueError(f"a label image is H x W, got shape {labels.shape}")
    out = []
    for value in np.unique(labels):
        c = class_of_label.get(int(value))
        if not value or c is None:
            continue
        n, comp, stats, _ = cv2.connectedComponentsWithStats((labels == value).astype(np.uint8), connectivity=8)
        for i in range(1, n):
            x, y, w, h, area = (int(v) for v in stats[i])
            if area >= min_area:
                out.append(Instance(int(c), comp == i, (x, y, x + w, y + h), 1.0, area))
    return sorted(out, key=lambda inst: -inst.area)
