"""
Windows of robot pairs and fleets (paper eqs. 22-36), with the covered-pair skip.

:func:`pair_windows` prunes the piece pairs of two robots
(:mod:`~skidsync_ros.core.offline.windows.pruning`), solves the rest with the exact method
(:mod:`~skidsync_ros.core.offline.windows.exact`) or the paper's
(:mod:`~skidsync_ros.core.offline.windows.paper`) and returns the merged union of open
intervals of ``start_j - start_i`` (eq. 36 convention). The exact method first bounds every
pair in closed form (:mod:`~skidsync_ros.core.offline.windows.outer`) and leaves out the
pairs whose window the union already covers; the union is unchanged.
:func:`fleet_windows` runs every robot pair, optionally in a process pool whose worker
functions live at module level (fork, spawn or forkserver), and :func:`windows_matrices`
gives the paper's hull matrices of eq. 36 (docs/windows.md, "Fleets").
"""

from __future__ import annotations

from concurrent.futures import as_completed, ProcessPoolExecutor
import math
from typing import Callable, Mapping, Optional, Sequence

import numpy as np

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.offline.pools import pool_context
from skidsync_ros.core.common.intervals import interval_hull, interval_union, negate_intervals
from skidsync_ros.core.common.trajectory import TubePiece
from skidsync_ros.core.io.delays import Interval
from skidsync_ros.core.offline.windows.exact import exact_window
from skidsync_ros.core.offline.windows.outer import outer_window
from skidsync_ros.core.offline.windows.paper import paper_window
from skidsync_ros.core.offline.windows.pieces import check_safety_distance, RobotPieces
from skidsync_ros.core.offline.windows.pruning import candidate_pairs, swept_boxes_apart
from skidsync_ros.core.offline.windows.unions import MERGE_TOLERANCE

METHODS = ('exact', 'paper')

ProgressCallback = Callable[[int, int, str], None]


def _check_method(method: str, sampling_time: Optional[float],
                  nominal_speed: Optional[float]) -> None:
    if method not in METHODS:
        raise InputError(f'unknown windows method {method!r}; expected one of {METHODS}',
                         key='method')
    if method == 'paper':
        for key, value in (('sampling_time', sampling_time), ('nominal_speed', nominal_speed)):
            if value is None or not (math.isfinite(value) and value > 0.0):
                raise InputError(f'the paper method needs a positive {key}, got {value!r}',
                                 key=key)


def pair_windows(pieces_i: Sequence[TubePiece], pieces_j: Sequence[TubePiece],
                 safety_distance: float, method: str = 'exact',
                 sampling_time: Optional[float] = None,
                 nominal_speed: Optional[float] = None,
                 skip_covered: bool = True) -> list[Interval]:
    """
    Forbidden offsets ``start_j - start_i`` of two robots: a union of open intervals.

    Every pair of pieces that survives the pre-check of
    :func:`~skidsync_ros.core.offline.windows.pruning.pieces_may_conflict` (padded bounding
    boxes, vectorised over all piece pairs, then capsules) goes to
    :func:`~skidsync_ros.core.offline.windows.exact.piece_pair_window` (``method='exact'``)
    or :func:`~skidsync_ros.core.offline.windows.paper.paper_pair_window`
    (``method='paper'``, which needs ``sampling_time`` and ``nominal_speed``). The result is
    merged by :func:`~skidsync_ros.core.common.intervals.interval_union`: sorted, disjoint.
    The paper keeps only the hull
    (eq. 36); the union is what exact scheduling needs (paper-notes 3). With
    ``skip_covered`` (the default) the exact method leaves out the piece pairs whose window
    the union already covers (:func:`_solve_robot_pair`); the union is the same.
    """
    check_safety_distance(safety_distance)
    _check_method(method, sampling_time, nominal_speed)
    return _robot_pair_windows(RobotPieces(pieces_i), RobotPieces(pieces_j),
                               safety_distance, method, sampling_time, nominal_speed,
                               skip_covered)


def prepared_pair_windows(robot_i: RobotPieces, robot_j: RobotPieces,
                          safety_distance: float, method: str = 'exact',
                          sampling_time: Optional[float] = None,
                          nominal_speed: Optional[float] = None,
                          skip_covered: bool = True) -> list[Interval]:
    """
    :func:`pair_windows` on pieces prepared once (:class:`RobotPieces`), the same union.

    For callers that meet one robot in many pairs (route mode keeps every grant's prepared
    pieces with the grant and prepares the asking route's once per request). A pair whose
    swept boxes are apart by more than the distance
    (:func:`~skidsync_ros.core.offline.windows.pruning.swept_boxes_apart`) has no candidate
    piece pair, so it returns ``[]`` at once, as :func:`pair_windows` would after testing
    every box.
    """
    check_safety_distance(safety_distance)
    _check_method(method, sampling_time, nominal_speed)
    if swept_boxes_apart(robot_i, robot_j, safety_distance):
        return []
    return _robot_pair_windows(robot_i, robot_j, safety_distance, method, sampling_time,
                               nominal_speed, skip_covered)


def _robot_pair_windows(robot_i: RobotPieces, robot_j: RobotPieces, safety_distance: float,
                        method: str, sampling_time: Optional[float],
                        nominal_speed: Optional[float],
                        skip_covered: bool = True) -> list[Interval]:
    """:func:`pair_windows` on prepared robots (arguments already checked)."""
    return _solve_robot_pair(robot_i, robot_j, safety_distance, method, sampling_time,
                             nominal_speed, skip_covered)[0]


def _uncovered_length(interval: Interval, union: list[Interval]) -> float:
    """Length of the part of ``interval`` outside the sorted, disjoint ``union`` (may be inf)."""
    lo, hi = interval
    cursor, outside = lo, 0.0
    for u_lo, u_hi in union:
        if u_hi <= lo or u_lo >= hi:
            continue
        if u_lo > cursor:
            outside += u_lo - cursor
        cursor = max(cursor, u_hi)
    if hi > cursor:
        outside += hi - cursor
    return outside


def _covered(interval: Interval, union: list[Interval]) -> bool:
    """Return True if one interval of the (merged) union contains ``interval``."""
    return any(u_lo <= interval[0] and interval[1] <= u_hi for u_lo, u_hi in union)


def _solve_robot_pair(robot_i: RobotPieces, robot_j: RobotPieces, safety_distance: float,
                      method: str, sampling_time: Optional[float],
                      nominal_speed: Optional[float],
                      skip_covered: bool) -> tuple[list[Interval], int]:
    """
    Windows of a robot pair and the number of piece pairs handed to a solver.

    Exact method with ``skip_covered``: every candidate piece pair gets the closed-form
    outer interval of :func:`~skidsync_ros.core.offline.windows.outer.outer_window`, which
    contains its exact window. The pairs
    are solved greedily, the one whose outer interval sticks out of the union found so
    far by the largest length first, and a pair whose outer interval already lies inside
    one interval of the union is never solved: its window would not change the merged
    union (it lies inside a merged interval, so it can neither extend nor join intervals).
    The result is therefore the same union as solving every pair; only the number of
    SOCPs drops. The paper method solves every candidate, as printed.
    """
    candidates = candidate_pairs(robot_i, robot_j, safety_distance)
    intervals: list[Interval] = []
    if method != 'exact':
        assert sampling_time is not None and nominal_speed is not None
        for a, b in candidates:
            intervals.extend(paper_window(robot_i.pieces[a], robot_j.pieces[b],
                                          safety_distance, sampling_time, nominal_speed))
        return interval_union(intervals, MERGE_TOLERANCE), len(candidates)
    if not skip_covered:
        for a, b in candidates:
            window = exact_window(robot_i.pieces[a], robot_j.pieces[b], safety_distance)
            if window is not None:
                intervals.append(window)
        return interval_union(intervals, MERGE_TOLERANCE), len(candidates)
    pending: list[tuple[Interval, int, int]] = []
    for a, b in candidates:
        piece_i, piece_j = robot_i.pieces[a], robot_j.pieces[b]
        outer = outer_window(piece_i, piece_j, safety_distance)
        if outer is not None:   # None: the outer set is empty, so the pair never conflicts
            pending.append((outer, a, b))
    union: list[Interval] = []
    solved = 0
    # Each pending pair's uncovered length, kept up to date: a new window changes the union
    # only within its new intervals, and a pair that meets none of them has the same
    # covered test and the same uncovered length (the same intervals, the same floats),
    # so the pairs are solved in the same order as recomputing every length each time.
    lengths = [_uncovered_length(item[0], union) for item in pending]
    while pending:
        chosen = max(range(len(pending)), key=lengths.__getitem__)
        _, a, b = pending.pop(chosen)
        lengths.pop(chosen)
        solved += 1
        window = exact_window(robot_i.pieces[a], robot_j.pieces[b], safety_distance)
        if window is None:
            continue
        merged = interval_union(union + [window], MERGE_TOLERANCE)
        changed = [interval for interval in merged if interval not in union]
        union = merged
        kept_pending, kept_lengths = [], []
        for item, length in zip(pending, lengths):
            lo, hi = item[0]
            if any(not (u_hi < lo or u_lo > hi) for u_lo, u_hi in changed):
                if _covered(item[0], union):
                    continue
                length = _uncovered_length(item[0], union)
            kept_pending.append(item)
            kept_lengths.append(length)
        pending, lengths = kept_pending, kept_lengths
    return union, solved


def solved_piece_pairs(pieces_i: Sequence[TubePiece], pieces_j: Sequence[TubePiece],
                       safety_distance: float, method: str = 'exact',
                       sampling_time: Optional[float] = None,
                       nominal_speed: Optional[float] = None,
                       skip_covered: bool = True) -> int:
    """
    Return how many piece pairs :func:`pair_windows` hands to a solver, for benchmarks.

    For the exact method with ``skip_covered`` this is after the covered-pair skip of
    :func:`_solve_robot_pair`; otherwise every pair past the pre-checks.
    """
    check_safety_distance(safety_distance)
    _check_method(method, sampling_time, nominal_speed)
    return _solve_robot_pair(RobotPieces(pieces_i), RobotPieces(pieces_j), safety_distance,
                             method, sampling_time, nominal_speed, skip_covered)[1]


# ------------------------------------------------------------------- fleets and the pool

_WORKER_STATE: dict[str, object] = {}


def pair_safety_distance(gamma_i: float, gamma_j: float) -> float:
    """
    Return the distance a pair of robots must keep: ``gamma_i + gamma_j``.

    Eq. 33 gives one footprint's enclosing radius gamma; the paper's fleet shares one
    footprint and keeps 2 gamma. Two footprints of radii gamma_i and gamma_j have disjoint
    enclosing circles exactly when their centres are farther apart than the sum (for one
    footprint the sum is 2 gamma, bit for bit).
    """
    return float(gamma_i) + float(gamma_j)


def _init_worker(pieces_by_robot: dict[str, list[TubePiece]], method: str,
                 sampling_time: Optional[float], nominal_speed: Optional[float],
                 skip_covered: bool = True) -> None:
    """Prepare every robot's pieces once per process."""
    _WORKER_STATE.update(
        robots={name: RobotPieces(pieces) for name, pieces in pieces_by_robot.items()},
        options=(method, sampling_time, nominal_speed, skip_covered))


def _worker_pair(first: str, second: str,
                 safety_distance: float) -> tuple[str, str, list[Interval]]:
    """Windows of one robot pair, at its safety distance, from the process's prepared state."""
    robots = _WORKER_STATE['robots']
    options = _WORKER_STATE['options']
    assert isinstance(robots, dict) and isinstance(options, tuple)
    return first, second, _robot_pair_windows(robots[first], robots[second], safety_distance,
                                              *options)


def fleet_windows(pieces_by_robot: dict[str, list[TubePiece]],
                  safety_distance: Optional[float] = None,
                  method: str = 'exact', jobs: int = 1,
                  progress: Optional[ProgressCallback] = None,
                  sampling_time: Optional[float] = None,
                  nominal_speed: Optional[float] = None,
                  skip_covered: bool = True,
                  gammas: Optional[Mapping[str, float]] = None
                  ) -> dict[tuple[str, str], list[Interval]]:
    """
    Windows of every ordered robot pair (eqs. 22-36 for a fleet).

    Either every pair keeps ``safety_distance`` (the paper's 2 gamma), or, with
    ``gammas`` (robot -> footprint radius, eq. 33; a mixed fleet), the pair (i, j) keeps
    :func:`pair_safety_distance` ``gamma_i + gamma_j``, as route mode does
    (:mod:`skidsync_ros.core.online.routes`). Exactly one of the two is given.

    Each unordered pair (i, j), i before j in dict order, is computed once with
    :func:`pair_windows`; ``(j, i)`` is filled by antisymmetry (:func:`negate_intervals`:
    the windows of ``start_i - start_j`` are the negated, swapped intervals). Every ordered
    pair is present; a pair that never conflicts maps to ``[]`` (the delays file omits it).

    With ``jobs > 1`` the robot pairs run in a pool of ``jobs`` worker processes
    (:func:`skidsync_ros.core.offline.pools.pool_context`); every solve starts from scratch,
    so the result is identical to ``jobs = 1``. ``progress``, if given, is called in this
    process as ``progress(done_pairs, total_pairs, 'first-second')`` after each pair.
    ``skip_covered`` is passed on to :func:`pair_windows`.
    """
    if (safety_distance is None) == (gammas is None):
        raise InputError('expected either one safety distance for every pair or the gammas '
                         'of the robots, not both or neither', key='safety_distance')
    if safety_distance is not None:
        check_safety_distance(safety_distance)
    robots = list(pieces_by_robot)
    if gammas is not None:
        missing = [name for name in robots if name not in gammas]
        if missing:
            raise InputError('expected a gamma for every robot, missing', key='gammas',
                             robot=missing[0])
    _check_method(method, sampling_time, nominal_speed)
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise InputError(f'jobs must be a positive integer, got {jobs!r}', key='jobs')
    pairs = [(robots[a], robots[b]) for a in range(len(robots))
             for b in range(a + 1, len(robots))]
    distances: dict[tuple[str, str], float] = {}
    for first, second in pairs:
        if gammas is None:
            distance = float(safety_distance or 0.0)
        else:
            distance = pair_safety_distance(gammas[first], gammas[second])
        check_safety_distance(distance)
        distances[(first, second)] = distance
    found: dict[tuple[str, str], list[Interval]] = {}

    def record(first: str, second: str, windows: list[Interval]) -> None:
        found[(first, second)] = windows
        if progress is not None:
            progress(len(found), len(pairs), f'{first}-{second}')

    state = ({name: list(pieces) for name, pieces in pieces_by_robot.items()},
             method, sampling_time, nominal_speed, bool(skip_covered))
    if jobs == 1 or len(pairs) <= 1:
        _init_worker(*state)
        try:
            for first, second in pairs:
                record(*_worker_pair(first, second, distances[(first, second)]))
        finally:
            _WORKER_STATE.clear()
    else:
        with ProcessPoolExecutor(max_workers=min(jobs, len(pairs)),
                                 mp_context=pool_context(), initializer=_init_worker,
                                 initargs=state) as pool:
            futures = [pool.submit(_worker_pair, first, second, distances[(first, second)])
                       for first, second in pairs]
            for future in as_completed(futures):
                record(*future.result())
    result: dict[tuple[str, str], list[Interval]] = {}
    for first, second in pairs:
        result[(first, second)] = found[(first, second)]
        result[(second, first)] = negate_intervals(found[(first, second)])
    return result


def windows_matrices(robots: Sequence[str],
                     windows: dict[tuple[str, str], list[Interval]]
                     ) -> tuple[np.ndarray, np.ndarray]:
    """
    Build the paper's matrices of eq. 36: ``(delta_lower, delta_upper)``, N x N.

    Entry ``[i][j]`` is the hull of the forbidden ``start_j - start_i``. A pair without
    conflict (missing or empty) gets 0.0 in both, the empty open interval (0, 0); so does
    the diagonal. When only ``(j, i)`` is given, ``(i, j)`` follows by antisymmetry.
    Infinite hull ends (a robot parked in another's way) stay infinite.
    """
    names = list(robots)
    n = len(names)
    lower = np.zeros((n, n))
    upper = np.zeros((n, n))
    for a, first in enumerate(names):
        for b, second in enumerate(names):
            if a == b:
                continue
            if (first, second) in windows:
                intervals = windows[(first, second)]
            elif (second, first) in windows:
                intervals = negate_intervals(windows[(second, first)])
            else:
                intervals = []
            hull = interval_hull(intervals)
            if hull is not None:
                lower[a, b], upper[a, b] = hull
    return lower, upper
