"""``rgbd-pose robustness``: the robustness suite, rendered and scored (docs/robustness.md).

The suite (``config/robustness_suite.yaml``) is a list of synthetic splits of the object
set, each a ``model/offline/synth_config.py`` SynthConfig that moves one way a user's data differs from
the training data (camera, distance, appearance, distractors, floor, lighting, depth
sensor, clutter) beyond the training range, one that moves all of them, and the
in-distribution splits. Splits have a role: ``val`` ones are for choices, ``test`` ones
are held out, ``calib`` ones (the training generators' settings, other seeds) are what
``rgbd-pose calibrate`` fits the detection confidence on (model/inference/confidence.py).

Per split, the checkpoint is scored end to end as pose_node publishes (its defaults and
publish thresholds) and with ground-truth masks (the pose stage alone), on instances at
least ``min_visib_fract`` visible (default 0.3). ``robustness.md`` / ``robustness.json``
gather mean ADD(-S), the first stage's recall, precision and false detections per image.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

from model.offline.synth import generate
from model.offline.synth_config import SynthConfig, synth_config

from .resources import config_file

MASKS = ("both", "predicted", "true")
ROLES = ("calib", "val", "test")


@dataclass(frozen=True)
class SuiteSplit:
    name: str
    role: str  # "val" (for choices), "test" (held out) or "calib" (fitting data for the detection confidence)
    seed: int
    scenes: int
    images_per_scene: int
    synth: SynthConfig


def load_suite(path: str | Path | None = None) -> dict[str, SuiteSplit]:
    path = Path(path) if path else config_file("robustness_suite.yaml")
    data = yaml.safe_load(path.read_text())
    out = {}
    for name, spec in data["splits"].items():
        if spec.get("role") not in ROLES:
            raise ValueError(f"{path}: split {name!r} needs a role of {ROLES}, got {spec.get('role')!r}")
        values = {}
        if spec.get("synth_config"):
            values.update(yaml.safe_load((path.parent / spec["synth_config"]).read_text()) or {})
        values.update(spec.get("synth") or {})
        out[name] = SuiteSplit(
            name,
            spec["role"],
            int(spec["seed"]),
            int(spec["scenes"]),
            int(spec["images_per_scene"]),
            synth_config(split=name, **values),
        )
    return out


def select(suite: dict[str, SuiteSplit], names: list[str] | None = None, role: str = "all") -> list[SuiteSplit]:
    """The named splits (default: all) of ``role``; "all" is the val and test splits, calib ones only by name."""
    unknown = sorted(set(names or []) - set(suite))
    if unknown:
        raise ValueError(f"unknown suite split(s) {unknown}; the suite has {sorted(suite)}")
    if names:
        return [suite[n] for n in names if role == "all" or suite[n].role == role]
    return [s for s in suite.values() if s.role == role or (role == "all" and s.role != "calib")]


def render(
    data: str | Path,
    splits: list[SuiteSplit],
    objects_yaml: str | Path | None = None,
    workers: int | None = None,
    progress: bool = True,
) -> None:
    """Render each split that ``data`` does not hold yet (a split is done once its stats file exists)."""
    objects_yaml = objects_yaml or config_file("objects/demo.yaml")
    for s in splits:
        if (Path(data) / f"synth_stats_{s.name}.json").exists():
            continue
        t0 = time.perf_counter()
        generate(objects_yaml, data, s.scenes, s.images_per_scene, s.seed, workers, s.synth, progress)
        if progress:
            print(
                f"robustness: rendered {s.name} ({s.scenes} x {s.images_per_scene}) in {time.perf_counter() - t0:.0f} s"
            )


def run(
    checkpoint: str | Path,
    data: str | Path,
    splits: list[SuiteSplit],
    out: str | Path,
    min_visib_fract: float = 0.3,
    masks: str = "both",
    device: str = "cpu",
    progress: bool = True,
    params: dict | None = None,
) -> dict:
    """Score ``checkpoint`` on each split with pose_node's defaults (plus ``params``); writes the tables.

    ``masks``: "both", "predicted" (end to end only) or "true" (the pose stage only: it does not
    depend on the segmentation network, so a new SegNet needs only the predicted runs).
    """
    if masks not in MASKS:
        raise ValueError(f"masks must be one of {MASKS}, got {masks!r}")
    from model.inference.publish import read_chosen_thresholds
    from model.offline.evaluate import evaluate
    from pose_node.install import resolve_checkpoint
    from pose_node.params import default_params, pipeline_config, publish_thresholds

    get = default_params(params or {})
    chosen = read_chosen_thresholds(resolve_checkpoint(checkpoint))  # the node's, for min_seg_score etc. at -1
    out = Path(out)
    rows = {}
    for s in splits:
        row = {"role": s.role, "seed": s.seed, "frames": s.scenes * s.images_per_scene}
        if masks != "true":
            m = evaluate(
                checkpoint,
                data,
                s.name,
                out / s.name,
                device=device,
                progress=progress,
                config=pipeline_config(get),
                min_visib_fract=min_visib_fract,
                publish=publish_thresholds(get, chosen),
            )
            fs = m["first_stage"]
            row.update(
                instances=m["instances"],
                add_s=m["mean"]["add_s_accuracy_0.1d"],
                add_s_per_object={v["name"]: v["add_s_accuracy_0.1d"] for v in m["per_object"].values()},
                recall_min=fs["min_recall"],
                recall_mean=fs["mean_recall"],
                recall_per_object={v["name"]: v["recall"] for v in fs["per_object"].values()},
                false_per_image=fs["false_detections_per_image"],
                seconds_per_frame=m["seconds_per_frame"],
            )
        if masks != "predicted":
            g = evaluate(
                checkpoint,
                data,
                s.name,
                out / f"{s.name}_gt",
                gt_masks=True,
                device=device,
                progress=progress,
                config=pipeline_config(get),
                min_visib_fract=min_visib_fract,
            )
            row.setdefault("instances", g["instances"])
            row.update(
                add_s_gt=g["mean"]["add_s_accuracy_0.1d"],
                add_s_gt_per_object={v["name"]: v["add_s_accuracy_0.1d"] for v in g["per_object"].values()},
            )
        rows[s.name] = row
        if progress:
            print(
                f"robustness: {s.name}: "
                + ", ".join(
                    (
                        [
                            f"end to end {100 * row['add_s']:.1f}%",
                            f"min recall {100 * row['recall_min']:.1f}%",
                            f"{row['false_per_image']:.2f} false / image",
                        ]
                        if "add_s" in row
                        else []
                    )
                    + ([f"true masks {100 * row['add_s_gt']:.1f}%"] if "add_s_gt" in row else [])
                )
            )
    result = {"checkpoint": str(checkpoint), "min_visib_fract": min_visib_fract, "params": params or {}, "splits": rows}
    out.mkdir(parents=True, exist_ok=True)
    (out / "robustness.json").write_text(json.dumps(result, indent=1) + "\n")
    (out / "robustness.md").write_text(markdown(result))
    return result


def markdown(result: dict) -> str:
    rows = result["splits"]
    names = sorted({n for r in rows.values() for n in r.get("add_s_per_object", {})})
    lines = [
        f"Checkpoint `{result['checkpoint']}`, pose_node's defaults and publish thresholds, instances at least "
        f"{100 * result['min_visib_fract']:.0f}% visible. ADD(-S) at 0.1 d, mean over objects; recall of the "
        "first stage (box IoU >= 0.5, right class).",
        "",
        "| Split | role | frames | instances | end to end | true masks | min recall | mean recall | false / image |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    pct = lambda v: f"{100 * v:.1f}" if v == v else "-"  # noqa: E731  (NaN -> "-")
    for name, r in rows.items():
        nan = float("nan")
        lines.append(
            f"| {name} | {r['role']} | {r['frames']} | {r['instances']} | {pct(r.get('add_s', nan))} | "
            f"{pct(r.get('add_s_gt', nan))} | {pct(r.get('recall_min', nan))} | "
            f"{pct(r.get('recall_mean', nan))} | {r.get('false_per_image', nan):.2f} |"
        )
    lines += [
        "",
        "Per object, end to end ADD(-S) / recall:",
        "",
        "| Split | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for name, r in rows.items():
        if "add_s_per_object" not in r:
            continue
        nan = float("nan")
        cells = [f"{pct(r['add_s_per_object'].get(n, nan))} / {pct(r['recall_per_object'].get(n, nan))}" for n in names]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


SEG_SCORES = (0.0, 0.5, 0.6, 0.7, 0.8, 0.9)
CONFIDENCES = (0.0, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7)


def sweep_scores(eval_dirs: list[str | Path], seg_scores=SEG_SCORES, confidences=(0.0,)) -> list[dict]:
    """Recall, false detections per image and right poses if only detections reaching each pair of
    ``min_seg_score`` x ``min_confidence`` counted.

    ``eval_dirs``: evaluate outputs (metrics.json + detections.csv) made with both thresholds 0, so
    that every detection the other thresholds pass is in them. Recall and ``right`` (the fraction of
    instances found by a detection whose pose is right: ADD(-S) < 0.1 d; evaluate's end-to-end figure
    up to its matching) are per object, then their minimum / mean over the objects; false detections
    are pooled over the frames of all the folders.
    """
    import csv
    from types import SimpleNamespace

    import numpy as np

    from model.inference.publish import PublishThresholds

    rows, gt_per_object, frames = [], {}, 0
    for d in eval_dirs:
        m = json.loads((Path(d) / "metrics.json").read_text())
        frames += m["frames"]
        for v in m["first_stage"]["per_object"].values():
            gt_per_object[v["name"]] = gt_per_object.get(v["name"], 0) + v["instances"]
        names = {int(k): v["name"] for k, v in m["per_object"].items()}
        with open(Path(d) / "detections.csv") as fh:
            rows += [
                (
                    names.get(int(r["obj_id"]), r["obj_id"]),
                    SimpleNamespace(
                        degenerate=False,
                        sigma=float(r["sigma"]),
                        inlier_ratio=float(r["inlier_ratio"]),
                        seg_score=float(r["seg_score"]),
                        confidence=float(r["confidence"]),
                    ),
                    r["first_stage"],
                    r["pose_right"] == "1",
                )
                for r in csv.DictReader(fh)
            ]
    out = []
    for tau in seg_scores:
        for conf in confidences:
            gate = PublishThresholds(
                max_sigma=float("inf"), min_inlier_ratio=0.0, min_seg_score=tau, min_confidence=conf
            )  # the node's rule (NaN confidence: only at 0)
            kept = [(n, label, ok) for n, d, label, ok in rows if gate.accepts(d)]
            recall = {
                n: sum(1 for k, label, _ in kept if k == n and label == "true") / g
                for n, g in gt_per_object.items()
                if g
            }
            right = {
                n: sum(1 for k, label, ok in kept if k == n and label == "true" and ok) / g
                for n, g in gt_per_object.items()
                if g
            }
            out.append(
                {
                    "min_seg_score": tau,
                    "min_confidence": conf,
                    "min_recall": float(min(recall.values())) if recall else float("nan"),
                    "mean_recall": float(np.mean(list(recall.values()))) if recall else float("nan"),
                    "mean_right": float(np.mean(list(right.values()))) if right else float("nan"),
                    "false_per_image": sum(1 for _, label, _ in kept if label == "false") / max(frames, 1),
                }
            )
    return out


def choose_thresholds(per_split: dict[str, list[dict]], max_false_per_image: float = 0.2) -> dict | None:
    """The (min_seg_score, min_confidence) pair that maximises the mean over the splits of
    ``mean_right``, with at most ``max_false_per_image`` false detections per image in each;
    ties go to the higher thresholds. ``per_split``: each val split's ``sweep_scores`` (one folder
    each, the same grid). Returns {"min_seg_score", "min_confidence", "mean_right", "per_split"},
    or None when no pair keeps every split under the limit."""
    best = None
    for k, row in enumerate(next(iter(per_split.values()))):
        rows = {name: sweep[k] for name, sweep in per_split.items()}
        if any(r["false_per_image"] > max_false_per_image for r in rows.values()):
            continue
        right = sum(r["mean_right"] for r in rows.values()) / len(rows)
        key = (round(right, 6), row["min_seg_score"], row["min_confidence"])
        if best is None or key > best[0]:
            best = (
                key,
                {
                    "min_seg_score": row["min_seg_score"],
                    "min_confidence": row["min_confidence"],
                    "mean_right": right,
                    "per_split": rows,
                },
            )
    return best[1] if best else None


THRESHOLD_RULE = (
    "min_seg_score x min_confidence on rgbd-pose robustness --sweep's grid: the most instances found with "
    "a right pose (mean over the objects) at <= 0.2 false detections per image"
)


def choose_publish_thresholds(eval_dir: str | Path) -> dict | None:
    """The (min_seg_score, min_confidence) pair of ``THRESHOLD_RULE`` on an evaluate output of every
    detection (both thresholds 0), with its ``right`` and ``false_per_image`` there; None when no pair
    keeps under the limit."""
    best = choose_thresholds({"val": sweep_scores([eval_dir], SEG_SCORES, CONFIDENCES)})
    if best is None:
        return None
    row = best["per_split"]["val"]
    return {
        "min_seg_score": best["min_seg_score"],
        "min_confidence": best["min_confidence"],
        "right": row["mean_right"],
        "false_per_image": row["false_per_image"],
    }
