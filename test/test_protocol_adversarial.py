"""
Adversarial tests of the coordinator's protocol (issue 11; docs/coordinator.md rules).

Pure tests of :class:`skidsync_ros.core.online.grants.GrantBook` first: a hypothesis state machine
searches random interleavings of requests (by the robot's tracker and by intruders),
tracker reports (delivered or lost, true or forged), second trackers, holds, clock
advances and backward readings, tracker kills and coordinator restarts for a grant that
changes under a moving robot or two counting grants inside a window. Then in-process
rclpy tests of the node (domain ids 140-147) and coordinator processes for the start-up
refusals (domain ids 148-149).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path as FilePath
import signal
import subprocess
import sys
import tempfile
import threading
import time
from typing import Any, Optional

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from hypothesis import HealthCheck, settings, strategies as st
from hypothesis.stateful import (
    initialize, invariant, precondition, rule, RuleBasedStateMachine)
import pytest
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String
from std_srvs.srv import Trigger

from skidsync_ros.core.io.delays import (DelaysData, load_delays, MAX_DELAYS_BYTES,
                                         MAX_ROBOT_NAME_LENGTH, MAX_ROBOTS, parse_delays,
                                         delays_to_parameters, write_delays)
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.online.grants import (ClockJumpError, DepartureHeldError,
                                             DuplicateTrackerError, Grant, GrantBook,
                                             parse_message, parse_tracker_status, RobotMovingError,
                                             StateFile, TRACKER_SILENCE, TrackerReport)
from skidsync_ros.core.online.scheduler import windows_for_mode
from skidsync_ros.nodes.runtime import clock_rejections

sys.path.insert(0, os.path.dirname(__file__))
from support.fixtures import make_delays  # noqa: E402
from test_coordinator import (  # noqa: E402
    call, coordinator, coordinator_process, Harness, SimClock, TIMEOUT, wait_for)

ROOT = FilePath(__file__).resolve().parents[1]
PAPER_DELAYS = ROOT / 'config' / 'paper_delays.yaml'
TOLERANCE = 1.0
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def fleet(windows: Optional[dict] = None, tolerance: float = TOLERANCE) -> DelaysData:
    """Three robots; a: 100 s line, b: 50 s line, c: 20 s line (0.2 m/s)."""
    data = make_delays({'a': [[0, 0], [20, 0]], 'b': [[0, 1], [10, 1]], 'c': [[0, 2], [4, 2]]},
                       windows=windows if windows is not None else {
                           ('a', 'b'): [(-30.0, 40.0)], ('a', 'c'): [(-10.0, 5.0)],
                           ('b', 'c'): [(-20.0, 25.0)]})
    data.departure_tolerance = tolerance
    return data


def ns(seconds: float) -> int:
    return int(round(seconds * 1e9))


def report(incarnation: str, state: str, start: Optional[float],
           departed: bool = False) -> TrackerReport:
    return TrackerReport(incarnation, state, None if start is None else ns(start),
                         departed or state in ('tracking', 'arrived'))


def pairs_inside_windows(data: DelaysData, grants: list[Grant]) -> list[str]:
    """Name every pair of grants whose offset lies inside an exact window."""
    windows_of = windows_for_mode(data, 'exact')
    found = []
    for a in grants:
        for b in grants:
            if a.robot != b.robot:
                for lo, hi in windows_of(a.robot, b.robot):
                    if a.start_time + lo < b.start_time < a.start_time + hi:
                        found.append(f'{a.robot}#{a.sequence}/{b.robot}#{b.sequence}')
    return found


# --- the rule, case by case (pure) -----------------------------------------------------

@pytest.mark.pure
def test_running_robot_request_is_refused_and_nothing_changes() -> None:
    """The issue's `rosutil call robot1` while robot1 drives: grant #1 must stay."""
    book = GrantBook.from_delays(fleet(), clock_guard=True)
    first = book.request('a', 0.0, steady=0.0).grant
    assert book.request('a', 0.5, steady=0.5).grant == first        # within tolerance
    before = (book.grants(), book.latest_time)
    with pytest.raises(RobotMovingError, match='may be moving on grant #1'):
        book.request('a', 1.5, steady=1.5)
    assert book.grants() == before[0]
    # Without any report the robot may move until s + tol + d = 101 s.
    for t in (50.0, 100.9):
        with pytest.raises(RobotMovingError):
            book.request('a', t, steady=t)
    assert book.grant_of('a') == first
    # By time alone a's grant would stop counting after 100 s (duration 100 s, horizon
    # 40 s); it counts while a may still be moving, up to s + tol + d = 101 s.
    assert book.expiry_time(first) == 100.0
    assert book.counts(first, 100.95) and not book.counts(first, 101.0)


@pytest.mark.pure
def test_missed_departure_regrant_needs_the_holders_report() -> None:
    book = GrantBook.from_delays(fleet(), clock_guard=True)
    assert book.report('a', report('T1', 'waiting', None), 0.0, steady=0.0) == 'bound'
    first = book.request('a', 0.0, steady=0.0).grant
    # A forged missed report from another incarnation is ignored (and contests a).
    assert book.report('a', report('X', 'missed_departure', 0.0), 1.2, steady=0.1) == \
        'duplicate'
    with pytest.raises(DuplicateTrackerError):
        book.request('a', 1.3, steady=0.2)
    steady = 0.2 + TRACKER_SILENCE
    with pytest.raises(RobotMovingError):
        book.request('a', 1.4, steady=steady)
    assert book.report('a', report('T1', 'missed_departure', 0.0), 1.5, steady=steady) == \
        'changed'
    renewed = book.request('a', 1.6, steady=steady)
    assert renewed.new and renewed.grant.sequence == 2 and renewed.grant.start_time == 1.6
    assert book.grant_of('a') != first


@pytest.mark.pure
def test_departure_hold_applies_to_the_missed_departure_regrant() -> None:
    """The issue's second tracker got grant #4 through the missed path despite the hold."""
    book = GrantBook.from_delays(fleet(), clock_guard=True)
    book.report('a', report('T1', 'waiting', None), 0.0, steady=0.0)
    first = book.request('a', 0.0, steady=0.0).grant
    book.report('a', report('T1', 'missed_departure', 0.0), 1.5, steady=0.0)
    with pytest.raises(DepartureHeldError):
        book.request('a', 2.0, held=True, steady=0.0)
    assert book.grant_of('a') == first
    assert book.request('a', 2.5, steady=0.0).grant.sequence == 2


@pytest.mark.pure
def test_acknowledged_departure_keeps_the_grant_until_arrival() -> None:
    """Tracking reported: the grant stands and counts past every time bound."""
    book = GrantBook.from_delays(fleet(), clock_guard=True)
    book.report('a', report('T1', 'waiting', None), 0.0, steady=0.0)
    first = book.request('a', 0.0, steady=0.0).grant
    book.report('a', report('T1', 'tracking', 0.0), 0.3, steady=0.0)
    late = 1000.0                               # far beyond expiry (100 s) by time
    assert book.possibly_moving(first, late) and book.counts(first, late)
    with pytest.raises(RobotMovingError):
        book.request('a', late, steady=0.0)
    # A forged "arrived" from an intruder does not release it.
    book.set_publishers('a', 2)
    book.report('a', report('X', 'arrived', 0.0), late, steady=0.0)
    book.report('a', report('T1', 'arrived', 0.0), late, steady=0.0)   # contested: ignored
    assert book.possibly_moving(first, late)
    book.set_publishers('a', 1)
    steady = TRACKER_SILENCE
    assert book.report('a', report('T1', 'arrived', 0.0), late, steady=steady) == 'changed'
    assert not book.possibly_moving(first, late) and not book.counts(first, late)
    assert book.request('a', late + 1, steady=steady).grant.sequence == 2


@pytest.mark.pure
def test_missed_report_of_a_restarted_tracker_proves_nothing() -> None:
    """A tracker restarted after the grant cannot know whether its predecessor departed."""
    book = GrantBook.from_delays(fleet(), clock_guard=True)
    book.report('a', report('T1', 'waiting', None), 0.0, steady=0.0)
    book.request('a', 0.0, steady=0.0)
    assert book.report('a', report('T2', 'missed_departure', 0.0), 5.0,
                       steady=TRACKER_SILENCE) == 'rebound'
    with pytest.raises(RobotMovingError):
        book.request('a', 5.0, steady=TRACKER_SILENCE)
    with pytest.raises(RobotMovingError):                  # until s + tol + d = 101 s
        book.request('a', 100.99, steady=TRACKER_SILENCE)
    assert book.request('a', 101.0, steady=TRACKER_SILENCE).grant.sequence == 2


@pytest.mark.pure
def test_forged_copy_of_the_bound_incarnation_is_not_believed() -> None:
    """An intruder that copies the bound tracker's id still makes two publishers."""
    book = GrantBook.from_delays(fleet(), clock_guard=True)
    book.report('a', report('T1', 'waiting', None), 0.0, steady=0.0)
    grant = book.request('a', 0.0, steady=0.0).grant
    book.report('a', report('T1', 'tracking', 0.0), 0.2, steady=0.0)
    book.set_publishers('a', 2)                      # the node counts on every report
    book.report('a', report('T1', 'arrived', 0.0), 0.3, steady=0.0)
    assert book.possibly_moving(grant, 1000.0)


@pytest.mark.pure
def test_second_publisher_contests_and_leaves_the_first_grant_alone() -> None:
    book = GrantBook.from_delays(fleet(), clock_guard=True)
    first = book.request('a', 0.0, steady=0.0).grant
    book.set_publishers('a', 2)
    for t in (0.1, 1.5, 500.0):
        with pytest.raises(DuplicateTrackerError):
            book.request('a', t, steady=0.0)
    assert book.grant_of('a') == first
    book.set_publishers('a', 1)
    assert book.request('a', 500.0, steady=0.0).new          # expired, one tracker left


@pytest.mark.pure
def test_backward_clock_is_refused_until_time_passes_the_latest() -> None:
    book = GrantBook.from_delays(fleet(), clock_guard=True)
    first = book.request('b', 10.0, steady=0.0).grant
    for t in (9.999, 0.0, -5.0):
        with pytest.raises(ClockJumpError, match='below the latest time seen'):
            book.request('a', t, steady=0.0)
    assert book.grants() == {'b': first} and not book.observe_time(5.0)
    assert book.request('a', 10.0, steady=0.0).new
    with pytest.raises(InputError, match='finite time'):
        book.request('a', math.inf, steady=0.0)


@pytest.mark.pure
@pytest.mark.parametrize('values, message', [
    ({'state': 'flying'}, 'expected a state'),
    ({}, 'expected a state'),
    ({'state': 'tracking', 'plan_start': 'nan'}, 'plan_start'),
    ({'state': 'tracking', 'plan_start': '-1.5'}, 'plan_start'),
    ({'state': 'tracking', 'plan_start': '1.0000000001'}, 'plan_start'),
    ({'state': 'tracking', 'departed_at': 'inf'}, 'departed_at'),
    ({'state': 'waiting', 'incarnation': 'x' * 65}, 'incarnation'),
])
def test_malformed_tracker_status_is_an_input_error(values: dict, message: str) -> None:
    with pytest.raises(InputError, match=message):
        parse_tracker_status(values)


@pytest.mark.pure
def test_tracker_status_parsing_is_exact_to_the_nanosecond() -> None:
    parsed = parse_tracker_status({'state': 'waiting', 'plan_start': '47.200000001',
                                   'incarnation': 'ab', 'departed_at': ''})
    assert parsed == TrackerReport('ab', 'waiting', 47_200_000_001, False)
    assert parse_tracker_status({'state': 'stale_odom', 'departed_at': '3.5'}).departed


# --- the state machine (hypothesis) ------------------------------------------------------

class Tracker:
    """The robot's real tracker: follows the protocol of tracker.py."""

    def __init__(self, incarnation: str) -> None:
        self.incarnation = incarnation
        self.alive = True
        self.plan: Optional[Grant] = None      # the grant it follows
        self.departed_at: Optional[float] = None
        self.missed = False
        self.arrived = False


class ProtocolMachine(RuleBasedStateMachine):
    """Random interleavings against the grant book; truth is kept beside it."""

    def __init__(self) -> None:
        super().__init__()
        self.directory = tempfile.TemporaryDirectory()
        self.state_path = FilePath(self.directory.name) / 'state.json'
        self.data = fleet()
        self.book = GrantBook.from_delays(self.data, 'exact', self.state_path,
                                          clock_guard=True)
        self.now = 0.0
        self.steady = 0.0
        self.trackers: dict[str, Tracker] = {}
        self.counter = 0
        self.rogues: dict[str, int] = {r: 0 for r in self.data.robots}
        self.held: set[str] = set()
        # robot -> (sequence of the grant it truly drives on, departure time)
        self.moving_grant: dict[str, tuple[int, float]] = {}

    def teardown(self) -> None:
        self.directory.cleanup()

    def _new_tracker(self, robot: str) -> Tracker:
        self.counter += 1
        tracker = Tracker(f'{robot}-{self.counter}')
        tracker.plan = self.book.grant_of(robot)       # the latched plan
        self.trackers[robot] = tracker
        return tracker

    @initialize()
    def start_trackers(self) -> None:
        for robot in self.data.robots:
            self._new_tracker(robot)

    def _publishers(self, robot: str) -> int:
        tracker = self.trackers.get(robot)
        return int(tracker is not None and tracker.alive) + self.rogues[robot]

    def _request(self, robot: str, now: float, by_tracker: bool) -> None:
        self.book.set_publishers(robot, self._publishers(robot))
        before = self.book.grants()
        try:
            outcome = self.book.request(robot, now, held=robot in self.held,
                                        steady=self.steady)
        except (RobotMovingError, ClockJumpError, DuplicateTrackerError,
                DepartureHeldError):
            assert self.book.grants() == before              # a refusal changes nothing
            return
        except Exception as error:  # noqa: BLE001 - infeasible starts cannot occur here
            raise AssertionError(f'unexpected {error!r}') from error
        if outcome.new:
            assert robot not in self.held
        self._deliver_plan(robot)

    def _deliver_plan(self, robot: str) -> None:
        """Deliver a new grant to the tracker (latched plan): it resets its reference."""
        tracker = self.trackers[robot]
        grant = self.book.grant_of(robot)
        if tracker.alive and grant is not None and grant != tracker.plan:
            tracker.plan, tracker.departed_at = grant, None
            tracker.missed = tracker.arrived = False

    def _report(self, robot: str, delivered: bool) -> None:
        tracker = self.trackers[robot]
        if not tracker.alive:
            return
        plan = tracker.plan
        if plan is None:
            state = 'waiting'
        elif tracker.arrived:
            state = 'arrived'
        elif tracker.departed_at is not None:
            state = 'tracking'
        elif tracker.missed:
            state = 'missed_departure'
        else:
            state = 'waiting'
        if delivered:
            self.book.set_publishers(robot, self._publishers(robot))
            self.book.report(robot, TrackerReport(
                tracker.incarnation, state, None if plan is None else ns(plan.start_time),
                tracker.departed_at is not None), self.now, steady=self.steady)

    @rule(dt=st.sampled_from([0.0, 0.3, 0.9, 1.1, 5.0, 20.0, 45.0, 99.0]),
          steady_only=st.booleans())
    def advance(self, dt: float, steady_only: bool) -> None:
        if not steady_only:
            self.now += dt
        self.steady += dt

    @rule(robot=st.sampled_from(['a', 'b', 'c']), delivered=st.booleans())
    def tracker_step(self, robot: str, delivered: bool) -> None:
        """One control step of the real tracker, its status, and its missed request."""
        tracker = self.trackers[robot]
        if not tracker.alive or tracker.plan is None:
            return
        plan = tracker.plan
        tau = self.now - plan.start_time
        if tracker.departed_at is None and not tracker.missed and tau >= 0:
            if tau <= TOLERANCE:
                tracker.departed_at = self.now
                self.moving_grant[robot] = (plan.sequence, self.now)
            else:
                tracker.missed = True
        if tracker.departed_at is not None and \
                self.now >= tracker.departed_at + self.data.trajectories[robot].duration:
            tracker.arrived = True
            self.moving_grant.pop(robot, None)
        self._report(robot, delivered)
        if tracker.missed:
            self._request(robot, self.now, by_tracker=True)

    @rule(robot=st.sampled_from(['a', 'b', 'c']))
    def tracker_asks(self, robot: str) -> None:
        """Ask for a first start from the tracker (no plan yet, or it has arrived)."""
        tracker = self.trackers[robot]
        if tracker.alive and (tracker.plan is None or tracker.arrived):
            self._request(robot, self.now, by_tracker=True)

    @rule(robot=st.sampled_from(['a', 'b', 'c']), back=st.sampled_from([0.0, 0.5, 30.0]))
    def intruder_request(self, robot: str, back: float) -> None:
        """Anyone calls request_start, possibly with a clock that reads earlier."""
        self._request(robot, max(self.now - back, 0.0), by_tracker=False)

    @rule(robot=st.sampled_from(['a', 'b', 'c']),
          state=st.sampled_from(['waiting', 'tracking', 'arrived', 'missed_departure',
                                 'stale_odom']),
          names_plan=st.booleans(), departed=st.booleans())
    def forged_report(self, robot: str, state: str, names_plan: bool, departed: bool) -> None:
        """Report anything from a second tracker in the namespace."""
        if not self.rogues[robot]:
            return
        grant = self.book.grant_of(robot)
        start = grant.start_time if grant is not None and names_plan else None
        self.book.set_publishers(robot, self._publishers(robot))
        self.book.report(robot, report(f'rogue-{robot}', state, start, departed), self.now,
                         steady=self.steady)

    @rule(robot=st.sampled_from(['a', 'b', 'c']), start=st.booleans())
    def second_tracker(self, robot: str, start: bool) -> None:
        self.rogues[robot] = 1 if start else 0

    @rule(robot=st.sampled_from(['a', 'b', 'c']))
    def kill_tracker(self, robot: str) -> None:
        """Kill the tracker (kill -9): the robot stops where it is (no more commands)."""
        self.trackers[robot].alive = False
        self.moving_grant.pop(robot, None)

    @precondition(lambda self: any(not t.alive for t in self.trackers.values()))
    @rule(robot=st.sampled_from(['a', 'b', 'c']))
    def restart_tracker(self, robot: str) -> None:
        if not self.trackers[robot].alive:
            tracker = self._new_tracker(robot)
            if tracker.plan is not None and self.now > tracker.plan.start_time + TOLERANCE:
                tracker.missed = True             # it never departs on an old plan

    @rule(robots=st.sets(st.sampled_from(['a', 'b', 'c'])))
    def hold(self, robots: set[str]) -> None:
        self.held = set(robots)

    @rule()
    def restart_coordinator(self) -> None:
        """Kill and restart the coordinator: the book is reloaded from the state file."""
        self.book = GrantBook.from_delays(self.data, 'exact', self.state_path,
                                          clock_guard=True)

    @invariant()
    def moving_robots_keep_their_grant(self) -> None:
        for robot, (sequence, departed_at) in self.moving_grant.items():
            if self.now >= departed_at + self.data.trajectories[robot].duration:
                continue                          # arrived (its tracker may not know yet)
            grant = self.book.grant_of(robot)
            assert grant is not None and grant.sequence == sequence, \
                f'{robot} drives on grant #{sequence} but the book holds {grant}'
            assert self.book.possibly_moving(grant, self.now)

    @invariant()
    def no_two_counting_grants_inside_a_window(self) -> None:
        at = max(self.now, self.book.latest_time)
        counting = [g for g in self.book.grants().values() if self.book.counts(g, at)]
        assert not pairs_inside_windows(self.data, counting)


ProtocolMachine.TestCase.settings = settings(
    max_examples=150, stateful_step_count=40, deadline=None, derandomize=True,
    suppress_health_check=[HealthCheck.too_slow])
test_protocol_state_machine = pytest.mark.pure(ProtocolMachine.TestCase)


@pytest.mark.pure
def test_the_search_finds_the_issue_counterexample_without_the_rule(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """
    The search is not vacuous: with the old rule it finds a replaced grant.

    The old rule took every late request of a robot that had not arrived for a missed
    departure; here every grant without an acknowledged departure is taken as missed.
    """
    from hypothesis.stateful import run_state_machine_as_test
    original = GrantBook._motion_of

    def old_rule(self: GrantBook, grant: Grant) -> Any:
        motion = original(self, grant)
        return type(motion)(motion.sequence, motion.incarnation, motion.departed,
                            motion.arrived, not motion.departed, motion.tracking)
    monkeypatch.setattr(GrantBook, '_motion_of', old_rule)
    with pytest.raises(AssertionError):
        run_state_machine_as_test(ProtocolMachine, settings=settings(
            max_examples=150, stateful_step_count=40, deadline=None, derandomize=True,
            suppress_health_check=[HealthCheck.too_slow], print_blob=False,
            report_multiple_bugs=False))


@pytest.mark.pure
def test_the_state_machine_reaches_the_interesting_paths() -> None:
    """Coverage guard of the search: refusals, re-grants, restarts happen in the run."""
    machine = ProtocolMachine()
    try:
        machine.start_trackers()
        machine.tracker_asks('a')
        machine.advance(0.9, False)
        machine.tracker_step('a', True)                 # departs
        assert machine.moving_grant == {'a': (1, 0.9)}
        machine.intruder_request('a', 0.0)              # within tolerance: same grant
        machine.advance(5.0, False)
        machine.intruder_request('a', 0.0)              # refused: robot_moving
        machine.restart_coordinator()
        machine.intruder_request('a', 0.0)
        machine.moving_robots_keep_their_grant()
        machine.advance(1000.0 - 5.9, False)
        machine.tracker_step('a', True)                 # arrived
        assert machine.book.request('a', machine.now, steady=0.0).new
    finally:
        machine.teardown()


# --- state file ---------------------------------------------------------------------------

@pytest.mark.pure
def test_state_file_directory_must_exist_and_symlinks_are_refused(tmp_path: FilePath) -> None:
    data = fleet()
    with pytest.raises(InputError, match='does not exist \\(it is not created\\)'):
        GrantBook.from_delays(data, 'exact', tmp_path / 'absent' / 'dir' / 'state.json')
    assert not (tmp_path / 'absent').exists()
    target = tmp_path / 'real.json'
    GrantBook.from_delays(data, 'exact', target).request('a', 0.0)
    link = tmp_path / 'link.json'
    link.symlink_to(target)
    with pytest.raises(InputError, match='symbolic link'):
        GrantBook.from_delays(data, 'exact', link)
    locked = tmp_path / 'locked'
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):
            pytest.skip('running as a user who may write anywhere')
        with pytest.raises(InputError, match='is not writable'):
            GrantBook.from_delays(data, 'exact', locked / 'state.json')
    finally:
        locked.chmod(0o700)


@pytest.mark.pure
def test_state_file_that_became_a_symlink_is_not_replaced(tmp_path: FilePath) -> None:
    data = fleet()
    path = tmp_path / 'state.json'
    book = GrantBook.from_delays(data, 'exact', path)
    target = tmp_path / 'elsewhere.json'
    target.write_text(path.read_text())
    path.unlink()
    path.symlink_to(target)
    with pytest.raises(Exception, match='symbolic link'):
        book.request('a', 0.0)
    assert path.is_symlink() and book.grant_of('a') is None


def write_state(path: FilePath, data: DelaysData, grants: list[Grant]) -> None:
    StateFile(path, data.robots, data.scenario_digest).save(
        {g.robot: g for g in grants}, max(g.sequence for g in grants) + 1)


@pytest.mark.pure
def test_reloaded_grants_inside_a_window_are_refused_naming_the_pair(
        tmp_path: FilePath) -> None:
    """The issue's file: robot2 25 s before robot1, inside (-38.6, -18.3)."""
    data = load_delays(PAPER_DELAYS)
    path = tmp_path / 'state.json'
    write_state(path, data, [Grant('robot1', 1, 100.0, 100.0, 0.0, None, 'exact'),
                             Grant('robot2', 2, 75.0 + 0.0, 75.0, 0.0, None, 'exact')])
    with pytest.raises(InputError, match='later grant was requested first'):
        GrantBook.from_delays(data, 'exact', path)
    write_state(path, data, [Grant('robot1', 1, 100.0, 100.0, 0.0, None, 'exact'),
                             Grant('robot2', 2, 100.0, 125.0, 25.0, None, 'exact')])
    GrantBook.from_delays(data, 'exact', path)          # +25 s: outside (-38.6, -18.3)
    write_state(path, data, [Grant('robot2', 1, 70.0, 75.0, 5.0, None, 'exact'),
                             Grant('robot1', 2, 80.0, 100.0, 20.0, None, 'exact')])
    with pytest.raises(InputError) as error:
        GrantBook.from_delays(data, 'exact', path)
    text = str(error.value)
    assert 'grants robot2 (#1) and robot1 (#2)' in text and 'forbidden window' in text
    assert str(path) in text
    # A pair whose first grant had expired when the second was asked for is admissible.
    write_state(path, data, [Grant('robot2', 1, 0.0, 0.0, 0.0, None, 'exact'),
                             Grant('robot1', 2, 900.0, 900.0, 0.0, None, 'exact')])
    assert len(GrantBook.from_delays(data, 'exact', path).grants()) == 2


@pytest.mark.pure
def test_tracker_flags_survive_a_coordinator_restart(tmp_path: FilePath) -> None:
    path = tmp_path / 'state.json'
    data = fleet()
    book = GrantBook.from_delays(data, 'exact', path, clock_guard=True)
    book.report('a', report('T1', 'waiting', None), 0.0, steady=0.0)
    grant = book.request('a', 0.0, steady=0.0).grant
    assert book.report('a', report('T1', 'tracking', 0.0), 0.1, steady=0.0) == 'changed'
    again = GrantBook.from_delays(data, 'exact', path, clock_guard=True)
    assert again.motion_of(grant).departed and again.possibly_moving(grant, 5000.0)
    with pytest.raises(ClockJumpError):                 # the reloaded clock is at 0 s
        again.request('b', -1.0, steady=0.0)
    document = json.loads(path.read_text())
    document['motion']['a']['sequence'] = 7
    path.write_text(json.dumps(document))
    with pytest.raises(InputError, match="key 'motion.a'"):
        GrantBook.from_delays(data, 'exact', path)


# --- delays file: repeated keys and bounds (pure) ------------------------------------------

def _line(prefix: str, after: str = '') -> str:
    """Return the first line of the shipped delays file that starts with ``prefix``."""
    text = PAPER_DELAYS.read_text()
    start = text.index(after) if after else 0
    return next(line + '\n' for line in text[start:].splitlines() if line.startswith(prefix))


#: The issue's three cases: (anchor line, repeated line, key named in the message).
REPEATS = [
    ('windows', lambda: _line('        robot2: [', '    windows:'),
     '        robot2: [-30.0, -20.0]\n', 'robot2'),
    ('gamma', lambda: _line('    gamma: '), '    gamma: 0.2\n', 'gamma'),
    ('departure_tolerance', lambda: _line('    departure_tolerance: '),
     '    departure_tolerance: 9.0\n', 'departure_tolerance'),
]


def repeated_key_file(tmp_path: FilePath, anchor: str, repeat: str) -> tuple[FilePath, int]:
    """Write the shipped delays file with ``repeat`` inserted after ``anchor``."""
    text = PAPER_DELAYS.read_text()
    assert anchor in text
    edited = text.replace(anchor, anchor + repeat, 1)
    if repeat.strip().startswith('robot2: [-30'):
        # Change the mirror too (robot1 under robot2), so that only the repeat is wrong.
        mirror = _line('        robot1: [', '      robot2:')
        at = edited.index('      robot2:\n')
        edited = edited[:at] + edited[at:].replace(mirror, '        robot1: [20.0, 30.0]\n', 1)
    path = tmp_path / 'repeated.yaml'
    path.write_text(edited)
    first_line = text[:text.index(anchor)].count('\n') + 1
    return path, first_line


@pytest.mark.pure
@pytest.mark.parametrize('key, anchor, repeat, name', REPEATS)
def test_repeated_key_is_refused_naming_the_key_and_both_lines(
        tmp_path: FilePath, key: str, anchor: Any, repeat: str, name: str) -> None:
    path, first = repeated_key_file(tmp_path, anchor(), repeat)
    with pytest.raises(InputError) as error:
        load_delays(path)
    text = str(error.value)
    assert f'duplicate key {name!r} (first at line {first})' in text
    assert f'at line {first + 1},' in text and str(path) in text


@pytest.mark.pure
def test_robot_name_and_fleet_bounds() -> None:
    longest = 'r' * MAX_ROBOT_NAME_LENGTH
    data = fleet({})
    parameters = delays_to_parameters(make_delays({longest: [[0, 0], [4, 0]],
                                                   'b': [[0, 1], [4, 1]]}))
    assert parse_delays(parameters).robots[0] == longest
    too_long = delays_to_parameters(make_delays({longest + 'r': [[0, 0], [4, 0]]}))
    with pytest.raises(InputError, match=f'at most {MAX_ROBOT_NAME_LENGTH} characters'):
        parse_delays(too_long)
    many = delays_to_parameters(make_delays(
        {f'r{k}': [[0, 2.0 * k], [4, 2.0 * k]] for k in range(MAX_ROBOTS + 1)}))
    with pytest.raises(InputError, match=f'at most {MAX_ROBOTS} robots'):
        parse_delays(many)
    assert data.robots == ['a', 'b', 'c']


@pytest.mark.pure
def test_oversized_delays_file_is_refused_before_parsing(tmp_path: FilePath) -> None:
    path = tmp_path / 'big.yaml'
    with open(path, 'w') as handle:            # sparse: nothing would parse in time
        handle.write('/**:\n  ros__parameters:\n    format_version: 1\n')
        handle.truncate(MAX_DELAYS_BYTES + 1)
    with pytest.raises(InputError, match=f'expected at most {MAX_DELAYS_BYTES} bytes'):
        load_delays(path)


# --- the node, in process (domains 140-147) ------------------------------------------------

def status(robot: str, state: str, plan_start: str, incarnation: str,
           departed_at: str = '') -> DiagnosticStatus:
    values = {'state': state, 'plan_start': plan_start, 'incarnation': incarnation,
              'departed_at': departed_at, 'tube_level': 'nan'}
    return DiagnosticStatus(name=robot, hardware_id=robot,
                            values=[KeyValue(key=k, value=v) for k, v in values.items()])


def fleet_file(tmp_path: FilePath,
               tolerance: float = TOLERANCE) -> tuple[DelaysData, FilePath]:
    data = fleet(tolerance=tolerance)
    path = tmp_path / 'delays.yaml'
    write_delays(path, data)
    return data, path


@pytest.mark.ros
def test_node_refuses_a_running_robot_and_regrants_a_proven_missed_departure(
        tmp_path: FilePath) -> None:
    data, path = fleet_file(tmp_path)
    harness = Harness(140)
    try:
        node = coordinator(harness, path, use_sim_time=True)
        clock = SimClock(harness, node)
        client_node = harness.node('adversary')
        tracker = client_node.create_publisher(DiagnosticStatus, '/a/tracker_status', 10)
        hold = client_node.create_publisher(String, '/departure_hold', LATCHED)
        client = client_node.create_client(Trigger, '/a/request_start')
        clock.set(10.0)
        tracker.publish(status('a', 'waiting', '', 'T1'))
        wait_for(lambda: node.book.bound_tracker('a') == 'T1', what='tracker bound')
        first = call(client)
        assert first.success and parse_message(first.message)['start_time'] == '10.000000000'
        clock.set(15.0)
        refused = call(client)
        assert not refused.success
        assert parse_message(refused.message)['error'] == 'robot_moving'
        assert node.book.grant_of('a').sequence == 1
        tracker.publish(status('a', 'missed_departure', '10.000000000', 'T1'))
        wait_for(lambda: node.book.motion_of(node.book.grant_of('a')).missed,
                 what='missed departure heard')
        hold.publish(String(data='a'))
        wait_for(lambda: node.held == {'a'}, what='hold')
        held = call(client)
        assert parse_message(held.message)['error'] == 'departure_held'
        assert node.book.grant_of('a').sequence == 1
        hold.publish(String(data=''))
        wait_for(lambda: not node.held, what='hold lifted')
        renewed = call(client)
        assert renewed.success and parse_message(renewed.message)['sequence'] == '2'
    finally:
        harness.close()


@pytest.mark.ros
def test_node_refuses_requests_while_two_trackers_publish(tmp_path: FilePath) -> None:
    data, path = fleet_file(tmp_path, tolerance=0.0)      # a standing grant is returned
    harness = Harness(141)
    try:
        node = coordinator(harness, path)
        first_node = harness.node('tracker_one')
        second_node = harness.node('tracker_two')
        client = first_node.create_client(Trigger, '/b/request_start')
        granted = call(client)
        assert granted.success
        one = first_node.create_publisher(DiagnosticStatus, '/b/tracker_status', 10)
        two = second_node.create_publisher(DiagnosticStatus, '/b/tracker_status', 10)
        wait_for(lambda: node.count_publishers('/b/tracker_status') == 2, what='discovery')
        one.publish(status('b', 'waiting', '', 'T1'))
        two.publish(status('b', 'missed_departure', '', 'T2'))
        refused = call(client)
        assert parse_message(refused.message)['error'] == 'duplicate_tracker'
        assert node.book.grant_of('b') == node.book.grants()['b']
        assert node.book.grant_of('b').sequence == 1
        second_node.destroy_publisher(two)
        wait_for(lambda: node.count_publishers('/b/tracker_status') == 1, what='undiscovery')
        wait_for(lambda: not node.book.contested('b'), timeout=TRACKER_SILENCE + TIMEOUT,
                 what='second tracker silent for tracker_silence')
        again = call(client)
        assert again.success and parse_message(again.message)['new'] == 'false'
    finally:
        harness.close()


@pytest.mark.ros
def test_node_survives_bad_clock_and_bad_status_messages(tmp_path: FilePath) -> None:
    data, path = fleet_file(tmp_path)
    harness = Harness(142)
    try:
        node = coordinator(harness, path, use_sim_time=True)
        clock = SimClock(harness, node)
        clock.set(20.0)
        raw = harness.node('raw_clock').create_publisher(Clock, '/clock', 10)
        wait_for(lambda: raw.get_subscription_count() > 0, what='/clock matched')
        for sec, kind in ((-1, 'negative'), (-(2 ** 31) + 5, 'negative'), (5, 'backwards')):
            message = Clock()
            message.clock.sec = sec                      # 2^31 + 5 wraps to a negative int32
            count = clock_rejections(node)[kind]

            def refused(message: Clock = message, kind: str = kind, count: int = count) -> bool:
                raw.publish(message)                     # again until discovery is complete
                return clock_rejections(node)[kind] > count
            wait_for(refused, what=f'/clock sec = {sec} refused')
        bad = harness.node('bad_tracker').create_publisher(DiagnosticStatus,
                                                           '/c/tracker_status', 10)
        wait_for(lambda: bad.get_subscription_count() > 0, what='tracker_status matched')
        for values in ({'state': 'tracking', 'plan_start': 'nan'}, {'state': 'x' * 10000}):
            bad.publish(DiagnosticStatus(name='c', values=[
                KeyValue(key=k, value=v) for k, v in values.items()]))
        bad.publish(status('someone_else', 'arrived', '', 'Z'))
        assert node.now() == 20.0
        response = call(harness.node('client').create_client(Trigger, '/c/request_start'))
        assert response.success and parse_message(response.message)['request_time'] == \
            '20.000000000'
        assert node.book.bound_tracker('c') is None
        bad.publish(status('c', 'waiting', '', 'good'))      # after the bad ones, in order
        wait_for(lambda: node.book.bound_tracker('c') == 'good', what='a good status')
    finally:
        harness.close()


@pytest.mark.ros
def test_node_reloaded_clock_ahead_refuses_with_clock_jump(tmp_path: FilePath) -> None:
    """A state file from a clock that was further on: refused until the clock passes it."""
    data, path = fleet_file(tmp_path)
    state = tmp_path / 'state.json'
    write_state(state, data, [Grant('a', 1, 300.0, 300.0, 0.0, None, 'exact')])
    harness = Harness(143)
    try:
        node = coordinator(harness, path, use_sim_time=True, state_file=str(state))
        clock = SimClock(harness, node)
        clock.set(50.0)
        client = harness.node('client').create_client(Trigger, '/b/request_start')
        refused = call(client)
        assert parse_message(refused.message)['error'] == 'clock_jump'
        assert node.book.grants() == {'a': Grant('a', 1, 300.0, 300.0, 0.0, None, 'exact')}
        clock.set(300.0)
        assert call(client).success
    finally:
        harness.close()


@pytest.mark.ros
def test_node_answers_or_refuses_every_request_of_a_burst(tmp_path: FilePath) -> None:
    """600 requests in flight from one client: each gets exactly one answer."""
    from skidsync_ros.nodes import coordinator as module
    data, path = fleet_file(tmp_path, tolerance=0.0)
    harness = Harness(144)
    try:
        coordinator(harness, path)
        client_node = harness.node('burst')
        qos = QoSProfile(depth=1024, reliability=ReliabilityPolicy.RELIABLE)
        clients = [client_node.create_client(Trigger, f'/{r}/request_start', qos_profile=qos)
                   for r in data.robots]
        for client in clients:
            assert client.wait_for_service(timeout_sec=TIMEOUT)
        answers: list[Any] = []
        lock = threading.Lock()

        def done(future: Any) -> None:
            with lock:
                answers.append(future.result())
        futures = [clients[k % 3].call_async(Trigger.Request()) for k in range(600)]
        for future in futures:
            future.add_done_callback(done)
        wait_for(lambda: len(answers) == 600, timeout=120.0, what='600 answers')
        kinds = [parse_message(a.message).get('error', 'granted') for a in answers]
        assert set(kinds) <= {'granted', 'busy'}
        assert kinds.count('granted') >= 3
        print(f'{kinds.count("busy")} busy of 600 (queue {module.PENDING_MAX})')
    finally:
        harness.close()


@pytest.mark.ros
def test_real_tracker_acknowledges_its_departure_and_keeps_its_grant(
        tmp_path: FilePath) -> None:
    """The contract with tracker.py: its departed_at reaches the book; intruders refused."""
    from nav_msgs.msg import Odometry
    from rclpy.parameter import Parameter
    from skidsync_ros.nodes.rosconv import stamp_from_seconds as stamp
    from skidsync_ros.nodes.tracker import TrackerNode
    data, path = fleet_file(tmp_path)
    harness = Harness(146)
    try:
        node = coordinator(harness, path, use_sim_time=True)
        tracker = harness.add(TrackerNode(
            context=harness.context, namespace='a',
            cli_args=['--ros-args', '--params-file', str(path)],
            parameter_overrides=[Parameter('use_sim_time', value=True)]))
        clock = SimClock(harness, node)
        tester = harness.node('tester')
        odom = tester.create_publisher(Odometry, '/a/odom', 10)
        wait_for(lambda: odom.get_subscription_count() > 0, what='odometry matched')

        def step(t: float) -> None:
            clock.set(t)
            message = Odometry()
            message.header.stamp = stamp(t)
            message.pose.pose.orientation.w = 1.0
            odom.publish(message)
        step(10.0)
        wait_for(lambda: node.book.bound_tracker('a') == tracker.incarnation,
                 what='the tracker bound')
        client = tester.create_client(Trigger, '/a/request_start')
        granted = call(client)
        assert granted.success and parse_message(granted.message)['start_time'] == \
            '10.000000000'
        grant = node.book.grant_of('a')
        wait_for(lambda: tracker._controller.start_time == 10.0, what='plan received')
        step(10.1)                                   # the tracker departs here
        wait_for(lambda: node.book.motion_of(grant).departed
                 and node.book.motion_of(grant).tracking, what='departure acknowledged')
        step(12.0)
        refused = call(client)
        assert parse_message(refused.message)['error'] == 'robot_moving'
        assert node.book.grant_of('a') == grant
        assert node.book.possibly_moving(grant, 5000.0)
    finally:
        harness.close()


@pytest.mark.ros
@pytest.mark.parametrize('limit, value', [('PENDING_MAX', 0), ('ANSWER_DEADLINE', -1.0)])
def test_saturated_coordinator_refuses_with_busy_and_grants_nothing(
        tmp_path: FilePath, monkeypatch: pytest.MonkeyPatch, limit: str, value: Any) -> None:
    """A full queue, or a request not reached within the deadline: error=busy."""
    from skidsync_ros.nodes import coordinator as module
    monkeypatch.setattr(module, limit, value)
    data, path = fleet_file(tmp_path)
    harness = Harness(145)
    try:
        node = coordinator(harness, path)
        client = harness.node('client').create_client(Trigger, '/a/request_start')
        for _ in range(3):
            response = call(client)
            assert not response.success
            assert parse_message(response.message)['error'] == 'busy'
        assert node.book.grants() == {} and node.queued() == 0
    finally:
        harness.close()


# --- coordinator processes: start-up refusals (domains 148-149) ----------------------------

def run_coordinator(delays: FilePath, *extra: str, domain: int = 148) -> tuple[int, str]:
    process = coordinator_process(delays, domain, *extra)
    try:
        _, stderr = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            process.kill()
    return process.returncode, stderr


def one_error(stderr: str) -> str:
    assert 'Traceback' not in stderr, stderr
    errors = [line for line in stderr.splitlines() if '[ERROR]' in line]
    assert len(errors) == 1, stderr
    return errors[0]


@pytest.mark.multiprocess
@pytest.mark.parametrize('case', ['repeated_windows', 'junk', 'sim_time', 'state_dir',
                                  'state_symlink', 'oversized'])
def test_start_up_refusals_exit_2_with_one_line(tmp_path: FilePath, case: str) -> None:
    delays, extra = PAPER_DELAYS, []
    if case == 'repeated_windows':
        delays, _ = repeated_key_file(tmp_path, REPEATS[0][1](), REPEATS[0][2])
        expected = "duplicate key 'robot2'"
    elif case == 'junk':
        junk = tmp_path / 'junk.yaml'
        junk.write_text('/**:\n  ros__parameters:\n    junk: [[[1]]]\n')
        extra = ['--params-file', str(junk)]
        expected = "unknown parameter 'junk'"
    elif case == 'sim_time':
        extra = ['-p', 'use_sim_time:=notabool']
        expected = 'use_sim_time'
    elif case == 'state_dir':
        extra = ['-p', f'state_file:={tmp_path}/absent/dir/state.json']
        expected = 'does not exist (it is not created)'
    elif case == 'state_symlink':
        (tmp_path / 'target.json').write_text('')
        (tmp_path / 'link.json').symlink_to(tmp_path / 'target.json')
        extra = ['-p', f'state_file:={tmp_path}/link.json']
        expected = 'symbolic link'
    else:
        delays = tmp_path / 'big.yaml'
        delays.write_text(PAPER_DELAYS.read_text() + '#' * MAX_DELAYS_BYTES + '\n')
        expected = f'expected at most {MAX_DELAYS_BYTES} bytes'
    code, stderr = run_coordinator(delays, *extra)
    assert code == 2, stderr
    assert expected in one_error(stderr)
    assert not (tmp_path / 'absent').exists()


@pytest.mark.multiprocess
def test_sigint_during_start_up_ends_the_process(tmp_path: FilePath) -> None:
    """SIGINT while a large delays file is being read: the process ends, no traceback."""
    windows = {(f'r{i}', f'r{j}'): [(-5.0 - i, 5.0 + j)] for i in range(60)
               for j in range(i + 1, 60)}
    data = make_delays({f'r{k}': [[0, 2.0 * k], [20, 2.0 * k]] for k in range(60)},
                       windows=windows)
    delays = tmp_path / 'delays.yaml'
    write_delays(delays, data)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_DOMAIN_ID='149')
    process = subprocess.Popen(
        [sys.executable, '-c', 'from skidsync_ros.nodes.coordinator import main\n'
         'print("up", flush=True)\nmain()', '--ros-args',
         '--params-file', str(delays)], env=env, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    try:
        assert process.stdout.readline().strip() == 'up'
        time.sleep(0.3)                 # in rclpy.init or the node's start-up (seconds)
        process.send_signal(signal.SIGINT)
        _, stderr = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, stderr
    assert 'Traceback' not in stderr, stderr
    print('stopped during start-up' if 'coordinating' not in stderr else 'stopped spinning')
