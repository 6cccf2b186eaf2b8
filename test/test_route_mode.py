"""
Route mode of the coordinator and release, through the real node on an rclpy executor.

The coordinator runs with ``mode:=route``: it knows the paper's robot type and its tube
(``config/paper_scenario.yaml``, ``config/paper_delays.yaml``) and nothing of the routes.
Robots publish their routes on ``/<robot>/route`` (latched nav_msgs/Path) and ask for
their start; every granted start is cross-checked against
:func:`skidsync_ros.core.online.routes.certify_route` called directly on the same routes,
grants and request times. Refusals (no route, another frame, a too-sharp corner) name the
robot and the waypoint; a route changed while a grant stands is not used for it. Release
(both modes): a waiting robot and an arrived one are released, a moving one is refused
with the reason. A restart on the same state file rebuilds the grants and plans without
certifying anything (``certify_route`` is replaced by one that fails).

Domain ids from ``DOMAIN_RANGES['test_route_mode']`` (test/support/ros_harness.py).
"""

from __future__ import annotations

from pathlib import Path as FilePath
from typing import Any, Optional, Sequence

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
import numpy as np
import pytest
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger

from support.fixtures import make_delays
from skidsync_ros.core.io.delays import DelaysData, load_delays, write_delays
from skidsync_ros.core.io.scenario import load_scenario
from skidsync_ros.core.online import grants as grants_module
from skidsync_ros.core.online.grants import parse_message
from skidsync_ros.core.online.plans import load_robot_types
from skidsync_ros.core.offline import pipeline
from skidsync_ros.core.offline.pipeline import run_offline, widen_windows
from skidsync_ros.core.offline.windows import pair_windows
from skidsync_ros.core.online.routes import (certify_route, CertifiedRoute, route_digest,
                                             route_reference, RobotTube, tube_from_delays)
from skidsync_ros.core.online.scheduler import NoFeasibleStartError
from skidsync_ros.nodes.coordinator import Coordinator, LATCHED
from skidsync_ros.nodes.rosconv import nanoseconds_from_stamp
from support.ros_harness import domain_id, RosHarness, stamp

pytestmark = pytest.mark.ros

ROOT = FilePath(__file__).resolve().parents[1]
PAPER_SCENARIO = ROOT / 'config' / 'paper_scenario.yaml'
PAPER_DELAYS = ROOT / 'config' / 'paper_delays.yaml'
ROBOTS = ('robot1', 'robot2', 'robot3')
#: Another route of robot 1 (a straight line), for a route changed between grants.
STRAIGHT = [[1.0, 2.0], [19.0, 2.0]]
#: A 90 deg turn 1 m before the route's end: too sharp for the fillet (docs/route-mode.md).
SHARP = [[0.0, 0.0], [5.0, 0.0], [5.0, 1.0]]


@pytest.fixture(scope='module')
def paper() -> tuple[DelaysData, RobotTube, dict[str, list[list[float]]]]:
    """Return the tube file, the paper's robot type with its tube, and the paper's routes."""
    data = load_delays(PAPER_DELAYS)
    scenario = load_scenario(PAPER_SCENARIO)
    routes = {plan.name: [[float(x), float(y)] for x, y in plan.waypoints]
              for plan in scenario.robots}
    return data, RobotTube(scenario, tube_from_delays(data, scenario)), routes


def route_message(poses: Sequence[Sequence[float]], frame: str = 'map',
                  pose_frames: Optional[Sequence[str]] = None) -> Path:
    """Build a nav_msgs/Path route (poses in ``frame`` unless ``pose_frames`` says)."""
    msg = Path()
    msg.header.frame_id = frame
    for index, (x, y) in enumerate(poses):
        pose = PoseStamped()
        pose.header.frame_id = frame if pose_frames is None else pose_frames[index]
        pose.pose.position.x, pose.pose.position.y = float(x), float(y)
        pose.pose.orientation.w = 1.0
        msg.poses.append(pose)
    return msg


def status(robot: str, state: str, plan_start: str, incarnation: str = 'T1',
           departed_at: str = '') -> DiagnosticStatus:
    """Build a tracker_status of ``robot``."""
    values = {'state': state, 'plan_start': plan_start, 'incarnation': incarnation,
              'departed_at': departed_at, 'tube_level': 'nan'}
    return DiagnosticStatus(name=robot, hardware_id=robot,
                            values=[KeyValue(key=k, value=v) for k, v in values.items()])


class Fleet(RosHarness):
    """A coordinator (route or offline mode) and a tester with routes, plans and clients."""

    def __init__(self, robots: Sequence[str], overrides: list[Parameter],
                 cli_args: Optional[list[str]] = None) -> None:
        super().__init__(domain_id(__file__))
        self.coordinator = self.add(Coordinator(
            context=self.context, cli_args=cli_args,
            parameter_overrides=[Parameter('use_sim_time', value=True), *overrides]),
            sim_time=True)
        self.add_tester()
        sub, pub = self.tester.create_subscription, self.tester.create_publisher
        self.plans: dict[str, list[Path]] = {robot: [] for robot in robots}
        self.plan_subs = [sub(Path, f'/{robot}/plan', self.plans[robot].append, LATCHED)
                          for robot in robots]
        self.schedules: list[DiagnosticArray] = []
        self.schedule_sub = sub(DiagnosticArray, '/schedule', self.schedules.append, LATCHED)
        self.route_pubs = {robot: pub(Path, f'/{robot}/route', LATCHED) for robot in robots}
        self.status_pubs = {robot: pub(DiagnosticStatus, f'/{robot}/tracker_status', 10)
                            for robot in robots}
        self.requests = {robot: self.tester.create_client(Trigger, f'/{robot}/request_start')
                         for robot in robots}
        self.releases = {robot: self.tester.create_client(Trigger, f'/{robot}/release')
                         for robot in robots}

    def publish_route(self, robot: str, msg: Path) -> None:
        """Publish a route and spin until the coordinator holds it."""
        self.route_pubs[robot].publish(msg)
        self.spin_until(lambda: self.coordinator.routes.get(robot) == msg)

    def call(self, client: Any) -> Trigger.Response:
        """Call a Trigger service and spin until it answers."""
        self.spin_until(client.service_is_ready)
        future = client.call_async(Trigger.Request())
        self.spin_until(future.done)
        return future.result()

    def request(self, robot: str) -> Trigger.Response:
        """Call ``/<robot>/request_start``."""
        return self.call(self.requests[robot])

    def release(self, robot: str) -> Trigger.Response:
        """Call ``/<robot>/release``."""
        return self.call(self.releases[robot])

    def latest_plan(self, robot: str, count: int) -> Path:
        """Spin until ``count`` plans of ``robot`` arrived; return the latest."""
        self.spin_until(lambda: len(self.plans[robot]) >= count)
        return self.plans[robot][-1]


def route_fleet(state_file: FilePath, robots: Sequence[str] = ROBOTS) -> Fleet:
    """Start a route-mode coordinator for ``robots`` with the paper's robot type."""
    return Fleet(robots, [Parameter('mode', value='route'),
                          Parameter('robots', value=list(robots)),
                          Parameter('tube_file', value=str(PAPER_DELAYS)),
                          Parameter('scenario_file', value=str(PAPER_SCENARIO)),
                          Parameter('state_file', value=str(state_file))])


def granted(response: Trigger.Response) -> dict[str, str]:
    """Return the fields of a successful answer (fails on a refusal, with the message)."""
    assert response.success, response.message
    return parse_message(response.message)


def assert_plan_is(plan: Path, certified: CertifiedRoute) -> None:
    """Check that the plan is the certified reference, stamped from the granted start."""
    start_ns = round(certified.start_time * 1e9)
    assert plan.header.frame_id == 'map'
    assert nanoseconds_from_stamp(plan.header.stamp) == start_ns
    trajectory = certified.trajectory
    assert len(plan.poses) == len(trajectory.waypoints)
    for pose, point, t in zip(plan.poses, trajectory.waypoints, trajectory.times):
        assert (pose.pose.position.x, pose.pose.position.y) == (float(point[0]),
                                                                float(point[1]))
        assert nanoseconds_from_stamp(pose.header.stamp) == \
            nanoseconds_from_stamp(stamp(certified.start_time + float(t)))


def test_crossing_routes_get_starts_that_keep_them_apart(
        tmp_path: FilePath, paper: tuple[DelaysData, RobotTube, dict]) -> None:
    """Robot 2, then robot 1 on a crossing route: robot 1 waits out their window."""
    data, robot_tube, routes = paper
    tolerance = data.departure_tolerance
    fleet = route_fleet(tmp_path / 'state.json')
    try:
        fleet.set_clock(10.0)
        fleet.publish_route('robot2', route_message(routes['robot2']))
        second = granted(fleet.request('robot2'))
        direct2 = certify_route('robot2', routes['robot2'], robot_tube, 10.0, [], tolerance)
        assert second['start_time'] == f'{direct2.start_time:.9f}' == '10.000000000'
        assert second['route_digest'] == route_digest('robot2', routes['robot2'])
        assert second['route_poses'] == '4' and second['new'] == 'true'
        assert second['sequence'] == '1'
        fleet.set_clock(30.0)
        fleet.publish_route('robot1', route_message(routes['robot1']))
        first = granted(fleet.request('robot1'))
        direct1 = certify_route('robot1', routes['robot1'], robot_tube, 30.0,
                                [direct2.grant()], tolerance)
        start1 = float(first['start_time'])
        assert first['start_time'] == f'{direct1.start_time:.9f}'
        assert start1 > 30.0 + 1.0                 # the request time lay inside the window
        assert first['binding'] == 'robot2' and first['edge'] == 'upper'
        # The offline phase's window of the pair (config/paper_delays.yaml) ends it.
        window_end = data.pair_windows('robot2', 'robot1')[-1][1]
        assert first['start_time'] == f'{10.0 + window_end:.9f}' == '48.621524712'
        assert first['route_digest'] == direct1.route_digest
        assert first['route_poses'] == '4'
        # The granted offset lies outside every window of the pair (open intervals), and
        # the request's own offset lay inside one: the wait is what keeps them apart.
        offset = direct1.start_time - direct2.start_time
        windows = direct1.windows['robot2']
        assert windows and all(not lo < offset < hi for lo, hi in windows)
        assert any(lo < 30.0 - 10.0 < hi for lo, hi in windows)
        # The plans are the certified references from the granted starts.
        assert_plan_is(fleet.latest_plan('robot2', 1), direct2)
        assert_plan_is(fleet.latest_plan('robot1', 1), direct1)
        # /schedule names both grants.
        expected = {'robot1': '2', 'robot2': '1', 'robot3': ''}
        fleet.spin_until(lambda: fleet.schedules and expected == {
            s.name: {kv.key: kv.value for kv in s.values}['sequence']
            for s in fleet.schedules[-1].status})
        # A third robot is certified against both counting grants.
        fleet.publish_route('robot3', route_message(routes['robot3']))
        third = granted(fleet.request('robot3'))
        direct3 = certify_route('robot3', routes['robot3'], robot_tube, 30.0,
                                [direct2.grant(), direct1.grant()], tolerance)
        assert third['start_time'] == f'{direct3.start_time:.9f}'
        assert set(direct3.windows) == {'robot1', 'robot2'}
        # Asking again returns the same grant, with the same route named.
        again = granted(fleet.request('robot1'))
        assert again['new'] == 'false' and again['start_time'] == first['start_time']
        assert again['route_digest'] == first['route_digest']
        assert 'not used' not in fleet.request('robot1').message
    finally:
        fleet.close()


def test_refusals_name_the_robot_and_the_waypoint(
        tmp_path: FilePath, paper: tuple[DelaysData, RobotTube, dict]) -> None:
    """No route, another frame (path or pose), a too-sharp corner: refused, nothing given."""
    _, _, routes = paper
    fleet = route_fleet(tmp_path / 'state.json')
    try:
        fleet.set_clock(5.0)
        response = fleet.request('robot1')
        assert not response.success
        assert response.message.startswith("error=no_route; robot 'robot1': no route received")
        assert '/robot1/route' in response.message
        fleet.publish_route('robot1', route_message(routes['robot1'], frame='odom'))
        response = fleet.request('robot1')
        assert response.message == ("error=bad_route; robot 'robot1': route in frame 'odom', "
                                    "expected 'map'")
        frames = ['map', '', 'robot1/odom', 'map']
        fleet.publish_route('robot1', route_message(routes['robot1'], pose_frames=frames))
        response = fleet.request('robot1')
        assert response.message == ("error=bad_route; robot 'robot1', waypoint 2: pose in "
                                    "frame 'robot1/odom', expected 'map'")
        fleet.publish_route('robot1', route_message(SHARP))
        response = fleet.request('robot1')
        assert not response.success and '\n' not in response.message
        assert response.message.startswith(
            "error=bad_route; key 'poses', robot 'robot1', waypoint 1: turn of 90.0 deg "
            'cannot be absorbed')
        assert 'admissible turn here: 54.5 deg' in response.message
        assert fleet.coordinator.book.grants() == {}
        # A good route afterwards is granted with sequence 1: the refusals used nothing.
        fleet.publish_route('robot1', route_message(routes['robot1']))
        assert granted(fleet.request('robot1'))['sequence'] == '1'
    finally:
        fleet.close()


def test_a_route_changes_only_between_grants_and_release(
        tmp_path: FilePath, paper: tuple[DelaysData, RobotTube, dict]) -> None:
    """A new route while the grant stands is not used (the answer says so); release rules."""
    data, robot_tube, routes = paper
    tolerance = data.departure_tolerance
    fleet = route_fleet(tmp_path / 'state.json')
    try:
        assert not fleet.release('robot1').success               # no grant yet
        assert fleet.release('robot1').message.startswith('error=no_grant; robot1 holds no')
        fleet.set_clock(10.0)
        fleet.publish_route('robot2', route_message(routes['robot2']))
        granted(fleet.request('robot2'))
        fleet.set_clock(30.0)
        fleet.publish_route('robot1', route_message(routes['robot1']))
        first = granted(fleet.request('robot1'))
        assert float(first['start_time']) > 31.0                 # robot 1 waits
        fleet.publish_route('robot1', route_message(STRAIGHT))
        again = fleet.request('robot1')
        fields = granted(again)
        assert fields['new'] == 'false' and fields['sequence'] == first['sequence']
        assert fields['route_digest'] == route_digest('robot1', routes['robot1'])
        assert (f'the route received since (digest {route_digest("robot1", STRAIGHT)}, 2 '
                f'poses) is not used for grant #{first["sequence"]}') in again.message
        # Robot 2 departed at 10 s and has not arrived: its release is refused.
        fleet.set_clock(31.0)
        refused = fleet.release('robot2')
        assert not refused.success
        assert refused.message.startswith('error=robot_moving; robot2 may be moving on grant '
                                          '#1 (start 10.000 s)')
        assert 'not released' in refused.message
        # Robot 1 still waits for its start: released, and its plan cancelled.
        plans = len(fleet.plans['robot1'])
        released = fleet.release('robot1')
        assert released.success, released.message
        assert parse_message(released.message) == {
            'released': 'true', 'sequence': first['sequence'],
            'start_time': first['start_time']}
        assert fleet.latest_plan('robot1', plans + 1).poses == []
        assert 'robot1' not in fleet.coordinator.book.grants()
        # Its next request certifies its new route against the grant that counts.
        renewed = granted(fleet.request('robot1'))
        direct = certify_route('robot1', STRAIGHT, robot_tube, 31.0,
                               [certify_route('robot2', routes['robot2'], robot_tube, 10.0,
                                              [], tolerance).grant()], tolerance)
        assert renewed['new'] == 'true' and renewed['sequence'] == '3'
        assert renewed['route_digest'] == direct.route_digest and renewed['route_poses'] == '2'
        assert renewed['start_time'] == f'{direct.start_time:.9f}'
        # Robot 2's tracker reports its arrival on its plan: now it is released.
        grant2 = fleet.coordinator.book.grant_of('robot2')
        plan_start = f'{round(grant2.start_time * 1e9) // 10 ** 9}.' \
                     f'{round(grant2.start_time * 1e9) % 10 ** 9:09d}'
        fleet.status_pubs['robot2'].publish(status('robot2', 'arrived', plan_start,
                                                   departed_at=plan_start))
        fleet.spin_until(lambda: fleet.coordinator.book.motion_of(grant2).arrived)
        assert fleet.release('robot2').success
        assert fleet.coordinator.book.grants().keys() == {'robot1'}
    finally:
        fleet.close()


def test_release_in_offline_mode(tmp_path: FilePath) -> None:
    """Offline mode: a waiting robot is released, a moving one refused, an arrived one too."""
    data = make_delays({'a': [[0.0, 0.0], [2.0, 0.0]], 'b': [[0.0, 1.0], [2.0, 1.0]]},
                       windows={('a', 'b'): [(-5.0, 7.0)]})
    data.departure_tolerance = 1.0
    delays = tmp_path / 'delays.yaml'
    write_delays(delays, data)
    fleet = Fleet(('a', 'b'), [], cli_args=['--ros-args', '--params-file', str(delays)])
    try:
        fleet.set_clock(1.0)
        assert granted(fleet.request('a'))['start_time'] == '1.000000000'
        assert granted(fleet.request('b'))['start_time'] == '8.000000000'   # 1 + 7
        refused = fleet.release('a')
        assert refused.message.startswith('error=robot_moving; a may be moving on grant #1')
        released = fleet.release('b')
        assert released.success and parse_message(released.message)['sequence'] == '2'
        assert fleet.latest_plan('b', 2).poses == []
        duration = data.trajectories['a'].duration
        fleet.set_clock(1.0 + 1.0 + duration + 0.5)   # past start + tolerance + duration
        assert fleet.release('a').success
        assert fleet.coordinator.book.grants() == {}
    finally:
        fleet.close()


def test_restart_rebuilds_grants_and_plans_without_certifying(
        tmp_path: FilePath, paper: tuple[DelaysData, RobotTube, dict],
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Restart on the same state file: same grants and plans, no route certified again."""
    data, robot_tube, routes = paper
    tolerance = data.departure_tolerance
    state = tmp_path / 'state.json'
    fleet = route_fleet(state)
    try:
        fleet.set_clock(10.0)
        fleet.publish_route('robot2', route_message(routes['robot2']))
        granted(fleet.request('robot2'))
        fleet.set_clock(30.0)
        fleet.publish_route('robot1', route_message(routes['robot1']))
        first = granted(fleet.request('robot1'))
        before = fleet.coordinator.book.grants()
        plans = {robot: fleet.latest_plan(robot, 1) for robot in ('robot1', 'robot2')}
    finally:
        fleet.close()

    def refuse(*args: Any, **kwargs: Any) -> None:
        raise AssertionError('a route was certified again')
    monkeypatch.setattr(grants_module, 'certify_route', refuse)
    fleet = route_fleet(state)
    try:
        assert fleet.coordinator.book.grants() == before
        assert before['robot1'].route.digest == first['route_digest']
        for robot in ('robot1', 'robot2'):
            assert fleet.latest_plan(robot, 1) == plans[robot]
        fleet.set_clock(31.0)
        again = granted(fleet.request('robot1'))        # no route sent since the restart
        assert again['new'] == 'false' and again['start_time'] == first['start_time']
        assert again['route_digest'] == first['route_digest']
        monkeypatch.undo()
        # The rebuilt pieces certify robot 3 as the originals do.
        fleet.publish_route('robot3', route_message(routes['robot3']))
        third = granted(fleet.request('robot3'))
        direct2 = certify_route('robot2', routes['robot2'], robot_tube, 10.0, [], tolerance)
        direct1 = certify_route('robot1', routes['robot1'], robot_tube, 30.0,
                                [direct2.grant()], tolerance)
        direct3 = certify_route('robot3', routes['robot3'], robot_tube, 31.0,
                                [direct2.grant(), direct1.grant()], tolerance)
        assert third['start_time'] == f'{direct3.start_time:.9f}'
        assert third['sequence'] == '3'
    finally:
        fleet.close()


def test_a_state_file_of_the_other_mode_is_refused(tmp_path: FilePath) -> None:
    """An offline state file is refused in route mode, naming the file and the grant."""
    data = make_delays({'robot1': [[0.0, 0.0], [2.0, 0.0]]})
    data.scenario_digest = load_delays(PAPER_DELAYS).scenario_digest
    state = tmp_path / 'state.json'
    grants_module.GrantBook.from_delays(data, 'exact', state).request('robot1', 1.0)
    with pytest.raises(grants_module.InputError,
                       match="expected a route grant \\(route mode\\)") as error:
        grants_module.GrantBook.for_routes(['robot1'], 1.0, 'exact', state,
                                           data.scenario_digest)
    assert str(state) in str(error.value) and "robot 'robot1'" in str(error.value)


def test_bad_route_mode_parameters_are_refused_in_one_line(tmp_path: FilePath) -> None:
    """Missing robots or files, a tube of another scenario, a delays key: InputError."""
    other = tmp_path / 'other_scenario.yaml'
    text = PAPER_SCENARIO.read_text(encoding='utf-8')
    assert 'name: paper_indoor' in text
    other.write_text(text.replace('name: paper_indoor', 'name: another_type'),
                     encoding='utf-8')
    base = {'mode': 'route', 'robots': ['robot1'], 'tube_file': str(PAPER_DELAYS),
            'scenario_file': str(PAPER_SCENARIO)}
    cases = [
        ({'robots': None}, "key 'robots': route mode needs the robots"),
        ({'robots': ['robot1', '1bad']}, "key 'robots', robot '1bad': robot names must be"),
        ({'robots': ['robot1', 'robot1']}, "key 'robots': expected distinct robot names"),
        ({'tube_file': ''}, "key 'tube_file': route mode needs tube_file:=PATH"),
        ({'scenario_file': str(other)}, "key 'scenario_digest': the tube file was made from"),
        ({'mode': 'routes'}, "key 'mode': expected 'offline' or 'route', got 'routes'"),
        ({'gamma': 0.5}, "unknown parameter 'gamma'"),
    ]
    harness = RosHarness(domain_id(__file__))
    try:
        for change, message in cases:
            values = {**base, **change}
            overrides = [Parameter(name, value=value) for name, value in values.items()
                         if value is not None]
            with pytest.raises(grants_module.InputError) as error:
                Coordinator(context=harness.context, parameter_overrides=overrides)
            assert message in str(error.value) and '\n' not in str(error.value)
    finally:
        harness.close()


# Routes of the random protocol test: the paper's three, a straight one and a detour.
PROTOCOL_ROUTES = {
    'paper1': [[1.0, 2.0], [8.0, 2.0], [12.0, 5.5], [19.0, 5.5]],
    'paper2': [[10.0, 11.0], [10.0, 6.5], [6.0, 3.5], [6.0, 0.4]],
    'paper3': [[1.0, 9.0], [7.0, 9.0], [11.0, 6.3], [19.0, 7.8]],
    'straight': [[1.0, 4.0], [19.0, 4.0]],
    'north': [[10.0, 0.5], [10.5, 12.0]],
}

#: Random steps per seed.
STEPS = 60


@pytest.mark.parametrize('seed', [1, 2, 3])
def test_random_requests_and_releases_keep_counting_grants_apart(
        seed: int, tmp_path: FilePath, paper: tuple[DelaysData, RobotTube, dict]) -> None:
    """
    Seeded random steps on the pure route-mode book, checked against windows recomputed.

    Steps: a robot picks a route, requests (naming its route's digest, so that a robot
    that has arrived gets its new route certified), releases, its tracker reports
    arrival, the clock advances, the coordinator restarts from its state file. After every
    step, for
    every two grants where the earlier one counted at the later one's request, the
    offset of their starts lies outside the pair's exact windows widened by the
    departure tolerance, computed here from the routes with ``pair_windows`` (not by the
    book or its certifier); and the grant of a robot that may be moving never changed.
    """
    data, robot_tube, _ = paper
    tolerance = data.departure_tolerance
    robots = ['r1', 'r2', 'r3']
    state = tmp_path / 'state.json'
    pieces_of: dict[tuple[str, str], tuple] = {}

    def pieces(robot: str, poses: Any) -> tuple:
        key = (robot, route_digest(robot, poses))
        if key not in pieces_of:
            pieces_of[key] = tuple(route_reference(robot, poses, robot_tube)[3])
        return pieces_of[key]

    def open_book() -> tuple[Any, Any]:
        book = grants_module.GrantBook.for_routes(robots, tolerance, 'exact', state,
                                                  'digest', clock_guard=True)
        return book, grants_module.RouteCertifier(robot_tube, tolerance)

    rng = np.random.default_rng(seed)
    book, certifier = open_book()
    chosen = {'r1': 'paper1', 'r2': 'paper2', 'r3': 'paper3'}
    history: list[Any] = []
    released: dict[int, float] = {}        # sequence -> release time
    arrived: dict[int, float] = {}         # sequence -> time of the arrival report
    now, granted_count, refusals = 0.0, 0, 0
    for _ in range(STEPS):
        robot = robots[int(rng.integers(len(robots)))]
        before = {r: g for r, g in book.grants().items() if book.possibly_moving(g, now)}
        action = rng.choice(['route', 'request', 'request', 'release', 'arrive', 'clock',
                             'restart'])
        if action == 'route':
            chosen[robot] = str(rng.choice(sorted(PROTOCOL_ROUTES)))
        elif action == 'request':
            try:
                poses = PROTOCOL_ROUTES[chosen[robot]]
                outcome = book.request(robot, now, certify=certifier.certify(robot, poses),
                                       route_digest=route_digest(robot, poses))
            except (grants_module.RefusedRequest, NoFeasibleStartError):
                refusals += 1
            else:
                if outcome.new:
                    granted_count += 1
                    history.append(outcome.grant)
        elif action == 'release':
            try:
                released[book.release(robot, now).sequence] = now
            except grants_module.RefusedRequest:
                refusals += 1
        elif action == 'arrive':
            grant = book.grant_of(robot)
            if grant is not None and now >= grant.start_time:
                ns = round(grant.start_time * 1e9)
                book.report(robot, grants_module.TrackerReport('T', 'arrived', ns, True), now)
                arrived.setdefault(grant.sequence, now)
        elif action == 'clock':
            now += float(rng.uniform(0.0, 60.0))
        else:
            book, certifier = open_book()
        after = book.grants()
        for r, grant in before.items():
            assert after.get(r) == grant, f'{r} may be moving and its grant changed'
        for index, later in enumerate(history):
            for earlier in history[:index]:
                if earlier.robot == later.robot or not _counted(
                        book, earlier, later, history, released, arrived):
                    continue
                exact = pair_windows(pieces(earlier.robot, earlier.route.poses),
                                     pieces(later.robot, later.route.poses),
                                     2 * robot_tube.gamma, method='exact')
                offset = later.start_time - earlier.start_time
                for lo, hi in widen_windows({('a', 'b'): exact}, tolerance)[('a', 'b')]:
                    assert not lo < offset < hi, (earlier, later)
    assert granted_count >= 3 and refusals >= 1


def _counted(book: Any, earlier: Any, later: Any, history: list[Any],
             released: dict[int, float], arrived: dict[int, float]) -> bool:
    """
    Whether ``earlier`` counted at ``later``'s request, by the rule as documented.

    A route grant counts until it is released or replaced (its robot got a newer grant):
    after arrival its robot stays parked at the goal, so it counts then too.
    """
    t = later.request_time
    replaced = any(g.robot == earlier.robot and earlier.sequence < g.sequence < later.sequence
                   for g in history)
    gone = earlier.sequence in released and released[earlier.sequence] <= t
    return not (replaced or gone)


def test_a_parked_robot_keeps_its_goal(paper: tuple[DelaysData, RobotTube, dict]) -> None:
    """
    A route grant counts after its robot has arrived: nobody is routed through its goal.

    Robot a drives east and parks at (10, 2); it reports its arrival. A route of robot b
    through (10, 2) then gets no start at all (every later offset is forbidden by a's goal
    dwell), whereas the same route with a's grant released is granted: the refusal comes
    from the parked robot. A request of a with the route it was granted returns its
    standing grant; with a new route (from where it is parked) it is certified anew and
    replaces the grant.
    """
    data, robot_tube, _ = paper
    tolerance = data.departure_tolerance
    book = grants_module.GrantBook.for_routes(['a', 'b'], tolerance, 'exact', None, 'digest')
    certifier = grants_module.RouteCertifier(robot_tube, tolerance)
    east = [[2.0, 2.0], [10.0, 2.0]]
    onward = [[10.0, 2.0], [10.0, 9.0]]
    through = [[10.0, 0.5], [10.0, 11.0]]
    first = book.request('a', 0.0, certify=certifier.certify('a', east),
                         route_digest=route_digest('a', east)).grant
    arrival = first.start_time + first.route.duration + 5.0
    book.report('a', grants_module.TrackerReport('T', 'arrived', round(first.start_time * 1e9),
                                                 True), arrival)
    assert not book.possibly_moving(first, arrival + 1.0)
    assert book.counts(first, arrival + 1e6)
    with pytest.raises(NoFeasibleStartError):
        book.request('b', arrival + 1.0, certify=certifier.certify('b', through),
                     route_digest=route_digest('b', through))
    same = book.request('a', arrival + 2.0, certify=certifier.certify('a', east),
                        route_digest=route_digest('a', east))
    assert not same.new and same.grant == first
    replaced = book.request('a', arrival + 3.0, certify=certifier.certify('a', onward),
                            route_digest=route_digest('a', onward))
    assert replaced.new and replaced.grant.sequence == first.sequence + 1
    assert replaced.grant.route.digest == route_digest('a', onward)
    free = grants_module.GrantBook.for_routes(['a', 'b'], tolerance, 'exact', None, 'digest')
    assert free.request('b', arrival + 1.0, certify=certifier.certify('b', through),
                        route_digest=route_digest('b', through)).new


MIXED_EXAMPLE = ROOT / 'config' / 'examples' / 'mixed_scenario.yaml'
#: Two routes that cross in the middle of the mixed example's floor (test_routes.py).
CROSSING = {'robot1': [[1.0, 5.0], [6.0, 5.0], [11.0, 6.0]],
            'robot2': [[6.0, 1.0], [6.5, 8.0], [9.0, 10.0]]}


def test_a_mixed_fleet_certifies_each_route_with_its_robot_type(
        tmp_path: FilePath, monkeypatch: pytest.MonkeyPatch,
        paper: tuple[DelaysData, RobotTube, dict]) -> None:
    """Route mode on a mixed tube file: robot2 (large) waits out gamma_1 + gamma_2."""
    _, paper_type, _ = paper
    # The mixed example's offline phase with the shipped paper tube for both types (the
    # large type has the same tracks; no LMIs solved here).
    monkeypatch.setattr(pipeline, 'synthesize_tube', lambda view, **kwargs: paper_type.tube)
    scenario = load_scenario(MIXED_EXAMPLE)
    tube_file = tmp_path / 'mixed_delays.yaml'
    write_delays(tube_file, run_offline(scenario, nonlinear_check='off').delays_data())
    _, types = load_robot_types(str(tube_file), str(MIXED_EXAMPLE), ['robot1', 'robot2'])
    assert types['robot2'].gamma > types['robot1'].gamma
    robots = ('robot1', 'robot2')
    fleet = Fleet(robots, [Parameter('mode', value='route'),
                           Parameter('robots', value=list(robots)),
                           Parameter('tube_file', value=str(tube_file)),
                           Parameter('scenario_file', value=str(MIXED_EXAMPLE)),
                           Parameter('state_file', value=str(tmp_path / 'state.json'))])
    try:
        tolerance = fleet.coordinator.data.departure_tolerance
        fleet.set_clock(10.0)
        fleet.publish_route('robot2', route_message(CROSSING['robot2']))
        granted(fleet.request('robot2'))
        direct2 = certify_route('robot2', CROSSING['robot2'], types['robot2'], 10.0, [],
                                tolerance)
        fleet.set_clock(12.0)
        fleet.publish_route('robot1', route_message(CROSSING['robot1']))
        first = granted(fleet.request('robot1'))
        direct1 = certify_route('robot1', CROSSING['robot1'], types['robot1'], 12.0,
                                [direct2.grant()], tolerance)
        assert first['start_time'] == f'{direct1.start_time:.9f}'
        # With the paper type for both (2 gamma = 0.86 m instead of 1.00 m) the window
        # is shorter and robot1 would have been granted earlier.
        single = certify_route('robot1', CROSSING['robot1'], types['robot1'], 12.0,
                               [certify_route('robot2', CROSSING['robot2'], types['robot1'],
                                              10.0, [], tolerance).grant()], tolerance)
        assert direct1.start_time > single.start_time
    finally:
        fleet.close()
