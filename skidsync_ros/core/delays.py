"""The delays file: the offline phase's output, a ROS 2 parameter file.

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
``delta_lower[i][j] == delta_upper[i][j] == 0``: the empty open interval (0, 0).
Infinite bounds (a robot parked at its start or goal in another's way) are ``.inf``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np
import yaml

from skidsync_ros.core.errors import InputError
from skidsync_ros.core.fileio import atomic_write_text
from skidsync_ros.core.trajectory import TimedTrajectory

FORMAT_VERSION = 1
Interval = tuple[float, float]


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
class DelaysData:
    """Everything the online nodes need from the offline phase."""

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
    scenario_name: str = ''
    scenario_digest: str = ''
    extra: dict[str, Any] = field(default_factory=dict)

    def index(self, robot: str) -> int:
        """Row of ``robot`` in the matrices."""
        return self.robots.index(robot)

    def pair_windows(self, first: str, second: str) -> list[Interval]:
        """Merged forbidden intervals of ``start_second - start_first`` (may be empty)."""
        if (first, second) in self.windows:
            return list(self.windows[(first, second)])
        if (second, first) in self.windows:
            return [(-hi, -lo) for lo, hi in reversed(self.windows[(second, first)])]
        return []

    def pair_hull(self, first: str, second: str) -> Optional[Interval]:
        """The paper's [lower, upper] of ``start_second - start_first``, None if no conflict."""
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


def delays_to_parameters(data: DelaysData) -> dict[str, Any]:
    """The ``ros__parameters`` mapping of a delays file (plain Python types only)."""
    windows: dict[str, dict[str, list[float]]] = {}
    for (first, second), intervals in data.windows.items():
        if intervals:
            windows.setdefault(first, {})[second] = [float(v) for iv in intervals for v in iv]
    n = data.tube.shape_matrix.shape[0]
    return {
        'format_version': FORMAT_VERSION,
        'scenario_name': data.scenario_name,
        'scenario_digest': data.scenario_digest,
        'method': data.method,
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
        'tube': {
            'xy': _flat(data.tube.xy_shape),
            'K': _flat(data.tube.gain),
            'K_shape': [2, int(n)],
            'P': _flat(data.tube.shape_matrix),
            'P_shape': [int(n), int(n)],
            'lambda': float(data.tube.contraction),
            'margin': float(data.tube.margin),
            'corner_level_max': float(data.tube.corner_level_max),
        },
        'trajectories': {name: traj.as_flat() for name, traj in data.trajectories.items()},
        'tube_levels': {name: _flat(table) for name, table in data.tube_levels.items()},
        'limits': {
            'error_box': [float(v) for v in data.error_box],
            'speed_min': float(data.speed_min),
            'speed_max': float(data.speed_max),
            'yaw_rate_max': float(data.yaw_rate_max),
        },
        **data.extra,
    }


def write_delays(path: str | Path, data: DelaysData, header: str = '') -> None:
    """Write a delays file atomically, as a ROS 2 parameter file for every node."""
    document = {'/**': {'ros__parameters': delays_to_parameters(data)}}
    text = yaml.safe_dump(document, sort_keys=False, default_flow_style=None, width=99)
    prefix = ''.join(f'# {line}\n' if line else '#\n' for line in header.splitlines())
    atomic_write_text(path, prefix + text)


def _nest(flat: Mapping[str, Any]) -> dict[str, Any]:
    """Turn rclpy's dotted parameter names into nested mappings."""
    nested: dict[str, Any] = {}
    for key, value in flat.items():
        node = nested
        parts = key.split('.')
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                break
        else:
            node[parts[-1]] = value
    return nested


class _Checker:
    def __init__(self, file: str) -> None:
        self.file = file

    def fail(self, key: str, message: str, robot: Optional[str] = None) -> InputError:
        return InputError(message, file=self.file, key=key, robot=robot)

    def get(self, data: Mapping[str, Any], key: str, prefix: str = '') -> Any:
        if key not in data:
            raise self.fail(prefix + key, 'missing required key')
        return data[key]

    def number(self, data: Mapping[str, Any], key: str, prefix: str = '',
               positive: bool = False) -> float:
        value = self.get(data, key, prefix)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(prefix + key, f'expected a number, got {value!r}')
        if not math.isfinite(float(value)):
            raise self.fail(prefix + key, f'expected a finite number, got {value}')
        if positive and float(value) <= 0:
            raise self.fail(prefix + key, f'expected a number > 0, got {value}')
        return float(value)

    def numbers(self, value: Any, key: str, length: Optional[int] = None,
                allow_inf: bool = False, robot: Optional[str] = None) -> np.ndarray:
        if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, np.ndarray)):
            raise self.fail(key, 'expected a list of numbers', robot)
        out = []
        for item in value:
            if isinstance(item, bool) or not isinstance(item, (int, float)):
                raise self.fail(key, f'expected a list of numbers, found {item!r}', robot)
            number = float(item)
            if math.isnan(number) or (not allow_inf and math.isinf(number)):
                raise self.fail(key, f'expected finite numbers, found {number}', robot)
            out.append(number)
        if length is not None and len(out) != length:
            raise self.fail(key, f'expected {length} numbers, got {len(out)}', robot)
        return np.asarray(out, dtype=float)

    def matrix(self, data: Mapping[str, Any], key: str, prefix: str,
               shape: Optional[tuple[int, int]] = None) -> np.ndarray:
        if shape is None:
            shape_value = self.get(data, key + '_shape', prefix)
            dims = self.numbers(shape_value, prefix + key + '_shape', 2)
            if np.any(dims < 1) or np.any(dims != np.round(dims)):
                raise self.fail(prefix + key + '_shape', 'expected two positive integers')
            shape = (int(dims[0]), int(dims[1]))
        values = self.numbers(self.get(data, key, prefix), prefix + key,
                              shape[0] * shape[1])
        return values.reshape(shape)


def parse_delays(parameters: Mapping[str, Any], file: str = '<delays>') -> DelaysData:
    """Validate a delays ``ros__parameters`` mapping (nested, or rclpy's dotted names).

    Raises:
        InputError: naming the file, key and robot of the first mistake.

    """
    check = _Checker(file)
    if not isinstance(parameters, Mapping):
        raise check.fail('ros__parameters', 'expected a mapping')
    params = _nest(parameters) if any('.' in str(k) for k in parameters) else dict(parameters)
    version = check.get(params, 'format_version')
    if version != FORMAT_VERSION:
        raise check.fail('format_version', f'expected {FORMAT_VERSION}, got {version!r}')
    robots_value = check.get(params, 'robots')
    if (not isinstance(robots_value, (Sequence, np.ndarray)) or isinstance(robots_value, str)
            or not robots_value or not all(isinstance(r, str) and r for r in robots_value)):
        raise check.fail('robots', 'expected a non-empty list of robot names')
    robots = [str(r) for r in robots_value]
    if len(set(robots)) != len(robots):
        raise check.fail('robots', 'expected unique robot names')
    n = len(robots)
    lower = check.matrix(params, 'delta_lower', '', (n, n)) if n else np.zeros((0, 0))
    upper = check.matrix(params, 'delta_upper', '', (n, n)) if n else np.zeros((0, 0))

    windows: dict[tuple[str, str], list[Interval]] = {}
    windows_value = params.get('windows', {}) or {}
    if not isinstance(windows_value, Mapping):
        raise check.fail('windows', 'expected a mapping robot -> robot -> intervals')
    for first, row in windows_value.items():
        if first not in robots:
            raise check.fail(f'windows.{first}', 'robot not listed in robots', first)
        if not isinstance(row, Mapping):
            raise check.fail(f'windows.{first}', 'expected a mapping robot -> intervals', first)
        for second, flat in row.items():
            key = f'windows.{first}.{second}'
            if second not in robots or second == first:
                raise check.fail(key, 'expected another robot listed in robots', second)
            values = check.numbers(flat, key, allow_inf=True, robot=second)
            if len(values) % 2 or not len(values):
                raise check.fail(key, 'expected pairs [lo1, hi1, lo2, hi2, ...]', second)
            pairs = [(float(values[k]), float(values[k + 1])) for k in range(0, len(values), 2)]
            for (lo, hi), following in zip(pairs, pairs[1:] + [None]):
                if not lo < hi or (following is not None and not hi < following[0]):
                    raise check.fail(key, 'expected sorted, disjoint intervals with lo < hi',
                                     second)
            windows[(first, second)] = pairs

    tube_value = check.get(params, 'tube')
    if not isinstance(tube_value, Mapping):
        raise check.fail('tube', 'expected a mapping')
    gain = check.matrix(tube_value, 'K', 'tube.')
    shape_matrix = check.matrix(tube_value, 'P', 'tube.')
    if shape_matrix.shape[0] != shape_matrix.shape[1] or gain.shape != (2, shape_matrix.shape[0]):
        raise check.fail('tube.K_shape', 'expected K of shape [2, n] with P of shape [n, n]')
    if np.linalg.eigvalsh(0.5 * (shape_matrix + shape_matrix.T)).min() <= 0:
        raise check.fail('tube.P', 'expected a positive definite matrix')
    tube = TubeData(
        gain=gain, shape_matrix=shape_matrix,
        xy_shape=check.matrix(tube_value, 'xy', 'tube.', (2, 2)),
        contraction=check.number(tube_value, 'lambda', 'tube.', positive=True),
        margin=check.number(tube_value, 'margin', 'tube.'),
        corner_level_max=check.number(tube_value, 'corner_level_max', 'tube.', positive=True),
    )

    trajectories: dict[str, TimedTrajectory] = {}
    levels: dict[str, np.ndarray] = {}
    traj_value = check.get(params, 'trajectories')
    level_value = check.get(params, 'tube_levels')
    for robot in robots:
        if not isinstance(traj_value, Mapping) or robot not in traj_value:
            raise check.fail(f'trajectories.{robot}', 'missing trajectory', robot)
        flat = check.numbers(traj_value[robot], f'trajectories.{robot}', robot=robot)
        if len(flat) < 6 or len(flat) % 3:
            raise check.fail(f'trajectories.{robot}', 'expected [x0, y0, t0, x1, y1, t1, ...] '
                             'with at least two waypoints', robot)
        table = flat.reshape(-1, 3)
        if table[0, 2] != 0.0 or np.any(np.diff(table[:, 2]) <= 0):
            raise check.fail(f'trajectories.{robot}', 'expected times starting at 0 and '
                             'strictly increasing', robot)
        trajectories[robot] = TimedTrajectory.from_flat(list(flat))
        if not isinstance(level_value, Mapping) or robot not in level_value:
            raise check.fail(f'tube_levels.{robot}', 'missing level schedule', robot)
        lv = check.numbers(level_value[robot], f'tube_levels.{robot}', robot=robot)
        if len(lv) < 2 or len(lv) % 2:
            raise check.fail(f'tube_levels.{robot}', 'expected [t0, c0, t1, c1, ...]', robot)
        levels[robot] = lv.reshape(-1, 2)

    limits = check.get(params, 'limits')
    if not isinstance(limits, Mapping):
        raise check.fail('limits', 'expected a mapping')
    box = check.numbers(check.get(limits, 'error_box', 'limits.'), 'limits.error_box', 3)
    known = {'format_version', 'scenario_name', 'scenario_digest', 'method', 'robots', 'gamma',
             'safety_distance', 'nominal_speed', 'sampling_time', 'delay_steps',
             'track_gauge', 'gear_radius', 'delta_lower', 'delta_upper', 'windows', 'tube',
             'trajectories', 'tube_levels', 'limits'}
    delay_steps = check.number(params, 'delay_steps')
    if delay_steps < 0 or delay_steps != int(delay_steps):
        raise check.fail('delay_steps', 'expected a non-negative integer')
    if gain.shape[1] != 3 + 2 * int(delay_steps):
        raise check.fail('tube.K_shape', f'expected [2, {3 + 2 * int(delay_steps)}] for '
                         f'delay_steps = {int(delay_steps)}')
    return DelaysData(
        robots=robots,
        gamma=check.number(params, 'gamma', positive=True),
        safety_distance=check.number(params, 'safety_distance', positive=True),
        nominal_speed=check.number(params, 'nominal_speed', positive=True),
        sampling_time=check.number(params, 'sampling_time', positive=True),
        delay_steps=int(delay_steps),
        track_gauge=check.number(params, 'track_gauge', positive=True),
        gear_radius=check.number(params, 'gear_radius', positive=True),
        delta_lower=lower, delta_upper=upper, windows=windows, trajectories=trajectories,
        tube_levels=levels, tube=tube, error_box=(float(box[0]), float(box[1]), float(box[2])),
        speed_min=check.number(limits, 'speed_min', 'limits.'),
        speed_max=check.number(limits, 'speed_max', 'limits.', positive=True),
        yaw_rate_max=check.number(limits, 'yaw_rate_max', 'limits.', positive=True),
        method=str(params.get('method', 'exact')),
        scenario_name=str(params.get('scenario_name', '')),
        scenario_digest=str(params.get('scenario_digest', '')),
        extra={k: v for k, v in params.items() if k not in known},
    )


def load_delays(path: str | Path) -> DelaysData:
    """Read and validate a delays file written by ``offline``.

    Raises:
        InputError: unreadable file, malformed YAML, or a missing or bad key.

    """
    file = str(path)
    try:
        text = Path(path).read_text(encoding='utf-8')
    except OSError as error:
        raise InputError(f'cannot read delays file: {error.strerror}', file=file) from None
    except UnicodeDecodeError:
        raise InputError('expected a UTF-8 text file', file=file) from None
    try:
        document = yaml.safe_load(text)
    except yaml.YAMLError as error:
        mark = getattr(error, 'problem_mark', None)
        where = f' at line {mark.line + 1}' if mark else ''
        raise InputError(f'malformed YAML{where}', file=file) from None
    if not isinstance(document, Mapping) or len(document) != 1:
        raise InputError('expected one node key (/**) holding ros__parameters', file=file)
    node_value = next(iter(document.values()))
    if not isinstance(node_value, Mapping) or 'ros__parameters' not in node_value:
        raise InputError('expected ros__parameters under the node key', file=file,
                         key=str(next(iter(document))))
    return parse_delays(node_value['ros__parameters'], file=file)
