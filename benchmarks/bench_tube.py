"""
Benchmark of the tube synthesis: today's code against the synthesis before issue 10.

Usage::

    .venv/bin/python benchmarks/bench_tube.py [SCENARIO.yaml] [--repeats N]
        [--before COMMIT]

Measured side by side in one run, on one scenario (default: the shipped
``config/paper_scenario.yaml``):

- ``before``: :func:`synthesize_tube` of ``skidsync_ros/core/offline/tube.py`` at ``COMMIT``
  (default 96c5a40, the last commit before issue 10), read with ``git show`` and loaded
  as a module beside today's package;
- ``now``: today's :func:`skidsync_ros.core.offline.tube.synthesize_tube` (disturbances normalised
  in the LMI, the same lambda grid);
- ``cached``: :meth:`skidsync_ros.core.offline.pipeline.TubeCache.load` of the tube just stored,
  what
  a run that changes only the routes pays instead of the synthesis;
- ``nonlinear check``: :func:`skidsync_ros.core.offline.nonlinear_check.adversarial_check` on
  levels 1 and ``corner_level_max`` with the offline defaults.

Prints the median of the repeats, the ratios, and the objective and lambda each synthesis
chose (they must agree to solver accuracy).

``--profile-lambda LAMBDA`` times one solve of the full and of the mirror-reduced
problem (CPU; cvxpy's compile and Clarabel's solve; the numerical certificate check).

With ``--speed`` (issue 10, the screened synthesis)::

    .venv/bin/python benchmarks/bench_tube.py --speed [SCENARIO.yaml] [--jobs N]
        [--repeats N] [--refusal UNCERTIFIABLE.yaml] [--refusal-repeats N]
        [--before COMMIT]

times, alternately in one run, the synthesis that solves every lambda in full
(``synthesize_tube(screen=False)``, the code path before the screening) and the screened
one (``screen=True``, the default), with ``--jobs`` processes, and checks that both give
the same K, P and lambda to the last digit. With ``--refusal`` it also times the refusal
of an uncertifiable scenario (``--diagnosis-budget`` 20 s, as ``offline``): the
``synthesize_tube`` of ``COMMIT`` (loaded with ``git show``, in this process: one job)
against today's with ``--jobs``.
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path
import statistics
import subprocess
import sys
import tempfile
import time
from types import ModuleType
from typing import Callable

import numpy as np

from skidsync_ros.core.common.errors import SynthesisError
from skidsync_ros.core.offline.nonlinear_check import adversarial_check
from skidsync_ros.core.offline.pipeline import TubeCache
from skidsync_ros.core.io.scenario import load_scenario
from skidsync_ros.core.offline.lmi import CERTIFICATE_TOLERANCE, lmi_certificate
from skidsync_ros.core.offline.tube import (_input_box as input_box, departure_states,
                                            initial_corner_states, MirroredSynthesizer,
                                            scenario_lmi_models, scenario_model,
                                            synthesize_tube, TubeSynthesizer)

ROOT = Path(__file__).resolve().parents[1]


def module_at(commit: str, path: str, name: str) -> ModuleType:
    """Load ``path`` as it was at ``commit`` (git show) as a module called ``name``."""
    source = subprocess.run(['git', 'show', f'{commit}:{path}'], cwd=ROOT, check=True,
                            capture_output=True, text=True).stdout
    spec = importlib.util.spec_from_loader(name, loader=None)
    assert spec is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    exec(compile(source, f'{commit}:{path}', 'exec'), module.__dict__)
    return module


def timed(function: Callable[[], object], repeats: int) -> tuple[float, object]:
    """Median wall time of ``repeats`` calls and the last result."""
    times = []
    result: object = None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def refusal_time(function: Callable[[], object]) -> tuple[float, str]:
    """Wall time of a synthesis expected to fail, and the first line of its error."""
    start = time.perf_counter()
    try:
        function()
    except SynthesisError as error:
        return time.perf_counter() - start, str(error).splitlines()[0]
    return time.perf_counter() - start, 'NOT REFUSED'


def speed(args: argparse.Namespace) -> int:
    """Screened synthesis against the full grid (and the refusal), side by side."""
    scenario = load_scenario(args.scenario)
    full_times, screened_times = [], []
    same = True
    for repeat in range(args.repeats):
        order = [False, True] if repeat % 2 == 0 else [True, False]
        for screen in order:
            start = time.perf_counter()
            tube = synthesize_tube(scenario, jobs=args.jobs, screen=screen)
            (screened_times if screen else full_times).append(time.perf_counter() - start)
            if screen:
                screened = tube
            else:
                full = tube
        identical = (full.contraction == screened.contraction
                     and np.array_equal(full.gain, screened.gain)
                     and np.array_equal(full.shape_matrix, screened.shape_matrix))
        same = same and identical
    full_median = statistics.median(full_times)
    screened_median = statistics.median(screened_times)
    print(f'scenario {args.scenario}, --jobs {args.jobs}, median of {args.repeats} run(s)')
    print(f'  every lambda in full (screen=False): {full_median:8.2f} s  '
          f'({", ".join(f"{t:.1f}" for t in full_times)})')
    print(f'  screened (screen=True):              {screened_median:8.2f} s  '
          f'({", ".join(f"{t:.1f}" for t in screened_times)})  screened / full = '
          f'{screened_median / full_median:.2f}')
    print(f'  lambda {screened.contraction:.3f}, trace(Q_xy) {screened.objective!r}; '
          f'K, P and lambda identical to the last digit: {"yes" if same else "NO"}')
    if args.refusal:
        refused = load_scenario(args.refusal)
        old = module_at(args.before, 'skidsync_ros/core/offline/tube.py',
                        'tube_before_screening')
        old_times, new_times = [], []
        for repeat in range(args.refusal_repeats):
            old_time, old_message = refusal_time(
                lambda: old.synthesize_tube(refused, diagnosis_budget=20.0))
            new_time, new_message = refusal_time(
                lambda: synthesize_tube(refused, diagnosis_budget=20.0, jobs=args.jobs))
            old_times.append(old_time)
            new_times.append(new_time)
        print(f'refusal of {args.refusal} (diagnosis budget 20 s), median of '
              f'{args.refusal_repeats} run(s)')
        print(f'  {args.before}, one job:  {statistics.median(old_times):8.2f} s  '
              f'({old_message})')
        print(f'  now, --jobs {args.jobs}:     {statistics.median(new_times):8.2f} s  '
              f'({new_message})  now / before = '
              f'{statistics.median(new_times) / statistics.median(old_times):.2f}')
    return 0 if same else 1


def profile_solve(args: argparse.Namespace) -> int:
    """Time one lambda: compile, solve and certificate check, full and mirror-reduced."""
    scenario = load_scenario(args.scenario)
    model = scenario_model(scenario)
    arguments = (model, list(scenario.limits.error_box), input_box(scenario),
                 initial_corner_states(model, scenario.initial_error),
                 scenario.tube.corner_level_max, departure_states(model, scenario.initial_error))
    lam = args.profile_lambda
    print(f'scenario {args.scenario}, lambda {lam}, CPU seconds of this process')
    for kind in (TubeSynthesizer, MirroredSynthesizer):
        synthesizer = kind(*arguments, lmi_models=scenario_lmi_models(scenario))
        for attempt in ('first solve (compiles)', 'second solve (compiled)'):
            start = time.process_time()
            tube = synthesizer.solve(lam)
            total = time.process_time() - start
            stats = synthesizer.problem.solver_stats
            start = time.process_time()
            holds = tube is not None and lmi_certificate(
                tube.certificate, tube.shape_matrix, tube.gain, lam).holds(CERTIFICATE_TOLERANCE)
            check = time.process_time() - start
            print(f'  {kind.__name__}, {attempt}: {total:.2f} s (cvxpy compile '
                  f'{synthesizer.problem.compilation_time or 0.0:.2f} s wall, Clarabel '
                  f'{stats.solve_time:.2f} s wall, {stats.num_iters} iterations), '
                  f'{synthesizer.problem.status}, trace(Q_xy) '
                  f'{tube.objective if tube else float("nan"):.10f}; certificate check '
                  f'{check:.4f} s, holds: {holds}')
    return 0


def main() -> int:
    """Run the benchmark and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('scenario', nargs='?', default=str(ROOT / 'config' /
                                                           'paper_scenario.yaml'))
    parser.add_argument('--repeats', type=int, default=1)
    parser.add_argument('--before', default=None,
                        help='commit to compare with (default 96c5a40; with --speed '
                        'c8b9c91, the last commit before the screening)')
    parser.add_argument('--speed', action='store_true',
                        help='screened synthesis against the full grid (module docstring)')
    parser.add_argument('--jobs', type=int, default=1)
    parser.add_argument('--refusal', default=None, metavar='SCENARIO',
                        help='with --speed: also time the refusal of this scenario')
    parser.add_argument('--refusal-repeats', type=int, default=1)
    parser.add_argument('--profile-lambda', type=float, default=None, metavar='LAMBDA',
                        help='profile one solve at this lambda, full and mirror-reduced')
    args = parser.parse_args()
    if args.profile_lambda is not None:
        return profile_solve(args)
    if args.speed:
        args.before = args.before or 'c8b9c91'
        return speed(args)
    args.before = args.before or '96c5a40'
    scenario = load_scenario(args.scenario)
    old = module_at(args.before, 'skidsync_ros/core/offline/tube.py', 'tube_before_issue_10')
    before_time, before = timed(lambda: old.synthesize_tube(scenario), args.repeats)
    now_time, now = timed(lambda: synthesize_tube(scenario), args.repeats)
    with tempfile.TemporaryDirectory() as directory:
        cache = TubeCache(directory)
        cache.store(scenario, now)   # type: ignore[arg-type]
        cached_time, _ = timed(lambda: cache.load(scenario), max(args.repeats, 5))
    check_time, results = timed(
        lambda: adversarial_check(now, [1.0, now.level_max],   # type: ignore[attr-defined]
                                  starts=12, max_delay=scenario.control.max_delay),
        args.repeats)
    print(f'scenario {args.scenario}, median of {args.repeats} run(s)')
    print(f'  before ({args.before}): {before_time:8.2f} s  lambda '
          f'{before.contraction:.3f}, trace(Q_xy) {before.objective:.6f}')   # type: ignore
    print(f'  now:              {now_time:8.2f} s  lambda {now.contraction:.3f}, '  # type: ignore
          f'trace(Q_xy) {now.objective:.6f}  (now / before = '   # type: ignore
          f'{now_time / before_time:.2f})')
    print(f'  cached load:      {cached_time:8.4f} s  (before / cached = '
          f'{before_time / cached_time:.0f})')
    worst = ', '.join(f'level {r.level:g}: {r.worst:.5f} vs {r.promise:.5f}'
                      for r in results)   # type: ignore[attr-defined]
    print(f'  nonlinear check:  {check_time:8.2f} s  ({worst})')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
