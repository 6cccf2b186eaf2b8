"""
The node processes of a run and the DDS domain each run claims.

Each node of a run is one child process (``python -m skidsync_ros.nodes.<node>``) with its
output in a log file (:class:`NodeProcess`); :func:`stop_all` stops them (SIGINT, then
SIGKILL). A run claims its ``ROS_DOMAIN_ID`` with an exclusive ``flock``
(:func:`claim_domain`), so that two experiments on one machine never share a domain.
"""

from __future__ import annotations

import fcntl
from pathlib import Path
import signal
import subprocess
import tempfile
import time
from typing import IO, Optional, Sequence

from skidsync_ros.core.common.errors import InputError

#: Largest ROS_DOMAIN_ID that Fast DDS maps to valid ports.
MAX_DOMAIN_ID = 232


class RunError(RuntimeError):
    """A run could not be completed (a node died, stalled or refused a request)."""


def parse_domain_ids(text: str) -> list[int]:
    """
    Parse ``A-B`` or ``A,B,...`` into a list of domain ids.

    Raises
    ------
    InputError
        not of that form, or an id outside [0, 232].

    """
    try:
        if '-' in text:
            low, high = (int(part) for part in text.split('-', 1))
            ids = list(range(low, high + 1))
        else:
            ids = [int(part) for part in text.split(',') if part.strip()]
    except ValueError:
        raise InputError(f'expected "A-B" or "A,B,...", got {text!r}',
                         key='--domain-ids') from None
    if not ids or any(not 0 <= i <= MAX_DOMAIN_ID for i in ids):
        raise InputError(f'expected ids in [0, {MAX_DOMAIN_ID}], got {text!r}',
                         key='--domain-ids')
    return ids


def claim_domain(ids: Sequence[int], first: int, deadline: float) -> tuple[int, IO[str]]:
    """
    Claim a ROS_DOMAIN_ID of ``ids`` for one run, starting with ``ids[first]``.

    A domain is claimed by an exclusive ``flock`` on ``<tmp>/skidsync_ros_domain_<id>.lock``,
    held until the returned file is closed, so that two experiments on one machine (CI
    jobs, a developer and a test) never share a domain. Waits until ``deadline``
    (monotonic) for a free one.

    Raises
    ------
    RunError
        every domain stayed taken until the deadline.

    """
    order = list(ids[first:]) + list(ids[:first])
    while True:
        for domain in order:
            handle = open(Path(tempfile.gettempdir()) / f'skidsync_ros_domain_{domain}.lock',
                          'a', encoding='utf-8')
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                handle.close()
                continue
            return domain, handle
        if time.monotonic() > deadline:
            raise RunError(f'every ROS_DOMAIN_ID of {list(ids)} is in use by another '
                           'experiment; pass other --domain-ids')
        time.sleep(0.5)


class NodeProcess:
    """One node in its own process, its output in a log file."""

    def __init__(self, name: str, command: list[str], env: dict[str, str],
                 log_path: Path) -> None:
        """Start the process."""
        self.name = name
        self.log_path = log_path
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(log_path, 'w', encoding='utf-8')
        try:
            self.process = subprocess.Popen(command, env=env, stdout=self._log,
                                            stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL)
        except BaseException:
            self._log.close()
            raise

    def exited(self) -> Optional[int]:
        """Return the exit status, or None while it runs."""
        return self.process.poll()

    def last_line(self) -> str:
        """Return the last non-empty line of its log (for error messages)."""
        try:
            text = self.log_path.read_text(encoding='utf-8', errors='replace')
        except OSError:
            return ''
        lines = [line for line in text.splitlines() if line.strip()]
        return lines[-1].strip() if lines else ''

    def interrupt(self) -> None:
        """Ask it to stop (SIGINT: rclpy shuts down cleanly)."""
        if self.process.poll() is None:
            try:
                self.process.send_signal(signal.SIGINT)
            except ProcessLookupError:
                pass

    def wait_or_kill(self, deadline: float) -> None:
        """Wait until ``deadline`` (monotonic), then SIGKILL; always reap it."""
        try:
            self.process.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        finally:
            self._log.close()


def stop_all(processes: Sequence[NodeProcess], grace: float = 10.0) -> None:
    """SIGINT every process, wait up to ``grace`` seconds in total, kill the rest."""
    for process in processes:
        process.interrupt()
    deadline = time.monotonic() + grace
    for process in processes:
        process.wait_or_kill(deadline)
