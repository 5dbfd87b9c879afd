"""The mock autopilot's flight physics: plant with ground contact, PX4-like loops, land detector.

Pure (no MAVLink): FlightCore is stepped at 1 kHz of simulated time.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import quadmodel
from mock_autopilot.flight import (AttitudeTarget, ControlRequest, FlightCore, FlightGains,
                                   FlightState, Idle, PositionTarget, hold_target,
                                   hover_thrust_norm, land_target, mock_plant_params,
                                   takeoff_target, yaw_of)
from mock_autopilot.inner_loops import AttitudeControl, Quat, RateControl
from quadmodel import Disturbance, Plant, derivative, frames, hover_input, hover_state
from quadmodel import state as S
from quadmodel.dynamics import model_rates
from quadmodel.integrate import rk4_step, rk4_step_rigid

DT = 1e-3
MIS_TAKEOFF_ALT_M = 2.5
LEVEL = np.array([1.0, 0.0, 0.0, 0.0])


def vehicle_params(name: str = "default", mass_scale: float = 1.0) -> quadmodel.VehicleParams:
    return mock_plant_params(quadmodel.bundled_vehicle(name).vehicle, mass_scale=mass_scale)


def make_core(name: str = "default", mass_scale: float = 1.0,
              wind_enu_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0), seed: int = 0,
              sensor_noise: bool = False,
              home_pos_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> FlightCore:
    """A core whose gains assume the nominal vehicle: a scaled mass is a model error."""
    nominal = quadmodel.bundled_vehicle(name).vehicle
    gains = FlightGains(mpc_thr_hover=hover_thrust_norm(nominal))
    return FlightCore(vehicle_params(name, mass_scale), gains,
                      Disturbance(wind_enu_m_s=wind_enu_m_s), np.random.default_rng(seed),
                      home_pos_ned_m=home_pos_ned_m, sensor_noise=sensor_noise)


def q_ned(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """FRD -> NED quaternion of NED/FRD ZYX Euler angles (through quadmodel.frames)."""
    return frames.quat_ned_frd_from_euler_enu(roll_rad, -pitch_rad,
                                              float(frames.yaw_ned_to_enu(yaw_rad)))


def q_tuple(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Quat:
    w, x, y, z = q_ned(roll_rad, pitch_rad, yaw_rad).tolist()
    return (w, x, y, z)


def euler_ned(q: np.ndarray) -> tuple[float, float, float]:
    """NED/FRD ZYX (roll, pitch, yaw) of a quaternion FRD -> NED."""
    return frames.euler_from_rot(frames.rot_from_quat(q))


def run(core: FlightCore, request: ControlRequest, seconds: float,
        every_s: float = 0.01) -> list[FlightState]:
    """Step ``seconds`` under ``request``; the states every ``every_s``."""
    states = []
    every = max(1, round(every_s / DT))
    for k in range(round(seconds / DT)):
        core.step(DT, request)
        if (k + 1) % every == 0:
            states.append(core.state)
    return states


def assert_finite(state: FlightState) -> None:
    for f in dataclasses.fields(state):
        if f.name == "estimate":  # the estimator's whole output: its vectors are the fields
            continue
        v = np.asarray(getattr(state, f.name), dtype=float)
        if f.name != "height_agl_m":
            assert np.all(np.isfinite(v)), (f.name, v)


def take_off(core: FlightCore, settle_s: float = 12.0) -> None:
    run(core, takeoff_target(core.state, MIS_TAKEOFF_ALT_M, core.gains), settle_s, 0.1)


# --- quadmodel: the fused RK4 and the ground plane -------------------------------------------


def test_fused_rk4_matches_the_generic_rk4(vehicle: quadmodel.VehicleParams) -> None:
    rng = np.random.default_rng(3)
    force, wind = (0.02, -0.01, 0.03), (1.0, -2.0, 0.5)
    rates = model_rates(vehicle, force, wind)
    for _ in range(20):
        x = rng.normal(size=12) * [5, 5, 5, 2, 2, 2, 0.5, 0.5, 3, 2, 2, 2]
        u = hover_input(vehicle) + rng.normal(size=4) * [2, 20, 20, 2]
        wr = float(rng.normal() * 50)
        ref = rk4_step(lambda s: derivative(s, u, wr, vehicle, force, wind), x, 1e-3)
        fused = rk4_step_rigid(rates, x.tolist(), (*u.tolist(), wr), 1e-3)
        np.testing.assert_allclose(fused, ref, rtol=1e-13, atol=1e-13)


def test_ground_plane_stops_a_fall_and_the_body_rests(vehicle: quadmodel.VehicleParams) -> None:
    plant = Plant(vehicle, hover_state((1.0, 2.0, 1.0)), ground_z_enu_m=0.0)
    plant.command((0.0, 0.0, 0.0, 0.0))
    zs = []
    for _ in range(2000):
        plant.step(DT)
        zs.append(plant.x[S.Z])
    assert min(zs) == 0.0  # reached, never passed
    assert plant.ground_contact
    np.testing.assert_array_equal(plant.x[S.VEL], 0.0)
    np.testing.assert_array_equal(plant.x[S.RATES], 0.0)
    np.testing.assert_allclose(plant.x[S.POS], (1.0, 2.0, 0.0), atol=1e-12)
    rest = plant.x.copy()
    for _ in range(1000):
        plant.step(DT)
    np.testing.assert_array_equal(plant.x, rest)  # no jitter, no drift
    assert plant.accel_enu_m_s2 == (0.0, 0.0, 0.0)


def test_resting_body_levels_and_lifts_off_with_enough_thrust(
        vehicle: quadmodel.VehicleParams) -> None:
    x0 = hover_state((0.0, 0.0, 0.0), 0.7)
    x0[S.PHI], x0[S.THETA] = 0.2, -0.1
    plant = Plant(vehicle, x0, ground_z_enu_m=0.0)
    g = vehicle.gravity_m_s2
    plant.command((0.5 * g, 3.0, -3.0, 0.0))  # below weight, with torques: stays put
    for _ in range(500):
        plant.step(DT)
    assert plant.ground_contact and plant.x[S.Z] == 0.0
    assert abs(plant.x[S.PHI]) < 1e-3 and abs(plant.x[S.THETA]) < 1e-3  # levelled
    assert plant.x[S.PSI] == pytest.approx(0.7, abs=1e-3)
    plant.command((1.2 * g, 0.0, 0.0, 0.0))
    for _ in range(500):
        plant.step(DT)
    assert not plant.ground_contact
    assert plant.x[S.Z] == pytest.approx(0.5 * 0.2 * g * 0.5**2, rel=0.05)


def test_plant_rejects_a_start_below_the_ground(vehicle: quadmodel.VehicleParams) -> None:
    with pytest.raises(ValueError, match="below the ground"):
        Plant(vehicle, hover_state((0.0, 0.0, -0.5)), ground_z_enu_m=0.0)


def test_plant_rejects_non_finite_commands(vehicle: quadmodel.VehicleParams) -> None:
    plant = Plant(vehicle, hover_state((0.0, 0.0, 2.0)))
    with pytest.raises(ValueError, match="u_cmd"):
        plant.command((math.nan, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="u_cmd"):
        plant.command(np.zeros(3))


# --- inner loops -----------------------------------------------------------------------------


def test_attitude_control_is_a_p_on_the_attitude_error() -> None:
    att = AttitudeControl((6.5, 6.0, 2.8), 0.4, (3.8, 3.8, 3.5))
    level = (1.0, 0.0, 0.0, 0.0)
    assert att.update(level, level, math.nan) == (0.0, 0.0, 0.0)
    e = 0.02
    for axis, gain in enumerate((6.5, 6.0, 2.8)):
        angles = [0.0, 0.0, 0.0]
        angles[axis] = e
        rate = att.update(level, q_tuple(*angles), math.nan)
        assert rate[axis] == pytest.approx(gain * e, rel=0.01)  # yaw weight compensated
        assert max(abs(r) for k, r in enumerate(rate) if k != axis) < 1e-3 * gain * e
    # large errors saturate at the rate limits; an upside-down setpoint stays finite
    assert att.update(level, q_tuple(1.5, 0.0, 0.0), math.nan)[0] == 3.8
    flipped = att.update(level, q_tuple(math.pi, 0.0, 0.0), math.nan)
    assert all(math.isfinite(r) for r in flipped) and max(map(abs, flipped)) > 1.0
    # the yaw-rate feed-forward is about the earth z axis
    banked = q_tuple(0.5, 0.0, 0.0)
    ff = att.update(banked, banked, 1.0)
    assert ff == pytest.approx((0.0, math.sin(0.5), math.cos(0.5)), abs=1e-9)


def test_rate_control_integrator_limits_and_freezes() -> None:
    rc = RateControl((0.15, 0.15, 0.2), (0.2, 0.2, 0.1), (0.003, 0.003, 0.0), (0.3, 0.3, 0.3))
    zero = (0.0, 0.0, 0.0)
    torque = rc.update(zero, (1.0, -1.0, 0.5), zero, 0.004, landed=False)
    assert torque == pytest.approx((0.15, -0.15, 0.1))  # P only on the first cycle
    for _ in range(5000):
        rc.update(zero, (1.0, -1.0, 0.5), zero, 0.004, landed=False)
    assert rc.integral == pytest.approx([0.3, -0.3, 0.3])  # MC_*R_INT_LIM
    rc.reset_integral()
    rc.update(zero, (1.0, -1.0, 0.5), zero, 0.004, landed=True)
    assert rc.integral == [0.0, 0.0, 0.0]  # frozen while landed
    rc.set_saturation((True, False, False), (False, True, False))
    rc.update(zero, (1.0, -1.0, 0.5), zero, 0.004, landed=False)
    assert rc.integral[0] == 0.0 and rc.integral[1] == 0.0 and rc.integral[2] > 0.0
    assert rc.update(zero, zero, (10.0, 0.0, 0.0), 0.004, False)[0] == pytest.approx(-0.03)


# --- parameters ------------------------------------------------------------------------------


def test_sih_vehicle_file() -> None:
    f = quadmodel.bundled_vehicle("sih_1kg")
    v = f.vehicle
    assert v.mass_kg == 1.0 and v.inertia_kg_m2 == (0.025, 0.025, 0.030)
    assert v.rotor_force_max_n == 5.0 and v.arm_m == 0.2 and v.motor_time_constant_s == 0.05
    w_max = math.sqrt(v.rotor_force_max_n / v.thrust_coeff_n_s2)
    assert w_max == pytest.approx(1000.0)
    # a rotor at full thrust gives SIH_Q_MAX
    assert v.torque_coeff_n_m_s2 * w_max**2 == pytest.approx(0.1)
    assert "SIH" in f.source
    assert hover_thrust_norm(v) == pytest.approx(0.49, abs=0.005)


def test_hover_thrust_and_mock_plant_params() -> None:
    default = quadmodel.default_vehicle().vehicle
    assert hover_thrust_norm(default) == pytest.approx(0.5)
    assert hover_thrust_norm(vehicle_params("default", 1.15)) == pytest.approx(0.575)
    assert vehicle_params("default").motor_time_constant_s == 0.02  # the paper has none
    assert vehicle_params("sih_1kg").motor_time_constant_s == 0.05  # its own
    assert mock_plant_params(default, 0.0).motor_time_constant_s == 0.0
    with pytest.raises(ValueError, match="mass_scale 2.5: .*able to hover"):
        mock_plant_params(default, mass_scale=2.5)
    with pytest.raises(ValueError, match="mass_scale"):
        mock_plant_params(default, mass_scale=math.nan)
    assert make_core("default", 1.15).hover_thrust_norm == pytest.approx(0.575)


def test_gains_are_validated() -> None:
    with pytest.raises(ValueError, match="mc_roll_p"):
        FlightGains(mc_roll_p=-1.0)
    with pytest.raises(ValueError, match="mpc_thr_hover"):
        FlightGains(mpc_thr_hover=math.nan)
    with pytest.raises(ValueError, match="mpc_tiltmax_air_rad"):
        FlightGains(mpc_tiltmax_air_rad=2.0)


# --- on the ground ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["default", "sih_1kg"])
@pytest.mark.parametrize("home", [(0.0, 0.0, 0.0), (3.0, -2.0, -10.0)])
def test_disarmed_on_the_ground_stays_put(name: str, home: tuple[float, float, float]) -> None:
    core = make_core(name, home_pos_ned_m=home)
    first = core.state
    assert first.landed and first.ground_contact and first.height_agl_m == 0.0
    states = run(core, Idle(), 5.0, every_s=0.1)
    g = core.vehicle.gravity_m_s2
    for s in [first, *states]:
        assert_finite(s)
        np.testing.assert_allclose(s.pos_ned_m, home, atol=1e-12)
        np.testing.assert_array_equal(s.vel_ned_m_s, 0.0)
        np.testing.assert_array_equal(s.rates_frd_rad_s, 0.0)
        np.testing.assert_allclose(s.q_ned_frd, LEVEL, atol=1e-12)  # level, facing north
        np.testing.assert_allclose(s.specific_force_frd_m_s2, (0.0, 0.0, -g), atol=1e-12)
        np.testing.assert_array_equal(s.motor_cmd, 0.0)
        assert s.landed and s.ground_contact and s.thrust_norm == 0.0
    assert states[-1].t_s == pytest.approx(5.0)


def test_armed_at_idle_thrust_stays_landed() -> None:
    core = make_core()
    states = run(core, AttitudeTarget(LEVEL, np.zeros(3), 0.0), 3.0, every_s=0.1)
    assert all(s.landed for s in states)
    np.testing.assert_allclose(states[-1].pos_ned_m, 0.0, atol=1e-12)
    # HOLD on the ground neither takes off nor un-lands
    states = run(core, hold_target(core.state, core.gains), 3.0, every_s=0.1)
    assert all(s.landed and s.pos_ned_m[2] == 0.0 for s in states)


# --- attitude and rates ----------------------------------------------------------------------


@pytest.mark.parametrize("name", ["default", "sih_1kg"])
def test_hover_thrust_with_a_level_target_holds_altitude(name: str) -> None:
    core = make_core(name)
    core.set_pose((0.0, 0.0, -2.0))
    hover = AttitudeTarget(LEVEL, np.zeros(3), core.hover_thrust_norm)
    states = run(core, hover, 5.0)
    z = np.array([s.pos_ned_m[2] for s in states])
    assert np.abs(z + 2.0).max() < 0.01  # measured 0.0 on both vehicles: the exact hover thrust
    assert not any(s.landed for s in states)
    np.testing.assert_allclose(states[-1].motor_cmd, core.hover_thrust_norm, atol=1e-6)
    g = core.vehicle.gravity_m_s2
    np.testing.assert_allclose(states[-1].specific_force_frd_m_s2, (0.0, 0.0, -g), atol=1e-3)
    # 5 % more thrust climbs well beyond that band (1.9 m and 6.1 m): the band is a real test
    core.set_pose((0.0, 0.0, -2.0))
    more = AttitudeTarget(LEVEL, np.zeros(3), core.hover_thrust_norm * 1.05)
    assert run(core, more, 5.0)[-1].pos_ned_m[2] < -2.5


def test_hover_after_takeoff_holds_altitude() -> None:
    core = make_core("default", mass_scale=1.15)
    take_off(core)
    z0 = core.state.pos_ned_m[2]
    states = run(core, AttitudeTarget(LEVEL, np.zeros(3), core.hover_thrust_norm), 5.0)
    assert max(abs(s.pos_ned_m[2] - z0) for s in states) < 0.025  # measured 0.0085 m


@pytest.mark.parametrize("name", ["default", "sih_1kg"])
@pytest.mark.parametrize("axis", ["roll", "pitch"])
def test_attitude_step_is_tracked(name: str, axis: str) -> None:
    core = make_core(name)
    core.set_pose((0.0, 0.0, -30.0))
    step = math.radians(10.0)
    roll, pitch = (step, 0.0) if axis == "roll" else (0.0, -step)
    target = AttitudeTarget(q_ned(roll, pitch, 0.0), np.zeros(3),
                            core.hover_thrust_norm / math.cos(step))
    states = run(core, target, 1.5)
    angles = np.array([euler_ned(s.q_ned_frd) for s in states])
    t = np.array([s.t_s for s in states])
    k = 0 if axis == "roll" else 1
    want = roll if axis == "roll" else pitch
    assert abs(angles[t <= 0.1 + 1e-9, k]).max() < abs(want) * 0.7  # a response, not a jump
    settled = t >= 0.5 - 1e-9
    assert np.abs(angles[settled, k] - want).max() < math.radians(1.0)
    assert np.abs(angles[:, 1 - k]).max() < math.radians(0.5)  # no cross-coupling
    assert np.abs(angles[:, 2]).max() < math.radians(0.5)  # heading kept


def test_attitude_gains_change_the_response() -> None:
    def roll_at(core: FlightCore, t_s: float) -> float:
        core.set_pose((0.0, 0.0, -30.0))
        target = AttitudeTarget(q_ned(math.radians(10.0), 0.0, 0.0), np.zeros(3),
                                core.hover_thrust_norm)
        return euler_ned(run(core, target, t_s)[-1].q_ned_frd)[0]

    core = make_core()
    fast = roll_at(core, 0.2)
    core.gains = dataclasses.replace(core.gains, mc_roll_p=2.0)
    assert roll_at(core, 0.2) < 0.6 * fast


def test_rates_mode_tracks_a_yaw_rate() -> None:
    core = make_core()
    core.set_pose((0.0, 0.0, -30.0))
    rate = 0.5
    states = run(core, AttitudeTarget(None, np.array([0.0, 0.0, rate]), core.hover_thrust_norm),
                 4.0)
    t = np.array([s.t_s for s in states])
    r = np.array([s.rates_frd_rad_s for s in states])
    late = t >= 2.0 - 1e-9
    assert np.abs(r[late, 2] - rate).max() < 0.05
    assert np.abs(r[:, :2]).max() < 1e-3
    # FRD yaw rate > 0 turns clockwise seen from above: NED yaw grows
    yaw = np.unwrap([yaw_of(s.q_ned_frd) for s in states])
    assert yaw[-1] - yaw[late][0] == pytest.approx(rate * (t[-1] - t[late][0]), rel=0.1)


def test_rates_mode_nan_axis_holds_its_rate() -> None:
    core = make_core()
    core.set_pose((0.0, 0.0, -30.0))
    spin = AttitudeTarget(None, np.array([0.0, 0.0, 0.4]), core.hover_thrust_norm)
    run(core, spin, 3.0)
    before = core.state.rates_frd_rad_s[2]
    free = AttitudeTarget(None, np.array([0.0, 0.0, math.nan]), core.hover_thrust_norm)
    after = run(core, free, 0.5)[-1].rates_frd_rad_s[2]
    assert before > 0.35 and after == pytest.approx(before, abs=0.05)


def test_yaw_rate_feed_forward_in_attitude_mode() -> None:
    core = make_core()
    core.set_pose((0.0, 0.0, -30.0))
    # PX4: with an attitude setpoint only the yaw rate is used, as a feed-forward
    target = AttitudeTarget(LEVEL, np.array([2.0, -2.0, 0.3]), core.hover_thrust_norm)
    s = run(core, target, 0.05)[-1]
    assert s.rates_frd_rad_s[2] > 0.02
    assert np.abs(s.rates_frd_rad_s[:2]).max() < 1e-3


@pytest.mark.parametrize("name", ["default", "sih_1kg"])
def test_random_attitude_targets_keep_the_state_finite(name: str) -> None:
    rng = np.random.default_rng(11)
    core = make_core(name, seed=2, sensor_noise=True)
    core.set_pose((0.0, 0.0, -40.0))
    for _ in range(60):
        q = rng.normal(size=4)
        rates = rng.normal(size=3) * 4.0
        if rng.random() < 0.3:
            rates[rng.integers(3)] = math.nan
        thrust = float(rng.uniform(-0.2, 1.2))  # out of range is clipped
        target = AttitudeTarget(None if rng.random() < 0.4 else q, rates, thrust)
        for s in run(core, target, 0.15, every_s=0.05):
            assert_finite(s)
            assert s.pos_ned_m[2] <= 0.0  # never below the ground
            assert np.all((s.motor_cmd >= 0.0) & (s.motor_cmd <= 1.0))
            assert 0.0 <= s.thrust_norm <= 1.0


# --- position control: HOLD, TAKEOFF, LAND ---------------------------------------------------


@pytest.mark.parametrize("name, mass_scale, climb_fraction",
                         # a 15 % heavier plant than the gains' hover thrust climbs slower
                         # until the velocity integrator has caught up (PX4 alike)
                         [("default", 1.0, 0.9), ("sih_1kg", 1.0, 0.9), ("sih_1kg", 1.15, 0.7)])
def test_takeoff_reaches_mis_takeoff_alt_and_holds(name: str, mass_scale: float,
                                                   climb_fraction: float) -> None:
    core = make_core(name, mass_scale)
    assert core.landed
    target = takeoff_target(core.state, MIS_TAKEOFF_ALT_M, core.gains)
    states = run(core, target, 15.0)
    t = np.array([s.t_s for s in states])
    z = np.array([s.pos_ned_m[2] for s in states])
    vz = np.array([s.vel_ned_m_s[2] for s in states])
    assert not states[-1].landed
    assert -vz.min() <= core.gains.mpc_tko_speed_m_s * 1.1  # climbs at MPC_TKO_SPEED
    assert -vz.min() >= core.gains.mpc_tko_speed_m_s * climb_fraction
    # measured (deterministic): overshoot 0.035 m at most, within 0.0008-0.012 m of the
    # altitude from 8 s, and no lateral motion (1e-16 m) in calm air
    assert z.max() >= -MIS_TAKEOFF_ALT_M - 0.1  # little overshoot
    assert np.abs(z[t >= 8.0] + MIS_TAKEOFF_ALT_M).max() < 0.03
    assert max(np.hypot(*s.pos_ned_m[:2]) for s in states) < 0.01


def test_hold_keeps_position_in_wind() -> None:
    # a heavier SIH-like plant than the gains assume, in a 3 m/s wind from the west
    core = make_core("sih_1kg", mass_scale=1.15, wind_enu_m_s=(3.0, 0.0, 0.0))
    take_off(core, 25.0)
    p0 = core.state.pos_ned_m.copy()
    states = run(core, hold_target(core.state, core.gains), 10.0)
    dev = max(np.linalg.norm(s.pos_ned_m - p0) for s in states)
    assert dev < 0.003  # measured 0.0011 m (deterministic)
    roll = euler_ned(states[-1].q_ned_frd)[0]
    # leaning into the wind: drag k v / (m g) with SIH_KDV = 1 N s/m
    v = core.vehicle
    assert roll == pytest.approx(-math.atan(3.0 / (v.mass_kg * v.gravity_m_s2)), abs=0.02)
    core.reset_integrators()
    drift = run(core, hold_target(core.state, core.gains), 2.0)[-1].pos_ned_m
    assert drift[1] - p0[1] > 0.3  # without its integrator the wind pushes it east (1.0 m)


def test_hold_entered_while_moving_stops_smoothly() -> None:
    core = make_core()
    core.set_pose((0.0, 0.0, -5.0), vel_ned_m_s=(2.0, 0.0, 0.0))
    hold = hold_target(core.state, core.gains)
    states = run(core, hold, 10.0)
    x = np.array([s.pos_ned_m[0] for s in states])
    stop = hold.pos_ned_m[0]
    assert stop == pytest.approx(2.0 / core.gains.mpc_xy_p)  # where the P loop comes to rest
    assert x.max() <= stop + 0.3  # it brakes to about there ...
    # ... and holds: measured 0.15 m past the stop, 0.053 m from it and 0.011 m/s at the end
    assert abs(x[-1] - stop) < 0.1 and abs(states[-1].vel_ned_m_s[0]) < 0.03


@pytest.mark.parametrize("name, mass_scale", [("default", 1.0), ("sih_1kg", 1.15)])
def test_land_reaches_the_ground_and_detects_landing(name: str, mass_scale: float) -> None:
    core = make_core(name, mass_scale)
    take_off(core)
    xy0 = core.state.pos_ned_m[:2].copy()
    states = run(core, land_target(core.state, core.gains), 15.0)
    t = np.array([s.t_s for s in states])
    vz = np.array([s.vel_ned_m_s[2] for s in states])
    touchdown = next(s.t_s for s in states if s.ground_contact)
    landed_at = next(s.t_s for s in states if s.landed)
    speed = core.gains.mpc_land_speed_m_s
    height = np.array([-s.pos_ned_m[2] for s in states])
    assert np.mean(vz[(height < 2.0) & (height > 0.5)]) == pytest.approx(speed, abs=0.05)
    assert vz.max() < 1.2 * speed
    assert 0.3 < landed_at - touchdown < 6.0  # the detector's stages take their time
    assert all(not s.landed for s in states if s.t_s < touchdown)
    after = [s for s in states if s.t_s >= landed_at]
    assert all(s.landed and s.pos_ned_m[2] == 0.0 for s in after)
    assert after[-1].thrust_norm == 0.0  # idle once landed
    assert np.linalg.norm(states[-1].pos_ned_m[:2] - xy0) < 0.01  # measured 0 m in calm air
    assert t[-1] == pytest.approx(core.t_s)


@pytest.mark.parametrize("request_kind", ["zero_thrust", "idle"])
def test_no_fall_through_the_ground(request_kind: str) -> None:
    core = make_core("sih_1kg")
    core.set_pose((0.0, 0.0, -2.0))
    request: ControlRequest = (Idle() if request_kind == "idle"
                               else AttitudeTarget(LEVEL, np.zeros(3), 0.0))
    lowest = -math.inf
    for _ in range(4000):
        core.step(DT, request)
        lowest = max(lowest, -core.plant.x_tuple[S.Z])  # depth below the ground (ENU z = 0)
    s = core.state
    assert lowest <= 0.0
    assert s.landed and s.ground_contact and s.pos_ned_m[2] == 0.0
    np.testing.assert_array_equal(s.vel_ned_m_s, 0.0)
    assert_finite(s)


def test_position_target_components() -> None:
    core = make_core()
    core.set_pose((0.0, 0.0, -10.0))
    nan3 = np.full(3, math.nan)
    # velocity in x, position in y and z, heading east
    target = PositionTarget(np.array([math.nan, 1.0, -10.0]), np.array([1.0, math.nan, math.nan]),
                            nan3, math.pi / 2, math.nan)
    s = run(core, target, 10.0)[-1]
    assert s.vel_ned_m_s[0] == pytest.approx(1.0, abs=0.05)
    assert s.pos_ned_m[1] == pytest.approx(1.0, abs=0.05)
    assert s.pos_ned_m[2] == pytest.approx(-10.0, abs=0.05)
    assert yaw_of(s.q_ned_frd) == pytest.approx(math.pi / 2, abs=0.02)
    # acceleration only: NaN positions and velocities leave it to the feed-forward
    accel = PositionTarget(nan3, nan3, np.array([0.0, 0.0, -1.0]), math.nan, math.nan)
    s = run(core, accel, 1.0)[-1]
    assert s.vel_ned_m_s[2] < -0.7  # climbing at about 1 m/s^2


def test_tilt_is_limited_to_mpc_tiltmax_air() -> None:
    core = make_core()
    core.set_pose((0.0, 0.0, -20.0))
    far = PositionTarget(np.array([500.0, 0.0, -20.0]), np.full(3, math.nan),
                         np.full(3, math.nan), 0.0, math.nan)
    tilts = [math.acos(max(-1.0, min(1.0, frames.rot_from_quat(s.q_ned_frd)[2, 2])))
             for s in run(core, far, 4.0)]
    assert max(tilts) <= core.gains.mpc_tiltmax_air_rad + math.radians(3.0)
    assert max(tilts) > math.radians(25.0)


# --- sensors and bad input -------------------------------------------------------------------


def test_sensor_noise_is_seeded_and_absent_when_off() -> None:
    def gyro_trace(seed: int, noise: bool, read_every_s: float) -> np.ndarray:
        core = make_core(seed=seed, sensor_noise=noise)
        core.set_pose((0.0, 0.0, -5.0))
        hover = AttitudeTarget(LEVEL, np.zeros(3), core.hover_thrust_norm)
        states = run(core, hover, 2.0, every_s=read_every_s)
        return np.array([np.r_[s.t_s, s.rates_frd_rad_s, s.specific_force_frd_m_s2]
                         for s in states])

    a, b = gyro_trace(7, True, 0.01), gyro_trace(7, True, 0.01)
    np.testing.assert_array_equal(a, b)
    # the noise of a step does not depend on how often the state is read
    sparse = gyro_trace(7, True, 0.1)
    np.testing.assert_array_equal(sparse, a[9::10])
    assert not np.array_equal(a, gyro_trace(8, True, 0.01))
    off = gyro_trace(7, False, 0.01)
    np.testing.assert_allclose(off[:, 1:4], 0.0, atol=1e-9)  # level hover: truth is zero
    assert 0.001 < np.std(a[:, 1:4]) < 0.01
    assert 0.01 < np.std(a[:, 4:6]) < 0.1
    assert np.mean(a[:, 6]) == pytest.approx(-9.81, abs=0.01)


def test_bad_requests_are_rejected_by_name() -> None:
    core = make_core()
    with pytest.raises(ValueError, match="dt_s"):
        core.step(math.nan, Idle())
    with pytest.raises(ValueError, match="dt_s"):
        core.step(0.0, Idle())
    with pytest.raises(TypeError, match="request"):
        core.step(DT, "hover")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="thrust_norm"):
        core.step(DT, AttitudeTarget(LEVEL, np.zeros(3), math.nan))
    with pytest.raises(ValueError, match="q_ned_frd"):
        core.step(DT, AttitudeTarget(np.zeros(4), np.zeros(3), 0.5))
    with pytest.raises(ValueError, match="pos_ned_m"):
        core.step(DT, PositionTarget(np.array([math.inf, 0, 0]), np.zeros(3), np.zeros(3),
                                     0.0, math.nan))
    with pytest.raises(ValueError, match="below the ground"):
        core.set_pose((0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="takeoff altitude"):
        takeoff_target(core.state, -1.0)
    assert_finite(core.state)  # nothing was integrated


def test_long_steps_are_split_into_plant_steps() -> None:
    a, b = make_core(), make_core()
    a.set_pose((0.0, 0.0, -3.0))
    b.set_pose((0.0, 0.0, -3.0))
    target = AttitudeTarget(q_ned(0.1, 0.0, 0.0), np.zeros(3), 0.55)
    for _ in range(100):
        a.step(10 * DT, target)
    run(b, target, 1.0)
    assert a.t_s == pytest.approx(b.t_s)
    np.testing.assert_allclose(a.state.pos_ned_m, b.state.pos_ned_m, atol=1e-9)
