"""
Benchmark of the fleet simulator: physics alone and the lockstep real-time factor.

Usage::

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST .venv/bin/python benchmarks/bench_lockstep.py \
        [--robots 3 10] [--sim-seconds 60] [--modes physics echo inprocess split]
        [--seed S] [--domain-id D] [--executor single|events] [--repeat N]
        [--against GIT_REF] [--breakdown]

Fleet: N robots on parallel straight lines 2 m apart (20 m each, vD = 0.2 m/s, Ts = 0.1 s,
tau_max = 0.4 s, two slip areas), delays data from ``test/support/fixtures.make_delays`` (a
proportional gain; the real time factor does not depend on the gain). Every robot gets a
plan (``/<robot>/plan``) that departs at t = 1 s, so the trackers really track.

Modes (the real time factor is simulated seconds per wall second, from the first step to
``--sim-seconds``):

* ``physics``: :class:`skidsync_ros.core.sim.physics.FleetSimulator` alone, one command per robot
  and period, no ROS.
* ``echo``: the simulation node with a trivial echo tracker (one cmd_vel per odom, raw
  subscription and a serialized command, so that it costs only its callbacks), all in one
  process and one executor: the cost of the simulation node itself.
* ``inprocess``: the simulation node and N real tracker nodes
  (``skidsync_ros.nodes.tracker``, use_sim_time true) in one process and one executor.
* ``split``: the simulation node in its own process (``python -m
  skidsync_ros.nodes.simulation`` with the delays file as ``--params-file``), the N trackers
  in this process on one executor: two processes, one per core.

Each lockstep run also checks that the simulation waited for every tracker at every step
(``not running`` must stay empty) and prints robot 1's final x (it must have moved).
``--against GIT_REF`` runs every case also with the tree at that commit (``git archive`` of
the package, the benchmarks and test/support, run by its own copy of this benchmark in a
subprocess with ``PYTHONPATH`` on it), alternating with this tree, and prints the ratio of
the real time factors; ``--repeat N`` takes the median of N runs of each. ``--breakdown``
adds, after each ``inprocess`` case, one run with timers around the nodes' callbacks: the
main thread's CPU per step in each part (docs/benchmarks.md, lockstep).
Targets: lockstep real time factor >= 20 for 3 robots, >= 25 for 20 robots (issue 13).
"""

from __future__ import annotations

import argparse
from importlib.util import module_from_spec, spec_from_file_location
import math
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time
from typing import Any, Optional

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

import yaml  # noqa: E402

from skidsync_ros.core.io.delays import (  # noqa: E402
    DelaysData, delays_to_parameters, write_delays)
from skidsync_ros.core.sim.physics import FleetSimulator  # noqa: E402
from skidsync_ros.core.io.scenario import load_scenario, Scenario  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# The test helpers (test/support) by their path, with sys.path unchanged: test/ is not a
# package and the standard library owns the name ``test`` (test/support/__init__.py).
_SUPPORT = spec_from_file_location('support', ROOT / 'test' / 'support' / '__init__.py')
sys.modules['support'] = module_from_spec(_SUPPORT)
_SUPPORT.loader.exec_module(sys.modules['support'])
from support.fixtures import make_delays  # noqa: E402
from support.ros_harness import RosHarness  # noqa: E402

#: DDS domain of the ROS cases: outside the test files' ranges (DOMAIN_RANGES in
#: test/support/ros_harness.py) and the experiment tool's default 80-89.
DOMAIN = 198
SPEED = 0.2
START = 1.0
SAMPLING_TIME = 0.1


def scenario_document(robots: int) -> dict[str, Any]:
    """Build a scenario with ``robots`` parallel 20 m lines and two slip areas."""
    height = 2.0 * robots
    return {
        'name': f'bench_{robots}',
        'robot': {'footprint_width_m': 0.5, 'footprint_length_m': 0.7,
                  'track_gauge_m': 0.45, 'gear_radius_m': 0.08},
        'nominal_speed_mps': SPEED,
        'control': {'sampling_time_s': SAMPLING_TIME, 'max_delay_s': 0.4, 'slip_band': 0.25,
                    'odometry_noise_xy_m': 0.01, 'odometry_noise_theta_rad': 0.01},
        'limits': {'error_x_m': 0.35, 'error_y_m': 0.45, 'error_theta_deg': 60.0,
                   'speed_min_mps': 0.0, 'speed_max_mps': 0.4, 'yaw_rate_max_degps': 35.0},
        'initial_error': {'x_m': 0.1, 'y_m': 0.1, 'theta_deg': 10.0},
        'environment': {
            'bounds_m': [[-2.0, -2.0], [22.0, height]], 'slip_variation_period_s': 5.0,
            'default_mu': 1.0, 'default_variation': 0.1,
            'areas': [
                {'name': 'wet', 'polygon_m': [[3.0, -2.0], [7.0, -2.0], [7.0, height],
                                              [3.0, height]],
                 'mu_left': 0.9, 'mu_right': 1.0, 'variation': 0.1},
                {'name': 'carpet', 'polygon_m': [[10.0, -2.0], [16.0, -2.0], [13.0, height]],
                 'mu_left': 1.1, 'mu_right': 1.05, 'variation': 0.1},
            ]},
        'robots': [{'name': f'robot{i + 1}', 'waypoints_m': [[0.0, 2.0 * i], [20.0, 2.0 * i]]}
                   for i in range(robots)],
    }


def make_case(robots: int, directory: Path) -> tuple[Path, Path, Scenario, DelaysData]:
    """Write the scenario and delays files of an N-robot case."""
    document = scenario_document(robots)
    scenario_path = directory / f'scenario_{robots}.yaml'
    scenario_path.write_text(yaml.safe_dump(document), encoding='utf-8')
    delays = make_delays({r['name']: r['waypoints_m'] for r in document['robots']},
                         speed=SPEED, sampling_time=SAMPLING_TIME)
    delays_path = directory / f'delays_{robots}.yaml'
    write_delays(delays_path, delays)
    return scenario_path, delays_path, load_scenario(scenario_path), delays


def bench_physics(scenario: Scenario, delays: DelaysData, seconds: float,
                  seed: int) -> float:
    """Measure the real time factor of FleetSimulator alone (commands every period, no ROS)."""
    sim = FleetSimulator(scenario, delays.trajectories, seed)
    steps = int(round(seconds / SAMPLING_TIME))
    begin = time.perf_counter()
    for k in range(steps):
        for index, robot in enumerate(sim.robots):
            sim.measured_pose(robot)
            sim.command(robot, SPEED, 0.05 * math.sin(0.1 * k + index))
        sim.step_to((k + 1) * SAMPLING_TIME)
    return seconds / (time.perf_counter() - begin)


def flat_parameters(delays: DelaysData) -> dict[str, Any]:
    """Flatten the delays file into rclpy's dotted parameter names."""
    out: dict[str, Any] = {}

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, dict):
            for key, item in value.items():
                walk(f'{prefix}.{key}' if prefix else str(key), item)
        else:
            out[prefix] = value

    walk('', delays_to_parameters(delays))
    return out


class RosCase(RosHarness):
    """A context on its own domain with one executor, torn down by close()."""

    spin_timeout = 0.05

    def __init__(self, domain_id: int, executor: str = 'single') -> None:
        """Initialise rclpy on ``domain_id`` with a 'single' or 'events' executor."""
        if executor == 'events':
            from rclpy.experimental import EventsExecutor as executor_type
        else:
            from rclpy.executors import SingleThreadedExecutor as executor_type
        super().__init__(domain_id, executor_type)


def plan_node(case: RosCase, delays: DelaysData) -> Any:
    """Make a node latching one plan per robot (departure at START), like the coordinator."""
    from nav_msgs.msg import Path as PathMsg
    from geometry_msgs.msg import PoseStamped
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    node = Node('bench_plans', context=case.context)
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                         reliability=ReliabilityPolicy.RELIABLE)
    node.publishers_kept = []
    for robot, traj in delays.trajectories.items():
        publisher = node.create_publisher(PathMsg, f'/{robot}/plan', latched)
        msg = PathMsg()
        msg.header.frame_id = 'map'
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(START * 1e9), 10 ** 9)
        for (x, y), t in zip(traj.waypoints, traj.times):
            pose = PoseStamped()
            pose.header.frame_id = 'map'
            pose.header.stamp.sec, pose.header.stamp.nanosec = divmod(
                int(round((START + t) * 1e9)), 10 ** 9)
            pose.pose.position.x, pose.pose.position.y = float(x), float(y)
            pose.pose.orientation.w = 1.0
            msg.poses.append(pose)
        publisher.publish(msg)
        node.publishers_kept.append(publisher)
    return node


def tracker_class() -> tuple[Optional[type], str]:
    """Return the tracker node class, or None and why."""
    try:
        from skidsync_ros.nodes import tracker
    except ImportError as error:
        return None, f'skidsync_ros.nodes.tracker cannot be imported ({error})'
    for name in ('Tracker', 'TrackerNode'):
        if hasattr(tracker, name):
            return getattr(tracker, name), ''
    return None, 'skidsync_ros.nodes.tracker has no Tracker node class yet'


def echo_node(case: RosCase, robots: list[str]) -> Any:
    """
    Make a trivial tracker for every robot: one constant cmd_vel per odom.

    Raw (serialized) both ways, so that the echo costs only its callbacks and the cost
    measured is the simulation node's.
    """
    from geometry_msgs.msg import Twist
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from rclpy.serialization import serialize_message
    node = Node('bench_echo', context=case.context)
    twist = Twist()
    twist.linear.x = SPEED
    command = serialize_message(twist)
    for robot in robots:
        publisher = node.create_publisher(Twist, f'/{robot}/cmd_vel', 10)
        node.create_subscription(Odometry, f'/{robot}/odom',
                                 lambda _data, p=publisher: p.publish(command), 10, raw=True)
    return node


def trackers(case: RosCase, cls: type, delays: DelaysData) -> list[Any]:
    """Make one real tracker per robot in namespace /<robot>, under sim time."""
    from rclpy.parameter import Parameter
    params = [Parameter(k, value=v) for k, v in flat_parameters(delays).items()]
    params.append(Parameter('use_sim_time', value=True))
    return [case.add(cls(context=case.context, namespace=f'/{robot}',
                         parameter_overrides=list(params)))
            for robot in delays.robots]


def started_simulation(case: Any, delays: DelaysData, scenario_path: Path, seed: int,
                       seconds: float) -> Any:
    """Add the lockstep simulation node (``seconds`` long) to ``case``; spin until it starts."""
    from rclpy.parameter import Parameter
    from skidsync_ros.nodes.simulation import Simulation
    values = flat_parameters(delays)
    values.update({'scenario_file': str(scenario_path), 'seed': seed, 'end_time': seconds,
                   'startup_wait': 30.0})
    sim = case.add(Simulation(context=case.context, parameter_overrides=[
        Parameter(k, value=v) for k, v in values.items()]))
    while not sim.started:
        case.spin_once()
    return sim


def bench_inprocess(scenario_path: Path, delays: DelaysData, seconds: float, seed: int,
                    domain_id: int, real: bool, executor: str) -> tuple[float, str]:
    """Measure the lockstep real time factor with everything on one executor in this process."""
    case = RosCase(domain_id, executor)
    try:
        if real:
            cls, reason = tracker_class()
            if cls is None:
                return math.nan, reason
            case.add(plan_node(case, delays))
            trackers(case, cls, delays)
        else:
            case.add(echo_node(case, delays.robots))
        sim = started_simulation(case, delays, scenario_path, seed, seconds)
        begin, cpu = time.perf_counter(), time.process_time()
        while not sim.finished:
            case.spin_once()
        wall = time.perf_counter() - begin
        per_step = (time.process_time() - cpu) / sim.step * 1e3
        x = sim.simulator.true_pose(delays.robots[0])[0]
        note = (f'CPU {per_step:.2f} ms/step; not running: '
                f'{sorted(sim.not_running) or "none"}; robot1 x = {x:.2f} m')
        return seconds / wall, note
    finally:
        case.close()


def bench_breakdown(scenario_path: Path, delays: DelaysData, seconds: float, seed: int,
                    domain_id: int, executor: str) -> list[tuple[str, float]]:
    """
    Run the ``inprocess`` case with timers around the nodes' callbacks; return ms per step.

    CPU time of the main thread (``time.thread_time``), where the executor runs every
    callback and rclpy's publish delivers to the subscriptions of the same process. The
    wrappers cost about a microsecond per call, so this run is a little slower than the
    measured one.
    """
    from skidsync_ros.core.online.control import TrackingController
    from skidsync_ros.nodes.simulation import Simulation
    from skidsync_ros.nodes.tracker import TrackerNode
    spent: dict[str, float] = {}
    targets = [(Simulation, '_on_cmd_vel_bytes', 'sim'), (FleetSimulator, 'step_to', 'physics'),
               (Simulation, '_publish', 'sim publish'), (TrackerNode, '_on_odom_bytes', 'odom'),
               (TrackingController, 'step', 'control'),
               (TrackerNode, '_publish_status', 'status'),
               (TrackerNode, '_publish_command', 'command')]
    originals = [(owner, name, getattr(owner, name)) for owner, name, _ in targets]

    def timed(function: Any, label: str) -> Any:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            begin = time.thread_time()
            try:
                return function(*args, **kwargs)
            finally:
                spent[label] = spent.get(label, 0.0) + time.thread_time() - begin
        return wrapper

    for (owner, name, label), (_, _, function) in zip(targets, originals):
        setattr(owner, name, timed(function, label))
    case = RosCase(domain_id, executor)
    try:
        case.add(plan_node(case, delays))
        for node in trackers(case, TrackerNode, delays):
            subscription = node._time_source._clock_sub     # rclpy's /clock subscription
            subscription.callback = timed(subscription.callback, 'clock')
        sim = started_simulation(case, delays, scenario_path, seed, seconds)
        spent.clear()
        begin, cpu = time.perf_counter(), time.thread_time()
        while not sim.finished:
            case.spin_once()
        wall, cpu = time.perf_counter() - begin, time.thread_time() - cpu
    finally:
        case.close()
        for owner, name, function in originals:
            setattr(owner, name, function)
    per_step = {label: value / sim.step * 1e3 for label, value in spent.items()}
    get = per_step.get
    rows = [
        ('main thread CPU per step (all below)', cpu / sim.step * 1e3),
        ('simulation: physics (FleetSimulator.step_to)', get('physics', 0.0)),
        ('simulation: /clock, odom, pose encoded and published', get('sim publish', 0.0)),
        ('simulation: cmd_vel decoded, lockstep bookkeeping',
         get('sim', 0.0) - get('physics', 0.0) - get('sim publish', 0.0)),
        ('trackers: control law (TrackingController.step)', get('control', 0.0)),
        ('trackers: tracker_status built and published', get('status', 0.0)),
        ('trackers: cmd_vel published', get('command', 0.0)),
        ('trackers: odom decoded, checks, tracking_error, tube_level, wheel_speeds',
         get('odom', 0.0) - get('control', 0.0) - get('status', 0.0) - get('command', 0.0)),
        ('trackers: /clock callbacks (time source)', get('clock', 0.0)),
        ('executor, DDS delivery, timers (the rest)',
         cpu / sim.step * 1e3 - get('sim', 0.0) - get('odom', 0.0) - get('clock', 0.0)),
        (f'(this run: RTF {seconds / wall:.1f} with the timers)', math.nan),
    ]
    return rows


def bench_split(scenario_path: Path, delays_path: Path, delays: DelaysData, seconds: float,
                seed: int, domain_id: int, executor: str) -> tuple[float, str]:
    """Measure the lockstep real time factor: simulation process, trackers in this one."""
    from nav_msgs.msg import Odometry
    from rosgraph_msgs.msg import Clock
    cls, reason = tracker_class()
    if cls is None:
        return math.nan, reason
    case = RosCase(domain_id, executor)
    process = None
    try:
        case.add(plan_node(case, delays))
        trackers(case, cls, delays)
        probe = case.add(__import__('rclpy.node', fromlist=['Node']).Node(
            'bench_probe', context=case.context))
        clocks: list[tuple[int, float]] = []
        probe.create_subscription(Clock, '/clock', lambda m: clocks.append(
            (m.clock.sec * 10 ** 9 + m.clock.nanosec, time.perf_counter())), 10)
        last_x = [math.nan]
        probe.create_subscription(Odometry, f'/{delays.robots[0]}/odom',
                                  lambda m: last_x.__setitem__(0, m.pose.pose.position.x), 10)
        env = {**os.environ, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
               'ROS_DOMAIN_ID': str(domain_id)}
        command = [sys.executable, '-m', 'skidsync_ros.nodes.simulation', '--ros-args',
                   '--params-file', str(delays_path), '-p', f'scenario_file:={scenario_path}',
                   '-p', f'seed:={seed}', '-p', f'end_time:={seconds}',
                   '-p', 'startup_wait:=30.0', '-p', f'executor:={executor}',
                   '--log-level', 'warn']
        process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE,
                                   stderr=subprocess.STDOUT, text=True)
        end_ns = int(round(seconds * 1e9))
        cpu: list[tuple[float, float]] = []   # (simulation, this process) at the first step
        while process.poll() is None or not clocks or clocks[-1][0] < end_ns:
            case.spin_once()
            if clocks and not cpu:
                cpu.append((process_cpu(process.pid), time.process_time()))
            if clocks and clocks[-1][0] >= end_ns and len(cpu) == 1:
                cpu.append((process_cpu(process.pid), time.process_time()))
            if process.poll() is not None and process.returncode != 0:
                break
        output = process.communicate()[0]
        if process.returncode != 0 or not clocks or clocks[-1][0] < end_ns or len(cpu) < 2:
            return math.nan, f'simulation process failed ({process.returncode}): {output}'
        steps = len(clocks) - 1
        sim_cpu = (cpu[1][0] - cpu[0][0]) / steps * 1e3
        trackers_cpu = (cpu[1][1] - cpu[0][1]) / steps * 1e3
        wall = clocks[-1][1] - clocks[0][1]
        warnings = [line for line in output.splitlines() if 'not running' in line]
        note = (f'CPU/step: simulation process {sim_cpu:.2f} ms, trackers {trackers_cpu:.2f} '
                f'ms; not running warnings: {len(warnings)}; robot1 odom x = '
                f'{last_x[0]:.2f} m')
        return seconds / wall, note
    finally:
        if process is not None and process.poll() is None:
            process.kill()
            process.communicate()
        case.close()


def process_cpu(pid: int) -> float:
    """Return the CPU seconds (user + system) used so far by process ``pid`` (Linux /proc)."""
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    except OSError:
        return math.nan
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def old_tree(ref: str, directory: Path) -> Path:
    """Extract the package, the benchmarks and test/support at git ``ref`` into a folder."""
    target = directory / 'against'
    target.mkdir()
    archive = subprocess.run(['git', '-C', str(ROOT), 'archive', ref, 'skidsync_ros',
                              'benchmarks', 'test/support'], check=True, capture_output=True)
    subprocess.run(['tar', '-x', '-C', str(target)], input=archive.stdout, check=True)
    return target


def run_old(tree: Path, robots: int, mode: str, args: argparse.Namespace) -> tuple[float, str]:
    """Run one case with the old tree's benchmark in a subprocess; return its RTF and note."""
    command = [sys.executable, str(tree / 'benchmarks' / 'bench_lockstep.py'), '--robots',
               str(robots), '--modes', mode, '--sim-seconds', str(args.sim_seconds),
               '--seed', str(args.seed), '--domain-id', str(args.domain_id),
               '--executor', args.executor]
    env = {**os.environ, 'PYTHONPATH': str(tree), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    done = subprocess.run(command, env=env, capture_output=True, text=True, cwd=tree)
    for line in done.stdout.splitlines():
        fields = line.split(maxsplit=3)
        if len(fields) >= 3 and fields[:2] == [str(robots), mode]:
            try:
                return float(fields[2]), fields[3] if len(fields) > 3 else ''
            except ValueError:
                break
    return math.nan, f'old run failed ({done.returncode}): {done.stderr.strip()[-300:]}'


def run_case(scenario_path: Path, delays_path: Path, scenario: Scenario, delays: DelaysData,
             mode: str, args: argparse.Namespace) -> tuple[float, str]:
    """Run one case with this tree; return its RTF and note."""
    if mode == 'physics':
        return bench_physics(scenario, delays, args.sim_seconds, args.seed), 'FleetSimulator only'
    if mode in ('echo', 'inprocess'):
        return bench_inprocess(scenario_path, delays, args.sim_seconds, args.seed,
                               args.domain_id, mode == 'inprocess', args.executor)
    return bench_split(scenario_path, delays_path, delays, args.sim_seconds, args.seed,
                       args.domain_id, args.executor)


def main(argv: Optional[list[str]] = None) -> int:
    """Run the benchmark and print one line per case (and the old tree's, with --against)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--robots', type=int, nargs='+', default=[3, 10])
    parser.add_argument('--sim-seconds', type=float, default=60.0)
    parser.add_argument('--modes', nargs='+', default=['physics', 'echo', 'inprocess', 'split'],
                        choices=['physics', 'echo', 'inprocess', 'split'])
    parser.add_argument('--seed', type=int, default=2026)
    parser.add_argument('--domain-id', type=int, default=DOMAIN,
                        help=f'DDS domain of the ROS cases (default {DOMAIN})')
    parser.add_argument('--executor', choices=['single', 'events'], default='single',
                        help='executor of every process (the simulation node\'s main picks '
                             'events where available); default single')
    parser.add_argument('--against', metavar='GIT_REF', default='',
                        help='also run every case with the tree at this git commit (its own '
                             'benchmark, in a subprocess, alternating with this tree) and '
                             'print the ratio of the real time factors')
    parser.add_argument('--breakdown', action='store_true',
                        help='after each inprocess case, one more run with timers around '
                             'the callbacks: CPU ms per step of each part')
    parser.add_argument('--repeat', type=int, default=1,
                        help='runs of every case (alternating with --against); the median '
                             'real time factor is printed')
    args = parser.parse_args(argv)
    print(f'executor: {args.executor}')
    print(f'{"robots":>6} {"mode":<10} {"RTF":>8}  notes')
    with tempfile.TemporaryDirectory() as tmp:
        tree = old_tree(args.against, Path(tmp)) if args.against else None
        for robots in args.robots:
            scenario_path, delays_path, scenario, delays = make_case(robots, Path(tmp))
            for mode in args.modes:
                new_runs: list[tuple[float, str]] = []
                old_runs: list[tuple[float, str]] = []
                for _ in range(max(args.repeat, 1)):
                    new_runs.append(run_case(scenario_path, delays_path, scenario, delays,
                                             mode, args))
                    if tree is not None:
                        old_runs.append(run_old(tree, robots, mode, args))
                rtf, note = median_run(new_runs)
                shown = 'skipped' if math.isnan(rtf) else f'{rtf:8.1f}'
                print(f'{robots:>6} {mode:<10} {shown:>8}  {note}', flush=True)
                if tree is not None:
                    old_rtf, old_note = median_run(old_runs)
                    shown = 'failed' if math.isnan(old_rtf) else f'{old_rtf:8.1f}'
                    print(f'{"":>6} {"  at " + args.against[:10]:<10} {shown:>8}  {old_note}')
                    print(f'{"":>6} {"  ratio":<10} {rtf / old_rtf:8.2f}  this tree / '
                          f'{args.against[:10]} (medians of {len(new_runs)} runs each, '
                          'alternating)', flush=True)
                if args.breakdown and mode == 'inprocess':
                    for label, value in bench_breakdown(scenario_path, delays,
                                                        args.sim_seconds, args.seed,
                                                        args.domain_id, args.executor):
                        shown = '' if math.isnan(value) else f'{value:8.3f} ms'
                        print(f'{"":>6}   {shown:>11}  {label}', flush=True)
    return 0


def median_run(runs: list[tuple[float, str]]) -> tuple[float, str]:
    """Return the run of median real time factor (NaN first: a failed run shows)."""
    ordered = sorted(runs, key=lambda run: (not math.isnan(run[0]), run[0]))
    if math.isnan(ordered[0][0]):
        return ordered[0]
    return ordered[len(ordered) // 2]


if __name__ == '__main__':
    sys.exit(main())
