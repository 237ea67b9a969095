"""CAN log files -> batches of ``(timestamp_s, frame_key, data)`` for replay.

Formats, recognised by content (not by suffix), each also gzip-compressed:

  candump  can-utils ``candump -l``: ``(1533198887.000013) can0 2C1#0014DF14BBCA3A91``,
           optionally followed by `` R`` / `` T`` (received / transmitted)
  asc      Vector ASCII, through python-can's ``ASCReader``
  blf      Vector binary, through python-can's ``BLFReader``

candump is read by a parser of our own because python-can's
``CanutilsLogReader`` costs about 4 us per line, which alone is most of the
replay budget of a long log (``benchmarks/bench_replay.py`` measures both): a
chunk of plain records is split into fields with one ``bytes.split`` (IDs and
channels looked up once, ``binascii.unhexlify``, ``float``), about 0.6 us per
line; a chunk with anything else is read line by line, each problem with its
line. On well-formed lines it yields exactly what python-can's reader yields
(``tests/replay/test_replay_logio.py``).
``engine="python-can"`` uses python-can's reader instead.

A reader only passes on what replay can use: frames of the selected channel
whose key (``arbitration_id | EXTENDED_FLAG`` for 29-bit IDs, as in
``bus.codec``) is one of ``wanted``. Everything else is counted in the
``ReadReport``: other channels, unknown IDs (per ID, with the first place it
occurs), error and remote frames, and bad records, each problem with its file
and line (text) or byte offset (binary). Nothing in a file stops the reading
with an exception:

  a bad line                 counted, the first ``MAX_PROBLEMS`` listed, skipped
  a timestamp not finite or  a bad line (python-can would pass it on)
  beyond MAX_TIMESTAMP_S
  truncated / corrupt gzip   the data up to the damage is used, ``ended_early`` says where
  a corrupt BLF object       the frames before it are used, ``ended_early`` says where
  not a log at all           ``unreadable`` says why, no frame

Frames of unknown IDs are only counted: their timestamps and data are not
checked. The python-can readers stop on the first malformed record; the text
ones are restarted after it (the bad line counted), BLF cannot be resynchronised.
"""

from __future__ import annotations

import binascii
import io
import re
import zlib
from collections.abc import Callable, Container, Iterator
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, BinaryIO, Literal

import can
from can.util import channel2int

from clutchd.bus.codec import EXTENDED_FLAG

Frame = tuple[float, int, bytes]
Batch = list[Frame]
Engine = Literal["auto", "fast", "python-can"]

CHUNK_BYTES = 1 << 20          # read size; one batch per chunk of a candump file
BATCH_FRAMES = 8192            # batch size of the python-can readers
SNIFF_BYTES = 1 << 16          # how much of a file is looked at to recognise its format
SNIFF_LINES = 50
MAX_LINE_BYTES = 4096          # a longer candump "line" is a bad record (binary junk)
MAX_PROBLEMS = 20              # problems listed per file (all are counted)
MAX_TIMESTAMP_S = 1e11         # |t| beyond this (year 5138) cannot be a log's time: a bad record

# candump's CAN ID flags (linux/can.h), as python-can's CanutilsLogReader reads them
CAN_ERR_FLAG = 0x20000000
CAN_ERR_BUSERROR = 0x00000080
CAN_EFF_MASK = 0x1FFFFFFF
STANDARD_ID_DIGITS = 3         # candump writes 3 hex digits for 11-bit IDs, 8 for 29-bit

_DIRECTIONS = (b"R", b"T", b"r", b"t")
_REMOTE = (b"R", b"r")          # candump writes ID#R for a remote frame
_GZIP_MAGIC = b"\x1f\x8b"
_BLF_MAGIC = b"LOGG"
_CANDUMP_RE = re.compile(rb"^\(\s*[-+]?\d+(\.\d*)?\)\s+\S+\s+[0-9A-Fa-f]+#")
_ASC_RE = re.compile(rb"^(date\s|base\s|//|begin\s+triggerblock|no internal events|internal events"
                     rb"|\d+\.\d+\s+(\d+|canfd)\s)", re.IGNORECASE)


@dataclass
class ReadReport:
    """What one log file held and what was made of it."""

    path: str
    format: str = ""               # candump | asc | blf, "+gzip" when compressed
    records: int = 0               # frames (lines, objects) read, all channels and IDs
    frames: int = 0                # passed on to replay
    other_channel: int = 0
    error_frames: int = 0
    remote_frames: int = 0
    bad_records: int = 0
    unknown_ids: dict[int, int] = field(default_factory=dict)     # key -> frames
    unknown_first: dict[int, str] = field(default_factory=dict)   # key -> first place
    channels: list[str] = field(default_factory=list)             # channels seen
    problems: list[str] = field(default_factory=list)             # the first MAX_PROBLEMS
    ended_early: str = ""          # truncated / corrupt: where and why the reading stopped
    unreadable: str = ""           # not a log, cannot be opened: why (no frame was read)
    bytes_total: int = 0
    bytes_read: int = 0            # of the file on disk (compressed bytes for gzip)

    def problem(self, where: str, message: str) -> None:
        """Count a bad record; keep its description if it is among the first few."""
        self.bad_records += 1
        if len(self.problems) < MAX_PROBLEMS:
            self.problems.append(f"{self.path}:{where}: {message}")

    def copy_from(self, other: ReadReport) -> None:
        """Take every field of ``other`` (the report of a reading process, sent over)."""
        for f in fields(ReadReport):
            setattr(self, f.name, getattr(other, f.name))

    def to_dict(self) -> dict[str, Any]:
        top = sorted(self.unknown_ids.items(), key=lambda kv: (-kv[1], kv[0]))
        return {
            "path": self.path, "format": self.format, "records": self.records, "frames": self.frames,
            "other_channel": self.other_channel, "error_frames": self.error_frames,
            "remote_frames": self.remote_frames, "bad_records": self.bad_records,
            "unknown_id_frames": sum(self.unknown_ids.values()),
            "unknown_ids": {f"0x{k & CAN_EFF_MASK:X}" + ("x" if k & EXTENDED_FLAG else ""):
                            {"frames": n, "first": self.unknown_first.get(k, "")} for k, n in top},
            "channels": self.channels, "problems": self.problems, "ended_early": self.ended_early,
            "unreadable": self.unreadable,
        }


# ------------------------------------------------------------------ opening


class _GunzipRaw(io.RawIOBase):
    """gzip decompression that ends the stream at damage instead of raising.

    ``gzip.GzipFile`` raises ``EOFError`` on a truncated file, losing the block
    being decompressed; this keeps every byte decompressed before the damage
    and records where it is (compressed offset) in ``report.ended_early``.
    Multi-member files (``cat a.gz b.gz``) are read through.
    """

    def __init__(self, raw: BinaryIO, report: ReadReport) -> None:
        super().__init__()
        self._raw = raw
        self._report = report
        self._z = zlib.decompressobj(zlib.MAX_WBITS | 16)
        self._out = b""
        self._done = False

    def readable(self) -> bool:
        return True

    def close(self) -> None:
        if not self.closed:
            self._raw.close()
        super().close()

    def readinto(self, buffer: Any) -> int:
        while not self._out and not self._done:
            self._fill()
        n = min(len(buffer), len(self._out))
        buffer[:n] = self._out[:n]
        self._out = self._out[n:]
        return n

    def _fill(self) -> None:
        offset = self._raw.tell()
        compressed = self._z.unused_data or self._raw.read(CHUNK_BYTES)
        if self._z.eof:
            if not compressed:
                self._done = True
                return
            self._z = zlib.decompressobj(zlib.MAX_WBITS | 16)   # next gzip member
        elif not compressed:
            self._report.ended_early = f"offset {offset}: compressed data ends early (truncated file)"
            self._done = True
            return
        try:
            self._out = self._z.decompress(compressed)
        except zlib.error as exc:
            self._report.ended_early = f"offset {offset}: corrupt compressed data ({exc})"
            self._done = True


def _open(path: Path, report: ReadReport) -> tuple[BinaryIO, BinaryIO]:
    """(stream of the log's bytes, the file on disk); gzip is decompressed transparently."""
    raw = open(path, "rb")  # noqa: SIM115 - closed by the caller
    if raw.read(2) == _GZIP_MAGIC:
        raw.seek(0)
        return io.BufferedReader(_GunzipRaw(raw, report), CHUNK_BYTES), raw
    raw.seek(0)
    return raw, raw


def sniff(head: bytes) -> str | None:
    """The format of a log from its first bytes: "candump", "asc", "blf" or None."""
    if head.startswith(_BLF_MAGIC):
        return "blf"
    for line in head.split(b"\n")[:SNIFF_LINES]:
        line = line.strip()
        if not line:
            continue
        if _CANDUMP_RE.match(line):
            return "candump"
        if _ASC_RE.match(line):
            return "asc"
    return None


# ------------------------------------------------------------------ channel selection


def channel_matcher(channel: str | None) -> Callable[[Any], bool]:
    """``matches(value)`` for a frame's channel as python-can gives it (str, int or None).

    ``channel`` is an interface name as candump writes it (``can0``); in ASC and
    BLF files channels are numbers, and python-can's convention maps ``can0`` to
    0, ``can1`` to 1 (``can.util.channel2int``; python-can's writers store that
    number + 1 and its readers subtract 1 again).
    """
    if channel is None:
        return lambda value: True
    number = channel2int(channel)

    def matches(value: Any) -> bool:
        if isinstance(value, int):
            return value == number
        return value == channel

    return matches


def _candump_channel(raw: bytes) -> str | int:
    """A candump channel field as python-can's reader turns it into a value."""
    text = raw.decode("utf-8", "replace")
    return int(text) if text.isdigit() else text


# ------------------------------------------------------------------ readers


def read_log(path: str | Path, wanted: Container[int] | None, channel: str | None,
             report: ReadReport, engine: Engine = "auto") -> Iterator[Batch]:
    """Batches of ``(timestamp_s, key, data)`` of ``path``, in file order; never raises on content.

    ``wanted``: the frame keys to pass on (None: all). ``channel``: only frames
    of this channel (None: all). Counts and problems go to ``report``, which is
    complete once the iterator is exhausted; ``report.bytes_read`` follows the
    reading (for a progress bar).
    """
    path = Path(path)
    try:
        report.bytes_total = path.stat().st_size
        stream, raw = _open(path, report)
    except OSError as exc:
        report.unreadable = f"cannot open: {exc.strerror or exc}"
        return
    try:
        try:
            head = stream.read(SNIFF_BYTES)
        except OSError as exc:
            report.unreadable = f"cannot read: {exc}"
            return
        fmt = sniff(head)
        compressed = stream is not raw
        if fmt is None:
            report.unreadable = (report.ended_early or "empty file" if not head else
                                 "not a CAN log (no candump -l, ASC or BLF record in its first lines)")
            return
        report.format = fmt + ("+gzip" if compressed else "")
        stream.close()
        raw.close()
        try:
            stream, raw = _open(path, report)
        except OSError as exc:
            report.unreadable = f"cannot open: {exc.strerror or exc}"
            return
        matches = channel_matcher(channel)
        if fmt == "candump" and engine != "python-can":
            yield from _candump_fast(stream, raw, report, wanted, matches)
        else:
            yield from _python_can(fmt, stream, raw, report, wanted, matches)
    finally:
        stream.close()
        raw.close()


def file_size(path: str | Path) -> int:
    """Size of ``path`` in bytes, 0 if it cannot be read (the reader then reports why)."""
    try:
        return Path(path).stat().st_size
    except OSError:
        return 0


def iter_frames(path: str | Path, wanted: Container[int] | None = None, channel: str | None = None,
                engine: Engine = "auto") -> tuple[list[Frame], ReadReport]:
    """All frames of a (small) log as one list, and the report."""
    report = ReadReport(str(path))
    frames = [f for batch in read_log(path, wanted, channel, report, engine) for f in batch]
    return frames, report


def _candump_fast(stream: BinaryIO, raw: BinaryIO, report: ReadReport, wanted: Container[int] | None,
                  matches: Callable[[Any], bool]) -> Iterator[Batch]:
    """candump -l lines, parsed like python-can's CanutilsLogReader, one batch per chunk.

    Each chunk of complete lines goes through ``_chunk_records`` (the whole chunk
    split at once) and, if that finds anything but plain records, through
    ``_line_records`` (line by line, every problem with its line number); both
    give the same frames and counts (``tests/replay/test_replay_logio.py``).
    """
    ids: dict[bytes, int] = {}
    channel_ok: dict[bytes, bool] = {}
    rest = b""
    skipping_long_line = False
    line_no = 0
    while True:
        try:
            chunk = stream.read(CHUNK_BYTES)
        except OSError as exc:   # a read error of the device
            report.ended_early = f"offset {raw.tell()}: read error ({exc})"
            chunk = b""
        if not chunk:
            body = rest if rest and not skipping_long_line else b""
            rest = b""
        else:
            data = rest + chunk
            if skipping_long_line:
                end = chunk.find(b"\n")
                if end < 0:                  # still inside the over-long line
                    report.bytes_read = raw.tell()
                    continue
                line_no += 1                 # its end; it was reported when it began
                data = chunk[end + 1:]
                skipping_long_line = False
            cut = data.rfind(b"\n") + 1
            body, rest = data[:cut], data[cut:]
            if len(rest) > MAX_LINE_BYTES:
                report.records += 1
                report.problem(str(line_no + body.count(b"\n") + 1), f"line longer than {MAX_LINE_BYTES} bytes")
                rest = b""
                skipping_long_line = True
        if body:
            n_lines = body.count(b"\n") + (not body.endswith(b"\n"))
            done = _chunk_records(body, n_lines, line_no, ids, channel_ok, wanted, matches, report)
            if done is None:
                lines = body.split(b"\n")
                if body.endswith(b"\n"):
                    lines.pop()              # after the last newline: no line
                done = _line_records(lines, line_no, ids, channel_ok, wanted, matches, report)
            batch, records, other, errors, remote = done
            line_no += n_lines
            report.records += records
            report.other_channel += other
            report.error_frames += errors
            report.remote_frames += remote
            report.frames += len(batch)
            report.bytes_read = raw.tell()
            if batch:
                yield batch
        else:
            report.bytes_read = raw.tell()
        if not chunk:
            break
    report.channels = sorted(str(_candump_channel(c)) for c in channel_ok)


_ERROR_FRAME = -1               # ``ids`` value of an error frame's ID field
_LINE_END = b"|"                # marks the line ends in ``_chunk_records``' token list
_DIRECTION_ENDS = (b" R\n", b" T\n")


def _frame_key(id_hex: bytes) -> int:
    """The frame key of a candump ID field, or _ERROR_FRAME (ValueError if not hex)."""
    can_id = int(id_hex, 16)
    if len(id_hex) > STANDARD_ID_DIGITS:
        if can_id & CAN_ERR_FLAG and can_id & CAN_ERR_BUSERROR:
            return _ERROR_FRAME      # python-can's reader gives error frames no channel
        return (can_id & CAN_EFF_MASK) | EXTENDED_FLAG
    return can_id


def _count_unknown(report: ReadReport, key: int, line: int) -> None:
    count = report.unknown_ids.get(key)
    if count is None:
        report.unknown_ids[key] = 1
        report.unknown_first[key] = f"{report.path}:{line}"
    else:
        report.unknown_ids[key] = count + 1


_Records = tuple[Batch, int, int, int, int]     # frames, records, other channel, error, remote


def _chunk_records(body: bytes, n_lines: int, line_no: int, ids: dict[bytes, int],
                   channel_ok: dict[bytes, bool], wanted: Container[int] | None,
                   matches: Callable[[Any], bool], report: ReadReport) -> _Records | None:
    """The records of ``body`` (``n_lines`` lines after line ``line_no``) if every line is a
    plain data frame ``(TIME) CHANNEL ID#HEX`` (a trailing `` R``/`` T`` allowed); else None
    and nothing counted: ``_line_records`` then reads it line by line.

    One ``split`` of the whole chunk, line ends turned into ``_LINE_END`` tokens:
    every record must be exactly (time, channel, frame, _LINE_END), so each line has
    exactly the three fields ``_line_records`` would split it into.
    """
    if _LINE_END in body:
        return None
    if not body.endswith(b"\n"):
        body += b"\n"                       # the file's last line
    if body[:body.find(b"\n") + 1].endswith(_DIRECTION_ENDS):
        # "... R" / "... T" at a line's end is ignored by _line_records; the lines that
        # are then not three fields are still found below
        body = body.replace(b" R\n", b"\n").replace(b" T\n", b"\n")
    tokens = body.replace(b"\n", b" " + _LINE_END + b" ").split()
    if len(tokens) != 4 * n_lines:
        return None
    batch: Batch = []
    append = batch.append
    unhexlify = binascii.unhexlify
    known_id, known_channel, line_end = ids.get, channel_ok.get, _LINE_END
    other = errors = 0
    unknown: list[tuple[int, int]] = []     # (key, line): counted only if the whole chunk is read
    fields = iter(tokens)
    try:
        for time_field, channel, frame, end in zip(fields, fields, fields, fields):
            if end != line_end:
                return None
            id_hex, sep, data_hex = frame.partition(b"#")
            key = known_id(id_hex)
            if key is None:
                key = ids[id_hex] = _frame_key(id_hex)
            if key == _ERROR_FRAME:
                errors += 1
                continue
            ok = known_channel(channel)
            if ok is None:
                ok = channel_ok[channel] = matches(_candump_channel(channel))
            if not ok:
                other += 1
                continue
            if not sep:
                return None
            if wanted is not None and key not in wanted:
                # this line's number: one per record read before it
                unknown.append((key, line_no + len(batch) + other + errors + len(unknown) + 1))
                continue
            # remote (ID#R) and CAN FD (ID##<flags>...) frames are no hex: ValueError
            data = unhexlify(data_hex)
            t_s = float(time_field[1:-1])
            if not -MAX_TIMESTAMP_S <= t_s <= MAX_TIMESTAMP_S:   # also NaN
                return None
            append((t_s, key, data))
    except ValueError:
        return None
    for key, line in unknown:
        _count_unknown(report, key, line)
    return batch, n_lines, other, errors, 0


def _line_records(lines: list[bytes], line_no: int, ids: dict[bytes, int], channel_ok: dict[bytes, bool],
                  wanted: Container[int] | None, matches: Callable[[Any], bool],
                  report: ReadReport) -> _Records:
    """The records of ``lines`` (after line ``line_no``), one by one; problems are reported."""
    batch: Batch = []
    append = batch.append
    unhexlify = binascii.unhexlify
    records = other = errors = remote = 0
    for i, line in enumerate(lines, line_no + 1):
        parts = line.split()
        n = len(parts)
        if n != 3:
            if not n:
                continue
            if n != 4 or parts[3] not in _DIRECTIONS:
                records += 1
                report.problem(str(i), "not a candump -l record: (TIME) CHANNEL ID#DATA [R|T]")
                continue
        records += 1
        id_hex, sep, data_hex = parts[2].partition(b"#")
        try:
            key = ids.get(id_hex)
            if key is None:
                key = ids[id_hex] = _frame_key(id_hex)
            if key == _ERROR_FRAME:
                errors += 1
                continue
            ok = channel_ok.get(parts[1])
            if ok is None:
                ok = channel_ok[parts[1]] = matches(_candump_channel(parts[1]))
            if not ok:
                other += 1
                continue
            if not sep:
                raise ValueError("no '#' between ID and data")
            if wanted is not None and key not in wanted:
                _count_unknown(report, key, i)
                continue
            first = data_hex[:1]
            if first == b"#":                 # CAN FD: ##<flags><data>
                data_hex = data_hex[2:]
                first = data_hex[:1]
            if first in _REMOTE:
                remote += 1
                continue
            data = unhexlify(data_hex)
            t_s = float(parts[0][1:-1])
            if not -MAX_TIMESTAMP_S <= t_s <= MAX_TIMESTAMP_S:   # also NaN
                raise ValueError(f"timestamp {t_s} out of range")
        except ValueError as exc:
            report.problem(str(i), f"bad record ({exc})")
            continue
        append((t_s, key, data))
    return batch, records, other, errors, remote


class _LineCounter:
    """A text stream's lines, counted (for "file:line" problems); lines can be pushed back."""

    def __init__(self, text: io.TextIOBase) -> None:
        self._text = text
        self.line_no = 0
        self.pushed: list[str] = []

    def __iter__(self) -> _LineCounter:
        return self

    def __next__(self) -> str:
        if self.pushed:
            return self.pushed.pop()
        line = next(self._text)
        self.line_no += 1
        return line

    def close(self) -> None:
        """python-can readers close their file when done; the caller closes the real one."""


class _Unclosed:
    """A binary stream python-can's reader may "close" when done; the caller closes the real one."""

    def __init__(self, stream: BinaryIO) -> None:
        self._stream = stream

    def read(self, size: int = -1) -> bytes:
        return self._stream.read(size)

    def close(self) -> None:
        pass


def _python_can(fmt: str, stream: BinaryIO, raw: BinaryIO, report: ReadReport,
                wanted: Container[int] | None, matches: Callable[[Any], bool]) -> Iterator[Batch]:
    """A python-can reader, restarted after a bad record where the format allows it."""
    if fmt == "blf":
        yield from _python_can_frames(fmt, stream, None, raw, report, wanted, matches)
        return
    text = io.TextIOWrapper(stream, encoding="utf-8", errors="replace")
    try:
        yield from _python_can_frames(fmt, stream, _LineCounter(text), raw, report, wanted, matches)
    finally:
        text.close()     # closes ``stream`` too; the caller's close of it is then a no-op


def _python_can_frames(fmt: str, stream: BinaryIO, lines: _LineCounter | None, raw: BinaryIO,
                       report: ReadReport, wanted: Container[int] | None,
                       matches: Callable[[Any], bool]) -> Iterator[Batch]:

    def where() -> str:
        return str(lines.line_no) if lines is not None else f"offset {raw.tell()}"

    channel_ok: dict[Any, bool] = {}
    unknown = report.unknown_ids
    asc_base = "hex"
    reader: can.io.generic.MessageReader | None = None
    batch: Batch = []
    while True:
        try:
            if fmt == "blf":
                reader = can.BLFReader(_Unclosed(stream))
            elif fmt == "asc":
                reader = can.ASCReader(lines, base=asc_base)
            else:
                reader = can.CanutilsLogReader(lines)
            for msg in reader:
                report.records += 1
                if msg.is_error_frame:     # counted whatever the channel (candump's have none)
                    report.error_frames += 1
                    continue
                ok = channel_ok.get(msg.channel)
                if ok is None:
                    ok = channel_ok[msg.channel] = matches(msg.channel)
                if not ok:
                    report.other_channel += 1
                    continue
                key = msg.arbitration_id | (EXTENDED_FLAG if msg.is_extended_id else 0)
                if wanted is not None and key not in wanted:
                    count = unknown.get(key)
                    if count is None:
                        unknown[key] = 1
                        report.unknown_first[key] = f"{report.path}:{where()}"
                    else:
                        unknown[key] = count + 1
                    continue
                if msg.is_remote_frame:
                    report.remote_frames += 1
                    continue
                t_s = float(msg.timestamp)
                if not -MAX_TIMESTAMP_S <= t_s <= MAX_TIMESTAMP_S:   # also NaN
                    report.problem(where(), f"timestamp {t_s} out of range")
                    continue
                batch.append((t_s, key, bytes(msg.data)))
                if len(batch) >= BATCH_FRAMES:
                    report.frames += len(batch)
                    report.bytes_read = raw.tell()
                    yield batch
                    batch = []
            break
        except Exception as exc:  # noqa: BLE001 - python-can raises many types on malformed data
            message = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            if lines is None:
                report.ended_early = f"offset {raw.tell()}: unreadable BLF data ({message}); rest skipped"
                break
            report.records += 1
            report.problem(where(), f"bad record ({message})")
            if isinstance(reader, can.ASCReader):
                # a new ASCReader first skims the header: give it one header line to stop at
                asc_base = reader.base
                lines.pushed.append("internal events logged\n")
    if fmt == "blf" and isinstance(reader, can.BLFReader) and not report.ended_early:
        _check_blf_size(reader, raw, report)
    report.frames += len(batch)
    report.bytes_read = report.bytes_total if not report.ended_early else raw.tell()
    report.channels = sorted(str(c) for c in channel_ok if c is not None)
    if batch:
        yield batch


def _check_blf_size(reader: can.BLFReader, raw: BinaryIO, report: ReadReport) -> None:
    """A BLF file shorter than its header says was truncated (python-can reads it silently)."""
    if report.format == "blf" and reader.file_size and report.bytes_total < reader.file_size:
        report.ended_early = (f"offset {report.bytes_total}: file ends early (truncated; its header "
                              f"says {reader.file_size} bytes)")


def default_out_name(path: str | Path) -> str:
    """``drive.log.gz`` -> ``drive``: the name of a log without its format suffixes."""
    name = Path(path).name
    if name.lower().endswith(".gz"):
        name = name[: -len(".gz")]
    stem, dot, ext = name.rpartition(".")
    return stem if dot and ext.lower() in ("log", "asc", "blf") and stem else name

