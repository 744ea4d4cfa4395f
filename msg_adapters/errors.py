"""Exceptions raised by msg_adapters, one type per kind of bad input.

All derive from :class:`MessageAdapterError` (itself a ``ValueError``), so a
caller can catch every adapter problem with one clause, or a single case by
its own type. Every message names the offending field and its value.
"""


class MessageAdapterError(ValueError):
    """Base class: a ROS message (or array) could not be converted."""


class UnsupportedEncodingError(MessageAdapterError):
    """``Image.encoding`` is not one this package converts."""


class DataLengthError(MessageAdapterError):
    """``len(Image.data)`` differs from ``height * step``."""


class EmptyImageError(MessageAdapterError):
    """``Image.width`` or ``Image.height`` is 0."""


class StepError(MessageAdapterError):
    """``Image.step`` is smaller than ``width * bytes_per_pixel``."""


class ImageSizeMismatchError(MessageAdapterError):
    """RGB and depth images (or an image and its CameraInfo) differ in size."""


class InvalidCameraInfoError(MessageAdapterError):
    """CameraInfo is uncalibrated, malformed or contradicts the image."""


class ArrayFormatError(MessageAdapterError):
    """A numpy array does not fit the requested encoding (shape or dtype)."""


class InvalidPoseError(MessageAdapterError):
    """A rotation or translation is not finite, not 3D, or not a rotation."""


class InvalidDiagnosticError(MessageAdapterError):
    """A diagnostic level or value cannot be represented."""
