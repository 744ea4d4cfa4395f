"""``make demo`` / ``rgbd-pose demo``: the main job end to end, over loopback DDS.

1. a synthetic camera sweeping to and fro over one scene of the demo objects, then cut to another scene
   (pybullet, 30 Hz orbit sequences, rendered once and cached);
2. the ``pose_node`` executable with the demo checkpoint and its defaults (``mode`` track: the objects are
   detected, then followed by ICP frame to frame, and detected again when the view changes), as its own process;
3. the stream published at 30 Hz by another process (rgb8 + 32FC1 + CameraInfo);
4. per object: the last pose, its sigma, and ADD(-S) against ground truth over the frames the node processed;
   the node's rate, latency, tracked frames and detections;
5. the same stream through ``mode`` detect (every frame detected), for its rate and latency beside them;
6. the node's ~/debug_image (from the detect run) saved as an overlay PNG.

Every figure printed is measured in this run.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from pose_node.install import resolve_checkpoint

from .resources import apply_loopback_dds, cache_dir

STREAM_SEED = 20261212  # not a training seed (docs/training.md)
SEQUENCE = dict(scenes=2, frames=45, trajectory="orbit", orbit_deg_s=5.0)  # per scene 1.5 s of a 5 deg/s orbit
PINGPONG = 1  # each scene's orbit played forth and back once (2.9 s), then a cut to the next scene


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


def _values(status) -> dict:
    return {kv.key: kv.value for kv in status.values} if status is not None else {}


def _max_rate(rec) -> str | None:
    """The highest rate_hz the node reported while frames arrived (its last message, after the stream, says 0)."""
    rates = [
        _number(kv.value)
        for a in rec.diagnostics
        for st in a.status
        if st.name.endswith(": node")
        for kv in st.values
        if kv.key == "rate_hz"
    ]
    rates = [r for r in rates if r is not None]
    return f"{max(rates):.1f}" if rates else None


def _scored(rec, ds, ckpt_objects) -> list[dict]:
    """score_frame records of every processed frame's ~/<object>/poses against its ground truth."""
    from model.offline.scoring import score_frame
    from msg_adapters import pose_to_matrix

    objects = {o.obj_id: o for o in ckpt_objects}
    frame_of = {r["stamp_ns"]: (r["scene_id"], r["im_id"]) for r in rec.index}
    records = []
    for stamp, per in rec.arrays.items():
        if stamp not in frame_of:
            continue
        scene_id, im_id = frame_of[stamp]
        published = [
            SimpleNamespace(obj_id=o.obj_id, R_m2c=R, t_m2c=t, sigma=None, degenerate=False)
            for o in ckpt_objects
            if o.name in per
            for R, t in map(pose_to_matrix, per[o.name][1].poses)
        ]
        records += score_frame(published, ds.gt(scene_id, im_id), objects, scene_id, im_id)
    return records


def _accuracy(records, o) -> tuple[float | None, str, str]:
    """(fraction right, its text, mean ADD(-S) [mm] text) of object ``o``'s records."""
    rs = [r for r in records if r["obj_id"] == o.obj_id]
    err = np.array([r["adds"] if o.symmetric else r["add"] for r in rs])
    if not err.size:
        return None, "not in view", "-"
    acc = float(np.mean(err < 0.1 * o.diameter))
    finite = err[np.isfinite(err)]
    return acc, f"{100 * acc:.0f}% of {err.size}", f"{1000 * finite.mean():.1f}" if finite.size else "-"


def _rate_line(label: str, rec, rate_hz: float) -> str:
    v = _values(rec.last_status("node"))
    lat = rec.latencies_ms()
    rate = rec.processed_rate_hz() or 0.0
    gap = rec.gap_ms(50.0) or float("nan")  # ms between the stamps of consecutive processed frames
    line = (
        f"{label}: processed {len(rec.arrays)} of {len(rec.index)} frames published at {rate_hz:g} Hz, {rate:.1f} Hz; "
        f"median interval between processed frames {gap:.0f} ms ({1e3 / gap:.1f} Hz); "
        f"latency (publish -> poses received) p50 {np.percentile(lat, 50) if lat.size else float('nan'):.0f} ms, "
        f"p95 {np.percentile(lat, 95) if lat.size else float('nan'):.0f} ms; "
        f"inference p50 {v.get('inference_p50_ms')} ms"
    )
    if v.get("frames_tracked") is not None:
        processed = _number(v.get("frames_processed")) or 0
        tracked = _number(v.get("frames_tracked")) or 0
        line += (
            f"; {tracked:.0f} frames tracked, {processed - tracked:.0f} detected, {v.get('tracks_lost')} tracks lost"
        )
    return line


def run(seconds: float = 12.0, detect_seconds: float = 5.0, rate_hz: float = 30.0, out: str | Path = "demo_out") -> int:
    env = apply_loopback_dds()
    print(
        f"rgbd_pose demo: DDS on loopback (domain {env['ROS_DOMAIN_ID']}, "
        f"profile {env['FASTRTPS_DEFAULT_PROFILES_FILE']})"
    )
    import cv2

    from model.inference.checkpoint import checkpoint_objects
    from model.offline.bop import BopDataset
    from msg_adapters import image_to_numpy, pose_to_matrix, ros_to_quaternion

    from .stream import make_stream_data, run_stream

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n_scenes, n_frames, trajectory = SEQUENCE["scenes"], SEQUENCE["frames"], SEQUENCE["trajectory"]
    speed = SEQUENCE["orbit_deg_s"]
    cache = cache_dir() / f"demo_sequence_{STREAM_SEED}_{n_scenes}x{n_frames}_{trajectory}{speed:g}"
    data = make_stream_data(
        cache,
        frames=n_frames,
        objects_per_frame=(4, 5),
        seed=STREAM_SEED,
        scenes=n_scenes,
        trajectory=trajectory,
        orbit_deg_s=speed,
    )
    ds = BopDataset(data, "train")
    sweep_s = PINGPONG * 2 * (n_frames - 1) / 30.0
    print(
        f"stream: {n_scenes} synthetic scenes of the demo objects (seed {STREAM_SEED}), 640x480 at {rate_hz:g} Hz; "
        f"the camera orbits each scene at {speed:g} deg/s and back ({sweep_s:.1f} s), then cuts to the next"
    )
    with tempfile.TemporaryDirectory() as tmp:
        ckpt, trained = _checkpoint(Path(tmp))
        ckpt_objects = checkpoint_objects(ckpt)
        names = [o.name for o in ckpt_objects]
        print(f"pose_node: checkpoint {ckpt}{'' if trained else ' (random weights)'}")
        print(f"pose_node, defaults (mode track): {seconds:g} s of the stream ...", flush=True)
        track = run_stream(data, ckpt, names, rate_hz=rate_hz, frames=int(seconds * rate_hz), pingpong=PINGPONG)
        print(f"pose_node, mode detect: {detect_seconds:g} s of the stream ...", flush=True)
        detect = run_stream(
            data,
            ckpt,
            names,
            rate_hz=rate_hz,
            frames=int(detect_seconds * rate_hz),
            params={"mode": "detect", "publish_debug": True},
            pingpong=PINGPONG,
        )
    records = _scored(track, ds, ckpt_objects)
    print("\nmode track (the default), per object over the frames it processed:\n")
    print("| object | sym | last pose t [m] | last pose q (x, y, z, w) | sigma | ADD(-S) < 0.1 d | mean ADD(-S) [mm] |")
    print("|---|---|---|---|---|---|---|")
    accs = []
    for o in ckpt_objects:
        name = o.name
        last = max((s for s in track.poses if name in track.poses[s]), default=None)
        t_txt = q_txt = "not published"
        if last is not None:
            t = pose_to_matrix(track.poses[last][name].pose)[1]
            q = ros_to_quaternion(track.poses[last][name].pose.orientation)  # internal (w, x, y, z)
            t_txt = ", ".join(f"{v:+.3f}" for v in t)
            q_txt = ", ".join(f"{v:+.3f}" for v in (q[1], q[2], q[3], q[0]))
        sigma = _values(track.last_status(name)).get("sigma", "")
        acc, acc_txt, mean_mm = _accuracy(records, o)
        if acc is not None:
            accs.append(acc)
        print(f"| {name} | {'yes' if o.symmetric else 'no'} | {t_txt} | {q_txt} | {sigma} | {acc_txt} | {mean_mm} |")
    meaningless = "" if trained else " (random weights: meaningless)"
    detect_records = _scored(detect, ds, ckpt_objects)
    detect_accs = [a for o in ckpt_objects if (a := _accuracy(detect_records, o)[0]) is not None]
    print()
    for label, a in (("mode track", accs), ("mode detect", detect_accs)):
        if a:
            print(f"mean ADD(-S) accuracy over objects in view, {label}: {100 * np.mean(a):.1f}%{meaningless}")
    print(_rate_line("mode track (the default)", track, rate_hz))
    print(_rate_line("mode detect", detect, rate_hz))
    v = _values(track.last_status("node"))
    print(
        f"node (mode track): highest rate_hz on /diagnostics {_max_rate(track)}, latency p50 "
        f"{v.get('latency_p50_ms')} ms / p95 {v.get('latency_p95_ms')} ms (sync to published), "
        f"ROS overhead p50 {v.get('ros_overhead_p50_ms')} ms, dropped {v.get('frames_dropped')} "
        f"(the node takes the newest frame), device {v.get('device')}"
    )
    if detect.debug_image is not None:
        png = out / "overlay.png"
        cv2.imwrite(str(png), cv2.cvtColor(np.ascontiguousarray(image_to_numpy(detect.debug_image)), cv2.COLOR_RGB2BGR))
        print(f"overlay (projected model points and axes, from ~/debug_image): {png}")
    for label, rec in (("mode track", track), ("mode detect", detect)):
        if not rec.arrays:
            print(f"ERROR: the node published no pose in {label}; its output:\n" + rec.node_output[-3000:])
            return 1
    return 0
