"""
Pure tests of core/report/ and core/io/bagio.py on synthetic recordings (no rclpy).

The recordings are built by hand: two robots crossing at right angles (robot1 east along
y = 0, robot2 north along x = 10), sampled every 0.1 s, with tracking errors, tube levels
and commands of known extremes. Each claim of Sect. IV is checked to pass on the benign
recording and to fail when exactly its own quantity is pushed past its bound.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
from pathlib import Path
import subprocess
import sys

from matplotlib import image
import numpy as np
import pytest

from skidsync_ros.core import report
from skidsync_ros.core.io.bagio import (plain_json, PlanSample, read_bag, Recording,
                                        ScheduleSample, Series, StatusRecord, topic_types,
                                        write_bag)
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.online import baselines
from skidsync_ros.core.report.comparison import (compare_run, comparison_json,
                                                 NoCoordinationRun, RunComparison,
                                                 stop_margin_of)

from support.fixtures import make_delays

pytestmark = pytest.mark.pure

TS_NS = 100_000_000
STEPS = 400                     # 40 s of sim time
WINDOW = (-9.5, 9.5)            # forbidden start_robot2 - start_robot1


@pytest.fixture
def delays():
    """Build two crossing robots with one forbidden window (fixture tube, Table I)."""
    return make_delays({'robot1': [[0.0, 0.0], [6.0, 0.0]],
                        'robot2': [[3.0, -3.0], [3.0, 3.0]]},
                       windows={('robot1', 'robot2'): [WINDOW]})


def grants_for(start2: float = 9.5) -> list[report.GrantRecord]:
    """robot1 departs at 0, robot2 asks at 1.3 s and waits for the window's right end."""
    return [report.GrantRecord('robot1', 0.0, 0.0, 0.0, 0.0, sequence=1, arrival_time=30.0),
            report.GrantRecord('robot2', 1.25, 1.3, start2, start2 - 1.3, binding='robot1',
                               edge='upper', sequence=2, arrival_time=start2 + 30.1,
                               departure_time=start2 + 0.05)]


def make_recording(start2: float = 9.5) -> Recording:
    """Build a synthetic run: straight lines at 0.2 m/s, known extremes of each quantity."""
    t = np.arange(STEPS, dtype=np.int64) * TS_NS
    seconds = t * 1e-9
    rec = Recording(robots=['robot1', 'robot2'], clock=t.copy())
    tau1 = np.clip(seconds, 0.0, 30.0)
    tau2 = np.clip(seconds - start2, 0.0, 30.0)
    p1 = np.column_stack([0.2 * tau1, np.zeros(STEPS), np.zeros(STEPS)])
    p2 = np.column_stack([np.full(STEPS, 3.0), -3.0 + 0.2 * tau2, np.full(STEPS, math.pi / 2)])
    rng = np.random.default_rng(7)
    for robot, pose in (('robot1', p1), ('robot2', p2)):
        rec.pose[robot] = Series(t.copy(), pose)
        odom = np.column_stack([pose, np.full(STEPS, 0.2), np.zeros(STEPS)])
        rec.odom[robot] = Series(t.copy(), odom)
        error = rng.uniform(-0.01, 0.01, (STEPS, 3))
        rec.tracking_error[robot] = Series(t.copy(), error)
        rec.tube_level[robot] = Series(t.copy(), rng.uniform(0.1, 0.5, (STEPS, 1)))
        cmd = np.column_stack([np.full(STEPS, 0.2), rng.uniform(-0.1, 0.1, STEPS)])
        rec.cmd_vel[robot] = Series(t.copy(), cmd)
    # known extremes, one per quantity, at chosen instants
    rec.tracking_error['robot1'].values[50] = [0.30, -0.01, 0.0]
    rec.tracking_error['robot2'].values[60] = [0.0, 0.40, -0.9]
    rec.tube_level['robot2'].values[70, 0] = 0.95
    rec.cmd_vel['robot1'].values[80] = [0.39, -0.5]
    distances = np.linalg.norm(p1[:, :2] - p2[:, :2], axis=1).reshape(-1, 1)
    rec.pair_labels = ['robot1-robot2']
    rec.distances = Series(t.copy(), distances)
    rec.min_distance = Series(t.copy(), distances.copy())
    rec.plans['robot1'] = [PlanSample(0, np.array([[0.0, 0.0, 0.0], [6.0, 0.0, 0.0]]),
                                      np.array([0, 30 * 10 ** 9], dtype=np.int64))]
    rec.schedule = [ScheduleSample(13 * TS_NS, [
        StatusRecord('robot1', 'running', 'robot1', 0, {'state': 'running',
                                                        'start_time': '0.000000000'}),
        StatusRecord('robot2', 'waiting', 'robot2', 0, {'state': 'waiting',
                                                        'start_time': f'{start2:.9f}'})])]
    rec.info = {'run': 1, 'note': 'synthetic', 'bad': math.inf}
    return rec


def expected_min_distance(start2: float = 9.5) -> float:
    """Compute the closest approach of the synthetic run at its sampled instants."""
    seconds = np.arange(STEPS) * 0.1
    x1 = 0.2 * np.clip(seconds, 0.0, 30.0)
    y2 = -3.0 + 0.2 * np.clip(seconds - start2, 0.0, 30.0)
    return float(np.min(np.hypot(x1 - 3.0, y2)))


# ------------------------------------------------------------------------ layout

REPO = Path(__file__).resolve().parents[1]


def loaded_after(statements: str) -> set[str]:
    """Run ``statements`` in a fresh interpreter; return the top-level modules it loaded."""
    script = (f'{statements}\nimport json, sys\n'
              'print(json.dumps(sorted({name.split(".")[0] for name in sys.modules})))')
    result = subprocess.run([sys.executable, '-c', script], cwd=REPO, capture_output=True,
                            text=True, timeout=120, check=True)
    return set(json.loads(result.stdout))


def test_metrics_and_tables_load_without_matplotlib() -> None:
    """Metrics, tables and the package's names of them do not import matplotlib."""
    light = loaded_after('import skidsync_ros.core.report.metrics\n'
                         'import skidsync_ros.core.report.tables\n'
                         'from skidsync_ros.core import report\n'
                         'report.compute_metrics, report.report_markdown, report.plain')
    assert 'numpy' in light and 'matplotlib' not in light
    # The check can fail: the first figure name loads matplotlib.
    drawn = loaded_after('from skidsync_ros.core import report\nreport.plot_distances')
    assert 'matplotlib' in drawn


def test_package_names_are_the_modules_public_names() -> None:
    """Each module's __all__ is offered by the package, as the module's own object."""
    from skidsync_ros.core.report import figures, metrics, tables
    modules = {'metrics': metrics, 'tables': tables, 'figures': figures}
    for home, names in report.HOMES.items():
        assert set(names) == set(modules[home].__all__), home
        assert all(getattr(report, name) is getattr(modules[home], name) for name in names)
    assert report.plain is plain_json
    assert {'compute_metrics', 'plot_schedule', 'plain'} <= set(dir(report))
    with pytest.raises(AttributeError, match='plot_everything'):
        report.plot_everything


# ------------------------------------------------------------------------ metrics


def test_metrics_of_a_synthetic_run(delays) -> None:
    """Each summary number is the extreme placed in the recording."""
    rec = make_recording()
    metrics = report.compute_metrics(1, rec, delays, grants_for())
    assert metrics.min_distance == pytest.approx(expected_min_distance(), abs=1e-12)
    assert metrics.min_distance_pair == 'robot1-robot2'
    assert metrics.monitor_min_distance == pytest.approx(metrics.min_distance, abs=1e-12)
    assert metrics.monitor_max_discrepancy == 0.0
    assert metrics.max_abs_ex == pytest.approx(0.30)
    assert metrics.max_abs_ey == pytest.approx(0.40)
    assert metrics.max_abs_eth == pytest.approx(0.9)
    assert metrics.max_tube_level == pytest.approx(0.95)
    assert metrics.max_tube_level_robot == 'robot2'
    assert metrics.max_v == pytest.approx(0.39)
    assert metrics.min_v == pytest.approx(0.2)
    assert metrics.max_abs_w == pytest.approx(0.5)
    assert metrics.makespan == pytest.approx(9.5 + 30.1)       # last arrival - first request
    assert metrics.all_arrived
    assert metrics.samples == STEPS
    assert metrics.per_robot['robot1']['max_abs_ex'] == pytest.approx(0.30)


def test_pose_distances_use_only_common_stamps(delays) -> None:
    """A robot without a pose at some instant: that instant is not compared."""
    rec = make_recording()
    keep = np.ones(STEPS, dtype=bool)
    keep[[3, 10, 11]] = False
    rec.pose['robot2'] = Series(rec.pose['robot2'].t[keep], rec.pose['robot2'].values[keep])
    times, labels, distances = report.pose_distances(rec)
    assert labels == ['robot1-robot2']
    assert times.tolist() == rec.clock[keep].tolist()
    p1 = rec.pose['robot1'].values[keep, :2]
    p2 = rec.pose['robot2'].values[:, :2]
    assert np.array_equal(distances[:, 0], np.linalg.norm(p1 - p2, axis=1))


def test_monitor_discrepancy_is_measured(delays) -> None:
    """The monitor's distances are compared with the pose distances at equal stamps."""
    rec = make_recording()
    rec.distances.values[5, 0] += 0.25
    assert report.monitor_discrepancy(rec) == pytest.approx(0.25)


# ------------------------------------------------------------------------ claims


def test_all_claims_pass_on_the_benign_run(delays) -> None:
    """Every claim holds; the verdict is PASS."""
    metrics = [report.compute_metrics(1, make_recording(), delays, grants_for())]
    claims = report.evaluate_claims(metrics, delays)
    assert [c.key for c in claims] == list(report.CLAIM_KEYS)
    assert all(c.passed for c in claims)
    assert report.all_passed(claims)
    assert all(c.failing_runs == [] for c in claims)


def _perturbed(delays, change) -> dict[str, bool]:
    rec = make_recording()
    grants = grants_for()
    change(rec, grants)
    return report.run_claims(report.compute_metrics(1, rec, delays, grants), delays)


@pytest.mark.parametrize('failing, change', [
    ('distance', lambda rec, g: rec.pose['robot2'].values.__setitem__(
        (100, slice(0, 2)), rec.pose['robot1'].values[100, :2] + [0.0, 0.86])),
    ('distance', lambda rec, g: rec.min_distance.values.__setitem__((7, 0), 0.5)),
    ('errors', lambda rec, g: rec.tracking_error['robot1'].values.__setitem__((9, 0), 0.351)),
    ('errors', lambda rec, g: rec.tracking_error['robot2'].values.__setitem__((9, 1), -0.46)),
    ('errors', lambda rec, g: rec.tracking_error['robot2'].values.__setitem__(
        (9, 2), math.radians(60.01))),
    ('inputs', lambda rec, g: rec.cmd_vel['robot2'].values.__setitem__((9, 0), 0.4001)),
    ('inputs', lambda rec, g: rec.cmd_vel['robot2'].values.__setitem__((9, 0), -0.01)),
    ('inputs', lambda rec, g: rec.cmd_vel['robot1'].values.__setitem__(
        (9, 1), -math.radians(35.1))),
    ('tube', lambda rec, g: rec.tube_level['robot1'].values.__setitem__((9, 0), 1.000001)),
    ('arrival', lambda rec, g: setattr(g[1], 'arrival_time', None)),
    ('arrival', lambda rec, g: g.pop()),
    ('errors', lambda rec, g: rec.tracking_error.__setitem__('robot1', Series.empty(3))),
    ('tube', lambda rec, g: rec.tube_level.__setitem__('robot2', Series.empty(1))),
])
def test_each_claim_fails_alone(delays, failing: str, change) -> None:
    """Pushing one quantity past its bound (or removing its data) fails that claim only."""
    claims = _perturbed(delays, change)
    assert not claims[failing]
    assert all(ok for key, ok in claims.items() if key != failing), claims


def test_bounds_themselves_pass(delays) -> None:
    """The comparisons are inclusive: values exactly at the Table I bounds pass."""
    def at_bounds(rec: Recording, grants: list) -> None:
        rec.tracking_error['robot1'].values[9] = delays.error_box
        rec.cmd_vel['robot1'].values[9] = [delays.speed_max, delays.yaw_rate_max]
        rec.cmd_vel['robot2'].values[9] = [delays.speed_min, -delays.yaw_rate_max]
        rec.tube_level['robot1'].values[9, 0] = 1.0

    assert all(_perturbed(delays, at_bounds).values())


def test_failing_runs_are_named(delays) -> None:
    """Over several runs the claim fails when one run fails, and names that run."""
    good = report.compute_metrics(1, make_recording(), delays, grants_for())
    bad_rec = make_recording()
    bad_rec.tube_level['robot1'].values[3, 0] = 1.5
    bad = report.compute_metrics(2, bad_rec, delays, grants_for())
    claims = {c.key: c for c in report.evaluate_claims([good, bad], delays)}
    assert not claims['tube'].passed and claims['tube'].failing_runs == [2]
    assert '1.5000' in claims['tube'].measured
    assert claims['distance'].passed
    with pytest.raises(InputError):
        report.evaluate_claims([], delays)


# ------------------------------------------------------------------------ tables


def test_timing_table_markdown(delays) -> None:
    """One row per run: request, activation, delay per robot, two decimals."""
    text = report.timing_table_markdown([(1, grants_for()), (2, grants_for(10.25))],
                                        delays.robots)
    lines = text.splitlines()
    assert lines[0] == ('| Run # | robot1 request [s] | robot1 activation [s] | robot1 delay '
                        '[s] | robot2 request [s] | robot2 activation [s] | robot2 delay [s] |')
    assert lines[1] == '|' + '---:|' * 7
    assert lines[2] == '| 1 | 0.00 | 0.00 | 0.00 | 1.30 | 9.50 | 8.20 |'
    assert lines[3] == '| 2 | 0.00 | 0.00 | 0.00 | 1.30 | 10.25 | 8.95 |'


def test_timing_table_csv_round_trips(delays) -> None:
    """The CSV keeps full precision and one row per run and robot."""
    grants = grants_for(9.123456789012)
    rows = list(csv.DictReader(io.StringIO(report.timing_table_csv([(4, grants)], delays))))
    assert [r['robot'] for r in rows] == ['robot1', 'robot2']
    assert tuple(rows[0]) == report.TIMING_COLUMNS
    assert float(rows[1]['start_time']) == grants[1].start_time
    assert float(rows[1]['delay']) == grants[1].delay
    assert rows[1]['binding'] == 'robot1' and rows[1]['run'] == '4'
    finish = grants[1].start_time + delays.trajectories['robot2'].duration
    assert float(rows[1]['finish_time']) == finish


def test_delta_matrices_markdown_and_csv(delays) -> None:
    """The eq. 42 analogue lists both matrices with robot labels, and the windows."""
    text = report.delta_matrices_markdown(delays)
    assert '| robot1 | 0.00 | -9.50 |' in text
    assert '| robot2 | 9.50 | 0.00 |' in text
    assert '- robot1 -> robot2: (-9.50, 9.50)' in text
    rows = list(csv.DictReader(io.StringIO(report.deltas_csv(delays))))
    assert [(r['robot_i'], r['robot_j']) for r in rows] == [('robot1', 'robot2'),
                                                            ('robot2', 'robot1')]
    assert float(rows[0]['delta_lower']) == WINDOW[0]
    assert rows[1]['windows'] == f'{-WINDOW[1]!r}:{-WINDOW[0]!r}'


def test_report_markdown_states_each_claim(delays) -> None:
    """report.md: verdict, one row per claim with its measured value, escaped pipes."""
    rec = make_recording()
    rec.tube_level['robot2'].values[4, 0] = 1.25
    metrics = [report.compute_metrics(3, rec, delays, grants_for())]
    claims = report.evaluate_claims(metrics, delays)
    text = report.report_markdown('Title', [('seed', '0')], claims, metrics, delays,
                                  {'figure': 'fig.png', 'table': 'table.md'}, ['bags/run_03'])
    assert text.startswith('# Title\n\n**Overall: FAIL** (1 runs)')
    assert '| 4 | Normalised tube level' in text and '| FAIL | 3 |' in text
    assert 'max \\|ex\\| 0.3000 m' in text
    assert '![figure](fig.png)' in text and '[bags/run_03](bags/run_03)' in text


def test_forbidden_starts(delays) -> None:
    """Windows of the earlier grant shifted by its start; the hull in hull mode."""
    grants = grants_for()
    assert report.forbidden_starts(delays, grants, 'robot2') == [('robot1', -9.5, 9.5)]
    assert report.forbidden_starts(delays, grants, 'robot1') == []
    late = [dataclasses.replace(g, start_time=g.start_time + 5.0) if g.robot == 'robot1'
            else dataclasses.replace(g, mode='hull') for g in grants]
    assert report.forbidden_starts(delays, late, 'robot2') == [('robot1', -4.5, 14.5)]


# ------------------------------------------------------------------------ figures


def assert_png(path: Path) -> None:
    """Check for a PNG file of more than 1 kB that matplotlib reads back as an image."""
    data = path.read_bytes()
    assert data[:8] == b'\x89PNG\r\n\x1a\n'
    assert len(data) > 1024
    pixels = image.imread(path)
    assert pixels.ndim == 3 and pixels.shape[0] > 100 and pixels.shape[1] > 100
    assert float(np.ptp(pixels)) > 0.0          # not a blank canvas


def test_figures_are_written(delays, tmp_path: Path) -> None:
    """Every figure function writes a readable, non-trivial PNG and nothing else."""
    rec = make_recording()
    runs = [(1, rec), (2, make_recording(12.0))]
    report.plot_distances(runs, delays.safety_distance, tmp_path / 'd.png')
    report.plot_tracking_errors(runs, delays, tmp_path / 'e.png')
    report.plot_velocities(runs, delays, tmp_path / 'v.png')
    _, pair, t_ns = report.closest_approach(rec)
    report.plot_snapshot(1, rec, delays, grants_for(), t_ns, pair, tmp_path / 's.png')
    report.plot_schedule([(1, grants_for()), (2, grants_for(12.0))], delays,
                         tmp_path / 'g.png')
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ['d.png', 'e.png', 'g.png', 's.png', 'v.png']
    for name in names:
        assert_png(tmp_path / name)


# ------------------------------------------------------------------------ baselines


def free_comparison(delays, run: int, requests: dict[str, float]) -> RunComparison:
    """Build a comparison by hand: the 'closed loop' is the references sampled every 0.1 s."""
    times = np.arange(0.0, 50.0, 0.1)
    positions = {robot: np.array([delays.trajectories[robot].position_at(t - start)
                                  for t in times]) for robot, start in requests.items()}
    safety = baselines.uniform_safety(delays)
    closed = baselines.closed_loop_approaches(times, positions, safety)
    nominal = baselines.nominal_approaches(delays.trajectories, requests, safety)
    distances = np.linalg.norm(positions['robot1'] - positions['robot2'], axis=1)
    free = NoCoordinationRun(dict(requests), times, ('robot1-robot2',), distances[:, None],
                             tuple(closed), tuple(nominal))
    durations = {robot: delays.trajectories[robot].duration for robot in requests}
    granted = dict(requests, robot2=requests['robot1'] + WINDOW[1])
    schedules = {'granted': baselines.schedule_of('granted', requests, granted, durations),
                 'hull': baselines.hull_schedule(delays, requests),
                 'zones': baselines.schedule_of('zones', requests, {}, durations,
                                                'no feasible departure (stand-in)'),
                 'none': baselines.no_coordination_schedule(delays, requests)}
    replay = tuple(dataclasses.replace(p, distance=2.4) for p in closed)
    return RunComparison(run, free, schedules, replay)


def test_pair_closest_approaches(delays) -> None:
    """Each pair's minimum over the common stamps, with its time."""
    found = report.pair_closest_approaches(make_recording())
    distance, time = found['robot1-robot2']
    assert distance == pytest.approx(expected_min_distance(), abs=1e-12)
    assert distance == report.closest_approach(make_recording())[0]
    assert 0.0 < time < 40.0


def test_baseline_section_names_the_pairs_that_would_have_come_closer(delays) -> None:
    """The table row per run and pair, the verdicts, the methods side by side."""
    close = free_comparison(delays, 1, {'robot1': 0.0, 'robot2': 1.3})
    apart = free_comparison(delays, 2, {'robot1': 0.0, 'robot2': 20.0})
    assert [p.label for p in close.no_coordination.closer_pairs] == ['robot1-robot2']
    assert apart.no_coordination.closer_pairs == []
    coordinated = {1: {'robot1-robot2': (2.5, 30.0)}, 2: {'robot1-robot2': (2.6, 31.0)}}
    text = report.baseline_markdown([close, apart], coordinated)
    worst = close.no_coordination.closed_loop[0]
    assert worst.distance < delays.safety_distance
    assert (f'1 of 2 runs would have had a pair closer than its safety distance: run 1 '
            f'robot1-robot2 {worst.distance:.4f} m at t = {worst.time:.1f} s.') in text
    assert (f'| 1 | robot1-robot2 | 2.5000 | 2.4000 | {worst.distance:.4f} | {worst.time:.1f} | '
            f'{close.no_coordination.nominal[0].distance:.4f} | 0.8602 | CLOSER than '
            'safety |') in text
    assert '| 2 | robot1-robot2 | 2.6000 | 2.4000 |' in text and text.count('| apart |') == 1
    wait = WINDOW[1] - 1.3 + WINDOW[1] - 20.0
    assert f'| coordinator (granted) | 2 of 2 | {wait:.2f} |' in text
    assert '| conflict-zone reservation | 0 of 2 | n/a |' in text
    assert '| no coordination | 2 of 2 | 0.00 | 0.00 |' in text
    assert '- run 1 conflict-zone reservation: no feasible departure (stand-in)' in text
    page = report.report_markdown('T', [], [], [], delays, {}, [], baseline=text)
    assert page.index('## Without coordination') < page.index('## Artefacts')


def test_baselines_csv_round_trips(delays) -> None:
    """A row per run, method and robot; a refused method keeps its reason."""
    comparison = free_comparison(delays, 4, {'robot1': 0.0, 'robot2': 1.3})
    rows = list(csv.DictReader(io.StringIO(report.baselines_csv([comparison]))))
    assert tuple(rows[0]) == report.BASELINE_COLUMNS and len(rows) == 8
    hull = [r for r in rows if r['method'] == 'hull' and r['robot'] == 'robot2'][0]
    assert float(hull['start_time']) == comparison.schedules['hull'].starts['robot2']
    assert float(hull['wait']) == pytest.approx(WINDOW[1] - 1.3)
    zones = [r for r in rows if r['method'] == 'zones']
    assert all(r['start_time'] == '' and 'stand-in' in r['note'] for r in zones)


def test_comparison_json_is_plain(delays) -> None:
    """summary.json's baselines entry: the pairs, the closer ones, every schedule."""
    entry = comparison_json(free_comparison(delays, 1, {'robot1': 0.0, 'robot2': 1.3}))
    json.dumps(entry, allow_nan=False)
    assert entry['no_coordination']['closer_pairs'] == ['robot1-robot2']
    assert set(entry['schedules']) == {'granted', 'hull', 'zones', 'none'}
    assert entry['schedules']['zones']['makespan'] is None


def test_no_coordination_figure_is_written(delays, tmp_path: Path) -> None:
    """The baseline figure is a readable, non-trivial PNG."""
    comparisons = [free_comparison(delays, 1, {'robot1': 0.0, 'robot2': 1.3}),
                   free_comparison(delays, 2, {'robot1': 0.0, 'robot2': 20.0})]
    report.plot_no_coordination(comparisons, {1: {'robot1-robot2': (2.5, 30.0)}},
                                tmp_path / 'b.png')
    assert_png(tmp_path / 'b.png')


def test_comparison_formats_without_matplotlib() -> None:
    """The comparison and its tables load without matplotlib (the figures alone draw)."""
    light = loaded_after('import skidsync_ros.core.report.comparison\n'
                         'from skidsync_ros.core import report\nreport.baseline_markdown')
    assert 'numpy' in light and 'matplotlib' not in light


PAPER = REPO / 'config'


def test_no_coordination_on_the_paper_scenario() -> None:
    """
    Run 10's requests of docs/results: without coordination robot2 and robot3 collide.

    The pure closed loop with the coordinator's starts keeps 2 gamma; with every robot
    departing at its request, the same processes bring robot2 and robot3 closer than it.
    """
    from skidsync_ros.core.io.delays import load_delays
    from skidsync_ros.core.io.scenario import load_scenario
    from skidsync_ros.core.sim.closed_loop import simulate_fleet
    scenario = load_scenario(PAPER / 'paper_scenario.yaml')
    delays = load_delays(PAPER / 'paper_delays.yaml')
    requests = {'robot1': 0.0, 'robot2': 41.8, 'robot3': 17.3}
    exact = baselines.exact_schedule(delays, requests)
    assert exact.waits['robot2'] > 10.0 and exact.waits['robot3'] == 0.0
    compared = compare_run(10, delays, scenario, requests, exact.starts, seed=21)
    free = compared.no_coordination
    assert [p.label for p in free.closer_pairs] == ['robot2-robot3']
    assert free.nominal[2].closer_than_safety
    assert compared.schedules['none'].starts == requests
    assert compared.schedules['granted'].starts == exact.starts
    assert compared.schedules['hull'].starts == exact.starts       # one window per pair
    zones = compared.schedules['zones']
    assert zones.starts and zones.makespan >= exact.makespan
    # the closest approach is the minimum of the true positions, recomputed
    sim = simulate_fleet(delays, scenario, requests, 21, plan_times={
        robot: t + delays.sampling_time for robot, t in requests.items()})
    gap = np.linalg.norm(sim.traces['robot2'].true_poses[:, :2]
                         - sim.traces['robot3'].true_poses[:, :2], axis=1)
    assert free.closed_loop[2].distance == float(gap.min())
    assert free.closed_loop[2].time == float(sim.times[int(np.argmin(gap))])
    coordinated = simulate_fleet(delays, scenario, exact.starts, 21, plan_times={
        robot: t + delays.sampling_time for robot, t in requests.items()})
    assert coordinated.min_distance >= delays.safety_distance
    replayed = [p.distance for p in compared.replay]
    assert min(replayed) == coordinated.min_distance and len(replayed) == 3


def test_outputs_run_the_baselines_for_each_run_with_grants() -> None:
    """outputs.baseline_comparisons: the run's requests, grants, seed and end; no grants: none."""
    from types import SimpleNamespace
    from skidsync_ros.core.io.delays import load_delays
    from skidsync_ros.core.io.scenario import load_scenario
    from skidsync_ros.tools.experiment import outputs
    delays = load_delays(PAPER / 'paper_delays.yaml')
    said: list[str] = []
    experiment = SimpleNamespace(
        data=delays, scenario=load_scenario(PAPER / 'paper_scenario.yaml'), say=said.append,
        args=SimpleNamespace(slip_mode='random', delay_mode='random'))
    requests = {'robot1': 0.0, 'robot2': 41.8, 'robot3': 17.3}
    starts = baselines.exact_schedule(delays, requests).starts
    grants = [report.GrantRecord(robot, t, t, starts[robot], starts[robot] - t)
              for robot, t in requests.items()]
    plan = SimpleNamespace(run=10, sim_seed=21, end_ns=140 * 10 ** 9)
    outcomes = [SimpleNamespace(plan=plan, grants=grants),
                SimpleNamespace(plan=SimpleNamespace(run=11, sim_seed=3, end_ns=10 ** 9),
                                grants=[])]
    found = outputs.baseline_comparisons(experiment, outcomes)
    assert [c.run for c in found] == [10]
    assert found[0].schedules['granted'].starts == starts
    # the zones computed once for the experiment are those of the default computation
    assert found[0].schedules['zones'] == baselines.zone_reservation(
        delays, requests, stop_margin=stop_margin_of(experiment.scenario))
    assert found[0].no_coordination.times[-1] == pytest.approx(140.0)
    assert [p.label for p in found[0].no_coordination.closer_pairs] == ['robot2-robot3']
    assert said == ['baselines: without coordination 1 of 1 runs would have had a pair closer '
                    'than its safety distance']


# ------------------------------------------------------------------------ bags


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_bag_round_trip(tmp_path: Path, storage: str) -> None:
    """write_bag then read_bag gives back every series, plan, schedule and the info."""
    rec = make_recording()
    path = tmp_path / 'bags' / 'run_01'
    write_bag(path, rec, storage=storage)
    assert [p.name for p in (tmp_path / 'bags').iterdir()] == ['run_01']   # no temporary
    back = read_bag(path)
    assert back.robots == rec.robots
    assert np.array_equal(back.clock, rec.clock)
    for kind in ('odom', 'cmd_vel', 'tracking_error', 'tube_level', 'pose'):
        for robot in rec.robots:
            ours, theirs = getattr(rec, kind)[robot], getattr(back, kind)[robot]
            assert np.array_equal(ours.t, theirs.t), (kind, robot)
            assert np.allclose(ours.values, theirs.values, rtol=0.0, atol=1e-12), (kind, robot)
    assert np.array_equal(rec.pose['robot1'].values[:, :2], back.pose['robot1'].values[:, :2])
    assert back.pair_labels == ['robot1-robot2']
    assert np.array_equal(back.distances.values, rec.distances.values)
    assert np.array_equal(back.min_distance.t, rec.min_distance.t)
    assert len(back.plans['robot1']) == 1
    assert np.allclose(back.plans['robot1'][0].poses, rec.plans['robot1'][0].poses)
    assert back.plans['robot1'][0].stamps.tolist() == [0, 30 * 10 ** 9]
    assert back.schedule[0].t == 13 * TS_NS
    assert back.schedule[0].statuses[1].values['start_time'] == '9.500000000'
    assert back.info == {'run': 1, 'note': 'synthetic', 'bad': None}
    metadata = (path / 'metadata.yaml').read_text(encoding='utf-8')
    assert f'storage_identifier: {storage}' in metadata
    for topic, msgtype in topic_types(rec.robots).items():
        assert f'name: {topic}\n' in metadata and f'type: {msgtype}\n' in metadata


def test_bag_refuses_an_existing_path(tmp_path: Path) -> None:
    """A bag is never written over another one."""
    (tmp_path / 'run_01').mkdir()
    with pytest.raises(InputError, match='exists already'):
        write_bag(tmp_path / 'run_01', make_recording())
    with pytest.raises(InputError, match='storage'):
        write_bag(tmp_path / 'run_02', make_recording(), storage='rosbag1')
    assert sorted(p.name for p in tmp_path.iterdir()) == ['run_01']


def test_unreadable_bag_is_an_input_error(tmp_path: Path) -> None:
    """read_bag of something that is not a bag names the path."""
    with pytest.raises(InputError, match='not a rosbag2 directory'):
        read_bag(tmp_path / 'missing')
