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
   little to move it (docs/tracking.md). A pair also needs the depth's own surface normal at the point to
   turn less than ``normal_gate_deg`` (30) from its partner's: the floor at a flat object's foot lies within
   the band of its sides' lowest points, and, paired with them, pulls it a little along the floor on every
   frame, which adds up on a still view (a jenga block slid 2 cm in 3 s).
3. **Checks** on the region's points: the fit residual (their mean distance to the posed model's
   surface, in metres: the sensor's noise sets its floor, whatever the object's size), the fraction of
   them the posed model explains (``inlier_fraction``), the fraction of model points in front of the observed depth
   (free space: the camera saw through where the pose puts surface), and how many points were found.
   A track that fails one is lost: the caller runs detection again.
4. **Symmetry.** Among the object's symmetric equivalents of the new pose, the one nearest the last
   pose is kept (``nearest_equivalent``), so a symmetric object does not flip while it does not move.
   A new track starts from ``canonical`` (the equivalent whose model axes are nearest the camera's).

Batched over the tracks of a frame, in numpy (float64) on the CPU whatever device the networks run on: a
tracked frame of 8 tracks is ~2,500 operations on arrays of a few thousand points, so the cost is the
dispatch of each operation (~0.5 us in numpy, 1.5-4 us in torch on a CPU, more with a GPU's launches and
syncs), not the arithmetic (docs/tracking.md has the figures). Every "nearest model point" above is looked
up in the object's grid (nearest.py: a few distances a point, not one to every model point) when the
caller gives the grids, as PosePipeline.track does. No rclpy.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import minimum_filter
from scipy.spatial.transform import Rotation

from .nearest import CELL_M, GridBatch, NearestGrid


@dataclass(frozen=True)
class TrackConfig:
    model_points: int = 1000  # model points per object (ICP on 256 leaves ~2 mm of bias on a small box)
    icp_iters: int = 3  # from the pose the common motion predicts, 3 steps do what 5 did (docs/tracking.md)
    icp_mode: str = "plane"  # "plane" (point-to-plane) or "point" (Kabsch on nearest points)
    hold: float = 20.0  # point-to-plane: the pull back towards the predicted start, in pairs' worth (refine.icp)
    hold_turn: float = 40.0  # the same for the turn: its weakly held directions follow the noise most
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
    # point-to-plane pairs whose observed surface normal (from the depth image) turns more than this from the
    # partner's model normal are not paired (0 = every pair): the floor beside a flat object against its sides
    normal_gate_deg: float = 30.0
    normal_px: int = 2  # the observed normal: central differences over this many pixels each way

    @property
    def gates_normals(self) -> bool:
        """Whether ICP gates its pairs by the observed normals (point-to-plane with a gate), so the region
        computes them."""
        return self.normal_gate_deg > 0 and self.icp_mode == "plane"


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


def _posed(model: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Points ``model`` (n x M x 3, model frame) of n tracks posed at (R n x 3 x 3, t n x 3): camera frame."""
    return model @ R.transpose(0, 2, 1) + t[:, None]


def _project(K: np.ndarray, posed: np.ndarray):
    """Pixel coordinates u, v of camera-frame points (... x 3), and whether each is in front of the camera."""
    z = posed[..., 2]
    zs = np.maximum(z, 1e-6)
    return K[0, 0] * posed[..., 0] / zs + K[0, 2], K[1, 1] * posed[..., 1] / zs + K[1, 2], z > 1e-6


def region_candidates(
    depth: np.ndarray, K: np.ndarray, u: np.ndarray, v: np.ndarray, bounds: list, cfg: TrackConfig,
    spacing_px: float,
) -> tuple[np.ndarray, np.ndarray | None]:  # fmt: skip
    """The depth points (P x 3 [m], camera frame) of one track's region (module docstring, step 1) before the
    surface gate, and their observed normals (P x 3, ``depth_normals``; None unless ``cfg.gates_normals``):
    the silhouette of the posed model (its points in front of the camera projected at ``u``, ``v``), grown,
    within its depth range, on a fixed pixel grid. ``bounds``: (u min, v min, u max, v max) of those points,
    and (z min, z max) of all; ``spacing_px``: the model points' spacing (refine.point_spacing) in pixels at
    z min."""
    H, W = depth.shape
    umin, vmin, umax, vmax, zmin, zmax = bounds
    grow = 4 * cfg.margin_px + 16  # room for the silhouette's growth
    u0 = max(0, int(umin) - grow)
    v0 = max(0, int(vmin) - grow)
    u1 = min(W, int(umax) + grow + 1)
    v1 = min(H, int(vmax) + grow + 1)
    if u1 <= u0 or v1 <= v0:
        return _no_points(cfg)
    d = depth[v0:v1, u0:u1]
    # the silhouette: the projected points, each grown by about their spacing in pixels
    r = math.ceil(spacing_px) + cfg.margin_px
    sil = np.zeros((v1 - v0, u1 - u0), dtype=np.int32)
    vi = np.clip(np.rint(v).astype(np.int64) - v0, 0, v1 - v0 - 1)
    ui = np.clip(np.rint(u).astype(np.int64) - u0, 0, u1 - u0 - 1)
    sil[vi, ui] = 1
    near_z = grown(sil, r) & (d > 0) & (d > zmin - cfg.surface_gate) & (d < zmax + cfg.surface_gate)
    # a fixed grid of pixels (every s-th column and row of the image), so that noise that moves the region's
    # edge by a pixel does not change which points the rest of it gives: steadier poses from frame to frame
    s = max(1, math.ceil(math.sqrt(np.count_nonzero(near_z) / cfg.n_points)))
    gv, gu = (-v0) % s, (-u0) % s
    vv, uu = np.nonzero(near_z[gv::s, gu::s])
    vv, uu = vv * s + gv, uu * s + gu
    pts = _back_project(d, vv, uu, u0, v0, K)
    return pts, (depth_normals(d, vv, uu, u0, v0, K, cfg.normal_px, pts) if cfg.gates_normals else None)


def _no_points(cfg: TrackConfig) -> tuple[np.ndarray, np.ndarray | None]:
    """region_candidates' empty region."""
    return np.zeros((0, 3)), (np.zeros((0, 3)) if cfg.gates_normals else None)


def _back_project(d: np.ndarray, vv: np.ndarray, uu: np.ndarray, u0: int, v0: int, K: np.ndarray) -> np.ndarray:
    """The points (P x 3 [m], camera frame) of the crop ``d``'s pixels (vv, uu), the crop at (u0, v0)."""
    zz = d[vv, uu].astype(np.float64)
    x = (uu + u0 - K[0, 2]) / K[0, 0] * zz
    y = (vv + v0 - K[1, 2]) / K[1, 1] * zz
    return np.stack([x, y, zz], -1)


def depth_normals(d, vv, uu, u0, v0, K, h: int, pts: np.ndarray) -> np.ndarray:
    """The observed surface normal (P x 3, unit, towards the camera) at the pixels (vv, uu) of the crop ``d``
    (at (u0, v0) in the image), whose points are ``pts``: the cross product of the central differences over
    ``h`` pixels in u and in v; NaN where a neighbour has no reading, lies off the crop or off the surface (a
    depth edge: a step of more than 4 h pixels' width at that depth). ``pts`` have z > 0."""
    H, W = d.shape
    z = pts[:, 2]
    zl, zr = d[vv, np.maximum(uu - h, 0)], d[vv, np.minimum(uu + h, W - 1)]
    zu, zd = d[np.maximum(vv - h, 0), uu], d[np.minimum(vv + h, H - 1), uu]
    x, y = pts[:, 0] / z, pts[:, 1] / z  # the ray's slopes: a point is z (x, y, 1)
    hx, hy = h / K[0, 0], h / K[1, 1]
    du, dv = zr - zl, zd - zu
    a = np.stack([(x + hx) * zr - (x - hx) * zl, y * du, du], -1)  # along u: P(u + h) - P(u - h)
    b = np.stack([x * dv, (y + hy) * zd - (y - hy) * zu, dv], -1)  # along v
    n = np.cross(a, b)
    norm = np.linalg.norm(n, axis=-1)
    near = np.stack([zl, zr, zu, zd], -1)
    bad = (np.abs(near - z[:, None]).max(-1) > 4 * h * z / K[0, 0]) | (near <= 0).any(-1) | (norm <= 0)
    bad |= (uu < h) | (uu >= W - h) | (vv < h) | (vv >= H - h)  # a neighbour off the crop: no normal
    n = n / np.where(norm > 0, norm, 1.0)[:, None]
    n *= -np.sign(np.einsum("pi,pi->p", n, pts))[:, None]  # towards the camera
    n[bad] = np.nan
    return n


def region_points(
    depth: np.ndarray,
    K: np.ndarray,
    model: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    cfg: TrackConfig,
    spacing: np.ndarray,
    batch: GridBatch | None = None,
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
    """Per track i (``model[i]``, n x M x 3, posed at R[i], t[i]): its observed points (P x 3 [m], camera
    frame; module docstring, step 1), each one's distance [m] to the posed model (P), and their observed normals
    (P x 3; None unless ``cfg.gates_normals``). ``batch``: the
    tracks' nearest-point grids (nearest.GridBatch), queried for every track at once; else every distance
    is computed."""
    posed = _posed(model, R, t)
    u, v, ok = _project(K, posed)
    z = posed[..., 2]
    lo = [np.where(ok, x, np.inf).min(1) for x in (u, v)]
    hi = [np.where(ok, x, -np.inf).max(1) for x in (u, v)]
    bounds = np.stack([*lo, *hi, z.min(1), z.max(1)], -1).tolist()
    fx = float(K[0, 0])
    cands = [
        region_candidates(depth, K, u[i][ok[i]], v[i][ok[i]], b, cfg, fx * float(spacing[i]) / max(b[4], 1e-3))
        if ok[i].any()
        else _no_points(cfg)
        for i, b in enumerate(bounds)
    ]
    if batch is not None:
        points, _ = _padded([c for c, _ in cands])
        dists = list(batch.query(points, R, t)[0])
    else:
        dists = [_nearest(c[None], p[None])[0][0] for (c, _), p in zip(cands, posed, strict=True)]
    out = []
    for (c, nrm), d in zip(cands, dists, strict=True):
        d = d[: len(c)]
        near = d <= cfg.surface_gate
        idx = np.flatnonzero(near)[: 2 * cfg.n_points]
        out.append((c[idx], d[idx], None if nrm is None else nrm[idx]))
    return out


def grown(mask: np.ndarray, r: int) -> np.ndarray:
    """A 0/1 image (H x W, integer) grown by a square of half-width ``r`` pixels: True where any pixel within
    r (in x and in y) is set. By an integral image, four reads a pixel whatever r (the same result as max
    pooling; test_tracker.py)."""
    k = 2 * r + 1
    c = np.pad(mask.astype(np.int32, copy=False), ((r + 1, r), (r + 1, r))).cumsum(0).cumsum(1)
    return (c[k:, k:] - c[:-k, k:] - c[k:, :-k] + c[:-k, :-k]) > 0


def _padded(clouds: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Point clouds P_i x 3 as one n x N x 3 array and its n x N valid mask."""
    N = max(1, max(len(c) for c in clouds))
    points = np.zeros((len(clouds), N, 3))
    valid = np.zeros((len(clouds), N), dtype=bool)
    for i, c in enumerate(clouds):
        points[i, : len(c)] = c
        valid[i, : len(c)] = True
    return points, valid


def _nearest(points: np.ndarray, posed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every distance measured: (distance n x N, index n x N) of each of ``points`` (n x N x 3) to the nearest
    of ``posed`` (n x M x 3)."""
    diff = points[:, :, None] - posed[:, None]
    d2 = np.einsum("...i,...i->...", diff, diff)
    j = d2.argmin(-1)
    return np.sqrt(np.take_along_axis(d2, j[..., None], -1)[..., 0]), j


def point_spacing(model: np.ndarray) -> np.ndarray:
    """Mean distance from each model point to its nearest other point (refine.point_spacing); n x M x 3 -> n [m]."""
    from scipy.spatial import cKDTree

    return np.array([cKDTree(m).query(m, 2)[0][:, 1].mean() for m in model])


def _rows(x: np.ndarray, j: np.ndarray) -> np.ndarray:
    """``x`` (n x M x ...) read at indices ``j`` (n x N) per track: n x N x ..."""
    n, M = x.shape[:2]
    return np.take(x.reshape(n * M, *x.shape[2:]), j + (np.arange(n) * M)[:, None], axis=0)


def kabsch(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least squares R, t with dst ~ src @ R^T + t; src/dst B x N x 3, w B x N -> (B x 3 x 3, B x 3)."""
    ws = np.maximum(w.sum(-1, keepdims=True), 1e-9)
    cs = (w[..., None] * src).sum(1) / ws
    cd = (w[..., None] * dst).sum(1) / ws
    H = ((src - cs[:, None]) * w[..., None]).transpose(0, 2, 1) @ (dst - cd[:, None])
    U, _, Vh = np.linalg.svd(H)
    V, Ut = Vh.transpose(0, 2, 1), U.transpose(0, 2, 1)
    D = np.tile(np.eye(3), (len(H), 1, 1))
    D[:, 2, 2] = np.sign(np.linalg.det(V @ Ut))
    R = V @ D @ Ut
    return R, cd - (R @ cs[..., None])[..., 0]


def icp(
    points, valid, model, R, t, iters, trunc, normals=None, hold=0.0, nearest=None, hold_turn=None,
    observed_normals=None, normal_cos=-1.0,
):  # fmt: skip
    """ICP of n tracks, as refine.icp does it for the detection's hypotheses (its docstring): point-to-plane
    with ``normals`` (n x M x 3, model frame; a damped Gauss-Newton step an iteration, ``hold`` pairs' worth
    of pull back towards the start, ``hold_turn`` pairs' worth for the turn: ``hold`` when None), else
    point-to-point (weighted Kabsch). ``points`` n x N x 3 with
    ``valid`` n x N; ``model`` n x M x 3; pairs within ``trunc`` [m]; ``nearest``: (points, R, t) ->
    (distance, index), by default every distance measured. ``observed_normals`` (n x N x 3, point-to-plane
    only): a pair counts only where the observed normal and the partner's make |cos| > ``normal_cos`` (a NaN
    normal, at a depth edge, keeps its pair)."""
    if nearest is None:
        nearest = lambda p, R_, t_: _nearest(p, _posed(model, R_, t_))  # noqa: E731
    R0, t0 = R, t
    turn = hold if hold_turn is None else hold_turn
    for _ in range(max(0, int(iters))):
        d, j = nearest(points, R, t)
        w = (valid & (d < trunc)).astype(np.float64)
        if normals is not None:
            Rt = R.transpose(0, 2, 1)
            n = _rows(normals, j) @ Rt  # the partners' normals, camera frame
            if observed_normals is not None:  # a pair across a crease (the floor against a side) is no pair
                # the model's normals have no sign; a point without an observed normal (a depth edge) keeps its pair
                cos = np.abs(np.einsum("bni,bni->bn", n, observed_normals))
                w = w * ((cos > normal_cos) | np.isnan(cos))
        ws = w.sum(-1)
        enough = ws >= 6  # on fewer pairs a step is unstable: keep that pose
        if normals is None:
            R_new, t_new = kabsch(_rows(model, j), points, w)
            R = np.where(enough[:, None, None], R_new, R)
            t = np.where(enough[:, None], t_new, t)
            continue
        q = _rows(model, j) @ Rt + t[:, None]  # partner, camera frame
        c = (w[..., None] * q).sum(1) / np.maximum(ws, 1e-9)[:, None]  # rotate about the pairs' centroid
        qc = q - c[:, None]
        J = np.concatenate([np.cross(qc, n), n], -1)  # n x N x 6
        e = np.einsum("bni,bni->bn", q - points, n)  # signed distance to the partner's plane
        Jw = J * w[..., None]
        A = Jw.transpose(0, 2, 1) @ J
        b = -np.einsum("bni,bn->bi", Jw, e)
        # Marquardt damping, plus a floor for a direction no pair constrains (a cylinder's turn about its axis)
        diag = np.diagonal(A, axis1=1, axis2=2)
        lam = 1e-3 * diag + (1e-9 * diag.mean(-1, keepdims=True) + 1e-12)
        if hold > 0 or turn > 0:  # a prior on the motion since the start: the deviation, weighed like pairs
            dR = R @ R0.transpose(0, 2, 1)
            d_rot = _rotvec(dR)
            d_tr = c - ((c - t)[:, None] @ dR)[:, 0] - t0  # the pairs' centroid now, minus where it started
            r2 = (np.einsum("bni,bni->bn", qc, qc) * w).sum(-1) / np.maximum(ws, 1)  # the pairs' spread, for the turn
            mu = np.concatenate([turn * np.repeat(r2[:, None], 3, -1), hold * np.ones_like(d_tr)], -1)
            lam = lam + mu
            b = b - mu * np.concatenate([d_rot, d_tr], -1)
        x = _solve(A + lam[:, :, None] * np.eye(6), b)
        om, tau = x[:, :3], x[:, 3:]
        scale = np.minimum(0.3 / np.maximum(np.linalg.norm(om, axis=-1), 1e-12), 1.0)[:, None]  # <= ~17 deg a step
        om, tau = om * scale, tau * scale
        dR = _rotmat(om)
        R_new = dR @ R
        t_new = (dR @ (t - c)[..., None])[..., 0] + c + tau
        ok = enough & np.isfinite(x).all(-1)
        R = np.where(ok[:, None, None], R_new, R)
        t = np.where(ok[:, None], t_new, t)
    return R, t


def _solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with A x = b per track (A n x 6 x 6, b n x 6); NaN for a system that cannot be solved: never raises."""
    with np.errstate(all="ignore"):
        try:
            return np.linalg.solve(A, b[..., None])[..., 0]
        except np.linalg.LinAlgError:
            out = np.full_like(b, np.nan)
            for i in range(len(A)):
                try:
                    out[i] = np.linalg.solve(A[i], b[i])
                except np.linalg.LinAlgError:
                    pass
            return out


def _rotmat(w: np.ndarray) -> np.ndarray:
    """Rotation vectors (n x 3 [rad]) -> matrices (n x 3 x 3); a non-finite vector gives a NaN matrix."""
    good = np.isfinite(w).all(-1)
    out = np.full((len(w), 3, 3), np.nan)
    out[good] = Rotation.from_rotvec(w[good]).as_matrix()
    return out


def _rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (n x 3 x 3) -> rotation vectors (n x 3 [rad]): the angle from the trace and the skew
    part, a few numpy operations (scipy's ``Rotation`` validates and converts first: several times the cost for
    a frame's few rotations); scipy's within 0.15 rad of a half turn, where the skew part vanishes."""
    R = np.asarray(R, dtype=np.float64)
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1)  # 2 sin(a) axis
    s = 0.5 * np.sqrt(np.einsum("ni,ni->n", v, v))
    angle = np.arctan2(s, 0.5 * (np.trace(R, axis1=1, axis2=2) - 1.0))
    w = v * np.where(s < 1e-8, 0.5 + angle * angle / 12.0, angle / np.maximum(2.0 * s, 1e-300))[:, None]
    half_turn = angle > np.pi - 0.15
    if half_turn.any():
        w[half_turn] = Rotation.from_matrix(R[half_turn]).as_rotvec()
    return w


def surface_fit(points, valid, posed, normals_posed, trunc, spacing, nearest) -> np.ndarray:
    """refine.surface_fit for n tracks: each observed point's distance to the tangent plane of its nearest
    posed model point (``nearest``: (distance, index), n x N), or to that point less the model's ``spacing``
    (n [m]) where larger; truncated at ``trunc``, averaged over the ``valid`` points."""
    d, j = nearest
    q, n = _rows(posed, j), _rows(normals_posed, j)
    r = np.minimum(np.maximum(np.abs(np.einsum("bni,bni->bn", points - q, n)), d - spacing[:, None]), trunc)
    w = valid.astype(np.float64)
    return (r * w).sum(-1) / np.maximum(w.sum(-1), 1.0)


def free_space_violation(posed: np.ndarray, depth: np.ndarray, K: np.ndarray, tol: float, margin_px: int) -> np.ndarray:
    """refine.free_space_violation for n tracks (n x M x 3 posed points, camera frame): the fraction of each
    track's points that project onto a valid reading (the nearest within ``margin_px``) more than ``tol``
    behind them. The readings' minimum filter runs on each track's box only (8 boxes of a table's objects
    cost a tenth of the one box around them all)."""
    H, W = depth.shape
    u, v, front = _project(K, posed)
    u, v = np.rint(u), np.rint(v)
    inside = front & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    u = np.clip(np.nan_to_num(u, nan=-1.0), 0, W - 1).astype(np.int64)  # a pose gone NaN: outside
    v = np.clip(np.nan_to_num(v, nan=-1.0), 0, H - 1).astype(np.int64)
    out = np.zeros(posed.shape[0])
    for i in np.flatnonzero(inside.any(-1)):
        ins = inside[i]
        ui, vi = u[i][ins], v[i][ins]
        u0, v0 = max(0, int(ui.min()) - margin_px), max(0, int(vi.min()) - margin_px)
        u1, v1 = min(W, int(ui.max()) + margin_px + 1), min(H, int(vi.max()) + margin_px + 1)
        # the nearest reading within the margin; a hole in the window gives 0 (unknown), as refine.nearest_depth
        near = minimum_filter(depth[v0:v1, u0:u1], size=2 * margin_px + 1, mode="nearest")
        d = near[vi - v0, ui - u0]
        out[i] = np.count_nonzero((d > 0) & (posed[i, ins, 2] < d - tol)) / ins.size
    return out


def track_step(
    depth,
    K,
    models: list,
    normals: list | None,
    poses: list[tuple[np.ndarray, np.ndarray]],
    cfg: TrackConfig = TrackConfig(),
    spacing=None,
    grids: list[NearestGrid] | None = None,
    timings: dict | None = None,
) -> list[TrackResult]:
    """One frame's step for every track (module docstring): ``depth`` H x W [m] (0 = no reading), ``K`` 3 x 3;
    ``models[i]`` (M x 3 [m]) and ``normals[i]`` of track i's object, and its last pose ``poses[i]`` = (R 3 x 3,
    t (3,) [m]); ``spacing``: the models' ``point_spacing`` (n [m]), when the caller keeps it; ``grids``: each
    track's object's nearest-point lookup (``NearestGrid(model, pad=grid_pad(cfg))``, kept by the caller),
    else every distance is computed. numpy arrays.
    ``timings``, a dict when given, gets each stage's seconds: ``region``, ``icp``, ``checks``."""
    n = len(poses)
    if n == 0:
        return []
    t_start = time.perf_counter()
    depth = np.asarray(depth)
    K = np.asarray(K, dtype=np.float64)
    R0 = np.stack([np.asarray(p[0], dtype=np.float64) for p in poses])
    t0 = np.stack([np.asarray(p[1], dtype=np.float64) for p in poses])
    model = np.stack(models).astype(np.float64, copy=False)
    spacing = point_spacing(model) if spacing is None else np.asarray(spacing, dtype=np.float64)
    batch = GridBatch(grids) if grids else None  # one for the frame: the region's gate, ICP and the checks
    obs = region_points(depth, K, model, R0, t0, cfg, spacing, batch)
    lookup = batch.query if batch is not None else None
    t_region = time.perf_counter()
    points, valid = _padded([o for o, _, _ in obs])
    # ICP on the points near the posed surface only: a band of cfg.icp_gate, not the floor beside the object
    near, near_valid = _padded([o[d <= cfg.icp_gate] for o, d, _ in obs])
    obs_n = _padded([n[d <= cfg.icp_gate] for _, d, n in obs])[0] if cfg.gates_normals else None
    nrm = np.stack(normals).astype(np.float64, copy=False) if normals is not None else None
    plane = nrm if cfg.icp_mode == "plane" else None
    cos = math.cos(math.radians(cfg.normal_gate_deg))
    R, t = icp(
        near, near_valid, model, R0, t0, cfg.icp_iters, cfg.icp_gate, plane, cfg.hold, lookup, cfg.hold_turn,
        obs_n, cos,
    )  # fmt: skip
    t_icp = time.perf_counter()
    posed = _posed(model, R, t)
    dist, j = _nearest(points, posed) if lookup is None else lookup(points, R, t)  # n x N
    w = valid.astype(np.float64)
    count = np.maximum(w.sum(-1), 1)
    if nrm is not None:  # against the surface: the model points' spacing sets no floor (refine.surface_fit)
        residual = surface_fit(points, valid, posed, nrm @ R.transpose(0, 2, 1), cfg.trunc, spacing, (dist, j))
    else:
        residual = (np.minimum(dist, cfg.trunc) * w).sum(-1) / count
    inliers = ((dist < cfg.trunc + spacing[:, None]) & valid).sum(-1) / count
    free = free_space_violation(posed, depth, K, cfg.free_space_tol, 2)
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
        out.append(TrackResult(R[i].copy(), t[i].copy(), k, res, inl, fs, lost))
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
    a = np.concatenate([x for x, k in zip(src, keep, strict=True) if k])[None]
    b = np.concatenate([x for x, k in zip(dst, keep, strict=True) if k])[None]
    R, t = kabsch(a, b, np.ones(a.shape[:2]))
    return R[0], t[0]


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
        w_new, w_held = _rotvec(np.stack([Rm, self.R]))
        w = a * w_new + (1 - a) * w_held
        self.R, self.t = Rotation.from_rotvec(w).as_matrix(), a * tm + (1 - a) * self.t
