"""
/diagnostics of the coordinator, a tracker and the monitor, through real nodes on rclpy.

Every node publishes diagnostic_msgs/DiagnosticArray on the absolute ``/diagnostics`` once
per second of the steady clock (skidsync_ros/nodes/diagnostics.py); the levels and
messages come from skidsync_ros/core/online/health.py (its own tests: test_health.py).
These tests check what reaches the topic: the status names (``<node>: <what>``), the
hardware ids, the keys, and that a level changes when its condition changes: a backward
``/clock`` (coordinator WARN for one report), a state file that cannot be written
(ERROR until the next good write), odometry that stops (tracker WARN, mode fault), two
robots closer than 2 gamma (monitor ERROR), a coordinator on another clock (tracker's
clock status WARN and one warning naming both clocks).

The spin guard of :class:`support.ros_harness.RosHarness` only turns a hang into a
failure; the 1 Hz reports are waited for, never timed.
"""

from __future__ import annotations

from pathlib import Path as FilePath
import shutil
from typing import Any, Callable

from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
import pytest
from rcl_interfaces.msg import Log
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from std_srvs.srv import Trigger

from support.fixtures import make_delays
from skidsync_ros.core.io.delays import write_delays
from skidsync_ros.nodes.coordinator import Coordinator
from skidsync_ros.nodes.monitor import MonitorNode
from skidsync_ros.nodes.tracker import TrackerNode
from support.ros_harness import closing_factory, domain_id, RosHarness, stamp

pytestmark = pytest.mark.ros

WAYPOINTS = {'robot1': [[0.0, 0.0], [0.4, 0.0]], 'robot2': [[5.0, 5.0], [5.0, 6.0]]}
WINDOWS = {('robot1', 'robot2'): [(-3.0, 3.0)]}

GRANTS_KEYS = ['grants', 'grants_given', 'pending_requests', 'queue_depth', 'queue_limit',
               'busy_answers', 'clock_guard_drops', 'clock_behind', 'contested', 'clock']
STATE_KEYS = ['state_file', 'last_write', 'last_write_ok', 'last_error']
TRACKING_KEYS = ['mode', 'state', 'tube_level', 'tube_schedule', 'odom_age_s', 'odom_stale',
                 'odom_timeout_s', 'plan_start', 'incarnation']
CLOCK_KEYS = ['clock', 'coordinator_clock', 'plan_start_from_now_s']
SAFETY_KEYS = ['min_distance', 'safety_distance', 'margin', 'rounds', 'alarms', 'stopped',
               'held', 'safety_stop']

GRANTS = '/coordinator: grants'
STATE = '/coordinator: state file'
TRACKING = '/robot1/tracker: tracking'
CLOCK = '/robot1/tracker: clock'
SAFETY = '/monitor: safety'


def values_of(status: DiagnosticStatus) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def odometry(t: float, x: float = 0.0, y: float = 0.0) -> Odometry:
    msg = Odometry()
    msg.header.stamp = stamp(t)
    msg.header.frame_id = 'robot1/odom'
    msg.pose.pose.position.x, msg.pose.pose.position.y = x, y
    msg.pose.pose.orientation.w = 1.0
    return msg


def pose(t: float, x: float, y: float) -> PoseStamped:
    msg = PoseStamped()
    msg.header.stamp = stamp(t)
    msg.header.frame_id = 'map'
    msg.pose.position.x, msg.pose.position.y = x, y
    msg.pose.orientation.w = 1.0
    return msg


class Fleet(RosHarness):
    """Some of coordinator, tracker of robot1 and monitor, and a tester, on one domain."""

    def __init__(self, tmp_path: FilePath, coordinator: bool = False, tracker: bool = False,
                 monitor: bool = False, coordinator_sim_time: bool = True) -> None:
        self.data = make_delays(WAYPOINTS, windows=WINDOWS)
        self.delays = tmp_path / 'delays.yaml'
        write_delays(self.delays, self.data)
        self.state_dir = tmp_path / 'state'
        self.state_dir.mkdir()
        self.state_file = self.state_dir / 'grants.json'
        super().__init__(domain_id(__file__))
        cli_args = ['--ros-args', '--params-file', str(self.delays)]
        self.nodes_by_name: dict[str, Any] = {}
        if coordinator:
            self.coordinator = self.add(Coordinator(
                context=self.context, cli_args=cli_args, parameter_overrides=[
                    Parameter('use_sim_time', value=coordinator_sim_time),
                    Parameter('state_file', value=str(self.state_file))]),
                sim_time=coordinator_sim_time)
        if tracker:
            self.tracker = self.add(TrackerNode(
                context=self.context, namespace='robot1', cli_args=cli_args,
                parameter_overrides=[Parameter('use_sim_time', value=True)]), sim_time=True)
        if monitor:
            self.monitor = self.add(MonitorNode(
                context=self.context, cli_args=cli_args,
                parameter_overrides=[Parameter('use_sim_time', value=True)]), sim_time=True)
        self.add_tester()
        self.arrays: list[DiagnosticArray] = []
        self.logs: list[Log] = []
        sub, pub = self.tester.create_subscription, self.tester.create_publisher
        self.diagnostics_sub = sub(DiagnosticArray, '/diagnostics', self.arrays.append, 100)
        self.log_sub = sub(Log, '/rosout', self.logs.append, 200)
        self.odom_pub = pub(Odometry, '/robot1/odom', 10)
        self.pose_pubs = {robot: pub(PoseStamped, f'/{robot}/pose', 10) for robot in WAYPOINTS}
        self.clients = {robot: self.tester.create_client(Trigger, f'/{robot}/request_start')
                        for robot in WAYPOINTS}

    def wait_status(self, name: str, condition: Callable[[DiagnosticStatus], bool],
                    after: int = 0) -> tuple[int, DiagnosticStatus]:
        """Spin until an array at index >= ``after`` holds ``name`` meeting ``condition``."""
        found: list[tuple[int, DiagnosticStatus]] = []

        def seen() -> bool:
            for index in range(after, len(self.arrays)):
                for status in self.arrays[index].status:
                    if status.name == name and condition(status):
                        found.append((index, status))
                        return True
            return False
        self.spin_until(seen)
        return found[0]

    def request(self, robot: str) -> Trigger.Response:
        client = self.clients[robot]
        self.spin_until(client.service_is_ready)
        future = client.call_async(Trigger.Request())
        self.spin_until(future.done)
        return future.result()

    def warnings(self, text: str) -> list[str]:
        return [log.msg for log in self.logs if log.level == Log.WARN and text in log.msg]


@pytest.fixture
def fleet(tmp_path: FilePath):
    paths = iter(range(100))

    def make(**kwargs: Any) -> Fleet:
        path = tmp_path / f'fleet{next(paths)}'
        path.mkdir()
        return Fleet(path, **kwargs)

    with closing_factory(make) as factory:
        yield factory


def level(status: DiagnosticStatus) -> bytes:
    return status.level


def is_level(expected: bytes) -> Callable[[DiagnosticStatus], bool]:
    return lambda status: level(status) == expected


def test_names_levels_keys_and_the_coordinator_changes(fleet) -> None:
    rig = fleet(coordinator=True, tracker=True, monitor=True)
    rig.set_clock(5.0)
    # One report of each node, with its documented names, hardware ids and keys.
    _, grants = rig.wait_status(GRANTS, lambda s: True)
    _, state = rig.wait_status(STATE, lambda s: True)
    _, clock = rig.wait_status(CLOCK, lambda s: values_of(s)['coordinator_clock'] != '')
    _, tracking = rig.wait_status(TRACKING, lambda s: True)
    _, safety = rig.wait_status(SAFETY, lambda s: True)
    assert [list(values_of(s)) for s in (grants, state, tracking, clock, safety)] == [
        GRANTS_KEYS, STATE_KEYS, TRACKING_KEYS, CLOCK_KEYS, SAFETY_KEYS]
    assert [s.hardware_id for s in (grants, state, tracking, clock, safety)] == [
        '', '', 'robot1', 'robot1', '']
    assert level(grants) == DiagnosticStatus.OK and values_of(grants)['clock'] == 'sim_time'
    assert level(state) == DiagnosticStatus.OK
    assert values_of(state)['state_file'] == str(rig.state_file)
    assert level(clock) == DiagnosticStatus.OK and clock.message == 'clocks agree'
    assert values_of(clock)['coordinator_clock'] == values_of(clock)['clock'] == 'sim_time'
    assert values_of(tracking)['mode'] == 'waiting' and values_of(tracking)['plan_start'] == ''
    assert level(safety) == DiagnosticStatus.WARN                   # no pose round yet
    assert values_of(safety)['safety_distance'] == f'{rig.data.safety_distance:.6g}'

    # A grant: counted, stored in the state file, and the tracker reports its plan start.
    answer = rig.request('robot1')
    assert answer.success, answer.message
    start = rig.coordinator.book.grants()['robot1'].start_time
    rig.wait_status(STATE, lambda s: values_of(s)['last_write'] == 'ok'
                    and level(s) == DiagnosticStatus.OK)
    rig.wait_status(GRANTS, lambda s: values_of(s)['grants'] == '1'
                    and values_of(s)['grants_given'] == '1')
    rig.wait_status(TRACKING, lambda s: values_of(s)['plan_start'] == f'{start:.9f}')

    # A backward /clock is refused by the guard: WARN in the next report, OK after it.
    rig.clock_pub.publish(Clock(clock=TimeMsg(sec=2)))
    index, warned = rig.wait_status(GRANTS, is_level(DiagnosticStatus.WARN), len(rig.arrays))
    assert values_of(warned)['clock_guard_drops'] == '1'
    assert warned.message == '1 /clock messages refused since the last report'
    rig.wait_status(GRANTS, is_level(DiagnosticStatus.OK), index + 1)

    # The state file's directory disappears: the next grant fails, ERROR until a good write.
    shutil.rmtree(rig.state_dir)
    refused = rig.request('robot2')
    assert not refused.success and 'state_write_failed' in refused.message
    _, failed = rig.wait_status(STATE, is_level(DiagnosticStatus.ERROR), len(rig.arrays))
    assert values_of(failed)['last_write_ok'] == 'false'
    assert 'no longer exists' in values_of(failed)['last_error']
    assert failed.message.startswith('last write failed: cannot write state file')
    rig.state_dir.mkdir()
    assert rig.request('robot2').success
    rig.wait_status(STATE, lambda s: level(s) == DiagnosticStatus.OK
                    and values_of(s)['last_write'] == 'ok', len(rig.arrays))


def test_tracker_warns_while_its_odometry_is_stale(fleet) -> None:
    rig = fleet(tracker=True)
    rig.spin_until(lambda: rig.odom_pub.get_subscription_count() > 0)
    rig.set_clock(1.0)
    rig.odom_pub.publish(odometry(1.0))
    _, fresh = rig.wait_status(TRACKING, lambda s: values_of(s)['odom_age_s'] == '0.000')
    assert level(fresh) == DiagnosticStatus.OK and values_of(fresh)['odom_stale'] == 'false'
    assert values_of(fresh)['mode'] == 'waiting'
    # No odometry while the clock runs on past odom_timeout (1 s): WARN, mode fault.
    for step in range(1, 9):
        rig.set_clock(1.0 + 0.25 * step)
        rig.drain(3)
    _, stale = rig.wait_status(TRACKING, is_level(DiagnosticStatus.WARN), len(rig.arrays))
    assert values_of(stale)['odom_stale'] == 'true' and values_of(stale)['mode'] == 'fault'
    assert stale.message == 'no odometry for 1 s: holding still'
    assert float(values_of(stale)['odom_age_s']) == pytest.approx(2.0)
    # Odometry again: OK.
    rig.odom_pub.publish(odometry(3.0))
    _, back = rig.wait_status(TRACKING, is_level(DiagnosticStatus.OK), len(rig.arrays))
    assert values_of(back)['odom_stale'] == 'false' and values_of(back)['mode'] == 'waiting'


def test_monitor_errs_below_two_gamma(fleet) -> None:
    rig = fleet(monitor=True)
    rig.spin_until(lambda: all(p.get_subscription_count() > 0 for p in rig.pose_pubs.values()))
    rig.set_clock(1.0)
    _, waiting = rig.wait_status(SAFETY, lambda s: True)
    assert level(waiting) == DiagnosticStatus.WARN and values_of(waiting)['rounds'] == '0'
    rig.pose_pubs['robot1'].publish(pose(1.0, 0.0, 0.0))
    rig.pose_pubs['robot2'].publish(pose(1.0, 3.0, 4.0))
    _, apart = rig.wait_status(SAFETY, lambda s: values_of(s)['rounds'] == '1')
    assert level(apart) == DiagnosticStatus.OK
    assert float(values_of(apart)['min_distance']) == pytest.approx(5.0)
    assert float(values_of(apart)['margin']) == pytest.approx(5.0 - rig.data.safety_distance,
                                                              abs=1e-5)
    rig.set_clock(1.1)
    rig.pose_pubs['robot1'].publish(pose(1.1, 0.0, 0.0))
    rig.pose_pubs['robot2'].publish(pose(1.1, 0.5, 0.0))         # 0.5 m < 2 gamma = 0.8602 m
    _, close = rig.wait_status(SAFETY, lambda s: values_of(s)['rounds'] == '2')
    assert level(close) == DiagnosticStatus.ERROR
    assert 'minimum distance 0.5000 m below 2 gamma = 0.8602 m' in close.message
    assert float(values_of(close)['min_distance']) == pytest.approx(0.5)


def test_tracker_on_another_clock_than_the_coordinator_warns_once(fleet) -> None:
    rig = fleet(coordinator=True, tracker=True, coordinator_sim_time=False)
    rig.set_clock(10.0)
    _, clock = rig.wait_status(CLOCK, lambda s: values_of(s)['coordinator_clock'] != '')
    assert level(clock) == DiagnosticStatus.WARN
    assert values_of(clock)['coordinator_clock'] == 'wall_time'
    assert values_of(clock)['clock'] == 'sim_time'
    rig.spin_until(lambda: rig.warnings('clock mismatch'))
    # A grant on wall time (a start decades from sim time 10 s) is not warned about again.
    assert rig.request('robot1').success
    start = rig.coordinator.book.grants()['robot1'].start_time
    rig.wait_status(TRACKING, lambda s: values_of(s)['plan_start'] != ''
                    and abs(float(values_of(s)['plan_start']) - start) < 1e-6)
    _, both = rig.wait_status(CLOCK, lambda s: 'plan start' in s.message, len(rig.arrays))
    assert level(both) == DiagnosticStatus.WARN
    rig.drain()
    mismatch = rig.warnings('clock mismatch')
    assert len(mismatch) == 1
    assert 'wall time (use_sim_time false)' in mismatch[0]
    assert 'sim time (/clock)' in mismatch[0]


def test_two_fleets_report_apart_and_each_tracker_reads_its_own_schedule(fleet) -> None:
    """
    /fleet_a's coordinator on wall time, /fleet_b's on sim time, a sim-time tracker in each.

    The status names carry the namespace on the one global /diagnostics; each tracker reads
    the schedule of its parent namespace only: the tracker of fleet_a warns (once, naming
    both clocks), that of fleet_b never hears fleet_a's wall clock.
    """
    rig = fleet()
    cli_args = ['--ros-args', '--params-file', str(rig.delays)]
    for name, sim_time in (('fleet_a', False), ('fleet_b', True)):
        rig.add(Coordinator(context=rig.context, namespace=name, cli_args=cli_args,
                            parameter_overrides=[Parameter('use_sim_time', value=sim_time)]),
                sim_time=sim_time)
        rig.add(TrackerNode(context=rig.context, namespace=f'{name}/robot1', cli_args=cli_args,
                            parameter_overrides=[Parameter('use_sim_time', value=True)]),
                sim_time=True)
    rig.set_clock(10.0)

    def heard(status: DiagnosticStatus) -> bool:
        return values_of(status)['coordinator_clock'] != ''
    _, clock_a = rig.wait_status('/fleet_a/robot1/tracker: clock', heard)
    _, clock_b = rig.wait_status('/fleet_b/robot1/tracker: clock', heard)
    rig.wait_status('/fleet_a/coordinator: grants', lambda s: values_of(s)['clock']
                    == 'wall_time')
    rig.wait_status('/fleet_b/coordinator: grants', lambda s: values_of(s)['clock']
                    == 'sim_time')
    assert level(clock_a) == DiagnosticStatus.WARN
    assert values_of(clock_a)['coordinator_clock'] == 'wall_time'
    assert level(clock_b) == DiagnosticStatus.OK and clock_b.message == 'clocks agree'
    rig.drain()
    assert {values_of(s)['coordinator_clock'] for array in rig.arrays for s in array.status
            if s.name == '/fleet_b/robot1/tracker: clock'} == {'sim_time'}
    assert not any(s.name.startswith('/robot1/') or s.name.startswith('/coordinator')
                   for array in rig.arrays for s in array.status)
    mismatch = [log for log in rig.logs if log.level == Log.WARN
                and 'clock mismatch' in log.msg]
    assert [log.name for log in mismatch] == ['fleet_a.robot1.tracker']
