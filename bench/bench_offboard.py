"""Benchmark of the offboard loop: latency from a state message's arrival to the setpoint sent.

Flies the helix against the embedded mock autopilot (a separate process, real time) with
telemetry (ODOMETRY, which triggers each control step) at 100 Hz and at 250 Hz, and prints the
loop figures of each flight's summary: latency p50/p99 in microseconds and missed cycles (state
messages that did not arrive on time, counted from the autopilot's timestamps).
Run: ``python bench/bench_offboard.py [--duration S] [--speed N]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path


def fly(rate_hz: float, duration_s: float, speed: float, out: Path) -> dict:
    summary = out / f"summary_{rate_hz:g}.json"
    cmd = [sys.executable, "-m", "offboard", "--traj", "helix", "--duration", f"{duration_s:g}",
           "--speed", f"{speed:g}", "--rate", f"{rate_hz:g}", "--summary", str(summary),
           "--log", str(out / f"flight_{rate_hz:g}"), "--no-plot"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"flight at {rate_hz:g} Hz failed: {proc.stderr.strip()}")
    return json.loads(summary.read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0, help="tracking seconds")
    parser.add_argument("--speed", type=float, default=1.0, help="mock speed factor")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        print(f"helix, {args.duration:g} s tracking, mock at speed {args.speed:g}")
        print(f"{'telemetry':>10} {'steps':>7} {'p50 [us]':>9} {'p99 [us]':>9} {'missed':>7} "
              f"{'rmse [m]':>9}")
        for rate in (100.0, 250.0):
            s = fly(rate, args.duration, args.speed, Path(tmp))
            loop = s["loop"]
            print(f"{rate:>8g} Hz {s['setpoints_sent']:>7} {loop['latency_us_p50']:>9.0f} "
                  f"{loop['latency_us_p99']:>9.0f} {loop['missed']:>7} {s['rmse_m']:>9.3f}")


if __name__ == "__main__":
    main()
