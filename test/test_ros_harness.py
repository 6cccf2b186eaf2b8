"""Tests of test/support/ros_harness.py: the domain-id allocator and the spin helpers."""

from __future__ import annotations

from pathlib import Path
import subprocess
import sys

import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter

from support import ros_harness
from support.ros_harness import (claimed_domain, closing_factory, domain_id, RosHarness,
                                 stamp)


@pytest.mark.pure
def test_domain_ranges_are_disjoint_valid_ids() -> None:
    """No id belongs to two files; every id is one ROS 2 accepts."""
    seen: dict[int, str] = {}
    for owner, ids in ros_harness.DOMAIN_RANGES.items():
        assert len(set(ids)) == len(ids), owner
        for number in ids:
            assert 0 <= number <= ros_harness.DOMAIN_ID_MAX, (owner, number)
            assert seen.setdefault(number, owner) == owner, (number, seen[number], owner)


@pytest.mark.pure
def test_domain_ids_are_handed_out_once_then_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    """Each id once, in order; the call after the last names the file and its range."""
    monkeypatch.setitem(ros_harness.DOMAIN_RANGES, 'test_example', (186, 187))
    monkeypatch.setattr(ros_harness, '_handed_out', {})
    assert domain_id('test_example') == 186
    assert domain_id(str(Path('/any/where/test_example.py'))) == 187
    with pytest.raises(RuntimeError, match=r'test_example has used all 2 .*\(186, 187\)'):
        domain_id('test_example')
    with pytest.raises(KeyError, match='test_unknown has no DDS domain range'):
        domain_id('test_unknown.py')


PROBE_CLAIM = """
import sys, time
from skidsync_ros.tools.experiment import claim_domain
try:
    claim_domain([int(sys.argv[1])], 0, time.monotonic())
except Exception as error:
    print('taken:', type(error).__name__)
else:
    print('free')
"""


def _other_process_sees(domain: int) -> str:
    """Return what another process's claim of ``domain`` gives: 'free' or 'taken: ...'."""
    result = subprocess.run([sys.executable, '-c', PROBE_CLAIM, str(domain)],
                            capture_output=True, text=True, timeout=60, check=True)
    return result.stdout.strip()


@pytest.mark.pure
def test_a_handed_out_id_is_held_against_other_processes_until_released(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Another run of the suite waits for an id this process holds; the hold is reused."""
    monkeypatch.setitem(ros_harness.DOMAIN_RANGES, 'test_example', (188, 189))
    monkeypatch.setattr(ros_harness, '_handed_out', {})
    ros_harness.release_domains()
    assert _other_process_sees(188) == 'free'
    assert domain_id('test_example') == 188
    assert _other_process_sees(188) == 'taken: RunError'
    assert _other_process_sees(189) == 'free'
    with claimed_domain([188]) as held:       # the hold of this process, not a second lock
        assert held == 188
    assert _other_process_sees(188) == 'taken: RunError'
    with claimed_domain([189]) as claimed:    # not handed out: claimed for the block only
        assert claimed == 189
        assert _other_process_sees(189) == 'taken: RunError'
    assert _other_process_sees(189) == 'free'
    ros_harness.release_domains()
    assert _other_process_sees(188) == 'free'


@pytest.mark.ros
def test_harness_spins_sets_the_clock_and_closes() -> None:
    """set_clock reaches a sim-time node; spin_until fails on a hang; close shuts down."""
    with closing_factory(lambda: RosHarness(domain_id(__file__))) as make:
        harness = make()
        sim = harness.add(Node('sim_time_node', context=harness.context,
                               parameter_overrides=[Parameter('use_sim_time', value=True)]),
                          sim_time=True)
        harness.add_tester()
        harness.spin_until(lambda: harness.clock_pub.get_subscription_count() > 0)
        harness.set_clock(12.000000005)
        assert sim.get_clock().now().nanoseconds == 12_000_000_005
        assert harness.now == 12.000000005
        assert (stamp(12.000000005).sec, stamp(12.000000005).nanosec) == (12, 5)
        harness.drain(3)
        with pytest.raises(AssertionError, match='condition not reached'):
            harness.spin_until(lambda: False, timeout=0.05)
    assert not harness.context.ok()
