"""
Warehouse tasks for route mode: drive-through parking bays off a grid of aisles, routes.

A fleet in route mode gets a new route for every task (docs/route-mode.md). This module
draws such tasks the way a small warehouse would give them, so that the end-to-end run and
its baselines have routes that the coordinator can certify, task after task:

- **Aisles** are the lines ``x = i * spacing`` (``i = 0..columns-1``) and
  ``y = j * spacing`` (``j = 0..rows-1``); robots drive on their centre lines.
- **Bays** (where a robot parks between tasks) sit beside the middle of every aisle segment
  along x, one on each side. A bay is drive-through: an entry spur of length ``spur``
  perpendicular to the aisle, a lay-by of length ``bay`` parallel to it, and an exit spur
  back to the aisle. The robot parks in the middle of the lay-by, heading along x.
- **A route** leaves the bay forward (along the lay-by, down the exit spur), follows a
  shortest grid path (random among the shortest ones) and enters the goal's bay by its
  entry spur, stopping in the middle of the lay-by. So a robot always departs facing along
  its route: the heading it arrived with is the heading its next route starts with, and
  the departure stays inside the tube's initial-error box task after task (a station at
  the end of a dead-end spur would leave the robot facing away from its next route).

Why these numbers (the defaults, for the paper's robot type): a corner becomes an arc of
radius ``vD / max_turn_rate`` (0.2 m/s at 6 deg/s: 1.91 m) on both of its segments, and the
tube level after the departure and each corner transient must stay under the level cap
(``tube.corner_level_max``). With the shipped tube, corners 5 m apart and a departure 3 m
before the first corner are certified, while corners 4 m apart are refused (level 3.09 >
3); hence spurs of 5 m, a 6 m lay-by parked in its middle (3 m to each corner) and a 16 m
grid (5 m from a spur to the next crossing). ``test/test_tasks.py`` checks both with
:func:`~skidsync_ros.core.online.routes.certify_route`. A parked robot is ``spur`` from the
aisle and 6 m or more from any other bay's lay-by, so it never blocks a route on the aisles
(a granted robot's goal keeps counting until its next grant, docs/route-mode.md).

No rclpy here: the experiment driver publishes the poses as ``nav_msgs/Path``.
"""

from __future__ import annotations

from dataclasses import dataclass
import itertools
from typing import Optional, Sequence

import numpy as np

from skidsync_ros.core.common.errors import InputError

#: Smallest spur and lay-by accepted, m (the corner fillets need more; certification says).
MIN_SPUR_M = 1.0
MIN_BAY_M = 1.0


@dataclass(frozen=True)
class Station:
    """
    A drive-through bay: where a robot parks, and the poses to leave and to enter it.

    ``position`` is the parking pose (middle of the lay-by, heading along +x); ``leave`` the
    lay-by's exit corner and the exit spur's junction on the aisle; ``enter`` the entry
    spur's junction and the lay-by's entry corner.
    """

    name: str
    position: tuple[float, float]
    leave: tuple[tuple[float, float], tuple[float, float]]
    enter: tuple[tuple[float, float], tuple[float, float]]
    #: The two grid crossings (column, row) of the aisle segment the bay sits beside.
    segment: tuple[tuple[int, int], tuple[int, int]]


@dataclass(frozen=True)
class Warehouse:
    """A grid of aisles with a drive-through bay each side of every x segment (module doc)."""

    columns: int
    rows: int
    spacing: float = 16.0
    spur: float = 5.0
    bay: float = 6.0

    def __post_init__(self) -> None:
        """Refuse a grid without x segments, or a bay that does not fit its segment."""
        if self.columns < 2 or self.rows < 1:
            raise InputError(f'warehouse of {self.columns} x {self.rows} aisles: expected at '
                             'least 2 columns and 1 row (bays sit beside x segments)',
                             key='columns')
        if not MIN_BAY_M <= self.bay < self.spacing:
            raise InputError(f'bay {self.bay} m: expected at least {MIN_BAY_M} m and less '
                             f'than the spacing ({self.spacing} m)', key='bay')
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
        """Return the bays: two per x segment (above, then below), named ``s0``, ``s1``..."""
        out: list[Station] = []
        inset = (self.spacing - self.bay) / 2.0
        for first, second in self.segments():
            if first[1] != second[1]:
                continue                                   # bays only beside x segments
            x0, y0 = self.crossing(first)
            for side in (1.0, -1.0):
                lane = y0 + side * self.spur
                entry, exit_ = x0 + inset, x0 + inset + self.bay
                out.append(Station(
                    f's{len(out)}', (x0 + inset + self.bay / 2.0, lane),
                    leave=((exit_, lane), (exit_, y0)), enter=((entry, y0), (entry, lane)),
                    segment=(first, second)))
        return out

    def route(self, start: Station, goal: Station,
              rng: Optional[np.random.Generator] = None) -> np.ndarray:
        """
        Return the poses (turning points) of a route from ``start`` to ``goal``.

        Parking pose, ``start.leave``, the crossings where a shortest grid path turns,
        ``goal.enter``, the goal's parking pose. The path is shortest over the two
        segments' end crossings, or straight along the aisle when both bays sit beside the
        same segment (ties broken by ``rng``, the first in a fixed order without it).
        """
        if start.name == goal.name:
            raise InputError(f'the goal is the start station {start.name}: expected another '
                             'station', key='goal')
        out_junction, in_junction = start.leave[1], goal.enter[0]
        candidates: list[tuple[float, Optional[tuple[tuple[int, int], tuple[int, int]]]]] = []
        if start.segment == goal.segment:
            candidates.append((round(_distance(out_junction, in_junction), 9), None))
        for begin, end in itertools.product(start.segment, goal.segment):
            length = (_distance(out_junction, self.crossing(begin))
                      + self.spacing * _grid_distance(begin, end)
                      + _distance(self.crossing(end), in_junction))
            candidates.append((round(length, 9), (begin, end)))
        shortest = min(length for length, _ in candidates)
        best = [ends for length, ends in candidates if length == shortest]
        ends = best[0] if rng is None else best[int(rng.integers(len(best)))]
        points = [start.position, *start.leave]
        if ends is not None:
            points += [self.crossing(node) for node in _grid_path(ends[0], ends[1], rng)]
        points += [*goal.enter, goal.position]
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

    ``taken`` names the stations other robots are parked at or bound for.
    """
    free = [station for station in stations
            if station.name not in taken and station.name != start.name]
    if not free:
        raise InputError(f'no free station for a robot at {start.name}: expected fewer '
                         f'robots than stations ({len(stations)})', key='robots')
    return free[int(rng.integers(len(free)))]
