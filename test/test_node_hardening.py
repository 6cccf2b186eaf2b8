"""
Adversarial tests of the node hardening (issues 11 and 12): clock, parameters, signals.

In-process rclpy, each test in its own Context and DDS domain (``support.ros_harness``, the
file's ``DOMAIN_RANGES`` entry); the signal tests run node processes. What is tried:

- ``/clock`` messages that are negative, wrapped (sec = 2^31 + 5 sent as int32), malformed
  or backwards: refused with one warning per kind, the node keeps its time and runs (and,
  as a control, an unguarded node dies on the first of them);
- misspelt parameter overrides: refused, naming the nearest known parameter;
- delays files: the ``delays_file`` parameter, ``--params-file``, repeated keys (rcl would
  take the last one), two different files, a tree from rcl that differs from the file;
- ``use_sim_time:=notabool``: exit 2 and one line; SIGINT and SIGTERM during start-up and
  while spinning: exit 0 and no traceback;
- a tracker's ``request_start`` refused with a passing refusal (``robot_moving``, ``busy``,
  ``clock_jump``, ``duplicate_tracker``): asked again after the next status, not again
  after a grant nor after a final refusal.
"""

from __future__ import annotations

import math
import os
from pathlib import Path as FilePath
import queue
import signal
import subprocess
import sys
import threading
import time
from typing import Any, Callable, Iterator

from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, Twist
from nav_msgs.msg import Odometry, Path
import pytest
from rcl_interfaces.msg import Log
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray
import yaml

from skidsync_ros.core.io.delays import DelaysData, write_delays
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.nodes.monitor import MonitorNode
from skidsync_ros.nodes.runtime import _flatten as flatten_tree
from skidsync_ros.nodes.runtime import (
    check_rcl_agrees, clock_rejections, delays_from_node, guard_clock,
    refuse_unknown_parameters, StampCheck)
from skidsync_ros.nodes.tracker import TrackerNode
from support.fixtures import make_delays
from support.ros_harness import closing_factory, domain_id, RosHarness

WAYPOINTS = {'robot1': [[0.0, 0.0], [0.4, 0.0], [0.4, 0.4]],
             'robot2': [[5.0, 5.0], [7.0, 5.0]]}
WINDOWS = {('robot1', 'robot2'): [(-3.0, 3.0)]}
WRAPPED_SEC = 2 ** 31 + 5 - 2 ** 32              # 2^31 + 5 written as int32 on the wire
LATCHED = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                     reliability=ReliabilityPolicy.RELIABLE)


def fleet() -> DelaysData:
    data = make_delays(WAYPOINTS, windows=WINDOWS)
    data.departure_tolerance = 0.3
    return data


@pytest.fixture
def rig_factory() -> Iterator[Callable[[], RosHarness]]:
    """Make harnesses on the file's next domain ids; close them after the test."""
    with closing_factory(lambda: RosHarness(domain_id(__file__))) as make:
        yield make


# ---------------------------------------------------------------- clock

@pytest.mark.pure
def test_stamp_check_kinds() -> None:
    check = StampCheck()
    assert check.check(5, 0) is None and check.last_ns == 5_000_000_000
    assert check.check(5, 0) is None                          # equal: accepted
    assert check.check(-1, 0)[0] == 'negative'
    assert check.check(WRAPPED_SEC, 0)[0] == 'negative'
    assert check.check(4, 999_999_999)[0] == 'backwards'
    assert check.check(5, 1_000_000_000)[0] == 'malformed'
    assert check.check(float('nan'))[0] == 'non_finite'
    assert check.check(float('inf'))[0] == 'non_finite'
    assert check.check(6.5) is None and check.last_ns == 6_500_000_000
    assert check.rejected == {'negative': 2, 'non_finite': 2, 'malformed': 1,
                              'backwards': 1}
    assert check.last_ns == 6_500_000_000


@pytest.mark.ros
def test_bad_clock_messages_are_refused_and_the_node_runs_on(rig_factory) -> None:
    rig = rig_factory()
    node = rig.node('guarded', parameter_overrides=[Parameter('use_sim_time', value=True)])
    guard_clock(node)
    guard_clock(node)                                         # idempotent
    tester = rig.node('tester')
    logs: list[Log] = []
    tester.create_subscription(Log, '/rosout', lambda m: logs.append(m)
                               if m.name == 'guarded' else None, 100)
    clock = tester.create_publisher(Clock, '/clock', 10)
    rig.spin_until(lambda: clock.get_subscription_count() > 0)

    def send(sec: int, nanosec: int = 0) -> None:
        before = sum(clock_rejections(node).values())
        clock.publish(Clock(clock=TimeMsg(sec=sec, nanosec=nanosec)))
        rig.spin_until(lambda: node.get_clock().now().nanoseconds == sec * 10 ** 9 + nanosec
                       or sum(clock_rejections(node).values()) > before)

    send(10)
    assert node.get_clock().now().nanoseconds == 10 * 10 ** 9
    for sec, nanosec in [(-1, 0), (WRAPPED_SEC, 0), (9, 0), (10, 1_000_000_000), (-5, 3),
                         (WRAPPED_SEC, 7), (2, 0)]:
        send(sec, nanosec)
        assert node.get_clock().now().nanoseconds == 10 * 10 ** 9, (sec, nanosec)
    assert clock_rejections(node) == {'negative': 4, 'non_finite': 0, 'malformed': 1,
                                      'backwards': 2}
    send(11, 5)
    assert node.get_clock().now().nanoseconds == 11 * 10 ** 9 + 5
    rig.spin_until(lambda: len(logs) >= 3)
    rig.drain(20)
    warnings = [m.msg for m in logs if m.level == Log.WARN]
    assert len(warnings) == 3                                 # one per kind seen
    assert 'negative' in warnings[0] and 'backward' in warnings[1] and 'nanosec' in warnings[2]
    assert all('10.000000000 s' in w for w in warnings)


@pytest.mark.ros
def test_switching_sim_time_on_later_is_guarded_too(rig_factory) -> None:
    rig = rig_factory()
    node = rig.node('late')
    guard_clock(node)
    assert node.set_parameters([Parameter('use_sim_time', value=True)])[0].successful
    tester = rig.node('tester')
    clock = tester.create_publisher(Clock, '/clock', 10)
    rig.spin_until(lambda: clock.get_subscription_count() > 0)
    clock.publish(Clock(clock=TimeMsg(sec=-1)))
    rig.spin_until(lambda: clock_rejections(node)['negative'] == 1)
    clock.publish(Clock(clock=TimeMsg(sec=3)))
    rig.spin_until(lambda: node.get_clock().now().nanoseconds == 3 * 10 ** 9)


@pytest.mark.ros
def test_control_an_unguarded_node_dies_on_a_negative_clock(rig_factory) -> None:
    rig = rig_factory()
    rig.node('unguarded', parameter_overrides=[Parameter('use_sim_time', value=True)])
    tester = rig.node('tester')
    clock = tester.create_publisher(Clock, '/clock', 10)
    rig.spin_until(lambda: clock.get_subscription_count() > 0)
    clock.publish(Clock(clock=TimeMsg(sec=WRAPPED_SEC)))
    with pytest.raises(ValueError, match='must not be negative'):
        rig.spin_until(lambda: False, timeout=10.0)


# ---------------------------------------------------------------- parameters

@pytest.mark.ros
def test_unknown_override_names_the_nearest_parameter(rig_factory) -> None:
    rig = rig_factory()
    node = rig.node('typo', parameter_overrides=[Parameter('odom_timout', value=2.0)])
    node.declare_parameter('odom_timeout', 1.0)
    with pytest.raises(InputError) as caught:
        refuse_unknown_parameters(node, ['cmd_vel_stamped'])
    assert str(caught.value) == "unknown parameter 'odom_timout' (did you mean 'odom_timeout'?)"
    other = rig.node('far', parameter_overrides=[Parameter('zzzz', value=1)])
    with pytest.raises(InputError, match=r"unknown parameter 'zzzz' \(known: .*robot_name"):
        refuse_unknown_parameters(other, ['robot_name'])
    # Known names, dotted names under a known prefix and rclpy's own pass.
    fine = rig.node('fine', parameter_overrides=[
        Parameter('robot_name', value='r'), Parameter('tube.K', value=[1.0]),
        Parameter('use_sim_time', value=False)])
    refuse_unknown_parameters(fine, ['robot_name', 'tube'])


def write_with(path: FilePath, data: DelaysData, edit: Callable[[str], str]) -> FilePath:
    write_delays(path, data)
    path.write_text(edit(path.read_text(encoding='utf-8')), encoding='utf-8')
    return path


@pytest.mark.ros
def test_delays_from_the_delays_file_parameter(rig_factory, tmp_path: FilePath) -> None:
    rig = rig_factory()
    path = tmp_path / 'delays.yaml'
    write_delays(path, fleet())
    node = rig.node('by_path', parameter_overrides=[Parameter('delays_file', value=str(path))])
    data = delays_from_node(node, None)
    assert data.robots == ['robot1', 'robot2'] and data.departure_tolerance == 0.3
    assert node.describe_parameter('delays_file').read_only
    assert not node.has_parameter('gamma')                    # no tree: nothing declared
    with pytest.raises(InputError, match="key 'delays_file': no delays file"):
        delays_from_node(rig.node('none'), [])
    with pytest.raises(InputError, match=r"key 'delays_file': expected a string, a readable "
                                         r"delays file, or empty, got 5 \(int\)"):
        delays_from_node(rig.node('number', parameter_overrides=[
            Parameter('delays_file', value=5)]), [])
    with pytest.raises(InputError, match='cannot read delays file'):
        delays_from_node(rig.node('missing', parameter_overrides=[
            Parameter('delays_file', value=str(path) + '.missing')]), [])


@pytest.mark.ros
def test_delays_from_params_file_and_its_tree(rig_factory, tmp_path: FilePath) -> None:
    rig = rig_factory()
    path = tmp_path / 'delays.yaml'
    write_delays(path, fleet())
    args = ['--ros-args', '--params-file', str(path)]
    node = rig.node('by_args', cli_args=args)
    data = delays_from_node(node, args)
    assert data.gamma == pytest.approx(0.4301)
    assert node.get_parameter('gamma').value == pytest.approx(0.4301)     # read-only tree
    assert not node.set_parameters([Parameter('gamma', value=0.1)])[0].successful
    # The node's own parameter of a delays name (the tracker's departure_tolerance) may
    # be overridden, and is not compared.
    own = [*args, '-p', 'departure_tolerance:=0.1']
    node = rig.node('own', cli_args=own)
    with pytest.raises(InputError, match="key 'departure_tolerance'"):
        delays_from_node(node, own)
    node = rig.node('own2', cli_args=own)
    assert delays_from_node(node, own, own=('departure_tolerance',)).departure_tolerance == 0.3
    # A -p override of a delays key: what rcl holds is not the file; refused.
    bad = [*args, '-p', 'gamma:=0.2']
    with pytest.raises(InputError, match=r"delays.yaml, key 'gamma': rcl read 0.2"):
        delays_from_node(rig.node('narrowed', cli_args=bad), bad)


@pytest.mark.ros
@pytest.mark.parametrize('key, line', [('gamma', 'gamma: 0.2'),
                                       ('departure_tolerance', 'departure_tolerance: 9.0')])
def test_repeated_keys_are_refused_although_rcl_reads_the_last(rig_factory, tmp_path: FilePath,
                                                               key: str, line: str) -> None:
    rig = rig_factory()
    path = write_with(tmp_path / 'twice.yaml', fleet(),
                      lambda text: text.rstrip('\n') + f'\n    {line}\n')
    args = ['--ros-args', '--params-file', str(path)]
    node = rig.node('twice', cli_args=args)
    assert node._parameter_overrides[key].value != getattr(fleet(), key)   # rcl: last wins
    for chosen in (node, rig.node('twice2', parameter_overrides=[
            Parameter('delays_file', value=str(path))])):
        with pytest.raises(InputError, match=fr"duplicate key '{key}' \(first at line \d+\)"):
            delays_from_node(chosen, args if chosen is node else None)


@pytest.mark.pure
@pytest.mark.parametrize('key, line', [('gamma', 'gamma: 0.2'),
                                       ('departure_tolerance', 'departure_tolerance: 9.0')])
def test_the_agreement_check_reads_with_libyaml_and_refuses_repeated_keys(
        tmp_path: FilePath, monkeypatch: pytest.MonkeyPatch, key: str, line: str) -> None:
    """check_rcl_agrees reads the file with libyaml, never PyYAML's pure reader."""
    assert getattr(yaml, 'CSafeLoader', None) is not None        # the fast path is tested
    good = tmp_path / 'good.yaml'
    write_delays(good, fleet())
    tree = yaml.safe_load(good.read_text(encoding='utf-8'))
    rcl = dict(flatten_tree(next(iter(tree.values()))['ros__parameters']))
    twice = write_with(tmp_path / 'twice.yaml', fleet(),
                       lambda text: text.rstrip('\n') + f'\n    {line}\n')

    def pure_reader(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError('PyYAML\'s pure-Python reader used: the check left libyaml')

    monkeypatch.setattr(yaml, 'SafeLoader', pure_reader)
    check_rcl_agrees(str(good), rcl)                             # the file agrees with itself
    lines = twice.read_text(encoding='utf-8').splitlines()
    first = next(k for k, text in enumerate(lines, 1) if text.strip().startswith(f'{key}:'))
    with pytest.raises(InputError) as caught:
        check_rcl_agrees(str(twice), rcl)
    assert str(caught.value) == (
        f'{twice}: malformed YAML at line {len(lines)}, column 5: duplicate key {key!r} '
        f'(first at line {first}); expected each key once')


@pytest.mark.ros
def test_two_different_delays_files_are_refused(rig_factory, tmp_path: FilePath) -> None:
    rig = rig_factory()
    first = tmp_path / 'first.yaml'
    write_delays(first, fleet())
    other = fleet()
    other.windows = {('robot1', 'robot2'): [(-30.0, -20.0)], ('robot2', 'robot1'): [(20.0, 30.0)]}
    other.delta_lower[0, 1], other.delta_upper[0, 1] = -30.0, -20.0
    other.delta_lower[1, 0], other.delta_upper[1, 0] = 20.0, 30.0
    second = tmp_path / 'second.yaml'
    write_delays(second, other)
    args = ['--ros-args', '--params-file', str(second)]
    node = rig.node('mixed', cli_args=args,
                    parameter_overrides=[Parameter('delays_file', value=str(first))])
    with pytest.raises(InputError, match=r"first.yaml, key 'delta_lower'"):
        delays_from_node(node, args)
    both = ['--ros-args', '--params-file', str(first), '--params-file', str(second)]
    with pytest.raises(InputError, match='two delays files'):
        delays_from_node(rig.node('both', cli_args=['--ros-args']), both)


# ---------------------------------------------------------------- processes

def run_python(code: str, ros_args: list[str], domain: int, timeout: float = 60.0) -> Any:
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED='1')
    return subprocess.run([sys.executable, '-c', code, '--ros-args', *ros_args], env=env,
                          capture_output=True, text=True, timeout=timeout)


class ProcessOutput:
    """The output of a node process, read line by line by a thread (no read blocks a test)."""

    def __init__(self, process: subprocess.Popen) -> None:
        assert process.stdout is not None
        self.process = process
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen = ''
        self._reader = threading.Thread(target=self._read, args=(process.stdout,), daemon=True)
        self._reader.start()

    def _read(self, stream: Any) -> None:
        for line in stream:
            self.lines.put(line)

    def until(self, text: str, guard: float = 60.0) -> str:
        """Wait for a line holding ``text`` (the guard turns a hang into a failure)."""
        deadline = time.monotonic() + guard
        while text not in self.seen:
            assert self._reader.is_alive() or not self.lines.empty(), self.seen   # ended
            assert time.monotonic() < deadline, f'no {text!r} in {self.seen!r}'
            try:
                self.seen += self.lines.get(timeout=0.5)
            except queue.Empty:
                pass
        return self.seen

    def finish(self, guard: float = 30.0) -> str:
        """Wait for the process to end; return everything it printed."""
        self.process.wait(timeout=guard)
        self._reader.join(timeout=guard)
        while not self.lines.empty():
            self.seen += self.lines.get()
        return self.seen


PROBE = ('from rclpy.node import Node\n'
         'from skidsync_ros.nodes.runtime import run_node\n'
         "run_node('probe', lambda: Node('probe'))\n")


@pytest.mark.multiprocess
def test_use_sim_time_not_a_bool_exits_2_with_one_line() -> None:
    result = run_python(PROBE, ['-p', 'use_sim_time:=notabool'], domain_id(__file__))
    lines = [line for line in (result.stdout + result.stderr).splitlines() if line.strip()]
    assert result.returncode == 2, lines
    assert len(lines) == 1 and 'use_sim_time' in lines[0] and 'ERROR' in lines[0], lines


SLOW_START = ('import sys, time\n'
              'from rclpy.node import Node\n'
              'from skidsync_ros.nodes.runtime import run_node\n'
              'def slow():\n'
              "    print('starting', flush=True)\n"
              '    while True:\n'
              '        time.sleep(0.05)\n'
              "run_node('probe', slow)\n")


@pytest.mark.multiprocess
@pytest.mark.parametrize('number', [signal.SIGINT, signal.SIGTERM])
def test_signal_during_start_up_exits_0(tmp_path: FilePath, number: int) -> None:
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=str(domain_id(__file__)),
               PYTHONUNBUFFERED='1')
    process = subprocess.Popen([sys.executable, '-c', SLOW_START], env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        output = ProcessOutput(process)
        output.until('starting')
        process.send_signal(number)
        text = output.finish()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=30)
    assert process.returncode == 0, text
    assert 'Traceback' not in text


# ---------------------------------------------------------------- tracker

def odometry(t: float, x: float, y: float = 0.0, yaw_z: float = 0.0, yaw_w: float = 1.0,
             sec: Any = None) -> Odometry:
    msg = Odometry()
    nanoseconds = int(round(t * 1e9))
    msg.header.stamp = TimeMsg(sec=nanoseconds // 10 ** 9 if sec is None else sec,
                               nanosec=nanoseconds % 10 ** 9 if sec is None else 0)
    msg.header.frame_id = 'robot1/odom'
    msg.pose.pose.position.x, msg.pose.pose.position.y = x, y
    msg.pose.pose.orientation.z, msg.pose.pose.orientation.w = yaw_z, yaw_w
    return msg


def plan_message(data: DelaysData, start: float) -> Path:
    trajectory = data.trajectories['robot1']
    plan = Path()
    nanoseconds = int(round(start * 1e9))
    plan.header.stamp = TimeMsg(sec=nanoseconds // 10 ** 9, nanosec=nanoseconds % 10 ** 9)
    plan.header.frame_id = 'map'
    for point, t in zip(trajectory.waypoints, trajectory.times):
        pose = PoseStamped()
        offset = nanoseconds + int(round(float(t) * 1e9))
        pose.header.stamp = TimeMsg(sec=offset // 10 ** 9, nanosec=offset % 10 ** 9)
        pose.pose.position.x, pose.pose.position.y = float(point[0]), float(point[1])
        plan.poses.append(pose)
    return plan


def values_of(status: DiagnosticStatus) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def level_of(status: DiagnosticStatus) -> int:
    return status.level[0] if isinstance(status.level, bytes) else int(status.level)


class TrackerRig(RosHarness):
    """Trackers of robot1 (sim time) and a tester with /clock, odometry, plan and logs."""

    def __init__(self, tmp_path: FilePath) -> None:
        super().__init__(domain_id(__file__))
        self.data = fleet()
        self.path = tmp_path / 'delays.yaml'
        write_delays(self.path, self.data)
        self.add_tester()
        pub = self.tester.create_publisher
        self.odom_pub = pub(Odometry, '/robot1/odom', 10)
        self.plan_pub = pub(Path, '/robot1/plan', LATCHED)
        self.commands: list[Twist] = []
        self.statuses: list[DiagnosticStatus] = []
        self.logs: list[Log] = []
        self.requests = 0
        #: Answers ``(success, message)`` the fake coordinator gives first, in order.
        self.answers: list[tuple[bool, str]] = []
        sub = self.tester.create_subscription
        self.cmd_sub = sub(Twist, '/robot1/cmd_vel', self.commands.append, 10)
        self.status_sub = sub(DiagnosticStatus, '/robot1/tracker_status', self.statuses.append,
                              10)
        sub(Log, '/rosout', lambda m: self.logs.append(m) if m.name == 'robot1.tracker'
            else None, 100)
        self.tester.create_service(Trigger, '/robot1/request_start', self._on_request)

    def _on_request(self, request: Trigger.Request,
                    response: Trigger.Response) -> Trigger.Response:
        self.requests += 1
        if self.answers:
            response.success, response.message = self.answers.pop(0)
            return response
        response.success = True
        response.message = 'start_time=20.0'
        return response

    def tracker(self, **overrides: Any) -> TrackerNode:
        parameters = {'use_sim_time': True, **overrides}
        node = self.add(TrackerNode(
            context=self.context, namespace='robot1',
            cli_args=['--ros-args', '--params-file', str(self.path)],
            parameter_overrides=[Parameter(k, value=v) for k, v in parameters.items()]))
        self.spin_until(lambda: self.odom_pub.get_subscription_count() >= 1
                        and self.plan_pub.get_subscription_count() >= 1
                        and self.clock_pub.get_subscription_count() >= 1
                        and self.cmd_sub.get_publisher_count() >= 1
                        and self.status_sub.get_publisher_count() >= 1)
        return node

    def plan(self, start: float) -> None:
        before = len(self.statuses)
        self.plan_pub.publish(plan_message(self.data, start))
        self.spin_until(lambda: len(self.statuses) > before)

    def step(self, msg: Odometry) -> tuple[Twist, DiagnosticStatus]:
        """Send odometry; return the command and the status it is answered with."""
        commands, statuses = len(self.commands), len(self.statuses)
        self.odom_pub.publish(msg)
        self.spin_until(lambda: len(self.commands) > commands and len(self.statuses) > statuses)
        return self.commands[-1], self.statuses[-1]

    def warnings(self) -> list[str]:
        return [m.msg for m in self.logs if m.level == Log.WARN]


@pytest.fixture
def tracker_rig(tmp_path: FilePath) -> Iterator[Callable[[], TrackerRig]]:
    """Make tracker harnesses on the file's next domain ids; close them after the test."""
    with closing_factory(lambda: TrackerRig(tmp_path)) as make:
        yield make


@pytest.mark.ros
def test_tracker_parameters_are_typed_described_and_checked(tracker_rig) -> None:
    rig = tracker_rig()
    node = rig.tracker()
    expected_read_only = {'robot_name': True, 'cmd_vel_stamped': True, 'odom_timeout': False,
                          'departure_tolerance': False, 'delays_file': True}
    for name, read_only in expected_read_only.items():
        descriptor = node.describe_parameter(name)
        assert descriptor.description, name
        assert descriptor.read_only == read_only, name
    tolerance = node.describe_parameter('departure_tolerance')
    assert tolerance.floating_point_range[0].from_value == 0.0
    assert node.describe_parameter('tube.margin').read_only           # from the delays file
    assert node.get_parameter('departure_tolerance').value == 0.3     # the file's value
    with pytest.raises(InputError) as caught:
        TrackerNode(context=rig.context, namespace='robot1',
                    cli_args=['--ros-args', '--params-file', str(rig.path)],
                    parameter_overrides=[Parameter('odom_timout', value=2.0)])
    assert str(caught.value) == "unknown parameter 'odom_timout' (did you mean 'odom_timeout'?)"
    with pytest.raises(InputError, match="key 'odom_timeout': expected a number with a "
                                         r"decimal point, seconds, finite, > 0, got 2 \(int\)"):
        TrackerNode(context=rig.context, namespace='robot1',
                    cli_args=['--ros-args', '--params-file', str(rig.path)],
                    parameter_overrides=[Parameter('odom_timeout', value=2)])
    # Only the delays_file parameter: no tree from rcl, the file is read all the same.
    by_path = TrackerNode(context=rig.context, namespace='robot1',
                          parameter_overrides=[Parameter('delays_file', value=str(rig.path))])
    try:
        assert by_path._controller.departure_tolerance == 0.3
        assert not by_path.has_parameter('tube.margin')
    finally:
        by_path.destroy_node()


@pytest.mark.ros
def test_departure_acknowledgement_and_incarnation(tracker_rig) -> None:
    rig = tracker_rig()
    node = rig.tracker()
    rig.plan(start=1.0)
    first = values_of(rig.statuses[-1])
    assert first['departed_at'] == '' and first['plan_start'] == '1.000000000'
    assert len(first['incarnation']) == 32 and first['incarnation'] == node.incarnation
    rig.set_clock(0.9, (node,))
    _, status = rig.step(odometry(0.9, 0.0))
    assert values_of(status)['state'] == 'waiting' and values_of(status)['departed_at'] == ''
    rig.set_clock(1.05, (node,))
    command, status = rig.step(odometry(1.05, 0.0))          # departs 0.05 s late
    assert values_of(status)['state'] == 'tracking' and command.linear.x > 0.0
    assert values_of(status)['departed_at'] == '1.050000000'
    rig.set_clock(1.15, (node,))
    _, status = rig.step(odometry(1.15, 0.02))
    assert values_of(status)['departed_at'] == '1.050000000'
    rig.plan(start=30.0)                                      # a new grant: not departed
    assert values_of(rig.statuses[-1])['departed_at'] == ''
    assert {values_of(s)['incarnation'] for s in rig.statuses} == {node.incarnation}
    other = TrackerNode(context=rig.context, namespace='robot2',
                        cli_args=['--ros-args', '--params-file', str(rig.path)])
    try:
        assert other.incarnation != node.incarnation
    finally:
        other.destroy_node()


@pytest.mark.ros
def test_bad_odometry_is_not_used_and_raises_an_alarm_state(tracker_rig) -> None:
    rig = tracker_rig()
    node = rig.tracker()
    rig.plan(start=1.0)
    rig.set_clock(1.0, (node,))
    command, status = rig.step(odometry(1.0, 0.0))
    assert values_of(status)['state'] == 'tracking' and command.linear.x > 0.0
    history = node._controller.history
    bad = [odometry(1.1, math.nan), odometry(1.2, math.inf), odometry(1.3, 0.0, yaw_w=math.nan),
           odometry(1.4, math.nan), odometry(0.5, 0.0), odometry(1.5, 0.0, sec=WRAPPED_SEC),
           odometry(0.6, 0.0)]
    for msg in bad:
        command, status = rig.step(msg)
        assert (command.linear.x, command.angular.z) == (0.0, 0.0)
        values = values_of(status)
        assert values['state'] == 'stale_odom' and level_of(status) == 2
        assert values['odom_fault'] in ('non_finite_pose', 'backwards', 'negative')
        assert (node._controller.history == history).all()   # the law never saw it
    rig.drain()
    faults = [w for w in rig.warnings() if w.startswith('bad odometry')]
    assert len(faults) == 3                                   # one per kind
    rig.set_clock(1.6, (node,))
    command, status = rig.step(odometry(1.6, 0.1))
    assert values_of(status)['state'] == 'tracking' and 'odom_fault' not in values_of(status)
    assert level_of(status) != 2


@pytest.mark.ros
def test_a_second_tracker_refuses_to_drive_and_the_first_goes_on(tracker_rig) -> None:
    rig = tracker_rig()
    first = rig.tracker()
    second = rig.tracker()
    rig.spin_until(lambda: second.duplicate_of == first.incarnation
                   and any('second tracker' in w for w in rig.warnings()))
    assert first.duplicate_of is None and second.born > first.born
    rig.drain()
    assert sum('refusing to drive' in m.msg for m in rig.logs if m.level == Log.ERROR) == 1
    # A plan whose start has passed: the first misses its departure and asks once; the
    # second computes nothing, publishes no command and makes no request.
    rig.plan(start=1.0)
    rig.set_clock(5.0, (first, second))
    for k in range(5):
        commands = len(rig.commands)
        rig.odom_pub.publish(odometry(5.0 + 0.1 * k, 0.0))
        rig.spin_until(lambda: len(rig.commands) > commands)
        rig.drain(10)
        assert len(rig.commands) == commands + 1              # only the first answers
    rig.spin_until(lambda: rig.requests >= 1)
    rig.drain()
    assert rig.requests == 1
    mine = [values_of(s) for s in rig.statuses
            if values_of(s)['incarnation'] == second.incarnation]
    assert mine and all(v['duplicate_of'] == first.incarnation and v['state'] == 'waiting'
                        for v in mine)
    # The first tracker ends: the second takes over.
    rig.executor.remove_node(first)
    rig.nodes.remove(first)
    first.destroy_node()
    rig.spin_until(lambda: second.count_publishers('/robot1/tracker_claim') == 1)
    rig.plan(start=7.0)
    rig.set_clock(7.0, (second,))
    command, status = rig.step(odometry(7.0, 0.0))
    assert values_of(status)['incarnation'] == second.incarnation
    assert values_of(status)['state'] == 'tracking' and command.linear.x > 0.0
    assert second.duplicate_of is None


@pytest.mark.ros
def test_plan_on_another_clock_warns_once_naming_both(tracker_rig) -> None:
    rig = tracker_rig()
    node = rig.tracker()
    rig.set_clock(10.0, (node,))
    rig.plan(start=1.8e9)                                     # a wall-clock start
    rig.plan(start=1.9e9)
    rig.plan(start=20.0)
    rig.drain()
    mismatch = [w for w in rig.warnings() if 'clock mismatch' in w]
    assert len(mismatch) == 1
    assert 'sim time (/clock)' in mismatch[0] and '1800000000.000 s' in mismatch[0]
    assert 'apparently wall time' in mismatch[0]
    assert '10.000 s' in mismatch[0]


@pytest.mark.ros
def test_tracker_diagnostics(tracker_rig) -> None:
    rig = tracker_rig()
    node = rig.tracker()
    arrays: list[DiagnosticArray] = []
    rig.tester.create_subscription(DiagnosticArray, '/diagnostics', arrays.append, 10)
    rig.plan(start=1.0)
    rig.set_clock(1.0, (node,))
    rig.step(odometry(1.0, 0.0))
    rig.spin_until(lambda: any(values_of(a.status[0]).get('plan_start') == '1.000000000'
                               for a in arrays))
    status = next(a.status[0] for a in arrays
                  if values_of(a.status[0]).get('plan_start') == '1.000000000')
    values = values_of(status)
    assert status.name == '/robot1/tracker: tracking' and status.hardware_id == 'robot1'
    assert values['state'] == 'tracking' and float(values['tube_level']) >= 0.0
    assert values['odom_stale'] == 'false' and float(values['odom_age_s']) == 0.0
    assert values['incarnation'] == node.incarnation
    rig.step(odometry(1.1, math.nan))
    assert node.diagnostics_message().status[0].level == DiagnosticStatus.ERROR


# ---------------------------------------------------------------- monitor

THREE = {'robot1': [[0.0, 0.0], [4.0, 0.0]], 'robot2': [[0.0, 3.0], [4.0, 3.0]],
         'robot3': [[10.0, 0.0], [10.0, 4.0]]}


def pose_message(t: float, x: float, y: float, sec: Any = None, w: float = 1.0) -> PoseStamped:
    msg = PoseStamped()
    nanoseconds = int(round(t * 1e9))
    msg.header.stamp = TimeMsg(sec=nanoseconds // 10 ** 9 if sec is None else sec,
                               nanosec=nanoseconds % 10 ** 9 if sec is None else 0)
    msg.header.frame_id = 'map'
    msg.pose.position.x, msg.pose.position.y = float(x), float(y)
    msg.pose.orientation.w = w
    return msg


class MonitorRig(RosHarness):
    """Monitors (sim time) and a tester; the tester publishes under ``namespace``."""

    def __init__(self, tmp_path: FilePath) -> None:
        super().__init__(domain_id(__file__))
        self.data = make_delays(THREE, windows={('robot1', 'robot2'): [(-3.0, 3.0)]})
        self.path = tmp_path / 'delays3.yaml'
        write_delays(self.path, self.data)
        self.tester = self.node('tester')
        self.logs: list[Log] = []
        self.tester.create_subscription(Log, '/rosout', self.logs.append, 200)

    def monitor(self, namespace: str = '', **overrides: Any) -> MonitorNode:
        parameters = {'use_sim_time': True, **overrides}
        return self.add(MonitorNode(
            context=self.context, namespace=namespace,
            cli_args=['--ros-args', '--params-file', str(self.path)],
            parameter_overrides=[Parameter(k, value=v) for k, v in parameters.items()]))

    def warnings(self, name: str) -> list[str]:
        return [m.msg for m in self.logs if m.level == Log.WARN and m.name == name]


@pytest.fixture
def monitor_rig(tmp_path: FilePath) -> Iterator[Callable[[], MonitorRig]]:
    """Make monitor harnesses on the file's next domain ids; close them after the test."""
    with closing_factory(lambda: MonitorRig(tmp_path)) as make:
        yield make


@pytest.mark.ros
def test_two_fleets_in_two_namespaces_do_not_mix(monitor_rig) -> None:
    rig = monitor_rig()
    fleet_a = rig.monitor('fleet_a', use_sim_time=False)           # timers on wall time
    fleet_b = rig.monitor('fleet_b', use_sim_time=False)
    for node in (fleet_a, fleet_b):
        for spec in SPECS_OF_MONITOR:
            assert node.describe_parameter(spec).description, spec
    assert fleet_a.describe_parameter('cmd_vel_stamped').read_only
    assert fleet_a.describe_parameter('path_max_points').integer_range[0].from_value == 2
    assert fleet_a.describe_parameter('tube_level_limit').floating_point_range[0].from_value == 1
    pub = rig.tester.create_publisher
    poses = {r: pub(PoseStamped, f'/fleet_a/{r}/pose', 10) for r in THREE}
    minima: dict[str, list[float]] = {'fleet_a': [], 'fleet_b': []}
    markers: list[MarkerArray] = []
    subs = [rig.tester.create_subscription(Float64, f'/{ns}/min_distance',
                                           lambda m, ns=ns: minima[ns].append(m.data), 10)
            for ns in minima]
    subs.append(rig.tester.create_subscription(MarkerArray, '/fleet_a/markers',
                                               markers.append, 10))
    rig.spin_until(lambda: all(p.get_subscription_count() == 1 for p in poses.values())
                   and all(s.get_publisher_count() == 1 for s in subs))
    for robot, (x, y) in {'robot1': (0.0, 0.0), 'robot2': (3.0, 4.0),
                          'robot3': (6.0, 8.0)}.items():
        poses[robot].publish(pose_message(1.0, x, y))
    rig.spin_until(lambda: fleet_a.rounds == 1 and len(minima['fleet_a']) == 1)
    rig.drain()
    assert minima['fleet_a'] == [pytest.approx(5.0)] and minima['fleet_b'] == []
    assert fleet_b.rounds == 0 and fleet_a.min_distance == pytest.approx(5.0)
    rig.spin_until(lambda: any(len(m.markers) > 3 for m in markers))   # footprints in fleet_a


@pytest.mark.ros
def test_monitor_bad_poses_clock_and_a_second_tracker(monitor_rig) -> None:
    rig = monitor_rig()
    node = rig.monitor()
    pub = rig.tester.create_publisher
    poses = {r: pub(PoseStamped, f'/{r}/pose', 10) for r in THREE}
    status_pub = pub(DiagnosticStatus, '/robot2/tracker_status', 10)
    clock_pub = pub(Clock, '/clock', 10)
    alarms: list[DiagnosticStatus] = []
    arrays: list[DiagnosticArray] = []
    rig.tester.create_subscription(DiagnosticStatus, '/safety_alarm', alarms.append, LATCHED)
    rig.tester.create_subscription(DiagnosticArray, '/diagnostics', arrays.append, 10)
    rig.spin_until(lambda: bool(alarms) and status_pub.get_subscription_count() == 1
                   and clock_pub.get_subscription_count() == 1
                   and all(p.get_subscription_count() == 1 for p in poses.values()))
    clock_pub.publish(Clock(clock=TimeMsg(sec=2)))
    rig.spin_until(lambda: node.get_clock().now().nanoseconds == 2 * 10 ** 9)
    clock_pub.publish(Clock(clock=TimeMsg(sec=WRAPPED_SEC)))
    rig.spin_until(lambda: clock_rejections(node)['negative'] == 1)
    assert node.get_clock().now().nanoseconds == 2 * 10 ** 9
    far = {'robot2': (0.0, 3.0), 'robot3': (10.0, 0.0)}
    for msg in (pose_message(1.0, math.nan, 0.0), pose_message(1.0, math.inf, 0.0),
                pose_message(1.0, 0.0, 0.0, w=math.nan), pose_message(1.0, 0.0, 0.0, sec=-3)):
        poses['robot1'].publish(msg)
        for robot, (x, y) in far.items():
            poses[robot].publish(pose_message(1.0, x, y))
    rig.drain(60)
    assert node.rounds == 0 and 'robot1' not in node._poses
    for robot, (x, y) in {'robot1': (0.0, 0.0), **far}.items():
        poses[robot].publish(pose_message(1.0, x, y))
    rig.spin_until(lambda: node.rounds == 1)
    rig.drain()
    ignored = [w for w in rig.warnings('monitor') if w.startswith('pose of robot1 ignored')]
    assert len(ignored) == 2 and 'non-finite' in ignored[0] and 'negative' in ignored[1]
    # Two incarnations on robot2's tracker_status: the second one's alarm state is ignored.

    def status(incarnation: str, state: str) -> DiagnosticStatus:
        return DiagnosticStatus(name='robot2', level=DiagnosticStatus.OK, values=[
            KeyValue(key='state', value=state), KeyValue(key='tube_level', value='0.5'),
            KeyValue(key='progress_lag', value='0'), KeyValue(key='tau', value='nan'),
            KeyValue(key='incarnation', value=incarnation)])
    status_pub.publish(status('first', 'waiting'))
    rig.spin_until(lambda: 'robot2' in node._supervisor._reports)
    for _ in range(3):
        status_pub.publish(status('second', 'stale_odom'))
    rig.drain(60)
    assert not node.decision.alarm
    assert sum('second tracker reports for robot2' in w for w in rig.warnings('monitor')) == 1
    status_pub.publish(status('first', 'stale_odom'))
    rig.spin_until(lambda: node.decision.alarm)
    # /diagnostics: the minimum distance of the last round and the alarms.
    rig.spin_until(lambda: any(values_of(a.status[0]).get('alarms') == 'stale_odom'
                               for a in arrays if a.status))
    values = values_of(next(a.status[0] for a in arrays if a.status
                            and values_of(a.status[0]).get('alarms') == 'stale_odom'))
    assert float(values['min_distance']) == pytest.approx(3.0)
    assert values['held'] == 'robot1,robot2' and values['stopped'] == 'robot1,robot2'


SPECS_OF_MONITOR = ('marker_period', 'path_spacing', 'path_max_points', 'safety_stop',
                    'stop_scope', 'input_timeout', 'tube_level_limit', 'cmd_vel_stamped',
                    'delays_file')


# ---------------------------------------------------------------- node processes

def node_command(module: str, path: FilePath, *extra: str) -> list[str]:
    return [sys.executable, '-m', f'skidsync_ros.nodes.{module}', '--ros-args',
            '--params-file', str(path), *extra]


@pytest.mark.multiprocess
def test_misspelt_parameter_exits_2_naming_the_nearest(tmp_path: FilePath) -> None:
    path = tmp_path / 'delays.yaml'
    write_delays(path, fleet())
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=str(domain_id(__file__)))
    for module, extra, expected in [
            ('tracker', ['-r', '__ns:=/robot1', '-p', 'odom_timout:=2.0'],
             "unknown parameter 'odom_timout' (did you mean 'odom_timeout'?)"),
            ('monitor', ['-p', 'stop_scop:=component'],
             "unknown parameter 'stop_scop' (did you mean 'stop_scope'?)"),
            ('monitor', ['-p', 'use_sim_time:=notabool'], "key 'use_sim_time'")]:
        result = subprocess.run(node_command(module, path, *extra), env=env,
                                capture_output=True, text=True, timeout=60)
        lines = [line for line in (result.stdout + result.stderr).splitlines() if line.strip()]
        assert result.returncode == 2, lines
        assert len(lines) == 1 and expected in lines[0] and 'ERROR' in lines[0], lines


@pytest.mark.multiprocess
@pytest.mark.parametrize('module', ['tracker', 'monitor'])
def test_sigint_and_sigterm_stop_a_node_with_exit_0(tmp_path: FilePath, module: str) -> None:
    path = tmp_path / 'delays.yaml'
    write_delays(path, fleet())
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=str(domain_id(__file__)),
               PYTHONUNBUFFERED='1')
    ready = 'tracking for robot1' if module == 'tracker' else 'monitoring 2 robots'
    # Short periods: the node publishes from its timers all the time (wall clock), which is
    # when rclpy's own handlers made publish fail on an invalid context.
    extra = (['-r', '__ns:=/robot1', '-p', 'odom_timeout:=0.05'] if module == 'tracker'
             else ['-p', 'marker_period:=0.01'])
    for number in (signal.SIGINT, signal.SIGTERM):
        process = subprocess.Popen(node_command(module, path, *extra), env=env,
                                   stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            output = ProcessOutput(process)
            output.until(ready)
            if module == 'tracker':                   # stale: zero commands from the timer
                output.until('no odometry')
            process.send_signal(number)
            text = output.finish()
        finally:
            if process.poll() is None:
                process.kill()
                process.wait(timeout=30)
        assert process.returncode == 0, (number, text)
        assert 'Traceback' not in text and 'FATAL' not in text, text


@pytest.mark.ros
def test_a_tree_handed_over_as_overrides_without_a_file(rig_factory) -> None:
    """In-process tools pass the delays tree as parameter overrides: no file to check."""
    from skidsync_ros.core.io.delays import delays_to_parameters

    def flat(prefix: str, value: Any) -> Any:
        if isinstance(value, dict):
            for key, item in value.items():
                yield from flat(f'{prefix}.{key}' if prefix else key, item)
        else:
            yield prefix, value

    rig = rig_factory()
    tree = dict(flat('', delays_to_parameters(fleet())))
    node = rig.node('overrides', parameter_overrides=[
        Parameter(k, value=v) for k, v in tree.items()])
    data = delays_from_node(node, [])
    assert data.robots == ['robot1', 'robot2'] and data.departure_tolerance == 0.3
    assert node.describe_parameter('gamma').read_only
    broken = dict(tree, gamma=-1.0)
    with pytest.raises(InputError, match=r"<parameter overrides>, key 'gamma'"):
        delays_from_node(rig.node('broken', parameter_overrides=[
            Parameter(k, value=v) for k, v in broken.items()]), [])


@pytest.mark.ros
def test_a_plan_with_a_negative_start_is_refused(tracker_rig) -> None:
    rig = tracker_rig()
    node = rig.tracker()
    plan = plan_message(rig.data, 1.0)
    plan.header.stamp = TimeMsg(sec=WRAPPED_SEC)
    rig.plan_pub.publish(plan)
    rig.spin_until(lambda: any('plan refused' in m.msg for m in rig.logs))
    assert node._controller.trajectory is None and node._plan_key is None
    rig.plan(start=2.0)                                      # a valid plan is taken
    assert values_of(rig.statuses[-1])['plan_start'] == '2.000000000'


GRANT = (True, 'request_time=2.000000000 start_time=5.000000000 delay=3.000000000 '
         'binding=none edge=none offset=none sequence=2 mode=exact new=true; '
         'robot1 departs at its request')


@pytest.mark.ros
@pytest.mark.parametrize('kind', ['robot_moving', 'busy', 'clock_jump', 'duplicate_tracker'])
def test_a_refused_missed_departure_request_is_asked_again_after_the_next_status(
        tracker_rig, kind: str) -> None:
    """A request that overtook its missed_departure status is refused; the next one is not."""
    rig = tracker_rig()
    node = rig.tracker()
    rig.answers = [(False, f'error={kind}; nothing changed'), GRANT]
    rig.plan(start=1.0)
    rig.set_clock(2.0, (node,))
    _, status = rig.step(odometry(2.0, 0.0))            # 1 s late, tolerance 0.3 s
    assert values_of(status)['state'] == 'missed_departure'
    rig.spin_until(lambda: rig.requests >= 1)
    rig.drain()
    assert rig.requests == 1                            # no new call before a new status
    assert rig.answers == [GRANT]
    rig.set_clock(2.1, (node,))
    _, status = rig.step(odometry(2.1, 0.0))            # the status, then the call again
    assert values_of(status)['state'] == 'missed_departure'
    rig.spin_until(lambda: rig.requests >= 2)
    rig.spin_until(lambda: any(m.msg.startswith('request_start granted: ') for m in rig.logs))
    assert rig.answers == []
    for k in range(3):                                  # granted: never asked again
        rig.set_clock(2.2 + 0.1 * k, (node,))
        rig.step(odometry(2.2 + 0.1 * k, 0.0))
    rig.drain()
    assert rig.requests == 2
    refusals = [m.msg for m in rig.logs if m.msg.startswith('request_start refused: ')]
    assert refusals == [f'request_start refused: error={kind}; nothing changed; '
                        'asking again after the next status']
    rig.plan(start=5.0)                                  # the coordinator's new plan
    assert values_of(rig.statuses[-1])['plan_start'] == '5.000000000'
    rig.set_clock(5.0, (node,))
    command, status = rig.step(odometry(5.0, 0.0))
    assert values_of(status)['state'] == 'tracking' and command.linear.x > 0.0
    rig.drain()
    assert rig.requests == 2


@pytest.mark.ros
def test_a_final_refusal_is_not_asked_again(tracker_rig) -> None:
    """A refusal outside RETRY_REFUSALS (no admissible start) is logged; no call follows."""
    rig = tracker_rig()
    node = rig.tracker()
    rig.answers = [(False, 'error=no_feasible_start; robot1 has no admissible start'), GRANT]
    rig.plan(start=1.0)
    for k in range(4):
        rig.set_clock(2.0 + 0.1 * k, (node,))
        _, status = rig.step(odometry(2.0 + 0.1 * k, 0.0))
        assert values_of(status)['state'] == 'missed_departure'
        rig.spin_until(lambda: rig.requests >= 1)
        rig.drain()
    assert rig.requests == 1 and rig.answers == [GRANT]
