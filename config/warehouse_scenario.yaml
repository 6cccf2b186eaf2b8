# A warehouse for route mode (docs/route-mode.md, "End-to-end run"): 20 robots of the
# paper's type (robot, control, limits, initial_error and tube as config/paper_scenario.yaml,
# so the shipped tube applies and comes from the tube cache) parked at stations of a grid of
# aisles, in drive-through bays. Schema: docs/scenario.md. Each robot's waypoints_m are its
# parking pose and its bay's exit corner: the simulation starts it heading along its lay-by,
# as it will leave, and `offline` makes a delays file for the trackers and the simulation;
# in route mode only its tube is used, and every task's route comes from `warehouse`
# (skidsync_ros/core/online/tasks.py) at run time.
name: warehouse_6x3
robot:
  footprint_width_m: 0.50        # paper: 0.50 x 0.70 m footprint => 2 gamma = 0.86 m
  footprint_length_m: 0.70
  track_gauge_m: 0.45            # CHOSEN: G, tracks inset 2.5 cm in a 0.50 m body
  gear_radius_m: 0.08            # CHOSEN: R (cancels in eq. 5; used for motor speeds, eq. 3)
nominal_speed_mps: 0.2           # paper: vD = 0.2 m/s
control:
  sampling_time_s: 0.1           # CHOSEN: Ts = 0.1 s (10 Hz remote control)
  max_delay_s: 0.4               # paper Table I: tau in [0, 400 ms]
  # DEPARTURE (docs/paper-deviations.md): the paper's +-25 % slip band cannot be certified
  # by our LMIs together with tau_max = 0.4 s, |w| <= 35 deg/s, the departure transient
  # and 6 deg/s feed-forward turning (offline names control.slip_band as the bound that is
  # too tight). +-12 % is the band we certify (slip treated at the four corners of the box).
  slip_band: 0.12
  odometry_noise_xy_m: 0.002     # CHOSEN: bound per axis of the odometry noise
  odometry_noise_theta_rad: 0.002
limits:                          # paper Table I
  error_x_m: 0.35
  error_y_m: 0.45
  error_theta_deg: 60.0
  speed_min_mps: 0.0
  speed_max_mps: 0.4
  yaw_rate_max_degps: 35.0
initial_error:                   # CHOSEN: the paper says only "randomly varied"
  x_m: 0.03
  y_m: 0.03
  theta_deg: 2.0
tube:
  corner_level_max: 3.0          # CHOSEN: constraints hold up to 3x the tube level (departure)
  max_turn_rate_degps: 6.0       # CHOSEN: corners become arcs of radius vD / 6 deg/s = 1.9 m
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
  # 20 robots parked in 20 of the 30 bays (docs/route-mode.md, "End-to-end run"): the
  # bay above every x segment (s0, s2, ..., s28) and the bay below every third one
  # (s1, s7, s13, s19, s25). Waypoints: the parking pose and the bay's exit corner, so the
  # simulation starts each robot heading along its lay-by (+x), as it will leave.
  - name: robot1            # station s0
    waypoints_m: [[8.0, 5.0], [11.0, 5.0]]
  - name: robot2            # station s2
    waypoints_m: [[24.0, 5.0], [27.0, 5.0]]
  - name: robot3            # station s4
    waypoints_m: [[40.0, 5.0], [43.0, 5.0]]
  - name: robot4            # station s6
    waypoints_m: [[56.0, 5.0], [59.0, 5.0]]
  - name: robot5            # station s8
    waypoints_m: [[72.0, 5.0], [75.0, 5.0]]
  - name: robot6            # station s10
    waypoints_m: [[8.0, 21.0], [11.0, 21.0]]
  - name: robot7            # station s12
    waypoints_m: [[24.0, 21.0], [27.0, 21.0]]
  - name: robot8            # station s14
    waypoints_m: [[40.0, 21.0], [43.0, 21.0]]
  - name: robot9            # station s16
    waypoints_m: [[56.0, 21.0], [59.0, 21.0]]
  - name: robot10           # station s18
    waypoints_m: [[72.0, 21.0], [75.0, 21.0]]
  - name: robot11           # station s20
    waypoints_m: [[8.0, 37.0], [11.0, 37.0]]
  - name: robot12           # station s22
    waypoints_m: [[24.0, 37.0], [27.0, 37.0]]
  - name: robot13           # station s24
    waypoints_m: [[40.0, 37.0], [43.0, 37.0]]
  - name: robot14           # station s26
    waypoints_m: [[56.0, 37.0], [59.0, 37.0]]
  - name: robot15           # station s28
    waypoints_m: [[72.0, 37.0], [75.0, 37.0]]
  - name: robot16           # station s1
    waypoints_m: [[8.0, -5.0], [11.0, -5.0]]
  - name: robot17           # station s7
    waypoints_m: [[56.0, -5.0], [59.0, -5.0]]
  - name: robot18           # station s13
    waypoints_m: [[24.0, 11.0], [27.0, 11.0]]
  - name: robot19           # station s19
    waypoints_m: [[72.0, 11.0], [75.0, 11.0]]
  - name: robot20           # station s25
    waypoints_m: [[40.0, 27.0], [43.0, 27.0]]
