"""Virtual vehicle: a P2 hybrid driveline plant and the ECUs clutchd talks to (restbus).

Entry points:
    scenario.load_scenario(name_or_path) -> Scenario     shipped: idle-slip, idle-slip-long,
                                                           idle-slip-short, drive, and the harder
                                                           idle-slip-hard, drive-hard
    ecus.Wire.from_dbc()                                   frame codecs + E2E from clutchd.dbc
    ecus.VirtualVehicle(scenario, wire)                    step_to / frames_due / on_frame, .truth;
                                                           .scenario / describe(): the drawn vehicle
    variation.draw_vehicle(scenario) -> Scenario           vehicle N of a scenario's ``variation``
                                                           spreads (N = seed)
    standin.run_open_loop(vv, t_end, frames=None)          drive it without the daemon

What makes a vehicle harder, each off by default (the shipped easy scenarios are
unchanged to the bit) and chosen in the scenario YAML:

    sensors.{eng,mot,trans_in,wheel}_speed_noise: white    white instead of an angle sensor's noise
    sensors.crank_ripple_rpm, crank_ripple_rpm_per_nm        firing ripple on EngSpeed
    sensors.mot_torque_offset_nm, mot_torque_offset_drift_nm,
        mot_torque_offset_period_s                           MotTorque offset, drifting
    plant.vehicle.backlash_rad                               driveline lash at the output shaft
    idle_slip.neutral, motor_speed_rpm (+ PI gains)          idle slip in neutral, motor held by the HCU
    variation.*                                              a vehicle drawn per seed around the nominal

The sim imports nothing from the estimator's core (the parameter helpers it shares with it live in
``clutchd.params``, which belongs to neither): it must not agree with the estimator by
construction.
"""
