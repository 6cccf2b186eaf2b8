# A mixed warehouse for route mode (docs/route-mode.md, "End-to-end run, mixed fleet"):
# the layout, floor and parking bays of config/warehouse_scenario.yaml, its 20 robots now of
# two types (docs/scenario.md, "Robot types", as config/examples/mixed_scenario.yaml):
# `paper`, the paper's robot (0.50 x 0.70 m body, gamma = 0.4301 m), and `large`, a
# 0.70 x 0.90 m body on the same tracks (gamma = sqrt(0.35^2 + 0.45^2) = 0.5701 m). Both
# types keep the paper robot's tracks, speed, bounds and tube options, so each type's tube
# is synthesised (and cached) under its own sections. A pair keeps gamma_i + gamma_j:
# 0.8602 m for two paper robots, 1.0002 m for a mixed pair, 1.1402 m for two large ones.
# Every second robot (robot2, robot4, ..., robot20) is large. The delays file:
#   offline config/warehouse_mixed_scenario.yaml -o warehouse_mixed_delays.yaml \
#       --nonlinear-check warn
# (the paper tube breaks the nonlinear check as in config/paper_scenario.yaml). In route
# mode only the tubes are used; every task's route comes from `warehouse`
# (skidsync_ros/core/online/tasks.py) at run time.
name: warehouse_mixed_6x3

control:
  sampling_time_s: 0.1           # Ts: one control period for the whole fleet

robot_types:
  paper:                         # the paper robot (config/warehouse_scenario.yaml)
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
  large:                         # a wider, longer body on the same tracks
    robot:
      footprint_width_m: 0.70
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

environment:                     # the grid spans [0, 80] x [0, 32] m, bays 5 m off it
  bounds_m: [[-5.0, -10.0], [85.0, 42.0]]
  slip_variation_period_s: 5.0
  default_mu: 1.0
  default_variation: 0.05
  areas:                         # CHOSEN: the paper's three areas, as bands across the grid
    - name: loading
      polygon_m: [[-5.0, -10.0], [28.0, -10.0], [28.0, 42.0], [-5.0, 42.0]]
      mu_left: 1.0
      mu_right: 1.0
      variation: 0.12
    - name: racks
      polygon_m: [[28.0, -10.0], [56.0, -10.0], [56.0, 42.0], [28.0, 42.0]]
      mu_left: 0.97
      mu_right: 1.03
      variation: 0.09
    - name: dispatch
      polygon_m: [[56.0, -10.0], [85.0, -10.0], [85.0, 42.0], [56.0, 42.0]]
      mu_left: 0.95
      mu_right: 0.95
      variation: 0.07
# Read by `experiment --routes online` only (the scenario loader leaves it to other tools):
# Warehouse(columns, rows, spacing, spur, bay) of skidsync_ros/core/online/tasks.py.
warehouse:
  columns: 6
  rows: 3
  spacing_m: 16.0
  spur_m: 5.0
  bay_m: 6.0
robots:
  # The stations of config/warehouse_scenario.yaml; every second robot is large.
  - name: robot1      # station s0
    type: paper
    waypoints_m: [[8.0, 5.0], [11.0, 5.0]]
  - name: robot2      # station s2
    type: large
    waypoints_m: [[24.0, 5.0], [27.0, 5.0]]
  - name: robot3      # station s4
    type: paper
    waypoints_m: [[40.0, 5.0], [43.0, 5.0]]
  - name: robot4      # station s6
    type: large
    waypoints_m: [[56.0, 5.0], [59.0, 5.0]]
  - name: robot5      # station s8
    type: paper
    waypoints_m: [[72.0, 5.0], [75.0, 5.0]]
  - name: robot6      # station s10
    type: large
    waypoints_m: [[8.0, 21.0], [11.0, 21.0]]
  - name: robot7      # station s12
    type: paper
    waypoints_m: [[24.0, 21.0], [27.0, 21.0]]
  - name: robot8      # station s14
    type: large
    waypoints_m: [[40.0, 21.0], [43.0, 21.0]]
  - name: robot9      # station s16
    type: paper
    waypoints_m: [[56.0, 21.0], [59.0, 21.0]]
  - name: robot10     # station s18
    type: large
    waypoints_m: [[72.0, 21.0], [75.0, 21.0]]
  - name: robot11     # station s20
    type: paper
    waypoints_m: [[8.0, 37.0], [11.0, 37.0]]
  - name: robot12     # station s22
    type: large
    waypoints_m: [[24.0, 37.0], [27.0, 37.0]]
  - name: robot13     # station s24
    type: paper
    waypoints_m: [[40.0, 37.0], [43.0, 37.0]]
  - name: robot14     # station s26
    type: large
    waypoints_m: [[56.0, 37.0], [59.0, 37.0]]
  - name: robot15     # station s28
    type: paper
    waypoints_m: [[72.0, 37.0], [75.0, 37.0]]
  - name: robot16     # station s1
    type: large
    waypoints_m: [[8.0, -5.0], [11.0, -5.0]]
  - name: robot17     # station s7
    type: paper
    waypoints_m: [[56.0, -5.0], [59.0, -5.0]]
  - name: robot18     # station s13
    type: large
    waypoints_m: [[24.0, 11.0], [27.0, 11.0]]
  - name: robot19     # station s19
    type: paper
    waypoints_m: [[72.0, 11.0], [75.0, 11.0]]
  - name: robot20     # station s25
    type: large
    waypoints_m: [[40.0, 27.0], [43.0, 27.0]]
