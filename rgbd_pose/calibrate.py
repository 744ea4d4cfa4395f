"""``rgbd-pose calibrate``: fit a checkpoint's detection confidence (model/inference/confidence.py).

The checkpoint runs with pose_node's defaults on the robustness suite's ``calib`` splits
(rendered when missing: the training generators' settings with seeds of their own, so that
nothing held out or used for choices is fitted on). Every non-degenerate detection that
does not overlap a too-hidden instance is an example, labelled right when it names the
instance's object, overlaps its visible box by IoU >= 0.5 and has ADD(-S) < 0.1 diameter
(evaluate's detections.csv). The logistic fit goes to the checkpoint's ``confidence.json``.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from model.inference.confidence import CONFIDENCE_FILE, FEATURES, ConfidenceModel, fit_confidence

from . import robustness


def detection_examples(eval_dir: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(features N x len(FEATURES), right N) of an evaluate output's detections.csv, ignored ones left out."""
    with open(Path(eval_dir) / "detections.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["first_stage"] != "ignored"]
    X = np.array([[float(r[f"f_{n}"]) for n in FEATURES] for r in rows], dtype=np.float64).reshape(-1, len(FEATURES))
    return X, np.array([r["pose_right"] == "1" for r in rows], dtype=np.float64)


def calibrate(
    checkpoint: str | Path,
    data: str | Path,
    splits: list[robustness.SuiteSplit],
    work: str | Path,
    out: str | Path | None = None,
    device: str = "cpu",
    progress: bool = True,
    objects_yaml: str | Path | None = None,
    workers: int | None = None,
) -> ConfidenceModel:
    """Fit and save (``out``, default the checkpoint's confidence.json) the confidence of ``checkpoint``'s
    detections on ``splits``; ``work`` gets one evaluation folder per split."""
    from model.offline.evaluate import evaluate
    from pose_node.params import default_params, pipeline_config

    if not splits:
        raise ValueError("calibrate: no calibration splits given")
    robustness.render(data, splits, objects_yaml, workers)
    get = default_params({})
    Xs, ys = [], []
    for s in splits:
        evaluate(
            checkpoint,
            data,
            s.name,
            Path(work) / s.name,
            device=device,
            progress=progress,
            config=pipeline_config(get),
            min_visib_fract=0.3,
        )
        X, y = detection_examples(Path(work) / s.name)
        Xs.append(X)
        ys.append(y)
    X, y = np.concatenate(Xs), np.concatenate(ys)
    model = fit_confidence(
        X, y, fitted_on={"splits": [s.name for s in splits], "detections": len(y), "right": int(y.sum())}
    )
    model.save(Path(out) if out else Path(checkpoint) / CONFIDENCE_FILE)
    return model
