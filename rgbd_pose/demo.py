"""``make demo`` / ``rgbd-pose demo``: run what exists of the pipeline, say what does not.

Today that is the message layer (a synthetic 640x480 RGB-D frame through
msg_adapters, frames between two processes over the loopback DDS profile), RANSAC
centre voting on a synthetic noisy cloud, and the forward pass of the untrained
networks. Every figure printed is measured in this run.
"""

from __future__ import annotations

import numpy as np

from .resources import apply_loopback_dds

NOT_YET = [
    "trained networks: synthetic training data and the demo checkpoint (Data and Training issues)",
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

    _demo_geometry()

    print("\nNot available yet, so no pose is estimated in this demo:")
    for item in NOT_YET:
        print(f"  - {item}")
    return 0


def _demo_geometry() -> None:
    import time

    import torch

    from model import build_pose_net, build_seg_net
    from voting_cuda import ransac_vote

    g = torch.Generator().manual_seed(0)
    centre = torch.tensor([0.05, -0.02, 0.7])
    offsets = torch.nn.functional.normalize(torch.randn(1, 500, 3, generator=g), dim=-1) * 0.04
    dirs = torch.nn.functional.normalize(-offsets + 0.0175 * 0.04 * torch.randn(1, 500, 3, generator=g), dim=-1)
    bad = torch.rand(1, 500, generator=g) < 0.5
    dirs[bad] = torch.nn.functional.normalize(torch.randn(int(bad.sum()), 3, generator=g), dim=-1)
    t0 = time.perf_counter()
    vote = ransac_vote(centre + offsets, dirs, generator=torch.Generator().manual_seed(1))
    ms = (time.perf_counter() - t0) * 1e3
    err_mm = float((vote.center[0] - centre).norm()) * 1000
    print(
        f"RANSAC voting, 500 points, ~1 deg noise, 50% outlier directions: centre error {err_mm:.2f} mm, "
        f"inlier ratio {float(vote.inlier_ratio[0]):.2f}, {int(vote.n_hypotheses[0])} hypotheses, "
        f"{ms:.1f} ms ({vote.backend})"
    )
    net = build_pose_net("lite", n_objects=8).eval()
    c = net.cfg
    args = (torch.randn(5, 3, c.crop_size, c.crop_size), torch.randn(5, c.n_points, 3) * 0.05 + centre,
            torch.randint(0, c.crop_size**2, (5, c.n_points)), torch.zeros(5, dtype=torch.int64))  # fmt: skip
    seg = build_seg_net("lite", n_classes=9).eval()
    with torch.no_grad():
        net(*args)
        t0 = time.perf_counter()
        net(*args)
        pose_ms = (time.perf_counter() - t0) * 1e3
        seg(torch.randn(1, 3, 480, 640))
        t0 = time.perf_counter()
        seg(torch.randn(1, 3, 480, 640))
        seg_ms = (time.perf_counter() - t0) * 1e3
    print(
        f"untrained lite networks (timing only, their outputs mean nothing yet): pose net, 5 instances in one "
        f"batch {pose_ms:.1f} ms; SegNet 640x480 {seg_ms:.1f} ms"
    )
