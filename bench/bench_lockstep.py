"""Benchmark of the lockstep: what it costs, and that it makes a flight the machine's load cannot
change.

Flies ``offboard --traj helix`` against the embedded mock (its default lockstep) three times at
each of ``--speed 5``, ``20`` and ``max``, on a quiet machine and then with two CPU-burning
processes beside it, and prints for each the achieved speed, the wall time and the summary's
rmse, max error and setpoint count, beside the same flight free-running (``--no-lockstep``)
measured in the same run. The agreement line is the largest relative spread of rmse, max error
and setpoints over all lockstepped flights of the table (the contract: below 1e-9).

``--goal`` flies the 30 s helix at ``--speed max`` in lockstep beside the free-running figure at
``--speed 40`` (issue's goal: at least 1.5x the free-running achieved speed, with the rmse of a
``--speed 1`` flight, which it also flies).

Run: ``python bench/bench_lockstep.py [--duration 10] [--scenario gusty] [--seed 3] [--goal]``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

SPEEDS = ("5", "20", "max")
RUNS = 3


def _burn() -> None:
    while True:
        pass


@contextlib.contextmanager
def burners(n: int) -> Iterator[None]:
    """n processes spinning on the CPU for the block's duration (a loaded machine)."""
    procs = [multiprocessing.Process(target=_burn, daemon=True) for _ in range(n)]
    for p in procs:
        p.start()
    try:
        yield
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.join()


def fly(speed: str, args: argparse.Namespace, *, lockstep: bool = True,
        duration_s: float | None = None) -> dict[str, Any]:
    """One embedded flight; its summary's figures and the wall time."""
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "log"
        cmd = [sys.executable, "-m", "offboard", "--traj", "helix", "--duration",
               f"{duration_s or args.duration:g}", "--speed", speed, "--scenario", args.scenario,
               "--seed", str(args.seed), "--no-plot", "--log", str(log)]
        if not lockstep:
            cmd.append("--no-lockstep")
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, check=False)
        wall_s = time.perf_counter() - t0
        path = log / "summary.json"
        if not path.exists():
            return {"ok": False, "wall_s": wall_s, "reason": proc.stderr.strip()[-200:]}
        s = json.loads(path.read_text("utf-8"))
    loop = s.get("loop", {})
    return {"ok": s["ok"], "rmse_m": s["rmse_m"], "max_error_m": s["max_error_m"],
            "setpoints": s["setpoints_sent"], "speed": loop.get("speed_achieved"),
            "wall_s": wall_s, "degraded": loop.get("degraded"), "reason": s.get("reason")}


def spread(values: list[float]) -> float:
    """Largest relative difference from the first value."""
    ref = values[0]
    return max(abs(v - ref) / max(abs(ref), 1e-300) for v in values)


def row(load: str, speed: str, mode: str, r: dict[str, Any]) -> str:
    def f(v: Any, fmt: str) -> str:
        return "n/a" if v is None else format(v, fmt)
    return (f"| {load} | {speed} | {mode} | {r['ok']} | {f(r.get('speed'), '.1f')}x | "
            f"{r['wall_s']:.1f} s | {f(r.get('rmse_m'), '.12f')} | "
            f"{f(r.get('max_error_m'), '.12f')} | {r.get('setpoints', 'n/a')} | "
            f"{'yes' if r.get('degraded') else 'no'} |")


def table(args: argparse.Namespace) -> int:
    print(f"helix {args.duration:g} s, scenario {args.scenario}, seed {args.seed}; "
          f"{RUNS} lockstepped flights and one free-running at each speed\n")
    print("| load | speed | clock | ok | achieved | wall | rmse m | max error m | setpoints "
          "| degraded |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    locked: list[dict[str, Any]] = []
    for load, n in (("quiet", 0), ("loaded", 2)):
        with burners(n):
            for speed in SPEEDS:
                for _ in range(RUNS):
                    r = fly(speed, args)
                    locked.append(r)
                    print(row(load, speed, "lockstep", r), flush=True)
                print(row(load, speed, "free", fly(speed, args, lockstep=False)), flush=True)
    good = [r for r in locked if r.get("rmse_m") is not None]
    if len(good) < len(locked):
        print(f"\n{len(locked) - len(good)} lockstepped flights gave no summary")
        return 1
    worst = max(spread([r[k] for r in good]) for k in ("rmse_m", "max_error_m", "setpoints"))
    print(f"\nagreement over all {len(good)} lockstepped flights (quiet and loaded, every "
          f"speed): largest relative spread {worst:.3g} (contract < 1e-9)")
    return 0 if worst < 1e-9 and all(r["ok"] for r in good) else 1


def goal(args: argparse.Namespace) -> int:
    free = fly("40", args, lockstep=False, duration_s=30.0)
    locked = fly("max", args, duration_s=30.0)
    slow = fly("1", args, duration_s=30.0)
    print("| flight | achieved | wall | rmse m | degraded |")
    print("|---|---|---|---|---|")
    for name, r in (("free-running --speed 40", free), ("lockstep --speed max", locked),
                    ("lockstep --speed 1", slow)):
        print(f"| {name} | {r.get('speed')}x | {r['wall_s']:.1f} s | {r.get('rmse_m')} | "
              f"{'yes' if r.get('degraded') else 'no'} |")
    if free.get("speed") and locked.get("speed"):
        print(f"\nlockstep at max / free-running at 40: {locked['speed'] / free['speed']:.2f}x "
              "(goal >= 1.5)")
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--scenario", default="gusty")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--goal", action="store_true", help="the 30 s helix's speed goal instead")
    args = p.parse_args()
    return goal(args) if args.goal else table(args)


if __name__ == "__main__":
    sys.exit(main())
