"""One synchronised RGB-D frame: rgb + registered depth + CameraInfo -> numpy, all checked."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header

from .camera import CameraIntrinsics, camera_info_to_intrinsics
from .header import copy_header
from .image import rgbd_to_numpy


class RGBDFrame(NamedTuple):
    rgb: np.ndarray  # H x W x 3 uint8 RGB, read-only (bgr8 input: a negative-stride view)
    depth_m: np.ndarray  # H x W float32 [m], 0 = invalid
    camera: CameraIntrinsics  # K of these pixels (binning and ROI applied)
    header: Header  # the colour image's stamp and optical frame
    depth_out_of_range: int = 0  # measured depth pixels outside [MIN_DEPTH_M, max_depth_m], made invalid


def decode_rgbd_frame(
    rgb_msg: Image,
    depth_msg: Image,
    info_msg: CameraInfo,
    rectified: bool = False,
    max_depth_m: float = float("inf"),
) -> RGBDFrame:
    """Decode a frame; the CameraInfo must describe images of exactly this size. Depth outside
    [MIN_DEPTH_M, ``max_depth_m``] becomes invalid (0) and is counted (``depth_out_of_range``).

    Raises the adapter errors of rgbd_to_numpy and camera_info_to_intrinsics
    (ImageSizeMismatchError, InvalidCameraInfoError, ...), all MessageAdapterError.
    """
    rgb, depth, out_of_range = rgbd_to_numpy(rgb_msg, depth_msg, max_depth_m)
    camera = camera_info_to_intrinsics(info_msg, rectified=rectified, image_shape=rgb.shape[:2])
    return RGBDFrame(rgb, depth, camera, copy_header(rgb_msg.header), out_of_range)
