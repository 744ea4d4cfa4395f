"""Depth proposals (model/inference/depth_segments.py): regions above the support plane, split at depth jumps,
named by the segmentation's class probabilities, joined to its instances, one detection per object."""

from types import SimpleNamespace

import numpy as np
import pytest

from model.inference.depth_segments import (
    depth_segments,
    named_segments,
    one_per_object,
    other_classes,
    support_plane,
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


def test_the_support_plane_is_the_floor_facing_the_camera_and_none_where_no_plane_dominates():
    depth = _table_scene()
    normal, offset = support_plane(depth, K)
    # the floor's points: z = 1.0 - 0.2 v / (H - 1), with v = fy y / z + cy; its normal is along (0, b, 1) up to
    # scale, turned to the camera (n . 0 + offset > 0)
    assert offset > 0 and normal[2] < 0 and abs(normal[0]) < 0.02
    v, u = 100, 20  # a floor pixel
    z = depth[v, u]
    x = np.array([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
    assert abs(x @ normal + offset) < 0.002
    box = np.array([(50 - K[0, 2]) / K[0, 0], (60 - K[1, 2]) / K[1, 1], 1.0]) * depth[60, 50]
    assert box @ normal + offset == pytest.approx(0.05 * abs(normal[2]) / np.linalg.norm(normal), abs=0.01)
    assert support_plane(np.zeros((H, W), np.float32), K) is None
    rough = np.random.default_rng(0).uniform(0.5, 1.5, (H, W)).astype(np.float32)  # no surface: no plane
    assert support_plane(rough, K) is None
    assert support_plane(rough, K, min_inliers=0.0) is not None  # the best of the random planes, asked for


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
    # A is covered: no proposal; B is not: its two most probable object classes, one group, scored by objectness
    assert [(n.class_id, n.group) for n in named] == [(3, 0), (1, 0)]
    assert named[0].mask is named[1].mask and named[0].score == pytest.approx(0.2, abs=1e-4)
    # a region the segmentation thinks more likely background (objectness 0.2) is no proposal at 0.5
    assert named_segments(segs, probs, 0.35, a_covered, top_k=2, min_objectness=0.5) == []
    # top_k = 1: B's most probable class only when it reaches min_conf (0.15 does not)
    assert named_segments(segs, probs, 0.35, a_covered) == []
    assert [(n.class_id, n.group) for n in named_segments(segs, probs, 0.1, a_covered)] == [(3, -1)]


def test_an_unsure_instance_is_posed_as_its_next_probable_classes_too():
    probs = np.zeros((5, H, W), np.float32)
    probs[0] = 1.0
    probs[:, 40:80, 30:70] = np.array([0.1, 0.4, 0.05, 0.3, 0.15])[:, None, None]  # A: 1, then 3, then 4
    probs[:, 40:80, 100:140] = np.array([0.05, 0.0, 0.9, 0.05, 0.0])[:, None, None]  # B: surely 2
    a, b = _inst(1, 30, 70, score=0.4), _inst(2, 100, 140, score=0.9)
    out = other_classes([a, b], probs, top_k=3, below=0.7, first_group=2)
    # A (under 0.7): itself and classes 3 and 4, one group, each scored by its mean probability; B as it was
    assert [(i.class_id, round(i.score, 2), i.group) for i in out] == [
        (1, 0.4, 2),
        (3, 0.3, 2),
        (4, 0.15, 2),
        (2, 0.9, -1),
    ]
    assert all(i.mask is a.mask and i.box == a.box for i in out[:3])
    assert other_classes([a, b], probs, top_k=1) == [a, b]
    # below = 1: every instance gets its alternatives
    assert [i.class_id for i in other_classes([b], probs, top_k=2)] == [2, 3]


def test_of_each_group_the_surest_detection_stays_and_the_ungrouped_all_stay():
    dets = [SimpleNamespace(s=s) for s in (0.2, 0.9, 0.5, 0.1, 0.3)]
    kept = surest_of_groups(dets, [-1, 0, 0, -1, 1], score=lambda d: d.s)
    assert kept == [dets[0], dets[1], dets[3], dets[4]]


def _inst(class_id, x0, x1, score=0.9):
    m = np.zeros((H, W), bool)
    m[40:80, x0:x1] = True
    return Instance(class_id, m, (x0, 40, x1, 80), score, int(m.sum()))


def test_a_segment_that_the_instances_already_cover_is_no_proposal():
    segs = depth_segments(_table_scene(), K, min_area=50)
    a_mask, a_box, a_area = next(sg for sg in segs if sg[1][0] == 30)
    probs = np.zeros((4, H, W), np.float32)
    probs[0] = 1.0
    probs[:, 40:80, 30:70] = np.array([0.1, 0.9, 0.0, 0.0])[:, None, None]
    probs[:, 50:90, 70:110] = np.array([0.1, 0.0, 0.9, 0.0])[:, None, None]
    assert [n.class_id for n in named_segments(segs, probs, 0.35)] == [1, 2]
    # an instance of any class that covers A (IoU >= 0.5; here its lower 25 rows, IoU 0.6) leaves A out
    half = a_mask.copy()
    half[:55] = False
    cover = Instance(3, half, (30, 55, 70, 80), 0.5, int(half.sum()))
    assert [n.class_id for n in named_segments(segs, probs, 0.35, [cover])] == [2]
    # A and B as one depth region (same depth): two sure instances, each most of it, cover it
    depth = _table_scene()
    depth[50:90, 70:110] += 0.04
    depth[40:80, 30:70] = depth[40:80, 30:70]  # unchanged: A's and B's surfaces now meet without a jump
    merged = [sg for sg in depth_segments(depth, K, min_area=50) if sg[2] > 2500]
    assert len(merged) == 1
    ia = Instance(1, a_mask, a_box, 0.9, a_area)
    b_mask = np.zeros((H, W), bool)
    b_mask[50:86, 70:110] = True  # IoU 0.45 with the region: neither instance covers it alone
    ib = Instance(2, b_mask, (70, 50, 110, 86), 0.9, int(b_mask.sum()))
    assert named_segments(merged, probs, 0.35, [ia, ib], top_k=2) == []
    unsure = [ia._replace(score=0.5), ib._replace(score=0.5)]  # a region split between two unsure labels
    assert len(named_segments(merged, probs, 0.35, unsure, top_k=2)) == 2


def test_one_detection_per_object_keeps_the_surer_of_two_close_ones():
    def det(obj_id, x, score):
        return SimpleNamespace(obj_id=obj_id, t_m2c=np.array([x, 0.0, 1.0]), score=score)

    dets = [det(1, 0.0, 0.4), det(1, 0.01, 0.9), det(1, 0.2, 0.3), det(2, 0.0, 0.5)]
    kept = one_per_object(dets, {1: 0.1, 2: 0.1}, score=lambda d: d.score)
    assert kept == [dets[1], dets[2], dets[3]]  # 1 cm apart (< 0.3 x 10 cm): one; 20 cm: another; other object


def test_the_pipeline_names_a_region_that_the_segnet_missed_by_the_fit_of_each_class():
    """The shipped checkpoint on the benchmark frame (8 objects, each with its own class): one SegNet instance is
    taken away and its depth segment is offered as every class, in one group. The pose stage keeps one
    detection of the group, of the object that is there, where the SegNet's instance put it."""
    from dataclasses import replace

    from node_harness import demo_checkpoint

    from model.inference.config import PipelineConfig
    from model.inference.depth_segments import mask_iou
    from model.inference.pipeline import PosePipeline
    from rgbd_pose.bench import bench_frame

    f, _ = bench_frame()
    pipe = PosePipeline.from_checkpoint(demo_checkpoint(), PipelineConfig(), "cpu")
    segnet = pipe.segment(f.rgb, f.depth_m, f.K)
    full, _ = pipe.estimate(f.rgb, f.depth_m, f.K, segnet)
    segments = [Instance(0, m, b, 0.0, a) for m, b, a in depth_segments(f.depth_m, f.K)]
    pairs = sorted(((mask_iou(i, sg), k, sg) for k, i in enumerate(segnet) for sg in segments), key=lambda x: -x[0])
    iou, k, seg = pairs[0]
    assert iou >= 0.8
    missed = segnet[k]
    group = [Instance(c, seg.mask, seg.box, 0.9, seg.area, 0) for c in range(1, len(pipe.obj_ids) + 1)]
    cfg = replace(pipe.cfg, depth_proposals=True, depth_proposal_classes=len(pipe.obj_ids))
    dets, _ = pipe.estimate(f.rgb, f.depth_m, f.K, segnet[:k] + segnet[k + 1 :] + group, config=cfg)
    from_group = [d for d in dets if d.box == seg.box]
    assert len(from_group) == 1 and from_group[0].obj_id == pipe.obj_ids[missed.class_id - 1]
    ref = next(d for d in full if d.obj_id == from_group[0].obj_id)
    diameter = pipe.diameters[missed.class_id - 1]
    assert np.linalg.norm(from_group[0].t_m2c - ref.t_m2c) < 0.1 * diameter
    assert "proposal_classes" in pipe.last_timings


def _close_pairs(dets, diameters) -> int:
    from model.inference.depth_segments import DUPLICATE_DIAMETERS

    return sum(
        a.obj_id == b.obj_id and np.linalg.norm(a.t_m2c - b.t_m2c) < DUPLICATE_DIAMETERS * diameters[a.obj_id]
        for i, a in enumerate(dets)
        for b in dets[i + 1 :]
    )


def test_on_a_frame_the_segnet_covers_depth_proposals_add_nothing_and_keep_one_pose_per_object():
    """The benchmark frame in distribution: every depth segment is one SegNet instance or touching ones that it
    proposes whole, so depth proposals add no pose estimate and no second pose of an object."""
    from dataclasses import replace

    from node_harness import demo_checkpoint

    from model.inference.config import PipelineConfig
    from model.inference.pipeline import PosePipeline
    from rgbd_pose.bench import bench_frame

    f, _ = bench_frame()
    pipe = PosePipeline.from_checkpoint(demo_checkpoint(), PipelineConfig(), "cpu")
    off = pipe.segment(f.rgb, f.depth_m, f.K)
    pipe.cfg = replace(pipe.cfg, depth_proposals=True, depth_proposal_classes=4)
    on = pipe.segment(f.rgb, f.depth_m, f.K)
    assert [(i.class_id, i.box) for i in on] == [(i.class_id, i.box) for i in off]
    diameters = dict(zip(pipe.obj_ids, pipe.diameters, strict=True))
    kept, _ = pipe.estimate(f.rgb, f.depth_m, f.K)
    assert len(kept) == len(off) and _close_pairs(kept, diameters) == 0


def test_instances_posed_as_their_probable_classes_keep_the_objects_the_segnet_named_right():
    """The benchmark frame in distribution (the SegNet names every object right): with instance_classes 3 each
    SegNet instance is a group of three classes, and the pose stage keeps, of each, the object that is there,
    where the plain pipeline poses it, one pose per object."""
    from dataclasses import replace

    from node_harness import demo_checkpoint

    from model.inference.config import PipelineConfig
    from model.inference.pipeline import PosePipeline
    from rgbd_pose.bench import bench_frame

    f, _ = bench_frame()
    pipe = PosePipeline.from_checkpoint(demo_checkpoint(), PipelineConfig(), "cpu")
    off = pipe.segment(f.rgb, f.depth_m, f.K)
    plain, _ = pipe.estimate(f.rgb, f.depth_m, f.K)
    pipe.cfg = replace(pipe.cfg, instance_classes=3)
    on = pipe.segment(f.rgb, f.depth_m, f.K)
    assert len(on) == 3 * len(off) and sorted({i.group for i in on}) == list(range(len(off)))
    assert [(i.class_id, i.box) for i in on if i.class_id in {j.class_id for j in off if j.box == i.box}] == [
        (i.class_id, i.box) for i in off
    ]
    kept, _ = pipe.estimate(f.rgb, f.depth_m, f.K)
    assert sorted(d.obj_id for d in kept) == sorted(d.obj_id for d in plain)
    diameters = dict(zip(pipe.obj_ids, pipe.diameters, strict=True))
    for d in kept:
        ref = next(p for p in plain if p.obj_id == d.obj_id)
        assert np.linalg.norm(d.t_m2c - ref.t_m2c) < 0.1 * diameters[d.obj_id]
    assert _close_pairs(kept, diameters) == 0 and "proposal_classes" in pipe.last_timings
