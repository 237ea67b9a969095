"""Mapping config (logical inputs/outputs <-> DBC signals) compiled into a frozen Plan.

clutchd's logical inputs are the stems of ``TickInputs``' fields (``eng_speed``
for ``eng_speed_rad_s``), its outputs the stems of ``TickOutputs``' bus fields.
The mapping says where each one is on the bus ("MESSAGE.SIGNAL" of any loaded
DBC, or several combined by their mean), in which unit the bus carries it, and
how each frame is protected. ``compile_plan`` checks all of it against the DBC
at start-up and raises ``MappingError`` naming the config key (principle 3:
fail at start-up, loudly); the per-frame and per-tick code then only follows
indices in the Plan.

The defaults are ``dbc/clutchd.dbc`` (shared/notes/bus.md).

Units: the bus value x in ``unit`` becomes the internal value ``factor*x + offset``
in the unit of the TickInputs/TickOutputs field (rad/s, Nm, bar, mm, degC, mA or
dimensionless); a vehicle speed at the wheel (km/h, m/s, mph) becomes the wheel's
angular speed w_w = v / r_w with ``wheel_radius_m`` = r_w (only for ``wheel_speed``).

Continuous signals (``extrapolate``): every ECU samples on its own clock, so
the latest frames of two speeds can be up to one period apart at a tick;
method.md 5's shaft twist integral (N10) of ``w_t/(i_t i_f) - w_w`` turns that
skew into a torque error (with the wheel decelerating at a, a skew dt between
w_t and w_w integrates to k_o a dt over the period). The parser
(``InputParser.snapshot``) moves such a signal to the tick instant by linear
extrapolation from its two latest frames the ticks saw, over at most ``extrapolate_max_periods``
x GenMsgCycleTime (and never beyond the frame's timeout); a signal without a
slope (first frame, or the one before missing) is held, and NaN stays NaN. It
needs frames stamped with their reception time: the frame's own timestamp in a
replay, the bus's stamp on the loop's clock live (``Clock.frame_time``). On by
default for the four speeds: N10 needs the motor, transmission input and wheel
speeds at one instant, and N11's engine inertia term the engine speed with them
(on the drive scenario, c = 0.7: l 1.728 from 10 accepted periods without it, 1.447 from 22
with it, truth 1.429: ``benchmarks/drive_seeds.py --seeds 1 --first 3 --config ...``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Literal

from cantools.database.can import Database, Message, Signal

from clutchd.bus.codec import FrameCodec, frame_key, raw_range
from clutchd.bus.e2e import Protection, e2e_signal_names
from clutchd.params import param, require, table
from clutchd.core.types import INPUT_SIGNAL_NAMES, OUTPUT_SIGNAL_NAMES


class MappingError(ValueError):
    """The mapping does not fit the DBC; the message starts with the config key."""


# ---------------------------------------------------------------- units

# Unit of a TickInputs/TickOutputs field, from its name's suffix.
_SUFFIX_QUANTITY = {"_rad_s": "angular_speed", "_nm": "torque", "_bar": "pressure",
                    "_mm": "length", "_degc": "temperature", "_ma": "current"}
INTERNAL_UNIT = {"angular_speed": "rad/s", "torque": "Nm", "pressure": "bar", "length": "mm",
                 "temperature": "degC", "current": "mA", "dimensionless": ""}

RPM_TO_RAD_S = 2.0 * math.pi / 60.0
KMH_TO_M_S = 1.0 / 3.6
MPH_TO_M_S = 0.44704
PSI_TO_BAR = 0.0689475729
KELVIN_OFFSET_DEGC = -273.15

# bus unit -> (quantity, factor, offset): internal = factor * bus + offset
BUS_UNITS: dict[str, tuple[str, float, float]] = {
    "rpm": ("angular_speed", RPM_TO_RAD_S, 0.0),
    "rad/s": ("angular_speed", 1.0, 0.0),
    "deg/s": ("angular_speed", math.pi / 180.0, 0.0),
    "km/h": ("wheel_linear_speed", KMH_TO_M_S, 0.0),
    "m/s": ("wheel_linear_speed", 1.0, 0.0),
    "mph": ("wheel_linear_speed", MPH_TO_M_S, 0.0),
    "Nm": ("torque", 1.0, 0.0),
    "kNm": ("torque", 1000.0, 0.0),
    "bar": ("pressure", 1.0, 0.0),
    "mbar": ("pressure", 1e-3, 0.0),
    "kPa": ("pressure", 1e-2, 0.0),
    "MPa": ("pressure", 10.0, 0.0),
    "Pa": ("pressure", 1e-5, 0.0),
    "psi": ("pressure", PSI_TO_BAR, 0.0),
    "mm": ("length", 1.0, 0.0),
    "um": ("length", 1e-3, 0.0),
    "cm": ("length", 10.0, 0.0),
    "m": ("length", 1000.0, 0.0),
    "degC": ("temperature", 1.0, 0.0),
    "K": ("temperature", 1.0, KELVIN_OFFSET_DEGC),
    "degF": ("temperature", 5.0 / 9.0, -32.0 * 5.0 / 9.0),
    "mA": ("current", 1.0, 0.0),
    "A": ("current", 1000.0, 0.0),
    "": ("dimensionless", 1.0, 0.0),
}
UNIT_ALIASES = {"RPM": "rpm", "1/min": "rpm", "U/min": "rpm", "rev/min": "rpm",
                "N.m": "Nm", "N*m": "Nm", "N m": "Nm", "°C": "degC", "deg C": "degC",
                "kph": "km/h", "kmh": "km/h", "µm": "um", "-": "", "1": ""}


def _canonical_unit(unit: str | None) -> str | None:
    """The BUS_UNITS key for a unit string, or None if unknown."""
    text = (unit or "").strip()
    text = UNIT_ALIASES.get(text, text)
    return text if text in BUS_UNITS else None


def _stem(attr: str) -> tuple[str, str]:
    """``eng_speed_rad_s`` -> ("eng_speed", "angular_speed")."""
    for suffix, quantity in _SUFFIX_QUANTITY.items():
        if attr.endswith(suffix):
            return attr[: -len(suffix)], quantity
    return attr, "dimensionless"


# logical input -> (TickInputs attribute, internal quantity)
INPUTS: dict[str, tuple[str, str]] = {_stem(a)[0]: (a, _stem(a)[1]) for a in INPUT_SIGNAL_NAMES}
# logical output -> (TickOutputs attribute, internal quantity); OutputsMapping picks the bus ones
OUTPUTS: dict[str, tuple[str, str]] = {_stem(a)[0]: (a, _stem(a)[1]) for a in OUTPUT_SIGNAL_NAMES}
# The hybrid controller's request: request_valid, not measurements_valid, depends on these.
REQUEST_INPUTS = ("clutch_torque_req", "clutch_mode_req")
WHEEL_INPUT = "wheel_speed"
# Outputs sent once per slow period (CCU_3); the rest every tick (CCU_1, CCU_2).
SLOW_OUTPUTS = ("slope_gain", "parallel_shift", "torque_constant")

# ---------------------------------------------------------------- config dataclasses


@dataclass(frozen=True)
class InputMap:
    """Where one logical input is: ``signal`` or several ``signals`` (combined), unit, flag."""

    signal: str = param("", doc='"MESSAGE.SIGNAL"; "" = not mapped')
    signals: tuple[str, ...] = table((), doc='several "MESSAGE.SIGNAL" combined by `combine`')
    combine: Literal["mean"] = param("mean", doc="how `signals` combine (NaN if any is missing)")
    unit: str = param("", doc='unit on the bus; "" = the DBC signal\'s unit')
    required: bool = param(False, doc="needed for measurements_valid / request_valid")
    extrapolate: bool = param(False, doc="continuous signal: sampled at the tick by linear "
                                         "extrapolation from its two latest frames the ticks saw")

    def __post_init__(self) -> None:
        require(not (self.signal and self.signals), "give either signal or signals, not both")


@dataclass(frozen=True)
class InputsMapping:
    """One InputMap per TickInputs signal (field names = the stems of TickInputs' fields)."""

    eng_speed: InputMap = InputMap("EMS_1.EngSpeed", unit="rpm", required=True, extrapolate=True)
    eng_torque_nom: InputMap = InputMap("EMS_1.EngTorqueNom", unit="Nm", required=True)
    mot_speed: InputMap = InputMap("MCU_1.MotSpeed", unit="rpm", required=True, extrapolate=True)
    mot_torque: InputMap = InputMap("MCU_1.MotTorque", unit="Nm")
    trans_in_speed: InputMap = InputMap("TCU_1.TransInSpeed", unit="rpm", extrapolate=True)
    gear: InputMap = InputMap("TCU_1.GearActual")
    shift_active: InputMap = InputMap("TCU_1.ShiftActive")
    wheel_speed: InputMap = InputMap("ESC_1.WheelSpeed", unit="rpm", extrapolate=True)
    piston_pos: InputMap = InputMap("ECA_1.PistonPos", unit="mm")
    piston_press: InputMap = InputMap("ECA_1.PistonPress", unit="bar")
    oil_temp: InputMap = InputMap("ECA_1.OilTemp", unit="degC")
    clutch_torque_req: InputMap = InputMap("HCU_1.ClutchTorqueReq", unit="Nm", required=True)
    clutch_mode_req: InputMap = InputMap("HCU_1.ClutchModeReq", required=True)


@dataclass(frozen=True)
class OutputMap:
    """Where one logical output goes: ``signal``, unit on the bus, overflow rule."""

    signal: str = param("", doc='"MESSAGE.SIGNAL"; "" = not sent')
    unit: str = param("", doc='unit on the bus; "" = the DBC signal\'s unit')
    overflow: Literal["clamp", "wrap"] = param(
        "clamp", doc="outside the DBC range: clamp to it, or wrap around (counters)")


@dataclass(frozen=True)
class OutputsMapping:
    """One OutputMap per bus output of TickOutputs (field names = stems of its fields)."""

    target_pressure: OutputMap = OutputMap("CCU_1.TargetPistonPress", unit="bar")
    target_current: OutputMap = OutputMap("CCU_1.TargetSolCurrent", unit="mA")
    ctrl_mode: OutputMap = OutputMap("CCU_1.CtrlMode")
    est_clutch_torque: OutputMap = OutputMap("CCU_2.EstClutchTorque", unit="Nm")
    est_eng_torque: OutputMap = OutputMap("CCU_2.EstEngTorque", unit="Nm")
    slip_engaged: OutputMap = OutputMap("CCU_2.SlipEngaged")
    adapt_active: OutputMap = OutputMap("CCU_2.AdaptActive")
    engagement_count: OutputMap = OutputMap("CCU_2.EngagementCount", overflow="wrap")
    fault_flags: OutputMap = OutputMap("CCU_2.FaultFlags")
    slope_gain: OutputMap = OutputMap("CCU_3.SlopeGain")
    parallel_shift: OutputMap = OutputMap("CCU_3.ParallelShift", unit="bar")
    torque_constant: OutputMap = OutputMap("CCU_3.TorqueConstant")


@dataclass(frozen=True)
class FrameConfig:
    """Per-frame settings: E2E profile, its signal names, receive timeout."""

    e2e: Literal["none", "j1850"] = param("none", doc="none | j1850 (bus.md)")
    counter_signal: str = param("", doc='"" = <FRAME>_Counter')
    crc_signal: str = param("", doc='"" = <FRAME>_CRC')
    timeout_s: float = param(0.0, 0.0, 60.0, "s",
                             doc="stale after this; 0 = validity.timeout_periods x GenMsgCycleTime")


CLUTCHD_FRAMES = ("EMS_1", "MCU_1", "TCU_1", "ESC_1", "ECA_1", "HCU_1", "CCU_1", "CCU_2", "CCU_3")


def _clutchd_frames() -> dict[str, FrameConfig]:
    return {name: FrameConfig(e2e="j1850") for name in CLUTCHD_FRAMES}


@dataclass(frozen=True)
class MappingConfig:
    """The ``mapping`` section: inputs, outputs, frames (absent frame = no E2E) and vehicle data."""

    inputs: InputsMapping = InputsMapping()
    outputs: OutputsMapping = OutputsMapping()
    frames: dict[str, FrameConfig] = field(default_factory=_clutchd_frames)
    wheel_radius_m: float = param(0.317, 0.05, 5.0, "m", doc="r_w, for vehicle speeds at the wheel")
    allow_unmapped: bool = param(False, doc="accept unmapped required inputs (replay of partial logs)")
    extrapolate_max_periods: float = param(
        2.0, 0.0, 100.0, "periods",
        doc="an `extrapolate` input is moved at most this many GenMsgCycleTime past its frame "
            "(never beyond the frame's timeout); 0 = never")


# ---------------------------------------------------------------- the compiled plan


@dataclass(frozen=True)
class RxFrame:
    """A received frame: codec over its mapped signals (then counter, CRC if protected)."""

    name: str
    key: int                          # frame ID (| EXTENDED_FLAG for 29-bit)
    codec: FrameCodec
    protection: Protection | None
    counter_index: int                # index in codec.names, -1 without protection
    crc_index: int
    checked: tuple[tuple[int, float, float], ...]  # (index, lo, hi): DBC range narrower than the field, or float
    timeout_s: float                  # configured, 0 = from the cycle time
    cycle_time_s: float               # GenMsgCycleTime, 0 if none
    extrapolated: tuple[int, ...] = ()  # codec indices of `extrapolate` inputs
    extrapolate_max_s: float = 0.0    # horizon of the extrapolation (the timeout bounds it too)


@dataclass(frozen=True)
class InputRoute:
    """One logical input: the (frame index, value index) it is read from, and its unit conversion."""

    name: str
    attr: str                         # TickInputs attribute
    sources: tuple[tuple[int, int], ...]
    factor: float                     # internal = factor * bus + offset
    offset: float
    required: bool
    request: bool


@dataclass(frozen=True)
class OutputRoute:
    """One logical output: where in its TX frame's codec, conversion and range guard."""

    name: str
    attr: str                         # TickOutputs attribute
    index: int                        # index in the TX frame's codec.names
    factor: float                     # bus = (internal - offset) / factor
    offset: float
    lo: float                         # DBC range, bus unit
    hi: float
    wrap_steps: int                   # > 0: wrap modulo this many resolution steps above lo
    resolution: float


@dataclass(frozen=True)
class TxFrame:
    """A sent frame: codec over its data signals, their values when unmapped, its outputs."""

    name: str
    key: int
    codec: FrameCodec
    protection: Protection | None
    defaults: tuple[float, ...]       # per codec signal: DBC initial value or 0, inside the range
    outputs: tuple[OutputRoute, ...]
    slow: bool                        # carries SLOW_OUTPUTS (sent by pack_slow)


@dataclass(frozen=True)
class Plan:
    """Everything the parser and packer need, checked against the DBC."""

    rx_frames: tuple[RxFrame, ...]
    inputs: tuple[InputRoute, ...]
    unmapped_inputs: tuple[str, ...]      # logical names (NaN every tick)
    unmapped_required: tuple[str, ...]    # only with allow_unmapped; the validity stays False
    tx_frames: tuple[TxFrame, ...]

    @property
    def tx_keys(self) -> frozenset[int]:
        """Frame keys clutchd may send."""
        return frozenset(f.key for f in self.tx_frames)


def _resolve(db: Database, ref: str, key: str) -> tuple[Message, Signal]:
    message_name, dot, signal_name = ref.partition(".")
    if not dot or not message_name or not signal_name:
        raise MappingError(f"{key}: {ref!r} is not MESSAGE.SIGNAL")
    try:
        message = db.get_message_by_name(message_name)
    except KeyError:
        raise MappingError(f"{key}: {ref} is not in the DBC (no message {message_name})") from None
    for signal in message.signals:
        if signal.name == signal_name:
            if signal.is_multiplexer or signal.multiplexer_ids:
                raise MappingError(f"{key}: {ref} is multiplexed, which clutchd does not support")
            return message, signal
    names = ", ".join(s.name for s in message.signals)
    raise MappingError(f"{key}: {ref} is not in the DBC ({message_name} has {names})")


def _conversion(unit: str, signals: list[tuple[str, Signal]], quantity: str, logical: str,
                wheel_radius_m: float, key: str) -> tuple[float, float]:
    """(factor, offset) from the bus unit to the internal unit; checks the DBC's units.

    ``unit`` "" takes the DBC signal's unit; a given unit must not contradict a
    unit the DBC states (a DBC without, or with an unknown, unit is trusted to the config).
    """
    canonical = None
    if unit:
        canonical = _canonical_unit(unit)
        if canonical is None:
            raise MappingError(f"{key}: unknown unit {unit!r} "
                               f"(known: {', '.join(k for k in BUS_UNITS if k)})")
    for ref, signal in signals:
        dbc_text = (signal.unit or "").strip()
        dbc_unit = _canonical_unit(dbc_text)
        if canonical is None:
            if dbc_unit is None:
                raise MappingError(f"{key}: the DBC unit {dbc_text!r} of {ref} is unknown; set it here")
            if not dbc_text and quantity != "dimensionless":
                raise MappingError(f"{key}: {ref} has no unit in the DBC; set it here")
            unit, canonical = dbc_text, dbc_unit
        elif dbc_text and dbc_unit is not None and BUS_UNITS[dbc_unit] != BUS_UNITS[canonical]:
            raise MappingError(f"{key}: {unit!r} contradicts the DBC unit {dbc_text!r} of {ref}")
    bus_quantity, factor, offset = BUS_UNITS[canonical]
    if bus_quantity == "wheel_linear_speed" and logical == WHEEL_INPUT:
        # w_w = v / r_w: the vehicle speed at the wheel becomes the wheel's angular speed
        return factor / wheel_radius_m, offset / wheel_radius_m
    if bus_quantity != quantity:
        raise MappingError(f"{key}: {unit!r} ({bus_quantity}) cannot be converted to "
                           f"{INTERNAL_UNIT[quantity]!r} ({quantity})")
    return factor, offset


def _e2e(message: Message, cfg: FrameConfig | None) -> tuple[Protection | None, tuple[str, ...]]:
    """The frame's protection and its counter and CRC signal names (none without E2E)."""
    if cfg is None or cfg.e2e == "none":
        return None, ()
    key = f"mapping.frames.{message.name}"
    names = e2e_signal_names(message.name, cfg.counter_signal, cfg.crc_signal)
    signals = {s.name: s for s in message.signals}
    for attr, name in zip(("counter_signal", "crc_signal"), names):
        signal = signals.get(name)
        if signal is None:
            raise MappingError(f"{key}.{attr}: {message.name} has no signal {name}")
        conv = signal.conversion
        if signal.is_signed or conv.is_float or conv.scale != 1 or conv.offset != 0:
            raise MappingError(f"{key}.{attr}: {message.name}.{name} must be an unsigned raw "
                               f"field (scale 1, offset 0)")
    try:
        return Protection.from_message(message, *names), names
    except ValueError as exc:
        raise MappingError(f"{key}.e2e: {exc}") from None


def _codec(message: Message, names: list[str], key: str) -> FrameCodec:
    try:
        return FrameCodec(message, names)
    except ValueError as exc:
        raise MappingError(f"{key}: {exc}") from None


def compile_plan(db: Database, mapping: MappingConfig) -> Plan:
    """Check ``mapping`` against ``db`` and compile it; raise MappingError naming the key."""
    names = {m.name for m in db.messages}
    for name in mapping.frames:
        if name not in names:
            raise MappingError(f"mapping.frames.{name}: no message {name} in the DBC")
    rx_frames, routes, unmapped, unmapped_required = _compile_inputs(db, mapping)
    return Plan(rx_frames=rx_frames, inputs=routes, unmapped_inputs=unmapped,
                unmapped_required=unmapped_required, tx_frames=_compile_outputs(db, mapping))


def _compile_inputs(db: Database, mapping: MappingConfig) -> tuple[
        tuple[RxFrame, ...], tuple[InputRoute, ...], tuple[str, ...], tuple[str, ...]]:
    # pass 1: resolve every input, collect the signals each frame must decode
    rx_signals: dict[str, list[str]] = {}
    rx_messages: dict[str, Message] = {}
    continuous: dict[tuple[str, str], tuple[bool, str]] = {}  # (frame, signal) -> (extrapolate, input)
    resolved_inputs = []
    unmapped: list[str] = []
    unmapped_required: list[str] = []
    for f in fields(InputsMapping):
        name = f.name
        m: InputMap = getattr(mapping.inputs, name)
        base = f"mapping.inputs.{name}"
        refs = [(f"{base}.signal", m.signal)] if m.signal else [
            (f"{base}.signals[{i}]", s) for i, s in enumerate(m.signals)]
        if not refs:
            if m.required and not mapping.allow_unmapped:
                raise MappingError(f"{base}.signal: required input is not mapped "
                                   f"(mapping.allow_unmapped accepts that for partial logs)")
            unmapped.append(name)
            if m.required:
                unmapped_required.append(name)
            continue
        resolved = [(ref, *_resolve(db, ref, key)) for key, ref in refs]
        factor, offset = _conversion(m.unit, [(ref, s) for ref, _, s in resolved], INPUTS[name][1],
                                     name, mapping.wheel_radius_m, f"{base}.unit")
        sources = []
        for _, message, signal in resolved:
            rx_messages[message.name] = message
            frame_signals = rx_signals.setdefault(message.name, [])
            if signal.name not in frame_signals:
                frame_signals.append(signal.name)
            sources.append((message.name, signal.name))
            flag, other = continuous.setdefault((message.name, signal.name), (m.extrapolate, name))
            if flag != m.extrapolate:
                raise MappingError(f"{base}.extrapolate: {message.name}.{signal.name} is also "
                                   f"mapping.inputs.{other}, whose extrapolate is {flag}")
        resolved_inputs.append((name, m, sources, factor, offset))

    # pass 2: one RxFrame per frame (its mapped signals, then counter and CRC)
    rx_frames: list[RxFrame] = []
    frame_index: dict[str, int] = {}
    for message_name, frame_signals in rx_signals.items():
        frame_index[message_name] = len(rx_frames)
        extrapolated = tuple(i for i, sig in enumerate(frame_signals)
                             if continuous[(message_name, sig)][0])
        rx_frames.append(_rx_frame(rx_messages[message_name], frame_signals,
                                   mapping.frames.get(message_name), extrapolated,
                                   mapping.extrapolate_max_periods))

    routes = tuple(
        InputRoute(name=name, attr=INPUTS[name][0],
                   sources=tuple((frame_index[msg], rx_signals[msg].index(sig)) for msg, sig in sources),
                   factor=factor, offset=offset, required=m.required, request=name in REQUEST_INPUTS)
        for name, m, sources, factor, offset in resolved_inputs)
    return tuple(rx_frames), routes, tuple(unmapped), tuple(unmapped_required)


def _rx_frame(message: Message, names: list[str], cfg: FrameConfig | None,
              extrapolated: tuple[int, ...], extrapolate_max_periods: float) -> RxFrame:
    key = f"mapping.frames.{message.name}"
    protection, e2e_names = _e2e(message, cfg)
    codec = _codec(message, names + list(e2e_names), key)
    timeout_s = cfg.timeout_s if cfg is not None else 0.0
    cycle_time_s = (message.cycle_time or 0) / 1000.0
    if timeout_s == 0.0 and cycle_time_s == 0.0:
        raise MappingError(f"{key}.timeout_s: {message.name} has no GenMsgCycleTime in the DBC; "
                           f"set a timeout")
    signals = {s.name: s for s in message.signals}
    checked = []
    for i, name in enumerate(names):
        signal = signals[name]
        if signal.conversion.is_float or raw_range(signal) != raw_range(signal, dbc_range=False):
            checked.append((i, *codec.ranges[i]))
    return RxFrame(name=message.name, key=frame_key(message), codec=codec, protection=protection,
                   counter_index=len(names) if protection else -1,
                   crc_index=len(names) + 1 if protection else -1,
                   checked=tuple(checked), timeout_s=timeout_s, cycle_time_s=cycle_time_s,
                   extrapolated=extrapolated,
                   # without a GenMsgCycleTime only the (configured) timeout bounds the horizon
                   extrapolate_max_s=(extrapolate_max_periods * cycle_time_s if cycle_time_s
                                      else math.inf if extrapolate_max_periods else 0.0))


def _compile_outputs(db: Database, mapping: MappingConfig) -> tuple[TxFrame, ...]:
    by_frame: dict[str, list[tuple[str, OutputMap, Signal]]] = {}
    messages: dict[str, Message] = {}
    for f in fields(OutputsMapping):
        name = f.name
        m: OutputMap = getattr(mapping.outputs, name)
        if not m.signal:
            continue
        key = f"mapping.outputs.{name}"
        message, signal = _resolve(db, m.signal, f"{key}.signal")
        messages[message.name] = message
        by_frame.setdefault(message.name, []).append((name, m, signal))

    tx_frames = []
    for message_name, entries in by_frame.items():
        message = messages[message_name]
        slow = {name in SLOW_OUTPUTS for name, _, _ in entries}
        if len(slow) > 1:
            raise MappingError(f"mapping.outputs: {message_name} mixes per-tick outputs and slow "
                               f"outputs ({', '.join(SLOW_OUTPUTS)})")
        cfg = mapping.frames.get(message_name)
        protection, e2e_names = _e2e(message, cfg)
        data_signals = [s for s in message.signals if s.name not in e2e_names]
        codec = _codec(message, [s.name for s in data_signals],
                       f"mapping.outputs.{entries[0][0]}.signal")
        defaults = []
        for signal, (lo, hi) in zip(data_signals, codec.ranges):
            initial = (0.0 if signal.raw_initial is None
                       else signal.conversion.raw_to_scaled(signal.raw_initial, False))
            defaults.append(min(max(float(initial), lo), hi))
        outputs = []
        for name, m, signal in entries:
            key = f"mapping.outputs.{name}"
            if signal.name in e2e_names:
                raise MappingError(f"{key}.signal: {m.signal} is the frame's E2E counter or CRC")
            index = codec.names.index(signal.name)
            if any(o.index == index for o in outputs):
                raise MappingError(f"{key}.signal: {m.signal} is already mapped to another output")
            attr, quantity = OUTPUTS[name]
            factor, offset = _conversion(m.unit, [(m.signal, signal)], quantity, name,
                                         mapping.wheel_radius_m, f"{key}.unit")
            lo, hi = codec.ranges[index]
            resolution = abs(signal.conversion.scale)
            wrap_steps = round((hi - lo) / resolution) + 1 if m.overflow == "wrap" else 0
            outputs.append(OutputRoute(name=name, attr=attr, index=index, factor=factor,
                                       offset=offset, lo=lo, hi=hi, wrap_steps=wrap_steps,
                                       resolution=resolution))
        tx_frames.append(TxFrame(name=message_name, key=frame_key(message), codec=codec,
                                 protection=protection, defaults=tuple(defaults),
                                 outputs=tuple(outputs), slow=slow.pop()))
    return tuple(tx_frames)
