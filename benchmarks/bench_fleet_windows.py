"""
Benchmark of the offline windows of a large fleet: 50 robots x 20 segments (issue 13).

Usage::

    .venv/bin/python benchmarks/bench_fleet_windows.py [--robots 50] [--segments 20]
        [--jobs 1 2] [--seed S] [--cvxpy]

The robot type and its tube are the shipped ones (``config/paper_scenario.yaml`` and the
tube section of ``config/paper_delays.yaml``, no synthesis), as in
``bench_route_certification.py``, whose seeded random walks this benchmark reuses: every
robot gets a walk of exactly ``--segments`` segments (1.8-3.5 m, turns up to 45 deg) in a
40 m x 40 m area, drawn again until the tube absorbs every corner, cut into tube pieces by
the offline phase's own functions
(:func:`skidsync_ros.core.online.routes.route_reference`: fillets, timing at vD, tube
pieces with the dwell pieces at both ends). The safety distance is 2 gamma of the type.

The windows stage (:func:`skidsync_ros.core.offline.windows.fleet_windows`, exact method,
covered-pair skip) is timed for every ``--jobs`` value (wall clock and the CPU time of this
process; worker processes' CPU is not in it), with the SOCPs on the default direct path
(:class:`skidsync_ros.core.offline.windows.exact.ConicForm`). With ``--cvxpy`` it is also
timed with the SOCPs solved through cvxpy's ``problem.solve`` (the reference path,
``windows_solver('cvxpy')``, one job), in the same run, and the ratio is printed. Every
run's windows must be identical to the first's (exit status 1 otherwise). The time to
draw the routes and cut them into pieces is printed apart; it is not part of the stage.
"""

from __future__ import annotations

import argparse
from importlib.util import module_from_spec, spec_from_file_location
from pathlib import Path
import sys
import time

import numpy as np

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.common.trajectory import TubePiece
from skidsync_ros.core.offline.windows import fleet_windows
from skidsync_ros.core.offline.windows.exact import windows_solver
from skidsync_ros.core.online.routes import RobotTube, route_reference

HERE = Path(__file__).resolve().parent
# The route benchmark's robot types and walks, by path (benchmarks/ is not a package).
_SPEC = spec_from_file_location('bench_route_certification',
                                HERE / 'bench_route_certification.py')
routes_bench = module_from_spec(_SPEC)
_SPEC.loader.exec_module(routes_bench)


def fleet_pieces(rng: np.random.Generator, robots: int, segments: int,
                 robot_tube: RobotTube) -> dict[str, list[TubePiece]]:
    """Return ``robots`` robots' tube pieces on random walks of ``segments`` segments."""
    fleet = {}
    for index in range(robots):
        name = f'robot{index + 1}'
        for _ in range(1000):
            walk = routes_bench.random_walk(rng, segments)
            try:
                _, _, _, pieces = route_reference(name, walk, robot_tube)
            except InputError:
                continue
            fleet[name] = pieces
            break
        else:
            raise RuntimeError(f'no admissible walk of {segments} segments in 1000 draws')
    return fleet


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments, time the windows stage, compare the runs."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--robots', type=int, default=50)
    parser.add_argument('--segments', type=int, default=20)
    parser.add_argument('--jobs', type=int, nargs='+', default=[1, 2])
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--cvxpy', action='store_true',
                        help='also time the reference path (SOCPs through cvxpy), one job')
    args = parser.parse_args(argv)
    if args.robots < 2 or args.segments < 1 or any(jobs < 1 for jobs in args.jobs):
        parser.error('expected --robots >= 2, --segments >= 1 and --jobs >= 1')
    robot_tube = routes_bench.robot_types()[0]
    start = time.perf_counter()
    fleet = fleet_pieces(np.random.default_rng(args.seed), args.robots, args.segments,
                         robot_tube)
    safety = 2.0 * robot_tube.gamma
    pieces = sum(len(p) for p in fleet.values())
    print(f'fleet windows, seed {args.seed}: {args.robots} robots x {args.segments} segments '
          f'in {routes_bench.AREA:g} x {routes_bench.AREA:g} m, {pieces} tube pieces, '
          f'{args.robots * (args.robots - 1) // 2} robot pairs, safety distance '
          f'{safety:.4f} m; routes and pieces drawn in {time.perf_counter() - start:.1f} s')
    runs = [('direct', jobs) for jobs in args.jobs]
    if args.cvxpy:
        runs.append(('cvxpy', 1))
    first = None
    status = 0
    times: dict[tuple[str, int], float] = {}
    for solver, jobs in runs:
        wall, cpu = time.perf_counter(), time.process_time()
        with windows_solver(solver):
            found = fleet_windows(fleet, safety, jobs=jobs)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        times[(solver, jobs)] = cpu if jobs == 1 else wall
        conflicts = sum(1 for windows in found.values() if windows) // 2
        if first is None:
            same = 'first run'
        else:
            same = 'identical' if found == first else 'DIFFERENT'
        if first is None:
            first = found
        elif found != first:
            status = 1
        print(f'  {solver:6s} jobs {jobs}: wall {wall:7.2f} s, cpu (this process) '
              f'{cpu:7.2f} s, {conflicts} conflicting pairs, windows {same}')
    if ('cvxpy', 1) in times and ('direct', 1) in times:
        print(f'  ratio cvxpy / direct (cpu, one job): '
              f'{times[("cvxpy", 1)] / times[("direct", 1)]:.2f}')
    return status


if __name__ == '__main__':
    sys.exit(main())
