# The Chalmers 2023 self-driving e-scooter (Xiaomi Mi Electric Scooter Pro 2), simulated.
# S1 = "The Development of a Self-Driving E-scooter" (Chalmers bachelor thesis 2023,
# Project Autobike). Angles in degrees where the source gives degrees; everything else SI.
format_version: 1
name: "E-scooter (Xiaomi Mi Pro 2, Chalmers 2023), simulated"
vehicle:
  kind: escooter
  inertia_front_kg_m2: 0.039   # S1 appendix C simulation parameters
  r_wheel_m: 0.1079            # S1 table 2 / appendix C
  h_m: 0.23                    # S1 appendix C (eq. (13) gives 0.2352 from the parts)
  lr_m: 0.4401                 # S1 eq. (13): a = 0.4401
  lf_m: 0.4399                 # S1 appendix C: 0.88 - 0.4401 (wheelbase b = 0.88, table 2)
  c_m: 0.03                    # S1 appendix C: trail
  m_kg: 18.2                   # S1 appendix C
  lambda_deg: 78.7             # S1 table 2: fork axis angle
  imu_height_m: 0.23           # S1 appendix C: IMU_height
  imu_offset_x_m: 0.0          # S1 appendix C: IMU offsets 0
  imu_offset_y_m: 0.0
  gps_offset_x_m: 0.0          # S1 appendix C: GPS offsets 0
  gps_offset_y_m: 0.0
  com_parts:                   # S1 tables 1-2, eq. (13): x forward, z up
    - {name: steering bar, mass_kg: 0.9, x_m: 0.7516, z_m: 0.7632}
    - {name: steering handle, mass_kg: 0.7, x_m: 0.6832, z_m: 1.1065}
    - {name: control box, mass_kg: 3.7, x_m: 0.42, z_m: 0.23}
    - {name: base with wheels, mass_kg: 12.5, x_m: 0.41, z_m: 0.15}
motors:
  drive:                       # VESC 6 in the front hub (S1 appendix B)
    gear_ratio: 2.769          # the team's VESC config file (REFERENCE.md 2; S1 measured 16:1 on the rpm readout)
    motor_poles: 14            # the team's VESC config file
    max_wheel_speed_rad_s: 56.0  # S1: about 56 rad/s, about 22 km/h
    max_current_a: 60.0        # VESC 6: operating current 60 A (S1 appendix B)
    max_brake_current_a: 30.0  # our choice: half the drive limit
    # the VESC's own battery and temperature limits: the team's VESC config file
    # (../shared/reference/vesc-configs/scooter; `scooterdeck config import-vesc` maps them)
    battery_cut_start_v: 34.0  # l_battery_cut_start: below it the supervisor warns
    battery_cut_end_v: 30.0    # l_battery_cut_end: below it a run stops ("battery")
    fet_temp_start_c: 85.0     # l_temp_fet_start: warns
    fet_temp_end_c: 100.0      # l_temp_fet_end: stops
    motor_temp_start_c: 85.0   # l_temp_motor_start: warns
    motor_temp_end_c: 100.0    # l_temp_motor_end: stops
  steering:                    # Transmotec SD3039 + ESCON 50/5 in speed mode (S1 appendix B)
    gearbox_ratio: 100.0       # S1 appendix B: 100:1 gearbox
    encoder_counts_per_rev: 14 # S1 appendix B: 14 counts per revolution
    pulley_ratio: 1.0          # not given in S1; set to the built belt pulley
    max_steer_angle_deg: 30.0  # balancing controller's steering limit (S1 fig. 68); our value
    max_steer_rate_rad_s: 3.0  # our value: about 30 rpm at the 100:1 output
    time_constant_s: 0.02      # our estimate of the ESCON speed loop lag
control:
  active: pd
  balance: {kp: 1.0, kd: 3.0}          # S1 hardware tests: Kp = 1, Kd = 3
  roll_tracking: {outer_kp: 1.3, inner_kp: 3.0, inner_kd: 0.0, max_roll_ref_deg: 15.0}  # S1 4.1: outer P 1.3, inner P 3, no extra damping
  speed_pi: {kp: 8.0, ki: 2.0, integral_limit_a: 15.0}  # our tuning for the drive motor
  path_lqr: {q_lateral: 1.0, q_heading: 1.0, r: 1.0}    # Autobike's LQR form; our weights
tasks:
  imu_period_s: 0.01           # S1 / Autobike: Ts = 0.01 s
  gnss_period_s: 0.1           # ZED-F9P at 10 Hz
  control_period_s: 0.01       # Autobike Kalman Ts = 0.01 s
  telemetry_period_s: 0.05
  recorder_flush_period_s: 1.0
trajectory:
  shape: {kind: circle, radius_m: 5.0}  # Autobike's abort trajectory: a 5 m radius circle
  reference_speed_m_s: 2.5
calibration:
  gyro: {method: none}
  accel: {method: none}
  steering_encoder: {zero_counts: 0, method: none}
safety:
  max_roll_deg: 30.0
  steer_stop_limit_deg: 35.0
  start_max_roll_deg: 20.0     # older Autobike Python stack: |roll| <= 20 deg before start
  start_max_steer_deg: 20.0    # same: |steer| <= 20 deg
  heartbeat_timeout_s: 0.5     # ROS 2 cmd_vel_timeout / twist_mux 0.5 s (REFERENCE.md 6)
  max_loop_overruns: 10        # older Autobike Python stack: abort after 10 overruns
  max_speed_m_s: 6.0
  estop_requires_token: false
sensors:
  # From Autobike's e-scooter logs of 1 June (autobike-logs/escooter-test-session-01-06-*):
  # the gyro's yaw rate follows -v * delta_log / b (correlation below -0.5, magnitude ratio
  # 0.5..2), so this scooter's encoder counts grow steering RIGHT: sign -1. The IMU reads
  # in body axes (a_y holds -h phi_ddot and +v psi_dot with an x-forward, y-left, z-up
  # IMU's signs), and Speed VESC is the wheel's rad/s (scale 1).
  steering_encoder_sign: -1
  imu_axes: ["+x", "+y", "+z"]
  wheel_speed_scale: 1.0
drivers:
  imu: {kind: sim}
  gnss: {kind: sim}
  steering: {kind: sim}
  drive: {kind: sim}
  estop: {kind: sim}
simulation:
  physics_rate_hz: 1000.0
  seed: 0
