# Robot geometry, limits, and sensor extrinsics/intrinsics (stack.drivers.sim.config.RobotConfig).
# Frames follow REP-103/105: base_link on the ground between the wheels, x forward, y left, z up.
# Extrinsics are base_link -> sensor frame: xyz_m and fixed-axis roll/pitch/yaw rpy_rad.
base:
  length_m: 0.6
  width_m: 0.45
  height_m: 0.3
  ground_clearance_m: 0.06
  mass_kg: 25.0
  com_height_m: 0.17        # batteries low in the chassis (box centre: 0.21 m)
  wheel_radius_m: 0.1
  wheel_separation_m: 0.38
limits:
  max_speed_mps: 1.5
  max_reverse_speed_mps: 0.5
  max_yaw_rate_radps: 1.5
  max_accel_mps2: 1.0
  max_decel_mps2: 2.0
  max_yaw_accel_radps2: 3.0
  # emergency braking (zero command, timeout, lost command source): 0.51 g, within the motors'
  # 6.8 m/s^2, the tyres' ~8 m/s^2 and the 14 m/s^2 that would tip the robot forward
  estop_decel_mps2: 5.0
  estop_yaw_decel_radps2: 10.0
  cmd_timeout_s: 0.2
lidar:                      # Livox Mid-360-like
  rate_hz: 10.0
  points_per_s: 200000
  fov_min_deg: -7.0
  fov_max_deg: 52.0
  max_range_m: 40.0
  range_noise_std_m: 0.02
  extrinsics: {xyz_m: [0.12, 0.0, 0.48], rpy_rad: [0.0, 0.0, 0.0]}
imu:                        # 200 Hz, densities per sqrt(Hz) as on a MEMS datasheet
  rate_hz: 200.0
  accel_noise_density_mps2_per_rthz: 0.002
  accel_bias_random_walk_mps3_per_rthz: 0.0003
  gyro_noise_density_radps_per_rthz: 0.00017
  gyro_bias_random_walk_radps2_per_rthz: 0.00002
  extrinsics: {xyz_m: [0.05, -0.03, 0.25], rpy_rad: [0.0, 0.0, 0.0]}
camera:
  rate_hz: 10.0
  width_px: 640
  height_px: 480
  fov_y_deg: 60.0
  ground_truth: true
  # stereo depth registered to the rgb image (RealSense D455-like): /camera/depth/image_raw
  depth: {enabled: true, min_range_m: 0.4, max_range_m: 6.0, noise_std_at_1m_m: 0.002}
  extrinsics: {xyz_m: [0.28, 0.0, 0.42], rpy_rad: [0.0, 0.15, 0.0]}
