"""Synthetic RGB-D scenes of the user's objects, written as a BOP dataset (pybullet, CPU).

Per scene: pybullet physics drops a random subset of the object set and random
distractors onto a plane with a texture; per image, a camera on the upper hemisphere
around the pile, random lighting, TinyRenderer for RGB, depth and the visible-object
segmentation.

Every way a user's data can differ from the training data is a ``SynthConfig`` field,
so the same generator makes the training data, widely randomised training data and
the shifted test splits of the robustness suite (``config/robustness_suite.yaml``,
docs/robustness.md): camera intrinsics (``focal``, ``principal_offset``, image size),
``distance`` / ``elevation_deg``, object ``appearance``, ``distractor_set``, ``floor``,
lighting ranges, ``depth_model`` / ``depth_holes``, and clutter (``objects_per_scene``,
``distractors``, ``drop_area``). Each categorical field also takes ``mixed``: a random
choice per scene or object among the kinds listed for it.

Determinism: a scene depends on (seed, scene id) only. Two random streams: the first draws
what the default config varies, always in the same order; the second draws what the other
options vary. So the default config's scenes stay the same whichever options exist (a test
pins one).

Meshes: pybullet loads OBJ and STL files as they are. Any other format trimesh reads (PLY, ...)
is rendered from an OBJ with the file's own vertices and units (so ``scale`` and the model-frame
offset apply to it as to the source) and box-projected texture coordinates, a texture repeating
every ``UV_TILE_M``; it is written once per mesh file and scale into ``MESH_CACHE_DIR`` and
reused from there. Its collision shape is the mesh's convex hull. (``pybullet_mesh(uvs=True)``
gives an OBJ or STL without texture coordinates such an OBJ as its visual shape; scenes do not
use it, so that data sets of OBJ meshes render as they always have.) On a mesh with generated UVs, ``texture``
shows a procedural texture and ``random`` gives each object either a random flat colour or a
random procedural texture; untextured OBJ and STL meshes take a flat colour under ``random``.

Camera model: TinyRenderer is one pixel row off an ideal pinhole camera (measured:
docs/data.md), so the OpenGL projection is built with cy + 1; the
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

APPEARANCES = ("random", "material", "flat", "texture", "grey")
DISTRACTOR_SETS = ("random_urdfs", "primitives", "meshes")
FLOORS = ("procedural", "flat", "images")
DEPTH_MODELS = ("none", "gaussian", "structured_light", "tof")
TRAJECTORIES = ("none", "orbit", "approach", "handheld")
# What ``mixed`` draws from: the kinds of widely randomised training data. "meshes" and
# "images" are left out on purpose, so that the suite's distractor and floor splits show
# families no training set of this package has seen.
MIXED = {
    "appearance": APPEARANCES,
    "distractor_set": ("random_urdfs", "primitives"),
    "floor": ("procedural", "flat"),
    "depth_model": DEPTH_MODELS,
}


def _kind(field: str, value: str, rng: np.random.Generator) -> str:
    """``value``, or for "mixed" one of MIXED[field] drawn from ``rng``."""
    return MIXED[field][rng.integers(len(MIXED[field]))] if value == "mixed" else value


# pybullet_data models used as the "meshes" distractors, scaled to 4-14 cm (none is a demo object)
DISTRACTOR_MESHES = (
    "soccerball.urdf",
    "cube.urdf",
    "block.urdf",
    "domino/domino.urdf",
    "sphere2red.urdf",
    "tray/traybox.urdf",
    "r2d2.urdf",
    "cube_small.urdf",
    "sphere_small.urdf",
    "table/table.urdf",
    "samurai.urdf",
    "racecar/racecar.urdf",
)
# pybullet_data images used by floor "images"
FLOOR_IMAGES = (
    "table/table.png",
    "tray/tray.jpg",
    "domino/domino.jpg",
    "checker_grid.jpg",
    "laikago/laikago_tex.jpg",
    "roboschool/models_outdoor/stadium/stadium_grass.jpg",
    "racecar/meshes/wheel.jpg",
    "uvmap.png",
    "colors16.png",
    "tex256.png",
    "jenga/jenga.png",
    "duckCM.png",
)


@dataclass(frozen=True)
class SynthConfig:
    width: int = 640
    height: int = 480
    fx: float = 600.0
    fy: float = 600.0
    cx: float = 319.5
    cy: float = 239.5
    # per scene, when set: focal length drawn from this range [px] (fx = fy), and the principal
    # point moved by up to this many pixels from (cx, cy) in each direction
    focal: tuple[float, float] | None = None
    principal_offset: float = 0.0
    distance: tuple[float, float] = (0.45, 0.85)  # camera to pile centre [m]
    elevation_deg: tuple[float, float] = (25.0, 80.0)
    objects_per_scene: tuple[int, int] = (3, 8)  # drawn from the set, one instance each
    distractors: tuple[int, int] = (1, 4)
    drop_area: float = 0.25  # side of the square the objects are dropped over [m]
    # per object: random = a random flat colour for untextured meshes (for meshes with generated UVs,
    # see pybullet_mesh: a flat colour or a procedural texture, half and half), textured ones keep their
    # texture; material = the mesh's own material or texture (untextured meshes render white/grey);
    # flat = a random flat colour for every object; texture = a random procedural texture;
    # grey = a random grey; mixed = one of these per object
    appearance: str = "random"
    distractor_set: str = "random_urdfs"  # random_urdfs | primitives | meshes | mixed (per distractor)
    floor: str = "procedural"  # procedural | flat | images (pybullet_data pictures) | mixed (per scene)
    ambient: tuple[float, float] = (0.3, 0.7)  # lighting coefficients, drawn per image
    diffuse: tuple[float, float] = (0.4, 0.8)
    specular: tuple[float, float] = (0.0, 0.3)
    light_colour_min: float = 0.7  # each RGB channel of the light's colour in [this, 1]
    shadow: tuple[int, int] = (0, 1)  # shadows off/on, drawn per image from this range
    # none; gaussian = z-dependent noise (~1 mm at 0.5 m); structured_light = disparity quantised to
    # 1/8 px with noise, and the projector's shadow beside depth edges missing; tof = noise growing
    # with depth and darker surfaces, mixed pixels at depth edges; mixed = one of them per image
    depth_model: str = "none"
    depth_noise_scale: float = 1.0  # multiplies the depth model's noise
    depth_holes: float = 0.0  # fraction of pixels zeroed, plus holes at depth edges when > 0
    depth_scale: float = 0.1  # BOP depth png units: 0.1 mm
    near: float = 0.05
    far: float = 5.0
    split: str = "train"
    # camera motion within a scene, its images taken at ``frame_rate`` Hz (a sequence): none = a random view per
    # image; orbit = about the pile at ``orbit_deg_s``; approach = towards it at ``approach_m_s``; handheld = a
    # still view with a hand's drift (a random walk of ``handheld_mm`` per frame in position and aim). One light
    # for the whole sequence; the sensor noise is fresh per image.
    trajectory: str = "none"
    frame_rate: float = 30.0
    orbit_deg_s: float = 20.0
    approach_m_s: float = 0.1
    handheld_mm: float = 0.5

    def __post_init__(self):
        for name, kinds in (
            ("appearance", APPEARANCES),
            ("distractor_set", DISTRACTOR_SETS),
            ("floor", FLOORS),
            ("depth_model", DEPTH_MODELS),
        ):
            value = getattr(self, name)
            if value not in (*kinds, "mixed"):
                raise ValueError(f"SynthConfig.{name} must be one of {(*kinds, 'mixed')}, got {value!r}")
        if self.trajectory not in TRAJECTORIES:
            raise ValueError(f"SynthConfig.trajectory must be one of {TRAJECTORIES}, got {self.trajectory!r}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def synth_config(**overrides) -> SynthConfig:
    """A SynthConfig from plain values (YAML, JSON, flags): lists become the tuples the fields hold, and
    another image size without a principal point puts it at the new image's centre."""
    fields = SynthConfig.__dataclass_fields__
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise ValueError(f"unknown SynthConfig fields {unknown}; known: {sorted(fields)}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    for size, centre in (("width", "cx"), ("height", "cy")):
        if size in values and centre not in values:
            values[centre] = (values[size] - 1) / 2
    return SynthConfig(**values)


def scene_camera_K(cfg: SynthConfig, rng: np.random.Generator) -> np.ndarray:
    """The scene's intrinsics: cfg's, or drawn from its ``focal`` / ``principal_offset`` ranges."""
    K = cfg.K
    if cfg.focal is not None:
        K[0, 0] = K[1, 1] = rng.uniform(*cfg.focal)
    if cfg.principal_offset > 0:
        K[:2, 2] += rng.uniform(-cfg.principal_offset, cfg.principal_offset, 2)
    return K


def projection_matrix(cfg: SynthConfig, K: np.ndarray | None = None) -> list[float]:
    """OpenGL projection of the pinhole K (default cfg.K), with TinyRenderer's one-row offset (cy + 1)."""
    K = cfg.K if K is None else K
    W, H, n, f = cfg.width, cfg.height, cfg.near, cfg.far
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2] + 1.0
    P = np.array(
        [
            [2 * fx / W, 0.0, 1 - 2 * cx / W, 0.0],
            [0.0, 2 * fy / H, 2 * cy / H - 1, 0.0],
            [0.0, 0.0, -(f + n) / (f - n), -2 * f * n / (f - n)],
            [0.0, 0.0, -1.0, 0.0],
        ]
    )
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
    """An OBJ whose material has a diffuse texture map (the mesh's own texture)."""
    if mesh_path.suffix.lower() != ".obj":
        return False
    try:
        text = mesh_path.read_text(errors="ignore")
    except OSError:
        return False
    for line in text.splitlines():
        if line.startswith("mtllib"):
            mtl = mesh_path.parent / line.split(maxsplit=1)[1].strip()
            return mtl.exists() and "map_Kd" in mtl.read_text(errors="ignore")
    return False


# mesh files pybullet's GEOM_MESH loads; any other (PLY, OFF, GLB, ...) is converted to an OBJ
NATIVE_MESH_SUFFIXES = (".obj", ".stl")
UV_TILE_M = 0.08  # a procedural texture repeats every 8 cm on a mesh with generated UVs
MESH_CACHE_DIR = Path(tempfile.gettempdir()) / "rgbd_pose_mesh_cache"
_UV_OBJ_VERSION = 1  # part of the cache key: a change to the written OBJ invalidates old files
_uv_obj_cache: dict[tuple, Path] = {}


def _has_uvs(mesh_path: Path) -> bool:
    """An OBJ with texture coordinates (``vt`` lines)."""
    if mesh_path.suffix.lower() != ".obj":
        return False
    try:
        with mesh_path.open("rb") as f:
            return any(line.startswith(b"vt ") for line in f)
    except OSError:
        return False


def box_uvs(vertices: np.ndarray, faces: np.ndarray, tile: float = UV_TILE_M) -> np.ndarray:
    """Box (tri-planar) texture coordinates, F x 3 x 2: each face projected along its normal's dominant axis.

    ``vertices`` are in metres, so a texture repeats every ``tile`` metres on every object; all
    coordinates are >= 0 (measured from the mesh's bounding-box corner)."""
    v = vertices - vertices.min(0)
    tri = v[faces]  # F x 3 x 3
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    other = np.array([[1, 2], [0, 2], [0, 1]])[np.abs(normal).argmax(1)]  # the axes other than the normal's largest
    uv = np.take_along_axis(tri, np.broadcast_to(other[:, None, :], (len(faces), 3, 2)), axis=2)
    return uv / tile


def write_uv_obj(path: Path, vertices: np.ndarray, faces: np.ndarray, uvs: np.ndarray) -> None:
    """A Wavefront OBJ of the mesh with per-face-corner texture coordinates (``f v/vt``); the vertices
    are written as given (17 significant digits: they read back to the same doubles)."""
    n_f = len(faces)
    vt = np.arange(1, 3 * n_f + 1).reshape(n_f, 3)
    corners = np.stack([faces + 1, vt], 2).reshape(-1)  # v/vt of each corner, 1-based
    text = "".join(
        (
            "# box-projected texture coordinates, written by rgbd_pose synth\n",
            ("v %.17g %.17g %.17g\n" * len(vertices)) % tuple(np.asarray(vertices, np.float64).reshape(-1)),
            ("vt %.6f %.6f\n" * (3 * n_f)) % tuple(uvs.reshape(-1)),
            ("f %d/%d %d/%d %d/%d\n" * n_f) % tuple(corners.tolist()),
        )
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    part = path.with_name(f"{path.name}.{os.getpid()}.part")
    part.write_text(text)
    os.replace(part, path)  # atomic: worker processes may write the same file at once


def uv_obj(mesh_path: Path, scale: np.ndarray) -> Path:
    """An OBJ of ``mesh_path`` (any format trimesh reads) with box-projected UVs, in the mesh's own units
    and vertices, so meshScale and the model-frame offset apply to it as to the source. Written once per
    (file, mtime, size, scale) into MESH_CACHE_DIR and reused from there by every later scene and process."""
    st = mesh_path.stat()
    key = (str(mesh_path.resolve()), st.st_mtime_ns, st.st_size, tuple(float(s) for s in scale), _UV_OBJ_VERSION)
    cached = _uv_obj_cache.get(key)
    if cached is not None and cached.exists():
        return cached
    import hashlib

    import trimesh

    digest = hashlib.sha1(repr(key).encode()).hexdigest()[:16]
    out = MESH_CACHE_DIR / f"{mesh_path.stem}_{digest}.obj"
    if not out.exists():
        mesh = trimesh.load(str(mesh_path), force="mesh", process=False)  # as load_mesh reads it
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64)
        write_uv_obj(out, vertices, faces, box_uvs(vertices * np.asarray(scale, np.float64), faces))
    _uv_obj_cache[key] = out
    return out


def pybullet_mesh(obj: ObjectModel, uvs: bool = False) -> tuple[Path, Path, bool]:
    """(visual file, collision file, whether the visual file has generated UVs) for ``obj``'s pybullet shapes.

    An OBJ or STL is loaded as it is; with ``uvs`` (a texture is wanted) one without texture coordinates
    gets an OBJ with box-projected UVs for its visual shape and keeps its own file for collision. Any
    other format (PLY, ...) becomes such an OBJ for both shapes: a dynamic body's collision shape is then
    the mesh's convex hull (an OBJ's collision shape is a convex hull per object in the file)."""
    path = obj.mesh_path
    if path.suffix.lower() in NATIVE_MESH_SUFFIXES:
        if not uvs or _has_uvs(path):
            return path, path, False
        return uv_obj(path, obj.scale), path, True
    converted = uv_obj(path, obj.scale)
    return converted, converted, True


def _random_quat_xyzw(rng: np.random.Generator) -> list[float]:
    q = rng.normal(size=4)
    return (q / np.linalg.norm(q)).tolist()


def _noisy_depth(
    depth: np.ndarray, cfg: SynthConfig, rng: np.random.Generator, rng2: np.random.Generator, rgb: np.ndarray, fx: float
) -> np.ndarray:
    """The sensor's depth: ``rng`` draws what the original generator drew (gaussian, holes), ``rng2`` the rest."""
    out = depth.copy()
    model = _kind("depth_model", cfg.depth_model, rng2)
    k = cfg.depth_noise_scale
    if model == "gaussian":
        sigma = 0.004 * k * out**2  # ~1 mm at 0.5 m, ~4 mm at 1 m (structured-light-like)
        out += rng.normal(size=out.shape).astype(np.float32) * sigma.astype(np.float32)
    elif model == "structured_light":
        out = _structured_light(out, rng2, fx, k)
    elif model == "tof":
        out = _time_of_flight(out, rng2, rgb, k)
    if cfg.depth_holes > 0:
        out[rng.random(out.shape) < cfg.depth_holes] = 0.0
        edges = cv2.Canny((np.clip(depth, 0, 2.55) * 100).astype(np.uint8), 5, 15) > 0
        out[edges & (rng.random(out.shape) < 0.5)] = 0.0
    return out


def _structured_light(
    depth: np.ndarray, rng: np.random.Generator, fx: float, k: float, baseline: float = 0.05
) -> np.ndarray:
    """A stereo / projector sensor: disparity noise and 1/8 px quantisation, the projector's shadow missing.

    Depth z <-> disparity d = fx * b / z. Noise of 0.08 px (x k) on d gives ~1 mm at 0.5 m with
    fx 600 and grows with z^2; a pixel is missing where a surface in front of it, up to the
    disparity change to the right, hides it from a projector ``baseline`` to the right: a band left of
    each near object's left edge, as wide as the disparity jump.
    """
    valid = depth > 0
    d0 = np.where(valid, fx * baseline / np.maximum(depth, 1e-6), 0.0)
    disp = np.round((d0 + rng.normal(0.0, 0.08 * k, depth.shape) * valid) * 8) / 8
    out = np.where(valid & (disp > 0), fx * baseline / np.maximum(disp, 1e-6), 0.0).astype(np.float32)
    # projector shadow: pixel x is occluded when some pixel x + j is nearer by enough that its
    # disparity exceeds this pixel's by j
    shadow = np.zeros(depth.shape, bool)
    jump = d0.max(initial=0) - d0[valid].min(initial=0) if valid.any() else 0.0
    for j in range(1, int(min(64, math.ceil(jump))) + 1):  # the widest a shadow can be
        nb = np.zeros_like(d0)
        nb[:, :-j] = d0[:, j:]
        shadow |= nb - d0 > j
    out[shadow] = 0.0
    out[rng.random(depth.shape) < 0.003 * k] = 0.0  # speckle dropouts
    return out


def _time_of_flight(depth: np.ndarray, rng: np.random.Generator, rgb: np.ndarray, k: float) -> np.ndarray:
    """A ToF sensor: noise growing with depth and falling with the surface's brightness, mixed edge pixels."""
    valid = depth > 0
    bright = rgb.mean(-1) / 255.0
    sigma = k * (0.001 + 0.002 * depth) / np.sqrt(np.clip(bright, 0.05, 1.0))
    out = depth + rng.normal(size=depth.shape) * sigma
    # flying pixels: at a depth edge a pixel sees both surfaces and reports a depth between them
    edges = cv2.Canny((np.clip(depth, 0, 2.55) * 100).astype(np.uint8), 5, 15) > 0
    edges = cv2.dilate(edges.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    near = cv2.erode(np.where(valid, depth, 100.0).astype(np.float32), np.ones((5, 5), np.uint8))
    far = cv2.dilate(depth.astype(np.float32), np.ones((5, 5), np.uint8))
    w = rng.random(depth.shape)
    mixed = edges & (rng.random(depth.shape) < 0.5)
    out[mixed] = (w * near + (1 - w) * far)[mixed]
    out[bright < 0.04] = 0.0  # too little light comes back from black surfaces
    return np.where(valid, out, 0.0).astype(np.float32)


def _white_texture(p, cid: int, tmp: Path) -> int:
    path = tmp / "white.png"
    cv2.imwrite(str(path), np.full((4, 4, 3), 255, np.uint8))
    return p.loadTexture(str(path), physicsClientId=cid)


def _set_floor(
    p, cid: int, plane: int, kind: str, rng: np.random.Generator, rng2: np.random.Generator, tmp: Path
) -> None:
    kind = _kind("floor", kind, rng2)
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
    kind = _kind("appearance", kind, rng2)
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
    kind = _kind("distractor_set", kind, rng2)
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
            bodies: list[tuple[int, ObjectModel]] = []
            for k, obj in enumerate(chosen):
                # the kind first (the same rng2 draw as inside _set_appearance: nothing else draws from rng2
                # in between). An OBJ or STL renders as it always has (so do the data sets made of them);
                # a mesh pybullet cannot load gets box-projected UVs, so that textures show on it
                kind = _kind("appearance", cfg.appearance, rng2)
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
            depth_out = _noisy_depth(depth, cfg, rng, rng2, rgb, float(K[0, 0]))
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


def camera_on_path(cfg: SynthConfig, path: list, im_id: int, rng: np.random.Generator):
    """(azimuth, elevation [rad], distance [m], target (3,)) of image ``im_id`` of a sequence that starts at
    ``path`` = [az, el, dist, target, eye drift, target drift] (the drifts: handheld's random walk, updated in
    place). ``trajectory`` none: the start itself."""
    az, el, dist, target = path[0], path[1], path[2], path[3]
    t = im_id / cfg.frame_rate
    if cfg.trajectory == "orbit":
        az = az + math.radians(cfg.orbit_deg_s) * t
    elif cfg.trajectory == "approach":
        dist = max(0.3, dist - cfg.approach_m_s * t)
    elif cfg.trajectory == "handheld" and im_id > 0:
        path[4] += rng.normal(0, cfg.handheld_mm / 1000, 3)
        path[5] += rng.normal(0, cfg.handheld_mm / 1000, 3)
    return az, el, dist, target + path[5]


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
