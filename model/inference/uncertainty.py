"""Pose covariance: a calibrated 6 x 6 covariance of each detection's pose, from how it was found.

The error model. Let ``r`` be the unit ray from the camera to the estimated centre and ``P = I - r r^T``.

- Translation: the error ``t_est - t_true`` [m] is Gaussian with standard deviation ``s_lat`` across the
  ray and ``s_depth`` along it: ``C_t = s_lat^2 P + s_depth^2 r r^T``.
- Rotation: the error is the rotation vector ``w`` of ``R_est R_true^T`` in the camera frame (so that
  ``R_est = Exp(w) R_true``, a rotation about the camera's x, y and z axes), Gaussian with standard
  deviation ``s_rot`` per axis, against the nearest of the object's symmetric equivalents of the true
  pose. About a continuous symmetry axis ``a`` (camera frame) the rotation is not observable: the
  variance there is that of an angle uniform on (-pi, pi], pi^2 / 3, and ``C_r = s_rot^2 (I - a a^T) +
  pi^2/3 a a^T``.
- Translation and rotation errors are taken as uncorrelated (the 6 x 6 is block diagonal), in ROS's
  order x, y, z, rotation about X, Y, Z, in m^2 and rad^2.

Each of ``s_lat``, ``s_depth`` and ``s_rot`` is ``exp(w . [1, features])``, over ``FEATURES``: what the
pipeline knows of the instance, as logs: the chosen anchor's sigma, the refinement's residual and the
spread of the voting inliers (both in object diameters), the number of valid depth points and the
distance. The object's size is left out on purpose: with a handful of objects to fit on, it would act
as a per-object constant and extrapolate wildly to a user's object of another size.
``fit_covariance`` finds the weights by the Gaussian likelihood of the errors of a calibration split's
detections (a convex problem in the log standard deviations), then scales each standard deviation so
that 68.3% of those errors lie within 1 sigma per axis, as a Gaussian's do (the likelihood alone
widens every sigma to cover the heavy tail of wrong poses). A checkpoint directory carries the
result as ``covariance.json`` (``rgbd-pose calibrate``); docs/robustness.md checks it on held-out
splits.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

COVARIANCE_FILE = "covariance.json"
FEATURES = ("log_sigma", "log_residual", "log_points", "log_spread", "log_distance")
COMPONENTS = ("lateral", "depth", "rotation")  # the standard deviations the model predicts
GAUSS_1SIGMA = math.erf(1 / math.sqrt(2))  # 0.6827: the mass of a Gaussian within 1 sigma
UNIFORM_ANGLE_VAR = math.pi**2 / 3  # variance of an angle uniform on (-pi, pi]
_FLOOR = 1e-6  # logs of features are taken of at least this
MIN_DETECTIONS = 10 * (len(FEATURES) + 1)  # the fewest detections fit_covariance fits on


def vote_spread(points: torch.Tensor, directions: torch.Tensor, center: torch.Tensor, theta: float) -> torch.Tensor:
    """B x N x 3 points and unit directions, B x 3 voted centres -> B RMS distance [m] of the inlier lines to
    the centre (an inlier points at it within cosine ``theta``, voting_cuda's rule); NaN without inliers."""
    d = center[:, None, :] - points
    along = (d * directions).sum(-1)
    inlier = (along > 0) & (along * along >= theta * theta * (d * d).sum(-1))
    perp2 = ((d - along[..., None] * directions) ** 2).sum(-1)
    n = inlier.sum(-1)
    rms = ((perp2 * inlier).sum(-1) / n.clamp(min=1)).sqrt()
    return torch.where(n > 0, rms, torch.full_like(rms, float("nan")))


def covariance_features(
    sigma: float, fit_residual_m: float, valid_points: int, spread_m: float, distance_m: float, diameter_m: float
) -> np.ndarray:
    """The ``FEATURES`` of one detection; a missing value (refinement off, no inliers) is NaN."""

    def lg(x: float) -> float:
        return math.log(max(float(x), _FLOOR)) if np.isfinite(x) else float("nan")

    d = max(float(diameter_m), _FLOOR)
    return np.array(
        [lg(sigma), lg(fit_residual_m / d), lg(valid_points), lg(spread_m / d), lg(distance_m)], dtype=np.float64
    )


def ray_basis(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(r, P): the unit ray to ``t`` (3,) and the projector across it (3 x 3)."""
    n = float(np.linalg.norm(t))
    r = np.asarray(t, dtype=np.float64) / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])
    return r, np.eye(3) - np.outer(r, r)


@dataclass(frozen=True)
class CovarianceModel:
    """Per component (``COMPONENTS``): log standard deviation = weights[c] . [1, features]; see the module."""

    features: tuple[str, ...]
    weights: dict  # component -> (bias, one weight per feature)
    fill: tuple[float, ...]  # the value a missing (NaN) feature takes: its median on the calibration data
    fitted_on: dict | None = None  # splits, detections, and the 1-sigma coverage per component there

    def __post_init__(self):
        if unknown := set(self.features) - set(FEATURES):
            raise ValueError(f"CovarianceModel: unknown features {sorted(unknown)}; known: {FEATURES}")
        if set(self.weights) != set(COMPONENTS):
            raise ValueError(f"CovarianceModel: weights must name exactly {COMPONENTS}, not {sorted(self.weights)}")
        n = len(self.features)
        if any(len(w) != n + 1 for w in self.weights.values()) or len(self.fill) != n:
            raise ValueError(f"CovarianceModel: {n} features need {n + 1} weights per component and {n} fill values")

    def _x(self, feats: np.ndarray) -> np.ndarray:
        f = np.atleast_2d(np.asarray(feats, dtype=np.float64))[:, [FEATURES.index(n) for n in self.features]]
        f = np.where(np.isfinite(f), f, np.array(self.fill))
        return np.concatenate([np.ones((len(f), 1)), f], 1)

    def stds(self, feats: np.ndarray) -> np.ndarray:
        """``FEATURES`` rows (N x len(FEATURES)) -> N x 3 standard deviations (lateral [m], depth [m],
        rotation [rad]); one row -> (3,)."""
        x = self._x(feats)
        s = np.stack([np.exp(x @ np.array(self.weights[c])) for c in COMPONENTS], -1)
        return s[0] if np.asarray(feats).ndim == 1 else s

    def covariance(self, feats: np.ndarray, t: np.ndarray, R: np.ndarray, continuous_axis=None) -> np.ndarray:
        """The 6 x 6 covariance (ROS order, m^2 and rad^2) of a pose R (3 x 3), t (3,) [m] with ``FEATURES``
        ``feats``; ``continuous_axis``: the object's model-frame continuous symmetry axis, if any."""
        s_lat, s_depth, s_rot = self.stds(np.asarray(feats, dtype=np.float64).reshape(-1))
        r, P = ray_basis(t)
        C = np.zeros((6, 6))
        C[:3, :3] = s_lat**2 * P + s_depth**2 * np.outer(r, r)
        C[3:, 3:] = s_rot**2 * np.eye(3)
        if continuous_axis is not None:
            a = np.asarray(R, dtype=np.float64) @ np.asarray(continuous_axis, dtype=np.float64)
            a /= np.linalg.norm(a)
            C[3:, 3:] = s_rot**2 * (np.eye(3) - np.outer(a, a)) + UNIFORM_ANGLE_VAR * np.outer(a, a)
        return C

    def save(self, path) -> None:
        d = asdict(self)
        d["weights"] = {c: list(self.weights[c]) for c in COMPONENTS}
        Path(path).write_text(json.dumps(d, indent=1) + "\n")

    @classmethod
    def load(cls, path) -> CovarianceModel:
        try:
            d = json.loads(Path(path).read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}: not valid JSON ({exc}); refit it with rgbd-pose calibrate") from exc
        try:
            return cls(
                tuple(d["features"]),
                {c: tuple(float(v) for v in w) for c, w in d["weights"].items()},
                tuple(float(v) for v in d["fill"]),
                d.get("fitted_on"),
            )
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ValueError(f"{path}: not a covariance model ({type(exc).__name__}: {exc})") from exc


def load_covariance(directory) -> CovarianceModel | None:
    """A checkpoint directory's ``covariance.json``, or None when it has none."""
    path = Path(directory) / COVARIANCE_FILE
    return CovarianceModel.load(path) if path.is_file() else None


def error_components(
    err_t: np.ndarray, err_r: np.ndarray, t_est: np.ndarray, axis_cam: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Per component, the scalar errors one detection contributes (each ~ N(0, s_c^2) under the model):
    lateral: the translation error's two coordinates across the ray; depth: its coordinate along it;
    rotation: the rotation vector's three coordinates, or two across a continuous symmetry axis."""
    r, _ = ray_basis(t_est)
    e1 = np.cross(r, [1.0, 0.0, 0.0] if abs(r[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(r, e1)
    err_t = np.asarray(err_t, dtype=np.float64)
    rot = np.asarray(err_r, dtype=np.float64)
    if axis_cam is not None and np.linalg.norm(axis_cam) > 0:
        a = np.asarray(axis_cam, dtype=np.float64) / np.linalg.norm(axis_cam)
        b1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        b1 /= np.linalg.norm(b1)
        rot = np.array([rot @ b1, rot @ np.cross(a, b1)])
    return {"lateral": np.array([err_t @ e1, err_t @ e2]), "depth": np.array([err_t @ r]), "rotation": rot}


def _gaussian_fit(x: np.ndarray, e: np.ndarray, l2: float) -> np.ndarray:
    """Weights w of log s = x . w maximising the Gaussian likelihood of errors e (L2 on all but the bias)."""
    xt, et = torch.tensor(x), torch.tensor(e)
    w = torch.zeros(x.shape[1], dtype=torch.float64)
    w[0] = math.log(max(float(np.median(np.abs(e))) / 0.6745, 1e-9))  # start at the median's Gaussian
    w.requires_grad_(True)
    opt = torch.optim.LBFGS([w], max_iter=500, tolerance_grad=1e-10, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        s = xt @ w
        loss = (s + 0.5 * et**2 * torch.exp(-2 * s)).mean() + l2 * (w[1:] ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return w.detach().numpy()


def fit_covariance(
    feats: np.ndarray, samples: list[dict[str, np.ndarray]], l2: float = 1e-2, fitted_on: dict | None = None
) -> CovarianceModel:
    """Fit a ``CovarianceModel`` on detections: ``feats`` (N x len(FEATURES)) and, per detection, its
    ``error_components``. Features are standardised inside the fit; the result is in raw units."""
    F = np.asarray(feats, dtype=np.float64).reshape(-1, len(FEATURES))
    if len(F) != len(samples) or len(F) < MIN_DETECTIONS:
        raise ValueError(f"fit_covariance: {len(F)} detections and {len(samples)} error samples; need {MIN_DETECTIONS}")
    fill = np.nanmedian(F, 0)
    fill = np.where(np.isfinite(fill), fill, 0.0)
    F = np.where(np.isfinite(F), F, fill)
    mean, scale = F.mean(0), F.std(0)
    scale[scale < 1e-9] = 1.0
    weights, coverage = {}, {}
    for c in COMPONENTS:
        rows = [(i, v) for i, s in enumerate(samples) for v in s[c]]
        idx = np.array([i for i, _ in rows])
        e = np.array([v for _, v in rows])
        x = np.concatenate([np.ones((len(idx), 1)), (F[idx] - mean) / scale], 1)
        w = _gaussian_fit(x, e, l2)
        z = np.abs(e) / np.exp(x @ w)
        k = float(np.quantile(z, GAUSS_1SIGMA))  # scale so that 68.3% lie within 1 sigma
        w[0] += math.log(k)
        raw = np.concatenate([[w[0] - (w[1:] * mean / scale).sum()], w[1:] / scale])  # undo the standardising
        weights[c] = tuple(raw.tolist())
        coverage[c] = {"samples": len(e), "scale": k}
    info = dict(fitted_on or {})
    info["components"] = coverage
    return CovarianceModel(FEATURES, weights, tuple(fill.tolist()), info)


def ellipsoid_coverage(covs: list[np.ndarray], err_t: np.ndarray, err_r: np.ndarray, axes: list) -> dict:
    """The fraction of translation and of rotation errors inside their 6 x 6 covariance's 68.3% ellipsoid
    (squared Mahalanobis distance within chi^2's 68.3% quantile: 3 degrees of freedom, or 2 for the
    rotation of an object with a continuous axis, whose angle about the axis is left out)."""
    from scipy.stats import chi2

    inside_t, inside_r = [], []
    for C, et, er, a in zip(covs, err_t, err_r, axes, strict=True):
        inside_t.append(et @ np.linalg.solve(C[:3, :3], et) <= chi2.ppf(GAUSS_1SIGMA, 3))
        if a is None:
            inside_r.append(er @ np.linalg.solve(C[3:, 3:], er) <= chi2.ppf(GAUSS_1SIGMA, 3))
        else:
            a = np.asarray(a) / np.linalg.norm(a)
            B = np.linalg.svd(np.eye(3) - np.outer(a, a))[0][:, :2]  # the plane across the axis
            e2, C2 = B.T @ er, B.T @ C[3:, 3:] @ B
            inside_r.append(e2 @ np.linalg.solve(C2, e2) <= chi2.ppf(GAUSS_1SIGMA, 2))
    n = len(covs)
    return {
        "samples": n,
        "translation_within_68": float(np.mean(inside_t)) if n else float("nan"),
        "rotation_within_68": float(np.mean(inside_r)) if n else float("nan"),
    }


def coverage(model: CovarianceModel, feats: np.ndarray, samples: list[dict[str, np.ndarray]]) -> dict:
    """Per component, the fraction of errors within 1 and 2 sigma (a Gaussian: 68.3% and 95.4%) and the
    median |error| / sigma (a Gaussian: 0.674)."""
    S = model.stds(np.asarray(feats, dtype=np.float64).reshape(-1, len(FEATURES)))
    out = {}
    for j, c in enumerate(COMPONENTS):
        z = np.array([abs(v) / S[i, j] for i, s in enumerate(samples) for v in s[c]])
        out[c] = {
            "samples": len(z),
            "within_1sigma": float((z <= 1).mean()) if len(z) else float("nan"),
            "within_2sigma": float((z <= 2).mean()) if len(z) else float("nan"),
            "median_z": float(np.median(z)) if len(z) else float("nan"),
        }
    return out
