"""Tests of the fleet physics (core/sim/physics.py): eqs. 1-5, slip areas, delays, noise."""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any, Optional

import numpy as np
import pytest
import yaml

from skidsync_ros.core.common.errors import InputError
from skidsync_ros.core.common.model import motor_speeds, slip_velocity_matrix, track_matrix
from skidsync_ros.core.sim.physics import (applied_velocity, FleetSimulator, integrate_arc,
                                           point_in_polygon, SlipField, SlipProcess, stream)
from skidsync_ros.core.io.scenario import load_scenario, Scenario
from skidsync_ros.core.common.trajectory import rotation, TimedTrajectory, wrap_angle

G = 0.45

BASE: dict[str, Any] = {
    'name': 'physics_test',
    'robot': {'footprint_width_m': 0.5, 'footprint_length_m': 0.7, 'track_gauge_m': G,
              'gear_radius_m': 0.08},
    'nominal_speed_mps': 0.2,
    'control': {'sampling_time_s': 0.1, 'max_delay_s': 0.4, 'slip_band': 0.25,
                'odometry_noise_xy_m': 0.01, 'odometry_noise_theta_rad': 0.02},
    'limits': {'error_x_m': 0.35, 'error_y_m': 0.45, 'error_theta_deg': 60.0,
               'speed_min_mps': 0.0, 'speed_max_mps': 0.4, 'yaw_rate_max_degps': 35.0},
    'initial_error': {'x_m': 0.1, 'y_m': 0.15, 'theta_deg': 10.0},
    'environment': {
        'bounds_m': [[-10.0, -10.0], [30.0, 10.0]],
        'slip_variation_period_s': 2.0,
        'default_mu': 1.0,
        'default_variation': 0.05,
        'areas': [
            {'name': 'wet', 'polygon_m': [[2.0, -2.0], [6.0, -2.0], [6.0, 2.0], [2.0, 2.0]],
             'mu_left': 0.85, 'mu_right': 0.9, 'variation': 0.1},
            {'name': 'carpet', 'polygon_m': [[8.0, -2.0], [12.0, -2.0], [10.0, 2.0]],
             'mu_left': 1.1, 'mu_right': 1.05, 'variation': 0.12},
        ],
    },
    'robots': [
        {'name': 'robot1', 'waypoints_m': [[0.0, 0.0], [20.0, 0.0]]},
        {'name': 'robot2', 'waypoints_m': [[0.0, 3.0], [3.0, 6.0], [20.0, 6.0]]},
    ],
}


def make_scenario(tmp_path: Path, changes: Optional[dict[str, Any]] = None) -> Scenario:
    """Write BASE updated with ``changes`` (dotted keys) to a YAML file and load it."""
    document = copy.deepcopy(BASE)
    for dotted, value in (changes or {}).items():
        node = document
        parts = dotted.split('.')
        for part in parts[:-1]:
            node = node[part]
        node[parts[-1]] = value
    path = tmp_path / 'scenario.yaml'
    path.write_text(yaml.safe_dump(document), encoding='utf-8')
    return load_scenario(path)


def trajectories_of(scenario: Scenario) -> dict[str, TimedTrajectory]:
    """Return the scenario's waypoints timed at its nominal speed."""
    return {robot.name: TimedTrajectory.from_waypoints(robot.waypoints, scenario.nominal_speed)
            for robot in scenario.robots}


def uniform_floor(mu_right: float, mu_left: float) -> dict[str, Any]:
    """Change that make the whole floor one area with constant coefficients."""
    floor = [[-10, -10], [30, -10], [30, 10], [-10, 10]]
    return {'environment.areas': [{'name': 'all', 'polygon_m': floor, 'mu_left': mu_left,
                                   'mu_right': mu_right, 'variation': 0.0}]}


# ------------------------------------------------------------------ eqs. 1-5 in closed form

def test_motor_speeds_invert_track_matrix() -> None:
    """Eq. 3: rho = T^-1 u_hat, so T rho == u_hat, with the closed form of T^-1."""
    for radius, gauge, u_hat in ((0.08, 0.45, (0.2, 0.3)), (0.05, 0.6, (-0.1, -1.2))):
        rho = motor_speeds(u_hat, radius, gauge)
        np.testing.assert_allclose(track_matrix(radius, gauge) @ rho, u_hat, atol=1e-15)
        assert rho[0] == pytest.approx((u_hat[0] + gauge * u_hat[1] / 2) / radius)
        assert rho[1] == pytest.approx((u_hat[0] - gauge * u_hat[1] / 2) / radius)
    with pytest.raises(InputError, match='gear radius'):
        motor_speeds((0.1, 0.0), 0.0, 0.45)


def test_slip_matrix_is_eq5_multiplied_out_and_radius_cancels() -> None:
    """T diag(mu_r, mu_l) T^-1 equals the paper-notes 1 closed form for any R."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        mu_r, mu_l = rng.uniform(0.75, 1.25, 2)
        for radius in (0.03, 0.08, 0.3):
            t_mat = track_matrix(radius, G)
            full = t_mat @ np.diag([mu_r, mu_l]) @ np.linalg.inv(t_mat)
            np.testing.assert_allclose(slip_velocity_matrix(mu_r, mu_l, G), full, atol=1e-12)
        expected = np.array([[(mu_r + mu_l) / 2, G * (mu_r - mu_l) / 4],
                             [(mu_r - mu_l) / G, (mu_r + mu_l) / 2]])
        np.testing.assert_allclose(slip_velocity_matrix(mu_r, mu_l, G), expected, atol=1e-15)
        u_hat = rng.uniform(-0.5, 0.5, 2)
        np.testing.assert_allclose(applied_velocity(u_hat[0], u_hat[1], mu_r, mu_l, G),
                                   expected @ u_hat, atol=1e-15)


def test_arc_integration_matches_eq1_closed_form() -> None:
    """Eq. 1 for constant (v, w): a straight line when w = 0, a circle otherwise."""
    x, y, th = integrate_arc(1.0, 2.0, 0.5, 0.3, 0.0, 4.0)
    assert (x, y, th) == pytest.approx((1.0 + 1.2 * math.cos(0.5), 2.0 + 1.2 * math.sin(0.5),
                                        0.5), abs=1e-14)
    v, w, t = 0.2, 0.4, 3.0
    x, y, th = integrate_arc(0.0, 0.0, 0.0, v, w, t)
    assert (x, y, th) == pytest.approx((v / w * math.sin(w * t),
                                        v / w * (1 - math.cos(w * t)), w * t), abs=1e-14)
    # many short arcs compose to the same circle
    pose = (0.0, 0.0, 0.0)
    for _ in range(300):
        pose = integrate_arc(*pose, v, w, t / 300)
    assert pose == pytest.approx((x, y, th), abs=1e-12)


def test_straight_line_with_equal_slip(tmp_path: Path) -> None:
    """Equal coefficients mu scale v (eq. 5); the delay postpones the start by max_delay."""
    scenario = make_scenario(tmp_path, {**uniform_floor(0.8, 0.8)})
    sim = FleetSimulator(scenario, trajectories_of(scenario), 1, delay_mode='max',
                         initial_error=False)
    assert sim.command('robot1', 0.2, 0.0, 0.0) == pytest.approx(0.4)
    sim.step_to(0.4)
    np.testing.assert_allclose(sim.true_pose('robot1'), [0.0, 0.0, 0.0], atol=1e-15)
    assert sim.applied_velocity('robot1') == pytest.approx((0.16, 0.0))
    sim.step_to(5.4)
    np.testing.assert_allclose(sim.true_pose('robot1'), [0.8, 0.0, 0.0], atol=1e-12)
    # the second robot was never commanded: it stands still
    np.testing.assert_allclose(sim.true_pose('robot2'), [0.0, 3.0, math.pi / 4], atol=1e-15)


def test_differential_slip_turns_a_straight_command_into_a_circle(tmp_path: Path) -> None:
    """mu_r != mu_l with w_hat = 0 gives w = (mu_r - mu_l) v_hat / G: a circle (eqs. 1, 5)."""
    mu_r, mu_l = 1.1, 0.9
    scenario = make_scenario(tmp_path, {**uniform_floor(mu_r, mu_l),
                                        'control.max_delay_s': 0.0})
    sim = FleetSimulator(scenario, trajectories_of(scenario), 2, initial_error=False)
    sim.command('robot1', 0.2, 0.0, 0.0)
    t = 7.3
    sim.step_to(t)
    v, w = (mu_r + mu_l) / 2 * 0.2, (mu_r - mu_l) / G * 0.2
    expected = [v / w * math.sin(w * t), v / w * (1 - math.cos(w * t)), wrap_angle(w * t)]
    np.testing.assert_allclose(sim.true_pose('robot1'), expected, atol=1e-12)


def test_pure_rotation_command_drifts_under_differential_slip(tmp_path: Path) -> None:
    """v_hat = 0: v = G (mu_r - mu_l) w_hat / 4 and w = (mu_r + mu_l) w_hat / 2 (eq. 5)."""
    mu_r, mu_l = 0.95, 1.15
    scenario = make_scenario(tmp_path, {**uniform_floor(mu_r, mu_l),
                                        'control.max_delay_s': 0.0})
    sim = FleetSimulator(scenario, trajectories_of(scenario), 3, initial_error=False)
    w_hat, t = 0.5, 4.0
    sim.command('robot1', 0.0, w_hat, 0.0)
    sim.step_to(t)
    v, w = G * (mu_r - mu_l) / 4 * w_hat, (mu_r + mu_l) / 2 * w_hat
    expected = [v / w * math.sin(w * t), v / w * (1 - math.cos(w * t)), w * t]
    np.testing.assert_allclose(sim.true_pose('robot1'), expected, atol=1e-12)
    assert sim.applied_velocity('robot1') == pytest.approx((v, w), abs=1e-15)
    # no slip at all: a pure rotation stays in place
    plain = make_scenario(tmp_path, {**uniform_floor(1.0, 1.0), 'control.max_delay_s': 0.0})
    sim = FleetSimulator(plain, trajectories_of(plain), 3, initial_error=False)
    sim.command('robot1', 0.0, w_hat, 0.0)
    sim.step_to(t)
    np.testing.assert_allclose(sim.true_pose('robot1'), [0.0, 0.0, w_hat * t], atol=1e-15)


# ------------------------------------------------------------------ slip areas

def test_point_in_polygon() -> None:
    """Ray casting on a concave polygon."""
    polygon = [(0, 0), (4, 0), (4, 4), (2, 1), (0, 4)]
    assert point_in_polygon(1.0, 0.5, polygon)
    assert point_in_polygon(3.5, 3.0, polygon)
    assert not point_in_polygon(2.0, 3.0, polygon)
    assert not point_in_polygon(5.0, 1.0, polygon)


def test_random_slip_stays_in_its_band_and_differs_per_area(tmp_path: Path) -> None:
    """Each area's coefficients vary in time inside [nominal - var, nominal + var]."""
    scenario = make_scenario(tmp_path)
    field = SlipField(scenario, 11, 'random')
    times = np.arange(0.0, 400.0, 0.37)
    bands = {'wet': ((4.0, 0.0), 0.9, 0.85, 0.1), 'carpet': ((10.0, 0.0), 1.05, 1.1, 0.12),
             '': ((0.0, 5.0), 1.0, 1.0, 0.05)}
    series = {}
    for name, ((x, y), nominal_r, nominal_l, variation) in bands.items():
        values = np.array([field.coefficients(x, y, t)[:2] for t in times])
        assert all(field.coefficients(x, y, t)[2] == name for t in times[:5])
        assert np.all(values[:, 0] >= nominal_r - variation - 1e-12)
        assert np.all(values[:, 0] <= nominal_r + variation + 1e-12)
        assert np.all(values[:, 1] >= nominal_l - variation - 1e-12)
        assert np.all(values[:, 1] <= nominal_l + variation + 1e-12)
        # it really varies, and over most of its band
        assert np.ptp(values[:, 0]) > variation and np.ptp(values[:, 1]) > variation
        # the two tracks are independent processes
        assert not np.allclose(values[:, 0] - nominal_r, values[:, 1] - nominal_l)
        series[name] = values
    # piecewise linear: continuous in time (a step of 0.37 s changes it by a bounded slope)
    slope_bound = 2 * 0.1 / 2.0 * 0.37 + 1e-12
    assert np.all(np.abs(np.diff(series['wet'][:, 0])) <= slope_bound)
    assert abs(series['wet'][:, 1].mean() - 0.85) < 0.02
    assert abs(series['carpet'][:, 1].mean() - 1.1) < 0.02
    # the same position and time always give the same value; a new seed another one
    again = SlipField(scenario, 11, 'random')
    assert again.coefficients(4.0, 0.0, 123.4) == field.coefficients(4.0, 0.0, 123.4)
    other = SlipField(scenario, 12, 'random')
    assert other.coefficients(4.0, 0.0, 123.4) != field.coefficients(4.0, 0.0, 123.4)


def test_slip_value_does_not_depend_on_query_order() -> None:
    """Knots are drawn in order of index whatever times are queried first."""
    forward = SlipProcess(1.0, 0.2, 1.5, 'random', stream(5, 'x'))
    backward = SlipProcess(1.0, 0.2, 1.5, 'random', stream(5, 'x'))
    times = np.linspace(0.0, 60.0, 97)
    first = [forward.value(t) for t in times]
    second = [backward.value(t) for t in times[::-1]][::-1]
    assert first == second
    for mode in ('random', 'extreme'):
        a = SlipProcess(1.0, 0.2, 1.5, mode, stream(5, 'y'))
        b = SlipProcess(1.0, 0.2, 1.5, mode, stream(5, 'y'))
        assert [a.value(t) for t in times] == [b.value(t) for t in times[::-1]][::-1]


def test_extreme_slip_is_bang_bang_at_the_band_edges() -> None:
    """Mode 'extreme': only the band edges, both reached, flipping at random times."""
    process = SlipProcess(0.9, 0.1, 2.0, 'extreme', stream(3, 'edge'))
    times = np.arange(0.0, 300.0, 0.01)
    values = np.array([process.value(t) for t in times])
    assert set(np.round(values, 12)) == {0.8, 1.0}
    flips = times[1:][np.diff(values) != 0]
    dwell = np.diff(flips)
    assert len(flips) > 50
    assert np.all(dwell >= 1.0 - 0.011) and np.all(dwell <= 3.0 + 0.011)
    assert np.ptp(dwell) > 1.0   # random, not periodic
    with pytest.raises(InputError, match='slip mode'):
        SlipProcess(1.0, 0.1, 1.0, 'wild', stream(1, 'z'))


def test_robot_crossing_an_area_takes_its_coefficients(tmp_path: Path) -> None:
    """Driving through 'wet' the held coefficients are wet's, and it moves slower."""
    # default_variation 0: outside the areas mu = 1 exactly
    scenario = make_scenario(tmp_path, {'control.max_delay_s': 0.0,
                                        'environment.default_variation': 0.0})
    sim = FleetSimulator(scenario, trajectories_of(scenario), 4, initial_error=False,
                         slip_mode='extreme')
    areas = []
    for k in range(1, 1001):
        _, y, theta = sim.measured_pose('robot1')
        sim.command('robot1', 0.2, -1.0 * y - 1.5 * theta)   # stay near the x axis
        sim.step_to(k * 0.1)
        mu_r, mu_l, area = sim.slip('robot1')
        x = sim.true_pose('robot1')[0]
        v, _ = sim.applied_velocity('robot1')
        areas.append(area)
        if area == 'wet':
            assert 2.0 <= x <= 6.0 + 0.2 * 0.01
            assert round(mu_r, 12) in (0.8, 1.0) and round(mu_l, 12) in (0.75, 0.95)
            v_hat, w_hat = sim.commanded_velocity('robot1')
            assert v == pytest.approx(applied_velocity(v_hat, w_hat, mu_r, mu_l, G)[0])
        elif area == '':
            assert (mu_r, mu_l) == (1.0, 1.0) and v == pytest.approx(0.2)
        elif area == 'carpet':
            assert round(mu_r, 12) in (0.93, 1.17) and round(mu_l, 12) in (0.98, 1.22)
    assert areas.count('carpet') > 0 and areas[0] == ''
    # crossing the 4 m of 'wet' (mu <= 0.975 on average) takes longer than at 0.2 m/s
    assert areas.count('wet') * 0.1 > 4.0 / 0.2


# ------------------------------------------------------------------ delays

def test_no_motion_before_any_command(tmp_path: Path) -> None:
    """Zero velocity until the first command arrives."""
    scenario = make_scenario(tmp_path)
    sim = FleetSimulator(scenario, trajectories_of(scenario), 5)
    start = sim.true_pose('robot2')
    sim.step_to(3.0)
    np.testing.assert_array_equal(sim.true_pose('robot2'), start)
    assert sim.applied_velocity('robot2') == (0.0, 0.0)


def test_delays_are_bounded_and_max_mode_is_exact(tmp_path: Path) -> None:
    """Delays are U[0, max_delay] in 'random' mode and exactly max_delay in 'max' mode."""
    scenario = make_scenario(tmp_path)
    sim = FleetSimulator(scenario, trajectories_of(scenario), 6)
    taus = np.array([sim.command('robot1', 0.1, 0.0, 0.0) for _ in range(500)])
    assert np.all(taus >= 0.0) and np.all(taus <= 0.4)
    assert taus.min() < 0.02 and taus.max() > 0.38
    sim = FleetSimulator(scenario, trajectories_of(scenario), 6, delay_mode='max')
    sim.step_to(1.0)
    assert [sim.command('robot1', 0.1, 0.0) for _ in range(3)] == [1.4, 1.4, 1.4]


def test_newest_command_wins_and_out_of_order_arrivals_are_dropped(tmp_path: Path) -> None:
    """A late older command never reverts the actuator to an older command."""
    scenario = make_scenario(tmp_path, {'environment.default_variation': 0.0})
    for seed in range(200):
        sim = FleetSimulator(scenario, trajectories_of(scenario), seed, initial_error=False)
        first = sim.command('robot1', 0.1, 0.0, 0.0)
        second = sim.command('robot1', 0.3, 0.0, 0.1)
        if first > second + 0.02:
            break
    else:
        pytest.fail('no out-of-order pair of delays found')
    sim.step_to(second - 0.005)
    assert sim.commanded_velocity('robot1') == (0.0, 0.0)
    sim.step_to(second + 0.005)
    assert sim.commanded_velocity('robot1') == (0.3, 0.0)
    sim.step_to(first + 0.005)
    assert sim.commanded_velocity('robot1') == (0.3, 0.0)   # the older one was dropped
    sim.step_to(2.0)
    # moved at 0.3 m/s from the second command's arrival on, never at 0.1 m/s
    assert sim.true_pose('robot1')[0] == pytest.approx(0.3 * (2.0 - second), abs=1e-12)


def test_in_order_commands_apply_in_turn(tmp_path: Path) -> None:
    """With the max delay each command holds for one period, shifted by tau_max."""
    scenario = make_scenario(tmp_path, {**uniform_floor(1.0, 1.0)})
    sim = FleetSimulator(scenario, trajectories_of(scenario), 7, delay_mode='max',
                         initial_error=False)
    speeds = [0.1, 0.2, 0.3, 0.0]
    for k, speed in enumerate(speeds):
        sim.command('robot1', speed, 0.0)
        sim.step_to((k + 1) * 0.1)
    sim.step_to(1.0)
    assert sim.true_pose('robot1')[0] == pytest.approx(0.1 * sum(speeds), abs=1e-12)


def test_bad_inputs_raise(tmp_path: Path) -> None:
    """Modes, seeds, robots and times are validated."""
    scenario = make_scenario(tmp_path)
    traj = trajectories_of(scenario)
    with pytest.raises(InputError, match='slip_mode'):
        FleetSimulator(scenario, traj, 1, slip_mode='nice')
    with pytest.raises(InputError, match='delay_mode'):
        FleetSimulator(scenario, traj, 1, delay_mode='min')
    with pytest.raises(InputError, match='seed'):
        FleetSimulator(scenario, traj, -1)
    with pytest.raises(InputError, match='physics step'):
        FleetSimulator(scenario, traj, 1, physics_step=0.0)
    with pytest.raises(InputError, match='robot3'):
        FleetSimulator(scenario, traj, 1, robots=['robot3'])
    sim = FleetSimulator(scenario, traj, 1)
    sim.step_to(1.0)
    with pytest.raises(InputError, match='step back'):
        sim.step_to(0.5)
    with pytest.raises(InputError, match='earlier than the simulation time'):
        sim.command('robot1', 0.1, 0.0, 0.5)
    with pytest.raises(InputError, match='finite'):
        sim.command('robot1', float('nan'), 0.0)
    with pytest.raises(InputError, match='unknown robot'):
        sim.true_pose('ghost')


# ------------------------------------------------------------------ noise and initial error

def test_odometry_noise_is_bounded_uniform_and_drawn_once_per_time(tmp_path: Path) -> None:
    """Measured - true lies in the box of the scenario and fills it."""
    scenario = make_scenario(tmp_path)
    sim = FleetSimulator(scenario, trajectories_of(scenario), 8)
    errors = []
    for k in range(1, 2001):
        sim.command('robot1', 0.2, 0.1)
        sim.step_to(k * 0.1)
        measured = sim.measured_pose('robot1')
        np.testing.assert_array_equal(measured, sim.measured_pose('robot1'))
        true = sim.true_pose('robot1')
        errors.append([measured[0] - true[0], measured[1] - true[1],
                       wrap_angle(measured[2] - true[2])])
    errors = np.abs(np.array(errors))
    bound = np.array([0.01, 0.01, 0.02])
    assert np.all(errors <= bound + 1e-12)
    assert np.all(errors.max(axis=0) > 0.95 * bound)
    assert np.all(np.abs(errors.mean(axis=0) - bound / 2) < 0.05 * bound)


def test_initial_pose_is_first_waypoint_plus_error_in_segment_frame(tmp_path: Path) -> None:
    """q0 = A_0 + R(theta_0) [ex, ey], theta = theta_0 + eth, error inside the box."""
    scenario = make_scenario(tmp_path)
    traj = trajectories_of(scenario)
    heading = math.pi / 4   # robot2's first segment goes diagonally
    box = np.array([0.1, 0.15, math.radians(10.0)])
    drawn = []
    for seed in range(60):
        sim = FleetSimulator(scenario, traj, seed)
        error = np.array(sim.initial_error('robot2'))
        assert np.all(np.abs(error) <= box)
        pose = sim.true_pose('robot2')
        np.testing.assert_allclose(pose[:2], np.array([0.0, 3.0]) + rotation(heading)
                                   @ error[:2], atol=1e-15)
        assert pose[2] == pytest.approx(heading + error[2], abs=1e-15)
        # back in the segment frame L (eqs. 6-7) the error reads (ex, ey, eth)
        local = rotation(heading).T @ (pose[:2] - np.array([0.0, 3.0]))
        np.testing.assert_allclose(local, error[:2], atol=1e-14)
        drawn.append(error)
    drawn = np.abs(np.array(drawn))
    assert np.all(drawn.max(axis=0) > 0.7 * box)


# ------------------------------------------------------------------ determinism

def run(sim: FleetSimulator, steps: int, substeps: int = 1) -> np.ndarray:
    """Drive every robot with a fixed command schedule; return the true poses."""
    poses = []
    for k in range(steps):
        for index, robot in enumerate(sim.robots):
            sim.command(robot, 0.2 + 0.01 * index, 0.2 * math.sin(0.05 * k))
        for part in range(1, substeps + 1):
            sim.step_to(k * 0.1 + part * 0.1 / substeps)
        poses.append([sim.true_pose(robot) for robot in sim.robots]
                     + [sim.measured_pose(robot) for robot in sim.robots])
    return np.array(poses)


@pytest.mark.parametrize('slip_mode', ['random', 'extreme'])
@pytest.mark.parametrize('delay_mode', ['random', 'max'])
def test_same_seed_same_trajectories(tmp_path: Path, slip_mode: str, delay_mode: str) -> None:
    """Same seed => identical trajectories; another seed => different ones."""
    scenario = make_scenario(tmp_path)
    traj = trajectories_of(scenario)
    options = {'slip_mode': slip_mode, 'delay_mode': delay_mode}
    first = run(FleetSimulator(scenario, traj, 21, **options), 300)
    second = run(FleetSimulator(scenario, traj, 21, **options), 300)
    np.testing.assert_array_equal(first, second)
    other = run(FleetSimulator(scenario, traj, 22, **options), 300)
    assert np.abs(first - other).max() > 1e-3


class StepByStepSimulator(FleetSimulator):
    """The integration loop written with the module's functions, one call per operation."""

    def _integrate(self, state: Any, start: float, target: float) -> None:
        h = self.physics_step
        now = start
        x, y, theta = state.pose
        while now < target - 1e-9:
            self._arrivals(state, now)
            cell = self._cell(now)
            if cell != state.cell:
                mu_r, mu_l, area = self.field.coefficients(x, y, cell * h)
                state.cell, state.mu, state.area = cell, (mu_r, mu_l), area
            end = min(target, (cell + 1) * h)
            if state.pending and state.pending[0][0] < end:
                end = state.pending[0][0]
            _, v_hat, w_hat = state.command
            if v_hat != 0.0 or w_hat != 0.0:
                v, w = applied_velocity(v_hat, w_hat, state.mu[0], state.mu[1],
                                        state.track_gauge)
                x, y, theta = integrate_arc(x, y, theta, v, w, end - now)
                theta = wrap_angle(theta)
            now = end
        state.pose = [x, y, theta]


@pytest.mark.parametrize('slip_mode', ['random', 'extreme'])
@pytest.mark.parametrize('delay_mode', ['random', 'max'])
def test_written_out_loop_gives_the_same_floats_as_the_calls(
        tmp_path: Path, slip_mode: str, delay_mode: str) -> None:
    """The inlined loop equals eq. 5 and the arc called step by step, bit for bit."""
    scenario = make_scenario(tmp_path)
    traj = trajectories_of(scenario)
    options = {'slip_mode': slip_mode, 'delay_mode': delay_mode}
    for substeps in (1, 3):
        fast = run(FleetSimulator(scenario, traj, 5, **options), 400, substeps)
        reference = run(StepByStepSimulator(scenario, traj, 5, **options), 400, substeps)
        np.testing.assert_array_equal(fast, reference)
        assert np.abs(fast[-1] - fast[0]).max() > 1.0     # the robots moved, across areas


def test_adding_a_robot_leaves_the_others_unchanged(tmp_path: Path) -> None:
    """One stream per robot and purpose: robot1 alone moves exactly as with robot2."""
    scenario = make_scenario(tmp_path)
    traj = trajectories_of(scenario)
    alone = run(FleetSimulator(scenario, traj, 9, robots=['robot1']), 200)
    both = run(FleetSimulator(scenario, traj, 9), 200)
    np.testing.assert_array_equal(alone[:, 0], both[:, 0])
    np.testing.assert_array_equal(alone[:, 1], both[:, 2])


def test_result_does_not_depend_on_how_time_is_split(tmp_path: Path) -> None:
    """Slip is held on an absolute grid and arrivals are breakpoints: step_to splits agree."""
    scenario = make_scenario(tmp_path)
    traj = trajectories_of(scenario)
    coarse = run(FleetSimulator(scenario, traj, 10), 300)
    fine = run(FleetSimulator(scenario, traj, 10), 300, substeps=4)
    np.testing.assert_allclose(coarse[:, :2], fine[:, :2], atol=1e-9)


def mixed_scenario(tmp_path: Path) -> Scenario:
    """Return BASE as a mixed fleet: robot2 of a 'wide' type (other gauge, delay, noise)."""
    document = copy.deepcopy(BASE)
    shared = {key: document.pop(key)
              for key in ('robot', 'nominal_speed_mps', 'limits', 'initial_error')}
    control = document.pop('control')
    per_type = {key: value for key, value in control.items() if key != 'sampling_time_s'}
    small = {**copy.deepcopy(shared), 'control': dict(per_type)}
    wide = copy.deepcopy(small)
    wide['robot']['track_gauge_m'] = 0.6
    wide['robot']['footprint_width_m'] = 0.7
    wide['control'].update(max_delay_s=0.2, odometry_noise_xy_m=0.03,
                           odometry_noise_theta_rad=0.04)
    wide['initial_error'] = {'x_m': 0.2, 'y_m': 0.25, 'theta_deg': 12.0}
    document['control'] = {'sampling_time_s': control['sampling_time_s']}
    document['robot_types'] = {'small': small, 'wide': wide}
    document['robots'][0]['type'] = 'small'
    document['robots'][1]['type'] = 'wide'
    path = tmp_path / 'mixed.yaml'
    path.write_text(yaml.safe_dump(document), encoding='utf-8')
    return load_scenario(path)


def test_a_mixed_fleet_simulates_each_robot_with_its_own_type(tmp_path: Path) -> None:
    """Gauge (eq. 5), delay, odometry noise and initial-error box are each robot's type's."""
    scenario = mixed_scenario(tmp_path)
    trajectories = {robot.name: TimedTrajectory.from_waypoints(robot.waypoints, 0.2)
                    for robot in scenario.robots}
    sim = FleetSimulator(scenario, trajectories, 5, delay_mode='max', initial_error=False)
    # The command arrives after each type's own tau_max.
    assert sim.command('robot1', 0.2, 0.0, 0.0) == pytest.approx(0.4)
    assert sim.command('robot2', 0.2, 0.0, 0.0) == pytest.approx(0.2)
    sim.step_to(0.5)
    for name, gauge in (('robot1', G), ('robot2', 0.6)):
        state = sim._robots[name]
        mu_r, mu_l = state.mu
        assert sim.applied_velocity(name) == pytest.approx(
            applied_velocity(0.2, 0.0, mu_r, mu_l, gauge))
    # Odometry noise stays inside each type's bound, and reaches near it.
    deviations = {'robot1': [], 'robot2': []}
    for k in range(400):
        sim.step_to(0.5 + 0.1 * (k + 1))
        for name in deviations:
            deviations[name].append(np.abs(sim.measured_pose(name) - sim.true_pose(name)))
    for name, bound in (('robot1', (0.01, 0.01, 0.02)), ('robot2', (0.03, 0.03, 0.04))):
        largest = np.max(np.array(deviations[name]), axis=0)
        assert np.all(largest <= np.array(bound) + 1e-12), (name, largest)
        assert np.all(largest >= 0.9 * np.array(bound)), (name, largest)
    # The initial-error box is each type's: robot2's draws may exceed robot1's box.
    offsets = []
    for seed in range(40):
        start = FleetSimulator(scenario, trajectories, seed).initial_error('robot2')
        offsets.append(np.abs(start))
    assert np.max(np.array(offsets), axis=0)[0] > 0.1
    assert np.all(np.max(np.array(offsets), axis=0) <= [0.2, 0.25, math.radians(12.0)])
