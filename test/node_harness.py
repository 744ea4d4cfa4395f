"""Helpers for the node tests: a checkpoint, synthetic frames with ground truth, messages, a spinner.

The checkpoint is the shipped demo one; a test that needs it fails when it is missing.
"""

from __future__ import annotations

import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from pose_node.install import checkpoints_dir
from rgbd_pose.resources import config_file

DEMO_OBJECTS = config_file("objects/demo.yaml")


def demo_checkpoint() -> Path:
    """The shipped checkpoints/demo; the test fails, naming it, when it is missing (no random-weight stand-in:
    a node test that passed with random weights would say nothing about the poses it publishes)."""
    import pytest

    d = checkpoints_dir() / "demo"
    if not ((d / "pose.pt").is_file() and (d / "seg.pt").is_file()):
        pytest.fail(
            f"the shipped checkpoint {d} (pose.pt and seg.pt) is missing: restore it (git checkout) or "
            "train one (docs/training.md)"
        )
    return d


def synthetic_scenes(out: Path, scenes: int = 1, images: int = 3, seed: int = 4242):
    """A small synthetic BOP split ``test`` of the demo objects (other seeds than any training)."""
    from model.offline.bop import BopDataset
    from model.offline.synth import SynthConfig, generate

    cfg = replace(SynthConfig(), objects_per_scene=(3, 4), distractors=(0, 1))
    generate(DEMO_OBJECTS, out, scenes=scenes, images_per_scene=images, seed=seed, workers=1, cfg=cfg, progress=False)
    # the generator writes split "train"; expose it as the test split of a separate root
    return BopDataset(out, split="train")


def frame_messages(frame, stamp_ns: int, frame_id: str = "camera_color_optical_frame", depth_encoding="32FC1"):
    """(rgb8 Image, depth Image, CameraInfo) of a BOP frame, all with one header.

    32FC1 (metres) carries the depth bit-exactly, so the node sees what offline
    code sees; 16UC1 rounds to millimetres like a RealSense driver.
    """
    from builtin_interfaces.msg import Time
    from std_msgs.msg import Header

    from msg_adapters import intrinsics_to_camera_info, numpy_to_image

    header = Header(stamp=Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000), frame_id=frame_id)
    rgb = numpy_to_image(frame.rgb, "rgb8", header)
    if depth_encoding == "16UC1":
        depth_mm = np.round(np.nan_to_num(frame.depth_m) * 1000.0).clip(0, 65535).astype(np.uint16)
        depth = numpy_to_image(depth_mm, "16UC1", header)
    else:
        depth = numpy_to_image(np.asarray(frame.depth_m, np.float32), "32FC1", header)
    h, w = frame.depth_m.shape
    info = intrinsics_to_camera_info(frame.K, w, h, header)
    return rgb, depth, info


class Spinner:
    """Spin an executor with some nodes in a background thread (one rclpy context)."""

    def __init__(self, context, *nodes):
        from pose_node.executor import NodeExecutor  # what pose_node's main spins

        self.executor = NodeExecutor(num_threads=4, context=context)
        for n in nodes:
            self.executor.add_node(n)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._stop = False
        self._thread.start()

    def _spin(self):
        while not self._stop:
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception as exc:  # shutdown races
                if self._stop:
                    return
                if "destruction was requested" in str(exc):
                    continue  # a node removed and destroyed while this spin held its entities: the rest go on
                raise

    def add(self, node):
        self.executor.add_node(node)

    def stop(self):
        self._stop = True
        self._thread.join(timeout=5)
        self.executor.shutdown(timeout_sec=1)


def wait_for(predicate, timeout: float = 10.0, period: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(period)
    return bool(predicate())
