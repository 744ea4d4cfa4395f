"""msg_adapters.image: round trips, an independent byte layout, no-copy views, depth units."""

import struct
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from msg_adapters import (
    ENCODINGS,
    INVALID_DEPTH,
    depth_to_metres,
    image_to_numpy,
    numpy_to_image,
    rgbd_to_numpy,
)

COLOR = ["rgb8", "bgr8", "rgba8", "bgra8"]
SIZES = st.tuples(st.integers(1, 24), st.integers(1, 24))


def random_array(encoding, h, w, seed, rgba=False):
    """An input array for numpy_to_image: RGB(A) for colour, H x W otherwise."""
    rng = np.random.default_rng(seed)
    if encoding in COLOR:
        return rng.integers(0, 256, (h, w, 4 if rgba else 3), dtype=np.uint8)
    if encoding == "32FC1":
        a = rng.normal(1.0, 2.0, (h, w)).astype(np.float32)
        a.flat[:: max(1, a.size // 3)] = np.nan
        return a
    info = ENCODINGS[encoding]
    return rng.integers(0, np.iinfo(info.dtype).max + 1, (h, w), dtype=info.dtype)


@settings(max_examples=60, deadline=None)
@given(
    encoding=st.sampled_from(sorted(ENCODINGS)),
    size=SIZES,
    padding=st.integers(0, 9),
    big=st.booleans(),
    seed=st.integers(0, 2**31),
)
def test_roundtrip_every_encoding(encoding, size, padding, big, seed):
    """array -> Image (padded step, either byte order) -> array is the identity."""
    h, w = size
    arr = random_array(encoding, h, w, seed)
    info = ENCODINGS[encoding]
    msg = numpy_to_image(arr, encoding, step=w * info.pixel_size + padding, is_bigendian=big)
    assert (msg.height, msg.width, msg.encoding) == (h, w, encoding)
    assert msg.step == w * info.pixel_size + padding
    assert len(msg.data) == h * msg.step
    out = image_to_numpy(msg)
    assert out.dtype == info.dtype and out.dtype.isnative
    assert out.shape == arr.shape
    np.testing.assert_array_equal(out, arr)


@settings(max_examples=30, deadline=None)
@given(encoding=st.sampled_from(["rgba8", "bgra8"]), size=SIZES, seed=st.integers(0, 2**31))
def test_alpha_is_kept_in_the_message_and_dropped_on_decode(encoding, size, seed):
    rgba = random_array(encoding, *size, seed, rgba=True)
    msg = numpy_to_image(rgba, encoding)
    raw = np.frombuffer(msg.data, np.uint8).reshape(size[0], size[1], 4)
    np.testing.assert_array_equal(raw[..., 3], rgba[..., 3])
    np.testing.assert_array_equal(image_to_numpy(msg), rgba[..., :3])


_STRUCT = {"uint8": "B", "uint16": "H", "float32": "f"}
# Byte order of the channels in the message, per encoding, as indices into RGBA.
_LAYOUT = {"rgb8": [0, 1, 2], "bgr8": [2, 1, 0], "rgba8": [0, 1, 2, 3], "bgra8": [2, 1, 0, 3]}


@settings(max_examples=40, deadline=None)
@given(
    encoding=st.sampled_from(sorted(ENCODINGS)),
    size=st.tuples(st.integers(1, 6), st.integers(1, 6)),
    padding=st.integers(0, 5),
    big=st.booleans(),
    seed=st.integers(0, 2**31),
)
def test_decode_bytes_packed_by_struct(encoding, size, padding, big, seed):
    """Decode a message whose bytes are packed pixel by pixel with struct, not by our encoder."""
    h, w = size
    info = ENCODINGS[encoding]
    rng = np.random.default_rng(seed)
    fmt = (">" if big else "<") + _STRUCT[info.dtype.name]
    if encoding in COLOR:
        rgba = rng.integers(0, 256, (h, w, 4), dtype=np.uint8)
        expected = rgba[..., :3]
    else:
        expected = random_array(encoding, h, w, seed)
    data = bytearray()
    for r in range(h):
        for c in range(w):
            if encoding in COLOR:
                data += bytes(int(rgba[r, c, i]) for i in _LAYOUT[encoding])
            else:
                data += struct.pack(fmt, expected[r, c].item())
        data += b"\xab" * padding  # garbage padding must be ignored
    msg = Image(height=h, width=w, encoding=encoding, is_bigendian=int(big), step=w * info.pixel_size + padding)
    msg.data = bytes(data)
    np.testing.assert_array_equal(image_to_numpy(msg), expected)


@pytest.mark.parametrize("encoding", [*COLOR, "mono8", "16UC1", "32FC1"])
@pytest.mark.parametrize("padding", [0, 8])
def test_native_layout_is_a_read_only_view(encoding, padding):
    arr = random_array(encoding, 5, 7, 0)
    msg = numpy_to_image(arr, encoding, step=7 * ENCODINGS[encoding].pixel_size + padding)
    out = image_to_numpy(msg)
    assert np.shares_memory(out, np.frombuffer(msg.data, np.uint8)), "a copy was taken"
    assert not out.flags.writeable
    with pytest.raises(ValueError):
        out[0, 0] = 0


def test_big_endian_comes_out_native():
    depth = np.array([[1, 256, 65535]], dtype=np.uint16)
    msg = numpy_to_image(depth, "16UC1", is_bigendian=True)
    assert bytes(msg.data) == b"\x00\x01\x01\x00\xff\xff"
    out = image_to_numpy(msg)
    assert out.dtype.isnative
    np.testing.assert_array_equal(out, depth)


def test_accepts_numpy_data_as_rosbags_deserialises_it():
    arr = random_array("bgr8", 4, 3, 1)
    ros = numpy_to_image(arr, "bgr8")
    bag_msg = SimpleNamespace(
        height=4, width=3, encoding="bgr8", is_bigendian=0, step=9, data=np.frombuffer(bytes(ros.data), np.uint8)
    )
    np.testing.assert_array_equal(image_to_numpy(bag_msg), arr)


def test_depth_16uc1_is_millimetres():
    mm = np.array([[0, 1, 1000], [1500, 65535, 0]], dtype=np.uint16)
    m = depth_to_metres(numpy_to_image(mm, "16UC1"))
    assert m.dtype == np.float32
    np.testing.assert_allclose(m, [[0.0, 0.001, 1.0], [1.5, 65.535, 0.0]], rtol=1e-6)
    assert m[0, 0] == INVALID_DEPTH == 0.0


def test_depth_32fc1_invalid_values_become_zero():
    raw = np.array([[np.nan, np.inf, -np.inf, -0.5, 0.0, 0.75]], dtype=np.float32)
    msg = numpy_to_image(raw, "32FC1")
    m = depth_to_metres(msg)
    np.testing.assert_array_equal(m, [[0, 0, 0, 0, 0, 0.75]])
    assert np.isfinite(m).all()
    # the message keeps its own values
    assert np.isnan(image_to_numpy(msg)[0, 0])


@settings(max_examples=20, deadline=None)
@given(size=SIZES, seed=st.integers(0, 2**31), big=st.booleans())
def test_depth_units_agree_between_encodings(size, seed, big):
    """The same scene in 16UC1 [mm] and 32FC1 [m] gives the same metres."""
    mm = random_array("16UC1", *size, seed)
    m16 = depth_to_metres(numpy_to_image(mm, "16UC1", is_bigendian=big))
    m32 = depth_to_metres(numpy_to_image(mm.astype(np.float32) / 1000, "32FC1", is_bigendian=big))
    np.testing.assert_allclose(m16, m32, rtol=1e-6)


def test_rgbd_pair_and_header_copy():
    header = Header(frame_id="cam_optical")
    header.stamp.sec, header.stamp.nanosec = 12, 345
    rgb = numpy_to_image(random_array("bgr8", 6, 8, 2), "bgr8", header)
    header.frame_id = "changed later"  # the message must not alias the caller's header ...
    header.stamp.sec, header.stamp.nanosec = 99, 1  # ... nor its stamp
    assert rgb.header.frame_id == "cam_optical" and (rgb.header.stamp.sec, rgb.header.stamp.nanosec) == (12, 345)
    depth = numpy_to_image(random_array("16UC1", 6, 8, 3), "16UC1", rgb.header)
    frame = rgbd_to_numpy(rgb, depth)
    assert frame.rgb.shape == (6, 8, 3) and frame.depth_m.shape == (6, 8)


@pytest.mark.parametrize("encoding", ["mono8", "mono16"])
def test_a_grey_colour_image_comes_out_as_grey_rgb(encoding):
    grey = random_array(encoding, 6, 8, 4)
    depth = numpy_to_image(random_array("16UC1", 6, 8, 3), "16UC1")
    frame = rgbd_to_numpy(numpy_to_image(grey, encoding), depth)
    want = grey if encoding == "mono8" else (grey >> 8).astype(np.uint8)
    assert frame.rgb.shape == (6, 8, 3) and frame.rgb.dtype == np.uint8 and not frame.rgb.flags.writeable
    for c in range(3):
        np.testing.assert_array_equal(frame.rgb[..., c], want)


def test_decode_rgbd_frame_checks_camera_info_against_the_image():
    from msg_adapters import InvalidCameraInfoError, decode_rgbd_frame, intrinsics_to_camera_info

    header = Header(frame_id="cam_optical")
    header.stamp.sec = 5
    rgb = numpy_to_image(random_array("rgb8", 48, 64, 4), "rgb8", header)
    depth = numpy_to_image(random_array("16UC1", 48, 64, 5), "16UC1", header)
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    frame = decode_rgbd_frame(rgb, depth, intrinsics_to_camera_info(K, 64, 48, header))
    assert frame.rgb.shape == (48, 64, 3) and frame.depth_m.shape == (48, 64)
    assert frame.camera.fx == 50.0 and frame.header.frame_id == "cam_optical" and frame.header.stamp.sec == 5
    with pytest.raises(InvalidCameraInfoError, match="describes a 640x480 image"):
        decode_rgbd_frame(rgb, depth, intrinsics_to_camera_info(K, 640, 480, header))
