"""Losses of the method (method.md): L = L_R + 2 L_reg + 5 L_t.

* ShapeMatch L_i of rotation R_i against the ground truth R~ over model points x:
  asymmetric mean_x |R_i x - R~ x|; symmetric mean_x1 min_x2 |R_i x1 - R~ x2|.
  Normalised: d_i = L_i / diameter.
* L_R = mean_i (ln sigma_i + d_i / sigma_i): minimal at sigma_i = d_i, so sigma
  is a predicted normalised error, not a confidence.
* L_reg = mean_i max(0, max_{j != i} |<q_i, a_j>| - |<q_i, a_i>|): keeps each
  prediction in its anchor's cell. Absolute dot products handle the double cover.
* L_t = smooth-L1 between predicted unit vectors and (t~ - p) / |t~ - p|.
* The regression baseline (ablation): one quaternion, L = mean d + 5 L_t.
* Beyond the paper, optional (``LossWeights.ranking``, 0 = the paper's loss):
  L_rank = cross-entropy between softmax(-ln sigma) and softmax(-d / tau), which
  trains the *selection* (lowest sigma = lowest ShapeMatch error) directly. L_R
  only regresses each sigma_i to d_i; its gradient for the winning anchor is
  small, and the first training run (docs/training.md) found the deviation heads
  right but the sigma ranking wrong. Soft targets keep ties (symmetries) tied.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch.nn import functional as F

from ..inference.rotations import quaternion_to_matrix


@dataclass(frozen=True)
class LossWeights:
    rotation: float = 1.0
    regulariser: float = 2.0  # 0 for the "without L_reg" ablation
    translation: float = 5.0
    ranking: float = 0.0  # L_rank weight; 0 = the paper's loss
    ranking_tau: float = 0.02  # temperature of the soft best-anchor target, in units of d


class LossTerms(NamedTuple):
    total: torch.Tensor
    rotation: torch.Tensor  # L_R (or mean d for the regression baseline)
    regulariser: torch.Tensor
    translation: torch.Tensor
    ranking: torch.Tensor  # L_rank (0 unless LossWeights.ranking > 0)
    shape_match: torch.Tensor  # B x A normalised ShapeMatch d_i, detached


def shape_match(
    quats: torch.Tensor,
    R_gt: torch.Tensor,
    model_points: torch.Tensor,
    symmetric: torch.Tensor,
    anchor_chunk: int = 8,
) -> torch.Tensor:
    """B x A ShapeMatch distances [m] of each predicted rotation against R_gt.

    Args:
        quats: B x A x 4 predictions; R_gt: B x 3 x 3; model_points: B x M x 3 [m];
        symmetric: B bool; symmetric objects use nearest-neighbour matching
            (torch.cdist, ``anchor_chunk`` anchors at a time to bound memory).
    """
    R = quaternion_to_matrix(quats)  # B x A x 3 x 3
    pred = model_points[:, None] @ R.transpose(-1, -2)  # B x A x M x 3
    gt = (model_points @ R_gt.transpose(-1, -2))[:, None]  # B x 1 x M x 3
    out = torch.linalg.vector_norm(pred - gt, dim=-1).mean(-1)  # asymmetric: corresponding points
    sym = symmetric.to(torch.bool)
    if bool(sym.any()):
        idx = sym.nonzero()[:, 0]
        p, g = pred[idx], gt[idx]
        nn = torch.cat(
            [
                torch.cdist(p[:, a : a + anchor_chunk], g.expand(-1, p[:, a : a + anchor_chunk].shape[1], -1, -1))
                .min(-1)
                .values.mean(-1)
                for a in range(0, p.shape[1], anchor_chunk)
            ],
            dim=1,
        )
        out = out.index_put((idx,), nn)
    return out


def rotation_loss(d: torch.Tensor, sigma_logits: torch.Tensor) -> torch.Tensor:
    """L_R = mean(ln sigma + d / sigma), sigma = sigmoid(logits), computed stably from the logits."""
    log_sigma = F.logsigmoid(sigma_logits)
    return (log_sigma + d * torch.exp(-log_sigma)).mean()


def ranking_loss(d: torch.Tensor, sigma_logits: torch.Tensor, tau: float = 0.02) -> torch.Tensor:
    """L_rank: cross-entropy of the anchor choice softmax(-ln sigma) against softmax(-d / tau).

    Minimal when the anchor with the lowest ShapeMatch error d also has the lowest
    sigma; ``d`` is treated as a constant target.
    """
    target = torch.softmax(-d.detach() / tau, dim=-1)
    logits = -F.logsigmoid(sigma_logits)  # -ln sigma: larger = more certain
    return -(target * torch.log_softmax(logits, dim=-1)).sum(-1).mean()


def anchor_regulariser(quats: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """L_reg: B x A x 4 predictions, A x 4 anchors. 0 when every q_i is nearest its own anchor."""
    dots = (quats @ anchors.t().to(quats.dtype)).abs()  # B x A x A, |<q_i, a_j>|
    own = dots.diagonal(dim1=-2, dim2=-1)
    others = dots.masked_fill(torch.eye(anchors.shape[0], dtype=torch.bool, device=dots.device), float("-inf"))
    return F.relu(others.max(-1).values - own).mean()


def translation_loss(
    directions: torch.Tensor, points: torch.Tensor, t_gt: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Smooth-L1 of predicted unit vectors against the unit vectors from each point to t_gt."""
    target = F.normalize(t_gt[:, None, :] - points, dim=-1)
    per_point = F.smooth_l1_loss(directions, target, reduction="none").sum(-1)
    if mask is None:
        return per_point.mean()
    m = mask.to(per_point.dtype)
    return (per_point * m).sum() / m.sum().clamp_min(1.0)


def pose_loss(
    out,
    anchors: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    points: torch.Tensor,
    model_points: torch.Tensor,
    diameters: torch.Tensor,
    symmetric: torch.Tensor,
    weights: LossWeights = LossWeights(),
    regression: bool = False,
) -> LossTerms:
    """Total loss from a PoseOutput and the ground truth (R_gt, t_gt [m]) of each instance.

    ``regression=True`` is the ablation baseline: one quaternion per instance,
    ShapeMatch only, no sigma and no regulariser.
    """
    d = shape_match(out.quats, R_gt, model_points, symmetric) / diameters[:, None]
    l_t = translation_loss(out.directions, points, t_gt)
    zero = d.new_zeros(())
    l_rank = zero
    if regression:
        l_rot, l_reg = d.mean(), zero
    else:
        l_rot = rotation_loss(d, out.sigma_logits)
        l_reg = anchor_regulariser(out.quats, anchors) if weights.regulariser else zero
        if weights.ranking:
            l_rank = ranking_loss(d, out.sigma_logits, weights.ranking_tau)
    total = (
        weights.rotation * l_rot + weights.regulariser * l_reg + weights.translation * l_t + weights.ranking * l_rank
    )
    return LossTerms(total, l_rot, l_reg, l_t, l_rank, d.detach())


def batch_pose_loss(
    out, anchors: torch.Tensor, batch: dict, weights: LossWeights = LossWeights(), regression: bool = False
) -> LossTerms:
    """``pose_loss`` of a training batch (``model.offline.dataset``'s keys: R_gt, t_gt, points, ...)."""
    return pose_loss(
        out,
        anchors,
        batch["R_gt"],
        batch["t_gt"],
        batch["points"],
        batch["model_points"],
        batch["diameter"],
        batch["symmetric"],
        weights,
        regression=regression,
    )
