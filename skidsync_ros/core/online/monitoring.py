"""
Distance monitoring and marker geometry for the fleet (paper Sect. IV, Fig. 3 and 6).

The experiment's first claim is that the distance between the centres of every pair of
robots stays >= 2 gamma (eq. 33). :func:`pairwise_distances` computes those distances from
the robots' true positions, labelled ``robotA-robotB`` in the order of the delays file;
:class:`ViolationTracker` reports each violation once, when it begins and when it ends;
:class:`SameInstantRounds` decides when the latest poses of all robots are of one instant,
so that a distance is never taken between poses of different instants.

The marker helpers draw what Fig. 6 shows: the footprint circle of radius gamma, the tube
ellipse around the current reference point, whose world-frame shape is
``world_shape(c(t) * Q_xy, theta_seg)`` (paper-notes 3, eqs. 24-25 with the exact
projection; the level c(t) of the contracting tube scales the shape, paper-notes 2), and
decimated driven paths.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Generic, Mapping, Optional, Sequence, TypeVar

import numpy as np

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.common.trajectory import world_shape

#: A pose as the caller keeps it (e.g. ``(x, y, yaw)``).
PoseT = TypeVar('PoseT')


def pair_labels(robots: Sequence[str]) -> list[str]:
    """Labels ``robotA-robotB`` of every unordered pair, A before B in ``robots``."""
    return [f'{a}-{b}' for i, a in enumerate(robots) for b in robots[i + 1:]]


def pairwise_distances(positions: Mapping[str, Sequence[float]],
                       robots: Sequence[str]) -> tuple[list[str], np.ndarray]:
    """
    Centre distances of every pair, in the order of :func:`pair_labels`.

    Raises
    ------
    InputError
        a robot without a position, or a position that is not finite (x, y).

    """
    points = []
    for robot in robots:
        if robot not in positions:
            raise InputError('no position for robot', robot=robot)
        point = np.asarray(positions[robot], dtype=float).ravel()[:2]
        if point.shape != (2,) or not np.all(np.isfinite(point)):
            raise InputError(f'expected a finite position (x, y), got {positions[robot]!r}',
                             robot=robot)
        points.append(point)
    distances = [float(np.linalg.norm(points[i] - points[j]))
                 for i in range(len(robots)) for j in range(i + 1, len(robots))]
    return pair_labels(robots), np.asarray(distances, dtype=float)


def minimum_distance(distances: Sequence[float]) -> float:
    """Return the smallest pair distance; +inf for a fleet of one robot (no pair)."""
    values = np.asarray(distances, dtype=float)
    return float(values.min()) if values.size else math.inf


class SameInstantRounds(Generic[PoseT]):
    """
    Distance rounds of poses of one instant: the latest pose and stamp of every robot.

    :meth:`add` keeps a robot's pose unless its stamp is older than the robot's latest one
    or not newer than the last round (both are ignored; a pose with the robot's latest
    stamp replaces it). :meth:`complete` reports a round, once, when every robot's latest
    stamp is the same and newer than the last round. A robot whose pose of an instant is
    lost makes that instant incomplete; the next instant all robots reach is a round.
    """

    def __init__(self, robots: Sequence[str]) -> None:
        """
        Pair the poses of ``robots`` (at least one).

        Raises
        ------
        InputError
            no robots, or a robot named twice.

        """
        if not robots or len(set(robots)) != len(robots):
            raise InputError(f'expected distinct robot names, got {list(robots)!r}')
        self.robots = tuple(robots)
        self._latest: dict[str, tuple[int, PoseT]] = {}
        #: Stamp (ns) of the last complete round; None before the first.
        self.last_round: Optional[int] = None

    def add(self, robot: str, stamp: int, pose: PoseT) -> bool:
        """
        Offer ``robot``'s pose stamped ``stamp`` (ns); return True when it was kept.

        Raises
        ------
        InputError
            a robot not among ``robots``.

        """
        if robot not in self.robots:
            raise InputError('unknown robot', robot=robot)
        stamp = int(stamp)
        held = self._latest.get(robot)
        if held is not None and stamp < held[0]:
            return False
        if self.last_round is not None and stamp <= self.last_round:
            return False
        self._latest[robot] = (stamp, pose)
        return True

    def complete(self) -> Optional[int]:
        """Return the stamp (ns) of a new complete round, once; None when there is none."""
        if len(self._latest) < len(self.robots):
            return None
        stamps = {stamp for stamp, _ in self._latest.values()}
        if len(stamps) != 1:
            return None
        stamp = stamps.pop()
        if self.last_round is not None and stamp <= self.last_round:
            return None
        self.last_round = stamp
        return stamp

    def poses(self) -> dict[str, PoseT]:
        """Return the latest kept pose of every robot heard so far."""
        return {robot: pose for robot, (_, pose) in self._latest.items()}


@dataclass(frozen=True)
class ViolationEvent:
    """A pair crossing the safety distance: ``began`` True on entry, False on recovery."""

    pair: str
    distance: float
    time: float
    began: bool


class ViolationTracker:
    """
    Report each violation of the safety distance once.

    A violation of a pair begins when its distance drops below the pair's safety distance
    and ends when the distance is back at or above it. Within a violation the tracker keeps
    the smallest distance seen.
    """

    def __init__(self, safety_distance: float | Mapping[str, float]) -> None:
        """
        Watch for distances below ``safety_distance``, metres.

        One number for every pair (2 gamma, a single-type fleet), or one per pair label
        (``gamma_i + gamma_j`` in a mixed fleet; a label not in the mapping is refused by
        :meth:`update`).

        Raises
        ------
        InputError
            a safety distance that is not a finite positive number.

        """
        limits = (dict(safety_distance) if isinstance(safety_distance, Mapping)
                  else {'': safety_distance})
        for label, limit in limits.items():
            if not (math.isfinite(limit) and limit > 0):
                raise InputError(f'expected safety_distance > 0, got {limit}'
                                 + (f' for pair {label}' if label else ''),
                                 key='safety_distance')
        self._limits = {label: float(limit) for label, limit in limits.items()}
        #: The smallest safety distance of any pair (the only one of a single-type fleet).
        self.safety_distance = min(self._limits.values())
        self._active: dict[str, float] = {}
        self.count = 0

    def limit(self, label: str) -> float:
        """Return the safety distance of pair ``label``, metres."""
        if '' in self._limits:
            return self._limits['']
        if label not in self._limits:
            raise InputError(f'no safety distance for pair {label!r}; known: '
                             f'{", ".join(self._limits)}', key='safety_distance')
        return self._limits[label]

    @property
    def active(self) -> dict[str, float]:
        """Pairs currently in violation, with their smallest distance so far."""
        return dict(self._active)

    def tightest(self, labels: Sequence[str], distances: Sequence[float]
                 ) -> tuple[float, float]:
        """
        Return (distance, safety distance) of the pair with the least margin.

        The margin is ``distance - limit``; in a single-type fleet that pair is the closest
        one, in a mixed fleet it may be another.
        """
        margins = [float(distance) - self.limit(label)
                   for label, distance in zip(labels, distances)]
        worst = int(np.argmin(margins))
        return float(distances[worst]), self.limit(labels[worst])

    def update(self, labels: Sequence[str], distances: Sequence[float],
               time: float = math.nan) -> list[ViolationEvent]:
        """Feed one round of distances; return the violations that began or ended."""
        if len(labels) != len(distances):
            raise InputError(f'expected one distance per pair, got {len(distances)} for '
                             f'{len(labels)} pairs')
        events = []
        for label, distance in zip(labels, distances):
            distance = float(distance)
            if distance < self.limit(label):
                if label not in self._active:
                    self._active[label] = distance
                    self.count += 1
                    events.append(ViolationEvent(label, distance, time, True))
                else:
                    self._active[label] = min(self._active[label], distance)
            elif label in self._active:
                del self._active[label]
                events.append(ViolationEvent(label, distance, time, False))
        return events


def ellipse_points(shape: np.ndarray, centre: Sequence[float], count: int = 48) -> np.ndarray:
    """
    Sample the boundary of ``{c + z : z' shape^-1 z <= 1}``: ``count + 1`` points (x, y).

    ``shape`` is a symmetric positive semidefinite 2x2 matrix (m^2); its square root maps
    the unit circle onto the boundary. The first point is repeated at the end.

    Raises
    ------
    InputError
        a shape that is not 2x2, symmetric and positive semidefinite.

    """
    matrix = np.asarray(shape, dtype=float)
    if matrix.shape != (2, 2) or not np.all(np.isfinite(matrix)):
        raise InputError(f'expected a finite 2x2 shape matrix, got shape {matrix.shape}')
    if not np.allclose(matrix, matrix.T, rtol=1e-9, atol=1e-12):
        raise InputError('expected a symmetric shape matrix')
    values, vectors = np.linalg.eigh(0.5 * (matrix + matrix.T))
    if values.min() < -1e-12 * max(1.0, abs(values.max())):
        raise InputError(f'expected a positive semidefinite shape, eigenvalues {values}')
    if count < 3:
        raise InputError(f'expected at least 3 points, got {count}')
    root = vectors @ np.diag(np.sqrt(np.clip(values, 0.0, None))) @ vectors.T
    angles = np.linspace(0.0, 2.0 * math.pi, count + 1)
    circle = np.vstack([np.cos(angles), np.sin(angles)])
    return (root @ circle).T + np.asarray(centre, dtype=float)[:2]


def tube_ellipse(xy_shape: np.ndarray, level: float, heading: float,
                 centre: Sequence[float], count: int = 48) -> np.ndarray:
    """
    Sample the tube's xy shadow at a reference point: ``world_shape(level * Q_xy, heading)``.

    ``xy_shape`` is the segment-frame projection ``E P^-1 E'`` of the delays file, ``level``
    the guaranteed level c(t) of ``xi' P xi`` (the set ``{xi' P xi <= c}`` projects onto
    ``c E P^-1 E'``), ``heading`` the segment heading.

    Raises
    ------
    InputError
        a level that is not a finite positive number, or a bad shape.

    """
    if not (math.isfinite(level) and level > 0):
        raise InputError(f'expected a tube level > 0, got {level}')
    return ellipse_points(world_shape(level * np.asarray(xy_shape, dtype=float), heading),
                          centre, count)


def circle_points(centre: Sequence[float], radius: float, count: int = 48) -> np.ndarray:
    """Sample a closed circle, ``count + 1`` points, e.g. a footprint of radius gamma (eq. 33)."""
    if not (math.isfinite(radius) and radius >= 0):
        raise InputError(f'expected a radius >= 0, got {radius}')
    return ellipse_points(np.eye(2) * radius ** 2, centre, count)


def footprint_radius(gamma: float) -> float:
    """Radius of a robot's footprint circle: gamma of eq. 33 (half the safety distance)."""
    if not (math.isfinite(gamma) and gamma > 0):
        raise InputError(f'expected gamma > 0, got {gamma}', key='gamma')
    return float(gamma)


class PathDecimator:
    """
    Keep a driven path short: a point is kept once it is ``spacing`` from the last one.

    At most ``max_points`` points are kept; beyond that every other point of the older
    half is dropped, so the whole path stays visible at a coarser resolution.
    """

    def __init__(self, spacing: float, max_points: int = 5000) -> None:
        """
        Keep points at least ``spacing`` metres apart, at most ``max_points`` of them.

        Raises
        ------
        InputError
            spacing not > 0 or max_points < 2.

        """
        if not (math.isfinite(spacing) and spacing > 0):
            raise InputError(f'expected a path spacing > 0 m, got {spacing}')
        if max_points < 2:
            raise InputError(f'expected max_points >= 2, got {max_points}')
        self.spacing = float(spacing)
        self.max_points = int(max_points)
        self._points: list[tuple[float, float]] = []
        self._last: Optional[tuple[float, float]] = None

    def add(self, point: Sequence[float]) -> bool:
        """Offer a position; return True when it was kept."""
        x, y = float(point[0]), float(point[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            return False
        if self._last is not None and math.hypot(x - self._last[0],
                                                 y - self._last[1]) < self.spacing:
            return False
        self._points.append((x, y))
        self._last = (x, y)
        if len(self._points) > self.max_points:
            half = len(self._points) // 2
            self._points = self._points[:half:2] + self._points[half:]
        return True

    def clear(self) -> None:
        """Forget the path."""
        self._points = []
        self._last = None

    @property
    def points(self) -> list[tuple[float, float]]:
        """Return the kept points, oldest first."""
        return list(self._points)
