"""
The delays file (core/io/delays.py, docs/delays-file.md): round trip, atomicity, bad input.

A delays file that is silently misread can make robots collide, so every bad file must
raise InputError naming the file and the key; the fuzz test checks that parse_delays never
fails with another exception and that what it accepts is consistent. Past bugs are kept as
test/regressions/delays_*.yaml.
"""

from __future__ import annotations

import copy
import errno
import math
import os
from pathlib import Path
import re
from typing import Any, Callable, Optional

from hypothesis import given, HealthCheck, settings, strategies as st
import numpy as np
import pytest
import yaml

from skidsync_ros.core.io import delays as delays_module
from skidsync_ros.core.io import fileio
from skidsync_ros.core.io.delays import (DelaysData, delays_to_parameters, FORMAT_VERSION,
                                         load_delays, parse_delays, write_delays)
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.io.scenario import valid_robot_name
from support.fixtures import make_delays
from support.regressions import expectation

INF = math.inf
WAYPOINTS = {'r1': [[0.0, 0.0], [20.0, 0.0]],
             'r2': [[10.0, -10.0], [10.0, 10.0]],
             'r3': [[0.0, 5.0], [10.0, 5.0], [10.0, 15.0]]}
# r1-r2 cross once; r1-r3 are forbidden at both ends (half-infinite windows); r2-r3 never.
WINDOWS = {('r1', 'r2'): [(-9.688, 9.688)],
           ('r1', 'r3'): [(-INF, -3.5), (2.25, INF)]}
REGRESSIONS = Path(__file__).resolve().parent / 'regressions'
DOC = Path(__file__).resolve().parents[1] / 'docs' / 'delays-file.md'


def fleet(**kwargs: Any) -> DelaysData:
    """Build the test fleet: three robots, finite and half-infinite windows."""
    return make_delays(WAYPOINTS, windows=WINDOWS, **kwargs)


def nested_parameters() -> dict[str, Any]:
    """Return A valid ros__parameters mapping, as a fresh structure."""
    return copy.deepcopy(delays_to_parameters(fleet()))


def flatten(parameters: dict[str, Any], prefix: str = '') -> dict[str, Any]:
    """Return the rclpy form: one dotted name per leaf (``tube.K``, ``windows.r1.r2``)."""
    flat: dict[str, Any] = {}
    for key, value in parameters.items():
        if isinstance(value, dict) and value:
            flat.update(flatten(value, f'{prefix}{key}.'))
        elif not isinstance(value, dict):
            flat[prefix + key] = value
    return flat


def write_parameters(tmp_path: Path, parameters: Any, name: str = 'delays.yaml') -> Path:
    """Write a parameter mapping as a delays file without validating it."""
    path = tmp_path / name
    path.write_text(yaml.safe_dump({'/**': {'ros__parameters': parameters}}, sort_keys=False),
                    encoding='utf-8')
    return path


def rejected(path: Path, key: Optional[str], *expected: str,
             robot: Optional[str] = None) -> str:
    """Load ``path``; the InputError must name the file and the key, and say why."""
    with pytest.raises(InputError) as info:
        load_delays(path)
    error = info.value
    message = str(error)
    assert '\n' not in message, message
    assert error.file == str(path) and message.startswith(str(path)), message
    assert error.key == key, message
    if key is not None:
        assert f'key {key!r}' in message, message
    if robot is not None:
        assert error.robot == robot and f'robot {robot!r}' in message, message
    for fragment in expected:
        assert fragment in message, message
    return message


def assert_same(loaded: DelaysData, data: DelaysData) -> None:
    """Every field survives the round trip exactly."""
    assert loaded.robots == data.robots
    for name in ('gamma', 'safety_distance', 'nominal_speed', 'sampling_time', 'delay_steps',
                 'track_gauge', 'gear_radius', 'speed_min', 'speed_max', 'yaw_rate_max',
                 'method', 'scenario_name', 'scenario_digest'):
        assert getattr(loaded, name) == getattr(data, name), name
    assert loaded.error_box == tuple(float(v) for v in data.error_box)
    assert np.array_equal(loaded.delta_lower, data.delta_lower)
    assert np.array_equal(loaded.delta_upper, data.delta_upper)
    assert loaded.windows == {key: list(value) for key, value in data.windows.items()}
    for robot in data.robots:
        assert np.array_equal(loaded.trajectories[robot].waypoints,
                              data.trajectories[robot].waypoints)
        assert np.array_equal(loaded.trajectories[robot].times, data.trajectories[robot].times)
        assert np.array_equal(loaded.tube_levels[robot], data.tube_levels[robot])
    for name in ('gain', 'shape_matrix', 'xy_shape'):
        assert np.array_equal(getattr(loaded.tube, name), getattr(data.tube, name)), name
    for name in ('contraction', 'margin', 'corner_level_max'):
        assert getattr(loaded.tube, name) == getattr(data.tube, name), name


# --- round trip ---------------------------------------------------------------------------

def test_round_trip(tmp_path: Path) -> None:
    data = fleet()
    data.tube_levels['r3'] = np.array([[0.0, 1.0], [50.0, 2.5], [60.0, 1.0]])
    data.extra = {'offline_seconds': 1.5, 'notes': ['a', 'b']}
    path = tmp_path / 'delays.yaml'
    write_delays(path, data, header='skidsync_ros delays file\n\nscenario: test')
    loaded = load_delays(path)
    assert_same(loaded, data)
    assert loaded.extra == {'offline_seconds': 1.5, 'notes': ['a', 'b']}
    assert loaded.pair_windows('r3', 'r1') == [(-INF, -2.25), (3.5, INF)]
    assert loaded.pair_hull('r1', 'r3') == (-INF, INF)
    assert loaded.pair_hull('r2', 'r3') is None
    assert loaded.level_at('r3', 55.0) == 2.5
    text = path.read_text(encoding='utf-8')
    assert text.startswith('# skidsync_ros delays file\n#\n# scenario: test\n/**:\n')
    assert '  ros__parameters:\n' in text


def test_eq36_convention_in_the_file(tmp_path: Path) -> None:
    """Entry [i][j] (row-major) bounds start_j - start_i; a conflict-free pair is (0, 0)."""
    path = tmp_path / 'delays.yaml'
    write_delays(path, fleet())
    parameters = yaml.safe_load(path.read_text())['/**']['ros__parameters']
    lower = np.reshape(parameters['delta_lower'], (3, 3))
    upper = np.reshape(parameters['delta_upper'], (3, 3))
    assert (lower[0, 1], upper[0, 1]) == (-9.688, 9.688)        # start_r2 - start_r1
    assert (lower[0, 2], upper[0, 2]) == (-INF, INF)            # hull of two windows
    assert (lower[1, 2], upper[1, 2]) == (0.0, 0.0)             # r2, r3 never conflict
    assert np.array_equal(lower, -upper.T)
    assert parameters['windows']['r1']['r3'] == [-INF, -3.5, 2.25, INF]
    assert parameters['windows']['r3']['r1'] == [-INF, -2.25, 3.5, INF]
    assert 'r2' not in parameters['windows'].get('r3', {})
    assert '.inf' in path.read_text() and '-.inf' in path.read_text()


def test_round_trip_without_conflicts(tmp_path: Path) -> None:
    """No pair conflicts: ``windows`` is left out (rcl cannot read an empty mapping)."""
    data = make_delays({'r1': [[0.0, 0.0], [20.0, 0.0]], 'r2': [[0.0, 5.0], [20.0, 5.0]]})
    path = tmp_path / 'delays.yaml'
    write_delays(path, data)
    assert 'windows' not in path.read_text()
    loaded = load_delays(path)
    assert_same(loaded, data)
    assert loaded.windows == {} and loaded.pair_hull('r1', 'r2') is None


def test_names_that_rcl_would_retype_are_quoted(tmp_path: Path) -> None:
    data = make_delays({'y': [[0.0, 0.0], [20.0, 0.0]], 'nan': [[10.0, -10.0], [10.0, 10.0]]},
                       windows={('y', 'nan'): [(-9.0, 9.0)]})
    data.scenario_name = 'on'
    path = tmp_path / 'delays.yaml'
    write_delays(path, data)
    text = path.read_text()
    assert "'y'" in text and "'nan'" in text and "scenario_name: 'on'" in text
    assert_same(load_delays(path), data)


def rclpy_parameters(path: Path) -> dict[str, Any]:
    """Return the parameters a node started with ``--params-file path`` sees (dotted)."""
    rclpy = pytest.importorskip('rclpy')
    from rclpy.node import Node
    from support.ros_harness import domain_id
    context = rclpy.Context()
    rclpy.init(args=['--ros-args', '--params-file', str(path)], context=context,
               domain_id=domain_id(__file__))
    try:
        node = Node('delays_reader', context=context,
                    automatically_declare_parameters_from_overrides=True)
        try:
            return {name: parameter.value
                    for name, parameter in node.get_parameters_by_prefix('').items()}
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


@pytest.mark.parametrize('waypoints, windows', [
    (WAYPOINTS, WINDOWS),
    ({'r1': [[0.0, 0.0], [20.0, 0.0]], 'r2': [[0.0, 5.0], [20.0, 5.0]]}, {}),
    ({'y': [[0.0, 0.0], [20.0, 0.0]], 'inf': [[10.0, -10.0], [10.0, 10.0]]},
     {('y', 'inf'): [(-9.0, 9.0)]}),
])
def test_rcl_reads_the_written_file(tmp_path: Path, waypoints: dict[str, Any],
                                    windows: dict[Any, Any]) -> None:
    """What write_delays writes, rcl's parameter-file parser reads back unchanged."""
    data = make_delays(waypoints, windows=windows)
    path = tmp_path / 'delays.yaml'
    write_delays(path, data)
    values = rclpy_parameters(path)
    assert 'tube.K' in values and not any(isinstance(v, dict) for v in values.values())
    assert_same(parse_delays(values, file='<rclpy>'), data)


# --- rclpy-style dotted names ----------------------------------------------------------

def test_dotted_names_parse_like_nested(tmp_path: Path) -> None:
    nested = nested_parameters()
    flat = flatten(nested)
    assert 'windows.r1.r2' in flat and 'tube.K' in flat and 'limits.speed_max' in flat
    assert 'trajectories.r3' in flat and 'tube_levels.r1' in flat
    assert not any(isinstance(value, dict) for value in flat.values())
    assert_same(parse_delays(flat), parse_delays(nested))
    assert_same(parse_delays(flat), fleet())


def test_dotted_and_nested_names_may_be_mixed() -> None:
    flat = flatten(nested_parameters())
    mixed = {key: value for key, value in flat.items() if not key.startswith('tube.')}
    mixed['tube'] = nested_parameters()['tube']
    assert_same(parse_delays(mixed), fleet())


def test_other_node_parameters_are_kept_in_extra() -> None:
    flat = flatten(nested_parameters())
    flat.update({'use_sim_time': True, 'qos_overrides./clock.subscription.depth': 5,
                 'qos_overrides': 'x'})
    data = parse_delays(flat)
    assert data.extra['use_sim_time'] is True
    assert data.extra['qos_overrides./clock.subscription.depth'] == 5


@pytest.mark.parametrize('change, key, expected', [
    (lambda p: p.update({'tube.K': p['tube']['K']}), 'tube.K', 'given twice'),
    (lambda p: p.update({'gamma.x': 1.0}), 'gamma', 'given both as a value and as a prefix'),
    (lambda p: p.update({'windows.r1.r2': [-9.688, 9.688]}), 'windows.r1.r2', 'given twice'),
    (lambda p: p.update({7: 1.0}), '7', 'expected a text parameter name'),
    (lambda p: p['windows'].update({3: {}}), 'windows.3', 'expected a text key'),
])
def test_clashing_names(change: Callable[[dict[str, Any]], None], key: str,
                        expected: str) -> None:
    parameters = nested_parameters()
    change(parameters)
    with pytest.raises(InputError) as info:
        parse_delays(parameters, file='<p>')
    assert info.value.key == key and expected in str(info.value), str(info.value)


# --- atomic write ---------------------------------------------------------------------

class _FailingHandle:
    """A file handle that writes half of the text, then fails like a full disk."""

    def __init__(self, handle: Any) -> None:
        self.handle = handle

    def __enter__(self) -> '_FailingHandle':
        return self

    def __exit__(self, *args: Any) -> None:
        self.handle.close()

    def write(self, text: str) -> int:
        self.handle.write(text[:len(text) // 2])
        self.handle.flush()
        raise OSError(errno.ENOSPC, 'No space left on device')

    def flush(self) -> None:
        self.handle.flush()

    def fileno(self) -> int:
        return self.handle.fileno()


def old_file(tmp_path: Path) -> tuple[Path, bytes]:
    """Return A valid delays file already in place."""
    path = tmp_path / 'delays.yaml'
    write_delays(path, make_delays({'r1': [[0.0, 0.0], [20.0, 0.0]]}))
    return path, path.read_bytes()


def test_failed_write_leaves_the_old_file(tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    path, before = old_file(tmp_path)
    real_fdopen = os.fdopen
    monkeypatch.setattr(fileio.os, 'fdopen',
                        lambda *args, **kwargs: _FailingHandle(real_fdopen(*args, **kwargs)))
    with pytest.raises(OSError, match='No space left'):
        write_delays(path, fleet())
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ['delays.yaml']
    assert load_delays(path).robots == ['r1']


def test_failed_rename_leaves_the_old_file(tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    path, before = old_file(tmp_path)
    seen: list[str] = []

    def failing_replace(source: Any, target: Any) -> None:
        seen.append(Path(source).read_text())        # the complete new text was there
        raise OSError(errno.EIO, 'Input/output error')
    monkeypatch.setattr(fileio.os, 'replace', failing_replace)
    with pytest.raises(OSError, match='Input/output error'):
        write_delays(path, fleet())
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ['delays.yaml']
    assert seen and "robots: [r1, r2, r3]" in seen[0]


def test_interrupted_write_leaves_the_old_file(tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """Even an interrupt (not an Exception) during fsync removes the temporary file."""
    path, before = old_file(tmp_path)

    def interrupted(descriptor: int) -> None:
        raise KeyboardInterrupt
    monkeypatch.setattr(fileio.os, 'fsync', interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_delays(path, fleet())
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ['delays.yaml']


def test_invalid_data_is_never_written(tmp_path: Path) -> None:
    path, before = old_file(tmp_path)
    data = fleet()
    data.gamma = math.nan
    with pytest.raises(InputError) as info:
        write_delays(path, data)
    assert info.value.key == 'gamma' and info.value.file == str(path)
    data = fleet()
    data.windows = {}           # the matrices still say r1-r2 conflict
    with pytest.raises(InputError, match='windows.r1.r2'):
        write_delays(path, data)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ['delays.yaml']


# --- bad files ------------------------------------------------------------------------

def test_missing_file(tmp_path: Path) -> None:
    rejected(tmp_path / 'nope.yaml', None, 'cannot read delays file', 'No such file')


def test_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / 'delays.yaml'
    path.write_bytes(b'# caf\xe9\n/**:\n  ros__parameters: {}\n')
    rejected(path, None, 'expected a UTF-8 text file', 'line 1')


def test_malformed_yaml_names_the_line(tmp_path: Path) -> None:
    path = tmp_path / 'delays.yaml'
    write_delays(path, fleet())
    lines = path.read_text().splitlines()
    index = next(i for i, line in enumerate(lines) if line.lstrip().startswith('gamma:'))
    lines[index] = '\t' + lines[index].lstrip()
    path.write_text('\n'.join(lines) + '\n')
    rejected(path, None, 'malformed YAML', f'at line {index + 1}')


def test_duplicate_key(tmp_path: Path) -> None:
    path = tmp_path / 'delays.yaml'
    write_delays(path, fleet())
    text = path.read_text().replace('    gamma: 0.4301\n', '    gamma: 0.4301\n    gamma: 0.2\n')
    path.write_text(text)
    line = 1 + text.splitlines().index('    gamma: 0.2')
    rejected(path, None, f'at line {line}', "duplicate key 'gamma'")


@pytest.mark.parametrize('text, key, expected', [
    ('[1, 2]\n', None, 'expected one node key (/**)'),
    ('/**: {ros__parameters: {}}\n/tracker: {ros__parameters: {}}\n', None,
     'expected one node key'),
    ('/**: {parameters: {}}\n', '/**', 'expected ros__parameters'),
    ('/**: {ros__parameters: [1]}\n', 'ros__parameters', 'expected a mapping'),
    ('', None, 'expected one node key'),
])
def test_not_a_parameter_file(tmp_path: Path, text: str, key: Optional[str],
                              expected: str) -> None:
    path = tmp_path / 'delays.yaml'
    path.write_text(text)
    rejected(path, key, expected)


REQUIRED = ['format_version', 'robots', 'delta_lower', 'delta_upper', 'delay_steps', 'tube',
            'tube.K', 'tube.K_shape', 'tube.P', 'tube.P_shape', 'tube.xy', 'tube.lambda',
            'tube.margin', 'tube.corner_level_max', 'trajectories', 'trajectories.r2',
            'tube_levels', 'tube_levels.r3', 'limits', 'limits.error_box', 'limits.speed_min',
            'limits.speed_max', 'limits.yaw_rate_max', 'gamma', 'safety_distance',
            'nominal_speed', 'sampling_time', 'track_gauge', 'gear_radius']


def delete(parameters: dict[str, Any], dotted: str) -> None:
    """Delete a key given by its dotted name."""
    *parents, last = dotted.split('.')
    node = parameters
    for part in parents:
        node = node[part]
    del node[last]


@pytest.mark.parametrize('key', REQUIRED)
def test_missing_key(tmp_path: Path, key: str) -> None:
    parameters = nested_parameters()
    delete(parameters, key)
    rejected(write_parameters(tmp_path, parameters), key, 'missing')


def test_missing_windows_of_a_conflicting_pair(tmp_path: Path) -> None:
    """Without the windows the exact scheduler would think r1 and r2 never conflict."""
    parameters = nested_parameters()
    del parameters['windows']['r1']['r2']
    del parameters['windows']['r2']
    rejected(write_parameters(tmp_path, parameters), 'windows.r1.r2', 'missing',
             'say the pair conflicts for offsets in (-9.688, 9.688) s', robot='r2')
    del parameters['windows']
    rejected(write_parameters(tmp_path, parameters), 'windows.r1.r2', 'missing')


def test_one_direction_of_windows_is_enough() -> None:
    parameters = nested_parameters()
    del parameters['windows']['r2']
    del parameters['windows']['r3']
    data = parse_delays(parameters)
    assert data.pair_windows('r2', 'r1') == [(-9.688, 9.688)]
    assert data.pair_windows('r3', 'r1') == [(-INF, -2.25), (3.5, INF)]


def setter(dotted: str, value: Any) -> Callable[[dict[str, Any]], None]:
    """Return A change that sets a dotted key."""
    def change(parameters: dict[str, Any]) -> None:
        *parents, last = dotted.split('.')
        node = parameters
        for part in parents:
            node = node[part]
        node[last] = value
    return change


def scaled(dotted: str, index: int, value: float) -> Callable[[dict[str, Any]], None]:
    """Return A change that sets one entry of a list given by its dotted name."""
    def change(parameters: dict[str, Any]) -> None:
        node = parameters
        for part in dotted.split('.'):
            node = node[part]
        node[index] = value
    return change


P_11 = np.eye(11)
BAD = [
    # shapes
    ('P not square', setter('tube.P_shape', [11, 10]), 'tube.P', 'expected 110 numbers'),
    ('P not square, matching length',
     lambda p: p['tube'].update(P_shape=[11, 10], P=[1.0] * 110), 'tube.P_shape',
     'expected [11, 11]'),
    ('K shape vs delay_steps', lambda p: p['tube'].update(K_shape=[2, 9], K=[0.0] * 18),
     'tube.K_shape', 'expected [2, 11] for delay_steps = 4'),
    ('delay_steps vs P', setter('delay_steps', 3), 'tube.P_shape', 'expected [9, 9]'),
    ('K too short', lambda p: p['tube']['K'].pop(), 'tube.K', 'expected 22 numbers'),
    ('K_shape not integers', setter('tube.K_shape', [2, 5.5]), 'tube.K_shape',
     'two positive integers'),
    ('delta_lower too short', lambda p: p['delta_lower'].pop(), 'delta_lower',
     'expected 9 numbers'),
    ('xy 3 numbers', lambda p: p['tube']['xy'].pop(), 'tube.xy', 'expected 4 numbers'),
    ('error box 2 numbers', lambda p: p['limits']['error_box'].pop(), 'limits.error_box',
     'expected 3 numbers'),
    # matrices that are not shapes of ellipsoids
    ('P negative definite', setter('tube.P', (-P_11).ravel().tolist()), 'tube.P',
     'expected a positive definite matrix'),
    ('P singular', setter('tube.P', np.diag([1.0] * 10 + [0.0]).ravel().tolist()), 'tube.P',
     'positive definite'),
    ('P not symmetric', scaled('tube.P', 1, 3.0), 'tube.P', 'expected a symmetric matrix'),
    ('xy not positive definite', setter('tube.xy', [0.04, 0.0, 0.0, -0.09]), 'tube.xy',
     'positive definite'),
    # windows
    ('unsorted windows', setter('windows.r1.r2', [5.0, 6.0, 1.0, 2.0]), 'windows.r1.r2',
     'expected sorted, disjoint intervals'),
    ('overlapping windows', setter('windows.r1.r2', [-9.688, 3.0, 2.0, 9.688]),
     'windows.r1.r2', 'expected sorted, disjoint intervals'),
    ('touching windows', setter('windows.r1.r2', [-9.688, 2.0, 2.0, 9.688]),
     'windows.r1.r2', 'expected sorted, disjoint intervals'),
    ('lo above hi', setter('windows.r1.r2', [9.688, -9.688]), 'windows.r1.r2',
     'lo < hi'),
    ('odd window list', setter('windows.r1.r2', [-9.688, 0.0, 9.688]), 'windows.r1.r2',
     'expected pairs'),
    ('inf inside', setter('windows.r1.r3', [-INF, INF, 2.25, INF]), 'windows.r1.r3',
     'sorted, disjoint'),
    ('window mirror differs', setter('windows.r2.r1', [-9.0, 9.688]), 'windows.r2.r1',
     'expected the mirror image of windows.r1.r2'),
    ('windows not a mapping', setter('windows', [1.0, 2.0]), 'windows', 'expected a mapping'),
    # robots
    ('unknown robot in windows', lambda p: p['windows'].update(r9={'r1': [0.0, 1.0]}),
     'windows.r9', 'expected a robot listed in robots'),
    ('unknown second robot', setter('windows.r1.r9', [0.0, 1.0]), 'windows.r1.r9',
     'expected another robot listed in robots'),
    ('robot with itself', setter('windows.r1.r1', [0.0, 1.0]), 'windows.r1.r1',
     'expected another robot'),
    ('unknown robot in trajectories', setter('trajectories.r9', [0.0, 0.0, 0.0, 1.0, 0.0, 5.0]),
     'trajectories.r9', 'expected a robot listed in robots'),
    ('unknown robot in levels', setter('tube_levels.r9', [0.0, 1.0]), 'tube_levels.r9',
     'expected a robot listed in robots'),
    ('duplicate robot', setter('robots', ['r1', 'r2', 'r1']), 'robots', 'duplicate robot'),
    ('dotted robot name', setter('robots', ['r1', 'r2', 'r.3']), 'robots',
     'expected ROS name tokens'),
    ('robots empty', setter('robots', []), 'robots', 'non-empty list'),
    ('robots a string', setter('robots', 'r1 r2 r3'), 'robots', 'non-empty list'),
    # NaN and other bad numbers
    ('NaN in delta_lower', scaled('delta_lower', 1, math.nan), 'delta_lower',
     'found nan'),
    ('NaN in a window', setter('windows.r1.r2', [math.nan, 9.688]), 'windows.r1.r2',
     'found nan'),
    ('NaN in a trajectory', scaled('trajectories.r1', 3, math.nan), 'trajectories.r1',
     'found nan'),
    ('NaN gamma', setter('gamma', math.nan), 'gamma', 'expected a finite number, got nan'),
    ('inf in P', scaled('tube.P', 0, INF), 'tube.P', 'expected finite numbers, found inf'),
    ('NaN level', scaled('tube_levels.r2', 1, math.nan), 'tube_levels.r2', 'found nan'),
    ('text number', setter('sampling_time', '0.1'), 'sampling_time', 'expected a number'),
    ('bool number', setter('track_gauge', True), 'track_gauge', 'expected a number'),
    ('huge integer', setter('gear_radius', 10 ** 400), 'gear_radius', 'too large'),
    ('zero sampling time', setter('sampling_time', 0.0), 'sampling_time', '> 0'),
    ('negative delay steps', setter('delay_steps', -1), 'delay_steps', '>= 0'),
    ('fractional delay steps', setter('delay_steps', 4.5), 'delay_steps', 'integer'),
    # format version
    ('format version 2', setter('format_version', 2), 'format_version', 'expected 1, got 2'),
    ('format version text', setter('format_version', '1'), 'format_version', "got '1'"),
    ('format version true', setter('format_version', True), 'format_version', 'got True'),
    ('format version 1.0', setter('format_version', 1.0), 'format_version', 'got 1.0'),
    # the eq. 36 matrices
    ('diagonal', scaled('delta_upper', 4, 1.0), 'delta_upper', 'expected 0 on the diagonal'),
    ('not antisymmetric', scaled('delta_lower', 3, -9.0), 'delta_lower',
     'antisymmetry of eq. 36'),
    ('hull narrower than windows',
     lambda p: (scaled('delta_upper', 1, 9.0)(p), scaled('delta_lower', 3, -9.0)(p)),
     'delta_upper', 'to contain windows.r1.r2'),
    ('degenerate non-zero hull',
     lambda p: (scaled('delta_lower', 5, 3.0)(p), scaled('delta_upper', 5, 3.0)(p),
                scaled('delta_lower', 7, -3.0)(p), scaled('delta_upper', 7, -3.0)(p)),
     'delta_lower', '(0, 0) for a pair that never conflicts'),
    # tube and limits
    ('lambda 1', setter('tube.lambda', 1.0), 'tube.lambda', 'contraction rate < 1'),
    ('negative margin', setter('tube.margin', -0.01), 'tube.margin', '>= 0'),
    ('corner level below 1', setter('tube.corner_level_max', 0.5), 'tube.corner_level_max',
     'level >= 1'),
    ('unknown tube key', setter('tube.Q', [1.0]), 'tube.Q', 'unknown key'),
    ('level below 1', setter('tube_levels.r1', [0.0, 0.5]), 'tube_levels.r1',
     'levels in [1, tube.corner_level_max = 4]'),
    ('level above corner max', setter('tube_levels.r1', [0.0, 1.0, 5.0, 4.5]),
     'tube_levels.r1', 'levels in [1'),
    ('level times not increasing', setter('tube_levels.r1', [5.0, 1.0, 5.0, 2.0]),
     'tube_levels.r1', 'strictly increasing'),
    ('trajectory not from t = 0', scaled('trajectories.r1', 2, 1.0), 'trajectories.r1',
     'times starting at 0'),
    ('trajectory too fast', scaled('trajectories.r1', 5, 10.0), 'trajectories.r1',
     'segment speeds <= limits.speed_max (0.4 m/s), segment 0 needs 2 m/s'),
    ('trajectory one waypoint', setter('trajectories.r1', [0.0, 0.0, 0.0]),
     'trajectories.r1', 'at least two waypoints'),
    ('safety distance below 2 gamma', setter('safety_distance', 0.5), 'safety_distance',
     'at least 2 gamma'),
    ('nominal speed above the limit', setter('nominal_speed', 0.5), 'nominal_speed',
     'strictly between'),
    ('error box not positive', setter('limits.error_box', [0.35, 0.0, 1.0]),
     'limits.error_box', 'three bounds > 0'),
    ('method not text', setter('method', 3), 'method', 'expected a non-empty string'),
]


@pytest.mark.parametrize('label, change, key, expected', BAD, ids=[row[0] for row in BAD])
def test_bad_file(tmp_path: Path, label: str, change: Callable[[dict[str, Any]], None],
                  key: str, expected: str) -> None:
    parameters = nested_parameters()
    change(parameters)
    rejected(write_parameters(tmp_path, parameters), key, expected)


def test_unchanged_parameters_are_valid() -> None:
    """The base of every BAD case is valid: each failure is the change's."""
    assert_same(parse_delays(nested_parameters()), fleet())


# --- documentation ---------------------------------------------------------------------

def test_every_key_is_documented() -> None:
    text = DOC.read_text(encoding='utf-8')
    keys = list(delays_module._KNOWN) + [f'tube.{key}' for key in delays_module._TUBE_KEYS]
    keys += [f'limits.{key}' for key in delays_module._LIMIT_KEYS]
    for key in keys:
        assert f'`{key}`' in text, key
    assert f'format_version: {FORMAT_VERSION}' in text


def test_documented_example_loads(tmp_path: Path) -> None:
    text = DOC.read_text(encoding='utf-8')
    example = re.search(r'```yaml\n(/\*\*:\n.*?)```', text, flags=re.DOTALL)
    assert example is not None
    path = tmp_path / 'example.yaml'
    path.write_text(example.group(1))
    data = load_delays(path)
    assert data.robots == ['r1', 'r2', 'r3']
    assert data.pair_windows('r1', 'r2') and data.pair_hull('r2', 'r3') is None


# --- fuzzing ----------------------------------------------------------------------------

SCALARS = (st.none() | st.booleans() | st.integers(min_value=-2 ** 70, max_value=2 ** 1100)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=6)
           | st.sampled_from([0, -1, 1, 0.0, -0.5, 1e300, math.nan, INF, -INF, 10 ** 400,
                              'r1', 'r9', '1.0', '']))
VALUES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=5)
                      | st.dictionaries(st.text(max_size=5), inner, max_size=3),
                      max_leaves=10)


def leaf_paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every path of keys and indices below ``node``."""
    paths = [prefix] if prefix else []
    if isinstance(node, dict):
        for key, value in node.items():
            paths += leaf_paths(value, prefix + (key,))
    elif isinstance(node, list):
        for index, value in enumerate(node):
            paths += leaf_paths(value, prefix + (index,))
    return paths


def parent_of(document: Any, path: tuple[Any, ...]) -> Any:
    """Return the container holding the last step of ``path``."""
    node = document
    for step in path[:-1]:
        node = node[step]
    return node


def mutate(data: st.DataObject, parameters: dict[str, Any]) -> None:
    """Apply one random mutation in place."""
    paths = leaf_paths(parameters)
    if not paths:
        return
    path = data.draw(st.sampled_from(paths))
    parent = parent_of(parameters, path)
    kind = data.draw(st.sampled_from(['delete', 'value', 'number', 'entry', 'swap',
                                      'rename', 'robot']))
    if kind == 'delete':
        del parent[path[-1]]
    elif kind == 'value':
        parent[path[-1]] = data.draw(VALUES)
    elif kind == 'number':
        parent[path[-1]] = data.draw(st.sampled_from(
            [0, 0.0, -1.0, math.nan, INF, -INF, 1e300, 10 ** 400, True, '0.1', None, [], {}]))
    elif kind == 'entry' and isinstance(parent[path[-1]], list) and parent[path[-1]]:
        values = parent[path[-1]]
        values[data.draw(st.integers(0, len(values) - 1))] = data.draw(
            st.floats(allow_nan=True) | st.sampled_from([0.0, -INF, INF]))
    elif kind == 'swap' and isinstance(parent[path[-1]], list) and len(parent[path[-1]]) > 1:
        values = parent[path[-1]]
        first, second = data.draw(st.permutations(range(len(values))))[:2]
        values[first], values[second] = values[second], values[first]
    elif kind == 'rename' and isinstance(path[-1], str):
        parent[data.draw(st.sampled_from(['r1', 'r2', 'r3', 'r9', path[-1] + 'x', 'tube.K',
                                          'windows.r1.r2']))] = parent.pop(path[-1])
    elif kind == 'robot' and isinstance(parameters.get('robots'), list):
        parameters['robots'].append(data.draw(st.sampled_from(['r1', 'r4', 'bad name', 7])))


def at_most(x: float, y: float) -> bool:
    """Compare x <= y to the 1e-6 relative tolerance of the loader (exact when infinite)."""
    return x <= y or (math.isfinite(x) and math.isfinite(y)
                      and x - y <= 1e-6 * max(1.0, abs(x), abs(y)))


def assert_consistent(data: DelaysData) -> None:
    """Return what the docs promise about every delays file that loads."""
    n = len(data.robots)
    assert n >= 1 and len(set(data.robots)) == n
    assert all(valid_robot_name(robot) for robot in data.robots)
    assert data.delta_lower.shape == data.delta_upper.shape == (n, n)
    assert not np.any(np.isnan(data.delta_lower)) and not np.any(np.isnan(data.delta_upper))
    assert np.all(np.diag(data.delta_lower) == 0) and np.all(np.diag(data.delta_upper) == 0)
    for i in range(n):
        for j in range(n):
            lo, hi = data.delta_lower[i, j], data.delta_upper[i, j]
            assert lo < hi or lo == hi == 0.0 or i == j
            back = data.delta_lower[j, i]
            assert back == -hi or abs(back + hi) <= 1e-6 * max(1.0, abs(hi))
            windows = data.pair_windows(data.robots[i], data.robots[j])
            assert bool(windows) == (lo < hi)
            for (a, b), following in zip(windows, windows[1:] + [None]):
                assert a < b and (following is None or b < following[0])
                assert at_most(lo, a) and at_most(b, hi)
    dim = 3 + 2 * data.delay_steps
    assert data.tube.gain.shape == (2, dim) and data.tube.shape_matrix.shape == (dim, dim)
    assert np.linalg.eigvalsh(data.tube.shape_matrix).min() > 0
    assert np.linalg.eigvalsh(data.tube.xy_shape).min() > 0
    assert 0.0 < data.tube.contraction < 1.0 and data.tube.margin >= 0.0
    assert data.speed_min < data.nominal_speed < data.speed_max
    assert data.safety_distance >= 2 * data.gamma * (1 - 1e-9)
    for robot in data.robots:
        trajectory = data.trajectories[robot]
        assert trajectory.times[0] == 0.0 and np.all(np.diff(trajectory.times) > 0)
        levels = data.tube_levels[robot]
        assert np.all(levels[:, 1] >= 1.0) and np.all(np.diff(levels[:, 0]) > 0)
    assert set(data.trajectories) == set(data.robots) == set(data.tube_levels)


def parse_or_input_error(parameters: Any) -> None:
    """Check that InputError is the only failure and that what loads is consistent."""
    try:
        data = parse_delays(parameters, file='<fuzz>')
    except InputError as error:
        assert str(error).startswith('<fuzz>') and '\n' not in str(error)
        return
    assert_consistent(data)


FUZZ = settings(max_examples=150, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@FUZZ
@given(st.data())
def test_fuzz_mutations_of_nested_parameters(data: st.DataObject) -> None:
    parameters = nested_parameters()
    for _ in range(data.draw(st.integers(1, 4))):
        mutate(data, parameters)
    parse_or_input_error(parameters)


@FUZZ
@given(st.data())
def test_fuzz_mutations_of_dotted_parameters(data: st.DataObject) -> None:
    parameters = flatten(nested_parameters())
    for _ in range(data.draw(st.integers(1, 4))):
        mutate(data, parameters)
    parse_or_input_error(parameters)


@settings(max_examples=150, deadline=None, database=None)
@given(VALUES, st.sampled_from(delays_module._KNOWN))
def test_fuzz_random_structures(value: Any, key: str) -> None:
    """A random structure as the whole mapping, and in place of one top-level key."""
    parse_or_input_error(value)
    parameters = nested_parameters()
    parameters[key] = value
    parse_or_input_error(parameters)


# --- regressions ------------------------------------------------------------------------

REGRESSION_FILES = sorted(REGRESSIONS.glob('delays_*.yaml'))


def test_regression_files_exist() -> None:
    assert len(REGRESSION_FILES) >= 10
    for path in REGRESSION_FILES:
        assert expectation(path)[0] in ('InputError', 'valid'), path


@pytest.mark.parametrize('path', REGRESSION_FILES, ids=lambda path: path.stem)
def test_regression(path: Path) -> None:
    outcome, key, fragments = expectation(path)
    if outcome == 'valid':
        assert_consistent(load_delays(path))
        return
    with pytest.raises(InputError) as info:
        load_delays(path)
    assert info.value.key == key, str(info.value)
    assert str(info.value).startswith(str(path))
    for fragment in fragments:
        assert fragment in str(info.value), str(info.value)
