"""Benchmark suite behind ``rgbd-pose bench`` / ``make bench``: one module per benchmark.

Each benchmark is a plain function returning a dict of measured figures; :func:`run` (suite.py)
writes them to OUT/bench.json and OUT/bench.md (report.py). Only stages that exist are measured;
nothing here is estimated or filled in. The inputs are in fixtures.py, the timing in timing.py;
the tracking benchmark's accuracy figures come from model/offline/sequence_metrics.py.
"""

from .fixtures import bench_frame, bench_frame_messages, noisy_frame, synthetic_rgbd_messages, tracking_sequence
from .frame_sizes import frame_cost
from .pipeline import bench_pipeline
from .report import to_markdown
from .suite import BENCHMARKS, run
from .timing import machine_info
from .tracking import tracking_run

__all__ = [
    "BENCHMARKS",
    "bench_frame",
    "bench_frame_messages",
    "bench_pipeline",
    "frame_cost",
    "machine_info",
    "noisy_frame",
    "run",
    "synthetic_rgbd_messages",
    "to_markdown",
    "tracking_run",
    "tracking_sequence",
]
