"""rgbd_pose: robust 6D object pose estimation from RGB-D for ROS 2.

This top-level package holds what spans the others: the version, the
``rgbd-pose`` command line, config-file lookup and the loopback DDS settings.
"""

from model._version import __version__

__all__ = ["__version__"]
