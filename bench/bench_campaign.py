"""Throughput of a campaign's flights on one core: vehicle-steps per second.

A vehicle-step is one 1 kHz plant step of one vehicle with everything around it: the world
(mean wind, Dryden turbulence), the estimator (gps, scaled), PX4's attitude and rate loops and
mixer at 250 Hz, the position controller at 50 Hz (baseline) and, at 100 Hz, the app's LQI with
its delay predictor (or the position setpoint). The cases are the first N of
campaigns/robustness.toml, flown together by the batch simulator (campaign.batch) as a chunk
of N; the single-vehicle path (campaign.inprocess.fly_case) is the reference row. Setup (the
mock's cores, built and placed per case) is timed apart.

    python bench/bench_campaign.py [--duration 10] [--n 1,250,1000]
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from campaign.batch import _fly
from campaign.cases import case_config
from campaign.config import load_campaign
from campaign.engine import case_seed
from campaign.inprocess import fly_case, prepare

GOAL = 5e5  #: vehicle-steps/s/core
CONFIG = Path(__file__).resolve().parents[1] / "campaigns" / "robustness.toml"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=10.0, help="track seconds per flight")
    p.add_argument("--n", default="1,250,1000", help="chunk sizes (vehicles flown together)")
    args = p.parse_args()
    cfg = load_campaign(CONFIG)
    sizes = [int(v) for v in args.n.split(",")]
    print(f"{CONFIG.name}: helix, {args.duration:g} s track + stop and hold, one core")
    print("| controller | path | vehicles | setup s | flight s | vehicle-steps/s/core "
          "| of the 5e5 goal |")
    print("|---|---|---|---|---|---|---|")
    for controller in ("lqi", "position"):
        cases = [case_config(cfg.case_params(i), controller, cfg.trajectory, args.duration,
                             case_seed(cfg, i)) for i in range(max(sizes))]
        plan = prepare(cases[0]).plan
        steps = math.ceil((plan.end_s - plan.track_start_s) * cases[0].control_rate_hz) * 10
        t0 = time.perf_counter()
        fly_case(cases[0])
        rate = steps / (time.perf_counter() - t0)
        print(f"| {controller} | single | 1 | - | {steps / rate:.2f} | {rate:.3g} "
              f"| {rate / GOAL:.0%} |")
        for n in sizes:
            t0 = time.perf_counter()
            ready = [prepare(c) for c in cases[:n]]
            t1 = time.perf_counter()
            rows = _fly(ready, cases[0], np.full(n, cases[0].max_error_m))
            t2 = time.perf_counter()
            rate = n * steps / (t2 - t1)
            ok = sum(r["ok"] for r in rows)
            print(f"| {controller} | batch | {n} | {t1 - t0:.1f} | {t2 - t1:.1f} | {rate:.3g} "
                  f"| {rate / GOAL:.0%} |  ({ok}/{n} ok)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
