"""Departure tolerance: derived from the windows' slack, and the widening it implies."""

import math

from skidsync_ros.core.offline.pipeline import default_departure_tolerance, widen_windows


def test_tolerance_is_at_least_one_period_and_a_quarter_of_the_narrowest_gap() -> None:
    windows = {('a', 'b'): [(-10.0, -2.0), (6.0, 9.0)], ('b', 'a'): [(-9.0, -6.0), (2.0, 10.0)],
               ('a', 'c'): [(0.0, 1.0)]}
    # The narrowest gap is 8 s, a quarter is 2 s, capped at 10 Ts = 1 s.
    assert default_departure_tolerance(windows, 0.1) == 1.0
    # With a 2 s gap the quarter (0.5 s) is between Ts and 10 Ts.
    narrow = {('a', 'b'): [(0.0, 1.0), (3.0, 4.0)]}
    assert math.isclose(default_departure_tolerance(narrow, 0.1), 0.5)
    # With a 0.2 s gap the tolerance is still one period.
    tight = {('a', 'b'): [(0.0, 1.0), (1.2, 4.0)]}
    assert math.isclose(default_departure_tolerance(tight, 0.1), 0.1)


def test_widening_merges_intervals_whose_gap_closes() -> None:
    windows = {('a', 'b'): [(0.0, 1.0), (1.5, 2.0), (5.0, 6.0)]}
    widened = widen_windows(windows, 0.3)
    assert widened[('a', 'b')] == [(-0.3, 2.3), (4.7, 6.3)]


def test_any_late_departure_within_tolerance_stays_outside_the_exact_windows() -> None:
    exact = [(-5.0, -1.0), (2.0, 4.0)]
    tolerance = 0.4
    widened = widen_windows({('a', 'b'): exact}, tolerance)[('a', 'b')]
    for step in range(-800, 800):
        granted = step * 0.01
        if any(lo < granted < hi for lo, hi in widened):
            continue
        for late_a in (0.0, tolerance):
            for late_b in (0.0, tolerance):
                actual = granted + late_b - late_a
                assert not any(lo < actual < hi for lo, hi in exact), (granted, actual)


def test_a_robot_that_missed_its_departure_gets_a_new_grant() -> None:
    from skidsync_ros.core.online.grants import GrantBook, TrackerReport
    from support.fixtures import make_delays
    data = make_delays({'r1': [[0.0, 0.0], [20.0, 0.0]], 'r2': [[10.0, -10.0], [10.0, 10.0]]},
                       {('r1', 'r2'): [(-9.7, 9.7)]})
    data.departure_tolerance = 0.5
    book = GrantBook.from_delays(data)
    book.report('r1', TrackerReport('T1', 'waiting', None, False), 9.0, steady=0.0)
    first = book.request('r1', 10.0).grant
    assert book.request('r1', 10.4).grant == first          # within tolerance: same grant
    # The tracker that holds the grant reports the missed departure (docs/coordinator.md:
    # a late request alone may come while the robot drives, and is refused).
    book.report('r1', TrackerReport('T1', 'missed_departure', 10_000_000_000, False), 11.9,
                steady=0.1)
    replaced = book.request('r1', 12.0)                      # missed: a new grant
    assert replaced.new and replaced.grant.start_time == 12.0
    assert replaced.grant.sequence > first.sequence
    data.departure_tolerance = 0.0                           # no tolerance known: never
    book = GrantBook.from_delays(data)
    first = book.request('r1', 10.0).grant
    assert book.request('r1', 12.0).grant == first
