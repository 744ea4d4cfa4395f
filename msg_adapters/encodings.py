"""The image encodings this package converts (sensor_msgs/image_encodings).

Each entry gives the numpy element type and the channel count. Multi-byte
types are stored in the message in the byte order named by ``is_bigendian``.
"""

from typing import NamedTuple

import numpy as np

from .errors import UnsupportedEncodingError


class EncodingInfo(NamedTuple):
    name: str
    dtype: np.dtype  # element type, native byte order
    channels: int

    @property
    def pixel_size(self) -> int:
        """Bytes per pixel."""
        return self.dtype.itemsize * self.channels


_TABLE = {
    "rgb8": (np.uint8, 3),
    "bgr8": (np.uint8, 3),
    "rgba8": (np.uint8, 4),
    "bgra8": (np.uint8, 4),
    "mono8": (np.uint8, 1),
    "mono16": (np.uint16, 1),
    "16UC1": (np.uint16, 1),
    "32FC1": (np.float32, 1),
}
ENCODINGS: dict[str, EncodingInfo] = {name: EncodingInfo(name, np.dtype(dt), ch) for name, (dt, ch) in _TABLE.items()}
COLOR_ENCODINGS = frozenset({"rgb8", "bgr8", "rgba8", "bgra8"})
GREY_ENCODINGS = frozenset({"mono8", "mono16"})  # accepted as colour: grey RGB (image.rgbd_to_numpy)
DEPTH_ENCODINGS = frozenset({"16UC1", "32FC1"})


def encoding_info(encoding: str) -> EncodingInfo:
    """Look up ``encoding``; raise UnsupportedEncodingError naming it otherwise."""
    try:
        return ENCODINGS[encoding]
    except (KeyError, TypeError):
        raise UnsupportedEncodingError(
            f"unsupported Image.encoding {encoding!r}; supported: {', '.join(ENCODINGS)}"
        ) from None
