"""Virtual HIL in real time: `clutchd run` and `clutchd sim` as two processes on a real vcan0.

The in-process HIL (tests/hil) runs the same daemon and vehicle on simulated time; here they are
separate programs on the kernel's SocketCAN, woken by their own timers, and clutchd's figures are
taken off the bus (CCU_2 / CCU_3 as the vehicle received them) against the vehicle's truth log.
Scenario: ``idle-slip-short``, 5 slip engagements at idle (40-80 Nm) in 45 s, from nominal values.

Why the bounds are looser than in tests/hil, and what they still catch:
  - One guest CPU carries both processes (and the VM's syscall traps), on a host shared with
    other work: 4-14 % of clutchd's ticks are skipped in the VM (a skipped tick steps the
    discrete observer W8-W13 once for 20 ms, and the vehicle's actuator holds an older command),
    which simulated time never does.
  - Truth rows and clutchd's frames are paired across processes, up to one tick (10 ms) apart:
    0.5 Nm on the steepest ramp (80 Nm in 1.5 s).
  - 5 engagements from nominal, not the converged part of a long run: the adapters are still
    moving. The nominal map alone is 13.7 Nm RMS off the truth at these torques, so a run whose
    adaptation or feedforward does not work fails the tracking and learned-map bounds.
"""

import pytest

import vcan_hil
from clutchd import metrics

pytestmark = pytest.mark.vcan

ENGAGEMENTS = 5
# W paper V-B: 6.5278 Nm RMS over ~400 s of slip engagements (tests/hil asks 4.0 Nm on
# simulated time); in real time on one shared CPU, clutchd must still match the paper.
ESTIMATE_RMS_MAX_NM = 6.5
# W paper Table I: 10.21 Nm over the first 3 engagements from nominal, 3.745 Nm once converged
# (tests/hil asks 3.0 Nm for converged ones). Over the first 5: at most 6 Nm, i.e. less than
# half the error of the nominal map.
TRACKING_RMS_MAX_NM = 6.0
# The learned map's torque error at the held torques, after engagement 5, is at most this
# fraction of the nominal map's at the start (both against the truth of that moment).
MAP_ERROR_MAX_FRACTION = 0.5
# The shift beta after engagement 5 (tests/hil: 0.05 bar after 10). Nominal starts 0.22 bar
# off; measured here +0.036-0.039 bar. Twice the in-process bound: half the engagements, and
# the skipped ticks. alpha is not bounded on its own: after 5 engagements it is still moving
# through the alpha-beta valley (+4-5 % from +8.7 %), which the map error above covers.
BETA_MAX_ERROR_BAR = 0.10


def figures(run):
    s = run.session()
    a = s.aligned
    torques = vcan_hil.hold_torques_nm(a, range(1, ENGAGEMENTS + 1))
    k_end = metrics.end_of_engagement(a, ENGAGEMENTS)
    out = {
        "session": s,
        "estimate_rms_nm": metrics.estimate_rms_nm(a),
        "tracking_rms_nm": metrics.tracking_rms_nm(a, range(1, ENGAGEMENTS + 1)),
        "map_error_start_nm": vcan_hil.tptm_torque_error_nm(1.0, 0.0, a.alpha_true[0], a.beta_true[0], torques),
        "map_error_end_nm": vcan_hil.tptm_torque_error_nm(a.alpha_hat[k_end], a.beta_hat[k_end],
                                                          a.alpha_true[k_end], a.beta_true[k_end], torques),
        "alpha_error_start": a.alpha_hat[0] / a.alpha_true[0] - 1.0,
        "beta_error_start_bar": a.beta_hat[0] - a.beta_true[0],
        "alpha_error_end": a.alpha_hat[k_end] / a.alpha_true[k_end] - 1.0,
        "beta_error_end_bar": a.beta_hat[k_end] - a.beta_true[k_end],
    }
    print(f"\n[{run.dir.name}] {run.session_s:.1f} s, clutchd ticks {s.ticks} skipped {s.skipped} "
          f"({s.skipped / (s.ticks + s.skipped):.1%}), late p99 {s.late_p99_ms:.2f} ms max {s.late_max_ms:.2f} ms; "
          f"vehicle: {run.sim_counters['cmd_frames']} CCU_1, {run.sim_counters['cmd_timeouts']} command timeouts, "
          f"{metrics.engagements(a)} engagements")
    print(f"[{run.dir.name}] estimate RMS {out['estimate_rms_nm']:.2f} Nm (bound {ESTIMATE_RMS_MAX_NM}), "
          f"tracking RMS engagements 1-{ENGAGEMENTS} {out['tracking_rms_nm']:.2f} Nm (bound {TRACKING_RMS_MAX_NM}), "
          f"learned map error {out['map_error_start_nm']:.2f} -> {out['map_error_end_nm']:.2f} Nm; "
          f"alpha error {out['alpha_error_start']:+.1%} -> {out['alpha_error_end']:+.1%}, "
          f"beta error {out['beta_error_start_bar']:+.3f} -> {out['beta_error_end_bar']:+.3f} bar")
    return out


@pytest.fixture(scope="module")
def baseline(hil_baseline):
    return figures(hil_baseline)


@pytest.fixture(scope="module")
def flooded(hil_flood):
    return figures(hil_flood)


def assert_control_quality(f):
    a = f["session"].aligned
    # the truth counts exactly the scenario's engagements when the clutch follows the requests
    # (a clutch opened in a hold by the actuator's fail-safe would count as one more)
    assert metrics.engagements(a) == ENGAGEMENTS
    assert f["estimate_rms_nm"] <= ESTIMATE_RMS_MAX_NM
    assert f["tracking_rms_nm"] <= TRACKING_RMS_MAX_NM
    assert f["map_error_end_nm"] <= MAP_ERROR_MAX_FRACTION * f["map_error_start_nm"]
    assert abs(f["beta_error_end_bar"]) <= BETA_MAX_ERROR_BAR


def test_two_process_hil_meets_the_control_figures(baseline):
    assert_control_quality(baseline)


# Flood (vcan_hil.FLOOD_PACE): at least the full load of a 500 kbit/s bus, about 4000 frames/s
# of 8 bytes (clutchd's bitrate, systemd/80-can0.network); the flooders aim at twice that.
FLOOD_MIN_FRAMES_PER_S = 4000.0
# Skipped ticks under the flood, beyond those of the same session without it (share of ticks).
# With kernel filters clutchd never wakes for a flood frame; the flood still costs the VM's one
# CPU its frame writes (each a trapped syscall), and the busier VM is stalled more by the host:
# 0-9 points more measured over 4 pairs of sessions on a busy 2-CPU host when the sessions alone
# skipped 4-14 %; on a busier host, with 14-27 % skipped alone, 0.9, 11.7 and 15.2 points (one
# fresh-clone CI each, the second and third in a row). Were the flood to reach clutchd's socket,
# receiving it would cost ~180 us a frame in the VM (benchmarks/bench_vcan.py): at the flood's
# >= 4000 frames/s, ~70 % of the CPU, far beyond this bound; that no flood frame reaches it at
# all is asserted exactly by test_kernel_filters_keep_the_flood_out_of_clutchd.
FLOOD_EXTRA_SKIPPED_MAX = 0.25


def test_kernel_filters_keep_the_flood_out_of_clutchd(hil_flood):
    rate = hil_flood.flood_frames / hil_flood.session_s
    print(f"\nflood {hil_flood.flood_frames} frames in {hil_flood.session_s:.1f} s ({rate:.0f}/s); "
          f"clutchd's {hil_flood.filters_on_inputs} filters passed {hil_flood.filter_matches} frames, "
          f"the vehicle sent {hil_flood.inputs_sent} on those IDs")
    assert rate >= FLOOD_MIN_FRAMES_PER_S
    assert hil_flood.filters_on_inputs == len(vcan_hil.INPUT_IDS)
    # exactly the vehicle's frames on clutchd's IDs reached clutchd's socket, not one flood frame
    assert hil_flood.filter_matches == hil_flood.inputs_sent


def test_flood_keeps_the_tick_budget(baseline, flooded):
    def skipped_share(s):
        return s.skipped / (s.ticks + s.skipped)

    base, flood = skipped_share(baseline["session"]), skipped_share(flooded["session"])
    print(f"\nskipped ticks: {base:.1%} without flood, {flood:.1%} with it")
    assert flood <= base + FLOOD_EXTRA_SKIPPED_MAX


def test_flood_keeps_the_control_figures(flooded):
    assert_control_quality(flooded)


# Issue 20 over the kernel's bus: the session in neutral (vcan_hil.neutral_scenario) with the
# engine ECU reporting 1.5x its torque. Both sides see the clutch, so clutchd learns the torque
# constant from the neutral windows (core/netorque.py) while the fused estimate leans on the motor
# side: on simulated time (tests/hil) l c is 1.013 after these 5 engagements, the tracking
# 2.06 Nm against 12.9 Nm with nothing learned. In real time the skipped ticks cost the windows
# samples; the bound on l is the 3 % plus the 2 % the five engagements leave unaveraged.
WRONG_MAP_C = 1.5
WRONG_MAP_L_REL_TOL = 0.05


@pytest.fixture(scope="module")
def wrong_map(hil_wrong_map):
    return figures(hil_wrong_map)


def test_two_process_hil_with_a_wrong_engine_map_learns_l_and_tracks(wrong_map, tmp_path):
    from dataclasses import replace

    from clutchd import config as config_mod
    from clutchd import hil
    from clutchd.sim.scenario import load_scenario, scenario_with

    a = wrong_map["session"].aligned
    assert metrics.engagements(a) == ENGAGEMENTS
    l_c = vcan_hil.last_finite(a.l_hat) * WRONG_MAP_C
    # the nominal map on the same vehicle, simulated time: nothing learned, nothing uses the engine torque
    sc = scenario_with(load_scenario(vcan_hil.neutral_scenario(tmp_path / "scenario.yaml")),
                       **{"engine_ecu.torque_factor": WRONG_MAP_C})
    cfg = config_mod.Config()
    cfg = replace(cfg, control=replace(cfg.control, tptm=replace(cfg.control.tptm, learn=False)))
    nominal = metrics.tracking_rms_nm(metrics.align(hil.closed_loop(sc, cfg)), range(1, ENGAGEMENTS + 1))
    print(f"c = {WRONG_MAP_C}: l c {l_c:.4f}, tracking {wrong_map['tracking_rms_nm']:.2f} Nm "
          f"(nominal map {nominal:.2f} Nm)")
    assert abs(l_c - 1.0) <= WRONG_MAP_L_REL_TOL
    assert wrong_map["estimate_rms_nm"] <= ESTIMATE_RMS_MAX_NM
    assert wrong_map["tracking_rms_nm"] <= min(TRACKING_RMS_MAX_NM, 0.5 * nominal)
