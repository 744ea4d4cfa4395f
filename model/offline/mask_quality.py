"""The proposals' masks against the true visible masks (``score_masks``, ``summarise_masks``: evaluate's
``mask_quality``), ``segmentation_scores``: the SegNet alone on a split (the fit's choice of SegNet
chunk), and ``mask_bands``: what a mask of each quality costs the pose stage."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import torch

from ..inference.config import PipelineConfig
from ..inference.crops import mask_box
from ..inference.pipeline import PosePipeline
from ..inference.segnet import Instance, extract_instances, seg_input
from .bop import BopDataset
from .scoring import pose_right, visib_fractions

MASK_IOUS = (0.5, 0.8)  # the fractions of instances whose best proposal reaches these mask IoUs


def _iou(p: Instance, m: np.ndarray, n_true: int) -> tuple[float, int]:
    """Mask IoU of proposal ``p`` with the true mask ``m`` (``n_true`` pixels), and their intersection."""
    x0, y0, x1, y1 = p.box
    inter = int(np.count_nonzero(m[y0:y1, x0:x1] & p.mask[y0:y1, x0:x1]))
    return (inter / (n_true + p.area - inter) if inter else 0.0), inter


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
            iou, inter = _iou(p, m, n_true)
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


def _reaches(p: Instance, gts, true_masks, obj_ids) -> bool:
    """Whether proposal ``p`` covers an instance of the object it names to mask IoU >= MASK_IOUS[0]."""
    named = 0 < p.class_id <= len(obj_ids)
    return named and any(
        g.obj_id == obj_ids[p.class_id - 1] and _iou(p, m, int(m.sum()))[0] >= MASK_IOUS[0]
        for g, m in zip(gts, true_masks, strict=True)
    )


@torch.no_grad()
def segmentation_scores(
    net, data, split: str, obj_ids: list[int], config: PipelineConfig | None = None, min_visib_fract: float = 0.3
) -> dict:
    """The SegNet ``net`` alone on a split, as the pipeline runs it (its scale, ``extract_instances`` at
    ``config``'s min_area and seg_min_conf; no depth proposals): ``found_named``, the fraction of the
    instances at least ``min_visib_fract`` visible whose best proposal by mask IoU reaches MASK_IOUS[0] and
    names their object; ``false_per_image``, proposals that reach no instance of the object they name; and
    summarise_masks's figures over every scored instance (``masks``)."""
    cfg = config or PipelineConfig()
    ds = BopDataset(data, split)
    device = next(net.parameters()).device
    net.eval()
    records, false, frames = [], 0, ds.frames()
    for scene_id, im_id in frames:
        f = ds.frame(scene_id, im_id)
        x = torch.from_numpy(seg_input(net.cfg, f.rgb, f.depth_m, f.K))[None].to(device)
        logits = net(x, scale=net.frame_scale(f.K, f.rgb.shape[:2], cfg.max_working_pixels))
        props = extract_instances(logits[0], min_area=cfg.min_area, min_conf=cfg.seg_min_conf)
        gts = ds.gt(scene_id, im_id)
        masks = [ds.mask(scene_id, im_id, k, visible=True) for k in range(len(gts))]
        visib = visib_fractions(ds, scene_id, im_id)
        records += score_masks(props, obj_ids, gts, masks, dict.fromkeys(obj_ids), visib, min_visib_fract)
        false += sum(not _reaches(p, gts, masks, obj_ids) for p in props)
    found = [r["iou"] >= MASK_IOUS[0] and r["class_right"] for r in records]
    return {
        "found_named": float(np.mean(found)) if found else 0.0,
        "false_per_image": false / len(frames) if frames else float("nan"),
        "instances": len(records),
        "images": len(frames),
        "masks": summarise_masks(records, {})["all"],
    }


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
