"""A detector on its own thread beside the frame path (mode track, ``background_detection``).

The frame path follows the tracks on every frame (milliseconds); a detection takes hundreds. Run on
the frame path, each re-detection stalls it, and the frames that arrive meanwhile are dropped. Here
the frame path hands a frame to this thread (``submit``) and goes on tracking; a later frame takes
the finished detection (``take``) and merges it into the tracks it has followed since
(processing.FrameProcessor). One detection at a time; a frame handed in while one runs is refused,
so the detector always works on a recent frame.

``cancel`` (a reset, a replay that jumps back, detection on the frame path) makes the running job's
result be discarded, and stops it at its next stage. No rclpy.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from model.inference.pipeline import Cancelled


@dataclass
class Job:
    """One frame to detect: the working-size images, its stamp, and the tracks held on it (their poses on it)."""

    rgb: object
    depth_m: object
    K: object
    stamp_s: float
    held: list = field(default_factory=list)  # (key, Detection): the tracks on this frame, the detector's priors
    generation: int = 0


@dataclass
class Result:
    job: Job
    detections: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    seconds: float = 0.0
    error: str | None = None  # why the detection failed (an exception's text), or None


class BackgroundDetector:
    """``run(job, check) -> (detections, skipped)`` on a daemon thread, one job at a time."""

    def __init__(self, run: Callable[[Job, Callable[[], None]], tuple[list, list]], name: str = "pose_node_detector"):
        self._run = run
        self._cond = threading.Condition()
        self._job: Job | None = None  # waiting to start
        self._busy = False  # a job is running
        self._result: Result | None = None
        self._generation = 0
        self._closed = False
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    @property
    def busy(self) -> bool:
        """A job is waiting or running (``submit`` would refuse another)."""
        with self._cond:
            return self._busy or self._job is not None

    def submit(self, job: Job) -> bool:
        """Start detecting ``job`` unless one is waiting or running (then False)."""
        with self._cond:
            if self._closed or self._busy or self._job is not None:
                return False
            job.generation = self._generation
            self._job = job
            self._cond.notify_all()
            return True

    def take(self) -> Result | None:
        """The finished detection, once (None while none is ready)."""
        with self._cond:
            r, self._result = self._result, None
            return r

    def cancel(self) -> None:
        """Discard the waiting and the running job's results; the running one stops at its next stage."""
        with self._cond:
            self._generation += 1
            self._job, self._result = None, None

    def wait_idle(self, timeout: float) -> bool:
        """Wait until no job is waiting or running (tests, benchmarks); True when idle."""
        end = time.monotonic() + timeout
        with self._cond:
            while self._busy or self._job is not None:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def close(self, timeout: float = 5.0) -> None:
        with self._cond:
            self._closed = True
            self._generation += 1
            self._job = None
            self._cond.notify_all()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def _loop(self) -> None:
        while True:
            with self._cond:
                while self._job is None and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                job, self._job, self._busy = self._job, None, True

            def check(job=job) -> None:
                if self._closed or job.generation != self._generation:
                    raise Cancelled()

            t0 = time.perf_counter()
            result = Result(job)
            try:
                result.detections, result.skipped = self._run(job, check)
            except Cancelled:
                result = None
            except Exception as exc:  # reported by the frame that takes it; the thread goes on
                result.error = f"{type(exc).__name__}: {exc}"
            with self._cond:
                self._busy = False
                if result is not None and job.generation == self._generation:
                    result.seconds = time.perf_counter() - t0
                    self._result = result
                self._cond.notify_all()
