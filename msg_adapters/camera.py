"""sensor_msgs/CameraInfo -> intrinsics of the image actually received.

Binning and ROI are applied the way image_geometry's PinholeCameraModel does, so
``K`` always describes the pixels of the published image, not the full sensor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sensor_msgs.msg import CameraInfo
from std_msgs.msg import Header

from .errors import InvalidCameraInfoError
from .header import copy_header

# A focal length above this many times the image's larger side (a field of view under 0.6 degrees) is no
# camera's: K of 1e12 would put every point on the optical axis and overflow the normals' arithmetic.
_MAX_FOCAL_PER_PIXEL = 100.0
# Coefficient counts of the distortion models in sensor_msgs/distortion_models.
_DISTORTION_SIZES = {"plumb_bob": (5,), "rational_polynomial": (8,), "equidistant": (4,)}


@dataclass(frozen=True, eq=False)
class CameraIntrinsics:
    """Pinhole intrinsics of one image stream.

    Attributes:
        K: 3x3 float64 read-only intrinsic matrix of the received image [px].
        width, height: image size in pixels after binning and ROI.
        frame_id: optical frame of the camera (z forward, x right, y down).
        distortion_model: as in CameraInfo; "" when ``rectified`` was requested.
        D: distortion coefficients (empty for a rectified image).
    """

    K: np.ndarray
    width: int
    height: int
    frame_id: str
    distortion_model: str
    D: tuple[float, ...]

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])


def _fail(msg: CameraInfo, what: str) -> InvalidCameraInfoError:
    frame = msg.header.frame_id or "<empty frame_id>"
    return InvalidCameraInfoError(f"invalid CameraInfo ({frame}): {what}")


def camera_info_to_intrinsics(
    msg: CameraInfo, rectified: bool = False, image_shape: tuple[int, int] | None = None
) -> CameraIntrinsics:
    """Extract the intrinsics of the image that ``msg`` describes.

    Args:
        msg: the CameraInfo.
        rectified: use ``P``'s left 3x3 (for ``image_rect``) and report no distortion;
            otherwise use ``K`` and ``D`` (raw image).
        image_shape: (height, width) of the image this info is paired with; a
            mismatch with the info's size (after binning/ROI) is rejected.

    Raises:
        InvalidCameraInfoError: uncalibrated (k[0] == 0 or p[0] == 0), non-finite or
            malformed K/P, a focal length or principal point beyond 100 x the image's size, zero size,
            ROI outside the sensor, a distortion vector whose
            length contradicts its model, or a size that contradicts ``image_shape``.
    """
    source = "p" if rectified else "k"
    raw = np.asarray(msg.p if rectified else msg.k, dtype=np.float64)
    expected = 12 if rectified else 9
    if raw.size != expected:
        raise _fail(msg, f"{source} has {raw.size} elements, expected {expected}")
    K = raw.reshape(3, 4)[:, :3].copy() if rectified else raw.reshape(3, 3).copy()
    if not np.all(np.isfinite(K)):
        raise _fail(msg, f"{source} has non-finite values {raw.tolist()}")
    if K[0, 0] == 0.0:
        raise _fail(msg, f"{source}[0] == 0: the camera is uncalibrated")
    if K[0, 0] < 0 or K[1, 1] <= 0:
        raise _fail(msg, f"focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise _fail(msg, f"last row of {source} must be [0, 0, 1], got {K[2].tolist()}")

    full_w, full_h = int(msg.width), int(msg.height)
    if full_w <= 0 or full_h <= 0:
        raise _fail(msg, f"width x height is {full_w}x{full_h}")
    limit = _MAX_FOCAL_PER_PIXEL * max(full_w, full_h)
    if max(K[0, 0], K[1, 1], abs(K[0, 1]), abs(K[0, 2]), abs(K[1, 2])) > limit:
        raise _fail(
            msg,
            f"{source} {K[:2].tolist()} has a value above {_MAX_FOCAL_PER_PIXEL:g} x the {full_w}x{full_h} "
            "image's larger side: no camera's intrinsics",
        )

    bx, by = int(msg.binning_x) or 1, int(msg.binning_y) or 1  # 0 means 1 (no binning)
    roi = msg.roi
    if (roi.x_offset, roi.y_offset, roi.width, roi.height) == (0, 0, 0, 0):
        x0, y0, roi_w, roi_h = 0, 0, full_w, full_h  # all-zero ROI means the full frame
    else:
        x0, y0, roi_w, roi_h = int(roi.x_offset), int(roi.y_offset), int(roi.width), int(roi.height)
        if roi_w <= 0 or roi_h <= 0 or x0 + roi_w > full_w or y0 + roi_h > full_h:
            raise _fail(
                msg,
                f"roi (x_offset={x0}, y_offset={y0}, width={roi_w}, height={roi_h}) "
                f"does not fit the {full_w}x{full_h} sensor",
            )
    if bx != 1 or by != 1 or x0 or y0:
        K[0, 0] /= bx
        K[0, 1] /= bx
        K[0, 2] = (K[0, 2] - x0) / bx
        K[1, 1] /= by
        K[1, 2] = (K[1, 2] - y0) / by
    width, height = roi_w // bx, roi_h // by
    if width == 0 or height == 0:
        raise _fail(msg, f"binning {bx}x{by} leaves a {width}x{height} image")

    model = str(msg.distortion_model)
    D = tuple(float(c) for c in msg.d)
    if not all(np.isfinite(D)):
        raise _fail(msg, f"d has non-finite values {list(D)}")
    sizes = _DISTORTION_SIZES.get(model)
    if D and sizes is not None and len(D) not in sizes:
        raise _fail(msg, f"distortion_model {model!r} takes {sizes[0]} coefficients, d has {len(D)}")
    if rectified:
        model, D = "", ()

    if image_shape is not None:
        img_h, img_w = int(image_shape[0]), int(image_shape[1])
        if (img_h, img_w) != (height, width):
            raise _fail(
                msg,
                f"describes a {width}x{height} image (after binning {bx}x{by} and roi) "
                f"but the image is {img_w}x{img_h} (width x height)",
            )

    K.flags.writeable = False
    return CameraIntrinsics(
        K=K, width=width, height=height, frame_id=str(msg.header.frame_id), distortion_model=model, D=D
    )


def intrinsics_to_camera_info(
    K: np.ndarray,
    width: int,
    height: int,
    header: Header | None = None,
    distortion_model: str = "plumb_bob",
    D: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0),
) -> CameraInfo:
    """CameraInfo for a pinhole camera (synthetic data, bag export): P = [K | 0], R = I."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InvalidCameraInfoError(f"K must be a finite 3x3 matrix with positive focal lengths, got {K.tolist()}")
    if int(width) <= 0 or int(height) <= 0:
        raise InvalidCameraInfoError(f"width x height must be positive, got {width}x{height}")
    info = CameraInfo(width=int(width), height=int(height), distortion_model=distortion_model)
    if header is not None:
        info.header = copy_header(header)
    info.k = K.reshape(-1).tolist()
    info.r = np.eye(3).reshape(-1).tolist()
    info.p = np.hstack([K, np.zeros((3, 1))]).reshape(-1).tolist()
    info.d = [float(c) for c in D]
    return info
