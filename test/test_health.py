"""
The /diagnostics status logic (skidsync_ros/core/online/health.py), without ROS.

The levels follow the rule of docs/coordinator.md ("Diagnostics"); the exhaustive tests
enumerate every combination of the conditions and compare with that rule written out
independently, so a condition that stops counting (or counts at the wrong level) fails.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import pytest

from skidsync_ros.core.online.health import (
    CLOCK_MISMATCH, clock_health, ERROR, GrantCounters, grants_health, MODES, monitor_health,
    MonitorCondition, OK, plan_clock_mismatch, SIM_TIME, source_clock_mismatch,
    state_file_health, tracker_health, tracker_mode, TrackerCondition, WALL_TIME, WARN)

pytestmark = pytest.mark.pure

TRACKER = TrackerCondition(state='tracking', tube_level=0.4, tube_schedule=1.5,
                           odom_age=0.0, odom_timeout=1.0, odom_stale=False, odom_fault='',
                           duplicate_of='', plan_start='1.000000000', incarnation='abc')
COUNTERS = GrantCounters(standing_grants=2, grants_given=1, pending_requests=0,
                         queue_depth=3, queue_limit=256, busy_answers=0,
                         clock_guard_drops=0, clock_behind=False, contested=(),
                         clock=SIM_TIME)
MONITOR = MonitorCondition(min_distance=2.0, safety_distance=1.2, rounds=5, alarm=False,
                           alarm_message='ok', reasons=(), stopped=(), held=(),
                           safety_stop=True)


def values(health) -> dict[str, str]:
    return dict(health.values)


# ---------------------------------------------------------------------- tracker

@pytest.mark.parametrize('fault, duplicate, stale, level, state', list(itertools.product(
    ('', 'non_finite_pose'), ('', 'older'), (False, True), (0.3, 1.0, 1.2, math.nan),
    ('waiting', 'tracking', 'arrived', 'missed_departure', 'stale_odom'))))
def test_tracker_level_follows_the_rule(fault: str, duplicate: str, stale: bool,
                                        level: float, state: str) -> None:
    health = tracker_health(dataclasses.replace(
        TRACKER, odom_fault=fault, duplicate_of=duplicate, odom_stale=stale,
        tube_level=level, state=state))
    if fault or duplicate:
        expected = ERROR
    elif stale or level > 1.0 or state == 'missed_departure':
        expected = WARN
    else:
        expected = OK
    assert health.level == expected
    assert values(health)['mode'] in MODES
    if expected == OK:
        assert health.message == state


def test_tracker_messages_and_keys() -> None:
    ok = tracker_health(TRACKER)
    assert (ok.level, ok.message) == (OK, 'tracking')
    assert list(values(ok)) == ['mode', 'state', 'tube_level', 'tube_schedule', 'odom_age_s',
                                'odom_stale', 'odom_timeout_s', 'plan_start', 'incarnation']
    assert values(ok)['tube_level'] == '0.4' and values(ok)['tube_schedule'] == '1.5'
    stale = tracker_health(dataclasses.replace(TRACKER, odom_stale=True, odom_timeout=2.5,
                                               state='stale_odom'))
    assert stale.level == WARN and stale.message == 'no odometry for 2.5 s: holding still'
    assert values(stale)['mode'] == 'fault' and values(stale)['odom_stale'] == 'true'
    both = tracker_health(dataclasses.replace(TRACKER, odom_fault='negative',
                                              duplicate_of='x', tube_level=3.0))
    assert both.level == ERROR
    assert both.message.startswith('bad odometry (negative): holding still; duplicate')
    assert 'tube level' not in both.message                 # only the worst level is named


@pytest.mark.parametrize('state, fault, stale, duplicate, mode', [
    ('waiting', '', False, False, 'waiting'),
    ('missed_departure', '', False, False, 'waiting'),
    ('tracking', '', False, False, 'tracking'),
    ('arrived', '', False, False, 'arrived'),
    ('stale_odom', '', False, False, 'fault'),
    ('tracking', 'negative', False, False, 'fault'),
    ('tracking', '', True, False, 'fault'),
    ('waiting', '', False, True, 'fault'),
])
def test_tracker_mode(state: str, fault: str, stale: bool, duplicate: bool,
                      mode: str) -> None:
    assert tracker_mode(state, fault, stale, duplicate) == mode


# ---------------------------------------------------------------------- clocks

def test_plan_clock_mismatch_bound_is_one_hour_either_way() -> None:
    now = 10 * 10 ** 9
    bound = int(CLOCK_MISMATCH * 1e9)
    for start in (now + bound, now - bound, now):
        assert plan_clock_mismatch(start, now, SIM_TIME) is None
    for start in (now + bound + 1, now - bound - 1):
        assert plan_clock_mismatch(start, now, SIM_TIME) is not None
    text = plan_clock_mismatch(1_800_000_000 * 10 ** 9, now, SIM_TIME)
    assert text is not None and 'apparently wall time' in text
    assert 'sim time (/clock)' in text and '1800000000.000 s' in text and '10.000 s' in text
    text = plan_clock_mismatch(5000 * 10 ** 9, 1_800_000_000 * 10 ** 9, WALL_TIME)
    assert text is not None and 'apparently sim time' in text
    assert 'wall time (use_sim_time false)' in text


def test_source_mismatch_names_both_clocks() -> None:
    assert source_clock_mismatch('', SIM_TIME) is None             # not heard yet
    assert source_clock_mismatch(SIM_TIME, SIM_TIME) is None
    text = source_clock_mismatch(WALL_TIME, SIM_TIME)
    assert text is not None and text.startswith('clock mismatch')
    assert 'coordinator runs on wall time (use_sim_time false)' in text
    assert 'this tracker on sim time (/clock)' in text


@pytest.mark.parametrize('coordinator, start_s, level', [
    ('', None, OK), (SIM_TIME, None, OK), (SIM_TIME, 20.0, OK),
    (WALL_TIME, None, WARN), (SIM_TIME, 1.8e9, WARN), (WALL_TIME, 1.8e9, WARN),
    ('', 1.8e9, WARN),
])
def test_clock_health(coordinator: str, start_s, level: int) -> None:
    start = None if start_s is None else int(start_s * 1e9)
    health = clock_health(SIM_TIME, coordinator, start, 10 * 10 ** 9)
    assert health.level == level
    assert values(health)['clock'] == SIM_TIME
    assert values(health)['coordinator_clock'] == coordinator


# ---------------------------------------------------------------------- coordinator

@pytest.mark.parametrize('busy, drops, behind, contested', list(itertools.product(
    (0, 1), (0, 2), (False, True), ((), ('robot2',)))))
def test_grants_level_follows_the_rule(busy: int, drops: int, behind: bool,
                                       contested: tuple[str, ...]) -> None:
    previous = dataclasses.replace(COUNTERS, busy_answers=5, clock_guard_drops=7)
    now = dataclasses.replace(previous, busy_answers=5 + busy, clock_guard_drops=7 + drops,
                              clock_behind=behind, contested=contested)
    expected = WARN if (busy or drops or behind or contested) else OK
    assert grants_health(now, previous).level == expected
    # The first report counts from start-up: 5 busy answers are news then.
    assert grants_health(now).level == WARN


def test_grants_values_and_message() -> None:
    health = grants_health(COUNTERS, COUNTERS)
    assert (health.level, health.message) == (OK, '2 grants standing, 0 requests pending')
    assert values(health) == {
        'grants': '2', 'grants_given': '1', 'pending_requests': '0', 'queue_depth': '3',
        'queue_limit': '256', 'busy_answers': '0', 'clock_guard_drops': '0',
        'clock_behind': 'false', 'contested': '', 'clock': SIM_TIME}
    busy = grants_health(dataclasses.replace(COUNTERS, busy_answers=3), COUNTERS)
    assert busy.message == '3 requests answered busy since the last report'
    # Once reported, the same count is not news any more.
    assert grants_health(dataclasses.replace(COUNTERS, busy_answers=3),
                         dataclasses.replace(COUNTERS, busy_answers=3)).level == OK


@pytest.mark.parametrize('path, last_write, level', [
    ('', '', OK), ('grants.json', '', OK), ('grants.json', 'ok', OK),
    ('grants.json', 'failed', ERROR)])
def test_state_file_health(path: str, last_write: str, level: int) -> None:
    health = state_file_health(path, last_write, 'disk full' if last_write == 'failed'
                               else '')
    assert health.level == level
    assert values(health)['state_file'] == path
    assert values(health)['last_write_ok'] == ('false' if last_write == 'failed' else 'true')
    if level == ERROR:
        assert health.message == 'last write failed: disk full'
        assert values(health)['last_error'] == 'disk full'


# ---------------------------------------------------------------------- monitor

@pytest.mark.parametrize('distance, alarm, rounds', list(itertools.product(
    (math.nan, 0.5, 1.2, 1.2 - 1e-12, 3.0, math.inf), (False, True), (0, 4))))
def test_monitor_level_follows_the_rule(distance: float, alarm: bool, rounds: int) -> None:
    health = monitor_health(dataclasses.replace(MONITOR, min_distance=distance, alarm=alarm,
                                                alarm_message='tube_violation of robot1',
                                                rounds=rounds))
    if alarm or distance < 1.2:
        expected = ERROR
    elif rounds == 0:
        expected = WARN
    else:
        expected = OK
    assert health.level == expected


def test_monitor_values_and_messages() -> None:
    ok = monitor_health(MONITOR)
    assert ok.level == OK and ok.message == 'minimum distance 2.0000 m >= 2 gamma = 1.2000 m'
    assert values(ok)['margin'] == '0.8' and values(ok)['safety_stop'] == 'true'
    close = monitor_health(dataclasses.replace(MONITOR, min_distance=1.0, alarm=True,
                                               alarm_message='distance robot1-robot2',
                                               reasons=('distance',),
                                               stopped=('robot1', 'robot2'),
                                               held=('robot1', 'robot2')))
    assert close.level == ERROR
    assert close.message == ('distance robot1-robot2; minimum distance 1.0000 m below 2 '
                             'gamma = 1.2000 m')
    assert values(close)['alarms'] == 'distance'
    assert values(close)['stopped'] == values(close)['held'] == 'robot1,robot2'
