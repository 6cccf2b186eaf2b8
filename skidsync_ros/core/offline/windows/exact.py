"""
The exact window of one piece pair: two SOCPs over its convex conflict set (paper-notes 3).

This replaces the paper's alpha grid (eqs. 20-31) and its timing (34)-(35): with the times
``t_i = t0_i + alpha T_i`` and ``t_j = t0_j + beta T_j`` as decision variables, the conflict
set of eqs. 24-26 (exact shapes, corrected eq. 26 ``||p_i - p_j|| <= 2 gamma``, margins as
balls) is convex, and the min and max of ``Delta = t_i - t_j`` over it are two
second-order cone programs, stacked into one cvxpy problem (DPP, one parameter vector,
built once per process) and solved with Clarabel; every offset in between is forbidden.
:class:`StackedProblem` carries the near-tangent rescue that the paper method's slice
problem reuses (docs/windows.md, "The exact window" and "Solving").
"""

from __future__ import annotations

import functools
from typing import Optional

import cvxpy as cp
import numpy as np

from skidsync_ros.core.common.trajectory import TubePiece
from skidsync_ros.core.io.delays import Interval
from skidsync_ros.core.offline.windows.pieces import (conflict_threshold, prepare_piece,
                                                      PreparedPiece, window_of_times)

#: Enlargement of the threshold (metres) used only when Clarabel fails on a nearly tangent
#: conflict set: the problem is re-solved with ``max(threshold, distance + RESCUE_SLACK)``.
#: It can only forbid more (the safe side).
RESCUE_SLACK = 1e-6


class StackedProblem:
    """
    A DPP conflict-set problem with one parameter vector, plus its distance problem.

    ``problem`` is the stacked min/max SOCP; ``distance`` (same parameters, always
    feasible) minimises ``||gap||`` over the same variables. When Clarabel fails or is
    inaccurate on ``problem`` (near-tangent sets), :meth:`run` decides with ``distance``:
    farther than the threshold means no conflict; otherwise ``problem`` is re-solved with
    the threshold raised to ``distance + RESCUE_SLACK`` so that the set has an interior.
    """

    RADIUS = 0      # index of the threshold in the parameter vector (set by subclasses)

    def __init__(self, size: int) -> None:
        self.values = cp.Parameter(size)
        self.problem: cp.Problem
        self.distance: cp.Problem

    def _build_distance(self, gap: cp.Expression, bounds: list[cp.Constraint]) -> None:
        level = cp.Variable()
        self.distance = cp.Problem(cp.Minimize(level), bounds + [cp.norm(gap, 2) <= level])
        assert self.distance.is_dpp()

    def run(self, values: np.ndarray) -> bool:
        """Solve for ``values``; True if the conflict set is non-empty (solution loaded)."""
        self.values.value = values
        status = _solve(self.problem)
        if status is not None:
            return status
        if not _solve(self.distance):
            raise RuntimeError('forbidden-window distance problem failed')
        closest = float(self.distance.value)
        radius = float(values[self.RADIUS])
        if closest > radius + RESCUE_SLACK:
            return False
        widened = values.copy()
        widened[self.RADIUS] = max(radius, closest + RESCUE_SLACK)
        self.values.value = widened
        status = _solve(self.problem)
        if status is None:
            raise RuntimeError('forbidden-window SOCP failed even with a widened threshold')
        return status


class _PairProblem(StackedProblem):
    """
    Min and max of ``cost_alpha alpha + cost_beta beta`` over a piece pair's conflict set.

    The exact method (paper-notes 3) in DPP form. One parameter vector holds the relative
    start ``start_i - start_j`` (2), the displacements ``end_i - start_i`` and
    ``end_j - start_j`` (2 + 2), the shape roots L_i and L_j (4 + 4, row-major), the
    threshold (1) and the two costs (2). The conflict constraint is eqs. 24-26 with the
    exact shapes and the corrected (26).

    The two SOCPs (min and max) are stacked into one problem with two independent copies
    of the variables, the objective being ``cost(copy 1) - cost(copy 2)``: it is separable,
    so its optimum is the minimum in copy 1 and the maximum in copy 2, and both sets are
    empty together. One solver call instead of two halves the modelling-layer overhead.
    """

    RADIUS = 14

    def __init__(self) -> None:
        super().__init__(17)
        p = self.values
        offset, dir_i, dir_j = p[0:2], p[2:4], p[4:6]
        root_i = cp.reshape(p[6:10], (2, 2), order='C')
        root_j = cp.reshape(p[10:14], (2, 2), order='C')
        radius, cost_alpha, cost_beta = p[14], p[15], p[16]
        self.alphas = [cp.Variable(), cp.Variable(), cp.Variable()]
        self.betas = [cp.Variable(), cp.Variable(), cp.Variable()]
        gaps, bounds = [], []
        for alpha, beta in zip(self.alphas, self.betas):
            u_i, u_j = cp.Variable(2), cp.Variable(2)
            gaps.append(offset + alpha * dir_i - beta * dir_j + root_i @ u_i - root_j @ u_j)
            bounds.append([alpha >= 0, alpha <= 1, beta >= 0, beta <= 1,
                           cp.norm(u_i, 2) <= 1, cp.norm(u_j, 2) <= 1])
        cost = [cost_alpha * a + cost_beta * b for a, b in zip(self.alphas, self.betas)]
        self.problem = cp.Problem(
            cp.Minimize(cost[0] - cost[1]),
            bounds[0] + bounds[1] + [cp.norm(gaps[0], 2) <= radius,
                                     cp.norm(gaps[1], 2) <= radius])
        assert self.problem.is_dpp()
        self._build_distance(gaps[2], bounds[2])

    def extremes(self, piece_i: PreparedPiece, piece_j: PreparedPiece, radius: float,
                 cost_alpha: float, cost_beta: float
                 ) -> Optional[tuple[tuple[float, float], tuple[float, float]]]:
        """
        Return ((alpha, beta) at the min, (alpha, beta) at the max), None if no conflict.

        An unbounded (stationary) piece sits at its start: its displacement is zero.
        """
        values = np.concatenate([piece_i.start - piece_j.start, piece_i.displacement,
                                 piece_j.displacement, piece_i.root.ravel(),
                                 piece_j.root.ravel(), [radius, cost_alpha, cost_beta]])
        if not self.run(values):
            return None
        return ((unit_fraction(self.alphas[0].value), unit_fraction(self.betas[0].value)),
                (unit_fraction(self.alphas[1].value), unit_fraction(self.betas[1].value)))


@functools.cache
def _pair_problem() -> _PairProblem:
    """Return the process's :class:`_PairProblem`, built on first use (one per process)."""
    return _PairProblem()


def _solve(problem: cp.Problem) -> Optional[bool]:
    """
    Solve with Clarabel: True if optimal, False if infeasible, None if unreliable.

    ``warm_start=False``: cvxpy would otherwise reuse the previous Clarabel solver object
    through ``update``, which makes the last digits depend on the order of the solves (and
    so differ between ``jobs = 1`` and ``jobs > 1``). Solver failures and inaccurate
    statuses return None (the caller's rescue path decides).
    """
    try:
        problem.solve(solver=cp.CLARABEL, warm_start=False)
    except cp.error.SolverError:
        return None
    if problem.status == cp.OPTIMAL:
        return True
    if problem.status == cp.INFEASIBLE:
        return False
    return None


def unit_fraction(value: object) -> float:
    """Clip a solver's alpha or beta to [0, 1] (it may overshoot by the tolerance)."""
    return min(max(float(np.asarray(value)), 0.0), 1.0)


def piece_pair_window(piece_i: TubePiece, piece_j: TubePiece,
                      safety_distance: float) -> Optional[Interval]:
    """
    Exact forbidden interval of ``Delta = start_j - start_i`` for one piece pair.

    Replaces the alpha grid of eqs. 20-31 and the timing (34)-(35) by two SOCPs over the
    convex conflict set (docs/windows.md, paper-notes 3): min and max of ``t_i - t_j``.
    Returns the open interval ``(min, max)`` or None when the pieces never conflict. No
    pre-check is applied here (:func:`~skidsync_ros.core.offline.windows.fleet.pair_windows`
    applies it).

    Dwell pieces with an infinite time bound do not move, so their time is free within its
    bound and only the other piece's time matters:

    - one unbounded (stationary) piece, say i, and a bounded piece j: the SOCPs give the
      range ``[tj_lo, tj_hi]`` of j's conflicting times (alpha irrelevant, its cost 0), and
      the window is ``(t_start_i - tj_hi, t_end_i - tj_lo)``, half-infinite;
    - two unbounded pieces: a static distance check (costs 0, a feasibility problem); the
      window is ``(t_start_i - t_end_j, t_end_i - t_start_j)``.

    A dwell piece with finite times (start == end) needs no special case.
    """
    return exact_window(prepare_piece(piece_i), prepare_piece(piece_j), safety_distance)


def exact_window(piece_i: PreparedPiece, piece_j: PreparedPiece,
                 safety_distance: float) -> Optional[Interval]:
    """:func:`piece_pair_window` on prepared pieces."""
    radius = conflict_threshold(piece_i, piece_j, safety_distance)
    problem = _pair_problem()

    def extremes(cost_alpha: float, cost_beta: float) -> Optional[tuple[float, float]]:
        found = problem.extremes(piece_i, piece_j, radius, cost_alpha, cost_beta)
        if found is None:
            return None
        (alpha_lo, beta_lo), (alpha_hi, beta_hi) = found
        return (alpha_lo * cost_alpha + beta_lo * cost_beta,
                alpha_hi * cost_alpha + beta_hi * cost_beta)

    return window_of_times(piece_i, piece_j, extremes)
