"""``rgbd-pose ablation``: the method's design choices, each switched off in turn, scored alike.

Every variant trains the pose network from the same seed on the same data with the
same budget (``epochs`` x ``max_steps_per_epoch``), then is scored on a held-out split
with ground-truth masks, so only the pose stage differs: first with the paper's
choice (``PipelineConfig.paper()``: lowest sigma), then with the shipped settings
(``PipelineConfig()``: verification, ICP and twins, model/inference/refine.py). The table splits the mean
ADD(-S) accuracy into symmetric and asymmetric objects: the anchors are there for the
symmetric ones (method.md), and the regression baseline is expected to fail there.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

# name -> TrainPoseConfig overrides relative to the base config (the full method)
VARIANTS: dict[str, dict] = {
    "full (60 anchors)": {},
    "24 anchors": {"n_anchors": 24},
    "12 anchors": {"n_anchors": 12},
    "without L_reg": {"regulariser_weight": 0.0},
    "shared global feature": {"shared_global": True},
    "regression (ShapeMatch, no anchors)": {"rotation": "regression", "ranking_weight": 0.0},
    "without L_rank": {"ranking_weight": 0.0},
}


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name.lower()).strip("_")


def run_ablation(
    data,
    objects_yaml,
    out,
    base,
    test_data,
    test_split: str = "test",
    variants=None,
    train_split: str = "train",
    device: str = "auto",
    progress: bool = True,
) -> list[dict]:
    """Train and score each variant; writes OUT/<variant>/, OUT/ablation.json and OUT/ablation.md."""
    import torch

    from ..inference.config import PipelineConfig
    from .evaluate import evaluate
    from .train import train_pose

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    eval_device = ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device
    names = list(variants or VARIANTS)
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown ablation variants {unknown}; known: {list(VARIANTS)}")
    rows = []
    for name in names:
        cfg = replace(base, **VARIANTS[name])
        d = out / _slug(name)
        summary = train_pose(data, objects_yaml, d, cfg, split=train_split, device=device, progress=progress)
        m = evaluate(
            d,
            test_data,
            test_split,
            d / "eval",
            gt_masks=True,
            device=eval_device,
            progress=progress,
            config=PipelineConfig.paper(),
        )
        refined = evaluate(
            d,
            test_data,
            test_split,
            d / "eval_refined",
            gt_masks=True,
            device=eval_device,
            progress=progress,
            config=PipelineConfig(),
        )
        per = list(m["per_object"].values())
        sym = [v["add_s_accuracy_0.1d"] for v in per if v["symmetric"]]
        asym = [v["add_s_accuracy_0.1d"] for v in per if not v["symmetric"]]
        rows.append(
            {
                "variant": name,
                "overrides": VARIANTS[name],
                "n_anchors": cfg.n_anchors,
                "rotation": cfg.rotation,
                "add_s_accuracy_symmetric": float(np.mean(sym)) if sym else None,
                "add_s_accuracy_asymmetric": float(np.mean(asym)) if asym else None,
                "add_s_accuracy_mean": m["mean"]["add_s_accuracy_0.1d"],
                "add_s_auc_mean": m["mean"]["add_s_auc"],
                "add_s_accuracy_mean_refined": refined["mean"]["add_s_accuracy_0.1d"],
                "rotation_error_deg_median": m["mean"]["rotation_error_deg_median"],
                "train_seconds": summary["seconds"],
                "train_instances": summary["train_instances"],
                "epochs": cfg.epochs,
                "max_steps_per_epoch": cfg.max_steps_per_epoch,
                "test_instances": m["instances"],
            }
        )
        (out / "ablation.json").write_text(json.dumps(rows, indent=1) + "\n")  # after each: a long run keeps its rows
    (out / "ablation.md").write_text(markdown(rows))
    return rows


def markdown(rows: list[dict]) -> str:
    pct = lambda v: "n/a" if v is None else f"{100 * v:.1f}"  # noqa: E731
    lines = [
        "| Variant | ADD(-S) 0.1d symmetric | asymmetric | mean | ADD(-S) AUC | rot err med [deg] | "
        "mean, shipped refinement | train [s] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['variant']} | {pct(r['add_s_accuracy_symmetric'])} | {pct(r['add_s_accuracy_asymmetric'])} "
            f"| {pct(r['add_s_accuracy_mean'])} | {pct(r['add_s_auc_mean'])} | "
            f"{r['rotation_error_deg_median']:.1f} | {pct(r['add_s_accuracy_mean_refined'])} | "
            f"{r['train_seconds']:.0f} |"
        )
    return "\n".join(lines) + "\n"
