"""camera_info_to_intrinsics: binning and ROI checked against projection of real 3D points."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from msg_adapters import camera_info_to_intrinsics, intrinsics_to_camera_info

K_FULL = np.array([[610.0, 0.0, 318.5], [0.0, 612.0, 241.25], [0.0, 0.0, 1.0]])


def project(K, X):
    uvw = K @ X
    return uvw[:2] / uvw[2]


def test_full_frame_is_k_unchanged():
    msg = intrinsics_to_camera_info(K_FULL, 640, 480, distortion_model="plumb_bob", D=(0.1, -0.2, 0.0, 0.0, 0.05))
    msg.header.frame_id = "camera_color_optical_frame"
    cam = camera_info_to_intrinsics(msg, image_shape=(480, 640))
    np.testing.assert_array_equal(cam.K, K_FULL)
    assert (cam.width, cam.height, cam.frame_id) == (640, 480, "camera_color_optical_frame")
    assert cam.distortion_model == "plumb_bob" and cam.D == (0.1, -0.2, 0.0, 0.0, 0.05)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (610.0, 612.0, 318.5, 241.25)
    assert not cam.K.flags.writeable
    with pytest.raises(AttributeError):
        cam.width = 1  # frozen


@settings(max_examples=50, deadline=None)
@given(
    bx=st.sampled_from([0, 1, 2, 4]),
    by=st.sampled_from([0, 1, 2, 4]),
    x0=st.integers(0, 200),
    y0=st.integers(0, 150),
    rw=st.integers(64, 400),
    rh=st.integers(64, 300),
    X=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(0.3, 3.0)),
)
def test_binning_and_roi_describe_the_received_pixels(bx, by, x0, y0, rw, rh, X):
    """A 3D point lands at ((u - x0) / bx, (v - y0) / by) of the binned ROI image.

    Pixel centres: full-resolution pixel u covers [u - 0.5, u + 0.5]; image_geometry
    applies the same (c - offset) / binning rule, which is what ROS consumers expect.
    """
    msg = intrinsics_to_camera_info(K_FULL, 640, 480)
    msg.binning_x, msg.binning_y = bx, by
    msg.roi.x_offset, msg.roi.y_offset, msg.roi.width, msg.roi.height = x0, y0, rw, rh
    cam = camera_info_to_intrinsics(msg)
    bx, by = bx or 1, by or 1
    assert (cam.width, cam.height) == (rw // bx, rh // by)
    X = np.array(X)
    u, v = project(K_FULL, X)
    np.testing.assert_allclose(project(cam.K, X), [(u - x0) / bx, (v - y0) / by], rtol=1e-12, atol=1e-9)


def test_rectified_uses_p_and_no_distortion():
    msg = intrinsics_to_camera_info(K_FULL, 640, 480, D=(0.1, 0.0, 0.0, 0.0, 0.0))
    msg.p = [600.0, 0.0, 320.0, 0.0, 0.0, 600.0, 240.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    raw = camera_info_to_intrinsics(msg)
    rect = camera_info_to_intrinsics(msg, rectified=True)
    assert raw.fx == 610.0 and rect.fx == 600.0 and rect.cx == 320.0
    assert rect.D == () and rect.distortion_model == ""


def test_empty_distortion_is_accepted():
    """Simulators commonly send plumb_bob with d = []."""
    msg = intrinsics_to_camera_info(K_FULL, 640, 480, D=())
    assert camera_info_to_intrinsics(msg).D == ()
