# The two-wheeled self-balancing scooter of S0: "An Experiment of Two-Wheeled
# Self-Balancing Scooter" (ASAC 2011) on real hardware: its wheel motors behind two VESCs
# (the left on USB, the right behind it on CAN), an LSM9DS1 for pitch instead of S0's
# ADXL202A + LISY300AL, a Linux computer. Vehicle, motors and control as in
# configs/segway.yaml; only `name` and `drivers` differ. Symbols as in the paper.
# Bring-up: `scooterdeck devices check --config configs/segway-hardware.yaml`.
format_version: 1
name: "Two-wheeled balancing scooter (ASAC 2011), hardware"
vehicle:
  kind: segway
  M_W: 7.2        # S0: wheel mass (each)
  M_B: 90.0       # S0: body mass
  R: 0.2          # S0: wheel radius
  L: 0.8          # S0: wheel axle to body centre of mass
  D: 0.6          # S0: track width
  g: 9.8          # S0
  rider_mass_kg: 0.0   # S0 carries a rider up to 70 kg; the paper's simulations use M_B alone
motors:
  wheels:
    torque_constant_nm_a: 1.0   # not in S0; our value for a hub motor
    max_current_a: 150.0        # our value: 150 N m per wheel
    gear_ratio: 1.0
    motor_poles: 30             # our value (15 pole pairs hub motor)
    hall_counts_per_rev: 90     # S0 reads wheel speed from Hall sensors; 3 sensors x 30 poles
control:
  active: backstepping
  pole_placement:
    poles: [[-0.7, 1.0], [-0.7, -1.0], [-8.2, 3.0], [-8.2, -3.0]]   # S0: -0.7 +- 1i, -8.2 +- 3i
  backstepping: {k1: 20.0, k2: 5.0, c1: 0.2, position_kp: 0.03, velocity_kp: 0.1}                          # S0: k1 = 20, k2 = 5, c1 = 0.2; outer position/speed loop ours (docs/control.md)
tasks:
  imu_period_s: 0.005
  gnss_period_s: 0.1
  control_period_s: 0.005
  telemetry_period_s: 0.05
  recorder_flush_period_s: 1.0
trajectory:
  shape: {kind: line, heading_deg: 0.0, length_m: 50.0}
  reference_speed_m_s: 0.0
safety:
  max_pitch_deg: 25.0          # S0: the built scooter could not keep balance beyond 25 deg
  start_max_pitch_deg: 10.0
  max_speed_m_s: 4.0
drivers:
  imu:                         # LSM9DS1 (Pmod NAV, as on the e-scooter) over I2C
    kind: lsm9ds1
    bus: i2c
    device: /dev/i2c-1
    i2c_address: 0x6B          # accel/gyro address with SDO_A/G high (0x6A when low)
    gyro_odr_hz: 952
    gyro_full_scale_dps: 500
    accel_odr_hz: 952
    accel_full_scale_g: 4
  wheels:                      # two VESCs: S0's wheel motors with Hall sensors (S0 sec. 3)
    kind: vesc-pair
    port: /dev/ttyACM0         # the left wheel's VESC on USB
    baudrate: 115200           # ignored over USB
    right_can_id: 1            # the right wheel's VESC, its CAN id set in VESC Tool
    timeout_s: 0.002           # per VESC; two requests fit in the 5 ms control period
  estop:                       # e-stop button on the handlebar, normally closed to GND
    kind: gpio
    gpio_sysfs_root: /sys/class/gpio
    line: 27
    active_low: true
    debounce_s: 0.01
