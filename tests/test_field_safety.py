"""Field safety of the flight app: honest outcomes, the pre-flight check, estimator resets, shared
links, ACK matching, signing. Each failure path runs the app against an in-process mock on
loopback (port 0), or the command line with its embedded mock; waits are on conditions.
"""

from __future__ import annotations

import asyncio
import json
import math
import re
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M
from test_offboard_app import ROOT, SPEED, Harness, gust_from_west, mode_requests, run_cli

from mavio import Px4Mode, open_endpoint
from mavio.signing import load_key
from mock_autopilot.scenario import load_scenario, parse_scenario
from offboard.preflight import check_plan, envelope, flight_plan, violations
from quadmodel import default_vehicle
from trajectories import Helix, Hover, Lissajous

FORCE_DISARM = 21196.0  #: MAV_CMD_COMPONENT_ARM_DISARM param2 that disarms in the air


async def second_client(h: Harness, sysid: int = 255, compid: int = 190) -> Any:
    """Another sender on the mock's link (a GCS): its own endpoint, to the mock's port."""
    assert h.mock.endpoint is not None and h.mock.endpoint.local_address is not None
    return await open_endpoint(f"udpout:127.0.0.1:{h.mock.endpoint.local_address[1]}",
                               source_system=sysid, source_component=compid)


def command(ep: Any, cmd: int, *params: float) -> None:
    p = list(params) + [0.0] * (7 - len(params))
    ep.send(M.MAVLink_command_long_message(1, 1, cmd, 0, *p))


# -- honest outcomes --------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_kill_switch_in_flight_ends_the_flight_not_ok(tmp_path: Path) -> None:
    async with Harness(tmp_path) as h:
        await h.until(lambda: h.flight.phase == "track")
        gcs = await second_client(h)
        command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE_DISARM)
        result = await h.result()
        gcs.close()
    assert not result.ok and result.exit_code == 1
    assert re.search(r"disarmed in flight at t \d+\.\d\d s \(track\)", result.reason), \
        result.reason
    assert not result.summary["landed"]  # it fell: the app never saw a landing
    assert Px4Mode.LAND not in mode_requests(h.tlog)  # hands off: nothing to command


@pytest.mark.asyncio
async def test_tracking_lost_holds_then_lands(tmp_path: Path) -> None:
    async with Harness(tmp_path, mock={"scenario": gust_from_west(6.0)}, max_error_m=0.2) as h:
        result = await h.result()
    assert not result.ok and "tracking lost" in result.reason
    assert result.summary["landed"]
    assert mode_requests(h.tlog)[-2:] == [Px4Mode.HOLD, Px4Mode.LAND]


@pytest.mark.asyncio
async def test_a_motor_out_ends_the_flight_on_tilt(tmp_path: Path) -> None:
    fault = parse_scenario("[power]\nmotor_faults = [{ t_s = 12.0, motor = 1, "
                           "efficiency = 0.0 }]\n", "test", "motor-out")
    async with Harness(tmp_path, mock={"scenario": fault}) as h:
        result = await h.result()
    print(f"motor out: {result.reason}")
    assert not result.ok
    assert "tilt" in result.reason and "exceeds the limit" in result.reason, result.reason


@pytest.mark.asyncio
async def test_already_armed_is_refused(tmp_path: Path) -> None:
    async with Harness(tmp_path) as h:
        assert h.mock.vehicle.arm(True, True) == M.MAV_RESULT_ACCEPTED  # armed by someone else
        result = await h.result()
    assert not result.ok and "already armed" in result.reason
    assert Px4Mode.OFFBOARD not in mode_requests(h.tlog)


@pytest.mark.asyncio
async def test_denied_arming_fails_with_the_autopilots_text(tmp_path: Path) -> None:
    async with Harness(tmp_path) as h:
        handlers = h.mock.handlers
        assert handlers is not None
        original = handlers.handle

        def handle(msg: Any) -> Any:
            if msg.get_type() == "COMMAND_LONG" and msg.command == M.MAV_CMD_COMPONENT_ARM_DISARM:
                h.mock.endpoint.send(M.MAVLink_statustext_message(
                    M.MAV_SEVERITY_CRITICAL, b"Arming denied: battery low"))
                h.mock.endpoint.send(M.MAVLink_command_ack_message(
                    msg.command, M.MAV_RESULT_DENIED, 0, 0, msg.get_srcSystem(),
                    msg.get_srcComponent()))
                return None
            return original(msg)

        handlers.handle = handle  # type: ignore[method-assign]
        result = await h.result()
    assert not result.ok and "DENIED" in result.reason and "battery low" in result.reason
    assert result.summary["landed"]  # never left the ground


@pytest.mark.asyncio
async def test_no_heartbeat_fails_naming_the_link(tmp_path: Path) -> None:
    from mavio import TlogWriter
    from offboard.app import Flight, FlightConfig
    from offboard.flightlog import FlightLog
    ep = await open_endpoint("udpin:127.0.0.1:0", source_system=1, source_component=191,
                             tlog=TlogWriter(tmp_path / "a.tlog"))
    cfg = FlightConfig(trajectory=Hover(), vehicle=default_vehicle(), heartbeat_timeout_s=0.5)
    result = await Flight(ep, cfg, FlightLog(tmp_path / "log")).run()
    ep.close()
    assert not result.ok and "no autopilot HEARTBEAT" in result.reason
    assert "udpin:127.0.0.1" in result.reason


@pytest.mark.asyncio
async def test_ardupilot_is_refused_before_anything_is_sent(tmp_path: Path) -> None:
    from mavio import TlogWriter
    from offboard.app import Flight, FlightConfig
    from offboard.flightlog import FlightLog
    app = await open_endpoint("udpin:127.0.0.1:0", source_system=1, source_component=191,
                              tlog=TlogWriter(tmp_path / "a.tlog"))
    assert app.local_address is not None
    ardu = await open_endpoint(f"udpout:127.0.0.1:{app.local_address[1]}", source_system=1,
                               source_component=1)
    cfg = FlightConfig(trajectory=Hover(), vehicle=default_vehicle(), heartbeat_timeout_s=5.0)
    task = asyncio.create_task(Flight(app, cfg, FlightLog(tmp_path / "log")).run())
    async with asyncio.timeout(10.0):
        while not task.done():
            ardu.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR,
                                                  M.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 4, 3, 3))
            await asyncio.sleep(0.1)  # ArduPilot's 1 Hz heartbeat, faster
    result = task.result()
    commands = ardu.stats.by_type.get("COMMAND_LONG", 0)
    app.close()
    ardu.close()
    assert not result.ok and "ArduPilot detected" in result.reason
    assert commands == 0


@pytest.mark.asyncio
async def test_odometry_refused_falls_back_to_local_position(tmp_path: Path) -> None:
    async with Harness(tmp_path, duration_s=3.0) as h:
        telemetry = h.mock.telemetry
        original = telemetry.set_interval

        def set_interval(msg_id: int, interval_us: float) -> int:
            if msg_id == M.MAVLINK_MSG_ID_ODOMETRY:
                return M.MAV_RESULT_FAILED  # an autopilot without the ODOMETRY stream
            return original(msg_id, interval_us)

        telemetry.set_interval = set_interval  # type: ignore[method-assign]
        result = await h.result()
    assert result.ok, result.reason
    assert h.flight._estimate_source == "LOCAL_POSITION_NED"
    assert h.ep.stats.by_type.get("LOCAL_POSITION_NED", 0) > 200


@pytest.mark.asyncio
async def test_the_autopilots_offboard_failsafe_ends_the_flight(tmp_path: Path) -> None:
    async with Harness(tmp_path) as h:
        await h.until(lambda: h.flight.phase == "track")
        handlers = h.mock.handlers
        assert handlers is not None
        original = handlers.handle
        # the radio to the autopilot loses every setpoint: COM_OF_LOSS_T later PX4 fails safe
        handlers.handle = (lambda msg: None if msg.get_type() == "SET_ATTITUDE_TARGET"  # type: ignore[method-assign]
                           else original(msg))
        result = await h.result()
    assert not result.ok and "left OFFBOARD" in result.reason
    assert Px4Mode.LAND not in mode_requests(h.tlog)  # the autopilot has it: never fought


def test_sigterm_holds_then_lands(tmp_path: Path) -> None:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    log = tmp_path / "log"
    proc = subprocess.Popen([sys.executable, "-m", "offboard", "--traj", "hover", "--duration",
                             "60", "--speed", str(SPEED), "--log", str(log), "--no-plot"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            cwd=ROOT)
    try:
        async def wait() -> None:
            async with asyncio.timeout(120.0):
                while not ((log / "flight.csv").exists()
                           and ",track," in (log / "flight.csv").read_text()):
                    await asyncio.sleep(0.1)  # polling a file another process writes
        asyncio.run(wait())
        proc.send_signal(signal.SIGTERM)  # a service manager stopping the app
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, err
    s = json.loads((log / "summary.json").read_text())
    assert s["landed"] and not s["ok"] and "interrupted" in s["reason"]
    assert mode_requests(log / "flight.tlog")[-2:] == [Px4Mode.HOLD, Px4Mode.LAND]


# -- the pre-flight check ---------------------------------------------------------------------


def plan_rows(trajectory: Any, **config: Any) -> list[Any]:
    from offboard.app import FlightConfig
    cfg = FlightConfig(trajectory=trajectory, vehicle=default_vehicle(), **config)
    plan = flight_plan(trajectory, origin_enu_m=np.zeros(3), yaw0_rad=0.0, t0_s=10.0,
                       takeoff_alt_m=cfg.takeoff_alt_m, takeoff_speed_m_s=cfg.takeoff_speed_m_s,
                       duration_s=cfg.duration_s, ramp_s=cfg.ramp_s, hold_s=cfg.hold_s)
    veh = cfg.vehicle.vehicle
    return check_plan(plan, envelope(cfg, {}), mass_kg=veh.mass_kg,
                      gravity_m_s2=veh.gravity_m_s2, hover_thrust=0.5, origin_enu_m=np.zeros(3))


def test_the_check_passes_the_shipped_trajectories_and_names_what_fails() -> None:
    for traj in (Helix(), Lissajous(), Hover()):
        assert not violations(plan_rows(traj)), traj.name
    bad = {r.name: r for r in violations(plan_rows(Lissajous(time_scale=1.0)))}
    # (a time_scale)^2 A = 2^2 x 10 m: tens of m/s^2; the tilt and the thrust follow from it
    acc = bad["horizontal acceleration"]
    assert 40.0 < acc.value < 60.0 and acc.limit == pytest.approx(9.81 * math.tan(
        math.radians(35.0)), rel=0.01)  # level flight: g tan(35 deg)
    assert {"tilt", "collective thrust", "thrust command", "horizontal speed"} <= set(bad)
    assert math.degrees(math.atan(acc.value / 9.81)) == pytest.approx(bad["tilt"].value,
                                                                      abs=2.0)
    # a vertical climb needs no tilt: a tight tilt limit does not refuse it
    assert not violations(plan_rows(Hover((0.0, 0.0, 1.5)), max_tilt_rad=math.radians(2.0)))
    # a trajectory climbing at 4 m/s is over MPC_Z_VEL_MAX_UP (3 m/s)
    assert "climb speed" in {r.name for r in violations(plan_rows(Helix(climb_rate_m_s=4.0)))}


@pytest.mark.parametrize("args, needle", [
    (["--traj", "lissajous", "--time-scale", "1"], "acceleration"),
    (["--traj", "BELOW"], "height above take-off"),
])
def test_infeasible_and_below_ground_references_exit_2_and_nothing_is_armed(
        tmp_path: Path, args: list[str], needle: str) -> None:
    if args[1] == "BELOW":  # a CSV reference that goes 5 m below the take-off point
        csv = tmp_path / "down.csv"
        rows = ["t,x,y,z,yaw"] + [f"{t},0,0,{-7.0 * t / 10.0:.3f},0" for t in range(11)]
        csv.write_text("\n".join(rows) + "\n")
        args = ["--traj", str(csv)]
    log = tmp_path / "log"
    proc = run_cli([*args, "--speed", str(SPEED), "--log", str(log), "--no-plot"])
    assert proc.returncode == 2, proc.stderr
    assert "pre-flight check" in proc.stderr and needle in proc.stderr
    assert "nothing was armed" in proc.stderr
    s = json.loads((log / "summary.json").read_text())
    assert not s["ok"] and s["landed"]
    from pymavlink import mavutil
    tlog = mavutil.mavlink_connection(str(log / "flight.tlog"))
    sent = []
    while (msg := tlog.recv_match(type="COMMAND_LONG")) is not None:
        sent.append(msg.command)
    tlog.close()
    assert M.MAV_CMD_COMPONENT_ARM_DISARM not in sent and M.MAV_CMD_DO_SET_MODE not in sent


def test_check_prints_the_envelope_and_flies_nothing(tmp_path: Path) -> None:
    proc = run_cli(["--check", "--traj", "helix", "--speed", str(SPEED), "--log",
                    str(tmp_path / "log"), "--no-plot"])
    assert proc.returncode == 0, proc.stderr
    assert "| tilt |" in proc.stdout and "MPC_TILTMAX_AIR" in proc.stdout
    assert "nothing was armed" in proc.stdout


# -- estimator resets and LOCAL_FRD ------------------------------------------------------------


@pytest.mark.asyncio
async def test_position_and_yaw_resets_in_flight_do_not_reach_the_controller(
        tmp_path: Path) -> None:
    # ekf-reset: (0.8, -0.5, 0.2) m at 20 s, 0.15 rad at 30 s (sim time), on the rtk estimate
    async with Harness(tmp_path, mock={"scenario": load_scenario("ekf-reset")},
                       trajectory=Helix(), duration_s=30.0, telemetry_rate_hz=100.0) as h:
        result = await h.result(timeout_s=180.0)
    s = result.summary
    print(f"resets in flight: max error {s['max_error_m']:.3f} m, rmse {s['rmse_m']:.3f} m")
    assert result.ok, result.reason
    assert len(s["estimator_resets"]) == 2
    # without re-anchoring the 0.96 m jump is a 0.96 m step of the error (measured 0.98 m);
    # with it the worst error is the rtk estimate's and the helix's own (measured 0.10 m)
    assert s["max_error_m"] < 0.3


@pytest.mark.asyncio
async def test_no_heading_fails_clearly(tmp_path: Path) -> None:
    no_heading = parse_scenario('[estimator]\npreset = "truth"\nevents = [{ t_s = 0.0, '
                                'kind = "no_heading" }]\n', "test", "no-heading")
    async with Harness(tmp_path, mock={"scenario": no_heading}) as h:
        result = await h.result()
    assert not result.ok and "LOCAL_FRD" in result.reason and "heading" in result.reason
    assert Px4Mode.OFFBOARD not in mode_requests(h.tlog)


# -- shared links, ACKs, ids ------------------------------------------------------------------


@pytest.mark.asyncio
async def test_a_shared_link_keeps_the_other_clients_streams(tmp_path: Path) -> None:
    async with Harness(tmp_path, dedicated_link=False, duration_s=3.0) as h:
        before = {m: h.mock.telemetry.interval_us(m) for m in h.mock.telemetry.streams}
        await h.until(lambda: h.flight.phase == "track")
        during = {m: h.mock.telemetry.interval_us(m) for m in h.mock.telemetry.streams}
        # missed cycles are judged at the rate measured while listening
        assert h.flight._missed_period_s == pytest.approx(1.0 / h.flight.telemetry_rate_hz)
        result = await h.result()
        after = {m: h.mock.telemetry.interval_us(m) for m in h.mock.telemetry.streams}
    assert result.ok, result.reason
    assert before == during == after
    assert 25.0 < h.flight.telemetry_rate_hz < 35.0  # ODOMETRY at PX4's onboard 30 Hz


@pytest.mark.asyncio
async def test_a_dedicated_link_gets_its_rates_back(tmp_path: Path) -> None:
    async with Harness(tmp_path, dedicated_link=True, duration_s=3.0) as h:
        before = {m: h.mock.telemetry.interval_us(m) for m in h.mock.telemetry.streams}
        await h.until(lambda: h.flight.phase == "track")
        during = h.mock.telemetry.interval_us(M.MAVLINK_MSG_ID_ODOMETRY)
        assert h.flight._missed_period_s == pytest.approx(1.0 / 50.0)  # judged at the rate set
        result = await h.result()
        after = {m: h.mock.telemetry.interval_us(m) for m in h.mock.telemetry.streams}
    assert result.ok, result.reason
    assert during == 20000  # the 50 Hz the harness asks for
    assert result.summary["streams_not_restored"] == []
    assert {m: v for m, v in after.items() if m in before} == before


@pytest.mark.asyncio
async def test_acks_for_another_client_are_not_ours(tmp_path: Path) -> None:
    """A GCS's arm ACK, the same command as ours, must not complete our arming."""
    async with Harness(tmp_path, app_ids=(7, 191)) as h:
        handlers = h.mock.handlers
        assert handlers is not None
        original = handlers.handle
        seen: list[int] = []

        def handle(msg: Any) -> Any:
            if msg.get_type() == "COMMAND_LONG" and msg.command == M.MAV_CMD_COMPONENT_ARM_DISARM:
                seen.append(msg.get_srcSystem())
                if len(seen) == 1:  # answer the first arm as if it came from a GCS, 255/190
                    h.mock.endpoint.send(M.MAVLink_command_ack_message(
                        msg.command, M.MAV_RESULT_DENIED, 0, 0, 255, 190))
                    return None
            return original(msg)

        handlers.handle = handle  # type: ignore[method-assign]
        result = await h.result()
    assert result.ok, result.reason  # the foreign DENIED was ignored; a re-send armed it
    assert seen[0] == 7 and len(seen) >= 2


# -- a loop that falls behind ------------------------------------------------------------------


@pytest.mark.asyncio
async def test_a_burst_of_late_telemetry_is_answered_from_its_newest_estimate(
        tmp_path: Path) -> None:
    """A radio that buffers through a fade, or a companion computer that stalls, hands the app
    many estimates at once: one setpoint, from the newest, not a queue of stale ones. (The
    field's free-running clock: a lockstepped one would wait for the held estimates' answer.)"""
    async with Harness(tmp_path, mock={"lockstep": False, "speed": 5.0}, trajectory=Helix(),
                       duration_s=10.0) as h:
        await h.until(lambda: h.flight.phase == "track")
        held: list[tuple[bytes, Any]] = []
        odometry_s: list[float] = []  # the held estimates' times
        parser = M.MAVLink(None)

        def hold(data: bytes, addr: Any) -> None:
            held.append((data, addr))
            odometry_s.extend(m.time_usec * 1e-6 for m in parser.parse_buffer(data) or []
                              if m.get_type() == "ODOMETRY")
        deliver = h.ep._datagram
        h.ep._datagram = hold  # type: ignore[method-assign]
        await h.until(lambda: len(odometry_s) >= 8, timeout_s=10.0)
        rows0, skipped0 = len(h.flight.log.record.t_s), h.flight.stats.stale_skipped
        h.ep._datagram = deliver  # type: ignore[method-assign]
        for data, addr in held:  # the whole burst at once, before the app's next turn
            deliver(data, addr)
        await h.until(lambda: len(h.flight.log.record.t_s) > rows0, timeout_s=10.0)
        # the first step after the burst is on its newest estimate (or on a live one that came
        # in the same turn of the loop), none on the stale ones before it
        assert h.flight.log.record.t_s[rows0] >= odometry_s[-1] - 1e-4
        assert h.flight.stats.stale_skipped - skipped0 >= len(odometry_s) - 1
        result = await h.result()
    assert result.ok, result.reason
    assert result.summary["loop"]["stale_skipped"] >= len(odometry_s) - 1


# -- hover thrust ---------------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_hover_thrust_is_estimated_in_flight(tmp_path: Path) -> None:
    # the mock is 15 % heavier than the vehicle file: its hover thrust is 0.5 x 1.15
    async with Harness(tmp_path, mock={"mass_scale": 1.15}, duration_s=10.0) as h:
        result = await h.result()
    print(f"hover thrust estimated {result.summary['hover_thrust_estimated']} (true 0.575)")
    assert result.ok, result.reason
    assert result.summary["hover_thrust_estimated"] == pytest.approx(0.575, rel=0.05)


# -- signing ----------------------------------------------------------------------------------


def key_file(tmp_path: Path, text: str = "correct horse battery staple") -> Path:
    path = tmp_path / "key.txt"
    path.write_text(text + "\n")
    return path


def test_keys_raw_hex_and_passphrase(tmp_path: Path) -> None:
    import hashlib
    raw = tmp_path / "raw.bin"
    raw.write_bytes(bytes(range(32)))
    assert load_key(raw) == bytes(range(32))
    hexed = tmp_path / "hex.txt"
    hexed.write_text(bytes(range(32)).hex() + "\n")
    assert load_key(hexed) == bytes(range(32))
    assert load_key(key_file(tmp_path)) == hashlib.sha256(
        b"correct horse battery staple").digest()


@pytest.mark.asyncio
async def test_a_signed_app_flies_a_signed_mock(tmp_path: Path) -> None:
    key = load_key(key_file(tmp_path))
    async with Harness(tmp_path, mock={"signing_key": key, "app_signing_key": key},
                       duration_s=2.0) as h:
        result = await h.result()
        assert h.mock.endpoint is not None and h.ep.signing is not None
        # what each side sent, then awaited on the other: loopback loses nothing, so every frame
        # sent arrives, signed and accepted, however fast the machine let the flight run
        app_sent, mock_sent = h.ep.stats.sent, h.mock.endpoint.stats.sent
        await h.until(lambda: h.mock.endpoint.stats.received >= app_sent
                      and h.ep.stats.received >= mock_sent)
        app_counts = h.ep.signing.counters.as_dict()
        app_received = h.ep.stats.received
        mock_counts = h.mock.counters()["signing"]
        mock_received = h.mock.endpoint.stats.received
    print(f"signing: app sent {app_sent} received {app_received} {app_counts}; "
          f"mock sent {mock_sent} received {mock_received} {mock_counts}")
    assert result.ok, result.reason
    assert app_sent > 0 and mock_sent > 0
    # every frame each side decoded was signed with the key and accepted; nothing was refused
    for counts, received, sent in ((app_counts, app_received, mock_sent),
                                   (mock_counts, mock_received, app_sent)):
        assert counts["signed_accepted"] == received >= sent, counts
        assert counts["unsigned_accepted"] == counts["unsigned_rejected"] == 0, counts
        assert counts["bad_signature"] == counts["replay"] == 0, counts
    # the flight's own summary counted signed frames only, up to its end
    summary = result.summary["signing"]
    assert 0 < summary["signed_accepted"] <= app_counts["signed_accepted"]
    assert summary["bad_signature"] == summary["unsigned_rejected"] == 0


@pytest.mark.asyncio
async def test_unsigned_and_replayed_commands_are_rejected(tmp_path: Path) -> None:
    key = load_key(key_file(tmp_path))
    async with Harness(tmp_path, mock={"signing_key": key, "app_signing_key": key},
                       duration_s=1.0) as h:
        handlers = h.mock.handlers
        assert handlers is not None
        original = handlers.handle
        handled: list[tuple[str, int]] = []

        def handle(msg: Any) -> Any:  # what got through the signing layer, and from whom
            handled.append((msg.get_type(), msg.get_srcSystem()))
            return original(msg)

        handlers.handle = handle  # type: ignore[method-assign]
        sent: list[bytes] = []
        write = h.ep._write

        def capture(buf: bytes) -> bool:  # the frames the app sends, signed
            sent.append(bytes(buf))
            return write(buf)

        h.ep._write = capture  # type: ignore[method-assign]
        await h.until(lambda: h.flight.phase in ("check", "prestream", "offboard"))
        intruder = await second_client(h)
        command(intruder, M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)  # unsigned: arm
        intruder.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1.0,
                                                     Px4Mode.POSCTL.main, 0, 0, 0, 0, 0))
        wrong = await second_client(h, 254, 190)  # signed, but with another key
        wrong.enable_signing(bytes(32 * [7]))
        command(wrong, M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        await h.until(lambda: any(b[0] == 0xFD and b[7] == 82 for b in sent))
        replayed = next(b for b in sent if b[0] == 0xFD and b[7] == 82)  # a SET_ATTITUDE_TARGET
        intruder.send_raw(replayed)  # captured on the air and sent again, from anywhere
        counts = h.mock.counters
        await h.until(lambda: counts()["signing"]["replay"] >= 1
                      and counts()["signing"]["unsigned_rejected"] >= 2
                      and counts()["signing"]["bad_signature"] >= 1, timeout_s=30.0)
        print(f"mock signing counters with an intruder: {counts()['signing']}")
        intruder.close()
        wrong.close()
        result = await h.result()
    assert not [m for m in handled if m[1] in (254, 255)]  # nothing of theirs was acted on
    assert result.ok, result.reason  # the app's own signed flight went on


@pytest.mark.asyncio
async def test_setup_signing_only_while_no_key(tmp_path: Path) -> None:
    async with Harness(tmp_path, duration_s=1.0) as h:
        await h.until(lambda: h.flight.phase != "connect")
        gcs = await second_client(h)
        first = bytes(32 * [3])
        gcs.send(M.MAVLink_setup_signing_message(1, 1, list(first), 0))
        await h.until(lambda: h.mock.endpoint.signing is not None, timeout_s=10.0)
        gcs.enable_signing(first)  # a signed request to change the key: refused all the same
        gcs.send(M.MAVLink_setup_signing_message(1, 1, list(bytes(32 * [4])), 0))
        await h.until(lambda: h.mock.counters()["rejected_setup_signing"] >= 1, timeout_s=10.0)
        gcs.close()
        key_now = h.mock.endpoint.mav.signing.secret_key
    assert key_now == first


def test_signing_timestamps_survive_a_restart(tmp_path: Path) -> None:
    from pymavlink.dialects.v20 import common

    from mavio.signing import Signing, now_timestamp
    stamp_file = tmp_path / "key.timestamp"
    stored = now_timestamp() + 10**9  # a run whose clock was 10 000 s ahead
    stamp_file.write_text(f"{stored}\n")
    first = Signing(common.MAVLink(None, 1, 191), bytes(32), timestamp_file=stamp_file)
    assert first.mav.signing.timestamp > stored
    first.mav.signing.timestamp += 5
    first.save()
    second = Signing(common.MAVLink(None, 1, 191), bytes(32), timestamp_file=stamp_file)
    assert second.mav.signing.timestamp > first.mav.signing.timestamp


# -- validation -------------------------------------------------------------------------------


@pytest.mark.parametrize("table, needle", [
    ("[flight]\nhover_thrust = 5\n", "hover_thrust"),
    ("[flight]\nstale_s = -1\n", "stale_s"),
    ("[flight]\ntelemetry_rate_hz = 1e6\n", "telemetry_rate_hz"),
    ("[flight]\nintegral = 'yes'\n", "integral"),
    ("[flight]\nduration_s = nan\n", "duration_s"),
    ("[safety]\ngeofence_min_enu_m = [10, -50, -1]\ngeofence_max_enu_m = [-10, 50, 30]\n",
     "geofence E"),
    ("[safety]\nmax_tilt_deg = 80\n", "max_tilt_rad"),
    ("[safety]\nmin_height_m = 3\n", "min_height_m"),
])
def test_every_flight_file_value_is_checked(tmp_path: Path, table: str, needle: str,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    from offboard import cli
    path = tmp_path / "flight.toml"
    path.write_text('[trajectory]\nname = "hover"\n' + table)
    assert cli.main(["--traj", str(path), "--log", str(tmp_path / "log")]) == 2
    err = capsys.readouterr().err
    assert needle in err and str(path) in err


def test_the_mock_refuses_a_mass_it_cannot_lift() -> None:
    proc = subprocess.run([sys.executable, "-m", "mock_autopilot", "--mass-scale", "3",
                           "--duration", "1"], capture_output=True, text=True, timeout=60,
                          cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 2
    assert "mass_scale" in proc.stderr and "Traceback" not in proc.stderr


def test_a_bad_signing_key_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from offboard import cli
    empty = tmp_path / "empty.key"
    empty.write_text("")
    assert cli.main(["--signing-key", str(empty), "--log", str(tmp_path / "log")]) == 2
    assert "empty.key" in capsys.readouterr().err
