"""BOP-format datasets: loaders and savers in pairs, millimetres converted to metres here, once.

Layout (bop_toolkit conventions; LINEMOD `lm`, LM-O `lmo` and YCB-V `ycbv` load unchanged):

    DIR/models/models_info.json, obj_XXXXXX.ply          (mm)
    DIR/<split>/<scene:06d>/rgb/<im:06d>.png|.jpg
                            depth/<im:06d>.png            (uint16; mm = value * depth_scale)
                            mask/<im:06d>_<gt:06d>.png    (full silhouette)
                            mask_visib/<im:06d>_<gt:06d>.png
                            scene_camera.json             {im: {cam_K, depth_scale, [cam_R_w2c, cam_t_w2c]}}
                            scene_gt.json                 {im: [{obj_id, cam_R_m2c, cam_t_m2c (mm)}]}
                            scene_gt_info.json            {im: [{bbox_obj, bbox_visib, px_count_*, visib_fract}]}

Inside the package everything is metres: t_m2c [m], depth [m], diameters [m].
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

MM = 0.001


class BopFormatError(ValueError):
    """A BOP file is missing or malformed; the message names the file."""


def _read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise BopFormatError(f"missing BOP file {path}") from None
    except json.JSONDecodeError as exc:
        raise BopFormatError(f"{path}: invalid JSON: {exc}") from None


def _write_json(path: Path, data) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(data, indent=1, sort_keys=False) + "\n")


# ---- models_info ----


@dataclass(frozen=True, eq=False)
class ModelInfo:
    obj_id: int
    diameter: float  # [m]
    symmetries_discrete: tuple[np.ndarray, ...]  # 4 x 4 with t in metres
    continuous_axes: tuple[np.ndarray, ...]  # unit axes (through `offset`, assumed the origin)

    @property
    def symmetric(self) -> bool:
        return bool(self.symmetries_discrete) or bool(self.continuous_axes)


def load_models_info(path: str | Path) -> dict[int, ModelInfo]:
    out = {}
    for key, info in _read_json(Path(path)).items():
        disc = []
        for m in info.get("symmetries_discrete", []):
            T = np.asarray(m, dtype=np.float64).reshape(4, 4).copy()
            T[:3, 3] *= MM
            disc.append(T)
        cont = tuple(
            np.asarray(c["axis"], dtype=np.float64) / np.linalg.norm(c["axis"])
            for c in info.get("symmetries_continuous", [])
        )
        out[int(key)] = ModelInfo(int(key), float(info["diameter"]) * MM, tuple(disc), cont)
    return out


def save_models_info(path: str | Path, objects) -> None:
    """models_info.json from model.inference.objects.ObjectModel entries (sizes in mm, as BOP)."""
    data = {}
    for o in objects:
        v = np.asarray(o.vertices) / MM
        lo, hi = v.min(0), v.max(0)
        entry = {
            "diameter": float(o.diameter / MM),
            "min_x": float(lo[0]),
            "min_y": float(lo[1]),
            "min_z": float(lo[2]),
            "size_x": float(hi[0] - lo[0]),
            "size_y": float(hi[1] - lo[1]),
            "size_z": float(hi[2] - lo[2]),
        }
        if o.symmetries_discrete:
            mats = []
            for T in o.symmetries_discrete:
                T = np.asarray(T, dtype=np.float64).copy()
                T[:3, 3] /= MM
                mats.append(T.reshape(-1).tolist())
            entry["symmetries_discrete"] = mats
        if o.continuous_axis is not None:
            entry["symmetries_continuous"] = [{"axis": np.asarray(o.continuous_axis).tolist(), "offset": [0, 0, 0]}]
        data[str(o.obj_id)] = entry
    _write_json(Path(path), data)


def save_model_ply(path: str | Path, vertices_m: np.ndarray, faces: np.ndarray) -> None:
    """A BOP model PLY in millimetres."""
    import trimesh

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(np.asarray(vertices_m) / MM, faces, process=False).export(str(path))


def load_model_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices [m], faces) of a BOP model PLY (mm)."""
    import trimesh

    mesh = trimesh.load(str(path), force="mesh", process=False)
    return np.asarray(mesh.vertices, dtype=np.float64) * MM, np.asarray(mesh.faces, dtype=np.int64)


# ---- per-scene files ----


@dataclass(frozen=True, eq=False)
class Camera:
    K: np.ndarray  # 3 x 3
    depth_scale: float  # depth png value * depth_scale = mm
    R_w2c: np.ndarray | None = None
    t_w2c: np.ndarray | None = None  # [m]


@dataclass(frozen=True, eq=False)
class GtPose:
    obj_id: int
    R_m2c: np.ndarray  # 3 x 3
    t_m2c: np.ndarray  # (3,) [m]


def load_scene_camera(path: str | Path) -> dict[int, Camera]:
    out = {}
    for im, c in _read_json(Path(path)).items():
        R = np.asarray(c["cam_R_w2c"], dtype=np.float64).reshape(3, 3) if "cam_R_w2c" in c else None
        t = np.asarray(c["cam_t_w2c"], dtype=np.float64).reshape(3) * MM if "cam_t_w2c" in c else None
        out[int(im)] = Camera(np.asarray(c["cam_K"], dtype=np.float64).reshape(3, 3), float(c["depth_scale"]), R, t)
    return out


def save_scene_camera(path: str | Path, cameras: dict[int, Camera]) -> None:
    data = {}
    for im, c in sorted(cameras.items()):
        entry = {"cam_K": np.asarray(c.K).reshape(-1).tolist(), "depth_scale": float(c.depth_scale)}
        if c.R_w2c is not None:
            entry["cam_R_w2c"] = np.asarray(c.R_w2c).reshape(-1).tolist()
            entry["cam_t_w2c"] = (np.asarray(c.t_w2c) / MM).reshape(-1).tolist()
        data[str(im)] = entry
    _write_json(Path(path), data)


def load_scene_gt(path: str | Path) -> dict[int, list[GtPose]]:
    return {
        int(im): [
            GtPose(
                int(g["obj_id"]),
                np.asarray(g["cam_R_m2c"], dtype=np.float64).reshape(3, 3),
                np.asarray(g["cam_t_m2c"], dtype=np.float64).reshape(3) * MM,
            )
            for g in gts
        ]
        for im, gts in _read_json(Path(path)).items()
    }


def save_scene_gt(path: str | Path, gts: dict[int, list[GtPose]]) -> None:
    data = {
        str(im): [
            {
                "cam_R_m2c": np.asarray(g.R_m2c).reshape(-1).tolist(),
                "cam_t_m2c": (np.asarray(g.t_m2c) / MM).reshape(-1).tolist(),
                "obj_id": int(g.obj_id),
            }
            for g in poses
        ]
        for im, poses in sorted(gts.items())
    }
    _write_json(Path(path), data)


def load_scene_gt_info(path: str | Path) -> dict[int, list[dict]]:
    return {int(im): list(infos) for im, infos in _read_json(Path(path)).items()}


def save_scene_gt_info(path: str | Path, infos: dict[int, list[dict]]) -> None:
    _write_json(Path(path), {str(im): v for im, v in sorted(infos.items())})


# ---- images ----


def load_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise BopFormatError(f"cannot read image {path}")
    return np.ascontiguousarray(img[..., ::-1])  # BGR -> RGB


def load_depth_m(path: Path, depth_scale: float) -> np.ndarray:
    """uint16 depth png -> float32 metres (value * depth_scale mm); 0 stays 0 (invalid)."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2:
        raise BopFormatError(f"cannot read a single-channel depth image {path}")
    return raw.astype(np.float32) * np.float32(depth_scale * MM)


def save_depth_m(path: Path, depth_m: np.ndarray, depth_scale: float) -> None:
    mm = np.round(np.asarray(depth_m, dtype=np.float64) / MM / depth_scale)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.clip(mm, 0, 65535).astype(np.uint16))


def load_mask(path: Path) -> np.ndarray:
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise BopFormatError(f"cannot read mask {path}")
    return m > 127


# ---- dataset ----


@dataclass(frozen=True, eq=False)
class Frame:
    scene_id: int
    im_id: int
    rgb: np.ndarray  # H x W x 3 uint8
    depth_m: np.ndarray  # H x W float32
    K: np.ndarray


class BopDataset:
    """Read access to one split of a BOP dataset.

    Inference inputs (``frame``) and ground truth (``gt``, ``gt_info``, ``mask``) are
    separate methods, so evaluation code can be checked never to call the latter on
    the inference path.
    """

    def __init__(self, root: str | Path, split: str = "test", models_dir: str = "models"):
        self.root = Path(root)
        self.split_dir = self.root / split
        if not self.split_dir.is_dir():
            raise BopFormatError(f"BOP split folder {self.split_dir} does not exist")
        self.models_info = load_models_info(self.root / models_dir / "models_info.json")
        self.models_dir = self.root / models_dir
        self.scene_ids = sorted(int(p.name) for p in self.split_dir.iterdir() if p.is_dir() and p.name.isdigit())
        self._cameras: dict[int, dict[int, Camera]] = {}
        self._gt: dict[int, dict[int, list[GtPose]]] = {}
        self._gt_info: dict[int, dict[int, list[dict]]] = {}

    def scene_dir(self, scene_id: int) -> Path:
        return self.split_dir / f"{scene_id:06d}"

    def cameras(self, scene_id: int) -> dict[int, Camera]:
        if scene_id not in self._cameras:
            self._cameras[scene_id] = load_scene_camera(self.scene_dir(scene_id) / "scene_camera.json")
        return self._cameras[scene_id]

    def image_ids(self, scene_id: int) -> list[int]:
        return sorted(self.cameras(scene_id))

    def frames(self) -> list[tuple[int, int]]:
        return [(s, i) for s in self.scene_ids for i in self.image_ids(s)]

    def _image(self, folder: str, scene_id: int, im_id: int) -> Path:
        for ext in (".png", ".jpg", ".tif"):
            p = self.scene_dir(scene_id) / folder / f"{im_id:06d}{ext}"
            if p.exists():
                return p
        raise BopFormatError(f"no {folder} image {im_id:06d} in {self.scene_dir(scene_id) / folder}")

    def frame(self, scene_id: int, im_id: int) -> Frame:
        """The sensor data of one image: what inference may see."""
        cam = self.cameras(scene_id)[im_id]
        rgb = load_rgb(self._image("rgb", scene_id, im_id))
        depth = load_depth_m(self._image("depth", scene_id, im_id), cam.depth_scale)
        if rgb.shape[:2] != depth.shape:
            raise BopFormatError(f"scene {scene_id} image {im_id}: rgb {rgb.shape[:2]} and depth {depth.shape} differ")
        return Frame(scene_id, im_id, rgb, depth, cam.K)

    def gt(self, scene_id: int, im_id: int) -> list[GtPose]:
        if scene_id not in self._gt:
            self._gt[scene_id] = load_scene_gt(self.scene_dir(scene_id) / "scene_gt.json")
        return self._gt[scene_id].get(im_id, [])

    def gt_info(self, scene_id: int, im_id: int) -> list[dict] | None:
        """scene_gt_info entries, or None when the split has no scene_gt_info.json."""
        if scene_id not in self._gt_info:
            path = self.scene_dir(scene_id) / "scene_gt_info.json"
            self._gt_info[scene_id] = load_scene_gt_info(path) if path.exists() else {}
        infos = self._gt_info[scene_id]
        return infos.get(im_id) if infos else None

    def mask(self, scene_id: int, im_id: int, gt_idx: int, visible: bool = True) -> np.ndarray:
        folder = "mask_visib" if visible else "mask"
        return load_mask(self.scene_dir(scene_id) / folder / f"{im_id:06d}_{gt_idx:06d}.png")
