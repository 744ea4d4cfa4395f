"""What the pipeline returns per frame: ``Detection`` (with its ``Hypothesis`` alternatives) and
``Skipped``; the orders and scores that the node, evaluate and replay rank detections by."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Hypothesis:
    """A next-best pose of a detection (``Detection.alternatives``)."""

    R_m2c: np.ndarray  # 3 x 3
    t_m2c: np.ndarray  # (3,) [m]
    confidence: float  # the ConfidenceModel's p(right) of this pose; NaN without one


class Cancelled(Exception):
    """Raised by an ``estimate(check=)`` callback to abandon the frame in progress (shutdown, deactivate)."""


@dataclass(frozen=True, eq=False)
class Detection:
    obj_id: int
    class_idx: int
    R_m2c: np.ndarray  # 3 x 3
    t_m2c: np.ndarray  # (3,) [m]
    sigma: float  # the chosen anchor's predicted normalised error
    sigma_all: np.ndarray  # A
    anchor: int
    inlier_ratio: float
    inlier_count: int
    valid_points: int  # mask & valid depth pixels of the instance
    degenerate: bool  # voting could not fix a centre: never publish
    box: tuple[int, int, int, int]
    seg_score: float
    fit_residual_m: float = float("nan")  # mean observed->model distance after refinement (when on)
    # the pose is a twin's (model/inference/refine.py): turned away from the anchor whose sigma is reported
    from_twin: bool = False
    # the pose is the prior's (PosePipeline.estimate's priors: a track's), refined; it fitted better than the anchors'
    from_prior: bool = False
    # p(the pose is right) from the checkpoint's ConfidenceModel (model/inference/confidence.py); NaN without one
    confidence: float = float("nan")
    features: np.ndarray | None = None  # model/inference/confidence.py's FEATURES, when the pipeline computes them
    # the spread [m] of the voting inliers' lines about the voted centre (model/inference/uncertainty.py)
    vote_spread_m: float = float("nan")
    # model/inference/uncertainty.py's FEATURES, and the 6 x 6 pose covariance [m^2, rad^2; x y z, rotation
    # about X Y Z, camera frame] from the checkpoint's CovarianceModel (None without one)
    covariance_features: np.ndarray | None = None
    covariance: np.ndarray | None = None
    # the next-best distinct poses, best first (PipelineConfig.hypotheses_per_detection - 1 at most)
    alternatives: tuple[Hypothesis, ...] = ()


def detection_score(d) -> float:
    """A detection's score in [0, 1] (BOP results, ~/detections): its confidence, else 1 - sigma (no confidence
    model); ``d``: anything with ``confidence`` and ``sigma``."""
    return float(d.confidence) if np.isfinite(d.confidence) else float(np.clip(1.0 - d.sigma, 0.0, 1.0))


def most_confident_first(detections: list) -> list:
    """Detections by falling confidence; by rising sigma where they have none (no confidence model)."""
    return sorted(detections, key=lambda d: (-d.confidence if np.isfinite(d.confidence) else 0.0, d.sigma))


@dataclass(frozen=True, eq=False)
class Skipped:
    """An instance that could not be estimated, and why (for diagnostics)."""

    obj_id: int
    box: tuple[int, int, int, int]
    reason: str


def duplicate_score(d: Detection) -> float:
    """Which of two detections of one object to keep: the confidence, else the segmentation score."""
    if d.degenerate:
        return float("-inf")
    c = d.confidence
    return float(c) if c is not None and np.isfinite(c) else float(d.seg_score)
