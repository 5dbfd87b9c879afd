"""Benchmark of the mock autopilot: achieved speed factor under load, and the cost of a step.

1. Starts ``python -m mock_autopilot --udp PORT --speed 20`` (telemetry at PX4's default onboard
   rates) and flies it from this process: arm, takeoff, then OFFBOARD with SET_ATTITUDE_TARGET
   streamed at 100 Hz of wall time (a small altitude loop on LOCAL_POSITION_NED). The achieved
   speed factor is simulated seconds (the autopilot's time_boot_ms) per wall second.
2. Times, in-process, one 1 kHz step of the flight core alone, and of the whole per-step work of
   the mock (commander + flight core + telemetry building and packing), hovering.

Usage: python bench/bench_mock.py [--speed 20] [--seconds 10]
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import socket
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as M

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import quadmodel  # noqa: E402
from mavio import Px4Mode, open_endpoint  # noqa: E402
from mock_autopilot import flight  # noqa: E402
from mock_autopilot.params import ParamStore  # noqa: E402
from mock_autopilot.telemetry import GeoOrigin, Telemetry  # noqa: E402
from mock_autopilot.vehicle import Vehicle  # noqa: E402


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def fly(speed: float, seconds: float) -> dict[str, float]:
    port = _free_udp_port()
    ep = await open_endpoint(f"udpin:127.0.0.1:{port}", source_system=245, source_component=190)
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "mock_autopilot", "--udp", str(port), "--speed", f"{speed:g}",
        env=dict(os.environ, PYTHONPATH=str(ROOT)), stdin=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.PIPE)
    latest: dict[str, Any] = {}
    received = 0

    async def reader() -> None:
        nonlocal received
        async for msg in ep:
            latest[msg.get_type()] = msg
            received += 1

    task = asyncio.create_task(reader())

    async def until(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
        async with asyncio.timeout(timeout_s):
            while not pred():
                await asyncio.sleep(0.005)  # polling a condition, not sequencing

    async def command(cmd: int, *p: float) -> None:
        params = list(p) + [math.nan] * (7 - len(p))
        latest.pop("COMMAND_ACK", None)
        ep.send(M.MAVLink_command_long_message(1, 1, cmd, 0, *params))
        await until(lambda: "COMMAND_ACK" in latest, 5, f"ACK {cmd}")
        ack = latest["COMMAND_ACK"]
        if ack.result != 0:
            raise RuntimeError(f"command {cmd} refused: {ack}")

    try:
        await until(lambda: "HEARTBEAT" in latest, 20, "heartbeat")
        await command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        await command(M.MAV_CMD_NAV_TAKEOFF)
        await until(lambda: latest["HEARTBEAT"].custom_mode == Px4Mode.HOLD.custom_mode
                    and latest["LOCAL_POSITION_NED"].z < -2.0, 30, "takeoff")
        z_ref = latest["LOCAL_POSITION_NED"].z
        sent = 0

        def setpoint() -> None:
            nonlocal sent
            lpn = latest["LOCAL_POSITION_NED"]
            thrust = 0.5 + 0.08 * (lpn.z - z_ref) + 0.1 * lpn.vz
            ep.send(M.MAVLink_set_attitude_target_message(
                0, 1, 1, 0b111, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, min(max(thrust, 0.0), 1.0)))
            sent += 1

        async def stream() -> None:
            period, t_next = 0.01, time.perf_counter()
            while True:
                setpoint()
                t_next += period
                await asyncio.sleep(max(t_next - time.perf_counter(), 0.0))

        streamer = asyncio.create_task(stream())
        await asyncio.sleep(0.2)
        await command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        ms0, wall0 = latest["ATTITUDE"].time_boot_ms, time.perf_counter()
        rx0, sent0 = received, sent
        await asyncio.sleep(seconds)
        ms1, wall1 = latest["ATTITUDE"].time_boot_ms, time.perf_counter()
        mode = latest["HEARTBEAT"].custom_mode
        alt = -latest["LOCAL_POSITION_NED"].z
        streamer.cancel()
        wall = wall1 - wall0
        return {"achieved_speed": (ms1 - ms0) / 1000 / wall, "wall_s": wall,
                "telemetry_msgs_per_wall_s": (received - rx0) / wall,
                "setpoints_per_wall_s": (sent - sent0) / wall,
                "offboard": float(mode == Px4Mode.OFFBOARD.custom_mode), "alt_m": alt}
    finally:
        if proc.returncode is None:
            proc.terminate()
        _, err = await proc.communicate()
        task.cancel()
        ep.close()
        summary = err.decode().strip().splitlines()
        print("mock:", summary[-1] if summary else "(no output)")


def step_costs(n: int = 20000) -> dict[str, float]:
    """Per-step cost (µs, median of 5 runs of n/5 steps), hovering in HOLD."""
    params = ParamStore()
    plant = flight.mock_plant_params(quadmodel.default_vehicle().vehicle)
    core = flight.FlightCore(plant, params.flight_gains(), quadmodel.Disturbance(),
                             np.random.default_rng(0))
    vehicle = Vehicle(params, core)
    tel = Telemetry(vehicle, GeoOrigin(), mav_type=2, sysid=1)
    mav = M.MAVLink(None, 1, 1)
    vehicle.arm(True)
    vehicle.takeoff(None, 488.0)
    for _ in range(6000):
        vehicle.step(0.001)
    request = vehicle.target
    out: dict[str, list[float]] = {"flight_core_us": [], "mock_step_us": []}
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(n // 5):
            core.step(0.001, request)
        out["flight_core_us"].append((time.perf_counter() - t) / (n // 5) * 1e6)
        t = time.perf_counter()
        for _ in range(n // 5):
            vehicle.step(0.001)
            if vehicle.t_s >= tel.next_due_s:
                for msg in tel.due(vehicle.t_s):
                    msg.pack(mav)
        out["mock_step_us"].append((time.perf_counter() - t) / (n // 5) * 1e6)
    return {k: float(np.median(v)) for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speed", type=float, default=20.0)
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    costs = step_costs()
    print(f"per step (1 ms of sim time), hovering: flight core {costs['flight_core_us']:.1f} us;"
          f" whole mock step (commander + core + telemetry) {costs['mock_step_us']:.1f} us "
          f"-> at most {1e3 / costs['mock_step_us']:.0f}x real time on one core")
    r = asyncio.run(fly(args.speed, args.seconds))
    print(f"--speed {args.speed:g}: achieved {r['achieved_speed']:.2f}x over {r['wall_s']:.1f} s "
          f"wall ({r['achieved_speed'] / args.speed:.0%} of requested); telemetry "
          f"{r['telemetry_msgs_per_wall_s']:.0f} msg/s, setpoints "
          f"{r['setpoints_per_wall_s']:.0f}/s (wall), OFFBOARD {'yes' if r['offboard'] else 'NO'}, "
          f"altitude {r['alt_m']:.2f} m")


if __name__ == "__main__":
    main()
