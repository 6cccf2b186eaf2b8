"""
Conversions between ROS 2 messages and the package's numbers: stamps, yaw, latched QoS.

The one place the nodes and tools convert:

- stamps (``builtin_interfaces/Time``) to and from integer nanoseconds, exactly (integer
  arithmetic, no float in between), and to and from seconds (rounded to the nearest
  nanosecond); the nanoseconds as text with 9 decimals, as ``tracker_status`` carries
  them (docs/coordinator.md);
- the yaw of a planar pose (rad, counter-clockwise about z, REP 103) to and from an
  orientation quaternion about z;
- the latched QoS profile (reliable, TRANSIENT_LOCAL, keep last) of the plans, the
  schedule, the tracker claims, the safety alarm, the hold and the stop flags.

Conventions. A stamp's ``sec`` is an int32 and its ``nanosec`` lies in ``[0, 1e9)``, also
for times before the epoch: -1 ns is ``sec = -1, nanosec = 999999999`` (floor division, as
rclpy's Duration does). A time outside the int32 range of ``sec`` (after 2038-01-19 for
wall clocks) is refused with ValueError rather than wrapped. Numbers may be Python or numpy
scalars: they are converted to ``int`` or ``float`` before any arithmetic, so numpy 1.26
and numpy 2 (NEP 50 promotion) give the same results.

The messages are duck-typed on the way in (any object with ``sec``/``nanosec`` or
``x, y, z, w``, so rosbags' message classes work too); the messages made are rclpy's.
"""

from __future__ import annotations

import math
from typing import Any

from builtin_interfaces.msg import Time as TimeMsg
from geometry_msgs.msg import Quaternion
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from skidsync_ros.core.common.orientation import quaternion_of_yaw, yaw_of_quaternion

NANOSECONDS_PER_SECOND = 1_000_000_000
#: The range of ``builtin_interfaces/Time.sec`` (int32).
SEC_MIN = -2 ** 31
SEC_MAX = 2 ** 31 - 1
#: The first and last nanosecond a stamp can hold.
STAMP_MIN_NS = SEC_MIN * NANOSECONDS_PER_SECOND
STAMP_MAX_NS = SEC_MAX * NANOSECONDS_PER_SECOND + NANOSECONDS_PER_SECOND - 1


# ------------------------------------------------------------------------ stamps


def nanoseconds_from_stamp(stamp: Any) -> int:
    """Return the nanoseconds of a builtin_interfaces/Time, exactly (integer arithmetic)."""
    return int(stamp.sec) * NANOSECONDS_PER_SECOND + int(stamp.nanosec)


def stamp_from_nanoseconds(nanoseconds: int) -> TimeMsg:
    """
    Return the builtin_interfaces/Time of a time in nanoseconds, exactly.

    Raises
    ------
    ValueError
        a time outside the int32 range of ``sec``, or a number that is not an integer.

    """
    if isinstance(nanoseconds, float) and not nanoseconds.is_integer():
        raise ValueError(f'expected a whole number of nanoseconds, got {nanoseconds!r}')
    nanoseconds = int(nanoseconds)
    if not STAMP_MIN_NS <= nanoseconds <= STAMP_MAX_NS:
        raise ValueError(f'time {nanoseconds} ns is outside the range of a '
                         f'builtin_interfaces/Time (sec in [{SEC_MIN}, {SEC_MAX}])')
    sec, nanosec = divmod(nanoseconds, NANOSECONDS_PER_SECOND)
    return TimeMsg(sec=sec, nanosec=nanosec)


def nanoseconds_from_seconds(seconds: float) -> int:
    """
    Return a time in seconds as nanoseconds, rounded to the nearest (half to even).

    The product ``seconds * 1e9`` is a float: exact up to 2**53 ns (about 104 days); a
    wall-clock time (1.7e9 s) comes out within 256 ns. Exact times stay in nanoseconds.

    Raises
    ------
    ValueError
        a non-finite time.

    """
    seconds = float(seconds)
    if not math.isfinite(seconds):
        raise ValueError(f'expected a finite time in seconds, got {seconds!r}')
    return int(round(seconds * 1e9))


def seconds_from_stamp(stamp: Any) -> float:
    """Return the seconds of a builtin_interfaces/Time (its nanoseconds times 1e-9)."""
    return nanoseconds_from_stamp(stamp) * 1e-9


def stamp_from_seconds(seconds: float) -> TimeMsg:
    """
    Return the builtin_interfaces/Time of a time in seconds, rounded to the nanosecond.

    Raises
    ------
    ValueError
        a non-finite time or one outside the range of a stamp.

    """
    return stamp_from_nanoseconds(nanoseconds_from_seconds(seconds))


def format_nanoseconds(nanoseconds: int) -> str:
    """Format nanoseconds as seconds with 9 decimals, exactly (``12.000000005``)."""
    nanoseconds = int(nanoseconds)
    sign = '-' if nanoseconds < 0 else ''
    seconds, rest = divmod(abs(nanoseconds), NANOSECONDS_PER_SECOND)
    return f'{sign}{seconds}.{rest:09d}'


# ------------------------------------------------------------------------ orientation


def yaw_from_orientation(orientation: Any) -> float:
    """
    Return the yaw (rad in [-pi, pi], CCW about z) of an orientation quaternion.

    Scale-invariant and unchecked: a non-finite quaternion gives nan (or a value the caller
    refuses with the rest of the pose), the zero quaternion gives 0. The tracker, which
    must refuse both, uses the checked
    :func:`skidsync_ros.core.online.control.yaw_from_quaternion` on the same formula.
    """
    return yaw_of_quaternion(float(orientation.x), float(orientation.y),
                             float(orientation.z), float(orientation.w))


def quaternion_from_yaw(yaw: float) -> Quaternion:
    """Return the orientation quaternion of a rotation by ``yaw`` (rad) about z."""
    x, y, z, w = quaternion_of_yaw(yaw)
    return Quaternion(x=x, y=y, z=z, w=w)


# ------------------------------------------------------------------------ QoS


def latched_qos(depth: int = 1) -> QoSProfile:
    """
    Return the latched profile: reliable, TRANSIENT_LOCAL, keep the last ``depth`` samples.

    A subscriber that joins late still receives the last ``depth`` samples of each
    publisher; publisher and subscriber must both use it.
    """
    return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


#: The latched profile of depth 1 (plans, schedule, claims, alarm, hold, stop flags).
LATCHED = latched_qos()
