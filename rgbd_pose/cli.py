"""``rgbd-pose``: one command line with subcommands.

Each subcommand's arguments and handler live side by side in rgbd_pose/commands/ (data, training,
runtime); what a handler needs is imported when it runs, so that ``rgbd-pose --help`` stays fast.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import __version__
from .commands import data, runtime, training


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rgbd-pose",
        description="rgbd_pose: 6D object pose estimation from RGB-D (Tian et al., ICRA 2020) for ROS 2.",
    )
    parser.add_argument("--version", action="version", version=f"rgbd-pose {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    runtime.add_bench(sub)
    data.add_synth(sub)
    data.add_robustness(sub)
    data.add_calibrate(sub)
    training.add_train(sub)
    training.add_evaluate(sub)
    data.add_fit(sub)
    data.add_export_checkpoint(sub)
    training.add_ablation(sub)
    runtime.add_bag_from_bop(sub)
    runtime.add_replay_eval(sub)
    runtime.add_demo(sub)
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
