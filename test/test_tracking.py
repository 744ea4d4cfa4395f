"""model/inference/instances.py: instance ids across frames, and the instance ~/<object>/pose follows."""

import numpy as np

from model.inference.instances import InstanceIds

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
    assert ids.assign("duck", [], 0.7, GATE, GRACE) == []  # a frame without it
    (b,) = ids.assign("duck", [c], 3.0, GATE, GRACE)
    assert b != a  # missing from the frames for 2.3 s > 1 s: a new instance
    # no frame for 2 s (a detection that took that long), then the same instance: the same id
    assert ids.assign("duck", [c], 5.0, GATE, GRACE) == [b]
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


# ---- merge: a detection of an earlier frame onto this frame's tracks


def _rot(axis, deg):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, dtype=float) / np.linalg.norm(axis)).as_matrix()


DIAMETERS = [0.1, 0.1]  # object rows 0 (no symmetry) and 1 (a half turn about its x axis)
HALF_TURN_X = np.diag([1.0, -1.0, -1.0])


def _symmetry_of(row):
    return ([HALF_TURN_X], None) if row == 1 else ([], None)


def _merge(detections, then, now, lost=()):
    from model.inference.instances import merge

    return merge(detections, then, now, DIAMETERS, _symmetry_of, 0.5, list(lost))


def test_merge_keeps_a_track_that_won_or_agrees_and_takes_the_detections_scores():
    from synthetic_pose import detection

    track_then = detection(t_m2c=np.array([0.0, 0.0, 0.5]), confidence=0.5)
    M = _rot([0, 1, 0], 3)  # the camera turned 3 degrees since the detection's frame
    track_now = detection(R_m2c=M, t_m2c=M @ track_then.t_m2c + [0.01, 0, 0], confidence=0.5)
    won = detection(t_m2c=np.array([0.002, 0, 0.5]), from_prior=True, confidence=0.9)
    (a,) = _merge([won], [(("duck", 0), track_then)], [(("duck", 0), track_now)])
    assert np.array_equal(a.R_m2c, track_now.R_m2c) and np.array_equal(a.t_m2c, track_now.t_m2c)
    assert a.confidence == 0.9  # the detection's scores
    near = detection(R_m2c=_rot([1, 0, 0], 6), t_m2c=np.array([0.003, 0, 0.5]), confidence=0.8)  # 6 deg, 3 mm
    (b,) = _merge([near], [(("duck", 0), track_then)], [(("duck", 0), track_now)])
    assert np.array_equal(b.R_m2c, track_now.R_m2c) and b.confidence == 0.8


def test_a_detection_below_the_publish_thresholds_changes_no_track():
    """A re-detection of a partly segmented instance scores low: the track it continues keeps its pose and its
    scores (so it stays published and tracked), whether the detection agreed with it or would have moved it."""
    from synthetic_pose import detection

    from model.inference.instances import merge
    from model.inference.publish import PublishThresholds

    limits = PublishThresholds(min_seg_score=0.6, min_confidence=0.5)
    track = detection(t_m2c=np.array([0.0, 0.0, 0.5]), seg_score=0.9, confidence=0.8)
    keyed = [(("duck", 0), track)]
    for low in (
        detection(t_m2c=track.t_m2c, from_prior=True, seg_score=0.55, confidence=0.9),  # agrees, a partial mask
        detection(R_m2c=_rot([0, 0, 1], 40), t_m2c=np.array([0.01, 0, 0.5]), confidence=0.1),  # would move it
    ):
        (kept,) = merge([low], keyed, keyed, DIAMETERS, _symmetry_of, 0.5, [], limits.accepts)
        assert kept is track and limits.accepts(kept)
        # without the thresholds the detection decides, as before: its scores, and the move
        (taken,) = _merge([low], keyed, keyed)
        assert not limits.accepts(taken)
    # two detections near one track: the publishable one continues it, whatever their order; the other is no track
    good = detection(R_m2c=_rot([0, 0, 1], 40), t_m2c=np.array([0.004, 0, 0.5]), confidence=0.9)
    bad = detection(t_m2c=np.array([0.002, 0, 0.5]), confidence=0.2)
    for order in ([bad, good], [good, bad]):
        out = merge(order, keyed, keyed, DIAMETERS, _symmetry_of, 0.5, [], limits.accepts)
        assert [limits.accepts(d) for d in out] == [True, False]
        np.testing.assert_allclose(out[0].R_m2c, good.R_m2c)  # 40 degrees off: the detection corrects the track
    # a stream's re-detection applies its own publish thresholds (FrameSequence.merge_detections)
    from types import SimpleNamespace

    from model.inference.sequence import FrameSequence, SequenceSettings

    pipe = SimpleNamespace(objects=[], model_points=None, diameters=DIAMETERS, symmetry_of=_symmetry_of)
    low = detection(t_m2c=track.t_m2c, from_prior=True, seg_score=0.55, confidence=0.9)
    seq = FrameSequence(pipe, [])
    (kept,) = seq.merge_detections([low], keyed, keyed, SequenceSettings(publish=limits))
    assert kept is track
    loose = SequenceSettings(publish=PublishThresholds(min_seg_score=0.5, min_confidence=0.5))
    (taken,) = seq.merge_detections([low], keyed, keyed, loose)  # published at these: its scores go to the track
    assert taken.seg_score == 0.55 and np.array_equal(taken.t_m2c, track.t_m2c)


def test_merge_corrects_a_track_that_drifted_by_the_detection_moved_with_the_track():
    from synthetic_pose import detection

    track_then = detection(class_idx=1, t_m2c=np.array([0.03, 0.0, 0.5]))  # 3 cm off what was detected
    M, shift = _rot([0, 1, 0], 4), np.array([0.01, 0.0, 0.0])
    track_now = detection(class_idx=1, R_m2c=M, t_m2c=M @ track_then.t_m2c + shift)
    right = detection(class_idx=1, R_m2c=_rot([0, 0, 1], 40) @ HALF_TURN_X, t_m2c=np.array([0.0, 0.0, 0.5]))
    (c,) = _merge([right], [(("jenga", 0), track_then)], [(("jenga", 0), track_now)])
    np.testing.assert_allclose(c.t_m2c, M @ right.t_m2c + shift, atol=1e-12)  # moved as the track moved
    # the half-turned detection comes out as the equivalent nearest the track (no flip), turned by the motion
    np.testing.assert_allclose(c.R_m2c, M @ _rot([0, 0, 1], 40), atol=1e-9)


def test_merge_moves_a_new_instance_with_its_nearest_track_and_drops_tracks_no_detection_continues():
    from synthetic_pose import detection

    a_then, b_then = detection(t_m2c=np.array([0.0, 0.0, 0.5])), detection(t_m2c=np.array([0.3, 0.0, 0.6]))
    shift = np.array([0.0, 0.02, 0.0])
    a_now = detection(t_m2c=a_then.t_m2c + shift)
    b_now = detection(t_m2c=b_then.t_m2c + shift)
    new = detection(class_idx=1, R_m2c=_rot([0, 0, 1], 170) @ HALF_TURN_X, t_m2c=np.array([0.05, 0.0, 0.5]))
    then, now = [(("duck", 0), a_then), (("duck", 1), b_then)], [(("duck", 0), a_now), (("duck", 1), b_now)]
    out = _merge([new, detection(t_m2c=a_then.t_m2c)], then, now)  # the new one is nearest track a
    assert len(out) == 2  # track b: no detection continued it, dropped
    np.testing.assert_allclose(out[0].t_m2c, new.t_m2c + shift, atol=1e-12)
    # a new symmetric instance starts from the canonical equivalent: the half turn nearest the camera's axes
    np.testing.assert_allclose(out[0].R_m2c, _rot([0, 0, 1], 170), atol=1e-9)
    np.testing.assert_allclose(out[1].t_m2c, a_now.t_m2c)
    # near a track lost lately, it keeps that track's equivalent instead
    lost = detection(class_idx=1, R_m2c=_rot([0, 0, 1], 165) @ HALF_TURN_X, t_m2c=new.t_m2c + shift)
    (again,) = _merge([new], then, now, lost=[lost])
    np.testing.assert_allclose(again.R_m2c, new.R_m2c, atol=1e-9)
