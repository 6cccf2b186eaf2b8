"""
Test fixtures: small, hand-made delays data for node and scheduler tests.

The gain here is a plain proportional tracking law (not a synthesised one) so that node
tests do not depend on the LMI synthesis; the real gain is tested in test_tube.py.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from skidsync_ros.core.common.intervals import negate_intervals
from skidsync_ros.core.io.delays import DelaysData, Interval, TubeData
from skidsync_ros.core.common.trajectory import TimedTrajectory


def proportional_gain(delay_steps: int, k_x: float = 0.5, k_y: float = 0.4,
                      k_theta: float = 1.0) -> np.ndarray:
    """Return K acting on the error only: dv = -k_x ex, dw = -k_y ey - k_th eth."""
    gain = np.zeros((2, 3 + 2 * delay_steps))
    gain[0, 0] = -k_x
    gain[1, 1] = -k_y
    gain[1, 2] = -k_theta
    return gain


def make_delays(waypoints: dict[str, list[list[float]]],
                windows: Optional[dict[tuple[str, str], list[Interval]]] = None,
                speed: float = 0.2, delay_steps: int = 4,
                sampling_time: float = 0.1) -> DelaysData:
    """Build a consistent DelaysData for the given robots and windows."""
    robots = list(waypoints)
    n = len(robots)
    windows = dict(windows or {})
    lower = np.zeros((n, n))
    upper = np.zeros((n, n))
    full: dict[tuple[str, str], list[Interval]] = {}
    for (first, second), intervals in windows.items():
        full[(first, second)] = list(intervals)
        full[(second, first)] = negate_intervals(intervals)
    for (first, second), intervals in full.items():
        i, j = robots.index(first), robots.index(second)
        lower[i, j] = min(lo for lo, _ in intervals)
        upper[i, j] = max(hi for _, hi in intervals)
    dim = 3 + 2 * delay_steps
    shape_matrix = np.diag([1 / 0.2 ** 2, 1 / 0.3 ** 2, 1 / 0.5 ** 2] + [1 / 0.2 ** 2] * (dim - 3))
    trajectories = {name: TimedTrajectory.from_waypoints(np.asarray(points), speed)
                    for name, points in waypoints.items()}
    return DelaysData(
        robots=robots, gamma=0.4301, safety_distance=0.8602, nominal_speed=speed,
        sampling_time=sampling_time, delay_steps=delay_steps, track_gauge=0.45,
        gear_radius=0.08, delta_lower=lower, delta_upper=upper, windows=full,
        trajectories=trajectories,
        tube_levels={name: np.array([[0.0, 1.0]]) for name in robots},
        tube=TubeData(gain=proportional_gain(delay_steps), shape_matrix=shape_matrix,
                      xy_shape=np.diag([0.2 ** 2, 0.3 ** 2]), contraction=0.95,
                      margin=0.05, corner_level_max=4.0),
        error_box=(0.35, 0.45, np.radians(60.0)), speed_min=0.0, speed_max=0.4,
        yaw_rate_max=np.radians(35.0), method='exact', scenario_name='fixture',
        scenario_digest='fixture')


def small_scenario(name: str, robots: list[dict[str, Any]],
                   environment: Optional[dict[str, Any]] = None) -> dict[str, Any]:
    """
    Return a small, fast scenario document (a parsed YAML mapping, fresh each call).

    Table I limits and the shipped scenario's tube options, with a 0.2 s delay and a
    two-value lambda grid so that its synthesis takes seconds.
    """
    return {
        'name': name,
        'robot': {'footprint_width_m': 0.5, 'footprint_length_m': 0.7,
                  'track_gauge_m': 0.45, 'gear_radius_m': 0.08},
        'nominal_speed_mps': 0.2,
        'control': {'sampling_time_s': 0.1, 'max_delay_s': 0.2, 'slip_band': 0.1,
                    'odometry_noise_xy_m': 0.002, 'odometry_noise_theta_rad': 0.002},
        'limits': {'error_x_m': 0.35, 'error_y_m': 0.45, 'error_theta_deg': 60.0,
                   'speed_min_mps': 0.0, 'speed_max_mps': 0.4, 'yaw_rate_max_degps': 35.0},
        'initial_error': {'x_m': 0.03, 'y_m': 0.03, 'theta_deg': 2.0},
        'tube': {'corner_level_max': 3.0, 'max_turn_rate_degps': 6.0,
                 'lambda_grid': [0.95, 0.97], 'level_excess_ratio': 0.25},
        'environment': environment or {
            'bounds_m': [[0.0, 0.0], [20.0, 12.0]], 'slip_variation_period_s': 5.0,
            'default_mu': 1.0, 'default_variation': 0.05, 'areas': []},
        'robots': robots,
    }
