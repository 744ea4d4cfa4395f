"""Detection confidence: the probability that a detection's pose is right, from how well it fits.

The segmentation score alone (the mean class probability over the region) separates right
detections from wrong ones poorly once the images differ from the training data: a floor
patch or a distractor can be labelled an object with high probability. The posed model says
more. Per detection, ``pose_features`` reads:

- ``seg_score``, ``sigma`` (the chosen anchor's predicted error), ``inlier_ratio`` (voting),
  ``fit_residual`` (the refinement's mean observed-to-model distance, in object diameters),
  ``log_points`` (log of the region's valid depth points);
- ``silhouette``: of the posed model's points that project into the image and are not hidden
  behind nearer observed depth, the fraction that lands in the segmented region. A wrong class
  or a pose that sticks out of the object projects outside it;
- ``coverage``: the fraction of the region's pixels that the posed model's projection covers;
- ``free_space``: the fraction of the posed model's points that lie in front of the observed
  depth (``refine.free_space_violation``): the camera saw through them.

``ConfidenceModel`` is a logistic regression on those, fitted (``fit_confidence``) on
detections of calibration splits rendered with the training generators' settings, labelled
right when the detection names an instance's object, overlaps its visible box by IoU >= 0.5
and has ADD(-S) < 0.1 diameter (``rgbd-pose calibrate``). A checkpoint directory carries it
as ``confidence.json``; pose_node publishes a pose only when its confidence reaches
``min_confidence`` and reports the confidence on /diagnostics. docs/robustness.md has the
figures.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

FEATURES = ("seg_score", "sigma", "inlier_ratio", "fit_residual", "log_points", "silhouette", "coverage", "free_space")
CONFIDENCE_FILE = "confidence.json"
OCCLUSION_TOL = 0.01  # [m] an observed reading this much nearer than a model point hides it
FREE_SPACE_TOL = 0.015  # [m] a model point this much nearer than the observed reading is in free space


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """N x 3 camera-frame points [m] -> N x 2 pixel coordinates (u, v)."""
    z = np.maximum(points_cam[:, 2:3], 1e-6)
    return points_cam[:, :2] / z * np.array([K[0][0], K[1][1]]) + np.array([K[0][2], K[1][2]])


def pose_features(
    R: np.ndarray,
    t: np.ndarray,
    mask: np.ndarray,
    depth_m: np.ndarray,
    K: np.ndarray,
    model_points: np.ndarray,
    diameter: float,
    seg_score: float,
    sigma: float,
    inlier_ratio: float,
    fit_residual_m: float,
    valid_points: int,
    box: tuple[int, int, int, int] | None = None,
) -> np.ndarray:
    """The ``FEATURES`` of one detection (module docstring): pose R (3 x 3), t (3,) [m] of the model
    points (M x 3 [m], model frame), its segmented region ``mask`` (H x W bool) and that region's box
    (x0, y0, x1, y1, exclusive; default: found from the mask), the frame's depth."""
    from .refine import free_space_violation

    H, W = depth_m.shape
    posed = model_points @ R.T + t
    uv = np.round(project(posed, K)).astype(np.int64)
    inside = (posed[:, 2] > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    u, v, z = uv[inside, 0], uv[inside, 1], posed[inside, 2]
    silhouette = coverage = 0.0
    if len(u):
        in_mask = mask[v, u]
        obs = depth_m[v, u]
        seen = (~(~in_mask & (obs > 0) & (obs < z - OCCLUSION_TOL))).sum()  # not hidden behind nearer depth
        silhouette = float(in_mask.sum() / seen) if seen else 0.0
        # grow each projected point by the points' spacing in pixels, so the footprint is a surface; drawn
        # on the box of the points and the region only (a full-frame dilation costs ~1 ms)
        extent = float(np.ptp(u) + np.ptp(v)) / 2
        r = max(1, round(1.5 * extent / np.sqrt(len(model_points))))
        bx0, by0, bx1, by1 = box if box is not None else (0, 0, W, H)
        mv, mu = np.nonzero(mask[by0:by1, bx0:bx1])
        mv, mu = mv + by0, mu + bx0
        if mu.size:
            u0, v0 = max(0, min(u.min(), mu.min()) - r), max(0, min(v.min(), mv.min()) - r)
            u1, v1 = min(W, max(u.max(), mu.max()) + r + 1), min(H, max(v.max(), mv.max()) + r + 1)
            footprint = np.zeros((v1 - v0, u1 - u0), np.uint8)
            footprint[v - v0, u - u0] = 1
            footprint = cv2.dilate(footprint, np.ones((2 * r + 1, 2 * r + 1), np.uint8))
            coverage = float(footprint[mv - v0, mu - u0].mean())
    depth = torch.from_numpy(np.ascontiguousarray(depth_m, dtype=np.float32))
    free = float(
        free_space_violation(
            torch.from_numpy(posed.astype(np.float32)),
            depth,
            torch.as_tensor(np.asarray(K, dtype=np.float32)),
            FREE_SPACE_TOL,
        )
    )
    fit = fit_residual_m / diameter if np.isfinite(fit_residual_m) else 0.0
    return np.array(
        [seg_score, sigma, inlier_ratio, fit, np.log(max(valid_points, 1)), silhouette, coverage, free],
        dtype=np.float64,
    )


@dataclass(frozen=True)
class ConfidenceModel:
    """p(right) = sigmoid(weights . (features - mean) / scale + bias), over ``features``."""

    features: tuple[str, ...]
    mean: tuple[float, ...]
    scale: tuple[float, ...]
    weights: tuple[float, ...]
    bias: float
    fitted_on: dict | None = None  # what it was fitted on: splits, detections, positives

    def __post_init__(self):
        n = len(self.features)
        if unknown := set(self.features) - set(FEATURES):
            raise ValueError(f"ConfidenceModel: unknown features {sorted(unknown)}; known: {FEATURES}")
        if not (len(self.mean) == len(self.scale) == len(self.weights) == n):
            raise ValueError(f"ConfidenceModel: {n} features need as many means, scales and weights")
        if min(self.scale, default=1.0) <= 0:
            raise ValueError("ConfidenceModel: every scale must be positive")

    def __call__(self, feats: np.ndarray) -> np.ndarray | float:
        """``FEATURES`` rows (N x len(FEATURES)) -> p(right) per row; one row (len(FEATURES),) -> a float."""
        f = np.asarray(feats, dtype=np.float64)
        cols = [FEATURES.index(n) for n in self.features]
        x = (np.atleast_2d(f)[:, cols] - np.array(self.mean)) / np.array(self.scale)
        p = 1.0 / (1.0 + np.exp(-(x @ np.array(self.weights) + self.bias)))
        return float(p[0]) if f.ndim == 1 else p

    def save(self, path) -> None:
        Path(path).write_text(json.dumps(asdict(self), indent=1) + "\n")

    @classmethod
    def load(cls, path) -> ConfidenceModel:
        try:
            d = json.loads(Path(path).read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(
                f"{path}: not valid JSON, truncated or corrupted? ({exc}); refit it with rgbd-pose calibrate"
            ) from exc
        try:
            m = cls(
                tuple(d["features"]),
                tuple(d["mean"]),
                tuple(d["scale"]),
                tuple(d["weights"]),
                float(d["bias"]),
                d.get("fitted_on"),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: not a confidence model ({type(exc).__name__}: {exc})") from exc
        return m


def load_confidence(directory) -> ConfidenceModel | None:
    """A checkpoint directory's ``confidence.json``, or None when it has none."""
    path = Path(directory) / CONFIDENCE_FILE
    return ConfidenceModel.load(path) if path.is_file() else None


def fit_confidence(
    X: np.ndarray, y: np.ndarray, features: tuple[str, ...] = FEATURES, l2: float = 1e-3, fitted_on: dict | None = None
) -> ConfidenceModel:
    """Logistic regression of labels y (N, 1 = right) on ``FEATURES`` rows X (N x len(FEATURES)),
    standardised, L2-penalised (``l2`` x |w|^2), by L-BFGS."""
    y = np.asarray(y, dtype=np.float64)
    if len(y) < 2 * len(features) or y.min() == y.max():
        raise ValueError(f"fit_confidence: {len(y)} detections, {int(y.sum())} right: need both kinds, and more")
    cols = [FEATURES.index(n) for n in features]
    x = np.asarray(X, dtype=np.float64)[:, cols]
    mean, scale = x.mean(0), x.std(0)
    scale[scale < 1e-9] = 1.0
    xt = torch.tensor((x - mean) / scale, dtype=torch.float64)
    yt = torch.tensor(y, dtype=torch.float64)
    w = torch.zeros(len(cols), dtype=torch.float64, requires_grad=True)
    b = torch.zeros((), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=500, tolerance_grad=1e-10, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(xt @ w + b, yt) + l2 * (w**2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return ConfidenceModel(
        tuple(features),
        tuple(mean.tolist()),
        tuple(scale.tolist()),
        tuple(w.detach().tolist()),
        float(b.detach()),
        fitted_on,
    )
