"""A reset of the adaptation (and the soft reset) never loses the old learned values and is only
carried out when its conditions still hold at the swap; the shutdown saves the learned values
whatever the diagnostics' stop does. Simulated clock (sim_rig), the shell's handle() as the tester."""

from __future__ import annotations

import errno
import json
import logging
import os
from dataclasses import replace

import pytest

from clutchd.core.learned import LearnedState
from clutchd.diag import store
from clutchd.diag.shell import DiagShell
from clutchd.diag.uds import security_key
from ecu_helpers import STEADY
from sim_rig import run_diag

OPEN = dict(STEADY, HCU_1={"ClutchTorqueReq": 0.0, "ClutchModeReq": 0})
RESET = bytes.fromhex("31010201")
SOFT_RESET = bytes.fromhex("1101")
UNTIL_S = 1.2


@pytest.fixture
def learned(cfg):
    value = replace(LearnedState.nominal(cfg.control), alpha=1.3, rls_x=(1.3, 0.0), engagements=17)
    assert value.problem(cfg.control) is None
    return value


def _no_hard_links(monkeypatch):
    def link(src, dst):
        raise PermissionError(errno.EPERM, "Operation not permitted")
    monkeypatch.setattr(store.os, "link", link)


def _unlocked(service) -> None:
    shell = service.diag
    assert shell.handle(bytes.fromhex("1003"))[0] == 0x50
    seed = shell.handle(bytes.fromhex("2701"))[2:]
    assert shell.handle(bytes.fromhex("2702") + security_key(service.cfg.diag.secret, seed)) == b"\x67\x02"


def _tester(requests, at_s: float = 0.5, after=None):
    """A script for run_diag: once the clutch is open after ``at_s``, unlock and send ``requests``;
    the answers (also those sent later, when a core is swapped in) are collected."""
    state = {"done": False, "sent": []}

    def script(t, restbus, service):
        if state["done"] or t < at_s or not service.diag.clutch_open():
            return
        state["done"] = True
        shell = service.diag
        _unlocked(service)
        shell._respond = lambda response: response is not None and state["sent"].append(response)
        state["immediate"] = [shell.handle(r) for r in requests]
        if after is not None:
            after(service)

    return script, state


def _write(path, learned) -> None:
    path.write_text(json.dumps(learned.to_dict()))


# -- the old file is kept, by a copy where there are no hard links ---------------------------

def test_keep_copies_where_hard_links_are_refused(tmp_path, monkeypatch, learned):
    path = tmp_path / "learned.json"
    _write(path, learned)
    _no_hard_links(monkeypatch)
    first, second = store.keep_learned_file(path), store.keep_learned_file(path)
    assert first != second and first.name.startswith("learned.json.reset-")    # never over an earlier one
    for kept in (first, second):
        assert kept.read_bytes() == path.read_bytes()
        assert os.stat(kept).st_ino != os.stat(path).st_ino                    # a copy, not a link


def test_reset_without_hard_links_keeps_a_copy(cfg, plan, db, tmp_path, monkeypatch, learned):
    path = tmp_path / "learned.json"
    _write(path, learned)
    _no_hard_links(monkeypatch)
    script, state = _tester([RESET])
    run = run_diag(cfg, plan, db, UNTIL_S, script=script, values=OPEN, state_path=path, learned=learned)
    assert state["sent"] == [bytes.fromhex("71 01 02 01 00")]
    (kept,) = tmp_path.glob("learned.json.reset-*")
    assert json.loads(kept.read_text())["alpha"] == 1.3
    assert json.loads(path.read_text()) == LearnedState.nominal(cfg.control).to_dict()
    assert run.service.diag.restarts == 1


def test_reset_refused_when_the_old_file_cannot_be_kept(cfg, plan, db, tmp_path, monkeypatch, learned, caplog):
    path = tmp_path / "learned.json"
    _write(path, learned)
    _no_hard_links(monkeypatch)

    def no_copy(src, dst):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(store, "_copy_exclusive", no_copy)
    script, state = _tester([RESET])
    with caplog.at_level(logging.ERROR, logger="clutchd.diag"):
        run = run_diag(cfg, plan, db, UNTIL_S, script=script, values=OPEN, state_path=path, learned=learned)
    assert state["sent"] == [bytes.fromhex("7f 31 22")]                  # conditionsNotCorrect
    assert "cannot be kept aside" in caplog.text and "No space left" in caplog.text
    assert run.service.diag.restarts == 0
    assert run.service.controller.learned_state().alpha == pytest.approx(1.3)
    assert not list(tmp_path.glob("learned.json.reset-*"))
    assert json.loads(path.read_text())["alpha"] == pytest.approx(1.3)   # saved since (and at stop): old values


# -- the conditions are checked again at the swap; one restart at a time ----------------------

def test_reset_refused_when_the_clutch_closed_before_the_swap(cfg, plan, db, tmp_path, learned):
    path = tmp_path / "learned.json"
    _write(path, learned)

    def clutch_closes(service):
        service.diag.clutch_open = lambda: False

    script, state = _tester([RESET], after=clutch_closes)
    run = run_diag(cfg, plan, db, UNTIL_S, script=script, values=OPEN, state_path=path, learned=learned)
    assert state["immediate"] == [bytes.fromhex("71 01 02 01 00")]      # accepted; answered at the swap
    assert state["sent"] == [bytes.fromhex("7f 31 22")]
    assert run.service.diag.restarts == 0
    assert run.service.controller.learned_state().alpha == pytest.approx(1.3)
    assert not list(tmp_path.glob("learned.json.reset-*"))               # the copy kept for it removed
    assert json.loads(path.read_text())["alpha"] == pytest.approx(1.3)


def test_a_second_reset_while_one_is_built_is_busy(cfg, plan, db, learned):
    script, state = _tester([RESET, RESET, SOFT_RESET])
    run = run_diag(cfg, plan, db, UNTIL_S, script=script, values=OPEN, learned=learned)
    busy_rc, busy_er = bytes.fromhex("7f 31 21"), bytes.fromhex("7f 11 21")
    assert state["immediate"] == [bytes.fromhex("71 01 02 01 00"), busy_rc, busy_er]
    assert state["sent"] == [busy_rc, busy_er, bytes.fromhex("71 01 02 01 00")]
    assert run.service.diag.restarts == 1
    assert run.service.controller.learned_state() == LearnedState.nominal(cfg.control)


def test_a_core_built_after_the_stop_began_is_dropped(cfg, plan, db, learned):
    script, state = _tester([RESET], after=lambda service: service.request_stop())
    run = run_diag(cfg, plan, db, UNTIL_S, script=script, values=OPEN, learned=learned)
    assert state["sent"] == []
    assert run.service.diag.restarts == 0
    assert run.service.controller.learned_state().alpha == pytest.approx(1.3)


# -- the shutdown -------------------------------------------------------------------------------

def test_shutdown_saves_the_learned_values_first_even_if_the_diagnostics_fail_to_stop(
        cfg, plan, db, tmp_path, monkeypatch, learned, caplog):
    path = tmp_path / "learned.json"
    seen = {}

    async def failing_stop(self, timeout_s=None):
        seen["saved_before"] = path.exists()
        raise RuntimeError("diagnostics broke")
    monkeypatch.setattr(DiagShell, "stop", failing_stop)
    with caplog.at_level(logging.ERROR, logger="clutchd"):
        run_diag(cfg, plan, db, 0.3, state_path=path, learned=learned)
    assert seen == {"saved_before": True}
    assert json.loads(path.read_text())["alpha"] == pytest.approx(1.3)
    assert "stopping the diagnostics failed" in caplog.text
