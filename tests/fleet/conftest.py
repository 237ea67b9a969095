"""Fixtures of the fleet tests: the synthetic fleet's logs, its expected verdicts, a Dask cluster.

The fleet (``fleetsynth``): 12 vehicles drawn per seed, 3 logs of 28 s each;
V03 and V08 with a fast-wearing touch point, V06 with an engine torque map 15 %
off (c = 1.15). Its logs are written once and cached under the tmp path (``fleet_dir``).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

pytest.importorskip("distributed")
pytest.importorskip("pyarrow")
pytest.importorskip("fsspec")

from fleetsynth import VehicleSpec, write_fleet  # noqa: E402

N_LOGS = 3
LOG_S = 28.0
WEAR_BAR_PER_MJ = 200.0            # ~0.1 bar of touch point per engagement
WORN = ("V03", "V08")
MAP_OFF = ("V06",)
SPECS = [VehicleSpec(f"V{i:02d}", 100 + i, wear_bar_per_mj=WEAR_BAR_PER_MJ if f"V{i:02d}" in WORN else 0.0,
                     torque_factor=1.15 if f"V{i:02d}" in MAP_OFF else 1.0) for i in range(1, 13)]
RULES_YAML = """\
# thresholds for 3 logs of 28 s per vehicle (2 engagements each)
touch_point:
  max_fall_bar_per_1000: 25.0
  settle_engagements: 2
  min_engagements: 3
slope_gain: {low: 0.85, high: 1.15}
torque_constant: {low: 0.92, high: 1.08, min_periods: 4}
"""


def _cache_key() -> str:
    """What the logs are made of: this fleet, the generator, the virtual vehicle, the closed loop,
    the embedded config and DBC (a change to any of them writes the fleet again)."""
    import clutchd

    root = Path(clutchd.__file__).parent
    h = hashlib.sha256(repr((SPECS, N_LOGS, LOG_S)).encode())
    for path in sorted([Path(__file__).with_name("fleetsynth.py"), root / "hil.py", *root.glob("sim/*.py"),
                        *root.glob("sim/scenarios/*.yaml"), *root.glob("data/*")]):
        h.update(path.name.encode() + path.read_bytes())
    return h.hexdigest()[:16]


@pytest.fixture(scope="session")
def fleet_dir() -> Path:
    """SOURCE/VEHICLE/dayNN.log of the synthetic fleet (module doc), written once and kept under
    the system's tmp path keyed by what makes them (``_cache_key``): a later session reuses them."""
    folder = Path(tempfile.gettempdir()) / "clutchd-test-fleet" / _cache_key()
    if not folder.is_dir():
        folder.parent.mkdir(parents=True, exist_ok=True)
        for stale in folder.parent.iterdir():      # fleets of earlier code
            if not stale.name.startswith("partial-"):
                shutil.rmtree(stale, ignore_errors=True)
        partial = Path(tempfile.mkdtemp(prefix="partial-", dir=folder.parent))
        try:
            write_fleet(SPECS, partial, N_LOGS, LOG_S, jobs=2)
            partial.rename(folder)      # whole or not at all
        except OSError:
            if not folder.is_dir():     # not another session's rename first
                raise
        finally:
            shutil.rmtree(partial, ignore_errors=True)
    return folder


@pytest.fixture(scope="session")
def rules_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("fleet-rules") / "rules.yaml"
    path.write_text(RULES_YAML, encoding="utf-8")
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class DaskCluster:
    """``dask scheduler`` and ``dask worker`` processes on 127.0.0.1, each in a session of its own
    (so that a worker and its nanny can be killed together, by process group)."""

    def __init__(self, n_workers: int) -> None:
        self.port = _free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        dask = str(Path(sys.executable).with_name("dask"))
        self.scheduler = self._start([dask, "scheduler", "--host", "127.0.0.1", "--port", str(self.port),
                                      "--no-dashboard"])
        self.workers = {f"w{i}": self._start([dask, "worker", self.address, "--nthreads", "1", "--nworkers", "1",
                                              "--name", f"w{i}", "--no-dashboard"]) for i in range(n_workers)}

    @staticmethod
    def _start(argv: list[str]) -> subprocess.Popen:
        return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)

    def kill_worker(self, name: str) -> None:
        """SIGKILL the worker ``name`` and its nanny (its process group)."""
        proc = self.workers[name]
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)

    def close(self) -> None:
        for proc in [*self.workers.values(), self.scheduler]:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + 10
        for proc in [*self.workers.values(), self.scheduler]:
            try:
                proc.wait(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


@pytest.fixture(scope="module")
def dask_cluster():
    cluster = DaskCluster(2)
    try:
        yield cluster
    finally:
        cluster.close()
