"""
One in-process ROS harness for node tests: a Context and DDS domain per test, spin helpers.

A test builds a :class:`RosHarness` (usually a subclass with its topics), adds the nodes
under test and a tester node, and drives them with :meth:`RosHarness.spin_until`,
:meth:`RosHarness.drain` and :meth:`RosHarness.set_clock` (the tester publishes
``/clock``; the nodes run with ``use_sim_time``). Every harness has its own
``rclpy.Context`` on its own DDS domain, so no message, latched sample or discovery
survives from one test into the next; :func:`closing_factory` closes them after the test.

Domain ids. :func:`domain_id` hands out the ids of :data:`DOMAIN_RANGES`, one per call and
never twice in a process, to the test file that owns the range; the ranges are disjoint, so
two test files can run at the same time (another run of the suite on the machine). A file
whose range is used up fails at once naming the file and its range (widen the range here,
never reuse an id). The files that do not use the allocator yet choose their ids by hand,
outside these ranges (``grep -rn -e domain_id= -e ROS_DOMAIN_ID test benchmarks`` lists
them); a new range must avoid them too, and 181-189 are free for new harness tests.

Waiting. :meth:`RosHarness.spin_until` spins until a condition holds; its wall-clock guard
(:attr:`RosHarness.guard`) only turns a hang into a failure, it is not a timing
threshold. :meth:`RosHarness.drain` spins a fixed number of rounds to let pending callbacks
run before a test checks that nothing more arrived.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
import time
from typing import Any, Callable, Iterator, Sequence, TypeVar

from builtin_interfaces.msg import Time as TimeMsg
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from skidsync_ros.nodes.rosconv import nanoseconds_from_seconds, stamp_from_seconds

#: DDS domain ids each test file's harnesses draw from (by file name without ``.py``).
#: Each range holds exactly as many ids as the file takes (one per harness or node
#: process started), so a new test widens its file's range here.
DOMAIN_RANGES: dict[str, tuple[int, ...]] = {
    'test_tracker_node': tuple(range(60, 70)),
    'test_monitor_node': (*range(100, 105), 121),
    'test_faults': tuple(range(105, 114)),
    'test_ros_harness': (180,),
    'test_diagnostics': tuple(range(210, 215)),
    'test_route_mode': tuple(range(220, 230)),
}
#: Largest DDS domain id ROS 2 accepts.
DOMAIN_ID_MAX = 232

_handed_out: dict[str, int] = {}

NodeType = TypeVar('NodeType', bound=Node)
HarnessType = TypeVar('HarnessType', bound='RosHarness')


def domain_id(owner: str) -> int:
    """
    Return the next unused DDS domain id of ``owner``'s range in :data:`DOMAIN_RANGES`.

    ``owner`` is the test file (``__file__``) or its name without ``.py``.

    Raises
    ------
    KeyError
        a file without a range.
    RuntimeError
        every id of the range has been handed out in this process.

    """
    name = Path(owner).stem
    if name not in DOMAIN_RANGES:
        raise KeyError(f'{name} has no DDS domain range: add one to DOMAIN_RANGES in '
                       f'test/support/ros_harness.py')
    ids = DOMAIN_RANGES[name]
    used = _handed_out.get(name, 0)
    if used >= len(ids):
        raise RuntimeError(f'{name} has used all {len(ids)} DDS domain ids of its range '
                           f'{ids}: widen its DOMAIN_RANGES entry in '
                           f'test/support/ros_harness.py (an id is never reused)')
    _handed_out[name] = used + 1
    return ids[used]


def stamp(seconds: float) -> TimeMsg:
    """Return the builtin_interfaces/Time of ``seconds``, rounded to the nanosecond."""
    return stamp_from_seconds(seconds)


class RosHarness:
    """
    An rclpy Context on one DDS domain with a single-threaded executor and its nodes.

    Subclasses create their nodes and add them with :meth:`add` (in the order the executor
    should see them), then call :meth:`add_tester` for the node that publishes test inputs
    and ``/clock``.
    """

    #: Wall seconds :meth:`spin_until` waits before failing (a hang guard, not a threshold).
    guard: float = 20.0
    #: Rounds of :meth:`drain` by default (each spins at most 10 ms).
    drain_rounds: int = 30

    def __init__(self, domain: int) -> None:
        """Initialise rclpy in a new Context on DDS domain ``domain``."""
        self.domain_id = domain
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.nodes: list[Node] = []
        #: Nodes on sim time that every :meth:`set_clock` waits for.
        self.sim_time_nodes: list[Node] = []
        #: Sim time last published on ``/clock`` by :meth:`set_clock`, s.
        self.now = 0.0
        self.tester: Node
        self.clock_pub: Any = None

    def add(self, node: NodeType, sim_time: bool = False) -> NodeType:
        """
        Spin ``node`` with the harness's executor; it is destroyed by :meth:`close`.

        With ``sim_time``, every :meth:`set_clock` waits until the node reads the new time.
        """
        self.nodes.append(node)
        self.executor.add_node(node)
        if sim_time:
            self.sim_time_nodes.append(node)
        return node

    def add_tester(self, name: str = 'tester') -> Node:
        """Add the tester node (wall clock) with its ``/clock`` publisher; return it."""
        self.tester = self.add(Node(name, context=self.context))
        self.clock_pub = self.tester.create_publisher(Clock, '/clock', 10)
        return self.tester

    def close(self) -> None:
        """Destroy the nodes, stop the executor and shut the Context down."""
        for node in self.nodes:
            self.executor.remove_node(node)
            node.destroy_node()
        self.executor.shutdown()
        rclpy.shutdown(context=self.context)

    def spin_until(self, condition: Callable[[], Any], timeout: float | None = None) -> None:
        """
        Spin until ``condition()`` is true.

        The wall-clock guard (``timeout``, default :attr:`guard`) only turns a hang into a
        failure (AssertionError).
        """
        deadline = time.monotonic() + (self.guard if timeout is None else timeout)
        while not condition():
            assert time.monotonic() < deadline, 'condition not reached'
            self.executor.spin_once(timeout_sec=0.01)

    def drain(self, rounds: int | None = None) -> None:
        """Spin ``rounds`` times (default :attr:`drain_rounds`) for pending callbacks."""
        for _ in range(self.drain_rounds if rounds is None else rounds):
            self.executor.spin_once(timeout_sec=0.01)

    def set_clock(self, seconds: float, nodes: Sequence[Node] = ()) -> None:
        """
        Publish ``/clock`` = ``seconds``; spin until the sim-time nodes read it.

        The nodes waited for are those added with ``sim_time`` and ``nodes``.
        """
        self.now = seconds
        self.clock_pub.publish(Clock(clock=stamp(seconds)))
        target = nanoseconds_from_seconds(seconds)
        waited = (*self.sim_time_nodes, *nodes)
        self.spin_until(lambda: all(node.get_clock().now().nanoseconds == target
                                    for node in waited))


@contextlib.contextmanager
def closing_factory(make: Callable[..., HarnessType]) -> Iterator[Callable[..., HarnessType]]:
    """
    Yield ``make`` wrapped so that every harness it made is closed on exit.

    For a pytest fixture: ``with closing_factory(lambda **kw: Harness(tmp_path, **kw)) as
    factory: yield factory``.
    """
    made: list[HarnessType] = []

    def factory(*args: Any, **kwargs: Any) -> HarnessType:
        made.append(make(*args, **kwargs))
        return made[-1]

    try:
        yield factory
    finally:
        for harness in made:
            harness.close()
