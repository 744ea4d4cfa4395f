"""pose_node's publish policy: which detections go out (and, in evaluate and calibrate, which are scored
as published).

A checkpoint may carry its own ``min_seg_score`` and ``min_confidence`` in ``publish.json``
(``PUBLISH_FILE``): the pair that ``rgbd-pose fit`` chose on the fit's validation split by the rule of
``rgbd-pose robustness --sweep`` (the most instances found with a right pose, at most 0.2 false
detections per image). A segmentation network trained for less time scores its regions lower, so the
node's floor of 0.6 suits one checkpoint and silences another. pose_node's parameters of those names
default to ``FROM_CHECKPOINT``: the checkpoint's pair, else the ``PublishThresholds`` defaults.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

from .results import Detection

PUBLISH_FILE = "publish.json"
CHOSEN = ("min_seg_score", "min_confidence")  # the thresholds a checkpoint's publish.json may give
FROM_CHECKPOINT = -1.0  # a parameter value: the checkpoint's publish.json, else the PublishThresholds default


def read_chosen_thresholds(directory: str | Path) -> dict[str, float]:
    """``{"min_seg_score": .., "min_confidence": ..}`` of checkpoint ``directory``'s publish.json, or {}
    when it has none. ValueError names the file and the entry that is missing or outside [0, 1]."""
    path = Path(directory) / PUBLISH_FILE
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON ({exc})") from exc
    out = {}
    for name in CHOSEN:
        v = data.get(name) if isinstance(data, dict) else None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not 0.0 <= v <= 1.0:
            raise ValueError(f"{path}: {name} must be a number in [0, 1], got {v!r}")
        out[name] = float(v)
    return out


def write_chosen_thresholds(directory: str | Path, chosen: dict, chosen_on: dict) -> Path:
    """Write checkpoint ``directory``'s publish.json: ``chosen`` (the ``CHOSEN`` thresholds) and
    ``chosen_on`` (where and by what rule they were chosen, with the figures there)."""
    path = Path(directory) / PUBLISH_FILE
    path.write_text(json.dumps({n: float(chosen[n]) for n in CHOSEN} | {"chosen_on": chosen_on}, indent=1) + "\n")
    read_chosen_thresholds(directory)  # what was written reads back
    return path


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
        if self.min_seg_score < 0 or self.min_confidence < 0:
            raise ValueError("min_seg_score / min_confidence is FROM_CHECKPOINT: resolve them with with_chosen()")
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

    def with_chosen(self, chosen: dict[str, float]) -> PublishThresholds:
        """These thresholds with each ``CHOSEN`` one that is ``FROM_CHECKPOINT`` (any negative value)
        replaced by ``chosen``'s (a checkpoint's ``read_chosen_thresholds``), else by the default."""
        defaults = PublishThresholds()
        return replace(self, **{f: chosen.get(f, getattr(defaults, f)) for f in CHOSEN if getattr(self, f) < 0})
