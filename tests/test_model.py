"""The paper's model: trim (Eqs. 17-19), Jacobians (Eqs. 21-22), mixer (Eqs. 10-13), plant and
flatness."""

from __future__ import annotations

import dataclasses
import math

import control as ct
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from offboard.design import MODEL_KINDS, DesignModel
from quadmodel import (Mixer, Plant, VehicleParams, derivative, f, hover_input,
                       hover_jacobians, hover_numerical_jacobians, hover_state,
                       numerical_jacobians)
from quadmodel import state as S
from quadmodel.flatness import reference_state
from trajectories import Helix, Lissajous, SmoothStart

HEADINGS = (0.0, 0.4, math.pi / 2, 2.0, -2.9, math.pi, 7.5)
prop = settings(deadline=None, max_examples=25, derandomize=True)


def real(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


# --- trim and linearization ------------------------------------------------------------------


@pytest.mark.parametrize("psi", HEADINGS)
@pytest.mark.parametrize("pos", [(0.0, 0.0, 0.0), (3.0, -4.0, 12.0), (-100.0, 50.0, 2.0)])
def test_hover_is_an_equilibrium(vehicle: VehicleParams, psi: float,
                                 pos: tuple[float, float, float]) -> None:
    x_ss = hover_state(pos, psi)
    assert x_ss.shape == (12,)
    np.testing.assert_array_equal(x_ss[S.POS], pos)
    assert x_ss[S.PSI] == psi
    u_ss = hover_input(vehicle)
    np.testing.assert_array_equal(u_ss, [vehicle.gravity_m_s2, 0, 0, 0])
    np.testing.assert_allclose(f(x_ss, u_ss, vehicle), np.zeros(12), atol=1e-12)


def test_off_trim_is_not_an_equilibrium(vehicle: VehicleParams) -> None:
    u = hover_input(vehicle) * 1.01
    assert f(hover_state(), u, vehicle)[S.VZ] == pytest.approx(0.01 * vehicle.gravity_m_s2)


def test_f_rejects_inputs_needing_negative_forces(vehicle: VehicleParams) -> None:
    with pytest.raises(ValueError, match="negative rotor forces"):
        f(hover_state(), [0.1, 50.0, 0.0, 0.0], vehicle)


@pytest.mark.parametrize("psi", HEADINGS)
def test_analytic_jacobians_match_finite_differences(vehicle: VehicleParams, psi: float) -> None:
    a, b = hover_jacobians(vehicle, psi)
    a_num, b_num = hover_numerical_jacobians(vehicle, psi)
    np.testing.assert_allclose(a, a_num, atol=1e-7, rtol=0)
    np.testing.assert_allclose(b, b_num, atol=1e-7, rtol=0)
    # the same through the general entry point, at a hover away from the origin
    a2, b2 = numerical_jacobians(vehicle, hover_state((5.0, -2.0, 9.0), psi),
                                 hover_input(vehicle))
    np.testing.assert_allclose(a, a2, atol=1e-7, rtol=0)
    np.testing.assert_allclose(b, b2, atol=1e-7, rtol=0)


def test_jacobians_with_asymmetric_drag(vehicle: VehicleParams) -> None:
    v = dataclasses.replace(vehicle, trans_drag_n_s_m=(0.05, 0.2, 0.1),
                            rot_drag_n_m_s=(1e-3, 3e-3, 2e-3))
    for psi in (0.3, -2.0):
        a, b = hover_jacobians(v, psi)
        a_num, b_num = hover_numerical_jacobians(v, psi)
        np.testing.assert_allclose(a, a_num, atol=1e-7, rtol=0)
        np.testing.assert_allclose(b, b_num, atol=1e-7, rtol=0)


def test_a_matches_eq_22(vehicle: VehicleParams) -> None:
    psi = 0.7
    a, _ = hover_jacobians(vehicle, psi)
    g, m = vehicle.gravity_m_s2, vehicle.mass_kg
    assert a[S.VX, S.PHI] == pytest.approx(g * math.sin(psi))
    assert a[S.VX, S.THETA] == pytest.approx(g * math.cos(psi))
    assert a[S.VY, S.PHI] == pytest.approx(-g * math.cos(psi))
    assert a[S.VY, S.THETA] == pytest.approx(g * math.sin(psi))
    assert a[S.VZ, S.VZ] == pytest.approx(-vehicle.trans_drag_n_s_m[2] / m)
    assert a[S.R, S.R] == pytest.approx(-vehicle.rot_drag_n_m_s[2] / vehicle.inertia_kg_m2[2])
    assert np.all(a[:, S.POS] == 0)  # nothing depends on position
    assert np.all(a[:, S.PSI] == 0)  # nor on heading, at hover


def test_b_shape_and_structure(vehicle: VehicleParams) -> None:
    _, b = hover_jacobians(vehicle, 1.0)
    assert b.shape == (12, 4)
    expected = np.zeros((12, 4))
    expected[S.VZ, 0] = expected[S.P, 1] = expected[S.Q, 2] = expected[S.R, 3] = 1.0
    np.testing.assert_array_equal(b, expected)


def _ctrb_rank(a: np.ndarray, b: np.ndarray) -> int:
    # Column scaling does not change the rank; it keeps the high powers of A (the inner loops
    # reach |A| ~ 160) from swamping the SVD's tolerance.
    c = ct.ctrb(a, b)
    return int(np.linalg.matrix_rank(c / np.linalg.norm(c, axis=0)))


@pytest.mark.parametrize("kind", MODEL_KINDS)
@pytest.mark.parametrize("psi", (0.0, 0.9, math.pi, -2.2))
def test_controllable(vehicle: VehicleParams, inner_loop: object, kind: str, psi: float) -> None:
    a, b = DesignModel(kind, vehicle, inner_loop).jacobians(psi)  # type: ignore[arg-type]
    assert a.shape == (12, 12) and b.shape == (12, 4)
    assert _ctrb_rank(a, b) == 12
    # PBH test: rank [A - lambda I, B] = 12 at every eigenvalue of A
    for lam in np.linalg.eigvals(a):
        sv = np.linalg.svd(np.hstack([a - lam * np.eye(12), b]), compute_uv=False)
        assert sv[-1] > 1e-3 * sv[0]


def test_ctrb_rank_detects_an_uncontrollable_model(vehicle: VehicleParams) -> None:
    a, b = hover_jacobians(vehicle, 0.0)
    assert _ctrb_rank(a, b[:, :3]) < 12  # without u4 the heading cannot be steered


@pytest.mark.parametrize("kind", ["attitude", "rates"])
def test_inner_loop_design_models(vehicle: VehicleParams, inner_loop: object, kind: str) -> None:
    a, b = DesignModel(kind, vehicle, inner_loop).jacobians(0.0)  # type: ignore[arg-type]
    ka, kr = inner_loop.attitude_p_1_s, inner_loop.rate_bandwidth_rad_s  # type: ignore[attr-defined]
    assert a[S.P, S.P] == -kr[0] and a[S.R, S.R] == -kr[2]
    if kind == "attitude":
        assert a[S.P, S.PHI] == -ka[0] * kr[0]
        assert b[S.Q, 2] == ka[1] * kr[1]
    else:
        assert a[S.P, S.PHI] == 0.0
        assert b[S.Q, 2] == kr[1]
    assert b[S.VZ, 0] == 1.0


def test_design_model_validation(vehicle: VehicleParams) -> None:
    with pytest.raises(ValueError, match="design model"):
        DesignModel("thrust", vehicle)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="inner-loop"):
        DesignModel("attitude", vehicle)


# --- mixer -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mixer(vehicle_file: object) -> Mixer:
    return Mixer(vehicle_file.vehicle)  # type: ignore[attr-defined]


@prop
@given(u=st.tuples(real(0, 20), real(-50, 50), real(-50, 50), real(-5, 5)))
def test_mixer_round_trip(mixer: Mixer, u: tuple[float, ...]) -> None:
    np.testing.assert_allclose(mixer.u_from_forces(mixer.forces_from_u(u)), u,
                               atol=1e-9, rtol=1e-12)


def test_hover_gives_equal_forces(mixer: Mixer, vehicle: VehicleParams) -> None:
    forces = mixer.forces_from_u(hover_input(vehicle))
    np.testing.assert_allclose(forces, np.full(4, vehicle.mass_kg * vehicle.gravity_m_s2 / 4))
    assert mixer.rotor_speed_net(forces) == pytest.approx(0.0, abs=1e-9)


def test_mixer_signs_match_eqs_11_to_13(mixer: Mixer, vehicle: VehicleParams) -> None:
    # rotor 1 front-right, 2 front-left, 3 rear-left, 4 rear-right (FLU)
    ix, iy, iz = vehicle.inertia_kg_m2
    l = vehicle.arm_m
    u = mixer.u_from_forces([0.0, 1.0, 0.0, 0.0])  # front-left only
    assert u[0] == pytest.approx(1 / vehicle.mass_kg)
    assert u[1] == pytest.approx(l / ix)  # rolls right side down: +p (FLU x forward)
    assert u[2] == pytest.approx(-l / iy)  # lifts the nose: -q (FLU y left, +q is nose down)
    assert u[3] == pytest.approx(-vehicle.torque_coeff_n_m_s2 / vehicle.thrust_coeff_n_s2 / iz)


def test_allocate_within_limits_is_exact(mixer: Mixer, vehicle: VehicleParams) -> None:
    u = np.array([vehicle.gravity_m_s2 * 1.2, 5.0, -4.0, 0.3])
    out = mixer.allocate(u)
    assert not out.saturated
    np.testing.assert_allclose(out.u_achieved, u)
    np.testing.assert_allclose(out.forces_n, mixer.forces_from_u(u))
    assert np.all(out.forces_n >= 0) and np.all(out.forces_n <= vehicle.rotor_force_max_n)


@prop
@given(u=st.tuples(real(-10, 40), real(-500, 500), real(-500, 500), real(-50, 50)))
def test_allocate_respects_limits(mixer: Mixer, vehicle: VehicleParams,
                                  u: tuple[float, ...]) -> None:
    out = mixer.allocate(u)
    fmax = vehicle.rotor_force_max_n
    assert np.all(out.forces_n >= 0.0) and np.all(out.forces_n <= fmax)
    np.testing.assert_allclose(out.u_achieved, mixer.matrix @ out.forces_n, rtol=1e-12,
                               atol=1e-12)
    raw = mixer.forces_from_u(u)
    feasible = bool(np.all(raw >= 0) and np.all(raw <= fmax))
    assert out.saturated == (not feasible)
    if feasible:
        np.testing.assert_allclose(out.u_achieved, u)
    assert out.rotor_speed_net_rad_s == pytest.approx(mixer.rotor_speed_net(out.forces_n))


def test_allocate_over_range(mixer: Mixer, vehicle: VehicleParams) -> None:
    u = np.array([40.0, 400.0, -300.0, 30.0])  # far beyond every limit
    out = mixer.allocate(u)
    assert out.saturated
    assert np.all(out.forces_n >= 0) and np.all(out.forces_n <= vehicle.rotor_force_max_n)
    np.testing.assert_allclose(out.u_achieved, mixer.matrix @ out.forces_n)
    assert not np.allclose(out.u_achieved, u)
    # the request keeps its direction in roll and pitch
    assert out.u_achieved[1] > 0 and out.u_achieved[2] < 0


def test_roll_pitch_priority_over_yaw(mixer: Mixer, vehicle: VehicleParams) -> None:
    g = vehicle.gravity_m_s2
    u = np.array([g, 20.0, -10.0, 30.0])  # moderate roll and pitch, a huge yaw
    assert not np.all(mixer.forces_from_u(u) <= vehicle.rotor_force_max_n)  # does not fit
    out = mixer.allocate(u)
    assert out.saturated
    assert out.u_achieved[1] == pytest.approx(u[1], rel=1e-9)  # roll kept
    assert out.u_achieved[2] == pytest.approx(u[2], rel=1e-9)  # pitch kept
    assert out.u_achieved[0] == pytest.approx(u[0], rel=1e-9)  # thrust kept (it fits)
    assert 0.0 < out.u_achieved[3] < u[3]  # yaw reduced, same sign
    # the same with yaw the other way
    out_neg = mixer.allocate(u * [1, 1, 1, -1])
    assert out_neg.u_achieved[1] == pytest.approx(u[1], rel=1e-9)
    assert -u[3] < out_neg.u_achieved[3] < 0.0


def test_roll_pitch_scaled_when_they_alone_do_not_fit(mixer: Mixer, vehicle: VehicleParams) -> None:
    g = vehicle.gravity_m_s2
    u = np.array([g, 400.0, 0.0, 0.0])
    out = mixer.allocate(u)
    assert out.saturated
    assert 0.0 < out.u_achieved[1] < u[1]
    assert out.forces_n.max() - out.forces_n.min() == pytest.approx(vehicle.rotor_force_max_n)


def test_rotor_speed_net_sign(mixer: Mixer, vehicle: VehicleParams) -> None:
    g = vehicle.gravity_m_s2
    assert mixer.allocate([g, 0, 0, 0]).rotor_speed_net_rad_s == pytest.approx(0.0, abs=1e-9)
    # +u4 (counter-clockwise yaw torque) speeds up the clockwise rotors 1 and 3
    assert mixer.allocate([g, 0, 0, 1.0]).rotor_speed_net_rad_s > 0
    assert mixer.allocate([g, 0, 0, -1.0]).rotor_speed_net_rad_s < 0
    # roll or pitch alone speed up one rotor of each spin direction: no net speed
    assert abs(mixer.allocate([g, 1.0, 0, 0]).rotor_speed_net_rad_s) < 1e-9
    assert abs(mixer.allocate([g, 0, -1.0, 0]).rotor_speed_net_rad_s) < 1e-9


def test_input_range(mixer: Mixer, vehicle: VehicleParams) -> None:
    r = mixer.input_range()
    assert r[0] == pytest.approx(4 * vehicle.rotor_force_max_n / vehicle.mass_kg)
    assert np.all(r > 0)


# --- dynamics --------------------------------------------------------------------------------


def test_gyroscopic_term(vehicle: VehicleParams) -> None:
    x = hover_state()
    x[S.P], x[S.Q] = 0.3, -0.4
    u = hover_input(vehicle)
    wr = 120.0
    d0 = derivative(x, u, 0.0, vehicle)
    d1 = derivative(x, u, wr, vehicle)
    ix, iy, _ = vehicle.inertia_kg_m2
    ir = vehicle.rotor_inertia_kg_m2
    assert d1[S.P] - d0[S.P] == pytest.approx(-ir * wr * x[S.Q] / ix, rel=1e-9)  # Eq. 7
    assert d1[S.Q] - d0[S.Q] == pytest.approx(ir * wr * x[S.P] / iy, rel=1e-9)  # Eq. 8
    assert d1[S.R] == d0[S.R]
    np.testing.assert_array_equal(np.delete(d1, [S.P, S.Q]), np.delete(d0, [S.P, S.Q]))


def test_thrust_direction_follows_attitude(vehicle: VehicleParams) -> None:
    g = vehicle.gravity_m_s2
    x = hover_state(psi_rad=math.pi / 2)  # facing north
    x[S.THETA] = 0.1  # nose down
    d = derivative(x, [g, 0, 0, 0], 0.0, vehicle)
    assert d[S.VY] == pytest.approx(g * math.sin(0.1) * math.cos(0.0), rel=1e-9)
    assert abs(d[S.VX]) < 1e-12


def test_disturbance_and_wind(vehicle: VehicleParams) -> None:
    x = hover_state()
    u = hover_input(vehicle)
    d = derivative(x, u, 0.0, vehicle, force_ext_enu_n=(0.1, 0, 0), wind_enu_m_s=(0, 2.0, 0))
    assert d[S.VX] == pytest.approx(0.1 / vehicle.mass_kg)
    assert d[S.VY] == pytest.approx(vehicle.trans_drag_n_s_m[1] * 2.0 / vehicle.mass_kg)


# --- plant -----------------------------------------------------------------------------------


def test_plant_holds_hover(vehicle: VehicleParams) -> None:
    x0 = hover_state((1.0, -2.0, 3.0), 0.8)
    plant = Plant(vehicle, x0)
    u = hover_input(vehicle)
    for _ in range(2000):
        plant.command(u)
        plant.step(1e-3)
    assert not plant.saturated
    assert np.abs(plant.x[S.POS] - x0[S.POS]).max() < 1e-9
    assert np.abs(plant.x - x0).max() < 1e-9


def test_plant_falls_without_thrust(vehicle: VehicleParams) -> None:
    plant = Plant(vehicle, hover_state((0, 0, 10)))
    plant.command([0.0, 0.0, 0.0, 0.0])
    for _ in range(500):
        plant.step(1e-3)
    # free fall with a little drag: z = 10 - g t^2 / 2 at t = 0.5 s
    assert plant.x[S.Z] == pytest.approx(10 - 0.5 * vehicle.gravity_m_s2 * 0.25, abs=1e-3)


def test_motor_lag_time_constant(vehicle: VehicleParams) -> None:
    tau, dt = 0.05, 1e-3
    v = dataclasses.replace(vehicle, motor_time_constant_s=tau)
    plant = Plant(v, hover_state((0, 0, 2)))
    f0 = plant.forces_n.copy()
    u_step = hover_input(v) * 1.3
    plant.command(u_step)
    target = plant.force_cmd_n.copy()
    fractions = []
    for _ in range(int(round(tau / dt))):
        plant.step(dt)
        fractions.append(float(((plant.forces_n - f0) / (target - f0)).mean()))
    assert fractions[0] == pytest.approx(1 - math.exp(-dt / tau), rel=1e-9)
    assert fractions[-1] == pytest.approx(1 - math.exp(-1), abs=2e-3)  # ~63 % at t = tau
    assert np.all(np.diff(fractions) > 0)
    # the achieved thrust lags too
    assert plant.u_achieved[0] == pytest.approx(
        hover_input(v)[0] * (1 + 0.3 * (1 - math.exp(-1))), rel=2e-3)


def test_ideal_rotors_follow_at_once(vehicle: VehicleParams) -> None:
    plant = Plant(vehicle, hover_state((0, 0, 2)))
    plant.command(hover_input(vehicle) * 1.3)
    plant.step(1e-3)
    np.testing.assert_allclose(plant.u_achieved, hover_input(vehicle) * 1.3, atol=1e-12)


def test_heavier_plant_feels_the_design_command(vehicle: VehicleParams) -> None:
    """Forces come from the commanding side's mixer, so a 10 % heavier plant sinks."""
    heavy = vehicle.scaled(mass=1.1)
    plant = Plant(heavy, hover_state((0, 0, 2)), command_mixer=Mixer(vehicle))
    plant.command(hover_input(vehicle))
    plant.step(1e-3)
    g = vehicle.gravity_m_s2
    assert plant.u_achieved[0] == pytest.approx(g / 1.1, rel=1e-12)
    assert plant.x[S.VZ] == pytest.approx((g / 1.1 - g) * 1e-3, rel=1e-3)
    # with its own mixer (the default) the plant would hover on the same command
    own = Plant(heavy, hover_state((0, 0, 2)))
    own.command(hover_input(vehicle))
    own.step(1e-3)
    assert abs(own.x[S.VZ]) < 1e-12


def test_plant_rejects_bad_state(vehicle: VehicleParams) -> None:
    with pytest.raises(ValueError, match="x0"):
        Plant(vehicle, np.zeros(11))
    bad = hover_state()
    bad[3] = math.nan
    with pytest.raises(ValueError, match="x0"):
        Plant(vehicle, bad)


# --- differential flatness -------------------------------------------------------------------

FLAT_TRAJECTORIES = {
    "helix": Helix(),
    "helix_fast_yaw": Helix(radius_m=2.0, omega_rad_s=1.2, climb_rate_m_s=0.5, yaw_rate_rad_s=-0.8),
    "lissajous": Lissajous(),
    "lissajous_fast": Lissajous(time_scale=0.4, yaw_rate_rad_s=0.6),
    "smooth_helix": SmoothStart(Helix(), 5.0),
}
H_T = 1e-4


def _reference(traj: object, t: np.ndarray, v: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    s = traj.sample(t)  # type: ignore[attr-defined]
    return reference_state(s.pos_enu_m, s.vel_enu_m_s, s.acc_enu_m_s2, s.jerk_enu_m_s3,
                           s.yaw_rad, s.yaw_rate_rad_s, v)


@pytest.mark.parametrize("name", sorted(FLAT_TRAJECTORIES))
@settings(deadline=None, max_examples=15, derandomize=True)
@given(t=real(0.5, 60.0), u_rest=st.tuples(real(-5, 5), real(-5, 5), real(-5, 5)))
def test_flat_reference_satisfies_the_dynamics(vehicle: VehicleParams, name: str, t: float,
                                               u_rest: tuple[float, float, float]) -> None:
    traj = FLAT_TRAJECTORIES[name]
    if isinstance(traj, SmoothStart):  # the jerk steps where the ramp ends: no derivative there
        assume(abs(t - traj.ramp_s) > 10 * H_T)
    x_ref, u1 = _reference(traj, np.array([t - H_T, t, t + H_T]), vehicle)
    dxdt = (x_ref[2] - x_ref[0]) / (2 * H_T)
    dxdt[S.PSI] = (x_ref[2, S.PSI] - x_ref[0, S.PSI]) / (2 * H_T)
    model = derivative(x_ref[1], (float(u1[1]), *u_rest), 0.0, vehicle)
    scale = max(1.0, float(np.abs(dxdt[:9]).max()))
    np.testing.assert_allclose(model[:9], dxdt[:9], atol=1e-5 * scale, rtol=0)
    assert u1[1] > 0


def test_flat_reference_at_hover_is_trim(vehicle: VehicleParams) -> None:
    z = np.zeros(3)
    x_ref, u1 = reference_state([1.0, 2.0, 3.0], z, z, z, 0.4, 0.0, vehicle)
    np.testing.assert_allclose(x_ref, hover_state((1.0, 2.0, 3.0), 0.4), atol=1e-15)
    assert float(u1) == pytest.approx(vehicle.gravity_m_s2)


def test_flat_reference_tilts_toward_the_acceleration(vehicle: VehicleParams) -> None:
    z = np.zeros(3)
    # accelerate north while facing north: nose down (theta > 0 in FLU), no roll
    x_ref, u1 = reference_state(z, z, [0.0, 1.0, 0.0], z, math.pi / 2, 0.0, vehicle)
    g = vehicle.gravity_m_s2
    assert x_ref[S.THETA] == pytest.approx(math.atan2(1.0, g))
    assert x_ref[S.PHI] == pytest.approx(0.0, abs=1e-12)
    assert float(u1) == pytest.approx(math.hypot(1.0, g))
