"""
The command line of ``experiment``: options, their checks, and the run of the whole tool.

Usage::

    experiment [--scenario config/paper_scenario.yaml] [--runs 10] [--seed S]
               [--windows exact|hull] [--output DIR] [--domain-ids 80-89] ...

:func:`main` prepares the delays file (offline phase), runs the runs
(:class:`~skidsync_ros.tools.experiment.runner.Experiment`), then writes the outputs
(:func:`~skidsync_ros.tools.experiment.outputs.write_outputs`). Exit status: 0 when every
claim holds in every run, 1 when a claim fails or a run could not be completed, 2 on bad
input (one line on stderr, no traceback), 130 on Ctrl-C or SIGTERM. The child processes are
always stopped (SIGINT, then SIGKILL) before exiting.
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
import signal
import sys
import time
from typing import Any, NoReturn, Optional, Sequence

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.io.scenario import load_scenario
from skidsync_ros.core.online.scheduler import MODES
from skidsync_ros.tools.experiment.outputs import (make_output_dir, remove_if_empty,
                                                   write_outputs)
from skidsync_ros.tools.experiment.processes import parse_domain_ids, RunError
from skidsync_ros.tools.experiment.routes_run import ROUTES_MODES, ROUTES_SCENARIO, run_routes
from skidsync_ros.tools.experiment.runner import Experiment, prepare_delays, RunOutcome

EXIT_CLAIM_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130
DEFAULT_SCENARIO = 'config/paper_scenario.yaml'
DEFAULT_DOMAINS = '80-89'


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f'{self.prog}: error: {message}\n')


def build_parser() -> argparse.ArgumentParser:
    """Build the command-line interface of ``experiment``."""
    parser = _Parser(prog='experiment', description='The paper\'s experiment (Sect. IV) '
                     'end to end: offline phase, then runs through the real nodes over DDS '
                     'in lockstep sim time, then tables, figures, bags and a report.')
    parser.add_argument('--scenario', default=None,
                        help=f'scenario YAML file (default {DEFAULT_SCENARIO}; with --routes '
                        f'{ROUTES_SCENARIO})')
    parser.add_argument('--delays', default=None,
                        help='delays file to reuse when it matches the scenario (default: '
                        'the scenario\'s name with "scenario" replaced by "delays")')
    parser.add_argument('--runs', type=int, default=10, help='number of runs (default 10)')
    parser.add_argument('--seed', type=int, default=0, help='master seed (default 0)')
    parser.add_argument('--windows', choices=MODES, default='exact',
                        help='coordinator windows_mode (default exact)')
    parser.add_argument('--output', default='experiment_results',
                        help='output directory; results go to DIR/<UTC timestamp>/')
    parser.add_argument('--domain-ids', default=DEFAULT_DOMAINS,
                        help='ROS_DOMAIN_IDs for the runs, "A-B" or "A,B,...", used in turn '
                        f'(default {DEFAULT_DOMAINS})')
    parser.add_argument('--request-mean', type=float, default=30.0,
                        help='mean of the request times of robots 2..N, s (default 30)')
    parser.add_argument('--request-sd', type=float, default=15.0,
                        help='standard deviation of the request times, s (default 15)')
    parser.add_argument('--request-max', type=float, default=60.0,
                        help='request times are truncated to [0, this], s (default 60, '
                        'Table I t_act)')
    parser.add_argument('--tail', type=float, default=5.0,
                        help='sim seconds simulated after the last planned arrival '
                        '(default 5)')
    parser.add_argument('--slip-mode', choices=('random', 'extreme'), default='random',
                        help='simulation slip_mode (default random)')
    parser.add_argument('--delay-mode', choices=('random', 'max'), default='random',
                        help='simulation delay_mode (default random)')
    parser.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap',
                        help='bag storage (default mcap)')
    parser.add_argument('--snapshot-run', type=int, default=None,
                        help='run of the Fig. 6 snapshot (default: the closest approach)')
    parser.add_argument('--jobs', type=int, default=1,
                        help='robot pairs in parallel in the offline phase (default 1)')
    parser.add_argument('--stall-timeout', type=float, default=60.0,
                        help='wall seconds without progress before a run is abandoned '
                        '(default 60)')
    parser.add_argument('--startup-timeout', type=float, default=120.0,
                        help='wall seconds for the nodes of a run to come up (default 120)')
    parser.add_argument('--safety-stop', action='store_true',
                        help='let the monitor stop robots on an alarm (default: advisory)')
    parser.add_argument('--quiet', action='store_true', help='no progress output')
    routes = parser.add_argument_group('route mode end to end (--routes online; '
                                       'docs/route-mode.md, "End-to-end run")')
    routes.add_argument('--routes', choices=ROUTES_MODES, default=None,
                        help='online: the coordinator in route mode, every robot driving '
                        '--tasks random warehouse tasks, each route certified at its request')
    routes.add_argument('--robots', type=int, default=None,
                        help='with --routes: the first N robots of the scenario (default all)')
    routes.add_argument('--tasks', type=int, default=3,
                        help='with --routes: tasks per robot (default 3)')
    routes.add_argument('--sim-limit', type=float, default=3600.0,
                        help='with --routes: stop at this sim time, s (default 3600)')
    routes.add_argument('--dwell', type=float, default=2.0,
                        help='with --routes: sim seconds from an arrival to the next request '
                        '(default 2)')
    routes.add_argument('--retry-wait', type=float, default=5.0,
                        help='with --routes: sim seconds before a refused request '
                        '(no_feasible_start...) is made again (default 5)')
    return parser


def check_arguments(args: argparse.Namespace) -> None:
    """
    Check the ranges that argparse cannot check.

    Raises
    ------
    InputError
        naming the option.

    """
    if not 1 <= args.runs <= 99:
        raise InputError(f'expected 1 to 99 runs, got {args.runs}', key='--runs')
    if args.seed < 0:
        raise InputError(f'expected a seed >= 0, got {args.seed}', key='--seed')
    for key, value in (('--request-mean', args.request_mean), ('--request-sd', args.request_sd),
                       ('--request-max', args.request_max), ('--tail', args.tail),
                       ('--stall-timeout', args.stall_timeout),
                       ('--startup-timeout', args.startup_timeout)):
        if not math.isfinite(value):
            raise InputError(f'expected a finite number, got {value}', key=key)
    if args.request_sd <= 0.0:
        raise InputError(f'expected a standard deviation > 0, got {args.request_sd:g}',
                         key='--request-sd')
    if args.request_max < 0.0:
        raise InputError(f'expected a number >= 0, got {args.request_max:g}',
                         key='--request-max')
    if args.tail < 0.0:
        raise InputError(f'expected a number >= 0, got {args.tail:g}', key='--tail')
    if args.stall_timeout <= 0.0 or args.startup_timeout <= 0.0:
        raise InputError('expected timeouts > 0 s', key='--stall-timeout')
    if args.jobs < 1:
        raise InputError(f'expected an integer >= 1, got {args.jobs}', key='--jobs')
    if args.snapshot_run is not None and not 1 <= args.snapshot_run <= args.runs:
        raise InputError(f'expected a run between 1 and {args.runs}, got {args.snapshot_run}',
                         key='--snapshot-run')
    parse_domain_ids(args.domain_ids)
    if args.routes is not None:
        if not 1 <= args.tasks <= 1000:
            raise InputError(f'expected 1 to 1000 tasks, got {args.tasks}', key='--tasks')
        if args.robots is not None and args.robots < 1:
            raise InputError(f'expected at least 1 robot, got {args.robots}', key='--robots')
        for key, value in (('--sim-limit', args.sim_limit), ('--dwell', args.dwell),
                           ('--retry-wait', args.retry_wait)):
            if not math.isfinite(value) or value < 0.0 or (key != '--dwell' and value == 0.0):
                raise InputError(f'expected a finite number > 0 (--dwell: >= 0), got {value}',
                                 key=key)


def find_scenario(name: str) -> Path:
    """
    Resolve the scenario path; the default also in the installed share directory.

    ``config/paper_scenario.yaml`` relative to the working directory (a source tree) or,
    failing that, in ``share/skidsync_ros/config`` of an installed package (``ros2 run``).
    """
    path = Path(name)
    if path.exists() or name not in (DEFAULT_SCENARIO, ROUTES_SCENARIO):
        return path
    try:
        from ament_index_python.packages import get_package_share_directory
        installed = Path(get_package_share_directory('skidsync_ros')) / name
    except (ImportError, LookupError, OSError, ValueError):
        return path
    return installed if installed.exists() else path


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the experiment; returns the exit status (see the module docstring)."""
    args = build_parser().parse_args(argv)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

    def say(message: str) -> None:
        if not args.quiet:
            print(f'experiment: {message}', file=sys.stderr, flush=True)

    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    command = 'experiment ' + ' '.join(sys.argv[1:] if argv is None else list(argv))
    try:
        out_dir: Optional[Path] = None
        if args.scenario is None:
            args.scenario = DEFAULT_SCENARIO if args.routes is None else ROUTES_SCENARIO
        if args.routes is not None:
            return _main_routes(args, command, say)
        try:
            check_arguments(args)
            scenario_path = find_scenario(args.scenario)
            scenario = load_scenario(scenario_path)
            out_dir = make_output_dir(args.output)
            say(f'output in {out_dir}')
            delays_path, data, how = prepare_delays(scenario, scenario_path, args.delays,
                                                    out_dir, args.jobs, say)
        except (InputError, OSError) as error:
            print(f'experiment: error: {error}', file=sys.stderr)
            if out_dir is not None:
                remove_if_empty(out_dir)
            return EXIT_BAD_INPUT
        experiment = Experiment(args, scenario, data, delays_path.resolve(),
                                scenario_path.resolve(), out_dir, say)
        outcomes: list[RunOutcome] = []
        try:
            for run in range(1, args.runs + 1):
                plan = experiment.plan(run)
                outcome = experiment.execute(plan, len(outcomes))
                outcomes.append(outcome)
                say(f'run {run} done in {outcome.wall_time:.1f} s wall '
                    f'({outcome.plan.end_ns * 1e-9:.1f} s sim)')
            passed = write_outputs(experiment, outcomes, how, command)
        except RunError as error:
            print(f'experiment: error: {error}', file=sys.stderr)
            return EXIT_CLAIM_FAILED
        except InputError as error:
            print(f'experiment: error: {error}', file=sys.stderr)
            return EXIT_BAD_INPUT
        verdict = 'every claim holds' if passed else 'a claim FAILS'
        print(f'{out_dir}: {len(outcomes)} runs, {verdict} (report.md); '
              f'{time.monotonic() - experiment.started:.1f} s')
        return 0 if passed else EXIT_CLAIM_FAILED
    except KeyboardInterrupt:
        print('experiment: interrupted; the nodes were stopped', file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        signal.signal(signal.SIGTERM, previous)


def _main_routes(args: argparse.Namespace, command: str, say: Any) -> int:
    """Run ``--routes online`` (:func:`routes_run.run_routes`); bad input: status 2."""
    out_dir: Optional[Path] = None
    try:
        check_arguments(args)
        args.scenario = str(find_scenario(args.scenario))
        out_dir = make_output_dir(args.output)
        say(f'output in {out_dir}')
        return run_routes(args, out_dir, command, say)
    except (InputError, OSError) as error:
        print(f'experiment: error: {error}', file=sys.stderr)
        if out_dir is not None:
            remove_if_empty(out_dir)
        return EXIT_BAD_INPUT


def console_main() -> None:
    """Console-script entry point."""
    sys.exit(main())
