"""
Tracker node: one per robot, runs the control law of :mod:`skidsync_ros.core.control`.

Node ``tracker`` in the robot's namespace ``/<robot>``. It loads the delays file as a
parameter file (``--ros-args --params-file DELAYS.yaml``) and follows the plan the
coordinator grants.

Parameters (besides the delays file's):

- ``robot_name`` (string): the robot's name in the delays file. Default: the last
  component of the node's namespace (``/robot1`` gives ``robot1``).
- ``odom_timeout`` (s, > 0, default 1.0): without odometry for that long on the node clock,
  the tracker publishes zero commands and reports ``stale_odom``.
- ``departure_tolerance`` (s, >= 0): the first control step at or after the granted start
  may be at most this late; otherwise the robot does not depart and asks for a new start
  (``missed_departure``). The delays file sets it (key ``departure_tolerance``): the
  offline phase derives it from the slack of the windows (>= Ts) and widens every window
  by it. Setting it above the file's value voids the guarantee; lower is safe.
- ``cmd_vel_stamped`` (bool, default false): publish ``geometry_msgs/TwistStamped``
  instead of ``geometry_msgs/Twist``.

``odom_timeout`` and ``departure_tolerance`` can be changed at run time (range-checked by
an on-set-parameters callback); ``robot_name``, ``cmd_vel_stamped`` and the delays-file
parameters are read-only after start-up.

Topics (relative names, so they live under ``/<robot>``):

- subscribes ``odom`` (nav_msgs/Odometry; reliable) and ``plan`` (nav_msgs/Path,
  TRANSIENT_LOCAL; ``header.stamp`` = granted start, pose stamps = scheduled times; an
  empty path cancels the plan);
- publishes exactly one ``cmd_vel`` per odometry message (the lockstep answer, computed
  from the odometry stamp, not from the node clock, so runs are deterministic), plus
  ``tracking_error`` (Vector3Stamped, frame ``<robot>/segment``), ``tube_level`` (Float64),
  ``wheel_speeds`` (Float64MultiArray ``[rho_r, rho_l]``, eq. 3) and ``tracker_status``
  (DiagnosticStatus, name = robot; values state, tube_level, progress_lag, segment, tau,
  plan_start). ``tracker_status`` is also published at once when the plan changes (state
  ``waiting``, ``plan_start`` = the granted start it now holds, s with 9 decimals, or
  empty without a plan): a lockstep driver that makes a request at sim time t_k waits for
  it before acknowledging t_k, so that the tracker follows the grant from t_k+1 on;
- calls ``request_start`` (std_srvs/Trigger) once per missed departure, asynchronously.

The odometry pose is taken as a pose in ``map``: in the simulator every robot's odom frame
coincides with ``map`` (design.md, conventions).
"""

from __future__ import annotations

import math
from typing import Any, Optional

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import Twist, TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry, Path
import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from rclpy.time import Time
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension
from std_srvs.srv import Trigger

from skidsync_ros.core.control import (
    ControlOutput, MISSED_DEPARTURE, STALE_ODOM, TrackingController, trajectory_from_stamps,
    WAITING, yaw_from_quaternion)
from skidsync_ros.core.errors import InputError
from skidsync_ros.nodes.runtime import declare_with_delays, run_node

NODE_NAME = 'tracker'
DEFAULTS: dict[str, Any] = {
    'robot_name': '',
    'odom_timeout': 1.0,
    'departure_tolerance': 1.0,
    'cmd_vel_stamped': False,
}
RUNTIME_PARAMETERS = ('odom_timeout', 'departure_tolerance')


def stamp_nanoseconds(stamp: Any) -> int:
    """Nanoseconds of a builtin_interfaces/Time, exactly (integer arithmetic)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def positive_seconds(name: str, value: Any, allow_zero: bool) -> float:
    """
    Validate a duration parameter: a finite number, > 0 (or >= 0 with allow_zero).

    Raises
    ------
    InputError
        naming the parameter and the expected range.

    """
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f'expected a number of seconds, got {value!r}', key=name)
    value = float(value)
    bound_ok = value >= 0.0 if allow_zero else value > 0.0
    if not (math.isfinite(value) and bound_ok):
        relation = '>= 0' if allow_zero else '> 0'
        raise InputError(f'expected a finite number of seconds {relation}, got {value}',
                         key=name)
    return value


class TrackerNode(Node):
    """The per-robot tracker: odometry in, exactly one command out (lockstep answer)."""

    def __init__(self, **kwargs: Any) -> None:
        """
        Declare and validate the parameters, build the controller, wire the topics.

        Raises
        ------
        InputError
            a bad delays file or parameter (the message names it).

        """
        kwargs.setdefault('automatically_declare_parameters_from_overrides', True)
        super().__init__(NODE_NAME, **kwargs)
        values, self._data = declare_with_delays(self, DEFAULTS)
        self._read_only = set(values) - set(RUNTIME_PARAMETERS) - {'use_sim_time'}
        robot = values['robot_name']
        if not isinstance(robot, str):
            raise InputError(f'expected a string, got {robot!r}', key='robot_name')
        if not robot:
            robot = self.get_namespace().rstrip('/').split('/')[-1]
        if not robot:
            raise InputError('no robot name: set robot_name or run in the namespace /<robot>',
                             key='robot_name')
        self._robot = robot
        self._odom_timeout = positive_seconds('odom_timeout', values['odom_timeout'], False)
        tolerance = positive_seconds('departure_tolerance', values['departure_tolerance'],
                                     True)
        stamped = values['cmd_vel_stamped']
        if not isinstance(stamped, bool):
            raise InputError(f'expected true or false, got {stamped!r}', key='cmd_vel_stamped')
        self._stamped = stamped
        self._controller = TrackingController(self._data, robot, tolerance)

        self._plan_key: Optional[tuple[int, tuple[tuple[float, float, int], ...]]] = None
        self._odom_fresh = False
        self._last_seen: Optional[Time] = None
        self._stale = False
        self._over_level = False
        self._request_wanted = False
        self._request_sent = False
        self._request_future: Optional[Future] = None
        self._last_state = ''

        latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                             reliability=ReliabilityPolicy.RELIABLE)
        self._cmd_pub = self.create_publisher(TwistStamped if stamped else Twist,
                                              'cmd_vel', 10)
        self._error_pub = self.create_publisher(Vector3Stamped, 'tracking_error', 10)
        self._level_pub = self.create_publisher(Float64, 'tube_level', 10)
        self._wheel_pub = self.create_publisher(Float64MultiArray, 'wheel_speeds', 10)
        self._status_pub = self.create_publisher(DiagnosticStatus, 'tracker_status', 10)
        self._client = self.create_client(Trigger, 'request_start')
        self.create_subscription(Path, 'plan', self._on_plan, latched)
        self.create_subscription(Odometry, 'odom', self._on_odom, 10)
        self._watchdog = self.create_timer(self._odom_timeout / 4.0, self._on_watchdog)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)
        self.get_logger().info(
            f'tracking for {robot}: odom_timeout {self._odom_timeout} s, departure_tolerance '
            f'{tolerance} s, {"TwistStamped" if stamped else "Twist"} commands')

    # ------------------------------------------------------------------ parameters

    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """Refuse out-of-range run-time values and changes of read-only parameters."""
        for parameter in parameters:
            try:
                if parameter.name == 'odom_timeout':
                    positive_seconds(parameter.name, parameter.value, False)
                elif parameter.name == 'departure_tolerance':
                    positive_seconds(parameter.name, parameter.value, True)
                elif parameter.name in self._read_only:
                    raise InputError('read-only after start-up', key=parameter.name)
            except InputError as error:
                return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _after_set_parameters(self, parameters: list[Parameter]) -> None:
        for parameter in parameters:
            if parameter.name == 'odom_timeout':
                self._odom_timeout = float(parameter.value)
                self._watchdog.cancel()
                self.destroy_timer(self._watchdog)
                self._watchdog = self.create_timer(self._odom_timeout / 4.0, self._on_watchdog)
            elif parameter.name == 'departure_tolerance':
                self._controller.departure_tolerance = float(parameter.value)

    # ------------------------------------------------------------------ plan

    def _on_plan(self, msg: Path) -> None:
        if not msg.poses:
            if self._controller.trajectory is not None:
                self.get_logger().info('empty plan: plan cancelled, holding still')
            self._controller.clear_reference()
            self._plan_key = None
            self._reset_request()
            self._publish_status(WAITING, None)
            return
        start_ns = stamp_nanoseconds(msg.header.stamp)
        positions = [(p.pose.position.x, p.pose.position.y) for p in msg.poses]
        offsets = [stamp_nanoseconds(p.header.stamp) - start_ns for p in msg.poses]
        key = (start_ns, tuple((x, y, dt) for (x, y), dt in zip(positions, offsets)))
        if key == self._plan_key:
            return
        try:
            trajectory = trajectory_from_stamps(positions, [dt * 1e-9 for dt in offsets],
                                                self._data.nominal_speed)
        except InputError as error:
            self.get_logger().error(f'plan refused: {error}')
            return
        planned = self._data.trajectories[self._robot]
        if (planned.waypoints.shape != trajectory.waypoints.shape
                or not np.allclose(planned.waypoints, trajectory.waypoints, atol=1e-6)):
            self.get_logger().warning('plan differs from the delays-file trajectory of '
                                      f'{self._robot}: the forbidden windows do not cover it')
        self._controller.set_reference(trajectory, start_ns * 1e-9)
        self._plan_key = key
        self._reset_request()
        self.get_logger().info(f'plan received: start {start_ns * 1e-9:.3f} s, '
                               f'{trajectory.segment_count} segments, '
                               f'{trajectory.duration:.3f} s')
        self._publish_status(WAITING, None)

    # ------------------------------------------------------------------ odometry

    def _on_odom(self, msg: Odometry) -> None:
        self._odom_fresh = True
        if self._stale:
            self._stale = False
            self.get_logger().info('odometry resumed')
        t = stamp_nanoseconds(msg.header.stamp) * 1e-9
        pose = msg.pose.pose
        try:
            yaw = yaw_from_quaternion(pose.orientation.x, pose.orientation.y,
                                      pose.orientation.z, pose.orientation.w)
            output = self._controller.step(t, (pose.position.x, pose.position.y, yaw))
        except InputError as error:
            self.get_logger().error(f'bad odometry, holding still: {error}',
                                    throttle_duration_sec=5.0)
            self._publish_zero(msg.header.stamp)
            return
        self._publish_command(output.v, output.w, msg.header.stamp)
        if output.has_reference:
            vector = Vector3Stamped()
            vector.header.stamp = msg.header.stamp
            vector.header.frame_id = f'{self._robot}/segment'
            vector.vector.x, vector.vector.y, vector.vector.z = output.error
            self._error_pub.publish(vector)
            self._level_pub.publish(Float64(data=output.tube_level))
        wheels = Float64MultiArray(data=list(output.motor_speeds))
        wheels.layout.dim = [MultiArrayDimension(label='rho_r,rho_l', size=2, stride=2)]
        self._wheel_pub.publish(wheels)
        self._publish_status(output.state, output)
        if output.tube_level > 1.0 and not self._over_level:
            self.get_logger().warning(f'tube level {output.tube_level:.3f} > 1: outside the '
                                      f'guaranteed tube at tau = {output.tau:.2f} s')
        self._over_level = output.tube_level > 1.0
        if output.state == MISSED_DEPARTURE:
            if not self._request_wanted:
                self.get_logger().warning(
                    f'missed departure: first step {output.tau:.3f} s after the granted start '
                    f'(tolerance {self._controller.departure_tolerance} s); requesting a new '
                    'start')
            self._request_start()

    def _publish_command(self, v: float, w: float, stamp: Any) -> None:
        twist = Twist()
        twist.linear.x = float(v)
        twist.angular.z = float(w)
        if self._stamped:
            message = TwistStamped()
            message.header.stamp = stamp
            message.header.frame_id = f'{self._robot}/base_link'
            message.twist = twist
            self._cmd_pub.publish(message)
        else:
            self._cmd_pub.publish(twist)

    def _publish_zero(self, stamp: Any) -> None:
        self._publish_command(0.0, 0.0, stamp)

    def _publish_status(self, state: str, output: Optional[ControlOutput]) -> None:
        status = DiagnosticStatus()
        status.name = self._robot
        status.hardware_id = self._robot
        level = math.nan if output is None else output.tube_level
        lag = math.nan if output is None else output.progress_lag
        warn = state in (STALE_ODOM, MISSED_DEPARTURE) or level > 1.0
        status.level = DiagnosticStatus.WARN if warn else DiagnosticStatus.OK
        status.message = state if not level > 1.0 else f'{state}, tube level above 1'
        status.values = [
            KeyValue(key='state', value=state),
            KeyValue(key='tube_level', value=f'{level:.6g}'),
            KeyValue(key='progress_lag', value=f'{lag:.6g}'),
            KeyValue(key='segment', value=str(-1 if output is None else output.segment)),
            KeyValue(key='tau', value=f'{math.nan if output is None else output.tau:.6g}'),
            KeyValue(key='plan_start', value=self._plan_start()),
        ]
        self._status_pub.publish(status)
        self._last_state = state

    def _plan_start(self) -> str:
        """Return the granted start of the plan held (s, 9 decimals); empty without one."""
        if self._plan_key is None:
            return ''
        seconds, nanoseconds = divmod(self._plan_key[0], 1_000_000_000)
        return f'{seconds}.{nanoseconds:09d}'

    # ------------------------------------------------------------------ watchdog

    def _on_watchdog(self) -> None:
        """
        Detect stale odometry on the node clock (sim time included).

        The odometry callback only raises a flag; the watchdog stamps the flag with the
        node clock at its own tick. Staleness is therefore measured between watchdog ticks
        and never compares an odometry receipt with a clock value that was read before the
        node saw the latest ``/clock`` (a race at start-up under sim time). Detection comes
        within ``odom_timeout`` plus one watchdog period (``odom_timeout / 4``).
        """
        now = self.get_clock().now()
        if self._odom_fresh or self._last_seen is None or now < self._last_seen:
            self._odom_fresh = False                  # fresh odometry, first tick, or
            self._last_seen = now                     # the clock jumped back (sim reset)
        elif (now - self._last_seen).nanoseconds * 1e-9 > self._odom_timeout:
            if not self._stale:
                self._stale = True
                self.get_logger().warning(f'no odometry for {self._odom_timeout} s: '
                                          'holding still')
            self._publish_zero(now.to_msg())
            self._publish_status(STALE_ODOM, None)
        if self._request_wanted and not self._request_sent:
            self._request_start()

    # ------------------------------------------------------------------ request_start

    def _reset_request(self) -> None:
        self._request_wanted = False
        self._request_sent = False
        self._request_future = None

    def _request_start(self) -> None:
        self._request_wanted = True
        if self._request_sent:
            return
        if not self._client.service_is_ready():
            self.get_logger().warning('request_start service not available yet; will retry',
                                      throttle_duration_sec=5.0)
            return
        self._request_sent = True
        self._request_future = self._client.call_async(Trigger.Request())
        self._request_future.add_done_callback(self._on_request_done)

    def _on_request_done(self, future: Future) -> None:
        if future is not self._request_future:
            return
        try:
            response = future.result()
        except Exception as error:   # a failed call is logged, never raised into spin
            self.get_logger().error(f'request_start failed: {error}')
            return
        if response is None or not response.success:
            message = '' if response is None else response.message
            self.get_logger().error(f'request_start refused: {message}')
        else:
            self.get_logger().info(f'request_start granted: {response.message}')


def main(args: list[str] | None = None) -> None:
    """
    Run the tracker; bad parameters log one error line and exit with status 2.

    The node spins on rclpy's EventsExecutor where this rclpy has it (about half the CPU
    time per lockstep step), else on the SingleThreadedExecutor
    (:func:`skidsync_ros.nodes.runtime.make_executor`).
    """
    run_node(NODE_NAME, TrackerNode, args, executor='auto')


if __name__ == '__main__':
    main()
