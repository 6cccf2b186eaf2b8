"""
Planar orientation as a unit quaternion about z (REP 103: yaw counter-clockwise).

One formula each way, used by the ROS conversions (:mod:`skidsync_ros.nodes.rosconv`), the
bag writer and reader (:mod:`skidsync_ros.core.io.bagio`) and the tracker's checked
conversion (:func:`skidsync_ros.core.online.control.yaw_from_quaternion`).
"""

from __future__ import annotations

import math


def yaw_of_quaternion(x: float, y: float, z: float, w: float) -> float:
    """
    Return the yaw (rad in [-pi, pi], about z) of the quaternion ``(x, y, z, w)``.

    Scale-invariant and unchecked: a non-finite quaternion gives nan, the zero one 0 (the
    callers that must refuse those check first).
    """
    return math.atan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


def quaternion_of_yaw(yaw: float) -> tuple[float, float, float, float]:
    """Return the unit quaternion ``(x, y, z, w)`` of a rotation by ``yaw`` (rad) about z."""
    half = 0.5 * float(yaw)
    return 0.0, 0.0, math.sin(half), math.cos(half)
