"""Benchmark suite behind ``rgbd-pose bench`` / ``make bench``.

Each benchmark is a plain function returning a dict of measured figures; the
suite writes them to OUT/bench.json and OUT/bench.md. Only stages that exist
are measured; nothing here is estimated or filled in.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .bad_input import bench_bad_input
from .resources import cache_dir


def _timeit(fn: Callable[[], object], repeats: int, warmup: int = 5) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t0) * 1e3)
    return _summary(samples)


def _summary(samples_ms: list[float]) -> dict[str, float]:
    samples = sorted(samples_ms)
    return {
        "p50_ms": statistics.median(samples),
        "p95_ms": samples[min(len(samples) - 1, round(0.95 * (len(samples) - 1)))],
        "min_ms": samples[0],
        "n": len(samples),
    }


def synthetic_rgbd_messages(width: int = 640, height: int = 480, seed: int = 0):
    """A random 640x480 rgb8 + 16UC1 + CameraInfo triple, as a camera driver sends them."""
    from std_msgs.msg import Header

    from msg_adapters import intrinsics_to_camera_info, numpy_to_image

    rng = np.random.default_rng(seed)
    header = Header(frame_id="camera_color_optical_frame")
    rgb = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    depth_mm = rng.integers(0, 3000, (height, width), dtype=np.uint16)
    K = np.array([[615.0, 0.0, width / 2], [0.0, 615.0, height / 2], [0.0, 0.0, 1.0]])
    info = intrinsics_to_camera_info(K, width, height, header)
    return numpy_to_image(rgb, "rgb8", header), numpy_to_image(depth_mm, "16UC1", header), info


def bench_adapters(repeats: int = 200) -> dict[str, dict[str, float]]:
    """msg_adapters on a 640x480 rgb8 + 16UC1 pair (target: pair decode <= 1 ms)."""
    from msg_adapters import (
        camera_info_to_intrinsics,
        decode_rgbd_frame,
        depth_to_metres,
        image_to_numpy,
        numpy_to_image,
        rgbd_to_numpy,
    )

    rgb_msg, depth_msg, info = synthetic_rgbd_messages()
    rgb = image_to_numpy(rgb_msg)
    return {
        "decode_rgb8_depth16_pair": _timeit(lambda: rgbd_to_numpy(rgb_msg, depth_msg), repeats),
        "decode_frame_with_camera_info": _timeit(lambda: decode_rgbd_frame(rgb_msg, depth_msg, info), repeats),
        "decode_rgb8": _timeit(lambda: image_to_numpy(rgb_msg), repeats),
        "depth16_to_metres": _timeit(lambda: depth_to_metres(depth_msg), repeats),
        "camera_info_to_intrinsics": _timeit(lambda: camera_info_to_intrinsics(info, image_shape=(480, 640)), repeats),
        "encode_rgb8": _timeit(lambda: numpy_to_image(rgb, "rgb8", rgb_msg.header), repeats),
    }


def _voting_inputs(B: int, N: int, outliers: float, device, seed: int = 0):
    import torch

    g = torch.Generator().manual_seed(seed)
    centres = torch.rand(B, 1, 3, generator=g) * torch.tensor([0.4, 0.3, 0.6]) + torch.tensor([-0.2, -0.15, 0.5])
    offsets = torch.nn.functional.normalize(torch.randn(B, N, 3, generator=g), dim=-1) * 0.05
    dirs = -offsets / offsets.norm(dim=-1, keepdim=True)
    bad = torch.rand(B, N, generator=g) < outliers
    dirs[bad] = torch.nn.functional.normalize(torch.randn(int(bad.sum()), 3, generator=g), dim=-1)
    return (centres + offsets).to(device), dirs.to(device)


def bench_voting(repeats: int = 200) -> dict[str, dict[str, float]]:
    """ransac_vote: the full 20 x 128 budget (confidence=1) and a typical early-stopping frame."""
    import torch

    from voting_cuda import cuda_backend, ransac_vote

    repeats = max(10, repeats // 10)
    out = {}
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for device in devices:
        backends = ["torch"] + (["cuda"] if device == "cuda" and cuda_backend.available() else [])
        for backend in backends:
            for B, conf, outl, label in [
                (1, 1.0, 0.5, "B1_N1000_2560hyps"),
                (10, 1.0, 0.5, "B10_N1000_2560hyps"),
                (10, 0.99, 0.5, "B10_N1000_early_stop"),
            ]:
                pts, dirs = _voting_inputs(B, 1000, outl, device)

                def call(pts=pts, dirs=dirs, conf=conf, backend=backend, device=device):
                    ransac_vote(pts, dirs, confidence=conf, backend=backend)
                    if device == "cuda":
                        torch.cuda.synchronize()

                out[f"{device}_{backend}_{label}"] = _timeit(call, repeats, warmup=3)
    if torch.cuda.is_available():
        out.update(_bench_vote_counting_gpu(repeats))
    return out


def _bench_vote_counting_gpu(repeats: int) -> dict[str, dict[str, float]]:
    """The counting stage alone (hypotheses + votes for 10 x 2560 hypotheses), CUDA events."""
    import torch

    from voting_cuda import cuda_backend
    from voting_cuda.ransac import count_inliers, hypotheses, prepare

    pts, dirs = _voting_inputs(10, 1000, 0.5, "cuda")
    prep = prepare(pts, dirs, None, 2560, None)
    fns = {"torch": lambda: count_inliers(prep, *hypotheses(prep, prep.pairs), 0.99)}
    if cuda_backend.available():
        fns["cuda"] = lambda: cuda_backend.count_hypotheses(prep, 0.99)
    out = {}
    for name, fn in fns.items():
        for _ in range(5):
            fn()
        samples = []
        for _ in range(repeats):
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            torch.cuda.synchronize()
            samples.append(start.elapsed_time(end))
        out[f"cuda_{name}_counting_only_B10_N1000_2560hyps"] = _summary(samples)
    return out


def bench_networks(repeats: int = 200) -> dict[str, dict[str, float]]:
    """Forward latency of the (untrained) networks: pose net per instance count, SegNet per frame."""
    import torch

    from model import build_pose_net, build_seg_net

    repeats = max(5, repeats // 20)
    out = {}
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for device in devices:
        for config in ("lite", "paper"):
            if config == "paper" and device == "cpu" and repeats < 10:
                continue  # --quick: the paper net takes ~1 s per 5 instances on 2 cores
            net = build_pose_net(config, n_objects=8).to(device).eval()
            c = net.cfg
            for n in (1, 5, 10):
                rgb = torch.randn(n, 3, c.crop_size, c.crop_size, device=device)
                pts = torch.randn(n, c.n_points, 3, device=device) * 0.05 + torch.tensor([0, 0, 0.6], device=device)
                choose = torch.randint(0, c.crop_size**2, (n, c.n_points), device=device)
                obj = torch.zeros(n, dtype=torch.int64, device=device)

                def call(net=net, args=(rgb, pts, choose, obj), device=device):
                    with torch.no_grad():
                        net(*args)
                    if device == "cuda":
                        torch.cuda.synchronize()

                r = _timeit(call, repeats, warmup=2)
                r["params_M"] = sum(p.numel() for p in net.parameters()) / 1e6
                out[f"{device}_posenet_{config}_{n}_instances"] = r
        seg = build_seg_net("lite", n_classes=9).to(device).eval()
        frame = torch.randn(1, 3, 480, 640, device=device)

        def seg_call(seg=seg, frame=frame, device=device):
            with torch.no_grad():
                seg(frame)
            if device == "cuda":
                torch.cuda.synchronize()

        r = _timeit(seg_call, repeats, warmup=2)
        r["params_M"] = sum(p.numel() for p in seg.parameters()) / 1e6
        out[f"{device}_segnet_lite_640x480"] = r
    return out


def bench_node(repeats: int = 200, rate_hz: float = 30.0) -> dict[str, dict[str, float]]:
    """pose_node as a process against a 30 Hz stream publisher process: 1 and 5 objects per frame of a
    scene seen from 10 viewpoints in turn, detected on every frame (``mode`` detect); and 5 objects of
    one view, tracked (``mode`` track, the default: a camera that does not jump between frames), with the
    re-detections on the frame path and beside it (``background_detection``). ``gap``: the stamp interval
    between consecutive processed frames (how long a consumer waits for the next pose). ``--quick``: the one
    view tracked (frame path), 4 s.

    End-to-end latency is receive time of a frame's poses minus its stamp (the
    publisher's wall clock at publish). The node reports its own ROS overhead
    (decode + publish) and inference time per frame on /diagnostics.
    """
    import tempfile

    from model.inference.checkpoint import checkpoint_objects

    from .demo import _checkpoint, _number
    from .stream import make_stream_data, run_stream

    quick = repeats <= 50
    seconds = 4 if quick else 15
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        ckpt, trained = _checkpoint(Path(tmp))
        label = "demo" if trained else "random weights"
        names = [o.name for o in checkpoint_objects(ckpt)]
        # one view with all 5 objects in sight (at least 94% visible each); seed 955, the tracking benchmark's
        # static scene, hides one of its 5 entirely
        track = ("bench_stream_5obj_view", 1, 956)
        runs = (
            (1, {"mode": "detect"}, f"bench_stream_{1}obj", 10, 901, ""),
            (5, {"mode": "detect"}, f"bench_stream_{5}obj", 10, 905, ""),
            (5, {"mode": "track", "background_detection": False}, *track, "_track_frame_path"),
            (5, {"mode": "track", "background_detection": True}, *track, "_track_background"),
        )
        if quick:  # the default mode on the one view (detect mode's cost per frame: the tracking benchmark)
            runs = (runs[2],)
        for n_obj, params, cache, views, seed, suffix in runs:
            data = make_stream_data(
                cache_dir() / cache, frames=views, objects_per_frame=(n_obj, n_obj), seed=seed, distractors=(0, 0)
            )
            rec = run_stream(
                data,
                ckpt,
                names,
                rate_hz=rate_hz,
                frames=int(seconds * rate_hz),
                params=params,  # torch_threads: the node's default
            )
            lat = rec.latencies_ms().tolist()
            if not lat:
                raise RuntimeError(f"node published nothing in the {n_obj}-object run:\n{rec.node_output[-2000:]}")
            node = rec.last_status("node")
            v = {kv.key: kv.value for kv in node.values} if node is not None else {}
            r = _summary(lat)
            r.update(
                published_frames=len(rec.index),
                processed_frames=len(rec.arrays),
                processed_rate_hz=rec.processed_rate_hz(),
                checkpoint=label,
                poses_per_frame=float(
                    np.mean([sum(len(m.poses) for _, m in per.values()) for per in rec.arrays.values()])
                ),
                node_inference_p50_ms=_number(v.get("inference_p50_ms")),
                node_ros_overhead_p50_ms=_number(v.get("ros_overhead_p50_ms")),
                gap_p95_ms=rec.gap_ms(95.0),
                gap_max_ms=rec.gap_ms(),
            )
            if params["mode"] == "track":
                r["frames_tracked"] = _number(v.get("frames_tracked"))
                r["tracks_lost"] = _number(v.get("tracks_lost"))
                r["background_detections"] = _number(v.get("background_detections"))
            out[f"e2e_{n_obj}obj_{rate_hz:g}hz{suffix}"] = r
    return out


# inference options measured besides the default (fp32, NCHW, eager): (name, device types, options,
# instance counts); the compiled one compiles per batch shape (a minute or so each), so one count
PIPELINE_VARIANTS = (
    ("bf16_cl", ("cpu", "cuda"), dict(precision="bf16", channels_last=True), (1, 5, 10)),
    ("fp16_cl", ("cuda",), dict(precision="fp16", channels_last=True), (1, 5, 10)),
    ("bf16_cl_graphs", ("cuda",), dict(precision="bf16", channels_last=True, compile="reduce-overhead"), (5,)),
)


def bench_frame():
    """The benchmark frame: 640x480, the 8 demo objects, no distractors (generated once, then cached)."""
    from model.offline.bop import BopDataset

    from .stream import make_stream_data

    data = make_stream_data(
        cache_dir() / "bench_stream_8obj", frames=2, objects_per_frame=(8, 8), seed=908, distractors=(0, 0)
    )
    ds = BopDataset(data, "train")
    scene_id, im_id = ds.frames()[0]
    masks = [(g.obj_id, ds.mask(scene_id, im_id, k, visible=True)) for k, g in enumerate(ds.gt(scene_id, im_id))]
    return ds.frame(scene_id, im_id), masks


def bench_frame_messages(
    f, width: int | None = None, height: int | None = None, stamp_ns: int = 0, keep_focal: bool = False
):
    """(rgb8, 16UC1, CameraInfo) messages of a frame as a camera driver sends them, optionally resized to
    width x height (colour linear, depth nearest, K scaled with it; ``keep_focal``: the focal length kept,
    a much wider lens)."""
    import cv2
    from std_msgs.msg import Header

    from model.inference.crops import scale_intrinsics
    from msg_adapters import intrinsics_to_camera_info, numpy_to_image

    H, W = f.depth_m.shape
    w, h = width or W, height or H
    rgb, depth, K = f.rgb, f.depth_m, np.asarray(f.K, dtype=np.float64)
    if (w, h) != (W, H):
        rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_LINEAR)
        depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST_EXACT)
        K = scale_intrinsics(K, w / W, h / H)
        if keep_focal:
            K[0, 0], K[1, 1] = f.K[0, 0], f.K[1, 1]
    hdr = Header(frame_id="camera_color_optical_frame")
    hdr.stamp.sec, hdr.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return (
        numpy_to_image(rgb, "rgb8", hdr),
        numpy_to_image(np.round(depth * 1000).astype(np.uint16), "16UC1", hdr),
        intrinsics_to_camera_info(K, w, h, hdr),
    )


def bench_pipeline(repeats: int = 200) -> dict[str, dict[str, float]]:
    """Per-stage latency of one 640x480 frame through the node's code path, 1 / 5 / 10 instances.

    Stages: decode (rgb8 + 16UC1 + CameraInfo messages -> arrays), segmentation (SegNet +
    instance extraction, per frame), crops (cropping and point sampling), pose_net (one
    batch), voting, refine (verification + ICP, the node's defaults) and publish
    (PoseArray + PoseStamped per instance, CDR-serialised as the middleware would). The
    instances are a frame's ground-truth masks, cycled to reach 10 (the demo set has 8
    objects), so the counts are exact whatever the segmentation finds. Then the same frame
    with each of PIPELINE_VARIANTS' inference options (keys ``<device>_<variant>_...``; 5 instances
    only with --quick).
    Without rclpy (the GPU machine) decode and publish are left out and the frame comes
    from arrays; without pybullet the frame must be in the cache already (cache_dir()).
    """
    import tempfile

    import torch

    from .demo import _checkpoint

    try:
        from std_msgs.msg import Header  # the ROS messages: absent on the GPU machine
    except ImportError:
        Header = None
    quick = repeats < 100  # --quick: the options for 5 instances only
    repeats = max(5, repeats // 10)
    f, masks = bench_frame()
    msgs = bench_frame_messages(f) if Header is not None else None
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        ckpt, trained = _checkpoint(Path(tmp))
        label = "demo" if trained else "random weights"
        for device in ["cpu"] + (["cuda"] if torch.cuda.is_available() else []):
            variants = [("", {}, (1, 5, 10))] + [
                (n, o, c if not quick else (5,)) for n, kinds, o, c in PIPELINE_VARIANTS if device in kinds
            ]
            for variant, options, counts in variants:
                try:
                    rows = _bench_frames(
                        ckpt, device, options, counts, f, masks, msgs if not variant else None, repeats
                    )
                except Exception as exc:  # an option this machine cannot run (e.g. no compiler): say so, go on
                    if not variant:
                        raise
                    print(f"bench pipeline: {device} {variant} failed: {type(exc).__name__}: {exc}", file=sys.stderr)
                    continue
                for key, r in rows.items():
                    out[f"{device}_{variant + '_' if variant else ''}{key}"] = {**r, "checkpoint": label}
    return out


def _bench_frames(ckpt, device, options, counts, f, masks, msgs, repeats) -> dict:
    """Per-stage latency rows ``<n>inst_<stage>`` of one device and set of inference options.

    ``msgs`` (rgb, depth, CameraInfo messages) adds the decode and publish stages; None
    times the pipeline from arrays.
    """
    from model.inference.config import InferenceOptions
    from model.inference.crops import mask_box
    from model.inference.pipeline import PosePipeline
    from model.inference.segnet import Instance
    from pose_node.params import default_params, pipeline_config

    if msgs is not None:
        from rclpy.serialization import serialize_message

        from msg_adapters import decode_rgbd_frame, pose_array, pose_stamped
    pipe = PosePipeline.from_checkpoint(ckpt, pipeline_config(default_params()), device, InferenceOptions(**options))
    row = {o.obj_id: i for i, o in enumerate(pipe.objects)}
    pipe.sync_timings = True
    base = [Instance(row[o] + 1, m, mask_box(m), 1.0, int(m.sum())) for o, m in masks if o in row]
    warmup = 2 if options.get("compile", "none") == "none" else 4  # compiling (and capturing) takes a few calls
    out = {}
    for n in counts:
        instances = [base[i % len(base)] for i in range(n)]
        stages: dict[str, list[float]] = {}
        for rep in range(repeats + warmup):
            timed = {}
            rgb, depth, K = f.rgb, f.depth_m, f.K
            if msgs is not None:
                t0 = time.perf_counter()
                frame = decode_rgbd_frame(*msgs)
                timed["decode"] = time.perf_counter() - t0
                rgb, depth, K = frame.rgb, frame.depth_m, frame.camera.K
            pipe.segment(rgb, depth, K)
            dets, _ = pipe.estimate(rgb, depth, K, instances)  # keeps segment()'s timing beside its own
            timed.update(pipe.last_timings)
            if msgs is not None:
                t0 = time.perf_counter()
                for d in dets:
                    serialize_message(pose_stamped(d.R_m2c, d.t_m2c, frame.header))
                    serialize_message(pose_array([d.R_m2c], [d.t_m2c], frame.header))
                timed["publish"] = time.perf_counter() - t0
            if rep < warmup:
                continue
            for k, v in {**timed, "total": sum(timed.values())}.items():
                stages.setdefault(k, []).append(v * 1e3)
        out.update({f"{n}inst_{k}": _summary(v) for k, v in stages.items()})
    return out


FRAME_SIZES = ((640, 480), (1280, 720), (1920, 1080), (4000, 3000), (4096, 4096))  # the last: max_image_pixels
_RSS_LIMIT_MB = 8192  # a child above this is killed: the figure is then "more than this"


def frame_cost(width: int, height: int, repeats: int, params: dict | None = None, keep_focal: bool = False) -> dict:
    """One frame size through pose_node's FrameProcessor (decode -> working size -> pipeline), in this process.

    The benchmark frame (8 demo objects) resized to width x height (colour linear, depth nearest, K
    scaled with it; ``keep_focal``: the 640 x 480 frame's focal length kept, a very wide lens, for which
    the SegNet's focal normalisation asks for a large input), as rgb8 + 16UC1 + CameraInfo messages.
    Returns the time per frame and this process's peak RSS (run it in a fresh process: ru_maxrss is a
    high-water mark).
    """
    import resource

    from pose_node.params import default_params
    from pose_node.processing import FrameProcessor

    f, _ = bench_frame()
    msgs = bench_frame_messages(f, width, height, keep_focal=keep_focal)
    del f
    proc = FrameProcessor(default_params({"torch_threads": os.cpu_count() or 1, **(params or {})}))
    from .soak import proc_rss_mb

    rss_loaded = proc_rss_mb(os.getpid())
    times, out = [], None
    for _ in range(repeats + 1):  # the first one warms up
        t0 = time.perf_counter()
        out = proc(*msgs)
        times.append((time.perf_counter() - t0) * 1e3)
    r = _summary(times[1:])
    r.update(
        width=width,
        height=height,
        rss_after_load_mb=rss_loaded,
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        working_scale=out.working_scale,
        detections=out.n_detections,
    )
    return r


def _frame_cost_child(width: int, height: int, repeats: int, params: dict, keep_focal: bool = False) -> dict:
    """frame_cost in a fresh process, killed above _RSS_LIMIT_MB (then peak_rss_mb is its RSS then, over=True)."""
    import subprocess

    from .soak import proc_rss_mb

    code = (
        "import json, sys; from rgbd_pose.bench import frame_cost; print('RESULT' + json.dumps(frame_cost("
        f"{width}, {height}, {repeats}, {params!r}, {keep_focal!r})))"
    )
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peak = 0.0
    while child.poll() is None:
        try:
            peak = max(peak, proc_rss_mb(child.pid))
        except (OSError, RuntimeError):
            pass
        if peak > _RSS_LIMIT_MB:
            child.kill()
            child.wait()
            return {
                "width": width,
                "height": height,
                "peak_rss_mb": peak,
                "over": True,
                "p50_ms": float("nan"),
                "p95_ms": float("nan"),
                "min_ms": float("nan"),
                "n": 0,
                "keep_focal": keep_focal,
            }
        time.sleep(0.05)
    stdout, stderr = child.communicate()
    lines = [ln for ln in stdout.splitlines() if ln.startswith("RESULT")]
    if child.returncode != 0 or not lines:
        raise RuntimeError(f"frame cost {width}x{height} failed ({child.returncode}): {stderr[-2000:]}")
    return {**json.loads(lines[-1][len("RESULT") :]), "over": False, "keep_focal": keep_focal}


def bench_frame_sizes(repeats: int = 200) -> dict[str, dict]:
    """Time and peak RSS per frame for FRAME_SIZES, each in a fresh process, with the node's defaults
    and without the working-size bound (``max_working_pixels`` at its maximum: every stage at full size);
    then the largest size with a very wide lens's focal length (frame_cost ``keep_focal``). ``--quick``: the
    largest size with the defaults."""
    from pose_node.params import BY_NAME

    n = 3 if repeats < 100 else 5
    unbounded = {"max_working_pixels": int(BY_NAME["max_working_pixels"].range[1])}
    out = {}
    if repeats <= 50:  # --quick: the largest size, with the defaults (640 x 480: the pipeline benchmark)
        w, h = FRAME_SIZES[-1]
        return {f"{w}x{h}": _frame_cost_child(w, h, n, {})}
    for w, h in FRAME_SIZES:
        out[f"{w}x{h}"] = _frame_cost_child(w, h, n, {})
        out[f"{w}x{h}_unbounded"] = _frame_cost_child(w, h, n, unbounded)
    w, h = FRAME_SIZES[-1]
    out[f"{w}x{h}_wide_lens"] = _frame_cost_child(w, h, n, {}, keep_focal=True)
    out[f"{w}x{h}_wide_lens_unbounded"] = _frame_cost_child(w, h, n, unbounded, keep_focal=True)
    return out


def bench_large_frame(repeats: int = 200) -> dict[str, dict]:
    """A large frame, then a good 640 x 480 one 50 ms later, through a pose_node in this process.

    The node and a client node share one rclpy context (loopback DDS). Per case, the time from
    publishing the good frame to receiving its PoseArray; cases: a frame at the working-size bound's
    worst (4000 x 3000 and 4096 x 4096, at ``max_image_pixels``) and one over ``max_image_pixels``.
    The large frame's own answer time is reported too (none for the refused one).
    """
    import threading

    import rclpy
    from geometry_msgs.msg import PoseArray
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, Image

    from pose_node.executor import NodeExecutor
    from pose_node.node import PoseNode
    from pose_node.params import default_topics

    from .resources import apply_loopback_dds

    apply_loopback_dds()
    f, _ = bench_frame()
    H, W = f.depth_m.shape

    def messages(w, h, stamp_ns):  # (CameraInfo, rgb, depth): the order send() publishes them in
        rgb, depth, info = bench_frame_messages(f, w, h, stamp_ns)
        return info, rgb, depth

    ctx = Context()
    rclpy.init(context=ctx)
    node = PoseNode(
        context=ctx,
        parameter_overrides=[Parameter("torch_threads", value=os.cpu_count() or 1), Parameter("max_age_ms", value=0.0)],
    )
    out: dict[str, dict] = {}
    try:
        if node.trigger_configure().name != "SUCCESS":
            raise RuntimeError(f"pose_node configure failed: {node.config_error}")
        node.trigger_activate()
        client = rclpy.create_node("bench_large_frame_client", context=ctx)
        q = qos_profile_sensor_data
        topics = default_topics()
        pubs = (
            client.create_publisher(CameraInfo, topics["camera_info"], q),
            client.create_publisher(Image, topics["rgb"], q),
            client.create_publisher(Image, topics["depth"], q),
        )
        name = node.published_objects[0].name
        got: dict[int, float] = {}
        lock = threading.Lock()

        def on_array(msg):
            with lock:
                got.setdefault(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec, time.monotonic())

        client.create_subscription(PoseArray, f"/pose_node/{name}/poses", on_array, 10)
        ex = NodeExecutor(num_threads=4, context=ctx)
        ex.add_node(node)
        ex.add_node(client)
        spin = threading.Thread(target=lambda: ex.spin(), daemon=True)
        spin.start()

        def send(msgs, settle=0.05):
            pubs[0].publish(msgs[0])
            time.sleep(settle)  # CameraInfo is taken as the latest one
            pubs[1].publish(msgs[1])
            pubs[2].publish(msgs[2])
            return time.monotonic()

        def wait(stamp, timeout=60.0):
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                with lock:
                    if stamp in got:
                        return got[stamp]
                time.sleep(0.005)
            return None

        deadline = time.monotonic() + 30
        while pubs[1].get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)
        warm = time.time_ns()
        send(messages(W, H, warm))
        wait(warm)
        n = 2 if repeats < 100 else 3
        sizes = ((4000, 3000), (4096, 4096), (4100, 4100))
        for w, h in sizes[1:] if repeats <= 50 else sizes:  # --quick: the bound's worst and one over it
            good_ms, large_ms = [], []
            for _ in range(n):
                s_large = time.time_ns()
                t_large = send(messages(w, h, s_large))
                time.sleep(0.05)
                s_good = time.time_ns()
                t_good = send(messages(W, H, s_good), settle=0.0)
                r_good = wait(s_good)
                if r_good is None:
                    raise RuntimeError(f"no answer to the good frame after a {w}x{h} frame")
                good_ms.append((r_good - t_good) * 1e3)
                with lock:
                    r_large = got.get(s_large)
                if r_large is not None:
                    large_ms.append((r_large - t_large) * 1e3)
                time.sleep(0.5)
            out[f"{w}x{h}_then_640x480"] = {
                **_summary(good_ms),
                "max_ms": max(good_ms),
                "large_frame_answered": len(large_ms),
                "large_frame_p50_ms": statistics.median(large_ms) if large_ms else None,
            }
        ex.shutdown(timeout_sec=2)
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    return out


def bench_training(repeats: int = 200, batch: int = 8) -> dict[str, dict[str, float]]:
    """Training throughput of the pose net (lite): forward, loss (L_rank on, half the batch symmetric), backward, Adam.

    Random tensors of the real shapes, so this is the compute alone; the data
    pipeline's share shows in a real run's train_pose_log.csv (seconds per step).
    """
    import torch

    from model import build_pose_net, quaternion_to_matrix
    from model.offline.losses import LossWeights, batch_pose_loss

    steps = max(3, repeats // 40)
    out = {}
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for device in devices:
        g = torch.Generator().manual_seed(0)
        net = build_pose_net("lite", n_objects=8).to(device).train()
        c = net.cfg
        opt = torch.optim.Adam(net.parameters(), lr=1e-4)
        q = torch.randn(batch, 4, generator=g)
        b = {
            "rgb": torch.randn(batch, 3, c.crop_size, c.crop_size, generator=g),
            "points": torch.randn(batch, c.n_points, 3, generator=g) * 0.03 + torch.tensor([0, 0, 0.6]),
            "choose": torch.randint(0, c.crop_size**2, (batch, c.n_points), generator=g),
            "obj_idx": torch.arange(batch) % 8,
            "R_gt": quaternion_to_matrix(q / q.norm(dim=-1, keepdim=True)),
            "t_gt": torch.tensor([0, 0, 0.6]).expand(batch, 3).clone(),
            "model_points": torch.randn(batch, 200, 3, generator=g) * 0.03,
            "diameter": torch.full((batch,), 0.12),
            "symmetric": torch.arange(batch) % 2 == 0,
        }
        b = {k: v.to(device) for k, v in b.items()}
        weights = LossWeights(ranking=1.0)

        def step(b=b, net=net, opt=opt, device=device, weights=weights):
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=device == "cuda"):
                o = net(b["rgb"], b["points"], b["choose"], b["obj_idx"])
            o = type(o)(*(x.float() for x in o))
            L = batch_pose_loss(o, net.anchors, b, weights)
            opt.zero_grad(set_to_none=True)
            L.total.backward()
            opt.step()
            if device == "cuda":
                torch.cuda.synchronize()

        r = _timeit(step, steps, warmup=1)
        r["samples_per_s"] = batch / (r["p50_ms"] / 1e3)
        r["batch"] = batch
        out[f"{device}_posenet_lite_train_step_b{batch}"] = r
    return out


def noisy_frame(f, rng: np.random.Generator, depth_sd_m: float = 0.001, rgb_sd: float = 3.0):
    """The frame with fresh sensor noise: Gaussian on the valid depth [m] and on the colour."""
    from types import SimpleNamespace

    depth = np.where(f.depth_m > 0, f.depth_m + rng.normal(0, depth_sd_m, f.depth_m.shape), 0).astype(np.float32)
    rgb = np.clip(f.rgb + rng.normal(0, rgb_sd, f.rgb.shape), 0, 255).astype(np.uint8)
    return SimpleNamespace(rgb=rgb, depth_m=depth, K=f.K)


def tracking_run(
    ckpt, sequence, objects, params: dict, noise: bool = True, seed: int = 0, pace_hz: float | None = None
) -> dict:
    """A sequence of (frame, its BOP ground truth) at 30 Hz through FrameProcessor (the node's frame path,
    from messages) with pose_node ``params``, with fresh sensor noise per frame when ``noise``: per-frame
    cost, and per followed instance (``~/<object>/pose``) the frame-to-frame jitter, flips (a turn of more
    than 30 degrees between two frames to a symmetric equivalent of the last pose, within 15 degrees of it),
    other turns of more than 30 degrees (``pose_switches``: to a pose that is not equivalent, a correction or
    an error), id changes and the fraction right by ADD(-S) < 0.1 d. ``pace_hz``: frame k is not processed
    before k / pace_hz s after the first (a camera's pace, for the background detector, which runs in real time
    beside the frames); every frame is processed all the same."""
    from model.inference.symmetry import nearest_equivalent
    from model.offline.metrics import add_s, re
    from pose_node.params import default_params
    from pose_node.processing import FrameProcessor

    proc = FrameProcessor(default_params({"checkpoint": str(ckpt), **params}))
    rng = np.random.default_rng(seed)
    costs, tracked, lost, merged = [], 0, 0, 0
    stages: dict[str, list[float]] = {}  # tracked frames: the tracks' stages [ms] (PosePipeline.track)
    recall: dict[int, int] = {}  # per object in view: frames its ~/<object>/pose was right
    last: dict[str, tuple] = {}
    jitter_mm, jitter_deg, flips, switches, id_changes, right, scored = [], [], 0, 0, 0, 0, 0
    period_ns = 33_333_333
    frames = len(sequence)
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
        for r in out.objects:
            d = r.pose
            if d is None:
                continue
            i = r.ids[r.followed]
            if r.name in last:
                R_prev, t_prev, i0 = last[r.name]
                jitter_mm.append(1000 * float(np.linalg.norm(d.t_m2c - t_prev)))
                jitter_deg.append(re(d.R_m2c, R_prev))
                if jitter_deg[-1] > 30.0:
                    same = re(nearest_equivalent(d.R_m2c, R_prev, *proc.pipeline.symmetry_of(d.class_idx)), R_prev)
                    flips += same < 15.0
                    switches += same >= 15.0
                id_changes += i != i0
            last[r.name] = (d.R_m2c, d.t_m2c, i)
            o = objects[d.obj_id]
            cands = [x for x in gts if x.obj_id == d.obj_id]
            if cands:
                gt = min(cands, key=lambda x: np.linalg.norm(x.t_m2c - d.t_m2c))
                err = add_s(d.R_m2c, d.t_m2c, gt.R_m2c, gt.t_m2c, o.model_points.numpy(), bool(o.symmetric))
                right += err < 0.1 * o.diameter
                scored += 1
                recall[d.obj_id] = recall.get(d.obj_id, 0) + int(err < 0.1 * o.diameter)
    proc.close()
    in_view = sorted({x.obj_id for _, gts in sequence for x in gts if x.obj_id in objects})
    first, rest = costs[:1], costs[1:]
    return {
        "frames": frames,
        "frames_tracked": tracked,
        "background_detections": merged,
        "tracks_lost": lost,
        "first_frame_ms": first[0],
        "frame_ms": _summary(rest),
        "tracked_stage_ms_p50": {k: float(np.median(v)) for k, v in sorted(stages.items())},
        "jitter_mm_p50": float(np.median(jitter_mm)) if jitter_mm else float("nan"),
        "jitter_deg_p50": float(np.median(jitter_deg)) if jitter_deg else float("nan"),
        "flips": int(flips),
        "pose_switches": int(switches),
        "id_changes": int(id_changes),
        "followed_poses": scored,
        "add_s_right_fraction": right / scored if scored else float("nan"),
        # BOP-style: per object of the scene, the fraction of frames whose pose was right (none published: wrong)
        "add_s_recall_mean": float(np.mean([recall.get(i, 0) / frames for i in in_view])) if in_view else float("nan"),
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


def bench_tracking(repeats: int = 200) -> dict[str, dict]:
    """Tracking against detection, side by side in one run: a static scene of 5 objects with fresh sensor noise
    per frame, and moving-camera sequences (TUNING_SEQUENCES, then HELD_OUT_SEQUENCES; the quick run: the
    static scene alone, 60 frames), the same frames in each mode. Per case: the frame path's cost per frame
    (FrameProcessor from messages: decode, then the whole pipeline or the tracks' ICP), jitter, flips, id
    changes and ADD(-S) of ~/<object>/pose (tracking_run). Track mode runs at a camera's 30 Hz pace, and once
    more with ``background_detection`` on the held-out sequences."""
    import tempfile

    from model.inference.pipeline import PosePipeline
    from model.offline.bop import BopDataset

    from .demo import _checkpoint
    from .stream import make_stream_data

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


def tracking_sequence(trajectory: str, frames: int, seed: int = 960, depth_model: str = "gaussian") -> list:
    """A 30 Hz sequence of one scene of 5 demo objects along a camera ``trajectory`` (model/offline/sensor.py),
    with the sensor noise of ``depth_model``, as [(frame, ground truth)] (rendered once, then cached)."""
    from dataclasses import replace as _replace

    from model.offline.bop import BopDataset
    from model.offline.synth import SynthConfig, generate

    from .resources import config_file

    name = f"bench_sequence_{trajectory}_{frames}"
    if (seed, depth_model) != (960, "gaussian"):
        name += f"_{seed}_{depth_model}"
    out = cache_dir() / name
    if not (out / "synth_stats_train.json").exists():
        cfg = _replace(
            SynthConfig(),
            objects_per_scene=(5, 5),
            distractors=(0, 0),
            trajectory=trajectory,
            depth_model=depth_model,
            elevation_deg=(40.0, 60.0),
        )
        generate(config_file("objects/demo.yaml"), out, 1, frames, seed=seed, workers=1, cfg=cfg, progress=False)
    ds = BopDataset(out, "train")
    return [(ds.frame(s, i), ds.gt(s, i)) for s, i in ds.frames()]


BENCHMARKS: dict[str, Callable[..., dict]] = {
    "adapters": bench_adapters,
    "voting": bench_voting,
    "networks": bench_networks,
    "pipeline": bench_pipeline,
    "node": bench_node,
    "training": bench_training,
    "frame_sizes": bench_frame_sizes,
    "large_frame": bench_large_frame,
    "tracking": bench_tracking,
    "bad_input": bench_bad_input,
}


def machine_info() -> dict[str, object]:
    import torch

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }


def bench_soak(minutes: float, out: Path) -> dict[str, dict]:
    """pose_node against a 30 Hz stream for ``minutes`` after a 2-minute warm-up (rgbd_pose/soak.py)."""
    from .soak import run_soak

    return {f"{minutes:g}min_30hz": run_soak(minutes, out / "soak")}


def run(out: Path, quick: bool = False, only: list[str] | None = None, soak_minutes: float = 0.0) -> dict:
    """Run the selected benchmarks (and the soak when ``soak_minutes`` > 0; ``only=["soak"]``: the soak
    alone, 30 minutes unless given), write OUT/bench.json and OUT/bench.md, return the results."""
    out.mkdir(parents=True, exist_ok=True)
    names = list(only) if only else list(BENCHMARKS)
    if "soak" in names:
        names.remove("soak")
        soak_minutes = soak_minutes or 30.0
    unknown = sorted(set(names) - set(BENCHMARKS))
    if unknown:
        raise ValueError(f"unknown benchmark(s) {unknown}; available: {sorted(BENCHMARKS)} and soak")
    repeats = 50 if quick else 200
    results = {"machine": machine_info(), "quick": quick, "results": {}, "seconds": {}}
    for name in names:
        t0 = time.perf_counter()
        results["results"][name] = BENCHMARKS[name](repeats=repeats)
        results["seconds"][name] = time.perf_counter() - t0  # wall time of the benchmark, its setup included
    if soak_minutes > 0:
        results["results"]["soak"] = bench_soak(soak_minutes, out)
    (out / "bench.json").write_text(json.dumps(results, indent=2) + "\n")
    (out / "bench.md").write_text(to_markdown(results))
    return results


def to_markdown(results: dict) -> str:
    m = results["machine"]
    lines = [
        f"Machine: {m['processor']}, {m['cpus']} CPUs, torch {m['torch']} ({m['torch_threads']} threads), "
        f"GPU: {m['cuda'] or 'none'}",
        "",
        "| Benchmark | Case | p50 [ms] | p95 [ms] | n |",
        "|---|---|---|---|---|",
    ]
    for bench, cases in results["results"].items():
        if bench == "soak":
            continue
        for case, r in cases.items():
            if "p50_ms" in r:  # the tracking rows have their own table
                lines.append(f"| {bench} | {case} | {r['p50_ms']:.3f} | {r['p95_ms']:.3f} | {r['n']} |")
    tracking = results["results"].get("tracking", {})
    if tracking:
        lines += [
            "",
            "| Tracking case | split | frames (tracked) | tracks lost | frame p50 [ms] | jitter p50 [mm, deg] | flips "
            "| other turns > 30 deg | id changes | ADD(-S) right | mean ADD(-S) recall "
            "| tracked frame p50 [ms]: decode, region, ICP, checks, all tracks |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for case, r in tracking.items():
            recall = r.get("add_s_recall_mean")
            st = r.get("tracked_stage_ms_p50") or {}
            keys = ("decode", "track_region", "track_icp", "track_checks", "track")
            stages = ", ".join(f"{st[k]:.1f}" for k in keys) if all(k in st for k in keys) else "-"
            lines.append(
                f"| {case} | {r.get('split', 'tuning')} | {r['frames']} ({r['frames_tracked']}) | {r['tracks_lost']} | "
                f"{r['frame_ms']['p50_ms']:.1f} | {r['jitter_mm_p50']:.2f}, {r['jitter_deg_p50']:.2f} | {r['flips']} | "
                f"{r.get('pose_switches', '-')} | {r['id_changes']} | "
                f"{100 * r['add_s_right_fraction']:.1f}% of {r['followed_poses']} | "
                + (f"{100 * recall:.1f}% |" if recall is not None else "- |")
                + f" {stages} |"
            )
    sizes = results["results"].get("frame_sizes", {})
    if sizes:
        lines += [
            "",
            "| Frame | bound | p50 [ms] | peak RSS [MB] | RSS after load [MB] | working scale |",
            "|---|---|---|---|---|---|",
        ]
        for case, r in sizes.items():
            peak = f"> {r['peak_rss_mb']:.0f} (stopped)" if r.get("over") else f"{r['peak_rss_mb']:.0f}"
            lens = ", wide-lens K" if r.get("keep_focal") else ""
            bound = "none" if case.endswith("unbounded") else "defaults"
            lines.append(
                f"| {r['width']}x{r['height']}{lens} | {bound} | "
                f"{r['p50_ms']:.0f} | {peak} | {r.get('rss_after_load_mb', float('nan')):.0f} | "
                f"{r.get('working_scale', float('nan')):.2f} |"
            )
    large = results["results"].get("large_frame", {})
    if large:
        lines += [
            "",
            "| Large frame, then a good one 50 ms later | good frame answered p50 [ms] | max [ms] | "
            "large frame answered | its answer p50 [ms] |",
            "|---|---|---|---|---|",
        ]
        for case, r in large.items():
            own = "-" if r["large_frame_p50_ms"] is None else f"{r['large_frame_p50_ms']:.0f}"
            lines.append(
                f"| {case} | {r['p50_ms']:.0f} | {r['max_ms']:.0f} | {r['large_frame_answered']} of {r['n']} | {own} |"
            )
    for r in results["results"].get("soak", {}).values():
        from .soak import to_markdown as soak_markdown

        lines += ["", soak_markdown(r).rstrip()]
    node = results["results"].get("node", {})
    if node:
        lines += [
            "",
            "| Node run | published | processed | processed rate [Hz] | poses / frame | "
            "node inference p50 [ms] | node ROS overhead p50 [ms] | checkpoint |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for case, r in node.items():
            fmt = lambda x: "-" if x is None else f"{x:.2f}"  # noqa: E731
            lines.append(
                f"| {case} | {r['published_frames']} | {r['processed_frames']} | "
                f"{fmt(r['processed_rate_hz'])} | {r['poses_per_frame']:.1f} | "
                f"{fmt(r['node_inference_p50_ms'])} | {fmt(r['node_ros_overhead_p50_ms'])} | "
                f"{r['checkpoint']} |"
            )
    bad = results["results"].get("bad_input", {})
    if bad:
        lines += [
            "",
            "| Bad input, 20 Hz, mode track | good sets sent | answered | fraction | of the control's | "
            "mutated sets answered | malformed sets answered |",
            "|---|---|---|---|---|---|---|",
        ]
        for case, r in bad.items():
            if case == "node":
                continue
            rel = r.get("relative_to_control")
            lines.append(
                f"| {case} | {r['good_sent']} | {r['good_answered']} | {r['good_answered_fraction']:.2f} | "
                f"{'-' if rel is None else f'{rel:.2f}'} | {r['bad_answered']} of {r['bad_sent']} | "
                f"{r['malformed_answered']} |"
            )
        n = bad["node"]
        lines.append(
            f"\nNode log: {n['tracebacks']} tracebacks, {n['numpy_warnings']} numpy warnings; RSS "
            f"{n['rss_start_mb']:.0f} MB at the start, {n['rss_end_mb']:.0f} MB at the end, "
            f"peak {n['rss_peak_mb']:.0f} MB"
        )
    for case, r in results["results"].get("training", {}).items():
        lines += [
            "",
            f"Training throughput, {case}: {r['samples_per_s']:.1f} samples/s (compute only, batch {r['batch']})",
        ]
    seconds = results.get("seconds", {})
    if seconds:
        lines += ["", "Wall time per benchmark [s]: " + ", ".join(f"{k} {v:.0f}" for k, v in seconds.items())]
    return "\n".join(lines) + "\n"
