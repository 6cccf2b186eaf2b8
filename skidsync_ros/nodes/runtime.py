"""How every skidsync_ros node process starts, spins and stops (shared ``main`` logic)."""

from __future__ import annotations

import sys
from typing import Any, Callable, Optional

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node

from skidsync_ros.core.delays import DelaysData, parse_delays
from skidsync_ros.core.errors import InputError

EXIT_BAD_INPUT = 2


def events_executor_class() -> Optional[Any]:
    """Return rclpy's EventsExecutor class, or None where this rclpy lacks it."""
    try:
        from rclpy.experimental import EventsExecutor
    except ImportError:
        return None
    return EventsExecutor


def make_executor(choice: str) -> Any:
    """
    Build the executor for ``main``: 'auto' takes the EventsExecutor where available.

    The EventsExecutor (rclpy.experimental) skips the wait-set rebuild of the
    SingleThreadedExecutor at every wake-up, which roughly halves a node's CPU time per
    lockstep step. It has no guard conditions: nodes that use them ask for 'single'.
    """
    events = events_executor_class() if choice in ('auto', 'events') else None
    return events() if events is not None else SingleThreadedExecutor()


def first_line(text: str) -> str:
    """Return the informative head of an rcl error message (no source locations)."""
    head = text.splitlines()[0] if text else 'unknown error'
    return head.split(', at /')[0]


def run_node(name: str, factory: Callable[[], Node], args: Optional[list[str]] = None,
             executor: str | Callable[[Node], str] = 'single',
             finished: Callable[[Node], bool] = lambda node: False) -> None:
    """
    Initialise rclpy, build the node, spin it until shutdown, and clean up.

    Bad parameters or files (:class:`InputError`, or rcl's own argument and
    parameter-file errors) log one error line and exit with status 2, no traceback.
    The executor is spun with ``spin_once`` (the EventsExecutor's ``spin()`` of rclpy 7.1
    keeps the GIL and runs no callback), until Ctrl-C, an external shutdown or
    ``finished(node)``.
    """
    logger = rclpy.logging.get_logger(name)
    try:
        rclpy.init(args=args)
        node = factory()
    except InputError as error:
        logger.error(f'bad parameters: {error}')
        rclpy.try_shutdown()
        sys.exit(EXIT_BAD_INPUT)
    except Exception as error:  # noqa: B902 - rcl's argument and parameter-file errors
        if type(error).__name__ != 'RCLError':
            raise
        logger.error(f'cannot start: {first_line(str(error))}')
        rclpy.try_shutdown()
        sys.exit(EXIT_BAD_INPUT)
    spinner = make_executor(executor(node) if callable(executor) else executor)
    spinner.add_node(node)
    try:
        while rclpy.ok() and not finished(node):
            spinner.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        spinner.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()


def declare_with_delays(node: Node,
                        defaults: dict[str, Any]) -> tuple[dict[str, Any], DelaysData]:
    """
    Declare a node's own parameters and read the delays-file tree it was started with.

    The node must have been constructed with
    ``automatically_declare_parameters_from_overrides=True``. Returns every parameter
    value (rclpy's dotted names) and the parsed delays data.

    Raises
    ------
    InputError
        no delays-file parameters, or a bad delays file (the message names the key).

    """
    for name, default in defaults.items():
        if not node.has_parameter(name):
            node.declare_parameter(name, default)
    values = {name: param.value for name, param in node.get_parameters_by_prefix('').items()}
    if 'format_version' not in values:
        raise InputError('no delays-file parameters: run with --ros-args --params-file '
                         'DELAYS.yaml (the output of the offline phase)')
    return values, parse_delays(values, file='delays parameters')
