"""ROS messages <-> numpy: the only package that knows message layouts.

Conventions: metres and radians; RGB uint8 H x W x 3 colour; depth float32 metres
with 0.0 for invalid; quaternions (w, x, y, z) inside, ROS (x, y, z, w) only in
:mod:`msg_adapters.poses`. See docs/msg_adapters.md.
"""

from .camera import CameraIntrinsics, camera_info_to_intrinsics, intrinsics_to_camera_info
from .diagnostics import LEVELS, diagnostic_array, diagnostic_status, format_value, status_level, status_values
from .encodings import COLOR_ENCODINGS, DEPTH_ENCODINGS, ENCODINGS, GREY_ENCODINGS, EncodingInfo, encoding_info
from .errors import (
    ArrayFormatError,
    DataLengthError,
    EmptyImageError,
    ImageSizeMismatchError,
    InvalidCameraInfoError,
    InvalidDiagnosticError,
    InvalidPoseError,
    MessageAdapterError,
    StepError,
    UnsupportedEncodingError,
)
from .frame import RGBDFrame, decode_rgbd_frame
from .header import clock_msg, copy_header, copy_stamp, ns_to_stamp, stamp_to_ns
from .image import (
    INVALID_DEPTH,
    MIN_DEPTH_M,
    RGBD,
    ROLE_ENCODINGS,
    Depth,
    check_image,
    depth_in_metres,
    depth_to_metres,
    depth_valid_pixels,
    image_to_numpy,
    numpy_to_image,
    rgbd_to_numpy,
)
from .markers import marker_array, mesh_marker
from .overlay import OverlayPose, debug_image, draw_overlay
from .poses import (
    UNKNOWN_COVARIANCE,
    covariance_msg,
    pose_array,
    pose_array_to_matrices,
    pose_msg,
    pose_stamped,
    pose_to_matrix,
    pose_with_covariance,
    pose_with_covariance_stamped,
    quaternion_to_ros,
    ros_to_quaternion,
)

__all__ = [
    "ArrayFormatError",
    "CameraIntrinsics",
    "COLOR_ENCODINGS",
    "GREY_ENCODINGS",
    "DEPTH_ENCODINGS",
    "DataLengthError",
    "Depth",
    "EmptyImageError",
    "ENCODINGS",
    "EncodingInfo",
    "INVALID_DEPTH",
    "MIN_DEPTH_M",
    "ROLE_ENCODINGS",
    "ImageSizeMismatchError",
    "InvalidCameraInfoError",
    "InvalidDiagnosticError",
    "InvalidPoseError",
    "LEVELS",
    "MessageAdapterError",
    "OverlayPose",
    "RGBD",
    "RGBDFrame",
    "StepError",
    "UnsupportedEncodingError",
    "camera_info_to_intrinsics",
    "check_image",
    "clock_msg",
    "copy_header",
    "copy_stamp",
    "debug_image",
    "decode_rgbd_frame",
    "depth_in_metres",
    "depth_to_metres",
    "depth_valid_pixels",
    "diagnostic_array",
    "diagnostic_status",
    "draw_overlay",
    "encoding_info",
    "format_value",
    "image_to_numpy",
    "intrinsics_to_camera_info",
    "marker_array",
    "mesh_marker",
    "numpy_to_image",
    "ns_to_stamp",
    "UNKNOWN_COVARIANCE",
    "covariance_msg",
    "pose_array",
    "pose_array_to_matrices",
    "pose_msg",
    "pose_stamped",
    "pose_to_matrix",
    "pose_with_covariance",
    "pose_with_covariance_stamped",
    "quaternion_to_ros",
    "rgbd_to_numpy",
    "stamp_to_ns",
    "ros_to_quaternion",
    "status_level",
    "status_values",
]
