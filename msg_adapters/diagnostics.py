"""Plain values -> diagnostic_msgs DiagnosticStatus / DiagnosticArray.

One status per monitored thing (diagnostic_updater convention): one per detected
object and one for the node. Values are formatted here, once, so every consumer
of /diagnostics sees the same number formatting.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from numbers import Integral, Real

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import Header

from .errors import InvalidDiagnosticError
from .header import copy_stamp

LEVELS = {"OK": 0, "WARN": 1, "ERROR": 2, "STALE": 3}


def _level_byte(level: int | str) -> bytes:
    if isinstance(level, str):
        if level.upper() not in LEVELS:
            raise InvalidDiagnosticError(f"diagnostic level {level!r} is not one of {', '.join(LEVELS)}")
        level = LEVELS[level.upper()]
    if isinstance(level, bytes) and len(level) == 1:
        level = level[0]
    if isinstance(level, bool):
        raise InvalidDiagnosticError(f"diagnostic level {level!r} is a bool; use OK, WARN, ERROR or STALE")
    if not isinstance(level, Integral) or not 0 <= int(level) <= 3:
        raise InvalidDiagnosticError(f"diagnostic level {level!r} is not 0..3 (OK, WARN, ERROR, STALE)")
    return bytes([int(level)])


def format_value(value: object) -> str:
    """Format one diagnostic value: 6 significant digits for reals, true/false for bools."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, Integral):
        return str(int(value))
    if isinstance(value, Real):
        v = float(value)
        return "nan" if math.isnan(v) else f"{v:.6g}"
    return str(value)


def diagnostic_status(
    name: str,
    level: int | str,
    message: str = "",
    hardware_id: str = "",
    values: Mapping[str, object] | None = None,
) -> DiagnosticStatus:
    """Build one DiagnosticStatus.

    Args:
        level: 0..3 or "OK" / "WARN" / "ERROR" / "STALE".
        values: key -> value; values are formatted with :func:`format_value`.
    """
    return DiagnosticStatus(
        level=_level_byte(level),
        name=str(name),
        message=str(message),
        hardware_id=str(hardware_id),
        values=[KeyValue(key=str(k), value=format_value(v)) for k, v in (values or {}).items()],
    )


def diagnostic_array(statuses: Iterable[DiagnosticStatus], stamp: Time) -> DiagnosticArray:
    """Wrap statuses in a DiagnosticArray stamped ``stamp``."""
    return DiagnosticArray(header=Header(stamp=copy_stamp(stamp)), status=list(statuses))


def status_level(status: DiagnosticStatus) -> int:
    """The level of a DiagnosticStatus as an int (rclpy stores it as one byte)."""
    lvl = status.level
    return lvl[0] if isinstance(lvl, bytes | bytearray) else int(lvl)


def status_values(status: DiagnosticStatus) -> dict[str, str]:
    """The key/value pairs of a DiagnosticStatus as a dict."""
    return {kv.key: kv.value for kv in status.values}
