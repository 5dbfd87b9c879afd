"""The mock-autopilot command line: argument errors, the params file, --log and clean exits."""

from __future__ import annotations

import asyncio
import os
import signal
import sys
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

from mock_autopilot import cli
from mock_client import Client

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(("args", "named"), [
    (["--speed", "-1"], "--speed"),
    (["--speed", "nan"], "--speed"),
    (["--udp", "0"], "--udp"),
    (["--udp", "70000"], "--udp"),
    (["--udp", "1", "--connect", "udpin:0.0.0.0:1"], "--connect"),
    (["--connect", "carrier-pigeon:1"], "--connect"),
    (["--wind", "1,2"], "--wind"),
    (["--wind", "1,2,inf"], "--wind"),
    (["--home", "95,8,400"], "--home"),
    (["--mass-scale", "0"], "--mass-scale"),
    (["--sysid", "300"], "--sysid"),
    (["--seed", "x"], "--seed"),
    (["--vehicle", "no_such_vehicle"], "--vehicle"),
    (["--params", "/nonexistent/params.toml"], "--params"),
    (["--frobnicate"], "--frobnicate"),
])
def test_bad_arguments_exit_2_naming_the_argument(
        args: list[str], named: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(args)
    assert exc.value.code == 2
    assert named in capsys.readouterr().err


@pytest.mark.parametrize(("text", "named"), [
    ("[autopilot]\nCOM_OF_LOSS_T = 100.0\n", "COM_OF_LOSS_T"),
    ("[autopilot]\nNO_SUCH_PARAM = 1\n", "NO_SUCH_PARAM"),
    ("[autopilot]\nCOM_OBL_RC_ACT = 1.5\n", "COM_OBL_RC_ACT"),
    ("[vehicle]\nmass_kg = 1.0\n", "missing field"),
    ("[wheels]\nn = 4\n", "wheels"),
    ("[autopilot\n", "not valid TOML"),
])
def test_bad_params_file_exits_2_naming_the_entry(
        tmp_path: Path, text: str, named: str, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "params.toml"
    path.write_text(text, "utf-8")
    with pytest.raises(SystemExit) as exc:
        cli.main(["--params", str(path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--params" in err and named in err and str(path) in err


def test_params_file_sets_vehicle_and_autopilot(tmp_path: Path) -> None:
    path = tmp_path / "params.toml"
    path.write_text("""
[vehicle]
mass_kg = 1.0
arm_m = 0.2
inertia_kg_m2 = [0.025, 0.025, 0.03]
rotor_inertia_kg_m2 = 2.8e-5
thrust_coeff_n_s2 = 5.0e-5
torque_coeff_n_m_s2 = 1.0e-6
trans_drag_n_s_m = [0.1, 0.1, 0.1]
rot_drag_n_m_s = [0.0, 0.0, 0.0]
rotor_force_max_n = 5.0
gravity_m_s2 = 9.81
motor_time_constant_s = 0.05

[autopilot]
COM_OF_LOSS_T = 2.5
COM_OBL_RC_ACT = 4
MPC_THR_HOVER = 0.49
""", "utf-8")
    parser = cli.build_parser()
    cfg = cli.build_config(parser.parse_args(["--params", str(path), "--udp", "14600"]), parser)
    assert cfg.vehicle is not None and cfg.vehicle.mass_kg == 1.0
    assert cfg.autopilot_params == {"COM_OF_LOSS_T": 2.5, "COM_OBL_RC_ACT": 4,
                                    "MPC_THR_HOVER": 0.49}
    assert (cfg.link, cfg.lock_peer) == ("udpout:127.0.0.1:14600", True)
    default = cli.build_config(parser.parse_args([]), parser)
    assert default.vehicle is None and default.link == "udpout:127.0.0.1:14540"


async def _run_mock(*args: str) -> asyncio.subprocess.Process:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return await asyncio.create_subprocess_exec(
        sys.executable, "-m", "mock_autopilot", *args, stdin=asyncio.subprocess.DEVNULL,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE, env=env)


async def _exit(proc: asyncio.subprocess.Process, sig: int) -> tuple[int, str]:
    proc.send_signal(sig)
    async with asyncio.timeout(15):
        _, err = await proc.communicate()
    assert proc.returncode is not None
    return proc.returncode, err.decode()


@pytest.mark.asyncio
async def test_log_writes_a_tlog_of_both_directions_and_sigterm_exits_cleanly(
        tmp_path: Path) -> None:
    client = await Client.listen()
    proc = await _run_mock("--udp", str(client.port), "--speed", "5", "--log", str(tmp_path))
    try:
        await client.heartbeat(timeout_s=20)
        client.send(M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
        assert await client.command(M.MAV_CMD_REQUEST_MESSAGE,
                                    M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
        await client.wait_sim(0.5)
        rc, err = await _exit(proc, signal.SIGTERM)
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        await client.close()
    assert rc == 0, err
    assert "stopped at sim" in err
    logs = list(tmp_path.glob("*.tlog"))
    assert len(logs) == 1
    log = mavutil.mavlink_connection(str(logs[0]))
    sources: dict[int, set[str]] = {}
    while (msg := log.recv_match()) is not None:
        sources.setdefault(msg.get_srcSystem(), set()).add(msg.get_type())
    log.close()
    assert {"HEARTBEAT", "COMMAND_ACK", "AUTOPILOT_VERSION", "ATTITUDE"} <= sources[1]
    assert {"HEARTBEAT", "COMMAND_LONG"} <= sources[245]


@pytest.mark.asyncio
async def test_sigint_exits_cleanly() -> None:
    proc = await _run_mock("--connect", "udpin:127.0.0.1:0", "--speed", "2")
    try:
        assert proc.stderr is not None
        async with asyncio.timeout(20):
            line = await proc.stderr.readline()
        assert b"PX4 mock sysid 1" in line
        rc, err = await _exit(proc, signal.SIGINT)
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    assert rc == 0, err
    assert "Traceback" not in err
