"""The field's world in quadmodel: rotor drag and angular damping, the varying wind in the plant,
battery sag and motor faults, the design model's view of the drag, and seeded reproducibility.

Pure: a Plant (or the mock's FlightCore) stepped at 1 kHz of simulated time.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

import quadmodel
from mock_autopilot.estimator import PRESETS
from mock_autopilot.flight import (FlightCore, FlightGains, hold_target, hover_thrust_norm,
                                   mock_plant_params)
from mock_autopilot.scenario import load_scenario
from quadmodel import AeroParams, Disturbance, Plant, frames, hover_state
from quadmodel import state as S
from quadmodel.power import Battery, BatteryParams, MotorFault, PowerParams, cell_ocv_v
from quadmodel.wind import Gust, WindField, WindParams
from quadmodel.world import World, WorldParams

DT = 1e-3


def held_attitude_plant(aero: AeroParams, wind: tuple[float, float, float],
                        euler: tuple[float, float, float]) -> Plant:
    """A plant in the air at a fixed attitude and no rates: with zero torques it keeps it."""
    v = quadmodel.default_vehicle().vehicle
    x0 = hover_state((0.0, 0.0, 50.0), euler[2])
    x0[S.PHI], x0[S.THETA] = euler[0], euler[1]
    return Plant(v, x0, Disturbance(wind_enu_m_s=wind), aero=aero)


def test_terminal_velocity_under_a_held_tilt_matches_the_body_drag_law() -> None:
    # anisotropic body drag, tilted and turned: a world-frame drag would give another velocity
    aero = AeroParams(rotor_drag_n_s_m=(0.30, 0.15, 0.10))
    wind = (1.0, -0.5, 0.2)
    euler = (0.1, 0.2, 0.7)
    plant = held_attitude_plant(aero, wind, euler)
    v = plant.params
    u1 = v.gravity_m_s2 / (math.cos(euler[0]) * math.cos(euler[1]))
    for _ in range(60_000):  # 60 s: the slowest drag mode is m / d_z ~ 5 s
        plant.command((u1, 0.0, 0.0, 0.0))
        plant.advance(DT)
    x = plant.x
    assert np.allclose(x[S.EULER], euler, atol=1e-9) and np.allclose(x[S.RATES], 0.0, atol=1e-9)
    # m v' = m u1 b3 - m g e3 - (Kt + R D R^T)(v - w) = 0  =>  v = w + (Kt + R D R^T)^-1 (...)
    r = frames.rot_enu_from_flu(*euler)
    drag = np.diag(v.trans_drag_n_s_m) + r @ np.diag(aero.rotor_drag_n_s_m) @ r.T
    force = v.mass_kg * (u1 * r[:, 2] - np.array([0.0, 0.0, v.gravity_m_s2]))
    expected = np.asarray(wind) + np.linalg.solve(drag, force)
    assert np.allclose(x[S.VEL], expected, rtol=1e-4, atol=1e-6)
    world_frame = np.asarray(wind) + np.linalg.solve(
        np.diag(np.add(v.trans_drag_n_s_m, aero.rotor_drag_n_s_m)), force)
    assert np.linalg.norm(world_frame - expected) > 0.1  # the test tells the two laws apart


def test_angular_damping_adds_to_the_papers_kr() -> None:
    aero = AeroParams(angular_damping_n_m_s=(4e-3, 0.0, 0.0))
    plant = held_attitude_plant(aero, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    v = plant.params
    x0 = plant.x.copy()
    x0[S.P] = 1.0
    plant.set_state(x0, [v.mass_kg * v.gravity_m_s2 / 4] * 4)
    for _ in range(500):
        plant.command((v.gravity_m_s2, 0.0, 0.0, 0.0))
        plant.advance(DT)
    rate = (v.rot_drag_n_m_s[0] + 4e-3) / v.inertia_kg_m2[0]
    assert plant.x[S.P] == pytest.approx(math.exp(-rate * 0.5), rel=1e-4)


def test_the_paper_model_is_unchanged_without_aero() -> None:
    v = quadmodel.default_vehicle().vehicle
    x = hover_state((0.0, 0.0, 2.0), 0.3)
    x[S.VX], x[S.PHI], x[S.Q] = 1.5, 0.1, 0.2
    u = (10.0, 0.5, -0.2, 0.1)
    wr = 12.0
    plain = quadmodel.dynamics.model_rates(v, wind_enu_m_s=(1.0, 0.0, 0.0))
    with_none = quadmodel.dynamics.model_rates(v, wind_enu_m_s=(1.0, 0.0, 0.0),
                                               aero=AeroParams())
    args = (*x[S.VEL], *x[S.EULER], *x[S.RATES])
    assert plain(*args, (*u, wr)) == with_none(*args, (*u, wr))


def test_design_vehicle_folds_the_drag_into_kt_and_kr() -> None:
    vf = quadmodel.default_vehicle()
    assert vf.aero.active  # the shipped default vehicle has its rotor drag
    d = vf.design_vehicle
    assert d.trans_drag_n_s_m == pytest.approx(np.add(vf.vehicle.trans_drag_n_s_m,
                                                      vf.aero.rotor_drag_n_s_m))
    assert d.rot_drag_n_m_s == pytest.approx(np.add(vf.vehicle.rot_drag_n_m_s,
                                                    vf.aero.angular_damping_n_m_s))
    assert d.trans_drag_n_s_m[0] == d.trans_drag_n_s_m[1]  # the gain rotation stays exact
    assert quadmodel.bundled_vehicle("sih_1kg").design_vehicle == \
        quadmodel.bundled_vehicle("sih_1kg").vehicle  # SIH's drag is already Kt and Kr


def test_the_plant_follows_a_varying_wind() -> None:
    params = WorldParams(wind=WindParams(mean_enu_m_s=(2.0, 0.0, 0.0),
                                         gusts=(Gust(0.5, 1.0, (0.0, 3.0, 0.0)),)))
    plant = held_attitude_plant(AeroParams(), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    world = World(params, plant, np.random.default_rng(0), DT)
    reference = WindField(params.wind, np.random.default_rng(0), DT)
    for _ in range(1000):
        world.step()
        assert plant.wind_enu_m_s == reference.step()
    assert plant.wind_enu_m_s == pytest.approx((2.0, 3.0, 0.0))  # the gust's peak at 1.0 s


def hovering_world(power: PowerParams) -> tuple[Plant, World]:
    v = mock_plant_params(quadmodel.default_vehicle().vehicle)
    plant = Plant(v, hover_state((0.0, 0.0, 5.0)))
    return plant, World(WorldParams(power=power), plant, np.random.default_rng(0), DT)


def test_thrust_at_fixed_throttle_drops_with_the_battery() -> None:
    battery = BatteryParams(cells=3, capacity_mah=80.0, initial_soc=0.9, hover_current_a=4.0,
                            thrust_from_voltage=True)
    plant, world = hovering_world(PowerParams(battery=battery))
    g = plant.params.gravity_m_s2
    volts, thrust = [], []
    for k in range(60_000):
        plant.command((g, 0.0, 0.0, 0.0))  # the same throttle all along
        world.step()
        plant.advance(DT)
        if k % 10_000 == 9_999:
            volts.append(world.battery.voltage_v)
            thrust.append(sum(plant.forces_n))
    assert all(np.diff(volts) < 0) and all(np.diff(thrust) < 0)
    assert thrust[-1] / thrust[0] == pytest.approx((volts[-1] / volts[0]) ** 2, rel=1e-3)
    assert thrust[-1] / thrust[0] < 0.85  # the pack sags from 90 % to nearly empty
    assert world.battery.soc < 0.2
    # the same pack without the coupling: the thrust does not move
    plant2, world2 = hovering_world(PowerParams(battery=BatteryParams(cells=3, capacity_mah=80.0,
                                                                      initial_soc=0.9)))
    for _ in range(20_000):
        plant2.command((g, 0.0, 0.0, 0.0))
        world2.step()
        plant2.advance(DT)
    assert sum(plant2.forces_n) == pytest.approx(plant.params.mass_kg * g)


def test_battery_voltage_model() -> None:
    assert cell_ocv_v(1.0) == 4.2 and cell_ocv_v(0.0) == 3.27 and cell_ocv_v(0.55) == 3.845
    b = Battery(BatteryParams(cells=4, internal_resistance_ohm=0.1, initial_soc=0.5,
                              hover_current_a=10.0), hover_force_n=1.0)
    b.step(1.0, [1.0, 1.0, 1.0, 1.0])  # every rotor at hover: the hover + idle power
    power_w = 10.5 * 4 * 3.8  # their currents at the reference voltage (3.8 V a cell)
    assert b.power_w == pytest.approx(power_w)
    assert b.current_a * b.voltage_v == pytest.approx(power_w)  # current is power over voltage
    # at the charge it was drawn at (half full), before the step's 2.9 mAh
    assert b.voltage_v == pytest.approx(4 * cell_ocv_v(0.5) - b.current_a * 0.1)
    assert b.soc == pytest.approx(0.5 - b.current_a / 3.6 / 1500.0)  # the default 1500 mAh


#: a LiPo pack's specific energy [Wh/kg] and nominal cell voltage [V]: typical figures
LIPO_WH_KG, LIPO_NOMINAL_CELL_V = 150.0, 3.7


def test_the_default_pack_is_the_default_vehicles() -> None:
    """Part of the vehicle's 0.486 kg (about a quarter), calibrated at the voltage it gives at
    hover at half charge, and honest to a 25C rating (under 0.5 V a cell at 25C)."""
    p = BatteryParams()
    vehicle = quadmodel.default_vehicle().vehicle
    pack_kg = p.cells * LIPO_NOMINAL_CELL_V * p.capacity_mah * 1e-3 / LIPO_WH_KG
    assert 0.2 < pack_kg / vehicle.mass_kg < 0.3  # 0.111 kg, 23 %
    hover_n = vehicle.mass_kg * vehicle.gravity_m_s2 / 4.0
    b = Battery(replace(p, initial_soc=0.5), hover_force_n=hover_n)
    b.step(1e-6, [hover_n] * 4)
    assert b.voltage_v / p.cells == pytest.approx(p.ref_cell_v, abs=0.05)  # 3.775 V
    cell_ohm = p.internal_resistance_ohm / p.cells
    assert cell_ohm * 25.0 * p.capacity_mah * 1e-3 < 0.5  # 0.375 V at 37.5 A
    # an hour in the air would be a pack far bigger than the vehicle, a few minutes a racer's
    minutes = 0.8 * p.capacity_mah * 1e-3 / (p.hover_current_a + p.idle_current_a) * 60.0
    assert 10.0 < minutes < 25.0  # 16 min to 20 %


def test_battery_sag_sags_as_its_c_rating_allows() -> None:
    """battery-sag's 80 mAh pack hovers the vehicle on 4 A (50C), so it is rated 60C: its sag at
    60C is well under 0.5 V a cell but not a fraction of what the rating allows (0.24 V; the
    17 mOhm it had sagged 0.08 V there, a cell as good as 0.3 mOhm in a 5000 mAh pack)."""
    p = load_scenario("battery-sag").world.power.battery
    rated_a = 60.0 * p.capacity_mah * 1e-3
    cell_ohm = p.internal_resistance_ohm / p.cells
    assert p.hover_current_a < rated_a
    assert 0.2 < cell_ohm * rated_a < 0.3
    assert 0.01 <= cell_ohm <= 0.1  # tens of milliohms


def test_a_sagging_pack_draws_more_current_for_the_same_thrust() -> None:
    """At a constant thrust the power stays, and the current rises as the voltage falls (the
    current was a function of thrust alone: the power fell with the voltage)."""
    b = Battery(BatteryParams(cells=3, capacity_mah=80.0, initial_soc=0.9, hover_current_a=4.0,
                              internal_resistance_ohm=0.05), hover_force_n=1.0)
    volts, amps, watts = [], [], []
    for k in range(60_000):
        b.step(1e-3, [1.0, 1.0, 1.0, 1.0])
        if k % 10_000 == 9_999:
            volts.append(b.voltage_v)
            amps.append(b.current_a)
            watts.append(b.current_a * b.voltage_v)
    assert all(np.diff(volts) < 0) and all(np.diff(amps) > 0)
    assert volts[-1] < 0.9 * volts[0] and amps[-1] > 1.1 * amps[0]
    assert np.allclose(watts, 4.5 * 3 * 3.8, rtol=1e-9)


def test_a_motor_fault_scales_one_rotor_from_its_time() -> None:
    plant, world = hovering_world(PowerParams(motor_faults=(MotorFault(1.0, 2, 0.7),)))
    g = plant.params.gravity_m_s2
    for k in range(2000):
        plant.command((g, 0.0, 0.0, 0.0))
        world.step()
        plant.advance(DT)
        if k == 990:
            assert np.allclose(plant.forces_n, plant.force_cmd_n)
    f, cmd = plant.forces_n, plant.force_cmd_n
    assert f[1] == pytest.approx(0.7 * cmd[1], rel=1e-3)  # after the 20 ms motor lag settles
    assert np.allclose(np.delete(f, 1), np.delete(cmd, 1))
    assert world.motor_efficiency == (1.0, 0.7, 1.0, 1.0)


@pytest.mark.parametrize("kwargs, match", [
    (dict(cells=0), "power.battery.cells"), (dict(capacity_mah=-1.0), "capacity_mah"),
    (dict(initial_soc=1.5), "initial_soc"), (dict(thrust_from_voltage=1), "thrust_from_voltage"),
    (dict(hover_current_a=math.nan), "hover_current_a")])
def test_battery_params_are_validated(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        BatteryParams(**kwargs)


def test_power_table_errors_name_the_key() -> None:
    with pytest.raises(ValueError, match=r"s.toml \[power\] motor_faults\[0\]: power.motor_faults.efficiency"):
        PowerParams.from_table({"motor_faults": [{"t_s": 1, "motor": 1, "efficiency": 2}]},
                               "s.toml [power]")
    with pytest.raises(ValueError, match=r"unknown field\(s\) cell"):
        PowerParams.from_table({"battery": {"cell": 3}}, "s.toml [power]")
    with pytest.raises(ValueError, match="motor must be 1, 2, 3 or 4"):
        MotorFault(1.0, 5, 0.5)


def core_run(seed: int, seconds: float = 3.0) -> list[tuple[float, ...]]:
    v = quadmodel.default_vehicle()
    gains = FlightGains(mpc_thr_hover=hover_thrust_norm(v.vehicle))
    world = WorldParams(wind=WindParams(mean_enu_m_s=(4.0, 3.0, 0.0), turbulence="moderate"))
    core = FlightCore(mock_plant_params(v.vehicle), gains, Disturbance(),
                      np.random.default_rng(seed), world=world, aero=v.aero,
                      estimator=PRESETS["gps"])
    core.set_pose((0.0, 0.0, -3.0))
    out = []
    target = hold_target(core.state, gains)
    for k in range(int(seconds / DT)):
        core.step(DT, target)
        if k % 100 == 0:
            s = core.state
            out.append((*s.pos_ned_m, *s.q_ned_frd, *core.plant.x_tuple))
    return out


def test_seeded_worlds_are_reproducible() -> None:
    a, b, c = core_run(1), core_run(1), core_run(2)
    assert a == b
    assert a != c
