"""Fixtures of the replay tests: synthetic logs of clutchd's bus, a config for the real RAV4 log."""

from __future__ import annotations

from pathlib import Path

import pytest

from logsynth import synth_log
from replay_helpers import RAV4_LOG, REAL, TOYOTA_DBCS


@pytest.fixture(scope="session")
def synth_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("synth")


@pytest.fixture(scope="session")
def two_channel_log(synth_dir) -> Path:
    """8 s of clutchd's bus on can0 with CCU_1, random payloads of the same IDs on can1."""
    path = synth_dir / "two-channel.log"
    synth_log(path, 8.0, noise_channel=True)
    return path


@pytest.fixture(scope="session")
def can0_log(synth_dir) -> Path:
    """The can0 part of ``two_channel_log`` alone."""
    path = synth_dir / "can0.log"
    synth_log(path, 8.0, noise_channel=False)
    return path


@pytest.fixture(scope="session")
def no_ccu1_log(synth_dir) -> Path:
    path = synth_dir / "no-ccu1.log"
    synth_log(path, 8.0, ccu1=False)
    return path


@pytest.fixture(scope="session")
def rav4_config(tmp_path_factory) -> Path:
    """A field config for the RAV4 log, written as a user would (absolute DBC paths here)."""
    if not RAV4_LOG.is_file():
        pytest.skip(f"the real log is not here: {RAV4_LOG} (shared/data/real beside the repo)")
    path = tmp_path_factory.mktemp("rav4") / "rav4.yaml"
    dbcs = "\n".join(f"    - {REAL / name}" for name in TOYOTA_DBCS)
    path.write_text(f"""\
dbc:
  files:
{dbcs}
    - pkg:clutchd.dbc
  strict: false
mapping:
  allow_unmapped: true
  wheel_radius_m: 0.362
  inputs:
    eng_speed: {{signal: ENGINE_RPM.RPM, unit: rpm, required: true, extrapolate: false}}
    eng_torque_nom: {{signal: GAS_PEDAL.ETQREAL, unit: Nm, required: true}}
    wheel_speed: {{signal: "", signals: [WHEEL_SPEEDS.WHEEL_SPEED_FL, WHEEL_SPEEDS.WHEEL_SPEED_FR], unit: km/h}}
    gear: {{signal: GEAR_PACKET.GEAR}}
    mot_speed: {{signal: "", required: false}}
    mot_torque: {{signal: ""}}
    trans_in_speed: {{signal: ""}}
    shift_active: {{signal: ""}}
    piston_pos: {{signal: ""}}
    piston_press: {{signal: ""}}
    oil_temp: {{signal: ""}}
    clutch_torque_req: {{signal: ""}}
    clutch_mode_req: {{signal: ""}}
  frames:
    ENGINE_RPM: {{timeout_s: 0.25}}
    GAS_PEDAL: {{timeout_s: 0.32}}
    WHEEL_SPEEDS: {{timeout_s: 0.12}}
    GEAR_PACKET: {{timeout_s: 10.0}}
""")
    return path
