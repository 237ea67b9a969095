"""Fixtures of the diagnostics tests: the embedded config, its plan and DBC."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "faults"))

from clutchd import config as config_mod  # noqa: E402
from clutchd.bus.codec import load_database  # noqa: E402


@pytest.fixture(scope="session")
def cfg():
    return config_mod.load()


@pytest.fixture(scope="session")
def plan(cfg):
    return config_mod.compile(cfg)[0]


@pytest.fixture(scope="session")
def db(cfg):
    return load_database(config_mod.resolve_dbc_paths(cfg))[0]
