"""Depth proposals (model/inference/depth_segments.py): regions above the support plane, split at depth jumps,
named by the segmentation's class probabilities, joined to its instances, one detection per object."""

from types import SimpleNamespace

import numpy as np
import pytest

from model.inference.depth_segments import (
    add_proposals,
    depth_segments,
    named_segments,
    one_per_object,
    surest_of_groups,
)
from model.inference.segnet import Instance

K = np.array([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]])
H, W = 120, 160


def _table_scene():
    """A floor tilted away from the camera (0.8 m at the bottom row to 1.0 m at the top), a box standing 5 cm
    in front of it, and a second box 4 cm nearer still that touches the first one in the image."""
    v = np.arange(H, dtype=np.float64)[:, None]
    floor = np.broadcast_to(1.0 - 0.2 * v / (H - 1), (H, W)).copy()
    depth = floor.copy()
    depth[40:80, 30:70] = floor[40:80, 30:70] - 0.05  # box A
    depth[50:90, 70:110] = floor[50:90, 70:110] - 0.09  # box B, beside A in the image, 4 cm nearer
    depth[0:5, :] = 0.0  # no return at the top
    return depth.astype(np.float32)


def _areas(segments):
    return sorted(a for _, _, a in segments)


def test_the_support_plane_goes_and_a_depth_jump_splits_touching_objects():
    segs = depth_segments(_table_scene(), K, min_area=50)
    assert len(segs) == 2, _areas(segs)
    # A loses its 30 pixels next to the nearer B (the far side of the jump), B stays whole
    assert sorted((b, a) for _, b, a in segs) == [((30, 40, 70, 80), 40 * 40 - 30), ((70, 50, 110, 90), 40 * 40)]
    b = next(m for m, box, _ in segs if box[0] == 70)
    assert b[50:90, 70:110].all() and b.sum() == 40 * 40
    assert depth_segments(np.zeros((H, W), np.float32), K) == []


def test_segments_are_named_by_the_class_that_claims_them_and_unclaimed_ones_are_no_proposal():
    segs = depth_segments(_table_scene(), K, min_area=50)
    probs = np.zeros((4, H, W), np.float32)
    probs[0] = 1.0  # background everywhere ...
    probs[:, 40:80, 30:70] = np.array([0.1, 0.5, 0.4, 0.0])[:, None, None]  # A: split between classes 1 and 2
    named = named_segments(segs, probs, min_conf=0.35)
    assert [(n.class_id, round(n.score, 2)) for n in named] == [(1, 0.5)]  # B: nothing claims it
    assert named[0].mask.sum() == named[0].area


def test_a_segment_that_no_instance_covers_is_posed_as_its_top_classes_in_one_group():
    segs = depth_segments(_table_scene(), K, min_area=50)
    probs = np.zeros((4, H, W), np.float32)
    probs[0] = 1.0
    probs[:, 40:80, 30:70] = np.array([0.1, 0.5, 0.4, 0.0])[:, None, None]  # A as before
    probs[:, 50:90, 70:110] = np.array([0.8, 0.05, 0.0, 0.15])[:, None, None]  # B: the SegNet saw background
    a_covered = [Instance(1, segs[0][0], segs[0][1], 0.5, segs[0][2])]
    named = named_segments(segs, probs, min_conf=0.35, instances=a_covered, top_k=2)
    # A is covered: named as before, in no group; B is uncovered: its two most probable object classes, one group
    assert [(n.class_id, n.group) for n in named] == [(1, -1), (3, 0), (1, 0)]
    assert named[1].mask is named[2].mask and named[1].score == pytest.approx(0.15, abs=1e-4)
    # top_k = 1 is the plain naming, whatever the instances
    assert [(n.class_id, n.group) for n in named_segments(segs, probs, 0.35, a_covered)] == [(1, -1)]


def test_of_each_group_the_surest_detection_stays_and_the_ungrouped_all_stay():
    dets = [SimpleNamespace(s=s) for s in (0.2, 0.9, 0.5, 0.1, 0.3)]
    kept = surest_of_groups(dets, [-1, 0, 0, -1, 1], score=lambda d: d.s)
    assert kept == [dets[0], dets[1], dets[3], dets[4]]


def _inst(class_id, x0, x1, score=0.9):
    m = np.zeros((H, W), bool)
    m[40:80, x0:x1] = True
    return Instance(class_id, m, (x0, 40, x1, 80), score, int(m.sum()))


def test_a_segment_that_an_instance_of_its_class_already_covers_is_left_out():
    seg_a, seg_b = _inst(1, 30, 70), _inst(1, 100, 140)
    segnet = [_inst(1, 31, 70), _inst(2, 100, 140)]  # A almost exactly; B named as another class
    out = add_proposals(segnet, [seg_a, seg_b], dup_iou=0.8)
    assert out[:2] == segnet and out[2:] == [seg_b]


def test_one_detection_per_object_keeps_the_surer_of_two_close_ones():
    def det(obj_id, x, score):
        return SimpleNamespace(obj_id=obj_id, t_m2c=np.array([x, 0.0, 1.0]), score=score)

    dets = [det(1, 0.0, 0.4), det(1, 0.01, 0.9), det(1, 0.2, 0.3), det(2, 0.0, 0.5)]
    kept = one_per_object(dets, {1: 0.1, 2: 0.1}, score=lambda d: d.score)
    assert kept == [dets[1], dets[2], dets[3]]  # 1 cm apart (< 0.3 x 10 cm): one; 20 cm: another; other object


def _close_pairs(dets, diameters) -> int:
    from model.inference.depth_segments import DUPLICATE_DIAMETERS

    return sum(
        a.obj_id == b.obj_id and np.linalg.norm(a.t_m2c - b.t_m2c) < DUPLICATE_DIAMETERS * diameters[a.obj_id]
        for i, a in enumerate(dets)
        for b in dets[i + 1 :]
    )


def test_the_pipeline_with_depth_proposals_adds_proposals_and_keeps_one_pose_per_object():
    """The shipped checkpoint on the benchmark frame (8 objects): the proposals are the SegNet's and then depth
    segments; estimated as they are, some objects get two poses at one place; with depth_proposals, one."""
    from dataclasses import replace

    from node_harness import demo_checkpoint

    from model.inference.pipeline import PipelineConfig, PosePipeline
    from rgbd_pose.bench import bench_frame

    f, _ = bench_frame()
    pipe = PosePipeline.from_checkpoint(demo_checkpoint(), PipelineConfig(), "cpu")
    off = pipe.segment(f.rgb, f.depth_m, f.K)
    pipe.cfg = replace(pipe.cfg, depth_proposals=True)
    on = pipe.segment(f.rgb, f.depth_m, f.K)
    assert len(on) > len(off) and all(
        a.class_id == b.class_id and np.array_equal(a.mask, b.mask) for a, b in zip(on, off, strict=False)
    )
    diameters = dict(zip(pipe.obj_ids, pipe.diameters, strict=True))
    pipe.cfg = replace(pipe.cfg, depth_proposals=False)
    every, _ = pipe.estimate(f.rgb, f.depth_m, f.K, on)
    assert len(every) == len(on) and _close_pairs(every, diameters) >= 1
    pipe.cfg = replace(pipe.cfg, depth_proposals=True)
    kept, _ = pipe.estimate(f.rgb, f.depth_m, f.K)
    assert len(off) <= len(kept) < len(every) and _close_pairs(kept, diameters) == 0
