"""
Shared pytest set-up: DDS discovery stays on this machine, figures render headless, markers.

Markers (``-m`` selects by them):

- ``pure``: no rclpy Context, no node, no DDS (core code, conversions of messages);
- ``ros``: rclpy nodes in this process (one Context and DDS domain per test,
  ``test/support/ros_harness.py``);
- ``multiprocess``: starts other processes that join DDS (a node's ``main``, a killed
  tracker); slower, and the first to suffer on a loaded machine.

A test may carry both ``ros`` and ``multiprocess``.

Imports. ``test/`` has no ``__init__.py``: pytest's default ``prepend`` import mode puts the
first directory above a test file without one (``test/`` itself) at the front of
``sys.path``, so every test imports the shared helpers as ``support.<module>``
(``test/support``: harnesses, fixtures, regression files, stand-ins) and no test edits
``sys.path``.
"""

import os
import signal
import sys
from typing import Iterator

import pytest

# Set before rclpy is imported anywhere: DDS must never send traffic off this machine.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('MPLBACKEND', 'Agg')

# A run started in the background by a non-interactive shell (``pytest ... &`` in a script,
# as scripts/stress_tests.sh does) inherits SIGINT ignored, and so would every process a
# test starts: a tool that stops on SIGINT through Python's KeyboardInterrupt (rosutil echo)
# would never stop. Python's own handler again: a process started from here then begins
# with the default action, as from a terminal.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

MARKERS = {
    'pure': 'no rclpy Context, no node, no DDS (core code, conversions of messages)',
    'ros': 'rclpy nodes in this process, on their own Context and DDS domain',
    'multiprocess': 'starts other processes that join DDS (node mains, killed nodes)',
}


def pytest_configure(config: pytest.Config) -> None:
    """Register the markers of the suite (see the module docstring)."""
    for name, text in MARKERS.items():
        config.addinivalue_line('markers', f'{name}: {text}')


@pytest.fixture(autouse=True, scope='module')
def release_domain_locks() -> Iterator[None]:
    """
    Release the DDS domain locks the module's tests took, when the module ends.

    ``support.ros_harness.domain_id`` holds each id it hands out with a cross-process lock,
    so that two runs of the suite on one machine never share a domain; the ids of one
    module are never used again, so its locks go when the module's fixtures are done.
    """
    yield
    harness = sys.modules.get('support.ros_harness')
    if harness is not None:
        harness.release_domains()
