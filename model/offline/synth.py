"""Synthetic RGB-D scenes of the user's objects, written as a BOP dataset (pybullet, CPU).

Per scene: pybullet physics drops a random subset of the object set and random
distractors onto a plane with a texture; per image, a camera on the upper hemisphere
around the pile, random lighting, TinyRenderer for RGB, depth and the visible-object
segmentation.

Every way a user's data can differ from the training data is a ``SynthConfig`` field
(synth_config.py), so the same generator makes the training data, widely randomised training
data and the shifted test splits of the robustness suite (docs/robustness.md). The camera, its
path and the depth sensors' noise are sensor.py's; meshes pybullet cannot load go through
meshes.py. This module builds the scenes (objects, appearance, floors, distractors, light) and
writes the BOP data set.

Determinism: a scene depends on (seed, scene id) only. Two random streams: the first draws
what the default config varies, always in the same order; the second draws what the other
options vary. So the default config's scenes stay the same whichever options exist (a test
pins one).

Appearance on meshes without textures: on a mesh with generated UVs (meshes.py), ``texture``
shows a procedural texture and ``random`` gives each object either a random flat colour or a
random procedural texture; untextured OBJ and STL meshes take a flat colour under ``random``.
The full (unoccluded) mask is rasterised from the posed mesh with the scene's K; the visible
mask comes from the renderer's segmentation buffer.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from ..inference.objects import ObjectModel, load_object_set
from .bop import (
    Camera,
    GtPose,
    save_depth_m,
    save_model_ply,
    save_models_info,
    save_scene_camera,
    save_scene_gt,
    save_scene_gt_info,
)
from .meshes import _has_texture, pybullet_mesh
from .sensor import (
    camera_on_path,
    depth_from_buffer,
    look_at,
    noisy_depth,
    projection_matrix,
    rasterise_mask,
    scene_camera_K,
    view_matrix,
)
from .synth_config import (
    DISTRACTOR_MESHES,
    FLOOR_IMAGES,
    SynthConfig,
    kind_of,
)


def _procedural_texture(rng: np.random.Generator, path: Path, size: int = 256) -> None:
    kind = rng.integers(3)
    base = rng.integers(0, 256, 3)
    other = rng.integers(0, 256, 3)
    yy, xx = np.mgrid[0:size, 0:size]
    if kind == 0:  # checker
        k = int(rng.integers(4, 32))
        t = ((xx // k + yy // k) % 2)[..., None]
    elif kind == 1:  # stripes
        k = int(rng.integers(4, 24))
        t = ((xx + yy * rng.integers(0, 2)) // k % 2)[..., None]
    else:  # smooth noise
        t = cv2.resize(rng.random((8, 8)), (size, size), interpolation=cv2.INTER_CUBIC)[..., None]
    img = np.clip(base * (1 - t) + other * t + rng.normal(0, 8, (size, size, 3)), 0, 255).astype(np.uint8)
    cv2.imwrite(str(path), img[..., ::-1])


def _random_quat_xyzw(rng: np.random.Generator) -> list[float]:
    q = rng.normal(size=4)
    return (q / np.linalg.norm(q)).tolist()


def _white_texture(p, cid: int, tmp: Path) -> int:
    path = tmp / "white.png"
    cv2.imwrite(str(path), np.full((4, 4, 3), 255, np.uint8))
    return p.loadTexture(str(path), physicsClientId=cid)


def _set_floor(
    p, cid: int, plane: int, kind: str, rng: np.random.Generator, rng2: np.random.Generator, tmp: Path
) -> None:
    kind = kind_of("floor", kind, rng2)
    tex_path = tmp / "plane.png"
    _procedural_texture(rng, tex_path)  # always drawn, so the other draws keep their order
    if kind == "flat":
        colour = rng2.integers(0, 256, 3)
        img = np.clip(colour + rng2.normal(0, 4, (64, 64, 3)), 0, 255).astype(np.uint8)
        cv2.imwrite(str(tex_path), img)
    elif kind == "images":
        import pybullet_data

        src = Path(pybullet_data.getDataPath()) / FLOOR_IMAGES[rng2.integers(len(FLOOR_IMAGES))]
        img = cv2.imread(str(src))
        if img is None:
            raise FileNotFoundError(f"floor image {src} is missing from pybullet_data")
        cv2.imwrite(str(tex_path), img)
    tex = p.loadTexture(str(tex_path), physicsClientId=cid)
    p.changeVisualShape(plane, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1], physicsClientId=cid)


def _set_appearance(
    p,
    cid: int,
    body: int,
    obj: ObjectModel,
    kind: str,
    rng: np.random.Generator,
    rng2: np.random.Generator,
    tmp: Path,
    white: int,
    generated_uvs: bool = False,
) -> None:
    """The object's look; ``generated_uvs``: its visual mesh is an OBJ with box-projected UVs (pybullet_mesh),
    on which random also draws a procedural texture for half the objects (from ``rng2``)."""
    kind = kind_of("appearance", kind, rng2)
    if kind == "random":
        if not _has_texture(obj.mesh_path):
            colour = [*(0.2 + 0.8 * rng.random(3)), 1.0]  # always drawn, so the other draws keep their order
            if generated_uvs and rng2.random() < 0.5:
                _procedural_object_texture(p, cid, body, rng2, tmp)
            else:
                p.changeVisualShape(body, -1, rgbaColor=colour, physicsClientId=cid)
    elif kind == "flat":
        p.changeVisualShape(
            body, -1, textureUniqueId=white, rgbaColor=[*(0.15 + 0.85 * rng2.random(3)), 1.0], physicsClientId=cid
        )
    elif kind == "grey":
        g = float(rng2.uniform(0.3, 0.95))
        p.changeVisualShape(body, -1, textureUniqueId=white, rgbaColor=[g, g, g, 1.0], physicsClientId=cid)
    elif kind == "texture":
        _procedural_object_texture(p, cid, body, rng2, tmp)
    # "material": the mesh as its files describe it


def _procedural_object_texture(p, cid: int, body: int, rng: np.random.Generator, tmp: Path) -> None:
    path = tmp / f"obj_{body}.png"
    _procedural_texture(rng, path, size=128)
    tex = p.loadTexture(str(path), physicsClientId=cid)
    p.changeVisualShape(body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1], physicsClientId=cid)


def _add_distractor(
    p, cid: int, kind: str, pos_z: float, cfg: SynthConfig, rng: np.random.Generator, rng2: np.random.Generator
) -> None:
    """One distractor dropped from height ``pos_z``; ``rng`` draws as the original generator did."""
    kind = kind_of("distractor_set", kind, rng2)
    n = int(rng.integers(0, 1000))
    pos = [*((rng.random(2) - 0.5) * cfg.drop_area * 1.6), pos_z]
    quat = _random_quat_xyzw(rng)
    scale = float(0.6 + 0.6 * rng.random())
    if kind == "random_urdfs":
        try:
            d = p.loadURDF(f"random_urdfs/{n:03d}/{n:03d}.urdf", pos, quat, globalScaling=scale, physicsClientId=cid)
            p.changeVisualShape(d, -1, rgbaColor=[*(0.2 + 0.8 * rng.random(3)), 1.0], physicsClientId=cid)
        except p.error:
            pass
    elif kind == "primitives":  # a box, sphere, cylinder or capsule of 3-14 cm in a random colour
        shape = int(rng2.integers(4))
        size = rng2.uniform(0.015, 0.07, 3)
        colour = [*(0.15 + 0.85 * rng2.random(3)), 1.0]
        if shape == 0:
            vis_kw = col_kw = dict(shapeType=p.GEOM_BOX, halfExtents=size.tolist())
        elif shape == 1:
            vis_kw = col_kw = dict(shapeType=p.GEOM_SPHERE, radius=float(size[0]))
        else:
            geom = p.GEOM_CYLINDER if shape == 2 else p.GEOM_CAPSULE
            vis_kw = dict(shapeType=geom, radius=float(size[0]), length=float(2 * size[1]))
            col_kw = dict(shapeType=geom, radius=float(size[0]), height=float(2 * size[1]))
        vis = p.createVisualShape(rgbaColor=colour, physicsClientId=cid, **vis_kw)
        col = p.createCollisionShape(physicsClientId=cid, **col_kw)
        p.createMultiBody(0.05, col, vis, pos, quat, physicsClientId=cid)
    else:  # "meshes": a pybullet_data model scaled to 4-14 cm, in its own colours
        urdf = DISTRACTOR_MESHES[rng2.integers(len(DISTRACTOR_MESHES))]
        try:
            d = p.loadURDF(urdf, pos, quat, physicsClientId=cid)
            lo, hi = p.getAABB(d, physicsClientId=cid)
            p.removeBody(d, physicsClientId=cid)
            extent = max(float(np.max(np.subtract(hi, lo))), 1e-3)
            p.loadURDF(urdf, pos, quat, globalScaling=float(rng2.uniform(0.04, 0.14) / extent), physicsClientId=cid)
        except p.error:
            pass


def render_scene(scene_id: int, images: int, cfg: SynthConfig, objects_yaml: str, seed: int, out_dir: str) -> dict:
    """Simulate one scene and write its images; deterministic in (seed, scene_id)."""
    import pybullet as p
    import pybullet_data

    rng = np.random.default_rng([seed, scene_id])  # the default config's draws, in a fixed order
    rng2 = np.random.default_rng([seed, scene_id, 1])  # the other options' draws
    objects = load_object_set(objects_yaml)
    scene_dir = Path(out_dir) / cfg.split / f"{scene_id:06d}"
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    cid = p.connect(p.DIRECT)
    t_start = time.perf_counter()
    try:
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        plane = p.loadURDF("plane.urdf", physicsClientId=cid)
        with tempfile.TemporaryDirectory() as tmp_name:
            tmp = Path(tmp_name)
            _set_floor(p, cid, plane, cfg.floor, rng, rng2, tmp)
            white = _white_texture(p, cid, tmp)
            lo, hi = cfg.objects_per_scene
            n_obj = int(rng.integers(min(lo, len(objects)), min(hi, len(objects)) + 1))
            chosen = [objects[i] for i in sorted(rng.choice(len(objects), n_obj, replace=False))]
            if cfg.extra_instances[1] > 0:  # drawn only then: scenes without them render as they always have
                n_extra = int(rng.integers(cfg.extra_instances[0], cfg.extra_instances[1] + 1))
                chosen += [chosen[i] for i in rng.choice(len(chosen), n_extra)]
            bodies: list[tuple[int, ObjectModel]] = []
            for k, obj in enumerate(chosen):
                # the kind first (the same rng2 draw as inside _set_appearance: nothing else draws from rng2
                # in between). An OBJ or STL renders as it always has (so do the data sets made of them);
                # a mesh pybullet cannot load gets box-projected UVs, so that textures show on it
                kind = kind_of("appearance", cfg.appearance, rng2)
                vis_file, col_file, generated_uvs = pybullet_mesh(obj)
                kw = dict(meshScale=obj.scale.tolist(), physicsClientId=cid)
                vis = p.createVisualShape(
                    p.GEOM_MESH, fileName=str(vis_file), visualFramePosition=obj.mesh_offset.tolist(), **kw
                )
                col = p.createCollisionShape(
                    p.GEOM_MESH, fileName=str(col_file), collisionFramePosition=obj.mesh_offset.tolist(), **kw
                )
                pos = [*((rng.random(2) - 0.5) * cfg.drop_area), 0.05 + 0.06 * k]
                body = p.createMultiBody(0.1, col, vis, pos, _random_quat_xyzw(rng), physicsClientId=cid)
                _set_appearance(p, cid, body, obj, kind, rng, rng2, tmp, white, generated_uvs)
                bodies.append((body, obj))
            lo, hi = cfg.distractors
            for k in range(int(rng.integers(lo, hi + 1))):
                _add_distractor(p, cid, cfg.distractor_set, 0.05 + 0.06 * (k + len(bodies)), cfg, rng, rng2)
        for _ in range(480):  # 2 s at 240 Hz: everything has settled
            p.stepSimulation(physicsClientId=cid)

        poses = []
        for body, obj in bodies:
            pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=cid)
            R_m2w = np.reshape(p.getMatrixFromQuaternion(quat), (3, 3))  # quat is xyzw; rows of R
            poses.append((body, obj, R_m2w, np.asarray(pos)))
        centre = np.mean([pos for *_, pos in poses], axis=0) if poses else np.zeros(3)

        cameras, gts, infos = {}, {}, {}
        K = scene_camera_K(cfg, rng2)
        proj = projection_matrix(cfg, K)
        path = None  # a trajectory's start: (az, el, dist, target), drawn with the first image's view
        for im_id in range(images):
            if cfg.trajectory == "none" or path is None:
                az = rng.uniform(0, 2 * math.pi)
                el = math.radians(rng.uniform(*cfg.elevation_deg))
                dist = rng.uniform(*cfg.distance)
                target = centre + np.array([*(rng.normal(0, 0.02, 2)), 0.0])
                light = rng.normal(size=3)
                light[2] = abs(light[2]) + 0.5
                lighting = dict(
                    lightDirection=(light / np.linalg.norm(light)).tolist(),
                    lightColor=(cfg.light_colour_min + (1 - cfg.light_colour_min) * rng.random(3)).tolist(),
                    lightDistance=2.0,
                    lightAmbientCoeff=float(rng.uniform(*cfg.ambient)),
                    lightDiffuseCoeff=float(rng.uniform(*cfg.diffuse)),
                    lightSpecularCoeff=float(rng.uniform(*cfg.specular)),
                    shadow=int(rng.integers(cfg.shadow[0], cfg.shadow[1] + 1)),
                )
                path = [az, el, dist, target, np.zeros(3), np.zeros(3)]
            az, el, dist, target = camera_on_path(cfg, path, im_id, rng2)
            eye = target + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
            if cfg.trajectory == "handheld":
                eye = eye + path[4]
            R_w2c, t_w2c = look_at(eye, target)
            img = p.getCameraImage(
                cfg.width,
                cfg.height,
                view_matrix(R_w2c, t_w2c),
                proj,
                renderer=p.ER_TINY_RENDERER,
                physicsClientId=cid,
                **lighting,
            )
            rgb = np.reshape(np.asarray(img[2], dtype=np.uint8), (cfg.height, cfg.width, 4))[..., :3]
            depth = depth_from_buffer(np.reshape(np.asarray(img[3], dtype=np.float32), (cfg.height, cfg.width)), cfg)
            seg = np.reshape(np.asarray(img[4], dtype=np.int64), (cfg.height, cfg.width))
            depth_out = noisy_depth(depth, cfg, rng, rng2, rgb, float(K[0, 0]))
            cv2.imwrite(str(scene_dir / "rgb" / f"{im_id:06d}.png"), np.ascontiguousarray(rgb[..., ::-1]))
            save_depth_m(scene_dir / "depth" / f"{im_id:06d}.png", depth_out, cfg.depth_scale)
            cameras[im_id] = Camera(K, cfg.depth_scale, R_w2c, t_w2c)
            gts[im_id], infos[im_id] = [], []
            for gt_idx, (body, obj, R_m2w, t_m2w) in enumerate(poses):
                R_m2c = R_w2c @ R_m2w
                t_m2c = R_w2c @ t_m2w + t_w2c
                gts[im_id].append(GtPose(obj.obj_id, R_m2c, t_m2c))
                visib = seg == body
                # Rasterised silhouette: fillConvexPoly also sets pixels its edges merely touch, a
                # ~1 px band the renderer (pixel-centre sampling) leaves out. Eroding by that band
                # and adding the rendered pixels keeps a fully visible object at visib_fract ~1.
                raster = rasterise_mask(obj.vertices @ R_m2c.T + t_m2c, obj.faces, K, cfg.width, cfg.height)
                full = cv2.erode(raster.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) | visib
                cv2.imwrite(str(scene_dir / "mask" / f"{im_id:06d}_{gt_idx:06d}.png"), full.astype(np.uint8) * 255)
                cv2.imwrite(
                    str(scene_dir / "mask_visib" / f"{im_id:06d}_{gt_idx:06d}.png"), visib.astype(np.uint8) * 255
                )
                infos[im_id].append(_gt_info(full, visib, depth_out > 0))
        save_scene_camera(scene_dir / "scene_camera.json", cameras)
        save_scene_gt(scene_dir / "scene_gt.json", gts)
        save_scene_gt_info(scene_dir / "scene_gt_info.json", infos)
    finally:
        p.disconnect(physicsClientId=cid)
    return {"scene_id": scene_id, "images": images, "seconds": time.perf_counter() - t_start}


def _bbox(mask: np.ndarray) -> list[int]:
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def _gt_info(full: np.ndarray, visib: np.ndarray, valid_depth: np.ndarray) -> dict:
    n_all = int(full.sum())
    n_visib = int(visib.sum())
    return {
        "bbox_obj": _bbox(full),
        "bbox_visib": _bbox(visib),
        "px_count_all": n_all,
        "px_count_valid": int((full & valid_depth).sum()),
        "px_count_visib": n_visib,
        "visib_fract": float(n_visib / n_all) if n_all else 0.0,
    }


def _render_job(args):
    return render_scene(*args)


def generate(
    objects_yaml: str | Path,
    out: str | Path,
    scenes: int,
    images_per_scene: int,
    seed: int = 0,
    workers: int | None = None,
    cfg: SynthConfig = SynthConfig(),
    progress: bool = True,
    first_scene: int = 0,
) -> dict:
    """Write a BOP dataset: models (mm) + models_info, and scenes first_scene .. first_scene + scenes - 1.

    A scene depends on (seed, scene id) alone, so a dataset grows by later calls with a
    larger ``first_scene`` and the same seed and config.
    """
    out = Path(out)
    objects = load_object_set(objects_yaml)
    for o in objects:
        save_model_ply(out / "models" / f"obj_{o.obj_id:06d}.ply", o.vertices, o.faces)
    save_models_info(out / "models" / "models_info.json", objects)
    (out / "camera.json").write_text(
        json.dumps(  # nominal; scene_camera.json has each image's K
            {
                "cx": cfg.cx,
                "cy": cfg.cy,
                "fx": cfg.fx,
                "fy": cfg.fy,
                "width": cfg.width,
                "height": cfg.height,
                "depth_scale": cfg.depth_scale,
            },
            indent=1,
        )
        + "\n"
    )
    jobs = [
        (s, images_per_scene, cfg, str(objects_yaml), seed, str(out)) for s in range(first_scene, first_scene + scenes)
    ]
    workers = max(1, min(workers or os.cpu_count() or 1, scenes))
    t0 = time.perf_counter()
    from tqdm import tqdm

    bar = tqdm(total=scenes, desc="synth scenes", unit="scene", disable=not progress)
    if workers == 1:
        for job in jobs:
            _render_job(job)
            bar.update()
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers) as pool:
            for _ in pool.imap_unordered(_render_job, jobs):
                bar.update()
    bar.close()
    seconds = time.perf_counter() - t0
    stats = {
        "scenes": scenes,
        "images": scenes * images_per_scene,
        "workers": workers,
        "seconds": seconds,
        "fps": scenes * images_per_scene / seconds if seconds > 0 else None,
        "seed": seed,
        "config": asdict(cfg),
        "first_scene": first_scene,
    }
    (out / f"synth_stats_{cfg.split}.json").write_text(json.dumps(stats, indent=1) + "\n")
    return stats
