"""``pipeline``: per-stage latency of one frame through the node's code path, and the inference options."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from .fixtures import bench_frame, bench_frame_messages
from .timing import summary

# inference options measured besides the default (fp32, NCHW, eager): (name, device types, options,
# instance counts); the compiled one compiles per batch shape (a minute or so each), so one count
PIPELINE_VARIANTS = (
    ("bf16_cl", ("cpu", "cuda"), dict(precision="bf16", channels_last=True), (1, 5, 10)),
    ("fp16_cl", ("cuda",), dict(precision="fp16", channels_last=True), (1, 5, 10)),
    ("bf16_cl_graphs", ("cuda",), dict(precision="bf16", channels_last=True, compile="reduce-overhead"), (5,)),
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

    from ..demo import _checkpoint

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
        out.update({f"{n}inst_{k}": summary(v) for k, v in stages.items()})
    return out
