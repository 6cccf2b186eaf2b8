"""
Route mode of the coordinator: a robot's route certified against the grants that count.

In the offline mode every route is fixed in the scenario and the windows of every pair are
computed before the fleet starts (paper Sect. III.A). In route mode the coordinator knows
only each robot type's tube; a robot sends its route with its request and the coordinator

1. quantises the route's poses to :data:`ROUTE_RESOLUTION_M` and names it by
   :func:`route_digest` (the poses it certifies are the quantised ones, so two routes with
   one digest are certified identically);
2. fillets its corners, times it at vD (eq. 34, paper-notes 3) and bounds its tube level
   with the offline phase's own functions
   (:func:`skidsync_ros.core.offline.pipeline.prepare_references`, which refuses a corner
   naming the waypoint and the admissible angle, and a level above the cap), then cuts it
   into tube pieces (:func:`skidsync_ros.core.offline.pipeline.robot_pieces`, eqs. 21,
   24-25);
3. computes the exact windows (:func:`skidsync_ros.core.offline.windows.pair_windows`,
   eqs. 22-36 with the SOCPs of paper-notes 3) against every grant that still counts, and
   only those, widened by the departure tolerance
   (:func:`skidsync_ros.core.offline.pipeline.widen_windows`). Every grant keeps its
   pieces prepared for the solvers (:attr:`RouteGrant.prepared_pieces`), the route's are
   prepared once per request, and a grant whose swept box is farther than the safety
   distance from the route's is skipped before any piece pair
   (:func:`skidsync_ros.core.offline.windows.fleet.prepared_pair_windows`): the windows
   are the same as :func:`~skidsync_ros.core.offline.windows.pair_windows` gives. A
   grant whose window alone forbids every later start refuses the route at once, with
   the scheduler's own error;
4. takes the earliest start at or after the request with the scheduler's exact rule
   (:func:`skidsync_ros.core.online.scheduler.earliest_start`, eqs. 37-41).

Departures from the printed paper, beyond those of the offline phase:

* The paper's fleet shares one footprint and its safety distance is 2 gamma (eq. 33). A
  mixed fleet keeps each pair apart by ``gamma_i + gamma_j``: the footprints' enclosing
  circles of radii gamma_i and gamma_j are disjoint exactly when their centres are that far
  apart. Every grant therefore carries its robot's gamma (and its tube pieces, which come
  from its own robot type's tube).
* The windows of a pair are computed when the later robot asks, against the tube pieces
  the earlier one was granted with, instead of for all pairs before the fleet starts; the
  numbers are the same as the offline phase's for the same two routes (test_routes.py).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
import functools
import hashlib
import math
import struct
from typing import Callable, Mapping, Optional, Sequence

import numpy as np

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.common.intervals import interval_hull, interval_union
from skidsync_ros.core.common.trajectory import TimedTrajectory, TubePiece
from skidsync_ros.core.io.delays import DelaysData, Interval
from skidsync_ros.core.io.scenario import (COORDINATE_LIMIT_M, RobotPlan, Scenario,
                                           valid_robot_name)
from skidsync_ros.core.offline.pipeline import (intersample_margin, prepare_references,
                                                robot_pieces, stop_margin, widen_windows)
from skidsync_ros.core.offline.tube import noise_input_bound, scenario_model, Tube
from skidsync_ros.core.offline.windows import pair_windows
from skidsync_ros.core.offline.windows.fleet import prepared_pair_windows
from skidsync_ros.core.offline.windows.pieces import RobotPieces
from skidsync_ros.core.online.scheduler import (earliest_start, MODES, SchedulerError,
                                                StartDecision)

#: Resolution of a route's poses, metres: they are rounded to the nearest multiple of it
#: (ties to even) before the digest is taken and before the route is certified.
ROUTE_RESOLUTION_M = 1.0e-4
#: Integer steps per metre of :data:`ROUTE_RESOLUTION_M` (rounded poses are ``n / scale``,
#: so a pose given with at most four decimals is certified bit for bit as given).
ROUTE_SCALE = 10_000
#: First bytes of the digest's canonical encoding; bump the version when it changes.
DIGEST_PREFIX = b'skidsync_ros route v1\n'
#: Name of the route's pose list in messages (``nav_msgs/Path.poses``), for errors.
POSES_KEY = 'poses'


@dataclass(frozen=True)
class RobotTube:
    """
    One robot type in route mode: the scenario sections its tube depends on, and the tube.

    Attributes
    ----------
    scenario
        a scenario of the type: its geometry (gamma, eq. 33), nominal speed, control loop,
            limits, initial-error box and tube options; its environment and robots are not
            used.
    tube
        the type's synthesised tube (:func:`skidsync_ros.core.offline.tube.synthesize_tube`,
            a cached one, or :func:`tube_from_delays`).

    """

    scenario: Scenario
    tube: Tube

    @property
    def gamma(self) -> float:
        """Radius of the footprint's enclosing circle (eq. 33), metres."""
        return float(self.scenario.gamma)


@dataclass(frozen=True)
class RouteGrant:
    """
    A grant that still counts: the robot, its certified route's tube pieces, its start.

    Attributes
    ----------
    robot
        the granted robot.
    pieces
        the tube pieces of its certified route (:attr:`CertifiedRoute.pieces`).
    start
        its granted start, seconds on the coordinator's clock.
    gamma
        its footprint radius (eq. 33), metres: a pair's safety distance is the sum.
    route_digest
        the digest of its certified route (:func:`route_digest`), for the record.

    A grant's pieces are prepared for the window solvers once
    (:attr:`prepared_pieces`), not on every request that counts it; the pieces must not
    be changed in place.

    """

    robot: str
    pieces: tuple[TubePiece, ...]
    start: float
    gamma: float
    route_digest: str = ''

    @functools.cached_property
    def prepared_pieces(self) -> RobotPieces:
        """
        Return the pieces prepared for the solvers (validated, factors, boxes), once.

        :meth:`CertifiedRoute.grant` hands over the ones its certification prepared and
        :func:`route_grant` prepares them when it rebuilds a grant; a grant built
        directly prepares them on first use.
        """
        return RobotPieces(self.pieces)


@dataclass(frozen=True)
class CertifiedRoute:
    """
    The answer of :func:`certify_route`.

    Attributes
    ----------
    robot
        the robot that asked.
    route_digest
        SHA-256 of the quantised poses (:func:`route_digest`).
    pose_count
        number of poses of the route as given.
    request_time
        the request time, seconds.
    start_time
        the earliest safe start at or after it (eqs. 37-41, exact rule).
    decision
        the scheduler's decision (start, binding window).
    windows
        per other robot g, the forbidden open intervals of ``start_robot - start_g`` the
            scheduler used: exact windows widened by the departure tolerance (in hull
            mode, their hull).
    exact_windows
        the same before widening, as :func:`pair_windows` returns them.
    poses
        (n, 2) the quantised poses that were certified, metres.
    trajectory
        the filleted, timed reference (eq. 34).
    levels
        its tube-level schedule, rows ``(t, c)``.
    pieces
        its tube pieces, dwell at the start and at the goal included.
    gamma
        the robot's footprint radius, metres.
    prepared_pieces
        the pieces prepared for the solvers (None from the slow path), handed to the
            grant.

    """

    robot: str
    route_digest: str
    pose_count: int
    request_time: float
    start_time: float
    decision: StartDecision
    windows: dict[str, list[Interval]]
    exact_windows: dict[str, list[Interval]]
    poses: np.ndarray
    trajectory: TimedTrajectory
    levels: np.ndarray
    pieces: tuple[TubePiece, ...]
    gamma: float
    prepared_pieces: Optional[RobotPieces] = field(default=None, compare=False, repr=False)

    def grant(self) -> RouteGrant:
        """Return the grant this certificate gives, its pieces already prepared."""
        grant = RouteGrant(self.robot, self.pieces, self.start_time, self.gamma,
                           self.route_digest)
        if self.prepared_pieces is not None:
            # Seeds the cached property (functools.cached_property keeps its value in
            # the instance's __dict__ under its name), so the grant never prepares again.
            grant.__dict__['prepared_pieces'] = self.prepared_pieces
        return grant


def quantised_route(robot: str, poses: Sequence[Sequence[float]] | np.ndarray) -> np.ndarray:
    """
    Return the route's (x, y) poses rounded to :data:`ROUTE_RESOLUTION_M`, shape (n, 2).

    Raises
    ------
    InputError
        fewer than two poses, a pose that is not a finite (x, y) within
            ``COORDINATE_LIMIT_M``, or two consecutive poses equal after rounding (a
            segment shorter than the resolution); named by the pose's index.

    """
    steps = _route_steps(robot, poses)
    return steps.astype(float) / ROUTE_SCALE


def route_digest(robot: str, poses: Sequence[Sequence[float]] | np.ndarray) -> str:
    """
    SHA-256 (hex) of a route: its poses rounded to :data:`ROUTE_RESOLUTION_M`.

    The canonical encoding is :data:`DIGEST_PREFIX` followed by every pose as two signed
    64-bit big-endian integers, ``round(x / resolution)`` and ``round(y / resolution)``.
    Noise far below the resolution leaves the digest unchanged (unless a coordinate sits
    on a rounding boundary); a pose moved by more than the resolution changes it. The
    robot's name is not part of it (it only names the robot in errors).
    """
    steps = _route_steps(robot, poses)
    digest = hashlib.sha256(DIGEST_PREFIX)
    for x, y in steps:
        digest.update(struct.pack('>qq', int(x), int(y)))
    return digest.hexdigest()


def _route_steps(robot: str, poses: Sequence[Sequence[float]] | np.ndarray) -> np.ndarray:
    """Validate a route and return its poses in integer resolution steps, (n, 2) int64."""
    try:
        table = np.asarray(poses, dtype=float)
    except (TypeError, ValueError):
        raise InputError('expected a list of (x, y) poses in metres', key=POSES_KEY,
                         robot=robot) from None
    if table.ndim != 2 or table.shape[1] != 2:
        raise InputError(f'expected a list of (x, y) poses, got an array of shape '
                         f'{table.shape}', key=POSES_KEY, robot=robot)
    if table.shape[0] < 2:
        raise InputError(f'expected at least 2 poses (one segment), got {table.shape[0]}',
                         key=POSES_KEY, robot=robot)
    for index, (x, y) in enumerate(table):
        if not (math.isfinite(x) and math.isfinite(y)
                and abs(x) <= COORDINATE_LIMIT_M and abs(y) <= COORDINATE_LIMIT_M):
            raise InputError(f'expected finite coordinates within +-{COORDINATE_LIMIT_M:g} m, '
                             f'got ({x!r}, {y!r})', key=POSES_KEY, robot=robot,
                             waypoint=index)
    steps = np.rint(table * ROUTE_SCALE).astype(np.int64)
    for index in range(1, len(steps)):
        if np.array_equal(steps[index], steps[index - 1]):
            raise InputError(f'pose {index} repeats pose {index - 1} (to '
                             f'{ROUTE_RESOLUTION_M:g} m): expected consecutive poses to '
                             'differ', key=POSES_KEY, robot=robot, waypoint=index)
    return steps


def tube_from_delays(data: DelaysData, scenario: Scenario) -> Tube:
    """
    Return the tube stored in a delays file, for the robot type described by ``scenario``.

    The delays file keeps K, P, lambda and the level cap; the uncertain model comes from
    the scenario's sections (:func:`skidsync_ros.core.offline.tube.scenario_model`), with
    the odometry-noise command bound recomputed from K
    (:func:`skidsync_ros.core.offline.tube.noise_input_bound`; the synthesis may have
    assumed a slightly larger one, which nothing in route certification reads).

    Raises
    ------
    InputError
        the file's loop, robot or tube does not belong to the scenario (sampling time,
            delay steps, nominal speed, track gauge, gamma, margin or the xy shadow of P).

    """
    control = scenario.control
    checks = (('sampling_time', data.sampling_time, control.sampling_time),
              ('delay_steps', data.delay_steps, control.delay_steps),
              ('nominal_speed', data.nominal_speed, scenario.nominal_speed),
              ('track_gauge', data.track_gauge, scenario.geometry.track_gauge),
              ('gamma', data.gamma, scenario.gamma),
              ('tube.margin', data.tube.margin, intersample_margin(scenario)))
    for key, stored, expected in checks:
        if not math.isclose(float(stored), float(expected), rel_tol=1e-9, abs_tol=1e-12):
            raise InputError(f'the delays file has {stored!r}, its scenario {expected!r}: '
                             'expected the tube of this robot type', key=key)
    noise = noise_input_bound(data.tube.gain, control.noise_xy, control.noise_theta)
    tube = Tube(model=scenario_model(scenario, noise), gain=np.asarray(data.tube.gain),
                shape_matrix=np.asarray(data.tube.shape_matrix),
                contraction=float(data.tube.contraction),
                level_max=float(data.tube.corner_level_max),
                objective=float(np.trace(data.tube.xy_shape)))
    if not np.allclose(tube.xy_shape, data.tube.xy_shape, rtol=1e-9, atol=1e-15):
        raise InputError('the xy shape is not the xy shadow of P: expected a consistent '
                         'tube section', key='tube.xy')
    return tube


def route_reference(robot: str, poses: Sequence[Sequence[float]] | np.ndarray,
                    robot_tube: RobotTube
                    ) -> tuple[np.ndarray, TimedTrajectory, np.ndarray, list[TubePiece]]:
    """
    Quantised poses, filleted timed reference, level schedule and tube pieces of a route.

    The offline phase's functions do the work on a one-robot scenario of the robot type
    (:func:`~skidsync_ros.core.offline.pipeline.prepare_references` fillets every corner
    and times the reference at vD, :func:`~skidsync_ros.core.offline.pipeline.robot_pieces`
    cuts it), so a route in route mode gets exactly the pieces the same waypoints get in a
    scenario.

    Raises
    ------
    InputError
        a robot name that is no ROS name token, a bad pose (:func:`quantised_route`), a
            corner that cannot be filleted (naming the waypoint, the turn and the
            admissible turn), or a tube level above ``tube.corner_level_max``; key
            ``poses``, the robot and the waypoint index.

    """
    if not valid_robot_name(robot):
        raise InputError(f'expected a ROS name token as the robot name, got {robot!r}',
                         key='robot')
    quantised = quantised_route(robot, poses)
    scenario = dataclasses.replace(robot_tube.scenario, robots=(RobotPlan(robot, quantised),))
    try:
        trajectories, levels = prepare_references(scenario, robot_tube.tube)
    except InputError as error:
        raise InputError(error.detail, key=POSES_KEY, robot=robot,
                         waypoint=error.waypoint) from None
    trajectory, profile = trajectories[robot], levels[robot]
    pieces = robot_pieces(trajectory, robot_tube.tube, profile,
                          intersample_margin(robot_tube.scenario),
                          stop_margin(robot_tube.scenario))
    return quantised, trajectory, profile, pieces


@dataclass(frozen=True)
class PreparedRoute:
    """
    A route's reference prepared before its request (:func:`prepare_route`).

    The work of :func:`route_reference` and the prepared pieces depend only on the route
    and its robot's type, not on the grants, so a coordinator may do it when the route
    arrives; :func:`certify_route` then only computes the windows. It is used only for
    the same robot, the same route digest and the same robot type (object identity).
    """

    robot: str
    route_digest: str
    robot_tube: RobotTube
    poses: np.ndarray
    trajectory: TimedTrajectory
    levels: np.ndarray
    pieces: tuple[TubePiece, ...]
    prepared_pieces: RobotPieces

    def serves(self, robot: str, digest: str, robot_tube: RobotTube) -> bool:
        """Return True when this preparation is the one of ``robot``'s route ``digest``."""
        return (self.robot == robot and self.route_digest == digest
                and self.robot_tube is robot_tube)


def prepare_route(robot: str, poses: Sequence[Sequence[float]] | np.ndarray,
                  robot_tube: RobotTube) -> PreparedRoute:
    """
    Prepare a route for :func:`certify_route`: its reference, levels and pieces.

    Raises
    ------
    InputError
        as :func:`route_reference` (a bad pose, a corner that cannot be filleted, a level
            above the cap).

    """
    quantised, trajectory, levels, pieces = route_reference(robot, poses, robot_tube)
    return PreparedRoute(robot, route_digest(robot, poses), robot_tube, quantised, trajectory,
                         levels, tuple(pieces), RobotPieces(pieces))


def route_grant(robot: str, poses: Sequence[Sequence[float]] | np.ndarray,
                robot_tube: RobotTube, start: float) -> RouteGrant:
    """
    Return the grant of a route granted earlier, rebuilt from its poses and its start.

    A grant's tube pieces follow from its route and its robot type alone
    (:func:`route_reference` is deterministic), so a durable record of a grant needs only
    the poses, the robot type and the start: after a restart the pieces are rebuilt and
    no window is computed again. The same :class:`InputError` as :func:`route_reference`.
    """
    _, _, _, pieces = route_reference(robot, poses, robot_tube)
    grant = RouteGrant(robot, tuple(pieces), float(start), robot_tube.gamma,
                       route_digest(robot, poses))
    grant.prepared_pieces  # prepared now, once, not on the first request that counts it
    return grant


def _check_grants(robot: str, grants: Sequence[RouteGrant]) -> list[RouteGrant]:
    """Return the grants of the other robots, refusing duplicates and bad numbers."""
    seen: set[str] = set()
    others = []
    for grant in grants:
        if grant.robot in seen:
            raise InputError('two counting grants of one robot: expected at most one each',
                             robot=grant.robot)
        seen.add(grant.robot)
        if not (math.isfinite(grant.gamma) and grant.gamma > 0.0):
            raise InputError(f'expected a positive, finite gamma, got {grant.gamma!r}',
                             key='gamma', robot=grant.robot)
        if not math.isfinite(grant.start):
            raise InputError(f'expected a finite start, got {grant.start!r}', key='start',
                             robot=grant.robot)
        if not grant.pieces:
            raise InputError('expected the tube pieces of the granted route, got none',
                             key='pieces', robot=grant.robot)
        if grant.robot != robot:
            others.append(grant)
    return sorted(others, key=lambda grant: grant.robot)


def _scheduled_windows(robot: str, other: str, exact: list[Interval], tolerance: float,
                       mode: str) -> list[Interval]:
    """Return the windows the scheduler uses: widened by the tolerance, hull in hull mode."""
    intervals = widen_windows({(other, robot): exact}, tolerance)[(other, robot)]
    if mode == 'hull':
        hull = interval_hull(intervals)
        intervals = [hull] if hull is not None else []
    return intervals


def _windows_of(robot: str, windows: Mapping[str, list[Interval]]
                ) -> Callable[[str, str], list[Interval]]:
    """Return the scheduler's ``windows_of`` for the windows of ``robot`` against others."""
    def windows_of(first: str, second: str) -> list[Interval]:
        return list(windows[first]) if second == robot else []
    return windows_of


def _forbids_every_later_start(windows: list[Interval], start: float,
                               request_time: float) -> bool:
    """
    Return True if one window forbids every start after the request by itself.

    That is a window ``(lo, +inf)`` with ``start + lo < request_time``: the scheduler
    (:func:`~skidsync_ros.core.online.scheduler.earliest_start_lp`) refuses on the first
    such window, in the order of the robots, before it solves anything.
    """
    return any(hi == math.inf and start + lo < request_time
               for lo, hi in interval_union(windows))


def _refuse_early(request_time: float, robot: str, others: Sequence[RouteGrant],
                  windows: Mapping[str, list[Interval]]) -> None:
    """
    Raise the scheduler's refusal from the grants whose windows are known so far.

    Called when the last of them forbids every later start by itself
    (:func:`_forbids_every_later_start`). The grants are taken in the scheduler's order
    (sorted by robot), so the first such window among them is the first among all the
    grants, and the scheduler refuses on it before it looks at the windows of the rest:
    the error is the one the call with every grant raises, without computing the rest.
    The scheduler runs on these grants itself (nothing is decided here); if it does not
    refuse (or fails), this returns and the caller computes the remaining windows.
    """
    granted = {grant.robot: float(grant.start) for grant in others if grant.robot in windows}
    try:
        earliest_start(request_time, granted, robot, _windows_of(robot, windows))
    except SchedulerError:
        return


def certify_route(robot: str, poses: Sequence[Sequence[float]] | np.ndarray,
                  robot_tube: RobotTube, request_time: float,
                  grants: Sequence[RouteGrant], departure_tolerance: float,
                  mode: str = 'exact', prepared: bool = True,
                  route: Optional[PreparedRoute] = None) -> CertifiedRoute:
    """
    Certify a robot's route against the grants that count and give its earliest start.

    Parameters
    ----------
    robot
        the robot that asks.
    poses
        its route, (x, y) poses in the map frame (a ``nav_msgs/Path``'s positions).
    robot_tube
        its robot type and tube.
    request_time
        ``t_req`` of eq. 39, seconds on the coordinator's clock.
    grants
        the grants that still count (and only those); a grant of ``robot`` itself is
            ignored, as :func:`~skidsync_ros.core.online.scheduler.earliest_start` does.
    departure_tolerance
        how late after its grant a robot may depart, seconds: every window is widened
            by it on both sides (:func:`~skidsync_ros.core.offline.pipeline.widen_windows`).
    mode
        ``'exact'``: the union of windows; ``'hull'``: the paper's single interval per
            pair (eq. 36).
    prepared
        True (the default): the grants' prepared pieces, the route's prepared once, and
            the swept-box skip
            (:func:`~skidsync_ros.core.offline.windows.fleet.prepared_pair_windows`).
            False: the slow path, kept for the benchmark's
            ``--baseline`` and the tests that compare both:
            :func:`~skidsync_ros.core.offline.windows.pair_windows` on the raw pieces,
            which prepares both robots' pieces again for every grant and box-tests every
            piece pair. The fast path also refuses a route as soon as one grant's window
            forbids every later start (:func:`_refuse_early`), with the error the slow
            path raises after computing every window. The answers are the same
            (``test_routes.py``).
    route
        the route prepared when it arrived (:func:`prepare_route`); used only with
            ``prepared`` and when it is this robot's route (same digest, same robot
            type), else the reference is computed here. The answer is the same.

    Returns
    -------
        The certificate: the route's digest and pose count, the earliest safe start at or
        after the request, the windows per other robot, and the route's pieces.

    Raises
    ------
    InputError
        a bad route (:func:`route_reference`), grant, tolerance or mode.
    NoFeasibleStartError
        no start at or after the request is outside every window (an unbounded window:
            the route passes where a granted robot waits, at its start or goal).

    """
    if mode not in MODES:
        raise InputError(f'expected a window mode in {MODES}, got {mode!r}', key='mode')
    tolerance = float(departure_tolerance)
    if not (math.isfinite(tolerance) and tolerance >= 0.0):
        raise InputError(f'expected a finite departure tolerance >= 0 s, got '
                         f'{departure_tolerance!r}', key='departure_tolerance')
    request_time = float(request_time)
    if not math.isfinite(request_time):
        raise InputError(f'expected a finite request time, got {request_time!r}',
                         robot=robot)
    others = _check_grants(robot, grants)
    digest = route_digest(robot, poses)
    if prepared and route is not None and route.serves(robot, digest, robot_tube):
        quantised, trajectory, levels = route.poses, route.trajectory, route.levels
        pieces = list(route.pieces)
        route_prepared: Optional[RobotPieces] = route.prepared_pieces
    else:
        quantised, trajectory, levels, pieces = route_reference(robot, poses, robot_tube)
        route_prepared = RobotPieces(pieces) if prepared else None
    gamma = robot_tube.gamma
    exact: dict[str, list[Interval]] = {}
    windows: dict[str, list[Interval]] = {}
    for grant in others:    # sorted by robot, the scheduler's order
        if route_prepared is not None:
            exact[grant.robot] = prepared_pair_windows(grant.prepared_pieces, route_prepared,
                                                       grant.gamma + gamma, method='exact')
        else:
            exact[grant.robot] = pair_windows(grant.pieces, pieces, grant.gamma + gamma,
                                              method='exact')
        windows[grant.robot] = _scheduled_windows(robot, grant.robot, exact[grant.robot],
                                                  tolerance, mode)
        if prepared and _forbids_every_later_start(windows[grant.robot], grant.start,
                                                   request_time):
            _refuse_early(request_time, robot, others, windows)
    granted: Mapping[str, float] = {grant.robot: float(grant.start) for grant in others}
    decision = earliest_start(request_time, granted, robot, _windows_of(robot, windows))
    return CertifiedRoute(robot=robot, route_digest=digest, pose_count=len(quantised),
                          request_time=request_time, start_time=decision.start_time,
                          decision=decision, windows=windows, exact_windows=exact,
                          poses=quantised, trajectory=trajectory, levels=levels,
                          pieces=tuple(pieces), gamma=gamma,
                          prepared_pieces=route_prepared)
