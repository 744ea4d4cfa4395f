"""Training samples from a BOP dataset: one item per visible object instance.

Each item: the crop (method.md rule, resized to ``crop_size``), the sampled point
cloud and ``choose``, normalised RGB, the object's model points, ground-truth R and
t, and the unit vectors from each point to the object centre. Crops are a fixed
size, so the default collate batches instances of any box size.

This module is for training only. Inference (model/inference/pipeline.py) takes masks from
the segmentation network or the caller, never from here.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
import trimesh
from torch.utils.data import DataLoader, Dataset

from ..inference.crops import make_pose_input
from .bop import BopDataset, load_model_ply


@dataclass(frozen=True)
class Augment:
    """Training augmentation (method.md), each part switchable."""

    color_jitter: tuple[float, float, float, float] = (0.2, 0.2, 0.2, 0.05)  # brightness, contrast, saturation, hue
    shift_m: float = 0.01  # uniform +- shift of the cloud and of t
    point_noise_m: float = 0.001  # per-point N(0, sigma), clipped at +- point_clip_m
    point_clip_m: float = 0.005
    occlusion: float = 0.0  # probability of pasting an occluder over part of the object
    background_swap: float = 0.0  # probability of replacing the background with noise texture
    # probability of a predicted-mask-like error (beyond the paper; the kinds: _mask_error): grown, shrunk,
    # cut to a part, bled onto what lies beside it or merged with a touching neighbour. Inference runs on
    # the segmenter's masks, and a pose net trained on clean ones loses most on them (docs/training.md)
    mask_noise: float = 0.0


def color_jitter(rgb: np.ndarray, amount, rng: np.random.Generator) -> np.ndarray:
    """Random brightness, contrast, saturation and hue, like torchvision's ColorJitter (uint8 RGB)."""
    b, c, s, h = amount
    img = rgb.astype(np.float32)
    img *= rng.uniform(1 - b, 1 + b)
    mean = img.mean()
    img = (img - mean) * rng.uniform(1 - c, 1 + c) + mean
    grey = img.mean(axis=2, keepdims=True)
    img = (img - grey) * rng.uniform(1 - s, 1 + s) + grey
    img = np.clip(img, 0, 255).astype(np.uint8)
    if h > 0:
        hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
        hsv[..., 0] = ((hsv[..., 0].astype(np.int32) + int(rng.uniform(-h, h) * 180)) % 180).astype(np.uint8)
        img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    return img


MASK_ERRORS = ("rim", "blob", "erode", "cut", "merge")


def _disc(r: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _mask_error(mask: np.ndarray, valid: np.ndarray, rng: np.random.Generator, neighbours=None) -> np.ndarray:
    """``mask`` with one segmenter-like error, on valid depth only; ``neighbours()`` gives the frame's other
    instances' visible masks (for "merge"). The errors (MASK_ERRORS), one drawn uniformly:

    - rim: grown by 1-4 px; blob: bleeding onto an ellipse beside it (a neighbour, the table);
    - erode: shrunk by 1-4 px (kept whole if that would leave under a quarter of it);
    - cut: only the part on one side of a line through it, 30-80% of its pixels (a region split between
      classes: the most common failure under shift, docs/training.md);
    - merge: joined with a neighbour that touches it (a blob when none does).
    """
    kinds = MASK_ERRORS if neighbours is not None else MASK_ERRORS[:-1]
    kind = kinds[int(rng.integers(len(kinds)))]
    m8 = mask.astype(np.uint8)
    if kind == "rim":
        return cv2.dilate(m8, _disc(int(rng.integers(1, 5)))).astype(bool) & valid
    if kind == "erode":
        eroded = cv2.erode(m8, _disc(int(rng.integers(1, 5)))).astype(bool)
        if eroded.sum() >= 0.25 * mask.sum():
            return eroded
        kind = "cut"
    if kind == "cut":
        ys, xs = np.nonzero(mask)
        if len(ys) >= 8:
            a = rng.uniform(0, np.pi)
            proj = (xs - xs.mean()) * np.cos(a) + (ys - ys.mean()) * np.sin(a)
            keep = proj <= np.quantile(proj, rng.uniform(0.3, 0.8))
            out = np.zeros_like(mask)
            out[ys[keep], xs[keep]] = True
            return out
        kind = "blob"
    if kind == "merge":
        near = cv2.dilate(m8, _disc(3)).astype(bool)
        touching = [n for n in neighbours() if (n & near & ~mask).any()]
        if touching:
            return (mask | touching[int(rng.integers(len(touching)))]) & valid
    edge = mask & ~cv2.erode(m8, np.ones((3, 3), np.uint8)).astype(bool)
    ys, xs = np.nonzero(edge if edge.any() else mask)
    i = rng.integers(len(ys))
    r = max(3, int(np.sqrt(mask.sum()) * rng.uniform(0.15, 0.4)))
    blob = np.zeros(mask.shape, np.uint8)
    cv2.ellipse(
        blob, (int(xs[i]), int(ys[i])), (r, int(r * rng.uniform(0.5, 1.5))), float(rng.uniform(0, 180)), 0, 360, 1, -1
    )
    return mask | (blob.astype(bool) & valid)


def _occlude(rgb, depth, mask, rng):
    ys, xs = np.nonzero(mask)
    cy, cx = ys[rng.integers(len(ys))], xs[rng.integers(len(xs))]
    r = max(4, int(np.sqrt(len(ys)) * rng.uniform(0.2, 0.45)))
    occ = np.zeros(mask.shape, np.uint8)
    cv2.ellipse(occ, (int(cx), int(cy)), (r, int(r * rng.uniform(0.5, 1.5))), float(rng.uniform(0, 180)), 0, 360, 1, -1)
    occ = occ.astype(bool)
    if (mask & ~occ).sum() < 0.3 * mask.sum():
        return rgb, depth, mask  # would hide too much of the object
    rgb = rgb.copy()
    rgb[occ] = rng.integers(0, 256, 3)
    depth = depth.copy()
    depth[occ & (depth > 0)] -= rng.uniform(0.02, 0.1)  # the occluder is in front
    return rgb, depth, mask & ~occ


class PoseSamples(Dataset):
    """Instances of ``split`` with visib_fract >= min_visib_fract and enough valid pixels."""

    def __init__(
        self,
        root,
        split: str,
        obj_ids: list[int],
        *,
        n_points: int,
        crop_size: int,
        n_model_points: int = 500,
        min_visib_fract: float = 0.2,
        min_pixels: int = 50,
        augment: Augment | None = None,
        seed: int = 0,
        symmetric: dict[int, bool] | None = None,
    ):
        """``symmetric``: obj_id -> the object set's declaration. It wins over the dataset's
        models_info.json (written when the data was made, possibly from an older object set);
        ``symmetry_overrides`` lists the obj_ids where the two disagree."""
        self.ds = BopDataset(root, split)
        self.obj_ids = list(obj_ids)
        missing = sorted(set(self.obj_ids) - set(self.ds.models_info))
        if missing:
            raise ValueError(f"objects {missing} are not in {self.ds.models_dir / 'models_info.json'}")
        self.class_of = {o: i for i, o in enumerate(self.obj_ids)}
        self.symmetric = {o: bool(self.ds.models_info[o].symmetric) for o in self.obj_ids}
        self.symmetry_overrides = sorted(
            o for o in self.obj_ids if symmetric and o in symmetric and symmetric[o] != self.symmetric[o]
        )
        for o in self.symmetry_overrides:
            self.symmetric[o] = bool(symmetric[o])
        self.n_points, self.crop_size, self.augment, self.seed = n_points, crop_size, augment, seed
        self.model_points = {}
        rng = np.random.default_rng(seed)
        for o in self.obj_ids:
            v, f = load_model_ply(self.ds.models_dir / f"obj_{o:06d}.ply")
            pts, _ = trimesh.sample.sample_surface(
                trimesh.Trimesh(v, f, process=False), n_model_points, seed=int(rng.integers(1 << 31))
            )
            self.model_points[o] = torch.as_tensor(np.asarray(pts), dtype=torch.float32)
        self.items = []
        for scene_id, im_id in self.ds.frames():
            infos = self.ds.gt_info(scene_id, im_id)
            for k, g in enumerate(self.ds.gt(scene_id, im_id)):
                if g.obj_id not in self.class_of:
                    continue
                if infos is not None:
                    info = infos[k]
                    # px_count_valid: pixels with depth; an instance without them cannot give a cloud
                    valid = min(info.get("px_count_visib", 1 << 30), info.get("px_count_valid", 1 << 30))
                    if info.get("visib_fract", 1.0) < min_visib_fract or valid < min_pixels:
                        continue
                self.items.append((scene_id, im_id, k))
        self._epoch = 0
        self._frame_cache: dict = {}

    def _frame(self, scene_id: int, im_id: int):
        """Decoded frames, a few kept: consecutive items mostly share their image."""
        key = (scene_id, im_id)
        if key not in self._frame_cache:
            if len(self._frame_cache) >= 4:
                self._frame_cache.pop(next(iter(self._frame_cache)))
            self._frame_cache[key] = self.ds.frame(scene_id, im_id)
        return self._frame_cache[key]

    def __len__(self) -> int:
        return len(self.items)

    def set_epoch(self, epoch: int) -> None:
        """Vary augmentation between epochs while staying reproducible."""
        self._epoch = epoch

    def __getitem__(self, idx: int) -> dict[str, torch.Tensor]:
        """Item ``idx``; when its instance has no pixel with depth in its image (its ground-truth info counted
        pixels the stored depth does not have), the next item that has, so that a long training run does not
        stop on one bad instance."""
        for step in range(len(self.items)):
            sample = self._sample((idx + step) % len(self.items))
            if sample is not None:
                return sample
        raise ValueError("PoseSamples: no instance has pixels with depth")

    def _sample(self, idx: int) -> dict[str, torch.Tensor] | None:
        scene_id, im_id, k = self.items[idx]
        rng = np.random.default_rng([self.seed, self._epoch, idx])
        frame = self._frame(scene_id, im_id)
        g = self.ds.gt(scene_id, im_id)[k]
        mask = self.ds.mask(scene_id, im_id, k, visible=True) & (frame.depth_m > 0)
        if mask.sum() < 2:
            return None
        rgb, depth = frame.rgb, frame.depth_m
        aug = self.augment
        t = g.t_m2c.astype(np.float32)
        if aug is not None:
            if aug.background_swap and rng.random() < aug.background_swap:
                noise = cv2.resize(rng.integers(0, 256, (12, 16, 3), dtype=np.uint8), rgb.shape[1::-1])
                rgb = np.where(self.ds.mask(scene_id, im_id, k, visible=True)[..., None], rgb, noise)
            if aug.occlusion and rng.random() < aug.occlusion:
                rgb, depth, mask = _occlude(rgb, depth, mask, rng)
            if aug.mask_noise and rng.random() < aug.mask_noise:
                others = [j for j in range(len(self.ds.gt(scene_id, im_id))) if j != k]
                mask = _mask_error(
                    mask,
                    depth > 0,
                    rng,
                    neighbours=lambda: [self.ds.mask(scene_id, im_id, j, visible=True) for j in others],
                )
            if aug.color_jitter:
                rgb = color_jitter(rgb, aug.color_jitter, rng)
        inp = make_pose_input(
            rgb,
            depth,
            frame.K,
            mask,
            n_points=self.n_points,
            crop_size=self.crop_size,
            rng=rng if aug is not None else None,
        )
        points = inp.points
        if aug is not None:
            shift = rng.uniform(-aug.shift_m, aug.shift_m, 3).astype(np.float32)
            points = points + shift
            t = t + shift
            jitter = np.clip(rng.normal(0, aug.point_noise_m, points.shape), -aug.point_clip_m, aug.point_clip_m)
            points = (points + jitter).astype(np.float32)
        info = self.ds.models_info[g.obj_id]
        dirs = t[None] - points
        dirs /= np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-9)
        return {
            "rgb": torch.from_numpy(inp.rgb),
            "points": torch.from_numpy(np.ascontiguousarray(points)),
            "choose": torch.from_numpy(inp.choose),
            "obj_idx": torch.tensor(self.class_of[g.obj_id]),
            "obj_id": torch.tensor(g.obj_id),
            "R_gt": torch.as_tensor(g.R_m2c, dtype=torch.float32),
            "t_gt": torch.from_numpy(t),
            "target_dirs": torch.from_numpy(dirs.astype(np.float32)),
            "model_points": self.model_points[g.obj_id],
            "diameter": torch.tensor(info.diameter, dtype=torch.float32),
            "symmetric": torch.tensor(self.symmetric[g.obj_id]),
        }


def make_loader(dataset: PoseSamples, batch_size: int, shuffle: bool = True, workers: int = 0, seed: int = 0):
    """Batches of instances; drop_last keeps every training batch >= 2 for the BatchNorm layer."""
    g = torch.Generator().manual_seed(seed)
    # Not persistent: workers get a fresh copy of the dataset each epoch, so set_epoch reaches them.
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle,
        num_workers=workers,
        generator=g,
        drop_last=shuffle and len(dataset) > batch_size,
        persistent_workers=False,
    )
