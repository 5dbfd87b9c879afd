"""Missions on the mock as PX4 serves them: upload, download and clear of the mission, fence
and rally lists, then AUTO.MISSION flown to the end with MISSION_ITEM_REACHED, RTL home and the
auto-disarm."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M
from test_mock_links import Client, until

from mavio import Px4Mode, open_endpoint
from mock_autopilot.runner import MockAutopilot, MockConfig
from mock_autopilot.telemetry import GeoOrigin

HOME = GeoOrigin()


def waypoints(n: int = 4, alt_m: float = 8.0) -> list[tuple[float, float, float]]:
    """A square-ish path of n points about 15 m apart (lat, lon, relative alt)."""
    out = []
    for k in range(n):
        north, east = 15.0 * (1 + (k % 2)), 15.0 * (k // 2)
        lat = HOME.lat_deg + math.degrees(north / 6371000.0)
        lon = HOME.lon_deg + math.degrees(east / (6371000.0 * math.cos(math.radians(
            HOME.lat_deg))))
        out.append((lat, lon, alt_m))
    return out


def item(seq: int, lat: float, lon: float, alt: float, command: int = M.MAV_CMD_NAV_WAYPOINT,
         mission_type: int = 0, accept_m: float = 1.0, param1: float = 0.0) -> object:
    return M.MAVLink_mission_item_int_message(
        1, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command, 0, 1, param1, accept_m, 0.0,
        math.nan, int(round(lat * 1e7)), int(round(lon * 1e7)), alt, mission_type)


async def upload(c: Client, items: list[object], mission_type: int = 0) -> int:
    """The client side of a mission upload; returns the MISSION_ACK result."""
    start = len(c.got)
    c.ep.send(M.MAVLink_mission_count_message(1, 1, len(items), mission_type))
    served: set[int] = set()
    async with asyncio.timeout(10.0):
        while True:
            for _, m in c.got[start:]:
                if m.get_type() == "MISSION_REQUEST_INT" and m.seq not in served:
                    served.add(m.seq)
                    c.ep.send(items[m.seq])
                if m.get_type() == "MISSION_ACK" and m.mission_type == mission_type:
                    return int(m.type)
            start = len(c.got)
            await asyncio.sleep(0.01)  # waiting on the mock's next request


async def download(c: Client, mission_type: int = 0) -> list[object]:
    start = len(c.got)
    c.ep.send(M.MAVLink_mission_request_list_message(1, 1, mission_type))
    await until(lambda: any(m.get_type() == "MISSION_COUNT" for _, m in c.got[start:]))
    count = next(m.count for _, m in c.got[start:] if m.get_type() == "MISSION_COUNT")
    out = []
    for seq in range(count):
        mark = len(c.got)
        c.ep.send(M.MAVLink_mission_request_int_message(1, 1, seq, mission_type))
        await until(lambda: any(m.get_type() == "MISSION_ITEM_INT" and m.seq == seq
                                for _, m in c.got[mark:]))
        out.append(next(m for _, m in c.got[mark:] if m.get_type() == "MISSION_ITEM_INT"))
    c.ep.send(M.MAVLink_mission_ack_message(1, 1, M.MAV_MISSION_ACCEPTED, mission_type))
    return out


async def command(c: Client, cmd: int, *params: float) -> int:
    mark = len(c.got)
    p = list(params) + [0.0] * (7 - len(params))
    c.ep.send(M.MAVLink_command_long_message(1, 1, cmd, 0, *p))
    await until(lambda: any(m.get_type() == "COMMAND_ACK" and m.command == cmd
                            for _, m in c.got[mark:]))
    return next(m.result for _, m in c.got[mark:]
                if m.get_type() == "COMMAND_ACK" and m.command == cmd)


async def take_off(c: Client, mock: MockAutopilot) -> None:
    """Arm and NAV_TAKEOFF to MIS_TAKEOFF_ALT; returns once in HOLD above 2 m."""
    await until(lambda: mock.vehicle.state.heading_valid)
    assert await command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert await command(c, M.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7) == M.MAV_RESULT_ACCEPTED
    await until(lambda: mock.vehicle.nav_state == Px4Mode.HOLD
                and -mock.vehicle.state.pos_ned_m[2] > 2.0, timeout_s=30.0)


@pytest.mark.asyncio
async def test_mission_fence_and_rally_lists_upload_download_and_clear() -> None:
    async with MockAutopilot(MockConfig(speed=2.0)) as mock:
        c = Client(await open_endpoint(mock.url, source_system=255, source_component=190))
        try:
            wps = waypoints()
            assert await upload(c, [item(k, *w) for k, w in enumerate(wps)]) == \
                M.MAV_MISSION_ACCEPTED
            got = await download(c)
            assert [(m.seq, m.command, m.x, m.y, m.z) for m in got] == [
                (k, M.MAV_CMD_NAV_WAYPOINT, int(round(w[0] * 1e7)), int(round(w[1] * 1e7)),
                 w[2]) for k, w in enumerate(wps)]
            fence = [item(k, *w, command=M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                          mission_type=1, param1=4) for k, w in enumerate(wps)]  # 4 vertices
            assert await upload(c, fence, mission_type=1) == M.MAV_MISSION_ACCEPTED
            assert len(await download(c, 1)) == 4 and len(await download(c, 2)) == 0
            assert len(await download(c)) == 4  # the fence did not touch the mission
            mark = len(c.got)
            c.ep.send(M.MAVLink_mission_clear_all_message(1, 1, 1))
            await until(lambda: any(m.get_type() == "MISSION_ACK" for _, m in c.got[mark:]))
            assert len(await download(c, 1)) == 0 and len(await download(c)) == 4
            # an item out of sequence is asked for again; a foreign upload item is denied
            mark = len(c.got)
            c.ep.send(M.MAVLink_mission_count_message(1, 1, 2, 0))
            c.ep.send(item(1, *wps[1]))
            await until(lambda: sum(m.get_type() == "MISSION_REQUEST_INT" and m.seq == 0
                                    for _, m in c.got[mark:]) >= 2)
        finally:
            await c.close()


@pytest.mark.asyncio
async def test_mission_start_arms_and_starts_a_valid_mission_only() -> None:
    """MISSION_START as PX4's Commander takes it: DENIED with no mission ("No valid mission")
    or a first item outside it; with one, AUTO.MISSION and the arming, from the disarmed
    vehicle, at the first item asked for."""
    async with MockAutopilot(MockConfig(speed=5.0)) as mock:
        c = Client(await open_endpoint(mock.url, source_system=255, source_component=190))
        try:
            await until(lambda: mock.vehicle.state.heading_valid)
            assert await command(c, M.MAV_CMD_MISSION_START, 0, 0) == M.MAV_RESULT_DENIED
            assert any(m.get_type() == "STATUSTEXT" and "No valid mission" in m.text
                       for _, m in c.got)
            assert not mock.vehicle.armed and mock.vehicle.nav_state != Px4Mode.MISSION
            wps = waypoints()
            assert await upload(c, [item(k, *w) for k, w in enumerate(wps)]) == \
                M.MAV_MISSION_ACCEPTED
            for first in (4, -2, math.nan):  # 4 items: 0 to 3 (or -1, where it stands)
                assert await command(c, M.MAV_CMD_MISSION_START, first) == \
                    M.MAV_RESULT_DENIED, first
            assert not mock.vehicle.armed
            mock.vehicle.set_mission_current(1)
            assert await command(c, M.MAV_CMD_MISSION_START, -1) == M.MAV_RESULT_ACCEPTED
            assert mock.vehicle.armed and mock.vehicle.nav_state == Px4Mode.MISSION
            assert mock.vehicle.mission_current == 1  # -1: where the mission stands
            assert await command(c, M.MAV_CMD_MISSION_START, 2) == M.MAV_RESULT_ACCEPTED
            assert mock.vehicle.mission_current == 2
        finally:
            await c.close()


@pytest.mark.asyncio
async def test_a_mission_is_flown_to_the_end_then_rtl_lands_home_and_disarms() -> None:
    params = {"RTL_RETURN_ALT": 12.0, "MPC_XY_CRUISE": 5.0}
    async with MockAutopilot(MockConfig(speed=10.0, autopilot_params=params)) as mock:
        c = Client(await open_endpoint(mock.url, source_system=255, source_component=190))
        try:
            wps = waypoints()
            assert await upload(c, [item(k, *w) for k, w in enumerate(wps)]) == \
                M.MAV_MISSION_ACCEPTED
            await until(lambda: mock.vehicle.state.heading_valid)
            assert await command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
            assert await command(c, M.MAV_CMD_MISSION_START, 0, 0) == M.MAV_RESULT_ACCEPTED
            assert mock.vehicle.nav_state == Px4Mode.MISSION
            def reached() -> list[int]:  # in order, without PX4's repeats of the last one
                seqs = [m.seq for _, m in c.got if m.get_type() == "MISSION_ITEM_REACHED"]
                return [q for k, q in enumerate(seqs) if k == 0 or q != seqs[k - 1]]
            await until(lambda: 3 in reached(), timeout_s=60.0)
            assert reached() == [0, 1, 2, 3]
            await until(lambda: mock.vehicle.nav_state == Px4Mode.HOLD, timeout_s=10.0)
            # MISSION_CURRENT at PX4's slow rate says the mission is complete
            await until(lambda: any(m.get_type() == "MISSION_CURRENT" and m.mission_state ==
                                    M.MISSION_STATE_COMPLETE for _, m in c.got), timeout_s=10.0)
            ned = HOME.local(*wps[3][:2], HOME.alt_amsl_m + wps[3][2])
            pos = mock.vehicle.state.pos_ned_m
            assert math.hypot(pos[0] - ned[0], pos[1] - ned[1]) < 2.0  # at the last point
            assert abs(pos[2] - ned[2]) < 1.0
            assert await command(c, M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED
            peak = [0.0]

            def home_and_disarmed() -> bool:
                peak[0] = max(peak[0], -float(mock.vehicle.state.pos_ned_m[2]))
                return not mock.vehicle.armed

            await until(home_and_disarmed, timeout_s=90.0)
            pos = mock.vehicle.state.pos_ned_m
            assert math.hypot(pos[0], pos[1]) < 0.3 and mock.vehicle.core.landed
            # it climbed to the return altitude on the way: RTL_RETURN_ALT 12 m, but PX4 keeps at
            # least 2 NAV_ACC_RAD (20 m) 34 m from home
            # (RTL::calculate_return_alt_from_cone_half_angle)
            assert peak[0] >= 19.0
            currents = [m.seq for _, m in c.got if m.get_type() == "MISSION_CURRENT"]
            assert currents[-3:] == [1, 2, 3] or {1, 2, 3} <= set(currents)
        finally:
            await c.close()


@pytest.mark.asyncio
async def test_reposition_needs_the_change_mode_flag_and_is_taken_disarmed() -> None:
    """DO_REPOSITION as PX4's Commander takes it: UNSUPPORTED without param2's
    MAV_DO_REPOSITION_FLAGS_CHANGE_MODE or with any other bit; disarmed, ACCEPTED as a switch
    to HOLD, the point not taken (the navigator repositions only an armed vehicle)."""
    async with MockAutopilot(MockConfig(speed=5.0)) as mock:
        c = Client(await open_endpoint(mock.url, source_system=255, source_component=190))
        try:
            await until(lambda: mock.vehicle.state.heading_valid)
            assert await command(c, M.MAV_CMD_DO_SET_MODE, 1, 3, 0) == M.MAV_RESULT_ACCEPTED
            assert mock.vehicle.nav_state == Px4Mode.POSCTL
            lat, lon, alt = waypoints(1)[0]
            for flags in (0.0, 2.0, 3.0, math.nan):
                assert await command(c, M.MAV_CMD_DO_REPOSITION, -1, flags, 0, math.nan, lat,
                                     lon, HOME.alt_amsl_m + alt) == M.MAV_RESULT_UNSUPPORTED
            assert mock.vehicle.nav_state == Px4Mode.POSCTL
            assert await command(c, M.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, lat, lon,
                                 HOME.alt_amsl_m + alt) == M.MAV_RESULT_ACCEPTED
            assert mock.vehicle.nav_state == Px4Mode.HOLD and not mock.vehicle.armed
            assert mock.vehicle._goto_goal is None  # the point is not taken disarmed
        finally:
            await c.close()


@pytest.mark.asyncio
async def test_reposition_change_speed_and_global_setpoints() -> None:
    """MAVSDK's goto_location (DO_REPOSITION as COMMAND_INT, relative altitude) after
    DO_CHANGE_SPEED, then SET_POSITION_TARGET_GLOBAL_INT in OFFBOARD."""
    async with MockAutopilot(MockConfig(speed=10.0)) as mock:
        c = Client(await open_endpoint(mock.url, source_system=255, source_component=190))
        try:
            await take_off(c, mock)
            assert await command(c, M.MAV_CMD_DO_CHANGE_SPEED, 1, 3.0) == M.MAV_RESULT_ACCEPTED
            assert mock.vehicle.cruise == 3.0
            lat, lon, _ = waypoints(1)[0]  # 15 m north of home
            mark = len(c.got)
            c.ep.send(M.MAVLink_command_int_message(
                1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_DO_REPOSITION, 0, 0, -1,
                1, 0, math.nan, int(round(lat * 1e7)), int(round(lon * 1e7)), 6.0))
            await until(lambda: any(m.get_type() == "COMMAND_ACK" and m.command ==
                                    M.MAV_CMD_DO_REPOSITION for _, m in c.got[mark:]))
            goal = HOME.local(lat, lon, HOME.alt_amsl_m + 6.0)

            def near(target: object, tol: float = 0.5) -> bool:
                return bool(np.linalg.norm(mock.vehicle.state.pos_ned_m - target) < tol)

            await until(lambda: near(goal), timeout_s=30.0)
            assert mock.vehicle.nav_state == Px4Mode.HOLD
            # offboard with global setpoints: 10 m east of the reposition point, 4 m up
            lat2, lon2, _ = waypoints(3)[2]
            target = HOME.local(lat2, lon2, HOME.alt_amsl_m + 4.0)

            def global_sp() -> object:
                return M.MAVLink_set_position_target_global_int_message(
                    0, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b110111111000,
                    int(round(lat2 * 1e7)), int(round(lon2 * 1e7)), 4.0, 0, 0, 0, 0, 0, 0,
                    0.0, 0.0)

            for _ in range(5):
                c.ep.send(global_sp())
                await asyncio.sleep(0.01)  # a few setpoints before the switch, as PX4 wants
            assert await command(c, M.MAV_CMD_DO_SET_MODE, 1, 6) == M.MAV_RESULT_ACCEPTED

            async def stream() -> None:
                while True:
                    c.ep.send(global_sp())
                    await asyncio.sleep(0.01)  # 100 Hz of wall time, 10 Hz of sim time

            task = asyncio.create_task(stream())
            try:
                await until(lambda: near(target), timeout_s=30.0)
            finally:
                task.cancel()
        finally:
            await c.close()


def fence_circle(seq: int, north_m: float, east_m: float, radius_m: float,
                 inclusion: bool = True) -> object:
    lat, lon, _ = HOME.geodetic(np.array([north_m, east_m, 0.0]))
    cmd = (M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION if inclusion
           else M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION)
    return M.MAVLink_mission_item_int_message(
        1, 1, seq, M.MAV_FRAME_GLOBAL_INT, cmd, 0, 1, radius_m, 0.0, 0.0, 0.0,
        int(round(lat * 1e7)), int(round(lon * 1e7)), 0.0, 1)


@pytest.mark.asyncio
async def test_an_uploaded_geofence_is_enforced_with_its_breach_action() -> None:
    """A 20 m inclusion circle around home: flying out of it brings GF_ACTION (default Hold:
    the vehicle stops just outside); back inside and out again with GF_ACTION 3, Return: home,
    land and disarm. A polygon of two vertices is refused, and the fence stays."""
    async with MockAutopilot(MockConfig(speed=10.0)) as mock:
        c = Client(await open_endpoint(mock.url, source_system=255, source_component=190))
        try:
            assert await upload(c, [fence_circle(0, 0.0, 0.0, 20.0)], mission_type=1) == \
                M.MAV_MISSION_ACCEPTED
            await take_off(c, mock)

            def reposition(north_m: float) -> None:  # at 2 m/s
                lat, lon, _ = HOME.geodetic(np.array([north_m, 0.0, 0.0]))
                c.ep.send(M.MAVLink_command_int_message(
                    1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_DO_REPOSITION, 0, 0,
                    2.0, 1, 0, math.nan, int(round(lat * 1e7)), int(round(lon * 1e7)), 3.0))

            def north() -> float:
                return float(mock.vehicle.state.pos_ned_m[0])

            reposition(40.0)  # out of the fence
            await until(lambda: mock.vehicle.fence_breaches == 1, timeout_s=30.0)
            breach = float(mock.vehicle.breach_pos_ned_m[0])
            print(f"breach seen at north {breach:.2f} m")
            assert 20.0 < breach < 20.3  # checked at 20 Hz: within 0.1 m at 2 m/s
            assert mock.vehicle.nav_state == Px4Mode.HOLD
            await until(lambda: any(m.get_type() == "STATUSTEXT" and
                                    "Geofence breached (outside the fence): Hold" in m.text
                                    for _, m in c.got))
            t_stop = mock.vehicle.t_s
            await until(lambda: mock.vehicle.t_s > t_stop + 3.0)
            print(f"held at north {north():.2f} m")
            assert north() < breach + 3.0  # held there (its braking distance), not flown to 40 m
            poly = M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
            bad = [M.MAVLink_mission_item_int_message(1, 1, k, M.MAV_FRAME_GLOBAL_INT, poly, 0, 1,
                                                      2, 0, 0, 0, 473977420 + k, 85455940, 0, 1)
                   for k in range(2)]
            assert await upload(c, bad, mission_type=1) == M.MAV_MISSION_ERROR
            assert mock.vehicle.geofence.zones[0].radius_m == 20.0  # the old fence stays
            mock.params.set("GF_ACTION", 3)
            reposition(10.0)  # back inside: the breach is over
            await until(lambda: north() < 15.0, timeout_s=30.0)
            reposition(40.0)
            await until(lambda: mock.vehicle.fence_breaches == 2, timeout_s=30.0)
            assert mock.vehicle.nav_state == Px4Mode.RTL
            await until(lambda: not mock.vehicle.armed, timeout_s=60.0)
            print(f"returned, landed {math.hypot(*mock.vehicle.state.pos_ned_m[:2]):.2f} m "
                  "from home")
            assert math.hypot(*mock.vehicle.state.pos_ned_m[:2]) < 0.3
        finally:
            await c.close()


def test_a_mission_ending_in_a_landing_completes_on_the_ground() -> None:
    """The vehicle alone, stepped: waypoint, then NAV_LAND; the land item is reached once on the
    ground (PX4's mission result), so MISSION_CURRENT says COMPLETE, then the auto-disarm."""
    from mock_autopilot.vehicle import Leg
    mock = MockAutopilot(MockConfig())
    v = mock.vehicle
    v.set_mission([Leg(0, M.MAV_CMD_NAV_WAYPOINT, (6.0, 0.0, -4.0), 1.0),
                   Leg(1, M.MAV_CMD_NAV_LAND, (6.0, 2.0, 0.0))])
    while not v.armable:
        v.step(0.001)
    assert v.arm(True) == 0 and v.set_mode(Px4Mode.MISSION) == 0
    for _ in range(60000):
        v.step(0.001)
        if not v.armed:
            break
    assert not v.armed and v.mission_finished and v.mission_reached == 1
    status = mock.telemetry.mission_status()[0]
    assert status.mission_state == M.MISSION_STATE_COMPLETE and status.seq == 1
    pos = v.state.pos_ned_m
    assert math.hypot(pos[0] - 6.0, pos[1] - 2.0) < 1.0  # landed at the land item
