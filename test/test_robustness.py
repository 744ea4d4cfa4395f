"""The robustness suite: the generator's shift options, the suite file, the first-stage report, symmetries."""

import json
import math
from dataclasses import replace
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

from model.inference.objects import ObjectSetError, load_object_set
from model.inference.refine import symmetric_twins, symmetry_tensors
from model.inference.segnet import Instance
from model.offline.bop import BopDataset, load_models_info
from model.offline.mask_quality import score_masks, summarise_masks
from model.offline.scoring import match_detections, summarise_first_stage
from model.offline.sensor import _structured_light, _time_of_flight, scene_camera_K
from model.offline.synth import generate
from model.offline.synth_config import APPEARANCES, DISTRACTOR_SETS, FLOORS, MIXED, SynthConfig, synth_config
from rgbd_pose.resources import config_file
from rgbd_pose.robustness import load_suite, select

DEMO = config_file("objects/demo.yaml")
SMALL = dict(width=160, height=120, cx=79.5, cy=59.5, fx=150.0, fy=150.0, objects_per_scene=(2, 3), distractors=(1, 2))


# ---- the generator's options ----
def test_synth_config_from_plain_values_and_errors_name_the_field():
    cfg = synth_config(focal=[400, 450], appearance="material", split="x")
    assert cfg.focal == (400, 450) and cfg.appearance == "material"
    with pytest.raises(ValueError, match="unknown SynthConfig fields"):
        synth_config(focla=[1, 2])
    with pytest.raises(ValueError, match="appearance must be one of"):
        SynthConfig(appearance="shiny")
    with pytest.raises(ValueError, match="depth_model must be one of"):
        SynthConfig(depth_model="lidar")


def test_scene_intrinsics_are_drawn_from_the_configured_ranges():
    cfg = SynthConfig(focal=(400.0, 450.0), principal_offset=30.0)
    Ks = [scene_camera_K(cfg, np.random.default_rng(s)) for s in range(50)]
    f = np.array([K[0, 0] for K in Ks])
    assert ((f >= 400) & (f <= 450)).all() and f.std() > 5
    assert all(K[0, 0] == K[1, 1] for K in Ks)
    off = np.array([K[:2, 2] - [cfg.cx, cfg.cy] for K in Ks])
    assert (np.abs(off) <= 30).all() and np.abs(off).max() > 20
    np.testing.assert_array_equal(scene_camera_K(SynthConfig(), np.random.default_rng(0)), SynthConfig().K)


def _plane_with_a_box(fx=600.0):
    depth = np.full((120, 160), 1.0, np.float32)
    depth[40:80, 60:100] = 0.6  # a box 40 cm in front of a wall
    return depth


def test_structured_light_quantises_disparity_and_loses_the_projector_shadow():
    depth = _plane_with_a_box()
    out = _structured_light(depth, np.random.default_rng(0), fx=600.0, k=1.0)
    disp = 600.0 * 0.05 / out[out > 0]
    np.testing.assert_allclose(disp * 8, np.round(disp * 8), atol=1e-3)  # 1/8 px steps
    # the wall left of the box is hidden from the projector (to the right) over the disparity jump, 50 - 30 px
    assert (out[45:75, 42:59] == 0).mean() > 0.95
    assert (out[45:75, 10:38] > 0).mean() > 0.95 and (out[45:75, 65:95] > 0).mean() > 0.95
    assert (out[45:75, 101:150] > 0).mean() > 0.95
    wall = out[10:30, 10:150]
    assert 0.0005 < np.abs(wall[wall > 0] - 1.0).mean() < 0.01  # ~2 mm at 1 m


def test_time_of_flight_mixes_edge_pixels_and_drops_black_surfaces():
    depth = _plane_with_a_box()
    rgb = np.full((120, 160, 3), 200, np.uint8)
    rgb[:, :20] = 0  # a black strip returns no light
    out = _time_of_flight(depth, np.random.default_rng(0), rgb, k=1.0)
    assert (out[:, :20] == 0).all()
    band = out[42:78, 57:63]  # across the box's left edge
    assert ((band > 0.62) & (band < 0.98)).sum() > 10  # flying pixels between the two surfaces
    far = out[10:30, 30:150]
    assert 0.001 < np.abs(far - 1.0).mean() < 0.01


@pytest.fixture(scope="module")
def kinds(tmp_path_factory):
    """One small scene of each appearance, distractor set and floor (and every depth model)."""
    root = tmp_path_factory.mktemp("synth_kinds")
    splits = {}
    for name, kw in (
        [(f"app_{a}", {"appearance": a}) for a in (*APPEARANCES, "mixed")]
        + [(f"dis_{d}", {"distractor_set": d, "distractors": (3, 3)}) for d in DISTRACTOR_SETS]
        + [(f"floor_{f}", {"floor": f}) for f in FLOORS]
        + [("depth_mixed", {"depth_model": "mixed", "depth_holes": 0.01})]
    ):
        generate(DEMO, root, 1, 1, seed=11, workers=1, cfg=SynthConfig(split=name, **{**SMALL, **kw}), progress=False)
        splits[name] = root
    return root


def _rgb(root, split):
    return cv2.imread(str(root / split / "000000" / "rgb" / "000000.png"))[..., ::-1]


def test_every_kind_renders_a_scene_with_its_ground_truth(kinds):
    splits = sorted(p.name for p in kinds.iterdir() if p.is_dir() and p.name != "models")
    assert splits == sorted(
        [
            *(f"app_{a}" for a in (*APPEARANCES, "mixed")),
            *(f"dis_{d}" for d in DISTRACTOR_SETS),
            *(f"floor_{f}" for f in FLOORS),
            "depth_mixed",
        ]
    )
    for split in splits:
        ds = BopDataset(kinds, split)
        frame = ds.frame(0, 0)
        assert frame.rgb.shape == (120, 160, 3) and (frame.depth_m > 0).mean() > 0.5, split
        assert len(ds.gt(0, 0)) >= 2, split
        assert json.loads((kinds / f"synth_stats_{split}.json").read_text())["config"]["split"] == split


def test_appearance_kinds_change_the_objects_and_only_them(kinds):
    """Same seed: the same scene geometry for the kinds that draw nothing from the original stream (all but
    "random"); the object pixels differ between them, the rest of the image does not."""
    ds = BopDataset(kinds, "app_material")
    objects = np.zeros((120, 160), bool)
    for k in range(len(ds.gt(0, 0))):
        objects |= ds.mask(0, 0, k, visible=True)
    base = _rgb(kinds, "app_material").astype(int)
    for kind in ("flat", "grey", "texture"):
        other = _rgb(kinds, f"app_{kind}").astype(int)
        assert np.abs(other - base)[objects].mean() > 5, kind
        assert np.abs(other - base)[~cv2.dilate(objects.astype(np.uint8), np.ones((5, 5))).astype(bool)].mean() < 2
    grey = _rgb(kinds, "app_grey").astype(int)[objects]
    flat = _rgb(kinds, "app_flat").astype(int)[objects]
    spread = lambda x: np.median(x.max(1) - x.min(1))  # noqa: E731  (grey: channels equal, up to the light)
    assert spread(grey) < 25 < spread(flat)


def test_floor_kinds_change_the_floor(kinds):
    a, b, c = (_rgb(kinds, f"floor_{f}").astype(int) for f in ("procedural", "flat", "images"))
    assert np.abs(a - b).mean() > 10 and np.abs(a - c).mean() > 10
    assert b[:20].std(axis=(0, 1)).max() < a[:20].std(axis=(0, 1)).max() + 1  # flat is flat(ter)


def test_mixed_draws_from_the_training_kinds_only():
    assert set(MIXED["distractor_set"]) == {"random_urdfs", "primitives"}  # "meshes" stays held out
    assert set(MIXED["floor"]) == {"procedural", "flat"}  # "images" stays held out


def test_the_default_config_renders_what_it_rendered_before_the_options(tmp_path):
    """The draws of the original generator keep their order: a default scene is pinned by a checksum of
    its ground truth (poses and camera), which any change in the draw order would move."""
    generate(DEMO, tmp_path, 1, 2, seed=3000, workers=1, cfg=SynthConfig(split="test20", **SMALL), progress=False)
    gt = json.loads((tmp_path / "test20" / "000000" / "scene_gt.json").read_text())
    cam = json.loads((tmp_path / "test20" / "000000" / "scene_camera.json").read_text())
    ids = [g["obj_id"] for g in gt["0"]]
    t = np.array([g["cam_t_m2c"] for g in gt["1"]])
    assert ids == PINNED_IDS
    np.testing.assert_allclose(t, PINNED_T, atol=0.05)  # mm; physics is deterministic on one build
    np.testing.assert_allclose(cam["0"]["cam_K"], [150.0, 0, 79.5, 0, 150.0, 59.5, 0, 0, 1])


# rendered with the generator as it was before the shift options existed (same seed, SMALL config)
PINNED_IDS = [2, 5]
PINNED_T = [[-46.732, -37.022, 523.556], [88.557, 28.408, 502.214]]


# ---- the suite file ----
def test_the_suite_has_a_held_out_split_per_axis_and_validation_splits_apart():
    suite = load_suite()
    tests = select(suite, role="test")
    vals = select(suite, role="val")
    names = {s.name for s in tests}
    assert {
        "test_camera",
        "test_distance",
        "test_appearance",
        "test_distractors",
        "test_floor",
        "test_lighting",
        "test_depth_structured_light",
        "test_depth_tof",
        "test_clutter",
        "test_all",
        "test20",
    } <= names
    assert {"val_all", "val20", "val_wide"} <= {s.name for s in vals}
    seeds = [s.seed for s in suite.values()]
    assert len(set(seeds)) == len(seeds)  # no two splits share scenes
    assert not set(seeds) & {0, 7000}  # nor with the training data (docs/training.md, docs/robustness.md)
    d = SynthConfig()
    for s in tests:
        if s.name != "test20":
            assert replace(s.synth, split=d.split) != d, f"{s.name} shifts nothing"
    by = {s.name: s.synth for s in tests}
    wide = suite["val_wide"].synth
    assert by["test_distance"].distance[0] >= wide.distance[1] > d.distance[1]  # beyond both training ranges
    assert by["test_camera"].focal[1] < wide.focal[0] and by["test_camera"].width != d.width
    assert by["test_distractors"].distractor_set not in MIXED["distractor_set"]
    assert by["test_floor"].floor not in MIXED["floor"]
    assert by["test_lighting"].ambient[1] < wide.ambient[0]
    calib = {s.name: s.synth for s in select(suite, role="calib")}
    assert set(calib) == {"calib_wide", "calib_default"} and not set(calib) & {s.name for s in select(suite)}
    assert calib["calib_default"] == replace(d, split="calib_default")  # the training generators' settings
    assert calib["calib_wide"] == replace(wide, split="calib_wide")
    with pytest.raises(ValueError, match="unknown suite split"):
        select(suite, ["test_nope"])


# ---- the first-stage report ----
OBJECTS = {i: SimpleNamespace(name=n) for i, n in ((1, "duck"), (2, "mug"), (3, "bunny"))}


def _det(obj_id, box):
    return SimpleNamespace(obj_id=obj_id, box=box)


def test_first_stage_counts_found_confused_missed_and_false_detections():
    gts = [SimpleNamespace(obj_id=o) for o in (1, 2, 3, 1)]
    boxes = [[0, 0, 10, 10], [20, 0, 10, 10], [40, 0, 10, 10], [60, 0, 10, 10]]  # x, y, w, h
    visib = [1.0, 1.0, 1.0, 0.05]  # the second duck is too hidden to score
    dets = [
        _det(1, (1, 0, 11, 10)),  # the duck, found
        _det(3, (20, 1, 30, 10)),  # the mug, named bunny: confusion
        _det(2, (80, 80, 90, 90)),  # nothing there: false
        _det(1, (60, 0, 70, 10)),
    ]  # the hidden duck: ignored
    fr = match_detections(dets, gts, boxes, OBJECTS, visib, 0.1)
    assert fr["gt"] == [(1, 1), (2, 3), (3, None)]
    assert sorted(fr["false"]) == [2, 3]
    assert fr["label"] == ["true", "false", "false", "ignored"]
    s = summarise_first_stage([fr, fr], OBJECTS)
    per = {v["name"]: v for v in s["per_object"].values()}
    assert per["duck"]["recall"] == 1.0 and per["duck"]["precision"] == 1.0
    assert per["mug"]["recall"] == 0.0 and per["mug"]["confused"] == 2 and s["confusions"]["mug"] == {"bunny": 2}
    assert per["bunny"]["missed"] == 2 and per["bunny"]["false_detections"] == 2
    assert s["false_detections_per_image"] == 2.0 and s["min_recall"] == 0.0


def test_first_stage_needs_the_box_overlap():
    gts = [SimpleNamespace(obj_id=1)]
    fr = match_detections([_det(1, (5, 5, 15, 15))], gts, [[0, 0, 10, 10]], OBJECTS)  # IoU 25 / 175
    assert fr["gt"] == [(1, None)] and fr["false"] == [1]


def _box_mask(x0, y0, x1, y1, shape=(40, 100)):
    m = np.zeros(shape, bool)
    m[y0:y1, x0:x1] = True
    return m


def _proposal(class_id, mask):
    ys, xs = np.nonzero(mask)
    return Instance(
        class_id, mask, (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1), 1.0, int(mask.sum())
    )


def test_mask_quality_scores_each_instance_by_its_best_proposal_whatever_its_class():
    gts = [SimpleNamespace(obj_id=o) for o in (1, 2, 3, 1)]
    true = [_box_mask(0, 0, 10, 10), _box_mask(20, 0, 40, 10), _box_mask(60, 0, 70, 10), _box_mask(80, 0, 90, 10)]
    visib = [1.0, 1.0, 1.0, 0.05]  # the second duck is too hidden to score
    obj_ids = [1, 2, 3]  # class_id k names obj_ids[k - 1]
    proposals = [
        _proposal(1, _box_mask(0, 0, 10, 10)),  # the duck, whole and named right
        _proposal(3, _box_mask(20, 0, 30, 10)),  # the left half of the mug, named bunny
        _proposal(2, _box_mask(30, 0, 40, 20)),  # the mug's right half and as much below it, named mug
        _proposal(1, _box_mask(80, 0, 90, 10)),  # the hidden duck: not scored
    ]  # the bunny: no proposal
    rs = score_masks(proposals, obj_ids, gts, true, OBJECTS, visib, 0.1)
    assert [r["obj_id"] for r in rs] == [1, 2, 3]
    assert rs[0] == {"obj_id": 1, "iou": 1.0, "precision": 1.0, "recall": 1.0, "class_right": True}
    # the mug: the half named bunny (IoU 100 / 200) beats the one that bled below (100 / 300)
    assert rs[1] == {"obj_id": 2, "iou": 0.5, "precision": 1.0, "recall": 0.5, "class_right": False}
    assert rs[2] == {"obj_id": 3, "iou": 0.0, "precision": 0.0, "recall": 0.0, "class_right": False}
    s = summarise_masks(rs + rs, OBJECTS)
    per = {v["name"]: v for v in s["per_object"].values()}
    assert per["duck"]["iou_at_least_0.8"] == 1.0 and per["duck"]["unreached"] == 0 and per["duck"]["class_right"] == 1
    assert per["mug"]["iou_at_least_0.5"] == 1.0 and per["mug"]["iou_at_least_0.8"] == 0.0
    assert per["mug"]["recall_below_0.7"] == 1.0 and per["mug"]["class_right"] == 0.0
    assert per["bunny"]["unreached"] == 2 and per["bunny"]["iou_median"] == 0.0
    assert s["all"]["instances"] == 6 and s["all"]["unreached"] == 2
    assert s["all"]["iou_at_least_0.5"] == pytest.approx(4 / 6) and s["all"]["iou_at_least_0.8"] == pytest.approx(2 / 6)


# ---- symmetries ----
def test_cylinder_and_torus_declare_the_half_turn_across_their_axis():
    by = {o.name: o for o in load_object_set(DEMO)}
    for name, axis in (("cylinder", [0, 0, 1]), ("torus", [0, 1, 0])):
        o = by[name]
        np.testing.assert_allclose(o.continuous_axis, axis)
        assert len(o.symmetries_discrete) == 1
        R = o.symmetries_discrete[0][:3, :3]
        np.testing.assert_allclose(R @ o.continuous_axis, -o.continuous_axis, atol=1e-9)  # flips the axis
        # 8 turns x {identity, flip}
        assert len(o.symmetry_transforms(step_deg=45)) == 16


def test_both_symmetry_kinds_reach_models_info(tmp_path):
    generate(DEMO, tmp_path, 1, 1, seed=5, workers=1, cfg=SynthConfig(**SMALL), progress=False)
    info = {i: v for i, v in load_models_info(tmp_path / "models" / "models_info.json").items()}
    cyl = next(o for o in load_object_set(DEMO) if o.name == "cylinder").obj_id
    assert info[cyl].continuous_axes and len(info[cyl].symmetries_discrete) == 1


def test_object_set_takes_both_symmetry_keys_and_names_a_wrong_one(tmp_path):
    f = tmp_path / "s.yaml"
    f.write_text(
        "objects: [{id: 1, name: duck, mesh: 'pybullet_data:duck.obj', "
        "symmetry: {continuous_axis: [0, 0, 2], discrete: [[1,0,0,0, 0,-1,0,0, 0,0,-1,0, 0,0,0,1]]}}]"
    )
    o = load_object_set(f)[0]
    np.testing.assert_allclose(o.continuous_axis, [0, 0, 1])
    assert len(o.symmetries_discrete) == 1
    f.write_text("objects: [{id: 1, name: duck, mesh: 'pybullet_data:duck.obj', symmetry: {axis: [0, 0, 1]}}]")
    with pytest.raises(ObjectSetError, match="unknown symmetry key 'axis'"):
        load_object_set(f)


def _rot(axis, deg):
    from scipy.spatial.transform import Rotation

    return torch.tensor(
        Rotation.from_rotvec(np.asarray(axis, float) * math.radians(deg)).as_matrix(), dtype=torch.float32
    )


def test_twins_that_are_symmetries_of_their_object_are_recognised():
    entries = [
        ([], None),  # asymmetric
        ([[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]], [0.0, 0.0, 1.0]),  # a cylinder along z
        ([[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]], None),
    ]  # a half turn about z
    discrete, axis = symmetry_tensors(entries, [0, 1, 2])
    turns = [
        _rot([0, 0, 1], 45),
        _rot([0, 0, 1], 180),
        _rot([1, 0, 0], 180),
        _rot([1, 0, 0], 90),
        _rot([0, 1, 0], 180) @ _rot([0, 0, 1], 30),
    ]
    P = torch.stack(turns)[None].expand(3, -1, -1, -1)
    same = symmetric_twins(P, discrete, axis)
    assert same[0].tolist() == [False] * 5
    assert same[1].tolist() == [True, True, True, False, True]
    assert same[2].tolist() == [False, True, False, False, False]


def test_verification_never_spends_a_twin_on_a_symmetry_of_a_cylinder():
    """A cylinder along z, seen from the side, next to an asymmetric object: of the cylinder's 21 twins, the
    7 turns about its axis and the 2 half turns across it are the kept pose itself and are skipped, so
    twin_keep picks among real alternatives; the asymmetric object's are all kept; the poses stay right."""
    from synthetic_pose import asymmetric_model

    from model import matrix_to_quaternion
    from model.inference.refine import RefineConfig, verify_and_refine

    g = torch.Generator().manual_seed(0)
    phi = torch.rand(600, generator=g) * 2 * math.pi
    z = (torch.rand(600, generator=g) - 0.5) * 0.09
    cylinder = torch.stack([0.025 * torch.cos(phi), 0.025 * torch.sin(phi), z], 1)
    other = asymmetric_model(600, seed=3)
    models = torch.stack([cylinder, other])
    R = _rot([1, 0, 0], 90)
    t = torch.tensor([0.0, 0.0, 0.6])
    obs = []
    for m in models:
        cam = m @ R.T + t
        obs.append(cam[cam[:, 2] < t[2]][:256])
    obs = torch.stack(obs)
    quats = matrix_to_quaternion(R)[None, None].expand(2, 4, 4).contiguous()
    args = (obs, torch.ones(2, 256, dtype=torch.bool), quats, torch.rand(2, 4, generator=g), t.expand(2, 3), models)
    entries = [([[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]], [0.0, 0.0, 1.0]), ([], None)]
    info = {}
    R_out, t_out, _, _ = verify_and_refine(
        *args,
        RefineConfig(top_k=1, icp_iters=3, twin_steps=8, twin_keep=4),
        info=info,
        symmetry=symmetry_tensors(entries, [0, 1]),
    )
    assert info["symmetric_twins"].tolist() == [9, 0]
    assert info["from_twin"].tolist() == [False, False]
    assert ((t_out - t).norm(dim=-1) < 0.003).all()
    z = torch.tensor([0.0, 0.0, 1.0])
    assert ((R_out[0] @ z) @ (R @ z)).abs() > math.cos(math.radians(2))  # the cylinder's axis where it was
    unsym = {}
    verify_and_refine(*args, RefineConfig(top_k=1, icp_iters=3, twin_steps=8, twin_keep=4), info=unsym)
    assert unsym["symmetric_twins"].tolist() == [0, 0]


# ---- rgbd-pose robustness ----
def _eval_dir(path, frames, instances, rows):
    """An evaluate output with ``instances`` of one object (duck) and detections.csv rows of
    (seg_score, confidence, first_stage, pose_right)."""
    from model.offline.evaluate import DETECTION_COLUMNS

    path.mkdir(parents=True)
    (path / "metrics.json").write_text(
        json.dumps(
            {
                "frames": frames,
                "per_object": {"1": {"name": "duck"}},
                "first_stage": {"per_object": {"1": {"name": "duck", "instances": instances}}},
            }
        )
    )
    lines = [",".join(DETECTION_COLUMNS)]
    for seg, conf, label, right in rows:
        values = dict.fromkeys(DETECTION_COLUMNS, "0")
        values.update(obj_id="1", seg_score=str(seg), confidence=str(conf), first_stage=label, pose_right=str(right))
        lines.append(",".join(values[c] for c in DETECTION_COLUMNS))
    (path / "detections.csv").write_text("\n".join(lines) + "\n")
    return path


def test_threshold_choice_keeps_every_split_under_the_false_detection_limit(tmp_path):
    from rgbd_pose.robustness import choose_thresholds, sweep_scores

    # split a: 4 instances; two right detections (confident), one true but wrong, two false (one confident)
    a = _eval_dir(
        tmp_path / "a",
        10,
        4,
        [
            (0.9, 0.9, "true", 1),
            (0.9, 0.8, "true", 1),
            (0.9, 0.3, "true", 0),
            (0.9, 0.6, "false", 0),
            (0.4, 0.2, "false", 0),
        ],
    )
    b = _eval_dir(tmp_path / "b", 10, 2, [(0.7, 0.7, "true", 1), (0.5, 0.1, "false", 0)])
    (r,) = sweep_scores([a], (0.0,), (0.0,))
    assert (r["mean_recall"], r["mean_right"], r["false_per_image"]) == (0.75, 0.5, 0.2)
    (r,) = sweep_scores([a, b], (0.0,), (0.7,))  # pooled: 6 instances, 3 right, no false one left
    assert (r["mean_right"], r["false_per_image"]) == (0.5, 0.0)

    def per_split(dirs, seg_scores, confidences):
        return {d.name: sweep_scores([d], seg_scores, confidences) for d in dirs}

    got = choose_thresholds(per_split([a, b], (0.0, 0.5, 0.8), (0.0, 0.5, 0.7)), max_false_per_image=0.05)
    # (0.0 / 0.7) and (0.5 / 0.7) both find every right pose with no false one; ties go to the higher threshold
    assert (got["min_seg_score"], got["min_confidence"]) == (0.5, 0.7) and got["mean_right"] == pytest.approx(0.5)
    assert got["per_split"]["a"]["false_per_image"] == 0.0
    loose = choose_thresholds(per_split([a, b], (0.0,), (0.0, 0.7)), max_false_per_image=0.2)
    assert loose["min_confidence"] == 0.7  # at 0.0, split a has 0.2 and b 0.1 false per image, but no more right
    assert choose_thresholds(per_split([a], (0.0,), (0.0, 0.5)), max_false_per_image=0.0) is None


def test_the_fit_chooses_its_publish_thresholds_on_its_validation_split_by_the_sweep_s_rule(tmp_path):
    from rgbd_pose.robustness import choose_publish_thresholds

    # 10 frames, 4 instances: at 0 / 0 three false detections (0.3 per image); confidence 0.5 leaves one
    val = _eval_dir(
        tmp_path / "val",
        10,
        4,
        [
            (0.9, 0.9, "true", 1),
            (0.3, 0.8, "true", 1),
            (0.4, 0.6, "false", 0),
            (0.2, 0.3, "false", 0),
            (0.95, 0.1, "false", 0),
        ],
    )
    got = choose_publish_thresholds(val)
    # the low-scored right one (seg 0.3) stays only at min_seg_score 0; confidence 0.7 drops the 0.6 false one,
    # and 0.7 is the highest confidence that keeps both right ones
    assert (got["min_seg_score"], got["min_confidence"]) == (0.0, 0.7)
    assert got["right"] == pytest.approx(0.5) and got["false_per_image"] == 0.0
    never = _eval_dir(tmp_path / "never", 1, 1, [(0.9, 0.9, "false", 0)] * 3)
    assert choose_publish_thresholds(never) is None  # 3 false per image at every pair: none chosen


def test_robustness_renders_scores_and_sweeps_a_suite(tmp_path):
    """A two-split suite of one small frame each: rendered, scored end to end and with true masks, the
    table written, the threshold sweep read back from the evaluation folders; and a calib split that
    only ``rgbd-pose calibrate`` uses, fitting a confidence.json."""
    import subprocess
    import sys
    from pathlib import Path

    from model.inference.confidence import FEATURES, load_confidence
    from rgbd_pose.robustness import sweep_scores

    suite = tmp_path / "suite.yaml"
    suite.write_text("""splits:
  mine_val: {role: val, seed: 9001, scenes: 1, images_per_scene: 1,
             synth: {width: 320, height: 240, cx: 159.5, cy: 119.5, fx: 300, fy: 300, objects_per_scene: [3, 3]}}
  mine_test: {role: test, seed: 9002, scenes: 1, images_per_scene: 1,
              synth: {width: 320, height: 240, cx: 159.5, cy: 119.5, fx: 300, fy: 300, appearance: grey}}
  mine_calib: {role: calib, seed: 9003, scenes: 2, images_per_scene: 3,
               synth: {width: 320, height: 240, cx: 159.5, cy: 119.5, fx: 300, fy: 300, objects_per_scene: [6, 6]}}
""")
    cli = [
        str(Path(sys.executable).parent / "rgbd-pose"),
        "robustness",
        "--data",
        str(tmp_path / "data"),
        "--suite",
        str(suite),
        "--out",
        str(tmp_path / "out"),
        "--workers",
        "1",
        "--param",
        "min_seg_score=0",
    ]
    run = subprocess.run(cli, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    result = json.loads((tmp_path / "out" / "robustness.json").read_text())
    assert set(result["splits"]) == {"mine_val", "mine_test"} and result["params"] == {"min_seg_score": 0.0}
    row = result["splits"]["mine_val"]
    assert row["role"] == "val" and row["instances"] >= 2 and 0 <= row["add_s"] <= 1 and 0 <= row["add_s_gt"] <= 1
    assert "| mine_test | test |" in (tmp_path / "out" / "robustness.md").read_text()
    assert not (tmp_path / "data" / "mine_calib").exists()  # calib splits are not part of "all"
    sweep = sweep_scores([tmp_path / "out" / "mine_val", tmp_path / "out" / "mine_test"], (0.0, 0.5, 1.01), (0.0, 0.9))
    assert [(s["min_seg_score"], s["min_confidence"]) for s in sweep] == [
        (a, b) for a in (0.0, 0.5, 1.01) for b in (0.0, 0.9)
    ]
    assert sweep[0]["mean_recall"] >= sweep[2]["mean_recall"] >= sweep[4]["mean_recall"] == 0.0
    assert sweep[0]["mean_recall"] >= sweep[0]["mean_right"]
    assert sweep[0]["false_per_image"] >= sweep[4]["false_per_image"] == 0.0
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    for f in ("pose.pt", "seg.pt"):
        (ckpt / f).symlink_to(Path(__file__).resolve().parents[1] / "checkpoints" / "demo" / f)
    calib = subprocess.run(
        [
            str(Path(sys.executable).parent / "rgbd-pose"),
            "calibrate",
            "--data",
            str(tmp_path / "data"),
            "--suite",
            str(suite),
            "--checkpoint",
            str(ckpt),
            "--work",
            str(tmp_path / "calib"),
            "--workers",
            "1",
            "--param",
            "depth_proposals=true",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert calib.returncode == 0, calib.stderr[-2000:]
    # six frames publish too few true detections for a covariance: it says so and writes none
    assert "covariance not fitted" in calib.stdout and not (ckpt / "covariance.json").exists()
    model = load_confidence(ckpt)
    assert model.features == FEATURES and model.fitted_on["splits"] == ["mine_calib"]
    assert 0 < model.fitted_on["right"] < model.fitted_on["detections"]
    assert model.fitted_on["params"] == {"depth_proposals": True}  # the pipeline the fit is for
    # rendered once: a second run finds the splits and renders nothing
    again = subprocess.run([*cli[:-2], "--render-only"], capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and "rendered" not in again.stdout
