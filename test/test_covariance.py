"""The pose covariance (model/inference/uncertainty.py): its error model, its fit, and the error vectors
it is fitted on (model/offline/metrics.pose_error_vectors). The shipped checkpoint's calibration under
shift is checked in test_accuracy.py."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from model.inference.uncertainty import (
    COMPONENTS,
    FEATURES,
    UNIFORM_ANGLE_VAR,
    CovarianceModel,
    covariance_features,
    coverage,
    ellipsoid_coverage,
    error_components,
    fit_covariance,
    load_covariance,
    vote_spread,
)
from model.offline.metrics import pose_error_vectors
from msg_adapters import UNKNOWN_COVARIANCE, InvalidPoseError, covariance_msg, pose_with_covariance_stamped


def _model(lat=0.004, depth=0.008, rot=0.05) -> CovarianceModel:
    zero = (0.0,) * len(FEATURES)
    w = {"lateral": (math.log(lat), *zero), "depth": (math.log(depth), *zero), "rotation": (math.log(rot), *zero)}
    return CovarianceModel(FEATURES, w, zero)


def test_the_covariance_is_the_error_model_in_the_camera_frame():
    t = np.array([0.3, -0.1, 0.9])
    R = Rotation.from_rotvec([0.2, 0.5, -0.3]).as_matrix()
    C = _model().covariance(np.zeros(len(FEATURES)), t, R)
    assert C.shape == (6, 6) and np.allclose(C, C.T) and np.linalg.eigvalsh(C).min() > 0
    r = t / np.linalg.norm(t)
    across = np.cross(r, [0.0, 0.0, 1.0])
    across /= np.linalg.norm(across)
    assert r @ C[:3, :3] @ r == pytest.approx(0.008**2)  # along the ray: depth
    assert across @ C[:3, :3] @ across == pytest.approx(0.004**2)
    assert np.allclose(C[3:, 3:], 0.05**2 * np.eye(3)) and not C[:3, 3:].any()
    # about a continuous axis the angle is uniform: pi^2 / 3 along the axis in the camera frame, s_rot^2 across
    axis = np.array([0.0, 0.0, 1.0])
    Cs = _model().covariance(np.zeros(len(FEATURES)), t, R, continuous_axis=axis)
    a = R @ axis
    assert a @ Cs[3:, 3:] @ a == pytest.approx(UNIFORM_ANGLE_VAR)
    b = np.cross(a, [1.0, 0.0, 0.0])
    b /= np.linalg.norm(b)
    assert b @ Cs[3:, 3:] @ b == pytest.approx(0.05**2)


def test_the_fit_recovers_heteroscedastic_errors_and_calibrates_1_sigma():
    rng = np.random.default_rng(3)
    n = 3000
    F = rng.normal(size=(n, len(FEATURES)))
    truth = {"lateral": (-5.5, 0.6), "depth": (-5.0, -0.4), "rotation": (-3.0, 0.3)}  # log s = a + b * feature 0
    samples = []
    for i in range(n):
        s = {c: math.exp(a + b * F[i, 0]) for c, (a, b) in truth.items()}
        samples.append(
            {
                "lateral": rng.normal(0, s["lateral"], 2),
                "depth": rng.normal(0, s["depth"], 1),
                "rotation": rng.normal(0, s["rotation"], 3),
            }
        )
    m = fit_covariance(F[:2000], samples[:2000])
    for c, (_, b) in truth.items():
        w = m.weights[c]
        assert w[1] == pytest.approx(b, abs=0.08), c  # the slope on the informative feature
        assert max(abs(v) for v in w[2:]) < 0.08, c  # and none on the others
    cov = coverage(m, F[2000:], samples[2000:])  # held out
    for c in COMPONENTS:
        assert cov[c]["within_1sigma"] == pytest.approx(0.683, abs=0.04), c
        assert cov[c]["within_2sigma"] == pytest.approx(0.954, abs=0.03), c
    # a model that ignores the features (one sigma for all) is worse calibrated where the errors are large
    flat = _model(*(math.exp(a) for a, _ in truth.values()))
    big = F[2000:, 0] > 1.0
    idx = np.nonzero(big)[0]
    c_flat = coverage(flat, F[2000:][idx], [samples[2000 + i] for i in idx])
    c_fit = coverage(m, F[2000:][idx], [samples[2000 + i] for i in idx])
    assert c_fit["lateral"]["within_1sigma"] > c_flat["lateral"]["within_1sigma"] + 0.15


def test_the_quantile_scaling_holds_1_sigma_at_68_percent_with_heavy_tails():
    """A tenth of gross errors: the likelihood alone widens sigma; the fitted scale brings 1 sigma to 68%."""
    rng = np.random.default_rng(4)
    n = 1500
    F = rng.normal(size=(n, len(FEATURES)))
    samples = []
    for _ in range(n):
        gross = rng.random() < 0.1
        s = 0.05 if gross else 0.003
        samples.append({"lateral": rng.normal(0, s, 2), "depth": rng.normal(0, s, 1), "rotation": rng.normal(0, s, 3)})
    m = fit_covariance(F, samples)
    cov = coverage(m, F, samples)
    for c in COMPONENTS:
        assert cov[c]["within_1sigma"] == pytest.approx(0.683, abs=0.01)
        assert m.fitted_on["components"][c]["scale"] < 0.8  # narrowed from the likelihood's sigma


def test_a_covariance_model_round_trips_and_refuses_a_broken_file(tmp_path):
    m = _model()
    m.save(tmp_path / "covariance.json")
    back = load_covariance(tmp_path)
    f = np.array([0.1, -2.0, 6.0, -3.0, -0.2])
    assert np.allclose(back.stds(f), m.stds(f))
    assert load_covariance(tmp_path / "missing") is None
    (tmp_path / "covariance.json").write_text('{"features": ["log_sigma"]')
    with pytest.raises(ValueError, match=r"covariance\.json: not valid JSON"):
        load_covariance(tmp_path)
    with pytest.raises(ValueError, match="weights must name exactly"):
        CovarianceModel(FEATURES, {"lateral": (0.0,) * 6}, (0.0,) * 5)


def test_a_missing_feature_takes_the_calibration_median():
    m = CovarianceModel(FEATURES, {c: (0.0, 1.0, 0, 0, 0, 0) for c in COMPONENTS}, (-2.0, 0, 0, 0, 0))
    f = covariance_features(0.1, float("nan"), 500, 0.002, 0.8, 0.1)  # refinement off: no residual
    assert np.isnan(f[1]) and np.isfinite(np.delete(f, 1)).all()
    f[0] = float("nan")
    assert m.stds(f)[0] == pytest.approx(math.exp(-2.0))


def test_vote_spread_is_the_rms_distance_of_the_inlier_lines():
    c = torch.tensor([[0.0, 0.0, 1.0]])
    p = torch.tensor([[[0.1, 0.0, 1.0], [-0.1, 0.0, 1.0], [0.0, 0.1, 1.0], [0.0, -0.1, 1.0]]])
    v = torch.nn.functional.normalize(c[:, None] - p, dim=-1)
    assert float(vote_spread(p, v, c, 0.99)[0]) == pytest.approx(0.0, abs=1e-7)
    # lines passing 2 mm beside the centre, within the inlier cone: spread 2 mm; one pointing away: left out
    off = torch.tensor([[0.0, 0.0, 0.002], [0.0, 0.0, -0.002], [0.002, 0.0, 0.0], [-0.002, 0.0, 0.0]])
    v2 = torch.nn.functional.normalize(c[:, None] + off - p, dim=-1)
    v2[0, 3] = -v2[0, 3]
    s = vote_spread(p, v2, c, 0.99)
    assert float(s[0]) == pytest.approx(0.002, rel=0.02)
    assert torch.isnan(vote_spread(p, -v, c, 0.99)).all()  # no inliers


def test_pose_error_vectors_take_the_nearest_symmetric_equivalent():
    rng = np.random.default_rng(0)
    Rg = Rotation.random(random_state=1).as_matrix()
    small = np.array([0.01, -0.02, 0.005])
    dR = Rotation.from_rotvec(small).as_matrix()
    # no symmetry: the error is the small rotation, camera frame, and the translation difference
    et, er, axis = pose_error_vectors(dR @ Rg, [0.1, 0, 1], Rg, [0.1, 0.003, 0.99])
    assert np.allclose(er, small) and np.allclose(et, [0, -0.003, 0.01]) and axis is None
    # a discrete half turn: an estimate at the turned pose has the same small error
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    _, er, _ = pose_error_vectors(dR @ Rg @ flip[:3, :3], [0, 0, 1], Rg, [0, 0, 1], (flip.reshape(-1),))
    assert np.allclose(er, small)
    # a continuous axis: any turn about it costs nothing; the error about it is left out
    a = rng.normal(size=3)
    a /= np.linalg.norm(a)
    turned = dR @ Rg @ Rotation.from_rotvec(2.0 * a).as_matrix()
    _, er, axis = pose_error_vectors(turned, [0, 0, 1], Rg, [0, 0, 1], (), a)
    a_cam = (dR @ Rg) @ a
    assert np.allclose(axis, turned @ a) and abs(er @ axis) < 1e-9
    assert np.allclose(er, small - (small @ a_cam) * a_cam, atol=2e-4)
    comps = error_components(np.zeros(3), er, np.array([0, 0, 1.0]), axis)
    assert comps["rotation"].shape == (2,) and np.linalg.norm(comps["rotation"]) == pytest.approx(np.linalg.norm(er))


def test_ellipsoid_coverage_counts_gaussian_errors_at_68_percent():
    rng = np.random.default_rng(5)
    C = np.diag([1e-4, 4e-4, 9e-4, 1e-3, 2e-3, 3e-3])
    n = 4000
    et = rng.multivariate_normal(np.zeros(3), C[:3, :3], n)
    er = rng.multivariate_normal(np.zeros(3), C[3:, 3:], n)
    out = ellipsoid_coverage([C] * n, et, er, [None] * n)
    assert out["translation_within_68"] == pytest.approx(0.683, abs=0.025)
    assert out["rotation_within_68"] == pytest.approx(0.683, abs=0.025)
    out = ellipsoid_coverage([C * 4] * n, et, er, [None] * n)  # twice the sigma: far more inside
    assert out["translation_within_68"] > 0.95


def test_the_message_carries_the_covariance_or_says_it_is_unknown():
    from std_msgs.msg import Header

    C = _model().covariance(np.zeros(len(FEATURES)), np.array([0, 0, 1.0]), np.eye(3))
    msg = pose_with_covariance_stamped(np.eye(3), [0, 0, 1.0], C, Header(frame_id="cam"))
    assert msg.header.frame_id == "cam" and np.allclose(np.asarray(msg.pose.covariance).reshape(6, 6), C)
    assert np.array_equal(covariance_msg(None), UNKNOWN_COVARIANCE) and UNKNOWN_COVARIANCE[0] == -1
    with pytest.raises(InvalidPoseError, match="symmetric positive semi-definite"):
        covariance_msg(-np.eye(6))
    with pytest.raises(InvalidPoseError, match="finite 6x6"):
        covariance_msg(np.full((6, 6), np.nan))
    # a covariance checked once is the message's own copy, and checked again after a refused one
    values = covariance_msg(C)
    assert np.array_equal(values, covariance_msg(C.copy())) and not np.shares_memory(values, C)
    values[0] = -5.0
    assert covariance_msg(C)[0] == C[0, 0]
    skew = C.copy()
    skew[0, 1] += 1e-3
    with pytest.raises(InvalidPoseError, match="symmetric"):
        covariance_msg(skew)
    with pytest.raises(InvalidPoseError, match="symmetric"):
        covariance_msg(skew)  # refused every time: only the ones that passed are kept


def test_the_covariance_is_fitted_on_the_detections_published_at_the_thresholds_given(tmp_path):
    from model.inference.confidence import FEATURES as CONF_FEATURES
    from model.inference.confidence import ConfidenceModel
    from model.inference.publish import PublishThresholds
    from model.inference.uncertainty import COVARIANCE_FILE, MIN_DETECTIONS, load_covariance
    from model.offline.evaluate import DETECTION_COLUMNS
    from rgbd_pose.calibrate import covariance_on

    rng = np.random.default_rng(3)
    n = 3 * MIN_DETECTIONS
    lines = [",".join(DETECTION_COLUMNS)]
    for k in range(n):  # true detections at 1 m; a third of them under seg score 0.6, and three times as wrong
        low = k % 3 == 0
        v = dict.fromkeys(DETECTION_COLUMNS, "0")
        err = rng.normal(0, 0.012 if low else 0.004, 3)
        v.update(obj_id="1", seg_score="0.3" if low else "0.9", sigma="0.1", inlier_ratio="0.9", t_z="1.0")
        v.update(first_stage="true", pose_right="1", err_tx=str(err[0]), err_ty=str(err[1]), err_tz=str(err[2]))
        v.update({f"err_r{a}": str(rng.normal(0, 0.02)) for a in "xyz"})
        v.update({f"c_{f}": str(rng.normal()) for f in FEATURES})
        lines.append(",".join(v[c] for c in DETECTION_COLUMNS))
    ev = tmp_path / "calib"
    ev.mkdir()
    (ev / "detections.csv").write_text("\n".join(lines) + "\n")
    sure = ConfidenceModel(CONF_FEATURES, (0.0,) * 8, (1.0,) * 8, (0.0,) * 8, 5.0)  # p(right) 0.99 for all
    floor = covariance_on([ev], sure, PublishThresholds(min_seg_score=0.6), tmp_path, {"splits": ["calib"]})
    assert floor.fitted_on["detections"] == n - n // 3 and floor.fitted_on["published_at"]["min_seg_score"] == 0.6
    every = covariance_on([ev], sure, PublishThresholds(min_seg_score=0.0), tmp_path, {"splits": ["calib"]})
    assert every.fitted_on["detections"] == n and load_covariance(tmp_path).fitted_on == every.fitted_on
    assert (tmp_path / COVARIANCE_FILE).is_file()
    # the low-scored ones widen the lateral sigma: fitted on what is published, not on the defaults' share
    f = np.zeros(len(FEATURES))
    assert every.stds(f)[0] > 1.3 * floor.stds(f)[0]
    few = covariance_on([ev], sure, PublishThresholds(min_seg_score=0.95), tmp_path / "none", {"splits": []})
    assert few is None and not (tmp_path / "none" / COVARIANCE_FILE).exists()
