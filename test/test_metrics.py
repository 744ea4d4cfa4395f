"""model.offline.metrics: hand-computed values, batched vs looped, and the BOP CSV."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from model.offline.metrics import (
    BopResult,
    accuracy,
    add,
    add_batch,
    add_s,
    add_s_batch,
    adds,
    adds_batch,
    auc,
    auc_per_object,
    load_bop_results,
    re,
    re_batch,
    save_bop_results,
    te,
    te_batch,
)

I3 = np.eye(3)
RZ90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
RZ180 = RZ90 @ RZ90
SQUARE = np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0], [0, -1.0, 0]]) * 0.05  # 4-fold symmetric about z


def test_add_by_hand():
    t = np.array([0.0, 0.0, 0.5])
    # a pure 1 cm shift moves every point 1 cm
    assert add(I3, t + np.array([0.01, 0, 0]), I3, t, SQUARE) == pytest.approx(0.01)
    # 180 deg about z maps (0.05, 0, 0) to (-0.05, 0, 0): every point moves 0.1 m
    assert add(RZ180, t, I3, t, SQUARE) == pytest.approx(0.1)
    # 90 deg: each point moves by its radius times sqrt(2)
    assert add(RZ90, t, I3, t, SQUARE) == pytest.approx(0.05 * math.sqrt(2))


def test_adds_by_hand_and_symmetry():
    t = np.array([0.0, 0.0, 0.5])
    # the square's symmetry: 90 deg about z maps the point set onto itself
    assert adds(RZ90, t, I3, t, SQUARE) == pytest.approx(0.0, abs=1e-12)
    assert add_s(RZ90, t, I3, t, SQUARE, symmetric=True) == pytest.approx(0.0, abs=1e-12)
    assert add_s(RZ90, t, I3, t, SQUARE, symmetric=False) == pytest.approx(0.05 * math.sqrt(2))
    # a 2 cm shift along z: the nearest point is the same point, 2 cm away
    assert adds(I3, t + np.array([0, 0, 0.02]), I3, t, SQUARE) == pytest.approx(0.02)


def test_adds_direction_is_bop_adi():
    """From each GT-posed point to the nearest estimate-posed point, not the reverse."""
    pts = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]])
    # GT points {0, .1, .2}, estimate points {.1, .2, .3}: GT 0 is 0.1 from its nearest, the others 0
    assert adds(I3, np.array([0.1, 0.0, 0.0]), I3, np.zeros(3), pts) == pytest.approx(0.1 / 3)
    # brute force in both directions on an asymmetric cloud: only GT -> estimate matches
    rng = np.random.default_rng(5)
    cloud = rng.normal(size=(30, 3)) * np.array([0.08, 0.03, 0.01])
    R_est = Rotation.from_rotvec([0.0, 0.0, 0.7]).as_matrix()
    est, gt = cloud @ R_est.T, cloud
    pairwise = np.linalg.norm(gt[:, None] - est[None], axis=-1)
    gt_to_est, est_to_gt = pairwise.min(1).mean(), pairwise.min(0).mean()
    assert abs(gt_to_est - est_to_gt) > 1e-4
    assert adds(R_est, np.zeros(3), I3, np.zeros(3), cloud) == pytest.approx(gt_to_est, abs=1e-12)


def test_errors_torch_inputs():
    t = torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64)
    assert add(torch.eye(3), t + 0.01, torch.eye(3), t, torch.from_numpy(SQUARE)) == pytest.approx(0.01 * math.sqrt(3))


def test_re_te_by_hand():
    assert re(RZ90, I3) == pytest.approx(90.0)
    assert re(RZ180, I3) == pytest.approx(180.0)
    assert re(Rotation.from_rotvec([0, 1e-7, 0]).as_matrix(), I3) == pytest.approx(math.degrees(1e-7), rel=1e-6)
    assert te([0.001, 0.0, 0.5], [0.0, 0.0, 0.5]) == pytest.approx(1.0)
    assert te([0.003, 0.004, 0.0], [0.0, 0.0, 0.0]) == pytest.approx(5.0)


def test_accuracy_at_tenth_of_diameter():
    errors = [0.001, 0.009, 0.011, 0.05]
    assert accuracy(errors, 0.1) == 0.5  # threshold 1 cm
    assert accuracy(errors, [0.1, 0.1, 0.2, 0.2]) == 0.75
    assert accuracy(errors, 0.1, k=0.5) == 0.75


def test_auc_by_hand():
    """errors 2 cm, 5 cm, 20 cm: mrec [0, .02, .05, .1], mpre [0, 1/3, 2/3, 2/3] -> 10 * 0.06 = 0.6."""
    assert auc([0.02, 0.05, 0.2]) == pytest.approx(0.6)
    assert auc([0.05, 0.2, 0.02]) == pytest.approx(0.6)  # order does not matter
    assert auc([0.0]) == pytest.approx(1.0)
    assert auc([0.5, np.inf]) == 0.0
    # VOCap scores each interval between sorted errors at its right end, so one error
    # anywhere in range scores 1: a bias of at most 1/n, kept for comparability with
    # published YCB-V figures.
    assert auc([0.02]) == pytest.approx(1.0)
    assert auc([0.02, 0.2]) == pytest.approx(0.5)


def test_auc_of_uniform_errors_is_one_half():
    n = 10000
    errors = (np.arange(n) + 1) * 0.1 / n
    assert auc(errors) == pytest.approx((n + 1) / (2 * n))
    assert auc(np.random.default_rng(0).uniform(0, 0.1, 100000)) == pytest.approx(0.5, abs=0.005)


def test_auc_per_object():
    res = auc_per_object([0.02, 0.05, 0.2, 0.0], [1, 1, 1, 2])
    assert res["per_object"] == {1: pytest.approx(0.6), 2: pytest.approx(1.0)}
    assert res["mean"] == pytest.approx(0.8)
    assert res["pooled"] == pytest.approx(auc([0.02, 0.05, 0.2, 0.0]))


def test_aggregate_errors():
    with pytest.raises(ValueError, match="no errors"):
        auc([])
    with pytest.raises(ValueError, match="2 errors but 3 obj_ids"):
        auc_per_object([0.1, 0.2], [1, 2, 3])


def test_batched_matches_looped_reference():
    rng = np.random.default_rng(1)
    B, M = 12, 300
    pts = rng.normal(size=(M, 3)) * 0.05
    Re = Rotation.random(B, random_state=2).as_matrix()
    Rg = Rotation.random(B, random_state=3).as_matrix()
    te_ = rng.normal(size=(B, 3)) * 0.01 + [0, 0, 0.6]
    tg = rng.normal(size=(B, 3)) * 0.01 + [0, 0, 0.6]
    sym = np.arange(B) % 3 == 0
    T = lambda x: torch.from_numpy(x)  # noqa: E731
    looped_add = [add(Re[i], te_[i], Rg[i], tg[i], pts) for i in range(B)]
    looped_adds = [adds(Re[i], te_[i], Rg[i], tg[i], pts) for i in range(B)]
    np.testing.assert_allclose(add_batch(T(Re), T(te_), T(Rg), T(tg), T(pts)).numpy(), looped_add, atol=1e-6)
    np.testing.assert_allclose(
        adds_batch(T(Re), T(te_), T(Rg), T(tg), T(pts), chunk=64).numpy(), looped_adds, atol=1e-6
    )
    mixed = add_s_batch(T(Re), T(te_), T(Rg), T(tg), T(pts), torch.from_numpy(sym)).numpy()
    np.testing.assert_allclose(mixed, np.where(sym, looped_adds, looped_add), atol=1e-6)
    np.testing.assert_allclose(re_batch(T(Re), T(Rg)).numpy(), [re(Re[i], Rg[i]) for i in range(B)], atol=1e-6)
    np.testing.assert_allclose(te_batch(T(te_), T(tg)).numpy(), [te(te_[i], tg[i]) for i in range(B)], atol=1e-6)


def test_bop_csv_text_and_round_trip(tmp_path):
    rows = [
        BopResult(1, 3, 5, 0.75, RZ90, np.array([0.01, -0.02, 0.5]), 0.031),
        {"scene_id": 2, "im_id": 0, "obj_id": 1, "score": 1.0, "R_m2c": I3, "t_m2c": [0.0, 0.0, 1.0]},
    ]
    R_before = rows[0].R_m2c.copy()
    path = tmp_path / "results.csv"
    save_bop_results(path, rows)
    lines = path.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    fields = lines[1].split(",")
    assert fields[:4] == ["1", "3", "5", "0.750000"]
    assert [float(v) for v in fields[4].split()] == [0, -1, 0, 1, 0, 0, 0, 0, 1]  # row-major
    assert [float(v) for v in fields[5].split()] == [10.0, -20.0, 500.0]  # millimetres
    assert float(fields[6]) == 0.031 and float(lines[2].split(",")[6]) == -1.0
    np.testing.assert_array_equal(rows[0].R_m2c, R_before)  # the saver does not mutate its input

    back = load_bop_results(path)
    assert [(r.scene_id, r.im_id, r.obj_id) for r in back] == [(1, 3, 5), (2, 0, 1)]
    np.testing.assert_allclose(back[0].R_m2c, RZ90, atol=1e-9)
    np.testing.assert_allclose(back[0].t_m2c, [0.01, -0.02, 0.5], atol=1e-9)
    assert back[0].score == 0.75 and back[0].time == pytest.approx(0.031)


def test_bop_csv_reader_errors(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("scene_id,im_id,obj_id,score,R,t\n")
    with pytest.raises(ValueError, match=r"lacks columns \['time'\]"):
        load_bop_results(bad)
    bad.write_text("scene_id,im_id,obj_id,score,R,t,time\n1,2,3,1.0,1 0 0,0 0 1,0\n")
    with pytest.raises(ValueError, match="R needs 9 values"):
        load_bop_results(bad)


def test_scoring_leaves_out_hidden_instances_and_counts_them():
    from types import SimpleNamespace

    from model.inference.checkpoint import CheckpointObject
    from model.offline.bop import GtPose
    from model.offline.scoring import score_frame, summarise

    pts = torch.rand(50, 3) * 0.1
    objects = {1: CheckpointObject(obj_id=1, name="a", diameter=0.1, symmetric=False, model_points=pts)}
    R, t = np.eye(3), np.array([0.0, 0.0, 0.5])
    gts = [GtPose(1, R, t), GtPose(1, R, t + 0.3)]  # the second is 2% visible and has no detection
    dets = [SimpleNamespace(obj_id=1, R_m2c=R, t_m2c=t + 0.001, sigma=0.1, degenerate=False)]
    every = summarise(score_frame(dets, gts, objects, 0, 0), objects, False, 1, 0.0)
    assert every["per_object"]["1"]["add_s_accuracy_0.1d"] == 0.5 and every["excluded_instances"] == 0
    recs = score_frame(dets, gts, objects, 0, 0, visib_fract=[0.9, 0.02], min_visib_fract=0.1)
    assert [r.get("excluded", False) for r in recs] == [False, True]
    seen = summarise(recs, objects, False, 1, 0.0)
    assert seen["per_object"]["1"]["add_s_accuracy_0.1d"] == 1.0
    assert seen["instances"] == 1 and seen["excluded_instances"] == 1
