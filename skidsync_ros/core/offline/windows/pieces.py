"""
Tube pieces prepared for the window computations (paper eqs. 16-21, 24-25, 32-35).

:func:`prepare_piece` validates a :class:`~skidsync_ros.core.common.trajectory.TubePiece`
once and keeps what every method reuses: the square root ``L`` of its world-frame shape
(``W = L L'``, eqs. 24-25 with the exact shape), its capsule radius and its padded box.
:func:`conflict_threshold` is eq. 33's 2 gamma plus both margins, and
:func:`window_of_times` turns extremes over the fractions (alpha, beta) of two pieces into
a window of ``Delta = start_j - start_i`` with the corrected times (34)-(35) of
paper-notes 3 (docs/windows.md, "Times and offsets").
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Callable, Optional, Sequence

import numpy as np

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.common.trajectory import TubePiece
from skidsync_ros.core.io.delays import Interval

#: ``extremes(cost_alpha, cost_beta)``: min and max of ``cost_alpha alpha + cost_beta beta``
#: over a conflict set, None if the set is empty (see :func:`window_of_times`).
Extremes = Callable[[float, float], Optional[tuple[float, float]]]


@dataclass(frozen=True)
class PreparedPiece:
    """A validated tube piece with the quantities the pre-checks and SOCPs reuse."""

    piece: TubePiece
    start: np.ndarray
    end: np.ndarray
    root: np.ndarray        # L with L L' = shape
    reach: float            # sqrt(lambda_max(shape)): the capsule radius
    low: np.ndarray         # bounding box (margin included)
    high: np.ndarray
    bounded: bool           # both time bounds finite
    dwell: bool             # start == end
    entries: tuple[float, float, float] = (0.0, 0.0, 0.0)    # shape (xx, xy, yy), floats
    size: float = 0.0       # sqrt(trace(shape)), the outer bound's weight
    #: start x, start y, and the displacement x, y (zero for an unbounded piece) as plain
    #: floats, for the closed-form outer bound
    plain: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    @property
    def span(self) -> float:
        """Duration of a bounded piece, seconds."""
        return self.piece.t_end - self.piece.t_start

    @property
    def displacement(self) -> np.ndarray:
        """Return ``end - start``; zero for an unbounded (stationary) piece."""
        return self.end - self.start if self.bounded else np.zeros(2)


def _square_root(shape: np.ndarray) -> tuple[np.ndarray, float]:
    """
    Return L with ``L L' = shape`` (symmetric square root) and ``||L||_2``.

    Works for PSD shapes; ``||L||_2 = sqrt(lambda_max(shape))`` is the capsule radius.
    """
    matrix = np.asarray(shape, dtype=float)
    if matrix.shape != (2, 2) or not np.all(np.isfinite(matrix)):
        raise InputError(f'tube shape must be a finite 2 x 2 matrix, got {matrix.tolist()}')
    a, b, c = float(matrix[0, 0]), 0.5 * float(matrix[0, 1] + matrix[1, 0]), float(matrix[1, 1])
    half_gap = math.hypot(0.5 * (a - c), b)
    largest = 0.5 * (a + c) + half_gap
    smallest = 0.5 * (a + c) - half_gap
    if smallest < -1e-12 * max(1.0, abs(largest)):
        raise InputError(f'tube shape {[[a, b], [b, c]]} is not positive semidefinite')
    # Closed form for 2 x 2: sqrt(A) = (A + sqrt(det A) I) / sqrt(tr A + 2 sqrt(det A)).
    root_det = math.sqrt(max(a * c - b * b, 0.0))
    scale = math.sqrt(max(a + c + 2.0 * root_det, 0.0))
    if scale == 0.0:
        return np.zeros((2, 2)), 0.0
    root = np.array([[a + root_det, b], [b, c + root_det]]) / scale
    return root, math.sqrt(max(largest, 0.0))


def prepare_piece(piece: TubePiece) -> PreparedPiece:
    """Validate a piece and precompute its factor, capsule radius and bounding box."""
    if not (piece.t_start <= piece.t_end):
        raise InputError(f'tube piece of segment {piece.segment} ends before it starts '
                         f'({piece.t_start} > {piece.t_end})')
    if not (math.isfinite(piece.margin) and piece.margin >= 0.0):
        raise InputError(f'tube piece of segment {piece.segment} has margin {piece.margin}; '
                         'expected a finite value >= 0')
    start = np.asarray(piece.start, dtype=float).reshape(2)
    end = np.asarray(piece.end, dtype=float).reshape(2)
    bounded = math.isfinite(piece.t_start) and math.isfinite(piece.t_end)
    dwell = bool(piece.is_dwell)
    if not bounded and not dwell:
        raise InputError(f'tube piece of segment {piece.segment} has an infinite time '
                         'bound but moves (only dwell pieces may be unbounded in time)')
    root, reach = _square_root(piece.shape)
    low, high = piece.bounding_box()
    shape = piece.shape
    entries = (float(shape[0, 0]), 0.5 * float(shape[0, 1] + shape[1, 0]), float(shape[1, 1]))
    start_x, start_y = float(start[0]), float(start[1])
    moves = ((float(end[0]) - start_x, float(end[1]) - start_y) if bounded else (0.0, 0.0))
    return PreparedPiece(piece, start, end, root, reach, np.asarray(low, float),
                         np.asarray(high, float), bounded, dwell, entries,
                         math.sqrt(max(entries[0] + entries[2], 0.0)),
                         (start_x, start_y) + moves)


class RobotPieces:
    """
    One robot's prepared pieces, their bounding boxes and capsules as arrays, and their swept box.

    Prepared once, a robot's pieces serve every pair it is in (the offline pool prepares
    each robot once per process; route mode keeps a grant's with the grant). The swept
    box (``swept_low``, ``swept_high``: the box of every piece's padded box, margins
    included; None without pieces) contains everything the robot's tube sets ever cover.
    The pieces must not be changed in place once prepared.
    """

    def __init__(self, pieces: Sequence[TubePiece]) -> None:
        self.pieces = [prepare_piece(piece) for piece in pieces]
        self.low = np.array([p.low for p in self.pieces]).reshape(-1, 2)
        self.high = np.array([p.high for p in self.pieces]).reshape(-1, 2)
        # Per piece, for the vectorised capsule test: segment ends, margins, capsule radii.
        self.starts = np.array([p.start for p in self.pieces]).reshape(-1, 2)
        self.ends = np.array([p.end for p in self.pieces]).reshape(-1, 2)
        self.margins = np.array([float(p.piece.margin) for p in self.pieces])
        self.reaches = np.array([p.reach for p in self.pieces])
        self.swept_low: Optional[np.ndarray] = self.low.min(axis=0) if self.pieces else None
        self.swept_high: Optional[np.ndarray] = (self.high.max(axis=0) if self.pieces
                                                 else None)


def check_safety_distance(safety_distance: float) -> None:
    """Raise :class:`InputError` unless the safety distance (2 gamma) is positive, finite."""
    if not (math.isfinite(safety_distance) and safety_distance > 0.0):
        raise InputError(f'safety distance must be positive and finite, got '
                         f'{safety_distance!r}', key='safety_distance')


def conflict_threshold(piece_i: PreparedPiece, piece_j: PreparedPiece,
                       safety_distance: float) -> float:
    """Threshold between the two ellipsoids: the margins are balls added to the sets."""
    return float(safety_distance + piece_i.piece.margin + piece_j.piece.margin)


def window_of_times(piece_i: PreparedPiece, piece_j: PreparedPiece,
                    extremes: Extremes) -> Optional[Interval]:
    """
    Turn extremes over a conflict set into the window of ``Delta = start_j - start_i``.

    ``extremes(cost_alpha, cost_beta)`` returns the min and max of
    ``cost_alpha alpha + cost_beta beta`` over the set (None if it is empty); the exact
    SOCPs (:func:`~skidsync_ros.core.offline.windows.exact.exact_window`) and the
    closed-form outer bound (:func:`~skidsync_ros.core.offline.windows.outer.outer_window`)
    both supply it. Two bounded pieces: ``Delta = t_i - t_j`` with the times affine in
    alpha and beta. A stationary, unbounded dwell piece has a free time within its bound,
    so only the other piece's time is optimised and the window is half-infinite; two of
    them give a static check (docs/windows.md, "Dwell pieces").
    """
    times_i = (piece_i.piece.t_start, piece_i.piece.t_end)
    times_j = (piece_j.piece.t_start, piece_j.piece.t_end)
    if piece_i.bounded and piece_j.bounded:
        found = extremes(piece_i.span, -piece_j.span)
        if found is None:
            return None
        base = times_i[0] - times_j[0]
        return (base + found[0], base + found[1])
    if piece_j.bounded:     # i is a stationary, unbounded dwell: only j's time matters
        found = extremes(0.0, 1.0)
        if found is None:
            return None
        t_lo = times_j[0] + found[0] * piece_j.span
        t_hi = times_j[0] + found[1] * piece_j.span
        return (times_i[0] - t_hi, times_i[1] - t_lo)
    if piece_i.bounded:     # j is a stationary, unbounded dwell: only i's time matters
        found = extremes(1.0, 0.0)
        if found is None:
            return None
        t_lo = times_i[0] + found[0] * piece_i.span
        t_hi = times_i[0] + found[1] * piece_i.span
        return (t_lo - times_j[1], t_hi - times_j[0])
    if extremes(0.0, 0.0) is None:
        return None
    return (times_i[0] - times_j[1], times_i[1] - times_j[0])


def largest_generalized_eigenvalue(shape: np.ndarray, base: np.ndarray) -> float:
    """
    Largest lambda with ``det(shape - lambda base) = 0``, 2 x 2, ``base`` positive definite.

    It is the smallest s with ``shape <= s base`` (Loewner order): the factor by which the
    ellipse ``E(base)`` must grow to contain ``E(shape)``, as the tube pieces' shapes are
    built (eqs. 24-25: a piece's shape covers the rotated tube of every heading it
    spans). Closed form: the roots of ``det(B) l^2 - t l + det(W) = 0`` with
    ``t = w00 b11 + w11 b00 - 2 w01 b01``; the larger one is taken in the form without
    cancellation. Both matrices are symmetrised first.

    Raises
    ------
    InputError
        ``base`` not symmetric positive definite, or a non-finite entry.

    """
    w00, w01, w11 = (float(shape[0, 0]), 0.5 * float(shape[0, 1] + shape[1, 0]),
                     float(shape[1, 1]))
    b00, b01, b11 = float(base[0, 0]), 0.5 * float(base[0, 1] + base[1, 0]), float(base[1, 1])
    if not all(math.isfinite(v) for v in (w00, w01, w11, b00, b01, b11)):
        raise InputError('expected finite 2 x 2 shapes')
    det_b = b00 * b11 - b01 * b01
    if not (b00 > 0.0 and det_b > 0.0):
        raise InputError(f'expected a positive definite base shape, got '
                         f'{[[b00, b01], [b01, b11]]}')
    trace = w00 * b11 + w11 * b00 - 2.0 * w01 * b01
    det_w = w00 * w11 - w01 * w01
    root = math.sqrt(max(trace * trace - 4.0 * det_b * det_w, 0.0))
    if trace >= 0.0:
        return (trace + root) / (2.0 * det_b)
    # Both roots are negative or of opposite signs; the larger is the one closer to 0.
    return (2.0 * det_w) / (trace - root)   # trace - root < 0 here


def contain_factor(base: np.ndarray, others: Sequence[np.ndarray]) -> float:
    """
    Smallest s >= 1 with ``W <= s base`` for every W in ``others`` (ellipse cover).

    :func:`largest_generalized_eigenvalue` for each W, at least 1; the closed form of
    ``_contain_factor`` in core/offline/pipeline.py (which takes the eigenvalues of
    ``base^-1/2 W base^-1/2`` with numpy), equal to it up to rounding.
    """
    return max([1.0] + [largest_generalized_eigenvalue(shape, base) for shape in others])
