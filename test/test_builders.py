"""Pose, diagnostics, marker and overlay builders, checked against outside facts."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message
from scipy.spatial.transform import Rotation
from std_msgs.msg import Header

from msg_adapters import (
    OverlayPose,
    debug_image,
    diagnostic_array,
    diagnostic_status,
    draw_overlay,
    format_value,
    image_to_numpy,
    marker_array,
    mesh_marker,
    pose_array,
    pose_stamped,
    pose_to_matrix,
    quaternion_to_ros,
    ros_to_quaternion,
    status_level,
    status_values,
)
from msg_adapters.rotation import matrix_to_quaternion, quaternion_to_matrix

RZ90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
S = math.sqrt(0.5)


def header():
    h = Header(frame_id="camera_color_optical_frame")
    h.stamp.sec, h.stamp.nanosec = 1700000000, 123456789
    return h


def roundtrip(msg):
    """Serialise and deserialise: proves the message is well-formed for DDS."""
    return deserialize_message(serialize_message(msg), type(msg))


def test_90_degrees_about_z_to_ros():
    """R_z(90 deg) -> ROS (x, y, z, w) = (0, 0, sin 45, cos 45)."""
    msg = pose_stamped(RZ90, [0.1, -0.2, 0.7], header())
    q = msg.pose.orientation
    np.testing.assert_allclose([q.x, q.y, q.z, q.w], [0.0, 0.0, S, S], atol=1e-12)
    assert (msg.pose.position.x, msg.pose.position.y, msg.pose.position.z) == (0.1, -0.2, 0.7)


def test_90_degrees_about_z_from_ros():
    q = quaternion_to_ros(np.array([S, 0.0, 0.0, S]))
    assert (q.x, q.y, q.z, q.w) == (0.0, 0.0, S, S)
    np.testing.assert_array_equal(ros_to_quaternion(q), [S, 0.0, 0.0, S])
    msg = pose_stamped(np.eye(3), [0, 0, 1], header())
    msg.pose.orientation = q
    R, t = pose_to_matrix(msg.pose)
    np.testing.assert_allclose(R, RZ90, atol=1e-12)
    np.testing.assert_array_equal(t, [0, 0, 1])
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_matches_scipy_and_round_trips(seed):
    """R -> ROS quaternion agrees with scipy (scalar-last), up to q ~ -q; and back."""
    rot = Rotation.random(random_state=seed)
    R = rot.as_matrix()
    q = pose_stamped(R, [0, 0, 1], header()).pose.orientation
    ours = np.array([q.x, q.y, q.z, q.w])
    assert abs(abs(ours @ rot.as_quat()) - 1.0) < 1e-9
    assert q.w >= 0
    R2, _ = pose_to_matrix(roundtrip(pose_stamped(R, [0, 0, 1], header())).pose)
    np.testing.assert_allclose(R2, R, atol=1e-9)


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3]])
@pytest.mark.parametrize("angle", [math.pi, math.pi - 1e-7, 1e-9, 0.0])
def test_quaternion_is_exact_near_0_and_180_degrees(axis, angle):
    """Shepperd's method keeps full precision where the trace formula breaks."""
    rot = Rotation.from_rotvec(np.array(axis, float) / np.linalg.norm(axis) * angle)
    q = matrix_to_quaternion(rot.as_matrix())
    assert abs(abs(q @ np.roll(rot.as_quat(), 1)) - 1.0) < 1e-12
    np.testing.assert_allclose(quaternion_to_matrix(q), rot.as_matrix(), atol=1e-12)


def test_batched_rotation_helpers():
    Rs = Rotation.random(50, random_state=3).as_matrix().reshape(5, 10, 3, 3)
    qs = matrix_to_quaternion(Rs)
    assert qs.shape == (5, 10, 4) and (qs[..., 0] >= 0).all()
    np.testing.assert_allclose(quaternion_to_matrix(qs), Rs, atol=1e-12)


def test_pose_carries_the_image_header_not_now():
    h = header()
    built = pose_stamped(np.eye(3), [0, 0, 1], h)
    h.stamp.sec = 5  # later changes to the caller's header must not reach the built message
    msg = roundtrip(built)
    assert msg.header.frame_id == "camera_color_optical_frame"
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1700000000, 123456789)


def test_pose_array():
    Rs = [np.eye(3), RZ90, RZ90 @ RZ90]
    ts = [[0, 0, 0.5], [0.1, 0, 0.6], [0, 0.1, 0.7]]
    msg = roundtrip(pose_array(Rs, ts, header()))
    assert len(msg.poses) == 3 and msg.header.frame_id == "camera_color_optical_frame"
    for pose, R, t in zip(msg.poses, Rs, ts, strict=True):
        R2, t2 = pose_to_matrix(pose)
        np.testing.assert_allclose(R2, R, atol=1e-12)
        np.testing.assert_allclose(t2, t)


def test_diagnostics():
    st_obj = diagnostic_status(
        "rgbd_pose: duck",
        "WARN",
        "sigma above threshold",
        hardware_id="camera_color_optical_frame",
        values={"sigma": 0.1234567, "inlier_ratio": 0.5, "inliers": 250, "ok": False, "n": np.int64(3)},
    )
    arr = roundtrip(diagnostic_array([st_obj, diagnostic_status("node", 0)], header().stamp))
    assert len(arr.status) == 2 and arr.header.stamp.sec == 1700000000
    s = arr.status[0]
    assert status_level(s) == 1 and s.name == "rgbd_pose: duck" and s.hardware_id == "camera_color_optical_frame"
    assert status_values(s) == {"sigma": "0.123457", "inlier_ratio": "0.5", "inliers": "250", "ok": "false", "n": "3"}
    assert status_level(arr.status[1]) == 0
    assert [status_level(diagnostic_status("x", lvl)) for lvl in ("OK", "warn", "ERROR", "STALE", 2)] == [0, 1, 2, 3, 2]
    assert format_value(float("nan")) == "nan" and format_value(None) == "" and format_value(1e-9) == "1e-09"


def box_mesh(size=0.1):
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * size / 2
    f = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],
        ]
    )
    return v, f


def test_mesh_marker():
    v, f = box_mesh()
    m = roundtrip(mesh_marker(v, f, RZ90, [0, 0, 0.5], header(), ns="duck", marker_id=2, lifetime_s=0.25))
    assert m.type == m.TRIANGLE_LIST and m.ns == "duck" and m.id == 2
    assert len(m.points) == 36 and m.header.frame_id == "camera_color_optical_frame"
    assert (m.lifetime.sec, m.lifetime.nanosec) == (0, 250000000)
    np.testing.assert_allclose([m.points[0].x, m.points[0].y, m.points[0].z], v[0])
    thin = mesh_marker(v, np.tile(f, (100, 1)), np.eye(3), [0, 0, 1], header(), ns="d", max_triangles=100)
    assert 0 < len(thin.points) // 3 <= 100
    arr = marker_array([m])
    assert arr.markers[0].action == arr.markers[0].DELETEALL and len(arr.markers) == 2
    assert len(marker_array([m], clear_first=False).markers) == 1


def test_mesh_marker_rejects_bad_faces():
    from msg_adapters import ArrayFormatError

    v, f = box_mesh()
    with pytest.raises(ArrayFormatError, match=r"faces index vertices 0\.\.7"):
        mesh_marker(v, f + 1, np.eye(3), [0, 0, 1], header(), ns="d")


def test_overlay_draws_where_the_camera_sees():
    """Model points and axes land where K projects them; the x axis goes right, y down."""
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    rgb = np.zeros((480, 640, 3), np.uint8)
    pts = np.array([[0.05, -0.05, 0.0]])  # -> pixel (345, 215), off every axis line
    pose = OverlayPose(np.eye(3), np.array([0.0, 0.0, 1.0]), pts, color=(255, 0, 255), label="duck")
    img = draw_overlay(rgb, K, [pose], axis_length_m=0.1)
    assert rgb.sum() == 0, "input must not be modified"
    # x axis: from (320, 240) to (370, 240), drawn red
    assert img[240, 345, 0] > 200 and img[240, 345, 2] < 50
    # y axis points down in the optical frame: (320, 240) -> (320, 290), green
    assert img[265, 320, 1] > 200
    # nothing is drawn far from the object
    assert img[10:100, 10:100].sum() == 0
    msg = debug_image(rgb, K, [pose._replace(label="")], header())
    out = image_to_numpy(roundtrip(msg))
    assert msg.encoding == "rgb8" and msg.header.frame_id == "camera_color_optical_frame"
    np.testing.assert_array_equal(out[215, 345], [255, 0, 255])
    np.testing.assert_array_equal(img[215, 345], [255, 0, 255])


def test_a_pose_converted_again_is_a_message_of_its_own():
    """pose_msg keeps the conversions of the poses it saw lately: the same values, a fresh message each time,
    and a bad pose still refused."""
    from msg_adapters import InvalidPoseError, poses

    R = Rotation.from_euler("xyz", [0.3, -1.2, 2.0]).as_matrix()
    t = np.array([0.1, -0.2, 0.7])
    a, b = poses.pose_msg(R, t), poses.pose_msg(R.copy(), t.copy())
    assert a == b and a is not b and a.orientation is not b.orientation
    a.position.x = 5.0  # a caller that edits its message changes no other one
    assert poses.pose_msg(R, t).position.x == pytest.approx(0.1)
    R2, t2 = poses.pose_to_matrix(b)
    assert np.allclose(R2, R) and np.allclose(t2, t)
    with pytest.raises(InvalidPoseError):
        poses.pose_msg(R * 2.0, t)
    with pytest.raises(InvalidPoseError):
        poses.pose_msg(R, np.zeros(300))  # another shape: refused, not confused with a cached pose
    for k in range(poses._POSES_MAX + 10):  # bounded
        poses.pose_msg(R, t + k * 1e-3)
    assert len(poses._POSES) <= poses._POSES_MAX


def test_detection_poses_read_back_what_detection_array_writes():
    from msg_adapters.detections import DetectionOut, detection_array, detection_poses

    R = Rotation.from_euler("xyz", [0.1, 0.2, -0.3]).as_matrix()
    dets = [
        DetectionOut("master_chef_can", 3, 0.9, R, np.array([0.1, 0.0, 0.7]), None, np.ones(3) * 0.1),
        DetectionOut("mug", 0, 0.5, np.eye(3), np.array([0.0, 0.1, 0.6]), None, np.ones(3) * 0.1),
    ]
    msg = deserialize_message(
        serialize_message(detection_array(dets, Header(frame_id="cam"))), type(detection_array([], Header()))
    )
    got = detection_poses(msg)
    assert [(n, i) for n, i, _, _ in got] == [("master_chef_can", 3), ("mug", 0)]  # a name with underscores
    assert np.allclose(got[0][2], R) and np.allclose(got[0][3], [0.1, 0.0, 0.7])
    msg.detections[0].id = "nameless"
    with pytest.raises(ValueError, match="not <object>_<instance id>"):
        detection_poses(msg)
