"""The mock's EKF2: truth pass-through, the sensors and the filter (error spectrum, position/velocity
consistency, covariance, delay compensation, GNSS fix, ESTIMATOR_STATUS), resets as EKF2 counts
them, presets, parsing."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mock_autopilot.estimator import (ERROR_FIELDS, EVENT_KINDS, PRESETS, Estimate, Estimator,
                                      EstimatorEvent, EstimatorParams)
from quadmodel import frames

POS = (1.0, -2.0, -3.0)
VEL = (0.5, 0.25, -0.1)
EUL = (0.1, -0.05, 0.3)
RATES = (0.01, -0.02, 0.03)
DT = 1.0 / 250.0


def run(params: EstimatorParams, n: int, seed: int = 0, events: tuple[EstimatorEvent, ...] = (),
        rate_hz: float = 250.0) -> list[Estimate]:
    """n updates of a constant truth."""
    est = Estimator(params, np.random.default_rng(seed), events, rate_hz)
    return [est.update(k / rate_hz, POS, VEL, EUL, RATES) for k in range(n)]


def roll_pitch(q: tuple[float, float, float, float]) -> tuple[float, float]:
    roll, pitch, _ = frames.euler_from_rot(frames.rot_from_quat(q))
    return roll, pitch


def errors(out: list[Estimate]) -> np.ndarray:
    """(n, 12) errors: N E D, vN vE vD, roll pitch yaw, p q r."""
    rows = []
    for e in out:
        roll, pitch = roll_pitch(e.q_ned_frd)
        rows.append([*np.subtract(e.pos_ned_m, POS), *np.subtract(e.vel_ned_m_s, VEL),
                     roll - EUL[0], pitch - EUL[1], frames.wrap_pi(e.yaw_rad - EUL[2]),
                     *np.subtract(e.rates_frd_rad_s, RATES)])
    return np.array(rows)


# --- truth ------------------------------------------------------------------------------------


def test_truth_preset_passes_the_truth_through_and_draws_nothing() -> None:
    rng = np.random.default_rng(3)
    before = rng.bit_generator.state
    est = Estimator(PRESETS["truth"], rng)
    assert PRESETS["truth"].is_truth and est.estimate is None
    for k in range(20):
        pos = (0.1 * k, -2.0, -3.0)
        e = est.update(k * DT, np.array(pos), VEL, EUL, list(RATES))
        assert e.pos_ned_m == pos and e.vel_ned_m_s == VEL and e.rates_frd_rad_s == RATES
        assert e.yaw_rad == EUL[2] and e.t_s == k * DT and e.reset_counter == 0 and e.heading_valid
        assert est.estimate is e
    assert rng.bit_generator.state == before
    assert np.allclose(frames.rot_from_quat(e.q_ned_frd), frames.rot_enu_from_flu(*EUL))


def test_quaternion_is_ned_zyx_and_yaw_is_wrapped() -> None:
    est = Estimator(EstimatorParams(), np.random.default_rng(0))
    e = est.update(0.0, POS, VEL, (0.3, -0.4, 3.5), RATES)
    assert math.isclose(math.fsum(c * c for c in e.q_ned_frd), 1.0)
    assert np.allclose(frames.euler_from_rot(frames.rot_from_quat(e.q_ned_frd)),
                       (0.3, -0.4, 3.5 - 2 * math.pi))
    assert math.isclose(e.yaw_rad, 3.5 - 2 * math.pi)
    # nose north (yaw 0) pitched up: the body x axis points north and up (-D)
    e = est.update(DT, POS, VEL, (0.0, 0.2, 0.0), RATES)
    x_axis = frames.rot_from_quat(e.q_ned_frd)[:, 0]
    assert x_axis[0] > 0.9 and x_axis[2] < -0.1 and abs(x_axis[1]) < 1e-12


# --- the filter on a flight-like truth ---------------------------------------------------------


def circle(t: float) -> tuple[tuple[float, ...], ...]:
    """A 2 m circle at 0.5 rad/s (1 m/s), a slow climb and descent, yaw turning at 0.3 rad/s."""
    pos = (2.0 * math.sin(0.5 * t), 2.0 * math.cos(0.5 * t), -3.0 - 0.2 * math.sin(0.3 * t))
    vel = (math.cos(0.5 * t), -math.sin(0.5 * t), -0.06 * math.cos(0.3 * t))
    return pos, vel, (0.05 * math.sin(t), 0.02, frames.wrap_pi(0.3 * t)), (0.0, 0.0, 0.3)


def fly(params: EstimatorParams, seconds: float, seed: int = 0,
        events: tuple[EstimatorEvent, ...] = ()) -> tuple[list[Estimate], np.ndarray, np.ndarray]:
    """Estimates along circle(), and their position and velocity errors (n, 3)."""
    est = Estimator(params, np.random.default_rng(seed), events)
    out, dp, dv = [], [], []
    for k in range(int(seconds * 250)):
        pos, vel, eul, rates = circle(k * DT)
        e = est.update(k * DT, pos, vel, eul, rates)
        out.append(e)
        dp.append(np.subtract(e.pos_ned_m, pos))
        dv.append(np.subtract(e.vel_ned_m_s, vel))
    return out, np.array(dp), np.array(dv)


FILTERED = ["gps", "rtk", "mocap"]


@pytest.mark.parametrize("name", FILTERED)
def test_the_position_error_moves_at_the_rate_of_the_velocity_error(name: str) -> None:
    """A filter's position is the integral of its velocity between corrections, and corrections
    are spread by the output predictor: over 0.1 s the position error changes at about the
    velocity error's rate (white noise on the position would change it at sigma sqrt(2) / 0.1 s:
    0.4 m/s for 3 cm)."""
    _, dp, dv = fly(PRESETS[name], 60.0)
    dp, dv = dp[2500:], dv[2500:]  # after the first 10 s
    rate = (dp[25:] - dp[:-25]) / 0.1
    for axes in (slice(0, 2), slice(2, 3)):  # horizontal, vertical
        r, v = np.sqrt(np.mean(rate[:, axes] ** 2)), np.sqrt(np.mean(dv[:, axes] ** 2))
        assert r <= 2.0 * v + 0.001, (name, axes, r, v)


@pytest.mark.parametrize("name", FILTERED)
def test_the_error_is_smooth_at_high_frequency(name: str) -> None:
    """The position error's spectrum: above 5 Hz it carries under 1 % of the power (white noise:
    96 %), and the position differenced at 50 Hz is no noisier than the velocity error (a
    receiver's white noise differenced at 50 Hz reads as metres per second)."""
    _, dp, dv = fly(PRESETS[name], 60.0, seed=1)
    e = dp[2500:, 0] - dp[2500:, 0].mean()
    psd = np.abs(np.fft.rfft(e)) ** 2
    f_hz = np.fft.rfftfreq(len(e), DT)
    assert psd[f_hz > 5.0].sum() < 1e-2 * psd.sum()
    diff50 = np.diff(dp[2500::5, :2], axis=0) / 0.02
    assert diff50.std() < 2.0 * dv[2500:, :2].std()


def test_accuracy_and_covariance_follow_the_sensors() -> None:
    """mocap < rtk < gps in the error and in the filter's own variances; the variances and
    ESTIMATOR_STATUS's accuracy agree; the published variances are the filter's, not a fixed
    number."""
    rms, var = {}, {}
    for name in FILTERED:
        out, dp, _ = fly(PRESETS[name], 40.0, seed=2)
        rms[name] = float(np.sqrt(np.mean(dp[2500:, :2] ** 2)))
        last = out[-1]
        var[name] = last.pos_var_ned_m2[0]
        assert last.status.pos_horiz_accuracy_m == pytest.approx(  # EKF2: sqrt(P_nn + P_ee)
            math.sqrt(last.pos_var_ned_m2[0] + last.pos_var_ned_m2[1]))
        assert last.status.pos_vert_accuracy_m == pytest.approx(math.sqrt(last.pos_var_ned_m2[2]))
        assert all(v > 0.0 for v in (*last.pos_var_ned_m2, *last.vel_var_ned_m2_s2,
                                     *last.att_var_rad2))
    assert rms["mocap"] < 0.005 < rms["rtk"] < 0.05 < rms["gps"] < 3.0, rms
    assert var["mocap"] < var["rtk"] < var["gps"], var


def test_the_sensor_delay_is_compensated() -> None:
    """EKF2 fuses each measurement at its sample time and predicts to the present: a 110 ms
    receiver does not make a 110 ms late estimate (at 1 m/s, 11 cm behind)."""
    p = dataclasses.replace(PRESETS["rtk"], gps_delay_s=0.11)
    _, dp, dv = fly(p, 40.0, seed=3)
    _, vel, _, _ = zip(*(circle(k * DT) for k in range(len(dp))))
    along = np.sum(dp[2500:, :2] * np.array(vel)[2500:, :2], axis=1)  # speed 1 m/s
    assert abs(along.mean()) < 0.005 and np.sqrt(np.mean(along ** 2)) < 0.03


def test_the_accelerometer_bias_is_estimated() -> None:
    """The filter's acceleration is the accelerometer's less its bias estimate: with a large
    constant bias, the published acceleration converges to the truth's."""
    p = dataclasses.replace(PRESETS["rtk"], imu_accel_bias_m_s2=0.3, bias_tau_s=math.inf,
                            imu_accel_noise_m_s2=0.0)
    est = Estimator(p, np.random.default_rng(4))
    for k in range(250 * 30):
        pos, vel, eul, rates = circle(k * DT)
        e = est.update(k * DT, pos, vel, eul, rates)
    t = (250 * 30 - 1) * DT
    acc_true = (-0.5 * math.sin(0.5 * t), -0.5 * math.cos(0.5 * t),
                0.018 * math.sin(0.3 * t))
    assert np.allclose(e.acc_ned_m_s2, acc_true, atol=0.03), (e.acc_ned_m_s2, acc_true)
    est0 = Estimator(p, np.random.default_rng(4))  # at the start it reads the raw bias
    e0 = [est0.update(k * DT, *circle(k * DT)) for k in range(3)][-1]
    assert np.linalg.norm(np.subtract(e0.acc_ned_m_s2, (0.0, -0.5, 0.018))) > 0.05


def test_the_gnss_fix_is_the_receivers_at_its_rate() -> None:
    out, _, _ = fly(PRESETS["gps"], 2.0, seed=5)
    fixes = {e.gps for e in out if e.gps is not None}
    assert 19 <= len(fixes) <= 21  # 10 Hz over 2 s
    f = out[-1].gps
    assert f is not None and f.fix_type == 3 and f.h_acc_m == 1.5 and f.hdop == 0.8
    # stamped when it arrived (PX4's sensor_gps timestamp): the estimate that fused it, whose
    # horizon is the receiver's delay (28 samples at 250 Hz, fused at its sample time)
    arrived = next(e for e in reversed(out) if e.gps is f)
    first = next(e for e in out if e.gps is f)
    assert f.t_s == pytest.approx(first.t_s, abs=1e-9) and arrived.t_s >= first.t_s
    assert PRESETS["rtk"].gps_fix_type == 6  # RTK fixed
    mocap, _, _ = fly(PRESETS["mocap"], 1.0)
    assert all(e.gps is None for e in mocap)  # no receiver indoors
    truth = run(PRESETS["truth"], 50)  # the truth preset's ideal receiver, nominal figures
    fix = truth[-1].gps
    assert fix is not None and fix.pos_ned_m == POS
    assert (fix.satellites, fix.hdop, fix.vdop, fix.h_acc_m, fix.v_acc_m, fix.s_acc_m_s) == \
        (12, 0.8, 1.2, 0.5, 0.8, 0.2)
    assert not PRESETS["mocap"].scaled(0.0).has_gps  # a vision vehicle without errors: none
    assert all(e.gps is None for e in run(PRESETS["mocap"].scaled(0.0), 30))


def test_a_vision_dropout_grows_the_covariance() -> None:
    p = dataclasses.replace(PRESETS["mocap"], ev_dropout_per_s=1.0, ev_dropout_mean_s=0.5)
    out, dp, _ = fly(p, 30.0, seed=6)
    var = np.array([e.pos_var_ned_m2[0] for e in out[250:]])
    assert var.max() > 20.0 * np.median(var)  # dead reckoning during a dropout
    assert np.sqrt(np.mean(dp[250:, :2] ** 2)) < 0.05  # and it recovers


def test_estimator_status_ratios_are_small_in_a_healthy_flight() -> None:
    for name in FILTERED:
        out, _, _ = fly(PRESETS[name], 20.0, seed=7)
        ratios = np.array([(e.status.vel_ratio, e.status.pos_horiz_ratio,
                            e.status.pos_vert_ratio, e.status.mag_ratio) for e in out[500:]])
        assert np.all(ratios >= 0.0) and np.percentile(ratios, 99) < 1.0, name
        if name == "gps":  # PX4's scale, |y| / (gate sqrt(S)): a 6 cm/s velocity innovation
            # against sqrt(S) ~ 0.3 m/s (EKF2_GPS_V_NOISE) at gate 5 reads ~0.04 (its square
            # would read ~0.002)
            assert 0.02 < np.sqrt(np.mean(ratios[:, 0] ** 2)) < 0.2


def test_the_estimate_never_equals_the_truth_with_sensors() -> None:
    out, dp, dv = fly(PRESETS["rtk"], 2.0)
    assert np.all(np.abs(dp[10:]) > 0.0) and np.all(np.abs(dv[10:]) > 0.0)


# --- events -----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["truth", "gps"])
def test_position_and_yaw_reset_jump_stay_and_count_as_ekf2(name: str) -> None:
    events = (EstimatorEvent(1.0, "position_reset", delta_ned_m=(1.0, -2.0, 0.5)),
              EstimatorEvent(2.0, "yaw_reset", delta_yaw_rad=0.4))
    plain, jumped = run(PRESETS[name], 1000, seed=5), run(PRESETS[name], 1000, seed=5,
                                                          events=events)
    k1, k2 = 250, 500  # the updates at t = 1 s and 2 s
    # EKF2's sum: posNE + posD for the position, quat for the heading
    assert [e.reset_counter for e in jumped[k1 - 1:k1 + 1]] == [0, 2]
    assert [e.reset_counter for e in jumped[k2 - 1:k2 + 1]] == [2, 3]
    assert jumped[:k1] == plain[:k1]
    for k in (k1, k1 + 1, 999):  # the jump stays: the reference moved with it
        step = np.subtract(jumped[k].pos_ned_m, plain[k].pos_ned_m)
        assert np.allclose(step, (1.0, -2.0, 0.5), atol=1e-9)
    assert jumped[k2 - 1].yaw_rad == plain[k2 - 1].yaw_rad
    for k in (k2, 999):
        assert frames.wrap_pi(jumped[k].yaw_rad - plain[k].yaw_rad) == pytest.approx(0.4)
    assert jumped[k2].vel_ned_m_s == plain[k2].vel_ned_m_s
    assert all(e.heading_valid for e in jumped)
    if name == "gps":  # the receiver reports the moved reference too
        fix, ref = jumped[999].gps, plain[999].gps
        assert fix is not None and ref is not None
        assert np.allclose(np.subtract(fix.pos_ned_m, ref.pos_ned_m), (1.0, -2.0, 0.5))


@pytest.mark.parametrize("name", ["gps", "mocap", "truth"])
def test_resets_at_the_first_sample(name: str) -> None:
    events = (EstimatorEvent(0.0, "position_reset", delta_ned_m=(0.5, 0.0, 0.0)),
              EstimatorEvent(0.0, "yaw_reset", delta_yaw_rad=0.1))
    plain, jumped = run(PRESETS[name], 20, seed=3), run(PRESETS[name], 20, seed=3, events=events)
    assert jumped[0].reset_counter == 2
    assert jumped[-1].pos_ned_m[0] - plain[-1].pos_ned_m[0] == pytest.approx(0.5)
    assert frames.wrap_pi(jumped[-1].yaw_rad - plain[-1].yaw_rad) == pytest.approx(0.1)


def test_attitude_is_smooth() -> None:
    """EKF2's attitude is the gyro's integral: the published roll and pitch change at about
    the rate error, not as a white noise (0.1 deg white at 250 Hz would read as 0.6 rad/s)."""
    out, _, _ = fly(PRESETS["gps"], 10.0, seed=8)
    rp = np.array([frames.euler_from_rot(frames.rot_from_quat(e.q_ned_frd))[:2] for e in out])
    truth = np.array([circle(k * DT)[2][:2] for k in range(len(out))])
    rate = np.diff(rp - truth, axis=0) / DT
    assert np.sqrt(np.mean(rate ** 2)) < 0.01


def test_a_horizontal_reset_counts_posNE_only() -> None:
    est = Estimator(PRESETS["truth"], np.random.default_rng(0),
                    (EstimatorEvent(0.0, "position_reset", delta_ned_m=(0.5, 0.0, 0.0)),))
    assert est.update(0.0, POS, VEL, EUL, RATES).reset_counter == 1
    assert est.reset_counts == {"quat": 0, "velNE": 0, "velD": 0, "posNE": 1, "posD": 0}


def test_reset_counter_wraps_at_256() -> None:
    events = tuple(EstimatorEvent(0.0, "yaw_reset", delta_yaw_rad=0.0) for _ in range(300))
    est = Estimator(PRESETS["truth"], np.random.default_rng(0), events)
    assert est.update(0.0, POS, VEL, EUL, RATES).reset_counter == 300 % 256 == est.reset_counter


def test_no_heading_window_only() -> None:
    events = (EstimatorEvent(1.0, "no_heading", duration_s=0.5),)
    out = run(PRESETS["rtk"], 500, events=events)
    invalid = [k for k, e in enumerate(out) if not e.heading_valid]
    assert invalid == list(range(250, 375))  # t in [1.0, 1.5)
    assert [dataclasses.replace(e, heading_valid=True) for e in out] == run(PRESETS["rtk"], 500)
    forever = run(PRESETS["truth"], 300, events=(EstimatorEvent(0.5, "no_heading"),))
    assert [e.heading_valid for e in forever] == [True] * 125 + [False] * 175


# --- presets, validation, parsing, determinism ------------------------------------------------


def test_presets_are_their_data_sheets() -> None:
    assert set(PRESETS) == {"truth", "mocap", "rtk", "gps"}
    assert PRESETS["truth"] == EstimatorParams() and PRESETS["truth"].is_truth
    g, r, m = PRESETS["gps"], PRESETS["rtk"], PRESETS["mocap"]
    # NEO-M9N 1.5 m CEP = 1.1774 sigma per axis; ZED-F9P 0.01 m CEP; 10 Hz; PX4's GPS delay
    assert g.gps_drift_m[0] == pytest.approx(1.5 / 1.1774, rel=0.01)
    assert r.gps_drift_m[0] == pytest.approx(0.01 / 1.1774, rel=0.01)
    assert g.gps_rate_hz == r.gps_rate_hz == 10.0 and g.gps_delay_s == 0.11
    assert (g.gps_fix_type, r.gps_fix_type) == (3, 6)
    # mocap: vision only (no GNSS, no magnetometer), 10 ms latency, sub-mm noise
    assert m.gps_rate_hz == 0.0 and m.mag_rate_hz == 0.0 and m.ev_rate_hz > 100.0
    assert m.ev_delay_s == 0.01 and m.ev_pos_noise_m < 0.001
    # the filter at PX4's EKF2 defaults unless the preset says why
    assert g.ekf2_gps_p_noise == 0.5 and g.ekf2_gps_v_noise == 0.3 and g.ekf2_acc_noise == 0.35
    for p in (g, r, m):
        assert not p.is_truth and p.has_gps == (p is not m)


def test_scaled_scales_the_sensor_errors_only() -> None:
    g = PRESETS["gps"]
    s = g.scaled(2.0)
    assert s.gps_drift_m == (2 * g.gps_drift_m[0], 2 * g.gps_drift_m[1])
    assert s.imu_accel_noise_m_s2 == 2 * g.imu_accel_noise_m_s2
    assert (s.gps_delay_s, s.gps_rate_hz, s.ekf2_gps_p_noise, s.gps_h_acc_m) == \
        (g.gps_delay_s, g.gps_rate_hz, g.ekf2_gps_p_noise, g.gps_h_acc_m)
    assert g.scaled(0.0).is_truth and set(ERROR_FIELDS) < {f.name for f in dataclasses.fields(g)}


@pytest.mark.parametrize("kwargs, field", [
    (dict(gps_noise_m=(-0.1, 0.0)), "estimator.gps_noise_m must be 2 numbers >= 0"),
    (dict(gps_drift_m=(0.1,)), "estimator.gps_drift_m"),
    (dict(gps_vel_noise_m_s=(0.1, math.nan)), "estimator.gps_vel_noise_m_s"),
    (dict(tilt_noise_rad=-1.0), "estimator.tilt_noise_rad"),
    (dict(mag_noise_rad=math.inf), "estimator.mag_noise_rad"),
    (dict(gyro_noise_rad_s=True), "estimator.gyro_noise_rad_s"),
    (dict(baro_drift_m="1"), "estimator.baro_drift_m"),
    (dict(bias_tau_s=0.0), "estimator.bias_tau_s"),
    (dict(gps_tau_s=-1.0), "estimator.gps_tau_s"),
    (dict(gps_tau_s=math.inf), "estimator.gps_tau_s must be a finite number"),
    (dict(gps_delay_s=-0.01), "estimator.gps_delay_s"),
    (dict(gps_delay_s=2.0), "estimator.gps_delay_s"),
    (dict(gps_fix_type=2.5), "estimator.gps_fix_type"),
    (dict(ekf2_gps_p_noise=0.0), "estimator.ekf2_gps_p_noise"),
    (dict(imu_accel_noise_m_s2=0.1), "a position sensor"),
    (dict(imu_accel_noise_m_s2=0.1, gps_rate_hz=10.0), "a heading sensor"),
])
def test_params_validation_names_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        EstimatorParams(**kwargs)


def test_params_accept_inf_tau_and_lists() -> None:
    p = EstimatorParams(gps_noise_m=[1, 2], bias_tau_s=math.inf, gps_rate_hz=10.0,
                        mag_rate_hz=50.0)
    assert p.gps_noise_m == (1.0, 2.0) and not p.is_truth
    assert EstimatorParams(bias_tau_s=5.0).is_truth
    with pytest.raises(ValueError, match="gps_rate_hz must be at most the filter's 250 Hz"):
        Estimator(dataclasses.replace(PRESETS["gps"], gps_rate_hz=1000.0),
                  np.random.default_rng(0))


def test_params_from_table() -> None:
    base = PRESETS["gps"]
    p = EstimatorParams.from_table({"gps_noise_m": [0.5, 0.7], "gps_delay_s": 0},
                                   "f.toml [estimator]", base)
    assert p.gps_noise_m == (0.5, 0.7) and p.gps_delay_s == 0
    assert p.gps_vel_noise_m_s == base.gps_vel_noise_m_s
    with pytest.raises(ValueError, match=r"f\.toml \[estimator\]: unknown key\(s\) gps_nois"):
        EstimatorParams.from_table({"gps_nois": 1.0}, "f.toml [estimator]", base)
    with pytest.raises(ValueError, match=r"^here: estimator\.gps_vel_noise_m_s must be 2 numbers"):
        EstimatorParams.from_table({"gps_vel_noise_m_s": [1.0, 2.0, 3.0]}, "here", base)
    with pytest.raises(ValueError, match="here: must be a table"):
        EstimatorParams.from_table([1], "here", base)  # type: ignore[arg-type]


def test_events_validation_and_from_table() -> None:
    e = EstimatorEvent.from_table({"t_s": 3, "kind": "position_reset", "delta_ned_m": [1, 2, 3]},
                                  "ev[0]")
    assert e == EstimatorEvent(3.0, "position_reset", (1.0, 2.0, 3.0))
    assert set(EVENT_KINDS) == {"position_reset", "yaw_reset", "no_heading"}
    for table, msg in [
        ({"t_s": 1.0, "kind": "gps_glitch"}, r"ev\[1\]: estimator event\.kind must be one of"),
        ({"kind": "yaw_reset"}, r"ev\[1\]: missing field\(s\) t_s"),
        ({"t_s": 1.0, "kind": "yaw_reset", "delta": 1}, r"ev\[1\]: unknown field\(s\) delta"),
        ({"t_s": -1.0, "kind": "yaw_reset"}, r"estimator event\.t_s must be"),
        ({"t_s": 1.0, "kind": "position_reset", "delta_ned_m": [1, 2]}, r"event\.delta_ned_m"),
        ({"t_s": 1.0, "kind": "yaw_reset", "delta_yaw_rad": math.nan}, r"event\.delta_yaw_rad"),
        ({"t_s": 1.0, "kind": "no_heading", "duration_s": 0}, r"event\.duration_s must be"),
        ({"t_s": 1.0, "kind": "yaw_reset", "duration_s": 2}, r"duration_s applies to no_heading"),
        ({"t_s": 1.0, "kind": "no_heading", "delta_yaw_rad": 1}, r"delta_yaw_rad applies to yaw"),
    ]:
        with pytest.raises(ValueError, match=msg):
            EstimatorEvent.from_table(table, "ev[1]")


def test_estimator_validation() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="rate_hz"):
        Estimator(EstimatorParams(), rng, rate_hz=0.0)
    with pytest.raises(ValueError, match="events"):
        Estimator(EstimatorParams(), rng, events=({"t_s": 1.0},))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="params"):
        Estimator({"gps_delay_s": 0.1}, rng)  # type: ignore[arg-type]


def test_same_seed_same_output() -> None:
    a, b, c = (run(PRESETS["gps"], 600, seed=s) for s in (7, 7, 8))
    assert a == b and a != c
    arrays = Estimator(PRESETS["gps"], np.random.default_rng(7))
    assert [arrays.update(k / 250.0, np.array(POS), np.array(VEL), np.array(EUL), np.array(RATES))
            for k in range(600)] == a
