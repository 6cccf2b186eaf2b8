# The paper's 3-robot experiment (Sect. IV, Table I), as closely as the paper allows.
# Schema: docs/scenario.md. Values the paper does not give are marked CHOSEN, with why.
name: paper_indoor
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
environment:                     # paper: an indoor space with three slip areas
  bounds_m: [[0.0, 0.0], [20.0, 12.0]]
  slip_variation_period_s: 5.0   # CHOSEN: how fast the coefficients wander in an area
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
  # Two crossings (robot2 x robot3 near (10, 7), robot2 x robot1 at (6, 2)) and a close,
  # near-parallel stretch (robot1 and robot3 heading east 1.0-2.3 m apart from x = 12).
  - name: robot1
    waypoints_m: [[1.0, 2.0], [8.0, 2.0], [12.0, 5.5], [19.0, 5.5]]
  - name: robot2
    waypoints_m: [[10.0, 11.0], [10.0, 6.5], [6.0, 3.5], [6.0, 0.4]]
  - name: robot3
    waypoints_m: [[1.0, 9.0], [7.0, 9.0], [11.0, 6.3], [19.0, 7.8]]
