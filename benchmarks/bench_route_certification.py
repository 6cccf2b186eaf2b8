"""
Benchmark of route mode's pure core: latency of certify_route against counting grants.

Usage::

    .venv/bin/python benchmarks/bench_route_certification.py [--grants 10 20 50]
                                                             [--repeats R] [--seed S]

The robot type and its tube are the shipped ones (``config/paper_scenario.yaml`` and the
tube section of ``config/paper_delays.yaml``, through
:func:`skidsync_ros.core.online.routes.tube_from_delays`; no synthesis). The fleet is
mixed: every other robot is a larger type (0.7 x 0.9 m footprint instead of 0.5 x 0.7 m)
with the same tracks and hence the same tube, so pairs have different safety distances
``gamma_i + gamma_j``.

Routes are seeded random walks of 10-20 segments (1.8-3.5 m each, turns up to 45 deg)
inside a 40 m x 40 m area; a walk whose corners the tube cannot absorb is drawn again.
For each number N of counting grants, N grant routes are cut into tube pieces
(:func:`skidsync_ros.core.online.routes.route_reference`) with starts drawn from the
request time to 1200 s after it (none has departed: every grant counts), and
``--repeats`` new routes are certified against them at request time 600 s
(:func:`skidsync_ros.core.online.routes.certify_route`, pure: no service, no ROS); each
call is timed whole (digest, fillet, timing, pieces, windows, scheduler). A request that no
start can serve (its route crosses a granted robot's start or goal, an unbounded
window) is timed too and counted as refused.

Side by side, in the same run, the offline phase's windows stage is timed for the same
pairs: :func:`skidsync_ros.core.offline.windows.fleet_windows` on each (grant, new robot)
pair with that pair's safety distance, summed per request; its windows must equal the
certified ones. The ratio is certification time over offline-windows time: what the
route-mode steps around the windows (quantise, fillet, level schedule, pieces, scheduler)
add. Two parts of the certification are timed apart, in the same run: the route's own
reference and pieces (:func:`~skidsync_ros.core.online.routes.route_reference`) and the
preparation of the grants' pieces for the window solvers
(:class:`skidsync_ros.core.offline.windows.pieces.RobotPieces`, which
:func:`~skidsync_ros.core.offline.windows.pair_windows` repeats on every call: a grant's
prepared pieces could be kept with the grant). Wall-clock and CPU time (of this process)
are both printed: on a loaded machine the wall clock also counts the waits for a core.
The first certification of the run is a warm-up (cvxpy builds its problems) and is
not timed.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path
import sys
import time
from typing import Callable, Optional, TypeVar

import numpy as np

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.io.delays import load_delays
from skidsync_ros.core.io.scenario import load_scenario
from skidsync_ros.core.offline.windows import fleet_windows
from skidsync_ros.core.offline.windows.pieces import RobotPieces
from skidsync_ros.core.online.routes import (certify_route, CertifiedRoute, RobotTube,
                                             route_digest, route_reference, RouteGrant,
                                             tube_from_delays)
from skidsync_ros.core.online.scheduler import NoFeasibleStartError

REPO = Path(__file__).resolve().parents[1]
SCENARIO = REPO / 'config' / 'paper_scenario.yaml'
DELAYS = REPO / 'config' / 'paper_delays.yaml'
AREA = 40.0
REQUEST_TIME = 600.0
#: Granted starts are drawn in [REQUEST_TIME, REQUEST_TIME + 1200 s]: none has departed.
GRANT_STARTS = (REQUEST_TIME, REQUEST_TIME + 1200.0)
T = TypeVar('T')


def robot_types() -> tuple[RobotTube, RobotTube]:
    """Return the shipped robot type and a larger one with the same tracks (same tube)."""
    scenario = load_scenario(SCENARIO)
    paper = RobotTube(scenario, tube_from_delays(load_delays(DELAYS), scenario))
    geometry = dataclasses.replace(scenario.geometry, footprint_width=0.7,
                                   footprint_length=0.9)
    return paper, RobotTube(dataclasses.replace(scenario, geometry=geometry), paper.tube)


def random_walk(rng: np.random.Generator, segments: int) -> np.ndarray:
    """Draw a walk of ``segments`` segments (1.8-3.5 m, turns up to 45 deg) in the area."""
    points = [rng.uniform(2.0, AREA - 2.0, 2)]
    heading = rng.uniform(-math.pi, math.pi)
    while len(points) <= segments:
        for _ in range(100):
            turn = heading + rng.uniform(-math.pi / 4.0, math.pi / 4.0)
            step = rng.uniform(1.8, 3.5)
            candidate = points[-1] + step * np.array([math.cos(turn), math.sin(turn)])
            if np.all(candidate >= 0.0) and np.all(candidate <= AREA):
                points.append(candidate)
                heading = turn
                break
        else:   # boxed in: turn towards the centre (the next corner may be refused)
            heading = math.atan2(*(AREA / 2.0 - points[-1])[::-1])
    return np.round(np.asarray(points), 3)


def random_route(rng: np.random.Generator, robot_tube: RobotTube) -> np.ndarray:
    """Draw random walks of 10-20 segments until the tube absorbs every corner."""
    for _ in range(1000):
        route = random_walk(rng, int(rng.integers(10, 21)))
        try:
            route_reference('draw', route, robot_tube)
        except InputError:
            continue
        return route
    raise RuntimeError('no admissible random route in 1000 draws')


def make_grants(rng: np.random.Generator, count: int,
                types: tuple[RobotTube, RobotTube]) -> list[RouteGrant]:
    """Return ``count`` grants on random routes, alternating the robot types."""
    grants = []
    for index in range(count):
        robot_tube = types[index % 2]
        route = random_route(rng, robot_tube)
        _, _, _, pieces = route_reference(f'grant{index}', route, robot_tube)
        grants.append(RouteGrant(f'grant{index}', tuple(pieces),
                                 float(rng.uniform(*GRANT_STARTS)), robot_tube.gamma,
                                 route_digest(f'grant{index}', route)))
    return grants


def percentiles(samples: list[float]) -> str:
    """Return the p50 and p99 of samples given in seconds, in milliseconds."""
    values = 1e3 * np.asarray(samples)
    return f'p50 {np.percentile(values, 50):6.0f} p99 {np.percentile(values, 99):6.0f} ms'


def timed(call: Callable[[], T]) -> tuple[T, float, float]:
    """Return a call's result, its wall-clock time and its CPU time (this process), s."""
    wall, cpu = time.perf_counter(), time.process_time()
    result = call()
    return result, time.perf_counter() - wall, time.process_time() - cpu


def certify_or_refuse(route: np.ndarray, robot_tube: RobotTube, grants: list[RouteGrant],
                      tolerance: float) -> Optional[CertifiedRoute]:
    """Certify a new robot's route; None if no start can serve it."""
    try:
        return certify_route('new', route, robot_tube, REQUEST_TIME, grants, tolerance)
    except NoFeasibleStartError:
        return None


def run(counts: list[int], repeats: int, seed: int) -> int:
    """Time the certifications and the offline windows; return 1 if the windows differ."""
    types = robot_types()
    rng = np.random.default_rng(seed)
    tolerance = 1.0
    warm = make_grants(rng, 2, types)
    certify_or_refuse(random_route(rng, types[0]), types[0], warm, tolerance)
    print(f'route certification, seed {seed}, {repeats} requests per grant count, routes '
          f'of 10-20 segments in {AREA:g} x {AREA:g} m, gammas {types[0].gamma:.4f} and '
          f'{types[1].gamma:.4f} m, departure tolerance {tolerance:g} s')
    print('  grants | certify_route wall, cpu | of it (cpu p50): route_reference, grant '
          'pieces prepared | fleet_windows same pairs wall, cpu | ratio cpu p50 | refused | '
          'pieces')
    status = 0
    for count in counts:
        grants = make_grants(rng, count, types)
        samples: dict[str, list[float]] = {name: [] for name in
                                           ('wall', 'cpu', 'reference', 'prepare',
                                            'offline_wall', 'offline_cpu')}
        refused, pieces = 0, []
        for request in range(repeats):
            robot_tube = types[request % 2]
            route = random_route(rng, robot_tube)
            result, wall, cpu = timed(lambda: certify_or_refuse(route, robot_tube, grants,
                                                                tolerance))
            samples['wall'].append(wall)
            samples['cpu'].append(cpu)
            refused += result is None
            reference, _, cpu = timed(lambda: route_reference('new', route, robot_tube))
            samples['reference'].append(cpu)
            _, _, cpu = timed(lambda: [RobotPieces(grant.pieces) for grant in grants])
            samples['prepare'].append(cpu)
            new_pieces = reference[3]
            pieces.append(len(new_pieces))

            def offline_windows() -> dict[str, list[tuple[float, float]]]:
                return {grant.robot: fleet_windows({grant.robot: list(grant.pieces),
                                                    'new': new_pieces},
                                                   grant.gamma + robot_tube.gamma)
                        [(grant.robot, 'new')] for grant in grants}

            offline, wall, cpu = timed(offline_windows)
            samples['offline_wall'].append(wall)
            samples['offline_cpu'].append(cpu)
            if result is not None and offline != result.exact_windows:
                print(f'  MISMATCH: request {request} at {count} grants: the certified '
                      'windows differ from fleet_windows')
                status = 1
        ratio = float(np.median(samples['cpu']) / np.median(samples['offline_cpu']))
        print(f'  {count:6d} | {percentiles(samples["wall"])}, {percentiles(samples["cpu"])} '
              f'| {1e3 * np.median(samples["reference"]):4.0f} ms, '
              f'{1e3 * np.median(samples["prepare"]):4.0f} ms | '
              f'{percentiles(samples["offline_wall"])}, '
              f'{percentiles(samples["offline_cpu"])} | {ratio:5.2f} | '
              f'{refused}/{repeats} | {int(np.median(pieces))}')
    return status


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments and run the benchmark."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--grants', type=int, nargs='+', default=[10, 20, 50])
    parser.add_argument('--repeats', type=int, default=20,
                        help='requests per grant count (default 20)')
    parser.add_argument('--seed', type=int, default=0)
    args = parser.parse_args(argv)
    if args.repeats < 1 or any(count < 0 for count in args.grants):
        parser.error('expected --repeats >= 1 and grant counts >= 0')
    return run(args.grants, args.repeats, args.seed)


if __name__ == '__main__':
    sys.exit(main())
