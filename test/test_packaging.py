"""ament_python packaging: colcon builds it, and what `ros2 run rgbd_pose pose_node` resolves works."""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
VERSION = re.search(r"<version>([^<]+)</version>", (ROOT / "package.xml").read_text()).group(1)

SKIP = (
    ".venv",
    ".git",
    "build",
    "install",
    "log",
    "*.egg-info",
    "__pycache__",
    ".pytest_cache",
    ".ruff_cache",
    ".hypothesis",
    "bench_out",
    "demo_out",
)

# Resolve like ros2run does (ros2pkg.api.get_executable_paths): package prefix from the
# ament index, then the executables in <prefix>/lib/<package>.
RESOLVE = r"""
import json, os, sys
from ament_index_python.packages import get_package_prefix, get_package_share_directory, get_resource
prefix = get_package_prefix("rgbd_pose")
_, marker_path = get_resource("packages", "rgbd_pose")
lib = os.path.join(prefix, "lib", "rgbd_pose")
exes = sorted(f for f in os.listdir(lib) if os.access(os.path.join(lib, f), os.X_OK))
share = get_package_share_directory("rgbd_pose")
print(json.dumps({"prefix": prefix, "marker": marker_path, "lib": lib, "exes": exes, "share": share,
                  "config": sorted(os.listdir(os.path.join(share, "config")))}))
"""


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory):
    """colcon build of a copy of the source tree, into a temporary workspace."""
    ws = tmp_path_factory.mktemp("ws")
    src = ws / "src" / "rgbd_pose"
    ignore = shutil.ignore_patterns(*SKIP)
    shutil.copytree(ROOT, src, ignore=ignore)
    env = dict(os.environ, PATH=f"{VENV_BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    cmd = [str(VENV_BIN / "colcon"), "build", "--paths", str(src)]
    cmd += ["--build-base", str(ws / "build"), "--install-base", str(ws / "install")]
    proc = subprocess.run(cmd, cwd=ws, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"colcon build failed:\n{proc.stdout}\n{proc.stderr}"
    return ws / "install"


def run_env(install: Path) -> dict[str, str]:
    """What `. install/setup.sh` gives, plus the venv prefix, which is not an underlay."""
    prefix = install / "rgbd_pose"
    site = next((prefix / "lib").glob("python3*/site-packages"))
    env = dict(os.environ)
    env["AMENT_PREFIX_PATH"] = os.pathsep.join([str(prefix), sys.prefix])
    env["PYTHONPATH"] = os.pathsep.join([str(site), env.get("PYTHONPATH", "")])
    return env


@pytest.mark.slow
def test_ros2_run_resolution(colcon_install):
    import json

    env = run_env(colcon_install)
    out = subprocess.run([sys.executable, "-c", RESOLVE], env=env, cwd=colcon_install, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    found = json.loads(out.stdout)
    prefix = str(colcon_install / "rgbd_pose")
    assert found["prefix"] == prefix
    assert Path(prefix, "share/ament_index/resource_index/packages/rgbd_pose").is_file()
    assert found["exes"] == ["pose_node", "rgbd-pose"]
    assert found["share"] == f"{prefix}/share/rgbd_pose"
    assert Path(found["share"], "package.xml").is_file()
    assert {"pose_node.yaml", "fastdds_loopback.xml", "objects"} <= set(found["config"])
    assert Path(found["share"], "config/objects/demo.yaml").is_file()
    assert Path(found["share"], "config/objects/meshes/cylinder.obj").is_file()

    pose_node = Path(found["lib"], "pose_node")
    shebang = pose_node.read_text().splitlines()[0]
    assert shebang.startswith("#!") and "python" in shebang
    helped = subprocess.run([str(pose_node), "--help"], env=env, capture_output=True, text=True, timeout=60)
    assert helped.returncode == 0, helped.stderr
    assert "ros2 run rgbd_pose pose_node" in helped.stdout and "rgb/image_rect_color" in helped.stdout
    version = subprocess.run(
        [str(Path(found["lib"], "rgbd-pose")), "--version"], env=env, capture_output=True, text=True, timeout=60
    )
    assert version.returncode == 0 and version.stdout.strip() == f"rgbd-pose {VERSION}"


@pytest.mark.slow
def test_installed_executable_runs_the_installed_code(colcon_install):
    env = run_env(colcon_install)
    code = "import pose_node.main, msg_adapters; print(pose_node.main.__file__); print(msg_adapters.__file__)"
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=colcon_install, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.split()
    assert len(lines) == 2, out.stdout  # the two modules' files
    for line in lines:
        assert line.startswith(str(colcon_install)), line


@pytest.mark.slow
def test_the_installed_package_finds_its_shipped_checkpoint(colcon_install):
    env = run_env(colcon_install)
    code = "from pose_node.install import resolve_checkpoint; print(resolve_checkpoint())"
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=colcon_install, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    found = Path(out.stdout.strip())
    assert found == colcon_install / "rgbd_pose/share/rgbd_pose/checkpoints/demo"
    assert sorted(p.name for p in found.iterdir()) == sorted(p.name for p in (ROOT / "checkpoints/demo").iterdir())


def test_a_shipped_checkpoint_resolves_by_its_relative_path_from_anywhere(tmp_path, monkeypatch):
    from pose_node.install import resolve_checkpoint, share_dir

    monkeypatch.chdir(tmp_path)
    assert resolve_checkpoint("checkpoints/demo") == share_dir() / "checkpoints/demo"
    own = tmp_path / "checkpoints" / "demo"  # one of the user's own, there from the working directory: it wins
    own.mkdir(parents=True)
    (own / "pose.pt").write_bytes(b"")
    assert resolve_checkpoint("checkpoints/demo") == Path("checkpoints/demo")
    with pytest.raises(FileNotFoundError, match=r"checkpoints/nothing has no pose\.pt"):
        resolve_checkpoint("checkpoints/nothing")
