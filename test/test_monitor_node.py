"""Tests of the distance monitor: core/online/monitoring.py and nodes/monitor.py (in-process)."""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path as FilePath
import subprocess
import sys
from typing import Any, Optional

from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
import numpy as np
import pytest
from rcl_interfaces.msg import Log
from rclpy.parameter import Parameter
from std_msgs.msg import Float64, Float64MultiArray
from visualization_msgs.msg import Marker, MarkerArray

from skidsync_ros.core.io.delays import DelaysData, PER_TYPE_FIELDS, write_delays
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.online.monitoring import (PathDecimator, SameInstantRounds,
                                                 ViolationTracker, circle_points, ellipse_points,
                                                 minimum_distance, pair_labels, pairwise_distances,
                                                 tube_ellipse)
from skidsync_ros.core.common.trajectory import world_shape
from skidsync_ros.nodes.monitor import MonitorNode
from skidsync_ros.nodes.rosconv import LATCHED
from support.fixtures import make_delays
from support.ros_harness import closing_factory, domain_id, RosHarness, stamp

WAYPOINTS = {'robot1': [[0.0, 0.0], [4.0, 0.0]],
             'robot2': [[0.0, 3.0], [4.0, 3.0]],
             'robot3': [[10.0, 0.0], [10.0, 4.0]]}
WINDOWS = {('robot1', 'robot2'): [(-3.0, 3.0)]}


# ---------------------------------------------------------------- pure helpers

@pytest.mark.pure
def test_pairwise_distances_and_labels() -> None:
    robots = ['a', 'b', 'c']
    labels, distances = pairwise_distances({'a': (0, 0), 'b': (3, 4), 'c': (6, 8, 1.0)},
                                           robots)
    assert labels == ['a-b', 'a-c', 'b-c'] == pair_labels(robots)
    assert distances == pytest.approx([5.0, 10.0, 5.0])
    assert minimum_distance(distances) == 5.0
    assert minimum_distance([]) == math.inf
    with pytest.raises(InputError, match="robot 'c'"):
        pairwise_distances({'a': (0, 0), 'b': (1, 1)}, robots)
    with pytest.raises(InputError, match='finite position'):
        pairwise_distances({'a': (0, 0), 'b': (1, math.nan), 'c': (2, 2)}, robots)


@pytest.mark.pure
def test_violation_tracker_reports_each_violation_once() -> None:
    tracker = ViolationTracker(0.86)
    rounds = [[2.0, 5.0], [0.8, 5.0], [0.5, 0.7], [0.7, 0.7], [0.86, 0.9], [0.3, 0.9]]
    events = [tracker.update(['a-b', 'a-c'], d, float(k)) for k, d in enumerate(rounds)]
    began = [(e.pair, e.time) for round_ in events for e in round_ if e.began]
    ended = [(e.pair, e.time) for round_ in events for e in round_ if not e.began]
    assert began == [('a-b', 1.0), ('a-c', 2.0), ('a-b', 5.0)]
    assert ended == [('a-b', 4.0), ('a-c', 4.0)]     # at exactly 0.86 it has recovered
    assert tracker.count == 3 and tracker.active == {'a-b': 0.3}
    with pytest.raises(InputError):
        ViolationTracker(0.0)


@pytest.mark.pure
def test_ellipse_points_lie_on_the_boundary() -> None:
    rng = np.random.default_rng(3)
    root = rng.normal(size=(2, 2))
    shape = root @ root.T + 0.01 * np.eye(2)
    points = ellipse_points(shape, (1.0, -2.0), 60)
    offsets = points - np.array([1.0, -2.0])
    quadratic = np.einsum('ij,jk,ik->i', offsets, np.linalg.inv(shape), offsets)
    assert quadratic == pytest.approx(np.ones(61), abs=1e-9)
    assert points[0] == pytest.approx(points[-1])
    with pytest.raises(InputError, match='positive semidefinite'):
        ellipse_points(np.diag([1.0, -1.0]), (0.0, 0.0))


@pytest.mark.pure
def test_tube_ellipse_is_rotated_and_scaled_by_the_level() -> None:
    heading = math.radians(30.0)
    points = tube_ellipse(np.diag([0.2 ** 2, 0.3 ** 2]), 4.0, heading, (0.0, 0.0), 360)
    along = np.array([math.cos(heading), math.sin(heading)])
    across = np.array([-math.sin(heading), math.cos(heading)])
    # Semi-axes 2 * 0.2 along the segment and 2 * 0.3 across it.
    assert np.max(points @ along) == pytest.approx(0.4, rel=1e-3)
    assert np.max(points @ across) == pytest.approx(0.6, rel=1e-3)
    shape = world_shape(4.0 * np.diag([0.04, 0.09]), heading)
    assert points == pytest.approx(ellipse_points(shape, (0.0, 0.0), 360))
    radius = np.linalg.norm(circle_points((1.0, 1.0), 0.43) - 1.0, axis=1)
    assert radius == pytest.approx(np.full(49, 0.43))


@pytest.mark.pure
def test_path_decimator_spacing_and_thinning() -> None:
    path = PathDecimator(0.1, max_points=10)
    kept = [path.add((0.03 * k, 0.0)) for k in range(8)]
    assert kept == [True, False, False, False, True, False, False, False]
    for k in range(40):
        path.add((1.0 + 0.2 * k, 0.0))
    points = path.points
    assert len(points) <= 10 and points[-1] == pytest.approx((8.8, 0.0))
    assert points[0] == (0.0, 0.0)                   # the oldest point survives thinning
    with pytest.raises(InputError):
        PathDecimator(0.0)


@pytest.mark.pure
def test_same_instant_rounds_pair_poses_of_one_instant() -> None:
    rounds: SameInstantRounds[tuple[float, float]] = SameInstantRounds(['robot1', 'robot2'])
    assert rounds.add('robot2', 0, (0.0, 3.0))       # robot1's pose of t = 0 is lost
    assert rounds.complete() is None
    assert rounds.add('robot1', 1_000, (0.2, 0.0))
    assert rounds.complete() is None                 # robot2 is still at t = 0
    assert rounds.add('robot2', 1_000, (0.2, 3.01))
    assert rounds.complete() == 1_000 and rounds.last_round == 1_000
    assert rounds.complete() is None                 # reported once
    _, distances = pairwise_distances(rounds.poses(), rounds.robots)
    assert distances == pytest.approx([3.01])        # not the 3.0 of t = 0 against t = 1
    # Poses not newer than the last round, or older than the robot's latest, are ignored.
    assert not rounds.add('robot1', 0, (9.0, 9.0))
    assert not rounds.add('robot2', 1_000, (9.0, 9.0))
    assert rounds.add('robot1', 3_000, (0.6, 0.0))
    assert not rounds.add('robot1', 2_000, (9.0, 9.0))
    assert rounds.add('robot2', 2_000, (9.0, 9.0))   # newer for robot2, but not a round
    assert rounds.complete() is None
    assert rounds.add('robot2', 3_000, (0.6, 3.03))
    assert rounds.complete() == 3_000
    assert rounds.poses() == {'robot1': (0.6, 0.0), 'robot2': (0.6, 3.03)}
    with pytest.raises(InputError, match="robot 'robot3'"):
        rounds.add('robot3', 4_000, (0.0, 0.0))
    with pytest.raises(InputError):
        SameInstantRounds(['robot1', 'robot1'])


# ---------------------------------------------------------------- node

class Harness(RosHarness):
    """A monitor on sim time and a tester publishing poses, plans and /clock."""

    def __init__(self, tmp_path: FilePath, overrides: Optional[dict] = None,
                 data: Optional[DelaysData] = None) -> None:
        if data is None:
            data = make_delays(WAYPOINTS, windows=WINDOWS)
            data.tube_levels['robot1'] = np.array([[0.0, 1.0], [2.0, 4.0]])
        self.data: DelaysData = data
        params = tmp_path / 'delays.yaml'
        write_delays(params, self.data)
        super().__init__(domain_id(__file__))
        parameters = {'use_sim_time': True, **(overrides or {})}
        self.monitor = self.add(MonitorNode(
            context=self.context, cli_args=['--ros-args', '--params-file', str(params)],
            parameter_overrides=[Parameter(k, value=v) for k, v in parameters.items()]),
            sim_time=True)
        self.add_tester()
        self.pose_pubs = {r: self.tester.create_publisher(PoseStamped, f'/{r}/pose', 10)
                          for r in WAYPOINTS}
        self.plan_pub = self.tester.create_publisher(Path, '/robot1/plan', LATCHED)
        self.distances: list[Float64MultiArray] = []
        self.minima: list[float] = []
        self.markers: list[MarkerArray] = []
        self.logs: list[Log] = []
        sub = self.tester.create_subscription
        self.subs = [sub(Float64MultiArray, '/distances', self.distances.append, 10),
                     sub(Float64, '/min_distance', lambda m: self.minima.append(m.data), 10),
                     sub(MarkerArray, '/markers', self.markers.append, 10)]
        sub(Log, '/rosout', self._on_log, 100)
        self.spin_until(lambda: all(p.get_subscription_count() > 0
                                    for p in [self.clock_pub, self.plan_pub,
                                              *self.pose_pubs.values()])
                        and all(s.get_publisher_count() > 0 for s in self.subs))

    def _on_log(self, msg: Log) -> None:
        if msg.name == 'monitor':
            self.logs.append(msg)

    def warnings(self) -> list[str]:
        return [m.msg for m in self.logs if m.level == Log.WARN]

    def pose(self, robot: str, t: float, x: float, y: float, wait: bool = True) -> None:
        """Publish a pose; with ``wait``, spin until the monitor has kept it."""
        msg = PoseStamped()
        msg.header.stamp = stamp(t)
        msg.header.frame_id = 'map'
        msg.pose.position.x, msg.pose.position.y = float(x), float(y)
        msg.pose.orientation.w = 1.0
        self.pose_pubs[robot].publish(msg)
        if wait:
            self.spin_until(lambda: robot in self.monitor._poses
                            and self.monitor._poses[robot][:2] == (float(x), float(y)))

    def round(self, t: float, positions: dict[str, tuple[float, float]]) -> Float64MultiArray:
        before = len(self.distances)
        for robot, (x, y) in positions.items():
            self.pose(robot, t, x, y)
        self.spin_until(lambda: len(self.distances) > before and len(self.minima) > before)
        return self.distances[-1]


@pytest.fixture
def harness_factory(tmp_path: FilePath):
    with closing_factory(lambda **kwargs: Harness(tmp_path, **kwargs)) as make:
        yield make


@pytest.mark.ros
def test_distances_min_distance_and_labels(harness_factory) -> None:
    h = harness_factory()
    h.pose('robot1', 1.0, 0.0, 0.0)
    h.pose('robot2', 1.0, 3.0, 4.0)
    h.drain()
    assert not h.distances                            # the round is not complete yet
    h.pose('robot3', 1.0, 6.0, 8.0)
    h.spin_until(lambda: len(h.distances) == 1 and len(h.minima) == 1)
    message = h.distances[0]
    assert message.layout.dim[0].label == 'robot1-robot2,robot1-robot3,robot2-robot3'
    assert message.layout.dim[0].size == 3
    assert list(message.data) == pytest.approx([5.0, 10.0, 5.0])
    assert h.minima[0] == pytest.approx(5.0)
    rng = np.random.default_rng(11)
    for k in range(5):
        positions = {r: tuple(rng.uniform(-5.0, 5.0, 2)) for r in WAYPOINTS}
        message = h.round(2.0 + k, positions)
        p = {r: np.array(v) for r, v in positions.items()}
        expected = [np.linalg.norm(p['robot1'] - p['robot2']),
                    np.linalg.norm(p['robot1'] - p['robot3']),
                    np.linalg.norm(p['robot2'] - p['robot3'])]
        assert list(message.data) == pytest.approx(expected, abs=1e-12)
        assert h.minima[-1] == pytest.approx(min(expected), abs=1e-12)
    h.drain()
    assert len(h.distances) == len(h.minima) == 6 == h.monitor.rounds


@pytest.mark.ros
def test_distances_pair_poses_of_the_same_instant(harness_factory) -> None:
    h = harness_factory()
    h.pose('robot2', 0.0, 0.0, 3.0)                  # robot1's pose of t = 0 is lost
    h.pose('robot3', 0.0, 10.0, 0.0)
    h.pose('robot1', 1.0, 0.2, 0.0)
    h.pose('robot2', 1.0, 0.2, 3.01)
    h.drain()
    assert not h.minima                              # robot3 is still at t = 0
    h.pose('robot3', 1.0, 10.0, 0.2)
    h.spin_until(lambda: len(h.minima) == 1)
    assert h.minima[0] == pytest.approx(3.01, abs=1e-12)
    assert list(h.distances[0].data) == pytest.approx(
        [3.01, math.hypot(9.8, 0.2), math.hypot(9.8, 2.81)], abs=1e-12)
    # Stale poses (of the last round, or older) are ignored: no round, no new position.
    h.pose('robot1', 0.0, 0.0, 2.5, wait=False)
    h.pose('robot1', 1.0, 0.0, 2.5, wait=False)
    h.pose('robot2', 0.5, 0.0, 0.5, wait=False)
    h.drain()
    assert len(h.minima) == len(h.distances) == 1 == h.monitor.rounds
    assert h.monitor._poses['robot1'][:2] == (0.2, 0.0)
    assert h.monitor._poses['robot2'][:2] == (0.2, 3.01)
    message = h.round(2.0, {'robot1': (0.4, 0.0), 'robot2': (0.4, 3.02),
                            'robot3': (10.0, 0.4)})
    assert list(message.data)[0] == pytest.approx(3.02, abs=1e-12)
    h.drain()
    assert len(h.minima) == len(h.distances) == 2 == h.monitor.rounds


@pytest.mark.ros
def test_one_warning_per_violation(harness_factory) -> None:
    h = harness_factory()
    gaps = [2.0, 0.8, 0.5, 0.7, 1.0, 0.3, 0.3]       # violations begin at 0.8 and at 0.3
    for k, gap in enumerate(gaps):
        h.round(float(k), {'robot1': (0.0, 0.0), 'robot2': (gap, 0.0), 'robot3': (9.0, 9.0)})
    h.spin_until(lambda: len(h.warnings()) >= 2)
    h.drain()
    warnings = h.warnings()
    assert len(warnings) == 2
    assert all('robot1-robot2' in w and 'violated' in w for w in warnings)
    assert '0.8000 m' in warnings[0] and '0.3000 m' in warnings[1]
    restored = [m.msg for m in h.logs if m.level == Log.INFO and 'restored' in m.msg]
    assert len(restored) == 1 and '1.0000 m' in restored[0]


def mixed_fleet_data() -> DelaysData:
    """WAYPOINTS as a mixed fleet: robot1 of the fixture's type, robot2 and robot3 'large'."""
    base = make_delays(WAYPOINTS, windows=WINDOWS)
    small = base.type_data('')
    large = dataclasses.replace(small, gamma=0.57)
    fleet = {item.name: getattr(base, item.name) for item in dataclasses.fields(DelaysData)
             if item.name not in (*PER_TYPE_FIELDS, 'robot_types', 'robot_type')}
    return DelaysData.mixed_fleet({'small': small, 'large': large},
                                  {'robot1': 'small', 'robot2': 'large', 'robot3': 'large'},
                                  **fleet)


@pytest.mark.pure
def test_violation_tracker_keeps_each_pair_to_its_own_distance() -> None:
    """A mixed fleet: gamma_i + gamma_j per pair; an unknown pair is refused."""
    tracker = ViolationTracker({'a-b': 1.0, 'a-c': 1.14})
    assert tracker.safety_distance == 1.0
    events = tracker.update(['a-b', 'a-c'], [1.05, 1.10], 0.0)
    assert [(e.pair, e.began) for e in events] == [('a-c', True)]
    assert tracker.tightest(['a-b', 'a-c'], [1.05, 1.10]) == (1.10, 1.14)
    assert tracker.tightest(['a-b', 'a-c'], [1.01, 2.0]) == (1.01, 1.0)
    with pytest.raises(InputError, match="no safety distance for pair 'b-c'"):
        tracker.update(['b-c'], [3.0])
    with pytest.raises(InputError, match='for pair a-c'):
        ViolationTracker({'a-b': 1.0, 'a-c': -1.0})


@pytest.mark.ros
def test_a_mixed_fleet_is_monitored_pair_by_pair(harness_factory) -> None:
    """Each pair against gamma_i + gamma_j, each footprint at its own gamma, in the health."""
    data = mixed_fleet_data()
    h = harness_factory(data=data)
    # robot1-robot2 at 1.02 m clears its distance (0.43 + 0.57 = 1.00); robot2-robot3 at
    # 1.10 m is closer than 2 x 0.57 = 1.14 m, although both exceed the small type's 0.86.
    h.round(1.0, {'robot1': (0.0, 0.0), 'robot2': (1.02, 0.0), 'robot3': (1.02, 1.10)})
    h.spin_until(lambda: h.warnings())
    h.drain()
    warnings = h.warnings()
    assert len(warnings) == 1 and 'robot2-robot3 at 1.1000 m < 1.1400 m' in warnings[0]
    health = dict(h.monitor._health()[0][2].values)
    assert health['safety_distance'] == '1.14' and float(health['margin']) == pytest.approx(-0.04)
    assert h.minima[-1] == pytest.approx(1.02)          # /min_distance: the plain minimum
    assert any('robot2-robot3' in w for w in warnings)
    h.set_clock(3.0)                                   # the marker timer runs on sim time
    h.spin_until(lambda: any(m.ns == 'footprint' for a in h.markers for m in a.markers))
    array = next(a for a in h.markers if any(m.ns == 'footprint' for m in a.markers))
    sizes = {m.id: m.scale.x for m in array.markers if m.ns == 'footprint'}
    assert sizes == {0: pytest.approx(2 * data.gamma_of('robot1')), 1: pytest.approx(1.14),
                     2: pytest.approx(1.14)}


@pytest.mark.ros
def test_markers_footprints_tube_and_paths(harness_factory) -> None:
    h = harness_factory()
    h.set_clock(10.0)
    trajectory = h.data.trajectories['robot1']
    plan = Path()
    plan.header.stamp = stamp(9.0)
    plan.header.frame_id = 'map'
    for point, t in zip(trajectory.waypoints, trajectory.times):
        pose = PoseStamped()
        pose.header.stamp = stamp(9.0 + float(t))
        pose.pose.position.x, pose.pose.position.y = float(point[0]), float(point[1])
        plan.poses.append(pose)
    h.plan_pub.publish(plan)
    h.spin_until(lambda: h.monitor._plans['robot1'] is not None)
    for k in range(4):
        h.round(10.0 + 0.1 * k, {'robot1': (0.1 * k, 0.05), 'robot2': (0.0, 3.0),
                                 'robot3': (10.0, 0.5)})
    h.set_clock(12.0)                                  # tau = 3 s: level 4 since tau = 2 s
    h.spin_until(lambda: any(m.markers and m.markers[-1].header.stamp.sec == 12
                             for m in h.markers))
    array = next(m for m in h.markers if m.markers[-1].header.stamp.sec == 12).markers
    assert array[0].action == Marker.DELETEALL
    by_ns: dict[str, list[Marker]] = {}
    for marker in array[1:]:
        assert marker.header.frame_id == 'map'
        by_ns.setdefault(marker.ns, []).append(marker)
    footprints = {m.id: m for m in by_ns['footprint']}
    assert sorted(footprints) == [0, 1, 2]
    assert footprints[0].scale.x == pytest.approx(2 * 0.4301)
    assert (footprints[2].pose.position.x, footprints[2].pose.position.y) == (10.0, 0.5)
    [tube] = by_ns['tube']                             # only robot1 has a plan
    assert tube.type == Marker.LINE_STRIP and tube.id == 0
    points = np.array([(p.x, p.y) for p in tube.points])
    centre = np.array([0.6, 0.0])                      # 3 s at 0.2 m/s along +x
    offsets = points - centre
    inverse = np.linalg.inv(4.0 * np.diag([0.2 ** 2, 0.3 ** 2]))
    quadratic = np.einsum('ij,jk,ik->i', offsets, inverse, offsets)
    assert quadratic == pytest.approx(np.ones(len(points)), abs=1e-9)
    [planned] = by_ns['planned']
    assert [(p.x, p.y) for p in planned.points] == [(0.0, 0.0), (4.0, 0.0)]
    [driven] = by_ns['driven']                         # robot1 moved; the others did not
    driven_points = np.array([(p.x, p.y) for p in driven.points])
    assert driven_points == pytest.approx(np.array([[0.1 * k, 0.05] for k in range(4)]))


@pytest.mark.ros
def test_parameters_checked_at_start_up_and_run_time(harness_factory,
                                                     tmp_path: FilePath) -> None:
    h = harness_factory()

    def accepted(name: str, value: Any) -> bool:
        return h.monitor.set_parameters([Parameter(name, value=value)])[0].successful

    assert not accepted('marker_period', 0.0)
    assert not accepted('path_spacing', -0.1)
    assert not accepted('path_max_points', 1)
    assert not accepted('gamma', 0.1)
    assert accepted('marker_period', 0.25)
    assert accepted('path_spacing', 0.2) and h.monitor._paths['robot1'].spacing == 0.2
    with pytest.raises(InputError, match='marker_period'):
        MonitorNode(context=h.context, cli_args=['--ros-args', '--params-file',
                                                 str(tmp_path / 'delays.yaml')],
                    parameter_overrides=[Parameter('marker_period', value=-1.0)])


@pytest.mark.multiprocess
def test_main_exits_with_status_2_on_bad_parameters(tmp_path: FilePath) -> None:
    params = tmp_path / 'delays.yaml'
    write_delays(params, make_delays(WAYPOINTS, windows=WINDOWS))
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=str(domain_id(__file__)))
    result = subprocess.run(
        [sys.executable, '-m', 'skidsync_ros.nodes.monitor', '--ros-args', '--params-file',
         str(params), '-p', 'path_max_points:=1'],
        env=env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    lines = [line for line in (result.stdout + result.stderr).splitlines() if line.strip()]
    assert len(lines) == 1 and 'path_max_points' in lines[0] and 'ERROR' in lines[0]
