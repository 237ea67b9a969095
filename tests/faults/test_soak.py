"""The soak's first run in the suite: random bus faults of every kind into a running clutchd.

``benchmarks/soak.py --hours 24`` runs 24 simulated hours of these (memory slopes need the
hours); here its first run, same seed and checks: one idle-slip scenario (400 s simulated),
clutchd's bus a FaultyBus injecting faults at random instants.
"""

from __future__ import annotations

import importlib.util
import random
from collections import Counter
from pathlib import Path

import pytest

import fault_table as table
from clutchd.bus import faulty
from clutchd.sim.scenario import load_scenario

pytestmark = pytest.mark.slow

SOAK = Path(__file__).resolve().parents[2] / "benchmarks" / "soak.py"
SEED = 1                   # soak.py's default: this is its run 0
FAULTS_MIN = 5             # the run must test something (seed 1 injects 16)


def _soak_module():
    spec = importlib.util.spec_from_file_location("clutchd_soak", SOAK)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_random_faults_for_400_s_leave_clutchd_in_control(cfg, plan):
    soak = _soak_module()
    scenario = load_scenario(soak.SCENARIOS[0])
    schedule = soak.fault_schedule(random.Random(SEED), scenario.duration_s)
    service, injector, watch, overruns = soak.run_once(
        cfg, plan, scenario, None, schedule, scenario.duration_s, lambda inj: soak.Watch(cfg, inj, None))
    injected = Counter(injector.injected)
    link = service.link
    print(f"\nsoak run 0: {sum(injected.values())} faults ({dict(sorted(injected.items()))}), "
          f"{link.faults} episodes, {link.recoveries} recovered; {watch.ticks} ticks; receive queue "
          f"max {watch.max_rx_queue} (goal {soak.rx_queue_goal(cfg, plan)}), bus-off TX queue max "
          f"{watch.max_tx_queue}, overruns {overruns}")
    assert sum(injected.values()) >= FAULTS_MIN
    assert set(injected) <= set(faulty.FAULT_KINDS)
    # every tick ran, every command within the gate, alpha/beta/l within bounds at every tick,
    # every fault episode recovered, nothing stale sent at a bus-off restart
    assert soak.run_problems(cfg, scenario.duration_s, service, injector, watch) == []
    assert watch.max_rx_queue <= soak.rx_queue_goal(cfg, plan) and overruns == 0
    table.record("soak", table.Row(
        f"random faults of every kind (soak run 0: {scenario.name}, {scenario.duration_s:.0f} s)",
        sum(injected.values()), sum(injected.values()),   # asserted above: every episode recovered
        "-", "all episodes ended up", f"faults={link.faults}, recoveries={link.recoveries}; "
        f"receive queue max {watch.max_rx_queue} frames; overruns 0"))


def _schedule_of_run(soak, run_no: int):
    """The scenario and fault schedule of the soak's run ``run_no`` (as it prints them, from 1)."""
    rng = random.Random(SEED)
    for k in range(run_no):
        scenario = load_scenario(soak.SCENARIOS[k % len(soak.SCENARIOS)])
        schedule = soak.fault_schedule(rng, scenario.duration_s)
    return scenario, schedule


# Runs of the 24 h soak whose faults taught the adapters before clutchd stopped it, each run
# with its faults against the same run without any, from nominal values, at the end:
# - 137 (idle-slip): ENOBUFS for 0.87 s inside a slip hold; the actuator ECU timed out and opened
#   the clutch, which grabbed again when the commands came back. Before clutchd stopped learning
#   from ticks whose command had not reached the bus, that taught alpha +11 % for good (1.09 ->
#   1.22 in the soak; 1.07 -> 1.75 from nominal values), and the re-grab at standstill gave a
#   net-torque period with l_k = 2.4 (l 1.0 -> 1.36). The fault cuts one engagement short, which
#   the independent method's average then weighs in: alpha within 3 %, beta within 0.03 bar.
# - 40 (drive): a dead bus for 2.8 s; when it came back the hybrid controller asked lock, then
#   slip, and the engagement began out of the lock transient with T_ec_hat ~290 Nm: alpha 1.43
#   against 1.02 without faults before clutchd learned only from engagements entered from a
#   released clutch (1.07 since). Drive's engagements are 0.4 s slips to synchronise the engine,
#   and how much one of them moves beta depends on where the run's history left the map (on the
#   earlier virtual vehicle one at 334 s moved it 0.09 bar in the faulted run, 0.002 in the
#   clean, no fault within 15 s; now beta ends -0.63 vs -0.47 bar): beta is not compared,
#   alpha within 6 %, l within 0.05. The faults also discard periods that the clean run keeps
#   (with the fused estimate in use: the one at 51.2 s, l_k 1.33, spoiled by the dead bus at
#   51.18-51.23 s), and one period's l_k scatters 0.82-1.33 in both runs: l 0.940 vs 0.973 from
#   20 against 22 periods, all accepted ones outside the dead-bus windows. A taught period moves
#   l by mu (l_k - l) in one step: the 2.4 of run 137 by 0.4.
FAULT_RUNS = [  # run, the fault in it that taught, alpha rel. tol., beta tol. (bar), l tol.
    (137, ("enobufs", 61.1, 62.0), 0.03, 0.03, 0.0),
    (40, ("dead", 281.3, 284.2), 0.06, None, 0.05),
]


@pytest.mark.parametrize("run_no, fault, alpha_rel_tol, beta_tol_bar, l_tol", FAULT_RUNS)
def test_faults_teach_the_adapters_nothing(cfg, plan, run_no, fault, alpha_rel_tol, beta_tol_bar, l_tol):
    soak = _soak_module()
    scenario, schedule = _schedule_of_run(soak, run_no)
    kind, start_s, end_s = fault
    assert (kind, pytest.approx(start_s, abs=0.05), pytest.approx(end_s, abs=0.05)) in schedule
    learned = {}
    for name, faults in (("faulted", schedule), ("clean", [])):
        service, injector, watch, _ = soak.run_once(cfg, plan, scenario, None, faults, scenario.duration_s,
                                                    lambda inj: soak.Watch(cfg, inj, None))
        learned[name] = service.controller.learned_state()
        assert sum(injector.injected.values()) == len(faults)
    f, c = learned["faulted"], learned["clean"]
    print(f"\nsoak run {run_no} ({scenario.name}, {scenario.duration_s:.0f} s, {len(schedule)} faults): alpha "
          f"{f.alpha:.4f} vs {c.alpha:.4f} without faults, beta {f.beta_bar:+.4f} vs {c.beta_bar:+.4f} bar, "
          f"l {f.l_hat:.4f} vs {c.l_hat:.4f}")
    assert abs(f.alpha / c.alpha - 1.0) <= alpha_rel_tol
    if beta_tol_bar is not None:
        assert abs(f.beta_bar - c.beta_bar) <= beta_tol_bar
    assert abs(f.l_hat - c.l_hat) <= l_tol
    if scenario.name == "idle-slip":
        # the vehicle stands: no net-torque period may be accepted (run 137 once had one at l_k 2.4)
        assert f.n_periods == c.n_periods == 0 and f.l_hat == 1.0
