# idle-slip-long made hard: the same 60 slip engagements in four bursts over 1500 s
# (W paper V-C/V-D), with the transmission in neutral and a vehicle drawn per seed.
# - neutral: the transmission clutch is open (GearActual 0), the HCU holds the motor at
#   0 rpm with the clutch request as feedforward and a PI on its speed, so the motor side
#   moves with every torque error instead of resting against the braked driveline;
# - white noise on all four speeds (its integral random-walks, unlike an angle sensor's);
# - the EMS's engine speed carries the firing ripple: 3 rpm at idle + 0.02 rpm/Nm;
# - the MCU's torque estimate drifts 0.3 Nm over ~300 s around an offset drawn in +-1 Nm;
# - 0.5 deg of driveline lash at the output shaft;
# - every vehicle (seed) has its own inertias, shaft, actuator and clutch, drawn around
#   idle-slip-long's (scenario_with(sc, seed=N): vehicle N).
name: idle-slip-hard
kind: idle-slip
duration_s: 1500.0
seed: 11
plant:
  clutch:
    friction_gain_ref: 0.92
    kiss_ref_bar: 1.15
  thermal:
    pack_init_degc: 40.0
    oil_init_degc: 40.0
  vehicle:
    backlash_rad: 0.00873
  initial:
    gear: 1
    vehicle_speed_kph: 0.0
    engine_running: true
engine_ecu:
  torque_factor: 1.0
sensors:
  eng_speed_noise: white
  mot_speed_noise: white
  trans_in_speed_noise: white
  wheel_speed_noise: white
  crank_ripple_rpm: 3.0
  crank_ripple_rpm_per_nm: 0.02
  mot_torque_offset_drift_nm: 0.3
  mot_torque_offset_period_s: 300.0
idle_slip:
  neutral: true
  motor_speed_rpm: 0.0
  blocks:
    burst1: {start_s: 20.0, count: 24, interval_s: 20.0, ramp_up_s: 1.5, hold_s: 3.0, ramp_down_s: 1.0,
             torque_nm: [40.0, 60.0, 80.0, 50.0, 70.0, 30.0, 90.0, 55.0]}
    burst2: {start_s: 650.0, count: 12, interval_s: 20.0, ramp_up_s: 1.5, hold_s: 3.0, ramp_down_s: 1.0,
             torque_nm: [50.0, 70.0, 40.0, 80.0]}
    burst3: {start_s: 950.0, count: 16, interval_s: 20.0, ramp_up_s: 1.5, hold_s: 3.0, ramp_down_s: 1.0,
             torque_nm: [60.0, 35.0, 75.0, 45.0]}
    burst4: {start_s: 1350.0, count: 8, interval_s: 18.0, ramp_up_s: 1.5, hold_s: 3.0, ramp_down_s: 1.0,
             torque_nm: [55.0, 85.0, 40.0, 65.0]}
variation:
  inertia_rel: 0.05
  shaft_rel: 0.2
  actuator_delay_rel: 0.2
  actuator_lag_rel: 0.2
  play_rel: 0.2
  touch_point_bar: 0.1
  friction_rel: 0.08
  mot_torque_offset_nm: 1.0
  mot_torque_gain_rel: 0.0
