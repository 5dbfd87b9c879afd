"""The gain-scheduled LQI law (Eqs. 26-29) in closed loop with the nonlinear plant, and unit
behaviour of LqiController (anti-windup, heading wrap, input checks)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from numpy.typing import ArrayLike

from offboard import metrics
from offboard.controller import LqiController, mixer_limiter
from offboard.design import Design, DesignModel
from offboard.schedule import make_schedule
from offboard.simulate import SimConfig, simulate
from quadmodel import Mixer, VehicleParams, hover_state
from quadmodel import state as S
from trajectories import Helix, Hover, RefSample, SmoothStart
from trajectories.base import make_sample, stack_xyz


def controller(vehicle: VehicleParams, *, integral: bool = True, schedule: str = "continuous",
               feedforward: bool = False, limiter: object = None) -> LqiController:
    d = Design(DesignModel("paper", vehicle), integral=integral)
    return LqiController(d, make_schedule(d, schedule),  # type: ignore[arg-type]
                         limiter or mixer_limiter(Mixer(vehicle)),  # type: ignore[arg-type]
                         feedforward=feedforward)


@dataclass(frozen=True)
class StepUp:
    """Hover at 2 m, then (from t = 0.5 s) a reference 20 m higher: a saturating step."""

    name = "step"

    def sample(self, t_s: ArrayLike) -> RefSample:
        t = np.asarray(t_s, dtype=float)
        z = np.where(t < 0.5, 2.0, 22.0)
        return make_sample(t, stack_xyz(0.0 * t, 0.0 * t, z), 0.0, 0.0, 0.0, 0.0, 0.0)


def no_limit(u: np.ndarray) -> tuple[np.ndarray, bool]:
    return u, False


def always_saturated(u: np.ndarray) -> tuple[np.ndarray, bool]:
    return np.clip(u, -1.0, 1.0), True


# --- closed loop on the nonlinear plant ------------------------------------------------------


@pytest.fixture(scope="module")
def mass_error_runs(vehicle_file: object) -> dict[str, object]:
    """Hover at (0, 0, 2) on a plant 10 % heavier than the design model, 40 s at 200 Hz."""
    vehicle = vehicle_file.vehicle  # type: ignore[attr-defined]
    cfg = SimConfig(duration_s=40.0, control_rate_hz=200.0, mass_scale=1.1)
    hover = Hover((0.0, 0.0, 2.0), yaw_rad=0.5)
    return {law: simulate(controller(vehicle, integral=(law == "lqi")), hover, vehicle, cfg)
            for law in ("lqr", "lqi")}


def test_lqr_keeps_a_steady_offset_under_mass_error(mass_error_runs: dict,
                                                    vehicle: VehicleParams) -> None:
    log = mass_error_runs["lqr"]
    e = metrics.tracking_errors(log.x, log.x_ref)
    # steady state of z: u1 = g - K_z e_z must carry the 10 % extra weight, u1 / 1.1 = g
    k_z = controller(vehicle, integral=False).schedule.gain(0.0)[0, S.Z]
    predicted = -0.1 * vehicle.gravity_m_s2 / k_z  # about -9.8 mm
    assert e[-1, 2] == pytest.approx(predicted, rel=0.03)
    assert np.abs(e[-200:, 2] - predicted).max() < 1e-4  # settled, not passing through
    assert abs(e[-1, 3]) < 1e-6 and np.abs(e[-1, :2]).max() < 1e-6
    assert not log.saturated.any()


def test_lqi_removes_the_mass_error_offset(mass_error_runs: dict, vehicle: VehicleParams) -> None:
    e_lqr = metrics.tracking_errors(mass_error_runs["lqr"].x, mass_error_runs["lqr"].x_ref)
    log = mass_error_runs["lqi"]
    e = metrics.tracking_errors(log.x, log.x_ref)
    assert abs(e[-1, 2]) < 0.01
    assert abs(e[-1, 2]) < abs(e_lqr[-1, 2]) / 10
    assert abs(e[-1, 3]) < 1e-6  # heading held
    # the integrator has taken over the extra weight: -K2 sigma on u1 is 0.1 g
    k2 = controller(vehicle).schedule.gain(0.5)[0, 12:]
    assert -(k2 @ log.sigma[-1]) == pytest.approx(0.1 * vehicle.gravity_m_s2, rel=0.05)
    # it converges: the error shrinks over the run
    n = len(e)
    assert abs(e[-1, 2]) < abs(e[n // 2, 2]) < abs(e[n // 8, 2])


def test_feedforward_beats_paper_mode_on_a_perturbed_plant(vehicle: VehicleParams) -> None:
    cfg = SimConfig(duration_s=20.0, mass_scale=1.1, motor_time_constant_s=0.02)
    traj = SmoothStart(Helix(), 5.0)
    ss = {}
    for ff in (False, True):
        log = simulate(controller(vehicle, feedforward=ff), traj, vehicle, cfg)
        ss[ff] = metrics.ss_error(metrics.tracking_errors(log.x, log.x_ref))
        assert not log.saturated.any()
    for axis in ("x", "y"):
        assert ss[True][axis] < 0.1 * ss[False][axis], (axis, ss)
    assert ss[False]["x"] > 0.05  # paper mode lags the moving reference visibly


def test_continuous_gain_chatters_less_than_discrete(vehicle: VehicleParams) -> None:
    cfg = SimConfig(duration_s=20.0)
    traj = SmoothStart(Helix(), 5.0)
    mixer = Mixer(vehicle)
    chat = {}
    for kind in ("discrete", "continuous"):
        log = simulate(controller(vehicle, schedule=kind), traj, vehicle, cfg)
        chat[kind] = metrics.chattering(log.t_s, log.u_cmd, mixer.input_range())
    assert chat["continuous"]["mean"] < 0.5 * chat["discrete"]["mean"], chat
    # the gain switches act on roll and pitch most
    assert chat["continuous"]["u2"] < 0.1 * chat["discrete"]["u2"]


def test_simulation_log_shapes(vehicle: VehicleParams) -> None:
    cfg = SimConfig(duration_s=0.5, control_rate_hz=100.0)
    log = simulate(controller(vehicle), Hover(), vehicle, cfg)
    n = 51
    assert log.t_s.shape == (n,) and log.t_s[-1] == pytest.approx(0.5)
    assert log.x.shape == log.x_ref.shape == (n, 12)
    assert log.u_cmd.shape == log.u_achieved.shape == log.sigma.shape == (n, 4)
    # starting on a hover reference there is nothing to do
    np.testing.assert_allclose(log.x, log.x_ref, atol=1e-9)
    np.testing.assert_allclose(log.u_achieved, np.tile([9.81, 0, 0, 0], (n, 1)), atol=1e-9)


def test_sim_config_validation() -> None:
    with pytest.raises(ValueError, match="duration_s"):
        SimConfig(duration_s=-1.0)
    with pytest.raises(ValueError, match="mass_scale"):
        SimConfig(mass_scale=0.0)
    with pytest.raises(ValueError, match="whole multiple"):
        SimConfig(control_rate_hz=300.0)


# --- the control law itself ------------------------------------------------------------------


def test_anti_windup_freezes_sigma_while_saturated(vehicle: VehicleParams) -> None:
    ref = Hover((0.0, 0.0, 22.0)).sample(0.0)  # 20 m above the vehicle
    x = hover_state((0.0, 0.0, 2.0))
    c = controller(vehicle, limiter=always_saturated)
    for i in range(50):
        out = c.update(0.01 * i, x.copy(), ref)
        assert out.saturated
        np.testing.assert_array_equal(c.sigma, np.zeros(4))
        np.testing.assert_array_equal(out.sigma, np.zeros(4))
    assert np.all(np.abs(out.u) <= 1.0)  # the limiter's output is what is commanded
    assert out.u_unlimited[0] > 9.81  # while the law asks for climb


def test_anti_windup_in_closed_loop(vehicle: VehicleParams) -> None:
    """A 20 m step saturates the rotors; sigma must not move on any saturated step."""
    cfg = SimConfig(duration_s=6.0)
    log = simulate(controller(vehicle), StepUp(), vehicle, cfg)
    sat = log.saturated
    assert sat.mean() > 0.2  # the climb really saturates
    d_sigma = np.abs(np.diff(log.sigma, axis=0)).max(axis=1)
    assert np.all(d_sigma[sat[1:]] == 0.0)
    assert np.any(d_sigma[~sat[1:]] > 0.0)  # and it does integrate otherwise
    # windup would leave sigma_z near -20 m x the saturated time; it stays small
    assert abs(log.sigma[-1, 2]) < 20.0 * (~sat).sum() / cfg.control_rate_hz
    assert log.x[-1, S.Z] > 15.0  # and the climb is under way


def test_sigma_integrates_when_not_saturated(vehicle: VehicleParams) -> None:
    ref = Hover((1.0, -2.0, 22.0), yaw_rad=0.2).sample(0.0)
    x = hover_state((0.0, 0.0, 2.0), 0.5)
    c = controller(vehicle, limiter=no_limit)
    c.update(1.0, x.copy(), ref)  # the first step only starts the clock
    np.testing.assert_array_equal(c.sigma, np.zeros(4))
    c.update(1.01, x.copy(), ref)
    c.update(1.03, x.copy(), ref)
    np.testing.assert_allclose(c.sigma, 0.03 * np.array([-1.0, 2.0, -20.0, 0.3]), rtol=1e-9)
    # a repeated or backwards time stamp adds nothing
    before = c.sigma.copy()
    c.update(1.03, x.copy(), ref)
    c.update(1.02, x.copy(), ref)
    np.testing.assert_array_equal(c.sigma, before)
    c.reset()
    np.testing.assert_array_equal(c.sigma, np.zeros(4))
    c.update(5.0, x.copy(), ref)  # after a reset the clock starts again
    np.testing.assert_array_equal(c.sigma, np.zeros(4))


def test_integration_resumes_after_saturation(vehicle: VehicleParams) -> None:
    ref = Hover((0.0, 0.0, 3.0)).sample(0.0)
    x = hover_state((0.0, 0.0, 2.0))
    saturate = [False, False, True, True, False]
    state = {"i": 0}

    def limiter(u: np.ndarray) -> tuple[np.ndarray, bool]:
        return u, saturate[state["i"]]

    c = controller(vehicle, limiter=limiter)
    sigmas = []
    for i in range(len(saturate)):
        state["i"] = i
        sigmas.append(c.update(0.1 * i, x.copy(), ref).sigma[2])
    assert sigmas[0] == 0.0
    assert sigmas[1] == pytest.approx(-0.1)
    assert sigmas[2] == sigmas[3] == sigmas[1]  # frozen while saturated
    assert sigmas[4] == pytest.approx(-0.2)


def test_lqr_has_no_integrator(vehicle: VehicleParams) -> None:
    ref = Hover((0.0, 0.0, 3.0)).sample(0.0)
    c = controller(vehicle, integral=False, limiter=no_limit)
    for i in range(5):
        out = c.update(0.1 * i, hover_state((0, 0, 2)), ref)
    np.testing.assert_array_equal(out.sigma, np.zeros(4))
    assert out.u[0] == pytest.approx(9.81 + 100.0 * 1.0, rel=1e-6)  # K_z = 100


@pytest.mark.parametrize(("yaw_ref", "yaw_x"), [(10 * math.pi + 0.1, 0.1),
                                                (0.1, 0.1 - 8 * math.pi),
                                                (-6 * math.pi + 2.0, 2.0)])
def test_heading_error_is_wrapped(vehicle: VehicleParams, yaw_ref: float, yaw_x: float) -> None:
    ref = Hover((0.0, 0.0, 2.0), yaw_rad=yaw_ref).sample(0.0)
    x = hover_state((0.0, 0.0, 2.0), yaw_x)
    c = controller(vehicle, limiter=no_limit)
    for i in range(10):
        out = c.update(0.005 * i, x.copy(), ref)
    np.testing.assert_allclose(out.u, [9.81, 0, 0, 0], atol=1e-8)  # no psi feedback
    assert abs(c.sigma[3]) < 1e-12  # no sigma_psi growth
    np.testing.assert_allclose(c.sigma, np.zeros(4), atol=1e-12)


def test_heading_error_takes_the_short_way(vehicle: VehicleParams) -> None:
    # reference at 3.0 rad, vehicle at -3.0 rad: 0.28 rad ahead across the branch cut
    ref = Hover((0.0, 0.0, 2.0), yaw_rad=3.0).sample(0.0)
    c = controller(vehicle, limiter=no_limit)
    c.update(0.0, hover_state((0, 0, 2), -3.0), ref)
    out = c.update(0.1, hover_state((0, 0, 2), -3.0), ref)
    err = 2 * math.pi - 6.0
    assert out.sigma[3] == pytest.approx(0.1 * err)
    assert out.u[3] < 0  # turn clockwise, back toward 3.0 through pi
    # u was formed before this step's integration, from sigma = 0: pure proportional action
    k_psi = c.schedule.gain(-3.0)[:, S.PSI]
    np.testing.assert_allclose(out.u, np.array([9.81, 0, 0, 0]) - k_psi * err, atol=1e-9)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_state_is_rejected(vehicle: VehicleParams, bad: float) -> None:
    c = controller(vehicle)
    x = hover_state((0, 0, 2))
    x[S.VY] = bad
    with pytest.raises(ValueError, match="finite"):
        c.update(0.0, x, Hover().sample(0.0))
    np.testing.assert_array_equal(c.sigma, np.zeros(4))


def test_schedule_on_validation(vehicle: VehicleParams) -> None:
    d = Design(DesignModel("paper", vehicle))
    with pytest.raises(ValueError, match="schedule_on"):
        LqiController(d, make_schedule(d, "discrete"), no_limit, schedule_on="time")  # type: ignore[arg-type]


def test_schedule_on_reference_uses_reference_heading(vehicle: VehicleParams) -> None:
    d = Design(DesignModel("paper", vehicle))
    c = LqiController(d, make_schedule(d, "discrete"), no_limit, schedule_on="reference")
    out = c.update(0.0, hover_state((0, 0, 2), 0.1), Hover(yaw_rad=2.0).sample(0.0))
    assert out.psi_sched_rad == 2.0
    c2 = controller(vehicle, limiter=no_limit)
    assert c2.update(0.0, hover_state((0, 0, 2), 0.1),
                     Hover(yaw_rad=2.0).sample(0.0)).psi_sched_rad == 0.1


def test_feedforward_reference_is_the_flat_state(vehicle: VehicleParams) -> None:
    traj = Helix()
    ref = traj.sample(3.0)
    c = controller(vehicle, feedforward=True, limiter=no_limit)
    x_ref, u_ss = c.reference(ref)
    assert x_ref[S.THETA] != 0 or x_ref[S.PHI] != 0  # tilted into the turn
    assert u_ss[0] > vehicle.gravity_m_s2  # centripetal load
    np.testing.assert_array_equal(u_ss[1:], 0.0)  # no snap feedforward in the paper model
    out = c.update(0.0, x_ref, ref)  # any 12-sequence
    np.testing.assert_allclose(out.u, u_ss, atol=1e-9)  # on the reference: pure feedforward
    x_pm, u_pm = controller(vehicle, limiter=no_limit).reference(ref)
    np.testing.assert_array_equal(x_pm[3:8], 0.0)  # paper mode: position and heading only
    assert u_pm[0] == vehicle.gravity_m_s2


def test_the_batch_law_is_the_single_vehicle_law() -> None:
    """BatchLqi over N vehicles equals N LqiControllers (with the app's setpoint limits)."""
    import math as _m

    from offboard.app import flight_weights
    from offboard.controller import BatchLqi, LqiController
    from offboard.design import Design, DesignModel
    from offboard.schedule import make_schedule
    from offboard.setpoints import setpoint_limits
    from quadmodel import default_vehicle
    from trajectories import Helix

    vf = default_vehicle()
    design = Design(DesignModel("attitude", vf.design_vehicle, vf.inner_loop),
                    flight_weights("attitude"), integral=True)
    rng = np.random.default_rng(3)
    n, tilt = 5, _m.radians(35.0)
    hover = rng.uniform(0.4, 0.6, n)
    batch = BatchLqi(design, n, hover_thrust=hover, max_tilt_rad=tilt)
    singles = [LqiController(design, make_schedule(design, "continuous"),
                             (lambda h: lambda u: setpoint_limits(u, "attitude", 9.81, h, tilt))(
                                 float(hover[k])), feedforward=True) for k in range(n)]
    helix = Helix()
    for step in range(50):
        t = 0.01 * step
        ref = helix.sample(t)
        x = np.tile(singles[0].reference(ref)[0], (n, 1)) + rng.normal(0.0, 0.4, (n, 12))
        u_b, sat_b, _ = batch.update(t, x, ref)
        for k in range(n):
            out = singles[k].update(t, x[k].copy(), ref)
            np.testing.assert_allclose(u_b[k], out.u, rtol=1e-12, atol=1e-12)
            assert bool(sat_b[k]) == out.saturated
            np.testing.assert_allclose(batch.sigma[k], out.sigma, rtol=1e-12, atol=1e-14)
