"""Fixtures of the bus tests: clutchd's DBC, the default plan, an ECU, virtual buses."""

from __future__ import annotations

import uuid

import can
import pytest

from ecu_helpers import CLUTCHD_DBC, Ecu
from clutchd.bus.codec import load_database
from clutchd.bus.dbcmap import MappingConfig, compile_plan


@pytest.fixture(scope="session")
def db():
    database, problems = load_database([str(CLUTCHD_DBC)], strict=True)
    assert problems == []
    return database


@pytest.fixture(scope="session")
def plan(db):
    return compile_plan(db, MappingConfig())


@pytest.fixture
def ecu(db):
    return Ecu(db)


@pytest.fixture
def channel(request):
    """A virtual CAN channel nobody else uses."""
    return f"clutchd-{request.node.name}-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def can_kwargs(channel):
    """python-can arguments of a virtual bus on this test's own channel."""
    return dict(interface="virtual", channel=channel, receive_own_messages=False,
                preserve_timestamps=True)


@pytest.fixture
def ecu_bus(can_kwargs):
    """The ECUs' side of the virtual bus."""
    bus = can.Bus(**can_kwargs)
    yield bus
    bus.shutdown()
