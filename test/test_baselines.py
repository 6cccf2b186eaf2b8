"""
Pure tests of core/online/baselines.py: zone reservation, no coordination, hull (no rclpy).

The fleet is a triple crossing at (3, 0): robot1 east along y = 0, robot2 north along
x = 3, robot3 diagonally from (0, 3) to (6, -3), each 30 s at 0.2 m/s, with the fixture
tube (xy ellipse semi-axes 0.2 m and 0.3 m, margin 0.05 m) and a departure tolerance of
0.3 s. Zone reservation is checked by brute force on the timed references (never two
robots of a pair in its zone at once) and by an adversarial search over the request times
and departure lateness (the tube discs never come closer than the safety distance);
without coordination the same search finds references closer than it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.optimize import differential_evolution

from skidsync_ros.core.online import baselines
from skidsync_ros.core.online.baselines import RouteCapsules
from skidsync_ros.core.online.scheduler import windows_for_mode
from skidsync_ros.core.sim.montecarlo import grant_starts

from support.fixtures import make_delays

pytestmark = pytest.mark.pure

ROUTES = {'robot1': [[0.0, 0.0], [6.0, 0.0]],
          'robot2': [[3.0, -3.0], [3.0, 3.0]],
          'robot3': [[0.0, 3.0], [6.0, -3.0]]}
TOLERANCE = 0.3
STOP = 0.1
REQUEST_MAX = 40.0
PAIRS = (('robot1', 'robot2'), ('robot1', 'robot3'), ('robot2', 'robot3'))


@pytest.fixture(scope='module')
def fleet():
    """Build the triple crossing (fixture tube, a level schedule that contracts)."""
    delays = make_delays(ROUTES)
    levels = np.array([[0.0, 2.0], [4.0, 1.2], [9.0, 1.0]])
    return dataclasses.replace(delays, departure_tolerance=TOLERANCE,
                               tube_levels={robot: levels for robot in delays.robots})


def positions(trajectory, taus: np.ndarray) -> np.ndarray:
    """Return the reference points at many times (position_at's clamped interpolation)."""
    points = trajectory.waypoints
    return np.column_stack([np.interp(taus, trajectory.times, points[:, 0]),
                            np.interp(taus, trajectory.times, points[:, 1])])


def radius_values(radius, taus: np.ndarray) -> np.ndarray:
    """Tube radius at many times."""
    return np.array([radius.at(float(t)) for t in taus])


def safety(fleet):
    """Return the pair safety distance of the fixture (2 gamma)."""
    return baselines.uniform_safety(fleet)


# ------------------------------------------------------------------------ geometry


def test_capsule_intervals_match_point_distances() -> None:
    """On random segments and lines: inside the interval iff closer than the radius."""
    rng = np.random.default_rng(3)
    s = np.linspace(-1.5, 2.5, 801)
    checked = 0
    for _ in range(300):
        p0, p1, a, b = rng.uniform(-3.0, 3.0, (4, 2))
        if rng.random() < 0.1:
            b = a.copy()                                # a disc
        if rng.random() < 0.05:
            p1 = p0.copy()                              # a standing point
        radius = float(rng.uniform(0.1, 2.0))
        points = p0 + s[:, None] * (p1 - p0)
        distance = baselines.point_route_distance(points, np.vstack([a, b]))
        found = baselines.segment_capsule_interval(p0, p1, a, b, radius)
        inside = (s > found[0]) & (s < found[1]) if found else np.zeros_like(s, bool)
        clear = np.abs(distance - radius) > 1e-9         # not on the boundary itself
        assert np.array_equal(inside[clear], (distance < radius)[clear])
        checked += int(np.any(inside))
    assert checked > 50                                 # many lines did hit their capsule


def test_tube_radius_follows_the_level_schedule(fleet) -> None:
    """Radius sqrt(c(tau) lambda_max) + margin; level 1 before, + stop after arrival."""
    radius = baselines.tube_radii(fleet, STOP)['robot1']
    semi = 0.3 ** 2
    assert radius.at(-5.0) == pytest.approx(math.sqrt(semi))
    assert radius.at(1.0) == pytest.approx(math.sqrt(2.0 * semi) + 0.05)
    assert radius.at(5.0) == pytest.approx(math.sqrt(1.2 * semi) + 0.05)
    assert radius.at(20.0) == pytest.approx(math.sqrt(semi) + 0.05)
    assert radius.at(31.0) == pytest.approx(math.sqrt(semi) + 0.05 + STOP)
    assert radius.maximum == pytest.approx(math.sqrt(2.0 * semi) + 0.05)
    with pytest.raises(Exception, match='stop margin'):
        baselines.tube_radii(fleet, -1.0)


def test_every_padded_conflict_is_inside_both_zones(fleet) -> None:
    """Whenever two tube discs come closer than S, both reference points are in the zone."""
    radii = baselines.tube_radii(fleet, STOP)
    capsules = {r: RouteCapsules.of(fleet.trajectories[r], radii[r]) for r in fleet.robots}
    rng = np.random.default_rng(5)
    s_ij = fleet.safety_distance
    times = np.arange(0.0, 80.0, 0.05)
    conflicts = 0
    for _ in range(100):
        starts = {robot: float(rng.uniform(0.0, 30.0)) for robot in fleet.robots}
        taus = {r: times - starts[r] for r in fleet.robots}
        points = {r: positions(fleet.trajectories[r], taus[r]) for r in fleet.robots}
        pads = {r: radius_values(radii[r], taus[r]) for r in fleet.robots}
        for a, b in PAIRS:
            close = np.linalg.norm(points[a] - points[b], axis=1) < s_ij + pads[a] + pads[b]
            conflicts += int(close.sum())
            a_in = capsules[b].distance_margin(points[a], 0.0) - s_ij - pads[a] < 0
            b_in = capsules[a].distance_margin(points[b], 0.0) - s_ij - pads[b] < 0
            assert np.all(a_in[close]) and np.all(b_in[close])
    assert conflicts > 100


# ------------------------------------------------------------------------ zone reservation


def in_zone(fleet, radii, capsules, robot: str, other: str, taus: np.ndarray) -> np.ndarray:
    """Brute force: is the reference point of robot at each tau in its zone of other's route."""
    points = positions(fleet.trajectories[robot], taus)
    margin = capsules[other].distance_margin(points, 0.0) - fleet.safety_distance
    return margin - radius_values(radii[robot], taus) < 0.0


def test_zone_reservation_never_shares_a_zone(fleet) -> None:
    """Seeded requests and lateness: no instant has both robots of a pair in its zone."""
    radii = baselines.tube_radii(fleet, STOP)
    capsules = {r: RouteCapsules.of(fleet.trajectories[r], radii[r]) for r in fleet.robots}
    rng = np.random.default_rng(11)
    delayed = 0
    for _ in range(15):
        requests = {robot: float(rng.uniform(0.0, 20.0)) for robot in fleet.robots}
        schedule = baselines.zone_reservation(fleet, requests, safety(fleet), STOP)
        assert schedule.starts and all(schedule.waits[r] >= 0.0 for r in fleet.robots)
        delayed += sum(w > 0 for w in schedule.waits.values())
        times = np.arange(0.0, max(schedule.finishes.values()) + 5.0, 0.01)
        for lateness in (np.zeros(3), np.full(3, TOLERANCE), rng.uniform(0.0, TOLERANCE, 3)):
            departures = {r: schedule.starts[r] + late
                          for r, late in zip(fleet.robots, lateness)}
            for a, b in PAIRS:
                a_in = in_zone(fleet, radii, capsules, a, b, times - departures[a])
                b_in = in_zone(fleet, radii, capsules, b, a, times - departures[b])
                assert not np.any(a_in & b_in), (requests, a, b, times[a_in & b_in][:3])
    assert delayed > 6                                  # the locks did serialise


def test_zone_holds_are_the_brute_force_occupancy(fleet) -> None:
    """The holds of a lock are the times the brute-force test says 'in the zone'."""
    radii = baselines.tube_radii(fleet, STOP)
    capsules = {r: RouteCapsules.of(fleet.trajectories[r], radii[r]) for r in fleet.robots}
    trajectory = fleet.trajectories['robot3']
    holds = baselines.zone_holds(trajectory, radii['robot3'], capsules['robot1'],
                                 fleet.safety_distance)
    assert len(holds) == 1 and 0.0 < holds[0][0] < holds[0][1] < trajectory.duration
    taus = np.arange(-2.0, trajectory.duration + 5.0, 0.001)
    brute = in_zone(fleet, radii, capsules, 'robot3', 'robot1', taus)
    held = np.zeros_like(brute)
    for lo, hi in holds:
        held |= (taus > lo) & (taus < hi)
    ends = np.array([t for hold in holds for t in hold])
    clear = np.min(np.abs(taus[:, None] - ends[None, :]), axis=1) > 1e-6
    assert np.array_equal(brute[clear], held[clear])


def padded_gap(fleet, radii, departures) -> float:
    """Smallest (tube-disc distance - safety distance) over every pair, exact."""
    gaps = []
    for a, b in PAIRS:
        value, *_ = baselines.padded_minimum(
            fleet.trajectories[a], departures[a], fleet.trajectories[b], departures[b],
            radii[a], radii[b])
        gaps.append(value - fleet.safety_distance)
    return min(gaps)


def test_adversarial_requests_find_no_conflict_under_zone_reservation(fleet) -> None:
    """Differential evolution over requests and lateness: the tube discs stay S apart."""
    radii = baselines.tube_radii(fleet, STOP)
    robots = list(fleet.robots)
    windows_of = baselines.zone_windows(baselines.zone_locks(fleet, safety(fleet), radii))
    durations = {r: fleet.trajectories[r].duration for r in robots}
    requests = {'robot1': 1.0, 'robot2': 2.0, 'robot3': 3.0}
    assert baselines.schedule_in_request_order('zones', requests, durations, windows_of) \
        == baselines.zone_reservation(fleet, requests, safety(fleet), STOP)

    def objective(x: np.ndarray) -> float:
        requests = dict(zip(robots, x[:3]))
        schedule = baselines.schedule_in_request_order('zones', requests, durations,
                                                       windows_of)
        departures = {r: schedule.starts[r] + x[3 + k] for k, r in enumerate(robots)}
        return padded_gap(fleet, radii, departures)

    bounds = [(0.0, REQUEST_MAX)] * 3 + [(0.0, TOLERANCE)] * 3
    result = differential_evolution(objective, bounds, seed=2, maxiter=15, popsize=10,
                                    tol=0.0, polish=False)
    assert result.fun >= 0.0, result.x
    # The search did press the robots together: the closest it found is near the bound.
    assert result.fun < 0.5


def test_adversarial_requests_find_a_conflict_without_coordination(fleet) -> None:
    """The same search without coordination: the references come closer than S."""
    robots = list(fleet.robots)

    def objective(x: np.ndarray) -> float:
        starts = dict(zip(robots, x))
        return min(p.distance - p.safety_distance for p in baselines.nominal_approaches(
            fleet.trajectories, starts, safety(fleet), robots))

    result = differential_evolution(objective, [(0.0, REQUEST_MAX)] * 3, seed=2, maxiter=25,
                                    popsize=12, polish=False)
    assert result.fun < 0.0
    starts = dict(zip(robots, result.x))
    approaches = baselines.nominal_approaches(fleet.trajectories, starts, safety(fleet),
                                              robots)
    closer = [p for p in approaches if p.closer_than_safety]
    assert closer and baselines.no_coordination_schedule(fleet, starts).total_wait == 0.0


def test_zone_reservation_forbids_what_a_lock_forbids(fleet) -> None:
    """The windows of a lock are the offsets at which two holds overlap (brute force)."""
    locks = baselines.zone_locks(fleet, safety(fleet), baselines.tube_radii(fleet, STOP))
    assert set(locks) == {('robot1', 'robot2'), ('robot1', 'robot3'), ('robot2', 'robot3')}
    windows_of = baselines.zone_windows(locks)
    lock = locks[('robot1', 'robot2')]
    for offset in np.arange(-40.0, 40.0, 0.05):       # start_robot2 - start_robot1
        overlap = any(max(a, c + offset) < min(b, d + offset)
                      for a, b in lock.holds['robot1'] for c, d in lock.holds['robot2'])
        forbidden = any(lo < offset < hi for lo, hi in windows_of('robot1', 'robot2'))
        assert overlap == forbidden, offset
        assert forbidden == any(lo < -offset < hi for lo, hi in windows_of('robot2', 'robot1'))


# ------------------------------------------------------------------------ closest approach


def test_nominal_closest_approach_agrees_with_dense_sampling(fleet) -> None:
    """The exact piecewise minimum against sampling every millisecond."""
    rng = np.random.default_rng(17)
    speed = fleet.nominal_speed
    step = 1e-3
    for _ in range(20):
        starts = {robot: float(rng.uniform(0.0, 20.0)) for robot in fleet.robots}
        for pair in baselines.nominal_approaches(fleet.trajectories, starts, safety(fleet)):
            a, b = fleet.trajectories[pair.first], fleet.trajectories[pair.second]
            times = np.arange(0.0, 70.0, step)
            gaps = np.linalg.norm(positions(a, times - starts[pair.first])
                                  - positions(b, times - starts[pair.second]), axis=1)
            brute = float(np.min(gaps))
            # the exact minimum is at most the sampled one, and at most 2 v step below it
            assert pair.distance <= brute + 1e-12
            assert brute - pair.distance <= 2.0 * speed * step
            p = a.position_at(pair.time - starts[pair.first])
            q = b.position_at(pair.time - starts[pair.second])
            assert np.allclose(p, pair.first_position) and np.allclose(q, pair.second_position)
            assert pair.distance == pytest.approx(float(np.linalg.norm(p - q)), abs=1e-9)


def test_closed_loop_approaches_of_arrays() -> None:
    """Per pair: the sampled minimum, its time and positions, in pair-label order."""
    times = np.arange(5) * 0.1
    positions = {'a': np.column_stack([times, np.zeros(5), np.zeros(5)]),
                 'b': np.column_stack([np.full(5, 0.25), np.ones(5)]),
                 'c': np.column_stack([np.full(5, 5.0), np.zeros(5)])}
    found = baselines.closed_loop_approaches(times, positions, lambda a, b: 1.2)
    assert [p.label for p in found] == ['a-b', 'a-c', 'b-c']
    assert found[0].time == pytest.approx(0.2) and found[0].distance == pytest.approx(
        math.hypot(0.05, 1.0))
    assert found[0].closer_than_safety and not found[1].closer_than_safety
    assert found[1].first_position == (0.4, 0.0)
    with pytest.raises(Exception, match='rows'):
        baselines.closed_loop_approaches(times, {'a': np.zeros((4, 2)), 'b': np.zeros((5, 2))},
                                         lambda a, b: 1.0)


# ------------------------------------------------------------------------ schedules


def test_hull_and_exact_schedules_are_the_production_scheduler(fleet) -> None:
    """The hull baseline is the scheduler in hull mode, granted in request order."""
    delays = make_delays(ROUTES, windows={('robot1', 'robot2'): [(-9.0, -3.0), (2.0, 7.0)],
                                          ('robot1', 'robot3'): [(-4.0, 4.0)]})
    requests = {'robot1': 0.0, 'robot2': 0.5, 'robot3': 1.0}
    hull = baselines.hull_schedule(delays, requests)
    exact = baselines.exact_schedule(delays, requests)
    assert hull.starts == grant_starts(delays, requests, 'hull')
    assert exact.starts == grant_starts(delays, requests, 'exact')
    assert exact.starts['robot2'] == 0.5 and hull.starts['robot2'] == 7.0
    assert hull.makespan == pytest.approx(max(hull.finishes.values()))
    assert hull.throughput_per_hour == pytest.approx(3 * 3600.0 / hull.makespan)
    assert hull.total_wait == pytest.approx(sum(hull.waits.values())) and hull.max_wait > 0
    assert windows_for_mode(delays, 'hull')('robot1', 'robot2') == [(-9.0, 7.0)]


def test_a_parked_robot_in_a_zone_gives_no_schedule(fleet) -> None:
    """A goal inside another route's zone holds its lock forever: a stated refusal."""
    routes = dict(ROUTES, robot2=[[3.0, -3.0], [3.0, 0.5]])
    delays = dataclasses.replace(make_delays(routes), departure_tolerance=TOLERANCE)
    schedule = baselines.zone_reservation(delays, {'robot1': 50.0, 'robot2': 0.0,
                                                   'robot3': 60.0}, stop_margin=STOP)
    assert schedule.starts == {} and 'no feasible departure' in schedule.note
    assert math.isnan(schedule.makespan) and math.isnan(schedule.total_wait)
