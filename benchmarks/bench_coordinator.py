"""
Benchmark of the coordinator: solve time, service latency, exact-vs-hull makespan.

Run from the repository root::

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST .venv/bin/python benchmarks/bench_coordinator.py

Sections:

1. Scheduler solve time (eqs. 37-41): the HiGHS MILP alone, the exact rule alone, and the
   production path (both, cross-checked), with 2 and 19 robots already granted.
2. Service round-trip latency of ``/<robot>/request_start`` with fleets of 3 and 20 robots,
   coordinator in-process (same rclpy Context) and in its own process (DDS over loopback),
   without and with a state file (fsync per grant). Sim time through /clock makes every
   grant expire between rounds, so every measured call is a new grant; the k-th call of a
   round is scheduled against k-1 active grants. Target: p99 < 20 ms with 20 robots.
3. Makespan, exact windows (union) vs the paper's hull (eq. 36): 200 seeded random request
   sequences on a generated 10-robot fleet; time until the last robot arrives. With
   ``config/paper_delays.yaml`` present, also the paper's scenario (robot 1 at t = 0,
   robots 2 and 3 in [0, 60] s).
"""

from __future__ import annotations

import argparse
import contextlib
from importlib.util import module_from_spec, spec_from_file_location
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import threading
import time
from typing import Any, Callable, Iterator, Optional

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# The test helpers (test/support) by their path, with sys.path unchanged: test/ is not a
# package and the standard library owns the name ``test`` (test/support/__init__.py).
_SUPPORT = spec_from_file_location('support', ROOT / 'test' / 'support' / '__init__.py')
sys.modules['support'] = module_from_spec(_SUPPORT)
_SUPPORT.loader.exec_module(sys.modules['support'])

from skidsync_ros.core.io.delays import DelaysData, load_delays, write_delays  # noqa: E402
from skidsync_ros.core.online.grants import GrantBook, parse_message  # noqa: E402
from skidsync_ros.core.online.scheduler import (  # noqa: E402
    earliest_start, earliest_start_lp, earliest_start_rule, windows_for_mode)
from support.fixtures import make_delays  # noqa: E402
from support.ros_harness import ThreadedRosHarness  # noqa: E402

#: DDS domains of the latency runs: outside the test files' ranges (DOMAIN_RANGES in
#: test/support/ros_harness.py) and the experiment tool's default 80-89.
DOMAIN_IN_PROCESS = 38
DOMAIN_CROSS_PROCESS = 39


def synthetic_fleet(count: int, seed: int) -> DelaysData:
    """Robots on random 15-40 m lines (75-200 s) with random merged forbidden windows."""
    rng = np.random.default_rng(seed)
    robots = [f'robot{k + 1}' for k in range(count)]
    waypoints = {}
    for k, robot in enumerate(robots):
        length = float(rng.uniform(15.0, 40.0))
        angle = float(rng.uniform(-np.pi, np.pi))
        start = rng.uniform(-10.0, 10.0, 2)
        waypoints[robot] = [list(start), list(start + length * np.array(
            [np.cos(angle), np.sin(angle)]))]
    windows = {}
    for i in range(count):
        for j in range(i + 1, count):
            if rng.random() < 0.4:
                continue
            raw = sorted((round(c - w, 3), round(c + w, 3)) for c, w in zip(
                rng.uniform(-80.0, 80.0, 3), rng.uniform(5.0, 25.0, 3)))
            merged = [raw[0]]
            for lo, hi in raw[1:int(rng.integers(1, 4))]:
                if lo <= merged[-1][1]:
                    merged[-1] = (merged[-1][0], max(merged[-1][1], hi))
                else:
                    merged.append((lo, hi))
            windows[(robots[i], robots[j])] = merged
    return make_delays(waypoints, windows=windows)


def percentiles(samples: list[float]) -> str:
    """Format p50, p99 and max of durations in seconds as milliseconds."""
    values = np.asarray(samples) * 1e3
    return (f'p50 {np.percentile(values, 50):7.2f} ms  p99 {np.percentile(values, 99):7.2f} ms'
            f'  max {values.max():7.2f} ms  (n={len(values)})')


# --- 1. solve time ----------------------------------------------------------------------

def bench_solve(samples: int) -> None:
    """Time the MILP, the rule and the production path on random granted sets."""
    print('\n== 1. scheduler solve time (one request against k active grants)')
    for count in (3, 20):
        data = synthetic_fleet(count, 100 + count)
        windows_of = windows_for_mode(data, 'exact')
        rng = np.random.default_rng(count)
        cases = []
        for _ in range(samples):
            robot = data.robots[-1]
            granted = {r: float(rng.uniform(0.0, 60.0)) for r in data.robots[:-1]}
            cases.append((float(rng.uniform(0.0, 60.0)), granted, robot))
        for name, function in (('MILP (HiGHS)', earliest_start_lp),
                               ('exact rule', earliest_start_rule),
                               ('production (both)', earliest_start)):
            times = []
            for request, granted, robot in cases:
                begin = time.perf_counter()
                try:
                    function(request, granted, robot, windows_of)
                except Exception as error:  # noqa: BLE001 - infeasible draws are timed too
                    if type(error).__name__ != 'NoFeasibleStartError':
                        raise
                times.append(time.perf_counter() - begin)
            print(f'  {count - 1:2d} active  {name:18s} {percentiles(times)}')


# --- 2. service latency -----------------------------------------------------------------

class ClientSide(ThreadedRosHarness):
    """A client node (and a /clock publisher) in its own context, spun in a thread."""

    def __init__(self, domain: int) -> None:
        """Create the context on ``domain``, start spinning, add the client node."""
        super().__init__(domain)
        self.node = self.add_tester('bench_client')

    def publish_clock(self, seconds: float) -> None:
        """Publish /clock at a whole number of seconds."""
        from rosgraph_msgs.msg import Clock
        message = Clock()
        message.clock.sec = int(seconds)
        self.clock_pub.publish(message)


def timed_call(client: Any) -> tuple[float, Any]:
    """Call a Trigger service; return the round-trip time and the response."""
    from std_srvs.srv import Trigger
    done = threading.Event()
    begin = time.perf_counter()
    future = client.call_async(Trigger.Request())
    future.add_done_callback(lambda _f: done.set())
    if not done.wait(30.0):
        raise RuntimeError(f'no answer from {client.srv_name}')
    return time.perf_counter() - begin, future.result()


def run_rounds(side: ClientSide, robots: list[str], rounds: int,
               clock_reached: Callable[[float], bool]) -> list[float]:
    """Run rounds of one request per robot; the clock jumps 10^4 s between rounds."""
    from std_srvs.srv import Trigger
    clients = {r: side.node.create_client(Trigger, f'/{r}/request_start') for r in robots}
    for client in clients.values():
        if not client.wait_for_service(timeout_sec=30.0):
            raise RuntimeError(f'no service {client.srv_name}')
    latencies = []
    for index in range(rounds + 1):          # round 0 warms up and is not counted
        now = 1000.0 + 1e4 * index
        deadline = time.monotonic() + 30.0
        while not clock_reached(now):
            side.publish_clock(now)
            time.sleep(0.005)
            if time.monotonic() > deadline:
                raise RuntimeError('the coordinator does not follow /clock')
        for robot in robots:
            latency, response = timed_call(clients[robot])
            fields = parse_message(response.message)
            if not response.success or fields['new'] != 'true':
                raise RuntimeError(f'unexpected answer: {response.message}')
            if index:
                latencies.append(latency)
    return latencies


@contextlib.contextmanager
def quiet_stderr() -> Iterator[None]:
    """Send file descriptor 2 (where rcutils logs every grant) to /dev/null for a while."""
    sys.stderr.flush()
    saved = os.dup(2)
    with open(os.devnull, 'w') as sink:
        os.dup2(sink.fileno(), 2)
    try:
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def bench_in_process(count: int, rounds: int, state_file: Optional[str]) -> list[float]:
    """Measure latencies with the coordinator in this process's context."""
    from rclpy.parameter import Parameter
    from skidsync_ros.nodes.coordinator import Coordinator
    data = synthetic_fleet(count, 200 + count)
    with tempfile.TemporaryDirectory() as directory:
        path = Path(directory) / 'delays.yaml'
        write_delays(path, data)
        side = ClientSide(DOMAIN_IN_PROCESS)
        try:
            overrides = [Parameter('use_sim_time', value=True)]
            if state_file:
                overrides.append(Parameter('state_file', value=str(Path(directory) / 's.json')))
            node = Coordinator(context=side.context, parameter_overrides=overrides,
                               cli_args=['--ros-args', '--params-file', str(path)])
            side.add(node)

            def reached(now: float) -> bool:
                return node.get_clock().now().nanoseconds == int(now * 1e9)
            return run_rounds(side, data.robots, rounds, reached)
        finally:
            side.close()


def bench_cross_process(count: int, rounds: int, state_file: bool) -> list[float]:
    """Measure latencies with the coordinator in its own process (DDS over loopback)."""
    data = synthetic_fleet(count, 200 + count)
    with tempfile.TemporaryDirectory() as directory:
        path = Path(directory) / 'delays.yaml'
        write_delays(path, data)
        command = [sys.executable, '-m', 'skidsync_ros.nodes.coordinator', '--ros-args',
                   '--params-file', str(path), '-p', 'use_sim_time:=true']
        if state_file:
            command += ['-p', f'state_file:={Path(directory) / "s.json"}']
        env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                   ROS_DOMAIN_ID=str(DOMAIN_CROSS_PROCESS))
        log = open(Path(directory) / 'coordinator.log', 'w+')
        server = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=log)
        side = ClientSide(DOMAIN_CROSS_PROCESS)
        try:
            from diagnostic_msgs.msg import DiagnosticArray
            from skidsync_ros.nodes.coordinator import LATCHED
            latest = {'stamp': -1.0}

            def on_schedule(message: DiagnosticArray) -> None:
                latest['stamp'] = message.header.stamp.sec + message.header.stamp.nanosec * 1e-9
            side.node.create_subscription(DiagnosticArray, '/schedule', on_schedule, LATCHED)
            # The coordinator's 1 Hz /schedule timer runs on its (sim) clock: a stamp at
            # the new time proves the jump reached it.
            return run_rounds(side, data.robots, rounds, lambda now: latest['stamp'] >= now)
        finally:
            side.close()
            server.terminate()
            server.wait(timeout=30)
            log.seek(0)
            if server.returncode not in (0, -15):
                print(log.read())
            log.close()


def bench_state_write(samples: int) -> None:
    """Time the durable write of a 20-robot state file (temp, fsync, rename, dir fsync)."""
    data = synthetic_fleet(20, 220)
    with tempfile.TemporaryDirectory() as directory:
        book = GrantBook.from_delays(data, 'exact', Path(directory) / 's.json')
        for robot in data.robots:
            book.request(robot, 0.0)
        grants = book.grants()
        times = []
        for k in range(samples):
            begin = time.perf_counter()
            book.state.save(grants, 21 + k)
            times.append(time.perf_counter() - begin)
    print(f'  state file write (20 grants, atomic_write_text) {percentiles(times)}')


def bench_latency(rounds_small: int, rounds_large: int) -> None:
    """Print the latency table for 3 and 20 robots."""
    print('\n== 2. request_start round-trip latency (sim time; every call a new grant)')
    bench_state_write(100)
    for count, rounds in ((3, rounds_small), (20, rounds_large)):
        for state in (False, True):
            label = 'state file' if state else 'no state  '
            with quiet_stderr():
                samples = bench_in_process(count, rounds, 'yes' if state else None)
            print(f'  {count:2d} robots  in-process     {label} {percentiles(samples)}')
            samples = bench_cross_process(count, rounds, state)
            print(f'  {count:2d} robots  cross-process  {label} {percentiles(samples)}')


# --- 3. makespan --------------------------------------------------------------------------

def makespans(data: DelaysData, sequences: list[list[tuple[str, float]]]
              ) -> dict[str, np.ndarray]:
    """Return the time until the last robot arrives, per sequence, in both modes."""
    out = {}
    for mode in ('exact', 'hull'):
        values = []
        for sequence in sequences:
            book = GrantBook.from_delays(data, mode)
            finish = 0.0
            for robot, t in sorted(sequence, key=lambda item: item[1]):
                grant = book.request(robot, t).grant
                finish = max(finish, grant.start_time + data.trajectories[robot].duration)
            values.append(finish)
        out[mode] = np.asarray(values)
    return out


def report_makespan(title: str, spans: dict[str, np.ndarray]) -> None:
    """Print mean and median makespans and their hull/exact ratios."""
    exact, hull = spans['exact'], spans['hull']
    print(f'  {title}')
    for mode in ('exact', 'hull'):
        print(f'    {mode:5s}  mean {spans[mode].mean():8.2f} s  median '
              f'{np.median(spans[mode]):8.2f} s')
    print(f'    hull / exact: mean {hull.mean() / exact.mean():.4f}, median '
          f'{np.median(hull) / np.median(exact):.4f}; per sequence mean '
          f'{np.mean(hull / exact):.4f}; exact earlier in {int(np.sum(exact < hull))} of '
          f'{len(exact)}, later in {int(np.sum(exact > hull))}')


def bench_makespan(count: int) -> None:
    """Compare exact and hull makespans on a generated fleet and the paper's."""
    print(f'\n== 3. makespan over {count} seeded random request sequences')
    data = synthetic_fleet(10, 300)
    rng = np.random.default_rng(300)
    sequences = [[(robot, float(rng.uniform(0.0, 60.0))) for robot in data.robots]
                 for _ in range(count)]
    report_makespan('generated 10-robot fleet, requests uniform in [0, 60] s',
                    makespans(data, sequences))
    paper = ROOT / 'config' / 'paper_delays.yaml'
    if not paper.exists():
        print(f'  paper scenario: skipped ({paper.relative_to(ROOT)} is absent)')
        return
    data = load_delays(paper)
    first, *others = data.robots
    rng = np.random.default_rng(301)
    sequences = [[(first, 0.0)] + [(r, float(rng.uniform(0.0, 60.0))) for r in others]
                 for _ in range(count)]
    report_makespan(f'paper scenario {paper.relative_to(ROOT)} ({first} at 0 s, others '
                    'uniform in [0, 60] s)', makespans(data, sequences))


def main() -> None:
    """Run the benchmark sections and print their results."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--quick', action='store_true', help='fewer samples')
    parser.add_argument('--skip-ros', action='store_true', help='only the pure sections')
    args = parser.parse_args()
    print(f'python {sys.version.split()[0]}, {os.cpu_count()} CPUs')
    bench_solve(100 if args.quick else 300)
    if not args.skip_ros:
        bench_latency(10 if args.quick else 40, 3 if args.quick else 10)
    bench_makespan(50 if args.quick else 200)


if __name__ == '__main__':
    main()
