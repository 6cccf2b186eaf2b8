"""
The experiment's metrics and claims (paper Sect. IV, against the Table I limits).

Pure and light: numpy only, no matplotlib, no rclpy. Everything here works on recorded
arrays (:class:`skidsync_ros.core.io.bagio.Recording`) and on the delays file
(:class:`skidsync_ros.core.io.delays.DelaysData`); :mod:`skidsync_ros.core.report.tables`
formats the results and :mod:`skidsync_ros.core.report.figures` draws them.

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

Entry ``[i][j]`` of the delay matrices and the windows bound ``start_j - start_i`` (eq.
36's convention; paper-notes 4); :func:`forbidden_starts` shifts them by the grants.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
import math
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from skidsync_ros.core.io.bagio import plain_json, Recording
from skidsync_ros.core.io.delays import DelaysData
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.online.monitoring import pair_labels

__all__ = ('CLAIM_KEYS', 'GrantRecord', 'RunMetrics', 'Claim', 'pose_distances',
           'closest_approach', 'pair_closest_approaches', 'monitor_discrepancy',
           'compute_metrics', 'run_claims',
           'evaluate_claims', 'all_passed', 'format_number', 'forbidden_starts',
           'metrics_json', 'claims_json')

CLAIM_KEYS = ('distance', 'errors', 'inputs', 'tube', 'arrival')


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
    the order of :func:`skidsync_ros.core.online.monitoring.pair_labels`.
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


def pair_closest_approaches(recording: Recording) -> dict[str, tuple[float, float]]:
    """
    Return each pair's smallest distance of a run and its sim time: label -> (m, s).

    From the true poses at the common stamps (:func:`pose_distances`); a pair without a
    common stamp gets (inf, nan).
    """
    times, labels, distances = pose_distances(recording)
    if distances.shape[0] == 0:
        return {label: (math.inf, math.nan) for label in labels}
    rows = np.argmin(distances, axis=0)
    return {label: (float(distances[row, column]), float(times[row]) * 1e-9)
            for column, (label, row) in enumerate(zip(labels, rows))}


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
              f'min {format_number(distance, 4)} m (run {worst.run}, '
              f'{worst.min_distance_pair or "-"}, t = '
              f'{format_number(worst.min_distance_time, 1)} s); monitor min '
              f'{format_number(monitor, 4)} m',
              f'>= 2 gamma = {delays.safety_distance:.4f} m', not failing('distance'),
              failing('distance')),
        Claim('errors', 'Tracking errors within Table I (Fig. 4)',
              f'max |ex| {format_number(_nanmax([m.max_abs_ex for m in runs]), 4)} m, |ey| '
              f'{format_number(_nanmax([m.max_abs_ey for m in runs]), 4)} m, |eth| '
              f'{format_number(math.degrees(_nanmax([m.max_abs_eth for m in runs])), 2)} deg',
              f'{ex:g} m, {ey:g} m, {math.degrees(eth):g} deg', not failing('errors'),
              failing('errors')),
        Claim('inputs', 'Commanded inputs within Table I (Fig. 5)',
              f'v in [{format_number(_nanmin([m.min_v for m in runs]), 4)}, '
              f'{format_number(_nanmax([m.max_v for m in runs]), 4)}] m/s, max |w| '
              f'{format_number(math.degrees(_nanmax([m.max_abs_w for m in runs])), 2)} deg/s',
              f'v in [{delays.speed_min:g}, {delays.speed_max:g}] m/s, |w| <= '
              f'{math.degrees(delays.yaw_rate_max):g} deg/s', not failing('inputs'),
              failing('inputs')),
        Claim('tube', 'Normalised tube level xi\' P xi / c(t) <= 1 (eq. 15)',
              f'max {format_number(_nanmax([m.max_tube_level for m in runs]), 4)}', '<= 1',
              not failing('tube'), failing('tube')),
        Claim('arrival', 'Every robot was granted a start and arrived',
              f'{arrived} of {len(runs)} runs complete', 'all runs',
              not failing('arrival'), failing('arrival')),
    ]


def all_passed(claims: Sequence[Claim]) -> bool:
    """Return True when every claim holds in every run."""
    return bool(claims) and all(claim.passed for claim in claims)


def format_number(value: Optional[float], digits: int) -> str:
    """Format a number with ``digits`` decimals; ``n/a`` for None or nan, ``inf``/``-inf``."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return 'n/a'
    if math.isinf(value):
        return 'inf' if value > 0 else '-inf'
    return f'{value:.{digits}f}'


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


# ------------------------------------------------------------------------ summary


def metrics_json(metrics: RunMetrics, claims: Mapping[str, bool]) -> dict[str, Any]:
    """Return a run's entry of summary.json (plain types; non-finite floats as None)."""
    entry = asdict(metrics)
    entry['claims'] = dict(claims)
    return plain_json(entry)


def claims_json(claims: Sequence[Claim]) -> list[dict[str, Any]]:
    """Return the claims for summary.json."""
    return [plain_json(asdict(claim)) for claim in claims]
