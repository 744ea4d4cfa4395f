"""Commands that run the node or its parts: bench, demo, bag-from-bop, replay-eval.

Each command's arguments (``add_<command>``) sit next to its handler; modules are imported when
the command runs, so that ``rgbd-pose --help`` stays fast."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .common import MESHES_HELP, node_param


def add_bench(sub) -> None:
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


def _cmd_bench(args: argparse.Namespace) -> int:
    from .. import bench

    results = bench.run(Path(args.out), quick=args.quick, only=args.only, soak_minutes=args.soak_minutes)
    print(bench.to_markdown(results), end="")
    print(f"wrote {Path(args.out) / 'bench.json'}")
    return 0


def add_demo(sub) -> None:
    p = sub.add_parser("demo", help="pose_node on a synthetic camera stream over loopback DDS, scored against GT")
    p.add_argument(
        "--seconds", type=float, default=12.0, help="stream length through the default mode (default: %(default)s)"
    )
    p.add_argument(
        "--detect-seconds", type=float, default=5.0, help="stream length through mode detect (default: %(default)s)"
    )
    p.add_argument("--out", default="demo_out", help="folder for overlay.png (default: %(default)s)")
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    from .. import demo

    return demo.run(seconds=args.seconds, detect_seconds=args.detect_seconds, out=args.out)


def _topics_help() -> str:
    from pose_node.params import REALSENSE_TOPICS  # the node's table (no rclpy)

    return (
        "topics: KEY=/topic with KEY rgb, depth, camera_info or mask (defaults, a RealSense driver's: "
        + ", ".join(REALSENSE_TOPICS.values())
        + ")"
    )


def add_bag_from_bop(sub) -> None:
    p = sub.add_parser("bag-from-bop", help="write a BOP split as a rosbag2: rgb8, 16UC1 mm, camera_info, ground truth")
    p.add_argument("data", help="BOP dataset folder")
    p.add_argument("--out", required=True, help="bag folder to create")
    p.add_argument("--split", default="test")
    p.add_argument("--storage", choices=["mcap", "sqlite3"], default="mcap")
    p.add_argument("--rate", type=float, default=10.0, help="frames per second of the bag (default: %(default)s)")
    p.add_argument("--objects", default=None, help="object-set YAML naming the ground-truth topics (default: demo)")
    p.add_argument("--meshes", default=None, help=MESHES_HELP)
    p.add_argument("--topics", nargs="+", metavar="KEY=TOPIC", help=_topics_help())
    p.add_argument("--gt-topic-prefix", default="/ground_truth", help="ground truth on PREFIX/<object>/poses")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument(
        "--masks",
        action="store_true",
        help="also write ground-truth label images on the mask topic "
        "(replay-eval --param use_external_mask=true then scores the pose stage alone)",
    )
    p.set_defaults(func=_cmd_bag_from_bop)


def _cmd_bag_from_bop(args: argparse.Namespace) -> int:
    from ..bags import BagTopics, bag_from_bop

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


def add_replay_eval(sub) -> None:
    p = sub.add_parser("replay-eval", help="replay a bag through pose_node and score it against ground truth")
    p.add_argument("bag", help="rosbag2 folder (mcap or sqlite3), e.g. from ros2 bag record or bag-from-bop")
    p.add_argument("--checkpoint", default=None, help="checkpoint directory (default: the shipped checkpoints/demo)")
    p.add_argument("--out", required=True)
    p.add_argument("--topics", nargs="+", metavar="KEY=TOPIC", help=_topics_help())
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
        type=node_param,
        action="append",
        metavar="NAME=VALUE",
        help="a pose_node parameter, e.g. --param max_sigma=0.4 (repeatable)",
    )
    p.set_defaults(func=_cmd_replay_eval)


def _cmd_replay_eval(args: argparse.Namespace) -> int:
    from ..bags import BagError, BagTopics
    from ..replay import replay_eval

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
