"""
The experiment's tables and report text: the Table II analogue, the delay matrices, report.md.

Pure and light (no matplotlib, no rclpy). The Table II analogue lists, per run and robot,
the request time (the coordinator's clock), the activation time (the granted start, eqs.
37-41) and the delay; the matrices ``delta_lower``/``delta_upper`` of eq. 36 (the eq. 42
analogue) and the exact windows are listed with it. Entry ``[i][j]`` bounds
``start_j - start_i`` (eq. 36's convention; paper-notes 4). The numbers come from
:mod:`skidsync_ros.core.report.metrics`.
"""

from __future__ import annotations

import csv
import io
import math
from typing import Mapping, Optional, Sequence, TYPE_CHECKING

import numpy as np

from skidsync_ros.core.io.delays import DelaysData
from skidsync_ros.core.report.metrics import (all_passed, Claim, format_number, GrantRecord,
                                              RunMetrics)

if TYPE_CHECKING:     # the comparison runs the closed loop; formatting it needs none of that
    from skidsync_ros.core.report.comparison import RunComparison

__all__ = ('timing_table_markdown', 'TIMING_COLUMNS', 'timing_table_csv',
           'delta_matrices_markdown', 'deltas_csv', 'table_markdown', 'report_markdown',
           'baseline_markdown', 'BASELINE_COLUMNS', 'baselines_csv')


def timing_table_markdown(runs: Sequence[tuple[int, Sequence[GrantRecord]]],
                          robots: Sequence[str]) -> str:
    """Format the Table II analogue: a row per run, request/activation/delay per robot."""
    header = ['Run #']
    for robot in robots:
        header += [f'{robot} request [s]', f'{robot} activation [s]', f'{robot} delay [s]']
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---:|' * len(header)]
    for run, grants in runs:
        by_robot = {grant.robot: grant for grant in grants}
        cells = [str(run)]
        for robot in robots:
            grant = by_robot.get(robot)
            if grant is None:
                cells += ['-', '-', '-']
            else:
                cells += [f'{grant.request_time:.2f}', f'{grant.start_time:.2f}',
                          f'{grant.delay:.2f}']
        lines.append('| ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'


TIMING_COLUMNS = ('run', 'robot', 'drawn_request_time', 'request_time', 'start_time',
                  'delay', 'binding', 'edge', 'sequence', 'mode', 'departure_time',
                  'finish_time', 'arrival_time')


def timing_table_csv(runs: Sequence[tuple[int, Sequence[GrantRecord]]],
                     delays: DelaysData) -> str:
    """Format the Table II analogue as CSV: a row per run and robot (:data:`TIMING_COLUMNS`)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator='\n')
    writer.writerow(TIMING_COLUMNS)
    for run, grants in runs:
        for grant in sorted(grants, key=lambda g: delays.robots.index(g.robot)):
            finish = grant.start_time + delays.trajectories[grant.robot].duration
            writer.writerow([run, grant.robot, repr(grant.drawn_request_time),
                             repr(grant.request_time), repr(grant.start_time),
                             repr(grant.delay), grant.binding, grant.edge, grant.sequence,
                             grant.mode, _optional(grant.departure_time), repr(finish),
                             _optional(grant.arrival_time)])
    return buffer.getvalue()


def _optional(value: Optional[float]) -> str:
    return '' if value is None else repr(value)


def _matrix_markdown(robots: Sequence[str], matrix: np.ndarray) -> list[str]:
    lines = ['| i \\ j | ' + ' | '.join(robots) + ' |', '|---|' + '---:|' * len(robots)]
    for i, robot in enumerate(robots):
        cells = ' | '.join(format_number(float(v), 2) for v in matrix[i])
        lines.append(f'| {robot} | {cells} |')
    return lines


def delta_matrices_markdown(delays: DelaysData) -> str:
    """Format the eq. 42 analogue: delta_lower, delta_upper and the windows (Markdown)."""
    robots = list(delays.robots)
    lines = ['Entry [i][j] bounds `start_j - start_i` (eq. 36 convention, paper-notes 4), '
             'in seconds.', '', '**delta_lower** (eq. 36):', '']
    lines += _matrix_markdown(robots, delays.delta_lower)
    lines += ['', '**delta_upper** (eq. 36):', '']
    lines += _matrix_markdown(robots, delays.delta_upper)
    lines += ['', '**Forbidden windows** (open intervals of `start_j - start_i`; the '
              'exact scheduler uses their union, the hull scheduler `[lower, upper]`):', '']
    pairs = sorted(delays.windows.items(), key=lambda item: (robots.index(item[0][0]),
                                                             robots.index(item[0][1])))
    if not pairs:
        lines.append('- none: no pair of robots can conflict')
    for (first, second), intervals in pairs:
        text = ', '.join(f'({format_number(lo, 2)}, {format_number(hi, 2)})'
                         for lo, hi in intervals)
        lines.append(f'- {first} -> {second}: {text}')
    tolerance = getattr(delays, 'departure_tolerance', None)
    if isinstance(tolerance, (int, float)):
        lines += ['', f'Departure tolerance (windows widened by it): {tolerance:.2f} s.']
    return '\n'.join(lines) + '\n'


def deltas_csv(delays: DelaysData) -> str:
    """Format the eq. 36 matrices and windows as CSV: a row per ordered pair (i, j)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator='\n')
    writer.writerow(('robot_i', 'robot_j', 'delta_lower', 'delta_upper', 'windows'))
    for i, first in enumerate(delays.robots):
        for j, second in enumerate(delays.robots):
            if i == j:
                continue
            windows = ' '.join(f'{lo!r}:{hi!r}' for lo, hi in delays.pair_windows(first,
                                                                                  second))
            writer.writerow((first, second, repr(float(delays.delta_lower[i, j])),
                             repr(float(delays.delta_upper[i, j])), windows))
    return buffer.getvalue()


def table_markdown(runs: Sequence[tuple[int, Sequence[GrantRecord]]],
                   delays: DelaysData) -> str:
    """Format the whole ``table.md``: Table II analogue, then the eq. 42 analogue."""
    return ('# Timing of the runs (Table II analogue)\n\n'
            'Request time: the coordinator\'s sim-time clock when it handled the request '
            '(the drawn time rounded up to the next control instant). Activation time: the '
            'granted start (eqs. 37-41). Delay: activation - request.\n\n'
            + timing_table_markdown(runs, delays.robots)
            + '\n# Delay matrices used (eq. 42 analogue)\n\n' + delta_matrices_markdown(delays))


def report_markdown(title: str, setup: Sequence[tuple[str, str]], claims: Sequence[Claim],
                    runs: Sequence[RunMetrics], delays: DelaysData,
                    links: Mapping[str, str], bags: Sequence[str],
                    notes: Sequence[str] = (), baseline: str = '') -> str:
    """
    Format report.md: set-up, each claim with its measured value and verdict, links.

    ``baseline`` is the baselines' section (:func:`baseline_markdown`), after the runs.
    """
    verdict = 'PASS' if all_passed(claims) else 'FAIL'
    lines = [f'# {title}', '', f'**Overall: {verdict}** ({len(runs)} runs)', '', '## Set-up',
             '']
    lines += [f'- {key}: {value}' for key, value in setup]
    lines += ['', '## Claims (paper Sect. IV)', '',
              '| # | claim | measured (worst run) | bound | result | failing runs |',
              '|---|---|---|---|---|---|']
    for index, claim in enumerate(claims, 1):
        failing = ', '.join(str(r) for r in claim.failing_runs) or '-'
        cells = [_cell(claim.statement), _cell(claim.measured), _cell(claim.bound)]
        lines.append(f'| {index} | {cells[0]} | {cells[1]} | {cells[2]} | '
                     f'{"pass" if claim.passed else "FAIL"} | {failing} |')
    lines += ['', '## Per run', '',
              '| run | min distance [m] | pair | at t [s] | monitor min [m] | max tube level '
              '| max abs ex [m] | max abs ey [m] | max abs eth [deg] | v range [m/s] '
              '| max abs w [deg/s] | makespan [s] | arrived |',
              '|---:|---:|---|---:|---:|---:|---:|---:|---:|---|---:|---:|---|']
    for m in runs:
        lines.append(
            f'| {m.run} | {format_number(m.min_distance, 4)} | {m.min_distance_pair or "-"} | '
            f'{format_number(m.min_distance_time, 1)} | '
            f'{format_number(m.monitor_min_distance, 4)} | '
            f'{format_number(m.max_tube_level, 4)} | {format_number(m.max_abs_ex, 4)} | '
            f'{format_number(m.max_abs_ey, 4)} | {format_number(_degrees(m.max_abs_eth), 2)} '
            f'| [{format_number(m.min_v, 3)}, {format_number(m.max_v, 3)}] '
            f'| {format_number(_degrees(m.max_abs_w), 2)} | {format_number(m.makespan, 2)} | '
            f'{"yes" if m.all_arrived else "NO"} |')
    lines += ['', f'Safety distance 2 gamma = {delays.safety_distance:.4f} m (gamma = '
              f'{delays.gamma:.4f} m). Table I: |ex| <= {delays.error_box[0]:g} m, |ey| <= '
              f'{delays.error_box[1]:g} m, |eth| <= {math.degrees(delays.error_box[2]):g} deg, '
              f'v in [{delays.speed_min:g}, {delays.speed_max:g}] m/s, |w| <= '
              f'{math.degrees(delays.yaw_rate_max):g} deg/s.', '']
    if baseline:
        lines += [baseline.rstrip(), '']
    lines += ['## Artefacts', '']
    lines += [f'- [{label}]({target})' for label, target in links.items()]
    lines += [f'- bag: [{bag}]({bag})' for bag in bags]
    figures = [(label, target) for label, target in links.items() if target.endswith('.png')]
    if figures:
        lines += ['', '## Figures', '']
        for label, target in figures:
            lines += [f'### {label}', '', f'![{label}]({target})', '']
    if notes:
        lines += ['', '## Notes', '']
        lines += [f'- {note}' for note in notes]
    return '\n'.join(lines).rstrip() + '\n'


def _cell(text: str) -> str:
    """Escape the pipes of a Markdown table cell."""
    return text.replace('|', '\\|')


def _degrees(value: float) -> float:
    return math.degrees(value) if not math.isnan(value) else math.nan


#: Labels of the schedule methods in the report.
METHOD_LABELS = {
    'granted': 'coordinator (granted)',
    'hull': 'hull windows (eq. 36)',
    'zones': 'conflict-zone reservation',
    'none': 'no coordination',
}


def baseline_markdown(comparisons: Sequence['RunComparison'],
                      coordinated: Mapping[int, Mapping[str, tuple[float, float]]],
                      windows_mode: str = 'exact') -> str:
    """
    Format the baselines' section of report.md: what no coordination would have given.

    ``coordinated[run][pair]`` is the run's recorded closest approach (m, s)
    (:func:`~skidsync_ros.core.report.metrics.pair_closest_approaches`). Two tables: every
    pair's closest approach with and without coordination against its safety distance,
    and the schedules of every method side by side (waits, makespan, throughput).
    """
    closer = [(c.run, p) for c in comparisons for p in c.no_coordination.closer_pairs]
    runs_closer = sorted({run for run, _ in closer})
    lines = ['## Without coordination (baseline)', '',
             'For the same requests, every robot departing at its request: the pure closed '
             'loop (the nodes\' code in lockstep) with the run\'s simulation seed and slip and '
             'delay modes, and the exact closest approach of the nominal references alone. '
             'Replay: the same pure closed loop with the coordinator\'s starts (equal to the '
             'recorded minimum when the closed loop is the run\'s). '
             f'{len(runs_closer)} of {len(comparisons)} runs would have had a pair closer '
             'than its safety distance'
             + (': ' + '; '.join(f'run {run} {p.label} {p.distance:.4f} m at t = '
                                 f'{p.time:.1f} s' for run, p in closer) if closer else '')
             + '.', '',
             '| run | pair | coordinated min [m] | replay min [m] | no coordination min [m] '
             '| at t [s] | nominal references min [m] | safety distance [m] '
             '| without coordination |',
             '|---:|---|---:|---:|---:|---:|---:|---:|---|']
    for comparison in comparisons:
        free = comparison.no_coordination
        recorded = coordinated.get(comparison.run, {})
        replayed = {p.label: p.distance for p in comparison.replay}
        for pair, nominal in zip(free.closed_loop, free.nominal):
            mine = recorded.get(pair.label, (math.nan, math.nan))[0]
            verdict = 'CLOSER than safety' if pair.closer_than_safety else 'apart'
            lines.append(f'| {comparison.run} | {pair.label} | {format_number(mine, 4)} | '
                         f'{format_number(replayed.get(pair.label, math.nan), 4)} | '
                         f'{format_number(pair.distance, 4)} | {format_number(pair.time, 1)} '
                         f'| {format_number(nominal.distance, 4)} | '
                         f'{pair.safety_distance:.4f} | {verdict} |')
    lines += ['', '### Schedules side by side (same requests)', '',
              f'The coordinator granted with the {windows_mode} windows; the hull is the '
              'exact scheduler with the hull windows of eq. 36; conflict-zone reservation '
              'grants first come first served the earliest start at which the robot holds '
              'the lock of every zone of its route while it is in it (docs/baselines.md). '
              'Makespan: last planned arrival minus first request; throughput: tasks (one '
              'per robot) per hour of makespan, the mean over the runs.', '',
              '| method | runs scheduled | total wait [s] | max wait [s] | mean makespan [s] '
              '| mean throughput [tasks/h] |', '|---|---:|---:|---:|---:|---:|']
    methods = list(dict.fromkeys(name for c in comparisons for name in c.schedules))
    for method in methods:
        schedules = [c.schedules[method] for c in comparisons if method in c.schedules]
        done = [s for s in schedules if s.starts]
        label = METHOD_LABELS.get(method, method)
        if not done:
            lines.append(f'| {label} | 0 of {len(schedules)} | n/a | n/a | n/a | n/a |')
            continue
        lines.append(
            f'| {label} | {len(done)} of {len(schedules)} | '
            f'{format_number(sum(s.total_wait for s in done), 2)} | '
            f'{format_number(max(s.max_wait for s in done), 2)} | '
            f'{format_number(float(np.mean([s.makespan for s in done])), 2)} | '
            f'{format_number(float(np.mean([s.throughput_per_hour for s in done])), 1)} |')
    refused = [f'run {c.run} {METHOD_LABELS.get(name, name)}: {s.note}'
               for c in comparisons for name, s in c.schedules.items() if not s.starts]
    if refused:
        lines += [''] + [f'- {text}' for text in refused]
    lines.append('')
    lines.append('Per run and robot: [baselines.csv](baselines.csv); every pair\'s closest '
                 'approach with its positions: summary.json (`baselines`).')
    return '\n'.join(lines) + '\n'


BASELINE_COLUMNS = ('run', 'method', 'robot', 'request_time', 'start_time', 'wait',
                    'finish_time', 'makespan', 'throughput_per_hour', 'note')


def baselines_csv(comparisons: Sequence['RunComparison']) -> str:
    """Format every method's schedule of every run as CSV (:data:`BASELINE_COLUMNS`)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator='\n')
    writer.writerow(BASELINE_COLUMNS)
    for comparison in comparisons:
        for method, schedule in comparison.schedules.items():
            for robot, request in schedule.requests.items():
                if schedule.starts:
                    writer.writerow([comparison.run, method, robot, repr(request),
                                     repr(schedule.starts[robot]), repr(schedule.waits[robot]),
                                     repr(schedule.finishes[robot]), repr(schedule.makespan),
                                     repr(schedule.throughput_per_hour), ''])
                else:
                    writer.writerow([comparison.run, method, robot, repr(request), '', '', '',
                                     '', '', schedule.note])
    return buffer.getvalue()
