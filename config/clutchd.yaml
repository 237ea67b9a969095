# clutchd configuration: the shipped virtual vehicle (a C-segment P2 hybrid, 6-speed AT).
# Every key is optional: an omitted key takes the value shown here. Validate a file with
#   clutchd check-config FILE
# Units: SI (rad/s, Nm, s, kg m^2) plus bar, mm, mA, degC, as the key names say.
#
# can:      keyword arguments of python-can's can.Bus(); e.g. {interface: socketcan, channel: can0}
# dbc:      DBC files, merged; "pkg:clutchd.dbc" is the DBC shipped with clutchd
# mapping:  clutchd's logical inputs/outputs -> MESSAGE.SIGNAL of your DBC, the unit on the bus,
#           and E2E protection (none | j1850) per frame; a production DBC needs only this section
# validity: freshness (timeouts in frame periods) and the leaky bucket of received frames
# loop:     the fixed-step loop (10 ms), CCU_3 divider, receive mode (auto | poll)
# control:  the functional core: observer (W8-W13), slip detection (W14-W16), TPTM adaptation
#           (W17-W36), feedforward (W37-W39), output gate, fallback, net torque (N7-N22), driveline
# state:    learned-values file and save interval
# diag:     UDS on ISO-TP (IDs, timing, SecurityAccess) and the fault memory (DTCs)
can:
  interface: virtual
  channel: clutchd
dbc:
  files:
  - pkg:clutchd.dbc
  strict: true
mapping:
  inputs:
    eng_speed:
      signal: EMS_1.EngSpeed
      signals: []
      combine: mean
      unit: rpm
      required: true
      extrapolate: true
    eng_torque_nom:
      signal: EMS_1.EngTorqueNom
      signals: []
      combine: mean
      unit: Nm
      required: true
      extrapolate: false
    mot_speed:
      signal: MCU_1.MotSpeed
      signals: []
      combine: mean
      unit: rpm
      required: true
      extrapolate: true
    mot_torque:
      signal: MCU_1.MotTorque
      signals: []
      combine: mean
      unit: Nm
      required: false
      extrapolate: false
    trans_in_speed:
      signal: TCU_1.TransInSpeed
      signals: []
      combine: mean
      unit: rpm
      required: false
      extrapolate: true
    gear:
      signal: TCU_1.GearActual
      signals: []
      combine: mean
      unit: ''
      required: false
      extrapolate: false
    shift_active:
      signal: TCU_1.ShiftActive
      signals: []
      combine: mean
      unit: ''
      required: false
      extrapolate: false
    wheel_speed:
      signal: ESC_1.WheelSpeed
      signals: []
      combine: mean
      unit: rpm
      required: false
      extrapolate: true
    piston_pos:
      signal: ECA_1.PistonPos
      signals: []
      combine: mean
      unit: mm
      required: false
      extrapolate: false
    piston_press:
      signal: ECA_1.PistonPress
      signals: []
      combine: mean
      unit: bar
      required: false
      extrapolate: false
    oil_temp:
      signal: ECA_1.OilTemp
      signals: []
      combine: mean
      unit: degC
      required: false
      extrapolate: false
    clutch_torque_req:
      signal: HCU_1.ClutchTorqueReq
      signals: []
      combine: mean
      unit: Nm
      required: true
      extrapolate: false
    clutch_mode_req:
      signal: HCU_1.ClutchModeReq
      signals: []
      combine: mean
      unit: ''
      required: true
      extrapolate: false
  outputs:
    target_pressure:
      signal: CCU_1.TargetPistonPress
      unit: bar
      overflow: clamp
    target_current:
      signal: CCU_1.TargetSolCurrent
      unit: mA
      overflow: clamp
    ctrl_mode:
      signal: CCU_1.CtrlMode
      unit: ''
      overflow: clamp
    est_clutch_torque:
      signal: CCU_2.EstClutchTorque
      unit: Nm
      overflow: clamp
    est_eng_torque:
      signal: CCU_2.EstEngTorque
      unit: Nm
      overflow: clamp
    slip_engaged:
      signal: CCU_2.SlipEngaged
      unit: ''
      overflow: clamp
    adapt_active:
      signal: CCU_2.AdaptActive
      unit: ''
      overflow: clamp
    engagement_count:
      signal: CCU_2.EngagementCount
      unit: ''
      overflow: wrap
    fault_flags:
      signal: CCU_2.FaultFlags
      unit: ''
      overflow: clamp
    slope_gain:
      signal: CCU_3.SlopeGain
      unit: ''
      overflow: clamp
    parallel_shift:
      signal: CCU_3.ParallelShift
      unit: bar
      overflow: clamp
    torque_constant:
      signal: CCU_3.TorqueConstant
      unit: ''
      overflow: clamp
  frames:
    EMS_1:
      e2e: j1850
      counter_signal: ''
      crc_signal: ''
      timeout_s: 0.0
    MCU_1:
      e2e: j1850
      counter_signal: ''
      crc_signal: ''
      timeout_s: 0.0
    TCU_1:
      e2e: j1850
      counter_signal: ''
      crc_signal: ''
      timeout_s: 0.0
    ESC_1:
      e2e: j1850
      counter_signal: ''
      crc_signal: ''
      timeout_s: 0.0
    ECA_1:
      e2e: j1850
      counter_signal: ''
      crc_signal: ''
      timeout_s: 0.0
    HCU_1:
      e2e: j1850
      counter_signal: ''
      crc_signal: ''
      timeout_s: 0.0
    CCU_1:
      e2e: j1850
      counter_signal: ''
      crc_signal: ''
      timeout_s: 0.0
    CCU_2:
      e2e: j1850
      counter_signal: ''
      crc_signal: ''
      timeout_s: 0.0
    CCU_3:
      e2e: j1850
      counter_signal: ''
      crc_signal: ''
      timeout_s: 0.0
  wheel_radius_m: 0.317
  allow_unmapped: false
  extrapolate_max_periods: 2.0
validity:
  timeout_periods: 10.0
  bad_frame_weight: 2
  good_frame_drain: 1
  trip_level: 6
  recover_level: 0
  bucket_max: 10
  request_torque_abs_max_nm: 500.0
  request_torque_rise_nm_s: 3000.0
loop:
  period_s: 0.01
  ccu3_every: 10
  rx_mode: auto
  frame_stamps: auto
  status_interval_s: 1.0
  lateness_window: 6000
control:
  observer:
    method: fused
    fused:
      eng_speed_sigma_rpm: 3.0
      mot_speed_sigma_rpm: 1.5
      eng_torque_sigma_nm: 2.0
      mot_torque_sigma_nm: 0.5
      clutch_torque_walk_nm: 10.0
      eng_error_walk_nm: 0.5
      mot_bias_walk_nm: 0.05
      mot_load_walk_nm: 2000.0
      drag_sigma_nm: 0.5
      open_settle_s: 0.3
      engine_running_rpm: 400.0
    bandwidth_hz: 3.5
    bandwidth_kind: natural
    reinit_after_s: 0.05
    settle_s: 0.3
    speed_abs_max_rad_s: 1500.0
    torque_abs_max_nm: 2000.0
  crosscheck:
    enabled: true
    allowed_nm: 4.0
    allowed_rel: 0.1
    time_constant_s: 0.3
    confirm_s: 2.0
    clear_s: 5.0
  slip:
    c1_bar: 0.3
    c2_bar: 9.0
    c3_rad_s: 10.0
    c4_nm: 5.0
    hold_off_s: 0.2
  tptm:
    method: independent
    learn: true
    pressure_bar:
    - 0.0
    - 1.0
    - 1.25
    - 1.5
    - 2.0
    - 2.5
    - 3.0
    - 4.0
    - 5.0
    - 6.0
    - 8.0
    - 10.0
    torque_nm:
    - 0.0
    - 0.0
    - 4.0
    - 10.0
    - 26.0
    - 44.0
    - 63.0
    - 102.0
    - 142.0
    - 182.0
    - 262.0
    - 342.0
    alpha_min: 0.5
    alpha_max: 2.0
    beta_min_bar: -1.0
    beta_max_bar: 1.0
    actuator_delay_s: 0.02
    actuator_lag_s: 0.06
    actuator_play_temp_degc:
    - -20.0
    - 110.0
    actuator_play_bar:
    - 0.2
    - 0.05
    reverse_torque_max_nm: 10.0
    capacity_margin_nm: 20.0
    command_holdoff_s: 0.5
    temp_ref_degc: 40.0
    touch_point_per_k_bar: -0.01
    oil_temp_min_degc: -40.0
    oil_temp_max_degc: 160.0
    drag_nm_s_rad: 0.005
    zero_time_constant_s: 1.0
    zero_max_nm: 5.0
    zero_settle_s: 1.0
    zero_trend_time_constant_s: 4.0
    zero_trend_horizon_s: 10.0
    independent:
      band_lo_nm: 8.0
      band_hi_nm: 60.0
      min_band_samples: 3
      lambda_avg_max_n: 2
      gamma: 0.0005
      mu_nm2: 2500.0
      phi_min_nm: 15.0
      eps_max_nm: 20.0
      fit_spread_min: 0.01
    rls:
      r_nm2: 4.0
      q_alpha_per_s: 2.0e-05
      q_beta_bar2_per_s: 2.0e-05
      p0_alpha: 0.04
      p0_beta_bar2: 0.09
      p_alpha_min: 1.0e-06
      p_alpha_max: 0.1
      p_beta_min_bar2: 1.0e-06
      p_beta_max_bar2: 0.25
      rho_max: 0.98
      innovation_clip_sigma: 3.0
    guard:
      enabled: true
      engagements: 3
      margin_nm: 1.0
      pull_per_engagement: 0.5
      min_samples: 20
  pack_thermal:
    heat_capacity_j_k: 900.0
    to_oil_w_k: 45.0
    friction_per_k: 0.003
    rise_max_k: 150.0
  feedforward:
    cpm_current_ma:
    - 0.0
    - 150.0
    - 250.0
    - 400.0
    - 550.0
    - 700.0
    - 850.0
    - 1000.0
    cpm_pressure_bar:
    - 0.0
    - 0.0
    - 0.6
    - 2.4
    - 4.6
    - 7.0
    - 9.6
    - 12.0
    p_min_bar: 0.0
    p_max_bar: 10.0
    rate_up_bar_s: 40.0
    rate_down_bar_s: 40.0
    p_lock_bar: 10.0
    prefill: false
    prefill_margin_bar: 0.2
    torque_abs_max_nm: 2000.0
    play_compensation: true
    play_deadband_bar: 0.01
  gate:
    p_min_bar: 0.0
    p_max_bar: 12.0
    p_rate_bar_s: 100.0
    c_min_ma: 0.0
    c_max_ma: 1000.0
    c_rate_ma_s: 30000.0
    safe_pressure_bar: 0.0
    safe_current_ma: 0.0
  fallback:
    pressure_bar: 0.0
    rate_bar_s: 5.0
  netorque:
    periods:
    - period1
    - windows
    - neutral
    L1_mm: 5.6
    L2_mm: 7.1
    period1_max_s: 3.0
    p1_wheel_speed_min_rad_s: 5.0
    p2_torque_min_nm: 20.0
    p2_wheel_speed_min_rad_s: 5.0
    p2_gear_hold_min_s: 2.0
    p2_gear_hold_max_s: 8.0
    dT_nom_min_nm: 20.0
    mu: 0.3
    nu_nm2: 100.0
    l_min: 0.5
    l_max: 2.0
    l_gate_width: 2.0
    avg_periods: 20
    outlier_rel: 0.75
    outlier_min_periods: 10
    outlier_max_in_row: 5
    observer_uses: averaged
    period_l_sd_rel: 0.08
    w_m_weight: 0.0
    win_eng_speed_min_rad_s: 62.8
    win_press_max_bar: 0.5
    win_max_s: 3.0
    win_min_samples: 30
    win_spread_min_nm: 3.0
    win_intercept_max_nm: 30.0
    win_lag_max_s: 0.05
    win_l_sd_min: 0.01
    win_forgetting: 0.98
    win_info_max: 1000000.0
    deriv_filter_hz: 5.0
    filter_settle_s: 0.3
    speed_abs_max_rad_s: 1500.0
    speed_step_max_rad_s2: 3000.0
    torque_abs_max_nm: 1000.0
  driveline:
    J_e_kgm2: 0.18
    J_m_kgm2: 0.07
    J_c_kgm2: 0.05
    gear_ratios:
    - 4.212
    - 2.637
    - 1.8
    - 1.386
    - 1.0
    - 0.772
    final_drive_ratio: 3.195
    k_o_nm_per_rad: 12000.0
    b_o_nm_s_per_rad: 60.0
    wheel_radius_m: 0.317
    vehicle_mass_kg: 1650.0
    rolling_resist_coeff: 0.01
    air_density_kg_m3: 1.2
    drag_coeff: 0.29
    frontal_area_m2: 2.2
state:
  path: ''
  save_interval_s: 10.0
  shutdown_timeout_s: 2.0
  writable_by_others: refuse
supervision:
  reopen_after_s: 0.2
  reopen_backoff_min_s: 0.1
  reopen_backoff_max_s: 2.0
  foreign_sender_hold_s: 1.0
  fault_flag_hold_s: 1.0
  healthy_after_ticks: 50
  watchdog_bus_grace_s: 10.0
  config_writable_by_others: refuse
diag:
  # UDS (ISO 14229-1) on ISO-TP (ISO 15765-2, normal addressing, 11-bit IDs); `clutchd diag`
  # is the tester. The fault memory is saved beside the learned values (<state>.dtc.json)
  # unless fault_memory_path names a file.
  enabled: true
  request_id: 0x7E5
  response_id: 0x7ED
  functional_id: 0x7DF
  isotp_block_size: 8
  isotp_stmin_ms: 0
  isotp_padding: 0xCC
  isotp_timeout_ms: 1000
  p2_server_ms: 50
  p2_star_server_ms: 5000
  s3_server_s: 5.0
  # per-vehicle secret of SecurityAccess (hex): CHANGE IT on a real vehicle
  security_secret: 636c75746368642d7669727475616c
  security_max_attempts: 3
  security_delay_s: 10.0
  max_request_bytes: 4095
  max_dids_per_request: 16
  requests_per_s_max: 100.0
  reset_max_pressure_bar: 0.5
  fault_memory_path: ''
  debounce_ticks: 10
  event_debounce_ticks: 1
  event_pass_ticks: 10
  aging_cycles: 40
  max_records: 16
  monitor_start_delay_s: 1.0
  save_min_interval_s: 1.0
