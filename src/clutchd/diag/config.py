"""The ``diag:`` section: UDS (ISO 14229-1) on ISO-TP (ISO 15765-2) and the fault memory.

Defaults work on the shipped virtual vehicle; on a real vehicle change at least
``security_secret`` (per vehicle: whoever knows it may reset the adaptation) and,
if the IDs are taken, the three CAN IDs.
"""

from __future__ import annotations

from dataclasses import dataclass

from clutchd.params import param, require

_STD_ID_MAX = 0x7FF


@dataclass(frozen=True)
class DiagConfig:
    enabled: bool = True
    # ISO 15765-2 normal addressing, 11-bit IDs (ISO 15765-4 style, the engine range's
    # sixth pair): requests to clutchd, clutchd's responses, and the functional request ID
    request_id: int = param(0x7E5, 0, _STD_ID_MAX, "", "physical request ID (tester -> clutchd)")
    response_id: int = param(0x7ED, 0, _STD_ID_MAX, "", "response ID (clutchd -> tester)")
    functional_id: int = param(0x7DF, 0, _STD_ID_MAX, "", "functional request ID (tester -> all)")
    # ISO 15765-2 flow control that clutchd sends as receiver
    isotp_block_size: int = param(8, 0, 255, "frames", "consecutive frames per flow control (0: all)")
    isotp_stmin_ms: int = param(0, 0, 127, "ms", "minimum separation time asked of the tester")
    isotp_padding: int = param(0xCC, 0, 255, "", "padding byte of short frames")
    isotp_timeout_ms: int = param(1000, 10, 60000, "ms", "N_Bs / N_Cr: flow control and consecutive "
                                  "frame timeouts")
    # ISO 14229-2 timing
    p2_server_ms: int = param(50, 1, 65535, "ms", "P2server, announced in the session response")
    p2_star_server_ms: int = param(5000, 10, 655350, "ms", "P2*server, announced in the session response")
    s3_server_s: float = param(5.0, 0.5, 3600.0, "s", "a non-default session without a request for this "
                               "long falls back to the default session (and locks)")
    # SecurityAccess (0x27), level 1: key = first 4 bytes of HMAC-SHA256(secret, seed)
    security_secret: str = "636c75746368642d7669727475616c"   # hex; "clutchd-virtual": CHANGE PER VEHICLE
    security_max_attempts: int = param(3, 1, 255, "", "wrong keys before NRC 0x36 and the delay")
    security_delay_s: float = param(10.0, 0.0, 3600.0, "s", "after too many wrong keys, no seed "
                                    "(NRC 0x37) for this long")
    max_request_bytes: int = param(4095, 8, 4095, "bytes", "longer requests are refused (NRC 0x13)")
    max_dids_per_request: int = param(16, 1, 64, "", "ReadDataByIdentifier: more DIDs refused (NRC 0x13)")
    requests_per_s_max: float = param(100.0, 1.0, 10000.0, "1/s", "requests beyond this rate are "
                                      "dropped unanswered and counted (a flooding tester)")
    # RoutineControl "reset adaptation" and ECUReset only while the clutch is open:
    # no slip engagement and a target pressure at or below this
    reset_max_pressure_bar: float = param(0.5, 0.0, 20.0, "bar", "highest target pressure at which "
                                          "the adaptation may be reset")
    # fault memory (ISO 14229-1 Annex D status bits)
    fault_memory_path: str = ""     # empty: beside the learned values, "<state file>.dtc.json"
    debounce_ticks: int = param(10, 1, 100000, "ticks", "a state fault (link down, inputs invalid, ...) "
                                "must persist this long to be reported failed")
    event_debounce_ticks: int = param(1, 1, 100000, "ticks", "the same for an event fault (a bad "
                                      "CRC, a late tick): ticks with a new event in a row")
    event_pass_ticks: int = param(10, 1, 100000, "ticks", "an event fault's test passes after this "
                                  "many ticks without a new event")
    aging_cycles: int = param(40, 1, 255, "cycles", "a confirmed DTC is forgotten after this many "
                              "operation cycles with its test passed and never failed")
    max_records: int = param(16, 1, 255, "", "DTC records (snapshot, counters) kept; beyond, the "
                             "oldest not currently failing is displaced")
    monitor_start_delay_s: float = param(1.0, 0.0, 600.0, "s", "monitors run this long after the "
                                         "start (the other ECUs may start later)")
    save_min_interval_s: float = param(1.0, 0.05, 3600.0, "s", "a changed fault memory is saved at "
                                       "most this often (and once more at stop)")

    def __post_init__(self) -> None:
        ids = (self.request_id, self.response_id, self.functional_id)
        require(len(set(ids)) == 3, "request_id, response_id and functional_id must differ")
        try:
            secret = bytes.fromhex(self.security_secret)
        except ValueError:
            raise ValueError("security_secret: expected hex digits") from None
        require(len(secret) >= 8, "security_secret: at least 8 bytes (16 hex digits)")

    @property
    def secret(self) -> bytes:
        return bytes.fromhex(self.security_secret)


def id_conflict(diag: DiagConfig, frames_by_id: dict[int, str]) -> tuple[str, str] | None:
    """(key, message) if a diagnostic ID is also a frame of the DBC (11-bit IDs), else None."""
    if not diag.enabled:
        return None
    for key in ("request_id", "response_id", "functional_id"):
        can_id = getattr(diag, key)
        if can_id in frames_by_id:
            return f"diag.{key}", f"{can_id:#05x} is the DBC's frame {frames_by_id[can_id]}: choose a free ID"
    return None
