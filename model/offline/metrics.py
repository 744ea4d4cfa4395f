"""6D pose error metrics and the BOP results CSV.

Argument order follows the BOP toolkit (``bop_toolkit_lib/pose_error.py``):
``(R_est, t_est, R_gt, t_gt, pts)``, all model-to-camera, metres. Inputs may be
numpy arrays or torch tensors; the single-pose functions return Python floats.

* ADD (Hinterstoisser et al., ACCV 2012): mean distance between corresponding
  model points under the two poses.
* ADD-S (BOP's ``adi``): for every ground-truth-posed point, the distance to the
  nearest estimate-posed point, averaged. Direction matters; this is BOP's.
* ADD(-S): ADD for asymmetric objects, ADD-S for symmetric ones.
* AUC: the YCB-Video toolbox's VOCap area under the accuracy-threshold curve up
  to 0.1 m, in [0, 1] (Xiang et al., RSS 2018).
* re / te: rotation error [deg] and translation error [mm] (BOP).
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..inference.symmetry import rotation_angle_deg, turned_nearest


def _np(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().to(torch.float64).numpy()
    return np.asarray(x, dtype=np.float64)


def _transform(R, t, pts) -> np.ndarray:
    return _np(pts) @ _np(R).T + _np(t).reshape(1, 3)


def add(R_est, t_est, R_gt, t_gt, pts) -> float:
    """ADD [m]: mean ||(R_est x + t_est) - (R_gt x + t_gt)|| over model points pts (M x 3 [m])."""
    return float(np.linalg.norm(_transform(R_est, t_est, pts) - _transform(R_gt, t_gt, pts), axis=1).mean())


def adds(R_est, t_est, R_gt, t_gt, pts) -> float:
    """ADD-S [m] (BOP ``adi``): mean over GT-posed points of the distance to the nearest estimate-posed point."""
    est = _transform(R_est, t_est, pts)
    gt = _transform(R_gt, t_gt, pts)
    dist, _ = cKDTree(est).query(gt, k=1)
    return float(dist.mean())


def add_s(R_est, t_est, R_gt, t_gt, pts, symmetric: bool) -> float:
    """ADD(-S) [m]: ADD-S for a symmetric object, ADD otherwise."""
    return (adds if symmetric else add)(R_est, t_est, R_gt, t_gt, pts)


def re(R_est, R_gt) -> float:
    """Rotation error [deg]: the geodesic angle between R_est and R_gt."""
    return rotation_angle_deg(_np(R_est), _np(R_gt))


def te(t_est, t_gt) -> float:
    """Translation error [mm]: ||t_est - t_gt|| with t in metres."""
    return float(np.linalg.norm(_np(t_est).reshape(3) - _np(t_gt).reshape(3)) * 1000.0)


def pose_error_vectors(R_est, t_est, R_gt, t_gt, symmetries_discrete=(), continuous_axis=None):
    """(translation error t_est - t (3,) [m], rotation error w (3,) [rad] with R_est = Exp(w) R, the
    continuous symmetry axis in the camera frame (3,) or None), both in the camera frame, against the
    symmetric equivalent (R, t) of the ground truth nearest in rotation.

    ``symmetries_discrete``: the object's model-frame 4 x 4 transforms (row-major 16 numbers or 4 x 4),
    identity excluded; ``continuous_axis``: its model-frame axis. About a continuous axis the best angle
    is found in closed form (it maximises trace(R_est^T R_gt S Rot(a, phi))), so w has no part along it.
    """
    from scipy.spatial.transform import Rotation

    Re, te_, Rg, tg = _np(R_est), _np(t_est).reshape(3), _np(R_gt), _np(t_gt).reshape(3)
    cands = [np.eye(4)] + [np.asarray(S, dtype=np.float64).reshape(4, 4) for S in symmetries_discrete]
    best = None
    for S in cands:
        R, t = Rg @ S[:3, :3], tg + Rg @ S[:3, 3]
        if continuous_axis is not None:
            R = turned_nearest(R, Re, continuous_axis)
        w = Rotation.from_matrix(Re @ R.T).as_rotvec()
        if best is None or np.linalg.norm(w) < np.linalg.norm(best[1]):
            best = (te_ - t, w)
    axis_cam = None if continuous_axis is None else Re @ (np.asarray(continuous_axis) / np.linalg.norm(continuous_axis))
    return best[0], best[1], axis_cam


# ---- batched torch variants, for evaluation over many instances ----


def _posed(R: torch.Tensor, t: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    pts = pts if pts.ndim == 3 else pts.expand(R.shape[0], -1, -1)
    return pts @ R.transpose(-1, -2) + t[:, None, :]


def add_batch(R_est, t_est, R_gt, t_gt, pts) -> torch.Tensor:
    """B ADD errors [m]. R: B x 3 x 3, t: B x 3, pts: M x 3 or B x M x 3."""
    return torch.linalg.vector_norm(_posed(R_est, t_est, pts) - _posed(R_gt, t_gt, pts), dim=-1).mean(-1)


def adds_batch(R_est, t_est, R_gt, t_gt, pts, chunk: int = 1024) -> torch.Tensor:
    """B ADD-S errors [m] (BOP ``adi`` direction), by a chunked cdist to bound memory."""
    est = _posed(R_est, t_est, pts)
    gt = _posed(R_gt, t_gt, pts)
    nearest = torch.cat(
        [torch.cdist(gt[:, i : i + chunk], est).min(-1).values for i in range(0, gt.shape[1], chunk)], dim=1
    )
    return nearest.mean(-1)


def add_s_batch(R_est, t_est, R_gt, t_gt, pts, symmetric) -> torch.Tensor:
    """B ADD(-S) errors [m]; ``symmetric`` is a B bool tensor (or sequence)."""
    sym = torch.as_tensor(symmetric, dtype=torch.bool, device=R_est.device)
    out = add_batch(R_est, t_est, R_gt, t_gt, pts)
    if bool(sym.any()):
        idx = sym.nonzero()[:, 0]
        p = pts[idx] if pts.ndim == 3 else pts
        out = out.clone()
        out[idx] = adds_batch(R_est[idx], t_est[idx], R_gt[idx], t_gt[idx], p)
    return out


def re_batch(R_est: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """B rotation errors [deg]."""
    from ..inference.rotations import geodesic_angle

    return torch.rad2deg(geodesic_angle(R_est, R_gt))


def te_batch(t_est: torch.Tensor, t_gt: torch.Tensor) -> torch.Tensor:
    """B translation errors [mm] from t in metres."""
    return torch.linalg.vector_norm(t_est - t_gt, dim=-1) * 1000.0


# ---- aggregate scores ----


def accuracy(errors, diameters, k: float = 0.1) -> float:
    """Fraction of poses whose error [m] is below k * diameter [m] (ADD(-S) at 0.1 d by default)."""
    e = _np(errors).reshape(-1)
    d = np.broadcast_to(_np(diameters).reshape(-1), e.shape)
    if e.size == 0:
        raise ValueError("accuracy: no errors given")
    return float(np.mean(e < k * d))


def auc(errors, max_threshold: float = 0.1) -> float:
    """Area under the accuracy-threshold curve on [0, max_threshold] [m], normalised to [0, 1].

    The YCB-Video toolbox's VOCap: errors above the maximum count as failures;
    accuracy at the k-th sorted error is k / n; the curve runs from (0, 0) to
    (max, last accuracy) with a running maximum from the left (a no-op on an
    accuracy curve; a running maximum from the right, VOC style, would be
    wrong). Uniform errors on [0, max] give 0.5. Each interval between sorted
    errors is scored at its right end, an upward bias of at most 1/n that is kept
    so figures compare with published YCB-V numbers.
    """
    e = np.sort(_np(errors).reshape(-1))
    if e.size == 0:
        raise ValueError("auc: no errors given")
    if not max_threshold > 0:
        raise ValueError(f"auc: max_threshold must be > 0, got {max_threshold}")
    n = e.size
    acc = np.arange(1, n + 1, dtype=np.float64) / n
    keep = np.isfinite(e) & (e <= max_threshold)
    rec, prec = e[keep], acc[keep]
    if rec.size == 0:
        return 0.0
    mrec = np.concatenate([[0.0], rec, [max_threshold]])
    mpre = np.maximum.accumulate(np.concatenate([[0.0], prec, [prec[-1]]]))
    i = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_threshold)


def auc_per_object(errors, obj_ids, max_threshold: float = 0.1) -> dict[str, float | dict[int, float]]:
    """AUC pooled over all instances and per object id: {'pooled': x, 'per_object': {id: x}, 'mean': x}."""
    e = _np(errors).reshape(-1)
    ids = np.asarray(obj_ids).reshape(-1)
    if ids.shape != e.shape:
        raise ValueError(f"auc_per_object: {e.size} errors but {ids.size} obj_ids")
    per = {int(o): auc(e[ids == o], max_threshold) for o in np.unique(ids)}
    return {"pooled": auc(e, max_threshold), "per_object": per, "mean": float(np.mean(list(per.values())))}


# ---- BOP results CSV ----

BOP_CSV_HEADER = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")


@dataclass(frozen=True)
class BopResult:
    """One estimate of the BOP results format. Internally metres: t_m2c [m], R_m2c 3x3."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R_m2c: np.ndarray
    t_m2c: np.ndarray
    time: float = -1.0  # seconds per image; -1 = not measured


def save_bop_results(path: str | Path, results: Iterable[BopResult | Mapping]) -> None:
    """Write the BOP results CSV: R row-major, t in millimetres (converted here, once)."""
    rows = []
    for r in results:
        r = r if isinstance(r, BopResult) else BopResult(**r)
        R = _np(r.R_m2c).reshape(9)
        t_mm = _np(r.t_m2c).reshape(3) * 1000.0
        rows.append(
            [
                int(r.scene_id),
                int(r.im_id),
                int(r.obj_id),
                f"{float(r.score):.6f}",
                " ".join(f"{v:.9f}" for v in R),
                " ".join(f"{v:.6f}" for v in t_mm),
                f"{float(r.time):.6f}",
            ]
        )
    with open(path, "w", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(BOP_CSV_HEADER)
        writer.writerows(rows)


def load_bop_results(path: str | Path) -> list[BopResult]:
    """Read a BOP results CSV (t in mm) into BopResult rows with t in metres."""
    out = []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = set(BOP_CSV_HEADER) - set(reader.fieldnames or ())
        if missing:
            raise ValueError(f"{path}: BOP results CSV lacks columns {sorted(missing)}")
        for line_no, row in enumerate(reader, start=2):
            R = np.array(row["R"].split(), dtype=np.float64)
            t = np.array(row["t"].split(), dtype=np.float64)
            if R.size != 9 or t.size != 3:
                raise ValueError(f"{path}:{line_no}: R needs 9 values and t 3, got {R.size} and {t.size}")
            out.append(
                BopResult(
                    int(row["scene_id"]),
                    int(row["im_id"]),
                    int(row["obj_id"]),
                    float(row["score"]),
                    R.reshape(3, 3),
                    t / 1000.0,
                    float(row["time"]),
                )
            )
    return out
