"""The node's ROS-free parts: approximate-time sync (message_filters semantics, and its reset when
stamps jump back), the newest-frame slot, rolling statistics, the parameter table against config/ and
the README, the working-size bound of a frame, and configure's errors for damaged checkpoints."""

import itertools
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from model.inference.sequence import select
from pose_node.params import PARAMS, check_value, markdown_table, topics_table
from pose_node.processing import FrameProcessor
from pose_node.sync import ApproximateTimeSync
from pose_node.worker import LatestSlot, RollingStats
from rgbd_pose.resources import config_file

MS = 1_000_000


class Collect:
    def __init__(self):
        self.sets = []

    def __call__(self, *msgs):
        self.sets.append(msgs)


def test_exact_stamps_fire_once_and_leave_the_queues():
    out = Collect()
    sync = ApproximateTimeSync(2, queue_size=5, slop_s=0.01, callback=out)
    assert not sync.add(0, 100 * MS, "rgb")
    assert sync.add(1, 100 * MS, "depth")
    assert out.sets == [("rgb", "depth")]
    assert sync.pending() == [0, 0]
    assert sync.stats.matched == 1


def test_skewed_stamps_inside_and_outside_slop():
    out = Collect()
    sync = ApproximateTimeSync(2, queue_size=5, slop_s=0.02, callback=out)
    sync.add(0, 1000 * MS, "rgb0")
    assert sync.add(1, 1012 * MS, "depth0")  # 12 ms skew < 20 ms slop
    sync.add(0, 2000 * MS, "rgb1")
    assert not sync.add(1, 2030 * MS, "depth1")  # 30 ms skew: never a set
    assert out.sets == [("rgb0", "depth0")]
    sync.configure(queue_size=5, slop_s=0.05)  # run-time change takes effect on the next arrival
    assert sync.add(1, 2031 * MS, "depth2")
    assert out.sets[-1] == ("rgb1", "depth2")


def test_nearest_stamp_wins_and_old_unmatched_messages_are_evicted_and_counted():
    out = Collect()
    sync = ApproximateTimeSync(2, queue_size=3, slop_s=0.02, callback=out)
    sync.add(1, 0 * MS, "d0")
    sync.add(1, 15 * MS, "d15")
    assert sync.add(0, 14 * MS, "r14")
    assert out.sets == [("r14", "d15")]
    for k in range(4):  # d0 stays queued (message_filters keeps older ones) until the queue overflows
        sync.add(1, (100 + 100 * k) * MS, f"d{k}")
    assert sync.stats.evicted == [0, 2]
    assert sync.pending() == [0, 3]


def test_zero_slop_matches_only_identical_stamps():
    out = Collect()
    sync = ApproximateTimeSync(2, queue_size=5, slop_s=0.0, callback=out)
    sync.add(0, 5 * MS, "a")
    assert not sync.add(1, 5 * MS + 1, "b")
    assert sync.add(1, 5 * MS, "c")
    assert out.sets == [("a", "c")]


def test_three_inputs_need_all_three():
    out = Collect()
    sync = ApproximateTimeSync(3, queue_size=5, slop_s=0.01, callback=out)
    sync.add(0, 0, "rgb")
    assert not sync.add(1, 2 * MS, "depth")
    assert sync.add(2, 4 * MS, "mask")
    assert out.sets == [("rgb", "depth", "mask")]


def test_stamps_jumping_back_empty_the_queues_so_the_restarted_stream_matches():
    out = Collect()
    sync = ApproximateTimeSync(2, queue_size=3, slop_s=0.01, callback=out, jump_s=1.0)
    ahead = 100_000 * MS
    for k in range(5):  # colour images whose depth never came fill the colour queue
        sync.add(0, ahead + k * 33 * MS, f"old{k}")
    assert sync.pending() == [3, 0]
    sync.add(0, 500 * MS, "rgb")  # the driver restarted: its clock starts over
    assert sync.stats.resets == 0 and sync.pending() == [3, 0] and sync.held() == [1, 0]  # one stamp: held aside
    assert sync.add(1, 500 * MS, "depth") and out.sets == [("rgb", "depth")]  # depth agrees: a restart
    assert sync.stats.resets == 1 and sync.pending() == [0, 0] and sync.stats.outliers == 0
    sync.add(0, 200 * MS, "late")  # 0.3 s back: out of order, not a restart
    assert sync.stats.resets == 1 and sync.pending() == [1, 0]


def test_one_outlier_stamp_is_dropped_and_the_messages_around_it_still_match():
    out, dropped = Collect(), []
    sync = ApproximateTimeSync(
        2, queue_size=10, slop_s=0.01, callback=out, jump_s=1.0, on_outlier=lambda *a: dropped.append(a)
    )
    year = 365 * 86400 * 1000 * MS
    t0 = 1_000_000 * MS
    sync.add(0, t0, "rgb0")
    assert sync.add(1, t0, "depth0")
    sync.add(0, t0 + 50 * MS, "rgb1")  # queued, waiting for its depth
    for k, far in enumerate((t0 + 20 * year, t0 - 3 * year)):  # years ahead, years back: each once
        assert not sync.add(1, far, f"bad{k}")
        assert sync.pending() == [1, 0] and sync.held() == [0, 1]
    assert sync.add(1, t0 + 50 * MS, "depth1")
    assert out.sets == [("rgb0", "depth0"), ("rgb1", "depth1")]
    assert sync.stats.outliers == 2 and sync.stats.resets == 0 and sync.held() == [0, 0]
    assert dropped == [(1, t0 + 20 * year, t0), (1, t0 - 3 * year, t0)]  # input, its stamp, the stream's


def test_one_set_with_every_stamp_corrupted_alike_is_no_restart():
    out = Collect()
    sync = ApproximateTimeSync(2, queue_size=10, slop_s=0.01, callback=out, jump_s=1.0, sustain=3)
    t0, far = 1_000_000 * MS, 50_000_000 * MS
    sync.add(0, t0, "rgb0")
    assert sync.add(1, t0, "depth0")
    assert not sync.add(0, far, "rgb-bad") and not sync.add(1, far, "depth-bad")  # two agreeing: held, no set
    assert sync.held() == [1, 1] and sync.stats.resets == 0
    sync.add(0, t0 + 50 * MS, "rgb1")
    assert sync.add(1, t0 + 50 * MS, "depth1")
    assert out.sets == [("rgb0", "depth0"), ("rgb1", "depth1")]
    assert sync.stats.outliers == 2 and sync.stats.resets == 0 and sync.held() == [0, 0]


def test_a_sustained_jump_on_one_input_resets_after_sustain_messages():
    out = Collect()
    sync = ApproximateTimeSync(2, queue_size=10, slop_s=0.01, callback=out, jump_s=1.0, sustain=3)
    t0, back = 1_000_000 * MS, 10_000 * MS
    sync.add(0, t0, "rgb-old")  # never matched: the stream it belonged to is gone
    for k in range(3):  # the colour driver restarted 990 s back; depth is silent
        sync.add(0, back + k * 33 * MS, f"rgb{k}")
        assert sync.stats.resets == (1 if k == 2 else 0)
    assert sync.pending() == [3, 0] and sync.held() == [0, 0] and sync.stats.outliers == 0
    assert sync.add(1, back + 33 * MS, "depth1") and out.sets == [("rgb1", "depth1")]


def test_a_stamp_that_moves_on_with_the_clock_is_no_outlier():
    """A paused camera (or bag) resumes: its stamp jumped ahead by about the time it was away."""
    out = Collect()
    sync = ApproximateTimeSync(2, queue_size=10, slop_s=0.01, callback=out, jump_s=1.0)
    s = 30_000 * MS
    sync.add(0, 0, "rgb0", now_ns=0)
    sync.add(1, 0, "depth0", now_ns=0)
    sync.add(0, s, "rgb1", now_ns=s - 200 * MS)  # 30 s later by both clocks
    assert sync.add(1, s, "depth1", now_ns=s) and sync.stats.outliers == 0 and sync.held() == [0, 0]
    sync.add(0, 3 * s, "rgb2", now_ns=s + 100 * MS)  # 60 s ahead 0.1 s later (more than jump_ahead_s): held
    assert sync.held() == [1, 0]


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="queue_size"):
        ApproximateTimeSync(2, queue_size=0, slop_s=0.1, callback=print)
    with pytest.raises(ValueError, match="slop"):
        ApproximateTimeSync(2, queue_size=1, slop_s=-1.0, callback=print)


def reference_message_filters(events, n, queue_size, slop):
    """Python message_filters.ApproximateTimeSynchronizer.add, restated as the oracle."""
    queues = [{} for _ in range(n)]
    fired = []
    for idx, stamp, msg in events:
        q = queues[idx]
        q[stamp] = msg
        while len(q) > queue_size:
            del q[min(q)]
        if stamp not in q:
            continue
        others = [queues[j] for j in range(n) if j != idx]
        stamps = []
        for oq in others:
            near = sorted((abs(s - stamp), s) for s in oq if abs(s - stamp) <= slop)
            if not near:
                break
            stamps.append([s for _, s in near])
        else:
            for combo in itertools.product(*stamps):
                vv = list(combo)
                vv.insert(idx, stamp)
                if max(vv) - min(vv) < slop or max(vv) == min(vv):
                    fired.append(tuple(queues[j].pop(s) for j, s in enumerate(vv)))
                    break
    return fired


@settings(max_examples=150, deadline=None)
@given(
    st.lists(st.tuples(st.integers(0, 2), st.integers(0, 60)), min_size=1, max_size=40),
    st.integers(1, 6),
    st.integers(0, 8),
    st.integers(2, 3),
)
def test_matches_message_filters_on_random_streams(raw, queue_size, slop_ms, n):
    events = [(i % n, t * MS, f"{i % n}@{t}#{k}") for k, (i, t) in enumerate(raw)]
    out = Collect()
    sync = ApproximateTimeSync(n, queue_size=queue_size, slop_s=slop_ms / 1000, callback=out)
    for idx, stamp, msg in events:
        sync.add(idx, stamp, msg)
    assert out.sets == reference_message_filters(events, n, queue_size, slop_ms * MS)


def test_sync_is_thread_safe():
    out = Collect()
    sync = ApproximateTimeSync(2, queue_size=1000, slop_s=0.0, callback=out)

    def feed(i):
        for t in range(500):
            sync.add(i, t * MS, (i, t))

    threads = [threading.Thread(target=feed, args=(i,)) for i in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(out.sets) == 500 and all(a[1] == b[1] for a, b in out.sets)


def test_latest_slot_keeps_the_newest_and_counts_drops():
    slot = LatestSlot()
    slot.put(1)
    slot.put(2)
    slot.put(3)
    assert slot.take(0.1) == 3
    assert slot.dropped == 2
    assert slot.take(0.01) is None
    slot.close()
    assert slot.take(5.0) is None  # closed: returns at once


def test_rolling_stats_rate_and_percentiles():
    s = RollingStats(window=10)
    for k in range(11):
        s.add(0.010 + 0.001 * k, now=100.0 + k / 30)
    summary = s.summary(now=100.0 + 10 / 30)
    assert summary["rate_hz"] == pytest.approx(30.0, rel=1e-6)
    assert 10.0 < summary["latency_p50_ms"] < summary["latency_p95_ms"] <= 20.0
    assert s.summary(now=200.0)["rate_hz"] == 0.0  # stalled
    assert RollingStats().summary()["latency_p50_ms"] is None


# ---- parameters ----


def test_parameter_values_are_checked_with_reasons():
    assert check_value("max_sigma", 0.3) is None
    assert "write 1.0" in check_value("max_sigma", 1)
    assert "outside" in check_value("max_sigma", 1.5)
    assert "one of" in check_value("device", "tpu")
    assert "must be a int" in check_value("min_points", 3.0) or "must be" in check_value("min_points", 3.0)
    assert check_value("use_sim_time", True) is None  # not ours
    assert check_value("tf_prefix", "robot1/rgbd_pose/") is None and check_value("tf_prefix", "") is None
    assert "does not start with /" in check_value("tf_prefix", "/rgbd_pose/")
    assert "letters, digits" in check_value("tf_prefix", "my frame ")


def test_every_default_is_valid_and_the_yaml_is_the_tables():
    from pose_node.params import params_yaml

    for p in PARAMS:
        assert check_value(p.name, p.default) is None, p.name
    text = config_file("pose_node.yaml").read_text()
    assert text == params_yaml(), "config/pose_node.yaml is stale: run scripts/generate_params.py"
    data = yaml.safe_load(text)
    values = data["/**"]["ros__parameters"]
    names = {p.name for p in PARAMS}
    assert set(values) == names, set(values) ^ names  # the file lists them all (README), no unknown one
    for p in PARAMS:
        assert values[p.name] == p.default and check_value(p.name, values[p.name]) is None, p.name


def test_the_node_defaults_are_the_dataclasses_and_every_pipeline_field_is_a_parameter():
    """One source per setting: PipelineConfig / PublishThresholds / InferenceOptions hold the defaults."""
    from dataclasses import fields

    from model.inference.config import ICP_MODES, InferenceOptions, PipelineConfig
    from model.inference.publish import PublishThresholds
    from pose_node.params import BY_NAME, default_params, inference_options, pipeline_config, publish_thresholds

    get = default_params()
    assert pipeline_config(get) == PipelineConfig()
    assert publish_thresholds(get) == PublishThresholds() and inference_options(get) == InferenceOptions()
    internal = {"seed", "refine_model_points"}  # not node parameters: fixed for reproducible poses and cost
    set_by = {p.sets.split(".")[1] for p in PARAMS if p.sets and p.sets.startswith("pipeline.")}
    assert set_by | internal == {f.name for f in fields(PipelineConfig)}
    assert BY_NAME["icp_mode"].choices == ICP_MODES
    # a parameter reaches its field: every numeric or boolean one, at a value other than its default
    pipeline = [p for p in PARAMS if p.sets and p.sets.startswith("pipeline.")]
    switches = [p for p in pipeline if isinstance(p.default, bool)]
    numeric = [p for p in pipeline if isinstance(p.default, (int, float)) and p not in switches]
    assert len(numeric) + len(switches) == len(set_by) - 1  # all but icp_mode (a string, checked by its choices)
    for p in numeric:
        other = p.range[0] if p.default != p.range[0] else p.range[1]
        cfg = pipeline_config(default_params({p.name: type(p.default)(other)}))
        assert getattr(cfg, p.sets.split(".")[1]) == type(p.default)(other), p.name
    for p in switches:
        assert getattr(pipeline_config(default_params({p.name: not p.default})), p.sets.split(".")[1]) is not p.default


def test_the_paper_preset_is_the_papers_pose_stage():
    from model.inference.config import PipelineConfig

    paper, shipped = PipelineConfig.paper(), PipelineConfig()
    assert not paper.refines and paper.depth_gate == 0 and paper.size_gate == 0 and paper.twin_steps == 0
    assert shipped.refines and shipped.icp_mode == "plane"
    assert (paper.seg_min_conf, paper.vote_hyps_per_round) == (shipped.seg_min_conf, shipped.vote_hyps_per_round)
    assert PipelineConfig.paper(icp_iters=3).icp_iters == 3


def test_the_docs_document_every_parameter():
    root = Path(__file__).resolve().parents[1]
    node_md = (root / "docs" / "node.md").read_text()
    assert markdown_table() in node_md, "docs/node.md's parameter table is stale: run scripts/generate_params.py"
    readme = (root / "README.md").read_text()
    assert topics_table() in readme, "README input table is stale: paste pose_node.params.topics_table()"


def test_select_publishes_only_detections_passing_every_threshold():
    from types import SimpleNamespace

    from pose_node.params import default_params, publish_thresholds

    def det(sigma=0.1, ratio=0.9, score=0.95, degenerate=False, confidence=0.9):
        return SimpleNamespace(
            class_idx=0, sigma=sigma, inlier_ratio=ratio, seg_score=score, degenerate=degenerate, confidence=confidence
        )

    duck = [SimpleNamespace(name="duck", obj_id=1)]
    limits = publish_thresholds(default_params())

    def pick(dets):
        return select(dets, duck, {"duck": 1}, limits)

    good, unsure, doubtful = det(sigma=0.05, confidence=0.8), det(score=0.4), det(confidence=0.3)
    dets = [det(sigma=0.6), det(ratio=0.1), unsure, det(degenerate=True), doubtful, good]
    (r,) = pick(dets)
    assert r.selected == [good] and len(r.detections) == 6 and r.rejected is None
    (r,) = pick([unsure])
    assert r.selected == [] and r.rejected == "segmentation score 0.40 < min_seg_score 0.6"
    (r,) = pick([doubtful])
    assert r.selected == [] and r.rejected == "confidence 0.30 < min_confidence 0.5"
    limits = publish_thresholds(default_params({"min_seg_score": 0.3, "min_confidence": 0.0}))
    assert pick(dets)[0].selected == [unsure, good, doubtful]  # most confident first
    nan = float("nan")
    no_model = [det(sigma=0.2, confidence=nan), det(sigma=0.05, confidence=nan)]
    assert pick(no_model)[0].selected == no_model[::-1]  # without one: lowest sigma first


def test_configure_needs_a_confidence_model_when_min_confidence_is_set(tmp_path):
    from pose_node.params import default_params

    shipped = Path(__file__).resolve().parents[1] / "checkpoints" / "demo"
    for f in ("pose.pt", "seg.pt"):
        (tmp_path / f).symlink_to(shipped / f)
    with pytest.raises(RuntimeError, match=r"has no confidence\.json.*min_confidence:=0"):
        FrameProcessor(default_params({"checkpoint": str(tmp_path), "device": "cpu"}))
    proc = FrameProcessor(default_params({"checkpoint": str(tmp_path), "device": "cpu", "min_confidence": 0.0}))
    assert proc.pipeline.confidence is None
    assert FrameProcessor(default_params({"checkpoint": str(shipped), "device": "cpu"})).pipeline.confidence


def test_the_node_publishes_at_the_checkpoint_s_chosen_thresholds_unless_a_parameter_gives_one(tmp_path):
    from model.inference.publish import PUBLISH_FILE, write_chosen_thresholds
    from pose_node.params import check_value, default_params

    shipped = Path(__file__).resolve().parents[1] / "checkpoints" / "demo"
    for f in ("pose.pt", "seg.pt", "confidence.json"):
        (tmp_path / f).symlink_to(shipped / f)
    plain = FrameProcessor(default_params({"checkpoint": str(tmp_path), "device": "cpu"}))
    limits = plain.publish_limits()
    assert (limits.min_seg_score, limits.min_confidence) == (0.6, 0.5)
    assert plain.thresholds_note() == "publishes at min_seg_score 0.6 (default), min_confidence 0.5 (default)"
    write_chosen_thresholds(tmp_path, {"min_seg_score": 0.0, "min_confidence": 0.7}, {"split": "val"})
    proc = FrameProcessor(default_params({"checkpoint": str(tmp_path), "device": "cpu"}))
    limits = proc.publish_limits()
    assert (limits.min_seg_score, limits.min_confidence) == (0.0, 0.7)
    assert (
        proc.thresholds_note() == f"publishes at min_seg_score 0 ({PUBLISH_FILE}), min_confidence 0.7 ({PUBLISH_FILE})"
    )
    mine = FrameProcessor(default_params({"checkpoint": str(tmp_path), "device": "cpu", "min_seg_score": 0.4}))
    assert (mine.publish_limits().min_seg_score, mine.publish_limits().min_confidence) == (0.4, 0.7)
    assert check_value("min_seg_score", -0.5) and "checkpoint" in check_value("min_confidence", -0.2)
    assert check_value("min_seg_score", -1.0) is None and check_value("min_confidence", 0.0) is None
    (tmp_path / PUBLISH_FILE).write_text('{"min_seg_score": 2}')
    with pytest.raises(RuntimeError, match=rf"{PUBLISH_FILE}: min_seg_score must be a number"):
        FrameProcessor(default_params({"checkpoint": str(tmp_path), "device": "cpu"}))


def test_working_frame_keeps_every_point_where_the_scaled_intrinsics_project_it():
    import numpy as np

    from model.inference.crops import working_frame, working_size

    assert working_size(640, 480, 1280 * 960) == (640, 480)
    assert working_size(4000, 3000, 1280 * 960) == (1280, 960)
    w, h = working_size(1920, 1080, 1280 * 960)
    assert w * h <= 1280 * 960 and abs(w / h - 1920 / 1080) < 0.01
    rng = np.random.default_rng(0)
    K = np.array([[3000.0, 0.0, 2010.0], [0.0, 2990.0, 1490.0], [0.0, 0.0, 1.0]])
    depth = np.zeros((3000, 4000), np.float32)
    gu, gv = np.meshgrid(np.arange(200.0, 3800.0, 400.0), np.arange(200.0, 2800.0, 400.0))
    u, v = (gu + rng.uniform(-50, 50, gu.shape)).ravel(), (gv + rng.uniform(-50, 50, gv.shape)).ravel()
    z = rng.uniform(0.5, 1.0, u.size)
    P = np.c_[(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z]  # points seen at (u, v)
    for ui, vi, z in zip(u, v, P[:, 2], strict=True):  # a 13 x 13 px patch of constant depth around each point
        depth[int(vi) - 6 : int(vi) + 7, int(ui) - 6 : int(ui) + 7] = z
    rgb = np.zeros((3000, 4000, 3), np.uint8)
    small = working_frame(rgb, depth, K, 1280 * 960)
    assert small.rgb.shape == (960, 1280, 3) and small.depth_m.shape == (960, 1280) and small.scale == 0.32
    uv2 = (small.K @ P.T).T
    u2, v2 = uv2[:, 0] / uv2[:, 2], uv2[:, 1] / uv2[:, 2]
    np.testing.assert_allclose(u2, (u + 0.5) * 0.32 - 0.5, atol=1e-9)  # pixel centres aligned
    np.testing.assert_allclose(v2, (v + 0.5) * 0.32 - 0.5, atol=1e-9)
    np.testing.assert_array_equal(
        small.depth_m[np.round(v2).astype(int), np.round(u2).astype(int)], P[:, 2].astype(np.float32)
    )  # depth sampled, never averaged
    same = working_frame(rgb[:480, :640], depth[:480, :640], K, 1280 * 960)
    assert same.scale == 1.0 and same.depth_m is not None and same.depth_m.shape == (480, 640)


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))  # creates the marker file if it is ever unpickled


@pytest.mark.parametrize(
    "damage",
    [
        "truncated pose.pt",
        "garbage seg.pt",
        "pickled code in pose.pt",
        "truncated confidence.json",
        "confidence.json of other features",
    ],
)
def test_configure_names_a_damaged_or_unsafe_checkpoint_file(tmp_path, damage):
    import json

    import torch

    from pose_node.params import default_params

    shipped = Path(__file__).resolve().parents[1] / "checkpoints" / "demo"
    for f in ("pose.pt", "seg.pt", "confidence.json"):
        (tmp_path / f).write_bytes((shipped / f).read_bytes())
    marker = tmp_path / "pwned"
    if damage == "truncated pose.pt":
        data = (tmp_path / "pose.pt").read_bytes()
        (tmp_path / "pose.pt").write_bytes(data[: len(data) // 3])
        want = r"pose\.pt: unreadable .*truncated or corrupted"
    elif damage == "garbage seg.pt":
        (tmp_path / "seg.pt").write_bytes(bytes(range(256)) * 64)
        want = r"seg\.pt: unreadable .*truncated or corrupted"
    elif damage == "pickled code in pose.pt":
        torch.save({"format": "rgbd_pose/pose-net@1", "payload": _Exploit(str(marker))}, tmp_path / "pose.pt")
        want = r"pose\.pt: refused: not a safe \(weights-only\) checkpoint"
    elif damage == "truncated confidence.json":
        text = (tmp_path / "confidence.json").read_text()
        (tmp_path / "confidence.json").write_text(text[: len(text) // 2])
        want = r"confidence\.json: not valid JSON, truncated or corrupted"
    else:
        d = json.loads((tmp_path / "confidence.json").read_text())
        d["features"] = ["seg_score", "colour_of_the_sky"]
        (tmp_path / "confidence.json").write_text(json.dumps(d))
        want = r"confidence\.json: not a confidence model.*colour_of_the_sky"
    with pytest.raises(Exception, match=want):
        FrameProcessor(default_params({"checkpoint": str(tmp_path), "device": "cpu"}))
    assert not marker.exists()


def test_a_large_frame_gives_the_poses_of_the_same_scene_at_camera_size():
    import cv2
    import numpy as np
    from node_harness import frame_messages

    from model.inference.crops import scale_intrinsics
    from pose_node.params import default_params
    from rgbd_pose.bench import bench_frame

    f, _ = bench_frame()
    proc = FrameProcessor(default_params({"device": "cpu"}))
    small = proc(*frame_messages(f, 1))
    H, W = f.depth_m.shape
    big = SimpleNamespace(
        rgb=cv2.resize(f.rgb, (4 * W, 4 * H), interpolation=cv2.INTER_LINEAR),
        depth_m=cv2.resize(f.depth_m, (4 * W, 4 * H), interpolation=cv2.INTER_NEAREST_EXACT),
        K=scale_intrinsics(f.K, 4.0, 4.0),
    )  # 2560 x 1920, scaled back to 1280 x 960
    large = proc(*frame_messages(big, 1))
    assert small.working_scale == 1.0 and large.working_scale == pytest.approx(1280 / 2560)
    t_small = {r.name: r.selected[0].t_m2c for r in small.objects if r.selected}
    t_large = {r.name: r.selected[0].t_m2c for r in large.objects if r.selected}
    common = sorted(set(t_small) & set(t_large))
    assert len(common) >= 5, (sorted(t_small), sorted(t_large))
    assert np.median([np.linalg.norm(t_small[n] - t_large[n]) for n in common]) < 0.005


def test_health_names_causes_levels_and_silent_topics():
    from collections import Counter

    from msg_adapters.errors import StepError
    from pose_node.health import cause_of, input_status, silence_note, stale_reports, sync_notes
    from pose_node.processing import InputProblem

    assert cause_of(InputProblem("frame_too_old", "old", level="WARN")) == ("frame_too_old", "WARN")
    assert cause_of(StepError("step")) == ("StepError", "ERROR")
    assert cause_of(KeyError("x")) == ("internal_error", "ERROR")
    assert input_status(Counter(), {}).level == "OK"
    warn = input_status(Counter(frame_too_old=2), {"frame_too_old": ("WARN", "stamped 5000 ms ago")})
    assert warn.level == "WARN" and warn.values == {"rejected_frame_too_old": 2} and "x2: stamped" in warn.message
    both = input_status(
        Counter(frame_too_old=1, StepError=3), {"frame_too_old": ("WARN", "a"), "StepError": ("ERROR", "b")}
    )
    assert both.level == "ERROR" and both.message.startswith("StepError x3")
    topics = ["/rgb", "/depth"]
    assert sync_notes([5, 5], 3, (3, 10), topics, 0.02) == []  # nothing new arrived
    assert "do not synchronise within sync_slop=0.02" in sync_notes([7, 6], 3, (3, 10), topics, 0.02)[0]
    assert sync_notes([7, 0], 0, (0, 5), topics, 0.02) == ["nothing received on /depth"]
    assert sync_notes([7, 7], 5, (3, 10), topics, 0.02) == []  # matched meanwhile
    assert silence_note(10.0, 1.9, {}, topics, 2.0) is None
    note = silence_note(10.0, 3.0, {"/rgb": 9.5, "/depth": 6.0}, [*topics, "/info"], 2.0)
    assert note.startswith("no input: no synchronised frame for 3.0 s")
    assert "/depth (silent for 4.0 s)" in note and "/info (nothing since activation)" in note and "/rgb" not in note
    assert "every topic publishes" in silence_note(10.0, 3.0, {"/rgb": 9.9, "/depth": 9.9}, topics, 2.0)
    from pose_node.health import Status

    (s,) = stale_reports([Status("duck", "OK", "published 1 of 1", {"sigma": 0.1})], 3.0)
    assert s.level == "WARN" and s.message == "no input for 3.0 s (last frame: published 1 of 1)" and not s.values


def test_object_reports_say_published_not_published_low_confidence_or_skipped():
    from types import SimpleNamespace

    from model.inference.sequence import ObjectResult
    from pose_node.health import object_reports

    def det(sigma=0.05, ratio=0.9):
        return SimpleNamespace(
            sigma=sigma,
            inlier_ratio=ratio,
            inlier_count=90,
            valid_points=400,
            anchor=3,
            seg_score=0.9,
            fit_residual_m=0.002,
            from_twin=False,
            confidence=0.8,
        )

    objects = [
        ObjectResult(SimpleNamespace(name="duck", obj_id=1), [det()], [det()]),
        ObjectResult(SimpleNamespace(name="mug", obj_id=2), [det(sigma=0.7)], [], "sigma 0.700 > max_sigma 0.5"),
        ObjectResult(SimpleNamespace(name="lego", obj_id=3), [det(sigma=0.3)], [det(sigma=0.3)]),
        ObjectResult(SimpleNamespace(name="torus", obj_id=4), [], []),
    ]
    skipped = [
        SimpleNamespace(obj_id=4, reason="12 valid depth points, fewer than min_points 30"),
        SimpleNamespace(obj_id=9, reason="not published by this node"),
    ]
    out = SimpleNamespace(objects=objects, skipped=skipped)
    r = {s.name: s for s in object_reports(out, {1: "duck", 2: "mug", 3: "lego", 4: "torus"}, 0.15, 0.5)}
    assert r["duck"].level == "OK" and r["duck"].message == "published 1 of 1" and r["duck"].values["anchor"] == 3
    assert r["mug"].level == "WARN" and r["mug"].message == "not published: sigma 0.700 > max_sigma 0.5"
    assert r["lego"].level == "WARN" and "low confidence (sigma 0.300" in r["lego"].message
    assert r["torus"].message.startswith("skipped: 12 valid depth points") and set(r) == {
        "duck",
        "mug",
        "lego",
        "torus",
    }


def test_release_free_memory_gives_freed_heap_pages_back():
    import os
    import sys

    from pose_node.worker import _MALLOC_TRIM, release_free_memory
    from rgbd_pose.soak import proc_rss_mb

    if not sys.platform.startswith("linux"):
        pytest.skip("malloc_trim is glibc's; elsewhere release_free_memory does nothing")
    assert _MALLOC_TRIM is not None, "glibc's malloc_trim was not found"
    blocks = [bytearray(100_000) for _ in range(3000)]  # 300 MB of heap chunks, below the mmap threshold
    keep = blocks[::100]  # a few stay alive across the heap: freeing the rest cannot shrink its top
    del blocks
    before = proc_rss_mb(os.getpid())
    release_free_memory()
    after = proc_rss_mb(os.getpid())
    assert before - after > 100, (before, after)
    del keep


def test_frame_requests_answer_only_calls_made_before_the_frame_was_synchronised():
    from pose_node.worker import FrameRequests

    reqs = FrameRequests()
    got = {}
    t = threading.Thread(target=lambda: got.setdefault("a", reqs.wait(5.0, now=10.0)))
    t.start()
    assert wait_until(lambda: reqs.wanted(10.0))
    assert not reqs.wanted(9.9)  # a frame synchronised before the call is not the one it waits for
    reqs.answer(9.9, True, "too early")
    assert t.is_alive()
    reqs.answer(10.5, True, "frame 10.5")
    t.join(2.0)
    assert got["a"] == (True, "frame 10.5") and not reqs.wanted(100.0)
    assert reqs.wait(0.05, now=20.0) is None and not reqs.wanted(100.0)  # timed out, and forgotten
    t = threading.Thread(target=lambda: got.setdefault("b", reqs.wait(5.0, now=30.0)))
    t.start()
    assert wait_until(lambda: reqs.wanted(30.0))
    reqs.answer(float("inf"), False, "the node was deactivated")
    t.join(2.0)
    assert got["b"] == (False, "the node was deactivated")


def wait_until(cond, timeout=2.0):
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_the_track_parameters_reach_the_tracker_and_are_validated():
    from model.inference.tracker import TrackConfig
    from pose_node.params import PARAMS, default_params, track_config

    assert track_config(default_params()) == TrackConfig()
    track = [p for p in PARAMS if p.sets and p.sets.startswith("track.")]
    assert {p.name for p in track} == {
        "track_icp_iters",
        "track_max_residual",
        "track_min_inlier_fraction",
        "track_normal_gate_deg",
    }
    for p in track:
        other = p.range[0] if p.default != p.range[0] else p.range[1]
        assert getattr(track_config(default_params({p.name: type(p.default)(other)})), p.sets.split(".")[1]) == other
    assert "outside" in check_value("track_max_residual", 0.5)
    assert "not one of" in check_value("mode", "follow")
    assert "outside" in check_value("redetect_period_s", 0.0)


def test_each_parameter_is_named_as_the_field_it_sets():
    """A parameter and its config field agree: the same name, or the field behind a tracking prefix."""
    from pose_node.params import PARAMS

    set_by = [p for p in PARAMS if p.sets]
    assert len(set_by) > 20
    for p in set_by:
        owner, field = p.sets.split(".", 1)
        assert p.name == (f"track_{field}" if owner == "track" else field), p.name
