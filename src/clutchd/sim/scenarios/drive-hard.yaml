# drive made hard: the same EV/HEV cycle (11 cycles of 63 s, 22 engagements and 22
# disengagements, N paper section 3) on a harder vehicle drawn per seed:
# - white noise on all four speeds (its integral random-walks, unlike an angle sensor's);
# - the EMS's engine speed carries the firing ripple: 3 rpm at idle + 0.02 rpm/Nm
#   (twice the crank frequency, aliased by the 10 ms frame above 1500 rpm);
# - 0.5 deg of driveline lash at the output shaft (tip-in/tip-out and shifts cross it);
# - every vehicle (seed) has its own inertias, shaft, actuator, clutch and MCU torque
#   offset, drawn around drive's (scenario_with(sc, seed=N): vehicle N).
name: drive-hard
kind: drive
duration_s: 693.0
seed: 13
plant:
  clutch:
    friction_gain_ref: 1.08
    kiss_ref_bar: 0.9
  thermal:                 # warm transmission, oil held near 70 degC by its thermostat
    pack_init_degc: 70.0
    oil_init_degc: 70.0
    ambient_degc: 70.0
  vehicle:
    backlash_rad: 0.00873
  initial:
    gear: 1
    vehicle_speed_kph: 0.0
    engine_running: false
engine_ecu:
  torque_factor: 1.0
sensors:
  eng_speed_noise: white
  mot_speed_noise: white
  trans_in_speed_noise: white
  wheel_speed_noise: white
  crank_ripple_rpm: 3.0
  crank_ripple_rpm_per_nm: 0.02
drive:
  cycle:
    stop:          {duration_s: 6.0,  speed_kph: 0.0,  mode: ev}
    ev_launch:     {duration_s: 12.0, speed_kph: 30.0, mode: ev}
    hev_accel:     {duration_s: 15.0, speed_kph: 65.0, mode: hev}
    ev_cruise:     {duration_s: 10.0, speed_kph: 55.0, mode: ev}
    hev_accel2:    {duration_s: 8.0,  speed_kph: 70.0, mode: hev}
    ev_coast_stop: {duration_s: 12.0, speed_kph: 0.0,  mode: ev}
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
