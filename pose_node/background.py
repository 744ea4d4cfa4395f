"""A detector on its own thread beside the frame path (mode track, ``background_detection``).

The frame path follows the tracks on every frame (milliseconds); a detection takes hundreds. Run on
the frame path, each re-detection stalls it, and the frames that arrive meanwhile are dropped. Here
the frame path hands a frame to this thread (``submit``) and goes on tracking; a later frame takes
the finished detection (``take``) and merges it into the tracks it has followed since
(processing.FrameProcessor). One detection at a time; a frame handed in while one runs is refused,
so the detector always works on a recent frame.

``cancel`` (a reset, a replay that jumps back, detection on the frame path) makes the running job's
result be discarded, and stops it at its next stage.

``DetectorProcess`` runs the detection itself in a child process, which the thread then only waits
for: the detection's Python work no longer holds this interpreter's lock, which the frame path and the
node's executor need (on 2 CPU cores, a detection on the thread halved the tracked frame rate,
docs/tracking.md). No rclpy, here or in the child.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from pathlib import Path

from model.inference.results import Cancelled
from model.inference.sequence import Request, detect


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


@dataclass(frozen=True)
class DetectorSpec:
    """What the child process loads: the pipeline as PosePipeline.from_checkpoint builds it."""

    checkpoint: str
    config: object  # PipelineConfig
    device: str
    options: object  # InferenceOptions
    threads: int  # torch's threads in the child


class DetectorProcess:
    """Segmentation and poses of a frame (``detect``) in a child process that keeps the pipeline loaded:
    ``python -m pose_node.background``, a fresh interpreter (not a fork of one with DDS and torch threads,
    and, unlike multiprocessing's spawn, one that does not import the caller's main script again), talking
    over a socket pair. Started by ``start`` or on first use; a child that died (a crash, the out-of-memory
    killer) fails one detection with an error that says so, and the next starts another. Not thread-safe:
    one caller (the BackgroundDetector's thread)."""

    def __init__(self, spec: DetectorSpec, start_timeout_s: float = 120.0):
        self.spec = spec
        self.start_timeout_s = start_timeout_s
        self._proc: subprocess.Popen | None = None
        self._conn: Connection | None = None
        self.starts = 0  # children started (a restart after a failure counts)

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def detect(self, request: Request) -> tuple[list, list]:
        if self._proc is not None and self._proc.poll() is not None:  # died since the last one: say so, once
            code = self._proc.returncode
            self._stop()
            raise RuntimeError(f"the detector process ended (exit code {code}); the next detection starts another")
        if self._proc is None:
            self._start()
        try:
            self._conn.send(request)
            reply = self._conn.recv()
        except (EOFError, OSError) as exc:
            code = self._proc.poll() if self._proc is not None else None
            self._stop()
            raise RuntimeError(f"the detector process ended (exit code {code}): {type(exc).__name__}") from exc
        if reply[0] == "error":
            raise RuntimeError(reply[1])
        return reply[1], reply[2]

    def start(self) -> None:
        """Start the child and wait until it has loaded the pipeline (else ``detect`` does, on first use)."""
        if self._proc is None:
            self._start()

    def _start(self) -> None:
        self._stop()
        ours, theirs = socket.socketpair()
        here = str(Path(__file__).resolve().parents[1])  # the folder that holds pose_node and model
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH")) if p))
        cmd = [sys.executable, "-m", "pose_node.background", str(theirs.fileno())]
        self._proc = subprocess.Popen(cmd, pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, env=env)
        theirs.close()
        self._conn = Connection(ours.detach())
        self.starts += 1
        try:
            self._conn.send(self.spec)
            if not self._conn.poll(self.start_timeout_s):
                raise RuntimeError(f"the detector process did not load the pipeline in {self.start_timeout_s:g} s")
            reply = self._conn.recv()
        except (EOFError, OSError) as exc:
            code = self._proc.poll()
            self._stop()
            raise RuntimeError(f"the detector process ended while loading (exit code {code})") from exc
        except RuntimeError:
            self._stop()
            raise
        if reply[0] == "error":
            self._stop()
            raise RuntimeError(f"the detector process could not load the pipeline: {reply[1]}")

    def _stop(self) -> None:
        proc, conn, self._proc, self._conn = self._proc, self._conn, None, None
        if conn is not None:
            try:
                conn.send(None)
            except OSError:
                pass
            conn.close()
        if proc is not None:
            try:
                proc.wait(2.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(2.0)

    def close(self) -> None:
        self._stop()


def _detector_main(conn: Connection) -> None:
    """The child: load the pipeline of the DetectorSpec it is sent, then answer each Request with ("ok",
    detections, skipped) or ("error", why) until a None or the parent's end."""
    try:
        spec = conn.recv()
        import torch

        from model.inference.pipeline import PosePipeline

        torch.set_num_threads(max(1, int(spec.threads)))
        pipeline = PosePipeline.from_checkpoint(spec.checkpoint, spec.config, spec.device, spec.options)
        pipeline.warm_up()  # its first detection is as fast as the next ones
    except Exception as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready",))
    while True:
        try:
            req = conn.recv()
        except (EOFError, OSError):
            return
        if req is None:
            return
        try:
            pipeline.cfg = req.config
            conn.send(("ok", *detect(pipeline, req)))
        except Exception as exc:  # the parent reports it; the child goes on
            conn.send(("error", f"{type(exc).__name__}: {exc}"))


if __name__ == "__main__":  # DetectorProcess's child: the socket's file descriptor
    _detector_main(Connection(int(sys.argv[1])))
