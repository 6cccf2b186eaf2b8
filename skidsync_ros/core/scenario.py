"""Fleet scenario: schema, loading and validation.

A scenario file describes the robots (footprint, track gauge, gear radius), the nominal
speed, the control loop (sampling time, maximum control-channel delay, slip band, odometry
noise bound), the Table I limits of the paper, the admissible initial tracking error, the
planned waypoints of each robot and the simulator's environment (slip areas). Every value
carries its unit in its key name (``_m``, ``_s``, ``_mps``, ``_deg``, ``_degps``, ``_rad``).
The full schema is documented in ``docs/scenario.md``.

Validation is strict. Every mistake raises :class:`~skidsync_ros.core.errors.InputError`
naming the file, the key, the robot and the waypoint, and saying what was expected.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import hashlib
import math
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np
import yaml

from skidsync_ros.core.errors import InputError


@dataclass(frozen=True)
class RobotGeometry:
    """Physical robot: footprint, track gauge G and gear radius R (paper eqs. 2-3, 33)."""

    footprint_width: float
    footprint_length: float
    track_gauge: float
    gear_radius: float

    @property
    def gamma(self) -> float:
        """Half the minimum centre distance, eq. 33: sqrt((h1/2)^2 + (h2/2)^2)."""
        return math.hypot(self.footprint_width / 2.0, self.footprint_length / 2.0)


@dataclass(frozen=True)
class ControlSpec:
    """Sampled control loop and the uncertainty bounds that the tube must absorb."""

    sampling_time: float
    max_delay: float
    slip_band: float
    noise_xy: float
    noise_theta: float

    @property
    def delay_steps(self) -> int:
        """Nbar = ceil(tau_max / Ts): the number of stored past inputs in xi."""
        return int(math.ceil(self.max_delay / self.sampling_time - 1e-9))


@dataclass(frozen=True)
class Limits:
    """The admissible error and input boxes of the paper's Table I (SI units)."""

    error_box: tuple[float, float, float]
    speed_min: float
    speed_max: float
    yaw_rate_max: float


@dataclass(frozen=True)
class TubeOptions:
    """Tube synthesis settings that the paper leaves open (documented defaults)."""

    corner_level_max: float = 6.0
    lambda_grid: tuple[float, ...] = (0.80, 0.85, 0.88, 0.91, 0.93, 0.95, 0.965, 0.975,
                                      0.985, 0.992)
    level_excess_ratio: float = 0.25


@dataclass(frozen=True)
class Area:
    """A region of the floor with its nominal sliding coefficients and their variation."""

    name: str
    polygon: np.ndarray
    mu_left: float
    mu_right: float
    variation: float


@dataclass(frozen=True)
class Environment:
    """The simulator's floor: bounds, slip areas and how fast the slip varies in time."""

    bounds: tuple[tuple[float, float], tuple[float, float]]
    slip_variation_period: float
    default_mu: float
    default_variation: float
    areas: tuple[Area, ...]


@dataclass(frozen=True)
class RobotPlan:
    """A robot's name and its planned waypoints [x, y] in metres (world frame)."""

    name: str
    waypoints: np.ndarray


@dataclass(frozen=True)
class Scenario:
    """A validated fleet scenario."""

    name: str
    source: str
    digest: str
    geometry: RobotGeometry
    nominal_speed: float
    control: ControlSpec
    limits: Limits
    initial_error: tuple[float, float, float]
    tube: TubeOptions
    environment: Environment
    robots: tuple[RobotPlan, ...]
    raw: Mapping[str, Any] = field(repr=False, compare=False, default_factory=dict)

    @property
    def robot_names(self) -> list[str]:
        """Robot names, in the order of the scenario file (the row order of eq. 36)."""
        return [robot.name for robot in self.robots]

    @property
    def gamma(self) -> float:
        """Eq. 33 for the fleet's footprint."""
        return self.geometry.gamma


class _Reader:
    """Typed access to a YAML mapping with precise errors."""

    def __init__(self, file: str) -> None:
        self.file = file

    def fail(self, key: str, message: str, robot: Optional[str] = None,
             waypoint: Optional[int] = None) -> InputError:
        return InputError(message, file=self.file, key=key, robot=robot, waypoint=waypoint)

    def mapping(self, data: Any, key: str) -> Mapping[str, Any]:
        if not isinstance(data, Mapping):
            raise self.fail(key, f'expected a mapping, got {type(data).__name__}')
        return data

    def section(self, data: Mapping[str, Any], key: str, prefix: str = '',
                optional: bool = False) -> Mapping[str, Any]:
        full = prefix + key
        if key not in data:
            if optional:
                return {}
            raise self.fail(full, 'missing required section')
        return self.mapping(data[key], full)

    def number(self, data: Mapping[str, Any], key: str, prefix: str = '', *,
               positive: bool = False, nonnegative: bool = False,
               default: Optional[float] = None, robot: Optional[str] = None,
               upper: Optional[float] = None) -> float:
        full = prefix + key
        if key not in data:
            if default is not None:
                return float(default)
            raise self.fail(full, 'missing required number', robot=robot)
        return self.check_number(data[key], full, positive=positive,
                                 nonnegative=nonnegative, robot=robot, upper=upper)

    def check_number(self, value: Any, key: str, *, positive: bool = False,
                     nonnegative: bool = False, robot: Optional[str] = None,
                     waypoint: Optional[int] = None, upper: Optional[float] = None) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(key, f'expected a number, got {value!r}', robot, waypoint)
        number = float(value)
        if not math.isfinite(number):
            raise self.fail(key, f'expected a finite number, got {number}', robot, waypoint)
        if positive and number <= 0.0:
            raise self.fail(key, f'expected a number > 0, got {number:g}', robot, waypoint)
        if nonnegative and number < 0.0:
            raise self.fail(key, f'expected a number >= 0, got {number:g}', robot, waypoint)
        if upper is not None and number > upper:
            raise self.fail(key, f'expected a number <= {upper:g}, got {number:g}', robot,
                            waypoint)
        return number

    def string(self, data: Mapping[str, Any], key: str, prefix: str = '') -> str:
        full = prefix + key
        if key not in data:
            raise self.fail(full, 'missing required string')
        value = data[key]
        if not isinstance(value, str) or not value.strip():
            raise self.fail(full, f'expected a non-empty string, got {value!r}')
        return value

    def points(self, value: Any, key: str, robot: Optional[str] = None,
               minimum: int = 1) -> np.ndarray:
        if not isinstance(value, Sequence) or isinstance(value, str):
            raise self.fail(key, 'expected a list of [x, y] points', robot)
        if len(value) < minimum:
            raise self.fail(key, f'expected at least {minimum} points [x, y], got {len(value)}',
                            robot)
        rows = []
        for index, point in enumerate(value):
            if (not isinstance(point, Sequence) or isinstance(point, str)
                    or len(point) != 2):
                raise self.fail(key, f'expected a point [x, y], got {point!r}', robot, index)
            rows.append([self.check_number(coordinate, key, robot=robot, waypoint=index)
                         for coordinate in point])
        return np.asarray(rows, dtype=float)


def _name_ok(name: str) -> bool:
    """ROS 2 name token rules: a letter first, then letters, digits or underscores."""
    return bool(name) and name[0].isalpha() and all(c.isalnum() or c == '_' for c in name)


def _polygon_area(polygon: np.ndarray) -> float:
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def parse_scenario(data: Any, file: str = '<scenario>', digest: str = '') -> Scenario:
    """Validate a parsed YAML document and build a :class:`Scenario`.

    Raises:
        InputError: for any mistake, naming file, key, robot and waypoint.

    """
    reader = _Reader(file)
    root = reader.mapping(data, '<top level>')
    name = reader.string(root, 'name')

    robot = reader.section(root, 'robot')
    geometry = RobotGeometry(
        footprint_width=reader.number(robot, 'footprint_width_m', 'robot.', positive=True),
        footprint_length=reader.number(robot, 'footprint_length_m', 'robot.', positive=True),
        track_gauge=reader.number(robot, 'track_gauge_m', 'robot.', positive=True),
        gear_radius=reader.number(robot, 'gear_radius_m', 'robot.', positive=True),
    )
    nominal_speed = reader.number(root, 'nominal_speed_mps', positive=True)

    control = reader.section(root, 'control')
    control_spec = ControlSpec(
        sampling_time=reader.number(control, 'sampling_time_s', 'control.', positive=True),
        max_delay=reader.number(control, 'max_delay_s', 'control.', nonnegative=True),
        slip_band=reader.number(control, 'slip_band', 'control.', nonnegative=True,
                                default=0.25, upper=0.9),
        noise_xy=reader.number(control, 'odometry_noise_xy_m', 'control.', nonnegative=True),
        noise_theta=reader.number(control, 'odometry_noise_theta_rad', 'control.',
                                  nonnegative=True),
    )
    if control_spec.delay_steps > 10:
        raise reader.fail('control.max_delay_s',
                          'expected at most 10 sampling periods of delay (the augmented '
                          f'state would have {3 + 2 * control_spec.delay_steps} entries)')

    limits = reader.section(root, 'limits')
    limits_spec = Limits(
        error_box=(reader.number(limits, 'error_x_m', 'limits.', positive=True),
                   reader.number(limits, 'error_y_m', 'limits.', positive=True),
                   math.radians(reader.number(limits, 'error_theta_deg', 'limits.',
                                              positive=True, upper=90.0))),
        speed_min=reader.number(limits, 'speed_min_mps', 'limits.', nonnegative=True),
        speed_max=reader.number(limits, 'speed_max_mps', 'limits.', positive=True),
        yaw_rate_max=math.radians(reader.number(limits, 'yaw_rate_max_degps', 'limits.',
                                                positive=True)),
    )
    if not limits_spec.speed_min < nominal_speed < limits_spec.speed_max:
        raise reader.fail('nominal_speed_mps',
                          f'expected a speed strictly between limits.speed_min_mps '
                          f'({limits_spec.speed_min:g}) and limits.speed_max_mps '
                          f'({limits_spec.speed_max:g}), got {nominal_speed:g}')

    initial = reader.section(root, 'initial_error')
    initial_error = (
        reader.number(initial, 'x_m', 'initial_error.', nonnegative=True),
        reader.number(initial, 'y_m', 'initial_error.', nonnegative=True),
        math.radians(reader.number(initial, 'theta_deg', 'initial_error.', nonnegative=True)),
    )
    for axis, (value, bound) in enumerate(zip(initial_error, limits_spec.error_box)):
        if value >= bound:
            key = ('initial_error.x_m', 'initial_error.y_m', 'initial_error.theta_deg')[axis]
            raise reader.fail(key, 'expected an initial error smaller than its Table I limit')

    tube = reader.section(root, 'tube', optional=True)
    defaults = TubeOptions()
    grid_value = tube.get('lambda_grid', list(defaults.lambda_grid))
    if (not isinstance(grid_value, Sequence) or isinstance(grid_value, str)
            or not grid_value):
        raise reader.fail('tube.lambda_grid', 'expected a non-empty list of numbers in (0, 1)')
    lambda_grid = tuple(reader.check_number(value, 'tube.lambda_grid', positive=True)
                        for value in grid_value)
    if any(value >= 1.0 for value in lambda_grid):
        raise reader.fail('tube.lambda_grid', 'expected every lambda strictly below 1')
    tube_options = TubeOptions(
        corner_level_max=reader.number(tube, 'corner_level_max', 'tube.', positive=True,
                                       default=defaults.corner_level_max),
        lambda_grid=lambda_grid,
        level_excess_ratio=reader.number(tube, 'level_excess_ratio', 'tube.', positive=True,
                                         default=defaults.level_excess_ratio, upper=0.9),
    )
    if tube_options.corner_level_max < 1.0:
        raise reader.fail('tube.corner_level_max', 'expected a level >= 1')

    environment = _parse_environment(reader, root, control_spec.slip_band)
    robots = _parse_robots(reader, root, environment)

    return Scenario(name=name, source=file, digest=digest, geometry=geometry,
                    nominal_speed=nominal_speed, control=control_spec, limits=limits_spec,
                    initial_error=initial_error, tube=tube_options, environment=environment,
                    robots=robots, raw=root)


def _parse_environment(reader: _Reader, root: Mapping[str, Any],
                       slip_band: float) -> Environment:
    env = reader.section(root, 'environment')
    bounds_value = env.get('bounds_m')
    bounds = reader.points(bounds_value, 'environment.bounds_m', minimum=2)
    if bounds.shape[0] != 2 or not np.all(bounds[1] > bounds[0]):
        raise reader.fail('environment.bounds_m',
                          'expected [[x_min, y_min], [x_max, y_max]] with max > min')
    period = reader.number(env, 'slip_variation_period_s', 'environment.', positive=True)
    default_mu = reader.number(env, 'default_mu', 'environment.', positive=True, default=1.0)
    default_variation = reader.number(env, 'default_variation', 'environment.',
                                      nonnegative=True, default=slip_band)
    _check_slip_range(reader, 'environment.default_mu', default_mu, default_variation,
                      slip_band)
    areas_value = env.get('areas', [])
    if not isinstance(areas_value, Sequence) or isinstance(areas_value, str):
        raise reader.fail('environment.areas', 'expected a list of areas')
    areas = []
    seen: set[str] = set()
    for index, area_value in enumerate(areas_value):
        prefix = f'environment.areas[{index}].'
        area = reader.mapping(area_value, prefix.rstrip('.'))
        area_name = reader.string(area, 'name', prefix)
        if area_name in seen:
            raise reader.fail(prefix + 'name', f'duplicate area name {area_name!r}')
        seen.add(area_name)
        polygon = reader.points(area.get('polygon_m'), prefix + 'polygon_m', minimum=3)
        if abs(_polygon_area(polygon)) < 1e-9:
            raise reader.fail(prefix + 'polygon_m', 'expected a polygon with non-zero area')
        variation = reader.number(area, 'variation', prefix, nonnegative=True)
        mu_left = reader.number(area, 'mu_left', prefix, positive=True)
        mu_right = reader.number(area, 'mu_right', prefix, positive=True)
        for side, mu in (('mu_left', mu_left), ('mu_right', mu_right)):
            _check_slip_range(reader, prefix + side, mu, variation, slip_band)
        areas.append(Area(area_name, polygon, mu_left, mu_right, variation))
    return Environment(bounds=((bounds[0, 0], bounds[0, 1]), (bounds[1, 0], bounds[1, 1])),
                       slip_variation_period=period, default_mu=default_mu,
                       default_variation=default_variation, areas=tuple(areas))


def _check_slip_range(reader: _Reader, key: str, mu: float, variation: float,
                      slip_band: float) -> None:
    low, high = mu - variation, mu + variation
    if low < 1.0 - slip_band - 1e-12 or high > 1.0 + slip_band + 1e-12:
        raise reader.fail(key, f'expected the sliding coefficient range [{low:g}, {high:g}] '
                               f'inside the slip band [{1.0 - slip_band:g}, '
                               f'{1.0 + slip_band:g}] that the tube absorbs')


def _parse_robots(reader: _Reader, root: Mapping[str, Any],
                  environment: Environment) -> tuple[RobotPlan, ...]:
    robots_value = root.get('robots')
    if robots_value is None:
        raise reader.fail('robots', 'missing required list of robots')
    if not isinstance(robots_value, Sequence) or isinstance(robots_value, str):
        raise reader.fail('robots', 'expected a list of robots')
    if not robots_value:
        raise reader.fail('robots', 'expected at least one robot')
    robots: list[RobotPlan] = []
    seen: set[str] = set()
    (x_min, y_min), (x_max, y_max) = environment.bounds
    for index, robot_value in enumerate(robots_value):
        prefix = f'robots[{index}].'
        robot = reader.mapping(robot_value, prefix.rstrip('.'))
        robot_name = reader.string(robot, 'name', prefix)
        if not _name_ok(robot_name):
            raise reader.fail(prefix + 'name', 'expected a ROS name token (a letter, then '
                              f'letters, digits or underscores), got {robot_name!r}')
        if robot_name in seen:
            raise reader.fail(prefix + 'name', f'duplicate robot name {robot_name!r}',
                              robot=robot_name)
        seen.add(robot_name)
        key = prefix + 'waypoints_m'
        if 'waypoints_m' not in robot:
            raise reader.fail(key, 'missing required list of waypoints', robot=robot_name)
        waypoints = reader.points(robot['waypoints_m'], key, robot_name, minimum=1)
        if waypoints.shape[0] < 2:
            raise reader.fail(key, 'expected at least 2 waypoints (one segment), got 1',
                              robot=robot_name)
        lengths = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
        for segment, length in enumerate(lengths):
            if length < 1e-6:
                raise reader.fail(key, 'zero-length segment: expected consecutive waypoints '
                                  'to differ', robot=robot_name, waypoint=segment + 1)
        for point_index, (x, y) in enumerate(waypoints):
            if not (x_min <= x <= x_max and y_min <= y <= y_max):
                raise reader.fail(key, f'expected the waypoint ({x:g}, {y:g}) inside '
                                  'environment.bounds_m', robot=robot_name,
                                  waypoint=point_index)
        robots.append(RobotPlan(robot_name, waypoints))
    for first in range(len(robots)):
        for second in range(first + 1, len(robots)):
            a, b = robots[first], robots[second]
            for label, index_a, index_b in (('start', 0, 0), ('goal', -1, -1)):
                if np.linalg.norm(a.waypoints[index_a] - b.waypoints[index_b]) < 1e-6:
                    raise reader.fail(f'robots[{second}].waypoints_m',
                                      f'{label} shared with robot {a.name!r}: the paper '
                                      'requires distinct starts and goals',
                                      robot=b.name,
                                      waypoint=0 if index_b == 0 else len(b.waypoints) - 1)
    return tuple(robots)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario YAML file.

    Raises:
        InputError: the file is missing, is not valid YAML, or fails validation.

    """
    file = str(path)
    try:
        text = Path(path).read_bytes()
    except OSError as error:
        raise InputError(f'cannot read scenario file: {error.strerror}', file=file) from None
    try:
        data = yaml.safe_load(text.decode('utf-8'))
    except UnicodeDecodeError:
        raise InputError('expected a UTF-8 text file', file=file) from None
    except yaml.YAMLError as error:
        mark = getattr(error, 'problem_mark', None)
        where = f' at line {mark.line + 1}, column {mark.column + 1}' if mark else ''
        problem = getattr(error, 'problem', None) or 'malformed YAML'
        raise InputError(f'malformed YAML{where}: {problem}', file=file) from None
    digest = hashlib.sha256(text).hexdigest()
    return parse_scenario(data, file=file, digest=digest)
