"""Checkpoints (safe loading), training loops with resume, and the evaluate command."""

import csv
import json
from dataclasses import asdict, replace

import numpy as np
import pytest
import torch

from model import build_pose_net, build_seg_net
from model.inference.checkpoint import (
    CheckpointError,
    load_checkpoint_dir,
    load_pose_checkpoint,
    load_seg_checkpoint,
    object_meta,
    save_pose_checkpoint,
    save_seg_checkpoint,
)
from model.inference.objects import load_object_set
from model.offline.metrics import load_bop_results
from model.offline.synth import SynthConfig, generate
from model.offline.train import TrainPoseConfig, TrainSegConfig, paper_lr_decay, train_pose, train_seg
from rgbd_pose.resources import config_file

DEMO = config_file("objects/demo.yaml")


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("train_data")
    cfg = replace(SynthConfig(), objects_per_scene=(3, 4), distractors=(0, 1))
    generate(DEMO, root, scenes=2, images_per_scene=2, seed=21, workers=2, cfg=cfg, progress=False)
    return root


def test_evaluate_cli_defaults_are_the_nodes_and_its_params_reach_the_pipeline(tiny_data, tmp_path):
    from pose_node.params import default_params, pipeline_config
    from rgbd_pose.cli import main

    base = [
        "evaluate",
        "--checkpoint",
        "checkpoints/demo",
        "--data",
        str(tiny_data),
        "--split",
        "train",
        "--max-frames",
        "1",
        "--gt-masks",
    ]
    assert main([*base, "--out", str(tmp_path / "a")]) == 0
    m = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert m["pipeline"] == asdict(pipeline_config(default_params())) and m["min_visib_fract"] == 0.1
    flags = [
        "--param",
        "polish_iters=0",
        "--param",
        "free_space_weight=0",
        "--param",
        "verify_top_k=3",
        "--min-visib-fract",
        "0",
        "--param",
        "icp_mode=point",
        "--param",
        "twin_steps=0",
        "--param",
        "twin_keep=2",
        "--publish-thresholds",
        "--param",
        "min_confidence=0.25",
    ]
    assert main([*base, "--out", str(tmp_path / "b"), *flags]) == 0
    m = json.loads((tmp_path / "b" / "metrics.json").read_text())
    got = m["pipeline"]
    keys = ("polish_iters", "free_space_weight", "verify_top_k", "icp_mode", "twin_steps", "twin_keep")
    assert tuple(got[k] for k in keys) == (0, 0, 3, "point", 0, 2)
    assert m["min_visib_fract"] == 0.0 and m["excluded_instances"] == 0
    assert m["publish_thresholds"]["min_confidence"] == 0.25 and m["publish_thresholds"]["max_sigma"] == 0.5
    # a node parameter that evaluate does not apply, and a bad value, are refused with the reason
    assert main([*base, "--out", str(tmp_path / "c"), "--param", "sync_slop=0.1"]) == 2
    assert main([*base, "--out", str(tmp_path / "c"), "--param", "icp_mode=planar"]) == 2


def test_checkpoint_round_trip_keeps_everything_needed(tmp_path):
    objects = load_object_set(DEMO)
    pose = build_pose_net("lite", n_objects=len(objects), n_anchors=24).eval()
    seg = build_seg_net("lite", n_classes=len(objects) + 1).eval()
    save_pose_checkpoint(tmp_path / "pose.pt", pose, object_meta(objects), {"epoch": 3})
    save_seg_checkpoint(tmp_path / "seg.pt", seg, [o.obj_id for o in objects])
    pose2, meta, seg2, seg_meta = load_checkpoint_dir(tmp_path)
    assert pose2.cfg == pose.cfg and meta["train"]["epoch"] == 3 and meta["code_version"]
    assert torch.equal(meta["anchors"], pose.anchors)
    by_name = {o["name"]: o for o in meta["objects"]}
    assert by_name["jenga"]["symmetric"] and len(by_name["jenga"]["symmetries_discrete"]) == 3
    assert by_name["torus"]["continuous_axis"] == [0.0, 1.0, 0.0]
    assert by_name["duck"]["diameter"] == pytest.approx(objects[0].diameter)
    assert by_name["duck"]["model_points"].shape == (1000, 3)
    c = pose.cfg
    args = (
        torch.randn(2, 3, c.crop_size, c.crop_size),
        torch.randn(2, c.n_points, 3),
        torch.randint(0, 64, (2, c.n_points)),
        torch.tensor([0, 5]),
    )
    torch.testing.assert_close(pose2(*args).quats, pose(*args).quats)
    x = torch.randn(1, 3, 64, 64)
    torch.testing.assert_close(seg2(x), seg(x))
    assert seg_meta["obj_ids"] == [o.obj_id for o in objects]


def test_export_drops_the_optimizer_and_keeps_the_rest(tmp_path):
    from model.inference.checkpoint import export_checkpoint_dir

    objects = load_object_set(DEMO)
    pose = build_pose_net("lite", n_objects=len(objects))
    opt = torch.optim.Adam(pose.parameters())
    pose(
        torch.randn(2, 3, pose.cfg.crop_size, pose.cfg.crop_size),
        torch.randn(2, pose.cfg.n_points, 3),
        torch.zeros(2, pose.cfg.n_points, dtype=torch.int64),
        torch.tensor([0, 1]),
    )[0].sum().backward()
    opt.step()
    src = tmp_path / "src"
    save_pose_checkpoint(
        src / "pose.pt",
        pose,
        object_meta(objects),
        {"epoch": 4, "history": [{"epoch": 4}], "optimizer": opt.state_dict()},
    )
    save_seg_checkpoint(
        src / "seg.pt",
        build_seg_net("lite", n_classes=len(objects) + 1),
        [o.obj_id for o in objects],
        {"epoch": 2, "optimizer": {"state": {}}},
    )
    sizes = export_checkpoint_dir(src, tmp_path / "dst")
    assert set(sizes) == {"pose.pt", "seg.pt"} and sizes["pose.pt"] < (src / "pose.pt").stat().st_size
    pose2, meta, _, seg_meta = load_checkpoint_dir(tmp_path / "dst")
    assert "optimizer" not in meta["train"] and meta["train"]["history"] == [{"epoch": 4}]
    assert "optimizer" not in seg_meta["train"] and seg_meta["train"]["epoch"] == 2
    for k, v in pose.state_dict().items():
        assert torch.equal(pose2.state_dict()[k], v)
    with pytest.raises(CheckpointError, match=r"has no pose\.pt"):
        export_checkpoint_dir(tmp_path / "empty", tmp_path / "x")


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))  # would create the marker file when unpickled


def test_a_checkpoint_with_code_in_it_is_refused_without_running_it(tmp_path):
    marker = tmp_path / "pwned"
    torch.save({"format": "rgbd_pose/pose-net@1", "payload": _Exploit(str(marker))}, tmp_path / "pose.pt")
    with pytest.raises(CheckpointError, match="safe"):
        load_pose_checkpoint(tmp_path / "pose.pt")
    assert not marker.exists()
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="expected format"):
        load_pose_checkpoint(tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_pose_checkpoint(tmp_path / "missing.pt")


def test_paper_lr_schedule():
    assert paper_lr_decay(1e-4, 0, 0.02) == (1e-4, 0)
    assert paper_lr_decay(1e-4, 0, 0.015) == pytest.approx((0.6e-4, 1))
    assert paper_lr_decay(1e-4, 0, 0.012) == pytest.approx((0.3e-4, 2))
    assert paper_lr_decay(0.6e-4, 1, 0.014) == pytest.approx((0.6e-4, 1))
    assert paper_lr_decay(0.3e-4, 2, 0.001) == pytest.approx((0.3e-4, 2))


def test_lr_drop_is_set_by_the_epoch_so_a_resumed_run_enters_it():
    from model.offline.train import TrainPoseConfig, TrainSegConfig, dropped_lr, seg_lr

    pose = TrainPoseConfig(lr_drop_epoch=20, lr_drop_factor=0.3)  # on top of the paper schedule's rate
    assert dropped_lr(9e-5, pose, 19) == 9e-5 and dropped_lr(9e-5, pose, 20) == pytest.approx(2.7e-5)

    assert [seg_lr(TrainSegConfig(lr=1e-3), e) for e in (0, 30)] == [1e-3, 1e-3]  # 0 = never
    cfg = TrainSegConfig(lr=1e-3, lr_drop_epoch=27, lr_drop_factor=0.1)
    assert seg_lr(cfg, 26) == 1e-3 and seg_lr(cfg, 27) == pytest.approx(1e-4) and seg_lr(cfg, 40) == pytest.approx(1e-4)


@pytest.mark.slow
def test_train_resume_and_evaluate(tiny_data, tmp_path):
    out = tmp_path / "ckpt"
    cfg = TrainPoseConfig(epochs=1, batch_size=2, max_steps_per_epoch=2, val_fraction=0.5, lr=1e-3)
    first = train_pose(tiny_data, DEMO, out, cfg, progress=False)
    assert first["history"][-1]["epoch"] == 1 and (out / "pose.pt").is_file()
    _, meta = load_pose_checkpoint(out / "pose.pt")
    assert meta["train"]["step"] == 2 and "optimizer" in meta["train"]
    # resumed into a fine-tuning phase (docs/training.md): the step drop applies from epoch 1
    again = train_pose(
        tiny_data, DEMO, out, replace(cfg, epochs=2, lr_drop_epoch=1, lr_drop_factor=0.3), resume=True, progress=False
    )
    assert [h["epoch"] for h in again["history"]] == [1, 2]
    _, meta = load_pose_checkpoint(out / "pose.pt")
    assert meta["train"]["step"] == 4, "resume continues the step count"
    assert meta["train"]["lr"] == pytest.approx(1e-3), "the schedule's own rate is kept apart from the drop"
    rows = list(csv.DictReader(open(out / "train_pose_log.csv")))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4] and all(float(r["total"]) == float(r["total"]) for r in rows)
    assert [float(r["lr"]) for r in rows] == pytest.approx([1e-3, 1e-3, 3e-4, 3e-4])
    seg = train_seg(tiny_data, DEMO, out, TrainSegConfig(epochs=1, batch_size=2, max_steps_per_epoch=1), progress=False)
    assert seg["history"][0]["loss"] > 0 and (out / "seg.pt").is_file()

    from model.offline.evaluate import evaluate

    for gt_masks in (True, False):
        ev = tmp_path / f"eval_{gt_masks}"
        m = evaluate(out, tiny_data, "train", ev, gt_masks=gt_masks, progress=False)
        assert m["instances"] > 0 and set(m["mean"]) >= {"add_s_accuracy_0.1d", "adds_auc", "add_s_auc"}
        assert json.loads((ev / "metrics.json").read_text())["masks"].startswith("ground" if gt_masks else "pred")
        assert (ev / "accuracy_curves.png").stat().st_size > 1000 and "| **mean** |" in (ev / "metrics.md").read_text()
        results = load_bop_results(ev / "results.csv")
        assert all(r.obj_id in {o.obj_id for o in load_object_set(DEMO)} for r in results)
        if gt_masks:
            assert len(results) == m["instances"], "with GT masks every instance gets an estimate"
            assert m["mask_quality"] is None
        else:  # every scored instance, by its best proposal
            assert m["mask_quality"]["all"]["instances"] == m["instances"]
            assert "Proposal masks" in (ev / "metrics.md").read_text()
    # a SegNet that also sees the depth's normals: trained, saved, loaded and run by evaluate alike
    train_seg(
        tiny_data,
        DEMO,
        out,
        TrainSegConfig(epochs=1, batch_size=2, max_steps_per_epoch=1, depth_input="normals"),
        progress=False,
    )
    seg_net, _ = load_seg_checkpoint(out / "seg.pt")
    assert seg_net.cfg.depth_input == "normals" and seg_net.enc[0][0].in_channels == 6
    m = evaluate(out, tiny_data, "train", tmp_path / "eval_normals", progress=False)
    assert m["instances"] > 0
    # fine-tuned (--init) into a focal-normalised SegNet with smoothed normals: the weights start from the
    # checkpoint's, the config is the new one, and inference scales each image by its own focal length
    before, _ = load_seg_checkpoint(out / "seg.pt")
    tuned = tmp_path / "tuned"
    train_seg(
        tiny_data,
        DEMO,
        tuned,
        TrainSegConfig(
            epochs=1,
            batch_size=2,
            max_steps_per_epoch=1,
            lr=1e-9,
            depth_input="normals",
            normal_window=3,
            input_focal=300.0,
        ),
        progress=False,
        init=out,
    )
    after, _ = load_seg_checkpoint(tuned / "seg.pt")
    assert after.cfg.normal_window == 3 and after.cfg.input_focal == 300.0
    w0, w1 = before.enc[0][0].weight, after.enc[0][0].weight
    assert torch.allclose(w0, w1, atol=1e-5) and not torch.equal(w0, torch.zeros_like(w0))
    assert after.input_scale_for(np.diag([600.0, 600.0, 1.0])) == pytest.approx(0.5)
    (tuned / "pose.pt").write_bytes((out / "pose.pt").read_bytes())
    m = evaluate(tuned, tiny_data, "train", tmp_path / "eval_tuned", progress=False)
    assert m["instances"] > 0
    with pytest.raises(ValueError, match="does not match"):
        train_seg(
            tiny_data,
            DEMO,
            tmp_path / "bad",
            TrainSegConfig(epochs=1, batch_size=2, max_steps_per_epoch=1, net="paper", depth_input="normals"),
            progress=False,
            init=out,
        )


def test_focal_normalised_seg_frames_are_scaled_crops_with_ignored_padding(tiny_data):
    from model.offline.train import SegFrames

    obj_ids = [o.obj_id for o in load_object_set(DEMO)]
    plain = SegFrames(tiny_data, "train", obj_ids, augment=False, depth_input="normals")
    x0, y0 = plain[0]
    K = plain.ds.frame(*plain.frames[0]).K
    big = SegFrames(
        tiny_data,
        "train",
        obj_ids,
        augment=False,
        depth_input="normals",
        input_focal=float(K[0, 0]) * 2,
        crop_size=(64, 48),
    )
    x, y = big[0]
    assert x.shape == (6, 48, 64) and y.shape == (48, 64) and (y >= 0).all()  # a crop of the 2x image
    small = SegFrames(
        tiny_data,
        "train",
        obj_ids,
        augment=False,
        depth_input="normals",
        input_focal=float(K[0, 0]) * 0.25,
        crop_size=(x0.shape[2], x0.shape[1]),
    )
    x, y = small[0]
    h, w = round(y0.shape[0] * 0.25), round(y0.shape[1] * 0.25)
    assert (y[:h, :w] >= 0).all() and (y[h:, :] == -100).all() and (y[:, w:] == -100).all()
    assert not x[:, h:, :].any()
    # the labels keep their classes under scaling
    assert set(y[:h, :w].unique().tolist()) <= set(y0.unique().tolist())


def test_ablation_trains_and_scores_each_variant_alike(tiny_data, tmp_path):
    from model.offline.ablation import VARIANTS, _slug, markdown, run_ablation

    base = TrainPoseConfig(epochs=1, max_steps_per_epoch=2, batch_size=2, n_model_points=50)
    names = ["12 anchors", "regression (ShapeMatch, no anchors)"]
    rows = run_ablation(
        tiny_data, DEMO, tmp_path, base, tiny_data, test_split="train", variants=names, device="cpu", progress=False
    )
    assert [r["variant"] for r in rows] == names
    assert rows[0]["n_anchors"] == 12 and rows[1]["rotation"] == "regression"
    for r in rows:
        assert r["test_instances"] > 0 and r["epochs"] == 1 and r["max_steps_per_epoch"] == 2
        # the fixture (seed 21) holds symmetric and asymmetric instances: no accuracy is None
        for key in ("add_s_accuracy_symmetric", "add_s_accuracy_asymmetric", "add_s_accuracy_mean"):
            assert r[key] is not None and 0.0 <= r[key] <= 1.0, (key, r[key])
    net, _ = load_pose_checkpoint(tmp_path / _slug(names[0]) / "pose.pt")
    assert net.cfg.n_anchors == 12  # each variant trained its own network
    assert (tmp_path / _slug(names[1]) / "eval" / "metrics.json").exists()
    saved = json.loads((tmp_path / "ablation.json").read_text())
    assert [r["variant"] for r in saved] == names
    md = markdown(rows)
    assert md.count("\n") == 2 + len(names) and "| 12 anchors |" in md
    assert (tmp_path / "ablation.md").read_text() == md
    with pytest.raises(ValueError, match="unknown ablation variants"):
        run_ablation(tiny_data, DEMO, tmp_path, base, tiny_data, variants=["99 anchors"])
    assert set(VARIANTS) >= set(names)


def test_the_object_set_symmetry_wins_over_the_datasets_models_info(tiny_data):
    from model.offline.dataset import PoseSamples

    objects = load_object_set(DEMO)
    ids = [o.obj_id for o in objects]
    plain = PoseSamples(tiny_data, "train", ids, n_points=64, crop_size=32, n_model_points=50)
    assert plain.symmetry_overrides == []  # made from this object set: they agree
    flip = ids[0]
    declared = {o.obj_id: o.symmetric for o in objects} | {flip: not plain.symmetric[flip]}
    ds = PoseSamples(tiny_data, "train", ids, n_points=64, crop_size=32, n_model_points=50, symmetric=declared)
    assert ds.symmetry_overrides == [flip] and ds.symmetric[flip] == declared[flip]
    k = next(i for i, (s, im, j) in enumerate(ds.items) if ds.ds.gt(s, im)[j].obj_id == flip)
    assert bool(ds[k]["symmetric"]) == declared[flip]


def test_evaluate_mask_bands_poses_each_instance_from_its_true_mask_and_its_proposals(tiny_data, tmp_path):
    """In distribution the shipped checkpoint's pose stage is right from most true masks; every scored instance
    lands in one band, and the proposals do not beat the true masks by more than chance."""
    from rgbd_pose.cli import main

    out = tmp_path / "bands"
    args = ["evaluate", "--checkpoint", "checkpoints/demo", "--data", str(tiny_data), "--split", "train"]
    assert main([*args, "--out", str(out), "--mask-bands", "--max-frames", "2", "--min-visib-fract", "0.3"]) == 0
    b = json.loads((out / "mask_bands.json").read_text())
    rows = b["instances_per_row"]
    assert b["instances"] == len(rows) >= 4 and sum(x["instances"] for x in b["bands"]) == len(rows)
    assert b["right_from_true"] >= 0.6, b["right_from_true"]
    assert all(0.0 <= r["iou"] <= 1.0 and 0.0 <= r["depth_segment_iou"] <= 1.0 for r in rows)
    assert sum(r["proposal"] and not r["true"] for r in rows) <= max(1, len(rows) // 4)
    good = [r for r in rows if r["iou"] >= 0.8]
    assert good and sum(r["proposal"] for r in good) >= 0.5 * len(good)


class _LabelNet(torch.nn.Module):
    """A stand-in SegNet whose logits on the k-th frame it is run on put each pixel in ``labels[k]``'s class."""

    def __init__(self, labels: list, n_classes: int):
        super().__init__()
        self.cfg = build_seg_net("lite", n_classes, depth_input="none").cfg
        self.labels, self.n_classes, self.calls = labels, n_classes, 0
        self.unused = torch.nn.Parameter(torch.zeros(1))

    def frame_scale(self, K, shape, max_pixels):
        return 1.0

    def forward(self, x, scale=None):
        labels = torch.from_numpy(self.labels[self.calls])
        self.calls += 1
        return 10.0 * torch.nn.functional.one_hot(labels.long(), self.n_classes).permute(2, 0, 1)[None].float()


def test_segmentation_scores_count_instances_found_and_named_and_false_proposals(tiny_data):
    """The figure the fit keeps its best SegNet chunk by: the true labels find and name every instance with
    no false proposal; the same regions under another object's class name none and are all false; the
    shipped SegNet finds and names most instances of its own generator."""
    from model.offline.bop import BopDataset
    from model.offline.mask_quality import segmentation_scores
    from pose_node.install import resolve_checkpoint

    obj_ids = [o.obj_id for o in load_object_set(DEMO)]
    ds = BopDataset(tiny_data, "train")
    labels = []
    for scene_id, im_id in ds.frames():
        gts = ds.gt(scene_id, im_id)
        lab = np.zeros(ds.mask(scene_id, im_id, 0).shape, np.int64)
        for k, g in enumerate(gts):
            lab[ds.mask(scene_id, im_id, k, visible=True)] = obj_ids.index(g.obj_id) + 1
        labels.append(lab)
    n = len(obj_ids) + 1
    right = segmentation_scores(_LabelNet(labels, n), tiny_data, "train", obj_ids)
    assert right["found_named"] == 1.0 and right["false_per_image"] == 0.0 and right["instances"] >= 4
    shifted = [np.where(lab > 0, lab % (n - 1) + 1, 0) for lab in labels]  # every class to the next one
    wrong = segmentation_scores(_LabelNet(shifted, n), tiny_data, "train", obj_ids)
    assert wrong["found_named"] == 0.0 and wrong["false_per_image"] >= 2.0
    assert wrong["masks"]["iou_at_least_0.5"] >= 0.9  # the regions are as good: only the naming is wrong
    shipped, _ = load_seg_checkpoint(resolve_checkpoint(None) / "seg.pt")
    assert segmentation_scores(shipped, tiny_data, "train", obj_ids)["found_named"] >= 0.6


def test_evaluate_scores_a_sequence_in_track_mode(tmp_path):
    """--param mode=track: each scene streamed as pose_node's FrameSequence sees it (detected, then followed);
    the frames' spacing (``frame_rate_hz``) sets when redetect_period_s has passed."""
    from dataclasses import replace as dc_replace

    from model.offline.evaluate import evaluate
    from pose_node.install import resolve_checkpoint
    from pose_node.params import default_params, sequence_settings

    data = tmp_path / "seq"
    cfg = dc_replace(SynthConfig(), trajectory="orbit", objects_per_scene=(3, 3), distractors=(0, 0))
    generate(DEMO, data, scenes=1, images_per_scene=4, seed=31, workers=1, cfg=cfg, progress=False)
    get = default_params({"mode": "track", "min_confidence": 0.0})
    track = evaluate(
        resolve_checkpoint(), data, "train", tmp_path / "track", progress=False, sequence=sequence_settings(get)
    )
    assert track["mode"] == "track" and track["tracked_frames"] == 3  # frame 0 detected, 1-3 followed
    assert track["instances"] > 0 and track["mean"]["add_s_accuracy_0.1d"] > 0.3
    assert "mode track: 3 tracked" in (tmp_path / "track" / "metrics.md").read_text()
    # at 10 Hz with a 0.15 s period: frame 0 detected, 1 and 2 followed (the period counts from frame 1, the
    # first after the detection), 3 detected again, 0.2 s after frame 1; at 30 Hz all three are followed. The
    # still gate off (redetect_still_period_s as short): the orbit moves the camera less in 0.2 s than it asks
    params = {"mode": "track", "min_confidence": 0.0, "redetect_period_s": 0.15, "redetect_still_period_s": 0.15}
    often = sequence_settings(default_params(params))
    again = evaluate(
        resolve_checkpoint(), data, "train", tmp_path / "again", progress=False, sequence=often, frame_rate_hz=10.0
    )
    assert again["tracked_frames"] == 2
    detect = evaluate(resolve_checkpoint(), data, "train", tmp_path / "detect", progress=False)
    assert detect["mode"] == "detect" and detect["tracked_frames"] == 0
