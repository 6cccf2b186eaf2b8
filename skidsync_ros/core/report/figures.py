"""
The experiment's figures (paper Figs. 3-6 and a schedule chart), drawn with matplotlib.

The only module of the package that imports matplotlib: figures are drawn on matplotlib's
Agg canvas (no display needed) and every file is written atomically. The quantities drawn
come from :mod:`skidsync_ros.core.report.metrics`.
"""

from __future__ import annotations

import io
import math
import os
from typing import Any, Mapping, Optional, Sequence, TYPE_CHECKING

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
import numpy as np

from skidsync_ros.core.io.bagio import Recording, Series
from skidsync_ros.core.io.delays import DelaysData
from skidsync_ros.core.io.fileio import atomic_write_bytes
from skidsync_ros.core.online.monitoring import circle_points, tube_ellipse
from skidsync_ros.core.report.metrics import forbidden_starts, GrantRecord, pose_distances

if TYPE_CHECKING:     # drawing a comparison needs none of the closed loop's modules
    from skidsync_ros.core.report.comparison import RunComparison

__all__ = ('COLOURS', 'BOUND_COLOUR', 'FIGURE_FILES', 'save_figure', 'plot_distances',
           'plot_tracking_errors', 'plot_velocities', 'plot_snapshot', 'plot_schedule',
           'plot_no_coordination')

#: Colours of the robots in every figure (Fig. 6: blue, red, green for robots 1-3).
COLOURS = ('#1f77b4', '#d62728', '#2ca02c', '#ff7f0e', '#9467bd', '#8c564b', '#e377c2',
           '#7f7f7f', '#bcbd22', '#17becf')
BOUND_COLOUR = 'red'
FIGURE_FILES = {
    'distances': 'fig3_distances.png',
    'tracking_errors': 'fig4_tracking_errors.png',
    'velocities': 'fig5_velocities.png',
    'snapshot': 'fig6_snapshot.png',
    'schedule': 'schedule.png',
    'no_coordination': 'baseline_no_coordination.png',
}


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


def plot_no_coordination(comparisons: Sequence['RunComparison'],
                         coordinated: Mapping[int, Mapping[str, tuple[float, float]]],
                         path: str | os.PathLike[str]) -> None:
    """
    Draw the baseline figure: what the coordinator prevented, for the same requests.

    Left: every pair's closest approach in every run, as coordinated (the recorded run,
    circles) and without coordination (the pure closed loop, crosses; red when closer than
    the pair's safety distance), with the safety distance. Right: the pair distances over
    time of the run without coordination that came closest, its minimum marked.
    """
    figure = Figure(figsize=(12, 5))
    left, right = figure.subplots(1, 2)
    labels = list(dict.fromkeys(p.label for c in comparisons
                                for p in c.no_coordination.closed_loop))
    width = 0.8 / max(1, len(labels))
    safeties: set[float] = set()
    for column, label in enumerate(labels):
        offset = (column - 0.5 * (len(labels) - 1)) * width
        for comparison in comparisons:
            x = comparison.run + offset
            pair = next((p for p in comparison.no_coordination.closed_loop if p.label == label),
                        None)
            if pair is None:
                continue
            safeties.add(pair.safety_distance)
            mine = coordinated.get(comparison.run, {}).get(label, (math.nan, math.nan))[0]
            first = comparison is comparisons[0]
            left.plot(x, mine, 'o', color=_colour(column), ms=6,
                      label=f'{label} coordinated' if first else None)
            left.plot(x, pair.distance, 'x', ms=8, mew=2,
                      color=BOUND_COLOUR if pair.closer_than_safety else _colour(column),
                      label=f'{label} no coordination' if first else None)
            left.plot([x, x], [mine, pair.distance], ':', color=_colour(column), lw=0.8)
    for safety in sorted(safeties):
        left.axhline(safety, color=BOUND_COLOUR, lw=1.5, label=f'safety {safety:.3f} m')
    left.set_xticks(sorted({c.run for c in comparisons}))
    left.set_xlabel('run')
    left.set_ylabel('closest approach of the pair [m]')
    left.set_title('Closest approach per pair: coordinated (o) vs no coordination (x)',
                   fontsize=9)
    left.set_ylim(bottom=0.0)
    left.grid(True, alpha=0.3)
    left.legend(loc='best', fontsize=7)
    closest = [(c, c.no_coordination.closest) for c in comparisons
               if c.no_coordination.closest is not None]
    if closest:
        comparison, pair = min(closest, key=lambda item: item[1].distance)
        free = comparison.no_coordination
        for column, label in enumerate(free.labels):
            right.plot(free.times, free.distances[:, column], color=_colour(column), lw=1.0,
                       label=label)
        right.axhline(pair.safety_distance, color=BOUND_COLOUR, lw=1.5,
                      label=f'safety {pair.safety_distance:.3f} m')
        right.plot(pair.time, pair.distance, 'kx', ms=9, mew=2,
                   label=f'{pair.label}: {pair.distance:.3f} m at {pair.time:.1f} s')
        right.set_title(f'Run {comparison.run} without coordination: pair distances',
                        fontsize=9)
        right.set_ylim(bottom=0.0)
        right.legend(loc='upper right', fontsize=7)
    right.set_xlabel('sim time [s]')
    right.set_ylabel('distance between centres [m]')
    right.grid(True, alpha=0.3)
    figure.tight_layout()
    save_figure(figure, path)
