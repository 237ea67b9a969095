"""Per-engagement figures from a replay CSV (``chain.engagements_of``), on a hand-made CSV."""

from __future__ import annotations

import math

import pytest

pytest.importorskip("pyarrow")

from clutchd.fleet.chain import engagements_of
from clutchd.replay import CSV_COLUMNS

DT_S = 0.01


def write_csv(path, rows):
    """``rows``: dicts of some columns; the others empty (not known), as the replay writes them."""
    with open(path, "w", encoding="ascii") as f:
        f.write(",".join(CSV_COLUMNS) + "\n")
        for row in rows:
            f.write(",".join("" if row.get(c) is None else repr(row[c]) for c in CSV_COLUMNS) + "\n")


def tick(i, slipping, engagement, alpha=1.0, beta=0.1, l=1.0, torque=50.0, req=48.0, slip_rad_s=20.0):
    return {"t": i * DT_S, "slip_engaged": int(slipping), "engagement": engagement, "slope_gain": alpha,
            "parallel_shift": beta, "torque_constant": l, "periods": 0, "est_clutch_torque": torque,
            "est_clutch_torque_paper": torque + 1.0, "est_clutch_torque_fused": torque - 1.0,
            "clutch_torque_req": req, "eng_speed": 100.0 + slip_rad_s, "mot_speed": 100.0}


def test_two_slip_runs_with_their_energy_tracking_and_learned_values(tmp_path):
    rows = ([tick(i, False, 0) for i in range(5)] + [tick(i, True, 0) for i in range(5, 15)]
            + [tick(15, False, 1, alpha=1.1, beta=0.05, l=0.9)] + [tick(i, False, 1) for i in range(16, 20)]
            + [{**tick(i, True, 1, req=None), "eng_speed": None} for i in range(20, 24)]
            + [tick(24, False, 2, alpha=1.2, beta=0.0, l=0.8)])
    path = tmp_path / "log.csv"
    write_csv(path, rows)
    runs, l_last = engagements_of(path, 1000.0)
    assert len(runs) == 2 and l_last == 0.8
    first, second = runs
    assert first["t_start_s"] == pytest.approx(1000.05) and first["t_end_s"] == pytest.approx(1000.14)
    assert first["duration_s"] == pytest.approx(0.10)
    # the values after the run: the first tick that no longer slips
    assert (first["engagement"], first["alpha"], first["beta_bar"], first["l"]) == (1, 1.1, 0.05, 0.9)
    # E = sum |T (w_e - w_m)| dt = 10 ticks x 50 Nm x 20 rad/s x 0.01 s
    assert first["energy_j"] == pytest.approx(100.0)
    assert first["tracking_rms_nm"] == pytest.approx(2.0)
    assert first["estimator_spread_rms_nm"] == pytest.approx(2.0)
    # where the log lacks the request or the engine speed, those figures are not known (NaN)
    assert second["engagement"] == 2 and math.isnan(second["tracking_rms_nm"]) and math.isnan(second["energy_j"])


def test_a_csv_without_ticks_has_no_engagement(tmp_path):
    path = tmp_path / "empty.csv"
    write_csv(path, [])
    runs, l_last = engagements_of(path, 0.0)
    assert runs == [] and math.isnan(l_last)
