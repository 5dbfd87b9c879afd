"""Benchmark of the offboard app's control step in-process, stage by stage, beside its floor.

A Flight on a real UDP endpoint (loopback) is put in the tracking phase (armed, OFFBOARD, the
helix as reference, the delay predictor on with a 20 ms round trip); ODOMETRY frames encoded
by pymavlink are fed to the endpoint as datagrams, as its reader does, and each goes through
decode -> the app's handling -> the control step -> SET_ATTITUDE_TARGET sent to a loopback
socket. Printed: the median cost of each stage and of the whole, and the floor measured in
the same run: decoding the same frame and sending a precomputed setpoint with the same socket
call. No event-loop wake-up and no second process: this is the step's own cost (the flight's
summary, bench_offboard.py, has the latency with the wake-up and the autopilot's load).
Run: ``python bench/bench_loop.py [--n N]``.
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import math
import pstats
import socket
import statistics
import time
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavio import open_endpoint
from mavio.px4 import Px4Mode
from offboard.app import Flight, FlightConfig
from offboard.flightlog import FlightLog
from quadmodel import default_vehicle
from quadmodel.frames import quat_ned_frd_from_euler_enu_tuple
from trajectories import Helix

NAN = float("nan")


def odometry_frames(n: int, rate_hz: float) -> list[bytes]:
    """ODOMETRY frames of a vehicle on the helix (position and heading on it, small tilt)."""
    tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    helix = Helix()
    frames = []
    for k in range(n):
        t = 10.0 + k / rate_hz
        ref = helix.sample(t - 6.0)
        e, nn, u = (float(v) for v in ref.pos_enu_m)
        q = quat_ned_frd_from_euler_enu_tuple(0.02, -0.01, float(ref.yaw_rad) + 0.01)
        ve, vn, vu = (float(v) for v in ref.vel_enu_m_s)
        frames.append(bytes(mavlink2.MAVLink_odometry_message(
            int(t * 1e6), mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_LOCAL_NED,
            nn + 0.01, e - 0.02, -u, list(q), vn, ve, -vu, 0.01, 0.02, 0.3,
            [NAN] * 21, [NAN] * 21, 0, 0, 100).pack(tx)))
    return frames


def median_us(samples: list[int]) -> float:
    return statistics.median(samples) / 1e3


async def run(n: int, rate_hz: float, profile: bool = False) -> None:
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    ep = await open_endpoint("udpin:127.0.0.1:0", source_system=245, source_component=190)
    src = ("127.0.0.1", sink.getsockname()[1])
    ep.pin_peer(src)
    config = FlightConfig(trajectory=Helix(), vehicle=default_vehicle())
    flight = Flight(ep, config, FlightLog(None))
    state = flight.link.state
    state.sysid, state.compid, state.armed, state.mode = 1, 1, True, Px4Mode.OFFBOARD
    flight.phase, flight.streaming = "track", True
    plan = flight.plan(np.zeros(3), 0.0, 0.0)
    flight.reference = plan.track  # the helix as the app flies it: shifted, ramped, stopped
    # a 20 ms round trip on the autopilot's clock: the predictor runs over 4 steps (the frames
    # come faster than real time here, so the clock's measured rate is not used)
    Flight.loop_delay_s = property(lambda self: 0.02)  # type: ignore[assignment]
    ep.set_consumer(flight._on_messages)
    frames = odometry_frames(n + 200, rate_hz)

    def drain() -> None:
        while True:
            try:
                sink.recvfrom(65535)
            except BlockingIOError:
                return

    stages: dict[str, list[int]] = {"whole step (decode + handle + act + send)": []}
    timed: list[tuple[object, str, str]] = [
        (Flight, "_handle", "  handle (link state, estimate)"),
        (Flight, "_act", "  act (control, setpoint, send, log, safety)"),
        (type(flight.controller), "update", "    controller.update"),
        (Flight, "_send", "    send (pack, sendto, .tlog)"),
        (type(flight.reference), "point", "    reference point (x2 with the predictor)"),
        (type(flight.predictor), "predict_floats", "    delay predictor"),
        (FlightLog, "add", "    log row"),
        (Flight, "_check_safety", "    safety limits"),
    ]
    originals: list[tuple[object, str, Callable[..., object]]] = []
    for owner, name, label in timed:
        fn = getattr(owner, name)
        originals.append((owner, name, fn))
        samples = stages.setdefault(label, [])

        def wrapped(*a: object, _fn: Callable[..., object] = fn, _s: list[int] = samples
                    ) -> object:
            t0 = time.perf_counter_ns()
            out = _fn(*a)
            _s.append(time.perf_counter_ns() - t0)
            return out
        setattr(owner, name, wrapped)
    whole = stages["whole step (decode + handle + act + send)"]
    if profile:  # the stages' own functions, without the timing wrappers
        for owner, name, fn in originals:
            setattr(owner, name, fn)
        prof = cProfile.Profile()
        prof.enable()
        for frame in frames:
            ep._feed(frame, datagram=True, source=src)
            ep._deliver()
            drain()
        prof.disable()
        pstats.Stats(prof).sort_stats("tottime").print_stats(25)
        return
    try:
        for i, frame in enumerate(frames):
            t0 = time.perf_counter_ns()
            ep._feed(frame, datagram=True, source=src)
            ep._deliver()
            dt = time.perf_counter_ns() - t0
            if i >= 200:
                whole.append(dt)
            drain()
    finally:
        for owner, name, fn in originals:
            setattr(owner, name, fn)
    assert flight.stats.setpoints_sent >= n, "the flight did not act on every estimate"
    assert flight._abort is None, flight._abort

    # the floor: the same frames decoded, a precomputed setpoint sent with the same call
    rx = mavlink2.MAVLink(None)
    rx.robust_parsing = True
    setpoint = bytes(mavlink2.MAVLink_set_attitude_target_message(
        0, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.5).pack(rx))
    udp = ep._udp
    floor = []
    for frame in frames[200:]:
        t0 = time.perf_counter_ns()
        for msg in rx.parse_buffer(frame) or []:
            if msg.get_type() == "ODOMETRY":
                udp.sendto(setpoint, src)
        floor.append(time.perf_counter_ns() - t0)
        drain()
    ep.close()
    sink.close()
    print(f"offboard control step in-process, {n} ODOMETRY at {rate_hz:g} Hz (medians)")
    for label, samples in stages.items():
        print(f"{label:<48} {median_us(samples[-n:]):8.1f} us")
    print(f"{'floor (decode + send a precomputed setpoint)':<48} {median_us(floor):8.1f} us")
    w = median_us(whole)
    print(f"{'step / floor':<48} {w / median_us(floor):8.2f}")
    if not math.isfinite(w):
        raise SystemExit("no step measured")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=3000, help="steps measured")
    parser.add_argument("--rate", type=float, default=100.0, help="telemetry rate [Hz]")
    parser.add_argument("--profile", action="store_true",
                        help="print cProfile's table of the steps instead of the timings")
    args = parser.parse_args()
    asyncio.run(run(args.n, args.rate, args.profile))


if __name__ == "__main__":
    main()
