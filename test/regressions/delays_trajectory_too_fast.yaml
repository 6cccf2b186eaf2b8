# Regression: a trajectory faster than limits.speed_max
# Before the fix: accepted (20 m in 10 s at speed_max 0.4 m/s).
# Found by: review of the parser against docs/delays-file.md
# expect: InputError trajectories.r1
# message: segment 0 needs 2 m/s
/**:
  ros__parameters:
    format_version: 1
    scenario_name: fixture
    scenario_digest: fixture
    method: exact
    robots: [r1, r2]
    gamma: 0.4301
    safety_distance: 0.8602
    nominal_speed: 0.2
    sampling_time: 0.1
    delay_steps: 0
    track_gauge: 0.45
    gear_radius: 0.08
    delta_lower: [0.0, -9.688, -9.688, 0.0]
    delta_upper: [0.0, 9.688, 9.688, 0.0]
    windows:
      r1:
        r2: [-9.688, 9.688]
      r2:
        r1: [-9.688, 9.688]
    tube:
      xy: [0.04000000000000001, 0.0, 0.0, 0.09]
      K: [-0.5, 0.0, 0.0, 0.0, -0.4, -1.0]
      K_shape: [2, 3]
      P: [24.999999999999996, 0.0, 0.0, 0.0, 11.11111111111111, 0.0, 0.0, 0.0, 4.0]
      P_shape: [3, 3]
      lambda: 0.95
      margin: 0.05
      corner_level_max: 4.0
    trajectories:
      r1: [0.0, 0.0, 0.0, 20.0, 0.0, 10.0]
      r2: [10.0, -10.0, 0.0, 10.0, 10.0, 100.0]
    tube_levels:
      r1: [0.0, 1.0]
      r2: [0.0, 1.0]
    limits:
      error_box: [0.35, 0.45, 1.0471975511965976]
      speed_min: 0.0
      speed_max: 0.4
      yaw_rate_max: 0.6108652381980153
