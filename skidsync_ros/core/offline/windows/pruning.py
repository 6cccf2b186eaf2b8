"""
Conservative pruning of piece pairs before any solver: padded boxes, then capsules.

Two pieces whose padded bounding boxes, or whose capsules (segment plus the ball of radius
``sqrt(lambda_max(W)) + margin``, containing the swept set of eqs. 24-25), are farther
apart than 2 gamma (eq. 33) can never conflict, whatever the times. Both tests can only
keep a pair that turns out not to conflict, never drop one that does (docs/windows.md,
"Pruning").
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from skidsync_ros.core.common.trajectory import TubePiece
from skidsync_ros.core.offline.windows.pieces import (check_safety_distance,
                                                      conflict_threshold, prepare_piece,
                                                      PreparedPiece, RobotPieces)


def _point_segment_distance(px: float, py: float, ax: float, ay: float, bx: float,
                            by: float) -> float:
    dx, dy = bx - ax, by - ay
    length2 = dx * dx + dy * dy
    s = 0.0 if length2 == 0.0 else min(max(((px - ax) * dx + (py - ay) * dy) / length2, 0.0),
                                       1.0)
    return math.hypot(px - ax - s * dx, py - ay - s * dy)


def _orientation(ax: float, ay: float, bx: float, by: float, cx: float, cy: float) -> float:
    return (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)


def segment_distance(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> float:
    """
    Exact distance between the 2-D segments [a, b] and [c, d] (0 if they cross).

    Plain floats: it runs for every piece pair past the box test.
    """
    ax, ay = float(a[0]), float(a[1])
    bx, by = float(b[0]), float(b[1])
    cx, cy = float(c[0]), float(c[1])
    dx, dy = float(d[0]), float(d[1])
    if (_orientation(ax, ay, bx, by, cx, cy) * _orientation(ax, ay, bx, by, dx, dy) < 0.0
            and _orientation(cx, cy, dx, dy, ax, ay) * _orientation(cx, cy, dx, dy, bx, by)
            < 0.0):
        return 0.0
    # Otherwise the minimum is attained at an endpoint of one segment (in 2-D).
    return min(_point_segment_distance(ax, ay, cx, cy, dx, dy),
               _point_segment_distance(bx, by, cx, cy, dx, dy),
               _point_segment_distance(cx, cy, ax, ay, bx, by),
               _point_segment_distance(dx, dy, ax, ay, bx, by))


def _may_conflict(piece_i: PreparedPiece, piece_j: PreparedPiece,
                  safety_distance: float) -> bool:
    """
    Conservative pre-check on prepared pieces: False only if they never conflict.

    1. The bounding boxes (:meth:`TubePiece.bounding_box`, margins included) padded by
       ``safety_distance`` must meet.
    2. Each swept set lies in the capsule ``segment + ball(sqrt(lambda_max(W)) + margin)``;
       the segments must be within the threshold plus both capsule radii.
    """
    if (np.any(piece_i.low > piece_j.high + safety_distance)
            or np.any(piece_j.low > piece_i.high + safety_distance)):
        return False
    return _capsules_meet(piece_i, piece_j, safety_distance)


def _capsules_meet(piece_i: PreparedPiece, piece_j: PreparedPiece,
                   safety_distance: float) -> bool:
    """Test 2 of :func:`_may_conflict` alone (the boxes are tested vectorised)."""
    reach = (conflict_threshold(piece_i, piece_j, safety_distance)
             + piece_i.reach + piece_j.reach)
    return segment_distance(piece_i.start, piece_i.end, piece_j.start, piece_j.end) <= reach


def pieces_may_conflict(piece_i: TubePiece, piece_j: TubePiece,
                        safety_distance: float) -> bool:
    """
    Cheap conservative test: False only if the two pieces can never conflict.

    Padded bounding boxes first, then capsules (see :func:`_may_conflict`). It ignores time,
    so a True answer still needs the SOCPs.
    """
    return _may_conflict(prepare_piece(piece_i), prepare_piece(piece_j), safety_distance)


def swept_boxes_apart(robot_i: RobotPieces, robot_j: RobotPieces,
                      safety_distance: float) -> bool:
    """
    Return True if the two robots' swept boxes, one padded by the distance, do not meet.

    The swept box of a robot (:class:`~skidsync_ros.core.offline.windows.pieces.RobotPieces`)
    contains every piece's padded box, so when they are apart on an axis, every piece pair
    fails the box test of :func:`candidate_pairs` on that axis (``min low > max high + d``
    implies ``low_a > high_b + d`` for every a and b, in floating point too: addition is
    monotonic): no pair is a candidate and the windows are empty. A robot without pieces
    is apart from everything.
    """
    if robot_i.swept_low is None or robot_j.swept_low is None:
        return True
    assert robot_i.swept_high is not None and robot_j.swept_high is not None
    return bool(np.any(robot_i.swept_low > robot_j.swept_high + safety_distance)
                or np.any(robot_j.swept_low > robot_i.swept_high + safety_distance))


#: Half-width (relative to ``1 + reach``) of the band around the capsule test's threshold
#: in which :func:`candidate_pairs` repeats the test in plain floats
#: (:func:`segment_distance`), so that its decisions are exactly those of the scalar test.
CAPSULE_BAND = 1e-9


def segment_distances(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray
                      ) -> np.ndarray:
    """
    :func:`segment_distance` of the segments ``[a[k], b[k]]`` and ``[c[k], d[k]]``, (n,).

    The same formulae element-wise (numpy's ``hypot`` may differ from ``math.hypot`` in
    the last bit, which :func:`candidate_pairs` allows for).
    """
    ax, ay, bx, by = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
    cx, cy, dx, dy = c[:, 0], c[:, 1], d[:, 0], d[:, 1]

    def orientation(px: np.ndarray, py: np.ndarray, qx: np.ndarray, qy: np.ndarray,
                    rx: np.ndarray, ry: np.ndarray) -> np.ndarray:
        return (qx - px) * (ry - py) - (qy - py) * (rx - px)

    def to_segment(px: np.ndarray, py: np.ndarray, sx: np.ndarray, sy: np.ndarray,
                   ex: np.ndarray, ey: np.ndarray) -> np.ndarray:
        ux, uy = ex - sx, ey - sy
        length2 = ux * ux + uy * uy
        with np.errstate(divide='ignore', invalid='ignore'):
            s = np.where(length2 == 0.0, 0.0,
                         np.clip(((px - sx) * ux + (py - sy) * uy) / length2, 0.0, 1.0))
        return np.hypot(px - sx - s * ux, py - sy - s * uy)

    crossing = ((orientation(ax, ay, bx, by, cx, cy) * orientation(ax, ay, bx, by, dx, dy)
                 < 0.0)
                & (orientation(cx, cy, dx, dy, ax, ay) * orientation(cx, cy, dx, dy, bx, by)
                   < 0.0))
    nearest = np.minimum(np.minimum(to_segment(ax, ay, cx, cy, dx, dy),
                                    to_segment(bx, by, cx, cy, dx, dy)),
                         np.minimum(to_segment(cx, cy, ax, ay, bx, by),
                                    to_segment(dx, dy, ax, ay, bx, by)))
    return np.where(crossing, 0.0, nearest)


def candidate_pairs(robot_i: RobotPieces, robot_j: RobotPieces,
                    safety_distance: float) -> list[tuple[int, int]]:
    """
    Index pairs that pass the pre-check: boxes, then capsules, both vectorised.

    The capsule test (:func:`_capsules_meet`) is evaluated for all box survivors at once;
    a pair whose distance lies within :data:`CAPSULE_BAND` of its threshold is decided
    again in plain floats, so the pairs are exactly those of the scalar test.
    """
    apart = (np.any(robot_i.low[:, None, :] > robot_j.high[None, :, :] + safety_distance,
                    axis=2)
             | np.any(robot_j.low[None, :, :] > robot_i.high[:, None, :] + safety_distance,
                      axis=2))
    kept = np.argwhere(~apart)
    if kept.size == 0:
        return []
    first, second = kept[:, 0], kept[:, 1]
    # The threshold in the scalar test's order of operations (conflict_threshold + reaches).
    reach = (((safety_distance + robot_i.margins[first]) + robot_j.margins[second])
             + robot_i.reaches[first]) + robot_j.reaches[second]
    distance = segment_distances(robot_i.starts[first], robot_i.ends[first],
                                 robot_j.starts[second], robot_j.ends[second])
    band = CAPSULE_BAND * (1.0 + reach)
    pairs = []
    for k in np.flatnonzero(distance <= reach + band):
        a, b = int(first[k]), int(second[k])
        if distance[k] >= reach[k] - band[k] and not _capsules_meet(
                robot_i.pieces[a], robot_j.pieces[b], safety_distance):
            continue
        pairs.append((a, b))
    return pairs


def candidate_piece_pairs(pieces_i: Sequence[TubePiece], pieces_j: Sequence[TubePiece],
                          safety_distance: float) -> list[tuple[int, int]]:
    """
    Return the indices (a, b) of the piece pairs that ``pair_windows`` solves (fleet.py).

    The same conservative pre-check as :func:`pieces_may_conflict`, for diagnostics and
    benchmarks.
    """
    check_safety_distance(safety_distance)
    return candidate_pairs(RobotPieces(pieces_i), RobotPieces(pieces_j), safety_distance)
