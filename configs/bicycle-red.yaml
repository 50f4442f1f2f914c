# Project Autobike's "red" bicycle as simulated in S1 (Chalmers 2023 thesis, appendix C).
format_version: 1
name: "Red bicycle (Project Autobike), simulated"
vehicle:
  kind: bicycle
  inertia_front_kg_m2: 0.245   # S1 appendix C, red bike
  r_wheel_m: 0.311             # S1 appendix C
  h_m: 0.5195                  # S1 appendix C: 0.2085 + 0.311
  lr_m: 0.4964                 # S1 appendix C
  lf_m: 0.5986                 # S1 appendix C: 1.095 - 0.4964 (wheelbase b = 1.095)
  c_m: 0.06                    # S1 appendix C: trail
  m_kg: 45.0                   # S1 appendix C
  lambda_deg: 70.0             # S1 appendix C
  imu_height_m: 0.615          # S1 appendix C
motors:
  drive:                       # assumed like the e-scooter: VESC hub drive
    gear_ratio: 1.0            # our value (direct drive hub)
    motor_poles: 14            # our value
    max_wheel_speed_rad_s: 30.0  # our value: about 9 m/s at r = 0.311
    max_current_a: 60.0
    max_brake_current_a: 30.0
  steering:
    gearbox_ratio: 100.0       # like the e-scooter (S1 appendix B)
    encoder_counts_per_rev: 14
    pulley_ratio: 1.0          # our value
    max_steer_angle_deg: 30.0  # our value
    max_steer_rate_rad_s: 3.0  # our value
control:
  active: cascade
  balance: {kp: 3.0, kd: 1.5}          # S1 4.1 inner P 3
  roll_tracking: {outer_kp: 1.3, inner_kp: 3.0, inner_kd: 0.0}  # S1 4.1: outer P 1.3, inner P 3, no extra damping
  speed_pi: {kp: 10.0, ki: 2.0, integral_limit_a: 20.0}  # our tuning
  path_lqr: {q_lateral: 1.0, q_heading: 1.0, r: 1.0}     # our weights
trajectory:
  shape: {kind: ascending_sine, amplitude_m: 2.0, wavelength_m: 30.0}  # Autobike's "ascending_sine"; our sizes
  reference_speed_m_s: 3.0
safety:
  max_roll_deg: 30.0
  steer_stop_limit_deg: 35.0
  catch_speed_m_s: 2.3          # stop with catch: above the red bike's minimum stable speed, 2.0 m/s (figs 26-35)
drivers:
  imu: {kind: sim}
  gnss: {kind: sim}
  steering: {kind: sim}
  drive: {kind: sim}
  estop: {kind: sim}
