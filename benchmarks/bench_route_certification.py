"""
Benchmark of route mode's pure core: latency of certify_route against counting grants.

Usage::

    .venv/bin/python benchmarks/bench_route_certification.py [--grants 10 20 50]
        [--repeats R] [--seed S] [--cvxpy] [--baseline] [--offline]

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

The grants are prepared for the window solvers when they are made
(:attr:`~skidsync_ros.core.online.routes.RouteGrant.prepared_pieces`), as a grant from
:meth:`~skidsync_ros.core.online.routes.CertifiedRoute.grant` or
:func:`~skidsync_ros.core.online.routes.route_grant` is.

With ``--cvxpy`` every request is also certified with the SOCPs solved through cvxpy's
``problem.solve`` (:func:`skidsync_ros.core.offline.windows.exact.windows_solver`
``('cvxpy')``, the reference implementation) instead of the default direct path
(:class:`~skidsync_ros.core.offline.windows.exact.ConicForm`: cvxpy's compiled data handed
to Clarabel directly), in the same run, alternating which goes first; the answers must be
identical to the bit, and the ratio printed is cvxpy over direct.

With ``--baseline`` every request is also certified by the slow path, in the same run,
alternating which of the two goes first: ``certify_route(..., prepared=False)``, which
prepares every grant's pieces and the route's again for every grant and has no swept-box
skip (the path before the grants kept their prepared pieces). Its answer must equal the
fast path's (start or refusal, widened and exact windows); the ratio is baseline over
fast. Both paths share the faster piece code (``TubePiece.is_dwell``, ``Tube.xy_shape``,
``TimedTrajectory.blend_half_width``), so the ratio understates the gain over the code
before those changes. With ``--offline`` the offline phase's
:func:`skidsync_ros.core.offline.windows.fleet_windows` runs on each (grant, new robot)
pair too, and its windows must equal the certified ones. Two parts of the fast path are
timed apart: the route's own reference and pieces
(:func:`~skidsync_ros.core.online.routes.route_reference`) and the preparation of its
pieces for the solvers; the grants skipped by the swept-box test
(:func:`skidsync_ros.core.offline.windows.pruning.swept_boxes_apart`) are counted. The
fast path refuses a route at the first grant whose window forbids every later start, so
refused requests cost less than granted ones: the CPU time of the granted requests alone
is printed too. Wall
clock and CPU time (of this process) are both printed: on a loaded machine the wall clock
also counts the waits for a core. The first certification of the run is a warm-up (cvxpy
builds its problems) and is not timed. Exit status 1 if any answer differs.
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
from skidsync_ros.core.offline.windows.exact import windows_solver
from skidsync_ros.core.offline.windows.pieces import RobotPieces
from skidsync_ros.core.offline.windows.pruning import swept_boxes_apart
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


def _clear(first: np.ndarray, second: np.ndarray, avoid: np.ndarray, clearance: float
           ) -> bool:
    """Return True if the segment [first, second] stays ``clearance`` from every point."""
    if avoid.size == 0:
        return True
    step = second - first
    length2 = float(step @ step)
    fraction = np.clip((avoid - first) @ step / length2, 0.0, 1.0) if length2 > 0.0 \
        else np.zeros(len(avoid))
    nearest = first[None, :] + fraction[:, None] * step[None, :]
    return bool(np.all(np.hypot(*(avoid - nearest).T) > clearance))


def random_walk(rng: np.random.Generator, segments: int,
                avoid: Optional[np.ndarray] = None, clearance: float = 0.0) -> np.ndarray:
    """
    Draw a walk of ``segments`` segments (1.8-3.5 m, turns up to 45 deg) in the area.

    With ``avoid`` ((n, 2) points), every segment keeps ``clearance`` metres from each
    (steps that do not are drawn again, like steps that leave the area).
    """
    points_to_avoid = np.zeros((0, 2)) if avoid is None else np.asarray(avoid, float)
    start = rng.uniform(2.0, AREA - 2.0, 2)
    for _ in range(1000):
        if _clear(start, start, points_to_avoid, clearance):
            break
        start = rng.uniform(2.0, AREA - 2.0, 2)
    points = [start]
    heading = rng.uniform(-math.pi, math.pi)
    boxed = 0
    while len(points) <= segments and boxed < 100:
        for _ in range(100):
            turn = heading + rng.uniform(-math.pi / 4.0, math.pi / 4.0)
            step = rng.uniform(1.8, 3.5)
            candidate = points[-1] + step * np.array([math.cos(turn), math.sin(turn)])
            if np.all(candidate >= 0.0) and np.all(candidate <= AREA) \
                    and _clear(points[-1], candidate, points_to_avoid, clearance):
                points.append(candidate)
                heading = turn
                break
        else:   # boxed in: turn towards the centre (the next corner may be refused)
            boxed += 1
            heading = math.atan2(*(AREA / 2.0 - points[-1])[::-1])
    return np.round(np.asarray(points), 3)


def random_route(rng: np.random.Generator, robot_tube: RobotTube,
                 avoid: Optional[np.ndarray] = None, clearance: float = 0.0) -> np.ndarray:
    """Draw random walks of 10-20 segments until the tube absorbs every corner."""
    for _ in range(1000):
        segments = int(rng.integers(10, 21))
        route = random_walk(rng, segments, avoid, clearance)
        if len(route) <= segments:      # boxed in by the points to avoid: drawn again
            continue
        try:
            route_reference('draw', route, robot_tube)
        except InputError:
            continue
        return route
    raise RuntimeError('no admissible random route in 1000 draws')


def make_grants(rng: np.random.Generator, count: int,
                types: tuple[RobotTube, RobotTube]) -> list[RouteGrant]:
    """Return ``count`` grants on random routes, alternating the robot types, prepared."""
    grants = []
    for index in range(count):
        robot_tube = types[index % 2]
        route = random_route(rng, robot_tube)
        _, _, _, pieces = route_reference(f'grant{index}', route, robot_tube)
        grant = RouteGrant(f'grant{index}', tuple(pieces), float(rng.uniform(*GRANT_STARTS)),
                           robot_tube.gamma, route_digest(f'grant{index}', route))
        grant.prepared_pieces   # as when it was granted (CertifiedRoute.grant)
        grants.append(grant)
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


Answer = Optional[tuple[float, dict[str, list[tuple[float, float]]],
                        dict[str, list[tuple[float, float]]]]]


def certify_or_refuse(route: np.ndarray, robot_tube: RobotTube, grants: list[RouteGrant],
                      tolerance: float, prepared: bool = True,
                      solver: str = 'direct') -> Optional[CertifiedRoute]:
    """Certify a new robot's route (fast or slow path); None if no start can serve it."""
    try:
        with windows_solver(solver):
            return certify_route('new', route, robot_tube, REQUEST_TIME, grants, tolerance,
                                 prepared=prepared)
    except NoFeasibleStartError:
        return None


def answer_of(result: Optional[CertifiedRoute]) -> Answer:
    """Return what the two paths must agree on: start, widened and exact windows."""
    if result is None:
        return None
    return result.start_time, result.windows, result.exact_windows


def run(counts: list[int], repeats: int, seed: int, baseline: bool, offline: bool,
        with_cvxpy: bool = False) -> int:
    """Time the certifications (and the baseline, the offline windows); 1 if any differs."""
    types = robot_types()
    rng = np.random.default_rng(seed)
    tolerance = 1.0
    warm = make_grants(rng, 2, types)
    certify_or_refuse(random_route(rng, types[0]), types[0], warm, tolerance)
    print(f'route certification, seed {seed}, {repeats} requests per grant count, routes '
          f'of 10-20 segments in {AREA:g} x {AREA:g} m, gammas {types[0].gamma:.4f} and '
          f'{types[1].gamma:.4f} m, departure tolerance {tolerance:g} s')
    print('  grants | certify_route wall, cpu | cvxpy path wall, cpu | ratio cvxpy/direct cpu '
          'p50, p99 | baseline (prepared=False) wall, cpu | '
          'ratio baseline/fast cpu p50, p99 | of fast (cpu p50): route_reference, route '
          'prepared | granted requests only, fast cpu | grants skipped (median) | refused | '
          'pieces')
    status = 0
    for count in counts:
        grants = make_grants(rng, count, types)
        samples: dict[str, list[float]] = {name: [] for name in
                                           ('wall', 'cpu', 'base_wall', 'base_cpu',
                                            'cvxpy_wall', 'cvxpy_cpu', 'reference',
                                            'prepare')}
        refused, pieces, skipped, granted_cpu = 0, [], [], []
        for request in range(repeats):
            robot_tube = types[request % 2]
            route = random_route(rng, robot_tube)
            # (prepared, solver, sample name): the fast path, the cvxpy path, the baseline
            runs = [(True, 'direct', ''), (True, 'cvxpy', 'cvxpy_'), (False, 'direct', 'base_')]
            runs = [run for run in runs
                    if run[2] == '' or (run[2] == 'cvxpy_' and with_cvxpy)
                    or (run[2] == 'base_' and baseline)]
            if request % 2:
                runs.reverse()
            answers = {}
            for prepared, solver, name in runs:
                result, wall, cpu = timed(lambda: certify_or_refuse(
                    route, robot_tube, grants, tolerance, prepared, solver))
                answers[name] = answer_of(result)
                samples[name + 'wall'].append(wall)
                samples[name + 'cpu'].append(cpu)
            for name, what in (('base_', 'the baseline'), ('cvxpy_', 'the cvxpy path')):
                if name in answers and answers[name] != answers['']:
                    print(f'  MISMATCH: request {request} at {count} grants: the fast path '
                          f'answers differently from {what}')
                    status = 1
            refused += answers[''] is None
            if answers[''] is not None:
                granted_cpu.append(samples['cpu'][-1])
            reference, _, cpu = timed(lambda: route_reference('new', route, robot_tube))
            samples['reference'].append(cpu)
            new_pieces = reference[3]
            prepared_route, _, cpu = timed(lambda: RobotPieces(new_pieces))
            samples['prepare'].append(cpu)
            pieces.append(len(new_pieces))
            skipped.append(sum(swept_boxes_apart(grant.prepared_pieces, prepared_route,
                                                 grant.gamma + robot_tube.gamma)
                               for grant in grants))
            if offline and answers[''] is not None:
                found = {grant.robot: fleet_windows({grant.robot: list(grant.pieces),
                                                     'new': new_pieces},
                                                    grant.gamma + robot_tube.gamma)
                         [(grant.robot, 'new')] for grant in grants}
                if found != answers[''][2]:
                    print(f'  MISMATCH: request {request} at {count} grants: the certified '
                          'windows differ from fleet_windows')
                    status = 1
        columns = []
        for name, wanted in (('cvxpy_', with_cvxpy), ('base_', baseline)):
            if wanted:
                p50 = np.median(samples[name + 'cpu']) / np.median(samples['cpu'])
                p99 = (np.percentile(samples[name + 'cpu'], 99)
                       / np.percentile(samples['cpu'], 99))
                columns.append(f'{percentiles(samples[name + "wall"])}, '
                               f'{percentiles(samples[name + "cpu"])} | '
                               f'{p50:5.2f}, {p99:5.2f}')
            else:
                columns.append('- | -')
        print(f'  {count:6d} | {percentiles(samples["wall"])}, {percentiles(samples["cpu"])} '
              f'| {columns[0]} | {columns[1]} '
              f'| {1e3 * np.median(samples["reference"]):4.0f} ms, '
              f'{1e3 * np.median(samples["prepare"]):4.1f} ms | '
              f'{percentiles(granted_cpu) if granted_cpu else "-"} | '
              f'{int(np.median(skipped))}/{count} | {refused}/{repeats} | '
              f'{int(np.median(pieces))}')
    return status


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments and run the benchmark."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--grants', type=int, nargs='+', default=[10, 20, 50])
    parser.add_argument('--repeats', type=int, default=20,
                        help='requests per grant count (default 20)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--cvxpy', action='store_true',
                        help='also certify every request with the SOCPs solved through '
                             'cvxpy (the reference path) and print the ratio')
    parser.add_argument('--baseline', action='store_true',
                        help='also certify every request by the slow path '
                             '(prepared=False) and print the ratio')
    parser.add_argument('--offline', action='store_true',
                        help='also check the windows against fleet_windows (untimed)')
    args = parser.parse_args(argv)
    if args.repeats < 1 or any(count < 0 for count in args.grants):
        parser.error('expected --repeats >= 1 and grant counts >= 0')
    return run(args.grants, args.repeats, args.seed, args.baseline, args.offline,
               args.cvxpy)


if __name__ == '__main__':
    sys.exit(main())
