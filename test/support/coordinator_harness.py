"""
The coordinator under test: its harness, its sim clock, service calls and its process.

:class:`CoordinatorHarness` is a :class:`~support.ros_harness.ThreadedRosHarness` (the
executor spins in a background thread, so a test can block on a service answer);
:func:`coordinator` adds a :class:`~skidsync_ros.nodes.coordinator.Coordinator` to it from a
delays file, :class:`SimClock` sets its sim time exactly, :func:`call` calls a
``std_srvs/Trigger`` service and waits for the answer, :func:`coordinator_process` starts
the node's ``main`` in its own process and :func:`stop` ends it with SIGINT. Used by the
coordinator, restart, departure-hold, protocol and rosutil tests and by
``benchmarks/bench_coordinator.py``.
"""

from __future__ import annotations

import os
from pathlib import Path
import signal
import subprocess
import sys
from typing import Any, Callable

from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger

from skidsync_ros.nodes.coordinator import Coordinator
from support import ros_harness
from support.ros_harness import ThreadedRosHarness

#: Wall seconds a wait for a service, an answer or a condition lasts before it fails (a
#: hang guard, not a timing threshold).
TIMEOUT = 15.0


class CoordinatorHarness(ThreadedRosHarness):
    """A Context on one DDS domain spun in a background thread, for coordinator tests."""

    guard = TIMEOUT

    def __init__(self, domain: int,
                 executor_type: Callable[..., Executor] = SingleThreadedExecutor) -> None:
        """Initialise the Context on ``domain`` with an ``executor_type`` executor."""
        super().__init__(domain, executor_type)


def wait_for(condition: Callable[[], Any], timeout: float = TIMEOUT, what: str = '') -> Any:
    """Poll ``condition()`` every 10 ms until it is true; return its value (``TIMEOUT``)."""
    return ros_harness.wait_for(condition, timeout, what)


def call(client: Any, timeout: float = TIMEOUT) -> Trigger.Response:
    """Call a ``std_srvs/Trigger`` service once and return its answer."""
    assert client.wait_for_service(timeout_sec=timeout), f'no service {client.srv_name}'
    future = client.call_async(Trigger.Request())
    wait_for(future.done, timeout, f'answer of {client.srv_name}')
    return future.result()


def coordinator(harness: ThreadedRosHarness, delays_file: Path,
                **parameters: Any) -> Coordinator:
    """Add a coordinator reading ``delays_file`` (as ``--params-file``) to ``harness``."""
    overrides = [Parameter(k, value=v) for k, v in parameters.items()]
    return harness.add(Coordinator(context=harness.context, parameter_overrides=overrides,
                                   cli_args=['--ros-args', '--params-file', str(delays_file)]))


class SimClock:
    """Publishes /clock and waits until the coordinator's clock reads the new time."""

    def __init__(self, harness: ThreadedRosHarness, target: Coordinator) -> None:
        """Add the clock's node (``test_clock``) to ``harness``; ``target`` is waited for."""
        self.harness = harness
        self.node = harness.add_tester('test_clock')
        self.target = target

    def set(self, seconds: float) -> int:
        """Set the sim time to ``seconds``; return it in nanoseconds."""
        return self.harness.set_clock(seconds, (self.target,))


def coordinator_process(delays: Path, domain: int, *extra: str) -> subprocess.Popen:
    """Start ``python -m skidsync_ros.nodes.coordinator`` on ``domain`` (pipes for output)."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED='1')
    command = [sys.executable, '-m', 'skidsync_ros.nodes.coordinator', '--ros-args',
               '--params-file', str(delays), *extra]
    return subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def stop(process: subprocess.Popen) -> tuple[str, str]:
    """End ``process`` with SIGINT (SIGKILL after 10 s); return its stdout and stderr."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            return process.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
    return process.communicate()
