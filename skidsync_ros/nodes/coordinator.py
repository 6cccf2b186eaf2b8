"""
The coordinator node: online departure scheduling (paper Sect. III.B, eqs. 37-41).

ROS glue only: it loads the delays file from its parameters, declares and validates its own
parameters, converts messages and wires services, topics and a timer. Scheduling, expiry
and persistence live in :mod:`skidsync_ros.core.scheduler` and
:mod:`skidsync_ros.core.grants`.

Interface (docs/coordinator.md):

* services ``/<robot>/request_start`` (std_srvs/Trigger), one per robot of the delays file;
* ``/<robot>/plan`` (nav_msgs/Path, reliable, TRANSIENT_LOCAL, depth 1): header.stamp is
  the granted start, pose k is stamped ``start + t_k``, frame ``map``, oriented along its
  segment (the last pose along the last segment);
* ``/schedule`` (diagnostic_msgs/DiagnosticArray, TRANSIENT_LOCAL): one status per robot,
  republished on every grant and by a 1 Hz timer on the node clock;
* parameters ``windows_mode`` (``exact`` | ``hull``, changeable at run time) and
  ``state_file`` (read-only; empty = no persistence).

Departure from the printed paper: windows bound ``start_j - start_i`` as in eq. 36, not
``Delta_{N,i}`` as printed in (39)/(41) (paper-notes 4); see the scheduler module.
"""

from __future__ import annotations

import math
import re
import threading
from typing import Any, Optional

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
from rcl_interfaces.msg import ParameterDescriptor, ParameterType, SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.time import Time
from std_msgs.msg import String
from std_srvs.srv import Trigger

from skidsync_ros.core.delays import DelaysData, parse_delays
from skidsync_ros.core.errors import InputError
from skidsync_ros.core.grants import (
    format_failure_message, format_grant_message, Grant, GrantBook, StateWriteError)
from skidsync_ros.core.scheduler import MODES, NoFeasibleStartError, SchedulerError
from skidsync_ros.core.trajectory import TimedTrajectory
from skidsync_ros.nodes.runtime import run_node

NODE_NAME = 'coordinator'
OWN_PARAMETERS = ('windows_mode', 'state_file')
#: Parameters rclpy declares on every node; they are not part of the delays file.
ROS_PARAMETERS = ('use_sim_time', 'start_type_description_service')
ROBOT_NAME = re.compile(r'^[A-Za-z][A-Za-z0-9_]*$')
SCHEDULE_PERIOD = 1.0

LATCHED = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def stamp(seconds: float) -> Any:
    """Convert seconds to builtin_interfaces/Time (rounded to the nanosecond)."""
    return Time(nanoseconds=int(round(seconds * 1e9))).to_msg()


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """Return (x, y, z, w) of a rotation by ``yaw`` about z (REP 103, CCW)."""
    return 0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)


def plan_message(trajectory: TimedTrajectory, start_time: float) -> Path:
    """Build the granted plan: waypoint k stamped ``start + t_k``, segment heading."""
    path = Path()
    path.header.frame_id = 'map'
    path.header.stamp = stamp(start_time)
    count = len(trajectory.waypoints)
    for k in range(count):
        pose = PoseStamped()
        pose.header.frame_id = 'map'
        pose.header.stamp = stamp(start_time + float(trajectory.times[k]))
        pose.pose.position.x = float(trajectory.waypoints[k][0])
        pose.pose.position.y = float(trajectory.waypoints[k][1])
        yaw = float(trajectory.headings[min(k, count - 2)])
        q = yaw_quaternion(yaw)
        pose.pose.orientation.x, pose.pose.orientation.y = q[0], q[1]
        pose.pose.orientation.z, pose.pose.orientation.w = q[2], q[3]
        path.poses.append(pose)
    return path


class Coordinator(Node):
    """
    Grants departures so that every pair of robots stays outside its windows.

    Keyword arguments are passed to :class:`rclpy.node.Node` (tests inject ``context``,
    ``cli_args``, ``parameter_overrides``...). The delays file arrives as parameters
    (``--params-file``) and is parsed by :func:`skidsync_ros.core.delays.parse_delays`.

    Raises
    ------
    InputError
        bad delays parameters, bad ``windows_mode``/``state_file``, or a
            state file that is corrupt or belongs to another scenario.

    """

    def __init__(self, **kwargs: Any) -> None:
        """Declare parameters, load the delays file and the state file, wire ROS."""
        kwargs.setdefault('automatically_declare_parameters_from_overrides', True)
        super().__init__(NODE_NAME, **kwargs)
        try:
            self._configure()
        except BaseException:
            self.destroy_node()
            raise

    def _configure(self) -> None:
        mode = self._declare_string(
            'windows_mode', 'exact',
            'Forbidden windows used for new grants: exact (union of intervals) or hull '
            '(the paper\'s [lower, upper] of eq. 36).', "'exact' or 'hull'", read_only=False)
        state_file = self._declare_string(
            'state_file', '',
            'JSON file in which every grant is stored durably before it is answered; '
            'reloaded on restart. Empty: no persistence.', 'a writable path or empty',
            read_only=True)
        if mode not in MODES:
            raise InputError(f"expected 'exact' or 'hull', got {mode!r}", key='windows_mode')
        self.data = self._load_delays()
        self.book = GrantBook.from_delays(self.data, mode, state_file or None)

        self._services_group = MutuallyExclusiveCallbackGroup()
        self._plans = {robot: self.create_publisher(Path, f'/{robot}/plan', LATCHED)
                       for robot in self.data.robots}
        self._schedule = self.create_publisher(DiagnosticArray, '/schedule', LATCHED)
        self._services = [
            self.create_service(Trigger, f'/{robot}/request_start',
                                self._request_callback(robot),
                                callback_group=self._services_group)
            for robot in self.data.robots]
        # The monitor's departure hold (docs/safety.md): held robots get no new grant.
        self.held: set[str] = set()
        self._hold_sub = self.create_subscription(String, '/departure_hold', self._on_hold,
                                                  LATCHED)
        self._timer = self.create_timer(SCHEDULE_PERIOD, self.publish_schedule)
        # New grants are published right after the service callback has returned, so the
        # answer (already durable) is not held back by message construction.
        self._pending: list[Grant] = []
        self._pending_lock = threading.Lock()
        self._publish_guard = self.create_guard_condition(
            self._publish_pending, callback_group=self._services_group)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

        grants = self.book.grants()
        for grant in grants.values():
            self.publish_plan(grant)
        self.publish_schedule()
        where = f', state file {state_file}' if state_file else ', no state file'
        self.get_logger().info(
            f'coordinating {len(self.data.robots)} robots {self.data.robots} in '
            f'{mode} mode{where}; reloaded {len(grants)} grants')

    # --- parameters ---------------------------------------------------------------------

    def _declare_string(self, name: str, default: str, description: str,
                        constraints: str, read_only: bool) -> str:
        """Declare a typed, described string parameter, keeping an override's value."""
        if self.has_parameter(name):      # declared from the overrides without a descriptor
            self.undeclare_parameter(name)
        descriptor = ParameterDescriptor(name=name, type=ParameterType.PARAMETER_STRING,
                                         description=description,
                                         additional_constraints=constraints,
                                         read_only=read_only)
        try:
            value = self.declare_parameter(name, default, descriptor).value
        except InvalidParameterTypeException as error:
            raise InputError(f'expected a string ({constraints}): {error}', key=name) from None
        return str(value)

    def _load_delays(self) -> DelaysData:
        skip = set(OWN_PARAMETERS) | set(ROS_PARAMETERS)
        values = {name: parameter.value
                  for name, parameter in self.get_parameters_by_prefix('').items()
                  if name not in skip}
        if not values:
            raise InputError('no delays parameters: start with --ros-args --params-file '
                             'DELAYS.yaml', file='<delays parameters>')
        data = parse_delays(values, file='<delays parameters>')
        for robot in data.robots:
            if not ROBOT_NAME.match(robot):
                raise InputError('robot names must be valid ROS name tokens '
                                 '([A-Za-z][A-Za-z0-9_]*)', file='<delays parameters>',
                                 key='robots', robot=robot)
        return data

    def _validate_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """Reject bad values at run time; the delays file is fixed at start-up."""
        for parameter in parameters:
            if parameter.name == 'windows_mode':
                if parameter.type_ != Parameter.Type.STRING or parameter.value not in MODES:
                    return SetParametersResult(
                        successful=False,
                        reason=f"windows_mode must be 'exact' or 'hull', got "
                               f'{parameter.value!r}')
            elif parameter.name not in ROS_PARAMETERS and parameter.name != 'state_file':
                return SetParametersResult(
                    successful=False,
                    reason=f'{parameter.name} belongs to the delays file, which is fixed at '
                           'start-up; restart the coordinator with another file')
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: list[Parameter]) -> None:
        for parameter in parameters:
            if parameter.name == 'windows_mode' and parameter.value != self.book.mode:
                self.book.mode = parameter.value
                self.get_logger().info(f'windows_mode is now {parameter.value} '
                                       '(for new grants)')

    # --- requests -----------------------------------------------------------------------

    def now(self) -> float:
        """Return the node clock (ROS time; sim time with use_sim_time) in seconds."""
        return self.get_clock().now().nanoseconds * 1e-9

    def _request_callback(self, robot: str) -> Any:
        def callback(request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
            return self.handle_request(robot, response)
        return callback

    def _on_hold(self, msg: String) -> None:
        held = {name.strip() for name in msg.data.split(',') if name.strip()}
        if held != self.held:
            self.get_logger().warning(f'departure hold: {", ".join(sorted(held)) or "none"}')
        self.held = held

    def handle_request(self, robot: str, response: Trigger.Response) -> Trigger.Response:
        """
        Answer one ``/<robot>/request_start`` call (success=False with a reason on error).

        A robot on the monitor's ``/departure_hold`` gets no new grant (``error=
        departure_held``); asking again for a grant that stands still returns it.
        """
        now = self.now()
        standing = self.book.grant_of(robot)
        if robot in self.held and (standing is None or not self.book.counts(standing, now)):
            response.success = False
            response.message = format_failure_message(
                'departure_held', f'{robot} is on the departure hold of the safety monitor; '
                'request again when it is lifted')
            self.get_logger().warning(f'{robot}: request refused: departure hold')
            return response
        try:
            outcome = self.book.request(robot, now)
        except NoFeasibleStartError as error:
            response.success = False
            response.message = format_failure_message('no_feasible_start', str(error))
            self.get_logger().error(str(error))
            return response
        except StateWriteError as error:
            response.success = False
            response.message = format_failure_message(
                'state_write_failed', f'{error}; no grant was given')
            self.get_logger().error(f'{robot}: {error}; no grant was given')
            return response
        except (SchedulerError, InputError) as error:
            response.success = False
            response.message = format_failure_message('internal', str(error))
            self.get_logger().error(f'{robot}: internal scheduler error: {error}')
            return response
        grant = outcome.grant
        response.success = True
        response.message = format_grant_message(grant, outcome.new)
        if outcome.new:
            self.get_logger().info(self.describe(grant))
            with self._pending_lock:
                self._pending.append(grant)
            self._publish_guard.trigger()
        else:
            self.get_logger().info(f'{robot} asked again: grant #{grant.sequence} unchanged '
                                   f'(start {grant.start_time:.3f} s)')
        return response

    @staticmethod
    def describe(grant: Grant) -> str:
        """Return the log line of a grant, naming its binding constraint."""
        why = (grant.binding.describe(grant.robot) if grant.binding is not None
               else f'{grant.robot} departs at its request time: no window binds')
        return (f'grant #{grant.sequence} [{grant.mode}] {grant.robot}: request '
                f'{grant.request_time:.3f} s, start {grant.start_time:.3f} s, delay '
                f'{grant.delay:.3f} s; {why}')

    # --- publishing ---------------------------------------------------------------------

    def _publish_pending(self) -> None:
        with self._pending_lock:
            grants, self._pending = self._pending, []
        for grant in grants:
            self.publish_plan(grant)
        if grants:
            self.publish_schedule()

    def publish_plan(self, grant: Grant) -> None:
        """Latch the robot's timed plan for its grant."""
        self._plans[grant.robot].publish(
            plan_message(self.data.trajectories[grant.robot], grant.start_time))

    def schedule_message(self, now: Optional[float] = None) -> DiagnosticArray:
        """Build the /schedule array: one DiagnosticStatus per robot at ``now``."""
        now = self.now() if now is None else now
        grants = self.book.grants()
        array = DiagnosticArray()
        array.header.stamp = stamp(max(now, 0.0))
        for robot in self.data.robots:
            grant = grants.get(robot)
            state = self.book.phase(grant, now)
            status = DiagnosticStatus(level=DiagnosticStatus.OK, name=robot,
                                      hardware_id=robot, message=state)
            pairs = [('state', state),
                     ('request_time', f'{grant.request_time:.9f}' if grant else ''),
                     ('start_time', f'{grant.start_time:.9f}' if grant else ''),
                     ('delay', f'{grant.delay:.9f}' if grant else ''),
                     ('binding', (grant.binding.robot if grant.binding else 'none')
                      if grant else ''),
                     ('sequence', str(grant.sequence) if grant else ''),
                     ('mode', grant.mode if grant else ''),
                     ('counting', ('true' if self.book.counts(grant, now) else 'false')
                      if grant else 'false')]
            status.values = [KeyValue(key=k, value=v) for k, v in pairs]
            array.status.append(status)
        return array

    def publish_schedule(self) -> None:
        """Publish /schedule (on every grant and from the 1 Hz timer)."""
        self._schedule.publish(self.schedule_message())


def main(args: Optional[list[str]] = None) -> None:
    """Run the coordinator; bad parameters or files: one error line, exit status 2."""
    # The SingleThreadedExecutor: the node publishes new grants from a guard condition.
    run_node(NODE_NAME, Coordinator, args, executor='single')


if __name__ == '__main__':
    main()
