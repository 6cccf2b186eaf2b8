"""
The experiment's ROS 2 bags: written and read with ``rosbags``, without rclpy.

One bag per run of the experiment (paper Sect. IV; ``docs/experiment.md``). The driver of
``tools/experiment`` subscribes to every topic the system publishes with raw (serialized)
subscriptions and hands the bytes, as received, to :func:`write_raw_bag`, which writes a
rosbag2 (metadata version 9, MCAP storage by default, sqlite3 on request) with the QoS
profiles the publishers offered, so the bag opens in ``ros2 bag info/play`` and in
Foxglove and holds what was on the wire. :func:`read_bag` reads the numbers the report
needs back into a :class:`Recording` of numpy arrays. :func:`write_bag` rebuilds a bag from
such arrays (synthetic recordings in tests): it can fill only the topics of the arrays.

Topics (:func:`topic_types`; names as in the root namespace; ``/clock``, ``/rosout`` and
``/diagnostics`` are global in every namespace). Latched (reliable, TRANSIENT_LOCAL):
the plans, the tracker claims, the safety stops, ``/schedule``, ``/safety_alarm`` and
``/departure_hold``.

=============================  ====================================  ======================
topic                          type                                  read back as
=============================  ====================================  ======================
``/clock``                     rosgraph_msgs/msg/Clock               ``clock`` (ns)
``/<robot>/pose``              geometry_msgs/msg/PoseStamped         x, y, yaw (true pose)
``/<robot>/odom``              nav_msgs/msg/Odometry                 x, y, yaw, v, w
``/<robot>/cmd_vel``           geometry_msgs/msg/TwistStamped        v, w (commands)
``/<robot>/tracking_error``    geometry_msgs/msg/Vector3Stamped      ex, ey, eth (eqs. 6-7)
``/<robot>/tube_level``        std_msgs/msg/Float64                  xi' P xi / c(t) (eq. 15)
``/<robot>/plan``              nav_msgs/msg/Path                     granted plan
``/<robot>/wheel_speeds``      std_msgs/msg/Float64MultiArray        (not read)
``/<robot>/tracker_status``    diagnostic_msgs/msg/DiagnosticStatus  (not read)
``/<robot>/tracker_claim``     std_msgs/msg/String                   (not read)
``/<robot>/safety_stop``       std_msgs/msg/Bool                     (not read)
``/distances``                 std_msgs/msg/Float64MultiArray        one column per pair
``/min_distance``              std_msgs/msg/Float64                  smallest pair distance
``/schedule``                  diagnostic_msgs/msg/DiagnosticArray   grants
``/markers``                   visualization_msgs/msg/MarkerArray    (not read)
``/safety_alarm``              diagnostic_msgs/msg/DiagnosticStatus  (not read)
``/departure_hold``            std_msgs/msg/String                   (not read)
``/diagnostics``               diagnostic_msgs/msg/DiagnosticArray   (not read)
``/rosout``                    rcl_interfaces/msg/Log                (not read)
=============================  ====================================  ======================

A message's bag timestamp is the sim time of the instant it belongs to, as chosen by the
writer (the driver: ``docs/experiment.md``). :func:`read_bag` places stamped messages at
their header stamp, ``/clock`` at its value and the unstamped ``tube_level``,
``/distances`` and ``/min_distance`` at their bag timestamp. Orientation is a yaw
quaternion about z (REP 103).
"""

from __future__ import annotations

from dataclasses import dataclass, field
import json
import math
import os
from pathlib import Path
import shutil
import tempfile
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability
from rosbags.interfaces import QosTime
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores
import yaml

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.common.orientation import quaternion_of_yaw, yaw_of_quaternion

#: The message definitions of ROS 2 Jazzy, as shipped with rosbags.
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
_T = TYPESTORE.types

STORAGES = ('mcap', 'sqlite3')
#: Key of the run's metadata (JSON) in the bag's ``custom_data``.
CUSTOM_KEY = 'skidsync_ros.run'

CLOCK = 'rosgraph_msgs/msg/Clock'
POSE = 'geometry_msgs/msg/PoseStamped'
ODOM = 'nav_msgs/msg/Odometry'
TWIST = 'geometry_msgs/msg/TwistStamped'
VECTOR = 'geometry_msgs/msg/Vector3Stamped'
FLOAT = 'std_msgs/msg/Float64'
ARRAY = 'std_msgs/msg/Float64MultiArray'
PATH = 'nav_msgs/msg/Path'
DIAGNOSTICS = 'diagnostic_msgs/msg/DiagnosticArray'
STATUS = 'diagnostic_msgs/msg/DiagnosticStatus'
STRING = 'std_msgs/msg/String'
BOOL = 'std_msgs/msg/Bool'
MARKERS = 'visualization_msgs/msg/MarkerArray'
LOG = 'rcl_interfaces/msg/Log'

#: Columns of each per-robot series.
COLUMNS = {
    'pose': ('x', 'y', 'yaw'),
    'odom': ('x', 'y', 'yaw', 'v', 'w'),
    'cmd_vel': ('v', 'w'),
    'tracking_error': ('ex', 'ey', 'eth'),
    'tube_level': ('level',),
}
_ROBOT_TYPES = {'pose': POSE, 'odom': ODOM, 'cmd_vel': TWIST, 'tracking_error': VECTOR,
                'tube_level': FLOAT, 'plan': PATH, 'wheel_speeds': ARRAY,
                'tracker_status': STATUS, 'tracker_claim': STRING, 'safety_stop': BOOL}
#: The fleet's topics (one per fleet, relative names in the nodes).
_FLEET_TYPES = {'/distances': ARRAY, '/min_distance': FLOAT, '/schedule': DIAGNOSTICS,
                '/markers': MARKERS, '/safety_alarm': STATUS, '/departure_hold': STRING}
#: Topics that are global in every namespace (rclpy's clock, the log, diagnostics).
GLOBAL_TOPICS = {'/clock': CLOCK, '/diagnostics': DIAGNOSTICS, '/rosout': LOG}
#: Last names of the latched topics (reliable, TRANSIENT_LOCAL, keep last).
LATCHED_NAMES = ('plan', 'tracker_claim', 'safety_stop', 'schedule', 'safety_alarm',
                 'departure_hold')


@dataclass
class Series:
    """Time-stamped samples: ``t`` (k,) int64 nanoseconds and ``values`` (k, m) floats."""

    t: np.ndarray
    values: np.ndarray

    @classmethod
    def empty(cls, width: int) -> 'Series':
        """Return a series without samples, of ``width`` columns."""
        return cls(np.zeros(0, dtype=np.int64), np.zeros((0, width)))

    @classmethod
    def from_rows(cls, rows: Sequence[Sequence[float]], width: int) -> 'Series':
        """Build from rows ``(t_ns, v1, ..., v_width)``; ``t_ns`` is an integer."""
        if not rows:
            return cls.empty(width)
        times = np.array([int(row[0]) for row in rows], dtype=np.int64)
        values = np.array([[float(v) for v in row[1:]] for row in rows], dtype=float)
        if values.shape != (len(rows), width):
            raise InputError(f'expected {width} values per sample, got {values.shape[1]}')
        return cls(times, values)

    def __len__(self) -> int:
        """Return the number of samples."""
        return int(self.t.shape[0])

    @property
    def seconds(self) -> np.ndarray:
        """Return the sample times in seconds."""
        return self.t.astype(float) * 1e-9

    def column(self, index: int) -> np.ndarray:
        """Return one column of the values."""
        return self.values[:, index]


@dataclass
class StatusRecord:
    """One diagnostic_msgs/DiagnosticStatus as plain data."""

    name: str
    message: str
    hardware_id: str
    level: int
    values: dict[str, str]


@dataclass
class ScheduleSample:
    """One /schedule DiagnosticArray: its stamp (ns) and its statuses."""

    t: int
    statuses: list[StatusRecord]


@dataclass
class PlanSample:
    """One /<robot>/plan Path: stamp = granted start (ns), poses x, y, yaw and stamps (ns)."""

    t: int
    poses: np.ndarray          # (n, 3): x, y, yaw
    stamps: np.ndarray         # (n,) int64 ns


@dataclass
class Recording:
    """Everything recorded in one run of the experiment, as plain arrays."""

    robots: list[str]
    clock: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    pose: dict[str, Series] = field(default_factory=dict)
    odom: dict[str, Series] = field(default_factory=dict)
    cmd_vel: dict[str, Series] = field(default_factory=dict)
    tracking_error: dict[str, Series] = field(default_factory=dict)
    tube_level: dict[str, Series] = field(default_factory=dict)
    plans: dict[str, list[PlanSample]] = field(default_factory=dict)
    pair_labels: list[str] = field(default_factory=list)
    distances: Series = field(default_factory=lambda: Series.empty(0))
    min_distance: Series = field(default_factory=lambda: Series.empty(1))
    schedule: list[ScheduleSample] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        """Give every robot an (empty) series of every kind and a plan list."""
        for kind, columns in COLUMNS.items():
            table = getattr(self, kind)
            for robot in self.robots:
                table.setdefault(robot, Series.empty(len(columns)))
        for robot in self.robots:
            self.plans.setdefault(robot, [])

    def series(self, kind: str, robot: str) -> Series:
        """Return the series ``kind`` (a key of :data:`COLUMNS`) of ``robot``."""
        if kind not in COLUMNS:
            raise InputError(f'unknown series {kind!r}; expected one of {", ".join(COLUMNS)}')
        return getattr(self, kind)[robot]


def topic_types(robots: Sequence[str]) -> dict[str, str]:
    """
    Return every topic the system publishes and its message type, in a fixed order.

    Names as in the root namespace: ``/clock``, then each robot's topics, then the fleet's,
    then ``/diagnostics`` and ``/rosout``. Only ``/clock``, ``/diagnostics`` and ``/rosout``
    are absolute in the nodes; the others are relative (``launch/fleet.launch.py``).
    """
    topics = {'/clock': CLOCK}
    for robot in robots:
        for kind, msgtype in _ROBOT_TYPES.items():
            topics[f'/{robot}/{kind}'] = msgtype
    topics.update(_FLEET_TYPES)
    topics.update({name: msgtype for name, msgtype in GLOBAL_TOPICS.items() if name != '/clock'})
    return topics


def is_latched(topic: str) -> bool:
    """Return whether a topic of :func:`topic_types` is latched (TRANSIENT_LOCAL)."""
    return topic.rsplit('/', 1)[-1] in LATCHED_NAMES


@dataclass(frozen=True)
class BagTopic:
    """
    One topic of a recorded bag: its name, type and the QoS its publishers offered.

    ``offered_qos`` holds one profile per publisher seen (empty: none was seen), as
    ``ros2 bag record`` writes them, so that ``ros2 bag play`` offers the same.
    """

    name: str
    msgtype: str
    offered_qos: tuple[Qos, ...] = ()


# ------------------------------------------------------------------------ messages


def _time(ns: int) -> Any:
    ns = int(ns)
    return _T['builtin_interfaces/msg/Time'](sec=ns // 1_000_000_000,
                                             nanosec=ns % 1_000_000_000)


def _ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _header(ns: int, frame: str) -> Any:
    return _T['std_msgs/msg/Header'](stamp=_time(ns), frame_id=frame)


def _pose(x: float, y: float, yaw: float) -> Any:
    point = _T['geometry_msgs/msg/Point'](x=float(x), y=float(y), z=0.0)
    qx, qy, qz, qw = quaternion_of_yaw(yaw)
    quaternion = _T['geometry_msgs/msg/Quaternion'](x=qx, y=qy, z=qz, w=qw)
    return _T['geometry_msgs/msg/Pose'](position=point, orientation=quaternion)


def _yaw(pose: Any) -> float:
    q = pose.orientation
    return yaw_of_quaternion(q.x, q.y, q.z, q.w)


def _vector(x: float, y: float, z: float) -> Any:
    return _T['geometry_msgs/msg/Vector3'](x=float(x), y=float(y), z=float(z))


def _twist(v: float, w: float) -> Any:
    return _T['geometry_msgs/msg/Twist'](linear=_vector(v, 0.0, 0.0),
                                         angular=_vector(0.0, 0.0, w))


def _float(value: float) -> Any:
    return _T[FLOAT](data=float(value))


def _robot_message(kind: str, robot: str, t: int, row: np.ndarray) -> Any:
    """Build the message of one sample of a per-robot series."""
    if kind == 'pose':
        return _T[POSE](header=_header(t, 'map'), pose=_pose(*row))
    if kind == 'odom':
        pose = _T['geometry_msgs/msg/PoseWithCovariance'](pose=_pose(*row[:3]),
                                                          covariance=np.zeros(36))
        twist = _T['geometry_msgs/msg/TwistWithCovariance'](twist=_twist(row[3], row[4]),
                                                            covariance=np.zeros(36))
        return _T[ODOM](header=_header(t, f'{robot}/odom'), child_frame_id=f'{robot}/base_link',
                        pose=pose, twist=twist)
    if kind == 'cmd_vel':
        return _T[TWIST](header=_header(t, f'{robot}/base_link'), twist=_twist(*row))
    if kind == 'tracking_error':
        return _T[VECTOR](header=_header(t, f'{robot}/segment'), vector=_vector(*row))
    return _float(row[0])


def _plan_message(plan: PlanSample) -> Any:
    poses = [_T[POSE](header=_header(int(stamp), 'map'), pose=_pose(*row))
             for row, stamp in zip(plan.poses, plan.stamps)]
    return _T[PATH](header=_header(plan.t, 'map'), poses=poses)


def _distances_message(labels: Sequence[str], row: np.ndarray) -> Any:
    dim = _T['std_msgs/msg/MultiArrayDimension'](label=','.join(labels), size=len(labels),
                                                 stride=len(labels))
    layout = _T['std_msgs/msg/MultiArrayLayout'](dim=[dim], data_offset=0)
    return _T[ARRAY](layout=layout, data=np.asarray(row, dtype=np.float64))


def _schedule_message(sample: ScheduleSample) -> Any:
    key_value = _T['diagnostic_msgs/msg/KeyValue']
    statuses = [_T['diagnostic_msgs/msg/DiagnosticStatus'](
        level=int(status.level), name=status.name, message=status.message,
        hardware_id=status.hardware_id,
        values=[key_value(key=k, value=v) for k, v in status.values.items()])
        for status in sample.statuses]
    return _T[DIAGNOSTICS](header=_header(sample.t, ''), status=statuses)


def latched_qos_profile() -> Qos:
    """
    Return the QoS of the latched topics, so that ``ros2 bag play`` latches them too.

    Zero durations mean "unspecified", i.e. the RMW default (infinite).
    """
    zero = QosTime(sec=0, nsec=0)
    return Qos(history=QosHistory.KEEP_LAST, depth=1, reliability=QosReliability.RELIABLE,
               durability=QosDurability.TRANSIENT_LOCAL, deadline=zero, lifespan=zero,
               liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=zero,
               avoid_ros_namespace_conventions=False)


def _messages(recording: Recording) -> Iterable[tuple[int, int, str, Any]]:
    """Yield ``(timestamp, topic order, topic, message)`` of every recorded sample."""
    order = {topic: index for index, topic in enumerate(topic_types(recording.robots))}
    for t in recording.clock:
        yield int(t), order['/clock'], '/clock', _T[CLOCK](clock=_time(int(t)))
    for robot in recording.robots:
        for kind in COLUMNS:
            topic = f'/{robot}/{kind}'
            series = recording.series(kind, robot)
            for t, row in zip(series.t, series.values):
                yield int(t), order[topic], topic, _robot_message(kind, robot, int(t), row)
        for plan in recording.plans[robot]:
            topic = f'/{robot}/plan'
            yield int(plan.t), order[topic], topic, _plan_message(plan)
    for t, row in zip(recording.distances.t, recording.distances.values):
        yield int(t), order['/distances'], '/distances', _distances_message(
            recording.pair_labels, row)
    for t, row in zip(recording.min_distance.t, recording.min_distance.values):
        yield int(t), order['/min_distance'], '/min_distance', _float(row[0])
    for sample in recording.schedule:
        yield int(sample.t), order['/schedule'], '/schedule', _schedule_message(sample)


def write_bag(path: str | os.PathLike[str], recording: Recording,
              storage: str = 'mcap') -> None:
    """
    Write ``recording`` (plain arrays) as a rosbag2 directory at ``path`` (must not exist).

    The messages are rebuilt from the arrays (rosbags' own classes), for synthetic
    recordings: zero covariances, and the topics that arrays do not hold (markers, status,
    log, ...) are declared without messages. A run of the experiment is recorded from the
    wire instead (:func:`write_raw_bag`). The plans and ``/schedule`` are offered latched.

    Raises
    ------
    InputError
        ``path`` exists, or an unknown storage.

    """
    latched = latched_qos_profile()
    types = topic_types(recording.robots)
    topics = [BagTopic(topic, msgtype, (latched,) if is_latched(topic) else ())
              for topic, msgtype in types.items()]
    messages = ((t, topic, TYPESTORE.serialize_cdr(message, types[topic]))
                for t, _, topic, message in sorted(_messages(recording),
                                                   key=lambda item: (item[0], item[1])))
    _write_bag_directory(path, topics, messages, recording.info, storage)


def write_raw_bag(path: str | os.PathLike[str], topics: Sequence[BagTopic],
                  messages: Iterable[tuple[int, str, bytes]], info: Mapping[str, Any],
                  storage: str = 'mcap') -> None:
    """
    Write serialized messages, as received, as a rosbag2 directory at ``path``.

    ``messages`` are ``(timestamp ns, topic, CDR bytes)``; they are written in timestamp
    order (ties in the given order) on the connections of ``topics`` (every topic is
    declared, also one without messages). ``info`` goes into the metadata's ``custom_data``
    under :data:`CUSTOM_KEY` (JSON).

    Raises
    ------
    InputError
        ``path`` exists, an unknown storage, a message on an undeclared topic or with a
        negative timestamp.

    """
    ordered = sorted(messages, key=lambda item: int(item[0]))
    declared = {topic.name for topic in topics}
    for timestamp, topic, _ in ordered:
        if topic not in declared:
            raise InputError(f'message on undeclared topic {topic!r}', file=str(path))
        if int(timestamp) < 0:
            raise InputError(f'negative timestamp {timestamp} on {topic}', file=str(path))
    _write_bag_directory(path, topics, ordered, info, storage)


def _write_bag_directory(path: str | os.PathLike[str], topics: Sequence[BagTopic],
                         messages: Iterable[tuple[int, str, bytes]], info: Mapping[str, Any],
                         storage: str) -> None:
    """
    Write a rosbag2 directory atomically: into a temporary directory, then renamed.

    A failed write leaves nothing behind.
    """
    if storage not in STORAGES:
        raise InputError(f'expected a storage in {", ".join(STORAGES)}, got {storage!r}',
                         key='storage')
    target = Path(path)
    if target.exists():
        raise InputError('the bag exists already; expected a new path', file=str(target))
    target.parent.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix=f'.{target.name}.', dir=target.parent))
    try:
        bag_dir = scratch / target.name
        plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
        with Writer(bag_dir, version=9, storage_plugin=plugin) as writer:
            writer.set_custom_data(CUSTOM_KEY, json.dumps(plain_json(dict(info)),
                                                          sort_keys=True))
            connections = {topic.name: writer.add_connection(
                topic.name, topic.msgtype, typestore=TYPESTORE,
                offered_qos_profiles=list(topic.offered_qos)) for topic in topics}
            for timestamp, topic, data in messages:
                writer.write(connections[topic], int(timestamp), data)
        os.replace(bag_dir, target)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def plain_json(value: Any) -> Any:
    """
    JSON-safe copy: numpy scalars and arrays as Python values, non-finite floats None.

    Used for the bag's run metadata and for the report's ``summary.json``.
    """
    if isinstance(value, np.ndarray):
        return plain_json(value.tolist())
    if isinstance(value, np.generic):
        return plain_json(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(key): plain_json(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain_json(item) for item in value]
    return value


# ------------------------------------------------------------------------ reading


def _robot_row(kind: str, message: Any) -> tuple[int, list[float]]:
    if kind == 'pose':
        p = message.pose
        return _ns(message.header.stamp), [p.position.x, p.position.y, _yaw(p)]
    if kind == 'odom':
        p, twist = message.pose.pose, message.twist.twist
        return _ns(message.header.stamp), [p.position.x, p.position.y, _yaw(p),
                                           twist.linear.x, twist.angular.z]
    if kind == 'cmd_vel':
        return _ns(message.header.stamp), [message.twist.linear.x, message.twist.angular.z]
    vector = message.vector
    return _ns(message.header.stamp), [vector.x, vector.y, vector.z]


def _read_back(topic: str) -> bool:
    """Return whether :func:`read_bag` turns ``topic`` into arrays."""
    if topic in ('/clock', '/distances', '/min_distance', '/schedule'):
        return True
    parts = topic.strip('/').split('/')
    return len(parts) == 2 and (parts[1] == 'plan' or parts[1] in COLUMNS)


def read_bag(path: str | os.PathLike[str]) -> Recording:
    """
    Read a run's bag (:func:`write_raw_bag` or :func:`write_bag`) into a :class:`Recording`.

    Stamped messages are placed at their header stamp, the others at their bag timestamp.
    Only the topics of the arrays are deserialized; the others (markers, status, log,
    ...) are skipped.

    Raises
    ------
    InputError
        the path is not a readable rosbag2 directory.

    """
    source = Path(path)
    try:
        metadata = yaml.safe_load((source / 'metadata.yaml').read_text(encoding='utf-8'))
    except (OSError, yaml.YAMLError) as error:
        raise InputError(f'not a rosbag2 directory: {error}', file=str(source)) from None
    info = (metadata or {}).get('rosbag2_bagfile_information', {}) or {}
    custom = info.get('custom_data') or {}
    run_info = json.loads(custom[CUSTOM_KEY]) if CUSTOM_KEY in custom else {}
    rows: dict[tuple[str, str], list[list[float]]] = {}
    clock: list[int] = []
    plans: dict[str, list[PlanSample]] = {}
    distances: list[list[float]] = []
    minimum: list[list[float]] = []
    labels: list[str] = []
    schedule: list[ScheduleSample] = []
    robots: list[str] = []
    try:
        with Reader(source) as reader:
            for connection in reader.connections:
                parts = connection.topic.strip('/').split('/')
                if len(parts) == 2 and parts[0] not in robots:
                    robots.append(parts[0])
            wanted = [connection for connection in reader.connections
                      if _read_back(connection.topic)]
            for connection, timestamp, raw in reader.messages(connections=wanted):
                message = TYPESTORE.deserialize_cdr(raw, connection.msgtype)
                topic = connection.topic
                parts = topic.strip('/').split('/')
                if topic == '/clock':
                    clock.append(_ns(message.clock))
                elif topic == '/distances':
                    if message.layout.dim:
                        labels = [s for s in message.layout.dim[0].label.split(',') if s]
                    distances.append([timestamp, *[float(v) for v in message.data]])
                elif topic == '/min_distance':
                    minimum.append([timestamp, float(message.data)])
                elif topic == '/schedule':
                    schedule.append(ScheduleSample(_ns(message.header.stamp), [
                        StatusRecord(s.name, s.message, s.hardware_id, int(s.level),
                                     {kv.key: kv.value for kv in s.values})
                        for s in message.status]))
                elif len(parts) == 2 and parts[1] == 'plan':
                    plans.setdefault(parts[0], []).append(PlanSample(
                        _ns(message.header.stamp),
                        np.array([[p.pose.position.x, p.pose.position.y, _yaw(p.pose)]
                                  for p in message.poses]).reshape(-1, 3),
                        np.array([_ns(p.header.stamp) for p in message.poses],
                                 dtype=np.int64)))
                elif len(parts) == 2 and parts[1] == 'tube_level':
                    rows.setdefault((parts[1], parts[0]), []).append(
                        [timestamp, float(message.data)])
                elif len(parts) == 2 and parts[1] in COLUMNS:
                    t, values = _robot_row(parts[1], message)
                    rows.setdefault((parts[1], parts[0]), []).append([t, *values])
    except InputError:
        raise
    except Exception as error:  # noqa: B902 - rosbags raises its own error types
        raise InputError(f'cannot read the bag: {error}', file=str(source)) from None
    recording = Recording(robots=robots, clock=np.array(clock, dtype=np.int64),
                          pair_labels=labels, info=run_info)
    for (kind, robot), table in rows.items():
        getattr(recording, kind)[robot] = Series.from_rows(table, len(COLUMNS[kind]))
    for robot, samples in plans.items():
        recording.plans[robot] = samples
    recording.distances = Series.from_rows(distances, len(labels))
    recording.min_distance = Series.from_rows(minimum, 1)
    recording.schedule = schedule
    return recording


def bag_topics(path: str | os.PathLike[str]) -> dict[str, tuple[str, int]]:
    """Return topic -> (message type, message count) of a bag, as ``ros2 bag info``."""
    try:
        with Reader(Path(path)) as reader:
            return {name: (str(info.msgtype), int(info.msgcount))
                    for name, info in reader.topics.items()}
    except Exception as error:  # noqa: B902 - rosbags raises its own error types
        raise InputError(f'cannot read the bag: {error}', file=str(path)) from None
