"""
Route mode end to end through the real nodes: ``experiment --routes online``, short.

Four robots on a 3 x 2 warehouse (config/warehouse_scenario.yaml's robot type, its first
stations rule), two tasks each, run twice with one seed in separate processes (DDS domains
10-14 and 15-19, claimed by the tool's own lock). Checked from the run's
``routes_summary.json``: every task done; every grant's answer names the route the driver
sent (its digest recomputed here from the route's poses, and its pose count); the routes
leave the robot's bay forward and enter the goal's (each departs as it arrived); no pair came
closer than its safety distance at any instant; the same seed gives the same routes,
requests, starts and arrivals. The report's baselines (exact windows replayed, conflict-zone
reservation, hull, no coordination) schedule the same tasks in each robot's order, the
replay grants the first tasks the coordinator's starts, and the figure is written.
"""

from __future__ import annotations

import json
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest
import yaml

from skidsync_ros.core.online.routes import route_digest
from skidsync_ros.core.online.tasks import Warehouse
from skidsync_ros.tools.experiment import EXIT_BAD_INPUT, main

ROOT = Path(__file__).resolve().parents[1]
ROBOTS = 4
TASKS = 2
SEED = 5
#: Domains of the two runs (test/support/ros_harness.py, DOMAIN_RANGES).
RUN_DOMAINS = ('10-14', '15-19')
#: A hang guard of each run (wall seconds), not a timing threshold.
RUN_GUARD = 1500


def _small_scenario(path: Path) -> Path:
    """Write the warehouse scenario on a 3 x 2 grid with four robots."""
    data = yaml.safe_load((ROOT / 'config' / 'warehouse_scenario.yaml').read_text())
    house = Warehouse(columns=3, rows=2)
    stations = house.stations()
    data['name'] = 'warehouse_3x2_test'
    data['warehouse'] = {'columns': 3, 'rows': 2}        # 16 m aisles, 5 m spurs, 6 m bays
    data['robots'] = []
    for k in range(ROBOTS):
        station = stations[2 * k + k % 2]
        data['robots'].append({'name': f'robot{k + 1}',
                               'waypoints_m': [list(station.position),
                                               list(station.leave[0])]})
    target = path / 'warehouse_small.yaml'
    target.write_text(yaml.safe_dump(data, sort_keys=False))
    return target


def _run(scenario: Path, output: Path, domains: str) -> dict:
    command = [sys.executable, '-m', 'skidsync_ros.tools.experiment', '--routes', 'online',
               '--scenario', str(scenario), '--tasks', str(TASKS), '--seed', str(SEED),
               '--output', str(output), '--domain-ids', domains]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True,
                          timeout=RUN_GUARD)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    summaries = list(output.glob('*/routes_summary.json'))
    assert len(summaries) == 1, done.stderr[-2000:]
    assert (summaries[0].parent / 'routes_report.md').is_file()
    return json.loads(summaries[0].read_text())


@pytest.fixture(scope='module')
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, dict]:
    """Run the short version twice with one seed."""
    base = tmp_path_factory.mktemp('routes')
    scenario = _small_scenario(base)
    return (_run(scenario, base / 'first', RUN_DOMAINS[0]),
            _run(scenario, base / 'second', RUN_DOMAINS[1]))


def test_every_task_is_done(runs: tuple[dict, dict]) -> None:
    """
    Each robot drove TASKS tasks, each granted, departed and arrived in order.

    A robot past its quota keeps taking tasks until the last robot is done: only such an
    extra task, its robot's last, may be unfinished when the run ends.
    """
    summary = runs[0]
    assert summary['all_done'] and summary['quota_done'] == ROBOTS * TASKS
    assert summary['tasks_done'] == ROBOTS * TASKS + summary['extra_tasks_done']
    for robot in summary['robots']:
        tasks = [t for t in summary['tasks'] if t['robot'] == robot]
        assert [t['task'] for t in tasks] == list(range(1, len(tasks) + 1))
        assert len(tasks) >= TASKS
        finished = [t for t in tasks if t['arrival_time'] is not None]
        assert finished == tasks[:len(finished)] and len(finished) >= TASKS
        assert len(tasks) - len(finished) <= 1
        for before, after in zip(tasks, tasks[1:]):
            assert after['start_station'] == before['goal']
            assert after['first_request'] > before['arrival_time']
        for task in finished:
            assert (task['first_request'] <= task['request_time'] <= task['start_time']
                    <= task['departure_time'] < task['arrival_time'])


def test_every_answer_names_the_route_sent(runs: tuple[dict, dict]) -> None:
    """The digest and pose count of each grant are those of the task's own route."""
    summary = runs[0]
    house = Warehouse(**{k: v for k, v in summary['warehouse'].items()})
    stations = {s.name: s for s in house.stations()}
    tasks = {(t['robot'], t['task']): t for t in summary['tasks']}
    granted = [r for r in summary['request_log'] if r['outcome'] == 'granted']
    assert len(granted) == len([t for t in summary['tasks'] if t['start_time'] is not None])
    assert len(granted) >= ROBOTS * TASKS
    for request in granted:
        task = tasks[(request['robot'], request['task'])]
        poses = np.array(task['route'])
        assert request['answer_digest'] == route_digest(request['robot'], poses)
        assert request['answer_poses'] == len(poses) == task['route_poses']
        assert request['start_time'] == task['start_time']
    for (robot, index), task in tasks.items():
        start, goal = stations[task['start_station']], stations[task['goal']]
        poses = np.array(task['route'])
        assert tuple(poses[0]) == start.position and tuple(poses[-1]) == goal.position
        # It leaves its bay forward and enters the goal's: it departs as it arrived.
        assert tuple(poses[1]) == start.leave[0] and tuple(poses[-2]) == goal.enter[1]


def test_no_pair_comes_closer_than_its_safety_distance(runs: tuple[dict, dict]) -> None:
    """The closest approach of the true poses at every instant is the safety distance or more."""
    for summary in runs:
        assert summary['instants'] > 0
        assert summary['min_distance'] >= summary['min_distance_safety']
        assert summary['min_margin'] >= 0.0 and not summary['pairs_below_safety']
        assert summary['min_distance_safety'] == pytest.approx(2 * summary['gamma'])


def test_the_same_seed_gives_the_same_routes_and_starts(runs: tuple[dict, dict]) -> None:
    """Two runs of one seed: equal routes, requests, grants, departures and arrivals."""
    def decisions(summary: dict) -> tuple[list, list]:
        requests = [(r['robot'], r['task'], r['goal'], r['route_digest'], r['request_time'],
                     r['outcome'], r['start_time'], r['binding'])
                    for r in summary['request_log']]
        tasks = [(t['robot'], t['task'], t['start_station'], t['goal'], t['route'],
                  t['start_time'], t['departure_time'], t['arrival_time'])
                 for t in summary['tasks']]
        return requests, tasks

    first, second = runs
    assert decisions(first) == decisions(second)
    assert first['min_distance'] == second['min_distance']
    assert first['max_tube_level'] == second['max_tube_level']
    assert first['baselines'] == second['baselines']


def test_baselines_schedule_the_same_tasks_in_each_robots_order(
        runs: tuple[dict, dict]) -> None:
    """
    Every method grants every task of the run, each robot's tasks one after another.

    The run's tasks are those it finished and the quota's (an extra task under way when
    the last robot finished its quota is not part of the makespan).
    """
    summary = runs[0]
    base = summary['baselines']
    assert list(base) == ['exact', 'zones', 'hull', 'none']
    routes = {(t['robot'], t['task']) for t in summary['tasks']
              if t['task'] <= TASKS or t['arrival_time'] is not None}
    count = len(routes)
    assert count >= ROBOTS * TASKS
    for method, entry in base.items():
        assert entry['complete'] and entry['granted'] == count, (method, entry['note'])
        assert {(g['robot'], g['task']) for g in entry['grants']} == routes
        for robot in summary['robots']:
            grants = sorted((g for g in entry['grants'] if g['robot'] == robot),
                            key=lambda g: g['task'])
            assert [g['task'] for g in grants] == list(range(1, len(grants) + 1))
            assert len(grants) >= TASKS
            for before, after in zip(grants, grants[1:]):
                assert after['first_request'] >= before['finish'] + summary['dwell']
            for grant in grants:
                assert grant['first_request'] <= grant['start'] < grant['finish']
        assert entry['makespan'] > 0 and entry['throughput_per_hour'] > 0
        if method != 'none':
            assert not entry['pairs_below_safety'], method
    # The replay of the coordinator's rule gives the first tasks (asked at the run's own
    # first requests, against the same grants) the starts the coordinator granted.
    starts = {(t['robot'], t['task']): t['start_time'] for t in summary['tasks']}
    replay = {(g['robot'], g['task']): g['start'] for g in base['exact']['grants']}
    for robot in summary['robots']:
        assert replay[(robot, 1)] == pytest.approx(starts[(robot, 1)], abs=1e-6)
    assert summary['no_coordination']['min_distance'] == base['none']['min_distance']
    figure = list(Path(summary['scenario']['file']).parent.glob(summary['baseline_figure']))
    assert len(figure) == 1 and figure[0].stat().st_size > 0
    report = (Path(summary['scenario']['file']).parent / 'routes_report.md').read_text()
    assert f'| conflict-zone reservation | {count} of {count} |' in report


def _moved_station(path: Path) -> Path:
    """Write the warehouse scenario with robot3 parked 1 m off its station."""
    data = yaml.safe_load((ROOT / 'config' / 'warehouse_scenario.yaml').read_text())
    data['robots'][2]['waypoints_m'][0][0] += 1.0
    target = path / 'moved.yaml'
    target.write_text(yaml.safe_dump(data, sort_keys=False))
    return target


@pytest.mark.parametrize(('options', 'expected'), [
    (['--robots', '21'], "key '--robots': expected 1 to 20 robots (the scenario has 20), got 21"),
    (['--robots', '0'], "key '--robots': expected at least 1 robot, got 0"),
    (['--tasks', '0'], "key '--tasks': expected 1 to 1000 tasks, got 0"),
    (['--scenario', str(ROOT / 'config' / 'paper_scenario.yaml')],
     "paper_scenario.yaml, key 'warehouse': missing section"),
    (['--scenario', 'MOVED'], "robot 'robot3', waypoint 0: (41, 5) is no station"),
])
def test_bad_input_is_one_line_and_status_2(tmp_path: Path, capsys: pytest.CaptureFixture,
                                            options: list, expected: str) -> None:
    """Bad options and scenarios stop before any node starts, naming the key or robot."""
    options = [str(_moved_station(tmp_path)) if o == 'MOVED' else o for o in options]
    status = main(['--routes', 'online', '--quiet', '--output', str(tmp_path / 'out'),
                   *options])
    error = capsys.readouterr().err
    assert status == EXIT_BAD_INPUT
    assert error.count('\n') == 1 and expected in error, error
