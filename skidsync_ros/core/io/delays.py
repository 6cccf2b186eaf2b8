"""
The delays file: the offline phase's output, a ROS 2 parameter file.

Layout (documented in ``docs/delays-file.md``)::

    /**:
      ros__parameters:
        format_version: 1
        scenario_name: paper_indoor
        scenario_digest: <sha256 of the scenario file>
        method: exact
        robots: [robot1, robot2, robot3]       # row order of the matrices
        gamma: 0.4301                          # eq. 33, metres
        safety_distance: 0.8602                # 2 gamma, metres
        nominal_speed: 0.2                     # vD, m/s
        sampling_time: 0.1                     # Ts, s
        delay_steps: 4                         # Nbar
        track_gauge: 0.45                      # G, m
        gear_radius: 0.08                      # R, m
        delta_lower: [...]                     # N x N row-major; [i][j] bounds start_j - start_i
        delta_upper: [...]
        windows: {robot1: {robot2: [lo1, hi1, lo2, hi2]}}   # open intervals, seconds
        tube: {xy: [...], K: [...], K_shape: [2, n], P: [...], P_shape: [n, n], ...}
        trajectories: {robot1: [x0, y0, t0, x1, y1, t1, ...]}
        tube_levels: {robot1: [t0, c0, t1, c1, ...]}   # guaranteed level of xi'P xi
        limits: {error_box: [ex, ey, eth], speed_min: .., speed_max: .., yaw_rate_max: ..}

Entry ``[i][j]`` of ``delta_lower``/``delta_upper`` (eq. 36) is the hull of the forbidden
offsets ``start_j - start_i``. A pair that never conflicts has no ``windows`` entry and
``delta_lower[i][j] == delta_upper[i][j] == 0``: the empty open interval (0, 0); when no
pair conflicts, ``windows`` is left out altogether (rcl cannot parse an empty mapping).
Infinite bounds (a robot parked at its start or goal in another's way) are ``.inf``.
:func:`parse_delays` checks every key (with :class:`~skidsync_ros.core.io.schema.SchemaReader`)
and the consistency of the matrices with the windows; :func:`write_delays` refuses data
that would not load back.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
import math
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np
import yaml

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.common.intervals import Interval, negate_intervals
from skidsync_ros.core.io.fileio import atomic_write_text
from skidsync_ros.core.io.schema import is_number, SchemaReader, show
from skidsync_ros.core.io.scenario import (PER_ROBOT_TYPE, read_yaml, refuse_duplicate_keys,
                                           refuse_per_type_field, valid_robot_name)
from skidsync_ros.core.common.trajectory import TimedTrajectory

FORMAT_VERSION = 1

#: Longest robot name. rcl limits a fully qualified topic or service name to 247 characters
#: (255 - 8, rmw's RMW_TOPIC_MAX_NAME_LENGTH); the longest name a robot gets is its
#: tracker's ``/<robot>/tracker/set_parameters_atomically`` (name + 35 characters), so rcl
#: would take up to 212; we keep well inside, as most DDS tools display 63.
MAX_ROBOT_NAME_LENGTH = 63
#: Largest fleet the online nodes accept: start-up stays within seconds (docs/benchmarks.md).
MAX_ROBOTS = 100
#: Largest delays file the online nodes read, bytes: a file above it is refused before it
#: is parsed (rcl's parameter parser takes seconds per megabyte).
MAX_DELAYS_BYTES = 1_000_000


@dataclass
class TubeData:
    """The synthesised controller and tube, as stored in the delays file."""

    gain: np.ndarray                 # K, (2, n): du = K xi
    shape_matrix: np.ndarray         # P, (n, n): Gamma_0 = {xi' P xi <= 1}
    xy_shape: np.ndarray             # (2, 2) exact projection of P^-1 on (ex, ey)
    contraction: float               # lambda of the S-procedure
    margin: float                    # inter-sample + noise margin, metres
    corner_level_max: float          # largest level of xi' P xi the constraints allow


@dataclass
class RobotTypeData:
    """
    One robot type of a delays file: its footprint radius, loop, tube and limits.

    A single-type file has one, implicitly: its top-level keys
    (:meth:`DelaysData.type_data` builds it); a mixed fleet's file lists them under
    ``robot_types``.
    """

    gamma: float
    nominal_speed: float
    delay_steps: int
    track_gauge: float
    gear_radius: float
    tube: TubeData
    error_box: tuple[float, float, float]
    speed_min: float
    speed_max: float
    yaw_rate_max: float


#: The fields of :class:`DelaysData` that a mixed fleet has per robot type.
PER_TYPE_FIELDS = ('gamma', 'safety_distance', 'nominal_speed', 'delay_steps', 'track_gauge',
                   'gear_radius', 'tube', 'error_box', 'speed_min', 'speed_max',
                   'yaw_rate_max')
_TYPE_DATA_FIELDS = tuple(name for name in PER_TYPE_FIELDS if name != 'safety_distance')


@dataclass
class DelaysData:
    """
    Everything the online nodes need from the offline phase.

    A mixed fleet (:meth:`mixed_fleet`, ``robot_types`` in the file) has one
    :class:`RobotTypeData` per type and each robot's type in ``robot_type``; its
    per-type fields (:data:`PER_TYPE_FIELDS`) then refuse to be read
    (:class:`~skidsync_ros.core.io.scenario.MixedFleetError`): the per-robot accessors
    (:meth:`for_robot`, :meth:`tube_of`, :meth:`gamma_of`, :meth:`pair_safety_distance`)
    work for both kinds of file.
    """

    robots: list[str]
    gamma: float
    safety_distance: float
    nominal_speed: float
    sampling_time: float
    delay_steps: int
    track_gauge: float
    gear_radius: float
    delta_lower: np.ndarray
    delta_upper: np.ndarray
    windows: dict[tuple[str, str], list[Interval]]
    trajectories: dict[str, TimedTrajectory]
    tube_levels: dict[str, np.ndarray]     # (k, 2): rows (t, level), piecewise constant
    tube: TubeData
    error_box: tuple[float, float, float]
    speed_min: float
    speed_max: float
    yaw_rate_max: float
    method: str = 'exact'
    departure_tolerance: float = 0.0
    scenario_name: str = ''
    scenario_digest: str = ''
    extra: dict[str, Any] = field(default_factory=dict)
    robot_types: dict[str, RobotTypeData] = field(default_factory=dict)
    robot_type: dict[str, str] = field(default_factory=dict)

    def __getattribute__(self, name: str) -> Any:
        """Refuse a per-type field of a mixed fleet (MixedFleetError)."""
        value = object.__getattribute__(self, name)
        if value is PER_ROBOT_TYPE:
            refuse_per_type_field(self, name, value, None, name,
                                  list(object.__getattribute__(self, 'robot_types')),
                                  'DelaysData.for_robot(robot), tube_of, gamma_of or '
                                  'pair_safety_distance')
        return value

    @classmethod
    def mixed_fleet(cls, robot_types: Mapping[str, RobotTypeData],
                    robot_type: Mapping[str, str], **fleet: Any) -> DelaysData:
        """
        Build a mixed fleet's data: its types, each robot's type, the fleet-wide fields.

        ``fleet`` holds every field but :data:`PER_TYPE_FIELDS` (robots, sampling time,
        matrices, windows, trajectories, levels, ...).
        """
        return cls(**{name: PER_ROBOT_TYPE for name in PER_TYPE_FIELDS}, **fleet,
                   robot_types=dict(robot_types), robot_type=dict(robot_type))

    @property
    def mixed(self) -> bool:
        """Return True for a mixed fleet (``robot_types``: each robot has its type)."""
        return bool(self.robot_types)

    def type_of(self, robot: str) -> str:
        """Name of ``robot``'s type (``''`` in a single-type file)."""
        if robot not in self.robots:
            raise KeyError(robot)
        return self.robot_type[robot] if self.robot_types else ''

    def type_data(self, type_name: str) -> RobotTypeData:
        """Return a type's data (``''``: the single type of a single-type file)."""
        if not self.robot_types:
            if type_name != '':
                raise KeyError(type_name)
            return RobotTypeData(**{name: getattr(self, name) for name in _TYPE_DATA_FIELDS})
        return self.robot_types[type_name]

    def for_robot(self, robot: str) -> DelaysData:
        """
        Return the one-type view of ``robot``: these data with its type's fields.

        For a node that serves one robot (its tracker: gain, tube, nominal speed, limits,
        motor conversion). The view has every robot, window and trajectory of the fleet,
        but its ``gamma`` and ``safety_distance`` (2 gamma) are the robot's type's: a
        pair's distance is :meth:`pair_safety_distance` of the fleet's data. A
        single-type file is its own view.
        """
        if not self.robot_types:
            if robot not in self.robots:
                raise KeyError(robot)
            return self
        kind = self.robot_types[self.type_of(robot)]
        fields = {name: getattr(kind, name) for name in _TYPE_DATA_FIELDS}
        return dataclasses.replace(self, **fields, safety_distance=2.0 * kind.gamma,
                                   robot_types={}, robot_type={})

    def tube_of(self, robot: str) -> TubeData:
        """Return the tube and controller of ``robot``'s type."""
        return self.type_data(self.type_of(robot)).tube

    def gamma_of(self, robot: str) -> float:
        """Return the footprint radius of ``robot``'s type (eq. 33), metres."""
        return self.type_data(self.type_of(robot)).gamma

    def levels_of(self, robot: str) -> np.ndarray:
        """``robot``'s tube-level schedule, rows ``(t, level)`` (its own type's levels)."""
        return self.tube_levels[robot]

    def pair_safety_distance(self, first: str, second: str) -> float:
        """
        Return the distance the pair must keep, metres.

        A single-type file's ``safety_distance`` (2 gamma); in a mixed fleet
        ``gamma_first + gamma_second`` (the windows were computed with it).
        """
        if not self.robot_types:
            self.type_of(first), self.type_of(second)
            return float(self.safety_distance)
        return self.gamma_of(first) + self.gamma_of(second)

    def index(self, robot: str) -> int:
        """Row of ``robot`` in the matrices."""
        return self.robots.index(robot)

    def pair_windows(self, first: str, second: str) -> list[Interval]:
        """Return the merged forbidden intervals of ``start_second - start_first`` (or [])."""
        if (first, second) in self.windows:
            return list(self.windows[(first, second)])
        if (second, first) in self.windows:
            return negate_intervals(self.windows[(second, first)])
        return []

    def pair_hull(self, first: str, second: str) -> Optional[Interval]:
        """Return the paper's [lower, upper] of ``start_second - start_first``, or None."""
        i, j = self.index(first), self.index(second)
        lo, hi = float(self.delta_lower[i, j]), float(self.delta_upper[i, j])
        return None if lo >= hi else (lo, hi)

    def level_at(self, robot: str, t: float) -> float:
        """Guaranteed tube level of ``robot`` at time t after departure (>= 1)."""
        table = self.tube_levels[robot]
        row = int(np.searchsorted(table[:, 0], t, side='right')) - 1
        return float(table[max(row, 0), 1])


def _flat(matrix: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(matrix, dtype=float).ravel()]


def _plain(value: Any) -> Any:
    """Plain Python types for YAML (numpy scalars and arrays, tuples in ``extra``)."""
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {key: _plain(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    return value


def delays_to_parameters(data: DelaysData) -> dict[str, Any]:
    """Build the ``ros__parameters`` mapping of a delays file (plain Python types only)."""
    windows: dict[str, dict[str, list[float]]] = {}
    for (first, second), intervals in data.windows.items():
        if intervals:
            windows.setdefault(first, {})[second] = [float(v) for iv in intervals for v in iv]
    if data.mixed:
        return {
            'format_version': FORMAT_VERSION,
            'scenario_name': data.scenario_name,
            'scenario_digest': data.scenario_digest,
            'method': data.method,
            'departure_tolerance': float(data.departure_tolerance),
            'robots': list(data.robots),
            'robot_type': {robot: data.robot_type[robot] for robot in data.robots},
            'sampling_time': float(data.sampling_time),
            'delta_lower': _flat(data.delta_lower),
            'delta_upper': _flat(data.delta_upper),
            'windows': windows,
            'robot_types': {name: _type_parameters(kind)
                            for name, kind in data.robot_types.items()},
            'trajectories': {name: traj.as_flat() for name, traj in data.trajectories.items()},
            'tube_levels': {name: _flat(table) for name, table in data.tube_levels.items()},
            **_plain(data.extra),
        }
    return {
        'format_version': FORMAT_VERSION,
        'scenario_name': data.scenario_name,
        'scenario_digest': data.scenario_digest,
        'method': data.method,
        'departure_tolerance': float(data.departure_tolerance),
        'robots': list(data.robots),
        'gamma': float(data.gamma),
        'safety_distance': float(data.safety_distance),
        'nominal_speed': float(data.nominal_speed),
        'sampling_time': float(data.sampling_time),
        'delay_steps': int(data.delay_steps),
        'track_gauge': float(data.track_gauge),
        'gear_radius': float(data.gear_radius),
        'delta_lower': _flat(data.delta_lower),
        'delta_upper': _flat(data.delta_upper),
        'windows': windows,
        'tube': _tube_parameters(data.tube),
        'trajectories': {name: traj.as_flat() for name, traj in data.trajectories.items()},
        'tube_levels': {name: _flat(table) for name, table in data.tube_levels.items()},
        'limits': _limits_parameters(data),
        **_plain(data.extra),
    }


def _tube_parameters(tube: TubeData) -> dict[str, Any]:
    """Return a tube's section of the delays file (plain Python types)."""
    n = tube.shape_matrix.shape[0]
    return {
        'xy': _flat(tube.xy_shape),
        'K': _flat(tube.gain),
        'K_shape': [2, int(n)],
        'P': _flat(tube.shape_matrix),
        'P_shape': [int(n), int(n)],
        'lambda': float(tube.contraction),
        'margin': float(tube.margin),
        'corner_level_max': float(tube.corner_level_max),
    }


def _limits_parameters(kind: Any) -> dict[str, Any]:
    """Return the ``limits`` section of a robot type (a single-type file's or one type's)."""
    return {
        'error_box': [float(v) for v in kind.error_box],
        'speed_min': float(kind.speed_min),
        'speed_max': float(kind.speed_max),
        'yaw_rate_max': float(kind.yaw_rate_max),
    }


def _type_parameters(kind: RobotTypeData) -> dict[str, Any]:
    """Return the section of one robot type under ``robot_types.<type>`` (plain Python types)."""
    return {
        'gamma': float(kind.gamma),
        'nominal_speed': float(kind.nominal_speed),
        'delay_steps': int(kind.delay_steps),
        'track_gauge': float(kind.track_gauge),
        'gear_radius': float(kind.gear_radius),
        'tube': _tube_parameters(kind.tube),
        'limits': _limits_parameters(kind),
    }


# Plain scalars that rcl's parameter-file parser reads as a bool or a number, although
# YAML 1.1 (PyYAML) reads them as strings: such strings must be quoted in the file.
_RCL_BOOLEANS = {'y', 'yes', 'true', 'on', 'n', 'no', 'false', 'off'}


def _rcl_would_retype(text: str) -> bool:
    if text.lower() in _RCL_BOOLEANS or text.lower().lstrip('+-').startswith('0x'):
        return True
    try:
        float(text)
    except ValueError:
        return False
    return True


class _ParameterDumper(yaml.SafeDumper):
    """YAML for rcl: quote every string that rcl would otherwise read as a bool or number."""


def _represent_str(dumper: yaml.SafeDumper, text: str) -> yaml.ScalarNode:
    if _rcl_would_retype(text):
        return dumper.represent_scalar('tag:yaml.org,2002:str', text, style="'")
    return dumper.represent_str(text)


_ParameterDumper.add_representer(str, _represent_str)


def _prune_empty(value: Any) -> Any:
    """Drop empty mappings and lists: rcl cannot read them from a parameter file."""
    if isinstance(value, Mapping):
        pruned = {key: _prune_empty(item) for key, item in value.items()}
        return {key: item for key, item in pruned.items() if item != {} and item != []}
    return value


def write_delays(path: str | Path, data: DelaysData, header: str = '') -> None:
    """
    Validate ``data`` and write it atomically, as a ROS 2 parameter file for every node.

    The file holds exactly what :func:`parse_delays` accepts back: the data are checked
    with it before anything is written, so a bad file is never produced. Empty mappings
    and lists (``windows`` when no pair conflicts) are left out, because rcl's
    parameter-file parser rejects them.

    Raises
    ------
    InputError
        ``data`` would not load back (naming the key, with ``path`` as file).

    """
    parameters = delays_to_parameters(data)
    parse_delays(parameters, file=str(path))
    document = {'/**': {'ros__parameters': _prune_empty(parameters)}}
    text = yaml.dump(document, Dumper=_ParameterDumper, sort_keys=False,
                     default_flow_style=None, width=99)
    prefix = ''.join(f'# {line}\n' if line else '#\n' for line in header.splitlines())
    atomic_write_text(path, prefix + text)


_KNOWN = ('format_version', 'scenario_name', 'scenario_digest', 'method', 'robots', 'gamma',
          'safety_distance', 'nominal_speed', 'sampling_time', 'delay_steps', 'track_gauge',
          'gear_radius', 'delta_lower', 'delta_upper', 'windows', 'tube', 'trajectories',
          'tube_levels', 'limits', 'departure_tolerance', 'robot_types', 'robot_type')
#: Keys of a robot type's section ``robot_types.<type>`` of a mixed fleet's file.
_TYPE_KEYS = ('gamma', 'nominal_speed', 'delay_steps', 'track_gauge', 'gear_radius', 'tube',
              'limits')
_TUBE_KEYS = ('xy', 'K', 'K_shape', 'P', 'P_shape', 'lambda', 'margin', 'corner_level_max')
_LIMIT_KEYS = ('error_box', 'speed_min', 'speed_max', 'yaw_rate_max')


def _close(a: float, b: float) -> bool:
    """Equal to 1e-6 relative (and exactly equal when infinite)."""
    if math.isinf(a) or math.isinf(b):
        return a == b
    return abs(a - b) <= 1e-6 * max(1.0, abs(a), abs(b))


def _matrix(check: SchemaReader, data: Mapping[str, Any], key: str,
            shape: Optional[tuple[int, int]] = None, finite: bool = True) -> np.ndarray:
    """Read the row-major matrix ``data[key]``; without ``shape``, from ``data[key_shape]``."""
    if shape is None:
        shape_value = check.get(data, key + '_shape')
        dims = check.numbers(shape_value, key + '_shape', 2)
        if np.any(dims < 1) or np.any(dims != np.round(dims)):
            raise check.fail(key + '_shape', 'expected two positive integers, got '
                             f'{show(shape_value)}')
        shape = (int(dims[0]), int(dims[1]))
    size = shape[0] * shape[1]
    values = check.numbers(check.get(data, key), key, finite=finite)
    if len(values) != size:
        raise check.fail(key, f'expected {size} numbers (a {shape[0]} x {shape[1]} matrix, '
                         f'row-major), got {len(values)}')
    return values.reshape(shape)


def _symmetric_positive(check: SchemaReader, matrix: np.ndarray, key: str) -> None:
    """Refuse a matrix that is not symmetric positive definite (to 1e-6 relative)."""
    scale = float(np.max(np.abs(matrix)))
    if not np.allclose(matrix, matrix.T, rtol=0.0, atol=1e-6 * scale):
        raise check.fail(key, 'expected a symmetric matrix')
    try:
        with np.errstate(all='ignore'):
            smallest = float(np.linalg.eigvalsh(0.5 * (matrix + matrix.T)).min())
    except np.linalg.LinAlgError:
        smallest = math.nan
    if not smallest > 0.0:
        raise check.fail(key, 'expected a positive definite matrix')


def _insert(check: SchemaReader, nested: dict[str, Any], parts: list[str], value: Any) -> None:
    """Put ``value`` at ``parts`` in ``nested``; a name given twice is an error."""
    node = nested
    for depth, part in enumerate(parts[:-1]):
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise check.fail('.'.join(parts[:depth + 1]), 'given both as a value and as a '
                             f'prefix of {".".join(parts)!r}')
        node = child
    last = parts[-1]
    if isinstance(value, Mapping):
        target = node.setdefault(last, {})
        if not isinstance(target, dict):
            raise check.fail('.'.join(parts), 'given twice: as a value and as a mapping')
        for key, item in value.items():
            if not isinstance(key, str):
                raise check.fail('.'.join(parts) + f'.{key}',
                                 f'expected a text key, got {show(key)}')
            _insert(check, nested, parts + key.split('.'), item)
        return
    if last in node:
        raise check.fail('.'.join(parts), 'given twice (as a dotted name and nested)')
    node[last] = value


def _nest(flat: Mapping[str, Any], check: Optional[SchemaReader] = None) -> dict[str, Any]:
    """
    Turn rclpy's dotted parameter names (``tube.K``) into nested mappings.

    Nested and dotted forms may be mixed. For the delays file's own keys a name given
    twice, or both as a value and as a prefix, is an error. Other parameters (a node's
    own, such as ``use_sim_time`` or ``qos_overrides./clock...``) are kept as they are.
    """
    check = check or SchemaReader('<delays>')
    nested: dict[str, Any] = {}
    for key, value in flat.items():
        if not isinstance(key, str):
            raise check.fail(str(key), f'expected a text parameter name, got {show(key)}')
        parts = key.split('.')
        if parts[0] in _KNOWN:
            _insert(check, nested, parts, value)
        else:
            nested[key] = value
    return nested


def _parse_robots(check: SchemaReader, params: Mapping[str, Any]) -> list[str]:
    value = check.get(params, 'robots')
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if (not isinstance(value, Sequence) or isinstance(value, (str, bytes, bytearray))
            or not value):
        raise check.fail('robots', f'expected a non-empty list of robot names, got '
                         f'{show(value)}')
    if len(value) > MAX_ROBOTS:
        raise check.fail('robots', f'expected at most {MAX_ROBOTS} robots (the largest fleet '
                         f'the online nodes accept), got {len(value)}')
    for name in value:
        if not valid_robot_name(name):
            raise check.fail('robots', 'expected ROS name tokens (an ASCII letter, then ASCII '
                             f'letters, digits or single underscores), got {show(name)}')
        if len(name) > MAX_ROBOT_NAME_LENGTH:
            raise check.fail('robots', f'expected names of at most {MAX_ROBOT_NAME_LENGTH} '
                             f'characters, got one of {len(name)} ({show(name)})')
    robots = [str(name) for name in value]
    for index, name in enumerate(robots):
        if name in robots[:index]:
            raise check.fail('robots', f'duplicate robot name {name!r}: expected unique names',
                             name)
    return robots


def _parse_windows(check: SchemaReader, params: Mapping[str, Any],
                   robots: list[str]) -> dict[tuple[str, str], list[Interval]]:
    windows: dict[tuple[str, str], list[Interval]] = {}
    windows_value = check.mapping(params.get('windows', {}), 'windows',
                                  'a mapping robot -> robot -> intervals')
    for first, row in windows_value.items():
        if first not in robots:
            raise check.fail(f'windows.{first}', 'expected a robot listed in robots',
                             str(first))
        row = check.mapping(row, f'windows.{first}', 'a mapping robot -> intervals')
        for second, flat in row.items():
            key = f'windows.{first}.{second}'
            if second not in robots or second == first:
                raise check.fail(key, 'expected another robot listed in robots', str(second))
            values = check.numbers(flat, key, finite=False, robot=second)
            if len(values) % 2 or not len(values):
                raise check.fail(key, 'expected pairs [lo1, hi1, lo2, hi2, ...]', second)
            pairs = [(float(values[k]), float(values[k + 1])) for k in range(0, len(values), 2)]
            for (lo, hi), following in zip(pairs, pairs[1:] + [None]):
                if not lo < hi or (following is not None and not hi < following[0]):
                    raise check.fail(key, 'expected sorted, disjoint intervals with lo < hi '
                                     '(seconds; only the first lo may be -.inf and only the '
                                     'last hi .inf)', second)
            windows[(first, second)] = pairs
    for (first, second), pairs in windows.items():
        mirror = windows.get((second, first))
        expected = negate_intervals(pairs)
        if mirror is not None and (len(mirror) != len(expected) or not all(
                _close(a, b) for got, want in zip(mirror, expected)
                for a, b in zip(got, want))):
            raise check.fail(f'windows.{second}.{first}', 'expected the mirror image of '
                             f'windows.{first}.{second} (intervals of start_{first} - '
                             f'start_{second}: negated and in reverse order)', first)
    return windows


def _check_matrices(check: SchemaReader, robots: list[str], lower: np.ndarray, upper: np.ndarray,
                    windows: Mapping[tuple[str, str], list[Interval]]) -> None:
    """Check the eq. 36 matrices: zero diagonal, antisymmetric, covering every window."""
    for i, first in enumerate(robots):
        if lower[i, i] != 0.0 or upper[i, i] != 0.0:
            raise check.fail('delta_lower' if lower[i, i] != 0.0 else 'delta_upper',
                             f'expected 0 on the diagonal (entry [{i}][{i}])', first)
        for j, second in enumerate(robots):
            if i == j:
                continue
            lo, hi = float(lower[i, j]), float(upper[i, j])
            where = f'entry [{i}][{j}] ({first}, {second})'
            if lo > hi or (lo == hi and lo != 0.0) or lo == math.inf or hi == -math.inf:
                raise check.fail('delta_lower', f'expected lower <= upper at {where}, with '
                                 f'(0, 0) for a pair that never conflicts; got ({lo:g}, '
                                 f'{hi:g})', second)
            if not _close(float(lower[j, i]), -hi):
                raise check.fail('delta_lower', f'expected delta_lower[{j}][{i}] = '
                                 f'-delta_upper[{i}][{j}] = {-hi:g} (antisymmetry of eq. 36), '
                                 f'got {float(lower[j, i]):g}', second)
            if i > j:
                continue
            pairs = windows.get((first, second))
            if pairs is None and (second, first) in windows:
                pairs = [(-b, -a) for a, b in reversed(windows[(second, first)])]
            if not pairs:
                if lo < hi:
                    raise check.fail(f'windows.{first}.{second}', f'missing: delta_lower and '
                                     f'delta_upper at {where} say the pair conflicts for '
                                     f'offsets in ({lo:g}, {hi:g}) s', second)
                continue
            low, high = pairs[0][0], pairs[-1][1]
            if not (lo <= low or _close(lo, low)) or not (hi >= high or _close(hi, high)):
                raise check.fail('delta_lower' if not (lo <= low or _close(lo, low))
                                 else 'delta_upper',
                                 f'expected the hull at {where} to contain windows.{first}.'
                                 f'{second} = ({low:g} ... {high:g}), got ({lo:g}, {hi:g})',
                                 second)


def _parse_type(check: SchemaReader, params: Mapping[str, Any]) -> RobotTypeData:
    """
    Read one robot type's keys from ``params`` at ``check``'s path.

    The top level of a single-type file, or ``robot_types.<type>`` of a mixed fleet's:
    delay_steps, tube, limits, nominal_speed, gamma, track_gauge and gear_radius.
    """
    delay_steps = check.integer(check.get(params, 'delay_steps'), 'delay_steps', minimum=0,
                                maximum=1000, whole_floats=True)
    dim = 3 + 2 * delay_steps
    tube_value = check.mapping(check.get(params, 'tube'), 'tube', 'a mapping')
    check.known(tube_value, _TUBE_KEYS, 'tube')
    at = check.child('tube')
    gain = _matrix(at, tube_value, 'K')
    shape_matrix = _matrix(at, tube_value, 'P')
    if shape_matrix.shape != (dim, dim):
        raise check.fail('tube.P_shape', f'expected [{dim}, {dim}] (xi has 3 + 2 * '
                         f'delay_steps = {dim} entries), got {list(shape_matrix.shape)}')
    if gain.shape != (2, dim):
        raise check.fail('tube.K_shape', f'expected [2, {dim}] for delay_steps = '
                         f'{int(delay_steps)}, got {list(gain.shape)}')
    _symmetric_positive(check, shape_matrix, 'tube.P')
    xy_shape = _matrix(at, tube_value, 'xy', (2, 2))
    _symmetric_positive(check, xy_shape, 'tube.xy')
    contraction = at.get_number(tube_value, 'lambda', positive=True)
    if contraction >= 1.0:
        raise check.fail('tube.lambda', f'expected a contraction rate < 1, got {contraction:g}')
    corner_level_max = at.get_number(tube_value, 'corner_level_max', positive=True)
    if corner_level_max < 1.0:
        raise check.fail('tube.corner_level_max', f'expected a level >= 1, got '
                         f'{corner_level_max:g}')
    tube = TubeData(gain=gain, shape_matrix=shape_matrix, xy_shape=xy_shape,
                    contraction=contraction,
                    margin=at.get_number(tube_value, 'margin', nonnegative=True),
                    corner_level_max=corner_level_max)

    limits = check.mapping(check.get(params, 'limits'), 'limits', 'a mapping')
    check.known(limits, _LIMIT_KEYS, 'limits')
    at = check.child('limits')
    box = at.numbers(at.get(limits, 'error_box'), 'error_box', 3)
    if not np.all(box > 0.0):
        raise check.fail('limits.error_box', 'expected three bounds > 0 [ex m, ey m, eth rad]')
    speed_min = at.get_number(limits, 'speed_min', nonnegative=True)
    speed_max = at.get_number(limits, 'speed_max', positive=True)
    nominal_speed = check.get_number(params, 'nominal_speed', positive=True)
    if not speed_min < nominal_speed < speed_max:
        raise check.fail('nominal_speed', f'expected a speed strictly between limits.speed_min '
                         f'({speed_min:g}) and limits.speed_max ({speed_max:g}), got '
                         f'{nominal_speed:g}')
    gamma = check.get_number(params, 'gamma', positive=True)
    return RobotTypeData(
        gamma=gamma, nominal_speed=nominal_speed, delay_steps=int(delay_steps),
        track_gauge=check.get_number(params, 'track_gauge', positive=True),
        gear_radius=check.get_number(params, 'gear_radius', positive=True), tube=tube,
        error_box=(float(box[0]), float(box[1]), float(box[2])), speed_min=speed_min,
        speed_max=speed_max,
        yaw_rate_max=at.get_number(limits, 'yaw_rate_max', positive=True))


def _parse_robot_types(check: SchemaReader,
                       params: Mapping[str, Any]) -> dict[str, RobotTypeData]:
    """Read ``robot_types``: type name -> its section (:func:`_parse_type`)."""
    value = check.mapping(params['robot_types'], 'robot_types',
                          'a mapping robot type -> its tube, loop and limits')
    if not value:
        raise check.fail('robot_types', 'expected at least one robot type')
    types: dict[str, RobotTypeData] = {}
    for name, section in value.items():
        key = f'robot_types.{name}'
        if not valid_robot_name(name):
            raise check.fail(key, 'expected a robot type name that is a ROS name token, got '
                             f'{show(name)}')
        at = check.child(key)
        section = at.mapping(section, '', 'a mapping of the type\'s keys')
        at.known(section, _TYPE_KEYS)
        types[str(name)] = _parse_type(at, section)
    return types


def _parse_robot_type_map(check: SchemaReader, params: Mapping[str, Any], robots: list[str],
                          types: Mapping[str, RobotTypeData]) -> dict[str, str]:
    """Read ``robot_type``: every robot's type, one of ``robot_types``."""
    value = check.mapping(check.get(params, 'robot_type', 'mapping robot -> robot type'),
                          'robot_type', 'a mapping robot -> robot type')
    for name in value:
        if name not in robots:
            raise check.fail(f'robot_type.{name}', 'expected a robot listed in robots',
                             str(name))
    known = ', '.join(types)
    out: dict[str, str] = {}
    for robot in robots:
        key = f'robot_type.{robot}'
        if robot not in value:
            raise check.fail(key, f'missing robot type: expected one of {known}', robot)
        kind = value[robot]
        if not isinstance(kind, str) or kind not in types:
            raise check.fail(key, f'unknown robot type {show(kind)}: expected one of {known} '
                             '(robot_types)', robot)
        out[robot] = kind
    return out


def _parse_references(check: SchemaReader, params: Mapping[str, Any], robots: list[str],
                      types: Mapping[str, RobotTypeData], robot_type: Mapping[str, str]
                      ) -> tuple[dict[str, TimedTrajectory], dict[str, np.ndarray]]:
    """Read ``trajectories`` and ``tube_levels``, each robot against its own type's bounds."""
    trajectories: dict[str, TimedTrajectory] = {}
    levels: dict[str, np.ndarray] = {}
    traj_value = check.mapping(check.get(params, 'trajectories'), 'trajectories',
                               'a mapping robot -> [x0, y0, t0, ...]')
    level_value = check.mapping(check.get(params, 'tube_levels'), 'tube_levels',
                                'a mapping robot -> [t0, c0, ...]')
    for section, value in (('trajectories', traj_value), ('tube_levels', level_value)):
        for name in value:
            if name not in robots:
                raise check.fail(f'{section}.{name}', 'expected a robot listed in robots',
                                 str(name))
    for robot in robots:
        kind = types[robot_type[robot]]
        speed_max, corner_level_max = kind.speed_max, kind.tube.corner_level_max
        prefix = f'robot_types.{robot_type[robot]}.' if robot_type[robot] else ''
        key = f'trajectories.{robot}'
        if robot not in traj_value:
            raise check.fail(key, 'missing trajectory', robot)
        flat = check.numbers(traj_value[robot], key, robot=robot)
        if len(flat) < 6 or len(flat) % 3:
            raise check.fail(key, 'expected [x0, y0, t0, x1, y1, t1, ...] with at least two '
                             'waypoints', robot)
        table = flat.reshape(-1, 3)
        if table[0, 2] != 0.0 or np.any(np.diff(table[:, 2]) <= 0):
            raise check.fail(key, 'expected times starting at 0 and strictly increasing',
                             robot)
        with np.errstate(all='ignore'):
            speeds = np.hypot(*np.diff(table[:, :2], axis=0).T) / np.diff(table[:, 2])
        if not np.all(speeds <= speed_max * (1.0 + 1e-9)):
            segment = int(np.argmax(~(speeds <= speed_max * (1.0 + 1e-9))))
            raise check.fail(key, f'expected segment speeds <= {prefix}limits.speed_max '
                             f'({speed_max:g} m/s), segment {segment} needs '
                             f'{speeds[segment]:g} m/s', robot)
        trajectories[robot] = TimedTrajectory.from_flat(list(flat))
        key = f'tube_levels.{robot}'
        if robot not in level_value:
            raise check.fail(key, 'missing level schedule', robot)
        lv = check.numbers(level_value[robot], key, robot=robot)
        if len(lv) < 2 or len(lv) % 2:
            raise check.fail(key, 'expected [t0, c0, t1, c1, ...]', robot)
        schedule = lv.reshape(-1, 2)
        if np.any(np.diff(schedule[:, 0]) <= 0):
            raise check.fail(key, 'expected strictly increasing times', robot)
        if np.any(schedule[:, 1] < 1.0) or np.any(schedule[:, 1] > corner_level_max
                                                  * (1.0 + 1e-9)):
            raise check.fail(key, f'expected levels in [1, {prefix}tube.corner_level_max = '
                             f'{corner_level_max:g}]', robot)
        levels[robot] = schedule
    return trajectories, levels


def parse_delays(parameters: Mapping[str, Any], file: str = '<delays>') -> DelaysData:
    """
    Validate a delays ``ros__parameters`` mapping (nested, or rclpy's dotted names).

    Raises
    ------
    InputError
        naming the file, key and robot of the first mistake.

    """
    check = SchemaReader(file)
    if not isinstance(parameters, Mapping):
        raise check.fail('ros__parameters', f'expected a mapping, got {show(parameters)}')
    params = _nest(parameters, check)
    version = check.get(params, 'format_version')
    if not (is_number(version) and isinstance(version, (int, np.integer))
            and version == FORMAT_VERSION):
        raise check.fail('format_version', f'expected {FORMAT_VERSION}, got {show(version)}')
    robots = _parse_robots(check, params)
    n = len(robots)
    lower = _matrix(check, params, 'delta_lower', (n, n), finite=False)
    upper = _matrix(check, params, 'delta_upper', (n, n), finite=False)
    windows = _parse_windows(check, params, robots)
    _check_matrices(check, robots, lower, upper, windows)

    if 'robot_types' in params:
        for name in _TYPE_KEYS + ('safety_distance',):
            if name in params:
                raise check.fail(name, f'given with robot_types: expected {name} in each robot '
                                 f'type (robot_types.<type>.{name}), not at the top level')
        types = _parse_robot_types(check, params)
        robot_type = _parse_robot_type_map(check, params, robots, types)
    else:
        types = {'': _parse_type(check, params)}
        robot_type = {robot: '' for robot in robots}
        gamma = types[''].gamma
        safety_distance = check.get_number(params, 'safety_distance', positive=True)
        if safety_distance < 2.0 * gamma * (1.0 - 1e-9):
            raise check.fail('safety_distance', f'expected at least 2 gamma = {2.0 * gamma:g} '
                             f'm, got {safety_distance:g}')
    trajectories, levels = _parse_references(check, params, robots, types, robot_type)
    fleet = dict(
        robots=robots,
        sampling_time=check.get_number(params, 'sampling_time', positive=True),
        delta_lower=lower, delta_upper=upper, windows=windows, trajectories=trajectories,
        tube_levels=levels,
        method=check.string(params.get('method', 'exact'), 'method'),
        departure_tolerance=_departure_tolerance(check, params),
        scenario_name=check.string(params.get('scenario_name', ''), 'scenario_name',
                                   nonempty=False),
        scenario_digest=check.string(params.get('scenario_digest', ''), 'scenario_digest',
                                     nonempty=False),
        extra={k: v for k, v in params.items() if k not in _KNOWN},
    )
    if '' not in types:
        return DelaysData.mixed_fleet(types, robot_type, **fleet)
    single = types['']
    return DelaysData(safety_distance=safety_distance,
                      **{name: getattr(single, name) for name in _TYPE_DATA_FIELDS}, **fleet)


def _departure_tolerance(check: SchemaReader, params: Mapping[str, Any]) -> float:
    """Return optional ``departure_tolerance`` (s, >= 0): the windows are widened by it."""
    return check.get_number(params, 'departure_tolerance', nonnegative=True, default=0.0)


def check_delays_size(path: str | Path) -> None:
    """
    Refuse a delays file larger than :data:`MAX_DELAYS_BYTES` before anything parses it.

    Raises
    ------
    InputError
        the file is too large (a missing file is left to the reader's message).

    """
    try:
        size = Path(path).stat().st_size
    except OSError:
        return
    if size > MAX_DELAYS_BYTES:
        raise InputError(f'delays file of {size} bytes: expected at most {MAX_DELAYS_BYTES} '
                         f'bytes (fleets of at most {MAX_ROBOTS} robots)', file=str(path))


def read_delays_document(path: str | Path) -> Any:
    """
    Parse a delays file's YAML strictly (repeated keys refused), with libyaml when present.

    The same rules as :func:`skidsync_ros.core.io.scenario.read_yaml` (whose messages name the
    key and both lines); libyaml composes a large file about ten times faster than
    PyYAML's pure-Python reader. Any YAML error is reported by ``read_yaml`` itself.

    Raises
    ------
    InputError
        too large, unreadable, not UTF-8, malformed, or a repeated key.

    """
    check_delays_size(path)
    loader_class = getattr(yaml, 'CSafeLoader', None)
    if loader_class is None:
        return read_yaml(path, 'delays')[0]
    try:
        text = Path(path).read_bytes().decode('utf-8')
    except (OSError, ValueError):
        return read_yaml(path, 'delays')[0]        # raises the precise message
    loader = loader_class(text)
    try:
        node = loader.get_single_node()
        refuse_duplicate_keys(node, str(path))
        return loader.construct_document(node) if node is not None else None
    except (yaml.YAMLError, RecursionError):
        return read_yaml(path, 'delays')[0]        # raises the precise message
    finally:
        loader.dispose()


def load_delays(path: str | Path) -> DelaysData:
    """
    Read and validate a delays file written by ``offline``.

    Raises
    ------
    InputError
        too large or unreadable file, malformed YAML, a repeated key, or a missing or
            bad key.

    """
    file = str(path)
    document = read_delays_document(path)
    if not isinstance(document, Mapping) or len(document) != 1:
        raise InputError('expected one node key (/**) holding ros__parameters', file=file)
    node_key, node_value = next(iter(document.items()))
    if not isinstance(node_value, Mapping) or 'ros__parameters' not in node_value:
        raise InputError('expected ros__parameters under the node key', file=file,
                         key=str(node_key))
    return parse_delays(node_value['ros__parameters'], file=file)
