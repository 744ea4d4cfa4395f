"""Detection confidence (model/inference/confidence.py): the pose features, the logistic model, its use in the
pipeline and the publish thresholds, and the widened SegNet start (model/inference/segnet.py widen_state)."""

import json
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from synthetic_pose import detection

from model.inference.confidence import (
    FEATURES,
    ConfidenceModel,
    fit_confidence,
    load_confidence,
    pose_features,
    project,
)
from model.inference.publish import PublishThresholds

K = np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]])
H, W = 240, 320


def _box_points(n=1000, half=0.03, seed=0):
    """Points on the surface of a 6 cm cube centred on the origin."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-half, half, (n, 3))
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = np.where(rng.random(n) < 0.5, -half, half)
    return p


def _scene(R, t, pts):
    """Depth of a floor at 0.6 m with the posed cube in front of it (z-buffered dense samples), and the
    cube's mask."""
    depth = np.full((H, W), 0.6)
    dense = _box_points(40000, seed=1) @ R.T + t
    uv = np.round(project(dense, K)).astype(int)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    for (u, v), z in zip(uv[ok], dense[ok, 2], strict=True):
        depth[v, u] = min(depth[v, u], z)
    return depth, depth < 0.59


def _features(R, t, pts, depth, mask, seg_score=0.9):
    return dict(
        zip(FEATURES, pose_features(R, t, mask, depth, K, pts, 0.104, seg_score, 0.1, 0.95, 0.004, 800), strict=True)
    )


def test_a_right_pose_fits_the_mask_and_a_shifted_one_does_not():
    pts = _box_points()
    R, t = np.eye(3), np.array([0.0, 0.0, 0.5])
    depth, mask = _scene(R, t, pts)
    right = _features(R, t, pts, depth, mask)
    assert right["silhouette"] > 0.95 and right["coverage"] > 0.9 and right["free_space"] < 0.05
    assert right["log_points"] == pytest.approx(np.log(800)) and right["fit_residual"] == pytest.approx(0.004 / 0.104)
    beside = _features(R, t + np.array([0.07, 0.0, 0.0]), pts, depth, mask)  # a diameter to the side
    assert beside["silhouette"] < 0.2 and beside["coverage"] < 0.2
    nearer = _features(R, t - np.array([0.0, 0.0, 0.1]), pts, depth, mask)  # 10 cm in front of what was seen
    assert nearer["free_space"] > 0.9
    from model.inference.crops import mask_box

    t2 = t + np.array([0.07, 0.0, 0.0])
    boxed = pose_features(R, t2, mask, depth, K, pts, 0.104, 0.9, 0.1, 0.95, 0.004, 800, box=mask_box(mask))
    np.testing.assert_allclose(boxed, list(beside.values()))  # the region's box only speeds it up


def test_confidence_model_round_trips_and_checks_itself(tmp_path):
    m = ConfidenceModel(("seg_score", "silhouette"), (0.5, 0.5), (0.2, 0.3), (1.0, 2.0), -0.5, {"detections": 3})
    row = np.zeros(len(FEATURES))
    row[FEATURES.index("seg_score")], row[FEATURES.index("silhouette")] = 0.7, 0.8
    expected = 1 / (1 + np.exp(-(1.0 * 0.2 / 0.2 + 2.0 * 0.3 / 0.3 - 0.5)))
    assert m(row) == pytest.approx(expected)  # one row -> a float
    assert m(np.stack([row, row])).shape == (2,)
    m.save(tmp_path / "confidence.json")
    assert load_confidence(tmp_path) == m
    assert load_confidence(tmp_path / "nowhere") is None
    with pytest.raises(ValueError, match="unknown features"):
        ConfidenceModel(("seg_score", "luck"), (0, 0), (1, 1), (1, 1), 0.0)
    with pytest.raises(ValueError, match="as many"):
        ConfidenceModel(("seg_score",), (0, 0), (1,), (1,), 0.0)
    (tmp_path / "confidence.json").write_text(json.dumps({"features": ["seg_score"]}))
    with pytest.raises(ValueError, match="not a confidence model"):
        load_confidence(tmp_path)


def test_fit_recovers_an_ordering_and_a_calibrated_rate():
    rng = np.random.default_rng(0)
    n = 4000
    X = rng.normal(size=(n, len(FEATURES)))
    logit = 2.0 * X[:, FEATURES.index("silhouette")] - 1.0 * X[:, FEATURES.index("sigma")] + 0.3
    y = (rng.random(n) < 1 / (1 + np.exp(-logit))).astype(float)
    m = fit_confidence(X, y)
    w = dict(zip(m.features, m.weights, strict=True))
    assert w["silhouette"] == pytest.approx(2.0, abs=0.25) and w["sigma"] == pytest.approx(-1.0, abs=0.2)
    assert abs(w["seg_score"]) < 0.2  # a feature the labels do not depend on gets ~0
    p = m(X)
    for lo in (0.1, 0.5, 0.8):  # calibrated: of the detections given ~p, about p are right
        sel = (p > lo) & (p < lo + 0.1)
        assert y[sel].mean() == pytest.approx(lo + 0.05, abs=0.08)
    with pytest.raises(ValueError, match="both kinds"):
        fit_confidence(X, np.ones(n))


def _detection(**kw):
    base = dict(degenerate=False, sigma=0.1, inlier_ratio=0.9, seg_score=0.9, confidence=0.7)
    return SimpleNamespace(**{**base, **kw})


def test_min_confidence_rejects_low_and_missing_confidence_and_says_so():
    t = PublishThresholds(max_sigma=0.5, min_inlier_ratio=0.2, min_seg_score=0.5, min_confidence=0.5)
    assert t.accepts(_detection())
    assert "min_confidence 0.5" in t.reason(_detection(confidence=0.4))
    assert "min_confidence" in t.reason(_detection(confidence=float("nan")))  # no model: never published
    off = replace(t, min_confidence=0.0)
    assert off.accepts(_detection(confidence=float("nan")))
    assert "min_seg_score" in t.reason(_detection(seg_score=0.3, confidence=0.9))


def test_a_checkpoint_s_chosen_thresholds_replace_those_left_to_it_and_a_bad_file_is_named(tmp_path):
    from model.inference.publish import (
        FROM_CHECKPOINT,
        PUBLISH_FILE,
        read_chosen_thresholds,
        write_chosen_thresholds,
    )

    assert read_chosen_thresholds(tmp_path) == {}  # none: the defaults
    left = PublishThresholds(min_seg_score=FROM_CHECKPOINT, min_confidence=FROM_CHECKPOINT)
    assert left.with_chosen({}) == PublishThresholds()
    with pytest.raises(ValueError, match="with_chosen"):  # never applied unresolved (no gate at all)
        left.reason(_detection())
    write_chosen_thresholds(tmp_path, {"min_seg_score": 0.0, "min_confidence": 0.6}, {"split": "val"})
    chosen = read_chosen_thresholds(tmp_path)
    assert chosen == {"min_seg_score": 0.0, "min_confidence": 0.6}
    both = left.with_chosen(chosen)
    assert (both.min_seg_score, both.min_confidence, both.max_sigma) == (0.0, 0.6, PublishThresholds().max_sigma)
    assert both.accepts(_detection(seg_score=0.3, confidence=0.7)) and not both.accepts(_detection(confidence=0.5))
    mine = PublishThresholds(min_seg_score=0.5, min_confidence=FROM_CHECKPOINT).with_chosen(chosen)
    assert (mine.min_seg_score, mine.min_confidence) == (0.5, 0.6)  # a value given is kept
    for bad in ({"min_seg_score": 1.5, "min_confidence": 0.5}, {"min_confidence": 0.5}, [0.5]):
        (tmp_path / PUBLISH_FILE).write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=rf"{PUBLISH_FILE}: min_seg_score must be a number in \[0, 1\]"):
            read_chosen_thresholds(tmp_path)
    (tmp_path / PUBLISH_FILE).write_text("{")
    with pytest.raises(ValueError, match="not JSON"):
        read_chosen_thresholds(tmp_path)


def test_the_pipeline_gives_each_detection_its_confidence():
    from model.inference.pipeline import PosePipeline
    from model.inference.posenet import build_pose_net

    net = build_pose_net("lite", n_objects=1)
    m = ConfidenceModel(("silhouette",), (0.5,), (0.25,), (4.0,), 0.0)
    with pytest.raises(ValueError, match="model_points"):
        PosePipeline(None, net, [5], confidence=m)
    pts = _box_points()
    R, t = np.eye(3), np.array([0.0, 0.0, 0.5])
    depth, mask = _scene(R, t, pts)
    pipe = PosePipeline(None, net, [5], model_points=[torch.from_numpy(pts).float()], confidence=m)
    det = detection(obj_id=5, box=(0, 0, 1, 1))
    right = pipe.scorer.with_confidence(det, mask, depth, K)
    wrong = pipe.scorer.with_confidence(replace(det, t_m2c=t + np.array([0.07, 0, 0])), mask, depth, K)
    assert right.confidence > 0.85 > 0.15 > wrong.confidence
    assert right.features.shape == (len(FEATURES),)


def test_a_widened_segnet_starts_as_the_narrow_one():
    from model.inference.segnet import LITE, MID, SegNet, widen_state

    lite = SegNet(replace(LITE, n_classes=4, depth_input="normals")).eval()
    with torch.no_grad():  # non-trivial BN statistics, so that copying them matters
        for mod in lite.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.running_mean.uniform_(-0.5, 0.5)
                mod.running_var.uniform_(0.5, 2.0)
    mid = SegNet(replace(MID, n_classes=4, depth_input="normals"))
    assert sum(p.numel() for p in mid.parameters()) > 2 * sum(p.numel() for p in lite.parameters())
    mid.load_state_dict(widen_state(lite.state_dict(), mid))
    x = torch.randn(2, 6, 64, 96)
    with torch.no_grad():
        torch.testing.assert_close(mid.eval()(x, scale=1.0), lite(x, scale=1.0), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="does not fit"):
        widen_state(mid.state_dict(), lite)
