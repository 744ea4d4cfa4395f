"""Depth-based hypothesis verification with ICP (beyond the paper; off in its config).

Why: on the demo set the deviation heads usually place *some* anchor's rotation near
the truth, but the sigma head often ranks another first (docs/training.md measures
this). The observed point cloud can tell them apart: under the right rotation the
model's surface passes through the observed points. So, per instance:

1. ICP from each of the ``top_k`` anchors with the lowest sigma, at the voted centre:
   ``icp_iters`` point-to-point steps (each observed point pairs with its nearest
   posed model point within the truncation; weighted Kabsch);
2. keep the hypothesis whose refined pose fits best: mean truncated distance from
   each observed point to its nearest model point (one-sided, since the camera sees
   a partial surface; truncated, so that segmentation outliers cannot dominate).

A hypothesis near the truth converges onto it and a wrong one stalls, so refined fits
separate them better than raw ones (docs/refine.md). Symmetric objects need nothing
special: equivalent poses fit equally well. The reported uncertainty stays the
network's sigma of the chosen anchor; the fit residual is reported beside it.
Batched over instances and hypotheses (in chunks, to bound memory), torch only.
"""

from __future__ import annotations

import torch

from .rotations import quaternion_to_matrix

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


def icp(points: torch.Tensor, valid: torch.Tensor, model: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
        iters: int, trunc: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Point-to-point ICP of B poses: each observed point pairs with its nearest posed model point."""
    for _ in range(max(0, int(iters))):
        posed = model @ R.transpose(1, 2) + t[:, None]
        d, j = _nearest(points, posed)
        w = (valid & (d < trunc)).to(points.dtype)
        enough = w.sum(-1) >= 6  # Kabsch on fewer correspondences is unstable: keep that pose
        corr = model.gather(1, j[..., None].expand(-1, -1, 3))  # model-frame partner of each observed point
        R_new, t_new = kabsch(corr, points, w)
        R = torch.where(enough[:, None, None], R_new, R)
        t = torch.where(enough[:, None], t_new, t)
    return R, t


@torch.no_grad()
def verify_and_refine(points: torch.Tensor, valid: torch.Tensor, quats: torch.Tensor, sigma: torch.Tensor,
                      t: torch.Tensor, model: torch.Tensor, top_k: int = 10, icp_iters: int = 5,
                      trunc: float = 0.02) -> tuple[torch.Tensor, ...]:  # fmt: skip
    """ICP from each of the ``top_k`` lowest-sigma anchors, keep the best fit.

    points B x N x 3 observed [m] (camera frame), valid B x N, quats B x A x 4 (w, x, y, z)
    of every anchor, sigma B x A, t B x 3 voted centre, model B x M x 3 model points [m].
    Returns (R B x 3 x 3, t B x 3, anchor B int64, residual B [m] of the kept pose).
    A hypothesis near the truth converges onto it and fits best; a wrong one stalls
    with a larger residual, so the refined fit is a sharper test than the raw one.
    """
    B, A = sigma.shape
    k = max(1, min(int(top_k), A))
    chunk = max(1, _MAX_HYPOTHESES // k)
    if B > chunk:  # bound the B*k x N x M distance tensors
        parts = [verify_and_refine(points[i:i + chunk], valid[i:i + chunk], quats[i:i + chunk], sigma[i:i + chunk],
                                   t[i:i + chunk], model[i:i + chunk], top_k, icp_iters, trunc)
                 for i in range(0, B, chunk)]  # fmt: skip
        return tuple(torch.cat(x) for x in zip(*parts, strict=True))
    N, M = points.shape[1], model.shape[1]
    idx = sigma.topk(k, dim=1, largest=False).indices  # B x k
    R_k = quaternion_to_matrix(quats.gather(1, idx[..., None].expand(B, k, 4))).reshape(B * k, 3, 3)
    flat = lambda x, n: x[:, None].expand(B, k, *x.shape[1:]).reshape(B * k, n, *x.shape[2:])  # noqa: E731
    obs, ok, mdl = flat(points, N), flat(valid, N), flat(model, M)
    R_k, t_k = icp(obs, ok, mdl, R_k, t[:, None].expand(B, k, 3).reshape(B * k, 3), icp_iters, trunc)
    fit = fit_residual(obs, ok, mdl @ R_k.transpose(1, 2) + t_k[:, None], trunc).reshape(B, k)
    fit = fit.nan_to_num(nan=float("inf"))  # a hypothesis that went numerically bad never wins
    best = fit.argmin(dim=1)
    ar = torch.arange(B, device=sigma.device)
    sel = ar * k + best
    return R_k[sel], t_k[sel], idx[ar, best], fit[ar, best]
