"""
Unions of forbidden windows: the merge tolerance and the distance between two unions.

Across all piece pairs of two robots the forbidden offsets are a union of open intervals
(paper eq. 36 keeps only its hull; paper-notes 3). Every windows module merges with
:data:`MERGE_TOLERANCE`, and :func:`union_distance` compares two computations of a union
(docs/windows.md, "Unions and hulls").
"""

from __future__ import annotations

import math
from typing import Sequence

from skidsync_ros.core.common.intervals import interval_union
from skidsync_ros.core.io.delays import Interval

#: Windows closer than this (seconds) are merged (``max_gap`` of
#: :func:`~skidsync_ros.core.common.intervals.interval_union`). A gap this small is far below the
#: solver's accuracy (about 1e-6 s) and any scheduling resolution; merging forbids more,
#: which is the safe direction.
MERGE_TOLERANCE = 1e-6


def union_distance(first: Sequence[Interval], second: Sequence[Interval]) -> float:
    """
    Hausdorff distance between the closures of two unions of intervals, seconds.

    It is the largest distance from a point of one union to the other union: the
    ``max |difference|`` of two window computations, robust to intervals that split or
    merge. Two empty unions are at distance 0; an empty and a non-empty one at infinity.
    """
    a, b = interval_union(first, MERGE_TOLERANCE), interval_union(second, MERGE_TOLERANCE)
    if not a and not b:
        return 0.0
    if not a or not b:
        return math.inf
    return max(_directed_distance(a, b), _directed_distance(b, a))


def _point_to_union(x: float, union: list[Interval]) -> float:
    best = math.inf
    for lo, hi in union:
        if lo <= x <= hi:
            return 0.0
        best = min(best, lo - x if x < lo else x - hi)
    return best


def _directed_distance(a: list[Interval], b: list[Interval]) -> float:
    """Return sup over x in a of dist(x, b); a and b are merged and non-empty."""
    if (a[0][0] == -math.inf and b[0][0] > -math.inf) or (
            a[-1][1] == math.inf and b[-1][1] < math.inf):
        return math.inf
    # dist(x, b) is piecewise linear: its maxima over a lie at a's finite ends or at the
    # midpoints of b's gaps (and of b's unbounded outsides, handled by a's ends).
    candidates = [v for iv in a for v in iv if math.isfinite(v)]
    for (_, gap_lo), (gap_hi, _) in zip(b[:-1], b[1:]):
        middle = 0.5 * (gap_lo + gap_hi)
        if _point_to_union(middle, a) == 0.0:
            candidates.append(middle)
    return max((_point_to_union(x, b) for x in candidates), default=0.0)
