"""The UDS server on its own (pure): every service's positive response and each NRC, byte for byte,
against ISO 14229-1's formats; security attempts and delay; S3; functional addressing; a flood."""

from __future__ import annotations

import hashlib
import hmac

import pytest

from clutchd.diag import dids as did_table
from clutchd.diag.config import DiagConfig
from clutchd.diag.dtc import FAILED, FaultMemory, FaultMemoryParams
from clutchd.diag.uds import Action, UdsParams, UdsServer

SECRET = bytes.fromhex("00112233445566778899")
SEED = bytes.fromhex("a1b2c3d4")


def params(**kw) -> UdsParams:
    """The server's parameters as clutchd builds them: from a ``diag:`` section."""
    kw.setdefault("security_secret", SECRET.hex())
    return UdsParams.from_config(DiagConfig(**kw))


PARAMS = params(p2_server_ms=50, p2_star_server_ms=5000, s3_server_s=5.0, security_max_attempts=3,
                security_delay_s=10.0, max_request_bytes=64, max_dids_per_request=4, requests_per_s_max=1000.0)


def key_for(seed: bytes) -> bytes:
    # the algorithm written out again (not the module's function): HMAC-SHA256, first 4 bytes
    return hmac.new(SECRET, seed, hashlib.sha256).digest()[:4]


class Port:
    def __init__(self) -> None:
        self.fault_memory = FaultMemory(FaultMemoryParams(debounce_ticks=1))
        self.fault_memory.start_cycle()
        self.open = True

    def read_did(self, did: int):
        if did == 0x0100:
            return did_table.encode(did_table.BY_ID[0x0100], {"alpha": 1.2345})
        if did == 0xF195:
            return did_table.encode(did_table.BY_ID[0xF195], "clutchd 0.1.0")
        return None

    def clutch_open(self) -> bool:
        return self.open


class UdsTester:
    def __init__(self, params=PARAMS) -> None:
        self.server = UdsServer(params, lambda n: SEED[:n])
        self.port = Port()
        self.t = 0.0

    def req(self, hexstr: str, functional: bool = False, dt: float = 0.01):
        self.t += dt
        reply = self.server.handle(self.t, bytes.fromhex(hexstr.replace(" ", "")), functional, self.port)
        self.actions = reply.actions
        return reply.response.hex(" ") if reply.response is not None else None

    def unlock(self) -> None:
        assert self.req("10 03") == "50 03 00 32 01 f4"
        assert self.req("27 01") == "67 01 " + SEED.hex(" ")
        assert self.req("27 02 " + key_for(SEED).hex()) == "67 02"


def nrc(sid: str, code: int) -> str:
    return f"7f {sid} {code:02x}"


# -- 0x10 DiagnosticSessionControl, 0x3E TesterPresent, unknown services ------------------------

def test_session_control_and_timing_parameters():
    t = UdsTester()
    # P2server 50 ms = 0x0032, P2*server 5000 ms in 10 ms = 0x01F4 (ISO 14229-2 Table 4)
    assert t.req("10 01") == "50 01 00 32 01 f4"
    assert t.req("10 03") == "50 03 00 32 01 f4" and t.server.session == 3
    assert t.req("10 02") == nrc("10", 0x12)            # programming: not supported
    assert t.req("10 83") is None and t.server.session == 3   # suppressPosRspMsgIndicationBit
    assert t.req("10") == nrc("10", 0x13)
    assert t.req("10 01 00") == nrc("10", 0x13)


def test_tester_present():
    t = UdsTester()
    assert t.req("3e 00") == "7e 00"
    assert t.req("3e 80") is None
    assert t.req("3e 01") == nrc("3e", 0x12)
    assert t.req("3e 00 00") == nrc("3e", 0x13)


def test_unknown_service_and_empty_request():
    t = UdsTester()
    assert t.req("2e f1 90 00") == nrc("2e", 0x11)      # WriteDataByIdentifier: not offered
    assert t.req("85 01") == nrc("85", 0x11)
    assert t.req("") == nrc("00", 0x13)
    assert t.req("22 " + "f1 95 " * 40) == nrc("22", 0x13)    # longer than max_request_bytes


def test_functional_requests_get_no_0x11_0x12_0x31_0x7f():
    t = UdsTester()
    assert t.req("85 01", functional=True) is None
    assert t.req("3e 05", functional=True) is None       # 0x12
    assert t.req("22 12 34", functional=True) is None    # 0x31
    assert t.req("27 01", functional=True) is None       # 0x7F (default session)
    assert t.req("3e 00 00", functional=True) == nrc("3e", 0x13)   # other NRCs are sent
    assert t.req("3e 00", functional=True) == "7e 00"
    assert t.server.counters.nrc == {0x11: 1, 0x12: 1, 0x31: 1, 0x7F: 1, 0x13: 1}


def test_s3_timeout_back_to_default_and_locked():
    t = UdsTester()
    t.unlock()
    assert t.req("3e 00", dt=4.9) == "7e 00"             # kept alive
    assert t.server.session == 3 and t.server.unlocked
    assert t.req("31 01 02 01", dt=5.1) == nrc("31", 0x7F)   # S3 expired: default session
    assert t.server.session == 1 and not t.server.unlocked and t.server.counters.s3_timeouts == 1


# -- 0x22 ReadDataByIdentifier --------------------------------------------------------------

def test_read_data_by_identifier():
    t = UdsTester()
    assert t.req("22 01 00") == "62 01 00 30 39"         # alpha 1.2345 / 0.0001 = 12345 = 0x3039
    assert t.req("22 f1 95 01 00") == "62 f1 95 " + b"clutchd 0.1.0   ".hex(" ") + " 01 00 30 39"
    assert t.req("22 01 00 12 34") == "62 01 00 30 39"   # the unsupported one left out
    assert t.req("22 12 34") == nrc("22", 0x31)          # none supported
    assert t.req("22 01") == nrc("22", 0x13)
    assert t.req("22") == nrc("22", 0x13)
    assert t.req("22 01 00 01 00 01 00 01 00 01 00") == nrc("22", 0x13)   # 5 > max_dids_per_request


# -- 0x27 SecurityAccess ----------------------------------------------------------------------

def test_security_access_only_in_extended_session():
    t = UdsTester()
    assert t.req("27 01") == nrc("27", 0x7F)


def test_security_unlock_and_zero_seed_when_unlocked():
    t = UdsTester()
    t.unlock()
    assert t.server.unlocked
    assert t.req("27 01") == "67 01 00 00 00 00"


def test_security_errors():
    t = UdsTester()
    t.req("10 03")
    assert t.req("27 02 00 00 00 00") == nrc("27", 0x24)     # key without a seed
    assert t.req("27 03") == nrc("27", 0x12)
    assert t.req("27 01 00") == nrc("27", 0x13)
    t.req("27 01")
    assert t.req("27 02 00 00") == nrc("27", 0x13)          # malformed: the seed stays good
    assert t.req("27 02 00 00 00 00") == nrc("27", 0x35)    # a wrong key uses the seed up
    assert t.req("27 02 " + key_for(SEED).hex()) == nrc("27", 0x24)


def test_wrong_keys_attempts_and_delay():
    t = UdsTester()
    t.req("10 03")
    bad = bytes(b ^ 0xFF for b in key_for(SEED)).hex()
    t.req("27 01")
    assert t.req("27 02 " + bad) == nrc("27", 0x35)
    t.req("27 01")
    assert t.req("27 02 " + bad) == nrc("27", 0x35)
    t.req("27 01")
    assert t.req("27 02 " + bad) == nrc("27", 0x36)          # the third wrong key
    assert t.req("27 01", dt=1.0) == nrc("27", 0x37)         # delay of 10 s running
    assert t.req("3e 00", dt=4.0) == "7e 00"                 # keeps the session (S3)
    assert t.req("27 01", dt=4.9) == nrc("27", 0x37)         # 9.9 s after
    assert t.req("27 01", dt=0.2) == "67 01 " + SEED.hex(" ")   # 10.1 s after: a seed again
    assert t.req("27 02 " + key_for(SEED).hex()) == "67 02"
    assert t.server.unlocked and t.server.session == 3
    assert t.server.counters.invalid_keys == 3 and t.server.counters.lockouts == 1


def test_session_change_locks():
    t = UdsTester()
    t.unlock()
    t.req("10 03")
    assert not t.server.unlocked
    assert t.req("31 01 02 01") == nrc("31", 0x33)


# -- 0x31 RoutineControl reset adaptation, 0x11 ECUReset, 0x14 ClearDiagnosticInformation -----

def test_reset_adaptation_routine():
    t = UdsTester()
    assert t.req("31 01 02 01") == nrc("31", 0x7F)           # default session
    t.req("10 03")
    assert t.req("31 01 02 01") == nrc("31", 0x33)           # locked
    assert t.actions == ()
    t.req("27 01")
    t.req("27 02 " + key_for(SEED).hex())
    assert t.req("31 01 12 34") == nrc("31", 0x31)           # unknown routine
    assert t.req("31 02 02 01") == nrc("31", 0x12)           # stop: nothing to stop
    assert t.req("31 04 02 01") == nrc("31", 0x12)
    assert t.req("31 01 02") == nrc("31", 0x13)
    assert t.req("31 01 02 01 00") == nrc("31", 0x13)
    t.port.open = False
    assert t.req("31 01 02 01") == nrc("31", 0x22)           # clutch engaged
    assert t.actions == ()
    t.port.open = True
    assert t.req("31 01 02 01") == "71 01 02 01 00"
    assert t.actions == (Action("reset_adaptation"),)
    assert t.req("31 03 02 01") == "71 03 02 01 00" and t.actions == ()
    assert t.req("31 81 02 01") is None and t.actions == (Action("reset_adaptation"),)


def test_ecu_reset():
    t = UdsTester()
    assert t.req("11 03") == nrc("11", 0x7F)
    t.req("10 03")
    assert t.req("11 03") == nrc("11", 0x33)
    t.req("27 01")
    t.req("27 02 " + key_for(SEED).hex())
    assert t.req("11 01") == nrc("11", 0x12)                 # hard reset: not offered
    assert t.req("11 03 00") == nrc("11", 0x13)
    t.port.open = False
    assert t.req("11 03") == nrc("11", 0x22)
    t.port.open = True
    assert t.req("11 03") == "51 03" and t.actions == (Action("ecu_reset"),)
    assert t.server.session == 1 and not t.server.unlocked


def test_clear_diagnostic_information():
    t = UdsTester()
    assert t.req("14 ff ff ff") == nrc("14", 0x7F)
    t.req("10 03")
    assert t.req("14 ff ff ff") == nrc("14", 0x33)
    t.req("27 01")
    t.req("27 02 " + key_for(SEED).hex())
    assert t.req("14 ff ff") == nrc("14", 0x13)
    assert t.req("14 12 34 56") == nrc("14", 0x31)           # not a DTC of clutchd's
    assert t.req("14 c0 01 88") == "54" and t.actions == (Action("clear_dtc", 0xC00188),)
    assert t.req("14 ff ff ff") == "54" and t.actions == (Action("clear_dtc", 0xFFFFFF),)


# -- 0x19 ReadDTCInformation ------------------------------------------------------------------

def test_read_dtc_information():
    t = UdsTester()
    memory = t.port.fault_memory
    memory.step(12.5, {"bus_off": FAILED, "crc": FAILED},
                lambda: {"eng_speed_rpm": 800.0, "ctrl_mode": 3.0, "target_pressure_bar": 2.0})
    memory.step(12.51, {"crc": False}, dict)
    # 0x01: availability mask 0x7F, format ISO 14229-1 (0x01), count
    assert t.req("19 01 08") == "59 01 7f 01 00 02"
    assert t.req("19 01 01") == "59 01 7f 01 00 01"          # only bus-off is failing now
    # 0x02: DTC (3 bytes) + status each; bus-off 0x2F, CRC 0x2E (passed since)
    assert t.req("19 02 08") == "59 02 7f c0 01 88 2f c4 00 83 2e"
    assert t.req("19 02 80") == "59 02 7f"                    # bit 7 not supported: nothing
    # 0x04: DTC, status, record 1 with one DID 0x0120 (the inputs snapshot)
    resp = bytes.fromhex(t.req("19 04 c0 01 88 01").replace(" ", ""))
    assert resp[:8] == bytes.fromhex("5904c001882f0101") and resp[8:10] == b"\x01\x20"
    snap = did_table.decode(did_table.BY_ID[0x0120], resp[10:])
    assert snap["eng_speed_rpm"] == 800.0 and snap["ctrl_mode"] == 3 and snap["target_pressure_bar"] == 2.0
    assert snap["oil_temp_degc"] != snap["oil_temp_degc"]     # not stored: not available (NaN)
    assert t.req("19 04 c0 01 88 ff") == t.req("19 04 c0 01 88 01")
    assert t.req("19 04 c0 01 00 01") == "59 04 c0 01 00 50"  # no record stored: DTC and status only
    assert t.req("19 04 12 34 56 01") == nrc("19", 0x31)
    assert t.req("19 04 c0 01 88 02") == nrc("19", 0x31)
    assert t.req("19 04 c0 01 88") == nrc("19", 0x13)
    assert t.req("19 02") == nrc("19", 0x13)
    # 0x06: occurrences 1, aging 0, first / last occurrence 12 s (the stamps given to step)
    assert t.req("19 06 c0 01 88 ff") == ("59 06 c0 01 88 2f 01 00 00 00 01 02 00 00 00 00 "
                                          "10 00 00 00 0c 11 00 00 00 0c")
    assert t.req("19 06 c0 01 88 01") == "59 06 c0 01 88 2f 01 00 00 00 01"
    assert t.req("19 06 c0 01 00 ff") == "59 06 c0 01 00 50"    # no record stored
    assert t.req("19 06 c0 01 88 03") == nrc("19", 0x31)
    assert t.req("19 06 c0 01 88") == nrc("19", 0x13)
    assert t.req("19 0a") == nrc("19", 0x12)
    assert t.req("19") == nrc("19", 0x13)


# -- a flood ----------------------------------------------------------------------------------

def test_flood_dropped_beyond_the_rate():
    t = UdsTester(params(requests_per_s_max=100.0))
    answered = sum(t.req("3e 00", dt=0.001) is not None for _ in range(1000))   # 1000 in 1 s
    # the bucket holds 100 and refills 100/s: about 200 answered, 800 dropped
    assert 190 <= answered <= 210
    assert t.server.counters.dropped_flood == 1000 - answered
    assert t.req("3e 00", dt=0.05) == "7e 00"


@pytest.mark.parametrize("n", [1, 2, 3])
def test_max_attempts_parameter(n):
    t = UdsTester(params(security_max_attempts=n, requests_per_s_max=1000.0))
    t.req("10 03")
    codes = []
    for _ in range(n):
        t.req("27 01")
        codes.append(t.req("27 02 00 00 00 00"))
    assert codes == [nrc("27", 0x35)] * (n - 1) + [nrc("27", 0x36)]
