"""Tracking: follow each detected instance from its previous pose on the next frame, without the networks.

Per track, on a new depth frame, from its last pose moved by the tracks' common motion (``CommonMotion``:
a camera moving over still objects moves them all alike, and the next frame's motion is much like this
one's):

1. **Region.** The model points, posed at that start, are projected into the image and
   grown into a silhouette (by their spacing in pixels plus ``TrackConfig.margin_px``); the depth
   readings inside it whose back-projected points lie within ``TrackConfig.surface_gate`` (2 cm) of the
   posed model are the track's observed points (at most ``n_points``, on a fixed pixel grid). Nothing
   is segmented: the silhouette keeps out most of the floor beside the object, the gate what lies in
   front of or behind it.
2. **ICP** from that start (model/inference/refine.py's ICP, ``icp_iters`` steps) on the observed
   points within ``icp_gate`` (5 mm) of the posed model, point-to-plane by default (``icp_mode``). The
   narrow band matters: within 2 cm a flat object's band of floor is a third of its points, and they
   pull it along the floor. Point-to-plane matters too: with a few millimetres of sensor noise,
   point-to-point pairs hold the model near where it started, and a block that slides along its long
   side in the image is followed only through its small end face, which point-to-point weighs too
   little to move it (docs/tracking.md).
3. **Checks** on the region's points: the fit residual (their mean distance to the posed model's
   surface, in metres: the sensor's noise sets its floor, whatever the object's size), the fraction of
   them the posed model explains (``inlier_fraction``), the fraction of model points in front of the observed depth
   (free space: the camera saw through where the pose puts surface), and how many points were found.
   A track that fails one is lost: the caller runs detection again.
4. **Symmetry.** Among the object's symmetric equivalents of the new pose, the one nearest the last
   pose is kept (``nearest_equivalent``), so a symmetric object does not flip while it does not move.
   A new track starts from ``canonical`` (the equivalent whose model axes are nearest the camera's).

Batched over the tracks of a frame, on the device the pipeline runs on. Every "nearest model point" above is
looked up in the object's grid (nearest.py: a few distances a point, not one to every model point) when the
caller gives the grids, as PosePipeline.track does. No rclpy.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from .nearest import CELL_M, GridBatch, NearestGrid
from .refine import _nearest, free_space_violation, icp, kabsch, point_spacing, surface_fit


@dataclass(frozen=True)
class TrackConfig:
    model_points: int = 1000  # model points per object (ICP on 256 leaves ~2 mm of bias on a small box)
    icp_iters: int = 5
    icp_mode: str = "plane"  # "plane" (point-to-plane) or "point" (Kabsch on nearest points)
    hold: float = 10.0  # point-to-plane: the pull back towards the predicted start, in pairs' worth (refine.icp)
    icp_gate: float = 0.005  # [m] ICP uses the observed points this near the posed model, and pairs this near
    trunc: float = 0.01  # [m] the checks' distances are clamped here; their inliers are within it (plus spacing)
    n_points: int = 400  # observed points per track, about (a grid of pixels; at most twice this)
    margin_px: int = 3  # the projected model's silhouette is grown by this much more than its points' spacing
    surface_gate: float = 0.02  # [m] observed points farther than this from the posed model are not its (checks)
    min_points: int = 50  # a track with fewer observed points is lost (left the view, hidden)
    max_residual: float = 0.006  # [m] lost when the mean observed-to-model surface distance exceeds this
    min_inlier_fraction: float = 0.6  # lost when the posed model explains fewer of the observed points
    max_free_space: float = 0.25  # lost when more of the posed model lies in front of the observed depth
    free_space_tol: float = 0.01  # [m]


def grid_pad(cfg: TrackConfig) -> float:
    """How far beyond an object's box its nearest-point grid must reach: the widest distance a track tells
    apart (the region's surface gate), plus a cell."""
    return max(cfg.surface_gate, cfg.trunc, cfg.icp_gate) + CELL_M


@dataclass
class TrackResult:
    """One track's step: its new pose, the checks, and whether it is still held (``lost`` None)."""

    R_m2c: np.ndarray
    t_m2c: np.ndarray
    points: int  # observed points used
    residual: float  # [m]
    inlier_fraction: float
    free_space: float
    lost: str | None  # why the track is lost, or None


def _projected(K: torch.Tensor, model: torch.Tensor, R: torch.Tensor, t: torch.Tensor):
    """Every track's model points posed (n x M x 3) and projected: u, v (n x M), in front of the camera (n x M)."""
    posed = model @ R.transpose(1, 2) + t[:, None]
    z = posed[..., 2].clamp(min=1e-6)
    u = K[0, 0] * posed[..., 0] / z + K[0, 2]
    v = K[1, 1] * posed[..., 1] / z + K[1, 2]
    return posed, u, v, posed[..., 2] > 1e-6


def region_candidates(
    depth: torch.Tensor, K: torch.Tensor, u: torch.Tensor, v: torch.Tensor, bounds: list, cfg: TrackConfig,
    spacing_px: float,
) -> torch.Tensor:  # fmt: skip
    """The depth points (P x 3 [m], camera frame) of one track's region (module docstring, step 1) before the
    surface gate: the silhouette of the posed model (its points in front of the camera projected at ``u``,
    ``v``), grown, within its depth range, on a fixed pixel grid. ``bounds``: (u min, v min, u max, v max) of
    those points, and (z min, z max) of all; ``spacing_px``: the model points' spacing (refine.point_spacing)
    in pixels at z min."""
    H, W = depth.shape
    none = depth.new_zeros((0, 3))
    umin, vmin, umax, vmax, zmin, zmax = bounds
    grow = 4 * cfg.margin_px + 16  # room for the silhouette's growth
    u0 = max(0, int(umin) - grow)
    v0 = max(0, int(vmin) - grow)
    u1 = min(W, int(umax) + grow + 1)
    v1 = min(H, int(vmax) + grow + 1)
    if u1 <= u0 or v1 <= v0:
        return none
    d = depth[v0:v1, u0:u1]
    # the silhouette: the projected points, each grown by about their spacing in pixels
    r = math.ceil(spacing_px) + cfg.margin_px
    sil = torch.zeros((v1 - v0, u1 - u0), dtype=depth.dtype, device=depth.device)
    ui = (u.round().long() - u0).clamp(0, u1 - u0 - 1)
    vi = (v.round().long() - v0).clamp(0, v1 - v0 - 1)
    sil[vi, ui] = 1.0
    sil = grown(sil, r)
    near_z = sil & (d > 0) & (d > zmin - cfg.surface_gate) & (d < zmax + cfg.surface_gate)
    # a fixed grid of pixels (every s-th column and row of the image), so that noise that moves the region's
    # edge by a pixel does not change which points the rest of it gives: steadier poses from frame to frame
    s = max(1, math.ceil(math.sqrt(float(near_z.sum()) / cfg.n_points)))
    grid = torch.zeros_like(near_z)
    grid[(-v0) % s :: s, (-u0) % s :: s] = True
    vv, uu = torch.nonzero(near_z & grid, as_tuple=True)
    zz = d[vv, uu]
    x = (uu.to(depth.dtype) + u0 - K[0, 2]) / K[0, 0] * zz
    y = (vv.to(depth.dtype) + v0 - K[1, 2]) / K[1, 1] * zz
    return torch.stack([x, y, zz], -1)


def region_points(
    depth: torch.Tensor,
    K: torch.Tensor,
    models: list[torch.Tensor],
    R: torch.Tensor,
    t: torch.Tensor,
    cfg: TrackConfig,
    spacing: torch.Tensor,
    grids: list[NearestGrid] | None = None,
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per track i (``models[i]`` posed at R[i], t[i]): its observed points (P x 3 [m], camera frame; module
    docstring, step 1) and each one's distance [m] to the posed model (P). ``grids``: each track's object's
    nearest-point grid (nearest.py), queried for every track at once; else every distance is computed."""
    # every track's projection at once, and its bounds in one read (one sync, not a few per track)
    posed, u, v, ok = _projected(K, torch.stack(models), R, t)
    inf = torch.full_like(u, math.inf)
    z = posed[..., 2]
    uv_lo = [torch.where(ok, x, inf).min(1).values for x in (u, v)]
    uv_hi = [torch.where(ok, x, -inf).max(1).values for x in (u, v)]
    bounds = torch.stack([*uv_lo, *uv_hi, z.min(1).values, z.max(1).values, ok.any(1).to(z.dtype)], -1).tolist()
    fx, spacing_m = float(K[0, 0]), spacing.tolist()
    cands = [
        region_candidates(depth, K, u[i][ok[i]], v[i][ok[i]], b[:6], cfg, fx * spacing_m[i] / max(b[4], 1e-3))
        if b[6]
        else depth.new_zeros((0, 3))
        for i, b in enumerate(bounds)
    ]
    if grids:
        points, _ = _padded(cands, depth)
        dists = list(GridBatch(grids).query(points, R, t)[0])
    else:
        dists = [torch.cdist(c, m @ r.T + x).min(-1).values for c, m, r, x in zip(cands, models, R, t, strict=True)]
    out = []
    for c, d in zip(cands, dists, strict=True):
        d = d[: len(c)]
        near = d <= cfg.surface_gate
        out.append((c[near][: 2 * cfg.n_points], d[near][: 2 * cfg.n_points]))
    return out


def grown(mask: torch.Tensor, r: int) -> torch.Tensor:
    """A 0/1 image (H x W float) grown by a square of half-width ``r`` pixels: True where any pixel within r
    (in x and in y) is set. By an integral image, four reads a pixel whatever r: 12-17x faster on a CPU than
    max pooling a row then a column for r = 5-10 (the same result; test_tracker.py)."""
    k = 2 * r + 1
    c = torch.nn.functional.pad(mask, (r + 1, r, r + 1, r)).cumsum(0).cumsum(1)  # exact: counts < 2^24
    return (c[k:, k:] - c[:-k, k:] - c[k:, :-k] + c[:-k, :-k]) > 0.5


def _padded(clouds: list[torch.Tensor], like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Point clouds P_i x 3 as one n x N x 3 tensor and its n x N valid mask."""
    N = max(1, max(len(c) for c in clouds))
    points = like.new_zeros((len(clouds), N, 3))
    valid = torch.zeros((len(clouds), N), dtype=torch.bool, device=like.device)
    for i, c in enumerate(clouds):
        points[i, : len(c)] = c
        valid[i, : len(c)] = True
    return points, valid


def track_step(
    depth: torch.Tensor,
    K: torch.Tensor,
    models: list[torch.Tensor],
    normals: list[torch.Tensor] | None,
    poses: list[tuple[np.ndarray, np.ndarray]],
    cfg: TrackConfig = TrackConfig(),
    spacing: torch.Tensor | None = None,
    grids: list[NearestGrid] | None = None,
    timings: dict | None = None,
) -> list[TrackResult]:
    """One frame's step for every track (module docstring): ``models[i]`` (M x 3 [m]) and ``normals[i]`` of
    track i's object, and its last pose ``poses[i]`` = (R 3 x 3, t (3,) [m]); ``spacing``: the models'
    ``point_spacing``, when the caller keeps it; ``grids``: each track's object's nearest-point lookup
    (``NearestGrid(model, pad=grid_pad(cfg))``, kept by the caller), else every distance is computed.
    ``timings``, a dict when given, gets each stage's seconds: ``region``, ``icp``, ``checks``."""
    n = len(poses)
    if n == 0:
        return []
    t_start = time.perf_counter()
    dev, dt = depth.device, depth.dtype
    R0 = torch.tensor(np.stack([p[0] for p in poses]), dtype=dt, device=dev)
    t0 = torch.tensor(np.stack([p[1] for p in poses]), dtype=dt, device=dev)
    model = torch.stack(models)
    spacing = point_spacing(model) if spacing is None else spacing
    obs = region_points(depth, K, models, R0, t0, cfg, spacing, grids)
    lookup = GridBatch(grids).query if grids else None
    t_region = time.perf_counter()
    points, valid = _padded([o for o, _ in obs], depth)
    # ICP on the points near the posed surface only: a band of cfg.icp_gate, not the floor beside the object
    near, near_valid = _padded([o[d <= cfg.icp_gate] for o, d in obs], depth)
    nrm = torch.stack(normals) if normals is not None else None
    plane = nrm if cfg.icp_mode == "plane" else None
    R, t = icp(near, near_valid, model, R0, t0, cfg.icp_iters, cfg.icp_gate, plane, cfg.hold, lookup)
    t_icp = time.perf_counter()
    posed = model @ R.transpose(1, 2) + t[:, None]
    dist, j = _nearest(points, posed) if lookup is None else lookup(points, R, t)  # n x N
    w = valid.to(dt)
    if nrm is not None:  # against the surface: the model points' spacing sets no floor (refine.surface_fit)
        fit = surface_fit(points, valid, posed, nrm @ R.transpose(1, 2), cfg.trunc, spacing, (dist, j))
    else:
        fit = (dist.clamp(max=cfg.trunc) * w).sum(-1) / w.sum(-1).clamp(min=1)
    residual = fit
    inliers = ((dist < cfg.trunc + spacing[:, None]) & valid).sum(-1).to(dt) / w.sum(-1).clamp(min=1)
    free = free_space_violation(posed, depth, K, cfg.free_space_tol, 2, box=True)  # one box around every track
    out = []
    for i in range(n):
        k = len(obs[i][0])
        res, inl, fs = float(residual[i]), float(inliers[i]), float(free[i])
        lost = None
        if k < cfg.min_points:
            lost = f"{k} depth points in its region < {cfg.min_points} (left the view or hidden)"
        elif not math.isfinite(res) or res > cfg.max_residual:
            lost = f"fit residual {1000 * res:.1f} mm > {1000 * cfg.max_residual:g} mm"
        elif inl < cfg.min_inlier_fraction:
            lost = f"the pose explains {100 * inl:.0f}% of its region < {100 * cfg.min_inlier_fraction:.0f}%"
        elif fs > cfg.max_free_space:
            lost = f"{100 * fs:.0f}% of the model in front of the depth > {100 * cfg.max_free_space:.0f}%"
        out.append(TrackResult(R[i].double().cpu().numpy(), t[i].double().cpu().numpy(), k, res, inl, fs, lost))
    if timings is not None:
        timings.update(region=t_region - t_start, icp=t_icp - t_region, checks=time.perf_counter() - t_icp)
    return out


def box_corners(model: np.ndarray) -> np.ndarray:
    """The 8 corners (8 x 3, model frame) of the axis-aligned box of an object's model points (M x 3)."""
    model = np.asarray(model, dtype=np.float64)
    lo, hi = model.min(0), model.max(0)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def _rigid(src: list, dst: list, keep: list) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid motion (R, t) carrying the kept tracks' points ``src`` onto ``dst``."""
    a = torch.tensor(np.concatenate([x for x, k in zip(src, keep, strict=True) if k]))[None]
    b = torch.tensor(np.concatenate([x for x, k in zip(dst, keep, strict=True) if k]))[None]
    R, t = kabsch(a, b, torch.ones(a.shape[:2], dtype=a.dtype))
    return R[0].numpy(), t[0].numpy()


@dataclass
class CommonMotion:
    """The tracks' common motion from frame to frame, smoothed: the prediction of the next frame's.

    When the camera moves over a still scene, every object moves by one rigid motion in the camera frame, and
    the next frame's is much like this one's. Predicting it keeps each track's ICP near where its object is,
    and a direction one object's shape leaves free (a block sliding along its long side) is carried by the
    others. The motion of each frame is the least-squares rigid motion of the tracks' points (their objects'
    ``box_corners``) from their poses before to after (each track weighing the same), fitted again without
    the tracks it does not explain (``outlier_m``), from ``min_tracks`` held tracks at least (fewer: no
    prediction). It is blended
    into the prediction with weight ``smoothing`` (in the rotation vector and the translation), so that one
    frame's noise moves it little."""

    smoothing: float = 0.5
    min_tracks: int = 3
    outlier_m: float = 0.0005  # a track whose corners the motion misses by more (and by twice the median) is left out
    R: np.ndarray = None  # the prediction: x_next = R x + t (camera frame)
    t: np.ndarray = None

    def __post_init__(self):
        self.reset()

    def reset(self) -> None:
        self.R, self.t = np.eye(3), np.zeros(3)

    def predict(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.R @ R, self.R @ t + self.t

    def update(self, before: list, after: list, points: list[np.ndarray]) -> None:
        """``before``/``after``: the held tracks' poses (R, t) on the last frame and on this one; ``points``: a
        few model-frame points of each one's object (P x 3; its ``box_corners``)."""
        from scipy.spatial.transform import Rotation

        if len(before) < self.min_tracks:
            self.reset()
            return
        src, dst = [], []
        for (R0, t0), (R1, t1), p in zip(before, after, points, strict=True):
            c = np.asarray(p, dtype=np.float64)
            src.append(c @ R0.T + t0)
            dst.append(c @ R1.T + t1)
        Rm, tm = _rigid(src, dst, [True] * len(src))
        # a track that moved otherwise (an object pushed, a block that slid back along its side) is left out
        err = [float(np.linalg.norm(s @ Rm.T + tm - d, axis=1).mean()) for s, d in zip(src, dst, strict=True)]
        keep = [e <= max(2.0 * float(np.median(err)), self.outlier_m) for e in err]
        if not all(keep) and sum(keep) >= 2:
            Rm, tm = _rigid(src, dst, keep)
        a = self.smoothing
        w = a * Rotation.from_matrix(Rm).as_rotvec() + (1 - a) * Rotation.from_matrix(self.R).as_rotvec()
        self.R, self.t = Rotation.from_rotvec(w).as_matrix(), a * tm + (1 - a) * self.t
