"""``rgbd-pose robustness``: the robustness suite, rendered and scored (docs/robustness.md).

The suite (``config/robustness_suite.yaml``) is a list of synthetic splits of the object
set, each a ``model/synth.py`` SynthConfig that moves one way a user's data differs from
the training data (camera, distance, appearance, distractors, floor, lighting, depth
sensor, clutter) beyond the training range, one that moves all of them, and the
in-distribution splits. Splits have a role: ``val`` ones are for choices, ``test`` ones
are held out.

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

from model.synth import SynthConfig, generate, synth_config

from .resources import config_file


@dataclass(frozen=True)
class SuiteSplit:
    name: str
    role: str  # "val" (for choices) or "test" (held out)
    seed: int
    scenes: int
    images_per_scene: int
    synth: SynthConfig


def load_suite(path: str | Path | None = None) -> dict[str, SuiteSplit]:
    path = Path(path) if path else config_file("robustness_suite.yaml")
    data = yaml.safe_load(path.read_text())
    out = {}
    for name, spec in data["splits"].items():
        if spec.get("role") not in ("val", "test"):
            raise ValueError(f"{path}: split {name!r} needs role val or test, got {spec.get('role')!r}")
        values = {}
        if spec.get("synth_config"):
            values.update(yaml.safe_load((path.parent / spec["synth_config"]).read_text()) or {})
        values.update(spec.get("synth") or {})
        out[name] = SuiteSplit(name, spec["role"], int(spec["seed"]), int(spec["scenes"]),
                               int(spec["images_per_scene"]), synth_config(split=name, **values))  # fmt: skip
    return out


def select(suite: dict[str, SuiteSplit], names: list[str] | None = None, role: str = "all") -> list[SuiteSplit]:
    unknown = sorted(set(names or []) - set(suite))
    if unknown:
        raise ValueError(f"unknown suite split(s) {unknown}; the suite has {sorted(suite)}")
    chosen = [suite[n] for n in names] if names else list(suite.values())
    return [s for s in chosen if role == "all" or s.role == role]


def render(data: str | Path, splits: list[SuiteSplit], objects_yaml: str | Path | None = None,
           workers: int | None = None, progress: bool = True) -> None:  # fmt: skip
    """Render each split that ``data`` does not hold yet (a split is done once its stats file exists)."""
    objects_yaml = objects_yaml or config_file("objects/demo.yaml")
    for s in splits:
        if (Path(data) / f"synth_stats_{s.name}.json").exists():
            continue
        t0 = time.perf_counter()
        generate(objects_yaml, data, s.scenes, s.images_per_scene, s.seed, workers, s.synth, progress)
        if progress:
            print(f"robustness: rendered {s.name} ({s.scenes} x {s.images_per_scene}) in "
                  f"{time.perf_counter() - t0:.0f} s")  # fmt: skip


def run(checkpoint: str | Path, data: str | Path, splits: list[SuiteSplit], out: str | Path,
        min_visib_fract: float = 0.3, gt_masks: bool = True, device: str = "cpu", progress: bool = True,
        params: dict | None = None) -> dict:  # fmt: skip
    """Score ``checkpoint`` on each split with pose_node's defaults (plus ``params``); writes the tables."""
    from model.evaluate import evaluate
    from pose_node.params import default_params, pipeline_config, publish_thresholds

    get = default_params(params or {})
    out = Path(out)
    rows = {}
    for s in splits:
        row = {"role": s.role, "seed": s.seed, "frames": s.scenes * s.images_per_scene}
        m = evaluate(checkpoint, data, s.name, out / s.name, device=device, progress=progress,
                     config=pipeline_config(get), min_visib_fract=min_visib_fract,
                     publish=publish_thresholds(get))  # fmt: skip
        fs = m["first_stage"]
        row.update(instances=m["instances"], add_s=m["mean"]["add_s_accuracy_0.1d"],
                   add_s_per_object={v["name"]: v["add_s_accuracy_0.1d"] for v in m["per_object"].values()},
                   recall_min=fs["min_recall"], recall_mean=fs["mean_recall"],
                   recall_per_object={v["name"]: v["recall"] for v in fs["per_object"].values()},
                   false_per_image=fs["false_detections_per_image"],
                   seconds_per_frame=m["seconds_per_frame"])  # fmt: skip
        if gt_masks:
            g = evaluate(checkpoint, data, s.name, out / f"{s.name}_gt", gt_masks=True, device=device,
                         progress=progress, config=pipeline_config(get), min_visib_fract=min_visib_fract)  # fmt: skip
            row.update(add_s_gt=g["mean"]["add_s_accuracy_0.1d"],
                       add_s_gt_per_object={v["name"]: v["add_s_accuracy_0.1d"] for v in g["per_object"].values()})
        rows[s.name] = row
        if progress:
            print(f"robustness: {s.name}: end to end {100 * row['add_s']:.1f}%, min recall "
                  f"{100 * row['recall_min']:.1f}%, {row['false_per_image']:.2f} false / image"
                  + (f", true masks {100 * row['add_s_gt']:.1f}%" if gt_masks else ""))  # fmt: skip
    result = {"checkpoint": str(checkpoint), "min_visib_fract": min_visib_fract, "params": params or {},
              "splits": rows}  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    (out / "robustness.json").write_text(json.dumps(result, indent=1) + "\n")
    (out / "robustness.md").write_text(markdown(result))
    return result


def markdown(result: dict) -> str:
    rows = result["splits"]
    names = sorted({n for r in rows.values() for n in r["add_s_per_object"]})
    lines = [f"Checkpoint `{result['checkpoint']}`, pose_node's defaults and publish thresholds, instances at least "
             f"{100 * result['min_visib_fract']:.0f}% visible. ADD(-S) at 0.1 d, mean over objects; recall of the "
             "first stage (box IoU >= 0.5, right class).", "",
             "| Split | role | frames | instances | end to end | true masks | min recall | mean recall | "
             "false / image |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    pct = lambda v: f"{100 * v:.1f}" if v == v else "-"  # noqa: E731  (NaN -> "-")
    for name, r in rows.items():
        lines.append(f"| {name} | {r['role']} | {r['frames']} | {r['instances']} | {pct(r['add_s'])} | "
                     f"{pct(r['add_s_gt']) if 'add_s_gt' in r else '-'} | {pct(r['recall_min'])} | "
                     f"{pct(r['recall_mean'])} | {r['false_per_image']:.2f} |")  # fmt: skip
    lines += ["", "Per object, end to end ADD(-S) / recall:", "",
              "| Split | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]  # fmt: skip
    for name, r in rows.items():
        nan = float("nan")
        cells = [f"{pct(r['add_s_per_object'].get(n, nan))} / {pct(r['recall_per_object'].get(n, nan))}"
                 for n in names]  # fmt: skip
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
