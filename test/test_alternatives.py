"""Next-best poses per detection (PipelineConfig.hypotheses_per_detection): distinct, symmetry-aware,
scored by the confidence model, and leaving the kept pose as it is."""

import numpy as np
import pytest
import torch
from node_harness import demo_checkpoint, synthetic_scenes
from scipy.spatial.transform import Rotation
from synthetic_pose import detection

from model.inference.confidence import ConfidenceModel
from model.inference.config import ALTERNATIVE_MIN_ANGLE_DEG, PipelineConfig
from model.inference.pipeline import PosePipeline
from model.inference.posenet import build_pose_net
from model.inference.symmetry import equivalent_angle
from pose_node.params import default_params, pipeline_config

K = np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]])


def _rot(deg, axis=(0, 0, 1)):
    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, dtype=float)).as_matrix()


def _pipe(symmetries=None):
    rng = np.random.default_rng(0)
    pts = torch.from_numpy(rng.uniform(-0.03, 0.03, (500, 3))).float()
    conf = ConfidenceModel(("silhouette",), (0.5,), (0.25,), (4.0,), 0.0)
    net = build_pose_net("lite", n_objects=1)
    return PosePipeline(None, net, [1], model_points=[pts], confidence=conf, symmetries=symmetries)


def _det():
    return detection()


def _cands(rotations, scores):
    R = torch.tensor(np.stack(rotations))[None]
    C = R.shape[1]
    t = torch.tensor([[0.0, 0.0, 0.5]]).expand(C, 3)[None]
    s = torch.tensor(scores, dtype=torch.float64)[None]
    return (R, t, s, torch.zeros(1, C, dtype=torch.int64), torch.full((1, C), 0.004))


def test_next_best_poses_are_distinct_best_first_and_scored():
    pipe = _pipe()
    depth, mask = np.full((240, 320), 0.5), np.ones((240, 320), bool)
    rots = [np.eye(3), _rot(5), _rot(90), _rot(100), _rot(180, (1, 0, 0)), _rot(45, (0, 1, 0))]
    d = pipe.scorer.with_alternatives(
        _det(), 0, _cands(rots, [0.1, 0.2, 0.3, 0.35, 0.4, float("inf")]), mask, depth, K, 3
    )
    # the kept pose and one 5 degrees from it are not alternatives; 100 is 10 degrees from 90; inf never counts
    got = [h.R_m2c for h in d.alternatives]
    assert len(got) == 2
    assert {round(Rotation.from_matrix(R).magnitude() * 180 / np.pi) for R in got} == {90, 180}
    assert all(0.0 <= h.confidence <= 1.0 for h in d.alternatives)
    conf = [h.confidence for h in d.alternatives]
    assert conf == sorted(conf, reverse=True)
    one = pipe.scorer.with_alternatives(_det(), 0, _cands(rots, [0.1, 0.2, 0.3, 0.35, 0.4, 0.5]), mask, depth, K, 1)
    assert len(one.alternatives) == 1


def test_a_symmetry_of_the_object_is_not_an_alternative():
    flip = np.diag([1.0, -1.0, -1.0, 1.0]).reshape(-1)  # a half turn about x maps the object onto itself
    pipe = _pipe(symmetries=[((tuple(flip),), None)])
    depth, mask = np.full((240, 320), 0.5), np.ones((240, 320), bool)
    rots = [np.eye(3), _rot(180, (1, 0, 0)), _rot(90)]
    d = pipe.scorer.with_alternatives(_det(), 0, _cands(rots, [0.1, 0.2, 0.3]), mask, depth, K, 3)
    assert len(d.alternatives) == 1
    assert np.allclose(d.alternatives[0].R_m2c, _rot(90))
    # about a continuous axis any turn is the same pose: only a tilt of the axis counts
    pipe = _pipe(symmetries=[((), (0.0, 0.0, 1.0))])
    d = pipe.scorer.with_alternatives(
        _det(), 0, _cands([np.eye(3), _rot(120), _rot(60, (1, 0, 0))], [0.1, 0.2, 0.3]), mask, depth, K, 3
    )
    assert len(d.alternatives) == 1 and np.allclose(d.alternatives[0].R_m2c, _rot(60, (1, 0, 0)))


def test_the_shipped_pipeline_adds_alternatives_and_keeps_its_poses(tmp_path):
    ds = synthetic_scenes(tmp_path / "data", scenes=1, images=1, seed=4343)
    frame = ds.frame(*ds.frames()[0])
    get = default_params({"hypotheses_per_detection": 3})
    assert pipeline_config(get).hypotheses_per_detection == 3
    one = PosePipeline.from_checkpoint(demo_checkpoint(), PipelineConfig())
    three = PosePipeline.from_checkpoint(demo_checkpoint(), pipeline_config(get))
    a, _ = one.estimate(frame.rgb, frame.depth_m, frame.K)
    b, _ = three.estimate(frame.rgb, frame.depth_m, frame.K)
    assert len(a) == len(b) >= 2
    assert all(not d.alternatives for d in a)
    assert sum(len(d.alternatives) for d in b) >= len(b)  # most instances have distinct next-best poses
    for da, db in zip(a, b, strict=True):
        np.testing.assert_allclose(da.R_m2c, db.R_m2c)
        assert da.confidence == pytest.approx(db.confidence)
        assert len(db.alternatives) <= 2
        kept = [db.R_m2c] + [h.R_m2c for h in db.alternatives]
        for i, h in enumerate(db.alternatives):
            assert 0.0 <= h.confidence <= 1.0
            for other in kept[: i + 1]:
                assert equivalent_angle(other, h.R_m2c, *three.symmetry_of(db.class_idx)) >= ALTERNATIVE_MIN_ANGLE_DEG


def test_evaluate_counts_wrong_kept_poses_that_a_next_best_one_rescues():
    from types import SimpleNamespace

    from model.offline.scoring import hypotheses_summary, right_rank

    o = SimpleNamespace(
        model_points=torch.tensor([[0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.05]]), symmetric=False, diameter=0.1
    )
    g = SimpleNamespace(obj_id=1, R_m2c=np.eye(3), t_m2c=np.array([0, 0, 0.5]))
    turned = _rot(90)
    rescued = SimpleNamespace(
        R_m2c=turned, t_m2c=g.t_m2c, alternatives=(SimpleNamespace(R_m2c=np.eye(3), t_m2c=g.t_m2c),)
    )
    lost = SimpleNamespace(R_m2c=turned, t_m2c=g.t_m2c, alternatives=())
    right = SimpleNamespace(R_m2c=np.eye(3), t_m2c=g.t_m2c, alternatives=())
    ranks = [right_rank(d, g, {1: o}) for d in (right, rescued, lost)]
    assert ranks == [0, 1, -1]
    s = hypotheses_summary(ranks, 2)
    assert (s["kept_wrong"], s["rescued_by_next_best"], s["rescued_fraction"]) == (2, 1, 0.5)
