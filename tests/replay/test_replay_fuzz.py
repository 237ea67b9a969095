"""Damaged and wrong input never crashes replay and never puts NaN text in the CSV."""

from __future__ import annotations

import contextlib
import gzip
import io
import json
import math
import random
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from replay_helpers import convert, run_cli
from logsynth import synth_log
from clutchd import replay

FORMATS = ("log", "asc", "blf")


@pytest.fixture(scope="module")
def originals(tmp_path_factory):
    """2 s of clutchd's bus on two channels, as candump, ASC and BLF."""
    base = tmp_path_factory.mktemp("fuzz")
    log = base / "base.log"
    synth_log(log, 2.0, noise_channel=True)
    return {"log": log.read_bytes(), "asc": convert(log, base / "base.asc").read_bytes(),
            "blf": convert(log, base / "base.blf").read_bytes()}


def replay_bytes(content: bytes, suffix: str, *options: str) -> tuple[int, str]:
    """Replay ``content`` saved as ``x.<suffix>``; (exit code, CSV text). Fails on any exception."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"x.{suffix}"
        path.write_bytes(content)
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            code = run_cli(path, "--out", Path(tmp) / "out", *options)
        name = replay.out_names([str(path)])[0]
        summary = json.loads((Path(tmp) / "out" / f"{name}.summary.json").read_text())
        assert summary["interrupted"] is False
        return code, (Path(tmp) / "out" / f"{name}.csv").read_text()


def assert_clean_csv(text: str) -> None:
    lines = text.splitlines()
    assert lines[0].startswith("t,est_clutch_torque,")
    width = lines[0].count(",")
    for line in lines[1:]:
        assert line.count(",") == width
        for value in line.split(","):
            assert value == "" or math.isfinite(float(value)), line


def damage(data: bytes, flips: list[tuple[float, int]], cut: float | None, junk: list[bytes]) -> bytes:
    out = bytearray(data)
    for where, byte in flips:
        out[int(where * (len(out) - 1))] = byte
    for line in junk:
        at = out.find(b"\n", len(out) // 3) + 1
        out[at:at] = line + b"\n"
    if cut is not None:
        out = out[: int(cut * len(out))]
    return bytes(out)


@settings(max_examples=45, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fmt=st.sampled_from(FORMATS), compress=st.booleans(),
       flips=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), max_size=12),
       cut=st.none() | st.floats(0.0, 1.0), junk=st.lists(st.binary(max_size=60), max_size=3),
       suffix=st.sampled_from(FORMATS + ("log.gz", "txt")), channel=st.booleans())
def test_damaged_logs_never_crash_and_never_give_nan(originals, fmt, compress, flips, cut, junk, suffix, channel):
    content = originals[fmt]
    if compress:
        content = gzip.compress(content, mtime=0)
    content = damage(content, flips, cut, junk if fmt != "blf" else [])
    code, text = replay_bytes(content, suffix, *(("--channel", "can0") if channel else ()))
    assert code in (0, 1)
    assert_clean_csv(text)


@pytest.mark.parametrize("seed", range(6))
def test_random_garbage_and_wrong_formats_are_refused_cleanly(seed):
    rng = random.Random(seed)
    content = bytes(rng.randrange(256) for _ in range(rng.choice((0, 10, 5000))))
    for suffix in FORMATS + ("log.gz",):
        code, text = replay_bytes(content, suffix)
        assert code == 1 and text.count("\n") == 1      # the header only: nothing invented


def test_undamaged_originals_replay_the_same_in_every_format(originals):
    texts = {fmt: replay_bytes(data, fmt, "--channel", "can0") for fmt, data in originals.items()}
    assert {code for code, _ in texts.values()} == {0}
    assert len({text for _, text in texts.values()}) == 1
    assert_clean_csv(texts["log"][1])
