"""A diagnostic flood (a tester hammering requests at half a 500 kbit/s bus's capacity, malformed
ISO-TP frames, a wrong key again and again) and what it costs the control loop.

Three phases of one run: quiet; the same frame rate on an ID nobody listens to (what the frames
themselves cost: python-can's virtual bus delivers every frame to every bus object of the
process, clutchd's control link included, which on socketcan the kernel's filters spare it);
the diagnostic flood. Asserted, independent of the host's load: the loop thread's CPU time on
the flood's requests (the UDS server's share of the loop, rate-limited), the server's answers
during and after it, and that CCU_1 kept coming. The cadence of the three phases is printed:
on a host at load average 12 on 2 cores, the diagnostic flood's ISO-TP threads (can-isotp's,
sharing the GIL with the loop) were seen to cost ticks that the unrelated frames did not"""

from __future__ import annotations

import time

import can
import pytest

from live_rig import LiveVehicle, live_config, raw

PHASE_S = 2.0
FRAMES_PER_S = 2000          # half of what a 500 kbit/s bus carries
BATCH = 20
UNRELATED_ID = 0x7A0

FRAMES = [
    bytes([0x02, 0x3E, 0x00]) + bytes(5),                  # TesterPresent
    bytes([0x02, 0x10, 0x03]) + bytes(5),                  # extended session
    bytes([0x02, 0x27, 0x01]) + bytes(5),                  # a seed ...
    bytes([0x06, 0x27, 0x02, 1, 2, 3, 4, 0]),              # ... and a wrong key
    bytes([0x03, 0x22, 0x01, 0x00, 0, 0, 0, 0]),           # alpha
    bytes([0x21, 1, 2, 3, 4, 5, 6, 7]),                    # stray consecutive frame
    bytes([0x10, 0x40, 0x22, 1, 2, 3, 4, 5]),              # first frame, never continued
    bytes([0xF5, 0, 0, 0, 0, 0, 0, 0]),                    # invalid PCI
    bytes([0x02, 0x3E, 0x00]),                             # short DLC
]


def flood(can_kwargs, ids, seconds: float) -> int:
    bus = can.Bus(**can_kwargs)
    t_end = time.monotonic() + seconds
    k = 0
    try:
        while time.monotonic() < t_end:
            for _ in range(BATCH):
                bus.send(can.Message(arbitration_id=ids[k % len(ids)], is_extended_id=False,
                                     data=FRAMES[k % len(FRAMES)]))
                k += 1
            time.sleep(BATCH / FRAMES_PER_S)
    finally:
        bus.shutdown()
    return k


def p99(values):
    return sorted(values)[int(0.99 * len(values))]


@pytest.mark.realtime
def test_flood_is_rate_limited_cheap_for_the_loop_and_ccu1_keeps_coming(cfg, plan, db):
    """Asserted: the flood is answered up to the rate limit and the rest dropped, its requests cost
    the loop thread little CPU, the server answers after it, CCU_1 kept coming. The tick lateness
    and CCU_1 cadence per phase are only printed (host-dependent: the module doc)."""
    lcfg = live_config(cfg, security_delay_s=0.2)
    d = lcfg.diag
    lateness: list[tuple[float, float]] = []
    phases = {}
    sent = {}
    with LiveVehicle(lcfg, plan, db) as v:
        v.on_loop(lambda s: s.tick_hooks.append(lambda t, inp, out: lateness.append((t, time.monotonic() - t))))
        time.sleep(0.3)
        t0 = time.monotonic()
        time.sleep(PHASE_S)
        phases["quiet"] = (t0, time.monotonic())
        t0 = time.monotonic()
        sent["unrelated"] = flood(lcfg.can, [UNRELATED_ID], PHASE_S)
        phases["unrelated"] = (t0, time.monotonic())
        t0 = time.monotonic()
        sent["diag"] = flood(lcfg.can, [d.request_id] * 4 + [d.functional_id], PHASE_S)
        phases["diag"] = (t0, time.monotonic())
        time.sleep(0.1)
        counters = v.on_loop(lambda s: s.diag.server.counters)
        isotp_errors = v.on_loop(lambda s: s.diag.endpoint.isotp_errors)
        cpu_s = v.on_loop(lambda s: s.diag.request_cpu_s)
        time.sleep(1.0)                                  # the rate limit's bucket refills
        with v.client() as c:
            answer = raw(c, "10 01")
    figures = {}
    for name, (a, b) in phases.items():
        ticks = [late for t, late in lateness if a <= t < b]
        ccu1 = [t for t in v.ccu1_s if a <= t < b]
        figures[name] = {"ticks_per_s": len(ticks) / (b - a), "ccu1_per_s": len(ccu1) / (b - a),
                         "p99_ms": p99(ticks) * 1e3, "max_ccu1_gap_s": max(y - x for x, y in zip(ccu1, ccu1[1:]))}
    print(f"\nflood: {sent} frames; UDS {counters.requests} requests ({cpu_s * 1e3:.1f} ms of the loop's CPU), "
          f"{counters.dropped_flood} dropped, "
          f"{counters.invalid_keys} wrong keys, {counters.lockouts} lockouts, {isotp_errors} ISO-TP errors; "
          + "; ".join(f"{n}: {f['ticks_per_s']:.1f} ticks/s, {f['ccu1_per_s']:.1f} CCU_1/s, p99 {f['p99_ms']:.2f} ms"
                      for n, f in figures.items()))
    # the flood was one: requests answered up to the rate, the rest dropped, wrong keys locked out
    assert sent["diag"] >= 0.5 * FRAMES_PER_S * PHASE_S
    assert counters.requests >= 0.8 * d.requests_per_s_max * PHASE_S and counters.dropped_flood > 0
    assert counters.invalid_keys >= 3 and counters.lockouts >= 1 and counters.nrc.get(0x37, 0) > 0
    assert isotp_errors > 0
    diag = figures.pop("diag")
    # the loop thread's CPU time on the flood's requests: ~300 answered in 2 s
    share = cpu_s / PHASE_S
    assert share < 0.03, f"UDS took {share:.1%} of the loop thread"
    # the server still answers right after the flood
    assert answer == "50 01 00 32 01 f4"
    # the loop went on: CCU_1 kept coming (no gap of the inputs' timeout, 10 periods, on an idle
    # host none beyond one period; see the module doc for a loaded one)
    assert diag["ccu1_per_s"] > 0 and diag["max_ccu1_gap_s"] < 0.5
