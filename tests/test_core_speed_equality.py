"""The pure core's plain-float paths equal the numpy code they replaced (tests/legacy/core.py) to
1e-12: the mixer's allocation (all three branches), the flat reference state, the scheduled
gain's feedback (discrete, continuous by rotation, table), the LQR/LQI step and its integrator
over sequences, every trajectory's point() against its sample(), and the simulation loop."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from offboard.controller import LqiController, mixer_limiter
from offboard.design import Design, DesignModel
from offboard.preflight import flight_plan
from offboard.schedule import DiscreteSchedule, RotationSchedule, TableSchedule
from offboard.simulate import SimConfig, simulate
from quadmodel import Mixer, VehicleFile
from quadmodel import state as S
from quadmodel.flatness import reference_point
from quadmodel.plant import Plant
from legacy import core as legacy
from trajectories import (Helix, Hover, Line, Lissajous, RefPoint, Shifted, SmoothStart,
                          SmoothStop, Sysid, Transfer)
from trajectories.file import FileTrajectory

TOL = 1e-12


def assert_close(new: object, old: object, what: str = "") -> None:
    """Equal to 1e-12, relative to the larger of 1 and the reference's magnitude."""
    a, b = np.asarray(new, dtype=float), np.asarray(old, dtype=float)
    assert a.shape == b.shape, (what, a.shape, b.shape)
    scale = max(1.0, float(np.abs(b).max()) if b.size else 1.0)
    np.testing.assert_allclose(a, b, rtol=0.0, atol=TOL * scale, err_msg=what)


def headings(rng: np.random.Generator, n: int) -> list[float]:
    """Random headings plus the awkward ones: near +-pi, 0, 2 pi and large multiples of 2 pi."""
    special = [math.pi, -math.pi, math.nextafter(math.pi, 0.0), math.nextafter(-math.pi, 0.0),
               0.0, -0.0, 1e-17, -1e-17, 2 * math.pi, -2 * math.pi, 40 * math.pi + 0.3,
               -64 * math.pi - 0.2, 1000 * math.pi + math.pi, math.pi / 6, -math.pi / 6]
    return special + rng.uniform(-8 * math.pi, 8 * math.pi, n).tolist()


# --- the mixer (Eqs. 10-13) -----------------------------------------------------------------


def test_allocate_floats_equals_the_numpy_allocation(vehicle: object) -> None:
    mixer = Mixer(vehicle)  # type: ignore[arg-type]
    rng = np.random.default_rng(1)
    g = 9.81
    branches = {"exact": 0, "rp_scaled": 0, "yaw_cut": 0}
    cases = [rng.normal([g, 0, 0, 0], [1.0, 5.0, 5.0, 1.0]) for _ in range(300)]  # mostly fit
    cases += [rng.normal([g, 0, 0, 0], [8.0, 150.0, 150.0, 20.0]) for _ in range(300)]
    cases += [rng.normal([g, 0, 0, 0], [3.0, 10.0, 10.0, 40.0]) for _ in range(300)]
    cases += [np.array([g, 0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.0, 0.0]),
              np.array([-5.0, 0.0, 0.0, 0.0]), np.array([100.0, 0.0, 0.0, 0.0]),
              np.array([g, 0.0, 0.0, 1e-13]), np.array([g, 500.0, -500.0, 0.0])]
    for u in cases:
        f_old, u_old, sat_old = legacy.allocate(mixer, u)
        forces, u_ach, sat = mixer.allocate_floats(u.tolist())
        assert sat == sat_old
        assert_close(forces, f_old, f"forces for {u}")
        assert_close(u_ach, u_old, f"u for {u}")
        out = mixer.allocate(u)
        assert out.saturated == sat_old
        assert_close(out.forces_n, f_old)
        assert_close(out.u_achieved, u_old)
        if not sat_old:
            branches["exact"] += 1
        else:
            f_rp = mixer.inverse[:, 1:3] @ u[1:3]
            branches["rp_scaled" if f_rp.max() - f_rp.min() > mixer.force_max_n
                     else "yaw_cut"] += 1
    assert min(branches.values()) >= 20, branches
    limit = mixer_limiter(mixer)
    for u in cases[::7]:
        u_lim, sat = limit(u.tolist())
        u_old, sat_old = legacy.mixer_limiter(mixer)(u)
        assert sat == sat_old
        assert_close(u_lim, u_old)


# --- the flat reference state and the trim --------------------------------------------------


def test_reference_point_equals_reference_state(vehicle_file: VehicleFile) -> None:
    rng = np.random.default_rng(2)
    for vehicle in (vehicle_file.vehicle, vehicle_file.design_vehicle):
        for psi in headings(rng, 200):
            pos, vel, acc, jerk = (rng.normal(0.0, s, 3) for s in (5.0, 2.0, 3.0, 4.0))
            rate = float(rng.normal(0.0, 1.0))
            x_old, u1_old = legacy.reference_state(pos, vel, acc, jerk, psi, rate, vehicle)
            x_new, u1_new = reference_point(pos.tolist(), vel.tolist(), acc.tolist(),
                                            jerk.tolist(), psi, rate, vehicle)
            assert isinstance(u1_new, float) and all(type(v) is float for v in x_new)
            assert_close(x_new, x_old, f"x_ref at psi {psi}")
            assert_close(u1_new, u1_old)


def test_trim_input_floats_equals_the_numpy_trim(vehicle_file: VehicleFile) -> None:
    rng = np.random.default_rng(3)
    for kind in ("paper", "attitude", "rates"):
        model = DesignModel(kind, vehicle_file.design_vehicle, vehicle_file.inner_loop)
        for _ in range(50):
            x = rng.normal(0.0, 1.0, 12)
            u1 = float(rng.uniform(5.0, 15.0))
            old = legacy.trim_input(model, x, u1)
            assert_close(model.trim_input_floats(x.tolist(), u1), old, kind)
            assert_close(model.trim_input(x, u1), old, kind)


# --- the scheduled gain's feedback (Eqs. 23, 25, 28) ----------------------------------------


@pytest.fixture(scope="module")
def designs(vehicle_file: VehicleFile) -> dict[str, Design]:
    paper = DesignModel("paper", vehicle_file.vehicle)
    attitude = DesignModel("attitude", vehicle_file.design_vehicle, vehicle_file.inner_loop)
    return {"lqi": Design(paper, integral=True), "lqr": Design(paper, integral=False),
            "attitude_lqi": Design(attitude, integral=True)}


@pytest.fixture(scope="module")
def schedules(designs: dict[str, Design]) -> dict[tuple[str, str], object]:
    out: dict[tuple[str, str], object] = {}
    for law in ("lqi", "lqr"):
        out[(law, "rotation")] = RotationSchedule(designs[law])
        out[(law, "discrete")] = DiscreteSchedule(designs[law])
        out[(law, "table")] = TableSchedule(designs[law], n_points=24)
    out[("attitude_lqi", "rotation")] = RotationSchedule(designs["attitude_lqi"])
    return out


def test_feedback_equals_the_numpy_gain_product(schedules: dict) -> None:
    rng = np.random.default_rng(4)
    for (law, kind), sched in schedules.items():
        for psi in headings(rng, 100):
            e = rng.normal(0.0, 1.0, 16)
            if law == "lqr":
                e[12:] = 0.0
            if kind == "rotation":
                k_old = legacy.rotation_gain(sched.k0, psi)
                assert_close(sched.gain(psi), k_old, f"{law} gain at {psi}")
            elif kind == "discrete":
                assert sched.sector(psi) == legacy.discrete_sector(psi), psi
                k_old = sched.gains[legacy.discrete_sector(psi)]
            else:
                k_old = sched.gain(psi)
            old = k_old @ e[:k_old.shape[1]]
            terms = float((np.abs(k_old) @ np.abs(e[:k_old.shape[1]])).max())
            np.testing.assert_allclose(sched.feedback(psi, e.tolist()), old, rtol=0.0,
                                       atol=TOL * max(1.0, terms), err_msg=f"{law} {kind} {psi}")


# --- the control step and its integrator (Eqs. 26-29) ---------------------------------------


def tilt_clip(u: list[float]) -> tuple[list[float], bool]:
    lim = [float(u[0]), min(max(float(u[1]), -0.3), 0.3), min(max(float(u[2]), -0.3), 0.3),
           float(u[3])]
    return lim, lim != [float(v) for v in u]


CASES = [(law, kind, ff, on) for law in ("lqi", "lqr") for kind in ("rotation", "discrete",
                                                                     "table")
         for ff in (False, True) for on in ("state", "reference")]
CASES += [("attitude_lqi", "rotation", True, "state")]


@pytest.mark.parametrize(("law", "kind", "feedforward", "schedule_on"), CASES)
def test_controller_step_equals_the_numpy_step(designs: dict, schedules: dict, vehicle: object,
                                               law: str, kind: str, feedforward: bool,
                                               schedule_on: str) -> None:
    design, sched = designs[law], schedules[(law, kind)]
    mixer = Mixer(design.model.vehicle)
    gain = (lambda psi: legacy.rotation_gain(sched.k0, psi)) if kind == "rotation" else sched.gain
    attitude = design.model.kind == "attitude"  # u2, u3 are tilt setpoints: clip them
    new = LqiController(design, sched, tilt_clip if attitude else mixer_limiter(mixer),
                        feedforward=feedforward, schedule_on=schedule_on)
    old = legacy.LqiController(design, gain,
                               tilt_clip if attitude else legacy.mixer_limiter(mixer),
                               feedforward=feedforward, schedule_on=schedule_on)
    rng = np.random.default_rng(CASES.index((law, kind, feedforward, schedule_on)))
    traj = Shifted(Lissajous(yaw_rate_rad_s=0.7), yaw_offset_rad=float(rng.uniform(-40, 40)))
    n_sat = n_free = 0
    t = 0.0
    for step in range(160):
        if step == 80:  # a reset restarts the clock and the integrator in both
            new.reset()
            old.reset()
        t += float(rng.choice([0.005, 0.01, 0.0, -0.003]))  # repeated and backward stamps too
        ref = traj.sample(t)
        x_ref_old, _ = old.reference(ref)
        # small errors fit the rotors (or the tilt limit); large ones saturate
        spread = (0.002 if attitude else 0.02) if step % 3 else 0.6
        x = x_ref_old + rng.normal(0.0, spread, 12)
        x[S.PSI] += float(rng.choice([0.0, 2 * math.pi, -6 * math.pi, 3.1]))
        u_lim, u, sat, x_ref, sigma, psi_sched = old.update(t, x.copy(), ref)
        form = step % 3
        x_in = x if form == 0 else x.tolist() if form == 1 else tuple(x.tolist())
        out = new.update(t, x_in, ref if step % 2 else traj.point(t))
        assert out.saturated == sat
        assert isinstance(out.saturated, bool) and type(out.psi_sched_rad) is float
        for field, value in zip(("u", "u_unlimited", "x_ref", "sigma"), (u_lim, u, x_ref, sigma)):
            got = getattr(out, field)
            assert type(got) is tuple and all(type(v) is float for v in got), field
            assert_close(got, value, f"{field} at step {step}")
        assert out.psi_sched_rad == psi_sched
        assert_close(new.sigma, old.sigma)
        n_sat += sat
        n_free += not sat
    assert n_sat >= 10 and n_free >= 10, (n_sat, n_free)
    if design.integral:
        assert np.abs(old.sigma).max() > 0.0  # the integrator really ran
    x_ref_new, u_ss_new = new.reference(traj.point(1.3))
    x_ref_old, u_ss_old = old.reference(traj.sample(1.3))
    assert_close(x_ref_new, x_ref_old)
    assert_close(u_ss_new, u_ss_old)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_state_names_the_state(designs: dict, schedules: dict, bad: float) -> None:
    c = LqiController(designs["lqi"], schedules[("lqi", "rotation")], lambda u: (u, False))
    x = [0.0] * 12
    x[S.THETA] = bad
    with pytest.raises(ValueError, match=r"state must be finite.*theta"):
        c.update(0.0, tuple(x), Hover().point(0.0))
    with pytest.raises(ValueError, match="12 values"):
        c.update(0.0, x[:11], Hover().point(0.0))
    assert c.sigma == [0.0] * 4


# --- trajectories: point(t) equals sample(t) ------------------------------------------------


def _file_trajectory(tmp_path: Path) -> FileTrajectory:
    t = np.linspace(0.0, 6.0, 13)
    rows = ["t,x,y,z,yaw"] + [f"{ti},{math.sin(ti)},{ti * 0.3},{2 + math.cos(ti)},{0.2 * ti}"
                              for ti in t]
    path = tmp_path / "ref.csv"
    path.write_text("\n".join(rows) + "\n", "utf-8")
    return FileTrajectory.load(path)


def test_point_equals_sample_for_every_trajectory(tmp_path: Path) -> None:
    helix = Helix(radius_m=2.0, omega_rad_s=-0.7, phase_rad=0.9, yaw_rate_rad_s=0.25)
    plan = flight_plan(Lissajous(), origin_enu_m=np.array([1.0, -2.0, 0.0]), yaw0_rad=2.5,
                       t0_s=1.0, takeoff_alt_m=2.0, takeoff_speed_m_s=1.0, duration_s=12.0,
                       ramp_s=3.0, hold_s=2.0)
    trajectories = [Helix(), helix, Lissajous(), Lissajous(phase_rad=0.4, yaw0_rad=-7.0),
                    Hover(), Hover((1.0, 2.0, 3.0), 40.0), Line(), Line((1, 2, 3), (-4, 0, 5), 2.0, 1.0),
                    SmoothStart(Helix(), 5.0), SmoothStart(Lissajous(), 2.0),
                    SmoothStop(Helix(), 8.0, 3.0), SmoothStop(SmoothStart(Lissajous(), 2.0), 6.0),
                    Transfer((0.0, 0.0, 0.0), (1.0, -2.0, 3.0), 0.1, -2.0, 4.0),
                    Shifted(Helix(), (1.0, 2.0, 3.0), 2.0, 0.5), Sysid(),
                    Sysid(drag_m=0.0), _file_trajectory(tmp_path), plan]
    times = np.concatenate([np.linspace(-3.0, 140.0, 1431), [0.0, 2.5, 3.0, 5.0, 8.0, 1e4]])
    for traj in trajectories:
        batch = traj.sample(times)
        for i, t in enumerate(times.tolist()):
            p = traj.point(t)
            assert isinstance(p, RefPoint) and p.t_s == t
            assert all(type(v) is float for v in (p.yaw_rad, p.yaw_rate_rad_s))
            for got, rows in zip(p[1:], (batch.pos_enu_m, batch.vel_enu_m_s, batch.acc_enu_m_s2,
                                         batch.jerk_enu_m_s3, batch.yaw_rad, batch.yaw_rate_rad_s)):
                assert_close(got, rows[i], f"{type(traj).__name__} at t {t}")
            if i % 50 == 0 and not hasattr(traj, "takeoff"):  # the scalar sample too
                one = traj.sample(t).point()
                assert one.t_s == t
                for got, want in zip(p[1:], one[1:]):
                    assert_close(got, want, f"{type(traj).__name__} scalar at t {t}")
    with pytest.raises(ValueError, match="finite"):
        Helix().point(math.nan)


# --- the simulation loop ----------------------------------------------------------------------


def test_simulate_equals_the_numpy_loop(designs: dict, schedules: dict, vehicle: object) -> None:
    """offboard.simulate on floats against the numpy loop it replaced, with the legacy step."""
    design, sched = designs["lqi"], schedules[("lqi", "rotation")]
    mixer = Mixer(vehicle)  # type: ignore[arg-type]
    traj = SmoothStart(Helix(), 1.0)
    cfg = SimConfig(duration_s=3.0, mass_scale=1.1, motor_time_constant_s=0.02)
    log = simulate(LqiController(design, sched, mixer_limiter(mixer)), traj,
                   vehicle, cfg)  # type: ignore[arg-type]
    old = legacy.LqiController(design, lambda psi: legacy.rotation_gain(sched.k0, psi),
                               legacy.mixer_limiter(mixer))
    from offboard.simulate import plant_params
    from quadmodel.dynamics import hover_state
    n = len(log.t_s)
    refs = traj.sample(log.t_s)
    plant = Plant(plant_params(vehicle, cfg), hover_state(refs.pos_enu_m[0],  # type: ignore[arg-type]
                                                          float(refs.yaw_rad[0])),
                  cfg.disturbance, mixer)
    for i in range(n):
        np.testing.assert_allclose(log.x[i], plant.x, rtol=0.0, atol=1e-9)
        _, u, sat, x_ref, sigma, _ = old.update(float(log.t_s[i]), plant.x.copy(), refs.at(i))
        np.testing.assert_allclose(log.u_cmd[i], u, rtol=0.0, atol=1e-9)
        np.testing.assert_allclose(log.x_ref[i], x_ref, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(log.sigma[i], sigma, rtol=0.0, atol=1e-12)
        plant.command(u)
        assert bool(log.saturated[i]) == plant.saturated
        u_sum = np.zeros(4)
        for _ in range(5):
            plant.step(1e-3)
            u_sum += plant.u_achieved
        np.testing.assert_allclose(log.u_achieved[i], u_sum / 5, rtol=0.0, atol=1e-9)
