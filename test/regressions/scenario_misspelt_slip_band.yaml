# Regression: a misspelt optional key (slipband)
# Before the fix: accepted, the key ignored: the tube was synthesised for the
# default band 0.25 instead of the intended 0.4.
# Found by: hypothesis mutation fuzzing of parse_scenario (test_scenario.py)
# expect: InputError control.slipband
# message: did you mean 'slip_band'
name: minimal_crossing
robot: {footprint_width_m: 0.5, footprint_length_m: 0.7, track_gauge_m: 0.45, gear_radius_m: 0.08}
nominal_speed_mps: 0.2
control: {sampling_time_s: 0.1, max_delay_s: 0.4, odometry_noise_xy_m: 0.01, odometry_noise_theta_rad: 0.01,
  slipband: 0.4}
limits: {error_x_m: 0.35, error_y_m: 0.45, error_theta_deg: 60.0, speed_min_mps: 0.0, speed_max_mps: 0.4,
  yaw_rate_max_degps: 35.0}
initial_error: {x_m: 0.1, y_m: 0.1, theta_deg: 10.0}
tube:
  corner_level_max: 6.0
  lambda_grid: [0.8, 0.85, 0.88, 0.91, 0.93, 0.95, 0.965, 0.975, 0.985, 0.992]
  level_excess_ratio: 0.25
environment:
  bounds_m:
  - [-2.0, -12.0]
  - [22.0, 12.0]
  slip_variation_period_s: 30.0
  default_mu: 1.0
  default_variation: 0.1
  areas:
  - name: wet_patch
    polygon_m:
    - [8.0, -2.0]
    - [12.0, -2.0]
    - [12.0, 2.0]
    - [8.0, 2.0]
    mu_left: 0.9
    mu_right: 1.1
    variation: 0.1
robots:
- name: r1
  waypoints_m:
  - [0.0, 0.0]
  - [20.0, 0.0]
- name: r2
  waypoints_m:
  - [10.0, -10.0]
  - [10.0, 10.0]
