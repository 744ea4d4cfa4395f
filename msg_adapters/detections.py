"""Detections -> vision_msgs/Detection3DArray, VisionInfo and tf2_msgs/TFMessage.

A ``DetectionOut`` is one published instance as the node hands it over: plain numbers, no model types.
Each becomes a ``vision_msgs/Detection3D``:

- ``results``: one ``ObjectHypothesisWithPose`` per pose, the kept pose first, then the next-best
  distinct ones; ``class_id`` is the object's name, ``score`` its confidence in [0, 1], and the pose a
  ``PoseWithCovariance`` (the next-best poses' covariance is unknown: element 0 is -1);
- ``bbox``: the model's axis-aligned box (the model frame's origin is its centre) at the kept pose;
- ``id``: "<object>_<instance id>", stable while the instance is seen (model/inference/instances.py).

The same instance goes to ``/tf`` as a ``TransformStamped`` from the image's optical frame to
"<prefix><object>_<instance id>". vision_msgs and tf2_msgs come from a ROS install or from
interfaces/ (scripts/build_interfaces.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from geometry_msgs.msg import Transform, TransformStamped, Vector3
from std_msgs.msg import Header
from tf2_msgs.msg import TFMessage
from vision_msgs.msg import (
    BoundingBox3D,
    Detection3D,
    Detection3DArray,
    ObjectHypothesis,
    ObjectHypothesisWithPose,
    VisionInfo,
)

from .errors import InvalidPoseError
from .header import copy_header
from .poses import pose_msg, pose_to_matrix, pose_with_covariance


@dataclass(frozen=True)
class DetectionOut:
    """One published instance."""

    name: str  # the object's name: the hypotheses' class_id
    instance_id: int
    score: float  # in [0, 1]
    R_m2c: np.ndarray  # 3 x 3
    t_m2c: np.ndarray  # (3,) [m]
    covariance: np.ndarray | None  # 6 x 6, or None (unknown)
    extents_m: np.ndarray  # (3,) the model's box size [m]
    # the next-best poses: (R 3 x 3, t (3,) [m], score in [0, 1]), best first
    alternatives: tuple = field(default_factory=tuple)

    @property
    def label(self) -> str:
        return f"{self.name}_{self.instance_id}"


def _score(x: float) -> float:
    x = float(x)
    if not np.isfinite(x) or not 0.0 <= x <= 1.0:
        raise InvalidPoseError(f"a detection score must be in [0, 1], got {x}")
    return x


def detection_msg(d: DetectionOut, header: Header) -> Detection3D:
    """One ``Detection3D`` (module docstring), stamped with ``header``."""
    size = np.asarray(d.extents_m, dtype=np.float64).reshape(-1)
    if size.shape != (3,) or not np.all(np.isfinite(size)) or size.min() < 0:
        raise InvalidPoseError(f"extents must be 3 finite non-negative sizes [m], got {size.tolist()}")
    results = [
        ObjectHypothesisWithPose(
            hypothesis=ObjectHypothesis(class_id=d.name, score=_score(d.score)),
            pose=pose_with_covariance(d.R_m2c, d.t_m2c, d.covariance),
        )
    ]
    for R, t, s in d.alternatives:
        results.append(
            ObjectHypothesisWithPose(
                hypothesis=ObjectHypothesis(class_id=d.name, score=_score(s)), pose=pose_with_covariance(R, t, None)
            )
        )
    bbox = BoundingBox3D(
        center=pose_msg(d.R_m2c, d.t_m2c), size=Vector3(x=float(size[0]), y=float(size[1]), z=float(size[2]))
    )
    return Detection3D(header=copy_header(header), results=results, bbox=bbox, id=d.label)


def detection_array(detections: list[DetectionOut], header: Header) -> Detection3DArray:
    """Every published instance of one frame in one message; empty = looked, found none."""
    return Detection3DArray(header=copy_header(header), detections=[detection_msg(d, header) for d in detections])


def detection_poses(msg: Detection3DArray) -> list[tuple[str, int, np.ndarray, np.ndarray]]:
    """A Detection3DArray as the node publishes it -> (object name, instance id, R_m2c, t_m2c) of each
    detection's kept pose (its first result); for a client that follows instances by id."""
    out = []
    for d in msg.detections:
        name, _, instance_id = d.id.rpartition("_")
        if not d.results or not name or not instance_id.isdigit():
            raise ValueError(f"detection id {d.id!r} is not <object>_<instance id>, or it has no result")
        R, t = pose_to_matrix(d.results[0].pose.pose)
        out.append((name, int(instance_id), R, t))
    return out


def tf_message(detections: list[DetectionOut], header: Header, prefix: str) -> TFMessage:
    """One transform per instance: parent = the image's optical frame, child = prefix + "<object>_<id>"."""
    transforms = []
    for d in detections:
        p = pose_msg(d.R_m2c, d.t_m2c)
        transforms.append(
            TransformStamped(
                header=copy_header(header),
                child_frame_id=f"{prefix}{d.label}",
                transform=Transform(
                    translation=Vector3(x=p.position.x, y=p.position.y, z=p.position.z), rotation=p.orientation
                ),
            )
        )
    return TFMessage(transforms=transforms)


def vision_info(header: Header, method: str, database_location: str, database_version: int) -> VisionInfo:
    """The latched ``VisionInfo``: the method and where the object set's metadata lies."""
    return VisionInfo(
        header=copy_header(header),
        method=method,
        database_location=database_location,
        database_version=int(database_version) & 0x7FFFFFFF,
    )
