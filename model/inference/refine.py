"""Depth-based hypothesis verification with ICP (beyond the paper; off in its config).

Why: on the demo set the deviation heads usually place *some* anchor's rotation near
the truth, but the sigma head often ranks another first (docs/training.md measures
this). The observed point cloud can tell them apart: under the right rotation the
model's surface passes through the observed points. So, per instance:

1. ICP from each of the ``top_k`` anchors with the lowest sigma, at the voted centre:
   ``icp_iters`` steps (each observed point pairs with its nearest posed model point
   within the truncation), point-to-point (weighted Kabsch) or, given the model's
   normals, point-to-plane (damped Gauss-Newton: the model slides along its surface
   instead of being held at its points' spacing; docs/refine.md measures the gain);
2. keep the hypothesis whose refined pose fits best: mean truncated distance from
   each observed point to the model (one-sided, since the camera sees a partial
   surface; truncated, so that segmentation outliers cannot dominate): to the tangent
   planes of its points when it has normals (``surface_fit``), else to its points;
3. optionally plus a free-space penalty (``free_space_weight``): the fraction of posed
   model points that project in front of the observed depth image. The one-sided fit
   cannot see a part the pose invents where the camera saw through (a mug handle
   turned towards the camera over the table); the depth image can: that part would
   have hidden what lies behind it. Points behind the observed surface are occluded
   (by the object itself or by others), so they cost nothing;
4. optionally plus a support penalty (``support_weight``): the fraction of posed model points under the
   depth's dominant plane (``depth_segments.support_plane``), for an instance standing on it. Where free space
   cannot look (a handle turned into the table, behind the object's own body), the table can;
5. optionally twins (``twin_steps``): the kept pose turned about each of the model's
   principal axes, refined and scored the same way; one that scores lower wins.

A hypothesis near the truth converges onto it and a wrong one stalls, so refined fits
separate them better than raw ones (docs/refine.md). Symmetric objects need nothing
special: equivalent poses fit equally well. The reported uncertainty stays the
network's sigma of the chosen anchor; the fit residual is reported beside it.
Batched over instances and hypotheses (in chunks, to bound memory), torch only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from .depth_segments import support_plane
from .rotations import matrix_to_rotvec, quaternion_to_matrix, rotvec_to_matrix

_MAX_HYPOTHESES = 256  # per batched ICP call: 256 x 256 points x 256 model points = 64 MB of distances


def _nearest(obs: torch.Tensor, model: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """obs ... x N x 3, model ... x M x 3 -> (distance ... x N, index ... x N) of the nearest model point."""
    d = torch.cdist(obs, model)
    return d.min(dim=-1)


def fit_residual(obs: torch.Tensor, valid: torch.Tensor, model_posed: torch.Tensor, trunc: float) -> torch.Tensor:
    """Mean truncated observed->model distance; obs ... x N x 3, valid ... x N bool, model ... x M x 3 -> ..."""
    d, _ = _nearest(obs, model_posed)
    d = d.clamp(max=trunc)
    w = valid.to(d.dtype)
    return (d * w).sum(-1) / w.sum(-1).clamp(min=1.0)


def surface_fit(
    obs: torch.Tensor,
    valid: torch.Tensor,
    model_posed: torch.Tensor,
    normals_posed: torch.Tensor,
    trunc: float,
    spacing: torch.Tensor,
    nearest: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """``fit_residual`` against the model's surface rather than its points: each observed point's distance to
    the tangent plane of its nearest model point, or its distance to that point less the model's point
    ``spacing`` (... [m]) where that is larger (a point off the surface's edge). Truncated, averaged.

    With a few hundred model points, the point distance has a floor of about half their spacing (~6 mm on a
    12 cm mug at 256 points) that buries a thin part such as a handle; against the surface, the right pose
    fits to the depth noise and a wrong one does not (docs/refine.md). ``nearest``: each observed point's
    (distance, index) of its nearest model point, when the caller has them."""
    d, j = _nearest(obs, model_posed) if nearest is None else nearest
    q = model_posed.gather(-2, j[..., None].expand(*j.shape, 3))
    n = normals_posed.gather(-2, j[..., None].expand(*j.shape, 3))
    r = torch.maximum(((obs - q) * n).sum(-1).abs(), d - spacing[..., None]).clamp(max=trunc)
    w = valid.to(r.dtype)
    return (r * w).sum(-1) / w.sum(-1).clamp(min=1.0)


def point_spacing(model: torch.Tensor) -> torch.Tensor:
    """Mean distance from each model point to its nearest other point; ... x M x 3 -> ... [m]."""
    d = torch.cdist(model, model)
    d = d + torch.eye(model.shape[-2], dtype=d.dtype, device=d.device) * d.max().clamp(min=1.0)
    return d.min(-1).values.mean(-1)


def nearest_depth(depth: torch.Tensor, radius: int) -> torch.Tensor:
    """The nearest valid depth within ``radius`` pixels (a min filter, separable; a hole anywhere in the
    window gives 0 = unknown); H x W [m] -> H x W.

    The free-space test reads this instead of the raw depth, so a right pose whose silhouette is off by a
    few pixels (ICP's residual error, the mask's edge) does not see the background behind its rim.
    """
    if radius <= 0:
        return depth
    x = -depth[None, None]
    k = 2 * radius + 1
    x = torch.nn.functional.max_pool2d(x, (1, k), stride=1, padding=(0, radius))
    x = torch.nn.functional.max_pool2d(x, (k, 1), stride=1, padding=(radius, 0))
    return -x[0, 0]


def free_space_violation(
    model_posed: torch.Tensor,
    depth: torch.Tensor,
    K: torch.Tensor,
    tol: float,
    margin_px: int = 0,
    box: bool | None = None,
) -> torch.Tensor:
    """Fraction of posed model points in front of the observed depth; model_posed ... x M x 3 [m] (camera frame),
    depth H x W [m] (0 = no reading), K 3 x 3 -> ...

    A point counts when it projects into the image onto a valid depth reading that is more than ``tol``
    behind it: the camera saw through where the pose puts surface. The reading is the
    ``nearest_depth`` within ``margin_px``, computed on the box the points project into only when
    ``box`` (default: on CPU, where a full 640 x 480 filter costs ~20 ms a core and the boxes of a
    frame's objects a few), else over the whole frame (on a GPU: cheap, and a box would need its
    bounds on the host). Both give the same result.
    """
    H, W = depth.shape
    z = model_posed[..., 2]
    zs = z.clamp(min=1e-6)
    u = torch.round(K[0, 0] * model_posed[..., 0] / zs + K[0, 2])
    v = torch.round(K[1, 1] * model_posed[..., 1] / zs + K[1, 2])
    inside = (z > 1e-6) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    u = u.nan_to_num(-1.0).clamp(0, W - 1).long()  # a pose gone NaN: outside, never an index error
    v = v.nan_to_num(-1.0).clamp(0, H - 1).long()
    u0 = v0 = 0
    if (depth.device.type == "cpu" if box is None else box) and margin_px > 0:
        if not bool(inside.any()):
            return torch.zeros(model_posed.shape[:-2], dtype=model_posed.dtype, device=model_posed.device)
        u0, v0 = max(0, int(u[inside].min()) - margin_px), max(0, int(v[inside].min()) - margin_px)
        u1, v1 = min(W, int(u[inside].max()) + margin_px + 1), min(H, int(v[inside].max()) + margin_px + 1)
        # the window read at the points where that is cheaper than filtering the box (on a CPU, 25 reads a point
        # cost about what a quarter of a box pixel's filter does: 8 tracks x 1000 points, 300 x 400 px: 1.9 ms
        # against 4.9)
        if u.numel() * (2 * margin_px + 1) ** 2 < 4 * (u1 - u0) * (v1 - v0):
            d = _window_min_at(depth, u, v, margin_px)
            return (inside & (d > 0) & (z < d - tol)).to(model_posed.dtype).mean(-1)
        depth = depth[v0:v1, u0:u1]
    near = nearest_depth(depth, margin_px)
    h, w = near.shape
    d = near.reshape(-1)[(v - v0).clamp(0, h - 1) * w + (u - u0).clamp(0, w - 1)]
    return (inside & (d > 0) & (z < d - tol)).to(model_posed.dtype).mean(-1)


def below_support(points: torch.Tensor, plane: tuple[torch.Tensor, torch.Tensor], tol: float) -> torch.Tensor:
    """Fraction of ``points`` (... x N x 3, camera frame [m]) more than ``tol`` under ``plane`` (unit normal 3
    towards the camera, offset: the camera's side is n . x + offset > 0) -> ..."""
    n, offset = plane
    return ((points @ n + offset) < -tol).to(points.dtype).mean(-1)


def _window_min_at(depth: torch.Tensor, u: torch.Tensor, v: torch.Tensor, radius: int) -> torch.Tensor:
    """nearest_depth(depth, radius) read at pixels (u, v) (long, inside the image) only: the minimum of the
    (2 radius + 1)^2 window in the image around each. An offset past the border reads the border pixel, which
    lies in the window too, so the result is nearest_depth's exactly."""
    H, W = depth.shape
    flat = depth.reshape(-1)
    out = None
    for dv in range(-radius, radius + 1):
        row = (v + dv).clamp(0, H - 1) * W
        for du in range(-radius, radius + 1):
            x = flat[row + (u + du).clamp(0, W - 1)]
            out = x if out is None else torch.minimum(out, x)
    return out


def kabsch(src: torch.Tensor, dst: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted least squares R, t with dst ~ src @ R^T + t; src/dst B x N x 3, w B x N -> (B x 3 x 3, B x 3)."""
    ws = w.sum(-1, keepdim=True).clamp(min=1e-9)
    cs = (w[..., None] * src).sum(1) / ws
    cd = (w[..., None] * dst).sum(1) / ws
    H = ((src - cs[:, None]) * w[..., None]).transpose(1, 2) @ (dst - cd[:, None])
    U, _, Vh = torch.linalg.svd(H)
    d = torch.sign(torch.linalg.det(Vh.transpose(1, 2) @ U.transpose(1, 2)))
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=-1))
    R = Vh.transpose(1, 2) @ D @ U.transpose(1, 2)
    return R, cd - (R @ cs[..., None])[..., 0]


def model_normals(model: torch.Tensor, k: int = 10) -> torch.Tensor:
    """Unit surface normals of model points (M x 3 [m] -> M x 3, sign arbitrary): the smallest principal
    axis of each point's ``k`` nearest neighbours. Point-to-plane ICP needs no consistent sign."""
    if len(model) == 0:
        return model.clone()
    k = min(max(3, int(k)), len(model))  # fewer than 3 points: some unit vector, there is no plane to find
    # in blocks of rows: a checkpoint with many model points must not need an M x M matrix at once
    idx = torch.cat(
        [
            torch.cdist(model[i : i + 2048], model).topk(k, dim=1, largest=False).indices
            for i in range(0, len(model), 2048)
        ]
    )
    nb = model[idx]  # M x k x 3
    nb = nb - nb.mean(1, keepdim=True)
    _, vecs = torch.linalg.eigh(nb.transpose(1, 2) @ nb)
    return vecs[..., 0]


def icp(
    points: torch.Tensor,
    valid: torch.Tensor,
    model: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    iters: int,
    trunc: float,
    normals: torch.Tensor | None = None,
    hold: float = 0.0,
    nearest=None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """ICP of B poses: each observed point pairs with its nearest posed model point.

    Point-to-point (weighted Kabsch) without ``normals``; with them (B x M x 3, model frame),
    point-to-plane: one damped Gauss-Newton step per iteration on the distances of the observed points
    to the tangent planes of their partners, which lets the model slide along its surface, so it is
    not held at the spacing of the model points.

    ``nearest``: a function (points, R, t) -> (distance, index) of each point's nearest posed model point
    (model/inference/nearest.py's ``GridBatch.query``); by default every distance is computed.
    """
    if normals is not None:
        return _icp_plane(points, valid, model, normals, R, t, iters, trunc, hold, nearest)
    for _ in range(max(0, int(iters))):
        posed = model @ R.transpose(1, 2) + t[:, None]
        d, j = _nearest(points, posed) if nearest is None else nearest(points, R, t)
        w = (valid & (d < trunc)).to(points.dtype)
        enough = w.sum(-1) >= 6  # Kabsch on fewer correspondences is unstable: keep that pose
        corr = model.gather(1, j[..., None].expand(-1, -1, 3))  # model-frame partner of each observed point
        R_new, t_new = kabsch(corr, points, w)
        R = torch.where(enough[:, None, None], R_new, R)
        t = torch.where(enough[:, None], t_new, t)
    return R, t


def _icp_plane(points, valid, model, normals, R, t, iters, trunc, hold=0.0, nearest=None):
    """Point-to-plane ICP (``icp`` with normals): per step, the small motion (rotation about the pairs' centroid,
    then translation) that minimises the pairs' squared distances to their partners' tangent planes; ``hold`` >
    0 adds that many pairs' worth of pull back towards the starting pose, per direction of motion (a direction
    the pairs leave free stays where it started)."""
    R0, t0 = R, t
    for _ in range(max(0, int(iters))):
        posed = model @ R.transpose(1, 2) + t[:, None]
        d, j = _nearest(points, posed) if nearest is None else nearest(points, R, t)
        w = (valid & (d < trunc)).to(points.dtype)
        enough = w.sum(-1) >= 6
        q = posed.gather(1, j[..., None].expand(-1, -1, 3))  # partner, camera frame
        n = (normals.gather(1, j[..., None].expand(-1, -1, 3))) @ R.transpose(1, 2)
        c = (w[..., None] * q).sum(1) / w.sum(-1, keepdim=True).clamp(min=1e-9)  # rotate about the pairs' centroid
        qc = q - c[:, None]
        J = torch.cat([torch.cross(qc, n, dim=-1), n], dim=-1)  # B x N x 6
        e = ((q - points) * n).sum(-1)  # signed distance to the partner's plane
        A = (J * w[..., None]).transpose(1, 2) @ J
        b = -((J * (w * e)[..., None]).sum(1))
        # Marquardt damping, plus a floor for a direction no pair constrains (a cylinder's turn about its axis)
        diag = A.diagonal(dim1=1, dim2=2)
        lam = 1e-3 * diag + (1e-9 * diag.mean(-1, keepdim=True) + 1e-12)
        if hold > 0:  # a prior on the motion since the start: the deviation d, weighed like ``hold`` pairs
            dR = R @ R0.transpose(1, 2)
            d_rot = matrix_to_rotvec(dR)
            d_tr = c - ((c - t)[:, None] @ dR)[:, 0] - t0  # the pairs' centroid now, minus where it started
            r2 = ((qc**2).sum(-1) * w).sum(-1) / w.sum(-1).clamp(min=1)  # the pairs' spread, for the turn
            mu = hold * torch.cat([r2[:, None].expand(-1, 3), torch.ones_like(d_tr)], -1)
            lam = lam + mu
            b = b - mu * torch.cat([d_rot, d_tr], -1)
        x = torch.linalg.solve_ex(A + torch.diag_embed(lam), b[..., None])[0][..., 0]  # never raises
        om, tau = x[:, :3], x[:, 3:]
        scale = (0.3 / om.norm(dim=-1).clamp(min=1e-12)).clamp(max=1.0)  # at most ~17 degrees a step
        om, tau = om * scale[:, None], tau * scale[:, None]
        dR = rotvec_to_matrix(om)
        R_new = dR @ R
        t_new = (dR @ (t - c)[..., None])[..., 0] + c + tau
        ok = enough & torch.isfinite(x).all(-1)
        R = torch.where(ok[:, None, None], R_new, R)
        t = torch.where(ok[:, None], t_new, t)
    return R, t


def _refine_and_score(
    points,
    valid,
    model,
    normals,
    spacing,
    R,
    t,
    k,
    icp_iters,
    trunc,
    depth,
    K,
    free_space_weight,
    free_space_tol,
    free_space_margin_px,
    support=None,
    support_weight=0.0,
    support_tol=0.01,
):
    """ICP from B*k starting poses (k per instance), then each one's verification score: B x k fit, B x k score.
    ``spacing``: B, the models' ``point_spacing`` (with ``normals``). ``support``: (plane, B bool: the
    instances that stand on it) or None."""
    B, N, M = points.shape[0], points.shape[1], model.shape[1]
    flat = lambda x, n: x[:, None].expand(B, k, *x.shape[1:]).reshape(B * k, n, *x.shape[2:])  # noqa: E731
    obs, ok, mdl = flat(points, N), flat(valid, N), flat(model, M)
    nrm = None if normals is None else flat(normals, M)
    R, t = icp(obs, ok, mdl, R, t, icp_iters, trunc, nrm)
    posed = mdl @ R.transpose(1, 2) + t[:, None]
    fit = fit_residual(obs, ok, posed, trunc).reshape(B, k)
    if nrm is None:
        score = fit
    else:  # the verification compares against the surface (surface_fit); ``fit`` stays the reported residual
        sp = spacing[:, None].expand(B, k).reshape(B * k)
        score = surface_fit(obs, ok, posed, nrm @ R.transpose(1, 2), trunc, sp).reshape(B, k)
    if free_space_weight > 0:
        posed_b = posed.reshape(B, k, M, 3)
        if depth.device.type == "cpu":  # per instance: its own box in the image
            fs = torch.stack(
                [
                    free_space_violation(posed_b[b], depth, K, free_space_tol, free_space_margin_px, box=True)
                    for b in range(B)
                ]
            )
        else:  # all at once on the whole frame: no host sync
            fs = free_space_violation(posed_b, depth, K, free_space_tol, free_space_margin_px, box=False)
        score = score + free_space_weight * trunc * fs
    if support is not None and support_weight > 0:
        plane, stands = support
        below = below_support(posed, plane, support_tol).reshape(B, k)
        score = score + support_weight * trunc * below * stands[:, None].to(below.dtype)
    return R, t, fit, score.nan_to_num(nan=float("inf"))  # a hypothesis that went numerically bad never wins


def _twin_rotations(model: torch.Tensor, steps: int) -> torch.Tensor:
    """B x M x 3 model points -> B x 3 (steps - 1) x 3 x 3, model frame: the turns by 2 pi i / steps (i = 1 ..
    steps - 1) about each of the model's principal axes."""
    x = model - model.mean(1, keepdim=True)
    _, axes = torch.linalg.eigh(x.transpose(1, 2) @ x)  # columns
    ang = torch.arange(1, steps, dtype=model.dtype, device=model.device) * (2 * math.pi / steps)
    w = axes.transpose(1, 2)[:, :, None, :] * ang[None, None, :, None]  # B x 3 x T x 3
    return rotvec_to_matrix(w.reshape(-1, 3)).reshape(model.shape[0], -1, 3, 3)


def symmetric_twins(P: torch.Tensor, discrete: torch.Tensor, axis: torch.Tensor, tol_deg: float = 5.0) -> torch.Tensor:
    """Which twin turns are symmetries of their object: B x E bool (such a twin is the same pose).

    P B x E x 3 x 3 turns (model frame); discrete B x G x 3 x 3 the objects' discrete symmetry rotations,
    identity included (padded with identities); axis B x 3 the continuous symmetry axis, zero for none.
    P is a symmetry when P D^T, for some D, is the identity, or a turn about the axis (it keeps the axis).
    """
    Q = P[:, :, None] @ discrete[:, None].transpose(-1, -2)  # B x E x G x 3 x 3
    cos_tol = math.cos(math.radians(tol_deg))
    identity = (Q.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2 > cos_tol
    a = axis[:, None, None, :, None]  # B x 1 x 1 x 3 x 1
    has_axis = axis.norm(dim=-1) > 0.5
    keeps_axis = ((Q @ a)[..., 0] * a[..., 0]).sum(-1) > cos_tol
    return (identity | (keeps_axis & has_axis[:, None, None])).any(-1)


def symmetry_tensors(symmetries: list[tuple], rows: list[int], device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """(discrete B x G x 3 x 3 with identity first, axis B x 3) of ``rows`` of per-object symmetries.

    ``symmetries[r]`` is (discrete: row-major 4 x 4 transforms, continuous axis: 3 numbers or None), as
    ``CheckpointObject.symmetry`` gives it.
    """
    rots = [
        [torch.eye(3)] + [torch.tensor(T, dtype=torch.float32).reshape(4, 4)[:3, :3] for T in symmetries[r][0] or ()]
        for r in rows
    ]
    G = max(len(x) for x in rots)
    discrete = torch.stack([torch.stack(x + [torch.eye(3)] * (G - len(x))) for x in rots])
    axis = torch.stack([torch.tensor(symmetries[r][1] or [0.0, 0.0, 0.0], dtype=torch.float32) for r in rows])
    return discrete.to(device), axis.to(device)


@dataclass(frozen=True)
class RefineConfig:
    """The settings of ``verify_and_refine`` (docs/refine.md); ``PipelineConfig.refine`` makes one."""

    top_k: int = 10  # ICP from each of the k lowest-sigma anchors (1 = the lowest sigma alone)
    icp_iters: int = 5  # ICP steps per hypothesis (0 = score them as they are)
    trunc: float = 0.02  # [m] observed points farther than this from the model are ignored
    polish_iters: int = 0  # more ICP steps for the kept pose only
    twin_steps: int = 0  # the kept pose turned by 2 pi / n steps about the principal axes (0 = no twins)
    twin_keep: int = 0  # only the twins that fit best unrefined get ICP (0 = all)
    free_space_weight: float = 0.0  # + weight x trunc x the free-space violation (0 = fit alone)
    free_space_tol: float = 0.01  # [m]
    free_space_margin_px: int = 4
    support_weight: float = 0.0  # + weight x trunc x the fraction of model points under the support plane (0 = off)
    support_tol: float = 0.01  # [m] a point counts this far under the plane


SUPPORT_STANDS = 0.1  # an instance with more of its observed points under the support plane is not on it


@torch.no_grad()
def verify_and_refine(
    points: torch.Tensor,
    valid: torch.Tensor,
    quats: torch.Tensor,
    sigma: torch.Tensor,
    t: torch.Tensor,
    model: torch.Tensor,
    cfg: RefineConfig = RefineConfig(),
    *,
    normals: torch.Tensor | None = None,
    depth: torch.Tensor | None = None,
    K: torch.Tensor | None = None,
    symmetry: tuple[torch.Tensor, torch.Tensor] | None = None,
    prior: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    support: tuple[torch.Tensor, torch.Tensor] | None = None,
    info: dict | None = None,
) -> tuple[torch.Tensor, ...]:
    """ICP from each of ``cfg.top_k`` lowest-sigma anchors, keep the best fit (``RefineConfig``'s fields below).

    points B x N x 3 observed [m] (camera frame), valid B x N, quats B x A x 4 (w, x, y, z)
    of every anchor, sigma B x A, t B x 3 voted centre, model B x M x 3 model points [m].
    With ``free_space_weight`` > 0, ``depth`` (H x W [m], the frame every instance is from) and
    ``K``, a hypothesis's score is its fit plus weight x trunc x its free-space violation, read on the
    nearest depth within ``free_space_margin_px`` (``free_space_violation``). The kept pose then gets
    ``polish_iters`` more ICP steps (one hypothesis per instance: cheap; the comparison needed only
    enough steps to separate right from wrong, the answer wants to converge).
    ``normals`` (B x M x 3, model frame, ``model_normals``) make every ICP step point-to-plane and score
    the hypotheses against the surface (``surface_fit``) instead of the points. ``twin_steps`` n > 1: the
    kept pose turned by 2 pi i / n (i = 1 .. n-1) about each of the model's principal axes, through its
    centroid, makes 3 (n-1) twins; the ``twin_keep`` of them that score best unrefined (0 = all) get
    ``icp_iters`` steps, and one that then scores lower than the kept pose replaces it (before the polish).
    Returns (R B x 3 x 3, t B x 3, anchor B int64, residual B [m]: the point fit of the kept, polished
    pose). A twin that wins keeps its parent's anchor (and so the sigma the node reports); ``info``, a dict
    when given, gets ``"from_twin"``: B bool, which poses came from a twin. ``symmetry`` (``symmetry_tensors``:
    discrete B x G x 3 x 3, axis B x 3): twins that are symmetries of their object are the kept pose
    itself, so they never compete and ``twin_keep`` picks among the others; ``info["symmetric_twins"]``
    (B int) counts them. ``info["candidates"]`` = (R B x C x 3 x 3, t B x C x 3, score B x C, anchor B x C,
    fit B x C [m]): every refined hypothesis and twin with its verification score (lower is better; inf
    for a twin that is a symmetry), unpolished, for the next-best distinct poses
    (``PipelineConfig.hypotheses_per_detection``). ``prior`` (R B x 3 x 3, t B x 3, has B bool): a pose per
    instance known from elsewhere (a track's, followed from earlier frames), refined and scored like the
    anchors; where it scores lower than the best of them it is kept (before the twins), and
    ``info["from_prior"]`` (B bool) says so. ``support`` (unit normal 3 towards the camera, offset: the
    support plane, ``depth_segments.support_plane``) with ``support_weight`` > 0 adds weight x trunc x the
    fraction of a hypothesis's model points more than ``support_tol`` under the plane, for the instances with
    fewer than ``SUPPORT_STANDS`` of their valid observed points that far under it (an object beside a raised
    plane, or seen past its edge, is not on it: no term).
    A hypothesis near the truth converges onto it and fits best; a wrong one stalls
    with a larger residual, so the refined fit is a sharper test than the raw one.
    """
    B, A = sigma.shape
    if cfg.free_space_weight > 0 and (depth is None or K is None):
        raise ValueError("free_space_weight > 0 needs the depth image and K")
    k = max(1, min(int(cfg.top_k), A))
    twin_steps, twin_keep, icp_iters, trunc = cfg.twin_steps, cfg.twin_keep, cfg.icp_iters, cfg.trunc
    chunk = max(1, _MAX_HYPOTHESES // max(k, 3 * (int(twin_steps) - 1)))
    if B > chunk:  # bound the B*k x N x M distance tensors
        infos = [{} for _ in range(0, B, chunk)]
        part = lambda x, i: None if x is None else x[i : i + chunk]  # noqa: E731
        parts = [
            verify_and_refine(
                *(x[i : i + chunk] for x in (points, valid, quats, sigma, t, model)),
                cfg,
                normals=part(normals, i),
                depth=depth,
                K=K,
                info=infos[n],
                symmetry=None if symmetry is None else tuple(x[i : i + chunk] for x in symmetry),
                prior=None if prior is None else tuple(x[i : i + chunk] for x in prior),
                support=support,
            )
            for n, i in enumerate(range(0, B, chunk))
        ]
        if info is not None:
            for key, v in infos[0].items():
                if isinstance(v, tuple):  # "candidates"
                    info[key] = tuple(torch.cat(x) for x in zip(*(i[key] for i in infos), strict=True))
                else:
                    info[key] = torch.cat([x[key] for x in infos])
        return tuple(torch.cat(x) for x in zip(*parts, strict=True))
    idx = sigma.topk(k, dim=1, largest=False).indices  # B x k
    R_k = quaternion_to_matrix(quats.gather(1, idx[..., None].expand(B, k, 4))).reshape(B * k, 3, 3)
    t_k = t[:, None].expand(B, k, 3).reshape(B * k, 3)
    score_args = (depth, K, cfg.free_space_weight, cfg.free_space_tol, cfg.free_space_margin_px)
    if support is not None and cfg.support_weight > 0:
        obs_below = (points @ support[0] + support[1] < -cfg.support_tol) & valid
        stands = obs_below.sum(1) < SUPPORT_STANDS * valid.sum(1).clamp(min=1)
        score_args += ((support, stands), cfg.support_weight, cfg.support_tol)
    geom = (points, valid, model, normals, None if normals is None else point_spacing(model))  # once per call
    R_k, t_k, fit, score = _refine_and_score(*geom, R_k, t_k, k, icp_iters, trunc, *score_args)
    best = score.argmin(dim=1)
    ar = torch.arange(B, device=sigma.device)
    sel = ar * k + best
    R, t, residual, best_score = R_k[sel], t_k[sel], fit[ar, best], score[ar, best]
    anchor = idx[ar, best]
    cands = [(R_k.reshape(B, k, 3, 3), t_k.reshape(B, k, 3), score, idx, fit)]
    from_prior = torch.zeros(B, dtype=torch.bool, device=R.device)
    if prior is not None:
        R_p, t_p, fit_p, score_p = _refine_and_score(*geom, *prior[:2], 1, icp_iters, trunc, *score_args)
        from_prior = prior[2] & (score_p[:, 0] < best_score)
        R = torch.where(from_prior[:, None, None], R_p, R)
        t = torch.where(from_prior[:, None], t_p, t)
        residual = torch.where(from_prior, fit_p[:, 0], residual)
        best_score = torch.where(from_prior, score_p[:, 0], best_score)
    from_twin = torch.zeros(B, dtype=torch.bool, device=R.device)
    n_same = torch.zeros(B, dtype=torch.int64, device=R.device)
    if twin_steps > 1:
        # turns of the kept pose about the model's principal axes (through its centroid): a pose that put a
        # part on the wrong side (a bunny's ears, a mug's handle) or the object upside down starts again from
        # its twins; ICP alone cannot cross the ridge between them (docs/refine.md)
        P = _twin_rotations(model, twin_steps)  # B x E x 3 x 3, model frame
        E = P.shape[1]
        c = model.mean(1)  # B x 3, model frame
        Rc = (R @ c[..., None])[..., 0]
        R_e = (R[:, None] @ P).reshape(B * E, 3, 3)
        t_e = ((Rc + t)[:, None] - (R_e.reshape(B, E, 3, 3) @ c[:, None, :, None])[..., 0]).reshape(B * E, 3)
        same = (
            symmetric_twins(P, *symmetry)
            if symmetry is not None
            else torch.zeros(B, E, dtype=torch.bool, device=R.device)
        )
        n_same = same.sum(1)
        if 0 < twin_keep < E:  # only the twins that score best as they are get ICP: about half the cost
            _, _, _, raw = _refine_and_score(*geom, R_e, t_e, E, 0, trunc, *score_args)
            keep_idx = raw.masked_fill(same, float("inf")).topk(int(twin_keep), dim=1, largest=False).indices
            same = same.gather(1, keep_idx)
            keep = (keep_idx + ar[:, None] * E).reshape(-1)
            R_e, t_e, E = R_e[keep], t_e[keep], int(twin_keep)
        R_e, t_e, fit_e, score_e = _refine_and_score(*geom, R_e, t_e, E, icp_iters, trunc, *score_args)
        score_e = score_e.masked_fill(same, float("inf"))  # a symmetry of the object is the kept pose itself
        cands.append((R_e.reshape(B, E, 3, 3), t_e.reshape(B, E, 3), score_e, anchor[:, None].expand(B, E), fit_e))
        be = score_e.argmin(dim=1)
        win = score_e[ar, be] < best_score
        R = torch.where(win[:, None, None], R_e[ar * E + be], R)
        t = torch.where(win[:, None], t_e[ar * E + be], t)
        residual = torch.where(win, fit_e[ar, be], residual)
        from_twin = win
        from_prior = from_prior & ~win
    if info is not None:
        info["from_twin"], info["symmetric_twins"], info["from_prior"] = from_twin, n_same, from_prior
        info["candidates"] = tuple(torch.cat(x, 1) for x in zip(*cands, strict=True))
    if cfg.polish_iters > 0:
        R, t = icp(points, valid, model, R, t, cfg.polish_iters, trunc, normals)
        residual = fit_residual(points, valid, model @ R.transpose(1, 2) + t[:, None], trunc)
    return R, t, anchor, residual


class Verified(NamedTuple):
    """The verification stage's poses: B x 3 x 3, B x 3 [m], the anchor each came from, the observed ->
    model residual [m] (NaN when nothing was refined), and verify_and_refine's ``info``."""

    R: torch.Tensor
    t: torch.Tensor
    anchor: torch.Tensor
    residual: torch.Tensor
    info: dict


def verify(points, pred, center, degenerate, model, normals, symmetry, prior, depth_m, K, cfg) -> Verified:
    """The verification stage (``cfg``: a PipelineConfig): the network's anchors (and ``prior``, a track's
    pose) verified on the depth and refined by ICP; the network's lowest-sigma pose and the voted centre
    as they are when ``cfg.refines`` is off. An instance whose voting fixed no centre keeps it."""
    if not cfg.refines:
        return Verified(pred.R, center, pred.anchor, torch.full((len(center),), float("nan")), {})
    info: dict = {}
    fs = {}
    if cfg.free_space_weight > 0:
        fs = dict(
            depth=torch.from_numpy(np.ascontiguousarray(depth_m, dtype=np.float32)).to(points.device),
            K=torch.as_tensor(np.asarray(K, dtype=np.float32), device=points.device),
        )
    support = None
    if cfg.support_weight > 0:
        plane = support_plane(depth_m, K, seed=cfg.seed)
        if plane is not None:
            support = tuple(torch.as_tensor(np.float32(x), device=points.device) for x in plane)
    R, t, anchor, residual = verify_and_refine(
        points.float(),
        torch.ones(points.shape[:2], dtype=torch.bool, device=points.device),
        pred.quats.float(),
        pred.sigma.float(),
        center.float(),
        model,
        cfg.refine,
        normals=normals,
        info=info,
        symmetry=symmetry,
        prior=prior,
        support=support,
        **fs,
    )
    t = torch.where(degenerate[:, None], center, t)  # no centre, nothing to refine from
    return Verified(R, t, anchor, residual, info)
