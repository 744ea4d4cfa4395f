"""What the node reports on /diagnostics, decided without rclpy: levels, messages and values.

The node (pose_node/node.py) gathers its counters and calls these; msg_adapters turns the
returned :class:`Status` objects into ``DiagnosticStatus`` messages. Replay's in-process mode
uses :func:`cause_of` to count a rejected frame the way the node does.

* :func:`cause_of`: an exception from one frame -> (cause, level), the key of ``rejected_<cause>``;
* :func:`input_status`: the frames rejected in the last diagnostics period, by cause;
* :func:`sync_notes`: rgb/depth stamps that arrive but never match, or an input that never arrived;
* :func:`silence_note`: no synchronised frame for ``stale_after_s`` while active, naming the silent
  topics;
* :func:`object_reports`: one status per object of the last frame (published, not published and
  why, low confidence, skipped), and :func:`stale_reports` for when that frame is no longer current.
"""

from __future__ import annotations

import math
import threading
from collections import Counter
from dataclasses import dataclass, field

from msg_adapters.errors import MessageAdapterError

from .processing import InputProblem, Outcome


@dataclass
class Status:
    name: str  # the part after "<node>: "
    level: str  # OK, WARN or ERROR
    message: str
    values: dict = field(default_factory=dict)


def cause_of(exc: Exception) -> tuple[str, str]:
    """(cause, level) of a frame the worker could not use: InputProblem's own, a message adapter's
    class name, else internal_error."""
    if isinstance(exc, InputProblem):
        return exc.cause, exc.level
    if isinstance(exc, MessageAdapterError):
        return type(exc).__name__, "ERROR"
    return "internal_error", "ERROR"


def input_status(problems: Counter, messages: dict[str, tuple[str, str]]) -> Status:
    """ERROR/WARN while frames were rejected in the last period (``problems``: cause -> count;
    ``messages``: cause -> (level, last message)), naming each cause; else OK."""
    if not problems:
        return Status("input", "OK", "no rejected frame in the last period")
    worst = "ERROR" if any(messages[c][0] == "ERROR" for c in problems) else "WARN"
    text = "; ".join(f"{c} x{n}: {messages[c][1]}" for c, n in problems.most_common())
    return Status("input", worst, text, {f"rejected_{c}": n for c, n in problems.items()})


def sync_notes(
    received: list[int], matched: int, seen_before: tuple[int, int], topics: list[str], slop_s: float
) -> list[str]:
    """Notes on the synchroniser since the last period (``seen_before``: (matched, received total) then)."""
    matched_before, received_before = seen_before
    if sum(received) <= received_before:
        return []
    if matched == matched_before and min(received) > 0:
        return [f"rgb/depth stamps do not synchronise within sync_slop={slop_s} s"]
    if min(received) == 0:
        missing = [t for t, n in zip(topics, received, strict=False) if n == 0]
        return [f"nothing received on {', '.join(missing)}"]
    return []


def silence_note(
    now: float, since_frame: float, last_input: dict[str, float], topics: list[str], stale_after_s: float
) -> str | None:
    """ "no input ..." when the last synchronised frame (or activation) is ``since_frame`` seconds ago,
    at least ``stale_after_s``, naming each of ``topics`` with how long it has been silent; else None."""
    if since_frame < stale_after_s:
        return None
    silent = []
    for t in topics:
        last = last_input.get(t)
        if last is None:
            silent.append(f"{t} (nothing since activation)")
        elif now - last >= stale_after_s:
            silent.append(f"{t} (silent for {now - last:.1f} s)")
    what = f"silent topics: {', '.join(silent)}" if silent else "every topic publishes, but nothing synchronised"
    return f"no input: no synchronised frame for {since_frame:.1f} s; {what}"


def object_reports(out: Outcome, published_ids: dict[int, str], warn_sigma: float, warn_ratio: float) -> list[Status]:
    """One status per object of the frame that was detected or skipped (``published_ids``: obj_id -> name
    of the objects the node publishes)."""
    reports = []
    for r in out.objects:
        dets, ok = r.detections, r.selected
        if not dets:
            continue
        best = (r.pose or ok[0]) if ok else dets[0]
        values = {
            "sigma": best.sigma,
            "inlier_ratio": best.inlier_ratio,
            "inlier_count": best.inlier_count,
            "valid_points": best.valid_points,
            "anchor": best.anchor,
            "instances": len(dets),
            "published": len(ok),
            "segmentation_score": best.seg_score,
            "fit_residual_mm": best.fit_residual_m * 1000.0,
            "from_twin": best.from_twin,
            "confidence": best.confidence,
            "instance_id": r.ids[r.followed] if ok and r.followed is not None else -1,  # what ~/<object>/pose follows
        }
        if not ok:
            reports.append(Status(r.name, "WARN", f"not published: {r.rejected}", values))
        elif best.sigma > warn_sigma or best.inlier_ratio < warn_ratio:
            reports.append(
                Status(
                    r.name,
                    "WARN",
                    f"published, low confidence (sigma {best.sigma:.3f}, inlier ratio {best.inlier_ratio:.2f})",
                    values,
                )
            )
        else:
            reports.append(Status(r.name, "OK", f"published {len(ok)} of {len(dets)}", values))
    for s in out.skipped:
        name = published_ids.get(s.obj_id)
        if name is not None and not any(r.name == name for r in reports):
            reports.append(Status(name, "WARN", f"skipped: {s.reason}", {"published": 0}))
    return reports


def stale_reports(reports: list[Status], silent_for: float) -> list[Status]:
    """The last frame's object statuses while no frame comes: WARN, not repeated as if current."""
    return [Status(r.name, "WARN", f"no input for {silent_for:.1f} s (last frame: {r.message})") for r in reports]


_LOG_EVERY_S = 5.0  # throttle: one log line per problem cause per this many seconds


class NodeHealth:
    """The node's counters and the last frame's object statuses, shared by its threads (one lock).

    The node calls :meth:`problem`, :meth:`count` (frames_abandoned) and :meth:`frame_done` as frames
    come and go, and
    :meth:`take` once per diagnostics period.
    """

    # counters that are the running total of one problem cause: (counter, cause)
    BY_CAUSE = (("frames_too_old", "frame_too_old"), ("images_too_large", "image_too_large"))

    def __init__(self, log_every_s: float = _LOG_EVERY_S):
        self._lock = threading.Lock()
        self._log_every_s = log_every_s
        self._problems: Counter = Counter()  # cause -> frames since the last take()
        self._totals: Counter = Counter()  # cause -> since the node started
        self._messages: dict[str, tuple[str, str]] = {}  # cause -> (level, last message)
        self._last_log: dict[str, float] = {}
        self._counts = dict.fromkeys(
            (
                "frames_rejected",
                "frames_processed",
                "frames_abandoned",
                "frames_tracked",
                "tracks_lost",
                "background_detections",
                "redetections_deferred",
                "frames_depth_out_of_range",
            ),
            0,
        )
        self._reports: list[Status] = []
        self._detections = 0

    def problem(self, cause: str, level: str, message: str, now: float, frame: bool = True) -> bool:
        """Count a rejected input (``frame``: a synchronised frame, else a single message); True when it
        should be logged now (at most once per cause every ``log_every_s``)."""
        with self._lock:
            self._problems[cause] += 1
            self._totals[cause] += 1
            self._counts["frames_rejected"] += frame
            self._messages[cause] = (level, message)
            log = now - self._last_log.get(cause, -1e9) >= self._log_every_s
            if log:
                self._last_log[cause] = now
        return log

    def count(self, counter: str, n: int = 1) -> None:
        with self._lock:
            self._counts[counter] += n

    def frame_done(self, reports: list[Status], n_detections: int) -> None:
        with self._lock:
            self._counts["frames_processed"] += 1
            self._reports, self._detections = reports, n_detections

    def counts(self) -> dict[str, int]:
        """The counters since the node started (frames_processed, frames_rejected, frames_too_old, ...)."""
        with self._lock:
            return self._counters()

    def _counters(self) -> dict[str, int]:
        return {**self._counts, **{name: self._totals[cause] for name, cause in self.BY_CAUSE}}

    def take(self) -> tuple[Status, list[Status], dict]:
        """(the input status of the period now ending, the last frame's object statuses, the counters)."""
        with self._lock:
            problems, self._problems = self._problems, Counter()
            counts = {**self._counters(), "detections_last_frame": self._detections}
            return input_status(problems, dict(self._messages)), list(self._reports), counts


def node_status(
    notes: list[str],
    config_error: str,
    state: str,
    latency,
    stages: dict,
    counts: dict,
    slot,
    sync,
    device: str,
    model: str,
) -> Status:
    """The node's own status: WARN with ``notes`` (sync, silence), ERROR when not configured, else OK; its
    values are the counters (``NodeHealth.take``), rate and latency (``latency``, ``stages``: RollingStats),
    the mailbox's (``slot``: LatestSlot) and the synchroniser's (``sync``: ApproximateTimeSync or None)."""
    level = "WARN" if notes else "OK"
    if config_error:
        level, notes = "ERROR", [f"not configured: {config_error}"]
    stats, p50 = latency.summary(), {k: v.summary()["latency_p50_ms"] for k, v in stages.items()}
    st = sync.stats if sync is not None else None
    values = {
        "state": state,
        "rate_hz": stats["rate_hz"],
        "latency_p50_ms": stats["latency_p50_ms"],
        "latency_p95_ms": stats["latency_p95_ms"],
        **counts,
        "frames_dropped": slot.dropped,
        "unsynced_dropped": sum(st.evicted) if st else 0,
        "messages_received": sum(st.received) if st else 0,
        "frames_synchronised": st.matched if st else slot.put_count,  # refused sets included (frames_rejected)
        "sync_resets": st.resets if st else 0,
        "stamp_outliers": st.outliers if st else 0,
        "since_arrival_p50_ms": p50["arrival"],
        "inference_p50_ms": p50["inference"],
        "ros_overhead_p50_ms": p50["ros"],
        "device": device,
        "model": model,
    }
    if device == "cuda":
        import torch

        values["gpu_memory_allocated_mb"] = torch.cuda.memory_allocated() / 2**20
        values["gpu_memory_reserved_mb"] = torch.cuda.memory_reserved() / 2**20
    return Status("node", level, "; ".join(notes) or "running", values)


def estimate_summary(out: Outcome, stamp_ns: int) -> str:
    """The answer of an ~/estimate call: the frame's stamp, and per object with detections what was
    published (with its confidence, or sigma without a confidence model) or why not."""
    parts = []
    for r in out.objects:
        if r.selected:
            best = r.selected[0]
            how = f"confidence {best.confidence:.2f}" if math.isfinite(best.confidence) else f"sigma {best.sigma:.3f}"
            parts.append(f"{r.name}: {len(r.selected)} published ({how})")
        elif r.detections:
            parts.append(f"{r.name}: not published ({r.rejected})")
    published = sum(len(r.selected) for r in out.objects)
    found = "; ".join(parts) if parts else "no object found"
    return f"frame {stamp_ns / 1e9:.6f}: {published} pose(s) published; {found}"
