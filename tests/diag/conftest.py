"""Fixtures of the diagnostics tests: the embedded config, its plan and DBC."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "faults"))

from embedded_config import cfg, db, plan  # noqa: E402, F401 - fixtures
