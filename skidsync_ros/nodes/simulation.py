"""
The fleet simulator node: publishes /clock, noisy odometry and true poses of every robot.

Node name ``simulation``. It runs on wall time (``use_sim_time`` is forced to false) and is
the source of ``/clock`` for every other node. The physics (skid-steer kinematics with
sliding coefficients, eqs. 1-5, slip areas, control-chain delay, odometry noise) is
:class:`skidsync_ros.core.sim.physics.FleetSimulator`; this module only reads parameters,
converts messages (:mod:`skidsync_ros.nodes.rosconv`) and paces the simulation. Why it
paces and starts as it does: ``docs/simulation.md``.

Contract:

* every control period Ts (the delays file's ``sampling_time``) it publishes ``/clock``,
  then per robot ``<robot>/odom`` (nav_msgs/Odometry, noisy) and ``<robot>/pose``
  (geometry_msgs/PoseStamped, true pose, frame ``map``), all with the same stamp; it
  subscribes to ``<robot>/cmd_vel`` (Twist, or TwistStamped with ``cmd_vel_stamped``),
  ``<robot>/safety_stop`` (std_msgs/Bool, latched: zero velocity while true) and
  ``lockstep_ack`` (std_msgs/Header). Names are relative (a fleet runs under a
  namespace); ``/clock`` is absolute.
* ``pacing:=lockstep``: the step from t_k to t_k+1 waits for one cmd_vel of every running
  or discovered tracker and a ``lockstep_ack`` stamped t_k of every
  ``lockstep_participants`` name; a silent one is dropped after ``lockstep_timeout`` wall
  seconds. A command answering step k takes effect at t_k + tau_k (seeded): same seed,
  same poses. ``pacing:=realtime``: one step every Ts / ``real_time_factor`` wall seconds
  (not reproducible).
* before the first step it waits up to ``startup_wait`` wall seconds for a tracker of every
  robot, a ``lockstep_ack`` publisher (with participants) and ``clock_subscribers`` /
  ``pose_subscribers`` matched subscriptions; with ``end_time > 0`` it stops after the
  first step at or after ``end_time``.

Parameters (:data:`SPECS` and :data:`NAME_LISTS`, each declared read-only with a
descriptor): ``scenario_file`` (required), the delays file (``delays_file``, a path, or
the ``--params-file`` of the command line; read by
:func:`~skidsync_ros.nodes.runtime.delays_from_node`), ``seed``, ``pacing``,
``real_time_factor``, ``physics_step``, ``slip_mode``, ``delay_mode``, ``cmd_vel_stamped``,
``lockstep_participants``, ``lockstep_timeout``, ``startup_wait``, ``clock_subscribers``,
``pose_subscribers``, ``end_time``, ``robot_subset`` (the robots to simulate) and
``executor`` (``auto``, ``events``, ``single``). They are validated by
:func:`parse_simulation_parameters` with :class:`~skidsync_ros.core.io.schema.SchemaReader`
into the frozen :class:`SimulationConfig`. An override that names no parameter is refused
naming the nearest known one; bad parameters log one error line and exit with status 2;
SIGINT and SIGTERM stop the node with status 0
(:func:`~skidsync_ros.nodes.runtime.run_node`).
"""

from __future__ import annotations

from dataclasses import dataclass
import math
import time
from typing import Any, Optional

from geometry_msgs.msg import PoseStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Bool, Header

from skidsync_ros.core.io.delays import DelaysData, parse_delays
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.sim.physics import DELAY_MODES, FleetSimulator, SLIP_MODES
from skidsync_ros.core.io.scenario import load_scenario, Scenario
from skidsync_ros.core.io.schema import SchemaReader
from skidsync_ros.nodes.params import declare_parameters, ParameterSpec
from skidsync_ros.nodes.wire import (clock_to_cdr, OdometryWire, PoseWire, read_raw,
                                     twist_from_cdr)
from skidsync_ros.nodes.rosconv import LATCHED, nanoseconds_from_stamp, stamp_from_nanoseconds
# make_executor is re-exported: benchmarks and tools build the same executor as main.
from skidsync_ros.nodes.runtime import (  # noqa: F401
    DELAYS_FILE, DELAYS_KEYS, delays_from_node, events_executor_class, make_executor,
    refuse_unknown_parameters, ROS_PARAMETERS, run_node)

NODE_NAME = 'simulation'
PACINGS = ('lockstep', 'realtime')
#: Executors that ``main`` can spin the node with.
EXECUTORS = ('auto', 'events', 'single')

#: The node's scalar parameters. All read-only (see the module docstring). Exclusive bounds
#: and finiteness are checked by :func:`parse_simulation_parameters` (rclpy ranges are
#: inclusive).
SPECS = (
    ParameterSpec('scenario_file', '', 'The scenario YAML file the delays file was computed '
                  'from: robots, slip areas, control-chain delays, odometry noise.',
                  'a readable scenario file (required)', read_only=True),
    ParameterSpec('seed', 0, 'Seed of every random process of the simulation (slip '
                  'variation, control-chain delays, odometry noise): same seed, same run in '
                  'lockstep.', 'an integer >= 0', minimum=0, read_only=True),
    ParameterSpec('pacing', 'lockstep', 'lockstep: a step when every tracker and '
                  'participant has answered (reproducible, as fast as they answer); '
                  'realtime: one step per Ts / real_time_factor wall seconds.',
                  'one of ' + ', '.join(PACINGS), read_only=True),
    ParameterSpec('real_time_factor', 1.0, 'With pacing realtime: sim seconds per wall '
                  'second.', 'finite, > 0', read_only=True),
    ParameterSpec('physics_step', 0.01, 'Integration step of the skid-steer model (eqs. '
                  '1-5), seconds.', 'seconds, finite, > 0, <= the sampling time',
                  read_only=True),
    ParameterSpec('slip_mode', 'random', 'Sliding coefficients within each slip area\'s '
                  'band: random (time-varying, seeded) or extreme (the band\'s corners).',
                  'one of ' + ', '.join(SLIP_MODES), read_only=True),
    ParameterSpec('delay_mode', 'random', 'Control-chain delay of each command: random '
                  '(seeded, within the scenario\'s bound) or max (always the bound).',
                  'one of ' + ', '.join(DELAY_MODES), read_only=True),
    ParameterSpec('cmd_vel_stamped', False, 'Subscribe to geometry_msgs/TwistStamped '
                  'commands instead of geometry_msgs/Twist.', read_only=True),
    ParameterSpec('lockstep_timeout', 2.0, 'With pacing lockstep: a tracker or participant '
                  'silent for this many wall seconds is no longer waited for (one warning).',
                  'seconds, finite, > 0', read_only=True),
    ParameterSpec('startup_wait', 10.0, 'Wall seconds to wait before the first step for a '
                  'tracker of every robot (and a lockstep_ack publisher with participants).',
                  'seconds, finite, >= 0', minimum=0.0, read_only=True),
    ParameterSpec('clock_subscribers', 0, 'Before the first step, wait (up to startup_wait) '
                  'until /clock has matched this many subscriptions, so that none misses '
                  'the first steps to DDS discovery.', 'an integer >= 0', minimum=0,
                  read_only=True),
    ParameterSpec('pose_subscribers', 0, 'Before the first step, wait (up to startup_wait) '
                  'until every <robot>/pose has matched this many subscriptions (a '
                  'monitor, a recorder), so that none misses the first steps.',
                  'an integer >= 0', minimum=0, read_only=True),
    ParameterSpec('end_time', 0.0, 'Sim time (s) of the last step; the node then exits '
                  'with status 0. 0: run until stopped.', 'seconds, finite, >= 0',
                  minimum=0.0, read_only=True),
    ParameterSpec('executor', 'auto', 'Executor of main: auto (the EventsExecutor where '
                  'this rclpy has it, else single), events or single.',
                  'one of ' + ', '.join(EXECUTORS), read_only=True),
)
#: The node's list parameters (string arrays; unset: empty): name -> (description,
#: constraints). Read-only like :data:`SPECS`.
NAME_LISTS = {
    'lockstep_participants': (
        'Nodes (the frame_id of their lockstep_ack) that must acknowledge every step '
        'before the next one, with pacing lockstep.', 'unique non-empty names'),
    'robot_subset': (
        'The robots to simulate (default: every robot of the delays file).',
        'unique robots of the delays file'),
}
#: Every parameter name the node accepts (the delays file's keys included).
KNOWN_PARAMETERS = (*(spec.name for spec in SPECS), *NAME_LISTS, DELAYS_FILE, *DELAYS_KEYS)

#: Wall period of the housekeeping timer (startup checks, lockstep timeouts), seconds.
_HOUSEKEEPING_PERIOD = 0.05
#: Wall period between steps when the lockstep has nobody to wait for, seconds.
_FREE_RUN_PERIOD = 1e-4


@dataclass(frozen=True)
class SimulationConfig:
    """The validated parameters of the simulation node."""

    scenario: Scenario
    delays: DelaysData
    robots: tuple[str, ...]
    seed: int
    pacing: str
    real_time_factor: float
    physics_step: float
    slip_mode: str
    delay_mode: str
    cmd_vel_stamped: bool
    lockstep_participants: tuple[str, ...]
    lockstep_timeout: float
    startup_wait: float
    clock_subscribers: int
    pose_subscribers: int
    end_time: float
    executor: str


_DEFAULTS: dict[str, Any] = {spec.name: spec.default for spec in SPECS}
_DEFAULTS.update({name: None for name in NAME_LISTS})


def parse_simulation_parameters(values: dict[str, Any],
                                delays: Optional[DelaysData] = None) -> SimulationConfig:
    """
    Validate the node's parameters (plain values) and load the scenario.

    ``values`` holds this node's own parameters (missing ones take their defaults) and,
    unless ``delays`` is given (the node reads it with ``delays_from_node``), the delays
    file's parameters (rclpy's dotted names).

    Raises
    ------
    InputError
        naming the parameter and what was expected.

    """
    own = {key: values.get(key, default) for key, default in _DEFAULTS.items()}
    check = SchemaReader()
    scenario_file = own['scenario_file']
    if not isinstance(scenario_file, str) or not scenario_file:
        raise InputError('expected the path of the scenario YAML file', key='scenario_file')
    seed, clock_subscribers, pose_subscribers = (
        check.integer(own[key], key, minimum=0)
        for key in ('seed', 'clock_subscribers', 'pose_subscribers'))
    stamped = check.boolean(own['cmd_vel_stamped'], 'cmd_vel_stamped')
    if delays is None:
        delay_values = {key: value for key, value in values.items()
                        if key not in _DEFAULTS and key not in ROS_PARAMETERS
                        and key != DELAYS_FILE and not key.startswith('qos_overrides.')}
        delays = parse_delays(delay_values, file='<parameters>')
    subset = check.names(own['robot_subset'], 'robot_subset')
    for name in subset:
        if name not in delays.robots:
            raise InputError(f'robot {name!r} is not in the delays file (robots: '
                             f'{", ".join(delays.robots)})', key='robot_subset', robot=name)
    physics_step = check.number(own['physics_step'], 'physics_step', positive=True)
    if physics_step > delays.sampling_time:
        raise InputError(f'expected a physics step <= the sampling time '
                         f'{delays.sampling_time:g} s, got {physics_step:g}',
                         key='physics_step')
    config = SimulationConfig(
        scenario=load_scenario(scenario_file),
        delays=delays,
        robots=subset or tuple(delays.robots),
        seed=seed,
        pacing=check.choice(own['pacing'], 'pacing', PACINGS),
        real_time_factor=check.number(own['real_time_factor'], 'real_time_factor',
                                      positive=True),
        physics_step=physics_step,
        slip_mode=check.choice(own['slip_mode'], 'slip_mode', SLIP_MODES),
        delay_mode=check.choice(own['delay_mode'], 'delay_mode', DELAY_MODES),
        cmd_vel_stamped=stamped,
        lockstep_participants=check.names(own['lockstep_participants'],
                                          'lockstep_participants'),
        lockstep_timeout=check.number(own['lockstep_timeout'], 'lockstep_timeout',
                                      positive=True),
        startup_wait=check.number(own['startup_wait'], 'startup_wait', nonnegative=True),
        clock_subscribers=clock_subscribers,
        pose_subscribers=pose_subscribers,
        end_time=check.number(own['end_time'], 'end_time', nonnegative=True),
        executor=check.choice(own['executor'], 'executor', EXECUTORS),
    )
    if config.executor == 'events' and events_executor_class() is None:
        raise InputError('this rclpy has no rclpy.experimental.EventsExecutor; use auto or '
                         'single', key='executor')
    return config


class Simulation(Node):
    """
    The ``simulation`` node (see the module docstring).

    Attributes read by tests and tools: ``simulator`` (the physics), ``step`` (index k of
    the last published step), ``sim_time_ns``, ``started``, ``finished`` and
    ``not_running`` (names marked not running: robots and ``participant:<name>``).
    """

    def __init__(self, **kwargs: Any) -> None:
        """
        Read and validate the parameters, build the physics and the interfaces.

        Raises
        ------
        InputError
            a bad parameter or scenario file.

        """
        super().__init__(NODE_NAME, **kwargs)
        if self.get_parameter('use_sim_time').value:
            self.get_logger().warning('use_sim_time is ignored: the simulation publishes '
                                      '/clock and runs on wall time')
            self.set_parameters([Parameter('use_sim_time', value=False)])
        values = declare_parameters(self, SPECS)
        values.update(self._declare_name_lists())
        refuse_unknown_parameters(self, KNOWN_PARAMETERS)
        delays = delays_from_node(self, kwargs.get('cli_args'))
        self.config = parse_simulation_parameters(values, delays)
        config = self.config
        if config.scenario.digest and config.delays.scenario_digest not in (
                config.scenario.digest, ''):
            self.get_logger().warning(
                f'the delays file was computed for scenario digest '
                f'{config.delays.scenario_digest[:12]}, not for {config.scenario.source} '
                f'({config.scenario.digest[:12]}); the guarantees may not hold')
        if abs(config.scenario.sampling_time - config.delays.sampling_time) > 1e-12:
            self.get_logger().warning(
                f'the scenario sampling time {config.scenario.sampling_time:g} s '
                f'differs from the delays file\'s {config.delays.sampling_time:g} s; '
                'publishing at the delays file\'s')
        self.simulator = FleetSimulator(
            config.scenario, config.delays.trajectories, config.seed,
            slip_mode=config.slip_mode, delay_mode=config.delay_mode,
            physics_step=config.physics_step, robots=config.robots)
        self.period_ns = int(round(config.delays.sampling_time * 1e9))
        self.step = -1
        self.sim_time_ns = 0
        self.started = False
        self.finished = False
        self.not_running: set[str] = set()
        self._running: set[str] = set()
        self._expected: set[str] = set()
        self._answered: set[str] = set()
        self._acked: set[str] = set()
        self._published_at = 0.0
        self._created_at = time.monotonic()

        # No default QoS event handlers (two per topic): the executor rebuilds its wait set at
        # every wake-up, which dominates the lockstep cost; the peers' own default handlers
        # still report incompatible QoS.
        quiet = PublisherEventCallbacks(use_default_callbacks=False)
        quiet_sub = SubscriptionEventCallbacks(use_default_callbacks=False)
        # /clock is absolute: every node reads its sim time there (remap it per fleet).
        self._clock_pub = self.create_publisher(Clock, '/clock', 10, event_callbacks=quiet)
        self._odom_pub: dict[str, Any] = {}
        self._pose_pub: dict[str, Any] = {}
        self._cmd_sub: dict[str, Any] = {}
        self._stop_sub: dict[str, Any] = {}
        #: Robots under the monitor's safety stop (zero velocity whatever cmd_vel says).
        self.safety_stopped: set[str] = set()
        #: Each robot's odometry and pose as serialized CDR templates (see :class:`OdometryWire`):
        #: publishing bytes skips the conversion of the message objects, which dominated
        #: the node's cost per step (docs/benchmarks.md, lockstep).
        self._odom_wire: dict[str, OdometryWire] = {}
        self._pose_wire = PoseWire('map')
        cmd_type = TwistStamped if config.cmd_vel_stamped else Twist
        for robot in config.robots:
            self._odom_pub[robot] = self.create_publisher(
                Odometry, f'{robot}/odom', 10, event_callbacks=quiet)
            self._pose_pub[robot] = self.create_publisher(
                PoseStamped, f'{robot}/pose', 10, event_callbacks=quiet)
            kind = (config.scenario.robot_type_of(robot) if config.scenario.mixed
                    else config.scenario)             # a mixed fleet: the robot's own type
            self._odom_wire[robot] = OdometryWire(
                f'{robot}/odom', f'{robot}/base_link',
                odometry_covariance(kind.control.noise_xy, kind.control.noise_theta))
            if config.cmd_vel_stamped:
                callback = (lambda msg, name=robot: self._on_cmd_vel(name, msg))
            else:   # serialized Twist: decoded here, without building a message object
                callback = (lambda data, name=robot: self._on_cmd_vel_bytes(name, data))
            self._cmd_sub[robot] = self.create_subscription(
                cmd_type, f'{robot}/cmd_vel', callback, 10, event_callbacks=quiet_sub,
                raw=not config.cmd_vel_stamped)
            # The monitor's safety stop (docs/safety.md): while it stands the robot's
            # actuator takes zero velocity whatever cmd_vel says, as a driver mux would.
            self._stop_sub[robot] = self.create_subscription(
                Bool, f'{robot}/safety_stop',
                lambda msg, name=robot: self._on_safety_stop(name, msg), LATCHED)
        self._ack_sub = self.create_subscription(Header, 'lockstep_ack', self._on_ack, 10,
                                                 event_callbacks=quiet_sub)
        # Free running (nobody to wait for): one step per tick of this timer, so that the
        # executor still delivers the other callbacks between steps. A timer, not a guard
        # condition, because rclpy's EventsExecutor does not support guard conditions.
        self._free_run = self.create_timer(_FREE_RUN_PERIOD, self._advance_if_ready)
        self._free_run.cancel()
        self._housekeeping = self.create_timer(_HOUSEKEEPING_PERIOD, self._on_housekeeping)
        self._pacer: Optional[Any] = None
        self.get_logger().info(
            f'simulating {", ".join(config.robots)}: pacing {config.pacing}, seed '
            f'{config.seed}, slip {config.slip_mode}, delay {config.delay_mode}, Ts '
            f'{config.delays.sampling_time:g} s, waiting up to {config.startup_wait:g} s '
            'for trackers')

    def _declare_name_lists(self) -> dict[str, tuple[str, ...]]:
        """Declare :data:`NAME_LISTS` (string arrays, read-only); return their values."""
        values: dict[str, Any] = {}
        for name, (description, constraints) in NAME_LISTS.items():
            descriptor = ParameterDescriptor(
                name=name, type=ParameterType.PARAMETER_STRING_ARRAY,
                description=description, additional_constraints=constraints,
                read_only=True)
            try:
                values[name] = self.declare_parameter(
                    name, Parameter.Type.STRING_ARRAY, descriptor).value
            except InvalidParameterTypeException:
                given = self._parameter_overrides[name].value
                raise InputError(f'expected a list of names ([a, b]), got {given!r}',
                                 key=name) from None
        return values

    # ---------------------------------------------------------------- inputs

    def _on_cmd_vel(self, robot: str, msg: Twist | TwistStamped) -> None:
        twist = msg.twist if isinstance(msg, TwistStamped) else msg
        stale = (isinstance(msg, TwistStamped)
                 and nanoseconds_from_stamp(msg.header.stamp) < self.sim_time_ns)
        self._on_command(robot, float(twist.linear.x), float(twist.angular.z), stale)

    def _on_cmd_vel_bytes(self, robot: str, data: bytes) -> None:
        """Take a serialized geometry_msgs/Twist (the raw subscription of cmd_vel)."""
        velocity = read_raw(
            data, twist_from_cdr, Twist,
            lambda twist: (float(twist.linear.x), float(twist.angular.z)),
            lambda error: self.get_logger().error(f'{robot}: cmd_vel not readable ({error})',
                                                  throttle_duration_sec=5.0))
        if velocity is not None:
            self._on_command(robot, velocity[0], velocity[1], False)

    def _on_command(self, robot: str, v: float, w: float, stale: bool) -> None:
        """Apply one tracker answer [v, w]; ``stale``: a stamp before the current step."""
        if self.finished:
            return
        if robot in self.safety_stopped:
            v, w = 0.0, 0.0
        if math.isfinite(v) and math.isfinite(w):
            self.simulator.command(robot, v, w)
        else:   # still an answer (the tracker runs), but not a command the robot can take
            self.get_logger().error(f'{robot}: ignoring a non-finite cmd_vel ({v}, {w})',
                                    throttle_duration_sec=5.0)
        self._running.add(robot)
        if robot in self.not_running:
            self.not_running.discard(robot)
            self.get_logger().info(f'{robot}: its tracker answers again')
        if self.started and not stale:
            self._answered.add(robot)
            self._kick()

    def _on_safety_stop(self, robot: str, msg: Bool) -> None:
        if msg.data and robot not in self.safety_stopped:
            self.safety_stopped.add(robot)
            self.simulator.command(robot, 0.0, 0.0)
            self.get_logger().warn(f'{robot}: safety stop: actuator held at zero velocity')
        elif not msg.data and robot in self.safety_stopped:
            self.safety_stopped.discard(robot)
            self.get_logger().info(f'{robot}: safety stop released')

    def _on_ack(self, msg: Header) -> None:
        name = msg.frame_id
        if self.finished or name not in self.config.lockstep_participants:
            return
        if nanoseconds_from_stamp(msg.stamp) != self.sim_time_ns or not self.started:
            return
        self._acked.add(name)
        key = 'participant:' + name
        if key in self.not_running:
            self.not_running.discard(key)
            self.get_logger().info(f'lockstep participant {name!r} acknowledges again')
        self._kick()

    # ---------------------------------------------------------------- pacing

    def _discovered(self, robot: str) -> bool:
        # The monitor also publishes on cmd_vel (safety stop); only a tracker counts.
        topic = self._cmd_sub[robot].topic_name        # resolved: namespace and remaps
        trackers = [info for info in self.get_publishers_info_by_topic(topic)
                    if info.node_name != 'monitor']
        return self._odom_pub[robot].get_subscription_count() > 0 and bool(trackers)

    def waiting_for(self) -> list[str]:
        """Return what the current lockstep step still waits for (robots, participants)."""
        robots = sorted(self._expected - self._answered - self.not_running)
        participants = ['participant:' + name for name in self.config.lockstep_participants
                        if name not in self._acked
                        and 'participant:' + name not in self.not_running]
        return robots + participants

    def _ready(self) -> bool:
        """Tell whether the step is complete: :meth:`waiting_for` empty, without building it."""
        if not self.started or self.finished:
            return False
        if not self._expected <= self._answered | self.not_running:
            return False
        return all(name in self._acked or 'participant:' + name in self.not_running
                   for name in self.config.lockstep_participants)

    def _kick(self) -> None:
        """Advance at once when the step is complete (called from input callbacks)."""
        if self.config.pacing == 'lockstep' and self._ready():
            self._advance()

    def _advance_if_ready(self) -> None:
        self._free_run.cancel()
        if self._ready() and self.config.pacing == 'lockstep':
            self._advance()

    def _advance(self) -> None:
        """Integrate to the next control instant and publish it."""
        self.simulator.step_to((self.sim_time_ns + self.period_ns) * 1e-9)
        self._publish(self.sim_time_ns + self.period_ns)

    def _unmatched(self) -> list[str]:
        """Return the topics with fewer matched subscriptions than required for the start."""
        config = self.config
        publishers = [(self._clock_pub, config.clock_subscribers)] + [
            (self._pose_pub[robot], config.pose_subscribers) for robot in config.robots]
        return [f'{publisher.topic_name} ({publisher.get_subscription_count()} of {wanted})'
                for publisher, wanted in publishers
                if publisher.get_subscription_count() < wanted]

    def _start(self) -> None:
        missing = [robot for robot in self.config.robots if not self._discovered(robot)]
        if missing:
            self.get_logger().warning(f'starting without a tracker for {", ".join(missing)}')
        unmatched = self._unmatched()
        if unmatched:
            self.get_logger().warning('starting with too few subscriptions: '
                                      + ', '.join(unmatched))
        self.started = True
        self.get_logger().info('simulation started')
        if self.config.pacing == 'realtime':
            period = self.config.delays.sampling_time / self.config.real_time_factor
            self._pacer = self.create_timer(period, self._advance)
        self._publish(0)

    def _on_housekeeping(self) -> None:
        if self.finished:
            return
        now = time.monotonic()
        if not self.started:
            ready = all(self._discovered(robot) for robot in self.config.robots) and (
                not self.config.lockstep_participants
                or self._ack_sub.get_publisher_count() > 0) and not self._unmatched()
            if ready or now - self._created_at >= self.config.startup_wait:
                self._start()
            return
        if self.config.pacing != 'lockstep':
            return
        silent = now - self._published_at >= self.config.lockstep_timeout
        for robot in sorted(self._expected - self._answered - self.not_running):
            gone = self._cmd_sub[robot].get_publisher_count() == 0
            if silent or gone:
                self.not_running.add(robot)
                self._running.discard(robot)
                reason = ('its cmd_vel publisher is gone' if gone else
                          f'silent for {self.config.lockstep_timeout:g} s')
                self.get_logger().warning(f'{robot}: tracker not running ({reason}); the '
                                          'simulation no longer waits for it')
        if silent:
            for name in self.config.lockstep_participants:
                key = 'participant:' + name
                if name not in self._acked and key not in self.not_running:
                    self.not_running.add(key)
                    self.get_logger().warning(
                        f'lockstep participant {name!r} silent for '
                        f'{self.config.lockstep_timeout:g} s; no longer waiting for it')
        self._kick()

    def _finish(self) -> None:
        self.finished = True
        if self._pacer is not None:
            self._pacer.cancel()
        self._free_run.cancel()
        self._housekeeping.cancel()
        self.get_logger().info(f'end_time {self.config.end_time:g} s reached: done')

    # ---------------------------------------------------------------- outputs

    def _publish(self, stamp_ns: int) -> None:
        """Publish /clock, then every robot's odom and pose at ``stamp_ns``."""
        self.sim_time_ns = stamp_ns
        self.step += 1
        self._answered = set()
        self._acked = set()
        self._expected = {robot for robot in self.config.robots
                          if robot not in self.not_running
                          and (robot in self._running or self._discovered(robot))}
        stamp = stamp_from_nanoseconds(stamp_ns)      # range-checked: int32 seconds
        sec, nanosec = stamp.sec, stamp.nanosec
        self._clock_pub.publish(clock_to_cdr(sec, nanosec))
        simulator = self.simulator
        pose_wire = self._pose_wire
        for robot in self.config.robots:
            v, w = simulator.applied_velocity(robot)
            self._odom_pub[robot].publish(self._odom_wire[robot].encode(
                sec, nanosec, simulator.measured_pose(robot), v, w))
            self._pose_pub[robot].publish(pose_wire.encode(sec, nanosec,
                                                           simulator.true_pose(robot)))
        self._published_at = time.monotonic()
        end_ns = int(round(self.config.end_time * 1e9))
        if self.config.end_time > 0.0 and stamp_ns >= end_ns:
            self._finish()
            return
        if self.config.pacing == 'lockstep' and self._ready():
            self._free_run.reset()   # nobody to wait for: step again after other callbacks


def odometry_covariance(noise_xy: float, noise_theta: float) -> list[float]:
    """
    Return the row-major 6x6 pose covariance of odometry with uniform bounded noise.

    The simulator adds noise uniform in ``[-b, b]`` per axis, whose variance is ``b^2 / 3``
    (x, y: ``noise_xy``; yaw: ``noise_theta``); the other entries are zero.
    """
    covariance = [0.0] * 36
    covariance[0] = covariance[7] = noise_xy ** 2 / 3.0
    covariance[35] = noise_theta ** 2 / 3.0
    return covariance


def main(args: Optional[list[str]] = None) -> None:
    """Run the simulation node until end_time or Ctrl-C; exit 2 on bad parameters."""
    run_node(NODE_NAME, Simulation, args, executor=lambda node: node.config.executor,
             finished=lambda node: node.finished)


if __name__ == '__main__':
    main()
