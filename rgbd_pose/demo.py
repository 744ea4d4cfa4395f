"""``make demo`` / ``rgbd-pose demo``: the main job end to end, over loopback DDS.

1. a short synthetic camera stream of the demo objects (pybullet, cached);
2. the ``pose_node`` executable with the demo checkpoint, as its own process;
3. the stream published by another process (rgb8 + 32FC1 + CameraInfo);
4. per object: the last pose, its sigma, and ADD(-S) against ground truth over
   the frames the node processed; the node's rate, latency and drops;
5. the node's ~/debug_image saved as an overlay PNG.

Every figure printed is measured in this run.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from model.inference.checkpoint import resolve_checkpoint

from .resources import apply_loopback_dds, cache_dir

STREAM_SEED = 20261212  # not a training seed (docs/training.md)


def _checkpoint(tmp: Path) -> tuple[Path, bool]:
    try:
        return resolve_checkpoint(""), True
    except FileNotFoundError as exc:
        print(f"WARNING: {exc}\nWARNING: running with RANDOM weights: the plumbing is real, the poses are not.")
        import torch

        from model import build_pose_net, build_seg_net
        from model.inference.checkpoint import object_meta, save_pose_checkpoint, save_seg_checkpoint
        from model.inference.objects import load_object_set

        from .resources import config_file

        objects = load_object_set(config_file("objects/demo.yaml"))
        torch.manual_seed(0)
        save_pose_checkpoint(tmp / "pose.pt", build_pose_net("lite", n_objects=len(objects)), object_meta(objects))
        save_seg_checkpoint(
            tmp / "seg.pt", build_seg_net("lite", n_classes=len(objects) + 1), [o.obj_id for o in objects]
        )
        return tmp, False


def _number(text) -> float | None:
    """A diagnostics value as a float; None when it is not a finite number."""
    try:
        x = float(text)
    except (TypeError, ValueError):
        return None
    return x if np.isfinite(x) else None


def run(frames: int = 40, rate_hz: float = 10.0, out: str | Path = "demo_out", images: int = 10) -> int:
    env = apply_loopback_dds()
    print(
        f"rgbd_pose demo: DDS on loopback (domain {env['ROS_DOMAIN_ID']}, "
        f"profile {env['FASTRTPS_DEFAULT_PROFILES_FILE']})"
    )
    import cv2

    from model.inference.checkpoint import checkpoint_objects
    from model.offline.bop import BopDataset
    from model.offline.evaluate import score_frame
    from msg_adapters import image_to_numpy, pose_to_matrix, ros_to_quaternion

    from .stream import make_stream_data, run_stream

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cache = cache_dir() / f"demo_stream_{STREAM_SEED}_{images}"
    data = make_stream_data(cache, frames=images, objects_per_frame=(3, 5), seed=STREAM_SEED)
    ds = BopDataset(data, "train")
    print(
        f"stream: {images} synthetic 640x480 frames of the demo objects (seed {STREAM_SEED}), "
        f"published {frames} times at {rate_hz:g} Hz"
    )
    with tempfile.TemporaryDirectory() as tmp:
        ckpt, trained = _checkpoint(Path(tmp))
        ckpt_objects = checkpoint_objects(ckpt)
        objects = {o.obj_id: o for o in ckpt_objects}
        names = [o.name for o in ckpt_objects]
        print(f"pose_node: checkpoint {ckpt}{'' if trained else ' (random weights)'}")
        rec = run_stream(data, ckpt, names, rate_hz=rate_hz, frames=frames, params={"publish_debug": True})
    frame_of = {r["stamp_ns"]: (r["scene_id"], r["im_id"]) for r in rec.index}
    records = []
    for stamp, per in rec.arrays.items():
        if stamp not in frame_of:
            continue
        scene_id, im_id = frame_of[stamp]
        published = [
            SimpleNamespace(obj_id=o.obj_id, R_m2c=R, t_m2c=t, sigma=None, degenerate=False)
            for o in ckpt_objects
            for R, t in map(pose_to_matrix, per[o.name][1].poses)
        ]
        records += score_frame(published, ds.gt(scene_id, im_id), objects, scene_id, im_id)
    print(
        f"\nprocessed {len(rec.arrays)} of {len(rec.index)} published frames "
        f"(the node always takes the newest frame; the rest are dropped and counted)\n"
    )
    print("| object | sym | last pose t [m] | last pose q (x, y, z, w) | sigma | ADD(-S) < 0.1 d | mean ADD(-S) [mm] |")
    print("|---|---|---|---|---|---|---|")
    accs = []
    for o in ckpt_objects:
        name = o.name
        last = max((s for s in rec.poses if name in rec.poses[s]), default=None)
        t_txt = q_txt = "not published"
        if last is not None:
            t = pose_to_matrix(rec.poses[last][name].pose)[1]
            q = ros_to_quaternion(rec.poses[last][name].pose.orientation)  # internal (w, x, y, z)
            t_txt = ", ".join(f"{v:+.3f}" for v in t)
            q_txt = ", ".join(f"{v:+.3f}" for v in (q[1], q[2], q[3], q[0]))
        st = rec.last_status(name)
        sigma = next((kv.value for kv in st.values if kv.key == "sigma"), "") if st else ""
        rs = [r for r in records if r["obj_id"] == o.obj_id]
        err = np.array([r["adds"] if o.symmetric else r["add"] for r in rs])
        if err.size:
            acc = float(np.mean(err < 0.1 * o.diameter))
            accs.append(acc)
            finite = err[np.isfinite(err)]
            mean_mm = f"{1000 * finite.mean():.1f}" if finite.size else "-"
            acc_txt = f"{100 * acc:.0f}% of {err.size}"
        else:
            acc_txt, mean_mm = "not in view", "-"
        print(f"| {name} | {'yes' if o.symmetric else 'no'} | {t_txt} | {q_txt} | {sigma} | {acc_txt} | {mean_mm} |")
    if accs:
        print(
            f"\nmean ADD(-S) accuracy over objects in view: {100 * np.mean(accs):.1f}%"
            + ("" if trained else " (random weights: meaningless)")
        )
    node = rec.last_status("node")
    if node is not None:
        v = {kv.key: kv.value for kv in node.values}
        # the last message comes after the stream ended, when the node rightly reports 0 Hz: quote the
        # highest rate it reported while frames were arriving
        rates = [
            _number(kv.value)
            for a in rec.diagnostics
            for st in a.status
            if st.name.endswith(": node")
            for kv in st.values
            if kv.key == "rate_hz"
        ]
        rates = [r for r in rates if r is not None]
        v["rate_hz"] = f"{max(rates):.1f}" if rates else v.get("rate_hz")
        print(
            f"node: rate {v.get('rate_hz')} Hz (while streaming), latency p50 {v.get('latency_p50_ms')} ms / p95 "
            f"{v.get('latency_p95_ms')} ms (sync to published), inference p50 {v.get('inference_p50_ms')} ms, "
            f"ROS overhead p50 {v.get('ros_overhead_p50_ms')} ms, dropped {v.get('frames_dropped')}, "
            f"device {v.get('device')}"
        )
    lat = rec.latencies_ms()
    if lat.size:
        print(
            f"end to end (publish -> pose received, across processes): p50 {np.percentile(lat, 50):.0f} ms, "
            f"p95 {np.percentile(lat, 95):.0f} ms; processed rate {rec.processed_rate_hz() or 0:.1f} Hz"
        )
    if rec.debug_image is not None:
        png = out / "overlay.png"
        cv2.imwrite(str(png), cv2.cvtColor(np.ascontiguousarray(image_to_numpy(rec.debug_image)), cv2.COLOR_RGB2BGR))
        print(f"overlay (projected model points and axes, from ~/debug_image): {png}")
    if not rec.arrays:
        print("ERROR: the node published no pose; its output:\n" + rec.node_output[-3000:])
        return 1
    return 0
