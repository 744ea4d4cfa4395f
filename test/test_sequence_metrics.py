"""model.offline.sequence_metrics: a hand-made pose stream with a known jitter, flip, switch and id change."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from model.offline.sequence_metrics import FollowedPose, SequenceScore

RZ180 = Rotation.from_euler("z", 180, degrees=True).as_matrix()
RX90 = Rotation.from_euler("x", 90, degrees=True).as_matrix()
DX = np.array([0.002, 0.0, 0.0])  # 2 mm


def _objects():
    g = torch.Generator().manual_seed(0)
    box = (torch.rand(500, 3, generator=g) - 0.5) * torch.tensor([0.10, 0.06, 0.04])  # a box: a z half-turn symmetry
    return {
        1: SimpleNamespace(model_points=box, diameter=0.124, symmetric=False),
        2: SimpleNamespace(model_points=box.clone(), diameter=0.124, symmetric=False),
    }


def _symmetry_of(obj_id):
    return ([RZ180], None) if obj_id == 1 else ([], None)


def _gt(obj_id, t):
    return SimpleNamespace(obj_id=obj_id, R_m2c=np.eye(3), t_m2c=np.asarray(t, float))


def test_a_stream_with_a_flip_a_switch_and_an_id_change():
    t = np.array([0.0, 0.0, 0.6])
    score = SequenceScore(_objects(), _symmetry_of)
    gts = [_gt(1, t), _gt(2, t + np.array([0.2, 0, 0]))]
    frames = [
        [FollowedPose("a", 0, 1, np.eye(3), t)],  # right
        [FollowedPose("a", 0, 1, RZ180, t + DX)],  # a flip to the symmetric equivalent: 2 mm, 180 deg
        [FollowedPose("a", 3, 1, RZ180 @ RX90, t + DX)],  # another id, a turn to a pose not equivalent
        [],  # nothing published: object 1 not right in this frame
    ]
    for poses in frames:
        score.add_frame(poses, gts)
    s = score.summary()
    assert (s["flips"], s["pose_switches"], s["id_changes"]) == (1, 1, 1)
    assert s["jitter_mm_p50"] == pytest.approx(1.0)  # 2 mm, then 0 mm
    assert s["jitter_deg_p50"] == pytest.approx(135.0)  # 180 deg, then 90 deg
    assert s["followed_poses"] == 3
    # scored without the symmetry (ADD): the flipped pose is wrong, like the turned one
    assert s["add_s_right_fraction"] == pytest.approx(1 / 3)
    # object 2 is in view but never followed: its recall is 0; object 1's is 1 of 4 frames
    assert s["add_s_recall_mean"] == pytest.approx((1 / 4 + 0) / 2)


def test_add_s_objects_score_the_flip_right():
    t = np.array([0.0, 0.0, 0.6])
    objects = _objects()
    objects[1].symmetric = True
    score = SequenceScore(objects, _symmetry_of)
    for R in (np.eye(3), RZ180):
        score.add_frame([FollowedPose("a", 0, 1, R, t)], [_gt(1, t)])
    s = score.summary()
    assert s["add_s_right_fraction"] == 1.0 and s["flips"] == 1 and s["pose_switches"] == 0


def test_every_ground_truth_instance_is_scored_with_its_ids():
    """Two instances of object 2: one right on every frame (its id changes once), one right on 1 of 3 frames."""
    t = np.array([0.0, 0.0, 0.6])
    gts = [_gt(2, t), _gt(2, t + np.array([0.3, 0, 0]))]
    score = SequenceScore(_objects(), _symmetry_of)
    per_frame = [
        [FollowedPose("b", 0, 2, np.eye(3), t), FollowedPose("b", 1, 2, np.eye(3), t + np.array([0.3, 0, 0]))],
        [FollowedPose("b", 0, 2, np.eye(3), t), FollowedPose("b", 1, 2, RX90, t + np.array([0.3, 0, 0]))],
        [FollowedPose("b", 5, 2, np.eye(3), t)],
    ]
    for instances in per_frame:
        score.add_frame(instances[:1], gts, instances)
    s = score.summary()
    assert s["instances_in_view"] == 2 and s["instances_steady"] == 1
    assert s["instance_recall_min"] == pytest.approx(1 / 3)
    assert s["instance_id_changes"] == 1
    assert "instances_in_view" not in SequenceScore(_objects(), _symmetry_of).summary()  # not fed: not scored


def test_a_pose_that_moves_with_its_object_has_no_error_jitter():
    """A camera that moves: the poses change by 5 mm and 2 deg a frame with the ground truth; the error jitter
    is what the error changes (1 mm a frame here), not the motion."""
    score = SequenceScore(_objects(), _symmetry_of)
    for k in range(5):
        R = Rotation.from_euler("y", 2 * k, degrees=True).as_matrix()
        t = np.array([0.005 * k, 0.0, 0.6])
        off = np.array([0.001 * (k % 2), 0.0, 0.0])  # the estimate: 0 and 1 mm off the truth in turn
        score.add_frame([FollowedPose("b", 0, 2, R, t + off)], [SimpleNamespace(obj_id=2, R_m2c=R, t_m2c=t)])
    s = score.summary()
    assert s["jitter_mm_p50"] > 4.0 and s["jitter_deg_p50"] == pytest.approx(2.0, abs=1e-6)
    assert s["error_jitter_mm_p50"] == pytest.approx(1.0, abs=1e-6) and s["error_jitter_deg_p50"] < 1e-4
