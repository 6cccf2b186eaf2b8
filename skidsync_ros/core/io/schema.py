"""
One validating reader for every input: scenario and delays files, node parameters, state files.

A :class:`SchemaReader` walks a parsed YAML (or JSON, or rclpy parameter) mapping and
knows where it stands: the file, the key path (``environment.areas[0].polygon_m``), the
robot and the waypoint. Every check raises
:class:`~skidsync_ros.core.common.errors.InputError` at that location, saying on one line
what was expected and what was found (``expected a number > 0, got -0.1``).

Location. A reader's ``path`` is the key path of the mapping it reads; :meth:`child` and
:meth:`item` return readers one level down (``.name``, ``[index]``), and a ``key`` given to
any check is relative to the reader's path. Keys already spelt out in full work on the root
reader (path ``''``). A reader may carry a robot (:meth:`for_robot`), which every error it
raises then names; a check's own ``robot=`` argument overrides it.

Numbers (:meth:`number`, :meth:`numbers`, :meth:`integer`). YAML booleans are never
numbers (``true`` is an ``int`` in Python), nor is numeric text (``'0.1'``, or ``4e-1``,
which YAML 1.1 reads as text); NaN is always refused, infinities unless ``finite=False``;
an integer too large for a float is refused. Bounds: ``positive`` (> 0), ``nonnegative``
(>= 0), ``minimum``/``maximum`` (inclusive), ``greater_than``/``less_than`` (exclusive),
checked in that order, the first one violated giving the message (or, with
``expected=``, one message of the caller's for every failure). :meth:`integer` takes
Python and numpy integers (and whole floats such as ``4.0`` with ``whole_floats=True``).
Booleans (:meth:`boolean`) are ``true``/``false`` only, never 0 or 1.

The messages, by check (``X`` is the value found, shown on one short line, ``null (an empty
value)`` for None):

- missing: ``missing required <what>``; mapping: ``expected <what>, got X``; unknown key:
  ``unknown key: expected one of a, b; did you mean 'a'?``; text key: ``expected a text
  key, got X``;
- number: ``expected a number, got X``, ``expected a finite number, got inf``,
  ``expected a number > 0, got -1``, ``>= 0``, ``>= m``, ``<= m``, ``> m``, ``< m``;
- list of numbers: ``expected a list of numbers, got X`` / ``found X``, ``expected finite
  numbers, found inf``, ``expected N numbers, got M``;
- integer: ``expected an integer >= m and <= M, got X``; boolean: ``expected true or
  false, got X``; choice: ``expected one of a, b, got X``; string: ``expected a non-empty
  string, got X``; names: ``expected a list of non-empty names, got X``, ``expected unique
  names, got [...]``; points: ``expected a point [x, y], got X``.
"""

from __future__ import annotations

import difflib
import math
import numbers as numeric
import re
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from skidsync_ros.core.common.errors import InputError

#: Text that YAML 1.1 leaves a string although it reads like a number (``'0.1'``, ``4e-1``).
_NUMERIC_TEXT = re.compile(r'[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?')
_YAML_NUMBER_HINT = (' (a quoted number, or an exponent without a decimal point such as '
                     '4e-1, is text in YAML: write 0.4 or 4.0e-1)')
_TEXT_TYPES = (str, bytes, bytearray, memoryview)
_MISSING = object()


def show(value: Any) -> str:
    """Show a value found in the input on one short line (for error messages)."""
    if value is None:
        return 'null (an empty value)'
    if isinstance(value, (bytes, bytearray)):
        return f'binary data ({len(value)} bytes)'
    if isinstance(value, (np.generic,)):
        value = value.item()
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + '...'


def join_key(path: str, key: str = '') -> str:
    """Join a key path and a key: ``a`` + ``b`` is ``a.b``, ``a`` + ``[0]`` is ``a[0]``."""
    if not path:
        return key
    if not key:
        return path
    return path + key if key.startswith('[') else f'{path}.{key}'


def is_number(value: Any) -> bool:
    """Check that a value is a real number and not a boolean (YAML ``true`` is no number)."""
    return isinstance(value, numeric.Real) and not isinstance(value, (bool, np.bool_))


def _bounds(number: float, positive: bool, nonnegative: bool, minimum: Optional[float],
            maximum: Optional[float], greater_than: Optional[float],
            less_than: Optional[float]) -> list[tuple[bool, str]]:
    """List (whether it holds, its text) for each bound asked for, in the documented order."""
    bounds = []
    if positive:
        bounds.append((number > 0.0, '> 0'))
    if nonnegative:
        bounds.append((number >= 0.0, '>= 0'))
    if minimum is not None:
        bounds.append((number >= minimum, f'>= {minimum:g}'))
    if maximum is not None:
        bounds.append((number <= maximum, f'<= {maximum:g}'))
    if greater_than is not None:
        bounds.append((number > greater_than, f'> {greater_than:g}'))
    if less_than is not None:
        bounds.append((number < less_than, f'< {less_than:g}'))
    return bounds


class SchemaReader:
    """
    Typed, located access to a parsed mapping; every mistake is a one-line InputError.

    Parameters
    ----------
    file
        the file read (None for node parameters: the errors then name the key only).
    path
        the key path of the mapping this reader reads (``''``: the top level).
    robot
        the robot every error of this reader names (None: none).
    yaml_hints
        add to "expected a number" a hint when the text found reads like a number
            (YAML 1.1 reads ``4e-1`` as text).

    """

    def __init__(self, file: Optional[str] = None, path: str = '', *,
                 robot: Optional[str] = None, yaml_hints: bool = False) -> None:
        """Build a reader at ``path`` of ``file``."""
        self.file = file
        self.path = path
        self.robot = robot
        self.yaml_hints = yaml_hints

    # ------------------------------------------------------------------ location

    def key(self, key: str = '') -> str:
        """Return the full key path of ``key`` (relative to this reader's path)."""
        return join_key(self.path, key)

    def child(self, key: str) -> SchemaReader:
        """Return the reader of the mapping at ``key`` (one level down: ``path.key``)."""
        return SchemaReader(self.file, self.key(key), robot=self.robot,
                            yaml_hints=self.yaml_hints)

    def item(self, index: int, key: str = '') -> SchemaReader:
        """Return the reader of item ``index`` of the list at ``key``: ``path.key[index]``."""
        return SchemaReader(self.file, join_key(self.key(key), f'[{index}]'),
                            robot=self.robot, yaml_hints=self.yaml_hints)

    def for_robot(self, robot: Optional[str]) -> SchemaReader:
        """Return this reader naming ``robot`` in every error."""
        return SchemaReader(self.file, self.path, robot=robot, yaml_hints=self.yaml_hints)

    def fail(self, key: str, message: str, robot: Optional[str] = None,
             waypoint: Optional[int] = None) -> InputError:
        """Return (not raise) the InputError for ``message`` at ``key`` of this reader."""
        full = self.key(key)
        return InputError(message, file=self.file, key=full or None,
                          robot=robot if robot is not None else self.robot,
                          waypoint=waypoint)

    # ------------------------------------------------------------------ structure

    def get(self, data: Mapping[str, Any], key: str, what: str = 'key',
            default: Any = _MISSING) -> Any:
        """Return ``data[key]``; missing without a default: ``missing required <what>``."""
        if key in data:
            return data[key]
        if default is not _MISSING:
            return default
        raise self.fail(key, f'missing required {what}')

    def mapping(self, value: Any, key: str = '', what: str = 'a mapping of keys to values',
                robot: Optional[str] = None) -> Mapping[str, Any]:
        """Check that ``value`` is a mapping."""
        if not isinstance(value, Mapping):
            raise self.fail(key, f'expected {what}, got {show(value)}', robot)
        return value

    def known(self, data: Mapping[Any, Any], allowed: Sequence[str], key: str = '',
              robot: Optional[str] = None, strict: bool = True) -> None:
        """
        Reject keys of ``data`` (the mapping at ``key``) that are not in ``allowed``.

        A misspelt optional key must not fall back to its default, so the message names the
        nearest allowed key. With ``strict=False`` only keys close to an allowed one are
        rejected (the others are left for other tools). Keys must be text.
        """
        for name in data:
            if not isinstance(name, str):
                raise self.fail(join_key(key, str(name)), f'expected a text key, got '
                                f'{show(name)}', robot)
            if name in allowed:
                continue
            close = difflib.get_close_matches(name, allowed, n=1, cutoff=0.75)
            if not strict and not close:
                continue
            hint = f'; did you mean {close[0]!r}?' if close else ''
            raise self.fail(join_key(key, name), f'unknown key: expected one of '
                            f'{", ".join(allowed)}{hint}', robot)

    def sequence(self, value: Any, key: str = '', what: str = 'a list',
                 robot: Optional[str] = None) -> Sequence[Any]:
        """Check that ``value`` is a list (a numpy array counts; text does not)."""
        if isinstance(value, np.ndarray):
            value = value.tolist()
        if not isinstance(value, Sequence) or isinstance(value, _TEXT_TYPES):
            raise self.fail(key, f'expected {what}, got {show(value)}', robot)
        return value

    def string(self, value: Any, key: str = '', nonempty: bool = True) -> str:
        """Check that ``value`` is text (not blank, with ``nonempty``)."""
        if not isinstance(value, str) or (nonempty and not value.strip()):
            raise self.fail(key, f'expected a{" non-empty" if nonempty else ""} string, got '
                            f'{show(value)}')
        return value

    def choice(self, value: Any, key: str, choices: Sequence[str]) -> str:
        """Check that ``value`` is one of ``choices``."""
        if not isinstance(value, str) or value not in choices:
            raise self.fail(key, f'expected one of {", ".join(choices)}, got {show(value)}')
        return value

    def names(self, value: Any, key: str = '') -> tuple[str, ...]:
        """Check a list of unique non-empty names; None is the empty list."""
        if value is None:
            return ()
        if (isinstance(value, _TEXT_TYPES) or not isinstance(value, (Sequence, np.ndarray))
                or not all(isinstance(name, str) and name for name in value)):
            raise self.fail(key, f'expected a list of non-empty names, got {show(value)}')
        names = tuple(str(name) for name in value)
        if len(set(names)) != len(names):
            raise self.fail(key, f'expected unique names, got {list(names)}')
        return names

    def boolean(self, value: Any, key: str = '') -> bool:
        """Check a boolean: true or false (never 0, 1 or text)."""
        if not isinstance(value, (bool, np.bool_)):
            raise self.fail(key, f'expected true or false, got {show(value)}')
        return bool(value)

    # ------------------------------------------------------------------ numbers

    def number(self, value: Any, key: str = '', *, positive: bool = False,
               nonnegative: bool = False, minimum: Optional[float] = None,
               maximum: Optional[float] = None, greater_than: Optional[float] = None,
               less_than: Optional[float] = None, finite: bool = True,
               expected: Optional[str] = None, robot: Optional[str] = None,
               waypoint: Optional[int] = None) -> float:
        """
        Check a real number and its bounds; return it as a float.

        NaN is refused; infinities too unless ``finite=False`` (the bounds still apply).
        With ``expected`` (``'a finite time >= 0 s'``) every failure of this check reads
        ``expected <expected>, got X`` instead of the check's own words.
        """
        if expected is not None:
            try:
                return self.number(value, key, positive=positive, nonnegative=nonnegative,
                                   minimum=minimum, maximum=maximum,
                                   greater_than=greater_than, less_than=less_than,
                                   finite=finite, robot=robot, waypoint=waypoint)
            except InputError:
                raise self.fail(key, f'expected {expected}, got {show(value)}', robot,
                                waypoint) from None
        if not is_number(value):
            hint = ''
            if (self.yaml_hints and isinstance(value, str)
                    and _NUMERIC_TEXT.fullmatch(value.strip())):
                hint = _YAML_NUMBER_HINT
            raise self.fail(key, f'expected a number, got {show(value)}{hint}', robot,
                            waypoint)
        try:
            number = float(value)
        except (OverflowError, ValueError):
            raise self.fail(key, 'expected a finite number, got an integer too large for '
                            'a float', robot, waypoint) from None
        if math.isnan(number) or (finite and math.isinf(number)):
            raise self.fail(key, f'expected a {"finite " if finite else ""}number, got '
                            f'{number}', robot, waypoint)
        for holds, relation in _bounds(number, positive, nonnegative, minimum, maximum,
                                       greater_than, less_than):
            if not holds:
                raise self.fail(key, f'expected a number {relation}, got {number:g}', robot,
                                waypoint)
        return number

    def get_number(self, data: Mapping[str, Any], key: str, *,
                   default: Optional[float] = None, **bounds: Any) -> float:
        """Read the number at ``data[key]`` (see :meth:`number`); missing: the default."""
        if key not in data:
            if default is not None:
                return float(default)
            raise self.fail(key, 'missing required number', bounds.get('robot'))
        return self.number(data[key], key, **bounds)

    def integer(self, value: Any, key: str = '', *, minimum: Optional[int] = None,
                maximum: Optional[int] = None, whole_floats: bool = False,
                robot: Optional[str] = None) -> int:
        """Check an integer in range: never a boolean, a whole float with ``whole_floats``."""
        relation = ' and '.join(part for part in (
            f'>= {minimum}' if minimum is not None else '',
            f'<= {maximum}' if maximum is not None else '') if part)
        message = f'expected an integer{" " + relation if relation else ""}, got {show(value)}'
        if isinstance(value, (numeric.Integral, np.integer)) and is_number(value):
            whole = int(value)
        elif (whole_floats and is_number(value) and math.isfinite(float(value))
              and float(value).is_integer()):
            whole = int(float(value))
        else:
            raise self.fail(key, message, robot)
        if ((minimum is not None and whole < minimum)
                or (maximum is not None and whole > maximum)):
            raise self.fail(key, message, robot)
        return whole

    def numbers(self, value: Any, key: str = '', length: Optional[int] = None,
                finite: bool = True, robot: Optional[str] = None) -> np.ndarray:
        """
        Check a list of numbers, or a numpy array; return it as a float array.

        NaN is refused; infinities too unless ``finite=False``.
        """
        if isinstance(value, np.ndarray):
            value = value.ravel().tolist()
        if isinstance(value, _TEXT_TYPES) or not isinstance(value, Sequence):
            raise self.fail(key, f'expected a list of numbers, got {show(value)}', robot)
        out = []
        for item in value:
            if not is_number(item):
                raise self.fail(key, f'expected a list of numbers, found {show(item)}', robot)
            try:
                number = float(item)
            except (OverflowError, ValueError):
                raise self.fail(key, 'expected finite numbers, found an integer too large '
                                'for a float', robot) from None
            if math.isnan(number) or (finite and math.isinf(number)):
                raise self.fail(key, f'expected {"finite numbers" if finite else "numbers"}, '
                                f'found {number}', robot)
            out.append(number)
        if length is not None and len(out) != length:
            raise self.fail(key, f'expected {length} numbers, got {len(out)}', robot)
        return np.asarray(out, dtype=float)

    def points(self, value: Any, key: str = '', robot: Optional[str] = None,
               minimum: int = 1, coordinate_limit: Optional[float] = None) -> np.ndarray:
        """
        Check a list of points [x, y] (metres); return an (n, 2) float array.

        With a robot the points are its waypoints: an error names the robot and the
        waypoint's index. Without one (bounds, polygons) the index goes into the key
        (``polygon_m[2]``). ``coordinate_limit`` bounds every |coordinate|.
        """
        value = self.sequence(value, key, 'a list of [x, y] points', robot)
        if len(value) < minimum:
            raise self.fail(key, f'expected at least {minimum} points [x, y], got {len(value)}',
                            robot)
        named = robot if robot is not None else self.robot
        rows = []
        for index, point in enumerate(value):
            where = key if named is not None else join_key(key, f'[{index}]')
            waypoint = index if named is not None else None
            if isinstance(point, np.ndarray):
                point = point.tolist()
            if (not isinstance(point, Sequence) or isinstance(point, _TEXT_TYPES)
                    or len(point) != 2):
                raise self.fail(where, f'expected a point [x, y], got {show(point)}', robot,
                                waypoint)
            row = []
            for coordinate in point:
                number = self.number(coordinate, where, robot=robot, waypoint=waypoint)
                if coordinate_limit is not None and abs(number) > coordinate_limit:
                    raise self.fail(where, f'expected a coordinate within '
                                    f'+-{coordinate_limit:g} m, got {number:g}', robot,
                                    waypoint)
                row.append(number)
            rows.append(row)
        return np.asarray(rows, dtype=float).reshape(-1, 2)
