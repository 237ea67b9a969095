"""The monitors: what clutchd already detects, as one test result per DTC and tick.

``Observation`` is what the shell copies each tick from the link, the parser, the
controller's outputs and its own counters (numbers and flags, no objects);
``Monitors.evaluate`` turns it into ``{monitor name: FAILED | PASSED | None}`` for
``FaultMemory.step``. State monitors fail while a condition holds (the link is
bus-off); event monitors fail in a tick in which their counter grew (a frame with
a bad CRC arrived) and pass once it has not grown for ``event_pass_ticks`` (in
between: not completed, so a fault that recurs every few ticks stays failed). Before ``start_delay_s``
every result is None (not run): the other ECUs may start after clutchd.
Deterministic and I/O-free.
"""

from __future__ import annotations

from dataclasses import dataclass

from clutchd.bus.transport import LINK_BUS_OFF, LINK_UP
from clutchd.diag.dtc import FAILED, PASSED

# event monitors: monitor name -> the Observation counter that counts its events
EVENT_COUNTERS = {
    "other_sender": "foreign_frames",
    "request_clamped": "request_clamped",
    "crc": "crc_errors",
    "counter": "counter_errors",
    "late_tick": "skipped_ticks",
    "save_failed": "save_failed",
}


@dataclass
class Observation:
    """One tick's view of clutchd's fault detection (filled by the shell, reused)."""

    link_state: str = LINK_UP
    measurements_valid: bool = True
    request_valid: bool = True
    estimates_disagree: bool = False
    foreign_frames: int = 0          # frames of another node on clutchd's IDs
    request_clamped: int = 0         # requests clamped (absolute or rate limit)
    crc_errors: int = 0              # received frames dropped for their CRC
    counter_errors: int = 0          # repeated counters (dropped) + counter jumps
    skipped_ticks: int = 0           # tick slots skipped by late wake-ups
    save_failed: int = 0             # learned-value saves that failed

    def same_as(self, other: "Observation") -> bool:
        """Every field equal (field by field: the dataclass ``==`` would build two tuples)."""
        return (self.link_state == other.link_state and self.measurements_valid == other.measurements_valid
                and self.request_valid == other.request_valid
                and self.estimates_disagree == other.estimates_disagree
                and self.foreign_frames == other.foreign_frames and self.request_clamped == other.request_clamped
                and self.crc_errors == other.crc_errors and self.counter_errors == other.counter_errors
                and self.skipped_ticks == other.skipped_ticks and self.save_failed == other.save_failed)

    def copy_from(self, other: "Observation") -> None:
        self.link_state, self.measurements_valid = other.link_state, other.measurements_valid
        self.request_valid, self.estimates_disagree = other.request_valid, other.estimates_disagree
        self.foreign_frames, self.request_clamped = other.foreign_frames, other.request_clamped
        self.crc_errors, self.counter_errors = other.crc_errors, other.counter_errors
        self.skipped_ticks, self.save_failed = other.skipped_ticks, other.save_failed


STATE_MONITORS = ("bus_off", "link", "measurements", "request", "disagree")
MONITOR_NAMES = (*STATE_MONITORS, *EVENT_COUNTERS)
_EVENT_ITEMS = tuple(EVENT_COUNTERS.items())


class Monitors:
    """The results dict and the last counts are allocated once and updated in place: ``evaluate``
    runs in the control loop's tick, and its result is valid until the next call."""

    def __init__(self, start_delay_s: float, event_pass_ticks: int = 1) -> None:
        self._start_delay_s = start_delay_s
        self._pass_ticks = event_pass_ticks
        self._quiet = dict.fromkeys(EVENT_COUNTERS, event_pass_ticks)   # ticks without a new event
        self._t0_s: float | None = None
        self._last: dict[str, int | None] = dict.fromkeys(EVENT_COUNTERS)   # None: no count yet
        self._out: dict[str, bool | None] = dict.fromkeys(MONITOR_NAMES)
        self._was_steady = False             # the last tick: link up, inputs valid

    def evaluate(self, t_s: float, obs: Observation) -> dict[str, bool | None]:
        """This tick's result per monitor (the same dict each call, updated in place)."""
        if self._t0_s is None:
            self._t0_s = t_s
        out, last = self._out, self._last
        if t_s - self._t0_s < self._start_delay_s:
            for name, attr in _EVENT_ITEMS:
                last[name] = getattr(obs, attr)
            for name in MONITOR_NAMES:
                out[name] = None
            return out
        link_ok = obs.link_state == LINK_UP
        out["bus_off"] = FAILED if obs.link_state == LINK_BUS_OFF else PASSED if link_ok else None
        out["link"] = PASSED if link_ok else FAILED if obs.link_state != LINK_BUS_OFF else None
        # while the link is out the inputs go stale because of it: the link's DTC says so
        out["measurements"] = (PASSED if obs.measurements_valid else FAILED) if link_ok else None
        out["request"] = (PASSED if obs.request_valid else FAILED) if link_ok else None
        out["disagree"] = FAILED if obs.estimates_disagree else PASSED
        quiet = self._quiet
        for name, attr in _EVENT_ITEMS:
            n = getattr(obs, attr)
            before = last[name]
            last[name] = n
            if before is not None and n > before:
                quiet[name] = 0
                out[name] = FAILED
            else:
                q = quiet[name] = min(quiet[name] + 1, self._pass_ticks)
                out[name] = PASSED if q >= self._pass_ticks else None
        steady = link_ok and obs.measurements_valid and obs.request_valid
        if not (steady and self._was_steady):
            # the first frame after an outage (clutchd's link, or a sender's timeout) jumps
            # its counter: that is the outage's DTC (and AUTOSAR E2E's receiver, too, starts
            # its sequence check afresh after a timeout)
            out["counter"] = None
        self._was_steady = steady
        return out
