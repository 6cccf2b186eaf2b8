"""
Closed-loop runs without ROS: the fleet physics and the tracking law, period by period.

This is the closed-loop check of the tube on the nonlinear model (eqs. 1-5) with
time-varying slip, a random control-channel delay and odometry noise (paper-notes 2,
"also run the nonlinear model in closed loop"). It runs exactly the code paths of the
nodes in lockstep (docs/design.md, Lockstep), in the same order and with the same
arithmetic, so that a ROS run with the same seed and the same grants reproduces it bit
for bit:

* the simulation node's step: at ``t_k = k * Ts`` (integer nanoseconds, ``Ts`` rounded to
  the nanosecond) it integrates :class:`~skidsync_ros.core.sim.physics.FleetSimulator` to
  ``t_k`` and publishes every robot's odometry (``measured_pose``) and true pose;
* the tracker node's answer: the odometry heading goes through a quaternion and back
  (:func:`~skidsync_ros.core.online.control.yaw_from_quaternion`), the
  :class:`~skidsync_ros.core.online.control.TrackingController` steps at the odometry stamp, and
  its command is received by the simulator at ``t_k`` (taking effect at ``t_k + tau_k``).
  Every robot answers every period, zero commands included;
* the plan as the coordinator stamps it: waypoint k at ``round((start + t_k) * 1e9)`` ns,
  rebuilt by the tracker with :func:`~skidsync_ros.core.online.control.trajectory_from_stamps`
  (:func:`granted_trajectory`);
* the monitor's distances (:func:`~skidsync_ros.core.online.monitoring.pairwise_distances` on
  the true positions of the same instant).

Besides what the nodes publish, each period records the TRUE tracking error (the error of
the true pose, not of the odometry) and the tube level of the TRUE augmented state
``xi = [e_true; u_{k-1}; ...; u_{k-Nbar}]`` (the controller's stored history),
normalised by the level schedule ``c(tau)`` of the delays file: the tube guarantees
``xi' P xi <= c(tau)`` for it (:mod:`skidsync_ros.core.common.model`: the synthesis covers the
odometry noise as an input disturbance, so the tube is a set of the true state).

Pure: this module never imports rclpy.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Any, Mapping, Optional

import numpy as np

from skidsync_ros.core.online.control import (TRACKING, TrackingController, tracking_error,
                                              trajectory_from_stamps, yaw_from_quaternion, WAITING)
from skidsync_ros.core.io.delays import DelaysData
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.online.monitoring import minimum_distance, pairwise_distances
from skidsync_ros.core.sim.physics import FleetSimulator
from skidsync_ros.core.io.scenario import Scenario
from skidsync_ros.core.io.schema import SchemaReader
from skidsync_ros.core.common.trajectory import TimedTrajectory

#: Default run length after the last arrival, seconds: the stale commands of the channel
#: (tau_max) have long been applied by then.
DEFAULT_TAIL = 2.0
#: Checks of the arguments (no file: the errors name the argument).
_INPUTS = SchemaReader()


def seconds_to_nanoseconds(seconds: float) -> int:
    """Round a time to integer nanoseconds, as the coordinator stamps its plans."""
    return int(round(float(seconds) * 1e9))


def granted_trajectory(trajectory: TimedTrajectory, start_time: float,
                       nominal_speed: Optional[float] = None
                       ) -> tuple[TimedTrajectory, float]:
    """
    Rebuild the timed reference and start of a granted plan, as the tracker does.

    The coordinator stamps the plan with ``start`` and waypoint k with ``start + t_k``,
    each rounded to the nanosecond; the tracker takes ``start_ns * 1e-9`` as the start and
    the stamp differences as the waypoint times.

    Returns
    -------
        The timed reference and the start time (s).

    Raises
    ------
    InputError
        a plan the tracker would refuse (see ``trajectory_from_stamps``).

    """
    start_ns = seconds_to_nanoseconds(start_time)
    offsets = [seconds_to_nanoseconds(start_time + float(t)) - start_ns
               for t in trajectory.times]
    positions = [(float(x), float(y)) for x, y in trajectory.waypoints]
    rebuilt = trajectory_from_stamps(positions, [dt * 1e-9 for dt in offsets], nominal_speed)
    return rebuilt, start_ns * 1e-9


def odometry_yaw(theta: float) -> float:
    """Return the heading as the tracker reads it from the simulator's quaternion."""
    return yaw_from_quaternion(0.0, 0.0, math.sin(0.5 * theta), math.cos(0.5 * theta))


@dataclass(frozen=True)
class ClosedLoopTrace:
    """
    One robot's closed-loop run, one row per control period ``t_k``.

    Attributes
    ----------
    robot
        the robot's name.
    start_time
        the granted start as the tracker's plan holds it, s.
    times
        (n,) sim times t_k, s.
    true_poses
        (n, 3) true pose [x, y, theta] at t_k (what ``/<robot>/pose`` carries).
    measured_poses
        (n, 3) odometry at t_k, heading as the tracker reads it.
    true_errors
        (n, 3) error of the true pose in the reference frame; NaN without a
            plan.
    measured_errors
        (n, 3) the controller's error (of the odometry); zeros without a
            plan.
    true_levels
        (n,) ``xi' P xi / c(tau)`` of the true augmented state; NaN without a
            plan.
    tube_levels
        (n,) the level the tracker publishes (measured state); NaN without a
            plan.
    commands
        (n, 2) the command [v, w] sent at t_k (saturated to Table I).
    applied
        (n, 2) the robot's actual [v, w] at t_k (delayed command through eq. 5).
    taus
        (n,) time since the start, s; NaN without a plan.
    states
        the controller state of each period.

    """

    robot: str
    start_time: float
    times: np.ndarray
    true_poses: np.ndarray
    measured_poses: np.ndarray
    true_errors: np.ndarray
    measured_errors: np.ndarray
    true_levels: np.ndarray
    tube_levels: np.ndarray
    commands: np.ndarray
    applied: np.ndarray
    taus: np.ndarray
    states: tuple[str, ...]

    def mask(self, *states: str) -> np.ndarray:
        """Boolean mask of the periods whose state is one of ``states``."""
        return np.array([state in states for state in self.states], dtype=bool)

    @property
    def guaranteed(self) -> np.ndarray:
        """Periods covered by the tube guarantee: a plan is held, waiting or tracking."""
        return self.mask(WAITING, TRACKING) & np.isfinite(self.taus)

    @property
    def tracking(self) -> np.ndarray:
        """Periods in which the robot tracks its reference."""
        return self.mask(TRACKING)

    @property
    def departure_time(self) -> float:
        """
        Sim time of the first tracking period (the actual departure), s; NaN if none.

        The tracker departs at its first step at or after the granted start and times its
        reference from there (:class:`~skidsync_ros.core.online.control.TrackingController`).
        """
        indices = np.flatnonzero(self.tracking)
        return float(self.times[indices[0]]) if indices.size else math.nan


@dataclass(frozen=True)
class FleetTrace:
    """
    A closed-loop run of several robots on one time axis.

    Attributes
    ----------
    times
        (n,) sim times t_k, s.
    robots
        the simulated robots, in the order of the delays file.
    traces
        robot -> its :class:`ClosedLoopTrace`.
    labels
        pair labels ``robotA-robotB`` (the monitor's ``/distances`` layout).
    distances
        (n, pairs) centre distances of the true positions at t_k.

    """

    times: np.ndarray
    robots: tuple[str, ...]
    traces: dict[str, ClosedLoopTrace]
    labels: tuple[str, ...]
    distances: np.ndarray

    @property
    def min_distances(self) -> np.ndarray:
        """(n,) smallest pair distance at each t_k (the monitor's ``/min_distance``)."""
        return np.array([minimum_distance(row) for row in self.distances])

    @property
    def min_distance(self) -> float:
        """Smallest pair distance over the run (+inf for one robot)."""
        return float(self.min_distances.min()) if len(self.times) else math.inf


class _Recorder:
    """Row buffers of one robot's trace."""

    def __init__(self) -> None:
        self.rows: dict[str, list] = {key: [] for key in (
            'true_poses', 'measured_poses', 'true_errors', 'measured_errors', 'true_levels',
            'tube_levels', 'commands', 'applied', 'taus', 'states')}

    def add(self, **values: object) -> None:
        for key, value in values.items():
            self.rows[key].append(value)

    def trace(self, robot: str, start: float, times: np.ndarray) -> ClosedLoopTrace:
        rows = self.rows
        return ClosedLoopTrace(
            robot=robot, start_time=start, times=times,
            true_poses=np.array(rows['true_poses'], dtype=float).reshape(-1, 3),
            measured_poses=np.array(rows['measured_poses'], dtype=float).reshape(-1, 3),
            true_errors=np.array(rows['true_errors'], dtype=float).reshape(-1, 3),
            measured_errors=np.array(rows['measured_errors'], dtype=float).reshape(-1, 3),
            true_levels=np.array(rows['true_levels'], dtype=float),
            tube_levels=np.array(rows['tube_levels'], dtype=float),
            commands=np.array(rows['commands'], dtype=float).reshape(-1, 2),
            applied=np.array(rows['applied'], dtype=float).reshape(-1, 2),
            taus=np.array(rows['taus'], dtype=float),
            states=tuple(rows['states']))


def _check_times(name: str, values: Mapping[str, float], delays: DelaysData) -> None:
    for robot, value in values.items():
        if robot not in delays.robots:
            raise InputError(f'unknown robot; the delays file lists {list(delays.robots)}',
                             key=name, robot=robot)
        _INPUTS.number(value, name, nonnegative=True, expected='a finite time >= 0 s',
                       robot=robot)


def simulate_fleet(delays: DelaysData, scenario: Scenario, starts: Mapping[str, float],
                   seed: int, slip_mode: str = 'random', delay_mode: str = 'random',
                   duration: Optional[float] = None, *, physics_step: float = 0.01,
                   departure_tolerance: Optional[float] = None,
                   plan_times: Optional[Mapping[str, float]] = None,
                   references: Optional[Mapping[str, tuple[TimedTrajectory, float]]] = None
                   ) -> FleetTrace:
    """
    Run the robots of ``starts`` in closed loop from sim time 0 (see module docstring).

    Parameters
    ----------
    delays
        the offline phase's output (gain, P, level schedules, references).
    scenario
        the scenario of the physics (geometry, delay, noise, slip areas).
    starts
        robot -> granted start, s of sim time (>= 0); only these are simulated.
    seed
        the simulation seed (:class:`~skidsync_ros.core.sim.physics.FleetSimulator`).
    slip_mode
        ``'random'`` or ``'extreme'``.
    delay_mode
        ``'random'`` or ``'max'``.
    duration
        sim time of the last period, s; default: the last arrival plus
            :data:`DEFAULT_TAIL`.
    physics_step
        the simulator's slip sampling step, s.
    departure_tolerance
        the trackers' departure tolerance, s; default: the delays
            file's (the tracker node's parameter of that name comes from the file too).
    plan_times
        robot -> sim time from which its tracker holds the plan (a grant
            during the run); default: from the beginning. Before it the tracker has no
            plan and answers zero commands.
    references : optional
        robot -> (timed reference, start) exactly as its tracker rebuilt them
            from the plan message (replaying a ROS run); default:
            :func:`granted_trajectory` of the delays file's reference and ``starts``.

    Raises
    ------
    InputError
        an unknown robot, a bad time, mode or seed.

    """
    _check_times('starts', starts, delays)
    plan_times = dict(plan_times or {})
    _check_times('plan_times', plan_times, delays)
    if not starts:
        raise InputError('expected at least one robot to simulate', key='starts')
    robots = tuple(robot for robot in delays.robots if robot in starts)
    simulator = FleetSimulator(scenario, delays.trajectories, seed, slip_mode=slip_mode,
                               delay_mode=delay_mode, physics_step=physics_step,
                               robots=list(robots))
    if departure_tolerance is None:
        departure_tolerance = delays.departure_tolerance
    controllers: dict[str, TrackingController] = {}
    plans: dict[str, tuple[TimedTrajectory, float]] = {}
    for robot in robots:
        controllers[robot] = TrackingController(delays, robot, departure_tolerance)
        if references is not None and robot in references:
            plans[robot] = references[robot]
        else:
            plans[robot] = granted_trajectory(delays.trajectories[robot], starts[robot],
                                              delays.nominal_speed)
    plan_ns = {robot: seconds_to_nanoseconds(plan_times.get(robot, 0.0)) for robot in robots}
    if duration is None:
        duration = max(plans[robot][1] + plans[robot][0].duration for robot in robots) \
            + DEFAULT_TAIL
    _INPUTS.number(duration, 'duration', nonnegative=True, expected='a duration >= 0 s')
    period_ns = seconds_to_nanoseconds(delays.sampling_time)
    steps = int(math.ceil(seconds_to_nanoseconds(duration) / period_ns))
    shape = np.asarray(delays.tube.shape_matrix, dtype=float)
    recorders = {robot: _Recorder() for robot in robots}
    labels: list[str] = []
    distances: list[np.ndarray] = []
    times = []
    for k in range(steps + 1):
        t_ns = k * period_ns
        t = t_ns * 1e-9
        if k:
            simulator.step_to(t)
        times.append(t)
        positions = {}
        for robot in robots:
            controller = controllers[robot]
            if controller.trajectory is None and t_ns >= plan_ns[robot]:
                controller.set_reference(*plans[robot])
            measured = simulator.measured_pose(robot)
            true = simulator.true_pose(robot)
            applied = simulator.applied_velocity(robot)
            pose = (float(measured[0]), float(measured[1]), odometry_yaw(float(measured[2])))
            history = controller.history
            out = controller.step(t, pose)
            if out.has_reference:
                error, _ = tracking_error(controller.trajectory, out.tau, true)
                xi = np.concatenate([error, history.ravel()])
                level = float(xi @ shape @ xi) / delays.level_at(robot, out.tau)
            else:
                error, level = np.full(3, math.nan), math.nan
            simulator.command(robot, out.v, out.w)
            recorders[robot].add(true_poses=true, measured_poses=pose, true_errors=error,
                                 measured_errors=out.error, true_levels=level,
                                 tube_levels=out.tube_level, commands=(out.v, out.w),
                                 applied=applied, taus=out.tau, states=out.state)
            positions[robot] = true[:2]
        labels, row = pairwise_distances(positions, robots)
        distances.append(row)
    time_axis = np.array(times)
    traces = {robot: recorders[robot].trace(robot, plans[robot][1], time_axis)
              for robot in robots}
    return FleetTrace(times=time_axis, robots=robots, traces=traces, labels=tuple(labels),
                      distances=np.array(distances, dtype=float).reshape(len(times), -1))


def simulate_robot(delays: DelaysData, scenario: Scenario, robot: str, start_time: float,
                   seed: int, slip_mode: str = 'random', delay_mode: str = 'random',
                   duration: Optional[float] = None, **options: Any) -> ClosedLoopTrace:
    """
    Run one robot in closed loop departing at ``start_time`` (see :func:`simulate_fleet`).

    The robot's random streams depend only on the seed and its name, so its run is the same
    as in a fleet run with the same seed and start.
    """
    run = simulate_fleet(delays, scenario, {robot: start_time}, seed, slip_mode, delay_mode,
                         duration, **options)
    return run.traces[robot]
