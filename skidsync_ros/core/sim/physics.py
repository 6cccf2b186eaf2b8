"""
Fleet simulation physics: skid-steer kinematics with slip, delayed commands, odometry noise.

Pure Python and numpy: this module never imports rclpy or message types. The simulation
node (``nodes/simulation.py``) only converts its inputs and outputs to messages.

Model (paper Sect. II and IV, paper-notes 1 and 5):

* Kinematics (eqs. 1, 4): ``x' = v cos(theta)``, ``y' = v sin(theta)``, ``theta' = w``.
* Sliding coefficients (eqs. 2-3, 5): the tracker's desired velocities ``u_hat`` become motor
  speeds ``rho = T^-1 u_hat`` (eq. 3), and the robot moves with
  ``u = T diag(mu_r, mu_l) T^-1 u_hat`` (eq. 5), ``T = [[R/2, R/2], [R/G, -R/G]]``.
  Multiplied out (paper-notes 1) the gear radius R cancels:
  ``u = [[(mu_r+mu_l)/2, G(mu_r-mu_l)/4], [(mu_r-mu_l)/G, (mu_r+mu_l)/2]] u_hat``.
* The floor (Sect. IV: "an indoor space with three distinct areas"): each area of the
  scenario has nominal coefficients per track and a variation amplitude; inside the area a
  coefficient varies in time within ``[nominal - variation, nominal + variation]``. Outside
  every area it is ``default_mu +- default_variation``. Mode ``'random'``: piecewise linear
  between seeded random knots spaced ``slip_variation_period`` apart. Mode ``'extreme'``
  (the Monte Carlo worst case): bang-bang between the band edges, switching at seeded random
  times. One process per area and per track, shared by every robot on that area (it is a
  property of the floor); the two tracks are independent.
* Control-chain delay (Table I, ``tau in [0, 0.4] s``): a command received at ``t_k`` takes
  effect at ``t_k + tau_k``, ``tau_k ~ U[0, max_delay]`` (mode ``'random'``) or
  ``tau_k = max_delay`` (mode ``'max'``). The actuator applies the newest command (highest
  sequence number) that has arrived; a command overtaken by a newer one is dropped, so an
  out-of-order arrival never reverts to an older command. Before any command the robot
  stands still.
* Odometry: the true pose plus noise uniform in the box ``[-noise_xy, noise_xy]^2 x
  [-noise_theta, noise_theta]`` (the box the tube synthesis assumed).
* Initial pose: the first waypoint plus an error uniform in the scenario's ``initial_error``
  box, in the first segment's frame L (eqs. 6-7): ``ex`` along the segment, ``ey`` to its
  left, heading ``theta_0 + eth``.

Integration is exact: between events the commanded velocity and the coefficients are
constant and the unicycle moves on a circular arc. The coefficients are sampled (zero-order
hold) on an absolute grid of ``physics_step`` seconds at the robot's pose at the grid point,
and every command arrival is an exact breakpoint, so the result does not depend on how
``step_to`` calls split the time axis (up to rounding).

Departure from the printed paper: the paper does not say how the coefficients vary; the two
processes above are our documented choice (paper-notes 5).

Determinism: every random stream has its own ``numpy.random.Generator``, derived from the
seed and a label (robot name and purpose, or area name and track), so the same seed gives
identical trajectories, and adding a robot does not change the other robots' streams.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field
import hashlib
import math
from typing import Mapping, Optional, Sequence

import numpy as np

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.io.scenario import Scenario
from skidsync_ros.core.common.trajectory import TimedTrajectory, rotation, wrap_angle

SLIP_MODES = ('random', 'extreme')
DELAY_MODES = ('random', 'max')

#: Tolerance for comparing times (seconds): far below any physics step.
TIME_EPS = 1e-9


# --------------------------------------------------------------------------------------------
# Kinematics (eqs. 1-5)
# --------------------------------------------------------------------------------------------

def applied_velocity(v_hat: float, w_hat: float, mu_right: float, mu_left: float,
                     track_gauge: float) -> tuple[float, float]:
    """Return the [v, w] that the tracks produce for the desired [v_hat, w_hat] (eq. 5)."""
    mean = 0.5 * (mu_right + mu_left)
    diff = mu_right - mu_left
    return (mean * v_hat + track_gauge * diff * w_hat / 4.0,
            diff * v_hat / track_gauge + mean * w_hat)


def integrate_arc(x: float, y: float, theta: float, v: float, w: float,
                  h: float) -> tuple[float, float, float]:
    """
    Integrate eq. 1 exactly over ``h`` seconds for constant [v, w] (a circular arc).

    ``x(h) = x + v h sinc(w h / 2) cos(theta + w h / 2)`` and the same with sin for y;
    the form is exact for every w, including w = 0 (a straight line).
    """
    half = 0.5 * w * h
    chord = v * h * (math.sin(half) / half if abs(half) > 1e-9 else 1.0 - half * half / 6.0)
    mid = theta + half
    return x + chord * math.cos(mid), y + chord * math.sin(mid), theta + w * h


# --------------------------------------------------------------------------------------------
# Random streams
# --------------------------------------------------------------------------------------------

def stream(seed: int, *labels: str) -> np.random.Generator:
    """Return the generator of ``(seed, labels)``, independent of every other label."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f'expected a seed that is an integer >= 0, got {seed!r}', key='seed')
    digest = hashlib.sha256('\0'.join(labels).encode('utf-8')).digest()
    key = tuple(int.from_bytes(digest[i:i + 4], 'little') for i in range(0, 16, 4))
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=key))


# --------------------------------------------------------------------------------------------
# Slip processes and the floor
# --------------------------------------------------------------------------------------------

class SlipProcess:
    """
    One track's sliding coefficient on one area, a seeded function of time.

    ``'random'``: linear between knots at ``t = k * period``, knot values uniform in
    ``[nominal - variation, nominal + variation]``. ``'extreme'``: the band edges, starting
    at a random edge and switching at random times, the dwell on an edge uniform in
    ``[period / 2, 3 period / 2]``. Knots and switching times are drawn lazily in order, so
    the value at t does not depend on the order of queries.
    """

    def __init__(self, nominal: float, variation: float, period: float, mode: str,
                 rng: np.random.Generator) -> None:
        """Build the process of ``nominal +- variation`` drawing from ``rng``."""
        if mode not in SLIP_MODES:
            raise InputError(f'expected slip mode one of {SLIP_MODES}, got {mode!r}',
                             key='slip_mode')
        if not period > 0.0:
            raise InputError(f'expected a slip variation period > 0, got {period!r}')
        self.low = float(nominal) - float(variation)
        self.high = float(nominal) + float(variation)
        self.period = float(period)
        self.mode = mode
        self._rng = rng
        self._knots: list[float] = []       # 'random': value at k * period
        self._switch: list[float] = [0.0]   # 'extreme': times at which the level flips
        self._first_high = bool(rng.random() < 0.5) if mode == 'extreme' else False

    def _knot(self, index: int) -> float:
        while len(self._knots) <= index:
            self._knots.append(float(self._rng.uniform(self.low, self.high)))
        return self._knots[index]

    def value(self, t: float) -> float:
        """Return the coefficient at time ``t >= 0`` seconds."""
        if self.high == self.low:
            return self.low
        t = max(float(t), 0.0)
        if self.mode == 'random':
            index = int(math.floor(t / self.period))
            fraction = t / self.period - index
            a, b = self._knot(index), self._knot(index + 1)
            return a + min(max(fraction, 0.0), 1.0) * (b - a)
        while self._switch[-1] <= t:
            self._switch.append(self._switch[-1]
                                + float(self._rng.uniform(0.5, 1.5)) * self.period)
        flips = bisect.bisect_right(self._switch, t) - 1
        high = self._first_high ^ bool(flips % 2)
        return self.high if high else self.low


def point_in_polygon(x: float, y: float, polygon: Sequence[Sequence[float]]) -> bool:
    """Tell whether (x, y) is inside the closed polygon (even-odd ray casting)."""
    inside = False
    count = len(polygon)
    x1, y1 = polygon[count - 1]
    for x2, y2 in polygon:
        if (y1 > y) != (y2 > y):
            crossing = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
            if x < crossing:
                inside = not inside
        x1, y1 = x2, y2
    return inside


@dataclass(frozen=True)
class _AreaModel:
    name: str
    polygon: tuple[tuple[float, float], ...]
    box: tuple[float, float, float, float]
    right: SlipProcess
    left: SlipProcess


class SlipField:
    """
    The floor of the scenario: slip areas with time-varying coefficients (Sect. IV).

    A point belongs to the first area (scenario order) whose polygon contains it; a point in
    no area gets the default coefficients. The mu of area ``a``, track ``s`` comes from the
    stream ``(seed, 'slip', a, s)``; the default's from ``(seed, 'slip-default', s)``.
    """

    DEFAULT = ''

    def __init__(self, scenario: Scenario, seed: int, mode: str = 'random') -> None:
        """Build one process per area and track from the scenario's environment."""
        env = scenario.environment
        period = env.slip_variation_period
        self.mode = mode
        areas = []
        for area in env.areas:
            polygon = tuple((float(px), float(py)) for px, py in np.asarray(area.polygon))
            xs = [p[0] for p in polygon]
            ys = [p[1] for p in polygon]
            areas.append(_AreaModel(
                name=area.name, polygon=polygon, box=(min(xs), min(ys), max(xs), max(ys)),
                right=SlipProcess(area.mu_right, area.variation, period, mode,
                                  stream(seed, 'slip', area.name, 'right')),
                left=SlipProcess(area.mu_left, area.variation, period, mode,
                                 stream(seed, 'slip', area.name, 'left'))))
        self.areas: tuple[_AreaModel, ...] = tuple(areas)
        self.default_right = SlipProcess(env.default_mu, env.default_variation, period, mode,
                                         stream(seed, 'slip-default', 'right'))
        self.default_left = SlipProcess(env.default_mu, env.default_variation, period, mode,
                                        stream(seed, 'slip-default', 'left'))
        self._by_name = {area.name: area for area in self.areas}
        self._memo: dict[tuple[str, float], tuple[float, float, str]] = {}

    def area_at(self, x: float, y: float) -> str:
        """Return the name of the area containing (x, y), ``''`` outside every area."""
        for area in self.areas:
            x0, y0, x1, y1 = area.box
            if x0 <= x <= x1 and y0 <= y <= y1 and point_in_polygon(x, y, area.polygon):
                return area.name
        return self.DEFAULT

    def coefficients(self, x: float, y: float, t: float) -> tuple[float, float, str]:
        """Return ``(mu_right, mu_left, area)`` at position (x, y) and time t."""
        name = self.area_at(x, y)
        key = (name, t)
        values = self._memo.get(key)
        if values is None:
            if len(self._memo) > 4096:   # robots query the same grid times: keep it small
                self._memo.clear()
            if name == self.DEFAULT:
                values = (self.default_right.value(t), self.default_left.value(t), name)
            else:
                area = self._by_name[name]
                values = (area.right.value(t), area.left.value(t), name)
            self._memo[key] = values
        return values


# --------------------------------------------------------------------------------------------
# The fleet
# --------------------------------------------------------------------------------------------

@dataclass
class _Robot:
    name: str
    pose: list[float]                    # x, y, theta (true)
    initial_error: tuple[float, float, float]
    delay_rng: np.random.Generator
    noise_rng: np.random.Generator
    track_gauge: float                   # its type's G (eq. 5)
    max_delay: float                     # its type's tau_max, s
    noise: np.ndarray                    # its type's odometry noise bounds (x, y, theta)
    pending: list[tuple[float, int, float, float]] = field(default_factory=list)
    command: tuple[int, float, float] = (-1, 0.0, 0.0)   # seq, v_hat, w_hat (applied)
    sequence: int = 0
    cell: int = -1                        # physics grid cell whose mu is held
    mu: tuple[float, float] = (1.0, 1.0)  # mu_r, mu_l
    area: str = ''
    measured: Optional[tuple[float, np.ndarray]] = None   # (time, pose) cache


class FleetSimulator:
    """
    All robots of a run, integrated together on one time axis.

    Parameters
    ----------
    scenario
        geometry (track gauge G), control (max_delay, noise) and environment; in a
            mixed fleet each robot's own type's (``Scenario.robot_type_of``).
    trajectories
        robot -> its timed reference; only the first waypoint and segment
            heading are used (initial pose). May have more waypoints than the scenario.
    seed
        integer >= 0; the same seed gives identical trajectories.
    slip_mode
        ``'random'`` (piecewise linear) or ``'extreme'`` (bang-bang at the band
            edges).
    delay_mode
        ``'random'`` (tau ~ U[0, max_delay]) or ``'max'`` (tau = max_delay).
    physics_step
        sampling step of the sliding coefficients, seconds.
    robots
        the robots to simulate (default: every robot of ``trajectories``).
    initial_error
        False starts every robot exactly on its first waypoint and heading.

    Raises
    ------
    InputError
        unknown mode or robot, bad step or seed.

    """

    def __init__(self, scenario: Scenario, trajectories: Mapping[str, TimedTrajectory],
                 seed: int, *, slip_mode: str = 'random', delay_mode: str = 'random',
                 physics_step: float = 0.01, robots: Optional[Sequence[str]] = None,
                 initial_error: bool = True) -> None:
        """Place every robot at its initial pose; see the class docstring."""
        if slip_mode not in SLIP_MODES:
            raise InputError(f'expected one of {", ".join(SLIP_MODES)}, got {slip_mode!r}',
                             key='slip_mode')
        if delay_mode not in DELAY_MODES:
            raise InputError(f'expected one of {", ".join(DELAY_MODES)}, got {delay_mode!r}',
                             key='delay_mode')
        if (isinstance(physics_step, bool) or not isinstance(physics_step, (int, float))
                or not math.isfinite(physics_step) or physics_step <= 0.0):
            raise InputError(f'expected a physics step > 0 seconds, got {physics_step!r}',
                             key='physics_step')
        names = list(trajectories) if robots is None or not len(robots) else list(robots)
        if not names:
            raise InputError('expected at least one robot to simulate', key='robots')
        if len(set(names)) != len(names):
            raise InputError(f'expected unique robot names, got {names}', key='robots')
        for name in names:
            if name not in trajectories:
                raise InputError(f'no trajectory for robot {name!r}; known: '
                                 f'{", ".join(trajectories)}', key='robots', robot=name)
        self.seed = int(seed)
        stream(self.seed, 'check')   # validates the seed
        self.scenario = scenario
        self.slip_mode = slip_mode
        self.delay_mode = delay_mode
        self.physics_step = float(physics_step)
        self.field = SlipField(scenario, self.seed, slip_mode)
        self.time = 0.0
        self._robots: dict[str, _Robot] = {}
        for name in names:
            kind = scenario.robot_type_of(name) if scenario.mixed else scenario
            box = np.asarray(kind.initial_error, dtype=float)
            traj = trajectories[name]
            error = (stream(self.seed, 'initial', name).uniform(-1.0, 1.0, 3) * box
                     if initial_error else np.zeros(3))
            heading = float(traj.headings[0])
            start = np.asarray(traj.waypoints[0], dtype=float) + rotation(heading) @ error[:2]
            self._robots[name] = _Robot(
                name=name, pose=[float(start[0]), float(start[1]),
                                 wrap_angle(heading + float(error[2]))],
                initial_error=(float(error[0]), float(error[1]), float(error[2])),
                delay_rng=stream(self.seed, 'delay', name),
                noise_rng=stream(self.seed, 'noise', name),
                track_gauge=kind.geometry.track_gauge, max_delay=kind.control.max_delay,
                noise=np.array([kind.control.noise_xy, kind.control.noise_xy,
                                kind.control.noise_theta]))
        for robot in self._robots.values():
            self._refresh(robot)

    # ---------------------------------------------------------------- queries

    @property
    def robots(self) -> list[str]:
        """Return the simulated robot names, in order."""
        return list(self._robots)

    def _robot(self, name: str) -> _Robot:
        try:
            return self._robots[name]
        except KeyError:
            raise InputError(f'unknown robot {name!r}; simulated: {", ".join(self._robots)}',
                             robot=name) from None

    def true_pose(self, robot: str) -> np.ndarray:
        """Return the true pose [x, y, theta] in the world frame, theta in [-pi, pi)."""
        return np.array(self._robot(robot).pose, dtype=float)

    def measured_pose(self, robot: str) -> np.ndarray:
        """
        Return the odometry: true pose plus bounded uniform noise, drawn once per time.

        Repeated calls at the same simulation time return the same measurement; each new
        time draws the next noise sample from the robot's own stream.
        """
        state = self._robot(robot)
        if state.measured is None or abs(state.measured[0] - self.time) > TIME_EPS:
            noise = state.noise_rng.uniform(-1.0, 1.0, 3) * state.noise
            pose = np.array(state.pose) + noise
            pose[2] = wrap_angle(float(pose[2]))
            state.measured = (self.time, pose)
        return state.measured[1].copy()

    def applied_velocity(self, robot: str) -> tuple[float, float]:
        """Return the actual [v, w] of the robot now: the applied command through eq. 5."""
        state = self._robot(robot)
        _, v_hat, w_hat = state.command
        return applied_velocity(v_hat, w_hat, state.mu[0], state.mu[1], state.track_gauge)

    def commanded_velocity(self, robot: str) -> tuple[float, float]:
        """Return the desired [v_hat, w_hat] that the actuator applies now (delayed)."""
        _, v_hat, w_hat = self._robot(robot).command
        return v_hat, w_hat

    def slip(self, robot: str) -> tuple[float, float, str]:
        """Return ``(mu_right, mu_left, area)`` currently held for the robot."""
        state = self._robot(robot)
        return state.mu[0], state.mu[1], state.area

    def initial_error(self, robot: str) -> tuple[float, float, float]:
        """Return the drawn initial tracking error (ex, ey, eth), first segment's frame."""
        return self._robot(robot).initial_error

    # ---------------------------------------------------------------- inputs

    def command(self, robot: str, v: float, w: float, t: Optional[float] = None) -> float:
        """
        Receive a command [v_hat, w_hat] at time t (default: now); return its arrival.

        The arrival time is ``t + tau`` with the delay of the robot's delay stream.

        Raises
        ------
        InputError
            unknown robot, non-finite velocity, or t earlier than now.

        """
        state = self._robot(robot)
        received = self.time if t is None else float(t)
        if not (math.isfinite(v) and math.isfinite(w)):
            raise InputError(f'expected finite velocities, got v={v!r}, w={w!r}', robot=robot)
        if not math.isfinite(received) or received < self.time - TIME_EPS:
            raise InputError(f'command time {received!r} s is earlier than the simulation '
                             f'time {self.time:.9g} s', robot=robot)
        if self.delay_mode == 'max':
            tau = state.max_delay
        else:
            tau = float(state.delay_rng.uniform(0.0, state.max_delay))
        arrival = max(received, self.time) + tau
        bisect.insort(state.pending, (arrival, state.sequence, float(v), float(w)))
        state.sequence += 1
        if arrival <= self.time + TIME_EPS:
            self._refresh(state)
        return arrival

    # ---------------------------------------------------------------- integration

    def _arrivals(self, state: _Robot, now: float) -> None:
        """Apply every command that has arrived by ``now``; the newest one wins."""
        while state.pending and state.pending[0][0] <= now + TIME_EPS:
            _, seq, v, w = state.pending.pop(0)
            if seq > state.command[0]:
                state.command = (seq, v, w)

    def _cell(self, now: float) -> int:
        return int(math.floor(now / self.physics_step + TIME_EPS))

    def _refresh(self, state: _Robot) -> None:
        """Apply arrivals at the current time; hold the current grid cell's coefficients."""
        self._arrivals(state, self.time)
        cell = self._cell(self.time)
        if cell != state.cell:
            x, y, _ = state.pose
            mu_r, mu_l, area = self.field.coefficients(x, y, cell * self.physics_step)
            state.cell, state.mu, state.area = cell, (mu_r, mu_l), area

    def step_to(self, t: float) -> None:
        """
        Integrate every robot from the current time to ``t`` (seconds).

        Raises
        ------
        InputError
            t earlier than the current time.

        """
        target = float(t)
        if not math.isfinite(target) or target < self.time - TIME_EPS:
            raise InputError(f'cannot step back from {self.time:.9g} s to {target!r} s')
        if target <= self.time:
            return
        start = self.time
        for state in self._robots.values():
            self._integrate(state, start, target)
        self.time = target
        for state in self._robots.values():
            self._refresh(state)

    def _integrate(self, state: _Robot, start: float, target: float) -> None:
        """
        Integrate one robot from ``start`` to ``target``: cells of the grid, arrivals.

        The arrivals (:meth:`_arrivals`), the grid cell (:meth:`_cell`), eq. 5
        (:func:`applied_velocity`) and the arc (:func:`integrate_arc`, then
        :func:`~skidsync_ros.core.common.trajectory.wrap_angle`) are written out here with the
        same operations in the same order (the same floats): this loop runs for every robot
        and cell, and the calls were most of its cost.
        """
        h = self.physics_step
        now = start
        x, y, theta = state.pose
        gauge = state.track_gauge
        pending = state.pending
        coefficients = self.field.coefficients
        sin, cos, floor = math.sin, math.cos, math.floor
        pi, two_pi = math.pi, 2.0 * math.pi
        last = target - TIME_EPS
        while now < last:
            while pending and pending[0][0] <= now + TIME_EPS:         # _arrivals
                _, seq, v_new, w_new = pending.pop(0)
                if seq > state.command[0]:
                    state.command = (seq, v_new, w_new)
            cell = int(floor(now / h + TIME_EPS))                       # _cell
            if cell != state.cell:
                mu_r, mu_l, area = coefficients(x, y, cell * h)
                state.cell, state.mu, state.area = cell, (mu_r, mu_l), area
            end = min(target, (cell + 1) * h)
            if pending and pending[0][0] < end:
                end = pending[0][0]
            _, v_hat, w_hat = state.command
            if v_hat != 0.0 or w_hat != 0.0:
                mu_r, mu_l = state.mu                                   # applied_velocity
                mean = 0.5 * (mu_r + mu_l)
                diff = mu_r - mu_l
                v = mean * v_hat + gauge * diff * w_hat / 4.0
                w = diff * v_hat / gauge + mean * w_hat
                duration = end - now                                    # integrate_arc
                half = 0.5 * w * duration
                chord = v * duration * (sin(half) / half if abs(half) > 1e-9
                                        else 1.0 - half * half / 6.0)
                mid = theta + half
                x, y = x + chord * cos(mid), y + chord * sin(mid)
                theta = (theta + w * duration + pi) % two_pi - pi      # wrap_angle
            now = end
        state.pose = [x, y, theta]
