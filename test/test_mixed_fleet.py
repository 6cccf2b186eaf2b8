"""
Mixed fleets (robot types) in the offline phase and the delays file.

A scenario with ``robot_types`` gets one tube per type; each pair's windows keep the
pair's own safety distance ``gamma_i + gamma_j``. The tests check

* that the offline phase hands every pair its own distance, with windows bit for bit
  those of route mode (``core/online/routes.py``) for the same two routes and types;
* by brute force on a small mixed pair, that every offset outside the windows keeps the
  two tube sets more than ``gamma_i + gamma_j`` apart and that offsets inside conflict;
  then, by an adversarial search (differential evolution and local searches over the
  offset and the time), that just outside each window end the closest approach is the
  safety distance, touched at the end and never undercut;
* the delays file of a mixed fleet (per-robot tube, gamma and levels, the pair distance,
  the refusals) and that a single-type scenario still gives the shipped paper file byte
  for byte.

The tube is the shipped paper file's (``config/paper_delays.yaml``) for every type: the
types here share the paper robot's tracks, loop and bounds, so their tube is the same
(the footprint enters only gamma), and no LMI is solved.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from pathlib import Path
import pickle
import shutil
from typing import Any

import numpy as np
import pytest
from scipy.optimize import differential_evolution, minimize
import yaml

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.io.delays import (delays_to_parameters, load_delays, parse_delays,
                                         write_delays)
from skidsync_ros.core.io.scenario import (load_scenario, MixedFleetError, parse_scenario,
                                           Scenario)
from skidsync_ros.core.offline import pipeline
from skidsync_ros.core.offline.pipeline import OfflineResult, run_offline
from skidsync_ros.core.offline.tube import Tube
from skidsync_ros.core.offline.windows import fleet_windows, pair_windows
from skidsync_ros.core.offline.windows.fleet import pair_safety_distance
from skidsync_ros.core.online.grants import RouteCertifier
from skidsync_ros.core.online.plans import load_robot_type, load_robot_types
from skidsync_ros.core.online.routes import (certify_route, RobotTube, route_grant,
                                             tube_from_delays)
from skidsync_ros.tools import offline as offline_tool
from test_routes import grid_separation, GRID_STEP, inside, ROUTE_A, ROUTE_B, tube_separation

pytestmark = pytest.mark.pure

ROOT = Path(__file__).resolve().parents[1]
PAPER_SCENARIO = ROOT / 'config' / 'paper_scenario.yaml'
PAPER_DELAYS = ROOT / 'config' / 'paper_delays.yaml'
MIXED_EXAMPLE = ROOT / 'config' / 'examples' / 'mixed_scenario.yaml'
#: Accuracy of a window's end as a distance (test_routes.py: the SOCPs' tolerance).
EDGE_ACCURACY_M = 1e-7


@pytest.fixture(scope='module')
def paper_tube() -> Tube:
    """Return the shipped paper tube (K, P, lambda, level cap) for the paper's sections."""
    scenario = load_scenario(PAPER_SCENARIO)
    return tube_from_delays(load_delays(PAPER_DELAYS), scenario)


@pytest.fixture()
def no_synthesis(monkeypatch: pytest.MonkeyPatch, paper_tube: Tube) -> list[Scenario]:
    """Give every robot type the paper tube instead of solving LMIs; record the calls."""
    calls: list[Scenario] = []

    def shipped(view: Scenario, **kwargs: Any) -> Tube:
        assert not view.mixed
        calls.append(view)
        return paper_tube

    monkeypatch.setattr(pipeline, 'synthesize_tube', shipped)
    return calls


def small_mixed(robots: list[dict[str, Any]]) -> Scenario:
    """Return the mixed example's types and floor with other robots."""
    document = yaml.safe_load(MIXED_EXAMPLE.read_text(encoding='utf-8'))
    document['robots'] = robots
    return parse_scenario(document, file='mixed.yaml')


@pytest.fixture()
def mixed_pair(no_synthesis: list[Scenario]) -> OfflineResult:
    """Robot 'a' of the paper's type crossing robot 'b' of the large type (test_routes.py)."""
    scenario = small_mixed([{'name': 'a', 'type': 'paper', 'waypoints_m': ROUTE_A},
                            {'name': 'b', 'type': 'large', 'waypoints_m': ROUTE_B}])
    return run_offline(scenario, nonlinear_check='off')


# --------------------------------------------------------------------------- the pipeline

def test_each_type_gets_its_tube_and_each_pair_its_distance(
        no_synthesis: list[Scenario]) -> None:
    """One synthesis per type (its view), every pair's windows at gamma_i + gamma_j."""
    scenario = load_scenario(MIXED_EXAMPLE)
    result = run_offline(scenario, nonlinear_check='off')
    assert [view.geometry.footprint_width for view in no_synthesis] == [0.5, 0.7]
    assert set(result.tubes) == {'paper', 'large'}
    assert result.tube_of('robot2') is result.tubes['large']
    with pytest.raises(MixedFleetError, match='OfflineResult.tube_of'):
        result.tube
    names = scenario.robot_names
    assert list(result.pieces) == names
    distances = set()
    for index, first in enumerate(names):
        for second in names[index + 1:]:
            distance = scenario.gamma_of(first) + scenario.gamma_of(second)
            distances.add(round(distance, 4))
            assert pair_windows(result.pieces[first], result.pieces[second],
                                distance) == result.exact_windows[(first, second)]
    assert distances == {0.8602, 1.0002, 1.1402}
    # The mixed pair robot1-robot4 is forbidden more offsets than two paper robots would be.
    paper_only = pair_windows(result.pieces['robot1'], result.pieces['robot4'],
                              2.0 * scenario.gamma_of('robot1'))
    mixed = result.exact_windows[('robot1', 'robot4')]
    assert mixed[0][0] < paper_only[0][0] and mixed[-1][1] > paper_only[-1][1]


def test_references_come_from_each_robot_s_own_type(no_synthesis: list[Scenario]) -> None:
    """
    A faster type's robot gets a reference at its own vD, the other robot keeps its own.

    (The stand-in tube is the paper robot's for both types: this checks the plumbing of
    the references, not a tube for 0.25 m/s.)
    """
    document = yaml.safe_load(MIXED_EXAMPLE.read_text(encoding='utf-8'))
    document['robot_types']['large']['nominal_speed_mps'] = 0.25
    document['robots'] = [{'name': 'a', 'type': 'paper', 'waypoints_m': ROUTE_A},
                          {'name': 'b', 'type': 'large', 'waypoints_m': ROUTE_A}]
    document['robots'][1]['waypoints_m'] = [[x, y + 3.0] for x, y in ROUTE_A]
    result = run_offline(parse_scenario(document, file='m.yaml'), nonlinear_check='off')
    for robot, speed in (('a', 0.2), ('b', 0.25)):
        table = np.asarray(result.trajectories[robot].as_flat()).reshape(-1, 3)
        speeds = np.hypot(*np.diff(table[:, :2], axis=0).T) / np.diff(table[:, 2])
        np.testing.assert_allclose(speeds, speed, rtol=1e-9)
    data = result.delays_data()
    assert data.for_robot('b').nominal_speed == 0.25
    assert data.for_robot('a').nominal_speed == 0.2


def test_offline_windows_equal_route_mode_for_the_same_pair(
        mixed_pair: OfflineResult, paper_tube: Tube) -> None:
    """The offline phase and route mode give the same exact windows bit for bit."""
    scenario = mixed_pair.scenario
    paper = RobotTube(scenario.type_view('paper'), paper_tube)
    large = RobotTube(scenario.type_view('large'), paper_tube)
    first = certify_route('a', ROUTE_A, paper, 0.0, [], 0.0)
    second = certify_route('b', ROUTE_B, large, 5.0, [first.grant()], 0.0)
    assert second.exact_windows['a'] == mixed_pair.exact_windows[('a', 'b')]
    assert second.gamma + first.gamma == scenario.safety_distance('a', 'b')


def test_fleet_windows_take_one_distance_or_the_gammas(mixed_pair: OfflineResult) -> None:
    """Gammas a: g, b: g give the single distance 2 g bit for bit; both or neither: refused."""
    pieces = mixed_pair.pieces
    gamma = mixed_pair.scenario.gamma_of('a')
    assert pair_safety_distance(gamma, gamma) == 2.0 * gamma
    assert (fleet_windows(pieces, gammas={'a': gamma, 'b': gamma})
            == fleet_windows(pieces, 2.0 * gamma))
    for arguments in ({}, {'safety_distance': 1.0, 'gammas': {'a': 0.5, 'b': 0.5}}):
        with pytest.raises(InputError, match='either one safety distance'):
            fleet_windows(pieces, **arguments)
    with pytest.raises(InputError, match='expected a gamma for every robot') as info:
        fleet_windows(pieces, gammas={'a': gamma})
    assert info.value.robot == 'b'


def test_a_type_s_refusal_names_the_type(monkeypatch: pytest.MonkeyPatch,
                                         paper_tube: Tube) -> None:
    """A type's tube refused (here by a level cap below its departure level) names it."""
    low_cap = Tube(model=paper_tube.model, gain=paper_tube.gain,
                   shape_matrix=paper_tube.shape_matrix, contraction=paper_tube.contraction,
                   level_max=1.0, objective=paper_tube.objective)
    monkeypatch.setattr(pipeline, 'synthesize_tube',
                        lambda view, **kwargs: low_cap if view.geometry.footprint_width == 0.7
                        else paper_tube)
    scenario = small_mixed([{'name': 'a', 'type': 'paper', 'waypoints_m': ROUTE_A},
                            {'name': 'b', 'type': 'large', 'waypoints_m': ROUTE_B}])
    with pytest.raises(InputError) as info:
        run_offline(scenario, nonlinear_check='off')
    assert info.value.key == 'robot_types.large.tube.corner_level_max'
    assert info.value.robot == 'b'


# --------------------------------------------------------------------------- brute force

def test_brute_force_offsets_outside_the_windows_keep_gamma_i_plus_gamma_j(
        mixed_pair: OfflineResult) -> None:
    """Every grid offset outside the windows clears the pair's distance; inside conflict."""
    scenario = mixed_pair.scenario
    safety = scenario.safety_distance('a', 'b')
    assert safety == pytest.approx(math.hypot(0.25, 0.35) + math.hypot(0.35, 0.45))
    windows = mixed_pair.exact_windows[('a', 'b')]
    assert windows
    pieces_a, pieces_b = mixed_pair.pieces['a'], mixed_pair.pieces['b']
    reach = (mixed_pair.trajectories['a'].duration + mixed_pair.trajectories['b'].duration
             + 5.0)
    # A sample pair (t_a, t_b) at one instant has the offset t_a - t_b = start_b - start_a,
    # the windows' convention.
    smallest = grid_separation(pieces_a, pieces_b, safety, reach, GRID_STEP)
    checked = conflicts = 0
    for k, value in sorted(smallest.items()):
        offset = k * GRID_STEP
        if abs(offset) > reach - 5.0:
            continue    # the time grid does not cover both motions at this offset
        if inside(windows, offset):
            conflicts += value <= safety
            continue
        checked += 1
        assert value > safety, (f'offset {offset:.3f} s is outside {windows} but the sets '
                                f'are {value:.6f} m apart, below {safety:.6f} m')
    assert checked > 500 and conflicts > 100
    for lo, hi in windows:
        for k in range(math.ceil((lo + GRID_STEP) / GRID_STEP),
                       math.floor((hi - GRID_STEP) / GRID_STEP) + 1):
            assert smallest[k] <= safety, f'offset {k * GRID_STEP:.3f} s in {(lo, hi)}'
    # With 2 gamma of the paper robot instead, some offsets outside would be taken as safe
    # although the larger footprint would touch: the distance matters.
    paper_only = 2.0 * scenario.gamma_of('a')
    assert any(paper_only < value <= safety for k, value in smallest.items()
               if not inside(pair_windows(pieces_a, pieces_b, paper_only), k * GRID_STEP))


def closest_outside(pieces_a: list[Any], pieces_b: list[Any], low: float, high: float,
                    horizon: float, seed: int) -> tuple[float, float, float]:
    """
    Search the closest approach of the tube sets for offsets ``start_b - start_a`` in a band.

    Differential evolution over (offset, time of a), then Nelder-Mead from the best points
    of a coarse grid; returns (separation, offset, time).
    """
    def objective(x: np.ndarray) -> float:
        offset, t_a = float(x[0]), float(x[1])
        return tube_separation(pieces_a, pieces_b, t_a, t_a - offset)

    bounds = [(low, high), (-1.0, horizon + 1.0)]
    result = differential_evolution(objective, bounds, seed=seed, tol=1e-12, maxiter=120,
                                    popsize=15, polish=True)
    best = (float(result.fun), float(result.x[0]), float(result.x[1]))
    grid = [(objective(np.array([offset, t])), offset, t)
            for offset in np.linspace(low, high, 5) for t in np.arange(0.0, horizon, 0.5)]
    for _, offset, t in sorted(grid)[:6]:
        local = minimize(objective, np.array([offset, t]), method='Nelder-Mead',
                         bounds=bounds, options={'xatol': 1e-10, 'fatol': 1e-12,
                                                 'maxiter': 4000})
        if local.fun < best[0]:
            best = (float(local.fun), float(local.x[0]), float(local.x[1]))
    return best


def test_adversarial_closest_approach_at_the_window_edges(mixed_pair: OfflineResult) -> None:
    """Just outside each window end the sets come to gamma_i + gamma_j, never closer."""
    scenario = mixed_pair.scenario
    safety = scenario.safety_distance('a', 'b')
    windows = mixed_pair.exact_windows[('a', 'b')]
    pieces_a, pieces_b = mixed_pair.pieces['a'], mixed_pair.pieces['b']
    horizon = (mixed_pair.trajectories['a'].duration
               + mixed_pair.trajectories['b'].duration)
    edges = [(lo - 2.0, lo) for lo, _ in windows] + [(hi, hi + 2.0) for _, hi in windows]
    for seed, (low, high) in enumerate(edges):
        assert not any(inside(windows, offset) for offset in np.linspace(low, high, 41))
        distance, offset, t_a = closest_outside(pieces_a, pieces_b, low, high,
                                                horizon + abs(high), seed)
        assert distance >= safety - EDGE_ACCURACY_M, (
            f'offset {offset:.6f} s, t_a {t_a:.3f} s: {distance:.9f} m < {safety:.9f} m')
        # The window is tight: at its end the sets touch (to the SOCPs' accuracy).
        assert distance <= safety + 1e-4, (low, high, distance)


# --------------------------------------------------------------------------- delays file

def test_mixed_delays_file_round_trips_with_per_robot_access(
        no_synthesis: list[Scenario], tmp_path: Path) -> None:
    """Each robot's tube, gamma and levels, and the pair distance, survive the file."""
    scenario = load_scenario(MIXED_EXAMPLE)
    result = run_offline(scenario, nonlinear_check='off')
    data = result.delays_data()
    path = tmp_path / 'mixed_delays.yaml'
    write_delays(path, data)
    loaded = load_delays(path)
    parameters = yaml.safe_load(path.read_text())['/**']['ros__parameters']
    assert parameters['robot_type'] == {'robot1': 'paper', 'robot2': 'large',
                                        'robot3': 'paper', 'robot4': 'large'}
    assert set(parameters['robot_types']) == {'paper', 'large'}
    for key in ('gamma', 'safety_distance', 'tube', 'limits', 'nominal_speed'):
        assert key not in parameters
    assert loaded.mixed and loaded.robots == scenario.robot_names
    for robot in scenario.robot_names:
        view = scenario.robot_type_of(robot)
        assert loaded.type_of(robot) == scenario.robot_type_name(robot)
        assert loaded.gamma_of(robot) == view.gamma
        np.testing.assert_array_equal(loaded.tube_of(robot).gain, result.tube_of(robot).gain)
        np.testing.assert_array_equal(loaded.levels_of(robot), result.levels[robot])
        one = loaded.for_robot(robot)
        assert not one.mixed and one.gamma == view.gamma
        assert one.safety_distance == 2.0 * view.gamma
        assert one.speed_max == view.limits.speed_max
        assert one.tube.margin == pipeline.intersample_margin(view)
        for other in scenario.robot_names:
            if other != robot:
                assert (loaded.pair_safety_distance(robot, other)
                        == scenario.safety_distance(robot, other))
                assert loaded.pair_windows(robot, other) == data.pair_windows(robot, other)
    for name in ('gamma', 'safety_distance', 'tube', 'nominal_speed', 'error_box'):
        with pytest.raises(MixedFleetError, match='DelaysData.for_robot'):
            getattr(loaded, name)
    assert delays_to_parameters(loaded) == delays_to_parameters(data)


def test_single_type_delays_data_answers_the_per_robot_accessors() -> None:
    """The shipped file: one type '' whose tube, gamma and distance every robot shares."""
    data = load_delays(PAPER_DELAYS)
    assert not data.mixed and data.for_robot('robot2') is data
    assert data.type_of('robot1') == '' and data.type_data('').gamma == data.gamma
    assert data.tube_of('robot3') is data.tube and data.gamma_of('robot3') == data.gamma
    assert data.pair_safety_distance('robot1', 'robot2') == data.safety_distance
    with pytest.raises(KeyError):
        data.pair_safety_distance('robot1', 'nobody')


@pytest.fixture(scope='module')
def mixed_parameters(paper_tube: Tube) -> dict[str, Any]:
    """Return the ros__parameters of a small mixed fleet's delays file (the paper tube)."""
    monkeypatch = pytest.MonkeyPatch()
    monkeypatch.setattr(pipeline, 'synthesize_tube', lambda view, **kwargs: paper_tube)
    try:
        scenario = small_mixed([{'name': 'a', 'type': 'paper', 'waypoints_m': ROUTE_A},
                                {'name': 'b', 'type': 'large', 'waypoints_m': ROUTE_B}])
        result = run_offline(scenario, nonlinear_check='off')
    finally:
        monkeypatch.undo()
    return delays_to_parameters(result.delays_data())


def refused(parameters: dict[str, Any], key: str, *expected: str) -> InputError:
    """Check that parse_delays refuses ``parameters`` at ``key`` with the fragments."""
    with pytest.raises(InputError) as info:
        parse_delays(parameters, file='mixed.yaml')
    message = str(info.value)
    assert info.value.key == key, message
    assert message.startswith(f"mixed.yaml, key '{key}'") and '\n' not in message
    for fragment in expected:
        assert fragment in message, message
    return info.value


def test_mixed_file_refuses_a_top_level_type_key(mixed_parameters: dict[str, Any]) -> None:
    changed = copy.deepcopy(mixed_parameters)
    changed['gamma'] = 0.43
    refused(changed, 'gamma', 'given with robot_types', 'robot_types.<type>.gamma')


def test_mixed_file_refuses_a_robot_without_type(mixed_parameters: dict[str, Any]) -> None:
    changed = copy.deepcopy(mixed_parameters)
    del changed['robot_type']['b']
    error = refused(changed, 'robot_type.b', 'missing robot type: expected one of paper, '
                    'large')
    assert error.robot == 'b'


def test_mixed_file_refuses_an_unknown_type(mixed_parameters: dict[str, Any]) -> None:
    changed = copy.deepcopy(mixed_parameters)
    changed['robot_type']['a'] = 'huge'
    error = refused(changed, 'robot_type.a', "unknown robot type 'huge': expected one of "
                    'paper, large')
    assert error.robot == 'a'


def test_mixed_file_checks_a_type_section_at_its_path(
        mixed_parameters: dict[str, Any]) -> None:
    changed = copy.deepcopy(mixed_parameters)
    changed['robot_types']['large']['tube']['lambda'] = 1.5
    refused(changed, 'robot_types.large.tube.lambda', 'expected a contraction rate < 1')
    changed = copy.deepcopy(mixed_parameters)
    changed['robot_types']['large']['limits']['speed_max'] = 0.1
    refused(changed, 'robot_types.large.nominal_speed', 'strictly between')


def test_mixed_file_checks_a_robot_against_its_own_type(
        mixed_parameters: dict[str, Any]) -> None:
    """Robot b's levels are held to the large type's cap, and robot a's to the paper type's."""
    changed = copy.deepcopy(mixed_parameters)
    changed['robot_types']['large']['tube']['corner_level_max'] = 1.0
    error = refused(changed, 'tube_levels.b', 'robot_types.large.tube.corner_level_max = 1')
    assert error.robot == 'b'
    changed = copy.deepcopy(mixed_parameters)
    changed['robot_types']['paper']['tube']['corner_level_max'] = 1.0
    assert refused(changed, 'tube_levels.a').robot == 'a'


def test_mixed_file_reads_rclpy_dotted_names(mixed_parameters: dict[str, Any]) -> None:
    """The flat names a node sees (robot_types.large.tube.K, robot_type.a) parse the same."""
    def flatten(value: Any, prefix: str = '') -> dict[str, Any]:
        if isinstance(value, dict) and prefix.split('.')[0] != 'windows':
            out: dict[str, Any] = {}
            for key, item in value.items():
                out.update(flatten(item, f'{prefix}.{key}' if prefix else key))
            return out
        return {prefix: value}

    flat = flatten(mixed_parameters)
    assert 'robot_types.large.tube.K' in flat and flat['robot_type.b'] == 'large'
    assert (delays_to_parameters(parse_delays(flat))
            == delays_to_parameters(parse_delays(mixed_parameters)))


# --------------------------------------------------------------------------- paper file

def test_single_type_scenario_gives_the_shipped_file_byte_for_byte(
        monkeypatch: pytest.MonkeyPatch, paper_tube: Tube, tmp_path: Path) -> None:
    """``offline`` on config/paper_scenario.yaml writes config/paper_delays.yaml's bytes."""
    # The shipped tube instead of a synthesis, no nonlinear search (its verdicts are not in
    # the file), and the command line the file records (the paths are in its header).
    monkeypatch.setattr(pipeline, 'synthesize_tube', lambda view, **kwargs: paper_tube)
    monkeypatch.setattr(pipeline, 'adversarial_check', lambda *args, **kwargs: [])
    (tmp_path / 'config').mkdir()
    shutil.copy(PAPER_SCENARIO, tmp_path / 'config')
    monkeypatch.chdir(tmp_path)
    status = offline_tool.main(['config/paper_scenario.yaml', '-o', 'config/paper_delays.yaml',
                                '--nonlinear-check', 'warn', '--no-cache', '--quiet'])
    assert status == 0
    written = (tmp_path / 'config' / 'paper_delays.yaml').read_bytes()
    assert written == PAPER_DELAYS.read_bytes()


def test_pool_gives_the_same_mixed_windows(mixed_pair: OfflineResult) -> None:
    """Two worker processes, each pair at its own distance: the windows of one process."""
    gammas = {name: mixed_pair.scenario.gamma_of(name) for name in mixed_pair.pieces}
    pieces = dict(mixed_pair.pieces)
    pieces['c'] = [dataclasses.replace(piece, start=piece.start + [0.0, 1.5],
                                       end=piece.end + [0.0, 1.5])
                   for piece in mixed_pair.pieces['b']]
    gammas['c'] = gammas['b']
    one = fleet_windows(pieces, gammas=gammas)
    assert fleet_windows(pieces, gammas=gammas, jobs=2) == one
    assert one[('a', 'b')] == mixed_pair.exact_windows[('a', 'b')]


def test_a_mixed_scenario_pickles_and_copies_still_refusing() -> None:
    """Worker processes and copies keep the per-type marker: no field answers for one type."""
    scenario = load_scenario(MIXED_EXAMPLE)
    for twin in (pickle.loads(pickle.dumps(scenario)), copy.deepcopy(scenario)):
        with pytest.raises(MixedFleetError):
            twin.nominal_speed
        assert twin.gamma_of('robot2') == scenario.gamma_of('robot2')


# --------------------------------------------------------------------------- route mode

def test_route_mode_gives_each_robot_its_type_from_a_mixed_tube_file(
        no_synthesis: list[Scenario], tmp_path: Path) -> None:
    """load_robot_types and RouteCertifier: each robot's own type, pairs at gamma_i + gamma_j."""
    scenario = load_scenario(MIXED_EXAMPLE)
    path = tmp_path / 'mixed_delays.yaml'
    write_delays(path, run_offline(scenario, nonlinear_check='off').delays_data())
    data, types = load_robot_types(str(path), str(MIXED_EXAMPLE), ['robot1', 'robot2'])
    assert data.mixed and set(types) == {'robot1', 'robot2'}
    assert types['robot1'].gamma == pytest.approx(scenario.gamma_of('robot1'))
    assert types['robot2'].gamma == pytest.approx(scenario.gamma_of('robot2'))
    assert types['robot2'].gamma > types['robot1'].gamma
    with pytest.raises(InputError, match="robot 'robot9'.*robot not listed in this mixed"):
        load_robot_types(str(path), str(MIXED_EXAMPLE), ['robot9'])
    with pytest.raises(InputError, match="key 'robot_types': a mixed fleet's file"):
        load_robot_type(str(path), str(MIXED_EXAMPLE))
    view, large = load_robot_type(str(path), str(MIXED_EXAMPLE), 'robot2')
    assert not view.mixed and view.gamma == large.gamma
    # The certifier certifies each route with its robot's type: robot2 (large) against a
    # grant of robot1 (paper) gets the windows of certify_route at gamma_1 + gamma_2.
    certifier = RouteCertifier(types, data.departure_tolerance)
    first = certify_route('robot1', ROUTE_A, types['robot1'], 0.0, [], data.departure_tolerance)
    direct = certify_route('robot2', ROUTE_B, types['robot2'], 0.0, [first.grant()],
                           data.departure_tolerance)
    assert certifier.tube_of('robot2') is types['robot2']
    assert direct.windows['robot1'] == certify_route(
        'robot2', ROUTE_B, types['robot2'], 0.0,
        [route_grant('robot1', ROUTE_A, types['robot1'], first.start_time)],
        data.departure_tolerance).windows['robot1']
    small_only = certify_route('robot2', ROUTE_B, types['robot1'], 0.0, [first.grant()],
                               data.departure_tolerance)
    assert _total(direct.windows['robot1']) > _total(small_only.windows['robot1'])
    with pytest.raises(InputError, match="robot 'robot5'.*no robot type"):
        certifier.tube_of('robot5')


def _total(windows: list[tuple[float, float]]) -> float:
    """Return the total length of a list of windows, s."""
    return float(sum(high - low for low, high in windows))
