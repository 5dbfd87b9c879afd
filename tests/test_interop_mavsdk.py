"""Interop: MAVSDK's gRPC API (mavsdk-grpc, imported as mavsdk_grpc; it was the mavsdk package
up to 3.x, with its bundled mavsdk_server) flies the mock.

MAVSDK's C++ core is a real third-party PX4 client: it must find the mock, see it healthy and
armable, arm it, enter OFFBOARD with attitude setpoints, climb, leave OFFBOARD (Hold), land and
see it disarm, all unchanged (notes/px4-offboard.md section 7). MAVSDK's own timeouts run on wall
time, so the mock runs at a moderate speed factor. The native binding (mavsdk 4.x) has its own
test, test_interop_mavsdk4.py.
"""

from __future__ import annotations

import asyncio
import socket
from typing import Any

import pytest

try:
    from mavsdk_grpc import System
    from mavsdk_grpc.offboard import Attitude
    from mavsdk_grpc.telemetry import LandedState
except ImportError as exc:
    pytest.skip(f"MAVSDK's gRPC API cannot be imported ({exc}); pip install '.[test]' installs "
                "mavsdk-grpc", allow_module_level=True)

from interop import first, free_port

from mock_autopilot.runner import MockAutopilot, MockConfig

SPEED = 4.0
HOVER = 0.5  # MPC_THR_HOVER default


@pytest.mark.asyncio
@pytest.mark.filterwarnings("ignore::DeprecationWarning:mavsdk_grpc")
async def test_mavsdk_flies_the_mock() -> None:
    udp_port = free_port()
    drone = System(port=free_port(socket.SOCK_STREAM))
    mock = MockAutopilot(MockConfig(link=f"udpout:127.0.0.1:{udp_port}", lock_peer=True,
                                    speed=SPEED))
    try:
        # mavsdk_server opens its gRPC port only once it has discovered a system
        await mock.start()
        async with asyncio.timeout(30):
            await drone.connect(system_address=f"udpin://127.0.0.1:{udp_port}")
        await first(drone.core.connection_state(), lambda s: s.is_connected, 30, "connection")
        await first(drone.telemetry.health(),
                    lambda h: h.is_global_position_ok and h.is_home_position_ok and h.is_armable,
                    20, "health ok")
        await drone.action.arm()
        await first(drone.telemetry.armed(), bool, 10, "armed")

        await drone.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, HOVER + 0.08))
        await drone.offboard.start()
        assert await drone.offboard.is_active()
        await first(drone.telemetry.flight_mode(), lambda m: m.name == "OFFBOARD", 10,
                    "OFFBOARD in the heartbeat")
        pos = await first(drone.telemetry.position(), lambda p: p.relative_altitude_m > 1.5, 30,
                          "a climb above 1.5 m")
        assert abs(pos.relative_altitude_m) < 20
        await drone.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, HOVER))
        await drone.offboard.stop()
        await first(drone.telemetry.flight_mode(), lambda m: m.name == "HOLD", 10, "HOLD")
        assert not await drone.offboard.is_active()

        await drone.action.land()
        await first(drone.telemetry.landed_state(), lambda s: s == LandedState.ON_GROUND, 60,
                    "landed")
        await first(drone.telemetry.armed(), lambda armed: not armed, 30, "auto-disarm")
        counters = mock.counters()
        assert counters["handled"] > 10 and counters["rejected_setpoints"] == 0
    finally:
        await mock.stop()
        _stop_server(drone)


def _stop_server(drone: Any) -> None:
    proc = getattr(drone, "_server_process", None)
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait(timeout=10)
    drone._stop_mavsdk_server = lambda: None  # its __del__ would run at interpreter exit
