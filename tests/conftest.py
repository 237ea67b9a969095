"""Test-suite root: puts tests/ on sys.path so the shared helpers (ecu_helpers) import anywhere."""

import os

import pytest
from hypothesis import settings


def pytest_collection_modifyitems(items):
    # A `realtime` test bounds what the host's timer wake-ups allow on a shared machine: it
    # counts as failed only if it fails twice (pytest-rerunfailures; both runs are reported).
    for item in items:
        if item.get_closest_marker("realtime"):
            item.add_marker(pytest.mark.flaky(reruns=1))


# HYPOTHESIS_PROFILE=ci (.ci/run sets it) runs the property tests on a fixed seed: a failure
# there is reproducible and a rerun of the same commit gives the same verdict; elsewhere every
# run explores new examples.
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))
