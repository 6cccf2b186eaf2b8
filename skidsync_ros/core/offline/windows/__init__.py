"""
Forbidden departure offsets between robots: the offline phase (paper eqs. 16-36).

With ``Delta = start_j - start_i`` (eq. 36 convention), two tube pieces conflict when some
point of piece i's set at its time ``t_i`` and some point of piece j's set at ``t_j`` are
within 2 gamma (eq. 33) while ``Delta = t_i - t_j``; the forbidden offsets of two robots
are the union, over their piece pairs, of these windows, returned as sorted, disjoint open
intervals (the paper keeps only the hull, eq. 36; paper-notes 3). The modules follow the
computation: :mod:`.pieces` (prepared pieces, the threshold, times to offsets),
:mod:`.pruning` (boxes and capsules), :mod:`.exact` (our exact window: two SOCPs per piece
pair), :mod:`.outer` (a closed-form outer bound for the covered-pair skip), :mod:`.paper`
(the paper's sampled method, eqs. 20-31, as a reference), :mod:`.fleet` (robot pairs,
fleets, the process pool, eq. 36's matrices) and :mod:`.unions`. The derivation and every
departure from the printed paper are in docs/windows.md. This package re-exports the
public names, so ``from skidsync_ros.core.offline.windows import fleet_windows`` works.
"""

# The interval algebra lives in core/common/intervals.py; its names are re-exported here
# because callers imported them from this module before it became a package.
from skidsync_ros.core.common.intervals import interval_hull, interval_union, negate_intervals
from skidsync_ros.core.offline.windows.exact import piece_pair_window, RESCUE_SLACK
from skidsync_ros.core.offline.windows.fleet import (fleet_windows, METHODS, pair_windows,
                                                     ProgressCallback, solved_piece_pairs,
                                                     windows_matrices)
from skidsync_ros.core.offline.windows.outer import OUTER_PAD
from skidsync_ros.core.offline.windows.paper import alpha_grid_size, paper_pair_window
from skidsync_ros.core.offline.windows.pruning import (candidate_piece_pairs,
                                                       pieces_may_conflict, segment_distance)
from skidsync_ros.core.offline.windows.unions import MERGE_TOLERANCE, union_distance

__all__ = [
    'alpha_grid_size', 'candidate_piece_pairs', 'fleet_windows', 'interval_hull',
    'interval_union', 'MERGE_TOLERANCE', 'METHODS', 'negate_intervals', 'OUTER_PAD',
    'pair_windows', 'paper_pair_window', 'piece_pair_window', 'pieces_may_conflict',
    'ProgressCallback', 'RESCUE_SLACK', 'segment_distance', 'solved_piece_pairs',
    'union_distance', 'windows_matrices',
]
