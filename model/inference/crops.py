"""Per-instance network input: crop box, resized colour crop, sampled point cloud.

Batching decision (docs/networks.md): every crop is resized to one fixed size
``crop_size`` before the network. Instances of any box size then batch with no
padding, and an instance's result does not depend on what else is in the batch
(padding would change features near the border through the convolutions).

The crop box follows method.md: the instance box's longer side is rounded up to
the next of {40, 80, ..., 640} px, the square is centred on the box centre and
shifted back inside the image. Points are back-projected from mask & valid depth
inside the box; ``choose`` indexes each point's pixel in the resized crop.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np
import torch

from .results import Skipped

BORDERS = tuple(range(40, 641, 40))
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


class PoseInput(NamedTuple):
    """One instance, ready for the pose network (numpy; see :func:`collate`)."""

    rgb: np.ndarray  # 3 x S x S float32, ImageNet-normalised
    points: np.ndarray  # N x 3 float32 [m], camera frame
    choose: np.ndarray  # N int64, flat pixel index in the S x S crop
    box: tuple[int, int, int, int]  # crop square in the image: x0, y0, x1, y1 (exclusive)
    n_valid: int  # distinct mask & depth pixels before sampling


def mask_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    """Tight box (x0, y0, x1, y1), exclusive ends, of a boolean mask; ValueError when empty."""
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        raise ValueError("mask_box: the mask is empty")
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


def crop_square(box: tuple[int, int, int, int], width: int, height: int) -> tuple[int, int, int, int]:
    """Square crop for ``box``: side rounded up to the next border size, centred, kept inside the image."""
    x0, y0, x1, y1 = box
    side = max(x1 - x0, y1 - y0)
    side = next((b for b in BORDERS if b >= side), BORDERS[-1])
    side = min(side, width, height)
    cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    sx = round(cx - side / 2.0)
    sy = round(cy - side / 2.0)
    sx = min(max(sx, 0), width - side)
    sy = min(max(sy, 0), height - side)
    return sx, sy, sx + side, sy + side


def normalise_rgb(rgb_uint8: np.ndarray) -> np.ndarray:
    """H x W x 3 uint8 RGB -> 3 x H x W float32 scaled to [0, 1], then ImageNet mean/std."""
    x = rgb_uint8.astype(np.float32) / 255.0
    return np.ascontiguousarray(((x - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1))


def backproject(us: np.ndarray, vs: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (u, v) with depth z [m] -> N x 3 camera-frame points [m]."""
    x = (us - K[0, 2]) * z / K[0, 0]
    y = (vs - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=-1).astype(np.float32)


def sample_indices(n_available: int, n_points: int, rng: np.random.Generator | None) -> np.ndarray:
    """Without replacement when enough, else all of them wrap-padded (method.md)."""
    if n_available >= n_points:
        if rng is None:  # deterministic, evenly spread: inference
            return np.linspace(0, n_available - 1, n_points).round().astype(np.int64)
        return np.sort(rng.choice(n_available, n_points, replace=False))
    idx = np.arange(n_available)
    if rng is not None:
        idx = rng.permutation(idx)
    return np.resize(idx, n_points)


def make_pose_input(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    K: np.ndarray,
    mask: np.ndarray,
    *,
    n_points: int,
    crop_size: int,
    min_points: int = 2,
    rng: np.random.Generator | None = None,
) -> PoseInput:
    """Build one instance's network input from a frame.

    Args:
        rgb: H x W x 3 uint8 RGB; depth_m: H x W float32 metres, 0 = invalid.
        K: 3 x 3 intrinsics of this image; mask: H x W bool instance mask.
        n_points: points to sample; crop_size: side of the resized square crop.
        rng: random sampling for training; None samples deterministically.

    Raises:
        ValueError: fewer than ``min_points`` pixels have both mask and valid depth.
    """
    H, W = depth_m.shape
    if rgb.shape[:2] != (H, W) or mask.shape != (H, W):
        raise ValueError(f"make_pose_input: rgb {rgb.shape[:2]}, depth {(H, W)} and mask {mask.shape} differ")
    x0, y0, x1, y1 = crop_square(mask_box(mask), W, H)
    sub_mask = mask[y0:y1, x0:x1] & (depth_m[y0:y1, x0:x1] > 0)
    vs, us = np.nonzero(sub_mask)
    if us.size < min_points:
        raise ValueError(f"make_pose_input: only {us.size} pixels with mask and valid depth (< {min_points})")
    pick = sample_indices(us.size, n_points, rng)
    us, vs = us[pick], vs[pick]
    z = depth_m[y0:y1, x0:x1][vs, us]
    points = backproject(us + x0, vs + y0, z, K)
    side = x1 - x0
    scale = crop_size / side
    # pixel centres: crop pixel u covers [u, u + 1), so it maps to floor((u + 0.5) * scale)
    cu = np.minimum(((us + 0.5) * scale).astype(np.int64), crop_size - 1)
    cv = np.minimum(((vs + 0.5) * scale).astype(np.int64), crop_size - 1)
    crop = rgb[y0:y1, x0:x1]
    if side != crop_size:
        interp = cv2.INTER_AREA if side > crop_size else cv2.INTER_LINEAR
        crop = cv2.resize(np.ascontiguousarray(crop), (crop_size, crop_size), interpolation=interp)
    return PoseInput(normalise_rgb(crop), points, cv * crop_size + cu, (x0, y0, x1, y1), int(sub_mask.sum()))


class PoseBatch(NamedTuple):
    rgb: torch.Tensor  # B x 3 x S x S
    points: torch.Tensor  # B x N x 3
    choose: torch.Tensor  # B x N int64
    obj_idx: torch.Tensor  # B int64, row of the object in the network's per-class heads


def to_device(t: torch.Tensor, device) -> torch.Tensor:
    """Host tensor -> ``device``; to CUDA through pinned memory, asynchronously (stream-ordered)."""
    if device is not None and torch.device(device).type == "cuda":
        return t.pin_memory().to(device, non_blocking=True)
    return t.to(device)


def collate(inputs: list[PoseInput], obj_idx: list[int], device=None) -> PoseBatch:
    """Stack instances (all of one crop size and point count) into a batch."""
    if not inputs:
        raise ValueError("collate: no instances")
    sizes = {(p.rgb.shape, p.points.shape) for p in inputs}
    if len(sizes) != 1:
        raise ValueError(f"collate: instances differ in crop size or point count: {sorted(sizes)}")
    return PoseBatch(
        to_device(torch.from_numpy(np.stack([p.rgb for p in inputs])), device),
        to_device(torch.from_numpy(np.stack([p.points for p in inputs])), device),
        to_device(torch.from_numpy(np.stack([p.choose for p in inputs])), device),
        to_device(torch.as_tensor(obj_idx, dtype=torch.int64), device),
    )


class WorkingFrame(NamedTuple):
    """A frame at the resolution the pipeline works at (:func:`working_frame`)."""

    rgb: np.ndarray  # h x w x 3 uint8
    depth_m: np.ndarray  # h x w float32 [m], 0 = invalid
    K: np.ndarray  # 3 x 3 intrinsics of these pixels
    scale: float  # w / W of the input (1.0: the input itself)


def working_size(width: int, height: int, max_pixels: int) -> tuple[int, int]:
    """(w, h) of the largest image with the aspect of width x height and at most ``max_pixels`` pixels."""
    if width * height <= max_pixels:
        return width, height
    s = (max_pixels / float(width * height)) ** 0.5
    return max(1, int(width * s)), max(1, int(height * s))


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of an image resized by (sx, sy), pixel centres aligned (pixel i spans [i, i + 1) in both)."""
    K2 = np.array(K, dtype=np.float64)
    K2[0, 0], K2[0, 1], K2[0, 2] = K2[0, 0] * sx, K2[0, 1] * sx, (K2[0, 2] + 0.5) * sx - 0.5
    K2[1, 1], K2[1, 2] = K2[1, 1] * sy, (K2[1, 2] + 0.5) * sy - 0.5
    return K2


def working_frame(rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray, max_pixels: int) -> WorkingFrame:
    """The frame scaled down to at most ``max_pixels`` pixels (unchanged when it is not larger).

    Every stage after decoding (segmentation, crops, refinement, confidence) then costs what a
    frame of that size costs, whatever the camera sends. Colour is area-averaged; depth takes the
    nearest sample (averaging would invent depth across an object's silhouette); K is scaled with
    it, so poses come out in the camera frame as before.
    """
    H, W = depth_m.shape
    w, h = working_size(W, H, max_pixels)
    if (w, h) == (W, H):
        return WorkingFrame(rgb, depth_m, np.asarray(K), 1.0)
    small_rgb = cv2.resize(np.ascontiguousarray(rgb), (w, h), interpolation=cv2.INTER_AREA)
    small_depth = cv2.resize(np.ascontiguousarray(depth_m), (w, h), interpolation=cv2.INTER_NEAREST_EXACT)
    return WorkingFrame(small_rgb, small_depth, scale_intrinsics(K, w / W, h / H), w / W)


def resize_labels(labels: np.ndarray, width: int, height: int) -> np.ndarray:
    """A label image at (width, height), nearest label (labels are ids, never averaged)."""
    if labels.shape[:2] == (height, width):
        return labels
    src = labels.astype(np.uint16) if labels.dtype not in (np.uint8, np.uint16, np.int16, np.float32) else labels
    return cv2.resize(np.ascontiguousarray(src), (width, height), interpolation=cv2.INTER_NEAREST_EXACT)


class CropBatch(NamedTuple):
    """The crop stage's output: the instances that could be posed, their inputs and batch, and the others."""

    instances: list  # segnet.Instance, in batch order
    inputs: list[PoseInput]
    batch: PoseBatch | None  # None when no instance could be cropped
    skipped: list  # results.Skipped


def depth_gate(mask: np.ndarray, depth_m: np.ndarray, diameter: float, gate: float, min_points: int) -> np.ndarray:
    """``mask`` without the pixels whose depth is farther than gate x diameter from the mask's median depth
    (a mask bled onto the table or a neighbour); ``mask`` itself when off or when too little would be left."""
    valid = mask & (depth_m > 0)
    if gate <= 0 or not valid.any():
        return mask
    z = depth_m[valid]  # the mask's pixels only: a full-image pass per instance costs ~1 ms
    near = np.abs(z - np.median(z)) < gate * diameter
    if near.sum() < min_points:
        return mask
    kept = np.zeros_like(valid)
    kept[valid] = near
    return kept


def size_gate(mask: np.ndarray, depth_m: np.ndarray, K: np.ndarray, diameter: float, gate: float, min_points: int):
    """ValueError (the instance is skipped, with this reason) when the region's points spread wider across
    the view than gate x the object's diameter (5th to 95th percentile of x and of y); 0 = off."""
    if gate <= 0:
        return
    v, u = np.nonzero(mask & (depth_m > 0))
    if u.size < min_points:
        return  # make_pose_input says why
    z = depth_m[v, u]
    x, y = (u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1]
    spread = max(np.subtract(*np.percentile(x, [95, 5])), np.subtract(*np.percentile(y, [95, 5])))
    if spread > gate * diameter:
        raise ValueError(
            f"region spans {spread * 1000:.0f} mm, more than size_gate {gate} x the "
            f"object's diameter ({diameter * 1000:.0f} mm)"
        )


def crop(instances, rgb, depth_m, K, obj_ids, diameters, n_points, crop_size, cfg, device) -> CropBatch:
    """The crop stage: each instance of a known object through the depth and size gates (``cfg``: a
    PipelineConfig; ``diameters`` per pose-net row, None without model points) to its network input."""
    inputs, kept, skipped = [], [], []
    for inst in instances:
        obj_id = obj_ids[inst.class_id - 1] if 0 < inst.class_id <= len(obj_ids) else -1
        if obj_id < 0:
            skipped.append(Skipped(obj_id, inst.box, f"class {inst.class_id} is not a known object"))
            continue
        try:
            mask = inst.mask
            if diameters is not None:
                d = diameters[inst.class_id - 1]
                mask = depth_gate(mask, depth_m, d, cfg.depth_gate, cfg.min_points)
                size_gate(mask, depth_m, K, d, cfg.size_gate, cfg.min_points)
            inp = make_pose_input(
                rgb, depth_m, K, mask, n_points=n_points, crop_size=crop_size, min_points=cfg.min_points
            )
        except ValueError as exc:
            skipped.append(Skipped(obj_id, inst.box, str(exc)))
            continue
        inputs.append(inp)
        kept.append(inst)
    batch = collate(inputs, [i.class_id - 1 for i in kept], device=device) if inputs else None
    return CropBatch(kept, inputs, batch, skipped)
