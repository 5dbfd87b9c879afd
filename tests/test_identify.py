"""System identification: the fits on synthetic data of known parameters, a synthetic .tlog
through the reader, the error paths of ``offboard identify``, the identification flight's
plan and pre-flight check, and the whole round trip through the mock: an identification flight
on a mock whose PX4 gains, mass and world differ from the shipped file, identify, and fly on the
result.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from mavio import TlogWriter
from offboard import cli
from offboard.identify import (IdentifyError, Series, fit_axis, fit_thrust_drag,
                               simulate_axis, vehicle_toml)
from offboard.logdata import read_log
from quadmodel import default_vehicle, load_vehicle
from quadmodel import state as S
from quadmodel.frames import (quat_ned_frd_from_euler_enu, rot_enu_from_flu, rot_from_quat,
                              tilt_at_heading)
from trajectories import Sysid

ROOT = Path(__file__).resolve().parents[1]
G = 9.81
DT = 0.01


def excitation_series(axis: str, ka: float, kr: float, delay_s: float, noise_rad: float,
                      seed: int = 0) -> Series:
    """A span whose ``axis`` follows the design model with (ka, kr, delay) from the sysid
    excitation plus a slow wander, measured with white noise."""
    rng = np.random.default_rng(seed)
    sysid = Sysid()
    start, end = next((s, e) for a, s, e in sysid.segments() if a == axis)
    t = np.arange(start, end, DT)
    col = {"roll": 1, "pitch": 2, "yaw": 3}[axis]
    sp = sysid.excitation_batch(t, G)[:, col] + 0.02 * np.sin(0.7 * t)
    angle, rate = simulate_axis(t, t, sp, ka, kr, delay_s, float(sp[0]))
    x = np.zeros((len(t), S.N_STATES))
    i_angle, i_rate = {"roll": (S.PHI, S.P), "pitch": (S.THETA, S.Q), "yaw": (S.PSI, S.R)}[axis]
    x[:, i_angle] = angle + rng.normal(0.0, noise_rad, len(t))
    x[:, i_rate] = rate + rng.normal(0.0, 10 * noise_rad, len(t))
    euler = np.zeros((len(t), 3))
    euler[:, col - 1] = sp
    return Series("synthetic", t, x, t, euler, np.full(len(t), 0.5))


@pytest.mark.parametrize("axis,ka,kr,delay", [("roll", 5.5, 25.0, 0.012),
                                              ("pitch", 8.6, 61.0, 0.0),
                                              ("yaw", 3.2, 4.7, 0.02)])
def test_the_attitude_fit_recovers_known_constants(axis: str, ka: float, kr: float,
                                                   delay: float) -> None:
    fit = fit_axis([excitation_series(axis, ka, kr, delay, math.radians(0.2))], axis)
    print(f"{axis}: ka {fit.ka_1_s} kr {fit.kr_rad_s} delay {fit.delay_s} vaf {fit.vaf:.4f}")
    assert fit.ka_1_s.value == pytest.approx(ka, rel=0.03)
    assert fit.kr_rad_s.value == pytest.approx(kr, rel=0.08)
    assert fit.delay_s.value == pytest.approx(delay, abs=0.004)
    assert fit.vaf > 0.98
    # the 95 % intervals cover the truth and are not vacuous
    assert abs(fit.ka_1_s.value - ka) <= max(fit.ka_1_s.ci95, 1e-3)
    assert 0.0 < fit.ka_1_s.ci95 < 0.05 * ka


def test_a_wrong_model_fits_worse() -> None:
    """The fit is not a formality: the true constants beat others on the same data."""
    s = excitation_series("roll", 5.5, 25.0, 0.012, math.radians(0.2))
    right = simulate_axis(s.t_s, s.sp_t_s, s.sp_euler_enu_rad[:, 0], 5.5, 25.0, 0.012, 0.0)[0]
    wrong = simulate_axis(s.t_s, s.sp_t_s, s.sp_euler_enu_rad[:, 0], 6.5, 25.0, 0.0, 0.0)[0]
    meas = s.x[:, S.PHI]
    assert np.mean((wrong - meas) ** 2) > 3 * np.mean((right - meas) ** 2)


def test_an_axis_that_is_not_excited_is_refused_by_name() -> None:
    s = excitation_series("roll", 5.5, 25.0, 0.0, 1e-4)
    flat = Series(s.path, s.t_s, s.x, s.sp_t_s, np.zeros_like(s.sp_euler_enu_rad),
                  s.sp_thrust_norm)
    with pytest.raises(IdentifyError, match="pitch is not excited"):
        fit_axis([flat], "pitch")


def point_mass_series(hover: float, d_xy: float, d_z: float, wind_en: tuple[float, float],
                      seed: int = 0, seconds: float = 120.0) -> Series:
    """A vehicle flown by tilts and thrusts (slow random signals), with the body-axis drag
    -R diag(d) R^T (v - w) of the design model and a mean wind; 100 Hz samples, estimate noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds, DT)
    n = len(t)

    def smooth(scale: float) -> np.ndarray:
        f = rng.normal(0.0, 1.0, (n // 50 + 2))
        return scale * np.interp(t, np.arange(len(f)) * 0.5, f)

    phi, theta, psi = smooth(0.08), smooth(0.08), 0.3 + smooth(0.2)
    thrust = hover * (1.0 + smooth(0.08))
    w = np.array([wind_en[0], wind_en[1], 0.0])
    d = np.diag([d_xy, d_xy, d_z])
    v = np.zeros(3)
    x = np.zeros((n, S.N_STATES))
    for k in range(n):
        r = rot_enu_from_flu(phi[k], theta[k], psi[k])
        a = G * thrust[k] / hover * r[:, 2] - np.array([0, 0, G]) - r @ d @ r.T @ (v - w)
        x[k, S.VEL] = v
        v = v + a * DT
    x[:, S.PHI], x[:, S.THETA], x[:, S.PSI] = phi, theta, psi
    x[:, S.VEL] += rng.normal(0.0, 0.02, (n, 3))
    euler = np.column_stack([phi, theta, psi])
    return Series("synthetic", t, x, t, euler, thrust)


def test_the_thrust_and_drag_fit_recovers_known_constants() -> None:
    s = point_mass_series(0.575, 0.44, 0.18, (3.0, -1.0))
    thrust, drag = fit_thrust_drag([s], 0.0, G)
    h, dxy, dz = (thrust.params["hover_thrust_norm"], drag.params["drag_xy_1_s"],
                  thrust.params["drag_z_1_s"])
    print(f"hover {h} drag xy {dxy} z {dz} wind {drag.params['wind_east_m_s'].value:.2f}")
    assert h.value == pytest.approx(0.575, rel=0.005)
    assert dxy.value == pytest.approx(0.44, rel=0.05)
    assert dz.value == pytest.approx(0.18, rel=0.15)
    assert drag.params["wind_east_m_s"].value == pytest.approx(3.0, abs=0.3)
    assert thrust.vaf > 0.9 and drag.vaf > 0.9
    # a model without the wind would take the tilted vehicle's drag for thrust: the fit does not
    calm = point_mass_series(0.575, 0.44, 0.18, (0.0, 0.0))
    assert fit_thrust_drag([calm], 0.0, G)[0].params["hover_thrust_norm"].value == \
        pytest.approx(h.value, rel=0.01)


def test_the_identified_file_loads_and_keeps_the_base_vehicle(tmp_path: Path) -> None:
    base = default_vehicle()
    series = [excitation_series(a, k, r, 0.0, 1e-3) for a, k, r in
              (("roll", 5.5, 25.0), ("pitch", 8.6, 61.0), ("yaw", 3.2, 4.7))]
    from offboard.identify import Identification
    axes = {a: fit_axis([s], a) for a, s in zip(("roll", "pitch", "yaw"), series)}
    thrust, drag = fit_thrust_drag([point_mass_series(0.575, 0.44, 0.18, (3.0, 0.0))], 0.0, G)
    ident = Identification(axes, thrust, drag, ["synthetic.tlog"], G)
    path = tmp_path / "v.toml"
    path.write_text(vehicle_toml(ident, base, "default"))
    v = load_vehicle(path)
    assert v.vehicle == base.vehicle
    assert v.thrust is not None and v.thrust.hover_thrust_norm == pytest.approx(0.575, rel=0.01)
    assert v.inner_loop.attitude_p_1_s == pytest.approx((5.5, 8.6, 3.2), rel=0.03)
    # the drag written is the identified mass-normalized drag at the file's mass
    d_file = (v.vehicle.trans_drag_n_s_m[0] + v.aero.rotor_drag_n_s_m[0]) / v.vehicle.mass_kg
    assert d_file == pytest.approx(drag.params["drag_xy_1_s"].value, rel=1e-3)


def test_tilt_at_heading_keeps_the_thrust_direction() -> None:
    rng = np.random.default_rng(1)
    for _ in range(50):
        phi, theta = rng.uniform(-0.6, 0.6, 2)
        psi, psi_sp = rng.uniform(-4, 4, 2)
        phi2, theta2 = tilt_at_heading(phi, theta, psi, psi_sp)
        np.testing.assert_allclose(rot_enu_from_flu(phi2, theta2, psi_sp)[:, 2],
                                   rot_enu_from_flu(phi, theta, psi)[:, 2], atol=1e-12)
    assert tilt_at_heading(0.1, -0.2, 1.0, 1.0) == pytest.approx((0.1, -0.2), abs=1e-15)


# -- the log reader -------------------------------------------------------------------------


V_NED = np.array([1.0, -0.5, 0.0])  #: the synthetic flight's velocity, sent in body axes


def write_tlog(path: Path, *, target_hz: float = 100.0, odometry: bool = True,
               excite: tuple[str, ...] = ("roll", "pitch", "yaw"), thrust: float = 0.5,
               reboot: bool = False, lockstepped: bool = False) -> None:
    """A PX4-like .tlog of a flight whose attitude follows the design model (ka 5.5, kr 25, no
    delay on roll and pitch; 3.2, 4.7 on yaw) at 100 Hz: ODOMETRY with its velocity in body
    axes (PX4 <= 1.13), ATTITUDE_TARGET at ``target_hz``, the land detector on the ground for
    the first 2 s, then in the air; a zero quaternion now and then (to be rejected).
    ``lockstepped``: the log's wall clock as a lockstepped simulation's, not in proportion to
    the autopilot's: held at 0 for 30 wall seconds of boot hold (the land detector says on the
    ground meanwhile), then 20 times as fast for 10 s and twice as fast after."""
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    w = TlogWriter(path)
    sysid = Sysid(drag_m=0.0)
    t = np.arange(0.0, sysid.duration_s, DT)
    du = sysid.excitation_batch(t, G)
    for i, axis in enumerate(("roll", "pitch", "yaw")):
        if axis not in excite:
            du[:, i + 1] = 0.0
    sp = du[:, 1:4] + np.array([0.0, 0.0, 0.4])
    consts = ((5.5, 25.0), (5.5, 25.0), (3.2, 4.7))
    sims = [simulate_axis(t, t, sp[:, i], *consts[i], 0.0, float(sp[0, i])) for i in range(3)]
    meas = np.column_stack([a for a, _ in sims])
    # body rates of those Euler rates (ZYX kinematics, the inverse of Eqs. 4-6), FLU -> FRD
    phi, theta = meas[:, 0], meas[:, 1]
    dphi, dtheta, dpsi = sims[0][1], sims[1][1], sims[2][1]
    p = dphi - dpsi * np.sin(theta)
    q = dtheta * np.cos(phi) + dpsi * np.sin(phi) * np.cos(theta)
    r = -dtheta * np.sin(phi) + dpsi * np.cos(phi) * np.cos(theta)
    rates_frd = np.column_stack([p, -q, -r])
    wall0 = 1.7e9
    w.write(mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 129, 393216,
                                 4).pack(mav), wall0)
    every = max(1, round(1.0 / (target_hz * DT)))
    if lockstepped:
        for k in range(30):  # the boot hold: the autopilot's clock stands at 0
            w.write(mav.extended_sys_state_encode(0, 1).pack(mav), wall0 + k)
        wall0 += 30.0
    for k, tk in enumerate(t):
        if not lockstepped:
            wall = wall0 + tk
        else:
            wall = wall0 + (tk / 20.0 if tk < 10.0 else 0.5 + (tk - 10.0) / 2.0)
        stamp = tk - (30.0 if reboot and tk > 40.0 else 0.0)  # a reboot: the clock runs back
        q = quat_ned_frd_from_euler_enu(*meas[k])
        v_body = rot_from_quat(q).T @ V_NED
        if odometry:
            q_sent = [0.0, 0.0, 0.0, 0.0] if k % 997 == 500 else list(q)
            w.write(mav.odometry_encode(int(stamp * 1e6), M.MAV_FRAME_LOCAL_NED,
                                        M.MAV_FRAME_BODY_FRD, 0.0, 0.0, -5.0, q_sent, *v_body,
                                        *rates_frd[k], [math.nan] * 21,
                                        [math.nan] * 21, 0, 0, 100).pack(mav), wall)
        if k % every == 0:
            qs = quat_ned_frd_from_euler_enu(*sp[k])
            w.write(mav.attitude_target_encode(int(stamp * 1e3), 7, list(qs), 0.0, 0.0, 0.0,
                                               thrust).pack(mav), wall)
        if k % 20 == 0:
            w.write(mav.extended_sys_state_encode(0, 1 if tk < 2.0 else 2).pack(mav), wall)
    w.close()


@pytest.mark.parametrize("lockstepped", [False, True])
def test_a_synthetic_tlog_is_read_and_identified(tmp_path: Path, lockstepped: bool) -> None:
    """Lockstepped, the land detector's messages (which carry no time) are placed on the
    autopilot's clock by their place in the log, not by the log's wall clock."""
    log = tmp_path / "f.tlog"
    write_tlog(log, lockstepped=lockstepped)
    data = read_log(log)
    assert data.sp_source == "ATTITUDE_TARGET" and data.estimate_source == "ODOMETRY"
    assert not data.in_air[data.t_s < 1.9].any() and data.in_air[data.t_s > 2.1].all()
    # the body-axis velocity is turned into the world's (ENU; float32 on the wire; heading
    # 0.4 rad, so a transposed rotation would miss by 0.4 m/s)
    np.testing.assert_allclose(data.x[:, S.VEL], np.tile([-0.5, 1.0, 0.0], (len(data.t_s), 1)),
                               atol=1e-5)
    assert np.isfinite(data.x).all()  # the zero quaternions were dropped
    from offboard.identify import airborne_series, identify
    for axis, (ka, kr) in (("roll", (5.5, 25.0)), ("pitch", (5.5, 25.0)), ("yaw", (3.2, 4.7))):
        fit = fit_axis(airborne_series(data), axis)
        assert fit.ka_1_s.value == pytest.approx(ka, rel=0.03), axis
        assert fit.kr_rad_s.value == pytest.approx(kr, rel=0.1), axis
    ident = identify([data], G)
    assert ident.hover_thrust_norm.value == pytest.approx(0.5, rel=0.01)


def identify_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    code = cli.main(["identify", *args])
    out = capsys.readouterr()
    return code, out.out + out.err


def test_identify_refuses_bad_logs_naming_them(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "v.toml"
    code, text = identify_cli([str(tmp_path / "missing.tlog"), "--out", str(out)], capsys)
    assert code == 2 and "missing.tlog: no such log file" in text
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(b"\x00" * 64 + b"not mavlink" * 50)
    code, text = identify_cli([str(junk), "--out", str(out)], capsys)
    assert code == 2 and "junk.tlog" in text and "no MAVLink messages" in text
    ulg = tmp_path / "f.ulg"
    ulg.write_bytes(b"ULog\x01\x12\x35")
    code, text = identify_cli([str(ulg), "--out", str(out)], capsys)
    assert code == 2 and ".ulg" in text
    slow = tmp_path / "slow_target.tlog"  # PX4's default ATTITUDE_TARGET rate on a link
    write_tlog(slow, target_hz=10.0)
    code, text = identify_cli([str(slow), "--out", str(out)], capsys)
    assert code == 2 and "slow_target.tlog: no attitude setpoint fast enough" in text
    assert "(10 Hz)" in text
    reboot = tmp_path / "reboot.tlog"
    write_tlog(reboot, reboot=True)
    code, text = identify_cli([str(reboot), "--out", str(out)], capsys)
    assert code == 2 and "reboot.tlog" in text and "a reboot" in text
    full = tmp_path / "full_thrust.tlog"  # a thrust that cannot be normalized
    write_tlog(full, thrust=0.99)
    code, text = identify_cli([str(full), "--out", str(out)], capsys)
    assert code == 2 and "full_thrust.tlog" in text and "[0.05, 0.95]" in text
    no_est = tmp_path / "no_est.tlog"
    write_tlog(no_est, odometry=False)
    code, text = identify_cli([str(no_est), "--out", str(out)], capsys)
    assert code == 2 and "no_est.tlog" in text and "no state estimate" in text
    no_yaw = tmp_path / "no_yaw.tlog"
    write_tlog(no_yaw, excite=("roll", "pitch"))
    code, text = identify_cli([str(no_yaw), "--out", str(out)], capsys)
    assert code == 2 and "yaw is not excited" in text
    code, text = identify_cli([str(no_yaw), "--out", str(tmp_path / "v.txt")], capsys)
    assert code == 2 and "must end in .toml" in text
    assert not out.exists()  # nothing half-written


def test_sysid_flight_arguments_are_checked(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--traj", "sysid", "--duration", "30"]) == 2
    assert "shorter than the identification excitation" in capsys.readouterr().err
    assert cli.main(["--traj", "sysid", "--setpoint", "rates"]) == 2
    assert "--setpoint attitude only" in capsys.readouterr().err


def test_the_sysid_plan_excites_one_axis_at_a_time_within_its_limits() -> None:
    s = Sysid()
    t = np.arange(0.0, s.duration_s, DT)
    du = s.excitation_batch(t, G)
    assert (np.count_nonzero(du, axis=1) <= 1).all()  # one axis at a time
    for (axis, start, end), col in zip(s.segments(), (1, 2, 3, 0)):
        inside = (t >= start) & (t < end)
        assert np.abs(du[~inside, col]).max() == 0.0
        peak = s.peak(axis) * (G if axis == "thrust" else 1.0)
        assert np.abs(du[inside, col]).max() == pytest.approx(peak, rel=0.02)
    assert np.abs(du[:, 1:3]).max() <= math.radians(6.0) + 1e-12
    ref = s.sample(t)
    assert np.abs(ref.vel_enu_m_s[:, 0]).max() == pytest.approx(2.19 * s.drag_m / s.drag_s,
                                                               rel=0.01)
    np.testing.assert_allclose(ref.pos_enu_m[-1], s.pos_enu_m, atol=1e-9)  # back home


# -- the round trip through the mock ------------------------------------------------------

#: PX4 gains the mock flies, not the shipped file's: the inner loop differs
MOCK_PARAMS = """
[autopilot]
MC_ROLL_P = 5.0
MC_PITCH_P = 8.0
MC_YAW_P = 3.5
MC_ROLLRATE_P = 0.11
MC_PITCHRATE_P = 0.13
MC_YAWRATE_P = 0.3
"""
MASS_SCALE = 1.15
#: field-gps's estimator and radio, and its mean wind without the turbulence: identification is
#: flown in light air (docs/identify.md; in moderate turbulence the drag is not identified and
#: the report's interval says so)
WORLD = """
description = "field-gps estimate and radio, 3 m/s steady wind"
[wind]
mean_enu_m_s = [3.0, 0.0, 0.0]
turbulence = 0.0
[estimator]
preset = "gps"
[link]
loss = 0.2
burst_ms = 100.0
latency_ms = 50.0
jitter_ms = 10.0
"""


def run(args: list[str], timeout_s: float = 400.0) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-m", "offboard", *args], capture_output=True,
                          text=True, timeout=timeout_s, env=env, cwd=ROOT)


@pytest.mark.slow
def test_sysid_flight_identify_and_fly_round_trip(tmp_path: Path) -> None:
    """An identification flight with field-gps's estimate and radio in a steady wind, on a 15 %
    heavier mock with other PX4 gains; the identified constants against the mock's own step
    responses (within 15 %) and its hover thrust (within 3 %); then the helix flown on the
    identified file at least as well as on the shipped one."""
    sys.path.insert(0, str(Path(__file__).parent))
    from sysid_truth import hover_truth, truth
    params = tmp_path / "mock.toml"
    params.write_text(MOCK_PARAMS)
    world = tmp_path / "world.toml"
    world.write_text(WORLD)
    # seed 4: lockstepped, seed 3's radio draws hold a downlink fade of more than a second at
    # 52 s, and PX4's offboard-loss failsafe ends that excitation in Hold (as on a vehicle: the
    # app answers estimates, none came); the identification needs a whole excitation
    proc = run(["--traj", "sysid", "--mock-params", str(params), "--mass-scale", str(MASS_SCALE),
                "--scenario", str(world), "--seed", "4", "--speed", "max", "--log",
                str(tmp_path / "sysid"), "--no-plot", "--summary", str(tmp_path / "s.json")])
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads((tmp_path / "s.json").read_text())["ok"]
    vehicle = tmp_path / "identified.toml"
    proc = run(["identify", str(tmp_path / "sysid" / "flight.tlog"), "--out", str(vehicle)])
    assert proc.returncode == 0, proc.stderr[-2000:]
    report = json.loads((tmp_path / "identified-report" / "identify.json").read_text())
    assert (tmp_path / "identified-report" / "identify.png").stat().st_size > 10_000
    true = truth(tomllib.loads(MOCK_PARAMS)["autopilot"], MASS_SCALE)
    print("axis  ka id / truth  kr id / truth")
    low_vaf = []
    for axis, fit in true.items():
        got = report["axes"][axis]
        print(f"{axis:5s} {got['ka_1_s']['value']:.3f} / {fit.ka_1_s.value:.3f}  "
              f"{got['kr_rad_s']['value']:.2f} / {fit.kr_rad_s.value:.2f}  "
              f"VAF {got['vaf_angle']:.3f}")
        assert got["ka_1_s"]["value"] == pytest.approx(fit.ka_1_s.value, rel=0.15), axis
        assert got["kr_rad_s"]["value"] == pytest.approx(fit.kr_rad_s.value, rel=0.15), axis
        assert got["vaf_angle"] > 0.8, axis
        if got["vaf_angle"] <= 0.9:
            low_vaf.append(f"{axis} {got['vaf_angle']:.3f}")
    hover = report["thrust"]["hover_thrust_norm"]["value"]
    print(f"hover thrust {hover:.4f} / {hover_truth(MASS_SCALE):.4f}")
    assert hover == pytest.approx(hover_truth(MASS_SCALE), rel=0.03)
    rmse = {}
    for name, extra in (("shipped", []), ("identified", ["--vehicle", str(vehicle)])):
        summary = tmp_path / f"{name}.json"
        proc = run(["--traj", "helix", "--duration", "20", "--mock-params", str(params),
                    "--mass-scale", str(MASS_SCALE), "--speed", "max", "--no-plot", "--log",
                    str(tmp_path / name), "--summary", str(summary), *extra])
        assert proc.returncode == 0, proc.stderr[-2000:]
        s = json.loads(summary.read_text())
        assert s["ok"], s["reason"]
        rmse[name] = s["rmse_m"]
    print(f"helix rmse: shipped {rmse['shipped']:.6f} m, identified {rmse['identified']:.6f} m")
    assert rmse["identified"] <= rmse["shipped"]
    if low_vaf:  # a known limit, shown, not hidden: docs/identify.md "Over a lossy radio"
        pytest.xfail("VAF at most 0.9 on " + ", ".join(low_vaf) + ": PX4 sends ATTITUDE_TARGET "
                     "only on a new setpoint, so over this 20 % bursty radio the log misses "
                     "setpoints the vehicle flew")


def test_a_sysid_that_would_dip_below_the_floor_is_refused(tmp_path: Path) -> None:
    proc = run(["--traj", "sysid", "--takeoff-alt", "1.0", "--check", "--speed", "5",
                "--log", str(tmp_path / "log"), "--no-plot"])
    assert proc.returncode == 2
    assert "excitation height" in proc.stderr + proc.stdout
