"""Meshes for pybullet: an OBJ or STL as it is; any other format trimesh reads (PLY, ...) through an OBJ
with the file's own vertices and units (so ``scale`` and the model-frame offset apply to it as to the
source) and box-projected texture coordinates, a texture repeating every ``UV_TILE_M``, written once
per mesh file and scale into ``MESH_CACHE_DIR``. Its collision shape is the mesh's convex hull.
``pybullet_mesh(uvs=True)`` gives an OBJ or STL without texture coordinates such an OBJ as its visual
shape; the scenes do not use it, so that data sets of OBJ meshes render as they always have."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from ..inference.objects import ObjectModel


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
