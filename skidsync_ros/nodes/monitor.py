"""
Monitor node: pairwise distances, the safety stop, the departure hold and RViz markers.

Node ``monitor``. It reads the delays file with the package's loader
(:func:`skidsync_ros.nodes.runtime.delays_from_node`: the ``delays_file`` parameter, or the
``--params-file DELAYS.yaml`` of the command line, which must then agree with what rcl
parsed) for the robot names, gamma, the safety distance 2 gamma (eq. 33), the tube's xy
shape and the tube-level schedules.

Parameters (all declared with descriptors and range-checked at start-up and at run time;
an unknown override is refused at start-up with the nearest known name, exit status 2):

- ``delays_file`` (string, read-only): the delays file; empty: the ``--params-file``.

- ``marker_period`` (s, > 0, default 0.5): period of ``/markers`` on the node clock.
- ``path_spacing`` (m, > 0, default 0.05): a driven-path point is kept once the robot is
  that far from the last kept point.
- ``path_max_points`` (integer >= 2, default 5000): longest driven path per robot; older
  points are thinned beyond it.
- ``safety_stop`` (bool, default true): command zero velocity to the robots an alarm
  involves; false: alarm and hold only (advisory mode).
- ``stop_scope`` (``neighbors`` or ``component``, default ``neighbors``): the robots that
  "could meet" a faulty robot: those sharing a forbidden window with it, or its whole
  connected component of such pairs (:mod:`skidsync_ros.core.online.safety`).
- ``tube_level_limit`` (>= 1, default 1.0): the tube level above which a departed robot
  is in ``tube_violation``. 1 is the guarantee itself; the published level is that of the
  *measured* state, which odometry noise can push slightly above the true one.
- ``input_timeout`` (s, > 0, default 1.0): a robot whose ``tracker_status`` (or ``pose``)
  stops for that long on the node clock, after it was heard once, is a fault.
- ``cmd_vel_stamped`` (bool, default false, read-only): zero commands as
  geometry_msgs/TwistStamped instead of Twist (match the trackers).

Topics (relative names, so that a fleet runs under a namespace: in the root namespace
``distances`` is ``/distances``; ``/clock`` and ``/diagnostics`` are global):

- subscribes ``<robot>/pose`` (geometry_msgs/PoseStamped, the true pose, frame ``map``),
  ``<robot>/plan`` (nav_msgs/Path, TRANSIENT_LOCAL), ``<robot>/tube_level``
  (std_msgs/Float64) and ``<robot>/tracker_status`` (diagnostic_msgs/DiagnosticStatus)
  for every robot of the delays file. A pose with a non-finite position or a negative or
  malformed stamp is ignored with one warning per robot and kind; so is, once, a pose
  older than the robot's latest. Of two trackers reporting on one ``tracker_status``
  (``incarnation``), the first heard is listened to, the other ignored with one warning
  (:class:`skidsync_ros.core.online.safety.TrackerBinding`);
- publishes ``distances`` (std_msgs/Float64MultiArray) and ``min_distance``
  (std_msgs/Float64) once per pose round. The monitor keeps every robot's latest pose
  and its header stamp; a round is complete when every robot's latest stamp is the same
  and newer than the last round's, so the distances are always between poses of the same
  instant (:class:`skidsync_ros.core.online.monitoring.SameInstantRounds`). A pose older than the
  robot's latest one, or not newer than the last round, is ignored (also for the markers,
  the driven path and the ``pose_stale`` watchdog); an instant of which some robot's pose
  is lost has no round. In the simulation all robots publish one pose per control period
  with the same stamp, so there is one round per period. ``/distances`` has one entry per
  unordered pair, in the order of the delays file's ``robots`` list (robot1-robot2,
  robot1-robot3, robot2-robot3, ...). ``layout.dim[0].label`` lists the pair labels
  ``robotA-robotB`` joined by ``,``; ``layout.dim[0].size`` and ``stride`` are the number
  of pairs. ``min_distance`` is their minimum (+inf for a single robot);
- logs one warning when a pair's distance drops below the safety distance and one info
  line when it recovers;
- publishes ``markers`` (visualization_msgs/MarkerArray, frame ``map``): a DELETEALL,
  then per robot the footprint (cylinder of radius gamma, namespace ``footprint``), the
  tube ellipse around its current reference point (``tube``: the shape
  ``world_shape(c(tau) * Q_xy, theta_seg)``, tau taken from the plan and the node clock),
  the planned path (``planned``) and the decimated driven path (``driven``);
- publishes ``safety_alarm`` (diagnostic_msgs/DiagnosticStatus, reliable, TRANSIENT_LOCAL,
  depth 1; name ``skidsync_safety``): level ERROR with the values of
  :func:`skidsync_ros.core.online.safety.alarm_values` whenever the set of faults, stopped or held
  robots changes, and level OK (message ``ok``) at start-up and when the faults clear;
- publishes ``departure_hold`` (std_msgs/String, latched): the comma-separated robots
  that must not depart (empty: none), on every change;
- publishes ``<robot>/safety_stop`` (std_msgs/Bool, latched) for every robot once per
  sampling period (a heartbeat: a mux lock with a timeout stops the robot when the monitor
  dies), true while the robot is stopped;
- while ``safety_stop`` is true, publishes zero ``<robot>/cmd_vel`` to every stopped robot
  once per sampling period (the delays file's ``sampling_time`` on the node clock) and at
  once when a stop begins;
- publishes ``/diagnostics`` (diagnostic_msgs/DiagnosticArray,
  :mod:`skidsync_ros.nodes.diagnostics`) once per second of the steady clock, status
  ``<node>: safety``: the minimum distance of the latest round against the safety distance
  2 gamma, the alarm reasons, the stopped and held robots; ERROR on an alarm or below 2
  gamma, WARN before the first complete round
  (:func:`skidsync_ros.core.online.health.monitor_health`).

``/clock`` is guarded (:func:`skidsync_ros.nodes.runtime.guard_clock`): a negative,
malformed or backward ``/clock`` is dropped with one warning.

The safety decisions are :class:`skidsync_ros.core.online.safety.SafetySupervisor`'s; the
guarantees and their limits are in ``docs/safety.md``.
"""

from __future__ import annotations

import math
from typing import Any, Optional

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, PoseStamped, Twist, TwistStamped
from nav_msgs.msg import Path
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import (
    Bool, ColorRGBA, Float64, Float64MultiArray, MultiArrayDimension, String)
from visualization_msgs.msg import Marker, MarkerArray

from skidsync_ros.core.online.control import trajectory_from_stamps
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.io.schema import SchemaReader
from skidsync_ros.core.online.health import Health, monitor_health, MonitorCondition
from skidsync_ros.core.online.monitoring import (PathDecimator, SameInstantRounds,
                                                 ViolationTracker, footprint_radius,
                                                 minimum_distance, pairwise_distances,
                                                 tube_ellipse)
from skidsync_ros.core.online.safety import (alarm_message, alarm_values, parse_tracker_status,
                                             SafetyDecision, SafetySupervisor, SCOPES,
                                             TrackerBinding)
from skidsync_ros.core.common.trajectory import TimedTrajectory
from skidsync_ros.nodes.diagnostics import DiagnosticsPublisher
from skidsync_ros.nodes.params import declare_parameters, ParameterSpec
from skidsync_ros.nodes.rosconv import LATCHED, nanoseconds_from_stamp, yaw_from_orientation
from skidsync_ros.nodes.runtime import (
    DELAYS_FILE, DELAYS_KEYS, delays_from_node, guard_clock, refuse_unknown_parameters,
    run_node, StampCheck)

NODE_NAME = 'monitor'
SPECS = (
    ParameterSpec('marker_period', 0.5, 'Period of the markers topic on the node clock.',
                  'seconds, finite, > 0'),
    ParameterSpec('path_spacing', 0.05, 'A driven-path point is kept once the robot is this '
                  'far from the last kept point.', 'metres, finite, > 0'),
    ParameterSpec('path_max_points', 5000, 'Longest driven path per robot; older points are '
                  'thinned beyond it.', 'an integer >= 2', minimum=2),
    ParameterSpec('safety_stop', True, 'Command zero velocity to the robots an alarm involves; '
                  'false: alarm and departure hold only (advisory mode).'),
    ParameterSpec('stop_scope', 'neighbors', 'The robots that could meet a faulty robot: those '
                  'sharing a forbidden window with it, or its whole connected component.',
                  ', '.join(SCOPES)),
    ParameterSpec('input_timeout', 1.0, 'A robot whose tracker_status or pose stops for this '
                  'long on the node clock, after it was heard once, is a fault.',
                  'seconds, finite, > 0'),
    ParameterSpec('tube_level_limit', 1.0, 'Tube level above which a departed robot is in '
                  'tube_violation (1 is the guarantee itself).', 'finite, >= 1', minimum=1.0),
    ParameterSpec('cmd_vel_stamped', False, 'Zero commands as geometry_msgs/TwistStamped '
                  'instead of Twist (match the trackers).', read_only=True),
)
DEFAULTS: dict[str, Any] = {spec.name: spec.default for spec in SPECS}
KNOWN_PARAMETERS = (*DEFAULTS, DELAYS_FILE, *DELAYS_KEYS)
ALARM_NAME = 'skidsync_safety'
PALETTE = [(0.12, 0.47, 0.71), (0.84, 0.15, 0.16), (0.17, 0.63, 0.17), (1.0, 0.5, 0.05),
           (0.58, 0.40, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5)]


#: The checks of the monitor's own parameters (errors name the parameter: no file).
PARAMETERS = SchemaReader()


def check_parameter(name: str, value: Any) -> Any:
    """
    Validate one of the monitor's own parameters and return it with its proper type.

    The checks are :class:`~skidsync_ros.core.io.schema.SchemaReader`'s; other names pass
    unchecked.

    Raises
    ------
    InputError
        naming the parameter and the expected range.

    """
    if name in ('marker_period', 'path_spacing', 'input_timeout'):
        return PARAMETERS.number(value, name, positive=True, expected='a finite number > 0')
    if name == 'path_max_points':
        return PARAMETERS.integer(value, name, minimum=2)
    if name == 'tube_level_limit':
        return PARAMETERS.number(value, name, minimum=1.0, expected='a finite number >= 1')
    if name in ('safety_stop', 'cmd_vel_stamped'):
        return PARAMETERS.boolean(value, name)
    if name == 'stop_scope':
        return PARAMETERS.choice(value, name, SCOPES)
    return value


class _Plan:
    def __init__(self, trajectory: TimedTrajectory, start: float) -> None:
        self.trajectory = trajectory
        self.start = start


class MonitorNode(Node):
    """
    Distances between the robots' true positions, the safety stop, the hold, markers.

    Attributes read by tests and tools: ``rounds`` (number of complete pose rounds) and
    ``decision`` (the current :class:`~skidsync_ros.core.online.safety.SafetyDecision`).
    """

    def __init__(self, **kwargs: Any) -> None:
        """
        Declare and validate the parameters, wire the subscriptions and timers.

        Raises
        ------
        InputError
            a bad delays file or parameter (the message names it).

        """
        super().__init__(NODE_NAME, **kwargs)
        guard_clock(self)
        values = declare_parameters(self, SPECS)
        refuse_unknown_parameters(self, KNOWN_PARAMETERS)
        settings = {name: check_parameter(name, values[name]) for name in DEFAULTS}
        self._data = delays_from_node(self, kwargs.get('cli_args'))
        robots = self._data.robots
        # A mixed fleet: each robot's own footprint, each pair's gamma_i + gamma_j.
        self._radius = {robot: footprint_radius(self._data.gamma_of(robot))
                        for robot in robots}
        self._pairs = [(a, b) for i, a in enumerate(robots) for b in robots[i + 1:]]
        self._pair_limits = {f'{a}-{b}': self._data.pair_safety_distance(a, b)
                             for a, b in self._pairs}
        # One robot has no pair: its own 2 gamma stands for the (unused) bound.
        self._violations = ViolationTracker(self._pair_limits if self._pairs
                                            else 2.0 * self._data.gamma_of(robots[0]))
        self._supervisor = SafetySupervisor(self._data, settings['stop_scope'],
                                            settings['input_timeout'],
                                            settings['tube_level_limit'])
        self._stop_enabled: bool = settings['safety_stop']
        self._stamped: bool = settings['cmd_vel_stamped']
        self.decision = SafetyDecision()
        self._published_key: Optional[tuple[object, ...]] = None
        self._poses: dict[str, tuple[float, float, float]] = {}
        self._rounds: SameInstantRounds[tuple[float, float, float]] = SameInstantRounds(robots)
        self._plans: dict[str, Optional[_Plan]] = {robot: None for robot in robots}
        self._paths = {robot: PathDecimator(settings['path_spacing'],
                                            settings['path_max_points']) for robot in robots}
        self.rounds = 0
        self.min_distance = math.nan
        #: (distance, safety distance) of the last round's pair with the least margin: the
        #: health's figures (the closest pair and 2 gamma in a single-type fleet).
        self._tightest = (math.nan, self._violations.safety_distance)
        self._pose_checks = {robot: StampCheck() for robot in robots}
        self._pose_warned: set[tuple[str, str]] = set()
        self._binding = TrackerBinding(settings['input_timeout'])
        self._ignored_trackers: set[tuple[str, str]] = set()

        self._distances_pub = self.create_publisher(Float64MultiArray, 'distances', 10)
        self._min_pub = self.create_publisher(Float64, 'min_distance', 10)
        self._markers_pub = self.create_publisher(MarkerArray, 'markers', 10)
        self._alarm_pub = self.create_publisher(DiagnosticStatus, 'safety_alarm', LATCHED)
        self._hold_pub = self.create_publisher(String, 'departure_hold', LATCHED)
        self._stop_pubs = {robot: self.create_publisher(Bool, f'{robot}/safety_stop',
                                                        LATCHED) for robot in robots}
        self._cmd_pubs: dict[str, Any] = {}
        if self._stop_enabled:
            self._create_command_publishers()
        for robot in robots:
            self.create_subscription(PoseStamped, f'{robot}/pose',
                                     lambda msg, r=robot: self._on_pose(r, msg), 10)
            self.create_subscription(Path, f'{robot}/plan',
                                     lambda msg, r=robot: self._on_plan(r, msg), LATCHED)
            self.create_subscription(Float64, f'{robot}/tube_level',
                                     lambda msg, r=robot: self._on_tube_level(r, msg), 10)
            self.create_subscription(DiagnosticStatus, f'{robot}/tracker_status',
                                     lambda msg, r=robot: self._on_status(r, msg), 10)
        self._marker_timer = self.create_timer(settings['marker_period'], self._on_markers)
        self._safety_timer = self.create_timer(self._data.sampling_time, self._on_safety_tick)
        self._diagnostics = DiagnosticsPublisher(self, self._health)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)
        self._publish_decision(force=True)
        self._publish_stop_flags()
        mode = 'zero commands' if self._stop_enabled else 'advisory only (safety_stop false)'
        self.get_logger().info(f'monitoring {len(robots)} robots, safety distance '
                               f'{self._safety_text()}; safety stop: {mode}, '
                               f'scope {settings["stop_scope"]}')

    def _safety_text(self) -> str:
        """Say the safety distance: one number, or the range of a mixed fleet's pairs."""
        limits = sorted(set(self._pair_limits.values())) or [self._violations.safety_distance]
        if len(limits) == 1:
            return f'{limits[0]:.4f} m'
        return f'{limits[0]:.4f}-{limits[-1]:.4f} m (gamma_i + gamma_j per pair)'

    # ------------------------------------------------------------------ parameters

    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        for parameter in parameters:                 # read-only ones: refused by rclpy
            try:
                if parameter.name in DEFAULTS:
                    check_parameter(parameter.name, parameter.value)
            except InputError as error:
                return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _after_set_parameters(self, parameters: list[Parameter]) -> None:
        before = set(self._stopping())
        for parameter in parameters:
            if parameter.name == 'marker_period':
                self._marker_timer.cancel()
                self.destroy_timer(self._marker_timer)
                self._marker_timer = self.create_timer(float(parameter.value),
                                                       self._on_markers)
            elif parameter.name == 'path_spacing':
                for path in self._paths.values():
                    path.spacing = float(parameter.value)
            elif parameter.name == 'path_max_points':
                for path in self._paths.values():
                    path.max_points = int(parameter.value)
            elif parameter.name == 'safety_stop':
                self._stop_enabled = bool(parameter.value)
                if self._stop_enabled:
                    self._create_command_publishers()
                self.get_logger().warning(f'safety_stop set to {self._stop_enabled}')
            elif parameter.name == 'stop_scope':
                self._supervisor.scope = str(parameter.value)
            elif parameter.name == 'input_timeout':
                self._supervisor.input_timeout = float(parameter.value)
                self._binding.silence = float(parameter.value)
            elif parameter.name == 'tube_level_limit':
                self._supervisor.tube_level_limit = float(parameter.value)
        self._refresh(before)

    # ------------------------------------------------------------------ inputs

    def _on_plan(self, robot: str, msg: Path) -> None:
        if not msg.poses:
            self._plans[robot] = None
            return
        start_ns = nanoseconds_from_stamp(msg.header.stamp)
        try:
            if StampCheck.problem(msg.header.stamp.sec, msg.header.stamp.nanosec):
                raise InputError(f'expected a start time >= 0, got sec = '
                                 f'{msg.header.stamp.sec}', key='header.stamp')
            trajectory = trajectory_from_stamps(
                [(p.pose.position.x, p.pose.position.y) for p in msg.poses],
                [(nanoseconds_from_stamp(p.header.stamp) - start_ns) * 1e-9 for p in msg.poses])
        except InputError as error:
            self.get_logger().error(f'plan of {robot} ignored: {error}')
            return
        self._plans[robot] = _Plan(trajectory, start_ns * 1e-9)

    def _on_pose(self, robot: str, msg: PoseStamped) -> None:
        yaw = yaw_from_orientation(msg.pose.orientation)
        x, y = msg.pose.position.x, msg.pose.position.y
        problem = self._pose_problem(robot, msg, x, y, yaw)
        if problem is not None:
            kind, text = problem
            if (robot, kind) not in self._pose_warned:
                self._pose_warned.add((robot, kind))
                self.get_logger().warning(f'pose of {robot} ignored: {text} (further {kind} '
                                          f'poses of {robot} are ignored without a warning)')
            return
        if not self._rounds.add(robot, nanoseconds_from_stamp(msg.header.stamp), (x, y, yaw)):
            return                      # older than the robot's latest pose or the last round
        self._poses[robot] = (x, y, yaw)
        self._supervisor.note_pose(robot)
        self._paths[robot].add((x, y))
        instant = self._rounds.complete()
        if instant is not None:
            self._evaluate(instant * 1e-9)

    def _pose_problem(self, robot: str, msg: PoseStamped, x: float, y: float,
                      yaw: float) -> Optional[tuple[str, str]]:
        """Return ``(kind, text)`` for a pose that cannot be used, else None."""
        if not all(math.isfinite(v) for v in (x, y, yaw)):
            return 'non_finite', f'non-finite pose ({x}, {y}, yaw {yaw})'
        found = self._pose_checks[robot].check(msg.header.stamp.sec, msg.header.stamp.nanosec)
        if found is not None:
            return found[0], f'stamp refused: {found[1]}'
        return None

    def _on_tube_level(self, robot: str, msg: Float64) -> None:
        self._supervisor.update_tube_level(robot, float(msg.data))
        self._refresh()

    def _on_status(self, robot: str, msg: DiagnosticStatus) -> None:
        level = msg.level[0] if isinstance(msg.level, (bytes, bytearray)) else int(msg.level)
        values = {kv.key: kv.value for kv in msg.values}
        incarnation = values.get('incarnation', '')
        outcome = self._binding.accept(robot, incarnation,
                                       self.get_clock().now().nanoseconds * 1e-9)
        if outcome == TrackerBinding.IGNORED:
            if (robot, incarnation) not in self._ignored_trackers:
                self._ignored_trackers.add((robot, incarnation))
                self.get_logger().warning(
                    f'a second tracker reports for {robot} (incarnation {incarnation!r}, '
                    f'listening to {self._binding.bound(robot)!r}): its reports are ignored')
            return
        if outcome == TrackerBinding.REBOUND:
            self.get_logger().info(f'tracker of {robot} restarted: now listening to '
                                   f'incarnation {incarnation!r}')
        self._supervisor.update_status(robot, parse_tracker_status(level, values))
        self._refresh()

    # ------------------------------------------------------------------ distances

    def _evaluate(self, t: float) -> None:
        """Publish and check the distances of the round of instant ``t`` (s)."""
        labels, distances = pairwise_distances(self._rounds.poses(), self._data.robots)
        message = Float64MultiArray(data=[float(d) for d in distances])
        message.layout.dim = [MultiArrayDimension(label=','.join(labels), size=len(labels),
                                                  stride=len(labels))]
        self._distances_pub.publish(message)
        self.min_distance = minimum_distance(distances)
        if len(labels):
            self._tightest = self._violations.tightest(labels, distances)
        self._min_pub.publish(Float64(data=self.min_distance))
        self.rounds += 1
        self._supervisor.update_distances(self._pairs, distances)
        self._refresh()
        for event in self._violations.update(labels, distances, t):
            if event.began:
                self.get_logger().warning(
                    f'safety distance violated: {event.pair} at {event.distance:.4f} m < '
                    f'{self._violations.limit(event.pair):.4f} m (t = {t:.3f} s)')
            else:
                self.get_logger().info(
                    f'safety distance restored: {event.pair} at {event.distance:.4f} m '
                    f'(t = {t:.3f} s)')

    # ------------------------------------------------------------------ safety

    def _create_command_publishers(self) -> None:
        kind = TwistStamped if self._stamped else Twist
        for robot in self._data.robots:
            if robot not in self._cmd_pubs:
                self._cmd_pubs[robot] = self.create_publisher(kind, f'{robot}/cmd_vel', 10)

    def _stopping(self) -> tuple[str, ...]:
        return self.decision.stop if self._stop_enabled else ()

    def _on_safety_tick(self) -> None:
        """Once per sampling period: input silence, zero commands, the stop heartbeat."""
        self._supervisor.tick(self.get_clock().now().nanoseconds * 1e-9)
        self._refresh()
        self._send_zero(self._stopping())
        self._publish_stop_flags()

    def _refresh(self, before: Optional[set[str]] = None) -> None:
        """
        Recompute the decision; publish and log it when it changed.

        ``before`` is the set of robots stopped before (default: as of now); robots that
        are stopped now and were not get a zero command at once.
        """
        before = set(self._stopping()) if before is None else before
        self.decision = self._supervisor.decision()
        self._publish_decision()
        started = [robot for robot in self._stopping() if robot not in before]
        if started:
            self._send_zero(tuple(started))
        if set(self._stopping()) != before:
            self._publish_stop_flags()

    def _send_zero(self, robots: tuple[str, ...]) -> None:
        stamp = self.get_clock().now().to_msg()
        for robot in robots:
            if self._stamped:
                message = TwistStamped()
                message.header.stamp = stamp
                message.header.frame_id = f'{robot}/base_link'
                self._cmd_pubs[robot].publish(message)
            else:
                self._cmd_pubs[robot].publish(Twist())

    def _publish_stop_flags(self) -> None:
        stopping = set(self._stopping())
        for robot, publisher in self._stop_pubs.items():
            publisher.publish(Bool(data=robot in stopping))

    def _publish_decision(self, force: bool = False) -> None:
        decision = self.decision
        key = (decision.key, self._stop_enabled)
        if key == self._published_key and not force:
            return
        was_alarm = self._published_key is not None and bool(self._published_key[0][0])
        self._published_key = key
        status = DiagnosticStatus()
        status.level = DiagnosticStatus.ERROR if decision.alarm else DiagnosticStatus.OK
        status.name = ALARM_NAME
        status.message = alarm_message(decision)
        status.values = [KeyValue(key=k, value=v)
                         for k, v in alarm_values(decision, self._stop_enabled)]
        self._alarm_pub.publish(status)
        self._hold_pub.publish(String(data=','.join(decision.hold)))
        if decision.alarm:
            action = (f'stopping {",".join(decision.stop)}' if self._stop_enabled
                      else 'not stopping (safety_stop false)')
            self.get_logger().error(f'safety alarm: {status.message}; {action}; holding '
                                    f'{",".join(decision.hold) or "none"}')
        elif was_alarm:
            self.get_logger().info('safety alarm cleared')

    # ------------------------------------------------------------------ diagnostics

    def _health(self) -> list[tuple[str, str, Health]]:
        """Return the monitor's /diagnostics status: minimum distance and alarms."""
        decision = self.decision
        condition = MonitorCondition(
            min_distance=self._tightest[0], safety_distance=self._tightest[1],
            rounds=self.rounds, alarm=bool(decision.alarm),
            alarm_message=alarm_message(decision), reasons=tuple(decision.reasons),
            stopped=tuple(self._stopping()), held=tuple(decision.hold),
            safety_stop=self._stop_enabled)
        return [('safety', '', monitor_health(condition))]

    def diagnostics_message(self) -> DiagnosticArray:
        """Build the monitor's /diagnostics array (safety)."""
        return self._diagnostics.message()

    def publish_diagnostics(self) -> None:
        """Publish /diagnostics (steady-clock timer, 1 Hz)."""
        self._diagnostics.publish()

    # ------------------------------------------------------------------ markers

    def _marker(self, kind: int, namespace: str, index: int, colour: tuple[float, ...],
                alpha: float, stamp: Any) -> Marker:
        marker = Marker()
        marker.header.frame_id = 'map'
        marker.header.stamp = stamp
        marker.ns = namespace
        marker.id = index
        marker.type = kind
        marker.action = Marker.ADD
        marker.pose.orientation.w = 1.0
        marker.color = ColorRGBA(r=colour[0], g=colour[1], b=colour[2], a=alpha)
        return marker

    def _on_markers(self) -> None:
        now = self.get_clock().now()
        stamp = now.to_msg()
        t = now.nanoseconds * 1e-9
        clear = Marker()
        clear.header.frame_id = 'map'
        clear.header.stamp = stamp
        clear.action = Marker.DELETEALL
        markers = [clear]
        for index, robot in enumerate(self._data.robots):
            colour = PALETTE[index % len(PALETTE)]
            pose = self._poses.get(robot)
            if pose is not None:
                foot = self._marker(Marker.CYLINDER, 'footprint', index, colour, 0.3, stamp)
                foot.pose.position.x, foot.pose.position.y = pose[0], pose[1]
                foot.scale.x = foot.scale.y = 2.0 * self._radius[robot]
                foot.scale.z = 0.02
                markers.append(foot)
            plan = self._plans[robot]
            if plan is not None:
                tau = t - plan.start
                centre, heading, _ = plan.trajectory.reference_at(tau)
                level = self._data.level_at(robot, tau)
                tube = self._marker(Marker.LINE_STRIP, 'tube', index, colour, 0.9, stamp)
                tube.scale.x = 0.02
                tube.points = [Point(x=float(px), y=float(py)) for px, py in tube_ellipse(
                    self._data.tube_of(robot).xy_shape, level, heading, centre)]
                markers.append(tube)
                planned = self._marker(Marker.LINE_STRIP, 'planned', index, colour, 0.5,
                                       stamp)
                planned.scale.x = 0.015
                planned.points = [Point(x=float(px), y=float(py))
                                  for px, py in plan.trajectory.waypoints]
                markers.append(planned)
            points = self._paths[robot].points
            if len(points) >= 2:
                driven = self._marker(Marker.LINE_STRIP, 'driven', index, colour, 1.0, stamp)
                driven.scale.x = 0.03
                driven.points = [Point(x=px, y=py) for px, py in points]
                markers.append(driven)
        self._markers_pub.publish(MarkerArray(markers=markers))


def main(args: list[str] | None = None) -> None:
    """Run the monitor; bad parameters log one error line and exit with status 2."""
    run_node(NODE_NAME, MonitorNode, args)


if __name__ == '__main__':
    main()
