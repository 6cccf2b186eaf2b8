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


def test_stations_stay_a_spur_away_from_every_aisle_and_apart() -> None:
    """Each station is exactly `spur` from its own aisle and no nearer to any aisle."""
    house = Warehouse(columns=5, rows=3)
    stations = house.stations()
    assert len(stations) == 2 * len(house.segments()) == 2 * (3 * 4 + 5 * 2)
    assert len({s.name for s in stations}) == len(stations)
    for station in stations:
        position = np.array(station.position)
        nearest = min(_point_segment_distance(position, np.array(house.crossing(a)),
                                              np.array(house.crossing(b)))
                      for a, b in house.segments())
        assert nearest == pytest.approx(house.spur)
    gaps = [np.hypot(*(np.subtract(a.position, b.position)))
            for a, b in itertools.combinations(stations, 2)]
    assert min(gaps) == pytest.approx(np.hypot(2.0, 2.0))    # two spurs meeting a crossing


def test_routes_are_shortest_turn_at_right_angles_and_never_turn_back() -> None:
    """Every station pair: shortest length, 90 deg turns only, ends at both stations."""
    house = Warehouse(columns=4, rows=3)
    stations = house.stations()
    rng = np.random.default_rng(7)
    for start, goal in itertools.permutations(stations, 2):
        if start.junction == goal.junction:
            with pytest.raises(InputError, match='share the junction'):
                house.route(start, goal)
            continue
        poses = house.route(start, goal, rng)
        assert tuple(poses[0]) == start.position and tuple(poses[-1]) == goal.position
        assert all(angle == pytest.approx(90.0) for angle in _turn_angles(poses))
        length = float(np.sum(np.hypot(*np.diff(poses, axis=0).T)))
        # Brute force over the four pairs of segment ends: the route is the shortest.
        best = min(np.hypot(*np.subtract(start.junction, house.crossing(a)))
                   + house.spacing * (abs(a[0] - b[0]) + abs(a[1] - b[1]))
                   + np.hypot(*np.subtract(house.crossing(b), goal.junction))
                   for a in start.segment for b in goal.segment)
        assert length == pytest.approx(best + 2 * house.spur)


def test_the_coordinator_certifies_random_task_routes(paper_type: RobotTube) -> None:
    """Routes drawn as the end-to-end run draws them go through certify_route."""
    house = Warehouse(columns=5, rows=3)
    stations = house.stations()
    rng = np.random.default_rng(2026)
    for _ in range(12):
        start = stations[int(rng.integers(len(stations)))]
        goal = draw_goal(stations, start, [], rng)
        poses = house.route(start, goal, rng)
        answer = certify_route('robot1', poses, paper_type, 0.0, [], 1.0)
        assert answer.start_time == 0.0 and answer.pose_count == len(poses)


@pytest.mark.parametrize(('spacing', 'spur', 'level'),
                         [(10.0, 2.0, '4.09'), (8.0, 3.0, '3.09')])
def test_tighter_grids_are_refused_by_the_level_cap(paper_type: RobotTube, spacing: float,
                                                    spur: float, level: str) -> None:
    """Why 10 m and 3 m: a 2 m spur or an 8 m grid lifts the tube level above its cap."""
    house = Warehouse(columns=3, rows=2, spacing=spacing, spur=spur)
    stations = house.stations()
    poses = house.route(stations[0], stations[-1])
    assert _turn_angles(poses)                           # at least one corner
    expected = f'tube level reaches {level} along .* tube.corner_level_max = 3'
    with pytest.raises(InputError, match=expected):
        certify_route('robot1', poses, paper_type, 0.0, [], 1.0)


def test_goals_are_free_stations_off_the_start_segment() -> None:
    """draw_goal never picks a taken station or one sharing the start's junction."""
    house = Warehouse(columns=2, rows=2)
    stations = house.stations()
    start = stations[0]
    taken = [s.name for s in stations[2:6]]
    rng = np.random.default_rng(1)
    drawn = {draw_goal(stations, start, taken, rng).name for _ in range(200)}
    allowed = {s.name for s in stations if s.name not in taken and s.junction != start.junction}
    assert drawn == allowed
    with pytest.raises(InputError, match='no free station for a robot at s0'):
        draw_goal(stations, start, [s.name for s in stations], rng)


@pytest.mark.parametrize(('kwargs', 'message'), [
    ({'columns': 1, 'rows': 1}, 'expected at least two crossings'),
    ({'columns': 3, 'rows': 2, 'spacing': 3.0}, 'expected at least 4.0 m'),
    ({'columns': 3, 'rows': 2, 'spur': 5.0}, 'less than half the spacing'),
    ({'columns': 3, 'rows': 2, 'spur': 0.5}, 'expected at least 1.0 m'),
])
def test_a_bad_warehouse_is_refused(kwargs: dict, message: str) -> None:
    """Grids that cannot host a certified corner are refused naming the key."""
    with pytest.raises(InputError, match=message):
        Warehouse(**kwargs)


def test_station_is_a_plain_value() -> None:
    """Stations compare by value (the driver keeps them in sets and dictionaries)."""
    a = Station('s0', (0.0, 3.0), (0.0, 0.0), ((0, 0), (1, 0)))
    assert a == Station('s0', (0.0, 3.0), (0.0, 0.0), ((0, 0), (1, 0))) and hash(a)
