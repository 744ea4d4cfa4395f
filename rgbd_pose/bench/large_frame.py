"""``large_frame``: a good frame right after a large one, through a pose_node in this process."""

from __future__ import annotations

import os
import statistics
import time

from .fixtures import bench_frame, bench_frame_messages
from .timing import summary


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

    from ..resources import apply_loopback_dds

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
                **summary(good_ms),
                "max_ms": max(good_ms),
                "large_frame_answered": len(large_ms),
                "large_frame_p50_ms": statistics.median(large_ms) if large_ms else None,
            }
        ex.shutdown(timeout_sec=2)
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    return out
