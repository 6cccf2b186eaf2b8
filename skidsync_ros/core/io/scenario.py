"""
Fleet scenario: schema, loading and validation.

A scenario file describes the robots (footprint, track gauge, gear radius), the nominal
speed, the control loop (sampling time, maximum control-channel delay, slip band, odometry
noise bound), the Table I limits of the paper, the admissible initial tracking error, the
planned waypoints of each robot and the simulator's environment (slip areas). Every value
carries its unit in its key name (``_m``, ``_s``, ``_mps``, ``_deg``, ``_degps``, ``_rad``).
The full schema is documented in ``docs/scenario.md``.

Validation is strict. Every mistake raises :class:`~skidsync_ros.core.common.errors.InputError`
naming the file, the key, the robot and the waypoint, and saying what was expected. A key
given twice, an unknown key inside a section (a misspelt optional key must not fall back
to its default), a non-finite number and starts or goals closer than 2 gamma are errors.
The checks and their messages are those of :class:`~skidsync_ros.core.io.schema.SchemaReader`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
import hashlib
import math
from pathlib import Path
import re
from typing import Any, Mapping, Optional, Sequence

import numpy as np
import yaml

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.io.schema import SchemaReader, show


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
    max_turn_rate: float = math.radians(8.0)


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
    """
    A robot's name, its planned waypoints [x, y] in metres (world frame) and its type.

    ``robot_type`` names its entry of the scenario's ``robot_types``; it is ``''`` in a
    single-type scenario (the top-level sections are the only type).
    """

    name: str
    waypoints: np.ndarray
    robot_type: str = ''


@dataclass(frozen=True)
class RobotType:
    """
    One robot type: the sections its tube and its references depend on.

    The geometry (gamma, eq. 33), the nominal speed vD, the control bounds (slip band,
    tau_max, odometry noise; the sampling time is the fleet's), the Table I limits, the
    initial-error box and the tube options. A single-type scenario has one, implicitly:
    its top-level sections.
    """

    geometry: RobotGeometry
    nominal_speed: float
    control: ControlSpec
    limits: Limits
    initial_error: tuple[float, float, float]
    tube: TubeOptions

    @property
    def gamma(self) -> float:
        """Eq. 33 for the type's footprint."""
        return self.geometry.gamma


class MixedFleetError(InputError):
    """A per-type value of a mixed fleet was read without naming the robot."""


class _PerRobotType:
    """
    Marker held by a fleet-wide field whose value differs per robot type.

    Reading such a field of a :class:`Scenario` (or of a
    :class:`~skidsync_ros.core.io.delays.DelaysData`) raises :class:`MixedFleetError`, so
    that no caller silently uses one type's value for every robot.
    """

    __slots__ = ()

    def __repr__(self) -> str:
        return '<differs per robot type>'

    def __reduce__(self) -> str:
        # Pickled and copied as the module's one marker, so that ``is`` still finds it.
        return 'PER_ROBOT_TYPE'


#: The value of every per-type field of a mixed fleet's :class:`Scenario` and
#: :class:`~skidsync_ros.core.io.delays.DelaysData`.
PER_ROBOT_TYPE = _PerRobotType()


def refuse_per_type_field(owner: Any, name: str, value: Any, file: Optional[str],
                          key: str, types: Sequence[str], accessor: str) -> Any:
    """
    Return ``value``, or raise :class:`MixedFleetError` if it is :data:`PER_ROBOT_TYPE`.

    The message names the file, the key and the robot types, and the per-robot accessor
    to call instead.
    """
    if value is PER_ROBOT_TYPE:
        raise MixedFleetError(
            f'{type(owner).__name__}.{name} differs per robot in this mixed fleet (robot '
            f'types {", ".join(types)}): expected a per-robot access, {accessor}',
            file=file, key=key)
    return value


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
    robot_types: Mapping[str, RobotType] = field(default_factory=dict)
    fleet: tuple[str, ...] = ()

    def __getattribute__(self, name: str) -> Any:
        """Refuse a per-type field of a mixed fleet (:class:`MixedFleetError`)."""
        value = object.__getattribute__(self, name)
        if value is PER_ROBOT_TYPE:
            refuse_per_type_field(self, name, value, object.__getattribute__(self, 'source'),
                                  _FIELD_KEYS.get(name, name),
                                  list(object.__getattribute__(self, 'robot_types')),
                                  'Scenario.robot_type_of(robot)')
        return value

    @property
    def mixed(self) -> bool:
        """Return True if the scenario defines ``robot_types`` (each robot names its type)."""
        return bool(self.robot_types)

    @property
    def robot_names(self) -> list[str]:
        """Robot names, in the order of the scenario file (the row order of eq. 36)."""
        return [robot.name for robot in self.robots]

    @property
    def gamma(self) -> float:
        """Eq. 33 for the fleet's footprint (a mixed fleet: MixedFleetError, use gamma_of)."""
        return self.geometry.gamma

    @property
    def sampling_time(self) -> float:
        """Ts, the fleet-wide control period (one for every robot type)."""
        if self.robot_types:
            return next(iter(self.robot_types.values())).control.sampling_time
        return self.control.sampling_time

    def robot_index(self, robot: str) -> int:
        """Index of ``robot`` in the scenario file's ``robots`` (also in a one-type view)."""
        return list(self.fleet or self.robot_names).index(robot)

    def robot_type_name(self, robot: str) -> str:
        """Name of the robot's type (``''`` in a single-type scenario)."""
        for plan in self.robots:
            if plan.name == robot:
                return plan.robot_type
        raise KeyError(robot)

    def type_view(self, type_name: str) -> Scenario:
        """
        Return the one-type scenario of ``type_name``: its sections and its robots only.

        The view has the fields the single-type pipeline reads (``geometry``,
        ``nominal_speed``, ``control``, ``limits``, ``initial_error``, ``tube``) set to the
        type's, the robots of that type, and the same name, source, digest, environment
        and raw document; ``robot_index`` still gives a robot's index in the whole file. A
        single-type scenario is its own view (type ``''``).
        """
        if not self.robot_types:
            if type_name != '':
                raise KeyError(type_name)
            return self
        kind = self.robot_types[type_name]
        return dataclasses.replace(
            self, geometry=kind.geometry, nominal_speed=kind.nominal_speed,
            control=kind.control, limits=kind.limits, initial_error=kind.initial_error,
            tube=kind.tube, robot_types={}, fleet=tuple(self.robot_names),
            robots=tuple(plan for plan in self.robots if plan.robot_type == type_name))

    def type_views(self) -> dict[str, Scenario]:
        """Every type's one-type view (:meth:`type_view`), in the order of robot_types."""
        if not self.robot_types:
            return {'': self}
        return {name: self.type_view(name) for name in self.robot_types}

    def robot_type_of(self, robot: str) -> Scenario:
        """Return the one-type view (:meth:`type_view`) of ``robot``'s type."""
        return self.type_view(self.robot_type_name(robot))

    def gamma_of(self, robot: str) -> float:
        """Eq. 33 for ``robot``'s footprint (its type's)."""
        return self.robot_type_of(robot).gamma

    def safety_distance(self, first: str, second: str) -> float:
        """
        Return the distance the pair must keep: ``gamma_first + gamma_second``.

        The enclosing circles of the two footprints (eq. 33) are disjoint exactly when
        the centres are farther apart than the sum of their radii.
        """
        return self.gamma_of(first) + self.gamma_of(second)


# Scenario keys of the fields that differ per robot type (for MixedFleetError).
_FIELD_KEYS = {'geometry': 'robot', 'nominal_speed': 'nominal_speed_mps',
               'control': 'control', 'limits': 'limits', 'initial_error': 'initial_error',
               'tube': 'tube'}


# Keys of every mapping of the schema ('' is the top level; '[]' marks list items).
_SCHEMA: dict[str, tuple[str, ...]] = {
    '': ('name', 'robot', 'nominal_speed_mps', 'control', 'limits', 'initial_error', 'tube',
         'environment', 'robots', 'robot_types'),
    'robot': ('footprint_width_m', 'footprint_length_m', 'track_gauge_m', 'gear_radius_m'),
    'control': ('sampling_time_s', 'max_delay_s', 'slip_band', 'odometry_noise_xy_m',
                'odometry_noise_theta_rad'),
    'limits': ('error_x_m', 'error_y_m', 'error_theta_deg', 'speed_min_mps', 'speed_max_mps',
               'yaw_rate_max_degps'),
    'initial_error': ('x_m', 'y_m', 'theta_deg'),
    'tube': ('corner_level_max', 'lambda_grid', 'level_excess_ratio', 'max_turn_rate_degps'),
    'environment': ('bounds_m', 'slip_variation_period_s', 'default_mu', 'default_variation',
                    'areas'),
    'environment.areas[]': ('name', 'polygon_m', 'mu_left', 'mu_right', 'variation'),
    'robots[]': ('name', 'waypoints_m', 'type'),
}

#: Largest admissible |coordinate| in metres: room for UTM-sized map frames, and far from
#: the floating-point overflow that squared distances would hit.
COORDINATE_LIMIT_M = 1.0e7
#: Largest admissible number of sampling periods of control-channel delay (Nbar).
MAX_DELAY_STEPS = 10

_ROBOT_NAME = re.compile(r'[A-Za-z][A-Za-z0-9_]*')
_MERGE_TAG = 'tag:yaml.org,2002:merge'


def valid_robot_name(name: Any) -> bool:
    """
    Check the ROS 2 name-token rules for a robot name.

    An ASCII letter first, then ASCII letters, digits or underscores, and no repeated
    underscores: the name becomes a namespace (``/<robot>/odom``), a frame prefix
    (``<robot>/base_link``) and a parameter-name token (``windows.<robot>.<robot>``).
    """
    return (isinstance(name, str) and _ROBOT_NAME.fullmatch(name) is not None
            and '__' not in name)


def _section(reader: SchemaReader, data: Mapping[str, Any], key: str,
             optional: bool = False) -> Mapping[str, Any]:
    """Read the section ``key`` of ``data``: a mapping whose keys the schema knows."""
    if key not in data:
        if optional:
            return {}
        raise reader.fail(key, 'missing required section')
    section = reader.mapping(data[key], key)
    reader.known(section, _SCHEMA[key], key)
    return section


def _string(reader: SchemaReader, data: Mapping[str, Any], key: str) -> str:
    """Read the required non-empty string ``data[key]``."""
    return reader.string(reader.get(data, key, 'string'), key)


def _polygon_area(polygon: np.ndarray) -> float:
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _segments_touch(p: np.ndarray, q: np.ndarray, r: np.ndarray, s: np.ndarray) -> bool:
    """Check whether the closed segments pq and rs share a point (orientation tests)."""
    def orientation(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
        return float((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))

    def within(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> bool:
        return bool(min(a[0], b[0]) <= c[0] <= max(a[0], b[0])
                    and min(a[1], b[1]) <= c[1] <= max(a[1], b[1]))

    o1, o2 = orientation(p, q, r), orientation(p, q, s)
    o3, o4 = orientation(r, s, p), orientation(r, s, q)
    if o1 * o2 < 0 and o3 * o4 < 0:
        return True
    return ((o1 == 0 and within(p, q, r)) or (o2 == 0 and within(p, q, s))
            or (o3 == 0 and within(r, s, p)) or (o4 == 0 and within(r, s, q)))


def _self_intersection(polygon: np.ndarray) -> Optional[tuple[int, int]]:
    """Find the first pair of non-adjacent edges (by start vertex) that touch."""
    count = len(polygon)
    for first in range(count):
        for second in range(first + 2, count):
            if first == 0 and second == count - 1:
                continue    # adjacent through the closing edge
            if _segments_touch(polygon[first], polygon[(first + 1) % count],
                               polygon[second], polygon[(second + 1) % count]):
                return first, second
    return None


def _parse_robot_type(reader: SchemaReader, root: Mapping[str, Any],
                      sampling_time: Optional[float] = None) -> RobotType:
    """
    Read one robot type's sections from ``root`` at ``reader``'s path.

    The sections are robot, nominal_speed_mps, control, limits, initial_error and tube.
    ``sampling_time`` is the fleet's Ts for a type of ``robot_types`` (its ``control`` may
    not give one); None reads ``control.sampling_time_s`` (a single-type scenario).
    """
    robot = _section(reader, root, 'robot')
    at = reader.child('robot')
    geometry = RobotGeometry(
        footprint_width=at.get_number(robot, 'footprint_width_m', positive=True),
        footprint_length=at.get_number(robot, 'footprint_length_m', positive=True),
        track_gauge=at.get_number(robot, 'track_gauge_m', positive=True),
        gear_radius=at.get_number(robot, 'gear_radius_m', positive=True),
    )
    nominal_speed = reader.get_number(root, 'nominal_speed_mps', positive=True)

    control = _section(reader, root, 'control')
    at = reader.child('control')
    if sampling_time is not None and 'sampling_time_s' in control:
        raise at.fail('sampling_time_s', 'the control period is fleet-wide (one period for '
                      "the coordinator's time grid and the lockstep of every robot): expected "
                      'it only in the top-level control.sampling_time_s, not per robot type')
    control_spec = ControlSpec(
        sampling_time=(at.get_number(control, 'sampling_time_s', positive=True)
                       if sampling_time is None else sampling_time),
        max_delay=at.get_number(control, 'max_delay_s', nonnegative=True),
        slip_band=at.get_number(control, 'slip_band', nonnegative=True, default=0.25,
                                maximum=0.9),
        noise_xy=at.get_number(control, 'odometry_noise_xy_m', nonnegative=True),
        noise_theta=at.get_number(control, 'odometry_noise_theta_rad', nonnegative=True),
    )
    # Checked on the ratio before ControlSpec.delay_steps is used: ceil() of an infinite
    # ratio (1e300 s of delay at 1e-10 s sampling) would raise OverflowError.
    ratio = control_spec.max_delay / control_spec.sampling_time
    if not ratio <= MAX_DELAY_STEPS + 1e-9:
        raise reader.fail('control.max_delay_s',
                          f'expected at most {MAX_DELAY_STEPS} sampling periods of delay, '
                          f'max_delay_s <= {MAX_DELAY_STEPS * control_spec.sampling_time:g} '
                          f'(Nbar = ceil(max_delay_s / sampling_time_s) sets the size '
                          f'3 + 2 Nbar of the augmented state), got {control_spec.max_delay:g}')

    limits = _section(reader, root, 'limits')
    at = reader.child('limits')
    limits_spec = Limits(
        error_box=(at.get_number(limits, 'error_x_m', positive=True),
                   at.get_number(limits, 'error_y_m', positive=True),
                   math.radians(at.get_number(limits, 'error_theta_deg', positive=True,
                                              maximum=90.0))),
        speed_min=at.get_number(limits, 'speed_min_mps', nonnegative=True),
        speed_max=at.get_number(limits, 'speed_max_mps', positive=True),
        yaw_rate_max=math.radians(at.get_number(limits, 'yaw_rate_max_degps', positive=True)),
    )
    if not limits_spec.speed_min < nominal_speed < limits_spec.speed_max:
        raise reader.fail('nominal_speed_mps',
                          f'expected a speed strictly between limits.speed_min_mps '
                          f'({limits_spec.speed_min:g}) and limits.speed_max_mps '
                          f'({limits_spec.speed_max:g}), got {nominal_speed:g}')

    initial = _section(reader, root, 'initial_error')
    at = reader.child('initial_error')
    initial_error = (
        at.get_number(initial, 'x_m', nonnegative=True),
        at.get_number(initial, 'y_m', nonnegative=True),
        math.radians(at.get_number(initial, 'theta_deg', nonnegative=True)),
    )
    axes = (('initial_error.x_m', 'limits.error_x_m', 1.0),
            ('initial_error.y_m', 'limits.error_y_m', 1.0),
            ('initial_error.theta_deg', 'limits.error_theta_deg', 180.0 / math.pi))
    for (key, limit_key, scale), value, bound in zip(axes, initial_error,
                                                     limits_spec.error_box):
        if value >= bound:
            raise reader.fail(key, f'expected an initial error smaller than its Table I '
                              f'limit {limit_key} = {bound * scale:g}, got {value * scale:g}')

    tube = _section(reader, root, 'tube', optional=True)
    at = reader.child('tube')
    defaults = TubeOptions()
    grid_value = at.sequence(tube.get('lambda_grid', list(defaults.lambda_grid)),
                             'lambda_grid', 'a non-empty list of numbers in (0, 1)')
    if not grid_value:
        raise at.fail('lambda_grid', 'expected a non-empty list of numbers in (0, 1)')
    lambda_grid = tuple(at.number(value, 'lambda_grid', positive=True)
                        for value in grid_value)
    if any(value >= 1.0 for value in lambda_grid):
        raise at.fail('lambda_grid', 'expected every lambda strictly below 1')
    tube_options = TubeOptions(
        corner_level_max=at.get_number(tube, 'corner_level_max', positive=True,
                                       default=defaults.corner_level_max),
        lambda_grid=lambda_grid,
        level_excess_ratio=at.get_number(tube, 'level_excess_ratio', positive=True,
                                         default=defaults.level_excess_ratio, maximum=0.9),
        max_turn_rate=math.radians(at.get_number(
            tube, 'max_turn_rate_degps', positive=True,
            default=math.degrees(defaults.max_turn_rate), maximum=90.0)),
    )
    if tube_options.corner_level_max < 1.0:
        raise at.fail('corner_level_max',
                      f'expected a level >= 1, got {tube_options.corner_level_max:g}')

    return RobotType(geometry=geometry, nominal_speed=nominal_speed, control=control_spec,
                     limits=limits_spec, initial_error=initial_error, tube=tube_options)


#: The sections of a robot type (the top level of a single-type scenario).
_TYPE_SECTIONS = ('robot', 'nominal_speed_mps', 'control', 'limits', 'initial_error', 'tube')


def _parse_robot_types(reader: SchemaReader, root: Mapping[str, Any]) -> dict[str, RobotType]:
    """
    Read ``robot_types`` and the fleet-wide ``control.sampling_time_s`` of a mixed fleet.

    The top level then holds no type section but ``control`` with the sampling time only.
    """
    for key in _TYPE_SECTIONS:
        if key != 'control' and key in root:
            raise reader.fail(key, f'given with robot_types: expected {key} in each robot '
                              f'type (robot_types.<type>.{key}), not at the top level')
    control = _section(reader, root, 'control')
    for key in control:
        if key != 'sampling_time_s':
            raise reader.fail(f'control.{key}', f'given with robot_types: expected {key} in '
                              f'each robot type (robot_types.<type>.control.{key}); the top '
                              'level control holds only the fleet-wide sampling_time_s')
    sampling_time = reader.child('control').get_number(control, 'sampling_time_s',
                                                       positive=True)
    section = reader.mapping(root['robot_types'], 'robot_types',
                             'a mapping of robot type names to their sections')
    if not section:
        raise reader.fail('robot_types', 'expected at least one robot type (or no '
                          'robot_types: the top-level sections are then the only type)')
    types: dict[str, RobotType] = {}
    for type_name, value in section.items():
        key = f'robot_types.{type_name}'
        if not valid_robot_name(type_name):
            raise reader.fail(key, 'expected a robot type name that is a ROS name token (an '
                              'ASCII letter, then ASCII letters, digits or single '
                              f'underscores), got {show(type_name)}')
        at = reader.child(key)
        at.known(at.mapping(value), _TYPE_SECTIONS)
        types[type_name] = _parse_robot_type(at, value, sampling_time)
    return types


def parse_scenario(data: Any, file: str = '<scenario>', digest: str = '') -> Scenario:
    """
    Validate a parsed YAML document and build a :class:`Scenario`.

    Without ``robot_types`` the top-level sections are the fleet's only robot type; with
    it, every robot names its type and the per-type fields of the :class:`Scenario` refuse
    to be read without naming a robot (:class:`MixedFleetError`).

    Raises
    ------
    InputError
        for any mistake, naming file, key, robot and waypoint.

    """
    reader = SchemaReader(file, yaml_hints=True)
    if data is None:
        raise reader.fail('<top level>', 'the document is empty: expected a scenario mapping '
                          '(name, robot, nominal_speed_mps, control, ...)')
    root = reader.mapping(data, '<top level>')
    reader.known(root, _SCHEMA[''], strict=False)
    name = _string(reader, root, 'name')
    if 'robot_types' in root:
        types = _parse_robot_types(reader, root)
        band = min(kind.control.slip_band for kind in types.values())
        narrowest = min(types, key=lambda type_name: types[type_name].control.slip_band)
        environment = _parse_environment(
            reader, root, band, f' (the narrowest band of the robot types: '
            f'robot_types.{narrowest}.control.slip_band)')
        robots = _parse_robots(reader, root, environment, types)
        return Scenario(name=name, source=file, digest=digest, geometry=PER_ROBOT_TYPE,
                        nominal_speed=PER_ROBOT_TYPE, control=PER_ROBOT_TYPE,
                        limits=PER_ROBOT_TYPE, initial_error=PER_ROBOT_TYPE,
                        tube=PER_ROBOT_TYPE, environment=environment, robots=robots,
                        raw=root, robot_types=types)
    single = _parse_robot_type(reader, root)
    environment = _parse_environment(reader, root, single.control.slip_band)
    robots = _parse_robots(reader, root, environment, {'': single})
    return Scenario(name=name, source=file, digest=digest, geometry=single.geometry,
                    nominal_speed=single.nominal_speed, control=single.control,
                    limits=single.limits, initial_error=single.initial_error,
                    tube=single.tube, environment=environment, robots=robots, raw=root)


def _parse_environment(reader: SchemaReader, root: Mapping[str, Any],
                       slip_band: float, band_source: str = '') -> Environment:
    env = _section(reader, root, 'environment')
    at = reader.child('environment')
    if 'bounds_m' not in env:
        raise at.fail('bounds_m', 'missing required [[x_min, y_min], [x_max, y_max]]')
    bounds = at.points(env['bounds_m'], 'bounds_m', minimum=2,
                       coordinate_limit=COORDINATE_LIMIT_M)
    if bounds.shape[0] != 2 or not np.all(bounds[1] > bounds[0]):
        raise at.fail('bounds_m', 'expected [[x_min, y_min], [x_max, y_max]] with max > min')
    period = at.get_number(env, 'slip_variation_period_s', positive=True)
    default_mu = at.get_number(env, 'default_mu', positive=True, default=1.0)
    default_variation = at.get_number(env, 'default_variation', nonnegative=True,
                                      default=slip_band)
    _check_slip_range(at, 'default_mu', default_mu, default_variation, slip_band,
                      band_source)
    areas_value = at.sequence(env.get('areas', []), 'areas',
                              'a list of areas (write [] for none)')
    areas = []
    seen: set[str] = set()
    for index, area_value in enumerate(areas_value):
        item = at.item(index, 'areas')
        area = item.mapping(area_value)
        item.known(area, _SCHEMA['environment.areas[]'])
        area_name = _string(item, area, 'name')
        if area_name in seen:
            raise item.fail('name', f'duplicate area name {area_name!r}')
        seen.add(area_name)
        if 'polygon_m' not in area:
            raise item.fail('polygon_m', 'missing required polygon [[x, y], ...]')
        polygon = item.points(area['polygon_m'], 'polygon_m', minimum=3,
                              coordinate_limit=COORDINATE_LIMIT_M)
        for vertex in range(len(polygon)):
            if np.array_equal(polygon[vertex], polygon[(vertex + 1) % len(polygon)]):
                repeated = (vertex + 1) % len(polygon)
                raise item.fail(f'polygon_m[{repeated}]', 'repeated vertex: expected '
                                'distinct consecutive vertices (the polygon closes itself; '
                                'do not repeat the first vertex at the end)')
        crossing = _self_intersection(polygon)
        if crossing is not None:
            raise item.fail('polygon_m', f'expected a simple polygon, but edge '
                            f'{crossing[0]} (from vertex {crossing[0]}) touches edge '
                            f'{crossing[1]} (from vertex {crossing[1]})')
        if abs(_polygon_area(polygon)) < 1e-9:
            raise item.fail('polygon_m', 'expected a polygon with non-zero area')
        variation = item.get_number(area, 'variation', nonnegative=True)
        mu_left = item.get_number(area, 'mu_left', positive=True)
        mu_right = item.get_number(area, 'mu_right', positive=True)
        for side, mu in (('mu_left', mu_left), ('mu_right', mu_right)):
            _check_slip_range(item, side, mu, variation, slip_band, band_source)
        areas.append(Area(area_name, polygon, mu_left, mu_right, variation))
    return Environment(bounds=((bounds[0, 0], bounds[0, 1]), (bounds[1, 0], bounds[1, 1])),
                       slip_variation_period=period, default_mu=default_mu,
                       default_variation=default_variation, areas=tuple(areas))


def _check_slip_range(reader: SchemaReader, key: str, mu: float, variation: float,
                      slip_band: float, band_source: str = '') -> None:
    low, high = mu - variation, mu + variation
    if low < 1.0 - slip_band - 1e-12 or high > 1.0 + slip_band + 1e-12:
        raise reader.fail(key, f'expected the sliding coefficient range [{low:g}, {high:g}] '
                               f'inside the slip band [{1.0 - slip_band:g}, '
                               f'{1.0 + slip_band:g}] that the tube absorbs'
                               f'{band_source}')


def _parse_robots(reader: SchemaReader, root: Mapping[str, Any], environment: Environment,
                  types: Mapping[str, RobotType]) -> tuple[RobotPlan, ...]:
    """
    Read ``robots``; ``types`` are the robot types (``{'': type}`` without robot_types).

    In a mixed fleet every robot names one of ``types`` with ``type``; in a single-type
    scenario no robot may.
    """
    if 'robots' not in root:
        raise reader.fail('robots', 'missing required list of robots')
    robots_value = reader.sequence(root['robots'], 'robots', 'a list of robots')
    if not robots_value:
        raise reader.fail('robots', 'expected at least one robot')
    robots: list[RobotPlan] = []
    seen: set[str] = set()
    (x_min, y_min), (x_max, y_max) = environment.bounds
    for index, robot_value in enumerate(robots_value):
        item = reader.item(index, 'robots')
        robot = item.mapping(robot_value)
        named = robot.get('name') if valid_robot_name(robot.get('name')) else None
        item.known(robot, _SCHEMA['robots[]'], robot=named)
        robot_name = _string(item, robot, 'name')
        if not valid_robot_name(robot_name):
            raise item.fail('name', 'expected a ROS name token (an ASCII letter, then ASCII '
                            'letters, digits or single underscores), got '
                            f'{robot_name!r}')
        if robot_name in seen:
            raise item.fail('name', f'duplicate robot name {robot_name!r}: expected unique '
                            'names', robot=robot_name)
        seen.add(robot_name)
        at = item.for_robot(robot_name)
        robot_type = _robot_type(at, robot, types)
        if 'waypoints_m' not in robot:
            raise at.fail('waypoints_m', 'missing required list of waypoints')
        waypoints = at.points(robot['waypoints_m'], 'waypoints_m', robot_name, minimum=0,
                              coordinate_limit=COORDINATE_LIMIT_M)
        if waypoints.shape[0] < 2:
            raise at.fail('waypoints_m', 'expected at least 2 waypoints (one segment), got '
                          f'{waypoints.shape[0]}')
        lengths = np.hypot(*np.diff(waypoints, axis=0).T)
        for segment, length in enumerate(lengths):
            if length < 1e-6:
                raise at.fail('waypoints_m', 'zero-length segment: expected consecutive '
                              'waypoints to differ', waypoint=segment + 1)
        for point_index, (x, y) in enumerate(waypoints):
            if not (x_min <= x <= x_max and y_min <= y <= y_max):
                raise at.fail('waypoints_m', f'expected the waypoint ({x:g}, {y:g}) inside '
                              'environment.bounds_m', waypoint=point_index)
        robots.append(RobotPlan(robot_name, waypoints, robot_type))
    _check_ends(reader, robots, types)
    return tuple(robots)


def _robot_type(at: SchemaReader, robot: Mapping[str, Any],
                types: Mapping[str, RobotType]) -> str:
    """Return the type a robot names (``''`` in a single-type scenario)."""
    if '' in types:
        if 'type' in robot:
            raise at.fail('type', 'a robot type without robot_types: expected no type (the '
                          'top-level sections are the only robot type), or robot_types '
                          'defining it')
        return ''
    known = ', '.join(types)
    if 'type' not in robot:
        raise at.fail('type', f'missing required robot type: expected one of {known} '
                      '(robot_types)')
    value = robot['type']
    if not isinstance(value, str) or value not in types:
        raise at.fail('type', f'unknown robot type {show(value)}: expected one of {known} '
                      '(robot_types)')
    return value


def _check_ends(reader: SchemaReader, robots: Sequence[RobotPlan],
                types: Mapping[str, RobotType]) -> None:
    """
    Reject starts (and goals) closer than the pair's safety distance: the footprints overlap.

    Every robot waits at its start before departure and stays at its goal after arrival,
    so two starts (or two goals) closer than the safety distance (2 gamma; gamma_i +
    gamma_j in a mixed fleet) collide whatever the departure times.
    """
    for second in range(len(robots)):
        for first in range(second):
            a, b = robots[first], robots[second]
            gamma_a, gamma_b = types[a.robot_type].gamma, types[b.robot_type].gamma
            required = gamma_a + gamma_b
            for label, index in (('start', 0), ('goal', -1)):
                distance = float(np.hypot(*(a.waypoints[index] - b.waypoints[index])))
                if distance >= required:
                    continue
                waypoint = 0 if index == 0 else len(b.waypoints) - 1
                what = (f'{label} shared with robot {a.name!r}' if distance < 1e-6 else
                        f'{label} {distance:.4g} m from the {label} of robot {a.name!r}')
                if '' in types:
                    apart = f'2 gamma = {required:.4f} m apart'
                else:
                    apart = (f'gamma_{a.name} + gamma_{b.name} = {gamma_a:.4f} + '
                             f'{gamma_b:.4f} = {required:.4f} m apart (robot types '
                             f'{a.robot_type!r} and {b.robot_type!r})')
                raise reader.fail(f'robots[{second}].waypoints_m',
                                  f'{what}: expected distinct {label}s at least {apart} '
                                  '(the paper requires distinct starts and goals; closer '
                                  'footprints overlap)', robot=b.name, waypoint=waypoint)


def refuse_duplicate_keys(node: Optional[yaml.Node], file: Optional[str]) -> None:
    """
    Raise the precise error for the first mapping of ``node`` that repeats a key.

    PyYAML would silently keep the last value; the scenario and the delays file refuse it,
    naming both lines.
    """
    duplicate = _first_duplicate_key(node)
    if duplicate is not None:
        key, first, again = duplicate
        raise InputError(f'malformed YAML at line {again.line + 1}, column '
                         f'{again.column + 1}: duplicate key {key!r} (first at line '
                         f'{first.line + 1}); expected each key once', file=file)


def _first_duplicate_key(root: Optional[yaml.Node]) -> Optional[tuple[Any, Any, Any]]:
    """Find a mapping that repeats a key (PyYAML would silently keep the last value)."""
    stack = [root] if root is not None else []
    visited: set[int] = set()
    while stack:
        node = stack.pop()
        if id(node) in visited:
            continue
        visited.add(id(node))
        if isinstance(node, yaml.MappingNode):
            first_marks: dict[tuple[str, str], Any] = {}
            for key_node, value_node in node.value:
                if isinstance(key_node, yaml.ScalarNode) and key_node.tag != _MERGE_TAG:
                    identity = (key_node.tag, key_node.value)
                    if identity in first_marks:
                        return key_node.value, first_marks[identity], key_node.start_mark
                    first_marks[identity] = key_node.start_mark
                stack.extend((value_node, key_node))
        elif isinstance(node, yaml.SequenceNode):
            stack.extend(reversed(node.value))
    return None


def read_yaml(path: str | Path, what: str = 'scenario') -> tuple[Any, bytes]:
    """
    Read a UTF-8 YAML file strictly: its parsed document and its raw bytes.

    Duplicate mapping keys are rejected (PyYAML keeps the last one silently).

    Raises
    ------
    InputError
        the file is missing or unreadable, is not UTF-8, is not valid YAML,
            nests too deeply, or repeats a key; the message names the file and the line.

    """
    file = str(path)
    try:
        raw = Path(path).read_bytes()
    except (OSError, ValueError) as error:
        reason = getattr(error, 'strerror', None) or str(error)
        raise InputError(f'cannot read {what} file: {reason}', file=file) from None
    try:
        text = raw.decode('utf-8')
    except UnicodeDecodeError as error:
        line = raw[:error.start].count(b'\n') + 1
        raise InputError(f'expected a UTF-8 text file, found byte 0x{raw[error.start]:02x} '
                         f'at line {line}', file=file) from None
    loader: Optional[yaml.SafeLoader] = None
    try:
        loader = yaml.SafeLoader(text)
        node = loader.get_single_node()
        refuse_duplicate_keys(node, file)
        data = loader.construct_document(node) if node is not None else None
    except yaml.reader.ReaderError as error:
        line = text[:error.position].count('\n') + 1
        character = error.character
        code = character if isinstance(character, int) else ord(str(character)[:1] or '?')
        raise InputError(f'malformed YAML at line {line}: {error.reason} (character '
                         f'U+{code:04X})', file=file) from None
    except yaml.YAMLError as error:
        mark = getattr(error, 'problem_mark', None)
        where = f' at line {mark.line + 1}, column {mark.column + 1}' if mark else ''
        problem = getattr(error, 'problem', None) or 'not a YAML document'
        raise InputError(f'malformed YAML{where}: {problem}', file=file) from None
    except RecursionError:
        raise InputError('malformed YAML: nested too deeply', file=file) from None
    finally:
        if loader is not None:
            loader.dispose()
    return data, raw


def load_scenario(path: str | Path) -> Scenario:
    """
    Read and validate a scenario YAML file.

    Raises
    ------
    InputError
        the file is missing, is not valid YAML, or fails validation.

    """
    data, raw = read_yaml(path, 'scenario')
    digest = hashlib.sha256(raw).hexdigest()
    return parse_scenario(data, file=str(path), digest=digest)
