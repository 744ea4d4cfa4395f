"""launch/pose_node.launch.py: it parses, declares its arguments, and its topics default to a RealSense's.

The launch packages have no wheels, so the file is read as source here; with a ROS install the
last test builds the launch description.
"""

import ast
from pathlib import Path

import pytest

from pose_node.params import REALSENSE_TOPICS

LAUNCH = Path(__file__).resolve().parents[1] / "launch" / "pose_node.launch.py"


def _arguments() -> dict[str, object]:
    tree = ast.parse(LAUNCH.read_text(), filename=str(LAUNCH))
    (value,) = [n.value for n in tree.body if isinstance(n, ast.Assign) and n.targets[0].id == "ARGUMENTS"]
    return {name: default for name, default, _ in ast.literal_eval(value)}


def test_the_launch_file_parses_and_declares_its_arguments():
    tree = ast.parse(LAUNCH.read_text(), filename=str(LAUNCH))
    assert any(isinstance(n, ast.FunctionDef) and n.name == "generate_launch_description" for n in tree.body)
    args = _arguments()
    want = {"params_file", "namespace", "node_name", "managed", "checkpoint", "use_sim_time"}
    assert want | {"rgb_topic", "depth_topic", "camera_info_topic"} == set(args)
    assert args["managed"] == "false" and args["node_name"] == "pose_node"
    topics = REALSENSE_TOPICS  # the node's own defaults are relative; the launch file's a driver's
    assert (args["rgb_topic"], args["depth_topic"], args["camera_info_topic"]) == (
        topics["rgb"],
        topics["depth"],
        topics["camera_info"],
    )


def test_setup_installs_the_launch_file():
    setup = (LAUNCH.parents[1] / "setup.py").read_text()
    assert '(f"share/{PACKAGE}/launch", sorted(glob("launch/*.launch.py")))' in setup


def test_the_launch_description_builds_with_a_ros_install():
    pytest.importorskip("launch_ros", reason="launch_ros has no wheel; needs a ROS 2 install")
    import importlib.util

    spec = importlib.util.spec_from_file_location("pose_node_launch", LAUNCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    names = {a.name for a in module.generate_launch_description().get_launch_arguments()}
    assert names == set(_arguments())
