"""
rosutil, the ros2cli stand-in: list, echo, call and param against live nodes.

The peers live in their own rclpy context, spun in a background thread
(``support.ros_harness.ThreadedRosHarness``); rosutil runs as it does from the shell
(``main(argv)`` in this process, or the module in a subprocess where the test needs
signals), on the same ``ROS_DOMAIN_ID`` (the file's ``DOMAIN_RANGES`` entry). Expected
outputs are ros2cli's formats (``ros2 topic echo`` YAML, ``ros2 param get`` lines), written
out by hand.
"""

from __future__ import annotations

import array
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
from typing import Any, Iterator

from geometry_msgs.msg import PoseStamped
import pytest
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Byte, Float64MultiArray, MultiArrayDimension, String, UInt8MultiArray
from std_srvs.srv import Trigger

from skidsync_ros.tools import rosutil
from support.ros_harness import domain_id, ThreadedRosHarness

ROOT = Path(__file__).resolve().parents[1]
HANG_LIMIT = 120.0     # a hang detector for subprocesses, not a timing threshold


@pytest.fixture
def peer(monkeypatch: pytest.MonkeyPatch) -> Iterator[ThreadedRosHarness]:
    """Start the peers' harness on the test's own domain, rosutil's ``ROS_DOMAIN_ID``."""
    created = ThreadedRosHarness(domain_id(__file__))
    monkeypatch.setenv('ROS_DOMAIN_ID', str(created.domain_id))
    yield created
    created.close()


def run(capsys: pytest.CaptureFixture, *argv: str) -> tuple[int, str, str]:
    """Run rosutil in-process; return (status, stdout, stderr)."""
    status = rosutil.main(list(argv))
    captured = capsys.readouterr()
    return status, captured.out, captured.err


@pytest.mark.pure
def test_yaml_is_ros2cli_format() -> None:
    """Nested messages, arrays of messages, numeric arrays, bytes, quoting, field order."""
    message = Float64MultiArray(data=[0.5, 1.25])
    message.layout.dim = [MultiArrayDimension(label='pair', size=2, stride=2)]
    assert rosutil.message_to_yaml(message) == (
        'layout:\n  dim:\n  - label: pair\n    size: 2\n    stride: 2\n  data_offset: 0\n'
        'data:\n- 0.5\n- 1.25\n')
    pose = PoseStamped()
    pose.header.frame_id = 'map'
    pose.header.stamp.sec = 3
    assert rosutil.message_to_yaml(pose).startswith(
        'header:\n  stamp:\n    sec: 3\n    nanosec: 0\n  frame_id: map\npose:\n'
        '  position:\n    x: 0.0\n')
    # uint8[] arrives as array.array: integers. A byte value is bytes: its characters
    # (rosidl_runtime_py), never the Python repr b'...'.
    assert isinstance(UInt8MultiArray(data=[0, 255]).data, array.array)
    assert rosutil.message_to_yaml(UInt8MultiArray(data=[0, 255])).endswith(
        'data:\n- 0\n- 255\n')
    assert rosutil.message_to_yaml(Byte(data=b'A')) == 'data: A\n'
    assert rosutil.message_to_yaml(String(data='a: b')) == "data: 'a: b'\n"


@pytest.mark.ros
def test_echo_count_and_latched_history(peer: ThreadedRosHarness,
                                        capsys: pytest.CaptureFixture) -> None:
    """--count 3 prints exactly three messages; a latched topic is read from its history."""
    talker = peer.node('talker')
    publisher = talker.create_publisher(String, '/rosutil_test/chatter', 10)
    sent = [0]

    def publish() -> None:
        sent[0] += 1
        publisher.publish(String(data=f'hello {sent[0]}'))

    talker.create_timer(0.05, publish)
    status, out, err = run(capsys, 'echo', '/rosutil_test/chatter', '--count', '3',
                           '--timeout', '60')
    assert (status, err) == (0, '')
    blocks = out.split('---\n')
    assert blocks[-1] == '' and len(blocks) == 4
    numbers = [int(block.split()[-1]) for block in blocks[:3]]
    assert numbers == list(range(numbers[0], numbers[0] + 3))

    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                         reliability=ReliabilityPolicy.RELIABLE)
    talker.create_publisher(String, 'rosutil_test/latched', latched).publish(
        String(data='kept'))
    status, out, _ = run(capsys, 'echo', 'rosutil_test/latched', 'std_msgs/msg/String',
                         '--count', '1', '--timeout', '60')
    assert (status, out) == (0, 'data: kept\n---\n')


@pytest.mark.ros
def test_echo_timeout_covers_the_whole_wait(peer: ThreadedRosHarness,
                                            capsys: pytest.CaptureFixture) -> None:
    """A topic with a silent publisher: --timeout ends the wait for messages too (status 2)."""
    peer.node('silent').create_publisher(String, '/rosutil_test/silent', 10)
    status, out, err = run(capsys, 'echo', '/rosutil_test/silent', '--count', '1',
                           '--timeout', '2')
    assert (status, out) == (2, '')
    assert err == ('rosutil: error: received 0 of 1 messages on /rosutil_test/silent '
                   'within 2 s\n')
    status, _, err = run(capsys, 'echo', '/rosutil_test/absent', '--timeout', '1')
    assert status == 2 and err == 'rosutil: error: topic /rosutil_test/absent not found ' \
        'within 1 s\n'


@pytest.mark.ros
@pytest.mark.multiprocess
def test_echo_is_continuous_by_default_and_stops_cleanly(peer: ThreadedRosHarness) -> None:
    """Without --count it keeps printing (here 5 messages and more); SIGINT: status 0."""
    talker = peer.node('talker')
    publisher = talker.create_publisher(String, '/rosutil_test/stream', 10)
    talker.create_timer(0.05, lambda: publisher.publish(String(data='tick')))
    env = dict(os.environ, ROS_DOMAIN_ID=str(peer.domain_id), PYTHONUNBUFFERED='1')
    process = subprocess.Popen(
        [sys.executable, '-m', 'skidsync_ros.tools.rosutil', 'echo', '/rosutil_test/stream'],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    try:
        separators = 0
        reader = threading.Timer(HANG_LIMIT, process.kill)
        reader.start()
        for line in process.stdout:
            separators += line == '---\n'
            if separators == 5:
                break
        reader.cancel()
        assert separators == 5, 'echo stopped before the fifth message'
        process.send_signal(signal.SIGINT)
        _, err = process.communicate(timeout=HANG_LIMIT)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 0
    assert 'Traceback' not in err


def run_process(domain: int, *argv: str) -> tuple[int, str, str]:
    """Run rosutil as a separate process, as from a shell; return (status, stdout, stderr)."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED='1')
    done = subprocess.run([sys.executable, '-m', 'skidsync_ros.tools.rosutil', *argv],
                          capture_output=True, text=True, env=env, cwd=ROOT,
                          timeout=HANG_LIMIT)
    return done.returncode, done.stdout, done.stderr


@pytest.mark.ros
@pytest.mark.multiprocess
def test_list_topics_services_nodes(peer: ThreadedRosHarness) -> None:
    """
    List topics, services and nodes, with types on -t (rosutil in its own process).

    Like ``ros2 topic list --no-daemon --spin-time``, a list shows what discovery found in
    ``--wait`` seconds; 5 s leaves room for discovery on a loaded machine.
    """
    node = peer.node('lister', namespace='/rosutil_test')
    node.create_publisher(String, 'words', 10)
    node.create_service(Trigger, 'poke', lambda request, response: response)
    status, out, _ = run_process(peer.domain_id, 'list', 'topics', '-t', '--wait', '5')
    assert status == 0 and '/rosutil_test/words [std_msgs/msg/String]\n' in out
    status, out, _ = run_process(peer.domain_id, 'list', 'services', '--wait', '5')
    assert status == 0 and '/rosutil_test/poke\n' in out
    assert '/rosutil_test/lister/get_parameters\n' in out
    status, out, err = run_process(peer.domain_id, 'list', 'nodes', '--wait', '5')
    assert (status, out, err) == (0, '/rosutil_test/lister\n', '')


@pytest.mark.ros
def test_call_service_and_robot_shorthand(peer: ThreadedRosHarness,
                                          capsys: pytest.CaptureFixture) -> None:
    """Call SERVICE [TYPE] [REQUEST], and call ROBOT for /ROBOT/request_start."""
    node = peer.node('server')
    answers = iter([True, False])

    def grant(request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success = next(answers)
        response.message = 'start=12.5' if response.success else 'no feasible start'
        return response

    node.create_service(Trigger, '/robot9/request_start', grant)
    status, out, err = run(capsys, 'call', 'robot9')
    assert (status, err) == (0, '')
    assert out == ('requester: making request: std_srvs.srv.Trigger_Request()\n\n'
                   'response:\nstd_srvs.srv.Trigger_Response(success=True, '
                   "message='start=12.5')\n\n")
    status, out, _ = run(capsys, 'call', '/robot9/request_start')
    assert status == 1 and "success=False, message='no feasible start'" in out
    status, _, err = run(capsys, 'call', '/robot9/request_start', 'std_srvs/srv/Trigger',
                         '{when: now}')
    assert status == 2 and 'Trigger_Request has no field' in err
    status, _, err = run(capsys, 'call', '/nobody/request_start', 'std_srvs/srv/Trigger',
                         '--timeout', '1')
    assert (status, err) == (2, 'rosutil: error: service /nobody/request_start not '
                                'available\n')


@pytest.mark.ros
def test_param_get_set_list(peer: ThreadedRosHarness, capsys: pytest.CaptureFixture) -> None:
    """ros2 param get/set/list through rcl_interfaces; refusals exit 1 with the reason."""
    node = peer.node('tuned', namespace='/robot1')
    node.declare_parameter('odom_timeout', 1.0)
    node.declare_parameter('mode', 'exact')
    node.declare_parameter('robots', ['robot1', 'robot2'])
    node.declare_parameter('fixed', True, ParameterDescriptor(read_only=True))

    def positive(parameters: list) -> SetParametersResult:
        for parameter in parameters:
            if parameter.name == 'odom_timeout' and not parameter.value > 0:
                return SetParametersResult(successful=False, reason='odom_timeout: > 0')
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(positive)
    assert run(capsys, 'param', 'get', '/robot1/tuned', 'odom_timeout') == (
        0, 'Double value is: 1.0\n', '')
    assert run(capsys, 'param', 'get', 'robot1/tuned', 'mode') == (
        0, 'String value is: exact\n', '')
    assert run(capsys, 'param', 'get', '/robot1/tuned', 'robots') == (
        0, "String values are: ['robot1', 'robot2']\n", '')
    assert run(capsys, 'param', 'set', '/robot1/tuned', 'odom_timeout', '2.5') == (
        0, 'Set parameter successful\n', '')
    assert node.get_parameter('odom_timeout').value == 2.5
    status, _, err = run(capsys, 'param', 'set', '/robot1/tuned', 'odom_timeout', '-1.0')
    assert (status, err) == (1, 'Set parameter failed: odom_timeout: > 0\n')
    status, _, err = run(capsys, 'param', 'set', '/robot1/tuned', 'fixed', 'false')
    assert status == 1 and err.startswith('Set parameter failed')
    assert node.get_parameter('fixed').value is True
    status, _, err = run(capsys, 'param', 'get', '/robot1/tuned', 'odom_timout')
    assert (status, err) == (1, 'Parameter not set: odom_timout\n')
    status, out, _ = run(capsys, 'param', 'list', '/robot1/tuned')
    assert status == 0 and '  odom_timeout\n' in out and '  use_sim_time\n' in out


@pytest.mark.parametrize('text, kind, field, value', [
    ('2.0', 'PARAMETER_DOUBLE', 'double_value', 2.0),
    ('2', 'PARAMETER_INTEGER', 'integer_value', 2),
    ('true', 'PARAMETER_BOOL', 'bool_value', True),
    ('hull', 'PARAMETER_STRING', 'string_value', 'hull'),
    ('[a, b]', 'PARAMETER_STRING_ARRAY', 'string_array_value', ['a', 'b']),
    ('[1.5, 2.5]', 'PARAMETER_DOUBLE_ARRAY', 'double_array_value', [1.5, 2.5]),
    ('{a: 1}', 'PARAMETER_STRING', 'string_value', '{a: 1}'),
])
@pytest.mark.pure
def test_param_values_are_read_as_yaml(text: str, kind: str, field: str, value: Any) -> None:
    """ros2 param set's value rules."""
    from rcl_interfaces.msg import ParameterType
    parsed = rosutil.parameter_value(text)
    assert parsed.type == getattr(ParameterType, kind)
    content = getattr(parsed, field)
    assert (list(content) if not isinstance(content, (str, bool, int, float)) else content) \
        == value


@pytest.mark.ros
def test_bad_arguments_exit_2(capsys: pytest.CaptureFixture) -> None:
    """Bad arguments exit with status 2, as does a type that is not a message type."""
    with pytest.raises(SystemExit) as stop:
        rosutil.main(['echo', '/x', '--count', '-1'])
    assert stop.value.code == 2
    with pytest.raises(SystemExit) as stop:
        rosutil.main(['echo', '/x', '--timeout', '0'])
    assert stop.value.code == 2
    capsys.readouterr()
    status, _, err = run(capsys, 'echo', '/x', 'std_msgs/msg/Nope', '--timeout', '0.5')
    assert (status, err) == (2, 'rosutil: error: unknown msg type std_msgs/msg/Nope\n')


@pytest.mark.pure
def test_console_script() -> None:
    """setup.py installs rosutil as a console script pointing at console_main."""
    setup = (ROOT / 'setup.py').read_text(encoding='utf-8')
    assert "'rosutil = skidsync_ros.tools.rosutil:console_main'" in setup
    assert callable(rosutil.console_main)
