"""Synthetic scenes of meshes pybullet cannot load as they are: geometry-only PLYs (as the YCB-Video set's).

Such a mesh is rendered from an OBJ with box-projected UVs (model/offline/meshes.py, ``pybullet_mesh``);
the scenes must show the same geometry as the object set's model (units, scale, model-frame offset), and
the ``texture`` appearance must put a texture on it, not one flat colour.
"""

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
import yaml
from synthetic_pose import ray_mesh_depth

from model.inference.objects import load_object_set
from model.offline import meshes
from model.offline.bop import BopDataset
from model.offline.meshes import pybullet_mesh
from model.offline.synth import generate
from model.offline.synth_config import synth_config

DEMO = Path(__file__).resolve().parents[1] / "config" / "objects" / "demo.yaml"
# the bunny again, in millimetres and moved off its own origin: scale 1e-3 and an offset of 10 cm
# that only the OBJ's meshScale and visualFramePosition undo, as for the source file
SHIFT_MM = np.array([60.0, -80.0, 20.0])


def _object_set(root: Path) -> Path:
    """Three geometry-only PLYs of the shapes and sizes of a can, a box and a scanned toy (the demo's bunny,
    written in mm): what a user's CAD model or untextured scan looks like."""
    trimesh.creation.cylinder(radius=0.05, height=0.14, sections=48).export(str(root / "can.ply"))
    trimesh.creation.box((0.07, 0.16, 0.21)).export(str(root / "box.ply"))
    bunny = next(o for o in load_object_set(DEMO) if o.name == "bunny")
    bunny_mm = trimesh.Trimesh(bunny.vertices * 1000.0 + SHIFT_MM, bunny.faces, process=False)
    bunny_mm.export(str(root / "bunny_mm.ply"))
    objects = [
        {"id": 1, "name": "can", "mesh": "can.ply", "scale": 1.0, "symmetry": "none"},
        {"id": 2, "name": "box", "mesh": "box.ply", "scale": 1.0, "symmetry": "none"},
        {"id": 3, "name": "bunny_mm", "mesh": "bunny_mm.ply", "scale": 0.001, "symmetry": "none"},
    ]
    path = root / "objects.yaml"
    path.write_text(yaml.safe_dump({"objects": objects}))
    return path


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """One scene, two images, with appearance texture and (same seed, so the same geometry) flat."""
    root = tmp_path_factory.mktemp("plys")
    objects_yaml = _object_set(root)
    for appearance in ("texture", "flat"):
        cfg = synth_config(width=320, height=240, appearance=appearance, distractors=[0, 0], split=appearance)
        generate(objects_yaml, root / "d", scenes=1, images_per_scene=2, seed=4, workers=1, cfg=cfg, progress=False)
    return root, objects_yaml


def _visible(ds: BopDataset):
    """(im_id, gt_idx, GtPose, visible mask, that mask eroded by a pixel) of each instance with visib_fract > 0."""
    out = []
    for scene_id, im_id in ds.frames():
        for k, (g, info) in enumerate(zip(ds.gt(scene_id, im_id), ds.gt_info(scene_id, im_id), strict=True)):
            if info["visib_fract"] > 0:
                mask = ds.mask(scene_id, im_id, k, visible=True)
                inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
                out.append((im_id, k, g, mask, inner))
    return out


def test_a_ply_becomes_an_obj_with_its_own_vertices_and_box_uvs(tmp_path, monkeypatch):
    monkeypatch.setattr(meshes, "MESH_CACHE_DIR", tmp_path / "cache")
    monkeypatch.setattr(meshes, "_uv_obj_cache", {})
    (obj,) = load_object_set(_object_set(tmp_path), names=["bunny_mm"])
    t0 = time.perf_counter()
    vis, col, generated = pybullet_mesh(obj)
    seconds = time.perf_counter() - t0
    assert generated and vis == col and vis.suffix == ".obj" and vis.parent == tmp_path / "cache"
    assert seconds < 1.0, f"converting a {len(obj.vertices)}-vertex PLY took {seconds:.2f} s"
    written = vis.stat().st_mtime_ns
    assert pybullet_mesh(obj)[0] == vis and vis.stat().st_mtime_ns == written  # converted once, then reused

    lines = vis.read_text().splitlines()
    v = np.array([ln.split()[1:] for ln in lines if ln.startswith("v ")], float)
    vt = np.array([ln.split()[1:] for ln in lines if ln.startswith("vt ")], float)
    corners = np.array([[c.split("/") for c in ln.split()[1:]] for ln in lines if ln.startswith("f ")], int) - 1
    src = trimesh.load(str(obj.mesh_path), force="mesh", process=False)
    np.testing.assert_array_equal(v, src.vertices)  # the file's own units (mm here) and vertices, exactly
    np.testing.assert_array_equal(corners[..., 0], src.faces)
    # the model frame is the source's: scaled vertices plus the object set's offset
    np.testing.assert_allclose(v * obj.scale + obj.mesh_offset, obj.vertices, atol=1e-12)
    # UVs: each face projected along its dominant normal axis, in metres over the tile
    uv = vt[corners[..., 1]]  # F x 3 x 2
    assert uv.min() >= 0
    tri = (v * obj.scale)[src.faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    top = np.abs(normal).argmax(1) == 2  # faces facing +-z take (x, y)
    assert top.sum() > 100
    dxy = (tri[top, :, :2] - tri[top, :1, :2]) / meshes.UV_TILE_M
    np.testing.assert_allclose(uv[top] - uv[top, :1], dxy, atol=2e-6)

    # an OBJ with UVs stays as it is; one without them gets UVs for its visual shape only when asked
    demo = {o.name: o for o in load_object_set(DEMO)}
    assert pybullet_mesh(demo["duck"], uvs=True) == (demo["duck"].mesh_path, demo["duck"].mesh_path, False)
    bunny = demo["bunny"].mesh_path
    assert pybullet_mesh(demo["bunny"]) == (bunny, bunny, False)
    vis_b, col_b, gen_b = pybullet_mesh(demo["bunny"], uvs=True)
    assert gen_b and col_b == bunny and vis_b.parent == tmp_path / "cache"


def test_ply_objects_are_rendered_with_their_model_geometry(scenes):
    root, objects_yaml = scenes
    ds = BopDataset(root / "d", "texture")
    objs = {o.obj_id: o for o in load_object_set(objects_yaml)}
    visible = _visible(ds)
    assert {g.obj_id for *_, g, _, _ in visible} == set(objs), "every object is in view at least once"
    rng = np.random.default_rng(0)
    for im_id, k, g, mask, inner in visible:
        assert mask.any(), (im_id, k)
        f = ds.frame(0, im_id)
        ys, xs = np.nonzero(inner & (f.depth_m > 0))
        if len(xs) < 30:
            continue
        pick = rng.choice(len(xs), min(80, len(xs)), replace=False)
        rays = np.stack([(xs[pick] - f.K[0, 2]) / f.K[0, 0], (ys[pick] - f.K[1, 2]) / f.K[1, 1], np.ones(len(pick))], 1)
        obj = objs[g.obj_id]
        truth = ray_mesh_depth(rays, (obj.vertices @ g.R_m2c.T + g.t_m2c)[obj.faces])
        hit = np.isfinite(truth)
        assert hit.mean() > 0.95, (im_id, obj.name, hit.mean())  # the mask is the posed model's silhouette
        err = np.abs(f.depth_m[ys[pick], xs[pick]][hit] - truth[hit])
        assert np.median(err) < 0.002, (im_id, obj.name, f"median depth error {np.median(err) * 1000:.2f} mm")


def test_the_texture_appearance_textures_meshes_without_uvs(scenes):
    """Same seed and geometry; inside each object, neighbouring pixels differ far more with a texture than with
    a flat colour, whose pixels differ by shading only."""
    root, _ = scenes
    tex, flat = BopDataset(root / "d", "texture"), BopDataset(root / "d", "flat")
    gt_t = json.loads((root / "d" / "texture" / "000000" / "scene_gt.json").read_text())
    gt_f = json.loads((root / "d" / "flat" / "000000" / "scene_gt.json").read_text())
    assert gt_t == gt_f, "the appearance draws nothing that moves the objects"
    detail = {"texture": [], "flat": []}
    for name, ds in (("texture", tex), ("flat", flat)):
        for im_id, _, _, _, inner in _visible(ds):
            if inner.sum() < 200:
                continue
            rgb = ds.frame(0, im_id).rgb.astype(float)
            both = inner[:, 1:] & inner[:, :-1]
            detail[name].append(np.abs(rgb[:, 1:] - rgb[:, :-1]).sum(-1)[both].mean())
    assert len(detail["texture"]) >= 3 and len(detail["texture"]) == len(detail["flat"])
    t, f = np.array(detail["texture"]), np.array(detail["flat"])
    assert np.all(t > f), (t, f)
    assert np.median(t) > 3 * np.median(f), (t, f)
