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

Pure (no rclpy, no matplotlib). :mod:`~skidsync_ros.core.report.tables` and
:mod:`~skidsync_ros.core.report.figures` format and draw the results.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from skidsync_ros.core.io.bagio import plain_json
from skidsync_ros.core.io.delays import DelaysData
from skidsync_ros.core.io.scenario import Scenario
from skidsync_ros.core.online import baselines
from skidsync_ros.core.online.baselines import PairApproach, SafetyOf, Schedule
from skidsync_ros.core.online.scheduler import WindowsOf
from skidsync_ros.core.sim.closed_loop import FleetTrace, simulate_fleet

__all__ = ('NoCoordinationRun', 'RunComparison', 'stop_margin_of', 'fleet_zone_windows',
           'simulate_no_coordination',
           'compare_run', 'comparison_json', 'closer_runs', 'SCHEDULE_METHODS')

#: Schedule methods of a comparison, in the report's order (``granted``: the coordinator's).
SCHEDULE_METHODS = ('granted', 'hull', 'zones', 'none')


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
