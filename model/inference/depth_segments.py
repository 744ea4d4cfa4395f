"""Class-agnostic proposals from the depth alone, named by the segmentation's class probabilities.

The segmentation network cuts its regions along its label boundary: an object partly named as another is cut
in two, and a region that bleeds into a neighbour or the floor hands the pose stage points that are not the
object's. The depth sees whole surfaces instead. :func:`depth_segments` removes the dominant plane (the
support surface: a RANSAC plane fit on a subsample of the points, everything within ``plane_tol`` of it or
behind it), splits the rest at depth jumps (a pixel farther than a neighbour by more than ``rel_jump`` x its
depth is cut, so the nearer surface keeps its rim) and returns the connected regions. :func:`named_segments`
keeps the regions that no SegNet instance covers (what it missed, or cut up and mislabelled) and names them:
by the class with the highest mean SegNet probability over the region, or, with ``top_k`` > 1, as each of its
``top_k`` most probable classes in one group, of which the pose stage keeps the surest
(:func:`surest_of_groups`): where the segmentation cannot name a region, the fit of each candidate's model at
its pose does.

:func:`support_plane` gives that plane alone, for the verification's support term (refine.py): no pose
puts its object through the table.

A SegNet fragment and the region around it can still give two detections of one object;
``PosePipeline.estimate`` keeps the more confident of detections of one object whose centres are closer than
``DUPLICATE_DIAMETERS`` x its diameter (:func:`one_per_object`).

No ROS, no torch: numpy and OpenCV on the frame's arrays, deterministic for a given ``seed``.
"""

from __future__ import annotations

import cv2
import numpy as np

from .segnet import Instance

DUPLICATE_DIAMETERS = 0.3  # detections of one object closer than this x its diameter are one object


def _support_plane(points: np.ndarray, rng: np.random.Generator, iters: int, tol: float):
    """(unit normal towards the camera, offset) of the plane with the most of ``points`` within ``tol``: ``iters``
    planes through three random points, scored at once."""
    if len(points) < 3:
        return None
    a, b, c = (points[rng.integers(0, len(points), iters)] for _ in range(3))
    normal = np.cross(b - a, c - a)
    length = np.linalg.norm(normal, axis=1)
    ok = length > 1e-12
    if not ok.any():
        return None
    normal = normal[ok] / length[ok, None]
    offset = -np.einsum("ij,ij->i", normal, a[ok])
    inliers = np.count_nonzero(np.abs(points @ normal.T + offset) < tol, axis=0)
    k = int(np.argmax(inliers))
    normal, offset = normal[k], float(offset[k])
    if normal[2] > 0:  # the camera looks along +z: the side facing it has a negative z component
        normal, offset = -normal, -offset
    return normal, offset


def _sampled_points(depth_m: np.ndarray, K: np.ndarray, rng: np.random.Generator, sample: int) -> np.ndarray:
    """``sample`` points (drawn with replacement) of the valid depth pixels, camera frame [m]: n x 3 float64."""
    W = depth_m.shape[1]
    idx = np.flatnonzero(depth_m > 0)
    idx = idx[rng.integers(0, len(idx), min(sample, len(idx)))]
    r, c = np.divmod(idx, W)
    z = depth_m.ravel()[idx].astype(np.float64)
    return np.stack([(c - K[0, 2]) / K[0, 0] * z, (r - K[1, 2]) / K[1, 1] * z, z], -1)


def support_plane(
    depth_m: np.ndarray,
    K: np.ndarray,
    plane_tol: float = 0.01,
    plane_iters: int = 150,
    sample: int = 3000,
    seed: int = 0,
    min_inliers: float = 0.2,
) -> tuple[np.ndarray, float] | None:
    """(unit normal towards the camera, offset [m]) of the dominant plane of the depth (the support surface:
    RANSAC over ``sample`` points, as :func:`depth_segments` finds it), or None when fewer than ``min_inliers``
    of the points lie within ``plane_tol`` of it (no surface dominates the view)."""
    if np.count_nonzero(depth_m > 0) < 3:
        return None
    rng = np.random.default_rng(seed)
    points = _sampled_points(depth_m, K, rng, sample)
    plane = _support_plane(points, rng, plane_iters, plane_tol)
    if plane is None or np.mean(np.abs(points @ plane[0] + plane[1]) < plane_tol) < min_inliers:
        return None
    return plane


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
    z = depth_m.astype(np.float32)
    ray_u = ((np.arange(W, dtype=np.float32) - K[0, 2]) / K[0, 0])[None, :]  # x / z of each column
    ray_v = ((np.arange(H, dtype=np.float32) - K[1, 2]) / K[1, 1])[:, None]  # y / z of each row
    plane = support_plane(depth_m, K, plane_tol, plane_iters, sample, seed, min_inliers=0.0)
    fg = valid.copy()
    if plane is not None:
        (nx, ny, nz), offset = plane
        height = z * (nx * ray_u + ny * ray_v + nz) + offset  # signed distance of each pixel's point from the plane
        fg &= height > plane_tol  # in front of the plane, off it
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


def class_means(probs: np.ndarray, mask: np.ndarray, box) -> np.ndarray:
    """The mean probability of each object class (1..C-1 of ``probs``, C x H x W softmax) over ``mask``
    (H x W bool, inside ``box``): entry k is class k + 1's."""
    x0, y0, x1, y1 = box
    return probs[1:, y0:y1, x0:x1][:, mask[y0:y1, x0:x1]].mean(1)


def named_segments(
    segments,
    probs: np.ndarray,
    min_conf: float,
    instances: list[Instance] = (),
    top_k: int = 1,
    cover_iou: float = 0.5,
    sure_score: float = 0.8,
    sure_cover: float = 0.8,
    min_objectness: float = 0.0,
) -> list[Instance]:
    """Proposals of the segments that ``instances`` (the segmentation's) leave out.

    - A segment that an instance covers (mask IoU >= ``cover_iou``, any class) is an object that the
      segmentation proposes already: no proposal. Posing it again costs a full pose estimate, on every frame.
    - So is one that lies for ``sure_cover`` or more inside instances scored ``sure_score`` or more: touching
      objects in one depth region, each proposed whole.
    - Any other is a region that the segmentation missed, or cut up and mislabelled. With ``top_k`` = 1 it is
      an Instance of the object class (1..C-1 of ``probs``, C x H x W softmax) with the highest mean probability
      over it, scored by that mean, when that reaches ``min_conf`` (a distractor or a patch of floor, which no
      class claims, is no proposal). With ``top_k`` > 1 it is ``top_k`` Instances of one group, its most probable
      classes whatever their probability, each scored by the segment's objectness (1 - its mean background
      probability): the segmentation says how sure it is that an object is there, and the pose stage keeps the
      class whose pose explains the segment best (``PosePipeline.estimate``). A segment whose objectness is under
      ``min_objectness`` is no proposal (a distractor, the floor: posing it would cost ``top_k`` estimates)."""
    out = []
    group = 0
    sure = np.zeros(probs.shape[1:], bool)
    for i in instances:
        if i.score >= sure_score:
            sure |= i.mask
    for mask, (x0, y0, x1, y1), area in segments:
        box = (x0, y0, x1, y1)
        seg = Instance(0, mask, box, 0.0, area)
        if any(mask_iou(i, seg) >= cover_iou for i in instances):
            continue
        sub = mask[y0:y1, x0:x1]
        if np.count_nonzero(sure[y0:y1, x0:x1] & sub) >= sure_cover * area:
            continue
        mean = class_means(probs, mask, box)
        if top_k > 1:
            objectness = 1.0 - float(probs[0, y0:y1, x0:x1][sub].mean())
            if objectness < min_objectness:
                continue
            out.extend(Instance(int(c) + 1, mask, box, objectness, area, group) for c in np.argsort(-mean)[:top_k])
            group += 1
            continue
        c = int(np.argmax(mean))
        if mean[c] >= min_conf:
            out.append(Instance(c + 1, mask, box, float(mean[c]), area))
    return out


def other_classes(instances: list[Instance], probs: np.ndarray, top_k: int, below: float = 1.0, first_group: int = 0):
    """``instances`` (the segmentation's) with each one scored under ``below`` made a group: itself and its
    ``top_k`` - 1 next most probable classes (mean probability over its mask of ``probs``, C x H x W softmax),
    each scored by that mean, so that ``min_seg_score`` and the confidence see how sure the segmentation is of
    that object. The pose stage keeps the member whose pose explains the region best
    (``PosePipeline.estimate``): a region the segmentation found but named wrong. Groups are numbered from
    ``first_group``."""
    if top_k <= 1:
        return list(instances)
    out, group = [], first_group
    for i in instances:
        if i.score >= below:
            out.append(i)
            continue
        mean = class_means(probs, i.mask, i.box)
        others = [int(c) + 1 for c in np.argsort(-mean) if int(c) + 1 != i.class_id][: top_k - 1]
        out.append(i._replace(group=group))
        out.extend(i._replace(class_id=c, score=float(mean[c - 1]), group=group) for c in others)
        group += 1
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
