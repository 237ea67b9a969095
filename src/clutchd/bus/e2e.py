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


def _crc8_update(state: int, data: bytes) -> int:
    """Run the J1850 register over ``data`` from ``state`` (no final XOR)."""
    table = _J1850_TABLE
    for byte in data:
        state = table[state ^ byte]
    return state


def crc8_j1850(data: bytes | bytearray) -> int:
    """CRC-8/SAE-J1850 of ``data``; ``crc8_j1850(b"123456789") == 0x4B``."""
    return _crc8_update(CRC8_J1850_INIT, data) ^ CRC8_J1850_XOROUT


def e2e_signal_names(frame: str, counter_signal: str = "", crc_signal: str = "") -> tuple[str, str]:
    """Counter and CRC signal names, defaulting to ``<FRAME>_Counter`` and ``<FRAME>_CRC``."""
    return counter_signal or f"{frame}_Counter", crc_signal or f"{frame}_CRC"


class Protection:
    """J1850 counter + CRC of one frame, compiled once (constant ID prefix folded in)."""

    __slots__ = ("frame_id", "length", "counter", "crc", "_seed", "_keep_mask")

    def __init__(self, frame_id: int, length: int, counter: BitField, crc: BitField) -> None:
        if counter.length != COUNTER_BITS or crc.length != CRC_BITS:
            raise ValueError(f"j1850 needs a {COUNTER_BITS}-bit counter and a {CRC_BITS}-bit CRC, "
                             f"got {counter.length} and {crc.length} bits")
        self.frame_id = frame_id
        self.length = length
        self.counter = counter
        self.crc = crc
        # The two ID bytes are the same for every frame: run the register over them once.
        self._seed = _crc8_update(CRC8_J1850_INIT, (frame_id & 0xFFFF).to_bytes(2, "little"))
        all_bits = (1 << (8 * length)) - 1
        self._keep_mask = all_bits & ~crc.bits_le(crc.mask)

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

    def compute_crc(self, data: bytes) -> int:
        """CRC of bus.md over the ID and ``data`` with the CRC bits zeroed."""
        zeroed = (int.from_bytes(data, "little") & self._keep_mask).to_bytes(self.length, "little")
        return _crc8_update(self._seed, zeroed) ^ CRC8_J1850_XOROUT

    def check(self, data: bytes, counter: int, crc: int, last_counter: int) -> int:
        """Classify a received frame whose counter and CRC fields hold ``counter``, ``crc``.

        ``last_counter`` is the counter of the last accepted frame, or NO_COUNTER.
        """
        if self.compute_crc(data) != crc:
            return E2E_CRC_ERROR
        if counter == last_counter:
            return E2E_COUNTER_REPEAT
        if last_counter != NO_COUNTER and counter != (last_counter + 1) % COUNTER_MODULO:
            return E2E_COUNTER_JUMP
        return E2E_OK

    def protect(self, data: bytes, counter: int) -> bytes:
        """``data`` with ``counter`` and the matching CRC written into their fields."""
        x = int.from_bytes(data, "little") & self._keep_mask & ~self.counter.bits_le(self.counter.mask)
        x |= self.counter.bits_le(counter % COUNTER_MODULO)
        x |= self.crc.bits_le(self.compute_crc(x.to_bytes(self.length, "little")))
        return x.to_bytes(self.length, "little")
