"""The re-detection's gate on a still camera (model/inference/scene_change.py, FrameSequence.redetection_due):
what counts as a change of the scene, and when a re-detection is deferred."""

from types import SimpleNamespace

import numpy as np
import torch

from model.inference.results import Detection
from model.inference.scene_change import Reference
from model.inference.sequence import FrameSequence, SequenceSettings, projected_box
from model.inference.symmetry import turned_nearest

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
CUBE = torch.tensor([[x, y, z] for x in (-0.03, 0.03) for y in (-0.03, 0.03) for z in (-0.03, 0.03)])


def _det(row: int, t, R=None) -> Detection:
    fields = {f: None for f in Detection.__dataclass_fields__}
    R = np.eye(3) if R is None else R
    fields.update(class_idx=row, obj_id=row + 1, R_m2c=R, t_m2c=np.asarray(t, float), from_prior=False)
    return Detection(**fields)


def _table(rng, noise_m=0.003) -> np.ndarray:
    """A tilted table 0.6-0.9 m away, with the sensor's noise, a few holes and flickering edge samples."""
    v = np.arange(480, dtype=np.float64)[:, None]
    depth = np.broadcast_to(0.6 + 0.3 * v / 480, (480, 640)).copy()
    depth += rng.normal(0.0, noise_m, depth.shape)
    depth[rng.random(depth.shape) < 0.02] = 0.0  # holes
    edge = rng.random(depth.shape) < 0.01
    depth[edge] += rng.choice([-0.3, 0.3], size=int(edge.sum()))  # single samples far off: flying pixels
    return depth.astype(np.float32)


def _box(d: Detection) -> tuple:
    return projected_box(CUBE.numpy(), d.R_m2c, d.t_m2c, K)


def test_a_still_scene_with_fresh_noise_is_no_change_and_a_new_object_is():
    rng = np.random.default_rng(0)
    a = _det(0, [0.0, 0.0, 0.7])
    ref = Reference.capture(_table(rng), [a])
    for _ in range(5):  # fresh noise, holes and flicker every frame
        assert ref.changed(_table(rng), [a], [_box(a)]) is None
    new = _table(rng)
    new[300:340, 500:540] -= 0.06  # a 4 cm object put down beside the track, ~0.8 m away: 40 x 40 px
    why = ref.changed(new, [a], [_box(a)])
    assert why is not None and "depth outside the tracks" in why
    # the same change where the track's object is, within its box: the track's own business
    x0, y0, x1, y1 = (int(b) for b in _box(a))
    inside = _table(rng)
    inside[y0 + 5 : y1 - 5, x0 + 5 : x1 - 5] -= 0.06
    assert ref.changed(inside, [a], [_box(a)]) is None
    # a torch depth, as the frame path has it
    assert ref.changed(torch.from_numpy(_table(rng)), [a], [_box(a)]) is None


def test_a_track_that_moved_or_another_set_of_tracks_is_a_change():
    rng = np.random.default_rng(1)
    depth = _table(rng)
    a, b = _det(0, [0.0, 0.0, 0.7]), _det(1, [0.1, 0.0, 0.7])
    ref = Reference.capture(depth, [a, b])
    assert ref.changed(depth, [a, b], [_box(a), _box(b)]) is None
    assert ref.changed(depth, [b, a], [_box(b), _box(a)]) is None  # the order does not matter
    moved = _det(0, [0.015, 0.0, 0.7])  # 15 mm: the camera or the object moved
    assert "moved 15 mm" in ref.changed(depth, [moved, b], [_box(moved), _box(b)])
    assert "tracks held" in ref.changed(depth, [a], [_box(a)])
    # a turn: 20 degrees about the camera's z is a change; about a continuous symmetry axis it is not
    c, s = np.cos(np.radians(20)), np.sin(np.radians(20))
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    turned = _det(0, a.t_m2c, Rz)
    assert "deg" in ref.changed(depth, [turned, b], [_box(turned), _box(b)])
    about_axis = ([], np.array([0.0, 0.0, 1.0]))
    assert ref.changed(depth, [turned, b], [_box(turned), _box(b)], lambda c: about_axis) is None
    assert np.allclose(turned_nearest(Rz, np.eye(3), [0, 0, 1]), np.eye(3))


def _sequence() -> FrameSequence:
    pipe = SimpleNamespace(objects=[], model_points=[CUBE], symmetry_of=lambda row: ([], None))
    return FrameSequence(pipe, [])


def test_a_re_detection_waits_for_the_still_period_while_nothing_changes():
    rng = np.random.default_rng(2)
    s = SequenceSettings(redetect_period_s=2.0, redetect_still_period_s=10.0)
    held = [(("a", 0), _det(0, [0.0, 0.0, 0.7]))]
    seq = _sequence()
    seq.detected_s, seq.since_s = 0.0, None  # as after a detection of the frame stamped 0 s
    for stamp in np.arange(0.1, 9.9, 0.1):  # still: tracked all along, compared once a period
        assert seq.tracked_step(held, [], float(stamp), s, _table(rng), K) is not None, stamp
    assert seq.deferred == 4  # at 2, 4, 6 and 8 s
    assert seq.tracked_step(held, [], 10.15, s, _table(rng), K) is None  # the still period is over: detect
    # a change: the next period's end detects
    seq = _sequence()
    seq.detected_s, seq.since_s = 0.0, None
    assert seq.tracked_step(held, [], 0.1, s, _table(rng), K) is not None
    changed = _table(rng)
    changed[300:340, 500:540] -= 0.06
    assert seq.tracked_step(held, [], 1.5, s, changed, K) is not None  # within the period: tracked
    assert seq.tracked_step(held, [], 2.2, s, changed, K) is None
    assert "depth outside the tracks" in seq.last_change and seq.deferred == 0
    # a background detector that was busy: the change still holds on the next frames, until a detection
    assert seq.redetection_due(0.0, 2.3, changed, K, [x for _, x in held], s)
    # the gate off (still period not above the period), or no depth given: the period alone
    for off, depth in ((SequenceSettings(redetect_period_s=2.0, redetect_still_period_s=2.0), _table(rng)), (s, None)):
        seq = _sequence()
        seq.detected_s, seq.since_s = 0.0, None
        assert seq.tracked_step(held, [], 0.1, off, depth, K) is not None
        assert seq.tracked_step(held, [], 2.2, off, depth, K) is None


def test_an_unpublished_instance_is_retried_a_few_times_before_the_still_gate_defers():
    """A detection that left an instance unpublished is followed by one after redetect_unpublished_period_s
    even on a still view, redetect_unpublished_tries times in a row (each image's noise differs); then the
    still gate defers as for the period."""
    rng = np.random.default_rng(3)
    s = SequenceSettings(
        redetect_period_s=2.0, redetect_unpublished_period_s=0.5, redetect_still_period_s=10.0,
        redetect_unpublished_tries=2,
    )  # fmt: skip
    held = [(("a", 0), _det(0, [0.0, 0.0, 0.7]))]
    seq = _sequence()

    def detected(stamp: float) -> None:  # a detection that left an instance unpublished (FrameSequence.finish)
        seq.unpublished_runs += 1
        seq.detected_s, seq.since_s, seq.reference = stamp, None, None

    detected(0.0)
    t = 0.0
    for _ in range(2):  # the tries: the still view is detected again after 0.5 s
        assert seq.tracked_step(held, [], t + 0.1, s, _table(rng), K) is not None
        assert seq.tracked_step(held, [], t + 0.65, s, _table(rng), K) is None
        t += 0.65
        detected(t)
    assert seq.unpublished_runs == 3
    for stamp in np.arange(t + 0.1, t + 5.0, 0.1):  # then the still gate: nothing changed, nothing detected
        assert seq.tracked_step(held, [], float(stamp), s, _table(rng), K) is not None, stamp
    assert seq.deferred > 0
    # redetect_unpublished_tries 0: the still gate from the first
    seq = _sequence()
    detected(0.0)
    s0 = SequenceSettings(redetect_unpublished_period_s=0.5, redetect_unpublished_tries=0)
    for stamp in np.arange(0.1, 3.0, 0.1):
        assert seq.tracked_step(held, [], float(stamp), s0, _table(rng), K) is not None, stamp
