"""rosbag2 files, written and read with the ``rosbags`` library (no ROS install needed).

* :func:`bag_from_bop` turns a BOP split into a bag a ``ros2 bag record`` of a
  RealSense-style camera would give: rgb8 colour, 16UC1 millimetre depth and
  CameraInfo, all three with one stamp per frame, plus ground truth as a PoseArray
  per object class on ``/ground_truth/<object>/poses`` (the same stamp and optical
  frame; an empty array when the object is not in the frame).
* :func:`read_bag` reads the camera topics of any bag, ours or recorded, in either
  storage, checks that the topics exist with the right types, and returns the
  messages in log-time order as raw CDR bytes plus their header stamps.

Message layouts stay in msg_adapters: this module builds messages with it,
serialises them with ``rclpy.serialization`` (no rclpy.init needed) and hands raw
bytes to rosbags, which adds the standard metadata.yaml (with type hashes) that
``ros2 bag info`` and ``ros2 bag play`` read.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pose_node.params import REALSENSE_TOPICS

FRAME_ID = "camera_color_optical_frame"
IMAGE, CAMERA_INFO, POSE_ARRAY = "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo", "geometry_msgs/msg/PoseArray"
START_NS = 1_700_000_000 * 1_000_000_000  # first stamp of a generated bag: a fixed, realistic epoch time


class BagError(ValueError):
    """A bag that cannot be used: missing topic, wrong type, nothing to replay. The message says which."""


_CAMERA_TOPICS = REALSENSE_TOPICS  # a bag's camera topics: a driver's absolute names


@dataclass(frozen=True)
class BagTopics:
    """Topic names of the camera streams and the ground-truth prefix (defaults: a RealSense driver's)."""

    rgb: str = _CAMERA_TOPICS["rgb"]
    depth: str = _CAMERA_TOPICS["depth"]
    camera_info: str = _CAMERA_TOPICS["camera_info"]
    gt_prefix: str = "/ground_truth"
    mask: str = _CAMERA_TOPICS["mask"]  # label image (pixel = obj_id) for pose_node's use_external_mask

    def gt(self, name: str) -> str:
        return f"{self.gt_prefix.rstrip('/')}/{name}/poses"

    def with_overrides(self, spec: list[str] | None) -> BagTopics:
        """``["rgb=/my/rgb", "depth=/my/depth", ...]`` -> a copy with those topics."""
        fields = {"rgb", "depth", "camera_info", "mask"}
        values = {}
        for item in spec or []:
            key, sep, topic = item.partition("=")
            if not sep or key not in fields or not topic.startswith("/"):
                raise BagError(f"--topics takes KEY=/topic with KEY one of {sorted(fields)}, got {item!r}")
            values[key] = topic
        return BagTopics(**{**self.__dict__, **values})


def message_class(msgtype: str):
    """'sensor_msgs/msg/Image' -> the rclpy message class (rosidl_runtime_py is not installed)."""
    pkg, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _storage(name: str):
    from rosbags.rosbag2 import StoragePlugin

    try:
        return {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[name]
    except KeyError:
        raise BagError(f"storage must be mcap or sqlite3, got {name!r}") from None


def bag_from_bop(
    data: str | Path,
    out: str | Path,
    split: str = "test",
    storage: str = "mcap",
    rate_hz: float = 10.0,
    objects_yaml: str | Path | None = None,
    topics: BagTopics = BagTopics(),
    max_frames: int | None = None,
    masks: bool = False,
    progress: bool = False,
) -> dict:
    """Write the frames of ``data/split`` (in BOP order) to the bag ``out``; returns a summary.

    ``masks``: also write the ground-truth visible masks as a mono16 label image
    (pixel = obj_id, 0 = background) on ``topics.mask``, so pose_node's
    ``use_external_mask`` can score the pose stage alone on the bag.

    Frame ``i`` is stamped ``START_NS + i / rate_hz`` (header stamp = log time), so
    the bag plays at ``rate_hz``; replay-eval reports it as scene_id 0, im_id i.
    """
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import Writer
    from std_msgs.msg import Header
    from tqdm import tqdm

    from model.inference.objects import load_object_set
    from model.offline.bop import BopDataset
    from msg_adapters import intrinsics_to_camera_info, ns_to_stamp, numpy_to_image, pose_array

    from .resources import config_file

    if rate_hz <= 0:
        raise BagError(f"--rate must be positive, got {rate_hz}")
    out = Path(out)
    if out.exists():
        raise BagError(f"{out} exists; rosbag2 writes a new folder (remove it or pick another --out)")
    ds = BopDataset(data, split)
    objects = load_object_set(objects_yaml or config_file("objects/demo.yaml"))
    name_of = {o.obj_id: o.name for o in objects}
    frames = ds.frames()[: max_frames or None]
    if not frames:
        raise BagError(f"{data}/{split} has no frames")
    ts = _typestore()
    counts = {}
    with Writer(out, version=9, storage_plugin=_storage(storage)) as w:
        conns = {
            "rgb": w.add_connection(topics.rgb, IMAGE, typestore=ts),
            "depth": w.add_connection(topics.depth, IMAGE, typestore=ts),
            "camera_info": w.add_connection(topics.camera_info, CAMERA_INFO, typestore=ts),
        }
        for o in objects:
            conns[o.name] = w.add_connection(topics.gt(o.name), POSE_ARRAY, typestore=ts)
        if masks:
            conns["mask"] = w.add_connection(topics.mask, IMAGE, typestore=ts)

        def write(key, t_ns, msg):
            w.write(conns[key], t_ns, serialize_message(msg))
            counts[key] = counts.get(key, 0) + 1

        for i, (scene_id, im_id) in enumerate(tqdm(frames, desc="bag", disable=not progress)):
            t_ns = START_NS + round(i * 1e9 / rate_hz)
            f = ds.frame(scene_id, im_id)
            header = Header(stamp=ns_to_stamp(t_ns), frame_id=FRAME_ID)
            depth_mm = np.clip(np.round(np.nan_to_num(f.depth_m) * 1000.0), 0, 65535).astype(np.uint16)
            h, wd = f.rgb.shape[:2]
            write("camera_info", t_ns, intrinsics_to_camera_info(f.K, wd, h, header))
            write("rgb", t_ns, numpy_to_image(f.rgb, "rgb8", header))
            write("depth", t_ns, numpy_to_image(depth_mm, "16UC1", header))
            gts = ds.gt(scene_id, im_id)
            if masks:
                labels = np.zeros((h, wd), np.uint16)
                for k, g in enumerate(gts):
                    if g.obj_id in name_of:
                        labels[ds.mask(scene_id, im_id, k, visible=True)] = g.obj_id
                write("mask", t_ns, numpy_to_image(labels, "mono16", header))
            for o in objects:
                mine = [g for g in gts if g.obj_id == o.obj_id]
                write(o.name, t_ns, pose_array([g.R_m2c for g in mine], [g.t_m2c for g in mine], header))
    unknown = sorted({g.obj_id for s, i in frames for g in ds.gt(s, i)} - set(name_of))
    return {
        "bag": str(out),
        "storage": storage,
        "frames": len(frames),
        "rate_hz": rate_hz,
        "messages": counts,
        "objects": [o.name for o in objects],
        "ground_truth_ids_not_in_object_set": unknown,
    }


@dataclass
class BagMessage:
    kind: str  # "rgb", "depth", "camera_info", "mask"
    log_ns: int  # rosbag2 receive time
    stamp_ns: int  # header stamp
    raw: bytes  # CDR, as recorded


@dataclass
class BagContents:
    path: Path
    storage: str
    messages: list[BagMessage]  # the camera topics, in log-time order
    ground_truth: dict[str, dict[int, list]] = field(default_factory=dict)  # name -> stamp -> [(R, t)]
    topics: dict[str, str] = field(default_factory=dict)  # every topic of the bag -> its type

    def rgb_stamps(self) -> list[int]:
        """Stamps of the colour images in bag order: frame i of the replay."""
        return [m.stamp_ns for m in self.messages if m.kind == "rgb"]


def _header_stamp_ns(raw: bytes, msgtype: str) -> int:
    """The header stamp of a CDR message, read without decoding the payload.

    std_msgs/Header comes first in Image and CameraInfo: after the 4-byte
    encapsulation header, int32 sec and uint32 nanosec, in the byte order it names.
    """
    if len(raw) < 12 or raw[0] != 0 or raw[1] not in (0, 1):
        raise BagError(f"a {msgtype} message is not plain CDR (encapsulation {raw[:2].hex()})")
    order = "<" if raw[1] == 1 else ">"
    sec, nsec = np.frombuffer(raw[4:12], dtype=np.dtype(f"{order}i4")).astype(np.int64)
    return int(sec) * 1_000_000_000 + int(nsec) % (1 << 32)


def read_bag(
    path: str | Path, topics: BagTopics = BagTopics(), gt_names: list[str] | None = None, mask: bool = False
) -> BagContents:
    """Camera messages (and ground truth of ``gt_names`` when the bag has it) of a rosbag2 folder.

    ``mask``: the label-image topic is required too (replay with use_external_mask).

    Raises :class:`BagError` naming the problem: not a bag, a camera topic missing
    (listing what the bag has) or of the wrong type, no colour image at all.
    """
    from rclpy.serialization import deserialize_message
    from rosbags.rosbag2 import Reader

    from msg_adapters import pose_array_to_matrices, stamp_to_ns

    path = Path(path)
    if not (path / "metadata.yaml").exists():
        raise BagError(f"{path} is not a rosbag2 folder (no metadata.yaml)")
    want = {
        "rgb": (topics.rgb, IMAGE),
        "depth": (topics.depth, IMAGE),
        "camera_info": (topics.camera_info, CAMERA_INFO),
    }
    if mask:
        want["mask"] = (topics.mask, IMAGE)
    with Reader(path) as r:
        have = {c.topic: c.msgtype for c in r.connections}
        listing = ", ".join(f"{t} ({m})" for t, m in sorted(have.items())) or "no topics"
        for key, (topic, msgtype) in want.items():
            if topic not in have:
                raise BagError(
                    f"{path}: no {key} topic {topic!r} in the bag; it has {listing}. Pick the topic "
                    f"with --topics {key}=/your/topic"
                )
            if have[topic] != msgtype:
                raise BagError(f"{path}: {key} topic {topic!r} is {have[topic]}, expected {msgtype}")
        kind_of = {topic: key for key, (topic, _) in want.items()}
        gt_topic = {topics.gt(n): n for n in gt_names or [] if have.get(topics.gt(n)) == POSE_ARRAY}
        conns = [c for c in r.connections if c.topic in kind_of or c.topic in gt_topic]
        messages, gt = [], {n: {} for n in gt_topic.values()}
        from geometry_msgs.msg import PoseArray

        for c, log_ns, raw in r.messages(connections=conns):
            raw = bytes(raw)
            if c.topic in kind_of:
                messages.append(BagMessage(kind_of[c.topic], int(log_ns), _header_stamp_ns(raw, c.msgtype), raw))
            else:
                msg = deserialize_message(raw, PoseArray)
                gt[gt_topic[c.topic]][stamp_to_ns(msg.header.stamp)] = pose_array_to_matrices(msg)
        storage = "mcap" if any(p.suffix == ".mcap" for p in path.iterdir()) else "sqlite3"
    messages.sort(key=lambda m: m.log_ns)  # stable: equal log times keep the bag's order
    if not any(m.kind == "rgb" for m in messages):
        raise BagError(f"{path}: the rgb topic {topics.rgb!r} has no messages")
    return BagContents(path, storage, messages, gt, have)
