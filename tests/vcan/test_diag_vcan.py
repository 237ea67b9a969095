"""UDS over the kernel's vcan0: `clutchd diag` (udsoncan's client on can-isotp's python-can
transport, as on a laptop with a CAN adapter) against `clutchd run`, two processes.

No vehicle is on the bus, so clutchd's inputs are stale from the start: the fault memory confirms
"measurements invalid" (U0100-87) and "request lost" (U0293-87) once its monitors have started
and the faults have lasted their debounce, and clutchd holds the clutch open (fallback, 0 bar),
so a reset of the adaptation is allowed once unlocked. The UML kernel of tools/vcan-vm has no
CAN_ISOTP module, so can-utils' isotpsend/isotprecv are not used here.
"""

import json
import re
import subprocess
import time

import pytest

import vcan_hil

pytestmark = pytest.mark.vcan

CONFIRMED = 0x08              # ISO 14229-1 DTC status bit 3, confirmedDTC
DTC_RE = re.compile(r"^([0-9A-F]{6}) status (0x[0-9a-f]{2})", re.M)
# the monitors' start delay and the debounce, with room for a slow VM
CONFIRM_WAIT_S = 10.0


def diag(*args, timeout_s=60.0):
    """``clutchd diag --bus socketcan:vcan0 ARGS``: (exit code, stdout, stderr)."""
    done = subprocess.run(vcan_hil.clutchd_argv("diag", "--bus", vcan_hil.BUS, *args), capture_output=True,
                          text=True, timeout=timeout_s)
    return done.returncode, done.stdout, done.stderr


def dtcs():
    rc, out, err = diag("read-dtc")
    assert rc == 0, err
    return {int(code, 16): int(status, 16) for code, status in DTC_RE.findall(out)}


def test_the_tester_reads_data_and_dtcs_and_resets_the_adaptation_over_vcan0(tmp_path):
    procs = vcan_hil.Processes()
    try:
        clutchd = vcan_hil.start_clutchd(procs, tmp_path)
        rc, out, err = diag("read", "0xF195", "0x0100", "0x0104")
        assert rc == 0, err
        assert re.search(r"^0xf195 \S+: clutchd \d", out, re.M), out
        assert re.search(r"^0x0100 \S+: alpha=1\b", out, re.M), out
        assert re.search(r"^0x0104 \S+: engagements=0\b", out, re.M), out

        t_end = time.monotonic() + CONFIRM_WAIT_S
        found = dtcs()
        while not all(found.get(code, 0) & CONFIRMED for code in (0xC10087, 0xC29387)):
            assert time.monotonic() < t_end, f"not confirmed within {CONFIRM_WAIT_S} s: {found}"
            time.sleep(0.5)
            found = dtcs()

        # a wrong SecurityAccess key: invalidKey, nothing reset
        rc, _, err = diag("--secret", "00", "reset-adaptation")
        assert rc == 1 and "NRC 0x35" in err, err
        assert not list(tmp_path.glob("learned.json.reset-*"))
        # the right one (diag.security_secret of the embedded config)
        rc, out, err = diag("reset-adaptation")
        assert rc == 0 and "adaptation reset" in out, err
        # the nominal values went to disk at once (none were learned: nothing to keep aside)
        saved = json.loads((tmp_path / "learned.json").read_text())
        assert (saved["alpha"], saved["beta_bar"], saved["engagements"]) == (1.0, 0.0, 0)
        rc, out, err = diag("clear-dtc")
        assert rc == 0 and "DTCs cleared" in out, err
        stderr = vcan_hil.stop_clutchd(procs, clutchd, tmp_path)
    finally:
        procs.close()
    assert "adaptation reset to nominal values" in stderr
