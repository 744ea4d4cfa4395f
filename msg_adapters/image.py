"""sensor_msgs/Image <-> numpy.

Conventions (the one way images come out of this module):

* Colour encodings (rgb8, bgr8, rgba8, bgra8) come out as **RGB uint8, H x W x 3**.
  Channel order is normalised and alpha is dropped. bgr8/bgra8 come out as
  negative-stride views, so no copy is taken for them either. As the colour image of
  an RGB-D pair (:func:`rgbd_to_numpy`), mono8 and mono16 are taken too, as grey RGB
  (mono16's high byte).
* mono8 -> H x W uint8; mono16 and 16UC1 -> H x W uint16; 32FC1 -> H x W float32.
* Arrays returned by :func:`image_to_numpy` share memory with ``msg.data`` when the
  layout allows (native byte order, aligned rows) and are always **read-only**, so a
  consumer cannot corrupt a message another callback still holds. ``.copy()`` them
  to write. A copy is taken only for a foreign byte order or misaligned rows.
* Depth leaves this module in metres (:func:`depth_to_metres`), the only place the
  16UC1 millimetre scale is applied. Invalid depth is :data:`INVALID_DEPTH` (0.0): no
  return (0, NaN, +-Inf) and every value outside [:data:`MIN_DEPTH_M`, ``max_m``] (negative,
  a denormal, 1e9 m), so nothing downstream divides by a depth of 1e-40 or squares one of 1e9.
* :func:`check_image` is the layout check alone (encoding for the image's role, size, step,
  data length): O(1), for a subscription callback, before a message is queued.
"""

from __future__ import annotations

import array
import sys
from typing import NamedTuple

import numpy as np
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from .encodings import COLOR_ENCODINGS, DEPTH_ENCODINGS, GREY_ENCODINGS, encoding_info
from .errors import (
    ArrayFormatError,
    DataLengthError,
    EmptyImageError,
    ImageSizeMismatchError,
    StepError,
    UnsupportedEncodingError,
)
from .header import copy_header

#: Value that marks invalid depth (0, NaN, +-Inf, negative) in depth_to_metres output.
#: Zero, not NaN, so that ``depth > 0`` is the one validity test and NaN never leaks
#: into sums downstream.
INVALID_DEPTH = 0.0
MM_TO_M = 0.001  # REP 118: 16UC1 depth is millimetres
#: Nearer than this is no measurement [m]: 1 mm, the smallest 16UC1 value (no RGB-D camera sees that close).
MIN_DEPTH_M = 0.001

#: The encodings each role of an RGB-D frame accepts (rgbd_to_numpy, depth_to_metres; mask: a label image).
ROLE_ENCODINGS = {
    "rgb": COLOR_ENCODINGS | GREY_ENCODINGS,
    "depth": DEPTH_ENCODINGS,
    "mask": frozenset({"mono8", "mono16", "16UC1"}),
}

_HOST_BIG_ENDIAN = sys.byteorder == "big"

# Channel selection that turns each colour layout into RGB, as a basic-slicing view.
_TO_RGB = {
    "rgb8": np.s_[..., :],
    "bgr8": np.s_[..., ::-1],
    "rgba8": np.s_[..., :3],
    "bgra8": np.s_[..., 2::-1],
}


def _checked_layout(msg, info) -> tuple[int, int, int, int]:
    """(height, width, step, row_bytes) of ``msg``, its step and data length checked against ``info``."""
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = width * info.pixel_size
    if step < row_bytes:
        raise StepError(
            f"Image.step={step} is smaller than width*pixel_size={width}*{info.pixel_size}={row_bytes} "
            f"for encoding {msg.encoding!r}"
        )
    n = len(msg.data)
    if n != height * step:
        raise DataLengthError(
            f"len(Image.data)={n} does not match height*step={height}*{step}={height * step} "
            f"(encoding {msg.encoding!r}, width {width})"
        )
    return height, width, step, row_bytes


def check_image(msg: Image, role: str) -> None:
    """The layout of ``msg`` as the ``role`` ("rgb", "depth" or "mask") image of a frame, in O(1): an encoding
    that role takes, a size above 0, ``step >= width * pixel_size``, ``len(data) == height * step``.

    Raises:
        UnsupportedEncodingError, EmptyImageError, StepError, DataLengthError.
    """
    allowed = ROLE_ENCODINGS[role]
    if msg.encoding not in allowed:
        raise UnsupportedEncodingError(
            f"{role} Image.encoding {msg.encoding!r} is not one the {role} image takes; "
            f"expected one of {', '.join(sorted(allowed))}"
        )
    if int(msg.width) <= 0 or int(msg.height) <= 0:
        raise EmptyImageError(f"{role} Image is {msg.width}x{msg.height} (width x height)")
    _checked_layout(msg, encoding_info(msg.encoding))


def _pixel_view(msg: Image) -> np.ndarray:
    """Return the pixels of ``msg`` as H x W x C of the encoding's dtype, checked."""
    info = encoding_info(msg.encoding)
    height, width, step, row_bytes = _checked_layout(msg, info)
    buf = np.frombuffer(msg.data, dtype=np.uint8) if len(msg.data) else np.empty(0, np.uint8)
    rows = buf.reshape(height, step)[:, :row_bytes]
    dtype = info.dtype
    if dtype.itemsize > 1:
        dtype = dtype.newbyteorder(">" if msg.is_bigendian else "<")
    pixels = rows.view(dtype).reshape(height, width, info.channels)
    if not dtype.isnative:
        pixels = pixels.astype(info.dtype)  # byte-swapping copy
    elif not pixels.flags.aligned:
        pixels = pixels.copy()  # odd step: torch and BLAS want aligned data
    return pixels


def image_to_numpy(msg: Image) -> np.ndarray:
    """Convert a sensor_msgs/Image to a read-only numpy array (see module conventions).

    Raises:
        UnsupportedEncodingError: encoding not in :data:`msg_adapters.ENCODINGS`.
        StepError: ``step < width * pixel_size``.
        DataLengthError: ``len(data) != height * step``.
    """
    pixels = _pixel_view(msg)
    if msg.encoding in COLOR_ENCODINGS:
        out = pixels[_TO_RGB[msg.encoding]]
    else:
        out = pixels[..., 0]
    out.flags.writeable = False
    return out


class Depth(NamedTuple):
    """A depth image in metres and how many of its pixels were measured but out of range."""

    depth_m: np.ndarray  # H x W float32 [m], INVALID_DEPTH where not valid
    out_of_range: int  # finite, non-zero values outside [MIN_DEPTH_M, max_m], made INVALID_DEPTH


def _depth_raw(msg: Image) -> np.ndarray:
    if msg.encoding not in DEPTH_ENCODINGS:
        raise UnsupportedEncodingError(
            f"depth Image.encoding {msg.encoding!r} is not a depth encoding; expected 16UC1 (mm) or 32FC1 (m)"
        )
    return _pixel_view(msg)[..., 0]


def _in_range(raw: np.ndarray, encoding: str, max_m: float) -> np.ndarray:
    """One vectorised comparison: the pixels of valid depth (comparisons with NaN are False, no warning)."""
    if encoding == "16UC1":
        top = int(min(np.floor(max_m / MM_TO_M), 65535)) if np.isfinite(max_m) else 65535
        return (raw >= 1) & (raw <= top)
    return (raw >= np.float32(MIN_DEPTH_M)) & (raw <= np.float32(min(max_m, 3.0e38)))


def depth_in_metres(msg: Image, max_m: float = float("inf")) -> Depth:
    """Depth image -> :class:`Depth`: float32 H x W metres along the optical axis (REP 118).

    16UC1 is millimetres with 0 invalid; 32FC1 is metres with NaN/+-Inf invalid. Every invalid value and
    every one outside [MIN_DEPTH_M, ``max_m``] (negative, 1e9 m) becomes :data:`INVALID_DEPTH`, in one
    vectorised pass and without a numpy warning; the out-of-range ones are counted.

    Raises:
        UnsupportedEncodingError: not a depth encoding (16UC1 or 32FC1).
        StepError, DataLengthError: as :func:`image_to_numpy`.
    """
    raw = _depth_raw(msg)
    ok = _in_range(raw, msg.encoding, max_m)
    if msg.encoding == "16UC1":
        depth = raw.astype(np.float32)
        depth *= np.float32(MM_TO_M)
        out = int(np.count_nonzero(raw)) - int(np.count_nonzero(ok))  # beyond max_m (0 is no return)
    else:
        depth = np.array(raw, dtype=np.float32, copy=True)
        with np.errstate(invalid="ignore"):
            measured = np.isfinite(depth) & (depth != 0)  # NaN, +-Inf and 0: no return, not out of range
        out = int(np.count_nonzero(measured)) - int(np.count_nonzero(ok))
    depth[~ok] = INVALID_DEPTH
    return Depth(depth, out)


def depth_to_metres(msg: Image, max_m: float = float("inf")) -> np.ndarray:
    """Depth image -> float32 H x W metres (:func:`depth_in_metres` without the count)."""
    return depth_in_metres(msg, max_m).depth_m


def depth_valid_pixels(msg: Image, max_m: float = float("inf"), stride: int = 1) -> int:
    """How many pixels of depth image ``msg`` are valid depth (in [MIN_DEPTH_M, ``max_m``]): one vectorised
    comparison over the message's bytes, no copy for native byte order (for a subscription callback).
    ``stride`` > 1: of the pixels on every stride-th row and column only, a lower bound of the count that
    costs 1 / stride^2 as much.

    Raises the errors of :func:`depth_in_metres`.
    """
    raw = _depth_raw(msg)
    return int(np.count_nonzero(_in_range(raw[::stride, ::stride] if stride > 1 else raw, msg.encoding, max_m)))


class RGBD(NamedTuple):
    """One decoded RGB-D pair: RGB uint8 H x W x 3 and depth float32 H x W [m]."""

    rgb: np.ndarray
    depth_m: np.ndarray
    depth_out_of_range: int = 0  # measured depth outside the valid range, made invalid (depth_in_metres)


def rgbd_to_numpy(rgb_msg: Image, depth_msg: Image, max_depth_m: float = float("inf")) -> RGBD:
    """Decode an RGB image and its registered depth image together.

    Raises:
        ImageSizeMismatchError: the two images differ in width or height.
        UnsupportedEncodingError: rgb_msg is not a colour (or mono8 / mono16) encoding, or depth not a depth one.
        StepError, DataLengthError: as :func:`image_to_numpy`.
    """
    if (rgb_msg.height, rgb_msg.width) != (depth_msg.height, depth_msg.width):
        raise ImageSizeMismatchError(
            f"rgb Image is {rgb_msg.width}x{rgb_msg.height} but depth Image is "
            f"{depth_msg.width}x{depth_msg.height} (width x height); depth must be registered to colour"
        )
    if rgb_msg.encoding not in COLOR_ENCODINGS | GREY_ENCODINGS:
        raise UnsupportedEncodingError(
            f"rgb Image.encoding {rgb_msg.encoding!r} is not a colour encoding; "
            f"expected one of {', '.join(sorted(COLOR_ENCODINGS | GREY_ENCODINGS))}"
        )
    rgb = image_to_numpy(rgb_msg)
    if rgb_msg.encoding in GREY_ENCODINGS:  # grey RGB, a read-only view for mono8
        grey = rgb if rgb.dtype == np.uint8 else (rgb >> 8).astype(np.uint8)
        rgb = np.broadcast_to(grey[..., None], (*grey.shape, 3))
    depth = depth_in_metres(depth_msg, max_depth_m)
    return RGBD(rgb, depth.depth_m, depth.out_of_range)


def numpy_to_image(
    array_in: np.ndarray,
    encoding: str,
    header: Header | None = None,
    *,
    step: int | None = None,
    is_bigendian: bool = False,
) -> Image:
    """Build a sensor_msgs/Image from a numpy array.

    Args:
        array_in: for colour encodings an RGB uint8 H x W x 3 array (H x W x 4 RGBA
            keeps alpha for rgba8/bgra8; otherwise alpha is 255). For mono8 H x W
            uint8, mono16/16UC1 H x W uint16, 32FC1 H x W float32. The dtype must
            match exactly: a silent cast would hide unit mistakes (metres in 16UC1).
        encoding: target encoding; the bytes are laid out in that channel order.
        header: copied into the message (stamp and frame_id); empty if None.
        step: row length in bytes, >= width * pixel_size; extra bytes are zero padding.
        is_bigendian: byte order of multi-byte elements in ``data``.

    Raises:
        UnsupportedEncodingError, ArrayFormatError, StepError.
    """
    info = encoding_info(encoding)
    arr = np.asarray(array_in)
    if encoding in COLOR_ENCODINGS:
        if arr.ndim != 3 or arr.shape[2] not in (3, 4) or (arr.shape[2] == 4 and info.channels == 3):
            raise ArrayFormatError(
                f"encoding {encoding!r} takes an RGB array H x W x 3"
                f"{' (or RGBA H x W x 4)' if info.channels == 4 else ''}, got shape {arr.shape}"
            )
    elif arr.ndim != 2:
        raise ArrayFormatError(f"encoding {encoding!r} takes a 2-D H x W array, got shape {arr.shape}")
    if arr.dtype != info.dtype:
        raise ArrayFormatError(f"encoding {encoding!r} takes dtype {info.dtype}, got {arr.dtype}")

    height, width = arr.shape[:2]
    if encoding in COLOR_ENCODINGS:
        rgb = arr[..., :3]
        order = {"rgb8": rgb, "bgr8": rgb[..., ::-1], "rgba8": rgb, "bgra8": rgb[..., ::-1]}[encoding]
        if info.channels == 4:
            alpha = arr[..., 3:] if arr.shape[2] == 4 else np.full((height, width, 1), 255, np.uint8)
            order = np.concatenate([order, alpha], axis=2)
        pixels = order
    else:
        pixels = arr
    if info.dtype.itemsize > 1 and bool(is_bigendian) != _HOST_BIG_ENDIAN:
        pixels = pixels.byteswap()

    row_bytes = width * info.pixel_size
    if step is None:
        step = row_bytes
    if step < row_bytes:
        raise StepError(f"step={step} is smaller than width*pixel_size={width}*{info.pixel_size}={row_bytes}")

    if step == row_bytes:
        payload = np.ascontiguousarray(pixels).tobytes()
    else:
        padded = np.zeros((height, step), np.uint8)
        padded[:, :row_bytes] = np.ascontiguousarray(pixels).view(np.uint8).reshape(height, row_bytes)
        payload = padded.tobytes()

    msg = Image()
    if header is not None:
        msg.header = copy_header(header)
    msg.height, msg.width = int(height), int(width)
    msg.encoding = encoding
    msg.is_bigendian = int(bool(is_bigendian))
    msg.step = int(step)
    msg.data = array.array("B", payload)
    return msg
