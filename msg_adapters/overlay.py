"""Debug overlay: projected model points and pose axes drawn on the RGB image."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import NamedTuple

import cv2
import numpy as np
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from .errors import ArrayFormatError
from .image import numpy_to_image


class OverlayPose(NamedTuple):
    """One estimated pose to draw: model points (M x 3 [m], model frame) at (R, t)."""

    R_m2c: np.ndarray
    t_m2c: np.ndarray
    points_m: np.ndarray
    color: tuple[int, int, int] = (0, 255, 0)  # RGB
    label: str = ""


def project(points_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of N x 3 camera-frame points -> (N x 2 pixels (u, v), in-front mask)."""
    p = np.asarray(points_cam, dtype=np.float64)
    z = p[:, 2]
    front = z > 1e-6
    uv = np.full((len(p), 2), np.nan)
    uv[front, 0] = K[0, 0] * p[front, 0] / z[front] + K[0, 1] * p[front, 1] / z[front] + K[0, 2]
    uv[front, 1] = K[1, 1] * p[front, 1] / z[front] + K[1, 2]
    return uv, front


def draw_overlay(
    rgb: np.ndarray, K: np.ndarray, poses: Iterable[OverlayPose], axis_length_m: float = 0.05
) -> np.ndarray:
    """Return a copy of ``rgb`` (H x W x 3 uint8) with each pose's points and axes drawn.

    Axes follow the RGB = xyz convention: x red, y green, z blue.
    """
    img = np.array(rgb, dtype=np.uint8, copy=True, order="C")
    if img.ndim != 3 or img.shape[2] != 3:
        raise ArrayFormatError(f"overlay needs an RGB H x W x 3 image, got shape {img.shape}")
    K = np.asarray(K, dtype=np.float64)
    h, w = img.shape[:2]
    for pose in poses:
        R = np.asarray(pose.R_m2c, dtype=np.float64)
        t = np.asarray(pose.t_m2c, dtype=np.float64).reshape(3)
        pts = np.asarray(pose.points_m, dtype=np.float64).reshape(-1, 3)
        uv, front = project(pts @ R.T + t, K)
        uv = np.round(uv[front]).astype(np.int64)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        uv = uv[inside]
        img[uv[:, 1], uv[:, 0]] = pose.color
        axes = np.vstack([np.zeros(3), np.eye(3) * axis_length_m]) @ R.T + t
        auv, afront = project(axes, K)
        if afront.all():
            o = tuple(int(c) for c in np.round(auv[0]))
            for i, c in enumerate([(255, 0, 0), (0, 255, 0), (0, 0, 255)]):
                cv2.line(img, o, tuple(int(v) for v in np.round(auv[i + 1])), c, 2, cv2.LINE_AA)
            if pose.label:
                cv2.putText(img, pose.label, o, cv2.FONT_HERSHEY_SIMPLEX, 0.5, pose.color, 1, cv2.LINE_AA)
    return img


def debug_image(
    rgb: np.ndarray, K: np.ndarray, poses: Sequence[OverlayPose], header: Header, axis_length_m: float = 0.05
) -> Image:
    """rgb8 Image of :func:`draw_overlay`, carrying the input image's header."""
    return numpy_to_image(draw_overlay(rgb, K, poses, axis_length_m), "rgb8", header)
