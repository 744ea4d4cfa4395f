"""A synthetic camera stream through a pose_node process, for ``make demo`` and the node benchmark.

Three processes, all on the loopback DDS profile:

* ``python -m rgbd_pose.stream publish``: plays the frames of a BOP dataset as
  rgb8 + 32FC1 depth + CameraInfo at a fixed rate. Each frame's stamp is the wall
  clock at publish time, and the stamp -> (scene_id, im_id) index is written to a
  JSON file, so any listener can match outputs to ground truth and compute
  end-to-end latency as receive time minus stamp (one clock, one machine);
* the ``pose_node`` executable, started with the given parameters;
* this process, which records every PoseArray, PoseStamped and /diagnostics
  message with its receive time.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .resources import apply_loopback_dds, config_file, loopback_dds_env, pick_domain_id

FRAME_ID = "camera_color_optical_frame"


def make_stream_data(
    out: Path,
    frames: int,
    objects_per_frame: tuple[int, int],
    seed: int,
    distractors: tuple[int, int] = (0, 2),
    scenes: int = 1,
    trajectory: str = "none",
    orbit_deg_s: float | None = None,
) -> Path:
    """A synthetic BOP dataset (split ``train``) of the demo objects, ``scenes`` scenes of ``frames`` images each;
    ``trajectory`` (model/offline/sensor.py): a camera moving at 30 Hz through each scene (an orbit at
    ``orbit_deg_s``, default the generator's), else a random view per image. Reused when present."""
    from model.offline.synth import SynthConfig, generate

    out = Path(out)
    if (out / "synth_stats_train.json").exists():
        return out
    cfg = replace(SynthConfig(), objects_per_scene=objects_per_frame, distractors=distractors, trajectory=trajectory)
    if orbit_deg_s is not None:
        cfg = replace(cfg, orbit_deg_s=orbit_deg_s)
    generate(
        config_file("objects/demo.yaml"),
        out,
        scenes=scenes,
        images_per_scene=frames,
        seed=seed,
        workers=1,
        cfg=cfg,
        progress=False,
    )
    return out


def play_order(frames: list[tuple[int, int]], pingpong: int = 0) -> list[tuple[int, int]]:
    """The order a stream plays a split's (scene_id, im_id) frames in: as listed, or with ``pingpong`` = n each
    scene's sequence forth and back n times before the next scene (a camera that sweeps to and fro without a
    jump, then a cut to the next scene)."""
    if pingpong <= 0:
        return list(frames)
    order = []
    for scene in dict.fromkeys(s for s, _ in frames):
        seq = [f for f in frames if f[0] == scene]
        order += (seq + seq[-2:0:-1]) * pingpong
    return order


def wait_matched(pubs, timeout_s: float, alive=lambda: True) -> bool:
    """True once every publisher has a subscriber (plus a settle: matched is not ready, and readers
    lose the first messages without it); False after ``timeout_s`` or when ``alive()`` turns false."""
    deadline = time.monotonic() + timeout_s
    while any(p.get_subscription_count() == 0 for p in pubs):
        if time.monotonic() > deadline or not alive():
            return False
        time.sleep(0.05)
    time.sleep(1.0)
    return True


def _publish_main(args) -> int:
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, Image
    from std_msgs.msg import Header

    from model.offline.bop import BopDataset
    from msg_adapters import intrinsics_to_camera_info, numpy_to_image

    ds = BopDataset(args.data, args.split)
    built = {}
    for scene_id, im_id in ds.frames():  # build every message first: publishing must keep the rate
        f = ds.frame(scene_id, im_id)
        h = Header(frame_id=FRAME_ID)
        built[scene_id, im_id] = (
            numpy_to_image(f.rgb, "rgb8", h),
            numpy_to_image(np.asarray(f.depth_m, np.float32), "32FC1", h),
            intrinsics_to_camera_info(f.K, f.rgb.shape[1], f.rgb.shape[0], h),
        )
    msgs = [(key, *built[key]) for key in play_order(ds.frames(), args.pingpong)]
    rclpy.init()
    node = rclpy.create_node("rgbd_pose_stream")
    q = qos_profile_sensor_data
    pubs = [
        node.create_publisher(Image, args.rgb_topic, q),
        node.create_publisher(Image, args.depth_topic, q),
        node.create_publisher(CameraInfo, args.info_topic, q),
    ]
    if not wait_matched(pubs, args.match_timeout):
        print("stream: no subscriber matched", file=sys.stderr)
        return 3
    index = []
    period = 1.0 / args.rate
    t_next = time.monotonic()
    n = args.frames or len(msgs)
    for k in range(n):
        key, rgb, depth, info = msgs[k % len(msgs)]
        now = time.time_ns()
        stamp = rclpy.time.Time(nanoseconds=now).to_msg()
        for msg in (rgb, depth, info):
            msg.header.stamp = stamp
        pubs[2].publish(info)
        pubs[0].publish(rgb)
        pubs[1].publish(depth)
        index.append({"stamp_ns": now, "scene_id": key[0], "im_id": key[1]})
        t_next += period
        time.sleep(max(0.0, t_next - time.monotonic()))
    Path(args.index).write_text(json.dumps(index) + "\n")
    time.sleep(0.5)
    node.destroy_node()
    rclpy.shutdown()
    return 0


class NodeProcess:
    """A ``pose_node`` process (the shipped YAML, ``params`` as ``-p``) and, in this process, an rclpy
    context spun in the background for the node that talks to it. Used by run_stream and replay."""

    def __init__(
        self,
        params: dict,
        domain_id: int | None = None,
        client_name: str = "rgbd_pose_client",
        qos: dict[str, dict[str, object]] | None = None,
    ):
        """``qos``: topic -> {"subscription" or "publisher": {policy: value}}, the node's qos_overrides
        (given in a params file: their names hold the topic's slashes)."""
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.domain = pick_domain_id() if domain_id is None else domain_id
        self.env = {**os.environ, **loopback_dds_env(self.domain), "PYTHONUNBUFFERED": "1"}
        apply_loopback_dds(self.domain)
        cmd = [
            sys.executable,
            "-m",
            "pose_node.main",
            "--ros-args",
            "--params-file",
            str(config_file("pose_node.yaml")),
        ]
        self._qos_file = None
        if qos:
            import yaml

            fd, name = tempfile.mkstemp(prefix="rgbd_pose_qos_", suffix=".yaml")
            with os.fdopen(fd, "w") as fh:
                plain = json.loads(json.dumps(qos))  # no shared objects: rcl's parser refuses YAML aliases
                yaml.safe_dump({"/**": {"ros__parameters": {"qos_overrides": plain}}}, fh)
            self._qos_file = Path(name)
            cmd += ["--params-file", name]
        for k, v in params.items():
            cmd += ["-p", f"{k}:={str(v).lower() if isinstance(v, bool) else v}"]
        self.proc = subprocess.Popen(cmd, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=lambda: self.lines.extend(self.proc.stdout), daemon=True)
        self._reader.start()
        self.ctx = Context()
        try:
            rclpy.init(context=self.ctx, domain_id=self.domain)
            self.node = rclpy.create_node(client_name, context=self.ctx)
            self.executor = SingleThreadedExecutor(context=self.ctx)
            self.executor.add_node(self.node)
        except BaseException:
            self._stop_process()  # never leave a pose_node behind
            raise
        threading.Thread(target=self._spin, daemon=True).start()

    def _spin(self) -> None:
        import traceback

        while self.ctx.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:
                if not self.ctx.ok():
                    return  # shutdown race
                traceback.print_exc()  # a failing callback: say so, keep receiving

    def _stop_process(self) -> None:
        if self._qos_file is not None:
            self._qos_file.unlink(missing_ok=True)
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=20)
        self._reader.join(timeout=5)  # the log's last lines

    def log(self, last: int | None = None) -> str:
        return "".join(self.lines[-last:] if last else self.lines)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self) -> None:
        import rclpy

        self._stop_process()
        self.executor.shutdown(timeout_sec=1)
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


@dataclass
class Recording:
    index: list[dict]  # published frames: stamp_ns, scene_id, im_id
    arrays: dict[int, dict[str, tuple[float, object]]] = field(default_factory=dict)  # stamp -> name -> (t, msg)
    poses: dict[int, dict[str, object]] = field(default_factory=dict)
    detections: dict[int, object] = field(default_factory=dict)  # stamp -> ~/detections (Detection3DArray)
    diagnostics: list = field(default_factory=list)
    debug_image: object = None
    node_output: str = ""

    def latencies_ms(self) -> np.ndarray:
        """Per processed frame: receive time of its last PoseArray minus its stamp."""
        return np.array([(max(t for t, _ in per.values()) * 1e9 - stamp) / 1e6 for stamp, per in self.arrays.items()])

    def processed_rate_hz(self, second_half: bool = False) -> float | None:
        """Processed frames per second of stream time, between the first and the last processed frame's
        stamps; ``second_half``: over the later half of that span only (the rate once the first detection
        is done, as a stream of minutes sees it)."""
        stamps = sorted(self.arrays)
        if second_half and len(stamps) >= 2:
            mid = (stamps[0] + stamps[-1]) / 2
            stamps = [s for s in stamps if s >= mid]
        if len(stamps) < 2:
            return None
        return (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9)

    def gap_ms(self, q: float = 100.0) -> float | None:
        """The ``q``-th percentile [ms] of the stamp intervals between consecutive processed frames (100: the
        longest): how long a consumer waits for the next pose."""
        stamps = sorted(self.arrays)
        if len(stamps) < 2:
            return None
        return float(np.percentile(np.diff(stamps) / 1e6, q))

    def last_status(self, suffix: str):
        for arr in reversed(self.diagnostics):
            for s in arr.status:
                if s.name.endswith(": " + suffix):
                    return s
        return None


def run_stream(
    data: Path,
    checkpoint: Path | None,
    object_names: list[str],
    rate_hz: float,
    frames: int,
    params: dict | None = None,
    domain_id: int | None = None,
    timeout_s: float = 600.0,
    settle_s: float = 3.0,
    pingpong: int = 0,
) -> Recording:
    """Start pose_node and the stream publisher as processes, record what the node publishes (``pingpong``:
    the publisher's play order, play_order)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseArray, PoseStamped
    from sensor_msgs.msg import Image
    from vision_msgs.msg import Detection3DArray

    node_args = {"diagnostics_period": 0.5, **(params or {})}
    if checkpoint is not None:
        node_args["checkpoint"] = str(checkpoint)
    np_ = NodeProcess(node_args, domain_id, "rgbd_pose_stream_listener")
    listener, env = np_.node, np_.env
    lock = threading.Lock()
    rec = Recording(index=[])

    def on_array(msg, name):
        t = time.time()
        with lock:
            rec.arrays.setdefault(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec, {})[name] = (t, msg)

    def on_pose(msg, name):
        with lock:
            rec.poses.setdefault(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec, {})[name] = msg

    for name in object_names:
        listener.create_subscription(PoseArray, f"/pose_node/{name}/poses", lambda m, n=name: on_array(m, n), 50)
        listener.create_subscription(PoseStamped, f"/pose_node/{name}/pose", lambda m, n=name: on_pose(m, n), 50)

    def on_detections(msg):
        with lock:
            rec.detections[msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec] = msg

    listener.create_subscription(Detection3DArray, "/pose_node/detections", on_detections, 50)
    listener.create_subscription(DiagnosticArray, "/diagnostics", lambda m: rec.diagnostics.append(m), 50)
    listener.create_subscription(Image, "/pose_node/debug_image", lambda m: setattr(rec, "debug_image", m), 2)
    index_file = Path(tempfile.mkstemp(prefix="rgbd_pose_stream_", suffix=".json")[1])
    pub_proc = None
    try:
        # wait for the node to come up (it subscribes on activate), then play the stream
        deadline = time.monotonic() + 120
        while not any(s.name.endswith(": node") for a in rec.diagnostics for s in a.status):
            if not np_.alive() or time.monotonic() > deadline:
                raise RuntimeError("pose_node did not start:\n" + np_.log())
            time.sleep(0.1)
        pub_cmd = publisher_command(data, rate_hz, frames, index_file, pingpong)
        pub_proc = subprocess.run(pub_cmd, env=env, capture_output=True, text=True, timeout=timeout_s)
        if pub_proc.returncode != 0:
            raise RuntimeError(f"stream publisher failed ({pub_proc.returncode}): {pub_proc.stderr[-2000:]}")
        time.sleep(settle_s)  # the last frames are still in the node
        rec.index = json.loads(index_file.read_text())
    finally:
        np_.close()
        index_file.unlink(missing_ok=True)
        rec.node_output = np_.log()
    return rec


def publisher_command(data, rate_hz: float, frames: int, index_file, pingpong: int = 0) -> list[str]:
    """The command of a stream publisher process (``main``'s ``publish``): ``data``'s train split at ``rate_hz``,
    in ``play_order(pingpong)``."""
    return [
        sys.executable,
        "-m",
        "rgbd_pose.stream",
        "publish",
        "--data",
        str(data),
        "--rate",
        str(rate_hz),
        "--frames",
        str(frames),
        "--index",
        str(index_file),
        "--pingpong",
        str(pingpong),
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rgbd_pose.stream")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("publish", help="play a BOP split as a camera stream")
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="train")
    p.add_argument("--rate", type=float, default=30.0)
    p.add_argument("--frames", type=int, default=0, help="frames to publish (0: each once); loops over the split")
    p.add_argument("--index", required=True, help="JSON file for the stamp -> frame index")
    p.add_argument(
        "--pingpong", type=int, default=0, help="play each scene forth and back this many times, then the next scene"
    )
    from pose_node.params import default_topics

    topics = default_topics()
    p.add_argument("--rgb-topic", default=topics["rgb"])
    p.add_argument("--depth-topic", default=topics["depth"])
    p.add_argument("--info-topic", default=topics["camera_info"])
    p.add_argument("--match-timeout", type=float, default=60.0)
    p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (loopback DDS is always applied)")
    args = ap.parse_args(argv)
    own = ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID", "FASTRTPS_DEFAULT_PROFILES_FILE")
    if args.domain_id is not None or not all(k in os.environ for k in own):
        env = apply_loopback_dds(args.domain_id)  # started by hand: still loopback only
        print(f"stream: loopback DDS, domain {env['ROS_DOMAIN_ID']}", file=sys.stderr)
    return _publish_main(args)


if __name__ == "__main__":
    sys.exit(main())
