"""Header copies: every built message gets its own Header and Time.

Assigning ``header.stamp`` would share the caller's Time object, so a later change
to the caller's header would silently change a message already built.
"""

from builtin_interfaces.msg import Time
from std_msgs.msg import Header


def copy_stamp(stamp: Time) -> Time:
    return Time(sec=int(stamp.sec), nanosec=int(stamp.nanosec))


def copy_header(header: Header) -> Header:
    return Header(stamp=copy_stamp(header.stamp), frame_id=str(header.frame_id))


def stamp_to_ns(stamp: Time) -> int:
    """builtin_interfaces/Time -> integer nanoseconds (exact: stamps are matched by equality)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    if ns < 0:
        raise ValueError(f"a ROS stamp cannot be negative: {ns} ns")
    return Time(sec=int(ns) // 1_000_000_000, nanosec=int(ns) % 1_000_000_000)


def clock_msg(ns: int):
    """rosgraph_msgs/Clock for /clock (simulated time during replay)."""
    from rosgraph_msgs.msg import Clock

    return Clock(clock=ns_to_stamp(ns))
