"""DBC loading and a per-message codec compiled once from cantools' signals.

cantools builds a bitstruct codec per message (``Message.refresh()``) and its
``decode`` returns a dict keyed by name; clutchd decodes every received frame
and only needs a few signals in a fixed order, so ``FrameCodec`` compiles the
chosen signals into plain tuples (byte order, shift, mask, sign bit, scale, offset) at start-up
and the per-frame path is ``int.from_bytes`` plus shifts and masks. The result
equals cantools' own ``decode(..., decode_choices=False)`` and ``encode(...)``
(``tests/bus/test_bus_codec.py`` checks it with random payloads on clutchd's DBC
and on the field DBCs).

Bit numbering (cantools, DBC):
  Intel (little_endian)  ``start`` is the LSB's bit number in the payload read
                         as a little-endian integer, so value = (x_le >> start) & mask.
  Motorola (big_endian)  ``start`` is the MSB in the DBC "sawtooth" numbering;
                         its position counted from the payload's first bit
                         (byte 0 bit 7) is ``8*(start//8) + 7 - start%8``, so in
                         the payload read as a big-endian integer of n bytes the
                         LSB sits at ``8*n - msb_position - length``.
Signed signals are two's complement; ``(raw ^ half) - half`` with
``half = 2**(length-1)`` sign-extends (``half = 0`` for unsigned). IEEE float
signals (``SIG_VALTYPE_``) carry the float's bit pattern in the field.
"""

from __future__ import annotations

import math
import struct
import sys
from collections.abc import Sequence

import cantools
from cantools.database.can import Database, Message, Signal

_FLOAT_FORMATS = {32: ("<f", "<I"), 64: ("<d", "<Q")}  # IEEE float signal: (float, bit pattern)

EXTENDED_FLAG = 0x80000000
"""Bit set in a frame key for 29-bit IDs (cantools' own convention), so that a
standard and an extended frame with the same number never collide."""


def frame_key(message: Message) -> int:
    """The key clutchd files a message under: its ID, plus EXTENDED_FLAG if 29-bit."""
    return message.frame_id | (EXTENDED_FLAG if message.is_extended_frame else 0)


def load_database(files: Sequence[str], strict: bool = True) -> tuple[Database, list[str]]:
    """Load and merge several DBC files; return ``(database, problems)``.

    Each file is loaded with cantools' checks when ``strict`` (overlapping
    signals, signals outside the frame); a file that fails them is loaded again
    leniently and the failure is listed once in ``problems`` instead of raised,
    because field DBCs often fail them harmlessly (e.g. opendbc's Toyota
    PCS_HUD). A message whose name or frame ID repeats one of an earlier file
    replaces it, also listed. A file that cannot be read or parsed at all raises.
    """
    problems: list[str] = []
    messages: list[Message] = []
    nodes = []
    all_strict = strict
    for path in files:
        try:
            db = cantools.database.load_file(path, database_format="dbc", strict=strict)
        except cantools.database.UnsupportedDatabaseFormatError as exc:
            if not strict:
                raise
            problems.append(f"{path}: fails cantools' strict checks, loaded leniently: {exc}")
            db = cantools.database.load_file(path, database_format="dbc", strict=False)
            all_strict = False
        nodes.extend(db.nodes)
        for message in db.messages:
            key_id = frame_key(message)
            for old in [m for m in messages if m.name == message.name or frame_key(m) == key_id]:
                problems.append(f"{path}: message {message.name} (0x{message.frame_id:x}) replaces "
                                f"{old.name} (0x{old.frame_id:x}) of an earlier file")
                messages.remove(old)
            messages.append(message)
    return Database(messages=messages, nodes=nodes, strict=all_strict), problems


RANGE_TOLERANCE_STEPS = 1e-6
"""A DBC range is printed in decimals (-3276.8 for raw -32768 at 0.1, which is
-3276.8000000000002 in binary): a bound within this fraction of a resolution
step of a raw value includes that raw value."""


def raw_range(signal: Signal, dbc_range: bool = True) -> tuple[int, int]:
    """Raw values of an integer signal that the field holds and (if ``dbc_range``)
    the DBC's ``[minimum, maximum]`` allows; a DBC range that allows none is ignored."""
    half = 1 << (signal.length - 1) if signal.is_signed else 0
    field_lo, field_hi = -half, (1 << signal.length) - 1 - half
    if not dbc_range:
        return field_lo, field_hi
    scale, offset = signal.conversion.scale, signal.conversion.offset
    lo, hi = field_lo, field_hi
    for bound, is_min in ((signal.minimum, True), (signal.maximum, False)):
        if bound is None:
            continue
        raw = (bound - offset) / scale
        if is_min == (scale > 0):
            lo = max(lo, math.ceil(raw - RANGE_TOLERANCE_STEPS))
        else:
            hi = min(hi, math.floor(raw + RANGE_TOLERANCE_STEPS))
    return (lo, hi) if lo <= hi else (field_lo, field_hi)


def physical_range(signal: Signal) -> tuple[float, float]:
    """The allowed ``(lo, hi)`` in physical units, as decode computes the extreme raw values.

    For a float signal: the DBC's range, else the largest finite floats (so that
    a non-finite value is outside).
    """
    if signal.conversion.is_float:
        lo = signal.minimum if signal.minimum is not None else -sys.float_info.max
        hi = signal.maximum if signal.maximum is not None else sys.float_info.max
        return lo, hi
    raw_lo, raw_hi = raw_range(signal)
    scale, offset = signal.conversion.scale, signal.conversion.offset
    ends = (raw_lo * scale + offset, raw_hi * scale + offset)
    return min(ends), max(ends)


class BitField:
    """Where one signal's raw bits sit in a payload of ``nbytes`` bytes."""

    __slots__ = ("big_endian", "shift", "mask", "length", "nbytes")

    def __init__(self, signal: Signal, nbytes: int) -> None:
        self.big_endian = signal.byte_order == "big_endian"
        self.length = signal.length
        self.nbytes = nbytes
        self.mask = (1 << signal.length) - 1
        if self.big_endian:
            msb_position = 8 * (signal.start // 8) + 7 - signal.start % 8
            self.shift = 8 * nbytes - msb_position - signal.length
        else:
            self.shift = signal.start
        if self.shift < 0 or self.shift + signal.length > 8 * nbytes:
            raise ValueError(f"signal {signal.name} does not fit in {nbytes} bytes")

    def bits_le(self, raw: int) -> int:
        """``raw`` placed in the payload, as a little-endian integer of the payload."""
        placed = (raw & self.mask) << self.shift
        if self.big_endian:
            return int.from_bytes(placed.to_bytes(self.nbytes, "big"), "little")
        return placed


class FrameCodec:
    """Decode/encode chosen signals of one message, compiled once.

    ``names`` fixes the order of ``decode``'s list and ``encode``'s argument
    (default: every signal of the message in DBC order). Choices (VAL_) are
    ignored: values are always numeric. Multiplexed signals are rejected.
    """

    __slots__ = ("name", "key", "length", "names", "ranges", "_fields", "_floats", "_encode")

    def __init__(self, message: Message, names: Sequence[str] | None = None) -> None:
        if names is None:
            names = [s.name for s in message.signals]
        by_name = {s.name: s for s in message.signals}
        signals = []
        for name in names:
            if name not in by_name:
                raise ValueError(f"{message.name} has no signal {name}")
            signal = by_name[name]
            if signal.is_multiplexer or signal.multiplexer_ids:
                raise ValueError(f"{message.name}.{name}: multiplexed signals are not supported")
            if signal.conversion.is_float and signal.length not in _FLOAT_FORMATS:
                raise ValueError(f"{message.name}.{name}: float signal of {signal.length} bits")
            signals.append(signal)
        self.name: str = message.name
        self.key: int = frame_key(message)
        self.length: int = message.length
        self.names: tuple[str, ...] = tuple(names)
        self.ranges: tuple[tuple[float, float], ...] = tuple(physical_range(s) for s in signals)
        fields = []
        floats = []
        encode = []
        for i, signal in enumerate(signals):
            bits = BitField(signal, message.length)
            scale, offset = signal.conversion.scale, signal.conversion.offset
            if signal.conversion.is_float:
                float_fmt, int_fmt = _FLOAT_FORMATS[signal.length]
                # the float's bit pattern is the field; reinterpret it after extraction
                fields.append((bits.big_endian, bits.shift, bits.mask, 0, 1, 0))
                floats.append((i, struct.Struct(float_fmt), struct.Struct(int_fmt), scale, offset))
                raw_lo, raw_hi = -math.inf, math.inf
            else:
                raw_lo, raw_hi = raw_range(signal, dbc_range=False)
                fields.append((bits.big_endian, bits.shift, bits.mask, -raw_lo, scale, offset))
            encode.append((bits, scale, offset, signal.conversion.is_float, raw_lo, raw_hi,
                           f"{message.name}.{signal.name}"))
        self._fields = tuple(fields)
        self._floats = tuple(floats)
        self._encode = tuple(encode)

    def decode(self, data: bytes) -> list[float]:
        """Physical values in ``names`` order (``data`` must be ``length`` bytes)."""
        x_le = int.from_bytes(data, "little")
        x_be = int.from_bytes(data, "big")
        # physical = (sign-extended raw) * scale + offset, as cantools' raw_to_scaled
        values = [(((((x_be if big else x_le) >> shift) & mask) ^ half) - half) * scale + offset
                  for big, shift, mask, half, scale, offset in self._fields]
        for i, float_struct, int_struct, scale, offset in self._floats:
            raw = float_struct.unpack(int_struct.pack(values[i]))[0]
            values[i] = raw * scale + offset
        return values

    def encode(self, values: Sequence[float]) -> bytes:
        """Payload for ``values`` in ``names`` order; unused bits are 0.

        Raw = round((value - offset) / scale) as cantools does. A non-finite value
        or one whose raw value does not fit the field raises ``ValueError``: the
        caller (``OutputPacker``) clamps into the DBC range beforehand.
        """
        x = 0
        for (bits, scale, offset, is_float, raw_lo, raw_hi, label), value in zip(self._encode, values):
            if not math.isfinite(value):
                raise ValueError(f"{label}: non-finite value {value!r}")
            if is_float:
                raw = bits_of_float(bits.length, (value - offset) / scale, label)
            else:
                raw = round((value - offset) / scale)
                if not raw_lo <= raw <= raw_hi:
                    raise ValueError(f"{label}: {value!r} does not fit the signal (raw {raw})")
            x |= bits.bits_le(raw)
        return x.to_bytes(self.length, "little")


def bits_of_float(length: int, value: float, label: str) -> int:
    """IEEE bit pattern of ``value`` as a float of ``length`` bits."""
    float_fmt, int_fmt = _FLOAT_FORMATS[length]
    try:
        return struct.unpack(int_fmt, struct.pack(float_fmt, value))[0]
    except OverflowError as exc:
        raise ValueError(f"{label}: {value!r} does not fit a float{length}") from exc

