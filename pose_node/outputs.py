"""What pose_node publishes for one processed frame, and the publishers it takes (docs/node.md).

Per object: ``~/<object>/pose`` (the followed instance), ``~/<object>/pose_with_covariance`` (the same
pose and its covariance) and ``~/<object>/poses`` (every published instance). For the frame:
``~/detections`` (vision_msgs/Detection3DArray: every published instance with its id, score,
covariance, box and next-best poses), ``/tf`` (with ``publish_tf``), ``~/markers`` and
``~/debug_image`` (when enabled). Once per activation: the latched ``~/object_info``
(vision_msgs/VisionInfo), whose ``database_location`` is a YAML file of the objects' names, ids,
diameters, box sizes, symmetries and model-frame convention, written at configure.
"""

from __future__ import annotations

import os
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import yaml
from geometry_msgs.msg import PoseArray, PoseStamped, PoseWithCovarianceStamped
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from std_msgs.msg import Header
from tf2_msgs.msg import TFMessage
from vision_msgs.msg import Detection3DArray, VisionInfo
from visualization_msgs.msg import MarkerArray

from model.inference.checkpoint import CheckpointObject
from model.inference.results import detection_score
from msg_adapters import (
    OverlayPose,
    debug_image,
    marker_array,
    mesh_marker,
    pose_array,
    pose_stamped,
    pose_with_covariance_stamped,
)
from msg_adapters.detections import DetectionOut, detection_array, tf_message, vision_info

from .executor import no_events_publisher
from .processing import Outcome

_COLORS = [(0, 255, 0), (255, 64, 64), (64, 128, 255), (255, 200, 0), (255, 0, 255), (0, 255, 255)]
# tf2_ros's TransformBroadcaster QoS, so tf listeners match it; ~/object_info is latched (transient local)
_TF_QOS = QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
_LATCHED = QoSProfile(
    depth=1,
    history=HistoryPolicy.KEEP_LAST,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
MODEL_FRAME = (
    "metres; origin at the centre of the mesh's axis-aligned bounding box, axes those of the mesh as the "
    "object set scales it (config/objects/*.yaml); poses are model-to-camera in the image's optical frame "
    "(x right, y down, z forward)"
)


def extents(o: CheckpointObject) -> np.ndarray:
    """The object's axis-aligned box size [m] in its model frame (from the mesh, else the model points)."""
    pts = o.mesh_vertices if o.mesh_vertices is not None else o.model_points
    p = np.asarray(pts, dtype=np.float64)
    return p.max(0) - p.min(0)


def object_info_yaml(objects: list[CheckpointObject], checkpoint: str) -> str:
    """The object set's metadata (``~/object_info``'s database), as YAML."""
    entries = []
    for i, o in enumerate(objects):
        entries.append(
            {
                "class_id": o.name,
                "obj_id": int(o.obj_id),
                "segmentation_class": i + 1,
                "diameter_m": round(float(o.diameter), 6),
                "extents_m": [round(float(v), 6) for v in extents(o)],
                "symmetries_discrete": [[round(float(v), 6) for v in T] for T in o.symmetries_discrete],
                "continuous_axis": None if o.continuous_axis is None else [float(v) for v in o.continuous_axis],
            }
        )
    doc = {"checkpoint": str(checkpoint), "model_frame": MODEL_FRAME, "objects": entries}
    return yaml.safe_dump(doc, sort_keys=False, width=110)


def object_info_path(node_name: str) -> Path:
    """Where the node writes its object info: $ROS_HOME (default ~/.ros)/rgbd_pose/<node>/object_info.yaml."""
    home = Path(os.environ.get("ROS_HOME") or Path.home() / ".ros")
    return home / "rgbd_pose" / node_name.strip("/").replace("/", "_") / "object_info.yaml"


class Outputs:
    """The publishers of a configured node and the messages of each processed frame."""

    def __init__(
        self,
        node,
        objects: list[CheckpointObject],
        class_of_name: dict[str, int],
        get: Callable[[str], object],
        qos_overrides: dict,
    ):
        """``objects``: the published ones; ``class_of_name``: each one's segmentation class (its colour)."""
        self.node, self.objects, self.p = node, objects, get

        def make(*args, **kwargs):
            return node.create_lifecycle_publisher(*args, **kwargs, **no_events_publisher())

        self.per_object = {
            o.name: (
                make(PoseStamped, f"~/{o.name}/pose", 10, **qos_overrides),
                make(PoseArray, f"~/{o.name}/poses", 10, **qos_overrides),
                make(PoseWithCovarianceStamped, f"~/{o.name}/pose_with_covariance", 10, **qos_overrides),
            )
            for o in objects
        }
        self.detections = make(Detection3DArray, "~/detections", 10, **qos_overrides)
        self.object_info = make(VisionInfo, "~/object_info", _LATCHED)
        self.tf = make(TFMessage, "/tf", _TF_QOS) if get("publish_tf") else None
        self.markers = make(MarkerArray, "~/markers", 1, **qos_overrides)
        self.debug = make(Image, "~/debug_image", 1, **qos_overrides)
        self.extents = {o.name: extents(o) for o in objects}
        self.colour = {o.name: _COLORS[(class_of_name[o.name] - 1) % len(_COLORS)] for o in objects}

    def all(self) -> list:
        pubs = [p for trio in self.per_object.values() for p in trio]
        return [*pubs, self.detections, self.object_info, self.tf, self.markers, self.debug]

    def write_object_info(self, checkpoint: str, method: str) -> VisionInfo:
        """Write the object-info YAML and return the VisionInfo that points to it (publish on activation)."""
        text = object_info_yaml(self.objects, checkpoint)
        path = object_info_path(self.node.get_fully_qualified_name())
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        header = Header(stamp=self.node.get_clock().now().to_msg(), frame_id="")
        return vision_info(header, method, str(path), zlib.crc32(text.encode()))

    def publish(self, out: Outcome) -> None:
        """Every message of one processed frame (module docstring), stamped with its image's header. A topic
        that no subscription has matched is skipped, its message not even built (``heard``): a tracked frame
        of 8 objects has 26 messages, and building them is most of what publishing costs."""
        overlay, markers, detections = [], [], []
        want_debug = self.p("publish_debug") and heard(self.debug)
        want_markers = self.p("publish_markers") and heard(self.markers)
        want_detections = heard(self.detections)
        want_tf = self.tf is not None and heard(self.tf)
        header = out.frame.header
        for r in out.objects:
            o, ok = r.obj, r.selected
            pose_pub, poses_pub, cov_pub = self.per_object[o.name]
            if r.pose is not None:  # the instance it followed, while published (model/inference/instances.py)
                if heard(pose_pub):
                    pose_pub.publish(pose_stamped(r.pose.R_m2c, r.pose.t_m2c, header))
                if heard(cov_pub):
                    cov_pub.publish(pose_with_covariance_stamped(r.pose.R_m2c, r.pose.t_m2c, r.pose.covariance, header))
            if heard(poses_pub):
                poses_pub.publish(pose_array([d.R_m2c for d in ok], [d.t_m2c for d in ok], header))
            for d, instance_id in zip(ok, r.ids, strict=True) if want_detections or want_tf else ():
                detections.append(
                    DetectionOut(
                        name=o.name,
                        instance_id=instance_id,
                        score=detection_score(d),
                        R_m2c=d.R_m2c,
                        t_m2c=d.t_m2c,
                        covariance=d.covariance,
                        extents_m=self.extents[o.name],
                        alternatives=tuple(
                            (h.R_m2c, h.t_m2c, h.confidence if np.isfinite(h.confidence) else 0.0)
                            for h in d.alternatives
                        ),
                    )
                )
            for k, d in enumerate(ok):  # built only when enabled: a mesh marker costs ~10 ms per pose
                if want_debug:
                    overlay.append(OverlayPose(d.R_m2c, d.t_m2c, o.model_points.numpy(), self.colour[o.name], o.name))
                if want_markers:
                    markers.append(
                        mesh_marker(
                            o.mesh_vertices.numpy(),
                            o.mesh_faces.numpy(),
                            d.R_m2c,
                            d.t_m2c,
                            header,
                            ns=o.name,
                            marker_id=k,
                        )
                    )
        if want_detections:
            self.detections.publish(detection_array(detections, header))
        if want_tf and detections:
            self.tf.publish(tf_message(detections, header, self.p("tf_prefix")))
        if want_markers:
            self.markers.publish(marker_array(markers))
        if want_debug:
            self.debug.publish(debug_image(out.frame.rgb, out.frame.camera.K, overlay, header))


def heard(publisher) -> bool:
    """Whether any subscription has matched ``publisher`` (the middleware delivers to matched ones only: a
    message for none would reach nobody)."""
    return publisher.get_subscription_count() > 0
