"""Class-agnostic proposals from the depth alone, named by the segmentation's class probabilities.

The segmentation network cuts its regions along its label boundary: an object partly named as another is cut
in two, and a region that bleeds into a neighbour or the floor hands the pose stage points that are not the
object's. The depth sees whole surfaces instead. :func:`depth_segments` removes the dominant plane (the
support surface: a RANSAC plane fit on a subsample of the points, everything within ``plane_tol`` of it or
behind it), splits the rest at depth jumps (a pixel farther than a neighbour by more than ``rel_jump`` x its
depth is cut, so the nearer surface keeps its rim) and returns the connected regions. :func:`named_segments`
gives each region the object class with the highest mean probability over it (the SegNet's softmax), when
that mean reaches ``min_conf``: a distractor or a patch of floor, which no class claims, is no proposal.
:func:`add_proposals` joins them to the SegNet's instances, leaving out a region that one of them already
covers (mask IoU >= ``dup_iou`` with an instance of its class).

Two proposals of one object then give two detections; ``PosePipeline.estimate`` keeps the more confident of
detections of one object whose centres are closer than ``DUPLICATE_DIAMETERS`` x its diameter.

No ROS, no torch: numpy and OpenCV on the frame's arrays, deterministic for a given ``seed``.
"""

from __future__ import annotations

import cv2
import numpy as np

from .segnet import Instance

DUPLICATE_DIAMETERS = 0.3  # detections of one object closer than this x its diameter are one object


def _support_plane(points: np.ndarray, rng: np.random.Generator, iters: int, tol: float):
    """(unit normal towards the camera, offset) of the plane with the most of ``points`` within ``tol``."""
    best, best_n = None, 0
    n = len(points)
    for _ in range(iters):
        a, b, c = points[rng.integers(0, n, 3)]
        normal = np.cross(b - a, c - a)
        length = np.linalg.norm(normal)
        if length < 1e-12:
            continue
        normal /= length
        offset = -float(normal @ a)
        inliers = int(np.count_nonzero(np.abs(points @ normal + offset) < tol))
        if inliers > best_n:
            best, best_n = (normal, offset), inliers
    if best is None:
        return None
    normal, offset = best
    if normal[2] > 0:  # the camera looks along +z: the side facing it has a negative z component
        normal, offset = -normal, -offset
    return normal, offset


def depth_segments(
    depth_m: np.ndarray,
    K: np.ndarray,
    min_area: int = 100,
    rel_jump: float = 0.03,
    plane_tol: float = 0.01,
    plane_iters: int = 150,
    sample: int = 3000,
    seed: int = 0,
) -> list[tuple[np.ndarray, tuple[int, int, int, int], int]]:
    """(mask H x W bool, box x0 y0 x1 y1 exclusive, area) of each region of the depth above the support plane,
    split at depth jumps; regions under ``min_area`` pixels are dropped."""
    H, W = depth_m.shape
    valid = depth_m > 0
    if np.count_nonzero(valid) < 3:
        return []
    v, u = np.mgrid[0:H, 0:W]
    z = depth_m.astype(np.float64)
    points = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], -1)
    rng = np.random.default_rng(seed)
    measured = points[valid]
    plane = _support_plane(
        measured[rng.integers(0, len(measured), min(sample, len(measured)))], rng, plane_iters, plane_tol
    )
    fg = valid.copy()
    if plane is not None:
        normal, offset = plane
        fg &= points @ normal + offset > plane_tol  # in front of the plane, off it
    padded = np.pad(z, 1, mode="edge")
    jump = np.zeros_like(valid)
    for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0)):
        near = padded[1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W]
        jump |= (near > 0) & (z - near > rel_jump * z)  # the far side of a jump: the near surface stays whole
    fg &= ~jump
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg.astype(np.uint8), connectivity=4)
    out = []
    for i in range(1, n):
        x, y, w, h, area = (int(s) for s in stats[i])
        if area >= min_area:
            out.append((labels == i, (x, y, x + w, y + h), area))
    return out


def named_segments(
    segments, probs: np.ndarray, min_conf: float, instances: list[Instance] = (), top_k: int = 1, cover_iou=0.5
) -> list[Instance]:
    """Each segment as an Instance of the object class (1..C-1 of ``probs``, C x H x W softmax) with the
    highest mean probability over it, scored by that mean; a segment no class reaches ``min_conf`` on is left
    out.

    ``top_k`` > 1: a segment that none of ``instances`` covers (mask IoU >= ``cover_iou``, any class) is the
    region that the segmentation missed or mislabelled. It becomes ``top_k`` Instances of one group, its
    ``top_k`` most probable classes whatever their probability, and the pose stage keeps the class whose pose
    explains it best (``PosePipeline.estimate``). Their score is the segment's objectness (1 - its mean
    background probability), the same for each: the segmentation says how sure it is that an object is there,
    and the fit says which."""
    out = []
    group = 0
    for mask, (x0, y0, x1, y1), area in segments:
        sub = mask[y0:y1, x0:x1]
        mean = probs[1:, y0:y1, x0:x1][:, sub].mean(1)
        box = (x0, y0, x1, y1)
        if top_k > 1:
            seg = Instance(0, mask, box, 0.0, area)
            if not any(mask_iou(i, seg) >= cover_iou for i in instances):
                objectness = 1.0 - float(probs[0, y0:y1, x0:x1][sub].mean())
                for c in np.argsort(-mean)[:top_k]:
                    out.append(Instance(int(c) + 1, mask, box, objectness, area, group))
                group += 1
                continue
        c = int(np.argmax(mean))
        if mean[c] >= min_conf:
            out.append(Instance(c + 1, mask, box, float(mean[c]), area))
    return out


def mask_iou(a: Instance, b: Instance) -> float:
    x0, y0 = max(a.box[0], b.box[0]), max(a.box[1], b.box[1])
    x1, y1 = min(a.box[2], b.box[2]), min(a.box[3], b.box[3])
    if x1 <= x0 or y1 <= y0:
        return 0.0
    inter = int(np.count_nonzero(a.mask[y0:y1, x0:x1] & b.mask[y0:y1, x0:x1]))
    return inter / (a.area + b.area - inter) if inter else 0.0


def surest_of_groups(detections: list, groups: list[int], score) -> list:
    """Of each group's detections (``groups[i]`` >= 0: detection i's group) the one with the highest
    ``score(d)``; detections of no group (-1) all stay, in order."""
    best: dict[int, int] = {}
    for i, (d, g) in enumerate(zip(detections, groups, strict=True)):
        if g >= 0 and (g not in best or score(d) > score(detections[best[g]])):
            best[g] = i
    keep = set(best.values())
    return [d for i, (d, g) in enumerate(zip(detections, groups, strict=True)) if g < 0 or i in keep]


def add_proposals(instances: list[Instance], segments: list[Instance], dup_iou: float = 0.8) -> list[Instance]:
    """``instances`` and then each segment that no instance of its class covers (mask IoU >= ``dup_iou``)."""
    extra = [s for s in segments if not any(i.class_id == s.class_id and mask_iou(i, s) >= dup_iou for i in instances)]
    return list(instances) + extra


def one_per_object(detections: list, diameters: dict[int, float], score) -> list:
    """Of detections of one object whose centres are closer than DUPLICATE_DIAMETERS x its diameter, the one
    with the highest ``score(d)``; the order of the rest is kept."""
    keep: list = []
    for d in sorted(detections, key=lambda d: -score(d)):
        limit = DUPLICATE_DIAMETERS * diameters[d.obj_id]
        if not any(k.obj_id == d.obj_id and np.linalg.norm(k.t_m2c - d.t_m2c) < limit for k in keep):
            keep.append(d)
    kept = {id(d) for d in keep}
    return [d for d in detections if id(d) in kept]
