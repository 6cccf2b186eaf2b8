"""
The experiment's report: metrics, claims, tables and figures (paper Sect. IV, Figs. 3-6).

Pure: everything here works on recorded arrays (:class:`skidsync_ros.core.bagio.Recording`)
and on the delays file (:class:`skidsync_ros.core.delays.DelaysData`); it never imports
rclpy. Figures are drawn with matplotlib's Agg canvas and every file is written atomically.

What is checked (the claims of Sect. IV, against the Table I limits of the delays file):

1. **distance** (Fig. 3): the distance between the centres of every pair of robots, from
   their true poses at every control instant, and the monitor's ``/min_distance``, stay
   ``>= 2 gamma`` (eq. 33).
2. **errors** (Fig. 4): ``|ex| <= ebar_x``, ``|ey| <= ebar_y``, ``|eth| <= ebar_th`` for the
   tracking errors of eqs. 6-7.
3. **inputs** (Fig. 5): the commanded ``v`` lies in ``[v_min, v_max]`` and ``|w| <= w_max``.
4. **tube** (eq. 15): the normalised tube level ``xi' P xi / c(t)`` stays ``<= 1``.
5. **arrival**: every robot received a grant and reported ``arrived``; without it the
   other claims would hold vacuously.

A claim with no data to check (no samples) fails. Comparisons are strict, without
tolerances: the measured value is reported with the bound.

The Table II analogue lists, per run and robot, the request time (the coordinator's
clock), the activation time (the granted start, eqs. 37-41) and the delay; the matrices
``delta_lower``/``delta_upper`` of eq. 36 (the eq. 42 analogue) and the exact windows are
listed with it. Entry ``[i][j]`` bounds ``start_j - start_i`` (eq. 36's convention;
paper-notes 4).
"""

from __future__ import annotations

import csv
from dataclasses import asdict, dataclass, field
import io
import math
import os
from typing import Any, Mapping, Optional, Sequence

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
import numpy as np

from skidsync_ros.core.bagio import Recording, Series
from skidsync_ros.core.delays import DelaysData
from skidsync_ros.core.errors import InputError
from skidsync_ros.core.fileio import atomic_write_bytes
from skidsync_ros.core.monitoring import circle_points, pair_labels, tube_ellipse

#: Colours of the robots in every figure (Fig. 6: blue, red, green for robots 1-3).
COLOURS = ('#1f77b4', '#d62728', '#2ca02c', '#ff7f0e', '#9467bd', '#8c564b', '#e377c2',
           '#7f7f7f', '#bcbd22', '#17becf')
BOUND_COLOUR = 'red'
CLAIM_KEYS = ('distance', 'errors', 'inputs', 'tube', 'arrival')
FIGURE_FILES = {
    'distances': 'fig3_distances.png',
    'tracking_errors': 'fig4_tracking_errors.png',
    'velocities': 'fig5_velocities.png',
    'snapshot': 'fig6_snapshot.png',
    'schedule': 'schedule.png',
}


# ------------------------------------------------------------------------ data


@dataclass
class GrantRecord:
    """
    One robot's request and grant in one run (a row of the Table II analogue).

    Attributes
    ----------
    robot
        the robot.
    drawn_request_time
        the random request time drawn for the run, s.
    request_time
        the coordinator's clock when it handled the request, s.
    start_time
        the granted departure (activation) time, s.
    delay
        ``start_time - request_time`` (Delta_t of eq. 37), s.
    binding
        the robot whose window forced the wait, or ``'none'``.
    edge
        ``'upper'`` or ``'none'``.
    sequence
        grant number in the run.
    mode
        ``'exact'`` or ``'hull'``.
    arrival_time
        sim time at which the tracker reported ``arrived``, or None.
    departure_time
        sim time of the tracker's first ``tracking`` step (the first
        control instant after the grant at or after the start), or None.

    """

    robot: str
    drawn_request_time: float
    request_time: float
    start_time: float
    delay: float
    binding: str = 'none'
    edge: str = 'none'
    sequence: int = 0
    mode: str = 'exact'
    arrival_time: Optional[float] = None
    departure_time: Optional[float] = None


@dataclass
class RunMetrics:
    """The summary numbers of one run, from its recording."""

    run: int
    samples: int
    min_distance: float
    min_distance_pair: str
    min_distance_time: float
    monitor_min_distance: float
    monitor_samples: int
    monitor_max_discrepancy: float
    max_tube_level: float
    max_tube_level_robot: str
    max_abs_ex: float
    max_abs_ey: float
    max_abs_eth: float
    min_v: float
    max_v: float
    max_abs_w: float
    max_applied_v: float
    max_applied_abs_w: float
    makespan: float
    all_arrived: bool
    per_robot: dict[str, dict[str, Any]] = field(default_factory=dict)


@dataclass
class Claim:
    """One claim of Sect. IV, evaluated over every run."""

    key: str
    statement: str
    measured: str
    bound: str
    passed: bool
    failing_runs: list[int]


# ------------------------------------------------------------------------ metrics


def _max_abs(values: np.ndarray) -> float:
    return float(np.max(np.abs(values))) if values.size else math.nan


def _max(values: np.ndarray) -> float:
    return float(np.max(values)) if values.size else math.nan


def _min(values: np.ndarray) -> float:
    return float(np.min(values)) if values.size else math.nan


def pose_distances(recording: Recording) -> tuple[np.ndarray, list[str], np.ndarray]:
    """
    Pair distances from the true poses at the stamps every robot has a pose for.

    Returns ``(t_ns, labels, distances)`` with ``distances`` of shape (k, pairs), pairs in
    the order of :func:`skidsync_ros.core.monitoring.pair_labels`.
    """
    robots = list(recording.robots)
    labels = pair_labels(robots)
    if not robots:
        return np.zeros(0, dtype=np.int64), labels, np.zeros((0, 0))
    common = recording.pose[robots[0]].t
    for robot in robots[1:]:
        common = np.intersect1d(common, recording.pose[robot].t)
    common = np.unique(common)
    points = []
    for robot in robots:
        series = recording.pose[robot]
        order = np.argsort(series.t, kind='stable')
        index = order[np.searchsorted(series.t[order], common)]
        points.append(series.values[index, :2])
    columns = [np.linalg.norm(points[i] - points[j], axis=1)
               for i in range(len(robots)) for j in range(i + 1, len(robots))]
    distances = (np.column_stack(columns) if columns
                 else np.zeros((common.shape[0], 0)))
    return common.astype(np.int64), labels, distances


def closest_approach(recording: Recording) -> tuple[float, str, int]:
    """
    Return (distance, pair label, t_ns) of the smallest pair distance of a run.

    (inf, '', -1) when the fleet has fewer than two robots or no common pose stamp.
    """
    times, labels, distances = pose_distances(recording)
    if distances.size == 0:
        return math.inf, '', -1
    row, column = np.unravel_index(int(np.argmin(distances)), distances.shape)
    return float(distances[row, column]), labels[column], int(times[row])


def monitor_discrepancy(recording: Recording) -> float:
    """Largest |monitor distance - pose distance| at the stamps both have (nan if none)."""
    times, labels, distances = pose_distances(recording)
    monitor = recording.distances
    if len(monitor) == 0 or distances.size == 0 or recording.pair_labels != labels:
        return math.nan
    common, mine, theirs = np.intersect1d(times, monitor.t, return_indices=True)
    if common.size == 0:
        return math.nan
    return float(np.max(np.abs(distances[mine] - monitor.values[theirs])))


def compute_metrics(run: int, recording: Recording, delays: DelaysData,
                    grants: Sequence[GrantRecord]) -> RunMetrics:
    """Summary numbers of one run (the quantities of Figs. 3-5 and eq. 15)."""
    distance, pair, t_ns = closest_approach(recording)
    by_robot = {grant.robot: grant for grant in grants}
    per_robot: dict[str, dict[str, Any]] = {}
    for robot in recording.robots:
        error = recording.tracking_error[robot].values
        level = recording.tube_level[robot].values
        cmd = recording.cmd_vel[robot].values
        odom = recording.odom[robot].values
        grant = by_robot.get(robot)
        per_robot[robot] = {
            'max_abs_ex': _max_abs(error[:, 0]), 'max_abs_ey': _max_abs(error[:, 1]),
            'max_abs_eth': _max_abs(error[:, 2]), 'max_tube_level': _max(level[:, 0]),
            'min_v': _min(cmd[:, 0]), 'max_v': _max(cmd[:, 0]),
            'max_abs_w': _max_abs(cmd[:, 1]), 'max_applied_v': _max(odom[:, 3]),
            'max_applied_abs_w': _max_abs(odom[:, 4]),
            'finish_time': (grant.start_time + delays.trajectories[robot].duration
                            if grant is not None else math.nan),
            'arrival_time': (grant.arrival_time if grant is not None
                             and grant.arrival_time is not None else math.nan),
            'arrived': bool(grant is not None and grant.arrival_time is not None),
        }

    def worst(key: str, pick: Any = max) -> float:
        values = [v[key] for v in per_robot.values() if not math.isnan(v[key])]
        if len(values) != len(per_robot) or not values:
            return math.nan
        return float(pick(values))

    levels = {robot: v['max_tube_level'] for robot, v in per_robot.items()}
    level_robot = max(levels, key=lambda r: -math.inf if math.isnan(levels[r]) else levels[r],
                      default='')
    arrivals = [v['arrival_time'] for v in per_robot.values()]
    requests = [grant.request_time for grant in grants]
    makespan = (max(arrivals) - min(requests)
                if requests and not any(math.isnan(a) for a in arrivals) else math.nan)
    return RunMetrics(
        run=run, samples=int(recording.clock.shape[0]), min_distance=distance,
        min_distance_pair=pair, min_distance_time=t_ns * 1e-9 if t_ns >= 0 else math.nan,
        monitor_min_distance=(_min(recording.min_distance.values[:, 0])
                              if len(recording.min_distance) else math.nan),
        monitor_samples=len(recording.min_distance),
        monitor_max_discrepancy=monitor_discrepancy(recording),
        max_tube_level=worst('max_tube_level'), max_tube_level_robot=level_robot,
        max_abs_ex=worst('max_abs_ex'), max_abs_ey=worst('max_abs_ey'),
        max_abs_eth=worst('max_abs_eth'), min_v=worst('min_v', min), max_v=worst('max_v'),
        max_abs_w=worst('max_abs_w'), max_applied_v=worst('max_applied_v'),
        max_applied_abs_w=worst('max_applied_abs_w'), makespan=makespan,
        all_arrived=bool(per_robot) and all(v['arrived'] for v in per_robot.values()),
        per_robot=per_robot)


# ------------------------------------------------------------------------ claims


def _ok(value: float, bound: float, relation: str) -> bool:
    """``value <= bound`` or ``value >= bound``; nan (no data) never passes."""
    if math.isnan(value):
        return False
    return value <= bound if relation == '<=' else value >= bound


def run_claims(metrics: RunMetrics, delays: DelaysData) -> dict[str, bool]:
    """Which claims hold in one run (see the module docstring)."""
    ex, ey, eth = delays.error_box
    monitor = metrics.monitor_min_distance
    return {
        'distance': (_ok(metrics.min_distance, delays.safety_distance, '>=')
                     and (metrics.monitor_samples == 0
                          or _ok(monitor, delays.safety_distance, '>='))),
        'errors': (_ok(metrics.max_abs_ex, ex, '<=') and _ok(metrics.max_abs_ey, ey, '<=')
                   and _ok(metrics.max_abs_eth, eth, '<=')),
        'inputs': (_ok(metrics.min_v, delays.speed_min, '>=')
                   and _ok(metrics.max_v, delays.speed_max, '<=')
                   and _ok(metrics.max_abs_w, delays.yaw_rate_max, '<=')),
        'tube': _ok(metrics.max_tube_level, 1.0, '<='),
        'arrival': metrics.all_arrived,
    }


def _nanmin(values: Sequence[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return min(finite) if len(finite) == len(values) and finite else math.nan


def _nanmax(values: Sequence[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return max(finite) if len(finite) == len(values) and finite else math.nan


def evaluate_claims(runs: Sequence[RunMetrics], delays: DelaysData) -> list[Claim]:
    """
    Evaluate every claim over all runs; the measured value is the worst run's.

    Raises
    ------
    InputError
        no runs.

    """
    if not runs:
        raise InputError('expected at least one run to evaluate the claims')
    per_run = {m.run: run_claims(m, delays) for m in runs}

    def failing(key: str) -> list[int]:
        return [run for run, claims in per_run.items() if not claims[key]]

    ex, ey, eth = delays.error_box
    distance = _nanmin([m.min_distance for m in runs])
    monitor = _nanmin([m.monitor_min_distance for m in runs if m.monitor_samples])
    worst = min(runs, key=lambda m: math.inf if math.isnan(m.min_distance) else m.min_distance)
    arrived = sum(1 for m in runs if m.all_arrived)
    return [
        Claim('distance', 'Distances between robot centres always >= 2 gamma (Fig. 3)',
              f'min {_fmt(distance, 4)} m (run {worst.run}, {worst.min_distance_pair or "-"}, '
              f't = {_fmt(worst.min_distance_time, 1)} s); monitor min {_fmt(monitor, 4)} m',
              f'>= 2 gamma = {delays.safety_distance:.4f} m', not failing('distance'),
              failing('distance')),
        Claim('errors', 'Tracking errors within Table I (Fig. 4)',
              f'max |ex| {_fmt(_nanmax([m.max_abs_ex for m in runs]), 4)} m, |ey| '
              f'{_fmt(_nanmax([m.max_abs_ey for m in runs]), 4)} m, |eth| '
              f'{_fmt(math.degrees(_nanmax([m.max_abs_eth for m in runs])), 2)} deg',
              f'{ex:g} m, {ey:g} m, {math.degrees(eth):g} deg', not failing('errors'),
              failing('errors')),
        Claim('inputs', 'Commanded inputs within Table I (Fig. 5)',
              f'v in [{_fmt(_nanmin([m.min_v for m in runs]), 4)}, '
              f'{_fmt(_nanmax([m.max_v for m in runs]), 4)}] m/s, max |w| '
              f'{_fmt(math.degrees(_nanmax([m.max_abs_w for m in runs])), 2)} deg/s',
              f'v in [{delays.speed_min:g}, {delays.speed_max:g}] m/s, |w| <= '
              f'{math.degrees(delays.yaw_rate_max):g} deg/s', not failing('inputs'),
              failing('inputs')),
        Claim('tube', 'Normalised tube level xi\' P xi / c(t) <= 1 (eq. 15)',
              f'max {_fmt(_nanmax([m.max_tube_level for m in runs]), 4)}', '<= 1',
              not failing('tube'), failing('tube')),
        Claim('arrival', 'Every robot was granted a start and arrived',
              f'{arrived} of {len(runs)} runs complete', 'all runs',
              not failing('arrival'), failing('arrival')),
    ]


def all_passed(claims: Sequence[Claim]) -> bool:
    """Return True when every claim holds in every run."""
    return bool(claims) and all(claim.passed for claim in claims)


def _fmt(value: Optional[float], digits: int) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return 'n/a'
    if math.isinf(value):
        return 'inf' if value > 0 else '-inf'
    return f'{value:.{digits}f}'


# ------------------------------------------------------------------------ tables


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
        lines.append(f'| {robot} | ' + ' | '.join(_fmt(float(v), 2) for v in matrix[i]) + ' |')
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
        text = ', '.join(f'({_fmt(lo, 2)}, {_fmt(hi, 2)})' for lo, hi in intervals)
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


# ------------------------------------------------------------------------ summary


def metrics_json(metrics: RunMetrics, claims: Mapping[str, bool]) -> dict[str, Any]:
    """Return a run's entry of summary.json (plain types; non-finite floats as None)."""
    entry = asdict(metrics)
    entry['claims'] = dict(claims)
    return plain(entry)


def plain(value: Any) -> Any:
    """JSON-safe copy: numpy values as Python values, non-finite floats as None."""
    if isinstance(value, np.ndarray):
        return plain(value.tolist())
    if isinstance(value, np.generic):
        return plain(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(key): plain(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(item) for item in value]
    return value


def claims_json(claims: Sequence[Claim]) -> list[dict[str, Any]]:
    """Return the claims for summary.json."""
    return [plain(asdict(claim)) for claim in claims]


def report_markdown(title: str, setup: Sequence[tuple[str, str]], claims: Sequence[Claim],
                    runs: Sequence[RunMetrics], delays: DelaysData,
                    links: Mapping[str, str], bags: Sequence[str],
                    notes: Sequence[str] = ()) -> str:
    """Format report.md: set-up, each claim with its measured value and verdict, links."""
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
            f'| {m.run} | {_fmt(m.min_distance, 4)} | {m.min_distance_pair or "-"} | '
            f'{_fmt(m.min_distance_time, 1)} | {_fmt(m.monitor_min_distance, 4)} | '
            f'{_fmt(m.max_tube_level, 4)} | {_fmt(m.max_abs_ex, 4)} | {_fmt(m.max_abs_ey, 4)} '
            f'| {_fmt(_degrees(m.max_abs_eth), 2)} | [{_fmt(m.min_v, 3)}, {_fmt(m.max_v, 3)}] '
            f'| {_fmt(_degrees(m.max_abs_w), 2)} | {_fmt(m.makespan, 2)} | '
            f'{"yes" if m.all_arrived else "NO"} |')
    lines += ['', f'Safety distance 2 gamma = {delays.safety_distance:.4f} m (gamma = '
              f'{delays.gamma:.4f} m). Table I: |ex| <= {delays.error_box[0]:g} m, |ey| <= '
              f'{delays.error_box[1]:g} m, |eth| <= {math.degrees(delays.error_box[2]):g} deg, '
              f'v in [{delays.speed_min:g}, {delays.speed_max:g}] m/s, |w| <= '
              f'{math.degrees(delays.yaw_rate_max):g} deg/s.', '', '## Artefacts', '']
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


# ------------------------------------------------------------------------ figures


def save_figure(figure: Figure, path: str | os.PathLike[str], dpi: int = 110) -> None:
    """Render a figure with the Agg canvas and write it atomically as PNG."""
    FigureCanvasAgg(figure)
    buffer = io.BytesIO()
    figure.savefig(buffer, format='png', dpi=dpi)
    atomic_write_bytes(path, buffer.getvalue())


def _colour(index: int) -> str:
    return COLOURS[index % len(COLOURS)]


def plot_distances(runs: Sequence[tuple[int, Recording]], safety_distance: float,
                   path: str | os.PathLike[str]) -> None:
    """Fig. 3 analogue: every pair's distance over time in every run, and the 2 gamma line."""
    figure = Figure(figsize=(10, 5))
    axes = figure.add_subplot(1, 1, 1)
    labelled: set[str] = set()
    for _, recording in runs:
        times, labels, distances = pose_distances(recording)
        for column, label in enumerate(labels):
            axes.plot(times * 1e-9, distances[:, column], color=_colour(column), lw=0.8,
                      alpha=0.7, label=None if label in labelled else label)
            labelled.add(label)
    axes.axhline(safety_distance, color=BOUND_COLOUR, lw=1.5,
                 label=f'2 gamma = {safety_distance:.3f} m')
    axes.set_xlabel('sim time [s]')
    axes.set_ylabel('distance between centres [m]')
    axes.set_title(f'Distances between the robots ({len(runs)} runs)')
    axes.set_ylim(bottom=0.0)
    axes.grid(True, alpha=0.3)
    axes.legend(loc='upper right', fontsize=8)
    figure.tight_layout()
    save_figure(figure, path)


def _robot_grid(robots: Sequence[str], rows: int, height: float) -> tuple[Figure, Any]:
    figure = Figure(figsize=(4.2 * max(1, len(robots)), height * rows))
    axes = figure.subplots(rows, max(1, len(robots)), squeeze=False, sharex='col')
    return figure, axes


def plot_tracking_errors(runs: Sequence[tuple[int, Recording]], delays: DelaysData,
                         path: str | os.PathLike[str]) -> None:
    """Fig. 4 analogue: ex, ey, eth per robot over all runs, with the Table I bounds."""
    robots = list(delays.robots)
    figure, axes = _robot_grid(robots, 3, 2.3)
    bounds = (delays.error_box[0], delays.error_box[1], math.degrees(delays.error_box[2]))
    names = ('e_x [m]', 'e_y [m]', 'e_theta [deg]')
    for column, robot in enumerate(robots):
        for _, recording in runs:
            series = recording.tracking_error.get(robot, Series.empty(3))
            values = series.values.copy()
            values[:, 2] = np.degrees(values[:, 2])
            for row in range(3):
                axes[row][column].plot(series.seconds, values[:, row], lw=0.7, alpha=0.7,
                                       color=_colour(column))
        for row in range(3):
            ax = axes[row][column]
            ax.axhline(bounds[row], color=BOUND_COLOUR, lw=1.2)
            ax.axhline(-bounds[row], color=BOUND_COLOUR, lw=1.2)
            ax.set_ylim(-1.15 * bounds[row], 1.15 * bounds[row])
            ax.grid(True, alpha=0.3)
            if column == 0:
                ax.set_ylabel(names[row])
        axes[0][column].set_title(robot)
        axes[2][column].set_xlabel('sim time [s]')
    figure.suptitle('Tracking errors (segment frame, eqs. 6-7); red: Table I bounds')
    figure.tight_layout()
    save_figure(figure, path)


def plot_velocities(runs: Sequence[tuple[int, Recording]], delays: DelaysData,
                    path: str | os.PathLike[str]) -> None:
    """Fig. 5 analogue: commanded v and w per robot over all runs, with the Table I bounds."""
    robots = list(delays.robots)
    figure, axes = _robot_grid(robots, 2, 2.6)
    w_max = math.degrees(delays.yaw_rate_max)
    for column, robot in enumerate(robots):
        for _, recording in runs:
            series = recording.cmd_vel.get(robot, Series.empty(2))
            axes[0][column].plot(series.seconds, series.values[:, 0], lw=0.7, alpha=0.7,
                                 color=_colour(column))
            axes[1][column].plot(series.seconds, np.degrees(series.values[:, 1]), lw=0.7,
                                 alpha=0.7, color=_colour(column))
        top, bottom = axes[0][column], axes[1][column]
        top.axhline(delays.speed_min, color=BOUND_COLOUR, lw=1.2)
        top.axhline(delays.speed_max, color=BOUND_COLOUR, lw=1.2)
        span = delays.speed_max - delays.speed_min
        top.set_ylim(delays.speed_min - 0.1 * span, delays.speed_max + 0.1 * span)
        bottom.axhline(w_max, color=BOUND_COLOUR, lw=1.2)
        bottom.axhline(-w_max, color=BOUND_COLOUR, lw=1.2)
        bottom.set_ylim(-1.15 * w_max, 1.15 * w_max)
        top.set_title(robot)
        bottom.set_xlabel('sim time [s]')
        for ax in (top, bottom):
            ax.grid(True, alpha=0.3)
        if column == 0:
            top.set_ylabel('v [m/s]')
            bottom.set_ylabel('w [deg/s]')
    figure.suptitle('Commanded forward and rotational velocities; red: Table I bounds')
    figure.tight_layout()
    save_figure(figure, path)


def _pose_at(series: Series, t_ns: int) -> Optional[np.ndarray]:
    """Return the last pose at or before t_ns (the first one before it)."""
    if len(series) == 0:
        return None
    index = int(np.searchsorted(series.t, t_ns, side='right')) - 1
    return series.values[max(index, 0)]


def plot_snapshot(run: int, recording: Recording, delays: DelaysData,
                  grants: Sequence[GrantRecord], t_ns: int, pair: str,
                  path: str | os.PathLike[str]) -> None:
    """
    Fig. 6 analogue: the fleet at ``t_ns`` (the closest approach of ``pair``).

    Planned paths dashed, driven paths solid up to t, start squares and goal triangles,
    each robot's tube ellipse ``world_shape(c(tau) Q_xy, theta)`` around its reference at
    ``tau = t - departure`` (eq. 15 with the level of the contracting tube; the tracker
    follows its reference from its actual departure, the granted start if unknown), the
    footprint circles of radius gamma (dashed black) and the closest-approach segment.
    """
    figure = Figure(figsize=(9, 7))
    axes = figure.add_subplot(1, 1, 1)
    starts = {grant.robot: (grant.start_time if grant.departure_time is None
                            else grant.departure_time) for grant in grants}
    positions: dict[str, np.ndarray] = {}
    t = t_ns * 1e-9
    for index, robot in enumerate(delays.robots):
        colour = _colour(index)
        trajectory = delays.trajectories[robot]
        points = trajectory.waypoints
        axes.plot(points[:, 0], points[:, 1], '--', color=colour, lw=1.0,
                  label=f'{robot} planned')
        axes.plot(points[0, 0], points[0, 1], 's', color=colour, ms=8)
        axes.plot(points[-1, 0], points[-1, 1], '^', color=colour, ms=9)
        series = recording.pose.get(robot, Series.empty(3))
        driven = series.values[series.t <= t_ns]
        if len(driven):
            axes.plot(driven[:, 0], driven[:, 1], '-', color=colour, lw=1.6,
                      label=f'{robot} driven')
        pose = _pose_at(series, t_ns)
        if pose is not None:
            positions[robot] = pose[:2]
            circle = circle_points(pose[:2], delays.gamma)
            axes.plot(circle[:, 0], circle[:, 1], 'k--', lw=0.8)
        if robot in starts:
            tau = t - starts[robot]
            centre, heading, _ = trajectory.reference_at(tau)
            ellipse = tube_ellipse(delays.tube.xy_shape, delays.level_at(robot, tau),
                                   heading, centre)
            axes.fill(ellipse[:, 0], ellipse[:, 1], color=colour, alpha=0.35, lw=0)
            axes.plot(ellipse[:, 0], ellipse[:, 1], color=colour, lw=1.0)
    names = pair.split('-') if pair else []
    if len(names) == 2 and all(name in positions for name in names):
        a, b = positions[names[0]], positions[names[1]]
        distance = float(np.linalg.norm(a - b))
        axes.plot([a[0], b[0]], [a[1], b[1]], 'k-', lw=1.5,
                  label=f'{pair}: {distance:.3f} m (2 gamma = {delays.safety_distance:.3f} m)')
    axes.set_aspect('equal', adjustable='datalim')
    axes.set_xlabel('x [m]')
    axes.set_ylabel('y [m]')
    axes.grid(True, alpha=0.3)
    axes.set_title(f'Run #{run}: snapshot at t = {t:.1f} s (closest approach)')
    axes.legend(loc='best', fontsize=7)
    figure.tight_layout()
    save_figure(figure, path)


def forbidden_starts(delays: DelaysData, grants: Sequence[GrantRecord],
                     robot: str) -> list[tuple[str, float, float]]:
    """
    List the start times forbidden to ``robot`` by the robots granted before it.

    ``(other, lo, hi)``: robot may not start in the open interval ``(lo, hi)`` because of
    ``other``'s grant, ``(s_other + w_lo, s_other + w_hi)`` for each window ``(w_lo, w_hi)``
    of ``start_robot - start_other`` (eq. 36 convention), the hull in ``hull`` mode.
    """
    mine = next((g for g in grants if g.robot == robot), None)
    if mine is None:
        return []
    result = []
    for other in grants:
        if other.robot == robot or other.sequence >= mine.sequence:
            continue
        if mine.mode == 'hull':
            hull = delays.pair_hull(other.robot, robot)
            windows = [hull] if hull is not None else []
        else:
            windows = delays.pair_windows(other.robot, robot)
        result += [(other.robot, other.start_time + lo, other.start_time + hi)
                   for lo, hi in windows]
    return result


def plot_schedule(runs: Sequence[tuple[int, Sequence[GrantRecord]]], delays: DelaysData,
                  path: str | os.PathLike[str]) -> None:
    """
    Schedule chart: per run and robot, request, start and finish (eqs. 37-41).

    Shaded: the start times forbidden by the robots granted earlier (the windows of eq.
    36 shifted by their starts); the window that bound the grant is outlined.
    """
    robots = list(delays.robots)
    count = max(1, len(runs))
    figure = Figure(figsize=(11, 0.55 * len(robots) * count + 1.5))
    axes = figure.subplots(count, 1, squeeze=False, sharex=True)[:, 0]
    finish = [g.start_time + delays.trajectories[g.robot].duration
              for _, grants in runs for g in grants]
    right = max(finish, default=1.0) * 1.03 + 1.0
    for ax, (run, grants) in zip(axes, runs):
        for row, robot in enumerate(robots):
            y = len(robots) - 1 - row
            grant = next((g for g in grants if g.robot == robot), None)
            if grant is None:
                continue
            for other, lo, hi in forbidden_starts(delays, grants, robot):
                lo_c, hi_c = max(lo, 0.0), min(hi, right)
                if hi_c <= lo_c:
                    continue
                bound = grant.binding == other and abs(hi - grant.start_time) < 1e-6
                ax.barh(y, hi_c - lo_c, left=lo_c, height=0.8, color='#f4a6a6', alpha=0.6,
                        edgecolor='darkred' if bound else 'none', lw=1.2 if bound else 0)
            end = grant.start_time + delays.trajectories[robot].duration
            ax.barh(y, end - grant.start_time, left=grant.start_time, height=0.4,
                    color=_colour(row))
            ax.plot([grant.request_time, grant.start_time], [y, y], ':', color='black', lw=1)
            ax.plot(grant.request_time, y, 'kv', ms=6)
            if grant.arrival_time is not None:
                ax.plot(grant.arrival_time, y, 'kx', ms=6)
        ax.set_yticks(range(len(robots)))
        ax.set_yticklabels(list(reversed(robots)), fontsize=7)
        ax.set_ylabel(f'run {run}', fontsize=8)
        ax.set_xlim(0.0, right)
        ax.grid(True, axis='x', alpha=0.3)
    axes[0].set_title('Schedule: request (v), wait (dotted), travel (bar), arrival (x); '
                      'shaded: forbidden starts, outlined: the binding window', fontsize=9)
    axes[-1].set_xlabel('sim time [s]')
    figure.tight_layout()
    save_figure(figure, path)
