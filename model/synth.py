"""Synthetic RGB-D scenes of the user's objects, written as a BOP dataset (pybullet, CPU).

Per scene: pybullet physics drops a random subset of the object set and random
distractors onto a plane with a procedural texture; per image, a camera on the
upper hemisphere around the pile (distance range configurable), random lighting,
TinyRenderer at 640 x 480 for RGB, depth and the visible-object segmentation.

Camera model: TinyRenderer is one pixel row off an ideal pinhole camera (measured,
../shared/docs/environment.md), so the OpenGL projection is built with cy + 1; the
depth error against ray-plane intersection is then ~0.003 mm instead of ~1 mm.
The full (unoccluded) mask is rasterised from the posed mesh with the same K; the
visible mask comes from the renderer's segmentation buffer.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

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
from .objects import ObjectModel, load_object_set


@dataclass(frozen=True)
class SynthConfig:
    width: int = 640
    height: int = 480
    fx: float = 600.0
    fy: float = 600.0
    cx: float = 319.5
    cy: float = 239.5
    distance: tuple[float, float] = (0.45, 0.85)  # camera to pile centre [m]
    elevation_deg: tuple[float, float] = (25.0, 80.0)
    objects_per_scene: tuple[int, int] = (3, 8)  # drawn from the set, one instance each
    distractors: tuple[int, int] = (1, 4)
    drop_area: float = 0.25  # side of the square the objects are dropped over [m]
    depth_noise: bool = False  # z-dependent Gaussian noise, ~1 mm at 0.5 m
    depth_holes: float = 0.0  # fraction of pixels zeroed, plus holes at depth edges when > 0
    depth_scale: float = 0.1  # BOP depth png units: 0.1 mm
    near: float = 0.05
    far: float = 5.0
    split: str = "train"

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def projection_matrix(cfg: SynthConfig) -> list[float]:
    """OpenGL projection of the pinhole K, with TinyRenderer's one-row offset (cy + 1)."""
    W, H, n, f = cfg.width, cfg.height, cfg.near, cfg.far
    cy = cfg.cy + 1.0
    P = np.array([
        [2 * cfg.fx / W, 0.0, 1 - 2 * cfg.cx / W, 0.0],
        [0.0, 2 * cfg.fy / H, 2 * cy / H - 1, 0.0],
        [0.0, 0.0, -(f + n) / (f - n), -2 * f * n / (f - n)],
        [0.0, 0.0, -1.0, 0.0],
    ])  # fmt: skip
    return P.T.reshape(-1).tolist()  # column-major


def look_at(eye: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R_w2c, t_w2c) of an optical-frame camera (x right, y down, z forward), world z up."""
    fwd = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R_w2c = np.stack([right, down, fwd], 0)
    return R_w2c, -R_w2c @ eye


def view_matrix(R_w2c: np.ndarray, t_w2c: np.ndarray) -> list[float]:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_w2c, t_w2c
    return (np.diag([1.0, -1.0, -1.0, 1.0]) @ T).T.reshape(-1).tolist()  # OpenGL camera looks down -z


def depth_from_buffer(buf: np.ndarray, cfg: SynthConfig) -> np.ndarray:
    n, f = cfg.near, cfg.far
    return (f * n / (f - (f - n) * buf)).astype(np.float32)


def rasterise_mask(vertices_cam: np.ndarray, faces: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Silhouette of a posed mesh: union of its projected triangles (all in front of the camera)."""
    z = vertices_cam[:, 2]
    uv = np.stack([K[0, 0] * vertices_cam[:, 0] / z + K[0, 2], K[1, 1] * vertices_cam[:, 1] / z + K[1, 2]], 1)
    front = (z[faces] > 1e-3).all(1)
    tris = np.round(uv[faces[front]] * 16).astype(np.int32)  # 4 bits of sub-pixel precision
    mask = np.zeros((height, width), np.uint8)
    for tri in tris:  # one call per triangle: fillPoly on many overlapping ones would apply even-odd
        cv2.fillConvexPoly(mask, tri, 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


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


def _has_texture(mesh_path: Path) -> bool:
    try:
        text = mesh_path.read_text(errors="ignore")
    except OSError:
        return False
    for line in text.splitlines():
        if line.startswith("mtllib"):
            mtl = mesh_path.parent / line.split(maxsplit=1)[1].strip()
            return mtl.exists() and "map_Kd" in mtl.read_text(errors="ignore")
    return False


def _random_quat_xyzw(rng: np.random.Generator) -> list[float]:
    q = rng.normal(size=4)
    return (q / np.linalg.norm(q)).tolist()


def _noisy_depth(depth: np.ndarray, cfg: SynthConfig, rng: np.random.Generator) -> np.ndarray:
    out = depth.copy()
    if cfg.depth_noise:
        sigma = 0.004 * out**2  # ~1 mm at 0.5 m, ~4 mm at 1 m (structured-light-like)
        out += rng.normal(size=out.shape).astype(np.float32) * sigma.astype(np.float32)
    if cfg.depth_holes > 0:
        out[rng.random(out.shape) < cfg.depth_holes] = 0.0
        edges = cv2.Canny((np.clip(depth, 0, 2.55) * 100).astype(np.uint8), 5, 15) > 0
        out[edges & (rng.random(out.shape) < 0.5)] = 0.0
    return out


def render_scene(scene_id: int, images: int, cfg: SynthConfig, objects_yaml: str, seed: int, out_dir: str) -> dict:
    """Simulate one scene and write its images; deterministic in (seed, scene_id)."""
    import pybullet as p
    import pybullet_data

    rng = np.random.default_rng([seed, scene_id])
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
        with tempfile.TemporaryDirectory() as tmp:
            tex_path = Path(tmp) / "plane.png"
            _procedural_texture(rng, tex_path)
            tex = p.loadTexture(str(tex_path), physicsClientId=cid)
            p.changeVisualShape(plane, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1], physicsClientId=cid)

        lo, hi = cfg.objects_per_scene
        n_obj = int(rng.integers(min(lo, len(objects)), min(hi, len(objects)) + 1))
        chosen = [objects[i] for i in sorted(rng.choice(len(objects), n_obj, replace=False))]
        bodies: list[tuple[int, ObjectModel]] = []
        for k, obj in enumerate(chosen):
            kw = dict(fileName=str(obj.mesh_path), meshScale=obj.scale.tolist(), physicsClientId=cid)
            vis = p.createVisualShape(p.GEOM_MESH, visualFramePosition=obj.mesh_offset.tolist(), **kw)
            col = p.createCollisionShape(p.GEOM_MESH, collisionFramePosition=obj.mesh_offset.tolist(), **kw)
            pos = [*((rng.random(2) - 0.5) * cfg.drop_area), 0.05 + 0.06 * k]
            body = p.createMultiBody(0.1, col, vis, pos, _random_quat_xyzw(rng), physicsClientId=cid)
            if not _has_texture(obj.mesh_path):
                colour = [*(0.2 + 0.8 * rng.random(3)), 1.0]
                p.changeVisualShape(body, -1, rgbaColor=colour, physicsClientId=cid)
            bodies.append((body, obj))
        lo, hi = cfg.distractors
        for k in range(int(rng.integers(lo, hi + 1))):
            n = int(rng.integers(0, 1000))
            urdf = f"random_urdfs/{n:03d}/{n:03d}.urdf"
            pos = [*((rng.random(2) - 0.5) * cfg.drop_area * 1.6), 0.05 + 0.06 * (k + len(bodies))]
            try:
                d = p.loadURDF(urdf, pos, _random_quat_xyzw(rng), globalScaling=float(0.6 + 0.6 * rng.random()),
                               physicsClientId=cid)  # fmt: skip
                p.changeVisualShape(d, -1, rgbaColor=[*(0.2 + 0.8 * rng.random(3)), 1.0], physicsClientId=cid)
            except p.error:
                pass
        for _ in range(480):  # 2 s at 240 Hz: everything has settled
            p.stepSimulation(physicsClientId=cid)

        poses = []
        for body, obj in bodies:
            pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=cid)
            R_m2w = np.reshape(p.getMatrixFromQuaternion(quat), (3, 3))  # quat is xyzw; rows of R
            poses.append((body, obj, R_m2w, np.asarray(pos)))
        centre = np.mean([pos for *_, pos in poses], axis=0) if poses else np.zeros(3)

        cameras, gts, infos = {}, {}, {}
        proj = projection_matrix(cfg)
        K = cfg.K
        for im_id in range(images):
            az = rng.uniform(0, 2 * math.pi)
            el = math.radians(rng.uniform(*cfg.elevation_deg))
            dist = rng.uniform(*cfg.distance)
            target = centre + np.array([*(rng.normal(0, 0.02, 2)), 0.0])
            eye = target + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
            R_w2c, t_w2c = look_at(eye, target)
            light = rng.normal(size=3)
            light[2] = abs(light[2]) + 0.5
            img = p.getCameraImage(
                cfg.width, cfg.height, view_matrix(R_w2c, t_w2c), proj, renderer=p.ER_TINY_RENDERER,
                lightDirection=(light / np.linalg.norm(light)).tolist(),
                lightColor=(0.7 + 0.3 * rng.random(3)).tolist(), lightDistance=2.0,
                lightAmbientCoeff=float(rng.uniform(0.3, 0.7)), lightDiffuseCoeff=float(rng.uniform(0.4, 0.8)),
                lightSpecularCoeff=float(rng.uniform(0.0, 0.3)), shadow=int(rng.integers(0, 2)),
                physicsClientId=cid,
            )  # fmt: skip
            rgb = np.reshape(np.asarray(img[2], dtype=np.uint8), (cfg.height, cfg.width, 4))[..., :3]
            depth = depth_from_buffer(np.reshape(np.asarray(img[3], dtype=np.float32), (cfg.height, cfg.width)), cfg)
            seg = np.reshape(np.asarray(img[4], dtype=np.int64), (cfg.height, cfg.width))
            depth_out = _noisy_depth(depth, cfg, rng)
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
                cv2.imwrite(str(scene_dir / "mask_visib" / f"{im_id:06d}_{gt_idx:06d}.png"),
                            visib.astype(np.uint8) * 255)  # fmt: skip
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
) -> dict:
    """Write a BOP dataset: models (mm) + models_info, and ``scenes`` scenes of the split."""
    out = Path(out)
    objects = load_object_set(objects_yaml)
    for o in objects:
        save_model_ply(out / "models" / f"obj_{o.obj_id:06d}.ply", o.vertices, o.faces)
    save_models_info(out / "models" / "models_info.json", objects)
    (out / "camera.json").write_text(json.dumps(
        {"cx": cfg.cx, "cy": cfg.cy, "fx": cfg.fx, "fy": cfg.fy, "width": cfg.width, "height": cfg.height,
         "depth_scale": cfg.depth_scale}, indent=1) + "\n")  # fmt: skip
    jobs = [(s, images_per_scene, cfg, str(objects_yaml), seed, str(out)) for s in range(scenes)]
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
        "scenes": scenes, "images": scenes * images_per_scene, "workers": workers, "seconds": seconds,
        "fps": scenes * images_per_scene / seconds if seconds > 0 else None, "seed": seed, "config": asdict(cfg),
    }  # fmt: skip
    (out / "synth_stats.json").write_text(json.dumps(stats, indent=1) + "\n")
    return stats
