"""
Warehouse tasks for route mode: parking stations off a grid of aisles, and random routes.

A fleet in route mode gets a new route for every task (docs/route-mode.md). This module
draws such tasks the way a small warehouse would give them, so that the end-to-end run and
its baselines have routes that the coordinator can certify:

- **Aisles** are the lines ``x = i * spacing`` (``i = 0..columns-1``) and
  ``y = j * spacing`` (``j = 0..rows-1``); robots drive on their centre lines.
- **Stations** (where a robot parks between tasks) sit at the end of a spur of length
  ``spur`` perpendicular to an aisle, at the middle of each aisle segment between two
  crossings, on both sides. A route leaves its station along the spur, turns 90 deg onto
  the aisle at the spur's *junction*, follows a shortest grid path (random among the
  shortest ones) and turns into the goal's spur.

Why these numbers (the defaults, for the paper's robot type): a corner becomes an arc of
radius ``vD / max_turn_rate`` (0.2 m/s at 6 deg/s: 1.91 m), which must fit on both segments
of the corner, so a segment with a turn at both ends needs 3.82 m; a junction in the middle
of a 10 m segment leaves 5 m to each crossing. The tube level after the departure and each
corner transient must also stay under the level cap (``tube.corner_level_max``): with the
shipped tube, routes on a 10 m grid with 2.5 m or 3 m spurs are certified, while 2 m spurs
(level 4.09 > 3: the departure runs into the spur's corner) and an 8 m grid (3.09 > 3: two
corners 4 m apart) are refused; ``test/test_tasks.py`` checks both with
:func:`~skidsync_ros.core.online.routes.certify_route`. The 3 m default keeps a margin.
A parked robot is ``spur`` from the aisle and at least ``spacing / 2`` from any crossing,
so it never blocks a route that passes its junction (a granted robot's goal keeps counting
until its next grant, docs/route-mode.md).

No rclpy here: the experiment driver publishes the poses as ``nav_msgs/Path``.
"""

from __future__ import annotations

from dataclasses import dataclass
import itertools
from typing import Optional, Sequence

import numpy as np

from skidsync_ros.core.common.errors import InputError

#: Smallest aisle spacing and spur accepted, m (below them no 90 deg corner fits at the
#: paper's vD and turn rate; a scenario with a slower type may go lower, but not this tool).
MIN_SPACING_M = 4.0
MIN_SPUR_M = 1.0


@dataclass(frozen=True)
class Station:
    """A parking station: its name, position, the junction of its spur and its segment."""

    name: str
    position: tuple[float, float]
    junction: tuple[float, float]
    #: The two grid crossings (column, row) of the aisle segment the spur meets.
    segment: tuple[tuple[int, int], tuple[int, int]]


@dataclass(frozen=True)
class Warehouse:
    """A grid of aisles with stations off the middle of every segment (module docstring)."""

    columns: int
    rows: int
    spacing: float = 10.0
    spur: float = 3.0

    def __post_init__(self) -> None:
        """Refuse a grid without segments, or spacing and spur too small for corners."""
        if self.columns < 1 or self.rows < 1 or self.columns * self.rows < 2:
            raise InputError(f'warehouse of {self.columns} x {self.rows} aisles: expected at '
                             'least two crossings', key='columns')
        if not self.spacing >= MIN_SPACING_M:
            raise InputError(f'aisle spacing {self.spacing} m: expected at least '
                             f'{MIN_SPACING_M} m', key='spacing')
        if not MIN_SPUR_M <= self.spur < self.spacing / 2.0:
            raise InputError(f'spur {self.spur} m: expected at least {MIN_SPUR_M} m and less '
                             f'than half the spacing ({self.spacing / 2.0} m)', key='spur')

    def crossing(self, node: tuple[int, int]) -> tuple[float, float]:
        """Return the map position of a grid crossing given as (column, row)."""
        return (node[0] * self.spacing, node[1] * self.spacing)

    def segments(self) -> list[tuple[tuple[int, int], tuple[int, int]]]:
        """Return every aisle segment between two neighbouring crossings, in a fixed order."""
        out = []
        for row in range(self.rows):
            out += [((col, row), (col + 1, row)) for col in range(self.columns - 1)]
        for col in range(self.columns):
            out += [((col, row), (col, row + 1)) for row in range(self.rows - 1)]
        return out

    def stations(self) -> list[Station]:
        """Return the stations: two per segment (one each side), named ``s0``, ``s1``..."""
        out: list[Station] = []
        for first, second in self.segments():
            a, b = np.array(self.crossing(first)), np.array(self.crossing(second))
            junction = (a + b) / 2.0
            direction = (b - a) / np.linalg.norm(b - a)
            normal = np.array([-direction[1], direction[0]])
            for side in (1.0, -1.0):
                position = junction + side * self.spur * normal
                out.append(Station(f's{len(out)}', (float(position[0]), float(position[1])),
                                   (float(junction[0]), float(junction[1])), (first, second)))
        return out

    def route(self, start: Station, goal: Station,
              rng: Optional[np.random.Generator] = None) -> np.ndarray:
        """
        Return the poses (turning points) of a route from ``start`` to ``goal``.

        Station, junction, the crossings where the grid path turns, the goal's junction,
        the goal station. The grid path is a shortest one over the segments' end crossings
        (ties broken by ``rng``, the first in a fixed order without it); it never turns
        back on itself. Two stations on one segment (same junction) have no such route.
        """
        if start.junction == goal.junction:
            raise InputError(f'stations {start.name} and {goal.name} share the junction '
                             f'{start.junction}: expected stations on different segments',
                             key='goal')
        candidates = []
        for begin, end in itertools.product(start.segment, goal.segment):
            length = (_distance(start.junction, self.crossing(begin))
                      + self.spacing * _grid_distance(begin, end)
                      + _distance(self.crossing(end), goal.junction))
            candidates.append((round(length, 9), begin, end))
        shortest = min(length for length, _, _ in candidates)
        best = [(begin, end) for length, begin, end in candidates if length == shortest]
        begin, end = best[0] if rng is None else best[int(rng.integers(len(best)))]
        path = _grid_path(begin, end, rng)
        points = [start.position, start.junction]
        points += [self.crossing(node) for node in path]
        points += [goal.junction, goal.position]
        return _turning_points(np.array(points, dtype=float))


def _distance(a: Sequence[float], b: Sequence[float]) -> float:
    """Return the Euclidean distance of two points."""
    return float(np.hypot(a[0] - b[0], a[1] - b[1]))


def _grid_distance(a: tuple[int, int], b: tuple[int, int]) -> int:
    """Return the number of segments of a shortest grid path between two crossings."""
    return abs(a[0] - b[0]) + abs(a[1] - b[1])


def _grid_path(begin: tuple[int, int], end: tuple[int, int],
               rng: Optional[np.random.Generator]) -> list[tuple[int, int]]:
    """
    Return the crossings of a shortest grid path from ``begin`` to ``end``.

    A planner's path turns once or twice: all column moves then all row moves, the other
    way round, or one kind split around the other. With ``rng`` one of these orders is
    drawn uniformly; without it, the column moves come first.
    """
    dx, dy = end[0] - begin[0], end[1] - begin[1]
    columns = [(int(np.sign(dx)), 0)] * abs(dx)
    rows = [(0, int(np.sign(dy)))] * abs(dy)
    orders = [columns + rows]
    if rng is not None and dx and dy:
        orders.append(rows + columns)
        orders += [columns[:k] + rows + columns[k:] for k in range(1, abs(dx))]
        orders += [rows[:k] + columns + rows[k:] for k in range(1, abs(dy))]
    moves = orders[0] if rng is None else orders[int(rng.integers(len(orders)))]
    path = [begin]
    for step in moves:
        last = path[-1]
        path.append((last[0] + step[0], last[1] + step[1]))
    return path


def _turning_points(points: np.ndarray) -> np.ndarray:
    """Drop repeated points and the middle of three collinear points in a row."""
    kept = [points[0]]
    for point in points[1:]:
        if np.hypot(*(point - kept[-1])) > 1e-9:
            kept.append(point)
    out = [kept[0]]
    for index in range(1, len(kept) - 1):
        before, after = kept[index] - out[-1], kept[index + 1] - kept[index]
        cross = before[0] * after[1] - before[1] * after[0]
        if abs(cross) > 1e-9 or float(np.dot(before, after)) < 0.0:
            out.append(kept[index])
    out.append(kept[-1])
    return np.array(out)


def draw_goal(stations: Sequence[Station], start: Station, taken: Sequence[str],
              rng: np.random.Generator) -> Station:
    """
    Draw a goal station for a robot parked at ``start``: uniform among the free ones.

    ``taken`` names the stations other robots are parked at or bound for; a goal on the
    start's own segment (same junction) is never drawn.
    """
    free = [station for station in stations
            if station.name not in taken and station.name != start.name
            and station.junction != start.junction]
    if not free:
        raise InputError(f'no free station for a robot at {start.name}: expected fewer '
                         f'robots than stations ({len(stations)})', key='robots')
    return free[int(rng.integers(len(free)))]
