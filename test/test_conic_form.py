"""
The direct SOCP path (``ConicForm``, exact.py) against cvxpy's own, bit for bit.

``solver='direct'`` applies the parameters to cvxpy's compiled conic data itself and calls
Clarabel; ``solver='cvxpy'`` is ``problem.solve`` (the reference). They must give the same
data, the same solutions and hence the same windows to the last bit, on seeded random
piece pairs and on adversarial ones (near-tangent sets found by bisection, zero-length and
stationary pieces, parallel and collinear segments). A brute force over a grid of the
fractions (alpha, beta), with membership in the Minkowski sum by support functions, checks
the windows themselves on small cases.
"""

from __future__ import annotations

import math
from typing import Optional

import cvxpy as cp
import numpy as np
import pytest

from skidsync_ros.core.common.trajectory import TubePiece
from skidsync_ros.core.offline.windows import exact as exact_module
from skidsync_ros.core.offline.windows.exact import (ConicForm, exact_window,
                                                     piece_pair_window, windows_solver)
from skidsync_ros.core.offline.windows.paper import paper_pair_window
from skidsync_ros.core.offline.windows.pieces import prepare_piece
from skidsync_ros.core.offline.windows.fleet import fleet_windows

SAFETY = 0.86


def random_shape(rng: np.random.Generator, scale: float = 0.3) -> np.ndarray:
    """Return a random PSD 2 x 2 shape (sometimes singular)."""
    factor = rng.normal(0.0, scale, (2, 2))
    if rng.random() < 0.1:
        factor[:, 1] = 0.0          # rank one: a flat ellipse
    return factor @ factor.T


def random_piece(rng: np.random.Generator, segment: int = 0) -> TubePiece:
    """Return a random bounded piece near the origin, 0-4 m long, within 0-30 s."""
    start = rng.uniform(-3.0, 3.0, 2)
    end = start + rng.normal(0.0, 1.5, 2)
    t0 = float(rng.uniform(0.0, 20.0))
    return TubePiece(start, end, t0, t0 + float(rng.uniform(0.5, 10.0)), random_shape(rng),
                     float(rng.uniform(0.0, 0.05)), segment)


def both(piece_i: TubePiece, piece_j: TubePiece,
         safety: float = SAFETY) -> tuple[Optional[tuple[float, float]],
                                          Optional[tuple[float, float]]]:
    """Return the window by the direct path and by cvxpy's."""
    return (piece_pair_window(piece_i, piece_j, safety, 'direct'),
            piece_pair_window(piece_i, piece_j, safety, 'cvxpy'))


def test_conic_data_equals_cvxpy_bit_for_bit() -> None:
    """The data handed to Clarabel equals cvxpy's ``apply_parameters``, signs of zero too."""
    problem = exact_module._pair_problem()
    rng = np.random.default_rng(11)
    for target in (problem.problem, problem.distance):
        form = ConicForm(target, problem.values, np.ones(problem.values.size))
        program = target.get_problem_data(cp.CLARABEL)[0][cp.settings.PARAM_PROB]
        for trial in range(60):
            values = rng.normal(0.0, 2.0, problem.values.size)
            if trial % 3 == 0:
                values[2:6] = 0.0           # stationary pieces
            if trial % 4 == 0:
                values[15:17] = 0.0         # a feasibility problem
            q, d, matrix, offset = form.data(values)
            want_q, want_d, want_a, want_b = program.apply_parameters(
                {problem.values.id: values})
            want_a = -want_a
            for mine, theirs in ((q, want_q), (matrix.data, want_a.data), (offset, want_b)):
                assert np.array_equal(mine, theirs)
                assert np.array_equal(np.signbit(mine), np.signbit(theirs))
            assert np.array_equal(matrix.indices, want_a.indices)
            assert np.array_equal(matrix.indptr, want_a.indptr)
            assert matrix.shape == want_a.shape and d == want_d


def test_stacked_problem_solutions_and_distances_are_identical() -> None:
    """run() on both paths: same verdict, same loaded values, same distance value."""
    problem = exact_module._pair_problem()
    rng = np.random.default_rng(12)
    verdicts = set()
    for _ in range(80):
        piece_i, piece_j = prepare_piece(random_piece(rng)), prepare_piece(random_piece(rng))
        values = np.concatenate([piece_i.start - piece_j.start, piece_i.displacement,
                                 piece_j.displacement, piece_i.root.ravel(),
                                 piece_j.root.ravel(), [SAFETY, 3.0, -2.0]])
        found = []
        for solver in exact_module.SOLVERS:
            verdict = problem.run(values, solver)
            loaded = [float(v.value) for v in problem.alphas[:2] + problem.betas[:2]] \
                if verdict else []
            found.append((verdict, loaded))
        assert found[0] == found[1]
        verdicts.add(found[0][0])
        status, distance = problem._solve_direct(values, True)
        problem.values.value = values
        assert status and problem.distance.solve(solver=cp.CLARABEL,
                                                 warm_start=False) == distance
    assert verdicts == {True, False}


def test_random_piece_pairs_give_identical_windows() -> None:
    rng = np.random.default_rng(13)
    conflicts = 0
    for _ in range(150):
        direct, reference = both(random_piece(rng), random_piece(rng))
        assert direct == reference
        conflicts += direct is not None
    assert 20 < conflicts < 150     # both kinds of answer are exercised


def _disc(centre: tuple[float, float], radius: float, direction: tuple[float, float],
          length: float, t0: float = 0.0, duration: float = 10.0) -> TubePiece:
    start = np.asarray(centre, float)
    end = start + length * np.asarray(direction, float)
    return TubePiece(start, end, t0, t0 + duration, radius ** 2 * np.eye(2), 0.0, 0)


@pytest.mark.parametrize('excess', [-1e-5, -1e-9, 0.0, 1e-9, 1e-6, 1e-5])
def test_parallel_discs_at_the_tangent(excess: float) -> None:
    """Discs of radius 0.2 on parallel lines, their gap the threshold plus ``excess``."""
    lateral = SAFETY + 0.4 + excess
    piece_i = _disc((0.0, 0.0), 0.2, (1.0, 0.0), 3.0)
    piece_j = _disc((0.5, lateral), 0.2, (1.0, 0.0), 3.0, t0=2.0)
    direct, reference = both(piece_i, piece_j)
    assert direct == reference
    # The near-tangent rescue may forbid within RESCUE_SLACK (1e-6 m) beyond the threshold.
    if excess > 2.0 * exact_module.RESCUE_SLACK:
        assert direct is None
    if excess < -2.0 * exact_module.RESCUE_SLACK:
        assert direct is not None


def _near_tangent_shift(piece_i: TubePiece, piece_j: TubePiece,
                        normal: np.ndarray) -> float:
    """Bisection for the shift of piece j along ``normal`` where the sets just touch."""
    low, high = 0.0, 20.0
    for _ in range(60):
        middle = 0.5 * (low + high)
        moved = TubePiece(piece_j.start + middle * normal, piece_j.end + middle * normal,
                          piece_j.t_start, piece_j.t_end, piece_j.shape, piece_j.margin, 0)
        if piece_pair_window(piece_i, moved, SAFETY, 'cvxpy') is None:
            high = middle
        else:
            low = middle
    return 0.5 * (low + high)


def test_near_tangent_random_pairs_found_by_bisection() -> None:
    """Move random pairs apart to the verdict's switch, then probe either side of it."""
    rng = np.random.default_rng(14)
    for _ in range(6):
        piece_i, piece_j = random_piece(rng), random_piece(rng)
        angle = rng.uniform(0.0, 2.0 * math.pi)
        normal = np.array([math.cos(angle), math.sin(angle)])
        shift = _near_tangent_shift(piece_i, piece_j, normal)
        for delta in (-1e-7, -1e-10, 0.0, 1e-10, 1e-7):
            moved = TubePiece(piece_j.start + (shift + delta) * normal,
                              piece_j.end + (shift + delta) * normal, piece_j.t_start,
                              piece_j.t_end, piece_j.shape, piece_j.margin, 0)
            direct, reference = both(piece_i, moved)
            assert direct == reference


def test_zero_length_stationary_and_collinear_pieces() -> None:
    shape = np.diag([0.04, 0.01])
    cases = [
        # a bounded piece of zero length (a dwell with finite times) against a crossing one
        (TubePiece((1.0, 0.0), (1.0, 0.0), 5.0, 9.0, shape, 0.0, 0),
         TubePiece((0.0, -2.0), (0.0, 3.0), 0.0, 20.0, shape, 0.01, 0)),
        # both of zero length, just within and just beyond the threshold
        (TubePiece((0.0, 0.0), (0.0, 0.0), 0.0, 1.0, shape, 0.0, 0),
         TubePiece((SAFETY + 0.39, 0.0), (SAFETY + 0.39, 0.0), 0.0, 1.0, shape, 0.0, 0)),
        (TubePiece((0.0, 0.0), (0.0, 0.0), 0.0, 1.0, shape, 0.0, 0),
         TubePiece((SAFETY + 0.41, 0.0), (SAFETY + 0.41, 0.0), 0.0, 1.0, shape, 0.0, 0)),
        # unbounded dwell pieces (half-infinite and static windows)
        (TubePiece((0.0, 0.0), (0.0, 0.0), -math.inf, 0.0, shape, 0.0, 0),
         TubePiece((-2.0, 0.5), (2.0, 0.5), 3.0, 23.0, shape, 0.0, 0)),
        (TubePiece((0.0, 0.0), (0.0, 0.0), 30.0, math.inf, shape, 0.0, 0),
         TubePiece((0.3, 0.2), (0.3, 0.2), -math.inf, 0.0, shape, 0.0, 0)),
        # collinear, same and opposite directions, overlapping
        (TubePiece((0.0, 0.0), (4.0, 0.0), 0.0, 20.0, shape, 0.0, 0),
         TubePiece((2.0, 0.0), (6.0, 0.0), 0.0, 20.0, shape, 0.0, 0)),
        (TubePiece((0.0, 0.0), (4.0, 0.0), 0.0, 20.0, shape, 0.0, 0),
         TubePiece((6.0, 0.0), (2.0, 0.0), 0.0, 20.0, shape, 0.0, 0)),
        # a zero shape (a point robot's tube) on parallel lines
        (TubePiece((0.0, 0.0), (4.0, 0.0), 0.0, 20.0, np.zeros((2, 2)), 0.0, 0),
         TubePiece((0.0, SAFETY - 1e-9), (4.0, SAFETY - 1e-9), 0.0, 20.0, np.zeros((2, 2)),
                   0.0, 0)),
    ]
    answers = []
    for piece_i, piece_j in cases:
        direct, reference = both(piece_i, piece_j)
        assert direct == reference
        answers.append(direct)
    assert answers[1] is not None and answers[2] is None
    assert answers[3] is not None and answers[3][0] == -math.inf


def test_paper_method_identical_on_both_paths() -> None:
    """The paper's slice problem shares the machinery (StackedProblem.run)."""
    rng = np.random.default_rng(15)
    for _ in range(5):
        piece_i, piece_j = random_piece(rng), random_piece(rng)
        direct = paper_pair_window(piece_i, piece_j, SAFETY, 0.1, 0.2)
        with windows_solver('cvxpy'):
            reference = paper_pair_window(piece_i, piece_j, SAFETY, 0.1, 0.2)
        assert direct == reference


def test_fleet_windows_identical_on_both_paths() -> None:
    rng = np.random.default_rng(16)
    fleet = {f'r{k}': [random_piece(rng, s) for s in range(4)] for k in range(4)}
    direct = fleet_windows(fleet, SAFETY)
    with windows_solver('cvxpy'):
        reference = fleet_windows(fleet, SAFETY)
    assert direct == reference and any(direct.values())


def test_an_unknown_compiled_form_falls_back_to_cvxpy(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Another cvxpy's internals: the direct path warns once and solves through cvxpy."""
    rng = np.random.default_rng(18)
    pairs = [(random_piece(rng), random_piece(rng)) for _ in range(10)]
    expected = [piece_pair_window(p, q, SAFETY, 'cvxpy') for p, q in pairs]

    def unknown(*args: object) -> None:
        raise AttributeError('no reduced_A')

    monkeypatch.setattr(ConicForm, '__init__', unknown)
    fresh = exact_module._PairProblem()
    monkeypatch.setattr(exact_module, '_pair_problem', lambda: fresh)
    with pytest.warns(RuntimeWarning, match='direct SOCP path is not available'):
        found = [piece_pair_window(p, q, SAFETY, 'direct') for p, q in pairs]
    assert found == expected and any(window is not None for window in found)


def test_windows_solver_restores_and_refuses() -> None:
    with windows_solver('cvxpy'):
        assert exact_module.check_solver(None) == 'cvxpy'
    assert exact_module.check_solver(None) == 'direct'
    with pytest.raises(Exception, match='unknown SOCP solver path'):
        with windows_solver('mosek'):
            pass


# --------------------------------------------------------------------------- brute force

NORMALS = np.array([[math.cos(a), math.sin(a)]
                    for a in np.linspace(0.0, 2.0 * math.pi, 720, endpoint=False)])


def brute_window(piece_i: TubePiece, piece_j: TubePiece, radius: float, scale: float,
                 grid: int = 161) -> Optional[tuple[float, float]]:
    """
    Extremes of ``t_i - t_j`` over a grid of (alpha, beta) in a sampled conflict set.

    The gap of centres must lie in ``E_i + E_j + ball(radius)``: ``n @ gap`` at most the
    sum of the support functions ``sqrt(n' W n)`` plus ``radius`` for every sampled normal.
    With ``scale = 1`` the sampled set contains the true one; with
    ``scale = cos(pi / 720)`` (half the angle between normals) it lies inside it.
    """
    support = scale * (np.sqrt(np.einsum('ki,ij,kj->k', NORMALS, piece_i.shape, NORMALS))
                       + np.sqrt(np.einsum('ki,ij,kj->k', NORMALS, piece_j.shape, NORMALS))
                       + radius)
    fractions = np.linspace(0.0, 1.0, grid)
    alpha, beta = np.meshgrid(fractions, fractions, indexing='ij')
    gap = (np.asarray(piece_i.start)[None, None] + alpha[..., None] * (
        np.asarray(piece_i.end) - np.asarray(piece_i.start))[None, None]
        - np.asarray(piece_j.start)[None, None] - beta[..., None] * (
        np.asarray(piece_j.end) - np.asarray(piece_j.start))[None, None])
    inside = np.all(gap @ NORMALS.T <= support, axis=-1)
    if not inside.any():
        return None
    delta = (piece_i.t_start + alpha * (piece_i.t_end - piece_i.t_start)
             - piece_j.t_start - beta * (piece_j.t_end - piece_j.t_start))
    return float(delta[inside].min()), float(delta[inside].max())


def test_direct_windows_against_brute_force() -> None:
    """Inner grid window inside the exact one; the outer grid reaches it within a step."""
    rng = np.random.default_rng(17)
    compared = 0
    for _ in range(40):
        piece_i, piece_j = random_piece(rng), random_piece(rng)
        radius = SAFETY + piece_i.margin + piece_j.margin
        window = exact_window(prepare_piece(piece_i), prepare_piece(piece_j), SAFETY,
                              'direct')
        inner = brute_window(piece_i, piece_j, radius, math.cos(math.pi / 720.0))
        outer = brute_window(piece_i, piece_j, radius, 1.0)
        # One grid step of both fractions moves Delta by at most this much.
        step = ((piece_i.t_end - piece_i.t_start) + (piece_j.t_end - piece_j.t_start)) / 160
        if window is None:
            assert inner is None
            continue
        compared += 1
        assert outer is not None
        assert outer[0] <= window[0] + step + 1e-6 and outer[1] >= window[1] - step - 1e-6
        if inner is not None:
            assert inner[0] >= window[0] - 1e-6 and inner[1] <= window[1] + 1e-6
    assert compared >= 10


#: A piece pair's parameter vector (float.hex) on which Clarabel stalls (AlmostSolved at
#: the threshold) although the conflict set has an interior: piece j is stationary (no
#: displacement: its fraction is free and costs nothing), the cost is on alpha alone. It
#: came from bench_route_certification.py's fleets (seed 0, 50 grants), where the first
#: rescue re-solved the same problem and exact_window raised RuntimeError.
STALLED = ['0x1.01620e0c4f140p-1', '0x1.1e2deaca58500p+0', '-0x1.cbe53e2f83120p-1',
           '0x1.0a52a5502abc0p+0', '0x0.0p+0', '0x0.0p+0', '0x1.c05262077ad23p-3',
           '-0x1.499f325fa363dp-9', '-0x1.499f325fa363dp-9', '0x1.c24f055b72ee8p-3',
           '0x1.356591d7511dap-3', '0x1.cd3116d0933bep-10', '0x1.cd3116d0933bep-10',
           '0x1.34f83963e31e0p-3', '0x1.70c04cbdc4b30p+0', '0x1.0000000000000p+0', '0x0.0p+0']


@pytest.mark.parametrize('solver', ['direct', 'cvxpy'])
def test_a_stall_with_an_interior_is_rescued_and_matches_brute_force(solver: str) -> None:
    """The second rescue (threshold + RESCUE_SLACK) solves it; the range is the grid's."""
    values = np.array([float.fromhex(text) for text in STALLED])
    problem = exact_module._pair_problem()
    form = problem._conic_forms()
    assert form is not None
    assert form[0].solve(values)[0] == 'AlmostSolved'    # the stall this test is about
    assert problem.run(values, solver)
    low = exact_module.unit_fraction(problem.alphas[0].value)
    high = exact_module.unit_fraction(problem.alphas[1].value)
    # Brute force: the fractions alpha at which the centre gap lies in the Minkowski sum
    # of both ellipses and the threshold ball (support functions on 4096 directions).
    offset, direction = values[0:2], values[2:4]
    root_i, root_j = values[6:10].reshape(2, 2), values[10:14].reshape(2, 2)
    angles = np.linspace(0.0, 2.0 * math.pi, 4096, endpoint=False)
    normals = np.column_stack([np.cos(angles), np.sin(angles)])
    reach = (np.linalg.norm(normals @ root_i, axis=1) + np.linalg.norm(normals @ root_j, axis=1)
             + values[14])
    fractions = np.linspace(0.0, 1.0, 4001)
    gaps = offset[None, :] + fractions[:, None] * direction[None, :]
    inside = fractions[np.all(gaps @ normals.T <= reach[None, :], axis=1)]
    assert inside.size and 0.0 < high < 1.0
    assert abs(low - inside.min()) <= 3e-4 and abs(high - inside.max()) <= 3e-4
