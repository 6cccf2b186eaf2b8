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


# ------------------------------------------------------------------------ tasks given at run time

#: Three robots of the paper's type, two tasks each, on the paper's floor (shipped tube):
#: robot2's first route crosses robot1's at (10, 2) and robot3's at (10, 6); robot1's
#: second route passes (19, 6), where robot3 is parked after its first task until its
#: second. With these first requests all three reach a crossing together without
#: coordination (robot1 and robot2 at (10, 2) at t = 45 s).
TASK_ROUTES = {'robot1': [[[1.0, 2.0], [19.0, 2.0]], [[19.0, 2.0], [19.0, 10.0]]],
               'robot2': [[[10.0, 0.5], [10.0, 11.0]], [[10.0, 11.0], [1.0, 11.0]]],
               'robot3': [[[1.0, 6.0], [19.0, 6.0]], [[19.0, 6.0], [13.0, 9.5]]]}
FIRST_REQUESTS = {'robot1': 0.0, 'robot2': 37.5, 'robot3': 20.0}
TASK_ROBOTS = list(TASK_ROUTES)
DWELL, RETRY, PERIOD, LIMIT = 2.0, 5.0, 0.1, 3600.0


@pytest.fixture(scope='module')
def paper_type():
    """Return the shipped delays file and the paper's robot type (config/paper_*.yaml)."""
    from pathlib import Path

    from skidsync_ros.core.io.delays import load_delays
    from skidsync_ros.core.io.scenario import load_scenario
    from skidsync_ros.core.online.routes import RobotTube, tube_from_delays
    root = Path(__file__).resolve().parents[1]
    data = load_delays(root / 'config' / 'paper_delays.yaml')
    scenario = load_scenario(root / 'config' / 'paper_scenario.yaml')
    return data, RobotTube(scenario, tube_from_delays(data, scenario))


def task_list(paper_type, first_requests=FIRST_REQUESTS):
    """Return the TaskRoutes of TASK_ROUTES with the given first requests."""
    from skidsync_ros.core.offline.pipeline import stop_margin
    data, robot_tube = paper_type
    return [baselines.task_route(robot, k + 1, first_requests[robot], route, robot_tube,
                                 data.tube.xy_shape, data.tube.margin,
                                 stop_margin(robot_tube.scenario))
            for robot, routes in TASK_ROUTES.items() for k, route in enumerate(routes)]


def rule_of(method, data):
    """Return the start rule of a method for the shipped delays file."""
    tolerance = data.departure_tolerance
    return {'exact': lambda: baselines.route_rule('exact', tolerance),
            'hull': lambda: baselines.route_rule('hull', tolerance),
            'zones': lambda: baselines.zone_rule(baselines.uniform_safety(data), tolerance),
            'none': baselines.no_coordination_rule}[method]()


def schedule_tasks(method, paper_type, first_requests=FIRST_REQUESTS):
    """Schedule TASK_ROUTES with one method; return (schedule, tasks)."""
    tasks = task_list(paper_type, first_requests)
    schedule = baselines.sequential_schedule(method, tasks, rule_of(method, paper_type[0]),
                                             DWELL, PERIOD, RETRY, LIMIT, TASK_ROBOTS)
    return schedule, tasks


def task_padded_gap(schedule, tasks, safety_distance, step=0.05):
    """
    Brute force: min over dense times and pairs of |c_i - c_j| - r_i - r_j - S.

    The reference points and tube radii of every robot's granted tasks in its order
    (before its first task at its start with the pre-departure radius, between and after
    tasks at the goal with the after-arrival radius).
    """
    by_task = {(t.robot, t.task): t for t in tasks}
    end = max(g.finish for g in schedule.grants) + 10.0
    times = np.arange(0.0, end, step)
    points, radii = {}, {}
    for robot in TASK_ROBOTS:
        grants = sorted((g for g in schedule.grants if g.robot == robot), key=lambda g: g.task)
        xy = np.empty((len(times), 2))
        r = np.empty(len(times))
        for index, t in enumerate(times):
            now = max((g for g in grants if g.start <= t), key=lambda g: g.task, default=None)
            grant = now or grants[0]
            task = by_task[(robot, grant.task)]
            tau = t - grant.start
            xy[index] = task.trajectory.position_at(min(max(tau, 0.0), task.trajectory.duration))
            r[index] = task.radius.at(tau)
        points[robot], radii[robot] = xy, r
    gaps = [np.linalg.norm(points[a] - points[b], axis=1) - radii[a] - radii[b]
            for a, b in PAIRS]
    return float(min(np.min(g) for g in gaps)) - safety_distance


@pytest.mark.parametrize('method', ['exact', 'hull', 'zones', 'none'])
def test_each_robot_keeps_its_task_order(method: str, paper_type) -> None:
    """A robot's next task is asked for the dwell after the instant its last one ends."""
    schedule, tasks = schedule_tasks(method, paper_type)
    assert schedule.complete and schedule.note == ''
    for robot in TASK_ROBOTS:
        grants = sorted((g for g in schedule.grants if g.robot == robot), key=lambda g: g.task)
        assert [g.task for g in grants] == [1, 2]
        assert grants[0].first_request == FIRST_REQUESTS[robot]
        for before, after in zip(grants, grants[1:]):
            assert after.first_request == pytest.approx(
                math.ceil(round(before.finish / PERIOD, 6)) * PERIOD + DWELL)
        for grant in grants:
            duration = next(t for t in tasks if (t.robot, t.task) == (robot, grant.task)
                            ).trajectory.duration
            assert grant.start >= grant.first_request
            assert grant.finish == pytest.approx(grant.start + duration)
    assert schedule.makespan == pytest.approx(max(g.finish for g in schedule.grants))
    assert schedule.throughput_per_hour == pytest.approx(6 * 3600.0 / schedule.makespan)
    assert schedule.wait_max == max(schedule.waits) and schedule.wait_mean >= 0.0


def test_a_refused_task_is_asked_again_until_the_parked_robot_leaves(paper_type) -> None:
    """robot1's second route passes robot3's parking place: refused until robot3 departs."""
    for method in ('exact', 'hull', 'zones'):
        schedule, _ = schedule_tasks(method, paper_type)
        grant = {(g.robot, g.task): g for g in schedule.grants}
        second, leaves = grant[('robot1', 2)], grant[('robot3', 2)]
        assert second.refusals > 0, method
        assert second.start == pytest.approx(second.first_request + second.refusals * RETRY)
        # The ask before the grant came no later than robot3's grant (ties: fleet order).
        assert second.start > leaves.start and second.start - RETRY <= leaves.start
    free, _ = schedule_tasks('none', paper_type)
    assert free.refusals == 0 and all(g.wait == 0.0 for g in free.grants)


def test_coordinated_schedules_keep_pairs_apart_and_none_does_not(paper_type) -> None:
    """On the nominal timelines: every pair at its safety distance or more, but without."""
    data, _ = paper_type
    safety_of = baselines.uniform_safety(data)
    for method in ('exact', 'hull', 'zones'):
        schedule, tasks = schedule_tasks(method, paper_type)
        lines = baselines.task_timelines(schedule, tasks)
        approaches = baselines.timeline_approaches(lines, safety_of, TASK_ROBOTS)
        assert not [p for p in approaches if p.closer_than_safety], method
    schedule, tasks = schedule_tasks('none', paper_type)
    lines = baselines.task_timelines(schedule, tasks)
    closer = [p.label for p in baselines.timeline_approaches(lines, safety_of, TASK_ROBOTS)
              if p.closer_than_safety]
    assert closer == ['robot1-robot2', 'robot1-robot3', 'robot2-robot3']


def test_timeline_approach_is_the_exact_minimum(paper_type) -> None:
    """One task each: the closed-form minimum of padded_minimum; two: dense sampling."""
    data, _ = paper_type
    schedule, tasks = schedule_tasks('none', paper_type)
    firsts = [t for t in tasks if t.task == 1]
    single = baselines.TaskSchedule('none', tuple(g for g in schedule.grants if g.task == 1),
                                    len(firsts))
    lines = baselines.task_timelines(single, firsts)
    starts = {g.robot: g.start for g in single.grants}
    for a, b in PAIRS:
        mine = baselines.timeline_approach(a, b, lines, 0.86)
        reference = baselines.nominal_approach(a, b, {t.robot: t.trajectory for t in firsts},
                                               starts, 0.86)
        assert mine.distance == pytest.approx(reference.distance, abs=1e-9)
    lines = baselines.task_timelines(schedule, tasks)
    times, distances = baselines.timeline_distances(lines, list(PAIRS), 0.01)
    for column, (a, b) in enumerate(PAIRS):
        exact = baselines.timeline_approach(a, b, lines, 0.86)
        assert exact.distance <= float(np.min(distances[:, column])) + 1e-12
        assert float(np.min(distances[:, column])) - exact.distance < 0.2 * 0.01 * 2
        assert np.hypot(exact.first_position[0] - exact.second_position[0],
                        exact.first_position[1] - exact.second_position[1]) == \
            pytest.approx(exact.distance, abs=1e-9)


def test_adversarial_first_requests_find_no_conflict_under_zone_reservation(
        paper_type) -> None:
    """The first requests that bring the tube discs closest still keep them S apart."""
    data, _ = paper_type
    safety_distance = float(data.safety_distance)

    def gap(firsts, method):
        requests = dict(zip(TASK_ROBOTS, (float(v) for v in firsts)))
        schedule, tasks = schedule_tasks(method, paper_type, requests)
        return task_padded_gap(schedule, tasks, safety_distance, step=0.1)

    zones = differential_evolution(lambda x: gap(x, 'zones'), [(0.0, 60.0)] * 3, seed=4,
                                   popsize=5, maxiter=4, polish=False, tol=0.0)
    assert zones.fun >= -1e-9
    # The same search without coordination finds the discs overlapping by far.
    free = differential_evolution(lambda x: gap(x, 'none'), [(0.0, 60.0)] * 3, seed=4,
                                  popsize=5, maxiter=4, polish=False, tol=0.0)
    assert free.fun < -safety_distance


def test_tasks_out_of_order_are_refused(paper_type) -> None:
    """A robot's tasks must be 1, 2, ... (each starting where the one before ended)."""
    tasks = [t for t in task_list(paper_type) if t.task != 1 or t.robot != 'robot2']
    with pytest.raises(baselines.InputError, match=r"robot 'robot2'.*expected the tasks 1..1"):
        baselines.sequential_schedule('none', tasks, baselines.no_coordination_rule(), DWELL,
                                      PERIOD, RETRY, LIMIT, TASK_ROBOTS)


def naive_schedule(tasks, rule):
    """Brute force: every refused robot asks again every RETRY seconds, no ask skipped."""
    from skidsync_ros.core.online.scheduler import NoFeasibleStartError
    queues = {r: sorted((t for t in tasks if t.robot == r), key=lambda t: t.task)
              for r in TASK_ROBOTS}
    asks = {r: (q[0].first_request, q[0].first_request, 0) for r, q in queues.items()}
    counting, grants = {}, []
    while asks:
        robot = min(asks, key=lambda r: (asks[r][0], TASK_ROBOTS.index(r)))
        request, first, refused = asks[robot]
        task = queues[robot][0]
        try:
            start = rule(task, request, counting)
        except NoFeasibleStartError:
            asks[robot] = (request + RETRY, first, refused + 1)
            continue
        grants.append((robot, task.task, first, start, refused))
        counting[robot] = (task, start)
        queues[robot].pop(0)
        if queues[robot]:
            following = math.ceil(round((start + task.trajectory.duration) / PERIOD, 6)) \
                * PERIOD + DWELL
            asks[robot] = (following, following, 0)
        else:
            del asks[robot]
    return grants


@pytest.mark.parametrize('method', ['exact', 'zones'])
def test_skipped_asks_give_the_grants_of_asking_every_retry(method: str, paper_type) -> None:
    """Skipping a refused robot's asks until the next grant changes no grant nor count."""
    tasks = task_list(paper_type)
    schedule = baselines.sequential_schedule(method, tasks, rule_of(method, paper_type[0]),
                                             DWELL, PERIOD, RETRY, LIMIT, TASK_ROBOTS)
    reference = naive_schedule(tasks, rule_of(method, paper_type[0]))
    assert len(reference) == len(schedule.grants)
    for mine, theirs in zip(schedule.grants, reference):
        assert (mine.robot, mine.task, mine.refusals) == (theirs[0], theirs[1], theirs[4])
        assert mine.first_request == pytest.approx(theirs[2], abs=1e-9)
        assert mine.start == pytest.approx(theirs[3], abs=1e-9)
    assert sum(g[4] for g in reference) > 0


def test_robots_refused_for_good_are_named(paper_type) -> None:
    """A route through where a robot stays parked for good is never granted: the note says."""
    data, robot_tube = paper_type
    from skidsync_ros.core.offline.pipeline import stop_margin
    margin = stop_margin(robot_tube.scenario)
    parked = baselines.task_route('robot1', 1, 0.0, [[1.0, 2.0], [10.0, 2.0]], robot_tube,
                                  data.tube.xy_shape, data.tube.margin, margin)
    through = baselines.task_route('robot2', 1, 50.0, [[10.0, 0.5], [10.0, 11.0]],
                                   robot_tube, data.tube.xy_shape, data.tube.margin, margin)
    schedule = baselines.sequential_schedule('zones', [parked, through],
                                             rule_of('zones', data), DWELL, PERIOD, RETRY,
                                             LIMIT, ['robot1', 'robot2'])
    assert not schedule.complete and [g.robot for g in schedule.grants] == ['robot1']
    assert 'refused for good' in schedule.note and 'robot2#1' in schedule.note
