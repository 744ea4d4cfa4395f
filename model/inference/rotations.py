"""Batched rotation math in torch.

Conventions, the package's one set (msg_adapters/rotation.py is the numpy twin
used at the ROS boundary):

* Quaternions are ``(w, x, y, z)``, real part first, Hamilton product, and
  :func:`standardize_quaternion` makes ``w >= 0``: q and -q are one rotation.
* Rotation matrices act on column vectors: ``x_cam = R_m2c @ x_model + t_m2c``.
* Shapes: ``(..., 4)`` quaternions and ``(..., 3, 3)`` matrices; leading batch
  dimensions pass through and broadcast.
* Angles are radians.
"""

from __future__ import annotations

import torch


def _check_quat(q: torch.Tensor) -> None:
    if q.shape[-1] != 4:
        raise ValueError(f"Invalid quaternion shape {tuple(q.shape)}; expected (..., 4).")


def _check_matrix(R: torch.Tensor) -> None:
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"Invalid rotation matrix shape {tuple(R.shape)}; expected (..., 3, 3).")


def standardize_quaternion(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) -> the same rotations with w >= 0."""
    _check_quat(q)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b of (..., 4) wxyz quaternions: the rotation b, then a."""
    _check_quat(a)
    _check_quat(b)
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def quaternion_conjugate(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) -> conjugate; the inverse rotation for unit quaternions."""
    _check_quat(q)
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) wxyz quaternions of any non-zero norm -> (..., 3, 3) rotation matrices."""
    _check_quat(q)
    w, x, y, z = torch.nn.functional.normalize(q, dim=-1).unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape((*q.shape[:-1], 3, 3))


def _sqrt_positive_part(x: torch.Tensor) -> torch.Tensor:
    """sqrt(max(x, 0)) with a zero (not NaN) gradient at x <= 0."""
    out = torch.zeros_like(x)
    pos = x > 0
    out[pos] = torch.sqrt(x[pos])
    return out


def matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 4) unit wxyz quaternions with w >= 0.

    Every candidate denominator is formed and the best-conditioned one is picked
    per element (Shepperd), so results stay exact near 180 degrees.
    """
    _check_matrix(R)
    m = R.reshape((*R.shape[:-2], 9))
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m.unbind(-1)
    q_abs = _sqrt_positive_part(
        torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1)
    )  # 2|q_k|
    # Row k: 4 * q_k * q, written from pivot component k.
    cands = torch.stack(
        [
            torch.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], dim=-1),
            torch.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], dim=-1),
        ],
        dim=-2,
    )
    cands = cands / (2.0 * q_abs[..., None].clamp_min(0.1))
    best = q_abs.argmax(dim=-1)
    q = torch.gather(cands, -2, best[..., None, None].expand((*best.shape, 1, 4))).squeeze(-2)
    return standardize_quaternion(torch.nn.functional.normalize(q, dim=-1))


def quaternion_angle(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """Geodesic angle [rad] in [0, pi] between the rotations of (..., 4) quaternions.

    Uses 2 atan2(|v|, |w|) of the relative rotation: exact at 0 and at pi, where
    acos of a clamped dot product loses half the digits.
    """
    rel = quaternion_multiply(quaternion_conjugate(q1), q2)
    return 2.0 * torch.atan2(torch.linalg.vector_norm(rel[..., 1:], dim=-1), rel[..., 0].abs())


def rotvec_to_matrix(w: torch.Tensor) -> torch.Tensor:
    """Rotation vectors (..., 3) [rad, axis x angle] -> (..., 3, 3) matrices (Rodrigues)."""
    z = torch.zeros_like(w[..., 0])
    x, y, zz = w.unbind(-1)
    skew = torch.stack([z, -zz, y, zz, z, -x, -y, x, z], dim=-1).reshape(*w.shape[:-1], 3, 3)
    th = w.norm(dim=-1).clamp(min=1e-12)[..., None, None]
    Kx = skew / th
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(Kx)
    return eye + torch.sin(th) * Kx + (1 - torch.cos(th)) * (Kx @ Kx)


def matrix_to_rotvec(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 3) rotation vectors [rad, axis x angle], angle in [0, pi].

    From the skew part (sin(angle) x axis) and the trace (cos(angle)): a few operations, exact from 0 to
    well past a right angle; where any angle is near a half turn (cos < -0.9), whose skew part vanishes,
    by the quaternion (Shepperd) for all."""
    _check_matrix(R)
    cos = (R.diagonal(dim1=-2, dim2=-1).sum(-1, keepdim=True) - 1.0) / 2.0
    if bool((cos < -0.9).any()):
        q = matrix_to_quaternion(R)  # w >= 0
        v = q[..., 1:]
        s = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
        return v * (2.0 * torch.atan2(s, q[..., :1]) / s.clamp(min=1e-12))
    v = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1) / 2.0
    s = torch.linalg.vector_norm(v, dim=-1, keepdim=True)  # sin(angle)
    return v * (torch.atan2(s, cos) / s.clamp(min=1e-12))


def geodesic_angle(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Geodesic angle [rad] in [0, pi] between (..., 3, 3) rotation matrices.

    atan2(sin, cos) of the relative rotation R1^T R2, accurate over the whole range.
    """
    _check_matrix(R1)
    _check_matrix(R2)
    rel = R1.transpose(-1, -2) @ R2
    cos = (rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    axis = torch.stack(
        [rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0], rel[..., 1, 0] - rel[..., 0, 1]], dim=-1
    )
    sin = torch.linalg.vector_norm(axis, dim=-1) / 2.0
    return torch.atan2(sin, cos)
