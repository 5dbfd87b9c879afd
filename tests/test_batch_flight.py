"""The batch simulator against the single-vehicle path it vectorizes: the wind, the estimator,
the frames, the predictor and whole dispersed flights (both controllers) agree vehicle by
vehicle; what the batch does not model is refused (its determinism: test_campaign)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from campaign.batch import fly_cases
from campaign.cases import case_config
from campaign.inprocess import fly_case, prepare
from mock_autopilot.batch import BatchFlightCore
from mock_autopilot.estimator import PRESETS, BatchEstimator, Estimator, EstimatorEvent
from mock_autopilot.scenario import Scenario
from offboard.app import flight_weights
from offboard.design import Design, DesignModel
from offboard.predictor import BatchDelayPredictor, DelayPredictor
from quadmodel import default_vehicle, frames
from quadmodel.power import MotorFault, PowerParams
from quadmodel.wind import BatchWindField, Gust, WindField, WindParams
from quadmodel.world import WorldParams

#: three vehicles far from the file and from each other: every dispersion at work
CASES = [
    {"mass_scale": 1.12, "inertia_scale": 0.85, "inner_loop_gain_scale": 0.75,
     "motor_time_constant_s": 0.045, "drag_scale": 1.4, "wind_mean_m_s": 4.0,
     "turbulence_sigma_m_s": 1.2, "estimator_noise_scale": 1.8, "link_latency_s": 0.07,
     "hover_thrust_error": 0.08, "wind_direction_rad": 2.0},
    {"mass_scale": 0.9, "inertia_scale": 1.2, "inner_loop_gain_scale": 1.25,
     "motor_time_constant_s": 0.012, "drag_scale": 0.6, "wind_mean_m_s": 1.0,
     "turbulence_sigma_m_s": 0.0, "estimator_noise_scale": 0.0, "link_latency_s": 0.0,
     "hover_thrust_error": -0.1, "wind_direction_rad": -1.0},
    {"mass_scale": 1.0, "inertia_scale": 1.0, "inner_loop_gain_scale": 1.0,
     "motor_time_constant_s": 0.02, "drag_scale": 1.0, "wind_mean_m_s": 2.5,
     "turbulence_sigma_m_s": 0.6, "estimator_noise_scale": 1.0, "link_latency_s": 0.03,
     "hover_thrust_error": 0.0, "wind_direction_rad": 0.3},
]
KEYS = ("rmse_m", "max_error_m", "rmse_est_m", "max_error_est_m")


@pytest.mark.parametrize("controller", ["lqi", "position"])
def test_each_vehicle_of_a_batch_flies_its_single_vehicle_flight(controller: str) -> None:
    cases = [case_config(p, controller, "helix", 8.0, seed=11 + k) for k, p in enumerate(CASES)]
    batch = fly_cases(cases)
    for case, b in zip(cases, batch):
        one = fly_case(case)
        assert (b["ok"], b["reason"]) == (one["ok"], one["reason"]) == (True, "flight complete")
        for key in KEYS:  # the same flight, to rounding
            assert b[key] == pytest.approx(one[key], rel=1e-9, abs=1e-12), key
        assert b["ss_error"] == pytest.approx(one["ss_error"], rel=1e-7, abs=1e-12)
    assert len({b["rmse_m"] for b in batch}) == 3  # three different flights
    # (that a batch gives the same numbers again, bit for bit, test_campaign shows across
    # engines and resumes)


def test_a_vehicle_lost_in_a_batch_is_lost_where_its_single_flight_is() -> None:
    strict = [replace(case_config(CASES[0], "lqi", "helix", 8.0, seed=3), max_error_m=0.3),
              case_config(CASES[2], "lqi", "helix", 8.0, seed=4)]
    batch = fly_cases(strict)
    one = fly_case(strict[0])
    assert not one["ok"] and one["reason"].startswith("tracking lost at t")
    assert (batch[0]["ok"], batch[0]["reason"]) == (one["ok"], one["reason"])
    assert batch[0]["rmse_m"] == pytest.approx(one["rmse_m"], rel=1e-9)
    assert batch[1]["ok"]  # the others fly on
    assert batch[1]["rmse_m"] == pytest.approx(fly_case(strict[1])["rmse_m"], rel=1e-9)


def test_batch_wind_is_each_dryden_field() -> None:
    params = [WindParams((3.0, -1.0, 0.0), turbulence=0.8), WindParams(),
              WindParams((0.0, 2.0, 0.0), turbulence="moderate")]
    singles = [WindField(p, np.random.default_rng(k), 1e-3) for k, p in enumerate(params)]
    fields = [WindField(p, np.random.default_rng(k), 1e-3) if p.active else None
              for k, p in enumerate(params)]
    now = np.array([[3.0, -1.0, 0.0], [0.5, 0.5, 0.0], [0.0, 2.0, 0.0]])
    batch = BatchWindField(fields, now)
    for _ in range(2500):  # across noise blocks
        e, n, u = batch.step()
        for k, f in enumerate(singles):
            expect = f.step() if params[k].active else tuple(now[k])
            assert (e[k], n[k], u[k]) == expect
    with pytest.raises(ValueError, match="gusts"):
        BatchWindField([WindField(WindParams(gusts=(Gust(1.0, 1.0, (1.0, 0.0, 0.0)),)),
                                  np.random.default_rng(0))], np.zeros((1, 3)))


def test_batch_estimator_is_each_estimator() -> None:
    params = [PRESETS["gps"], PRESETS["truth"], PRESETS["mocap"], PRESETS["rtk"],
              PRESETS["gps"].scaled(1.7)]
    rng = np.random.default_rng(5)
    truth = rng.normal(size=(700, len(params), 12)).cumsum(axis=0) * 0.01
    def first(e: Estimator) -> Estimator:  # the batch takes over estimators that estimated
        row = truth[0]
        e.update(0.0, tuple(row[0, 0:3]), tuple(row[0, 3:6]), tuple(row[0, 6:9]),
                 tuple(row[0, 9:]))
        return e

    singles = [first(Estimator(p, np.random.default_rng(k))) for k, p in enumerate(params)]
    taken = [first(Estimator(p, np.random.default_rng(k))) for k, p in enumerate(params)]
    batch = BatchEstimator(taken)
    for j in range(1, 700):  # across blocks, with the delay lines full
        row = truth[j]
        pos, vel, q, yaw, rates, acc = batch.update(row[:, 0:3], row[:, 3:6], row[:, 6:9],
                                                    row[:, 9:12])
        for v, e in enumerate(singles):
            est = e.update(j * 0.004, tuple(row[v, 0:3]), tuple(row[v, 3:6]),
                           tuple(row[v, 6:9]), tuple(row[v, 9:12]))
            assert tuple(pos[v]) == est.pos_ned_m and tuple(vel[v]) == est.vel_ned_m_s
            assert tuple(rates[v]) == est.rates_frd_rad_s and yaw[v] == est.yaw_rad
            assert np.array_equal(acc[v], est.acc_ned_m_s2, equal_nan=True)
            assert np.allclose(q[v], est.q_ned_frd, rtol=0.0, atol=1e-15)
    with pytest.raises(ValueError, match="events"):
        BatchEstimator([Estimator(PRESETS["gps"], np.random.default_rng(0),
                                  (EstimatorEvent(1.0, "position_reset", (1.0, 0.0, 0.0)),))])


def test_batch_frames_are_the_single_conversions() -> None:
    rng = np.random.default_rng(2)
    euler = np.column_stack((rng.uniform(-1.2, 1.2, 400), rng.uniform(-1.2, 1.2, 400),
                             rng.uniform(-4.0, 4.0, 400)))
    q = np.array([frames.quat_ned_frd_from_euler_enu(*e) for e in euler])
    assert np.allclose(frames.quat_ned_frd_from_euler_enu_batch(euler), q, rtol=0, atol=1e-15)
    back = frames.euler_enu_from_quat_ned_frd_batch(q)
    assert np.array_equal(back, np.array([frames.euler_enu_from_quat_ned_frd(x) for x in q]))
    rot = np.array([frames.rot_from_quat(x) for x in q] + [np.diag([1.0, -1.0, -1.0]),
                                                          np.diag([-1.0, 1.0, -1.0]),
                                                          np.diag([-1.0, -1.0, 1.0])])
    assert np.array_equal(frames.quat_from_rot_batch(rot),
                          np.array([frames.quat_from_rot(r) for r in rot]))


def test_batch_predictor_is_each_vehicles_predictor() -> None:
    vf = default_vehicle()
    design = Design(DesignModel("attitude", vf.design_vehicle, vf.inner_loop),
                    flight_weights("attitude"), integral=True)
    delays = np.array([0.02, 0.05, 0.0, 0.1, 0.07])
    rng = np.random.default_rng(1)
    sent = [rng.normal(size=(5, 4)) * 0.2 + [9.8, 0.0, 0.0, 3.0] for _ in range(80)]
    x = rng.normal(size=(5, 12)) * 0.3
    x[:, 8] = [3.1, -3.1, 0.0, 1.0, 2.9]  # headings about the wrap, against commands near 3
    batch = BatchDelayPredictor(design, delays)
    singles = [DelayPredictor(design) for _ in delays]
    for k, u in enumerate(sent):
        batch.command_sent(k * 0.01, u)
        for v, p in enumerate(singles):
            p.command_sent(k * 0.01, u[v])
    pred = batch.predict(x, 0.8)
    for v, p in enumerate(singles):
        assert np.allclose(pred[v], p.predict(x[v], 0.8, delays[v]), rtol=0, atol=1e-12)
    assert np.array_equal(pred[2], x[2])  # no delay: the estimate itself


def test_the_batch_refuses_what_it_does_not_model() -> None:
    base = case_config(CASES[2], "lqi", "helix", 4.0, seed=0)
    faults = WorldParams(power=PowerParams(motor_faults=(MotorFault(1.0, 2, 0.8),)))
    gusty = WorldParams(wind=WindParams(gusts=(Gust(1.0, 1.0, (2.0, 0.0, 0.0)),)))
    for world, needle in ((faults, "motor faults"), (gusty, "gusts")):
        case = replace(base, scenario=Scenario(name="x", world=world))
        with pytest.raises(ValueError, match=needle):
            BatchFlightCore([prepare(case).core], "attitude")
    core = prepare(base).core
    core.step(0.01, core_target(core))
    with pytest.raises(ValueError, match="not yet stepped"):
        BatchFlightCore([core], "attitude")


def core_target(core: object) -> object:
    from mock_autopilot.flight import AttitudeTarget
    return AttitudeTarget(np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), 0.5)


def test_the_mass_dispersion_changes_the_batch_flight() -> None:
    light = case_config({**CASES[1], "mass_scale": 0.85}, "lqi", "helix", 4.0, seed=0)
    heavy = case_config({**CASES[1], "mass_scale": 1.15}, "lqi", "helix", 4.0, seed=0)
    a, b = fly_cases([light, heavy])
    assert a["ok"] and b["ok"] and not math.isclose(a["rmse_m"], b["rmse_m"], rel_tol=1e-3)


def test_a_vehicle_that_reaches_the_ground_crashes_in_both_paths() -> None:
    # 1.9 times the mass: hover needs 95 % thrust, the app's file thinks 45 %; it sinks, and
    # its single flight touches the ground between two control periods and bounces off it
    heavy = replace(case_config(CASES[1], "lqi", "helix", 4.0, seed=0), mass_scale=1.9)
    one = fly_case(heavy)
    batch = fly_cases([heavy, case_config(CASES[2], "lqi", "helix", 4.0, seed=1)])
    assert not one["ok"] and one["reason"] == batch[0]["reason"] == \
        "reached the ground at t 1.58 s"
    # to the last sample, where the single vehicle stands on its ground, the batch's below it
    assert batch[0]["rmse_m"] == pytest.approx(one["rmse_m"], rel=1e-3)
    assert batch[1]["ok"]
