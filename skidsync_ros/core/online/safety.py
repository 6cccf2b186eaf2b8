"""
The monitor's safety decisions: faults, the robots to stop and the departure hold.

Pure (no rclpy). The monitor node (:mod:`skidsync_ros.nodes.monitor`) feeds a
:class:`SafetySupervisor` with what it hears and publishes its :class:`SafetyDecision`;
``docs/safety.md`` is the user documentation.

The guarantee of the paper (eqs. 33-36) holds only while every robot stays in its tube
and departs at its granted time: the windows keep the *tubes* 2 gamma apart. The faults
below are the observable ways in which that premise breaks:

========================  =============================================================
reason                    when
========================  =============================================================
``distance``              a pair's centre distance is below the safety distance 2 gamma
``tube_violation``        a departed robot's tube level ``xi' P xi / c(tau)`` is above 1
                          (or the configured ``tube_level_limit``)
``progress_lag``          a departed robot lags its timed reference by more than the
                          along-track extent of the tube, ``sqrt(c(tau) Q_xy[0, 0])``
                          plus the margin
``stale_odom``            its tracker reports ``stale_odom`` (no odometry)
``tracker_fault``         its tracker reports level ERROR or STALE, an unknown state, or
                          a departed state without finite values
``tracker_silent``        no ``tracker_status`` for ``input_timeout`` after the first one
``pose_stale``            no ``pose`` for ``input_timeout`` after the first one
========================  =============================================================

"Departed" means the tracker state ``tracking`` or ``arrived`` (after arrival the
reference is the goal, where the post-arrival dwell of the windows holds). Before
departure (``waiting``, ``missed_departure``) the tracker commands zero and its tube level
is not checked: the history part of xi then holds the pre-departure commands.

Which robots are *stopped*: for ``distance`` the pair; for every other fault the faulty
robot and every robot it could meet. Two robots *could meet* when their pair has a
forbidden window in the delays file (``DelaysData.pair_windows``): the windows cover every
start offset, including the dwells before departure and after arrival, so a pair without
a window never comes within 2 gamma while both robots are in their tubes. With
``scope='component'`` the relation is closed transitively (a stopped robot is itself off
its schedule, so the robots that could meet *it* are stopped too).

Which robots are *held* (must not depart): the faulty robots and every robot that could
meet one of them (with the same scope), for every fault including ``distance``.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Callable, Iterable, Mapping, Optional, Sequence

from skidsync_ros.core.io.delays import DelaysData
from skidsync_ros.core.common.errors import InputError

DISTANCE = 'distance'
TUBE_VIOLATION = 'tube_violation'
PROGRESS_LAG = 'progress_lag'
STALE_ODOM = 'stale_odom'
TRACKER_FAULT = 'tracker_fault'
TRACKER_SILENT = 'tracker_silent'
POSE_STALE = 'pose_stale'
#: Every reason, in the order in which alarms list them.
REASONS = (DISTANCE, TUBE_VIOLATION, PROGRESS_LAG, STALE_ODOM, TRACKER_FAULT,
           TRACKER_SILENT, POSE_STALE)

#: Tracker states (``core.online.control``) in which the robot has departed.
DEPARTED_STATES = ('tracking', 'arrived')
#: Every state a tracker may report.
TRACKER_STATES = ('waiting', 'tracking', 'arrived', 'missed_departure', 'stale_odom')

NEIGHBOURS = 'neighbors'
COMPONENT = 'component'
SCOPES = (NEIGHBOURS, COMPONENT)

#: diagnostic_msgs/DiagnosticStatus levels.
OK_LEVEL, WARN_LEVEL, ERROR_LEVEL, STALE_LEVEL = 0, 1, 2, 3


def meeting_graph(data: DelaysData) -> dict[str, tuple[str, ...]]:
    """
    For every robot, the robots it could meet (a forbidden window of the pair).

    The relation is symmetric (the windows of a pair are antisymmetric); every robot of
    the delays file is a key, and each tuple follows the delays file's robot order.
    """
    graph: dict[str, tuple[str, ...]] = {}
    for robot in data.robots:
        graph[robot] = tuple(
            other for other in data.robots if other != robot
            and any(hi > lo for lo, hi in data.pair_windows(robot, other)))
    return graph


def could_meet(graph: Mapping[str, Sequence[str]], robots: Iterable[str],
               scope: str = NEIGHBOURS) -> set[str]:
    """
    Return the robots that could meet one of ``robots`` (the robots themselves excluded).

    ``scope='neighbors'``: the direct neighbours in ``graph``; ``scope='component'``: every
    robot connected to one of them through a chain of pairs with windows.

    Raises
    ------
    InputError
        an unknown scope or robot.

    """
    if scope not in SCOPES:
        raise InputError(f'expected one of {", ".join(SCOPES)}, got {scope!r}',
                         key='stop_scope')
    start = set(robots)
    for robot in start:
        if robot not in graph:
            raise InputError('not a robot of the delays file', robot=robot)
    found: set[str] = set()
    frontier = list(start)
    while frontier:
        robot = frontier.pop()
        for other in graph[robot]:
            if other not in found and other not in start:
                found.add(other)
                if scope == COMPONENT:
                    frontier.append(other)
    return found


def along_track_extent(data: DelaysData, robot: str, tau: float) -> float:
    """
    Largest progress lag the tube allows at tau: ``sqrt(c(tau) Q_xy[0, 0]) + margin``, m.

    ``Q_xy = E P^-1 E'`` is the tube's xy shadow in the reference frame (x along the
    track), ``c(tau)`` the guaranteed level of ``xi' P xi`` and the margin the
    inter-sample and noise margin of the delays file.
    """
    tube = data.tube_of(robot)                  # its own type's tube in a mixed fleet
    return (math.sqrt(data.level_at(robot, tau) * float(tube.xy_shape[0, 0]))
            + float(tube.margin))


@dataclass(frozen=True)
class TrackerReport:
    """
    One ``/<robot>/tracker_status`` message, parsed.

    Attributes
    ----------
    state
        the ``state`` value ('' when missing).
    level
        the DiagnosticStatus level (0 OK, 1 WARN, 2 ERROR, 3 STALE).
    tube_level
        ``xi' P xi / c(tau)``; NaN when missing or not a number.
    progress_lag
        ``-ex``, m; NaN when missing or not a number.
    tau
        time since the granted start, s; NaN when missing or not a number.

    """

    state: str
    level: int
    tube_level: float
    progress_lag: float
    tau: float

    @property
    def departed(self) -> bool:
        """Return True in the states tracking and arrived."""
        return self.state in DEPARTED_STATES


def _number(text: Optional[str]) -> float:
    if text is None:
        return math.nan
    try:
        return float(text)
    except ValueError:
        return math.nan


def parse_tracker_status(level: int, values: Mapping[str, str]) -> TrackerReport:
    """Parse the level and the key/value pairs of a tracker status (design.md contract)."""
    return TrackerReport(state=str(values.get('state', '')), level=int(level),
                         tube_level=_number(values.get('tube_level')),
                         progress_lag=_number(values.get('progress_lag')),
                         tau=_number(values.get('tau')))


@dataclass(frozen=True)
class Fault:
    """
    One reason to stop.

    Attributes
    ----------
    reason
        one of :data:`REASONS`.
    subject
        the robot, or the pair label ``robotA-robotB`` for ``distance``.
    robots
        the faulty robots (the pair for ``distance``).
    value
        the measured quantity: distance (m), tube level, progress lag (m), or the
            silence (s); NaN when there is none (``stale_odom``, ``tracker_fault``).
    limit
        the bound it broke (the pair's safety distance, 1, the along-track extent, the
            timeout).

    """

    reason: str
    subject: str
    robots: tuple[str, ...]
    value: float = math.nan
    limit: float = math.nan

    def describe(self) -> str:
        """One line: reason, subject and the numbers."""
        if self.reason == DISTANCE:
            detail = f'{self.value:.4f} m < {self.limit:.4f} m'
        elif self.reason == TUBE_VIOLATION:
            detail = f'level {self.value:.4g} > {self.limit:g}'
        elif self.reason == PROGRESS_LAG:
            detail = f'lag {self.value:.4f} m > {self.limit:.4f} m'
        elif self.reason in (TRACKER_SILENT, POSE_STALE):
            detail = f'silent for more than {self.limit:g} s'
        else:
            detail = ''
        return f'{self.reason} {self.subject}' + (f' ({detail})' if detail else '')


def distance_faults(pairs: Sequence[tuple[str, str]], distances: Sequence[float],
                    safety_distance: float | Callable[[str, str], float]) -> list[Fault]:
    """
    One ``distance`` fault per pair strictly closer than its safety distance.

    ``safety_distance`` is one number for every pair (2 gamma) or a function of the pair
    (``DelaysData.pair_safety_distance``: ``gamma_i + gamma_j`` in a mixed fleet); the
    fault's bound is the pair's.

    ``pairs`` are (robotA, robotB) in the order of
    :func:`skidsync_ros.core.online.monitoring.pair_labels`; a fault's subject is the label
    ``robotA-robotB`` and its robots are the two names.

    Raises
    ------
    InputError
        pairs and distances of different lengths.

    """
    if len(pairs) != len(distances):
        raise InputError(f'expected one distance per pair, got {len(distances)} for '
                         f'{len(pairs)} pairs')

    def limit(first: str, second: str) -> float:
        if callable(safety_distance):
            return float(safety_distance(first, second))
        return float(safety_distance)

    faults = []
    for (first, second), distance in zip(pairs, distances):
        bound = limit(first, second)
        if float(distance) < bound:
            faults.append(Fault(DISTANCE, f'{first}-{second}', (first, second),
                                float(distance), bound))
    return faults


def tracker_faults(data: DelaysData, robot: str, report: TrackerReport,
                   tube_level: float = math.nan, level_limit: float = 1.0) -> list[Fault]:
    """
    Return the faults one tracker status shows (see the module docstring).

    ``tube_level`` is the latest tube level heard for the robot (``/<robot>/tube_level``
    or a status, whichever came last); when it is not finite the status's own value is
    checked. A level above ``level_limit`` (1: the guarantee itself) is a
    ``tube_violation``.
    """
    faults: list[Fault] = []
    if report.state == STALE_ODOM:
        faults.append(Fault(STALE_ODOM, robot, (robot,)))
    invalid = report.state not in TRACKER_STATES or report.level >= ERROR_LEVEL
    if report.departed:
        level = tube_level if math.isfinite(tube_level) else report.tube_level
        if not (math.isfinite(level) and math.isfinite(report.progress_lag)
                and math.isfinite(report.tau)):
            invalid = True
        if math.isfinite(level) and level > level_limit:
            faults.append(Fault(TUBE_VIOLATION, robot, (robot,), level, level_limit))
        if math.isfinite(report.progress_lag) and math.isfinite(report.tau):
            extent = along_track_extent(data, robot, report.tau)
            if report.progress_lag > extent:
                faults.append(Fault(PROGRESS_LAG, robot, (robot,), report.progress_lag,
                                    extent))
    if invalid:
        faults.append(Fault(TRACKER_FAULT, robot, (robot,)))
    return faults


@dataclass(frozen=True)
class SafetyDecision:
    """
    What the monitor does about the current faults.

    Attributes
    ----------
    faults
        every current fault, sorted by reason (order of :data:`REASONS`), then
            subject.
    stop
        robots that get zero commands (delays-file order).
    hold
        robots that must not depart (delays-file order).

    """

    faults: tuple[Fault, ...] = ()
    stop: tuple[str, ...] = ()
    hold: tuple[str, ...] = ()

    @property
    def alarm(self) -> bool:
        """Return True while there is a fault."""
        return bool(self.faults)

    @property
    def reasons(self) -> tuple[str, ...]:
        """Return the distinct reasons, in the order of :data:`REASONS`."""
        present = {fault.reason for fault in self.faults}
        return tuple(reason for reason in REASONS if reason in present)

    @property
    def faulty(self) -> tuple[str, ...]:
        """Return the faulty robots, in order of first appearance in :attr:`faults`."""
        seen: dict[str, None] = {}
        for fault in self.faults:
            for robot in fault.robots:
                seen.setdefault(robot, None)
        return tuple(seen)

    @property
    def key(self) -> tuple[object, ...]:
        """Return what identifies the decision, without the measured values (change detection)."""
        return (tuple((f.reason, f.subject) for f in self.faults), self.stop, self.hold)


def decide(robots: Sequence[str], graph: Mapping[str, Sequence[str]],
           faults: Iterable[Fault], scope: str = NEIGHBOURS) -> SafetyDecision:
    """
    Turn faults into the stop and hold sets (see the module docstring).

    Raises
    ------
    InputError
        an unknown scope, or a fault naming a robot that is not in ``robots``.

    """
    order = {robot: index for index, robot in enumerate(robots)}
    rank = {reason: index for index, reason in enumerate(REASONS)}
    ordered = tuple(sorted(faults, key=lambda f: (rank.get(f.reason, len(REASONS)),
                                                  f.subject)))
    stop: set[str] = set()
    hold: set[str] = set()
    for fault in ordered:
        for robot in fault.robots:
            if robot not in order:
                raise InputError('a fault names a robot that is not in the delays file',
                                 robot=robot)
        met = could_meet(graph, fault.robots, scope)
        stop.update(fault.robots)
        if fault.reason != DISTANCE:
            stop.update(met)
        hold.update(fault.robots)
        hold.update(met)
    return SafetyDecision(ordered, tuple(sorted(stop, key=order.__getitem__)),
                          tuple(sorted(hold, key=order.__getitem__)))


def alarm_values(decision: SafetyDecision, safety_stop: bool) -> list[tuple[str, str]]:
    """
    Return the key/value pairs of ``/safety_alarm`` (docs/safety.md lists them).

    ``reason``, ``robots`` (the stopped robots), ``faulty``, ``hold``, ``safety_stop``
    (``true`` when zero commands are sent), ``distance`` (smallest distance of the pairs
    below 2 gamma, m), ``level`` (largest tube level above 1), ``progress_lag`` (largest
    lag beyond the tube, m), then one ``<reason>:<subject>`` entry per fault with its
    description. Values that do not apply are empty strings.
    """
    def extreme(reason: str, pick: Callable[[list[float]], float]) -> str:
        values = [f.value for f in decision.faults if f.reason == reason]
        return f'{pick(values):.6g}' if values else ''

    values = [
        ('reason', ','.join(decision.reasons)),
        ('robots', ','.join(decision.stop)),
        ('faulty', ','.join(decision.faulty)),
        ('hold', ','.join(decision.hold)),
        ('safety_stop', 'true' if safety_stop and decision.stop else 'false'),
        ('distance', extreme(DISTANCE, min)),
        ('level', extreme(TUBE_VIOLATION, max)),
        ('progress_lag', extreme(PROGRESS_LAG, max)),
    ]
    values += [(f'{f.reason}:{f.subject}', f.describe()) for f in decision.faults]
    return values


def alarm_message(decision: SafetyDecision) -> str:
    """Return the status message: ``'ok'``, or the fault descriptions joined by ``'; '``."""
    if not decision.alarm:
        return 'ok'
    return '; '.join(fault.describe() for fault in decision.faults)


class InputWatchdog:
    """
    Detect inputs that fell silent, measured on the caller's clock at its own ticks.

    :meth:`seen` only raises a flag; :meth:`tick` stamps the flags with the current time.
    Silence is therefore measured between ticks and never compares a receipt with a clock
    value read before the latest clock update (the tracker's watchdog does the same). A
    key is watched from its first :meth:`seen`; detection comes within the timeout plus
    one tick period. A clock that jumps back restarts the measurement.
    """

    def __init__(self, timeout: float) -> None:
        """
        Report keys silent for more than ``timeout`` (s, > 0).

        Raises
        ------
        InputError
            a timeout that is not a finite number > 0.

        """
        self._timeout = 0.0
        self.timeout = timeout
        self._fresh: set[str] = set()
        self._last: dict[str, float] = {}
        self._silent: set[str] = set()

    @property
    def timeout(self) -> float:
        """Return the silence (s) after which a key is reported."""
        return self._timeout

    @timeout.setter
    def timeout(self, value: float) -> None:
        value = float(value)
        if not (math.isfinite(value) and value > 0.0):
            raise InputError(f'expected a finite number of seconds > 0, got {value}',
                             key='input_timeout')
        self._timeout = value

    def seen(self, key: str) -> None:
        """Note a receipt of ``key``; it is no longer silent."""
        self._fresh.add(key)
        self._silent.discard(key)

    def tick(self, now: float) -> set[str]:
        """Stamp the receipts since the last tick with ``now``; return the silent keys."""
        for key in self._fresh:
            self._last[key] = now
        self._fresh.clear()
        for key, last in self._last.items():
            if now < last:
                self._last[key] = now              # the clock went back (sim reset)
            elif now - last > self._timeout:
                self._silent.add(key)
        return set(self._silent)

    @property
    def silent(self) -> set[str]:
        """Return the keys reported silent at the last tick and not seen since."""
        return set(self._silent)


class SafetySupervisor:
    """
    The monitor's safety state: latest inputs in, :class:`SafetyDecision` out.

    Feed it with :meth:`update_distances` (every complete pose round),
    :meth:`update_tube_level`, :meth:`update_status` and :meth:`note_pose`, and call
    :meth:`tick` with the node clock at the sampling rate; :meth:`decision` depends only on
    the latest value of each input and on the silent inputs of the last tick.
    """

    def __init__(self, data: DelaysData, scope: str = NEIGHBOURS,
                 input_timeout: float = 1.0, tube_level_limit: float = 1.0) -> None:
        """
        Watch the robots of ``data`` (safety distance, windows, tube).

        Raises
        ------
        InputError
            a bad scope, timeout or tube-level limit.

        """
        self._data = data
        self._graph = meeting_graph(data)
        self._scope = NEIGHBOURS
        self.scope = scope
        self._level_limit = 1.0
        self.tube_level_limit = tube_level_limit
        self._watchdog = InputWatchdog(input_timeout)
        self._distance_faults: list[Fault] = []
        self._tube_levels: dict[str, float] = {}
        self._reports: dict[str, TrackerReport] = {}

    @property
    def graph(self) -> dict[str, tuple[str, ...]]:
        """For every robot, the robots it could meet."""
        return dict(self._graph)

    @property
    def scope(self) -> str:
        """``neighbors`` or ``component`` (see :func:`could_meet`)."""
        return self._scope

    @scope.setter
    def scope(self, value: str) -> None:
        if value not in SCOPES:
            raise InputError(f'expected one of {", ".join(SCOPES)}, got {value!r}',
                             key='stop_scope')
        self._scope = value

    @property
    def tube_level_limit(self) -> float:
        """Tube level above which a departed robot is in ``tube_violation`` (>= 1)."""
        return self._level_limit

    @tube_level_limit.setter
    def tube_level_limit(self, value: float) -> None:
        value = float(value)
        if not (math.isfinite(value) and value >= 1.0):
            raise InputError(f'expected a finite number >= 1, got {value}',
                             key='tube_level_limit')
        self._level_limit = value

    @property
    def input_timeout(self) -> float:
        """Silence (s) after which a tracker status or pose stream is a fault."""
        return self._watchdog.timeout

    @input_timeout.setter
    def input_timeout(self, value: float) -> None:
        self._watchdog.timeout = value

    def _check_robot(self, robot: str) -> None:
        if robot not in self._graph:
            raise InputError('not a robot of the delays file', robot=robot)

    def update_distances(self, pairs: Sequence[tuple[str, str]],
                         distances: Sequence[float]) -> None:
        """
        Take one round of pair distances (the pairs as (robotA, robotB)).

        Raises
        ------
        InputError
            lengths that differ, or an unknown robot.

        """
        for first, second in pairs:
            self._check_robot(first)
            self._check_robot(second)
        self._distance_faults = distance_faults(pairs, distances,
                                                self._data.pair_safety_distance)

    def update_tube_level(self, robot: str, value: float) -> None:
        """Take the latest ``/<robot>/tube_level`` (non-finite values are ignored)."""
        self._check_robot(robot)
        if math.isfinite(value):
            self._tube_levels[robot] = float(value)

    def update_status(self, robot: str, report: TrackerReport) -> None:
        """Take the latest tracker status of ``robot``."""
        self._check_robot(robot)
        if report.departed and math.isfinite(report.tube_level):
            self._tube_levels[robot] = report.tube_level
        elif not report.departed:
            self._tube_levels.pop(robot, None)      # a new departure starts afresh
        self._reports[robot] = report
        self._watchdog.seen('status:' + robot)

    def note_pose(self, robot: str) -> None:
        """Note that a pose of ``robot`` arrived."""
        self._check_robot(robot)
        self._watchdog.seen('pose:' + robot)

    def tick(self, now: float) -> None:
        """Check the inputs for silence at node-clock time ``now`` (s)."""
        self._watchdog.tick(now)

    def faults(self) -> list[Fault]:
        """Every current fault."""
        faults = list(self._distance_faults)
        for robot, report in self._reports.items():
            faults += tracker_faults(self._data, robot, report,
                                     self._tube_levels.get(robot, math.nan),
                                     self._level_limit)
        timeout = self._watchdog.timeout
        for key in self._watchdog.silent:
            kind, robot = key.split(':', 1)
            reason = TRACKER_SILENT if kind == 'status' else POSE_STALE
            faults.append(Fault(reason, robot, (robot,), math.nan, timeout))
        return faults

    def decision(self) -> SafetyDecision:
        """Return the current stop and hold sets (see :func:`decide`)."""
        return decide(self._data.robots, self._graph, self.faults(), self._scope)


class TrackerBinding:
    """
    Which tracker incarnation the monitor listens to, for each robot.

    Two trackers in one namespace publish on the same ``tracker_status``; their reports
    would alternate. The first incarnation heard is *bound*; reports of another one are
    ignored while the bound one was heard at most ``silence`` seconds (node clock) before;
    after such a silence the other incarnation is a restart and becomes the bound one.
    Trackers that send no ``incarnation`` all count as the incarnation ``''``.
    """

    ACCEPTED = 'accepted'
    BOUND = 'bound'
    REBOUND = 'rebound'
    IGNORED = 'ignored'

    def __init__(self, silence: float) -> None:
        """Bind nothing yet; ``silence`` in seconds of the node clock."""
        self.silence = float(silence)
        self._bound: dict[str, tuple[str, float]] = {}

    def bound(self, robot: str) -> Optional[str]:
        """Return the bound incarnation of ``robot``, None before its first report."""
        entry = self._bound.get(robot)
        return None if entry is None else entry[0]

    def accept(self, robot: str, incarnation: str, now: float) -> str:
        """Classify a report of ``incarnation`` at ``now`` (s): one of the four outcomes."""
        entry = self._bound.get(robot)
        if entry is None:
            self._bound[robot] = (incarnation, now)
            return self.BOUND
        current, heard = entry
        if incarnation == current:
            self._bound[robot] = (incarnation, now)
            return self.ACCEPTED
        if now - heard <= self.silence and now >= heard:
            return self.IGNORED
        self._bound[robot] = (incarnation, now)
        return self.REBOUND
