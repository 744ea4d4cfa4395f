"""Approximate-time synchronisation of several message streams (no rclpy here).

``message_filters`` has no Jazzy wheel on PyPI, so this is the package's own,
with the semantics of Python ``message_filters.ApproximateTimeSynchronizer``:

* one queue per input, keyed by stamp; beyond ``queue_size`` the oldest entry
  is dropped (and counted here as ``evicted``, message_filters drops silently);
* on every arrival, the other queues' stamps within ``slop`` of the new one are
  tried nearest first; the first combination whose stamps span less than
  ``slop`` fires the callback and its messages leave their queues. Messages
  older than a match stay queued (as in message_filters) until evicted.

* a stamp more than ``jump_back_s`` older than the newest one seen on its input (a
  camera driver restarted, a bag looped) empties every queue and is counted in
  ``resets``: the old, newer-stamped messages would otherwise stay queued and evict
  every new message as the oldest, so nothing would ever match again.

Stamps are integer nanoseconds, so equality is exact (no float rounding).
Thread-safe: ``add`` may be called from several executor threads; the callback
runs with the lock released.
"""

from __future__ import annotations

import itertools
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field


@dataclass
class SyncStats:
    received: list[int]
    evicted: list[int]  # dropped from a full queue without ever matching
    matched: int = 0
    last_match_ns: int | None = None  # stamp (ns) of the newest matched set
    duplicates: list[int] = field(default_factory=list)  # same stamp again on one input (replaces the old one)
    resets: int = 0  # queues emptied because stamps jumped back (module docstring)


class ApproximateTimeSync:
    def __init__(
        self, n_inputs: int, queue_size: int, slop_s: float, callback: Callable[..., None], jump_back_s: float = 1.0
    ):
        if n_inputs < 1:
            raise ValueError(f"ApproximateTimeSync needs at least one input, got {n_inputs}")
        self._n = n_inputs
        self._queues: list[dict[int, object]] = [{} for _ in range(n_inputs)]
        self._newest: list[int | None] = [None] * n_inputs
        self.jump_back_ns = round(float(jump_back_s) * 1e9)
        self._callback = callback
        self._lock = threading.Lock()
        self.configure(queue_size, slop_s)
        self.stats = SyncStats([0] * n_inputs, [0] * n_inputs, duplicates=[0] * n_inputs)

    def configure(self, queue_size: int, slop_s: float) -> None:
        """Change queue size and slop at run time (queues shrink on the next arrival)."""
        if int(queue_size) < 1:
            raise ValueError(f"sync queue_size must be >= 1, got {queue_size}")
        if not slop_s >= 0.0:
            raise ValueError(f"sync slop must be >= 0 s, got {slop_s}")
        self.queue_size = int(queue_size)
        self.slop_ns = round(float(slop_s) * 1e9)

    def clear(self) -> None:
        with self._lock:
            self._clear()

    def _clear(self) -> None:
        for q in self._queues:
            q.clear()
        self._newest = [None] * self._n

    def pending(self) -> list[int]:
        with self._lock:
            return [len(q) for q in self._queues]

    def add(self, index: int, stamp_ns: int, msg: object) -> bool:
        """Queue ``msg`` of input ``index``; returns True when it completed a set (callback called)."""
        stamp_ns = int(stamp_ns)
        with self._lock:
            newest = self._newest[index]
            if newest is not None and stamp_ns < newest - self.jump_back_ns:
                self._clear()
                self.stats.resets += 1
            if self._newest[index] is None or stamp_ns > self._newest[index]:
                self._newest[index] = stamp_ns
            queue = self._queues[index]
            self.stats.received[index] += 1
            if stamp_ns in queue:
                self.stats.duplicates[index] += 1
            queue[stamp_ns] = msg
            while len(queue) > self.queue_size:
                del queue[min(queue)]
                self.stats.evicted[index] += 1
            if stamp_ns not in queue:  # the new message was itself the oldest
                return False
            candidates = []
            for j, q in enumerate(self._queues):
                if j == index:
                    continue
                near = sorted((abs(s - stamp_ns), s) for s in q if abs(s - stamp_ns) <= self.slop_ns)
                if not near:
                    return False
                candidates.append([s for _, s in near])
            chosen = None
            for combo in itertools.product(*candidates):
                stamps = list(combo)
                stamps.insert(index, stamp_ns)
                # message_filters: span strictly below slop (slop 0: only exact stamps)
                span = max(stamps) - min(stamps)
                if span < self.slop_ns or span == 0:
                    chosen = stamps
                    break
            if chosen is None:
                return False
            msgs = [self._queues[j].pop(s) for j, s in enumerate(chosen)]
            self.stats.matched += 1
            self.stats.last_match_ns = max(chosen)
        self._callback(*msgs)
        return True


class LatestBySize:
    """The latest message (CameraInfo) per image size, the ``kept`` most recent sizes.

    A camera that changes resolution keeps frames of both sizes usable while they are in flight.
    Thread-safe: the executor's threads put and get concurrently.
    """

    def __init__(self, kept: int = 4):
        self._kept = kept
        self._by_size: OrderedDict[tuple[int, int], object] = OrderedDict()  # newest last
        self._lock = threading.Lock()

    def put(self, msg) -> None:
        key = (int(msg.width), int(msg.height))
        with self._lock:
            self._by_size.pop(key, None)
            self._by_size[key] = msg
            while len(self._by_size) > self._kept:
                self._by_size.popitem(last=False)

    def latest(self):
        """The latest message of any size, or None."""
        with self._lock:
            return next(reversed(self._by_size.values()), None)

    def get(self, image):
        """The latest message of ``image``'s size, else the latest one (decoding then names the mismatch)."""
        with self._lock:
            found = self._by_size.get((int(image.width), int(image.height)))
        return found if found is not None else self.latest()

    def clear(self) -> None:
        with self._lock:
            self._by_size.clear()
