"""Soak harness: a pose_node process against a steady camera stream, sampled for growth.

``rgbd-pose bench --soak-minutes N`` (or ``python -m rgbd_pose.soak``) starts the
``pose_node`` executable and the stream publisher (rgbd_pose/stream.py) as two
processes on loopback DDS. The publisher loops over a synthetic split of the demo
objects (5-8 per frame) at ``rate_hz`` for the warm-up plus ``minutes``. Every
``sample_s`` this process samples the node's RSS and CPU time (``/proc``), its
/diagnostics counters and, where the node runs on CUDA, the GPU memory it reports.

The summary (after the warm-up) gives the RSS at the start and at the end, the mean
of the first and last quarters, the growth between them in percent, the slope of a
linear fit [MB/min], the peak, the mean CPU load, the processed rate, and whether the
counters were consistent: never decreasing, and processed + dropped + rejected +
abandoned never more than the synchronised sets the node received.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

COUNTERS = (
    "frames_processed",
    "frames_dropped",
    "frames_rejected",
    "frames_abandoned",
    "frames_too_old",
    "frames_synchronised",
)
HANDLED = ("frames_processed", "frames_dropped", "frames_rejected", "frames_abandoned")  # frames_too_old: rejected


@dataclass
class Sample:
    t_s: float  # since the stream started
    rss_mb: float
    cpu_s: float  # user + system CPU seconds of the node process so far
    counters: dict  # the latest /diagnostics counters (COUNTERS present in it)
    gpu_mb: float | None = None


def proc_rss_mb(pid: int) -> float:
    """Resident set size of a process [MB] (VmRSS of /proc/<pid>/status)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"/proc/{pid}/status has no VmRSS")


def proc_cpu_s(pid: int) -> float:
    """User + system CPU time of a process [s] (/proc/<pid>/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def summarise(samples: list[Sample], warmup_s: float, cpus: int | None = None) -> dict:
    """Growth figures of the samples taken after ``warmup_s`` (module docstring)."""
    after = [s for s in samples if s.t_s >= warmup_s]
    if len(after) < 4:
        raise ValueError(f"soak: {len(after)} samples after the {warmup_s:.0f} s warm-up; need at least 4")
    t = np.array([s.t_s for s in after])
    rss = np.array([s.rss_mb for s in after])
    q = max(1, len(after) // 4)
    first, last = float(rss[:q].mean()), float(rss[-q:].mean())
    slope = float(np.polyfit(t / 60.0, rss, 1)[0])
    duration = float(t[-1] - t[0])
    cpu = (after[-1].cpu_s - after[0].cpu_s) / max(duration, 1e-9)
    c0, c1 = after[0].counters, after[-1].counters
    processed = c1.get("frames_processed", 0) - c0.get("frames_processed", 0)
    consistent, why = True, []
    for a, b in itertools.pairwise(samples):
        for k in COUNTERS:
            if k in a.counters and k in b.counters and b.counters[k] < a.counters[k]:
                consistent = False
                why.append(f"{k} went down at {b.t_s:.0f} s ({a.counters[k]} -> {b.counters[k]})")
    for s in samples:
        c = s.counters
        if "frames_synchronised" in c:
            handled = sum(c.get(k, 0) for k in HANDLED)
            if handled > c["frames_synchronised"]:
                consistent = False
                why.append(f"{handled} frames handled of {c['frames_synchronised']} synchronised at {s.t_s:.0f} s")
    gpu = [s.gpu_mb for s in after if s.gpu_mb is not None]
    return {
        "duration_min": duration / 60.0,
        "samples": len(after),
        "rss_start_mb": float(rss[0]),
        "rss_end_mb": float(rss[-1]),
        "rss_first_quarter_mb": first,
        "rss_last_quarter_mb": last,
        "rss_growth_pct": 100.0 * (last - first) / first,
        "rss_slope_mb_per_min": slope,
        "rss_peak_mb": float(rss.max()),
        "cpu_cores_busy": cpu,
        "cpus": cpus,
        "processed_rate_hz": processed / max(duration, 1e-9),
        "counters_end": c1,
        "counters_consistent": consistent,
        "counter_problems": why[:10],
        "gpu_first_mb": gpu[0] if gpu else None,
        "gpu_last_mb": gpu[-1] if gpu else None,
    }


def _numbers(status) -> dict:
    out = {}
    for kv in status.values:
        try:
            out[kv.key] = float(kv.value)
        except ValueError:
            pass
    return out


def run_soak(
    minutes: float,
    out: Path,
    warmup_min: float = 2.0,
    rate_hz: float = 30.0,
    sample_s: float = 5.0,
    params: dict | None = None,
    checkpoint: Path | None = None,
    frames: int = 20,
) -> dict:
    """Run the soak; writes OUT/soak.json (samples + summary) and OUT/soak.md; returns the summary."""
    from diagnostic_msgs.msg import DiagnosticArray

    from .resources import cache_dir
    from .stream import NodeProcess, make_stream_data, publisher_command

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data = make_stream_data(cache_dir() / "soak_stream", frames=frames, objects_per_frame=(5, 8), seed=950)
    node_args = {"diagnostics_period": 1.0, "torch_threads": os.cpu_count() or 1, **(params or {})}
    if checkpoint is not None:
        node_args["checkpoint"] = str(checkpoint)
    np_ = NodeProcess(node_args, client_name="rgbd_pose_soak")
    latest: dict = {}
    lock = threading.Lock()

    def on_diag(msg):
        for s in msg.status:
            if s.name.endswith(": node"):
                with lock:
                    latest.clear()
                    latest.update(_numbers(s))

    np_.node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    samples: list[Sample] = []
    total_s = (warmup_min + minutes) * 60.0
    index = out / "soak_index.json"
    pub = None
    try:
        deadline = time.monotonic() + 180
        while not latest:
            if not np_.alive() or time.monotonic() > deadline:
                raise RuntimeError("pose_node did not start:\n" + np_.log(40))
            time.sleep(0.2)
        pub = subprocess.Popen(
            publisher_command(data, rate_hz, int(total_s * rate_hz), index),
            env=np_.env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        t0 = time.monotonic()
        while time.monotonic() - t0 < total_s and pub.poll() is None and np_.alive():
            with lock:
                counters = dict(latest)
            samples.append(
                Sample(
                    time.monotonic() - t0,
                    proc_rss_mb(np_.proc.pid),
                    proc_cpu_s(np_.proc.pid),
                    {k: int(v) for k, v in counters.items() if k in COUNTERS},
                    counters.get("gpu_memory_allocated_mb"),
                )
            )
            time.sleep(sample_s)
        alive = np_.alive()
    finally:
        if pub is not None and pub.poll() is None:
            pub.terminate()
            pub.wait(timeout=20)
        np_.close()
        index.unlink(missing_ok=True)
    summary = summarise(samples, warmup_min * 60.0, os.cpu_count())
    summary.update(node_alive_at_end=alive, rate_hz=rate_hz, warmup_min=warmup_min, params=node_args)
    (out / "soak.json").write_text(
        json.dumps({"summary": summary, "samples": [asdict(s) for s in samples]}, indent=1) + "\n"
    )
    (out / "soak.md").write_text(to_markdown(summary))
    return summary


def to_markdown(s: dict) -> str:
    return (
        f"Soak: {s['duration_min']:.1f} min at {s['rate_hz']:g} Hz after a {s['warmup_min']:g} min warm-up, "
        f"node alive at the end: {s['node_alive_at_end']}\n\n"
        "| RSS start [MB] | first quarter | last quarter | end | growth [%] | slope [MB/min] | peak | "
        "CPU cores busy | processed [Hz] | counters consistent |\n|---|---|---|---|---|---|---|---|---|---|\n"
        f"| {s['rss_start_mb']:.0f} | {s['rss_first_quarter_mb']:.0f} | {s['rss_last_quarter_mb']:.0f} | "
        f"{s['rss_end_mb']:.0f} | {s['rss_growth_pct']:.2f} | {s['rss_slope_mb_per_min']:.2f} | "
        f"{s['rss_peak_mb']:.0f} | {s['cpu_cores_busy']:.2f} | {s['processed_rate_hz']:.2f} | "
        f"{s['counters_consistent']} |\n\nCounters at the end: "
        + ", ".join(f"{k} {v}" for k, v in s["counters_end"].items())
        + "\n"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rgbd_pose.soak", description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--warmup-minutes", type=float, default=2.0)
    ap.add_argument("--rate", type=float, default=30.0)
    ap.add_argument("--out", default="bench_out/soak")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument(
        "-p", "--param", action="append", default=[], metavar="NAME=VALUE", help="a pose_node parameter (repeatable)"
    )
    args = ap.parse_args(argv)
    params = dict(kv.split("=", 1) for kv in args.param)
    s = run_soak(
        args.minutes,
        Path(args.out),
        args.warmup_minutes,
        args.rate,
        params=params,
        checkpoint=Path(args.checkpoint) if args.checkpoint else None,
    )
    print(to_markdown(s), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
