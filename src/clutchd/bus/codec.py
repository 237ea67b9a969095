"""DBC loading and a per-message codec compiled once from cantools' signals.

cantools builds a bitstruct codec per message (``Message.refresh()``) and its
``decode`` returns a dict keyed by name; clutchd decodes every received frame
and only needs a few signals in a fixed order, so ``FrameCodec`` compiles the
chosen signals at start-up into one small Python function per message
(``_compile_decoder``): the signals on whole bytes come out of one
``struct.unpack``, the others out of the payload read as an integer (a shift, a
mask, the sign extension), each scaled with its constants written into the
function; no loop, no table of fields to interpret (3-5x faster than that;
``benchmarks/bench_replay.py`` decodes every frame of a one-hour log). The
result equals cantools' own ``decode(..., decode_choices=False)`` and ``encode(...)``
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
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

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


class _Field(NamedTuple):
    """One signal as ``_compile_decoder`` needs it."""

    bits: BitField
    half: int            # 2**(length-1) for a signed integer, else 0
    scale: Any           # cantools' conversion: int or float
    offset: Any
    float_bits: int      # 32 / 64 for an IEEE float signal, else 0


def _literal(value: Any, name: str, namespace: dict[str, Any]) -> str:
    """Source text of a constant: ints and finite floats as literals (``repr`` round-trips
    exactly), anything else through the function's namespace."""
    if type(value) is int or (type(value) is float and math.isfinite(value)):
        return repr(value)
    namespace[name] = value
    return name


_WHOLE_CODES = {8: "B", 16: "H", 32: "I", 64: "Q"}      # struct codes of byte-aligned Intel integers


def _struct_layout(fields: Sequence[_Field], nbytes: int) -> tuple[str, list[str], dict[int, str]]:
    """Which fields ``struct`` can extract: (format, its variables, field index -> expression).

    An Intel integer field on whole bytes of 1/2/4/8 bytes is one struct code of its
    own (signed codes sign-extend as ``(raw ^ half) - half`` does); one that lies in a
    single byte is cut out of that byte (``B``, shared by every such field). The
    other fields (Motorola, floats, fields across byte borders, overlaps) are
    left to the payload integer.
    """
    codes: dict[int, tuple[str, int]] = {}     # first byte -> (struct code, bytes)
    claimed: dict[int, str] = {}               # byte -> code covering it
    expressions: dict[int, str] = {}
    for i, f in enumerate(fields):
        bits = f.bits
        if bits.big_endian or f.float_bits:
            continue
        first, last = bits.shift // 8, (bits.shift + bits.length - 1) // 8
        if bits.shift % 8 == 0 and bits.length in _WHOLE_CODES:
            code = _WHOLE_CODES[bits.length].lower() if f.half else _WHOLE_CODES[bits.length]
            if any(b in claimed for b in range(first, last + 1)):
                continue
            codes[first] = (code, last - first + 1)
            claimed.update((b, code) for b in range(first, last + 1))
            expressions[i] = f"b{first}"
        elif first == last:
            if claimed.get(first, "B") != "B":
                continue
            if first not in codes:
                codes[first] = ("B", 1)
                claimed[first] = "B"
            within = bits.shift % 8
            raw = f"(b{first} >> {within})" if within else f"b{first}"
            if within + bits.length < 8:
                raw = f"({raw} & {bits.mask})"
            expressions[i] = f"(({raw} ^ {f.half}) - {f.half})" if f.half else raw
    fmt, variables, byte = "<", [], 0
    while byte < nbytes:
        if byte in codes:
            code, size = codes[byte]
            fmt += code
            variables.append(f"b{byte}")
            byte += size
        else:
            fmt += "x"
            byte += 1
    return fmt, variables, expressions


def _compile_decoder(message_name: str, fields: Sequence[_Field], nbytes: int) -> Callable[[bytes], list[float]]:
    """A function ``decode(data) -> [physical, ...]`` for ``fields``, generated once.

    Per signal it computes exactly what cantools' ``raw_to_scaled`` does,

        raw      = (x >> shift) & mask                  x: the payload as an integer
        signed   = (raw ^ half) - half                  (half = 0: unsigned, left out)
        physical = signed * scale + offset              (left out for scale 1, offset 0:
                                                         an int stays the same int)

    and for an IEEE float signal ``physical = float_of_bits(raw) * scale + offset``;
    fields on whole bytes come out of one ``struct.unpack`` instead (``_struct_layout``,
    the same integers). ``data`` must be ``nbytes`` long. The source contains only
    integers, float literals and generated names (no name from the DBC), so ``exec``
    compiles nothing but this arithmetic.
    """
    fmt, variables, by_struct = _struct_layout(fields, nbytes)
    namespace: dict[str, Any] = {"from_bytes": int.from_bytes, "unpack": struct.Struct(fmt).unpack}
    terms = []
    for i, f in enumerate(fields):
        x = "x_be" if f.bits.big_endian else "x"
        raw = f"(({x} >> {f.bits.shift}) & {f.bits.mask})" if f.bits.shift else f"({x} & {f.bits.mask})"
        if i in by_struct:
            value = by_struct[i]
        elif f.float_bits:
            float_fmt, int_fmt = _FLOAT_FORMATS[f.float_bits]
            namespace[f"float_of_{i}"] = struct.Struct(float_fmt).unpack
            namespace[f"bits_of_{i}"] = struct.Struct(int_fmt).pack
            value = f"float_of_{i}(bits_of_{i}({raw}))[0]"
        elif f.half:
            value = f"(({raw} ^ {f.half}) - {f.half})"
        else:
            value = raw
        if f.float_bits or not (type(f.scale) is int and f.scale == 1 and type(f.offset) is int and f.offset == 0):
            value = (f"{value} * {_literal(f.scale, f'scale_{i}', namespace)}"
                     f" + {_literal(f.offset, f'offset_{i}', namespace)}")
        terms.append(value)
    lines = ["def decode(data):"]
    if variables:
        lines.append(f"    {', '.join(variables)}, = unpack(data)")
    rest = [i for i in range(len(fields)) if i not in by_struct]
    if any(not fields[i].bits.big_endian for i in rest):
        lines.append("    x = from_bytes(data, 'little')")
    if any(fields[i].bits.big_endian for i in rest):
        lines.append("    x_be = from_bytes(data, 'big')")
    lines.append(f"    return [{', '.join(terms)}]")
    exec(compile("\n".join(lines) + "\n", f"<FrameCodec.decode of {message_name}>", "exec"), namespace)
    decode = namespace["decode"]
    decode.__qualname__ = f"FrameCodec.decode[{message_name}]"
    return decode


class _EncodeField(NamedTuple):
    """One signal as ``_compile_encoder`` needs it."""

    bits: BitField
    scale: Any
    offset: Any
    is_float: bool
    raw_lo: float
    raw_hi: float
    label: str           # MESSAGE.SIGNAL, for the error message


def _non_finite(label: str, value: float) -> None:
    raise ValueError(f"{label}: non-finite value {value!r}")


def _not_fitting(label: str, value: float, raw: int) -> None:
    raise ValueError(f"{label}: {value!r} does not fit the signal (raw {raw})")


def _compile_encoder(message_name: str, fields: Sequence[_EncodeField], nbytes: int) -> Callable[[Sequence[float]], bytes]:
    """A function ``encode(values) -> payload`` for ``fields`` (one value each), generated once.

    Per signal, as cantools' ``scaled_to_raw``: raw = round((value - offset) / scale), for
    an integer scale and offset exact where the division is (``divmod``, as cantools'
    LinearIntegerConversion: raws beyond 2**53), the IEEE bit pattern for a float signal;
    then placed, ``(raw & mask) << shift`` (``BitField.bits_le`` for Motorola order), and
    OR-ed into the payload. A non-finite value, or a raw value outside the field, raises
    ``ValueError`` naming the signal. As in ``_compile_decoder`` the source holds only
    numbers and generated names.
    """
    namespace: dict[str, Any] = {"isfinite": math.isfinite, "bits_of_float": bits_of_float,
                                 "non_finite": _non_finite, "not_fitting": _not_fitting}
    names = [f"v{i}" for i in range(len(fields))]
    lines = ["def encode(values):", f"    {', '.join(names)}, = values" if names else "    () = values"]
    placed = []
    for i, f in enumerate(fields):
        v, r = f"v{i}", f"r{i}"
        namespace[f"label_{i}"] = f.label
        scale = _literal(f.scale, f"scale_{i}", namespace)
        offset = _literal(f.offset, f"offset_{i}", namespace)
        lines.append(f"    if not isfinite({v}): non_finite(label_{i}, {v})")
        if f.is_float:
            lines.append(f"    {r} = bits_of_float({f.bits.length}, ({v} - {offset}) / {scale}, label_{i})")
        else:
            if type(f.scale) is int and type(f.offset) is int:
                lines.append(f"    q{i}, m{i} = divmod({v} - {offset}, {scale})")
                lines.append(f"    {r} = round(q{i} if m{i} == 0 else ({v} - {offset}) / {scale})")
            else:
                lines.append(f"    {r} = round(({v} - {offset}) / {scale})")
            lo = _literal(f.raw_lo, f"raw_lo_{i}", namespace)
            hi = _literal(f.raw_hi, f"raw_hi_{i}", namespace)
            lines.append(f"    if not {lo} <= {r} <= {hi}: not_fitting(label_{i}, {v}, {r})")
        if f.bits.big_endian:
            namespace[f"place_{i}"] = f.bits.bits_le
            placed.append(f"place_{i}({r})")
        else:
            placed.append(f"(({r} & {f.bits.mask}) << {f.bits.shift})")
    lines.append(f"    return ({' | '.join(placed) or '0'}).to_bytes({nbytes}, 'little')")
    exec(compile("\n".join(lines) + "\n", f"<FrameCodec.encode of {message_name}>", "exec"), namespace)
    encode = namespace["encode"]
    encode.__qualname__ = f"FrameCodec.encode[{message_name}]"
    return encode


class FrameCodec:
    """Decode/encode chosen signals of one message, compiled once.

    ``decode(data)``: the physical values in ``names`` order as a new list
    (``data`` must be ``length`` bytes); ``encode(values)``: the payload for one
    value per name. Both are generated functions, not methods.
    ``names`` fixes the order of ``decode``'s list and ``encode``'s argument
    (default: every signal of the message in DBC order). Choices (VAL_) are
    ignored: values are always numeric. Multiplexed signals are rejected.
    """

    __slots__ = ("name", "key", "length", "names", "ranges", "fields", "decode", "encode")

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
        encode_fields = []
        for signal in signals:
            bits = BitField(signal, message.length)
            scale, offset = signal.conversion.scale, signal.conversion.offset
            if signal.conversion.is_float:
                raw_lo, raw_hi = -math.inf, math.inf
            else:
                raw_lo, raw_hi = raw_range(signal, dbc_range=False)
            half = 0 if signal.conversion.is_float else -raw_lo
            fields.append(_Field(bits, half, scale, offset,
                                 signal.length if signal.conversion.is_float else 0))
            encode_fields.append(_EncodeField(bits, scale, offset, signal.conversion.is_float, raw_lo, raw_hi,
                                       f"{message.name}.{signal.name}"))
        # per name: where its bits sit and how they scale, the table ``decode`` is compiled from
        # (read by ``replay.batch``, which decodes whole arrays of payloads the same way)
        self.fields: tuple[_Field, ...] = tuple(fields)
        self.decode: Callable[[bytes], list[float]] = _compile_decoder(message.name, fields, message.length)
        # encode(values): the payload for one value per name, unused bits 0; a non-finite value
        # or one that does not fit raises ValueError (``OutputPacker`` clamps beforehand)
        self.encode: Callable[[Sequence[float]], bytes] = _compile_encoder(message.name, encode_fields, message.length)


def bits_of_float(length: int, value: float, label: str) -> int:
    """IEEE bit pattern of ``value`` as a float of ``length`` bits."""
    float_fmt, int_fmt = _FLOAT_FORMATS[length]
    try:
        return struct.unpack(int_fmt, struct.pack(float_fmt, value))[0]
    except OverflowError as exc:
        raise ValueError(f"{label}: {value!r} does not fit a float{length}") from exc

