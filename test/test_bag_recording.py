"""
The run bags are recorded from the wire (tools/experiment/recorder.py, core/io/bagio.py).

In one process, small stand-ins of the nodes publish on the system's topics with the
nodes' own types and QoS (a simulation with ``/clock``, pose and odometry with a non-zero
covariance; a tracker in ``/r1`` with its status and a log line; a monitor with markers
and a latched alarm; a coordinator with a latched plan and schedule published before the
recorder exists). The experiment's :class:`TopicRecorder` subscribes raw to every topic,
:func:`write_raw_bag` writes what it received, and the bag is opened twice, with rosbags
and with the independent ``mcap`` reader (skipped, with its reason, where the ``mcap``
package is not installed): the topics, message counts and types must be those published,
the messages those that were on the wire, and the latched topics offered as latched.

The experiment's :class:`Driver` (the recorder's host) among stand-ins of the nodes: it
acknowledges an instant only after the tracker's ``tracker_status`` carries the granted
``plan_start`` and only once its ``lockstep_ack`` publisher has matched the simulation, and
its bag places the unstamped tube levels and distances at the instant they belong to.
Domain ids 200-201 (``DOMAIN_RANGES``).
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any, Optional

from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry, Path as PathMsg
import pytest
from rcl_interfaces.msg import Log
from rclpy.node import Node
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import Reader
from rosgraph_msgs.msg import Clock
from std_msgs.msg import (Float64, Float64MultiArray, Header, MultiArrayDimension,
                          MultiArrayLayout)
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray
import yaml

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.io.bagio import (BagTopic, read_bag, topic_types, TYPESTORE,
                                        write_raw_bag)
from skidsync_ros.nodes.rosconv import LATCHED, stamp_from_nanoseconds
from skidsync_ros.tools.experiment.driver import Driver
from skidsync_ros.tools.experiment.recorder import TopicRecorder
from support.ros_harness import closing_factory, domain_id, RosHarness

ROBOTS = ['r1']
TS_NS = 100_000_000
STEPS = 5
COVARIANCE = [0.0] * 36
COVARIANCE[0] = COVARIANCE[7] = 1e-4
COVARIANCE[35] = 3e-4


def time_msg(ns: int) -> TimeMsg:
    """Return the stamp of ``ns`` nanoseconds."""
    return stamp_from_nanoseconds(ns)


def add_stand_in_nodes(owner: Any, harness: RosHarness) -> None:
    """
    Give ``owner`` the four stand-in nodes, in the real nodes' namespaces, on ``harness``.

    Attributes set: ``simulation``, ``tracker`` (``/r1``), ``monitor``, ``coordinator`` and
    the publishers every stand-in needs: ``clock``, ``pose``, ``odom``, ``status``,
    ``plan`` and ``schedule`` (the latched ones with the real nodes' profile).
    """
    context = harness.context
    owner.simulation = harness.add(Node('simulation', context=context))
    owner.tracker = harness.add(Node('tracker', namespace='/r1', context=context))
    owner.monitor = harness.add(Node('monitor', context=context))
    owner.coordinator = harness.add(Node('coordinator', context=context))
    owner.clock = owner.simulation.create_publisher(Clock, '/clock', 10)
    owner.pose = owner.simulation.create_publisher(PoseStamped, 'r1/pose', 10)
    owner.odom = owner.simulation.create_publisher(Odometry, 'r1/odom', 10)
    owner.status = owner.tracker.create_publisher(DiagnosticStatus, 'tracker_status', 10)
    owner.plan = owner.coordinator.create_publisher(PathMsg, 'r1/plan', LATCHED)
    owner.schedule = owner.coordinator.create_publisher(DiagnosticArray, 'schedule', LATCHED)


class Publishers:
    """Stand-ins of the nodes, publishing what the real ones publish, and what they sent."""

    def __init__(self, harness: RosHarness) -> None:
        """Create the nodes (in the namespaces of the real ones) and their publishers."""
        add_stand_in_nodes(self, harness)
        self.markers = self.monitor.create_publisher(MarkerArray, 'markers', 10)
        self.alarm = self.monitor.create_publisher(DiagnosticStatus, 'safety_alarm', LATCHED)
        #: topic -> the messages published on it, in order.
        self.sent: dict[str, list[Any]] = {}

    def send(self, topic: str, publisher: Any, message: Any) -> None:
        """Publish ``message`` and keep it under ``topic`` (root-namespace name)."""
        publisher.publish(message)
        self.sent.setdefault(topic, []).append(message)

    def latched_before_recording(self) -> None:
        """Publish the coordinator's plan and schedule before anyone listens."""
        plan = PathMsg()
        plan.header.stamp = time_msg(2 * TS_NS)
        plan.header.frame_id = 'map'
        for k, x in enumerate((0.0, 4.0)):
            pose = PoseStamped()
            pose.header.stamp = time_msg(2 * TS_NS + k * 20 * 10 ** 9)
            pose.pose.position.x = x
            plan.poses.append(pose)
        self.send('/r1/plan', self.plan, plan)
        schedule = DiagnosticArray()
        schedule.status = [DiagnosticStatus(name='r1', values=[
            KeyValue(key='start_time', value='0.200000000')])]
        self.send('/schedule', self.schedule, schedule)

    def step(self, k: int) -> None:
        """Publish the messages of instant k: clock, pose, odometry, status, markers."""
        t = k * TS_NS
        self.send('/clock', self.clock, Clock(clock=time_msg(t)))
        pose = PoseStamped()
        pose.header.stamp = time_msg(t)
        pose.header.frame_id = 'map'
        pose.pose.position.x = 0.1 * k
        pose.pose.orientation.w = 1.0
        self.send('/r1/pose', self.pose, pose)
        odom = Odometry()
        odom.header.stamp = time_msg(t)
        odom.header.frame_id = 'r1/odom'
        odom.child_frame_id = 'r1/base_link'
        odom.pose.pose.position.x = 0.1 * k + 0.001
        odom.pose.covariance = COVARIANCE
        odom.twist.twist.linear.x = 0.2
        self.send('/r1/odom', self.odom, odom)
        status = DiagnosticStatus(name='r1', message='waiting', values=[
            KeyValue(key='state', value='waiting'),
            KeyValue(key='plan_start', value='0.200000000')])
        self.send('/r1/tracker_status', self.status, status)
        marker = Marker(ns='footprint', id=0, type=Marker.CYLINDER)
        marker.header.stamp = time_msg(t)
        self.send('/markers', self.markers, MarkerArray(markers=[marker]))
        self.tracker.get_logger().info(f'step {k}')


class Recorder:
    """The experiment's recorder in a node of its own; the clock sets the instant."""

    def __init__(self, harness: RosHarness) -> None:
        """Subscribe raw to every topic of the fleet ``ROBOTS``."""
        self.node = harness.add(Node('driver', context=harness.context))
        self.instant: Optional[int] = None
        self.recorder = TopicRecorder(self.node, ROBOTS, {'/clock': self._on_clock},
                                      lambda: self.instant or 0)

    def _on_clock(self, message: Clock, index: int) -> int:
        self.instant = message.clock.sec * 1_000_000_000 + message.clock.nanosec
        return self.instant


def matched(publishers: Publishers, recorder: TopicRecorder) -> bool:
    """Check that the recorder matched every stand-in publisher."""
    return all(recorder.publisher_count(topic) > 0 for topic in publishers.sent) and (
        recorder.publisher_count('/r1/tracker_status') > 0
        and recorder.publisher_count('/markers') > 0
        and recorder.publisher_count('/clock') > 0)


@pytest.fixture(scope='module')
def recorded(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Record the stand-ins' traffic through real DDS and write the bag."""
    path = tmp_path_factory.mktemp('recording') / 'run_01'
    with closing_factory(lambda: RosHarness(domain_id(__file__))) as make:
        harness = make()
        publishers = Publishers(harness)
        publishers.latched_before_recording()
        harness.drain(5)
        recorder = Recorder(harness).recorder
        harness.spin_until(lambda: matched(publishers, recorder))
        harness.spin_until(lambda: recorder.counts['/r1/plan'] == 1
                           and recorder.counts['/schedule'] == 1)
        for k in range(STEPS):
            publishers.step(k)
            harness.spin_until(lambda: recorder.counts['/markers'] == k + 1
                               and recorder.counts['/r1/odom'] == k + 1)
        publishers.send('/safety_alarm', publishers.alarm, DiagnosticStatus(
            level=DiagnosticStatus.ERROR, name='r1-r1', message='too close'))
        logged = [f'step {k}' for k in range(STEPS)]

        def complete() -> bool:
            return all(recorder.counts[t] == len(m) for t, m in publishers.sent.items()) and (
                rosout_texts(recorder) >= set(logged))
        harness.spin_until(complete)
        recorder.note_publishers()
        write_raw_bag(path, recorder.bag_topics(), recorder.recorded(), {'run': 1})
    return {'path': path, 'sent': publishers.sent, 'logged': logged}


def rosout_texts(recorder: TopicRecorder) -> set[str]:
    """Return the texts of the tracker's /rosout messages recorded so far."""
    texts = set()
    for _, topic, data in recorder.recorded():
        if topic == '/rosout':
            message = deserialize_message(data, Log)
            if message.name == 'r1.tracker':
                texts.add(message.msg)
    return texts


def same_messages(recorded: list[bytes], sent: list[Any]) -> bool:
    """
    Check that the recorded bytes are the messages sent, in order.

    Compared as messages: the CDR padding bytes are not defined, so two serializations of
    one message may differ in them.
    """
    return len(recorded) == len(sent) and all(
        deserialize_message(data, type(message)) == message
        for data, message in zip(recorded, sent))


def bag_messages(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    """Return topic -> [(timestamp, bytes)] of a bag, read with rosbags."""
    result: dict[str, list[tuple[int, bytes]]] = {}
    with Reader(path) as reader:
        for connection, timestamp, data in reader.messages():
            result.setdefault(connection.topic, []).append((timestamp, bytes(data)))
    return result


@pytest.mark.ros
def test_rosbags_reads_every_topic_with_the_bytes_sent(recorded: dict[str, Any]) -> None:
    """Every topic declared with its type; each published message, once, in order."""
    with Reader(recorded['path']) as reader:
        types = {name: info.msgtype for name, info in reader.topics.items()}
        counts = {name: info.msgcount for name, info in reader.topics.items()}
    assert types == topic_types(ROBOTS)
    messages = bag_messages(recorded['path'])
    for topic, sent in recorded['sent'].items():
        assert counts[topic] == len(sent), topic
        assert same_messages([data for _, data in messages[topic]], sent), topic
    silent = set(types) - set(recorded['sent']) - {'/rosout'}
    assert all(counts[topic] == 0 for topic in silent), {t: counts[t] for t in silent}
    # the stamps: /clock at its value, the others at the instant they were received
    assert [t for t, _ in messages['/clock']] == [k * TS_NS for k in range(STEPS)]
    assert [t for t, _ in messages['/r1/plan']] == [0]


@pytest.mark.ros
def test_the_wire_content_survives(recorded: dict[str, Any]) -> None:
    """Odometry covariance, markers, tracker status and the log, as the nodes sent them."""
    messages = bag_messages(recorded['path'])
    odom = TYPESTORE.deserialize_cdr(messages['/r1/odom'][-1][1], 'nav_msgs/msg/Odometry')
    assert list(odom.pose.covariance) == COVARIANCE
    status = TYPESTORE.deserialize_cdr(messages['/r1/tracker_status'][0][1],
                                       'diagnostic_msgs/msg/DiagnosticStatus')
    assert {kv.key: kv.value for kv in status.values}['plan_start'] == '0.200000000'
    markers = TYPESTORE.deserialize_cdr(messages['/markers'][0][1],
                                        'visualization_msgs/msg/MarkerArray')
    assert markers.markers[0].ns == 'footprint'
    logs = [TYPESTORE.deserialize_cdr(data, 'rcl_interfaces/msg/Log')
            for _, data in messages['/rosout']]
    assert [log.msg for log in logs if log.name == 'r1.tracker'] == recorded['logged']
    rec = read_bag(recorded['path'])
    assert rec.robots == ROBOTS and rec.info == {'run': 1}
    assert rec.odom['r1'].t.tolist() == [k * TS_NS for k in range(STEPS)]
    assert rec.plans['r1'][0].stamps.tolist() == [2 * TS_NS, 2 * TS_NS + 20 * 10 ** 9]


@pytest.mark.ros
def test_the_offered_qos_is_the_publishers(recorded: dict[str, Any]) -> None:
    """Latched topics offered TRANSIENT_LOCAL, streams VOLATILE; one profile per publisher."""
    metadata = yaml.safe_load((recorded['path'] / 'metadata.yaml').read_text())
    topics = {entry['topic_metadata']['name']: entry['topic_metadata'] for entry in
              metadata['rosbag2_bagfile_information']['topics_with_message_count']}

    def profiles(topic: str) -> list[dict[str, Any]]:
        offered = topics[topic]['offered_qos_profiles']
        return yaml.safe_load(offered) if isinstance(offered, str) else offered
    for topic in ('/r1/plan', '/schedule', '/safety_alarm'):
        assert [p['durability'] for p in profiles(topic)] == ['transient_local'], topic
        assert profiles(topic)[0]['reliability'] == 'reliable', topic
    for topic in ('/clock', '/r1/odom', '/markers', '/r1/tracker_status'):
        assert [p['durability'] for p in profiles(topic)] == ['volatile'], topic
    assert profiles('/departure_hold') == []          # nobody published it


@pytest.mark.ros
def test_the_mcap_reader_agrees(recorded: dict[str, Any]) -> None:
    """The MCAP file, read with the ``mcap`` package: channels, schemas, messages."""
    reader_module = pytest.importorskip(
        'mcap.reader', reason='the mcap package (PyPI "mcap", the MCAP project\'s reader) '
        'is not installed; rosbags alone read this bag')
    files = list(recorded['path'].glob('*.mcap'))
    assert len(files) == 1
    found: dict[str, list[bytes]] = {}
    schemas: dict[str, str] = {}
    with files[0].open('rb') as stream:
        reader = reader_module.make_reader(stream)
        for schema, channel, message in reader.iter_messages():
            assert channel.message_encoding == 'cdr'
            schemas[channel.topic] = schema.name
            found.setdefault(channel.topic, []).append(bytes(message.data))
        summary = reader.get_summary()
    channels = {channel.topic for channel in summary.channels.values()}
    assert channels == set(topic_types(ROBOTS))
    for topic, sent in recorded['sent'].items():
        assert same_messages(found[topic], sent), topic
        assert schemas[topic] == topic_types(ROBOTS)[topic], topic
    assert schemas['/rosout'] == 'rcl_interfaces/msg/Log'


@pytest.mark.pure
def test_write_raw_bag_refuses_what_it_cannot_place(tmp_path: Path) -> None:
    """A message on an undeclared topic or before t = 0 is refused, and nothing is left."""
    topics = [BagTopic('/clock', 'rosgraph_msgs/msg/Clock')]
    data = serialize_message(Clock())
    with pytest.raises(InputError, match="undeclared topic '/other'"):
        write_raw_bag(tmp_path / 'a', topics, [(0, '/other', data)], {})
    with pytest.raises(InputError, match='negative timestamp -1 on /clock'):
        write_raw_bag(tmp_path / 'b', topics, [(-1, '/clock', data)], {})
    write_raw_bag(tmp_path / 'c', topics, [(5, '/clock', data), (1, '/clock', data)], {})
    with Reader(tmp_path / 'c') as reader:
        assert [t for _, t, _ in reader.messages()] == [1, 5]
    assert sorted(p.name for p in tmp_path.iterdir()) == ['c']


# ------------------------------------------------------------------------ the driver


class FleetStandIn:
    """Stand-ins of the nodes around the driver: what it waits for at each instant."""

    def __init__(self, harness: RosHarness) -> None:
        """Create the publishers, subscriptions and the request_start service."""
        self.harness = harness
        add_stand_in_nodes(self, harness)
        self.cmd = self.tracker.create_publisher(TwistStamped, 'cmd_vel', 10)
        self.error = self.tracker.create_publisher(Vector3Stamped, 'tracking_error', 10)
        self.level = self.tracker.create_publisher(Float64, 'tube_level', 10)
        self.distances = self.monitor.create_publisher(Float64MultiArray, 'distances', 10)
        self.minimum = self.monitor.create_publisher(Float64, 'min_distance', 10)
        # the monitor's and the tracker's subscriptions the driver checks before the start
        self.tracker.create_subscription(Odometry, 'odom', lambda msg: None, 10)
        self.monitor.create_subscription(PoseStamped, 'r1/pose', lambda msg: None, 10)
        self.requests: list[str] = []
        self.coordinator.create_service(Trigger, 'r1/request_start', self._on_request)
        self.acks: list[Header] = []

    def _on_request(self, request: Trigger.Request, response: Trigger.Response) -> Any:
        self.requests.append('r1')
        response.success = True
        response.message = ('request_time=0.000000000 start_time=0.200000000 '
                            'delay=0.200000000 binding=none')
        return response

    def listen_to_acks(self) -> None:
        """Subscribe the simulation to lockstep_ack (as the real one does from its start)."""
        self.simulation.create_subscription(Header, 'lockstep_ack', self.acks.append, 10)

    def instant(self, k: int, status: bool = True) -> None:
        """Publish what the nodes publish at instant k (tube level and error: see tests)."""
        t = time_msg(k * TS_NS)
        self.clock.publish(Clock(clock=t))
        self.step_messages(k, status)

    def step_messages(self, k: int, status: bool) -> None:
        """Publish instant k's pose, odometry, command, distances and (or not) status."""
        t = time_msg(k * TS_NS)
        pose = PoseStamped()
        pose.header.stamp = t
        self.pose.publish(pose)
        odom = Odometry()
        odom.header.stamp = t
        self.odom.publish(odom)
        command = TwistStamped()
        command.header.stamp = t
        self.cmd.publish(command)
        if status:
            self.status_with('0.200000000' if k > 0 else '')
        layout = MultiArrayLayout(dim=[MultiArrayDimension(label='r1-r2', size=1, stride=1)])
        self.distances.publish(Float64MultiArray(layout=layout, data=[1.0]))
        self.minimum.publish(Float64(data=1.0))

    def status_with(self, plan_start: str) -> None:
        """Publish a tracker_status whose plan_start is ``plan_start``."""
        self.status.publish(DiagnosticStatus(name='r1', message='waiting', values=[
            KeyValue(key='state', value='waiting'), KeyValue(key='plan_start',
                                                             value=plan_start)]))

    def tracking(self, k: int) -> None:
        """Publish the tracking error stamped at instant k."""
        error = Vector3Stamped()
        error.header.stamp = time_msg(k * TS_NS)
        self.error.publish(error)

    def granted_plan(self) -> None:
        """Publish the plan of the grant (start 0.2 s)."""
        plan = PathMsg()
        plan.header.stamp = time_msg(2 * TS_NS)
        for k in range(2):
            pose = PoseStamped()
            pose.header.stamp = time_msg(2 * TS_NS + k * 10 ** 9)
            pose.pose.position.x = float(k)
            plan.poses.append(pose)
        self.plan.publish(plan)


def spin_driver(harness: RosHarness, driver: Driver, condition: Any) -> None:
    """Spin, letting the driver advance as the run loop does, until ``condition()``."""
    def advanced() -> bool:
        driver.advance()
        return bool(condition())
    harness.spin_until(advanced)


def drain_driver(harness: RosHarness, driver: Driver) -> None:
    """Spin a while, letting the driver advance, so that whatever it would do is done."""
    for _ in range(30):
        harness.drain(1)
        driver.advance()


@pytest.mark.ros
def test_driver_waits_for_plan_start_and_a_matched_ack(tmp_path: Path) -> None:
    """
    Acknowledge t_0 after the tracker's plan_start and the ack's match; stamp by instant.

    The driver acknowledges t_0 only after the tracker reports the granted plan_start and
    the simulation has matched lockstep_ack; that status (published when the tracker takes
    the plan) does not stand for the status of t_1, which the driver waits for. Its bag
    places the unstamped messages at their instant, not at the instant they arrived.
    """
    data = SimpleNamespace(robots=['r1'], sampling_time=TS_NS * 1e-9)
    with closing_factory(lambda: RosHarness(domain_id(__file__))) as make:
        harness = make()
        fleet = FleetStandIn(harness)
        driver = Driver(harness.context, data, {'r1': (0, 0.0)}, 50 * TS_NS)
        harness.add(driver.node)
        harness.spin_until(lambda: not driver.nodes_ready())
        driver.arm()
        fleet.instant(0)
        fleet.tracking(0)
        fleet.level.publish(Float64(data=0.5))
        spin_driver(harness, driver, lambda: fleet.requests == ['r1'])
        fleet.granted_plan()
        spin_driver(harness, driver, lambda: driver.plans['r1'] == [2 * TS_NS])
        fleet.status_with('')                       # a status without the plan
        drain_driver(harness, driver)
        assert driver.acked is None
        assert driver.waiting_for() == 'the tracker of r1 to confirm its plan'
        fleet.status_with('0.200000000')            # the tracker holds the plan
        spin_driver(harness, driver, lambda: driver.confirmed['r1'] == [2 * TS_NS])
        drain_driver(harness, driver)
        assert driver.acked is None                 # nobody listens to lockstep_ack yet
        assert driver.waiting_for() == 'the simulation to match lockstep_ack'
        fleet.listen_to_acks()
        spin_driver(harness, driver, lambda: len(fleet.acks) == 1)
        assert (fleet.acks[0].stamp.sec, fleet.acks[0].stamp.nanosec) == (0, 0)
        assert fleet.acks[0].frame_id == 'driver' and driver.acked == 0
        assert driver.state.grants['r1'].start_time == 0.2
        # instant 1, first without the tracker's status; its tube level and distances
        # arrive only after the clock of instant 2
        fleet.instant(1, status=False)
        fleet.tracking(1)
        spin_driver(harness, driver, lambda: len(driver.error_stamps['r1']) == 2
                    and driver.recorder.counts['/min_distance'] == 2)
        drain_driver(harness, driver)
        assert driver.acked == 0 and driver.waiting_for() == 'tracker_status of r1'
        fleet.status_with('0.200000000')
        spin_driver(harness, driver, lambda: len(fleet.acks) == 2)
        assert (fleet.acks[1].stamp.sec, fleet.acks[1].stamp.nanosec) == (0, TS_NS)
        fleet.clock.publish(Clock(clock=time_msg(2 * TS_NS)))
        spin_driver(harness, driver, lambda: driver.tick == 2 * TS_NS)
        fleet.level.publish(Float64(data=0.25))
        spin_driver(harness, driver, lambda: len(driver.level_indices['r1']) == 2
                    and driver.recorder.counts['/distances'] == 2)
        topics, messages = driver.finish()
    write_raw_bag(tmp_path / 'bag', topics, messages, {})
    rec = read_bag(tmp_path / 'bag')
    assert rec.tracking_error['r1'].t.tolist() == [0, TS_NS]
    assert rec.tube_level['r1'].t.tolist() == [0, TS_NS]
    assert rec.tube_level['r1'].values[:, 0].tolist() == [0.5, 0.25]
    assert rec.distances.t.tolist() == [0, TS_NS]
    assert rec.clock.tolist() == [0, TS_NS, 2 * TS_NS]
    assert [plan.t for plan in rec.plans['r1']] == [2 * TS_NS]
