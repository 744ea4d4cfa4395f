"""Instance identity across frames: each object's published instances keep an id while they are seen.

Per object, a published detection continues one of the previous frames' instances whose centre is
within ``gate_m``: the pairs are taken greedily by the cost ``distance / gate_m + (1 - box IoU)``
(the image boxes of the detection and of the instance's last sighting, when given), each instance
once; so of two instances at a similar distance, the one whose box overlaps more wins (two mugs side
by side whose centres were voted a few centimetres off). A detection without such an instance gets a
new id. An instance unseen for longer than ``grace_s`` is forgotten, and so is every instance of
an object when the stamps jump back (a camera restart or a replayed bag). ``~/<object>/pose`` follows
one id: the one it followed while that is still published, else the most confident one. No rclpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class _Instance:
    id: int
    centre: np.ndarray  # (3,) [m], camera frame, at its last sighting
    seen_s: float  # stamp of its last sighting [s]
    box: tuple | None = None  # its image box (x0, y0, x1, y1) at its last sighting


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
        ``boxes``: their image boxes, for the overlap term)."""
        boxes = boxes if boxes is not None else [None] * len(centres)
        known = self._instances.get(name, [])
        if known and stamp_s < max(k.seen_s for k in known) - grace_s:
            known = []  # stamps went back: another stream, not the instances seen before
        known = [k for k in known if stamp_s - k.seen_s <= grace_s]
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
        self._instances[name] = [*seen.values(), *(k for j, k in enumerate(known) if j not in taken)]
        return ids

    def follow(self, name: str, ids: list[int]) -> int | None:
        """Index in ``ids`` (most confident first) of the instance ``~/<name>/pose`` publishes, or None."""
        if not ids:
            return None
        current = self._followed.get(name)
        index = ids.index(current) if current in ids else 0
        self._followed[name] = ids[index]
        return index
