"""The suite: the benchmarks by name, and ``run``, which writes OUT/bench.json and OUT/bench.md."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

from ..bad_input import bench_bad_input
from .adapters import bench_adapters
from .frame_sizes import bench_frame_sizes
from .large_frame import bench_large_frame
from .networks import bench_networks
from .node import bench_node
from .pipeline import bench_pipeline
from .report import to_markdown
from .timing import machine_info
from .tracking import bench_tracking
from .training import bench_training
from .voting import bench_voting

BENCHMARKS: dict[str, Callable[..., dict]] = {
    "adapters": bench_adapters,
    "voting": bench_voting,
    "networks": bench_networks,
    "pipeline": bench_pipeline,
    "node": bench_node,
    "training": bench_training,
    "frame_sizes": bench_frame_sizes,
    "large_frame": bench_large_frame,
    "tracking": bench_tracking,
    "bad_input": bench_bad_input,
}


def bench_soak(minutes: float, out: Path) -> dict[str, dict]:
    """pose_node against a 30 Hz stream for ``minutes`` after a 2-minute warm-up (rgbd_pose/soak.py)."""
    from ..soak import run_soak

    return {f"{minutes:g}min_30hz": run_soak(minutes, out / "soak")}


def run(out: Path, quick: bool = False, only: list[str] | None = None, soak_minutes: float = 0.0) -> dict:
    """Run the selected benchmarks (and the soak when ``soak_minutes`` > 0; ``only=["soak"]``: the soak
    alone, 30 minutes unless given), write OUT/bench.json and OUT/bench.md, return the results."""
    out.mkdir(parents=True, exist_ok=True)
    names = list(only) if only else list(BENCHMARKS)
    if "soak" in names:
        names.remove("soak")
        soak_minutes = soak_minutes or 30.0
    unknown = sorted(set(names) - set(BENCHMARKS))
    if unknown:
        raise ValueError(f"unknown benchmark(s) {unknown}; available: {sorted(BENCHMARKS)} and soak")
    repeats = 50 if quick else 200
    results = {"machine": machine_info(), "quick": quick, "results": {}, "seconds": {}}
    for name in names:
        t0 = time.perf_counter()
        results["results"][name] = BENCHMARKS[name](repeats=repeats)
        results["seconds"][name] = time.perf_counter() - t0  # wall time of the benchmark, its setup included
    if soak_minutes > 0:
        results["results"]["soak"] = bench_soak(soak_minutes, out)
    (out / "bench.json").write_text(json.dumps(results, indent=2) + "\n")
    (out / "bench.md").write_text(to_markdown(results))
    return results
