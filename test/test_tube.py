"""
Tests of the robust tube (paper eqs. 9-15, paper-notes 2) on a small, fast scenario.

The scenario (two robots, one corner, Nbar = 2, slip +-10 %, two lambdas) synthesises in a
few seconds. The tube is checked against its own claims without trusting the solver: the
exact projection (support functions), the LMI matrix assembled in numpy, sampled and
worst-case one-period invariance with the exact dynamics, the boxes, the departure set
and the contracting level profile.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from pathlib import Path
import threading

import cvxpy as cp
import numpy as np
import pytest
from scipy.optimize import minimize
import yaml

from skidsync_ros.core.online.control import saturate
from skidsync_ros.core.common.errors import SynthesisError
from skidsync_ros.core.common.model import build_error_model
from skidsync_ros.core.offline.pipeline import filleted_waypoints
from skidsync_ros.core.io.scenario import load_scenario, parse_scenario, RobotGeometry, Scenario
from skidsync_ros.core.common.trajectory import TimedTrajectory
from skidsync_ros.core.offline import tube as tube_module
from skidsync_ros.core.offline.tube import (curvature_injection, departure_level, departure_states,
                                            initial_corner_states, level_profile,
                                            noise_input_bound, synthesize_tube, Tube,
                                            TubeSynthesizer)
from skidsync_ros.core.offline.verification import (ellipsoid_surface_samples, exact_step,
                                                    lmi_certificate, noise_map, random_arrivals,
                                                    sampled_invariance_check,
                                                    worst_case_invariance_check)
from support.fixtures import small_scenario

SMALL = small_scenario('small_test', [
    {'name': 'a', 'waypoints_m': [[1.0, 2.0], [10.0, 2.0], [10.0, 10.0]]},
    {'name': 'b', 'waypoints_m': [[6.0, 8.0], [6.0, 1.0]]}])


def small_scenario(directory: Path, **changes: dict) -> Scenario:
    """Write the small scenario (with section updates) to a file and load it."""
    data = {key: (dict(value) if isinstance(value, dict) else value)
            for key, value in SMALL.items()}
    for section, update in changes.items():
        data[section].update(update)
    path = directory / 'scenario.yaml'
    path.write_text(yaml.safe_dump(data))
    return load_scenario(path)


@pytest.fixture(scope='module')
def scenario(tmp_path_factory: pytest.TempPathFactory) -> Scenario:
    """Load the small scenario from a file."""
    return small_scenario(tmp_path_factory.mktemp('tube'))


@pytest.fixture(scope='module')
def tube(scenario: Scenario) -> Tube:
    """Synthesise the tube of the small scenario (a few seconds)."""
    return synthesize_tube(scenario)


def test_fixture_is_what_the_tests_assume(tube: Tube) -> None:
    """Nbar = 2, slip and curvature present, a certificate from the solver."""
    assert tube.model.delay_steps == 2
    assert tube.model.slip_band == 0.1
    assert tube.model.turn_rate == pytest.approx(math.radians(6.0))
    assert tube.certificate is not None
    assert min(tube.model.input_noise) > 0.0


# --------------------------------------------------------------------------- projection

def test_projection_is_the_shadow_of_the_ellipsoid(tube: Tube) -> None:
    """The support function of Gamma_0's (ex, ey) shadow is ``sqrt(c' E Q E' c)``."""
    q = tube.q_matrix
    np.testing.assert_allclose(tube.xy_shape, q[:2, :2], rtol=1e-14)
    p = tube.shape_matrix
    n = p.shape[0]
    rng = np.random.default_rng(4)
    points = ellipsoid_surface_samples(p, 1.0, 4000, rng)
    np.testing.assert_allclose(np.einsum('ij,jk,ik->i', points, p, points), 1.0, rtol=1e-10)
    for angle in np.linspace(0.0, math.pi, 7):
        c = np.array([math.cos(angle), math.sin(angle)])
        support = math.sqrt(c @ tube.xy_shape @ c)
        # Sampling never exceeds it.
        assert (points[:, :2] @ c).max() <= support * (1.0 + 1e-12)
        # The analytic maximiser lies on the boundary and attains it.
        e_c = np.concatenate([c, np.zeros(n - 2)])
        best = q @ e_c / math.sqrt(e_c @ q @ e_c)
        assert best @ p @ best == pytest.approx(1.0, rel=1e-10)
        assert best[:2] @ c == pytest.approx(support, rel=1e-10)
        # A generic optimiser, started elsewhere, finds the same maximum.
        found = minimize(lambda x: -(x[:2] @ c), points[0], method='SLSQP',
                         constraints=[{'type': 'ineq', 'fun': lambda x: 1.0 - x @ p @ x}],
                         options={'ftol': 1e-12, 'maxiter': 500})
        assert -found.fun == pytest.approx(support, rel=1e-5)


def test_slice_of_p_is_strictly_smaller_than_the_shadow(tube: Tube) -> None:
    """``inv(P[:2, :2])`` (the slice) misses part of the shadow: the unsafe choice."""
    p = tube.shape_matrix
    q = tube.q_matrix
    slice_shape = np.linalg.inv(p[:2, :2])
    shadow = tube.xy_shape
    # The shadow contains the slice (Schur complement) ...
    assert np.linalg.eigvalsh(shadow - slice_shape).min() >= -1e-12 * np.abs(shadow).max()
    # ... strictly: there is a direction where the slice is narrower, and the shadow's
    # extreme point in that direction lies outside the slice.
    values, vectors = np.linalg.eigh(shadow - slice_shape)
    c = vectors[:, -1]
    assert math.sqrt(c @ slice_shape @ c) < 0.99 * math.sqrt(c @ shadow @ c)
    e_c = np.concatenate([c, np.zeros(p.shape[0] - 2)])
    best = q @ e_c / math.sqrt(e_c @ q @ e_c)
    assert best @ p @ best == pytest.approx(1.0, rel=1e-10)
    assert best[:2] @ p[:2, :2] @ best[:2] > 1.0 + 1e-3


# --------------------------------------------------------------------------- invariance

def test_lmi_certificate_holds_at_the_solution(tube: Tube) -> None:
    """The LMI matrix, assembled in numpy, is PSD at the solution (solver tolerance)."""
    report = lmi_certificate(tube)
    # Clarabel's default tolerances are 1e-8 relative.
    assert report.min_eigenvalue >= -1e-8 * report.scale
    assert report.multiplier_sum <= 1.0 + 1e-8
    assert report.min_scaling_eigenvalue >= -1e-8 * report.scale
    assert report.holds(1e-8)


@pytest.mark.parametrize('level', [1.0, 3.0])
@pytest.mark.parametrize('curved', [False, True])
def test_sampled_invariance(tube: Tube, scenario: Scenario, level: float,
                            curved: bool) -> None:
    """Sampled one-period transitions keep ``xi+' P xi+ <= lam c + 1 - lam``."""
    control = scenario.control
    turn_rate = tube.model.turn_rate if curved else 0.0
    report = sampled_invariance_check(tube, 600, seed=17, level=level,
                                      noise_xy=control.noise_xy,
                                      noise_theta=control.noise_theta, turn_rate=turn_rate,
                                      max_delay=control.max_delay)
    assert report.noise_covered
    assert report.max_next_level <= report.promise + 1e-6, report.summary()
    assert report.max_next_level <= level + 1e-6
    # The samples came close to the boundary they started on (the check has teeth).
    assert report.max_next_level > 0.5 * level


@pytest.mark.parametrize('curved', [False, True])
def test_worst_case_invariance(tube: Tube, scenario: Scenario, curved: bool) -> None:
    """Exact worst case over the level set, slip and noise vertices, sampled delays."""
    turn_rate = tube.model.turn_rate if curved else 0.0
    report = worst_case_invariance_check(tube, 40, seed=5, level=1.0, turn_rate=turn_rate,
                                         max_delay=scenario.control.max_delay)
    assert report.max_next_level <= report.promise + 1e-6
    assert report.max_linear_gain <= tube.contraction + 1e-6


def test_broken_tubes_fail_the_checks(tube: Tube, scenario: Scenario) -> None:
    """A shrunken ellipsoid or a perturbed gain fails the sampled check and the LMI."""
    control = scenario.control
    options = dict(noise_xy=control.noise_xy, noise_theta=control.noise_theta,
                   max_delay=control.max_delay)
    shrunk = dataclasses.replace(tube, shape_matrix=16.0 * tube.shape_matrix)
    report = sampled_invariance_check(shrunk, 600, seed=17, **options)
    assert report.max_next_level > report.promise
    rng = np.random.default_rng(2)
    detuned = dataclasses.replace(
        tube, gain=tube.gain + 0.5 * np.abs(tube.gain).max() * rng.standard_normal(
            tube.gain.shape))
    report = sampled_invariance_check(detuned, 600, seed=17, **options)
    assert report.max_next_level > report.promise
    certificate = lmi_certificate(detuned)
    assert certificate.min_eigenvalue < -1e-6 * certificate.scale
    assert not certificate.holds(1e-8)


def test_inaccurate_solutions_are_kept_only_with_a_valid_certificate(
        tube: Tube, scenario: Scenario, monkeypatch: pytest.MonkeyPatch) -> None:
    """An ``optimal_inaccurate`` solution passes only if its LMI checks numerically."""
    assert tube_module._certificate_holds(tube)
    rng = np.random.default_rng(2)
    detuned = dataclasses.replace(
        tube, gain=tube.gain + 0.5 * np.abs(tube.gain).max() * rng.standard_normal(
            tube.gain.shape))
    assert not tube_module._certificate_holds(detuned)
    model = tube.model
    synthesizer = TubeSynthesizer(model, list(scenario.limits.error_box),
                                  tube_module._input_box(scenario),
                                  initial_corner_states(model, scenario.initial_error),
                                  scenario.tube.corner_level_max,
                                  departure_states(model, scenario.initial_error))
    monkeypatch.setattr(cp.Problem, 'status', property(lambda self: cp.OPTIMAL_INACCURATE))
    kept = synthesizer.solve(tube.contraction)
    assert kept is not None and kept.certificate.status == cp.OPTIMAL_INACCURATE
    checked = []

    def failing(candidate: Tube) -> bool:
        checked.append(candidate)
        return False

    monkeypatch.setattr(tube_module, '_certificate_holds', failing)
    assert synthesizer.solve(tube.contraction) is None
    assert len(checked) == 1


# --------------------------------------------------------------------------- boxes

def test_boxes_hold_on_the_largest_level(tube: Tube, scenario: Scenario) -> None:
    """Table I error box and the input box hold on ``xi' P xi <= corner_level_max``."""
    level = tube.level_max
    assert level == scenario.tube.corner_level_max
    q = tube.q_matrix
    for axis, bound in enumerate(scenario.limits.error_box):
        assert math.sqrt(level * q[axis, axis]) <= bound * (1.0 + 1e-7)
    speed = scenario.nominal_speed
    limits = scenario.limits
    inputs = [min(speed - limits.speed_min, limits.speed_max - speed),
              limits.yaw_rate_max - scenario.tube.max_turn_rate]
    for row, bound in enumerate(inputs):
        k = tube.gain[row]
        assert math.sqrt(level * k @ q @ k) <= bound * (1.0 + 1e-7)
    # The same, by sampling the boundary of the level set.
    points = ellipsoid_surface_samples(tube.shape_matrix, level, 3000,
                                       np.random.default_rng(9))
    assert np.all(np.abs(points[:, :3]) <= np.asarray(scenario.limits.error_box) * 1.0000001)
    assert np.all(np.abs(points @ tube.gain.T) <= np.asarray(inputs) * 1.0000001)


def test_saturated_noisy_command_stays_in_the_noise_box(
        tube: Tube, scenario: Scenario) -> None:
    """
    Saturating ``K xi + nu`` with ``K xi`` in the box gives ``K xi + theta nu``.

    This is why the input box bounds K xi of the true state and not the noisy command
    (synthesize_tube docstring): the tracker's saturation keeps the applied command inside
    the noise box the LMIs assumed.
    """
    limits = scenario.limits
    speed = scenario.nominal_speed
    turn = scenario.tube.max_turn_rate
    bound = np.array(noise_input_bound(tube.gain, scenario.control.noise_xy,
                                       scenario.control.noise_theta))
    assert np.all(bound <= np.asarray(tube.model.input_noise) + 1e-15)
    points = ellipsoid_surface_samples(tube.shape_matrix, tube.level_max, 2000,
                                       np.random.default_rng(10))
    rng = np.random.default_rng(12)
    for xi in points:
        feed = turn * rng.uniform(-1.0, 1.0)
        nominal = tube.gain @ xi
        nu = bound * rng.choice([-1.0, 1.0], 2)
        v, w = saturate(speed + nominal[0] + nu[0], feed + nominal[1] + nu[1],
                        limits.speed_min, limits.speed_max, limits.yaw_rate_max)
        applied = np.array([v - speed, w - feed]) - nominal
        assert np.all(np.abs(applied) <= np.abs(nu) + 1e-12)
        assert np.all(applied * nu >= -1e-15)


# --------------------------------------------------------------------------- bounds

def test_infeasible_bound_is_named(tmp_path: Path) -> None:
    """A yaw-rate limit barely above the feed-forward turn rate names that bound."""
    scenario = small_scenario(tmp_path, limits={'yaw_rate_max_degps': 6.5})
    with pytest.raises(SynthesisError) as caught:
        synthesize_tube(scenario)
    assert caught.value.key == 'limits.yaw_rate_max_degps'
    assert 'limits.yaw_rate_max_degps' in str(caught.value)
    assert str(tmp_path / 'scenario.yaml') in str(caught.value)


def test_turn_rate_above_the_yaw_limit_is_named(tmp_path: Path) -> None:
    """Feed-forward turn rate at the yaw-rate limit: no feedback left."""
    scenario = small_scenario(tmp_path, tube={'max_turn_rate_degps': 35.0})
    with pytest.raises(SynthesisError) as caught:
        synthesize_tube(scenario)
    assert caught.value.key == 'tube.max_turn_rate_degps'


def test_paper_gamma() -> None:
    """Eq. 33 for the paper's 0.50 x 0.70 m footprint: gamma = 0.4301 m, 2 gamma = 0.86 m."""
    geometry = RobotGeometry(0.50, 0.70, 0.45, 0.08)
    assert round(geometry.gamma, 4) == 0.4301
    assert round(2.0 * geometry.gamma, 2) == 0.86
    scenario = parse_scenario(SMALL)
    assert scenario.gamma == pytest.approx(math.sqrt(0.25 ** 2 + 0.35 ** 2), rel=1e-15)


# --------------------------------------------------------------------------- departure

def test_departure_states_lie_within_the_level_cap(tube: Tube, scenario: Scenario) -> None:
    """Every departure vertex has ``xi' P xi <= corner_level_max`` (synthesis constraint)."""
    states = departure_states(tube.model, scenario.initial_error)
    assert len(states) == 8
    for xi in states:
        assert tube.level(xi) <= tube.level_max
        for lag in range(1, tube.model.delay_steps + 1):
            np.testing.assert_array_equal(xi[tube.model.history_index(lag)],
                                          [-scenario.nominal_speed, 0.0])
    level = departure_level(tube, scenario.initial_error)
    assert 1.0 <= level <= tube.level_max
    assert level == pytest.approx(max(tube.level(xi) for xi in states))


def test_level_profile_contracts_and_bounds_the_closed_loop(
        tube: Tube, scenario: Scenario) -> None:
    """
    On a straight reference the level bound falls from departure towards 1.

    It also bounds the exact closed loop started at the worst departure vertex.
    """
    trajectory = TimedTrajectory.from_waypoints(np.array([[0.0, 0.0], [6.0, 0.0]]),
                                                scenario.nominal_speed)
    profile = level_profile(tube, trajectory, scenario.initial_error,
                            scenario.tube.level_excess_ratio)
    start = departure_level(tube, scenario.initial_error)
    assert profile[0, 1] >= start
    assert np.all(np.diff(profile[:, 1]) < 0.0)
    assert profile[-1, 1] - 1.0 < 0.25 * (start - 1.0)
    assert np.all(np.diff(profile[:, 0]) > 0.0)

    def bound_at(t: float) -> float:
        return float(profile[np.searchsorted(profile[:, 0], t + 1e-9, side='right') - 1, 1])

    # The contraction formula itself: V_k <= 1 + lam^k (c_0 - 1).
    ts = scenario.control.sampling_time
    for k in range(0, int(trajectory.duration / ts)):
        assert bound_at(k * ts) >= 1.0 + tube.contraction ** k * (start - 1.0) - 1e-12
    model = tube.model
    control = scenario.control
    worst = max(departure_states(model, scenario.initial_error), key=tube.level)
    beta = model.slip_band
    box = np.array([control.noise_xy, control.noise_xy, control.noise_theta])
    for seed in range(3):
        rng = np.random.default_rng(seed)
        xi = worst.copy()
        for k in range(int(trajectory.duration / ts)):
            assert tube.level(xi) <= bound_at(k * ts) + 1e-9
            noise = noise_map(box * rng.choice([-1.0, 1.0], 3), 0.0, model.state_dim)
            mu = 1.0 + beta * rng.choice([-1.0, 1.0], 2)
            arrival = random_arrivals(model, rng, control.max_delay, bool(k % 2))
            xi = exact_step(model, xi, tube.gain @ (xi + noise), arrival, mu[0], mu[1])


def test_level_profile_rises_after_a_corner_and_contracts_back(
        tube: Tube, scenario: Scenario) -> None:
    """A filleted 90 deg corner injects level where w_D changes; it contracts again."""
    plan = scenario.robots[0]
    dense = filleted_waypoints(scenario, plan.name, plan.waypoints)
    trajectory = TimedTrajectory.from_waypoints(dense, scenario.nominal_speed)
    profile = level_profile(tube, trajectory, scenario.initial_error,
                            scenario.tube.level_excess_ratio)
    arc_start = trajectory.times[1]
    before = profile[profile[:, 0] < arc_start - 5.0]
    during = profile[(profile[:, 0] >= arc_start - 1.0) & (profile[:, 0] <= arc_start + 2.0)]
    assert during[:, 1].max() > before[-1, 1]
    assert profile[:, 1].max() <= tube.level_max
    assert profile[-1, 1] < during[:, 1].max()


# --------------------------------------------------------------------------- corners

def test_curvature_injection_bounds_the_stale_feed_forward() -> None:
    """
    Regression: the stale feed-forward's speed term is ``beta G / 2 |dw_D|``.

    Commands in the channel carry the old w_D for tau_max; with eq. 5 the mismatch
    ``S [0, -dw]`` moves the error by ``int expm(A s) B S [0, -dw] ds``. Its P-norm must be
    below :func:`curvature_injection` for every slip in the band, also for a tube whose
    P weighs ex heavily (where the former ``beta G / 4`` bound was too small).
    """
    model = build_error_model(0.1, 0.2, 0.45, 0.4, 0.25, turn_rate=0.1, input_bound_v=0.2)
    n = model.state_dim
    p = np.diag([1.0e4, 1.0, 1.0] + [1.0] * (n - 3))
    synthetic = Tube(model=model, gain=np.zeros((2, n)), shape_matrix=p, contraction=0.9,
                     level_max=3.0, objective=0.0)
    tau = model.delay_steps * model.sampling_time
    change = 0.1
    bound = curvature_injection(synthetic, change)
    xi = np.zeros(n)
    largest = 0.0
    for mu_left in np.linspace(0.75, 1.25, 5):
        for mu_right in np.linspace(0.75, 1.25, 5):
            # Stale feed-forward for tau: the old command [0, +dw] relative to the new.
            steps = int(round(tau / model.sampling_time))
            state = xi.copy()
            for _ in range(steps):
                arrival = np.zeros(model.delay_steps + 1)
                state = exact_step(model, state, np.array([0.0, change]), arrival, mu_left,
                                   mu_right) - exact_step(model, np.zeros(n), np.zeros(2),
                                                          arrival, mu_left, mu_right)
                state[3:] = 0.0
            largest = max(largest, math.sqrt(state @ p @ state))
    assert largest <= bound
    assert largest > 0.5 * bound


# --------------------------------------------------------------------------- processes

def test_synthesis_in_two_processes_gives_the_same_tube(tube: Tube, scenario: Scenario) -> None:
    """``jobs=2`` solves each round's lambdas in a pool: the same K, P and lambda as one."""
    parallel = synthesize_tube(scenario, jobs=2)
    assert parallel.contraction == tube.contraction
    np.testing.assert_array_equal(parallel.gain, tube.gain)
    np.testing.assert_array_equal(parallel.shape_matrix, tube.shape_matrix)


def test_solve_lambdas_reports_every_lambda_in_grid_order(scenario: Scenario) -> None:
    """The pool path and the in-process path answer each lambda alike, in grid order."""
    arguments = _arguments(scenario)
    # 0.2: too fast a contraction (no tube; Clarabel stops on a numerical error); 0.96 feasible
    grid = [0.2, 0.96]
    lines: list[str] = []
    serial = tube_module.solve_lambdas(arguments, grid, None, 'a', lines.append, 'serial')
    context = tube_module.pool_context()
    with tube_module.ProcessPoolExecutor(2, mp_context=context) as pool:
        pooled = tube_module.solve_lambdas(arguments, grid, pool, 'b', lines.append, 'pool', 2)
    assert [t is None for t in serial] == [True, False]
    assert [t is None for t in pooled] == [True, False]
    np.testing.assert_array_equal(serial[1].gain, pooled[1].gain)
    assert [line for line in lines if 'solving' not in line] == [
        f'serial: lambda = 0.200: {tube_module.SOLVER_FAILED}',
        f'serial: lambda = 0.960: trace(Q_xy) = {serial[1].objective:.4f} m^2',
        f'pool: lambda = 0.200: {tube_module.SOLVER_FAILED}',
        f'pool: lambda = 0.960: trace(Q_xy) = {pooled[1].objective:.4f} m^2']


def test_a_solver_failure_is_not_reported_as_infeasible(
        scenario: Scenario, monkeypatch: pytest.MonkeyPatch) -> None:
    """
    Clarabel's NumericalError is no verdict: the outcome, the progress and the refusal say so.

    Before, ``TubeSynthesizer.solve`` returned None for both, and the refusal called a
    solver failure "infeasible". On these LMIs Clarabel stops with NumericalError on an
    infeasible lambda (0.2) rather than certify it (only the phase-one proofs of
    :class:`MirroredSynthesizer` are verdicts); a certificate of infeasibility is
    simulated by setting the status cvxpy would set.
    """
    arguments = _arguments(scenario)
    synthesizer = tube_module.TubeSynthesizer(*arguments[:6], lmi_models=arguments[6])
    assert synthesizer.solve(0.96) is not None
    assert synthesizer.outcome == tube_module.SOLVED
    assert synthesizer.solve(0.2) is None
    assert synthesizer.outcome == tube_module.SOLVER_FAILED

    def certify_infeasible(self: cp.Problem, *args: object, **kwargs: object) -> None:
        self._status = cp.INFEASIBLE

    monkeypatch.setattr(cp.Problem, 'solve', certify_infeasible)
    assert synthesizer.solve(0.96) is None
    assert synthesizer.outcome == tube_module.INFEASIBLE

    def fail(*args: object, **kwargs: object) -> None:
        raise cp.error.SolverError('Solver CLARABEL failed')

    monkeypatch.setattr(cp.Problem, 'solve', fail)
    assert synthesizer.solve(0.96) is None
    assert synthesizer.outcome == tube_module.SOLVER_FAILED
    lines: list[str] = []
    outcomes: dict[float, str] = {}
    tubes = tube_module.solve_lambdas(arguments, [0.96], None, 'c', lines.append, 'failing',
                                      outcomes=outcomes)
    assert tubes == [None]
    assert outcomes == {0.96: tube_module.SOLVER_FAILED}
    assert lines[-1] == f'failing: lambda = 0.960: {tube_module.SOLVER_FAILED}'
    note = tube_module.no_verdict_text({0.2: tube_module.INFEASIBLE, **outcomes})
    assert 'lambda = 0.960: solver failed' in note and '0.200' not in note
    assert tube_module.no_verdict_text({0.2: tube_module.INFEASIBLE}) == ''
    with pytest.raises(SynthesisError, match='not proven for every lambda'):
        synthesize_tube(scenario, screen=False, diagnosis_budget=0.0)


# --------------------------------------------------------------------------- speed (issue 10)

SCREEN_MARGIN = tube_module.SCREEN_MARGIN


def _arguments(scenario: Scenario) -> tuple:
    model = tube_module.scenario_model(scenario)
    return (model, list(scenario.limits.error_box), tube_module._input_box(scenario),
            initial_corner_states(model, scenario.initial_error),
            scenario.tube.corner_level_max, departure_states(model, scenario.initial_error),
            tube_module.scenario_lmi_models(scenario))


def test_screened_synthesis_gives_the_same_tube_as_every_lambda_in_full(
        tube: Tube, scenario: Scenario) -> None:
    """``screen=True`` (the default, the fixture) and the old full grid: the same digits."""
    full = synthesize_tube(scenario, screen=False)
    assert full.contraction == tube.contraction
    np.testing.assert_array_equal(full.gain, tube.gain)
    np.testing.assert_array_equal(full.shape_matrix, tube.shape_matrix)


def test_the_slip_corners_are_mirror_images(scenario: Scenario) -> None:
    """Corners (d_r, d_l) and (d_l, d_r) pair up; (+, +) and (-, -) are their own image."""
    arguments = _arguments(scenario)
    models, states = arguments[6], list(arguments[3]) + list(arguments[5])
    images = tube_module.mirror_reduction(models, states)
    assert images is not None
    pairs = [(image.source, image.target) for image in images]
    assert pairs == [(0, 0), (1, 2), (2, 1), (3, 3)]
    # A model whose mirror image is missing, or an asymmetric start: no reduction.
    skewed = dataclasses.replace(models[1], phi_xi=models[1].phi_xi + 1e-3 * np.eye(
        models[1].state_dim, k=1))
    assert tube_module.mirror_reduction((models[0], skewed, models[2], models[3]),
                                        states) is None
    lopsided = states + [np.r_[0.01, 0.02, np.zeros(len(states[0]) - 2)]]
    assert tube_module.mirror_reduction(models, lopsided) is None


def test_mirrored_problem_has_the_same_optimum_and_a_full_certificate(
        scenario: Scenario) -> None:
    """The reduced problem: the full problem's optimum; its LMI holds at all four corners."""
    arguments = _arguments(scenario)
    lam = 0.96
    full = TubeSynthesizer(*arguments[:6], lmi_models=arguments[6]).solve(lam)
    reduced = tube_module.MirroredSynthesizer(*arguments[:6], lmi_models=arguments[6])
    assert reduced.representatives == (0, 1, 3)
    screen = tube_module._screen(reduced, lam)
    assert full is not None and screen.status == 'optimal'
    assert screen.objective == pytest.approx(full.objective, rel=0.1 * SCREEN_MARGIN)
    mirrored = reduced.solve(lam)
    assert mirrored is not None and len(mirrored.certificate.lmi_models) == 4
    assert tube_module._certificate_holds(mirrored)
    # The dropped corner's multipliers matter: without the mirror signs it fails.
    t, tu = tube_module.mirror_signs(mirrored.model)
    assert np.allclose(t[:, None] * mirrored.shape_matrix * t, mirrored.shape_matrix)
    assert np.allclose(tu[:, None] * mirrored.gain * t, mirrored.gain)


def test_interval_relaxation_is_infeasible_only_when_every_lambda_is(
        scenario: Scenario) -> None:
    """[0.2, 0.3] (too fast a contraction) is refused at once; [0.2, 0.96] is not."""
    arguments = _arguments(scenario)
    reduced = tube_module.MirroredSynthesizer(*arguments[:6], lmi_models=arguments[6])
    assert reduced.interval_infeasible(0.2, 0.3)
    assert reduced.solve(0.2) is None and reduced.solve(0.3) is None
    assert not reduced.interval_infeasible(0.2, 0.96)
    # With a cutoff on the objective: below the optimum is refused, above it is not.
    screen = tube_module._screen(reduced, 0.96)
    assert screen.status == 'optimal'
    assert reduced.interval_infeasible(0.96, 0.96, cutoff=0.9 * screen.objective)
    assert not reduced.interval_infeasible(0.96, 0.96, cutoff=1.1 * screen.objective)


def test_screened_lambdas_solve_in_full_only_what_can_be_chosen(
        scenario: Scenario, monkeypatch: pytest.MonkeyPatch) -> None:
    """Screens for every lambda; full solves for the winner only (the others are None)."""
    arguments = _arguments(scenario)
    grid = [0.2, 0.9, 0.96]
    full_solved: list[float] = []
    solve = TubeSynthesizer.solve

    def counting(self: TubeSynthesizer, lam: float) -> object:
        if type(self) is TubeSynthesizer:
            full_solved.append(lam)
        return solve(self, lam)

    monkeypatch.setattr(TubeSynthesizer, 'solve', counting)
    lines: list[str] = []
    screened = tube_module.screened_lambdas(arguments, grid, None, 'r', lines.append, 'r')
    everything = tube_module.solve_lambdas(arguments, grid, None, 'f', lines.append, 'f')
    best = min((t for t in everything if t is not None), key=lambda t: t.objective)
    chosen = [t for t in screened if t is not None]
    assert len(chosen) == 1 and chosen[0].contraction == best.contraction
    np.testing.assert_array_equal(chosen[0].gain, best.gain)
    assert full_solved == [best.contraction] + grid
    assert any('(screen): lambda = 0.200: screened' in line for line in lines)


class _SteppedEvent:
    """A stand-in for the heartbeat's event: each wait advances a fake clock by its period."""

    def __init__(self, beats: int) -> None:
        self.now = 100.0
        self.beats = beats
        self.periods: list[float] = []
        self.finished = threading.Event()
        self.released = threading.Event()

    def clock(self) -> float:
        return self.now

    def wait(self, timeout: float) -> bool:
        if self.released.is_set():
            return True
        if len(self.periods) == self.beats:
            self.finished.set()
            return self.released.wait()
        self.periods.append(timeout)
        self.now += timeout
        return False

    def set(self) -> None:
        self.released.set()


def test_heartbeat_says_what_is_solved_at_least_every_five_seconds() -> None:
    """Driven by a fake clock: a line naming the task every period, period <= 5 s."""
    assert tube_module.HEARTBEAT_PERIOD <= 5.0
    event = _SteppedEvent(beats=6)
    lines: list[str] = []
    with tube_module.heartbeat(lines.append, 'round 1: lambda = 0.960: solving the LMIs',
                               clock=event.clock, done=event):   # type: ignore[arg-type]
        assert event.finished.wait(60.0)
    assert event.periods == [tube_module.HEARTBEAT_PERIOD] * 6
    step = tube_module.HEARTBEAT_PERIOD
    assert lines == [f'round 1: lambda = 0.960: solving the LMIs, {step * k:.0f} s'
                     for k in range(1, 7)]


def test_every_solve_of_a_synthesis_runs_under_a_heartbeat(
        scenario: Scenario, monkeypatch: pytest.MonkeyPatch) -> None:
    """No solver call (screen, full, diagnosis) happens outside a heartbeat block."""
    active: list[str] = []
    original = tube_module.heartbeat

    @contextlib.contextmanager
    def recording(say, what, *args, **kwargs):   # type: ignore[no-untyped-def]
        active.append(what)
        with original(say, what, *args, **kwargs):
            yield
        active.pop()

    outside: list[float] = []
    solve = TubeSynthesizer.solve

    def checked(self: TubeSynthesizer, lam: float) -> object:
        if not active:
            outside.append(lam)
        return solve(self, lam)

    monkeypatch.setattr(tube_module, 'heartbeat', recording)
    monkeypatch.setattr(TubeSynthesizer, 'solve', checked)
    synthesize_tube(scenario)
    assert outside == []
