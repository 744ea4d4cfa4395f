"""Scoring one frame's detections against its ground truth, and summing the frames up: the matching
(per object id, nearest translation), ADD(-S), the first stage's true / false / confused detections
by box IoU, error vectors, the covariance's coverage and the next-best poses' ranks. evaluate.py,
replay, the demo and the tests score with these."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from ..inference.crops import mask_box
from ..inference.instances import box_iou
from .metrics import add, add_s, adds, auc, pose_error_vectors, re, te

DETECTION_IOU = 0.5  # box IoU for a detection to find its ground-truth instance (PASCAL VOC's rule)


def right_rank(d, g, objects: dict) -> int:
    """0 when detection ``d``'s kept pose is right against ``g``, k when its k-th next-best pose is the first
    right one, -1 when none is."""
    for k, (R, t) in enumerate([(d.R_m2c, d.t_m2c), *((h.R_m2c, h.t_m2c) for h in d.alternatives)]):
        if pose_right(SimpleNamespace(R_m2c=R, t_m2c=t), g, objects):
            return k
    return -1


def hypotheses_summary(ranks: list[int], n: int) -> dict:
    """Of the true detections: how many kept poses are wrong, and how many of those have a right next-best pose
    (``PipelineConfig.hypotheses_per_detection`` = n)."""
    wrong = [r for r in ranks if r != 0]
    rescued = sum(r > 0 for r in wrong)
    return {
        "per_detection": n,
        "true_detections": len(ranks),
        "kept_wrong": len(wrong),
        "rescued_by_next_best": rescued,
        "rescued_fraction": rescued / len(wrong) if wrong else float("nan"),
    }


def covariance_summary(model, pairs: list) -> dict:
    """How often the counted true detections' errors fall inside their covariance (uncertainty.coverage per
    component, and ``ellipsoid_coverage``): ``pairs`` of (detection, its ``error_vectors``)."""
    from ..inference.uncertainty import coverage, ellipsoid_coverage, error_components

    feats, samples, covs, ets, ers, axes = [], [], [], [], [], []
    for d, (et, er, axis) in pairs:
        feats.append(d.covariance_features)
        samples.append(error_components(et, er, d.t_m2c, axis))
        covs.append(d.covariance)
        ets.append(et)
        ers.append(er)
        axes.append(axis)
    if not pairs:
        return {"samples": 0}
    return {
        "components": coverage(model, np.array(feats), samples),
        "ellipsoid": ellipsoid_coverage(covs, np.array(ets), np.array(ers), axes),
        "median_std": dict(
            zip(
                ("lateral_m", "depth_m", "rotation_rad"),
                np.median(model.stds(np.array(feats)), 0).tolist(),
                strict=True,
            )
        ),
    }


def error_vectors(d, g, objects: dict) -> tuple:
    """Detection ``d``'s ``metrics.pose_error_vectors`` against ground-truth instance ``g``."""
    o = objects[g.obj_id]
    return pose_error_vectors(d.R_m2c, d.t_m2c, g.R_m2c, g.t_m2c, o.symmetries_discrete, o.continuous_axis)


def error_row(d, vectors) -> list[float]:
    """``ERROR_COLUMNS`` of detection ``d`` with its ``error_vectors`` (None: errors NaN)."""
    if vectors is None:
        return [*map(float, d.t_m2c), *[float("nan")] * 9]
    err_t, err_r, axis = vectors
    axis = np.zeros(3) if axis is None else axis
    return [float(v) for v in (*d.t_m2c, *err_t, *err_r, *axis)]


def pose_right(d, g, objects: dict, threshold: float = 0.1) -> bool:
    """Detection ``d``'s pose has ADD(-S) below ``threshold`` x the diameter against ground truth ``g``."""
    o = objects[g.obj_id]
    err = add_s(d.R_m2c, d.t_m2c, g.R_m2c, g.t_m2c, o.model_points.numpy(), bool(o.symmetric))
    return err < threshold * o.diameter


def visib_fractions(ds, scene_id: int, im_id: int) -> list[float] | None:
    """The visible fraction of each ground-truth instance (scene_gt_info.json), or None without it."""
    infos = ds.gt_info(scene_id, im_id)
    return [float(i.get("visib_fract", 1.0)) for i in infos] if infos else None


def visible_boxes(ds, scene_id: int, im_id: int) -> list:
    """Each ground-truth instance's visible box [x, y, w, h]: scene_gt_info's, or from its visible mask."""
    infos = ds.gt_info(scene_id, im_id)
    if infos:
        return [i.get("bbox_visib") for i in infos]
    boxes = []
    for k in range(len(ds.gt(scene_id, im_id))):
        m = ds.mask(scene_id, im_id, k, visible=True)
        if m.any():
            x0, y0, x1, y1 = mask_box(m)
            boxes.append([x0, y0, x1 - x0, y1 - y0])
        else:
            boxes.append([-1, -1, -1, -1])
    return boxes


def score_frame(
    detections,
    gts,
    objects: dict,
    scene_id: int,
    im_id: int,
    visib_fract: list[float] | None = None,
    min_visib_fract: float = 0.0,
) -> list[dict]:
    """One record per ground-truth instance of a known object: errors of its matched detection.

    ``detections``: anything with obj_id, R_m2c, t_m2c, sigma and degenerate (a
    pipeline Detection, or a pose the node published). Per object id, each
    ground-truth instance takes the unused detection nearest in translation;
    without one its errors are infinite.
    An instance less visible than ``min_visib_fract`` (BOP's rule is 0.1: an object the camera
    cannot see cannot be estimated) gets a record marked ``excluded``, which ``summarise``
    counts apart; it takes no detection.
    """
    used, records = set(), []
    for k, g in enumerate(gts):
        if g.obj_id not in objects:
            continue
        if visib_fract is not None and visib_fract[k] < min_visib_fract:
            records.append({"scene_id": scene_id, "im_id": im_id, "obj_id": g.obj_id, "excluded": True})
            continue
        cands = [i for i, d in enumerate(detections) if d.obj_id == g.obj_id and i not in used and not d.degenerate]
        rec = {"scene_id": scene_id, "im_id": im_id, "obj_id": g.obj_id}
        if cands:
            best = min(cands, key=lambda i: np.linalg.norm(detections[i].t_m2c - g.t_m2c))
            used.add(best)
            d = detections[best]
            pts = objects[g.obj_id].model_points.numpy()
            rec.update(
                add=add(d.R_m2c, d.t_m2c, g.R_m2c, g.t_m2c, pts),
                adds=adds(d.R_m2c, d.t_m2c, g.R_m2c, g.t_m2c, pts),
                re=re(d.R_m2c, g.R_m2c),
                te=te(d.t_m2c, g.t_m2c),
                sigma=d.sigma,
            )
        else:
            rec.update(add=float("inf"), adds=float("inf"), re=float("inf"), te=float("inf"), sigma=None)
        records.append(rec)
    return records


def match_detections(
    detections, gts, gt_boxes_xywh, objects: dict, visib_fract: list[float] | None = None, min_visib_fract: float = 0.0
) -> dict:
    """One frame of the first stage: which ground-truth instance each detection found (module docstring).

    ``gt_boxes_xywh``: BOP ``bbox_visib`` of each ground-truth instance ([x, y, w, h]; w <= 0 = unseen).
    Returns {"gt": [(obj_id, found_as or None)] for scored instances, "false": [obj_id of each false
    detection], "label": ["true" | "false" | "ignored" per detection], "gt_index": [the index into gts of
    the instance each detection was matched to, or None]}; ``found_as`` is the class of the detection
    matched to it.
    """
    boxes = []
    for k, b in enumerate(gt_boxes_xywh):
        ok = b is not None and b[2] > 0 and b[3] > 0 and gts[k].obj_id in objects
        boxes.append((b[0], b[1], b[0] + b[2], b[1] + b[3]) if ok else None)
    pairs = sorted(
        (
            (box_iou(d.box, boxes[k]), i, k)
            for i, d in enumerate(detections)
            for k in range(len(gts))
            if boxes[k] is not None
        ),
        reverse=True,
    )
    det_of, gt_of = {}, {}
    for iou, i, k in pairs:
        if iou < DETECTION_IOU:
            break
        if i not in gt_of and k not in det_of:
            det_of[k], gt_of[i] = i, k
    scored = [visib_fract is None or visib_fract[k] >= min_visib_fract for k in range(len(gts))]
    out = {"gt": [], "false": [], "label": [], "gt_index": [gt_of.get(i) for i in range(len(detections))]}
    for k, g in enumerate(gts):
        if g.obj_id in objects and scored[k]:
            out["gt"].append((g.obj_id, detections[det_of[k]].obj_id if k in det_of else None))
    for i, d in enumerate(detections):
        k = gt_of.get(i)
        if k is None or (scored[k] and gts[k].obj_id != d.obj_id):  # a confusion: false for the class it names
            out["false"].append(d.obj_id)
            out["label"].append("false")
        else:
            out["label"].append("true" if scored[k] else "ignored")
    return out


def summarise_first_stage(frames: list[dict], objects: dict) -> dict:
    """Per object: recall, precision, what it was confused with; and false detections per image."""
    per, confusions = {}, {}
    for obj_id, o in objects.items():
        found = [f for fr in frames for (g, f) in fr["gt"] if g == obj_id]
        tp = sum(1 for f in found if f == obj_id)
        false = sum(1 for fr in frames for c in fr["false"] if c == obj_id)
        if not found and not false:
            continue
        conf = {}
        for f in found:
            if f is not None and f != obj_id:
                conf[objects[f].name] = conf.get(objects[f].name, 0) + 1
        confusions[o.name] = conf
        per[str(obj_id)] = {
            "name": o.name,
            "instances": len(found),
            "found": tp,
            "missed": sum(1 for f in found if f is None),
            "confused": sum(conf.values()),
            "recall": tp / len(found) if found else float("nan"),
            "false_detections": false,
            "precision": tp / (tp + false) if tp + false else float("nan"),
        }
    n = max(len(frames), 1)
    n_false = sum(len(fr["false"]) for fr in frames)
    recalls = [v["recall"] for v in per.values() if v["instances"]]
    return {
        "iou": DETECTION_IOU,
        "per_object": per,
        "confusions": confusions,
        "false_detections_per_image": n_false / n,
        "min_recall": float(min(recalls)) if recalls else float("nan"),
        "mean_recall": float(np.mean(recalls)) if recalls else float("nan"),
    }


def summarise(records: list[dict], objects: dict, gt_masks: bool, n_frames: int, seconds: float) -> dict:
    excluded = sum(1 for r in records if r.get("excluded"))
    records = [r for r in records if not r.get("excluded")]
    per = {}
    for obj_id, o in objects.items():
        rs = [r for r in records if r["obj_id"] == obj_id]
        if not rs:
            continue
        sym = o.symmetric
        e_adds = np.array([r["adds"] for r in rs])
        e_mix = e_adds if sym else np.array([r["add"] for r in rs])
        finite = np.isfinite(e_mix)
        per[str(obj_id)] = {
            "name": o.name,
            "symmetric": sym,
            "instances": len(rs),
            "detected": int(finite.sum()),
            "add_s_accuracy_0.1d": float(np.mean(e_mix < 0.1 * o.diameter)),
            "adds_auc": auc(e_adds),
            "add_s_auc": auc(e_mix),
            "rotation_error_deg_median": float(np.median([r["re"] for r in rs])),
            "translation_error_mm_median": float(np.median([r["te"] for r in rs])),
        }
    all_adds = np.array([r["adds"] for r in records]) if records else np.array([np.inf])
    all_mix = (
        np.array([r["adds"] if objects[r["obj_id"]].symmetric else r["add"] for r in records])
        if records
        else np.array([np.inf])
    )
    mean = lambda key: float(np.mean([v[key] for v in per.values()])) if per else float("nan")  # noqa: E731
    return {
        "masks": "ground truth (pose stage only)" if gt_masks else "predicted (full pipeline)",
        "frames": n_frames,
        "instances": len(records),
        "excluded_instances": excluded,
        "seconds_per_frame": seconds / max(n_frames, 1),
        "per_object": per,
        "mean": {
            "add_s_accuracy_0.1d": mean("add_s_accuracy_0.1d"),
            "adds_auc": mean("adds_auc"),
            "add_s_auc": mean("add_s_auc"),
            "rotation_error_deg_median": mean("rotation_error_deg_median"),
            "translation_error_mm_median": mean("translation_error_mm_median"),
        },
        "pooled": {"adds_auc": auc(all_adds), "add_s_auc": auc(all_mix)},
        "auc_note": "VOCap AUC up to 0.1 m (YCB-V toolbox); 'mean' averages per-object values, 'pooled' all instances",
    }
