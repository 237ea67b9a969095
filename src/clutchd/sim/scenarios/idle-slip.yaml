# W paper V-B: vehicle held by the brakes in 1st gear, engine idling at 800 rpm,
# 10 slip engagements (torque ramp, hold, release) in ~400 s.
# True TPTM at the start: alpha = 0.92, beta = +0.15 bar (touch point) + half the play.
name: idle-slip
kind: idle-slip
duration_s: 400.0
seed: 1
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
    main:
      start_s: 20.0
      count: 10
      interval_s: 38.0
      ramp_up_s: 1.5
      hold_s: 3.0
      ramp_down_s: 1.0
      torque_nm: [40.0, 60.0, 80.0, 50.0, 70.0, 30.0, 90.0, 55.0]
