"""
Burst benchmark of the coordinator: many client processes with many requests in flight.

Run from the repository root::

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST .venv/bin/python benchmarks/bench_burst.py

The coordinator runs in its own process (with a state file, fsync per new grant) on a
generated fleet of ``--processes`` robots. Each client process calls its robot's
``/<robot>/request_start`` ``--in-flight`` times at once (reliable reply QoS of depth
1024), after a barrier and a pause for discovery; it then waits up to ``--timeout`` s. The
first answer of a robot is a new grant, the others its standing grant (``new=false``) or
a refusal (``error=busy`` when the coordinator is saturated). Printed: requests sent,
answered, refused busy, never answered (must be 0), answers per second over the burst,
and the latency p50/p99/max from sending to the answer, for each in-flight count given
(measured side by side in one run). Then the start-up time of the coordinator against
the size of a dense delays file (every pair with a window), and the refusal of a 10 MB
file.
"""

from __future__ import annotations

import argparse
from importlib.util import module_from_spec, spec_from_file_location
import json
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
# The test helpers (test/support) by their path, with sys.path unchanged: test/ is not a
# package and the standard library owns the name ``test`` (test/support/__init__.py).
_SUPPORT = spec_from_file_location('support', ROOT / 'test' / 'support' / '__init__.py')
sys.modules['support'] = module_from_spec(_SUPPORT)
_SUPPORT.loader.exec_module(sys.modules['support'])

from skidsync_ros.core.io.delays import DelaysData, write_delays  # noqa: E402
from support.fixtures import make_delays  # noqa: E402

#: DDS domain of the runs: outside the test files' ranges (DOMAIN_RANGES in
#: test/support/ros_harness.py) and the experiment tool's default 80-89.
DOMAIN = 197

CLIENT = r'''
import json, sys, time
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_srvs.srv import Trigger
robot, domain, count, timeout = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
context = rclpy.Context()
rclpy.init(context=context, domain_id=domain)
node = Node('burst_client_' + robot, context=context)
qos = QoSProfile(depth=1024, reliability=ReliabilityPolicy.RELIABLE)
client = node.create_client(Trigger, '/' + robot + '/request_start', qos_profile=qos)
if not client.wait_for_service(timeout_sec=60.0):
    print(json.dumps({'robot': robot, 'error': 'no service'}), flush=True)
    sys.exit(1)
executor = SingleThreadedExecutor(context=context)
executor.add_node(node)
print('READY', flush=True)
sys.stdin.readline()
answers = []
sent = []
futures = []
for _ in range(count):
    sent.append(time.monotonic())
    future = client.call_async(Trigger.Request())
    k = len(futures)
    future.add_done_callback(lambda f, k=k: answers.append((k, time.monotonic(), f.result())))
    futures.append(future)
deadline = time.monotonic() + timeout
while len(answers) < count and time.monotonic() < deadline:
    executor.spin_once(timeout_sec=0.05)
kinds = {}
latencies = []
for k, received, response in answers:
    head = response.message.split('; ', 1)[0]
    kind = 'granted' if response.success else head.replace('error=', '')
    kinds[kind] = kinds.get(kind, 0) + 1
    latencies.append((kind, received - sent[k]))
print(json.dumps({'robot': robot, 'sent': count, 'answered': len(answers), 'kinds': kinds,
                  'first_sent': sent[0], 'last_answer': max([a[1] for a in answers] or [0]),
                  'latencies': latencies}), flush=True)
executor.shutdown()
node.destroy_node()
rclpy.shutdown(context=context)
'''


def fleet(count: int) -> DelaysData:
    """Robots on parallel 20 m lines with windows between neighbours; no tolerance."""
    robots = [f'robot{k + 1}' for k in range(count)]
    waypoints = {r: [[0.0, 2.0 * k], [20.0, 2.0 * k]] for k, r in enumerate(robots)}
    windows = {(robots[k], robots[k + 1]): [(-10.0, 12.0)] for k in range(count - 1)}
    return make_delays(waypoints, windows=windows)


def burst(delays: Path, state: Path, processes: int, in_flight: int,
          timeout: float) -> dict:
    """Run one burst against a fresh coordinator process; return the merged results."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=str(DOMAIN), PYTHONUNBUFFERED='1')
    if state.exists():
        state.unlink()
    server = subprocess.Popen(
        [sys.executable, '-m', 'skidsync_ros.nodes.coordinator', '--ros-args',
         '--params-file', str(delays), '-p', f'state_file:={state}'],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    clients = [subprocess.Popen(
        [sys.executable, '-c', CLIENT, f'robot{k + 1}', str(DOMAIN), str(in_flight),
         str(timeout)], env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True) for k in range(processes)]
    try:
        for client in clients:
            line = client.stdout.readline().strip()
            if line != 'READY':
                raise RuntimeError(f'client failed: {line} {client.stderr.read()}')
        time.sleep(3.0)                 # let DDS discovery settle before the burst
        for client in clients:
            client.stdin.write('go\n')
            client.stdin.flush()
        results = [json.loads(client.communicate(timeout=timeout + 60)[0].splitlines()[-1])
                   for client in clients]
    finally:
        for client in clients:
            if client.poll() is None:
                client.kill()
        server.terminate()
        server.communicate(timeout=30)
    kinds: dict[str, int] = {}
    for result in results:
        for kind, number in result['kinds'].items():
            kinds[kind] = kinds.get(kind, 0) + number
    latencies = [latency for r in results for _, latency in r['latencies']]
    span = max(r['last_answer'] for r in results) - min(r['first_sent'] for r in results)
    return {'sent': sum(r['sent'] for r in results),
            'answered': sum(r['answered'] for r in results), 'kinds': kinds,
            'span': span, 'latencies': np.asarray(latencies)}


def dense_fleet(count: int) -> DelaysData:
    """Robots on parallel lines, every pair with one forbidden window (n (n - 1) entries)."""
    robots = [f'robot{k + 1}' for k in range(count)]
    waypoints = {r: [[0.0, 2.0 * k], [20.0, 2.0 * k]] for k, r in enumerate(robots)}
    windows = {(robots[i], robots[j]): [(-5.0 - 0.01 * i, 5.0 + 0.01 * j)]
               for i in range(count) for j in range(i + 1, count)}
    return make_delays(waypoints, windows=windows)


def start_up_seconds(delays: Path, as_parameter: bool = False) -> tuple[float, str]:
    """Time from spawning the coordinator to its start-up log line (or its error)."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=str(DOMAIN), PYTHONUNBUFFERED='1')
    given = ['-p', f'delays_file:={delays}'] if as_parameter else ['--params-file',
                                                                   str(delays)]
    begin = time.monotonic()
    server = subprocess.Popen(
        [sys.executable, '-m', 'skidsync_ros.nodes.coordinator', '--ros-args', *given],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    outcome = 'no output'
    for line in server.stderr:
        if 'coordinating' in line or '[ERROR]' in line:
            outcome = 'started' if 'coordinating' in line else line.strip()
            break
    elapsed = time.monotonic() - begin
    server.terminate()
    server.communicate(timeout=30)
    return elapsed, outcome


def bench_start_up(counts: list[int]) -> None:
    """Print the coordinator's start-up time against the size of the delays file."""
    with tempfile.TemporaryDirectory() as directory:
        for count in counts:
            path = Path(directory) / f'dense{count}.yaml'
            write_delays(path, dense_fleet(count))
            size = path.stat().st_size
            for as_parameter in (False, True):
                seconds, outcome = start_up_seconds(path, as_parameter)
                route = '-p delays_file:=' if as_parameter else '--params-file   '
                print(f'start-up {route}, {count:3d} robots, every pair a window: '
                      f'{size / 1e6:.3f} MB, {seconds:.2f} s: {outcome}')
        path = Path(directory) / 'oversized.yaml'
        with open(path, 'w') as handle:
            handle.write('/**:\n  ros__parameters:\n    format_version: 1\n')
            handle.truncate(10_000_000)
        seconds, outcome = start_up_seconds(path)
        print(f'start-up, a 10 MB delays file: {seconds:.2f} s: {outcome[:120]}')


def main() -> None:
    """Run the bursts and print one line per in-flight count."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--processes', type=int, default=6)
    parser.add_argument('--in-flight', type=int, nargs='*', default=[10, 60])
    parser.add_argument('--timeout', type=float, default=60.0)
    parser.add_argument('--start-up', type=int, nargs='*', default=[25, 50, 100],
                        help='fleet sizes of the start-up measurement (none: skip it)')
    args = parser.parse_args()
    load = os.getloadavg()
    print(f'python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load average '
          f'{load[0]:.1f} {load[1]:.1f} {load[2]:.1f} (shared machine)')
    if args.start_up:
        bench_start_up(args.start_up)
    with tempfile.TemporaryDirectory() as directory:
        delays = Path(directory) / 'delays.yaml'
        write_delays(delays, fleet(args.processes))
        for in_flight in args.in_flight:
            result = burst(delays, Path(directory) / 'state.json', args.processes,
                           in_flight, args.timeout)
            lost = result['sent'] - result['answered']
            values = result['latencies'] * 1e3
            kinds = ', '.join(f'{k} {v}' for k, v in sorted(result['kinds'].items()))
            print(f'{args.processes} processes x {in_flight:3d} in flight: sent '
                  f'{result["sent"]}, answered {result["answered"]} ({kinds}), never answered '
                  f'{lost}; {result["answered"] / result["span"]:.0f} answers/s over '
                  f'{result["span"]:.2f} s; latency p50 {np.percentile(values, 50):.1f} ms, '
                  f'p99 {np.percentile(values, 99):.1f} ms, max {values.max():.1f} ms')


if __name__ == '__main__':
    main()
