"""Tests marked ``vcan`` need a real SocketCAN ``vcan0`` interface.

Where they run:
- on a host that has vcan0 (``/sys/class/net/vcan0``): directly, with plain ``pytest``;
- inside ``tools/vcan-vm``, a user-mode-linux VM with vcan0 and vcan1 up, which sets
  ``CLUTCHD_IN_VCAN_VM=1``: ``tools/vcan-vm /path/to/venv/bin/python -m pytest -m vcan tests/vcan``
  (that is what ``.ci/run`` does);
- anywhere else they are skipped with a reason pointing to the runner.

The hook below sees every collected item while this conftest is loaded (whenever tests/vcan is
collected), so ``vcan`` tests elsewhere get the same treatment; if they may be collected without
tests/vcan, move this hook to tests/conftest.py.
"""

import os
import shutil
import subprocess

import can
import pytest
import vcan_hil

VCAN_CHANNEL = "vcan0"
IN_VM_VARIABLE = "CLUTCHD_IN_VCAN_VM"
SKIP_REASON = (
    "no vcan0 on this host (kernel without CAN); .ci/run runs them through tools/vcan-vm: "
    "tools/vcan-vm <venv>/bin/python -m pytest -m vcan tests/vcan"
)
# Debian package providing the command-line tools the tests drive.
CAN_UTILS_PACKAGE = "can-utils"


def has_vcan0():
    return os.path.isdir(f"/sys/class/net/{VCAN_CHANNEL}")


def pytest_collection_modifyitems(config, items):
    vcan_items = [item for item in items if item.get_closest_marker("vcan")]
    if not vcan_items or has_vcan0():
        return
    if os.environ.get(IN_VM_VARIABLE) == "1":
        raise pytest.UsageError(
            f"{IN_VM_VARIABLE}=1 but /sys/class/net/{VCAN_CHANNEL} is missing: "
            "tools/vcan-vm-init failed to create it"
        )
    skip = pytest.mark.skip(reason=SKIP_REASON)
    for item in vcan_items:
        item.add_marker(skip)


@pytest.fixture
def open_bus():
    """Factory for python-can socketcan buses on vcan0 (kwargs go to can.Bus), shut down after."""
    buses = []

    def factory(**kwargs):
        kwargs.setdefault("channel", VCAN_CHANNEL)
        bus = can.Bus(interface="socketcan", **kwargs)
        buses.append(bus)
        return bus

    yield factory
    for bus in buses:
        bus.shutdown()


@pytest.fixture
def can_tool():
    """Factory starting a can-utils program (Popen kwargs pass through); all killed after.

    Fails (rather than skips) when can-utils is missing: a host that has vcan0 or runs the VM is
    meant to run these tests, and a skip would hide that they did not run.
    """
    processes = []

    def factory(argv, **kwargs):
        if shutil.which(argv[0]) is None:
            pytest.fail(f"{argv[0]} not found: apt-get install {CAN_UTILS_PACKAGE}")
        process = subprocess.Popen(argv, **kwargs)
        processes.append(process)
        return process

    yield factory
    for process in processes:
        if process.poll() is None:
            process.kill()
        process.wait()



# Two-process sessions (clutchd run + clutchd sim on vcan0, real time, ~50 s each), shared by
# the tests that assert on them: each runs once per pytest session, when first needed.
@pytest.fixture(scope="session")
def hil_baseline(tmp_path_factory):
    """The session with nothing else on the bus; candump -l records all of it."""
    return vcan_hil.run_two_process(tmp_path_factory.mktemp("baseline"), candump=True)


@pytest.fixture(scope="session")
def hil_flood(tmp_path_factory):
    """The same session while cangen floods vcan0 with unrelated IDs at full rate."""
    return vcan_hil.run_two_process(tmp_path_factory.mktemp("flood"), flood=True)


@pytest.fixture(scope="session")
def hil_wrong_map(tmp_path_factory):
    """The session in neutral with the engine ECU reporting 1.5x its torque (issue 20)."""
    out = tmp_path_factory.mktemp("wrong-map")
    return vcan_hil.run_two_process(out, scenario=vcan_hil.neutral_scenario(out / "scenario.yaml"), torque_factor=1.5)
