"""Module boundaries: model/ and voting_cuda/ never touch ROS."""

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("rgbd_pose", "pose_node", "msg_adapters", "model", "voting_cuda")
ROS_MODULES = ("rclpy", "sensor_msgs", "geometry_msgs", "std_msgs", "diagnostic_msgs", "visualization_msgs",
               "builtin_interfaces", "msg_adapters", "pose_node")  # fmt: skip


def imported_modules(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", ["model", "voting_cuda"])
def test_no_ros_imports(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"{package}/ has no Python files"
    for path in files:
        bad = imported_modules(path) & set(ROS_MODULES)
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_importing_model_and_voting_loads_no_rclpy():
    code = "import sys, model, voting_cuda; print(sorted(m for m in sys.modules if m.split('.')[0] == 'rclpy'))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"


def test_ros_quaternion_order_appears_only_in_poses():
    """xyzw <-> wxyz happens in one module: msg_adapters/poses.py builds every Quaternion."""
    sources = [p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))]
    users = [p.relative_to(ROOT).as_posix() for p in sources if re.search(r"\bQuaternion\(", p.read_text())]
    assert users == ["msg_adapters/poses.py"]
