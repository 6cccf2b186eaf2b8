# A mixed fleet: the paper's robot and a larger one on the same tracks (docs/scenario.md,
# "Robot types"). The floor, the loop and the first type are those of
# config/paper_scenario.yaml; the second type has a 0.70 x 0.90 m body, so gamma =
# sqrt(0.35^2 + 0.45^2) = 0.5701 m against the paper robot's 0.4301 m. Its tracks, speed,
# bounds and tube options are the paper robot's, so its tube is the same (it is still
# synthesised, and cached, under its own sections). A pair keeps gamma_i + gamma_j:
# 0.8602 m for two paper robots, 1.0002 m for a mixed pair, 1.1402 m for two large ones
# (offline config/examples/mixed_scenario.yaml -o mixed_delays.yaml --nonlinear-check warn
# prints them; the paper tube breaks the nonlinear check as in config/paper_scenario.yaml).
name: mixed_indoor

control:
  sampling_time_s: 0.1           # Ts: one control period for the whole fleet

robot_types:
  paper:
    robot:
      footprint_width_m: 0.50
      footprint_length_m: 0.70
      track_gauge_m: 0.45
      gear_radius_m: 0.08
    nominal_speed_mps: 0.2
    control:
      max_delay_s: 0.4
      slip_band: 0.12
      odometry_noise_xy_m: 0.002
      odometry_noise_theta_rad: 0.002
    limits:
      error_x_m: 0.35
      error_y_m: 0.45
      error_theta_deg: 60.0
      speed_min_mps: 0.0
      speed_max_mps: 0.4
      yaw_rate_max_degps: 35.0
    initial_error:
      x_m: 0.03
      y_m: 0.03
      theta_deg: 2.0
    tube:
      corner_level_max: 3.0
      max_turn_rate_degps: 6.0
      lambda_grid: [0.95, 0.96, 0.97, 0.98]
      level_excess_ratio: 0.25
  large:
    robot:
      footprint_width_m: 0.70    # a wider, longer body on the same tracks
      footprint_length_m: 0.90
      track_gauge_m: 0.45
      gear_radius_m: 0.08
    nominal_speed_mps: 0.2
    control:
      max_delay_s: 0.4
      slip_band: 0.12
      odometry_noise_xy_m: 0.002
      odometry_noise_theta_rad: 0.002
    limits:
      error_x_m: 0.35
      error_y_m: 0.45
      error_theta_deg: 60.0
      speed_min_mps: 0.0
      speed_max_mps: 0.4
      yaw_rate_max_degps: 35.0
    initial_error:
      x_m: 0.03
      y_m: 0.03
      theta_deg: 2.0
    tube:
      corner_level_max: 3.0
      max_turn_rate_degps: 6.0
      lambda_grid: [0.95, 0.96, 0.97, 0.98]
      level_excess_ratio: 0.25

environment:                     # the paper's indoor space
  bounds_m: [[0.0, 0.0], [20.0, 12.0]]
  slip_variation_period_s: 5.0
  default_mu: 1.0
  default_variation: 0.05
  areas:
    - name: corridor
      polygon_m: [[0.0, 0.0], [7.0, 0.0], [7.0, 12.0], [0.0, 12.0]]
      mu_left: 1.0
      mu_right: 1.0
      variation: 0.12
    - name: lab
      polygon_m: [[7.0, 0.0], [13.0, 0.0], [13.0, 12.0], [7.0, 12.0]]
      mu_left: 0.97
      mu_right: 1.03
      variation: 0.09
    - name: hall
      polygon_m: [[13.0, 0.0], [20.0, 0.0], [20.0, 12.0], [13.0, 12.0]]
      mu_left: 0.95
      mu_right: 0.95
      variation: 0.07

robots:
  # The paper's three routes, robot2 now a large robot, and a fourth (large) robot that
  # crosses robot1's and robot3's routes on its way north along x = 15.
  - name: robot1
    type: paper
    waypoints_m: [[1.0, 2.0], [8.0, 2.0], [12.0, 5.5], [19.0, 5.5]]
  - name: robot2
    type: large
    waypoints_m: [[10.0, 11.0], [10.0, 6.5], [6.0, 3.5], [6.0, 0.6]]
  - name: robot3
    type: paper
    waypoints_m: [[1.0, 9.0], [7.0, 9.0], [11.0, 6.3], [19.0, 7.8]]
  - name: robot4
    type: large
    waypoints_m: [[15.0, 0.8], [15.0, 11.2]]
