"""Fixtures of the fault tests, and the README's fault table printed from their own figures.

Each test that measures a fault records its row with ``table.record``; the rows
are printed at the end of the run (and written as Markdown to the file named by
``$CLUTCHD_FAULT_TABLE``, if set).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import fault_table as table  # noqa: E402
from embedded_config import cfg, db, plan  # noqa: E402, F401 - fixtures




def pytest_terminal_summary(terminalreporter):
    if not table.ROWS:
        return
    text = table.markdown()
    terminalreporter.write_sep("=", "clutchd fault table (from this run)")
    terminalreporter.write_line(text)
    out = os.environ.get("CLUTCHD_FAULT_TABLE")
    if out:
        Path(out).write_text(text + "\n")
