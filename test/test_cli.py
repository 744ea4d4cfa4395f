"""The console scripts from `pip install -e .`: rgbd-pose and pose_node."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
VERSION = re.search(r"<version>([^<]+)</version>", (ROOT / "package.xml").read_text()).group(1)


def run(*args, timeout=120):
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def test_version_matches_package_xml():
    import rgbd_pose

    assert rgbd_pose.__version__ == VERSION
    out = run(BIN / "rgbd-pose", "--version")
    assert out.returncode == 0 and out.stdout.strip() == f"rgbd-pose {VERSION}"
    assert run(BIN / "pose_node", "--version").stdout.strip() == f"pose_node (rgbd_pose) {VERSION}"


def test_help_lists_subcommands():
    out = run(BIN / "rgbd-pose", "--help")
    assert out.returncode == 0
    for cmd in ("bench", "demo"):
        assert re.search(rf"^\s+{cmd}\s", out.stdout, re.M), out.stdout
    assert run(BIN / "rgbd-pose").returncode == 2  # no subcommand: help and a usage error


def test_pose_node_help_ignores_ros_args_and_refuses_to_run_unbuilt():
    helped = run(BIN / "pose_node", "--help", "--ros-args", "-p", "x:=1")
    assert helped.returncode == 0 and "usage: ros2 run rgbd_pose pose_node" in helped.stdout
    refused = run(BIN / "pose_node", "--ros-args", "-p", "x:=1")
    assert refused.returncode == 1 and "not implemented yet" in refused.stderr


def test_bench_quick_writes_measured_figures(tmp_path):
    out = run(BIN / "rgbd-pose", "bench", "--quick", "--only", "adapters", "--out", tmp_path)
    assert out.returncode == 0, out.stderr
    data = json.loads((tmp_path / "bench.json").read_text())
    pair = data["results"]["adapters"]["decode_rgb8_depth16_pair"]
    assert pair["n"] == 50 and 0 < pair["min_ms"] <= pair["p50_ms"] <= pair["p95_ms"]
    assert "decode_rgb8_depth16_pair" in (tmp_path / "bench.md").read_text()
    assert data["machine"]["cpus"] >= 1


def test_bench_unknown_name_is_a_clear_error(tmp_path):
    out = run(BIN / "rgbd-pose", "bench", "--only", "nope", "--out", tmp_path)
    assert out.returncode == 2 and "unknown benchmark(s) ['nope']" in out.stderr


@pytest.mark.slow
def test_demo_runs_what_exists_and_says_what_is_missing():
    out = run(BIN / "rgbd-pose", "demo", "--frames", "30", timeout=180)
    assert out.returncode == 0, out.stderr
    assert re.search(r"received probe/rgb (\d+)/30", out.stdout)
    received = int(re.search(r"received probe/rgb (\d+)/30", out.stdout).group(1))
    assert received >= 24
    assert "Not available yet" in out.stdout and "pose_node" in out.stdout
