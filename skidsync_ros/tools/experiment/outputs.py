"""
The experiment's outputs: the output directory, tables, figures, summary.json, report.md.

Everything is written atomically (:func:`skidsync_ros.core.io.fileio.atomic_write_text`)
into ``DIR/<UTC timestamp>/``; the layout of each file is in ``docs/experiment.md``. The
numbers come from :mod:`skidsync_ros.core.report.metrics` on the arrays read back from each
run's bag; the baseline column (what no coordination, the hull windows and conflict-zone
reservation would have given for the same requests) from
:mod:`skidsync_ros.core.report.comparison`, computed here with the pure closed loop.
"""

from __future__ import annotations

import datetime
import importlib.metadata
import json
import math
import os
from pathlib import Path
import platform
import time
from typing import Optional, Sequence, TYPE_CHECKING

from skidsync_ros.core.io.bagio import plain_json
from skidsync_ros.core.io.fileio import atomic_write_text
from skidsync_ros.core.report import comparison, figures, metrics, tables

if TYPE_CHECKING:       # the runner imports nothing from here; no import at run time
    from skidsync_ros.tools.experiment.runner import Experiment, RunOutcome

SOFTWARE = ('numpy', 'scipy', 'cvxpy', 'matplotlib', 'rosbags', 'PyYAML', 'skidsync_ros')
RCLPY_DISTRIBUTIONS = ('ros-jazzy-rclpy', 'ros-rclpy', 'rclpy')


def software_versions() -> dict[str, Optional[str]]:
    """Return the versions of Python and of the libraries the experiment uses."""
    versions: dict[str, Optional[str]] = {'python': platform.python_version()}
    for name in SOFTWARE:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    versions['rclpy'] = None
    for name in RCLPY_DISTRIBUTIONS:
        try:
            versions['rclpy'] = f'{importlib.metadata.version(name)} ({name})'
            break
        except importlib.metadata.PackageNotFoundError:
            continue
    versions['rmw_implementation'] = os.environ.get('RMW_IMPLEMENTATION') or 'default'
    return versions


def make_output_dir(base: str) -> Path:
    """Create ``base/<UTC timestamp>/`` (with a suffix if that exists already)."""
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime('%Y%m%dT%H%M%SZ')
    root = Path(base)
    candidate = root / stamp
    suffix = 1
    while True:
        try:
            candidate.mkdir(parents=True, exist_ok=False)
            return candidate
        except FileExistsError:
            suffix += 1
            candidate = root / f'{stamp}_{suffix}'


def remove_if_empty(directory: Path) -> None:
    """Remove an output directory that received nothing."""
    try:
        directory.rmdir()
    except OSError:
        pass


def baseline_comparisons(experiment: 'Experiment', outcomes: Sequence['RunOutcome']
                         ) -> list[comparison.RunComparison]:
    """
    Run the baselines for the requests of every run (``docs/baselines.md``).

    The requests are the coordinator's clock at each request, the closed loop without
    coordination uses the run's simulation seed and slip and delay modes. A run without
    grants has no baseline.
    """
    data, args = experiment.data, experiment.args
    zones = comparison.fleet_zone_windows(data, experiment.scenario)
    result = []
    for outcome in outcomes:
        if not outcome.grants:
            continue
        requests = {grant.robot: grant.request_time for grant in outcome.grants}
        granted = {grant.robot: grant.start_time for grant in outcome.grants}
        result.append(comparison.compare_run(
            outcome.plan.run, data, experiment.scenario, requests, granted,
            outcome.plan.sim_seed, args.slip_mode, args.delay_mode,
            duration=outcome.plan.end_ns * 1e-9, zone_windows=zones))
    closer = comparison.closer_runs(result)
    experiment.say(f'baselines: without coordination {len({run for run, _ in closer})} of '
                   f'{len(result)} runs would have had a pair closer than its safety distance')
    return result


def write_outputs(experiment: 'Experiment', outcomes: Sequence['RunOutcome'], how: str,
                  command: str) -> bool:
    """Write tables, figures, summary.json and report.md; return whether all claims held."""
    data = experiment.data
    out = experiment.out_dir
    args = experiment.args
    run_metrics = [metrics.compute_metrics(o.plan.run, o.recording, data, o.grants)
                   for o in outcomes]
    claims = metrics.evaluate_claims(run_metrics, data)
    comparisons = baseline_comparisons(experiment, outcomes)
    coordinated = {o.plan.run: metrics.pair_closest_approaches(o.recording) for o in outcomes}
    by_run = {c.run: c for c in comparisons}
    timing = [(o.plan.run, o.grants) for o in outcomes]
    atomic_write_text(out / 'table.md', tables.table_markdown(timing, data))
    atomic_write_text(out / 'table.csv', tables.timing_table_csv(timing, data))
    atomic_write_text(out / 'deltas.csv', tables.deltas_csv(data))
    recordings = [(o.plan.run, o.recording) for o in outcomes]
    files = figures.FIGURE_FILES
    figures.plot_distances(recordings, data.safety_distance, out / files['distances'])
    figures.plot_tracking_errors(recordings, data, out / files['tracking_errors'])
    figures.plot_velocities(recordings, data, out / files['velocities'])
    if args.snapshot_run is not None:
        chosen = next(m for m in run_metrics if m.run == args.snapshot_run)
    else:
        chosen = min(run_metrics, key=lambda m: (math.inf if math.isnan(m.min_distance)
                                                 else m.min_distance, m.run))
    outcome = next(o for o in outcomes if o.plan.run == chosen.run)
    _, pair, t_ns = metrics.closest_approach(outcome.recording)
    if t_ns < 0:
        t_ns = int(outcome.recording.clock[-1]) if len(outcome.recording.clock) else 0
    figures.plot_snapshot(chosen.run, outcome.recording, data, outcome.grants, t_ns, pair,
                          out / files['snapshot'])
    figures.plot_schedule(timing, data, out / files['schedule'])
    figures.plot_no_coordination(comparisons, coordinated, out / files['no_coordination'])
    atomic_write_text(out / 'baselines.csv', tables.baselines_csv(comparisons))
    notes = [f'run {o.plan.run}: {note}' for o in outcomes for note in o.notes]
    per_run_claims = {m.run: metrics.run_claims(m, data) for m in run_metrics}
    runs_json = []
    for m, o in zip(run_metrics, outcomes):
        entry = metrics.metrics_json(m, per_run_claims[m.run])
        entry.update(plain_json({
            'bag': f'bags/run_{o.plan.run:02d}', 'domain_id': o.plan.domain,
            'simulation_seed': o.plan.sim_seed, 'end_time': o.plan.end_ns * 1e-9,
            'wall_time': o.wall_time, 'safety_alarms': o.alarms,
            'grants': [vars(g) for g in o.grants], 'notes': o.notes}))
        if m.run in by_run:
            entry['baselines'] = comparison.comparison_json(by_run[m.run])
        runs_json.append(entry)
    summary = {
        'format': 'skidsync_ros experiment summary', 'format_version': 1,
        'command': command, 'scenario': {'file': experiment.args.scenario,
                                         'name': experiment.scenario.name,
                                         'digest': experiment.scenario.digest},
        'delays': {'file': 'delays.yaml', 'source': how,
                   'delta_lower': data.delta_lower, 'delta_upper': data.delta_upper,
                   'departure_tolerance': getattr(data, 'departure_tolerance', None)},
        'robots': list(data.robots), 'gamma': data.gamma,
        'safety_distance': data.safety_distance,
        'limits': {'error_box': list(data.error_box), 'speed_min': data.speed_min,
                   'speed_max': data.speed_max, 'yaw_rate_max': data.yaw_rate_max},
        'seed': args.seed, 'windows_mode': args.windows,
        'requests': {'first_robot': 0.0, 'distribution': 'truncated Gaussian',
                     'mean': args.request_mean, 'sd': args.request_sd,
                     'range': [0.0, args.request_max]},
        'simulation': {'slip_mode': args.slip_mode, 'delay_mode': args.delay_mode,
                       'tail': args.tail},
        'snapshot_run': chosen.run, 'runs': runs_json,
        'no_coordination_closer': [
            {'run': run, 'pair': pair.label, 'distance': pair.distance, 'time': pair.time,
             'safety_distance': pair.safety_distance}
            for run, pair in comparison.closer_runs(comparisons)],
        'claims': metrics.claims_json(claims), 'passed': metrics.all_passed(claims),
        'software': software_versions(),
        'wall_time': time.monotonic() - experiment.started,
    }
    atomic_write_text(out / 'summary.json',
                      json.dumps(plain_json(summary), indent=1, sort_keys=False) + '\n')
    links = {'Table II analogue (Markdown)': 'table.md', 'Table II analogue (CSV)': 'table.csv',
             'delay matrices (CSV)': 'deltas.csv', 'summary (JSON)': 'summary.json',
             'delays file': 'delays.yaml',
             'Fig. 3 analogue: distances': files['distances'],
             'Fig. 4 analogue: tracking errors': files['tracking_errors'],
             'Fig. 5 analogue: velocities': files['velocities'],
             f'Fig. 6 analogue: snapshot of run {chosen.run}': files['snapshot'],
             'schedule chart': files['schedule'],
             'baselines per run and robot (CSV)': 'baselines.csv',
             'baseline: closest approach without coordination': files['no_coordination']}
    setup = [('command', f'`{command}`'),
             ('scenario', f'{experiment.args.scenario} ({experiment.scenario.name}, sha256 '
                          f'{experiment.scenario.digest[:12]})'),
             ('delays file', f'delays.yaml, {how}'),
             ('runs', f'{len(outcomes)}, seed {args.seed}, windows mode {args.windows}'),
             ('requests', f'robot {data.robots[0]} at 0 s; the others Gaussian(mean '
                          f'{args.request_mean:g} s, sd {args.request_sd:g} s) truncated to '
                          f'[0, {args.request_max:g}] s, rounded up to the next control '
                          'instant'),
             ('simulation', f'lockstep, slip {args.slip_mode}, delay {args.delay_mode}, '
                            f'{args.tail:g} s after the last planned arrival'),
             ('baselines', 'for the same requests: no coordination (the pure closed loop, '
                           'each run\'s simulation seed), the hull windows, conflict-zone '
                           'reservation (docs/baselines.md)'),
             ('monitor', 'safety stop on' if args.safety_stop else 'advisory (safety stop '
                                                                   'off)'),
             ('software', ', '.join(f'{k} {v}' for k, v in software_versions().items()))]
    title = f'Experiment report: {experiment.scenario.name} (paper Sect. IV)'
    bags = [f'bags/run_{o.plan.run:02d}' for o in outcomes]
    atomic_write_text(out / 'report.md', tables.report_markdown(
        title, setup, claims, run_metrics, data, links, bags, notes,
        tables.baseline_markdown(comparisons, coordinated, args.windows)))
    return metrics.all_passed(claims)
