"""``rgbd-pose calibrate``: fit a checkpoint's detection confidence (model/inference/confidence.py) and
pose covariance (model/inference/uncertainty.py).

The checkpoint runs with pose_node's defaults on the robustness suite's ``calib`` splits
(rendered when missing: the training generators' settings with seeds of their own, so that
nothing held out or used for choices is fitted on). Every non-degenerate detection that
does not overlap a too-hidden instance is an example, labelled right when it names the
instance's object, overlaps its visible box by IoU >= 0.5 and has ADD(-S) < 0.1 diameter
(evaluate's detections.csv). The logistic fit goes to the checkpoint's ``confidence.json``.

The covariance is fitted on the same runs, on the detections pose_node would publish (its default
thresholds: the checkpoint's publish.json where it has one; with the confidence just fitted) that
found an instance of their object: their error
vectors against it, from evaluate's detections.csv. It goes to the checkpoint's ``covariance.json``;
with fewer detections than the fit needs (``uncertainty.MIN_DETECTIONS``) it is not fitted, and an
existing covariance.json is left as it is.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from model.inference.confidence import CONFIDENCE_FILE, FEATURES, ConfidenceModel, fit_confidence
from model.inference.publish import PublishThresholds
from model.inference.uncertainty import (
    COVARIANCE_FILE,
    MIN_DETECTIONS,
    CovarianceModel,
    error_components,
    fit_covariance,
)
from model.inference.uncertainty import FEATURES as COV_FEATURES

from . import robustness


def detection_examples(eval_dir: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(features N x len(FEATURES), right N) of an evaluate output's detections.csv, ignored ones left out."""
    with open(Path(eval_dir) / "detections.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["first_stage"] != "ignored"]
    X = np.array([[float(r[f"f_{n}"]) for n in FEATURES] for r in rows], dtype=np.float64).reshape(-1, len(FEATURES))
    return X, np.array([r["pose_right"] == "1" for r in rows], dtype=np.float64)


def covariance_examples(
    eval_dir: str | Path, confidence: ConfidenceModel, publish: PublishThresholds | None = None
) -> tuple[np.ndarray, list[dict]]:
    """(covariance features N x len(COV_FEATURES), error_components per detection) of an evaluate output's
    true detections that ``publish`` accepts, their confidence recomputed by ``confidence``."""
    publish = publish or PublishThresholds()
    with open(Path(eval_dir) / "detections.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["first_stage"] == "true"]
    feats, samples = [], []
    for r in rows:
        conf = confidence(np.array([float(r[f"f_{n}"]) for n in FEATURES]))
        if not (
            float(r["sigma"]) <= publish.max_sigma
            and float(r["inlier_ratio"]) >= publish.min_inlier_ratio
            and float(r["seg_score"]) >= publish.min_seg_score
            and conf >= publish.min_confidence
        ):
            continue
        v = {k: float(r[k]) for k in r if k.startswith(("t_", "err_", "axis_"))}
        axis = np.array([v["axis_x"], v["axis_y"], v["axis_z"]])
        feats.append([float(r[f"c_{n}"]) for n in COV_FEATURES])
        samples.append(
            error_components(
                np.array([v["err_tx"], v["err_ty"], v["err_tz"]]),
                np.array([v["err_rx"], v["err_ry"], v["err_rz"]]),
                np.array([v["t_x"], v["t_y"], v["t_z"]]),
                axis if np.linalg.norm(axis) > 0 else None,
            )
        )
    return np.array(feats, dtype=np.float64).reshape(-1, len(COV_FEATURES)), samples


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
    params: dict | None = None,
) -> tuple[ConfidenceModel, CovarianceModel | None]:
    """Fit and save the confidence and the covariance of ``checkpoint``'s detections on ``splits``
    (``out``: a folder for confidence.json and covariance.json, default the checkpoint); ``work`` gets
    one evaluation folder per split. ``params``: pose_node parameters other than their defaults, for the
    pipeline the fit is for. The covariance is None when too few detections were published."""
    from model.inference.publish import read_chosen_thresholds
    from model.offline.evaluate import evaluate
    from pose_node.params import default_params, pipeline_config, publish_thresholds

    if not splits:
        raise ValueError("calibrate: no calibration splits given")
    robustness.render(data, splits, objects_yaml, workers)
    get = default_params(params or {})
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
    fitted_on = {"splits": [s.name for s in splits], **({"params": dict(params)} if params else {})}
    model = fit_confidence(X, y, fitted_on={**fitted_on, "detections": len(y), "right": int(y.sum())})
    out = Path(out) if out else Path(checkpoint)
    out.mkdir(parents=True, exist_ok=True)
    model.save(out / CONFIDENCE_FILE)
    publish = publish_thresholds(get, read_chosen_thresholds(checkpoint))  # what the node publishes
    cov = covariance_on([Path(work) / s.name for s in splits], model, publish, out, fitted_on)
    return model, cov


def covariance_on(
    eval_dirs: list[Path], confidence: ConfidenceModel, publish: PublishThresholds, out: str | Path, fitted_on: dict
) -> CovarianceModel | None:
    """Fit the covariance on the true detections of ``eval_dirs`` (evaluate outputs) that ``publish``
    accepts, and save it as ``out``/covariance.json; None (an existing file left as it is) when fewer
    than ``MIN_DETECTIONS`` are published."""
    parts = [covariance_examples(d, confidence, publish) for d in eval_dirs]
    F = np.concatenate([p[0] for p in parts])
    samples = [x for p in parts for x in p[1]]
    if len(samples) < MIN_DETECTIONS:
        return None
    thresholds = {"min_seg_score": publish.min_seg_score, "min_confidence": publish.min_confidence}
    cov = fit_covariance(F, samples, fitted_on={**fitted_on, "detections": len(samples), "published_at": thresholds})
    cov.save(Path(out) / COVARIANCE_FILE)
    return cov
