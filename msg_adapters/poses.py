"""(R, t) <-> geometry_msgs Pose, PoseStamped, PoseArray and PoseWithCovariance(Stamped).

This module is the one place where the internal (w, x, y, z) quaternion order
meets ROS's (x, y, z, w): :func:`quaternion_to_ros` and :func:`ros_to_quaternion`.
Poses are model-to-camera (``R_m2c``, ``t_m2c`` [m]) in the optical frame of the
image they were computed from; the header (stamp and frame_id) is that image's.
A covariance is 6 x 6 in ROS's order (x, y, z, rotation about X, Y, Z) in m^2 and rad^2, in that
frame; an unknown one goes out as ``UNKNOWN_COVARIANCE`` (element 0 is -1, sensor_msgs' convention).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from geometry_msgs.msg import (
    Point,
    Pose,
    PoseArray,
    PoseStamped,
    PoseWithCovariance,
    PoseWithCovarianceStamped,
    Quaternion,
)
from std_msgs.msg import Header

from .errors import InvalidPoseError
from .header import copy_header
from .rotation import is_rotation_matrix, matrix_to_quaternion, quaternion_to_matrix


def quaternion_to_ros(q_wxyz: np.ndarray) -> Quaternion:
    """Internal (w, x, y, z) -> geometry_msgs/Quaternion (x, y, z, w)."""
    w, x, y, z = (float(c) for c in q_wxyz)
    return Quaternion(x=x, y=y, z=z, w=w)


def ros_to_quaternion(q: Quaternion) -> np.ndarray:
    """geometry_msgs/Quaternion (x, y, z, w) -> internal (w, x, y, z) float64."""
    return np.array([q.w, q.x, q.y, q.z], dtype=np.float64)


def _checked(R_m2c: np.ndarray, t_m2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R_m2c, dtype=np.float64)
    t = np.asarray(t_m2c, dtype=np.float64).reshape(-1)
    if not is_rotation_matrix(R):
        raise InvalidPoseError(f"R_m2c is not a finite 3x3 rotation matrix: {R.tolist()}")
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise InvalidPoseError(f"t_m2c must be 3 finite values [m], got {t.tolist()}")
    return R, t


# the checked poses converted lately, by their bytes: a frame publishes each pose in several messages (pose,
# pose_with_covariance, poses, detections, the box centre, TF), and a tracked frame keeps its alternatives;
# the check and the conversion (~0.25 ms) are done once, each message gets its own Pose
_POSES: dict[bytes, tuple[float, ...]] = {}
_POSES_MAX = 1024


def pose_msg(R_m2c: np.ndarray, t_m2c: np.ndarray) -> Pose:
    """Rotation matrix and translation [m] -> geometry_msgs/Pose.

    Raises:
        InvalidPoseError: R is not a proper rotation or t is not 3 finite numbers.
    """
    R = np.ascontiguousarray(R_m2c, dtype=np.float64)
    t = np.ascontiguousarray(t_m2c, dtype=np.float64)
    key = R.tobytes() + t.tobytes() + repr((R.shape, t.shape)).encode()
    v = _POSES.get(key)
    if v is None:
        R, t = _checked(R, t)
        q = quaternion_to_ros(matrix_to_quaternion(R))
        v = (float(t[0]), float(t[1]), float(t[2]), q.x, q.y, q.z, q.w)
        if len(_POSES) >= _POSES_MAX:
            _POSES.clear()
        _POSES[key] = v
    return Pose(position=Point(x=v[0], y=v[1], z=v[2]), orientation=Quaternion(x=v[3], y=v[4], z=v[5], w=v[6]))


def pose_stamped(R_m2c: np.ndarray, t_m2c: np.ndarray, header: Header) -> PoseStamped:
    """PoseStamped carrying the input image's header (stamp and optical frame)."""
    return PoseStamped(header=copy_header(header), pose=pose_msg(R_m2c, t_m2c))


def pose_array(R_m2c: Sequence[np.ndarray], t_m2c: Sequence[np.ndarray], header: Header) -> PoseArray:
    """PoseArray of several instances of one class, in the input image's frame."""
    if len(R_m2c) != len(t_m2c):
        raise InvalidPoseError(f"got {len(R_m2c)} rotations but {len(t_m2c)} translations")
    return PoseArray(header=copy_header(header), poses=[pose_msg(R, t) for R, t in zip(R_m2c, t_m2c, strict=True)])


UNKNOWN_COVARIANCE = np.concatenate([[-1.0], np.zeros(35)])

# the covariances checked lately, by their bytes: a frame publishes each in two messages (pose_with_covariance
# and detections), and the check's eigenvalues cost more than the rest of the message
_COVARIANCES: set[bytes] = set()
_COVARIANCES_MAX = 1024


def covariance_msg(covariance: np.ndarray | None) -> np.ndarray:
    """A 6 x 6 covariance -> the message's 36 row-major float64 values; None -> ``UNKNOWN_COVARIANCE``.

    Raises:
        InvalidPoseError: not a finite, symmetric, positive semi-definite 6 x 6 matrix.
    """
    if covariance is None:
        return UNKNOWN_COVARIANCE.copy()
    C = np.array(covariance, dtype=np.float64)  # a copy: the message's own values
    if C.shape != (6, 6):
        raise InvalidPoseError(f"covariance must be a finite 6x6 matrix, got shape {C.shape}")
    key = C.tobytes()
    if key not in _COVARIANCES:
        if not np.isfinite(C).all():
            raise InvalidPoseError(f"covariance must be a finite 6x6 matrix, got shape {C.shape}")
        # symmetric to rounding (numpy.allclose's rule, rtol 1e-9, atol 1e-12), no eigenvalue below -1e-12
        if not (np.abs(C - C.T) <= 1e-12 + 1e-9 * np.abs(C.T)).all() or np.linalg.eigvalsh(C).min() < -1e-12:
            raise InvalidPoseError("covariance must be symmetric positive semi-definite")
        if len(_COVARIANCES) >= _COVARIANCES_MAX:
            _COVARIANCES.clear()
        _COVARIANCES.add(key)
    return C.reshape(36)


def pose_with_covariance(R_m2c: np.ndarray, t_m2c: np.ndarray, covariance: np.ndarray | None) -> PoseWithCovariance:
    """geometry_msgs/PoseWithCovariance of a pose and its 6 x 6 covariance (None: unknown)."""
    return PoseWithCovariance(pose=pose_msg(R_m2c, t_m2c), covariance=covariance_msg(covariance))


def pose_with_covariance_stamped(
    R_m2c: np.ndarray, t_m2c: np.ndarray, covariance: np.ndarray | None, header: Header
) -> PoseWithCovarianceStamped:
    """PoseWithCovarianceStamped carrying the input image's header."""
    return PoseWithCovarianceStamped(header=copy_header(header), pose=pose_with_covariance(R_m2c, t_m2c, covariance))


def pose_to_matrix(pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """geometry_msgs/Pose -> (R_m2c 3x3, t_m2c (3,) [m]), float64."""
    if not np.isfinite([pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w]).all():
        raise InvalidPoseError(f"Pose.orientation is not finite: {pose.orientation}")
    q = ros_to_quaternion(pose.orientation)
    if np.linalg.norm(q) < 1e-9:
        raise InvalidPoseError("Pose.orientation is the zero quaternion")
    t = np.array([pose.position.x, pose.position.y, pose.position.z], dtype=np.float64)
    return quaternion_to_matrix(q), t


def pose_array_to_matrices(msg: PoseArray) -> list[tuple[np.ndarray, np.ndarray]]:
    """geometry_msgs/PoseArray -> [(R_m2c, t_m2c [m]), ...] in message order."""
    return [pose_to_matrix(p) for p in msg.poses]
