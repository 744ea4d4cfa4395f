"""``rgbd-pose``: one command line with subcommands.

Each subcommand's module is imported when it runs, so
that ``rgbd-pose --help`` stays fast and needs neither torch nor rclpy.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import __version__


def _cmd_bench(args: argparse.Namespace) -> int:
    from . import bench

    results = bench.run(Path(args.out), quick=args.quick, only=args.only, soak_minutes=args.soak_minutes)
    print(bench.to_markdown(results), end="")
    print(f"wrote {Path(args.out) / 'bench.json'}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from . import demo

    return demo.run(seconds=args.seconds, detect_seconds=args.detect_seconds, out=args.out)


def _cmd_synth(args: argparse.Namespace) -> int:
    import yaml

    from model.offline.synth import generate
    from model.offline.synth_config import SynthConfig, synth_config

    from .resources import config_file

    values = yaml.safe_load(Path(args.config).read_text()) or {} if args.config else {}
    values.update(
        {
            k: v
            for k in SynthConfig.__dataclass_fields__  # the field flags that were given
            if k != "split" and (v := getattr(args, k, None)) is not None
        }
    )
    if args.depth_noise:
        values["depth_model"] = "gaussian"
    cfg = synth_config(split=args.split, **values)
    objects = args.objects or str(config_file("objects/demo.yaml"))
    stats = generate(
        objects,
        args.out,
        args.scenes,
        args.images_per_scene,
        args.seed,
        args.workers,
        cfg,
        first_scene=args.first_scene,
    )
    print(
        f"wrote {stats['images']} images in {stats['scenes']} scenes to {args.out}/{args.split} in "
        f"{stats['seconds']:.1f} s: {stats['fps']:.2f} frames/s with {stats['workers']} worker(s)"
    )
    return 0


def _cmd_robustness(args: argparse.Namespace) -> int:
    from . import robustness

    splits = robustness.select(robustness.load_suite(args.suite), args.splits, args.role)
    robustness.render(args.data, splits, args.objects, args.workers)
    if args.render_only:
        return 0
    from pose_node.install import resolve_checkpoint

    params = dict(args.param or [])
    if args.sweep:
        params.update(min_seg_score=0.0, min_confidence=0.0)  # every detection the others pass, for the sweep
    result = robustness.run(
        resolve_checkpoint(args.checkpoint),
        args.data,
        splits,
        args.out,
        min_visib_fract=args.min_visib_fract,
        masks=args.masks,
        device=args.device,
        params=params,
    )
    print(robustness.markdown(result), end="")
    if args.sweep and args.masks != "true":
        dirs = [Path(args.out) / s.name for s in splits]
        print(
            "\nthreshold sweep per split (right: instances found with ADD(-S) < 0.1 d, mean over objects):\n\n"
            "| split | min_seg_score | min_confidence | min recall | mean recall | right | false / image |\n"
            "|---|---|---|---|---|---|---|"
        )
        per_split = {d.name: robustness.sweep_scores([d], confidences=robustness.CONFIDENCES) for d in dirs}
        for name, sweep in per_split.items():
            for r in sweep:
                print(
                    f"| {name} | {r['min_seg_score']:.2f} | {r['min_confidence']:.2f} | "
                    f"{100 * r['min_recall']:.1f} | {100 * r['mean_recall']:.1f} | {100 * r['mean_right']:.1f} | "
                    f"{r['false_per_image']:.2f} |"
                )
        best = robustness.choose_thresholds(per_split)
        print(
            "\nbest: none keeps every split at <= 0.2 false detections per image"
            if best is None
            else f"\nbest (highest mean right with <= 0.2 false detections per image on every split): min_seg_score "
            f"{best['min_seg_score']}, min_confidence {best['min_confidence']}, mean right "
            f"{100 * best['mean_right']:.1f}"
        )
    print(f"wrote {args.out}/robustness.md, robustness.json and one evaluation folder per split")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from model.inference.confidence import CONFIDENCE_FILE
    from model.inference.uncertainty import COVARIANCE_FILE, MIN_DETECTIONS
    from pose_node.install import resolve_checkpoint

    from . import robustness
    from .calibrate import calibrate

    splits = robustness.select(robustness.load_suite(args.suite), args.splits, "calib")
    ckpt = resolve_checkpoint(args.checkpoint)
    model, cov = calibrate(
        ckpt,
        args.data,
        splits,
        args.work,
        args.out,
        device=args.device,
        objects_yaml=args.objects,
        workers=args.workers,
        params=dict(args.param or []),
    )
    fit = model.fitted_on or {}
    print(
        f"fitted on {fit.get('detections')} detections ({fit.get('right')} right) of {fit.get('splits')}: "
        + ", ".join(f"{n} {w:+.2f}" for n, w in zip(model.features, model.weights, strict=True))
    )
    out = Path(args.out or ckpt)
    if cov is None:
        print(
            f"covariance not fitted: fewer than {MIN_DETECTIONS} published true detections on these splits; "
            f"{out / COVARIANCE_FILE} left as it was"
        )
        print(f"wrote {out / CONFIDENCE_FILE}")
        return 0
    for name, v in (cov.fitted_on or {}).get("components", {}).items():
        print(f"covariance {name}: {v['samples']} error samples, likelihood fit scaled by {v['scale']:.2f}")
    print(f"wrote {out / CONFIDENCE_FILE} and {out / COVARIANCE_FILE}")
    return 0


def _objects_arg(value: str | None) -> str:
    from .resources import config_file

    return value or str(config_file("objects/demo.yaml"))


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
        _objects_arg(args.objects),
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
        _objects_arg(args.objects),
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


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from model.offline.evaluate import evaluate
    from pose_node.params import BY_NAME, default_params, pipeline_config, publish_thresholds, sequence_settings

    params = dict(args.param or [])
    scored = ("pipeline.", "publish.", "track.")
    stream = {"mode", "redetect_period_s", "id_gate", "id_grace_s", "max_instances"}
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
        publish=publish_thresholds(get) if args.publish_thresholds else None,
        sequence=sequence_settings(get) if get("mode") == "track" else None,
        frame_rate_hz=args.frame_rate,
    )
    print((Path(args.out) / "metrics.md").read_text(), end="")
    print(f"wrote {args.out}/results.csv, metrics.json, metrics.md, accuracy_curves.png")
    return 0 if m["instances"] else 1


def _cmd_fit(args: argparse.Namespace) -> int:
    from .fit import fit, load_fit_config

    report = fit(
        args.objects,
        args.out,
        hours=args.hours,
        meshes=args.meshes,
        work=args.work,
        config=load_fit_config(args.config),
        device=args.device,
        workers=args.workers,
    )
    v = report["validation"]
    print(
        f"{args.out}: validation mean ADD(-S) {100 * v['predicted']['add_s_accuracy_0.1d']:.1f}% end to end, "
        f"{100 * v['true']['add_s_accuracy_0.1d']:.1f}% with true masks; pose_node -p checkpoint:={args.out}"
    )
    return 0


def _cmd_export_checkpoint(args: argparse.Namespace) -> int:
    from model.inference.checkpoint import export_checkpoint_dir

    sizes = export_checkpoint_dir(args.src, args.dst, args.objects)
    print(", ".join(f"{args.dst}/{k}: {v / 1e6:.1f} MB" for k, v in sizes.items()))
    return 0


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
        _objects_arg(args.objects),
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


def _cmd_bag_from_bop(args: argparse.Namespace) -> int:
    from .bags import BagTopics, bag_from_bop

    topics = BagTopics(gt_prefix=args.gt_topic_prefix).with_overrides(args.topics)
    s = bag_from_bop(
        args.data,
        args.out,
        split=args.split,
        storage=args.storage,
        rate_hz=args.rate,
        objects_yaml=args.objects,
        topics=topics,
        max_frames=args.max_frames,
        masks=args.masks,
        progress=True,
    )
    print(
        f"wrote {s['bag']} ({s['storage']}): {s['frames']} frames at {s['rate_hz']} Hz, "
        f"ground truth for {', '.join(s['objects'])}"
    )
    if s["ground_truth_ids_not_in_object_set"]:
        print(
            f"note: obj_ids {s['ground_truth_ids_not_in_object_set']} are not in the object set; no ground truth "
            "topic was written for them"
        )
    return 0


def _node_param(text: str) -> tuple[str, object]:
    import yaml

    key, sep, value = text.partition(":=") if ":=" in text else text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--param takes NAME=VALUE (a pose_node parameter), got {text!r}")
    parsed = yaml.safe_load(value) if value else ""
    if isinstance(parsed, str):  # YAML 1.1 reads 1e-3 as a string; ROS reads it as a double
        try:
            parsed = float(parsed)
        except ValueError:
            pass
    return key, parsed


def _cmd_replay_eval(args: argparse.Namespace) -> int:
    from .bags import BagError, BagTopics
    from .replay import replay_eval

    try:
        topics = BagTopics(gt_prefix=args.gt_topic_prefix).with_overrides(args.topics)
        m = replay_eval(
            args.bag,
            args.checkpoint,
            args.out,
            topics=topics,
            gt_dir=args.gt,
            gt_split=args.gt_split,
            mode=args.mode,
            realtime=args.realtime,
            min_add=args.min_add,
            params=dict(args.param or []),
        )
    except BagError as exc:
        print(f"rgbd-pose replay-eval: error: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:  # the node did not start, died or answered nothing: not a quality verdict
        print(f"rgbd-pose replay-eval: the replay failed: {exc}", file=sys.stderr)
        return 3
    print((Path(args.out) / "metrics.md").read_text(), end="")
    print(f"wrote {args.out}/results.csv, metrics.json, metrics.md, accuracy_curves.png")
    passed = m["replay"]["passed"]
    if passed is False:
        print(
            f"rgbd-pose replay-eval: mean ADD(-S) {m['mean']['add_s_accuracy_0.1d']:.3f} is below --min-add "
            f"{args.min_add}",
            file=sys.stderr,
        )
        return 1
    return 0


MESHES_HELP = "the directory of the object set's meshes, when the YAML names them by file name (docs/data.md)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rgbd-pose",
        description="rgbd_pose: 6D object pose estimation from RGB-D (Tian et al., ICRA 2020) for ROS 2.",
    )
    parser.add_argument("--version", action="version", version=f"rgbd-pose {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("bench", help="run the benchmark suite; writes OUT/bench.json and OUT/bench.md")
    p.add_argument("--out", default="bench_out", help="output folder (default: %(default)s)")
    p.add_argument("--quick", action="store_true", help="fewer repeats")
    p.add_argument("--only", nargs="+", metavar="NAME", help="run only these benchmarks ('soak': the soak alone)")
    p.add_argument(
        "--soak-minutes",
        type=float,
        default=0.0,
        metavar="N",
        help="also run the soak: pose_node against a 30 Hz stream for N minutes after a 2-minute "
        "warm-up, sampling RSS, CPU and the diagnostics counters (writes OUT/soak/)",
    )
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("synth", help="render a synthetic BOP dataset of an object set with pybullet")
    p.add_argument("--objects", default=None, help="object-set YAML (default: the shipped config/objects/demo.yaml)")
    p.add_argument("--meshes", default=None, help=MESHES_HELP)
    p.add_argument("--out", required=True, help="output dataset folder")
    p.add_argument("--scenes", type=int, default=10)
    p.add_argument("--first-scene", type=int, default=0, help="id of the first scene (grows a dataset; default 0)")
    p.add_argument("--images-per-scene", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=None, help="parallel processes (default: CPU count)")
    p.add_argument("--split", default="train", help="BOP split folder name (default: %(default)s)")
    p.add_argument("--config", default=None, help="SynthConfig YAML (e.g. config/synth_wide.yaml); flags win")
    from model.offline.synth_config import APPEARANCES, DEPTH_MODELS, DISTRACTOR_SETS, FLOORS, SynthConfig

    d = SynthConfig()
    for flag, kind, nargs, helptext in (
        ("width", int, None, "image width [px]"),
        ("height", int, None, "image height [px]"),
        ("focal", float, 2, "focal length range [px], drawn per scene (default: fx = fy = 600)"),
        ("principal_offset", float, None, "principal point moved up to this many px from the centre, per scene"),
        ("distance", float, 2, "camera distance range [m]"),
        ("elevation_deg", float, 2, "camera elevation range"),
        ("objects_per_scene", int, 2, "objects of the set per scene, one instance each"),
        ("distractors", int, 2, "distractors per scene"),
        ("drop_area", float, None, "side of the square the objects are dropped over [m] (smaller: more occlusion)"),
        ("ambient", float, 2, "lighting: ambient coefficient range"),
        ("diffuse", float, 2, "diffuse range"),
        ("specular", float, 2, "specular range"),
        ("light_colour_min", float, None, "light colour channels in [x, 1]"),
        ("shadow", int, 2, "shadows off (0) / on (1), drawn from this range"),
        ("depth_noise_scale", float, None, "multiplies the depth model's noise"),
        ("depth_holes", float, None, "fraction of depth pixels dropped (and edges)"),
    ):
        flagname = "--" + flag.replace("_", "-").replace("-deg", "")
        p.add_argument(
            flagname, dest=flag, type=kind, nargs=nargs, default=None, help=f"{helptext} (default: {getattr(d, flag)})"
        )
    for flag, kinds in (
        ("appearance", APPEARANCES),
        ("distractor_set", DISTRACTOR_SETS),
        ("floor", FLOORS),
        ("depth_model", DEPTH_MODELS),
    ):
        p.add_argument(
            "--" + flag.replace("_", "-"),
            dest=flag,
            choices=(*kinds, "mixed"),
            default=None,
            help=f"model/offline/synth_config.py SynthConfig.{flag} (default: {getattr(d, flag)})",
        )
    p.add_argument("--depth-noise", action="store_true", help="the same as --depth-model gaussian")
    p.set_defaults(func=_cmd_synth)

    p = sub.add_parser("robustness", help="render the robustness suite's splits and score a checkpoint on each")
    p.add_argument("--data", required=True, help="dataset folder of the suite's splits (rendered when missing)")
    p.add_argument("--checkpoint", default=None, help="checkpoint directory (default: the shipped checkpoints/demo)")
    p.add_argument("--out", default="eval/robustness", help="output folder (default: %(default)s)")
    p.add_argument("--suite", default=None, help="suite YAML (default: config/robustness_suite.yaml)")
    p.add_argument("--splits", nargs="+", metavar="NAME", help="only these splits")
    p.add_argument(
        "--role",
        choices=["all", "val", "test", "calib"],
        default="all",
        help="only val, test or calib splits (all: val and test)",
    )
    p.add_argument("--objects", default=None, help="object-set YAML (default: the shipped demo.yaml)")
    p.add_argument("--meshes", default=None, help=MESHES_HELP)
    p.add_argument("--workers", type=int, default=None, help="rendering processes (default: CPU count)")
    p.add_argument("--render-only", action="store_true", help="render the missing splits and stop")
    p.add_argument(
        "--masks",
        choices=["both", "predicted", "true"],
        default="both",
        help="end to end (predicted), the pose stage alone (true: does not depend on the SegNet), or both (default)",
    )
    p.add_argument(
        "--min-visib-fract", type=float, default=0.3, help="score instances at least this visible (default %(default)s)"
    )
    p.add_argument(
        "--param",
        action="append",
        type=_node_param,
        metavar="NAME=VALUE",
        help="a pose_node parameter other than its default (repeatable)",
    )
    p.add_argument(
        "--sweep",
        action="store_true",
        help="score with min_seg_score and min_confidence 0, print "
        "recall, right poses and false detections per image per split at other values of both, and the "
        "pair with the most right poses at <= 0.2 false detections per image on every split (run it "
        "on val splits only)",
    )
    p.add_argument("--device", default="cpu")
    p.set_defaults(func=_cmd_robustness)

    p = sub.add_parser(
        "calibrate",
        help="fit a checkpoint's detection confidence (confidence.json) and pose covariance (covariance.json) on "
        "the robustness suite's calib splits",
    )
    p.add_argument("--data", required=True, help="dataset folder of the suite's splits (rendered when missing)")
    p.add_argument("--checkpoint", default=None, help="checkpoint directory (default: the shipped checkpoints/demo)")
    p.add_argument(
        "--out", default=None, help="folder for confidence.json and covariance.json (default: the checkpoint)"
    )
    p.add_argument("--work", default="eval/calibrate", help="evaluation folders (default: %(default)s)")
    p.add_argument("--suite", default=None, help="suite YAML (default: config/robustness_suite.yaml)")
    p.add_argument("--splits", nargs="+", metavar="NAME", help="only these calib splits (default: every one)")
    p.add_argument("--objects", default=None, help="object-set YAML (default: the shipped demo.yaml)")
    p.add_argument("--meshes", default=None, help=MESHES_HELP)
    p.add_argument("--workers", type=int, default=None, help="rendering processes (default: CPU count)")
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--param",
        type=_node_param,
        action="append",
        metavar="NAME=VALUE",
        help="a pose_node parameter of the pipeline the fit is for, e.g. --param depth_proposals=true (repeatable)",
    )
    p.set_defaults(func=_cmd_calibrate)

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
        type=_node_param,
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

    p = sub.add_parser(
        "fit",
        help="from an object set to a checkpoint in one command: render, train both networks, calibrate, report "
        "(resumable; docs/fit.md)",
    )
    p.add_argument("--objects", required=True, help="object-set YAML (config/objects/*.yaml or your own)")
    p.add_argument("--meshes", default=None, help=MESHES_HELP)
    p.add_argument("--out", required=True, help="the checkpoint directory to write (pose_node checkpoint:=OUT)")
    p.add_argument(
        "--hours",
        type=float,
        default=8.0,
        help="wall-clock budget over every run of this command (default: %(default)s)",
    )
    p.add_argument("--work", default=None, help="data, training runs and state (default: OUT.work)")
    p.add_argument("--config", default=None, help="a YAML of rgbd_pose/fit.py FitConfig fields")
    p.add_argument("--device", default="auto", help="training device (default: cuda when available)")
    p.add_argument("--workers", type=int, default=None, help="rendering processes (default: CPU count)")
    p.set_defaults(func=_cmd_fit)

    p = sub.add_parser("export-checkpoint", help="copy a checkpoint directory without its optimizer state (to ship)")
    p.add_argument("src")
    p.add_argument("dst")
    p.add_argument(
        "--objects",
        default=None,
        help="object-set YAML whose symmetry declarations replace the pose "
        "checkpoint's (the same objects; a symmetric/asymmetric change needs retraining)",
    )
    p.add_argument("--meshes", default=None, help=MESHES_HELP)
    p.set_defaults(func=_cmd_export_checkpoint)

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

    from pose_node.params import REALSENSE_TOPICS

    topics_help = (
        "topics: KEY=/topic with KEY rgb, depth, camera_info or mask (defaults, a RealSense driver's: "
        + ", ".join(REALSENSE_TOPICS.values())
        + ")"
    )
    p = sub.add_parser("bag-from-bop", help="write a BOP split as a rosbag2: rgb8, 16UC1 mm, camera_info, ground truth")
    p.add_argument("data", help="BOP dataset folder")
    p.add_argument("--out", required=True, help="bag folder to create")
    p.add_argument("--split", default="test")
    p.add_argument("--storage", choices=["mcap", "sqlite3"], default="mcap")
    p.add_argument("--rate", type=float, default=10.0, help="frames per second of the bag (default: %(default)s)")
    p.add_argument("--objects", default=None, help="object-set YAML naming the ground-truth topics (default: demo)")
    p.add_argument("--meshes", default=None, help=MESHES_HELP)
    p.add_argument("--topics", nargs="+", metavar="KEY=TOPIC", help=topics_help)
    p.add_argument("--gt-topic-prefix", default="/ground_truth", help="ground truth on PREFIX/<object>/poses")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument(
        "--masks",
        action="store_true",
        help="also write ground-truth label images on the mask topic "
        "(replay-eval --param use_external_mask=true then scores the pose stage alone)",
    )
    p.set_defaults(func=_cmd_bag_from_bop)

    p = sub.add_parser("replay-eval", help="replay a bag through pose_node and score it against ground truth")
    p.add_argument("bag", help="rosbag2 folder (mcap or sqlite3), e.g. from ros2 bag record or bag-from-bop")
    p.add_argument("--checkpoint", default=None, help="checkpoint directory (default: the shipped checkpoints/demo)")
    p.add_argument("--out", required=True)
    p.add_argument("--topics", nargs="+", metavar="KEY=TOPIC", help=topics_help)
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--gt",
        default=None,
        metavar="BOP_DIR",
        help="ground truth from the BOP dataset the bag was made from (frame i = its i-th image)",
    )
    g.add_argument(
        "--gt-topic-prefix",
        default="/ground_truth",
        help="ground truth from PoseArrays on PREFIX/<object>/poses in the bag (default: %(default)s)",
    )
    p.add_argument("--gt-split", default="test", help="split of --gt (default: %(default)s)")
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--realtime", action="store_true", help="keep the bag's timing; the node drops what it cannot keep up with"
    )
    g.add_argument(
        "--as-fast-as-possible",
        dest="realtime",
        action="store_false",
        help="next frame once the previous one is answered (default)",
    )
    p.add_argument(
        "--mode",
        choices=["node", "in-process"],
        default="node",
        help="a pose_node process over loopback DDS (default), or its frame code in this process",
    )
    p.add_argument("--min-add", type=float, default=None, help="exit 1 when mean ADD(-S) accuracy is below this")
    p.add_argument(
        "--param",
        type=_node_param,
        action="append",
        metavar="NAME=VALUE",
        help="a pose_node parameter, e.g. --param max_sigma=0.4 (repeatable)",
    )
    p.set_defaults(func=_cmd_replay_eval)

    p = sub.add_parser("demo", help="pose_node on a synthetic camera stream over loopback DDS, scored against GT")
    p.add_argument(
        "--seconds", type=float, default=12.0, help="stream length through the default mode (default: %(default)s)"
    )
    p.add_argument(
        "--detect-seconds", type=float, default=5.0, help="stream length through mode detect (default: %(default)s)"
    )
    p.add_argument("--out", default="demo_out", help="folder for overlay.png (default: %(default)s)")
    p.set_defaults(func=_cmd_demo)
    return parser


def _with_meshes(args: argparse.Namespace) -> None:
    """--objects YAML --meshes DIR: every stage reads a copy of the YAML with absolute mesh paths."""
    if getattr(args, "meshes", None) is None or args.command == "fit":  # fit keeps its copy in its work folder
        return
    import hashlib
    import tempfile

    from model.inference.objects import resolved_object_set

    from .resources import config_file

    objects = Path(args.objects or config_file("objects/demo.yaml")).resolve()
    key = hashlib.sha1(f"{objects}|{Path(args.meshes).resolve()}".encode()).hexdigest()[:12]
    out = Path(tempfile.gettempdir()) / "rgbd_pose_objects" / f"{objects.stem}-{key}.yaml"
    args.objects = str(resolved_object_set(objects, args.meshes, out))


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        _with_meshes(args)
        return int(args.func(args))
    except (ValueError, FileNotFoundError) as exc:
        print(f"rgbd-pose {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
