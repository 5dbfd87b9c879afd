"""The position baseline as a setpoint kind, and ``offboard compare`` (two processes per flight,
MAVLink on loopback, seeded worlds)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M
from test_offboard_app import Harness, run_cli

from offboard.setpoints import position_setpoint
from trajectories import Helix


def test_position_setpoint_is_the_reference_in_ned() -> None:
    sp = position_setpoint(np.array([1.0, 2.0, 3.0]), np.array([0.5, -0.5, 0.1]),
                           np.array([0.0, 1.0, -2.0]), 0.3, 0.3)
    assert sp.pos_ned_m.tolist() == [2.0, 1.0, -3.0]  # north, east, down
    assert sp.vel_ned_m_s.tolist() == [-0.5, 0.5, -0.1]
    assert sp.acc_ned_m_s2.tolist() == [1.0, 0.0, 2.0]
    # ENU heading 0.3 rad (from east towards north) is NED 90 - 17.2 deg (from north, clockwise)
    assert sp.yaw_rad == pytest.approx(np.pi / 2 - 0.3)
    assert sp.yaw_rate_rad_s == pytest.approx(-0.3)  # turning left: negative about NED down
    assert position_setpoint(np.zeros(3), np.zeros(3), np.zeros(3), -2.0, 0.0).yaw_rad == \
        pytest.approx(np.pi / 2 + 2.0 - 2 * np.pi)  # wrapped to (-pi, pi]
    assert sp.type_mask == 0  # position, velocity, acceleration, yaw and yaw rate all used
    with pytest.raises(ValueError, match="non-finite"):
        position_setpoint(np.array([np.nan, 0, 0]), np.zeros(3), np.zeros(3), 0.0, 0.0)


@pytest.mark.asyncio
async def test_the_baseline_flies_on_the_autopilots_position_controller(tmp_path: Path) -> None:
    async with Harness(tmp_path, setpoint="position", trajectory=Helix(), duration_s=8.0) as h:
        await h.until(lambda: h.flight.phase == "track")
        attitude_before = h.mock.endpoint.stats.by_type.get("SET_ATTITUDE_TARGET", 0)
        target_interval_us = h.mock.telemetry.interval_us(M.MAVLINK_MSG_ID_ATTITUDE_TARGET)
        result = await h.result()
        sent = result.summary["setpoints_sent"]
        by_type = h.mock.endpoint.stats.by_type
        # every setpoint the app sent reaches the mock (loopback): awaited, then told by kind
        await h.until(lambda: by_type.get("SET_POSITION_TARGET_LOCAL_NED", 0)
                      + by_type.get("SET_ATTITUDE_TARGET", 0) >= sent)
    assert result.ok and result.summary["landed"], result.reason
    assert by_type.get("SET_ATTITUDE_TARGET", 0) == attitude_before  # none while tracking
    # the rest were position setpoints: how many depends on how many estimates the machine let
    # the app act on (836 of them, or more than 1500 when quiet), not on the controller
    assert by_type.get("SET_POSITION_TARGET_LOCAL_NED", 0) == sent - attitude_before > 0
    # PX4's cascade has no drag feed-forward: it lags the helix (docs/controller.md)
    assert 0.05 < result.summary["rmse_m"] < 1.0
    assert result.summary["ss_error"]["psi"] < 0.05  # the heading follows (yaw and its rate)
    assert result.summary["config"]["setpoint"] == "position"
    assert target_interval_us == 20000  # the autopilot's attitude target, logged at 50 Hz


@pytest.mark.slow
def test_compare_flies_each_controller_in_the_same_world(tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    proc = run_cli(["compare", "--traj", "helix", "--scenario", "gusty", "--controllers",
                    "lqi,position", "--duration", "10", "--speed", "max", "--seed", "3",
                    "--out", str(out)], timeout_s=300.0)
    assert proc.returncode == 0, proc.stderr
    data = json.loads((out / "compare.json").read_text())
    c = data["controllers"]
    assert set(c) == {"lqi", "position"} and c["lqi"]["ok"] and c["position"]["ok"]
    assert set(c["lqi"]) >= {"ok", "rmse_m", "max_error_m", "ss_error"}
    assert c["lqi"]["rmse_m"] < c["position"]["rmse_m"]
    for name in ("path.png", "error.png", "attitude.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    assert "| lqi |" in (out / "compare.md").read_text()
    assert "--seed 3" in data["commands"]["position"] and "--scenario gusty" in \
        data["commands"]["lqi"]


@pytest.mark.parametrize("args, needle", [
    (["compare", "--controllers", "lqi,pid"], "--controllers"),
    (["compare", "--scenario", "hurricane"], "hurricane"),
    (["compare", "--traj", "spiral"], "spiral"),
])
def test_compare_refuses_bad_input(tmp_path: Path, args: list[str], needle: str) -> None:
    proc = run_cli([*args, "--out", str(tmp_path / "o")], timeout_s=60.0)
    assert proc.returncode == 2
    assert needle in proc.stderr


@pytest.mark.parametrize("earlier", ["compare.json", "lqi/summary.json", "position/flight.tlog"])
def test_compare_refuses_an_out_folder_of_an_earlier_run(tmp_path: Path, earlier: str) -> None:
    """A second comparison into the same --out would merge with or overwrite the first: it is
    refused before anything flies, naming the folder and what it holds."""
    out = tmp_path / "cmp"
    (out / earlier).parent.mkdir(parents=True, exist_ok=True)
    (out / earlier).write_text("{}")
    proc = run_cli(["compare", "--traj", "hover", "--controllers", "lqi,position",
                    "--out", str(out)], timeout_s=60.0)
    assert proc.returncode == 2, proc.stderr
    assert "--out" in proc.stderr and str(out / earlier) in proc.stderr, proc.stderr
    assert (out / earlier).read_text() == "{}"  # untouched
    assert not (out / "lqi" / "flight.csv").exists()  # nothing flew


@pytest.mark.slow
@pytest.mark.parametrize("controller, flag", [("lqi", []), ("position", ["--setpoint", "position"])])
def test_in_process_flight_agrees_with_the_mavlink_one(tmp_path: Path, controller: str,
                                                       flag: list[str]) -> None:
    """The campaign's reference path (the mock's core and the app's controller, no MAVLink)
    against the same flight over MAVLink: the link's delay is the only difference. The plant is
    15 % heavier than the file and the app's hover thrust the file's (0.5), so the tracking error
    is the model's, centimetres, not the millimetres of the link's timing."""
    from campaign.inprocess import CaseConfig, fly_case
    from quadmodel import default_vehicle
    summary = tmp_path / "s.json"
    proc = run_cli(["--traj", "helix", "--duration", "15", "--speed", "max", "--mass-scale", "1.15",
                    "--hover-thrust", "0.5", *flag, "--summary", str(summary), "--log",
                    str(tmp_path / "log"), "--no-plot"])
    assert proc.returncode == 0, proc.stderr
    mavlink = json.loads(summary.read_text())
    inproc = fly_case(CaseConfig(Helix(), default_vehicle(), controller=controller,
                                 duration_s=15.0, mass_scale=1.15, hover_thrust=0.5))
    print(f"{controller}: rmse over MAVLink {mavlink['rmse_m']:.4f} m, in-process "
          f"{inproc['rmse_m']:.4f} m")
    assert inproc["ok"]
    assert inproc["rmse_est_m"] == pytest.approx(mavlink["rmse_m"], rel=0.15)
