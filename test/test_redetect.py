"""Re-detections in mode track: which instances a held track explains (model/inference/sequence.explained),
and the re-detection period's clock."""

from types import SimpleNamespace

import numpy as np
import torch

from model.inference.results import Detection
from model.inference.segnet import Instance
from model.inference.sequence import FrameSequence, SequenceSettings, explained, projected_box

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
CUBE = torch.tensor([[x, y, z] for x in (-0.05, 0.05) for y in (-0.05, 0.05) for z in (-0.05, 0.05)])


def _det(row: int, t) -> Detection:
    fields = {f: None for f in Detection.__dataclass_fields__}
    fields.update(class_idx=row, obj_id=row + 1, R_m2c=np.eye(3), t_m2c=np.asarray(t, float), from_prior=False)
    return Detection(**fields)


def _inst(class_id: int, box, group: int = -1) -> Instance:
    return Instance(class_id, np.zeros((2, 2), bool), tuple(int(b) for b in box), 0.9, 100, group)


def test_a_track_explains_the_instance_of_its_object_where_its_model_projects():
    a, b = _det(0, [0.0, 0.0, 0.6]), _det(1, [0.2, 0.0, 0.6])
    box_a = projected_box(CUBE.numpy(), a.R_m2c, a.t_m2c, K)
    box_b = projected_box(CUBE.numpy(), b.R_m2c, b.t_m2c, K)
    shifted = (box_a[0] + 30, box_a[1], box_a[2] + 30, box_a[3])  # IoU well below 0.5
    instances = [
        _inst(1, box_a),  # object 0 where track a projects: explained
        _inst(2, box_a),  # another object in the same place: not explained by a
        _inst(1, shifted),  # object 0 again, beside: a second instance, posed
        _inst(2, box_b),  # object 1 where track b projects: explained
    ]
    kept, held = explained(instances, [a, b], [CUBE, CUBE], K)
    assert kept == [instances[1], instances[2]]
    assert [d.class_idx for d in held] == [0, 1] and all(d.from_prior for d in held)
    assert np.array_equal(held[0].t_m2c, a.t_m2c)  # the track's own pose goes on
    # one track explains one instance: two instances on track a's box, the other one is posed
    kept, held = explained([_inst(1, box_a), _inst(1, box_a)], [a], [CUBE, CUBE], K)
    assert len(kept) == 1 and len(held) == 1
    # a region posed as several classes goes with its explained member
    kept, held = explained([_inst(1, box_a, group=3), _inst(2, box_a, group=3)], [a], [CUBE, CUBE], K)
    assert kept == [] and len(held) == 1
    assert explained(instances, [], [CUBE, CUBE], K) == (instances, [])


def test_the_period_counts_from_the_first_frame_after_a_detection():
    """A detection that took longer than redetect_period_s still leaves a period of tracked frames after it."""
    pipe = SimpleNamespace(objects=[], model_points=None)
    seq = FrameSequence(pipe, [])
    s = SequenceSettings(redetect_period_s=2.0)
    held = [(("a", 0), _det(0, [0, 0, 0.6]))]
    seq.detected_s, seq.since_s = 0.0, None  # as after a detection of the frame stamped 0 s
    assert seq.tracked_step(held, [], 2.5, s) is not None  # the first frame after it, 2.5 s later: tracked
    assert seq.tracked_step(held, [], 4.4, s) is not None
    assert seq.tracked_step(held, [], 4.6, s) is None  # 2 s after that first frame: detect
    assert seq.tracked_step(held, ["a: fit residual"], 2.6, s) is None  # a track lost: detect


def test_a_detection_that_left_an_instance_unpublished_is_followed_by_one_sooner():
    """Nothing tracks an instance below the thresholds: the next re-detection comes after
    redetect_unpublished_period_s, not redetect_period_s; once every instance is published, the period again."""
    from dataclasses import replace

    box = SimpleNamespace(name="box", obj_id=1, diameter=0.1)
    pipe = SimpleNamespace(objects=[box], model_points=None)
    seq = FrameSequence(pipe, [box])
    s = SequenceSettings(redetect_period_s=2.0, redetect_unpublished_period_s=0.5)
    good = replace(
        _det(0, [0, 0, 0.6]), degenerate=False, sigma=0.1, inlier_ratio=0.9, seg_score=0.9, confidence=0.9, box=None
    )
    weak = replace(good, t_m2c=np.array([0.2, 0, 0.6]), confidence=0.1)  # below min_confidence: not published

    def detected(dets, stamp):
        seq.finish(dets, stamp, s)
        seq.detected_s, seq.since_s = stamp, None
        return [(("box", i), d) for i, d in enumerate(seq.tracks)]

    held = detected([good, weak], 0.0)
    assert len(held) == 1 and seq.unpublished and seq.unpublished_runs == 1
    assert seq.tracked_step(held, [], 0.1, s) is not None  # the period's first frame
    assert seq.tracked_step(held, [], 0.5, s) is not None
    assert seq.tracked_step(held, [], 0.65, s) is None  # 0.55 s after it: detect again
    assert detected([good, weak], 0.65) and seq.unpublished_runs == 2  # in a row: counted
    held = detected([good], 1.0)
    assert not seq.unpublished and seq.unpublished_runs == 0
    assert seq.tracked_step(held, [], 1.1, s) is not None
    assert seq.tracked_step(held, [], 2.0, s) is not None  # the tracked frames' own thresholds do not count
    assert seq.tracked_step(held, [], 3.2, s) is None
    # with redetect_unpublished_period_s at redetect_period_s or more: the period alone
    seq.unpublished_runs = 1
    assert seq.period(replace(s, redetect_unpublished_period_s=5.0)) == 2.0
