"""
Reliability of the coordinator: durable grants across kill -9, refused state files, load.

Every grant is written to the state file before the service answers, so a grant that a
client received is never lost, whatever the moment the coordinator dies. Pure tests of the
state file come first; then the coordinator runs in its own process (own domain id,
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) and is killed with SIGKILL. Domain ids:
``DOMAIN_RANGES`` in test/support/ros_harness.py.
"""

from __future__ import annotations

import json
import os
from pathlib import Path as FilePath
import signal
import subprocess
import sys
import threading
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Path
import numpy as np
import pytest
from std_srvs.srv import Trigger

from skidsync_ros.core.io.delays import DelaysData, write_delays
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.online.grants import (Grant, GrantBook, parse_message, StateFile,
                                             StateWriteError)
from skidsync_ros.core.online.scheduler import Binding, windows_for_mode
from skidsync_ros.nodes.coordinator import LATCHED

from support.coordinator_harness import (
    coordinator_process, CoordinatorHarness, TIMEOUT, wait_for)
from support.fixtures import make_delays
from support.ros_harness import domain_id
from test_coordinator import random_fleet


def pairs_outside_windows(data: DelaysData, grants: dict[str, Grant]) -> None:
    """Every pair of grants is outside its (exact) open windows, start_j - start_i (36)."""
    windows_of = windows_for_mode(data, 'exact')
    for first, a in grants.items():
        for second, b in grants.items():
            if first == second:
                continue
            for lo, hi in windows_of(first, second):
                assert not (a.start_time + lo < b.start_time < a.start_time + hi), \
                    f'{first}/{second}: offset {b.start_time - a.start_time} in ({lo}, {hi})'


# --- state file (pure) ---------------------------------------------------------------------

@pytest.mark.pure
def test_state_round_trip_is_exact(tmp_path: FilePath) -> None:
    robots = ['a', 'b']
    grants = {'a': Grant('a', 1, 0.1, 0.1, 0.0, None, 'exact'),
              'b': Grant('b', 2, 1.0 / 3.0, 12.345678901234, 12.345678901234 - 1.0 / 3.0,
                         Binding('a', (-float('inf'), 12.245678901234), 12.245678901234),
                         'hull')}
    state = StateFile(tmp_path / 's.json', robots, 'digest-1', 'scn')
    state.save(grants, 3)
    assert state.load() == (grants, 3)
    assert not list(tmp_path.glob('.s.json.*'))        # no temporary left behind


@pytest.mark.pure
def test_grant_is_on_disk_before_request_returns(tmp_path: FilePath) -> None:
    data = make_delays({'a': [[0, 0], [20, 0]], 'b': [[0, 1], [20, 1]]},
                       windows={('a', 'b'): [(-5.0, 7.0)]})
    path = tmp_path / 'state.json'
    book = GrantBook.from_delays(data, 'exact', path)
    assert json.loads(path.read_text())['grants'] == {}
    first = book.request('a', 1.0).grant
    assert StateFile(path, data.robots, 'fixture').load()[0] == {'a': first}
    second = book.request('b', 2.0).grant
    reloaded = GrantBook.from_delays(data, 'exact', path)
    assert reloaded.grants() == {'a': first, 'b': second}
    assert reloaded.request('b', 3.0).grant == second           # same grant after reload
    third = reloaded.request('b', 1e6)                           # expired: new grant
    assert third.new and third.grant.sequence == 3


@pytest.mark.pure
def test_failed_write_gives_no_grant(tmp_path: FilePath) -> None:
    data = make_delays({'a': [[0, 0], [20, 0]], 'b': [[0, 1], [20, 1]]})
    directory = tmp_path / 'dir'
    directory.mkdir()                                  # the directory must exist (issue 11)
    book = GrantBook.from_delays(data, 'exact', directory / 'state.json')
    (directory / 'state.json').unlink()
    directory.rmdir()
    directory.write_text('not a directory')           # the parent is now a plain file
    with pytest.raises(StateWriteError, match='cannot write state file'):
        book.request('a', 0.0)
    assert book.grant_of('a') is None
    directory.unlink()
    with pytest.raises(StateWriteError, match='no longer exists'):
        book.request('a', 0.5)                         # a vanished directory is not created
    directory.mkdir()
    assert book.request('a', 1.0).grant.sequence == 1     # nothing was consumed


@pytest.mark.pure
@pytest.mark.parametrize('content, message', [
    ('', 'state file is corrupt: invalid JSON at line 1'),
    ('{"format": "skidsync_ros coordinator state", "format_version": 1, "scen',
     'state file is corrupt: invalid JSON'),
    ('[1, 2]', 'expected a JSON object'),
    ('{"format": "other"}', 'not a coordinator state file'),
    (None, None),
])
def test_corrupt_state_file_is_refused(tmp_path: FilePath, content: Any, message: Any) -> None:
    data = make_delays({'a': [[0, 0], [20, 0]], 'b': [[0, 1], [20, 1]]})
    path = tmp_path / 'state.json'
    if content is None:
        path.write_bytes(b'\xff\xfe\x00garbage')
        message = 'not UTF-8'
    else:
        path.write_text(content)
    with pytest.raises(InputError, match=message) as error:
        GrantBook.from_delays(data, 'exact', path)
    assert str(path) in str(error.value)


def edited_state(tmp_path: FilePath, edit: Any) -> tuple[DelaysData, FilePath]:
    data = make_delays({'a': [[0, 0], [20, 0]], 'b': [[0, 1], [20, 1]]},
                       windows={('a', 'b'): [(-5.0, 7.0)]})
    path = tmp_path / 'state.json'
    book = GrantBook.from_delays(data, 'exact', path)
    book.request('a', 0.0)
    book.request('b', 0.5)
    document = json.loads(path.read_text())
    edit(document)
    path.write_text(json.dumps(document))
    return data, path


@pytest.mark.pure
@pytest.mark.parametrize('edit, message', [
    (lambda d: d.update(scenario_digest='another'), 'belongs to another scenario'),
    (lambda d: d.update(robots=['a', 'c']), 'differ from the delays file robots'),
    (lambda d: d.update(format_version=7), 'expected format_version 1'),
    (lambda d: d['grants']['b'].update(start_time=-1.0), 'start_time >= request_time'),
    (lambda d: d['grants']['b'].update(delay=3.0), 'delay = start_time - request_time'),
    (lambda d: d['grants']['b'].update(sequence=1), 'duplicated'),
    (lambda d: d.update(next_sequence=2), 'not below next_sequence'),
    (lambda d: d['grants']['b'].update(mode='fast'), "expected one of \\['exact', 'hull'\\]"),
    (lambda d: d['grants'].update(z={}), 'robot not in the delays file'),
    (lambda d: d['grants']['b'].update(request_time='soon'), 'expected a finite number'),
])
def test_inconsistent_state_file_is_refused(tmp_path: FilePath, edit: Any,
                                            message: str) -> None:
    data, path = edited_state(tmp_path, edit)
    with pytest.raises(InputError, match=message):
        GrantBook.from_delays(data, 'exact', path)


# --- the coordinator process killed with SIGKILL ---------------------------------------------

class Incarnation:
    """One run of the coordinator process and a fresh client context talking to it."""

    def __init__(self, delays: FilePath, state: FilePath, domain: int) -> None:
        self.process = coordinator_process(delays, domain, '-p', f'state_file:={state}')
        self.harness = CoordinatorHarness(domain)
        self.node = self.harness.node('restart_client')
        self.clients: dict[str, Any] = {}

    def client(self, robot: str) -> Any:
        if robot not in self.clients:
            self.clients[robot] = self.node.create_client(Trigger, f'/{robot}/request_start')
        return self.clients[robot]

    def request(self, robot: str) -> dict[str, str]:
        """
        Re-request a robot's grant (idempotent), asking again if an answer is lost.

        Right after a restart a DDS service can be ready before the server has matched
        the client's reply reader, and the first reply is then dropped (a discovery race
        seen on a loaded machine); asking again is safe because the coordinator answers
        a re-request with the grant it holds.
        """
        client = self.client(robot)
        assert client.wait_for_service(timeout_sec=TIMEOUT), f'no service {client.srv_name}'
        for _ in range(3):
            future = client.call_async(Trigger.Request())
            deadline = time.monotonic() + TIMEOUT / 3.0
            while not future.done() and time.monotonic() < deadline:
                time.sleep(0.01)
            if future.done():
                response = future.result()
                assert response.success, response.message
                return parse_message(response.message)
            client.remove_pending_request(future)
        raise AssertionError(f'no answer of {client.srv_name} to three requests')

    def kill(self) -> str:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
        _, stderr = self.process.communicate(timeout=TIMEOUT)
        self.harness.close()
        return stderr


@pytest.mark.ros
@pytest.mark.multiprocess
def test_kill_between_grants_and_restart(tmp_path: FilePath) -> None:
    data = random_fleet(21, 6)
    delays, state = tmp_path / 'delays.yaml', tmp_path / 'state.json'
    write_delays(delays, data)
    domain = domain_id(__file__)                          # the same domain after restart
    run = Incarnation(delays, state, domain)
    try:
        received = {robot: run.request(robot) for robot in ('robot4', 'robot2')}
    finally:
        stderr = run.kill()
    assert run.process.returncode == -signal.SIGKILL, stderr
    run = Incarnation(delays, state, domain)
    try:
        for robot, fields in received.items():            # the same grant after restart
            again = run.request(robot)
            assert again['new'] == 'false'
            for key in ('request_time', 'start_time', 'delay', 'binding', 'sequence'):
                assert again[key] == fields[key]
        received['robot6'] = run.request('robot6')
        assert received['robot6']['sequence'] == '3'
        # The restarted coordinator republished the latched plans of the reloaded grants.
        plans: dict[str, Path] = {}
        schedules: list[DiagnosticArray] = []
        for robot in ('robot4', 'robot2'):
            run.node.create_subscription(Path, f'/{robot}/plan',
                                         lambda m, r=robot: plans.__setitem__(r, m), LATCHED)
        run.node.create_subscription(DiagnosticArray, '/schedule', schedules.append, LATCHED)
        wait_for(lambda: len(plans) == 2 and schedules, what='republished plans and schedule')
        status = {s.name: {kv.key: kv.value for kv in s.values} for s in schedules[-1].status}
        for robot in ('robot4', 'robot2', 'robot6'):
            assert status[robot]['start_time'] == received[robot]['start_time']
            assert status[robot]['state'] in ('waiting', 'running')
    finally:
        stderr = run.kill()
    assert 'reloaded 2 grants' in stderr
    grants, _ = StateFile(state, data.robots, data.scenario_digest).load()
    for robot, plan in plans.items():
        stamp_ns = plan.header.stamp.sec * 10 ** 9 + plan.header.stamp.nanosec
        assert stamp_ns == int(round(grants[robot].start_time * 1e9))
    for robot, fields in received.items():
        assert f'{grants[robot].start_time:.9f}' == fields['start_time']
    pairs_outside_windows(data, grants)


@pytest.mark.ros
@pytest.mark.multiprocess
def test_kill_at_random_moments_during_bursts(tmp_path: FilePath) -> None:
    """Bursts of requests; SIGKILL with a whole burst pending, then at random moments."""
    data = random_fleet(22, 10)
    delays, state = tmp_path / 'delays.yaml', tmp_path / 'state.json'
    write_delays(delays, data)
    rng = np.random.default_rng(22)
    received: dict[str, dict[str, str]] = {}
    killed_with_pending = 0
    domain = domain_id(__file__)
    for cycle in range(5):
        run = Incarnation(delays, state, domain)
        try:
            for robot, fields in received.items():      # acknowledged grants survive
                again = run.request(robot)
                assert again['new'] == 'false' and again['start_time'] == fields['start_time']
                assert again['sequence'] == fields['sequence']
            pending = [r for r in data.robots if r not in received]
            if not pending:
                break
            for robot in pending:
                assert run.client(robot).wait_for_service(timeout_sec=TIMEOUT)
            # Cycle 0: the coordinator is stopped (SIGSTOP) before the burst is sent and
            # killed while stopped, so every request of the burst is pending at the kill
            # (the coverage the guard below asks for, whatever the machine's speed).
            # Cycles 1 and 2: kill when the k-th answer arrives (k seeded random, leaving
            # at least one request queued), after a seeded random extra of up to 2 ms.
            stopped_burst = cycle == 0
            kill_after = int(rng.integers(1, len(pending))) if len(pending) > 1 else 0
            extra = float(rng.uniform(0.0, 0.002))
            answers: list[int] = []
            killed = threading.Event()

            def on_answer(_future: Any) -> None:
                answers.append(1)
                if 0 < cycle < 3 and len(answers) == kill_after:
                    threading.Event().wait(extra)
                    run.process.send_signal(signal.SIGKILL)
                    killed.set()
            if stopped_burst:
                run.process.send_signal(signal.SIGSTOP)
            futures = {robot: run.client(robot).call_async(Trigger.Request())
                       for robot in pending}
            for future in futures.values():
                future.add_done_callback(on_answer)
            if stopped_burst:
                run.process.send_signal(signal.SIGKILL)
                run.process.wait(timeout=TIMEOUT)
            elif cycle < 3 and kill_after:
                assert killed.wait(TIMEOUT)
                run.process.wait(timeout=TIMEOUT)
            else:
                wait_for(lambda: all(f.done() for f in futures.values()), what='all answers')
            for robot, future in futures.items():
                if future.done():
                    response = future.result()
                    assert response.success, response.message
                    received[robot] = parse_message(response.message)
            cut = sum(1 for f in futures.values() if not f.done())
            killed_with_pending += cut
            print(f'cycle {cycle}: {len(pending) - cut} of {len(pending)} answered')
        finally:
            run.kill()
    assert set(received) == set(data.robots)
    # Coverage guard, not a speed check: some kill must have cut a burst short.
    assert killed_with_pending > 0
    grants, next_sequence = StateFile(state, data.robots, data.scenario_digest).load()
    for robot, fields in received.items():
        assert f'{grants[robot].start_time:.9f}' == fields['start_time']
        assert str(grants[robot].sequence) == fields['sequence']
    assert sorted(g.sequence for g in grants.values()) == list(range(1, len(data.robots) + 1))
    assert next_sequence == len(data.robots) + 1
    pairs_outside_windows(data, grants)


@pytest.mark.multiprocess
@pytest.mark.parametrize('kind', ['corrupt', 'other_scenario'])
def test_refused_state_file_exits_2(tmp_path: FilePath, kind: str) -> None:
    data = random_fleet(23, 3)
    delays, state = tmp_path / 'delays.yaml', tmp_path / 'state.json'
    write_delays(delays, data)
    book = GrantBook.from_delays(data, 'exact', state)
    book.request('robot1', 0.0)
    if kind == 'corrupt':
        text = state.read_text()
        state.write_text(text[:len(text) // 2])          # a torn file (not ours: we rename)
        expected = 'state file is corrupt'
    else:
        data.scenario_digest = 'another-scenario'
        write_delays(delays, data)
        expected = 'belongs to another scenario'
    before = state.read_text()
    process = coordinator_process(delays, domain_id(__file__), '-p', f'state_file:={state}')
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 2
    assert expected in stderr and str(state) in stderr and 'Traceback' not in stderr
    assert len([line for line in stderr.splitlines() if '[ERROR]' in line]) == 1
    assert state.read_text() == before                     # never overwritten


LOAD_CLIENT = r'''
import faulthandler, json, sys, time
# Tells where a hang is: every 30 s the client writes its threads' stacks to stderr, whose
# tail the test shows if the client does not exit (the last dump is where it hung).
faulthandler.dump_traceback_later(30.0, repeat=True)
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from std_srvs.srv import Trigger
robot, domain = sys.argv[1], int(sys.argv[2])
context = rclpy.Context()
rclpy.init(context=context, domain_id=domain)
node = Node('load_client_' + robot, context=context)
client = node.create_client(Trigger, '/' + robot + '/request_start')
if not client.wait_for_service(timeout_sec=60.0):
    print(json.dumps({'robot': robot, 'error': 'no service'}), flush=True)
    sys.exit(1)
print('READY', flush=True)
sys.stdin.readline()
answers = []
sent = time.time()
future = client.call_async(Trigger.Request())
future.add_done_callback(lambda f: answers.append((time.time(), f.result())))
executor = SingleThreadedExecutor(context=context)
executor.add_node(node)
deadline = time.monotonic() + 60.0
while not answers and time.monotonic() < deadline:
    executor.spin_once(timeout_sec=0.1)
result = {'robot': robot, 'sent': sent, 'answers': len(answers)}
if answers:
    result.update(received=answers[0][0], success=answers[0][1].success,
                  message=answers[0][1].message)
print(json.dumps(result), flush=True)
executor.shutdown()
node.destroy_node()
rclpy.shutdown(context=context)
'''


@pytest.mark.multiprocess
def test_twenty_concurrent_clients_in_separate_processes(tmp_path: FilePath) -> None:
    """20 robots ask at once from 20 processes: each answered once, all pairs admissible."""
    data = random_fleet(24, 20)
    delays, state = tmp_path / 'delays.yaml', tmp_path / 'state.json'
    write_delays(delays, data)
    domain = domain_id(__file__)
    server = coordinator_process(delays, domain, '-p', f'state_file:={state}')
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    clients = [subprocess.Popen([sys.executable, '-c', LOAD_CLIENT, robot, str(domain)],
                                env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
               for robot in data.robots]
    try:
        for client in clients:                  # barrier: every client sees the service
            assert client.stdout.readline().strip() == 'READY'
        # A client sees the service once it has matched the server's endpoints; the server
        # may match the client's reply reader later, and a reply sent before that is lost
        # (DDS discovery, slow with 21 processes starting on two cores). Let discovery
        # settle before the burst; the burst itself is what the test is about.
        time.sleep(3.0)
        for client in clients:
            client.stdin.write('go\n')
            client.stdin.flush()
        results = []
        for client in clients:
            try:
                out, err = client.communicate(timeout=120)
            except subprocess.TimeoutExpired:
                # A hang guard: say how far the client got (its result line, if printed,
                # tells a hang in the request from one in the DDS teardown after it).
                client.kill()
                out, err = client.communicate()
                pytest.fail(f'client {client.args[3]} did not exit within 120 s; its '
                            f'output: {out.strip()!r}; its errors: {err.strip()[-4000:]!r}')
            assert client.returncode == 0, err
            results.append(json.loads(out.strip().splitlines()[-1]))
    finally:
        for client in clients:
            if client.poll() is None:
                client.kill()
        if server.poll() is None:
            server.send_signal(signal.SIGINT)
        _, server_log = server.communicate(timeout=30)
    assert sorted(r['robot'] for r in results) == sorted(data.robots)
    failing = [(r['robot'], r['answers'], r.get('success'), r.get('message'))
               for r in results if not (r['answers'] == 1 and r.get('success'))]
    assert not failing, f'clients without exactly one good answer: {failing}'
    grants, _ = StateFile(state, data.robots, data.scenario_digest).load()
    assert sorted(g.sequence for g in grants.values()) == list(range(1, 21))
    for result in results:
        fields = parse_message(result['message'])
        grant = grants[result['robot']]
        assert fields['new'] == 'true' and fields['sequence'] == str(grant.sequence)
        assert fields['start_time'] == f'{grant.start_time:.9f}'
    # Exactly one grant per robot in the coordinator's log, and no repeated request.
    grant_lines = [line for line in server_log.splitlines() if ']: grant #' in line]
    assert sorted(line.split(' [exact] ')[1].split(':')[0] for line in grant_lines) == \
        sorted(data.robots)
    assert 'asked again' not in server_log
    pairs_outside_windows(data, grants)
    spread = max(r['sent'] for r in results) - min(r['sent'] for r in results)
    print(f'20 requests sent within {spread:.3f} s; answered within '
          f'{max(r["received"] for r in results) - min(r["sent"] for r in results):.3f} s')
