"""Module boundaries: imports point down the stack, and model/ and voting_cuda/ never touch ROS.

The stack, bottom first (docs/architecture.md):
voting_cuda -> model.inference -> model.offline; msg_adapters; pose_node (model.inference +
msg_adapters); rgbd_pose, the tools layer, on top of everything.
"""

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("rgbd_pose", "pose_node", "msg_adapters", "model", "voting_cuda")
ROS_MODULES = (  # model/ and voting_cuda/ import none of these: no ROS, and no install layout
    "rclpy",
    "ament_index_python",
    "sensor_msgs",
    "geometry_msgs",
    "std_msgs",
    "diagnostic_msgs",
    "visualization_msgs",
    "builtin_interfaces",
    "msg_adapters",
    "pose_node",
)


# layer -> the layers it may import (besides itself); model._version is the bottom of all
ALLOWED = {
    "voting_cuda": set(),
    "model.inference": {"voting_cuda"},
    "model.offline": {"model.inference", "voting_cuda"},
    "msg_adapters": set(),
    "pose_node": {"model.inference", "msg_adapters", "voting_cuda"},
    "rgbd_pose": {"model.inference", "model.offline", "msg_adapters", "pose_node", "voting_cuda"},
}


def layer_of(module: str) -> str | None:
    """The layer of a dotted module name of this repository, or None (third party, model._version)."""
    parts = module.split(".")
    if parts[0] == "model":
        if len(parts) > 1 and parts[1] == "_version":
            return None
        if len(parts) > 1 and parts[1] in ("inference", "offline"):
            return f"model.{parts[1]}"
        return "model.inference"  # the package itself re-exports the inference layer's names
    return parts[0] if parts[0] in ALLOWED else None


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def internal_imports(source: str, module: str, is_package: bool) -> set[str]:
    """Dotted names of every module that ``source`` (module ``module``) imports, relative ones resolved."""
    names = set()
    base = module.split(".") if is_package else module.split(".")[:-1]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                pkg = base[: len(base) - node.level + 1]
                prefix = ".".join(pkg + ([node.module] if node.module else []))
            else:
                prefix = node.module
            names.add(prefix)
            names.update(f"{prefix}.{alias.name}" for alias in node.names)  # `from model import offline`
    return {n for n in names if layer_of(n) is not None}


def upward_imports(source: str, module: str, is_package: bool = False) -> list[str]:
    """The imports of ``source`` that point up (or across) the stack: layers its own may not import."""
    own = layer_of(module)
    return sorted(
        n
        for n in internal_imports(source, module, is_package)
        if layer_of(n) != own and layer_of(n) not in ALLOWED[own]
    )


def test_imports_point_down_the_stack():
    bad = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            module = module_name(path)
            if layer_of(module) is None:
                continue
            up = upward_imports(path.read_text(), module, path.name == "__init__.py")
            bad += [f"{path.relative_to(ROOT)} imports {u}" for u in up]
    assert not bad, "imports that point up the stack:\n" + "\n".join(bad)


@pytest.mark.parametrize(
    "module, source",
    [
        ("model.inference.pipeline", "from ..offline.evaluate import evaluate"),
        ("model.inference.pipeline", "import model.offline.train"),
        ("model.inference.checkpoint", "from rgbd_pose.resources import cache_dir"),
        ("pose_node.processing", "from model.offline.bop import BopDataset"),
        ("pose_node.main", "from rgbd_pose import __version__"),
        ("msg_adapters.poses", "from model.inference.rotations import quaternion_to_matrix"),
        ("voting_cuda.ransac", "from model import geodesic_angle"),
    ],
)
def test_the_layer_check_catches_an_upward_import(module, source):
    assert upward_imports(source, module), f"{source!r} in {module} was not caught"


def test_the_layer_check_allows_downward_imports():
    assert upward_imports("from ..inference.crops import mask_box\nimport voting_cuda", "model.offline.dataset") == []
    assert upward_imports("from model.inference.pipeline import Cancelled", "pose_node.node") == []
    assert upward_imports("from model._version import __version__", "pose_node.main") == []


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


def test_the_frame_path_loads_no_offline_code():
    code = (
        "import sys, model.inference.pipeline, model.inference.checkpoint, pose_node.processing; "
        "print(sorted(m for m in sys.modules if m.startswith('model.offline')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"


def test_the_ros_check_catches_rclpy_and_the_install_layout(tmp_path):
    for source in ("import rclpy.node", "from ament_index_python.packages import get_package_share_directory"):
        f = tmp_path / "m.py"
        f.write_text(f"def f():\n    {source}\n")  # function-local imports count too
        assert imported_modules(f) & set(ROS_MODULES), source


def test_importing_model_and_voting_loads_no_rclpy():
    code = "import sys, model, voting_cuda; print(sorted(m for m in sys.modules if m.split('.')[0] == 'rclpy'))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"


def test_ros_quaternion_order_appears_only_in_poses():
    """xyzw <-> wxyz happens in one module: msg_adapters/poses.py builds every Quaternion."""
    sources = [p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))]
    users = [p.relative_to(ROOT).as_posix() for p in sources if re.search(r"\bQuaternion\(", p.read_text())]
    assert users == ["msg_adapters/poses.py"]


def test_estimate_reads_as_its_stages():
    """PosePipeline.estimate stays a list of its stages (each in its own module): 40 lines at most."""
    tree = ast.parse((ROOT / "model" / "inference" / "pipeline.py").read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "PosePipeline")
    est = next(n for n in cls.body if isinstance(n, ast.FunctionDef) and n.name == "estimate")
    start = min([est.lineno, *(d.lineno for d in est.decorator_list)])
    assert est.end_lineno - start + 1 <= 40
    called = {n.func.id for n in ast.walk(est) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}
    assert {"crop", "vote"} <= called  # the stage functions of crops.py and vote.py


def test_no_module_over_600_lines():
    """Files in the package's layers stay readable: 600 lines at most each, the parameter table aside (one
    entry per parameter, the source that config/pose_node.yaml and docs/node.md are generated from)."""
    table = ROOT / "pose_node" / "params.py"
    long = {
        str(p.relative_to(ROOT)): n
        for layer in ("model", "pose_node", "rgbd_pose", "msg_adapters", "voting_cuda")
        for p in (ROOT / layer).rglob("*.py")
        if p != table and (n := len(p.read_text().splitlines())) > 600
    }
    assert not long, f"over 600 lines: {long}"
