"""End-to-end protection of a frame: alive counter and CRC-8/SAE-J1850 (bus.md).

Profile ``j1850`` (every frame of ``dbc/clutchd.dbc``):
  counter  ``<FRAME>_Counter``, 4 bits: the sender adds 1 modulo 16 per frame sent.
  CRC      ``<FRAME>_CRC``, 8 bits: CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, final
           XOR 0xFF, not reflected) over the frame ID as two little-endian bytes
           followed by the payload with the CRC signal's own bits set to zero.
Profile ``none``: no check (a production DBC without, or with another, scheme).

Receive rule: a CRC mismatch is dropped, a counter equal to the previous one
(a frozen sender) is dropped, a counter that skips values (lost frames) is kept;
all three are counted by the caller (``parser.InputParser``).
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Callable

from cantools.database.can import Message

from clutchd.bus.codec import BitField

CRC8_J1850_POLY = 0x1D
CRC8_J1850_INIT = 0xFF
CRC8_J1850_XOROUT = 0xFF
CRC_BITS = 8
COUNTER_BITS = 4
COUNTER_MODULO = 1 << COUNTER_BITS

# Results of Protection.check, plain ints for the per-frame path.
E2E_OK = 0
E2E_CRC_ERROR = 1        # drop
E2E_COUNTER_REPEAT = 2   # drop
E2E_COUNTER_JUMP = 3     # keep
NO_COUNTER = -1          # "no previous counter" (first frame after start)


def _crc8_table(poly: int) -> bytes:
    """Byte-wise table of the MSB-first CRC-8 with generator ``poly``."""
    table = bytearray(256)
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table[byte] = crc
    return bytes(table)


_J1850_TABLE = _crc8_table(CRC8_J1850_POLY)
J1850_TABLE = _J1850_TABLE
"""The byte-wise register table: ``state = J1850_TABLE[state ^ byte]`` (``replay.batch``
runs it over whole columns of payload bytes)."""


def _crc8_update(state: int, data: bytes) -> int:
    """Run the J1850 register over ``data`` from ``state`` (no final XOR)."""
    table = _J1850_TABLE
    for byte in data:
        state = table[state ^ byte]
    return state


def crc8_j1850(data: bytes | bytearray) -> int:
    """CRC-8/SAE-J1850 of ``data``; ``crc8_j1850(b"123456789") == 0x4B``."""
    return _crc8_update(CRC8_J1850_INIT, data) ^ CRC8_J1850_XOROUT


# ---------------------------------------------------------------- per-frame CRC by 16-bit words
#
# The register is linear over GF(2): running it from state s over n bytes d gives
#     R(s, d) = R(s, 0...0) ^ R(0, d),   R(0, d) = XOR_i R(0, d_i alone at byte i)
# so the CRC of a fixed-length frame is a constant (ID bytes, init, final XOR and
# the zero payload folded in) XOR one table value per 16-bit word of the payload,
# with the CRC field's bits masked out inside the tables: 4 lookups for 8 bytes
# instead of 8 dependent ones.

_WORD = 16


@functools.lru_cache(maxsize=None)
def _byte_table(length: int, position: int) -> tuple[int, ...]:
    """R(0, d) for the n-byte payload that is zero except byte ``position`` = index."""
    table = _J1850_TABLE
    out = []
    for byte in range(256):
        state = table[byte]
        for _ in range(length - 1 - position):   # the zero bytes after it
            state = table[state]
        out.append(state)
    return tuple(out)


@functools.lru_cache(maxsize=None)
def _word_table(length: int, first_byte: int, n_bytes: int, keep: int) -> bytes:
    """R(0, d) for the word of ``n_bytes`` (1 or 2, little-endian) at ``first_byte``,
    indexed by the word's value; bits outside ``keep`` count as zero."""
    low = _byte_table(length, first_byte)
    if n_bytes == 1:
        return bytes(low[v & keep] for v in range(256))
    high = _byte_table(length, first_byte + 1)
    return bytes(low[v & keep & 0xFF] ^ high[(v & keep) >> 8] for v in range(1 << _WORD))


def _compile_crc(length: int, seed: int, keep_mask: int) -> tuple[Callable[[bytes], int],
                                                                   Callable[[bytes, int, int, int], int]]:
    """``(compute_crc, check)`` for ``length``-byte payloads, generated once.

    ``compute_crc(data)``: the CRC of bus.md over the ID (already in ``seed``, the register
    after the ID bytes) and ``data`` with the bits outside ``keep_mask`` zeroed.
    ``check(data, counter, crc, last_counter)``: the receive rule (module doc) with that
    CRC inlined, one call per received frame (``Protection.check`` documents it).
    ``data`` must be ``length`` bytes (struct raises otherwise)."""
    words = [(i, min(2, length - i)) for i in range(0, length, 2)]
    namespace: dict[str, object] = {
        "unpack": struct.Struct("<" + "".join("H" if n == 2 else "B" for _, n in words)).unpack}
    for k, (first, n) in enumerate(words):
        namespace[f"t{k}"] = _word_table(length, first, n, (keep_mask >> (8 * first)) & ((1 << (8 * n)) - 1))
    # R(seed, d) ^ xorout = R(seed, 0...0) ^ xorout ^ R(0, d)
    constant = _crc8_update(seed, bytes(length)) ^ CRC8_J1850_XOROUT
    names = [f"w{k}" for k in range(len(words))]
    unpack = f"    {', '.join(names)}, = unpack(data)\n"
    crc = f"{' ^ '.join(f't{k}[{w}]' for k, w in enumerate(names))} ^ {constant}"
    source = (f"def compute_crc(data):\n{unpack}    return {crc}\n"
              f"def check(data, counter, crc, last_counter):\n{unpack}"
              f"    if {crc} != crc:\n"
              f"        return {E2E_CRC_ERROR}\n"
              f"    if counter == last_counter:\n"
              f"        return {E2E_COUNTER_REPEAT}\n"
              f"    if last_counter != {NO_COUNTER} and counter != (last_counter + 1) % {COUNTER_MODULO}:\n"
              f"        return {E2E_COUNTER_JUMP}\n"
              f"    return {E2E_OK}\n")
    exec(compile(source, "<Protection.compute_crc>", "exec"), namespace)
    return namespace["compute_crc"], namespace["check"]  # type: ignore[return-value]


def e2e_signal_names(frame: str, counter_signal: str = "", crc_signal: str = "") -> tuple[str, str]:
    """Counter and CRC signal names, defaulting to ``<FRAME>_Counter`` and ``<FRAME>_CRC``."""
    return counter_signal or f"{frame}_Counter", crc_signal or f"{frame}_CRC"


class Protection:
    """J1850 counter + CRC of one frame, compiled once (constant ID prefix folded in)."""

    __slots__ = ("frame_id", "length", "counter", "crc", "compute_crc", "check", "seed", "_keep_mask", "_clear_mask",
                 "_counter_bits", "_crc_bits")

    def __init__(self, frame_id: int, length: int, counter: BitField, crc: BitField) -> None:
        if counter.length != COUNTER_BITS or crc.length != CRC_BITS:
            raise ValueError(f"j1850 needs a {COUNTER_BITS}-bit counter and a {CRC_BITS}-bit CRC, "
                             f"got {counter.length} and {crc.length} bits")
        self.frame_id = frame_id
        self.length = length
        self.counter = counter
        self.crc = crc
        # The two ID bytes are the same for every frame: run the register over them once.
        seed = _crc8_update(CRC8_J1850_INIT, (frame_id & 0xFFFF).to_bytes(2, "little"))
        self.seed = seed
        all_bits = (1 << (8 * length)) - 1
        self._keep_mask = all_bits & ~crc.bits_le(crc.mask)
        # compute_crc(data): CRC of bus.md over the ID and ``data`` with the CRC bits zeroed;
        # check(data, counter, crc, last_counter): classify a received frame whose counter and
        # CRC fields hold ``counter``, ``crc`` (``last_counter``: the counter of the last
        # accepted frame, or NO_COUNTER) as E2E_OK, E2E_CRC_ERROR, E2E_COUNTER_REPEAT or
        # E2E_COUNTER_JUMP (the module doc's receive rule)
        self.compute_crc, self.check = _compile_crc(length, seed, self._keep_mask)
        # protect(): the payload without counter and CRC bits, then every counter and CRC
        # value already placed in the payload (tables: one lookup each per frame)
        self._clear_mask = self._keep_mask & ~counter.bits_le(counter.mask)
        self._counter_bits = tuple(counter.bits_le(v) for v in range(COUNTER_MODULO))
        self._crc_bits = tuple(crc.bits_le(v) for v in range(1 << CRC_BITS))

    @classmethod
    def from_message(cls, message: Message, counter_signal: str = "",
                     crc_signal: str = "") -> Protection:
        """Protection of a cantools message; signal names default to <FRAME>_Counter/_CRC."""
        by_name = {s.name: s for s in message.signals}
        counter_name, crc_name = e2e_signal_names(message.name, counter_signal, crc_signal)
        for name in (counter_name, crc_name):
            if name not in by_name:
                raise ValueError(f"{message.name} has no signal {name}")
        return cls(message.frame_id, message.length,
                   BitField(by_name[counter_name], message.length),
                   BitField(by_name[crc_name], message.length))

    @property
    def keep_mask(self) -> int:
        """The payload bits the CRC covers (all but the CRC field's), as a little-endian integer."""
        return self._keep_mask

    def protect(self, data: bytes, counter: int) -> bytes:
        """``data`` with ``counter`` and the matching CRC written into their fields."""
        x = (int.from_bytes(data, "little") & self._clear_mask) | self._counter_bits[counter % COUNTER_MODULO]
        x |= self._crc_bits[self.compute_crc(x.to_bytes(self.length, "little"))]
        return x.to_bytes(self.length, "little")
