"""Training samples from a synthetic BOP dataset, and the ground-truth-free inference path."""

from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from model import build_pose_net
from model.inference.config import PipelineConfig
from model.inference.crops import crop_square, mask_box
from model.inference.objects import load_object_set
from model.inference.pipeline import PosePipeline
from model.inference.segnet import Instance, SegNetConfig
from model.offline.bop import BopDataset
from model.offline.dataset import Augment, PoseSamples, make_loader
from model.offline.synth import SynthConfig, generate
from rgbd_pose.resources import config_file

DEMO = config_file("objects/demo.yaml")
OBJ_IDS = [o.obj_id for o in load_object_set(DEMO)]


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth_samples")
    cfg = replace(SynthConfig(), objects_per_scene=(4, 5), distractors=(1, 2))
    generate(DEMO, root, scenes=2, images_per_scene=2, seed=11, workers=2, cfg=cfg, progress=False)
    return root


@pytest.mark.slow
def test_samples_are_consistent_with_the_ground_truth(synth_root):
    ds = PoseSamples(synth_root, "train", OBJ_IDS, n_points=128, crop_size=64, n_model_points=2000)
    assert len(ds) >= 8
    for i in range(len(ds)):
        s = ds[i]
        assert s["rgb"].shape == (3, 64, 64) and s["points"].shape == (128, 3) and s["choose"].max() < 64 * 64
        # the back-projected cloud lies on the GT-posed model surface
        posed = s["model_points"] @ s["R_gt"].T + s["t_gt"]
        dist, _ = cKDTree(posed.numpy()).query(s["points"].numpy())
        assert np.median(dist) < 0.004, f"item {i}: median distance {np.median(dist) * 1000:.1f} mm"
        # unit vectors point from each point to the centre
        torch.testing.assert_close(s["target_dirs"].norm(dim=-1), torch.ones(128))
        cos = (torch.nn.functional.normalize(s["t_gt"] - s["points"], dim=-1) * s["target_dirs"]).sum(-1)
        assert (cos > 0.9999).all()
        assert s["diameter"] > 0.02 and s["obj_id"].item() == OBJ_IDS[s["obj_idx"].item()]


@pytest.mark.slow
def test_augmentation_keeps_geometry_consistent_and_is_reproducible(synth_root):
    aug = Augment(occlusion=0.5, background_swap=0.5)
    ds = PoseSamples(synth_root, "train", OBJ_IDS, n_points=128, crop_size=64, augment=aug, seed=3)
    plain = PoseSamples(synth_root, "train", OBJ_IDS, n_points=128, crop_size=64)
    a, b = ds[0], ds[0]
    assert all(torch.equal(a[k], b[k]) for k in a), "same seed, epoch and index: same sample"
    ds.set_epoch(1)
    c = ds[0]
    assert not torch.equal(a["rgb"], c["rgb"])
    assert not torch.equal(a["rgb"], plain[0]["rgb"])
    shift = a["t_gt"] - plain[0]["t_gt"]
    assert 0 < shift.abs().max() <= 0.01 + 1e-6
    for aug_item in (a, c):  # the shifted cloud lies on the model posed at the shifted centre
        posed = aug_item["model_points"] @ aug_item["R_gt"].T + aug_item["t_gt"]
        dist, _ = cKDTree(posed.numpy()).query(aug_item["points"].numpy())
        assert np.median(dist) < 0.006, f"median {np.median(dist) * 1000:.1f} mm"
        # seed 3 shifts the centre by 4.6 mm (epoch 0) and 13.3 mm (epoch 1): both far enough that the model
        # left at the unshifted centre fits the cloud worse
        moved = (aug_item["t_gt"] - plain[0]["t_gt"]).norm()
        assert moved > 0.004, f"the fixture's shift is only {moved * 1000:.1f} mm"
        unshifted = aug_item["model_points"] @ aug_item["R_gt"].T + plain[0]["t_gt"]
        assert np.median(cKDTree(unshifted.numpy()).query(aug_item["points"].numpy())[0]) > np.median(dist)
    cos = (torch.nn.functional.normalize(a["t_gt"] - a["points"], dim=-1) * a["target_dirs"]).sum(-1)
    assert (cos > 0.9999).all(), "targets follow the shifted cloud and centre"


@pytest.mark.slow
def test_loader_batches_instances_of_different_sizes(synth_root):
    ds = PoseSamples(synth_root, "train", OBJ_IDS, n_points=64, crop_size=64)
    boxes = {ds.ds.gt_info(s, i)[k]["bbox_visib"][2] for s, i, k in ds.items}
    assert len(boxes) > 1, "the fixture should hold instances of several sizes"
    batch = next(iter(make_loader(ds, batch_size=4, shuffle=True)))
    assert batch["rgb"].shape == (4, 3, 64, 64) and batch["points"].shape == (4, 64, 3)
    assert batch["model_points"].shape == (4, 500, 3)


def test_an_instance_without_depth_pixels_gives_its_place_to_the_next(synth_root):
    """The ground-truth info can count pixels that the stored depth lacks: such an item gives the next usable
    one instead of stopping the training run (an empty mask raised in make_pose_input)."""
    ds = PoseSamples(synth_root, "train", OBJ_IDS, n_points=64, crop_size=64)
    scene_id, im_id, k = ds.items[0]
    frame = ds.ds.frame(scene_id, im_id)
    hole = ds.ds.mask(scene_id, im_id, k, visible=True)
    ds._frame_cache[(scene_id, im_id)] = replace(frame, depth_m=np.where(hole, 0.0, frame.depth_m))
    first, nxt = ds[0], ds[1]
    assert first["obj_id"] == nxt["obj_id"] and torch.equal(first["t_gt"], nxt["t_gt"])


class FixedSegmenter(torch.nn.Module):
    """A stand-in segmentation network that returns logits for given label images."""

    def __init__(self, labels: np.ndarray, n_classes: int):
        super().__init__()
        self.labels = torch.from_numpy(labels)
        self.n_classes = n_classes
        self.cfg = SegNetConfig(n_classes=n_classes)  # an RGB-only network, as far as the pipeline can tell

    def frame_scale(self, K, shape, max_pixels):
        return 1.0

    def forward(self, x, scale=None):
        logits = torch.nn.functional.one_hot(self.labels.long(), self.n_classes).permute(2, 0, 1).float() * 10
        return logits[None].expand(x.shape[0], -1, -1, -1)


@pytest.mark.slow
def test_inference_never_touches_ground_truth(synth_root, monkeypatch):
    """Evaluation-style loop with every GT accessor rigged to fail; crops follow the predicted masks."""
    ds = BopDataset(synth_root, "train")
    scene_id, im_id = ds.frames()[0]
    gts = ds.gt(scene_id, im_id)
    labels = np.zeros((480, 640), np.int64)
    true_masks = []
    for k, g in enumerate(gts):  # the stand-in segmenter's answer, shifted 6 px right of the truth
        true_masks.append(ds.mask(scene_id, im_id, k))
        m = np.roll(true_masks[-1], 6, axis=1)
        labels[m] = OBJ_IDS.index(g.obj_id) + 1

    def forbidden(*a, **k):
        raise AssertionError("ground truth reached the inference path")

    ds.gt = ds.gt_info = ds.mask = forbidden
    gt_masks = dict(enumerate(true_masks))
    net = build_pose_net("lite", n_objects=len(OBJ_IDS))
    pipe = PosePipeline(FixedSegmenter(labels, len(OBJ_IDS) + 1), net, OBJ_IDS, PipelineConfig.paper())
    frame = ds.frame(scene_id, im_id)
    import model.inference.crops as crops_module

    used_masks = []
    real = crops_module.make_pose_input

    def recording(rgb, depth, K, mask, **kw):
        used_masks.append(mask.copy())
        return real(rgb, depth, K, mask, **kw)

    monkeypatch.setattr(crops_module, "make_pose_input", recording)
    detections, skipped = pipe.estimate(frame.rgb, frame.depth_m, frame.K)
    assert used_masks, "no crop was built"
    predicted = [labels == c for c in np.unique(labels) if c > 0]
    for m in used_masks:  # every crop came from a predicted (shifted) mask, never a GT one
        assert any(np.array_equal(m, p) for p in predicted)
        assert not any(np.array_equal(m, g) for g in gt_masks.values())
    assert len(detections) + len(skipped) >= 3
    for d in detections:
        pred_mask = labels == d.class_idx + 1
        assert d.box == mask_box(pred_mask)
        assert np.isfinite(d.R_m2c).all() and np.isfinite(d.t_m2c).all()
    # the crop square is built from the predicted box, not the ground-truth one
    inp_box = crop_square(detections[0].box, 640, 480)
    assert inp_box == crop_square(mask_box(labels == detections[0].class_idx + 1), 640, 480)


def test_pipeline_skips_instances_without_depth_and_names_why():
    net = build_pose_net("lite", n_objects=1)
    pipe = PosePipeline(None, net, [5], PipelineConfig.paper())
    mask = np.zeros((48, 64), bool)
    mask[10:20, 10:20] = True
    inst = Instance(1, mask, (10, 10, 20, 20), 0.9, 100)
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    det, skipped = pipe.estimate(np.zeros((48, 64, 3), np.uint8), np.zeros((48, 64), np.float32), K, [inst])
    assert det == [] and len(skipped) == 1 and skipped[0].obj_id == 5
    assert "pixels with mask and valid depth" in skipped[0].reason
    unknown = Instance(3, mask, (10, 10, 20, 20), 0.9, 100)
    _, skipped = pipe.estimate(np.zeros((48, 64, 3), np.uint8), np.ones((48, 64), np.float32), K, [unknown])
    assert "not a known object" in skipped[0].reason
    with pytest.raises(ValueError, match="no segmentation network"):
        pipe.segment(np.zeros((48, 64, 3), np.uint8))


def test_pipeline_does_not_import_dataset_or_ground_truth_code():
    import ast
    from pathlib import Path

    import model.inference as inference

    files = sorted(Path(inference.__file__).parent.glob("*.py"))  # the pipeline and every stage module
    assert len(files) > 10
    for f in files:
        tree = ast.parse(f.read_text())
        imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        assert not {m for m in imported if m and m.split(".")[-1] in {"dataset", "bop", "evaluate", "synth"}}, f


def test_mask_noise_makes_each_kind_of_segmenter_error_on_valid_depth_only():
    import cv2

    from model.offline.dataset import _mask_error

    mask = np.zeros((120, 160), bool)
    mask[40:80, 60:100] = True
    neighbour = np.zeros_like(mask)
    neighbour[40:80, 100:108] = True  # touches the object on its right
    valid = np.ones_like(mask)
    valid[:, 110:] = False  # no depth there: never added, a mask pixel without depth gives no point
    errs = [_mask_error(mask, valid, np.random.default_rng(s), neighbours=lambda: [neighbour]) for s in range(120)]
    assert all(not (e & ~valid).any() and not np.array_equal(e, mask) for e in errs), "every call errs, on depth"
    grown = [e for e in errs if (e >= mask).all()]
    shrunk = [e for e in errs if (e <= mask).all()]
    assert len(grown) + len(shrunk) == len(errs), "an error adds pixels or takes them away, never both"
    band = cv2.dilate(mask.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (9, 9))).astype(bool)
    rims = [e for e in grown if not (e & ~band).any() and (e & band & ~mask).sum() > 0.5 * (band & ~mask).sum()]
    merged = [e for e in grown if (e & neighbour).sum() == neighbour.sum()]
    blobs = [e for e in grown if (e & ~band).any() and not (e & neighbour).all()]
    kept = [e.sum() / mask.sum() for e in shrunk]
    eroded = [k for k in kept if k > 0.6 and k < 0.96]
    cut = [e for e in shrunk if e.sum() < 0.81 * mask.sum()]
    assert min(kept) >= 0.25, "a shrunk mask keeps at least a quarter of the object"
    for name, kind in (("rim", rims), ("merge", merged), ("blob", blobs), ("erode", eroded), ("cut", cut)):
        assert len(kind) >= 8, (name, len(kind))
    # without neighbours there is nothing to merge with
    alone = [_mask_error(mask, valid, np.random.default_rng(s)) for s in range(60)]
    assert not any((e & neighbour).sum() == neighbour.sum() for e in alone)


@pytest.mark.slow
def test_mask_noise_reaches_the_training_samples(synth_root):
    still = dict(shift_m=0.0, point_noise_m=0.0)
    clean = PoseSamples(synth_root, "train", OBJ_IDS, n_points=128, crop_size=64, augment=Augment(**still))
    noisy = PoseSamples(
        synth_root, "train", OBJ_IDS, n_points=128, crop_size=64, augment=Augment(mask_noise=1.0, **still)
    )

    def foreign(ds, i):  # fraction of points off the object's posed surface: from outside the true mask
        s = ds[i]
        dist, _ = cKDTree((s["model_points"] @ s["R_gt"].T + s["t_gt"]).numpy()).query(s["points"].numpy())
        return float((dist > 0.006).mean())

    n = min(8, len(clean))
    off_clean, off_noisy = (np.mean([foreign(ds, i) for i in range(n)]) for ds in (clean, noisy))
    assert off_noisy > off_clean + 0.02, (off_clean, off_noisy)
