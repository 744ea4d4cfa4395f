"""The shipped checkpoint's accuracy under shift, end to end, as pose_node publishes it.

A small split of the robustness suite's all-shifted kind (config/robustness_suite.yaml,
``test_all``: another camera and image size, farther, the meshes' own materials, other
distractors and floors, other light, structured-light depth) is rendered at test time with
a fixed seed of its own, and the shipped checkpoint runs on it with the node's defaults
and publish thresholds. The floors sit under the measured values (docs/robustness.md)
with a margin for run-to-run and machine noise; random weights score near zero on each.
"""

import csv
from dataclasses import replace

import pytest
from node_harness import demo_checkpoint

from model.offline.evaluate import evaluate
from model.offline.synth import generate
from pose_node.params import default_params, pipeline_config, publish_thresholds
from rgbd_pose.resources import config_file
from rgbd_pose.robustness import load_suite

SEED = 5950  # no split of the suite and no training set uses it
SCENES, IMAGES = 3, 3
MIN_VISIB = 0.3  # the suite's rule
# Measured with the shipped checkpoint and the node's defaults on this split (52 instances; docs/robustness.md,
# "CI accuracy test"): ADD(-S) pooled over instances 0.42 end to end, 0.885 with true masks; recall 0.48;
# 0.67 false detections per image; 31 poses published, 71% of them right. One instance is ~2 points, so
# the floors leave ~6 instances (poses) of noise. The SegNet before the robustness work scored 0.06 / 0.035
# here: it fails both first-stage floors.
FLOOR_END_TO_END = 0.30
FLOOR_TRUE_MASKS = 0.75
FLOOR_RECALL = 0.33
CEILING_FALSE_PER_IMAGE = 1.5
FLOOR_PUBLISHED_RIGHT = 0.5  # of the published poses, the fraction with ADD(-S) < 0.1 d
# the covariance (checkpoint's covariance.json): the fraction of the true detections' errors within 1 sigma per
# axis. A Gaussian gives 68%; on held-out splits of the calibration generator it is 68-73%, and 47-70% under
# shift (docs/robustness.md). The band allows for ~25 detections here; random weights publish too few.
COVERAGE_BAND = (0.35, 0.95)


@pytest.fixture(scope="module")
def shifted(tmp_path_factory):
    root = tmp_path_factory.mktemp("shifted")
    cfg = replace(load_suite()["test_all"].synth, split="ci_shifted")
    generate(config_file("objects/demo.yaml"), root, SCENES, IMAGES, seed=SEED, workers=1, cfg=cfg, progress=False)
    return root


def _pooled(metrics) -> float:
    per = metrics["per_object"].values()
    return sum(v["add_s_accuracy_0.1d"] * v["instances"] for v in per) / sum(v["instances"] for v in per)


def test_the_shipped_checkpoint_holds_under_shift_end_to_end(shifted, tmp_path):
    get = default_params()
    m = evaluate(
        demo_checkpoint(),
        shifted,
        "ci_shifted",
        tmp_path / "e2e",
        progress=False,
        config=pipeline_config(get),
        min_visib_fract=MIN_VISIB,
        publish=publish_thresholds(get),
    )
    assert m["instances"] >= 25
    fs = m["first_stage"]
    print(
        f"shifted split: mean ADD(-S) {m['mean']['add_s_accuracy_0.1d']:.3f}, pooled {_pooled(m):.3f}, "
        f"mean recall {fs['mean_recall']:.3f}, false/image {fs['false_detections_per_image']:.2f}"
    )
    with open(tmp_path / "e2e" / "detections.csv") as fh:
        published = [r["pose_right"] == "1" for r in csv.DictReader(fh) if r["first_stage"] != "ignored"]
    right = sum(published) / max(len(published), 1)
    print(f"shifted split: {len(published)} poses published, {100 * right:.1f}% right (ADD(-S) < 0.1 d)")
    assert _pooled(m) >= FLOOR_END_TO_END
    assert fs["mean_recall"] >= FLOOR_RECALL
    assert fs["false_detections_per_image"] <= CEILING_FALSE_PER_IMAGE
    assert len(published) >= 10 and right >= FLOOR_PUBLISHED_RIGHT
    cov = m["covariance"]
    print(f"shifted split: covariance {cov}")
    assert cov["ellipsoid"]["samples"] >= 10
    for name, c in cov["components"].items():
        assert COVERAGE_BAND[0] <= c["within_1sigma"] <= COVERAGE_BAND[1], name


def test_the_shipped_pose_stage_holds_under_shift(shifted, tmp_path):
    m = evaluate(
        demo_checkpoint(),
        shifted,
        "ci_shifted",
        tmp_path / "gt",
        gt_masks=True,
        progress=False,
        config=pipeline_config(default_params()),
        min_visib_fract=MIN_VISIB,
    )
    print(f"shifted split, true masks: pooled ADD(-S) {_pooled(m):.3f}; covariance {m['covariance']}")
    assert _pooled(m) >= FLOOR_TRUE_MASKS
    for name, c in m["covariance"]["components"].items():  # every instance: most of them shifted, some hard
        assert c["samples"] >= 25 and COVERAGE_BAND[0] <= c["within_1sigma"] <= COVERAGE_BAND[1], name
