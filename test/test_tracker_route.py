"""
The tracker in route mode (nodes/tracker.py with ``tube_file``): no scenario route of its own.

The tracker is built in-process with only the robot type (the shipped delays file as its
``tube_file`` and the shipped scenario as its ``scenario_file``) for a robot, ``robot7``,
that neither file knows. Its timed reference comes only from ``/robot7/plan``, published
here as the coordinator does (``coordinator.plan_message`` of a route certified by
``route_reference``), and its level schedule is derived from that plan. The tester plays
the simulation's part of the lockstep protocol with the package's own physics
(:class:`skidsync_ros.core.sim.physics.FleetSimulator`: slip, channel delay, odometry
noise, seeded).
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path as FilePath
import subprocess
import sys
from typing import Any, Iterator, Optional

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry, Path
import numpy as np
import pytest
from rcl_interfaces.msg import Log
from rclpy.parameter import Parameter
from std_msgs.msg import Float64

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.common.trajectory import TimedTrajectory
from skidsync_ros.core.io.delays import DelaysData, PER_TYPE_FIELDS, write_delays
from skidsync_ros.core.offline.tube import level_profile
from skidsync_ros.core.online.control import (schedule_level, trajectory_from_stamps,
                                              TrackingController, yaw_from_quaternion)
from skidsync_ros.core.online.plans import load_robot_type, plan_level_schedule
from skidsync_ros.core.online.routes import RobotTube, route_reference
from skidsync_ros.core.sim.physics import FleetSimulator
from skidsync_ros.nodes.coordinator import Coordinator, plan_message
from skidsync_ros.nodes.rosconv import LATCHED, nanoseconds_from_stamp
from skidsync_ros.nodes.tracker import TrackerNode
from support.fixtures import make_delays
from support.ros_harness import closing_factory, domain_id, RosHarness, stamp

ROOT = FilePath(__file__).resolve().parents[1]
PAPER_SCENARIO = ROOT / 'config' / 'paper_scenario.yaml'
PAPER_DELAYS = ROOT / 'config' / 'paper_delays.yaml'
ROBOT = 'robot7'                                   # in neither file
#: A route with one 37 deg corner, certifiable for the paper's robot type.
ROUTE = [[2.0, 3.0], [5.0, 3.0], [7.4, 4.8]]
ROUTE_MODE = {'tube_file': str(PAPER_DELAYS), 'scenario_file': str(PAPER_SCENARIO)}


def status_value(status: DiagnosticStatus, key: str) -> str:
    return next(kv.value for kv in status.values if kv.key == key)


@pytest.fixture(scope='module')
def robot_type() -> tuple[Any, RobotTube]:
    """Read the shipped robot type as the route-mode nodes read it."""
    return load_robot_type(str(PAPER_DELAYS), str(PAPER_SCENARIO))


def plan_reference(trajectory: TimedTrajectory, start: float) -> TimedTrajectory:
    """Return the timed reference a tracker rebuilds from the plan (nanosecond stamps)."""
    msg = plan_message(trajectory, start)
    start_ns = nanoseconds_from_stamp(msg.header.stamp)
    return trajectory_from_stamps(
        [(p.pose.position.x, p.pose.position.y) for p in msg.poses],
        [(nanoseconds_from_stamp(p.header.stamp) - start_ns) * 1e-9 for p in msg.poses])


class Harness(RosHarness):
    """A route-mode tracker for robot7 and a tester node in their own context and domain."""

    def __init__(self, overrides: Optional[dict[str, Any]] = None) -> None:
        super().__init__(domain_id(__file__))
        parameters = {'use_sim_time': True, **ROUTE_MODE, **(overrides or {})}
        self.tracker = self.add(TrackerNode(
            context=self.context, namespace=ROBOT,
            parameter_overrides=[Parameter(k, value=v) for k, v in parameters.items()]),
            sim_time=True)
        self.add_tester()
        self.odom_pub = self.tester.create_publisher(Odometry, f'/{ROBOT}/odom', 10)
        self.plan_pub = self.tester.create_publisher(Path, f'/{ROBOT}/plan', LATCHED)
        self.commands: list[Twist] = []
        self.statuses: list[DiagnosticStatus] = []
        self.levels: list[float] = []
        self.logs: list[Log] = []
        sub = self.tester.create_subscription
        self.cmd_sub = sub(Twist, f'/{ROBOT}/cmd_vel', self.commands.append, 10)
        self.status_sub = sub(DiagnosticStatus, f'/{ROBOT}/tracker_status',
                              self.statuses.append, 10)
        self.level_sub = sub(Float64, f'/{ROBOT}/tube_level',
                             lambda m: self.levels.append(m.data), 10)
        self.log_sub = sub(Log, '/rosout', lambda m: self.logs.append(m)
                           if m.name == f'{ROBOT}.tracker' else None, 200)
        self.spin_until(lambda: (self.odom_pub.get_subscription_count() > 0
                                 and self.clock_pub.get_subscription_count() > 0
                                 and self.plan_pub.get_subscription_count() > 0
                                 and self.cmd_sub.get_publisher_count() > 0
                                 and self.status_sub.get_publisher_count() > 0
                                 and self.level_sub.get_publisher_count() > 0))

    def publish(self, msg: Path) -> DiagnosticStatus:
        """Publish a plan; return the status the tracker answers it with (refused: None)."""
        before = len(self.statuses)
        self.plan_pub.publish(msg)
        self.spin_until(lambda: len(self.statuses) > before)
        return self.statuses[-1]

    def refused(self, msg: Path) -> str:
        """Publish a plan the tracker refuses; return its logged reason."""
        before = len(self.logs)
        self.plan_pub.publish(msg)
        self.spin_until(lambda: any(m.level == Log.ERROR for m in self.logs[before:]))
        errors = [m.msg for m in self.logs[before:] if m.level == Log.ERROR]
        assert len(errors) == 1
        return errors[0]

    def odom(self, t: float, pose: tuple[float, float, float]) -> Twist:
        """Lockstep round: /clock, then odometry; return the one command it answers."""
        self.set_clock(t)
        before, statuses = len(self.commands), len(self.statuses)
        msg = Odometry()
        msg.header.stamp = stamp(t)
        msg.header.frame_id = f'{ROBOT}/odom'
        msg.pose.pose.position.x, msg.pose.pose.position.y = float(pose[0]), float(pose[1])
        msg.pose.pose.orientation.z = math.sin(pose[2] / 2.0)
        msg.pose.pose.orientation.w = math.cos(pose[2] / 2.0)
        self.odom_pub.publish(msg)
        self.spin_until(lambda: len(self.commands) > before and len(self.statuses) > statuses)
        return self.commands[-1]


@pytest.fixture
def harness_factory():
    with closing_factory(Harness) as make:
        yield make


#: Plan starts: sim time, and wall-clock seconds (a real fleet's, near 1.7e9 s).
STARTS = [0.0, 48.621524712, 1234.5678, 1_765_000_000.123456789]


@pytest.mark.pure
@pytest.mark.parametrize('start', STARTS)
def test_the_level_schedule_of_a_paper_plan_is_the_delays_files(
        robot_type: tuple[Any, RobotTube], start: float) -> None:
    """Each shipped route's plan, as the tracker reads it, gives the file's tube_levels."""
    data, tube = robot_type
    for robot in data.robots:
        plan = plan_reference(data.trajectories[robot], start)
        levels = plan_level_schedule(plan.waypoints, tube)
        assert np.array_equal(levels, data.tube_levels[robot])


@pytest.mark.pure
def test_the_level_schedule_of_random_plans_is_the_certified_one(
        robot_type: tuple[Any, RobotTube]) -> None:
    """
    Seeded random routes (2-5 segments, turns up to 45 deg): the plan's schedule is exact.

    Each certifiable route's ``route_reference`` schedule equals the one the tracker
    derives from its plan, bit for bit, from a sim-time and a wall-clock start.
    """
    _, tube = robot_type
    rng = np.random.default_rng(20261218)
    checked = 0
    for _ in range(25):
        heading = rng.uniform(-math.pi, math.pi)
        points = [np.array([20.0, 20.0])]
        for segment in range(int(rng.integers(2, 6))):
            if segment:
                heading += rng.uniform(-math.radians(45.0), math.radians(45.0))
            points.append(points[-1] + rng.uniform(2.0, 4.0) * np.array(
                [math.cos(heading), math.sin(heading)]))
        try:
            _, trajectory, levels, _ = route_reference(ROBOT, np.round(points, 4), tube)
        except InputError:
            continue                        # a corner too sharp for its segments
        checked += 1
        for start in (STARTS[1], STARTS[-1] + rng.uniform(0.0, 1e6)):
            plan = plan_reference(trajectory, start)
            assert np.array_equal(plan_level_schedule(plan.waypoints, tube), levels)
    assert checked >= 10


@pytest.mark.pure
def test_the_schedule_comes_from_the_poses_not_the_wall_clock_stamps(
        robot_type: tuple[Any, RobotTube]) -> None:
    """
    The stamps of a wall-clock plan, taken as its times, would give a far higher schedule.

    ``start + t_k`` in float seconds near 1.7e9 s is rounded to 0.2 us: gaps between the
    heading blends of the arc's waypoints, each counted as two yaw-rate changes by the
    level rule. The tracker times the poses at vD instead (core/online/plans.py).
    """
    _, tube = robot_type
    _, trajectory, levels, _ = route_reference(ROBOT, ROUTE, tube)
    plan = plan_reference(trajectory, STARTS[-1])
    rounding = np.abs(plan.times - trajectory.times).max()      # float seconds near 1.7e9
    assert 1e-8 < rounding < 1e-6                                 # s: spaced 2.4e-7 s
    from_stamps = level_profile(tube.tube, plan, tube.scenario.initial_error,
                                tube.scenario.tube.level_excess_ratio)
    assert from_stamps[:, 1].max() > 200.0 and levels[:, 1].max() < 3.0
    assert np.array_equal(plan_level_schedule(plan.waypoints, tube), levels)


@pytest.mark.pure
def test_a_plan_the_type_cannot_take_is_refused(robot_type: tuple[Any, RobotTube]) -> None:
    """A near U-turn without a fillet: its level exceeds the type's cap; key 'plan'."""
    _, tube = robot_type
    raw = TimedTrajectory.from_waypoints(np.array([[2.0, 3.0], [5.0, 3.0], [2.0, 3.3]]), 0.2)
    with pytest.raises(InputError, match=r"key 'plan': its tube level reaches 3\.\d\d .*"
                                         r"above tube.corner_level_max = 3 "):
        plan_level_schedule(raw.waypoints, tube)


@pytest.mark.pure
def test_the_controller_takes_each_plans_schedule(robot_type: tuple[Any, RobotTube]) -> None:
    """plan_levels: a robot in no file, a schedule with every plan, bad schedules refused."""
    data, tube = robot_type
    with pytest.raises(InputError, match="robot 'robot7': unknown robot"):
        TrackingController(data, ROBOT)
    controller = TrackingController(data, ROBOT, plan_levels=True)
    assert math.isnan(controller.level_at(0.0))
    _, trajectory, levels, _ = route_reference(ROBOT, ROUTE, tube)
    with pytest.raises(InputError, match="key 'tube_levels', robot 'robot7': expected the "
                                         "plan's level schedule"):
        controller.set_reference(trajectory, 1.0)
    for bad, message in [(levels[:, :1], 'expected a level schedule of rows'),
                         (levels[1:], 'expected times from 0 s'),
                         (levels[::-1], 'expected times from 0 s'),
                         (np.array([[0.0, 0.5]]), 'expected levels >= 1'),
                         (np.array([[0.0, math.nan]]), 'expected finite')]:
        with pytest.raises(InputError, match=message):
            controller.set_reference(trajectory, 1.0, bad)
    controller.set_reference(trajectory, 1.0, levels)
    for row in range(len(levels)):
        assert controller.level_at(float(levels[row, 0])) == levels[row, 1]
        assert controller.level_at(float(levels[row, 0]) - 1e-9) == levels[max(row - 1, 0), 1]
    controller.clear_reference()
    assert math.isnan(controller.level_at(0.0))
    # Offline mode: the delays file's schedule, unless a plan brings its own.
    offline = TrackingController(data, 'robot1')
    offline.set_reference(data.trajectories['robot1'], 0.0)
    assert offline.level_at(5.0) == data.level_at('robot1', 5.0)


@pytest.mark.ros
def test_a_tracker_with_only_a_tube_file_follows_the_plan_in_its_tube(
        harness_factory, robot_type: tuple[Any, RobotTube]) -> None:
    """
    robot7 (in no file) follows a certified route's plan on the simulated robot.

    Twice, on one tracker: a plan starting at 5 s (sim time) and one at 1765000000 s (a
    wall clock's seconds, where the stamps round to 0.2 us). The level schedule the
    tracker holds and reports (/diagnostics ``tube_schedule``) is the route's, from
    ``route_reference``; every command is the pure law's on the same odometry with that
    schedule; the tube level stays <= 1 (the error inside the scheduled tube) from
    departure to arrival, and the robot arrives.
    """
    data, tube = robot_type
    _, trajectory, levels, _ = route_reference(ROBOT, ROUTE, tube)
    h = harness_factory()
    ts = data.sampling_time
    for run, start in enumerate((5.0, 1_765_000_000.0)):
        h.set_clock(start - 1.0)
        status = h.publish(plan_message(trajectory, start))
        assert status_value(status, 'state') == 'waiting'
        assert status_value(status, 'plan_start') == f'{start:.9f}'
        held = h.tracker._controller
        assert np.array_equal(held._levels, levels)
        reference = TrackingController(data, ROBOT, data.departure_tolerance,
                                       plan_levels=True)
        reference.set_reference(held.trajectory, start, levels)
        # The simulated robot's own time starts at 0 (its physics steps from there).
        simulator = FleetSimulator(tube.scenario, {ROBOT: trajectory}, seed=11 + run)
        states, tube_levels = [], []
        for k in range(int(math.ceil((trajectory.duration + 2.0) / ts)) + 1):
            local = round(0.5 + ts * k, 9)
            t = start - 0.5 + ts * k
            simulator.step_to(local)
            x, y, theta = simulator.measured_pose(ROBOT)
            command = h.odom(t, (x, y, theta))
            yaw = yaw_from_quaternion(0.0, 0.0, math.sin(theta / 2.0), math.cos(theta / 2.0))
            expected = reference.step(nanoseconds_from_stamp(stamp(t)) * 1e-9, (x, y, yaw))
            assert (command.linear.x, command.angular.z) == (expected.v, expected.w)
            simulator.command(ROBOT, command.linear.x, command.angular.z, local)
            states.append(status_value(h.statuses[-1], 'state'))
            if states[-1] == 'tracking':
                tube_levels.append(h.levels[-1])
                diagnostics = {kv.key: kv.value
                               for s in h.tracker.diagnostics_message().status
                               if s.name.endswith('tracking') for kv in s.values}
                assert float(diagnostics['tube_schedule']) == pytest.approx(
                    schedule_level(levels, expected.tau), rel=1e-5)
        assert states[0] == 'waiting' and states[-1] == 'arrived'
        assert states.count('tracking') >= int(trajectory.duration / ts) - 1
        assert max(tube_levels) <= 1.0
        goal = trajectory.waypoints[-1]
        assert math.dist(simulator.true_pose(ROBOT)[:2], goal) < 0.2


@pytest.mark.ros
def test_a_malformed_plan_is_refused_with_its_reason_and_the_robot_holds_still(
        harness_factory, robot_type: tuple[Any, RobotTube]) -> None:
    """Another speed, another frame, a repeated pose, an untakeable turn: refused, still."""
    _, tube = robot_type
    _, trajectory, _, _ = route_reference(ROBOT, ROUTE, tube)
    h = harness_factory()
    h.set_clock(1.0)

    def plan(**change: Any) -> Path:
        msg = plan_message(trajectory, 2.0)
        if 'frame' in change:
            msg.header.frame_id = change['frame']
        if 'slower' in change:
            for pose in msg.poses[1:]:
                t = nanoseconds_from_stamp(pose.header.stamp) * 1e-9
                pose.header.stamp = stamp(2.0 + (t - 2.0) * change['slower'])
        if 'repeat' in change:
            msg.poses[3].pose.position = msg.poses[2].pose.position
        return msg

    u_turn = plan_message(TimedTrajectory.from_waypoints(
        np.array([[2.0, 3.0], [5.0, 3.0], [2.0, 3.3]]), 0.2), 2.0)
    cases = [
        (plan(slower=1.25), "plan refused: plan: segment 0 is timed for 0.160000 m/s, "
                            "expected the nominal speed 0.2 m/s; holding still"),
        (plan(frame='odom'), "plan refused: key 'header.frame_id': plan in frame 'odom', "
                             "expected 'map'; holding still"),
        (plan(repeat=True), 'plan refused: plan: pose 3 repeats pose 2; expected segments '
                            'of positive length; holding still'),
        (u_turn, "plan refused: key 'plan': its tube level reaches 3.19 (departure and "
                 'corner transients), above tube.corner_level_max = 3 of the robot type'),
    ]
    for number, (msg, reason) in enumerate(cases):
        logged = h.refused(msg)
        assert logged.startswith(reason), logged
        assert h.tracker._controller.trajectory is None
        command = h.odom(round(2.0 + 0.1 * number, 9), (2.0, 3.0, 0.0))   # past the start
        assert (command.linear.x, command.angular.z) == (0.0, 0.0)
        assert status_value(h.statuses[-1], 'state') == 'waiting'
        assert status_value(h.statuses[-1], 'plan_start') == ''
    # A good plan is taken after them; a malformed one then drops it before departure.
    status = h.publish(plan_message(trajectory, 3.0))
    assert status_value(status, 'plan_start') == '3.000000000'
    logged = h.refused(plan(frame='odom'))
    assert logged.endswith('holding still (the plan held before is dropped)')
    command = h.odom(3.0, (2.0, 3.0, 0.0))
    assert (command.linear.x, command.angular.z) == (0.0, 0.0)
    assert h.tracker._controller.trajectory is None


@pytest.fixture(scope='module')
def construction() -> Iterator[RosHarness]:
    """One context for the tests that only build nodes (one domain id for all of them)."""
    harness = RosHarness(domain_id(__file__))
    yield harness
    harness.close()


def mixed_delays() -> DelaysData:
    """Build a mixed fleet's delays data: robot1 of type slow, robot2 of fast (0.3 m/s)."""
    base = make_delays({'robot1': [[0.0, 0.0], [2.0, 0.0]], 'robot2': [[5.0, 5.0], [7.0, 5.0]]})
    slow = base.type_data('')
    fast = dataclasses.replace(slow, nominal_speed=0.3, speed_max=0.5,
                               tube=dataclasses.replace(slow.tube, gain=2.0 * slow.tube.gain))
    fleet = {item.name: getattr(base, item.name) for item in dataclasses.fields(DelaysData)
             if item.name not in (*PER_TYPE_FIELDS, 'robot_types', 'robot_type')}
    fleet['trajectories'] = dict(fleet['trajectories'], robot2=TimedTrajectory.from_waypoints(
        np.array([[5.0, 5.0], [7.0, 5.0]]), 0.3))
    return DelaysData.mixed_fleet({'slow': slow, 'fast': fast},
                                  {'robot1': 'slow', 'robot2': 'fast'}, **fleet)


@pytest.mark.ros
def test_route_mode_start_up_refusals_name_the_parameter(
        construction: RosHarness, tmp_path: FilePath) -> None:
    """Neither file, both, no scenario, another type, a mixed file, a delays key: one line."""
    other = tmp_path / 'other_scenario.yaml'
    other.write_text(PAPER_SCENARIO.read_text(encoding='utf-8').replace(
        'name: paper_indoor', 'name: another_type'), encoding='utf-8')
    mixed = tmp_path / 'mixed_delays.yaml'
    write_delays(mixed, mixed_delays())
    cases = [
        ({}, "key 'delays_file': no delays file: set -p delays_file:=DELAYS.yaml or start "
             'with --ros-args --params-file DELAYS.yaml (the output of the offline phase); '
             'or, in route mode, -p tube_file:=DELAYS.yaml -p scenario_file:=SCENARIO.yaml '
             '(the robot type)'),
        ({**ROUTE_MODE, 'delays_file': str(PAPER_DELAYS)},
         "key 'delays_file': route mode (tube_file set) takes no delays file"),
        ({'tube_file': str(PAPER_DELAYS)}, "key 'scenario_file': route mode needs "
                                           'scenario_file:=PATH'),
        ({'scenario_file': str(PAPER_SCENARIO)}, "key 'scenario_file': scenario_file is the "
                                                 'robot type of route mode'),
        ({**ROUTE_MODE, 'scenario_file': str(other)},
         f"{PAPER_DELAYS}, key 'scenario_digest': the tube file was made from scenario "
         'digest'),
        ({**ROUTE_MODE, 'tube_file': str(mixed)},       # a mixed file of another scenario
         f"{mixed}, key 'scenario_digest': the tube file was made from scenario digest "
         "'fixture'"),
        ({**ROUTE_MODE, 'gamma': 0.5}, "unknown parameter 'gamma'"),
        ({**ROUTE_MODE, 'robot_name': 'bad name'}, "key 'robot_name': expected a ROS name "
                                                   "token as the robot name, got 'bad name'"),
    ]
    for overrides, message in cases:
        with pytest.raises(InputError) as error:
            TrackerNode(context=construction.context, namespace=ROBOT,
                        parameter_overrides=[Parameter(k, value=v)
                                             for k, v in overrides.items()])
        assert str(error.value).startswith(message), str(error.value)
        assert '\n' not in str(error.value)


@pytest.mark.ros
def test_an_offline_tracker_of_a_mixed_fleet_takes_its_robots_type(
        construction: RosHarness, tmp_path: FilePath) -> None:
    """A mixed fleet's delays file: each tracker gets its own type's vD, gain and limits."""
    data = mixed_delays()
    path = tmp_path / 'mixed_delays.yaml'
    write_delays(path, data)
    for robot, kind in (('robot1', 'slow'), ('robot2', 'fast')):
        node = TrackerNode(context=construction.context, namespace=robot,
                           parameter_overrides=[Parameter('delays_file', value=str(path))])
        try:
            expected = data.type_data(kind)
            assert node._data.nominal_speed == expected.nominal_speed
            assert node._data.speed_max == expected.speed_max
            assert np.array_equal(node._controller._gain, expected.tube.gain)
            assert node._controller.level_at(0.0) == data.level_at(robot, 0.0)
        finally:
            node.destroy_node()


@pytest.mark.ros
def test_the_route_mode_coordinator_lists_robots_among_its_parameters(
        construction: RosHarness) -> None:
    """An unknown override in route mode names every known parameter, robots included."""
    with pytest.raises(InputError) as error:
        Coordinator(context=construction.context, parameter_overrides=[
            Parameter('mode', value='route'), Parameter('zzzzqq', value=1)])
    assert str(error.value) == (
        "unknown parameter 'zzzzqq' (known: mode, robots, scenario_file, "
        'start_type_description_service, state_file, tube_file, use_sim_time, '
        'windows_mode)')
    with pytest.raises(InputError, match=r"unknown parameter 'robts' \(did you mean "
                                         r"'robots'\?\)"):
        Coordinator(context=construction.context, parameter_overrides=[
            Parameter('mode', value='route'), Parameter('robts', value=['robot1'])])


@pytest.mark.multiprocess
def test_main_without_delays_or_tube_file_exits_with_one_line() -> None:
    """The tracker process with no file at all: status 2, one error line naming both."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=str(domain_id(__file__)))
    result = subprocess.run(
        [sys.executable, '-m', 'skidsync_ros.nodes.tracker', '--ros-args', '-r',
         f'__ns:=/{ROBOT}'], env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    lines = [line for line in (result.stdout + result.stderr).splitlines() if line.strip()]
    assert len(lines) == 1 and 'ERROR' in lines[0], lines
    assert "key 'delays_file': no delays file" in lines[0] and 'tube_file:=' in lines[0]
