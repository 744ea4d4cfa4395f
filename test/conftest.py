"""Test harness: keeps every DDS participant of the run on loopback.

Set at import, before any test module can import rclpy, so a bare ``pytest``
is as safe as ``make test``: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, the
package's loopback Fast DDS profile, and a ROS_DOMAIN_ID of this run's own
(never an inherited one, which may be a robot's).
"""

import os

from rgbd_pose.resources import apply_loopback_dds, pick_domain_id

_seed = os.environ.get("RGBD_POSE_TEST_DOMAIN_SEED")
DDS_ENV = apply_loopback_dds(pick_domain_id(int(_seed) if _seed else None))
