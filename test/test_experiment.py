"""
End-to-end test of the ``experiment`` tool (tools/experiment/) on a small scenario.

A short experiment (1 run, two robots whose 4 m paths cross, so one must wait for the
other) goes through the real nodes over DDS in their own processes, in lockstep sim time,
in domains 86-87. The test then checks every artefact, re-reads the bag with core/bagio
and recomputes the numbers of summary.json from it, checks the grants against the pure
scheduler, that the bag holds what was on the wire, and that a second run with the same
seed gives the same bag. Bad input exits with status 2 without a traceback.
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import time
from typing import Any

from matplotlib import image
import numpy as np
import pytest
from rosbags.rosbag2 import Reader
import yaml

from skidsync_ros.core.io.bagio import bag_topics, read_bag, topic_types, TYPESTORE
from skidsync_ros.core.io.delays import load_delays, write_delays
from skidsync_ros.core.online.grants import GrantBook
from skidsync_ros.core.offline.pipeline import run_offline
from skidsync_ros.core.io.scenario import load_scenario
from skidsync_ros.tools import experiment
from support.fixtures import small_scenario

DOMAINS = ('86', '87')
SEED = 3
SCENARIO: dict[str, Any] = small_scenario(
    'small_crossing',
    [{'name': 'r1', 'waypoints_m': [[0.0, 0.0], [4.0, 0.0]]},
     {'name': 'r2', 'waypoints_m': [[2.0, -2.0], [2.0, 2.0]]}],
    environment={
        'bounds_m': [[-1.0, -3.0], [5.0, 3.0]], 'slip_variation_period_s': 5.0,
        'default_mu': 1.0, 'default_variation': 0.05,
        'areas': [{'name': 'patch', 'polygon_m': [[1.0, -1.0], [3.0, -1.0], [3.0, 1.0],
                                                  [1.0, 1.0]],
                   'mu_left': 0.97, 'mu_right': 1.03, 'variation': 0.05}]})
REQUESTS = ['--request-mean', '2', '--request-sd', '2', '--request-max', '5']
FIGURES = ('fig3_distances.png', 'fig4_tracking_errors.png', 'fig5_velocities.png',
           'fig6_snapshot.png', 'schedule.png')


def environment() -> dict[str, str]:
    """Return the environment of child processes: loopback discovery only."""
    return dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')


def run_tool(*args: str, timeout: float = 600.0) -> subprocess.CompletedProcess:
    """Run ``python -m skidsync_ros.tools.experiment`` (the timeout only guards a hang)."""
    return subprocess.run([sys.executable, '-m', 'skidsync_ros.tools.experiment', *args],
                          env=environment(), capture_output=True, text=True, timeout=timeout)


def only_child(directory: Path) -> Path:
    """Return the single timestamped result directory below ``directory``."""
    children = [p for p in directory.iterdir() if p.is_dir()]
    assert len(children) == 1, children
    return children[0]


def orphans(marker: str) -> list[str]:
    """List live node processes whose command line mentions ``marker``."""
    found = []
    for proc in Path('/proc').iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmdline = (proc / 'cmdline').read_bytes().replace(b'\0', b' ').decode()
        except OSError:
            continue
        if marker in cmdline and 'skidsync_ros.nodes' in cmdline:
            found.append(cmdline)
    return found


@pytest.fixture(scope='module')
def setup(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Write the scenario and its delays file (run_offline), run a 1-run experiment."""
    root = tmp_path_factory.mktemp('experiment')
    scenario_path = root / 'small.yaml'
    scenario_path.write_text(yaml.safe_dump(SCENARIO), encoding='utf-8')
    scenario = load_scenario(scenario_path)
    data = run_offline(scenario).delays_data()
    delays_path = root / 'small_delays.yaml'       # where the tool looks for it
    write_delays(delays_path, data)
    result = run_tool('--scenario', str(scenario_path), '--runs', '1', '--seed', str(SEED),
                      '--output', str(root / 'out'), '--domain-ids', DOMAINS[0], *REQUESTS)
    return {'root': root, 'scenario': scenario_path, 'delays_path': delays_path,
            'data': data, 'result': result}


def test_short_experiment_passes_and_leaves_no_process(setup: dict[str, Any]) -> None:
    """Exit status 0 (every claim holds), progress on stderr, no node left running."""
    result = setup['result']
    assert result.returncode == 0, result.stderr[-3000:]
    assert 'every claim holds' in result.stdout
    assert 'reusing' in result.stderr and 'real-time factor' in result.stderr
    assert 'Traceback' not in result.stderr
    assert orphans(str(setup['root'])) == []


def test_every_artefact_exists(setup: dict[str, Any]) -> None:
    """report, summary, tables, figures (real PNGs), delays copy, bag and logs."""
    out = only_child(setup['root'] / 'out')
    for name in ('report.md', 'summary.json', 'table.md', 'table.csv', 'deltas.csv',
                 'delays.yaml'):
        assert (out / name).stat().st_size > 0, name
    for name in FIGURES:
        data = (out / name).read_bytes()
        assert data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) > 1024, name
        pixels = image.imread(out / name)
        assert pixels.ndim == 3 and min(pixels.shape[:2]) > 100, name
    bag = out / 'bags' / 'run_01'
    assert (bag / 'metadata.yaml').is_file() and (bag / 'run_01.mcap').stat().st_size > 0
    logs = sorted(p.name for p in (out / 'logs' / 'run_01').iterdir())
    assert logs == ['coordinator.log', 'monitor.log', 'simulation.log', 'tracker_r1.log',
                    'tracker_r2.log']
    assert load_delays(out / 'delays.yaml').scenario_digest == setup['data'].scenario_digest
    report_text = (out / 'report.md').read_text(encoding='utf-8')
    assert '**Overall: PASS**' in report_text
    for name in FIGURES + ('table.md', 'summary.json', 'bags/run_01'):
        assert f']({name})' in report_text, name
    assert not [p for p in out.rglob('*.tmp')]


def test_bag_holds_the_run_in_lockstep(setup: dict[str, Any]) -> None:
    """Standard types on every topic; one pose, odom and answer per robot and instant."""
    out = only_child(setup['root'] / 'out')
    topics = bag_topics(out / 'bags' / 'run_01')
    expected = topic_types(['r1', 'r2'])
    assert {t: v[0] for t, v in topics.items()} == expected
    rec = read_bag(out / 'bags' / 'run_01')
    ticks = rec.clock
    assert ticks[0] == 0 and np.all(np.diff(ticks) == 100_000_000)
    for robot in ('r1', 'r2'):
        for kind in ('pose', 'odom', 'cmd_vel'):
            assert np.array_equal(rec.series(kind, robot).t, ticks), (kind, robot)
        assert np.array_equal(rec.tube_level[robot].t, rec.tracking_error[robot].t)
        assert len(rec.plans[robot]) == 1
    assert np.array_equal(rec.distances.t, ticks) and np.array_equal(rec.min_distance.t, ticks)
    assert topics['/schedule'][1] >= 2


def test_bag_holds_what_was_on_the_wire(setup: dict[str, Any]) -> None:
    """Recorded, not rebuilt: covariances, markers, statuses, the log; latched QoS offered."""
    out = only_child(setup['root'] / 'out')
    bag = out / 'bags' / 'run_01'
    topics = bag_topics(bag)
    ticks = len(read_bag(bag).clock)
    for robot in ('r1', 'r2'):
        assert topics[f'/{robot}/tracker_status'][1] >= ticks
        assert topics[f'/{robot}/wheel_speeds'][1] >= 1
    assert topics['/markers'][1] >= 1 and topics['/rosout'][1] >= 1
    plans_logged = []
    covariances = []
    with Reader(bag) as reader:
        wanted = [c for c in reader.connections if c.topic in ('/rosout', '/r1/odom')]
        for connection, _, data in reader.messages(connections=wanted):
            message = TYPESTORE.deserialize_cdr(data, connection.msgtype)
            if connection.topic == '/rosout' and message.msg.startswith('plan received'):
                plans_logged.append(message.name)
            elif connection.topic == '/r1/odom':
                covariances.append(float(message.pose.covariance[0]))
    assert sorted(plans_logged) == ['r1.tracker', 'r2.tracker']
    assert covariances and min(covariances) > 0.0          # the simulation's, not zeros
    metadata = (bag / 'metadata.yaml').read_text(encoding='utf-8')
    entries = yaml.safe_load(metadata)['rosbag2_bagfile_information'][
        'topics_with_message_count']
    offered = {e['topic_metadata']['name']: e['topic_metadata']['offered_qos_profiles']
               for e in entries}
    for topic in ('/schedule', '/r1/plan'):
        profiles = offered[topic]
        profiles = yaml.safe_load(profiles) if isinstance(profiles, str) else profiles
        assert [p['durability'] for p in profiles] == ['transient_local'], topic
    # the simulation waited for every /clock and pose subscription (clock_subscribers,
    # pose_subscribers), and every tracker confirmed its plan by tracker_status
    log = (out / 'logs' / 'run_01' / 'simulation.log').read_text(encoding='utf-8')
    assert 'too few subscriptions' not in log
    summary = json.loads((out / 'summary.json').read_text(encoding='utf-8'))
    assert not [n for n in summary['runs'][0]['notes'] if 'did not confirm' in n]


def test_summary_agrees_with_the_bag(setup: dict[str, Any]) -> None:
    """Recompute the summary's numbers from the bag's messages, independently."""
    out = only_child(setup['root'] / 'out')
    summary = json.loads((out / 'summary.json').read_text(encoding='utf-8'))
    data = setup['data']
    assert summary['gamma'] == data.gamma and summary['seed'] == SEED
    assert summary['passed'] is True
    keys = {'distance', 'errors', 'inputs', 'tube', 'arrival'}
    assert {c['key'] for c in summary['claims']} == keys
    assert set(summary['software']) >= {'python', 'numpy', 'scipy', 'cvxpy', 'rclpy',
                                        'rosbags', 'skidsync_ros'}
    run = summary['runs'][0]
    rec = read_bag(out / run['bag'])
    p1, p2 = rec.pose['r1'].values[:, :2], rec.pose['r2'].values[:, :2]
    distances = np.linalg.norm(p1 - p2, axis=1)
    assert run['min_distance'] == pytest.approx(float(distances.min()), rel=0, abs=1e-12)
    assert run['min_distance_pair'] == 'r1-r2'
    closest = int(np.argmin(distances))
    assert run['min_distance_time'] == pytest.approx(rec.clock[closest] * 1e-9)
    assert run['monitor_min_distance'] == pytest.approx(float(rec.min_distance.values.min()),
                                                        abs=1e-12)
    assert np.allclose(rec.distances.values[:, 0], distances, atol=1e-12)
    errors = np.vstack([rec.tracking_error[r].values for r in ('r1', 'r2')])
    levels = np.concatenate([rec.tube_level[r].values[:, 0] for r in ('r1', 'r2')])
    commands = np.vstack([rec.cmd_vel[r].values for r in ('r1', 'r2')])
    assert run['max_abs_ex'] == pytest.approx(float(np.abs(errors[:, 0]).max()), abs=1e-12)
    assert run['max_abs_ey'] == pytest.approx(float(np.abs(errors[:, 1]).max()), abs=1e-12)
    assert run['max_abs_eth'] == pytest.approx(float(np.abs(errors[:, 2]).max()), abs=1e-12)
    assert run['max_tube_level'] == pytest.approx(float(levels.max()), abs=1e-12)
    assert run['max_v'] == pytest.approx(float(commands[:, 0].max()), abs=1e-12)
    assert run['min_v'] == pytest.approx(float(commands[:, 0].min()), abs=1e-12)
    assert run['max_abs_w'] == pytest.approx(float(np.abs(commands[:, 1]).max()), abs=1e-12)
    # the claims, from the bag's numbers and Table I
    assert distances.min() >= data.safety_distance
    assert np.all(np.abs(errors) <= np.asarray(data.error_box))
    assert levels.max() <= 1.0
    # grants from the coordinator's last /schedule; departures and arrivals of the trackers
    final = {status.name: status.values for status in rec.schedule[-1].statuses}
    starts = {r: float(final[r]['start_time']) for r in ('r1', 'r2')}
    assert all(final[r]['state'] == 'done' for r in ('r1', 'r2'))
    period = data.sampling_time
    for grant in run['grants']:
        robot, duration = grant['robot'], data.trajectories[grant['robot']].duration
        assert grant['start_time'] == pytest.approx(starts[robot], abs=1e-9)
        # departure: the first instant after the request instant, at or after the start
        assert starts[robot] - 1e-9 <= grant['departure_time'] <= starts[robot] + period + 1e-9
        assert grant['departure_time'] > grant['request_time']
        assert starts[robot] + duration - 1e-9 <= grant['arrival_time']
        assert grant['arrival_time'] <= grant['departure_time'] + duration + period + 1e-9
    last = max(g['arrival_time'] for g in run['grants'])
    first = min(g['request_time'] for g in run['grants'])
    assert run['makespan'] == pytest.approx(last - first, abs=1e-9)


def test_table_matches_the_scheduler(setup: dict[str, Any]) -> None:
    """Requests at the drawn times rounded up to an instant; grants as the pure scheduler."""
    out = only_child(setup['root'] / 'out')
    rows = list(csv.DictReader((out / 'table.csv').open(encoding='utf-8')))
    assert [r['robot'] for r in rows] == ['r1', 'r2']
    drawn = experiment.draw_request_times(['r1', 'r2'], 1, SEED, 2.0, 2.0, 5.0)
    book = GrantBook.from_delays(setup['data'], 'exact')
    for row in rows:
        robot = row['robot']
        assert float(row['drawn_request_time']) == drawn[robot]
        instant = experiment.quantise(drawn[robot], 100_000_000)
        assert float(row['request_time']) == pytest.approx(instant * 1e-9, abs=1e-9)
        grant = book.request(robot, instant * 1e-9).grant
        assert float(row['start_time']) == pytest.approx(grant.start_time, abs=1e-9)
        assert float(row['delay']) == pytest.approx(grant.delay, abs=1e-9)
    assert rows[0]['request_time'] == '0.0' and rows[1]['binding'] == 'r1'
    assert float(rows[1]['start_time']) > float(rows[1]['request_time'])
    table = (out / 'table.md').read_text(encoding='utf-8')
    assert '| Run # | r1 request [s] | r1 activation [s] | r1 delay [s] |' in table
    assert '**delta_lower** (eq. 36)' in table and '- r1 -> r2: (' in table


def test_same_seed_same_run(setup: dict[str, Any]) -> None:
    """A second experiment with the same seed records the same run, bit for bit."""
    root = setup['root']
    result = run_tool('--scenario', str(setup['scenario']), '--runs', '1', '--seed',
                      str(SEED), '--output', str(root / 'again'), '--domain-ids', DOMAINS[1],
                      *REQUESTS, '--quiet')
    assert result.returncode == 0, result.stderr[-3000:]
    first = read_bag(only_child(root / 'out') / 'bags' / 'run_01')
    second = read_bag(only_child(root / 'again') / 'bags' / 'run_01')
    assert np.array_equal(first.clock, second.clock)
    for kind in ('pose', 'odom', 'cmd_vel', 'tracking_error', 'tube_level'):
        for robot in ('r1', 'r2'):
            a, b = first.series(kind, robot), second.series(kind, robot)
            assert np.array_equal(a.t, b.t) and np.array_equal(a.values, b.values), kind
    # The grants are identical, also 'departure_time' and 'arrival_time': the instants at
    # which the driver saw the tracker's status change, since it holds each instant until
    # it has every tracker's status of that instant.
    assert first.info['grants'] == second.info['grants']


def test_interrupt_stops_every_node(setup: dict[str, Any]) -> None:
    """SIGTERM during a run: exit status 130 and every node process is gone."""
    root = setup['root']
    marker = str(root / 'interrupted')
    process = subprocess.Popen(
        [sys.executable, '-m', 'skidsync_ros.tools.experiment', '--scenario',
         str(setup['scenario']), '--runs', '1', '--seed', str(SEED), '--output', marker,
         '--domain-ids', DOMAINS[1], '--tail', '600', *REQUESTS],
        env=environment(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # the simulation is started last: once it runs, every node of the run does
        while not any('skidsync_ros.nodes.simulation' in c for c in orphans(marker)):
            assert process.poll() is None, process.communicate()[1]
            time.sleep(0.1)
        process.send_signal(signal.SIGTERM)
        _, err = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 130, err
    assert 'interrupted; the nodes were stopped' in err and 'Traceback' not in err
    assert orphans(marker) == []


def test_stale_delays_file_is_regenerated(setup: dict[str, Any], tmp_path: Path) -> None:
    """A delays file of another scenario digest is replaced by a fresh offline phase."""
    scenario_path = tmp_path / 'small_scenario.yaml'
    scenario_path.write_text('# edited: another digest\n' + yaml.safe_dump(SCENARIO),
                             encoding='utf-8')
    stale = tmp_path / 'small_delays.yaml'
    stale.write_bytes(setup['delays_path'].read_bytes())
    scenario = load_scenario(scenario_path)
    messages: list[str] = []
    out = tmp_path / 'out'
    out.mkdir()
    path, data, how = experiment.prepare_delays(scenario, scenario_path, None, out, 1,
                                                messages.append)
    assert how == 'generated by run_offline'
    assert any('stale' in m for m in messages)
    assert data.scenario_digest == scenario.digest != setup['data'].scenario_digest
    assert path == out / 'delays.yaml' and load_delays(path).scenario_digest == scenario.digest
    assert stale.read_bytes() == setup['delays_path'].read_bytes()     # left untouched
    for pair, intervals in setup['data'].windows.items():
        assert np.allclose(data.windows[pair], intervals, atol=1e-6)


@pytest.mark.parametrize('argv, message', [
    (['--runs', '0'], "key '--runs': expected 1 to 99 runs, got 0"),
    (['--domain-ids', '80-300'], "key '--domain-ids': expected ids in [0, 232]"),
    (['--request-sd', '0'], "key '--request-sd': expected a standard deviation > 0"),
    (['--scenario', 'no/such/scenario.yaml'], 'no/such/scenario.yaml'),
    (['--windows', 'union'], "argument --windows: invalid choice: 'union'"),
])
def test_bad_input_exits_2(argv: list[str], message: str, tmp_path: Path, capsys) -> None:
    """One line on stderr, exit status 2, no traceback, no output directory."""
    with pytest.raises(SystemExit) as exit_info:
        raise SystemExit(experiment.main([*argv, '--output', str(tmp_path / 'out')]))
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and message in err and 'Traceback' not in err
    assert not (tmp_path / 'out').exists() or not any((tmp_path / 'out').iterdir())


def test_domains_are_claimed_exclusively() -> None:
    """A domain held by another experiment is skipped; none free: RunError at once."""
    first, held = experiment.claim_domain([88, 89], 0, time.monotonic() + 60.0)
    try:
        assert first == 88
        second, other = experiment.claim_domain([88, 89], 0, time.monotonic() + 60.0)
        try:
            assert second == 89
            with pytest.raises(experiment.RunError, match='in use by another experiment'):
                experiment.claim_domain([88, 89], 1, time.monotonic() - 1.0)
        finally:
            other.close()
    finally:
        held.close()
    again, handle = experiment.claim_domain([88, 89], 0, time.monotonic())
    handle.close()
    assert again == 88


def test_request_times_are_seeded_and_truncated() -> None:
    """Robot 1 asks at 0; the others inside [0, max]; same seed and run, same times."""
    robots = [f'robot{i}' for i in range(1, 8)]
    draws = [experiment.draw_request_times(robots, run, 11, 30.0, 15.0, 60.0)
             for run in range(1, 30)]
    assert all(d['robot1'] == 0.0 for d in draws)
    values = np.array([d[r] for d in draws for r in robots[1:]])
    assert values.min() >= 0.0 and values.max() <= 60.0
    assert 0.0 < values.min() and values.max() < 60.0          # no point mass at the bounds
    assert draws[0] == experiment.draw_request_times(robots, 1, 11, 30.0, 15.0, 60.0)
    assert draws[0] != draws[1]
    assert experiment.quantise(1.25, 100_000_000) == 1_300_000_000
    assert experiment.quantise(1.3, 100_000_000) == 1_300_000_000
    assert experiment.quantise(0.0, 100_000_000) == 0
    assert experiment.parse_domain_ids('80-82') == [80, 81, 82]
    assert experiment.parse_domain_ids('5,7') == [5, 7]
    assert experiment.default_delays_path(Path('config/paper_scenario.yaml')) == Path(
        'config/paper_delays.yaml')
    assert experiment.default_delays_path(Path('a/b.yaml')) == Path('a/b_delays.yaml')
    assert math.isclose(experiment.simulation_seed(0, 1), experiment.simulation_seed(0, 1))
    assert experiment.simulation_seed(0, 1) != experiment.simulation_seed(0, 2)
