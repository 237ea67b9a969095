# clutchd replay of a field log: a 2017 Toyota RAV4 (petrol, automatic; comma2k19,
# see shared/data/real/README.md). Not a hybrid and no engine clutch: it replays
# the engine side (the forward observer then estimates the engine's load torque)
# and exercises field DBCs, big-endian signed signals, combined signals and km/h.
#
#   clutchd replay --config config/field-rav4-example.yaml --channel can0 \
#       ../shared/data/real/rav4-2017-example1.log
#
# DBC paths are relative to this file. Every logical input is listed: one left out
# keeps its default on clutchd's own bus (EMS_1, ...), which this vehicle does not
# have. The outputs keep their defaults (CCU_1..3).

dbc:
  files:
    - ../../shared/data/real/_toyota_2017.dbc
    - ../../shared/data/real/_toyota_adas_standard.dbc
    - ../../shared/data/real/toyota_new_mc_pt.dbc
    # clutchd's own DBC for its outputs (CCU_1..3, as it would send them; replay looks for
    # CCU_1 in the log for the applied pressure). No ID collides with the Toyota ones.
    - pkg:clutchd.dbc
  strict: false            # _toyota_2017.dbc fails cantools' overlap check (PCS_HUD)

mapping:
  allow_unmapped: true     # a partial log: no motor, no clutch actuator, no hybrid controller
  wheel_radius_m: 0.362    # 225/65 R17: 17 in / 2 + 0.65 x 225 mm
  inputs:
    # the latest value at each tick, as the ECU reported it (this log has no transmission
    # speeds for N10, which is what extrapolating the speeds to the tick is for)
    eng_speed:      {signal: ENGINE_RPM.RPM, unit: rpm, required: true, extrapolate: false}
    eng_torque_nom: {signal: GAS_PEDAL.ETQREAL, unit: Nm, required: true}
    # front wheels, km/h at the tyre -> wheel speed w_w = v / r_w
    wheel_speed:    {signal: "", signals: [WHEEL_SPEEDS.WHEEL_SPEED_FL, WHEEL_SPEEDS.WHEEL_SPEED_FR],
                     combine: mean, unit: km/h}
    # Toyota's own code (0 D, 1 S, 8 N, 16 R, 32 P), not a gear number: only used by the
    # net-torque periods, which need the motor speed that this vehicle lacks anyway
    gear:           {signal: GEAR_PACKET.GEAR}
    # unmapped below; a key given here overrides clutchd's default for it only, so the
    # motor speed (required on clutchd's own bus) is made optional: without it the
    # observer still runs, the slip state cannot be known
    mot_speed:      {signal: "", required: false}
    mot_torque:     {signal: ""}
    trans_in_speed: {signal: ""}
    shift_active:   {signal: ""}
    piston_pos:     {signal: ""}
    piston_press:   {signal: ""}
    oil_temp:       {signal: ""}
    clutch_torque_req: {signal: ""}   # no request: clutchd's command is its fallback
    clutch_mode_req:   {signal: ""}
  frames:                  # replaces clutchd's table. Toyota's own checksums, not bus.md's E2E; no GenMsgCycleTime in
    ENGINE_RPM:   {e2e: none, timeout_s: 0.25}   # the DBCs: ~10 periods as measured in the log
    GAS_PEDAL:    {e2e: none, timeout_s: 0.32}
    WHEEL_SPEEDS: {e2e: none, timeout_s: 0.12}
    GEAR_PACKET:  {e2e: none, timeout_s: 10.0}
