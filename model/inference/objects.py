"""Object sets: a YAML list of the user's objects (mesh, scale, symmetry) -> models in metres.

The model frame (used by published poses, exported PLYs and every metric): the mesh
scaled by ``scale``, then shifted so its axis-aligned bounding-box centre is the
origin, as BOP models are. Voting aims at this origin. Schema: docs/data.md.

Meshes that the package does not ship (a third-party object set such as YCB-Video) are
named by file name and read from a directory that the user passes (``mesh_dir``; the
commands' ``--meshes DIR``); ``resolved_object_set`` writes a copy of the YAML with
absolute mesh paths, which every later stage reads like any other object set.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
import yaml

NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")
# Continuous symmetries are sampled at this step for losses and ADD-S-style metrics.
CONTINUOUS_STEP_DEG = 10.0


class ObjectSetError(ValueError):
    """The object-set YAML is malformed; the message names the file, object and key."""


@dataclass(frozen=True, eq=False)
class ObjectModel:
    obj_id: int
    name: str
    mesh_path: Path
    vertices: np.ndarray  # V x 3 [m], model frame
    faces: np.ndarray  # F x 3
    diameter: float  # [m], largest vertex distance
    symmetries_discrete: tuple[np.ndarray, ...] = ()  # 4 x 4 [m], model frame, identity excluded
    continuous_axis: np.ndarray | None = None  # unit axis through the origin
    mesh_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))  # scaled-mesh -> model frame shift [m]
    scale: np.ndarray = field(default_factory=lambda: np.ones(3))
    # ``metric: add_s``: scored with ADD-S (and trained with the nearest-point loss) without a declared
    # symmetry, as a benchmark's protocol may ask for a nearly symmetric object (YCB-Video's clamps)
    add_s: bool = False
    # the object set's ``marker_mesh: convex_hull``: checkpoints carry the mesh's convex hull (for RViz
    # markers) instead of the mesh, for meshes that are not the package's to redistribute
    marker_hull: bool = False

    @property
    def symmetric(self) -> bool:
        """Scored with ADD-S and trained with the nearest-point loss: a declared symmetry, or ``metric: add_s``."""
        return bool(self.symmetries_discrete) or self.continuous_axis is not None or self.add_s

    def symmetry_transforms(self, step_deg: float = CONTINUOUS_STEP_DEG) -> list[np.ndarray]:
        """All symmetry transforms (4 x 4, identity first); continuous axes sampled every step_deg.

        With both kinds, every product of a turn about the axis and a discrete transform.
        """
        discrete = [np.eye(4)] + [np.asarray(s) for s in self.symmetries_discrete]
        if self.continuous_axis is None:
            return discrete
        from scipy.spatial.transform import Rotation

        out = []
        for k in range(round(360.0 / step_deg)):
            T = np.eye(4)
            T[:3, :3] = Rotation.from_rotvec(self.continuous_axis * math.radians(k * step_deg)).as_matrix()
            out += [T @ D for D in discrete]
        return out

    def marker_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """(vertices V x 3 [m], faces F x 3) that a checkpoint carries for markers: the mesh, or its convex hull."""
        if not self.marker_hull:
            return self.vertices, self.faces
        hull = trimesh.Trimesh(self.vertices, self.faces, process=False).convex_hull
        return np.asarray(hull.vertices, dtype=np.float64), np.asarray(hull.faces, dtype=np.int64)

    def sample_points(self, n: int, seed: int = 0) -> np.ndarray:
        """n points on the surface [m], model frame (area-weighted, reproducible)."""
        mesh = trimesh.Trimesh(self.vertices, self.faces, process=False)
        pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
        return np.asarray(pts, dtype=np.float32)

    def surface_distance(self, transforms, n: int = 2000, seed: int = 0) -> np.ndarray:
        """len(transforms) x n distances [m] from n surface points, each moved by a transform (4 x 4,
        model frame), to the surface (the nearest of 8n other samples): near zero for a true symmetry."""
        from scipy.spatial import cKDTree

        pts = self.sample_points(n, seed=seed).astype(np.float64)
        tree = cKDTree(self.sample_points(8 * n, seed=seed + 1))
        T = np.asarray(transforms, dtype=np.float64).reshape(-1, 4, 4)
        moved = np.einsum("kij,nj->kni", T[:, :3, :3], pts) + T[:, None, :3, 3]
        return tree.query(moved.reshape(-1, 3))[0].reshape(len(T), n)


def resolve_mesh(spec: str, base: Path, mesh_dir: Path | None = None) -> Path:
    """'pybullet_data:<path>', an absolute path, or a relative path: in ``mesh_dir`` when one is given,
    else relative to the YAML file."""
    if spec.startswith("pybullet_data:"):
        import pybullet_data

        return Path(pybullet_data.getDataPath()) / spec.split(":", 1)[1]
    path = Path(spec)
    if path.is_absolute():
        return path
    return (Path(mesh_dir) if mesh_dir is not None else base) / path


def _scale(value, where: str) -> np.ndarray:
    s = np.asarray(value, dtype=np.float64).reshape(-1)
    if s.size == 1:
        s = np.repeat(s, 3)
    if s.size != 3 or not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise ObjectSetError(f"{where}: scale must be a positive number or [sx, sy, sz], got {value!r}")
    return s


def _symmetry(value, where: str) -> tuple[tuple[np.ndarray, ...], np.ndarray | None]:
    """(discrete transforms, continuous axis) of a symmetry entry; both keys may be given, as BOP's
    models_info lists both kinds for a cylinder: turns about its axis and a half turn across it."""
    if value in (None, "none"):
        return (), None
    if not isinstance(value, dict) or not value:
        raise ObjectSetError(f"{where}: symmetry must be none or a mapping with continuous_axis and/or discrete")
    unknown = sorted(set(value) - {"continuous_axis", "discrete"})
    if unknown:
        raise ObjectSetError(f"{where}: unknown symmetry key {unknown[0]!r} (known: continuous_axis, discrete)")
    axis = None
    if "continuous_axis" in value:
        axis = np.asarray(value["continuous_axis"], dtype=np.float64)
        if axis.shape != (3,) or np.linalg.norm(axis) < 1e-9:
            raise ObjectSetError(f"{where}: continuous_axis must be 3 numbers, not all zero, got {axis.tolist()}")
        axis = axis / np.linalg.norm(axis)
    out = []
    for k, m in enumerate(value.get("discrete") or []):
        T = np.asarray(m, dtype=np.float64)
        if T.size != 16:
            raise ObjectSetError(f"{where}: discrete[{k}] needs 16 numbers (row-major 4x4), got {T.size}")
        T = T.reshape(4, 4)
        R = T[:3, :3]
        if (
            not np.allclose(R @ R.T, np.eye(3), atol=1e-6)
            or np.linalg.det(R) < 0
            or not np.allclose(T[3], [0, 0, 0, 1])
        ):
            raise ObjectSetError(f"{where}: discrete[{k}] is not a rigid transform: {T.tolist()}")
        if not np.allclose(T, np.eye(4)):
            out.append(T)
    return tuple(out), axis


def load_mesh(path: Path, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scaled vertices in the model frame (AABB centre at the origin), faces, and the applied shift."""
    mesh = trimesh.load(str(path), force="mesh", process=False)
    v = np.asarray(mesh.vertices, dtype=np.float64) * scale
    offset = -(v.min(0) + v.max(0)) / 2.0
    return v + offset, np.asarray(mesh.faces, dtype=np.int64), offset


def diameter(vertices: np.ndarray) -> float:
    """Largest distance between two vertices [m] (over the convex hull's vertices)."""
    try:
        hull = trimesh.convex.hull_points(vertices) if len(vertices) > 4 else vertices
    except Exception:  # degenerate (flat) meshes: fall back to all vertices
        hull = vertices
    hull = np.asarray(hull, dtype=np.float64)
    d = 0.0
    for i in range(0, len(hull), 512):
        d = max(d, float(np.linalg.norm(hull[i : i + 512, None] - hull[None], axis=-1).max()))
    return d


def _read(path: Path) -> dict:
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ObjectSetError(f"{path}: cannot read object set: {exc}") from exc
    if not isinstance(data, dict) or not isinstance(data.get("objects"), list) or not data["objects"]:
        raise ObjectSetError(f"{path}: expected a non-empty 'objects:' list")
    return data


def _metric(entry: dict, discrete, axis, where: str) -> bool:
    """True for ``metric: add_s``; ``add`` (or no key) scores asymmetric objects with ADD."""
    metric = entry.get("metric")
    if metric in (None, "add"):
        if metric == "add" and (discrete or axis is not None):
            raise ObjectSetError(f"{where}: metric add contradicts the declared symmetry (scored with ADD-S)")
        return False
    if metric != "add_s":
        raise ObjectSetError(f"{where}: metric must be add or add_s, got {metric!r}")
    return True


def load_object_set(
    path: str | Path, names: list[str] | None = None, mesh_dir: str | Path | None = None
) -> list[ObjectModel]:
    """Read an object-set YAML; ``names`` keeps only those objects (in file order); ``mesh_dir``: where
    relative mesh paths are (default: the YAML's directory)."""
    path = Path(path)
    data = _read(path)
    marker = data.get("marker_mesh", "mesh")
    if marker not in ("mesh", "convex_hull"):
        raise ObjectSetError(f"{path}: marker_mesh must be mesh or convex_hull, got {marker!r}")
    models, seen_ids, seen_names = [], set(), set()
    for i, entry in enumerate(data["objects"]):
        where = f"{path}: objects[{i}]"
        if not isinstance(entry, dict):
            raise ObjectSetError(f"{where}: expected a mapping, got {entry!r}")
        missing = {"id", "name", "mesh"} - set(entry)
        if missing:
            raise ObjectSetError(f"{where}: missing key(s) {sorted(missing)}")
        obj_id, name = entry["id"], entry["name"]
        if not isinstance(obj_id, int) or obj_id < 1:
            raise ObjectSetError(f"{where}: id must be a positive integer (BOP obj_id), got {obj_id!r}")
        if not isinstance(name, str) or not NAME_RE.match(name):
            raise ObjectSetError(f"{where}: name {name!r} is not topic-safe (lower case, digits, _; letter first)")
        if obj_id in seen_ids or name in seen_names:
            raise ObjectSetError(f"{where}: duplicate id {obj_id} or name {name!r}")
        seen_ids.add(obj_id)
        seen_names.add(name)
        mesh_path = resolve_mesh(str(entry["mesh"]), path.parent, mesh_dir)
        if not mesh_path.is_file():
            hint = (
                ""
                if mesh_dir is not None or Path(str(entry["mesh"])).is_absolute()
                else "; if the meshes are not next to the YAML, pass the directory that holds them (--meshes DIR)"
            )
            raise ObjectSetError(f"{where} ({name}): mesh {entry['mesh']!r} not found at {mesh_path}{hint}")
        scale = _scale(entry.get("scale", 1.0), f"{where} ({name})")
        discrete, axis = _symmetry(entry.get("symmetry", "none"), f"{where} ({name})")
        add_s = _metric(entry, discrete, axis, f"{where} ({name})")
        vertices, faces, offset = load_mesh(mesh_path, scale)
        models.append(
            ObjectModel(
                obj_id,
                name,
                mesh_path,
                vertices,
                faces,
                diameter(vertices),
                discrete,
                axis,
                offset,
                scale,
                add_s,
                marker == "convex_hull",
            )
        )
    if names is not None:
        unknown = sorted(set(names) - seen_names)
        if unknown:
            raise ObjectSetError(f"{path}: unknown object name(s) {unknown}; known: {sorted(seen_names)}")
        models = [m for m in models if m.name in names]
    return models


def resolved_object_set(path: str | Path, mesh_dir: str | Path | None, out: str | Path) -> Path:
    """Write ``out``: the object set ``path`` with every relative mesh path made absolute, in ``mesh_dir``
    when one is given, else next to ``path`` (checked by loading it); ``pybullet_data:`` entries stay
    as they are. Returns ``out``."""
    path, out = Path(path).resolve(), Path(out)
    where = Path(mesh_dir).resolve() if mesh_dir is not None else path.parent
    data = _read(path)
    for entry in data["objects"]:
        if isinstance(entry, dict) and "mesh" in entry and not str(entry["mesh"]).startswith("pybullet_data:"):
            entry["mesh"] = str(resolve_mesh(str(entry["mesh"]), path.parent, where))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(f"# {path.name} with its meshes in {where}\n" + yaml.safe_dump(data, sort_keys=False))
    load_object_set(out)
    return out
