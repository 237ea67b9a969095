"""The UDS server (ISO 14229-1:2020): one request in, one response (or none) and the actions out.

Pure: ``UdsServer.handle(now_s, request, functional, ecu)`` parses a complete
request (the ISO-TP layer's SDU), checks it in the order of ISO 14229-1 7.5
(Figures 5-7: service supported, in this session, length, sub-function, security,
service-specific checks), and returns the response bytes and the state changes the
shell must carry out (``Action``); the ECU's data come in through ``ecu`` (an
``EcuPort``). No bus, no clock, no file: the time is an argument, the seeds come
from the ``random_bytes`` given at construction.

Services (SID: sub-functions / parameters) and where they are allowed:

    0x10 DiagnosticSessionControl   0x01 default, 0x03 extended           any session
    0x11 ECUReset                   0x03 softReset                        extended, unlocked, clutch open
    0x14 ClearDiagnosticInformation groupOfDTC 0xFFFFFF or one DTC        extended, unlocked
    0x19 ReadDTCInformation         0x01, 0x02 by status mask, 0x04 snapshot record, 0x06 extended
                                    data (occurrences, aging, first/last occurrence)
    0x22 ReadDataByIdentifier       the DIDs of diag/dids.py              any session
    0x27 SecurityAccess             0x01 requestSeed, 0x02 sendKey        extended
    0x31 RoutineControl             0x01 start, 0x03 results; RID 0x0201 reset adaptation
                                                                          extended, unlocked, clutch open
    0x3E TesterPresent              0x00                                  any session

SecurityAccess (ISO 14229-1 10.4): a 4-byte random seed; the key is the first 4
bytes of HMAC-SHA256(per-vehicle secret, seed). A seed is good for one sendKey.
A wrong key is NRC 0x35 until the ``max_attempts``-th, which is NRC 0x36 and
starts the delay: a seed is then refused with NRC 0x37 until it has expired. An
unlocked server answers requestSeed with a zero seed. Every session change (but
default -> default) locks; so does the S3 timeout (ISO 14229-2: a non-default
session without a request for ``s3_server_s`` falls back to the default one).

Functionally addressed requests get no negative response 0x11, 0x12, 0x31, 0x7E
or 0x7F (ISO 14229-1 7.5); the suppressPosRspMsgIndicationBit (bit 7 of a
sub-function) suppresses a positive response of 0x10, 0x11, 0x31 and 0x3E.
Requests arriving faster than ``requests_per_s_max`` are dropped unanswered
and counted (a flood must not occupy the loop thread).
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from clutchd.diag import dids as did_table
from clutchd.diag.dtc import GROUP_ALL_DTC, STATUS_AVAILABILITY_MASK, FaultMemory

# service identifiers (ISO 14229-1 Table 23)
SID_DSC, SID_ER, SID_CDTCI, SID_RDTCI, SID_RDBI, SID_SA, SID_RC, SID_TP = (
    0x10, 0x11, 0x14, 0x19, 0x22, 0x27, 0x31, 0x3E)
POSITIVE_OFFSET = 0x40
NEGATIVE_SID = 0x7F

# negative response codes (ISO 14229-1 Table A.1)
NRC_GR = 0x10        # generalReject (the shell's, when a restart it was asked for failed)
NRC_SNS = 0x11       # serviceNotSupported
NRC_SFNS = 0x12      # subFunctionNotSupported
NRC_IMLOIF = 0x13    # incorrectMessageLengthOrInvalidFormat
NRC_BRR = 0x21       # busyRepeatRequest (the shell's, while a restart is being built)
NRC_CNC = 0x22       # conditionsNotCorrect
NRC_RSE = 0x24       # requestSequenceError
NRC_ROOR = 0x31      # requestOutOfRange
NRC_SAD = 0x33       # securityAccessDenied
NRC_IK = 0x35        # invalidKey
NRC_ENOA = 0x36      # exceededNumberOfAttempts
NRC_RTDNE = 0x37     # requiredTimeDelayNotExpired
NRC_SFNSIAS = 0x7E   # subFunctionNotSupportedInActiveSession
NRC_SNSIAS = 0x7F    # serviceNotSupportedInActiveSession
SUPPRESSED_IF_FUNCTIONAL = frozenset({NRC_SNS, NRC_SFNS, NRC_ROOR, NRC_SFNSIAS, NRC_SNSIAS})

SESSION_DEFAULT, SESSION_EXTENDED = 0x01, 0x03
RESET_SOFT = 0x03
SA_REQUEST_SEED, SA_SEND_KEY = 0x01, 0x02
RC_START, RC_STOP, RC_RESULTS = 0x01, 0x02, 0x03
TP_ZERO_SUB_FUNCTION = 0x00
SUPPRESS_POS_RSP = 0x80
RDTCI_NUMBER_BY_MASK, RDTCI_BY_MASK, RDTCI_SNAPSHOT_BY_DTC, RDTCI_EXT_DATA_BY_DTC = 0x01, 0x02, 0x04, 0x06
# DTC extended data records (0x06), each a big-endian u32: occurrences, fault-free operation
# cycles since the last failure (aging), first and last occurrence (Unix s; 0xFFFFFFFF unknown)
EXT_OCCURRENCES, EXT_AGING, EXT_FIRST_S, EXT_LAST_S = 0x01, 0x02, 0x10, 0x11
EXT_RECORDS = (EXT_OCCURRENCES, EXT_AGING, EXT_FIRST_S, EXT_LAST_S)
EXT_RECORD_BYTES = 4
EXT_ALL_RECORDS = 0xFF
U32_MAX = 0xFFFFFFFF
DTC_FORMAT_ISO14229_1 = 0x01          # DTCFormatIdentifier (ISO 14229-1 D.4)
SNAPSHOT_RECORD = 0x01                # clutchd stores one snapshot per DTC, at its first occurrence
SNAPSHOT_ALL_RECORDS = 0xFF
RID_RESET_ADAPTATION = 0x0201         # vehicle manufacturer specific range (ISO 14229-1 F.1)
ROUTINE_DONE = 0x00                   # routineStatusRecord: completed
SEED_BYTES = KEY_BYTES = 4
P2_STAR_RESOLUTION_MS = 10            # P2*server is sent in units of 10 ms (ISO 14229-2 Table 4)


class EcuPort(Protocol):
    """What the server reads from clutchd (the shell implements it)."""

    fault_memory: FaultMemory

    def read_did(self, did: int) -> bytes | None:
        """The DID's bytes, None if not supported."""

    def clutch_open(self) -> bool:
        """True while the adaptation may be reset: no slip engagement, pressure at rest."""


@dataclass(frozen=True)
class Action:
    """A state change the shell carries out before sending the response."""

    kind: str              # "clear_dtc" (arg: group), "reset_adaptation", "ecu_reset"
    arg: int = 0


@dataclass
class Reply:
    response: bytes | None           # None: nothing to send (suppressed or dropped)
    actions: tuple[Action, ...] = ()
    nrc: int | None = None           # the NRC, also when its response is suppressed


@dataclass(frozen=True)
class UdsParams:
    """The server's parameters: no defaults of their own, build them with ``from_config``
    (``DiagConfig`` holds the defaults, once)."""

    p2_server_ms: int
    p2_star_server_ms: int
    s3_server_s: float
    secret: bytes
    max_attempts: int
    delay_s: float
    max_request_bytes: int
    max_dids_per_request: int
    requests_per_s_max: float

    @classmethod
    def from_config(cls, diag) -> "UdsParams":
        return cls(diag.p2_server_ms, diag.p2_star_server_ms, diag.s3_server_s, diag.secret,
                   diag.security_max_attempts, diag.security_delay_s, diag.max_request_bytes,
                   diag.max_dids_per_request, diag.requests_per_s_max)


def security_key(secret: bytes, seed: bytes) -> bytes:
    """The key for ``seed``: the first 4 bytes of HMAC-SHA256(secret, seed) (the tester computes it too)."""
    return hmac.new(secret, seed, hashlib.sha256).digest()[:KEY_BYTES]


def _u32(value: float) -> int:
    """A count or a time as u32, saturated; NaN (not known) is all ones."""
    if value != value:
        return U32_MAX
    return min(max(int(value), 0), U32_MAX - 1)


class _Negative(Exception):
    def __init__(self, nrc: int) -> None:
        super().__init__(f"NRC {nrc:#04x}")
        self.nrc = nrc


@dataclass
class UdsCounters:
    requests: int = 0
    positive: int = 0
    negative: int = 0
    suppressed: int = 0
    dropped_flood: int = 0
    invalid_keys: int = 0
    lockouts: int = 0
    s3_timeouts: int = 0
    nrc: dict[int, int] = field(default_factory=dict)


class UdsServer:
    def __init__(self, params: UdsParams, random_bytes: Callable[[int], bytes]) -> None:
        self.params = params
        self._random_bytes = random_bytes
        self.session = SESSION_DEFAULT
        self.unlocked = False
        self._seed: bytes | None = None
        self._attempts = 0
        self._delay_until_s = -1.0
        self._last_request_s: float | None = None
        self._tokens = params.requests_per_s_max
        self._tokens_t_s: float | None = None
        self.counters = UdsCounters()

    # ------------------------------------------------------------ entry

    def handle(self, now_s: float, request: bytes, functional: bool, ecu: EcuPort) -> Reply:
        if not self._admit(now_s):
            self.counters.dropped_flood += 1
            return Reply(None)
        self.counters.requests += 1
        self._s3(now_s)
        self._last_request_s = now_s
        actions: list[Action] = []
        try:
            if not request:
                raise _Negative(NRC_IMLOIF)
            if len(request) > self.params.max_request_bytes:
                raise _Negative(NRC_IMLOIF)
            handler = self._SERVICES.get(request[0])
            if handler is None:
                raise _Negative(NRC_SNS)
            body = handler(self, now_s, request, ecu, actions)
        except _Negative as neg:
            return self._negative(request[0] if request else 0, neg.nrc, functional)
        if body is None:                   # suppressPosRspMsgIndicationBit
            self.counters.suppressed += 1
            return Reply(None, tuple(actions))
        self.counters.positive += 1
        return Reply(bytes([request[0] + POSITIVE_OFFSET]) + body, tuple(actions))

    def _negative(self, sid: int, nrc: int, functional: bool) -> Reply:
        self.counters.negative += 1
        self.counters.nrc[nrc] = self.counters.nrc.get(nrc, 0) + 1
        if functional and nrc in SUPPRESSED_IF_FUNCTIONAL:
            return Reply(None, (), nrc)
        return Reply(bytes([NEGATIVE_SID, sid, nrc]), (), nrc)

    def _admit(self, now_s: float) -> bool:
        """Token bucket of ``requests_per_s_max`` requests per second, one second deep."""
        rate = self.params.requests_per_s_max
        if self._tokens_t_s is not None:
            self._tokens = min(rate, self._tokens + (now_s - self._tokens_t_s) * rate)
        self._tokens_t_s = now_s
        if self._tokens < 1.0:
            return False
        self._tokens -= 1.0
        return True

    def _s3(self, now_s: float) -> None:
        if (self.session != SESSION_DEFAULT and self._last_request_s is not None
                and now_s - self._last_request_s > self.params.s3_server_s):
            self.counters.s3_timeouts += 1
            self._enter_session(SESSION_DEFAULT)

    def _enter_session(self, session: int) -> None:
        if not (session == SESSION_DEFAULT and self.session == SESSION_DEFAULT):
            self.unlocked = False
            self._seed = None
        self.session = session

    # ------------------------------------------------------------ checks

    def _require_extended(self) -> None:
        if self.session != SESSION_EXTENDED:
            raise _Negative(NRC_SNSIAS)

    def _require_unlocked(self) -> None:
        if not self.unlocked:
            raise _Negative(NRC_SAD)

    @staticmethod
    def _sub_function(request: bytes, min_len: int = 2) -> tuple[int, bool]:
        if len(request) < min_len:
            raise _Negative(NRC_IMLOIF)
        return request[1] & ~SUPPRESS_POS_RSP, bool(request[1] & SUPPRESS_POS_RSP)

    @staticmethod
    def _length(request: bytes, n: int) -> None:
        if len(request) != n:
            raise _Negative(NRC_IMLOIF)

    # ------------------------------------------------------------ services

    def _session_control(self, now_s, request, ecu, actions) -> bytes | None:
        sub, suppress = self._sub_function(request)
        if sub not in (SESSION_DEFAULT, SESSION_EXTENDED):
            raise _Negative(NRC_SFNS)
        self._length(request, 2)
        self._enter_session(sub)
        p = self.params
        body = bytes([sub]) + p.p2_server_ms.to_bytes(2, "big") + \
            (p.p2_star_server_ms // P2_STAR_RESOLUTION_MS).to_bytes(2, "big")
        return None if suppress else body

    def _ecu_reset(self, now_s, request, ecu, actions) -> bytes | None:
        self._require_extended()
        sub, suppress = self._sub_function(request)
        if sub != RESET_SOFT:
            raise _Negative(NRC_SFNS)
        self._length(request, 2)
        self._require_unlocked()
        if not ecu.clutch_open():
            raise _Negative(NRC_CNC)
        actions.append(Action("ecu_reset"))
        self._enter_session(SESSION_DEFAULT)      # the reset ends the session (ISO 14229-1 11.3)
        return None if suppress else bytes([sub])

    def _clear_dtc(self, now_s, request, ecu, actions) -> bytes | None:
        self._require_extended()
        self._length(request, 4)
        group = int.from_bytes(request[1:4], "big")
        if group != GROUP_ALL_DTC and group not in ecu.fault_memory.by_code:
            raise _Negative(NRC_ROOR)
        self._require_unlocked()
        actions.append(Action("clear_dtc", group))
        return b""

    def _read_dtc(self, now_s, request, ecu, actions) -> bytes | None:
        sub, _ = self._sub_function(request)
        memory = ecu.fault_memory
        if sub in (RDTCI_NUMBER_BY_MASK, RDTCI_BY_MASK):
            self._length(request, 3)
            found = memory.matching(request[2])
            head = bytes([sub, STATUS_AVAILABILITY_MASK])
            if sub == RDTCI_NUMBER_BY_MASK:
                return head + bytes([DTC_FORMAT_ISO14229_1]) + len(found).to_bytes(2, "big")
            return head + b"".join(code.to_bytes(3, "big") + bytes([status]) for code, status in found)
        if sub == RDTCI_SNAPSHOT_BY_DTC:
            self._length(request, 6)
            code = int.from_bytes(request[2:5], "big")
            record_number = request[5]
            if code not in memory.by_code or record_number not in (SNAPSHOT_RECORD, SNAPSHOT_ALL_RECORDS):
                raise _Negative(NRC_ROOR)
            body = bytes([sub]) + code.to_bytes(3, "big") + bytes([memory.status[code]])
            record = memory.records.get(code)
            if record is not None:               # no record stored: DTC and status only (ISO 14229-1 11.3.5.5)
                snapshot_did = did_table.BY_ID[did_table.SNAPSHOT_DID]
                body += bytes([SNAPSHOT_RECORD, 1]) + snapshot_did.did.to_bytes(2, "big") + \
                    did_table.encode(snapshot_did, record.snapshot)
            return body
        if sub == RDTCI_EXT_DATA_BY_DTC:
            self._length(request, 6)
            code = int.from_bytes(request[2:5], "big")
            record_number = request[5]
            if code not in memory.by_code or record_number not in (*EXT_RECORDS, EXT_ALL_RECORDS):
                raise _Negative(NRC_ROOR)
            body = bytes([sub]) + code.to_bytes(3, "big") + bytes([memory.status[code]])
            record = memory.records.get(code)
            if record is not None:                # no record stored: DTC and status only
                values = {EXT_OCCURRENCES: record.occurrences, EXT_AGING: record.aged_cycles,
                          EXT_FIRST_S: record.first_s, EXT_LAST_S: record.last_s}
                for number in (EXT_RECORDS if record_number == EXT_ALL_RECORDS else (record_number,)):
                    body += bytes([number]) + _u32(values[number]).to_bytes(EXT_RECORD_BYTES, "big")
            return body
        raise _Negative(NRC_SFNS)

    def _read_data(self, now_s, request, ecu, actions) -> bytes | None:
        n = (len(request) - 1) // 2
        if len(request) < 3 or (len(request) - 1) % 2 or n > self.params.max_dids_per_request:
            raise _Negative(NRC_IMLOIF)
        out = b""
        for i in range(n):
            did = int.from_bytes(request[1 + 2 * i:3 + 2 * i], "big")
            data = ecu.read_did(did)
            if data is not None:
                out += did.to_bytes(2, "big") + data
        if not out:                              # none of them supported (ISO 14229-1 11.2.5)
            raise _Negative(NRC_ROOR)
        return out

    def _security_access(self, now_s, request, ecu, actions) -> bytes | None:
        self._require_extended()
        sub, _ = self._sub_function(request)
        if sub == SA_REQUEST_SEED:
            self._length(request, 2)
            if now_s < self._delay_until_s:
                raise _Negative(NRC_RTDNE)
            if self.unlocked:
                return bytes([sub]) + bytes(SEED_BYTES)
            self._seed = self._random_bytes(SEED_BYTES)
            return bytes([sub]) + self._seed
        if sub == SA_SEND_KEY:
            self._length(request, 2 + KEY_BYTES)
            seed, self._seed = self._seed, None
            if seed is None:
                raise _Negative(NRC_RSE)
            if not hmac.compare_digest(bytes(request[2:]), security_key(self.params.secret, seed)):
                self._attempts += 1
                self.counters.invalid_keys += 1
                if self._attempts >= self.params.max_attempts:
                    self._attempts = 0
                    self._delay_until_s = now_s + self.params.delay_s
                    self.counters.lockouts += 1
                    raise _Negative(NRC_ENOA)
                raise _Negative(NRC_IK)
            self._attempts = 0
            self.unlocked = True
            return bytes([sub])
        raise _Negative(NRC_SFNS)

    def _routine_control(self, now_s, request, ecu, actions) -> bytes | None:
        self._require_extended()
        sub, suppress = self._sub_function(request, 4)
        rid = int.from_bytes(request[2:4], "big")
        if sub not in (RC_START, RC_STOP, RC_RESULTS):
            raise _Negative(NRC_SFNS)
        self._length(request, 4)
        if rid != RID_RESET_ADAPTATION:
            raise _Negative(NRC_ROOR)
        if sub == RC_STOP:                       # the reset is instantaneous: nothing to stop
            raise _Negative(NRC_SFNS)
        self._require_unlocked()
        if sub == RC_START:
            if not ecu.clutch_open():
                raise _Negative(NRC_CNC)
            actions.append(Action("reset_adaptation"))
        body = bytes([sub]) + rid.to_bytes(2, "big") + bytes([ROUTINE_DONE])
        return None if suppress else body

    def _tester_present(self, now_s, request, ecu, actions) -> bytes | None:
        sub, suppress = self._sub_function(request)
        if sub != TP_ZERO_SUB_FUNCTION:
            raise _Negative(NRC_SFNS)
        self._length(request, 2)
        return None if suppress else bytes([sub])

    _SERVICES = {
        SID_DSC: _session_control, SID_ER: _ecu_reset, SID_CDTCI: _clear_dtc, SID_RDTCI: _read_dtc,
        SID_RDBI: _read_data, SID_SA: _security_access, SID_RC: _routine_control, SID_TP: _tester_present,
    }
