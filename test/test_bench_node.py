"""The node benchmark's repeated case (rgbd_pose/bench/node.py ``repeated``) and its line in bench.md."""

import pytest

from rgbd_pose.bench.node import TARGET_HZ, repeated
from rgbd_pose.bench.report import to_markdown


def _run(hz, steady=8, flips=0, ids=0, late=None):
    return dict(
        p50_ms=50.0, p95_ms=80.0, n=10, published_frames=450, processed_frames=int(15 * hz), processed_rate_hz=hz,
        processed_rate_2nd_half_hz=hz + 1.0 if late is None else late,
        poses_per_frame=8.0, node_inference_p50_ms=30.0, node_ros_overhead_p50_ms=9.0, checkpoint="demo",
        instances_steady=steady, flips=flips, instance_id_changes=ids,
    )  # fmt: skip


def test_repeated_runs_keep_the_median_run_and_count_the_runs_at_the_target():
    runs = [_run(21.0), _run(12.0, steady=7), _run(18.0, flips=1), _run(25.0), _run(16.0, ids=2)]
    r = repeated(runs)
    assert r["processed_rate_hz"] == 18.0 and r["flips"] == 1  # the median run's own figures
    assert r["processed_rate_hz_runs"] == [21.0, 12.0, 18.0, 25.0, 16.0]
    assert r["runs"] == 5 and r["runs_at_target_hz"] == 4 and r["target_hz"] == TARGET_HZ
    assert r["processed_rate_2nd_half_hz_runs"] == [22.0, 13.0, 19.0, 26.0, 17.0]
    assert r["runs_at_target_hz_2nd_half"] == 4
    late = repeated([_run(14.0, late=15.0), _run(14.5, late=16.0), _run(13.0)])
    assert late["runs_at_target_hz"] == 0 and late["runs_at_target_hz_2nd_half"] == 2
    assert r["instances_steady_runs"] == [8, 7, 8, 8, 8]
    assert r["flips_runs"] == [0, 0, 1, 0, 0] and r["instance_id_changes_runs"] == [0, 0, 0, 0, 2]
    assert repeated([_run(3.0)]) == _run(3.0)  # one run: as it is
    with pytest.raises(ValueError, match="no runs"):
        repeated([])


def test_bench_md_lists_every_run_of_a_repeated_case():
    machine = dict(processor="x86_64", cpus=2, torch="2", torch_threads=2, cuda=None)
    case = repeated([_run(21.0), _run(12.0, steady=7), _run(18.0)])
    md = to_markdown({"machine": machine, "results": {"node": {"e2e_8obj_30hz_table_track_frame_path": case}}})
    assert "processed rate 21.0, 12.0, 18.0 Hz, 2 of 3 at >= 15 Hz" in md
    assert "(second half of each run: 22.0, 13.0, 19.0 Hz, 2 of 3)" in md
    assert "instances steady [8, 7, 8]" in md


def test_second_half_rate_leaves_out_the_first_detection():
    from rgbd_pose.stream import Recording

    # a 1-s first detection (one processed frame), then every frame of a 30 Hz stream for 9 s
    period = 33_333_333
    stamps = [0, *range(30 * period, 300 * period + 1, period)]
    rec = Recording(index=[], arrays={s: {} for s in stamps})
    assert rec.processed_rate_hz() == pytest.approx(271 / 10.0)
    assert rec.processed_rate_hz(second_half=True) == pytest.approx(30.0, rel=0.01)
    assert Recording(index=[], arrays={0: {}}).processed_rate_hz(second_half=True) is None
