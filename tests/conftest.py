"""Test-suite root: puts tests/ on sys.path so the shared helpers (ecu_helpers) import anywhere."""
