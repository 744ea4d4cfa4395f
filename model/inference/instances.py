"""Instance identity across frames: each object's published instances keep an id while they are seen.

Per object, a published detection continues one of the previous frames' instances whose centre is
within ``gate_m``: the pairs are taken greedily by the cost ``distance / gate_m + (1 - box IoU)``
(the image boxes of the detection and of the instance's last sighting, when given), each instance
once; so of two instances at a similar distance, the one whose box overlaps more wins (two mugs side
by side whose centres were voted a few centimetres off). A detection without such an instance gets a
new id. An instance missing from the frames for longer than ``grace_s`` (from the first frame that
did not show it: a gap between two frames, such as a detection that took longer, does not count) is
forgotten, and so is every instance of an object when the stamps jump back (a camera restart or a
replayed bag). ``~/<object>/pose`` follows one id: the one it followed while that is still published,
else the most confident one.

``merge`` brings a detection of an earlier frame onto the tracks of this one (mode track). No rclpy.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from model.inference.symmetry import canonical, nearest_equivalent, rotation_angle_deg


@dataclass
class _Instance:
    id: int
    centre: np.ndarray  # (3,) [m], camera frame, at its last sighting
    seen_s: float  # stamp of its last sighting [s]
    box: tuple | None = None  # its image box (x0, y0, x1, y1) at its last sighting
    missed_s: float | None = None  # stamp of the first frame since that did not show it


def box_iou(a, b) -> float:
    """IoU of two (x0, y0, x1, y1) boxes, exclusive ends; 0 when either is missing."""
    if a is None or b is None:
        return 0.0
    w, h = min(a[2], b[2]) - max(a[0], b[0]), min(a[3], b[3]) - max(a[1], b[1])
    if w <= 0 or h <= 0:
        return 0.0
    inter = w * h
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


class InstanceIds:
    """Ids of each object's instances from frame to frame (one per node: the ids count up per object)."""

    def __init__(self):
        self._instances: dict[str, list[_Instance]] = {}
        self._next: dict[str, int] = {}
        self._followed: dict[str, int] = {}  # object -> the id its ~/pose follows

    def assign(
        self,
        name: str,
        centres: list[np.ndarray],
        stamp_s: float,
        gate_m: float,
        grace_s: float,
        boxes: list[tuple] | None = None,
    ) -> list[int]:
        """The ids of one frame's published instances of object ``name`` (``centres``: their t_m2c [m];
        ``boxes``: their image boxes, for the overlap term). Called on every frame, also with no instance."""
        boxes = boxes if boxes is not None else [None] * len(centres)
        known = self._instances.get(name, [])
        if known and stamp_s < max(k.seen_s for k in known) - grace_s:
            known = []  # stamps went back: another stream, not the instances seen before
        known = [k for k in known if k.missed_s is None or stamp_s - k.missed_s <= grace_s]
        pairs = []
        for i, c in enumerate(centres):
            for j, k in enumerate(known):
                dist = float(np.linalg.norm(np.asarray(c) - k.centre))
                if dist <= gate_m:
                    pairs.append((dist / max(gate_m, 1e-9) + 1.0 - box_iou(boxes[i], k.box), i, j))
        ids: list[int | None] = [None] * len(centres)
        taken: set[int] = set()
        for _, i, j in sorted(pairs):
            if ids[i] is not None or j in taken:
                continue
            ids[i] = known[j].id
            taken.add(j)
        for i in range(len(centres)):
            if ids[i] is None:
                ids[i] = self._next.get(name, 0)
                self._next[name] = ids[i] + 1
        seen = {
            ids[i]: _Instance(ids[i], np.asarray(centres[i], dtype=np.float64), stamp_s, boxes[i])
            for i in range(len(ids))
        }
        missed = [k for j, k in enumerate(known) if j not in taken]
        for k in missed:
            k.missed_s = stamp_s if k.missed_s is None else k.missed_s
        self._instances[name] = [*seen.values(), *missed]
        return ids

    def follow(self, name: str, ids: list[int]) -> int | None:
        """Index in ``ids`` (most confident first) of the instance ``~/<name>/pose`` publishes, or None."""
        if not ids:
            return None
        current = self._followed.get(name)
        index = ids.index(current) if current in ids else 0
        self._followed[name] = ids[index]
        return index


AGREE_DIAMETERS, AGREE_DEG = 0.05, 10.0  # a detection this near a held track does not move it


def _agree(R: np.ndarray, t: np.ndarray, track, diameter: float) -> bool:
    """Whether pose (R, t) is within AGREE_DIAMETERS of the track's centre and AGREE_DEG of its rotation."""
    near = np.linalg.norm(t - track.t_m2c) <= AGREE_DIAMETERS * diameter
    return bool(near and rotation_angle_deg(track.R_m2c, R) <= AGREE_DEG)


def moved(d, then, now) -> tuple[np.ndarray, np.ndarray]:
    """Detection ``d``'s pose moved by a track's motion in the camera frame from pose ``then`` to pose ``now``."""
    M = now.R_m2c @ then.R_m2c.T
    return M @ d.R_m2c, M @ (d.t_m2c - then.t_m2c) + now.t_m2c


def merge(
    detections: list,
    then: list,
    now: list,
    diameters,
    symmetry_of,
    gate: float,
    lost: list = (),
    publishable: Callable[[object], bool] | None = None,
) -> list:
    """Detections of a frame as tracks on this one: ``then`` and ``now`` are (key, Detection) lists of the
    tracks held on the detection's frame and on this one (the same when this frame was detected itself);
    ``diameters[row]`` and ``symmetry_of(row)`` (discrete rotations, continuous axis) per object row,
    ``gate`` in diameters, ``lost``: the last poses of tracks lost lately.

    A detection continues the track of its object nearest it on its frame, within the gate. When that
    track's own pose won the verification there (``from_prior``), or the detection moved by the track's
    motion since lies within AGREE_DIAMETERS and AGREE_DEG of the track's pose now, the track keeps its pose
    (steadier than a fresh detection, and no flip) and takes the detection's scores. Otherwise the detection
    corrects it: its pose moved by the track's motion since, as the symmetric equivalent nearest the track's
    pose now. A detection that continues no held track is moved by the motion of the held track nearest it,
    as the equivalent nearest a track lost near it lately, else the canonical one (model/inference/symmetry.py).
    Tracks that no detection continues are dropped: the detection decides what is there.

    ``publishable`` (the publish thresholds' test, when given): a detection that would not be published
    changes no track. The track it continues goes on as it is, its pose and its scores: the detection's
    scores describe its instance's mask on this image (a partial one scores low), not the track's pose, which
    is checked against the depth on every frame; dropping it for them lost right tracks (docs/tracking.md)."""
    from dataclasses import replace

    was, is_ = dict(then), dict(now)
    both = [k for k in was if k in is_]
    taken: set = set()
    out = []
    if publishable is not None:  # a publishable detection continues its track before one that is not
        detections = sorted(detections, key=lambda d: not publishable(d))
    for d in detections:
        row = d.class_idx
        gate_m = gate * diameters[row]
        disc, axis = symmetry_of(row)
        near = sorted(
            (float(np.linalg.norm(was[k].t_m2c - d.t_m2c)), k)
            for k in both
            if k not in taken and was[k].class_idx == row
        )
        key = near[0][1] if near and near[0][0] <= gate_m else None
        if key is not None:
            taken.add(key)
            c = is_[key]
            if publishable is not None and not publishable(d):
                out.append(c)  # a detection below the thresholds: the track as it is
                continue
            R, t = moved(d, was[key], c)
            R = nearest_equivalent(R, c.R_m2c, disc, axis)
            if d.from_prior or _agree(R, t, c, diameters[row]):
                R, t = c.R_m2c, c.t_m2c
                d = replace(
                    d,
                    fit_residual_m=c.fit_residual_m,
                    valid_points=c.valid_points,
                    covariance=c.covariance,
                    covariance_features=c.covariance_features,
                )
            out.append(replace(d, R_m2c=R, t_m2c=t))
            continue
        ref = min(both, key=lambda k: float(np.linalg.norm(was[k].t_m2c - d.t_m2c)), default=None)
        R, t = moved(d, was[ref], is_[ref]) if ref is not None else (d.R_m2c, d.t_m2c)
        if disc or axis is not None:
            prev = min(
                (p for p in lost if p.class_idx == row), key=lambda p: float(np.linalg.norm(p.t_m2c - t)), default=None
            )
            if prev is not None and np.linalg.norm(prev.t_m2c - t) <= gate_m:
                R = nearest_equivalent(R, prev.R_m2c, disc, axis)
            else:
                R = canonical(R, disc, axis)
        out.append(replace(d, R_m2c=R, t_m2c=t))
    return out
