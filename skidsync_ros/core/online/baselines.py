"""
The baselines the coordinator is compared with: no coordination, zone reservation, hull.

Pure: numpy and the production scheduler only; no rclpy, no matplotlib. The closed loop
of the no-coordination baseline lives one layer up
(:mod:`skidsync_ros.core.report.comparison` runs
:func:`skidsync_ros.core.sim.closed_loop.simulate_fleet`); this module measures the run it
is given (:func:`closed_loop_approaches`). ``docs/baselines.md`` describes all three.

**No coordination.** Every robot departs at its request. :func:`nominal_approaches` gives
the exact closest approach of every pair on the nominal references alone (the relative
position is piecewise linear in time, so each piece's minimum is closed-form), and
:func:`closed_loop_approaches` the closest approach of the true positions of a closed-loop
run, per pair, with its time and both positions.

**Conflict-zone reservation** (how fleet managers commonly serialise crossings, as
Open-RMF's mutex groups do). Each pair of robots (i, j) has one lock. Robot i *is in the
zone* of the lock at time tau after its departure when its reference point lies closer
than ``S_ij + r_i(tau) + R_jk`` to some piece k of robot j's route
(:class:`RouteCapsules`: its segments, its start and its goal), where ``S_ij`` is the
pair's safety distance, ``r_i(tau)`` the radius of the disc around the reference that
holds robot i's tube (:class:`TubeRadius`: the xy ellipse of the tube at the level
``c(tau)`` of the delays file, plus the margin the windows use, plus the stopping margin
after arrival) and ``R_jk`` the largest such radius of robot j on piece k. The zone is
thus the part of i's swept, tube-padded footprint that overlaps j's padded route. We
implement the *timed* rule: a robot departs only when it can hold every lock of its route
at the times it will be in the zone, first come first served in request order
(:func:`zone_reservation`). Waiting at the start for each lock in turn would
need a change of the trackers (a stop inside the route); departing only when every hold
fits needs none, and it is what a reservation system with known travel times does.

Why it is safe: if the true centres of i and j come closer than ``S_ij`` at time t, then
their reference points are closer than ``S_ij + r_i + r_j`` (the tube holds), and j's
reference point lies on a piece k of j's route with ``r_j <= R_jk``, so i is in the zone;
likewise j. Holds of one lock
never overlap in time, so that cannot happen. The holds are open intervals of time; an
instant missing at a piece boundary does not matter, because a true distance below ``S``
lasts an open interval of time, on which both robots are in the zone at every instant
except finitely many. The tracker departs up to the departure tolerance after its grant
and times its reference from there, so each hold is widened by the tolerance at its end.

How conservative it is: the zone is a disc padding (the circle around the tube's ellipse,
a factor ``sqrt(lambda_max / lambda_min)`` of the ellipse's minor semi-axis), the other
robot is padded by its largest radius on each piece, and a pair's crossings share one
lock. A goal inside another robot's zone holds the lock forever (no start for the other
robot after that: the schedule is empty and says why).
The exact windows instead forbid only the offsets at which the two tubes really meet.

**Hull.** The exact scheduler's starts with the paper's hull ``[lower, upper]`` of eq. 36
(:func:`skidsync_ros.core.online.scheduler.windows_for_mode` in ``'hull'`` mode).

The safety distance of a pair is an argument (``safety_of(first, second)``): ``2 gamma``
for one robot type (:func:`uniform_safety`), ``gamma_i + gamma_j`` for a mixed fleet.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
from typing import Callable, Mapping, Optional, Sequence

import numpy as np

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.common.intervals import interval_union
from skidsync_ros.core.common.trajectory import TimedTrajectory
from skidsync_ros.core.io.delays import DelaysData, Interval
from skidsync_ros.core.online.scheduler import (earliest_start, NoFeasibleStartError,
                                                windows_for_mode, WindowsOf)

__all__ = ('SafetyOf', 'uniform_safety', 'PairApproach', 'padded_minimum', 'nominal_approach',
           'nominal_approaches', 'closed_loop_approaches', 'TubeRadius', 'tube_radii',
           'point_route_distance', 'capsule_intervals', 'segment_capsule_interval',
           'RouteCapsules', 'zone_holds', 'ZoneLock',
           'zone_locks', 'zone_windows', 'Schedule', 'schedule_of', 'schedule_in_request_order',
           'zone_reservation', 'hull_schedule', 'exact_schedule', 'no_coordination_schedule')

#: ``safety_of(first, second)``: the safety distance of a pair of robots, metres.
SafetyOf = Callable[[str, str], float]


def uniform_safety(delays: DelaysData) -> SafetyOf:
    """Return the one-type safety distance ``2 gamma`` of the delays file for every pair."""
    distance = float(delays.safety_distance)
    return lambda first, second: distance


# ------------------------------------------------------------------------ closest approach


@dataclass(frozen=True)
class PairApproach:
    """
    The closest approach of two robots over a run.

    Attributes
    ----------
    first, second
        the pair, in fleet order.
    distance
        the smallest centre distance, m.
    time
        the sim time at which it happens, s (the first such instant).
    first_position, second_position
        the two centres then, m.
    safety_distance
        the pair's safety distance, m.

    """

    first: str
    second: str
    distance: float
    time: float
    first_position: tuple[float, float]
    second_position: tuple[float, float]
    safety_distance: float

    @property
    def label(self) -> str:
        """Return the pair label ``first-second`` (the monitor's ``/distances`` layout)."""
        return f'{self.first}-{self.second}'

    @property
    def closer_than_safety(self) -> bool:
        """Return True when the pair came strictly closer than its safety distance."""
        return self.distance < self.safety_distance


def _breaks(trajectory: TimedTrajectory, start: float,
            extra: Sequence[float] = ()) -> list[float]:
    return [start + float(t) for t in trajectory.times] + [start + float(t) for t in extra]


def _segment_minimum(a0: np.ndarray, a1: np.ndarray) -> tuple[float, float]:
    """Minimum of ``|a0 + s (a1 - a0)|`` over s in [0, 1]: (value, s)."""
    delta = a1 - a0
    square = float(delta @ delta)
    s = 0.0 if square == 0.0 else min(max(-float(a0 @ delta) / square, 0.0), 1.0)
    point = a0 + s * delta
    return math.sqrt(float(point @ point)), s


def padded_minimum(first: TimedTrajectory, start_first: float,
                   second: TimedTrajectory, start_second: float,
                   radius_first: Optional['TubeRadius'] = None,
                   radius_second: Optional['TubeRadius'] = None
                   ) -> tuple[float, float, np.ndarray, np.ndarray]:
    """
    Exact minimum over time of ``|c_1(t) - c_2(t)| - r_1(t) - r_2(t)``.

    ``c`` are the references (a robot stands at its start before departure and at its goal
    after arrival), ``r`` the piecewise-constant tube radii (zero when None). Between two
    consecutive break times (waypoint times, radius changes) the difference of the
    references is affine and the radii constant: each piece's minimum is closed-form.
    Returns (value, time, c_1, c_2).
    """
    extra_first = radius_first.break_times if radius_first is not None else ()
    extra_second = radius_second.break_times if radius_second is not None else ()
    times = sorted(set(_breaks(first, start_first, extra_first)
                       + _breaks(second, start_second, extra_second)))
    best = (math.inf, math.nan, np.zeros(2), np.zeros(2))

    def offset(t: float) -> tuple[np.ndarray, np.ndarray]:
        return (first.position_at(t - start_first), second.position_at(t - start_second))

    def radii(t: float) -> float:
        total = 0.0
        if radius_first is not None:
            total += radius_first.at(t - start_first)
        if radius_second is not None:
            total += radius_second.at(t - start_second)
        return total

    for t0, t1 in zip(times[:-1], times[1:]):
        p0, q0 = offset(t0)
        p1, q1 = offset(t1)
        distance, s = _segment_minimum(p0 - q0, p1 - q1)
        middle = 0.5 * (t0 + t1)
        value = distance - radii(middle)
        if value < best[0]:
            t = t0 + s * (t1 - t0)
            best = (value, t, p0 + s * (p1 - p0), q0 + s * (q1 - q0))
    for t in times:                       # the radii change at the break times themselves
        p, q = offset(t)
        value = float(np.linalg.norm(p - q)) - radii(t)
        if value < best[0]:
            best = (value, t, p, q)
    return best


def nominal_approach(first: str, second: str, trajectories: Mapping[str, TimedTrajectory],
                     starts: Mapping[str, float], safety_distance: float) -> PairApproach:
    """Return the exact closest approach of two references departing at ``starts``."""
    distance, t, p, q = padded_minimum(trajectories[first], float(starts[first]),
                                       trajectories[second], float(starts[second]))
    return PairApproach(first, second, float(distance), float(t), (float(p[0]), float(p[1])),
                        (float(q[0]), float(q[1])), float(safety_distance))


def _pairs(robots: Sequence[str]) -> list[tuple[str, str]]:
    return [(robots[i], robots[j]) for i in range(len(robots))
            for j in range(i + 1, len(robots))]


def nominal_approaches(trajectories: Mapping[str, TimedTrajectory],
                       starts: Mapping[str, float], safety_of: SafetyOf,
                       robots: Optional[Sequence[str]] = None) -> list[PairApproach]:
    """Return every pair's exact closest approach on the nominal references alone."""
    robots = list(robots if robots is not None else starts)
    return [nominal_approach(a, b, trajectories, starts, safety_of(a, b))
            for a, b in _pairs(robots)]


def closed_loop_approaches(times: np.ndarray, positions: Mapping[str, np.ndarray],
                           safety_of: SafetyOf,
                           robots: Optional[Sequence[str]] = None) -> list[PairApproach]:
    """
    Return every pair's closest approach in a closed-loop run (true positions, per period).

    ``positions[robot]`` is (n, 2) or (n, 3) (true poses), one row per time of ``times``;
    the pairs are those of :func:`~skidsync_ros.core.online.monitoring.pair_labels`.

    Raises
    ------
    InputError
        rows that do not match the times.

    """
    times = np.asarray(times, dtype=float)
    robots = list(robots if robots is not None else positions)
    points = {}
    for robot in robots:
        array = np.asarray(positions[robot], dtype=float)
        if array.ndim != 2 or array.shape[0] != times.shape[0] or array.shape[1] < 2:
            raise InputError(f'expected {times.shape[0]} rows of positions, got shape '
                             f'{array.shape}', robot=robot)
        points[robot] = array[:, :2]
    result = []
    for a, b in _pairs(robots):
        if times.size == 0:
            result.append(PairApproach(a, b, math.inf, math.nan, (math.nan, math.nan),
                                       (math.nan, math.nan), float(safety_of(a, b))))
            continue
        gaps = np.linalg.norm(points[a] - points[b], axis=1)
        k = int(np.argmin(gaps))
        result.append(PairApproach(a, b, float(gaps[k]), float(times[k]),
                                   (float(points[a][k, 0]), float(points[a][k, 1])),
                                   (float(points[b][k, 0]), float(points[b][k, 1])),
                                   float(safety_of(a, b))))
    return result


# ------------------------------------------------------------------------ tube radii


@dataclass(frozen=True)
class TubeRadius:
    """
    Radius of a disc around a robot's reference that holds its true position (eq. 15).

    At time tau after departure the position lies in the tube's xy ellipse
    ``c(tau) E P^-1 E'`` plus the margin (the windows' pieces, :mod:`~skidsync_ros.core.
    offline.pipeline`): the disc of radius ``sqrt(c(tau) lambda_max(E P^-1 E')) + margin``
    holds it. Before departure the level is 1 and the margin 0 (the windows' start dwell);
    after arrival the last level and ``margin + stop_margin`` (the stale commands).

    Attributes
    ----------
    levels
        (k, 2) rows (tau, level), piecewise constant (the delays file's schedule).
    semi_axis_squared
        lambda_max of the xy shape, m^2.
    margin
        the inter-sample and noise margin of the windows, m.
    stop_margin
        the motion after arrival, m.
    duration
        the reference's duration, s.

    """

    levels: np.ndarray
    semi_axis_squared: float
    margin: float
    stop_margin: float
    duration: float

    @property
    def break_times(self) -> tuple[float, ...]:
        """Return the times after departure at which the radius may change."""
        rows = [float(t) for t in self.levels[:, 0] if 0.0 < t < self.duration]
        return tuple(rows + [0.0, self.duration])

    def at(self, tau: float) -> float:
        """Return the radius at time tau after departure (m)."""
        if tau < 0.0:
            return math.sqrt(self.semi_axis_squared)
        table = self.levels
        if tau >= self.duration:
            return math.sqrt(float(table[-1, 1]) * self.semi_axis_squared) + self.margin \
                + self.stop_margin
        row = int(np.searchsorted(table[:, 0], tau, side='right')) - 1
        return math.sqrt(float(table[max(row, 0), 1]) * self.semi_axis_squared) + self.margin

    @property
    def maximum(self) -> float:
        """Return the largest radius over the robot's whole timeline (m)."""
        moving = math.sqrt(float(np.max(self.levels[:, 1])) * self.semi_axis_squared)
        return max(moving + self.margin, self.at(math.inf), self.at(-1.0))


def tube_radii(delays: DelaysData, stop_margin: float = 0.0) -> dict[str, TubeRadius]:
    """
    Return each robot's :class:`TubeRadius` from the delays file.

    ``stop_margin`` is the offline phase's motion after arrival
    (:func:`skidsync_ros.core.offline.pipeline.stop_margin` of the scenario); the delays
    file does not hold it.

    Raises
    ------
    InputError
        a negative or non-finite stop margin.

    """
    if not (math.isfinite(stop_margin) and stop_margin >= 0.0):
        raise InputError(f'expected a stop margin >= 0 m, got {stop_margin}', key='stop_margin')
    shape = np.asarray(delays.tube.xy_shape, dtype=float)
    semi = float(np.linalg.eigvalsh(0.5 * (shape + shape.T)).max())
    return {robot: TubeRadius(np.asarray(delays.tube_levels[robot], dtype=float), semi,
                              float(delays.tube.margin), float(stop_margin),
                              delays.trajectories[robot].duration)
            for robot in delays.robots}


# ------------------------------------------------------------------------ zone geometry


def point_route_distance(points: np.ndarray, route: np.ndarray) -> np.ndarray:
    """Return the distance of each point (n, 2) to a polyline (m, 2), by segment distances."""
    route = np.asarray(route, dtype=float)
    a = route[:-1] if len(route) > 1 else route
    b = route[1:] if len(route) > 1 else route
    return np.min(_point_segment_distances(points, a, b), axis=1)


def _point_segment_distances(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return (n, m): the distance of each point to each segment ``[a_k, b_k]``."""
    points = np.atleast_2d(np.asarray(points, dtype=float))
    ab = b - a
    square = np.einsum('ij,ij->i', ab, ab)
    rel = points[:, None, :] - a[None, :, :]
    safe = np.where(square > 0, square, 1.0)
    s = np.clip(np.where(square > 0, np.einsum('nij,ij->ni', rel, ab) / safe, 0.0), 0.0, 1.0)
    closest = a[None, :, :] + s[:, :, None] * ab[None, :, :]
    return np.linalg.norm(points[:, None, :] - closest, axis=2)


def _intersect(lo: np.ndarray, hi: np.ndarray, lo2: np.ndarray, hi2: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    return np.maximum(lo, lo2), np.minimum(hi, hi2)


def _slabs(value: np.ndarray, slope: np.ndarray, lo: np.ndarray, hi: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray]:
    """Open sets of s with ``lo < value + slope s < hi`` (empty as lo >= hi)."""
    inside = (lo < value) & (value < hi)
    flat = slope == 0.0
    safe = np.where(flat, 1.0, slope)
    first, second = (lo - value) / safe, (hi - value) / safe
    low = np.where(flat, np.where(inside, -np.inf, np.inf), np.minimum(first, second))
    high = np.where(flat, np.where(inside, np.inf, -np.inf), np.maximum(first, second))
    return low, high


def _discs(p0: np.ndarray, d: np.ndarray, centres: np.ndarray, radii: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray]:
    """Open sets of s with ``|p0 + s d - centre_k| < radius_k`` (empty as lo >= hi)."""
    rel = p0[None, :] - centres
    a = float(d @ d)
    b = rel @ d
    c = np.einsum('ij,ij->i', rel, rel) - radii * radii
    if a == 0.0:
        return (np.where(c < 0.0, -np.inf, np.inf), np.where(c < 0.0, np.inf, -np.inf))
    discriminant = b * b - a * c
    root = np.sqrt(np.clip(discriminant, 0.0, None))
    hit = discriminant > 0.0
    return (np.where(hit, (-b - root) / a, np.inf), np.where(hit, (-b + root) / a, -np.inf))


def capsule_intervals(p0: np.ndarray, p1: np.ndarray, a: np.ndarray, b: np.ndarray,
                      radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    Return, per capsule k, the open set of s with ``dist(p0 + s (p1 - p0), [a_k, b_k]) < r_k``.

    The open capsule around a segment is convex, so each set is one open interval
    ``(lo_k, hi_k)``, empty when ``lo_k >= hi_k``: the hull of the line's intervals in the
    two end discs and in the open rectangle between them (their union is that interval).
    A segment with ``a_k == b_k`` is a disc.
    """
    p0, p1 = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
    a, b = np.atleast_2d(np.asarray(a, dtype=float)), np.atleast_2d(np.asarray(b, dtype=float))
    radii = np.broadcast_to(np.asarray(radii, dtype=float), (a.shape[0],))
    d = p1 - p0
    lo_a, hi_a = _discs(p0, d, a, radii)
    lo_b, hi_b = _discs(p0, d, b, radii)
    ab = b - a
    length = np.linalg.norm(ab, axis=1)
    safe = np.where(length > 0, length, 1.0)
    u = ab / safe[:, None]
    n = np.column_stack([-u[:, 1], u[:, 0]])
    rel = p0[None, :] - a
    lo_r, hi_r = _intersect(*_slabs(np.einsum('ij,ij->i', rel, u), u @ d,
                                    np.zeros_like(length), length),
                            *_slabs(np.einsum('ij,ij->i', rel, n), n @ d, -radii, radii))
    empty_r = (length <= 0) | (lo_r >= hi_r)
    lo_r, hi_r = np.where(empty_r, np.inf, lo_r), np.where(empty_r, -np.inf, hi_r)
    return (np.minimum(np.minimum(lo_a, lo_b), lo_r), np.maximum(np.maximum(hi_a, hi_b), hi_r))


def segment_capsule_interval(p0: np.ndarray, p1: np.ndarray, a: np.ndarray, b: np.ndarray,
                             radius: float) -> Optional[Interval]:
    """Return the open set of s with ``dist(p0 + s (p1 - p0), [a, b]) < radius``, or None."""
    lo, hi = capsule_intervals(p0, p1, a, b, np.array([radius]))
    return (float(lo[0]), float(hi[0])) if lo[0] < hi[0] else None


@dataclass(frozen=True)
class RouteCapsules:
    """
    A robot's route as capsules, each padded by the robot's largest radius on it.

    Segment k of the reference is padded by the largest tube radius of the robot while it
    is on it; the start and the goal are discs with the dwell radii (before departure,
    after arrival). A robot's reference point always lies on one of them with at most
    that radius: ``dist(c_i, capsule_k) < S + r_i + R_k`` covers every conflict.
    """

    a: np.ndarray
    b: np.ndarray
    radius: np.ndarray

    @classmethod
    def of(cls, trajectory: TimedTrajectory, radius: TubeRadius) -> 'RouteCapsules':
        """Pad each segment and the two dwell points of a reference."""
        points = trajectory.waypoints
        pads = []
        for k in range(trajectory.segment_count):
            t0, t1 = float(trajectory.times[k]), float(trajectory.times[k + 1])
            inner = [t for t in radius.break_times if t0 < t < t1]
            pads.append(max(radius.at(t) for t in [t0, 0.5 * (t0 + t1), *inner]
                            + [math.nextafter(t1, -math.inf)]))
        a = np.vstack([points[:-1], points[:1], points[-1:]])
        b = np.vstack([points[1:], points[:1], points[-1:]])
        pads += [radius.at(-1.0), radius.at(math.inf)]
        return cls(a, b, np.asarray(pads, dtype=float))

    def distance_margin(self, points: np.ndarray, padding: float) -> np.ndarray:
        """Return min_k (dist(point, capsule_k) - padding - R_k) per point (< 0: inside)."""
        return np.min(_point_segment_distances(points, self.a, self.b) - padding
                      - self.radius[None, :], axis=1)


def zone_holds(trajectory: TimedTrajectory, radius: TubeRadius, other: RouteCapsules,
               safety_distance: float) -> list[Interval]:
    """
    Return the open intervals of time after departure in which a robot is in a zone.

    The robot is in the zone of ``other`` at tau when its reference point lies closer than
    ``safety_distance + radius.at(tau) + R_k`` to some capsule k of the other route
    (:class:`RouteCapsules`). Before departure the robot stands at its start (an interval
    from -inf), after arrival at its goal (to +inf). Exact per piece of constant radius:
    the piece's segment against every capsule (:func:`capsule_intervals`). Touching
    intervals are merged.
    """
    holds: list[Interval] = []
    start, goal = trajectory.waypoints[:1], trajectory.waypoints[-1:]
    if other.distance_margin(start, safety_distance + radius.at(-1.0))[0] < 0.0:
        holds.append((-math.inf, 0.0))
    if other.distance_margin(goal, safety_distance + radius.at(math.inf))[0] < 0.0:
        holds.append((trajectory.duration, math.inf))
    times = sorted(set([float(t) for t in trajectory.times] + list(radius.break_times)))
    for t0, t1 in zip(times[:-1], times[1:]):
        if t1 - t0 <= 0.0:
            continue
        threshold = safety_distance + radius.at(0.5 * (t0 + t1)) + other.radius
        p0, p1 = trajectory.position_at(t0), trajectory.position_at(t1)
        lo, hi = capsule_intervals(p0, p1, other.a, other.b, threshold)
        lo, hi = np.maximum(lo, 0.0), np.minimum(hi, 1.0)
        holds += [(t0 + low * (t1 - t0), t0 + high * (t1 - t0))
                  for low, high in zip(lo, hi) if low < high]
    return interval_union(holds, max_gap=0.0, what='zone holds')


@dataclass(frozen=True)
class ZoneLock:
    """
    The lock of one pair's conflict zone and the times each robot holds it.

    ``holds[robot]``: open intervals of time after that robot's ACTUAL departure in which
    it is in the zone, the end widened by the departure tolerance (the reference may
    start up to the tolerance after the grant), so ``start + hold`` covers every
    admissible departure.
    """

    first: str
    second: str
    holds: dict[str, list[Interval]] = field(default_factory=dict)

    @property
    def label(self) -> str:
        """Return ``first-second``."""
        return f'{self.first}-{self.second}'


def zone_locks(delays: DelaysData, safety_of: SafetyOf,
               radii: Mapping[str, TubeRadius]) -> dict[tuple[str, str], ZoneLock]:
    """Return the lock of every pair that has a zone (both robots in it at some time)."""
    tolerance = float(delays.departure_tolerance)
    capsules = {robot: RouteCapsules.of(delays.trajectories[robot], radii[robot])
                for robot in delays.robots}
    locks: dict[tuple[str, str], ZoneLock] = {}
    for a, b in _pairs(list(delays.robots)):
        safety = float(safety_of(a, b))
        hold_a = zone_holds(delays.trajectories[a], radii[a], capsules[b], safety)
        hold_b = zone_holds(delays.trajectories[b], radii[b], capsules[a], safety)
        if hold_a and hold_b:
            locks[(a, b)] = ZoneLock(a, b, {
                a: interval_union([(lo, hi + tolerance) for lo, hi in hold_a], max_gap=0.0),
                b: interval_union([(lo, hi + tolerance) for lo, hi in hold_b], max_gap=0.0)})
    return locks


def zone_windows(locks: Mapping[tuple[str, str], ZoneLock]) -> WindowsOf:
    """
    Return ``windows_of(other, robot)`` of the zone locks, for the production scheduler.

    Two holds ``s_o + (a, b)`` and ``s_r + (c, d)`` of one lock overlap exactly when
    ``a - d < s_r - s_o < b - c``: that open interval of ``start_robot - start_other`` is
    forbidden (eq. 36 convention).
    """
    def windows_of(other: str, robot: str) -> list[Interval]:
        lock = locks.get((other, robot)) or locks.get((robot, other))
        if lock is None:
            return []
        found = [(a - d, b - c) for a, b in lock.holds[other] for c, d in lock.holds[robot]]
        return interval_union(found, what=f'zone windows {other}->{robot}')
    return windows_of


# ------------------------------------------------------------------------ schedules


@dataclass(frozen=True)
class Schedule:
    """
    The starts one method grants for the same requests, with waits and throughput.

    Attributes
    ----------
    method
        ``'exact'``, ``'hull'``, ``'zones'`` or ``'none'``.
    requests, starts, waits, finishes
        robot -> time, s (``wait = start - request``, ``finish = start + duration``).
    makespan
        last finish minus first request, s.
    throughput_per_hour
        tasks (one per robot) per hour of makespan.
    note
        why a method gave no schedule (then ``starts`` is empty).

    """

    method: str
    requests: dict[str, float]
    starts: dict[str, float]
    waits: dict[str, float]
    finishes: dict[str, float]
    makespan: float
    throughput_per_hour: float
    note: str = ''

    @property
    def total_wait(self) -> float:
        """Return the sum of the waits, s (nan without a schedule)."""
        return float(sum(self.waits.values())) if self.starts else math.nan

    @property
    def max_wait(self) -> float:
        """Return the longest wait, s (nan without a schedule)."""
        return float(max(self.waits.values(), default=0.0)) if self.starts else math.nan


def schedule_of(method: str, requests: Mapping[str, float], starts: Mapping[str, float],
                durations: Mapping[str, float], note: str = '') -> Schedule:
    """Return the :class:`Schedule` of given starts (none: ``note`` says why)."""
    requests = {robot: float(t) for robot, t in requests.items()}
    if not starts:
        return Schedule(method, requests, {}, {}, {}, math.nan, math.nan, note)
    starts = {robot: float(starts[robot]) for robot in requests}
    finishes = {robot: starts[robot] + float(durations[robot]) for robot in requests}
    makespan = max(finishes.values()) - min(requests.values())
    throughput = 3600.0 * len(requests) / makespan if makespan > 0 else math.inf
    return Schedule(method, requests, starts,
                    {robot: starts[robot] - requests[robot] for robot in requests},
                    finishes, makespan, throughput, note)


def schedule_in_request_order(method: str, requests: Mapping[str, float],
                              durations: Mapping[str, float],
                              windows_of: WindowsOf) -> Schedule:
    """
    Grant starts first come first served in request order with the production scheduler.

    Ties of request times go by robot name (as the Monte Carlo does). A request that no
    start can satisfy (an unbounded window) leaves the schedule empty, with the reason.
    """
    granted: dict[str, float] = {}
    for robot in sorted(requests, key=lambda name: (float(requests[name]), name)):
        try:
            decision = earliest_start(float(requests[robot]), granted, robot, windows_of)
        except NoFeasibleStartError as error:
            return schedule_of(method, requests, {}, durations, str(error))
        granted[robot] = float(decision.start_time)
    return schedule_of(method, requests, granted, durations)


def _durations(delays: DelaysData, requests: Mapping[str, float]) -> dict[str, float]:
    for robot in requests:
        if robot not in delays.trajectories:
            raise InputError(f'unknown robot; the delays file lists {list(delays.robots)}',
                             key='requests', robot=robot)
    return {robot: delays.trajectories[robot].duration for robot in requests}


def zone_reservation(delays: DelaysData, requests: Mapping[str, float],
                     safety_of: Optional[SafetyOf] = None, stop_margin: float = 0.0,
                     windows_of: Optional[WindowsOf] = None) -> Schedule:
    """
    Return the conflict-zone reservation baseline's schedule (see the module docstring).

    ``windows_of``: the fleet's :func:`zone_windows`, when computed once for many request
    sets (the zones do not depend on the requests); default: computed here.
    """
    if windows_of is None:
        safety_of = safety_of or uniform_safety(delays)
        windows_of = zone_windows(zone_locks(delays, safety_of, tube_radii(delays, stop_margin)))
    return schedule_in_request_order('zones', requests, _durations(delays, requests),
                                     windows_of)


def hull_schedule(delays: DelaysData, requests: Mapping[str, float]) -> Schedule:
    """Return the exact scheduler's starts with the paper's hull windows (eq. 36)."""
    return schedule_in_request_order('hull', requests, _durations(delays, requests),
                                     windows_for_mode(delays, 'hull'))


def exact_schedule(delays: DelaysData, requests: Mapping[str, float]) -> Schedule:
    """Return the coordinator's schedule: the exact windows (the union, eq. 36 analogue)."""
    return schedule_in_request_order('exact', requests, _durations(delays, requests),
                                     windows_for_mode(delays, 'exact'))


def no_coordination_schedule(delays: DelaysData, requests: Mapping[str, float]) -> Schedule:
    """Return the schedule without coordination: every robot departs at its request."""
    return schedule_of('none', requests, requests, _durations(delays, requests))
