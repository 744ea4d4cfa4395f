"""Object sets, the BOP reader on hand-written fixtures, and the synthetic generator against geometry."""

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from synthetic_pose import ray_mesh_depth

from model.inference.objects import ObjectSetError, load_object_set
from model.offline.bop import BopDataset, BopFormatError, load_models_info
from model.offline.synth import SynthConfig, generate
from rgbd_pose.resources import config_file

DEMO = config_file("objects/demo.yaml")


def test_demo_object_set():
    objs = load_object_set(DEMO)
    names = [o.name for o in objs]
    assert {"duck", "mug", "bunny", "teddy", "lego", "jenga", "torus", "cylinder"} <= set(names)
    by = {o.name: o for o in objs}
    for o in objs:
        lo, hi = o.vertices.min(0), o.vertices.max(0)
        np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-9)  # AABB centre is the origin
        assert 0.02 < o.diameter < 0.3
    np.testing.assert_allclose(by["jenga"].vertices.max(0) - by["jenga"].vertices.min(0), [0.075, 0.025, 0.015])
    assert by["jenga"].diameter == pytest.approx(np.sqrt(0.075**2 + 0.025**2 + 0.015**2))
    assert len(by["jenga"].symmetries_discrete) == 3 and by["torus"].continuous_axis is not None
    assert not by["duck"].symmetric and by["cylinder"].symmetric


@pytest.mark.parametrize("name", ["lego", "jenga", "torus", "cylinder"])
def test_declared_symmetries_map_the_mesh_onto_itself(name):
    """Checked on the mesh itself: every symmetry transform maps vertices onto the surface."""
    from scipy.spatial import cKDTree

    obj = next(o for o in load_object_set(DEMO) if o.name == name)
    pts = obj.sample_points(2000, seed=1)
    tree = cKDTree(obj.sample_points(20000, seed=2))
    transforms = obj.symmetry_transforms(step_deg=45)
    assert len(transforms) > 1, f"{name}: no symmetry besides the identity to check"
    for T in transforms:
        moved = pts @ T[:3, :3].T + T[:3, 3]
        assert np.median(tree.query(moved)[0]) < 0.002, f"{name}: symmetry {T.round(3).tolist()}"


@pytest.mark.parametrize("name", ["duck", "mug", "bunny", "teddy"])
def test_objects_declared_asymmetric_have_no_quarter_or_half_turn_symmetry(name):
    """The converse check (lego failed it before it was declared): no 90/180 degree turn about a
    model axis maps an "asymmetric" object onto itself, else ADD would score right poses wrong (mean
    surface distance: mug 2.2 mm under a half turn about y, its handle; lego 0.7 mm under a quarter turn)."""
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    obj = next(o for o in load_object_set(DEMO) if o.name == name)
    assert not obj.symmetric
    pts = obj.sample_points(2000, seed=1)
    tree = cKDTree(obj.sample_points(20000, seed=2))
    for axis in np.eye(3):
        for deg in (90, 180, 270):
            R = Rotation.from_rotvec(axis * np.radians(deg)).as_matrix()
            assert tree.query(pts @ R.T)[0].mean() > 0.0015, f"{name}: {deg} deg about {axis} maps it onto itself"


def test_object_set_errors_name_the_problem(tmp_path):
    bad = tmp_path / "bad.yaml"
    cases = {
        "objects: []": "non-empty 'objects:' list",
        "objects: [{id: 1, name: Duck, mesh: 'pybullet_data:duck.obj'}]": "not topic-safe",
        "objects: [{id: 1, name: duck, mesh: nope.obj}]": "mesh 'nope.obj' not found",
        "objects: [{id: 1, name: duck, mesh: 'pybullet_data:duck.obj', scale: -1}]": "scale must be",
        "objects: [{id: 1, name: duck, mesh: 'pybullet_data:duck.obj', symmetry: {discrete: [[1, 2]]}}]": "16 numbers",
        "objects: [{id: 1, name: a, mesh: 'pybullet_data:duck.obj'}, "
        "{id: 1, name: b, mesh: 'pybullet_data:duck.obj'}]": "duplicate id",
        "objects: [{name: duck, mesh: 'pybullet_data:duck.obj'}]": "missing key(s) ['id']",
    }
    for text, fragment in cases.items():
        bad.write_text(text)
        with pytest.raises(ObjectSetError) as e:
            load_object_set(bad)
        assert fragment in str(e.value) and str(bad) in str(e.value), str(e.value)


# ---- BOP reader on fixtures written the way BOP distributes them ----


def write_fixture(root: Path, style: str):
    """A one-image dataset in the exact text format of BOP's lm / ycbv / pbr releases."""
    depth_scale = {"lm": 1.0, "ycbv": 0.1, "pbr": 0.1}[style]
    split = {"lm": "test", "ycbv": "test", "pbr": "train_pbr"}[style]
    scene = root / split / ("000002" if style == "lm" else "000048")
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (scene / sub).mkdir(parents=True)
    (root / "models").mkdir()
    info = {
        "1": {
            "diameter": 102.099,
            "min_x": -37.9,
            "min_y": -38.7,
            "min_z": -45.9,
            "size_x": 75.9,
            "size_y": 77.4,
            "size_z": 91.8,
        }
    }
    if style == "ycbv":
        info["1"]["symmetries_discrete"] = [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 10.5, 0, 0, 0, 1]]
        info["1"]["symmetries_continuous"] = [{"axis": [0, 0, 2], "offset": [0, 0, 0]}]
    (root / "models" / "models_info.json").write_text(json.dumps(info))
    K = [572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0]
    cam = {"0": {"cam_K": K, "depth_scale": depth_scale}}
    if style != "lm":
        cam["0"].update({"cam_R_w2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_w2c": [0, 0, 0]})
    (scene / "scene_camera.json").write_text(json.dumps(cam))
    gt = {
        "0": [
            {
                "cam_R_m2c": [0.0963, 0.9940, 0.0510, 0.5772, -0.0135, -0.8164, -0.8109, 0.1084, -0.5750],
                "cam_t_m2c": [-105.3577515, -117.52119774, 1014.8770132],
                "obj_id": 1,
            }
        ]
    }
    (scene / "scene_gt.json").write_text(json.dumps(gt))
    if style != "lm":  # older lm test splits come without scene_gt_info
        (scene / "scene_gt_info.json").write_text(json.dumps({"0": [{"bbox_obj": [1, 2, 3, 4], "visib_fract": 0.8}]}))
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[..., 0] = 200  # blue in BGR on disk -> 200 in the last RGB channel
    ext = ".jpg" if style == "pbr" else ".png"
    cv2.imwrite(str(scene / "rgb" / f"000000{ext}"), rgb)
    depth = np.full((48, 64), 10000, np.uint16)  # 1000 mm at scale 0.1, 10 m at scale 1
    cv2.imwrite(str(scene / "depth" / "000000.png"), depth)
    mask = np.zeros((48, 64), np.uint8)
    mask[10:20, 5:15] = 255
    cv2.imwrite(str(scene / "mask_visib" / "000000_000000.png"), mask)
    return split, int(scene.name), depth_scale


@pytest.mark.parametrize("style", ["lm", "ycbv", "pbr"])
def test_bop_reader_loads_the_published_layouts(tmp_path, style):
    split, scene_id, depth_scale = write_fixture(tmp_path, style)
    ds = BopDataset(tmp_path, split)
    assert ds.scene_ids == [scene_id] and ds.frames() == [(scene_id, 0)]
    f = ds.frame(scene_id, 0)
    assert f.rgb.shape == (48, 64, 3) and f.rgb[0, 0, 2] > 190  # RGB order
    np.testing.assert_allclose(f.depth_m, 10000 * depth_scale / 1000)  # metres
    np.testing.assert_allclose(f.K[0], [572.4114, 0.0, 325.2611])
    (g,) = ds.gt(scene_id, 0)
    assert g.obj_id == 1
    np.testing.assert_allclose(g.t_m2c, [-0.1053577515, -0.11752119774, 1.0148770132])
    assert ds.mask(scene_id, 0, 0).sum() == 100
    info = ds.models_info[1]
    assert info.diameter == pytest.approx(0.102099)
    if style == "ycbv":
        assert info.symmetric and info.symmetries_discrete[0][2, 3] == pytest.approx(0.0105)
        np.testing.assert_allclose(info.continuous_axes[0], [0, 0, 1])
        assert ds.gt_info(scene_id, 0)[0]["visib_fract"] == 0.8
    if style == "lm":
        assert ds.gt_info(scene_id, 0) is None and not info.symmetric


def test_bop_reader_errors_name_the_file(tmp_path):
    with pytest.raises(BopFormatError, match="does not exist"):
        BopDataset(tmp_path, "test")
    (tmp_path / "test").mkdir()
    with pytest.raises(BopFormatError, match=r"models_info\.json"):
        BopDataset(tmp_path, "test")
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "models_info.json").write_text("{not json")
    with pytest.raises(BopFormatError, match="invalid JSON"):
        load_models_info(tmp_path / "models" / "models_info.json")


# ---- synthetic generator ----


@pytest.fixture(scope="module")
def single_object_scenes(tmp_path_factory):
    """One object per scene, no distractors: the rendered visible mask is the full silhouette."""
    out = tmp_path_factory.mktemp("synth_single")
    cfg = replace(SynthConfig(), objects_per_scene=(1, 1), distractors=(0, 0))
    stats = generate(DEMO, out, scenes=4, images_per_scene=2, seed=3, workers=2, cfg=cfg, progress=False)
    return out, stats


@pytest.mark.slow
def test_synthetic_gt_reprojects_into_the_rendered_mask(single_object_scenes):
    """GT-posed vertices projected with K land in the renderer's mask (segmentation buffer).

    Vertices on the silhouette contour round to a pixel on either side of it, so the mask
    gets one pixel of tolerance; the silhouette IoU check below is what catches a one-row
    or one-column offset: shifting K by a pixel must make the agreement worse.
    """
    from model.offline.sensor import rasterise_mask

    root, _ = single_object_scenes
    ds = BopDataset(root, "train")
    objs = {o.obj_id: o for o in load_object_set(DEMO)}
    checked = 0
    for scene_id, im_id in ds.frames():
        f = ds.frame(scene_id, im_id)
        for k, g in enumerate(ds.gt(scene_id, im_id)):
            visib = ds.mask(scene_id, im_id, k, visible=True)
            near = cv2.dilate(visib.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            obj = objs[g.obj_id]
            cam = obj.vertices @ g.R_m2c.T + g.t_m2c
            u = np.round(f.K[0, 0] * cam[:, 0] / cam[:, 2] + f.K[0, 2]).astype(int)
            v = np.round(f.K[1, 1] * cam[:, 1] / cam[:, 2] + f.K[1, 2]).astype(int)
            inside = (u >= 0) & (u < 640) & (v >= 0) & (v < 480)
            hits = np.zeros(len(u), bool)
            hits[inside] = near[v[inside], u[inside]]
            assert hits.mean() >= 0.98, f"scene {scene_id} im {im_id} obj {g.obj_id}: {hits.mean():.3f}"

            def iou(du, dv, K=f.K, cam=cam, obj=obj, visib=visib):
                K2 = K.copy()
                K2[0, 2] += du
                K2[1, 2] += dv
                r = rasterise_mask(cam, obj.faces, K2, 640, 480)
                return (r & visib).sum() / (r | visib).sum()

            at_gt = iou(0, 0)
            assert at_gt >= 0.93, f"silhouette IoU {at_gt:.3f}"
            assert at_gt > max(iou(0, 1), iou(0, -1), iou(1, 0), iou(-1, 0))
            checked += 1
    assert checked == 8


@pytest.mark.slow
def test_synthetic_depth_matches_the_gt_mesh(single_object_scenes):
    root, _ = single_object_scenes
    ds = BopDataset(root, "train")
    objs = {o.obj_id: o for o in load_object_set(DEMO)}
    rng = np.random.default_rng(0)
    errors, object_errors = [], []
    for scene_id, im_id in ds.frames():
        f = ds.frame(scene_id, im_id)
        (g,) = ds.gt(scene_id, im_id)
        obj = objs[g.obj_id]
        tris = (obj.vertices @ g.R_m2c.T + g.t_m2c)[obj.faces]
        ys, xs = np.nonzero(ds.mask(scene_id, im_id, 0) & (f.depth_m > 0))
        pick = rng.choice(len(xs), min(150, len(xs)), replace=False)
        rays = np.stack([(xs[pick] - f.K[0, 2]) / f.K[0, 0], (ys[pick] - f.K[1, 2]) / f.K[1, 1], np.ones(len(pick))], 1)
        truth = ray_mesh_depth(rays, tris)
        found = np.isfinite(truth)
        object_errors.append(np.abs(f.depth_m[ys[pick], xs[pick]][found] - truth[found]))
        # the ground plane too, by ray-plane intersection in the world frame
        cam = ds.cameras(scene_id)[im_id]
        R_c2w, eye = cam.R_w2c.T, -cam.R_w2c.T @ cam.t_w2c
        plane = (f.depth_m > 0) & ~ds.mask(scene_id, im_id, 0, visible=False)
        ys, xs = np.nonzero(plane)
        pick = rng.choice(len(xs), 500, replace=False)
        rays_w = (
            np.stack([(xs[pick] - f.K[0, 2]) / f.K[0, 0], (ys[pick] - f.K[1, 2]) / f.K[1, 1], np.ones(500)], 1)
            @ R_c2w.T
        )
        z_plane = -eye[2] / rays_w[:, 2]
        far_from_object = np.abs(f.depth_m[ys[pick], xs[pick]] - z_plane) < 0.05  # object shadows excluded
        errors.append(np.abs(f.depth_m[ys[pick], xs[pick]] - z_plane)[far_from_object])
    err, obj_err = np.concatenate(errors), np.concatenate(object_errors)
    assert len(err) > 1000 and len(obj_err) > 500
    assert np.median(obj_err) < 0.001, f"median object depth error {np.median(obj_err) * 1000:.3f} mm"
    assert np.median(err) < 0.001, f"median plane depth error {np.median(err) * 1000:.3f} mm"


@pytest.mark.slow
def test_same_seed_same_data(tmp_path):
    cfg = replace(SynthConfig(), objects_per_scene=(2, 3), distractors=(1, 1))
    for name, seed in (("a", 5), ("b", 5), ("c", 6)):
        generate(DEMO, tmp_path / name, scenes=1, images_per_scene=2, seed=seed, workers=1, cfg=cfg, progress=False)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a" / "train").rglob("*") if p.is_file())
    assert len(files) > 10
    for rel in files:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
    rgb = Path("train/000000/rgb/000000.png")
    assert (tmp_path / "a" / rgb).read_bytes() != (tmp_path / "c" / rgb).read_bytes()


@pytest.mark.slow
def test_reader_reads_the_generator_output(single_object_scenes):
    root, stats = single_object_scenes
    ds = BopDataset(root, "train")
    assert len(ds.frames()) == 8 and stats["images"] == 8 and stats["fps"] > 0
    objs = {o.obj_id: o for o in load_object_set(DEMO)}
    assert set(ds.models_info) == set(objs), "models_info lists every object of the set"
    for obj_id, info in ds.models_info.items():
        assert info.diameter == pytest.approx(objs[obj_id].diameter, rel=1e-6)
        assert info.symmetric == objs[obj_id].symmetric
    for scene_id, im_id in ds.frames():
        (info,) = ds.gt_info(scene_id, im_id)
        assert 0.97 <= info["visib_fract"] <= 1.0  # alone on the plane: fully visible
        assert info["px_count_visib"] == ds.mask(scene_id, im_id, 0).sum()
    assert (root / "models" / "obj_000001.ply").is_file()


def test_camera_trajectories_move_the_camera_as_a_30_hz_sequence_would():
    import math

    import numpy as np
    import pytest

    from model.offline.sensor import camera_on_path
    from model.offline.synth_config import SynthConfig

    target = np.array([0.0, 0.0, 0.02])

    def path():
        return [0.3, math.radians(50), 0.7, target.copy(), np.zeros(3), np.zeros(3)]

    still = [camera_on_path(SynthConfig(), path(), k, np.random.default_rng(0)) for k in range(3)]
    assert all(v[:3] == still[0][:3] for v in still)  # none: the start itself (each image draws its own view)
    p, rng = path(), np.random.default_rng(0)
    orbit = [camera_on_path(SynthConfig(trajectory="orbit"), p, k, rng) for k in range(31)]
    assert orbit[30][0] - orbit[0][0] == pytest.approx(math.radians(20.0))  # 20 degrees in one second
    assert orbit[1][0] - orbit[0][0] == pytest.approx(math.radians(20.0) / 30)
    approach = [camera_on_path(SynthConfig(trajectory="approach"), path(), k, rng) for k in (0, 30, 300)]
    assert [round(a[2], 3) for a in approach] == [0.7, 0.6, 0.3]  # 10 cm/s, never nearer than 0.3 m
    p, rng = path(), np.random.default_rng(1)
    hand = [camera_on_path(SynthConfig(trajectory="handheld"), p, k, rng) for k in range(60)]
    drift = np.linalg.norm(hand[-1][3] - target)
    assert 0 < drift < 0.02 and np.linalg.norm(p[4]) > 0  # a slow random walk of the aim and the eye
    with pytest.raises(ValueError, match="trajectory"):
        SynthConfig(trajectory="spin")


def test_extra_instances_render_more_of_the_objects_drawn(tmp_path):
    """extra_instances: several instances of one object in a scene, each with its own ground truth and mask."""
    cfg = replace(
        SynthConfig(), width=160, height=120, cx=79.5, cy=59.5, fx=150.0, fy=150.0, distractors=(0, 0),
        objects_per_scene=(2, 2), extra_instances=(3, 3), elevation_deg=(80.0, 85.0), distance=(0.5, 0.5),
    )  # fmt: skip
    generate(DEMO, tmp_path, 1, 1, seed=3, workers=1, cfg=cfg, progress=False)
    ds = BopDataset(tmp_path, "train")
    scene_id, im_id = ds.frames()[0]
    gts = ds.gt(scene_id, im_id)
    ids = [g.obj_id for g in gts]
    assert len(ids) == 5 and len(set(ids)) == 2  # two objects drawn, three more instances of them
    masks = [ds.mask(scene_id, im_id, k, visible=False) for k in range(len(gts))]
    assert all(m.any() for m in masks)
    assert len({tuple(np.round(g.t_m2c, 3)) for g in gts}) == 5  # each instance placed on its own
