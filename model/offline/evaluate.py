"""``rgbd-pose evaluate``: the full pipeline over a BOP split, scored against its ground truth.

Writes results.csv (BOP), detections.csv (each counted detection's scores, pose features, first-stage
label and whether its pose is right: ``DETECTION_COLUMNS``), metrics.json / metrics.md and
accuracy_curves.png. metrics.json also says how well the checkpoint's covariance covers the true
detections' errors (``covariance_summary``), and, with ``hypotheses_per_detection`` > 1, how often a
wrong kept pose has a right next-best one (``hypotheses_summary``).

Inference sees sensor data only (model/inference/pipeline.py). Ground truth is read after a
frame's poses are estimated, to match and score them; ``gt_masks=True`` hands the
pipeline the ground-truth visible masks instead of the segmentation, to isolate the
pose stage, and is reported as such.

Matching: per frame and object id, each ground-truth instance takes the unused
detection nearest in translation; a ground-truth instance without a detection
scores an infinite error (a failure at every threshold).

``publish``: the node's publish thresholds (``PublishThresholds``; the CLI's
``--publish-thresholds`` passes pose_node's defaults): only detections the node would
publish count, so the figures are those of what it publishes. Without them every
non-degenerate detection counts.

The first stage (segmentation and detection) is scored on its own too (``first_stage``):
each detection's box is matched to a ground-truth instance's visible box, whatever the
class, greedily by IoU (at least ``DETECTION_IOU``). A match of the same object is a true
detection; one of another object is a class confusion (a miss of the true object and a
false detection of the other); a detection without a match is a false detection. A
detection matched to an instance too hidden to score is ignored.

The proposals' masks are scored too (``mask_quality``, segmentation only): each scored ground-truth
instance's visible mask against every proposal of the segmentation, whatever its class. Per object: the
IoU of the best proposal (its distribution, the fractions at IoU >= 0.5 and >= 0.8), that proposal's
precision and recall against the true mask and whether it names the right object, and the instances
that no proposal reaches (best IoU < 0.5).
"""

from __future__ import annotations

import itertools
import json
import time
from dataclasses import asdict
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from ..inference.confidence import FEATURES
from ..inference.config import PipelineConfig
from ..inference.crops import mask_box
from ..inference.pipeline import PosePipeline
from ..inference.publish import PublishThresholds
from ..inference.results import detection_score
from ..inference.segnet import Instance
from ..inference.sequence import FrameSequence, SequenceSettings
from ..inference.uncertainty import FEATURES as COV_FEATURES
from .bop import BopDataset
from .metrics import BopResult, add, add_s, adds, auc, pose_error_vectors, re, save_bop_results, te

DETECTION_IOU = 0.5  # box IoU for a detection to find its ground-truth instance (PASCAL VOC's rule)
# detections.csv: every counted detection's scores and pose features (model/inference/confidence.py), its
# first-stage label (true / false / ignored) and whether its pose is right (ADD(-S) < 0.1 d); its covariance
# features (model/inference/uncertainty.py), its translation [m] and, for a true detection, its error vectors
# against the matched instance (metrics.pose_error_vectors: camera frame, m and rad) and the continuous
# symmetry axis in the camera frame (0 0 0 without one)
ERROR_COLUMNS = (
    "t_x",
    "t_y",
    "t_z",
    "err_tx",
    "err_ty",
    "err_tz",
    "err_rx",
    "err_ry",
    "err_rz",
    "axis_x",
    "axis_y",
    "axis_z",
)
DETECTION_COLUMNS = (
    "scene_id",
    "im_id",
    "obj_id",
    "seg_score",
    "sigma",
    "inlier_ratio",
    "confidence",
    *(f"f_{n}" for n in FEATURES),
    "first_stage",
    "pose_right",
    *(f"c_{n}" for n in COV_FEATURES),
    *ERROR_COLUMNS,
)


def evaluate(
    ckpt_dir,
    data,
    split: str,
    out,
    gt_masks: bool = False,
    device: str = "cpu",
    max_frames: int | None = None,
    progress: bool = True,
    config: PipelineConfig | None = None,
    min_visib_fract: float = 0.1,
    publish: PublishThresholds | None = None,
    sequence: SequenceSettings | None = None,
    frame_rate_hz: float = 30.0,
) -> dict:
    """Score ``split``: every frame detected, or with ``sequence`` (mode track) each scene as a camera stream
    at ``frame_rate_hz`` (FrameSequence: detected, then followed by tracking and re-detected as pose_node
    does; what the stream publishes is scored)."""
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    config = config or PipelineConfig()
    pipe = PosePipeline.from_checkpoint(ckpt_dir, config, device, segmentation=not gt_masks)
    if pipe.seg_net is None and not gt_masks:
        raise ValueError(f"{ckpt_dir} has no seg.pt: pass --gt-masks to evaluate the pose stage alone")
    objects = {o.obj_id: o for o in pipe.objects}
    obj_ids = [o.obj_id for o in pipe.objects]
    pipe.pose_features = True  # detections.csv carries them, for rgbd-pose calibrate
    ds = BopDataset(data, split)
    frames = ds.frames()[: max_frames or None]
    records, results, stage, scores, errors, ranks, mask_records = [], [], [], [], [], [], []
    t_total = 0.0
    track = sequence is not None and sequence.mode == "track"
    stream, stream_scene, tracked_frames = None, None, 0
    for scene_id, im_id in tqdm(frames, desc="evaluate", disable=not progress):
        frame = ds.frame(scene_id, im_id)
        instances = None
        if gt_masks:  # explicitly requested: isolates the pose stage
            instances = []
            for k, g in enumerate(ds.gt(scene_id, im_id)):
                if g.obj_id in objects:
                    m = ds.mask(scene_id, im_id, k, visible=True)
                    if m.any():
                        instances.append(Instance(obj_ids.index(g.obj_id) + 1, m, mask_box(m), 1.0, int(m.sum())))
        t0 = time.perf_counter()
        if track:
            if scene_id != stream_scene:  # a scene is one stream: its frames in order, im_id / frame_rate_hz apart
                stream, stream_scene = FrameSequence(pipe, pipe.objects), scene_id
            step = stream.step(frame.rgb, frame.depth_m, frame.K, im_id / frame_rate_hz, sequence, instances)
            detections = [d for r in step.objects for d in r.detections]
            tracked_frames += step.tracked
        else:
            if instances is None:  # the segmentation's proposals, as estimate would make them: scored below
                instances = proposals = pipe.segment(frame.rgb, frame.depth_m, frame.K)
            detections, _ = pipe.estimate(frame.rgb, frame.depth_m, frame.K, instances)
        dt = time.perf_counter() - t0
        t_total += dt
        detections = [d for d in detections if not d.degenerate and (publish is None or publish.accepts(d))]
        for d in detections:
            results.append(BopResult(scene_id, im_id, d.obj_id, detection_score(d), d.R_m2c, d.t_m2c, dt))
        visib = visib_fractions(ds, scene_id, im_id)
        gts = ds.gt(scene_id, im_id)  # after inference
        if not gt_masks and not track:
            true_masks = [ds.mask(scene_id, im_id, k, visible=True) for k in range(len(gts))]
            mask_records += score_masks(proposals, obj_ids, gts, true_masks, objects, visib, min_visib_fract)
        records.extend(score_frame(detections, gts, objects, scene_id, im_id, visib, min_visib_fract))
        stage.append(
            match_detections(detections, gts, visible_boxes(ds, scene_id, im_id), objects, visib, min_visib_fract)
        )
        labels = list(zip(detections, stage[-1]["label"], stage[-1]["gt_index"], strict=True))
        # each true detection's error vectors, once: for detections.csv and the covariance's coverage
        vectors = [error_vectors(d, gts[k], objects) if label == "true" else None for d, label, k in labels]
        scores.extend(
            [
                scene_id,
                im_id,
                d.obj_id,
                d.seg_score,
                d.sigma,
                d.inlier_ratio,
                d.confidence,
                *(d.features if d.features is not None else [float("nan")] * len(FEATURES)),
                label,
                int(label == "true" and pose_right(d, gts[k], objects)),
                *(d.covariance_features if d.covariance_features is not None else [float("nan")] * len(COV_FEATURES)),
                *error_row(d, v),
            ]
            for (d, label, k), v in zip(labels, vectors, strict=True)
        )
        true = [(d, gts[k], v) for (d, label, k), v in zip(labels, vectors, strict=True) if label == "true"]
        errors.extend((d, v) for d, _, v in true if d.covariance is not None)
        ranks.extend(right_rank(d, g, objects) for d, g, _ in true)
    save_bop_results(out / "results.csv", results)
    with open(out / "detections.csv", "w") as fh:  # every counted detection, for threshold sweeps
        fh.write(",".join(DETECTION_COLUMNS) + "\n")
        fh.writelines(",".join(f"{v:.6g}" if isinstance(v, float) else str(v) for v in row) + "\n" for row in scores)
    metrics = summarise(records, objects, gt_masks, len(frames), t_total)
    metrics["first_stage"] = summarise_first_stage(stage, objects)
    metrics["mask_quality"] = None if gt_masks or track else summarise_masks(mask_records, objects)
    metrics["mode"] = "track" if track else "detect"
    metrics["tracked_frames"] = tracked_frames
    metrics["publish_thresholds"] = asdict(publish) if publish is not None else None
    metrics["min_visib_fract"] = min_visib_fract
    metrics["pipeline"] = asdict(config)  # every setting the poses were made with
    metrics["covariance"] = covariance_summary(pipe.covariance, errors) if pipe.covariance else None
    metrics["hypotheses"] = hypotheses_summary(ranks, config.hypotheses_per_detection)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    (out / "metrics.md").write_text(markdown_table(metrics))
    plot_curves(records, objects, out / "accuracy_curves.png")
    return metrics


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


def box_iou(a, b) -> float:
    """IoU of two (x0, y0, x1, y1) boxes, exclusive ends."""
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    if w <= 0 or h <= 0:
        return 0.0
    inter = w * h
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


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


MASK_IOUS = (0.5, 0.8)  # the fractions of instances whose best proposal reaches these mask IoUs


def score_masks(proposals, obj_ids, gts, true_masks, objects: dict, visib_fract=None, min_visib_fract=0.0) -> list:
    """One record per scored ground-truth instance of a known object: its best proposal by mask IoU (any class).

    ``proposals``: the segmentation's Instances (class_id 1.. = ``obj_ids``); ``true_masks``: each instance's
    visible mask (H x W bool), in ``gts`` order. Record: obj_id, iou, precision and recall of the best proposal
    (0 without one), class_right (it names the instance's object).
    """
    out = []
    for k, g in enumerate(gts):
        if g.obj_id not in objects or (visib_fract is not None and visib_fract[k] < min_visib_fract):
            continue
        m = true_masks[k]
        n_true = int(m.sum())
        if not n_true:
            continue
        best = {"obj_id": g.obj_id, "iou": 0.0, "precision": 0.0, "recall": 0.0, "class_right": False}
        for p in proposals:
            x0, y0, x1, y1 = p.box
            inter = int(np.count_nonzero(m[y0:y1, x0:x1] & p.mask[y0:y1, x0:x1]))
            if not inter:
                continue
            iou = inter / (n_true + p.area - inter)
            if iou > best["iou"]:
                right = 0 < p.class_id <= len(obj_ids) and obj_ids[p.class_id - 1] == g.obj_id
                best.update(iou=iou, precision=inter / p.area, recall=inter / n_true, class_right=right)
        out.append(best)
    return out


def summarise_masks(records: list[dict], objects: dict) -> dict:
    """Per object and over every instance: the best proposal's mask IoU (median, p10, the fractions at
    MASK_IOUS), its precision and recall (medians; the fraction with recall < 0.7), how often it names the
    right object, and the instances no proposal reaches (best IoU < 0.5)."""

    def summary(rs: list[dict]) -> dict:
        iou = np.array([r["iou"] for r in rs])
        prec, rec = np.array([r["precision"] for r in rs]), np.array([r["recall"] for r in rs])
        return {
            "instances": len(rs),
            "iou_median": float(np.median(iou)),
            "iou_p10": float(np.percentile(iou, 10)),
            **{f"iou_at_least_{t:g}": float(np.mean(iou >= t)) for t in MASK_IOUS},
            "unreached": int(np.sum(iou < MASK_IOUS[0])),
            "precision_median": float(np.median(prec)),
            "recall_median": float(np.median(rec)),
            "recall_below_0.7": float(np.mean(rec < 0.7)),
            "class_right": float(np.mean([r["class_right"] for r in rs])),
        }

    per = {}
    for obj_id, o in objects.items():
        rs = [r for r in records if r["obj_id"] == obj_id]
        if rs:
            per[str(obj_id)] = {"name": o.name, **summary(rs)}
    return {"per_object": per, "all": summary(records) if records else None}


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


def markdown_table(m: dict) -> str:
    lines = [
        f"Masks: {m['masks']}. Frames: {m['frames']}"
        + (f" (streamed, mode track: {m['tracked_frames']} tracked)" if m.get("mode") == "track" else "")
        + f", instances: {m['instances']}, {m['seconds_per_frame'] * 1000:.0f} ms per frame.",
        "",
        "| Object | sym | n | detected | ADD(-S) 0.1d | ADD-S AUC | ADD(-S) AUC | rot err med [deg] | "
        "trans err med [mm] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for v in m["per_object"].values():
        lines.append(
            f"| {v['name']} | {'yes' if v['symmetric'] else 'no'} | {v['instances']} | {v['detected']} | "
            f"{100 * v['add_s_accuracy_0.1d']:.1f} | {100 * v['adds_auc']:.1f} | {100 * v['add_s_auc']:.1f} | "
            f"{v['rotation_error_deg_median']:.1f} | {v['translation_error_mm_median']:.1f} |"
        )
    mm = m["mean"]
    lines.append(
        f"| **mean** | | {m['instances']} | | {100 * mm['add_s_accuracy_0.1d']:.1f} | "
        f"{100 * mm['adds_auc']:.1f} | {100 * mm['add_s_auc']:.1f} | {mm['rotation_error_deg_median']:.1f} | "
        f"{mm['translation_error_mm_median']:.1f} |"
    )
    fs = m.get("first_stage")
    if fs:
        lines += [
            "",
            f"First stage (box IoU >= {fs['iou']}): {fs['false_detections_per_image']:.2f} false detections per image.",
            "",
            "| Object | n | found | missed | confused | recall | false det. | precision | confused with |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for v in fs["per_object"].values():
            conf = ", ".join(f"{k} {c}" for k, c in sorted(fs["confusions"][v["name"]].items(), key=lambda x: -x[1]))
            lines.append(
                f"| {v['name']} | {v['instances']} | {v['found']} | {v['missed']} | {v['confused']} | "
                f"{100 * v['recall']:.1f} | {v['false_detections']} | {100 * v['precision']:.1f} | "
                f"{conf} |"
            )
    mq = m.get("mask_quality")
    if mq and mq["all"]:
        lines += [
            "",
            "Proposal masks: each instance's best segmentation proposal by mask IoU, whatever its class.",
            "",
            "| Object | n | IoU median | IoU p10 | IoU >= 0.5 | IoU >= 0.8 | unreached | precision med. | "
            "recall med. | recall < 0.7 | class right |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for v in [*mq["per_object"].values(), {"name": "**all**", **mq["all"]}]:
            lines.append(
                f"| {v['name']} | {v['instances']} | {v['iou_median']:.2f} | {v['iou_p10']:.2f} | "
                f"{100 * v['iou_at_least_0.5']:.0f}% | {100 * v['iou_at_least_0.8']:.0f}% | {v['unreached']} | "
                f"{v['precision_median']:.2f} | {v['recall_median']:.2f} | {100 * v['recall_below_0.7']:.0f}% | "
                f"{100 * v['class_right']:.0f}% |"
            )
    hy = m.get("hypotheses")
    if hy and hy["per_detection"] > 1:
        lines += [
            "",
            f"Next-best poses ({hy['per_detection']} per detection): of {hy['true_detections']} true detections, "
            f"{hy['kept_wrong']} kept a wrong pose; {hy['rescued_by_next_best']} of those have a right next-best one.",
        ]
    cv = m.get("covariance")
    if cv and "components" in cv:
        el = cv["ellipsoid"]
        lines += [
            "",
            f"Covariance ({el['samples']} true detections): the errors within 1 sigma and 2 sigma per axis "
            "(a Gaussian: 68.3%, 95.4%) and the median |error| / sigma (0.674); inside the 68.3% ellipsoid: "
            f"translation {100 * el['translation_within_68']:.1f}%, rotation {100 * el['rotation_within_68']:.1f}%.",
            "",
            "| Component | samples | within 1 sigma | within 2 sigma | median z |",
            "|---|---|---|---|---|",
        ]
        for name, v in cv["components"].items():
            lines.append(
                f"| {name} | {v['samples']} | {100 * v['within_1sigma']:.1f} | {100 * v['within_2sigma']:.1f} | "
                f"{v['median_z']:.2f} |"
            )
    return "\n".join(lines) + "\n"


def plot_curves(records: list[dict], objects: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    thresholds = np.linspace(0, 0.1, 101)
    fig, ax = plt.subplots(figsize=(6, 4))
    for obj_id, o in objects.items():
        e = np.array(
            [r["adds"] if o.symmetric else r["add"] for r in records if r["obj_id"] == obj_id and not r.get("excluded")]
        )
        if e.size:
            ax.plot(thresholds * 100, [(e < t).mean() for t in thresholds], label=o.name)
    ax.set_xlabel("ADD(-S) threshold [cm]")
    ax.set_ylabel("accuracy")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    if ax.lines:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


MASK_BANDS = (0.0, 0.5, 0.7, 0.8, 0.9, 1.0)  # edges of the proposal-IoU bands of mask_bands


def mask_bands(
    ckpt_dir,
    data,
    split: str,
    out,
    device: str = "cpu",
    max_frames: int | None = None,
    progress: bool = True,
    config: PipelineConfig | None = None,
    min_visib_fract: float = 0.3,
) -> dict:
    """Where the end-to-end accuracy goes: each scored instance posed three times with its true class, from
    its true visible mask, from its best proposal (by mask IoU, any class: the segmentation's instances, and the
    depth proposals with ``config.depth_proposals``) and from its best depth segment
    (model/inference/depth_segments.py), grouped by the best proposal's IoU.

    The true class factors out the naming and the instance rule: the bands say what a mask of that quality
    costs the pose stage, and the instances below IoU 0.5 what no proposal of the SegNet reaches. Writes and
    returns ``mask_bands.json``: per band the instance count and the fraction right (ADD(-S) < 0.1 d) from each
    mask, with each depth segment's share at IoU >= 0.5.
    """
    from tqdm import tqdm

    from ..inference.depth_segments import depth_segments, mask_iou

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    config = config or PipelineConfig()
    pipe = PosePipeline.from_checkpoint(ckpt_dir, config, device, segmentation=True)
    if pipe.seg_net is None:
        raise ValueError(f"{ckpt_dir} has no seg.pt: mask bands compare its proposals with the true masks")
    objects = {o.obj_id: o for o in pipe.objects}
    obj_ids = [o.obj_id for o in pipe.objects]
    ds = BopDataset(data, split)
    rows = []

    def best(true: Instance, candidates: list[Instance]):
        """The candidate mask with the highest IoU with ``true`` (None without overlap), and that IoU."""
        ious = [mask_iou(true, c) for c in candidates]
        k = int(np.argmax(ious)) if ious else -1
        return (candidates[k].mask, ious[k]) if ious and ious[k] > 0 else (None, 0.0)

    for scene_id, im_id in tqdm(ds.frames()[: max_frames or None], desc="mask bands", disable=not progress):
        frame = ds.frame(scene_id, im_id)
        proposals = pipe.segment(frame.rgb, frame.depth_m, frame.K)
        segments = [Instance(0, m, b, 0.0, a) for m, b, a in depth_segments(frame.depth_m, frame.K, config.min_area)]
        gts = ds.gt(scene_id, im_id)  # after inference
        visib = visib_fractions(ds, scene_id, im_id)
        for k, g in enumerate(gts):
            if g.obj_id not in objects or (visib is not None and visib[k] < min_visib_fract):
                continue
            true = ds.mask(scene_id, im_id, k, visible=True)
            if not true.any():
                continue
            target = Instance(0, true, mask_box(true), 0.0, int(true.sum()))
            seg, seg_iou = best(target, proposals)
            dseg, dseg_iou = best(target, segments)
            row = {"obj_id": g.obj_id, "iou": seg_iou, "depth_segment_iou": dseg_iou}
            for name, m in (("true", true), ("proposal", seg), ("depth_segment", dseg)):
                right = False
                if m is not None:
                    inst = Instance(obj_ids.index(g.obj_id) + 1, m, mask_box(m), 1.0, int(m.sum()))
                    dets, _ = pipe.estimate(frame.rgb, frame.depth_m, frame.K, [inst])
                    right = bool(dets) and not dets[0].degenerate and pose_right(dets[0], g, objects)
                row[name] = right
            rows.append(row)
    bands = []
    for lo, hi in itertools.pairwise(MASK_BANDS):
        rs = [r for r in rows if lo <= r["iou"] < hi or (hi == MASK_BANDS[-1] and r["iou"] == hi)]
        bands.append(
            {
                "iou": [lo, hi],
                "instances": len(rs),
                **{
                    f"right_from_{name}": (float(np.mean([r[name] for r in rs])) if rs else None)
                    for name in ("true", "proposal", "depth_segment")
                },
                "depth_segment_iou_at_least_0.5": (
                    float(np.mean([r["depth_segment_iou"] >= 0.5 for r in rs])) if rs else None
                ),
            }
        )
    summary = {
        "instances": len(rows),
        **{f"right_from_{n}": float(np.mean([r[n] for r in rows])) if rows else None for n in ("true", "proposal")},
        "bands": bands,
        "min_visib_fract": min_visib_fract,
        "instances_per_row": rows,
    }
    (out / "mask_bands.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def mask_bands_table(summary: dict) -> str:
    """Markdown: one row per proposal-IoU band of :func:`mask_bands`."""
    lines = [
        f"{summary['instances']} instances; right from the true masks "
        f"{100 * (summary['right_from_true'] or 0):.1f}%, from the best proposals (true class) "
        f"{100 * (summary['right_from_proposal'] or 0):.1f}%",
        "",
        "| best proposal IoU | instances | right: true mask | best proposal | best depth segment "
        "| depth segment IoU >= 0.5 |",
        "|---|---|---|---|---|---|",
    ]
    for b in summary["bands"]:
        if not b["instances"]:
            continue
        lines.append(
            f"| {b['iou'][0]:.1f}-{b['iou'][1]:.1f} | {b['instances']} | {100 * b['right_from_true']:.1f}% | "
            f"{100 * b['right_from_proposal']:.1f}% | {100 * b['right_from_depth_segment']:.1f}% | "
            f"{100 * b['depth_segment_iou_at_least_0.5']:.0f}% |"
        )
    return "\n".join(lines) + "\n"
