"""The coordinator refuses new grants to robots on the monitor's departure hold."""

from pathlib import Path

import pytest
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String
from std_srvs.srv import Trigger

from skidsync_ros.core.io.delays import write_delays
from skidsync_ros.core.online.grants import parse_message
from support.coordinator_harness import call, coordinator, CoordinatorHarness, wait_for
from support.fixtures import make_delays
from support.ros_harness import domain_id

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)

pytestmark = pytest.mark.ros


def test_held_robot_gets_no_grant_until_the_hold_is_lifted(tmp_path: Path) -> None:
    data = make_delays({'r1': [[0.0, 0.0], [20.0, 0.0]], 'r2': [[10.0, -10.0], [10.0, 10.0]]},
                       {('r1', 'r2'): [(-9.7, 9.7)]})
    path = tmp_path / 'delays.yaml'
    write_delays(path, data)
    harness = CoordinatorHarness(domain_id(__file__))
    try:
        node = coordinator(harness, path)
        client_node = harness.node('hold_client')
        hold = client_node.create_publisher(String, '/departure_hold', LATCHED)
        r1 = client_node.create_client(Trigger, '/r1/request_start')
        r2 = client_node.create_client(Trigger, '/r2/request_start')
        granted = call(r1)
        assert granted.success
        hold.publish(String(data='r1,r2'))
        wait_for(lambda: node.held == {'r1', 'r2'}, what='hold received')
        refused = call(r2)
        assert not refused.success
        assert parse_message(refused.message)['error'] == 'departure_held'
        # A grant that stands is still returned to the robot that holds it.
        again = call(r1)
        assert again.success
        assert parse_message(again.message)['start_time'] == \
            parse_message(granted.message)['start_time']
        hold.publish(String(data=''))
        wait_for(lambda: not node.held, what='hold lifted')
        assert call(r2).success
    finally:
        harness.close()
