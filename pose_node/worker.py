"""The newest-frame handoff between subscription callbacks and the inference worker.

Callbacks never wait for inference: they drop the synchronised frame into a
one-slot mailbox. A frame still waiting when a newer one arrives is replaced and
counted as dropped, so the worker always takes the newest frame and latency does
not grow under load. No rclpy here.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import threading
import time
from collections import deque

import numpy as np


class LatestSlot:
    def __init__(self):
        self._cond = threading.Condition()
        self._item = None
        self._closed = False
        self.put_count = 0
        self.dropped = 0  # replaced before the worker took them

    def put(self, item) -> None:
        with self._cond:
            if self._item is not None:
                self.dropped += 1
            self._item = item
            self.put_count += 1
            self._cond.notify()

    def take(self, timeout: float | None = None):
        """The newest item, or None after ``timeout`` seconds or once closed."""
        with self._cond:
            if self._item is None and not self._closed:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item

    def clear(self) -> None:
        with self._cond:
            self._item = None

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def reopen(self) -> None:
        with self._cond:
            self._closed = False


class RollingStats:
    """Latency percentiles and processing rate over the last ``window`` frames (thread-safe)."""

    def __init__(self, window: int = 100):
        self._lock = threading.Lock()
        self._latency = deque(maxlen=window)
        self._done = deque(maxlen=window)  # monotonic finish times

    def add(self, latency_s: float, now: float | None = None) -> None:
        with self._lock:
            self._latency.append(float(latency_s))
            self._done.append(time.monotonic() if now is None else now)

    def summary(self, now: float | None = None) -> dict[str, float | None]:
        with self._lock:
            lat = np.asarray(self._latency, dtype=np.float64)
            done = list(self._done)
        now = time.monotonic() if now is None else now
        rate = None
        if len(done) >= 2 and done[-1] > done[0]:
            # frames per second over the window; 0 once frames stop for well over one period
            rate = (len(done) - 1) / max(done[-1] - done[0], 1e-9)
            if now - done[-1] > 2.0 * (done[-1] - done[0]) / (len(done) - 1) + 1.0:
                rate = 0.0  # stalled
        return {
            "latency_p50_ms": float(np.percentile(lat, 50) * 1e3) if lat.size else None,
            "latency_p95_ms": float(np.percentile(lat, 95) * 1e3) if lat.size else None,
            "rate_hz": rate,
        }


def _libc_trim():
    name = ctypes.util.find_library("c")
    try:
        fn = ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):  # not glibc: nothing to call
        return None
    if fn is not None:
        fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
    return fn


_MALLOC_TRIM = _libc_trim()


def release_free_memory() -> None:
    """Give the C heap's free pages back to the system (glibc ``malloc_trim``; elsewhere nothing).

    A frame's buffers (decoded images, masks, network activations) are freed when it is done, but
    glibc keeps freed pages in its arenas, so without this RSS climbs in steps to the high-water mark
    of the largest frames seen and stays there. After each frame it costs ~5 ms on this project's CPU
    machine (docs/benchmarks.md, "Reliability").
    """
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)


class FrameRequests:
    """Calls that wait for the first frame synchronised after them (the node's ~/estimate), thread-safe.

    A caller :meth:`wait` s; the worker :meth:`answer` s with each frame it finished, by the frame's
    synchronisation time, so a frame that was already on its way when a call came does not answer it.
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._waiting: list[list] = []  # [since, done Event, answer], oldest first

    def wait(self, timeout: float, now: float | None = None) -> tuple[bool, str] | None:
        """(success, message) of the first frame synchronised from ``now`` on; None after ``timeout`` s."""
        entry = [time.monotonic() if now is None else now, threading.Event(), None]
        with self._lock:
            self._waiting.append(entry)
        entry[1].wait(timeout)
        with self._lock:
            if entry in self._waiting:
                self._waiting.remove(entry)
        return entry[2]

    def wanted(self, synchronised: float) -> bool:
        """Whether a call waits for a frame synchronised at ``synchronised`` (monotonic)."""
        with self._lock:
            return any(e[0] <= synchronised for e in self._waiting)

    def answer(self, synchronised: float, success: bool, message: str) -> None:
        """Answer every call made before ``synchronised`` (``inf``: all of them)."""
        with self._lock:
            answered = [e for e in self._waiting if e[0] <= synchronised]
            self._waiting = [e for e in self._waiting if e[0] > synchronised]
        for e in answered:
            e[2] = (success, message)
            e[1].set()
