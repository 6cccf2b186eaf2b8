"""
What the baselines would have given for the requests of a run (the report's baseline column).

For the requests of one run of the experiment, in the same process that writes its report:

- **without coordination** every robot departs at its request: the pure closed loop
  (:func:`skidsync_ros.core.sim.closed_loop.simulate_fleet`, the nodes' code in lockstep)
  with the run's simulation seed and slip and delay modes, so the slip, delay and noise
  processes are those of the run; each tracker holds its plan from the period after its
  request, as in the run (the driver's protocol). Measured: every pair's closest approach
  of the true positions, and of the nominal references alone
  (:mod:`skidsync_ros.core.online.baselines`);
- the schedules of the **hull** windows, of **conflict-zone reservation** and without
  coordination for the same requests, side by side with the coordinator's grants.

For the tasks of a route-mode run (``experiment --routes online``, routes given at run
time): :func:`compare_route_tasks` schedules them with the exact windows (the coordinator's
rule replayed with nominal timing), conflict-zone reservation, the hull and without
coordination, each robot's tasks in its order
(:func:`~skidsync_ros.core.online.baselines.sequential_schedule`), and measures every pair's
closest approach on each schedule's nominal timelines (there is no closed loop of tasks
given at run time); :func:`route_no_coordination_run` puts the pairs that come closer than
their safety distance in the form the baseline figure draws.

Pure (no rclpy, no matplotlib). :mod:`~skidsync_ros.core.report.tables` and
:mod:`~skidsync_ros.core.report.figures` format and draw the results.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.io.bagio import plain_json
from skidsync_ros.core.io.delays import DelaysData
from skidsync_ros.core.io.scenario import Scenario
from skidsync_ros.core.online import baselines
from skidsync_ros.core.online.baselines import (PairApproach, SafetyOf, Schedule, TaskRoute,
                                                TaskSchedule)
from skidsync_ros.core.online.routes import RobotTube
from skidsync_ros.core.online.scheduler import WindowsOf
from skidsync_ros.core.sim.closed_loop import FleetTrace, simulate_fleet

__all__ = ('NoCoordinationRun', 'RunComparison', 'stop_margin_of', 'fleet_zone_windows',
           'simulate_no_coordination',
           'compare_run', 'comparison_json', 'closer_runs', 'SCHEDULE_METHODS',
           'ROUTE_METHODS', 'RouteComparison', 'route_tasks', 'compare_route_tasks',
           'route_comparison_json', 'route_no_coordination_run')

#: Schedule methods of a comparison, in the report's order (``granted``: the coordinator's).
SCHEDULE_METHODS = ('granted', 'hull', 'zones', 'none')
#: Methods of a routes run's comparison, in the report's order (``exact``: the
#: coordinator's rule replayed with nominal timing).
ROUTE_METHODS = ('exact', 'zones', 'hull', 'none')


@dataclass(frozen=True)
class NoCoordinationRun:
    """
    The closed loop of one run's requests without coordination.

    Attributes
    ----------
    requests
        robot -> request time (= its start), s.
    times
        (n,) sim times of the periods, s.
    labels
        pair labels, in the order of the columns of ``distances``.
    distances
        (n, pairs) centre distances of the true positions.
    closed_loop
        every pair's closest approach of the true positions.
    nominal
        every pair's exact closest approach of the nominal references.

    """

    requests: dict[str, float]
    times: np.ndarray
    labels: tuple[str, ...]
    distances: np.ndarray
    closed_loop: tuple[PairApproach, ...]
    nominal: tuple[PairApproach, ...]

    @property
    def closer_pairs(self) -> list[PairApproach]:
        """Return the pairs whose true centres came closer than their safety distance."""
        return [pair for pair in self.closed_loop if pair.closer_than_safety]

    @property
    def closest(self) -> Optional[PairApproach]:
        """Return the closest pair of the run (None with fewer than two robots)."""
        return min(self.closed_loop, key=lambda pair: pair.distance, default=None)


@dataclass(frozen=True)
class RunComparison:
    """
    One run's baselines: without coordination, and the schedules of every method.

    ``replay`` holds every pair's closest approach in the pure closed loop with the
    coordinator's starts (the same seed, plans held from the period after each request):
    equal to the recorded run's, it shows that the baseline's closed loop is the run's.
    Empty when not computed.
    """

    run: int
    no_coordination: NoCoordinationRun
    schedules: dict[str, Schedule]
    replay: tuple[PairApproach, ...] = ()


def stop_margin_of(scenario: Scenario) -> float:
    """Return the offline phase's motion after arrival of the scenario (m)."""
    from skidsync_ros.core.offline.pipeline import stop_margin
    return float(stop_margin(scenario))


def fleet_zone_windows(delays: DelaysData, scenario: Scenario,
                       safety_of: Optional[SafetyOf] = None) -> WindowsOf:
    """Return the zone windows of a fleet (they do not depend on the requests)."""
    safety_of = safety_of or baselines.uniform_safety(delays)
    radii = baselines.tube_radii(delays, stop_margin_of(scenario))
    return baselines.zone_windows(baselines.zone_locks(delays, safety_of, radii))


def simulate_no_coordination(delays: DelaysData, scenario: Scenario,
                             requests: Mapping[str, float], seed: int,
                             slip_mode: str = 'random', delay_mode: str = 'random',
                             safety_of: Optional[SafetyOf] = None,
                             duration: Optional[float] = None) -> NoCoordinationRun:
    """
    Run the requests without coordination in the pure closed loop (see module docstring).

    Raises
    ------
    InputError
        an unknown robot, a bad time, mode or seed (from the closed loop).

    """
    safety_of = safety_of or baselines.uniform_safety(delays)
    starts = {robot: float(t) for robot, t in requests.items()}
    fleet, closed = _closed_loop(delays, scenario, requests, starts, seed, slip_mode,
                                 delay_mode, safety_of, duration)
    nominal = baselines.nominal_approaches(delays.trajectories, starts, safety_of, fleet.robots)
    return NoCoordinationRun(starts, fleet.times, fleet.labels, fleet.distances, tuple(closed),
                             tuple(nominal))


def _closed_loop(delays: DelaysData, scenario: Scenario, requests: Mapping[str, float],
                 starts: Mapping[str, float], seed: int, slip_mode: str, delay_mode: str,
                 safety_of: SafetyOf, duration: Optional[float] = None
                 ) -> tuple[FleetTrace, list[PairApproach]]:
    """Run the pure closed loop of ``starts``, each plan held from the period after its request."""
    plan_times = {robot: float(t) + delays.sampling_time for robot, t in requests.items()}
    fleet = simulate_fleet(delays, scenario, dict(starts), seed, slip_mode, delay_mode,
                           duration, plan_times=plan_times)
    positions = {robot: fleet.traces[robot].true_poses for robot in fleet.robots}
    return fleet, baselines.closed_loop_approaches(fleet.times, positions, safety_of,
                                                   fleet.robots)


def compare_run(run: int, delays: DelaysData, scenario: Scenario,
                requests: Mapping[str, float], granted: Mapping[str, float], seed: int,
                slip_mode: str = 'random', delay_mode: str = 'random',
                safety_of: Optional[SafetyOf] = None,
                stop_margin: Optional[float] = None, replay: bool = True,
                duration: Optional[float] = None,
                zone_windows: Optional[WindowsOf] = None) -> RunComparison:
    """
    Return one run's baselines for its requests (the coordinator's clock) and grants.

    ``stop_margin`` defaults to the scenario's (:func:`stop_margin_of`); ``replay`` runs
    the pure closed loop of the grants too (:attr:`RunComparison.replay`), ``duration``
    (default: the last arrival plus the closed loop's tail) is the sim time of both runs;
    ``zone_windows`` are the fleet's zone windows if computed once for every run
    (:func:`fleet_zone_windows`).
    """
    safety_of = safety_of or baselines.uniform_safety(delays)
    margin = 0.0 if zone_windows is not None else (
        stop_margin_of(scenario) if stop_margin is None else stop_margin)
    durations = {robot: delays.trajectories[robot].duration for robot in requests}
    schedules = {
        'granted': baselines.schedule_of('granted', requests, granted, durations),
        'hull': baselines.hull_schedule(delays, requests),
        'zones': baselines.zone_reservation(delays, requests, safety_of, margin,
                                            zone_windows),
        'none': baselines.no_coordination_schedule(delays, requests),
    }
    free = simulate_no_coordination(delays, scenario, requests, seed, slip_mode, delay_mode,
                                    safety_of, duration)
    replayed: tuple[PairApproach, ...] = ()
    if replay:
        replayed = tuple(_closed_loop(delays, scenario, requests, granted, seed, slip_mode,
                                      delay_mode, safety_of, duration)[1])
    return RunComparison(run, free, schedules, replayed)


def _schedule_json(schedule: Schedule) -> dict[str, Any]:
    entry = asdict(schedule)
    entry.update(total_wait=schedule.total_wait, max_wait=schedule.max_wait)
    return entry


def comparison_json(comparison: RunComparison) -> dict[str, Any]:
    """Return a run's ``baselines`` entry of summary.json (plain types)."""
    free = comparison.no_coordination
    return plain_json({
        'no_coordination': {
            'starts': free.requests,
            'closed_loop': [dict(asdict(p), pair=p.label,
                                 closer_than_safety=p.closer_than_safety)
                            for p in free.closed_loop],
            'nominal': [dict(asdict(p), pair=p.label, closer_than_safety=p.closer_than_safety)
                        for p in free.nominal],
            'closer_pairs': [p.label for p in free.closer_pairs]},
        'schedules': {name: _schedule_json(s) for name, s in comparison.schedules.items()},
        'replay_of_the_grants': [dict(asdict(p), pair=p.label) for p in comparison.replay],
    })


def closer_runs(comparisons: Sequence[RunComparison]) -> list[tuple[int, PairApproach]]:
    """Return (run, pair) of every pair that came closer than its safety distance."""
    return [(c.run, pair) for c in comparisons for pair in c.no_coordination.closer_pairs]


# ------------------------------------------------------------------------ tasks at run time


@dataclass(frozen=True)
class RouteComparison:
    """
    The tasks of a route-mode run under every method (``experiment --routes online``).

    Attributes
    ----------
    tasks
        the run's tasks (their routes, in each robot's order).
    schedules
        method -> the tasks as it schedules them (:data:`ROUTE_METHODS`).
    approaches
        method -> every pair's exact closest approach on the nominal timelines of its
            schedule.

    """

    tasks: tuple[TaskRoute, ...]
    schedules: dict[str, TaskSchedule]
    approaches: dict[str, tuple[PairApproach, ...]]

    def closer_pairs(self, method: str) -> list[PairApproach]:
        """Return the pairs that came closer than their safety distance under ``method``."""
        return [pair for pair in self.approaches[method] if pair.closer_than_safety]

    def closest(self, method: str) -> Optional[PairApproach]:
        """Return the closest pair under ``method`` (None with fewer than two robots)."""
        return min(self.approaches[method], key=lambda pair: pair.distance, default=None)


def route_tasks(tasks: Sequence[Mapping[str, Any]], delays: DelaysData,
                robot_tubes: Mapping[str, RobotTube]) -> list[TaskRoute]:
    """
    Return the :class:`TaskRoute` of each task record (``robot``, ``task``, ``route``, ...).

    ``first_request`` is the record's; each robot's type gives the reference
    (``robot_tubes``, :func:`~skidsync_ros.core.online.plans.load_robot_types`), its tube's
    xy shape and margin (the delays file's, ``DelaysData.tube_of``) and its stop margin
    (:func:`stop_margin_of` of the type's scenario).

    Raises
    ------
    InputError
        a route the coordinator would refuse, a robot without a type.

    """
    margins = {robot: stop_margin_of(tube.scenario) for robot, tube in robot_tubes.items()}
    result = []
    for record in tasks:
        robot = str(record['robot'])
        if robot not in robot_tubes:
            raise InputError('a task of a robot without a robot type', key='tasks',
                             robot=robot)
        tube = delays.tube_of(robot)
        result.append(baselines.task_route(robot, int(record['task']),
                                           float(record['first_request']), record['route'],
                                           robot_tubes[robot], tube.xy_shape,
                                           float(tube.margin), margins[robot]))
    return result


def compare_route_tasks(tasks: Sequence[TaskRoute], delays: DelaysData, safety_of: SafetyOf,
                        dwell: float, retry_wait: float, limit: float,
                        robots: Optional[Sequence[str]] = None,
                        methods: Sequence[str] = ROUTE_METHODS) -> RouteComparison:
    """
    Schedule the run's tasks with every method and measure each schedule's closest approach.

    ``exact`` replays the coordinator's rule with nominal timing (each task ends at start
    + duration), ``zones`` is conflict-zone reservation, ``hull`` the paper's hull, ``none``
    every task departing at its request (:func:`~skidsync_ros.core.online.baselines.
    sequential_schedule`; the departure tolerance and control period are the delays
    file's). Each schedule's nominal timelines give every pair's exact closest approach.

    Raises
    ------
    InputError
        an unknown method, tasks out of order.

    """
    tolerance = float(delays.departure_tolerance)
    rules = {'exact': lambda: baselines.route_rule('exact', tolerance),
             'hull': lambda: baselines.route_rule('hull', tolerance),
             'zones': lambda: baselines.zone_rule(safety_of, tolerance),
             'none': baselines.no_coordination_rule}
    robots = list(robots if robots is not None else dict.fromkeys(t.robot for t in tasks))
    schedules: dict[str, TaskSchedule] = {}
    approaches: dict[str, tuple[PairApproach, ...]] = {}
    for method in methods:
        if method not in rules:
            raise InputError(f'expected a method in {ROUTE_METHODS}, got {method!r}',
                             key='methods')
        schedule = baselines.sequential_schedule(method, tasks, rules[method](), dwell,
                                                 float(delays.sampling_time), retry_wait,
                                                 limit, robots)
        schedules[method] = schedule
        timelines = baselines.task_timelines(schedule, tasks)
        approaches[method] = tuple(baselines.timeline_approaches(timelines, safety_of, robots))
    return RouteComparison(tuple(tasks), schedules, approaches)


def route_comparison_json(comparison: RouteComparison) -> dict[str, Any]:
    """Return the routes run's ``baselines`` entry of routes_summary.json (plain types)."""
    entry: dict[str, Any] = {}
    for method, schedule in comparison.schedules.items():
        closest = comparison.closest(method)
        entry[method] = {
            'tasks': schedule.tasks, 'granted': len(schedule.grants),
            'complete': schedule.complete, 'note': schedule.note,
            'makespan': schedule.makespan, 'throughput_per_hour': schedule.throughput_per_hour,
            'wait_mean': schedule.wait_mean, 'wait_max': schedule.wait_max,
            'refusals': schedule.refusals,
            'min_distance': closest.distance if closest else None,
            'min_distance_pair': closest.label if closest else '',
            'min_distance_time': closest.time if closest else None,
            'pairs_below_safety': {p.label: {'min_distance': p.distance, 'time': p.time,
                                             'safety_distance': p.safety_distance}
                                   for p in comparison.closer_pairs(method)},
            'grants': [asdict(g) for g in schedule.grants]}
    return plain_json(entry)


def route_no_coordination_run(comparison: RouteComparison, period: float,
                              pairs_max: int = 12, method: str = 'none') -> NoCoordinationRun:
    """
    Return ``method``'s schedule as a :class:`NoCoordinationRun` for the baseline figure.

    The pairs closer than their safety distance, the closest first, at most ``pairs_max``
    (the closest pair when none is), their distances on the nominal timelines sampled
    every ``period``; ``closed_loop`` and ``nominal`` both hold those pairs' exact closest
    approaches on the nominal timelines (there is no closed loop of tasks given at run
    time).
    """
    pairs = sorted(comparison.closer_pairs(method), key=lambda p: p.distance)[:pairs_max]
    closest = comparison.closest(method)
    if not pairs and closest is not None:
        pairs = [closest]
    schedule = comparison.schedules[method]
    timelines = baselines.task_timelines(schedule, comparison.tasks)
    times, distances = baselines.timeline_distances(
        timelines, [(p.first, p.second) for p in pairs], period)
    starts = {f'{g.robot}#{g.task}': g.start for g in schedule.grants}
    return NoCoordinationRun(starts, times, tuple(p.label for p in pairs), distances,
                             tuple(pairs), tuple(pairs))
