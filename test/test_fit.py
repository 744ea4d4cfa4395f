"""``rgbd-pose fit``: one command from an object set to a checkpoint, within a budget, resumable."""

import json

import pytest
import torch

from model import build_seg_net
from model.inference.checkpoint import checkpoint_objects, load_seg_checkpoint
from model.inference.pipeline import PosePipeline
from model.inference.publish import CHOSEN, read_chosen_thresholds
from model.offline.train import _init_weights
from pose_node.install import resolve_checkpoint
from rgbd_pose.cli import main
from rgbd_pose.fit import FitCamera, FitState, _camera_of_batch, load_fit_config

TWO = """objects:
  - {id: 3, name: duck, mesh: "pybullet_data:duck.obj", scale: 0.05, symmetry: none}
  - {id: 7, name: jenga, mesh: "pybullet_data:jenga/jenga.obj", scale: [0.075, 0.025, 0.015],
     symmetry: {discrete: [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]]}}
"""
TINY = """cameras: [{width: 160, height: 120, focal: [150, 170]}, {width: 200, height: 150, focal: [180, 200]}]
images_per_scene: 2
scenes_per_batch: 1
max_train_scenes: 2
val_scenes: 1
calib_scenes: 4
split_images_per_scene: 3
chunk_steps: {seg: 2, pose: 2}
synth: {objects_per_scene: [2, 2], distance: [0.3, 0.5], distractors: [0, 1]}
"""


def test_fit_config_merges_and_checks_its_keys(tmp_path):
    f = tmp_path / "fit.yaml"
    f.write_text("chunk_steps: {seg: 5}\ncameras: [{width: 320, height: 240, focal: [300, 320], weight: 3}]\n")
    cfg = load_fit_config(f)
    assert cfg.chunk_steps == {"seg": 5, "pose": 400}  # the other trainer keeps its default
    assert cfg.cameras == (FitCamera(320, 240, (300.0, 320.0), 3.0),)
    f.write_text("hours: 3\n")
    with pytest.raises(ValueError, match="unknown fit key"):
        load_fit_config(f)
    f.write_text("shares: {render: 0.5}\n")
    with pytest.raises(ValueError, match="summing to 1"):
        load_fit_config(f)


def test_training_scenes_cycle_the_camera_families_by_weight():
    cfg = load_fit_config(None)
    sizes = [_camera_of_batch(cfg, b).width for b in range(6)]
    assert sizes == [640, 640, 1280, 640, 640, 1280]  # weights 2 : 1


def test_fit_writes_a_checkpoint_the_node_loads_and_goes_on_where_it_stopped(tmp_path, capsys):
    (tmp_path / "two.yaml").write_text(TWO)
    (tmp_path / "tiny.yaml").write_text(TINY)
    out = tmp_path / "ck"
    args = ["fit", "--objects", str(tmp_path / "two.yaml"), "--out", str(out), "--config", str(tmp_path / "tiny.yaml")]
    assert main([*args, "--hours", "0.008", "--workers", "1"]) == 0
    work = tmp_path / "ck.work"
    state = FitState(work)
    first = {k: json.loads((work / k / "fit_progress.json").read_text()) for k in ("seg", "pose")}
    share = 0.008 * 3600 * state.data["config"]["shares"]["train"]
    for prog in first.values():  # each trainer stops at its share: the last chunk that fits
        assert prog["chunks"] >= 1 and prog["spent_s"] <= share + prog["last_chunk_s"]
    # a checkpoint of the set's objects that the pipeline (and so pose_node) loads, with its confidence
    assert [(o.obj_id, o.name, o.symmetric) for o in checkpoint_objects(out)] == [
        (3, "duck", False),
        (7, "jenga", True),
    ]
    seg, _ = load_seg_checkpoint(out / "seg.pt")
    assert seg.cfg.n_classes == 3
    # each trainer keeps its best chunk on validation, and the checkpoint carries both best ones
    for k in ("seg", "pose"):
        assert 1 <= first[k]["best_chunk"] <= first[k]["chunks"] and 0.0 <= first[k]["best"] <= 1.0
    best_seg, _ = load_seg_checkpoint(work / "seg" / "best_seg.pt")
    assert all(torch.equal(v, best_seg.state_dict()[n]) for n, v in seg.state_dict().items())
    pipe = PosePipeline.from_checkpoint(out, device="cpu")
    assert pipe.seg_net is not None
    report = json.loads((out / "fit_report.json").read_text())
    # calibrated on the calib split; a confidence.json only where the fit succeeded (too few right
    # detections for a net this short-trained is reported, and the node then refuses the checkpoint)
    assert len((work / "calibrate" / "calib" / "detections.csv").read_text().splitlines()) > 5
    assert (out / "confidence.json").exists() == (report["calibration"]["error"] is None)
    assert (pipe.confidence is not None) == (report["calibration"]["error"] is None)
    assert report["train_scenes"] == 2 and set(report["validation"]) == {"predicted", "published", "true"}
    assert "| duck |" in (out / "fit_report.md").read_text()
    # publish.json: the thresholds chosen on the validation split, where a confidence was fitted
    chosen = report["publish_thresholds"]
    assert read_chosen_thresholds(out) == ({k: chosen[k] for k in CHOSEN} if chosen else {})
    assert chosen is None or chosen["false_per_image"] <= 0.2
    assert chosen is None or report["calibration"]["error"] is None
    render_spent = state.spent("render")

    # again, with more budget: no new rendering, both trainers go on from their last chunk, the report is redone
    capsys.readouterr()
    assert main([*args, "--hours", "0.016", "--workers", "1"]) == 0
    state = FitState(work)
    assert state.spent("render") == render_spent and "rendered" not in capsys.readouterr().out
    for k in ("seg", "pose"):
        again = json.loads((work / k / "fit_progress.json").read_text())
        assert again["chunks"] > first[k]["chunks"], k
    assert json.loads((out / "fit_report.json").read_text())["seg"]["chunks"] > first["seg"]["chunks"]
    assert "SegNet: " in (md := (out / "fit_report.md").read_text()) and "found and named) kept" in md


def test_init_from_another_object_set_takes_the_trunk_and_leaves_the_heads():
    demo, _ = load_seg_checkpoint(resolve_checkpoint(None) / "seg.pt")
    net = build_seg_net("lite", n_classes=3, depth_input="normals", normal_window=3, input_focal=360.0)
    head = net.classifier.weight.clone()
    _init_weights(load_seg_checkpoint, resolve_checkpoint(None) / "seg.pt", torch.device("cpu"), net, partial=True)
    trunk = [k for k in net.state_dict() if not k.startswith("classifier")]
    assert trunk and all(torch.equal(net.state_dict()[k], demo.state_dict()[k]) for k in trunk)
    assert torch.equal(net.classifier.weight, head)  # 3 classes, not the demo's 9: left as initialised
    with pytest.raises(ValueError, match="does not match"):
        _init_weights(load_seg_checkpoint, resolve_checkpoint(None) / "seg.pt", torch.device("cpu"), net)


def test_the_ycbv_suite_is_the_fits_generator_in_distribution_and_leaves_it_when_all_shifted():
    from dataclasses import asdict, replace

    from rgbd_pose import robustness
    from rgbd_pose.fit import FitConfig, _synth
    from rgbd_pose.resources import config_file

    suite = robustness.load_suite(config_file("robustness_suite_ycbv.yaml"))
    cfg = FitConfig()
    for name, camera in (("test_ycbv", cfg.cameras[0]), ("test_ycbv_hd", cfg.cameras[1]), ("val_ycbv", cfg.cameras[0])):
        assert asdict(suite[name].synth) == asdict(replace(_synth(cfg, camera, "train"), split=name)), name
    shifted = suite["test_ycbv_all"].synth
    assert (shifted.width, shifted.height) not in {(c.width, c.height) for c in cfg.cameras}
    assert max(shifted.focal) < min(c.focal[0] for c in cfg.cameras)
    assert max(shifted.distance) > cfg.synth["distance"][1] and shifted.principal_offset > cfg.synth["principal_offset"]
    assert shifted.distractor_set == "meshes" and shifted.floor == "images"  # families no fit data has
    assert shifted.depth_holes > cfg.synth["depth_holes"] and max(shifted.objects_per_scene) > 8
    assert {s.seed for s in suite.values()}.isdisjoint({cfg.seed, cfg.seed + 1, cfg.seed + 2})
    assert {s.role for s in suite.values()} == {"val", "test"}


def test_the_report_warns_when_the_node_would_publish_little():
    from rgbd_pose.fit import QUIET_NODE, quiet_node, report_markdown

    def figures(every, published):
        return {
            "predicted": {"add_s_accuracy_0.1d": every, "per_object": {"a": every}},
            "published": {"add_s_accuracy_0.1d": published, "per_object": {"a": published}},
            "true": {"add_s_accuracy_0.1d": 0.9, "per_object": {"a": 0.9}},
        }

    assert quiet_node(figures(0.30, 0.0)) and quiet_node(figures(0.30, 0.07))
    assert not quiet_node(figures(0.30, 0.25)) and not quiet_node(figures(0.0, 0.0))
    report = {
        "objects": "o.yaml", "names": ["a"], "budget_h": 1.0, "spent_h": {"train": 1.0}, "train_scenes": 1,
        "images_per_scene": 1, "seg": {"chunks": 1}, "pose": {"chunks": 1, "best_chunk": 1},
        "calibration": {"detections": 10, "right": 5, "covariance": False}, "validation": figures(0.3, 0.0),
    }  # fmt: skip
    md = report_markdown(report)
    assert "| a | 30.0% | 0.0% | 90.0% |" in md and QUIET_NODE[1:] in md
    assert QUIET_NODE[1:] not in report_markdown({**report, "validation": figures(0.3, 0.28)})
