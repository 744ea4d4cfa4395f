"""Networks, rotation anchors, losses, data, training and metrics.

Never imports rclpy: everything here runs without ROS. Rotation math, anchors and
metrics; the pose and segmentation networks and losses; object sets, BOP I/O,
synthetic data and training samples; checkpoints, training, evaluation and the
inference pipeline (see README, "Status").
"""

from .anchors import rotation_anchors
from .posenet import PoseNetConfig, build_pose_net
from .rotations import (
    geodesic_angle,
    matrix_to_quaternion,
    quaternion_angle,
    quaternion_conjugate,
    quaternion_multiply,
    quaternion_to_matrix,
    standardize_quaternion,
)
from .segnet import SegNetConfig, build_seg_net, extract_instances

__all__ = [
    "PoseNetConfig",
    "SegNetConfig",
    "build_pose_net",
    "build_seg_net",
    "extract_instances",
    "geodesic_angle",
    "matrix_to_quaternion",
    "quaternion_angle",
    "quaternion_conjugate",
    "quaternion_multiply",
    "quaternion_to_matrix",
    "rotation_anchors",
    "standardize_quaternion",
]
