"""The mock autopilot over MAVLink, driven with raw pymavlink messages on loopback.

Each test starts an in-process mock at a speed factor that sends to a listening client, like PX4
SITL does (notes/px4-offboard.md 1.2). Waits are on conditions; durations are simulated time,
read from the autopilot's own time_boot_ms.
"""

from __future__ import annotations

import math
import struct
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import numpy as np
import pytest
import pytest_asyncio
from pymavlink.dialects.v20 import common as M

from mavio import Px4Mode
from mock_autopilot.runner import MockAutopilot, MockConfig
from mock_client import NAN, Client, attitude_target

SPEED = 10.0
OFFBOARD = Px4Mode.OFFBOARD.custom_mode
HOLD = Px4Mode.HOLD.custom_mode
LAND = Px4Mode.LAND.custom_mode
POSCTL = Px4Mode.POSCTL.custom_mode

Start = Callable[..., Awaitable[tuple[Client, MockAutopilot]]]


@pytest_asyncio.fixture
async def start() -> AsyncIterator[Start]:
    """start(**MockConfig fields) -> (client, mock), connected (heartbeat seen both ways)."""
    opened: list[tuple[Client, MockAutopilot]] = []

    async def _start(**kwargs: Any) -> tuple[Client, MockAutopilot]:
        client = await Client.listen()
        cfg = MockConfig(link=f"udpout:127.0.0.1:{client.port}", lock_peer=True,
                         speed=kwargs.pop("speed", SPEED), **kwargs)
        mock = MockAutopilot(cfg)
        opened.append((client, mock))
        await mock.start()
        await client.heartbeat()
        client.send(M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))  # a GCS, as MAVSDK
        return client, mock

    yield _start
    for client, mock in opened:
        await client.close()
        await mock.stop()


def position_hold(pos_ned: Any, yaw: float = 0.0) -> Any:
    """SET_POSITION_TARGET_LOCAL_NED, position + yaw (MAVSDK set_position_ned mask 2552)."""
    return M.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, M.MAV_FRAME_LOCAL_NED, 2552, float(pos_ned[0]), float(pos_ned[1]),
        float(pos_ned[2]), 0, 0, 0, 0, 0, 0, yaw, 0)


def pos_of(client: Client) -> np.ndarray:
    m = client.latest["LOCAL_POSITION_NED"]
    return np.array([m.x, m.y, m.z])


async def take_off(client: Client, alt_m: float = 2.5) -> np.ndarray:
    """Arm in HOLD, NAV_TAKEOFF to MIS_TAKEOFF_ALT, wait for HOLD at altitude; the position."""
    assert await client.arm() == M.MAV_RESULT_ACCEPTED
    assert await client.command(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
    await client.heartbeat(lambda m: m.custom_mode == Px4Mode.TAKEOFF.custom_mode)
    await client.heartbeat(lambda m: m.custom_mode == HOLD, timeout_s=20)
    await client.wait_sim(1.0)
    pos = pos_of(client)
    assert pos[2] == pytest.approx(-alt_m, abs=0.3)
    return pos


async def fast_heartbeat(client: Client, mock: MockAutopilot) -> None:
    """HEARTBEAT at 20 Hz of sim time so mode changes are timed to 50 ms. PX4 refuses a
    HEARTBEAT rate change over MAVLink, so the test harness sets the stream in-process."""
    assert await client.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT,
                                50000) == M.MAV_RESULT_FAILED
    stream = mock.telemetry.primary.streams[M.MAVLINK_MSG_ID_HEARTBEAT]
    stream.interval_s, stream.next_due_s = 0.05, mock.vehicle.t_s


async def read_param(client: Client, name: str, sysid: int = 1) -> Any:
    client.send(M.MAVLink_param_request_read_message(sysid, 1, name.encode(), -1))
    return await client.wait_type("PARAM_VALUE", lambda m: m.param_id == name)


async def set_param(client: Client, name: str, value: float, int32: bool = False) -> Any:
    wire = struct.unpack("<f", struct.pack("<i", int(value)))[0] if int32 else value
    ptype = M.MAV_PARAM_TYPE_INT32 if int32 else M.MAV_PARAM_TYPE_REAL32
    client.send(M.MAVLink_param_set_message(1, 1, name.encode(), wire, ptype))
    return await client.wait_type("PARAM_VALUE", lambda m: m.param_id == name)


def as_int32(wire: float) -> int:
    return struct.unpack("<i", struct.pack("<f", wire))[0]


# -- identity -----------------------------------------------------------------------------------

@pytest.mark.asyncio
async def test_heartbeat_and_identity(start: Start) -> None:
    client, _ = await start()
    hb = await client.heartbeat()
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert (hb.type, hb.autopilot) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4)
    assert hb.base_mode == 1 | 4 | 8 | 16  # AUTO.LOITER, disarmed (notes 2.2)
    assert hb.custom_mode == HOLD and hb.system_status == M.MAV_STATE_STANDBY
    assert hb.mavlink_version == 3

    assert await client.command(M.MAV_CMD_REQUEST_MESSAGE,
                                M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
    caps = client.latest["AUTOPILOT_VERSION"].capabilities
    for bit in (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2, M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET,
                M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
                M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT, M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT):
        assert caps & bit
    assert await client.command(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1,
                                target=(1, 0)) == M.MAV_RESULT_ACCEPTED
    n = client.counts.get("HOME_POSITION", 0)
    assert await client.command(M.MAV_CMD_GET_HOME_POSITION) == M.MAV_RESULT_ACCEPTED
    assert client.counts["HOME_POSITION"] > n
    home = client.latest["HOME_POSITION"]
    assert (home.latitude, home.longitude) == (473977420, 85455940)

    status = await client.wait_type("SYS_STATUS")
    gps, prearm = M.MAV_SYS_STATUS_SENSOR_GPS, M.MAV_SYS_STATUS_PREARM_CHECK
    assert status.onboard_control_sensors_present & gps
    assert status.onboard_control_sensors_health & gps
    assert status.onboard_control_sensors_health & prearm  # armable in HOLD
    ess = await client.wait_type("EXTENDED_SYS_STATE")
    assert ess.landed_state == M.MAV_LANDED_STATE_ON_GROUND
    gpi = await client.wait_type("GLOBAL_POSITION_INT")
    assert abs(gpi.lat - 473977420) < 10 and abs(gpi.relative_alt) < 50
    assert (await client.wait_type("GPS_RAW_INT")).fix_type == M.GPS_FIX_TYPE_3D_FIX
    imu = await client.wait_type("HIGHRES_IMU")
    assert imu.zacc == pytest.approx(-9.81, abs=0.3)  # specific force at rest, FRD


# -- arming and offboard ------------------------------------------------------------------------

@pytest.mark.asyncio
async def test_arming_accepted_and_denied(start: Start) -> None:
    client, _ = await start()
    assert await client.set_mode(6) == M.MAV_RESULT_ACCEPTED  # any mode while disarmed
    await client.heartbeat(lambda m: m.custom_mode == OFFBOARD)
    assert await client.arm() == M.MAV_RESULT_TEMPORARILY_REJECTED
    await client.wait_for(lambda m: any("Arming denied" in t for t in client.texts), 5,
                          "STATUSTEXT Arming denied")
    status = await client.wait_type("SYS_STATUS")
    assert not status.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
    assert await client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 2) == M.MAV_RESULT_UNSUPPORTED

    assert await client.set_mode(4, 3) == M.MAV_RESULT_ACCEPTED
    assert await client.arm() == M.MAV_RESULT_ACCEPTED
    hb = await client.heartbeat(lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
    assert hb.system_status == M.MAV_STATE_ACTIVE and hb.base_mode == 157
    assert any("Armed by external command" in t for t in client.texts)
    assert await client.arm() == M.MAV_RESULT_ACCEPTED  # already armed
    assert await client.arm(False) == M.MAV_RESULT_ACCEPTED  # landed: disarm allowed
    await client.heartbeat(lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)


@pytest.mark.asyncio
async def test_offboard_needs_a_setpoint_stream(start: Start) -> None:
    client, _ = await start()
    assert await client.arm() == M.MAV_RESULT_ACCEPTED
    assert await client.set_mode(6) == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert any("Offboard" in t for t in client.texts)
    # rates and attitude both ignored: not a keep-alive
    client.setpoint = lambda: attitude_target(0.2, mask=0b11 | 128)
    await client.wait_sim(0.3)
    assert await client.set_mode(6) == M.MAV_RESULT_TEMPORARILY_REJECTED
    client.setpoint = lambda: attitude_target(0.2)
    await client.wait_sim(0.3)
    assert await client.set_mode(6) == M.MAV_RESULT_ACCEPTED
    hb = await client.heartbeat(lambda m: m.custom_mode == OFFBOARD)
    assert hb.base_mode == 1 | 16 | 128  # attitude setpoints: STABILIZE flag (notes 2.2)


@pytest.mark.asyncio
async def test_offboard_loss_falls_back_to_position_and_returns(start: Start) -> None:
    """COM_OBL_RC_ACT 0 (the default): Position mode, without RC too (PX4 v1.14-1.16), holding
    where it was with the sticks centred; the stream's return gives OFFBOARD back."""
    client, mock = await start()
    pos = await take_off(client)
    await fast_heartbeat(client, mock)
    client.setpoint = lambda: position_hold(pos)
    await client.wait_sim(0.2)
    assert await client.set_mode(6) == M.MAV_RESULT_ACCEPTED
    await client.heartbeat(lambda m: m.custom_mode == OFFBOARD)
    await client.wait_sim(1.0)
    client.setpoint = None
    t_lost = client.sim_ms
    hb = await client.heartbeat(lambda m: m.custom_mode != OFFBOARD)
    dt_s = (client.sim_ms - t_lost) / 1000
    assert hb.custom_mode == POSCTL and hb.system_status == M.MAV_STATE_CRITICAL
    assert hb.base_mode == 1 | 16 | 64 | 128  # MANUAL | STABILIZE, armed
    assert 0.9 <= dt_s <= 1.5, dt_s  # COM_OF_LOSS_T = 1 s (+ the last setpoint's age)
    assert any("Failsafe activated" in t for t in client.texts)
    await client.wait_sim(2.0)
    assert np.linalg.norm(pos_of(client) - pos) < 0.5  # held where it was
    # the stream comes back before anyone changed the mode: PX4 returns to OFFBOARD
    client.setpoint = lambda: position_hold(pos)
    hb = await client.heartbeat(lambda m: m.custom_mode == OFFBOARD)
    assert hb.system_status == M.MAV_STATE_ACTIVE


@pytest.mark.asyncio
async def test_params_read_set_and_drive_behaviour(start: Start) -> None:
    client, mock = await start()
    client.keep.add("PARAM_VALUE")
    client.send(M.MAVLink_param_request_list_message(1, 1))
    first = await client.wait_type("PARAM_VALUE")
    await client.wait_for(lambda m: len(client.history["PARAM_VALUE"]) >= first.param_count, 5,
                          "all PARAM_VALUE")
    values = {m.param_id: m for m in client.history["PARAM_VALUE"]}
    assert len(values) == first.param_count
    assert sorted(m.param_index for m in values.values()) == list(range(first.param_count))
    for name in ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MPC_THR_HOVER", "MC_ROLL_P",
                 "MC_ROLLRATE_P", "MIS_TAKEOFF_ALT", "MAV_SYS_ID", "COM_DISARM_LAND"):
        assert name in values
    assert values["COM_OF_LOSS_T"].param_type == M.MAV_PARAM_TYPE_REAL32
    assert values["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    assert values["MAV_SYS_ID"].param_type == M.MAV_PARAM_TYPE_INT32
    assert as_int32(values["MAV_SYS_ID"].param_value) == 1  # byte-wise, as PX4

    assert (await read_param(client, "MIS_TAKEOFF_ALT")).param_value == pytest.approx(2.5)
    assert (await set_param(client, "COM_OF_LOSS_T", 3.0)).param_value == pytest.approx(3.0)
    assert (await set_param(client, "COM_OF_LOSS_T", 99.0)).param_value == pytest.approx(3.0)
    assert any("COM_OF_LOSS_T" in t for t in client.texts)  # out of range, refused
    assert as_int32((await set_param(client, "COM_OBL_RC_ACT", 4, int32=True)).param_value) == 4
    # PX4 drops a set whose param_type does not match the parameter's
    client.send(M.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", 2.0,
                                            M.MAV_PARAM_TYPE_REAL32))
    await client.wait_sim(0.3)
    assert any("param types mismatch param: COM_OBL_RC_ACT" in t for t in client.texts)
    assert as_int32((await read_param(client, "COM_OBL_RC_ACT")).param_value) == 4
    assert (await read_param(client, "COM_OF_LOSS_T")).param_value == pytest.approx(3.0)

    # the new values drive the failsafe: 3 s without setpoints, then Land
    pos = await take_off(client)
    await fast_heartbeat(client, mock)
    client.setpoint = lambda: position_hold(pos)
    await client.wait_sim(0.2)
    assert await client.set_mode(6) == M.MAV_RESULT_ACCEPTED
    await client.heartbeat(lambda m: m.custom_mode == OFFBOARD)
    client.setpoint = None
    t_lost = client.sim_ms
    hb = await client.heartbeat(lambda m: m.custom_mode != OFFBOARD, timeout_s=20)
    assert hb.custom_mode == LAND
    assert 2.9 <= (client.sim_ms - t_lost) / 1000 <= 3.5


# -- flying -------------------------------------------------------------------------------------

@pytest.mark.asyncio
async def test_hold_keeps_position_for_10_s(start: Start) -> None:
    client, _ = await start()
    await take_off(client)
    await client.wait_sim(2.0)
    ref = pos_of(client)
    client.keep.add("LOCAL_POSITION_NED")
    await client.wait_sim(10.0)
    track = np.array([[m.x, m.y, m.z] for m in client.history["LOCAL_POSITION_NED"]])
    assert len(track) > 250  # 30 Hz for 10 s
    err = np.linalg.norm(track - ref, axis=1)
    assert err.max() < 0.3, err.max()
    assert (await client.heartbeat()).custom_mode == HOLD


@pytest.mark.asyncio
async def test_a_takeoff_goes_up_only_and_by_default_mis_takeoff_alt_above(
        start: Start) -> None:
    """NAV_TAKEOFF as PX4 v1.14+ (Takeoff::set_takeoff_position): with no altitude,
    MIS_TAKEOFF_ALT above where the vehicle is ("Using default takeoff altitude: 2.5 m"); with
    one below the vehicle, its height kept ("Already higher than takeoff altitude"): on the
    ground, a take-off with nothing to climb ends in HOLD at once; a higher one is flown."""
    client, mock = await start()
    home_amsl_m = mock.telemetry.origin.alt_amsl_m  # disarmed on the ground at home
    assert await client.arm() == M.MAV_RESULT_ACCEPTED
    assert await client.command(M.MAV_CMD_NAV_TAKEOFF, *[NAN] * 6,
                                home_amsl_m - 5.0) == M.MAV_RESULT_ACCEPTED
    await client.wait_for(lambda m: "Already higher than takeoff altitude" in client.texts, 5)
    await client.heartbeat(lambda m: m.custom_mode == HOLD, timeout_s=20)
    await client.wait_sim(1.0)
    assert pos_of(client)[2] == pytest.approx(0.0, abs=0.05)  # it stayed on the ground
    assert await client.command(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
    assert "Using default takeoff altitude: 2.5 m" in client.texts
    await client.heartbeat(lambda m: m.custom_mode == Px4Mode.TAKEOFF.custom_mode)
    await client.heartbeat(lambda m: m.custom_mode == HOLD, timeout_s=20)
    await client.wait_sim(1.0)
    assert pos_of(client)[2] == pytest.approx(-2.5, abs=0.3)
    n = client.texts.count("Already higher than takeoff altitude")
    assert await client.command(M.MAV_CMD_NAV_TAKEOFF, *[NAN] * 6,
                                home_amsl_m + 2.0) == M.MAV_RESULT_ACCEPTED  # below: kept
    await client.wait_for(lambda m: client.texts.count(
        "Already higher than takeoff altitude") > n, 5)
    await client.wait_sim(1.0)
    assert pos_of(client)[2] == pytest.approx(-2.5, abs=0.3)
    assert await client.command(M.MAV_CMD_NAV_TAKEOFF, *[NAN] * 6,
                                home_amsl_m + 4.0) == M.MAV_RESULT_ACCEPTED
    await client.heartbeat(lambda m: m.custom_mode == HOLD, timeout_s=20)
    await client.wait_sim(2.0)
    assert pos_of(client)[2] == pytest.approx(-4.0, abs=0.3)


@pytest.mark.asyncio
async def test_land_reaches_ground_and_disarms(start: Start) -> None:
    client, _ = await start()
    await take_off(client)
    assert await client.command(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
    await client.wait_type("EXTENDED_SYS_STATE",
                           lambda m: m.landed_state == M.MAV_LANDED_STATE_LANDING)
    await client.wait_type("EXTENDED_SYS_STATE",
                           lambda m: m.landed_state == M.MAV_LANDED_STATE_ON_GROUND, timeout_s=20)
    t_landed = client.sim_ms
    assert abs(pos_of(client)[2]) < 0.1
    await client.heartbeat(lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
    assert 1.9 <= (client.sim_ms - t_landed) / 1000 <= 3.2  # COM_DISARM_LAND = 2 s
    assert any("Disarmed by landing" in t for t in client.texts)


@pytest.mark.asyncio
async def test_preflight_auto_disarm(start: Start) -> None:
    client, _ = await start(autopilot_params={"COM_DISARM_PRFLT": 3.0})
    assert await client.arm() == M.MAV_RESULT_ACCEPTED
    t_armed = client.sim_ms
    await client.heartbeat(lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
    assert 2.9 <= (client.sim_ms - t_armed) / 1000 <= 4.2
    assert any("preflight" in t for t in client.texts), client.texts


@pytest.mark.asyncio
async def test_hover_at_hover_thrust_holds_altitude(start: Start) -> None:
    client, _ = await start()
    thrust = (await read_param(client, "MPC_THR_HOVER")).param_value
    pos = await take_off(client)
    yaw = client.latest["ATTITUDE"].yaw
    q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    client.setpoint = lambda: attitude_target(thrust, q)
    await client.wait_sim(0.2)
    assert await client.set_mode(6) == M.MAV_RESULT_ACCEPTED
    await client.heartbeat(lambda m: m.custom_mode == OFFBOARD)
    client.keep.add("LOCAL_POSITION_NED")
    await client.wait_sim(5.0)
    z = np.array([m.z for m in client.history["LOCAL_POSITION_NED"]])
    assert np.abs(z - pos[2]).max() < 0.3, np.abs(z - pos[2]).max()
    assert abs(client.latest["LOCAL_POSITION_NED"].vz) < 0.2


# -- rates --------------------------------------------------------------------------------------

async def measure_rate(client: Client, name: str, sim_s: float = 2.0) -> float:
    client.keep.add(name)
    client.history[name] = []
    await client.wait_sim(sim_s)
    msgs = client.history[name]
    if len(msgs) < 2:
        return 0.0
    span_s = (msgs[-1].time_boot_ms - msgs[0].time_boot_ms) / 1000
    return (len(msgs) - 1) / span_s


@pytest.mark.asyncio
async def test_set_message_interval_changes_a_rate(start: Start) -> None:
    client, _ = await start()
    lpn = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    assert await measure_rate(client, "LOCAL_POSITION_NED") == pytest.approx(30.0, rel=0.05)
    assert await client.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 1e5) == M.MAV_RESULT_ACCEPTED
    assert await measure_rate(client, "LOCAL_POSITION_NED") == pytest.approx(10.0, rel=0.05)
    assert await client.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, lpn) == M.MAV_RESULT_ACCEPTED
    assert client.latest["MESSAGE_INTERVAL"].interval_us == 100000
    assert await client.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, -1) == M.MAV_RESULT_ACCEPTED
    await client.wait_sim(0.1)
    assert await measure_rate(client, "LOCAL_POSITION_NED", 1.0) == 0.0
    assert await client.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 0) == M.MAV_RESULT_ACCEPTED
    assert await measure_rate(client, "LOCAL_POSITION_NED") == pytest.approx(30.0, rel=0.05)
    assert await client.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1e5) == M.MAV_RESULT_FAILED
    hb = M.MAVLINK_MSG_ID_HEARTBEAT  # PX4 neither stops its heartbeat nor changes its rate
    for interval in (-1, 0, 1e5):
        assert await client.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, hb, interval) == \
            M.MAV_RESULT_FAILED
    n0 = client.counts.get("HEARTBEAT", 0)
    await client.wait_sim(3.0)
    assert client.counts.get("HEARTBEAT", 0) - n0 >= 2


# -- commands -----------------------------------------------------------------------------------

@pytest.mark.asyncio
async def test_commands_for_others_are_answered_failed_and_command_int_works(
        start: Start) -> None:
    """A command for another system or component, or for every system (target 0), is
    answered FAILED and not acted on (PX4 MavlinkReceiver::evaluate_target_ok); a request for
    the autopilot's capabilities may be broadcast."""
    client, _ = await start()
    for target in ((2, 1), (1, 7), (0, 0)):
        assert await client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1,
                                    target=target) == M.MAV_RESULT_FAILED, target
    assert await client.command(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1,
                                target=(0, 0)) == M.MAV_RESULT_ACCEPTED
    assert await client.command(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1,
                                target=(2, 0)) == M.MAV_RESULT_FAILED
    assert not (await client.heartbeat()).base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED

    assert await client.command(M.MAV_CMD_DO_SET_SERVO, 1, 1500) == M.MAV_RESULT_UNSUPPORTED
    assert await client.command(M.MAV_CMD_DO_SET_MODE, 1, 4, 3, use_int=True) == 0
    assert await client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, use_int=True) == 0
    await client.heartbeat(lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
    assert await client.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION,
                                use_int=True) == M.MAV_RESULT_ACCEPTED
    # a mis-sent COMMAND_INT / COMMAND_LONG, as PX4 spots them (notes 1.4)
    client.send(M.MAVLink_command_int_message(1, 1, 0, M.MAV_CMD_NAV_LAND, 0, 0, NAN, NAN, NAN,
                                              NAN, 0x7FF80000, 0x7FF80000, NAN))
    await client.wait_for(lambda m: any(a.command == M.MAV_CMD_NAV_LAND for a in client.acks), 5)
    assert client.acks[-1].result == M.MAV_RESULT_DENIED
    assert await client.command(M.MAV_CMD_NAV_LAND, 0, 0, 0, NAN, 2147483647.0, 2147483647.0,
                                0) == M.MAV_RESULT_DENIED
    # the SET_MODE message is answered like DO_SET_MODE
    client.send(M.MAVLink_set_mode_message(1, 1, Px4Mode.LAND.custom_mode))
    await client.wait_for(lambda m: client.acks[-1].command == M.MAV_CMD_DO_SET_MODE, 5)
    assert client.acks[-1].result == M.MAV_RESULT_ACCEPTED
    await client.heartbeat(lambda m: m.custom_mode == LAND)


@pytest.mark.asyncio
async def test_sysid_option_changes_identity_and_targets(start: Start) -> None:
    client, _ = await start(sysid=7)
    hb = await client.heartbeat()
    assert hb.get_srcSystem() == 7
    assert as_int32((await read_param(client, "MAV_SYS_ID", sysid=7)).param_value) == 7
    assert await client.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                target=(1, 1)) == M.MAV_RESULT_FAILED  # not system 1 now
    assert await client.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                target=(7, 1)) == M.MAV_RESULT_ACCEPTED


@pytest.mark.asyncio
async def test_ping_and_timesync(start: Start) -> None:
    client, _ = await start()
    client.send(M.MAVLink_ping_message(123456, 7, 0, 0))
    ping = await client.wait_type("PING", lambda m: m.seq == 7)
    assert (ping.time_usec, ping.target_system, ping.target_component) == (123456, 245, 190)
    request = await client.wait_type("TIMESYNC", lambda m: m.tc1 == 0)
    assert abs(request.ts1 / 1e6 - client.sim_ms) < 200
    client.send(M.MAVLink_timesync_message(0, 42))
    reply = await client.wait_type("TIMESYNC", lambda m: m.ts1 == 42)
    assert abs(reply.tc1 / 1e6 - client.sim_ms) < 200


# -- hostile input ------------------------------------------------------------------------------

@pytest.mark.asyncio
async def test_garbage_and_nan_input_survive(start: Start) -> None:
    client, mock = await start()
    pos = await take_off(client)
    client.setpoint = lambda: position_hold(pos)
    await client.wait_sim(0.2)
    assert await client.set_mode(6) == M.MAV_RESULT_ACCEPTED
    before = mock.counters()
    rng = np.random.default_rng(3)
    good = attitude_target(0.5).pack(M.MAVLink(None, 245, 190))
    corrupted = bytearray(good)
    corrupted[-3] ^= 0xFF  # breaks the CRC
    unknown = bytearray(good)
    unknown[7:10] = (60000).to_bytes(3, "little")  # a message id nobody knows
    for _ in range(20):
        size = int(rng.integers(1, 300))
        client.ep.send_raw(rng.integers(0, 256, size, dtype=np.uint8).tobytes())
    for raw in (good[:10], good[:-1], bytes(corrupted), bytes(unknown), b"\xfd" * 40, b""):
        client.ep.send_raw(raw)
    hostile = [
        attitude_target(NAN), attitude_target(math.inf), attitude_target(0.5, (NAN, 0, 0, 0)),
        attitude_target(0.5, (0.0, 0.0, 0.0, 0.0)),
        M.MAVLink_set_attitude_target_message(0, 1, 1, 0, [1, 0, 0, 0], 0, 0, math.inf, 0.5),
        position_hold((NAN, 0.0, -2.0)), position_hold((1e9, 0.0, -2.0)),
        M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 7, 2552, 0, 0, -2, 0, 0, 0, 0,
                                                        0, 0, 0, 0),  # LOCAL_OFFSET_NED
        M.MAVLink_set_attitude_target_message(0, 9, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.9),
        M.MAVLink_set_position_target_local_ned_message(0, 9, 1, 1, 2552, 50, 50, -20, 0, 0,
                                                        0, 0, 0, 0, 0, 0),  # for system 9
        M.MAVLink_vfr_hud_message(1.0, 2.0, 3, 4, 5.0, 6.0),  # not handled by an autopilot
        M.MAVLink_param_set_message(1, 1, b"NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32),
    ]
    for _ in range(5):
        for msg in hostile:
            client.send(msg)
        await client.wait_sim(0.2)
    await client.wait_sim(2.0)
    after = mock.counters()
    assert after["bad_frames"] > before["bad_frames"]
    assert after["rejected_setpoints"] >= before["rejected_setpoints"] + 5 * 8
    assert after["foreign_target"] >= before["foreign_target"] + 5 * 2
    assert after["unknown_messages"] > before["unknown_messages"]
    assert after["sim_time_s"] > before["sim_time_s"] + 2.5
    # telemetry intact, nothing non-finite integrated, the vehicle still holds in OFFBOARD
    assert (await client.heartbeat()).custom_mode == OFFBOARD
    lpn = await client.wait_type("LOCAL_POSITION_NED")
    p = np.array([lpn.x, lpn.y, lpn.z])
    assert np.all(np.isfinite(p)) and np.linalg.norm(p - pos) < 0.5


@pytest.mark.asyncio
async def test_lint_reports_what_px4_flies_but_is_likely_a_bug(start: Start) -> None:
    """Thrust 1.3 is flown as PX4 v1.14-1.16 flies it (passed on, the allocation saturates it:
    full thrust, the vehicle climbs) and --lint reports it; so are a non-unit quaternion and
    setpoints slower than 2 Hz."""
    client, mock = await start(lint=True)
    pos = await take_off(client)
    client.setpoint = lambda: attitude_target(0.5)
    await client.wait_sim(0.5)
    assert await client.set_mode(6) == M.MAV_RESULT_ACCEPTED
    client.setpoint = lambda: attitude_target(1.3)
    await client.wait_sim(1.0)
    climb = -(pos_of(client)[2] - pos[2])
    assert climb > 1.0, climb  # at full thrust, not refused: PX4 would climb too
    assert mock.vehicle.nav_state == Px4Mode.OFFBOARD and not mock.vehicle.failsafe
    client.setpoint = lambda: attitude_target(0.5, (0.9, 0.0, 0.0, 0.0))
    await client.wait_sim(0.5)
    client.setpoint_period_ms = 700  # 1.4 Hz: still within COM_OF_LOSS_T, but below 2 Hz
    await client.wait_sim(2.5)
    found = mock.counters()["lint"]
    assert {"thrust_range", "quaternion_norm", "setpoint_rate"} <= set(found), found
    assert "1.30 outside [0, 1]" in found["thrust_range"]["example"]
    assert any(t.startswith("lint: SET_ATTITUDE_TARGET thrust 1.30") for t in client.texts)


@pytest.mark.asyncio
async def test_without_lint_nothing_is_reported(start: Start) -> None:
    client, mock = await start()
    client.setpoint = lambda: attitude_target(1.3)
    await client.wait_sim(0.5)
    assert "lint" not in mock.counters()
    assert not any(t.startswith("lint:") for t in client.texts)
