"""
Tests of the online start-time scheduler (eqs. 37-41), pure Python, no ROS.

The property tests compare the MILP with the exact 1-D rule, and check both against an
independent brute-force oracle written here from the definition: a start is admissible
when it lies outside every OPEN window ``(s_g + lo, s_g + hi)`` of every granted robot.
"""

from __future__ import annotations

import math
import os
import sys
from typing import Mapping, Sequence

from hypothesis import given, HealthCheck, settings, strategies as st
import numpy as np
import pytest

from skidsync_ros.core.online import scheduler
from skidsync_ros.core.io.delays import Interval
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.online.grants import GrantBook
from skidsync_ros.core.common.intervals import interval_union
from skidsync_ros.core.online.scheduler import (AGREEMENT_TOLERANCE, Binding, earliest_start,
                                                earliest_start_lp, earliest_start_rule,
                                                first_conflict, horizon,
                                                NoFeasibleStartError, SchedulerError,
                                                windows_for_mode)

sys.path.insert(0, os.path.dirname(__file__))
from support.fixtures import make_delays  # noqa: E402

INF = math.inf
PROPERTY = settings(max_examples=250, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])


def table(windows: Mapping[tuple[str, str], Sequence[Interval]]):
    """Return A windows_of function over a plain dict keyed (other, robot)."""
    return lambda other, robot: list(windows.get((other, robot), []))


def forbidden(t: float, granted: Mapping[str, float], robot: str,
              windows: Mapping[tuple[str, str], Sequence[Interval]]) -> bool:
    """Oracle from the definition: t lies in some open window (raw, unmerged intervals)."""
    for other, start in granted.items():
        for lo, hi in windows.get((other, robot), []):
            if start + lo < t < start + hi:
                return True
    return False


# --- hand-made cases ---------------------------------------------------------------------

def test_no_active_robot_departs_at_request() -> None:
    decision = earliest_start(12.5, {}, 'robot1', table({}))
    assert decision.start_time == 12.5
    assert decision.delay == 0.0
    assert decision.binding is None


def test_two_crossings_union_uses_the_gap_hull_does_not() -> None:
    """test-vectors.md two_crossings: the gap (34.688, 36.315) is safe; the hull forbids it."""
    union = [(15.312, 34.688), (36.315, 51.882)]
    data = make_delays({'ri': [[0, 0], [20, 0], [20, 16]], 'rj': [[10, -5], [10, 2], [30, 12]]},
                       windows={('ri', 'rj'): union})
    exact = earliest_start(20.0, {'ri': 0.0}, 'rj', windows_for_mode(data, 'exact'))
    hull = earliest_start(20.0, {'ri': 0.0}, 'rj', windows_for_mode(data, 'hull'))
    assert exact.start_time == 34.688
    assert exact.binding == Binding('ri', (15.312, 34.688), 34.688)
    assert hull.start_time == 51.882
    assert hull.binding is not None and hull.binding.window == (15.312, 51.882)
    # The reverse pair uses the antisymmetric windows: ri asks while rj holds a grant.
    reverse = earliest_start(-40.0, {'rj': 0.0}, 'ri', windows_for_mode(data, 'exact'))
    assert reverse.start_time == -36.315        # right end of (-51.882, -36.315)
    assert reverse.binding is not None and reverse.binding.robot == 'rj'


def test_window_end_points_are_admissible() -> None:
    windows = {('a', 'c'): [(0.0, 10.0)], ('b', 'c'): [(10.0, 20.0)]}
    decision = earliest_start(5.0, {'a': 0.0, 'b': 0.0}, 'c', table(windows))
    assert decision.start_time == 10.0       # right end of a's window = left end of b's
    assert decision.binding is not None and decision.binding.robot == 'a'


def test_before_choice_when_request_precedes_window() -> None:
    """Eq. 39: departing early enough (offset <= lower) needs no wait."""
    windows = {('a', 'c'): [(30.0, 60.0)]}
    decision = earliest_start(0.0, {'a': 0.0}, 'c', table(windows))
    assert decision.start_time == 0.0 and decision.binding is None


def test_chain_of_windows_and_binding_description() -> None:
    windows = {('robot1', 'robot3'): [(-56.07, 110.14)], ('robot2', 'robot3'): [(-92.01, 83.64)]}
    granted = {'robot1': 0.0, 'robot2': 41.56}
    decision = earliest_start(47.02, granted, 'robot3', table(windows))
    assert decision.start_time == pytest.approx(41.56 + 83.64, abs=1e-12)
    assert decision.binding is not None and decision.binding.robot == 'robot2'
    text = decision.binding.describe('robot3')
    assert text.startswith('robot3 waits for robot2: offset 83.640 s >= upper window edge')


def test_unbounded_window_infeasible_and_feasible_before() -> None:
    windows = {('a', 'c'): [(-5.0, INF)]}
    with pytest.raises(NoFeasibleStartError, match='no feasible departure for c'):
        earliest_start(0.0, {'a': 0.0}, 'c', table(windows))
    assert earliest_start(-6.0, {'a': 0.0}, 'c', table(windows)).start_time == -6.0
    both = {('a', 'c'): [(-INF, INF)]}
    with pytest.raises(NoFeasibleStartError):
        earliest_start(-1e9, {'a': 0.0}, 'c', table(both))


def test_lower_unbounded_window_waits_for_its_end() -> None:
    windows = {('a', 'c'): [(-INF, 7.5)], ('b', 'c'): [(-3.0, 2.0)]}
    decision = earliest_start(-100.0, {'a': 0.0, 'b': 6.0}, 'c', table(windows))
    assert decision.start_time == 8.0
    assert decision.binding is not None and decision.binding.robot == 'b'


def test_own_entry_and_empty_windows_ignored() -> None:
    windows = {('a', 'c'): [(0.0, 0.0), (3.0, 1.0)], ('c', 'c'): [(-10, 10)]}
    decision = earliest_start(0.5, {'a': 0.0, 'c': 0.0}, 'c', table(windows))
    assert decision.start_time == 0.5


def test_interval_union_keeps_touching_open_intervals_apart() -> None:
    assert interval_union([(3, 8), (0, 5)]) == [(0.0, 8.0)]
    assert interval_union([(5, 8), (0, 5)]) == [(0.0, 5.0), (5.0, 8.0)]
    assert interval_union([(0, 1), (2, 2), (0.5, 0.7)]) == [(0.0, 1.0)]
    with pytest.raises(InputError, match='NaN'):
        interval_union([(0.0, float('nan'))])
    with pytest.raises(InputError, match='pairs of numbers'):
        interval_union([('x', 1.0)])


def test_bad_times_are_input_errors() -> None:
    with pytest.raises(InputError, match='finite request time'):
        earliest_start(float('nan'), {}, 'a', table({}))
    with pytest.raises(InputError, match='finite start time'):
        earliest_start(0.0, {'b': INF}, 'a', table({}))


def test_windows_for_mode_rejects_unknown_mode() -> None:
    data = make_delays({'a': [[0, 0], [1, 0]], 'b': [[0, 1], [1, 1]]})
    with pytest.raises(InputError, match="'exact' or 'hull'"):
        windows_for_mode(data, 'bogus')


def test_horizon_is_latest_right_end() -> None:
    windows = {('a', 'b'): [(-5.0, 12.0)], ('a', 'c'): [(1.0, 30.0), (40.0, 41.0)]}
    assert horizon('a', ['a', 'b', 'c'], table(windows)) == 41.0
    assert horizon('b', ['a', 'b', 'c'], table(windows)) == -INF
    assert horizon('a', ['b'], table({('a', 'b'): [(0.0, INF)]})) == INF


def test_first_conflict_reports_window() -> None:
    windows = {('a', 'c'): [(0.0, 10.0)]}
    assert first_conflict(5.0, {'a': 1.0}, 'c', table(windows)) == ('a', (0.0, 10.0))
    assert first_conflict(11.0, {'a': 1.0}, 'c', table(windows)) is None


def test_disagreement_is_an_internal_error(monkeypatch: pytest.MonkeyPatch) -> None:
    """The production path cross-checks the LP against the rule and refuses to guess."""
    real_rule = scheduler.earliest_start_rule

    def shifted(*args, **kwargs):
        decision = real_rule(*args, **kwargs)
        return scheduler.StartDecision(decision.robot, decision.request_time,
                                       decision.start_time + 1.0, decision.binding)

    monkeypatch.setattr(scheduler, 'earliest_start_rule', shifted)
    with pytest.raises(SchedulerError, match='disagree'):
        scheduler.earliest_start(0.0, {'a': 0.0}, 'c', table({('a', 'c'): [(-1.0, 2.0)]}))


def test_unknown_highs_option_falls_back_to_plain_exact_options(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """An older HiGHS without the speed option: exact options only, same answers."""
    monkeypatch.setattr(scheduler, '_FAST_OPTIONS', {'no_such_highs_option': False})
    scheduler._highs_options.cache_clear()
    try:
        assert scheduler._highs_options() == {'mip_rel_gap': 0.0, 'presolve': True}
        windows = {('a', 'c'): [(-1.0, 2.0), (3.0, 9.0)], ('b', 'c'): [(0.0, 3.5)]}
        decision = earliest_start(0.0, {'a': 0.0, 'b': 0.0}, 'c', table(windows))
        assert decision.start_time == 9.0
    finally:
        scheduler._highs_options.cache_clear()


def test_near_coincident_ends_are_decided_exactly() -> None:
    """A window opening 5e-7 s before another closes is below HiGHS's tolerance."""
    windows = {('a', 'c'): [(0.0, 5.0)], ('b', 'c'): [(5.0 - 5e-7, 9.0)]}
    decision = earliest_start(1.0, {'a': 0.0, 'b': 0.0}, 'c', table(windows))
    assert decision.start_time == 9.0
    assert not forbidden(decision.start_time, {'a': 0.0, 'b': 0.0}, 'c', windows)


def test_wall_clock_magnitudes_keep_the_offset_outside() -> None:
    """At t ~ 1.8e9 s one ulp is 2.4e-7 s: the granted offset must still be >= hi."""
    s = 1797164507.322615862
    lo, hi = -1.8020617943549917, 8.039863704311994
    decision = earliest_start(s + 1.0, {'a': s}, 'c', table({('a', 'c'): [(lo, hi)]}))
    assert decision.start_time - s >= hi
    assert decision.binding is not None and decision.binding.offset >= hi
    assert not forbidden(decision.start_time, {'a': s}, 'c', {('a', 'c'): [(lo, hi)]})


# --- property tests ------------------------------------------------------------------------

GRID = 64.0          # times on a 1/64 s grid are exact binary fractions: no rounding at all


def grid_time(low: int, high: int) -> st.SearchStrategy[float]:
    return st.integers(low * int(GRID), high * int(GRID)).map(lambda k: k / GRID)


@st.composite
def scenarios(draw, time_strategy=None, allow_inf: bool = True):
    """Random granted robots with random raw (possibly overlapping) windows towards 'new'."""
    times = grid_time(-200, 200) if time_strategy is None else time_strategy
    count = draw(st.integers(0, 6))
    granted: dict[str, float] = {}
    windows: dict[tuple[str, str], list[Interval]] = {}
    for k in range(count):
        name = f'g{k}'
        granted[name] = draw(times)
        intervals = []
        for _ in range(draw(st.integers(0, 4))):
            a, b = draw(times), draw(times)
            if a == b:
                continue
            intervals.append((min(a, b), max(a, b)))
        if allow_inf and intervals and draw(st.integers(0, 9)) == 0:
            lo, hi = intervals[0]
            intervals[0] = (-INF, hi) if draw(st.booleans()) else (lo, INF)
        windows[(name, 'new')] = intervals
    request = draw(times)
    return request, granted, windows


def check_admissible_and_earliest(request: float, granted: dict[str, float],
                                  windows: dict, start: float) -> None:
    assert start >= request
    assert not forbidden(start, granted, 'new', windows)
    # No earlier admissible time: a fine grid on [request, start) and every window end there.
    probes = list(np.linspace(request, start, 801)[:-1]) if start > request else []
    for lo_hi in windows.values():
        for lo, hi in lo_hi:
            for other, s in granted.items():
                for end in (s + lo, s + hi):
                    if request <= end < start:
                        probes.append(end)
    for t in probes:
        assert forbidden(float(t), granted, 'new', windows), f'{t} is admissible before {start}'


@PROPERTY
@given(scenarios())
def test_lp_equals_rule_and_is_earliest_admissible(case) -> None:
    request, granted, windows = case
    windows_of = table(windows)
    try:
        rule = earliest_start_rule(request, granted, 'new', windows_of)
    except NoFeasibleStartError:
        with pytest.raises(NoFeasibleStartError):
            earliest_start_lp(request, granted, 'new', windows_of)
        finite = [s + e for (g, _), ivs in windows.items() for lo, hi in ivs
                  for e in (lo, hi) for s in [granted[g]] if math.isfinite(e)]
        for t in np.linspace(request, max(finite + [request]) + 50.0, 400):
            assert forbidden(float(t), granted, 'new', windows)
        return
    lp = earliest_start_lp(request, granted, 'new', windows_of)
    assert lp.start_time == rule.start_time          # exact on grid data
    decision = earliest_start(request, granted, 'new', windows_of)
    assert decision.start_time == lp.start_time
    check_admissible_and_earliest(request, granted, windows, decision.start_time)
    if decision.binding is None:
        assert decision.start_time == request
    else:
        b = decision.binding
        assert b.edge == 'upper'
        assert granted[b.robot] + b.window[1] == decision.start_time
        assert b.window in interval_union(windows[(b.robot, 'new')])


@PROPERTY
@given(scenarios(time_strategy=st.floats(-500.0, 500.0, allow_nan=False,
                                         allow_infinity=False)))
def test_lp_agrees_with_rule_on_arbitrary_floats(case) -> None:
    """No grid: ends may coincide up to rounding; the cut loop keeps the LP exact."""
    request, granted, windows = case
    windows_of = table(windows)
    try:
        decision = earliest_start(request, granted, 'new', windows_of)
    except NoFeasibleStartError:
        with pytest.raises(NoFeasibleStartError):
            earliest_start_rule(request, granted, 'new', windows_of)
        return
    rule = earliest_start_rule(request, granted, 'new', windows_of)
    assert abs(decision.start_time - rule.start_time) <= AGREEMENT_TOLERANCE
    assert not forbidden(decision.start_time, granted, 'new', windows)
    assert decision.start_time >= request


@PROPERTY
@given(scenarios(time_strategy=st.floats(-500.0, 500.0, allow_nan=False,
                                         allow_infinity=False)),
       st.floats(1.0e9, 2.0e9))
def test_offsets_outside_windows_at_wall_clock_times(case, base: float) -> None:
    """Shifted to ROS wall time: every granted offset t - s_g is <= lo or >= hi."""
    request, granted, windows = case
    granted = {g: base + s for g, s in granted.items()}
    try:
        decision = earliest_start(base + request, granted, 'new', table(windows))
    except NoFeasibleStartError:
        return
    for (other, _), intervals in windows.items():
        for lo, hi in intervals:
            offset = decision.start_time - granted[other]
            assert offset <= lo or offset >= hi


@st.composite
def fleets(draw):
    """Return A fixture fleet with random finite windows, a granted set and a requester."""
    count = draw(st.integers(2, 5))
    robots = [f'r{k}' for k in range(count)]
    times = grid_time(-150, 150)
    windows: dict[tuple[str, str], list[Interval]] = {}
    for i in range(count):
        for j in range(i + 1, count):
            ends = sorted(set(draw(st.lists(times, min_size=0, max_size=6))))
            pairs = [(ends[k], ends[k + 1]) for k in range(0, len(ends) - 1, 2)]
            if pairs:
                windows[(robots[i], robots[j])] = pairs
    data = make_delays({r: [[0.0, float(k)], [10.0, float(k)]] for k, r in enumerate(robots)},
                       windows=windows)
    robot = draw(st.sampled_from(robots))
    granted = {r: draw(times) for r in robots if r != robot and draw(st.booleans())}
    return data, robot, granted, draw(times)


@PROPERTY
@given(fleets())
def test_hull_mode_is_safe_and_never_earlier_than_exact(case) -> None:
    data, robot, granted, request = case
    union_windows = {(g, robot): data.pair_windows(g, robot) for g in granted}
    exact = earliest_start(request, granted, robot, windows_for_mode(data, 'exact'))
    hull = earliest_start(request, granted, robot, windows_for_mode(data, 'hull'))
    hull_windows = {(g, robot): [data.pair_hull(g, robot)] for g in granted
                    if data.pair_hull(g, robot) is not None}
    # Hull windows contain the union, so the hull start is admissible for both...
    assert not forbidden(hull.start_time, granted, robot, hull_windows)
    assert not forbidden(hull.start_time, granted, robot, union_windows)
    assert not forbidden(exact.start_time, granted, robot, union_windows)
    # ...and its feasible set is smaller, so it never departs earlier.
    assert hull.start_time >= exact.start_time
    for g in granted:
        hull_pair = data.pair_hull(g, robot)
        if hull_pair is not None:
            lo, hi = hull_pair
            offset = hull.start_time - granted[g]
            assert offset <= lo or offset >= hi      # eq. 39 or eq. 41, (36) convention


# --- grant book: idempotency, expiry, modes (pure) ------------------------------------------

def book_fixture(windows: dict, mode: str = 'exact') -> GrantBook:
    """Three robots; a: 100 s line, b: 50 s line, c: 20 s line (0.2 m/s)."""
    data = make_delays({'a': [[0, 0], [20, 0]], 'b': [[0, 1], [10, 1]], 'c': [[0, 2], [4, 2]]},
                       windows=windows)
    return GrantBook.from_delays(data, mode)


def test_book_idempotent_while_grant_stands() -> None:
    book = book_fixture({('a', 'b'): [(-10.0, 30.0)]})
    first = book.request('a', 0.0)
    assert first.new and first.grant.sequence == 1
    again = book.request('a', 42.0)
    assert not again.new and again.grant == first.grant
    second = book.request('b', 5.0)
    assert second.new and second.grant.start_time == 30.0
    assert second.grant.binding == Binding('a', (-10.0, 30.0), 30.0)
    assert book.request('b', 6.0).grant == second.grant


def test_book_expiry_needs_arrival_and_every_window_passed() -> None:
    """Grant of a (100 s trajectory) with windows towards b up to +150 s and c up to 40 s."""
    book = book_fixture({('a', 'b'): [(-10.0, 150.0)], ('a', 'c'): [(0.0, 40.0)]})
    grant = book.request('a', 0.0).grant
    assert book.expiry_time(grant) == 150.0
    assert book.counts(grant, 100.0)          # still driving (arrives at 100 s)
    assert book.counts(grant, 149.9)          # arrived, but b's window is still open
    assert not book.counts(grant, 150.0)      # open window: t = 150 is already admissible
    assert book.state_of('a', -1.0) == 'waiting'
    assert book.state_of('a', 50.0) == 'running'
    assert book.state_of('a', 120.0) == 'done'
    assert book.state_of('b', 0.0) == 'idle'
    # While the grant counts, b waits for it; once expired, it is ignored.
    assert book.request('b', 120.0).grant.start_time == 150.0
    assert book.active(200.0) == {'b': 150.0}
    # After expiry the robot may request a new departure.
    renewed = book.request('a', 151.0)
    assert renewed.new and renewed.grant.sequence == 3 and renewed.grant.request_time == 151.0


def test_book_horizon_uses_reverse_pairs_and_infinite_windows_never_expire() -> None:
    # Windows are given as (b, a): the book must see a's windows through antisymmetry.
    book = book_fixture({('b', 'a'): [(-80.0, 5.0)]})
    grant = book.request('a', 0.0).grant
    assert book.expiry_time(grant) == 100.0         # max(duration 100, hi 80)
    book_inf = book_fixture({('a', 'c'): [(-5.0, INF)]})
    g = book_inf.request('a', 0.0).grant
    assert book_inf.counts(g, 1e9) and book_inf.expiry_time(g) == INF


def test_book_mode_switch_applies_to_new_grants() -> None:
    book = book_fixture({('a', 'b'): [(-10.0, 10.0), (20.0, 30.0)]})
    book.request('a', 0.0)
    book.mode = 'hull'
    hull = book.request('b', 15.0).grant
    assert hull.start_time == 30.0 and hull.mode == 'hull'
    exact_book = book_fixture({('a', 'b'): [(-10.0, 10.0), (20.0, 30.0)]})
    exact_book.request('a', 0.0)
    assert exact_book.request('b', 15.0).grant.start_time == 15.0
    with pytest.raises(InputError, match="'exact' or 'hull'"):
        book.mode = 'bogus'


def test_book_rejects_unknown_robot_and_bad_time() -> None:
    book = book_fixture({})
    with pytest.raises(InputError, match='robot not in the delays file'):
        book.request('ghost', 0.0)
    with pytest.raises(InputError, match='finite time'):
        book.request('a', float('nan'))


def test_book_infeasible_request_is_not_granted() -> None:
    book = book_fixture({('a', 'c'): [(-5.0, INF)]})
    book.request('a', 0.0)
    with pytest.raises(NoFeasibleStartError):
        book.request('c', 0.0)
    assert book.grant_of('c') is None


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.integers(0, 2 ** 32 - 1))
def test_book_random_sequences_keep_every_counting_pair_outside_windows(seed: int) -> None:
    """
    Check random requests over time (with expiry).

    A new grant is outside every window of every grant that counted when it was given,
    in both modes.
    """
    rng = np.random.default_rng(seed)
    robots = ['a', 'b', 'c']
    windows = {}
    for i in range(3):
        for j in range(i + 1, 3):
            c = float(rng.uniform(-60, 60))
            w = float(rng.uniform(1, 40))
            windows[(robots[i], robots[j])] = [(round(c - w, 2), round(c + w, 2))]
    for mode in ('exact', 'hull'):
        book = book_fixture(windows, mode)
        now = 0.0
        for _ in range(12):
            now += float(rng.exponential(30.0))
            robot = robots[int(rng.integers(3))]
            active = book.active(now, exclude=robot)
            previous = book.grant_of(robot)
            outcome = book.request(robot, now)
            if not outcome.new:          # idempotent only while the grant still counts
                assert outcome.grant == previous and book.counts(previous, now)
                continue
            assert previous is None or not book.counts(previous, now)
            grant = outcome.grant
            assert grant.start_time >= now
            for other, start in active.items():
                for lo, hi in book.windows_of(mode)(other, robot):
                    assert not (start + lo < grant.start_time < start + hi)
