"""pose_node/tracking.py: instance ids across frames, and the instance ~/<object>/pose follows."""

import numpy as np

from pose_node.tracking import InstanceIds

GATE, GRACE = 0.05, 1.0  # [m], [s]


def test_ids_stay_put_on_a_static_scene_with_fresh_noise_and_the_pose_follows_one_id():
    rng = np.random.default_rng(0)
    centres = [np.array([0.1, 0.0, 0.8]), np.array([-0.1, 0.05, 0.7])]  # two mugs
    ids, followed = InstanceIds(), []
    first = None
    for k in range(300):  # 10 s at 30 Hz
        noisy = [c + rng.normal(0, 0.002, 3) for c in centres]
        order = rng.permutation(2)  # which is most confident changes from frame to frame
        got = ids.assign("mug", [noisy[i] for i in order], k / 30, GATE, GRACE)
        by_instance = dict(zip(order.tolist(), got, strict=True))
        first = first or by_instance
        assert by_instance == first, k  # no id change over 300 frames
        followed.append(got[ids.follow("mug", got)])
    assert set(followed) == {followed[0]}  # ~/mug/pose never jumped to the other mug


def test_a_moved_instance_a_short_absence_and_a_long_one():
    ids = InstanceIds()
    c = np.array([0.0, 0.0, 0.8])
    (a,) = ids.assign("duck", [c], 0.0, GATE, GRACE)
    assert ids.assign("duck", [c + np.array([0.2, 0, 0])], 0.1, GATE, GRACE) != [a]  # beyond the gate: another instance
    assert ids.assign("duck", [c], 0.6, GATE, GRACE) == [a]  # back within the grace period: the same id
    (b,) = ids.assign("duck", [c], 3.0, GATE, GRACE)
    assert b != a  # gone for 2.4 s > 1 s: a new instance
    assert ids.assign("duck", [c], 0.5, GATE, GRACE) != [b]  # stamps jumped back: forgotten
    assert ids.assign("mug", [c], 0.5, GATE, GRACE) == [0]  # ids count per object


def test_each_known_instance_is_taken_once_nearest_first():
    ids = InstanceIds()
    c = np.array([0.0, 0.0, 0.8])
    a, b = ids.assign("lego", [c, c + np.array([0.03, 0, 0])], 0.0, GATE, GRACE)
    # both new detections are near the first one; the nearer takes it, the other the second instance
    got = ids.assign("lego", [c + np.array([0.025, 0, 0]), c + np.array([0.001, 0, 0])], 0.1, GATE, GRACE)
    assert got == [b, a]


def test_the_followed_id_switches_only_when_it_is_no_longer_published():
    ids = InstanceIds()
    assert ids.follow("torus", [4, 7]) == 0  # the most confident first
    assert ids.follow("torus", [7, 4]) == 1  # still 4, though 7 is more confident now
    assert ids.follow("torus", []) is None
    assert ids.follow("torus", [9, 4]) == 1  # 4 again after a frame without it
    assert ids.follow("torus", [9]) == 0  # 4 is gone: the most confident
    assert ids.follow("torus", [4, 9]) == 1


def test_between_instances_at_a_similar_distance_the_overlapping_box_wins():
    ids = InstanceIds()
    c = np.array([0.0, 0.0, 0.8])
    left, right = (100, 100, 140, 140), (150, 100, 190, 140)
    a, b = ids.assign("mug", [c, c + np.array([0.04, 0, 0])], 0.0, GATE, GRACE, [left, right])
    # the new detection's centre lies between the two (voted 2 cm off), nearer a; its box is b's
    got = ids.assign("mug", [c + np.array([0.018, 0, 0])], 0.1, GATE, GRACE, [(152, 101, 191, 141)])
    assert got == [b]
    # without boxes the nearer centre wins, as before
    assert InstanceIds().assign("mug", [c], 0.0, GATE, GRACE) == [0]
    ids2 = InstanceIds()
    a2, _ = ids2.assign("mug", [c, c + np.array([0.04, 0, 0])], 0.0, GATE, GRACE)
    assert ids2.assign("mug", [c + np.array([0.018, 0, 0])], 0.1, GATE, GRACE) == [a2]
    # the gate still holds: far away, a full overlap is another instance
    far = ids.assign("mug", [c + np.array([0.3, 0, 0])], 0.2, GATE, GRACE, [(152, 101, 191, 141)])
    assert far not in ([a], [b])
