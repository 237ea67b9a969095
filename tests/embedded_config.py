"""Session fixtures of the embedded config, its compiled plan and its DBC, for the conftests that
re-export them (``from embedded_config import cfg, plan, db``)."""

import pytest

from clutchd import config as config_mod
from clutchd.bus.codec import load_database


@pytest.fixture(scope="session")
def cfg():
    return config_mod.load()


@pytest.fixture(scope="session")
def plan(cfg):
    return config_mod.compile(cfg)[0]


@pytest.fixture(scope="session")
def db(cfg):
    return load_database(config_mod.resolve_dbc_paths(cfg))[0]
