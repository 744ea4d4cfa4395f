"""Rotation anchors: the finite rotation groups that cover SO(3).

``rotation_anchors(n)`` gives the tetrahedral (12), octahedral (24) or
icosahedral (60) group as an n x 4 tensor of wxyz quaternions with w >= 0.
The network predicts, per anchor, a deviation ``dR_i`` and composes
``R_i = dR_i @ anchor_i`` (the paper's left composition; see docs/geometry.md).

Order is deterministic and independent of how the group was generated: by
rotation angle, then by the quaternion's (x, y, z), so the identity is row 0.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import torch

from .rotations import matrix_to_quaternion

SUPPORTED = (12, 24, 60)
_PHI = (1.0 + math.sqrt(5.0)) / 2.0

# Generators of the icosahedral group (the method's 60 anchors, docs/geometry.md): closing {I}
# under right-multiplication by these two gives all 60 rotations.
_ICO_GENERATORS = (
    np.array([[-_PHI / 2, 1 / (2 * _PHI), -0.5], [-1 / (2 * _PHI), 0.5, _PHI / 2], [0.5, _PHI / 2, -1 / (2 * _PHI)]]),
    np.array([[_PHI / 2, 1 / (2 * _PHI), -0.5], [1 / (2 * _PHI), 0.5, _PHI / 2], [0.5, -_PHI / 2, 1 / (2 * _PHI)]]),
)


def _close(generators: tuple[np.ndarray, ...]) -> list[np.ndarray]:
    """All products of the generators: breadth-first right-multiplication from I."""
    found = [np.eye(3)]
    keys = {tuple(np.round(np.eye(3), 6).ravel())}
    frontier = [np.eye(3)]
    while frontier:
        nxt = []
        for g in frontier:
            for s in generators:
                h = g @ s
                key = tuple(float(v) + 0.0 for v in np.round(h, 6).ravel())  # + 0.0: no -0.0 keys
                if key not in keys:
                    keys.add(key)
                    found.append(h)
                    nxt.append(h)
        frontier = nxt
        if len(found) > 60:
            raise RuntimeError("rotation group closure exceeded 60 elements: generators are wrong")
    return found


def _octahedral() -> list[np.ndarray]:
    """The 24 signed permutation matrices with determinant +1 (rotations of a cube)."""
    out = []
    for perm in ((0, 1, 2), (1, 2, 0), (2, 0, 1), (0, 2, 1), (2, 1, 0), (1, 0, 2)):
        for signs in np.ndindex(2, 2, 2):
            m = np.zeros((3, 3))
            for row, (col, s) in enumerate(zip(perm, signs, strict=True)):
                m[row, col] = -1.0 if s else 1.0
            if np.linalg.det(m) > 0:
                out.append(m)
    return out


def _tetrahedral() -> list[np.ndarray]:
    """The 12 rotations of a regular tetrahedron: cyclic permutations with an even number of sign flips."""
    return [m for m in _octahedral() if np.isclose(np.trace(np.abs(m)), 3.0) or np.isclose(np.trace(np.abs(m)), 0.0)]


def _matrix_to_quat_np(R: np.ndarray) -> np.ndarray:
    return matrix_to_quaternion(torch.from_numpy(R)).numpy().copy()


@cache
def _anchors_np(n: int) -> np.ndarray:
    if n == 60:
        mats = _close(_ICO_GENERATORS)
    elif n == 24:
        mats = _octahedral()
    elif n == 12:
        mats = _tetrahedral()
    else:
        raise ValueError(f"rotation_anchors(n) supports n in {SUPPORTED}, got n={n!r}")
    if len(mats) != n:
        raise RuntimeError(f"built {len(mats)} rotations for the {n}-element group")
    q = _matrix_to_quat_np(np.stack(mats))
    q[np.abs(q) < 1e-12] = 0.0
    # w >= 0 leaves a sign ambiguity for 180-degree rotations (w == 0): make the first
    # non-zero of (x, y, z) positive so the representation is unique.
    for row in q:
        if row[0] == 0.0:
            first = next(v for v in row[1:] if v != 0.0)
            if first < 0:
                row *= -1.0
    angle = 2.0 * np.arctan2(np.linalg.norm(q[:, 1:], axis=1), np.abs(q[:, 0]))
    order = np.lexsort((-q[:, 3].round(9), -q[:, 2].round(9), -q[:, 1].round(9), angle.round(9)))
    return q[order]


def rotation_anchors(n: int = 60, dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    """The n-element rotation group as an n x 4 tensor of (w, x, y, z) quaternions, w >= 0.

    n = 12: tetrahedral, 24: octahedral, 60: icosahedral (nearest-anchor spacing 72
    degrees, covering radius about 44.3 degrees). Row 0 is the identity.
    """
    return torch.as_tensor(_anchors_np(n), dtype=dtype, device=device)
