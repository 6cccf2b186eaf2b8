"""
The paper's sampled window method (eqs. 20-31, 34-35), kept as a reference.

Piece i is sampled at ``alpha = k / N_AB`` (eqs. 20-21); at each alpha the SOCPs (22)-(26)
and (27)-(31) give the extremes of beta, stacked into one cvxpy problem like the exact
method's, with the same corrections (eq. 26 as ``||p_i - p_j|| <= 2 gamma``, exact shapes,
margins as balls, each alpha paired with its own beta extremes and the corrected times of
paper-notes 3). The result lies inside the exact window of
:mod:`skidsync_ros.core.offline.windows.exact`; it serves cross-checks and benchmarks
(docs/windows.md, "The paper's sampled method").
"""

from __future__ import annotations

import functools
import math
from typing import Optional

import cvxpy as cp
import numpy as np

from skidsync_ros.core.common.intervals import interval_union
from skidsync_ros.core.common.trajectory import TubePiece
from skidsync_ros.core.io.delays import Interval
from skidsync_ros.core.offline.windows.exact import exact_window, StackedProblem, unit_fraction
from skidsync_ros.core.offline.windows.pieces import (conflict_threshold, prepare_piece,
                                                      PreparedPiece)
from skidsync_ros.core.offline.windows.unions import MERGE_TOLERANCE


class _SliceProblem(StackedProblem):
    """
    Min and max of beta at a fixed alpha: the paper's eqs. 22-26 and 27-31.

    One parameter vector: the centre of piece i at the fixed alpha relative to piece j's
    start (2), piece j's displacement (2), the roots L_i and L_j (4 + 4) and the threshold
    (1). Same corrections as the exact method's pair problem, and the same stacking of the
    two problems (22) and (27) into one solver call (objective ``beta_1 - beta_2``), so that
    the reference method pays the same per-call overhead as the exact one.
    """

    RADIUS = 12

    def __init__(self) -> None:
        super().__init__(13)
        p = self.values
        centre, dir_j = p[0:2], p[2:4]
        root_i = cp.reshape(p[4:8], (2, 2), order='C')
        root_j = cp.reshape(p[8:12], (2, 2), order='C')
        radius = p[12]
        self.betas = [cp.Variable(), cp.Variable(), cp.Variable()]
        gaps, bounds = [], []
        for beta in self.betas:
            u_i, u_j = cp.Variable(2), cp.Variable(2)
            gaps.append(centre - beta * dir_j + root_i @ u_i - root_j @ u_j)
            bounds.append([beta >= 0, beta <= 1, cp.norm(u_i, 2) <= 1, cp.norm(u_j, 2) <= 1])
        self.problem = cp.Problem(
            cp.Minimize(self.betas[0] - self.betas[1]),
            bounds[0] + bounds[1] + [cp.norm(gaps[0], 2) <= radius,
                                     cp.norm(gaps[1], 2) <= radius])
        assert self.problem.is_dpp()
        self._build_distance(gaps[2], bounds[2])

    def extremes(self, values: np.ndarray) -> Optional[tuple[float, float]]:
        """Return (beta_min, beta_max) for the packed parameters, None if the slice is empty."""
        if not self.run(values):
            return None
        return (unit_fraction(self.betas[0].value), unit_fraction(self.betas[1].value))


@functools.cache
def _slice_problem() -> _SliceProblem:
    """Return the process's :class:`_SliceProblem`, built on first use (one per process)."""
    return _SliceProblem()


def alpha_grid_size(piece: TubePiece, sampling_time: float, nominal_speed: float) -> int:
    """
    N_AB of eq. 20: the largest integer <= l_AB / (vD Ts), at least 1.

    A tiny tolerance keeps ``floor`` from losing a whole step to rounding when the ratio is
    an integer. With N_AB = 0 (a segment shorter than one step) the grid is its endpoints.
    """
    length = float(np.linalg.norm(np.asarray(piece.end, float)
                                  - np.asarray(piece.start, float)))
    return max(1, int(math.floor(length / (nominal_speed * sampling_time) + 1e-9)))


def paper_pair_window(piece_i: TubePiece, piece_j: TubePiece, safety_distance: float,
                      sampling_time: float, nominal_speed: float) -> list[Interval]:
    """
    Run the paper's alpha-grid method (eqs. 20-31) on one piece pair, as a reference.

    Piece i is sampled at ``alpha = k / N_AB``, k = 0..N_AB (eqs. 20-21). At each alpha, the
    SOCPs (22)-(26) and (27)-(31) give the extremes of beta, and each alpha is paired with
    its *own* beta extremes (paper-notes 3), giving the interval
    ``[t_i(alpha) - t_j(beta_max), t_i(alpha) - t_j(beta_min)]`` of Delta, with times
    ``t0 + fraction * duration`` (corrected (34)-(35)). The result is the merged union over
    alpha. It lies inside the exact window and misses at most about one alpha step of time
    (``duration_i / N_AB``, about Ts) at an end; where consecutive alphas' intervals do not
    overlap it shows spurious gaps. Departures as in docs/windows.md: corrected (26),
    exact shapes. Dwell pieces (start == end) have no alpha to grid: they reuse the exact
    :func:`~skidsync_ros.core.offline.windows.exact.piece_pair_window`. No pre-check is
    applied here.
    """
    return paper_window(prepare_piece(piece_i), prepare_piece(piece_j), safety_distance,
                        sampling_time, nominal_speed)


def paper_window(piece_i: PreparedPiece, piece_j: PreparedPiece, safety_distance: float,
                 sampling_time: float, nominal_speed: float) -> list[Interval]:
    """:func:`paper_pair_window` on prepared pieces."""
    if piece_i.dwell or piece_j.dwell:
        window = exact_window(piece_i, piece_j, safety_distance)
        return [] if window is None else interval_union([window], MERGE_TOLERANCE)
    steps = alpha_grid_size(piece_i.piece, sampling_time, nominal_speed)
    problem = _slice_problem()
    values = np.concatenate([np.zeros(2), piece_j.end - piece_j.start, piece_i.root.ravel(),
                             piece_j.root.ravel(),
                             [conflict_threshold(piece_i, piece_j, safety_distance)]])
    dir_i = piece_i.end - piece_i.start
    t0_i, t0_j = piece_i.piece.t_start, piece_j.piece.t_start
    span_i, span_j = piece_i.span, piece_j.span
    intervals: list[Interval] = []
    for k in range(steps + 1):
        alpha = k / steps
        values[0:2] = piece_i.start + alpha * dir_i - piece_j.start
        found = problem.extremes(values)
        if found is None:
            continue
        beta_min, beta_max = found
        t_i = t0_i + alpha * span_i
        intervals.append((t_i - (t0_j + beta_max * span_j), t_i - (t0_j + beta_min * span_j)))
    return _merge_closed(intervals)


def _merge_closed(intervals: list[Interval]) -> list[Interval]:
    """Merge closed per-alpha intervals (possibly single points), then drop empty ones."""
    merged: list[list[float]] = []
    for lo, hi in sorted(intervals):
        if merged and lo <= merged[-1][1] + MERGE_TOLERANCE:
            merged[-1][1] = max(merged[-1][1], hi)
        else:
            merged.append([lo, hi])
    return interval_union([(lo, hi) for lo, hi in merged], MERGE_TOLERANCE)
