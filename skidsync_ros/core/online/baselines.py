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

**Tasks given at run time** (route mode, ``experiment --routes online``). Each robot drives
a sequence of tasks (:class:`TaskRoute`: its route's filleted, timed reference as the
coordinator has it, :func:`~skidsync_ros.core.online.routes.prepare_route`, and the disc
radius of its level schedule). :func:`sequential_schedule` grants them first come first
served with one method's start rule: a robot asks for its first task at the run's first
request and for each later one ``dwell`` after the control instant at which the one before
ends under *this method's own* grants (nominal: start + duration), so each robot keeps its
task order; a refusal is asked again ``retry_wait`` later, as the experiment's driver does.
The grants that count at a request are every robot's last grant (a robot stands at its
start before departure and at its goal after arrival until its next grant replaces it, as
in the coordinator). The rules: :func:`route_rule` (the coordinator's
:func:`~skidsync_ros.core.online.routes.certify_route`, exact windows or the hull),
:func:`zone_rule` (the locks above, between the asking task's route and each granted one)
and :func:`no_coordination_rule`. :func:`timeline_approaches` gives the exact closest
approach of every pair over the nominal timelines of a schedule.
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
from skidsync_ros.core.online.routes import (certify_route, prepare_route, PreparedRoute,
                                             RobotTube, RouteGrant)
from skidsync_ros.core.online.scheduler import (earliest_start, NoFeasibleStartError,
                                                windows_for_mode, WindowsOf)

__all__ = ('SafetyOf', 'uniform_safety', 'PairApproach', 'padded_minimum', 'nominal_approach',
           'nominal_approaches', 'closed_loop_approaches', 'TubeRadius', 'tube_radii',
           'point_route_distance', 'capsule_intervals', 'segment_capsule_interval',
           'RouteCapsules', 'zone_holds', 'ZoneLock',
           'zone_locks', 'zone_windows', 'Schedule', 'schedule_of', 'schedule_in_request_order',
           'zone_reservation', 'hull_schedule', 'exact_schedule', 'no_coordination_schedule',
           'TaskRoute', 'task_route', 'Counting', 'StartRule', 'no_coordination_rule',
           'zone_rule', 'route_rule', 'TaskGrant', 'TaskSchedule', 'sequential_schedule',
           'task_timelines', 'timeline_approach', 'timeline_approaches', 'timeline_distances')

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
    pieces = [(t0, t1) for t0, t1 in zip(times[:-1], times[1:]) if t1 - t0 > 0.0]
    if not pieces:
        return interval_union(holds, max_gap=0.0, what='zone holds')
    ends = np.array([[trajectory.position_at(t0), trajectory.position_at(t1)]
                     for t0, t1 in pieces])                          # (pieces, 2, 2)
    pads = np.array([safety_distance + radius.at(0.5 * (t0 + t1)) for t0, t1 in pieces])
    near = _near_capsules(ends, pads, other)
    for index in np.flatnonzero(near.any(axis=1)):
        t0, t1 = pieces[index]
        k = np.flatnonzero(near[index])
        lo, hi = capsule_intervals(ends[index, 0], ends[index, 1], other.a[k], other.b[k],
                                   pads[index] + other.radius[k])
        lo, hi = np.maximum(lo, 0.0), np.minimum(hi, 1.0)
        inside = lo < hi
        holds += [(t0 + low * (t1 - t0), t0 + high * (t1 - t0))
                  for low, high in zip(lo[inside], hi[inside])]
    return interval_union(holds, max_gap=0.0, what='zone holds')


def _near_capsules(ends: np.ndarray, pads: np.ndarray, other: RouteCapsules,
                   chunk: int = 256) -> np.ndarray:
    """
    Return (pieces, capsules): True where a piece's box may come within its threshold.

    A piece (segment ``ends[p]``) can be closer than ``pads[p] + R_k`` to capsule k only
    if its bounding box, grown by that threshold, meets the capsule's segment box: the
    test only skips pairs :func:`capsule_intervals` would find empty.
    """
    piece_lo, piece_hi = ends.min(axis=1), ends.max(axis=1)         # (pieces, 2)
    capsule_lo = np.minimum(other.a, other.b)                       # (capsules, 2)
    capsule_hi = np.maximum(other.a, other.b)
    near = np.zeros((len(ends), len(other.a)), dtype=bool)
    for start in range(0, len(ends), chunk):
        rows = slice(start, start + chunk)
        grow = pads[rows, None] + other.radius[None, :]             # (chunk, capsules)
        near[rows] = np.all(
            (piece_lo[rows, None, :] - grow[:, :, None] < capsule_hi[None, :, :])
            & (piece_hi[rows, None, :] + grow[:, :, None] > capsule_lo[None, :, :]), axis=2)
    return near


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


# ------------------------------------------------------------------------ tasks given at run time


@dataclass(frozen=True)
class TaskRoute:
    """
    One task of one robot whose route was given at run time (route mode).

    Attributes
    ----------
    robot, task
        the robot and the task's place in its order (1, 2, ...).
    first_request
        the sim time at which the robot asked for its first task, s (the baselines use it
            for task 1 only: a later task is asked for when the one before ends).
    trajectory
        the filleted, timed reference the coordinator would send (eq. 34).
    radius
        the disc that holds the robot's tube along it (:class:`TubeRadius`).
    prepared
        the route prepared for :func:`~skidsync_ros.core.online.routes.certify_route`
            (None: only the zone and no-coordination rules can schedule it).

    """

    robot: str
    task: int
    first_request: float
    trajectory: TimedTrajectory
    radius: TubeRadius
    prepared: Optional[PreparedRoute] = field(default=None, compare=False, repr=False)


def task_route(robot: str, task: int, first_request: float,
               poses: Sequence[Sequence[float]] | np.ndarray, robot_tube: RobotTube,
               xy_shape: np.ndarray, margin: float, stop_margin: float) -> TaskRoute:
    """
    Return a :class:`TaskRoute`: the route's reference and levels as the coordinator has them.

    ``xy_shape``, ``margin`` are the robot type's tube (the delays file's ``tube.xy_shape``,
    ``tube.margin``), ``stop_margin`` its motion after arrival
    (:func:`~skidsync_ros.core.offline.pipeline.stop_margin`).

    Raises
    ------
    InputError
        a route the coordinator refuses (:func:`~skidsync_ros.core.online.routes.
            route_reference`), a bad stop margin.

    """
    if not (math.isfinite(stop_margin) and stop_margin >= 0.0):
        raise InputError(f'expected a stop margin >= 0 m, got {stop_margin}', key='stop_margin',
                         robot=robot)
    prepared = prepare_route(robot, poses, robot_tube)
    shape = np.asarray(xy_shape, dtype=float)
    semi = float(np.linalg.eigvalsh(0.5 * (shape + shape.T)).max())
    radius = TubeRadius(np.asarray(prepared.levels, dtype=float), semi, float(margin),
                        float(stop_margin), prepared.trajectory.duration)
    return TaskRoute(robot, int(task), float(first_request), prepared.trajectory, radius,
                     prepared)


#: The grants that count when a task asks: robot -> (its last granted task, its start).
Counting = Mapping[str, tuple[TaskRoute, float]]
#: ``rule(task, request_time, counting)`` -> the start a method grants (or raises
#: :class:`~skidsync_ros.core.online.scheduler.NoFeasibleStartError`).
StartRule = Callable[[TaskRoute, float, Counting], float]


def no_coordination_rule() -> StartRule:
    """Return the rule without coordination: every task departs at its request."""
    return lambda task, request_time, counting: float(request_time)


def zone_rule(safety_of: SafetyOf, departure_tolerance: float) -> StartRule:
    """
    Return the conflict-zone reservation rule for tasks given at run time.

    The zones of the asking task and of every robot's last grant are those of
    :func:`zone_locks` (the task's route against the granted route, padded by both tubes),
    computed at the request; the earliest start at which the task holds every lock when
    it is in the zone, first come first served (:func:`zone_windows`, the production
    scheduler). A granted robot stands at its start before departure and at its goal after
    arrival until its next grant replaces the last one, as in the coordinator.
    """
    tolerance = float(departure_tolerance)
    capsules: dict[int, RouteCapsules] = {}
    #: (granted task, asking task) -> their widened holds, or None without a zone: they
    #: depend on the two routes only, not on the starts (a refusal asks again).
    holds: dict[tuple[int, int], Optional[tuple[list[Interval], list[Interval]]]] = {}

    def capsules_of(task: TaskRoute) -> RouteCapsules:
        key = id(task)
        if key not in capsules:
            capsules[key] = RouteCapsules.of(task.trajectory, task.radius)
        return capsules[key]

    def widened(holds: list[Interval]) -> list[Interval]:
        return interval_union([(lo, hi + tolerance) for lo, hi in holds], max_gap=0.0)

    def rule(task: TaskRoute, request_time: float, counting: Counting) -> float:
        locks: dict[tuple[str, str], ZoneLock] = {}
        granted: dict[str, float] = {}
        for other, (granted_task, start) in sorted(counting.items()):
            if other == task.robot:
                continue
            granted[other] = float(start)
            key = (id(granted_task), id(task))
            if key not in holds:
                safety = float(safety_of(other, task.robot))
                hold_other = zone_holds(granted_task.trajectory, granted_task.radius,
                                        capsules_of(task), safety)
                hold_task = zone_holds(task.trajectory, task.radius,
                                       capsules_of(granted_task), safety)
                holds[key] = ((widened(hold_other), widened(hold_task))
                              if hold_other and hold_task else None)
            if holds[key] is not None:
                locks[(other, task.robot)] = ZoneLock(other, task.robot, {
                    other: holds[key][0], task.robot: holds[key][1]})
        decision = earliest_start(float(request_time), granted, task.robot,
                                  zone_windows(locks))
        return float(decision.start_time)
    return rule


def route_rule(mode: str, departure_tolerance: float) -> StartRule:
    """
    Return the coordinator's rule in route mode: ``'exact'`` windows or the ``'hull'``.

    :func:`~skidsync_ros.core.online.routes.certify_route` of the task's route against
    every robot's last grant (the grants that count), in ``mode``: the exact rule replays
    the coordinator, the hull is the paper's one interval per pair (eq. 36).

    Raises
    ------
    InputError
        an unknown mode (when a task is scheduled), a task without its prepared route.

    """
    def rule(task: TaskRoute, request_time: float, counting: Counting) -> float:
        if task.prepared is None:
            raise InputError('expected the prepared route of the task (task_route)',
                             key='prepared', robot=task.robot)
        grants = []
        for other, (granted_task, start) in sorted(counting.items()):
            if other == task.robot:
                continue
            prepared = granted_task.prepared
            grant = RouteGrant(other, prepared.pieces, float(start),
                               prepared.robot_tube.gamma, prepared.route_digest)
            grant.__dict__['prepared_pieces'] = prepared.prepared_pieces   # prepared once
            grants.append(grant)
        certified = certify_route(task.robot, task.prepared.poses, task.prepared.robot_tube,
                                  float(request_time), grants, departure_tolerance, mode,
                                  route=task.prepared)
        return float(certified.start_time)
    return rule


@dataclass(frozen=True)
class TaskGrant:
    """One task as a method schedules it: asked, refused, granted, ended (nominal), s."""

    robot: str
    task: int
    first_request: float
    start: float
    finish: float
    refusals: int = 0

    @property
    def wait(self) -> float:
        """Return the task's wait: its start minus its first request, s."""
        return self.start - self.first_request


@dataclass(frozen=True)
class TaskSchedule:
    """
    The tasks of a fleet as one method schedules them (:func:`sequential_schedule`).

    ``grants`` in the order they were granted; ``note`` says why some task has no grant
    (then :attr:`complete` is False).
    """

    method: str
    grants: tuple[TaskGrant, ...]
    tasks: int
    note: str = ''

    @property
    def complete(self) -> bool:
        """Return True when every task was granted."""
        return len(self.grants) == self.tasks

    @property
    def makespan(self) -> float:
        """Return the last nominal end minus the first request, s (nan without grants)."""
        if not self.grants:
            return math.nan
        return (max(g.finish for g in self.grants)
                - min(g.first_request for g in self.grants))

    @property
    def throughput_per_hour(self) -> float:
        """Return the tasks granted per hour of makespan (nan without grants)."""
        span = self.makespan
        return 3600.0 * len(self.grants) / span if span > 0 else math.nan

    @property
    def waits(self) -> list[float]:
        """Return every task's wait (start - its first request), s, in grant order."""
        return [g.wait for g in self.grants]

    @property
    def wait_mean(self) -> float:
        """Return the mean wait, s (nan without grants)."""
        return float(np.mean(self.waits)) if self.grants else math.nan

    @property
    def wait_max(self) -> float:
        """Return the longest wait, s (nan without grants)."""
        return float(max(self.waits)) if self.grants else math.nan

    @property
    def refusals(self) -> int:
        """Return how many requests were refused and asked again."""
        return sum(g.refusals for g in self.grants)


def _on_grid(t: float, period: float) -> float:
    """Return the first control instant at or after ``t`` (to 1 ns)."""
    return math.ceil(round(t / period, 6)) * period


def sequential_schedule(method: str, tasks: Sequence[TaskRoute], rule: StartRule,
                        dwell: float, period: float, retry_wait: float, limit: float,
                        robots: Optional[Sequence[str]] = None) -> TaskSchedule:
    """
    Schedule every robot's tasks in its order with one method, first come first served.

    A robot asks for its first task at that task's ``first_request`` and for each later
    one ``dwell`` after the control instant at which the one before ends under this
    method's own grants (its nominal end: start + duration), as the experiment's driver
    asks. Requests are handled in time order, ties in fleet order (``robots``, default the
    order of first appearance in ``tasks``). A refusal
    (:class:`~skidsync_ros.core.online.scheduler.NoFeasibleStartError`) is asked again
    ``retry_wait`` later, as the driver does; a request after ``limit`` is not made (the
    note says which tasks are left). The grants that count at a request are every
    robot's last grant.

    A refusal comes from an unbounded window (``(lo, inf)``, a granted robot that waits
    or is parked on the route): it stands until a grant changes the grants that count,
    and a later request only forbids more. So a refused robot's asks before the next
    grant are not made but counted as refusals (the next one made is the first of its
    retry times after that grant, in the order of time and fleet); when every robot left
    is refused, none can be granted again (the note says so).

    Raises
    ------
    InputError
        tasks of one robot not numbered 1, 2, ... in order; a non-positive period, dwell
            below 0 or retry wait of 0 or less.

    """
    if not (period > 0.0 and dwell >= 0.0 and retry_wait > 0.0):
        raise InputError(f'expected period > 0, dwell >= 0 and retry_wait > 0, got {period}, '
                         f'{dwell}, {retry_wait}', key='period')
    order = list(robots) if robots is not None else list(dict.fromkeys(t.robot for t in tasks))
    queues: dict[str, list[TaskRoute]] = {robot: [] for robot in order}
    for task in tasks:
        if task.robot not in queues:
            raise InputError(f'a task of a robot not in the fleet {order}', robot=task.robot,
                             key='tasks')
        queues[task.robot].append(task)
    for robot, queue in queues.items():
        queue.sort(key=lambda t: t.task)
        if [t.task for t in queue] != list(range(1, len(queue) + 1)):
            raise InputError(f'expected the tasks 1..{len(queue)} in order, got '
                             f'{[t.task for t in queue]}', robot=robot, key='tasks')
    asks = {robot: (queue[0].first_request, queue[0].first_request, 0)
            for robot, queue in queues.items() if queue}     # (request, first, refusals)
    counting: dict[str, tuple[TaskRoute, float]] = {}
    grants: list[TaskGrant] = []
    blocked: set[str] = set()     # refused since the last grant: refused until the next
    while asks:
        ready = [r for r in asks if r not in blocked]
        if not ready:
            break                 # every robot left is refused and no grant can change it
        robot = min(ready, key=lambda r: (asks[r][0], order.index(r)))
        request, first, refused = asks[robot]
        if request > limit:
            break
        task = queues[robot][0]
        try:
            start = rule(task, request, counting)
        except NoFeasibleStartError:
            asks[robot] = (request + retry_wait, first, refused + 1)
            blocked.add(robot)
            continue
        finish = start + task.trajectory.duration
        grants.append(TaskGrant(robot, task.task, first, start, finish, refused))
        counting[robot] = (task, start)
        queues[robot].pop(0)
        if queues[robot]:
            following = _on_grid(finish, period) + dwell
            asks[robot] = (following, following, 0)
        else:
            del asks[robot]
        for other in sorted(blocked):
            # Its asks until this grant would all be refused again (the grants that count
            # are the same and a later request only forbids more): skip to the first ask
            # made after it, counting the skipped ones as refusals.
            ask, first_other, refused_other = asks[other]
            skipped = 0
            while (ask, order.index(other)) < (request, order.index(robot)):
                ask, skipped = ask + retry_wait, skipped + 1
            asks[other] = (ask, first_other, refused_other + skipped)
        blocked.clear()
    left = [f'{robot}#{queue[0].task}' for robot, queue in queues.items() if queue]
    stuck = [f'{robot}#{queues[robot][0].task}' for robot in order if robot in blocked]
    note = ''
    if stuck:
        note = (f'{len(stuck)} tasks refused for good (every robot left refused, no grant '
                f'to change it; first: {", ".join(stuck[:4])})')
    elif left:
        note = (f'no grant by the sim-time limit {limit:g} s for {len(left)} tasks (first: '
                f'{", ".join(left[:4])})')
    return TaskSchedule(method, tuple(grants), len(tasks), note)


def task_timelines(schedule: TaskSchedule, tasks: Sequence[TaskRoute]
                   ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """
    Return each robot's nominal timeline under a schedule: (times, positions).

    The breakpoints of its granted tasks' references, each shifted by its start, in task
    order: the position is piecewise linear in time, the robot stands still between two
    tasks and before the first (at its start) and after the last (at its goal).
    """
    by_task = {(t.robot, t.task): t for t in tasks}
    pieces: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for grant in sorted(schedule.grants, key=lambda g: (g.robot, g.task)):
        trajectory = by_task[(grant.robot, grant.task)].trajectory
        pieces.setdefault(grant.robot, []).append(
            (grant.start + np.asarray(trajectory.times, dtype=float),
             np.asarray(trajectory.waypoints, dtype=float)))
    return {robot: (np.concatenate([t for t, _ in parts]), np.vstack([p for _, p in parts]))
            for robot, parts in pieces.items()}


def _timeline_positions(timeline: tuple[np.ndarray, np.ndarray], times: np.ndarray
                        ) -> np.ndarray:
    at, xy = timeline
    return np.column_stack([np.interp(times, at, xy[:, 0]), np.interp(times, at, xy[:, 1])])


def timeline_approach(first: str, second: str,
                      timelines: Mapping[str, tuple[np.ndarray, np.ndarray]],
                      safety_distance: float) -> PairApproach:
    """
    Return the exact closest approach of two nominal timelines (:func:`task_timelines`).

    Between two consecutive breakpoints of either timeline both positions are affine in
    time, so is their difference: each piece's minimum is closed-form (vectorised over the
    pieces); the first smallest is returned.
    """
    times = np.union1d(timelines[first][0], timelines[second][0])
    p = _timeline_positions(timelines[first], times)
    q = _timeline_positions(timelines[second], times)
    d0, d1 = (p - q)[:-1], (p - q)[1:]
    if len(times) < 2:
        gap = float(np.linalg.norm(p[0] - q[0]))
        return PairApproach(first, second, gap, float(times[0]), tuple(map(float, p[0])),
                            tuple(map(float, q[0])), float(safety_distance))
    delta = d1 - d0
    square = np.einsum('ij,ij->i', delta, delta)
    s = np.where(square > 0.0, -np.einsum('ij,ij->i', d0, delta)
                 / np.where(square > 0.0, square, 1.0), 0.0)
    s = np.clip(s, 0.0, 1.0)
    gaps = np.linalg.norm(d0 + s[:, None] * delta, axis=1)
    k = int(np.argmin(gaps))
    t = float(times[k] + s[k] * (times[k + 1] - times[k]))
    at = np.array([t])
    a, b = _timeline_positions(timelines[first], at)[0], _timeline_positions(
        timelines[second], at)[0]
    return PairApproach(first, second, float(gaps[k]), t, (float(a[0]), float(a[1])),
                        (float(b[0]), float(b[1])), float(safety_distance))


def timeline_approaches(timelines: Mapping[str, tuple[np.ndarray, np.ndarray]],
                        safety_of: SafetyOf,
                        robots: Optional[Sequence[str]] = None) -> list[PairApproach]:
    """Return every pair's exact closest approach on the nominal timelines."""
    robots = [r for r in (robots if robots is not None else timelines) if r in timelines]
    return [timeline_approach(a, b, timelines, safety_of(a, b)) for a, b in _pairs(robots)]


def timeline_distances(timelines: Mapping[str, tuple[np.ndarray, np.ndarray]],
                       pairs: Sequence[tuple[str, str]], period: float
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Return (times, (n, pairs) distances) of the timelines sampled every ``period``."""
    end = max((float(t[-1]) for t, _ in timelines.values()), default=0.0)
    times = np.arange(0.0, end + period, period)
    xy = {robot: _timeline_positions(line, times) for robot, line in timelines.items()}
    distances = np.column_stack([np.linalg.norm(xy[a] - xy[b], axis=1) for a, b in pairs]) \
        if pairs else np.empty((len(times), 0))
    return times, distances
