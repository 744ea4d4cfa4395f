"""evaluate's metrics as a markdown table and as accuracy curves."""

from __future__ import annotations

from pathlib import Path

import numpy as np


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
