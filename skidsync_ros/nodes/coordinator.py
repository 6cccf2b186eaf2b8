"""
The coordinator node: online departure scheduling (paper Sect. III.B, eqs. 37-41).

ROS glue only: it loads the delays file from its parameters, declares and validates its own
parameters, converts messages and wires services, topics and a timer. Scheduling, expiry
and persistence live in :mod:`skidsync_ros.core.online.scheduler` and
:mod:`skidsync_ros.core.online.grants`.

Interface (docs/coordinator.md; names relative to the node's namespace, so the root
namespace gives the absolute names below and a fleet namespace ``/fleet`` gives
``/fleet/<robot>/plan``...):

* services ``/<robot>/request_start`` (std_srvs/Trigger), one per robot of the delays file;
* ``/<robot>/plan`` (nav_msgs/Path, reliable, TRANSIENT_LOCAL, depth 1): header.stamp is
  the granted start, pose k is stamped ``start + t_k``, frame ``map``, oriented along its
  segment (the last pose along the last segment);
* ``/schedule`` (diagnostic_msgs/DiagnosticArray, TRANSIENT_LOCAL): one status per robot,
  republished on every grant and by a 1 Hz timer on the node clock; its value ``clock``
  (``sim_time`` or ``wall_time``, from ``use_sim_time``) lets each tracker check that it
  runs on the coordinator's clock;
* ``/diagnostics`` (diagnostic_msgs/DiagnosticArray, absolute; once per second of the
  steady clock, :mod:`skidsync_ros.nodes.diagnostics`): ``<node>: grants`` (standing and
  new grants, pending requests, queue depth, busy answers, ``/clock`` messages dropped by
  the guard) and ``<node>: state file`` (path, whether the last write succeeded, the last
  error); levels by :mod:`skidsync_ros.core.online.health`;
* parameters ``windows_mode`` (``exact`` | ``hull``, changeable at run time),
  ``state_file`` (read-only; empty = no persistence) and ``delays_file`` (read-only; a
  path, or empty to take the ``--params-file`` of the command line);
* subscribes ``/<robot>/tracker_status`` (departure acknowledgement, second trackers) and
  ``/departure_hold``;
* services ``/<robot>/release`` (std_srvs/Trigger): drops the robot's grant if the robot
  has not departed or has arrived (:meth:`GrantBook.release`) and cancels its plan (an
  empty ``/<robot>/plan``).

Route mode (``mode:=route``, docs/route-mode.md): started with the robot type only
(``scenario_file``, and ``tube_file``, a delays file whose tube and departure tolerance are
used; its windows and routes are not), for the robots of the ``robots`` parameter. It
subscribes ``/<robot>/route`` (nav_msgs/Path, map frame, reliable, TRANSIENT_LOCAL) and
certifies the latest route on a request that needs a new grant
(:class:`skidsync_ros.core.online.grants.RouteCertifier`); the answer adds the certified
route's ``route_digest`` and ``route_poses``. Everything else is the offline mode's.

The protocol rules (docs/coordinator.md, "Protocol rules") are
:class:`skidsync_ros.core.online.grants.GrantBook`'s: a grant is never replaced while its robot
may be moving, a robot with two trackers is refused, a backward clock is refused, a held
robot gets no new grant on any path. Requests are taken from DDS at once into a bounded
queue and answered in order, or refused with ``error=busy`` (queue full, or not reached
within :data:`ANSWER_DEADLINE`).

Departure from the printed paper: windows bound ``start_j - start_i`` as in eq. 36, not
``Delta_{N,i}`` as printed in (39)/(41) (paper-notes 4); see the scheduler module.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
import difflib
import re
import sys
import threading
import time
from typing import Any, Optional

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from std_msgs.msg import String
from std_srvs.srv import Trigger

from skidsync_ros.core.io.delays import check_delays_size, DelaysData
from skidsync_ros.core.io.scenario import load_scenario
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.online.grants import (check_route_frames, format_failure_message,
                                             format_grant_message, Grant, GrantBook,
                                             MAP_FRAME, NoRouteError, parse_tracker_status,
                                             RefusedRequest, RouteCertifier, StateWriteError)
from skidsync_ros.core.online.plans import load_robot_types
from skidsync_ros.core.online.routes import route_digest
from skidsync_ros.core.online.health import (GrantCounters, grants_health, Health,
                                             state_file_health)
from skidsync_ros.core.online.scheduler import MODES, NoFeasibleStartError, SchedulerError
from skidsync_ros.core.common.trajectory import TimedTrajectory
from skidsync_ros.nodes.diagnostics import DiagnosticsPublisher, node_clock
from skidsync_ros.nodes.params import declare_parameters, ParameterSpec
from skidsync_ros.nodes.rosconv import LATCHED, quaternion_from_yaw, stamp_from_seconds
from skidsync_ros.nodes.runtime import (
    clock_rejections, DELAYS_FILE, DELAYS_KEYS, delays_from_node, EXIT_BAD_INPUT, guard_clock,
    params_files, refuse_unknown_parameters, run_node)

NODE_NAME = 'coordinator'
OWN_PARAMETERS = ('mode', 'windows_mode', 'state_file', DELAYS_FILE)
#: The parameters of route mode (it takes no delays file).
ROUTE_PARAMETERS = ('mode', 'windows_mode', 'state_file', 'robots', 'tube_file',
                    'scenario_file')
#: The coordinator's modes: precomputed windows of a delays file, or routes at request time.
COORDINATOR_MODES = ('offline', 'route')
#: Parameters rclpy declares on every node; they are not part of the delays file.
ROS_PARAMETERS = ('use_sim_time', 'start_type_description_service')
ROBOT_NAME = re.compile(r'^[A-Za-z][A-Za-z0-9_]*$')
SCHEDULE_PERIOD = 1.0
#: Request/reply history of each ``request_start`` service (reliable, keep last).
SERVICE_DEPTH = 1024
#: Longest queue of requests taken from DDS and not yet answered; beyond it: ``busy``.
PENDING_MAX = 256
#: A request not reached within this time (steady clock, s) is answered ``busy``.
ANSWER_DEADLINE = 10.0
#: Requests answered per turn of the worker (the executor takes new ones in between).
WORKER_BATCH = 8

SERVICE_QOS = QoSProfile(depth=SERVICE_DEPTH, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
STATUS_QOS = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)

MODE_SPEC = ParameterSpec(
    'mode', 'offline',
    'offline: the routes and windows of a delays file; route: each robot\'s route is '
    'certified at its request against the grants that count (docs/route-mode.md).',
    "'offline' or 'route'", read_only=True)
ROUTE_SPECS = (
    ParameterSpec('tube_file', '',
                  'Route mode: a delays file of the robot type; its tube and departure '
                  'tolerance are used (not its routes or windows).',
                  'a path to a delays file of scenario_file', read_only=True),
    ParameterSpec('scenario_file', '',
                  'Route mode: the scenario of the robot type (geometry, speed, control loop, '
                  'limits, tube options); its robots are not used.',
                  'a path to a scenario file', read_only=True),
)

SPECS = (
    ParameterSpec('windows_mode', 'exact',
                  'Forbidden windows used for new grants: exact (union of intervals) or hull '
                  '(the paper\'s [lower, upper] of eq. 36).', "'exact' or 'hull'"),
    ParameterSpec('state_file', '',
                  'JSON file in which every grant is stored durably before it is answered; '
                  'reloaded on restart. Empty: no persistence.',
                  'a path in an existing writable directory (not a symbolic link), or empty',
                  read_only=True),
)


def plan_message(trajectory: TimedTrajectory, start_time: float) -> Path:
    """Build the granted plan: waypoint k stamped ``start + t_k``, segment heading."""
    path = Path()
    path.header.frame_id = 'map'
    path.header.stamp = stamp_from_seconds(start_time)
    count = len(trajectory.waypoints)
    for k in range(count):
        pose = PoseStamped()
        pose.header.frame_id = 'map'
        pose.header.stamp = stamp_from_seconds(start_time + float(trajectory.times[k]))
        pose.pose.position.x = float(trajectory.waypoints[k][0])
        pose.pose.position.y = float(trajectory.waypoints[k][1])
        pose.pose.orientation = quaternion_from_yaw(float(trajectory.headings[min(k, count - 2)]))
        path.poses.append(pose)
    return path


@dataclass
class _Pending:
    """
    A request taken from DDS and not answered yet.

    Taken by the executor (its coroutine awaits ``answered``), or drained by the worker
    (answered through ``service`` with the request ``header``).
    """

    robot: str
    response: Trigger.Response
    taken: float                  # steady clock, s
    answered: Optional[Future] = None
    service: Any = None
    header: Any = None

    def answer(self) -> None:
        """Send the response (once)."""
        if self.answered is not None:
            self.answered.set_result(self.response)
        else:
            self.service.send_response(self.response, self.header)


def refuse_unknown_route_parameters(node: Node) -> None:
    """
    Refuse an override that is no route-mode parameter, listing every known one.

    :func:`~skidsync_ros.nodes.runtime.refuse_unknown_parameters` leaves the delays-file
    keys out of its list of known names (offline mode knows dozens of them); route mode
    takes no delays key, but its ``robots`` has the name of one, so this check lists
    :data:`ROUTE_PARAMETERS` whole (``robots`` included) with rclpy's own parameters.

    Raises
    ------
    InputError
        one line naming the first unknown override and the nearest known name, or all.

    """
    known = sorted({*ROUTE_PARAMETERS, *ROS_PARAMETERS, *node._parameters})
    for name in node._parameter_overrides:
        if name in known:
            continue
        nearest = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
        hint = f'did you mean {nearest[0]!r}?' if nearest else f'known: {", ".join(known)}'
        raise InputError(f'unknown parameter {name!r} ({hint})')


def route_poses(msg: Path) -> list[tuple[float, float]]:
    """Return the (x, y) of every pose of a route message (frames are checked apart)."""
    return [(pose.pose.position.x, pose.pose.position.y) for pose in msg.poses]


class Coordinator(Node):
    """
    Grants departures so that every pair of robots stays outside its windows.

    Keyword arguments are passed to :class:`rclpy.node.Node` (tests inject ``context``,
    ``cli_args``, ``parameter_overrides``...). The delays file is read by
    :func:`skidsync_ros.nodes.runtime.delays_from_node` (the package's loader, repeated
    keys refused; what rcl parsed must agree with the file).

    Raises
    ------
    InputError
        bad delays file or parameters, an unknown parameter, a non-boolean
            ``use_sim_time``, or a state file that is corrupt, belongs to another
            scenario, violates the windows, is a symbolic link or lies in a missing or
            unwritable directory; in route mode also missing ``robots``, ``tube_file``
            or ``scenario_file``, a tube of another scenario, a delays-file key, or a
            state file of offline mode or whose routes do not rebuild.

    """

    def __init__(self, **kwargs: Any) -> None:
        """Declare parameters, load the delays file and the state file, wire ROS."""
        kwargs.setdefault('automatically_declare_parameters_from_overrides', False)
        self._cli_args = kwargs.get('cli_args')
        super().__init__(NODE_NAME, **kwargs)
        try:
            self._configure()
        except BaseException:
            self.destroy_node()
            raise

    def _configure(self) -> None:
        use_sim_time = self.get_parameter('use_sim_time')
        if use_sim_time.type_ != Parameter.Type.BOOL:
            raise InputError(f'expected true or false, got {use_sim_time.value!r}',
                             key='use_sim_time')
        coordinator_mode = declare_parameters(self, [MODE_SPEC])['mode']
        if coordinator_mode not in COORDINATOR_MODES:
            raise InputError(f"expected 'offline' or 'route', got {coordinator_mode!r}",
                             key='mode')
        self.route_mode = coordinator_mode == 'route'
        if self.route_mode:
            refuse_unknown_route_parameters(self)
        else:
            refuse_unknown_parameters(self, OWN_PARAMETERS + DELAYS_KEYS)
        values = declare_parameters(self, SPECS)
        mode, state_file = values['windows_mode'], values['state_file']
        if mode not in MODES:
            raise InputError(f"expected 'exact' or 'hull', got {mode!r}", key='windows_mode')
        #: Route mode's certifier (None in offline mode).
        self.certifier: Optional[RouteCertifier] = None
        if self.route_mode:
            self._configure_routes(mode, state_file)
        else:
            self._declare_delays_overrides()
            self.data = self._load_delays()
            self.robots = list(self.data.robots)
            self.book = GrantBook.from_delays(self.data, mode, state_file or None,
                                              clock_guard=True)
        guard_clock(self)

        self._services_group = ReentrantCallbackGroup()
        self._worker_group = MutuallyExclusiveCallbackGroup()
        self._plans = {robot: self.create_publisher(Path, f'{robot}/plan', LATCHED)
                       for robot in self.robots}
        # Route mode: the latest route of each robot (certified when a new grant is due).
        self.routes: dict[str, Path] = {}
        self._route_subs = [
            self.create_subscription(Path, f'{robot}/route',
                                     lambda msg, r=robot: self._on_route(r, msg), LATCHED)
            for robot in (self.robots if self.route_mode else ())]
        self._schedule = self.create_publisher(DiagnosticArray, 'schedule', LATCHED)
        # The monitor's departure hold (docs/safety.md): held robots get no new grant.
        self.held: set[str] = set()
        self._hold_sub = self.create_subscription(String, 'departure_hold', self._on_hold,
                                                  LATCHED)
        self._status_subs = [
            self.create_subscription(DiagnosticStatus, f'{robot}/tracker_status',
                                     lambda msg, r=robot: self.on_tracker_status(r, msg),
                                     STATUS_QOS)
            for robot in self.robots]
        self._contested: set[str] = set()
        self._duplicates_logged: set[tuple[str, str]] = set()
        self._clock_warned = False
        self._clock_source = node_clock(self)
        self._state_file = state_file or ''
        # Diagnostics counters (since start-up) and the state file's last write.
        self.busy_answers = 0
        self.grants_given = 0
        self.queue_depth = 0
        self._state_write = ''
        self._state_error = ''
        self._reported: Optional[GrantCounters] = None
        # Requests are queued at once and answered by the worker, in order.
        self._queue: deque[_Pending] = deque()
        self._queue_lock = threading.Lock()
        self._worker = self.create_guard_condition(self._work,
                                                   callback_group=self._worker_group)
        # New grants are published right after they are answered, so the answer (already
        # durable) is not held back by message construction.
        self._pending: list[Grant] = []
        self._pending_lock = threading.Lock()
        self._publish_guard = self.create_guard_condition(
            self._publish_pending, callback_group=self._worker_group)
        self._services = [
            self.create_service(Trigger, f'{robot}/request_start',
                                self._request_callback(robot), qos_profile=SERVICE_QOS,
                                callback_group=self._services_group)
            for robot in self.robots]
        self._release_services = [
            self.create_service(Trigger, f'{robot}/release',
                                lambda request, response, r=robot:
                                    self.handle_release(r, response),
                                qos_profile=SERVICE_QOS)
            for robot in self.robots]
        self._timer = self.create_timer(SCHEDULE_PERIOD, self._on_timer)
        self._diagnostics = DiagnosticsPublisher(self, self._health)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

        grants = self.book.grants()
        for grant in grants.values():
            self.publish_plan(grant)
        self.publish_schedule()
        where = f', state file {state_file}' if state_file else ', no state file'
        self.get_logger().info(
            f'coordinating {len(self.robots)} robots {self.robots} in {coordinator_mode} '
            f'mode, {mode} windows{where}; reloaded {len(grants)} grants')

    def _configure_routes(self, mode: str, state_file: str) -> None:
        """
        Route mode: read the robots, the robot type and its tube; rebuild reloaded grants.

        The reloaded grants' tube pieces and references are rebuilt from their poses
        (:meth:`RouteCertifier.trajectory_of`); no window is computed.
        """
        descriptor = ParameterDescriptor(
            description='Route mode: the robots coordinated (ROS name tokens).',
            read_only=True)
        robots = self.declare_parameter('robots', Parameter.Type.STRING_ARRAY,
                                        descriptor).value
        if not robots:
            raise InputError('route mode needs the robots: set robots:="[robot1, robot2]"',
                             key='robots')
        for robot in robots:
            if not ROBOT_NAME.match(robot):
                raise InputError('robot names must be valid ROS name tokens '
                                 '([A-Za-z][A-Za-z0-9_]*)', key='robots', robot=robot)
        if len(set(robots)) != len(robots):
            raise InputError(f'expected distinct robot names, got {list(robots)}',
                             key='robots')
        values = declare_parameters(self, ROUTE_SPECS)
        for key in ('tube_file', 'scenario_file'):
            if not values[key]:
                raise InputError(f'route mode needs {key}:=PATH', key=key)
        # The robot types as the route-mode trackers read them (core.online.plans): one, or
        # each robot's own in a mixed fleet's tube file.
        self.data, robot_tubes = load_robot_types(values['tube_file'], values['scenario_file'],
                                                  robots)
        scenario = load_scenario(values['scenario_file'])
        self.robots = list(robots)
        self.book = GrantBook.for_routes(self.robots, self.data.departure_tolerance, mode,
                                         state_file or None, scenario.digest, scenario.name,
                                         clock_guard=True)
        self.certifier = RouteCertifier({robot: robot_tubes[robot] for robot in robots},
                                        self.data.departure_tolerance)
        for grant in self.book.grants().values():
            self.certifier.trajectory_of(grant)

    # --- parameters ---------------------------------------------------------------------

    def _declare_delays_overrides(self) -> None:
        """
        Declare the delays tree rcl parsed, so that ``ros2 param get`` shows it.

        Not read-only in rclpy's sense: a change at run time reaches
        :meth:`_validate_parameters`, which refuses it with the reason.
        """
        descriptor = ParameterDescriptor(
            description='From the delays file (fixed at start-up).',
            dynamic_typing=True)
        overrides = [(name, parameter.value, descriptor)
                     for name, parameter in self._parameter_overrides.items()
                     if name.split('.')[0] in DELAYS_KEYS and not self.has_parameter(name)]
        if overrides:
            self.declare_parameters('', overrides)

    def _load_delays(self) -> DelaysData:
        for path in params_files(self._cli_args or []):
            check_delays_size(path)
        data = delays_from_node(self, self._cli_args)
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
            elif parameter.name not in ROS_PARAMETERS and parameter.name not in (
                    'state_file', DELAYS_FILE, 'mode', 'tube_file', 'scenario_file') and \
                    not (self.route_mode and parameter.name == 'robots'):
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

    # --- trackers and hold --------------------------------------------------------------

    def now(self) -> float:
        """Return the node clock (ROS time; sim time with use_sim_time) in seconds."""
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_hold(self, msg: String) -> None:
        held = {name.strip() for name in msg.data.split(',') if name.strip()}
        if held != self.held:
            self.get_logger().warning(f'departure hold: {", ".join(sorted(held)) or "none"}')
        self.held = held

    def _on_route(self, robot: str, msg: Path) -> None:
        """
        Keep the robot's latest route; it is checked and certified at a request.

        Its reference (fillets, timing, levels, pieces: no window) is prepared now, so the
        request computes only the windows (:meth:`RouteCertifier.prepare`); a route that
        cannot be prepared is refused at the request with the reason.
        """
        self.routes[robot] = msg
        if self.certifier is not None:
            self.certifier.prepare(robot, route_poses(msg))

    def _certify_latest(self, robot: str) -> Any:
        """Return the ``certify`` of the robot's latest route, converted when called."""
        assert self.certifier is not None
        certifier = self.certifier

        def certify(now: float, counting: Any, mode: str) -> Any:
            msg = self.routes.get(robot)
            if msg is None:
                raise NoRouteError(robot, f'robot {robot!r}: no route received: publish a '
                                   f'nav_msgs/Path in frame {MAP_FRAME!r} on '
                                   f'{self.resolve_topic_name(f"{robot}/route")}')
            check_route_frames(robot, msg.header.frame_id,
                               [pose.header.frame_id for pose in msg.poses])
            poses = route_poses(msg)
            return certifier.certify(robot, poses)(now, counting, mode)
        return certify

    def _latest_digest(self, robot: str) -> Optional[str]:
        """
        Return the digest of the robot's latest route, for the book's replacement rule.

        None outside route mode or before a route; ``invalid`` for a route whose poses
        cannot be digested (the request then certifies it and is refused with the reason).
        """
        if not self.route_mode:
            return None
        msg = self.routes.get(robot)
        if msg is None:
            return None
        poses = route_poses(msg)
        try:
            return route_digest(robot, poses)
        except InputError:
            return 'invalid'

    def _unused_route(self, grant: Grant) -> str:
        """Say so when the robot's latest route is not the one its standing grant has."""
        digest = self._latest_digest(grant.robot)
        if digest is None or grant.route is None or digest == grant.route.digest:
            return ''
        count = len(self.routes[grant.robot].poses)
        return (f'; the route received since (digest {digest}, {count} poses) is not '
                f'used for grant #{grant.sequence}: a robot changes its route only between '
                'grants (ask again once it has arrived, or release the grant first)')

    def _count_trackers(self, robot: str) -> None:
        topic = self.resolve_topic_name(f'{robot}/tracker_status')
        self.book.set_publishers(robot, self.count_publishers(topic))

    def on_tracker_status(self, robot: str, msg: DiagnosticStatus) -> None:
        """Take one ``/<robot>/tracker_status``; a bad one is logged, never raised."""
        try:
            if msg.name != robot:
                raise InputError(f'expected the name {robot!r}, got {msg.name[:80]!r}',
                                 key='name')
            report = parse_tracker_status({kv.key: kv.value for kv in msg.values})
        except InputError as error:
            self.get_logger().warning(f'{robot}: tracker_status ignored: {error}',
                                      throttle_duration_sec=5.0)
            return
        self._count_trackers(robot)
        try:
            outcome = self.book.report(robot, report, self.now())
        except StateWriteError as error:
            self._state_failed(error)
            self.get_logger().error(f'{robot}: {error}; the tracker flags stay in memory',
                                    throttle_duration_sec=5.0)
            return
        if outcome == 'duplicate' and (robot, report.incarnation) not in \
                self._duplicates_logged:
            self._duplicates_logged.add((robot, report.incarnation))
            self.get_logger().error(
                f'{robot}: a second tracker (incarnation {report.incarnation!r}) reports '
                f'beside {self.book.bound_tracker(robot)!r}; its reports are ignored and '
                'requests for the robot are refused (duplicate_tracker) until one is left')
        elif outcome == 'rebound':
            self.get_logger().warning(f'{robot}: tracker restarted (incarnation '
                                      f'{report.incarnation!r})')
        self._log_contest(robot)

    def _log_contest(self, robot: str) -> None:
        contested = self.book.contested(robot)
        if contested and robot not in self._contested:
            self._contested.add(robot)
            self.get_logger().error(f'{robot}: two trackers in its namespace: requests '
                                    'refused, grant and plan left as they are')
        elif not contested and robot in self._contested:
            self._contested.discard(robot)
            self.get_logger().info(f'{robot}: one tracker again: requests served')

    # --- requests -----------------------------------------------------------------------

    def _request_callback(self, robot: str) -> Any:
        async def callback(request: Trigger.Request,
                           response: Trigger.Response) -> Trigger.Response:
            pending = _Pending(robot, response, time.monotonic(), answered=Future())
            with self._queue_lock:
                full = len(self._queue) >= PENDING_MAX
                if not full:
                    self._queue.append(pending)
                    self.queue_depth = max(self.queue_depth, len(self._queue))
            if full:
                return self._busy(pending, f'{PENDING_MAX} requests are queued')
            self._worker.trigger()
            return await pending.answered
        return callback

    def _busy(self, pending: _Pending, why: str) -> Trigger.Response:
        self.busy_answers += 1
        pending.response.success = False
        pending.response.message = format_failure_message(
            'busy', f'the coordinator is saturated ({why}); request again later')
        self.get_logger().warning(f'{pending.robot}: request refused: busy ({why})',
                                  throttle_duration_sec=1.0)
        return pending.response

    def _drain(self) -> None:
        """
        Take every request waiting in the DDS histories into the queue.

        The executor takes one request per service per turn; the rest would wait in the
        history, unseen by the deadline. Drained requests beyond :data:`PENDING_MAX` are
        answered ``busy`` at once.
        """
        for robot, service in zip(self.robots, self._services):
            for _ in range(SERVICE_DEPTH):
                with service.handle:
                    request, header = service.handle.service_take_request(Trigger.Request)
                if header is None:
                    break
                pending = _Pending(robot, Trigger.Response(), time.monotonic(),
                                   service=service, header=header)
                with self._queue_lock:
                    full = len(self._queue) >= PENDING_MAX
                    if not full:
                        self._queue.append(pending)
                        self.queue_depth = max(self.queue_depth, len(self._queue))
                if full:
                    self._busy(pending, f'{PENDING_MAX} requests are queued')
                    pending.answer()

    def _work(self) -> None:
        """Drain DDS, then answer up to :data:`WORKER_BATCH` queued requests, oldest first."""
        self._drain()
        for _ in range(WORKER_BATCH):
            with self._queue_lock:
                pending = self._queue.popleft() if self._queue else None
            if pending is None:
                return
            waited = time.monotonic() - pending.taken
            if waited > ANSWER_DEADLINE:
                self._busy(pending, f'not reached within {ANSWER_DEADLINE} s')
            else:
                self.handle_request(pending.robot, pending.response)
            pending.answer()
        with self._queue_lock:
            more = bool(self._queue)
        if more:
            self._worker.trigger()

    def queued(self) -> int:
        """Return how many requests wait for an answer."""
        with self._queue_lock:
            return len(self._queue)

    def handle_request(self, robot: str, response: Trigger.Response) -> Trigger.Response:
        """
        Answer one ``/<robot>/request_start`` call (success=False with a reason on error).

        The rules are :meth:`GrantBook.request`'s (docs/coordinator.md): refusals
        ``duplicate_tracker``, ``clock_jump``, ``robot_moving``, ``departure_held`` change
        nothing; asking again for a grant that stands returns it.
        """
        now = self.now()
        self._count_trackers(robot)
        certify = self._certify_latest(robot) if self.route_mode else None
        try:
            outcome = self.book.request(robot, now, held=robot in self.held, certify=certify,
                                        route_digest=self._latest_digest(robot))
        except RefusedRequest as refusal:
            response.success = False
            response.message = format_failure_message(refusal.kind, refusal.reason)
            self.get_logger().warning(f'{robot}: request refused: {refusal.kind}: '
                                      f'{refusal.reason}', throttle_duration_sec=1.0)
            self._log_contest(robot)
            return response
        except NoFeasibleStartError as error:
            response.success = False
            response.message = format_failure_message('no_feasible_start', str(error))
            self.get_logger().error(str(error))
            return response
        except StateWriteError as error:
            self._state_failed(error)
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
            self.grants_given += 1
            if self._state_file:
                self._state_write, self._state_error = 'ok', ''    # stored before answered
            self.get_logger().info(self.describe(grant))
            with self._pending_lock:
                self._pending.append(grant)
            self._publish_guard.trigger()
        else:
            response.message += self._unused_route(grant)
            self.get_logger().info(f'{robot} asked again: grant #{grant.sequence} unchanged '
                                   f'(start {grant.start_time:.3f} s)',
                                   throttle_duration_sec=1.0)
        return response

    def handle_release(self, robot: str, response: Trigger.Response) -> Trigger.Response:
        """
        Answer one ``/<robot>/release`` call: drop the grant of a robot that is not moving.

        The rule is :meth:`GrantBook.release`'s; on success the robot's plan is cancelled
        (an empty ``/<robot>/plan``, which a tracker takes as "hold still") and /schedule is
        republished. Refusals ``no_grant``, ``duplicate_tracker``, ``clock_jump``,
        ``robot_moving`` and ``state_write_failed`` change nothing.
        """
        now = self.now()
        self._count_trackers(robot)
        try:
            grant = self.book.release(robot, now)
        except RefusedRequest as refusal:
            response.success = False
            response.message = format_failure_message(refusal.kind, refusal.reason)
            self.get_logger().warning(f'{robot}: release refused: {refusal.kind}: '
                                      f'{refusal.reason}', throttle_duration_sec=1.0)
            return response
        except StateWriteError as error:
            self._state_failed(error)
            response.success = False
            response.message = format_failure_message(
                'state_write_failed', f'{error}; the grant stands')
            self.get_logger().error(f'{robot}: {error}; the grant stands')
            return response
        if self._state_file:
            self._state_write, self._state_error = 'ok', ''
        response.success = True
        response.message = (f'released=true sequence={grant.sequence} '
                            f'start_time={grant.start_time:.9f}; grant #{grant.sequence} of '
                            f'{robot} is released and its plan cancelled')
        self.get_logger().info(f'{robot}: grant #{grant.sequence} released')
        cancel = Path()
        cancel.header.frame_id = MAP_FRAME
        cancel.header.stamp = stamp_from_seconds(max(now, 0.0))
        self._plans[robot].publish(cancel)
        self.publish_schedule()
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
        if self.certifier is not None:
            trajectory = self.certifier.trajectory_of(grant)
        else:
            trajectory = self.data.trajectories[grant.robot]
        self._plans[grant.robot].publish(plan_message(trajectory, grant.start_time))

    def schedule_message(self, now: Optional[float] = None) -> DiagnosticArray:
        """Build the /schedule array: one DiagnosticStatus per robot at ``now``."""
        now = self.now() if now is None else now
        grants = self.book.grants()
        array = DiagnosticArray()
        array.header.stamp = stamp_from_seconds(max(now, 0.0))
        for robot in self.robots:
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
                      if grant else 'false'),
                     ('moving', ('true' if self.book.possibly_moving(grant, now) else 'false')
                      if grant else 'false'),
                     ('clock', self._clock_source)]
            status.values = [KeyValue(key=k, value=v) for k, v in pairs]
            array.status.append(status)
        return array

    # --- diagnostics --------------------------------------------------------------------

    def _state_failed(self, error: StateWriteError) -> None:
        self._state_write, self._state_error = 'failed', str(error)[:300]

    def grant_counters(self) -> GrantCounters:
        """Return the counters of the grants status of /diagnostics."""
        return GrantCounters(
            standing_grants=len(self.book.grants()), grants_given=self.grants_given,
            pending_requests=self.queued(), queue_depth=self.queue_depth,
            queue_limit=PENDING_MAX, busy_answers=self.busy_answers,
            clock_guard_drops=sum(clock_rejections(self).values()),
            clock_behind=self.now() < self.book.latest_time,
            contested=tuple(sorted(self._contested)), clock=self._clock_source)

    def _health(self) -> list[tuple[str, str, Health]]:
        """Return the /diagnostics statuses: grants (vs. the last report) and state file."""
        counters = self.grant_counters()
        grants = grants_health(counters, self._reported)
        self._reported = counters
        return [('grants', '', grants),
                ('state file', '', state_file_health(self._state_file, self._state_write,
                                                     self._state_error))]

    def diagnostics_message(self) -> DiagnosticArray:
        """Build (and count as reported) the coordinator's /diagnostics array."""
        return self._diagnostics.message()

    def _on_timer(self) -> None:
        """Once a second: count each robot's trackers again, publish /schedule."""
        for robot in self.robots:
            self._count_trackers(robot)
            self._log_contest(robot)
        self.publish_schedule()

    def publish_schedule(self) -> None:
        """Publish /schedule (on every grant and from the 1 Hz timer)."""
        now = self.now()
        if not self.book.observe_time(now) and not self._clock_warned:
            self._clock_warned = True
            self.get_logger().warning(
                f'the clock reads {now:.3f} s, below the latest time seen '
                f'{self.book.latest_time:.3f} s: requests are refused (clock_jump) until it '
                'has passed it; standing grants keep their start times')
        elif now >= self.book.latest_time:
            self._clock_warned = False
        self._schedule.publish(self.schedule_message(now))


def oversized_delays(args: list[str]) -> Optional[InputError]:
    """
    Return the refusal of a delays file too large to start with, before rcl parses it.

    Looks at the ``--params-file`` files and a ``delays_file:=`` override of a command
    line (:data:`skidsync_ros.core.io.delays.MAX_DELAYS_BYTES`).
    """
    paths = params_files(args)
    paths += [token.split(':=', 1)[1] for token in args
              if token.startswith(f'{DELAYS_FILE}:=')]
    for path in paths:
        try:
            check_delays_size(path)
        except InputError as error:
            return error
    return None


def main(args: Optional[list[str]] = None) -> None:
    """Run the coordinator; bad parameters or files: one error line, exit status 2."""
    refusal = oversized_delays(list(sys.argv if args is None else args))
    if refusal is not None:
        import rclpy.logging
        rclpy.logging.get_logger(NODE_NAME).error(f'bad parameters: {refusal}')
        sys.exit(EXIT_BAD_INPUT)
    # The SingleThreadedExecutor: the node answers requests from a guard condition.
    run_node(NODE_NAME, Coordinator, args, executor='single')


if __name__ == '__main__':
    main()
