"""
Tests of the covered-pair skip of the exact windows method (core/offline/windows/).

The skip rests on a closed-form outer interval per piece pair. These tests check that:

- the closed-form extremes over a disc-and-box set equal an independent cvxpy solution
  and bound a brute-force grid of the set;
- the outer interval of a piece pair contains its exact window (SOCPs), for random shapes,
  margins and dwell pieces;
- the skip returns exactly the union that solving every piece pair returns, with fewer
  solver calls.
"""

from __future__ import annotations

import math

import cvxpy as cp
import numpy as np
import pytest

from skidsync_ros.core.offline import windows as wmod
from skidsync_ros.core.offline.windows import fleet as fleet_module, outer as outer_module
from skidsync_ros.core.offline.windows import pieces as pieces_module
from skidsync_ros.core.common.trajectory import TimedTrajectory, TubePiece, world_shape
from skidsync_ros.core.offline.windows import (fleet_windows, pair_windows, piece_pair_window,
                                               solved_piece_pairs)

SPEED = 0.2
Q_XY = np.diag([0.20 ** 2, 0.30 ** 2])
SAFETY = 2.0 * math.hypot(0.25, 0.35)


def split_pieces(waypoints: list[tuple[float, float]], parts: int,
                 dwell: bool = True) -> list[TubePiece]:
    """Constant-shape pieces, each segment cut into ``parts`` short pieces, plus dwells."""
    trajectory = TimedTrajectory.from_waypoints(np.asarray(waypoints, dtype=float), SPEED)
    pieces = []
    for k in range(trajectory.segment_count):
        shape = world_shape(Q_XY, float(trajectory.headings[k]))
        t0, t1 = float(trajectory.times[k]), float(trajectory.times[k + 1])
        a, b = trajectory.waypoints[k], trajectory.waypoints[k + 1]
        for m in range(parts):
            s0, s1 = m / parts, (m + 1) / parts
            pieces.append(TubePiece(a + s0 * (b - a), a + s1 * (b - a), t0 + s0 * (t1 - t0),
                                    t0 + s1 * (t1 - t0), shape, 0.03, k))
    if dwell:
        first, last = trajectory.waypoints[0], trajectory.waypoints[-1]
        pieces.insert(0, TubePiece(first, first, -math.inf, 0.0, pieces[0].shape, 0.0, -1))
        pieces.append(TubePiece(last, last, trajectory.duration, math.inf, pieces[-1].shape,
                                0.05, trajectory.segment_count - 1))
    return pieces


def cvxpy_disc_extremes(offset: np.ndarray, dir_i: np.ndarray, dir_j: np.ndarray,
                        radius: float, cost: np.ndarray) -> tuple[float, float] | None:
    """Solve the same two-variable problem through cvxpy and Clarabel (the reference)."""
    z = cp.Variable(2)
    constraints = [z >= 0, z <= 1,
                   cp.norm(offset + z[0] * dir_i - z[1] * dir_j, 2) <= radius]
    low = cp.Problem(cp.Minimize(cost @ z), constraints)
    low.solve(solver=cp.CLARABEL)
    if low.status == cp.INFEASIBLE:
        return None
    high = cp.Problem(cp.Maximize(cost @ z), constraints)
    high.solve(solver=cp.CLARABEL)
    return float(low.value), float(high.value)


def random_disc_case(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                        float, np.ndarray]:
    """Draw a random disc-and-box problem, one in three with a singular M."""
    offset = rng.uniform(-3.0, 3.0, 2)
    dir_i = rng.uniform(-3.0, 3.0, 2)
    kind = rng.integers(3)
    if kind == 0:
        dir_j = rng.uniform(-3.0, 3.0, 2)
    elif kind == 1:     # parallel pieces: M singular
        dir_j = rng.uniform(-2.0, 2.0) * dir_i
    else:               # a stationary piece: a zero column
        dir_j = np.zeros(2)
    cost = rng.uniform(-10.0, 10.0, 2)
    return offset, dir_i, dir_j, float(rng.uniform(0.3, 3.0)), cost


def test_disc_extremes_match_cvxpy_and_bound_a_grid() -> None:
    rng = np.random.default_rng(7)
    grid = np.linspace(0.0, 1.0, 161)
    alpha, beta = (g.ravel() for g in np.meshgrid(grid, grid))
    feasible_cases = 0
    for _ in range(150):
        offset, dir_i, dir_j, radius, cost = random_disc_case(rng)
        found = outer_module._disc_extremes(offset, dir_i, dir_j, radius, (cost[0], cost[1]))
        # The closed form pads the radius (OUTER_PAD); the reference solves the padded set.
        padded = radius * (1.0 + wmod.OUTER_PAD) + wmod.OUTER_PAD
        reference = cvxpy_disc_extremes(offset, dir_i, dir_j, padded, cost)
        gaps = (offset[:, None] + dir_i[:, None] * alpha - dir_j[:, None] * beta)
        inside = np.hypot(gaps[0], gaps[1]) <= radius
        if reference is None:
            assert found is None or found[1] - found[0] < 1e-6
            assert not inside.any()
            continue
        feasible_cases += 1
        assert found is not None
        assert found[0] == pytest.approx(reference[0], abs=1e-6)
        assert found[1] == pytest.approx(reference[1], abs=1e-6)
        if inside.any():
            values = cost[0] * alpha[inside] + cost[1] * beta[inside]
            assert found[0] <= values.min() + 1e-9
            assert found[1] >= values.max() - 1e-9
    assert feasible_cases > 50


def random_piece(rng: np.random.Generator, dwell: str = '') -> TubePiece:
    """Draw a random piece: random PSD shape (one in six singular), margin and timing."""
    factor = rng.uniform(-0.3, 0.3, (2, 2))
    shape = factor @ factor.T
    if rng.integers(6) == 0:
        vector = rng.uniform(-0.4, 0.4, 2)
        shape = np.outer(vector, vector)
    margin = float(rng.uniform(0.0, 0.1))
    start = rng.uniform(-2.0, 2.0, 2)
    if dwell == 'start':
        return TubePiece(start, start.copy(), -math.inf, float(rng.uniform(-5, 5)), shape,
                         margin, -1)
    if dwell == 'goal':
        return TubePiece(start, start.copy(), float(rng.uniform(-5, 5)), math.inf, shape,
                         margin, 3)
    end = start + rng.uniform(-3.0, 3.0, 2)
    t0 = float(rng.uniform(-10.0, 10.0))
    return TubePiece(start, end, t0, t0 + float(rng.uniform(0.5, 20.0)), shape, margin, 0)


@pytest.mark.parametrize('kinds', [('', ''), ('start', ''), ('', 'goal'), ('goal', 'start')])
def test_outer_interval_contains_the_exact_window(kinds: tuple[str, str]) -> None:
    rng = np.random.default_rng(11)
    conflicts = 0
    for _ in range(80):
        piece_i, piece_j = random_piece(rng, kinds[0]), random_piece(rng, kinds[1])
        window = piece_pair_window(piece_i, piece_j, SAFETY)
        outer = outer_module.outer_window(pieces_module.prepare_piece(piece_i),
                                          pieces_module.prepare_piece(piece_j), SAFETY)
        if window is None:
            continue
        conflicts += 1
        assert outer is not None
        assert outer[0] <= window[0] + 1e-7 and window[1] <= outer[1] + 1e-7
    assert conflicts > 10


@pytest.mark.parametrize('paths', [
    ([(0, 0), (20, 0)], [(10, -10), (10, 10)]),                       # perpendicular
    ([(0, 0), (20, 0)], [(0, 1), (20, 1)]),                           # parallel, 1 m apart
    ([(0, 0), (20, 0), (20, 16)], [(10, -5), (10, 2), (30, 12)]),     # two crossings, a gap
    ([(0, 0), (20, 0)], [(20, 0.3), (0, 0.3)]),                       # head-on
])
def test_skip_gives_the_same_union_with_fewer_solves(paths: tuple[list, list]) -> None:
    pieces_i, pieces_j = split_pieces(paths[0], 8), split_pieces(paths[1], 8)
    skipped = pair_windows(pieces_i, pieces_j, SAFETY)
    every = pair_windows(pieces_i, pieces_j, SAFETY, skip_covered=False)
    assert skipped == every and every
    solved = solved_piece_pairs(pieces_i, pieces_j, SAFETY)
    assert solved < solved_piece_pairs(pieces_i, pieces_j, SAFETY, skip_covered=False)


def test_skip_keeps_the_gap_between_two_crossings() -> None:
    pieces_i = split_pieces([(0, 0), (20, 0), (20, 16)], 8)
    pieces_j = split_pieces([(10, -5), (10, 2), (30, 12)], 8)
    assert len(pair_windows(pieces_i, pieces_j, SAFETY)) == 2


def test_skip_on_a_random_fleet_is_exact() -> None:
    rng = np.random.default_rng(5)
    fleet = {}
    for k in range(3):
        points = [rng.uniform(0.0, 10.0, 2)]
        while len(points) < 6:
            step = rng.uniform(-3.0, 3.0, 2)
            points.append(np.clip(points[-1] + step, 0.0, 10.0))
        fleet[f'r{k}'] = split_pieces([tuple(p) for p in points], 3)
    assert fleet_windows(fleet, SAFETY) == fleet_windows(fleet, SAFETY, skip_covered=False)


def test_uncovered_length() -> None:
    union = [(-math.inf, -5.0), (0.0, 2.0), (3.0, 4.0)]
    assert fleet_module._uncovered_length((1.0, 1.5), union) == 0.0
    assert fleet_module._uncovered_length((1.0, 3.5), union) == pytest.approx(1.0)
    assert fleet_module._uncovered_length((-6.0, 5.0), union) == pytest.approx(5.0 + 1.0 + 1.0)
    assert fleet_module._uncovered_length((1.0, math.inf), union) == math.inf
    assert fleet_module._uncovered_length((-1.0, 1.0), []) == pytest.approx(2.0)
    covered = fleet_module._covered
    assert covered((0.5, 1.5), union) and not covered((1.5, 3.5), union)
