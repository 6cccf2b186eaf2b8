"""
Tracker node: one per robot, runs the control law of :mod:`skidsync_ros.core.online.control`.

Node ``tracker`` in the robot's namespace ``/<robot>``. Its timed reference is only ever
the plan the coordinator grants on ``plan``; besides it, the tracker needs its robot type's
controller. Two ways to start it:

- offline mode: the delays file, read with the package's loader
  (:func:`skidsync_ros.nodes.runtime.delays_from_node`): the ``delays_file`` parameter, or
  the ``--params-file DELAYS.yaml`` of the command line (then what rcl parsed must agree
  with the file). The robot must be one of its robots; the controller is its robot
  type's (in a mixed fleet's file,
  :meth:`~skidsync_ros.core.io.delays.DelaysData.for_robot`), the level schedule c(tau)
  is the file's, and a plan that differs from the file's trajectory of the robot is
  followed with a warning (the windows do not cover it);
- route mode (docs/route-mode.md, "The tracker in route mode"): ``tube_file`` (a delays
  file of the robot type, as the coordinator's route mode takes it: its controller, tube
  and control parameters are used, its robots, routes and windows are not) and
  ``scenario_file`` (the type's scenario), read by
  :func:`skidsync_ros.core.online.plans.load_robot_type`. The robot needs no route of its
  own anywhere: each plan's level schedule is derived from the plan's poses (timed at vD)
  by the offline phase's rule (:func:`skidsync_ros.core.online.plans.plan_level_schedule`);
  a plan that is not in frame ``map`` or whose level would exceed the type's cap is
  refused, naming why; a refused plan drops the plan held unless the robot has departed
  on it (offline mode keeps the plan held).

Parameters (all declared with descriptors; an unknown override is refused at start-up
with the nearest known name, exit status 2):

- ``delays_file`` (string, read-only): the delays file; empty: the ``--params-file``.
- ``tube_file`` and ``scenario_file`` (strings, read-only, default empty): route mode's
  robot type (above); a non-empty ``tube_file`` selects route mode, which takes no delays
  file (neither parameter nor ``--params-file``: refused, naming ``delays_file``).
- ``robot_name`` (string, read-only): the robot's name in the delays file (any ROS name
  token in route mode). Default: the last component of the node's namespace (``/robot1``
  gives ``robot1``).
- ``odom_timeout`` (s, finite, > 0, default 1.0): without odometry for that long on the
  node clock, the tracker publishes zero commands and reports ``stale_odom``.
- ``departure_tolerance`` (s, finite, >= 0; default: the delays file's
  ``departure_tolerance``): the first control step at or after the granted start may be at
  most this late; otherwise the robot does not depart and asks for a new start
  (``missed_departure``). The offline phase derives it from the slack of the windows
  (>= Ts) and widens every window by it. Setting it above the file's value voids the
  guarantee (the node warns); lower is safe. In route mode: the tube file's value.
- ``cmd_vel_stamped`` (bool, read-only, default false): publish
  ``geometry_msgs/TwistStamped`` instead of ``geometry_msgs/Twist``.

``odom_timeout`` and ``departure_tolerance`` can be changed at run time (range-checked by
an on-set-parameters callback); the others and the delays-file parameters (declared
read-only when they came through rcl) cannot.

Topics (relative names, so they live under ``/<robot>``; ``/clock`` and ``/diagnostics``
are global):

- subscribes ``odom`` (nav_msgs/Odometry; reliable) and ``plan`` (nav_msgs/Path,
  TRANSIENT_LOCAL; ``header.stamp`` = granted start, pose stamps = scheduled times; an
  empty path cancels the plan);
- publishes exactly one ``cmd_vel`` per odometry message (the lockstep answer, computed
  from the odometry stamp, not from the node clock, so runs are deterministic), plus
  ``tracking_error`` (Vector3Stamped, frame ``<robot>/segment``), ``tube_level`` (Float64),
  ``wheel_speeds`` (Float64MultiArray ``[rho_r, rho_l]``, eq. 3) and ``tracker_status``;
- ``tracker_status`` (DiagnosticStatus, name = robot; the contract of docs/coordinator.md):
  values ``state``, ``tube_level``, ``progress_lag``, ``segment``, ``tau``, ``plan_start``,
  ``incarnation`` (a random id drawn once per process), ``departed_at`` (the departure
  acknowledgement: the stamp of the step at which the robot departed on the plan it holds,
  s with 9 decimals; empty before) and ``born`` (wall-clock ns at which this tracker
  started). ``tracker_status`` is also published at once when the plan changes (state
  ``waiting``, ``plan_start`` = the granted start it now holds, s with 9 decimals, or
  empty without a plan): a lockstep driver that makes a request at sim time t_k waits for
  it before acknowledging t_k, so that the tracker follows the grant from t_k+1 on;
- ``tracker_claim`` (std_msgs/String ``<incarnation> <born>``, reliable, TRANSIENT_LOCAL):
  published at start-up, once per second with ``/diagnostics``, and in answer to a claim
  of another incarnation heard for the first time; see "Two trackers" below;
- ``/diagnostics`` (diagnostic_msgs/DiagnosticArray, :mod:`skidsync_ros.nodes.diagnostics`)
  once per second of the steady clock: ``<node>: tracking`` (mode waiting, tracking,
  arrived or fault; tube level against its schedule; odometry age and staleness; plan
  start; incarnation) and ``<node>: clock`` (this node's and the coordinator's clock
  source); levels by :mod:`skidsync_ros.core.online.health`;
- subscribes the coordinator's ``schedule`` (DiagnosticArray, TRANSIENT_LOCAL) in the
  parent namespace (``/fleet/robot1`` reads ``/fleet/schedule``, the layout the plan
  already relies on) for its value ``clock``, the coordinator's clock source;
- calls ``request_start`` (std_srvs/Trigger) once per missed departure, asynchronously.
  The call may overtake the ``missed_departure`` status published just before it; the
  coordinator then answers ``error=robot_moving``. An answer of a kind in
  :data:`RETRY_REFUSALS` (it changed nothing) makes the tracker ask again after its next
  published status: at most one call per status, never two in flight, none once a new
  plan is held or after a grant.

Bad input. ``/clock`` is guarded (:func:`~skidsync_ros.nodes.runtime.guard_clock`).
Odometry with a non-finite pose or a stamp that is negative, malformed or earlier than the
last accepted one is not used: the tracker answers it with a zero command (the lockstep
answer, computed from nothing), logs one warning per kind of fault and reports state
``stale_odom`` with level ERROR and ``odom_fault`` naming the fault (an alarm for the
monitor) until valid odometry comes again.

Two trackers in one namespace. Each tracker publishes its claim on ``tracker_claim``
(latched) and listens to the others'. The newcomer is the one that started later (``born``;
equal: the larger incarnation): it refuses to drive (no ``cmd_vel`` at all, no
``request_start``; ``tracker_status`` state ``waiting`` at level WARN with
``duplicate_of``), and logs one error; the first tracker logs one warning and goes on. The
newcomer takes over only when the first tracker's claim publisher has left the graph (the
process ended). Limit: until the first tracker's claim has reached it (DDS discovery, then
the latched sample, the answer to its own claim or the next 1 Hz repetition), a newcomer
does not know it is one.

Clock check: a plan whose start is more than an hour from the node clock, or a
coordinator whose ``/schedule`` value ``clock`` (``sim_time`` or ``wall_time``) is not
this node's, is logged once (one warning for the process, whichever comes first), naming
both clocks; the ``clock`` status of ``/diagnostics`` stays WARN while it lasts.

The odometry pose is taken as a pose in ``map``: in the simulator every robot's odom frame
coincides with ``map`` (design.md, conventions).
"""

from __future__ import annotations

import functools
import math
import time
from typing import Any, Callable, Optional
import uuid

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Twist, TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry, Path
import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.task import Future
from rclpy.time import Time
from builtin_interfaces.msg import Time as TimeMsg
from std_msgs.msg import Float64, Float64MultiArray, String
from std_srvs.srv import Trigger

from skidsync_ros.core.online.control import (ControlOutput, MISSED_DEPARTURE, STALE_ODOM,
                                              TrackingController, trajectory_from_stamps, WAITING,
                                              yaw_from_quaternion)
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.io.delays import DelaysData
from skidsync_ros.core.io.scenario import valid_robot_name
from skidsync_ros.core.io.schema import SchemaReader
from skidsync_ros.core.online.grants import MAP_FRAME, parse_message
from skidsync_ros.core.online.health import (clock_health, Health, plan_clock_mismatch,
                                             source_clock_mismatch, tracker_health,
                                             TrackerCondition)
from skidsync_ros.nodes.diagnostics import DiagnosticsPublisher, node_clock
from skidsync_ros.nodes.params import declare_parameters, ParameterSpec
from skidsync_ros.nodes.rosconv import format_nanoseconds, LATCHED, nanoseconds_from_stamp
from skidsync_ros.nodes.runtime import (
    DELAYS_FILE, DELAYS_KEYS, delays_from_node, guard_clock, parameter_overrides,
    refuse_unknown_parameters, run_node, StampCheck)
from skidsync_ros.nodes.wire import (diagnostic_status_to_cdr, float64_to_cdr,
                                     odometry_fields, odometry_from_cdr, OdometryFields,
                                     read_raw, twist_to_cdr, Vector3StampedWire,
                                     wheel_speeds_to_cdr)

NODE_NAME = 'tracker'
SPECS = (
    ParameterSpec('robot_name', '', 'The robot this tracker drives, as named in the delays '
                  'file. Empty: the last component of the node namespace.',
                  'a robot of the delays file, or empty', read_only=True),
    ParameterSpec('odom_timeout', 1.0, 'Without odometry for this long on the node clock the '
                  'tracker commands zero and reports stale_odom.', 'seconds, finite, > 0'),
    ParameterSpec('cmd_vel_stamped', False, 'Publish geometry_msgs/TwistStamped commands '
                  'instead of geometry_msgs/Twist.', read_only=True),
    ParameterSpec('tube_file', '', 'Route mode: a delays file of the robot type; its '
                  'controller, tube and control parameters are used, not its robots, routes or '
                  'windows. Empty: offline mode (a delays file of the robot).',
                  'a path to a delays file of scenario_file, or empty', read_only=True),
    ParameterSpec('scenario_file', '', 'Route mode: the scenario of the robot type (its '
                  'initial-error box and tube options give each plan\'s level schedule); its '
                  'robots are not used.', 'a path to a scenario file (with tube_file), or empty',
                  read_only=True),
)
DEPARTURE_TOLERANCE = ParameterSpec(
    'departure_tolerance', 0.0, 'Largest lateness of the first control step after the '
    'granted start; later, the robot does not depart and asks for a new start. Default: the '
    'delays file\'s value, by which the offline phase widened the windows.',
    'seconds, finite, >= 0; above the delays file\'s value the guarantee is void',
    minimum=0.0)
KNOWN_PARAMETERS = (*(spec.name for spec in SPECS), DEPARTURE_TOLERANCE.name, DELAYS_FILE,
                    *DELAYS_KEYS)
#: Route mode's parameters: no delays file, no delays key (delays_file is checked apart).
ROUTE_PARAMETERS = (*(spec.name for spec in SPECS), DEPARTURE_TOLERANCE.name, DELAYS_FILE)
#: Refusals of ``request_start`` that changed nothing and may pass (docs/coordinator.md,
#: "What the tracker does with the answers"): asked again after the next status.
RETRY_REFUSALS = frozenset({'robot_moving', 'busy', 'clock_jump', 'duplicate_tracker'})
#: The checks of the durations (errors name the parameter: no file, no path).
PARAMETERS = SchemaReader()
SECONDS: dict[str, dict[str, Any]] = {
    'odom_timeout': {'positive': True, 'expected': 'a finite number of seconds > 0'},
    'departure_tolerance': {'nonnegative': True,
                            'expected': 'a finite number of seconds >= 0'},
}


def refusal_kind(message: str) -> str:
    """Return the ``<kind>`` of a refusal ``error=<kind>; <reason>``; '' if there is none."""
    try:
        return parse_message(message).get('error', '')
    except InputError:
        return ''


def check_plan_frames(msg: Path) -> None:
    """
    Refuse a plan that is not in the map frame (route mode: routes are certified there).

    The rule of the coordinator's routes
    (:func:`skidsync_ros.core.online.grants.check_route_frames`): a pose without a frame
    is in the path's.

    Raises
    ------
    InputError
        the header's or a pose's frame is not ``map`` (key ``header.frame_id``, or the
            pose as the waypoint).

    """
    if msg.header.frame_id != MAP_FRAME:
        raise InputError(f'plan in frame {msg.header.frame_id[:80]!r}, expected '
                         f'{MAP_FRAME!r}', key='header.frame_id')
    for index, pose in enumerate(msg.poses):
        if pose.header.frame_id not in ('', MAP_FRAME):
            raise InputError(f'pose in frame {pose.header.frame_id[:80]!r}, expected '
                             f'{MAP_FRAME!r}', key='poses', waypoint=index)


def parse_claim(text: str) -> Optional[tuple[int, str]]:
    """Return ``(born, incarnation)`` of a ``tracker_claim``, None when malformed."""
    parts = text.split()
    if len(parts) != 2 or not parts[1].isdigit() or not 0 < len(parts[0]) <= 64:
        return None
    return int(parts[1]), parts[0]


class TrackerNode(Node):
    """The per-robot tracker: odometry in, exactly one command out (lockstep answer)."""

    def __init__(self, **kwargs: Any) -> None:
        """
        Declare and validate the parameters, build the controller, wire the topics.

        Raises
        ------
        InputError
            a bad delays file or parameter, or an unknown parameter (the message names
                it).

        """
        super().__init__(NODE_NAME, **kwargs)
        try:
            self._configure(kwargs.get('cli_args'))
        except BaseException:
            # Release the node at once, not when garbage collected: rcl keeps one /rosout
            # publisher per logger name, and a late finalizer would remove the one of a
            # tracker of the same name that runs in this process.
            self.destroy_node()
            raise

    def _configure(self, cli_args: Optional[list[str]]) -> None:
        guard_clock(self)
        values = declare_parameters(self, SPECS)
        #: Route mode: a tube file, no delays file; each plan brings its level schedule.
        self.route_mode = bool(values['tube_file'])
        #: Route mode: the level schedule of a plan's timed reference (None offline).
        self._plan_levels: Optional[Callable[[np.ndarray], np.ndarray]] = None
        if self.route_mode:
            robot = self._robot_name(values['robot_name'])
            self._data = self._load_robot_type(values['tube_file'], values['scenario_file'],
                                               robot)
        else:
            refuse_unknown_parameters(self, KNOWN_PARAMETERS)
            if values['scenario_file']:
                raise InputError('scenario_file is the robot type of route mode: give '
                                 'tube_file:=PATH with it, or neither (offline mode)',
                                 key='scenario_file')
            self._data = self._load_delays(cli_args)
        values.update(declare_parameters(
            self, [DEPARTURE_TOLERANCE],
            {DEPARTURE_TOLERANCE.name: float(self._data.departure_tolerance)}))
        robot = self._robot_name(values['robot_name'])
        self._robot = robot
        if not self.route_mode and robot in self._data.robots:
            # A mixed fleet's file: this robot's type (gain, tube, vD, limits, R, G).
            self._data = self._data.for_robot(robot)
        self._odom_timeout = PARAMETERS.number(values['odom_timeout'], 'odom_timeout',
                                               **SECONDS['odom_timeout'])
        tolerance = PARAMETERS.number(values['departure_tolerance'], 'departure_tolerance',
                                      **SECONDS['departure_tolerance'])
        self._stamped: bool = values['cmd_vel_stamped']
        self._controller = TrackingController(self._data, robot, tolerance,
                                              plan_levels=self.route_mode)
        self._warn_tolerance(tolerance)

        self.incarnation = uuid.uuid4().hex           # an identity, not a random process
        self.born = time.time_ns()
        self._plan_key: Optional[tuple[int, tuple[tuple[float, float, int], ...]]] = None
        self._departed_ns: Optional[int] = None
        self._odom_fresh = False
        self._last_seen: Optional[Time] = None
        self._last_odom_ns: Optional[int] = None
        self._stale = False
        self._odom_fault = ''
        self._odom_check = StampCheck()
        self._odom_warned: set[str] = set()
        self._over_level = False
        self._request_wanted = False
        self._request_sent = False
        #: A refusal of RETRY_REFUSALS came: the next published status allows one more call.
        self._retry_after_status = False
        self._request_future: Optional[Future] = None
        self._last_state = ''
        self._last_level = math.nan
        self._last_tau = math.nan
        self._clock_warned = False
        self._clock_source = node_clock(self)
        #: The coordinator's clock source from its /schedule ('' until heard).
        self.coordinator_clock = ''
        #: The older tracker of this namespace while this one is the newcomer (else None).
        self.duplicate_of: Optional[str] = None
        self._newcomers: set[str] = set()
        self._others: set[str] = set()

        self._cmd_pub = self.create_publisher(TwistStamped if self._stamped else Twist,
                                              'cmd_vel', 10)
        self._error_pub = self.create_publisher(Vector3Stamped, 'tracking_error', 10)
        self._level_pub = self.create_publisher(Float64, 'tube_level', 10)
        self._wheel_pub = self.create_publisher(Float64MultiArray, 'wheel_speeds', 10)
        self._status_pub = self.create_publisher(DiagnosticStatus, 'tracker_status', 10)
        self._claim_pub = self.create_publisher(String, 'tracker_claim', LATCHED)
        self._client = self.create_client(Trigger, 'request_start')
        self.create_subscription(Path, 'plan', self._on_plan, LATCHED)
        # Raw: the odometry is decoded here (odometry_from_cdr), without building the
        # message objects, the largest cost per step (docs/benchmarks.md, lockstep).
        self.create_subscription(Odometry, 'odom', self._on_odom_bytes, 10, raw=True)
        self._error_wire = Vector3StampedWire(f'{robot}/segment')
        self.create_subscription(String, 'tracker_claim', self._on_claim, LATCHED)
        self.create_subscription(DiagnosticArray, self._schedule_topic(), self._on_schedule,
                                 LATCHED)
        self._watchdog = self.create_timer(self._odom_timeout / 4.0, self._on_watchdog)
        self._diagnostics = DiagnosticsPublisher(self, self._health,
                                                 on_tick=self.publish_claim)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)
        self.publish_claim()
        self.get_logger().info(
            f'tracking for {robot}'
            f'{" in route mode (levels from each plan)" if self.route_mode else ""}: '
            f'odom_timeout {self._odom_timeout} s, departure_tolerance '
            f'{tolerance} s, {"TwistStamped" if self._stamped else "Twist"} commands, '
            f'incarnation {self.incarnation}')

    # ------------------------------------------------------------------ parameters

    def _load_delays(self, cli_args: Optional[list[str]]) -> DelaysData:
        """Offline mode: the delays file; without one, name both ways to start."""
        try:
            return delays_from_node(self, cli_args, own=(DEPARTURE_TOLERANCE.name,))
        except InputError as error:
            if error.key != DELAYS_FILE or not error.detail.startswith('no delays file'):
                raise
            raise InputError(f'{error.detail}; or, in route mode, -p tube_file:=DELAYS.yaml '
                             '-p scenario_file:=SCENARIO.yaml (the robot type)',
                             key=DELAYS_FILE) from None

    def _robot_name(self, robot_name: str) -> str:
        """Return the robot: ``robot_name``, else the last namespace token (route mode: valid)."""
        robot = robot_name or self.get_namespace().rstrip('/').split('/')[-1]
        if not robot:
            raise InputError('no robot name: set robot_name or run in the namespace /<robot>',
                             key='robot_name')
        if self.route_mode and not valid_robot_name(robot):
            raise InputError(f'expected a ROS name token as the robot name, got {robot!r}',
                             key='robot_name')
        return robot

    def _load_robot_type(self, tube_file: str, scenario_file: str, robot: str) -> DelaysData:
        """
        Route mode: the robot type from tube_file and scenario_file; no delays file.

        A mixed fleet's tube file gives ``robot`` the type its ``robot_type`` lists.
        """
        given = parameter_overrides(self)
        if given.get(DELAYS_FILE) or 'format_version' in given:
            raise InputError('route mode (tube_file set) takes no delays file (neither '
                             'delays_file nor a delays --params-file): give one of tube_file '
                             'and delays_file', key=DELAYS_FILE)
        refuse_unknown_parameters(self, ROUTE_PARAMETERS)
        if not scenario_file:
            raise InputError('route mode needs scenario_file:=PATH (the robot type of '
                             'tube_file)', key='scenario_file')
        # Imported here: the level schedule is the offline phase's (its module pulls in the
        # LMI solvers, seconds of start-up), which an offline-mode tracker never needs.
        from skidsync_ros.core.online.plans import load_robot_type, plan_level_schedule
        data, robot_tube = load_robot_type(tube_file, scenario_file, robot)
        self._plan_levels = functools.partial(plan_level_schedule, robot_tube=robot_tube)
        return data

    def _warn_tolerance(self, tolerance: float) -> None:
        if tolerance > self._data.departure_tolerance:
            source = 'tube file' if self.route_mode else 'delays file'
            self.get_logger().warning(
                f'departure_tolerance {tolerance} s is above the {source}\'s '
                f'{self._data.departure_tolerance} s: the windows do not cover such a late '
                'departure')

    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """Refuse out-of-range run-time values (read-only ones are refused by rclpy)."""
        for parameter in parameters:
            try:
                if parameter.name in SECONDS:
                    PARAMETERS.number(parameter.value, parameter.name, **SECONDS[parameter.name])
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
                self._warn_tolerance(float(parameter.value))

    # ------------------------------------------------------------------ two trackers

    def _on_claim(self, msg: String) -> None:
        """Decide which of two trackers in this namespace drives: the one started first."""
        claim = parse_claim(msg.data)
        if claim is None or claim[1] == self.incarnation:
            return
        born, incarnation = claim
        if incarnation not in self._others:
            # Answer a tracker heard for the first time: it may have missed the latched claim.
            self._others.add(incarnation)
            self.publish_claim()
        if (born, incarnation) < (self.born, self.incarnation):
            if self.duplicate_of is None:
                self.duplicate_of = incarnation
                self.get_logger().error(
                    f'another tracker of {self._robot} runs in this namespace (incarnation '
                    f'{incarnation}, started before this one): refusing to drive; this '
                    'tracker takes over only when that one has ended')
                self._publish_status(WAITING, None)
        elif incarnation not in self._newcomers:
            self._newcomers.add(incarnation)
            self.get_logger().warning(
                f'a second tracker of {self._robot} started in this namespace (incarnation '
                f'{incarnation}); it refuses to drive, this one goes on')

    def publish_claim(self) -> None:
        """Publish this tracker's claim ``<incarnation> <born>`` on ``tracker_claim``."""
        self._claim_pub.publish(String(data=f'{self.incarnation} {self.born}'))

    def _still_duplicate(self) -> bool:
        """Return True while the older tracker this one defers to is in the graph."""
        if self.duplicate_of is None:
            return False
        if self.count_publishers(self._claim_pub.topic_name) > 1:
            return True
        self.get_logger().warning(f'the other tracker of {self._robot} (incarnation '
                                  f'{self.duplicate_of}) has ended: this tracker takes over')
        self.duplicate_of = None
        return False

    # ------------------------------------------------------------------ plan

    def _drop_plan(self) -> None:
        """Forget the plan held (if any), hold still, and report it."""
        self._controller.clear_reference()
        self._plan_key = None
        self._departed_ns = None
        self._reset_request()
        self._publish_status(WAITING, None)

    def _refuse_route_plan(self, error: InputError) -> None:
        """
        Route mode: log a refused plan; drop the plan held unless the robot departed on it.

        A new plan means a new grant, which replaced the one of the plan held: departing on
        that one is no longer safe, so the robot holds still. A robot that already departed
        keeps its plan (the coordinator never changes a grant while its robot may move).
        """
        if self._controller.departed:
            self.get_logger().error(f'plan refused: {error}; following the plan it departed '
                                    'on')
            return
        held = self._controller.trajectory is not None
        self.get_logger().error(f'plan refused: {error}; holding still'
                                + (' (the plan held before is dropped)' if held else ''))
        self._drop_plan()

    def _on_plan(self, msg: Path) -> None:
        if not msg.poses:
            if self._controller.trajectory is not None:
                self.get_logger().info('empty plan: plan cancelled, holding still')
            self._drop_plan()
            return
        start_ns = nanoseconds_from_stamp(msg.header.stamp)
        positions = [(p.pose.position.x, p.pose.position.y) for p in msg.poses]
        offsets = [nanoseconds_from_stamp(p.header.stamp) - start_ns for p in msg.poses]
        key = (start_ns, tuple((x, y, dt) for (x, y), dt in zip(positions, offsets)))
        if key == self._plan_key:
            return
        try:
            if StampCheck.problem(msg.header.stamp.sec, msg.header.stamp.nanosec):
                raise InputError(f'expected a start time >= 0, got sec = '
                                 f'{msg.header.stamp.sec}', key='header.stamp')
            if self.route_mode:
                check_plan_frames(msg)
            trajectory = trajectory_from_stamps(positions, [dt * 1e-9 for dt in offsets],
                                                self._data.nominal_speed)
            levels = (None if self._plan_levels is None
                      else self._plan_levels(trajectory.waypoints))
        except InputError as error:
            if self.route_mode:
                self._refuse_route_plan(error)
            else:
                self.get_logger().error(f'plan refused: {error}')
            return
        if not self.route_mode:
            planned = self._data.trajectories[self._robot]
            if (planned.waypoints.shape != trajectory.waypoints.shape
                    or not np.allclose(planned.waypoints, trajectory.waypoints, atol=1e-6)):
                self.get_logger().warning('plan differs from the delays-file trajectory of '
                                          f'{self._robot}: the forbidden windows do not cover '
                                          'it')
        self._controller.set_reference(trajectory, start_ns * 1e-9, levels)
        self._plan_key = key
        self._departed_ns = None
        self._reset_request()
        self.get_logger().info(f'plan received: start {start_ns * 1e-9:.3f} s, '
                               f'{trajectory.segment_count} segments, '
                               f'{trajectory.duration:.3f} s')
        self._check_clock(start_ns)
        self._publish_status(WAITING, None)

    def _check_clock(self, start_ns: int) -> None:
        """Warn once when a plan start is more than an hour from the node clock."""
        self._warn_clock(plan_clock_mismatch(start_ns, self.get_clock().now().nanoseconds,
                                             self._clock_source))

    def _warn_clock(self, warning: Optional[str]) -> None:
        """Log the first clock mismatch of this process (either kind); later ones not."""
        if warning is None or self._clock_warned:
            return
        self._clock_warned = True
        self.get_logger().warning(warning)

    def _schedule_topic(self) -> str:
        """Return the coordinator's ``schedule`` topic: the parent namespace's."""
        parent = self.get_namespace().rstrip('/').rsplit('/', 1)[0]
        return f'{parent}/schedule'

    def _on_schedule(self, msg: DiagnosticArray) -> None:
        """Take the coordinator's clock source from its ``/schedule`` (value ``clock``)."""
        clocks = [kv.value for status in msg.status for kv in status.values
                  if kv.key == 'clock' and status.name == self._robot]
        clocks = clocks or [kv.value for status in msg.status for kv in status.values
                            if kv.key == 'clock']
        if not clocks:
            return
        self.coordinator_clock = clocks[0][:32]
        self._warn_clock(source_clock_mismatch(self.coordinator_clock,
                                               self._clock_source))

    # ------------------------------------------------------------------ odometry

    def _odometry_problem(self, odometry: OdometryFields) -> Optional[tuple[str, str]]:
        """Return ``(kind, text)`` when the odometry cannot be used, else None."""
        found = self._odom_check.check(odometry[0], odometry[1])
        if found is not None:
            return found[0], f'stamp refused: {found[1]}'
        numbers = odometry[2:]
        if not all(math.isfinite(v) for v in numbers):
            return 'non_finite_pose', f'non-finite pose {[float(v) for v in numbers]}'
        return None

    def _on_odom_bytes(self, data: bytes) -> None:
        """Take a serialized nav_msgs/Odometry (the raw subscription of ``odom``)."""
        odometry = read_raw(
            data, odometry_from_cdr, Odometry, odometry_fields,
            lambda error: self.get_logger().error(f'odometry not readable ({error})',
                                                  throttle_duration_sec=5.0))
        if odometry is not None:
            self._on_odometry(odometry)

    def _on_odom(self, msg: Odometry) -> None:
        """Take a nav_msgs/Odometry message (as a typed subscription would hand it)."""
        self._on_odometry(odometry_fields(msg))

    def _on_odometry(self, odometry: OdometryFields) -> None:
        """Answer one odometry sample with exactly one command (the lockstep answer)."""
        self._odom_fresh = True
        if self._stale:
            self._stale = False
            self.get_logger().info('odometry resumed')
        if self._still_duplicate():
            self._publish_status(WAITING, None)
            return
        sec, nanosec, x, y, qx, qy, qz, qw = odometry
        problem = self._odometry_problem(odometry)
        if problem is not None:
            kind, text = problem
            if kind not in self._odom_warned:
                self._odom_warned.add(kind)
                self.get_logger().warning(f'bad odometry, not used (holding still): {text} '
                                          f'(further {kind} faults are not logged)')
            self._odom_fault = kind
            self._publish_zero(sec, nanosec)
            self._publish_status(STALE_ODOM, None)
            return
        if self._odom_fault:
            self.get_logger().info(f'valid odometry again after {self._odom_fault}')
            self._odom_fault = ''
        self._last_odom_ns = sec * 1_000_000_000 + nanosec
        t = self._last_odom_ns * 1e-9
        try:
            yaw = yaw_from_quaternion(qx, qy, qz, qw)
            output = self._controller.step(t, (x, y, yaw))
        except InputError as error:
            self.get_logger().error(f'bad odometry, holding still: {error}',
                                    throttle_duration_sec=5.0)
            self._publish_zero(sec, nanosec)
            return
        if self._controller.departed and self._departed_ns is None:
            self._departed_ns = self._last_odom_ns
        self._publish_command(output.v, output.w, sec, nanosec)
        if output.has_reference:
            self._error_pub.publish(self._error_wire.encode(sec, nanosec, *output.error))
            self._level_pub.publish(float64_to_cdr(output.tube_level))
        self._wheel_pub.publish(wheel_speeds_to_cdr(*output.motor_speeds))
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

    def _publish_command(self, v: float, w: float, sec: int, nanosec: int) -> None:
        if self._stamped:
            message = TwistStamped()
            message.header.stamp = TimeMsg(sec=sec, nanosec=nanosec)
            message.header.frame_id = f'{self._robot}/base_link'
            message.twist.linear.x = float(v)
            message.twist.angular.z = float(w)
            self._cmd_pub.publish(message)
        else:
            self._cmd_pub.publish(twist_to_cdr(v, w))

    def _publish_zero(self, sec: int, nanosec: int) -> None:
        self._publish_command(0.0, 0.0, sec, nanosec)

    def _publish_status(self, state: str, output: Optional[ControlOutput]) -> None:
        level = math.nan if output is None else output.tube_level
        lag = math.nan if output is None else output.progress_lag
        warn = state in (STALE_ODOM, MISSED_DEPARTURE) or level > 1.0
        severity = DiagnosticStatus.WARN if warn else DiagnosticStatus.OK
        message = state if not level > 1.0 else f'{state}, tube level above 1'
        extra: list[tuple[str, str]] = []
        if self._odom_fault and state == STALE_ODOM:
            severity = DiagnosticStatus.ERROR
            message = f'bad odometry ({self._odom_fault}): holding still'
            extra.append(('odom_fault', self._odom_fault))
        if self.duplicate_of is not None:
            severity = DiagnosticStatus.WARN
            message = ('duplicate tracker: another tracker drives this robot; '
                       'refusing to drive')
            extra.append(('duplicate_of', self.duplicate_of))
        departed = '' if self._departed_ns is None else format_nanoseconds(self._departed_ns)
        values = [
            ('state', state),
            ('tube_level', f'{level:.6g}'),
            ('progress_lag', f'{lag:.6g}'),
            ('segment', str(-1 if output is None else output.segment)),
            ('tau', f'{math.nan if output is None else output.tau:.6g}'),
            ('plan_start', self._plan_start()),
            ('incarnation', self.incarnation),
            ('departed_at', departed),
            ('born', str(self.born)),
            *extra,
        ]
        self._status_pub.publish(diagnostic_status_to_cdr(
            severity, self._robot, message, self._robot, values))
        self._last_state = state
        self._last_level = level
        self._last_tau = math.nan if output is None else output.tau
        if self._retry_after_status:
            # The status is out: a new call cannot overtake it any more.
            self._retry_after_status = False
            self._request_sent = False

    def _plan_start(self) -> str:
        """Return the granted start of the plan held (s, 9 decimals); empty without one."""
        if self._plan_key is None:
            return ''
        return format_nanoseconds(self._plan_key[0])

    # ------------------------------------------------------------------ diagnostics

    def _health(self) -> list[tuple[str, str, Health]]:
        """Return this tracker's /diagnostics statuses: tracking and clock."""
        now_ns = self.get_clock().now().nanoseconds
        age = (math.nan if self._last_odom_ns is None
               else (now_ns - self._last_odom_ns) * 1e-9)
        tau = self._last_tau
        tracking = TrackerCondition(
            state=self._last_state or WAITING, tube_level=self._last_level,
            tube_schedule=(self._controller.level_at(tau) if math.isfinite(tau)
                           else math.nan),
            odom_age=age, odom_timeout=self._odom_timeout, odom_stale=self._stale,
            odom_fault=self._odom_fault, duplicate_of=self.duplicate_of or '',
            plan_start=self._plan_start(), incarnation=self.incarnation)
        start_ns = None if self._plan_key is None else self._plan_key[0]
        return [('tracking', self._robot, tracker_health(tracking)),
                ('clock', self._robot, clock_health(
                    self._clock_source, self.coordinator_clock, start_ns, now_ns))]

    def diagnostics_message(self) -> DiagnosticArray:
        """Build this tracker's /diagnostics array (tracking, clock)."""
        return self._diagnostics.message()

    def publish_diagnostics(self) -> None:
        """Publish /diagnostics and repeat the claim (steady-clock timer, 1 Hz)."""
        self._diagnostics.publish()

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
            if not self._still_duplicate():
                self._publish_zero(*now.seconds_nanoseconds())
            self._publish_status(STALE_ODOM, None)
        if self._request_wanted and not self._request_sent:
            self._request_start()

    # ------------------------------------------------------------------ request_start

    def _reset_request(self) -> None:
        self._request_wanted = False
        self._request_sent = False
        self._retry_after_status = False
        self._request_future = None

    def _request_start(self) -> None:
        """
        Call ``request_start`` unless a call is in flight, answered, or this is a newcomer.

        ``_request_sent`` stays set from the call until a new plan arrives, except after a
        refusal of :data:`RETRY_REFUSALS`, where the next :meth:`_publish_status` clears it
        (the control step and the watchdog call this method after publishing).
        """
        self._request_wanted = True
        if self._request_sent or self._still_duplicate():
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
            if refusal_kind(message) in RETRY_REFUSALS:
                self._retry_after_status = True
                self.get_logger().warning(f'request_start refused: {message}; asking again '
                                          'after the next status', throttle_duration_sec=5.0)
            else:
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
