"""
The experiment's ``driver`` node: lockstep participant, request maker and recorder.

At each control instant t_k the driver waits until every tracker has answered (TwistStamped
commands stamped t_k), it has the poses and odometry of t_k, every tracker's status and the
monitor's distances of t_k; then it makes the requests due at t_k, one at a time, waits for
each grant, for its plan and for the tracker's ``tracker_status`` whose ``plan_start`` is the
granted start (the tracker publishes it at once when it takes a plan), and only then
publishes ``lockstep_ack`` with stamp t_k, once that publisher has matched the simulation's
subscription. Requests therefore happen at exact sim times, trackers follow a plan from the
next control instant on, and a run is a deterministic function of the seed
(``docs/experiment.md``; the lockstep protocol: ``docs/design.md``).

Every topic name is relative except ``/clock``, ``/diagnostics`` and ``/rosout`` (as in the
nodes), so the driver follows its namespace. It records every topic the system publishes
with raw subscriptions (:class:`~skidsync_ros.tools.experiment.recorder.TopicRecorder`):
the bag holds the bytes that were on the wire. A message's bag timestamp is the instant it
belongs to: its header stamp (pose, odometry, command, tracking error), the clock value
(``/clock``), the stamp of the tracking error it was published with (``tube_level``), the
monitor's round (``distances``, ``min_distance``), and otherwise the instant at which the
driver received it (0 before the first).
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
import time
from typing import Any, Optional, Sequence

from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.context import Context
from rclpy.node import Node
from std_srvs.srv import Trigger

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.io.bagio import BagTopic, ScheduleSample, StatusRecord
from skidsync_ros.core.io.delays import DelaysData
from skidsync_ros.core.online.grants import parse_message
from skidsync_ros.core.report.metrics import GrantRecord
from skidsync_ros.nodes.rosconv import nanoseconds_from_seconds, nanoseconds_from_stamp
from skidsync_ros.tools.experiment.lockstep import (CONFIRM_WAIT, DRIVER, LockstepParticipant,
                                                    MONITOR_WAIT, plan_start_nanoseconds,
                                                    STEP_KINDS)
from skidsync_ros.tools.experiment.recorder import Handler, TopicRecorder

__all__ = ('CONFIRM_WAIT', 'DRIVER', 'MONITOR_WAIT', 'STEP_KINDS', 'Driver', 'DriverState',
           'plan_start_nanoseconds', 'request_order')


def request_order(robots: Sequence[str], requests_ns: dict[str, int]) -> list[str]:
    """Sort the robots by request instant, ties in fleet order."""
    return sorted(requests_ns, key=lambda r: (requests_ns[r], list(robots).index(r)))


@dataclass
class _Pending:
    robot: str
    t_ns: int
    drawn: float


@dataclass
class _InFlight:
    robot: str
    future: Any
    tick: int
    drawn: float


@dataclass
class DriverState:
    """What the driver has recorded and decided in one run."""

    grants: dict[str, GrantRecord] = field(default_factory=dict)
    arrivals: dict[str, float] = field(default_factory=dict)
    departures: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    alarms: int = 0


class Driver(LockstepParticipant):
    """
    The experiment's lockstep participant, request maker and recorder (a node).

    The lockstep part (readiness, clock, instant, ack) is :class:`LockstepParticipant`'s.

    Parameters
    ----------
    context
        the rclpy context of the run (its domain).
    data
        the delays file.
    requests
        robot -> (request instant ns, drawn time s).
    end_ns
        the run's last instant (the simulation's end_time is one instant later).
    namespace
        the fleet's namespace (the driver's node namespace).

    """

    def __init__(self, context: Context, data: DelaysData,
                 requests: dict[str, tuple[int, float]], end_ns: int,
                 namespace: str = '/') -> None:
        """Create the node, its subscriptions and clients (no ack publisher yet)."""
        self.data = data
        self.robots = list(data.robots)
        self.end_ns = end_ns
        # Wall time: the driver reads the sim time from its own /clock subscription (one
        # /clock subscription per node, as the simulation's clock_subscribers counts).
        self.node = Node(DRIVER, namespace=namespace, context=context)
        self.state = DriverState()
        self._init_lockstep(data.sampling_time)
        order = request_order(self.robots, {r: v[0] for r, v in requests.items()})
        self._pending = [_Pending(r, requests[r][0], requests[r][1]) for r in order]
        self._in_flight: Optional[_InFlight] = None
        self._awaiting_plan: Optional[tuple[str, int]] = None
        self._confirm: Optional[tuple[str, int, float]] = None
        self.clock: list[int] = []
        self.error_stamps: dict[str, list[int]] = {r: [] for r in self.robots}
        self.level_indices: dict[str, list[int]] = {r: [] for r in self.robots}
        self.schedule: list[ScheduleSample] = []
        self._distance_count = 0
        self._min_count = 0

        handlers: dict[str, Handler] = {'/clock': self._on_clock,
                                        '/distances': self._on_distances,
                                        '/min_distance': self._on_min_distance,
                                        '/schedule': self._on_schedule,
                                        '/safety_alarm': self._on_alarm}
        for robot in self.robots:
            for kind in STEP_KINDS:
                handlers[f'/{robot}/{kind}'] = (
                    lambda msg, index, r=robot, k=kind: self._on_step(k, r, msg))
            for kind, handler in (('tracking_error', self._on_error),
                                  ('tube_level', self._on_level),
                                  ('tracker_status', self._on_status),
                                  ('plan', self._on_plan)):
                handlers[f'/{robot}/{kind}'] = (
                    lambda msg, index, r=robot, h=handler: h(r, msg, index))
        self.recorder = TopicRecorder(self.node, self.robots, handlers, self._now)
        self.clients = {robot: self.node.create_client(Trigger, f'{robot}/request_start')
                        for robot in self.robots}

    FLEET_PUBLISHERS = ('/distances', '/min_distance', '/schedule')
    ROBOT_PUBLISHERS = ('cmd_vel', 'tracking_error', 'tube_level', 'tracker_status', 'plan')

    def _now(self) -> int:
        return self.tick if self.tick is not None else 0

    # -------------------------------------------------------------- lockstep hooks

    def note(self, text: str) -> None:
        """Record a note of the run (:attr:`DriverState.notes`)."""
        self.state.notes.append(text)

    def _matched(self, topic: str) -> bool:
        return self.recorder.publisher_count(topic) > 0

    def _monitor_rounds(self) -> int:
        return min(self._distance_count, self._min_count)

    # -------------------------------------------------------------- callbacks

    def _on_clock(self, msg: Any, index: int) -> int:
        t = nanoseconds_from_stamp(msg.clock)
        self.clock.append(t)
        self._take_clock(t)
        self.advance()
        return t

    def _on_step(self, kind: str, robot: str, msg: Any) -> int:
        t = nanoseconds_from_stamp(msg.header.stamp)
        self._take_step(kind, robot, t)
        self.advance()
        return t

    def _on_error(self, robot: str, msg: Any, index: int) -> int:
        t = nanoseconds_from_stamp(msg.header.stamp)
        self.error_stamps[robot].append(t)
        return t

    def _on_level(self, robot: str, msg: Any, index: int) -> None:
        # Unstamped: placed at the stamp of its tracking error by finish().
        self.level_indices[robot].append(index)

    def _on_status(self, robot: str, msg: Any, index: int) -> None:
        # One status per odometry, published after the command (the driver holds each
        # instant until it has every robot's status), and one at once when the tracker
        # takes a new plan, with that plan's start in plan_start. The latter arrives between
        # a request and the acknowledgement, when no tracker has odometry to answer (the
        # simulation waits for the ack): such a status is not one of the instant's.
        if not self.requesting():
            self._status_count[robot] += 1
        values = {kv.key: kv.value for kv in msg.values}
        self._take_plan_start(robot, values.get('plan_start', ''))
        now = round(self.tick * 1e-9, 9) if self.tick is not None else math.nan
        state = values.get('state')
        if state == 'tracking' and robot not in self.state.departures:
            self.state.departures[robot] = now
        if state == 'arrived' and robot not in self.state.arrivals:
            self.state.arrivals[robot] = now
        grant = self.state.grants.get(robot)
        if grant is not None:
            grant.departure_time = self.state.departures.get(robot)
            grant.arrival_time = self.state.arrivals.get(robot)
        self.advance()

    def _on_plan(self, robot: str, msg: Any, index: int) -> None:
        self.plans[robot].append(nanoseconds_from_stamp(msg.header.stamp))
        self.advance()

    def _on_distances(self, msg: Any, index: int) -> int:
        t = self._round_stamp(self._distance_count)
        self._distance_count += 1
        self.advance()
        return t

    def _on_min_distance(self, msg: Any, index: int) -> int:
        t = self._round_stamp(self._min_count)
        self._min_count += 1
        self.advance()
        return t

    def _round_stamp(self, index: int) -> int:
        """
        Return the sim time of the monitor's round ``index`` (0-based).

        The simulation publishes every robot's pose at t_k = k Ts, the monitor one round per
        instant, and the driver holds each instant until its round has arrived: round n is
        the instant n plus the rounds lost so far.
        """
        return (index + self.monitor_missed) * self.period_ns

    def _on_schedule(self, msg: Any, index: int) -> None:
        statuses = [StatusRecord(s.name, s.message, s.hardware_id, _level(s.level),
                                 {kv.key: kv.value for kv in s.values}) for s in msg.status]
        self.schedule.append(ScheduleSample(nanoseconds_from_stamp(msg.header.stamp),
                                            statuses))

    def _on_alarm(self, msg: Any, index: int) -> None:
        if _level(msg.level) >= _level(DiagnosticStatus.ERROR):
            self.state.alarms += 1
            self.state.notes.append(f'safety alarm at t = {(self.tick or 0) * 1e-9:.1f} s: '
                                    f'{msg.message}')

    # -------------------------------------------------------------- lockstep

    def requesting(self) -> bool:
        """Return whether a request of this instant is under way (made, not confirmed)."""
        return (self._in_flight is not None or self._awaiting_plan is not None
                or self._confirm is not None)

    def advance(self) -> None:
        """Do whatever the current instant allows: requests, then the acknowledgement."""
        if not self._may_advance():
            return
        tick = self.tick
        if self._in_flight is not None:
            if not self._in_flight.future.done():
                return
            self._granted(self._in_flight)
            self._in_flight = None
            if self.failure:
                return
        if self._awaiting_plan is not None:
            robot, start_ns = self._awaiting_plan
            if not self._held(self.plans[robot], start_ns):
                return
            self._awaiting_plan = None
            self._confirm = (robot, start_ns, time.monotonic())
        if self._confirm is not None:
            # The tracker publishes its status with plan_start = the granted start as soon
            # as it holds the plan: acknowledging only after that makes it follow the plan
            # from the next instant on.
            robot, start_ns, since = self._confirm
            if not self._held(self.confirmed[robot], start_ns):
                if time.monotonic() - since < CONFIRM_WAIT:
                    return
                self.state.notes.append(
                    f'{robot}: its tracker did not confirm the plan within {CONFIRM_WAIT:g} s '
                    f'(t = {tick * 1e-9:.1f} s); the run may not be reproducible')
            self._confirm = None
        if not self._instant_complete(tick):
            return
        if self._pending and self._pending[0].t_ns <= tick:
            due = self._pending.pop(0)
            future = self.clients[due.robot].call_async(Trigger.Request())
            self._in_flight = _InFlight(due.robot, future, tick, due.drawn)
            return
        if tick >= self.end_ns:
            # The simulation's end_time is one instant later and it waits for this ack:
            # it is still running, so nothing of this last instant can be lost.
            self.finished = True
            return
        self._acknowledge(tick)

    def _granted(self, flight: _InFlight) -> None:
        try:
            response = flight.future.result()
        except Exception as error:  # noqa: B902 - any failure of the call ends the run
            self.failure = f'{flight.robot}: request_start failed: {error}'
            return
        if response is None or not response.success:
            message = '' if response is None else response.message
            self.failure = f'{flight.robot}: request_start refused: {message}'
            return
        try:
            fields = parse_message(response.message)
            request_time = float(fields['request_time'])
            start_time = float(fields['start_time'])
            delay = float(fields['delay'])
        except (InputError, KeyError, ValueError) as error:
            self.failure = f'{flight.robot}: unreadable grant {response.message!r}: {error}'
            return
        if round(request_time * 1e9) != flight.tick:
            self.state.notes.append(
                f'{flight.robot}: the coordinator handled the request at {request_time:.9f} '
                f's, not at the instant {flight.tick * 1e-9:.9f} s it was made')
        self.state.grants[flight.robot] = GrantRecord(
            robot=flight.robot, drawn_request_time=flight.drawn, request_time=request_time,
            start_time=start_time, delay=delay, binding=fields.get('binding', 'none'),
            edge=fields.get('edge', 'none'), sequence=int(fields.get('sequence', '0') or 0),
            mode=fields.get('mode', ''), arrival_time=self.state.arrivals.get(flight.robot),
            departure_time=self.state.departures.get(flight.robot))
        self._awaiting_plan = (flight.robot, nanoseconds_from_seconds(start_time))

    def waiting_for(self) -> str:
        """Describe what the current instant waits for (for stall messages)."""
        if self._ack_pub is None:
            return 'the start of the simulation'
        if self._in_flight is not None:
            return f'the grant of {self._in_flight.robot}'
        if self._awaiting_plan is not None:
            return f'the plan of {self._awaiting_plan[0]}'
        if self._confirm is not None:
            return f'the tracker of {self._confirm[0]} to confirm its plan'
        missing = self._missing_steps()
        if not missing and self._ack_pub.get_subscription_count() < 1:
            return 'the simulation to match lockstep_ack'
        return ', '.join(missing) or 'the monitor\'s distances'

    def drained(self) -> bool:
        """Check that every tracking error has its tube level, up to the final instant."""
        for robot in self.robots:
            errors = self.error_stamps[robot]
            if len(errors) != len(self.level_indices[robot]):
                return False
            if robot in self.state.grants and (not errors or errors[-1] < (self.tick or 0)):
                return False
        return True

    # -------------------------------------------------------------- recording

    def finish(self) -> tuple[list[BagTopic], list[tuple[int, str, bytes]]]:
        """
        Return the bag's topics and messages: each tube level at its tracking error's stamp.

        The tracker publishes one tube level right after each tracking error, so the n-th
        of one robot belongs to the n-th; a count mismatch is noted (the extra ones stay at
        the instant they were received).
        """
        for robot in self.robots:
            errors, levels = self.error_stamps[robot], self.level_indices[robot]
            if len(errors) != len(levels):
                self.state.notes.append(f'{robot}: {len(errors)} tracking errors but '
                                        f'{len(levels)} tube levels; paired the first '
                                        f'{min(len(errors), len(levels))}')
            for stamp, index in zip(errors, levels):
                self.recorder.retime(index, stamp)
        self.recorder.note_publishers()
        return self.recorder.bag_topics(), self.recorder.recorded()


def _level(value: Any) -> int:
    return value[0] if isinstance(value, (bytes, bytearray)) else int(value)
