"""Benchmark of start-up: each command's wall time beside its floor, measured in the same run.

* ``offboard --help`` beside ``python -c "import numpy, pymavlink.dialects.v20.common"`` (the
  floor: the interpreter, numpy and the MAVLink dialect), and ``mock-autopilot --help``.
* The embedded flight ``offboard --traj helix --duration 30 --speed 20`` (with ``--no-plot``
  and with the default plots) beside its floor: the flight's own simulated duration (the
  autopilot's clock from arming to disarming, read from the flight's tlog) / speed, plus the
  python start-up floor.
* ``python -c "import control"``: what the LQR design's python-control costs on its own.

Medians of --runs runs of each (fresh processes). Run: ``python bench/bench_startup.py
[--runs N] [--speed S] [--duration S] [--no-plot-only]``.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PY = sys.executable
FLOOR_CMD = [PY, "-c", "import numpy, pymavlink.dialects.v20.common"]
TARGET_HELP_S = 0.3
TARGET_FLIGHT_S = 2.5


def _wall(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def _median(cmd: list[str], runs: int) -> float:
    return statistics.median(_wall(cmd) for _ in range(runs))


def armed_duration_s(tlog: Path) -> float:
    """Autopilot seconds from the first armed to the first disarmed heartbeat after it."""
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import common as mav

    log = mavutil.mavlink_connection(str(tlog), dialect="common", robust_parsing=True)
    t_s = None
    armed_at = None
    while (msg := log.recv_msg()) is not None:
        if msg.get_srcSystem() != 1:  # the autopilot's, not our own
            continue
        if hasattr(msg, "time_usec"):
            t_s = msg.time_usec * 1e-6
        elif hasattr(msg, "time_boot_ms"):
            t_s = msg.time_boot_ms * 1e-3
        if msg.get_type() != "HEARTBEAT" or msg.autopilot != mav.MAV_AUTOPILOT_PX4 or t_s is None:
            continue
        armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        if armed and armed_at is None:
            armed_at = t_s
        elif not armed and armed_at is not None:
            return t_s - armed_at
    raise RuntimeError(f"{tlog}: no arming and disarming in the log")


def _flight(runs: int, speed: float, duration: float, plot: bool, out: Path
            ) -> tuple[float, float, int]:
    """Median wall time of the embedded flight over successful flights, the median simulated
    armed duration and the number of failed flights (each retried, up to ``runs`` times)."""
    walls, sims, failed = [], [], 0
    k = 0
    while len(walls) < runs and failed < runs:
        log_dir = out / f"{'plot' if plot else 'noplot'}-{k}"
        k += 1
        cmd = [PY, "-m", "offboard", "--traj", "helix", "--duration", f"{duration:g}",
               "--speed", f"{speed:g}", "--log", str(log_dir)] + ([] if plot else ["--no-plot"])
        t0 = time.perf_counter()
        done = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        wall = time.perf_counter() - t0
        if done.returncode != 0:
            failed += 1
            reason = (done.stderr.strip().splitlines() or ["no output"])[-1]
            print(f"bench: a flight failed (exit {done.returncode}, {wall:.1f} s): {reason}",
                  file=sys.stderr)
            continue
        walls.append(wall)
        sims.append(armed_duration_s(log_dir / "flight.tlog"))
    if not walls:
        raise SystemExit("bench: every flight failed")
    return statistics.median(walls), statistics.median(sims), failed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--speed", type=float, default=20.0)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--no-plot-only", action="store_true", help="skip the flight with plots")
    args = ap.parse_args()
    runs = max(1, args.runs)
    floor = _median(FLOOR_CMD, runs + 2)
    rows = [("python + numpy + pymavlink dialect (floor)", floor, None, None),
            ("offboard --help", _median([PY, "-m", "offboard", "--help"], runs + 2), floor,
             TARGET_HELP_S),
            ("mock-autopilot --help", _median([PY, "-m", "mock_autopilot", "--help"], runs + 2),
             floor, TARGET_HELP_S),
            ('python -c "import control"', _median([PY, "-c", "import control"], runs), None,
             None)]
    with tempfile.TemporaryDirectory(prefix="bench-startup-") as tmp:
        for plot in (False,) if args.no_plot_only else (False, True):
            wall, sim, failed = _flight(runs, args.speed, args.duration, plot, Path(tmp))
            name = (f"helix {args.duration:g} s at speed {args.speed:g}"
                    f"{'' if plot else ' --no-plot'} (armed {sim:.1f} s sim)"
                    + (f" ({failed} failed)" if failed else ""))
            rows.append((name, wall, sim / args.speed + floor, TARGET_FLIGHT_S if not plot
                         else None))
    print(f"medians of {runs} run(s) (help rows: {runs + 2}); python {sys.version.split()[0]}")
    print()
    print(f"| {'command':<62} | {'wall s':>7} | {'floor s':>7} | {'target s':>8} |")
    print(f"|{'-' * 64}|{'-' * 9}|{'-' * 9}|{'-' * 10}|")
    for name, wall, fl, target in rows:
        fls = f"{fl:7.3f}" if fl is not None else f"{'':>7}"
        ts = f"{target:8.2f}" if target is not None else f"{'':>8}"
        print(f"| {name:<62} | {wall:7.3f} | {fls} | {ts} |")


if __name__ == "__main__":
    main()
