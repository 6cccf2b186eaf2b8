"""
Tests of the offline phase (paper Sect. III.A, paper-notes 2-3) and the ``offline`` tool.

The shipped scenario is regenerated once per module (module fixture, about 35 s on an idle
machine) and reused: the shipped delays file must equal it, the forbidden windows must be
antisymmetric when the reverse pair is computed independently, the union must lie inside
the paper's hull, and the paper's alpha-grid method must agree with the exact SOCPs within
its grid resolution. Fillets and the command line run on small scenarios.
"""

from __future__ import annotations

import math
from pathlib import Path
import re
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
import yaml

from skidsync_ros.core.io.delays import load_delays, write_delays
from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.common.model import build_error_model
from skidsync_ros.core.offline import pipeline as offline_module
from skidsync_ros.core.offline.pipeline import (CACHE_ENV, check_nonlinear, default_cache_dir,
                                                filleted_waypoints, intersample_margin,
                                                max_ground_speed, nonlinear_levels, OfflineResult,
                                                run_offline, stop_margin, tube_digest, TubeCache)
from skidsync_ros.core.io.scenario import load_scenario, parse_scenario, Scenario
from skidsync_ros.core.common.trajectory import TimedTrajectory, wrap_angle
from skidsync_ros.core.offline.tube import Tube
from skidsync_ros.core.offline.windows import (alpha_grid_size, candidate_piece_pairs,
                                               interval_hull, negate_intervals, pair_windows)
from skidsync_ros.core.offline.verification import sampled_invariance_check, tube_from_delays
from skidsync_ros.tools import offline as offline_tool
from support.fixtures import small_scenario

ROOT = Path(__file__).resolve().parents[1]
SHIPPED_SCENARIO = ROOT / 'config' / 'paper_scenario.yaml'
SHIPPED_DELAYS = ROOT / 'config' / 'paper_delays.yaml'
REGENERATE = ('.venv/bin/offline config/paper_scenario.yaml -o config/paper_delays.yaml '
              '--nonlinear-check warn')
#: Accuracy of the window SOCPs in seconds (core/offline/windows/exact.py: about 1e-6 s).
SOLVER_TOLERANCE_S = 1e-6

SMALL = small_scenario('small_offline', [
    {'name': 'a', 'waypoints_m': [[1.0, 2.0], [10.0, 2.0], [10.0, 10.0]]},
    {'name': 'b', 'waypoints_m': [[6.0, 8.0], [6.0, 1.0]]}])


def small(robots: list[dict[str, Any]] | None = None) -> Scenario:
    """Build the small scenario, optionally with other robots."""
    data = dict(SMALL)
    if robots is not None:
        data['robots'] = robots
    return parse_scenario(data, file='small.yaml')


# --------------------------------------------------------------------------- shipped file

@pytest.fixture(scope='module')
def shipped_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[OfflineResult, Path]:
    """Regenerate the shipped scenario's offline phase into a temporary file."""
    scenario = load_scenario(SHIPPED_SCENARIO)
    result = run_offline(scenario)
    path = tmp_path_factory.mktemp('offline') / 'paper_delays.yaml'
    write_delays(path, result.delays_data())
    return result, path


def parameters(path: Path) -> dict[str, Any]:
    """Read the ``ros__parameters`` mapping of a delays file as plain YAML."""
    document = yaml.safe_load(path.read_text())
    (node,) = document.values()
    return node['ros__parameters']


def assert_same(shipped: Any, fresh: Any, key: str) -> None:
    """
    Recursive comparison; floats to 1e-6 relative.

    A list of numbers is compared element by element with tolerance 1e-6 times the larger
    of the element and (for entries that are numerical zeros, such as 1e-7 in K) the
    list's largest magnitude times 1e-3.
    """
    if isinstance(shipped, dict):
        assert isinstance(fresh, dict), key
        assert set(shipped) == set(fresh), f'{key}: keys {set(shipped) ^ set(fresh)}'
        for name in shipped:
            assert_same(shipped[name], fresh[name], f'{key}.{name}')
    elif isinstance(shipped, list) and all(isinstance(v, (int, float)) and
                                           not isinstance(v, bool) for v in shipped):
        assert isinstance(fresh, list) and len(fresh) == len(shipped), key
        a, b = np.asarray(shipped, dtype=float), np.asarray(fresh, dtype=float)
        scale = np.maximum(np.maximum(np.abs(a), np.abs(b)), 1e-3 * np.abs(a).max(initial=0))
        worst = float(np.max(np.abs(a - b) / np.maximum(scale, 1e-300), initial=0.0))
        assert worst <= 1e-6, (f'{key}: relative difference {worst:.2e}; the shipped file is '
                               f'stale, regenerate: {REGENERATE}')
    elif isinstance(shipped, float) or isinstance(fresh, float):
        assert fresh == pytest.approx(shipped, rel=1e-6, abs=1e-12), (
            f'{key}: shipped {shipped!r}, regenerated {fresh!r}; regenerate: {REGENERATE}')
    elif isinstance(shipped, list):
        assert isinstance(fresh, list) and len(fresh) == len(shipped), key
        for index, (a, b) in enumerate(zip(shipped, fresh)):
            assert_same(a, b, f'{key}[{index}]')
    else:
        assert shipped == fresh, f'{key}: shipped {shipped!r}, regenerated {fresh!r}'


def test_shipped_delays_file_is_up_to_date(shipped_run: tuple[OfflineResult, Path]) -> None:
    """config/paper_delays.yaml equals a fresh run of config/paper_scenario.yaml."""
    _, fresh = shipped_run
    shipped = parameters(SHIPPED_DELAYS)
    assert shipped['scenario_digest'] == load_scenario(SHIPPED_SCENARIO).digest, (
        f'the shipped delays file belongs to another scenario; regenerate: {REGENERATE}')
    assert_same(shipped, parameters(fresh), 'ros__parameters')
    load_delays(SHIPPED_DELAYS)


def test_windows_are_antisymmetric_when_computed_independently(
        shipped_run: tuple[OfflineResult, Path]) -> None:
    """``lower[j][i] == -upper[i][j]``: the reverse pair solved on its own agrees."""
    result, _ = shipped_run
    scenario = result.scenario
    safety = 2.0 * scenario.gamma
    names = scenario.robot_names
    exact = getattr(result, 'exact_windows', result.windows)
    conflicting = 0
    for a, first in enumerate(names):
        for second in names[a + 1:]:
            forward = pair_windows(result.pieces[first], result.pieces[second], safety)
            reverse = pair_windows(result.pieces[second], result.pieces[first], safety)
            assert len(reverse) == len(forward)
            np.testing.assert_allclose(np.asarray(reverse).reshape(-1, 2),
                                       np.asarray(negate_intervals(forward)).reshape(-1, 2),
                                       atol=SOLVER_TOLERANCE_S, rtol=0.0)
            np.testing.assert_allclose(np.asarray(forward).reshape(-1, 2),
                                       np.asarray(exact[(first, second)]).reshape(-1, 2),
                                       atol=SOLVER_TOLERANCE_S, rtol=0.0)
            if forward:
                conflicting += 1
                lower_ji = interval_hull(reverse)[0]
                upper_ij = interval_hull(forward)[1]
                assert lower_ji == pytest.approx(-upper_ij, abs=SOLVER_TOLERANCE_S)
    assert conflicting == 3     # every pair of the shipped scenario conflicts somewhere
    data = load_delays(SHIPPED_DELAYS)
    np.testing.assert_allclose(data.delta_lower, -data.delta_upper.T, atol=1e-12)


def test_union_lies_inside_the_hull(shipped_run: tuple[OfflineResult, Path]) -> None:
    """Every forbidden interval lies in [delta_lower, delta_upper], which it spans."""
    _, path = shipped_run
    data = load_delays(path)
    for (first, second), intervals in data.windows.items():
        i, j = data.index(first), data.index(second)
        lo, hi = data.delta_lower[i, j], data.delta_upper[i, j]
        assert intervals, (first, second)
        assert intervals[0][0] == lo and intervals[-1][1] == hi
        for (a, b), (c, _) in zip(intervals[:-1], intervals[1:]):
            assert a < b < c
        assert all(lo <= a < b <= hi for a, b in intervals)


def test_exact_method_equals_the_paper_method_within_its_grid(
        shipped_run: tuple[OfflineResult, Path]) -> None:
    """
    The alpha-grid method (eqs. 20-31) reaches the exact union within one grid step.

    On robot1 -> robot2 of the shipped scenario (a few seconds): every paper interval lies
    inside the exact union, and the exact union lies inside the paper union widened by
    the coarsest grid step ``duration / N_AB`` of the pieces involved.
    """
    result, _ = shipped_run
    scenario = result.scenario
    ts, speed = scenario.control.sampling_time, scenario.nominal_speed
    safety = 2.0 * scenario.gamma
    pieces_i, pieces_j = result.pieces['robot1'], result.pieces['robot2']
    exact = pair_windows(pieces_i, pieces_j, safety)
    paper = pair_windows(pieces_i, pieces_j, safety, method='paper', sampling_time=ts,
                         nominal_speed=speed)
    steps = [(pieces_i[a].t_end - pieces_i[a].t_start) / alpha_grid_size(pieces_i[a], ts, speed)
             for a, _ in candidate_piece_pairs(pieces_i, pieces_j, safety)
             if not pieces_i[a].is_dwell]
    resolution = max(steps)
    assert exact and paper
    assert 0.0 < resolution <= 2.0 * ts

    def inside(point: float, union: list[tuple[float, float]], slack: float) -> bool:
        return any(lo - slack <= point <= hi + slack for lo, hi in union)

    for lo, hi in paper:
        assert any(a - SOLVER_TOLERANCE_S <= lo and hi <= b + SOLVER_TOLERANCE_S
                   for a, b in exact)
    for lo, hi in exact:
        for point in np.linspace(lo, hi, 2001):
            assert inside(float(point), paper, resolution)
    hull_exact, hull_paper = interval_hull(exact), interval_hull(paper)
    assert abs(hull_exact[0] - hull_paper[0]) <= resolution
    assert abs(hull_exact[1] - hull_paper[1]) <= resolution


def ground_speeds(scenario: Scenario, count: int, seed: int) -> np.ndarray:
    """
    Return |applied speed| (eq. 5) at the vertices and random points of the boxes.

    The boxes are the Table I command box and the slip band.
    """
    limits, beta = scenario.limits, scenario.control.slip_band
    gauge = scenario.geometry.track_gauge
    corners = np.array([[v, w, mu_r, mu_l] for v in (limits.speed_min, limits.speed_max)
                        for w in (-limits.yaw_rate_max, limits.yaw_rate_max)
                        for mu_r in (1 - beta, 1 + beta) for mu_l in (1 - beta, 1 + beta)])
    rng = np.random.default_rng(seed)
    low = [limits.speed_min, -limits.yaw_rate_max, 1 - beta, 1 - beta]
    high = [limits.speed_max, limits.yaw_rate_max, 1 + beta, 1 + beta]
    points = np.vstack([corners, rng.uniform(low, high, (count, 4))])
    v, w, mu_r, mu_l = points.T
    return np.abs(0.5 * (mu_r + mu_l) * v + gauge * (mu_r - mu_l) / 4.0 * w)


def test_margins_bound_the_ground_speed() -> None:
    """
    Regression: the margins bound the speed that a yaw-rate command adds under slip.

    Eq. 5 gives ``v = (mu_r + mu_l)/2 v_hat + G (mu_r - mu_l)/4 w_hat``. The margins used
    ``(1 + beta) v_max``, which is the maximum only while ``v_max >= G w_max / 2``; a
    robot with a wide gauge and a fast yaw limit exceeds it. ``max_ground_speed`` is a
    bound in every case.
    """
    wide = dict(SMALL)
    wide['robot'] = dict(SMALL['robot'], track_gauge_m=1.2)
    wide['limits'] = dict(SMALL['limits'], yaw_rate_max_degps=120.0)
    for scenario in (small(), parse_scenario(wide, file='wide.yaml')):
        limits, control = scenario.limits, scenario.control
        speeds = ground_speeds(scenario, 20000, seed=3)
        bound = max_ground_speed(scenario)
        assert speeds.max() <= bound * (1.0 + 1e-12)
        assert intersample_margin(scenario) == pytest.approx(
            0.5 * control.sampling_time * (bound + scenario.nominal_speed), rel=1e-12)
        assert stop_margin(scenario) == pytest.approx(
            bound * (control.max_delay + control.sampling_time), rel=1e-12)
    # The former bound is exceeded by the wide robot.
    assert speeds.max() > (1.0 + control.slip_band) * limits.speed_max * 1.01


# --------------------------------------------------------------------------- fillets

def test_right_angle_becomes_an_arc_of_one_period_chords() -> None:
    """A 90 deg corner: chords >= vD Ts, heading steps <= w_max Ts, on one circle."""
    scenario = small()
    ts, speed = scenario.control.sampling_time, scenario.nominal_speed
    w_max = scenario.tube.max_turn_rate
    corner = np.array([10.0, 2.0])
    dense = filleted_waypoints(scenario, 'a', np.array([[1.0, 2.0], corner, [10.0, 10.0]]))
    assert len(dense) > 10
    deltas = np.diff(dense, axis=0)
    lengths = np.linalg.norm(deltas, axis=1)
    headings = np.arctan2(deltas[:, 1], deltas[:, 0])
    steps = np.array([wrap_angle(b - a) for a, b in zip(headings[:-1], headings[1:])])
    assert np.all(np.abs(steps) <= w_max * ts + 1e-12)
    assert np.all(lengths[1:-1] >= speed * ts)
    assert float(np.sum(steps)) == pytest.approx(math.pi / 2, abs=1e-9)
    # The arc starts on the incoming segment and ends on the outgoing one, at the same
    # tangent distance from the corner, and its vertices lie on one circle.
    start, end = dense[1], dense[-2]
    assert start[1] == pytest.approx(2.0, abs=1e-12) and start[0] < corner[0]
    assert end[0] == pytest.approx(10.0, abs=1e-9) and end[1] > corner[1]
    assert np.linalg.norm(corner - start) == pytest.approx(np.linalg.norm(end - corner),
                                                           rel=1e-9)
    radius = np.linalg.norm(corner - start)
    centre = np.array([start[0], start[1] + radius])
    np.testing.assert_allclose(np.linalg.norm(dense[1:-1] - centre, axis=1), radius,
                               rtol=1e-9)
    trajectory = TimedTrajectory.from_waypoints(dense, speed)
    assert trajectory.max_turn_rate() <= w_max


def admissible_from(message: str) -> float:
    """Extract the admissible turn (deg) quoted in a fillet error."""
    found = re.search(r'admissible turn here: ([0-9.]+) deg', message)
    assert found, message
    return float(found.group(1))


def corner_waypoints(first_length: float, turn_deg: float) -> np.ndarray:
    """Build a short first segment, then a turn of ``turn_deg``, then 8 m."""
    turn = math.radians(turn_deg)
    corner = np.array([1.0 + first_length, 2.0])
    return np.array([[1.0, 2.0], corner, corner + 8.0 * np.array([math.cos(turn),
                                                                 math.sin(turn)])])


def test_corner_that_does_not_fit_names_robot_waypoint_and_angles() -> None:
    """A corner whose arc does not fit names the robot, waypoint, angle and admissible one."""
    scenario = small()
    with pytest.raises(InputError) as caught:
        filleted_waypoints(scenario, 'a', corner_waypoints(1.5, 90.0))
    error = caught.value
    assert error.robot == 'a' and error.waypoint == 1
    assert error.key == 'robots[0].waypoints_m'
    assert 'turn of 90.0 deg' in str(error)
    admissible = admissible_from(str(error))
    assert 0.0 < admissible < 90.0
    # The admissible angle is admissible.
    dense = filleted_waypoints(scenario, 'a', corner_waypoints(1.5, admissible))
    assert len(dense) > 3


def test_corner_at_the_start_uses_the_whole_first_segment() -> None:
    """
    Regression: the room left on a segment is its length minus the OTHER end's fillet.

    A 2 m first segment holds the 1.92 m tangent of a 90 deg fillet (the start is not
    filleted); the check used to subtract the corner's own tangent twice.
    """
    scenario = small()
    dense = filleted_waypoints(scenario, 'a', corner_waypoints(2.0, 90.0))
    assert np.linalg.norm(dense[1] - dense[0]) < 0.1


def test_two_fillets_sharing_a_segment_must_both_fit() -> None:
    """Two right angles 3 m apart need 2 x 1.92 m of the middle segment: rejected."""
    scenario = small()
    with pytest.raises(InputError) as caught:
        filleted_waypoints(scenario, 'a', np.array([[1.0, 2.0], [8.0, 2.0], [8.0, 5.0],
                                                    [1.0, 5.0]]))
    assert caught.value.robot == 'a' and caught.value.waypoint in (1, 2)
    assert 'admissible turn here' in str(caught.value)
    # 4 m apart they fit.
    filleted_waypoints(scenario, 'a', np.array([[1.0, 2.0], [8.0, 2.0], [8.0, 6.0],
                                                [1.0, 6.0]]))


def test_straight_piece_too_short_between_arcs_is_rejected() -> None:
    """
    Regression: a few millimetres left between two arcs would make w_D exceed its bound.

    The heading blends over half the shorter neighbouring segment, so a 2 mm straight
    piece between two fillets turns the reference at about 30 deg/s; the tube holds only
    up to tube.max_turn_rate_degps.
    """
    scenario = small()
    probe = filleted_waypoints(scenario, 'a', corner_waypoints(8.0, 90.0))
    tangent = float(np.linalg.norm(probe[1] - np.array([9.0, 2.0])))
    for rest, fits in ((0.0, True), (0.002, False), (0.05, True)):
        side = 2.0 * tangent + rest
        waypoints = np.array([[1.0, 2.0], [8.0, 2.0], [8.0, 2.0 + side], [1.0, 2.0 + side]])
        if fits:
            dense = filleted_waypoints(scenario, 'a', waypoints)
            trajectory = TimedTrajectory.from_waypoints(dense, scenario.nominal_speed)
            assert trajectory.max_turn_rate() <= scenario.tube.max_turn_rate * (1 + 1e-9)
        else:
            with pytest.raises(InputError) as caught:
                filleted_waypoints(scenario, 'a', waypoints)
            assert caught.value.robot == 'a' and caught.value.waypoint is not None
            assert 'tube.max_turn_rate_degps' in str(caught.value)


def test_short_original_segment_next_to_a_small_corner_is_rejected() -> None:
    """A 1 cm segment before an unfilleted 0.5 deg turn would blend it at 10 deg/s."""
    scenario = small()
    turn = math.radians(0.5)
    assert turn <= scenario.tube.max_turn_rate * scenario.control.sampling_time
    waypoints = np.array([[1.0, 2.0], [5.0, 2.0], [5.01, 2.0],
                          [9.0, 2.0 + 3.99 * math.tan(turn)]])
    with pytest.raises(InputError) as caught:
        filleted_waypoints(scenario, 'a', waypoints)
    assert caught.value.robot == 'a' and caught.value.waypoint == 2
    assert 'tube.max_turn_rate_degps' in str(caught.value)
    # 4 cm is enough (rate 0.5 deg / 0.2 s = 2.5 deg/s).
    waypoints[2, 0] = 5.04
    filleted_waypoints(scenario, 'a', waypoints)


def test_near_u_turn_is_rejected() -> None:
    """A turn beyond 170 deg names the angle and the admissible 170 deg."""
    scenario = small()
    with pytest.raises(InputError) as caught:
        filleted_waypoints(scenario, 'a', corner_waypoints(8.0, 175.0))
    assert 'turn of 175.0 deg' in str(caught.value)
    assert 'at most 170 deg' in str(caught.value)
    assert caught.value.waypoint == 1


# --------------------------------------------------------------------------- command line

@pytest.fixture(autouse=True)
def private_cache(tmp_path_factory: pytest.TempPathFactory,
                  monkeypatch: pytest.MonkeyPatch) -> Path:
    """Point the tube cache of every run (in process or not) at a fresh directory."""
    directory = tmp_path_factory.mktemp('tube-cache')
    monkeypatch.setenv(CACHE_ENV, str(directory))
    return directory


def run_tool(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    """Run ``offline`` as a separate process."""
    return subprocess.run([sys.executable, '-m', 'skidsync_ros.tools.offline', *args],
                          cwd=cwd, capture_output=True, text=True, timeout=300)


def write_scenario(path: Path, data: dict[str, Any]) -> Path:
    """Write a scenario mapping as YAML."""
    path.write_text(yaml.safe_dump(data))
    return path


def bad_scenario(directory: Path, problem: str) -> Path:
    """Write a scenario file with the given problem (or none, for 'missing')."""
    scenario = directory / 'scenario.yaml'
    if problem == 'malformed':
        scenario.write_text('name: [unclosed\n')
    elif problem == 'unknown_key':
        data = dict(SMALL)
        data['control'] = dict(SMALL['control'], slipband=0.1)
        write_scenario(scenario, data)
    elif problem == 'no_feedback':
        data = dict(SMALL)
        data['tube'] = dict(SMALL['tube'], max_turn_rate_degps=35.0)
        write_scenario(scenario, data)
    return scenario


@pytest.mark.parametrize('problem', ['missing', 'malformed', 'unknown_key', 'no_feedback'])
def test_cli_bad_scenario_exits_2_with_one_line(tmp_path: Path, problem: str,
                                                capsys: pytest.CaptureFixture) -> None:
    """Bad input (in process): status 2, one line on stderr, no output file."""
    scenario = bad_scenario(tmp_path, problem)
    output = tmp_path / 'out' / 'delays.yaml'
    output.parent.mkdir()
    assert offline_tool.main([str(scenario), '-o', str(output), '--quiet']) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith('offline: error: ') and str(scenario) in lines[0]
    assert captured.out == ''
    assert not output.exists()
    assert list(output.parent.iterdir()) == []


def test_cli_process_prints_no_traceback(tmp_path: Path) -> None:
    """The installed command as a process: exit status 2 and one line, no traceback."""
    scenario = bad_scenario(tmp_path, 'unknown_key')
    output = tmp_path / 'delays.yaml'
    done = run_tool(str(scenario), '-o', str(output), cwd=tmp_path)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and 'slipband' in lines[0], done.stderr
    assert 'Traceback' not in done.stderr
    assert not output.exists()


def test_cli_late_failure_leaves_the_old_output_untouched(tmp_path: Path) -> None:
    """A corner rejected after the synthesis: exit 2, the previous file is intact."""
    data = dict(SMALL)
    data['robots'] = [{'name': 'a', 'waypoints_m': corner_waypoints(1.5, 90.0).tolist()},
                      {'name': 'b', 'waypoints_m': [[6.0, 8.0], [6.0, 1.0]]}]
    scenario = write_scenario(tmp_path / 'scenario.yaml', data)
    output = tmp_path / 'delays.yaml'
    output.write_text('previous content\n')
    done = run_tool(str(scenario), '-o', str(output), '--quiet', cwd=tmp_path)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "robot 'a'" in lines[0] and 'waypoint 1' in lines[0]
    assert 'Traceback' not in done.stderr
    assert output.read_text() == 'previous content\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['delays.yaml', 'scenario.yaml']


def test_cli_success_writes_a_loadable_file(tmp_path: Path) -> None:
    """Success: exit 0, a delays file that load_delays accepts, a summary on stdout."""
    scenario = write_scenario(tmp_path / 'scenario.yaml', SMALL)
    output = tmp_path / 'delays.yaml'
    done = run_tool(str(scenario), '-o', str(output), '--quiet', '--nonlinear-check', 'warn',
                    cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stderr == ''
    data = load_delays(output)
    assert data.robots == ['a', 'b']
    assert data.scenario_name == 'small_offline'
    assert data.scenario_digest == load_scenario(scenario).digest
    assert data.pair_windows('a', 'b'), 'the two paths cross: some offsets are forbidden'
    assert 'delta_lower' in done.stdout and f'written {output}' in done.stdout
    assert output.read_text().startswith('# Delays file written by: offline')
    # The stored K, P, lambda pass the sampled invariance check on their own.
    tube, loaded = tube_from_delays(str(scenario), str(output))
    control = loaded.control
    report = sampled_invariance_check(tube, 300, seed=4, noise_xy=control.noise_xy,
                                      noise_theta=control.noise_theta,
                                      turn_rate=tube.model.turn_rate,
                                      max_delay=control.max_delay)
    assert report.noise_covered
    assert report.max_next_level <= report.promise + 1e-6


def test_cli_refuses_a_tube_broken_on_the_nonlinear_plant(tmp_path: Path) -> None:
    """
    The default nonlinear check refuses the small scenario's tube: exit 2, one line.

    The tube is certified for the linearised model only; the adversarial search of the
    exact one-period step finds a state above the promise, and the line names the level
    and the worst case. No output is written.
    """
    scenario = write_scenario(tmp_path / 'scenario.yaml', SMALL)
    output = tmp_path / 'delays.yaml'
    done = run_tool(str(scenario), '-o', str(output), '--quiet', cwd=tmp_path)
    assert done.returncode == 2, done.stdout
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert 'not invariant on the nonlinear plant' in lines[0]
    assert re.search(r'level [0-9.]+: max xi\+\'P xi\+ = [0-9.]+ against the promise', lines[0])
    assert 'Traceback' not in done.stderr
    assert not output.exists()


def test_nonlinear_check_levels_cover_the_schedule() -> None:
    """The searched levels are 1, the highest scheduled level and the cap, sorted."""
    model = build_error_model(0.1, 0.2, 0.45, 0.2, 0.1)
    tube = Tube(model=model, gain=np.zeros((2, model.state_dim)),
                shape_matrix=np.eye(model.state_dim), contraction=0.9, level_max=3.0,
                objective=0.0)
    levels = {'a': np.array([[0.0, 2.2], [1.0, 1.4]]), 'b': np.array([[0.0, 1.0]])}
    assert nonlinear_levels(tube, levels) == [1.0, 2.2, 3.0]
    with pytest.raises(InputError, match='nonlinear check mode'):
        check_nonlinear(small(), tube, levels, 'maybe', lambda message: None)
    assert check_nonlinear(small(), tube, levels, 'off', lambda message: None) == []


# --------------------------------------------------------------------------- tube cache

def test_tube_digest_ignores_routes_and_follows_the_tube_sections() -> None:
    """Routes, names and the floor do not change the digest; every tube input does."""
    base = tube_digest(small())
    moved = small([{'name': 'x', 'waypoints_m': [[1.0, 1.0], [9.0, 1.0]]},
                   {'name': 'y', 'waypoints_m': [[5.0, 9.0], [5.0, 3.0]]}])
    assert tube_digest(moved) == base
    for section, key, value in (('control', 'slip_band', 0.09), ('limits', 'error_x_m', 0.3),
                                ('initial_error', 'x_m', 0.02),
                                ('tube', 'max_turn_rate_degps', 5.0),
                                ('robot', 'track_gauge_m', 0.4)):
        data = {name: (dict(v) if isinstance(v, dict) else v) for name, v in SMALL.items()}
        data[section][key] = value
        assert tube_digest(parse_scenario(data, file='x.yaml')) != base, (section, key)
    data = dict(SMALL)
    data['nominal_speed_mps'] = 0.19
    assert tube_digest(parse_scenario(data, file='x.yaml')) != base


def test_cache_reuses_the_tube_for_a_routes_only_change(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Second run with other routes: no synthesis, the same K and P, the same windows code."""
    calls = []
    real = offline_module.synthesize_tube

    def counting(scenario: Scenario, **kwargs: Any) -> Any:
        calls.append(scenario.name)
        return real(scenario, **kwargs)

    monkeypatch.setattr(offline_module, 'synthesize_tube', counting)
    cache = TubeCache(tmp_path / 'cache')
    first = run_offline(small(), nonlinear_check='off', cache=cache)
    assert len(calls) == 1
    assert len(list((tmp_path / 'cache').glob('tube-*.json'))) == 1
    moved = small([{'name': 'a', 'waypoints_m': [[1.0, 3.0], [10.0, 3.0]]},
                   {'name': 'b', 'waypoints_m': [[6.0, 9.0], [6.0, 1.5]]}])
    second = run_offline(moved, nonlinear_check='off', cache=cache)
    assert len(calls) == 1, 'a routes-only change must not synthesise'
    np.testing.assert_array_equal(second.tube.gain, first.tube.gain)
    np.testing.assert_array_equal(second.tube.shape_matrix, first.tube.shape_matrix)
    assert second.tube.model.input_noise == first.tube.model.input_noise
    assert second.windows != first.windows
    # A corrupted entry is ignored and replaced, never trusted.
    (entry,) = (tmp_path / 'cache').glob('tube-*.json')
    entry.write_text('{not json')
    assert cache.load(small()) is None
    run_offline(small(), nonlinear_check='off', cache=cache)
    assert len(calls) == 2
    assert cache.load(small()) is not None
    assert cache.clear() == 1
    assert cache.load(small()) is None


def test_cache_keeps_the_nonlinear_verdicts(tmp_path: Path) -> None:
    """The nonlinear check's results are stored with the tube and read back equal."""
    cache = TubeCache(tmp_path / 'cache')
    first = run_offline(small(), nonlinear_check='warn', cache=cache)
    assert first.nonlinear
    messages: list[str] = []
    second = run_offline(small(), nonlinear_check='warn', cache=cache,
                         progress=messages.append)
    assert any('cached verdicts' in message for message in messages)
    assert [r.worst for r in second.nonlinear] == [r.worst for r in first.nonlinear]
    np.testing.assert_array_equal(second.nonlinear[0].xi, first.nonlinear[0].xi)


def test_default_cache_dir_follows_the_environment(monkeypatch: pytest.MonkeyPatch,
                                                   tmp_path: Path) -> None:
    """``$SKIDSYNC_CACHE_DIR`` first, then ``$XDG_CACHE_HOME/skidsync_ros``."""
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / 'mine'))
    assert default_cache_dir() == tmp_path / 'mine'
    monkeypatch.delenv(CACHE_ENV)
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path / 'xdg'))
    assert default_cache_dir() == tmp_path / 'xdg' / 'skidsync_ros'


def test_cli_cache_options(tmp_path: Path, private_cache: Path) -> None:
    """--cache-dir stores there, --clear-cache empties it, --no-cache writes nothing."""
    scenario = write_scenario(tmp_path / 'scenario.yaml', SMALL)
    output = tmp_path / 'delays.yaml'
    mine = tmp_path.parent / (tmp_path.name + '-mine')
    common = ('--nonlinear-check', 'off', '--quiet')
    done = run_tool(str(scenario), '-o', str(output), '--cache-dir', str(mine), *common,
                    cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert len(list(mine.glob('tube-*.json'))) == 1
    done = run_tool(str(scenario), '-o', str(output), '--cache-dir', str(mine),
                    '--clear-cache', '--no-cache', *common, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert list(mine.glob('tube-*.json')) == []
    assert list(private_cache.glob('tube-*.json')) == []


def test_cli_infeasible_scenario_without_diagnosis_is_refused_at_once(tmp_path: Path) -> None:
    """``--diagnosis-budget 0``: the infeasible LMIs are refused after the lambda scan."""
    data = {name: (dict(v) if isinstance(v, dict) else v) for name, v in SMALL.items()}
    data['limits']['yaw_rate_max_degps'] = 6.5
    scenario = write_scenario(tmp_path / 'scenario.yaml', data)
    done = run_tool(str(scenario), '-o', str(tmp_path / 'delays.yaml'), '--quiet',
                    '--diagnosis-budget', '0', cwd=tmp_path)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and 'infeasible' in lines[0] and '0 s budget' in lines[0]
    done = run_tool(str(scenario), '-o', str(tmp_path / 'delays.yaml'), '--quiet',
                    '--diagnosis-budget', '-1', cwd=tmp_path)
    assert done.returncode == 2 and '--diagnosis-budget' in done.stderr
