"""
ROS glue of the nodes' ``/diagnostics``: DiagnosticArray messages from health reports.

The levels and messages are decided in :mod:`skidsync_ros.core.online.health`; this module
only builds ``diagnostic_msgs/DiagnosticArray`` messages and wires the publisher and its
timer. Status names follow the diagnostic_aggregator convention ``<node name>: <what>``
with the fully qualified node name (``/robot1/tracker: tracking``), so two fleets in two
namespaces stay apart on the one global topic; ``hardware_id`` is the robot where there
is one, else empty.

Which clock. The timer runs once per second of the steady clock, not of the node clock:
under ``use_sim_time`` the lockstep simulation runs free, many times faster than real
time (README, "Pacing"), which would flood the aggregator, and a paused or dead
``/clock`` would stop the diagnostics exactly when they are needed. The header stamp and
every age inside the statuses (odometry age, plan start) are on the node clock, the clock
the conditions refer to.
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from skidsync_ros.core.online.health import clock_of, Health

#: Absolute, as in every ROS diagnostics publisher: the aggregator (and rqt_robot_monitor)
#: listen on /diagnostics whatever the namespace of the publishing node.
DIAGNOSTICS_TOPIC = '/diagnostics'
#: Seconds of the steady clock between two reports.
DIAGNOSTICS_PERIOD = 1.0


def status_message(name: str, hardware_id: str, health: Health) -> DiagnosticStatus:
    """Return the DiagnosticStatus of ``health`` named ``name``."""
    status = DiagnosticStatus()
    status.level = bytes([health.level])
    status.name = name
    status.hardware_id = hardware_id
    status.message = health.message
    status.values = [KeyValue(key=key, value=value) for key, value in health.values]
    return status


def node_clock(node: Node) -> str:
    """Return the clock source of ``node`` (its ``use_sim_time``)."""
    return clock_of(bool(node.get_parameter('use_sim_time').value))


class DiagnosticsPublisher:
    """
    Publish ``build()`` on ``/diagnostics`` once per second of the steady clock.

    ``build`` returns ``(what, hardware_id, health)`` triples; the status name is
    ``'<fully qualified node name>: <what>'``. ``on_tick`` runs after each report.
    """

    def __init__(self, node: Node,
                 build: Callable[[], Sequence[tuple[str, str, Health]]],
                 on_tick: Optional[Callable[[], None]] = None) -> None:
        """Create the publisher and the steady 1 Hz timer on ``node``."""
        self._node = node
        self._build = build
        self._on_tick = on_tick
        self._publisher = node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, 10)
        self._timer = node.create_timer(DIAGNOSTICS_PERIOD, self.publish,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))

    def message(self) -> DiagnosticArray:
        """Return the DiagnosticArray of the node's current state (stamp: node clock)."""
        array = DiagnosticArray()
        array.header.stamp = self._node.get_clock().now().to_msg()
        prefix = self._node.get_fully_qualified_name()
        array.status = [status_message(f'{prefix}: {what}', hardware_id, health)
                        for what, hardware_id, health in self._build()]
        return array

    def publish(self) -> None:
        """Publish one report, then run ``on_tick``."""
        self._publisher.publish(self.message())
        if self._on_tick is not None:
            self._on_tick()
