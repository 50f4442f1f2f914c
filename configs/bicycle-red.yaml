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
  imu_height_m: 0.615          # S1 appendix C (Autobike's LoadBikeParameters: 0.71, roll mounting 0 deg)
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
calibration:
  # The real red bike's IMU (configuration.xml of 2 June 2023, Autobike sessions
  # red-bike-2023-06-02-*): accelerometer bias Y 0.5797 (labelled m/s, it is m/s^2, typed
  # in by hand) and that day's gyro bias -0.0045, -0.0147, -0.0991 rad/s. LabVIEW removes
  # both before it logs, so the importer and the replay use the logged values as they are:
  # standing still the logged yaw rate averages 0.001 and 0.009 rad/s (not -0.099), and the
  # on-board roll follows asin(logged a_y / g) to +0.43 and +0.16 deg on average, so its filter
  # read the logged a_y, bias already out (with 0.58 m/s^2 left in they would differ by 3.4 deg).
  # Applying it once more was no fix for the roll offset we had (+1.6 and +4.0 deg in data3,
  # data10): that offset was our a_y model's, now fixed (docs/autobike.md, "Findings").
  # This config drives the SIMULATED bike, whose simulated IMU has offsets of its own: its
  # calibration stays 0 here. A hardware config for the red bike carries them:
  # `scooterdeck config import-labview configuration.xml --base this --out red-hw.yaml`.
  accel: {method: none}
sensors:
  # How the red bike's sensors read, from its two logs of 2 June 2023 (data3.csv, data10.csv):
  # - steering encoder: +1, counts grow steering LEFT. While moving, the gyro's yaw rate
  #   follows +v * delta_log / b (correlation +0.93 and +0.96, magnitude ratio 1.01 and
  #   0.99), so the encoder already counts in our sense; the on-board delta correlates
  #   +0.9999 with it. (The e-scooter's counts the other way: -1 in escooter.yaml.)
  steering_encoder_sign: 1
  # - IMU axes: x forward, y left, z up as mounted: the logged roll and yaw rates and the
  #   lateral acceleration agree in sign with the kinematics above and with the on-board
  #   estimate's roll (standing still its roll follows asin(a_y / g), within 0.5 deg on average).
  imu_axes: ["+x", "+y", "+z"]
  # - wheel speed: LabVIEW's own speed is "Speed VESC" x 0.35 m ("Wheel radius" of its
  #   configuration, and the on-board velocity divided by Speed VESC is 0.3500 on every
  #   moving row of data10), so the wheel turns 0.35 / 0.311 = 1.125 rad/s per logged rad/s
  #   at our r_wheel_m = 0.311. GNSS agrees within 5 % in data10 (0.366 m per logged rad);
  #   data3's column disagrees (0.51 m, correlation 0.16 with GNSS speed), which the
  #   importer reports as a warning for that log.
  wheel_speed_scale: 1.125
drivers:
  imu: {kind: sim}
  gnss: {kind: sim}
  steering: {kind: sim}
  drive: {kind: sim}
  estop: {kind: sim}
