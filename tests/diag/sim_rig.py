"""The fault rig (tests/faults/fault_rig.py) with the diagnostics' extras: a restored fault memory
and its file, learned values and their file, on the simulated clock."""

from __future__ import annotations

from ecu_helpers import STEADY
from fault_rig import Run, run_service


def run_diag(cfg, plan, db, until_s: float, schedule=(), extra=None, script=None, values=STEADY,
             fault_memory=None, fault_memory_path=None, state_path=None, learned=None) -> Run:
    """``fault_rig.run_service`` plus the fault memory (restored, saved to its path) and learned values."""
    return run_service(cfg, plan, db, until_s, schedule, extra, script, values, state_path=state_path,
                       learned=learned, fault_memory=fault_memory, fault_memory_path=fault_memory_path)
