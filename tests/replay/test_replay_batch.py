"""The batch frontend (replay/batch.py) against the per-frame one: the same CSV and summary bytes.

Every log is replayed twice through ``replay_log``, ``frontend="per-frame"``
(``Replayer.feed``, the path live uses) and ``frontend="batch"`` (numpy over
chunks), into the same folder; the CSV must be the same bytes and so must the
summary JSON but for its two wall-clock lines. The logs: clean synthetic ones
(with and without CCU_1, two channels) and the same damaged one way at a time
and all ways at once (bad CRC, a run of bad CRCs that trips the leaky bucket,
lost frames, repeated counters, wrong DLC, values outside the DBC range with a
valid CRC, a gap, late frames, corrupt timestamps (first, middle, last line),
two frames at one instant, unknown IDs, truncated and junk lines), with chunk
boundaries everywhere (a small ``CHUNK_FRAMES``), with helper processes, and
the real RAV4 log (Motorola signals, field DBCs) where it is present.
"""

from __future__ import annotations

import random
from pathlib import Path

import pytest

from logsynth import DBC, START_S, synth_log
from replay_helpers import RAV4_LOG
from clutchd import config as config_mod
from clutchd import replay
from clutchd.bus.codec import load_database
from clutchd.bus.e2e import Protection
from clutchd.replay import batch

TIMING_KEYS = ('"wall_s"', '"speed_x_real_time"')


def replay_bytes(log: Path, out: Path, frontend: str, cfg=None, plan=None, **options) -> tuple[bytes, bytes]:
    """(CSV bytes, summary JSON bytes without its wall-clock lines) of one replay of ``log``."""
    cfg = cfg if cfg is not None else config_mod.load()
    if plan is None:
        plan, _ = config_mod.compile(cfg)
    opts = replay.Options(out_dir=out, frontend=frontend, **options)
    replay.replay_log(log, cfg, plan, None, opts, "x")
    summary = (out / "x.summary.json").read_text().splitlines(keepends=True)
    kept = "".join(line for line in summary if not line.lstrip().startswith(TIMING_KEYS))
    return (out / "x.csv").read_bytes(), kept.encode()


@pytest.fixture(autouse=True)
def feeders(monkeypatch) -> list[batch.BatchFeeder]:
    """Every BatchFeeder that finished in this process (how many frames went which way)."""
    finished: list[batch.BatchFeeder] = []
    original = batch.BatchFeeder.finish

    def finish(self, interrupted: bool = False) -> None:
        original(self, interrupted)
        finished.append(self)

    monkeypatch.setattr(batch.BatchFeeder, "finish", finish)
    return finished


def assert_same(log: Path, tmp_path: Path, cfg=None, plan=None, **options) -> bytes:
    old = replay_bytes(log, tmp_path / "out", "per-frame", cfg, plan, helpers="never", **options)
    new = replay_bytes(log, tmp_path / "out", "batch", cfg, plan, helpers="never", **options)
    assert new[1] == old[1]
    assert new[0] == old[0]
    return old[1]


def batched_share(feeders: list[batch.BatchFeeder]) -> float:
    """Of the frames the last BatchFeeder took, the share decoded by arrays."""
    feeder = feeders[-1]
    return feeder.frames_batched / (feeder.frames_batched + feeder.frames_per_frame)


# ------------------------------------------------------------------ damaged logs


def _protections() -> dict[str, Protection]:
    db, _ = load_database([str(DBC)])
    return {f"{m.frame_id:03X}": Protection.from_message(m) for m in db.messages}


def damage(lines: list[bytes], kind: str, rng: random.Random) -> list[bytes]:
    """``lines`` (candump -l, logsynth's fixed layout) damaged one way (``kind``)."""
    out = list(lines)
    n = len(out)

    def pick(count: int) -> list[int]:
        return sorted(rng.sample(range(10, n - 10), count))

    if kind == "bad_crc":              # scattered CRC errors, and a run of one ID that trips its bucket
        for i in pick(25):
            out[i] = out[i][:-3] + (b"0" if out[i][-3:-2] != b"0" else b"1") + out[i][-2:]
        run_id = out[n // 2][25:28]
        hits = [i for i in range(n // 2, n) if out[i][25:28] == run_id][:12]
        for i in hits:
            out[i] = out[i][:30] + (b"0" if out[i][30:31] != b"0" else b"1") + out[i][31:]
    elif kind == "lost_frames":        # counter jumps
        for i in reversed(pick(40)):
            del out[i]
    elif kind == "repeated_counter":   # the same line twice: counter repeat, two frames at one instant
        for i in reversed(pick(20)):
            out.insert(i, out[i])
    elif kind == "wrong_dlc":
        for i in pick(15):
            out[i] = out[i][:-5] + b"\n"
    elif kind == "out_of_range":       # random payloads with a valid counter and CRC
        protections = _protections()
        for i in pick(60):
            head, _, rest = out[i].partition(b"#")
            try:
                protection = protections[head[-3:].decode()]
                old = bytes.fromhex(rest.strip().decode())
            except (KeyError, ValueError):     # a line damaged before: left as it is
                continue
            count = (int.from_bytes(old, "little") >> protection.counter.shift) & protection.counter.mask
            data = protection.protect(bytes(rng.randrange(256) for _ in range(8)), count)
            out[i] = head + b"#" + data.hex().upper().encode() + b"\n"
    elif kind == "gap":                # 7 s without frames (> --max-gap 5 s)
        t0 = START_S + 3
        out = [line for line in out if not t0 <= _time(line) < t0 + 7]
    elif kind == "late":               # frames written later than their time
        for i in pick(20):
            j = min(i + rng.randrange(20, 60), n - 1)
            out.insert(j, out.pop(i))
    elif kind == "bad_timestamp":      # one in the middle, the first and the last line
        for i in pick(3) + [0, n - 1]:
            out[i] = b"(17999" + out[i][6:]
    elif kind == "same_instant":       # a second frame at a frame's instant, other values
        protections = _protections()
        for i in reversed(pick(20)):
            head, _, rest = out[i].partition(b"#")
            try:
                protection = protections[head[-3:].decode()]
                old = bytes.fromhex(rest.strip().decode())
            except (KeyError, ValueError):
                continue
            count = ((int.from_bytes(old, "little") >> protection.counter.shift) + 1) & protection.counter.mask
            data = protection.protect(bytes(rng.randrange(256) for _ in range(8)), count)
            out.insert(i + 1, head + b"#" + data.hex().upper().encode() + b"\n")
    elif kind == "unknown_ids":
        for i in reversed(pick(30)):
            out.insert(i, out[i][:25] + b"123" + out[i][28:])
    elif kind == "truncated_lines":
        for i in pick(10):
            out[i] = out[i][: rng.randrange(1, 40)] + b"\n"
        out.insert(n // 3, b"garbage that is no record\n")
        out[-1] = out[-1][:20]            # the last line cut off, without its newline
    else:
        raise ValueError(kind)
    return out


def _time(line: bytes) -> float:
    """A line's timestamp, NaN where it has none."""
    try:
        return float(line[1:18])
    except ValueError:
        return float("nan")


KINDS = ("bad_crc", "lost_frames", "repeated_counter", "wrong_dlc", "out_of_range", "gap", "late",
         "bad_timestamp", "same_instant", "unknown_ids", "truncated_lines")


@pytest.fixture(scope="module")
def clean_lines(tmp_path_factory) -> list[bytes]:
    path = tmp_path_factory.mktemp("batch") / "clean.log"
    synth_log(path, 20.0)
    return path.read_bytes().splitlines(keepends=True)


@pytest.fixture()
def small_chunks(monkeypatch):
    """Chunk boundaries every 500 frames: state carried across chunks many times per log."""
    monkeypatch.setattr(batch, "CHUNK_FRAMES", 500)


@pytest.mark.parametrize("kind", KINDS)
def test_each_fault_gives_the_same_bytes(clean_lines, kind, tmp_path, small_chunks, feeders):
    log = tmp_path / f"{kind}.log"
    log.write_bytes(b"".join(damage(clean_lines, kind, random.Random(KINDS.index(kind)))))
    summary = assert_same(log, tmp_path)
    assert b'"ticks": 0' not in summary
    # only the frames whose timestamps need the timeline's closer look go frame by frame
    assert batched_share(feeders) > 0.99


@pytest.mark.parametrize("seed", range(3))
def test_all_faults_at_once_give_the_same_bytes(clean_lines, seed, tmp_path, small_chunks, feeders):
    rng = random.Random(100 + seed)
    lines = clean_lines
    for kind in rng.sample(KINDS, len(KINDS)):
        lines = damage(lines, kind, rng)
    log = tmp_path / "all.log"
    log.write_bytes(b"".join(lines))
    assert_same(log, tmp_path)
    assert batched_share(feeders) > 0.99


def test_the_faults_are_counted_as_the_per_frame_path_counts_them(clean_lines, tmp_path):
    """The damaged logs really exercise what they are named after (counted by both paths)."""
    import json
    seen = {}
    for kind in ("bad_crc", "lost_frames", "repeated_counter", "out_of_range", "gap", "late", "bad_timestamp"):
        log = tmp_path / f"{kind}.log"
        log.write_bytes(b"".join(damage(clean_lines, kind, random.Random(KINDS.index(kind)))))
        assert_same(log, tmp_path)
        seen[kind] = json.loads((tmp_path / "out" / "x.summary.json").read_text())
    assert any(k.endswith("crc_error") for k in seen["bad_crc"]["counters"])
    assert any(k.endswith("invalidated") for k in seen["bad_crc"]["counters"])
    assert any(k.endswith("counter_jump") for k in seen["lost_frames"]["counters"])
    assert any(k.endswith("counter_repeat") for k in seen["repeated_counter"]["counters"])
    assert any(k.endswith("out_of_range") for k in seen["out_of_range"]["counters"])
    assert seen["gap"]["gaps"]["count"] == 1
    assert seen["late"]["late_frames"] > 0
    assert seen["bad_timestamp"]["bad_timestamps"]["count"] == 5


# ------------------------------------------------------------------ clean logs, layouts, real log


@pytest.mark.parametrize("variant", ["ccu1", "no_ccu1", "two_channels"])
def test_clean_logs_give_the_same_bytes(variant, tmp_path, small_chunks, feeders):
    log = tmp_path / f"{variant}.log"
    synth_log(log, 30.0, ccu1=variant != "no_ccu1", noise_channel=variant == "two_channels")
    assert_same(log, tmp_path, channel="can0" if variant == "two_channels" else None)
    assert feeders[-1].frames_per_frame == 2      # the first frame waits for the second


def test_own_command_gives_the_same_bytes(tmp_path):
    log = tmp_path / "own.log"
    synth_log(log, 15.0)
    assert_same(log, tmp_path, log_command=False)


def test_batch_with_helper_processes_gives_the_same_bytes(clean_lines, tmp_path, monkeypatch):
    monkeypatch.setattr(replay.stages, "STAGED_CHUNK_FRAMES", 700)     # chunks in the frontend process
    rng = random.Random(7)
    lines = clean_lines
    for kind in ("bad_crc", "late", "gap", "out_of_range"):
        lines = damage(lines, kind, rng)
    log = tmp_path / "helpers.log"
    log.write_bytes(b"".join(lines))
    old = replay_bytes(log, tmp_path / "out", "per-frame", helpers="never")
    new = replay_bytes(log, tmp_path / "out", "batch", helpers="always")
    assert new[0] == old[0]
    assert new[1].replace(b'"helper_processes": true', b'"helper_processes": false') == old[1]


def test_the_real_log_gives_the_same_bytes(tmp_path, feeders):
    """The RAV4 log: Motorola signals, field DBCs, two channels, partial inputs."""
    if not RAV4_LOG.is_file():
        pytest.skip(f"the real log is not here: {RAV4_LOG}")
    field = config_mod.load(Path(__file__).resolve().parents[2] / "config" / "field-rav4-example.yaml")
    plan, _ = config_mod.compile(field)
    assert batch.supported(plan) == ""
    assert_same(RAV4_LOG, tmp_path, field, plan, channel="can0")
    assert batched_share(feeders) > 0.99


# ------------------------------------------------------------------ the array decode and CRC alone

FIELD_DBC = '''VERSION ""

NS_ :

BS_:

BU_: XXX

BO_ 1024 MIXED: 8 XXX
 SG_ IntelOdd : 3|11@1- (0.5,-3) [-500|500] "" XXX
 SG_ MotoSigned : 23|12@0- (0.25,0) [0|0] "" XXX
 SG_ MotoOdd : 33|5@0+ (1,0) [0|31] "" XXX
 SG_ Whole : 40|8@1+ (1,0) [0|255] "" XXX
 SG_ IntScale : 48|8@1- (2,5) [0|0] "" XXX
 SG_ Flag : 56|1@1+ (1,0) [0|1] "" XXX
 SG_ FloatScaled : 57|7@1+ (0.1,0.05) [0|12.75] "" XXX

BO_ 1025 FLOATS: 8 XXX
 SG_ F32 : 0|32@1- (1,0) [0|0] "" XXX
 SG_ F32Moto : 39|32@0- (2,1) [0|0] "" XXX

BO_ 1026 F64: 8 XXX
 SG_ F64 : 0|64@1- (1,0) [0|0] "" XXX

BO_ 1027 SHORT: 3 XXX
 SG_ A : 0|12@1+ (0.1,0) [0|400] "" XXX
 SG_ B : 12|12@0+ (1,0) [0|4095] "" XXX

SIG_VALTYPE_ 1025 F32 : 1;
SIG_VALTYPE_ 1025 F32Moto : 1;
SIG_VALTYPE_ 1026 F64 : 2;
'''


def test_array_decode_and_crc_equal_the_codec_and_protection_on_random_payloads(tmp_path):
    """``batch.decode_rows`` is ``FrameCodec.decode`` and ``batch.crc_rows`` is
    ``Protection.compute_crc``, value for value, on Intel / Motorola, signed, odd
    shifts, integer and float scales, IEEE float32 / float64 and short payloads."""
    import cantools
    import numpy as np
    from clutchd.bus.codec import FrameCodec
    from clutchd.bus.dbcmap import RxFrame

    db = cantools.database.load_string(FIELD_DBC, database_format="dbc", strict=False)
    rng = np.random.default_rng(3)
    assert {f.float_bits for m in db.messages for f in FrameCodec(m).fields} == {0, 32, 64}
    for message in db.messages:
        codec = FrameCodec(message)
        frame = RxFrame(name=message.name, key=codec.key, codec=codec, protection=None, counter_index=-1,
                        crc_index=-1, checked=(), timeout_s=1.0, cycle_time_s=0.0)
        payload = rng.integers(0, 256, size=(2000, message.length), dtype=np.uint8)
        payload[:8] = 0xFF
        got = batch.decode_rows(frame, payload)
        want = np.array([codec.decode(row.tobytes()) for row in payload], dtype=np.float64)
        assert np.array_equal(got, want, equal_nan=True), message.name
        assert np.array_equal(np.isnan(got), np.isnan(want))
    clutchd_db, _ = load_database([str(DBC)])
    for message in clutchd_db.messages:
        protection = Protection.from_message(message)
        frame = RxFrame(name=message.name, key=message.frame_id, codec=FrameCodec(message),
                        protection=protection, counter_index=-1, crc_index=-1, checked=(), timeout_s=1.0,
                        cycle_time_s=0.01)
        payload = rng.integers(0, 256, size=(500, message.length), dtype=np.uint8)
        want = [protection.compute_crc(row.tobytes()) for row in payload]
        assert batch.crc_rows(frame, payload).tolist() == want, message.name


def test_ctrl_c_in_this_process_stops_after_a_whole_chunk(tmp_path, monkeypatch):
    """Ctrl-C during a chunk: its ticks run whole, the reading stops at the next batch; the
    CSV and the summary end at the same tick, a prefix of the full replay's CSV."""
    import os
    import signal
    log = tmp_path / "long.log"
    synth_log(log, 60.0)
    full, _ = replay_bytes(log, tmp_path / "full", "batch", helpers="never")
    monkeypatch.setattr(batch, "CHUNK_FRAMES", 5000)
    real = batch.BatchFeeder._chunk

    def then_ctrl_c(self, frames):
        real(self, frames)
        os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(batch.BatchFeeder, "_chunk", then_ctrl_c)
    cfg = config_mod.load()
    plan, _ = config_mod.compile(cfg)
    cut = replay.replay_log(log, cfg, plan, None, replay.Options(out_dir=tmp_path / "cut", helpers="never"), "x")
    rows = (tmp_path / "cut" / "x.csv").read_bytes()
    assert cut.interrupted and cut.summary["interrupted"]
    assert 0 < rows.count(b"\n") - 1 == cut.summary["ticks"] < 6000 - 1
    assert full.startswith(rows)
