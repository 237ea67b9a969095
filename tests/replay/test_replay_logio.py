"""Log readers: our candump parser equals python-can's reader; damage is reported, never raised."""

from __future__ import annotations

import gzip
import random

import pytest

from replay_helpers import RAV4_LOG, convert
from clutchd import logio
from clutchd.bus.codec import EXTENDED_FLAG
from clutchd.logio import MAX_LINE_BYTES, channel_matcher, iter_frames, sniff

CLUTCHD_KEYS = frozenset({0x100, 0x110, 0x120, 0x130, 0x140, 0x150, 0x200})


def both_engines(path, wanted=None, channel=None):
    fast, fast_report = iter_frames(path, wanted, channel, engine="fast")
    slow, slow_report = iter_frames(path, wanted, channel, engine="python-can")
    return fast, fast_report, slow, slow_report


@pytest.mark.parametrize("wanted, channel", [(None, None), (CLUTCHD_KEYS, "can0"), ({0x100}, "can1")])
def test_fast_candump_reader_equals_python_can(two_channel_log, wanted, channel):
    fast, fr, slow, sr = both_engines(two_channel_log, wanted, channel)
    assert fast == slow and len(fast) > 0
    for attr in ("records", "frames", "other_channel", "unknown_ids", "error_frames", "remote_frames",
                 "bad_records", "channels"):
        assert getattr(fr, attr) == getattr(sr, attr), attr


def test_fast_candump_reader_equals_python_can_on_the_real_log():
    if not RAV4_LOG.is_file():
        pytest.skip(f"the real log is not here: {RAV4_LOG}")
    fast, fr, slow, sr = both_engines(RAV4_LOG, {0x1C4, 0x2C1, 0xAA, 0x3BC}, "can0")
    assert fast == slow and len(fast) == 2547 + 1890 + 4974 + 66   # README counts per ID on can0
    assert fr.unknown_ids == sr.unknown_ids and fr.other_channel == sr.other_channel == 69234


ODD_RECORDS = b"""\
(100.000001) can0 100#0102030405060708 R
(100.000002) can0 110#1112 T
(100.000003) can0 12345678#AABBCCDD
(100.000004) can0 120#R
(100.000005) can0 130##1DEADBEEF
(100.000006) can0 20000080#0000000000000000
(100.000007) can0 140#
(100.000008) vcan1 150#FF
(100.000009) 0 100#00
"""


def test_odd_but_valid_records_read_as_python_can_reads_them(tmp_path):
    path = tmp_path / "odd.log"
    path.write_bytes(ODD_RECORDS)
    fast, fr, slow, sr = both_engines(path)
    assert fast == slow
    assert [key for _, key, _ in fast] == [0x100, 0x110, 0x12345678 | EXTENDED_FLAG, 0x130, 0x140, 0x150, 0x100]
    assert fast[3][2] == bytes.fromhex("DEADBEEF")        # CAN FD data after the flags digit
    assert fast[4][2] == b""
    assert (fr.remote_frames, fr.error_frames) == (sr.remote_frames, sr.error_frames) == (1, 1)
    assert fr.channels == sr.channels == ["0", "can0", "vcan1"]


def test_bad_lines_are_counted_and_reported_with_their_line(tmp_path, can0_log):
    lines = can0_log.read_bytes().splitlines(keepends=True)[:100]
    lines[9] = b"(1700000000.0x) can0 100#00\n"                # bad timestamp
    lines[19] = b"garbage \xff\xfe line\n"
    lines[29] = b"(1700000000.030300) can0 100#0G\n"           # bad hex
    lines[39] = b"(nan) can0 100#0011223344556677\n"           # not a time
    lines[49] = b"(1700000000.050300) can0 100#001\n"           # odd number of hex digits
    path = tmp_path / "bad.log"
    path.write_bytes(b"".join(lines))
    frames, report = iter_frames(path, CLUTCHD_KEYS)
    assert report.bad_records == 5 and len(frames) == 95
    assert [p.split(":")[1] for p in report.problems] == ["10", "20", "30", "40", "50"]
    assert all(p.startswith(f"{path}:") for p in report.problems)


def test_unknown_ids_are_counted_per_id_with_their_first_line(can0_log):
    frames, report = iter_frames(can0_log, {0x100})
    assert {k: n for k, n in report.unknown_ids.items()} == {k: 800 for k in CLUTCHD_KEYS - {0x100}}
    assert report.unknown_first[0x110] == f"{can0_log}:2"
    assert len(frames) == 800


def test_overlong_line_is_one_bad_record(tmp_path, can0_log):
    lines = can0_log.read_bytes().splitlines(keepends=True)[:20]
    path = tmp_path / "long.log"
    path.write_bytes(b"".join(lines[:10]) + b"x" * (3 * MAX_LINE_BYTES) + b"\n" + b"".join(lines[10:]))
    frames, report = iter_frames(path, CLUTCHD_KEYS)
    assert len(frames) == 20 and report.bad_records == 1 and ":11:" in report.problems[0]


def test_gzip_gives_the_same_frames(tmp_path, two_channel_log):
    plain, _ = iter_frames(two_channel_log, CLUTCHD_KEYS, "can0")
    path = tmp_path / "x.log.gz"
    path.write_bytes(gzip.compress(two_channel_log.read_bytes()))
    packed, report = iter_frames(path, CLUTCHD_KEYS, "can0")
    assert packed == plain and report.format == "candump+gzip" and not report.ended_early


def test_truncated_gzip_keeps_what_precedes_the_damage(tmp_path, two_channel_log):
    plain, _ = iter_frames(two_channel_log, CLUTCHD_KEYS, "can0")
    data = gzip.compress(two_channel_log.read_bytes())
    path = tmp_path / "cut.log.gz"
    path.write_bytes(data[: len(data) // 2])
    frames, report = iter_frames(path, CLUTCHD_KEYS, "can0")
    assert report.ended_early.startswith("offset ") and "truncated" in report.ended_early
    assert 0 < len(frames) < len(plain) and frames[:-1] == plain[: len(frames) - 1]


@pytest.mark.parametrize("content, reason", [
    (b"", "empty file"),
    (b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 50, "not a CAN log"),
    (b"timestamp,id,data\n1.0,0x100,00\n", "not a CAN log"),
])
def test_a_file_that_is_not_a_log_is_refused(tmp_path, content, reason):
    path = tmp_path / "x.log"
    path.write_bytes(content)
    frames, report = iter_frames(path)
    assert frames == [] and report.unreadable.startswith(reason)


def test_a_missing_file_is_reported(tmp_path):
    frames, report = iter_frames(tmp_path / "nope.log")
    assert frames == [] and report.unreadable.startswith("cannot open")


def test_the_format_is_recognised_by_content_not_suffix(tmp_path, can0_log):
    blf = convert(can0_log, tmp_path / "x.blf")
    renamed = tmp_path / "really-blf.log"
    renamed.write_bytes(blf.read_bytes())
    frames, report = iter_frames(renamed, CLUTCHD_KEYS)
    assert report.format == "blf" and len(frames) == 5600
    assert sniff(b"date Thu Aug 02 08:34:47.000 2018\nbase hex  timestamps absolute\n") == "asc"


def test_asc_and_blf_hold_the_same_frames_as_candump(tmp_path, two_channel_log):
    plain, _ = iter_frames(two_channel_log, CLUTCHD_KEYS, "can0")
    for suffix in ("asc", "blf"):
        frames, report = iter_frames(convert(two_channel_log, tmp_path / f"x.{suffix}"), CLUTCHD_KEYS, "can0")
        assert report.channels == ["0", "1"]          # python-can numbers channels from 0
        assert [(k, d) for _, k, d in frames] == [(k, d) for _, k, d in plain]
        t0, p0 = frames[0][0], plain[0][0]
        # same timeline to the microsecond (ASC stores relative times, BLF an offset to its start)
        assert [round((t - t0) * 1e6) for t, _, _ in frames] == [round((t - p0) * 1e6) for t, _, _ in plain]


def test_asc_reading_resumes_after_a_bad_record(tmp_path, can0_log):
    asc = convert(can0_log, tmp_path / "x.asc")
    lines = asc.read_text().splitlines(keepends=True)
    bad = next(i for i, line in enumerate(lines) if " Rx " in line) + 10
    lines[bad] = lines[bad].replace(" d 8 ", " d 8 ZZ ", 1)    # matches ASC's record pattern, bad hex
    damaged = tmp_path / "bad.asc"
    damaged.write_text("".join(lines))
    frames, report = iter_frames(damaged, CLUTCHD_KEYS)
    assert len(frames) == 5600 - 1 and report.bad_records == 1
    assert report.problems[0].startswith(f"{damaged}:{bad + 1}:")


def test_truncated_blf_is_reported_with_its_offset(tmp_path, can0_log):
    blf = convert(can0_log, tmp_path / "x.blf").read_bytes()
    path = tmp_path / "cut.blf"
    path.write_bytes(blf[: int(len(blf) * 0.6)])
    frames, report = iter_frames(path, CLUTCHD_KEYS)
    assert report.ended_early.startswith("offset ") and 0 < len(frames) < 5600


def test_channel_names_match_python_cans_numbering():
    can0 = channel_matcher("can0")
    assert can0("can0") and can0(0) and not can0("can1") and not can0(1) and not can0("vcan0")
    assert channel_matcher(None)("anything")


def _read_with(monkeypatch, path, wanted, channel, whole_chunks: bool):
    """iter_frames with small chunks, the whole-chunk path on or off; (frames, report, chunks it read)."""
    read = []
    original = logio._chunk_records

    def chunk_records(*args):
        result = original(*args) if whole_chunks else None
        read.append(result is not None)
        return result

    monkeypatch.setattr(logio, "CHUNK_BYTES", 2048)
    monkeypatch.setattr(logio, "_chunk_records", chunk_records)
    frames, report = iter_frames(path, wanted, channel)
    monkeypatch.undo()
    return frames, report, sum(read)


@pytest.mark.parametrize("seed", range(6))
def test_whole_chunk_reading_equals_line_by_line_reading(tmp_path, monkeypatch, two_channel_log, seed):
    """Clean chunks are split at once, the others line by line: the same frames, counts,
    problems (with their lines) and unknown IDs (with their first line) as line by line only,
    on a log with odd records, R/T suffixes, blank and bad lines, byte flips and no final newline."""
    rng = random.Random(seed)
    lines = two_channel_log.read_bytes().splitlines(keepends=True)[:1500]
    for i in range(0, len(lines), 97):        # runs of lines with a direction suffix
        for j in range(i, min(i + 30, len(lines))):
            lines[j] = lines[j][:-1] + rng.choice([b" R\n", b" T\n"])
    odd = ODD_RECORDS.splitlines(keepends=True) + [b"\n", b"garbage\n", b"(1.0) can0 100#0|1\n",
                                                   b"(1.0) can0 100#00 R R\n", b"   \n",
                                                   b"(1.0) can0 100#00 Z (2.0) can0 110#11\n"]   # glued
    for _ in range(25):
        lines.insert(rng.randrange(len(lines)), rng.choice(odd))
    data = bytearray(b"".join(lines))
    for _ in range(seed * 5):                  # byte flips
        data[rng.randrange(len(data))] = rng.randrange(256)
    path = tmp_path / "mixed.log"
    path.write_bytes(bytes(data).rstrip(b"\n"))
    wanted, channel = rng.choice([(None, None), (CLUTCHD_KEYS, "can0"), ({0x100, 0x150}, "can1")])
    fast, fast_report, whole = _read_with(monkeypatch, path, wanted, channel, whole_chunks=True)
    slow, slow_report, _ = _read_with(monkeypatch, path, wanted, channel, whole_chunks=False)
    assert whole > 0                            # some chunks were clean
    assert fast == slow and len(fast) > 100
    assert fast_report == slow_report
