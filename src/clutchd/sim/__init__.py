"""Virtual vehicle: a P2 hybrid driveline plant and the ECUs clutchd talks to (restbus).

Entry points:
    scenario.load_scenario(name_or_path) -> Scenario     shipped: idle-slip, idle-slip-long, drive
    ecus.Wire.from_dbc()                                   frame codecs + E2E from clutchd.dbc
    ecus.VirtualVehicle(scenario, wire)                    step_to / frames_due / on_frame, .truth
    standin.run_open_loop(vv, t_end)                       drive it without the daemon

The sim imports nothing from the estimator's core (the parameter helpers it shares with it live in
``clutchd.params``, which belongs to neither): it must not agree with the estimator by
construction.
"""
