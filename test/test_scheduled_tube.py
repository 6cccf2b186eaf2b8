"""Tests of core/offline/scheduled_tube.py: the capped and scheduled forms of issue 10."""

import math

import numpy as np
import pytest
from scipy.optimize import minimize

from skidsync_ros.core.io.scenario import load_scenario
from skidsync_ros.core.offline import scheduled_tube as st
from skidsync_ros.core.offline import tube as tube_module
from skidsync_ros.core.offline.lmi import CERTIFICATE_TOLERANCE, lmi_certificate
from skidsync_ros.core.offline.nonlinear_check import arc_step, nonlinear_step, PlantBounds

SCENARIO = 'config/paper_scenario.yaml'
#: Caps on the level cap 3 for which the linear capped LMIs are feasible at zero slip.
CAPS = st.SignalCaps(heading=math.radians(20.0), speed=0.1, yaw=0.3)
LEVEL_CAP = 3.0
LAMBDA = 0.97


@pytest.fixture(scope='module')
def still() -> object:
    """Load the shipped scenario at zero slip."""
    return st.with_slip_band(load_scenario(SCENARIO), 0.0)


@pytest.fixture(scope='module')
def linear_capped(still: object) -> tuple:
    """Solve the capped LMIs without the nonlinear terms, margin objective, one lambda."""
    synthesizer = st.capped_synthesizer(still, CAPS, LEVEL_CAP, (0.002, 0.01),
                                        nonlinear=False)
    return synthesizer.solve(LAMBDA)


def test_delay_consistent_departure_covers_the_exact_start() -> None:
    """Search the exact early start (arcs, slip, first arrival) for an error outside the box."""
    scenario = load_scenario(SCENARIO)
    band = 0.12
    model = tube_module.scenario_model(st.with_slip_band(scenario, band))
    vertices = st.delay_consistent_departure(model, scenario.initial_error, band)
    box = np.max(np.abs(np.array(vertices)[:, :3]), axis=0)
    span = model.delay_steps * model.sampling_time
    speed, gauge = model.speed, model.track_gauge
    e0 = scenario.initial_error

    def error(x: np.ndarray) -> np.ndarray:
        # x = [first arrival in [0, span], mu_r, mu_l, ex0, ey0, th0 (as fractions)].
        moving = span - x[0]
        mean, diff = 0.5 * (x[1] + x[2]), x[1] - x[2]
        v, w = mean * speed, diff * speed / gauge
        px, py, th = arc_step(np.array([x[3] * e0[0]]), np.array([x[4] * e0[1]]),
                              np.array([x[5] * e0[2]]), np.array([v]), np.array([w]),
                              np.array([moving]))
        # The reference started half a delay range of motion ahead of the start point.
        return np.array([px[0] - speed * span / 2.0, py[0], th[0]])

    bounds = [(0.0, span), (1 - band, 1 + band), (1 - band, 1 + band),
              (-1.0, 1.0), (-1.0, 1.0), (-1.0, 1.0)]
    rng = np.random.default_rng(5)
    worst = np.zeros(3)
    for axis in range(3):
        for sign in (1.0, -1.0):
            for _ in range(12):
                start = np.array([rng.uniform(lo, hi) for lo, hi in bounds])
                found = minimize(lambda x: -sign * error(x)[axis], start, method='L-BFGS-B',
                                 bounds=bounds)
                worst[axis] = max(worst[axis], abs(error(found.x)[axis]))
    assert np.all(worst <= box + 1e-12), (worst, box)
    # The box is not loose by more than the slip's share (the search reaches ex and theta).
    assert worst[0] >= box[0] - band * speed * span - 1e-6
    assert worst[2] >= box[2] - 1e-6


def test_ellipsoid_signal_bounds_are_attained_and_not_exceeded(still: object) -> None:
    """The bounds are the maxima over the level set: attained, and not beaten by L-BFGS."""
    model = tube_module.scenario_model(still, (0.002, 0.01))
    n = model.state_dim
    rng = np.random.default_rng(11)
    root = rng.standard_normal((n, n))
    p = root @ root.T + 0.5 * np.eye(n)
    gain = rng.standard_normal((2, n))
    tube = tube_module.Tube(model=model, gain=gain, shape_matrix=p, contraction=0.97,
                            level_max=LEVEL_CAP, objective=0.0)
    bounds = st.ellipsoid_signal_bounds(tube, LEVEL_CAP)
    values, vectors = np.linalg.eigh(p)
    inverse_root = vectors @ np.diag(values ** -0.5) @ vectors.T

    def on_level(z: np.ndarray) -> np.ndarray:
        return math.sqrt(LEVEL_CAP) * inverse_root @ (z / np.linalg.norm(z))

    rows = [('heading', np.eye(n)[2], 0.0)]
    rows += [('speed', gain[0], model.input_noise[0]), ('yaw', gain[1], model.input_noise[1])]
    for lag in range(1, model.delay_steps + 1):
        index = model.history_index(lag)
        rows += [('speed', np.eye(n)[index.start], 0.0), ('yaw', np.eye(n)[index.start + 1], 0.0)]
    found = {'heading': 0.0, 'speed': 0.0, 'yaw': 0.0}
    for name, row, noise in rows:
        for _ in range(4):
            result = minimize(lambda z: -abs(row @ on_level(z)), rng.standard_normal(n))
            found[name] = max(found[name], abs(row @ on_level(result.x)) + noise)
    assert found['heading'] == pytest.approx(bounds.heading, rel=1e-6)
    assert found['speed'] == pytest.approx(bounds.speed_deviation, rel=1e-6)
    assert found['yaw'] == pytest.approx(bounds.yaw_deviation, rel=1e-6)


def test_fold_excursions_contains_the_sum_it_replaces(still: object) -> None:
    """The folded disc's radius is the largest |blend + excursion| (corners of the box)."""
    models = tube_module.scenario_lmi_models(still, (0.002, 0.01))
    from skidsync_ros.core.common.model import with_nonlinear_terms
    model = with_nonlinear_terms(models, CAPS.signal_bounds((0.002, 0.01)))[0]
    groups = {group.name: group for group in model.disturbances}
    folded = st.fold_excursions(model)
    names = {group.name for group in folded.disturbances}
    assert 'position_disc' in names
    assert not names & {'nonlinear_excursion_x', 'nonlinear_excursion_y', 'reference_blend'}
    kept = [g.name for g in model.disturbances if g.name not in
            ('nonlinear_excursion_x', 'nonlinear_excursion_y', 'reference_blend')]
    assert [g.name for g in folded.disturbances][:-1] == kept
    radius = 1.0 / math.sqrt(folded.disturbances[-1].m[0, 0])
    blend = 1.0 / math.sqrt(groups['reference_blend'].m[0, 0])
    ex = float(groups['nonlinear_excursion_x'].h[0, 0])
    ey = float(groups['nonlinear_excursion_y'].h[1, 0])
    # Largest |d + b| over the blend disc d and the excursion box b: a box corner plus
    # the disc point along it.
    worst = max(math.hypot(sx * ex, sy * ey) for sx in (-1, 1) for sy in (-1, 1)) + blend
    assert radius == pytest.approx(worst, rel=1e-12)
    assert radius > 0.0


def test_margin_synthesizer_returns_a_tube_whose_lmis_check(linear_capped: tuple) -> None:
    """Linear capped LMIs at zero slip: t* < 0 and every matrix has eigenvalues >= -t*."""
    status, margin, tube = linear_capped
    assert status == 'optimal'
    assert margin is not None and margin < 0.0
    assert tube is not None
    report = lmi_certificate(tube.certificate, tube.shape_matrix, tube.gain, LAMBDA)
    assert report.holds(CERTIFICATE_TOLERANCE)
    assert report.min_eigenvalue >= -margin * (1.0 - 1e-3)
    bounds = st.ellipsoid_signal_bounds(tube, LEVEL_CAP)
    assert bounds.heading <= CAPS.heading * (1.0 + 1e-6)
    assert bounds.speed_deviation <= CAPS.speed + tube.model.input_noise[0] + 1e-6
    assert bounds.yaw_deviation <= CAPS.yaw + tube.model.input_noise[1] + 1e-6


def test_the_nonlinear_terms_make_the_capped_lmis_infeasible_at_zero_slip(
        still: object, linear_capped: tuple) -> None:
    """Evidence of issue 10: the same caps with the nonlinear terms leave t* > 0."""
    synthesizer = st.capped_synthesizer(still, CAPS, LEVEL_CAP, (0.002, 0.01),
                                        nonlinear=True)
    status, margin, tube = synthesizer.solve(LAMBDA)
    assert status == 'optimal'
    assert margin is not None and margin > 0.0
    assert tube is None
    assert linear_capped[1] < 0.0


def test_the_scheduled_relaxation_without_spread_is_the_linear_problem(
        still: object, linear_capped: tuple) -> None:
    """Cross-check: two vertex gains at the same speed, no remainders: the same t*."""
    synthesizer = st.scheduled_relaxation(still, CAPS, LEVEL_CAP, speed_spread=0.0,
                                          remainders=False)
    status, margin, tube = synthesizer.solve(LAMBDA)
    assert status == 'optimal'
    assert margin == pytest.approx(linear_capped[1], rel=1e-3)


def test_at_tight_caps_a_known_speed_does_not_rescue_a_spread_of_a_tenth(still: object) -> None:
    """Form (a), idealised, caps 20 deg, 0.3 rad/s: vertices vD -+ 0.1 m/s, common Q: t* > 0."""
    synthesizer = st.scheduled_relaxation(still, CAPS, LEVEL_CAP, speed_spread=0.1,
                                          remainders=False)
    status, margin, _ = synthesizer.solve(LAMBDA)
    assert status == 'optimal'
    assert margin is not None and margin > 0.0


def test_a_shape_per_grid_speed_without_spread_is_the_linear_problem(
        still: object, linear_capped: tuple) -> None:
    """Cross-check of the shape indices: two frozen copies of one speed give the same t*."""
    synthesizer = st.scheduled_relaxation(still, CAPS, LEVEL_CAP, speed_spread=0.0,
                                          remainders=False, lyapunov='frozen')
    assert len(synthesizer.qs) == 2
    status, margin, _ = synthesizer.solve(LAMBDA)
    assert status == 'optimal'
    assert margin == pytest.approx(linear_capped[1], rel=1e-3)


def test_each_speed_on_its_own_already_fails_for_a_spread_of_a_tenth(still: object) -> None:
    """Form (b), necessary condition: own Q and K per speed, no variation: t* > 0 at 0.97."""
    synthesizer = st.scheduled_relaxation(still, CAPS, LEVEL_CAP, speed_spread=0.1,
                                          remainders=False, lyapunov='frozen')
    status, margin, _ = synthesizer.solve(LAMBDA)
    assert status == 'optimal'
    assert margin is not None and margin > 0.0


def test_an_unknown_lyapunov_form_is_refused(still: object) -> None:
    """A typo in the form is an error, not the common Q."""
    with pytest.raises(ValueError, match='lyapunov'):
        st.scheduled_relaxation(still, CAPS, LEVEL_CAP, lyapunov='shared')


def test_the_idealised_scheduled_gain_with_remainders_is_feasible_at_wider_caps(
        still: object) -> None:
    """Form (a), idealised, heading cap 25 deg, yaw cap 0.5: t* < 0; each vertex LMI checks."""
    caps = st.SignalCaps(heading=math.radians(25.0), speed=0.1, yaw=0.5)
    synthesizer = st.scheduled_relaxation(still, caps, LEVEL_CAP, speed_spread=0.1)
    status, margin, _ = synthesizer.solve(0.98)
    assert status == 'optimal'
    assert margin is not None and margin < 0.0
    vertices = synthesizer.vertex_certificates(0.98)
    assert len(vertices) == 2
    for gain, shape, certificate in vertices:
        report = lmi_certificate(certificate, shape, gain, 0.98)
        assert report.holds(CERTIFICATE_TOLERANCE)
        assert report.min_eigenvalue >= -margin * (1.0 - 1e-2)
    assert not np.allclose(vertices[0][0], vertices[1][0])


def _playback_gap_ratio(corner: object, bounds: PlantBounds, slip: tuple[float, float],
                        direction: np.ndarray, command: np.ndarray) -> float:
    """
    ``g(1e-3) / g(1e-2)`` of the model's error against the exact step with u_{k-Nbar} applied.

    ``g(s) = |E(s z) - L(s z) - (E(0) - L(0))|``: E the exact arcs (every command newer than
    ``u_{k-Nbar}`` arrives after the period), L the model's affine step. About 0.01 when L
    is E's first-order expansion, about 0.1 when it is not.
    """
    nbar = bounds.delay_steps
    late = np.full((1, nbar + 1), 2.0 * bounds.sampling_time)
    late[0, nbar] = -bounds.sampling_time

    def gap(size: float) -> np.ndarray:
        xi, u = size * direction, size * command
        exact = nonlinear_step(bounds, xi[None, :], u[None, :], late,
                               np.full((1, 2), 1.0 + slip[0]), np.full((1, 2), 1.0 + slip[1]),
                               np.zeros(1), np.zeros(1))[0]
        return exact - (corner.phi_xi @ xi + corner.b_xi @ u)

    drift = gap(0.0)
    return float(np.abs(gap(1e-3) - drift).max() / np.abs(gap(1e-2) - drift).max())


def test_the_playback_model_is_the_exact_step_with_a_constant_delay_to_first_order() -> None:
    """
    ``playback_model`` is the exact step's first-order expansion, and each corner its image.

    With a playback buffer the command applied over the whole period is ``u_{k-Nbar}``.
    At zero slip, along a random state and command direction, the model's error against
    the exact arcs (``nonlinear_step``) shrinks with the square of the size; the delayed
    model of ``tube.py`` (which applies ``u_k`` over part of the period) is not this
    plant's expansion, and the same check tells them apart. At a slip corner the applied
    command is ``S u_{k-Nbar}`` (eq. 5): the map of the stored command is the zero-slip
    one times S (the corner's remaining first-order term in the slip, ``d vD e_theta``, is
    one of the nonlinear terms, ``rho_y``).
    """
    still = load_scenario(SCENARIO)
    zero = st.playback_model(tube_module.scenario_lmi_models(st.with_slip_band(still, 0.0))[0])
    delayed = tube_module.scenario_lmi_models(st.with_slip_band(still, 0.0))[0]
    nbar, ts = zero.delay_steps, zero.sampling_time
    bounds = PlantBounds(sampling_time=ts, speed=zero.speed, track_gauge=zero.track_gauge,
                         delay_steps=nbar, max_delay=nbar * ts, slip_band=0.0,
                         noise=(0.0, 0.0), turn_rate=0.0, slip_step=ts)
    rng = np.random.default_rng(3)
    for _ in range(3):
        direction, command = rng.normal(size=zero.state_dim), rng.normal(size=2)
        assert _playback_gap_ratio(zero, bounds, (0.0, 0.0), direction, command) < 0.015
        assert _playback_gap_ratio(delayed, bounds, (0.0, 0.0), direction, command) > 0.05
    gauge = zero.track_gauge
    maps = (np.array([[0.5, gauge / 4.0], [1.0 / gauge, 0.5]]),
            np.array([[0.5, -gauge / 4.0], [-1.0 / gauge, 0.5]]))
    last = slice(3 + 2 * (nbar - 1), zero.state_dim)
    models = tube_module.scenario_lmi_models(st.with_slip_band(still, 0.12))
    for model, (d_r, d_l) in zip(models, ((0.12, 0.12), (0.12, -0.12), (-0.12, 0.12),
                                          (-0.12, -0.12))):
        corner = st.playback_model(model)
        assert not [b.name for b in corner.blocks
                    if b.name.startswith(('delay_', 'slip_variation_'))]
        assert not np.any(corner.b_xi[:3])
        slip = np.eye(2) + d_r * maps[0] + d_l * maps[1]
        np.testing.assert_allclose(corner.phi_xi[:3, last], zero.phi_xi[:3, last] @ slip,
                                   rtol=0, atol=1e-15)
        np.testing.assert_array_equal(corner.phi_xi[3:], zero.phi_xi[3:])
