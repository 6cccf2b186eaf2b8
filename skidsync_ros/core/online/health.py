"""
Status levels and messages of the nodes' ``/diagnostics`` entries (pure: no ROS).

Each function takes what a node knows (plain numbers and strings) and returns a
:class:`Health`: the level (OK, WARN or ERROR, the values of
``diagnostic_msgs/DiagnosticStatus``), a one-line message and the key/value pairs. The
node modules only copy a :class:`Health` into a message (``skidsync_ros/nodes/diagnostics.py``)
and publish it once per second. The rules, written out in docs/coordinator.md
("Diagnostics"):

- ERROR: the node cannot do its job or safety is at stake: the coordinator's last
  state-file write failed (no grant can be given); a tracker holds still on bad odometry
  or refuses to drive as a second tracker; the monitor raises a safety alarm or measures
  two robots closer than the safety distance 2 gamma (paper eq. 33).
- WARN: the node works but something needs a look: requests answered ``busy`` or
  ``/clock`` messages dropped since the previous report, the coordinator's clock behind
  the latest request time (requests refused ``clock_jump``), a robot with two trackers; a
  tracker without odometry for ``odom_timeout``, outside its tube (level above its
  schedule, eq. 32), after a missed departure, or on another clock than the coordinator or
  than its plan; a monitor that has not completed a pose round yet.
- OK otherwise.

The paper has no diagnostics; the bounds come from its guarantees (the tube of eq. 32, the
safety distance of eq. 33) and from the protocol of docs/coordinator.md.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Optional

#: The levels of diagnostic_msgs/DiagnosticStatus.
OK = 0
WARN = 1
ERROR = 2

#: Clock sources as carried by ``/schedule`` (value ``clock``) and reported by the trackers.
SIM_TIME = 'sim_time'
WALL_TIME = 'wall_time'
CLOCK_NAMES = {SIM_TIME: 'sim time (/clock)', WALL_TIME: 'wall time (use_sim_time false)'}
#: A plan start this far (s) from the tracker's clock means the clocks differ.
CLOCK_MISMATCH = 3600.0
#: Starts after this (2001-09-09, ns) are taken as wall-clock times in the warning.
WALL_EPOCH_NS = 1_000_000_000 * 1_000_000_000

#: The modes a tracker reports on /diagnostics.
MODES = ('waiting', 'tracking', 'arrived', 'fault')


@dataclass(frozen=True)
class Health:
    """One /diagnostics status: level (OK/WARN/ERROR), message and key/value pairs."""

    level: int
    message: str
    values: tuple[tuple[str, str], ...]


def _number(value: float) -> str:
    return f'{value:.6g}'


def _flag(value: bool) -> str:
    return 'true' if value else 'false'


def _judge(problems: list[tuple[int, str]], ok_message: str) -> tuple[int, str]:
    """Return the worst level and its messages (joined by '; '), or OK and ``ok_message``."""
    if not problems:
        return OK, ok_message
    worst = max(level for level, _ in problems)
    return worst, '; '.join(text for level, text in problems if level == worst)


def clock_name(clock: str) -> str:
    """Return the readable name of a clock source (:data:`SIM_TIME`, :data:`WALL_TIME`)."""
    return CLOCK_NAMES.get(clock, repr(clock))


def clock_of(use_sim_time: bool) -> str:
    """Return the clock source of a node with this ``use_sim_time``."""
    return SIM_TIME if use_sim_time else WALL_TIME


# ---------------------------------------------------------------------- coordinator

@dataclass(frozen=True)
class GrantCounters:
    """
    What the coordinator reports about its grants and requests.

    Attributes
    ----------
    standing_grants
        robots with a grant in the book (reloaded ones included).
    grants_given
        new grants given by this process.
    pending_requests
        requests taken from DDS and not answered yet.
    queue_depth
        the most requests that were queued at once since start-up.
    queue_limit
        the queue length beyond which requests are answered ``busy``.
    busy_answers
        requests answered ``busy`` since start-up.
    clock_guard_drops
        ``/clock`` messages the clock guard refused since start-up.
    clock_behind
        the clock reads less than the latest request time (``clock_jump`` refusals).
    contested
        robots with two trackers.
    clock
        the coordinator's clock source.

    """

    standing_grants: int
    grants_given: int
    pending_requests: int
    queue_depth: int
    queue_limit: int
    busy_answers: int
    clock_guard_drops: int
    clock_behind: bool
    contested: tuple[str, ...]
    clock: str


def grants_health(now: GrantCounters, previous: Optional[GrantCounters] = None) -> Health:
    """
    Judge the coordinator's requests: WARN on trouble since ``previous`` (the last report).

    ``busy`` answers and dropped ``/clock`` messages are counted since start-up; they make
    the status WARN in the report after they happened (``previous`` None: since start-up).
    """
    busy = now.busy_answers - (previous.busy_answers if previous else 0)
    drops = now.clock_guard_drops - (previous.clock_guard_drops if previous else 0)
    problems: list[tuple[int, str]] = []
    if busy > 0:
        problems.append((WARN, f'{busy} requests answered busy since the last report'))
    if drops > 0:
        problems.append((WARN, f'{drops} /clock messages refused since the last report'))
    if now.clock_behind:
        problems.append((WARN, 'clock behind the latest request time: requests refused '
                               '(clock_jump)'))
    if now.contested:
        problems.append((WARN, f'two trackers for {",".join(now.contested)}: their requests '
                               'are refused'))
    level, message = _judge(problems, f'{now.standing_grants} grants standing, '
                                      f'{now.pending_requests} requests pending')
    return Health(level, message, (
        ('grants', str(now.standing_grants)),
        ('grants_given', str(now.grants_given)),
        ('pending_requests', str(now.pending_requests)),
        ('queue_depth', str(now.queue_depth)),
        ('queue_limit', str(now.queue_limit)),
        ('busy_answers', str(now.busy_answers)),
        ('clock_guard_drops', str(now.clock_guard_drops)),
        ('clock_behind', _flag(now.clock_behind)),
        ('contested', ','.join(now.contested)),
        ('clock', now.clock)))


def state_file_health(path: str, last_write: str, last_error: str) -> Health:
    """
    Judge the coordinator's state file.

    ``last_write`` is ``'ok'`` (the last write succeeded), ``'failed'`` or ``''`` (nothing
    written by this process yet). A failed write is ERROR until the next successful one:
    meanwhile every new grant is refused (``state_write_failed``).
    """
    if not path:
        level, message = OK, 'no state file: grants are not kept across restarts'
    elif last_write == 'failed':
        level, message = ERROR, f'last write failed: {last_error}'
    else:
        level, message = OK, ('last write ok' if last_write == 'ok'
                              else 'no write by this process yet')
    return Health(level, message, (('state_file', path),
                                   ('last_write', last_write or 'none'),
                                   ('last_write_ok', _flag(last_write != 'failed')),
                                   ('last_error', last_error)))


# ---------------------------------------------------------------------- tracker

def tracker_mode(state: str, odom_fault: str, stale: bool, duplicate: bool) -> str:
    """
    Return the tracker's mode on /diagnostics: waiting, tracking, arrived or fault.

    Fault: bad or missing odometry, or a second tracker that refuses to drive. A missed
    departure waits for its new start.
    """
    if odom_fault or stale or duplicate or state == 'stale_odom':
        return 'fault'
    if state in ('tracking', 'arrived'):
        return state
    return 'waiting'


@dataclass(frozen=True)
class TrackerCondition:
    """
    What a tracker reports about its robot.

    Attributes
    ----------
    state
        the state of its latest ``tracker_status`` (control.STATES).
    tube_level
        ``xi' P xi / c(tau)`` of the latest step: the level against its schedule c(tau)
            (eq. 32; <= 1 inside the guaranteed tube); NaN without a plan.
    tube_schedule
        c(tau), the scheduled level of the delays file at that step; NaN without a plan.
    odom_age
        node clock minus the stamp of the latest used odometry, s; NaN before any.
    odom_timeout
        the ``odom_timeout`` parameter, s.
    odom_stale
        no odometry for ``odom_timeout`` (the watchdog's verdict).
    odom_fault
        the kind of the last refused odometry while it lasts, else ''.
    duplicate_of
        the incarnation of the older tracker this one defers to, else ''.
    plan_start
        the granted start of the plan held (s, 9 decimals), '' without one.
    incarnation
        this tracker's incarnation.

    """

    state: str
    tube_level: float
    tube_schedule: float
    odom_age: float
    odom_timeout: float
    odom_stale: bool
    odom_fault: str
    duplicate_of: str
    plan_start: str
    incarnation: str


def tracker_health(condition: TrackerCondition) -> Health:
    """Judge a tracker: ERROR on bad odometry or as a duplicate, WARN when stale or outside."""
    c = condition
    problems: list[tuple[int, str]] = []
    if c.odom_fault:
        problems.append((ERROR, f'bad odometry ({c.odom_fault}): holding still'))
    if c.duplicate_of:
        problems.append((ERROR, 'duplicate tracker: another tracker drives this robot; '
                                'refusing to drive'))
    if c.odom_stale:
        problems.append((WARN, f'no odometry for {c.odom_timeout:g} s: holding still'))
    if c.tube_level > 1.0:
        problems.append((WARN, f'tube level {c.tube_level:.3f} above its schedule '
                               f'(outside the guaranteed tube)'))
    if c.state == 'missed_departure':
        problems.append((WARN, 'missed departure: waiting for a new start'))
    mode = tracker_mode(c.state, c.odom_fault, c.odom_stale, bool(c.duplicate_of))
    level, message = _judge(problems, c.state or 'waiting')
    return Health(level, message, (
        ('mode', mode),
        ('state', c.state or 'waiting'),
        ('tube_level', _number(c.tube_level)),
        ('tube_schedule', _number(c.tube_schedule)),
        ('odom_age_s', f'{c.odom_age:.3f}'),
        ('odom_stale', _flag(c.odom_stale)),
        ('odom_timeout_s', f'{c.odom_timeout:g}'),
        ('plan_start', c.plan_start),
        ('incarnation', c.incarnation)))


def plan_clock_mismatch(start_ns: int, now_ns: int, clock: str) -> Optional[str]:
    """
    Return the warning for a plan start more than :data:`CLOCK_MISMATCH` from the clock.

    ``clock`` is the tracker's clock source; the plan's clock is guessed from the start
    (after 2001: wall time). None when the start is within the bound.
    """
    apart = abs(start_ns - now_ns) * 1e-9
    if apart <= CLOCK_MISMATCH:
        return None
    plan_clock = 'wall time, seconds since 1970' if start_ns > WALL_EPOCH_NS else 'sim time'
    return (f'clock mismatch: the plan starts at {start_ns * 1e-9:.3f} s (the coordinator\'s '
            f'clock, apparently {plan_clock}) but this tracker\'s clock, {clock_name(clock)}, '
            f'reads {now_ns * 1e-9:.3f} s ({apart:.0f} s apart): run the coordinator and the '
            'trackers with the same use_sim_time')


def source_clock_mismatch(coordinator_clock: str, clock: str) -> Optional[str]:
    """Return the warning when the coordinator's clock source is not the tracker's."""
    if not coordinator_clock or coordinator_clock == clock:
        return None
    return (f'clock mismatch: the coordinator runs on {clock_name(coordinator_clock)} (its '
            f'/schedule) but this tracker on {clock_name(clock)}: its plans start on a clock '
            'this tracker does not read; run the coordinator and the trackers with the same '
            'use_sim_time')


def clock_health(clock: str, coordinator_clock: str, start_ns: Optional[int],
                 now_ns: int) -> Health:
    """
    Judge a tracker's clock against the coordinator's and its plan's start: WARN if apart.

    ``coordinator_clock`` is '' until the coordinator's ``/schedule`` was heard;
    ``start_ns`` is None without a plan.
    """
    problems: list[tuple[int, str]] = []
    source = source_clock_mismatch(coordinator_clock, clock)
    if source is not None:
        problems.append((WARN, f'coordinator on {clock_name(coordinator_clock)}, this tracker '
                               f'on {clock_name(clock)}'))
    apart = math.nan if start_ns is None else (start_ns - now_ns) * 1e-9
    if start_ns is not None and plan_clock_mismatch(start_ns, now_ns, clock) is not None:
        problems.append((WARN, f'plan start {apart:.0f} s from this tracker\'s clock'))
    level, message = _judge(problems, 'clocks agree' if coordinator_clock
                            else 'coordinator clock not heard yet')
    return Health(level, message, (('clock', clock),
                                   ('coordinator_clock', coordinator_clock),
                                   ('plan_start_from_now_s', f'{apart:.3f}')))


# ---------------------------------------------------------------------- monitor

@dataclass(frozen=True)
class MonitorCondition:
    """
    What the monitor reports.

    Attributes
    ----------
    min_distance
        the smallest pairwise distance of the latest pose round, m (NaN before the first
            round, +inf with one robot).
    safety_distance
        2 gamma (eq. 33), m.
    rounds
        complete pose rounds so far.
    alarm
        the safety supervisor raises an alarm.
    alarm_message
        its message (``'ok'`` without an alarm).
    reasons, stopped, held
        the alarm reasons, the robots stopped and those held (no departure).
    safety_stop
        the ``safety_stop`` parameter (false: advisory only).

    """

    min_distance: float
    safety_distance: float
    rounds: int
    alarm: bool
    alarm_message: str
    reasons: tuple[str, ...]
    stopped: tuple[str, ...]
    held: tuple[str, ...]
    safety_stop: bool


def monitor_health(condition: MonitorCondition) -> Health:
    """Judge the monitor: ERROR on an alarm or below 2 gamma, WARN before the first round."""
    c = condition
    problems: list[tuple[int, str]] = []
    if c.alarm:
        problems.append((ERROR, c.alarm_message))
    if c.min_distance < c.safety_distance:
        problems.append((ERROR, f'minimum distance {c.min_distance:.4f} m below 2 gamma = '
                                f'{c.safety_distance:.4f} m'))
    if c.rounds == 0:
        problems.append((WARN, 'no complete pose round yet: distances not monitored'))
    level, message = _judge(problems, f'minimum distance {c.min_distance:.4f} m >= 2 gamma = '
                                      f'{c.safety_distance:.4f} m')
    return Health(level, message, (
        ('min_distance', _number(c.min_distance)),
        ('safety_distance', _number(c.safety_distance)),
        ('margin', _number(c.min_distance - c.safety_distance)),
        ('rounds', str(c.rounds)),
        ('alarms', ','.join(c.reasons)),
        ('stopped', ','.join(c.stopped)),
        ('held', ','.join(c.held)),
        ('safety_stop', _flag(c.safety_stop))))
