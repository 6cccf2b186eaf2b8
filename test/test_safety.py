"""Tests of the monitor's pure safety logic (core/online/safety.py): faults, stop and hold sets."""

from __future__ import annotations

import math
import random
from typing import Optional

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest

from support.fixtures import make_delays
from skidsync_ros.core.io.delays import DelaysData
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.online.safety import (alarm_message, alarm_values, along_track_extent,
                                             could_meet, decide, DEPARTED_STATES, distance_faults,
                                             Fault, InputWatchdog, meeting_graph,
                                             parse_tracker_status, SafetyDecision,
                                             SafetySupervisor, TrackerBinding, TrackerReport,
                                             tracker_faults, TRACKER_STATES)

PROPERTY = settings(max_examples=150, deadline=None, derandomize=True, database=None)
WAYPOINTS = {'robot1': [[0.0, 0.0], [4.0, 0.0]],
             'robot2': [[0.0, 3.0], [4.0, 3.0]],
             'robot3': [[10.0, 0.0], [10.0, 4.0]],
             'robot4': [[10.0, 6.0], [12.0, 6.0]]}
# robot1-robot2 and robot2-robot4 conflict; robot3 conflicts with nobody.
WINDOWS = {('robot1', 'robot2'): [(-3.0, 3.0)], ('robot2', 'robot4'): [(5.0, 9.0)]}
ROBOTS = list(WAYPOINTS)


def fleet() -> DelaysData:
    data = make_delays(WAYPOINTS, windows=WINDOWS)
    data.tube_levels['robot1'] = np.array([[0.0, 4.0], [2.0, 1.0]])
    return data


def report(state: str = 'tracking', level: int = 0, tube_level: float = 0.5,
           lag: float = 0.0, tau: float = 3.0) -> TrackerReport:
    return TrackerReport(state, level, tube_level, lag, tau)


# ---------------------------------------------------------------- who could meet whom

def test_meeting_graph_follows_the_windows() -> None:
    graph = meeting_graph(fleet())
    assert graph == {'robot1': ('robot2',), 'robot2': ('robot1', 'robot4'),
                     'robot3': (), 'robot4': ('robot2',)}


def test_could_meet_neighbours_and_component() -> None:
    graph = meeting_graph(fleet())
    assert could_meet(graph, ['robot1']) == {'robot2'}
    assert could_meet(graph, ['robot1'], 'component') == {'robot2', 'robot4'}
    assert could_meet(graph, ['robot3'], 'component') == set()
    assert could_meet(graph, ['robot1', 'robot2']) == {'robot4'}
    with pytest.raises(InputError, match='stop_scope'):
        could_meet(graph, ['robot1'], 'all')
    with pytest.raises(InputError, match='robot9'):
        could_meet(graph, ['robot9'])


@st.composite
def random_graphs(draw: st.DrawFn) -> tuple[DelaysData, list[tuple[str, str]]]:
    count = draw(st.integers(2, 6))
    names = [f'r{k}' for k in range(count)]
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    chosen = draw(st.lists(st.sampled_from(pairs), unique=True, max_size=len(pairs)))
    windows = {}
    for first, second in chosen:
        lo = draw(st.floats(-50.0, 50.0))
        windows[(first, second)] = [(lo, lo + draw(st.floats(0.5, 20.0)))]
    waypoints = {name: [[0.0, 2.0 * k], [3.0, 2.0 * k]] for k, name in enumerate(names)}
    return make_delays(waypoints, windows=windows), chosen


@PROPERTY
@given(random_graphs(), st.data())
def test_graph_is_symmetric_and_component_is_closed(case, data) -> None:
    delays, chosen = case
    graph = meeting_graph(delays)
    edges = {frozenset(pair) for pair in chosen}
    for robot, others in graph.items():
        assert robot not in others
        for other in delays.robots:
            assert (other in others) == (frozenset((robot, other)) in edges)
            assert (other in others) == (robot in graph[other])
    start = data.draw(st.lists(st.sampled_from(delays.robots), min_size=1, unique=True))
    near = could_meet(graph, start)
    component = could_meet(graph, start, 'component')
    assert near <= component and not (component & set(start))
    reached = component | set(start)
    assert all(set(graph[robot]) <= reached for robot in reached)   # nothing leaves it


# ---------------------------------------------------------------- tracker status

def test_along_track_extent_uses_the_level_schedule() -> None:
    data = fleet()
    # xy[0, 0] = 0.2 ** 2, margin 0.05; robot1's level is 4 for tau < 2 s, then 1.
    assert along_track_extent(data, 'robot1', 1.0) == pytest.approx(2 * 0.2 + 0.05)
    assert along_track_extent(data, 'robot1', 2.0) == pytest.approx(0.2 + 0.05)
    assert along_track_extent(data, 'robot2', -5.0) == pytest.approx(0.25)


def test_parse_tracker_status() -> None:
    parsed = parse_tracker_status(1, {'state': 'tracking', 'tube_level': '0.25',
                                      'progress_lag': '-0.01', 'tau': '3.5', 'segment': '0'})
    assert parsed == TrackerReport('tracking', 1, 0.25, -0.01, 3.5) and parsed.departed
    empty = parse_tracker_status(0, {'tube_level': 'nan', 'tau': 'soon'})
    assert empty.state == '' and not empty.departed
    assert all(math.isnan(v) for v in (empty.tube_level, empty.progress_lag, empty.tau))


@pytest.mark.parametrize('status, tube_level, expected', [
    (report(), math.nan, []),
    (report(tube_level=1.2), math.nan, ['tube_violation']),
    (report(tube_level=0.9), 1.3, ['tube_violation']),        # the latest level wins
    (report(tube_level=1.3), 0.9, []),
    (report(state='arrived', tube_level=1.5, tau=30.0), math.nan, ['tube_violation']),
    (report(lag=0.26), math.nan, ['progress_lag']),            # extent 0.25 m at level 1
    (report(lag=0.25), math.nan, []),
    (report(lag=-0.4), math.nan, []),                          # ahead: the level catches it
    (report(state='waiting', tube_level=4.0, lag=0.5), 4.0, []),
    (report(state='missed_departure', tube_level=9.0), math.nan, []),
    (report(state='stale_odom', level=1, tube_level=math.nan), math.nan, ['stale_odom']),
    (report(level=2), math.nan, ['tracker_fault']),
    (report(state='waiting', level=3), math.nan, ['tracker_fault']),
    (report(state='flying'), math.nan, ['tracker_fault']),
    (report(tube_level=math.nan), math.nan, ['tracker_fault']),
    (report(lag=math.nan), math.nan, ['tracker_fault']),
])
def test_tracker_faults(status: TrackerReport, tube_level: float,
                        expected: list[str]) -> None:
    faults = tracker_faults(fleet(), 'robot2', status, tube_level)
    assert [f.reason for f in faults] == expected
    assert all(f.robots == ('robot2',) and f.subject == 'robot2' for f in faults)


@PROPERTY
@given(st.sampled_from(TRACKER_STATES), st.floats(0.0, 5.0), st.floats(-1.0, 1.0),
       st.floats(-5.0, 40.0))
def test_tube_and_lag_faults_exactly_when_departed_beyond_the_tube(
        state: str, level: float, lag: float, tau: float) -> None:
    data = fleet()
    reasons = {f.reason for f in tracker_faults(data, 'robot1', report(state, 0, level, lag,
                                                                       tau))}
    departed = state in DEPARTED_STATES
    assert ('tube_violation' in reasons) == (departed and level > 1.0)
    assert ('progress_lag' in reasons) == (departed and lag > along_track_extent(
        data, 'robot1', tau))
    assert ('stale_odom' in reasons) == (state == 'stale_odom')
    assert 'tracker_fault' not in reasons


def test_tube_level_limit() -> None:
    data = fleet()
    status = report(tube_level=1.04)
    assert [f.reason for f in tracker_faults(data, 'robot2', status)] == ['tube_violation']
    assert tracker_faults(data, 'robot2', status, level_limit=1.05) == []
    [fault] = tracker_faults(data, 'robot2', report(tube_level=1.2), level_limit=1.05)
    assert fault.limit == 1.05 and fault.describe() == 'tube_violation robot2 (level 1.2 > 1.05)'
    supervisor = SafetySupervisor(data, tube_level_limit=1.05)
    supervisor.update_status('robot2', status)
    assert not supervisor.decision().alarm
    supervisor.tube_level_limit = 1.0
    assert supervisor.decision().reasons == ('tube_violation',)
    for bad in (0.99, math.nan, math.inf):
        with pytest.raises(InputError, match='tube_level_limit'):
            supervisor.tube_level_limit = bad


def test_distance_faults_are_strict() -> None:
    pairs = [('robot1', 'robot2'), ('robot1', 'robot3'), ('robot2', 'robot3')]
    faults = distance_faults(pairs, [0.86, 0.8601, 0.2], 0.8602)
    assert [(f.subject, f.robots) for f in faults] == [
        ('robot1-robot2', ('robot1', 'robot2')), ('robot1-robot3', ('robot1', 'robot3')),
        ('robot2-robot3', ('robot2', 'robot3'))]
    assert distance_faults(pairs, [0.8602, 5.0, 1.0], 0.8602) == []
    with pytest.raises(InputError, match='one distance per pair'):
        distance_faults(pairs, [1.0], 0.8602)


def test_distance_faults_of_a_mixed_fleet_use_each_pair_distance() -> None:
    """gamma_i + gamma_j per pair: 0.95 m is a fault for a large pair, not for a small one."""
    gammas = {'robot1': 0.43, 'robot2': 0.57, 'robot3': 0.43}
    pairs = [('robot1', 'robot2'), ('robot1', 'robot3'), ('robot2', 'robot3')]
    faults = distance_faults(pairs, [0.95, 0.95, 1.0],
                             lambda a, b: gammas[a] + gammas[b])
    assert [(f.subject, f.value, f.limit) for f in faults] == [
        ('robot1-robot2', 0.95, 1.0)]


# ---------------------------------------------------------------- decisions

def test_decide_distance_stops_the_pair_and_holds_their_neighbours() -> None:
    graph = meeting_graph(fleet())
    decision = decide(ROBOTS, graph, [Fault('distance', 'robot1-robot3',
                                            ('robot1', 'robot3'), 0.5, 0.86)])
    assert decision.stop == ('robot1', 'robot3')
    assert decision.hold == ('robot1', 'robot2', 'robot3')
    assert decision.alarm and decision.reasons == ('distance',)


def test_decide_tube_violation_stops_the_robot_and_who_could_meet_it() -> None:
    graph = meeting_graph(fleet())
    faults = [Fault('tube_violation', 'robot2', ('robot2',), 1.4, 1.0)]
    decision = decide(ROBOTS, graph, faults)
    assert decision.stop == decision.hold == ('robot1', 'robot2', 'robot4')
    lone = decide(ROBOTS, graph, [Fault('stale_odom', 'robot3', ('robot3',))])
    assert lone.stop == lone.hold == ('robot3',)
    wide = decide(ROBOTS, graph, [Fault('progress_lag', 'robot1', ('robot1',), 0.4, 0.25)],
                  'component')
    assert wide.stop == ('robot1', 'robot2', 'robot4')
    narrow = decide(ROBOTS, graph, [Fault('progress_lag', 'robot1', ('robot1',), 0.4, 0.25)])
    assert narrow.stop == ('robot1', 'robot2')
    assert decide(ROBOTS, graph, []) == SafetyDecision()
    with pytest.raises(InputError, match='robot9'):
        decide(ROBOTS, graph, [Fault('stale_odom', 'robot9', ('robot9',))])


@st.composite
def fault_lists(draw: st.DrawFn, robots: list[str]) -> list[Fault]:
    faults = []
    for _ in range(draw(st.integers(0, 5))):
        if draw(st.booleans()):
            first, second = draw(st.lists(st.sampled_from(robots), min_size=2, max_size=2,
                                          unique=True))
            faults.append(Fault('distance', f'{first}-{second}', (first, second), 0.5,
                                0.86))
        else:
            robot = draw(st.sampled_from(robots))
            reason = draw(st.sampled_from(['tube_violation', 'progress_lag', 'stale_odom',
                                           'tracker_fault', 'tracker_silent', 'pose_stale']))
            faults.append(Fault(reason, robot, (robot,)))
    return faults


@PROPERTY
@given(random_graphs(), st.data(), st.sampled_from(['neighbors', 'component']))
def test_decision_sets(case, data, scope: str) -> None:
    delays, _ = case
    graph = meeting_graph(delays)
    faults = data.draw(fault_lists(delays.robots))
    decision = decide(delays.robots, graph, faults, scope)
    faulty = {robot for fault in faults for robot in fault.robots}
    expected_hold = set(faulty)
    expected_stop = set(faulty)
    for fault in faults:
        expected_hold |= could_meet(graph, fault.robots, scope)
        if fault.reason != 'distance':
            expected_stop |= could_meet(graph, fault.robots, scope)
    assert set(decision.stop) == expected_stop and set(decision.hold) == expected_hold
    assert set(decision.stop) <= set(decision.hold)
    assert list(decision.hold) == [r for r in delays.robots if r in expected_hold]
    assert decision.alarm == bool(faults) and set(decision.faulty) == faulty
    shuffled = list(faults)
    random.Random(7).shuffle(shuffled)
    assert decide(delays.robots, graph, shuffled, scope) == decision


def test_alarm_values_and_message() -> None:
    graph = meeting_graph(fleet())
    decision = decide(ROBOTS, graph, [
        Fault('tube_violation', 'robot1', ('robot1',), 1.25, 1.0),
        Fault('distance', 'robot3-robot4', ('robot3', 'robot4'), 0.5, 0.8602),
        Fault('distance', 'robot1-robot2', ('robot1', 'robot2'), 0.7, 0.8602)])
    values = dict(alarm_values(decision, True))
    assert values['reason'] == 'distance,tube_violation'
    assert values['robots'] == 'robot1,robot2,robot3,robot4'
    assert values['faulty'] == 'robot1,robot2,robot3,robot4'
    assert values['safety_stop'] == 'true' and values['distance'] == '0.5'
    assert values['level'] == '1.25' and values['progress_lag'] == ''
    assert values['distance:robot3-robot4'] == 'distance robot3-robot4 (0.5000 m < 0.8602 m)'
    assert values['tube_violation:robot1'] == 'tube_violation robot1 (level 1.25 > 1)'
    assert alarm_message(decision).startswith('distance robot1-robot2 (0.7000 m')
    assert dict(alarm_values(decision, False))['safety_stop'] == 'false'
    ok = dict(alarm_values(SafetyDecision(), True))
    assert ok['reason'] == ok['robots'] == ok['hold'] == '' and ok['safety_stop'] == 'false'
    assert alarm_message(SafetyDecision()) == 'ok'


# ---------------------------------------------------------------- silence

def test_input_watchdog() -> None:
    watchdog = InputWatchdog(1.0)
    assert watchdog.tick(0.0) == set()                 # nothing watched yet
    watchdog.seen('a')
    watchdog.tick(0.5)
    assert watchdog.tick(1.5) == set()                 # exactly the timeout: not yet
    assert watchdog.tick(1.6) == {'a'}
    watchdog.seen('a')
    assert watchdog.silent == set()                    # cleared at once by a receipt
    assert watchdog.tick(2.0) == set()
    assert watchdog.tick(0.1) == set()                 # clock went back: measure afresh
    assert watchdog.tick(1.0) == set() and watchdog.tick(1.2) == {'a'}
    with pytest.raises(InputError, match='input_timeout'):
        InputWatchdog(0.0)
    with pytest.raises(InputError, match='input_timeout'):
        watchdog.timeout = math.inf


def test_supervisor_sequence() -> None:
    supervisor = SafetySupervisor(fleet(), input_timeout=1.0)
    assert not supervisor.decision().alarm
    supervisor.update_status('robot1', report(tube_level=0.5, tau=3.0))
    assert not supervisor.decision().alarm
    supervisor.update_tube_level('robot1', 1.3)             # the topic, newer than status
    decision = supervisor.decision()
    assert decision.reasons == ('tube_violation',) and decision.stop == ('robot1', 'robot2')
    supervisor.update_status('robot1', report(tube_level=0.8, tau=3.1))
    assert not supervisor.decision().alarm
    supervisor.update_tube_level('robot1', 5.0)
    supervisor.update_status('robot1', report(state='waiting', tube_level=5.0))
    assert not supervisor.decision().alarm                  # not departed: not checked
    supervisor.update_status('robot1', report(tube_level=math.nan))
    assert supervisor.decision().reasons == ('tracker_fault',)   # the old level is gone
    supervisor.update_status('robot1', report(state='arrived', tube_level=0.2, tau=30.0))
    supervisor.tick(10.0)
    supervisor.note_pose('robot3')
    supervisor.tick(10.5)
    supervisor.tick(11.55)
    decision = supervisor.decision()
    assert decision.reasons == ('tracker_silent', 'pose_stale')
    assert decision.stop == ('robot1', 'robot2', 'robot3')
    supervisor.update_status('robot1', report(state='arrived', tube_level=0.2, tau=31.0))
    supervisor.note_pose('robot3')
    assert not supervisor.decision().alarm
    supervisor.update_distances([('robot1', 'robot2'), ('robot3', 'robot4')], [0.3, 2.0])
    assert supervisor.decision().stop == ('robot1', 'robot2')
    supervisor.update_distances([('robot1', 'robot2'), ('robot3', 'robot4')], [0.9, 2.0])
    assert not supervisor.decision().alarm
    supervisor.scope = 'component'
    supervisor.update_status('robot1', report(state='stale_odom', tube_level=math.nan))
    assert supervisor.decision().stop == ('robot1', 'robot2', 'robot4')
    with pytest.raises(InputError, match='robot9'):
        supervisor.update_status('robot9', report())
    with pytest.raises(InputError, match='stop_scope'):
        supervisor.scope = 'everyone'


Event = tuple[str, str, Optional[TrackerReport], float]


@st.composite
def event_lists(draw: st.DrawFn) -> list[Event]:
    events: list[Event] = []
    for _ in range(draw(st.integers(1, 25))):
        robot = draw(st.sampled_from(ROBOTS))
        kind = draw(st.sampled_from(['status', 'level', 'pose']))
        if kind == 'status':
            status = report(draw(st.sampled_from(TRACKER_STATES + ('bogus',))),
                            draw(st.integers(0, 3)),
                            draw(st.sampled_from([math.nan, 0.3, 0.99, 1.01, 3.0])),
                            draw(st.sampled_from([math.nan, -0.1, 0.1, 0.3, 0.6])),
                            draw(st.sampled_from([-1.0, 0.5, 2.5, 40.0])))
            events.append((kind, robot, status, math.nan))
        else:
            events.append((kind, robot, None, draw(st.sampled_from([0.2, 1.0, 1.7]))))
    return events


def replay(events: list[Event]) -> SafetyDecision:
    supervisor = SafetySupervisor(fleet())
    supervisor.tick(0.0)
    for kind, robot, status, value in events:
        if kind == 'status':
            assert status is not None
            supervisor.update_status(robot, status)
        elif kind == 'level':
            supervisor.update_tube_level(robot, value)
        else:
            supervisor.note_pose(robot)
    supervisor.tick(0.5)
    return supervisor.decision()


@PROPERTY
@given(event_lists(), st.integers(0, 2 ** 16))
def test_decision_does_not_depend_on_the_interleaving_of_robots(
        events: list[Event], seed: int) -> None:
    # Keep each robot's own order, interleave the robots at random.
    per_robot = {robot: [e for e in events if e[1] == robot] for robot in ROBOTS}
    rng = random.Random(seed)
    interleaved: list[Event] = []
    while any(per_robot.values()):
        robot = rng.choice([r for r, queue in per_robot.items() if queue])
        interleaved.append(per_robot[robot].pop(0))
    first, second = replay(events), replay(interleaved)
    assert first == second
    assert replay(events + events[-1:]) == first      # repeating the last input is idle


def test_tracker_binding_listens_to_the_first_incarnation() -> None:
    binding = TrackerBinding(silence=1.0)
    assert binding.bound('robot1') is None
    assert binding.accept('robot1', 'a', 0.0) == TrackerBinding.BOUND
    assert binding.accept('robot2', 'b', 0.0) == TrackerBinding.BOUND      # per robot
    assert binding.accept('robot1', 'x', 0.5) == TrackerBinding.IGNORED
    assert binding.accept('robot1', 'a', 0.9) == TrackerBinding.ACCEPTED
    assert binding.accept('robot1', 'x', 1.9) == TrackerBinding.IGNORED    # a heard at 0.9
    assert binding.accept('robot1', 'x', 1.95) == TrackerBinding.REBOUND   # silent > 1 s
    assert binding.bound('robot1') == 'x'
    assert binding.accept('robot1', 'a', 2.0) == TrackerBinding.IGNORED
    # A clock that went back (sim reset) does not make the bound tracker look silent
    # forever: the other incarnation is taken as a restart.
    assert binding.accept('robot1', 'y', 0.5) == TrackerBinding.REBOUND


@given(st.lists(st.tuples(st.sampled_from(['a', 'b', 'c']),
                          st.floats(min_value=0.0, max_value=0.9)), min_size=1, max_size=40))
@PROPERTY
def test_tracker_binding_never_switches_while_the_bound_one_talks(reports) -> None:
    """With gaps below the silence, every report of another incarnation is ignored."""
    binding = TrackerBinding(silence=1.0)
    now = 0.0
    first = reports[0][0]
    for incarnation, gap in reports:
        now += gap
        outcome = binding.accept('robot1', incarnation, now)
        assert binding.bound('robot1') == first
        assert outcome in ((TrackerBinding.BOUND, TrackerBinding.ACCEPTED)
                           if incarnation == first else (TrackerBinding.IGNORED,))
        binding.accept('robot1', first, now)                 # the bound one keeps talking
