"""Every bad input gets its own documented exception type, naming the field and values."""

import numpy as np
import pytest
from sensor_msgs.msg import CameraInfo, Image

from msg_adapters import (
    ArrayFormatError,
    DataLengthError,
    ImageSizeMismatchError,
    InvalidCameraInfoError,
    InvalidDiagnosticError,
    InvalidPoseError,
    MessageAdapterError,
    StepError,
    UnsupportedEncodingError,
    camera_info_to_intrinsics,
    depth_to_metres,
    diagnostic_status,
    image_to_numpy,
    intrinsics_to_camera_info,
    numpy_to_image,
    pose_stamped,
    rgbd_to_numpy,
)

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def image(encoding="rgb8", h=4, w=5, step=None, nbytes=None, pixel=3):
    step = w * pixel if step is None else step
    msg = Image(height=h, width=w, encoding=encoding, step=step)
    msg.data = bytes(h * step if nbytes is None else nbytes)
    return msg


def check(exc_info, exc_type, *fragments):
    """Exact documented type, an adapter error, never a bare ValueError, message names the values."""
    err = exc_info.value
    assert type(err) is exc_type
    assert isinstance(err, MessageAdapterError) and isinstance(err, ValueError)
    for frag in fragments:
        assert frag in str(err), f"{frag!r} not in {str(err)!r}"


@pytest.mark.parametrize("encoding", ["yuv422", "8UC3", "", "RGB8", "bayer_rggb8"])
def test_unsupported_encoding(encoding):
    with pytest.raises(UnsupportedEncodingError) as e:
        image_to_numpy(image(encoding))
    check(e, UnsupportedEncodingError, repr(encoding), "rgb8", "32FC1")


def test_data_length_mismatch():
    with pytest.raises(DataLengthError) as e:
        image_to_numpy(image(nbytes=59))
    check(e, DataLengthError, "len(Image.data)=59", "height*step=4*15=60")
    with pytest.raises(DataLengthError):
        image_to_numpy(image(nbytes=61))
    with pytest.raises(DataLengthError):
        image_to_numpy(image(nbytes=0))


def test_step_smaller_than_row():
    with pytest.raises(StepError) as e:
        image_to_numpy(image("16UC1", step=9, pixel=2))
    check(e, StepError, "Image.step=9", "width*pixel_size=5*2=10")
    with pytest.raises(StepError):
        numpy_to_image(np.zeros((2, 3, 3), np.uint8), "rgb8", step=8)


def test_rgb_depth_size_mismatch():
    rgb = numpy_to_image(np.zeros((4, 5, 3), np.uint8), "rgb8")
    depth = numpy_to_image(np.zeros((4, 6), np.uint16), "16UC1")
    with pytest.raises(ImageSizeMismatchError) as e:
        rgbd_to_numpy(rgb, depth)
    check(e, ImageSizeMismatchError, "5x4", "6x4")


def test_wrong_roles_in_a_pair():
    rgb = numpy_to_image(np.zeros((4, 5, 3), np.uint8), "rgb8")
    depth = numpy_to_image(np.zeros((4, 5), np.uint16), "16UC1")
    with pytest.raises(UnsupportedEncodingError) as e:
        rgbd_to_numpy(depth, rgb)
    check(e, UnsupportedEncodingError, "'16UC1'")
    with pytest.raises(UnsupportedEncodingError) as e:
        depth_to_metres(numpy_to_image(np.zeros((2, 2), np.uint16), "mono16"))
    check(e, UnsupportedEncodingError, "'mono16'", "16UC1", "32FC1")


@pytest.mark.parametrize(
    ("arr", "encoding", "fragment"),
    [
        (np.zeros((2, 2), np.float64), "32FC1", "float32"),
        (np.zeros((2, 2), np.float32), "16UC1", "uint16"),
        (np.zeros((2, 2), np.uint8), "rgb8", "shape (2, 2)"),
        (np.zeros((2, 2, 4), np.uint8), "rgb8", "shape (2, 2, 4)"),
        (np.zeros((2, 2, 3), np.uint16), "mono16", "shape (2, 2, 3)"),
    ],
)
def test_array_does_not_fit_encoding(arr, encoding, fragment):
    with pytest.raises(ArrayFormatError) as e:
        numpy_to_image(arr, encoding)
    check(e, ArrayFormatError, fragment)


def info(**kw):
    msg = intrinsics_to_camera_info(K, 640, 480)
    msg.header.frame_id = "cam_optical"
    for key, value in kw.items():
        setattr(msg, key, value)
    return msg


@pytest.mark.parametrize(
    ("msg", "kwargs", "fragment"),
    [
        (info(k=[0.0] * 9), {}, "k[0] == 0: the camera is uncalibrated"),
        (info(p=[0.0] * 12), {"rectified": True}, "p[0] == 0"),
        (info(k=[500.0, 0, 320, 0, float("nan"), 240, 0, 0, 1]), {}, "non-finite"),
        (info(k=[500.0, 0, 320, 0, -500.0, 240, 0, 0, 1]), {}, "fy=-500"),
        (info(k=[500.0, 0, 320, 0, 500.0, 240, 0, 1, 1]), {}, "last row"),
        (info(width=0), {}, "0x480"),
        (info(d=[0.1, 0.2, 0.3]), {}, "'plumb_bob' takes 5 coefficients, d has 3"),
        (info(), {"image_shape": (480, 320)}, "640x480"),
        (info(binning_x=2), {"image_shape": (480, 640)}, "320x480"),
    ],
)
def test_invalid_camera_info(msg, kwargs, fragment):
    with pytest.raises(InvalidCameraInfoError) as e:
        camera_info_to_intrinsics(msg, **kwargs)
    check(e, InvalidCameraInfoError, "cam_optical", fragment)


def test_roi_outside_sensor():
    msg = info()
    msg.roi.x_offset, msg.roi.y_offset, msg.roi.width, msg.roi.height = 600, 0, 100, 100
    with pytest.raises(InvalidCameraInfoError) as e:
        camera_info_to_intrinsics(msg)
    check(e, InvalidCameraInfoError, "x_offset=600", "640x480")


def test_camera_info_builder_rejects_bad_k():
    with pytest.raises(InvalidCameraInfoError):
        intrinsics_to_camera_info(np.zeros((3, 3)), 640, 480)
    with pytest.raises(InvalidCameraInfoError):
        intrinsics_to_camera_info(K, 0, 480)


@pytest.mark.parametrize(
    ("R", "t", "fragment"),
    [
        (np.diag([1.0, 1.0, -1.0]), [0, 0, 1], "not a finite 3x3 rotation"),
        (np.full((3, 3), np.nan), [0, 0, 1], "not a finite 3x3 rotation"),
        (np.eye(2), [0, 0, 1], "not a finite 3x3 rotation"),
        (np.eye(3), [0, np.inf, 1], "3 finite values"),
        (np.eye(3), [0, 1], "3 finite values"),
    ],
)
def test_invalid_pose(R, t, fragment):
    with pytest.raises(InvalidPoseError) as e:
        pose_stamped(R, t, info().header)
    check(e, InvalidPoseError, fragment)


@pytest.mark.parametrize("level", ["BAD", 7, -1, 1.5, True])
def test_invalid_diagnostic_level(level):
    with pytest.raises(InvalidDiagnosticError) as e:
        diagnostic_status("x", level)
    check(e, InvalidDiagnosticError, repr(level))


def test_camera_info_default_message_is_uncalibrated():
    with pytest.raises(InvalidCameraInfoError):
        camera_info_to_intrinsics(CameraInfo())
