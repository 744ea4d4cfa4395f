"""Networks, rotation anchors, losses, data, training and metrics.

Never imports rclpy: everything here runs without ROS. So far: rotation math,
rotation anchors and pose metrics (Geometry issue); the networks, losses, data
and training are not built yet (see README, "Status").
"""

from .anchors import rotation_anchors
from .rotations import (
    geodesic_angle,
    matrix_to_quaternion,
    quaternion_angle,
    quaternion_conjugate,
    quaternion_multiply,
    quaternion_to_matrix,
    standardize_quaternion,
)

__all__ = [
    "geodesic_angle",
    "matrix_to_quaternion",
    "quaternion_angle",
    "quaternion_conjugate",
    "quaternion_multiply",
    "quaternion_to_matrix",
    "rotation_anchors",
    "standardize_quaternion",
]
