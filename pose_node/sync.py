"""Approximate-time synchronisation of several message streams (no rclpy here).

``message_filters`` has no Jazzy wheel on PyPI, so this is the package's own,
with the semantics of Python ``message_filters.ApproximateTimeSynchronizer``:

* one queue per input, keyed by stamp; beyond ``queue_size`` the oldest entry
  is dropped (and counted here as ``evicted``, message_filters drops silently);
* on every arrival, the other queues' stamps within ``slop`` of the new one are
  tried nearest first; the first combination whose stamps span less than
  ``slop`` fires the callback and its messages leave their queues. Messages
  older than a match stay queued (as in message_filters) until evicted.

What message_filters does not do, stamps that jump:

* a stamp more than ``jump_s`` (1 s) older than the newest one of its input, or newer than
  that by more than the time since that one arrived plus ``jump_ahead_s`` (10 s), is an *outlier*: it is
  held aside, not queued, so it neither matches nor evicts nor becomes the newest. One
  corrupted stamp therefore costs the good messages around it nothing; held outliers are
  dropped (counted in ``outliers``, reported through ``on_outlier``) when the stream goes
  on where it was;
* a *sustained* jump is taken: ``sustain`` held outliers that agree (within ``jump_s``; of one
  input, following one another, or of several), or an outlier where another input's stream
  already is (its newest message, or a new one, within ``jump_s``): a camera driver restarted,
  a bag looped, and every stream moved together. One set whose stamps were all corrupted the
  same way is fewer than ``sustain`` messages (the node sets it to the inputs + 1), so it is
  held and then dropped like a single outlier; a restart's first messages are queued when
  the jump is taken, late by a frame, not lost. Queued messages more than ``jump_s`` from the new stamps are
  dropped, which is counted in ``resets``: the old, newer-stamped messages would
  otherwise stay queued and evict every new message as the oldest, so nothing would
  ever match again. The held messages are then queued as if they had just arrived.

Stamps are integer nanoseconds, so equality is exact (no float rounding).
Thread-safe: ``add`` may be called from several executor threads; the callbacks
run with the lock released.
"""

from __future__ import annotations

import itertools
import threading
import time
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
    resets: int = 0  # sustained stamp jumps taken: the queues' old messages dropped (module docstring)
    outliers: int = 0  # messages dropped for a stamp far from their input's (module docstring)


@dataclass
class _Held:
    stamp: int
    msg: object
    arrived: int  # monotonic ns
    seq: int  # arrival order over every input


class ApproximateTimeSync:
    def __init__(
        self,
        n_inputs: int,
        queue_size: int,
        slop_s: float,
        callback: Callable[..., None],
        jump_s: float = 1.0,
        sustain: int = 3,
        jump_ahead_s: float = 10.0,
        on_outlier: Callable[[int, int, int], None] | None = None,
    ):
        """``on_outlier(input, stamp_ns, newest_ns)``: called (lock released) for each outlier dropped."""
        if n_inputs < 1:
            raise ValueError(f"ApproximateTimeSync needs at least one input, got {n_inputs}")
        if int(sustain) < 1:
            raise ValueError(f"sustain must be >= 1, got {sustain}")
        self._n = n_inputs
        self._queues: list[dict[int, object]] = [{} for _ in range(n_inputs)]
        self._newest: list[int | None] = [None] * n_inputs
        self._newest_at: list[int] = [0] * n_inputs  # monotonic ns when the newest arrived
        self._held: list[list[_Held]] = [[] for _ in range(n_inputs)]
        self._seq = 0
        self.jump_ns = round(float(jump_s) * 1e9)
        self.jump_ahead_ns = max(self.jump_ns, round(float(jump_ahead_s) * 1e9))
        self.sustain = int(sustain)
        self._callback = callback
        self._on_outlier = on_outlier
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
            for q in self._queues:
                q.clear()
            self._newest = [None] * self._n
            self._held = [[] for _ in range(self._n)]

    def pending(self) -> list[int]:
        with self._lock:
            return [len(q) for q in self._queues]

    def held(self) -> list[int]:
        """Outliers held per input, not queued (module docstring)."""
        with self._lock:
            return [len(h) for h in self._held]

    def add(self, index: int, stamp_ns: int, msg: object, now_ns: int | None = None) -> bool:
        """Queue ``msg`` of input ``index`` (``now_ns``: its arrival, monotonic; default now); returns True when
        a set was completed (callback called)."""
        stamp_ns = int(stamp_ns)
        now = time.monotonic_ns() if now_ns is None else int(now_ns)
        fired: list[list[object]] = []
        dropped: list[tuple[int, int, int]] = []
        with self._lock:
            self.stats.received[index] += 1
            self._seq += 1
            item = _Held(stamp_ns, msg, now, self._seq)
            newest = self._newest[index]
            if newest is not None and self._far(newest, self._newest_at[index], item):
                held = self._held[index]
                if held and self._far(held[-1].stamp, held[-1].arrived, item):
                    dropped += self._drop_held(index)  # not the jump those were: a new one starts here
                self._held[index].append(item)
                others = [j for j in range(self._n) if j != index]
                agreeing = sum(len(self._held[j]) for j in others if self._agrees(j, stamp_ns))
                there = any(
                    self._newest[j] is not None and abs(self._newest[j] - stamp_ns) <= self.jump_ns for j in others
                )
                if there or len(self._held[index]) + agreeing >= self.sustain:
                    self._take_jump(index, fired)
            else:
                if self._held[index]:
                    dropped += self._drop_held(index)  # the stream went on where it was: those were outliers
                for j in range(self._n):
                    if j != index and self._agrees(j, stamp_ns):
                        self._take_jump(j, fired)  # input j jumped where this one already is
                self._queue(index, item, fired)
        for i, stamp, ref in dropped:
            if self._on_outlier is not None:
                self._on_outlier(i, stamp, ref)
        for msgs in fired:
            self._callback(*msgs)
        return bool(fired)

    # ------------------------------------------------------------------ with the lock held
    def _far(self, ref: int, ref_at: int, item: _Held) -> bool:
        """Whether ``item``'s stamp jumped from ``ref`` (stamp of a message that arrived at ``ref_at``)."""
        ahead = ref + max(0, item.arrived - ref_at) + self.jump_ahead_ns
        return item.stamp < ref - self.jump_ns or item.stamp > ahead

    def _agrees(self, j: int, stamp_ns: int) -> bool:
        held = self._held[j]
        return bool(held) and abs(held[-1].stamp - stamp_ns) <= self.jump_ns

    def _drop_held(self, index: int) -> list[tuple[int, int, int]]:
        held, self._held[index] = self._held[index], []
        self.stats.outliers += len(held)
        ref = self._newest[index]
        return [(index, h.stamp, ref if ref is not None else 0) for h in held]

    def _take_jump(self, index: int, fired: list) -> None:
        """Input ``index``'s held messages are a sustained jump: drop what is far from them, queue them (and any
        other input's held messages that agree with them), in arrival order."""
        ref = self._held[index][-1].stamp
        self.stats.resets += 1
        for j, q in enumerate(self._queues):
            for s in [s for s in q if abs(s - ref) > self.jump_ns]:
                del q[s]
            if self._newest[j] is not None and abs(self._newest[j] - ref) > self.jump_ns:
                self._newest[j] = max(q) if q else None
        take = []
        for j in range(self._n):
            if j == index or self._agrees(j, ref):
                take += [(h.seq, j, h) for h in self._held[j]]
                self._held[j] = []
        for _, j, h in sorted(take, key=lambda t: t[0]):
            self._queue(j, h, fired)

    def _queue(self, index: int, item: _Held, fired: list) -> None:
        """message_filters' add: queue, evict, match (a completed set goes to ``fired``)."""
        stamp_ns = item.stamp
        if self._newest[index] is None or stamp_ns > self._newest[index]:
            self._newest[index], self._newest_at[index] = stamp_ns, item.arrived
        queue = self._queues[index]
        if stamp_ns in queue:
            self.stats.duplicates[index] += 1
        queue[stamp_ns] = item.msg
        while len(queue) > self.queue_size:
            del queue[min(queue)]
            self.stats.evicted[index] += 1
        if stamp_ns not in queue:  # the new message was itself the oldest
            return
        candidates = []
        for j, q in enumerate(self._queues):
            if j == index:
                continue
            near = sorted((abs(s - stamp_ns), s) for s in q if abs(s - stamp_ns) <= self.slop_ns)
            if not near:
                return
            candidates.append([s for _, s in near])
        for combo in itertools.product(*candidates):
            stamps = list(combo)
            stamps.insert(index, stamp_ns)
            # message_filters: span strictly below slop (slop 0: only exact stamps)
            span = max(stamps) - min(stamps)
            if span < self.slop_ns or span == 0:
                fired.append([self._queues[j].pop(s) for j, s in enumerate(stamps)])
                self.stats.matched += 1
                self.stats.last_match_ns = max(stamps)
                return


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
