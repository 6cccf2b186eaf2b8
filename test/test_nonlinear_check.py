"""
Tests of the adversarial check on the exact nonlinear one-period step (paper eqs. 1-7).

The step is cross-checked against an independent RK4 integration of the error ODE and
against the simulator (:class:`skidsync_ros.core.sim.physics.FleetSimulator`, the same slip grid
and newest-command-wins delays); the search is checked to find the counterexample of
issue 10 on the tube that was certified for the linearised model only (kept as a fixture,
``test/regressions/tube_linear_certificate_96c5a40.yaml``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from skidsync_ros.core.common.model import build_error_model
from skidsync_ros.core.offline.nonlinear_check import (adversarial_check, main as nonlinear_main,
                                                       nonlinear_step, PlantBounds, rk4_step,
                                                       tube_bounds)
from skidsync_ros.core.sim.physics import applied_velocity, FleetSimulator, integrate_arc
from skidsync_ros.core.io.scenario import parse_scenario
from skidsync_ros.core.common.trajectory import TimedTrajectory
from skidsync_ros.core.offline.tube import Tube
from skidsync_ros.core.offline.verification import exact_step
from support.fixtures import small_scenario

FIXTURE = Path(__file__).parent / 'regressions' / 'tube_linear_certificate_96c5a40.yaml'

#: The state of issue 10: on level 1 of the fixture tube, heading 0, w_D = 0.
ISSUE_STATE = np.array([-0.025792, 0.009224, -0.284891, 0.038056, 0.240912, 0.058555,
                        0.214815, 0.0794, 0.187906, 0.100941, 0.159572])


def linear_only_tube() -> Tube:
    """Return the tube of config/paper_delays.yaml before the nonlinear certificate."""
    data = yaml.safe_load(FIXTURE.read_text())
    model = build_error_model(data['sampling_time_s'], data['nominal_speed_mps'],
                              data['track_gauge_m'], data['max_delay_s'], data['slip_band'],
                              tuple(data['input_noise']),
                              turn_rate=data['max_turn_rate_rad_s'])
    return Tube(model=model, gain=np.array(data['gain']),
                shape_matrix=np.array(data['shape_matrix']),
                contraction=float(data['contraction']), level_max=float(data['level_max']),
                objective=0.0)


def constant_slip(cells: int, mu_right: float, mu_left: float) -> tuple[np.ndarray, np.ndarray]:
    """Slip cells all at one value, as (1, cells) arrays."""
    return np.full((1, cells), mu_right), np.full((1, cells), mu_left)


def test_issue_case_breaks_the_linear_only_tube() -> None:
    """Issue 10's state: V+ = 1.00399 > 1 with the full delay and differential slip."""
    tube = linear_only_tube()
    bounds = tube_bounds(tube)
    assert tube.level(ISSUE_STATE) == pytest.approx(1.0, abs=1e-5)
    arrival = 0.4 - 0.1 * np.arange(5)
    command = tube.gain @ ISSUE_STATE
    right, left = constant_slip(bounds.slip_cells, 0.88, 1.12)
    nxt = nonlinear_step(bounds, ISSUE_STATE[None], command[None], arrival[None], right, left,
                         np.array([0.005]), np.array([0.0]))[0]
    assert tube.level(nxt) == pytest.approx(1.00399, abs=2e-5)
    # The linear step of the same realisation stays inside: the nonlinearity breaks it.
    linear = exact_step(tube.model, ISSUE_STATE, command, arrival, 1.12, 0.88)
    assert tube.level(linear) < 1.0


def test_search_breaks_the_linear_only_tube() -> None:
    """The adversarial search finds states above the promise at level 1 and at the cap."""
    tube = linear_only_tube()
    results = adversarial_check(tube, [1.0, tube.level_max], starts=6, seed=3,
                                iterations=120)
    for result in results:
        assert not result.holds, result.summary()
    assert results[0].worst > 1.004


@pytest.mark.parametrize('seed', range(4))
def test_step_matches_rk4(seed: int) -> None:
    """The exact-arc step equals an RK4 integration of the error ODE (constant slip)."""
    tube = linear_only_tube()
    bounds = tube_bounds(tube)
    rng = np.random.default_rng(seed)
    xi = rng.uniform(-0.3, 0.3, bounds.state_dim)
    command = rng.uniform(-0.2, 0.2, 2)
    arrival = rng.uniform(0.0, 0.4, 5) - 0.1 * np.arange(5)
    mu_right, mu_left = rng.uniform(0.75, 1.25, 2)
    rate = float(rng.uniform(-0.1, 0.1))
    right, left = constant_slip(bounds.slip_cells, mu_right, mu_left)
    fast = nonlinear_step(bounds, xi[None], command[None], arrival[None], right, left,
                          np.array([0.004]), np.array([rate]))[0]
    slow = rk4_step(bounds, xi, command, arrival, mu_right, mu_left, rate, substeps=400)
    np.testing.assert_allclose(fast, slow, atol=1e-10)


def test_step_tends_to_the_linear_step_for_small_errors() -> None:
    """For errors and commands scaled by s, the gap to the linear step shrinks like s^2."""
    tube = linear_only_tube()
    bounds = tube_bounds(tube)
    rng = np.random.default_rng(7)
    xi = rng.uniform(-1.0, 1.0, bounds.state_dim)
    command = rng.uniform(-1.0, 1.0, 2)
    arrival = rng.uniform(0.0, 0.4, 5) - 0.1 * np.arange(5)
    gaps = []
    for scale in (1e-2, 1e-3):
        right, left = constant_slip(bounds.slip_cells, 1.0, 1.0)
        exact = nonlinear_step(bounds, scale * xi[None], scale * command[None],
                               arrival[None], right, left, np.array([0.0]),
                               np.array([0.0]))[0]
        linear = exact_step(tube.model, scale * xi, scale * command, arrival, 1.0, 1.0)
        gaps.append(float(np.linalg.norm(exact - linear)))
    assert gaps[1] < 0.02 * gaps[0]


def test_step_follows_the_simulator() -> None:
    """Slip cells on the 10 ms grid and delayed commands: the step is what physics does."""
    tube = linear_only_tube()
    bounds = tube_bounds(tube)
    rng = np.random.default_rng(11)
    xi = rng.uniform(-0.2, 0.2, bounds.state_dim)
    command = rng.uniform(-0.1, 0.1, 2)
    arrival = rng.uniform(0.0, 0.4, 5) - 0.1 * np.arange(5)
    cells = bounds.slip_cells
    right = rng.uniform(0.88, 1.12, (1, cells))
    left = rng.uniform(0.88, 1.12, (1, cells))
    phase = 0.0037
    fast = nonlinear_step(bounds, xi[None], command[None], arrival[None], right, left,
                          np.array([phase]), np.array([0.0]))[0]
    # Reference: a plain loop over 1 microsecond steps (the simulator's arcs, eq. 5).
    inputs = [command] + [xi[3 + 2 * j:5 + 2 * j] for j in range(4)]
    x, y, theta = float(xi[0]), float(xi[1]), float(xi[2])
    steps = 100000
    h = bounds.sampling_time / steps
    for index in range(steps):
        t = (index + 0.5) * h
        arrived = [j for j in range(5) if arrival[j] <= t]
        du = inputs[min(arrived) if arrived else 4]
        cell = 0 if t < phase else min(cells - 1, int(math.floor((t - phase) / 0.01)) + 1)
        v, w = applied_velocity(0.2 + du[0], du[1], right[0, cell], left[0, cell], 0.45)
        x, y, theta = integrate_arc(x, y, theta, v, w, h)
    reference = np.array([x - 0.2 * bounds.sampling_time, y, theta])
    np.testing.assert_allclose(fast[:3], reference, atol=1e-6)


def test_command_line_reports_the_shipped_tube(capsys: pytest.CaptureFixture[str]) -> None:
    """``python -m skidsync_ros.core.offline.nonlinear_check``: a line per level, 1 if broken."""
    root = Path(__file__).resolve().parents[1]
    status = nonlinear_main([str(root / 'config' / 'paper_scenario.yaml'), '--delays',
                             str(root / 'config' / 'paper_delays.yaml'), '--levels', '1',
                             '--starts', '2'])
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(('holds', 'BROKEN'))
    assert status == (0 if lines[0].startswith('holds') else 1)


@pytest.mark.parametrize('slip_mode', ['random', 'extreme'])
def test_step_is_what_the_fleet_simulator_does(slip_mode: str) -> None:
    """
    One period of :class:`FleetSimulator` equals the step with the simulator's own slip cells.

    A robot is driven with random commands and random delays; at a sampling time t0 that
    is not on the 10 ms slip grid the state, the arrivals of the stored commands and the
    coefficients of every slip cell of the period are read off the simulator, and the
    step from them must land on the simulator's pose at t0 + Ts (straight reference along
    x at vD, heading 0).
    """
    environment = {'bounds_m': [[-5.0, -5.0], [20.0, 12.0]], 'slip_variation_period_s': 0.03,
                   'default_mu': 1.0, 'default_variation': 0.2, 'areas': []}
    data = small_scenario('one', [{'name': 'r', 'waypoints_m': [[0.0, 0.0], [10.0, 0.0]]}],
                          environment)
    data['control']['slip_band'] = 0.2
    scenario = parse_scenario(data, file='one.yaml')
    trajectory = TimedTrajectory.from_waypoints(np.array([[0.0, 0.0], [10.0, 0.0]]), 0.2)
    sim = FleetSimulator(scenario, {'r': trajectory}, seed=7, slip_mode=slip_mode,
                         initial_error=False)
    ts, nbar = 0.1, 2
    rng = np.random.default_rng(3)
    t0 = 2.0037
    sent = {}
    for k in range(-12, 1):
        t = t0 + k * ts
        sim.step_to(t)
        du = rng.uniform(-0.1, 0.1, 2)
        sent[k] = (du, sim.command('r', 0.2 + du[0], du[1]) - t0)
        if k == 0:
            pose = sim.true_pose('r')
    sim.step_to(t0 + ts)
    after = sim.true_pose('r')
    bounds = PlantBounds(sampling_time=ts, speed=0.2, track_gauge=0.45, delay_steps=nbar,
                         max_delay=0.2, slip_band=0.2, noise=(0.0, 0.0), turn_rate=0.0)
    reference = np.array([0.2 * (t0 - 1.0), 0.0])
    xi = np.concatenate([pose[:2] - reference, [pose[2]], sent[-1][0], sent[-2][0]])
    arrival = np.array([sent[-j][1] for j in range(nbar + 1)])
    first = math.ceil(t0 / 0.01 - 1e-9)
    cells = [first - 1 + i for i in range(bounds.slip_cells)]
    right = np.array([[sim.field.coefficients(0.0, 0.0, c * 0.01)[0] for c in cells]])
    left = np.array([[sim.field.coefficients(0.0, 0.0, c * 0.01)[1] for c in cells]])
    nxt = nonlinear_step(bounds, xi[None], sent[0][0][None], arrival[None], right, left,
                         np.array([first * 0.01 - t0]), np.array([0.0]))[0]
    expected = after[:2] - (reference + [0.2 * ts, 0.0])
    np.testing.assert_allclose(nxt[:2], expected, atol=1e-9)
    assert nxt[2] == pytest.approx(after[2], abs=1e-9)
    assert np.ptp(right) > 0.0 or np.ptp(left) > 0.0, 'the slip changed within the period'


def test_search_beats_brute_force_sampling() -> None:
    """The L-BFGS-B maximum is at least the best of 4000 seeded random realisations (0.895)."""
    tube = linear_only_tube()
    bounds = tube_bounds(tube)
    rng = np.random.default_rng(21)
    count = 4000
    z = rng.standard_normal((count, bounds.state_dim))
    values, vectors = np.linalg.eigh(tube.shape_matrix)
    root_inv = vectors @ np.diag(1.0 / np.sqrt(values)) @ vectors.T
    xi = (z / np.linalg.norm(z, axis=1, keepdims=True)) @ root_inv
    extreme = rng.random((count, 1)) < 0.5

    def pick(low: float, high: float, shape: tuple[int, ...]) -> np.ndarray:
        """Uniform draws, or the box ends for the extreme half of the rows."""
        uniform = rng.uniform(low, high, shape)
        ends = np.where(rng.random(shape) < 0.5, low, high)
        return np.where(extreme, ends, uniform)
    noise = np.asarray(bounds.noise)
    command = xi @ tube.gain.T + pick(-1.0, 1.0, (count, 2)) * noise
    taus = pick(0.0, bounds.max_delay, (count, bounds.delay_steps + 1))
    arrival = taus - bounds.sampling_time * np.arange(bounds.delay_steps + 1)
    beta = bounds.slip_band
    right = pick(1.0 - beta, 1.0 + beta, (count, bounds.slip_cells))
    left = pick(1.0 - beta, 1.0 + beta, (count, bounds.slip_cells))
    rate = pick(-bounds.turn_rate, bounds.turn_rate, (count, 1))[:, 0]
    nxt = nonlinear_step(bounds, xi, command, arrival, right, left,
                         rng.uniform(0.0, bounds.slip_step, count), rate)
    sampled = float(np.max(np.einsum('bi,ij,bj->b', nxt, tube.shape_matrix, nxt)))
    (searched,) = adversarial_check(tube, [1.0], starts=6, seed=5, iterations=120)
    assert searched.worst >= sampled, (searched.worst, sampled)
    assert searched.worst > 1.0, searched.summary()


def test_levels_in_two_processes_give_the_same_verdicts() -> None:
    """``jobs=2`` searches the levels in a pool: the same worst cases as in one process."""
    tube = linear_only_tube()
    levels = [1.0, tube.level_max]
    serial = adversarial_check(tube, levels, starts=2, seed=4, iterations=20)
    pooled = adversarial_check(tube, levels, starts=2, seed=4, iterations=20, jobs=2)
    assert [r.worst for r in serial] == [r.worst for r in pooled]
    assert [r.holds for r in serial] == [r.holds for r in pooled]
