"""
Tests of the simulation node (nodes/simulation.py) on rclpy executors.

Each test has its own rclpy Context and DDS domain (``support.ros_harness``, the file's
``DOMAIN_RANGES`` entry), claimed exclusively for the test (the experiment tool's domain
lock), so that two runs of the suite on one machine never meet in a domain (loopback
discovery makes every process of a domain a peer). The "tracker" here is a test node that
answers every odom with one constant cmd_vel, which is all the lockstep protocol needs; the
real tracker is tested in its own module. Its topic names are relative (``robot1/odom``),
like the simulation's, so the same test node serves a fleet under a namespace.
"""

from __future__ import annotations

import os
from pathlib import Path
import re
import signal
import subprocess
import sys
import time
from typing import Any, Callable, Iterator, Optional

from geometry_msgs.msg import PoseStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry
import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from rcl_interfaces.msg import ParameterType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Header
import yaml

from skidsync_ros.core.io.delays import delays_to_parameters, DelaysData, write_delays
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.nodes.simulation import (
    events_executor_class, KNOWN_PARAMETERS, NAME_LISTS, parse_simulation_parameters,
    Simulation, SPECS)
from skidsync_ros.nodes.runtime import ROS_PARAMETERS

from support.fixtures import make_delays
from support.ros_harness import closing_factory, domain_id, RosHarness

SCENARIO: dict[str, Any] = {
    'name': 'simulation_node_test',
    'robot': {'footprint_width_m': 0.5, 'footprint_length_m': 0.7, 'track_gauge_m': 0.45,
              'gear_radius_m': 0.08},
    'nominal_speed_mps': 0.2,
    'control': {'sampling_time_s': 0.1, 'max_delay_s': 0.4, 'slip_band': 0.25,
                'odometry_noise_xy_m': 0.01, 'odometry_noise_theta_rad': 0.02},
    'limits': {'error_x_m': 0.35, 'error_y_m': 0.45, 'error_theta_deg': 60.0,
               'speed_min_mps': 0.0, 'speed_max_mps': 0.4, 'yaw_rate_max_degps': 35.0},
    'initial_error': {'x_m': 0.1, 'y_m': 0.15, 'theta_deg': 10.0},
    'environment': {
        'bounds_m': [[-5.0, -5.0], [15.0, 8.0]], 'slip_variation_period_s': 1.0,
        'default_mu': 1.0, 'default_variation': 0.2,
        'areas': [{'name': 'wet', 'polygon_m': [[-1.0, -1.0], [3.0, -1.0], [3.0, 1.0],
                                                [-1.0, 1.0]],
                   'mu_left': 0.9, 'mu_right': 0.95, 'variation': 0.1}],
    },
    'robots': [{'name': 'robot1', 'waypoints_m': [[0.0, 0.0], [10.0, 0.0]]},
               {'name': 'robot2', 'waypoints_m': [[0.0, 3.0], [10.0, 3.0]]}],
}
ROBOTS = ('robot1', 'robot2')
TS_NS = 100_000_000
EventsExecutor = events_executor_class()
needs_events = pytest.mark.skipif(EventsExecutor is None,
                                  reason='this rclpy has no rclpy.experimental.EventsExecutor')


@pytest.fixture
def files(tmp_path: Path) -> tuple[Path, Path, DelaysData]:
    """Return A scenario file, a matching delays file and its data."""
    scenario = tmp_path / 'scenario.yaml'
    scenario.write_text(yaml.safe_dump(SCENARIO), encoding='utf-8')
    # No pair conflicts: write_delays leaves 'windows' out, which rcl can parse.
    delays = make_delays({robot['name']: robot['waypoints_m'] for robot in SCENARIO['robots']})
    path = tmp_path / 'delays.yaml'
    write_delays(path, delays)
    return scenario, path, delays


def flatten(prefix: str, value: Any) -> Iterator[tuple[str, Any]]:
    """Nested parameter mappings as rclpy's dotted names."""
    if isinstance(value, dict):
        for key, item in value.items():
            yield from flatten(f'{prefix}.{key}' if prefix else str(key), item)
    else:
        yield prefix, value


def overrides(scenario: Path, delays: DelaysData, **own: Any) -> list[Parameter]:
    """Parameter overrides as ``--params-file delays.yaml -p key:=value`` would give."""
    values = dict(flatten('', delays_to_parameters(delays)))
    values.update({'scenario_file': str(scenario), 'startup_wait': 20.0, **own})
    return [Parameter(key, value=value) for key, value in values.items()]


class FakeTracker(Node):
    """Answers each odom of its robots with one cmd_vel; records everything it sees."""

    def __init__(self, robots: tuple[str, ...] = ROBOTS, *, answers: Optional[int] = None,
                 stamped: bool = False, name: str = 'fake_tracker', **kwargs: Any) -> None:
        """Answer the first ``answers`` odoms of each robot (None: all of them)."""
        super().__init__(name, **kwargs)
        self.answers = answers
        self.odom: dict[str, list[Odometry]] = {robot: [] for robot in robots}
        self.poses: dict[str, list[PoseStamped]] = {robot: [] for robot in robots}
        self.clock: list[int] = []
        self.stamped = stamped
        self._cmd = {robot: self.create_publisher(TwistStamped if stamped else Twist,
                                                  f'{robot}/cmd_vel', 10)
                     for robot in robots}
        for index, robot in enumerate(robots):
            self.create_subscription(Odometry, f'{robot}/odom',
                                     lambda msg, r=robot, i=index: self._on_odom(r, i, msg), 10)
            self.create_subscription(PoseStamped, f'{robot}/pose',
                                     lambda msg, r=robot: self.poses[r].append(msg), 10)
        self.create_subscription(Clock, '/clock', lambda msg: self.clock.append(
            msg.clock.sec * 1_000_000_000 + msg.clock.nanosec), 10)

    def _on_odom(self, robot: str, index: int, msg: Odometry) -> None:
        self.odom[robot].append(msg)
        if self.answers is not None and len(self.odom[robot]) > self.answers:
            return
        twist = Twist()
        twist.linear.x = 0.2
        twist.angular.z = 0.05 * (index + 1)
        if self.stamped:
            self._cmd[robot].publish(TwistStamped(header=msg.header, twist=twist))
        else:
            self._cmd[robot].publish(twist)


class Participant(Node):
    """A lockstep participant that acknowledges each /clock up to ``limit_ns``."""

    def __init__(self, limit_ns: int, **kwargs: Any) -> None:
        """Acknowledge sim times <= limit_ns as 'driver'."""
        super().__init__('participant', **kwargs)
        self.limit_ns = limit_ns
        self.seen: list[int] = []
        self._ack = self.create_publisher(Header, '/lockstep_ack', 10)
        self.create_subscription(Clock, '/clock', self._on_clock, 10)

    def _on_clock(self, msg: Clock) -> None:
        stamp = msg.clock.sec * 1_000_000_000 + msg.clock.nanosec
        self.seen.append(stamp)
        if stamp <= self.limit_ns:
            self.acknowledge(stamp)

    def acknowledge(self, stamp_ns: int) -> None:
        """Publish the ack of one sim time."""
        header = Header(frame_id='driver')
        header.stamp.sec, header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        self._ack.publish(header)


class SimulationHarness(RosHarness):
    """A harness on the file's next domain id, held exclusively while it is open."""

    #: Wall seconds :meth:`spin_until` waits (a hang guard: lockstep runs on a loaded
    #: machine).
    guard = 60.0
    spin_timeout = 0.05

    def __init__(self, executor: str = 'single') -> None:
        """Claim the domain, initialise the context; ``executor`` is 'single' or 'events'."""
        # Waits while another run of the suite holds the domain (claim_wait only stops a
        # hang).
        super().__init__(domain_id(__file__),
                         EventsExecutor if executor == 'events' else SingleThreadedExecutor,
                         exclusive=True)


#: What the ``ros_factory`` fixture gives: ``make(executor='single')``.
HarnessFactory = Callable[..., SimulationHarness]


@pytest.fixture
def ros_factory() -> Iterator[HarnessFactory]:
    """Make harnesses and close them in teardown."""
    with closing_factory(SimulationHarness) as make:
        yield make


def run_lockstep(ros: SimulationHarness, scenario: Path, delays: DelaysData, seed: int,
                 end_time: float = 3.0, **own: Any) -> tuple[Simulation, FakeTracker]:
    """Run the simulation with a fake tracker to end_time; return both nodes."""
    tracker = ros.add(FakeTracker(context=ros.context))
    sim = ros.add(Simulation(context=ros.context, parameter_overrides=overrides(
        scenario, delays, seed=seed, end_time=end_time, **own)))
    count = int(round(end_time * 10)) + 1
    ros.spin_until(lambda: sim.finished and len(tracker.clock) == count and all(
        len(tracker.poses[r]) == count and len(tracker.odom[r]) == count for r in ROBOTS))
    return sim, tracker


def pose_table(tracker: FakeTracker) -> np.ndarray:
    """Stamp, x, y, qz, qw of every pose and odom message, per robot."""
    rows = []
    for robot in ROBOTS:
        for pose, odom in zip(tracker.poses[robot], tracker.odom[robot]):
            for msg in (pose.pose, odom.pose.pose):
                rows.append([pose.header.stamp.sec + pose.header.stamp.nanosec * 1e-9,
                             msg.position.x, msg.position.y, msg.orientation.z,
                             msg.orientation.w])
    return np.array(rows)


def test_lockstep_same_seed_same_poses(files: tuple[Path, Path, DelaysData],
                                       ros_factory: HarnessFactory) -> None:
    """Two lockstep runs with one seed publish identical poses; another seed differs."""
    scenario, _, delays = files
    _, first = run_lockstep(ros_factory(), scenario, delays, seed=5)
    _, second = run_lockstep(ros_factory(), scenario, delays, seed=5)
    sim, other = run_lockstep(ros_factory(), scenario, delays, seed=6)
    table = pose_table(first)
    np.testing.assert_array_equal(table, pose_table(second))
    assert np.abs(table[:, 1:] - pose_table(other)[:, 1:]).max() > 1e-3
    # the robots really moved (commands applied) and the tracker was waited for each step
    assert abs(first.poses['robot1'][-1].pose.position.x
               - first.poses['robot1'][0].pose.position.x) > 0.3
    assert sim.not_running == set()


@needs_events
def test_events_executor_gives_the_same_run(files: tuple[Path, Path, DelaysData],
                                            ros_factory: HarnessFactory) -> None:
    """The executor (SingleThreaded or Events, as main picks) does not change the run."""
    scenario, _, delays = files
    _, single = run_lockstep(ros_factory(), scenario, delays, seed=5)
    _, events = run_lockstep(ros_factory('events'), scenario, delays, seed=5)
    np.testing.assert_array_equal(pose_table(single), pose_table(events))


def test_clock_stamps_and_frames(files: tuple[Path, Path, DelaysData],
                                 ros_factory: HarnessFactory) -> None:
    """/clock advances by Ts; odom and pose carry the same stamps and the REP 105 frames."""
    scenario, _, delays = files
    sim, tracker = run_lockstep(ros_factory(), scenario, delays, seed=1, end_time=2.0)
    assert tracker.clock == [k * TS_NS for k in range(21)]
    assert sim.sim_time_ns == 20 * TS_NS and sim.step == 20
    for robot in ROBOTS:
        odom, poses = tracker.odom[robot], tracker.poses[robot]
        assert [o.header.stamp.sec * 10**9 + o.header.stamp.nanosec for o in odom] \
            == tracker.clock
        assert [p.header.stamp for p in poses] == [o.header.stamp for o in odom]
        assert {o.header.frame_id for o in odom} == {f'{robot}/odom'}
        assert {o.child_frame_id for o in odom} == {f'{robot}/base_link'}
        assert {p.header.frame_id for p in poses} == {'map'}
        # noisy odometry stays within the noise box of the true pose
        for o, p in zip(odom, poses):
            assert abs(o.pose.pose.position.x - p.pose.position.x) <= 0.01
            assert abs(o.pose.pose.position.y - p.pose.position.y) <= 0.01
        # twist = applied velocity: zero before the first command arrives, then moving
        assert odom[0].twist.twist.linear.x == 0.0
        assert odom[-1].twist.twist.linear.x > 0.1
    final = sim.simulator.true_pose('robot2')
    assert tracker.poses['robot2'][-1].pose.position.x == final[0]


def test_participant_ack_gates_the_step(files: tuple[Path, Path, DelaysData],
                                        ros_factory: HarnessFactory) -> None:
    """Without the participant's ack of t_k the simulation never publishes t_k+1."""
    scenario, _, delays = files
    ros = ros_factory()
    tracker = ros.add(FakeTracker(context=ros.context))
    participant = ros.add(Participant(5 * TS_NS, context=ros.context))
    sim = ros.add(Simulation(context=ros.context, parameter_overrides=overrides(
        scenario, delays, seed=2, lockstep_participants=['driver'], lockstep_timeout=600.0)))
    ros.spin_until(lambda: sim.sim_time_ns == 6 * TS_NS
                   and sim.waiting_for() == ['participant:driver'])
    ros.drain(100)
    assert sim.sim_time_ns == 6 * TS_NS and sim.waiting_for() == ['participant:driver']
    assert tracker.clock == [k * TS_NS for k in range(7)]
    participant.acknowledge(5 * TS_NS)            # an ack of another time does not count
    ros.drain(50)
    assert sim.sim_time_ns == 6 * TS_NS
    participant.acknowledge(6 * TS_NS)
    ros.spin_until(lambda: sim.sim_time_ns == 7 * TS_NS
                   and sim.waiting_for() == ['participant:driver'])
    assert sim.not_running == set()


def test_silent_and_killed_trackers_are_timed_out(files: tuple[Path, Path, DelaysData],
                                                  ros_factory: HarnessFactory) -> None:
    """A tracker silent for lockstep_timeout, or gone, no longer freezes the simulation."""
    scenario, _, delays = files
    ros = ros_factory()
    silent = ros.add(FakeTracker(('robot1',), answers=5, name='silent', context=ros.context))
    killed = ros.add(FakeTracker(('robot2',), name='killed', context=ros.context))
    sim = ros.add(Simulation(context=ros.context, parameter_overrides=overrides(
        scenario, delays, seed=3, end_time=2.0, lockstep_timeout=0.3)))
    ros.spin_until(lambda: sim.step >= 3)
    assert sim.not_running == set()
    ros.nodes.remove(killed)
    ros.executor.remove_node(killed)
    killed.destroy_node()
    ros.spin_until(lambda: sim.finished and len(silent.odom['robot1']) == 21)
    assert sim.not_running == {'robot1', 'robot2'}
    assert sim.sim_time_ns == 20 * TS_NS


def test_stamped_cmd_vel(files: tuple[Path, Path, DelaysData],
                         ros_factory: HarnessFactory) -> None:
    """With cmd_vel_stamped the node takes TwistStamped and still moves the robots."""
    scenario, _, delays = files
    ros = ros_factory()
    tracker = ros.add(FakeTracker(stamped=True, context=ros.context))
    sim = ros.add(Simulation(context=ros.context, parameter_overrides=overrides(
        scenario, delays, seed=4, end_time=1.5, cmd_vel_stamped=True)))
    ros.spin_until(lambda: sim.finished and len(tracker.odom['robot1']) == 16)
    assert sim.not_running == set()
    assert sim.simulator.commanded_velocity('robot1') == (0.2, 0.05)


def test_realtime_pacing_advances_the_clock(files: tuple[Path, Path, DelaysData],
                                            ros_factory: HarnessFactory) -> None:
    """pacing:=realtime steps on a wall timer, without waiting for anyone."""
    scenario, _, delays = files
    ros = ros_factory()
    tracker = ros.add(FakeTracker(answers=0, context=ros.context))
    sim = ros.add(Simulation(context=ros.context, parameter_overrides=overrides(
        scenario, delays, pacing='realtime', real_time_factor=20.0, end_time=1.0)))
    ros.spin_until(lambda: sim.finished and len(tracker.clock) == 11)
    assert tracker.clock == [k * TS_NS for k in range(11)]


def test_parameters_are_validated(files: tuple[Path, Path, DelaysData],
                                  ros_factory: HarnessFactory) -> None:
    """Each bad parameter raises InputError naming it."""
    scenario, _, delays = files
    base = dict(flatten('', delays_to_parameters(delays)))
    base['scenario_file'] = str(scenario)
    config = parse_simulation_parameters(base)
    assert config.robots == ROBOTS and config.pacing == 'lockstep' and config.seed == 0
    cases = {
        'scenario_file': ('', 'scenario_file'),
        'seed': (-1, 'seed'),
        'pacing': ('fast', 'pacing'),
        'real_time_factor': (0.0, 'real_time_factor'),
        'physics_step': (0.5, 'physics_step'),
        'slip_mode': ('icy', 'slip_mode'),
        'delay_mode': ('min', 'delay_mode'),
        'cmd_vel_stamped': ('yes', 'cmd_vel_stamped'),
        'lockstep_participants': (['a', 'a'], 'lockstep_participants'),
        'lockstep_timeout': (0.0, 'lockstep_timeout'),
        'startup_wait': (-1.0, 'startup_wait'),
        'end_time': (float('inf'), 'end_time'),
        'executor': ('threads', 'executor'),
        'robot_subset': (['robot9'], 'robot9'),
        'sampling_time': (-0.1, 'sampling_time'),
    }
    for key, (value, message) in cases.items():
        with pytest.raises(InputError, match=message):
            parse_simulation_parameters({**base, key: value})
    with pytest.raises(InputError, match='cannot read scenario file'):
        parse_simulation_parameters({**base, 'scenario_file': str(scenario) + '.missing'})
    subset = parse_simulation_parameters({**base, 'robot_subset': ['robot2']})
    assert subset.robots == ('robot2',)
    ros = ros_factory()
    with pytest.raises(InputError, match='pacing'):
        Simulation(context=ros.context,
                   parameter_overrides=overrides(scenario, delays, pacing='warp'))


def subprocess_env(domain_id: int) -> dict[str, str]:
    """Return the environment of a node process: loopback DDS on its own domain."""
    return {**os.environ, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
            'ROS_DOMAIN_ID': str(domain_id), 'PYTHONUNBUFFERED': '1'}


def test_simulation_process_smoke(files: tuple[Path, Path, DelaysData],
                                  ros_factory: HarnessFactory) -> None:
    """The node as its own process, configured by the delays file, exits 0 at end_time."""
    scenario, delays_file, _ = files
    ros = ros_factory()
    tracker = ros.add(FakeTracker(context=ros.context))
    command = [sys.executable, '-m', 'skidsync_ros.nodes.simulation', '--ros-args',
               '--params-file', str(delays_file), '-p', f'scenario_file:={scenario}',
               '-p', 'end_time:=2.0', '-p', 'seed:=7', '-p', 'startup_wait:=30.0']
    process = subprocess.Popen(command, env=subprocess_env(ros.domain_id),
                               stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    try:
        done = ros.spin_until_or_guard(lambda: process.poll() is not None
                                       and len(tracker.poses['robot2']) == 21, timeout=90.0)
    finally:
        if process.poll() is None:
            process.kill()
        output = process.communicate()[0]
    assert done, output
    assert process.returncode == 0, output
    assert tracker.clock == [k * TS_NS for k in range(21)]
    assert {o.child_frame_id for o in tracker.odom['robot1']} == {'robot1/base_link'}


def test_bad_parameter_process_exits_2(files: tuple[Path, Path, DelaysData]) -> None:
    """A bad parameter gives one error line naming it and exit status 2."""
    scenario, delays_file, _ = files
    command = [sys.executable, '-m', 'skidsync_ros.nodes.simulation', '--ros-args',
               '--params-file', str(delays_file), '-p', f'scenario_file:={scenario}',
               '-p', 'slip_mode:=icy']
    result = subprocess.run(command, env=subprocess_env(domain_id(__file__)),
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stdout + result.stderr
    errors = [line for line in (result.stdout + result.stderr).splitlines()
              if 'ERROR' in line]
    assert len(errors) == 1 and 'slip_mode' in errors[0] and 'icy' in errors[0]


def plan_publisher(ros: SimulationHarness, delays: DelaysData, start: float) -> Node:
    """Latch one plan per robot departing at ``start``, as the coordinator does."""
    from nav_msgs.msg import Path as PathMsg
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    node = Node('plans', context=ros.context)
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                         reliability=ReliabilityPolicy.RELIABLE)
    for robot, trajectory in delays.trajectories.items():
        msg = PathMsg()
        msg.header.frame_id = 'map'
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(start * 1e9), 10 ** 9)
        for (x, y), t in zip(trajectory.waypoints, trajectory.times):
            pose = PoseStamped()
            pose.header.frame_id = 'map'
            pose.header.stamp.sec, pose.header.stamp.nanosec = divmod(
                int(round((start + t) * 1e9)), 10 ** 9)
            pose.pose.position.x, pose.pose.position.y = float(x), float(y)
            pose.pose.orientation.w = 1.0
            msg.poses.append(pose)
        node.create_publisher(PathMsg, f'/{robot}/plan', latched).publish(msg)
    return ros.add(node)


def run_with_trackers(ros: SimulationHarness, scenario: Path, delays: DelaysData,
                      seed: int) -> np.ndarray:
    """Lockstep run with the real tracker nodes; return the true poses of every step."""
    tracker_module = pytest.importorskip('skidsync_ros.nodes.tracker')
    cls = getattr(tracker_module, 'Tracker', None) or getattr(tracker_module, 'TrackerNode')
    plan_publisher(ros, delays, start=0.5)
    params = [Parameter(k, value=v) for k, v in flatten('', delays_to_parameters(delays))]
    params.append(Parameter('use_sim_time', value=True))
    for robot in ROBOTS:
        ros.add(cls(context=ros.context, namespace=f'/{robot}', parameter_overrides=params))
    recorder = ros.add(FakeTracker(answers=0, name='recorder', context=ros.context))
    sim = ros.add(Simulation(context=ros.context, parameter_overrides=overrides(
        scenario, delays, seed=seed, end_time=4.0)))
    ros.spin_until(lambda: sim.finished and all(
        len(recorder.poses[r]) == 41 for r in ROBOTS))
    assert sim.not_running == set()
    return pose_table(recorder)[::2]    # the true poses (pose_table interleaves odom)


def test_lockstep_with_real_trackers_is_deterministic(files: tuple[Path, Path, DelaysData],
                                                      ros_factory: HarnessFactory) -> None:
    """The real trackers compute from the odom stamp: same seed, same closed-loop run."""
    scenario, _, delays = files
    first = run_with_trackers(ros_factory(), scenario, delays, seed=8)
    second = run_with_trackers(ros_factory(), scenario, delays, seed=8)
    np.testing.assert_array_equal(first, second)
    # robot1 departed at 0.5 s and drove along its line (x grows, y stays near 0)
    robot1 = first[:41]
    assert robot1[-1, 1] - robot1[0, 1] > 0.3
    assert np.abs(robot1[:, 2]).max() < 0.45


@pytest.mark.parametrize('executor', ['single', pytest.param('events', marks=needs_events)])
def test_lockstep_without_trackers_runs_free(files: tuple[Path, Path, DelaysData],
                                             ros_factory: HarnessFactory,
                                             executor: str) -> None:
    """With no tracker and no participant there is nothing to wait for: it runs to the end."""
    scenario, _, delays = files
    ros = ros_factory(executor)
    listener = ros.add(Node('listener', context=ros.context))
    clock: list[int] = []
    # free running, nobody paces the simulation: a KEEP_LAST history must hold the whole run
    listener.create_subscription(Clock, '/clock', lambda msg: clock.append(
        msg.clock.sec * 1_000_000_000 + msg.clock.nanosec), 100)
    sim = ros.add(Simulation(context=ros.context, parameter_overrides=overrides(
        scenario, delays, end_time=3.0, startup_wait=0.2)))
    ros.spin_until(lambda: sim.finished and len(clock) == 31)
    assert clock == [k * TS_NS for k in range(31)]
    assert sim.simulator.commanded_velocity('robot1') == (0.0, 0.0)


# ------------------------------------------------------------------------------ issue 12

def test_every_parameter_is_described_and_read_only(files: tuple[Path, Path, DelaysData],
                                                    ros_factory: HarnessFactory) -> None:
    """ros2 param describe shows meaning, constraints and ranges; no run-time changes."""
    scenario, _, delays = files
    ros = ros_factory()
    sim = ros.add(Simulation(context=ros.context, parameter_overrides=overrides(
        scenario, delays, lockstep_participants=['driver'])))
    own = [spec.name for spec in SPECS] + list(NAME_LISTS)
    names = [name for name in sim.list_parameters([], 10).names
             if name not in ROS_PARAMETERS]      # rclpy's own (use_sim_time...)
    assert set(own) <= set(names)
    for descriptor in sim.describe_parameters(names):
        assert descriptor.description, descriptor.name
    described = dict(zip(own, sim.describe_parameters(own)))
    for name, descriptor in described.items():
        assert descriptor.read_only, name
        assert descriptor.additional_constraints or descriptor.type == (
            ParameterType.PARAMETER_BOOL), name
    assert described['seed'].integer_range[0].from_value == 0
    for name in ('startup_wait', 'end_time'):
        assert described[name].floating_point_range[0].from_value == 0.0, name
    assert described['lockstep_participants'].type == ParameterType.PARAMETER_STRING_ARRAY
    assert sim.get_parameter('lockstep_participants').value == ['driver']
    # Read-only: a change at run time is refused, and the configuration stays as it was.
    for parameter in (Parameter('seed', value=5), Parameter('pacing', value='realtime'),
                      Parameter('lockstep_timeout', value=9.0),
                      Parameter('lockstep_participants', value=['other'])):
        result, = sim.set_parameters([parameter])
        assert not result.successful, parameter.name
    assert (sim.config.seed, sim.config.pacing) == (0, 'lockstep')
    # The delays file's parameters are declared (read-only) too, not silently accepted.
    assert sim.get_parameter('sampling_time').value == delays.sampling_time
    result, = sim.set_parameters([Parameter('sampling_time', value=0.2)])
    assert not result.successful


@pytest.mark.parametrize('override, unknown, nearest', [
    ('end_tme', 'end_tme', 'end_time'), ('lockstep_participant', 'lockstep_participant',
                                         'lockstep_participants'),
    ('robots_subset', 'robots_subset', 'robot_subset')])
def test_unknown_override_is_refused(files: tuple[Path, Path, DelaysData],
                                     ros_factory: HarnessFactory, override: str,
                                     unknown: str, nearest: str) -> None:
    """A misspelt parameter is an error naming it and the nearest known one."""
    scenario, _, delays = files
    ros = ros_factory()
    value: Any = ['driver'] if 'participant' in override or 'subset' in override else 5.0
    message = re.escape(f"unknown parameter '{unknown}' (did you mean '{nearest}'?)")
    with pytest.raises(InputError, match=message):
        Simulation(context=ros.context,
                   parameter_overrides=overrides(scenario, delays, **{override: value}))
    assert set(KNOWN_PARAMETERS) >= {nearest, 'delays_file', 'sampling_time'}


def test_unknown_override_process_exits_2(files: tuple[Path, Path, DelaysData],
                                          ros_factory: HarnessFactory) -> None:
    """As a process: one error line naming the parameter and the nearest one, status 2."""
    scenario, delays_file, _ = files
    ros = ros_factory()                  # holds the domain while the process runs
    command = [sys.executable, '-m', 'skidsync_ros.nodes.simulation', '--ros-args',
               '--params-file', str(delays_file), '-p', f'scenario_file:={scenario}',
               '-p', 'end_tme:=2.0']
    result = subprocess.run(command, env=subprocess_env(ros.domain_id), capture_output=True,
                            text=True, timeout=120)
    output = result.stdout + result.stderr
    assert result.returncode == 2, output
    errors = [line for line in output.splitlines() if 'ERROR' in line]
    assert len(errors) == 1, output
    assert "'end_tme'" in errors[0] and "'end_time'" in errors[0], errors
    assert 'Traceback' not in output


def test_delays_file_parameter_replaces_the_tree(files: tuple[Path, Path, DelaysData],
                                                 ros_factory: HarnessFactory) -> None:
    """-p delays_file:=PATH (no parameter tree) configures the node; a bad path exits 2."""
    scenario, delays_file, _ = files
    ros = ros_factory()                  # holds the domain while the processes run
    base = [sys.executable, '-m', 'skidsync_ros.nodes.simulation', '--ros-args',
            '-p', f'scenario_file:={scenario}', '-p', 'startup_wait:=0.0',
            '-p', 'end_time:=0.5']
    good = subprocess.run(base + ['-p', f'delays_file:={delays_file}'],
                          env=subprocess_env(ros.domain_id), capture_output=True, text=True,
                          timeout=120)
    assert good.returncode == 0, good.stdout + good.stderr
    assert 'end_time 0.5 s reached' in good.stdout + good.stderr
    bad = subprocess.run(base + ['-p', f'delays_file:={delays_file}.missing'],
                         env=subprocess_env(ros.domain_id), capture_output=True, text=True,
                         timeout=120)
    output = bad.stdout + bad.stderr
    assert bad.returncode == 2, output
    assert 'missing' in output and 'Traceback' not in output


@pytest.mark.parametrize('signal_number', [signal.SIGINT, signal.SIGTERM])
def test_signal_while_publishing_exits_0(files: tuple[Path, Path, DelaysData],
                                         ros_factory: HarnessFactory,
                                         signal_number: int) -> None:
    """SIGINT or SIGTERM in the middle of a run: exit status 0, no traceback, no FATAL."""
    scenario, delays_file, _ = files
    ros = ros_factory(domain_id)
    listener = ros.add(Node('listener', context=ros.context))
    clock: list[int] = []
    listener.create_subscription(Clock, '/clock', lambda msg: clock.append(msg.clock.sec), 10)
    # Real-time pacing 50x: a step every 2 ms, so the signal lands among the publishes.
    command = [sys.executable, '-m', 'skidsync_ros.nodes.simulation', '--ros-args',
               '--params-file', str(delays_file), '-p', f'scenario_file:={scenario}',
               '-p', 'pacing:=realtime', '-p', 'real_time_factor:=50.0',
               '-p', 'startup_wait:=0.0']
    process = subprocess.Popen(command, env=subprocess_env(ros.domain_id),
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        ros.spin_until(lambda: len(clock) >= 20 or process.poll() is not None, timeout=90.0)
        assert process.poll() is None
        process.send_signal(signal_number)
        output = process.communicate(timeout=60)[0]
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 0, output
    for word in ('Traceback', 'FATAL', 'RCLError', 'context is invalid'):
        assert word not in output, output


def test_two_fleets_in_namespaces_do_not_cross(files: tuple[Path, Path, DelaysData],
                                               ros_factory: HarnessFactory) -> None:
    """Two simulations under /fleet_a and /fleet_b (each its own /clock) on one domain."""
    scenario, _, delays = files
    ros = ros_factory()
    fleets: dict[str, tuple[Simulation, FakeTracker]] = {}
    for fleet, seed in (('fleet_a', 1), ('fleet_b', 2)):
        remap = ['--ros-args', '-r', f'/clock:=/{fleet}/clock']
        tracker = ros.add(FakeTracker(namespace=f'/{fleet}', cli_args=remap,
                                      context=ros.context))
        sim = ros.add(Simulation(namespace=f'/{fleet}', cli_args=remap, context=ros.context,
                                 parameter_overrides=overrides(scenario, delays, seed=seed,
                                                               end_time=2.0)))
        fleets[fleet] = (sim, tracker)
    ros.spin_until(lambda: all(
        sim.finished and all(len(tracker.poses[r]) == 21 for r in ROBOTS)
        for sim, tracker in fleets.values()))
    ros.drain(20)                          # late messages of the other fleet would show now
    for fleet, (sim, tracker) in fleets.items():
        assert sim.not_running == set(), fleet
        assert sim.step == 20, fleet
        assert tracker.clock == [k * TS_NS for k in range(21)], fleet
        for robot in ROBOTS:
            assert len(tracker.odom[robot]) == 21 and len(tracker.poses[robot]) == 21
            stamps = [o.header.stamp.sec * 10 ** 9 + o.header.stamp.nanosec
                      for o in tracker.odom[robot]]
            assert stamps == [k * TS_NS for k in range(21)], (fleet, robot)
        assert sim._odom_pub['robot1'].topic_name == f'/{fleet}/robot1/odom'
        assert sim._ack_sub.topic_name == f'/{fleet}/lockstep_ack'
    # Different seeds, different runs: each tracker saw its own fleet's odometry.
    a, b = (fleets[f][1].odom['robot1'][-1].pose.pose.position.x for f in ('fleet_a', 'fleet_b'))
    assert a != b


def test_first_step_waits_for_the_pose_subscribers(files: tuple[Path, Path, DelaysData],
                                                   ros_factory: HarnessFactory) -> None:
    """pose_subscribers:=1: no step before a pose reader has matched; it then gets step 0."""
    scenario, _, delays = files
    base = dict(flatten('', delays_to_parameters(delays)), scenario_file=str(scenario))
    for key in ('clock_subscribers', 'pose_subscribers'):
        with pytest.raises(InputError, match=key):
            parse_simulation_parameters({**base, key: -1})
    ros = ros_factory()
    tracker = ros.add(FakeTracker(context=ros.context))
    sim = ros.add(Simulation(context=ros.context, parameter_overrides=overrides(
        scenario, delays, end_time=1.0, pose_subscribers=2, clock_subscribers=1)))
    # The fake tracker reads /clock and the poses: one reader each, one pose reader short.
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        ros.spin_once()
    assert not sim.started and tracker.clock == []
    listener = ros.add(Node('pose_listener', context=ros.context))
    seen: list[int] = []
    for robot in ROBOTS:
        listener.create_subscription(PoseStamped, f'{robot}/pose', lambda msg: seen.append(
            msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec), 100)
    ros.spin_until(lambda: sim.finished and len(seen) == 22 and len(tracker.clock) == 11)
    assert sorted(seen) == sorted(2 * [k * TS_NS for k in range(11)])
    assert tracker.clock == [k * TS_NS for k in range(11)]


# ------------------------------------------------------------------ wire format (no ROS graph)

@pytest.mark.parametrize('robot', ['r', 'ab', 'abc', 'robot1', 'robot_12', 'fleet/robot123'])
def test_odometry_pose_and_clock_bytes_read_back_as_the_messages(robot: str) -> None:
    """The serialized templates decode (rclpy) to the messages the typed API would build."""
    from geometry_msgs.msg import Point, Pose
    from rclpy.serialization import deserialize_message, serialize_message
    from skidsync_ros.nodes.rosconv import quaternion_from_yaw
    from skidsync_ros.nodes.simulation import odometry_covariance
    from skidsync_ros.nodes.wire import clock_to_cdr, OdometryWire, PoseWire
    rng = np.random.default_rng(len(robot))
    covariance = odometry_covariance(0.01, 0.02)
    odometry_wire = OdometryWire(f'{robot}/odom', f'{robot}/base_link', covariance)
    pose_wire = PoseWire('map')
    for _ in range(20):
        sec, nanosec = int(rng.integers(0, 2 ** 31 - 1)), int(rng.integers(0, 10 ** 9))
        x, y, yaw, v, w = rng.uniform(-50.0, 50.0, 5)
        pose = Pose(position=Point(x=float(x), y=float(y)), orientation=quaternion_from_yaw(yaw))
        expected = Odometry()
        expected.header.stamp.sec, expected.header.stamp.nanosec = sec, nanosec
        expected.header.frame_id = f'{robot}/odom'
        expected.child_frame_id = f'{robot}/base_link'
        expected.pose.pose = pose
        expected.pose.covariance = covariance
        expected.twist.twist.linear.x, expected.twist.twist.angular.z = float(v), float(w)
        data = odometry_wire.encode(sec, nanosec, np.array([x, y, yaw]), v, w)
        assert deserialize_message(data, Odometry) == expected
        assert len(data) == len(serialize_message(expected))
        stamped = PoseStamped(pose=pose)
        stamped.header.stamp, stamped.header.frame_id = expected.header.stamp, 'map'
        data = pose_wire.encode(sec, nanosec, (x, y, yaw))
        assert deserialize_message(data, PoseStamped) == stamped
        assert len(data) == len(serialize_message(stamped))
        clock = Clock(clock=expected.header.stamp)
        assert clock_to_cdr(sec, nanosec) == serialize_message(clock)


def test_twist_bytes_are_decoded_and_other_encodings_left_to_rclpy() -> None:
    """twist_from_cdr reads linear.x and angular.z; big endian or short data gives None."""
    from geometry_msgs.msg import Vector3
    from rclpy.serialization import serialize_message
    from skidsync_ros.nodes.wire import twist_from_cdr
    twist = Twist(linear=Vector3(x=0.25, y=1.0, z=2.0), angular=Vector3(x=3.0, y=4.0, z=-0.5))
    data = serialize_message(twist)
    assert twist_from_cdr(data) == (0.25, -0.5)
    assert twist_from_cdr(b'\x00\x00\x00\x00' + data[4:]) is None      # CDR big endian
    assert twist_from_cdr(data[:-1]) is None
