"""Commands that make data and checkpoints: synth, robustness, calibrate, fit, export-checkpoint.

Each command's arguments (``add_<command>``) sit next to its handler; modules are imported when
the command runs, so that ``rgbd-pose --help`` stays fast."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import MESHES_HELP, node_param


def add_synth(sub) -> None:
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
        ("extra_instances", int, 2, "then more instances of objects already in the scene"),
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


def _cmd_synth(args: argparse.Namespace) -> int:
    import yaml

    from model.offline.synth import generate
    from model.offline.synth_config import SynthConfig, synth_config

    from ..resources import config_file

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


def add_robustness(sub) -> None:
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
        type=node_param,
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


def _cmd_robustness(args: argparse.Namespace) -> int:
    from .. import robustness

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
            f"{100 * best['mean_right']:.1f}; pose_node takes a checkpoint's pair from its publish.json "
            '(docs/node.md: {"min_seg_score": .., "min_confidence": ..})'
        )
    print(f"wrote {args.out}/robustness.md, robustness.json and one evaluation folder per split")
    return 0


def add_calibrate(sub) -> None:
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
        type=node_param,
        action="append",
        metavar="NAME=VALUE",
        help="a pose_node parameter of the pipeline the fit is for, e.g. --param depth_proposals=true (repeatable)",
    )
    p.set_defaults(func=_cmd_calibrate)


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from model.inference.confidence import CONFIDENCE_FILE
    from model.inference.uncertainty import COVARIANCE_FILE, MIN_DETECTIONS
    from pose_node.install import resolve_checkpoint

    from .. import robustness
    from ..calibrate import calibrate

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


def add_fit(sub) -> None:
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


def _cmd_fit(args: argparse.Namespace) -> int:
    from ..fit import fit, load_fit_config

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


def add_export_checkpoint(sub) -> None:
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


def _cmd_export_checkpoint(args: argparse.Namespace) -> int:
    from model.inference.checkpoint import export_checkpoint_dir

    sizes = export_checkpoint_dir(args.src, args.dst, args.objects)
    print(", ".join(f"{args.dst}/{k}: {v / 1e6:.1f} MB" for k, v in sizes.items()))
    return 0
