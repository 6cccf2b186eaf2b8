"""
The coordinator's grant book: one departure grant per robot, expiry, durable state.

A grant is the answer of the online phase (eqs. 37-41, :mod:`skidsync_ros.core.scheduler`)
to one robot's request: request time, granted start, delay and the binding window edge.

Idempotency. A robot that asks again while its grant still counts gets the same grant
(same sequence number and times), so clients may retry a request whose answer was lost.

Expiry. The paper schedules each robot once against "the first N-1 robots" (Sect. III.B)
and never says when a robot stops constraining the others. A grant of robot g with start
``s_g`` constrains a future request at ``t >= now`` only if ``t`` lies in an open window
``(s_g + lo, s_g + hi)`` of some pair ``(g, r)``; that is impossible once
``now >= s_g + hi`` for every window of every pair, and never happens for ``hi = +inf``.
A grant therefore stops counting when ``now > s_g + duration_g`` (the robot has arrived)
AND ``now >= s_g + max hi`` over all pairs and both window modes. Only then may the robot
request a new departure; until then it keeps getting the same grant.

Durability. With a state file every new grant is written with
:func:`skidsync_ros.core.fileio.atomic_write_text` (temporary file, fsync, rename, directory
fsync) BEFORE it is committed in memory and answered, so an acknowledged grant survives
``kill -9``. The file records its format and version, the delays file's
``scenario_digest`` and robot list; a file that is corrupt or belongs to another scenario
is refused with :class:`~skidsync_ros.core.errors.InputError`, never silently ignored.
"""

from __future__ import annotations

from dataclasses import dataclass
import json
import math
from pathlib import Path
import threading
from typing import Any, Mapping, Optional, Sequence

from skidsync_ros.core.delays import DelaysData
from skidsync_ros.core.errors import InputError
from skidsync_ros.core.fileio import atomic_write_text
from skidsync_ros.core.scheduler import (
    Binding, earliest_start, horizon, MODES, windows_for_mode, WindowsOf)

STATE_FORMAT = 'skidsync_ros coordinator state'
STATE_VERSION = 1

#: Robot states published on /schedule.
STATES: tuple[str, ...] = ('idle', 'waiting', 'running', 'done')


class StateWriteError(RuntimeError):
    """The state file could not be written; the grant was not given."""


@dataclass(frozen=True)
class Grant:
    """
    One departure grant (the solution of eqs. 37-41 for one request).

    Attributes
    ----------
    robot
        the robot that asked.
    sequence
        1, 2, ... in the order grants were given (across restarts).
    request_time
        ``t_req`` on the coordinator's clock, seconds.
    start_time
        granted departure ``t_req + Delta_t``, seconds.
    delay
        ``Delta_t = start_time - request_time`` >= 0 (eq. 38).
    binding
        the window edge that forced the wait, or None (no wait).
    mode
        ``'exact'`` (union of windows) or ``'hull'`` (paper's eq. 36 hull).

    """

    robot: str
    sequence: int
    request_time: float
    start_time: float
    delay: float
    binding: Optional[Binding]
    mode: str

    def to_json(self) -> dict[str, Any]:
        """Return a plain mapping for the state file (floats round-trip through JSON)."""
        binding = None
        if self.binding is not None:
            binding = {'robot': self.binding.robot, 'edge': self.binding.edge,
                       'window': [self.binding.window[0], self.binding.window[1]],
                       'offset': self.binding.offset}
        return {'robot': self.robot, 'sequence': self.sequence,
                'request_time': self.request_time, 'start_time': self.start_time,
                'delay': self.delay, 'binding': binding, 'mode': self.mode}


@dataclass(frozen=True)
class RequestOutcome:
    """What a request produced: the grant, and whether it was given just now."""

    grant: Grant
    new: bool


def _fmt(value: float) -> str:
    return f'{value:.9f}'


def format_grant_message(grant: Grant, new: bool) -> str:
    """
    Format the Trigger response message of a grant (see docs/coordinator.md).

    Machine-readable ``key=value`` fields separated by single spaces, then ``'; '`` and a
    human-readable sentence. Times have 9 decimals (the resolution of ROS time).
    """
    binding = grant.binding
    fields = [
        f'request_time={_fmt(grant.request_time)}',
        f'start_time={_fmt(grant.start_time)}',
        f'delay={_fmt(grant.delay)}',
        f'binding={binding.robot if binding else "none"}',
        f'edge={binding.edge if binding else "none"}',
        f'offset={_fmt(binding.offset) if binding else "none"}',
        f'sequence={grant.sequence}',
        f'mode={grant.mode}',
        f'new={"true" if new else "false"}',
    ]
    if binding is not None:
        text = binding.describe(grant.robot)
    else:
        text = f'{grant.robot} departs at its request time: no window binds'
    if not new:
        text = 'grant unchanged (already granted); ' + text
    return ' '.join(fields) + '; ' + text


def format_failure_message(kind: str, reason: str) -> str:
    """Format the message of a refused request: ``error=<kind>; <reason>``."""
    return f'error={kind}; {reason}'


def parse_message(message: str) -> dict[str, str]:
    """Parse the ``key=value`` fields of a response (before the first ``'; '``)."""
    head = message.split('; ', 1)[0]
    fields: dict[str, str] = {}
    for token in head.split():
        key, sep, value = token.partition('=')
        if not sep or not key:
            raise InputError(f'expected key=value fields, found {token!r}', key='message')
        fields[key] = value
    return fields


class StateFile:
    """The coordinator's durable grant book (JSON), bound to one delays file."""

    def __init__(self, path: str | Path, robots: Sequence[str], scenario_digest: str,
                 scenario_name: str = '') -> None:
        """Bind the file at ``path`` to a delays file's robots and scenario digest."""
        self.path = Path(path)
        self.robots = list(robots)
        self.scenario_digest = scenario_digest
        self.scenario_name = scenario_name

    def render(self, grants: Mapping[str, Grant], next_sequence: int) -> str:
        """Text of the state file for the given grants."""
        document = {
            'format': STATE_FORMAT,
            'format_version': STATE_VERSION,
            'scenario_name': self.scenario_name,
            'scenario_digest': self.scenario_digest,
            'robots': self.robots,
            'next_sequence': next_sequence,
            'grants': {robot: grants[robot].to_json() for robot in self.robots
                       if robot in grants},
        }
        return json.dumps(document, indent=1) + '\n'

    def save(self, grants: Mapping[str, Grant], next_sequence: int) -> None:
        """
        Write the book durably (atomic rename, fsyncs).

        Raises
        ------
        StateWriteError
            the file or its directory cannot be written.

        """
        try:
            atomic_write_text(self.path, self.render(grants, next_sequence))
        except OSError as error:
            raise StateWriteError(f'cannot write state file {self.path}: '
                                  f'{error.strerror or error}') from None

    def _fail(self, message: str, key: Optional[str] = None,
              robot: Optional[str] = None) -> InputError:
        return InputError(message, file=str(self.path), key=key, robot=robot)

    def load(self) -> Optional[tuple[dict[str, Grant], int]]:
        """
        Read and validate the book; None if the file does not exist.

        Raises
        ------
        InputError
            unreadable or corrupt file, another format or version, another
                scenario (digest) or another robot list.

        """
        try:
            text = self.path.read_text(encoding='utf-8')
        except FileNotFoundError:
            return None
        except IsADirectoryError:
            raise self._fail('state file is a directory') from None
        except OSError as error:
            raise self._fail(f'cannot read state file: {error.strerror}') from None
        except UnicodeDecodeError:
            raise self._fail('state file is corrupt: not UTF-8 text') from None
        try:
            document = json.loads(text)
        except json.JSONDecodeError as error:
            raise self._fail(f'state file is corrupt: invalid JSON at line {error.lineno} '
                             f'column {error.colno} ({error.msg})') from None
        if not isinstance(document, dict):
            raise self._fail('state file is corrupt: expected a JSON object')
        if document.get('format') != STATE_FORMAT:
            raise self._fail(f'not a coordinator state file (format {document.get("format")!r}'
                             f', expected {STATE_FORMAT!r})', key='format')
        if document.get('format_version') != STATE_VERSION:
            raise self._fail(f'expected format_version {STATE_VERSION}, got '
                             f'{document.get("format_version")!r}', key='format_version')
        digest = document.get('scenario_digest')
        if digest != self.scenario_digest:
            raise self._fail(
                f'state file belongs to another scenario: scenario_digest {digest!r} '
                f'(scenario {document.get("scenario_name")!r}), but the delays file has '
                f'{self.scenario_digest!r} (scenario {self.scenario_name!r}); remove the file '
                'or set state_file to another path', key='scenario_digest')
        if document.get('robots') != self.robots:
            raise self._fail(f'state file robots {document.get("robots")!r} differ from the '
                             f'delays file robots {self.robots!r}', key='robots')
        next_sequence = document.get('next_sequence')
        if isinstance(next_sequence, bool) or not isinstance(next_sequence, int) \
                or next_sequence < 1:
            raise self._fail('expected a positive integer', key='next_sequence')
        entries = document.get('grants')
        if not isinstance(entries, dict):
            raise self._fail('expected a mapping robot -> grant', key='grants')
        grants: dict[str, Grant] = {}
        sequences: set[int] = set()
        for robot, entry in entries.items():
            grant = self._grant(robot, entry)
            if grant.sequence >= next_sequence or grant.sequence in sequences:
                raise self._fail(f'sequence {grant.sequence} is duplicated or not below '
                                 f'next_sequence {next_sequence}', key=f'grants.{robot}',
                                 robot=robot)
            sequences.add(grant.sequence)
            grants[robot] = grant
        return grants, next_sequence

    def _number(self, entry: Mapping[str, Any], name: str, robot: str,
                finite: bool = True) -> float:
        value = entry.get(name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value) \
                or (finite and not math.isfinite(value)):
            raise self._fail(f'expected a finite number, got {value!r}',
                             key=f'grants.{robot}.{name}', robot=robot)
        return float(value)

    def _grant(self, robot: str, entry: Any) -> Grant:
        key = f'grants.{robot}'
        if robot not in self.robots:
            raise self._fail('robot not in the delays file', key=key, robot=robot)
        if not isinstance(entry, dict) or entry.get('robot') != robot:
            raise self._fail('expected a grant object naming this robot', key=key, robot=robot)
        sequence = entry.get('sequence')
        if isinstance(sequence, bool) or not isinstance(sequence, int) or sequence < 1:
            raise self._fail('expected a positive integer', key=key + '.sequence', robot=robot)
        request_time = self._number(entry, 'request_time', robot)
        start_time = self._number(entry, 'start_time', robot)
        delay = self._number(entry, 'delay', robot)
        if start_time < request_time or delay != start_time - request_time:
            raise self._fail('expected start_time >= request_time and delay = start_time - '
                             'request_time', key=key, robot=robot)
        mode = entry.get('mode')
        if mode not in MODES:
            raise self._fail(f'expected one of {list(MODES)}, got {mode!r}',
                             key=key + '.mode', robot=robot)
        raw = entry.get('binding')
        binding = None
        if raw is not None:
            if not isinstance(raw, dict) or raw.get('robot') not in self.robots \
                    or raw.get('robot') == robot or raw.get('edge') != 'upper' \
                    or not isinstance(raw.get('window'), list) or len(raw['window']) != 2:
                raise self._fail('expected a binding {robot, edge: upper, window: [lo, hi], '
                                 'offset}', key=key + '.binding', robot=robot)
            window = raw['window']
            for value in window:
                if isinstance(value, bool) or not isinstance(value, (int, float)) \
                        or math.isnan(value):
                    raise self._fail('expected numbers in window', key=key + '.binding',
                                     robot=robot)
            binding = Binding(raw['robot'], (float(window[0]), float(window[1])),
                              self._number(raw, 'offset', robot), 'upper')
        return Grant(robot, sequence, request_time, start_time, delay, binding, mode)


class GrantBook:
    """
    Thread-safe book of the latest grant of each robot, optionally persisted.

    Parameters
    ----------
    robots
        robot names (the delays file's order).
    durations
        each robot's trajectory duration (departure to arrival), seconds.
    windows
        one ``windows_of`` function per mode (see
            :func:`skidsync_ros.core.scheduler.windows_for_mode`).
    mode
        the mode used for new grants.
    state
        the state file, or None for an in-memory book. An existing file is loaded;
            a missing one is created at once, so an unwritable path fails at start-up.

    Raises
    ------
    InputError
        bad mode, or the state file is unreadable, corrupt, for another
            scenario, or cannot be created.

    """

    def __init__(self, robots: Sequence[str], durations: Mapping[str, float],
                 windows: Mapping[str, WindowsOf], mode: str = 'exact',
                 state: Optional[StateFile] = None,
                 departure_tolerance: float = math.inf) -> None:
        """Build the book and load (or create) its state file."""
        self.robots = list(robots)
        #: A request later than ``start + departure_tolerance`` from a robot whose grant
        #: has not expired means that it missed its departure: it gets a new grant.
        self.departure_tolerance = float(departure_tolerance)
        missing = [r for r in self.robots if r not in durations]
        if missing:
            raise InputError(f'missing trajectory durations for {missing}')
        self.durations = {r: float(durations[r]) for r in self.robots}
        if set(windows) != set(MODES):
            raise InputError(f'expected windows for modes {list(MODES)}')
        self._windows = dict(windows)
        self._mode = self._check_mode(mode)
        self._horizon = {r: max(horizon(r, self.robots, self._windows[m]) for m in MODES)
                         for r in self.robots}
        self._lock = threading.Lock()
        self._grants: dict[str, Grant] = {}
        self._next_sequence = 1
        self.state = state
        if state is not None:
            loaded = state.load()
            if loaded is None:
                try:
                    state.save({}, 1)
                except StateWriteError as error:
                    raise InputError(str(error), key='state_file') from None
            else:
                self._grants, self._next_sequence = loaded

    @classmethod
    def from_delays(cls, data: DelaysData, mode: str = 'exact',
                    state_file: str | Path | None = None) -> 'GrantBook':
        """Build a book for a delays file; empty or None ``state_file``: no persistence."""
        state = None
        if state_file:
            state = StateFile(state_file, data.robots, data.scenario_digest,
                              data.scenario_name)
        durations = {r: data.trajectories[r].duration for r in data.robots}
        windows = {m: windows_for_mode(data, m) for m in MODES}
        # Files without a departure tolerance (0): a standing grant is never replaced.
        tolerance = data.departure_tolerance if data.departure_tolerance > 0 else math.inf
        return cls(data.robots, durations, windows, mode, state, tolerance)

    @staticmethod
    def _check_mode(mode: Any) -> str:
        if mode not in MODES:
            raise InputError(f"expected 'exact' or 'hull', got {mode!r}", key='windows_mode')
        return str(mode)

    @property
    def mode(self) -> str:
        """Window mode used for new grants (existing grants keep theirs)."""
        return self._mode

    @mode.setter
    def mode(self, value: str) -> None:
        checked = self._check_mode(value)
        with self._lock:
            self._mode = checked

    def windows_of(self, mode: Optional[str] = None) -> WindowsOf:
        """Return the ``windows_of`` function of ``mode`` (default: the current mode)."""
        return self._windows[mode or self._mode]

    def expiry_time(self, grant: Grant) -> float:
        """Return the time after which ``grant`` no longer counts (may be +inf)."""
        return grant.start_time + max(self.durations[grant.robot], self._horizon[grant.robot])

    def counts(self, grant: Grant, now: float) -> bool:
        """
        Whether ``grant`` can still constrain a request made at ``now`` or later.

        It stops counting when ``now > start + duration`` and ``now >= start + hi`` for
        every window of every pair it belongs to (see module docstring).
        """
        start = grant.start_time
        done = now > start + self.durations[grant.robot]
        past_windows = now >= start + self._horizon[grant.robot]
        return not (done and past_windows)

    def grant_of(self, robot: str) -> Optional[Grant]:
        """Return the latest grant of ``robot`` (counting or not), or None."""
        with self._lock:
            return self._grants.get(robot)

    def grants(self) -> dict[str, Grant]:
        """Return a snapshot of the latest grant of every robot that has one."""
        with self._lock:
            return dict(self._grants)

    def active(self, now: float, exclude: Optional[str] = None) -> dict[str, float]:
        """Return the start times of the grants that still count at ``now``."""
        with self._lock:
            return self._active(now, exclude)

    def _active(self, now: float, exclude: Optional[str]) -> dict[str, float]:
        return {r: g.start_time for r, g in self._grants.items()
                if r != exclude and self.counts(g, now)}

    def state_of(self, robot: str, now: float) -> str:
        """Return ``idle`` (no grant), ``waiting``, ``running`` or ``done`` at ``now``."""
        return self.phase(self.grant_of(robot), now)

    def phase(self, grant: Optional[Grant], now: float) -> str:
        """Return the state of a robot holding ``grant`` (None: ``idle``) at ``now``."""
        if grant is None:
            return 'idle'
        if now < grant.start_time:
            return 'waiting'
        if now < grant.start_time + self.durations[grant.robot]:
            return 'running'
        return 'done'

    def request(self, robot: str, now: float) -> RequestOutcome:
        """
        Grant ``robot`` the earliest admissible departure at or after ``now``.

        Returns the standing grant unchanged if it still counts (idempotency), unless the
        request comes later than ``start + departure_tolerance`` and before the robot could
        have arrived: the robot missed its departure (a departed tracker never asks), so
        its grant is replaced and stops constraining the others. Otherwise
        schedules against every grant that counts at ``now``, writes the book durably, and
        only then commits and returns the new grant.

        Raises
        ------
        InputError
            unknown robot or non-finite time.
        NoFeasibleStartError
            no admissible departure exists.
        SchedulerError
            internal LP/rule disagreement.
        StateWriteError
            the state file could not be written (nothing is granted).

        """
        if robot not in self.robots:
            raise InputError('robot not in the delays file', robot=robot)
        if not math.isfinite(now):
            raise InputError(f'expected a finite time, got {now}', robot=robot)
        with self._lock:
            current = self._grants.get(robot)
            missed = (current is not None
                      and now > current.start_time + self.departure_tolerance + 1e-9
                      and now < current.start_time + self.durations[robot])
            if current is not None and self.counts(current, now) and not missed:
                return RequestOutcome(current, False)
            active = self._active(now, robot)
            decision = earliest_start(now, active, robot, self._windows[self._mode])
            grant = Grant(robot, self._next_sequence, decision.request_time,
                          decision.start_time, decision.delay, decision.binding, self._mode)
            updated = dict(self._grants)
            updated[robot] = grant
            if self.state is not None:
                self.state.save(updated, self._next_sequence + 1)
            self._grants = updated
            self._next_sequence += 1
            return RequestOutcome(grant, True)
