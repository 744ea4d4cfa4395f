"""Locate the package's config files and set up loopback-only DDS.

Every process that starts rclpy for tests, benchmarks or the demo calls
:func:`apply_loopback_dds` before ``rclpy.init()``, so that nothing leaves the
machine (docs/dds.md).
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping
from pathlib import Path

from pose_node.install import share_dir

DDS_PROFILE = "fastdds_loopback.xml"


def config_dir() -> Path:
    """The config/ folder: the source tree's (editable install) or share/rgbd_pose/config."""
    return share_dir() / "config"


def config_file(name: str) -> Path:
    """Path of one shipped config file; FileNotFoundError names where it looked."""
    path = config_dir() / name
    if not path.is_file():
        raise FileNotFoundError(f"rgbd_pose config file {name!r} not found at {path}")
    return path


def pick_domain_id(seed: int | None = None) -> int:
    """A ROS_DOMAIN_ID in 1..100 derived from ``seed`` (default: this process id).

    0 is avoided (everyone's default) and so is >101, whose ports collide with
    Linux's ephemeral port range.
    """
    return 1 + (os.getpid() if seed is None else seed) % 100


def loopback_dds_env(domain_id: int) -> dict[str, str]:
    """The three variables that keep DDS on loopback, for ``domain_id``."""
    return {
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "ROS_DOMAIN_ID": str(int(domain_id)),
        "FASTRTPS_DEFAULT_PROFILES_FILE": str(config_file(DDS_PROFILE)),
        "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
    }


def apply_loopback_dds(domain_id: int | None = None, env: MutableMapping[str, str] | None = None) -> dict[str, str]:
    """Set the loopback DDS variables in ``env`` (default os.environ); return them.

    Call before ``rclpy.init()``. The domain id always comes from here (or the
    argument), never from an inherited ROS_DOMAIN_ID: that one may be a robot's.
    """
    settings = loopback_dds_env(pick_domain_id() if domain_id is None else domain_id)
    (os.environ if env is None else env).update(settings)
    return settings


def cache_dir() -> Path:
    """Where generated benchmark / demo data is kept: $RGBD_POSE_CACHE, else $XDG_CACHE_HOME or ~/.cache, /rgbd_pose.

    The GPU check points it into the working tree, so data made here travels to the device.
    """
    if os.environ.get("RGBD_POSE_CACHE"):
        return Path(os.environ["RGBD_POSE_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "rgbd_pose"
