"""Checkpoints that hold everything needed to run them, loaded without running code.

A checkpoint directory holds ``pose.pt`` and ``seg.pt``. Each file is a plain
dict of tensors, numbers, strings, lists and dicts, so ``torch.load(...,
weights_only=True)`` reads it: a checkpoint from a stranger cannot execute code.
Contents: format tag, code version, network config, object metadata (ids, names,
diameters, symmetries, model points), the anchors, the weights, and training
state for resuming.
"""

from __future__ import annotations

import dataclasses
import pickle
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .backbone import ColorConfig
from .posenet import PoseNet, PoseNetConfig
from .segnet import SegNet, SegNetConfig

POSE_FORMAT = "rgbd_pose/pose-net@1"
SEG_FORMAT = "rgbd_pose/seg-net@1"


class CheckpointError(ValueError):
    """Not an rgbd_pose checkpoint, or one this code cannot read; the message names the file."""


def _version() -> str:
    from .._version import __version__

    return __version__


def _tuples(x):
    """JSON-like lists back to the tuples the frozen configs use."""
    if isinstance(x, list):
        return tuple(_tuples(v) for v in x)
    return x


@dataclass(frozen=True, eq=False)
class CheckpointObject:
    """One object of a pose checkpoint, as the pipeline, the node and evaluation read it.

    Pose-net row i and segmentation class i + 1 are the checkpoint's i-th object.
    """

    obj_id: int  # BOP id
    name: str  # a ROS topic token (the node's ~/<name>/pose)
    diameter: float  # [m]
    symmetric: bool  # scored with ADD-S, trained with the nearest-point loss
    model_points: torch.Tensor  # M x 3 [m], model frame
    symmetries_discrete: tuple[tuple[float, ...], ...] = ()  # row-major 4 x 4 model-frame transforms
    continuous_axis: tuple[float, float, float] | None = None  # model-frame axis of a continuous symmetry
    mesh_vertices: torch.Tensor | None = None  # V x 3 [m], for markers
    mesh_faces: torch.Tensor | None = None  # F x 3 vertex indices

    @classmethod
    def from_entry(cls, e: dict) -> CheckpointObject:
        """From a checkpoint's plain-data entry (``object_meta``)."""
        axis = e.get("continuous_axis")
        return cls(
            obj_id=int(e["obj_id"]),
            name=str(e["name"]),
            diameter=float(e["diameter"]),
            symmetric=bool(e.get("symmetric", False)),
            model_points=e["model_points"],
            symmetries_discrete=tuple(tuple(float(v) for v in T) for T in e.get("symmetries_discrete") or ()),
            continuous_axis=None if axis is None else tuple(float(v) for v in axis),
            mesh_vertices=e.get("mesh_vertices"),
            mesh_faces=e.get("mesh_faces"),
        )

    @property
    def symmetry(self) -> tuple[tuple[tuple[float, ...], ...], tuple[float, float, float] | None]:
        """(discrete symmetries, continuous axis): what ``refine.symmetry_tensors`` takes per object."""
        return self.symmetries_discrete, self.continuous_axis


def pose_config_from_dict(d: dict) -> PoseNetConfig:
    d = dict(d)
    color = ColorConfig(**{k: _tuples(v) for k, v in d.pop("color").items()})
    return PoseNetConfig(color=color, **{k: _tuples(v) for k, v in d.items()})


def object_meta(objects) -> list[dict]:
    """Checkpoint metadata from model.inference.objects.ObjectModel entries (model points sampled once;
    the marker mesh is the mesh or its convex hull, ``ObjectModel.marker_mesh``)."""
    return [_object_entry(o, *o.marker_mesh()) for o in objects]


def _object_entry(o, marker_vertices, marker_faces) -> dict:
    return {
        "obj_id": int(o.obj_id),
        "name": o.name,
        "diameter": float(o.diameter),
        "symmetric": bool(o.symmetric),
        "symmetries_discrete": [np.asarray(T, dtype=np.float64).reshape(-1).tolist() for T in o.symmetries_discrete],
        "continuous_axis": None if o.continuous_axis is None else np.asarray(o.continuous_axis).tolist(),
        "model_points": torch.from_numpy(o.sample_points(1000, seed=o.obj_id)),
        "mesh_vertices": torch.as_tensor(marker_vertices, dtype=torch.float32),
        "mesh_faces": torch.as_tensor(marker_faces, dtype=torch.int64),
    }


def save_pose_checkpoint(path, net: PoseNet, objects: list[dict], train_state: dict | None = None) -> None:
    if len(objects) != net.cfg.n_objects:
        raise ValueError(f"{len(objects)} objects for a pose net with {net.cfg.n_objects} rows")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": POSE_FORMAT,
        "code_version": _version(),
        "config": dataclasses.asdict(net.cfg),
        "objects": objects,
        "anchors": net.anchors.detach().cpu(),
        "state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()},
        "train": train_state or {},
    }
    tmp = Path(str(path) + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)  # never leave a half-written checkpoint behind


def save_seg_checkpoint(path, net: SegNet, obj_ids: list[int], train_state: dict | None = None) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": SEG_FORMAT,
        "code_version": _version(),
        "config": dataclasses.asdict(net.cfg),
        "obj_ids": [int(o) for o in obj_ids],  # class k + 1 is obj_ids[k]
        "state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()},
        "train": train_state or {},
    }
    tmp = Path(str(path) + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)


def _load(path, fmt: str) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint file {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        text = str(exc)
        detail = re.search(r"WeightsUnpickler error: \s*(.+?)(?: Please use|\n|$)", text)
        detail = (detail.group(1) if detail else text.splitlines()[0] if text else "").strip()[:200]
        if isinstance(exc, pickle.UnpicklingError) and "Unsupported global" in text:  # a reference to code
            raise CheckpointError(
                f"{path}: refused: not a safe (weights-only) checkpoint, it names code that "
                f"would run when loaded ({detail})"
            ) from exc
        raise CheckpointError(
            f"{path}: unreadable ({path.stat().st_size} bytes), truncated or corrupted? {type(exc).__name__}: {detail}"
        ) from exc
    if not isinstance(payload, dict) or payload.get("format") != fmt:
        got = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"{path}: expected format {fmt!r}, found {got!r}")
    return payload


def load_pose_checkpoint(path, device="cpu") -> tuple[PoseNet, dict]:
    """(network in eval mode, the checkpoint dict without weights)."""
    payload = _load(path, POSE_FORMAT)
    net = PoseNet(pose_config_from_dict(payload["config"]))
    net.load_state_dict(payload.pop("state_dict"))
    if not torch.allclose(net.anchors, payload["anchors"].to(net.anchors.dtype)):
        raise CheckpointError(f"{path}: its anchors differ from this code's; it was trained with another order")
    return net.to(device).eval(), payload


def load_seg_checkpoint(path, device="cpu") -> tuple[SegNet, dict]:
    payload = _load(path, SEG_FORMAT)
    cfg = payload["config"]
    net = SegNet(SegNetConfig(**{k: _tuples(v) for k, v in cfg.items()}))
    net.load_state_dict(payload.pop("state_dict"))
    return net.to(device).eval(), payload


def load_checkpoint_dir(directory, device="cpu"):
    """``pose.pt`` and (when present) ``seg.pt`` of a checkpoint directory, checked for consistency."""
    directory = Path(directory)
    pose, pose_meta = load_pose_checkpoint(directory / "pose.pt", device)
    seg, seg_meta = (None, None)
    if (directory / "seg.pt").exists():
        seg, seg_meta = load_seg_checkpoint(directory / "seg.pt", device)
        pose_ids = [o["obj_id"] for o in pose_meta["objects"]]
        if seg_meta["obj_ids"] != pose_ids:
            raise CheckpointError(f"{directory}: seg.pt objects {seg_meta['obj_ids']} != pose.pt objects {pose_ids}")
    return pose, pose_meta, seg, seg_meta


def checkpoint_objects(directory) -> list[CheckpointObject]:
    """The objects of a checkpoint directory's pose.pt, one per pose-net row."""
    _, meta = load_pose_checkpoint(Path(directory) / "pose.pt")
    return [CheckpointObject.from_entry(e) for e in meta["objects"]]


def refresh_symmetries(objects: list[dict], objects_yaml) -> list[dict]:
    """``objects`` (a pose checkpoint's entries) with the symmetries ``objects_yaml`` declares now.

    The weights do not depend on which symmetries are declared beyond "symmetric or not" (the
    loss matches nearest points for every symmetric object), so a declaration completed after
    training can be written into the checkpoint; a change of that flag cannot, and is an error.
    """
    from .objects import load_object_set

    declared = {o.obj_id: o for o in load_object_set(objects_yaml)}
    out = []
    for e in objects:
        o = declared.get(e["obj_id"])
        if o is None or o.name != e["name"]:
            raise CheckpointError(f"{objects_yaml} has no object {e['obj_id']} named {e['name']!r}")
        if bool(o.symmetric) != bool(e["symmetric"]):
            raise CheckpointError(
                f"{e['name']}: {objects_yaml} declares it {'' if o.symmetric else 'a'}symmetric, "
                "the pose net was trained otherwise: retrain it"
            )
        new = object_meta([o])[0]
        out.append({**e, "symmetries_discrete": new["symmetries_discrete"], "continuous_axis": new["continuous_axis"]})
    return out


def export_checkpoint_dir(src, dst, objects_yaml=None) -> dict[str, int]:
    """Copy ``pose.pt`` / ``seg.pt`` of ``src`` to ``dst`` without the optimizer state (to ship).

    The training history, epoch and config stay (a shipped checkpoint says how it was
    trained); ``--resume`` from the copy restarts Adam's moments. With ``objects_yaml``, the
    objects' symmetries are refreshed from it (``refresh_symmetries``). Returns bytes per file.
    """
    src, dst = Path(src), Path(dst)
    if not (src / "pose.pt").exists():
        raise CheckpointError(f"{src} has no pose.pt")
    dst.mkdir(parents=True, exist_ok=True)
    sizes = {}
    for name, fmt in (("pose.pt", POSE_FORMAT), ("seg.pt", SEG_FORMAT)):
        if not (src / name).exists():
            (dst / name).unlink(missing_ok=True)  # a stale one would pair with the new pose net
            continue
        payload = _load(src / name, fmt)
        payload["train"] = {k: v for k, v in payload.get("train", {}).items() if k != "optimizer"}
        if objects_yaml is not None and name == "pose.pt":
            payload["objects"] = refresh_symmetries(payload["objects"], objects_yaml)
        tmp = dst / (name + ".tmp")
        torch.save(payload, tmp)
        tmp.replace(dst / name)
        sizes[name] = (dst / name).stat().st_size
    return sizes
