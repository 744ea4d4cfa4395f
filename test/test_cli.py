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


def test_pose_node_help_ignores_ros_args_and_a_missing_checkpoint_is_a_clear_exit(tmp_path):
    helped = run(BIN / "pose_node", "--help", "--ros-args", "-p", "x:=1")
    assert helped.returncode == 0 and "usage: ros2 run rgbd_pose pose_node" in helped.stdout
    refused = run(BIN / "pose_node", "--ros-args", "-p", f"checkpoint:={tmp_path / 'nowhere'}")
    assert refused.returncode == 1 and "has no pose.pt" in refused.stderr and "nowhere" in refused.stderr


def test_bench_quick_writes_measured_figures(tmp_path):
    out = run(
        BIN / "rgbd-pose",
        "bench",
        "--quick",
        "--only",
        "adapters",
        "training",
        "pipeline",
        "--out",
        tmp_path,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    data = json.loads((tmp_path / "bench.json").read_text())
    pair = data["results"]["adapters"]["decode_rgb8_depth16_pair"]
    assert pair["n"] == 50 and 0 < pair["min_ms"] <= pair["p50_ms"] <= pair["p95_ms"]
    assert "decode_rgb8_depth16_pair" in (tmp_path / "bench.md").read_text()
    assert data["machine"]["cpus"] >= 1
    train = data["results"]["training"]["cpu_posenet_lite_train_step_b8"]
    assert train["samples_per_s"] == pytest.approx(8 / (train["p50_ms"] / 1e3))
    assert "samples/s" in (tmp_path / "bench.md").read_text() and set(data) == {
        "machine",
        "quick",
        "results",
        "seconds",
    }
    stages = data["results"]["pipeline"]
    for n in (1, 5, 10):  # every stage of the frame path, per instance count
        parts = [
            stages[f"cpu_{n}inst_{k}"]["p50_ms"]
            for k in ("decode", "segmentation", "crops", "pose_net", "voting", "refine", "publish")
        ]
        assert all(p > 0 for p in parts) and stages[f"cpu_{n}inst_total"]["n"] == 5
    # the same frame with bf16 autocast + channels_last, from arrays (no decode / publish rows); --quick: 5 only
    assert stages["cpu_bf16_cl_5inst_pose_net"]["p50_ms"] > 0 and "cpu_bf16_cl_5inst_decode" not in stages
    assert "cpu_bf16_cl_1inst_total" not in stages


def test_pipeline_bench_runs_without_ros(tmp_path, monkeypatch):
    """The GPU machine has no rclpy or pybullet: the frame path bench must run from arrays and the cache."""
    code = (
        "import sys; sys.modules.update(dict.fromkeys(['rclpy', 'std_msgs', 'sensor_msgs', 'geometry_msgs', "
        "'pybullet'])); from rgbd_pose import bench; r = bench.bench_pipeline(repeats=50); "
        "print(sorted(k for k in r if k.startswith('cpu_1inst')))"
    )
    import os

    from rgbd_pose.bench import bench_frame

    monkeypatch.setenv("RGBD_POSE_CACHE", str(tmp_path))
    bench_frame()  # rendered here, with pybullet; the child finds it in the cache
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=os.environ)
    assert out.returncode == 0, out.stderr
    assert "cpu_1inst_pose_net" in out.stdout and "cpu_1inst_decode" not in out.stdout


def test_bench_unknown_name_is_a_clear_error(tmp_path):
    out = run(BIN / "rgbd-pose", "bench", "--only", "nope", "--out", tmp_path)
    assert out.returncode == 2 and "unknown benchmark(s) ['nope']" in out.stderr


@pytest.mark.slow
def test_demo_runs_the_node_end_to_end(tmp_path):
    out = run(BIN / "rgbd-pose", "demo", "--seconds", "4", "--detect-seconds", "3", "--out", str(tmp_path), timeout=400)
    assert out.returncode == 0, out.stdout + out.stderr
    for mode, sent in (("mode track \\(the default\\)", 120), ("mode detect", 90)):
        m = re.search(
            mode + r": processed (\d+) of (\d+) frames published at 30 Hz, [\d.]+ Hz; .*p50 \d+ ms", out.stdout
        )
        assert m and int(m.group(1)) >= 2 and int(m.group(2)) == sent, out.stdout
    m = re.search(r"mode track \(the default\): .*; (\d+) frames tracked, (\d+) detected", out.stdout)
    assert m and int(m.group(1)) >= 1 and int(m.group(2)) >= 1, out.stdout  # the default mode tracks
    assert "| duck |" in out.stdout and "mean ADD(-S) accuracy over objects in view, mode track" in out.stdout
    import cv2

    overlay = cv2.imread(str(tmp_path / "overlay.png"))
    assert overlay is not None and overlay.shape == (480, 640, 3)


@pytest.mark.parametrize("cmd, train_fn", [("train-pose", "train_pose"), ("train-seg", "train_seg")])
def test_train_commands_pass_the_lr_drop_to_the_config(cmd, train_fn, monkeypatch, tmp_path):
    """docs/training.md's fine-tuning commands: --lr-drop-epoch / --lr-drop-factor reach the config."""
    import model.offline.train
    from rgbd_pose.cli import main

    seen = {}

    def fake(data, objects, out, cfg, **kw):
        seen["cfg"] = cfg
        return {"history": [], "train_instances": 0, "frames": 0, "seconds": 0.0, "device": "cpu"}

    monkeypatch.setattr(model.offline.train, train_fn, fake)
    extra = ["--mask-noise", "0.5"] if cmd == "train-pose" else []
    assert (
        main(
            [
                cmd,
                "--data",
                str(tmp_path),
                "--out",
                str(tmp_path / "o"),
                "--epochs",
                "24",
                "--lr-drop-epoch",
                "20",
                "--lr-drop-factor",
                "0.3",
                *extra,
            ]
        )
        == 0
    )
    cfg = seen["cfg"]
    assert (cfg.epochs, cfg.lr_drop_epoch, cfg.lr_drop_factor) == (24, 20, 0.3)
    assert cmd != "train-pose" or cfg.mask_noise == 0.5
    main([cmd, "--data", str(tmp_path), "--out", str(tmp_path / "o")])
    assert (seen["cfg"].lr_drop_epoch, seen["cfg"].lr_drop_factor) == (0, 0.1), "unset: the config's defaults"


def test_the_docs_name_every_benchmark_and_the_readme_stays_a_front_door():
    from pathlib import Path

    from rgbd_pose.bench import BENCHMARKS

    root = Path(__file__).resolve().parents[1]
    cli_md = (root / "docs" / "cli.md").read_text()
    row = next(line for line in cli_md.splitlines() if line.startswith("| `bench` |"))
    assert all(f" {name} " in row or f" {name}`" in row for name in [*BENCHMARKS, "soak"]), row
    assert len((root / "README.md").read_text().splitlines()) <= 220  # the details live in docs/
