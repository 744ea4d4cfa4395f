"""The shipped checkpoint's accuracy under shift, end to end, as pose_node publishes it.

A split of the robustness suite's all-shifted kind (config/robustness_suite.yaml, ``test_all``: another camera
and image size, farther, the meshes' own materials, other distractors and floors, other light, structured-light
depth) is rendered at test time with a seed of its own, and the shipped checkpoint runs on it with the node's
defaults and publish thresholds.

The figures are deterministic on one machine but not across machines: torch picks its CPU kernels (ATen's
vectorised code, oneDNN, MKL) by the processor's instruction set, their last bits differ, and the pipeline's
discrete choices (a pixel's class, a RANSAC inlier, the kept anchor) turn some of those differences into other
poses (docs/robustness.md, "CI accuracy test"). So the split is large enough (~125 instances) that such a change
moves a figure by a few points, and the floors sit under the lowest of six seeds of the split by more than that.
Each run prints checksums of the rendered images and of the poses, so a difference between two machines shows
which stage it comes from.

``RGBD_POSE_ACCURACY_CHECKPOINT`` points the tests at another checkpoint directory: random weights fail both, the
SegNet from before the robustness work fails the end-to-end one, and the shipped checkpoint with its sigmas half
or twice as wide fails both on their coverage (docs/robustness.md).
"""

import csv
import hashlib
import os
from dataclasses import replace
from pathlib import Path

import pytest
from node_harness import demo_checkpoint

from model.inference.publish import read_chosen_thresholds
from model.offline.evaluate import evaluate
from model.offline.synth import generate
from pose_node.params import default_params, pipeline_config, publish_thresholds
from rgbd_pose.resources import config_file
from rgbd_pose.robustness import load_suite

SEED = 5950  # no split of the suite and no training set uses it (nor 5951-5955, the seeds the floors come from)
SCENES, IMAGES = 8, 3
MIN_VISIB = 0.3  # the suite's rule
# Measured with the shipped checkpoint and the node's defaults on this split's kind, seeds 5950-5955, 119-132
# instances each (docs/robustness.md, "CI accuracy test"): ADD(-S) pooled over instances 0.47-0.59 end to end,
# 0.90-0.96 with true masks, a gap of 0.36-0.46 between them; recall 0.50-0.65; 0.08-0.62 false detections per
# image; 65-90 poses published, 77-91% of them right. Other CPU kernels (ATen's default code, oneDNN's SSE4.1,
# MKL's compatible path, one thread) moved seed 5950's figures by at most 0.01 pooled, 0.08 false per image and 2
# published poses. The floors sit about 0.1 (some 12 instances, over 2 standard errors) under the lowest seed.
FLOOR_END_TO_END = 0.37
FLOOR_TRUE_MASKS = 0.80
FLOOR_RECALL = 0.40
CEILING_FALSE_PER_IMAGE = 1.2
FLOOR_PUBLISHED = 55
FLOOR_PUBLISHED_RIGHT = 0.65  # of the published poses, the fraction with ADD(-S) < 0.1 d
# what the first stage costs: true-mask pooled ADD(-S) minus end-to-end pooled ADD(-S), on the same split
CEILING_GAP_TO_TRUE_MASKS = 0.55
# the covariance (checkpoint's covariance.json): the fraction of the true detections' errors within 1 sigma, per
# axis. A Gaussian gives 68%. Measured over the six seeds, end to end: lateral 0.51-0.68, depth 0.61-0.73,
# rotation 0.65-0.77; with true masks: 0.73-0.79, 0.49-0.66, 0.59-0.70. On seed 5950, sigmas half as wide gave
# 0.32, 0.44, 0.45 and 0.54, 0.38, 0.47 (under every floor); twice as wide 0.85, 0.78, 0.79 and 0.89, 0.69, 0.81
# (over the ceilings of lateral end to end and of lateral and rotation with true masks). Depth proposals need a
# fit of their own and bands of their own (docs/robustness.md).
COVERAGE_BANDS = {
    "end to end": {"lateral": (0.42, 0.78), "depth": (0.54, 0.85), "rotation": (0.55, 0.87)},
    "true masks": {"lateral": (0.63, 0.88), "depth": (0.40, 0.76), "rotation": (0.50, 0.78)},
}


def checkpoint() -> Path:
    other = os.environ.get("RGBD_POSE_ACCURACY_CHECKPOINT")
    return Path(other) if other else demo_checkpoint()


def split_checksum(root: Path) -> str:
    """sha256 of every file the split's frames are read from (images, masks, cameras, ground truth)."""
    h = hashlib.sha256()
    for p in sorted((root / "ci_shifted").rglob("*")):
        if p.is_file():
            h.update(p.relative_to(root).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


def poses_checksum(out: Path) -> str:
    """sha256 of the poses evaluate wrote (results.csv without its time column)."""
    lines = (out / "results.csv").read_text().splitlines()
    return hashlib.sha256("\n".join(ln.rsplit(",", 1)[0] for ln in lines).encode()).hexdigest()[:16]


@pytest.fixture(scope="module")
def shifted(tmp_path_factory):
    root = tmp_path_factory.mktemp("shifted")
    cfg = replace(load_suite()["test_all"].synth, split="ci_shifted")
    generate(config_file("objects/demo.yaml"), root, SCENES, IMAGES, seed=SEED, workers=1, cfg=cfg, progress=False)
    print(f"shifted split: {SCENES} x {IMAGES} frames, seed {SEED}, checksum {split_checksum(root)}")
    return root


def _pooled(metrics) -> float:
    per = metrics["per_object"].values()
    return sum(v["add_s_accuracy_0.1d"] * v["instances"] for v in per) / sum(v["instances"] for v in per)


def _coverage_in_band(cov, run: str) -> None:
    for name, c in cov["components"].items():
        lo, hi = COVERAGE_BANDS[run][name]
        assert lo <= c["within_1sigma"] <= hi, (run, name, c)


@pytest.fixture(scope="module")
def end_to_end(shifted, tmp_path_factory):
    """The shipped checkpoint on the split as the node runs it: (metrics, output folder)."""
    out = tmp_path_factory.mktemp("e2e")
    get = default_params()
    m = evaluate(
        checkpoint(),
        shifted,
        "ci_shifted",
        out,
        progress=False,
        config=pipeline_config(get),
        min_visib_fract=MIN_VISIB,
        publish=publish_thresholds(get, read_chosen_thresholds(checkpoint())),  # the checkpoint's pair, as the node
    )
    return m, out


@pytest.fixture(scope="module")
def true_masks(shifted, tmp_path_factory):
    """The pose stage alone, on the true visible masks: (metrics, output folder)."""
    out = tmp_path_factory.mktemp("gt")
    m = evaluate(
        checkpoint(),
        shifted,
        "ci_shifted",
        out,
        gt_masks=True,
        progress=False,
        config=pipeline_config(default_params()),
        min_visib_fract=MIN_VISIB,
    )
    return m, out


def test_the_shipped_checkpoint_holds_under_shift_end_to_end(end_to_end):
    m, out = end_to_end
    assert m["instances"] >= 100
    fs = m["first_stage"]
    with open(out / "detections.csv") as fh:
        published = [r["pose_right"] == "1" for r in csv.DictReader(fh) if r["first_stage"] != "ignored"]
    right = sum(published) / max(len(published), 1)
    cov, masks = m["covariance"], m["mask_quality"]["all"]
    print(
        f"shifted split, end to end: poses checksum {poses_checksum(out)}; {m['instances']} instances, "
        f"pooled ADD(-S) {_pooled(m):.3f}, mean recall {fs['mean_recall']:.3f}, false/image "
        f"{fs['false_detections_per_image']:.2f}; {len(published)} poses published, {100 * right:.1f}% right; "
        f"proposal masks: best IoU >= 0.5 for {100 * masks['iou_at_least_0.5']:.1f}%, >= 0.8 for "
        f"{100 * masks['iou_at_least_0.8']:.1f}%, class right {100 * masks['class_right']:.1f}%; covariance {cov}"
    )
    assert _pooled(m) >= FLOOR_END_TO_END
    assert fs["mean_recall"] >= FLOOR_RECALL
    assert fs["false_detections_per_image"] <= CEILING_FALSE_PER_IMAGE
    assert len(published) >= FLOOR_PUBLISHED and right >= FLOOR_PUBLISHED_RIGHT
    assert cov is not None and cov["ellipsoid"]["samples"] >= 30
    _coverage_in_band(cov, "end to end")


def test_the_shipped_pose_stage_holds_under_shift(true_masks):
    m, out = true_masks
    cov = m["covariance"]
    print(
        f"shifted split, true masks: poses checksum {poses_checksum(out)}; pooled ADD(-S) "
        f"{_pooled(m):.3f}; covariance {cov}"
    )
    assert _pooled(m) >= FLOOR_TRUE_MASKS
    assert cov is not None and all(c["samples"] >= 100 for c in cov["components"].values())
    _coverage_in_band(cov, "true masks")  # every instance: most of them shifted, some hard


def test_end_to_end_stays_within_its_gap_to_the_true_masks(end_to_end, true_masks):
    """What the first stage costs: the pose stage on the true masks against the whole pipeline."""
    gap = _pooled(true_masks[0]) - _pooled(end_to_end[0])
    print(f"shifted split: true masks - end to end = {gap:.3f} pooled ADD(-S)")
    assert gap <= CEILING_GAP_TO_TRUE_MASKS
