"""
Tests of the tracker node (nodes/tracker.py), in-process with fake odometry and plans.

The tester plays the simulation's part of the lockstep protocol: it publishes ``/clock`` and
then one odometry message stamped with the same time, and waits for the tracker's answer.
The tracker runs on sim time, so the stale-odometry watchdog is driven by the test clock.
"""

from __future__ import annotations

import math
import os
from pathlib import Path as FilePath
import subprocess
import sys
from typing import Any, Optional

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped, Twist, TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry, Path
import numpy as np
import pytest
from rclpy.parameter import Parameter
from std_msgs.msg import Float64, Float64MultiArray
from std_srvs.srv import Trigger

from skidsync_ros.core.online.control import TrackingController, yaw_from_quaternion
from skidsync_ros.core.io.delays import DelaysData, write_delays
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.nodes.rosconv import LATCHED
from skidsync_ros.nodes.tracker import TrackerNode
from support.fixtures import make_delays
from support.ros_harness import closing_factory, domain_id, RosHarness, stamp

WAYPOINTS = {'robot1': [[0.0, 0.0], [0.4, 0.0], [0.4, 0.4]],      # 2 s + 2 s at 0.2 m/s
             'robot2': [[5.0, 5.0], [7.0, 5.0]]}
WINDOWS = {('robot1', 'robot2'): [(-3.0, 3.0)]}


def status_value(status: DiagnosticStatus, key: str) -> str:
    return next(kv.value for kv in status.values if kv.key == key)


class Harness(RosHarness):
    """A tracker for robot1 and a tester node in their own context and domain."""

    def __init__(self, tmp_path: FilePath, overrides: Optional[dict] = None,
                 stamped: bool = False,
                 waypoints: Optional[dict[str, list[list[float]]]] = None) -> None:
        self.data: DelaysData = make_delays(waypoints or WAYPOINTS, windows=WINDOWS)
        self.params_file = tmp_path / 'delays.yaml'
        write_delays(self.params_file, self.data)
        super().__init__(domain_id(__file__))
        parameters = {'use_sim_time': True, 'cmd_vel_stamped': stamped, **(overrides or {})}
        self.tracker = self.add(TrackerNode(
            context=self.context, namespace='robot1',
            cli_args=['--ros-args', '--params-file', str(self.params_file)],
            parameter_overrides=[Parameter(k, value=v) for k, v in parameters.items()]),
            sim_time=True)
        self.add_tester()
        self.odom_pub = self.tester.create_publisher(Odometry, '/robot1/odom', 10)
        self.plan_pub = self.tester.create_publisher(Path, '/robot1/plan', LATCHED)
        self.commands: list[Any] = []
        self.statuses: list[DiagnosticStatus] = []
        self.levels: list[float] = []
        self.errors: list[Vector3Stamped] = []
        self.wheels: list[list[float]] = []
        self.requests = 0
        sub = self.tester.create_subscription
        self.cmd_sub = sub(TwistStamped if stamped else Twist, '/robot1/cmd_vel',
                           self.commands.append, 10)
        self.status_sub = sub(DiagnosticStatus, '/robot1/tracker_status',
                              self.statuses.append, 10)
        self.other_subs = [
            sub(Float64, '/robot1/tube_level', lambda m: self.levels.append(m.data), 10),
            sub(Vector3Stamped, '/robot1/tracking_error', self.errors.append, 10),
            sub(Float64MultiArray, '/robot1/wheel_speeds',
                lambda m: self.wheels.append(list(m.data)), 10)]
        self.tester.create_service(Trigger, '/robot1/request_start', self._on_request)
        self.spin_until(lambda: (self.odom_pub.get_subscription_count() > 0
                                 and self.clock_pub.get_subscription_count() > 0
                                 and self.plan_pub.get_subscription_count() > 0
                                 and self.cmd_sub.get_publisher_count() > 0
                                 and self.status_sub.get_publisher_count() > 0
                                 and all(s.get_publisher_count() > 0
                                         for s in self.other_subs)))

    def _on_request(self, request: Trigger.Request,
                    response: Trigger.Response) -> Trigger.Response:
        self.requests += 1
        response.success = True
        response.message = 'start_time=20.0'
        return response

    def publish_plan(self, start: float, points: Optional[list[list[float]]] = None) -> None:
        trajectory = self.data.trajectories['robot1']
        points = trajectory.waypoints.tolist() if points is None else points
        msg = Path()
        msg.header.stamp = stamp(start)
        msg.header.frame_id = 'map'
        for point, t in zip(points, trajectory.times):
            pose = PoseStamped()
            pose.header.stamp = stamp(start + float(t))
            pose.header.frame_id = 'map'
            pose.pose.position.x, pose.pose.position.y = float(point[0]), float(point[1])
            msg.poses.append(pose)
        before = len(self.statuses)
        self.plan_pub.publish(msg)
        # The tracker reports the plan it now holds at once, without waiting for odometry.
        self.spin_until(lambda: len(self.statuses) > before)
        status = self.statuses[-1]
        assert status_value(status, 'state') == 'waiting'
        assert status_value(status, 'plan_start') == f'{start:.9f}'
        assert self.tracker._controller.start_time == pytest.approx(start)

    def cancel_plan(self) -> DiagnosticStatus:
        """Publish an empty plan; return the status the tracker answers it with."""
        before = len(self.statuses)
        self.plan_pub.publish(Path())
        self.spin_until(lambda: len(self.statuses) > before)
        return self.statuses[-1]

    def odom(self, t: float, pose: tuple[float, float, float]) -> Any:
        """Lockstep round: /clock, then odometry; return the one command it answers."""
        self.set_clock(t)
        before, statuses, wheels = len(self.commands), len(self.statuses), len(self.wheels)
        msg = Odometry()
        msg.header.stamp = stamp(t)
        msg.header.frame_id = 'robot1/odom'
        msg.child_frame_id = 'robot1/base_link'
        msg.pose.pose.position.x, msg.pose.pose.position.y = pose[0], pose[1]
        msg.pose.pose.orientation.z = math.sin(pose[2] / 2.0)
        msg.pose.pose.orientation.w = math.cos(pose[2] / 2.0)
        self.odom_pub.publish(msg)
        self.spin_until(lambda: len(self.commands) > before and len(self.statuses) > statuses
                        and len(self.wheels) > wheels)
        return self.commands[-1]


@pytest.fixture
def harness_factory(tmp_path: FilePath):
    with closing_factory(lambda **kwargs: Harness(tmp_path, **kwargs)) as make:
        yield make


@pytest.mark.ros
def test_one_command_per_odometry_zero_before_start_stop_at_end(harness_factory) -> None:
    h = harness_factory()
    h.set_clock(4.0)
    h.publish_plan(start=5.0)
    planned = h.tracker._controller.trajectory          # as the node rebuilt it from /plan
    assert planned.waypoints == pytest.approx(h.data.trajectories['robot1'].waypoints)
    assert planned.times == pytest.approx(h.data.trajectories['robot1'].times, abs=1e-9)
    reference = TrackingController(h.data, 'robot1')
    reference.set_reference(planned, 5.0)
    rng = np.random.default_rng(7)
    states = []
    sent = 0
    for k in range(50):                               # 4.5 s .. 9.4 s; arrival at 9.0 s
        t = round(4.5 + 0.1 * k, 9)
        tau = min(max(t - 5.0, 0.0), 4.0)
        ref, heading, _ = h.data.trajectories['robot1'].reference_at(tau)
        pose = (ref[0] + rng.uniform(-0.05, 0.05), ref[1] + rng.uniform(-0.05, 0.05),
                heading + rng.uniform(-0.1, 0.1))
        command = h.odom(t, pose)
        sent += 1
        # The pure law on the same inputs, as the node reads them: stamp in nanoseconds,
        # heading from the quaternion.
        yaw = yaw_from_quaternion(0.0, 0.0, math.sin(pose[2] / 2.0), math.cos(pose[2] / 2.0))
        expected = reference.step(int(round(t * 1e9)) * 1e-9, (pose[0], pose[1], yaw))
        assert (command.linear.x, command.angular.z) == (expected.v, expected.w)
        assert h.wheels[-1] == list(expected.motor_speeds)
        status = h.statuses[-1]
        assert status.name == 'robot1'
        assert status_value(status, 'state') == expected.state
        assert float(status_value(status, 'progress_lag')) == pytest.approx(
            expected.progress_lag, abs=1e-5)
        states.append(expected.state)
    h.drain()
    assert len(h.commands) == sent and len(h.statuses) == sent + 1     # + the plan's
    assert {status_value(status, 'plan_start') for status in h.statuses} == {'5.000000000'}
    assert states[:5] == ['waiting'] * 5 and all(
        (c.linear.x, c.angular.z) == (0.0, 0.0) for c in h.commands[:5])
    assert states[5:45] == ['tracking'] * 40
    assert any(c.linear.x > 0.1 for c in h.commands[5:45])
    assert states[45:] == ['arrived'] * 5 and all(
        (c.linear.x, c.angular.z) == (0.0, 0.0) for c in h.commands[45:])
    assert h.errors[-1].header.frame_id == 'robot1/segment'
    assert len(h.levels) == sent and all(math.isfinite(v) for v in h.levels)


@pytest.mark.ros
def test_blended_heading_feed_forward_and_departure_history(harness_factory) -> None:
    # (0,0) -> (2,0) -> (2,2): the heading blends from 0 to pi/2 over tau in [5, 15] s at
    # w_D = pi/20 rad/s. The fixture gain acts on the error only (dv = -0.5 ex,
    # dw = -0.4 ey - eth), so on the reference the command is exactly [vD, w_D].
    corner = {'robot1': [[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]],
              'robot2': [[5.0, 5.0], [7.0, 5.0]]}
    h = harness_factory(waypoints=corner)
    h.publish_plan(start=1.0)
    # Before and at departure the history holds the zero commands [-vD, 0] in its 4 slots:
    # xi' P xi = 4 * 25 * 0.2^2 = 4 with P = diag(25, 11.1, 4, 25, ...), c = 1.
    h.odom(0.9, (0.0, 0.0, 0.0))
    assert status_value(h.statuses[-1], 'state') == 'waiting'
    assert h.levels[-1] == pytest.approx(4.0, abs=1e-12)
    command = h.odom(1.0, (0.0, 0.0, 0.0))
    assert (command.linear.x, command.angular.z) == pytest.approx((0.2, 0.0), abs=1e-12)
    assert h.levels[-1] == pytest.approx(4.0, abs=1e-12)
    for tau in (9.6, 9.7, 9.8, 9.9, 10.0):          # on the blended reference
        heading = math.pi / 20.0 * (tau - 5.0)
        command = h.odom(round(1.0 + tau, 9), (2.0 - 0.2 * (10.0 - tau), 0.0, heading))
        assert status_value(h.statuses[-1], 'state') == 'tracking'
        assert (command.linear.x, command.angular.z) == pytest.approx(
            (0.2, math.pi / 20.0), abs=1e-9)
        error = h.errors[-1].vector
        assert (error.x, error.y, error.z) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    # The stored deviations from [vD, w_D] are zero, so the level at tau = 10 s is 0.
    assert h.levels[-1] == pytest.approx(0.0, abs=1e-12)
    r, g = h.data.gear_radius, h.data.track_gauge
    assert h.wheels[-1] == pytest.approx([(0.2 + g * math.pi / 40.0) / r,
                                          (0.2 - g * math.pi / 40.0) / r], abs=1e-9)
    # Off the reference at the corner (tau = 10 s, heading pi/4): world offset (0.1, -0.1)
    # is ex = 0, ey = -0.2 / sqrt 2 in the blended frame.
    h.odom(11.0 + 1e-9, (2.1, -0.1, math.pi / 4.0))
    error = h.errors[-1].vector
    assert (error.x, error.y, error.z) == pytest.approx((0.0, -0.2 / math.sqrt(2.0), 0.0),
                                                        abs=1e-9)


@pytest.mark.ros
def test_plan_changes_are_reported_at_once(harness_factory) -> None:
    h = harness_factory()
    h.odom(1.0, (0.0, 0.0, 0.0))
    assert status_value(h.statuses[-1], 'plan_start') == ''
    h.publish_plan(start=3.25)                       # checks the status it answers with
    assert len(h.commands) == 1                       # a plan is not an odometry answer
    h.odom(1.1, (0.0, 0.0, 0.0))
    assert status_value(h.statuses[-1], 'plan_start') == '3.250000000'
    status = h.cancel_plan()
    assert status_value(status, 'state') == 'waiting'
    assert status_value(status, 'plan_start') == ''
    assert h.tracker._controller.trajectory is None
    command = h.odom(3.5, (0.0, 0.0, 0.0))            # no plan any more: no departure
    assert (command.linear.x, command.angular.z) == (0.0, 0.0)
    assert status_value(h.statuses[-1], 'state') == 'waiting'


@pytest.mark.ros
def test_no_plan_means_zero_command_and_waiting(harness_factory) -> None:
    h = harness_factory()
    command = h.odom(1.0, (0.0, 0.0, 0.0))
    assert (command.linear.x, command.angular.z) == (0.0, 0.0)
    assert status_value(h.statuses[-1], 'state') == 'waiting'
    assert h.statuses[-1].level == DiagnosticStatus.OK
    assert not h.levels and not h.errors              # no reference, no error to publish


@pytest.mark.ros
def test_stamped_commands_carry_the_odometry_stamp(harness_factory) -> None:
    h = harness_factory(stamped=True)
    h.publish_plan(start=1.0)
    command = h.odom(1.0, (0.0, 0.0, 0.0))
    assert isinstance(command, TwistStamped)
    assert (command.header.stamp.sec, command.header.stamp.nanosec) == (1, 0)
    assert command.header.frame_id == 'robot1/base_link'
    assert command.twist.linear.x == pytest.approx(0.2)


@pytest.mark.ros
def test_stale_odometry_zero_command_and_warning(harness_factory) -> None:
    h = harness_factory(overrides={'odom_timeout': 1.0})
    h.publish_plan(start=1.0)
    for k in range(6):
        h.odom(1.0 + 0.1 * k, (0.02 * k, 0.0, 0.0))
    assert h.commands[-1].linear.x > 0.0
    last_odom, answered = 1.5, len(h.commands)
    t = last_odom
    while not any(status_value(s, 'state') == 'stale_odom' for s in h.statuses):
        t = round(t + 0.1, 9)
        assert t < 10.0, 'never reported stale odometry'
        h.set_clock(t)
        h.drain(3)
        stale_now = any(status_value(s, 'state') == 'stale_odom' for s in h.statuses)
        assert not stale_now or t - last_odom > 1.0    # never before the timeout
    stale = next(s for s in h.statuses if status_value(s, 'state') == 'stale_odom')
    assert stale.level == DiagnosticStatus.WARN
    assert len(h.commands) > answered
    assert all((c.linear.x, c.angular.z) == (0.0, 0.0) for c in h.commands[answered:])
    # Odometry returns: the tracker answers it and leaves the stale state.
    h.odom(round(t + 0.1, 9), (0.1, 0.0, 0.0))
    assert status_value(h.statuses[-1], 'state') == 'tracking'
    assert h.statuses[-1].level != DiagnosticStatus.WARN or float(
        status_value(h.statuses[-1], 'tube_level')) > 1.0
    assert not h.tracker._stale


@pytest.mark.ros
def test_missed_departure_requests_a_new_start_once(harness_factory) -> None:
    h = harness_factory(overrides={'departure_tolerance': 0.5})
    h.publish_plan(start=2.0)
    for k in range(10):                                # first step 3 s after the start
        command = h.odom(5.0 + 0.1 * k, (0.0, 0.0, 0.0))
        assert (command.linear.x, command.angular.z) == (0.0, 0.0)
        assert status_value(h.statuses[-1], 'state') == 'missed_departure'
        assert h.statuses[-1].level == DiagnosticStatus.WARN
    h.spin_until(lambda: h.requests >= 1)
    h.drain()
    assert h.requests == 1
    # The coordinator grants a new start: the tracker waits for it, then departs.
    h.publish_plan(start=7.0)
    h.odom(6.9, (0.0, 0.0, 0.0))
    assert status_value(h.statuses[-1], 'state') == 'waiting'
    command = h.odom(7.0, (0.0, 0.0, 0.0))
    assert status_value(h.statuses[-1], 'state') == 'tracking'
    assert command.linear.x == pytest.approx(0.2)
    h.drain()
    assert h.requests == 1


@pytest.mark.ros
def test_parameter_callback_range_checks(harness_factory) -> None:
    h = harness_factory()
    node = h.tracker

    def accepted(name: str, value: Any) -> bool:
        return node.set_parameters([Parameter(name, value=value)])[0].successful

    assert not accepted('odom_timeout', 0.0)
    assert not accepted('odom_timeout', -1.0)
    assert not accepted('odom_timeout', math.inf)
    assert node.get_parameter('odom_timeout').value == 1.0
    assert accepted('odom_timeout', 0.5) and node._odom_timeout == 0.5
    assert not accepted('departure_tolerance', -0.1)
    assert accepted('departure_tolerance', 0.0)
    assert node._controller.departure_tolerance == 0.0
    assert not accepted('robot_name', 'robot2')
    assert not accepted('cmd_vel_stamped', True)
    assert not accepted('tube.margin', 0.5)
    result = node.set_parameters([Parameter('odom_timeout', value=-2.0)])[0]
    assert 'odom_timeout' in result.reason and '> 0' in result.reason


@pytest.mark.ros
def test_bad_parameters_refused_at_start_up(tmp_path: FilePath) -> None:
    data = make_delays(WAYPOINTS, windows=WINDOWS)
    params = tmp_path / 'delays.yaml'
    write_delays(params, data)
    harness = RosHarness(domain_id(__file__))
    try:
        for overrides, message in [({'odom_timeout': -1.0}, 'odom_timeout'),
                                   ({'departure_tolerance': -0.5}, 'departure_tolerance'),
                                   ({'robot_name': 'robot7'}, "robot 'robot7'")]:
            with pytest.raises(InputError, match=message):
                TrackerNode(context=harness.context, namespace='robot1',
                            cli_args=['--ros-args', '--params-file', str(params)],
                            parameter_overrides=[Parameter(k, value=v)
                                                 for k, v in overrides.items()])
    finally:
        harness.close()


@pytest.mark.multiprocess
def test_main_exits_with_status_2_on_bad_parameters(tmp_path: FilePath) -> None:
    data = make_delays(WAYPOINTS, windows=WINDOWS)
    params = tmp_path / 'delays.yaml'
    write_delays(params, data)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=str(domain_id(__file__)))
    result = subprocess.run(
        [sys.executable, '-m', 'skidsync_ros.nodes.tracker', '--ros-args', '-r',
         '__ns:=/robot1', '--params-file', str(params), '-p', 'odom_timeout:=-1.0'],
        env=env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    lines = [line for line in (result.stdout + result.stderr).splitlines() if line.strip()]
    assert len(lines) == 1 and 'odom_timeout' in lines[0] and 'ERROR' in lines[0]


# ------------------------------------------------------------------ wire format (no ROS graph)

@pytest.mark.parametrize('frames', [('', ''), ('a', 'b'), ('abc', 'abcd'),
                                    ('robot1/odom', 'robot1/base_link'), ('é', 'ü/x')])
def test_odometry_decoder_matches_rclpy(frames: tuple[str, str]) -> None:
    """odometry_from_cdr reads what rclpy serialized; other encodings and short data: None."""
    from rclpy.serialization import serialize_message
    from skidsync_ros.nodes.wire import odometry_fields, odometry_from_cdr
    rng = np.random.default_rng(7)
    for _ in range(10):
        msg = Odometry()
        msg.header.frame_id, msg.child_frame_id = frames
        msg.header.stamp.sec = int(rng.integers(-2 ** 31, 2 ** 31 - 1))
        msg.header.stamp.nanosec = int(rng.integers(0, 2 ** 32 - 1))
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        p.x, p.y, p.z, q.x, q.y, q.z, q.w = (float(v) for v in rng.normal(size=7))
        msg.twist.twist.linear.x = float(rng.normal())
        data = serialize_message(msg)
        assert odometry_from_cdr(data) == odometry_fields(msg)
        assert odometry_from_cdr(b'\x00\x00\x00\x00' + data[4:]) is None
    pose_end = len(data) - (36 + 6 + 36) * 8          # covariance, twist, covariance follow
    assert odometry_from_cdr(data[:pose_end]) == odometry_fields(msg)
    assert odometry_from_cdr(data[:pose_end - 1]) is None
    assert odometry_from_cdr(data[:10]) is None


def test_read_raw_falls_back_to_rclpy_and_reports_what_it_cannot_read() -> None:
    """
    read_raw: the fast decoder first; rclpy's deserializer where it gives up; errors reported.

    A decoder that declines (None) hands the bytes to ``deserialize_message``, which reads
    the same odometry; bytes that rclpy cannot read either reach ``unreadable`` and give
    None, as a typed subscription would have dropped them.
    """
    from rclpy.serialization import serialize_message
    from skidsync_ros.nodes.wire import odometry_fields, odometry_from_cdr, read_raw
    msg = Odometry()
    msg.header.frame_id, msg.child_frame_id = 'r/odom', 'r/base_link'
    msg.pose.pose.position.x, msg.pose.pose.orientation.w = 1.5, 1.0
    data = serialize_message(msg)
    errors: list[Exception] = []
    assert read_raw(data, odometry_from_cdr, Odometry, odometry_fields,
                    errors.append) == odometry_fields(msg)
    declined = read_raw(data, lambda _: None, Odometry, odometry_fields, errors.append)
    assert declined == odometry_fields(msg) and not errors
    assert read_raw(data[:20], lambda _: None, Odometry, odometry_fields,
                    errors.append) is None
    assert len(errors) == 1


@pytest.mark.parametrize('text', ['', 'a', 'ab', 'abc', 'abcd', 'é', 'tracking, tube level'])
def test_published_bytes_read_back_as_the_messages(text: str) -> None:
    """Every serialized message of the tracker decodes (rclpy) to the typed API's message."""
    from diagnostic_msgs.msg import KeyValue
    from geometry_msgs.msg import Vector3
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import MultiArrayDimension
    from skidsync_ros.nodes.wire import (diagnostic_status_to_cdr, float64_to_cdr,
                                         twist_to_cdr, Vector3StampedWire, wheel_speeds_to_cdr)
    assert deserialize_message(twist_to_cdr(0.3, -0.2), Twist) == Twist(
        linear=Vector3(x=0.3), angular=Vector3(z=-0.2))
    assert deserialize_message(float64_to_cdr(1.25), Float64) == Float64(data=1.25)
    wheels = Float64MultiArray(data=[2.5, -1.5])
    wheels.layout.dim = [MultiArrayDimension(label='rho_r,rho_l', size=2, stride=2)]
    assert deserialize_message(wheel_speeds_to_cdr(2.5, -1.5), Float64MultiArray) == wheels
    vector = Vector3Stamped(vector=Vector3(x=0.1, y=-0.2, z=0.3))
    vector.header.stamp.sec, vector.header.stamp.nanosec = 12, 345
    vector.header.frame_id = f'{text}/segment'
    data = Vector3StampedWire(f'{text}/segment').encode(12, 345, 0.1, -0.2, 0.3)
    assert deserialize_message(data, Vector3Stamped) == vector
    assert len(data) == len(serialize_message(vector))
    for values in ([], [('state', text)], [(text, 'x'), ('born', text), (text, text)]):
        status = DiagnosticStatus(level=DiagnosticStatus.ERROR, name=text, message=text + 'm',
                                  hardware_id='robot1',
                                  values=[KeyValue(key=k, value=v) for k, v in values])
        data = diagnostic_status_to_cdr(DiagnosticStatus.ERROR, text, text + 'm', 'robot1',
                                        values)
        assert deserialize_message(data, DiagnosticStatus) == status
        assert len(data) == len(serialize_message(status))


def test_controller_level_schedule_is_the_delays_files() -> None:
    """TrackingController.level_at gives DelaysData.level_at's level, at and between rows."""
    delays = make_delays({'robot1': [[0.0, 0.0], [4.0, 0.0]]})
    table = np.array([[0.0, 1.6], [0.5, 1.3], [1.25, 1.0], [7.0, 1.2]])
    delays.tube_levels['robot1'] = table
    controller = TrackingController(delays, 'robot1', 0.1)
    taus = [-1.0, -1e-12, 0.0, 0.25, 0.5 - 1e-12, 0.5, 0.5 + 1e-12, 1.25, 3.0, 7.0, 99.0]
    for tau in taus:
        assert controller.level_at(tau) == delays.level_at('robot1', tau)
    assert [controller.level_at(tau) for tau in (0.5, 1.25, 7.0)] == [1.3, 1.0, 1.2]
    assert math.isnan(controller.level_at(math.nan)) == math.isnan(
        delays.level_at('robot1', math.nan))
