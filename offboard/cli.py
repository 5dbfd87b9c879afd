"""Command line: ``offboard study`` (the paper reproduced in-process).

Exit codes: 0 success, 1 run failure (reason on stderr), 2 bad usage or bad input.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path

from offboard.simulate import SimConfig
from offboard.study import StudyConfig, run_study
from quadmodel.params import ParamsError, load_vehicle


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="offboard",
        description="Gain-scheduled integral LQR (LQI) control for quadcopters.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    study = sub.add_parser(
        "study", help="reproduce the paper's simulation cases and write results and figures",
        description="Run the paper's cases in-process (helix and Lissajous; LQR and LQI; "
                    "discrete and continuous gain; plus feedforward) and write results.json, "
                    "results.md and PNG figures.")
    study.add_argument("--out", type=Path, default=Path("study-out"),
                       help="output directory (default: %(default)s)")
    study.add_argument("--duration", type=_positive, default=60.0, metavar="S",
                       help="simulated seconds per case (default: %(default)s)")
    study.add_argument("--control-rate", type=_positive, default=200.0, metavar="HZ",
                       help="controller rate; the plant runs at 1 kHz (default: %(default)s)")
    study.add_argument("--vehicle", type=Path, default=None, metavar="FILE.toml",
                       help="vehicle parameter file (default: the shipped default set)")
    study.add_argument("--no-plot", dest="plot", action="store_false",
                       help="skip the PNG figures")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``offboard`` console script."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command != "study":
        parser.print_help(sys.stderr)
        return 2
    try:
        vehicle_file = load_vehicle(args.vehicle) if args.vehicle else None
        sim = SimConfig(duration_s=args.duration, control_rate_hz=args.control_rate)
    except (ParamsError, ValueError) as exc:
        print(f"offboard study: {exc}", file=sys.stderr)
        return 2
    config = replace(StudyConfig(), sim=sim)
    results = run_study(args.out, config, vehicle_file, plots=args.plot,
                        progress=lambda name: print(f"  ran {name}", file=sys.stderr))
    print((args.out / "results.md").read_text("utf-8"))
    print(f"wrote {args.out / 'results.json'}, results.md and figures "
          f"in {results['wall_time_s']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
