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

import json
import time
from dataclasses import asdict
from pathlib import Path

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
from .mask_quality import score_masks, summarise_masks
from .metrics import BopResult, save_bop_results
from .report import markdown_table, plot_curves
from .scoring import (
    covariance_summary,
    error_row,
    error_vectors,
    hypotheses_summary,
    match_detections,
    pose_right,
    right_rank,
    score_frame,
    summarise,
    summarise_first_stage,
    visib_fractions,
    visible_boxes,
)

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
