"""Instance identity across frames: each object's published instances keep an id while they are seen.

Per object, a published detection continues the previous frames' instance whose centre is nearest,
within ``gate_m``, each instance taken once (greedy by distance); one without such an instance gets
a new id. An instance unseen for longer than ``grace_s`` is forgotten, and so is every instance of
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


class InstanceIds:
    """Ids of each object's instances from frame to frame (one per node: the ids count up per object)."""

    def __init__(self):
        self._instances: dict[str, list[_Instance]] = {}
        self._next: dict[str, int] = {}
        self._followed: dict[str, int] = {}  # object -> the id its ~/pose follows

    def assign(self, name: str, centres: list[np.ndarray], stamp_s: float, gate_m: float, grace_s: float) -> list[int]:
        """The ids of one frame's published instances of object ``name`` (``centres``: their t_m2c [m])."""
        known = self._instances.get(name, [])
        if known and stamp_s < max(k.seen_s for k in known) - grace_s:
            known = []  # stamps went back: another stream, not the instances seen before
        known = [k for k in known if stamp_s - k.seen_s <= grace_s]
        pairs = sorted(
            (float(np.linalg.norm(np.asarray(c) - k.centre)), i, j)
            for i, c in enumerate(centres)
            for j, k in enumerate(known)
        )
        ids: list[int | None] = [None] * len(centres)
        taken: set[int] = set()
        for dist, i, j in pairs:
            if dist > gate_m or ids[i] is not None or j in taken:
                continue
            ids[i] = known[j].id
            taken.add(j)
        for i in range(len(centres)):
            if ids[i] is None:
                ids[i] = self._next.get(name, 0)
                self._next[name] = ids[i] + 1
        seen = {ids[i]: _Instance(ids[i], np.asarray(centres[i], dtype=np.float64), stamp_s) for i in range(len(ids))}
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
