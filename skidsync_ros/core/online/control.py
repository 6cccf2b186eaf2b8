"""
The tracker's control law: error, augmented state, du = K xi, saturation, motor speeds.

One :class:`TrackingController` runs on each robot. Given the timed reference granted by
the coordinator (a :class:`~skidsync_ros.core.common.trajectory.TimedTrajectory` and a start
time) and the measured pose, each control step

1. takes the reference position, the reference heading theta_D and the segment at
   ``tau = t - start`` (eqs. 16, 19-21); theta_D is the segment heading on straight
   stretches and the blended heading around waypoints
   (:meth:`~skidsync_ros.core.common.trajectory.TimedTrajectory.heading_and_rate_at`);
2. expresses the error in the frame L of that heading (eqs. 6-7):
   ``[ex, ey] = R(theta_D)' (p - p_ref)``, ``eth = wrap(theta - theta_D)``. On a straight
   stretch ``p_ref = q0 + vD t [cos, sin]``, so this is exactly ``q_L - q_D`` of the paper;
3. builds the augmented state ``xi = [e_k; u_{k-1}; ...; u_{k-Nbar}]`` (paper-notes 1),
   where ``u = du = u_hat - [vD, w_D]`` are the deviations of the commands sent before
   from the nominal command of their period. They are frame independent, so nothing is
   rotated when the reference heading turns;
4. applies the synthesised gain, ``du = K xi`` (eqs. 9-11: the synthesis absorbs the slip
   of eq. 5 and the channel delay, so the law itself has no slip estimate), and
   ``u_hat = [vD, w_D] + du`` with the feed-forward yaw rate w_D of filleted corners;
5. saturates ``u_hat`` to the Table I box (``speed_min <= v <= speed_max``,
   ``|w| <= yaw_rate_max``) and stores the *applied* deviation in the history;
6. converts ``u_hat`` into the motor speeds of eq. 3, ``rho = T^-1 u_hat``
   (:func:`skidsync_ros.core.common.model.motor_speeds`);
7. reports the normalised tube level ``xi' P xi / c(tau)`` (design.md, tube levels),
   which stays <= 1 while the guarantee of eq. 15 holds.

Departures from the printed paper and modelling choices:

- At departure the history is ``[-vD, 0]`` in every slot: before departure the robot was
  sent zero commands (``u_hat - [vD, 0] = [-vD, 0]``), which may still be in the channel
  for up to tau_max. The synthesis puts these departure states inside the level
  ``corner_level_max`` of the tube, from where the level contracts back to 1
  (:func:`skidsync_ros.core.offline.tube.departure_states`).
- Corners are filleted into arcs offline; along them the reference heading is blended and
  the law adds the feed-forward yaw rate: ``u_hat = [vD, w_D(tau)] + du``
  (:meth:`skidsync_ros.core.common.trajectory.TimedTrajectory.heading_and_rate_at`). The stored
  history holds ``u_hat - [vD, w_D]`` of each period.
- Missed departure (not in the paper): if the first control step at or after the granted
  start happens later than ``start + departure_tolerance``, the robot does not depart; the
  windows only hold for the granted start, so the tracker must ask for a new one.
- At the end of the timed reference (``tau >= duration``) the robot stops, even if it lags
  behind the goal; the post-arrival dwell of the windows is at the goal.
- Route mode (``plan_levels=True``): the robot has no route in the delays data (a tube
  file), so each plan comes with its own level schedule c(tau)
  (:func:`skidsync_ros.core.online.plans.plan_level_schedule`), looked up by the rule of
  :meth:`~skidsync_ros.core.io.delays.DelaysData.level_at` (:func:`schedule_level`).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
import math
from typing import Optional, Sequence

import numpy as np

from skidsync_ros.core.io.delays import DelaysData
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.common.model import motor_speeds
from skidsync_ros.core.common.orientation import yaw_of_quaternion
from skidsync_ros.core.common.trajectory import TimedTrajectory, rotation, wrap_angle

WAITING = 'waiting'
TRACKING = 'tracking'
ARRIVED = 'arrived'
MISSED_DEPARTURE = 'missed_departure'
STALE_ODOM = 'stale_odom'   # set by the tracker node, never by the controller
STATES = (WAITING, TRACKING, ARRIVED, MISSED_DEPARTURE, STALE_ODOM)

# Stamps have nanosecond resolution; comparisons of times allow for that rounding.
_TIME_EPS = 1e-9
# Relative tolerance on the planned speed of each segment against vD (nanosecond stamps
# and float rounding stay far below it; a plan timed for another speed does not).
_SPEED_RTOL = 1e-3


def saturate(v: float, w: float, speed_min: float, speed_max: float,
             yaw_rate_max: float) -> tuple[float, float]:
    """Clip a command to the Table I box: ``speed_min <= v <= speed_max``, ``|w| <= w_max``."""
    return (min(max(v, speed_min), speed_max), min(max(w, -yaw_rate_max), yaw_rate_max))


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """
    Yaw (rad, CCW about z, REP 103) of a quaternion; scale-invariant.

    The tracker node reads the odometry heading with it; the pure closed loop
    (:mod:`skidsync_ros.core.sim.closed_loop`) passes its poses through the same conversion.

    Raises
    ------
    InputError
        a zero or non-finite quaternion.

    """
    norm = x * x + y * y + z * z + w * w
    if not math.isfinite(norm) or norm <= 0.0:
        raise InputError(f'expected a non-zero finite orientation quaternion, got '
                         f'({x}, {y}, {z}, {w})')
    return yaw_of_quaternion(x, y, z, w)


def schedule_level(levels: np.ndarray, tau: float) -> float:
    """
    Return the level of a schedule (rows ``(t, c)``, piecewise constant) at time tau.

    The rule of :meth:`~skidsync_ros.core.io.delays.DelaysData.level_at`: the row of the
    last time at or before tau; before the first row, the first row's level.
    """
    row = int(np.searchsorted(levels[:, 0], tau, side='right')) - 1
    return float(levels[max(row, 0), 1])


def check_level_schedule(levels: np.ndarray) -> np.ndarray:
    """
    Return a level schedule as a float array, rows ``(t, c)``, checked.

    Raises
    ------
    InputError
        not an (n, 2) array with n >= 1, a non-finite entry, times that do not start at 0
            or do not increase strictly, or a level below 1 (the tube itself, xi' P xi <= 1,
            is the least a schedule guarantees).

    """
    table = np.asarray(levels, dtype=float)
    if table.ndim != 2 or table.shape[1] != 2 or len(table) < 1:
        raise InputError(f'expected a level schedule of rows (t, c), got shape {table.shape}',
                         key='tube_levels')
    if not np.all(np.isfinite(table)):
        raise InputError('expected finite times and levels', key='tube_levels')
    if table[0, 0] != 0.0 or np.any(np.diff(table[:, 0]) <= 0.0):
        raise InputError('expected times from 0 s, strictly increasing', key='tube_levels')
    if np.any(table[:, 1] < 1.0):
        raise InputError('expected levels >= 1', key='tube_levels')
    return table


def tracking_error(trajectory: TimedTrajectory, tau: float,
                   pose: Sequence[float]) -> tuple[np.ndarray, int]:
    """
    Error ``e = [ex, ey, eth]`` in the reference frame L at time tau after departure.

    Eqs. 6-7: ``[ex, ey] = R_E^L(theta_D) (p - p_ref)``, where ``R_E^L`` is the transpose of
    :func:`~skidsync_ros.core.common.trajectory.rotation`, and ``eth = wrap(theta - theta_D)``,
    with theta_D the (blended) reference heading of
    :meth:`~skidsync_ros.core.common.trajectory.TimedTrajectory.reference_at`: the segment
    heading on straight stretches. Before departure the reference is the start, after
    arrival the goal.

    Returns
    -------
        The error (3,) and the index of the active segment.

    """
    reference, heading, segment = trajectory.reference_at(tau)
    offset = rotation(heading).T @ (np.asarray(pose[:2], dtype=float) - reference)
    return (np.array([offset[0], offset[1], wrap_angle(float(pose[2]) - heading)]),
            segment)


def trajectory_from_stamps(positions: Sequence[Sequence[float]],
                           times: Sequence[float],
                           nominal_speed: Optional[float] = None) -> TimedTrajectory:
    """
    Build the timed reference of a plan from its pose positions and stamp times.

    ``times`` are the pose stamps minus the granted start (seconds); the first must be 0
    (to within a nanosecond) and they must increase strictly. Segments of zero length are
    refused (their heading is undefined). With ``nominal_speed``, each segment must be
    timed for travel at vD (relative tolerance 1e-3): the tube and the windows hold only
    for that speed.

    Raises
    ------
    InputError
        a precise message naming the offending pose.

    """
    points = np.asarray(positions, dtype=float)
    stamps = np.asarray(times, dtype=float)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) < 2:
        raise InputError(f'plan: expected at least two poses, got {len(points)}')
    if stamps.shape != (len(points),):
        raise InputError(f'plan: expected one time per pose, got {stamps.size} times for '
                         f'{len(points)} poses')
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(stamps))):
        raise InputError('plan: expected finite positions and stamps')
    if abs(stamps[0]) > _TIME_EPS:
        raise InputError(f'plan: expected the first pose stamp to equal header.stamp, '
                         f'it is {stamps[0]:+.9f} s off')
    stamps = stamps.copy()
    stamps[0] = 0.0
    durations = np.diff(stamps)
    lengths = np.linalg.norm(np.diff(points, axis=0), axis=1)
    for index, (duration, length) in enumerate(zip(durations, lengths)):
        if duration <= 0:
            raise InputError(f'plan: expected strictly increasing stamps, pose {index + 1} '
                             f'is {duration:+.9f} s after pose {index}')
        if length <= 0:
            raise InputError(f'plan: pose {index + 1} repeats pose {index}; expected '
                             'segments of positive length')
        if nominal_speed is not None:
            speed = length / duration
            if abs(speed - nominal_speed) > _SPEED_RTOL * nominal_speed:
                raise InputError(f'plan: segment {index} is timed for {speed:.6f} m/s, '
                                 f'expected the nominal speed {nominal_speed} m/s')
    deltas = np.diff(points, axis=0)
    return TimedTrajectory(points.copy(), stamps, np.arctan2(deltas[:, 1], deltas[:, 0]))


@dataclass(frozen=True)
class ControlOutput:
    """
    The result of one control step.

    Attributes
    ----------
    v
        forward speed command u_hat[0], m/s (saturated).
    w
        yaw-rate command u_hat[1], rad/s (saturated).
    error
        ``(ex, ey, eth)`` in the reference frame (m, m, rad); zeros without a plan.
    segment
        active segment index; -1 without a plan.
    tube_level
        ``xi' P xi / c(tau)``; NaN without a plan.
    motor_speeds
        ``(rho_r, rho_l)`` of eq. 3, rad/s.
    state
        one of waiting, tracking, arrived, missed_departure.
    tau
        time since the granted start, s; NaN without a plan.

    """

    v: float
    w: float
    error: tuple[float, float, float]
    segment: int
    tube_level: float
    motor_speeds: tuple[float, float]
    state: str
    tau: float

    @property
    def progress_lag(self) -> float:
        """How far behind the timed reference the robot is along the track: ``-ex``, m."""
        return -self.error[0]

    @property
    def has_reference(self) -> bool:
        """Return True when the step was computed against a plan."""
        return self.segment >= 0


class TrackingController:
    """
    The per-robot tracking law of eqs. 3, 6-8 with the synthesised gain K.

    Build it from the delays data, give it a timed reference with :meth:`set_reference`,
    then call :meth:`step` once per control period with the measurement time and pose.
    """

    def __init__(self, data: DelaysData, robot: str, departure_tolerance: float = 1.0, *,
                 plan_levels: bool = False) -> None:
        """
        Take K, P, vD, the limits, R and G from the delays data.

        With ``plan_levels`` (route mode) the data is a tube file: ``robot`` need not be
        one of its robots, and every :meth:`set_reference` gives the plan's level schedule.

        Raises
        ------
        InputError
            unknown robot (without ``plan_levels``), or a departure tolerance that is not
                >= 0.

        """
        self._plan_levels = bool(plan_levels)
        self._levels: Optional[np.ndarray] = None
        if not self._plan_levels and robot not in data.robots:
            raise InputError(f'unknown robot; the delays file lists {list(data.robots)}',
                             robot=robot, key='robot_name')
        self._data = data
        self._robot = robot
        # Plain floats read once: step() runs every period, and DelaysData's attribute
        # access checks each field (mixed fleets).
        self._nominal_speed = float(data.nominal_speed)
        self._speed_box = (float(data.speed_min), float(data.speed_max),
                           float(data.yaw_rate_max))
        self._gear = (float(data.gear_radius), float(data.track_gauge))
        #: The robot's level schedule of the delays data as (times, levels) lists, and the
        #: array they were read from (read again when the data holds another one).
        self._level_table: tuple[list[float], list[float]] = ([], [])
        self._level_source: Optional[np.ndarray] = None
        self._gain = np.asarray(data.tube.gain, dtype=float)
        self._shape = np.asarray(data.tube.shape_matrix, dtype=float)
        self._steps = int(data.delay_steps)
        if self._gain.shape != (2, 3 + 2 * self._steps):
            raise InputError(f'expected K of shape (2, {3 + 2 * self._steps}), got '
                             f'{self._gain.shape}', key='tube.K')
        self._history = np.zeros((self._steps, 2))     # row 0 is u_{k-1}
        self._departure_tolerance = 0.0
        self.departure_tolerance = departure_tolerance
        self._trajectory: Optional[TimedTrajectory] = None
        self._start = math.nan
        self._departed = False
        self._missed = False

    @property
    def robot(self) -> str:
        """Return the robot this controller drives."""
        return self._robot

    @property
    def departure_tolerance(self) -> float:
        """Largest admissible lateness of the first step after the start, s."""
        return self._departure_tolerance

    @departure_tolerance.setter
    def departure_tolerance(self, value: float) -> None:
        value = float(value)
        if not (math.isfinite(value) and value >= 0):
            raise InputError(f'expected departure_tolerance >= 0 s, got {value}',
                             key='departure_tolerance')
        self._departure_tolerance = value

    @property
    def trajectory(self) -> Optional[TimedTrajectory]:
        """Return the current timed reference, None before a plan."""
        return self._trajectory

    @property
    def start_time(self) -> float:
        """Return the granted start (s, same clock as the step times); NaN before a plan."""
        return self._start

    @property
    def departed(self) -> bool:
        """Return True once the robot departed on the current plan (until the next one)."""
        return self._departed

    @property
    def departure_time(self) -> float:
        """Return the time of the departure step (s), NaN before departure or a plan."""
        return self._start if self._departed else math.nan

    @property
    def history(self) -> np.ndarray:
        """Copy of the stored applied deviations, row 0 = ``u_{k-1}``."""
        return self._history.copy()

    def set_reference(self, trajectory: TimedTrajectory, start_time: float,
                      levels: Optional[np.ndarray] = None) -> None:
        """
        Follow ``trajectory`` departing at ``start_time``; resets history and state.

        ``levels`` is the plan's level schedule, rows ``(tau, c)`` (required with
        ``plan_levels``; otherwise, when given, it replaces the delays data's schedule of
        the robot for this plan).

        Raises
        ------
        InputError
            a non-finite start time, a bad schedule (:func:`check_level_schedule`), or
                none with ``plan_levels``.

        """
        if not math.isfinite(start_time):
            raise InputError(f'expected a finite start time, got {start_time}')
        if levels is None and self._plan_levels:
            raise InputError('expected the plan\'s level schedule (route mode: the robot has '
                             'none in the tube file)', key='tube_levels', robot=self._robot)
        self._levels = None if levels is None else check_level_schedule(levels)
        self._trajectory = trajectory
        self._start = float(start_time)
        self._reset_history()
        self._departed = False
        self._missed = False

    def clear_reference(self) -> None:
        """Forget the plan: the robot holds still until the next one."""
        self._trajectory = None
        self._levels = None
        self._start = math.nan
        self._reset_history()
        self._departed = False
        self._missed = False

    def _reset_history(self) -> None:
        """Fill the history with the commands sent before departure: ``du = [-vD, 0]``."""
        self._history[:] = 0.0
        self._history[:, 0] = -self._nominal_speed

    def augmented_state(self, error: Sequence[float]) -> np.ndarray:
        """``xi = [e; u_{k-1}; ...; u_{k-Nbar}]`` with the stored history (paper-notes 1)."""
        return np.concatenate([np.asarray(error, dtype=float), self._history.ravel()])

    def _output(self, v: float, w: float, error: np.ndarray, segment: int, level: float,
                state: str, tau: float) -> ControlOutput:
        rho = motor_speeds((v, w), *self._gear)
        return ControlOutput(float(v), float(w), (float(error[0]), float(error[1]),
                                                  float(error[2])),
                             int(segment), float(level), (float(rho[0]), float(rho[1])),
                             state, float(tau))

    def level_at(self, tau: float) -> float:
        """
        Return the scheduled level c(tau) of the plan held: its own schedule, if given.

        Without one, the delays data's schedule of the robot; NaN in route mode without
        a plan.
        """
        if self._levels is not None:
            return schedule_level(self._levels, tau)
        if self._plan_levels:
            return math.nan
        if tau != tau:                 # NaN: numpy's answer, as DelaysData.level_at gives it
            return self._data.level_at(self._robot, tau)
        # DelaysData.level_at's rule (the row of the last time <= tau, else the first) by a
        # bisection on plain floats: the same comparisons, without numpy per step.
        table = self._data.tube_levels[self._robot]
        if table is not self._level_source:
            self._level_source = table
            self._level_table = (table[:, 0].tolist(), table[:, 1].tolist())
        times, levels = self._level_table
        return float(levels[max(bisect.bisect_right(times, tau) - 1, 0)])

    def _level(self, xi: np.ndarray, tau: float) -> float:
        return float(xi @ self._shape @ xi) / self.level_at(tau)

    def step(self, t: float, pose: Sequence[float]) -> ControlOutput:
        """
        One control period at measurement time t (s) with pose ``(x, y, theta)``.

        Raises
        ------
        InputError
            a non-finite time or pose.

        """
        if not math.isfinite(t):
            raise InputError(f'expected a finite measurement time, got {t}')
        pose_array = np.asarray(pose, dtype=float)
        if pose_array.shape != (3,) or not (math.isfinite(pose_array[0])
                                            and math.isfinite(pose_array[1])
                                            and math.isfinite(pose_array[2])):
            raise InputError(f'expected a finite pose (x, y, theta), got {list(pose)}')
        if self._trajectory is None:
            return self._output(0.0, 0.0, np.zeros(3), -1, math.nan, WAITING, math.nan)
        tau = t - self._start
        error, segment = tracking_error(self._trajectory, tau, pose_array)
        if not self._departed and not self._missed and tau >= -_TIME_EPS:
            if tau > self._departure_tolerance + _TIME_EPS:
                self._missed = True
            else:
                # The reference starts at the actual departure step, at most the departure
                # tolerance after the grant: the first sample is then exactly at tau = 0
                # (the departure states of the tube), and the offsets to the other robots
                # are off by at most the tolerance, by which the windows were widened.
                self._departed = True
                self._reset_history()
                self._start = float(t)
                tau = 0.0
                error, segment = tracking_error(self._trajectory, tau, pose_array)
        xi = self.augmented_state(error)
        level = self._level(xi, tau)
        if self._missed:
            return self._output(0.0, 0.0, error, segment, level, MISSED_DEPARTURE, tau)
        if not self._departed:
            return self._output(0.0, 0.0, error, segment, level, WAITING, tau)
        if tau >= self._trajectory.duration:
            return self._output(0.0, 0.0, error, segment, level, ARRIVED, tau)
        du = self._gain @ xi
        _, feed_forward = self._trajectory.heading_and_rate_at(tau)
        v, w = saturate(self._nominal_speed + float(du[0]), feed_forward + float(du[1]),
                        *self._speed_box)
        if self._steps:
            self._history[1:] = self._history[:-1]
            self._history[0] = (v - self._nominal_speed, w - feed_forward)
        return self._output(v, w, error, segment, level, TRACKING, tau)
