"""pose_node's publish policy: which detections go out (and, in evaluate and calibrate, which are scored
as published)."""

from __future__ import annotations

from dataclasses import dataclass

from .results import Detection


@dataclass(frozen=True)
class PublishThresholds:
    """pose_node's publish thresholds; the defaults are the node's (max_sigma, min_inlier_ratio, ...).

    ``min_confidence`` > 0 needs the checkpoint's confidence model: a detection without a confidence
    is then not published.
    """

    max_sigma: float = 0.5
    min_inlier_ratio: float = 0.2
    min_seg_score: float = 0.6
    min_confidence: float = 0.5

    def reason(self, d: Detection) -> str | None:
        """Why detection ``d`` is not published, or None when it passes every threshold."""
        if d.degenerate:
            return "degenerate voting"
        if d.sigma > self.max_sigma:
            return f"sigma {d.sigma:.3f} > max_sigma {self.max_sigma}"
        if d.inlier_ratio < self.min_inlier_ratio:
            return f"inlier ratio {d.inlier_ratio:.2f} < min_inlier_ratio {self.min_inlier_ratio}"
        if d.seg_score < self.min_seg_score:
            return f"segmentation score {d.seg_score:.2f} < min_seg_score {self.min_seg_score}"
        if self.min_confidence > 0 and not d.confidence >= self.min_confidence:  # NaN (no model): not published
            return f"confidence {d.confidence:.2f} < min_confidence {self.min_confidence}"
        return None

    def accepts(self, d: Detection) -> bool:
        return self.reason(d) is None
