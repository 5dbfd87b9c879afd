"""Interop: MAVSDK 4.x, the native binding (``pip install mavsdk``: the package a new user gets),
flies the mock through its Action, Offboard and Mission plugins.

The mock runs in this process at a moderate speed factor (MAVSDK's timeouts run on wall time);
MAVSDK reaches it over UDP on loopback. Every step waits on what MAVSDK reports (its telemetry
and its mission progress), under a timeout that names what was awaited.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
import pytest

try:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan
    from mavsdk.asyncio.plugins.offboard import (Attitude, OffboardAsync, PositionNedYaw,
                                                 VelocityNedYaw)
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
except ImportError as exc:
    pytest.skip(f"MAVSDK 4.x (the native binding) cannot be imported ({exc}); "
                "pip install '.[test]' installs it", allow_module_level=True)

from interop import first, free_port

from mock_autopilot.runner import MockAutopilot, MockConfig

SPEED = 4.0


class Session:
    """The mock and a MAVSDK ground station connected to it, with the plugins the tests use."""

    async def __aenter__(self) -> Session:
        port = free_port()
        self.mock = await MockAutopilot(MockConfig(link=f"udpout:127.0.0.1:{port}",
                                                   lock_peer=True, speed=SPEED)).start()
        self.mavsdk = Mavsdk(Configuration.create_with_component_type(
            ComponentType.GROUND_STATION))
        try:
            await self.mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = await self.mavsdk.first_autopilot(timeout_s=20.0)
            assert system is not None, "MAVSDK found no autopilot"
            self.action, self.telemetry = ActionAsync(system), TelemetryAsync(system)
            self.offboard, self.mission = OffboardAsync(system), MissionAsync(system)
            await first(self.telemetry.subscribe_health(), lambda h: h.is_global_position_ok
                        and h.is_home_position_ok and h.is_armable, 20, "health ok")
            self.home = await first(self.telemetry.subscribe_home(),
                                    lambda h: math.isfinite(h.latitude_deg), 10, "home")
        except BaseException:
            await self.__aexit__()
            raise
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.mavsdk.destroy()
        await self.mock.stop()

    def geo(self, north_m: float, east_m: float) -> tuple[float, float]:
        """Latitude and longitude north_m, east_m from home (the mock's own projection)."""
        lat, lon, _ = self.mock.config.home.geodetic(np.array([north_m, east_m, 0.0]))
        return lat, lon

    def ned_m(self) -> np.ndarray:
        """The vehicle's true position, NED from home [m]."""
        return np.asarray(self.mock.core.state.pos_ned_m, dtype=float)

    async def until(self, pred: Callable[[], bool], timeout_s: float, what: str) -> None:
        try:
            async with asyncio.timeout(timeout_s):
                while not pred():
                    await asyncio.sleep(0.05)  # polling the in-process mock's state
        except TimeoutError:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}") from None

    async def disarmed_at_home(self) -> None:
        await first(self.telemetry.subscribe_armed(), lambda armed: not armed, 90,
                    "auto-disarm after landing")
        print(f"disarmed {np.hypot(*self.ned_m()[:2]):.2f} m from home")
        assert np.hypot(*self.ned_m()[:2]) < 0.3 and self.mock.core.landed  # RTL lands at home


async def call(what: str, coro: Awaitable[Any]) -> Any:
    """A MAVSDK call; a refusal fails the test with what was asked."""
    try:
        return await coro
    except Exception as exc:
        raise AssertionError(f"MAVSDK {what}: {exc}") from exc


@pytest.mark.asyncio
async def test_mavsdk4_action_goto_offboard_and_land() -> None:
    async with Session() as s:
        await call("set_takeoff_altitude", s.action.set_takeoff_altitude(4.0))
        await call("arm", s.action.arm())
        await call("takeoff", s.action.takeoff())
        await first(s.telemetry.subscribe_position(), lambda p: p.relative_altitude_m > 3.7,
                    30, "the take-off to 4 m")
        # goto_location: DO_REPOSITION, flown in HOLD to a point 12 m north-east
        lat, lon = s.geo(8.0, 9.0)
        await call("goto_location", s.action.goto_location(
            lat, lon, s.home.absolute_altitude_m + 5.0, 0.0))
        await s.until(lambda: np.linalg.norm(s.ned_m() - [8.0, 9.0, -5.0]) < 0.5, 40,
                      "goto_location's point")
        # Offboard: position, then velocity, then attitude setpoints, each flown
        await call("set_position_ned", s.offboard.set_position_ned(
            PositionNedYaw(2.0, 3.0, -6.0, 90.0)))
        await call("offboard start", s.offboard.start())
        await first(s.telemetry.subscribe_flight_mode(), lambda m: m.name == "OFFBOARD", 10,
                    "OFFBOARD")
        await s.until(lambda: np.linalg.norm(s.ned_m() - [2.0, 3.0, -6.0]) < 0.3, 40,
                      "the offboard position setpoint")
        await first(s.telemetry.subscribe_attitude_euler(),
                    lambda e: abs(e.yaw_deg - 90.0) < 3.0, 20, "yaw 90 deg")
        north0 = float(s.ned_m()[0])
        await call("set_velocity_ned", s.offboard.set_velocity_ned(
            VelocityNedYaw(1.5, 0.0, 0.0, 90.0)))
        vel = await first(s.telemetry.subscribe_velocity_ned(),
                          lambda v: abs(v.north_m_s - 1.5) < 0.15 and abs(v.down_m_s) < 0.2,
                          20, "1.5 m/s north")
        assert abs(vel.east_m_s) < 0.2
        await s.until(lambda: s.ned_m()[0] > north0 + 3.0, 20, "3 m flown north")
        await call("set_attitude", s.offboard.set_attitude(Attitude(0.0, 0.0, 90.0, 0.5)))
        await first(s.telemetry.subscribe_attitude_euler(),
                    lambda e: abs(e.roll_deg) < 2.0 and abs(e.pitch_deg) < 2.0, 10,
                    "level on the attitude setpoint")
        await call("offboard stop", s.offboard.stop())
        await first(s.telemetry.subscribe_flight_mode(), lambda m: m.name == "HOLD", 10,
                    "HOLD after offboard")
        # land where it is, then the auto-disarm
        here = s.ned_m()
        await call("land", s.action.land())
        await first(s.telemetry.subscribe_flight_mode(), lambda m: m.name == "LAND", 10, "LAND")
        await first(s.telemetry.subscribe_armed(), lambda armed: not armed, 90,
                    "auto-disarm after landing")
        assert np.hypot(*(s.ned_m() - here)[:2]) < 1.0 and s.mock.core.landed
        assert s.mock.counters()["rejected_setpoints"] == 0


@pytest.mark.asyncio
async def test_mavsdk4_mission_of_four_waypoints_then_return_to_launch() -> None:
    async with Session() as s:
        corners = [(10.0, 0.0), (10.0, 10.0), (0.0, 10.0), (5.0, 5.0)]
        items = []
        for north, east in corners:
            lat, lon = s.geo(north, east)
            items.append(MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=5.0,
                                     speed_m_s=4.0, is_fly_through=False,
                                     acceptance_radius_m=1.0, yaw_deg=float("nan"),
                                     vehicle_action=MissionItem.VehicleAction.NONE))
        await call("upload_mission", s.mission.upload_mission(MissionPlan(items)))
        downloaded = await call("download_mission", s.mission.download_mission())
        assert len(downloaded.mission_items) == 4
        for up, down in zip(items, downloaded.mission_items):
            assert (down.latitude_deg, down.longitude_deg) == pytest.approx(
                (up.latitude_deg, up.longitude_deg), abs=1e-7)
            assert down.relative_altitude_m == pytest.approx(5.0, abs=0.01)
        await call("set_return_to_launch_altitude", s.action.set_return_to_launch_altitude(8.0))
        await call("arm", s.action.arm())
        reached: list[tuple[float, float]] = []

        async def watch() -> None:  # where the vehicle is as MAVSDK reports each item done
            async for p in s.mission.subscribe_mission_progress():
                while len(reached) < p.current and len(reached) < len(corners):
                    reached.append(tuple(float(v) for v in s.ned_m()[:2]))
                if p.current == p.total == 4:
                    return
        watcher = asyncio.create_task(watch())
        await call("start_mission", s.mission.start_mission())
        await first(s.telemetry.subscribe_flight_mode(), lambda m: m.name == "MISSION", 10,
                    "MISSION")
        try:
            async with asyncio.timeout(90):
                await watcher
                while not await s.mission.is_mission_finished():
                    await asyncio.sleep(0.1)  # MAVSDK's own view of the end
        except TimeoutError:
            watcher.cancel()
            raise AssertionError(f"the mission did not finish; reached {reached}") from None
        # MAVSDK's progress moves past item k as the vehicle reaches it (within its 1 m radius)
        print("items reached at", [tuple(round(v, 2) for v in at) for at in reached])
        assert len(reached) == 4
        for (north, east), at in zip(corners, reached):
            assert math.hypot(at[0] - north, at[1] - east) < 1.5, (north, east, at)
        # return_to_launch: climb to the 8 m set through MAVSDK, home, land, disarm
        await call("return_to_launch", s.action.return_to_launch())
        await first(s.telemetry.subscribe_flight_mode(),
                    lambda m: m.name == "RETURN_TO_LAUNCH", 10, "RTL")
        await first(s.telemetry.subscribe_position(), lambda p: p.relative_altitude_m > 7.7,
                    30, "the climb to RTL_RETURN_ALT")
        await s.disarmed_at_home()
