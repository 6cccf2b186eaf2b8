"""
Bad-input guarantees of the scenario loader (core/io/scenario.py, docs/scenario.md).

Every class of bad input must raise InputError whose one-line message names the file,
the key, the robot and the waypoint (where they apply) and says what was expected. The
fuzz tests check that the loader never fails with any other exception, and that what it
accepts satisfies the documented invariants. Inputs found by fuzzing (and other past
bugs) are kept as YAML files in test/regressions/scenario_*.yaml.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
import re
from typing import Any, Callable, Optional

from hypothesis import given, HealthCheck, settings, strategies as st
import numpy as np
import pytest
import yaml

from skidsync_ros.core.io import scenario as scenario_module
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.io.scenario import (load_scenario, parse_scenario, RobotGeometry, Scenario,
                                           valid_robot_name)
from support.regressions import expectation

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / 'config' / 'examples' / 'minimal_scenario.yaml'
DOC = ROOT / 'docs' / 'scenario.md'
REGRESSIONS = Path(__file__).resolve().parent / 'regressions'

Path_ = tuple[Any, ...]


def example() -> dict[str, Any]:
    """Return the worked example as a fresh Python structure."""
    return yaml.safe_load(EXAMPLE.read_text(encoding='utf-8'))


def example_text() -> str:
    """Return the worked example's text."""
    return EXAMPLE.read_text(encoding='utf-8')


def write(tmp_path: Path, content: Any, name: str = 'scenario.yaml') -> Path:
    """Write text, bytes or a structure (as YAML) to a file in tmp_path."""
    path = tmp_path / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif isinstance(content, str):
        path.write_text(content, encoding='utf-8')
    else:
        path.write_text(yaml.safe_dump(content, sort_keys=False), encoding='utf-8')
    return path


def replace_line(text: str, old: str, new: str) -> str:
    """Replace a text fragment that must occur exactly once in the example."""
    assert text.count(old) == 1, old
    return text.replace(old, new)


def set_at(document: Any, path: Path_, value: Any) -> None:
    """Set the value at a path of keys and indices."""
    node = document
    for step in path[:-1]:
        node = node[step]
    node[path[-1]] = value


def delete_at(document: Any, path: Path_) -> None:
    """Delete the key or item at a path of keys and indices."""
    node = document
    for step in path[:-1]:
        node = node[step]
    del node[path[-1]]


def rejected(path: Path, key: Optional[str], *expected: str, robot: Optional[str] = None,
             waypoint: Optional[int] = None) -> str:
    """Load ``path`` and check the InputError names file, key, robot, waypoint, and says why."""
    with pytest.raises(InputError) as info:
        load_scenario(path)
    error = info.value
    message = str(error)
    assert '\n' not in message, message
    assert error.file == str(path) and message.startswith(str(path)), message
    assert error.key == key, message
    if key is not None:
        assert f'key {key!r}' in message, message
    assert error.robot == robot, message
    if robot is not None:
        assert f'robot {robot!r}' in message, message
    assert error.waypoint == waypoint, message
    if waypoint is not None:
        assert f'waypoint {waypoint}' in message, message
    for fragment in expected:
        assert fragment in message, message
    return message


def rejected_change(tmp_path: Path, change: Callable[[dict[str, Any]], None],
                    key: Optional[str], *expected: str, robot: Optional[str] = None,
                    waypoint: Optional[int] = None) -> str:
    """Apply ``change`` to the example, write it, and check the InputError."""
    document = example()
    change(document)
    return rejected(write(tmp_path, document), key, *expected, robot=robot,
                    waypoint=waypoint)


def assert_invariants(scenario: Scenario) -> None:
    """Check what docs/scenario.md promises about every scenario the loader accepts."""
    geometry = scenario.geometry
    for value in (geometry.footprint_width, geometry.footprint_length, geometry.track_gauge,
                  geometry.gear_radius, scenario.nominal_speed,
                  scenario.control.sampling_time, scenario.limits.speed_max,
                  scenario.environment.slip_variation_period):
        assert math.isfinite(value) and value > 0.0
    control = scenario.control
    for value in (control.max_delay, control.noise_xy, control.noise_theta,
                  scenario.limits.speed_min):
        assert math.isfinite(value) and value >= 0.0
    assert 0.0 <= control.slip_band <= 0.9
    assert 0 <= control.delay_steps <= scenario_module.MAX_DELAY_STEPS
    limits = scenario.limits
    assert limits.speed_min < scenario.nominal_speed < limits.speed_max
    assert all(0.0 < bound for bound in limits.error_box)
    assert limits.error_box[2] <= math.pi / 2 + 1e-12
    assert all(0.0 <= value < bound
               for value, bound in zip(scenario.initial_error, limits.error_box))
    assert scenario.tube.lambda_grid and all(0.0 < v < 1.0 for v in scenario.tube.lambda_grid)
    assert scenario.tube.corner_level_max >= 1.0
    assert 0.0 < scenario.tube.level_excess_ratio <= 0.9
    assert 0.0 < scenario.tube.max_turn_rate <= math.pi / 2 + 1e-12
    (x_min, y_min), (x_max, y_max) = scenario.environment.bounds
    assert x_min < x_max and y_min < y_max
    band = (1.0 - control.slip_band - 1e-9, 1.0 + control.slip_band + 1e-9)
    env = scenario.environment
    assert band[0] <= env.default_mu - env.default_variation
    assert env.default_mu + env.default_variation <= band[1]
    for area in env.areas:
        assert area.polygon.shape[0] >= 3 and area.polygon.shape[1] == 2
        assert np.all(np.isfinite(area.polygon))
        for mu in (area.mu_left, area.mu_right):
            assert band[0] <= mu - area.variation and mu + area.variation <= band[1]
    names = scenario.robot_names
    assert names and len(set(names)) == len(names)
    assert all(valid_robot_name(name) for name in names)
    for robot in scenario.robots:
        points = robot.waypoints
        assert points.ndim == 2 and points.shape[0] >= 2 and points.shape[1] == 2
        assert np.all(np.isfinite(points))
        assert np.all(np.hypot(*np.diff(points, axis=0).T) >= 1e-6)
        assert np.all((points[:, 0] >= x_min) & (points[:, 0] <= x_max))
        assert np.all((points[:, 1] >= y_min) & (points[:, 1] <= y_max))
    for index, first in enumerate(scenario.robots):
        for second in scenario.robots[index + 1:]:
            for end in (0, -1):
                gap = np.hypot(*(first.waypoints[end] - second.waypoints[end]))
                assert gap >= 2.0 * scenario.gamma


# --- the worked example and eq. 33 ------------------------------------------------------

def test_worked_example_is_valid() -> None:
    scenario = load_scenario(EXAMPLE)
    assert_invariants(scenario)
    assert scenario.name == 'minimal_crossing'
    assert scenario.source == str(EXAMPLE)
    assert len(scenario.digest) == 64
    assert scenario.robot_names == ['r1', 'r2']
    assert scenario.nominal_speed == 0.2
    assert scenario.control.delay_steps == 4
    assert scenario.control.slip_band == 0.25
    assert scenario.limits.error_box == pytest.approx((0.35, 0.45, math.radians(60.0)))
    assert scenario.limits.yaw_rate_max == pytest.approx(math.radians(35.0))
    assert scenario.initial_error == pytest.approx((0.10, 0.10, math.radians(10.0)))
    assert [area.name for area in scenario.environment.areas] == ['wet_patch']
    start_r1, start_r2 = (robot.waypoints[0] for robot in scenario.robots)
    heading = [np.arctan2(*np.diff(r.waypoints, axis=0)[0][::-1]) for r in scenario.robots]
    assert abs(abs(heading[1] - heading[0]) - math.pi / 2) < 1e-12   # perpendicular
    assert not np.allclose(start_r1, start_r2)


def test_gamma_of_the_paper_footprint() -> None:
    geometry = RobotGeometry(footprint_width=0.50, footprint_length=0.70, track_gauge=0.45,
                             gear_radius=0.08)
    assert round(geometry.gamma, 4) == 0.4301
    assert round(2 * geometry.gamma, 2) == 0.86       # the paper's 2 gamma = 0.86 m
    assert round(load_scenario(EXAMPLE).gamma, 4) == 0.4301
    # eq. 33 is symmetric in the two sides of the footprint
    assert RobotGeometry(0.70, 0.50, 0.45, 0.08).gamma == geometry.gamma


def test_defaults_of_optional_keys(tmp_path: Path) -> None:
    document = example()
    del document['control']['slip_band']
    del document['tube']
    del document['environment']['default_mu']
    del document['environment']['default_variation']
    del document['environment']['areas']
    scenario = load_scenario(write(tmp_path, document))
    assert scenario.control.slip_band == 0.25
    assert scenario.tube == scenario_module.TubeOptions()
    assert scenario.environment.default_mu == 1.0
    assert scenario.environment.default_variation == 0.25     # = the slip band
    assert scenario.environment.areas == ()


# --- the file itself ----------------------------------------------------------------------

def test_missing_file(tmp_path: Path) -> None:
    rejected(tmp_path / 'nope.yaml', None, 'cannot read scenario file',
             'No such file or directory')
    rejected(tmp_path, None, 'cannot read scenario file')          # a directory


def test_non_utf8_file(tmp_path: Path) -> None:
    text = example_text().replace('# Minimal', '# Minimal caf\u00e9', 1)
    path = write(tmp_path, text.encode('latin-1'))
    rejected(path, None, 'expected a UTF-8 text file', 'byte 0xe9', 'line 1')


def test_malformed_yaml_names_the_line(tmp_path: Path) -> None:
    text = replace_line(example_text(), '  track_gauge_m', '\ttrack_gauge_m')
    line = 1 + next(i for i, row in enumerate(text.splitlines()) if 'track_gauge_m' in row)
    rejected(write(tmp_path, text), None, 'malformed YAML', f'at line {line}, column 1')
    unclosed = replace_line(example_text(), 'error_x_m: 0.35', 'error_x_m: [0.35')
    assert 'malformed YAML at line' in rejected(write(tmp_path, unclosed), None)


def test_special_character_names_the_line(tmp_path: Path) -> None:
    text = replace_line(example_text(), 'name: minimal_crossing', 'name: minimal\x07crossing')
    line = 1 + next(i for i, row in enumerate(text.splitlines()) if '\x07' in row)
    rejected(write(tmp_path, text), None, f'malformed YAML at line {line}',
             'special characters are not allowed')


def test_duplicate_yaml_key(tmp_path: Path) -> None:
    text = replace_line(example_text(), 'nominal_speed_mps: 0.2',
                        'nominal_speed_mps: 0.2\nnominal_speed_mps: 0.3')
    line = 1 + next(i for i, row in enumerate(text.splitlines())
                    if row.startswith('nominal_speed_mps: 0.3'))
    rejected(write(tmp_path, text), None, f'at line {line}', "duplicate key 'nominal_speed_mps'",
             f'first at line {line - 1}')


def test_deep_nesting(tmp_path: Path) -> None:
    rejected(write(tmp_path, '[' * 5000 + ']' * 5000), None, 'nested too deeply')


@pytest.mark.parametrize('text', ['- a\n- b\n', '42\n', 'just text\n'])
def test_top_level_not_a_mapping(tmp_path: Path, text: str) -> None:
    rejected(write(tmp_path, text), '<top level>', 'expected a mapping')


@pytest.mark.parametrize('text', ['', '# only a comment\n', '---\n'])
def test_empty_document(tmp_path: Path, text: str) -> None:
    rejected(write(tmp_path, text), '<top level>', 'the document is empty')


# --- wrong types, missing and unknown keys ----------------------------------------------

WRONG_TYPES = [
    (('name',), 7, 'name', 'expected a non-empty string, got 7', None, None),
    (('name',), '  ', 'name', 'expected a non-empty string', None, None),
    (('robot',), [0.5, 0.7], 'robot', 'expected a mapping', None, None),
    (('nominal_speed_mps',), 'fast', 'nominal_speed_mps', "expected a number, got 'fast'",
     None, None),
    (('nominal_speed_mps',), True, 'nominal_speed_mps', 'expected a number, got True', None,
     None),
    (('nominal_speed_mps',), None, 'nominal_speed_mps', 'expected a number, got null', None,
     None),
    (('control', 'max_delay_s'), '4e-1', 'control.max_delay_s', 'write 0.4 or 4.0e-1', None,
     None),
    (('limits', 'error_x_m'), [0.35], 'limits.error_x_m', 'expected a number', None, None),
    (('tube', 'lambda_grid'), 0.9, 'tube.lambda_grid', 'expected a non-empty list', None,
     None),
    (('tube', 'lambda_grid'), [], 'tube.lambda_grid', 'expected a non-empty list', None,
     None),
    (('environment', 'bounds_m'), [[0, 0], [1, 'x']], 'environment.bounds_m[1]',
     'expected a number', None, None),
    (('environment', 'areas'), {'name': 'x'}, 'environment.areas', 'expected a list of areas',
     None, None),
    (('environment', 'areas', 0), 'wet', 'environment.areas[0]', 'expected a mapping', None,
     None),
    (('robots',), {'r1': 1}, 'robots', 'expected a list of robots', None, None),
    (('robots', 0), 'r1', 'robots[0]', 'expected a mapping', None, None),
    (('robots', 0, 'waypoints_m'), 'east', 'robots[0].waypoints_m',
     'expected a list of [x, y] points', 'r1', None),
    (('robots', 1, 'waypoints_m', 1), [10.0, 'north'], 'robots[1].waypoints_m',
     "expected a number, got 'north'", 'r2', 1),
    (('robots', 1, 'waypoints_m', 1), [10.0, 10.0, 0.0], 'robots[1].waypoints_m',
     'expected a point [x, y]', 'r2', 1),
    (('robots', 0, 'waypoints_m', 0), b'\x00\x00', 'robots[0].waypoints_m',
     'expected a point [x, y], got binary data', 'r1', 0),
]


@pytest.mark.parametrize('path, value, key, expected, robot, waypoint', WRONG_TYPES)
def test_wrong_types(tmp_path: Path, path: Path_, value: Any, key: str, expected: str,
                     robot: Optional[str], waypoint: Optional[int]) -> None:
    rejected_change(tmp_path, lambda doc: set_at(doc, path, value), key, expected,
                    robot=robot, waypoint=waypoint)


REQUIRED = [
    (('name',), 'name', None),
    (('robot',), 'robot', None),
    (('robot', 'footprint_width_m'), 'robot.footprint_width_m', None),
    (('robot', 'footprint_length_m'), 'robot.footprint_length_m', None),
    (('robot', 'track_gauge_m'), 'robot.track_gauge_m', None),
    (('robot', 'gear_radius_m'), 'robot.gear_radius_m', None),
    (('nominal_speed_mps',), 'nominal_speed_mps', None),
    (('control',), 'control', None),
    (('control', 'sampling_time_s'), 'control.sampling_time_s', None),
    (('control', 'max_delay_s'), 'control.max_delay_s', None),
    (('control', 'odometry_noise_xy_m'), 'control.odometry_noise_xy_m', None),
    (('control', 'odometry_noise_theta_rad'), 'control.odometry_noise_theta_rad', None),
    (('limits',), 'limits', None),
    (('limits', 'error_x_m'), 'limits.error_x_m', None),
    (('limits', 'error_y_m'), 'limits.error_y_m', None),
    (('limits', 'error_theta_deg'), 'limits.error_theta_deg', None),
    (('limits', 'speed_min_mps'), 'limits.speed_min_mps', None),
    (('limits', 'speed_max_mps'), 'limits.speed_max_mps', None),
    (('limits', 'yaw_rate_max_degps'), 'limits.yaw_rate_max_degps', None),
    (('initial_error',), 'initial_error', None),
    (('initial_error', 'x_m'), 'initial_error.x_m', None),
    (('initial_error', 'y_m'), 'initial_error.y_m', None),
    (('initial_error', 'theta_deg'), 'initial_error.theta_deg', None),
    (('environment',), 'environment', None),
    (('environment', 'bounds_m'), 'environment.bounds_m', None),
    (('environment', 'slip_variation_period_s'), 'environment.slip_variation_period_s', None),
    (('environment', 'areas', 0, 'name'), 'environment.areas[0].name', None),
    (('environment', 'areas', 0, 'polygon_m'), 'environment.areas[0].polygon_m', None),
    (('environment', 'areas', 0, 'mu_left'), 'environment.areas[0].mu_left', None),
    (('environment', 'areas', 0, 'mu_right'), 'environment.areas[0].mu_right', None),
    (('environment', 'areas', 0, 'variation'), 'environment.areas[0].variation', None),
    (('robots',), 'robots', None),
    (('robots', 0, 'name'), 'robots[0].name', None),
    (('robots', 1, 'waypoints_m'), 'robots[1].waypoints_m', 'r2'),
]


@pytest.mark.parametrize('path, key, robot', REQUIRED)
def test_missing_keys(tmp_path: Path, path: Path_, key: str, robot: Optional[str]) -> None:
    rejected_change(tmp_path, lambda doc: delete_at(doc, path), key, 'missing required',
                    robot=robot)


def test_required_keys_cover_the_schema() -> None:
    """Every key of the schema is either tested as required or documented as optional."""
    optional = {'control.slip_band', 'tube', 'tube.corner_level_max', 'tube.lambda_grid',
                'tube.level_excess_ratio', 'tube.max_turn_rate_degps', 'environment.default_mu',
                'environment.default_variation', 'environment.areas', 'robot_types',
                'robots[].type'}
    tested = {re.sub(r'\[\d+\]', '[]', key) for _, key, _ in REQUIRED}
    schema = {f'{section}.{key}' if section else key
              for section, keys in scenario_module._SCHEMA.items() for key in keys}
    assert tested | optional == schema
    assert not tested & optional


@pytest.mark.parametrize('path, key, suggestion, robot', [
    (('control', 'slipband'), 'control.slipband', 'slip_band', None),
    (('environment', 'area'), 'environment.area', 'areas', None),
    (('tubes',), 'tubes', 'tube', None),
    (('robots', 0, 'waypoint_m'), 'robots[0].waypoint_m', 'waypoints_m', 'r1'),
    (('environment', 'areas', 0, 'mu_lefft'), 'environment.areas[0].mu_lefft', 'mu_left',
     None),
])
def test_misspelt_key(tmp_path: Path, path: Path_, key: str, suggestion: str,
                      robot: Optional[str]) -> None:
    """A misspelt optional key must not silently fall back to its default."""
    rejected_change(tmp_path, lambda doc: set_at(doc, path, 0.4), key, 'unknown key',
                    f'did you mean {suggestion!r}', robot=robot)


def test_misspelt_robot_name_key(tmp_path: Path) -> None:
    def change(doc: dict[str, Any]) -> None:
        doc['robots'][1]['nmae'] = doc['robots'][1].pop('name')
    rejected_change(tmp_path, change, 'robots[1].nmae', "did you mean 'name'")


def test_unknown_key_inside_a_section(tmp_path: Path) -> None:
    rejected_change(tmp_path, lambda doc: set_at(doc, ('limits', 'jerk_max'), 1.0),
                    'limits.jerk_max', 'unknown key: expected one of error_x_m')
    rejected_change(tmp_path, lambda doc: set_at(doc, ('robot', 3), 1.0), 'robot.3',
                    'expected a text key')


def test_other_top_level_sections_are_kept(tmp_path: Path) -> None:
    """A top-level section that is no misspelling belongs to another tool: kept in raw."""
    document = example()
    document['experiment'] = {'runs': 10}
    scenario = load_scenario(write(tmp_path, document))
    assert scenario.raw['experiment'] == {'runs': 10}


# --- values -----------------------------------------------------------------------------

NOT_FINITE = [
    ('nominal_speed_mps: 0.2', 'nominal_speed_mps: .nan', 'nominal_speed_mps', 'nan', None,
     None),
    ('sampling_time_s: 0.1', 'sampling_time_s: .inf', 'control.sampling_time_s', 'inf', None,
     None),
    ('max_delay_s: 0.4', 'max_delay_s: -.inf', 'control.max_delay_s', '-inf', None, None),
    ('error_theta_deg: 60.0', 'error_theta_deg: .NaN', 'limits.error_theta_deg', 'nan', None,
     None),
    ('[[0.0, 0.0], [20.0, 0.0]]', '[[0.0, 0.0], [.nan, 0.0]]', 'robots[0].waypoints_m', 'nan',
     'r1', 1),
    ('[12.0, 2.0], [8.0, 2.0]]', '[12.0, .inf], [8.0, 2.0]]',
     'environment.areas[0].polygon_m[2]', 'inf', None, None),
    ('lambda_grid: [0.80,', 'lambda_grid: [.nan,', 'tube.lambda_grid', 'nan', None, None),
]


@pytest.mark.parametrize('old, new, key, shown, robot, waypoint', NOT_FINITE)
def test_not_finite(tmp_path: Path, old: str, new: str, key: str, shown: str,
                    robot: Optional[str], waypoint: Optional[int]) -> None:
    text = replace_line(example_text(), old, new)
    rejected(write(tmp_path, text), key, f'expected a finite number, got {shown}',
             robot=robot, waypoint=waypoint)


def test_integer_too_large_for_a_float(tmp_path: Path) -> None:
    rejected_change(tmp_path, lambda doc: set_at(doc, ('nominal_speed_mps',), 10 ** 400),
                    'nominal_speed_mps', 'expected a finite number',
                    'integer too large for a float')


POSITIVE = [('robot', 'footprint_width_m'), ('robot', 'footprint_length_m'),
            ('robot', 'track_gauge_m'), ('robot', 'gear_radius_m'), ('nominal_speed_mps',),
            ('control', 'sampling_time_s'), ('limits', 'speed_max_mps'),
            ('limits', 'error_x_m'), ('limits', 'yaw_rate_max_degps'),
            ('environment', 'slip_variation_period_s')]


@pytest.mark.parametrize('value', [0, 0.0, -0.1])
@pytest.mark.parametrize('path', POSITIVE)
def test_zero_or_negative(tmp_path: Path, path: Path_, value: float) -> None:
    rejected_change(tmp_path, lambda doc: set_at(doc, path, value), '.'.join(path),
                    f'expected a number > 0, got {value:g}')


NON_NEGATIVE = [('control', 'max_delay_s'), ('control', 'odometry_noise_xy_m'),
                ('control', 'odometry_noise_theta_rad'), ('limits', 'speed_min_mps'),
                ('initial_error', 'x_m'), ('initial_error', 'theta_deg'),
                ('control', 'slip_band')]


@pytest.mark.parametrize('path', NON_NEGATIVE)
def test_negative(tmp_path: Path, path: Path_) -> None:
    rejected_change(tmp_path, lambda doc: set_at(doc, path, -0.01), '.'.join(path),
                    'expected a number >= 0, got -0.01')


def test_zero_delay_and_noise_are_valid(tmp_path: Path) -> None:
    document = example()
    document['control'].update(max_delay_s=0.0, odometry_noise_xy_m=0.0,
                               odometry_noise_theta_rad=0)
    scenario = load_scenario(write(tmp_path, document))
    assert scenario.control.delay_steps == 0


@pytest.mark.parametrize('max_delay, sampling_time', [(1.5, 0.1), (1.0e300, 1.0e-300)])
def test_delay_longer_than_ten_periods(tmp_path: Path, max_delay: float,
                                       sampling_time: float) -> None:
    def change(doc: dict[str, Any]) -> None:
        doc['control'].update(max_delay_s=max_delay, sampling_time_s=sampling_time)
    rejected_change(tmp_path, change, 'control.max_delay_s',
                    'expected at most 10 sampling periods of delay')


def test_upper_bounds(tmp_path: Path) -> None:
    rejected_change(tmp_path, lambda doc: set_at(doc, ('control', 'slip_band'), 0.95),
                    'control.slip_band', 'expected a number <= 0.9')
    rejected_change(tmp_path, lambda doc: set_at(doc, ('limits', 'error_theta_deg'), 91),
                    'limits.error_theta_deg', 'expected a number <= 90')
    rejected_change(tmp_path, lambda doc: set_at(doc, ('tube', 'max_turn_rate_degps'), 91),
                    'tube.max_turn_rate_degps', 'expected a number <= 90')
    rejected_change(tmp_path, lambda doc: set_at(doc, ('tube', 'max_turn_rate_degps'), 0),
                    'tube.max_turn_rate_degps', 'expected a number > 0')


@pytest.mark.parametrize('path, value', [
    (('nominal_speed_mps',), 0.5),
    (('nominal_speed_mps',), 0.4),
    (('limits', 'speed_min_mps'), 0.25),
    (('limits', 'speed_max_mps'), 0.2),
])
def test_nominal_speed_outside_the_speed_limits(tmp_path: Path, path: Path_,
                                                value: float) -> None:
    rejected_change(tmp_path, lambda doc: set_at(doc, path, value), 'nominal_speed_mps',
                    'expected a speed strictly between limits.speed_min_mps')


@pytest.mark.parametrize('key, value, limit_key', [
    ('x_m', 0.35, 'limits.error_x_m = 0.35'),
    ('y_m', 0.5, 'limits.error_y_m = 0.45'),
    ('theta_deg', 60.0, 'limits.error_theta_deg = 60'),
])
def test_initial_error_outside_the_error_box(tmp_path: Path, key: str, value: float,
                                             limit_key: str) -> None:
    rejected_change(tmp_path, lambda doc: set_at(doc, ('initial_error', key), value),
                    f'initial_error.{key}', 'expected an initial error smaller than',
                    limit_key)


def test_lambda_grid_values(tmp_path: Path) -> None:
    rejected_change(tmp_path, lambda doc: set_at(doc, ('tube', 'lambda_grid'), [0.9, 1.0]),
                    'tube.lambda_grid', 'strictly below 1')
    rejected_change(tmp_path, lambda doc: set_at(doc, ('tube', 'lambda_grid'), [0.0]),
                    'tube.lambda_grid', 'expected a number > 0')
    rejected_change(tmp_path, lambda doc: set_at(doc, ('tube', 'corner_level_max'), 0.5),
                    'tube.corner_level_max', 'expected a level >= 1')


# --- robots -------------------------------------------------------------------------------

def test_duplicate_robot_names(tmp_path: Path) -> None:
    rejected_change(tmp_path, lambda doc: set_at(doc, ('robots', 1, 'name'), 'r1'),
                    'robots[1].name', "duplicate robot name 'r1'", robot='r1')


@pytest.mark.parametrize('name', ['1robot', 'robot-1', 'robot.1', 'robot 1', 'ns/r1',
                                  'r\u00f6bot', 'r\u00b2', 'r__1', '_r1', 'r1\n'])
def test_bad_robot_names(tmp_path: Path, name: str) -> None:
    rejected_change(tmp_path, lambda doc: set_at(doc, ('robots', 0, 'name'), name),
                    'robots[0].name', 'expected a ROS name token', repr(name))


@pytest.mark.parametrize('name', ['r', 'R2', 'robot_1', 'Robot_a_b9'])
def test_good_robot_names(name: str) -> None:
    assert valid_robot_name(name)


def test_empty_robot_list(tmp_path: Path) -> None:
    rejected_change(tmp_path, lambda doc: set_at(doc, ('robots',), []), 'robots',
                    'expected at least one robot')


def test_zero_length_segment_names_the_waypoint(tmp_path: Path) -> None:
    waypoints = [[0.0, 0.0], [5.0, 0.0], [5.0, 0.0], [20.0, 0.0]]
    rejected_change(tmp_path, lambda doc: set_at(doc, ('robots', 0, 'waypoints_m'), waypoints),
                    'robots[0].waypoints_m', 'zero-length segment', robot='r1', waypoint=2)


@pytest.mark.parametrize('waypoints, count', [([[0.0, 0.0]], 1), ([], 0)])
def test_fewer_than_two_waypoints(tmp_path: Path, waypoints: list[list[float]],
                                  count: int) -> None:
    rejected_change(tmp_path, lambda doc: set_at(doc, ('robots', 1, 'waypoints_m'), waypoints),
                    'robots[1].waypoints_m', f'expected at least 2 waypoints (one segment), '
                    f'got {count}', robot='r2')


def test_shared_start(tmp_path: Path) -> None:
    rejected_change(tmp_path, lambda doc: set_at(doc, ('robots', 1, 'waypoints_m', 0),
                                                 [0.0, 0.0]),
                    'robots[1].waypoints_m', "start shared with robot 'r1'", '2 gamma',
                    robot='r2', waypoint=0)


def test_shared_goal(tmp_path: Path) -> None:
    rejected_change(tmp_path, lambda doc: set_at(doc, ('robots', 1, 'waypoints_m', 1),
                                                 [20.0, 0.0]),
                    'robots[1].waypoints_m', "goal shared with robot 'r1'", robot='r2',
                    waypoint=1)


def test_starts_closer_than_two_gamma(tmp_path: Path) -> None:
    """Two parked robots whose footprints overlap collide whatever the departure times."""
    rejected_change(tmp_path, lambda doc: set_at(doc, ('robots', 1, 'waypoints_m', 0),
                                                 [0.3, 0.3]),
                    'robots[1].waypoints_m', "start 0.4243 m from the start of robot 'r1'",
                    'at least 2 gamma = 0.8602 m apart', robot='r2', waypoint=0)
    document = example()
    document['robots'][1]['waypoints_m'][0] = [0.0, -0.861]     # just beyond 2 gamma
    load_scenario(write(tmp_path, document))


def test_waypoint_outside_bounds(tmp_path: Path) -> None:
    rejected_change(tmp_path, lambda doc: set_at(doc, ('robots', 1, 'waypoints_m', 1),
                                                 [10.0, 30.0]),
                    'robots[1].waypoints_m', 'expected the waypoint (10, 30) inside '
                    'environment.bounds_m', robot='r2', waypoint=1)


def test_coordinate_beyond_the_limit(tmp_path: Path) -> None:
    def change(doc: dict[str, Any]) -> None:
        doc['environment']['bounds_m'] = [[-1.0e308, -1.0e308], [1.0e308, 1.0e308]]
    rejected_change(tmp_path, change, 'environment.bounds_m[0]',
                    'expected a coordinate within +-1e+07 m')
    rejected_change(tmp_path, lambda doc: set_at(doc, ('robots', 0, 'waypoints_m', 1),
                                                 [2.0e7, 0.0]),
                    'robots[0].waypoints_m', 'expected a coordinate within', robot='r1',
                    waypoint=1)


# --- environment ------------------------------------------------------------------------

@pytest.mark.parametrize('bounds', [[[0.0, 0.0], [0.0, 10.0]], [[5.0, 5.0], [0.0, 0.0]],
                                    [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]])
def test_bad_bounds(tmp_path: Path, bounds: list[list[float]]) -> None:
    rejected_change(tmp_path, lambda doc: set_at(doc, ('environment', 'bounds_m'), bounds),
                    'environment.bounds_m', 'expected [[x_min, y_min], [x_max, y_max]]')


@pytest.mark.parametrize('path, value, key', [
    (('environment', 'areas', 0, 'mu_left'), 0.6, 'environment.areas[0].mu_left'),
    (('environment', 'areas', 0, 'mu_right'), 1.2, 'environment.areas[0].mu_right'),
    (('environment', 'areas', 0, 'variation'), 0.3, 'environment.areas[0].mu_left'),
    (('environment', 'default_mu'), 1.2, 'environment.default_mu'),
])
def test_slip_range_outside_the_band(tmp_path: Path, path: Path_, value: float,
                                     key: str) -> None:
    rejected_change(tmp_path, lambda doc: set_at(doc, path, value), key,
                    'inside the slip band [0.75, 1.25] that the tube absorbs')


def test_slip_band_narrower_than_the_floor(tmp_path: Path) -> None:
    """Narrowing the band the tube absorbs makes the floor's slip areas inadmissible."""
    rejected_change(tmp_path, lambda doc: set_at(doc, ('control', 'slip_band'), 0.15),
                    'environment.areas[0].mu_left', 'the slip band [0.85, 1.15]')


@pytest.mark.parametrize('polygon, key, expected', [
    ([[0.0, 0.0], [2.0, 2.0], [2.0, 0.0], [0.0, 3.0]], 'environment.areas[0].polygon_m',
     'expected a simple polygon'),
    ([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]], 'environment.areas[0].polygon_m',
     'non-zero area'),
    ([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 0.0]], 'environment.areas[0].polygon_m[0]',
     'repeated vertex'),
    ([[0.0, 0.0], [2.0, 0.0]], 'environment.areas[0].polygon_m', 'at least 3 points'),
])
def test_bad_polygon(tmp_path: Path, polygon: list[list[float]], key: str,
                     expected: str) -> None:
    rejected_change(tmp_path, lambda doc: set_at(doc, ('environment', 'areas', 0,
                                                       'polygon_m'), polygon), key, expected)


def test_duplicate_area_name(tmp_path: Path) -> None:
    def change(doc: dict[str, Any]) -> None:
        area = copy.deepcopy(doc['environment']['areas'][0])
        area['polygon_m'] = [[0.0, 5.0], [2.0, 5.0], [2.0, 7.0]]
        doc['environment']['areas'].append(area)
    rejected_change(tmp_path, change, 'environment.areas[1].name',
                    "duplicate area name 'wet_patch'")


def test_numpy_values_from_python_callers() -> None:
    document = example()
    document['nominal_speed_mps'] = np.float32(0.2)
    document['control']['max_delay_s'] = np.int64(0)
    document['robots'][0]['waypoints_m'] = np.array(document['robots'][0]['waypoints_m'])
    scenario = parse_scenario(document)
    assert scenario.control.delay_steps == 0
    assert scenario.robots[0].waypoints.tolist() == [[0.0, 0.0], [20.0, 0.0]]
    document['nominal_speed_mps'] = np.bool_(True)
    with pytest.raises(InputError, match='expected a number'):
        parse_scenario(document)


# --- documentation -------------------------------------------------------------------------

def test_every_schema_key_is_documented() -> None:
    text = DOC.read_text(encoding='utf-8')
    for section, keys in scenario_module._SCHEMA.items():
        for key in keys:
            full = f'{section}.{key}' if section else key
            assert f'`{full}`' in text, full


def test_documented_example_is_the_example_file() -> None:
    text = DOC.read_text(encoding='utf-8')
    blocks = re.findall(r'```yaml\n(.*?)```', text, flags=re.DOTALL)
    assert example_text() in blocks


# --- fuzzing ------------------------------------------------------------------------------

SCALARS = (st.none() | st.booleans() | st.integers(min_value=-2 ** 70, max_value=2 ** 1100)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=6)
           | st.binary(max_size=4)
           | st.sampled_from([0, -1, 0.0, -0.5, 1e-300, 1e300, float('nan'), float('inf'),
                              -float('inf'), 10 ** 400, '1.0', 'r1', '.inf', '']))
VALUES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=4)
                      | st.dictionaries(st.text(max_size=6) | st.integers(), inner, max_size=4),
                      max_leaves=10)
FUZZ = settings(max_examples=200, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])


def assert_no_unknown_keys(document: dict[str, Any]) -> None:
    """Return an accepted document has no key its section does not know (no ignored typo)."""
    schema = scenario_module._SCHEMA
    for section in ('robot', 'control', 'limits', 'initial_error', 'tube', 'environment'):
        assert set(document.get(section, {})) <= set(schema[section]), section
    for area in document['environment'].get('areas', []):
        assert set(area) <= set(schema['environment.areas[]'])
    for robot in document['robots']:
        assert set(robot) <= set(schema['robots[]'])


def parse_or_input_error(data: Any, file: str = '<fuzz>') -> Optional[Scenario]:
    """Parse; InputError is the only admissible failure, an accepted scenario is valid."""
    try:
        scenario = parse_scenario(data, file=file)
    except InputError as error:
        assert str(error).startswith(file) and '\n' not in str(error)
        return None
    assert_invariants(scenario)
    assert_no_unknown_keys(data)
    return scenario


def all_paths(node: Any, prefix: Path_ = ()) -> list[Path_]:
    """Every path of keys and indices in a nested structure (the root excluded)."""
    paths = [prefix] if prefix else []
    if isinstance(node, dict):
        for key, value in node.items():
            paths += all_paths(value, prefix + (key,))
    elif isinstance(node, list):
        for index, value in enumerate(node):
            paths += all_paths(value, prefix + (index,))
    return paths


def mutate(data: st.DataObject, document: dict[str, Any]) -> None:
    """Apply one random mutation in place."""
    paths = all_paths(document)
    kind = data.draw(st.sampled_from(['delete', 'value', 'number', 'rename',
                                      'duplicate_robot', 'truncate_waypoints',
                                      'copy_waypoint', 'near_waypoint']))
    robots = document.get('robots')
    if kind in ('duplicate_robot', 'truncate_waypoints', 'copy_waypoint',
                'near_waypoint') and (not isinstance(robots, list) or not robots):
        kind = 'value'
    keyed = [path for path in paths if isinstance(path[-1], str)]
    if kind == 'rename' and keyed:
        path = data.draw(st.sampled_from(keyed))
        node = document
        for step in path[:-1]:
            node = node[step]
        name = path[-1]
        typo = data.draw(st.sampled_from([name[:-1], name + 's', name.replace('_', ''),
                                          name.upper(), name + '_x']))
        node[typo] = node.pop(name)
    elif kind == 'delete' and paths:
        delete_at(document, data.draw(st.sampled_from(paths)))
    elif kind == 'value' and paths:
        set_at(document, data.draw(st.sampled_from(paths)), data.draw(VALUES))
    elif kind == 'number' and paths:
        set_at(document, data.draw(st.sampled_from(paths)),
               data.draw(st.sampled_from([0, 0.0, -1.0, -1e-9, float('nan'), float('inf'),
                                          -float('inf'), 1e300, 1e-300, 10 ** 400, True,
                                          '0.2', None, [], {}])))
    elif kind == 'duplicate_robot':
        robot = copy.deepcopy(data.draw(st.sampled_from(robots)))
        if isinstance(robot, dict) and data.draw(st.booleans()):
            robot['name'] = data.draw(st.sampled_from(['r3', 'r1', 'r2']))
        robots.append(robot)
    elif kind == 'truncate_waypoints':
        robot = data.draw(st.sampled_from(robots))
        if isinstance(robot, dict) and isinstance(robot.get('waypoints_m'), list):
            robot['waypoints_m'] = robot['waypoints_m'][:data.draw(st.integers(0, 2))]
    elif kind == 'copy_waypoint':
        robot = data.draw(st.sampled_from(robots))
        other = data.draw(st.sampled_from(robots))
        if (isinstance(robot, dict) and isinstance(other, dict)
                and isinstance(robot.get('waypoints_m'), list)
                and isinstance(other.get('waypoints_m'), list) and other['waypoints_m']):
            point = copy.deepcopy(data.draw(st.sampled_from(other['waypoints_m'])))
            robot['waypoints_m'].insert(data.draw(st.integers(0, len(robot['waypoints_m']))),
                                        point)
    elif kind == 'near_waypoint':
        robot = data.draw(st.sampled_from(robots))
        other = data.draw(st.sampled_from(robots))
        try:
            index = data.draw(st.sampled_from([0, -1]))
            x, y = (float(v) for v in other['waypoints_m'][index])
            offset = data.draw(st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)))
            robot['waypoints_m'][index] = [x + offset[0], y + offset[1]]
        except (TypeError, ValueError, KeyError, IndexError, OverflowError):
            pass    # the structure was already broken by an earlier mutation


@FUZZ
@given(VALUES)
def test_fuzz_random_structures(data: Any) -> None:
    parse_or_input_error(data)


@FUZZ
@given(st.dictionaries(st.sampled_from(scenario_module._SCHEMA['']), VALUES, max_size=9))
def test_fuzz_random_sections(data: dict[str, Any]) -> None:
    """Random values under the real top-level keys, the rest of the document kept valid."""
    document = example()
    document.update(data)
    parse_or_input_error(document)


@FUZZ
@given(st.data())
def test_fuzz_mutations_of_a_valid_scenario(data: st.DataObject) -> None:
    document = example()
    for _ in range(data.draw(st.integers(1, 4))):
        mutate(data, document)
    parse_or_input_error(document)


@settings(max_examples=60, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(st.data())
def test_fuzz_mutations_through_the_file(tmp_path: Path, data: st.DataObject) -> None:
    """The same mutations, written as YAML and read back with load_scenario."""
    document = example()
    for _ in range(data.draw(st.integers(1, 3))):
        mutate(data, document)
    path = write(tmp_path, document)
    try:
        scenario = load_scenario(path)
    except InputError as error:
        assert str(error).startswith(str(path))
        return
    assert_invariants(scenario)


@settings(max_examples=100, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=200) | st.text(max_size=200).map(str.encode))
def test_fuzz_random_file_contents(tmp_path: Path, content: bytes) -> None:
    path = write(tmp_path, content)
    try:
        load_scenario(path)
    except InputError as error:
        assert str(error).startswith(str(path))


# --- regressions ------------------------------------------------------------------------

REGRESSION_FILES = sorted(REGRESSIONS.glob('scenario_*.yaml'))


def test_regression_files_exist() -> None:
    assert len(REGRESSION_FILES) >= 10
    for path in REGRESSION_FILES:
        assert expectation(path)[0] in ('InputError', 'valid'), path


@pytest.mark.parametrize('path', REGRESSION_FILES, ids=lambda path: path.stem)
def test_regression(path: Path) -> None:
    outcome, key, fragments = expectation(path)
    if outcome == 'valid':
        assert_invariants(load_scenario(path))
    else:
        with pytest.raises(InputError) as info:
            load_scenario(path)
        assert info.value.key == key, str(info.value)
        assert str(info.value).startswith(str(path))
        for fragment in fragments:
            assert fragment in str(info.value), str(info.value)


# --- robot types (mixed fleets) -----------------------------------------------------------

MIXED_EXAMPLE = ROOT / 'config' / 'examples' / 'mixed_scenario.yaml'


def mixed_example() -> dict[str, Any]:
    """Return the mixed-fleet example (two robot types) as a fresh Python structure."""
    return yaml.safe_load(MIXED_EXAMPLE.read_text(encoding='utf-8'))


def rejected_mixed(tmp_path: Path, change: Callable[[dict[str, Any]], None],
                   key: Optional[str], *expected: str, robot: Optional[str] = None,
                   waypoint: Optional[int] = None) -> str:
    """Apply ``change`` to the mixed example, write it, and check the InputError."""
    document = mixed_example()
    change(document)
    return rejected(write(tmp_path, document), key, *expected, robot=robot,
                    waypoint=waypoint)


def test_mixed_example_loads_with_one_view_per_type() -> None:
    """Each robot gets its type's sections; the pair distance is gamma_i + gamma_j."""
    scenario = load_scenario(MIXED_EXAMPLE)
    assert scenario.mixed and list(scenario.robot_types) == ['paper', 'large']
    assert [plan.robot_type for plan in scenario.robots] == ['paper', 'large', 'paper',
                                                             'large']
    large = scenario.robot_type_of('robot2')
    assert not large.mixed and large.robot_names == ['robot2', 'robot4']
    assert large.gamma == pytest.approx(math.hypot(0.35, 0.45), rel=1e-15)
    assert large.geometry.footprint_width == 0.7 and large.control.sampling_time == 0.1
    assert large.robot_index('robot4') == 3     # the index in the whole file
    paper = scenario.type_view('paper')
    assert paper.gamma == pytest.approx(math.hypot(0.25, 0.35), rel=1e-15)
    assert scenario.gamma_of('robot1') == paper.gamma
    assert scenario.safety_distance('robot1', 'robot2') == paper.gamma + large.gamma
    assert scenario.safety_distance('robot2', 'robot4') == 2.0 * large.gamma
    assert scenario.sampling_time == 0.1
    assert_invariants(large)
    assert_invariants(paper)


@pytest.mark.parametrize('name', ['geometry', 'gamma', 'nominal_speed', 'control', 'limits',
                                  'initial_error', 'tube'])
def test_mixed_fleet_refuses_the_fleet_wide_type_fields(name: str) -> None:
    """Reading one type's field on a mixed fleet names the per-robot accessor instead."""
    scenario = load_scenario(MIXED_EXAMPLE)
    with pytest.raises(scenario_module.MixedFleetError) as info:
        getattr(scenario, name)
    message = str(info.value)
    assert message.startswith(str(MIXED_EXAMPLE)) and '\n' not in message
    assert 'robot types paper, large' in message
    assert 'Scenario.robot_type_of(robot)' in message


def test_single_type_scenario_is_its_own_view() -> None:
    """Without robot_types the top-level sections are the only type: views are the scenario."""
    scenario = load_scenario(EXAMPLE)
    assert not scenario.mixed and scenario.robot_type_of('r2') is scenario
    assert scenario.type_views() == {'': scenario}
    assert scenario.robot_type_name('r1') == ''
    assert scenario.gamma_of('r1') == scenario.gamma
    assert scenario.safety_distance('r1', 'r2') == 2.0 * scenario.gamma
    assert scenario.sampling_time == scenario.control.sampling_time


def test_type_without_robot_types_is_refused(tmp_path: Path) -> None:
    def change(document: dict[str, Any]) -> None:
        document['robots'][1]['type'] = 'paper'

    rejected_change(tmp_path, change, 'robots[1].type', 'a robot type without robot_types',
                    'expected no type', robot='r2')


def test_robot_without_type_is_refused_in_a_mixed_fleet(tmp_path: Path) -> None:
    rejected_mixed(tmp_path, lambda doc: doc['robots'][2].pop('type'), 'robots[2].type',
                   'missing required robot type: expected one of paper, large (robot_types)',
                   robot='robot3')


def test_unknown_type_names_the_robot_the_key_and_the_types(tmp_path: Path) -> None:
    def change(document: dict[str, Any]) -> None:
        document['robots'][1]['type'] = 'huge'

    rejected_mixed(tmp_path, change, 'robots[1].type',
                   "unknown robot type 'huge': expected one of paper, large (robot_types)",
                   robot='robot2')


def test_per_type_sampling_time_is_refused(tmp_path: Path) -> None:
    def change(document: dict[str, Any]) -> None:
        document['robot_types']['large']['control']['sampling_time_s'] = 0.05

    rejected_mixed(tmp_path, change, 'robot_types.large.control.sampling_time_s',
                   'the control period is fleet-wide', 'top-level control.sampling_time_s')


def test_fleet_sampling_time_is_required_in_a_mixed_fleet(tmp_path: Path) -> None:
    rejected_mixed(tmp_path, lambda doc: doc['control'].pop('sampling_time_s'),
                   'control.sampling_time_s', 'missing required number')


def test_top_level_type_section_is_refused_with_robot_types(tmp_path: Path) -> None:
    def change(document: dict[str, Any]) -> None:
        document['nominal_speed_mps'] = 0.2

    rejected_mixed(tmp_path, change, 'nominal_speed_mps', 'given with robot_types',
                   'robot_types.<type>.nominal_speed_mps')


def test_top_level_control_bound_is_refused_with_robot_types(tmp_path: Path) -> None:
    def change(document: dict[str, Any]) -> None:
        document['control']['max_delay_s'] = 0.4

    rejected_mixed(tmp_path, change, 'control.max_delay_s', 'given with robot_types',
                   'robot_types.<type>.control.max_delay_s', 'fleet-wide sampling_time_s')


def test_empty_robot_types_is_refused(tmp_path: Path) -> None:
    def change(document: dict[str, Any]) -> None:
        document['robot_types'] = {}

    rejected_mixed(tmp_path, change, 'robot_types', 'expected at least one robot type')


def test_robot_type_name_must_be_a_name_token(tmp_path: Path) -> None:
    def change(document: dict[str, Any]) -> None:
        document['robot_types']['big one'] = document['robot_types'].pop('large')

    rejected_mixed(tmp_path, change, 'robot_types.big one', 'ROS name token',
                   "got 'big one'")


def test_type_section_keys_are_checked_at_their_full_path(tmp_path: Path) -> None:
    def misspelt(document: dict[str, Any]) -> None:
        document['robot_types']['large']['limitz'] = document['robot_types']['large'].pop(
            'limits')

    rejected_mixed(tmp_path, misspelt, 'robot_types.large.limitz', 'unknown key',
                   "did you mean 'limits'?")

    def missing(document: dict[str, Any]) -> None:
        del document['robot_types']['large']['initial_error']

    rejected_mixed(tmp_path, missing, 'robot_types.large.initial_error',
                   'missing required section')

    def slow(document: dict[str, Any]) -> None:
        document['robot_types']['large']['nominal_speed_mps'] = 0.5

    rejected_mixed(tmp_path, slow, 'robot_types.large.nominal_speed_mps',
                   'strictly between limits.speed_min_mps')


def test_mixed_starts_keep_gamma_i_plus_gamma_j(tmp_path: Path) -> None:
    """1.0 m between a paper robot's and a large robot's starts is below 0.4301 + 0.5701."""
    def change(document: dict[str, Any]) -> None:
        document['robots'][3]['waypoints_m'][0] = [2.0, 2.0]   # robot1 starts at (1, 2)

    rejected_mixed(tmp_path, change, 'robots[3].waypoints_m', 'start 1 m from the start of '
                   "robot 'robot1'", 'gamma_robot1 + gamma_robot4 = 0.4301 + 0.5701 = 1.0002 '
                   "m apart (robot types 'paper' and 'large')", robot='robot4', waypoint=0)

    def fine(document: dict[str, Any]) -> None:
        document['robots'][3]['type'] = 'paper'    # 1.0 m > 2 gamma = 0.8602 m

    document = mixed_example()
    change(document)
    fine(document)
    load_scenario(write(tmp_path, document, 'fine.yaml'))


def test_floor_must_lie_in_the_narrowest_band(tmp_path: Path) -> None:
    def change(document: dict[str, Any]) -> None:
        document['robot_types']['large']['control']['slip_band'] = 0.08

    rejected_mixed(tmp_path, change, 'environment.areas[0].mu_left',
                   'inside the slip band [0.92, 1.08]',
                   'narrowest band of the robot types: robot_types.large.control.slip_band')
