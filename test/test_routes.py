"""
Route mode's pure core (:mod:`skidsync_ros.core.online.routes`), without ROS.

* The shipped scenario's routes, certified at request time against grants, give the
  windows and starts of the offline phase (``config/paper_delays.yaml``) bit for bit.
* Brute force on a small mixed pair: on a fine grid of start offsets, the nominal tube
  centres are simulated and the tube sets' separation is computed from their support
  functions; every offset outside the returned windows keeps them more than
  ``gamma_i + gamma_j`` apart, and the earliest start is the first safe grid offset.
* Adversarial: differential evolution and local searches over the departure offset
  (within the departure tolerance) and time look for the closest approach at the granted
  start.
* Refusals name the waypoint and the admissible angle; the digest is stable below its
  resolution and changes for a moved pose.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Sequence

import numpy as np
import pytest
from scipy.optimize import differential_evolution, minimize, minimize_scalar

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.common.trajectory import TubePiece
from skidsync_ros.core.io.delays import DelaysData, load_delays
from skidsync_ros.core.io.scenario import load_scenario
from skidsync_ros.core.offline.windows import candidate_piece_pairs, pair_windows
from skidsync_ros.core.common.intervals import interval_union
from skidsync_ros.core.offline.windows import fleet
from skidsync_ros.core.offline.windows.exact import exact_window, windows_solver
from skidsync_ros.core.offline.windows.fleet import prepared_pair_windows
from skidsync_ros.core.offline.windows.outer import outer_window
from skidsync_ros.core.offline.windows.pieces import RobotPieces
from skidsync_ros.core.offline.windows.pruning import candidate_pairs, swept_boxes_apart
from skidsync_ros.core.offline.windows.unions import MERGE_TOLERANCE
from skidsync_ros.core.online import routes
from skidsync_ros.core.online.grants import RouteCertifier
from skidsync_ros.core.online.routes import (certify_route, CertifiedRoute, prepare_route,
                                             quantised_route, ROUTE_RESOLUTION_M, route_digest,
                                             route_grant, route_reference, RobotTube,
                                             RouteGrant, tube_from_delays)
from skidsync_ros.core.online.scheduler import (earliest_start, NoFeasibleStartError,
                                                windows_for_mode)

pytestmark = pytest.mark.pure

ROOT = Path(__file__).resolve().parents[1]
PAPER_SCENARIO = ROOT / 'config' / 'paper_scenario.yaml'
PAPER_DELAYS = ROOT / 'config' / 'paper_delays.yaml'

#: Directions of the support-function grid, before the local refinement.
DIRECTIONS = 256
#: Step of the brute-force grids of start offsets and of time, seconds.
GRID_STEP = 0.05
#: Accuracy of a window's end as a distance, metres. At the end of a window the two tube
#: sets touch (the windows are open, their ends admissible), and the end is an SOCP
#: solution, accurate to Clarabel's tolerance: the search below finds the sets 7e-11 m
#: closer than the safety distance at the binding window's end.
EDGE_ACCURACY_M = 1e-7

# The small mixed case: robot 'a' of the paper's type crosses the route of robot 'b', a
# larger robot (0.7 x 0.9 m footprint) with the same tracks, hence the same tube (the
# footprint enters only gamma).
ROUTE_A = [[1.0, 5.0], [6.0, 5.0], [11.0, 6.0]]
ROUTE_B = [[6.0, 1.0], [6.5, 8.0], [9.0, 10.0]]
# A third route, of the larger type, crossing ROUTE_B's first segment north of ROUTE_A.
ROUTE_C = [[2.0, 8.5], [12.0, 8.0]]


@pytest.fixture(scope='module')
def shipped() -> tuple[DelaysData, RobotTube, dict[str, np.ndarray]]:
    """Return the shipped delays file, the paper's robot type with its tube, the routes."""
    data = load_delays(PAPER_DELAYS)
    scenario = load_scenario(PAPER_SCENARIO)
    assert data.scenario_digest == scenario.digest, 'regenerate config/paper_delays.yaml'
    routes = {plan.name: plan.waypoints for plan in scenario.robots}
    return data, RobotTube(scenario, tube_from_delays(data, scenario)), routes


@pytest.fixture(scope='module')
def mixed(shipped: tuple[DelaysData, RobotTube, dict[str, np.ndarray]]
          ) -> tuple[RobotTube, RobotTube]:
    """Return the paper's robot type and a larger one with the same tracks (same tube)."""
    _, paper, _ = shipped
    geometry = dataclasses.replace(paper.scenario.geometry, footprint_width=0.7,
                                   footprint_length=0.9)
    large = RobotTube(dataclasses.replace(paper.scenario, geometry=geometry), paper.tube)
    assert large.gamma > paper.gamma
    return paper, large


# --------------------------------------------------------------------------- the offline phase

def test_certified_routes_match_the_offline_phase(
        shipped: tuple[DelaysData, RobotTube, dict[str, np.ndarray]]) -> None:
    """Robot 2 against robot 1's grant, then robot 3 against both: the delays file's numbers."""
    data, paper, routes = shipped
    tolerance = data.departure_tolerance
    first = certify_route('robot1', routes['robot1'], paper, 40.0, [], tolerance)
    assert first.start_time == 40.0 and first.windows == {}
    # The references are the delays file's, so the pieces are the offline phase's.
    assert first.trajectory.as_flat() == data.trajectories['robot1'].as_flat()
    np.testing.assert_array_equal(first.levels, data.tube_levels['robot1'])
    # Offset -30 s lies inside robot1 -> robot2's window: robot 2 waits for its right end.
    second = certify_route('robot2', routes['robot2'], paper, 10.0, [first.grant()],
                           tolerance)
    assert second.windows == {'robot1': data.pair_windows('robot1', 'robot2')}
    offline = earliest_start(10.0, {'robot1': 40.0}, 'robot2', windows_for_mode(data, 'exact'))
    assert offline.start_time > 10.0
    assert second.start_time == offline.start_time
    assert second.decision.binding == offline.binding
    grants = [first.grant(), second.grant()]
    for request in (0.0, 30.0, 45.0, 70.0):
        third = certify_route('robot3', routes['robot3'], paper, request, grants, tolerance)
        assert third.windows == {other: data.pair_windows(other, 'robot3')
                                 for other in ('robot1', 'robot2')}
        offline = earliest_start(request, {'robot1': 40.0, 'robot2': second.start_time},
                                 'robot3', windows_for_mode(data, 'exact'))
        assert third.start_time == offline.start_time
        hull = certify_route('robot3', routes['robot3'], paper, request, grants, tolerance,
                             mode='hull')
        offline_hull = earliest_start(request, {'robot1': 40.0, 'robot2': second.start_time},
                                      'robot3', windows_for_mode(data, 'hull'))
        assert hull.start_time == offline_hull.start_time
    assert third.route_digest == route_digest('robot3', routes['robot3'])
    assert third.pose_count == len(routes['robot3'])


def test_only_the_counting_grants_constrain(
        shipped: tuple[DelaysData, RobotTube, dict[str, np.ndarray]]) -> None:
    """Without robot 1's grant robot 2 departs at its request; its own grant is ignored."""
    data, paper, routes = shipped
    first = certify_route('robot1', routes['robot1'], paper, 40.0, [], 1.0)
    alone = certify_route('robot2', routes['robot2'], paper, 10.0, [], 1.0)
    assert alone.start_time == 10.0 and alone.windows == {}
    own = dataclasses.replace(alone.grant(), start=12.0)
    again = certify_route('robot2', routes['robot2'], paper, 10.0, [first.grant(), own], 1.0)
    assert set(again.windows) == {'robot1'} and again.start_time > 10.0


# --------------------------------------------------------------------------- brute force

def support(shape: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Support function ``sqrt(d' W d)`` of the ellipse ``{L u : ||u|| <= 1}``, W = L L'."""
    return np.sqrt(np.einsum('ki,ij,kj->k', directions, shape, directions))


def separation(piece_i: TubePiece, piece_j: TubePiece, centres_i: np.ndarray,
               centres_j: np.ndarray, refine_near: float = math.inf) -> np.ndarray:
    """
    Distances between two tube sets (ellipse plus margin ball each); negative if they meet.

    For disjoint convex sets the distance is the largest gap of their support functions
    over unit directions d, ``d . (c_j - c_i) - h_i(d) - h_j(d)``, minus both margins
    (rows of ``centres_i`` and ``centres_j`` are paired). The direction grid gives a lower
    bound; where it is within 2 mm of ``refine_near`` a bounded scalar search around the
    best direction refines it.
    """
    gaps = np.atleast_2d(np.asarray(centres_j, dtype=float)
                         - np.asarray(centres_i, dtype=float))
    angles = np.linspace(-math.pi, math.pi, DIRECTIONS, endpoint=False)
    directions = np.column_stack([np.cos(angles), np.sin(angles)])
    heights = support(piece_i.shape, directions) + support(piece_j.shape, directions)
    values = gaps @ directions.T - heights[None, :]
    best = values.max(axis=1)
    margins = piece_i.margin + piece_j.margin
    width = 2.0 * math.pi / DIRECTIONS
    for row in np.nonzero(np.abs(best - margins - refine_near) <= 2e-3
                          if math.isfinite(refine_near) else np.ones(len(best), bool))[0]:
        gap = gaps[row]

        def negative(theta: float) -> float:
            direction = np.array([[math.cos(theta), math.sin(theta)]])
            return -float(direction[0] @ gap - support(piece_i.shape, direction)[0]
                          - support(piece_j.shape, direction)[0])

        centre = float(angles[int(np.argmax(values[row]))])
        found = minimize_scalar(negative, bounds=(centre - width, centre + width),
                                method='bounded', options={'xatol': 1e-12})
        best[row] = max(best[row], -float(found.fun))
    return best - margins


def pieces_at(pieces: Sequence[TubePiece], t: float) -> list[TubePiece]:
    """Return the pieces whose closed time range contains t (two at a piece boundary)."""
    return [piece for piece in pieces if piece.t_start <= t <= piece.t_end]


def tube_separation(pieces_i: Sequence[TubePiece], pieces_j: Sequence[TubePiece],
                    t_i: float, t_j: float) -> float:
    """Separation of two robots' tube sets at their times after departure."""
    return min(float(separation(a, b, a.centre_at(t_i), b.centre_at(t_j))[0])
               for a in pieces_at(pieces_i, t_i) for b in pieces_at(pieces_j, t_j))


def grid_separation(pieces_i: Sequence[TubePiece], pieces_j: Sequence[TubePiece],
                    safety: float, reach: float, step: float) -> dict[int, float]:
    """
    Smallest separation for each grid offset ``k step`` of ``start_j - start_i``.

    Both robots' times after departure are sampled on one grid of ``step`` seconds
    covering ``[-reach, duration + reach]``; a sample pair ``(a, b)`` has the offset
    ``(a - b) step``. The separation is computed by :func:`separation` only where the
    cheap lower bound (centre distance minus both circumradii and margins) does not
    already clear the safety distance by a millimetre; elsewhere the bound is recorded.
    """
    duration = max(p.t_start for p in list(pieces_i) + list(pieces_j)
                   if math.isfinite(p.t_start))
    times = np.arange(-reach, duration + reach + step / 2.0, step)
    smallest = np.full(2 * len(times) + 1, math.inf)
    shift = len(times)
    for a in pieces_i:
        rows = np.nonzero((times >= a.t_start) & (times <= a.t_end))[0]
        if rows.size == 0:
            continue
        centres_a = np.array([a.centre_at(t) for t in times[rows]])
        radius_a = math.sqrt(float(np.linalg.eigvalsh(a.shape).max())) + a.margin
        for b in pieces_j:
            columns = np.nonzero((times >= b.t_start) & (times <= b.t_end))[0]
            if columns.size == 0:
                continue
            centres_b = np.array([b.centre_at(t) for t in times[columns]])
            radius_b = math.sqrt(float(np.linalg.eigvalsh(b.shape).max())) + b.margin
            distance = np.linalg.norm(centres_a[:, None, :] - centres_b[None, :, :], axis=2)
            values = (distance - radius_a - radius_b).ravel()
            offsets = (rows[:, None] - columns[None, :]).ravel()
            near = np.nonzero(values <= safety + 1e-3)[0]
            if near.size:
                r, c = np.divmod(near, len(columns))
                values[near] = separation(a, b, centres_a[r], centres_b[c], safety)
            np.minimum.at(smallest, offsets + shift, values)
    return {k - shift: float(v) for k, v in enumerate(smallest) if math.isfinite(v)}


def inside(windows: Sequence[tuple[float, float]], offset: float) -> bool:
    """Return True if the offset lies in one of the open windows."""
    return any(lo < offset < hi for lo, hi in windows)


def mixed_pair(mixed: tuple[RobotTube, RobotTube], request: float,
               tolerance: float) -> tuple[CertifiedRoute, CertifiedRoute]:
    """Robot 'a' granted at 0, robot 'b' (the larger type) certified at ``request``."""
    paper, large = mixed
    first = certify_route('a', ROUTE_A, paper, 0.0, [], tolerance)
    second = certify_route('b', ROUTE_B, large, request, [first.grant()], tolerance)
    return first, second


def test_brute_force_offsets_outside_the_windows_are_safe(
        mixed: tuple[RobotTube, RobotTube]) -> None:
    """Every grid offset outside the windows clears gamma_a + gamma_b; the start is the first."""
    first, second = mixed_pair(mixed, 5.0, 0.0)
    safety = first.gamma + second.gamma
    windows = second.windows['a']
    assert windows and second.start_time > 5.0
    reach = first.trajectory.duration + second.trajectory.duration + 5.0
    smallest = grid_separation(first.pieces, second.pieces, safety, reach, GRID_STEP)
    checked = conflicts = 0
    for k, value in sorted(smallest.items()):
        offset = k * GRID_STEP
        if abs(offset) > reach - 5.0:
            continue    # the time grid does not cover both motions at this offset
        if inside(windows, offset):
            conflicts += value <= safety
            continue
        checked += 1
        assert value > safety, f'offset {offset:.3f} s is outside {windows} but the sets ' \
            f'are {value:.6f} m apart, below {safety:.6f} m'
    assert checked > 500 and conflicts > 100
    # Every grid offset in a window deeper than one grid step conflicts: the windows are
    # not wider than the conflicts (the time grid resolves them).
    for lo, hi in windows:
        for k in range(math.ceil((lo + GRID_STEP) / GRID_STEP),
                       math.floor((hi - GRID_STEP) / GRID_STEP) + 1):
            assert smallest[k] <= safety, f'offset {k * GRID_STEP:.3f} s in {(lo, hi)}'
    safe = [k * GRID_STEP for k, value in sorted(smallest.items())
            if k * GRID_STEP >= 5.0 and value > safety]
    assert abs(safe[0] - second.start_time) <= GRID_STEP


def closest_approach(first: CertifiedRoute, second: CertifiedRoute, start: float,
                     tolerance: float, seed: int) -> tuple[float, float, float]:
    """
    Search the closest approach of the tube sets for departures within the tolerance.

    Robot 'a' departs at 0, robot 'b' at ``start``; each may depart up to ``tolerance``
    late, so the actual offset lies in ``[start - tolerance, start + tolerance]``.
    Differential evolution over (offset, time of a), then a local search from the best
    points of a coarse grid; returns (separation, offset, time).
    """
    horizon = first.trajectory.duration + second.trajectory.duration + start + tolerance

    def objective(x: np.ndarray) -> float:
        offset, t_a = float(x[0]), float(x[1])
        return tube_separation(first.pieces, second.pieces, t_a, t_a - offset)

    bounds = [(start - tolerance, start + tolerance), (-1.0, horizon + 1.0)]
    result = differential_evolution(objective, bounds, seed=seed, tol=1e-12, maxiter=200,
                                    popsize=20, polish=True)
    best = (float(result.fun), float(result.x[0]), float(result.x[1]))
    grid = [(objective(np.array([offset, t])), offset, t)
            for offset in np.linspace(*bounds[0], 9) for t in np.arange(0.0, horizon, 0.5)]
    for _, offset, t in sorted(grid)[:8]:
        local = minimize(objective, np.array([offset, t]), method='Nelder-Mead',
                         bounds=bounds, options={'xatol': 1e-10, 'fatol': 1e-12,
                                                 'maxiter': 4000})
        if local.fun < best[0]:
            best = (float(local.fun), float(local.x[0]), float(local.x[1]))
    return best


@pytest.mark.parametrize('tolerance', [0.0, 0.5])
def test_adversarial_closest_approach_at_the_granted_start(
        mixed: tuple[RobotTube, RobotTube], tolerance: float) -> None:
    """No departure within the tolerance of the granted start comes below gamma_a + gamma_b."""
    first, second = mixed_pair(mixed, 5.0, tolerance)
    safety = first.gamma + second.gamma
    assert second.start_time > 5.0     # it waits: the start is a window's edge
    distance, offset, t = closest_approach(first, second, second.start_time, tolerance,
                                           seed=11)
    assert distance >= safety - EDGE_ACCURACY_M, \
        f'offset {offset:.6f} s, time {t:.6f} s: {distance:.12f} m < {safety:.12f} m'
    # The search reaches the contact: the binding window's end is where the sets touch.
    assert distance <= safety + 1e-3
    # The search is able to find a violation: one tolerance earlier, the sets meet.
    early, _, _ = closest_approach(first, second, second.start_time - 2.0 * tolerance - 0.3,
                                   tolerance, seed=11)
    assert early < safety


def test_two_grants_chain_and_the_start_clears_both(
        mixed: tuple[RobotTube, RobotTube]) -> None:
    """Two windows that overlap in absolute time push the start past both; search each pair."""
    paper, large = mixed
    tolerance = 0.5
    first = certify_route('a', ROUTE_A, paper, 0.0, [], tolerance)
    crossing = certify_route('c', ROUTE_C, large, 30.0, [first.grant()], tolerance)
    assert crossing.start_time == 30.0 and crossing.windows == {'a': []}
    grants = [first.grant(), crossing.grant()]
    second = certify_route('b', ROUTE_B, paper, 0.0, grants, tolerance)
    (lo_a, hi_a), = second.windows['a']
    (lo_c, hi_c), = second.windows['c']
    # a's window ends inside c's (absolute times): the start is c's right end.
    assert lo_c + 30.0 < hi_a < hi_c + 30.0
    # (The scheduler rounds an absolute end outwards by ulps, so that the offset clears hi.)
    assert second.start_time == pytest.approx(hi_c + 30.0, abs=1e-12)
    assert second.start_time - 30.0 >= hi_c and second.decision.binding.robot == 'c'
    for granted, start in ((first, 0.0), (crossing, 30.0)):
        distance, offset, t = closest_approach(granted, second, second.start_time - start,
                                               tolerance, seed=3)
        safety = granted.gamma + second.gamma
        assert distance >= safety - EDGE_ACCURACY_M, \
            f'{granted.robot}: offset {offset:.6f} s, time {t:.6f} s: {distance:.12f} m'
    assert distance <= safety + 1e-3    # c binds: its sets touch at the start


def test_a_larger_robot_waits_longer(mixed: tuple[RobotTube, RobotTube]) -> None:
    """The pair's safety distance is gamma_a + gamma_b: a larger 'b' has a wider window."""
    paper, large = mixed
    first = certify_route('a', ROUTE_A, paper, 0.0, [], 0.0)
    as_paper = certify_route('b', ROUTE_B, paper, 5.0, [first.grant()], 0.0)
    as_large = certify_route('b', ROUTE_B, large, 5.0, [first.grant()], 0.0)
    (lo_paper, hi_paper), = as_paper.windows['a']
    (lo_large, hi_large), = as_large.windows['a']
    assert lo_large < lo_paper and hi_paper < hi_large
    assert as_paper.start_time < as_large.start_time
    # The grant carries its own gamma: a large 'a' widens the window of a paper-type 'b'.
    large_grant = dataclasses.replace(first.grant(), gamma=large.gamma)
    against_large = certify_route('b', ROUTE_B, paper, 5.0, [large_grant], 0.0)
    assert against_large.windows == as_large.windows


def test_a_route_through_a_waiting_robot_has_no_start(
        shipped: tuple[DelaysData, RobotTube, dict[str, np.ndarray]]) -> None:
    """A route across a granted robot's goal is refused once that robot may have arrived."""
    _, paper, _ = shipped
    first = certify_route('a', ROUTE_A, paper, 0.0, [], 0.0)
    through_goal = [[11.0, 2.0], [11.0, 10.0]]
    early = certify_route('b', through_goal, paper, -100.0, [first.grant()], 0.0)
    assert early.start_time == -100.0
    with pytest.raises(NoFeasibleStartError):
        certify_route('b', through_goal, paper, 100.0, [first.grant()], 0.0)


# --------------------------------------------------------------------------- refusals, digest

def test_a_too_sharp_corner_is_refused_naming_the_waypoint(
        shipped: tuple[DelaysData, RobotTube, dict[str, np.ndarray]]) -> None:
    """A corner whose arc does not fit, and a near U-turn: waypoint and admissible angle."""
    _, paper, _ = shipped

    def bend(degrees: float) -> list[list[float]]:
        """Turn by ``degrees`` 10 m after the start, 1 m before a collinear waypoint."""
        turn = math.radians(degrees)
        return [[0.0, 0.0], [10.0, 0.0], [10.0 + math.cos(turn), math.sin(turn)],
                [10.0 + 11.0 * math.cos(turn), 11.0 * math.sin(turn)]]

    with pytest.raises(InputError) as caught:
        certify_route('robot9', bend(90.0), paper, 0.0, [], 1.0)
    assert caught.value.waypoint == 1 and caught.value.robot == 'robot9'
    message = str(caught.value)
    assert "key 'poses', robot 'robot9', waypoint 1" in message
    assert 'turn of 90.0 deg' in message and 'admissible turn here: 54.5 deg' in message
    with pytest.raises(InputError, match='turn of 54.6 deg cannot be absorbed'):
        certify_route('robot9', bend(54.6), paper, 0.0, [], 1.0)
    # The admissible turn's arc fits; the level cap is a separate check (the arc ends where
    # the reference stops turning, a transient the cap of 3 does not admit here).
    with pytest.raises(InputError) as caught:
        certify_route('robot9', bend(54.5), paper, 0.0, [], 1.0)
    assert caught.value.waypoint is None and 'tube.corner_level_max = 3' in str(caught.value)
    assert certify_route('robot9', bend(20.0), paper, 0.0, [], 1.0).pose_count == 4
    u_turn = [[0.0, 0.0], [6.0, 0.0], [12.0, 0.0], [6.0, 0.3]]
    with pytest.raises(InputError) as caught:
        certify_route('robot9', u_turn, paper, 0.0, [], 1.0)
    assert caught.value.waypoint == 2 and 'expected at most 170 deg' in str(caught.value)


@pytest.mark.parametrize('poses, waypoint, expected', [
    ([[0.0, 0.0]], None, 'at least 2 poses'),
    ([[0.0, 0.0], [1.0, math.nan]], 1, 'finite coordinates'),
    ([[0.0, 0.0], [3.0, 0.0], [3.0 + 2e-5, 0.0]], 2, 'repeats pose 1'),
    ([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], None, 'shape (2, 3)'),
    ([[0.0, 0.0], [1.0, 2e7]], 1, 'within +-1e+07 m'),
])
def test_a_bad_route_is_refused_precisely(
        shipped: tuple[DelaysData, RobotTube, dict[str, np.ndarray]],
        poses: list[list[float]], waypoint: int | None, expected: str) -> None:
    """One line naming the robot, the poses and the pose."""
    _, paper, _ = shipped
    with pytest.raises(InputError) as caught:
        certify_route('robot9', poses, paper, 0.0, [], 1.0)
    assert caught.value.waypoint == waypoint and expected in str(caught.value)
    assert '\n' not in str(caught.value)


def test_bad_grants_and_parameters_are_refused(
        shipped: tuple[DelaysData, RobotTube, dict[str, np.ndarray]]) -> None:
    """Duplicate grants, a bad gamma, a bad tolerance or mode: one precise line each."""
    _, paper, routes = shipped
    grant = certify_route('robot1', routes['robot1'], paper, 0.0, [], 1.0).grant()
    cases = [([grant, grant], 1.0, 'exact', 'two counting grants'),
             ([dataclasses.replace(grant, gamma=0.0)], 1.0, 'exact', 'positive, finite gamma'),
             ([grant], -1.0, 'exact', 'departure tolerance'),
             ([grant], 1.0, 'paper', 'window mode')]
    for grants, tolerance, mode, expected in cases:
        with pytest.raises(InputError, match=expected):
            certify_route('robot2', routes['robot2'], paper, 0.0, grants, tolerance, mode)
    with pytest.raises(InputError, match='ROS name token'):
        certify_route('robot/2', routes['robot2'], paper, 0.0, [], 1.0)


def test_a_tube_of_another_robot_type_is_refused(
        shipped: tuple[DelaysData, RobotTube, dict[str, np.ndarray]]) -> None:
    """tube_from_delays refuses a delays file whose loop or robot differ from the type's."""
    data, paper, _ = shipped
    faster = dataclasses.replace(paper.scenario, nominal_speed=0.3)
    with pytest.raises(InputError, match="key 'nominal_speed'"):
        tube_from_delays(data, faster)
    larger = dataclasses.replace(paper.scenario, geometry=dataclasses.replace(
        paper.scenario.geometry, footprint_width=0.7))
    with pytest.raises(InputError, match="key 'gamma'"):
        tube_from_delays(data, larger)


def test_the_digest_is_stable_below_its_resolution() -> None:
    """Float noise far below 0.1 mm keeps the digest; a pose moved by 1 mm changes it."""
    rng = np.random.default_rng(5)
    route = rng.uniform(0.0, 40.0, (15, 2))
    digest = route_digest('r', route)
    assert len(digest) == 64
    for _ in range(20):
        noisy = route + rng.uniform(-1e-9, 1e-9, route.shape)
        assert route_digest('r', noisy) == digest
        assert route_digest('r', noisy.tolist()) == digest
    for index in (0, 7, 14):
        moved = route.copy()
        moved[index, 1] += 1e-3
        assert route_digest('r', moved) != digest
    assert route_digest('r', route[::-1]) != digest
    assert route_digest('r', route[:-1]) != digest
    # The certified poses are the rounded ones: a decimal route is certified as given.
    np.testing.assert_array_equal(quantised_route('r', [[10.0, 6.5], [6.0, 0.4]]),
                                  [[10.0, 6.5], [6.0, 0.4]])
    assert np.abs(quantised_route('r', route) - route).max() <= ROUTE_RESOLUTION_M / 2.0


def test_a_grant_names_its_route(
        shipped: tuple[DelaysData, RobotTube, dict[str, np.ndarray]]) -> None:
    """The grant carries the certified route's digest, pieces and gamma."""
    _, paper, routes = shipped
    certified = certify_route('robot1', routes['robot1'], paper, 3.0, [], 1.0)
    grant = certified.grant()
    assert isinstance(grant, RouteGrant)
    assert grant.route_digest == certified.route_digest
    assert grant.pieces == certified.pieces and grant.start == 3.0
    assert grant.gamma == paper.gamma
    rebuilt = route_grant('robot1', routes['robot1'], paper, 3.0)
    assert rebuilt.route_digest == grant.route_digest and rebuilt.start == grant.start
    assert len(rebuilt.pieces) == len(grant.pieces)
    for mine, theirs in zip(rebuilt.pieces, grant.pieces):
        np.testing.assert_array_equal(mine.shape, theirs.shape)
        np.testing.assert_array_equal(mine.start, theirs.start)
        assert (mine.t_start, mine.t_end, mine.margin) == (theirs.t_start, theirs.t_end,
                                                           theirs.margin)


# --------------------------------------------------------------------------- fast paths

def random_route(rng: np.random.Generator, robot_tube: RobotTube, centre: Sequence[float],
                 segments: int) -> np.ndarray:
    """
    Draw a seeded random route across a disc of radius 6 m around ``centre``.

    It starts on the disc's rim heading for the centre (+-20 deg), then turns by up to
    30 deg per corner (2-3.5 m segments), so routes of one disc cross inside it, away
    from each other's start and goal; redrawn until the tube absorbs every corner.
    """
    for _ in range(200):
        bearing = rng.uniform(-math.pi, math.pi)
        points = [np.asarray(centre) + 6.0 * np.array([math.cos(bearing), math.sin(bearing)])]
        heading = bearing + math.pi + rng.uniform(-math.radians(20.0), math.radians(20.0))
        for _ in range(segments):
            points.append(points[-1] + rng.uniform(2.0, 3.5) * np.array(
                [math.cos(heading), math.sin(heading)]))
            heading += rng.uniform(-math.radians(30.0), math.radians(30.0))
        route = np.round(np.asarray(points), 3)
        try:
            route_grant('draw', route, robot_tube, 0.0)
        except InputError:
            continue
        return route
    raise AssertionError('no admissible random route in 200 draws')


def answer(robot: str, route: np.ndarray, robot_tube: RobotTube, request: float,
           grants: Sequence[RouteGrant], prepared: bool
           ) -> tuple[object, ...]:
    """Return what a certification decides: start, binding, windows; or the refusal."""
    try:
        found = certify_route(robot, route, robot_tube, request, grants, 0.5,
                              prepared=prepared)
    except NoFeasibleStartError as error:
        return ('refused', str(error))
    return (found.start_time, found.decision.binding, found.windows, found.exact_windows,
            found.route_digest)


@pytest.mark.parametrize('seed', [3, 11])
def test_fast_paths_give_the_slow_paths_answers(mixed: tuple[RobotTube, RobotTube],
                                                seed: int,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """Prepared pieces, the swept-box skip and the early refusal change no bit."""
    early: list[str] = []
    refuse_early = routes._refuse_early

    def counted(request_time: float, robot: str, *args: object) -> None:
        early.append(robot)
        refuse_early(request_time, robot, *args)    # type: ignore[arg-type]

    monkeypatch.setattr(routes, '_refuse_early', counted)
    rng = np.random.default_rng(seed)
    grants: list[RouteGrant] = []
    skipped = conflicting = refusals = waited = 0
    for index in range(7):
        robot_tube = mixed[index % 2]
        # Two discs 30 m apart: a grant of the other disc is skipped whole.
        centre = (10.0, 10.0) if index % 3 else (40.0, 10.0)
        route = random_route(rng, robot_tube, centre, int(rng.integers(3, 6)))
        robot = f'r{index}'
        request = float(rng.uniform(0.0, 4.0))
        fast = answer(robot, route, robot_tube, request, grants, prepared=True)
        slow = answer(robot, route, robot_tube, request, grants, prepared=False)
        assert fast == slow
        refusals += fast[0] == 'refused'
        _, _, _, pieces = route_reference(robot, route, robot_tube)
        for grant in grants:
            distance = grant.gamma + robot_tube.gamma
            apart = swept_boxes_apart(grant.prepared_pieces, RobotPieces(pieces), distance)
            skipped += apart
            if apart:   # the claim behind the skip: no piece pair survives the box test
                assert candidate_piece_pairs(grant.pieces, pieces, distance) == []
            conflicting += bool(pair_windows(grant.pieces, pieces, distance))
        if fast[0] == 'refused':
            grants.append(route_grant(robot, route, robot_tube, request))
            continue
        certified = certify_route(robot, route, robot_tube, request, grants, 0.5)
        grant = certified.grant()
        assert grant.prepared_pieces is certified.prepared_pieces
        grants.append(grant)
        waited += certified.start_time > request
    # The fleet exercised both branches: some grants skipped whole, some windows found.
    assert skipped > 0 and conflicting > 0 and waited > 0, (skipped, conflicting, waited)
    assert 0 < refusals < 7 and early, (refusals, early)


def test_the_direct_socp_path_gives_cvxpy_answers(mixed: tuple[RobotTube, RobotTube]
                                                  ) -> None:
    """Certifications with the SOCPs through cvxpy (the reference) equal the default's."""
    rng = np.random.default_rng(23)
    grants: list[RouteGrant] = []
    found = 0
    for index in range(6):
        robot_tube = mixed[index % 2]
        route = random_route(rng, robot_tube, (10.0, 10.0), int(rng.integers(3, 6)))
        robot = f'r{index}'
        request = float(rng.uniform(0.0, 4.0))
        direct = answer(robot, route, robot_tube, request, grants, prepared=True)
        with windows_solver('cvxpy'):
            reference = answer(robot, route, robot_tube, request, grants, prepared=True)
        assert direct == reference
        if direct[0] != 'refused':
            found += any(direct[3].values())
            start = direct[0]
        else:
            start = request
        assert isinstance(start, float)
        grants.append(route_grant(robot, route, robot_tube, start))
    assert found > 0


def test_a_route_prepared_on_arrival_gives_the_same_answers(
        mixed: tuple[RobotTube, RobotTube], monkeypatch: pytest.MonkeyPatch) -> None:
    """prepare_route then certify_route: same bits, no reference computed at the request."""
    paper, large = mixed
    rng = np.random.default_rng(31)
    grants: list[RouteGrant] = []
    for index in range(5):
        robot_tube = (paper, large)[index % 2]
        route = random_route(rng, robot_tube, (10.0, 10.0), int(rng.integers(3, 6)))
        robot, request = f'r{index}', float(rng.uniform(0.0, 4.0))
        ready = prepare_route(robot, route, robot_tube)
        calls: list[str] = []

        def counted(*args: object, **kwargs: object) -> object:
            calls.append('route_reference')
            return route_reference(*args, **kwargs)    # type: ignore[arg-type]

        monkeypatch.setattr(routes, 'route_reference', counted)
        try:
            with_prepared = certify_route(robot, route, robot_tube, request, grants, 0.5,
                                          route=ready)
        except NoFeasibleStartError as error:
            with_prepared = str(error)
        assert calls == []                                 # nothing of the route redone
        monkeypatch.setattr(routes, 'route_reference', route_reference)
        assert answer(robot, route, robot_tube, request, grants, prepared=True) == (
            ('refused', with_prepared) if isinstance(with_prepared, str) else
            (with_prepared.start_time, with_prepared.decision.binding, with_prepared.windows,
             with_prepared.exact_windows, with_prepared.route_digest))
        start = request if isinstance(with_prepared, str) else with_prepared.start_time
        grants.append(route_grant(robot, route, robot_tube, start))
    # A preparation of another route, robot or robot type is not used.
    other = prepare_route('r9', [[0.0, 0.0], [3.0, 0.0]], paper)
    assert not other.serves('r9', route_digest('r9', [[0.0, 0.0], [4.0, 0.0]]), paper)
    assert not other.serves('r8', other.route_digest, paper)
    assert not other.serves('r9', other.route_digest, large)
    assert other.serves('r9', other.route_digest, paper)
    found = certify_route('r9', [[0.0, 0.0], [4.0, 0.0]], paper, 0.0, [], 0.5, route=other)
    assert found.poses[-1][0] == 4.0                       # computed afresh


def test_the_certifier_prepares_good_routes_and_leaves_bad_ones_to_the_request(
        mixed: tuple[RobotTube, RobotTube]) -> None:
    """RouteCertifier.prepare: True and used for a good route; False for a too-sharp one."""
    paper, _ = mixed
    certifier = RouteCertifier(paper, 0.5)
    good = [[0.0, 0.0], [4.0, 0.0], [4.0, 4.0]]
    assert certifier.prepared_digest('r1') is None
    assert certifier.prepare('r1', good)
    assert certifier.prepared_digest('r1') == route_digest('r1', good)
    assert not certifier.prepare('r1', [[0.0, 0.0], [1.0, 0.0], [0.0, 0.1]])
    assert certifier.prepared_digest('r1') is None         # the bad one replaced the good


def test_the_swept_box_skip_at_its_boundary(mixed: tuple[RobotTube, RobotTube]) -> None:
    """A route moved to within a hair of the skip's edge: both sides of it agree."""
    paper, large = mixed
    grant = route_grant('g', [[1.0, 1.0], [6.0, 1.0]], large, 0.0)
    box_high = grant.prepared_pieces.swept_high
    assert box_high is not None
    base = np.array([[1.0, 0.0], [6.0, 0.0]])
    _, _, _, probe = route_reference('p', base, paper)
    probe_low = RobotPieces(probe).swept_low
    assert probe_low is not None
    distance = grant.gamma + paper.gamma
    # Shift the probe up so that its swept box starts at box_high + distance, +- a hair.
    lift = float(box_high[1] + distance - probe_low[1])
    outcomes = set()
    for hair in (-1e-3, -1e-9, 0.0, 1e-9, 1e-3):
        route = base + np.array([0.0, round(lift + hair, 4)])
        _, _, _, pieces = route_reference('p', route, paper)
        apart = swept_boxes_apart(grant.prepared_pieces, RobotPieces(pieces), distance)
        outcomes.add(apart)
        windows = pair_windows(grant.pieces, pieces, distance)
        assert prepared_pair_windows(grant.prepared_pieces, RobotPieces(pieces),
                                     distance) == windows
        # Parallel, axis-aligned routes: the boxes are the sets' own extents, so the skip
        # is tight: within the distance the robots do conflict (at their dwells).
        assert apart == (windows == [])
        assert (answer('p', route, paper, 0.0, [grant], prepared=True)
                == answer('p', route, paper, 0.0, [grant], prepared=False))
    assert outcomes == {True, False}


def greedy_windows_recomputed(robot_i: RobotPieces, robot_j: RobotPieces,
                              safety_distance: float) -> tuple[list[tuple[float, float]], int]:
    """
    Return windows and SOCP count of the covered-pair skip as first written (no kept lengths).

    The reference for :func:`skidsync_ros.core.offline.windows.fleet._solve_robot_pair`,
    which keeps the lengths and recomputes only those of the pairs its new window meets.
    """
    pending = []
    for a, b in candidate_pairs(robot_i, robot_j, safety_distance):
        outer = outer_window(robot_i.pieces[a], robot_j.pieces[b], safety_distance)
        if outer is not None:
            pending.append((outer, a, b))
    union: list[tuple[float, float]] = []
    solved = 0
    while True:
        pending = [item for item in pending if not fleet._covered(item[0], union)]
        if not pending:
            break
        chosen = max(range(len(pending)),
                     key=lambda k: fleet._uncovered_length(pending[k][0], union))
        _, a, b = pending.pop(chosen)
        solved += 1
        window = exact_window(robot_i.pieces[a], robot_j.pieces[b], safety_distance)
        if window is not None:
            union = interval_union(union + [window], MERGE_TOLERANCE)
    return union, solved


@pytest.mark.parametrize('seed', [5, 19])
def test_the_kept_lengths_solve_the_same_pairs_in_the_same_order(
        mixed: tuple[RobotTube, RobotTube], seed: int) -> None:
    """Random mixed fleets: the same windows to the bit and the same number of SOCPs."""
    rng = np.random.default_rng(seed)
    robots = []
    for index in range(6):
        robot_tube = mixed[index % 2]
        route = random_route(rng, robot_tube, (10.0, 10.0), int(rng.integers(4, 8)))
        robots.append((RobotPieces(route_reference(f'r{index}', route, robot_tube)[3]),
                       robot_tube.gamma))
    compared = conflicting = 0
    for first in range(len(robots)):
        for second in range(first + 1, len(robots)):
            (pieces_i, gamma_i), (pieces_j, gamma_j) = robots[first], robots[second]
            distance = gamma_i + gamma_j
            found = fleet._solve_robot_pair(pieces_i, pieces_j, distance, 'exact', None, None,
                                            True)
            assert found == greedy_windows_recomputed(pieces_i, pieces_j, distance)
            compared += 1
            conflicting += bool(found[0]) and found[1] > 1
    assert compared == 15 and conflicting >= 5, conflicting
