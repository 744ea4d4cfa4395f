"""Measure RGB-D delivery over the loopback DDS profile between two processes.

``python -m rgbd_pose.dds_probe --frames N --rate HZ`` publishes N synthetic
640x480 rgb8 + 16UC1 + CameraInfo frames; :func:`measure` runs it as a child
process and counts what arrives. Used by the demo and the DDS test, so that the
shipped profile is checked by real traffic, not only by reading the XML.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass

TOPICS = ("probe/rgb", "probe/depth", "probe/camera_info")


def _publish(frames: int, rate_hz: float, match_timeout_s: float) -> int:
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, Image

    from rgbd_pose.bench import synthetic_rgbd_messages

    rclpy.init()
    node = rclpy.create_node("rgbd_pose_dds_probe_pub")
    pubs = [
        node.create_publisher(Image, TOPICS[0], qos_profile_sensor_data),
        node.create_publisher(Image, TOPICS[1], qos_profile_sensor_data),
        node.create_publisher(CameraInfo, TOPICS[2], qos_profile_sensor_data),
    ]
    msgs = synthetic_rgbd_messages()
    from .stream import wait_matched

    if not wait_matched(pubs, match_timeout_s):
        print("dds_probe: no subscriber matched", file=sys.stderr)
        return 3
    period = 1.0 / rate_hz
    t_next = time.monotonic()
    for _ in range(frames):
        stamp = node.get_clock().now().to_msg()
        for pub, msg in zip(pubs, msgs, strict=True):
            msg.header.stamp = stamp
            pub.publish(msg)
        t_next += period
        time.sleep(max(0.0, t_next - time.monotonic()))
    time.sleep(0.3)
    node.destroy_node()
    rclpy.shutdown()
    return 0


@dataclass
class ProbeResult:
    frames_sent: int
    received: dict[str, int]
    latency_ms_p50: float | None  # rgb image, stamp-to-callback

    @property
    def rgb_ratio(self) -> float:
        return self.received[TOPICS[0]] / self.frames_sent


def measure(frames: int = 60, rate_hz: float = 30.0, timeout_s: float = 30.0) -> ProbeResult:
    """Publish from a child process, receive here with sensor-data QoS, and count.

    The caller must have applied the loopback DDS settings (they are inherited by the child).
    """
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, Image

    counts = dict.fromkeys(TOPICS, 0)
    latencies: list[float] = []
    own_context = not rclpy.ok()
    if own_context:
        rclpy.init()
    node = rclpy.create_node("rgbd_pose_dds_probe_sub")

    def on_msg(topic):
        def cb(msg):
            counts[topic] += 1
            if topic == TOPICS[0]:
                sent = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
                latencies.append((time.time() - sent) * 1e3)

        return cb

    subs = [
        node.create_subscription(Image, TOPICS[0], on_msg(TOPICS[0]), qos_profile_sensor_data),
        node.create_subscription(Image, TOPICS[1], on_msg(TOPICS[1]), qos_profile_sensor_data),
        node.create_subscription(CameraInfo, TOPICS[2], on_msg(TOPICS[2]), qos_profile_sensor_data),
    ]
    child = subprocess.Popen(
        [sys.executable, "-m", "rgbd_pose.dds_probe", "--frames", str(frames), "--rate", str(rate_hz)],
        env=dict(os.environ),
    )
    deadline = time.monotonic() + timeout_s
    try:
        while child.poll() is None and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.01)
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.01)
    finally:
        if child.poll() is None:
            child.kill()
        child.wait()
        for s in subs:
            node.destroy_subscription(s)
        node.destroy_node()
        if own_context:
            rclpy.shutdown()
    if child.returncode != 0:
        raise RuntimeError(f"dds_probe publisher exited with {child.returncode}")
    return ProbeResult(frames, counts, statistics.median(latencies) if latencies else None)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--rate", type=float, default=30.0)
    parser.add_argument("--match-timeout", type=float, default=15.0)
    args = parser.parse_args(argv)
    if "FASTRTPS_DEFAULT_PROFILES_FILE" not in os.environ:
        print("dds_probe: refusing to start DDS without the loopback profile", file=sys.stderr)
        return 2
    return _publish(args.frames, args.rate, args.match_timeout)


if __name__ == "__main__":
    sys.exit(main())
