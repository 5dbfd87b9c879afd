"""Benchmark of the offboard loop: latency from a state message's arrival to the setpoint sent.

For each telemetry rate (ODOMETRY, which triggers each control step, at 100 Hz and at 250 Hz):

- the app flies the helix against the embedded mock autopilot (a separate process) and its
  summary gives the loop's latency p50/p99 in microseconds, the missed cycles (state messages
  that did not arrive on time, from the autopilot's timestamps) and the tracking RMSE;
- the floor, measured in the same run against the same mock: a bare loop on the same event loop
  and socket calls that reads each datagram, decodes it with pymavlink and, for an ODOMETRY,
  sends a precomputed SET_ATTITUDE_TARGET. The latency is taken the same way (from the read to
  the send). Nothing can be faster than this floor with this decoder on this machine.

The app and the floor put the mock on cores of its own, as the app does by default
(``offboard --pin-cpus auto``: an autopilot is a board of its own); ``--pin-cpus off`` leaves
both to the scheduler, for both.

With ``--wake-profile``, the floor loop is run again at 100 Hz with each send held (busy) until
a fixed time after the read (0-500 us, the decode included), standing in for the app's step,
and the ``sendto`` is timed on its own: it costs more when it comes later after the read, so
the latency is not the floor plus the step's cost once the step is long enough.

Run: ``python bench/bench_offboard.py [--duration S] [--speed N] [--floor-s S] [--uvloop]
[--pin-cpus auto|off] [--wake-profile]``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from mavio.eventloop import split_cpus

TARGET_P50_US, TARGET_P99_US = 120.0, 500.0


def fly(rate_hz: float, duration_s: float, speed: float, out: Path, uvloop: bool,
        pin: bool) -> dict:
    summary = out / f"summary_{rate_hz:g}.json"
    cmd = [sys.executable, "-m", "offboard", "--traj", "helix", "--duration", f"{duration_s:g}",
           "--speed", f"{speed:g}", "--rate", f"{rate_hz:g}", "--summary", str(summary),
           "--log", str(out / f"flight_{rate_hz:g}"), "--no-plot"]
    if uvloop:
        cmd += ["--event-loop", "uvloop"]
    if not pin:
        cmd += ["--pin-cpus", "off"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"flight at {rate_hz:g} Hz failed: {proc.stderr.strip()}")
    return json.loads(summary.read_text())


def percentile(values: list[float], q: float) -> float:
    return statistics.quantiles(values, n=100, method="inclusive")[int(q) - 1]


async def floor_loop(rate_hz: float, seconds: float, speed: float, pin: bool,
                     send_at_us: float = 0.0, sends_us: list[float] | None = None
                     ) -> list[float]:
    """Latencies [us] of the bare loop (see the module doc) against a mock at ``speed``, on
    cores apart from the mock's if ``pin`` (as the app); with ``send_at_us``, each send held
    (busy) until that long after the read; each sendto's own duration [us] appended to
    ``sends_us``."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    port = sock.getsockname()[1]
    mock = subprocess.Popen([sys.executable, "-m", "mock_autopilot", "--udp", str(port),
                             "--speed", f"{speed:g}"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    split = split_cpus(mock.pid) if pin else None
    mav = mavlink2.MAVLink(None, srcSystem=245, srcComponent=190)
    mav.robust_parsing = True
    setpoint = bytes(mavlink2.MAVLink_set_attitude_target_message(
        0, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0).pack(mav))
    latencies: list[float] = []
    peer: list[tuple[str, int]] = []
    done = asyncio.get_running_loop().create_future()

    def readable() -> None:
        while True:
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            t0 = time.perf_counter_ns()
            if not peer:
                peer.append(addr)
            for msg in mav.parse_buffer(data) or []:
                if msg.get_type() == "ODOMETRY":
                    if send_at_us > 0.0:  # the app's step, as time spent before the send
                        end = t0 + int(send_at_us * 1e3)
                        while time.perf_counter_ns() < end:
                            pass
                    t1 = time.perf_counter_ns()
                    sock.sendto(setpoint, addr)
                    t2 = time.perf_counter_ns()
                    latencies.append((t2 - t0) / 1e3)
                    if sends_us is not None:
                        sends_us.append((t2 - t1) / 1e3)
            if len(latencies) >= seconds * rate_hz * speed and not done.done():
                done.set_result(None)

    loop = asyncio.get_running_loop()
    loop.add_reader(sock.fileno(), readable)
    try:
        deadline = time.monotonic() + 30.0
        while not peer and time.monotonic() < deadline:  # the mock's first frame
            await asyncio.sleep(0.05)
        if not peer:
            raise SystemExit("floor: the mock did not start")
        heartbeat = bytes(mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3).pack(mav))
        interval = bytes(mavlink2.MAVLink_command_long_message(
            1, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
            mavlink2.MAVLINK_MSG_ID_ODOMETRY, 1e6 / rate_hz, 0, 0, 0, 0, 0).pack(mav))
        sock.sendto(heartbeat, peer[0])
        sock.sendto(interval, peer[0])
        latencies.clear()
        if sends_us is not None:
            sends_us.clear()
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(seconds * 3 + 10):
                while not done.done():
                    sock.sendto(heartbeat, peer[0])
                    await asyncio.wait({done}, timeout=1.0)
    finally:
        loop.remove_reader(sock.fileno())
        mock.terminate()
        mock.wait(10)
        sock.close()
        if split is not None:
            split.undo()  # the app flown next makes its own split
    return latencies


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0, help="tracking seconds")
    parser.add_argument("--speed", type=float, default=1.0, help="mock speed factor")
    parser.add_argument("--floor-s", type=float, default=10.0,
                        help="autopilot seconds of the floor loop per rate")
    parser.add_argument("--uvloop", action="store_true", help="the app and the floor on uvloop")
    parser.add_argument("--pin-cpus", choices=("auto", "off"), default="auto",
                        help="the mock on cores of its own (auto, the app's default) or not")
    parser.add_argument("--wake-profile", action="store_true",
                        help="also: the floor at 100 Hz with each send held until 0-500 us "
                             "after the read")
    args = parser.parse_args()
    if args.uvloop:
        import uvloop  # an optional extra: pip install '.[fast]'
        asyncio.set_event_loop_policy(uvloop.EventLoopPolicy())
    loop_name = "uvloop" if args.uvloop else "asyncio"
    pin = args.pin_cpus == "auto"
    with tempfile.TemporaryDirectory() as tmp:
        print(f"helix, {args.duration:g} s tracking, mock at speed {args.speed:g}, {loop_name}; "
              f"cores {'apart' if pin else 'shared'} (--pin-cpus {args.pin_cpus}); "
              f"latency targets p50 <= {TARGET_P50_US:g} us, p99 <= {TARGET_P99_US:g} us")
        print(f"{'telemetry':>10} {'steps':>7} {'p50 [us]':>9} {'p99 [us]':>9} "
              f"{'floor p50':>10} {'floor p99':>10} {'missed':>7} {'rmse [m]':>9}")
        for rate in (100.0, 250.0):
            floor = asyncio.run(floor_loop(rate, args.floor_s, args.speed, pin))
            s = fly(rate, args.duration, args.speed, Path(tmp), args.uvloop, pin)
            loop = s["loop"]
            print(f"{rate:>8g} Hz {s['setpoints_sent']:>7} {loop['latency_us_p50']:>9.0f} "
                  f"{loop['latency_us_p99']:>9.0f} {percentile(floor, 50):>10.0f} "
                  f"{percentile(floor, 99):>10.0f} {loop['missed']:>7} {s['rmse_m']:>9.3f}")
        if args.wake_profile:
            wake_profile(args.floor_s, args.speed, pin)


def wake_profile(seconds: float, speed: float, pin: bool) -> None:
    """The floor at 100 Hz with each send held until a time after the read: the latency and
    the sendto's own cost, by that time."""
    print("\nthe floor at 100 Hz, each send held until a time after the read (the decode "
          "included; the sendto timed on its own)")
    print(f"{'send at [us]':>12} {'p50 [us]':>9} {'p99 [us]':>9} {'sendto p50':>11} "
          f"{'sendto p90':>11} {'sendto p99':>11}")
    for send_at_us in (0.0, 100.0, 200.0, 300.0, 500.0):
        sends: list[float] = []
        lat = asyncio.run(floor_loop(100.0, seconds, speed, pin, send_at_us, sends))
        print(f"{send_at_us:>12g} {percentile(lat, 50):>9.0f} {percentile(lat, 99):>9.0f} "
              f"{percentile(sends, 50):>11.0f} {percentile(sends, 90):>11.0f} "
              f"{percentile(sends, 99):>11.0f}")


if __name__ == "__main__":
    main()
