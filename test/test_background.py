"""pose_node/background.py: one detection at a time beside the frame path; results taken once, cancelled ones
discarded, failures reported, the thread stopped on close."""

import threading

import pytest

from pose_node.background import BackgroundDetector, Job


def _job(stamp=0.0):
    return Job(rgb=None, depth_m=None, K=None, stamp_s=stamp)


@pytest.fixture
def gated():
    """A detector whose work waits for ``go`` and then calls ``check`` once more (a stage boundary)."""
    go, started, ran = threading.Event(), threading.Event(), []

    def run(job, check):
        started.set()
        assert go.wait(10)
        check()
        ran.append(job.stamp_s)
        return [f"detection of {job.stamp_s}"], []

    det = BackgroundDetector(run, name="test_detector")
    yield det, go, started, ran
    go.set()
    det.close()


def test_one_job_at_a_time_and_its_result_is_taken_once(gated):
    det, go, started, ran = gated
    assert det.take() is None and not det.busy
    assert det.submit(_job(1.0))
    assert started.wait(10) and det.busy
    assert not det.submit(_job(2.0))  # refused while one runs: the detector works on a recent frame
    assert det.take() is None  # nothing finished yet: the caller goes on tracking
    go.set()
    assert det.wait_idle(10)
    r = det.take()
    assert r is not None and r.job.stamp_s == 1.0 and r.detections == ["detection of 1.0"] and r.error is None
    assert r.seconds > 0 and det.take() is None  # once
    assert det.submit(_job(3.0)) and det.wait_idle(10) and det.take().job.stamp_s == 3.0
    assert ran == [1.0, 3.0]


def test_a_cancelled_job_stops_at_its_next_stage_and_its_result_is_discarded(gated):
    det, go, started, ran = gated
    assert det.submit(_job(1.0)) and started.wait(10)
    det.cancel()  # a reset, or a detection on the frame path, made it stale
    go.set()
    assert det.wait_idle(10)
    assert det.take() is None and ran == []  # check() raised Cancelled before the job finished
    assert det.submit(_job(2.0)) and det.wait_idle(10) and det.take().job.stamp_s == 2.0


def test_a_failing_detection_is_reported_and_the_thread_goes_on():
    calls = []

    def run(job, check):
        calls.append(job.stamp_s)
        if job.stamp_s == 1.0:
            raise RuntimeError("segmentation blew up")
        return [], []

    det = BackgroundDetector(run)
    try:
        assert det.submit(_job(1.0)) and det.wait_idle(10)
        r = det.take()
        assert r.error == "RuntimeError: segmentation blew up" and r.detections == []
        assert det.submit(_job(2.0)) and det.wait_idle(10) and det.take().error is None
    finally:
        det.close()
    assert calls == [1.0, 2.0]


def test_close_stops_the_thread_and_refuses_more_jobs():
    det = BackgroundDetector(lambda job, check: ([], []), name="test_close")
    det.close()
    assert not det._thread.is_alive()
    assert not det.submit(_job())
