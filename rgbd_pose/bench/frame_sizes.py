"""``frame_sizes``: time and peak RSS per frame size, each in a fresh process."""

from __future__ import annotations

import json
import os
import sys
import time

from .fixtures import bench_frame, bench_frame_messages
from .timing import summary

FRAME_SIZES = ((640, 480), (1280, 720), (1920, 1080), (4000, 3000), (4096, 4096))  # the last: max_image_pixels
_RSS_LIMIT_MB = 8192  # a child above this is killed: the figure is then "more than this"


def frame_cost(width: int, height: int, repeats: int, params: dict | None = None, keep_focal: bool = False) -> dict:
    """One frame size through pose_node's FrameProcessor (decode -> working size -> pipeline), in this process.

    The benchmark frame (8 demo objects) resized to width x height (colour linear, depth nearest, K
    scaled with it; ``keep_focal``: the 640 x 480 frame's focal length kept, a very wide lens, for which
    the SegNet's focal normalisation asks for a large input), as rgb8 + 16UC1 + CameraInfo messages.
    Returns the time per frame and this process's peak RSS (run it in a fresh process: ru_maxrss is a
    high-water mark).
    """
    import resource

    from pose_node.params import default_params
    from pose_node.processing import FrameProcessor

    f, _ = bench_frame()
    msgs = bench_frame_messages(f, width, height, keep_focal=keep_focal)
    del f
    proc = FrameProcessor(default_params({"torch_threads": os.cpu_count() or 1, **(params or {})}))
    from ..soak import proc_rss_mb

    rss_loaded = proc_rss_mb(os.getpid())
    times, out = [], None
    for _ in range(repeats + 1):  # the first one warms up
        t0 = time.perf_counter()
        out = proc(*msgs)
        times.append((time.perf_counter() - t0) * 1e3)
    r = summary(times[1:])
    r.update(
        width=width,
        height=height,
        rss_after_load_mb=rss_loaded,
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        working_scale=out.working_scale,
        detections=out.n_detections,
    )
    return r


def _frame_cost_child(width: int, height: int, repeats: int, params: dict, keep_focal: bool = False) -> dict:
    """frame_cost in a fresh process, killed above _RSS_LIMIT_MB (then peak_rss_mb is its RSS then, over=True)."""
    import subprocess

    from ..soak import proc_rss_mb

    code = (
        "import json, sys; from rgbd_pose.bench.frame_sizes import frame_cost; print('RESULT' + json.dumps(frame_cost("
        f"{width}, {height}, {repeats}, {params!r}, {keep_focal!r})))"
    )
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peak = 0.0
    while child.poll() is None:
        try:
            peak = max(peak, proc_rss_mb(child.pid))
        except (OSError, RuntimeError):
            pass
        if peak > _RSS_LIMIT_MB:
            child.kill()
            child.wait()
            return {
                "width": width,
                "height": height,
                "peak_rss_mb": peak,
                "over": True,
                "p50_ms": float("nan"),
                "p95_ms": float("nan"),
                "min_ms": float("nan"),
                "n": 0,
                "keep_focal": keep_focal,
            }
        time.sleep(0.05)
    stdout, stderr = child.communicate()
    lines = [ln for ln in stdout.splitlines() if ln.startswith("RESULT")]
    if child.returncode != 0 or not lines:
        raise RuntimeError(f"frame cost {width}x{height} failed ({child.returncode}): {stderr[-2000:]}")
    return {**json.loads(lines[-1][len("RESULT") :]), "over": False, "keep_focal": keep_focal}


def bench_frame_sizes(repeats: int = 200) -> dict[str, dict]:
    """Time and peak RSS per frame for FRAME_SIZES, each in a fresh process, with the node's defaults
    and without the working-size bound (``max_working_pixels`` at its maximum: every stage at full size);
    then the largest size with a very wide lens's focal length (frame_cost ``keep_focal``). ``--quick``: the
    largest size with the defaults."""
    from pose_node.params import BY_NAME

    n = 3 if repeats < 100 else 5
    unbounded = {"max_working_pixels": int(BY_NAME["max_working_pixels"].range[1])}
    out = {}
    if repeats <= 50:  # --quick: the largest size, with the defaults (640 x 480: the pipeline benchmark)
        w, h = FRAME_SIZES[-1]
        return {f"{w}x{h}": _frame_cost_child(w, h, n, {})}
    for w, h in FRAME_SIZES:
        out[f"{w}x{h}"] = _frame_cost_child(w, h, n, {})
        out[f"{w}x{h}_unbounded"] = _frame_cost_child(w, h, n, unbounded)
    w, h = FRAME_SIZES[-1]
    out[f"{w}x{h}_wide_lens"] = _frame_cost_child(w, h, n, {}, keep_focal=True)
    out[f"{w}x{h}_wide_lens_unbounded"] = _frame_cost_child(w, h, n, unbounded, keep_focal=True)
    return out
