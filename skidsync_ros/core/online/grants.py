"""
The coordinator's grant book: one departure grant per robot, expiry, durable state.

A grant is the answer of the online phase (eqs. 37-41, :mod:`skidsync_ros.core.online.scheduler`)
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

Moving robots (issue 11, docs/coordinator.md "Protocol rules"). A grant is never replaced
while its robot may be moving. The book hears the tracker's ``tracker_status``
(:class:`TrackerReport`, :meth:`GrantBook.report`) and keeps per grant the sticky flags
departed / arrived / missed (:class:`GrantMotion`). Without a report, a robot may move in
``[s, s + tol + d)`` (a tracker departs within the departure tolerance or never, and stops
at the end of its reference); a departure acknowledged with a last report ``tracking``
keeps the robot moving whatever the clock says, until ``arrived``. A grant of a robot that
may be moving keeps counting for the others. A request later than ``s + tol`` from a
robot that may be moving is refused (:class:`RobotMovingError`); the missed-departure
re-grant needs the missed report of the tracker that held the grant. The paper schedules
each robot once and says nothing of this; it is our addition.

Trackers, clock, hold. Two trackers reporting in one namespace make the robot contested
(:class:`DuplicateTrackerError`); a request at a time below the latest time seen is
refused (:class:`ClockJumpError`); a robot on the departure hold gets no new grant on any
path (:class:`DepartureHeldError`). Every refusal changes nothing.

Durability. With a state file every new grant is written with
:func:`skidsync_ros.core.io.fileio.atomic_write_text` (temporary file, fsync, rename, directory
fsync) BEFORE it is committed in memory and answered, so an acknowledged grant survives
``kill -9``. The file records its format and version, the delays file's
``scenario_digest`` and robot list; a file that is corrupt or belongs to another scenario
is refused with :class:`~skidsync_ros.core.common.errors.InputError`, never silently ignored.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
import json
import math
import os
from pathlib import Path
import threading
import time
from typing import Any, Mapping, Optional, Sequence

from skidsync_ros.core.io.delays import DelaysData
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.io.fileio import atomic_write_text
from skidsync_ros.core.io.schema import SchemaReader
from skidsync_ros.core.online.scheduler import (Binding, earliest_start, horizon, MODES,
                                                windows_for_mode, WindowsOf)

STATE_FORMAT = 'skidsync_ros coordinator state'
STATE_VERSION = 1

#: Robot states published on /schedule.
STATES: tuple[str, ...] = ('idle', 'waiting', 'running', 'done')


#: A tracker incarnation silent for this long (steady clock, s) may be replaced by another.
TRACKER_SILENCE = 2.0

#: Tracker states of ``tracker_status`` (core.online.control.STATES).
TRACKER_STATES: tuple[str, ...] = ('waiting', 'tracking', 'arrived', 'missed_departure',
                                   'stale_odom')


class StateWriteError(RuntimeError):
    """The state file could not be written; the grant was not given."""


class RefusedRequest(Exception):
    """A request refused by the protocol rules; nothing was changed."""

    kind = 'refused'

    def __init__(self, robot: str, reason: str) -> None:
        """Record the robot and the one-line reason."""
        self.robot = robot
        self.reason = reason
        super().__init__(reason)


class RobotMovingError(RefusedRequest):
    """The robot may be moving on its grant: the grant is not replaced."""

    kind = 'robot_moving'


class ClockJumpError(RefusedRequest):
    """The clock reads less than the latest time seen (a backward jump)."""

    kind = 'clock_jump'


class DuplicateTrackerError(RefusedRequest):
    """Two trackers report in the robot's namespace."""

    kind = 'duplicate_tracker'


class DepartureHeldError(RefusedRequest):
    """A new grant would be given, but the robot is on the monitor's departure hold."""

    kind = 'departure_held'


@dataclass(frozen=True)
class TrackerReport:
    """
    What the coordinator reads from one ``tracker_status`` (docs/coordinator.md).

    Attributes
    ----------
    incarnation
        the tracker node's random id ('' for a tracker that sends none).
    state
        one of :data:`TRACKER_STATES`.
    plan_start_ns
        the start of the plan the tracker holds, integer nanoseconds, or None.
    departed
        the tracker acknowledged its departure on that plan (``departed_at``
            non-empty, or state ``tracking``/``arrived``).

    """

    incarnation: str
    state: str
    plan_start_ns: Optional[int]
    departed: bool


def _stamp_ns(text: str, key: str) -> int:
    """Parse ``sec.nnnnnnnnn`` (or a plain decimal) into integer nanoseconds, exactly."""
    head, sep, tail = text.partition('.')
    if not head.isdigit() or (sep and (not tail.isdigit() or len(tail) > 9)):
        raise InputError(f'expected seconds as digits with up to 9 decimals, got {text!r}',
                         key=key)
    return int(head) * 1_000_000_000 + int((tail or '0').ljust(9, '0'))


def parse_tracker_status(values: Mapping[str, str]) -> TrackerReport:
    """
    Read a :class:`TrackerReport` from the key/value pairs of a ``tracker_status``.

    Raises
    ------
    InputError
        a missing or unknown state, or an unparsable ``plan_start``/``departed_at``.

    """
    state = values.get('state')
    if state not in TRACKER_STATES:
        raise InputError(f'expected a state in {list(TRACKER_STATES)}, got {state!r}',
                         key='state')
    plan = values.get('plan_start', '')
    plan_ns = _stamp_ns(plan, 'plan_start') if plan else None
    departed_at = values.get('departed_at', '')
    if departed_at:
        _stamp_ns(departed_at, 'departed_at')
    incarnation = values.get('incarnation', '')
    if len(incarnation) > 64 or not incarnation.isprintable():
        raise InputError('expected an id of at most 64 printable characters',
                         key='incarnation')
    departed = bool(departed_at) or state in ('tracking', 'arrived')
    return TrackerReport(incarnation, state, plan_ns, departed)


@dataclass
class GrantMotion:
    """
    What the robot's trackers said about one grant (sticky flags, docs/coordinator.md).

    ``incarnation`` is the tracker bound when the grant was given (or the first bound
    after it): only its ``missed_departure`` proves that the robot never departed.
    ``tracking`` says whether the last report on the grant was ``tracking``.
    """

    sequence: int
    incarnation: Optional[str] = None
    departed: bool = False
    arrived: bool = False
    missed: bool = False
    tracking: bool = False


@dataclass
class _TrackerWatch:
    """The bound tracker incarnation of one robot and when trackers were last heard."""

    bound: Optional[str] = None
    bound_heard: float = -math.inf
    other_heard: float = -math.inf
    publishers: int = 0

    def contested(self, steady: float) -> bool:
        return self.publishers > 1 or steady - self.other_heard < TRACKER_SILENCE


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
        #: The trackers' flags read by the last :meth:`load`.
        self.motion: dict[str, GrantMotion] = {}
        self._reader = SchemaReader(str(self.path))

    def check_path(self) -> None:
        """
        Check that the state file can be kept at its path, before anything is read.

        The directory must exist and be writable (it is never created); a symbolic link is
        refused, because the atomic rename would replace the link by a plain file and leave
        its target stale.

        Raises
        ------
        InputError
            the path is a symbolic link or a directory, or its directory is missing or
                not writable.

        """
        directory = self.path.parent if str(self.path.parent) else Path('.')
        if self.path.is_symlink():
            raise self._fail('state file is a symbolic link; give the path of a regular file '
                             '(links are refused: the atomic rename would replace the link)')
        if not directory.is_dir():
            raise self._fail(f'directory {directory} does not exist (it is not created)')
        if not os.access(directory, os.W_OK | os.X_OK):
            raise self._fail(f'directory {directory} is not writable')
        if self.path.exists() and not self.path.is_file():
            raise self._fail('state file is a directory' if self.path.is_dir()
                             else 'state file is not a regular file')

    def render(self, grants: Mapping[str, Grant], next_sequence: int,
               motion: Optional[Mapping[str, GrantMotion]] = None) -> str:
        """Text of the state file for the given grants (and their trackers' flags)."""
        document: dict[str, Any] = {
            'format': STATE_FORMAT,
            'format_version': STATE_VERSION,
            'scenario_name': self.scenario_name,
            'scenario_digest': self.scenario_digest,
            'robots': self.robots,
            'next_sequence': next_sequence,
            'grants': {robot: grants[robot].to_json() for robot in self.robots
                       if robot in grants},
        }
        kept = {robot: asdict(m) for robot, m in (motion or {}).items()
                if robot in grants and grants[robot].sequence == m.sequence}
        if kept:
            document['motion'] = kept
        return json.dumps(document, indent=1) + '\n'

    def save(self, grants: Mapping[str, Grant], next_sequence: int,
             motion: Optional[Mapping[str, GrantMotion]] = None) -> None:
        """
        Write the book durably (atomic rename, fsyncs).

        Raises
        ------
        StateWriteError
            the file or its directory cannot be written.

        """
        directory = self.path.parent if str(self.path.parent) else Path('.')
        if not directory.is_dir():
            raise StateWriteError(f'cannot write state file {self.path}: directory '
                                  f'{directory} no longer exists (it is not created)')
        if self.path.is_symlink():
            raise StateWriteError(f'cannot write state file {self.path}: it became a '
                                  'symbolic link (refused)')
        try:
            atomic_write_text(self.path, self.render(grants, next_sequence, motion))
        except OSError as error:
            raise StateWriteError(f'cannot write state file {self.path}: '
                                  f'{error.strerror or error}') from None

    def _fail(self, message: str, key: Optional[str] = None,
              robot: Optional[str] = None) -> InputError:
        return self._reader.fail(key or '', message, robot)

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
        next_sequence = self._reader.integer(document.get('next_sequence'), 'next_sequence',
                                             minimum=1)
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
        self.motion = self._motion(document.get('motion', {}), grants)
        return grants, next_sequence

    def _motion(self, raw: Any, grants: Mapping[str, Grant]) -> dict[str, GrantMotion]:
        """Read the optional ``motion`` mapping (the trackers' flags of each grant)."""
        if not isinstance(raw, dict):
            raise self._fail('expected a mapping robot -> flags', key='motion')
        motion = {}
        for robot, entry in raw.items():
            key = f'motion.{robot}'
            grant = grants.get(robot)
            flags = ('departed', 'arrived', 'missed', 'tracking')
            if (grant is None or not isinstance(entry, dict)
                    or entry.get('sequence') != grant.sequence
                    or not all(isinstance(entry.get(f), bool) for f in flags)
                    or not (entry.get('incarnation') is None
                            or isinstance(entry.get('incarnation'), str))
                    or set(entry) - set(flags) - {'sequence', 'incarnation'}):
                raise self._fail('expected {sequence of the grant, incarnation, departed, '
                                 'arrived, missed, tracking}', key=key, robot=str(robot))
            motion[robot] = GrantMotion(**entry)
        return motion

    def _number(self, entry: Mapping[str, Any], name: str, robot: str) -> float:
        return self._reader.number(entry.get(name), f'grants.{robot}.{name}',
                                   expected='a finite number', robot=robot)

    def _grant(self, robot: str, entry: Any) -> Grant:
        key = f'grants.{robot}'
        if robot not in self.robots:
            raise self._fail('robot not in the delays file', key=key, robot=robot)
        if not isinstance(entry, dict) or entry.get('robot') != robot:
            raise self._fail('expected a grant object naming this robot', key=key, robot=robot)
        sequence = self._reader.integer(entry.get('sequence'), key + '.sequence', minimum=1,
                                        robot=robot)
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
            window = self._reader.numbers(raw['window'], key + '.binding.window',
                                          finite=False, robot=robot)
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
            :func:`skidsync_ros.core.online.scheduler.windows_for_mode`).
    mode
        the mode used for new grants.
    state
        the state file, or None for an in-memory book. An existing file is loaded;
            a missing one is created at once, so an unwritable path fails at start-up.
    departure_tolerance
        a request later than ``start + departure_tolerance`` may replace the grant
            only after a proven missed departure (+inf: never).
    motion_slack
        how long after its start a tracker may depart (the delays file's departure
            tolerance, finite): without reports the robot may move in
            ``[start, start + motion_slack + duration)``.

    Raises
    ------
    InputError
        bad mode, or the state file is unreadable, corrupt, for another
            scenario, violates the windows, or cannot be created.

    """

    def __init__(self, robots: Sequence[str], durations: Mapping[str, float],
                 windows: Mapping[str, WindowsOf], mode: str = 'exact',
                 state: Optional[StateFile] = None,
                 departure_tolerance: float = math.inf, motion_slack: float = 0.0,
                 clock_guard: bool = False) -> None:
        """Build the book and load (or create) its state file."""
        self.robots = list(robots)
        self.departure_tolerance = float(departure_tolerance)
        self.motion_slack = SchemaReader().number(motion_slack, nonnegative=True,
                                                  expected='a finite motion slack >= 0')
        #: Refuse requests below the latest time seen (the node's clock; off for the
        #: offline predictions, which replay requests in any order).
        self.clock_guard = bool(clock_guard)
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
        self._motion: dict[str, GrantMotion] = {}
        self._watch = {r: _TrackerWatch() for r in self.robots}
        self._next_sequence = 1
        #: The latest time seen by a request (clock-jump guard).
        self.latest_time = -math.inf
        self.state = state
        if state is not None:
            state.check_path()
            loaded = state.load()
            if loaded is None:
                try:
                    state.save({}, 1)
                except StateWriteError as error:
                    raise InputError(str(error), key='state_file') from None
            else:
                grants, next_sequence = loaded
                self._check_reloaded(state, grants)
                self._grants, self._next_sequence = grants, next_sequence
                self._motion = dict(state.motion)
                self.latest_time = max((g.request_time for g in grants.values()),
                                       default=-math.inf)

    @classmethod
    def from_delays(cls, data: DelaysData, mode: str = 'exact',
                    state_file: str | Path | None = None,
                    clock_guard: bool = False) -> 'GrantBook':
        """Build a book for a delays file; empty or None ``state_file``: no persistence."""
        state = None
        if state_file:
            state = StateFile(state_file, data.robots, data.scenario_digest,
                              data.scenario_name)
        durations = {r: data.trajectories[r].duration for r in data.robots}
        windows = {m: windows_for_mode(data, m) for m in MODES}
        # Files without a departure tolerance (0): a standing grant is never replaced.
        tolerance = data.departure_tolerance if data.departure_tolerance > 0 else math.inf
        return cls(data.robots, durations, windows, mode, state, tolerance,
                   float(data.departure_tolerance), clock_guard)

    def _check_reloaded(self, state: StateFile, grants: Mapping[str, Grant]) -> None:
        """
        Refuse reloaded grants that the coordinator could not have given.

        In sequence order, request times never decrease (the clock-jump guard), and each
        grant lies outside the exact windows of every earlier grant that still counted
        at its request (the hull contains the union, so this holds in both modes).
        """
        ordered = sorted(grants.values(), key=lambda g: g.sequence)
        exact = self._windows['exact']
        for index, grant in enumerate(ordered):
            for earlier in ordered[:index]:
                pair = f'grants {earlier.robot} (#{earlier.sequence}) and {grant.robot} ' \
                       f'(#{grant.sequence})'
                if grant.request_time < earlier.request_time:
                    raise InputError(f'{pair}: the later grant was requested first '
                                     f'({grant.request_time:.9f} s < '
                                     f'{earlier.request_time:.9f} s)', file=str(state.path),
                                     key='grants', robot=grant.robot)
                if not self._counts_by_time(earlier, grant.request_time):
                    continue
                offset = grant.start_time - earlier.start_time
                for lo, hi in exact(earlier.robot, grant.robot):
                    if earlier.start_time + lo < grant.start_time < earlier.start_time + hi:
                        raise InputError(
                            f'{pair}: offset start_{grant.robot} - start_{earlier.robot} = '
                            f'{offset:.3f} s lies inside the forbidden window ({lo:.3f}, '
                            f'{hi:.3f})', file=str(state.path), key='grants',
                            robot=grant.robot)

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
        """Return the time after which ``grant`` no longer counts by time (may be +inf)."""
        return grant.start_time + max(self.durations[grant.robot], self._horizon[grant.robot])

    def _counts_by_time(self, grant: Grant, now: float) -> bool:
        start = grant.start_time
        done = now > start + self.durations[grant.robot]
        past_windows = now >= start + self._horizon[grant.robot]
        return not (done and past_windows)

    def counts(self, grant: Grant, now: float) -> bool:
        """
        Whether ``grant`` can still constrain a request made at ``now`` or later.

        By time, it stops counting when ``now > start + duration`` and ``now >= start +
        hi`` for every window of every pair it belongs to (see module docstring); it
        keeps counting while its robot may be moving (:meth:`possibly_moving`).
        """
        return self._counts_by_time(grant, now) or self.possibly_moving(grant, now)

    def motion_of(self, grant: Grant) -> GrantMotion:
        """Return the trackers' flags of ``grant`` (fresh flags if none were reported)."""
        with self._lock:
            return self._motion_of(grant)

    def _motion_of(self, grant: Grant) -> GrantMotion:
        motion = self._motion.get(grant.robot)
        if motion is None or motion.sequence != grant.sequence:
            return GrantMotion(grant.sequence)
        return motion

    def possibly_moving(self, grant: Grant, now: float) -> bool:
        """
        Whether the robot may be moving on ``grant`` at ``now`` (docs/coordinator.md).

        Not moving: the tracker reported ``arrived``; or it reported a missed departure
        and no departure; or, unless the departure was acknowledged with a last report
        ``tracking``, ``now`` lies outside ``[start, start + motion_slack + duration)``.
        """
        motion = self._motion_of(grant)
        if motion.arrived or (motion.missed and not motion.departed):
            return False
        if motion.departed and motion.tracking:
            return True
        start = grant.start_time
        return start <= now < start + self.motion_slack + self.durations[grant.robot]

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

    # --- trackers ---------------------------------------------------------------------

    def set_publishers(self, robot: str, count: int) -> None:
        """Record how many ``tracker_status`` publishers the robot's namespace has."""
        with self._lock:
            self._watch[robot].publishers = int(count)

    def contested(self, robot: str, steady: Optional[float] = None) -> bool:
        """Whether two trackers report for ``robot`` (docs/coordinator.md)."""
        steady = time.monotonic() if steady is None else steady
        with self._lock:
            return self._watch[robot].contested(steady)

    def bound_tracker(self, robot: str) -> Optional[str]:
        """Return the incarnation of the robot's bound tracker, or None."""
        with self._lock:
            return self._watch[robot].bound

    def report(self, robot: str, report: TrackerReport, now: float,
               steady: Optional[float] = None) -> str:
        """
        Take one ``tracker_status`` of ``robot`` heard at ``now`` (node clock).

        Returns what it did: ``'bound'`` (first tracker, alone on the topic),
        ``'rebound'`` (a restart: the bound tracker was silent for
        :data:`TRACKER_SILENCE` and one publisher is left), ``'duplicate'`` (another
        incarnation while the bound one lives, or several publishers: ignored),
        ``'accepted'``, ``'changed'`` (a flag of the grant changed and was stored).
        Flags are set only on the robot's current grant, when the report names its
        start, and only while the grant counts. ``arrived`` and ``missed`` are taken only
        from the tracker that held the grant, and only while the robot is not contested.

        Raises
        ------
        InputError
            unknown robot.
        StateWriteError
            a changed flag could not be stored (it is kept in memory).

        """
        if robot not in self._watch:
            raise InputError('robot not in the delays file', robot=robot)
        steady = time.monotonic() if steady is None else steady
        with self._lock:
            watch = self._watch[robot]
            outcome = 'accepted'
            if report.incarnation != watch.bound:
                alone = watch.publishers <= 1
                if watch.bound is None and alone:
                    outcome = 'bound'
                elif alone and steady - watch.bound_heard >= TRACKER_SILENCE:
                    outcome = 'rebound'
                else:
                    watch.other_heard = steady
                    return 'duplicate'
                watch.bound, watch.other_heard = report.incarnation, -math.inf
            watch.bound_heard = steady
            # While two trackers are about, only what makes the robot "more moving" is
            # taken (the bound one might be the intruder).
            contested = watch.contested(steady)
            grant = self._grants.get(robot)
            if grant is None:
                return outcome
            motion = self._motion_of(grant)
            before = asdict(motion)
            if motion.incarnation is None:
                motion.incarnation = report.incarnation
            effective = max(now, self.latest_time)
            if (report.plan_start_ns == int(round(grant.start_time * 1e9))
                    and self.counts(grant, effective)):
                held_it = report.incarnation == motion.incarnation and not contested
                if report.departed:
                    motion.departed = True
                if report.state == 'arrived' and held_it:
                    motion.arrived = True
                if (report.state == 'missed_departure' and not report.departed
                        and not motion.departed and held_it):
                    motion.missed = True
                if report.state == 'tracking' or not contested:
                    motion.tracking = report.state == 'tracking'
            if asdict(motion) == before:
                return outcome
            self._motion[robot] = motion
            if self.state is not None:
                self.state.save(self._grants, self._next_sequence, self._motion)
            return 'changed'

    # --- requests ---------------------------------------------------------------------

    def observe_time(self, now: float) -> bool:
        """Record a clock reading; False if it is below the latest time seen."""
        with self._lock:
            if self.clock_guard and now < self.latest_time:
                return False
            self.latest_time = now
            return True

    def request(self, robot: str, now: float, held: bool = False,
                steady: Optional[float] = None) -> RequestOutcome:
        """
        Grant ``robot`` the earliest admissible departure at or after ``now``.

        The rules of docs/coordinator.md, in order: a contested robot is refused
        (:class:`DuplicateTrackerError`); a time below the latest seen is refused
        (:class:`ClockJumpError`). A standing grant is returned unchanged up to
        ``start + departure_tolerance``. Later, it is replaced only after a missed
        departure proven by the tracker that held it; while the robot may be moving the
        request is refused (:class:`RobotMovingError`); otherwise, while it still counts,
        it is returned unchanged. A new grant is refused to a ``held`` robot
        (:class:`DepartureHeldError`); otherwise it is scheduled against every grant that
        counts at ``now``, written durably, and only then committed and returned. Every
        refusal leaves the book as it was.

        Raises
        ------
        InputError
            unknown robot or non-finite time.
        RefusedRequest
            one of the refusals above.
        NoFeasibleStartError
            no admissible departure exists.
        SchedulerError
            internal LP/rule disagreement.
        StateWriteError
            the state file could not be written (nothing is granted).

        """
        if robot not in self.robots:
            raise InputError('robot not in the delays file', robot=robot)
        SchemaReader().number(now, expected='a finite time', robot=robot)
        steady = time.monotonic() if steady is None else steady
        with self._lock:
            if self._watch[robot].contested(steady):
                raise DuplicateTrackerError(robot, f'two trackers report in the namespace of '
                                            f'{robot}; stop the second one')
            if self.clock_guard and now < self.latest_time:
                raise ClockJumpError(robot, f'the clock reads {now:.9f} s, below the latest '
                                     f'time seen {self.latest_time:.9f} s (a backward jump); '
                                     'request again when the clock has passed it')
            self.latest_time = max(self.latest_time, now)
            current = self._grants.get(robot)
            if current is not None:
                late = now > current.start_time + self.departure_tolerance + 1e-9
                motion = self._motion_of(current)
                missed = motion.missed and not motion.departed
                if late and not missed and self.possibly_moving(current, now):
                    raise RobotMovingError(
                        robot, f'{robot} may be moving on grant #{current.sequence} (start '
                        f'{current.start_time:.3f} s); its grant is not replaced')
                if not (late and missed) and self.counts(current, now):
                    return RequestOutcome(current, False)
            if held:
                raise DepartureHeldError(robot, f'{robot} is on the departure hold of the '
                                         'safety monitor; request again when it is lifted')
            active = self._active(now, robot)
            decision = earliest_start(now, active, robot, self._windows[self._mode])
            grant = Grant(robot, self._next_sequence, decision.request_time,
                          decision.start_time, decision.delay, decision.binding, self._mode)
            updated = dict(self._grants)
            updated[robot] = grant
            motion_after = dict(self._motion)
            motion_after[robot] = GrantMotion(grant.sequence, self._watch[robot].bound)
            if self.state is not None:
                self.state.save(updated, self._next_sequence + 1, motion_after)
            self._grants = updated
            self._motion = motion_after
            self._next_sequence += 1
            return RequestOutcome(grant, True)
