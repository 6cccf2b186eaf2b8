"""
One in-process ROS harness for node tests: a Context and DDS domain per test, spin helpers.

A test builds a :class:`RosHarness` (usually a subclass with its topics), adds the nodes
under test and a tester node, and drives them with :meth:`RosHarness.spin_until`,
:meth:`RosHarness.drain` and :meth:`RosHarness.set_clock` (the tester publishes
``/clock``; the nodes run with ``use_sim_time``). Every harness has its own
``rclpy.Context`` on its own DDS domain, so no message, latched sample or discovery
survives from one test into the next; :func:`closing_factory` closes them after the test.
:class:`ThreadedRosHarness` spins its executor in a background thread instead, for tests
that block on a service answer or run a command-line tool in the test's own thread
(``test/support/coordinator_harness.py`` builds the coordinator's harness on it).

Domain ids. :func:`domain_id` hands out the ids of :data:`DOMAIN_RANGES`, one per call and
never twice in a process, to the test file that owns the range (:func:`domain_ids` several
at once: the alternatives of one run that claims the first free one); the ranges are
disjoint, so two test files can run at the same time. A file whose range is used up fails
at once naming the file and its range (widen the range here, never reuse an id). Every id
handed out is also held with the experiment tool's lock (an exclusive ``flock`` per id,
:func:`skidsync_ros.tools.experiment.claim_domain`) until the test module ends
(:func:`release_domains`, called by ``test/conftest.py``), waiting while another process
holds it: two runs of the suite at once (two clones on one machine, a stress run beside
CI) take turns on a domain instead of meeting in it, for loopback discovery makes every
process of a domain a peer. :func:`claimed_domain` and ``exclusive=True`` reuse a hold this
process already has. The benchmarks and the experiment tool
use ids outside these ranges (``grep -rn -e domain_id= -e ROS_DOMAIN_ID -e DOMAIN
benchmarks skidsync_ros/tools``); ids 181-189 are free for new harness tests.

Waiting. :meth:`RosHarness.spin_until` spins until a condition holds; its wall-clock guard
(:attr:`RosHarness.guard`) only turns a hang into a failure, it is not a timing
threshold. :meth:`RosHarness.drain` spins a fixed number of rounds to let pending callbacks
run before a test checks that nothing more arrived. A subclass that must act between two
spins (a lockstep participant that acknowledges, a check that its processes still run)
overrides :meth:`RosHarness.spin_once`, and :meth:`RosHarness.describe` to say what it saw
when the guard fails.

Importing. ``test/`` is not a package: pytest puts it on ``sys.path`` (the ``prepend``
import mode puts the first directory without ``__init__.py`` above a test file there), so
the tests import ``support.ros_harness``. The name ``test`` belongs to the standard
library's own test package, so nothing imports ``test.support``; a benchmark run as
``python benchmarks/x.py`` loads the package by its path (``test/support/__init__.py``).
"""

from __future__ import annotations

import contextlib
from pathlib import Path
import threading
import time
from typing import Any, Callable, IO, Iterator, Optional, Sequence, TypeVar

from builtin_interfaces.msg import Time as TimeMsg
import rclpy
from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from skidsync_ros.nodes.rosconv import nanoseconds_from_seconds, stamp_from_seconds

#: DDS domain ids each test file's harnesses draw from (by file name without ``.py``).
#: Each range holds exactly as many ids as the file takes (one per harness or node
#: process started), so a new test widens its file's range here.
DOMAIN_RANGES: dict[str, tuple[int, ...]] = {
    'test_tracker_node': tuple(range(60, 70)),
    'test_monitor_node': (*range(100, 105), 121, 97),
    'test_faults': tuple(range(105, 114)),
    'test_ros_harness': (180,),
    'test_coordinator': (*range(20, 30), 93, 94, 95),
    'test_coordinator_restart': tuple(range(30, 35)),
    'test_departure_hold': (96,),
    'test_rosutil': tuple(range(172, 178)),
    'test_node_hardening': (*range(150, 160), *range(190, 195), *range(122, 137)),
    'test_diagnostics': tuple(range(210, 215)),
    'test_bag_recording': (200, 201),
    'test_simulation_node': (*range(40, 60), *range(164, 170), 137),
    # Each run claims the first free of two (in-process) or three (processes) ids.
    'test_closed_loop': (90, 91, 92, *range(160, 164)),
    'test_delays_file': (114, 115, 116),
    'test_launch_file': (170, 171, *range(70, 78)),
    # Not converted yet: test_protocol_adversarial.py passes these ids by hand.
    'test_protocol_adversarial': tuple(range(140, 150)),
    'test_route_mode': (*range(220, 230), 98),
    # Passed to the experiment tool as --domain-ids (its own lock claims them).
    'test_experiment_routes': tuple(range(10, 20)),
    'test_tracker_route': tuple(range(181, 186)),
}
#: Largest DDS domain id ROS 2 accepts.
DOMAIN_ID_MAX = 232

_handed_out: dict[str, int] = {}
#: Domain locks this process holds: id -> the locked file (:func:`_hold`).
_held: dict[int, IO[str]] = {}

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
    _hold(ids[used])
    return ids[used]


def _hold(domain: int, wait: float = 900.0) -> None:
    """
    Hold ``domain``'s lock in this process (see the module docstring); wait while it is taken.

    ``wait`` wall seconds is a hang guard: another run of the suite holds an id for at most
    one test module.
    """
    if domain in _held:
        return
    from skidsync_ros.tools.experiment import claim_domain
    _, lock = claim_domain([domain], 0, time.monotonic() + wait)
    _held[domain] = lock


def release_domains() -> None:
    """Release every domain lock this process holds (the end of a test module)."""
    while _held:
        _, lock = _held.popitem()
        lock.close()


def domain_ids(owner: str, count: int) -> tuple[int, ...]:
    """Return the next ``count`` unused ids of ``owner``'s range (:func:`domain_id`)."""
    return tuple(domain_id(owner) for _ in range(count))


@contextlib.contextmanager
def claimed_domain(ids: Sequence[int], wait: float = 600.0) -> Iterator[int]:
    """
    Hold the first free DDS domain of ``ids`` while the block runs; yield it.

    The lock is :func:`skidsync_ros.tools.experiment.claim_domain`'s, so a test, another run
    of the suite and an experiment never share a domain. Waits up to ``wait`` wall seconds
    while all of ``ids`` are held (a hang guard).
    """
    held = [domain for domain in ids if domain in _held]
    if held:                     # handed out by domain_id: this process holds it already
        yield held[0]
        return
    from skidsync_ros.tools.experiment import claim_domain
    domain, lock = claim_domain(list(ids), 0, time.monotonic() + wait)
    _held[domain] = lock
    try:
        yield domain
    finally:
        if _held.get(domain) is lock:
            del _held[domain]
        lock.close()


def wait_for(condition: Callable[[], Any], timeout: float, what: str = '',
             period: float = 0.01) -> Any:
    """
    Poll ``condition()`` every ``period`` s, without spinning, until it is true; return it.

    For conditions that other threads or processes make true (an executor spinning in a
    background thread, the DDS graph); ``timeout`` only turns a hang into a failure.
    """
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(period)
    raise AssertionError(f'timed out waiting for {what or condition}')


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
    #: Wall seconds :meth:`spin_once` waits for work.
    spin_timeout: float = 0.01
    #: Wall seconds an ``exclusive`` harness waits while another run holds its domain
    #: (a hang guard).
    claim_wait: float = 600.0

    def __init__(self, domain: int,
                 executor_type: Callable[..., Executor] = SingleThreadedExecutor,
                 exclusive: bool = False) -> None:
        """
        Initialise rclpy in a new Context on DDS domain ``domain``.

        ``executor_type`` makes the executor from the context (an rclpy executor class).
        With ``exclusive``, first claim the domain with the experiment tool's lock, waiting
        while another run of the suite or an experiment holds it.
        """
        self.domain_id = domain
        self._claim = contextlib.ExitStack()
        if exclusive:
            self._claim.enter_context(claimed_domain([domain], self.claim_wait))
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.executor = executor_type(context=self.context)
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

    def node(self, name: str, **kwargs: Any) -> Node:
        """Add a plain node ``name`` (keyword arguments go to ``Node``); return it."""
        return self.add(Node(name, context=self.context, **kwargs))

    def add_tester(self, name: str = 'tester') -> Node:
        """Add the tester node (wall clock) with its ``/clock`` publisher; return it."""
        self.tester = self.node(name)
        self.clock_pub = self.tester.create_publisher(Clock, '/clock', 10)
        return self.tester

    def close(self) -> None:
        """Destroy the nodes, stop the executor and shut the Context down."""
        for node in self.nodes:
            self.executor.remove_node(node)
            node.destroy_node()
        self.executor.shutdown()
        rclpy.shutdown(context=self.context)
        self._release_domain()

    def _release_domain(self) -> None:
        """Release the domain lock of an ``exclusive`` harness."""
        self._claim.close()

    def spin_once(self) -> None:
        """Run at most one callback, waiting up to :attr:`spin_timeout` for one."""
        self.executor.spin_once(timeout_sec=self.spin_timeout)

    def describe(self) -> str:
        """Say what the harness saw, for the failure of :meth:`spin_until`'s guard."""
        return ''

    def spin_until(self, condition: Callable[[], Any], timeout: Optional[float] = None,
                   what: str = 'condition') -> None:
        """
        Spin (:meth:`spin_once`) until ``condition()`` is true.

        The wall-clock guard (``timeout``, default :attr:`guard`) only turns a hang into a
        failure: an AssertionError ``'<what> not reached'`` and :meth:`describe`.
        """
        if not self.spin_until_or_guard(condition, timeout):
            raise AssertionError(f'{what} not reached{self.describe()}')

    def spin_until_or_guard(self, condition: Callable[[], Any],
                            timeout: Optional[float] = None) -> bool:
        """
        Spin until ``condition()`` is true or the guard runs out; return ``condition()``.

        For a test that reports more than :meth:`spin_until` would (a process's output)
        when the condition is never reached.
        """
        deadline = time.monotonic() + (self.guard if timeout is None else timeout)
        while not condition():
            if time.monotonic() >= deadline:
                return bool(condition())
            self.spin_once()
        return True

    def drain(self, rounds: Optional[int] = None) -> None:
        """Spin ``rounds`` times (default :attr:`drain_rounds`) for pending callbacks."""
        for _ in range(self.drain_rounds if rounds is None else rounds):
            self.executor.spin_once(timeout_sec=0.01)

    def set_clock(self, seconds: float, nodes: Sequence[Node] = ()) -> int:
        """
        Publish ``/clock`` = ``seconds``; spin until the sim-time nodes read it.

        The nodes waited for are those added with ``sim_time`` and ``nodes``. Return the
        time in nanoseconds.
        """
        self.now = seconds
        self.clock_pub.publish(Clock(clock=stamp(seconds)))
        target = nanoseconds_from_seconds(seconds)
        waited = (*self.sim_time_nodes, *nodes)
        self.spin_until(lambda: all(node.get_clock().now().nanoseconds == target
                                    for node in waited))
        return target


class ThreadedRosHarness(RosHarness):
    """
    A :class:`RosHarness` whose executor spins in a background thread from the start.

    The test's own thread only waits: :meth:`spin_until` polls its condition every 10 ms,
    :meth:`set_clock` publishes ``/clock`` again at every poll until the nodes read it
    (the first sample may go out before the subscription has matched). For tests that
    block on a service answer, or run a command-line tool in this thread against the
    harness's nodes.
    """

    #: Wall seconds between two polls of :meth:`spin_until`.
    poll_period: float = 0.01

    def __init__(self, domain: int,
                 executor_type: Callable[..., Executor] = SingleThreadedExecutor,
                 exclusive: bool = False) -> None:
        """Initialise the Context (:class:`RosHarness`) and start spinning."""
        super().__init__(domain, executor_type, exclusive)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # noqa: B902 - shutdown races end the spin
            pass

    def close(self) -> None:
        """Stop spinning, destroy the nodes and shut the Context down."""
        self.executor.shutdown(timeout_sec=5.0)
        self.thread.join(timeout=5.0)
        for node in self.nodes:
            node.destroy_node()
        rclpy.shutdown(context=self.context)
        self._release_domain()

    def spin_once(self) -> None:
        """Wait :attr:`poll_period` (the background thread spins)."""
        time.sleep(self.poll_period)

    def drain(self, rounds: Optional[int] = None) -> None:
        """Wait as long as ``rounds`` rounds of :meth:`RosHarness.drain` may take."""
        time.sleep(0.01 * (self.drain_rounds if rounds is None else rounds))

    def set_clock(self, seconds: float, nodes: Sequence[Node] = ()) -> int:
        """Publish ``/clock`` = ``seconds`` until the sim-time nodes read it; return ns."""
        self.now = seconds
        message = Clock(clock=stamp(seconds))
        target = nanoseconds_from_seconds(seconds)
        waited = (*self.sim_time_nodes, *nodes)

        def reached() -> bool:
            self.clock_pub.publish(message)
            return all(node.get_clock().now().nanoseconds == target for node in waited)
        self.spin_until(reached, what=f'sim time {seconds}')
        return target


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
