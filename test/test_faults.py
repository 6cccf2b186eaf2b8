"""
Fault injection against the real monitor: the safety alarm, the stop and the hold.

Each test has its own rclpy Context and DDS domain (ids 105-113, handed out by
``support.ros_harness.domain_id``). The monitor runs on sim
time; the tester publishes ``/clock``, so every timeout here is in sim time and the tests
advance it step by step. Real trackers run in-process (stale odometry, dropped commands)
or in their own process (``kill -9``), the real simulation in-process; distances, tube
levels and tracker statuses otherwise come from fake publishers.
"""

from __future__ import annotations

import math
import os
from pathlib import Path as FilePath
import signal
import subprocess
import sys
from typing import Any, Optional

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, Twist
from nav_msgs.msg import Odometry, Path
import numpy as np
import pytest
from rclpy.parameter import Parameter
from std_msgs.msg import Bool, Float64, String
import yaml

from skidsync_ros.core.io.delays import DelaysData, write_delays
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.nodes.monitor import MonitorNode
from skidsync_ros.nodes.rosconv import LATCHED
from skidsync_ros.nodes.simulation import Simulation
from skidsync_ros.nodes.tracker import TrackerNode
from support.fixtures import make_delays
from support.ros_harness import closing_factory, domain_id, RosHarness, stamp

WAYPOINTS = {'robot1': [[0.0, 0.0], [4.0, 0.0]],
             'robot2': [[0.0, 3.0], [4.0, 3.0]],
             'robot3': [[10.0, 0.0], [10.0, 4.0]]}
# robot1 and robot2 could meet; robot3 meets nobody.
WINDOWS = {('robot1', 'robot2'): [(-3.0, 3.0)]}
ROBOTS = tuple(WAYPOINTS)
TS = 0.1


def fleet() -> DelaysData:
    """Return the fixture fleet; robot1's tube allows the pre-departure history at departure."""
    data = make_delays(WAYPOINTS, windows=WINDOWS, sampling_time=TS)
    data.tube.corner_level_max = 5.0
    data.tube_levels['robot1'] = np.array([[0.0, 5.0], [1.0, 1.0]])
    return data


def values_of(status: DiagnosticStatus) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def level_of(status: DiagnosticStatus) -> int:
    return status.level[0] if isinstance(status.level, bytes) else int(status.level)


class Harness(RosHarness):
    """A monitor (and optionally more nodes) in one context, with a tester node."""

    guard = 60.0
    drain_rounds = 20

    def __init__(self, tmp_path: FilePath, monitor: Optional[dict[str, Any]] = None) -> None:
        self.data = fleet()
        self.params_file = tmp_path / 'delays.yaml'
        write_delays(self.params_file, self.data)
        super().__init__(domain_id(__file__))
        parameters = {'use_sim_time': True, **(monitor or {})}
        self.monitor: MonitorNode = self.add(MonitorNode(
            context=self.context, cli_args=['--ros-args', '--params-file',
                                            str(self.params_file)],
            parameter_overrides=[Parameter(k, value=v) for k, v in parameters.items()]),
            sim_time=True)
        self.add_tester()
        pub = self.tester.create_publisher
        self.pose_pubs = {r: pub(PoseStamped, f'/{r}/pose', 10) for r in ROBOTS}
        self.status_pubs = {r: pub(DiagnosticStatus, f'/{r}/tracker_status', 10)
                            for r in ROBOTS}
        self.level_pubs = {r: pub(Float64, f'/{r}/tube_level', 10) for r in ROBOTS}
        self.alarms: list[DiagnosticStatus] = []
        self.holds: list[str] = []
        self.commands: dict[str, list[Twist]] = {r: [] for r in ROBOTS}
        self.flags: dict[str, list[bool]] = {r: [] for r in ROBOTS}
        sub = self.tester.create_subscription
        sub(DiagnosticStatus, '/safety_alarm', self.alarms.append, LATCHED)
        sub(String, '/departure_hold', lambda m: self.holds.append(m.data), LATCHED)
        self.cmd_subs = {r: sub(Twist, f'/{r}/cmd_vel', self.commands[r].append, 10)
                         for r in ROBOTS}
        for robot in ROBOTS:
            sub(Bool, f'/{robot}/safety_stop',
                lambda m, r=robot: self.flags[r].append(m.data), LATCHED)
        self.spin_until(lambda: bool(self.alarms) and bool(self.holds)
                        and self.clock_pub.get_subscription_count() > 0
                        and all(p.get_subscription_count() > 0
                                for p in (*self.status_pubs.values(),
                                          *self.level_pubs.values(),
                                          *self.pose_pubs.values())))

    def tick(self, count: int = 1) -> None:
        """Advance sim time by ``count`` sampling periods; wait for each stop heartbeat."""
        for _ in range(count):
            before = len(self.flags['robot3'])
            self.set_clock(round(self.now + TS, 9))
            self.spin_until(lambda: len(self.flags['robot3']) > before)

    def poses(self, positions: dict[str, tuple[float, float]]) -> None:
        """Publish one complete pose round at the current sim time."""
        rounds = self.monitor.rounds
        for robot, (x, y) in positions.items():
            msg = PoseStamped()
            msg.header.stamp = stamp(self.now)
            msg.header.frame_id = 'map'
            msg.pose.position.x, msg.pose.position.y = float(x), float(y)
            msg.pose.orientation.w = 1.0
            self.pose_pubs[robot].publish(msg)
        self.spin_until(lambda: self.monitor.rounds > rounds)

    def alarm(self) -> DiagnosticStatus:
        return self.alarms[-1]

    def alarm_raised(self, reason: str) -> bool:
        return bool(self.alarms) and reason in values_of(self.alarm())['reason'].split(',')

    def cleared(self) -> bool:
        return bool(self.alarms) and level_of(self.alarm()) == 0 and self.holds[-1] == ''


@pytest.fixture
def harness_factory(tmp_path: FilePath):
    with closing_factory(lambda **kwargs: Harness(tmp_path, **kwargs)) as make:
        yield make


def fake_status(state: str, tube_level: float, lag: float, tau: float,
                level: bytes = DiagnosticStatus.OK) -> DiagnosticStatus:
    status = DiagnosticStatus(name='robot2', hardware_id='robot2', level=level,
                              message=state)
    status.values = [KeyValue(key='state', value=state),
                     KeyValue(key='tube_level', value=f'{tube_level:.6g}'),
                     KeyValue(key='progress_lag', value=f'{lag:.6g}'),
                     KeyValue(key='tau', value=f'{tau:.6g}')]
    return status


def odometry(t: float, pose: tuple[float, float, float]) -> Odometry:
    msg = Odometry()
    msg.header.stamp = stamp(t)
    msg.header.frame_id = 'robot1/odom'
    msg.child_frame_id = 'robot1/base_link'
    msg.pose.pose.position.x, msg.pose.pose.position.y = pose[0], pose[1]
    msg.pose.pose.orientation.z = math.sin(0.5 * pose[2])
    msg.pose.pose.orientation.w = math.cos(0.5 * pose[2])
    return msg


def plan_message(data: DelaysData, robot: str, start: float) -> Path:
    trajectory = data.trajectories[robot]
    plan = Path()
    plan.header.stamp = stamp(start)
    plan.header.frame_id = 'map'
    for point, t in zip(trajectory.waypoints, trajectory.times):
        pose = PoseStamped()
        pose.header.stamp = stamp(start + float(t))
        pose.pose.position.x, pose.pose.position.y = float(point[0]), float(point[1])
        plan.poses.append(pose)
    return plan


class TrackerRig:
    """A real tracker for robot1 in the harness, fed with odometry by the test."""

    def __init__(self, h: Harness, **overrides: Any) -> None:
        parameters = {'use_sim_time': True, 'odom_timeout': 0.5, **overrides}
        self.h = h
        self.node: TrackerNode = h.add(TrackerNode(
            context=h.context, namespace='robot1',
            cli_args=['--ros-args', '--params-file', str(h.params_file)],
            parameter_overrides=[Parameter(k, value=v) for k, v in parameters.items()]))
        self.odom_pub = h.tester.create_publisher(Odometry, '/robot1/odom', 10)
        self.plan_pub = h.tester.create_publisher(Path, '/robot1/plan', LATCHED)
        self.statuses: list[DiagnosticStatus] = []
        h.tester.create_subscription(DiagnosticStatus, '/robot1/tracker_status',
                                     self.statuses.append, 10)
        h.spin_until(lambda: self.odom_pub.get_subscription_count() > 0
                     and self.plan_pub.get_subscription_count() > 0
                     and h.cmd_subs['robot1'].get_publisher_count() > 0)

    def step(self, pose: tuple[float, float, float]) -> DiagnosticStatus:
        """Advance the clock one period, send odometry, return the tracker's status."""
        before = len(self.statuses)
        self.h.set_clock(round(self.h.now + TS, 9), (self.node,))
        self.odom_pub.publish(odometry(self.h.now, pose))
        self.h.spin_until(lambda: len(self.statuses) > before)
        return self.statuses[-1]


# ---------------------------------------------------------------- real trackers

@pytest.mark.ros
def test_stale_odometry_raises_the_alarm_and_the_hold(harness_factory) -> None:
    h = harness_factory(monitor={'input_timeout': 5.0})
    rig = TrackerRig(h)
    for _ in range(5):
        assert values_of(rig.step((0.0, 0.0, 0.0)))['state'] == 'waiting'
    h.drain()
    assert h.cleared()
    # Odometry stops: only the clock advances.
    while not h.alarm_raised('stale_odom'):
        assert h.now < 3.0, 'no alarm'
        h.set_clock(round(h.now + TS, 9), (rig.node,))
        h.drain(3)
    assert values_of(rig.statuses[-1])['state'] == 'stale_odom'
    alarm = h.alarm()
    values = values_of(alarm)
    assert level_of(alarm) == 2 and alarm.name == 'skidsync_safety'
    assert values['reason'] == 'stale_odom' and values['faulty'] == 'robot1'
    assert values['robots'] == 'robot1,robot2'           # robot1 and whom it could meet
    h.spin_until(lambda: h.holds[-1] == 'robot1,robot2')
    assert values['hold'] == 'robot1,robot2'
    # Odometry resumes: the tracker reports waiting again, and everything clears.
    rig.step((0.0, 0.0, 0.0))
    h.spin_until(h.cleared)
    assert values_of(h.alarm())['reason'] == ''


@pytest.mark.ros
@pytest.mark.parametrize('deliver', [True, False])
def test_dropped_commands_give_a_progress_lag_alarm(harness_factory, deliver: bool) -> None:
    h = harness_factory(monitor={'input_timeout': 5.0})
    rig = TrackerRig(h)
    start = 1.0
    rig.plan_pub.publish(plan_message(h.data, 'robot1', start))
    h.spin_until(lambda: rig.node._controller.trajectory is not None)
    pose = np.zeros(3)
    last_command: Optional[Twist] = None
    while h.now < start + 2.0 - 1e-9:
        count = len(h.commands['robot1'])
        status = rig.step((float(pose[0]), float(pose[1]), float(pose[2])))
        h.spin_until(lambda: len(h.commands['robot1']) > count)
        last_command = h.commands['robot1'][-1]
        if deliver:   # unicycle over one period with the tracker's command
            v, w = last_command.linear.x, last_command.angular.z
            pose = pose + TS * np.array([v * math.cos(pose[2]), v * math.sin(pose[2]), w])
    assert last_command is not None and values_of(status)['state'] == 'tracking'
    lag = float(values_of(status)['progress_lag'])
    h.drain()
    if deliver:
        assert abs(lag) < 0.01
        assert all(level_of(a) == 0 for a in h.alarms) and h.cleared()
        return
    assert lag == pytest.approx(0.2 * 2.0, abs=0.03)    # the reference ran 2 s ahead
    h.spin_until(lambda: h.alarm_raised('progress_lag'))
    values = values_of(h.alarm())
    assert set(values['reason'].split(',')) == {'tube_violation', 'progress_lag'}
    assert float(values['progress_lag']) > 0.2 + 0.05     # beyond the along-track extent
    assert values['robots'] == values['hold'] == 'robot1,robot2'
    first = next(a for a in h.alarms if level_of(a) == 2)
    assert values_of(first)['reason'] == 'tube_violation'   # the level goes first


@pytest.mark.ros
@pytest.mark.multiprocess
def test_killed_tracker_process_goes_silent(harness_factory, tmp_path: FilePath) -> None:
    h = harness_factory(monitor={'input_timeout': 1.0})
    scenario = tmp_path / 'scenario.yaml'
    scenario.write_text(yaml.safe_dump(scenario_for(WAYPOINTS)), encoding='utf-8')
    statuses: list[DiagnosticStatus] = []
    h.tester.create_subscription(DiagnosticStatus, '/robot1/tracker_status',
                                 statuses.append, 10)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=str(h.domain_id), PYTHONUNBUFFERED='1')
    log = (tmp_path / 'tracker.log').open('w')
    tracker = subprocess.Popen(
        [sys.executable, '-m', 'skidsync_ros.nodes.tracker', '--ros-args', '--params-file',
         str(h.params_file), '-r', '__ns:=/robot1', '-p', 'use_sim_time:=true'],
        env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        # The simulation is the clock from now on (the tester publishes none here).
        sim: Simulation = h.add(Simulation(
            context=h.context, cli_args=['--ros-args', '--params-file', str(h.params_file)],
            parameter_overrides=[
                Parameter('scenario_file', value=str(scenario)),
                Parameter('robot_subset', value=['robot1']),
                Parameter('lockstep_timeout', value=0.5),
                Parameter('startup_wait', value=60.0), Parameter('seed', value=3)]))
        h.spin_until(lambda: sim.started and 'robot1' in sim._running and len(statuses) > 5)
        assert h.cleared()
        tracker.send_signal(signal.SIGKILL)
        tracker.wait(timeout=30)
        killed_at = sim.sim_time_ns
        h.spin_until(lambda: 'robot1' in sim.not_running)
        h.spin_until(lambda: h.alarm_raised('tracker_silent'))
    finally:
        if tracker.poll() is None:
            tracker.kill()
            tracker.wait(timeout=30)
    values = values_of(h.alarm())
    assert values['faulty'] == 'robot1' and values['hold'] == 'robot1,robot2'
    assert values['tracker_silent:robot1'].startswith('tracker_silent robot1')
    assert h.monitor.get_clock().now().nanoseconds - killed_at > 1.0e9   # input_timeout
    # The monitor's zero commands reach the simulation, which then counts robot1 as
    # answering again (known limitation, docs/safety.md).
    h.spin_until(lambda: 'robot1' not in sim.not_running)


def scenario_for(waypoints: dict[str, list[list[float]]]) -> dict[str, Any]:
    return {
        'name': 'faults_test',
        'robot': {'footprint_width_m': 0.5, 'footprint_length_m': 0.7,
                  'track_gauge_m': 0.45, 'gear_radius_m': 0.08},
        'nominal_speed_mps': 0.2,
        'control': {'sampling_time_s': TS, 'max_delay_s': 0.4, 'slip_band': 0.25,
                    'odometry_noise_xy_m': 0.01, 'odometry_noise_theta_rad': 0.02},
        'limits': {'error_x_m': 0.35, 'error_y_m': 0.45, 'error_theta_deg': 60.0,
                   'speed_min_mps': 0.0, 'speed_max_mps': 0.4, 'yaw_rate_max_degps': 35.0},
        'initial_error': {'x_m': 0.1, 'y_m': 0.15, 'theta_deg': 10.0},
        'environment': {'bounds_m': [[-5.0, -5.0], [15.0, 8.0]],
                        'slip_variation_period_s': 1.0, 'default_mu': 1.0,
                        'default_variation': 0.2, 'areas': []},
        'robots': [{'name': name, 'waypoints_m': points}
                   for name, points in waypoints.items()],
    }


# ---------------------------------------------------------------- fake inputs

FAR = {'robot3': (10.0, 0.0)}


@pytest.mark.ros
def test_distance_below_two_gamma_stops_both_robots(harness_factory) -> None:
    h = harness_factory()
    h.set_clock(1.0)
    h.poses({'robot1': (0.0, 0.0), 'robot2': (0.0, 3.0), **FAR})
    h.tick(2)
    assert h.cleared() and not any(h.commands.values())
    assert all(flags and not any(flags) for flags in h.flags.values())
    h.poses({'robot1': (0.0, 0.0), 'robot2': (0.5, 0.0), **FAR})
    h.spin_until(lambda: h.alarm_raised('distance'))
    values = values_of(h.alarm())
    assert values['robots'] == 'robot1,robot2' and values['distance'] == '0.5'
    assert values['distance:robot1-robot2'] == 'distance robot1-robot2 (0.5000 m < 0.8602 m)'
    assert values['safety_stop'] == 'true' and values['hold'] == 'robot1,robot2'
    h.tick(3)
    h.spin_until(lambda: len(h.commands['robot1']) >= 4 and len(h.commands['robot2']) >= 4)
    for robot in ('robot1', 'robot2'):           # one at once, then one per period
        assert all(c.linear.x == 0.0 and c.angular.z == 0.0 for c in h.commands[robot])
        assert h.flags[robot][-1] is True
    assert h.commands['robot3'] == [] and h.flags['robot3'][-1] is False
    assert h.holds[-1] == 'robot1,robot2'
    h.poses({'robot1': (0.0, 0.0), 'robot2': (0.8602, 0.0), **FAR})   # exactly 2 gamma
    h.spin_until(h.cleared)
    h.drain()
    sent = {robot: len(h.commands[robot]) for robot in ROBOTS}
    h.tick(3)
    h.drain()
    assert {robot: len(h.commands[robot]) for robot in ROBOTS} == sent
    assert not any(flags[-1] for flags in h.flags.values())


@pytest.mark.ros
def test_advisory_mode_alarms_without_zero_commands(harness_factory) -> None:
    h = harness_factory(monitor={'safety_stop': False})
    h.set_clock(1.0)
    h.poses({'robot1': (0.0, 0.0), 'robot2': (0.4, 0.0), **FAR})
    h.spin_until(lambda: h.alarm_raised('distance'))
    assert values_of(h.alarm())['safety_stop'] == 'false'
    assert values_of(h.alarm())['robots'] == 'robot1,robot2'
    h.tick(3)
    h.drain()
    assert not any(h.commands.values())
    assert not any(flags[-1] for flags in h.flags.values())
    # Switching the stop on at run time: the same harness now receives the zeros.
    assert h.monitor.set_parameters([Parameter('safety_stop', value=True)])[0].successful
    h.spin_until(lambda: all(p.get_publisher_count() > 0 for p in h.cmd_subs.values()))
    h.tick(2)
    h.spin_until(lambda: h.commands['robot1'] and h.commands['robot2'])
    assert h.flags['robot1'][-1] is True and h.flags['robot3'][-1] is False
    assert values_of(h.alarm())['safety_stop'] == 'true'
    assert h.commands['robot3'] == []


@pytest.mark.ros
def test_fake_tracker_statuses(harness_factory) -> None:
    h = harness_factory()
    h.set_clock(1.0)
    # A departed robot2 above its tube, through /robot2/tube_level.
    h.status_pubs['robot2'].publish(fake_status('tracking', 0.5, 0.0, 2.0))
    h.spin_until(lambda: 'robot2' in h.monitor._supervisor._reports)
    h.level_pubs['robot2'].publish(Float64(data=1.5))
    h.spin_until(lambda: h.alarm_raised('tube_violation'))
    values = values_of(h.alarm())
    assert values['level'] == '1.5' and values['faulty'] == 'robot2'
    assert values['robots'] == values['hold'] == 'robot1,robot2'
    h.spin_until(lambda: h.holds[-1] == 'robot1,robot2')
    # Back inside the tube, but lagging beyond the along-track extent (0.25 m at level 1).
    h.status_pubs['robot2'].publish(fake_status('tracking', 0.9, 0.3, 2.0))
    h.spin_until(lambda: values_of(h.alarm())['reason'] == 'progress_lag')
    assert values_of(h.alarm())['progress_lag'] == '0.3'
    h.status_pubs['robot2'].publish(fake_status('waiting', 4.0, 0.0, -3.0))
    h.spin_until(h.cleared)
    h.status_pubs['robot2'].publish(fake_status('waiting', math.nan, 0.0, math.nan,
                                                DiagnosticStatus.ERROR))
    h.spin_until(lambda: h.alarm_raised('tracker_fault'))
    h.status_pubs['robot2'].publish(fake_status('waiting', math.nan, 0.0, math.nan))
    h.spin_until(h.cleared)
    # Silence: no status since t = 1 s. Detected after input_timeout (1 s) of sim time,
    # within one more sampling period for stamping the receipt and one for the check.
    while not h.alarm_raised('tracker_silent'):
        assert h.now < 1.0 + 1.0 + 2 * TS + 1e-9, 'silence not detected'
        h.tick()
        h.drain(2)
    assert h.now > 1.0 + 1.0 and values_of(h.alarm())['faulty'] == 'robot2'


@pytest.mark.ros
def test_parameter_callback_refuses_bad_values(harness_factory) -> None:
    h = harness_factory()

    def accepted(name: str, value: Any) -> bool:
        return h.monitor.set_parameters([Parameter(name, value=value)])[0].successful

    for name, value in [('safety_stop', 'yes'), ('safety_stop', 1), ('stop_scope', 'all'),
                        ('stop_scope', 3), ('input_timeout', 0.0), ('input_timeout', -1.0),
                        ('input_timeout', math.nan), ('input_timeout', math.inf),
                        ('input_timeout', 'soon'), ('tube_level_limit', 0.5),
                        ('tube_level_limit', math.inf), ('cmd_vel_stamped', True),
                        ('safety_distance', 0.1)]:
        assert not accepted(name, value), (name, value)
    assert accepted('stop_scope', 'component') and h.monitor._supervisor.scope == 'component'
    assert accepted('input_timeout', 2.0) and h.monitor._supervisor.input_timeout == 2.0
    assert accepted('safety_stop', False) and h.monitor._stop_enabled is False
    assert accepted('tube_level_limit', 1.1)
    assert h.monitor._supervisor.tube_level_limit == 1.1
    for name, value in [('input_timeout', -1.0), ('stop_scope', 'everyone'),
                        ('safety_stop', 'no'), ('tube_level_limit', 0.9)]:
        with pytest.raises(InputError, match=name):
            MonitorNode(context=h.context, cli_args=['--ros-args', '--params-file',
                                                     str(h.params_file)],
                        parameter_overrides=[Parameter(name, value=value)])


@pytest.mark.multiprocess
def test_main_refuses_a_bad_stop_scope_with_status_2(tmp_path: FilePath) -> None:
    params = tmp_path / 'delays.yaml'
    write_delays(params, fleet())
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=str(domain_id(__file__)))
    result = subprocess.run(
        [sys.executable, '-m', 'skidsync_ros.nodes.monitor', '--ros-args', '--params-file',
         str(params), '-p', 'stop_scope:=all'],
        env=env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    lines = [line for line in (result.stdout + result.stderr).splitlines() if line.strip()]
    assert len(lines) == 1 and 'stop_scope' in lines[0] and 'ERROR' in lines[0]
