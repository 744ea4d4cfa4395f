"""Commands that train and score: train-pose, train-seg, ablation, evaluate.

Each command's arguments (``add_<command>``) sit next to its handler; modules are imported when
the command runs, so that ``rgbd-pose --help`` stays fast."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .common import MESHES_HELP, node_param, objects_arg


def add_train(sub) -> None:
    for name, helptext in (
        ("train-pose", "train the pose network on a BOP dataset"),
        ("train-seg", "train the segmentation network on a BOP dataset"),
    ):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("--data", required=True, help="BOP dataset folder")
        p.add_argument("--split", default="train")
        p.add_argument("--objects", default=None, help="object-set YAML (default: the shipped demo.yaml)")
        p.add_argument("--meshes", default=None, help=MESHES_HELP)
        p.add_argument("--out", required=True, help="checkpoint directory (pose.pt / seg.pt go here)")
        p.add_argument("--config", default=None, help="training config YAML (config/train_*.yaml)")
        p.add_argument("--epochs", type=int)
        p.add_argument("--batch-size", type=int)
        p.add_argument("--lr", type=float)
        p.add_argument(
            "--net",
            choices=["lite", "paper"] if name == "train-pose" else ["lite", "mid", "paper"],
            help="network config"
            + (
                ""
                if name == "train-pose"
                else " (mid: lite with wider deep stages; --init from a lite checkpoint widens it)"
            ),
        )
        p.add_argument("--seed", type=int)
        p.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
        p.add_argument(
            "--init",
            metavar="CKPT_DIR",
            help="start from this checkpoint directory's weights "
            "(fine-tuning: fresh optimizer, epoch 0); --resume wins once --out holds a checkpoint",
        )
        p.add_argument("--device", default="auto", help="auto, cpu or cuda")
        if name == "train-pose":
            p.add_argument("--val-split", default=None, help="validation split (default: hold out scenes)")
            p.add_argument("--n-anchors", type=int, choices=[12, 24, 60])
            p.add_argument("--workers", type=int)
            p.add_argument("--lr-schedule", choices=["none", "paper"])
            p.add_argument(
                "--mask-noise",
                type=float,
                help="probability of a segmenter-like error in a sample's mask (default 0: clean masks)",
            )
            p.set_defaults(func=_cmd_train_pose)
        else:
            p.add_argument(
                "--depth-input",
                choices=["none", "normals"],
                help="normals: the SegNet also sees the depth's surface normals",
            )
            p.add_argument(
                "--normal-window",
                type=int,
                help="those normals from the depth smoothed over +-w "
                "pixels (default 0: neighbours; docs/robustness.md)",
            )
            p.add_argument(
                "--input-focal",
                type=float,
                help="run the SegNet on images scaled to this focal "
                "length [px] (default 0: a fixed input_scale; docs/robustness.md)",
            )
            p.set_defaults(func=_cmd_train_seg)
        p.add_argument(
            "--lr-drop-epoch", type=int, help="from this epoch on (0-based) the rate is lr x lr_drop_factor (0 = never)"
        )
        p.add_argument("--lr-drop-factor", type=float, help="the factor of --lr-drop-epoch (default 0.1)")


def _cmd_train_pose(args: argparse.Namespace) -> int:
    from model.offline.train import TrainPoseConfig, load_config, train_pose

    cfg = load_config(
        TrainPoseConfig,
        args.config,
        {
            "epochs": args.epochs,
            "batch_size": args.batch_size,
            "lr": args.lr,
            "net": args.net,
            "n_anchors": args.n_anchors,
            "seed": args.seed,
            "workers": args.workers,
            "lr_schedule": args.lr_schedule,
            "lr_drop_epoch": args.lr_drop_epoch,
            "lr_drop_factor": args.lr_drop_factor,
            "mask_noise": args.mask_noise,
        },
    )
    summary = train_pose(
        args.data,
        objects_arg(args.objects),
        args.out,
        cfg,
        split=args.split,
        val_split=args.val_split,
        resume=args.resume,
        device=args.device,
        init=args.init,
    )
    last = summary["history"][-1] if summary["history"] else {}
    print(
        f"pose net: {summary['train_instances']} training instances, {summary['seconds']:.0f} s on "
        f"{summary['device']}; last validation {json.dumps(last)}; wrote {args.out}/pose.pt"
    )
    return 0


def _cmd_train_seg(args: argparse.Namespace) -> int:
    from model.offline.train import TrainSegConfig, load_config, train_seg

    cfg = load_config(
        TrainSegConfig,
        args.config,
        {
            "epochs": args.epochs,
            "batch_size": args.batch_size,
            "lr": args.lr,
            "net": args.net,
            "seed": args.seed,
            "depth_input": args.depth_input,
            "normal_window": args.normal_window,
            "input_focal": args.input_focal,
            "lr_drop_epoch": args.lr_drop_epoch,
            "lr_drop_factor": args.lr_drop_factor,
        },
    )
    summary = train_seg(
        args.data,
        objects_arg(args.objects),
        args.out,
        cfg,
        split=args.split,
        resume=args.resume,
        device=args.device,
        init=args.init,
    )
    print(
        f"seg net: {summary['frames']} frames, {summary['seconds']:.0f} s on {summary['device']}; "
        f"wrote {args.out}/seg.pt"
    )
    return 0


def add_ablation(sub) -> None:
    p = sub.add_parser("ablation", help="train and score each variant of the method (anchors, L_reg, regression, ...)")
    p.add_argument("--data", required=True, help="BOP dataset to train on")
    p.add_argument("--split", default="train")
    p.add_argument("--test-data", default=None, help="BOP dataset to score on (default: --data)")
    p.add_argument("--test-split", default="test")
    p.add_argument("--objects", default=None, help="object-set YAML (default: the shipped demo.yaml)")
    p.add_argument("--meshes", default=None, help=MESHES_HELP)
    p.add_argument("--out", required=True)
    p.add_argument("--config", default=None, help="base training config: the full method (config/train_pose_lite.yaml)")
    p.add_argument("--epochs", type=int)
    p.add_argument("--max-steps-per-epoch", type=int, help="the same budget for every variant")
    p.add_argument("--seed", type=int)
    p.add_argument("--variants", nargs="+", metavar="NAME", help="a subset of model/offline/ablation.py VARIANTS")
    p.add_argument("--device", default="auto")
    p.set_defaults(func=_cmd_ablation)


def _cmd_ablation(args: argparse.Namespace) -> int:
    from model.offline.ablation import markdown, run_ablation
    from model.offline.train import TrainPoseConfig, load_config

    base = load_config(
        TrainPoseConfig,
        args.config,
        {"epochs": args.epochs, "seed": args.seed, "max_steps_per_epoch": args.max_steps_per_epoch},
    )
    rows = run_ablation(
        args.data,
        objects_arg(args.objects),
        args.out,
        base,
        args.test_data or args.data,
        test_split=args.test_split,
        variants=args.variants,
        train_split=args.split,
        device=args.device,
    )
    print(markdown(rows), end="")
    print(f"wrote {args.out}/ablation.json, ablation.md")
    return 0


def add_evaluate(sub) -> None:
    p = sub.add_parser("evaluate", help="run the full pipeline on a BOP split and score it")
    p.add_argument("--checkpoint", required=True, help="checkpoint directory with pose.pt and seg.pt")
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--out", required=True)
    p.add_argument("--gt-masks", action="store_true", help="use ground-truth masks: scores the pose stage alone")
    p.add_argument("--device", default="cpu")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument(
        "--param",
        type=node_param,
        action="append",
        metavar="NAME=VALUE",
        help="a pose_node parameter of the pipeline or the publish thresholds, e.g. --param "
        "verify_top_k=0 (repeatable); the defaults are pose_node's, so evaluate scores the node's "
        "pipeline",
    )
    p.add_argument(
        "--min-visib-fract",
        type=float,
        default=0.1,
        help="score only ground-truth instances at least "
        "this visible (BOP's rule; default %(default)s; 0 = all, hidden ones count as failures)",
    )
    p.add_argument(
        "--publish-thresholds",
        action="store_true",
        help="count only the detections pose_node would "
        "publish (max_sigma, min_inlier_ratio, min_seg_score, min_confidence: the node's defaults or "
        "--param's): what the node publishes",
    )
    p.add_argument(
        "--frame-rate",
        type=float,
        default=30.0,
        help="with --param mode=track: the camera rate a scene's frames are streamed at [Hz] (default: %(default)s)",
    )
    p.add_argument(
        "--mask-bands",
        action="store_true",
        help="instead: pose each instance with its true class from its true mask, its best SegNet proposal "
        "and its best depth segment, grouped by that proposal's IoU (writes mask_bands.json; three pose "
        "estimates per instance)",
    )
    p.set_defaults(func=_cmd_evaluate)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from model.inference.publish import read_chosen_thresholds
    from model.offline.evaluate import evaluate
    from pose_node.install import resolve_checkpoint
    from pose_node.params import BY_NAME, default_params, pipeline_config, publish_thresholds, sequence_settings

    params = dict(args.param or [])
    scored = ("pipeline.", "publish.", "track.")
    stream = {
        *("mode", "redetect_period_s", "redetect_still_period_s", "redetect_untracked_only"),
        *("id_gate", "id_grace_s", "max_instances"),
    }
    unused = sorted(
        k for k in params if k in BY_NAME and k not in stream and not (BY_NAME[k].sets or "").startswith(scored)
    )
    if unused:
        print(
            f"rgbd-pose evaluate: error: {', '.join(unused)} do not change what evaluate scores (it takes the "
            "pipeline's parameters, the publish thresholds, and mode with the tracking parameters)",
            file=sys.stderr,
        )
        return 2
    params.setdefault("mode", "detect")  # every frame detected, unless --param mode=track
    try:
        get = default_params(params)
    except ValueError as exc:
        print(f"rgbd-pose evaluate: error: {exc}", file=sys.stderr)
        return 2
    if args.mask_bands:
        from model.offline.mask_quality import mask_bands, mask_bands_table

        b = mask_bands(
            args.checkpoint,
            args.data,
            args.split,
            args.out,
            args.device,
            args.max_frames,
            config=pipeline_config(get),
            min_visib_fract=args.min_visib_fract,
        )
        print(mask_bands_table(b), end="")
        print(f"wrote {args.out}/mask_bands.json")
        return 0 if b["instances"] else 1
    chosen = read_chosen_thresholds(resolve_checkpoint(args.checkpoint))  # the node's, for thresholds at -1
    m = evaluate(
        args.checkpoint,
        args.data,
        args.split,
        args.out,
        gt_masks=args.gt_masks,
        device=args.device,
        max_frames=args.max_frames,
        config=pipeline_config(get),
        min_visib_fract=args.min_visib_fract,
        publish=publish_thresholds(get, chosen) if args.publish_thresholds else None,
        sequence=sequence_settings(get, chosen) if get("mode") == "track" else None,
        frame_rate_hz=args.frame_rate,
    )
    print((Path(args.out) / "metrics.md").read_text(), end="")
    print(f"wrote {args.out}/results.csv, metrics.json, metrics.md, accuracy_curves.png")
    return 0 if m["instances"] else 1
