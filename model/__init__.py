"""The pose estimator without ROS, in two layers.

- ``model.inference``: what runs on every frame. Rotation math and anchors, the
  segmentation and pose networks, crops, the pipeline (segmentation -> pose network ->
  voting -> verification and ICP -> confidence), object sets and checkpoints.
- ``model.offline``: what makes and scores a checkpoint. BOP I/O, synthetic data,
  training samples and losses, training, metrics, evaluation and the ablation.

``offline`` imports ``inference``, never the reverse (test/test_architecture.py), and
neither imports rclpy. The names below are the inference layer's most used ones.
"""

from .inference.anchors import rotation_anchors
from .inference.posenet import PoseNetConfig, build_pose_net
from .inference.rotations import (
    geodesic_angle,
    matrix_to_quaternion,
    quaternion_angle,
    quaternion_conjugate,
    quaternion_multiply,
    quaternion_to_matrix,
    standardize_quaternion,
)
from .inference.segnet import SegNetConfig, build_seg_net, extract_instances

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
