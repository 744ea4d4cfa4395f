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


def sync_notes(received: list[int], matched: int, seen_before: tuple[int, int], topics: list[str],
               slop_s: float) -> list[str]:  # fmt: skip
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


def silence_note(now: float, since_frame: float, last_input: dict[str, float], topics: list[str],
                 stale_after_s: float) -> str | None:  # fmt: skip
    """"no input ..." when the last synchronised frame (or activation) is ``since_frame`` seconds ago,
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


def object_reports(out: Outcome, published_ids: dict[int, str], warn_sigma: float, warn_ratio: float
                   ) -> list[Status]:  # fmt: skip
    """One status per object of the frame that was detected or skipped (``published_ids``: obj_id -> name
    of the objects the node publishes)."""
    reports = []
    for r in out.objects:
        dets, ok = r.detections, r.selected
        if not dets:
            continue
        best = ok[0] if ok else dets[0]
        values = {"sigma": best.sigma, "inlier_ratio": best.inlier_ratio, "inlier_count": best.inlier_count,
                  "valid_points": best.valid_points, "anchor": best.anchor, "instances": len(dets),
                  "published": len(ok), "segmentation_score": best.seg_score,
                  "fit_residual_mm": best.fit_residual_m * 1000.0, "from_twin": best.from_twin,
                  "confidence": best.confidence}  # fmt: skip
        if not ok:
            reports.append(Status(r.name, "WARN", f"not published: {r.rejected}", values))
        elif best.sigma > warn_sigma or best.inlier_ratio < warn_ratio:
            reports.append(Status(r.name, "WARN", f"published, low confidence (sigma {best.sigma:.3f}, inlier "
                                  f"ratio {best.inlier_ratio:.2f})", values))  # fmt: skip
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
