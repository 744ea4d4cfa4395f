"""Segmentation: a SegNet encoder-decoder with pooling-index unpooling, and instance extraction.

Per-pixel logits cover background (class 0) plus the object classes.

Instances (``extract_instances``) are built per foreground region, not per class
label: a SegNet that is unsure between two shapes labels one object's pixels with
both (on the demo set a teddy is half "bunny", and bunnies carry "lego" patches), and
per-label components then cut the object into pieces and invent small objects. So:
8-connected components of "not background"; in each, the classes that hold at least
``min_area`` pixels *confidently* (mean probability >= ``min_conf`` over their pixels)
are its objects; with one, the whole region is one instance; with several, each pixel
goes to the most probable of them. Unsure patches join their neighbours.

Rejected: letting the depth choose among each region's 2-3
likeliest classes (ICP fit residual of each class's model, docs/refine.md). On the demo
test split the segmentation's class was already right for 91% of well-masked regions,
the fit picked right 83% alone and 92% combined with the class probability, and the
end-to-end figure went down (58.5% -> 55.8% with two classes): a wrong, larger model
often fits a bleeding mask better.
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
    # > 0: instead, run at the scale that makes the camera's focal length this many pixels, so that an
    # object at a given distance has the same size in the network whatever the camera (docs/robustness.md)
    input_focal: float = 0.0
    # "none": RGB only (the paper). "normals": RGB + the depth image's surface normals (3 more input
    # channels, ``depth_normals``): the demo objects get a random colour per scene, so shape is the cue
    depth_input: str = "none"
    # normals from the depth averaged over (2 w + 1)^2 valid pixels and differences over +-w pixels
    # (``depth_normals``): 0 = neighbours' central differences, which sensor noise of a few mm at 0.5 m
    # already turns into noise of ~50 degrees (docs/robustness.md)
    normal_window: int = 0

    @property
    def in_channels(self) -> int:
        return 3 + (3 if self.depth_input == "normals" else 0)


PAPER = SegNetConfig()
LITE = SegNetConfig(stages=((16, 1), (32, 1), (64, 2), (64, 2)), input_scale=0.5)
# lite with its two deepest stages widened (64 -> 96, 128 channels): 2.5x the parameters at about 1.25x
# lite's training step on CPU, where they run at 1/4 and 1/8 resolution; starts from a lite net by
# ``widen_state`` (docs/robustness.md)
MID = replace(LITE, stages=((16, 1), (32, 1), (96, 2), (128, 2)))
CONFIGS = {"paper": PAPER, "lite": LITE, "mid": MID}
DEPTH_INPUTS = ("none", "normals")


def _block(cin: int, cout: int, n: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(n):
        layers += [
            nn.Conv2d(cin if i == 0 else cout, cout, 3, padding=1, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
        ]
    return nn.Sequential(*layers)


class SegNet(nn.Module):
    """B x in_channels x H x W (``seg_input``) -> B x n_classes x H x W logits, any H, W."""

    def __init__(self, cfg: SegNetConfig):
        super().__init__()
        self.cfg = cfg
        if cfg.depth_input not in DEPTH_INPUTS:
            raise ValueError(f"SegNetConfig.depth_input must be one of {DEPTH_INPUTS}, got {cfg.depth_input!r}")
        chans = [cfg.in_channels] + [c for c, _ in cfg.stages]
        self.enc = nn.ModuleList(_block(chans[i], c, n) for i, (c, n) in enumerate(cfg.stages))
        dec = []
        for i in reversed(range(len(cfg.stages))):
            c, n = cfg.stages[i]
            out = chans[i] if i > 0 else cfg.stages[0][0]
            dec.append(_block(c, out, n))
        self.dec = nn.ModuleList(dec)
        self.classifier = nn.Conv2d(cfg.stages[0][0], cfg.n_classes, 3, padding=1)

    def input_scale_for(self, K: np.ndarray | None) -> float:
        """The scale the network runs an image of intrinsics K at (``input_focal`` / fx, or ``input_scale``)."""
        if self.cfg.input_focal <= 0:
            return self.cfg.input_scale
        if K is None:
            raise ValueError("this segmentation network scales its input by the focal length: pass K")
        return float(np.clip(self.cfg.input_focal / float(K[0][0]), 0.1, 2.0))

    def frame_scale(self, K: np.ndarray | None, shape: tuple[int, int], max_pixels: int) -> float:
        """The scale a frame of ``shape`` (H, W) runs at: ``input_scale_for(K)``, bounded so that the
        network sees at most ``max_pixels`` (PipelineConfig.max_working_pixels)."""
        return min(self.input_scale_for(K), (max_pixels / float(shape[0] * shape[1])) ** 0.5)

    def forward(self, x: torch.Tensor, scale: float | None = None) -> torch.Tensor:
        """``scale``: run at this fraction of the input size (default cfg.input_scale; the pipeline passes
        ``input_scale_for(K)``); the logits come back at the input size."""
        H, W = x.shape[-2:]
        scale = self.cfg.input_scale if scale is None else float(scale)
        if scale != 1.0:
            x = F.interpolate(x, scale_factor=scale, mode="bilinear", align_corners=False, recompute_scale_factor=False)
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


def widen_state(src: dict[str, torch.Tensor], dst: nn.Module) -> dict[str, torch.Tensor]:
    """A state dict for ``dst`` from ``src``, that of a network with the same layers but fewer channels
    in some: each tensor is copied into the leading slice of dst's, the other output channels keep dst's
    initialisation and the other *input* channels of every conv get zero weights. So the widened network
    computes what the narrow one did (its extra channels are read by nothing until they are trained).
    """
    out = {}
    for name, t in dst.state_dict().items():
        if name not in src:
            raise ValueError(f"widen_state: {name} is missing from the narrower network")
        s = src[name]
        if s.dim() != t.dim() or any(a > b for a, b in zip(s.shape, t.shape, strict=True)):
            raise ValueError(f"widen_state: {name} {tuple(s.shape)} does not fit into {tuple(t.shape)}")
        w = t.clone()
        if w.dim() == 4:  # conv weight out x in x kh x kw: a new input channel must not change old outputs
            w[:, s.shape[1] :] = 0
        w[tuple(slice(0, n) for n in s.shape)] = s
        out[name] = w
    return out


def build_seg_net(
    config: str | SegNetConfig = "paper",
    n_classes: int = 2,
    depth_input: str | None = None,
    normal_window: int | None = None,
    input_focal: float | None = None,
) -> SegNet:
    """SegNet of ``config`` ("paper" = SegNet-VGG16 widths, "lite") with background + objects classes."""
    if isinstance(config, str):
        if config not in CONFIGS:
            raise ValueError(f"build_seg_net: config {config!r} is not one of {sorted(CONFIGS)}")
        config = CONFIGS[config]
    if n_classes < 2:
        raise ValueError(f"build_seg_net: n_classes counts background too and must be >= 2, got {n_classes}")
    if depth_input is not None:
        config = replace(config, depth_input=depth_input)
    if normal_window is not None:
        config = replace(config, normal_window=normal_window)
    if input_focal is not None:
        config = replace(config, input_focal=input_focal)
    return SegNet(replace(config, n_classes=n_classes))


def depth_normals(depth_m: np.ndarray, K: np.ndarray, max_step: float = 0.02, window: int = 0) -> np.ndarray:
    """H x W depth [m] -> 3 x H x W float32 unit surface normals in the camera frame (0 where unknown).

    From central differences: n ~ (-dz/du * fx / z, -dz/dv * fy / z, 1), the small-angle
    form (exact on the optical axis). Pixels without depth, or across a jump of more
    than ``max_step`` metres per pixel between neighbours (an object's silhouette), get 0.
    ``window`` w > 0: the depth is first averaged over the valid pixels of a (2 w + 1)^2 box
    (holes filled from their neighbours), and the differences span +-w pixels. Against
    structured-light-like noise (model/offline/sensor.py) the median normal error drops from ~50 to
    ~3 degrees at w = 3; on clean depth it costs ~1 degree.
    """
    z = np.asarray(depth_m, dtype=np.float32)
    if z.ndim != 2:
        raise ValueError(f"depth_normals takes an H x W depth image, got shape {z.shape}")
    s = int(window)
    if s < 0:
        raise ValueError(f"depth_normals: window must be >= 0, got {window}")
    measured = z > 0
    if s > 0:
        import cv2

        k = (2 * s + 1, 2 * s + 1)
        valid = measured.astype(np.float32)
        num = cv2.boxFilter(z * valid, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
        den = cv2.boxFilter(valid, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
        z = np.where(den > 0.5, num / np.maximum(den, np.float32(1e-6)), np.float32(0.0)).astype(np.float32)
    step = max(s, 1)
    pad = np.pad(z, step, mode="edge")
    H, W = z.shape
    right, left = pad[step : step + H, 2 * step :], pad[step : step + H, :W]
    down, up = pad[2 * step :, step : step + W], pad[:H, step : step + W]
    dzdu = (right - left) * np.float32(0.5 / step)
    dzdv = (down - up) * np.float32(0.5 / step)
    with np.errstate(invalid="ignore"):  # NaN depth (not from msg_adapters, which makes it 0) is no depth
        ok = measured & (z > 0) & (right > 0) & (left > 0) & (down > 0) & (up > 0)
        ok &= (np.abs(dzdu) < max_step) & (np.abs(dzdv) < max_step)
    # the slopes of unknown pixels are 0 before they are scaled: a jump of 1e9 m times fx would overflow float32
    dzdu, dzdv = np.where(ok, dzdu, np.float32(0.0)), np.where(ok, dzdv, np.float32(0.0))
    n = np.empty((3, H, W), np.float32)
    # a depth near 0 (1e-40 m) or a focal length of 1e12 overflows: such a normal is across the ray, made 0 below
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        inv_z = np.float32(1.0) / np.where(ok, z, np.float32(1.0))
        np.multiply(dzdu, inv_z * np.float32(-K[0, 0]), out=n[0])
        np.multiply(dzdv, inv_z * np.float32(-K[1, 1]), out=n[1])
        n[2] = 1.0
        n *= (np.float32(1.0) / np.sqrt(n[0] * n[0] + n[1] * n[1] + np.float32(1.0))) * ok  # unit, 0 where unknown
    return np.nan_to_num(n, copy=False, nan=0.0, posinf=0.0, neginf=0.0)


def seg_input(
    cfg: SegNetConfig, rgb: np.ndarray, depth_m: np.ndarray | None = None, K: np.ndarray | None = None
) -> np.ndarray:
    """The network input of one frame: C x H x W float32 (normalised RGB, plus normals if the net takes them)."""
    from .crops import normalise_rgb

    x = normalise_rgb(np.ascontiguousarray(rgb))
    if cfg.depth_input == "none":
        return x
    if depth_m is None or K is None:
        raise ValueError(f"this segmentation network takes depth ({cfg.depth_input}): pass depth_m and K")
    if depth_m.shape != rgb.shape[:2]:
        raise ValueError(f"depth {depth_m.shape} and rgb {rgb.shape[:2]} differ in size")
    return np.concatenate([x, depth_normals(depth_m, K, window=cfg.normal_window)])


class Instance(NamedTuple):
    class_id: int  # 1..n_classes-1 (0 is background)
    mask: np.ndarray  # H x W bool
    box: tuple[int, int, int, int]  # x0, y0, x1, y1, exclusive ends
    score: float  # mean probability of class_id over the mask
    area: int
    # instances of one group are one region posed as several classes: estimate keeps the surest (-1: none)
    group: int = -1


def extract_instances(logits: torch.Tensor, min_area: int = 100, classes=None, min_conf: float = 0.6) -> list[Instance]:
    """Instances of one image's C x H x W logits, by foreground region (module docstring).

    Sorted by score, highest first. ``classes`` keeps only instances of those ids.
    ``min_conf=0`` makes every class with ``min_area`` pixels in a region an object of its own.
    """
    if logits.ndim != 3:
        raise ValueError(f"extract_instances takes C x H x W logits of one image, got {tuple(logits.shape)}")
    probs = torch.softmax(logits.detach().float(), 0).cpu().numpy()
    labels = probs.argmax(0).astype(np.int32)  # numpy: torch's argmax over dim 0 of C x H x W is ~20x slower
    C = probs.shape[0]
    n, comp, stats, _ = cv2.connectedComponentsWithStats((labels > 0).astype(np.uint8), connectivity=8)
    out = []
    for i in range(1, n):
        x, y, w, h, area = (int(v) for v in stats[i])
        if area < min_area:
            continue
        # work inside the region's box only: full-image passes per region cost ~1 ms each
        region = comp[y : y + h, x : x + w] == i
        lab = labels[y : y + h, x : x + w][region]
        p = probs[:, y : y + h, x : x + w][:, region]  # C x area
        counts = np.bincount(lab, minlength=C)
        objects = [c for c in range(1, C) if counts[c] >= min_area and p[c, lab == c].mean() >= min_conf]
        if not objects:
            objects = [int(np.argmax(counts[1:])) + 1]
        if len(objects) == 1:
            parts = [(objects[0], region)]
        else:  # each pixel to the most probable of the region's objects, then their components
            sel = np.asarray(objects)[p[objects].argmax(0)]
            assign = np.zeros(region.shape, np.int32)
            assign[region] = sel
            parts = []
            for c in objects:
                m, sub, sub_stats, _ = cv2.connectedComponentsWithStats((assign == c).astype(np.uint8), connectivity=8)
                parts += [(c, sub == j) for j in range(1, m) if sub_stats[j, 4] >= min_area]
        for c, part in parts:
            if classes is not None and c not in classes:
                continue
            score = float(probs[c, y : y + h, x : x + w][part].mean())
            ys, xs = np.nonzero(part)
            mask = np.zeros(labels.shape, dtype=bool)
            mask[y : y + h, x : x + w] = part
            box = (x + int(xs.min()), y + int(ys.min()), x + int(xs.max()) + 1, y + int(ys.max()) + 1)
            out.append(Instance(int(c), mask, box, score, int(part.sum())))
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
