"""
Timed references and tube pieces (paper eqs. 16-21, 32, 34).

A planned trajectory (eq. 16) is a polyline of waypoints travelled at the constant speed
vD. :class:`TimedTrajectory` attaches to every waypoint its time relative to departure.
:class:`TubePiece` is one stretch of that timeline on which the set guaranteed to contain
the robot's position is a fixed ellipsoid, centred on the reference, plus a margin. The
forbidden windows (eqs. 22-36) are computed between pieces of two robots.

Departure from the printed paper: eq. 34 measures time by distance from A_j and then
eq. 35 adds t_A again. We parametrise each piece by time directly, so that a point at
fraction alpha of a segment is at time ``t_start + alpha * duration`` (paper-notes 3).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
import functools
import math

import numpy as np


def rotation(theta: float) -> np.ndarray:
    """
    Return the 2-D rotation from the segment frame L to the world frame E.

    This is ``R_E^L(theta)'`` restricted to x and y (eq. 7 transposed).
    """
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def wrap_angle(angle: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class TimedTrajectory:
    """
    A polyline reference travelled at constant speed (eqs. 16, 19-21).

    Attributes
    ----------
    waypoints
        (n, 2) positions in metres, world frame.
    times
        (n,) time of each waypoint relative to departure, seconds; times[0] == 0.
    headings
        (n - 1,) heading of each segment, radians, CCW from world x (REP 103).

    """

    waypoints: np.ndarray
    times: np.ndarray
    headings: np.ndarray

    @classmethod
    def from_waypoints(cls, waypoints: np.ndarray, speed: float) -> 'TimedTrajectory':
        """Time a polyline for travel at constant ``speed`` (m/s), departing at t = 0."""
        points = np.asarray(waypoints, dtype=float)
        deltas = np.diff(points, axis=0)
        lengths = np.linalg.norm(deltas, axis=1)
        times = np.concatenate([[0.0], np.cumsum(lengths / speed)])
        headings = np.arctan2(deltas[:, 1], deltas[:, 0])
        return cls(points, times, headings)

    @property
    def duration(self) -> float:
        """Time from departure to arrival at the last waypoint, seconds."""
        return float(self.times[-1])

    @functools.cached_property
    def segment_count(self) -> int:
        """Return number of straight segments (computed once)."""
        return int(len(self.waypoints) - 1)

    @functools.cached_property
    def _time_list(self) -> list[float]:
        """Return the waypoint times as plain floats, for :meth:`segment_at`'s bisection."""
        return [float(t) for t in self.times]

    def turn_angles(self) -> np.ndarray:
        """Signed heading change at each interior waypoint, radians, in [-pi, pi)."""
        return np.array([wrap_angle(b - a)
                         for a, b in zip(self.headings[:-1], self.headings[1:])])

    def segment_at(self, t: float) -> int:
        """
        Index of the segment active at time t (clamped to the first and last).

        ``np.searchsorted(times, t, side='right') - 1``, by a bisection on plain floats
        (the same comparisons; NaN keeps numpy's answer).
        """
        if t != t:
            index = int(np.searchsorted(self.times, t, side='right')) - 1
        else:
            index = bisect.bisect_right(self._time_list, t) - 1
        return min(max(index, 0), self.segment_count - 1)

    @functools.cached_property
    def segment_durations(self) -> tuple[float, ...]:
        """
        Duration of each segment, seconds: ``np.diff(times)``, computed once.

        A cache: the trajectory is frozen and its arrays must not be changed in place.
        """
        return tuple(float(d) for d in np.diff(self.times))

    def blend_half_width(self, vertex: int) -> float:
        """Half-width (s) of the heading blend around interior waypoint ``vertex``."""
        durations = self.segment_durations
        return 0.5 * min(durations[vertex - 1], durations[vertex])

    def position_at(self, t: float) -> np.ndarray:
        """
        Desired position at time t after departure: :meth:`reference_at`'s, alone.

        The same arithmetic as :meth:`reference_at` (so the same bits), without the
        blended heading, for callers that need only the point.
        """
        segment = self.segment_at(t)
        t0, t1 = self.times[segment], self.times[segment + 1]
        fraction = min(max((t - t0) / (t1 - t0), 0.0), 1.0)
        a, b = self.waypoints[segment], self.waypoints[segment + 1]
        return a + fraction * (b - a)

    def heading_and_rate_at(self, t: float) -> tuple[float, float]:
        """
        Return reference heading (rad) and yaw rate w_D (rad/s) at time t after departure.

        The heading is continuous: around each interior waypoint it turns at a constant
        rate from the incoming to the outgoing segment heading, over a window of half a
        segment duration (the shorter one) on either side. A filleted corner (a polyline
        of chords of one control period each) is thereby an arc followed with the
        feed-forward yaw rate ``w_D`` (paper-notes 2, corners).
        """
        count = self.segment_count
        if count == 1 or t <= 0.0 or t >= self.duration:
            segment = 0 if t <= 0.0 else count - 1
            return float(self.headings[segment]), 0.0
        segment = self.segment_at(t)
        for vertex in (segment, segment + 1):
            if 1 <= vertex <= count - 1:
                half = self.blend_half_width(vertex)
                start = self.times[vertex] - half
                if start <= t < self.times[vertex] + half:
                    turn = wrap_angle(self.headings[vertex] - self.headings[vertex - 1])
                    rate = turn / (2.0 * half)
                    return float(self.headings[vertex - 1] + rate * (t - start)), float(rate)
        return float(self.headings[segment]), 0.0

    def reference_at(self, t: float) -> tuple[np.ndarray, float, int]:
        """
        Desired position, heading and segment index at time t after departure.

        The position moves along the polyline at vD; the heading is the blended one of
        :meth:`heading_and_rate_at`. Before departure the reference is the start; after
        arrival it is the goal.
        """
        segment = self.segment_at(t)
        t0, t1 = self.times[segment], self.times[segment + 1]
        fraction = min(max((t - t0) / (t1 - t0), 0.0), 1.0)
        a, b = self.waypoints[segment], self.waypoints[segment + 1]
        heading, _ = self.heading_and_rate_at(t)
        return a + fraction * (b - a), heading, segment

    def max_turn_rate(self) -> float:
        """Largest |w_D| of the blended heading (rad/s)."""
        rates = [abs(wrap_angle(self.headings[k] - self.headings[k - 1]))
                 / (2.0 * self.blend_half_width(k)) for k in range(1, self.segment_count)]
        return max(rates, default=0.0)

    def as_flat(self) -> list[float]:
        """``[x0, y0, t0, x1, y1, t1, ...]``, the delays-file form."""
        return [float(v) for row in np.column_stack([self.waypoints, self.times]) for v in row]

    @classmethod
    def from_flat(cls, flat: list[float]) -> 'TimedTrajectory':
        """Inverse of :meth:`as_flat`."""
        table = np.asarray(flat, dtype=float).reshape(-1, 3)
        deltas = np.diff(table[:, :2], axis=0)
        return cls(table[:, :2].copy(), table[:, 2].copy(),
                   np.arctan2(deltas[:, 1], deltas[:, 0]))


@dataclass(frozen=True)
class TubePiece:
    """
    A stretch of a robot's timeline on which its position set is a fixed ellipsoid.

    At time t in [t_start, t_end] (relative to the robot's departure) the robot's true
    position p satisfies ``p = c(t) + z + m`` with ``z' shape^-1 z <= 1`` and
    ``||m|| <= margin``, where the centre c(t) moves linearly from ``start`` to ``end``.
    A dwell piece (before departure at the start, after arrival at the goal) has
    ``start == end`` and may have an infinite ``t_start`` or ``t_end``.

    Attributes
    ----------
    start
        (2,) reference position at t_start, metres.
    end
        (2,) reference position at t_end, metres.
    t_start
        seconds after departure (may be -inf for the pre-departure dwell).
    t_end
        seconds after departure (may be +inf for the post-arrival dwell).
    shape
        (2, 2) world-frame shape matrix, m^2 (eqs. 24-25 with the exact projection).
    margin
        extra radius in metres (inter-sample motion, odometry noise).
    segment
        waypoint segment index; -1 before departure, n-1 after arrival.

    """

    start: np.ndarray
    end: np.ndarray
    t_start: float
    t_end: float
    shape: np.ndarray
    margin: float
    segment: int

    @property
    def is_dwell(self) -> bool:
        """
        Return True for a stationary piece (before departure or after arrival).

        The test of ``np.allclose(start, end)`` (default tolerances) on plain floats: every
        coordinate equal (infinities included) or, both finite, within
        ``atol + rtol |end|``; NaN is never close. ``np.allclose`` itself took most of the
        time of preparing pieces for the window solvers.
        """
        start = np.asarray(self.start, dtype=float).ravel().tolist()
        end = np.asarray(self.end, dtype=float).ravel().tolist()
        if len(start) != len(end):
            return bool(np.allclose(self.start, self.end))
        return all(_close(a, b) for a, b in zip(start, end))

    def centre_at(self, t: float) -> np.ndarray:
        """Return reference position at time t inside the piece."""
        if self.is_dwell or not math.isfinite(self.t_end - self.t_start):
            return self.start.copy()
        fraction = (t - self.t_start) / (self.t_end - self.t_start)
        return self.start + fraction * (self.end - self.start)

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box containing the piece's whole position set."""
        half = np.sqrt(np.clip(np.diag(self.shape), 0.0, None)) + self.margin
        low = np.minimum(self.start, self.end) - half
        high = np.maximum(self.start, self.end) + half
        return low, high


#: ``np.isclose``'s default tolerances, used by :attr:`TubePiece.is_dwell`.
_CLOSE_RTOL = 1e-5
_CLOSE_ATOL = 1e-8


def _close(a: float, b: float) -> bool:
    """``np.isclose(a, b)`` with the default tolerances, on two floats."""
    if a == b:
        return True
    if not (math.isfinite(a) and math.isfinite(b)):
        return False
    return abs(a - b) <= _CLOSE_ATOL + _CLOSE_RTOL * abs(b)


def world_shape(segment_shape: np.ndarray, heading: float) -> np.ndarray:
    """
    Rotate a segment-frame xy shape into the world frame (paper-notes 3, eqs. 24-25).

    The printed (24)-(25) use ``R(theta)^T`` on the offset; with the error defined in L the
    world-frame shape is ``R_E^L(theta)' Q_xy R_E^L(theta)``, which is what we return.
    """
    rot = rotation(heading)
    shape = rot @ np.asarray(segment_shape, dtype=float) @ rot.T
    return 0.5 * (shape + shape.T)
