"""vision_msgs and tf2_msgs as scripts/build_interfaces.py builds them from interfaces/ (make does, once).

They must carry ROS 2 Jazzy's RIHS01 type hashes (a real graph matches endpoints on them), travel over DDS, and the
builder must leave an importable package alone and say what is missing when it cannot build.
"""

import importlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import rclpy
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, PoseWithCovariance, Quaternion, Transform, TransformStamped, Vector3
from node_harness import Spinner, wait_for
from rclpy.context import Context
from rclpy.qos import QoSProfile, ReliabilityPolicy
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

REPO = Path(__file__).resolve().parents[1]
BUILDER = REPO / "scripts" / "build_interfaces.py"

# The hashes of a ROS 2 Jazzy install (vision_msgs 4.1.1, tf2_msgs 0.36.4), as independent ROS 2 clients and
# generated code of a Jazzy build quote them.
JAZZY_HASHES = {
    "vision_msgs/msg/Detection3DArray": "RIHS01_793f5eab9595ac1c0da07873cc859db42eae51f0ee76056db8562515d830e018",
    "vision_msgs/msg/VisionInfo": "RIHS01_95d3116a17484ad91c9a2686e1d54890bbfc3ff6c6a2de137738c4950d45d284",
    "tf2_msgs/msg/TFMessage": "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
}
TYPES = {
    "vision_msgs/msg/Detection3DArray": Detection3DArray,
    "vision_msgs/msg/VisionInfo": VisionInfo,
    "tf2_msgs/msg/TFMessage": TFMessage,
}


def test_installed_type_descriptions_carry_the_jazzy_hashes():
    """The type description files that rosidl installed (share/<pkg>/msg/<Type>.json) state Jazzy's hashes."""
    for type_name, expected in JAZZY_HASHES.items():
        pkg, _, name = type_name.split("/")
        # <prefix>/lib/pythonX.Y/site-packages/<pkg>/__init__.py -> <prefix>/share/<pkg>/msg/<Type>.json
        prefix = Path(importlib.import_module(pkg).__file__).resolve().parents[4]
        description = json.loads((prefix / "share" / pkg / "msg" / f"{name}.json").read_text())
        own = next(h for h in description["type_hashes"] if h["type_name"] == type_name)
        assert own["hash_string"] == expected, type_name


def test_publishers_announce_the_jazzy_hashes_and_messages_round_trip():
    """What DDS peers see (the hash compiled into the typesupport) is Jazzy's, and a Detection3DArray with
    hypotheses and a covariance, a TFMessage and a VisionInfo arrive intact in one process over loopback DDS."""
    stamp = Time(sec=1_700_000_000, nanosec=123_456_789)
    covariance = np.arange(36, dtype=np.float64) / 7.0
    detections = Detection3DArray(
        header=Header(stamp=stamp, frame_id="camera_color_optical_frame"),
        detections=[
            Detection3D(
                header=Header(stamp=stamp, frame_id="camera_color_optical_frame"),
                results=[
                    ObjectHypothesisWithPose(
                        hypothesis=ObjectHypothesis(class_id=class_id, score=score),
                        pose=PoseWithCovariance(
                            pose=Pose(
                                position=Point(x=0.1, y=-0.2, z=0.75),
                                orientation=Quaternion(x=0.0, y=0.0, z=0.38268343236, w=0.92387953251),
                            ),
                            covariance=covariance * score,
                        ),
                    )
                    for class_id, score in (("mug", 0.93), ("bowl", 0.05))
                ],
                bbox=BoundingBox3D(
                    center=Pose(position=Point(x=0.1, y=-0.2, z=0.75)), size=Vector3(x=0.08, y=0.08, z=0.11)
                ),
                id="mug/3",
            )
        ],
    )
    transforms = TFMessage(
        transforms=[
            TransformStamped(
                header=Header(stamp=stamp, frame_id="camera_color_optical_frame"),
                child_frame_id="mug_3",
                transform=Transform(
                    translation=Vector3(x=0.1, y=-0.2, z=0.75), rotation=Quaternion(z=0.38268343236, w=0.92387953251)
                ),
            )
        ]
    )
    info = VisionInfo(
        header=Header(stamp=stamp, frame_id="camera_color_optical_frame"),
        method="rgbd_pose",
        database_location="/pose_node/objects",
        database_version=4,
    )
    sent = {
        "vision_msgs/msg/Detection3DArray": detections,
        "tf2_msgs/msg/TFMessage": transforms,
        "vision_msgs/msg/VisionInfo": info,
    }

    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("interfaces_round_trip", context=ctx)
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    received: dict[str, list] = {t: [] for t in sent}
    publishers = {}
    for type_name in sent:
        topic = "/interfaces_test/" + type_name.rsplit("/", 1)[1].lower()
        publishers[type_name] = (topic, node.create_publisher(TYPES[type_name], topic, qos))
        node.create_subscription(TYPES[type_name], topic, received[type_name].append, qos)
    spinner = Spinner(ctx, node)
    try:
        for type_name, (topic, publisher) in publishers.items():
            assert wait_for(lambda p=publisher: p.get_subscription_count() == 1, 10), f"no subscriber on {topic}"
            assert wait_for(lambda t=topic: node.get_publishers_info_by_topic(t), 10), f"{topic} not on the graph"
            announced = {str(i.topic_type_hash) for i in node.get_publishers_info_by_topic(topic)}
            assert announced == {JAZZY_HASHES[type_name]}, type_name

        deadline = time.monotonic() + 10
        while not all(received.values()) and time.monotonic() < deadline:
            for type_name, (_, publisher) in publishers.items():
                if not received[type_name]:
                    publisher.publish(sent[type_name])
            time.sleep(0.1)
        assert all(received.values()), {t: len(r) for t, r in received.items()}
    finally:
        spinner.stop()
        node.destroy_node()
        rclpy.shutdown(context=ctx)

    got = received["vision_msgs/msg/Detection3DArray"][0]
    assert got.header == detections.header and len(got.detections) == 1
    detection = got.detections[0]
    assert detection.id == "mug/3" and detection.bbox == detections.detections[0].bbox
    assert [(r.hypothesis.class_id, r.hypothesis.score) for r in detection.results] == [("mug", 0.93), ("bowl", 0.05)]
    for result, expected in zip(detection.results, detections.detections[0].results, strict=True):
        assert result.pose.pose == expected.pose.pose
        np.testing.assert_array_equal(result.pose.covariance, expected.pose.covariance)
    tf = received["tf2_msgs/msg/TFMessage"][0].transforms
    assert len(tf) == 1 and tf[0].child_frame_id == "mug_3"
    assert tf[0].header == transforms.transforms[0].header and tf[0].transform == transforms.transforms[0].transform
    assert received["vision_msgs/msg/VisionInfo"][0] == info


def run_builder(prefix: Path, build_dir: Path, path: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PATH"] = path
    cmd = [sys.executable, str(BUILDER), "--prefix", str(prefix), "--build-dir", str(build_dir)]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60)


def test_builder_leaves_importable_packages_alone(tmp_path):
    """Run against this venv after make built the packages: both are found, and cmake is never started."""
    tripwire = tmp_path / "bin"
    tripwire.mkdir()
    started = tmp_path / "cmake-was-run"
    (tripwire / "cmake").write_text(f"#!/bin/sh\ntouch {started}\nexit 1\n")
    (tripwire / "cmake").chmod(0o755)

    proc = run_builder(Path(sys.prefix), tmp_path / "build", f"{tripwire}{os.pathsep}{os.environ['PATH']}")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for pkg in ("vision_msgs", "tf2_msgs"):
        assert f"{pkg}: found, not building" in proc.stdout, proc.stdout
    assert not started.exists(), "the builder ran cmake although both packages are importable"
    assert not (tmp_path / "build").exists()


def test_builder_without_cmake_exits_2_and_says_what_to_install(tmp_path):
    """A Python that cannot import vision_msgs, and no cmake on PATH: exit 2, naming cmake and how to get it."""
    # a prefix whose interpreter is the base Python under this venv: no ROS wheels, no vision_msgs
    base_python = Path(os.path.realpath(sys.executable))
    prefix = tmp_path / "prefix"
    (prefix / "bin").mkdir(parents=True)
    (prefix / "bin" / "python").symlink_to(base_python)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "_ROS_WHEELS_BOOTSTRAP_COMPLETE")}
    probe = subprocess.run([str(prefix / "bin" / "python"), "-c", "import vision_msgs"], env=env, capture_output=True)
    assert probe.returncode != 0, "the base Python imports vision_msgs: this test needs one that does not"

    # PATH: the compilers and make that this machine has, but no cmake
    tools = tmp_path / "tools"
    tools.mkdir()
    for tool in ("cc", "gcc", "c++", "g++", "make", "ninja"):
        found = shutil.which(tool)
        if found:
            (tools / tool).symlink_to(found)
    assert shutil.which("cmake", path=str(tools)) is None

    proc = run_builder(prefix, tmp_path / "build", str(tools))
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "vision_msgs: not importable" in proc.stdout and "tf2_msgs: not importable" in proc.stdout
    assert "cannot build vision_msgs and tf2_msgs: missing cmake" in proc.stderr, proc.stderr
    assert "apt install cmake" in proc.stderr and "ros-jazzy-vision-msgs" in proc.stderr, proc.stderr
    assert not (tmp_path / "build").exists()
