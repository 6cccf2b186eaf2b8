"""
Tests of core/io/schema.py: the one validating reader of files and parameters.

Each check, each message (the exact text the nodes and files report), the location of an
error (file, key path, robot, waypoint) and the corner cases that a loose check lets
through: YAML booleans as numbers, numeric text, NaN and infinities, integers too large
for a float, numpy scalars.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Optional

import numpy as np
import pytest
import yaml

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.io.schema import is_number, join_key, SchemaReader, show

pytestmark = pytest.mark.pure

FILE = 'fleet.yaml'


def error_of(call: Callable[[], Any]) -> InputError:
    """Run ``call`` and return the InputError it raises (one line)."""
    with pytest.raises(InputError) as info:
        call()
    assert '\n' not in str(info.value)
    return info.value


def test_location_is_joined_from_file_path_robot_and_waypoint() -> None:
    root = SchemaReader(FILE)
    robots = root.item(1, 'robots').for_robot('r2')
    assert robots.path == 'robots[1]'
    error = error_of(lambda: robots.points([[0.0, 0.0], [0.0, 'x']], 'waypoints_m'))
    assert (error.file, error.key, error.robot, error.waypoint) == (
        FILE, 'robots[1].waypoints_m', 'r2', 1)
    assert str(error) == ("fleet.yaml, key 'robots[1].waypoints_m', robot 'r2', waypoint 1: "
                          "expected a number, got 'x'")
    area = root.child('environment').item(0, 'areas')
    assert area.key('polygon_m') == 'environment.areas[0].polygon_m'
    error = error_of(lambda: area.points([[0, 0], [1, 0], [1, math.inf]], 'polygon_m'))
    assert error.key == 'environment.areas[0].polygon_m[2]' and error.waypoint is None
    assert str(error).endswith('expected a finite number, got inf')


def test_a_check_names_its_robot_over_the_readers() -> None:
    reader = SchemaReader(FILE).for_robot('r1')
    assert reader.fail('k', 'bad').robot == 'r1'
    assert reader.fail('k', 'bad', robot='r3').robot == 'r3'


def test_parameters_without_a_file_name_the_key_only() -> None:
    error = error_of(lambda: SchemaReader().number(-1.0, 'end_time', nonnegative=True))
    assert str(error) == "key 'end_time': expected a number >= 0, got -1"
    assert SchemaReader().fail('', 'bad').key is None


def test_join_key() -> None:
    assert join_key('', 'a') == 'a' and join_key('a', '') == 'a'
    assert join_key('a', 'b') == 'a.b' and join_key('a', '[3]') == 'a[3]'
    assert SchemaReader(path='tube').child('K').item(0).path == 'tube.K[0]'


@pytest.mark.parametrize('value, shown', [
    (None, 'null (an empty value)'), (b'\x00\x01', 'binary data (2 bytes)'),
    ('x' * 100, repr('x' * 100)[:57] + '...'), (np.float64(0.5), '0.5'), (True, 'True')])
def test_show(value: Any, shown: str) -> None:
    assert show(value) == shown


@pytest.mark.parametrize('value, expected', [
    (1, True), (0.5, True), (np.float32(0.5), True), (np.int64(3), True),
    (math.nan, True), (True, False), (np.bool_(False), False), ('1', False), (None, False)])
def test_is_number(value: Any, expected: bool) -> None:
    assert is_number(value) is expected


# ------------------------------------------------------------------ numbers


@pytest.mark.parametrize('text', ['true', 'false', 'yes', 'on'])
def test_yaml_booleans_are_not_numbers(text: str) -> None:
    value = yaml.safe_load(f'v: {text}')['v']
    assert isinstance(value, bool)
    error = error_of(lambda: SchemaReader(FILE).number(value, 'v'))
    assert error.detail == f'expected a number, got {value!r}'
    error = error_of(lambda: SchemaReader(FILE).numbers([1.0, value], 'v'))
    assert error.detail == f'expected a list of numbers, found {value!r}'
    error = error_of(lambda: SchemaReader(FILE).integer(value, 'v'))
    assert error.detail == f'expected an integer, got {value!r}'


def test_numbers_are_not_booleans() -> None:
    for value in (0, 1, 1.0, 'true'):
        error = error_of(lambda: SchemaReader().boolean(value, 'flag'))
        assert error.detail == f'expected true or false, got {value!r}'
    assert SchemaReader().boolean(np.bool_(True), 'flag') is True
    assert SchemaReader().boolean(False, 'flag') is False


def test_numeric_text_gets_the_yaml_hint_only_when_asked() -> None:
    value = yaml.safe_load('v: 4e-1')['v']
    assert value == '4e-1'
    plain = error_of(lambda: SchemaReader(FILE).number(value, 'v'))
    assert plain.detail == "expected a number, got '4e-1'"
    hinted = error_of(lambda: SchemaReader(FILE, yaml_hints=True).number(value, 'v'))
    assert hinted.detail == ("expected a number, got '4e-1' (a quoted number, or an exponent "
                             'without a decimal point such as 4e-1, is text in YAML: write '
                             '0.4 or 4.0e-1)')
    other = error_of(lambda: SchemaReader(FILE, yaml_hints=True).number('fast', 'v'))
    assert other.detail == "expected a number, got 'fast'"


@pytest.mark.parametrize('text, shown', [('.nan', 'nan'), ('.inf', 'inf'), ('-.inf', '-inf')])
def test_not_finite(text: str, shown: str) -> None:
    value = yaml.safe_load(f'v: {text}')['v']
    error = error_of(lambda: SchemaReader(FILE).number(value, 'v'))
    assert error.detail == f'expected a finite number, got {shown}'
    error = error_of(lambda: SchemaReader(FILE).numbers([0.0, value], 'v'))
    assert error.detail == f'expected finite numbers, found {shown}'


def test_infinities_allowed_nan_never() -> None:
    reader = SchemaReader(FILE)
    assert reader.number(math.inf, 'v', finite=False) == math.inf
    assert reader.number(-math.inf, 'v', finite=False) == -math.inf
    assert error_of(lambda: reader.number(math.nan, 'v', finite=False)).detail == \
        'expected a number, got nan'
    assert list(reader.numbers([-math.inf, 1, math.inf], 'v', finite=False)) == \
        [-math.inf, 1.0, math.inf]
    assert error_of(lambda: reader.numbers([math.nan], 'v', finite=False)).detail == \
        'expected numbers, found nan'
    # The bounds still apply to infinities.
    assert error_of(lambda: reader.number(-math.inf, 'v', finite=False,
                                          nonnegative=True)).detail == \
        'expected a number >= 0, got -inf'


def test_integer_too_large_for_a_float() -> None:
    reader = SchemaReader(FILE)
    assert error_of(lambda: reader.number(10 ** 400, 'v')).detail == \
        'expected a finite number, got an integer too large for a float'
    assert error_of(lambda: reader.numbers([10 ** 400], 'v')).detail == \
        'expected finite numbers, found an integer too large for a float'


@pytest.mark.parametrize('bounds, value, relation', [
    ({'positive': True}, 0.0, '> 0'), ({'positive': True}, -2.5, '> 0'),
    ({'nonnegative': True}, -0.01, '>= 0'), ({'minimum': 1.0}, 0.5, '>= 1'),
    ({'maximum': 0.9}, 0.95, '<= 0.9'), ({'greater_than': 2.0}, 2.0, '> 2'),
    ({'less_than': 1.0}, 1.0, '< 1'), ({'positive': True, 'maximum': 90.0}, 91.0, '<= 90'),
    ({'positive': True, 'maximum': 90.0}, -1.0, '> 0'),
])
def test_bounds(bounds: dict[str, Any], value: float, relation: str) -> None:
    error = error_of(lambda: SchemaReader(FILE).number(value, 'v', **bounds))
    assert error.detail == f'expected a number {relation}, got {value:g}'


@pytest.mark.parametrize('bounds, value', [
    ({'positive': True}, 1e-300), ({'nonnegative': True}, 0.0), ({'minimum': 1.0}, 1.0),
    ({'maximum': 0.9}, 0.9), ({'greater_than': 2.0}, 2.0000001), ({'less_than': 1.0}, 0.99),
])
def test_bounds_at_the_edge_pass(bounds: dict[str, Any], value: float) -> None:
    assert SchemaReader(FILE).number(value, 'v', **bounds) == value


@pytest.mark.parametrize('value, shown', [
    ('soon', "'soon'"), (None, 'null (an empty value)'), (math.inf, 'inf'), (math.nan, 'nan'),
    (-1.0, '-1.0'), (True, 'True')])
def test_one_message_of_the_callers_for_every_failure(value: Any, shown: str) -> None:
    reader = SchemaReader('state.json')
    error = error_of(lambda: reader.number(value, 'grants.a.start_time', nonnegative=True,
                                           expected='a finite time >= 0 s', robot='a'))
    assert (error.key, error.robot, error.detail) == (
        'grants.a.start_time', 'a', f'expected a finite time >= 0 s, got {shown}')
    assert reader.number(2, 'k', nonnegative=True, expected='a finite time >= 0 s') == 2.0


def test_numbers_come_back_as_floats() -> None:
    for value in (3, np.int32(3), np.float32(3.0), 3.0):
        number = SchemaReader().number(value, 'v')
        assert type(number) is float and number == 3.0


def test_get_number_reads_a_key_with_its_default() -> None:
    reader = SchemaReader(FILE).child('control')
    assert reader.get_number({'a': 2}, 'a', positive=True) == 2.0
    assert reader.get_number({}, 'a', default=0.25) == 0.25
    error = error_of(lambda: reader.get_number({}, 'a', robot='r1'))
    assert (error.key, error.robot, error.detail) == ('control.a', 'r1',
                                                      'missing required number')
    error = error_of(lambda: reader.get_number({'a': -1}, 'a', positive=True))
    assert (error.key, error.detail) == ('control.a', 'expected a number > 0, got -1')


def test_list_of_numbers() -> None:
    reader = SchemaReader(FILE)
    assert reader.numbers(np.array([[1, 2], [3, 4]]), 'm', length=4).tolist() == [1, 2, 3, 4]
    assert error_of(lambda: reader.numbers('1, 2', 'm')).detail == \
        "expected a list of numbers, got '1, 2'"
    assert error_of(lambda: reader.numbers({'a': 1}, 'm')).detail == \
        "expected a list of numbers, got {'a': 1}"
    assert error_of(lambda: reader.numbers([1.0, None], 'm')).detail == \
        'expected a list of numbers, found null (an empty value)'
    assert error_of(lambda: reader.numbers([1.0, 2.0], 'm', length=3)).detail == \
        'expected 3 numbers, got 2'
    assert error_of(lambda: reader.numbers([1.0, 'x'], 'm', robot='r1')).robot == 'r1'


@pytest.mark.parametrize('value, bounds, detail', [
    (-1, {'minimum': 0}, 'expected an integer >= 0, got -1'),
    (2.5, {'minimum': 0}, 'expected an integer >= 0, got 2.5'),
    (4.0, {'minimum': 0}, 'expected an integer >= 0, got 4.0'),
    (1001, {'minimum': 0, 'maximum': 1000}, 'expected an integer >= 0 and <= 1000, got 1001'),
    (7, {'maximum': 5}, 'expected an integer <= 5, got 7'),
    ('3', {}, "expected an integer, got '3'"),
    (math.nan, {'whole_floats': True}, 'expected an integer, got nan'),
    (math.inf, {'whole_floats': True}, 'expected an integer, got inf'),
    (4.5, {'whole_floats': True}, 'expected an integer, got 4.5'),
])
def test_integer_refused(value: Any, bounds: dict[str, Any], detail: str) -> None:
    assert error_of(lambda: SchemaReader().integer(value, 'n', **bounds)).detail == detail


def test_integer_accepted() -> None:
    reader = SchemaReader()
    assert reader.integer(np.int64(4), 'n', minimum=0) == 4
    whole = reader.integer(4.0, 'n', minimum=0, whole_floats=True)
    assert whole == 4 and type(whole) is int
    assert reader.integer(10 ** 30, 'n') == 10 ** 30


# ------------------------------------------------------------------ structure


def test_missing_and_mappings() -> None:
    reader = SchemaReader(FILE, 'tube')
    assert reader.get({'K': 1}, 'K') == 1 and reader.get({}, 'K', default=None) is None
    error = error_of(lambda: reader.get({}, 'K'))
    assert (error.key, error.detail) == ('tube.K', 'missing required key')
    assert error_of(lambda: reader.get({}, 'K', 'section')).detail == \
        'missing required section'
    assert error_of(lambda: reader.mapping([1], 'xy')).detail == \
        'expected a mapping of keys to values, got [1]'
    assert error_of(lambda: reader.mapping(None, 'xy', 'a mapping robot -> intervals')) \
        .detail == 'expected a mapping robot -> intervals, got null (an empty value)'


def test_unknown_keys_name_the_nearest_known_one() -> None:
    reader = SchemaReader(FILE, 'limits')
    allowed = ('speed_min', 'speed_max')
    reader.known({'speed_min': 1}, allowed)
    error = error_of(lambda: reader.known({'speed_mx': 1}, allowed))
    assert (error.key, error.detail) == (
        'limits.speed_mx', "unknown key: expected one of speed_min, speed_max; did you mean "
        "'speed_max'?")
    error = error_of(lambda: reader.known({'colour': 1}, allowed))
    assert error.detail == 'unknown key: expected one of speed_min, speed_max'
    reader.known({'colour': 1}, allowed, strict=False)       # not close: left to others
    with pytest.raises(InputError, match='did you mean'):
        reader.known({'speed_mx': 1}, allowed, strict=False)
    error = error_of(lambda: reader.known({3: 1}, allowed, 'sub'))
    assert (error.key, error.detail) == ('limits.sub.3', 'expected a text key, got 3')


def test_sequences_strings_choices_names() -> None:
    reader = SchemaReader(FILE)
    assert reader.sequence(np.array([1, 2]), 'l') == [1, 2]
    assert error_of(lambda: reader.sequence('ab', 'l', 'a list of robots')).detail == \
        "expected a list of robots, got 'ab'"
    assert reader.string('x', 'name') == 'x' and reader.string('', 'n', nonempty=False) == ''
    assert error_of(lambda: reader.string('  ', 'name')).detail == \
        "expected a non-empty string, got '  '"
    assert error_of(lambda: reader.string(7, 'name', nonempty=False)).detail == \
        'expected a string, got 7'
    assert reader.choice('b', 'mode', ('a', 'b')) == 'b'
    assert error_of(lambda: reader.choice('c', 'mode', ('a', 'b'))).detail == \
        "expected one of a, b, got 'c'"
    assert error_of(lambda: reader.choice(['a'], 'mode', ('a', 'b'))).detail == \
        "expected one of a, b, got ['a']"
    assert reader.names(None, 'n') == () and reader.names(['a', 'b'], 'n') == ('a', 'b')
    for bad in ('ab', ['a', ''], ['a', 3], 5):
        assert error_of(lambda: reader.names(bad, 'n')).detail == \
            f'expected a list of non-empty names, got {bad!r}'
    assert error_of(lambda: reader.names(['a', 'a'], 'n')).detail == \
        "expected unique names, got ['a', 'a']"


@pytest.mark.parametrize('value, robot, key, waypoint, detail', [
    ('x', None, 'p', None, "expected a list of [x, y] points, got 'x'"),
    ([[0, 0]], None, 'p', None, 'expected at least 2 points [x, y], got 1'),
    ([[0, 0], [1]], None, 'p[1]', None, 'expected a point [x, y], got [1]'),
    ([[0, 0], b'ab'], 'r1', 'p', 1, 'expected a point [x, y], got binary data (2 bytes)'),
    ([[0, 0], [1, True]], 'r1', 'p', 1, 'expected a number, got True'),
    ([[0, 0], [2e7, 0]], 'r1', 'p', 1, 'expected a coordinate within +-1e+07 m, got 2e+07'),
])
def test_points(value: Any, robot: Optional[str], key: str, waypoint: Optional[int],
                detail: str) -> None:
    error = error_of(lambda: SchemaReader(FILE).points(value, 'p', robot, minimum=2,
                                                       coordinate_limit=1e7))
    assert (error.key, error.robot, error.waypoint, error.detail) == (key, robot, waypoint,
                                                                      detail)


def test_points_accepted() -> None:
    points = SchemaReader(FILE).points(np.array([[0, 1], [2, 3]]), 'p')
    assert points.dtype == float and points.tolist() == [[0.0, 1.0], [2.0, 3.0]]
    assert SchemaReader(FILE).points([], 'p', minimum=0).shape == (0, 2)
