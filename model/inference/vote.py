"""The voting stage: each instance's centre from its points' predicted directions (voting_cuda's RANSAC),
and the spread of the inlier lines about it (a covariance feature, model/inference/uncertainty.py)."""

from __future__ import annotations

from typing import NamedTuple

import torch

from voting_cuda import ransac_vote

from .uncertainty import vote_spread


class Votes(NamedTuple):
    center: torch.Tensor  # B x 3 [m]
    inlier_ratio: torch.Tensor  # B
    inlier_count: torch.Tensor  # B
    degenerate: torch.Tensor  # B bool: no centre could be fixed
    spread: torch.Tensor  # B [m], NaN without inliers


def vote(points: torch.Tensor, directions: torch.Tensor, cfg) -> Votes:
    """B x N x 3 points, B x N x 3 unit directions -> Votes; ``cfg``: a PipelineConfig (its voting settings
    and seed: the same frame gives the same centres)."""
    gen = torch.Generator(device=points.device).manual_seed(cfg.seed)
    v = ransac_vote(
        points,
        directions,
        hyps_per_round=cfg.vote_hyps_per_round,
        max_rounds=cfg.vote_max_rounds,
        inlier_threshold=cfg.vote_inlier_threshold,
        generator=gen,
    )
    spread = vote_spread(points.float(), directions.float(), v.center.float(), cfg.vote_inlier_threshold)
    return Votes(v.center, v.inlier_ratio, v.inlier_count, v.degenerate, spread)
