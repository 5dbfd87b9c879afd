"""CSV references through the flight plan and its pre-flight check, as ``offboard --check`` runs
them (pure: flight_plan, check_plan, envelope with a FlightConfig; no autopilot): a wrapped
heading, a file that begins and ends in motion, the CSV's own time and line in a refusal, and
a spline that follows the data up to its ends.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from offboard.app import FlightConfig
from offboard.preflight import (CheckRow, FlightPlan, check_plan, describe, envelope,
                                flight_plan, violations)
from quadmodel import default_vehicle
from trajectories import Line, Trajectory
from trajectories.file import FileTrajectory

T0_S = 10.0  #: autopilot time of the take-off's start


def write_csv(path: Path, t: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray,
              yaw: np.ndarray, blank_before: int | None = None) -> Path:
    """A ``t,x,y,z,yaw`` file, with a blank line before sample ``blank_before`` if given."""
    rows = [f"{a:.6f},{b:.6f},{c:.6f},{d:.6f},{e:.6f}" for a, b, c, d, e in zip(t, x, y, z, yaw)]
    if blank_before is not None:
        rows.insert(blank_before, "")
    path.write_text("\n".join(["t,x,y,z,yaw", *rows]) + "\n", "utf-8")
    return path


def checked(trajectory: Trajectory, yaw0_rad: float = 0.0, **config: float
            ) -> tuple[FlightPlan, list[CheckRow]]:
    """The plan from the origin and its check rows against PX4's default limits."""
    cfg = FlightConfig(trajectory=trajectory, vehicle=default_vehicle(), **config)  # type: ignore[arg-type]
    plan = flight_plan(trajectory, origin_enu_m=np.zeros(3), yaw0_rad=yaw0_rad, t0_s=T0_S,
                       takeoff_alt_m=cfg.takeoff_alt_m, takeoff_speed_m_s=cfg.takeoff_speed_m_s,
                       duration_s=cfg.duration_s, ramp_s=cfg.ramp_s, hold_s=cfg.hold_s)
    veh = cfg.vehicle.vehicle
    return plan, check_plan(plan, envelope(cfg, {}), mass_kg=veh.mass_kg,
                            gravity_m_s2=veh.gravity_m_s2, hover_thrust=0.5,
                            origin_enu_m=np.zeros(3))


def peak_acceleration(plan: FlightPlan) -> float:
    """Largest |a| of the plan's reference, sampled at 1 kHz from the take-off to the end."""
    ref = plan.sample(np.arange(plan.t0_s, plan.end_s, 1e-3))
    return float(np.max(np.linalg.norm(ref.acc_enu_m_s2, axis=1)))


def row(rows: list[CheckRow], name: str) -> CheckRow:
    return next(r for r in rows if r.name == name)


def test_a_wrapped_steady_turn_across_pi_passes_the_check(tmp_path: Path) -> None:
    # a 5 m circle at 0.2 rad/s, sampled every 0.5 s, heading along it wrapped to (-pi, pi]:
    # it crosses +-pi twice (the spline through the wrap asked for 840 deg/s)
    t = np.arange(0.0, 40.0 + 1e-9, 0.5)
    yaw0 = 3.0
    heading = yaw0 + 0.2 * t
    wrapped = np.angle(np.exp(1j * heading))
    assert np.sum(np.abs(np.diff(wrapped)) > math.pi) == 2
    path = write_csv(tmp_path / "turn.csv", t, 5.0 * np.sin(0.2 * t), 5.0 * (1 - np.cos(0.2 * t)),
                     np.full_like(t, 2.0), wrapped)
    plan, rows = checked(FileTrajectory.load(path), yaw0_rad=yaw0)  # no turn in the take-off
    assert not violations(rows), [describe(r) for r in violations(rows)]
    assert row(rows, "yaw rate").value == pytest.approx(math.degrees(0.2), rel=1e-3)
    ref = plan.sample(np.arange(plan.track_start_s, plan.end_s, 0.01))
    assert np.all(np.diff(ref.yaw_rad) >= 0.0)  # one steady turn, never turning back
    assert ref.yaw_rad[-1] - ref.yaw_rad[0] == pytest.approx(0.2 * 40.0, abs=1e-6)


@pytest.mark.parametrize("duration_s", [60.0, 8.0])  # past the file's end; within it
def test_a_csv_beginning_and_ending_at_3_m_s_is_flown_rest_to_rest_braking_like_the_builtins(
        tmp_path: Path, duration_s: float) -> None:
    t = np.arange(0.0, 12.0 + 1e-9, 0.1)
    path = write_csv(tmp_path / "moving.csv", t, 3.0 * t, np.zeros_like(t),
                     np.full_like(t, 2.0), np.zeros_like(t))
    plan, rows = checked(FileTrajectory.load(path), duration_s=duration_s)
    assert not violations(rows), [describe(r) for r in violations(rows)]
    # a built-in at the same speed, started and stopped in motion by the plan (8 s of 33 s)
    line_plan, _ = checked(Line((0.0, 0.0, 2.0), (100.0, 0.0, 2.0), 3.0), duration_s=8.0)
    builtin = peak_acceleration(line_plan)
    # the smootherstep clock's peak s'' is 15 / (8 ramp_s): (15/8) v / ramp_s = 1.875 m/s^2
    assert builtin == pytest.approx(15.0 / 8.0 * 3.0 / 3.0, rel=1e-3)
    assert peak_acceleration(plan) <= builtin * (1.0 + 1e-6)  # clamped: 104 m/s^2 (or 3.3)
    for t_rest in (plan.track_start_s, plan.end_s):
        assert np.allclose(plan.point(t_rest).vel_enu_m_s, 0.0, atol=1e-12)
    if duration_s > 12.0:  # the file's own stop: at rest on its last row, and held there
        end = plan.point(plan.end_s).pos_enu_m
        start = plan.point(plan.track_start_s).pos_enu_m
        assert end[0] - start[0] == pytest.approx(36.0, abs=1e-9)


def test_a_violation_names_the_csv_time_and_line(tmp_path: Path) -> None:
    # a 1.5 rad turn in 0.4 s centred on the file's t = 112.30 s (sample 246, line 249: the
    # header, 246 rows before it and a blank line); the heading rate peaks at 7.5 rad/s there
    t = np.arange(0.0, 20.0 + 1e-9, 0.05)
    yaw = 0.75 * (1.0 + np.tanh((t - 12.3) / 0.1))
    path = write_csv(tmp_path / "path.csv", 100.0 + t, 0.5 * t, np.zeros_like(t),
                     np.full_like(t, 2.0), yaw, blank_before=30)
    traj = FileTrajectory.load(path)
    plan, rows = checked(traj)
    bad = violations(rows)
    assert [r.name for r in bad] == ["yaw rate"]
    message = describe(bad[0])
    m = re.search(r"at t = (\d+\.\d\d) s of the flight \(CSV t = (\d+\.\d\d) s, near line "
                  r"(\d+) of (.+?)\) is above", message)
    assert m, message
    # plan time: take-off, settle, the smooth start's delay ramp_s / 2, then the file's clock
    flight_t = plan.track_start_s - plan.t0_s + 3.0 / 2.0 + 12.3
    assert float(m[1]) == pytest.approx(flight_t, abs=0.011)
    assert float(m[2]) == pytest.approx(112.3, abs=0.011)
    assert int(m[3]) == 249 and m[4] == str(path)
    assert path.read_text().splitlines()[248].startswith("112.300000,")
    # the take-off and a built-in trajectory have no such words
    assert all(not r.where for r in rows if T0_S + r.t_s < plan.track_start_s)
    _, line_rows = checked(Line(speed_m_s=20.0))
    assert all(not r.where for r in line_rows) and violations(line_rows)


def test_the_spline_follows_the_data_up_to_its_ends(tmp_path: Path) -> None:
    t = np.arange(0.0, 10.0 + 1e-9, 0.25)
    x, y, z, yaw = 3.0 * t + 0.5 * np.sin(t), np.cos(t), 2.0 + 0.1 * t, 0.3 * t
    traj = FileTrajectory.load(write_csv(tmp_path / "ref.csv", t, x, y, z, yaw))
    data = np.stack([x, y, z, yaw], axis=1)
    assert np.allclose(traj.spline(t), data, atol=1e-6)  # every sample (6 decimals in the file)
    played = t <= t[-1] - traj.ramp_s / 2.0  # before the file's own smooth stop: its own clock
    ref = traj.sample(t[played])
    assert np.allclose(ref.pos_enu_m, data[played, :3], atol=1e-6)
    assert np.allclose(ref.yaw_rad, data[played, 3], atol=1e-6)
    # the end velocities are the data's slope (3 + 0.5 cos t, -sin t, 0.1), not zero
    for t_end, vel in ((0.0, traj.sample(0.0).vel_enu_m_s), (10.0, traj.spline(10.0, 1)[:3])):
        assert np.allclose(vel, [3.0 + 0.5 * math.cos(t_end), -math.sin(t_end), 0.1],
                           atol=1e-2), (t_end, vel)
    # at rest on the last sample from duration_s = 10 + ramp_s / 2 on; at the first before 0
    for t_out, i in ((traj.duration_s, -1), (traj.duration_s + 50.0, -1), (-5.0, 0)):
        p = traj.point(t_out)
        assert np.allclose(p.pos_enu_m, data[i, :3], atol=1e-6)
        assert p.vel_enu_m_s == p.acc_enu_m_s2 == (0.0, 0.0, 0.0) and p.yaw_rate_rad_s == 0.0



def test_a_csv_flight_lasts_the_file_to_rest_and_its_flight_files_ramp_is_the_files_stop(
        tmp_path: Path) -> None:
    """offboard --traj FILE.csv flies the whole file to rest on its last row by default (not
    the built-ins' 60 s), --duration still rules, and a flight file's ramp_s is the file's stop
    as well as the flight's start."""
    from offboard import cli
    t = np.linspace(0.0, 100.0, 201)
    csv = write_csv(tmp_path / "path.csv", t, 0.05 * t, 0 * t, 2.0 + 0 * t, 0 * t)

    def config(*argv: str) -> FlightConfig:
        return cli.flight_config(cli._parser().parse_args(["--traj", *argv]))[0]

    flown = config(str(csv))
    assert isinstance(flown.trajectory, FileTrajectory)
    assert flown.duration_s == pytest.approx(100.0 + 1.5)  # the span and half the 3 s stop
    assert config(str(csv), "--duration", "20").duration_s == 20.0
    flight = tmp_path / "flight.toml"
    flight.write_text('[trajectory]\nfile = "path.csv"\n[flight]\nramp_s = 6\n', "utf-8")
    ramped = config(str(flight))
    assert isinstance(ramped.trajectory, FileTrajectory)
    assert ramped.ramp_s == 6.0 and ramped.trajectory.ramp_s == 6.0
    assert ramped.duration_s == pytest.approx(100.0 + 3.0)
