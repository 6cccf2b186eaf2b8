"""
Tests of the coordinator node over real rclpy services and topics.

In-process tests put the coordinator and a client node in one rclpy Context (own domain id)
spun by a Single- or MultiThreadedExecutor in a background thread
(``support.coordinator_harness``); sim time through /clock
sets every request time exactly. One test runs the coordinator in its own process and
calls it over DDS. Domain ids: ``DOMAIN_RANGES`` in test/support/ros_harness.py.
"""

from __future__ import annotations

import math
from pathlib import Path as FilePath

from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Path
import numpy as np
import pytest
from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger

from skidsync_ros.core.io.delays import DelaysData, write_delays
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.online.grants import parse_message, StateFile
from skidsync_ros.core.online.scheduler import earliest_start_rule, windows_for_mode
from skidsync_ros.nodes.coordinator import LATCHED

from support.coordinator_harness import (
    call, coordinator, coordinator_process, CoordinatorHarness, SimClock, stop, wait_for)
from support.fixtures import make_delays
from support.ros_harness import domain_id


def random_fleet(seed: int, count: int) -> DelaysData:
    """Robots on 20 m lines (100 s at 0.2 m/s) with seeded random merged windows."""
    rng = np.random.default_rng(seed)
    robots = [f'robot{k + 1}' for k in range(count)]
    windows = {}
    for i in range(count):
        for j in range(i + 1, count):
            if rng.random() < 0.25:
                continue
            raw = sorted((round(c - w, 3), round(c + w, 3))
                         for c, w in zip(rng.uniform(-60, 60, 3), rng.uniform(2, 20, 3)))
            merged = [raw[0]]
            for lo, hi in raw[1:]:
                if lo <= merged[-1][1]:
                    merged[-1] = (merged[-1][0], max(merged[-1][1], hi))
                else:
                    merged.append((lo, hi))
            windows[(robots[i], robots[j])] = merged
    waypoints = {r: [[0.0, 2.0 * k], [20.0, 2.0 * k]] for k, r in enumerate(robots)}
    waypoints[robots[0]] = [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]   # a corner
    return make_delays(waypoints, windows=windows)


@pytest.fixture
def delays_file(tmp_path: FilePath) -> tuple[DelaysData, FilePath]:
    data = random_fleet(7, 5)
    path = tmp_path / 'delays.yaml'
    write_delays(path, data)
    return data, path


@pytest.mark.ros
@pytest.mark.parametrize('mode, seed, executor_type', [
    ('exact', 11, SingleThreadedExecutor),
    ('hull', 12, MultiThreadedExecutor),
    ('exact', 13, MultiThreadedExecutor),
])
def test_service_grants_equal_pure_scheduler(tmp_path: FilePath, mode: str, seed: int,
                                             executor_type: type) -> None:
    """Random request order and sim times: the service answers what the rule computes."""
    data = random_fleet(seed, 5)
    path = tmp_path / 'delays.yaml'
    write_delays(path, data)
    rng = np.random.default_rng(seed)
    order = list(rng.permutation(data.robots))
    times = np.sort(rng.uniform(0.0, 60.0, len(order)).round(3))
    harness = CoordinatorHarness(domain_id(__file__), executor_type)
    try:
        node = coordinator(harness, path, windows_mode=mode, use_sim_time=True)
        clock = SimClock(harness, node)
        client_node = harness.node('test_client')
        windows_of = windows_for_mode(data, mode)
        granted: dict[str, float] = {}
        for robot, t in zip(order, times):
            nanoseconds = clock.set(float(t))
            response = call(client_node.create_client(Trigger, f'/{robot}/request_start'))
            assert response.success, response.message
            fields = parse_message(response.message)
            grant = node.book.grant_of(robot)
            assert grant is not None and grant.request_time == nanoseconds * 1e-9
            expected = earliest_start_rule(grant.request_time, granted, robot, windows_of)
            assert grant.start_time == expected.start_time
            assert fields['request_time'] == f'{grant.request_time:.9f}'
            assert fields['start_time'] == f'{expected.start_time:.9f}'
            assert fields['delay'] == f'{expected.delay:.9f}'
            assert fields['mode'] == mode and fields['new'] == 'true'
            assert fields['binding'] == (grant.binding.robot if grant.binding else 'none')
            granted[robot] = grant.start_time
        assert len({g.sequence for g in node.book.grants().values()}) == len(order)
        assert any(g.binding is not None for g in node.book.grants().values())
    finally:
        harness.close()


@pytest.mark.ros
def test_idempotent_request_and_service_names(delays_file) -> None:
    data, path = delays_file
    harness = CoordinatorHarness(domain_id(__file__))
    try:
        node = coordinator(harness, path)
        client_node = harness.node('test_client')
        expected = {f'/{r}/request_start' for r in data.robots}

        def names() -> set[str]:
            return {name for name, _ in client_node.get_service_names_and_types()
                    if name.endswith('/request_start')}
        wait_for(lambda: names() >= expected, what='request_start services')
        assert names() == expected                       # no service for unknown robots
        assert '/ghost/request_start' not in names()
        client = client_node.create_client(Trigger, '/robot2/request_start')
        first = call(client)
        second = call(client)
        assert first.success and second.success
        a, b = parse_message(first.message), parse_message(second.message)
        assert a['new'] == 'true' and b['new'] == 'false'
        for key in ('request_time', 'start_time', 'delay', 'binding', 'sequence'):
            assert a[key] == b[key]
        assert 'grant unchanged' in second.message
        assert list(node.book.grants()) == ['robot2']
    finally:
        harness.close()


@pytest.mark.ros
def test_latched_plan_and_schedule_reach_late_subscriber(delays_file) -> None:
    data, path = delays_file
    harness = CoordinatorHarness(domain_id(__file__))
    try:
        node = coordinator(harness, path, use_sim_time=True)
        clock = SimClock(harness, node)
        client_node = harness.node('test_client')
        clock.set(5.0)
        assert call(client_node.create_client(Trigger, '/robot1/request_start')).success
        clock.set(6.5)
        assert call(client_node.create_client(Trigger, '/robot3/request_start')).success
        grants = node.book.grants()
        # A subscriber created after the grant still gets the plan (TRANSIENT_LOCAL).
        late = harness.node('late_subscriber')
        plans: dict[str, Path] = {}
        schedules: list[DiagnosticArray] = []
        for robot in ('robot1', 'robot3'):
            late.create_subscription(Path, f'/{robot}/plan',
                                     lambda m, r=robot: plans.__setitem__(r, m), LATCHED)
        late.create_subscription(DiagnosticArray, '/schedule', schedules.append, LATCHED)
        wait_for(lambda: len(plans) == 2 and schedules, what='latched plans and schedule')
        for robot, plan in plans.items():
            grant = grants[robot]
            trajectory = data.trajectories[robot]
            start_ns = int(round(grant.start_time * 1e9))
            assert plan.header.frame_id == 'map'
            assert plan.header.stamp.sec * 10 ** 9 + plan.header.stamp.nanosec == start_ns
            assert len(plan.poses) == len(trajectory.waypoints)
            for k, pose in enumerate(plan.poses):
                stamp_ns = pose.header.stamp.sec * 10 ** 9 + pose.header.stamp.nanosec
                assert stamp_ns == int(round((grant.start_time + trajectory.times[k]) * 1e9))
                assert pose.header.frame_id == 'map'
                assert (pose.pose.position.x, pose.pose.position.y) == tuple(
                    trajectory.waypoints[k])
                q = pose.pose.orientation
                yaw = 2.0 * math.atan2(q.z, q.w)
                heading = trajectory.headings[min(k, len(trajectory.headings) - 1)]
                assert math.isclose(math.remainder(yaw - heading, 2 * math.pi), 0.0,
                                    abs_tol=1e-12)
        assert [pose.pose.orientation.z for pose in plans['robot1'].poses][-1] != 0.0
        status = {s.name: {kv.key: kv.value for kv in s.values} for s in schedules[-1].status}
        assert set(status) == set(data.robots)
        assert status['robot2']['state'] == 'idle' and status['robot2']['start_time'] == ''
        for robot in ('robot1', 'robot3'):
            assert status[robot]['start_time'] == f'{grants[robot].start_time:.9f}'
            assert status[robot]['request_time'] == f'{grants[robot].request_time:.9f}'
            assert status[robot]['state'] == ('waiting' if grants[robot].start_time > 6.5
                                              else 'running')
        # The 1 Hz timer republishes on the node clock with states updated to "now".
        clock.set(500.0)
        wait_for(lambda: {kv.value for s in schedules[-1].status if s.name == 'robot1'
                          for kv in s.values if kv.key == 'state'} == {'done'},
                 what='schedule republished at t = 500 s')
    finally:
        harness.close()


@pytest.mark.ros
def test_parameter_callback_rejects_bad_values(delays_file) -> None:
    _, path = delays_file
    harness = CoordinatorHarness(domain_id(__file__))
    try:
        node = coordinator(harness, path)
        assert node.get_parameter('windows_mode').value == 'exact'
        result = node.set_parameters([Parameter('windows_mode', value='bogus')])[0]
        assert not result.successful and "'exact' or 'hull'" in result.reason
        assert node.book.mode == 'exact' and node.get_parameter('windows_mode').value == 'exact'
        result = node.set_parameters([Parameter('windows_mode', value=3)])[0]
        assert not result.successful
        result = node.set_parameters([Parameter('gamma', value=1.0)])[0]
        assert not result.successful and 'fixed at start-up' in result.reason
        result = node.set_parameters([Parameter('state_file', value='/tmp/x.json')])[0]
        assert not result.successful
        result = node.set_parameters([Parameter('windows_mode', value='hull')])[0]
        assert result.successful and node.book.mode == 'hull'
        descriptor = node.describe_parameter('windows_mode')
        assert 'hull' in descriptor.description and descriptor.additional_constraints
    finally:
        harness.close()


@pytest.mark.ros
def test_unwritable_state_file_refuses_the_grant(delays_file, tmp_path: FilePath) -> None:
    _, path = delays_file
    state = tmp_path / 'state.json'
    harness = CoordinatorHarness(domain_id(__file__))
    try:
        node = coordinator(harness, path, state_file=str(state))
        assert state.exists()
        client = harness.node('test_client').create_client(Trigger, '/robot4/request_start')
        state.unlink()
        state.mkdir()                  # the atomic rename onto a directory fails
        response = call(client)
        assert not response.success
        assert response.message.startswith('error=state_write_failed;')
        assert 'no grant was given' in response.message
        assert node.book.grant_of('robot4') is None
        state.rmdir()
        response = call(client)
        assert response.success and parse_message(response.message)['sequence'] == '1'
        assert StateFile(state, node.data.robots, 'fixture').load()[0]['robot4'] == \
            node.book.grant_of('robot4')
    finally:
        harness.close()


@pytest.mark.ros
def test_bad_parameters_raise_input_error_in_process(delays_file, tmp_path: FilePath) -> None:
    _, path = delays_file
    (tmp_path / 'corrupt.json').write_text('{"format": ')
    harness = CoordinatorHarness(domain_id(__file__))
    try:
        with pytest.raises(InputError, match="got 'bogus'"):
            coordinator(harness, path, windows_mode='bogus')
        with pytest.raises(InputError, match='state file is corrupt'):
            coordinator(harness, path, state_file=str(tmp_path / 'corrupt.json'))
        assert coordinator(harness, path).book.mode == 'exact'   # same name, same context
    finally:
        harness.close()


@pytest.mark.ros
def test_infeasible_request_is_refused_with_reason(tmp_path: FilePath) -> None:
    """An unbounded window (robot1 parked in robot3's way) makes a late start impossible."""
    data = make_delays({'robot1': [[0, 0], [20, 0]], 'robot3': [[10, -10], [10, 10]]},
                       windows={('robot1', 'robot3'): [(-5.0, math.inf)]})
    path = tmp_path / 'delays.yaml'
    write_delays(path, data)
    harness = CoordinatorHarness(domain_id(__file__))
    try:
        node = coordinator(harness, path)
        client_node = harness.node('test_client')
        assert call(client_node.create_client(Trigger, '/robot1/request_start')).success
        response = call(client_node.create_client(Trigger, '/robot3/request_start'))
        assert not response.success
        assert response.message.startswith('error=no_feasible_start; no feasible departure '
                                           'for robot3')
        assert node.book.grant_of('robot3') is None
    finally:
        harness.close()


@pytest.mark.ros
@pytest.mark.multiprocess
def test_coordinator_in_its_own_process(delays_file, tmp_path: FilePath) -> None:
    """Requests over DDS to a separate process; grants checked against the rule."""
    data, path = delays_file
    state = tmp_path / 'state.json'
    domain = domain_id(__file__)
    process = coordinator_process(path, domain, '-p', f'state_file:={state}')
    harness = CoordinatorHarness(domain)
    unanswered = ''
    try:
        client_node = harness.node('remote_client')
        order = ['robot3', 'robot1', 'robot5', 'robot2']
        answers = {}
        for robot in order:
            try:
                response = call(client_node.create_client(Trigger, f'/{robot}/request_start'))
            except AssertionError as error:   # a hang guard: failed below, with the log
                unanswered = str(error)
                break
            assert response.success, response.message
            answers[robot] = parse_message(response.message)
        if not unanswered:
            grants, _ = StateFile(state, data.robots, data.scenario_digest).load()
            granted: dict[str, float] = {}
            windows_of = windows_for_mode(data, 'exact')
            for robot in sorted(order, key=lambda r: grants[r].sequence):
                grant = grants[robot]
                expected = earliest_start_rule(grant.request_time, granted, robot, windows_of)
                assert grant.start_time == expected.start_time
                assert answers[robot]['start_time'] == f'{grant.start_time:.9f}'
                assert answers[robot]['request_time'] == f'{grant.request_time:.9f}'
                granted[robot] = grant.start_time
            assert [grants[r].sequence for r in order] == [1, 2, 3, 4]
    finally:
        harness.close()
        _, stderr = stop(process)
    # With what the coordinator saw (the request taken or not, an answer it could not
    # send): one such timeout was seen in a clean-clone run of the suite.
    assert not unanswered, f'{unanswered}; the coordinator\'s log: {stderr[-3000:]!r}'
    assert process.returncode == 0, stderr
    assert 'grant #1 [exact] robot3' in stderr
    binding_lines = [line for line in stderr.splitlines() if ' waits for ' in line]
    expected_waits = sum(1 for r in order if grants[r].binding is not None)
    assert len(binding_lines) == expected_waits


@pytest.mark.multiprocess
@pytest.mark.parametrize('extra, message', [
    (['-p', 'windows_mode:=bogus'], "windows_mode': expected 'exact' or 'hull', got 'bogus'"),
    (['-p', 'windows_mode:=3'], 'expected a string'),
])
def test_bad_parameters_exit_2(delays_file, extra: list[str], message: str) -> None:
    _, path = delays_file
    process = coordinator_process(path, domain_id(__file__), *extra)
    _, stderr = process.communicate(timeout=30)
    assert process.returncode == 2
    assert message in stderr and 'Traceback' not in stderr
    errors = [line for line in stderr.splitlines() if '[ERROR]' in line]
    assert len(errors) == 1


@pytest.mark.multiprocess
def test_missing_params_file_exits_2(tmp_path: FilePath) -> None:
    process = coordinator_process(tmp_path / 'absent.yaml', domain_id(__file__))
    _, stderr = process.communicate(timeout=30)
    assert process.returncode == 2
    assert "Couldn't parse params file" in stderr and 'Traceback' not in stderr


@pytest.mark.pure
def test_plan_conversions_equal_the_former_local_ones() -> None:
    """The rosconv stamp and quaternion give the plan bit for bit what the node computed."""
    from rclpy.time import Time
    from skidsync_ros.core.common.trajectory import TimedTrajectory
    from skidsync_ros.nodes.coordinator import plan_message
    from skidsync_ros.nodes.rosconv import stamp_from_seconds

    def former_stamp(seconds: float) -> tuple[int, int]:
        message = Time(nanoseconds=int(round(seconds * 1e9))).to_msg()
        return message.sec, message.nanosec

    rng = np.random.default_rng(7)
    times = [0.0, 5e-10, 1.5e-9, 2.5e-9, 1.0, float(np.nextafter(1.0, 0.0)), 1.8e9,
             float(np.nextafter(1.8e9, 2e9)), 2.0 ** 31 - 1.0,
             *rng.uniform(0.0, 1e3, 2000), *rng.uniform(0.0, 2.1e9, 2000),
             *(k * 1e-9 + 0.5e-9 for k in rng.integers(0, 10 ** 12, 500))]
    for t in times:
        converted = stamp_from_seconds(t)
        assert (converted.sec, converted.nanosec) == former_stamp(t), t
    trajectory = TimedTrajectory.from_waypoints(
        np.array([[0.0, 0.0], [3.0, 1.0], [3.0, 5.0], [-2.0, 4.0]]), 0.2)
    for start in (0.0, 47.2, 1.8e9 + 0.123456789):
        plan = plan_message(trajectory, start)
        assert (plan.header.stamp.sec, plan.header.stamp.nanosec) == former_stamp(start)
        for k, pose in enumerate(plan.poses):
            stamp = pose.header.stamp
            assert (stamp.sec, stamp.nanosec) == former_stamp(
                start + float(trajectory.times[k]))
            yaw = float(trajectory.headings[min(k, len(plan.poses) - 2)])
            q = pose.pose.orientation
            assert (q.x, q.y, q.z, q.w) == (0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw))
