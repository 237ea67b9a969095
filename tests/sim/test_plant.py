"""Plant physics: conservation, inertia ratio, stick-slip, actuator play, heating."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from clutchd.sim.actuator import ActuatorParams
from clutchd.sim.clutch import ClutchPack, ClutchParams, ThermalParams
from clutchd.sim.engine import EngineParams
from clutchd.sim.plant import InitialState, Plant, PlantParams
from clutchd.sim.tables import Table

RPM = math.pi / 30.0


def lossless_params(**initial) -> PlantParams:
    """No engine friction, no drag, no road load: only the torques a test applies."""
    p = PlantParams()
    return replace(
        p,
        engine=replace(p.engine, fmep_a0_bar=0.0, fmep_a1_bar=0.0, fmep_a2_bar=0.0),
        clutch=replace(p.clutch, drag_nm_s_rad=0.0),
        vehicle=replace(p.vehicle, rolling_resistance=0.0, drag_coefficient=0.0),
        initial=InitialState(**initial),
    )


def isolate_engine_and_motor(plant: Plant) -> None:
    """Transmission clutch open: engine and motor are alone (neutral)."""
    plant.tc_capacity_nm = 0.0
    plant.tc_locked = False


def hold_pressure(plant: Plant, p_bar: float, t_s: float = 0.0) -> None:
    """Put the actuator at a settled pressure without waiting for its dynamics."""
    act = plant.actuator
    act.command(t_s, p_bar)
    act.apply_due(t_s + act.params.dead_time_s)
    act.p_actual_bar = act.p_valve_bar


def test_speeds_hold_without_torques():
    plant = Plant(lossless_params(gear=3, vehicle_speed_kph=40.0, engine_running=True, engine_speed_rpm=1200.0))
    w0 = (plant.w_e, plant.w_m, plant.w_c, plant.w_w)
    plant.advance(5000)
    assert plant.t_s == pytest.approx(5.0)
    assert (plant.w_e, plant.w_m, plant.w_c, plant.w_w) == pytest.approx(w0, rel=1e-12, abs=1e-12)
    assert plant.output_torque_nm == pytest.approx(0.0, abs=1e-9)


def test_clutch_torque_step_moves_speeds_by_the_inertia_ratio():
    plant = Plant(lossless_params(engine_running=True, engine_speed_rpm=1500.0))
    isolate_engine_and_motor(plant)
    hold_pressure(plant, 2.0)   # ~23 Nm of capacity, slipping (engine faster)
    w_e0, w_m0 = plant.w_e, plant.w_m
    plant.advance(200)
    d_e, d_m = plant.w_e - w_e0, plant.w_m - w_m0
    torque = plant.clutch_capacity_nm
    assert torque > 10.0
    # J_e dw_e = -T_ec, J_m dw_m = +T_ec over 0.2 s
    assert d_e == pytest.approx(-torque * 0.2 / plant.J_e, rel=1e-9)
    assert d_m == pytest.approx(torque * 0.2 / plant.J_m, rel=1e-9)
    assert d_e / d_m == pytest.approx(-plant.J_m / plant.J_e, rel=1e-9)


def test_slipping_clutch_locks_at_the_momentum_average():
    plant = Plant(lossless_params(engine_running=True, engine_speed_rpm=900.0))
    isolate_engine_and_motor(plant)
    plant.w_m = 800.0 * RPM
    momentum = plant.J_e * plant.w_e + plant.J_m * plant.w_m
    hold_pressure(plant, 1.5)
    plant.advance(2000)
    assert plant.ec_locked
    common = momentum / (plant.J_e + plant.J_m)
    assert plant.w_e == plant.w_m
    assert plant.w_e == pytest.approx(common, rel=1e-12)


def _locked_pair(engine_torque_nm: float, pressure_bar: float) -> tuple[Plant, float]:
    """Engine and motor locked together, TC open, engine torque applied; returns the
    torque the clutch must carry to keep them together."""
    plant = Plant(lossless_params(engine_running=True, engine_speed_rpm=1000.0))
    isolate_engine_and_motor(plant)
    plant.w_m = plant.w_e
    plant.ec_locked = True
    hold_pressure(plant, pressure_bar)
    plant.t_ind_nm = plant.t_ind_req_nm = engine_torque_nm
    plant.advance(1)
    required = engine_torque_nm * plant.J_m / (plant.J_e + plant.J_m)
    return plant, required


def test_locked_clutch_holds_below_capacity():
    plant, required = _locked_pair(60.0, 2.0)
    capacity = plant.clutch_capacity_nm
    assert 0.9 * capacity > required     # 60 Nm * 0.07/0.25 = 16.8 Nm < ~23 Nm
    for _ in range(100):
        plant.advance(10)
        assert plant.ec_locked and plant.w_e == plant.w_m
    assert plant.clutch_torque_nm == pytest.approx(required, rel=1e-9)


def test_locked_clutch_breaks_away_above_capacity_without_chatter():
    plant, required = _locked_pair(120.0, 2.0)
    capacity = plant.clutch_capacity_nm
    assert required > 1.2 * capacity     # 33.6 Nm > ~23 Nm
    assert not plant.ec_locked
    lock_changes, last = 0, plant.ec_locked
    for _ in range(500):
        plant.advance(1)
        lock_changes += plant.ec_locked != last
        last = plant.ec_locked
    assert lock_changes == 0
    # slipping: the clutch carries its capacity (which rises a little as the pack heats),
    # the engine runs away from the motor
    assert plant.clutch_torque_nm == plant.clutch_capacity_nm
    assert plant.clutch_capacity_nm == pytest.approx(capacity, rel=0.02)
    slip = plant.w_e - plant.w_m
    expected = (120.0 - capacity) / plant.J_e * 0.501 - capacity / plant.J_m * 0.501
    assert slip == pytest.approx(expected, rel=0.02)


@pytest.mark.parametrize("oil_degc, width_bar", [(20.0, 0.17), (50.0, 0.12), (80.0, 0.07)])
def test_actuator_settles_half_the_play_off_target(oil_degc, width_bar):
    params = PlantParams(initial=InitialState(engine_running=False))   # no slip, no heat
    plant = Plant(replace(params, thermal=replace(params.thermal, pack_init_degc=oil_degc,
                                                  oil_init_degc=oil_degc, ambient_degc=oil_degc)))
    act = plant.actuator
    assert act.play_bar == pytest.approx(width_bar)
    act.command(0.0, 3.0)
    plant.advance(19)       # within the 20 ms dead time nothing moves
    assert act.p_actual_bar == 0.0
    plant.advance(1 + 60)   # dead time + one lag time constant: 63 % of the way
    assert act.p_actual_bar == pytest.approx((3.0 - width_bar / 2) * (1 - math.exp(-1.0)), rel=0.02)
    plant.advance(1500)
    assert act.p_actual_bar == pytest.approx(3.0 - width_bar / 2, abs=1e-9)      # rising branch
    act.command(plant.t_s, 2.0)
    plant.advance(1500)
    assert act.p_actual_bar == pytest.approx(2.0 + width_bar / 2, abs=1e-9)      # falling branch
    act.command(plant.t_s, 2.0 + width_bar / 4)
    plant.advance(1500)
    assert act.p_actual_bar == pytest.approx(2.0 + width_bar / 2, abs=1e-9)      # inside the play: stays


def test_heating_raises_friction_at_once_and_moves_the_touch_point_down_with_the_oil():
    clutch, thermal = ClutchParams(), ThermalParams(ambient_degc=ThermalParams().oil_init_degc)
    pack = ClutchPack(clutch, thermal)
    kiss0, gain0 = pack.kiss_bar, pack.friction_gain
    pack.heat(20_000.0, 0.01)                      # one idle engagement's worth of heat
    d_theta = 20_000.0 / thermal.pack_heat_capacity_j_k
    assert pack.pack_temp_degc == pytest.approx(thermal.pack_init_degc + d_theta, rel=1e-6)
    # friction follows the plates at once; the touch point waits for the oil
    assert pack.friction_gain == pytest.approx(gain0 * (1 + clutch.friction_gain_per_k * d_theta), rel=1e-3)
    assert pack.friction_gain > gain0
    assert abs(pack.kiss_bar - kiss0) < 1e-3
    # the pack then cools into the oil, which warms: the touch point falls with it
    for _ in range(3000):
        pack.heat(0.0, 0.1)
    d_oil = pack.oil_temp_degc - thermal.oil_init_degc
    assert pack.pack_temp_degc < thermal.pack_init_degc + 0.1 * d_theta
    assert d_oil > 0.5 * 20_000.0 / thermal.oil_heat_capacity_j_k
    assert pack.kiss_bar == pytest.approx(kiss0 + clutch.kiss_per_k_oil_bar * d_oil, rel=1e-6)
    assert pack.kiss_bar < kiss0


def test_slip_heats_the_pack_in_the_plant():
    plant = Plant(lossless_params(engine_running=True, engine_speed_rpm=800.0))
    plant.brake_torque_nm = 3000.0                # vehicle held: the motor side stays at rest
    hold_pressure(plant, 2.5)
    plant.t_ind_nm = plant.t_ind_req_nm = 0.0
    temp0, gain0 = plant.pack.pack_temp_degc, plant.pack.friction_gain
    plant.w_e = 800 * RPM
    for _ in range(50):                           # hold the engine at idle by hand: 0.5 s of slip
        plant.w_e = 800 * RPM
        plant.advance(10)
    energy = plant.slip_energy_j
    assert energy == pytest.approx(plant.clutch_capacity_nm * 800 * RPM * 0.5, rel=0.05)
    assert plant.pack.pack_temp_degc > temp0 + 0.9 * energy / plant.params.thermal.pack_heat_capacity_j_k
    assert plant.pack.friction_gain > gain0


def test_engine_friction_follows_heywood_fmep():
    f0, f1, f2 = EngineParams().friction_coefficients()
    w = 3000 * RPM
    # fmep = 0.97 + 0.15*3 + 0.05*9 = 1.87 bar; T = fmep V_d / (4 pi)
    assert f0 + f1 * w + f2 * w * w == pytest.approx(1.87e5 * 1.6e-3 / (4 * math.pi), rel=1e-9)


def test_table_interpolates_and_clamps():
    t = Table((0.0, 1.0, 3.0), (0.0, 10.0, 30.0))
    assert (t(-1.0), t(0.5), t(2.0), t(9.0)) == (0.0, 5.0, 20.0, 30.0)
    with pytest.raises(ValueError):
        Table((0.0, 0.0), (1.0, 2.0))


def test_current_command_uses_the_true_cpm():
    params = ActuatorParams(command_source="current", cpm_offset_bar=-0.1)
    plant = Plant(replace(PlantParams(), actuator=params))
    # 550 mA -> 4.6 bar on the CPM table, minus the offset
    assert plant.actuator.target_from_frame(99.0, 550.0) == pytest.approx(4.5)


GAP_RAD = 0.00873           # 0.5 deg of lash at the output shaft


def shaft_plant(backlash_rad: float, phi: float) -> Plant:
    """3rd gear at 40 km/h, the shaft twisted by ``phi`` and the input turning faster than the wheel."""
    p = lossless_params(gear=3, vehicle_speed_kph=40.0, engine_running=False)
    plant = Plant(replace(p, vehicle=replace(p.vehicle, backlash_rad=backlash_rad)))
    plant.phi = phi
    plant.w_c = plant.w_m = plant.w_c * 1.05
    return plant


@pytest.mark.parametrize("phi", [0.0, 0.3 * GAP_RAD, -0.49 * GAP_RAD])
def test_backlash_carries_no_torque_inside_the_gap(phi):
    plant = shaft_plant(GAP_RAD, phi)
    assert plant.w_c / plant.ratio - plant.w_w > 1.0      # a damper would carry b_o x this
    plant.advance(1)
    assert plant.output_torque_nm == 0.0


@pytest.mark.parametrize("beyond", [1e-4, 2e-3, -1e-4, -2e-3])
def test_backlash_in_contact_is_the_shaft_without_lash_shifted_by_half_the_gap(beyond):
    side = math.copysign(1.0, beyond)
    lash = shaft_plant(GAP_RAD, side * GAP_RAD / 2 + beyond)
    tight = shaft_plant(0.0, beyond)
    lash.advance(1)
    tight.advance(1)
    assert tight.output_torque_nm != 0.0
    assert lash.output_torque_nm == pytest.approx(tight.output_torque_nm, rel=1e-9)


def test_backlash_is_crossed_freely_then_taken_up():
    """From rest, a motor torque turns motor + input alone through the gap (J_mc dw = T_m, the
    wheel still), then the shaft picks up the load."""
    p = lossless_params(engine_running=False)
    plant = Plant(replace(p, vehicle=replace(p.vehicle, backlash_rad=GAP_RAD)))
    plant.motor_torque_nm = 20.0
    J_mc = plant.J_m + plant.J_c
    steps = 0
    while plant.phi < GAP_RAD / 2:
        w0 = plant.w_m
        plant.advance(1)
        steps += 1
        assert plant.output_torque_nm == 0.0 and plant.w_w == 0.0
        assert J_mc * (plant.w_m - w0) / plant.dt_s == pytest.approx(20.0, rel=1e-9)
    # phi = (a t^2 / 2) / R with a = T_m / J_mc: the gap's half takes sqrt(gap R J_mc / T_m)
    assert steps * plant.dt_s == pytest.approx(math.sqrt(GAP_RAD * plant.ratio * J_mc / 20.0), rel=0.05)
    plant.advance(200)
    assert plant.output_torque_nm > 0.0 and plant.w_w > 0.0


def test_open_transmission_clutch_leaves_the_motor_to_the_clutch_and_itself():
    """Neutral: capacity 0, so J_m dw_m = T_ec + T_m step by step, and the input is left alone."""
    plant = Plant(lossless_params(engine_running=True, engine_speed_rpm=800.0))
    plant.tc_capacity_nm = 0.0
    plant.tc_locked = False
    hold_pressure(plant, 2.0)
    plant.motor_torque_nm = -15.0
    for _ in range(250):        # slipping all along: the engine still well above the motor
        w_m0, w_c0 = plant.w_m, plant.w_c
        plant.advance(1)
        assert plant.trans_clutch_torque_nm == 0.0 and not plant.tc_locked and not plant.ec_locked
        assert plant.J_m * (plant.w_m - w_m0) / plant.dt_s == pytest.approx(
            plant.clutch_torque_nm + plant.motor_torque_nm, rel=1e-9, abs=1e-9)
        assert plant.w_c == w_c0 == 0.0
    assert plant.clutch_torque_nm > 10.0
