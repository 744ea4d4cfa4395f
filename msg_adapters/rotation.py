"""Numpy rotation helpers used at the ROS boundary.

Package-wide convention (stated once here, repeated in model/): quaternions are
``(w, x, y, z)``, real part first, with ``w >= 0``; rotation matrices act on
column vectors, ``x_cam = R_m2c @ x_model + t_m2c``. ROS's ``(x, y, z, w)``
order exists only in :mod:`msg_adapters.poses`.

No ROS imports here: anything may use these.
"""

from __future__ import annotations

import numpy as np


def standardize_quaternion(q: np.ndarray) -> np.ndarray:
    """(..., 4) wxyz -> the same rotations with w >= 0 (q and -q are one rotation)."""
    q = np.asarray(q, dtype=np.float64)
    return np.where(q[..., :1] < 0, -q, q)


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (w, x, y, z), w >= 0.

    Takes the largest of the four candidate denominators (Shepperd's method), so it
    stays accurate near 180 degrees where the trace formula loses all precision.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"Invalid rotation matrix shape {R.shape}.")
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    # 4*q_k^2 for k = w, x, y, z; clamped: rounding can make a tiny one negative.
    sq = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1)
    sq = np.sqrt(np.maximum(sq, 0.0))  # 2*|q_k|
    # Each row of `cands` is 4*q_k*q expressed from one pivot component k.
    r = R
    wx, wy, wz = r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]
    xy, xz, yz = r[..., 1, 0] + r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0], r[..., 2, 1] + r[..., 1, 2]
    s2 = sq**2
    cands = np.stack(
        [
            np.stack([s2[..., 0], wx, wy, wz], -1),
            np.stack([wx, s2[..., 1], xy, xz], -1),
            np.stack([wy, xy, s2[..., 2], yz], -1),
            np.stack([wz, xz, yz, s2[..., 3]], -1),
        ],
        axis=-2,
    )
    best = np.argmax(sq, axis=-1)
    q = np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return standardize_quaternion(q)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z), any norm > 0 -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"Invalid quaternion shape {q.shape}.")
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def is_rotation_matrix(R: np.ndarray, atol: float = 1e-4) -> bool:
    """True for a finite 3x3 matrix with R R^T = I and det R = +1 (within atol)."""
    R = np.asarray(R, dtype=np.float64)
    return (
        R.shape == (3, 3)
        and bool(np.all(np.isfinite(R)))
        and np.allclose(R @ R.T, np.eye(3), atol=atol)
        and abs(np.linalg.det(R) - 1.0) < atol * 10
    )
