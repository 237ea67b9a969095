# N paper section 3: driving with EV launches, EV->HEV transitions (engine start,
# slip engagement, lock, torque handover), HEV driving with gear shifts and
# HEV->EV transitions (hand-back, release, engine stop): 22 engagements and
# 22 disengagements in 11 cycles of 63 s.
# c = engine_ecu.torque_factor (the N paper used 0.7, 1.0 and 1.5): the engine
# ECU reports c times the true torque, so the true torque constant is 1/c.
name: drive
kind: drive
duration_s: 693.0
seed: 3
plant:
  clutch:
    friction_gain_ref: 1.08
    kiss_ref_bar: 0.9
  thermal:                 # warm transmission, oil held near 70 degC by its thermostat
    pack_init_degc: 70.0
    oil_init_degc: 70.0
    ambient_degc: 70.0
  initial:
    gear: 1
    vehicle_speed_kph: 0.0
    engine_running: false
engine_ecu:
  torque_factor: 1.0
drive:
  cycle:
    stop:          {duration_s: 6.0,  speed_kph: 0.0,  mode: ev}
    ev_launch:     {duration_s: 12.0, speed_kph: 30.0, mode: ev}
    hev_accel:     {duration_s: 15.0, speed_kph: 65.0, mode: hev}
    ev_cruise:     {duration_s: 10.0, speed_kph: 55.0, mode: ev}
    hev_accel2:    {duration_s: 8.0,  speed_kph: 70.0, mode: hev}
    ev_coast_stop: {duration_s: 12.0, speed_kph: 0.0,  mode: ev}
