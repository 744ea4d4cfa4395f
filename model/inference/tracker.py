"""Tracking: follow each detected instance from its previous pose on the next frame, without the networks.

Per track, on a new depth frame:

1. **Region.** The model points, posed at the track's last pose, are projected into the image; the
   depth readings inside their box (grown by ``TrackConfig.margin_px``) whose back-projected points lie
   within ``TrackConfig.gate`` diameters of the last centre are the track's observed points (at most
   ``n_points``, taken evenly). Nothing is segmented: the 3D gate keeps out the floor and neighbours
   farther than the object's own size.
2. **ICP** from the last pose (model/inference/refine.py's point-to-plane ICP, ``icp_iters`` steps).
3. **Checks**, each in object diameters or fractions, so one setting serves every object:
   the fit residual (mean observed-to-model distance), the fraction of observed points the posed
   model explains (``inlier_fraction``), the fraction of model points in front of the observed depth
   (free space: the camera saw through where the pose puts surface), and how many points were found.
   A track that fails one is lost: the caller runs detection again.
4. **Symmetry.** Among the object's symmetric equivalents of the new pose, the one nearest the last
   pose is kept (``nearest_equivalent``), so a symmetric object does not flip while it does not move.
   A new track starts from ``canonical`` (the equivalent whose model axes are nearest the camera's).

Batched over the tracks of a frame, on the device the pipeline runs on. No rclpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .refine import _nearest, free_space_violation, icp, point_spacing, surface_fit


@dataclass(frozen=True)
class TrackConfig:
    model_points: int = 512  # model points per object (ICP on 256 leaves ~2 mm of bias on a small box)
    icp_iters: int = 5
    trunc: float = 0.01  # [m] ICP pairs farther apart than this are ignored
    n_points: int = 400  # observed points per track at most
    margin_px: int = 8  # the projected model's box is grown by this much to look for the object
    gate: float = 0.75  # observed points farther than this many diameters from the last centre are not its
    min_points: int = 50  # a track with fewer observed points is lost (left the view, hidden)
    max_residual: float = 0.03  # lost when the mean observed-to-model distance exceeds this many diameters
    min_inlier_fraction: float = 0.6  # lost when the posed model explains fewer of the observed points
    max_free_space: float = 0.25  # lost when more of the posed model lies in front of the observed depth
    free_space_tol: float = 0.01  # [m]


@dataclass
class TrackResult:
    """One track's step: its new pose, the checks, and whether it is still held (``lost`` None)."""

    R_m2c: np.ndarray
    t_m2c: np.ndarray
    points: int  # observed points used
    residual: float  # in diameters
    inlier_fraction: float
    free_space: float
    lost: str | None  # why the track is lost, or None


def _rotvec_about(axis: np.ndarray, phi: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(phi) * K + (1 - math.cos(phi)) * K @ K


def _best_about_axis(M: np.ndarray, axis: np.ndarray) -> float:
    """The angle phi that maximises trace(M Rot(axis, phi))."""
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return math.atan2(float(np.trace(M @ K)), float(np.trace(M) - a @ M @ a))


def _rotation(S) -> np.ndarray:
    """A symmetry's rotation: from a 3 x 3, a 4 x 4 or 16 row-major numbers."""
    S = np.asarray(S, dtype=np.float64)
    return S if S.shape == (3, 3) else S.reshape(4, 4)[:3, :3]


def equivalents(R: np.ndarray, discrete) -> list[np.ndarray]:
    """R and its discrete symmetric equivalents R S (``discrete``: model-frame 3 x 3, 4 x 4 or 16 numbers)."""
    R = np.asarray(R, dtype=np.float64)
    return [R] + [R @ _rotation(S) for S in discrete]


def nearest_equivalent(R: np.ndarray, R_ref: np.ndarray, discrete=(), axis=None) -> np.ndarray:
    """Of the poses equivalent to R under the object's symmetries, the one nearest (in angle) to ``R_ref``.

    About a continuous ``axis`` (model frame) the best turn is found in closed form. Symmetries given with a
    translation (BOP's offsets) keep their rotation only: the model frame here is the box centre, where
    the offsets of the declared symmetries are zero."""
    best, best_tr = R, -np.inf
    for E in equivalents(R, discrete):
        if axis is not None:
            E = E @ _rotvec_about(np.asarray(axis, dtype=np.float64), _best_about_axis(R_ref.T @ E, np.asarray(axis)))
        tr = float(np.trace(R_ref.T @ E))
        if tr > best_tr + 1e-12:
            best, best_tr = E, tr
    return best


def canonical(R: np.ndarray, discrete=(), axis=None) -> np.ndarray:
    """The equivalent of R whose model axes are nearest the camera's (nearest the identity): the choice of a
    new track, so that the same view of a symmetric object always gets the same pose."""
    return nearest_equivalent(R, np.eye(3), discrete, axis)


def region_points(
    depth: torch.Tensor,
    K: torch.Tensor,
    model: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    diameter: float,
    cfg: TrackConfig,
) -> torch.Tensor:
    """The observed points (P x 3 [m], camera frame) of one track: see the module docstring, step 1."""
    H, W = depth.shape
    posed = model @ R.T + t
    z = posed[:, 2].clamp(min=1e-6)
    u = K[0, 0] * posed[:, 0] / z + K[0, 2]
    v = K[1, 1] * posed[:, 1] / z + K[1, 2]
    ok = posed[:, 2] > 1e-6
    if not bool(ok.any()):
        return depth.new_zeros((0, 3))
    u0 = max(0, int(u[ok].min()) - cfg.margin_px)
    v0 = max(0, int(v[ok].min()) - cfg.margin_px)
    u1 = min(W, int(u[ok].max()) + cfg.margin_px + 1)
    v1 = min(H, int(v[ok].max()) + cfg.margin_px + 1)
    if u1 <= u0 or v1 <= v0:
        return depth.new_zeros((0, 3))
    d = depth[v0:v1, u0:u1]
    vv, uu = torch.nonzero(d > 0, as_tuple=True)
    zz = d[vv, uu]
    x = (uu.to(depth.dtype) + u0 - K[0, 2]) / K[0, 0] * zz
    y = (vv.to(depth.dtype) + v0 - K[1, 2]) / K[1, 1] * zz
    pts = torch.stack([x, y, zz], -1)
    pts = pts[(pts - t).norm(dim=-1) <= cfg.gate * diameter]
    if len(pts) > cfg.n_points:  # evenly, so the same region gives the same points
        pts = pts[torch.linspace(0, len(pts) - 1, cfg.n_points, device=pts.device).long()]
    return pts


def track_step(
    depth: torch.Tensor,
    K: torch.Tensor,
    models: list[torch.Tensor],
    normals: list[torch.Tensor] | None,
    diameters: list[float],
    poses: list[tuple[np.ndarray, np.ndarray]],
    cfg: TrackConfig = TrackConfig(),
) -> list[TrackResult]:
    """One frame's step for every track (module docstring): ``models[i]`` (M x 3 [m]) / ``normals[i]`` /
    ``diameters[i]`` of track i's object and its last pose ``poses[i]`` = (R 3 x 3, t (3,) [m])."""
    n = len(poses)
    if n == 0:
        return []
    dev, dt = depth.device, depth.dtype
    R0 = torch.tensor(np.stack([p[0] for p in poses]), dtype=dt, device=dev)
    t0 = torch.tensor(np.stack([p[1] for p in poses]), dtype=dt, device=dev)
    obs = [region_points(depth, K, models[i], R0[i], t0[i], diameters[i], cfg) for i in range(n)]
    N = max(1, max(len(o) for o in obs))
    points = torch.zeros((n, N, 3), dtype=dt, device=dev)
    valid = torch.zeros((n, N), dtype=torch.bool, device=dev)
    for i, o in enumerate(obs):
        points[i, : len(o)] = o
        valid[i, : len(o)] = True
    model = torch.stack(models)
    nrm = torch.stack(normals) if normals is not None else None
    R, t = icp(points, valid, model, R0, t0, cfg.icp_iters, cfg.trunc, nrm)
    posed = model @ R.transpose(1, 2) + t[:, None]
    dist, _ = _nearest(points, posed)  # n x N
    w = valid.to(dt)
    diam = torch.tensor(diameters, dtype=dt, device=dev)
    spacing = point_spacing(model)
    if nrm is not None:  # against the surface: the model points' spacing sets no floor (refine.surface_fit)
        fit = surface_fit(points, valid, posed, nrm @ R.transpose(1, 2), cfg.trunc, spacing)
    else:
        fit = (dist.clamp(max=cfg.trunc) * w).sum(-1) / w.sum(-1).clamp(min=1)
    residual = fit / diam
    inliers = ((dist < cfg.trunc + spacing[:, None]) & valid).sum(-1).to(dt) / w.sum(-1).clamp(min=1)
    free = torch.stack([free_space_violation(posed[i], depth, K, cfg.free_space_tol, 2, box=True) for i in range(n)])
    out = []
    for i in range(n):
        k = len(obs[i])
        res, inl, fs = float(residual[i]), float(inliers[i]), float(free[i])
        lost = None
        if k < cfg.min_points:
            lost = f"{k} depth points in its region < {cfg.min_points} (left the view or hidden)"
        elif not math.isfinite(res) or res > cfg.max_residual:
            lost = f"fit residual {res:.3f} diameters > {cfg.max_residual}"
        elif inl < cfg.min_inlier_fraction:
            lost = f"the pose explains {100 * inl:.0f}% of its region < {100 * cfg.min_inlier_fraction:.0f}%"
        elif fs > cfg.max_free_space:
            lost = f"{100 * fs:.0f}% of the model in front of the depth > {100 * cfg.max_free_space:.0f}%"
        out.append(TrackResult(R[i].double().cpu().numpy(), t[i].double().cpu().numpy(), k, res, inl, fs, lost))
    return out
