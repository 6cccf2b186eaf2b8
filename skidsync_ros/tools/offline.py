"""
``offline``: the offline phase as a command (paper Sect. III.A).

Usage::

    offline SCENARIO.yaml -o DELAYS.yaml [--method exact|paper] [--jobs N]
            [--nonlinear-check refuse|warn|off] [--cache-dir DIR] [--no-cache]
            [--clear-cache] [--quiet]

Reads a fleet scenario, synthesises the robust controller and tube (LMIs, cvxpy +
Clarabel), computes every robot pair's forbidden departure offsets and writes the delays
file, a ROS 2 parameter file for the coordinator, trackers, simulation and monitor.
Before the windows, the tube's levels are searched on the exact nonlinear plant
(:mod:`skidsync_ros.core.offline.nonlinear_check`); by default a tube it breaks is refused.
The tube and those verdicts are cached
(:class:`skidsync_ros.core.offline.pipeline.TubeCache`), so a
run that changes only the routes skips the synthesis. A mixed fleet (``robot_types``,
docs/scenario.md) gets one tube per robot type, each cached under its own sections.
Progress goes to stderr. Exit status 2 on bad input, with a one-line message and no
traceback; the output file is written atomically, so it is never left partial.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Optional, Sequence

import numpy as np

from skidsync_ros.core.io.delays import write_delays
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.offline.pipeline import (default_cache_dir, NONLINEAR_CHECK_MODES,
                                                run_offline, TubeCache)
from skidsync_ros.core.io.scenario import load_scenario

EXIT_BAD_INPUT = 2


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line interface of ``offline``."""
    parser = argparse.ArgumentParser(
        prog='offline', description='Offline phase: tube synthesis and forbidden departure '
        'windows of a fleet scenario, written as a ROS 2 parameter file.')
    parser.add_argument('scenario', help='scenario YAML file (docs/scenario.md)')
    parser.add_argument('-o', '--output', required=True,
                        help='delays file to write (docs/delays-file.md)')
    parser.add_argument('--method', choices=('exact', 'paper'), default='exact',
                        help='exact: two SOCPs per piece pair (default); paper: the '
                        "paper's alpha grid (eqs. 20-31), for cross-checks")
    parser.add_argument('--jobs', type=int, default=1,
                        help='processes for the lambdas of the tube synthesis, the levels of '
                        'the nonlinear check and the robot pairs of the windows (default 1; '
                        'the output does not depend on it)')
    parser.add_argument('--departure-tolerance', type=float, default=None, metavar='S',
                        help='seconds a robot may depart after its grant; the windows are '
                        'widened by it (default: derived from the windows, >= Ts)')
    parser.add_argument('--nonlinear-check', choices=NONLINEAR_CHECK_MODES, default='refuse',
                        help='after the synthesis, search the tube levels on the exact '
                        'nonlinear plant (core/offline/nonlinear_check.py): refuse (exit 2) a '
                        'tube it breaks (default), warn only, or skip the search')
    parser.add_argument('--nonlinear-lmi', action='store_true',
                        help='write the LMIs with the terms that cover the nonlinear plant '
                        '(core/common/model.py: nonlinear_terms); docs/paper-deviations.md says '
                        'where that stands')
    parser.add_argument('--diagnosis-budget', type=float, default=20.0, metavar='S',
                        help='seconds the search for the bound to name may take when the '
                        'tube LMIs are infeasible (default 20; 0: no search)')
    parser.add_argument('--cache-dir', metavar='DIR', default=None,
                        help='tube cache directory (default: $SKIDSYNC_CACHE_DIR, else '
                        '~/.cache/skidsync_ros); the tube is reused when the robot, control, '
                        'limits, initial error, tube options and nominal speed are unchanged')
    parser.add_argument('--no-cache', action='store_true',
                        help='neither read nor write the tube cache')
    parser.add_argument('--clear-cache', action='store_true',
                        help='delete every cached tube of the cache directory first')
    parser.add_argument('--quiet', action='store_true', help='no progress output')
    return parser


def format_matrix(matrix: np.ndarray) -> str:
    """Rows of a delay matrix, two decimals, for the summary."""
    return '\n'.join('  [' + ', '.join(f'{value:9.2f}' for value in row) + ']'
                     for row in matrix)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the offline phase; returns the exit status."""
    args = build_parser().parse_args(argv)
    started = time.monotonic()

    def progress(message: str) -> None:
        if not args.quiet:
            print(f'[{time.monotonic() - started:7.1f} s] {message}', file=sys.stderr,
                  flush=True)

    if not args.diagnosis_budget >= 0.0:
        print(f'offline: error: --diagnosis-budget: expected seconds >= 0, got '
              f'{args.diagnosis_budget}', file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.jobs < 1:
        print(f'offline: error: --jobs: expected an integer >= 1, got {args.jobs}',
              file=sys.stderr)
        return EXIT_BAD_INPUT
    cache = (None if args.no_cache
             else TubeCache(args.cache_dir or default_cache_dir(), args.nonlinear_lmi))
    try:
        if args.clear_cache:
            cleared = TubeCache(args.cache_dir or default_cache_dir())
            progress(f'cache: {cleared.clear()} cached tubes deleted from {cleared.directory}')
        scenario = load_scenario(args.scenario)
        progress(f'scenario {scenario.name!r}: {len(scenario.robots)} robots, '
                 + (f'2 gamma = {2 * scenario.gamma:.4f} m' if not scenario.mixed else
                    'robot types ' + ', '.join(
                        f'{name} (gamma = {view.gamma:.4f} m)'
                        for name, view in scenario.type_views().items())))
        result = run_offline(scenario, method=args.method, jobs=args.jobs,
                             progress=progress,
                             departure_tolerance=args.departure_tolerance,
                             nonlinear_check=args.nonlinear_check, cache=cache,
                             nonlinear_lmi=args.nonlinear_lmi,
                             diagnosis_budget=args.diagnosis_budget)
        data = result.delays_data()
        header = (f'Delays file written by: offline {args.scenario} -o {args.output} '
                  f'--method {args.method} --nonlinear-check {args.nonlinear_check}\n'
                  f'Scenario sha256: {scenario.digest}\n'
                  'Layout: docs/delays-file.md. Do not edit by hand: regenerate.')
        write_delays(args.output, data, header=header)
    except InputError as error:
        print(f'offline: error: {error}', file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as error:
        print(f'offline: error: {error}', file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print('offline: interrupted; no output written', file=sys.stderr)
        return 130
    print(f'robots (row order): {", ".join(data.robots)}')
    if not data.mixed:
        print(f'gamma = {data.gamma:.4f} m, 2 gamma = {data.safety_distance:.4f} m')
    else:
        for name, kind in data.robot_types.items():
            members = [robot for robot in data.robots if data.type_of(robot) == name]
            print(f'robot type {name}: gamma = {kind.gamma:.4f} m, lambda = '
                  f'{kind.tube.contraction:.3f}, robots {", ".join(members) or "none"}')
        print('safety distance gamma_i + gamma_j of each pair, m:')
        for index, first in enumerate(data.robots):
            for second in data.robots[index + 1:]:
                print(f'  {first} - {second}: {data.pair_safety_distance(first, second):.4f}')
    print('delta_lower [i][j] (hull of forbidden start_j - start_i), s:')
    print(format_matrix(data.delta_lower))
    print('delta_upper, s:')
    print(format_matrix(data.delta_upper))
    print(f'departure tolerance: {data.departure_tolerance:.2f} s')
    print('forbidden windows of start_j - start_i (exact, widened by the tolerance), s:')
    for (first, second), intervals in sorted(data.windows.items()):
        text = ', '.join(f'({lo:.2f}, {hi:.2f})' for lo, hi in intervals)
        print(f'  {first} -> {second}: {text}')
    broken = [level for level in result.nonlinear if not level.holds]
    if broken:
        print(f'WARNING: not invariant on the nonlinear plant ({len(broken)} of '
              f'{len(result.nonlinear)} levels searched): {broken[0].summary()}')
    print(f'written {args.output} in {time.monotonic() - started:.1f} s')
    return 0


def console_main() -> None:
    """Console-script entry point."""
    sys.exit(main())


if __name__ == '__main__':
    console_main()
