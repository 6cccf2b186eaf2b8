"""
Stand-ins for ``ros2 service call`` and ``ros2 topic echo`` on machines without ros2cli.

Usage::

    python -m skidsync_ros.tools.rosutil call ROBOT [--timeout S]
    python -m skidsync_ros.tools.rosutil echo TOPIC [--count N] [--timeout S]

``call`` sends ``std_srvs/srv/Trigger`` to ``/ROBOT/request_start`` and prints the
response. ``echo`` discovers the topic's type, subscribes (transient-local topics are
received from their latched history) and prints each message as YAML-like text. Both exit
with status 2 when the service or topic does not appear within the timeout.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from typing import Any, Optional, Sequence

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy


def message_to_text(message: Any, indent: str = '') -> str:
    """Render a ROS message like ``ros2 topic echo`` does (fields, nested, one per line)."""
    lines = []
    for field in message.get_fields_and_field_types():
        value = getattr(message, field)
        if hasattr(value, 'get_fields_and_field_types'):
            lines.append(f'{indent}{field}:')
            lines.append(message_to_text(value, indent + '  '))
        elif isinstance(value, (list, tuple)) and value and \
                hasattr(value[0], 'get_fields_and_field_types'):
            lines.append(f'{indent}{field}:')
            for item in value:
                lines.append(f'{indent}- ')
                lines.append(message_to_text(item, indent + '  '))
        else:
            shown = list(value) if hasattr(value, 'tolist') or isinstance(value, tuple) \
                else value
            lines.append(f'{indent}{field}: {shown}')
    return '\n'.join(lines)


def import_message(type_name: str) -> Any:
    """Import a message class from its ``pkg/msg/Name`` type string."""
    package, _, name = type_name.split('/')
    return getattr(importlib.import_module(f'{package}.msg'), name)


def call(node: Node, robot: str, timeout: float) -> int:
    """Call ``/robot/request_start`` once and print the response."""
    from std_srvs.srv import Trigger
    client = node.create_client(Trigger, f'/{robot}/request_start')
    if not client.wait_for_service(timeout_sec=timeout):
        print(f'rosutil: error: service /{robot}/request_start not available', file=sys.stderr)
        return 2
    future = client.call_async(Trigger.Request())
    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
    if not future.done():
        print('rosutil: error: no response', file=sys.stderr)
        return 2
    response = future.result()
    print(f'success: {response.success}\nmessage: {response.message}')
    return 0 if response.success else 1


def echo(node: Node, topic: str, count: int, timeout: float) -> int:
    """Print ``count`` messages of ``topic`` (0 = until interrupted)."""
    deadline = time.monotonic() + timeout
    type_name: Optional[str] = None
    while type_name is None and time.monotonic() < deadline:
        for name, types in node.get_topic_names_and_types():
            if name == topic and types:
                type_name = types[0]
        rclpy.spin_once(node, timeout_sec=0.1)
    if type_name is None:
        print(f'rosutil: error: topic {topic} not found', file=sys.stderr)
        return 2
    received = []
    durability = DurabilityPolicy.VOLATILE
    for info in node.get_publishers_info_by_topic(topic):
        if info.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL:
            durability = DurabilityPolicy.TRANSIENT_LOCAL
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=durability)

    def on_message(message: Any) -> None:
        received.append(message)
        print(message_to_text(message))
        print('---', flush=True)

    node.create_subscription(import_message(type_name), topic, on_message, qos)
    while count == 0 or len(received) < count:
        rclpy.spin_once(node, timeout_sec=0.1)
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point; returns the exit status."""
    parser = argparse.ArgumentParser(prog='rosutil', description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest='command', required=True)
    call_parser = commands.add_parser('call', help='call /ROBOT/request_start')
    call_parser.add_argument('robot')
    call_parser.add_argument('--timeout', type=float, default=10.0)
    echo_parser = commands.add_parser('echo', help='print messages of a topic')
    echo_parser.add_argument('topic')
    echo_parser.add_argument('--count', type=int, default=1)
    echo_parser.add_argument('--timeout', type=float, default=10.0)
    args = parser.parse_args(argv)
    rclpy.init()
    node = rclpy.create_node('skidsync_rosutil')
    try:
        if args.command == 'call':
            return call(node, args.robot, args.timeout)
        return echo(node, args.topic, args.count, args.timeout)
    except KeyboardInterrupt:
        return 130
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    sys.exit(main())
