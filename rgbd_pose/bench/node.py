"""``node``: pose_node as a process against a 30 Hz stream."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model.offline.sequence_metrics import FollowedPose, SequenceScore

from ..resources import cache_dir
from .fixtures import HELD_OUT_TABLE_VIEWS, table_view, table_view_at, tracking_sequence_dir
from .timing import summary

# held-out hand-held sequences of the tracking benchmark (bench/tracking.py HELD_OUT_SEQUENCES), cross-process
MOVING_SEQUENCES = (("handheld", 976, "tof"), ("handheld", 983, "structured_light"))
SEQUENCE_FRAMES = 90
# the table of 8 tracked on the frame path runs this often: the target is a processed rate of TARGET_HZ in most
# runs, and one run's rate moves by 20-60% with what else the machine does
TABLE_RUNS = 5
TARGET_HZ = 15.0


def repeated(runs: list[dict]) -> dict:
    """One case's figures over its runs (each ``one_run``'s dict): the run of the median processed rate,
    plus each run's rate, steady instances, rotation jumps and id changes in run order, and how many runs
    reached ``TARGET_HZ``, over the whole run (the first detection included) and over its second half;
    a single run as it is."""
    if not runs:
        raise ValueError("repeated: no runs")
    if len(runs) == 1:
        return runs[0]
    rates = [r["processed_rate_hz"] for r in runs]
    out = dict(runs[int(np.argsort(rates)[(len(rates) - 1) // 2])])
    out["runs"] = len(runs)
    out["processed_rate_hz_runs"] = rates
    out["runs_at_target_hz"] = sum(x >= TARGET_HZ for x in rates)
    if all(r.get("processed_rate_2nd_half_hz") is not None for r in runs):
        late = [r["processed_rate_2nd_half_hz"] for r in runs]
        out["processed_rate_2nd_half_hz_runs"] = late
        out["runs_at_target_hz_2nd_half"] = sum(x >= TARGET_HZ for x in late)
    out["target_hz"] = TARGET_HZ
    for k in ("instances_steady", "flips", "instance_id_changes"):
        if all(k in r for r in runs):
            out[f"{k}_runs"] = [r[k] for r in runs]
    return out


def bench_node(repeats: int = 200, rate_hz: float = 30.0) -> dict[str, dict[str, float]]:
    """pose_node as a process against a 30 Hz stream publisher process: 1 and 5 objects per frame of a
    scene seen from 10 viewpoints in turn, detected on every frame (``mode`` detect); and 5 objects of
    one view, tracked (``mode`` track, the default: a camera that does not jump between frames), with the
    re-detections on the frame path and beside it (``background_detection``); the same two for the full
    tables of 8 and 12 instances (fixtures.table_view), and on the frame path four more tables of 8
    (fixtures.HELD_OUT_TABLE_VIEWS); the table of 8 on the frame path ``TABLE_RUNS`` times (``repeated``:
    the median run's figures, and every run's rate against ``TARGET_HZ``); and, tracked on the frame path,
    two held-out hand-held sequences of the tracking benchmark (5 objects, a camera that moves), played
    forth and back so that the stream never jumps. The tables and the sequences are scored as a client of
    the topics got them (``stream_scores``). ``gap``: the stamp interval between consecutive processed
    frames (how long a consumer waits for the next pose). ``--quick``: the one view tracked (frame path),
    4 s.

    End-to-end latency is receive time of a frame's poses minus its stamp (the
    publisher's wall clock at publish). The node reports its own ROS overhead
    (decode + publish) and inference time per frame on /diagnostics.
    """
    import tempfile

    from model.inference.checkpoint import checkpoint_objects
    from model.inference.pipeline import PosePipeline

    from ..demo import _checkpoint
    from ..stream import make_stream_data

    quick = repeats <= 50
    seconds = 4 if quick else 15
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        ckpt, trained = _checkpoint(Path(tmp))
        label = "demo" if trained else "random weights"
        names = [o.name for o in checkpoint_objects(ckpt)]
        pipe = PosePipeline.from_checkpoint(ckpt)
        objects, rows = {o.obj_id: o for o in pipe.objects}, {o.obj_id: i for i, o in enumerate(pipe.objects)}
        score = lambda rec, data: stream_scores(rec, data, objects, lambda obj_id: pipe.symmetry_of(rows[obj_id]))  # noqa: E731

        # one view with all 5 objects in sight (at least 94% visible each); seed 955, the tracking benchmark's
        # static scene, hides one of its 5 entirely
        def stream(n_obj, cache, views, seed):
            return lambda: make_stream_data(
                cache_dir() / cache, frames=views, objects_per_frame=(n_obj, n_obj), seed=seed, distractors=(0, 0)
            )

        track = stream(5, "bench_stream_5obj_view", 1, 956)
        frame_path = {"mode": "track", "background_detection": False}
        background = {"mode": "track", "background_detection": True}
        frames = int(seconds * rate_hz)
        # (objects, params, data, key suffix, pingpong: 0 = the frames in a loop, else forth and back that often,
        # how many runs)
        runs = [
            (1, {"mode": "detect"}, stream(1, "bench_stream_1obj", 10, 901), "", 0, 1),
            (5, {"mode": "detect"}, stream(5, "bench_stream_5obj", 10, 905), "", 0, 1),
            (5, frame_path, track, "_track_frame_path", 0, 1),
            (5, background, track, "_track_background", 0, 1),
        ]
        for n in (8, 12):  # the full tables: a static camera, fresh sensor noise per image (fixtures.table_view)
            table = lambda n=n: table_view(n)[0]  # noqa: E731
            runs += [
                (n, frame_path, table, "_table_track_frame_path", 0, TABLE_RUNS if n == 8 else 1),
                (n, background, table, "_table_track_background", 0, 1),
            ]
        for seed, depth_model in HELD_OUT_TABLE_VIEWS:  # other tables of 8, held out of the tracker's choices
            table = lambda a=(seed, depth_model): table_view_at((8, 8), (0, 0), *a)[0]  # noqa: E731
            runs.append((8, frame_path, table, f"_table{seed}_{depth_model}_track_frame_path", 0, 1))
        cycle = 2 * SEQUENCE_FRAMES - 2  # frames a sequence played forth and back gives
        for traj, seed, depth_model in MOVING_SEQUENCES:
            seq = lambda a=(traj, seed, depth_model): tracking_sequence_dir(a[0], SEQUENCE_FRAMES, a[1], a[2])  # noqa: E731
            runs.append((5, frame_path, seq, f"_{traj}{seed}_track_frame_path", frames // cycle + 1, 1))
        if quick:  # the default mode on the one view (detect mode's cost per frame: the tracking benchmark)
            runs = [runs[2]]
        for n_obj, params, make_data, suffix, pingpong, times in runs:
            data = make_data()
            one = (data, ckpt, names, rate_hz, frames, params, pingpong, n_obj, suffix, label, score)
            out[f"e2e_{n_obj}obj_{rate_hz:g}hz{suffix}"] = repeated([one_run(*one) for _ in range(times)])
    return out


def one_run(data, ckpt, names, rate_hz, frames, params, pingpong, n_obj, suffix, label, score) -> dict:
    """One stream of ``bench_node``'s, its figures; ``score(rec, data)``: ``stream_scores`` of the checkpoint's
    objects."""
    from ..demo import _number
    from ..stream import run_stream

    rec = run_stream(
        data,
        ckpt,
        names,
        rate_hz=rate_hz,
        frames=frames,
        params=params,  # torch_threads: the node's default
        pingpong=pingpong,
    )
    lat = rec.latencies_ms().tolist()
    if not lat:
        raise RuntimeError(f"node published nothing in the {n_obj}-object run:\n{rec.node_output[-2000:]}")
    node = rec.last_status("node")
    v = {kv.key: kv.value for kv in node.values} if node is not None else {}
    r = summary(lat)
    r.update(
        published_frames=len(rec.index),
        processed_frames=len(rec.arrays),
        processed_rate_hz=rec.processed_rate_hz(),
        processed_rate_2nd_half_hz=rec.processed_rate_hz(second_half=True),
        checkpoint=label,
        poses_per_frame=float(np.mean([sum(len(m.poses) for _, m in per.values()) for per in rec.arrays.values()])),
        node_inference_p50_ms=_number(v.get("inference_p50_ms")),
        node_ros_overhead_p50_ms=_number(v.get("ros_overhead_p50_ms")),
        gap_p95_ms=rec.gap_ms(95.0),
        gap_max_ms=rec.gap_ms(),
    )
    if suffix.startswith("_table") or pingpong:  # what a client of the topics got, scored
        r.update(score(rec, data))
    if params["mode"] == "track":
        r["frames_tracked"] = _number(v.get("frames_tracked"))
        r["tracks_lost"] = _number(v.get("tracks_lost"))
        r["background_detections"] = _number(v.get("background_detections"))
    return r


def stream_scores(rec, data, objects: dict, symmetry_of) -> dict:
    """A node run's poses as its client got them, against the stream's ground truth (SequenceScore): per
    processed frame, ``~/<object>/pose`` (the followed instances) and ``~/detections`` (every instance, with
    its id); ``symmetry_of``: obj_id -> (discrete rotations, axis). The run's first second (the first detection)
    is left out."""
    from model.offline.bop import BopDataset
    from msg_adapters import pose_to_matrix
    from msg_adapters.detections import detection_poses

    ds = BopDataset(data, "train")
    frame_of = {e["stamp_ns"]: (e["scene_id"], e["im_id"]) for e in rec.index}
    by_name = {o.name: o.obj_id for o in objects.values()}
    score = SequenceScore(objects, symmetry_of)
    stamps = sorted(s for s in rec.detections if s in frame_of)
    for stamp in stamps:
        if stamp < stamps[0] + 1_000_000_000:
            continue
        gts = ds.gt(*frame_of[stamp])
        followed = []
        for name, msg in rec.poses.get(stamp, {}).items():
            R, t = pose_to_matrix(msg.pose)
            followed.append(FollowedPose(name, 0, by_name[name], R, t))
        published = [FollowedPose(n, i, by_name[n], R, t) for n, i, R, t in detection_poses(rec.detections[stamp])]
        score.add_frame(followed, gts, published)
    return {"scored_frames": score.frames, **score.summary()}
