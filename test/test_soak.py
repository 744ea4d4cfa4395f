"""The reliability benchmarks' harnesses: the soak (rgbd_pose/soak.py) and the per-frame-size cost.

The figures themselves (30-minute soak, peak RSS per frame size) are benchmarks
(docs/benchmarks.md); here the harnesses are checked to measure what they say.
"""

from __future__ import annotations

import json
import os

import pytest

from rgbd_pose.soak import Sample, proc_cpu_s, proc_rss_mb, summarise


def _samples(rss, counters=None):
    return [
        Sample(10.0 * k, r, 2.0 * k, (counters or {}).get(k, {"frames_processed": 3 * k})) for k, r in enumerate(rss)
    ]


def test_summary_finds_the_slope_and_the_growth_after_the_warm_up():
    flat = summarise(_samples([300.0] + [500.0] * 12), warmup_s=10.0)  # the first sample is the warm-up
    assert flat["rss_slope_mb_per_min"] == pytest.approx(0.0, abs=1e-9) and flat["rss_growth_pct"] == 0.0
    assert flat["rss_start_mb"] == 500.0 and flat["cpu_cores_busy"] == pytest.approx(0.2)
    assert flat["processed_rate_hz"] == pytest.approx(0.3) and flat["counters_consistent"]
    rising = summarise(_samples([500.0 + k for k in range(13)]), warmup_s=0.0)  # 1 MB per 10 s
    assert rising["rss_slope_mb_per_min"] == pytest.approx(6.0)
    assert rising["rss_growth_pct"] == pytest.approx(100 * (511.0 - 501.0) / 501.0)  # quarters of 3 samples
    with pytest.raises(ValueError, match="need at least 4"):
        summarise(_samples([1.0] * 6), warmup_s=30.0)


def test_summary_flags_counters_that_go_down_or_exceed_the_synchronised_frames():
    ok = {k: {"frames_processed": k, "frames_dropped": k, "frames_synchronised": 2 * k} for k in range(8)}
    assert summarise(_samples([1.0] * 8, ok), 0.0)["counters_consistent"]
    down = dict(ok)
    down[5] = {"frames_processed": 1, "frames_dropped": 5, "frames_synchronised": 10}
    s = summarise(_samples([1.0] * 8, down), 0.0)
    assert not s["counters_consistent"] and "frames_processed went down" in s["counter_problems"][0]
    over = dict(ok)
    over[6] = {"frames_processed": 6, "frames_dropped": 6, "frames_synchronised": 11}
    s = summarise(_samples([1.0] * 8, over), 0.0)
    assert not s["counters_consistent"] and "12 frames handled of 11 synchronised" in s["counter_problems"][0]


def test_proc_readers_see_this_process():
    assert 10 < proc_rss_mb(os.getpid()) < 100_000
    assert proc_cpu_s(os.getpid()) > 0


@pytest.mark.slow
def test_a_short_soak_runs_the_node_and_the_stream_and_writes_its_figures(tmp_path):
    pytest.importorskip("rclpy")
    from rgbd_pose.soak import run_soak

    s = run_soak(0.25, tmp_path, warmup_min=0.25, sample_s=1.0)
    assert s["node_alive_at_end"] and s["counters_consistent"], s
    assert s["samples"] >= 8 and s["rss_start_mb"] > 100
    assert s["counters_end"]["frames_processed"] > 5  # the node answered the stream
    assert s["counters_end"]["frames_synchronised"] >= s["counters_end"]["frames_processed"]
    data = json.loads((tmp_path / "soak.json").read_text())
    assert data["summary"]["rss_slope_mb_per_min"] == s["rss_slope_mb_per_min"] and len(data["samples"]) > 8
    assert "slope [MB/min]" in (tmp_path / "soak.md").read_text()


@pytest.mark.slow
def test_frame_cost_scales_a_large_frame_to_the_working_size():
    from rgbd_pose.bench.frame_sizes import _frame_cost_child

    r = _frame_cost_child(1920, 1080, 1, {})
    assert not r["over"] and r["working_scale"] == pytest.approx((1280 * 960 / (1920 * 1080)) ** 0.5, abs=2e-3)
    assert r["detections"] > 0 and r["peak_rss_mb"] >= r["rss_after_load_mb"] > 100
    full = _frame_cost_child(1920, 1080, 1, {"max_working_pixels": 1 << 26})
    assert full["working_scale"] == 1.0
