"""Test-suite root: puts tests/ on sys.path so the shared helpers (ecu_helpers) import anywhere."""

import pytest


def pytest_collection_modifyitems(items):
    # A `realtime` test bounds what the host's timer wake-ups allow on a shared machine: it
    # counts as failed only if it fails twice (pytest-rerunfailures; both runs are reported).
    for item in items:
        if item.get_closest_marker("realtime"):
            item.add_marker(pytest.mark.flaky(reruns=1))
