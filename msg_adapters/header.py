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
