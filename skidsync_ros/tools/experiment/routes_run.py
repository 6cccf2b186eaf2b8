"""
``experiment --routes online``: route mode end to end, each robot driving random tasks.

A warehouse scenario (``config/warehouse_scenario.yaml``: robots of one type parked at
stations of a :class:`~skidsync_ros.core.online.tasks.Warehouse`, whose columns, rows,
spacing, spur and bay the scenario's ``warehouse`` section gives) is run through the real
nodes, each in its own process, as the experiment runs them (``runner.py``): the
simulation in lockstep, the coordinator in route mode (``mode:=route``, the delays file of
the scenario as its ``tube_file``), one tracker per robot, the monitor (advisory). This
process hosts the :class:`RouteDriver` node, a lockstep participant that gives every robot
its tasks:

1. at the robot's request instant it draws a goal (:func:`draw_goal`, among the stations no
   other robot is parked at or bound for) and its route (:meth:`Warehouse.route`), both
   from ``default_rng([seed, robot index, task index])``, and publishes the route on
   ``<robot>/route`` (nav_msgs/Path, frame ``map``, latched);
2. it calls ``<robot>/request_start`` and checks that the answer names the route it sent
   (``route_digest`` and ``route_poses``). An answer for another route (the coordinator
   had not received the new one yet and returned the standing grant) or ``error=no_route``
   is a stale route: the driver publishes the route again and asks again at the same
   instant (the simulation waits for the driver, so the retry changes nothing in sim
   time). ``error=no_feasible_start`` (the route crosses where a granted robot waits or
   is parked) and the other refusals that change nothing (``busy``, ``robot_moving``,
   ``held``, ...) are asked again ``--retry-wait`` sim seconds later, with the same route;
3. it waits for the plan with the granted start on ``<robot>/plan`` and for the tracker's
   ``tracker_status`` holding it (``plan_start``), as the experiment's driver does, and
   only then acknowledges the instant;
4. when the tracker reports ``arrived`` on that plan, the robot is parked at its goal; its
   next task is requested ``--dwell`` sim seconds later (the coordinator has taken the
   arrival by then), until it has done ``--tasks`` tasks or the sim time reaches
   ``--sim-limit``.

The requests are handled one at a time in fleet order at exact instants, so the same seed
gives the same routes, grants and motions (checked by ``test/test_experiment_routes.py``).
At every instant the driver takes the true poses: the closest approach of every pair
against its safety distance (``gamma_i + gamma_j``; 2 gamma for one robot type, and a
mixed fleet such as ``config/warehouse_mixed_scenario.yaml`` works the same), and the
trackers' tube levels while tracking. A draw that finds no free station waits
``--retry-wait`` sim seconds.

Outputs in ``DIR/<UTC timestamp>/``: ``routes_report.md`` and ``routes_summary.json``
(written atomically), the scenario and delays file the nodes loaded, the nodes' logs
(``logs/``). No bag is recorded in this mode. The report compares the run with the same
tasks under the baselines (:func:`route_baselines`: the exact windows replayed,
conflict-zone reservation, the hull, no coordination; makespan, waits, throughput, the
closest approach and the pairs closer than their safety distance) and draws the pairs
that would have come closer without coordination in ``routes_baselines.png``.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass, field
import json
import math
import os
from pathlib import Path
import signal
import sys
import time
from typing import Any, Callable, Optional, Sequence

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped, TwistStamped
from nav_msgs.msg import Odometry, Path as PathMsg
import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64
from std_srvs.srv import Trigger
import yaml

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.common.orientation import yaw_of_quaternion
from skidsync_ros.core.io.delays import DelaysData, load_delays, write_delays
from skidsync_ros.core.io.fileio import atomic_write_text
from skidsync_ros.core.io.scenario import load_scenario, Scenario
from skidsync_ros.core.offline.pipeline import default_cache_dir, run_offline, TubeCache
from skidsync_ros.core.online.grants import parse_message
from skidsync_ros.core.online.plans import load_robot_types
from skidsync_ros.core.online.routes import route_digest
from skidsync_ros.core.online.tasks import draw_goal, Station, Warehouse
from skidsync_ros.core.report import comparison, figures
from skidsync_ros.core.report.comparison import RouteComparison
from skidsync_ros.nodes.rosconv import LATCHED, nanoseconds_from_stamp, quaternion_from_yaw
from skidsync_ros.nodes.runtime import events_executor_class
from skidsync_ros.tools.experiment.lockstep import CONFIRM_WAIT, DRIVER, LockstepParticipant
from skidsync_ros.tools.experiment.processes import (claim_domain, NodeProcess,
                                                     parse_domain_ids, RunError, stop_all)

#: The values of ``--routes``.
ROUTES_MODES = ('online',)
#: The default scenario of ``--routes``.
ROUTES_SCENARIO = 'config/warehouse_scenario.yaml'
#: Wall seconds between two progress lines (the task asks for at least one per 5 s).
PROGRESS_PERIOD = 4.0
#: Wall seconds for the nodes to match the simulation before it may start.
SETTLE_SECONDS = 2.0
#: Wall seconds between two asks of a stale route at one instant, and how many at most.
STALE_RETRY_WALL = 0.05
STALE_RETRIES_MAX = 400
#: Refusals that change nothing and are asked again after ``--retry-wait`` sim seconds.
RETRIED_REFUSALS = ('no_feasible_start', 'busy', 'robot_moving', 'held', 'clock_jump',
                    'duplicate_tracker')
#: /clock subscriptions besides the trackers' (one each): coordinator, monitor, driver.
CLOCK_SUBSCRIBERS_BESIDES_TRACKERS = 3
#: Subscriptions of every <robot>/pose: the monitor and the driver.
POSE_SUBSCRIBERS = 2

STREAM_QOS = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)


# ------------------------------------------------------------------------ the tasks


def warehouse_of(scenario: Scenario) -> Warehouse:
    """
    Return the scenario's warehouse (its ``warehouse`` section).

    Raises
    ------
    InputError
        no such section, or a missing, unknown or bad key (naming the file and the key).

    """
    section = scenario.raw.get('warehouse') if isinstance(scenario.raw, dict) else None
    if not isinstance(section, dict):
        raise InputError('missing section: expected warehouse: {columns, rows, spacing_m, '
                         'spur_m, bay_m} (experiment --routes)', file=scenario.source,
                         key='warehouse')
    allowed = ('columns', 'rows', 'spacing_m', 'spur_m', 'bay_m')
    defaults = {'spacing_m': 16.0, 'spur_m': 5.0, 'bay_m': 6.0}
    for key in section:
        if key not in allowed:
            raise InputError(f'unknown key: expected one of {", ".join(allowed)}',
                             file=scenario.source, key=f'warehouse.{key}')
    values: dict[str, Any] = {}
    for key, kind in (('columns', int), ('rows', int), ('spacing_m', float),
                      ('spur_m', float), ('bay_m', float)):
        value = section.get(key, defaults.get(key))
        if value is None:
            raise InputError('missing required key: expected an integer >= 1',
                             file=scenario.source, key=f'warehouse.{key}')
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (
                kind is int and not isinstance(value, int)) or not math.isfinite(value):
            raise InputError(f'expected {"an integer" if kind is int else "a finite number"}'
                             f', got {value!r}', file=scenario.source, key=f'warehouse.{key}')
        values[key] = kind(value)
    try:
        return Warehouse(columns=values['columns'], rows=values['rows'],
                         spacing=values['spacing_m'], spur=values['spur_m'],
                         bay=values['bay_m'])
    except InputError as error:
        raise InputError(error.detail, file=scenario.source,
                         key=f'warehouse.{error.key or "columns"}') from None


def parked_stations(scenario: Scenario, warehouse: Warehouse,
                    robots: Sequence[str]) -> dict[str, Station]:
    """
    Return each robot's station: its first waypoint, the second its bay's exit corner.

    Raises
    ------
    InputError
        a robot whose waypoints are not a station and its exit corner (naming the robot
            and the waypoint).

    """
    by_position = {station.position: station for station in warehouse.stations()}
    plans = {plan.name: plan for plan in scenario.robots}
    result = {}
    for robot in robots:
        points = np.asarray(plans[robot].waypoints, dtype=float)
        key = (round(float(points[0][0]), 6), round(float(points[0][1]), 6))
        station = next((s for p, s in by_position.items()
                        if abs(p[0] - key[0]) < 1e-6 and abs(p[1] - key[1]) < 1e-6), None)
        if station is None:
            raise InputError(f'({key[0]:g}, {key[1]:g}) is no station of the warehouse: '
                             'expected a robot parked at a station', file=scenario.source,
                             key='waypoints_m', robot=robot, waypoint=0)
        if len(points) != 2 or np.hypot(*(points[1] - np.array(station.leave[0]))) > 1e-6:
            raise InputError(f'expected the bay\'s exit corner {list(station.leave[0])} as '
                             'the last of two waypoints', file=scenario.source,
                             key='waypoints_m', robot=robot, waypoint=len(points) - 1)
        result[robot] = station
    return result


def task_rng(seed: int, robot_index: int, task: int) -> np.random.Generator:
    """Return the generator of one task: ``default_rng([seed, robot index, task index])``."""
    return np.random.default_rng([seed, robot_index, task])


def route_message(poses: np.ndarray) -> PathMsg:
    """Build a route as nav_msgs/Path in frame ``map`` (each pose along its segment)."""
    path = PathMsg()
    path.header.frame_id = 'map'
    for index, (x, y) in enumerate(poses):
        pose = PoseStamped()
        pose.header.frame_id = 'map'
        pose.pose.position.x = float(x)
        pose.pose.position.y = float(y)
        before = poses[max(index - 1, 0)] if index == len(poses) - 1 else poses[index]
        after = poses[index] if index == len(poses) - 1 else poses[index + 1]
        pose.pose.orientation = quaternion_from_yaw(
            float(math.atan2(after[1] - before[1], after[0] - before[0])))
        path.poses.append(pose)
    return path


# ------------------------------------------------------------------------ records


@dataclass
class RequestRecord:
    """One call of ``request_start`` that the coordinator answered with a decision."""

    robot: str
    task: int
    goal: str
    route_digest: str
    route_poses: int
    request_time: float
    outcome: str                       # 'granted' or the refusal kind
    start_time: Optional[float] = None
    wait: Optional[float] = None
    binding: str = ''
    #: The route the answer names (``route_digest``, ``route_poses``), as received.
    answer_digest: str = ''
    answer_poses: int = 0
    stale_asks: int = 0                # asks that named another route (not deterministic)


@dataclass
class TaskRecord:
    """One task of one robot."""

    robot: str
    task: int
    start_station: str
    goal: str
    route_digest: str
    route_poses: int
    route: list[list[float]]
    first_request: float
    request_time: Optional[float] = None
    start_time: Optional[float] = None
    departure_time: Optional[float] = None
    arrival_time: Optional[float] = None
    refusals: int = 0
    departure_heading_error_deg: Optional[float] = None
    max_tube_level: float = -math.inf


@dataclass
class _Robot:
    """The driver's state of one robot."""

    name: str
    index: int
    station: Station
    next_request_ns: int = 0
    task: Optional[TaskRecord] = None
    poses: Optional[np.ndarray] = None
    tasks_done: int = 0
    granted_start_ns: Optional[int] = None
    #: The robot has done its ``--tasks``; it keeps taking tasks until every robot has.
    done: bool = False


@dataclass
class _Ask:
    """A request under way: the call, then the plan, then the tracker's confirmation."""

    robot: str
    tick: int
    future: Any = None
    phase: str = 'call'
    stale: int = 0
    retry_at: float = 0.0
    start_ns: int = 0
    since: float = 0.0


@dataclass
class Measures:
    """What the driver measured at every instant."""

    instants: int = 0
    min_distance: float = math.inf
    min_pair: str = ''
    min_time: float = math.nan
    min_margin: float = math.inf       # distance - the pair's safety distance
    pair_min: dict[str, float] = field(default_factory=dict)
    below: dict[str, float] = field(default_factory=dict)     # pairs below their distance
    #: Every pair's closest approach and its first instant (``pairs`` order of the driver).
    pair_closest: Optional[np.ndarray] = None
    pair_closest_time: Optional[np.ndarray] = None
    max_tube_level: float = -math.inf
    max_tube_robot: str = ''
    max_tube_time: float = math.nan
    monitor_min: float = math.inf


# ------------------------------------------------------------------------ the driver


class RouteDriver(LockstepParticipant):
    """
    The lockstep participant that gives every robot its tasks (the module docstring).

    The lockstep part (readiness, clock, instant, ack) is :class:`LockstepParticipant`'s.

    Parameters
    ----------
    context
        the rclpy context of the run.
    data
        the delays file (robots, sampling time, gamma).
    warehouse, stations
        the warehouse and every robot's station at t = 0.
    settings
        ``seed``, ``tasks``, ``dwell``, ``retry_wait`` and ``limit_ns``.

    """

    def __init__(self, context: Context, data: DelaysData, warehouse: Warehouse,
                 stations: dict[str, Station], settings: argparse.Namespace,
                 limit_ns: int) -> None:
        """Create the node, its subscriptions, route publishers and clients."""
        self.data = data
        self.robots = list(data.robots)
        self.warehouse = warehouse
        self.all_stations = warehouse.stations()
        self.settings = settings
        self.limit_ns = limit_ns
        self.node = Node(DRIVER, context=context)
        self.state = {r: _Robot(r, i, stations[r]) for i, r in enumerate(self.robots)}
        self.tasks: list[TaskRecord] = []
        self.requests: list[RequestRecord] = []
        self.notes: list[str] = []
        self.measures = Measures()
        #: Task draws put off because no station was free (:meth:`_begin_task`).
        self.deferred_draws = 0
        self._init_lockstep(data.sampling_time)
        self._measured: Optional[int] = None
        self._ask: Optional[_Ask] = None
        self._poses: dict[str, tuple[float, float, float]] = {}
        self._min_count = 0
        self._pairs = [(a, b) for i, a in enumerate(self.robots) for b in self.robots[i + 1:]]
        self._first = np.array([self.robots.index(a) for a, _ in self._pairs], dtype=int)
        self._second = np.array([self.robots.index(b) for _, b in self._pairs], dtype=int)
        self._safety = np.array([self.pair_safety(a, b) for a, b in self._pairs])
        node = self.node
        node.create_subscription(Clock, '/clock', self._on_clock, STREAM_QOS)
        node.create_subscription(Float64, 'min_distance', self._on_min_distance, STREAM_QOS)
        self.route_pubs = {}
        self.clients: dict[str, Any] = {}
        for robot in self.robots:
            node.create_subscription(PoseStamped, f'{robot}/pose',
                                     lambda m, r=robot: self._on_pose(r, m), STREAM_QOS)
            node.create_subscription(Odometry, f'{robot}/odom',
                                     lambda m, r=robot: self._on_step('odom', r, m),
                                     STREAM_QOS)
            node.create_subscription(TwistStamped, f'{robot}/cmd_vel',
                                     lambda m, r=robot: self._on_step('cmd_vel', r, m),
                                     STREAM_QOS)
            node.create_subscription(DiagnosticStatus, f'{robot}/tracker_status',
                                     lambda m, r=robot: self._on_status(r, m), STREAM_QOS)
            node.create_subscription(PathMsg, f'{robot}/plan',
                                     lambda m, r=robot: self._on_plan(r, m), LATCHED)
            self.route_pubs[robot] = node.create_publisher(PathMsg, f'{robot}/route', LATCHED)
            self.clients[robot] = node.create_client(Trigger, f'{robot}/request_start')

    def pair_safety(self, first: str, second: str) -> float:
        """Return a pair's safety distance: gamma_i + gamma_j (2 gamma for one type)."""
        return float(self.data.pair_safety_distance(first, second))

    def pair_closest(self) -> dict[str, tuple[float, float]]:
        """Return every pair's closest approach of the true poses: label -> (m, s)."""
        m = self.measures
        if m.pair_closest is None:
            return {}
        return {'-'.join(pair): (float(m.pair_closest[k]), float(m.pair_closest_time[k]))
                for k, pair in enumerate(self._pairs)}

    # -------------------------------------------------------------- lockstep hooks

    FLEET_PUBLISHERS = ('/min_distance',)
    POSE_SUBSCRIBERS = POSE_SUBSCRIBERS

    def note(self, text: str) -> None:
        """Record a note of the run (:attr:`notes`)."""
        self.notes.append(text)

    def _monitor_rounds(self) -> int:
        return self._min_count

    def _missing_subscriptions(self) -> list[str]:
        return [f'coordinator subscription /{robot}/route' for robot in self.robots
                if self.route_pubs[robot].get_subscription_count() < 1]

    # -------------------------------------------------------------- callbacks

    def _on_clock(self, msg: Clock) -> None:
        self._take_clock(nanoseconds_from_stamp(msg.clock))
        self.advance()

    def _on_pose(self, robot: str, msg: PoseStamped) -> None:
        q = msg.pose.orientation
        self._poses[robot] = (msg.pose.position.x, msg.pose.position.y,
                              yaw_of_quaternion(q.x, q.y, q.z, q.w))
        self._on_step('pose', robot, msg)

    def _on_step(self, kind: str, robot: str, msg: Any) -> None:
        self._take_step(kind, robot, nanoseconds_from_stamp(msg.header.stamp))
        self.advance()

    def _on_min_distance(self, msg: Float64) -> None:
        self._min_count += 1
        if math.isfinite(msg.data):
            self.measures.monitor_min = min(self.measures.monitor_min, float(msg.data))
        self.advance()

    def _on_plan(self, robot: str, msg: PathMsg) -> None:
        if msg.poses:
            self.plans[robot].append(nanoseconds_from_stamp(msg.header.stamp))
        self.advance()

    def _on_status(self, robot: str, msg: DiagnosticStatus) -> None:
        # As the experiment's driver: the status a tracker publishes when it takes a plan
        # arrives during a request (no odometry is being answered) and is not one of the
        # instant's.
        if self._ask is None:
            self._status_count[robot] += 1
        values = {kv.key: kv.value for kv in msg.values}
        start = self._take_plan_start(robot, values.get('plan_start', ''))
        robot_state = self.state[robot]
        task = robot_state.task
        now = self.tick or 0
        if (task is not None and start is not None and start == robot_state.granted_start_ns
                and self._ask is None):
            state = values.get('state')
            if state == 'tracking':
                if task.departure_time is None:
                    task.departure_time = _seconds(now)
                    task.departure_heading_error_deg = self._heading_error(robot)
                try:
                    level = float(values.get('tube_level', 'nan'))
                except ValueError:
                    level = math.nan
                if math.isfinite(level):
                    task.max_tube_level = max(task.max_tube_level, level)
                    if level > self.measures.max_tube_level:
                        self.measures.max_tube_level = level
                        self.measures.max_tube_robot = robot
                        self.measures.max_tube_time = _seconds(now)
            elif state == 'arrived' and task.arrival_time is None:
                task.arrival_time = _seconds(now)
                self._arrived(robot_state, now)
            elif state == 'missed_departure':
                self.failure = f'{robot}: missed its departure at t = {now * 1e-9:.1f} s'
        self.advance()

    def _heading_error(self, robot: str) -> Optional[float]:
        poses = self.state[robot].poses
        pose = self._poses.get(robot)
        if poses is None or pose is None:
            return None
        heading = math.atan2(poses[1][1] - poses[0][1], poses[1][0] - poses[0][0])
        error = (pose[2] - heading + math.pi) % (2.0 * math.pi) - math.pi
        return abs(math.degrees(error))

    def _arrived(self, robot: _Robot, now: int) -> None:
        robot.station = next(s for s in self.all_stations if s.name == robot.task.goal)
        robot.tasks_done += 1
        robot.task = None
        robot.poses = None
        robot.granted_start_ns = None
        robot.next_request_ns = now + int(round(self.settings.dwell * 1e9))
        robot.done = robot.tasks_done >= self.settings.tasks

    # -------------------------------------------------------------- lockstep

    def _measure(self, tick: int) -> None:
        """Take the distance of every pair at this instant (true poses)."""
        self._measured = tick
        self.measures.instants += 1
        if len(self.robots) < 2:
            return
        xy = np.array([self._poses[r][:2] for r in self.robots])
        distance = np.hypot(*(xy[self._first] - xy[self._second]).T)
        margin = distance - self._safety
        index = int(np.argmin(distance))
        m = self.measures
        if distance[index] < m.min_distance:
            m.min_distance = float(distance[index])
            m.min_pair = '-'.join(self._pairs[index])
            m.min_time = _seconds(tick)
        m.min_margin = min(m.min_margin, float(np.min(margin)))
        if m.pair_closest is None:
            m.pair_closest = np.full(len(self._pairs), math.inf)
            m.pair_closest_time = np.full(len(self._pairs), math.nan)
        closer = distance < m.pair_closest
        m.pair_closest[closer] = distance[closer]
        m.pair_closest_time[closer] = _seconds(tick)
        for k in np.flatnonzero(distance < self._safety + 1.0):
            label = '-'.join(self._pairs[k])
            m.pair_min[label] = min(m.pair_min.get(label, math.inf), float(distance[k]))
            if margin[k] < 0.0:
                m.below[label] = min(m.below.get(label, math.inf), float(distance[k]))

    def advance(self) -> None:
        """Do what the current instant allows: requests, then the acknowledgement."""
        if not self._may_advance():
            return
        tick = self.tick
        if self._ask is not None:
            self._progress_ask(self._ask)
            if self._ask is not None or self.failure:
                return
        if not self._instant_complete(tick):
            return
        if self._measured != tick:
            self._measure(tick)
        # Every robot keeps taking tasks until every robot has done its --tasks: a robot
        # parked for good in its last bay would block, with an unbounded window, every
        # route that passes it (the coordinator refuses them, rightly), as a real fleet's
        # idle robot does not. The run ends when the last robot has done its quota.
        if all(r.done for r in self.state.values()) or tick >= self.limit_ns:
            self.finished = True
            return
        for robot in self.state.values():
            if robot.task is None and robot.next_request_ns <= tick:
                self._begin_task(robot, tick)
            if (robot.task is not None and robot.granted_start_ns is None
                    and robot.next_request_ns <= tick):
                self._ask = _Ask(robot.name, tick)
                self._call(self._ask)
                return
        self._acknowledge(tick)

    def _begin_task(self, robot: _Robot, tick: int) -> None:
        """
        Draw the robot's next goal and route and publish the route.

        When every other station is taken (parked at or bound for: with 20 robots on 30
        stations, after ten draws at one instant), the draw waits ``--retry-wait`` sim
        seconds and is made again (counted in :attr:`deferred_draws`).
        """
        index = robot.tasks_done
        taken = set()
        for other in self.state.values():
            if other.name != robot.name:
                taken.add(other.station.name)
                if other.task is not None:
                    taken.add(other.task.goal)
        if all(s.name in taken or s.name == robot.station.name for s in self.all_stations):
            self.deferred_draws += 1
            robot.next_request_ns = tick + int(round(self.settings.retry_wait * 1e9))
            return
        rng = task_rng(self.settings.seed, robot.index, index)
        goal = draw_goal(self.all_stations, robot.station, sorted(taken), rng)
        poses = self.warehouse.route(robot.station, goal, rng)
        robot.poses = poses
        robot.task = TaskRecord(robot=robot.name, task=index + 1,
                                start_station=robot.station.name, goal=goal.name,
                                route_digest=route_digest(robot.name, poses),
                                route_poses=len(poses), route=poses.tolist(),
                                first_request=_seconds(tick))
        self.tasks.append(robot.task)
        self.route_pubs[robot.name].publish(route_message(poses))

    def _call(self, ask: _Ask) -> None:
        ask.future = self.clients[ask.robot].call_async(Trigger.Request())
        ask.phase = 'call'

    def _progress_ask(self, ask: _Ask) -> None:
        robot = self.state[ask.robot]
        if ask.phase == 'stale':
            if time.monotonic() < ask.retry_at:
                return
            self._call(ask)
        if ask.phase == 'call':
            if not ask.future.done():
                return
            self._answered(ask, robot)
            if self._ask is None or ask.phase != 'plan':
                return
        if ask.phase == 'plan':
            if not self._held(self.plans[ask.robot], ask.start_ns):
                return
            ask.phase, ask.since = 'confirm', time.monotonic()
        if ask.phase == 'confirm':
            if not self._held(self.confirmed[ask.robot], ask.start_ns):
                if time.monotonic() - ask.since < CONFIRM_WAIT:
                    return
                self.notes.append(f'{ask.robot}: its tracker did not confirm the plan within '
                                  f'{CONFIRM_WAIT:g} s; the run may not be reproducible')
            self._ask = None

    def _answered(self, ask: _Ask, robot: _Robot) -> None:
        task = robot.task
        try:
            response = ask.future.result()
        except Exception as error:  # noqa: B902 - any failure of the call ends the run
            self.failure = f'{ask.robot}: request_start failed: {error}'
            return
        message = response.message if response is not None else ''
        try:
            fields = parse_message(message)
        except InputError:
            fields = {}
        kind = 'granted' if response.success else fields.get('error', 'unknown')
        stale = (kind == 'no_route' or (response.success and (
            fields.get('route_digest') != task.route_digest
            or fields.get('route_poses') != str(task.route_poses))))
        if stale:
            ask.stale += 1
            if ask.stale > STALE_RETRIES_MAX:
                self.failure = (f'{ask.robot}: the coordinator kept answering for another '
                                f'route after {STALE_RETRIES_MAX} asks: {message[:200]}')
                return
            self.route_pubs[ask.robot].publish(route_message(robot.poses))
            ask.phase, ask.retry_at = 'stale', time.monotonic() + STALE_RETRY_WALL
            return
        request_time = _float(fields.get('request_time'))
        record = RequestRecord(robot=ask.robot, task=task.task, goal=task.goal,
                               route_digest=task.route_digest, route_poses=task.route_poses,
                               request_time=(request_time if request_time is not None
                                             else _seconds(ask.tick)),
                               outcome=kind, stale_asks=ask.stale,
                               answer_digest=fields.get('route_digest', ''),
                               answer_poses=int(_float(fields.get('route_poses')) or 0))
        self.requests.append(record)
        if request_time is not None and round(request_time * 1e9) != ask.tick:
            self.notes.append(f'{ask.robot}: the coordinator handled a request at '
                              f'{request_time:.9f} s, not at {ask.tick * 1e-9:.9f} s')
        if not response.success:
            if kind not in RETRIED_REFUSALS:
                self.failure = f'{ask.robot}: request_start refused: {message[:300]}'
                return
            task.refusals += 1
            robot.next_request_ns = ask.tick + int(round(self.settings.retry_wait * 1e9))
            self._ask = None
            return
        start = _float(fields.get('start_time'))
        if start is None:
            self.failure = f'{ask.robot}: unreadable grant {message[:200]!r}'
            return
        record.start_time = start
        record.wait = start - record.request_time
        record.binding = fields.get('binding', 'none')
        task.request_time, task.start_time = record.request_time, start
        ask.start_ns = int(round(start * 1e9))
        robot.granted_start_ns = ask.start_ns
        ask.phase = 'plan'

    def waiting_for(self) -> str:
        """Describe what the current instant waits for (for stall messages)."""
        if self._ack_pub is None:
            return 'the start of the simulation'
        if self._ask is not None:
            return f'the request of {self._ask.robot} ({self._ask.phase})'
        return ', '.join(self._missing_steps()[:6]) or 'the monitor or the simulation'

    def quota_done(self) -> int:
        """Count the tasks done within each robot's ``--tasks`` (the run's progress)."""
        return sum(min(r.tasks_done, self.settings.tasks) for r in self.state.values())

    def tasks_done(self) -> int:
        """Return the number of tasks completed so far."""
        return sum(r.tasks_done for r in self.state.values())


def _seconds(nanoseconds: int) -> float:
    """Return an instant in seconds as the coordinator writes it (9 decimals)."""
    return round(nanoseconds * 1e-9, 9)


def _float(text: Optional[str]) -> Optional[float]:
    try:
        value = float(text) if text is not None else None
    except ValueError:
        return None
    return value if value is not None and math.isfinite(value) else None


# ------------------------------------------------------------------------ the run


def fleet_scenario(scenario_path: Path, count: Optional[int], out_dir: Path) -> Path:
    """
    Write the scenario the nodes load into ``out_dir``: the first ``count`` robots.

    Raises
    ------
    InputError
        ``count`` is not between 1 and the scenario's number of robots.

    """
    text = scenario_path.read_text(encoding='utf-8')
    data = yaml.safe_load(text)
    robots = data.get('robots') if isinstance(data, dict) else None
    total = len(robots) if isinstance(robots, list) else 0
    if count is not None and not 1 <= count <= total:
        raise InputError(f'expected 1 to {total} robots (the scenario has {total}), got '
                         f'{count}', key='--robots')
    target = out_dir / 'scenario.yaml'
    if count is None or count == total:
        atomic_write_text(target, text)
    else:
        data['robots'] = robots[:count]
        atomic_write_text(target, f'# {scenario_path.name}, its first {count} robots '
                          '(experiment --robots)\n' + yaml.safe_dump(data, sort_keys=False))
    return target


def prepare_route_delays(scenario: Scenario, out_dir: Path,
                         say: Callable[[str], None]) -> tuple[Path, DelaysData]:
    """Run the offline phase (the tube from the tube cache) and write ``delays.yaml``."""
    started = time.monotonic()
    say('offline phase (the tube from the tube cache when it is there)')
    result = run_offline(scenario, method='exact', cache=TubeCache(default_cache_dir()),
                         progress=lambda message: say(f'offline: {message}'))
    target = out_dir / 'delays.yaml'
    write_delays(target, result.delays_data(),
                 header=(f'Delays file written by: experiment --routes online\n'
                         f'Scenario sha256: {scenario.digest}\n'
                         'Layout: docs/delays-file.md. Do not edit by hand: regenerate.'))
    say(f'offline phase done in {time.monotonic() - started:.1f} s')
    return target, load_delays(target)


def tracker_route_mode() -> bool:
    """Return whether the tracker takes a robot type (``tube_file``) instead of routes."""
    try:
        from skidsync_ros.nodes import tracker
    except ImportError:
        return False
    return any(getattr(spec, 'name', '') == 'tube_file' for spec in tracker.SPECS)


class RoutesRun:
    """One end-to-end run of route mode (the module docstring)."""

    def __init__(self, args: argparse.Namespace, scenario: Scenario, scenario_path: Path,
                 data: DelaysData, delays_path: Path, out_dir: Path,
                 say: Callable[[str], None]) -> None:
        """Keep the settings and check the warehouse and the stations; start nothing."""
        self.args = args
        self.scenario = scenario
        self.scenario_path = scenario_path
        self.data = data
        self.delays_path = delays_path
        self.out_dir = out_dir
        self.say = say
        self.warehouse = warehouse_of(scenario)
        self.stations = parked_stations(scenario, self.warehouse, data.robots)
        self.period_ns = int(round(data.sampling_time * 1e9))
        self.limit_ns = int(math.ceil(args.sim_limit * 1e9 / self.period_ns)) * self.period_ns
        self.domains = parse_domain_ids(args.domain_ids)
        self.tracker_route_mode = tracker_route_mode()
        self.started = time.monotonic()
        self.wall_time = math.nan
        self.domain = -1
        #: The driver of the run (kept after the run, also when it was interrupted).
        self.driver: Optional[RouteDriver] = None

    def _env(self, domain: int) -> dict[str, str]:
        env = dict(os.environ)
        env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                   PYTHONUNBUFFERED='1', RCUTILS_COLORIZED_OUTPUT='0')
        env.pop('ROS_LOCALHOST_ONLY', None)
        return env

    @staticmethod
    def _command(module: str, *ros_args: str) -> list[str]:
        return [sys.executable, '-m', f'skidsync_ros.nodes.{module}', '--ros-args', *ros_args]

    def _start_nodes(self, env: dict[str, str], logs: Path) -> list[NodeProcess]:
        delays, scenario = str(self.delays_path), str(self.scenario_path)
        sim_time = ('-p', 'use_sim_time:=true')
        robots = ','.join(self.data.robots)
        started = [NodeProcess('coordinator', self._command(
            'coordinator', *sim_time, '-p', 'mode:=route', '-p', f'robots:=[{robots}]',
            '-p', f'scenario_file:={scenario}', '-p', f'tube_file:={delays}',
            '-p', f'windows_mode:={self.args.windows}'), env, logs / 'coordinator.log')]
        started.append(NodeProcess('monitor', self._command(
            'monitor', '--params-file', delays, *sim_time, '-p', 'cmd_vel_stamped:=true',
            '-p', 'safety_stop:=false'), env, logs / 'monitor.log'))
        for robot in self.data.robots:
            source = (('-p', f'tube_file:={delays}', '-p', f'scenario_file:={scenario}')
                      if self.tracker_route_mode else ('--params-file', delays))
            started.append(NodeProcess(f'tracker_{robot}', self._command(
                'tracker', '-r', f'__ns:=/{robot}', *source, *sim_time,
                '-p', 'cmd_vel_stamped:=true'), env, logs / f'tracker_{robot}.log'))
        return started

    def _start_simulation(self, env: dict[str, str], logs: Path) -> NodeProcess:
        args = self.args
        return NodeProcess('simulation', self._command(
            'simulation', '--params-file', str(self.delays_path),
            '-p', f'scenario_file:={self.scenario_path}',
            '-p', f'seed:={int(np.random.SeedSequence([args.seed, 1]).generate_state(1)[0])}',
            '-p', 'pacing:=lockstep', '-p', f'lockstep_participants:=[{DRIVER}]',
            '-p', f'lockstep_timeout:={max(args.stall_timeout * 2.0, 10.0):.1f}',
            '-p', f'startup_wait:={args.startup_timeout:.1f}',
            '-p', f'clock_subscribers:={len(self.data.robots) + 3}',
            '-p', f'pose_subscribers:={POSE_SUBSCRIBERS}',
            '-p', f'end_time:={(self.limit_ns + 2 * self.period_ns) * 1e-9:.9f}',
            '-p', 'cmd_vel_stamped:=true'), env, logs / 'simulation.log')

    def execute(self) -> RouteDriver:
        """
        Run the nodes and the driver until every task is done or the sim-time limit.

        Raises
        ------
        RunError
            a node exited early, the run stalled, or a request was refused for good.

        """
        args = self.args
        wall = time.monotonic()
        domain, claim = claim_domain(self.domains, 0, wall + args.startup_timeout)
        self.domain = domain
        logs = self.out_dir / 'logs'
        context = Context()
        rclpy.init(context=context, domain_id=domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        processes: list[NodeProcess] = []
        driver: Optional[RouteDriver] = None
        executor = None
        interrupted: list[int] = []
        previous = {sig: signal.signal(sig, lambda s, f: interrupted.append(s))
                    for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            driver = RouteDriver(context, self.data, self.warehouse, self.stations, args,
                                 self.limit_ns)
            self.driver = driver
            events = events_executor_class()
            executor = (events(context=context) if events is not None
                        else SingleThreadedExecutor(context=context))
            executor.add_node(driver.node)
            env = self._env(domain)
            processes = self._start_nodes(env, logs)

            def spin() -> None:
                executor.spin_once(timeout_sec=0.05)
                if interrupted:
                    raise KeyboardInterrupt

            def spin_until(ready: Callable[[], list[str]], what: str) -> None:
                deadline = time.monotonic() + args.startup_timeout
                while True:
                    missing = ready()
                    if not missing:
                        return
                    self._check(processes)
                    if time.monotonic() > deadline:
                        raise RunError(f'{what} not up within {args.startup_timeout:g} s; '
                                       f'missing: {", ".join(missing[:4])}')
                    spin()

            spin_until(driver.nodes_ready, 'the coordinator, monitor and trackers')
            processes.append(self._start_simulation(env, logs))
            spin_until(driver.simulation_ready, 'the simulation')
            settle = time.monotonic() + SETTLE_SECONDS
            while time.monotonic() < settle:
                spin()
            driver.arm()
            driver.tick_wall = time.monotonic()
            last = time.monotonic()
            while not driver.finished:
                spin()
                driver.advance()
                if driver.failure:
                    raise RunError(driver.failure)
                self._check(processes)
                now = time.monotonic()
                limit = args.startup_timeout if driver.tick is None else args.stall_timeout
                if now - driver.tick_wall > limit:
                    raise RunError(f'no progress for {limit:g} s at t = '
                                   f'{(driver.tick or 0) * 1e-9:.1f} s, waiting for '
                                   f'{driver.waiting_for()}')
                if now - last >= PROGRESS_PERIOD:
                    last = now
                    self._progress(driver)
            self._progress(driver)
            return driver
        finally:
            try:
                stop_all(list(reversed(processes)))
                if executor is not None:
                    executor.shutdown(timeout_sec=1.0)
                if driver is not None:
                    driver.destroy()
                context.try_shutdown()
                claim.close()
            finally:
                self.wall_time = time.monotonic() - wall
                for sig, handler in previous.items():
                    signal.signal(sig, handler)
                if interrupted:
                    raise KeyboardInterrupt

    @staticmethod
    def _check(processes: Sequence[NodeProcess]) -> None:
        for process in processes:
            status = process.exited()
            if status is not None:
                raise RunError(f'{process.name} exited with status {status}: '
                               f'{process.last_line() or "no output"} (log {process.log_path})')

    def _progress(self, driver: RouteDriver) -> None:
        if driver.tick is None or driver.first_wall is None:
            return
        sim = driver.tick * 1e-9
        factor = sim / max(time.monotonic() - driver.first_wall, 1e-9)
        total = len(self.data.robots) * self.args.tasks
        granted = sum(1 for r in driver.requests if r.outcome == 'granted')
        self.say(f'routes: sim {sim:.1f} s (limit {self.limit_ns * 1e-9:g} s), real-time '
                 f'factor {factor:.1f}x; tasks done {driver.quota_done()}/{total}, '
                 f'{granted} granted, {len(driver.requests) - granted} refused')


# ------------------------------------------------------------------------ report


#: The baseline figure in the run's directory.
BASELINE_FIGURE = 'routes_baselines.png'
#: The report's names of the methods, in its order.
METHOD_NAMES = {'exact': 'exact windows, replayed', 'zones': 'conflict-zone reservation',
                'hull': 'hull windows (eq. 36)', 'none': 'no coordination'}


def baseline_records(tasks: Sequence[TaskRecord], quota: int) -> list[TaskRecord]:
    """
    Return the tasks the baselines schedule: every task but the unfinished extra ones.

    A robot past its quota keeps taking tasks until the run ends (:meth:`RouteDriver.advance`);
    the one it has under way when the last robot finishes its quota is not part of the
    run's makespan, so the baselines do not schedule it either.
    """
    return [task for task in tasks if task.task <= quota or task.arrival_time is not None]


def route_baselines(run: RoutesRun, driver: RouteDriver) -> Optional[RouteComparison]:
    """
    Return the run's tasks under every baseline (None before the first task).

    Every task of :func:`baseline_records` (its route, its robot's task order, the first
    request of the robot's first task), scheduled by
    :func:`~skidsync_ros.core.report.comparison.compare_route_tasks` with the run's dwell,
    retry wait and sim-time limit and each pair's ``gamma_i + gamma_j``.
    """
    records = baseline_records(driver.tasks, run.args.tasks)
    if not records:
        return None
    _, robot_tubes = load_robot_types(str(run.delays_path), str(run.scenario_path),
                                      list(run.data.robots))
    tasks = comparison.route_tasks([asdict(t) for t in records], run.data, robot_tubes)
    return comparison.compare_route_tasks(tasks, run.data, driver.pair_safety, run.args.dwell,
                                          run.args.retry_wait, run.limit_ns * 1e-9,
                                          list(run.data.robots))


def draw_baselines(path: Path, result: RouteComparison, driver: RouteDriver,
                   period: float) -> None:
    """
    Draw what the coordinator prevented (:func:`.figures.plot_no_coordination`).

    Left: the closest approach of each pair that would have come closer than its safety
    distance without coordination (at most 12, the closest first; the closest pair if
    none), coordinated (the run's true poses) and without coordination (the nominal
    timelines); right: those pairs' distances over time without coordination.
    """
    free = comparison.route_no_coordination_run(result, period)
    figures.plot_no_coordination([comparison.RunComparison(1, free, {})],
                                 {1: driver.pair_closest()}, path)


def summarise(run: RoutesRun, driver: RouteDriver, command: str,
              baselines: Optional[RouteComparison] = None) -> dict[str, Any]:
    """Return every number of the report (routes_summary.json)."""
    done = [t for t in driver.tasks if t.arrival_time is not None]
    granted = [r for r in driver.requests if r.outcome == 'granted']
    waits = [r.wait for r in granted if r.wait is not None]
    last_arrival = max((t.arrival_time for t in done), default=None)
    first_request = min((t.first_request for t in driver.tasks), default=None)
    makespan = (last_arrival - first_request if last_arrival is not None
                and first_request is not None else None)
    sim_end = (driver.tick or 0) * 1e-9
    m = driver.measures
    per_request_waits = {}
    for task in driver.tasks:
        if task.start_time is not None:
            per_request_waits[f'{task.robot}#{task.task}'] = task.start_time - task.first_request
    safety = {label: driver.pair_safety(*label.split('-')) for label in m.pair_min}
    data = run.data
    base = comparison.route_comparison_json(baselines) if baselines is not None else None
    free = base['none'] if base is not None else None
    return _finite({
        'format': 'skidsync_ros routes run', 'format_version': 1, 'command': command,
        'scenario': {'file': str(run.scenario_path), 'name': run.scenario.name,
                     'digest': run.scenario.digest},
        'warehouse': asdict(run.warehouse), 'robots': list(run.data.robots),
        'seed': run.args.seed, 'tasks_per_robot': run.args.tasks,
        'sim_limit': run.limit_ns * 1e-9, 'dwell': run.args.dwell,
        'retry_wait': run.args.retry_wait, 'windows_mode': run.args.windows,
        'tracker_mode': 'route (tube_file)' if run.tracker_route_mode else 'delays file',
        'domain_id': run.domain, 'gamma': None if data.mixed else data.gamma,
        'gammas': {robot: data.gamma_of(robot) for robot in data.robots},
        'tasks_done': len(done), 'tasks_total': len(run.data.robots) * run.args.tasks,
        'quota_done': driver.quota_done(),
        'extra_tasks_done': len(done) - driver.quota_done(),
        'all_done': driver.quota_done() == len(run.data.robots) * run.args.tasks,
        'sim_time': sim_end, 'makespan': makespan,
        'throughput_per_hour': (len(done) / (makespan / 3600.0) if makespan else None),
        'requests': len(driver.requests), 'granted': len(granted),
        'deferred_draws': driver.deferred_draws,
        'refused': len(driver.requests) - len(granted),
        'wait_mean': float(np.mean(waits)) if waits else None,
        'wait_max': max(waits) if waits else None,
        'wait_median': float(np.median(waits)) if waits else None,
        'task_wait_max': max(per_request_waits.values(), default=None),
        'task_wait_mean': (float(np.mean(list(per_request_waits.values())))
                           if per_request_waits else None),
        'min_distance': m.min_distance, 'min_distance_pair': m.min_pair,
        'min_distance_time': m.min_time,
        'min_distance_safety': (driver.pair_safety(*m.min_pair.split('-'))
                                if m.min_pair else None),
        'min_margin': m.min_margin, 'pairs_below_safety': m.below,
        'close_pairs': {k: {'min_distance': v, 'safety_distance': safety[k]}
                        for k, v in sorted(m.pair_min.items())},
        'pair_closest': {k: {'min_distance': v[0], 'time': v[1],
                             'safety_distance': driver.pair_safety(*k.split('-'))}
                         for k, v in driver.pair_closest().items()},
        'monitor_min_distance': m.monitor_min,
        'max_tube_level': m.max_tube_level, 'max_tube_robot': m.max_tube_robot,
        'max_tube_time': m.max_tube_time,
        'max_departure_heading_error_deg': max(
            (t.departure_heading_error_deg for t in driver.tasks
             if t.departure_heading_error_deg is not None), default=None),
        'instants': m.instants, 'wall_time': run.wall_time,
        'tasks': [asdict(t) for t in driver.tasks],
        'request_log': [asdict(r) for r in driver.requests], 'notes': list(driver.notes),
        'baselines_timing': ('nominal: each task ends at start + duration, the next is '
                             'asked for the dwell after the instant it ends; closest '
                             'approaches on the nominal references'),
        'baselines': base,
        'baseline_figure': BASELINE_FIGURE if base is not None else None,
        'no_coordination': (None if free is None else {
            key: free[key] for key in ('makespan', 'tasks', 'throughput_per_hour',
                                       'min_distance', 'min_distance_pair',
                                       'min_distance_time', 'pairs_below_safety')}),
    })


def _finite(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def _fmt(value: Any, digits: int = 3) -> str:
    return 'n/a' if value is None else f'{value:.{digits}f}'


def _baseline_lines(s: dict[str, Any]) -> list[str]:
    """Return the report's baseline section (none before the first task)."""
    base = s.get('baselines')
    if not base:
        return []
    lines = ['## The same tasks under the baselines', '',
             'Every task of this run (its route, in its robot\'s order) scheduled first come '
             'first served by each method, a robot asking for its next task the dwell after '
             'its last one ends under that method\'s own grants, a refusal asked again after '
             'the retry wait (core/online/baselines.py, `sequential_schedule`). Timing and '
             f'distances are nominal ({s["baselines_timing"]}); the coordinated row is the '
             'run itself (true poses, every instant). Waits: start - first request of the '
             'task.', '',
             '| method | tasks granted | makespan [s] | throughput [tasks/h] | wait mean, max '
             '[s] | refusals | closest approach [m] | pairs closer than gamma_i + gamma_j |',
             '|---|---:|---:|---:|---:|---:|---:|---:|',
             f'| coordinated (this run) | {s["tasks_done"]} done | {_fmt(s["makespan"], 1)} | '
             f'{_fmt(s["throughput_per_hour"], 1)} | {_fmt(s["task_wait_mean"], 2)}, '
             f'{_fmt(s["task_wait_max"], 2)} | {s["refused"]} | {_fmt(s["min_distance"])} '
             f'({s["min_distance_pair"]}) | {len(s["pairs_below_safety"])} |']
    for method, entry in base.items():
        lines.append(f'| {METHOD_NAMES.get(method, method)} | {entry["granted"]} of '
                     f'{entry["tasks"]} | {_fmt(entry["makespan"], 1)} | '
                     f'{_fmt(entry["throughput_per_hour"], 1)} | {_fmt(entry["wait_mean"], 2)}'
                     f', {_fmt(entry["wait_max"], 2)} | {entry["refusals"]} | '
                     f'{_fmt(entry["min_distance"])} ({entry["min_distance_pair"]}) | '
                     f'{len(entry["pairs_below_safety"])} |')
    lines.append('')
    notes = [f'{METHOD_NAMES.get(m, m)}: {e["note"]}' for m, e in base.items() if e['note']]
    if notes:
        lines += [f'- {note}' for note in notes] + ['']
    free = base.get('none', {}).get('pairs_below_safety', {})
    if free:
        lines += ['Pairs that would have come closer than their safety distance without '
                  f'coordination ({len(free)}; figure `{s["baseline_figure"]}`, the 12 '
                  'closest):', '',
                  '| pair | closest without coordination [m] | at [s] | safety [m] | '
                  'coordinated (this run) [m] |', '|---|---:|---:|---:|---:|']
        closest = s.get('pair_closest', {})
        for label, v in sorted(free.items(), key=lambda item: item[1]['min_distance']):
            mine = closest.get(label, {}).get('min_distance')
            lines.append(f'| {label} | {_fmt(v["min_distance"])} | {_fmt(v["time"], 1)} | '
                         f'{_fmt(v["safety_distance"], 4)} | {_fmt(mine)} |')
        lines.append('')
    else:
        lines += [f'No pair would have come closer than its safety distance without '
                  f'coordination (figure `{s["baseline_figure"]}`: the closest pair).', '']
    return lines


def report_text(summary: dict[str, Any]) -> str:
    """Return routes_report.md from the summary."""
    s = summary
    lines = [f'# Route mode end to end: {s["scenario"]["name"]}', '',
             f'Command: `{s["command"]}`', '',
             f'{len(s["robots"])} robots, {s["tasks_per_robot"]} tasks each, seed {s["seed"]}, '
             f'warehouse {s["warehouse"]["columns"]} x {s["warehouse"]["rows"]} aisles '
             f'({s["warehouse"]["spacing"]:g} m, spurs {s["warehouse"]["spur"]:g} m, bays '
             f'{s["warehouse"]["bay"]:g} m), '
             f'windows {s["windows_mode"]}, trackers on the {s["tracker_mode"]}, '
             f'dwell {s["dwell"]:g} s, retry after {s["retry_wait"]:g} s, sim-time limit '
             f'{s["sim_limit"]:g} s; domain {s["domain_id"]}; {_fmt(s["wall_time"], 1)} s '
             'wall.', '',
             '| measure | value |', '|---|---|',
             f'| tasks done | {s["quota_done"]} of {s["tasks_total"]}, and '
             f'{s["extra_tasks_done"]} more by robots past their quota (they keep working '
             'until the last robot is done) |',
             f'| makespan (last arrival - first request) | {_fmt(s["makespan"], 1)} s |',
             f'| throughput | {_fmt(s["throughput_per_hour"], 1)} tasks per hour of sim time |',
             f'| requests answered | {s["requests"]} ({s["granted"]} granted, {s["refused"]} '
             'refused and asked again) |',
             f'| task draws put off (no free station) | {s["deferred_draws"]} |',
             f'| wait per grant (start - request): mean, median, max | '
             f'{_fmt(s["wait_mean"], 2)}, {_fmt(s["wait_median"], 2)}, '
             f'{_fmt(s["wait_max"], 2)} s |',
             f'| longest wait of a task (start - first request) | '
             f'{_fmt(s["task_wait_max"], 2)} s |',
             f'| minimum pair distance (true poses, every instant) | '
             f'{_fmt(s["min_distance"])} m ({s["min_distance_pair"]}, t = '
             f'{_fmt(s["min_distance_time"], 1)} s) against its safety distance '
             f'{_fmt(s["min_distance_safety"], 4)} m |',
             f'| least margin over all pairs (distance - safety distance) | '
             f'{_fmt(s["min_margin"])} m |',
             f'| pairs closer than their safety distance | {len(s["pairs_below_safety"])} |',
             f'| monitor\'s minimum /min_distance | {_fmt(s["monitor_min_distance"])} m |',
             f'| max tube level while tracking | {_fmt(s["max_tube_level"])} '
             f'({s["max_tube_robot"]}, t = {_fmt(s["max_tube_time"], 1)} s) |',
             f'| largest heading error at a departure | '
             f'{_fmt(s["max_departure_heading_error_deg"], 1)} deg |', '',
             '']
    lines += _baseline_lines(s)
    lines += ['## Requests', '',
              '| robot | task | goal | route digest | poses | request [s] | outcome | '
              'start [s] | wait [s] | binding |',
              '|---|---:|---|---|---:|---:|---|---:|---:|---|']
    for r in s['request_log']:
        lines.append(f'| {r["robot"]} | {r["task"]} | {r["goal"]} | '
                     f'`{r["route_digest"][:16]}` | {r["route_poses"]} | '
                     f'{_fmt(r["request_time"], 1)} | {r["outcome"]} | '
                     f'{_fmt(r["start_time"], 3)} | {_fmt(r["wait"], 3)} | '
                     f'{r["binding"] or ""} |')
    lines += ['', '## Tasks', '', '| robot | task | from | to | first request [s] | start [s] | '
              'departure [s] | arrival [s] | refusals | heading error at departure [deg] | '
              'max tube level |', '|---|---:|---|---|---:|---:|---:|---:|---:|---:|---:|']
    for t in s['tasks']:
        lines.append(f'| {t["robot"]} | {t["task"]} | {t["start_station"]} | {t["goal"]} | '
                     f'{_fmt(t["first_request"], 1)} | {_fmt(t["start_time"], 2)} | '
                     f'{_fmt(t["departure_time"], 1)} | {_fmt(t["arrival_time"], 1)} | '
                     f'{t["refusals"]} | {_fmt(t["departure_heading_error_deg"], 1)} | '
                     f'{_fmt(t["max_tube_level"])} |')
    if s['notes']:
        lines += ['', '## Notes', ''] + [f'- {note}' for note in s['notes']]
    return '\n'.join(lines) + '\n'


def write_routes_outputs(run: RoutesRun, driver: RouteDriver, command: str) -> dict[str, Any]:
    """
    Write routes_summary.json, routes_report.md and the baseline figure; return the summary.

    The run's own measures are written first, then again with the baselines (their
    schedules take a while on a large fleet), so what was measured is on disk either way.
    """
    def write(summary: dict[str, Any]) -> None:
        atomic_write_text(run.out_dir / 'routes_summary.json',
                          json.dumps(summary, indent=1, sort_keys=False) + '\n')
        atomic_write_text(run.out_dir / 'routes_report.md', report_text(summary))

    write(summarise(run, driver, command))
    result = route_baselines(run, driver)
    if result is None:
        return summarise(run, driver, command)
    draw_baselines(run.out_dir / BASELINE_FIGURE, result, driver, run.data.sampling_time)
    summary = summarise(run, driver, command, result)
    write(summary)
    return summary


def run_routes(args: argparse.Namespace, out_dir: Path, command: str,
               say: Callable[[str], None]) -> int:
    """
    Run ``experiment --routes online`` into ``out_dir``; returns the exit status.

    0 when every task was done and no pair came closer than its safety distance, 1
    otherwise or when the run failed; :class:`InputError` propagates (status 2).
    """
    source = Path(args.scenario)
    given = load_scenario(source)             # refuses a bad file before anything runs
    parked_stations(given, warehouse_of(given), [plan.name for plan in given.robots])
    scenario_path = fleet_scenario(source, args.robots, out_dir).resolve()
    scenario = load_scenario(scenario_path)
    reused = Path(args.delays) if args.delays else None
    if reused is not None and load_delays(reused).scenario_digest == scenario.digest:
        delays_path = out_dir / 'delays.yaml'
        atomic_write_text(delays_path, reused.read_text(encoding='utf-8'))
        data = load_delays(delays_path)
        say(f'reusing {reused} (scenario digest {scenario.digest[:12]} matches)')
    else:
        if reused is not None:
            say(f'{reused} is not of this fleet\'s scenario: running the offline phase')
        delays_path, data = prepare_route_delays(scenario, out_dir, say)
    run = RoutesRun(args, scenario, scenario_path, data, delays_path.resolve(), out_dir, say)
    try:
        driver = run.execute()
    except (RunError, KeyboardInterrupt) as error:
        if run.driver is not None and run.driver.tick is not None:
            # What was measured up to here is reported (the tasks done so far).
            run.driver.notes.append(f'the run stopped at t = {run.driver.tick * 1e-9:.1f} s: '
                                    f'{str(error) or "interrupted (SIGINT or SIGTERM)"}')
            write_routes_outputs(run, run.driver, command)
        if isinstance(error, KeyboardInterrupt):
            raise
        print(f'experiment: error: {error}', file=sys.stderr)
        return 1
    summary = write_routes_outputs(run, driver, command)
    ok = summary['all_done'] and not summary['pairs_below_safety']
    print(f'{out_dir}: {summary["quota_done"]} of {summary["tasks_total"]} tasks, min distance '
          f'{_fmt(summary["min_distance"])} m (safety {_fmt(summary["min_distance_safety"])} '
          f'm), max tube level {_fmt(summary["max_tube_level"])} (routes_report.md); '
          f'{run.wall_time:.1f} s')
    return 0 if ok else 1
