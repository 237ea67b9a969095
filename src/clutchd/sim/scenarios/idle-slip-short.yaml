# A short idle-slip run for real-time tests (tests/vcan: two processes on vcan0):
# the idle-slip vehicle (vehicle held by the brakes in 1st gear, engine idling at
# 800 rpm, true TPTM at the start alpha = 0.92, beta = +0.15 bar + half the play),
# 5 slip engagements (ramp, hold, release) 8 s apart, in 45 s.
# For real time on a small shared machine (the test VM has one CPU for both
# processes, on hosts that stall processes for up to a few hundred ms):
# - the ECUs' tasks run in phase, on exact clocks, and send without queueing
#   delay, so `clutchd sim` wakes once per 10 ms instead of at a dozen
#   staggered instants;
# - the actuator ECU's fail-safe (no valid CCU_1 for this long: clutch opens)
#   waits 0.5 s instead of 0.1 s, so that a stall of the host does not open
#   the clutch in a hold (tests/sim checks the fail-safe itself).
name: idle-slip-short
kind: idle-slip
duration_s: 45.0
seed: 1
plant:
  clutch:
    friction_gain_ref: 0.92
    kiss_ref_bar: 1.15
  thermal:
    pack_init_degc: 40.0
    oil_init_degc: 40.0
  actuator:
    command_timeout_s: 0.5
  initial:
    gear: 1
    vehicle_speed_kph: 0.0
    engine_running: true
engine_ecu:
  torque_factor: 1.0
restbus:
  jitter_s: 0.0
  timing:
    EMS_1: {offset_s: 0.0, clock_ppm: 0.0}
    MCU_1: {offset_s: 0.0, clock_ppm: 0.0}
    TCU_1: {offset_s: 0.0, clock_ppm: 0.0}
    ESC_1: {offset_s: 0.0, clock_ppm: 0.0}
    ECA_1: {offset_s: 0.0, clock_ppm: 0.0}
    HCU_1: {offset_s: 0.0, clock_ppm: 0.0}
idle_slip:
  blocks:
    main:
      start_s: 4.0
      count: 5
      interval_s: 8.0
      ramp_up_s: 1.5
      hold_s: 3.0
      ramp_down_s: 1.0
      torque_nm: [40.0, 60.0, 80.0, 50.0, 70.0]
