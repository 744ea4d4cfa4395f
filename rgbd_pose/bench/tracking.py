"""``tracking``: track mode against detect mode on a static scene and moving-camera sequences."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from model.offline.sequence_metrics import FollowedPose, SequenceScore

from ..resources import cache_dir
from .fixtures import (
    HELD_OUT_TABLE_VIEWS,
    bench_frame_messages,
    noisy_frame,
    table_view,
    table_view_at,
    tracking_sequence,
)
from .timing import summary


def tracking_run(
    ckpt, sequence, objects, params: dict, noise: bool = True, seed: int = 0, pace_hz: float | None = None
) -> dict:
    """A sequence of (frame, its BOP ground truth) at 30 Hz through FrameProcessor (the node's frame path,
    from messages) with pose_node ``params``, with fresh sensor noise per frame when ``noise``: per-frame
    cost, and per followed instance (``~/<object>/pose``) the frame-to-frame jitter, flips (a turn of more
    than 30 degrees between two frames to a symmetric equivalent of the last pose, within 15 degrees of it),
    other turns of more than 30 degrees (``pose_switches``: to a pose that is not equivalent, a correction or
    an error), id changes and the fraction right by ADD(-S) < 0.1 d (model/offline/sequence_metrics.py).
    ``pace_hz``: frame k is not processed before k / pace_hz s after the first (a camera's pace, for the
    background detector, which runs in real time beside the frames); every frame is processed all the same."""
    from pose_node.params import default_params  # the node's frame path needs the ROS messages, absent on
    from pose_node.processing import FrameProcessor  # the GPU machine, where the other benchmarks run

    proc = FrameProcessor(default_params({"checkpoint": str(ckpt), **params}))
    rows = {o.obj_id: i for i, o in enumerate(proc.pipeline.objects)}
    score = SequenceScore(objects, lambda obj_id: proc.pipeline.symmetry_of(rows[obj_id]))
    rng = np.random.default_rng(seed)
    costs, tracked, lost, merged, tracks = [], 0, 0, 0, []
    stages: dict[str, list[float]] = {}  # tracked frames: the tracks' stages [ms] (PosePipeline.track)
    period_ns = 33_333_333
    start = time.perf_counter()
    for k, (f, gts) in enumerate(sequence):
        g = noisy_frame(f, rng) if noise else f
        msgs = bench_frame_messages(g, stamp_ns=(k + 1) * period_ns)
        if pace_hz:
            time.sleep(max(0.0, start + k / pace_hz - time.perf_counter()))
        t0 = time.perf_counter()
        out = proc(msgs[0], msgs[1], msgs[2])
        costs.append((time.perf_counter() - t0) * 1e3)
        merged += out.merged
        tracked += out.tracked
        if out.tracked and k > 0:
            timings = dict(proc.pipeline.last_timings, decode=out.decode_s)
            for name, v in timings.items():
                if name == "decode" or name.startswith("track"):
                    stages.setdefault(name, []).append(v * 1e3)
        lost += len(out.lost)
        if out.tracked:
            tracks.append(out.n_detections)
        followed = [
            FollowedPose(r.name, r.ids[r.followed], r.pose.obj_id, r.pose.R_m2c, r.pose.t_m2c)
            for r in out.objects
            if r.pose is not None
        ]
        published = [
            FollowedPose(r.name, i, d.obj_id, d.R_m2c, d.t_m2c)
            for r in out.objects
            for d, i in zip(r.selected, r.ids, strict=True)
        ]
        score.add_frame(followed, gts, published)
    deferred = proc.sequence.deferred
    proc.close()
    first, rest = costs[:1], costs[1:]
    return {
        "frames": len(sequence),
        "frames_tracked": tracked,
        "background_detections": merged,
        "tracks_lost": lost,
        "redetections_deferred": deferred,  # nothing had changed (scene_change)
        "first_frame_ms": first[0],
        "frame_ms": summary(rest),
        "tracked_stage_ms_p50": {k: float(np.median(v)) for k, v in sorted(stages.items())},
        "tracks_p50": float(np.median(tracks)) if tracks else 0.0,  # on the tracked frames
        **score.summary(),
    }


# the moving-camera sequences of bench_tracking: (trajectory, seed, depth model); the tuning ones were used to
# choose the tracker's design and settings, the others were held out of every choice
TUNING_SEQUENCES = (("orbit", 960, "gaussian"), ("handheld", 960, "gaussian"), ("handheld", 975, "tof"))
HELD_OUT_SEQUENCES = (
    ("orbit", 971, "gaussian"),
    ("approach", 972, "gaussian"),
    ("handheld", 973, "gaussian"),
    ("orbit", 974, "structured_light"),
    ("handheld", 976, "tof"),
    # a second set, rendered after the nearest-point grid, with no setting chosen since
    ("orbit", 981, "gaussian"),
    ("approach", 982, "tof"),
    ("handheld", 983, "structured_light"),
    ("orbit", 984, "tof"),
    ("approach", 985, "gaussian"),
)


def per_extra_track(fewer: dict, more: dict) -> float:
    """The tracked frame's cost per track more, between two tracking_run results: the difference of the frame
    cost over the difference of the tracks followed (medians of the tracked frames)."""
    dn = more["tracks_p50"] - fewer["tracks_p50"]
    if dn <= 0:
        return float("nan")
    return (more["frame_ms"]["p50_ms"] - fewer["frame_ms"]["p50_ms"]) / dn


def bench_tracking(repeats: int = 200) -> dict[str, dict]:
    """Tracking against detection, side by side in one run: a static scene of 5 objects with fresh sensor noise
    per frame, the full-table views of 8 and 12 instances (fixtures.table_view; also with
    ``background_detection``, and the cost per extra track between the two), four more views of 8
    (HELD_OUT_TABLE_VIEWS, the full run only), and moving-camera sequences
    (TUNING_SEQUENCES, then HELD_OUT_SEQUENCES; the quick run: the static views alone, 60 frames), the same
    frames in each mode. Per case: the frame path's cost per frame
    (FrameProcessor from messages: decode, then the whole pipeline or the tracks' ICP), jitter, flips, id
    changes and ADD(-S) of ~/<object>/pose (tracking_run). Track mode runs at a camera's 30 Hz pace, and once
    more with ``background_detection`` on the held-out sequences."""
    import tempfile

    from model.inference.pipeline import PosePipeline
    from model.offline.bop import BopDataset

    from ..demo import _checkpoint
    from ..stream import make_stream_data

    data = make_stream_data(
        cache_dir() / "bench_stream_5obj_static", frames=1, objects_per_frame=(5, 5), seed=955, distractors=(0, 0)
    )
    ds = BopDataset(data, "train")
    scene_id, im_id = ds.frames()[0]
    f, gts = ds.frame(scene_id, im_id), ds.gt(scene_id, im_id)
    full = repeats >= 100
    frames = 300 if full else 60
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        ckpt, trained = _checkpoint(Path(tmp))
        objects = {o.obj_id: o for o in PosePipeline.from_checkpoint(ckpt).objects}
        open_ = {"min_confidence": 0.0} if not trained else {}
        label = "demo" if trained else "random weights"
        for mode, n in (("detect", max(10, frames // 15)), ("track", frames)):
            r = tracking_run(ckpt, [(f, gts)] * n, objects, {"mode": mode, **open_}, pace_hz=30.0)
            out[f"static_{mode}"] = {**r, "checkpoint": label}
        # the full tables (fixtures.TABLE_VIEWS, also with background detection), then the held-out tables of 8
        tables = [(f"table{n}", lambda n=n: table_view(n)[1], True, "tuning") for n in (8, 12)]
        tables += [
            (f"table8_{seed}_{dm}", lambda a=(seed, dm): table_view_at((8, 8), (0, 0), *a)[1], False, "held out")
            for seed, dm in (HELD_OUT_TABLE_VIEWS if full else ())
        ]
        for name, view_of, background, split in tables:
            view = view_of()  # its own sensor noise per image: cycled, not noised again
            modes = [("detect", {}, max(10, frames // 15)), ("track", {}, frames)]
            modes += [("track_background", {"background_detection": True}, frames)] if full and background else []
            for mode, extra, n in modes:
                params = {"mode": mode.split("_")[0], **extra, **open_}
                seq = [view[k % len(view)] for k in range(n)]
                r = tracking_run(ckpt, seq, objects, params, noise=False, pace_hz=30.0)
                out[f"{name}_{mode}"] = {**r, "checkpoint": label, "split": split}
        out["table12_track"]["ms_per_extra_track"] = per_extra_track(out["table8_track"], out["table12_track"])
        sequences = [(s, "tuning") for s in TUNING_SEQUENCES] if full else []  # --quick: the static scene
        sequences += [(s, "held out") for s in HELD_OUT_SEQUENCES] if full else []
        for (trajectory, seed, depth_model), split in sequences:
            seq = tracking_sequence(trajectory, 90 if full else 30, seed, depth_model)
            name = f"{trajectory}_{seed}_{depth_model}"
            modes = [("detect", {}), ("track", {})]
            modes += [("track_background", {"background_detection": True})] if split == "held out" else []
            for mode, extra in modes:
                params = {"mode": mode.split("_")[0], **extra, **open_}
                r = tracking_run(ckpt, seq, objects, params, noise=False, pace_hz=30.0 if mode != "detect" else None)
                out[f"{name}_{mode}"] = {**r, "checkpoint": label, "split": split}
    return out
