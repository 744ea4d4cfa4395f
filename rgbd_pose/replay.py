"""``rgbd-pose replay-eval``: play a bag's camera topics through pose_node and score it.

Two ways to run the node's code on a bag (docs/replay.md):

* ``node`` (default): a ``pose_node`` process, the same executable users run, on
  loopback DDS with ``use_sim_time``. This process publishes ``/clock`` and the
  recorded bytes of the camera topics unchanged (as ``ros2 bag play`` does) and
  records the node's PoseArrays with their receive times.
* ``in-process``: no DDS. The bag's messages go through pose_node's own
  approximate-time synchroniser and :class:`pose_node.processing.FrameProcessor`,
  the code the node runs per frame, so poses equal the node's (voting is seeded
  per frame) at a fraction of the cost.

Pacing: ``--as-fast-as-possible`` (default) hands the next frame over only once the
previous one is done, so nothing is dropped; ``--realtime`` keeps the bag's timing,
and frames the node cannot keep up with are dropped exactly as on a robot (the
newest frame wins) and reported.

Outputs are matched to frames by the rgb header stamp (the node stamps everything
with it); frame ``i`` is the bag's ``i``-th rgb message (BOP results: scene_id 0,
im_id i). Ground truth comes from ``/ground_truth/<object>/poses`` in the bag
(``bag-from-bop`` writes it) or from the BOP split the bag was made from (``--gt``).
Scoring is model/offline/evaluate.py's: ADD(-S) at 0.1 d, AUCs, errors, over the frames the
node answered; frames without an answer are counted separately.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .bags import CAMERA_INFO, IMAGE, BagContents, BagError, BagTopics, read_bag


@dataclass
class Pose:
    """One published pose, in the shape model/evaluate.score_frame takes."""

    obj_id: int
    R_m2c: np.ndarray
    t_m2c: np.ndarray
    sigma: float = float("nan")  # the node does not publish sigma per pose; in-process has it
    confidence: float = float("nan")  # likewise (model/inference/confidence.py)
    rank: int = 0  # 0 = the object's most certain instance in that frame
    degenerate: bool = False


@dataclass
class FrameOutput:
    index: int
    stamp_ns: int
    poses: list[Pose]
    latency_ms: float


@dataclass
class RunResult:
    outputs: dict[int, FrameOutput]  # frame index -> what was published for it
    dropped: int  # frames replaced by a newer one before processing (realtime only)
    rejected: dict[str, int] = field(default_factory=dict)  # cause -> frames (in-process: known exactly)
    seconds: float = 0.0
    node_log: str = ""
    node_status: dict = field(default_factory=dict)  # the node's last "node" diagnostics values


def _ground_truth(contents: BagContents, objects: list, gt_dir, gt_split: str, topics: BagTopics):
    """Per frame index: list of model.offline.bop.GtPose."""
    from model.offline.bop import BopDataset, GtPose

    stamps = contents.rgb_stamps()
    if gt_dir is not None:
        ds = BopDataset(gt_dir, gt_split)
        frames = ds.frames()
        if len(frames) != len(stamps):
            raise BagError(
                f"--gt {gt_dir}/{gt_split} has {len(frames)} frames but the bag has {len(stamps)} rgb "
                f"images; --gt needs the split the bag was made from (bag-from-bop)"
            )
        return [ds.gt(s, i) for s, i in frames]
    if not contents.ground_truth:
        wanted = ", ".join(topics.gt(o.name) for o in objects)
        raise BagError(
            f"{contents.path}: no ground truth topics ({wanted}) of type geometry_msgs/msg/PoseArray; "
            f"pass --gt BOP_DIR, or --gt-topic-prefix if the bag names them differently"
        )
    id_of = {o.name: o.obj_id for o in objects}
    return [
        [GtPose(id_of[name], R, t) for name, per in contents.ground_truth.items() for R, t in per.get(s, [])]
        for s in stamps
    ]


def _index_of(contents: BagContents) -> dict[int, int]:
    index = {}
    for i, s in enumerate(contents.rgb_stamps()):
        index.setdefault(s, i)
    return index


# ---------------------------------------------------------------------- in-process


def run_in_process(contents: BagContents, params: dict, realtime: bool) -> RunResult:
    """pose_node's synchroniser + FrameProcessor over the bag, without DDS."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import CameraInfo, Image

    from pose_node.health import cause_of
    from pose_node.params import default_params
    from pose_node.processing import FrameProcessor
    from pose_node.sync import ApproximateTimeSync
    from pose_node.worker import LatestSlot

    get = default_params(params)
    proc = FrameProcessor(get)
    index = _index_of(contents)
    outputs: dict[int, FrameOutput] = {}
    rejected: dict[str, int] = {}
    slot = LatestSlot()
    info_now: list = [None]
    masked = bool(get("use_external_mask"))

    def process(rgb_m, depth_m, mask_m, info_m, arrived: float) -> None:
        try:
            out = proc(
                deserialize_message(rgb_m.raw, Image),
                deserialize_message(depth_m.raw, Image),
                None if info_m is None else deserialize_message(info_m.raw, CameraInfo),
                None if mask_m is None else deserialize_message(mask_m.raw, Image),
            )
        except Exception as exc:  # as in the node: a bad frame is counted by cause, the replay goes on
            cause = cause_of(exc)[0]
            rejected[cause] = rejected.get(cause, 0) + 1
            return
        poses = [
            Pose(r.obj_id, d.R_m2c, d.t_m2c, d.sigma, d.confidence, k)
            for r in out.objects
            for k, d in enumerate(r.selected)
        ]
        i = index[rgb_m.stamp_ns]
        outputs[i] = FrameOutput(i, rgb_m.stamp_ns, poses, (time.perf_counter() - arrived) * 1e3)

    def on_set(rgb_m, depth_m, mask_m=None):
        item = (rgb_m, depth_m, mask_m, info_now[0], time.perf_counter())
        if realtime:
            slot.put(item)
        else:
            process(*item)

    sync = ApproximateTimeSync(3 if masked else 2, get("sync_queue_size"), get("sync_slop"), on_set)
    input_of = {"rgb": 0, "depth": 1, "mask": 2}
    t0 = time.perf_counter()

    failure: list[BaseException] = []

    def feed() -> None:
        try:
            first = contents.messages[0].log_ns
            for m in contents.messages:
                if realtime:
                    time.sleep(max(0.0, (m.log_ns - first) / 1e9 - (time.perf_counter() - t0)))
                if m.kind == "camera_info":
                    info_now[0] = m
                elif m.kind != "mask" or masked:
                    sync.add(input_of[m.kind], m.stamp_ns, m)
        except BaseException as exc:  # re-raised in the caller's thread below
            failure.append(exc)
        finally:
            slot.close()

    if realtime:  # the feeder keeps the bag's clock; this thread is the node's worker
        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        while True:
            item = slot.take(timeout=0.2)
            if item is not None:
                process(*item)
            elif not feeder.is_alive():
                break
        feeder.join()
    else:
        feed()
    if failure:
        raise failure[0]
    return RunResult(outputs, slot.dropped, rejected, time.perf_counter() - t0)


# ---------------------------------------------------------------------- node process


def run_node(
    contents: BagContents,
    checkpoint: Path,
    objects: list,
    params: dict,
    realtime: bool,
    topics: BagTopics,
    frame_timeout_s: float = 20.0,
    domain_id: int | None = None,
) -> RunResult:
    """A pose_node process with use_sim_time; this process plays /clock and the camera topics."""
    from .stream import NodeProcess

    names = [o.name for o in objects]  # replay_eval passes the published subset
    id_of = {o.name: o.obj_id for o in objects}
    # lockstep: a frame waits for the previous answer, so its age says nothing about the node; a bag's
    # stamps may also come from a camera clock other than the recorder's (max_age_ms, docs/replay.md)
    lockstep = {} if realtime else {"max_age_ms": 0.0}
    node_params = {
        "diagnostics_period": 0.5,
        **lockstep,
        **params,
        "checkpoint": str(checkpoint),
        "use_sim_time": True,
        "rgb_topic": topics.rgb,
        "depth_topic": topics.depth,
        "camera_info_topic": topics.camera_info,
        "mask_topic": topics.mask,
    }
    # a bag is played reliably, and a frame waits in the node's queue rather than being lost
    reliable = {"subscription": {"reliability": "reliable", "depth": 10}}
    qos = {t: reliable for t in (topics.rgb, topics.depth, topics.camera_info, topics.mask)}
    np_ = NodeProcess(node_params, domain_id, "rgbd_pose_replay", qos=qos)
    try:
        return _play(np_, contents, names, id_of, params, realtime, topics, frame_timeout_s)
    finally:
        np_.close()


def _play(
    np_,
    contents: BagContents,
    names: list[str],
    id_of: dict,
    params: dict,
    realtime: bool,
    topics: BagTopics,
    frame_timeout_s: float,
) -> RunResult:
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseArray
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    from msg_adapters import clock_msg, pose_array_to_matrices, stamp_to_ns, status_values

    from .bags import message_class
    from .stream import wait_matched

    player = np_.node
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pubs = {
        "rgb": player.create_publisher(message_class(IMAGE), topics.rgb, qos),
        "depth": player.create_publisher(message_class(IMAGE), topics.depth, qos),
        "camera_info": player.create_publisher(message_class(CAMERA_INFO), topics.camera_info, qos),
    }
    if params.get("use_external_mask"):
        pubs["mask"] = player.create_publisher(message_class(IMAGE), topics.mask, qos)
    clock_pub = player.create_publisher(Clock, "/clock", QoSProfile(depth=1, durability=DurabilityPolicy.VOLATILE))
    index = _index_of(contents)
    lock = threading.Lock()
    got: dict[int, dict[str, tuple[float, list]]] = {}  # stamp -> name -> (receive time, [(R, t)])
    sent: dict[int, float] = {}  # stamp -> publish time of its rgb
    status: dict = {}

    def on_array(msg, name):
        t = time.perf_counter()
        with lock:
            got.setdefault(stamp_to_ns(msg.header.stamp), {})[name] = (t, pose_array_to_matrices(msg))

    def on_diag(msg):
        for s in msg.status:
            if s.name.endswith(": node"):
                status.update(status_values(s))

    for n in names:
        player.create_subscription(PoseArray, f"/pose_node/{n}/poses", lambda m, n=n: on_array(m, n), 50)
    player.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)

    def done(stamp: int) -> bool:
        with lock:
            return len(got.get(stamp, {})) == len(names)

    # 180 s: checkpoint load on a busy machine; /clock and the node's outputs must be matched too,
    # or the first answers are lost
    outputs_up = lambda: all(player.count_publishers(f"/pose_node/{n}/poses") for n in names)  # noqa: E731
    if not wait_matched([*pubs.values(), clock_pub], 180, np_.alive) or not _wait(outputs_up, 30):
        raise RuntimeError("pose_node did not start:\n" + np_.log(40))
    first_info = next((m for m in contents.messages if m.kind == "camera_info"), None)
    if first_info is not None:  # CameraInfo before the first images, whatever order callbacks run in
        clock_pub.publish(clock_msg(contents.messages[0].log_ns))
        pubs["camera_info"].publish(first_info.raw)
        time.sleep(0.2)
    first_log = contents.messages[0].log_ns
    start = time.perf_counter()
    last_clock = -1
    prev_rgb = None
    misses, answered_ms = 0, []
    for m in contents.messages:
        if realtime:
            time.sleep(max(0.0, (m.log_ns - first_log) / 1e9 - (time.perf_counter() - start)))
        elif m.kind == "rgb" and prev_rgb is not None:  # lockstep: the previous frame is answered first
            # a frame the node rejects is never answered: after the first answers, wait a generous
            # multiple of the typical frame time, not the full timeout
            limit = (
                frame_timeout_s
                if not answered_ms
                else min(frame_timeout_s, max(3.0, 20e-3 * float(np.median(answered_ms))))
            )
            wait_until = time.monotonic() + limit
            while not done(prev_rgb) and time.monotonic() < wait_until and np_.alive():
                time.sleep(0.002)
            if done(prev_rgb):
                misses = 0
                answered_ms.append((time.perf_counter() - sent[prev_rgb]) * 1e3)
            else:
                misses += 1
            if misses >= 3 and not answered_ms:
                raise RuntimeError(
                    f"pose_node answered none of the first 3 frames within {frame_timeout_s} s each:\n" + np_.log(40)
                )
        if not np_.alive():
            raise RuntimeError(f"pose_node exited ({np_.proc.returncode}):\n" + np_.log(40))
        if m.log_ns > last_clock:
            clock_pub.publish(clock_msg(m.log_ns))
            last_clock = m.log_ns
        if m.kind == "rgb":
            sent.setdefault(m.stamp_ns, time.perf_counter())
            prev_rgb = m.stamp_ns
        if m.kind in pubs:
            pubs[m.kind].publish(m.raw)  # the recorded bytes, as ros2 bag play does
    wait_until = time.monotonic() + frame_timeout_s  # the last frame(s)
    while prev_rgb is not None and not done(prev_rgb) and time.monotonic() < wait_until and np_.alive():
        time.sleep(0.01)
    seconds = time.perf_counter() - start  # first frame out -> last answer in
    time.sleep(0.5 if not realtime else 2.0)
    clock_pub.publish(clock_msg(last_clock + 1_000_000_000))  # one more diagnostics period of sim time
    time.sleep(0.5)
    outputs = {}
    with lock:
        for stamp, per in got.items():
            if stamp not in index or len(per) < len(names) or stamp not in sent:
                continue
            i = index[stamp]
            poses = [Pose(id_of[n], R, t, rank=k) for n, (_, arr) in per.items() for k, (R, t) in enumerate(arr)]
            t_last = max(t for t, _ in per.values())
            outputs[i] = FrameOutput(i, stamp, poses, (t_last - sent[stamp]) * 1e3)
    dropped = int(float(status.get("frames_dropped", 0) or 0))
    n_rejected = int(float(status.get("frames_rejected", 0) or 0))
    rejected = {"rejected (see pose_node.log)": n_rejected} if n_rejected else {}
    return RunResult(outputs, dropped, rejected, seconds, np_.log(), dict(status))


def _wait(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


# ---------------------------------------------------------------------- scoring and reports


def replay_eval(
    bag,
    checkpoint=None,
    out="replay_out",
    topics: BagTopics | None = None,
    gt_dir=None,
    gt_split: str = "test",
    mode: str = "node",
    realtime: bool = False,
    min_add: float | None = None,
    params: dict | None = None,
    domain_id: int | None = None,
) -> dict:
    """Replay ``bag`` through pose_node, score against ground truth, write OUT/; returns the metrics."""
    from model.inference.checkpoint import checkpoint_objects
    from model.inference.results import detection_score
    from model.offline.metrics import BopResult, save_bop_results
    from model.offline.report import plot_curves
    from model.offline.scoring import score_frame, summarise
    from pose_node.install import resolve_checkpoint

    topics = topics or BagTopics()
    if mode not in ("node", "in-process"):
        raise BagError(f"mode must be node or in-process, got {mode!r}")
    from pose_node.params import default_params
    from pose_node.processing import parse_object_names

    ckpt = resolve_checkpoint(checkpoint)
    params = dict(params or {})
    default_params({**params, "checkpoint": str(ckpt)})  # unknown names and bad values fail here, in both modes
    objects = checkpoint_objects(ckpt)
    wanted = parse_object_names(params.get("objects", ""))
    objects = [o for o in objects if not wanted or o.name in wanted]  # score what the node publishes
    contents = read_bag(bag, topics, gt_names=[o.name for o in objects], mask=bool(params.get("use_external_mask")))
    gts = _ground_truth(contents, objects, gt_dir, gt_split, topics)
    if mode == "in-process":
        run = run_in_process(contents, {**params, "checkpoint": str(ckpt)}, realtime)
    else:
        run = run_node(contents, ckpt, objects, params, realtime, topics, domain_id=domain_id)
    by_id = {o.obj_id: o for o in objects}
    records, results = [], []
    for i in sorted(run.outputs):
        fo = run.outputs[i]
        records.extend(score_frame(fo.poses, gts[i], by_id, 0, i))
        for p in fo.poses:
            # BOP score: evaluate's in-process (confidence, else 1 - sigma); the node publishes neither, only
            # its order (most confident first)
            score = detection_score(p) if np.isfinite(p.sigma) else 1.0 / (1 + p.rank)
            results.append(BopResult(0, i, p.obj_id, score, p.R_m2c, p.t_m2c, fo.latency_ms / 1e3))
    n_frames = len(gts)
    lat = np.array([fo.latency_ms for fo in run.outputs.values()]) if run.outputs else np.array([np.nan])
    metrics = summarise(records, by_id, False, len(run.outputs), run.seconds)
    mean_add = metrics["mean"]["add_s_accuracy_0.1d"]
    metrics["masks"] = "external label masks (bag)" if params.get("use_external_mask") else "predicted (full pipeline)"
    metrics["replay"] = {
        "bag": str(contents.path),
        "storage": contents.storage,
        "mode": mode,
        "pacing": "realtime" if realtime else "as fast as possible",
        "checkpoint": str(ckpt),
        "frames_in_bag": n_frames,
        "frames_answered": len(run.outputs),
        "frames_without_answer": n_frames - len(run.outputs),
        "frames_dropped": run.dropped,
        "frames_rejected": run.rejected,
        "latency_ms": {
            "p50": _pct(lat, 50),
            "p95": _pct(lat, 95),
            "max": _pct(lat, 100),
            "what": "node: rgb published -> last PoseArray received; in-process: synchronised -> done",
        },
        "seconds": run.seconds,
        "node_status": run.node_status,
        "min_add": min_add,
        "passed": None if min_add is None else bool(mean_add >= min_add),
        "scored_over": "frames the node answered; ground-truth instances in them without a pose count as failures",
    }
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_bop_results(out / "results.csv", results)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1, default=_json_default) + "\n")
    (out / "metrics.md").write_text(replay_markdown(metrics))
    plot_curves(records, by_id, out / "accuracy_curves.png")
    if run.node_log:
        (out / "pose_node.log").write_text(run.node_log)
    return metrics


def _pct(a: np.ndarray, q: float):
    a = a[np.isfinite(a)]
    return float(np.percentile(a, q)) if a.size else None


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o))


def replay_markdown(m: dict) -> str:
    from model.offline.report import markdown_table

    r = m["replay"]
    lat = r["latency_ms"]
    fmt = lambda v: "n/a" if v is None else f"{v:.0f}"  # noqa: E731
    lines = [
        f"Replay of `{r['bag']}` ({r['storage']}), mode {r['mode']}, {r['pacing']}.",
        "",
        f"Frames: {r['frames_in_bag']} in the bag, {r['frames_answered']} answered, "
        f"{r['frames_without_answer']} without an answer ({r['frames_dropped']} dropped by the node as stale"
        + (f", rejected: {r['frames_rejected']}" if r["frames_rejected"] else "")
        + ").",
        f"Latency [ms]: p50 {fmt(lat['p50'])}, p95 {fmt(lat['p95'])}, max {fmt(lat['max'])} ({lat['what']}).",
        "",
    ]
    if r["min_add"] is not None:
        lines += [
            f"Gate: mean ADD(-S) {100 * m['mean']['add_s_accuracy_0.1d']:.1f}% vs --min-add "
            f"{100 * r['min_add']:.1f}%: {'PASS' if r['passed'] else 'FAIL'}.",
            "",
        ]
    return "\n".join(lines) + "\n" + markdown_table(m)
