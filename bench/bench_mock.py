"""Benchmark of the mock autopilot: achieved speed factor under load, and the cost of a step.

1. Starts ``python -m mock_autopilot --udp PORT --speed 20 --scenario S`` (telemetry at PX4's
   default onboard rates; default scenario field-gps, the hardest world) and flies it from this
   process: arm, takeoff, then OFFBOARD with SET_ATTITUDE_TARGET streamed at 100 Hz of wall time
   (a small altitude loop on LOCAL_POSITION_NED). The achieved speed factor is simulated seconds
   (the autopilot's time_boot_ms) per wall second. Commands are re-sent until ACKed (a lossy
   radio loses some).
2. Times, in-process, one 1 kHz step of the flight core for each element of the world added on
   its own (aerodynamics, turbulence, gusts, the gps estimator, battery sag, a motor fault), of
   field-gps's whole world, and of the whole per-step work of the mock (commander + flight core
   + telemetry building and packing), hovering, in the calm and in field-gps's world; and one
   message through the radio impairment.
3. The floor, measured in the same run: the plant's RK4 step alone (Plant.advance, hovering);
   no mock step can be cheaper, so 1000 / floor is the speed factor no mock could pass. The
   achieved speed is printed beside it.

Usage: python bench/bench_mock.py [--speed 20] [--seconds 10] [--scenario field-gps]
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
from mavio.impair import ImpairedPipe  # noqa: E402
from mock_autopilot.estimator import PRESETS  # noqa: E402
from mock_autopilot.params import ParamStore  # noqa: E402
from mock_autopilot.scenario import load_scenario  # noqa: E402
from quadmodel.power import MotorFault, PowerParams  # noqa: E402
from quadmodel.wind import Gust, WindParams  # noqa: E402
from quadmodel.world import WorldParams  # noqa: E402
from mock_autopilot.telemetry import GeoOrigin, Telemetry  # noqa: E402
from mock_autopilot.vehicle import Vehicle  # noqa: E402


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def fly(speed: float, seconds: float, scenario: str) -> dict[str, float]:
    port = _free_udp_port()
    ep = await open_endpoint(f"udpin:127.0.0.1:{port}", source_system=245, source_component=190)
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "mock_autopilot", "--udp", str(port), "--speed", f"{speed:g}",
        "--scenario", scenario,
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
        for attempt in range(20):
            ep.send(M.MAVLink_command_long_message(1, 1, cmd, attempt, *params))
            try:
                await until(lambda: "COMMAND_ACK" in latest, 0.5, f"ACK {cmd}")
                break
            except TimeoutError:
                continue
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


def core_step_cost(n: int = 20000, **world: Any) -> float:
    """One FlightCore step (µs, median of 5 runs of n/5), hovering in HOLD, in ``world``."""
    params = ParamStore()
    plant = flight.mock_plant_params(quadmodel.default_vehicle().vehicle)
    core = flight.FlightCore(plant, params.flight_gains(), quadmodel.Disturbance(),
                             np.random.default_rng(0), **world)
    core.set_pose((0.0, 0.0, -3.0))
    request = flight.hold_target(core.state, core.gains)
    for _ in range(2000):
        core.step(0.001, request)
    runs = []
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(n // 5):
            core.step(0.001, request)
        runs.append((time.perf_counter() - t) / (n // 5) * 1e6)
    return float(np.median(runs))


def world_costs() -> dict[str, float]:
    """The flight core's step cost with each world element on its own, and field-gps's."""
    aero = quadmodel.default_vehicle().aero
    field = load_scenario("field-gps")
    wind = WindParams(mean_enu_m_s=(4.0, 3.0, 0.0), turbulence="moderate")
    elements: dict[str, dict[str, Any]] = {
        "calm (paper model, truth)": {},
        "+ aerodynamics (rotor drag, damping)": {"aero": aero},
        "+ Dryden turbulence": {"world": WorldParams(wind=wind)},
        "+ a 1-cosine gust": {"world": WorldParams(wind=WindParams(
            gusts=(Gust(0.0, 1e6, (1.0, 0.0, 0.0)),)))},
        "+ gps estimator": {"estimator": PRESETS["gps"]},
        "+ battery sag": {"world": WorldParams(power=load_scenario("battery-sag").world.power)},
        "+ motor fault": {"world": WorldParams(power=PowerParams(
            motor_faults=(MotorFault(0.0, 1, 0.7),)))},
        "field-gps world (aero + turbulence + gps)": {
            "aero": aero, "world": field.world, "estimator": field.estimator},
    }
    return {name: core_step_cost(**kw) for name, kw in elements.items()}


def link_cost(n: int = 50000) -> float:
    """One message through field-gps's radio (push + pop), µs."""
    pipe: ImpairedPipe[int] = ImpairedPipe(load_scenario("field-gps").link_down,
                                           np.random.default_rng(0))
    t = time.perf_counter()
    for k in range(n):
        pipe.push(k, k * 1e-3)
        if pipe.next_release_s <= k * 1e-3:
            pipe.pop_due(k * 1e-3)
    return (time.perf_counter() - t) / n * 1e6


def plant_step_cost(n: int = 20000) -> float:
    """The floor: one Plant.advance (µs, median of 5 runs of n/5), hovering, no world."""
    vehicle = flight.mock_plant_params(quadmodel.default_vehicle().vehicle)
    plant = quadmodel.Plant(vehicle, quadmodel.hover_state((0.0, 0.0, 3.0), 0.0),
                            ground_z_enu_m=0.0)
    runs = []
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(n // 5):
            plant.advance(0.001)
        runs.append((time.perf_counter() - t) / (n // 5) * 1e6)
    return float(np.median(runs))


def step_costs(n: int = 20000, **world: Any) -> dict[str, float]:
    """Per-step cost (µs, median of 5 runs of n/5 steps), hovering in HOLD, in ``world``."""
    params = ParamStore()
    plant = flight.mock_plant_params(quadmodel.default_vehicle().vehicle)
    core = flight.FlightCore(plant, params.flight_gains(), quadmodel.Disturbance(),
                             np.random.default_rng(0), **world)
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
    ap.add_argument("--scenario", default="field-gps")
    args = ap.parse_args()
    base = None
    print("flight core step (1 ms of sim time), hovering, by world element:")
    for name, us in world_costs().items():
        base = us if base is None else base
        print(f"  {name:44s} {us:6.1f} us  ({us - base:+5.1f})")
    print(f"  radio impairment, one message (field-gps)    {link_cost():6.2f} us")
    field = load_scenario(args.scenario)
    worlds = {"calm": {}, args.scenario: {"aero": quadmodel.default_vehicle().aero,
                                          "world": field.world, "estimator": field.estimator}}
    floor = plant_step_cost()
    for name, kw in worlds.items():
        costs = step_costs(**kw)
        print(f"per step (1 ms of sim time), hovering, {name}: flight core "
              f"{costs['flight_core_us']:.1f} us; whole mock step (commander + core + telemetry) "
              f"{costs['mock_step_us']:.1f} us = {costs['mock_step_us'] / floor:.1f} floors "
              f"-> at most {1e3 / costs['mock_step_us']:.0f}x real time on one core")
    print(f"floor: the plant's RK4 step alone (Plant.advance) {floor:.1f} us "
          f"-> no mock step passes {1e3 / floor:.0f}x")
    r = asyncio.run(fly(args.speed, args.seconds, args.scenario))
    print(f"--scenario {args.scenario} --speed {args.speed:g}: achieved {r['achieved_speed']:.2f}x over {r['wall_s']:.1f} s "
          f"wall ({r['achieved_speed'] / args.speed:.0%} of requested); telemetry "
          f"{r['telemetry_msgs_per_wall_s']:.0f} msg/s, setpoints "
          f"{r['setpoints_per_wall_s']:.0f}/s (wall), OFFBOARD {'yes' if r['offboard'] else 'NO'}, "
          f"altitude {r['alt_m']:.2f} m")
    print(f"achieved {r['achieved_speed']:.1f}x beside the floor's {1e3 / floor:.0f}x "
          f"(Plant.advance {floor:.1f} us, measured above)")


if __name__ == "__main__":
    main()
