"""
Benchmark of route mode through the real coordinator: request latency with certification.

Run from the repository root::

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST .venv/bin/python benchmarks/bench_route_service.py
        [--grants 10 20 50] [--repeats R] [--seed S] [--max-draws D] 2> /dev/null

(the coordinator logs every grant on stderr; the table goes to stdout).

The coordinator node (``skidsync_ros.nodes.coordinator.Coordinator``, ``mode:=route``,
the shipped robot type: ``config/paper_delays.yaml`` as its tube file and
``config/paper_scenario.yaml``, a state file in a temporary directory, sim time) runs in
this process, spun by an executor in a background thread (DDS domain 117, claimed with the
experiment tool's lock), with a client node in the same context. For each number N of
counting grants a new coordinator is started, N robots publish seeded random routes
(``bench_route_certification.py``'s walks of 10-20 segments in 40 x 40 m) on
``<robot>/route`` and ask ``<robot>/request_start`` at sim time 600 s (a route that no
start can serve is drawn again); none departs, so every grant counts. Then a probe robot
publishes ``--repeats`` new routes, one at a time, the k-th asked at sim time
``600 + 10^4 k`` s: each request is timed from the call to the answer (wall clock, and the
CPU time of this whole process: coordinator, executor and client); a granted probe is
released (``<robot>/release``, untimed) 9000 s later, when it has certainly arrived (a
grant counts until released, so the N grants count at every request), and the next
request meets the same N grants.

By then every granted robot is parked at its goal, so a probe route that passes near one
of the N goals is refused (no safe start), and the coordinator refuses it at the first
such grant without computing the windows of the rest. Granted and refused requests are
therefore reported apart: probes are drawn until ``--repeats`` of them are granted (at
most ``--max-draws`` per grant count), each granted one certified against every one of
the N counting grants, and the refused ones (timed the same way) form their own rows.
Probe routes keep ``--goal-clearance`` metres (default 2.0) from every parked robot's
goal (the walk's steps that do not are drawn again), so that most probes are granted; 0
draws them freely (at 50 grants then almost every probe is refused).

The probe's route is published, and the request sent only once the coordinator has
prepared it (fillets, timing, levels, pieces: ``RouteCertifier.prepare``, done when a
route arrives), so the request's time is the certification against the grants, the
scheduler and the service; a request sent together with its route waits for the
preparation too (the route's reference and pieces, ``bench_route_certification.py``'s
column). The pure call repeats the certification with the request time the service
reports, from the poses (preparation included).

Side by side, in the same run, each probe's certification is repeated as a pure call
(:func:`skidsync_ros.core.online.routes.certify_route` on the grants rebuilt from the
answers with :func:`~skidsync_ros.core.online.routes.route_grant`), so the service's own
overhead (messages, the grant book and its state file, plans, /schedule) is the
difference; the pure call's answer must equal the service's (exit status 1 otherwise).
"""

from __future__ import annotations

import argparse
from importlib.util import module_from_spec, spec_from_file_location
import os
from pathlib import Path
import sys
import tempfile
import threading
import time
from typing import Any

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# The test helpers and the route benchmark by their paths (neither directory is a package).
_SUPPORT = spec_from_file_location('support', ROOT / 'test' / 'support' / '__init__.py')
sys.modules['support'] = module_from_spec(_SUPPORT)
_SUPPORT.loader.exec_module(sys.modules['support'])
_ROUTES = spec_from_file_location('bench_route_certification',
                                  ROOT / 'benchmarks' / 'bench_route_certification.py')
routes_bench = module_from_spec(_ROUTES)
_ROUTES.loader.exec_module(routes_bench)

from skidsync_ros.core.online.grants import parse_message  # noqa: E402
from skidsync_ros.core.online.routes import (certify_route, route_digest,  # noqa: E402
                                             route_grant, RouteGrant)
from skidsync_ros.core.online.scheduler import NoFeasibleStartError  # noqa: E402
from support.ros_harness import ThreadedRosHarness  # noqa: E402

#: DDS domain of the run: outside the test files' ranges (DOMAIN_RANGES in
#: test/support/ros_harness.py), the other benchmarks' and the experiment tool's.
DOMAIN = 117
REQUEST_TIME = routes_bench.REQUEST_TIME
PROBE = 'probe'


def route_message(poses: np.ndarray) -> Any:
    """Build a nav_msgs/Path in the map frame from (x, y) poses."""
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path as PathMsg
    message = PathMsg()
    message.header.frame_id = 'map'
    for x, y in poses:
        pose = PoseStamped()
        pose.header.frame_id = 'map'
        pose.pose.position.x, pose.pose.position.y = float(x), float(y)
        pose.pose.orientation.w = 1.0
        message.poses.append(pose)
    return message


class Service(ThreadedRosHarness):
    """A route-mode coordinator for ``robots`` and a client node, spun in a thread."""

    def __init__(self, robots: list[str], directory: Path) -> None:
        """Start the coordinator (state file in ``directory``) and the client."""
        from nav_msgs.msg import Path as PathMsg
        from rclpy.parameter import Parameter
        from std_srvs.srv import Trigger
        from skidsync_ros.nodes.coordinator import Coordinator, LATCHED
        super().__init__(DOMAIN, exclusive=True)
        overrides = [Parameter('use_sim_time', value=True), Parameter('mode', value='route'),
                     Parameter('robots', value=robots),
                     Parameter('tube_file', value=str(routes_bench.DELAYS)),
                     Parameter('scenario_file', value=str(routes_bench.SCENARIO)),
                     Parameter('state_file', value=str(directory / 'state.json'))]
        self.coordinator = self.add(Coordinator(context=self.context,
                                                parameter_overrides=overrides), sim_time=True)
        tester = self.add_tester('bench_route_client')
        self.route_pubs = {r: tester.create_publisher(PathMsg, f'/{r}/route', LATCHED)
                           for r in robots}
        self.requests = {r: tester.create_client(Trigger, f'/{r}/request_start')
                         for r in robots}
        self.releases = {r: tester.create_client(Trigger, f'/{r}/release') for r in robots}

    def publish_route(self, robot: str, poses: np.ndarray) -> None:
        """Publish a route and wait until the coordinator holds it, prepared."""
        message = route_message(poses)
        self.route_pubs[robot].publish(message)
        digest = route_digest(robot, poses)

        def prepared() -> bool:
            # The request is timed after the coordinator prepared the route (see above).
            return (self.coordinator.routes.get(robot) == message
                    and self.coordinator.certifier.prepared_digest(robot) == digest)
        self.spin_until(prepared, what=f'the prepared route of {robot}')

    def call(self, client: Any) -> tuple[Any, float, float]:
        """Call a Trigger service; return the answer, wall-clock and process CPU seconds."""
        from std_srvs.srv import Trigger
        self.spin_until(client.service_is_ready, what=client.srv_name)
        done = threading.Event()
        wall, cpu = time.perf_counter(), time.process_time()
        future = client.call_async(Trigger.Request())
        future.add_done_callback(lambda _future: done.set())
        if not done.wait(120.0):
            raise RuntimeError(f'no answer from {client.srv_name}')
        return future.result(), time.perf_counter() - wall, time.process_time() - cpu


def percentiles(samples: list[float]) -> str:
    """Return the p50 and p99 of samples given in seconds, in milliseconds."""
    values = 1e3 * np.asarray(samples)
    return f'p50 {np.percentile(values, 50):6.0f} p99 {np.percentile(values, 99):6.0f} ms'


def run(count: int, repeats: int, max_draws: int, clearance: float,
        rng: np.random.Generator) -> int:
    """Measure the probe requests against ``count`` counting grants; 1 on a mismatch."""
    robot_tube = routes_bench.robot_types()[0]
    tolerance = 1.0     # the shipped delays file's departure tolerance
    names = [f'grant{index}' for index in range(count)]
    status = 0
    kinds = ('granted', 'refused')
    samples = {kind: {'wall': [], 'cpu': [], 'pure': []} for kind in kinds}
    draws = 0
    with tempfile.TemporaryDirectory() as directory:
        service = Service(names + [PROBE], Path(directory))
        try:
            service.set_clock(REQUEST_TIME)
            grants: list[RouteGrant] = []
            goals = []
            for name in names:
                for _ in range(100):
                    poses = routes_bench.random_route(rng, robot_tube)
                    service.publish_route(name, poses)
                    answer, _, _ = service.call(service.requests[name])
                    if answer.success:
                        start = float(parse_message(answer.message)['start_time'])
                        grants.append(route_grant(name, poses, robot_tube, start))
                        goals.append(poses[-1])
                        break
                else:
                    raise RuntimeError(f'no grantable route for {name} in 100 draws')
            request = 0
            # Request 0 warms up and is not counted.
            while len(samples['granted']['wall']) < repeats and draws < max_draws:
                request_time = REQUEST_TIME + 1e4 * (request + 1)
                service.set_clock(request_time)
                poses = routes_bench.random_route(rng, robot_tube, np.asarray(goals),
                                                  clearance)
                service.publish_route(PROBE, poses)
                answer, wall, cpu = service.call(service.requests[PROBE])
                asked = (float(parse_message(answer.message)['request_time'])
                         if answer.success else request_time)
                begin = time.process_time()
                try:
                    pure = certify_route(PROBE, poses, robot_tube, asked, grants,
                                         tolerance)
                    expected = f'{pure.start_time:.9f}'
                except NoFeasibleStartError:
                    expected = None
                pure_cpu = time.process_time() - begin
                found = (parse_message(answer.message)['start_time'] if answer.success
                         else None)
                if found != expected:
                    print(f'  MISMATCH at {count} grants, request {request}: service '
                          f'{found}, pure call {expected}: {answer.message}')
                    status = 1
                if answer.success:
                    service.set_clock(request_time + 9000.0)
                    released, _, _ = service.call(service.releases[PROBE])
                    if not released.success:
                        raise RuntimeError(f'release refused: {released.message}')
                request += 1
                if request == 1:
                    continue
                draws += 1
                kind = samples['granted' if answer.success else 'refused']
                kind['wall'].append(wall)
                kind['cpu'].append(cpu)
                kind['pure'].append(pure_cpu)
        finally:
            service.close()
    for kind in kinds:
        found = samples[kind]
        if found['wall']:
            print(f'  {count:6d} | {kind:7s} | {len(found["wall"]):4d}/{draws:<4d} | '
                  f'{percentiles(found["wall"])}, {percentiles(found["cpu"])} | '
                  f'{percentiles(found["pure"])}')
        else:
            print(f'  {count:6d} | {kind:7s} | {0:4d}/{draws:<4d} | - | -')
    if len(samples['granted']['wall']) < repeats:
        print(f'  only {len(samples["granted"]["wall"])} of {repeats} probes granted in '
              f'{max_draws} draws at {count} grants')
    return status


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments and run the benchmark."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--grants', type=int, nargs='+', default=[10, 20, 50])
    parser.add_argument('--repeats', type=int, default=20,
                        help='granted probe requests per grant count (default 20)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--max-draws', type=int, default=1000,
                        help='probe routes drawn at most per grant count (default 1000)')
    parser.add_argument('--goal-clearance', type=float, default=2.0,
                        help='metres every probe route keeps from the parked robots\' goals '
                             '(default 2.0; 0: none)')
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.max_draws < 1 or any(count < 1 for count in args.grants):
        parser.error('expected --repeats >= 1, --max-draws >= 1 and grant counts >= 1')
    rng = np.random.default_rng(args.seed)
    print(f'route service, seed {args.seed}, probes drawn until {args.repeats} are granted '
          f'(at most {args.max_draws}) per grant count, coordinator in process (DDS domain '
          f'{DOMAIN}), sim time {REQUEST_TIME:g} s, probe routes {args.goal_clearance:g} m '
          'from the parked goals')
    print('  grants | answer  | probes/drawn | request_start round trip wall, cpu (whole '
          'process) | pure certify_route cpu')
    status = 0
    for count in args.grants:
        status |= run(count, args.repeats, args.max_draws, args.goal_clearance, rng)
    return status


if __name__ == '__main__':
    sys.exit(main())
