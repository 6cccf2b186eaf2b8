"""
The run's recorder: raw subscriptions on every topic the system publishes, for the bag.

:class:`TopicRecorder` subscribes with ``raw=True`` to every topic of
:func:`skidsync_ros.core.io.bagio.topic_types` (relative names, so that it follows the
node's namespace; ``/clock``, ``/diagnostics`` and ``/rosout`` are global) and keeps each
message's serialized bytes exactly as received, with the sim time of the instant it belongs
to (chosen by the caller's handler, else the current instant). It also collects the QoS
profile each publisher offers (from the ROS graph), so that the bag
(:func:`~skidsync_ros.core.io.bagio.write_raw_bag`) offers what the publishers offered.

Subscriptions: the latched topics (:func:`~skidsync_ros.core.io.bagio.is_latched`) reliable,
TRANSIENT_LOCAL, keep last 100; the others reliable, volatile, keep last 1000, so that a
recorder that falls behind for a while loses nothing (the lockstep bounds how far).
"""

from __future__ import annotations

from dataclasses import dataclass
import importlib
from typing import Any, Callable, Mapping, Optional, Sequence

from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability
from rosbags.interfaces import QosTime

from skidsync_ros.core.io.bagio import BagTopic, GLOBAL_TOPICS, is_latched, topic_types

#: Subscription depths: latched topics (a few samples each) and streams.
LATCHED_DEPTH = 100
STREAM_DEPTH = 1000

#: A handler gets the deserialized message and the message's index in the recording; it
#: returns the sim time (ns) the message belongs to, or None for the current instant.
Handler = Callable[[Any, int], Optional[int]]


@dataclass(frozen=True)
class LiveTopic:
    """One recorded topic: its root-namespace name, the name subscribed and its type."""

    name: str
    subscribed: str
    msgtype: str
    message_class: type
    latched: bool


def message_class(msgtype: str) -> type:
    """Return the rclpy message class of ``pkg/msg/Name``."""
    package, _, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{package}.msg'), name)


def live_topics(robots: Sequence[str]) -> list[LiveTopic]:
    """Return every topic the system publishes (bagio's list), with what to subscribe."""
    return [LiveTopic(name, name if name in GLOBAL_TOPICS else name.lstrip('/'), msgtype,
                      message_class(msgtype), is_latched(name))
            for name, msgtype in topic_types(robots).items()]


def bag_time(duration: Duration) -> QosTime:
    """Return a QoS duration as rosbag2 writes it (the infinite one as 2**63 - 1 ns)."""
    sec, nsec = divmod(int(duration.nanoseconds), 1_000_000_000)
    return QosTime(sec=sec, nsec=nsec)


def bag_qos(profile: QoSProfile) -> Qos:
    """Return an rclpy QoS profile as rosbags' Qos (the policies share their values)."""
    return Qos(history=QosHistory(int(profile.history)), depth=int(profile.depth),
               reliability=QosReliability(int(profile.reliability)),
               durability=QosDurability(int(profile.durability)),
               deadline=bag_time(profile.deadline), lifespan=bag_time(profile.lifespan),
               liveliness=QosLiveliness(int(profile.liveliness)),
               liveliness_lease_duration=bag_time(profile.liveliness_lease_duration),
               avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


class TopicRecorder:
    """
    Raw subscriptions of ``node`` on every topic of the fleet ``robots``.

    Parameters
    ----------
    node
        the node that subscribes (its own publishers are not counted as offering QoS).
    robots
        the fleet.
    handlers
        topic (root-namespace name) -> :data:`Handler`, for the topics the caller reads.
    now
        the current instant (ns) for messages whose handler gives none.

    """

    def __init__(self, node: Node, robots: Sequence[str], handlers: Mapping[str, Handler],
                 now: Callable[[], int]) -> None:
        """Create one raw subscription per topic."""
        self.node = node
        self.topics = live_topics(robots)
        self._handlers = dict(handlers)
        unknown = set(self._handlers) - {topic.name for topic in self.topics}
        if unknown:
            raise KeyError(f'handlers for unrecorded topics: {sorted(unknown)}')
        self._now = now
        #: [timestamp ns, topic as on the wire, serialized bytes] in arrival order.
        self.messages: list[list[Any]] = []
        self.counts: dict[str, int] = {topic.name: 0 for topic in self.topics}
        self._offered: dict[str, dict[bytes, Qos]] = {}
        self.subscriptions: dict[str, Any] = {}
        for topic in self.topics:
            qos = QoSProfile(depth=LATCHED_DEPTH if topic.latched else STREAM_DEPTH,
                             history=HistoryPolicy.KEEP_LAST,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=(DurabilityPolicy.TRANSIENT_LOCAL if topic.latched
                                         else DurabilityPolicy.VOLATILE))
            self.subscriptions[topic.name] = node.create_subscription(
                topic.message_class, topic.subscribed,
                lambda data, t=topic: self._receive(t, data), qos, raw=True)

    def wire_name(self, topic: str) -> str:
        """Return the resolved name of a topic (root-namespace name) on the wire."""
        return self.subscriptions[topic].topic_name

    def _receive(self, topic: LiveTopic, data: bytes) -> None:
        index = len(self.messages)
        self.messages.append([None, self.subscriptions[topic.name].topic_name, bytes(data)])
        self.counts[topic.name] += 1
        handler = self._handlers.get(topic.name)
        stamp = None
        if handler is not None:
            stamp = handler(deserialize_message(data, topic.message_class), index)
        if self.messages[index][0] is None:
            self.messages[index][0] = self._now() if stamp is None else int(stamp)

    def retime(self, index: int, stamp: int) -> None:
        """Move message ``index`` to the instant ``stamp`` (ns)."""
        self.messages[index][0] = int(stamp)

    def publisher_count(self, topic: str) -> int:
        """Return the number of publishers matched on ``topic`` (root-namespace name)."""
        return self.subscriptions[topic].get_publisher_count()

    def note_publishers(self) -> None:
        """Collect the QoS each publisher of each topic offers now (not this node's)."""
        own = (self.node.get_name(), self.node.get_namespace())
        for topic in self.topics:
            wire = self.wire_name(topic.name)
            offered = self._offered.setdefault(wire, {})
            for info in self.node.get_publishers_info_by_topic(wire):
                if (info.node_name, info.node_namespace) == own:
                    continue
                offered.setdefault(bytes(info.endpoint_gid), bag_qos(info.qos_profile))

    def bag_topics(self) -> list[BagTopic]:
        """Return the bag's topics: wire name, type, the QoS profiles offered (in order)."""
        result = []
        for topic in self.topics:
            wire = self.wire_name(topic.name)
            result.append(BagTopic(wire, topic.msgtype,
                                   tuple(self._offered.get(wire, {}).values())))
        return result

    def recorded(self) -> list[tuple[int, str, bytes]]:
        """Return the messages as ``(timestamp, topic, bytes)``, in arrival order."""
        return [(int(t), topic, data) for t, topic, data in self.messages]
