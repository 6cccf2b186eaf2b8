"""
Tests of the forbidden departure windows (paper eqs. 16-36, paper-notes 3).

Three independent references check :mod:`skidsync_ros.core.offline.windows`:

- the known answers of docs/test-vectors.md (computed outside the project);
- a brute-force sweep over offsets that measures the true distance between the two position
  sets at sampled common times, through the ellipses' support functions (no optimisation,
  no TubePiece code, its own rotation of the tube shape);
- the paper's alpha-grid method against the exact SOCP method.
"""

from __future__ import annotations

import math
import multiprocessing
from typing import Optional

import numpy as np
import pytest

from skidsync_ros.core.offline import windows as wmod
from skidsync_ros.core.offline.windows import exact as exact_module, fleet as fleet_module
from skidsync_ros.core.offline.windows.pieces import (check_safety_distance,
                                                      conflict_threshold, prepare_piece,
                                                      window_of_times)
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.common.trajectory import TimedTrajectory, TubePiece, world_shape
from skidsync_ros.core.common.intervals import (interval_hull, interval_union,
                                                negate_intervals)
from skidsync_ros.core.offline.windows import (candidate_piece_pairs, fleet_windows,
                                               MERGE_TOLERANCE, pair_windows,
                                               paper_pair_window, piece_pair_window,
                                               pieces_may_conflict, segment_distance,
                                               union_distance, windows_matrices)

Interval = tuple[float, float]

SPEED = 0.2
Q_XY = np.diag([0.20 ** 2, 0.30 ** 2])
SAFETY = 2.0 * math.hypot(0.25, 0.35)
VECTOR_TOLERANCE = 2e-3     # test-vectors.md: 3 decimals, solver tolerance about 1e-3 s
SOLVER_TOLERANCE = 1e-5     # two independent SOCP solutions of the same quantity, seconds


def make_pieces(waypoints: list[tuple[float, float]], speed: float = SPEED,
                margin: float = 0.0, dwell: bool = False,
                segment_shape: np.ndarray = Q_XY,
                heading_sign: float = 1.0) -> list[TubePiece]:
    """
    One tube piece per segment (constant shape), optionally with the two dwell pieces.

    ``heading_sign = -1`` deliberately uses the wrong (transposed) rotation.
    """
    trajectory = TimedTrajectory.from_waypoints(np.asarray(waypoints, dtype=float), speed)
    shapes = [world_shape(segment_shape, heading_sign * h) for h in trajectory.headings]
    pieces = [TubePiece(trajectory.waypoints[k], trajectory.waypoints[k + 1],
                        float(trajectory.times[k]), float(trajectory.times[k + 1]),
                        shapes[k], margin, k) for k in range(trajectory.segment_count)]
    if dwell:
        first, last = trajectory.waypoints[0], trajectory.waypoints[-1]
        pieces.insert(0, TubePiece(first, first, -math.inf, 0.0, shapes[0], margin, -1))
        pieces.append(TubePiece(last, last, trajectory.duration, math.inf, shapes[-1], margin,
                                trajectory.segment_count - 1))
    return pieces


# --------------------------------------------------------------------------- known answers

VECTORS: dict[str, tuple[list[tuple[float, float]], list[tuple[float, float]],
                         list[Interval]]] = {
    'perpendicular': ([(0, 0), (20, 0)], [(10, -10), (10, 10)], [(-9.688, 9.688)]),
    'diagonal_45deg': ([(0, 0), (20, 0)], [(2, -8), (18, 8)], [(-13.579, 0.442)]),
    'shallow_10deg': ([(0, 0), (20, 0)], [(0, -1.7633), (20, 1.7633)], [(-7.106, 5.563)]),
    'parallel_1m_apart': ([(0, 0), (20, 0)], [(0, 1), (20, 1)], [(-4.632, 4.632)]),
    'head_on': ([(0, 0), (20, 0)], [(20, 0.3), (0, 0.3)], [(-100.0, 100.0)]),
    'no_conflict': ([(0, 0), (20, 0)], [(0, 5), (20, 5)], []),
    'two_crossings': ([(0, 0), (20, 0), (20, 16)], [(10, -5), (10, 2), (30, 12)],
                      [(15.312, 34.688), (36.315, 51.882)]),
}


@pytest.mark.parametrize('name', list(VECTORS))
def test_known_answers(name: str) -> None:
    first, second, expected = VECTORS[name]
    found = pair_windows(make_pieces(first), make_pieces(second), SAFETY)
    assert len(found) == len(expected), found
    for (lo, hi), (want_lo, want_hi) in zip(found, expected):
        assert lo == pytest.approx(want_lo, abs=VECTOR_TOLERANCE)
        assert hi == pytest.approx(want_hi, abs=VECTOR_TOLERANCE)


@pytest.mark.parametrize('name', list(VECTORS))
def test_antisymmetry_computed_independently(name: str) -> None:
    first, second, _ = VECTORS[name]
    forward = pair_windows(make_pieces(first), make_pieces(second), SAFETY)
    backward = pair_windows(make_pieces(second), make_pieces(first), SAFETY)
    assert len(backward) == len(forward)
    for (lo, hi), (want_lo, want_hi) in zip(backward, negate_intervals(forward)):
        assert lo == pytest.approx(want_lo, abs=SOLVER_TOLERANCE)
        assert hi == pytest.approx(want_hi, abs=SOLVER_TOLERANCE)


def test_union_lies_inside_hull_and_keeps_the_gap() -> None:
    first, second, _ = VECTORS['two_crossings']
    found = pair_windows(make_pieces(first), make_pieces(second), SAFETY)
    hull = interval_hull(found)
    assert hull is not None and len(found) == 2
    assert all(hull[0] <= lo < hi <= hull[1] for lo, hi in found)
    assert found[0][1] < found[1][0]            # the safe gap (34.688, 36.315) survives
    assert hull == (found[0][0], found[1][1])


# --------------------------------------------------------------------------- brute force

ANGLES = np.linspace(0.0, 2.0 * math.pi, 2048, endpoint=False)
NORMALS = np.column_stack([np.cos(ANGLES), np.sin(ANGLES)])
TIME_STEP = 0.01            # s: relative speed <= 0.5 m/s, so <= 2.5 mm of missed approach
OFFSET_STEP = 0.05          # s: the brute-force grid of offsets


class BruteRobot:
    """A robot's timeline built without TubePiece: waypoints, speed, shape, margin."""

    def __init__(self, waypoints: list[tuple[float, float]], speed: float = SPEED,
                 margin: float = 0.0, dwell: bool = False) -> None:
        points = np.asarray(waypoints, dtype=float)
        self.points = points
        lengths = np.linalg.norm(np.diff(points, axis=0), axis=1)
        self.times = np.concatenate([[0.0], np.cumsum(lengths) / speed])
        self.shapes = []
        for a, b in zip(points[:-1], points[1:]):
            heading = math.atan2(b[1] - a[1], b[0] - a[0])
            c, s = math.cos(heading), math.sin(heading)
            # The error is in the segment frame: world offset = R(heading) e (paper-notes 3).
            rot = np.array([[c, -s], [s, c]])
            self.shapes.append(rot @ Q_XY @ rot.T)
        self.margin = margin
        self.dwell = dwell

    def stretches(self) -> list[tuple[float, float, np.ndarray, np.ndarray, np.ndarray]]:
        """(t0, t1, p0, p1, shape): the centre moves linearly from p0 to p1."""
        items = [(self.times[k], self.times[k + 1], self.points[k], self.points[k + 1],
                  self.shapes[k]) for k in range(len(self.shapes))]
        if self.dwell:
            items.insert(0, (-math.inf, 0.0, self.points[0], self.points[0], self.shapes[0]))
            items.append((self.times[-1], math.inf, self.points[-1], self.points[-1],
                          self.shapes[-1]))
        return items


def _centres(t: np.ndarray, t0: float, t1: float, p0: np.ndarray,
             p1: np.ndarray) -> np.ndarray:
    if not math.isfinite(t1 - t0) or t1 == t0:
        return np.repeat(p0[None, :], len(t), axis=0)
    fraction = ((t - t0) / (t1 - t0))[:, None]
    return p0[None, :] + fraction * (p1 - p0)[None, :]


def _conflict_at_offset(first: BruteRobot, second: BruteRobot, offset: float) -> bool:
    """
    Tell whether the two position sets come within SAFETY at some sampled common time.

    Distance between ``c + E_i`` and ``E_j`` via support functions: the sets are within r
    iff ``max_n (n.c - sqrt(n' W_i n) - sqrt(n' W_j n)) <= r``. The maximand is smooth in
    the direction angle with second derivative below ||c|| + 0.6 < 3 m where it matters,
    so 2048 directions (a sample within 1.6e-3 rad of the maximiser) lose under 4e-6 m.
    """
    radius = SAFETY + first.margin + second.margin
    for t0_i, t1_i, a_i, b_i, w_i in first.stretches():
        for t0_j, t1_j, a_j, b_j, w_j in second.stretches():
            lo, hi = max(t0_i, t0_j + offset), min(t1_i, t1_j + offset)
            if lo > hi:
                continue
            if not (math.isfinite(lo) and math.isfinite(hi)):
                # Only two unbounded dwells overlap on an infinite range: both stationary.
                t = np.array([hi if math.isfinite(hi) else lo if math.isfinite(lo) else 0.0])
            else:
                t = np.linspace(lo, hi, max(2, int(math.ceil((hi - lo) / TIME_STEP)) + 1))
            rel = _centres(t, t0_i, t1_i, a_i, b_i) - _centres(t - offset, t0_j, t1_j, a_j, b_j)
            distance = np.linalg.norm(rel, axis=1)
            outer = math.sqrt(np.linalg.eigvalsh(w_i)[-1]) + math.sqrt(np.linalg.eigvalsh(w_j)[-1])
            inner = math.sqrt(np.linalg.eigvalsh(w_i)[0]) + math.sqrt(np.linalg.eigvalsh(w_j)[0])
            if np.any(distance <= radius + inner):      # the inscribed disks already meet
                return True
            near = rel[distance <= radius + outer]
            if len(near) == 0:
                continue
            h_i = np.sqrt(np.einsum('ki,ij,kj->k', NORMALS, w_i, NORMALS))
            h_j = np.sqrt(np.einsum('ki,ij,kj->k', NORMALS, w_j, NORMALS))
            gap = (near @ NORMALS.T - h_i[None, :] - h_j[None, :]).max(axis=1)
            if np.any(gap <= radius):
                return True
    return False


def brute_force_mismatches(first: BruteRobot, second: BruteRobot, windows: list[Interval],
                           offsets: np.ndarray, tolerance: float) -> list[float]:
    """Offsets where the brute force and the windows disagree by more than ``tolerance``."""
    bad = []
    for offset in offsets:
        forbidden = _conflict_at_offset(first, second, float(offset))
        near_window = any(lo - tolerance <= offset <= hi + tolerance for lo, hi in windows)
        deep_inside = any(lo + tolerance < offset < hi - tolerance for lo, hi in windows)
        if (forbidden and not near_window) or (deep_inside and not forbidden):
            bad.append(float(offset))
    return bad


def _sweep(windows: list[Interval], pad: float = 3.0,
           default: tuple[float, float] = (-30.0, 30.0)) -> np.ndarray:
    finite = [v for iv in windows for v in iv if math.isfinite(v)]
    lo = min(finite) - pad if finite else default[0]
    hi = max(finite) + pad if finite else default[1]
    return np.arange(lo, hi + OFFSET_STEP / 2, OFFSET_STEP)


BRUTE_CASES: dict[str, tuple[dict, dict]] = {
    'perpendicular': ({'waypoints': [(0, 0), (8, 0)]}, {'waypoints': [(4, -4), (4, 4)]}),
    'diagonal_45deg': ({'waypoints': [(0, 0), (8, 0)]}, {'waypoints': [(1, -3), (7, 3)]}),
    'shallow_10deg': ({'waypoints': [(0, 0), (8, 0)]},
                      {'waypoints': [(0, -0.7053), (8, 0.7053)]}),
    'parallel': ({'waypoints': [(0, 0), (6, 0)]}, {'waypoints': [(0, 1), (6, 1)]}),
    'head_on': ({'waypoints': [(0, 0), (6, 0)]}, {'waypoints': [(6, 0.3), (0, 0.3)]}),
    'no_conflict': ({'waypoints': [(0, 0), (6, 0)]}, {'waypoints': [(0, 2), (6, 2)]}),
    'polylines_margin_speeds': (
        {'waypoints': [(0, 0), (5, 3), (9, 1)], 'margin': 0.05},
        {'waypoints': [(2, 4), (6, -1), (7, 2)], 'speed': 0.3, 'margin': 0.02}),
}


@pytest.mark.parametrize('name', list(BRUTE_CASES))
def test_windows_match_brute_force(name: str) -> None:
    spec_i, spec_j = BRUTE_CASES[name]
    found = pair_windows(make_pieces(**spec_i), make_pieces(**spec_j), SAFETY)
    if name == 'no_conflict':
        assert found == []
    else:
        assert found
    first, second = BruteRobot(**spec_i), BruteRobot(**spec_j)
    assert brute_force_mismatches(first, second, found, _sweep(found), OFFSET_STEP) == []


def test_brute_force_detects_a_transposed_rotation() -> None:
    """The comparison can fail: windows from the printed (transposed) rotation disagree."""
    spec_i, spec_j = BRUTE_CASES['diagonal_45deg']
    wrong = pair_windows(make_pieces(**spec_i), make_pieces(**spec_j, heading_sign=-1.0),
                         SAFETY)
    right = pair_windows(make_pieces(**spec_i), make_pieces(**spec_j), SAFETY)
    assert union_distance(wrong, right) > 5 * OFFSET_STEP
    mismatches = brute_force_mismatches(BruteRobot(**spec_i), BruteRobot(**spec_j), wrong,
                                        _sweep(wrong), OFFSET_STEP)
    assert mismatches


# --------------------------------------------------------------------------- dwell pieces

def test_robot_parked_at_goal_on_a_path_gives_half_infinite_window() -> None:
    """
    Robot j ends at (4, 0) on robot i's path (at t_j = 20 s) and stays there forever.

    The parked piece alone: after a +y segment its tube has x semi-axis 0.3 m, robot i's
    0.2 m, so i is clear of it once ``x_i - 0.2 > 4 + 0.3 + SAFETY``, at
    ``t_i = 5.3602 / 0.2``. It conflicts with i's whole approach, so the window of the
    parked piece is ``(-inf, 26.801 - 20)``. The full union (arrival included, where the
    crossing reaches 9.688 as in the perpendicular case) is checked by brute force.
    """
    path_i, path_j = [(0, 0), (8, 0)], [(4, -4), (4, 0)]
    pieces_i, pieces_j = make_pieces(path_i, dwell=True), make_pieces(path_j, dwell=True)
    parked = piece_pair_window(pieces_i[1], pieces_j[-1], SAFETY)
    assert parked is not None and parked[0] == -math.inf
    assert parked[1] == pytest.approx((4 + 0.3 + SAFETY + 0.2) / SPEED - 20.0, abs=1e-4)
    found = pair_windows(pieces_i, pieces_j, SAFETY)
    assert found[0][0] == -math.inf
    hull = interval_hull(found)
    assert hull is not None and hull[1] == pytest.approx(9.688, abs=VECTOR_TOLERANCE)
    offsets = np.arange(-80.0, hull[1] + 20.0, OFFSET_STEP)
    assert brute_force_mismatches(BruteRobot(path_i, dwell=True),
                                  BruteRobot(path_j, dwell=True), found, offsets,
                                  OFFSET_STEP) == []


def test_robot_waiting_at_start_on_a_path_gives_window_to_plus_infinity() -> None:
    """Robot j waits at (4, 0) on i's path before departing: late j departures conflict."""
    path_i, path_j = [(0, 0), (8, 0)], [(4, 0), (4, 4)]
    found = pair_windows(make_pieces(path_i, dwell=True), make_pieces(path_j, dwell=True),
                         SAFETY)
    assert found[-1][1] == math.inf and math.isfinite(found[0][0])
    # While j waits (t_j <= 0) i reaches its tube at x_i = 4 - 0.3 - SAFETY - 0.2.
    assert found[0][0] <= (4 - 0.3 - SAFETY - 0.2) / SPEED + SOLVER_TOLERANCE
    offsets = np.arange(found[0][0] - 20.0, found[0][0] + 80.0, OFFSET_STEP)
    assert brute_force_mismatches(BruteRobot(path_i, dwell=True),
                                  BruteRobot(path_j, dwell=True), found, offsets,
                                  OFFSET_STEP) == []


def test_two_stationary_pieces() -> None:
    shape = world_shape(Q_XY, 0.0)
    waiting = TubePiece(np.array([0.0, 0.0]), np.array([0.0, 0.0]), -math.inf, 0.0, shape,
                        0.0, -1)
    parked = TubePiece(np.array([1.0, 0.0]), np.array([1.0, 0.0]), 30.0, math.inf, shape,
                       0.0, 3)
    # Centres 1 m apart, x semi-axes 0.2 each: gap 0.6 < SAFETY. Conflict while
    # t_i <= 0 and t_j >= 30, i.e. Delta = t_i - t_j <= -30.
    assert piece_pair_window(waiting, parked, SAFETY) == (-math.inf, -30.0)
    assert piece_pair_window(parked, waiting, SAFETY) == (30.0, math.inf)
    far = TubePiece(np.array([1.5, 0.0]), np.array([1.5, 0.0]), 30.0, math.inf, shape, 0.0, 3)
    assert piece_pair_window(waiting, far, SAFETY) is None       # gap 1.1 > SAFETY


def test_moving_piece_with_infinite_time_is_rejected() -> None:
    shape = world_shape(Q_XY, 0.0)
    bad = TubePiece(np.array([0.0, 0.0]), np.array([1.0, 0.0]), 0.0, math.inf, shape, 0.0, 0)
    good = make_pieces([(0, 0), (8, 0)])[0]
    with pytest.raises(InputError):
        piece_pair_window(bad, good, SAFETY)


# --------------------------------------------------------------------------- paper method

PAPER_CASES = ['perpendicular', 'diagonal_45deg', 'shallow_10deg', 'head_on',
               'polylines_margin_speeds']
PAPER_SAMPLING = 0.5        # s: a coarse grid keeps the reference method fast in tests


@pytest.mark.parametrize('name', PAPER_CASES)
def test_paper_method_agrees_within_its_grid(name: str) -> None:
    spec_i, spec_j = BRUTE_CASES[name]
    pieces_i, pieces_j = make_pieces(**spec_i), make_pieces(**spec_j)
    exact = pair_windows(pieces_i, pieces_j, SAFETY)
    paper = pair_windows(pieces_i, pieces_j, SAFETY, method='paper',
                         sampling_time=PAPER_SAMPLING, nominal_speed=SPEED)
    # Every alpha's interval is a slice of the exact convex set: paper is inside exact.
    for lo, hi in paper:
        assert any(e_lo - SOLVER_TOLERANCE <= lo and hi <= e_hi + SOLVER_TOLERANCE
                   for e_lo, e_hi in exact), (lo, hi, exact)
    # ...and misses at most one alpha step of time at an end. (Its union may also show
    # spurious gaps narrower than two steps, where consecutive alphas' intervals do not
    # overlap: the Hausdorff distance bounds those too.)
    step = max((p.t_end - p.t_start) / wmod.alpha_grid_size(p, PAPER_SAMPLING, SPEED)
               for p in pieces_i)
    assert paper
    assert union_distance(exact, paper) <= step + SOLVER_TOLERANCE


def test_paper_grid_size_is_eq_20() -> None:
    piece = make_pieces([(0, 0), (2.0, 0)])[0]
    assert wmod.alpha_grid_size(piece, 0.1, 0.2) == 100
    assert wmod.alpha_grid_size(piece, 0.3, 0.2) == 33
    short = make_pieces([(0, 0), (0.01, 0)])[0]
    assert wmod.alpha_grid_size(short, 0.1, 0.2) == 1


def test_paper_method_needs_sampling_time_and_speed() -> None:
    pieces = make_pieces([(0, 0), (8, 0)])
    with pytest.raises(InputError):
        pair_windows(pieces, pieces, SAFETY, method='paper')
    with pytest.raises(InputError):
        pair_windows(pieces, pieces, SAFETY, method='grid')
    with pytest.raises(InputError):
        pair_windows(pieces, pieces, -1.0)


def test_paper_method_on_dwell_uses_exact() -> None:
    pieces_i = make_pieces([(0, 0), (8, 0)], dwell=True)
    pieces_j = make_pieces([(4, -4), (4, 0)], dwell=True)
    parked = pieces_j[-1]
    exact = piece_pair_window(pieces_i[1], parked, SAFETY)
    assert exact is not None
    assert paper_pair_window(pieces_i[1], parked, SAFETY, 0.1, SPEED) == [exact]


# --------------------------------------------------------------------------- pruning

def test_pruning_is_conservative() -> None:
    """Random piece pairs: whenever the pre-check prunes, the SOCP is infeasible too."""
    rng = np.random.default_rng(20261213)
    pruned = 0
    for _ in range(120):
        a, b, c, d = rng.uniform(0.0, 6.0, size=(4, 2))
        p = TubePiece(a, b, 0.0, 10.0, world_shape(Q_XY, rng.uniform(-3, 3)),
                      float(rng.uniform(0, 0.1)), 0)
        q = TubePiece(c, d, 3.0, 15.0, world_shape(Q_XY, rng.uniform(-3, 3)),
                      float(rng.uniform(0, 0.1)), 0)
        if not pieces_may_conflict(p, q, SAFETY):
            pruned += 1
            assert piece_pair_window(p, q, SAFETY) is None
    assert pruned > 10


def test_vectorised_capsule_test_equals_the_scalar_one() -> None:
    """
    Random robots and capsules placed exactly at their threshold (up to a few ulps).

    The vectorised pre-check must keep exactly the pairs of the scalar one
    (``pieces_may_conflict``), including pairs whose segment distance is the threshold
    itself, collinear and zero-length segments.
    """
    rng = np.random.default_rng(20261218)
    boundary = 0
    for trial in range(30):
        first = [TubePiece(a, a + rng.normal(0.0, 1.0, 2) * (trial % 5 != 0), 0.0, 5.0,
                           world_shape(Q_XY, rng.uniform(-3, 3)), float(rng.uniform(0, 0.1)),
                           0)
                 for a in rng.uniform(0.0, 6.0, size=(8, 2))]
        second = []
        for p in first[:4]:     # segments parallel to p at the capsule threshold
            reach = (SAFETY + p.margin + 0.01 + math.sqrt(np.linalg.eigvalsh(p.shape).max())
                     + math.sqrt(np.linalg.eigvalsh(Q_XY).max()))
            direction = np.asarray(p.end) - np.asarray(p.start)
            length = float(np.hypot(*direction))
            normal = (np.array([-direction[1], direction[0]]) / length if length > 0.0
                      else np.array([0.0, 1.0]))
            for ulps in (-2, 0, 2):
                shift = reach + ulps * np.spacing(reach)
                second.append(TubePiece(np.asarray(p.start) + shift * normal,
                                        np.asarray(p.end) + shift * normal, 0.0, 5.0, Q_XY,
                                        0.01, 0))
                boundary += 1
        second += [TubePiece(c, c + rng.normal(0.0, 2.0, 2), 0.0, 5.0, Q_XY, 0.01, 0)
                   for c in rng.uniform(0.0, 6.0, size=(8, 2))]
        expected = [(a, b) for a, p in enumerate(first) for b, q in enumerate(second)
                    if pieces_may_conflict(p, q, SAFETY)]
        assert candidate_piece_pairs(first, second, SAFETY) == expected
    assert boundary > 100


def test_candidate_piece_pairs_match_the_pairwise_check() -> None:
    pieces = _fleet_pieces()
    for first, second in (('r1', 'r2'), ('r1', 'r3'), ('r2', 'r4')):
        expected = [(a, b) for a, p in enumerate(pieces[first])
                    for b, q in enumerate(pieces[second])
                    if pieces_may_conflict(p, q, SAFETY)]
        assert candidate_piece_pairs(pieces[first], pieces[second], SAFETY) == expected
    assert candidate_piece_pairs(pieces['r1'], pieces['r4'], SAFETY) == []


@pytest.mark.parametrize('gap, conflict', [(-1e-3, True), (1e-3, False)])
def test_nearly_tangent_parallel_tubes(gap: float, conflict: bool) -> None:
    """
    Same-direction tubes whose sets (0.3 m across each) almost touch, or almost not.

    Conflicting positions must be nearly aligned, so the window is a tiny interval around
    0 when the sets overlap by 1 mm, and empty when they are 1 mm apart.
    """
    lateral = SAFETY + 0.6 + gap
    found = pair_windows(make_pieces([(0, 0), (6, 0)]), make_pieces([(0, lateral),
                                                                     (6, lateral)]), SAFETY)
    if conflict:
        assert len(found) == 1 and found[0][0] < 0.0 < found[0][1]
        # Overlap depth 1 mm: the x extent of the overlap is about 2 sqrt(2 rho 1e-3) with
        # a curvature radius rho < 1 m, i.e. below 0.1 m, 0.5 s of offset at 0.2 m/s.
        assert found[0][1] - found[0][0] < 0.5
    else:
        assert found == []


@pytest.mark.parametrize('solver', exact_module.SOLVERS)
@pytest.mark.parametrize('name', ['perpendicular', 'no_conflict'])
def test_rescue_path_when_the_solver_fails(name: str, solver: str,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """If Clarabel fails once, the distance problem decides and the result is unchanged."""
    spec_i, spec_j = BRUTE_CASES[name]
    piece_i, piece_j = make_pieces(**spec_i)[0], make_pieces(**spec_j)[0]
    expected = piece_pair_window(piece_i, piece_j, SAFETY, solver)
    calls = {'count': 0}
    if solver == 'cvxpy':
        real_solve = exact_module._solve

        def flaky(problem: object) -> Optional[bool]:
            calls['count'] += 1
            return None if calls['count'] == 1 else real_solve(problem)

        monkeypatch.setattr(exact_module, '_solve', flaky)
    else:
        real_direct = exact_module.ConicForm.solve

        def flaky_direct(form: exact_module.ConicForm, values: np.ndarray
                         ) -> tuple[str, Optional[np.ndarray], float]:
            calls['count'] += 1
            if calls['count'] == 1:
                return 'NumericalError', None, math.nan
            return real_direct(form, values)

        monkeypatch.setattr(exact_module.ConicForm, 'solve', flaky_direct)
    rescued = piece_pair_window(piece_i, piece_j, SAFETY, solver)
    assert calls['count'] >= 2
    if expected is None:
        assert rescued is None
    else:
        assert rescued is not None
        # The threshold is widened by at most RESCUE_SLACK = 1e-6 m.
        assert rescued == pytest.approx(expected, abs=1e-4)


def test_segment_distance_against_sampling() -> None:
    rng = np.random.default_rng(7)
    s = np.linspace(0.0, 1.0, 801)[:, None]
    for _ in range(50):
        a, b, c, d = rng.uniform(-2.0, 2.0, size=(4, 2))
        pts_1 = a + s * (b - a)
        pts_2 = c + s * (d - c)
        sampled = np.min(np.linalg.norm(pts_1[:, None, :] - pts_2[None, :, :], axis=2))
        exact = segment_distance(a, b, c, d)
        assert exact <= sampled + 1e-12
        assert sampled - exact <= 4.0 * 2.0 * math.sqrt(2.0) / 800   # grid spacing bound
    assert segment_distance((0, 0), (2, 0), (1, -1), (1, 1)) == 0.0
    assert segment_distance((0, 0), (1, 0), (2, 1), (3, 1)) == pytest.approx(math.sqrt(2))


# --------------------------------------------------------------------------- intervals

def test_interval_union_of_windows_closes_tiny_gaps() -> None:
    def merged(intervals: list) -> list:
        return interval_union(intervals, MERGE_TOLERANCE)

    assert merged([]) == []
    assert merged([(3.0, 4.0), (0.0, 1.0), (0.5, 2.0)]) == [(0.0, 2.0), (3.0, 4.0)]
    assert merged([(0.0, 1.0), (1.0, 2.0)]) == [(0.0, 2.0)]             # touching
    assert merged([(0.0, 1.0), (1.0 + 0.5e-6, 2.0)]) == [(0.0, 2.0)]    # < tol
    assert merged([(0.0, 1.0), (1.0 + 1e-4, 2.0)]) == [(0.0, 1.0), (1.0001, 2.0)]
    assert merged([(0.0, 5.0), (1.0, 2.0)]) == [(0.0, 5.0)]             # nested
    assert merged([(2.0, 2.0), (3.0, 1.0)]) == []                       # empty
    assert merged([(-math.inf, -3.0), (-4.0, 1.0), (5.0, math.inf)]) == [
        (-math.inf, 1.0), (5.0, math.inf)]
    with pytest.raises(InputError):
        merged([(math.nan, 1.0)])


def test_interval_hull_and_negation() -> None:
    assert interval_hull([]) is None
    assert interval_hull([(1.0, 1.0)]) is None
    assert interval_hull([(4.0, 6.0), (-1.0, 2.0)]) == (-1.0, 6.0)
    assert interval_hull([(-math.inf, 0.0), (3.0, 4.0)]) == (-math.inf, 4.0)
    assert negate_intervals([(-1.0, 2.0), (4.0, math.inf)]) == [(-math.inf, -4.0), (-2.0, 1.0)]


def test_union_distance() -> None:
    assert union_distance([], []) == 0.0
    assert union_distance([(0.0, 1.0)], []) == math.inf
    assert union_distance([(0.0, 1.0)], [(0.0, 1.0)]) == 0.0
    assert union_distance([(0.0, 1.0)], [(0.1, 1.3)]) == pytest.approx(0.3)
    # A gap of 0.4 inside one union is at distance 0.2 from the other.
    assert union_distance([(0.0, 3.0)], [(0.0, 1.0), (1.4, 3.0)]) == pytest.approx(0.2)
    assert union_distance([(-math.inf, 0.0)], [(-5.0, 0.0)]) == math.inf
    assert union_distance([(-math.inf, 0.0)], [(-math.inf, 0.5)]) == pytest.approx(0.5)


# --------------------------------------------------------------------------- fleets

FLEET = {
    'r1': [(0, 0), (6, 0), (6, 5)],
    'r2': [(3, -3), (3, 3)],
    'r3': [(8, 4), (2, 4), (2, 8)],
    'r4': [(20, 20), (24, 20)],
}


def _fleet_pieces() -> dict[str, list[TubePiece]]:
    return {name: make_pieces(points, dwell=True) for name, points in FLEET.items()}


def test_fleet_windows_structure_and_progress() -> None:
    calls: list[tuple[int, int, str]] = []
    pieces = _fleet_pieces()
    found = fleet_windows(pieces, SAFETY, progress=lambda *a: calls.append(a))
    names = list(FLEET)
    assert set(found) == {(a, b) for a in names for b in names if a != b}
    assert [c[:2] for c in calls] == [(k, 6) for k in range(1, 7)]
    assert {c[2] for c in calls} == {f'{a}-{b}' for i, a in enumerate(names)
                                     for b in names[i + 1:]}
    for first in names:
        for second in names:
            if first != second:
                assert found[(second, first)] == negate_intervals(found[(first, second)])
    assert found[('r1', 'r4')] == [] and found[('r4', 'r2')] == []
    assert found[('r1', 'r2')] == pair_windows(pieces['r1'], pieces['r2'], SAFETY)
    lower, upper = windows_matrices(names, found)
    assert np.all(np.diag(lower) == 0.0) and np.all(np.diag(upper) == 0.0)
    assert lower[0, 3] == upper[0, 3] == 0.0
    hull = interval_hull(found[('r1', 'r2')])
    assert hull is not None and (lower[0, 1], upper[0, 1]) == hull
    assert np.array_equal(lower, -upper.T)


def test_fleet_windows_parallel_equals_serial() -> None:
    pieces = _fleet_pieces()
    serial = fleet_windows(pieces, SAFETY, jobs=1)
    calls: list[tuple[int, int, str]] = []
    parallel = fleet_windows(pieces, SAFETY, jobs=2, progress=lambda *a: calls.append(a))
    assert parallel == serial
    assert sorted(c[0] for c in calls) == list(range(1, 7))


def test_windows_matrices_from_one_direction_only() -> None:
    windows = {('a', 'b'): [(-3.0, -1.0), (2.0, 5.0)]}
    lower, upper = windows_matrices(['a', 'b', 'c'], windows)
    assert (lower[0, 1], upper[0, 1]) == (-3.0, 5.0)
    assert (lower[1, 0], upper[1, 0]) == (-5.0, 3.0)
    assert np.count_nonzero(lower[2]) == 0 and np.count_nonzero(upper[:, 2]) == 0


def test_fleet_windows_rejects_bad_jobs() -> None:
    with pytest.raises(InputError):
        fleet_windows(_fleet_pieces(), SAFETY, jobs=0)


@pytest.mark.parametrize('start_method', ['spawn', 'forkserver'])
def test_fleet_windows_with_spawned_workers(start_method: str,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """The pool's workers are importable at module level: spawn and forkserver work too."""
    if start_method not in multiprocessing.get_all_start_methods():
        pytest.skip(f'{start_method} is not available on this platform')
    pieces = _fleet_pieces()
    serial = fleet_windows(pieces, SAFETY, jobs=1)
    monkeypatch.setattr(fleet_module, 'pool_context',
                        lambda: multiprocessing.get_context(start_method))
    assert fleet_windows(pieces, SAFETY, jobs=2) == serial


def test_fleet_windows_in_a_pool_after_a_solve_in_this_process() -> None:
    """
    The default start method survives a Clarabel solve in the parent.

    Regression: with ``fork`` the workers forked after a solve here waited forever on a lock
    of the solver's runtime (core/offline/pools.py); the forkserver's workers do not.
    """
    pieces = _fleet_pieces()
    serial = fleet_windows(pieces, SAFETY, jobs=1)     # solves in this process first
    assert fleet_windows(pieces, SAFETY, jobs=2) == serial


# --------------------------------------------------------------------------- helpers

def test_window_of_times_maps_fractions_to_offsets() -> None:
    """Hand-computed windows of eq. 36 from given extremes, for every kind of piece pair."""
    shape = world_shape(Q_XY, 0.0)
    moving_i = prepare_piece(TubePiece(np.zeros(2), np.array([1.0, 0.0]), 2.0, 7.0, shape,
                                       0.0, 0))
    moving_j = prepare_piece(TubePiece(np.zeros(2), np.array([0.0, 1.0]), 1.0, 4.0, shape,
                                       0.0, 0))
    waiting = prepare_piece(TubePiece(np.zeros(2), np.zeros(2), -math.inf, 3.0, shape, 0.0, -1))
    parked = prepare_piece(TubePiece(np.ones(2), np.ones(2), 10.0, math.inf, shape, 0.0, 1))
    costs: list[tuple[float, float]] = []

    def extremes(cost_alpha: float, cost_beta: float) -> tuple[float, float]:
        costs.append((cost_alpha, cost_beta))
        return (0.25, 0.5) if cost_alpha == 0.0 or cost_beta == 0.0 else (-1.0, 2.0)

    # Two bounded pieces: Delta = (2 + 5 alpha) - (1 + 3 beta) = 1 + cost @ (alpha, beta).
    assert window_of_times(moving_i, moving_j, extremes) == (0.0, 3.0)
    assert costs[-1] == (5.0, -3.0)
    # i waits for t_i in (-inf, 3]; j conflicts for t_j in [1.75, 2.5].
    assert window_of_times(waiting, moving_j, extremes) == (-math.inf, 3.0 - 1.75)
    assert costs[-1] == (0.0, 1.0)
    # j is parked for t_j in [10, inf); i conflicts for t_i in [3.25, 4.5].
    assert window_of_times(moving_i, parked, extremes) == (3.25 - math.inf, 4.5 - 10.0)
    assert costs[-1] == (1.0, 0.0)
    assert window_of_times(waiting, parked, extremes) == (-math.inf, 3.0 - 10.0)
    assert costs[-1] == (0.0, 0.0)
    assert window_of_times(moving_i, moving_j, lambda a, b: None) is None
    assert window_of_times(waiting, parked, lambda a, b: None) is None


def test_prepare_piece_factor_reach_and_threshold() -> None:
    """The square root, capsule radius, displacement and threshold of a prepared piece."""
    rng = np.random.default_rng(13)
    for _ in range(50):
        factor = rng.uniform(-0.5, 0.5, (2, 2))
        shape = factor @ factor.T
        margin = float(rng.uniform(0.0, 0.2))
        start, end = rng.uniform(-3.0, 3.0, 2), rng.uniform(-3.0, 3.0, 2)
        prepared = prepare_piece(TubePiece(start, end, 0.0, 4.0, shape, margin, 0))
        assert prepared.root @ prepared.root.T == pytest.approx(shape, abs=1e-12)
        assert prepared.reach == pytest.approx(math.sqrt(np.linalg.eigvalsh(shape)[-1]),
                                               abs=1e-9)
        assert np.array_equal(prepared.displacement, end - start) and prepared.span == 4.0
        assert conflict_threshold(prepared, prepared, SAFETY) == pytest.approx(
            SAFETY + 2.0 * margin)
    shape = world_shape(Q_XY, 0.3)
    parked = prepare_piece(TubePiece(np.ones(2), np.ones(2), 1.0, math.inf, shape, 0.0, 0))
    assert not parked.bounded and parked.dwell and np.array_equal(parked.displacement,
                                                                  np.zeros(2))
    with pytest.raises(InputError):
        prepare_piece(TubePiece(np.zeros(2), np.ones(2), 0.0, 1.0, -shape, 0.0, 0))
    with pytest.raises(InputError):
        prepare_piece(TubePiece(np.zeros(2), np.ones(2), 0.0, 1.0, shape, -0.1, 0))
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(InputError):
            check_safety_distance(bad)
    check_safety_distance(SAFETY)


def test_unit_fraction_clips_solver_overshoot() -> None:
    assert exact_module.unit_fraction(np.array(-1e-9)) == 0.0
    assert exact_module.unit_fraction(1.0 + 1e-9) == 1.0
    assert exact_module.unit_fraction(0.375) == 0.375
