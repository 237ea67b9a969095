# W paper V-C/V-D: 60 slip engagements at idle in ~1500 s, in four bursts with
# rests between them (the paper's bursts start near 20, 650, 950 and 1350 s).
# The pack heats over each burst: the true TPTM shifts left and steepens.
name: idle-slip-long
kind: idle-slip
duration_s: 1500.0
seed: 2
plant:
  clutch:
    friction_gain_ref: 0.92
    kiss_ref_bar: 1.15
  thermal:
    pack_init_degc: 40.0
    oil_init_degc: 40.0
  initial:
    gear: 1
    vehicle_speed_kph: 0.0
    engine_running: true
engine_ecu:
  torque_factor: 1.0
idle_slip:
  blocks:
    burst1: {start_s: 20.0, count: 24, interval_s: 20.0, ramp_up_s: 1.5, hold_s: 3.0, ramp_down_s: 1.0,
             torque_nm: [40.0, 60.0, 80.0, 50.0, 70.0, 30.0, 90.0, 55.0]}
    burst2: {start_s: 650.0, count: 12, interval_s: 20.0, ramp_up_s: 1.5, hold_s: 3.0, ramp_down_s: 1.0,
             torque_nm: [50.0, 70.0, 40.0, 80.0]}
    burst3: {start_s: 950.0, count: 16, interval_s: 20.0, ramp_up_s: 1.5, hold_s: 3.0, ramp_down_s: 1.0,
             torque_nm: [60.0, 35.0, 75.0, 45.0]}
    burst4: {start_s: 1350.0, count: 8, interval_s: 18.0, ramp_up_s: 1.5, hold_s: 3.0, ramp_down_s: 1.0,
             torque_nm: [55.0, 85.0, 40.0, 65.0]}
