"""pose_node/processing.py in mode track with the background detector: tracked frames never wait for a
detection, a finished one is merged into the tracks on a later frame, a reset discards a stale one, and a
failing one is reported while the tracks go on. The shipped checkpoint on a synthetic scene."""

import os
import signal
import threading

import numpy as np
import pytest
from node_harness import demo_checkpoint, frame_messages, synthetic_scenes

from pose_node.params import default_params
from pose_node.processing import FrameProcessor

OPEN = {"min_confidence": 0.0, "max_sigma": 1.0, "min_inlier_ratio": 0.0, "min_seg_score": 0.0}


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    ds = synthetic_scenes(tmp_path_factory.mktemp("track_mode"), scenes=1, images=1)
    return ds.frame(*ds.frames()[0]), ds.gt(*ds.frames()[0])


def _processor(thresholds=OPEN, **params):
    # every frame here is the same view: without the still gate (scene_change), so that the period alone decides
    params.setdefault("redetect_still_period_s", params.get("redetect_period_s", 2.0))
    get = default_params({"checkpoint": str(demo_checkpoint()), "device": "cpu", **thresholds, **params})
    return FrameProcessor(get)


def _run(proc, frame, stamp_s):
    return proc(*frame_messages(frame[0], int(stamp_s * 1e9)))


def _ids(out):
    return sorted((r.name, i) for r in out.objects for i in r.ids)


@pytest.mark.parametrize("in_child", [True, False], ids=["child process", "thread"])
def test_tracked_frames_go_on_while_the_detector_works_and_its_result_is_merged(frame, in_child):
    proc = _processor(redetect_period_s=0.05, background_detection=True, detector_process=in_child)
    gate, detect = threading.Event(), proc._detect_job
    proc._detect_job = lambda job, check: (gate.wait(60), detect(job, check))[1]  # held until the test says
    try:
        first = _run(proc, frame, 1.0)
        assert not first.tracked and len(_ids(first)) >= 2  # the first frame: detected on the frame path
        outs = [_run(proc, frame, 1.0 + k / 30) for k in range(1, 5)]
        # every one tracked while the detection handed over on the second frame is still running
        assert all(o.tracked and not o.merged for o in outs) and proc._background.busy
        # a track lost on the way (this scene's bunny is detected 3 cm off) is dropped; the others keep their ids
        held = set(_ids(outs[0]))
        assert len(held) >= 2 and held <= set(_ids(first)) and all(set(_ids(o)) == held for o in outs)
        gate.set()
        assert proc._background.wait_idle(120)
        merged = _run(proc, frame, 1.2)
        assert merged.tracked and merged.merged and merged.detector_error is None
        assert held <= set(_ids(merged))  # the same instances keep their ids
        # a right track keeps its pose (the detection agreed, or the track's pose won its verification), tracked on
        right = 0
        for a, b in zip(outs[-1].objects, merged.objects, strict=True):
            gt = [g for g in frame[1] if g.obj_id == a.obj_id]
            if a.pose is not None and gt and np.linalg.norm(a.pose.t_m2c - gt[0].t_m2c) < 0.005:
                assert b.pose is not None and np.linalg.norm(a.pose.t_m2c - b.pose.t_m2c) < 5e-4, a.name
                right += 1
        assert right >= 2
    finally:
        gate.set()
        proc.close()


def test_a_reset_discards_the_running_detection_and_detects_on_the_frame_path(frame):
    proc = _processor(redetect_period_s=0.05, background_detection=True)
    gate, detect = threading.Event(), proc._detect_job
    proc._detect_job = lambda job, check: (gate.wait(60), detect(job, check))[1]
    try:
        _run(proc, frame, 1.0)
        assert _run(proc, frame, 1.1).tracked and proc._background.busy
        assert proc.request_reset() >= 2
        after = _run(proc, frame, 1.2)
        assert not after.tracked  # detected on this frame
        gate.set()
        assert proc._background.wait_idle(120)
        nxt = _run(proc, frame, 1.21)
        assert nxt.tracked and not nxt.merged  # the stale detection was dropped
    finally:
        gate.set()
        proc.close()


def test_a_failing_background_detection_is_reported_and_the_tracks_go_on(frame):
    proc = _processor(redetect_period_s=0.05, background_detection=True)

    def broken(job, check):
        raise RuntimeError("out of memory in the segmentation")

    proc._detect_job = broken
    try:
        first = _run(proc, frame, 1.0)
        assert _run(proc, frame, 1.1).tracked
        assert proc._background.wait_idle(30)
        out = _run(proc, frame, 1.13)
        assert out.tracked and out.detector_error == "RuntimeError: out of memory in the segmentation"
        assert out.objects and set(_ids(out)) <= set(_ids(first))
    finally:
        proc.close()


def test_the_detector_process_gives_the_poses_this_process_gives(frame):
    from model.inference.sequence import Request
    from pose_node.background import DetectorProcess, DetectorSpec
    from pose_node.params import inference_options, pipeline_config

    proc = _processor()
    get = proc.get
    here = proc.pipeline.estimate(frame[0].rgb, frame[0].depth_m, frame[0].K)[0]
    spec = DetectorSpec(str(proc.pipeline.checkpoint), pipeline_config(get), "cpu", inference_options(get), 1)
    child = DetectorProcess(spec)
    try:
        classes = {i + 1 for i in range(len(proc.pipeline.objects))}
        there, _ = child.detect(
            Request(frame[0].rgb, frame[0].depth_m, frame[0].K, pipeline_config(get), classes, 64, [], 0.5)
        )
        assert child.pid is not None and child.pid != os.getpid()
    finally:
        child.close()
    assert len(there) == len(here) >= 2
    for a, b in zip(sorted(here, key=lambda d: d.obj_id), sorted(there, key=lambda d: d.obj_id), strict=True):
        assert a.obj_id == b.obj_id
        assert np.allclose(a.t_m2c, b.t_m2c, atol=1e-5) and np.allclose(a.R_m2c, b.R_m2c, atol=1e-4)


def test_a_detector_process_that_dies_fails_one_detection_and_the_next_starts_another(frame):
    proc = _processor(redetect_period_s=0.05, background_detection=True)  # detector_process: the default
    try:
        _run(proc, frame, 1.0)
        assert _run(proc, frame, 1.1).tracked
        assert proc._background.wait_idle(120)
        assert _run(proc, frame, 1.13).merged  # the child loaded the pipeline and detected
        child = proc._detector_process
        os.kill(child.pid, signal.SIGKILL)
        child._proc.wait(10)
        assert _run(proc, frame, 1.2).tracked  # hands the dead child a frame
        assert proc._background.wait_idle(30)
        failed = _run(proc, frame, 1.23)
        assert failed.tracked and "detector process ended" in failed.detector_error and failed.objects
        assert _run(proc, frame, 1.3).tracked  # the next one starts a new child
        assert proc._background.wait_idle(120)
        again = _run(proc, frame, 1.33)
        assert again.merged and again.detector_error is None and child.starts == 2
    finally:
        proc.close()
    assert proc._detector_process is None


def test_without_background_detection_a_due_detection_runs_on_the_frame_path(frame):
    proc = _processor({}, redetect_period_s=0.05, background_detection=False)  # the default thresholds: no track lost
    try:
        _run(proc, frame, 1.0)
        assert _run(proc, frame, 1.02).tracked  # within the period
        again = _run(proc, frame, 1.1)
        assert not again.tracked and proc._background is None  # due: detected here, no thread started
    finally:
        proc.close()


def test_tracks_follow_an_orbiting_camera_as_well_as_a_detection_on_every_frame(tmp_path):
    """A rendered orbit (20 degrees/s, 30 Hz, Gaussian depth noise; a seed no other test or benchmark uses),
    the same frames in both modes: the tracks hold on every frame after the first, without a flip or an id
    change, and are right (ADD(-S) < 0.1 d) as often as detection is on each frame (measured: 100% against 99%;
    the method before, point-to-point on the 2 cm region without the prediction, 74%)."""
    from dataclasses import replace

    from node_harness import DEMO_OBJECTS

    from model.inference.pipeline import PosePipeline
    from model.offline.bop import BopDataset
    from model.offline.synth import SynthConfig, generate
    from rgbd_pose.bench import tracking_run

    cfg = replace(
        SynthConfig(),
        objects_per_scene=(5, 5),
        distractors=(0, 0),
        trajectory="orbit",
        depth_model="gaussian",
        elevation_deg=(40.0, 60.0),
    )
    generate(DEMO_OBJECTS, tmp_path, 1, 24, seed=991, workers=1, cfg=cfg, progress=False)
    ds = BopDataset(tmp_path, "train")
    seq = [(ds.frame(s, i), ds.gt(s, i)) for s, i in ds.frames()]
    ckpt = demo_checkpoint()
    objects = {o.obj_id: o for o in PosePipeline.from_checkpoint(ckpt).objects}
    detect = tracking_run(ckpt, seq, objects, {"mode": "detect", "device": "cpu"}, noise=False)
    track = tracking_run(ckpt, seq, objects, {"mode": "track", "device": "cpu"}, noise=False)
    assert track["frames_tracked"] == len(seq) - 1 and track["tracks_lost"] == 0, track
    assert track["flips"] == 0 and track["id_changes"] == 0, track
    assert track["followed_poses"] >= 2 * len(seq)
    assert track["add_s_right_fraction"] >= detect["add_s_right_fraction"] - 0.05, (track, detect)
