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

Route mode (issue 13, docs/route-mode.md). A book built by :meth:`GrantBook.for_routes`
knows no windows in advance: a new grant is scheduled by a ``certify`` function given to
:meth:`GrantBook.request` (:class:`RouteCertifier` wraps
:func:`skidsync_ros.core.online.routes.certify_route`), called only when a new grant is
due, with the grants that still count. Each grant keeps its certified route
(:class:`GrantedRoute`: the quantised poses, digest and duration), and the state file
keeps it, so a restart rebuilds each grant's tube pieces from its poses
(:func:`~skidsync_ros.core.online.routes.route_grant`) and certifies nothing again. No
window is known in advance, so a route grant keeps counting after its robot has arrived:
the robot stays parked at its goal (the goal dwell of its tube pieces lasts for ever), and
every later route is certified against it there. It stops counting only when the robot's
next grant replaces it or it is released. After arrival, a request that names a route
other than the granted one (``route_digest``) is certified and replaces the grant (the new
route starts where the robot is parked, and its pre-departure dwell covers it there until
it departs); a request with the granted route gets the standing grant.

Release (:meth:`GrantBook.release`, both modes): a grant is dropped only while its robot
is not moving by :meth:`GrantBook.possibly_moving` (it has not departed, or it has
arrived); otherwise the release is refused, as a replacing request is.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
import json
import math
import os
from pathlib import Path
import threading
import time
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np

from skidsync_ros.core.io.delays import DelaysData
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.io.fileio import atomic_write_text
from skidsync_ros.core.io.schema import SchemaReader
from skidsync_ros.core.common.trajectory import TimedTrajectory
from skidsync_ros.core.online.routes import (certify_route, prepare_route, PreparedRoute,
                                             quantised_route, route_digest, route_grant,
                                             route_reference, RobotTube, RouteGrant)
from skidsync_ros.core.online.scheduler import (Binding, earliest_start, horizon, MODES,
                                                StartDecision, windows_for_mode, WindowsOf)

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


class NoRouteError(RefusedRequest):
    """Route mode: a new grant is due, but no route of the robot was received."""

    kind = 'no_route'


class BadRouteError(RefusedRequest):
    """Route mode: the robot's route cannot be certified (frame, poses or a corner)."""

    kind = 'bad_route'


class NoGrantError(RefusedRequest):
    """A release of a robot that holds no grant."""

    kind = 'no_grant'


@dataclass(frozen=True)
class GrantedRoute:
    """
    The route a grant was certified with (route mode).

    Attributes
    ----------
    poses
        the quantised (x, y) poses that were certified, metres (map frame).
    digest
        their digest (:func:`skidsync_ros.core.online.routes.route_digest`).
    duration
        the filleted, timed reference's duration (departure to arrival), seconds.

    """

    poses: tuple[tuple[float, float], ...]
    digest: str
    duration: float

    @property
    def pose_count(self) -> int:
        """Return the number of poses."""
        return len(self.poses)

    def to_json(self) -> dict[str, Any]:
        """Return a plain mapping for the state file."""
        return {'poses': [[x, y] for x, y in self.poses], 'digest': self.digest,
                'duration': self.duration}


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
    route: Optional[GrantedRoute] = None

    def to_json(self) -> dict[str, Any]:
        """Return a plain mapping for the state file (floats round-trip through JSON)."""
        binding = None
        if self.binding is not None:
            binding = {'robot': self.binding.robot, 'edge': self.binding.edge,
                       'window': [self.binding.window[0], self.binding.window[1]],
                       'offset': self.binding.offset}
        document = {'robot': self.robot, 'sequence': self.sequence,
                    'request_time': self.request_time, 'start_time': self.start_time,
                    'delay': self.delay, 'binding': binding, 'mode': self.mode}
        if self.route is not None:
            document['route'] = self.route.to_json()
        return document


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
    human-readable sentence. Times have 9 decimals (the resolution of ROS time). A route
    grant adds ``route_digest`` and ``route_poses`` (the certified route) after ``new``.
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
    if grant.route is not None:
        fields += [f'route_digest={grant.route.digest}',
                   f'route_poses={grant.route.pose_count}']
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
        route = None
        if 'route' in entry:
            route = self._route(robot, entry['route'])
        return Grant(robot, sequence, request_time, start_time, delay, binding, mode, route)

    def _route(self, robot: str, raw: Any) -> GrantedRoute:
        """Read a grant's certified route: quantised poses, their digest, the duration."""
        key = f'grants.{robot}.route'
        if not isinstance(raw, dict) or set(raw) != {'poses', 'digest', 'duration'}:
            raise self._fail('expected a route {poses, digest, duration}', key=key,
                             robot=robot)
        try:
            poses = quantised_route(robot, raw['poses'])
        except InputError as error:
            raise self._fail(error.detail, key=key + '.poses', robot=robot) from None
        if not np.array_equal(poses, np.asarray(raw['poses'], dtype=float)) \
                or route_digest(robot, poses) != raw['digest']:
            raise self._fail('expected quantised poses and their digest (the route as '
                             'certified)', key=key, robot=robot)
        duration = self._reader.number(raw['duration'], key + '.duration',
                                       expected='a finite duration', robot=robot)
        return GrantedRoute(tuple((float(x), float(y)) for x, y in poses), raw['digest'],
                            float(duration))


#: Route mode's scheduler of a new grant: ``certify(now, counting, mode)`` takes the
#: request time, the grants of the other robots that count at it and the window mode, and
#: returns the start decision and the certified route (or raises a refusal).
Certify = Callable[[float, Mapping[str, Grant], str], tuple[StartDecision, GrantedRoute]]


def _no_windows(first: str, second: str) -> list[tuple[float, float]]:
    """Windows of route mode's book: none known in advance (they come with each route)."""
    return []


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
    routes
        route mode (:meth:`for_routes`): every grant carries its certified route and its
            own duration, new grants come from the ``certify`` of :meth:`request`.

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
                 clock_guard: bool = False, routes: bool = False) -> None:
        """Build the book and load (or create) its state file."""
        self.robots = list(robots)
        self.routes = bool(routes)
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
                self._check_routes(state, grants)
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

    @classmethod
    def for_routes(cls, robots: Sequence[str], departure_tolerance: float, mode: str = 'exact',
                   state_file: str | Path | None = None, scenario_digest: str = '',
                   scenario_name: str = '', clock_guard: bool = False) -> 'GrantBook':
        """
        Build a route-mode book: no windows in advance, each grant with its own route.

        ``departure_tolerance`` is the tube file's (0: a standing grant is never replaced,
        as in :meth:`from_delays`); the state file is bound to ``robots`` and
        ``scenario_digest`` (the robot type's scenario).
        """
        state = None
        if state_file:
            state = StateFile(state_file, robots, scenario_digest, scenario_name)
        tolerance = float(departure_tolerance)
        return cls(robots, {r: 0.0 for r in robots}, {m: _no_windows for m in MODES}, mode,
                   state, tolerance if tolerance > 0 else math.inf, tolerance, clock_guard,
                   routes=True)

    def _check_routes(self, state: StateFile, grants: Mapping[str, Grant]) -> None:
        """Refuse a state file of the other mode (grants with routes, or without)."""
        for robot, grant in grants.items():
            if (grant.route is not None) != self.routes:
                expected = ('a route grant (route mode)' if self.routes
                            else 'a grant without a route (offline mode)')
                raise InputError(f'expected {expected}: the state file was written by a '
                                 'coordinator in the other mode', file=str(state.path),
                                 key=f'grants.{robot}', robot=robot)

    def duration_of(self, grant: Grant) -> float:
        """Return the grant's trajectory duration (its route's in route mode), seconds."""
        if grant.route is not None:
            return grant.route.duration
        return self.durations[grant.robot]

    def _horizon_of(self, grant: Grant) -> float:
        """Latest offset the grant's windows forbid; a route grant: +inf (module docstring)."""
        if grant.route is not None:
            return math.inf
        return self._horizon[grant.robot]

    def _check_reloaded(self, state: StateFile, grants: Mapping[str, Grant]) -> None:
        """
        Refuse reloaded grants that the coordinator could not have given.

        In sequence order, request times never decrease (the clock-jump guard), and each
        grant lies outside the exact windows of every earlier grant that still counted
        at its request (the hull contains the union, so this holds in both modes). Route
        mode knows no windows in advance: only the order of request times is checked, since
        checking the windows would certify the routes again.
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
        return grant.start_time + max(self.duration_of(grant), self._horizon_of(grant))

    def _counts_by_time(self, grant: Grant, now: float) -> bool:
        start = grant.start_time
        done = now > start + self.duration_of(grant)
        past_windows = now >= start + self._horizon_of(grant)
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
        return start <= now < start + self.motion_slack + self.duration_of(grant)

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
        if now < grant.start_time + self.duration_of(grant):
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
                steady: Optional[float] = None,
                certify: Optional[Certify] = None,
                route_digest: Optional[str] = None) -> RequestOutcome:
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
        refusal leaves the book as it was. In route mode the new grant is scheduled by
        ``certify`` (called only then, with the other robots' grants that count; without
        it: :class:`NoRouteError`); its refusals (:class:`BadRouteError`...) propagate.
        A route grant counts until it is replaced or released; once its robot has arrived
        (past its start and not :meth:`possibly_moving`), a request whose
        ``route_digest`` (of the robot's latest route) differs from the granted route's is
        certified and replaces it.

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
                new_route = (self.routes and current.route is not None
                             and route_digest is not None
                             and route_digest != current.route.digest)
                parked = (now >= current.start_time and not missed
                          and not self.possibly_moving(current, now))
                if not (new_route and parked) and not (late and missed) \
                        and self.counts(current, now):
                    return RequestOutcome(current, False)
            if held:
                raise DepartureHeldError(robot, f'{robot} is on the departure hold of the '
                                         'safety monitor; request again when it is lifted')
            route = None
            if self.routes:
                if certify is None:
                    raise NoRouteError(robot, f'{robot} sent no route: publish a '
                                       'nav_msgs/Path in frame map on its route topic')
                counting = {r: g for r, g in self._grants.items()
                            if r != robot and self.counts(g, now)}
                decision, route = certify(now, counting, self._mode)
            else:
                active = self._active(now, robot)
                decision = earliest_start(now, active, robot, self._windows[self._mode])
            grant = Grant(robot, self._next_sequence, decision.request_time,
                          decision.start_time, decision.delay, decision.binding, self._mode,
                          route)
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

    def release(self, robot: str, now: float, steady: Optional[float] = None) -> Grant:
        """
        Drop ``robot``'s grant at ``now`` if its robot is not moving; return the dropped grant.

        Released: a grant whose robot has not departed or has arrived, that is, not
        :meth:`possibly_moving` (before its start; a proven missed departure; ``arrived``
        reported; or, without an acknowledged departure still ``tracking``, after
        ``start + motion_slack + duration``). Refused, changing nothing: no grant
        (:class:`NoGrantError`), two trackers (:class:`DuplicateTrackerError`), a clock
        below the latest time seen (:class:`ClockJumpError`: the times could lie), a robot
        that may be moving (:class:`RobotMovingError`). The state file is written before
        the grant is dropped in memory.

        Raises
        ------
        InputError
            unknown robot or non-finite time.
        RefusedRequest
            one of the refusals above.
        StateWriteError
            the state file could not be written (the grant stands).

        """
        if robot not in self.robots:
            raise InputError('robot not in the robot list', robot=robot)
        SchemaReader().number(now, expected='a finite time', robot=robot)
        steady = time.monotonic() if steady is None else steady
        with self._lock:
            current = self._grants.get(robot)
            if current is None:
                raise NoGrantError(robot, f'{robot} holds no grant: nothing to release')
            if self._watch[robot].contested(steady):
                raise DuplicateTrackerError(robot, f'two trackers report in the namespace of '
                                            f'{robot}; its grant #{current.sequence} is not '
                                            'released')
            if self.clock_guard and now < self.latest_time:
                raise ClockJumpError(robot, f'the clock reads {now:.9f} s, below the latest '
                                     f'time seen {self.latest_time:.9f} s (a backward jump); '
                                     f'grant #{current.sequence} of {robot} is not released')
            if self.possibly_moving(current, now):
                raise RobotMovingError(
                    robot, f'{robot} may be moving on grant #{current.sequence} (start '
                    f'{current.start_time:.3f} s): it may have departed and has not '
                    'arrived; its grant is not released')
            self.latest_time = max(self.latest_time, now)
            updated = {r: g for r, g in self._grants.items() if r != robot}
            motion_after = {r: m for r, m in self._motion.items() if r != robot}
            if self.state is not None:
                self.state.save(updated, self._next_sequence, motion_after)
            self._grants = updated
            self._motion = motion_after
            return current


#: The frame every route and plan is in.
MAP_FRAME = 'map'


def check_route_frames(robot: str, frame: str, pose_frames: Sequence[str]) -> None:
    """
    Refuse a route that is not in the map frame, naming the robot and the pose.

    ``frame`` is the path's frame; ``pose_frames`` the frames of its poses (empty: the
    path's).

    Raises
    ------
    BadRouteError
        the path or one of its poses is in another frame.

    """
    if frame != MAP_FRAME:
        raise BadRouteError(robot, f'robot {robot!r}: route in frame {frame[:80]!r}, '
                            f'expected {MAP_FRAME!r}')
    for index, pose_frame in enumerate(pose_frames):
        if pose_frame not in ('', MAP_FRAME):
            raise BadRouteError(robot, f'robot {robot!r}, waypoint {index}: pose in frame '
                                f'{pose_frame[:80]!r}, expected {MAP_FRAME!r}')


class RouteCertifier:
    """
    Route mode's scheduler for a :class:`GrantBook` built by :meth:`GrantBook.for_routes`.

    It certifies a robot's route with :func:`skidsync_ros.core.online.routes.certify_route`
    against the grants that count, and keeps, per robot, the tube pieces and the timed
    reference of its latest certified route, so that a grant is never certified twice: a
    grant whose pieces are not kept (after a restart) is rebuilt from its poses with
    :func:`~skidsync_ros.core.online.routes.route_grant`, which computes no window.
    """

    def __init__(self, robot_tube: RobotTube | Mapping[str, RobotTube],
                 departure_tolerance: float) -> None:
        """
        Certify with the robot type(s) and windows widened by ``departure_tolerance``.

        ``robot_tube``: one type for every robot, or robot -> its type (a mixed fleet,
        :func:`skidsync_ros.core.online.plans.load_robot_types`); each route is certified
        with its robot's type and each pair at ``gamma_i + gamma_j``.
        """
        self.robot_tubes: Optional[dict[str, RobotTube]] = (
            dict(robot_tube) if isinstance(robot_tube, Mapping) else None)
        self.robot_tube: Optional[RobotTube] = (
            None if isinstance(robot_tube, Mapping) else robot_tube)
        self.departure_tolerance = float(departure_tolerance)
        self._kept: dict[str, tuple[RouteGrant, TimedTrajectory]] = {}
        #: Per robot, its latest route prepared on arrival (:meth:`prepare`).
        self._prepared: dict[str, PreparedRoute] = {}
        self._lock = threading.Lock()

    def prepare(self, robot: str, poses: Sequence[Sequence[float]] | np.ndarray) -> bool:
        """
        Prepare ``robot``'s new route before its request (its reference, levels, pieces).

        What a request would compute first and that no grant changes
        (:func:`~skidsync_ros.core.online.routes.prepare_route`); the request then computes
        only the windows. A route that cannot be prepared (a bad pose, a corner too sharp)
        is left to the request, which refuses it with the reason. Returns True when
        prepared.
        """
        try:
            route = prepare_route(robot, poses, self.tube_of(robot))
        except InputError:
            with self._lock:
                self._prepared.pop(robot, None)
            return False
        with self._lock:
            self._prepared[robot] = route
        return True

    def prepared_digest(self, robot: str) -> Optional[str]:
        """Return the digest of ``robot``'s route prepared on arrival, None if there is none."""
        with self._lock:
            route = self._prepared.get(robot)
        return None if route is None else route.route_digest

    def certify(self, robot: str, poses: Sequence[Sequence[float]] | np.ndarray) -> Certify:
        """Return the ``certify`` of :meth:`GrantBook.request` for ``robot``'s route."""
        def certify(now: float, counting: Mapping[str, Grant],
                    mode: str) -> tuple[StartDecision, GrantedRoute]:
            grants = [self.route_grant_of(grant) for grant in counting.values()]
            with self._lock:
                route = self._prepared.get(robot)
            try:
                certified = certify_route(robot, poses, self.tube_of(robot), now, grants,
                                          self.departure_tolerance, mode, route=route)
            except InputError as error:
                raise BadRouteError(robot, str(error)) from None
            with self._lock:
                self._kept[robot] = (certified.grant(), certified.trajectory)
            route = GrantedRoute(tuple((float(x), float(y)) for x, y in certified.poses),
                                 certified.route_digest, float(certified.trajectory.duration))
            return certified.decision, route
        return certify

    def tube_of(self, robot: str) -> RobotTube:
        """Return ``robot``'s type (the one type, or its entry of a mixed fleet)."""
        if self.robot_tube is not None:
            return self.robot_tube
        assert self.robot_tubes is not None
        if robot not in self.robot_tubes:
            raise InputError(f'no robot type for this robot (known: '
                             f'{", ".join(self.robot_tubes)})', key='robots', robot=robot)
        return self.robot_tubes[robot]

    def _kept_for(self, grant: Grant) -> tuple[RouteGrant, TimedTrajectory]:
        """Return the pieces and reference of ``grant``, rebuilt if not kept."""
        if grant.route is None:
            raise InputError('expected a route grant', robot=grant.robot)
        with self._lock:
            kept = self._kept.get(grant.robot)
        if kept is not None and kept[0].route_digest == grant.route.digest \
                and kept[0].start == grant.start_time:
            return kept
        robot_tube = self.tube_of(grant.robot)
        rebuilt = route_grant(grant.robot, grant.route.poses, robot_tube, grant.start_time)
        _, trajectory, _, _ = route_reference(grant.robot, grant.route.poses, robot_tube)
        if trajectory.duration != grant.route.duration:
            raise InputError(f'the route of grant #{grant.sequence} lasts '
                             f'{trajectory.duration!r} s with this robot type, the state '
                             f'file says {grant.route.duration!r} s: expected the robot type '
                             'it was certified with', key=f'grants.{grant.robot}.route',
                             robot=grant.robot)
        with self._lock:
            self._kept[grant.robot] = (rebuilt, trajectory)
        return rebuilt, trajectory

    def route_grant_of(self, grant: Grant) -> RouteGrant:
        """Return the :class:`RouteGrant` (tube pieces) of a route-mode grant."""
        return self._kept_for(grant)[0]

    def trajectory_of(self, grant: Grant) -> TimedTrajectory:
        """Return the filleted, timed reference of a route-mode grant (for its plan)."""
        return self._kept_for(grant)[1]
