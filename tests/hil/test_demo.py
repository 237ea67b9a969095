"""``clutchd demo``: the files it writes, the list of them it prints, its progress bar.

The experiments run for a few simulated seconds (``QUICK_DURATION_S`` shortened):
the names, the listing and the bar do not depend on how long they run.
"""

from __future__ import annotations

import argparse
import importlib.util
import io
import sys

import pytest

from clutchd import demo

READABLE = ["idle-slip-400s-independent", "idle-slip-1500s-independent", "idle-slip-1500s-rls",
            "idle-slip-1500s-nothing-learned", "drive-c0.7", "drive-c1.5",
            "idle-slip-hard-400s-c1.5-nothing-learned", "idle-slip-hard-400s-c1.5"]
SUFFIXES = [".csv", ".png"] if importlib.util.find_spec("matplotlib") else [".csv"]


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _run_quick(out_dir, monkeypatch) -> None:
    monkeypatch.setattr(demo, "QUICK_DURATION_S", dict.fromkeys(demo.QUICK_DURATION_S, 2.0))
    assert demo.main(argparse.Namespace(out=str(out_dir), quick=True, config=None, jobs=2)) == 0


def test_demo_writes_readable_file_names_lists_them_last_and_keeps_off_stderr(tmp_path, monkeypatch,
                                                                              capsys):
    _run_quick(tmp_path, monkeypatch)
    out, err = capsys.readouterr()
    written = [str(tmp_path / f"{stem}{suffix}") for stem in READABLE for suffix in SUFFIXES]
    assert sorted(str(p) for p in tmp_path.iterdir()) == sorted(written)
    lines = out.splitlines()
    assert lines[0].startswith("figure")  # the table first
    assert lines[-len(written) - 1].endswith("; wrote:")
    assert lines[-len(written):] == written
    assert err == ""  # no progress bar where stderr is not a terminal


def test_demo_progress_bar_on_a_terminal(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "stderr", _Terminal())
    _run_quick(tmp_path, monkeypatch)
    # tqdm's last redraw: all the simulated time, every experiment 2 s
    total = 2 * len(demo.EXPERIMENTS)
    assert "simulated: 100%" in sys.stderr.getvalue() and f" {total}/{total} " in sys.stderr.getvalue()
