"""Fly the LQI app through every shipped scenario of the mock and print the table.

Each row is one command, run as a user would (the app with its embedded mock, two processes,
MAVLink only):

    offboard --scenario S --traj helix --duration 40 --speed max --seed 0 --no-plot --summary F

    python bench/bench_scenarios.py [--traj helix] [--duration 40] [--speed max] [--seeds 0]

(lockstepped, the embedded mock's default: the same table on any machine at any load)
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mavio.cliargs import speed
from mock_autopilot.scenario import shipped_scenarios


def fly(scenario: str, traj: str, duration: float, speed: float, seed: int,
        out: Path) -> tuple[dict, list[str], float]:
    summary = out / f"{scenario}-{seed}.json"
    cmd = ["offboard", "--scenario", scenario, "--traj", traj, "--duration", f"{duration:g}",
           "--speed", "max" if math.isinf(speed) else f"{speed:g}", "--seed", str(seed),
           "--no-plot", "--summary", str(summary),
           "--log", str(out / f"{scenario}-{seed}")]
    t0 = time.perf_counter()
    subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False)
    wall = time.perf_counter() - t0
    data = json.loads(summary.read_text()) if summary.exists() else {"ok": False,
                                                                     "reason": "no summary"}
    return data, cmd, wall


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--traj", default="helix")
    p.add_argument("--duration", type=float, default=40.0)
    p.add_argument("--speed", type=speed(1000.0), default=math.inf)
    p.add_argument("--seeds", default="0", help="comma-separated seeds")
    p.add_argument("--scenarios", default=",".join(shipped_scenarios()))
    args = p.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        print("| scenario | seed | ok | rmse_m | max_error_m | z ss error m | wall s | reason |")
        print("|---|---|---|---|---|---|---|---|")
        for scenario in args.scenarios.split(","):
            for seed in seeds:
                d, _, wall = fly(scenario, args.traj, args.duration, args.speed, seed, out)

                def f(v: object) -> str:
                    return "n/a" if v is None else f"{v:.4f}"
                z = (d.get("ss_error") or {}).get("z")
                print(f"| {scenario} | {seed} | {d.get('ok')} | {f(d.get('rmse_m'))} | "
                      f"{f(d.get('max_error_m'))} | {f(z)} | {wall:.1f} | {d.get('reason')} |",
                      flush=True)
    print(f"\ncommand per row: offboard --scenario S --traj {args.traj} --duration "
          f"{args.duration:g} --speed {'max' if math.isinf(args.speed) else f'{args.speed:g}'} --seed N --no-plot --summary FILE.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
