"""The lockstep between the mock's world and its MAVLink peer (mock_autopilot.runner): the boot
hold, one lock point per estimate, a lost answer and the offboard-loss failsafe in simulated
time, the command lines that turn it on, and the contract it exists for: the same seed,
scenario and command give the same flight at any speed bound and any load of the machine.
"""

from __future__ import annotations

import contextlib
import json
import math
import multiprocessing
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from mock_client import Client, attitude_target
from pymavlink.dialects.v20 import common as M

from mavio import Px4Mode
from mock_autopilot import cli as mock_cli
from mock_autopilot.runner import MockAutopilot, MockConfig
from offboard import cli as offboard_cli
from offboard.embedded import EmbeddedMock

ROOT = Path(__file__).resolve().parents[1]


def _burn() -> None:
    while True:
        pass


@contextlib.contextmanager
def cpu_burners(n: int) -> Iterator[None]:
    """n processes spinning on the CPU while the block runs (a loaded machine)."""
    procs = [multiprocessing.get_context("spawn").Process(target=_burn, daemon=True)
             for _ in range(n)]
    for p in procs:
        p.start()
    try:
        yield
    finally:
        for p in procs:
            p.terminate()
            p.join()


async def lockstepped(**config: Any) -> tuple[MockAutopilot, Client]:
    client = await Client.listen()
    mock = MockAutopilot(MockConfig(link=f"udpout:127.0.0.1:{client.port}", lock_peer=True,
                                    lockstep=True, speed=math.inf, **config))
    await mock.start()
    return mock, client


@pytest.mark.asyncio
async def test_the_boot_hold_keeps_the_clock_until_the_first_setpoint() -> None:
    """A client setting up (heartbeats, a parameter read) meets a world held at 0 s however
    long it takes; its first setpoint starts the clock."""
    mock, client = await lockstepped(lockstep_patience_s=30.0)
    try:
        await client.heartbeat(timeout_s=10.0)
        client.send(M.MAVLink_param_request_read_message(1, 1, b"MPC_XY_VEL_MAX", -1))
        await client.wait_type("PARAM_VALUE", timeout_s=10.0)
        await client.heartbeat(timeout_s=10.0)  # a wall second later: the beat goes on
        assert mock.vehicle.t_s == 0.0 and mock.stats.steps == 0
        client.setpoint = lambda: attitude_target(0.0)
        client.setpoint_period_ms = 1
        client.send(attitude_target(0.0))
        await client.wait_sim(1.0, timeout_s=20.0)
        assert mock.vehicle.t_s >= 1.0
    finally:
        await mock.stop()
        await client.close()


@pytest.mark.parametrize("streams_on_contact", [False, True])
@pytest.mark.asyncio
async def test_a_peer_known_at_boot_reads_each_estimate_once(streams_on_contact: bool) -> None:
    """A link whose peer is known before the boot (udpout, or a client quicker than the mock's
    start) gets the boot hold's first estimate once: the streams of the boot instant are not
    sent ahead of the hold's snapshot. A client that answers every ODOMETRY it reads would
    otherwise answer the same estimate twice and run one answer ahead of the lock points, its
    commands handled at a lock point that depends on the machine's timing."""
    mock, client = await lockstepped(lockstep_patience_s=30.0,
                                     streams_on_contact=streams_on_contact)
    client.keep.add("ODOMETRY")
    try:
        await client.heartbeat(timeout_s=10.0)
        client.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID,
                                                0, 0, 0, 3))
        first = await client.wait_type("ODOMETRY", timeout_s=10.0)
        assert first.time_usec == 0 and mock.vehicle.t_s == 0.0
        client.send(attitude_target(0.0))  # the answer: the clock starts
        later = await client.wait_type("ODOMETRY", lambda m: m.time_usec > 0, timeout_s=10.0)
        stamps = [m.time_usec for m in client.history["ODOMETRY"]]
        assert stamps == [0, later.time_usec], stamps
        c = mock.counters()["lockstep"]
        assert c["lock_points"] == 1 and c["lost_answers"] == 0, c
    finally:
        await mock.stop()
        await client.close()


@pytest.mark.asyncio
async def test_each_estimate_waits_for_its_answer_and_a_lost_one_lets_go_to_the_failsafe(
        ) -> None:
    """A client that answers every estimate: each is a lock point, each answered. It stops
    answering in OFFBOARD: the mock counts one lost answer after its patience, runs free, and
    PX4's offboard-loss failsafe follows COM_OF_LOSS_T after the last setpoint in simulated
    time, as on a vehicle."""
    mock, client = await lockstepped(lockstep_patience_s=0.3)
    try:
        await client.heartbeat(timeout_s=10.0)
        client.setpoint = lambda: attitude_target(0.72)  # about the hover thrust
        client.setpoint_period_ms = 1  # with every timed message: each estimate answered
        client.send(attitude_target(0.72))
        await client.wait_sim(0.5, timeout_s=20.0)
        assert await client.set_mode(*Px4Mode.OFFBOARD.value) == M.MAV_RESULT_ACCEPTED
        assert await client.arm() == M.MAV_RESULT_ACCEPTED
        await client.wait_sim(2.0, timeout_s=20.0)
        c = mock.counters()["lockstep"]
        # ODOMETRY at PX4's 30 Hz: every lock point answered (but the one open now)
        assert c["lost_answers"] == 0 and c["lock_points"] - 1 <= c["answers"], c
        assert c["lock_points"] >= 2.0 * 30, c
        client.setpoint = None  # the client hangs
        t_last_s = mock.vehicle.t_s
        await client.heartbeat(lambda m: m.custom_mode != Px4Mode.OFFBOARD.custom_mode,
                               timeout_s=20.0)
        c = mock.counters()["lockstep"]
        assert c["lost_answers"] == 1, c
        loss_s = mock.params.getf("COM_OF_LOSS_T")
        # the failsafe at the last setpoint + COM_OF_LOSS_T of the world's clock, give or take
        # the lock point it was waiting at (an estimate period) and the 1 Hz heartbeat
        assert mock.vehicle.nav_state != Px4Mode.OFFBOARD
        assert t_last_s + loss_s - 0.05 <= mock.vehicle.t_s <= t_last_s + loss_s + 1.1
    finally:
        await mock.stop()
        await client.close()


def test_the_command_lines_turn_it_on() -> None:
    parser = mock_cli.build_parser()
    cfg = mock_cli.build_config(parser.parse_args(
        ["--lockstep", "--lockstep-patience", "0.5", "--speed", "max"]), parser)
    assert cfg.lockstep and cfg.lockstep_patience_s == 0.5 and cfg.speed == math.inf
    default = mock_cli.build_config(parser.parse_args([]), parser)
    assert not default.lockstep and default.speed == 1.0
    with pytest.raises(SystemExit):
        parser.parse_args(["--speed", "fast"])
    app = offboard_cli._parser()
    assert app.parse_args(["--speed", "max"]).speed == math.inf
    assert app.parse_args([]).lockstep  # the embedded mock's default
    assert not app.parse_args(["--no-lockstep"]).lockstep
    on = EmbeddedMock(14550, speed=math.inf).args
    assert "--lockstep" in on and on[on.index("--speed") + 1] == "max"
    assert "--lockstep" not in EmbeddedMock(14550, speed=5.0, lockstep=False).args


def fly(tmp_path: Path, name: str, speed: str, *extra: str) -> dict[str, Any]:
    """One embedded flight (lockstepped, its default): the summary."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    summary = tmp_path / f"{name}.json"
    proc = subprocess.run(
        [sys.executable, "-m", "offboard", "--traj", "helix", "--duration", "5", "--scenario",
         "field-gps", "--seed", "3", "--speed", speed, "--no-plot", "--log",
         str(tmp_path / name), "--summary", str(summary), *extra],
        capture_output=True, text=True, timeout=600, env=env, cwd=ROOT, check=False)
    assert summary.exists(), proc.stderr[-2000:]
    result: dict[str, Any] = json.loads(summary.read_text("utf-8"))
    return result


@pytest.mark.slow
def test_the_same_flight_at_every_speed_and_any_load(tmp_path: Path) -> None:
    """field-gps (a lossy, late radio, a drifting estimate, turbulence), seed 3: at --speed 5,
    at --speed max, and at --speed max with two CPU-burning processes beside it, the rmse, the
    largest error and the setpoint count are the same to the last bit."""
    runs = {"speed 5": fly(tmp_path, "s5", "5"), "max": fly(tmp_path, "max", "max")}
    with cpu_burners(2):
        runs["max, loaded"] = fly(tmp_path, "loaded", "max")
    figures = {k: (s["ok"], s["rmse_m"], s["max_error_m"], s["setpoints_sent"])
               for k, s in runs.items()}
    assert all(f[0] for f in figures.values()), {k: s["reason"] for k, s in runs.items()}
    assert len(set(figures.values())) == 1, figures
    # the radio's losses left the same estimates out of every run (loop.degraded may add the
    # machine's wall-clock p99 behind a jittery radio, which cost the flight nothing)
    shares = {s["loop"]["degraded"].split(";")[0] if s["loop"]["degraded"] else None
              for s in runs.values()}
    assert len(shares) == 1, runs


@pytest.mark.asyncio
async def test_a_lost_command_is_sent_again_a_second_of_the_autopilots_clock_later(
        tmp_path: Path) -> None:
    """The app's command re-send waits 1 s of the autopilot's clock, not of ours: lockstepped
    at full speed (tens of simulated seconds per wall second) the second OFFBOARD request
    reaches the world 1 s after the first, as on a vehicle."""
    from test_offboard_app import Harness
    async with Harness(tmp_path, duration_s=2.0) as h:
        handlers = h.mock.handlers
        assert handlers is not None
        original = handlers.handle
        heard_s: list[float] = []

        def handle(msg: Any) -> Any:
            if (msg.get_type() == "COMMAND_LONG" and msg.command == M.MAV_CMD_DO_SET_MODE
                    and (int(msg.param2), int(msg.param3)) == Px4Mode.OFFBOARD.value):
                heard_s.append(h.mock.vehicle.t_s)
                if len(heard_s) == 1:
                    return None  # lost: no mode change, no ACK
            return original(msg)

        handlers.handle = handle  # type: ignore[method-assign]
        result = await h.result()
    assert result.ok, result.reason
    assert len(heard_s) >= 2, heard_s
    # 1 s of the world's clock after the newest estimate the app had when it sent the first
    # (up to a period behind the world), seen at an estimate and heard at the next lock point:
    # 1 s and up to three 20 ms periods (a re-send timed on our clock came 10-30 s later)
    assert 1.0 <= heard_s[1] - heard_s[0] <= 1.0 + 3 * 0.02 + 1e-6, heard_s
