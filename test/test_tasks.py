"""Tests of skidsync_ros/core/online/tasks.py: warehouse stations and random task routes."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.io.delays import load_delays
from skidsync_ros.core.io.scenario import load_scenario
from skidsync_ros.core.online.routes import certify_route, RobotTube, tube_from_delays
from skidsync_ros.core.online.tasks import draw_goal, Station, Warehouse

pytestmark = pytest.mark.pure

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope='module')
def paper_type() -> RobotTube:
    """Return the shipped robot type and tube (config/paper_*.yaml)."""
    scenario = load_scenario(ROOT / 'config' / 'paper_scenario.yaml')
    return RobotTube(scenario, tube_from_delays(load_delays(ROOT / 'config' /
                                                            'paper_delays.yaml'), scenario))


def _point_segment_distance(point: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Return the distance from ``point`` to segment ``ab``."""
    t = np.clip(np.dot(point - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
    return float(np.linalg.norm(point - (a + t * (b - a))))


def _turn_angles(poses: np.ndarray) -> list[float]:
    """Return the heading change at every inner pose, degrees."""
    headings = np.arctan2(np.diff(poses[:, 1]), np.diff(poses[:, 0]))
    return [float(np.degrees(abs((b - a + np.pi) % (2 * np.pi) - np.pi)))
            for a, b in zip(headings[:-1], headings[1:])]


def _path_length(poses: np.ndarray) -> float:
    """Return the length of a polyline, m."""
    return float(np.sum(np.hypot(*np.diff(poses, axis=0).T)))


def test_bays_stay_a_spur_away_from_every_aisle_and_apart() -> None:
    """Each parking pose is `spur` from its aisle, no nearer to any, and bays keep apart."""
    house = Warehouse(columns=5, rows=3)
    stations = house.stations()
    assert len(stations) == 2 * 4 * 3                    # two per x segment
    assert len({s.name for s in stations}) == len(stations)
    segments = [(np.array(house.crossing(a)), np.array(house.crossing(b)))
                for a, b in house.segments()]
    for station in stations:
        position = np.array(station.position)
        nearest = min(_point_segment_distance(position, a, b) for a, b in segments)
        assert nearest == pytest.approx(house.spur)
        # The lay-by is parallel to the aisle, its spurs perpendicular, both `spur` long.
        (exit_corner, exit_junction), (entry_junction, entry_corner) = (station.leave,
                                                                        station.enter)
        assert exit_corner[1] == entry_corner[1] == station.position[1]
        assert exit_corner[0] - entry_corner[0] == pytest.approx(house.bay)
        assert abs(exit_corner[1] - exit_junction[1]) == pytest.approx(house.spur)
        assert exit_corner[0] == exit_junction[0] and entry_corner[0] == entry_junction[0]
    # Parked robots: every two parking poses at least 2 x spur (across an aisle) apart.
    gaps = [np.hypot(*np.subtract(a.position, b.position))
            for a, b in itertools.combinations(stations, 2)]
    assert min(gaps) == pytest.approx(min(2 * house.spur, house.spacing - 2 * house.spur))


def test_routes_leave_forward_turn_at_right_angles_and_are_shortest() -> None:
    """Every station pair: departs along +x as it arrived, 90 deg turns, shortest."""
    house = Warehouse(columns=4, rows=3)
    stations = house.stations()
    rng = np.random.default_rng(7)
    for start, goal in itertools.permutations(stations, 2):
        poses = house.route(start, goal, rng)
        assert tuple(poses[0]) == start.position and tuple(poses[-1]) == goal.position
        # Leaves heading +x (as every robot arrives at its bay) and arrives heading +x.
        assert poses[1][0] > poses[0][0] and poses[1][1] == poses[0][1]
        assert poses[-1][0] > poses[-2][0] and poses[-1][1] == poses[-2][1]
        assert all(angle == pytest.approx(90.0) for angle in _turn_angles(poses))
        # Brute force over the pairs of segment ends (and the straight aisle when both
        # bays share a segment): the route is the shortest.
        via = [_distance(start.leave[1], house.crossing(a))
               + house.spacing * (abs(a[0] - b[0]) + abs(a[1] - b[1]))
               + _distance(house.crossing(b), goal.enter[0])
               for a in start.segment for b in goal.segment]
        if start.segment == goal.segment:
            via.append(_distance(start.leave[1], goal.enter[0]))
        ends = (_path_length(np.array([start.position, *start.leave]))
                + _path_length(np.array([*goal.enter, goal.position])))
        assert _path_length(poses) == pytest.approx(min(via) + ends)
    with pytest.raises(InputError, match='the goal is the start station s0'):
        house.route(stations[0], stations[0])


def _distance(a: tuple[float, float], b: tuple[float, float]) -> float:
    """Return the distance of two points, m."""
    return float(np.hypot(a[0] - b[0], a[1] - b[1]))


def test_the_coordinator_certifies_task_after_task(paper_type: RobotTube) -> None:
    """Chained tasks as the end-to-end run draws them: each route certified from the bay."""
    house = Warehouse(columns=5, rows=3)
    stations = house.stations()
    rng = np.random.default_rng(2026)
    here = stations[0]
    for _ in range(12):
        goal = draw_goal(stations, here, [], rng)
        poses = house.route(here, goal, rng)
        answer = certify_route('robot1', poses, paper_type, 0.0, [], 1.0)
        assert answer.start_time == 0.0 and answer.pose_count == len(poses)
        # The next task starts where and how this one ended: in the bay, heading +x.
        headings = np.arctan2(*np.diff(poses, axis=0)[[0, -1]][:, ::-1].T)
        assert headings[0] == pytest.approx(0.0) and headings[1] == pytest.approx(0.0)
        here = goal


@pytest.mark.parametrize(('spacing', 'spur', 'bay', 'level'),
                         [(14.0, 4.0, 6.0, '3.09')])
def test_tighter_bays_are_refused_by_the_level_cap(paper_type: RobotTube, spacing: float,
                                                   spur: float, bay: float,
                                                   level: str) -> None:
    """Why 16 m, 5 m and 6 m: with corners 4 m apart the tube level exceeds its cap."""
    house = Warehouse(columns=3, rows=2, spacing=spacing, spur=spur, bay=bay)
    stations = house.stations()
    poses = house.route(stations[0], stations[2])        # along the aisle, next segment
    assert _turn_angles(poses)
    expected = f'tube level reaches {level} along .* tube.corner_level_max = 3'
    with pytest.raises(InputError, match=expected):
        certify_route('robot1', poses, paper_type, 0.0, [], 1.0)


def test_goals_are_free_stations() -> None:
    """draw_goal never picks a taken station or the start."""
    house = Warehouse(columns=3, rows=2)
    stations = house.stations()
    start = stations[0]
    taken = [s.name for s in stations[2:5]]
    rng = np.random.default_rng(1)
    drawn = {draw_goal(stations, start, taken, rng).name for _ in range(300)}
    assert drawn == {s.name for s in stations if s.name not in taken and s is not start}
    with pytest.raises(InputError, match='no free station for a robot at s0'):
        draw_goal(stations, start, [s.name for s in stations], rng)


@pytest.mark.parametrize(('kwargs', 'message'), [
    ({'columns': 1, 'rows': 3}, 'expected at least 2 columns and 1 row'),
    ({'columns': 3, 'rows': 2, 'bay': 16.0}, 'less than the spacing'),
    ({'columns': 3, 'rows': 2, 'spur': 8.0}, 'less than half the spacing'),
    ({'columns': 3, 'rows': 2, 'spur': 0.5}, 'expected at least 1.0 m'),
])
def test_a_bad_warehouse_is_refused(kwargs: dict, message: str) -> None:
    """Grids whose bays do not fit are refused naming the key."""
    with pytest.raises(InputError, match=message):
        Warehouse(**kwargs)


def test_station_is_a_plain_value() -> None:
    """Stations compare by value (the driver keeps them in sets and dictionaries)."""
    a = Station('s0', (8.0, 5.0), ((11.0, 5.0), (11.0, 0.0)), ((5.0, 0.0), (5.0, 5.0)),
                ((0, 0), (1, 0)))
    assert a == Station('s0', (8.0, 5.0), ((11.0, 5.0), (11.0, 0.0)),
                        ((5.0, 0.0), (5.0, 5.0)), ((0, 0), (1, 0))) and hash(a)
