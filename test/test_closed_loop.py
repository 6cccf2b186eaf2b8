"""
Closed-loop tests: the tube on the nonlinear model, and the fleet kept 2 gamma apart.

Pure part (:mod:`skidsync_ros.core.sim.closed_loop`, no ROS):

* one robot of ``config/paper_delays.yaml`` under time-varying slip, random or maximal
  delay and odometry noise (eqs. 1-5): the tube level of the TRUE augmented state stays
  <= 1, the true error and the commands inside Table I; with three times the certified
  slip band the same check reports a level above 1 (so it can fail);
* two robots of a small crossing scenario (offline phase run here, once per module):
  starts granted by the scheduler at the edge of the exact windows keep them >= 2 gamma
  apart, an offset in the middle of a window does not.

ROS part (each run on the first free of two or three ids of the file's ``DOMAIN_RANGES``
entry in test/support/ros_harness.py): the same two robots with the real coordinator
granting through its service, the simulation in lockstep, two trackers and the monitor,
first in-process on one executor (twice: the runs are identical, and equal to the pure
closed loop with the same seed and grants), then each node in its own process over DDS on
loopback.

Every ROS run claims its domain exclusively (``support.ros_harness.claimed_domain``, the
same lock file as the experiment tool's), because with loopback discovery every process of
the machine in one domain is a peer: two runs of this suite at once (two CI clones) would
otherwise share a domain, and the other run's driver, also a lockstep participant named ``driver``,
would acknowledge this run's steps before this driver has seen them (its recorded /clock
then misses ticks).

The driver of the ROS runs is a lockstep participant (docs/design.md, Lockstep): it
acknowledges sim time t_k only once it has the poses of t_k, the answers to the requests it
makes at t_k, the trackers' reports that they hold the plans granted (``tracker_status``
``plan_start``), and the monitor's ``/min_distance`` of t_k; so requests happen at exact
sim times, each tracker follows its grant from t_k+1 on, and every period is observed.
"""

from __future__ import annotations

import copy
import math
import os
from pathlib import Path
import signal
import subprocess
import sys
from typing import Any, Callable, Iterator, Optional

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path as PathMsg
import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64, Header
from std_srvs.srv import Trigger
import yaml

from skidsync_ros.core.sim.closed_loop import (ClosedLoopTrace, FleetTrace, granted_trajectory,
                                               simulate_fleet, simulate_robot)
from skidsync_ros.core.online.control import ARRIVED, trajectory_from_stamps
from skidsync_ros.core.io.delays import DelaysData, delays_to_parameters, load_delays, write_delays
from skidsync_ros.core.online.grants import parse_message
from skidsync_ros.core.online.monitoring import minimum_distance, pairwise_distances
from skidsync_ros.core.offline.pipeline import run_offline
from skidsync_ros.core.io.scenario import load_scenario, parse_scenario, Scenario
from skidsync_ros.core.online.scheduler import earliest_start, windows_for_mode
from skidsync_ros.core.common.trajectory import TimedTrajectory
from skidsync_ros.nodes.coordinator import Coordinator
from skidsync_ros.nodes.monitor import MonitorNode
from skidsync_ros.nodes.rosconv import nanoseconds_from_stamp
from skidsync_ros.nodes.simulation import Simulation
from skidsync_ros.nodes.tracker import TrackerNode
from support.ros_harness import claimed_domain, domain_ids, RosHarness

ROOT = Path(__file__).resolve().parents[1]
PAPER_SCENARIO = ROOT / 'config' / 'paper_scenario.yaml'
PAPER_DELAYS = ROOT / 'config' / 'paper_delays.yaml'
ROBOTS = ('robot1', 'robot2')
LATCHED = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                     reliability=ReliabilityPolicy.RELIABLE)
#: Requests of the ROS runs (sim time, s): robot2 asks inside robot1's window.
REQUESTS = {'robot1': 0.5, 'robot2': 2.0}
SEED = 2027


# ------------------------------------------------------------------------------ fixtures

@pytest.fixture(scope='module')
def paper() -> tuple[DelaysData, Scenario]:
    """Load the shipped delays file and the scenario it was computed from."""
    delays = load_delays(PAPER_DELAYS)
    scenario = load_scenario(PAPER_SCENARIO)
    assert delays.scenario_digest == scenario.digest, 'regenerate config/paper_delays.yaml'
    return delays, scenario


def crossing_document() -> dict[str, Any]:
    """
    Two robots crossing at (2.5, 2.5) at right angles; robot2 turns after the crossing.

    The controller, slip and noise settings are the paper scenario's (one lambda only, to
    keep the synthesis short); two slip areas with different coefficients.
    """
    document = yaml.safe_load(PAPER_SCENARIO.read_text(encoding='utf-8'))
    document['name'] = 'closed_loop_crossing'
    document['tube']['lambda_grid'] = [0.97]
    document['environment'] = {
        'bounds_m': [[-1.0, -1.0], [6.0, 6.0]], 'slip_variation_period_s': 5.0,
        'default_mu': 1.0, 'default_variation': 0.05,
        'areas': [
            {'name': 'west', 'polygon_m': [[-1.0, -1.0], [2.5, -1.0], [2.5, 6.0], [-1.0, 6.0]],
             'mu_left': 1.0, 'mu_right': 1.0, 'variation': 0.10},
            {'name': 'east', 'polygon_m': [[2.5, -1.0], [6.0, -1.0], [6.0, 6.0], [2.5, 6.0]],
             'mu_left': 0.97, 'mu_right': 1.03, 'variation': 0.07}]}
    document['robots'] = [
        {'name': 'robot1', 'waypoints_m': [[0.0, 2.5], [5.0, 2.5]]},
        {'name': 'robot2', 'waypoints_m': [[2.5, 0.0], [2.5, 3.5], [4.5, 4.7]]}]
    return document


class Crossing:
    """The crossing scenario's files and data."""

    def __init__(self, directory: Path) -> None:
        """Write the scenario, run the offline phase, write and reload the delays file."""
        self.scenario_file = directory / 'crossing.yaml'
        self.scenario_file.write_text(yaml.safe_dump(crossing_document()), encoding='utf-8')
        self.scenario = load_scenario(self.scenario_file)
        result = run_offline(self.scenario)
        self.delays_file = directory / 'crossing_delays.yaml'
        write_delays(self.delays_file, result.delays_data())
        self.delays = load_delays(self.delays_file)
        self.windows = self.delays.pair_windows('robot1', 'robot2')
        assert len(self.windows) == 1, self.windows


@pytest.fixture(scope='module')
def crossing(tmp_path_factory: pytest.TempPathFactory) -> Crossing:
    """Build the crossing scenario, its offline phase run once per module (~10-30 s)."""
    return Crossing(tmp_path_factory.mktemp('crossing'))


# ------------------------------------------------------------------------------ checks

def assert_in_tube(trace: ClosedLoopTrace, delays: DelaysData) -> None:
    """Tube level <= 1 (true and measured state), true error and commands in Table I."""
    guaranteed, tracking = trace.guaranteed, trace.tracking
    # Departure at the first period at or after the granted start.
    assert 0.0 <= trace.departure_time - trace.start_time < delays.sampling_time
    assert tracking.sum() > 0.9 * delays.trajectories[trace.robot].duration \
        / delays.sampling_time
    assert trace.states[-1] == ARRIVED
    assert np.all(trace.true_levels[guaranteed] <= 1.0), trace.true_levels[guaranteed].max()
    assert np.all(trace.tube_levels[guaranteed] <= 1.0), trace.tube_levels[guaranteed].max()
    box = np.asarray(delays.error_box)
    assert np.all(np.abs(trace.true_errors[guaranteed]) <= box), \
        np.abs(trace.true_errors[guaranteed]).max(axis=0)
    # Strictly inside the input box: the saturation (which would put v or w on a bound)
    # never engages, as the synthesis' input constraints promise (eq. 13).
    v, w = trace.commands[tracking, 0], trace.commands[tracking, 1]
    assert np.all((delays.speed_min < v) & (v < delays.speed_max)), (v.min(), v.max())
    assert np.all(np.abs(w) < delays.yaw_rate_max), np.abs(w).max()


# ------------------------------------------------------------------------------ pure: tube

PAPER_CASES = [(robot, 100 + 10 * index + variant, slip, delay)
               for index, robot in enumerate(('robot1', 'robot2', 'robot3'))
               for variant, (slip, delay) in enumerate((('random', 'random'),
                                                        ('extreme', 'max'),
                                                        ('random', 'max'),
                                                        ('extreme', 'random')))]


@pytest.mark.parametrize('robot,seed,slip,delay', PAPER_CASES)
def test_paper_robot_stays_in_its_tube(paper: tuple[DelaysData, Scenario], robot: str,
                                       seed: int, slip: str, delay: str) -> None:
    """Eqs. 1-5 with slip, delay and noise: xi' P xi <= c(tau), errors and inputs in bounds."""
    delays, scenario = paper
    trace = simulate_robot(delays, scenario, robot, 1.0, seed, slip, delay)
    assert_in_tube(trace, delays)
    # The run really is perturbed: slip, delay and noise move the error off zero.
    assert np.abs(trace.true_errors[trace.tracking]).max() > 0.01
    assert not np.array_equal(trace.true_poses, trace.measured_poses)


def test_slip_beyond_the_certified_band_leaves_the_tube(paper: tuple[DelaysData,
                                                                     Scenario]) -> None:
    """With +-30 % slip (the tube certifies +-10 %), the same check reports a level > 1."""
    delays, _ = paper
    document = yaml.safe_load(PAPER_SCENARIO.read_text(encoding='utf-8'))
    document['control']['slip_band'] = 0.3
    environment = document['environment']
    environment['default_variation'] = 0.3
    for area in environment['areas']:
        area.update(mu_left=1.0, mu_right=1.0, variation=0.3)
    rough = parse_scenario(copy.deepcopy(document), file='<rough floor>')
    levels = [simulate_robot(delays, rough, robot, 1.0, 100 + index, 'extreme', 'max')
              for index, robot in enumerate(delays.robots)]
    worst = max(float(np.nanmax(trace.true_levels[trace.tracking])) for trace in levels)
    assert worst > 1.0


# ------------------------------------------------------------------------------ pure: fleet

def scheduled_starts(delays: DelaysData, first: str, second: str, first_start: float,
                     request: float) -> dict[str, float]:
    """``first`` departs at its request; ``second`` asks at ``request`` (exact windows)."""
    decision = earliest_start(request, {first: first_start}, second,
                              windows_for_mode(delays, 'exact'))
    return {first: first_start, second: decision.start_time}


@pytest.mark.parametrize('first,second,slip,delay,seed', [
    ('robot1', 'robot2', 'extreme', 'max', 7), ('robot1', 'robot2', 'random', 'random', 8),
    ('robot2', 'robot1', 'extreme', 'max', 9), ('robot2', 'robot1', 'random', 'max', 10)])
def test_scheduled_starts_keep_two_gamma(crossing: Crossing, first: str, second: str,
                                         slip: str, delay: str, seed: int) -> None:
    """The scheduler's start at the window edge keeps the pair >= 2 gamma apart."""
    delays = crossing.delays
    starts = scheduled_starts(delays, first, second, 0.5, 2.0)
    # The request lies inside the window, so the grant is its right end exactly.
    (_, high), = delays.pair_windows(first, second)
    assert starts[second] == 0.5 + high
    run = simulate_fleet(delays, crossing.scenario, starts, seed, slip, delay)
    assert run.min_distance >= delays.safety_distance, run.min_distance
    for trace in run.traces.values():
        assert_in_tube(trace, delays)


@pytest.mark.parametrize('slip,delay,seed', [('extreme', 'max', 7), ('random', 'random', 8)])
def test_offset_inside_a_window_comes_too_close(crossing: Crossing, slip: str, delay: str,
                                                seed: int) -> None:
    """Converse: an offset in the middle of the forbidden window violates 2 gamma."""
    delays = crossing.delays
    (low, high), = crossing.windows
    starts = {'robot1': 0.5, 'robot2': 0.5 + 0.5 * (low + high)}
    run = simulate_fleet(delays, crossing.scenario, starts, seed, slip, delay)
    assert run.min_distance < delays.safety_distance, run.min_distance
    for trace in run.traces.values():       # each robot tracked its tube as before
        assert_in_tube(trace, delays)


# ------------------------------------------------------------------------------ ROS helpers

def flatten(prefix: str, value: Any) -> Iterator[tuple[str, Any]]:
    """Nested parameter mappings as rclpy's dotted names."""
    if isinstance(value, dict):
        for key, item in value.items():
            yield from flatten(f'{prefix}.{key}' if prefix else str(key), item)
    else:
        yield prefix, value


def parameters(delays: DelaysData, **own: Any) -> list[Parameter]:
    """Return the delays file as parameter overrides, plus a node's own parameters."""
    values = dict(flatten('', delays_to_parameters(delays)))
    values.update(own)
    return [Parameter(key, value=value) for key, value in values.items()]


def expected_run(crossing: Crossing) -> tuple[dict[str, float], float]:
    """Grants the coordinator will give for REQUESTS (the pure scheduler), and end_time."""
    delays = crossing.delays
    # The coordinator's clock is the sim time in nanoseconds, read as seconds.
    requests = {robot: int(round(t * 1e9)) * 1e-9 for robot, t in REQUESTS.items()}
    starts = scheduled_starts(delays, 'robot1', 'robot2', requests['robot1'],
                              requests['robot2'])
    end = max(starts[r] + delays.trajectories[r].duration for r in ROBOTS) + 1.0
    return starts, math.ceil(end / delays.sampling_time) * delays.sampling_time


class Driver(Node):
    """
    The experiment driver: a lockstep participant that makes the requests.

    Call :meth:`poll` after every spin; it acknowledges the current sim time once
    everything of that period has been observed (see the module docstring).
    """

    def __init__(self, delays: DelaysData, requests: dict[str, float], exact_rounds: bool,
                 **kwargs: Any) -> None:
        """
        Subscribe to /clock, poses, plans and /min_distance; one client per robot.

        With ``exact_rounds`` every period t_k, from the first, is complete when a
        ``/min_distance`` equal to the distance of the poses of t_k has arrived (the
        monitor's round of t_k; for a monitor that sees every pose from the start, as in
        one process). Otherwise a period is complete when any new ``/min_distance`` has
        arrived since the previous one, from the first ``/min_distance`` or the first
        request on (a monitor process may miss the first periods while DDS discovery
        completes).
        """
        super().__init__('driver', **kwargs)
        self.exact_rounds = exact_rounds
        self.period_ns = int(round(delays.sampling_time * 1e9))
        self.requests = {robot: int(round(t * 1e9)) for robot, t in requests.items()}
        self.clock_ns: Optional[int] = None
        self.acked: list[int] = []
        self.poses: dict[str, list[tuple[int, float, float, float, float]]] = {
            robot: [] for robot in ROBOTS}
        self.plans: dict[str, int] = {}
        self.plan_messages: dict[str, PathMsg] = {}
        self.nominal_speed = delays.nominal_speed
        self.held: dict[str, str] = {}      # plan_start of each tracker's latest status
        self.min_distances: list[float] = []
        self.matched: list[tuple[int, float]] = []     # (t_k, /min_distance awaited)
        self.grants: dict[str, dict[str, str]] = {}
        self.futures: dict[str, Any] = {}
        self._used = -1
        self.clients_ = {robot: self.create_client(Trigger, f'/{robot}/request_start')
                         for robot in ROBOTS}
        # Created once this node's own subscriptions have matched the simulation's
        # publishers (:meth:`_ensure_ack_publisher`): the simulation starts only when it
        # sees a /lockstep_ack publisher, so the first /clock and poses cannot be lost to
        # the discovery race (a reader that matches a moment after the writer).
        self.ack_pub: Optional[Any] = None
        self._inputs = [self.create_subscription(Clock, '/clock', self._on_clock, 10)]
        self.create_subscription(Float64, '/min_distance',
                                 lambda msg: self.min_distances.append(msg.data), 100)
        for robot in ROBOTS:
            self._inputs.append(self.create_subscription(
                PoseStamped, f'/{robot}/pose', lambda msg, r=robot: self._on_pose(r, msg), 100))
            self.create_subscription(PathMsg, f'/{robot}/plan',
                                     lambda msg, r=robot: self._on_plan(r, msg), LATCHED)
            self.create_subscription(DiagnosticStatus, f'/{robot}/tracker_status',
                                     lambda msg, r=robot: self._on_status(r, msg), 100)

    def _on_clock(self, msg: Clock) -> None:
        self.clock_ns = nanoseconds_from_stamp(msg.clock)

    def _on_pose(self, robot: str, msg: PoseStamped) -> None:
        pose = msg.pose
        self.poses[robot].append((nanoseconds_from_stamp(msg.header.stamp), pose.position.x,
                                  pose.position.y, pose.orientation.z, pose.orientation.w))

    def _on_status(self, robot: str, msg: DiagnosticStatus) -> None:
        self.held[robot] = next((kv.value for kv in msg.values if kv.key == 'plan_start'),
                                '')

    def _on_plan(self, robot: str, msg: PathMsg) -> None:
        if msg.poses:
            self.plans[robot] = nanoseconds_from_stamp(msg.header.stamp)
            self.plan_messages[robot] = msg

    def reference(self, robot: str) -> tuple[TimedTrajectory, float]:
        """Rebuild the timed reference and start from the plan, as the tracker does."""
        msg = self.plan_messages[robot]
        start = nanoseconds_from_stamp(msg.header.stamp)
        positions = [(p.pose.position.x, p.pose.position.y) for p in msg.poses]
        offsets = [(nanoseconds_from_stamp(p.header.stamp) - start) * 1e-9 for p in msg.poses]
        return trajectory_from_stamps(positions, offsets, self.nominal_speed), start * 1e-9

    def _ensure_ack_publisher(self) -> bool:
        """Create the /lockstep_ack publisher once /clock and every pose topic matched."""
        if self.ack_pub is None and all(sub.get_publisher_count() > 0 for sub in self._inputs):
            self.ack_pub = self.create_publisher(Header, '/lockstep_ack', 10)
        return self.ack_pub is not None

    def poll(self, request_ready: Callable[[int], bool] = lambda t: True) -> None:
        """Make the requests due now and acknowledge the period once it is complete."""
        if not self._ensure_ack_publisher():
            return
        if self.ack_pub.get_subscription_count() == 0:
            return      # an ack sent before the writer matched the simulation would be lost
        t = self.clock_ns
        if t is None or (self.acked and t <= self.acked[-1]):
            return
        if any(not poses or poses[-1][0] != t for poses in self.poses.values()):
            return
        for robot, request in self.requests.items():
            if request == t and robot not in self.futures:
                if not request_ready(t):
                    return
                self.futures[robot] = self.clients_[robot].call_async(Trigger.Request())
        for robot, future in self.futures.items():
            if not future.done():
                return
            response = future.result()
            assert response.success, response.message
            self.grants[robot] = parse_message(response.message)
            start = self.plans.get(robot)
            granted = float(self.grants[robot]['start_time'])
            if start is None or abs(start - granted * 1e9) > 1.0:
                return                  # the latched plan of the grant has not arrived
            seconds, nanoseconds = divmod(start, 1_000_000_000)
            if self.held.get(robot) != f'{seconds}.{nanoseconds:09d}':
                return                  # its tracker does not hold the plan yet
        positions = {robot: poses[-1][1:3] for robot, poses in self.poses.items()}
        expected = minimum_distance(pairwise_distances(positions, list(ROBOTS))[1])
        if self.exact_rounds or self.min_distances or any(request <= t for request
                                                          in self.requests.values()):
            if self.exact_rounds:
                index = next((i for i in range(self._used + 1, len(self.min_distances))
                              if self.min_distances[i] == expected), None)
                if index is None:
                    self._check_pairing(expected)
                    return              # the monitor has not published this period yet
            elif len(self.min_distances) > self._used + 1:
                index = len(self.min_distances) - 1
            else:
                return                  # the monitor has not published since the last one
            self._used = index
            self.matched.append((t, self.min_distances[index]))
        header = Header(frame_id='driver')
        header.stamp.sec, header.stamp.nanosec = divmod(t, 1_000_000_000)
        self.ack_pub.publish(header)
        self.acked.append(t)

    def _check_pairing(self, expected: float) -> None:
        """
        Fail at once if the monitor's newest distance pairs poses of different periods.

        The contract (docs/design.md, monitor) is the distance between the poses of the
        same instant; a round that pairs one robot's pose of t_k with the other's of
        t_k-1 would never match, and the lockstep would stall.
        """
        if len(self.min_distances) <= self._used + 1 or any(len(p) < 2
                                                            for p in self.poses.values()):
            return
        newest = self.min_distances[-1]
        (a, b) = ROBOTS
        for old, new in ((a, b), (b, a)):
            mixed = {old: self.poses[old][-2][1:3], new: self.poses[new][-1][1:3]}
            crossed = minimum_distance(pairwise_distances(mixed, list(ROBOTS))[1])
            if newest == crossed != expected:
                raise AssertionError(
                    f'/min_distance at t = {self.clock_ns} ns is {newest!r}: the distance '
                    f'between {new} at t_k and {old} at t_k-1, not {expected!r} (same '
                    'instant); the monitor pairs poses of different periods')

    def describe(self) -> str:
        """Return the driver's state, for failure messages."""
        last = {robot: poses[-1][0] if poses else None for robot, poses in self.poses.items()}
        return (f'clock {self.clock_ns}, last ack {self.acked[-1] if self.acked else None}, '
                f'last poses {last}, plans {self.plans}, grants {sorted(self.grants)}, '
                f'{len(self.min_distances)} /min_distance (matched up to {self._used}): '
                f'{self.min_distances[-3:]}')

    def pose_table(self, robot: str) -> np.ndarray:
        """Rows (t_k [ns], x, y, qz, qw) of the robot's true poses, one per period."""
        return np.array(self.poses[robot], dtype=float)


def pure_pose_table(run: FleetTrace, robot: str) -> np.ndarray:
    """Return the pure run's true poses in the form of :meth:`Driver.pose_table`."""
    trace = run.traces[robot]
    theta = trace.true_poses[:, 2]
    return np.column_stack([np.round(run.times * 1e9), trace.true_poses[:, 0],
                            trace.true_poses[:, 1], np.sin(0.5 * theta), np.cos(0.5 * theta)])


# ------------------------------------------------------------------------------ ROS in-process

class InProcessRun(RosHarness):
    """Every node of one lockstep run on the harness's executor; the driver polls each spin."""

    guard = 120.0                # only turns a hang into a failure
    spin_timeout = 0.05

    def __init__(self, crossing: Crossing, domain: int, end_time: float) -> None:
        """Add the coordinator, the trackers, the monitor, the driver and the simulation."""
        super().__init__(domain)
        delays = crossing.delays
        context = self.context
        self.coordinator = self.add(Coordinator(context=context, parameter_overrides=parameters(
            delays, use_sim_time=True)))
        for robot in ROBOTS:
            self.add(TrackerNode(context=context, namespace=f'/{robot}',
                                 parameter_overrides=parameters(delays, use_sim_time=True)))
        self.monitor = self.add(MonitorNode(context=context, parameter_overrides=parameters(
            delays, use_sim_time=True)))
        self.driver = self.add(Driver(delays, REQUESTS, True, context=context))
        self.sim = self.add(Simulation(context=context, parameter_overrides=parameters(
            delays, scenario_file=str(crossing.scenario_file), seed=SEED, end_time=end_time,
            lockstep_participants=['driver'], lockstep_timeout=60.0, startup_wait=30.0)))

    def coordinator_at(self, t: int) -> bool:
        """Return whether the coordinator's clock reads ``t`` (ns)."""
        return self.coordinator.get_clock().now().nanoseconds == t

    def spin_once(self) -> None:
        """Spin once, then let the driver request and acknowledge."""
        super().spin_once()
        self.driver.poll(self.coordinator_at)

    def describe(self) -> str:
        """Return the driver's state."""
        return f': {self.driver.describe()}'


def run_in_process(crossing: Crossing, domain_id: int, end_time: float) -> dict[str, Any]:
    """One lockstep run with every node on one executor; return what the driver saw."""
    run = InProcessRun(crossing, domain_id, end_time)
    try:
        sim, driver = run.sim, run.driver
        end_ns = int(round(end_time * 1e9))
        run.spin_until(lambda: sim.finished and driver.acked and driver.acked[-1] == end_ns,
                       what='the end of the lockstep run')
        assert sim.not_running == set()
        grants = run.coordinator.book.grants()
        return {'poses': {robot: driver.pose_table(robot) for robot in ROBOTS},
                'starts': {robot: grants[robot].start_time for robot in ROBOTS},
                'requests': {robot: grants[robot].request_time for robot in ROBOTS},
                'matched': list(driver.matched), 'rounds': run.monitor.rounds,
                'acked': list(driver.acked)}
    finally:
        run.close()


def test_coordinator_grants_keep_two_gamma_in_lockstep(crossing: Crossing) -> None:
    """Real coordinator, simulation, trackers and monitor on one executor, twice."""
    delays = crossing.delays
    expected_starts, end_time = expected_run(crossing)
    with claimed_domain(domain_ids(__file__, 2)) as domain:
        first = run_in_process(crossing, domain, end_time)
    with claimed_domain(domain_ids(__file__, 2)) as domain:
        second = run_in_process(crossing, domain, end_time)
    # The coordinator granted what the pure scheduler gives for the same requests.
    assert first['requests'] == {robot: int(round(t * 1e9)) * 1e-9
                                 for robot, t in REQUESTS.items()}
    assert first['starts'] == expected_starts
    # Every period was observed: the monitor published the distance of the poses of every
    # period, and all are >= 2 gamma.
    period_ns = int(round(delays.sampling_time * 1e9))
    end_ns = int(round(end_time * 1e9))
    for run in (first, second):
        assert run['acked'] == list(range(0, end_ns + 1, period_ns))
        assert [t for t, _ in run['matched']] == run['acked']
    distances = np.array([d for _, d in first['matched']])
    assert distances.min() >= delays.safety_distance, distances.min()
    # Lockstep determinism: the same seed gives identical trajectories ...
    for robot in ROBOTS:
        np.testing.assert_array_equal(first['poses'][robot], second['poses'][robot])
    assert first['matched'] == second['matched']
    # ... equal, bit for bit, to the pure closed loop with the same seed and grants (each
    # tracker holds its plan from the period after its request).
    plan_times = {robot: t + delays.sampling_time for robot, t in REQUESTS.items()}
    pure = simulate_fleet(delays, crossing.scenario, first['starts'], SEED,
                          duration=end_time, plan_times=plan_times)
    for robot in ROBOTS:
        np.testing.assert_array_equal(first['poses'][robot], pure_pose_table(pure, robot))
    np.testing.assert_array_equal(distances, pure.min_distances)
    # The robots did cross: both moved their whole route.
    for robot in ROBOTS:
        goal = delays.trajectories[robot].waypoints[-1]
        assert np.linalg.norm(first['poses'][robot][-1, 1:3] - goal) < 0.35


def test_pure_run_reproduces_the_tracker_plan(crossing: Crossing) -> None:
    """The pure closed loop rebuilds the granted plan exactly as the tracker does."""
    trajectory = crossing.delays.trajectories['robot2']
    start = 0.5 + crossing.windows[0][1]
    rebuilt, held = granted_trajectory(trajectory, start, crossing.delays.nominal_speed)
    start_ns = int(round(start * 1e9))
    assert held == start_ns * 1e-9
    stamps = [int(round((start + float(t)) * 1e9)) for t in trajectory.times]
    assert rebuilt.times.tolist() == [(s - start_ns) * 1e-9 for s in stamps]
    assert np.array_equal(rebuilt.waypoints, trajectory.waypoints)


# ------------------------------------------------------------------------------ ROS processes

def node_command(module: str, delays_file: Path, *arguments: str) -> list[str]:
    """``python -m skidsync_ros.nodes.<module> --ros-args --params-file DELAYS ...``."""
    return [sys.executable, '-m', f'skidsync_ros.nodes.{module}', '--ros-args',
            '--params-file', str(delays_file), *arguments]


class ProcessRun(RosHarness):
    """The driver in this process, every other node in its own process logging to a file."""

    guard = 180.0                # only turns a hang into a failure
    spin_timeout = 0.05

    def __init__(self, delays: DelaysData, domain: int, directory: Path,
                 env: dict[str, str]) -> None:
        """Add the driver; the processes (:meth:`start`) log to ``directory``/NAME.log."""
        super().__init__(domain)
        self.driver = self.add(Driver(delays, REQUESTS, False, context=self.context))
        self.directory = directory
        self.env = env
        self.processes: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Any] = {}

    def start(self, name: str, command: list[str]) -> None:
        """Start the process ``name``."""
        self.logs[name] = open(self.directory / f'{name}.log', 'w', encoding='utf-8')
        self.processes[name] = subprocess.Popen(command, env=self.env, stdout=self.logs[name],
                                                stderr=subprocess.STDOUT)

    def output(self) -> str:
        """Return the last lines of every process's log."""
        text = []
        for name, log in self.logs.items():
            log.flush()
            lines = Path(log.name).read_text(encoding='utf-8', errors='replace').splitlines()
            text.append(f'--- {name} (rc {self.processes[name].poll()})\n'
                        + '\n'.join(lines[-15:]))
        return '\n'.join(text)

    def spin_once(self) -> None:
        """Check that the processes run and are alone in the domain; spin; let the driver act."""
        assert all(p.poll() in (None, 0) for p in self.processes.values()), self.output()
        # Only this run's simulation and driver: a second one in the domain would drive or
        # acknowledge this run's steps.
        for topic in ('/clock', '/lockstep_ack'):
            assert self.driver.count_publishers(topic) <= 1, (
                f'{self.driver.count_publishers(topic)} publishers of {topic} in domain '
                f'{self.domain_id}: another run shares it')
        super().spin_once()
        self.driver.poll()

    def describe(self) -> str:
        """Return the driver's state and the processes' logs."""
        return f': {self.driver.describe()}\n{self.output()}'

    def stop_processes(self) -> None:
        """SIGINT every process still running (SIGKILL after 15 s); close the logs."""
        for process in self.processes.values():
            if process.poll() is None:
                process.send_signal(signal.SIGINT)
        for process in self.processes.values():
            try:
                process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        for log in self.logs.values():
            log.close()


@pytest.fixture
def process_domain() -> Iterator[int]:
    """Hold a domain for the multi-process run, for as long as the test runs."""
    with claimed_domain(domain_ids(__file__, 3)) as domain:
        yield domain


def test_nodes_in_separate_processes_keep_two_gamma(crossing: Crossing, tmp_path: Path,
                                                    process_domain: int) -> None:
    """Simulation, coordinator, trackers and monitor as processes over loopback DDS."""
    delays = crossing.delays
    _, end_time = expected_run(crossing)
    domain_id = process_domain
    env = {**os.environ, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'ROS_DOMAIN_ID': str(domain_id), 'PYTHONUNBUFFERED': '1'}
    sim_time = ['-p', 'use_sim_time:=true']
    commands = {
        'coordinator': node_command('coordinator', crossing.delays_file, *sim_time),
        'monitor': node_command('monitor', crossing.delays_file, *sim_time),
        **{f'tracker_{robot}': node_command('tracker', crossing.delays_file, '-r',
                                            f'__ns:=/{robot}', *sim_time)
           for robot in ROBOTS}}
    simulation = node_command(
        'simulation', crossing.delays_file, '-p', f'scenario_file:={crossing.scenario_file}',
        '-p', f'seed:={SEED}', '-p', f'end_time:={end_time}',
        '-p', 'lockstep_participants:=[driver]', '-p', 'lockstep_timeout:=60.0',
        '-p', 'startup_wait:=60.0',
        # The first step only once its readers have matched: /clock the coordinator, the
        # monitor, both trackers and the driver; the poses the monitor and the driver (the
        # monitor would otherwise miss the first periods, and the driver, which waits for
        # its /min_distance from the first request on, would wait for it in vain).
        '-p', 'clock_subscribers:=5', '-p', 'pose_subscribers:=2')
    run = ProcessRun(delays, domain_id, tmp_path, env)
    driver = run.driver
    try:
        for name, command in commands.items():
            run.start(name, command)
        run.spin_until(lambda: all(client.service_is_ready()
                                   for client in driver.clients_.values())
                       and driver.count_publishers('/min_distance') > 0
                       and all(driver.count_subscribers(f'/{r}/pose') >= 2
                               and driver.count_publishers(f'/{r}/cmd_vel') >= 1
                               for r in ROBOTS),
                       what='the nodes coming up')
        run.start('simulation', simulation)
        end_ns = int(round(end_time * 1e9))
        run.spin_until(lambda: run.processes['simulation'].poll() is not None
                       and bool(driver.acked) and driver.acked[-1] >= end_ns - driver.period_ns,
                       what='the end of the lockstep run')
        assert run.processes['simulation'].returncode == 0, run.output()
    finally:
        run.stop_processes()
        run.close()
    period_ns = driver.period_ns
    simulation_log = (tmp_path / 'simulation.log').read_text(encoding='utf-8')
    # Every reader had matched before the first step, and the driver was never dropped.
    assert 'too few subscriptions' not in simulation_log, simulation_log
    assert 'no longer waiting' not in simulation_log, simulation_log
    assert driver.acked == list(range(0, driver.acked[-1] + 1, period_ns))
    # The monitor published at least once per period from the first request to the end
    # (the driver waited for it), and every /min_distance is >= 2 gamma ...
    monitored = [t for t, _ in driver.matched]
    assert monitored and monitored[0] <= int(round(REQUESTS['robot1'] * 1e9))
    assert monitored == list(range(monitored[0], monitored[-1] + 1, period_ns))
    assert monitored[-1] >= end_ns - period_ns
    assert len(driver.min_distances) >= len(monitored)
    assert min(driver.min_distances) >= delays.safety_distance, min(driver.min_distances)
    # ... and so is the distance of the true poses of every period.
    tables = {robot: driver.pose_table(robot) for robot in ROBOTS}
    count = min(len(table) for table in tables.values())
    assert count >= len(driver.acked)
    same_instant = np.linalg.norm(tables['robot1'][:count, 1:3]
                                  - tables['robot2'][:count, 1:3], axis=1)
    assert same_instant.min() >= delays.safety_distance, same_instant.min()
    # Across processes too the lockstep run is the pure closed loop with the same seed and
    # the plans the trackers held (from the period after each request), bit for bit.
    pure = simulate_fleet(delays, crossing.scenario, REQUESTS, SEED, duration=end_time,
                          plan_times={robot: t + delays.sampling_time
                                      for robot, t in REQUESTS.items()},
                          references={robot: driver.reference(robot) for robot in ROBOTS})
    for robot in ROBOTS:
        np.testing.assert_array_equal(tables[robot][:count],
                                      pure_pose_table(pure, robot)[:count])
    # The grants are the scheduler's for the coordinator's request times; both robots
    # departed and arrived.
    starts = {robot: float(driver.grants[robot]['start_time']) for robot in ROBOTS}
    assert starts['robot2'] > float(driver.grants['robot2']['request_time'])
    for robot in ROBOTS:
        goal = delays.trajectories[robot].waypoints[-1]
        assert np.linalg.norm(driver.pose_table(robot)[-1, 1:3] - goal) < 0.35
