"""
A closed-form outer interval of a piece pair's exact window, for the covered-pair skip.

In the conflict set of :func:`~skidsync_ros.core.offline.windows.exact.piece_pair_window`
the centre gap ``c_i(alpha) - c_j(beta)`` lies in the Minkowski sum of both tubes
(eqs. 24-25) and the threshold ball (eq. 33), hence in one ellipse that contains the sum;
the extremes of the times over that two-variable set are found in closed form. The result
contains the exact window (never used as a window itself); the fleet code skips the SOCPs
of a pair whose outer interval the union already covers (docs/windows.md, "The outer
bound").
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

from skidsync_ros.core.io.delays import Interval
from skidsync_ros.core.offline.windows.pieces import (conflict_threshold, PreparedPiece,
                                                      window_of_times)

#: Relative and absolute padding of the disc radius in :func:`_disc_extremes`, and
#: the padding (seconds) of the outer interval of :func:`outer_window`. They only widen
#: the outer bound, so that neither rounding nor the solver's tolerance (the SOCPs'
#: near-tangent rescue adds
#: :data:`~skidsync_ros.core.offline.windows.exact.RESCUE_SLACK`) can put a window
#: outside it.
OUTER_PAD = 1e-6


def _disc_extremes(offset: Sequence[float], dir_i: Sequence[float], dir_j: Sequence[float],
                   radius: float, cost: tuple[float, float]) -> Optional[tuple[float, float]]:
    """
    Min and max of ``cost @ z`` over ``{z in [0, 1]^2: ||offset + M z|| <= radius}``.

    ``M = [dir_i, -dir_j]`` and ``z = (alpha, beta)``: the (transformed) centre gap of two
    pieces at their fractions alpha and beta is within ``radius``. A two-variable convex
    problem solved in closed form: an optimum lies at a box vertex inside the disc, where a
    box edge meets the circle, or (``M`` regular) at the point of the ellipse
    ``||offset + M z|| = radius`` whose normal is ``cost``. When ``M`` is singular the set
    is a strip and the optimum over its intersection with the box lies on the box boundary,
    so the first two kinds suffice. Returns None if no candidate is feasible (the set is
    empty). Plain floats: this runs for every candidate piece pair, and numpy's per-call
    overhead would dominate.
    """
    ox, oy = float(offset[0]), float(offset[1])
    m00, m10 = float(dir_i[0]), float(dir_i[1])
    m01, m11 = -float(dir_j[0]), -float(dir_j[1])
    cost_alpha, cost_beta = cost
    limit = radius * (1.0 + OUTER_PAD) + OUTER_PAD
    limit2 = limit * limit
    accept = limit2 * (1.0 + 1e-9)
    # Box vertices and box-edge points lie in [0, 1]^2; only the ellipse points need the
    # box test (within OUTER_PAD).
    inside = [(0.0, 0.0), (0.0, 1.0), (1.0, 0.0), (1.0, 1.0)]
    for axis in (0, 1):             # edges z[axis] = 0 or 1, the other coordinate free
        fixed_x, fixed_y = (m00, m10) if axis == 0 else (m01, m11)
        slope_x, slope_y = (m01, m11) if axis == 0 else (m00, m10)
        a = slope_x * slope_x + slope_y * slope_y
        if a <= 0.0:
            continue
        for fixed in (0.0, 1.0):
            base_x, base_y = ox + fixed * fixed_x, oy + fixed * fixed_y
            b = 2.0 * (base_x * slope_x + base_y * slope_y)
            c = base_x * base_x + base_y * base_y - limit2
            disc = b * b - 4.0 * a * c
            if disc < 0.0:
                continue
            for root in ((-b - math.sqrt(disc)) / (2.0 * a), (-b + math.sqrt(disc)) / (2.0 * a)):
                free = 0.0 if root < 0.0 else (1.0 if root > 1.0 else root)
                inside.append((fixed, free) if axis == 0 else (free, fixed))
    determinant = m00 * m11 - m01 * m10
    scale = max(abs(m00), abs(m01), abs(m10), abs(m11))
    if abs(determinant) > 1e-12 * scale * scale and scale > 0.0:
        # z = M^-1 (y - offset) with ||y|| = limit; cost @ z is largest where y || M^-T cost.
        inv00, inv01 = m11 / determinant, -m01 / determinant
        inv10, inv11 = -m10 / determinant, m00 / determinant
        normal_x = inv00 * cost_alpha + inv10 * cost_beta
        normal_y = inv01 * cost_alpha + inv11 * cost_beta
        length = math.hypot(normal_x, normal_y)
        if length > 0.0:
            for sign in (-1.0, 1.0):
                y_x = sign * limit * normal_x / length - ox
                y_y = sign * limit * normal_y / length - oy
                alpha, beta = inv00 * y_x + inv01 * y_y, inv10 * y_x + inv11 * y_y
                if (-OUTER_PAD <= alpha <= 1.0 + OUTER_PAD
                        and -OUTER_PAD <= beta <= 1.0 + OUTER_PAD):
                    inside.append((alpha, beta))
    low, high = math.inf, -math.inf
    for alpha, beta in inside:
        gap_x = ox + m00 * alpha + m01 * beta
        gap_y = oy + m10 * alpha + m11 * beta
        if gap_x * gap_x + gap_y * gap_y <= accept:
            value = cost_alpha * alpha + cost_beta * beta
            if value < low:
                low = value
            if value > high:
                high = value
    if low > high:
        return None
    return low, high


def _outer_metric(piece_i: PreparedPiece, piece_j: PreparedPiece, radius: float
                  ) -> tuple[float, float, float]:
    """
    Return S (upper triangular) with ``||S x|| <= 1`` on an ellipse containing the sum.

    The sum is ``E_i + E_j + ball(radius)`` (Minkowski); ``E(W_i) + E(W_j) + E(r^2 I)``
    lies in ``E(sum_k W_k / w_k)`` for any positive weights summing to 1 (support
    functions and Cauchy-Schwarz; Boyd et al., LMIs in System and Control Theory,
    sect. 3.7.4); the weights ``w_k ~ sqrt(tr W_k)`` minimise the trace. S is the upper
    Cholesky factor of the inverse shape, returned as ``(S00, S01, S11)``. Plain floats
    from the prepared pieces' entries (this runs for every candidate piece pair).
    """
    ball = radius * radius
    shapes = (piece_i.entries, piece_j.entries, (ball, 0.0, ball))
    sizes = (piece_i.size, piece_j.size, math.sqrt(max(ball + ball, 0.0)))
    total = sizes[0] + sizes[1] + sizes[2]
    xx = xy = yy = 0.0
    for (s_xx, s_xy, s_yy), size in zip(shapes, sizes):
        if size > 0.0:
            weight = total / size
            xx, xy, yy = xx + s_xx * weight, xy + s_xy * weight, yy + s_yy * weight
    determinant = xx * yy - xy * xy     # > 0: the ball term alone is positive definite
    p, q, r = yy / determinant, -xy / determinant, xx / determinant   # the inverse shape
    return math.sqrt(p), q / math.sqrt(p), math.sqrt(max(r - q * q / p, 0.0))


def _mapped(s00: float, s01: float, s11: float, piece: PreparedPiece) -> tuple[float, float]:
    """Return ``S @ displacement`` of a piece (zero for an unbounded one), plain floats."""
    if not piece.bounded:
        return 0.0, 0.0
    _, _, dx, dy = piece.plain
    return s00 * dx + s01 * dy, s11 * dy


def outer_window(piece_i: PreparedPiece, piece_j: PreparedPiece,
                 safety_distance: float) -> Optional[Interval]:
    """
    Return a closed interval that contains the piece pair's exact window (None if empty).

    In the conflict set of
    :func:`~skidsync_ros.core.offline.windows.exact.piece_pair_window` the centre gap
    ``c_i(alpha) - c_j(beta)`` lies in the Minkowski sum of both tubes and the threshold
    ball, hence in the ellipse of :func:`_outer_metric`; :func:`_disc_extremes` gives the
    extremes of the times over that set in closed form, turned into a window by
    :func:`~skidsync_ros.core.offline.windows.pieces.window_of_times` and widened by
    :data:`OUTER_PAD`. Used to skip the SOCPs of a pair whose window the union already
    covers (the covered-pair skip of
    :func:`~skidsync_ros.core.offline.windows.fleet.pair_windows`); never used as a window
    itself.
    """
    s00, s01, s11 = _outer_metric(piece_i, piece_j,
                                  conflict_threshold(piece_i, piece_j, safety_distance))
    gap_x = piece_i.plain[0] - piece_j.plain[0]
    gap_y = piece_i.plain[1] - piece_j.plain[1]
    offset = (s00 * gap_x + s01 * gap_y, s11 * gap_y)
    dir_i, dir_j = _mapped(s00, s01, s11, piece_i), _mapped(s00, s01, s11, piece_j)
    window = window_of_times(
        piece_i, piece_j,
        lambda cost_alpha, cost_beta: _disc_extremes(offset, dir_i, dir_j, 1.0,
                                                     (cost_alpha, cost_beta)))
    if window is None:
        return None
    return (window[0] - OUTER_PAD, window[1] + OUTER_PAD)
