"""Test harness: keeps every DDS participant of the run on loopback.

Set at import, before any test module can import rclpy, so a bare ``pytest``
is as safe as ``make test``: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, the
package's loopback Fast DDS profile, and a ROS_DOMAIN_ID of this run's own
(never an inherited one, which may be a robot's).
"""

import os
import random
import tempfile

import pytest
import torch

from rgbd_pose.resources import apply_loopback_dds, pick_domain_id

_seed = os.environ.get("RGBD_POSE_TEST_DOMAIN_SEED")
_TORCH_THREADS = torch.get_num_threads()
DDS_ENV = apply_loopback_dds(pick_domain_id(int(_seed) if _seed else None))
# what nodes write under $ROS_HOME (logs, pose_node's object info) stays out of the user's ~/.ros
os.environ["ROS_HOME"] = tempfile.mkdtemp(prefix="rgbd_pose_test_ros_home_")


@pytest.fixture(autouse=True)
def _seeded_rngs():
    """Every test starts from the same global torch and Python RNG state, whatever ran before it: a test that
    draws without its own generator is still reproducible (one that failed once fails again). numpy draws
    come from seeded Generators only (ruff NPY002)."""
    torch.manual_seed(0)
    random.seed(0)
    torch.set_num_threads(_TORCH_THREADS)  # a FrameProcessor sets it for the process (torch_threads)
