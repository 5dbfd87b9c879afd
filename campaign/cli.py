"""``offboard campaign CONFIG.toml --out DIR [--n N] [--dask ADDRESS|local] [--workers W]
[--chunk C] [--validate K] [--force]``: a seeded Monte Carlo robustness campaign
(docs/campaign.md). Exits 0, 1 when a flight raised an error in the engine (its results are
written), 2 on a bad config or a DIR that holds another campaign (or other code's, without
--force)."""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

from campaign.config import CampaignError, load_campaign
from campaign.engine import ResumeError, read_stamp, run_cases
from campaign.report import write_results


def run(args: argparse.Namespace) -> int:
    try:
        cfg = load_campaign(args.config)
    except CampaignError as exc:
        print(f"offboard campaign: {exc}", file=sys.stderr)
        return 2
    if args.chunk is not None:  # both are part of the campaign's identity (its blocks)
        cfg = replace(cfg, chunk=args.chunk)
    if args.n is not None:
        cfg = replace(cfg, n=args.n)
    n = cfg.n
    engine = (f"dask {args.dask}" if args.dask else
              f"a process pool of {args.workers or os.cpu_count()}")
    t0 = time.perf_counter()
    last = [0.0]

    def progress(done: int, total: int) -> None:
        now = time.perf_counter()
        if now - last[0] > 2.0 or done == total:
            last[0] = now
            print(f"  {done}/{total} flights, {now - t0:.0f} s", file=sys.stderr, flush=True)

    try:
        cases = run_cases(cfg, args.out, n=n, dask=args.dask, workers=args.workers,
                          progress=progress, force=args.force)
    except (RuntimeError, ResumeError) as exc:
        print(f"offboard campaign: {exc}", file=sys.stderr)
        return 2
    stamp = read_stamp(args.out)
    assert stamp is not None
    runs = stamp["runs"]  # every run into DIR, this one last: a resumed campaign's whole time
    extra = {"wall_time_s": runs[-1]["wall_time_s"],
             "total_wall_time_s": sum(r["wall_time_s"] for r in runs), "engine": engine,
             "n": n, "forced": any(r["forced"] for r in runs), "runs": runs}
    flown = [r for r in cases if "error" not in r]
    if args.validate:
        from campaign.validate import validate
        extra["validation"] = validate(cfg, flown, args.validate)
    write_results(cfg, cases, args.out, extra, plots=args.plot)
    print((args.out / "report.md").read_text("utf-8"))
    print(f"wrote {args.out / 'results.json'}, report.md and plots", file=sys.stderr)
    if errors := [r for r in cases if "error" in r]:
        print(f"offboard campaign: {len(errors)} flight(s) raised an error in the engine (a "
              "bug, not a failure: in no rate or percentile; results.json errors):",
              file=sys.stderr)
        for r in errors[:10]:
            print(f"  case {r['case']} ({r['controller']}): {r['error']}", file=sys.stderr)
        return 1
    return 0
