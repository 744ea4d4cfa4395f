"""``make demo`` / ``rgbd-pose demo``: run what exists of the pipeline, say what does not.

Today that is the message layer: a synthetic 640x480 RGB-D frame goes through
msg_adapters, and frames travel between two processes over the loopback DDS
profile. Every figure printed is measured in this run.
"""

from __future__ import annotations

import numpy as np

from .resources import apply_loopback_dds

NOT_YET = [
    "segmentation and pose networks (Networks issue)",
    "synthetic training data and the demo checkpoint (Data and Training issues)",
    "pose_node publishing poses and diagnostics (Node issue)",
]


def run(frames: int = 60) -> int:
    env = apply_loopback_dds()
    print(
        f"rgbd_pose demo: DDS on loopback (domain {env['ROS_DOMAIN_ID']}, "
        f"profile {env['FASTRTPS_DEFAULT_PROFILES_FILE']})"
    )

    from msg_adapters import camera_info_to_intrinsics, pose_stamped, rgbd_to_numpy

    from .bench import bench_adapters, synthetic_rgbd_messages
    from .dds_probe import measure

    rgb_msg, depth_msg, info = synthetic_rgbd_messages()
    frame = rgbd_to_numpy(rgb_msg, depth_msg)
    cam = camera_info_to_intrinsics(info, image_shape=frame.rgb.shape[:2])
    valid = float(np.mean(frame.depth_m > 0))
    print(f"decoded {cam.width}x{cam.height} rgb8 + 16UC1: depth {100 * valid:.1f}% valid, fx={cam.fx:.1f}")
    pair = bench_adapters(repeats=100)["decode_rgb8_depth16_pair"]
    print(f"adapter decode of the pair: p50 {pair['p50_ms']:.3f} ms, p95 {pair['p95_ms']:.3f} ms")
    pose = pose_stamped(np.eye(3), [0.0, 0.0, 0.5], rgb_msg.header)
    q = pose.pose.orientation
    print(f"PoseStamped builder: frame {pose.header.frame_id!r}, identity as ROS xyzw ({q.x}, {q.y}, {q.z}, {q.w})")

    result = measure(frames=frames, rate_hz=30.0)
    lat = f"{result.latency_ms_p50:.2f} ms" if result.latency_ms_p50 is not None else "n/a"
    print(f"loopback DDS, sensor-data QoS, {frames} frames at 30 Hz: received "
          + ", ".join(f"{t} {n}/{frames}" for t, n in result.received.items()) + f"; rgb latency p50 {lat}")

    print("\nNot available yet, so no pose is estimated in this demo:")
    for item in NOT_YET:
        print(f"  - {item}")
    return 0
