# The Whipple-Carvallo benchmark bicycle: Meijaard, Papadopoulos, Ruina, Schwab (2007),
# "Linearized dynamics equations for the balance and steer of a bicycle: a benchmark and
# review", Proc. R. Soc. A 463, table 1. z is positive downwards, as in the paper.
format_version: 1
name: "Benchmark bicycle (Meijaard et al. 2007)"
vehicle:
  kind: benchmark-bicycle
  w: 1.02          # wheelbase
  c: 0.08          # trail
  lam: 0.3141592653589793   # steer axis tilt pi/10
  g: 9.81
  r_R: 0.3         # rear wheel
  m_R: 2.0
  I_Rxx: 0.0603
  I_Ryy: 0.12
  x_B: 0.3         # rear body and frame
  z_B: -0.9
  m_B: 85.0
  I_Bxx: 9.2
  I_Byy: 11.0
  I_Bzz: 2.8
  I_Bxz: 2.4
  x_H: 0.9         # front handlebar and fork assembly
  z_H: -0.7
  m_H: 4.0
  I_Hxx: 0.05892
  I_Hyy: 0.06
  I_Hzz: 0.00708
  I_Hxz: -0.00756
  r_F: 0.35        # front wheel
  m_F: 3.0
  I_Fxx: 0.1405
  I_Fyy: 0.28
motors: {}
control:
  active: pd
  balance: {kp: 1.0, kd: 3.0}
trajectory:
  shape: {kind: line}
  reference_speed_m_s: 5.0
drivers:
  imu: {kind: sim}
