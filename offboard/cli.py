"""Command line: ``offboard [flight options]`` flies; ``offboard study`` reproduces the paper.

A flight connects with ``--udp PORT`` (listen, as a GCS or companion does), ``--connect URL``
(udpin/udpout/tcp/tcpin/serial), or, with neither, starts the embedded mock autopilot and flies
against it. Exit codes: 0 success, 1 flight or run failure (reason on stderr), 2 bad usage or
bad input (the message names the input). See docs/cli.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mavio.cliargs import floats, link_url, number, speed
from offboard.link import OUR_COMPID, OUR_SYSID

if TYPE_CHECKING:
    from offboard.app import Flight, FlightConfig, FlightResult
    from offboard.flightlog import FlightLog
    from quadmodel.tomlcheck import Kind

# The parser needs none of numpy's science stack: what a command needs (python-control, scipy,
# matplotlib through the app, the study, identification or the plots) is imported when it runs,
# so that --help and a bad argument answer at once.

TRAJECTORIES = ("helix", "lissajous", "hover", "line", "sysid")
#: Named trajectory options -> (trajectory field, applies to).
TRAJ_OPTIONS = {
    "radius": ("radius_m", ("helix",)),
    "omega": ("omega_rad_s", ("helix",)),
    "climb_rate": ("climb_rate_m_s", ("helix",)),
    "yaw_rate": ("yaw_rate_rad_s", ("helix", "lissajous")),
    "time_scale": ("time_scale", ("lissajous",)),
    "amplitude_x": ("amplitude_x_m", ("lissajous",)),
    "amplitude_y": ("amplitude_y_m", ("lissajous",)),
    "line_speed": ("speed_m_s", ("line",)),
}
FLIGHT_FILE_TABLES = ("trajectory", "flight", "safety")


class UsageError(ValueError):
    """Bad input: exit 2 with the message."""




def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="offboard", allow_abbrev=False,
        description="Fly a trajectory with the gain-scheduled LQI over MAVLink (PX4 offboard), "
                    "or run the paper's study. With no --udp/--connect, flies against the "
                    "embedded mock autopilot.")
    link = parser.add_mutually_exclusive_group()
    link.add_argument("--udp", metavar="PORT", type=number(1, 65535, integer=True),
                      help="listen on UDP PORT, as a GCS does (PX4 SITL sends to 14540/14550)")
    link.add_argument("--connect", metavar="URL", type=link_url,
                      help="udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, "
                           "or a serial device /dev/ttyXXX[:BAUD]")
    parser.add_argument("--baud", metavar="N", type=number(50, 4_000_000, integer=True),
                        help="serial baud rate (default 57600)")
    parser.add_argument("--traj", default="helix", metavar="NAME|FILE",
                        help="helix, lissajous, hover, line, sysid (the identification flight, "
                             "docs/identify.md), a FILE.csv (t,x,y,z,yaw) or a flight FILE.toml "
                             "(default: %(default)s)")
    for opt, (fld, kinds) in TRAJ_OPTIONS.items():
        parser.add_argument(f"--{opt.replace('_', '-')}", type=number(-1e4, 1e4),
                            metavar="X", help=f"{'/'.join(kinds)}: {fld}")
    parser.add_argument("--duration", type=number(0.0, 3600.0, open_lo=True), metavar="S",
                        help="seconds of trajectory tracking (default 60)")
    parser.add_argument("--setpoint", choices=("attitude", "rates", "position"),
                        help="the LQI through SET_ATTITUDE_TARGET with attitude (default) or "
                        "body rates; or position: the reference as SET_POSITION_TARGET_LOCAL_NED "
                        "(position, velocity, acceleration, yaw, yaw rate) flown by the "
                        "autopilot's own position controller (the baseline)")
    parser.add_argument("--schedule", choices=("continuous", "discrete"),
                        help="gain schedule on psi (default continuous)")
    parser.add_argument("--no-integral", action="store_true", help="plain LQR (no sigma)")
    parser.add_argument("--no-delay-compensation", action="store_true",
                        help="act on the estimate as it arrives, not predicted over the link's "
                        "round trip (TIMESYNC)")
    parser.add_argument("--no-feedforward", action="store_true",
                        help="the paper's mode: reference on x, y, z, psi only")
    parser.add_argument("--takeoff-alt", type=number(0.3, 100.0), metavar="M",
                        help="height of the trajectory's start above the take-off point (2)")
    parser.add_argument("--hover-thrust", type=number(0.05, 0.95), metavar="T",
                        help="normalized hover thrust (else MPC_THR_HOVER from the autopilot)")
    parser.add_argument("--rate", type=number(1.0, 1000.0), metavar="HZ",
                        help="telemetry (and control) rate requested (default 100)")
    parser.add_argument("--max-error", type=number(0.1, 1000.0), metavar="M",
                        help="position error that ends the flight as 'tracking lost' (5)")
    parser.add_argument("--vehicle", type=Path, metavar="FILE.toml",
                        help="the controller's vehicle file (default: the shipped set)")
    parser.add_argument("--summary", type=Path, metavar="FILE.json",
                        help="also write the summary JSON here")
    parser.add_argument("--log", type=Path, metavar="DIR",
                        help="output folder (default flights/<time>-<traj>)")
    parser.add_argument("--plot", action=argparse.BooleanOptionalAction, default=True,
                        help="write PNG plots (default on)")
    parser.add_argument("-v", "--verbose", action="store_true", help="print the phases")
    parser.add_argument("--event-loop", choices=("asyncio", "uvloop"), default="asyncio",
                        help="the app's (and the embedded mock's) event loop: asyncio's own "
                        "(default) or uvloop, the optional extra pip install '.[fast]' "
                        "(docs/performance.md)")
    parser.add_argument("--check", action="store_true",
                        help="connect, run the pre-flight check of the whole reference against "
                        "the vehicle and the autopilot's limits, print the table, and exit 0 "
                        "(flyable) or 2 without arming")
    field = parser.add_argument_group("field link (docs/field.md)")
    field.add_argument("--dedicated-link", action="store_true",
                       help="the link is the app's alone: set the stream rates it needs (and "
                       "restore them at exit); default: a shared link, no stream is changed "
                       "(on by itself against the embedded mock)")
    field.add_argument("--sysid", type=number(1, 255, integer=True), metavar="N",
                       help=f"our MAVLink system id (default {OUR_SYSID})")
    field.add_argument("--compid", type=number(1, 255, integer=True), metavar="N",
                       help=f"our MAVLink component id (default {OUR_COMPID}, "
                       "MAV_COMP_ID_ONBOARD_COMPUTER)")
    field.add_argument("--signing-key", type=Path, metavar="FILE",
                       help="sign with MAVLink 2 and accept only signed messages: 32 raw bytes, "
                       "64 hex digits or a passphrase (SHA-256, as MAVProxy); the last timestamp "
                       "is kept in FILE.timestamp")
    field.add_argument("--signing-link-id", type=number(0, 255, integer=True), default=0,
                       metavar="N", help="the signing link id (default 0)")
    mock = parser.add_argument_group("embedded mock (no --udp/--connect)")
    mock.add_argument("--speed", type=speed(1000.0), default=1.0, metavar="N|max",
                      help="simulated time up to N times faster (default 1); max: as fast as "
                      "the app and the mock go")
    mock.add_argument("--no-lockstep", dest="lockstep", action="store_false",
                      help="let the embedded mock's clock run free at --speed instead of "
                      "waiting for each setpoint (its default lockstep makes the flight the "
                      "same whatever the machine's load; docs/field.md)")
    mock.add_argument("--wind", type=floats(3, "E,N,U in m/s"), metavar="E,N,U")
    mock.add_argument("--mass-scale", type=number(0.2, 5.0), default=1.0, metavar="K",
                      help="the mock's mass / the vehicle file's (default 1)")
    mock.add_argument("--mock-params", type=Path, metavar="FILE.toml",
                      help="the mock's params file (its own [vehicle] and PX4 [autopilot] "
                           "parameters, docs/mock_autopilot.md) instead of --vehicle: a plant "
                           "that differs from the controller's design file")
    mock.add_argument("--scenario", metavar="NAME|FILE",
                      help="the mock's world: calm (default), gusty, storm, field-gps, "
                      "motor-degraded, ekf-reset, battery-sag or a scenario TOML file "
                      "(docs/mock_autopilot.md)")
    mock.add_argument("--seed", type=number(0, 2 ** 32 - 1, integer=True), default=0,
                      metavar="N", help="seed of the mock's world, estimate and radio (default 0)")
    mock.add_argument("--pin-cpus", choices=("auto", "off"), default="auto",
                      help="auto (default): with two CPUs or more, the app on the one it runs "
                      "on and the mock on the others, as an autopilot on a board of its own "
                      "(docs/performance.md); off: leave both to the scheduler")
    sub = parser.add_subparsers(dest="command", metavar="study|compare|campaign|identify")
    study = sub.add_parser(
        "study", help="reproduce the paper's simulation cases and write results and figures",
        description="Run the paper's cases in-process (helix and Lissajous; LQR and LQI; "
                    "discrete and continuous gain; plus feedforward) and write results.json, "
                    "results.md and PNG figures.")
    study.add_argument("--out", type=Path, default=Path("study-out"),
                       help="output directory (default: %(default)s)")
    study.add_argument("--duration", type=number(0.0, 3600.0, open_lo=True), default=60.0,
                       metavar="S", help="simulated seconds per case (default: %(default)s)")
    study.add_argument("--control-rate", type=number(1.0, 1000.0), default=200.0,
                       metavar="HZ", help="controller rate; the plant runs at 1 kHz "
                                          "(default: %(default)s)")
    study.add_argument("--vehicle", type=Path, default=None, metavar="FILE.toml",
                       help="vehicle parameter file (default: the shipped default set)")
    study.add_argument("--no-plot", dest="plot", action="store_false",
                       help="skip the PNG figures")
    cmp_ = sub.add_parser(
        "compare", help="fly several controllers over MAVLink against identical, seeded mock "
        "worlds and compare them",
        description="Fly each controller (lqi, lqr, position: PX4's own position controller "
                    "fed the reference with full feed-forward) against the embedded mock with "
                    "the same trajectory, scenario and seed; write compare.json, compare.md and "
                    "overlay plots (docs/cli.md).")
    cmp_.add_argument("--traj", default="helix", metavar="NAME|FILE",
                      help="as for a flight (default: %(default)s)")
    cmp_.add_argument("--scenario", default="calm", metavar="NAME|FILE",
                      help="the mock's world (default: %(default)s)")
    cmp_.add_argument("--controllers", default="lqi,lqr,position", type=_controllers,
                      metavar="A,B,...", help="from lqi, lqr, position (default: %(default)s)")
    cmp_.add_argument("--out", type=Path, default=Path("compare-out"),
                      help="output directory (default: %(default)s)")
    cmp_.add_argument("--duration", type=number(0.0, 3600.0, open_lo=True), default=30.0,
                      metavar="S", help="seconds of tracking (default: %(default)s)")
    cmp_.add_argument("--speed", type=speed(1000.0), default=10.0,
                      metavar="N", help="the mock's speed (default: %(default)s)")
    cmp_.add_argument("--seed", type=number(0, 2 ** 32 - 1, integer=True), default=0,
                      metavar="N", help="the world's seed, the same for every controller")
    cmp_.add_argument("--no-plot", dest="plot", action="store_false",
                      help="skip the PNG figures")
    camp = sub.add_parser(
        "campaign", help="a seeded Monte Carlo robustness campaign, in-process, on the local "
        "cores or on Dask (docs/campaign.md)",
        description="Fly every case of CONFIG (dispersed plants, autopilots, weather, estimates "
                    "and links) with every controller; write results.json, report.md and plots. "
                    "Results are written as cases finish: a rerun continues where one stopped.")
    camp.add_argument("config", type=Path, metavar="CONFIG.toml")
    camp.add_argument("--out", type=Path, default=Path("campaign-out"),
                      help="output directory (default: %(default)s)")
    camp.add_argument("--n", type=number(1, 10_000_000, integer=True), metavar="N",
                      help="cases (default: the config's n)")
    camp.add_argument("--dask", metavar="ADDRESS|local",
                      help="run on a Dask scheduler at ADDRESS, or on a LocalCluster (local); "
                      "needs pip install '.[campaign]'")
    camp.add_argument("--workers", type=number(1, 1024, integer=True), metavar="W",
                      help="worker processes (default: the cores)")
    camp.add_argument("--chunk", type=number(1, 100_000, integer=True), metavar="C",
                      help="cases flown together per task (default: the config's chunk, 1000 "
                      "unless it says); larger chunks run faster, smaller ones lose less to a "
                      "kill; part of the campaign's identity")
    camp.add_argument("--validate", type=number(1, 1000, integer=True), metavar="K",
                      help="also fly K random cases over MAVLink and report the agreement")
    camp.add_argument("--force", action="store_true",
                      help="add to DIR's results even if other code flew them (another package "
                      "version or source; recorded in results.json); another config is still "
                      "refused")
    camp.add_argument("--no-plot", dest="plot", action="store_false",
                      help="skip the PNG figures")
    ident = sub.add_parser(
        "identify", help="identify the vehicle's design-model constants from flight logs and "
        "write a vehicle file (docs/identify.md)",
        description="Fit the autopilot's attitude loops (ka, kr and a delay per axis), the hover "
                    "thrust and the drag to one or more .tlog files (best: from offboard --traj "
                    "sysid), report the fit quality and write a vehicle file for --vehicle.")
    ident.add_argument("logs", type=Path, nargs="+", metavar="LOG.tlog")
    ident.add_argument("--out", type=Path, required=True, metavar="VEHICLE.toml",
                       help="the identified vehicle file to write")
    ident.add_argument("--vehicle", type=Path, default=None, metavar="BASE.toml",
                       help="the file whose [vehicle] (mass, rotors) is kept (default: the "
                            "shipped default set)")
    ident.add_argument("--report", type=Path, default=None, metavar="DIR",
                       help="report folder: identify.json, identify.md, identify.png (default: "
                            "beside --out, named after it)")
    ident.add_argument("--no-plot", dest="plot", action="store_false",
                       help="skip the PNG figure")
    return parser


def _controllers(text: str) -> list[str]:
    from offboard.compare import CONTROLLERS
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in CONTROLLERS]
    if bad or not names or len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(
            f"{text!r}: a comma-separated list of distinct names from {', '.join(CONTROLLERS)}")
    return names


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``offboard`` console script."""
    args = _parser().parse_args(argv)
    if args.command == "study":
        return _study(args)
    if args.command == "compare":
        return _compare(args)
    if args.command == "identify":
        return _identify(args)
    if args.command == "campaign":  # the one command that flies the mock's core in-process
        from campaign.cli import run as run_campaign
        return run_campaign(args)
    from mavio.endpoint import LinkError
    from mavio.tlog import LogDirError
    from quadmodel.params import ParamsError
    from trajectories.file import TrajectoryFileError
    try:  # every input is checked before anything connects, let alone arms
        config, name = flight_config(args)
        if args.udp is None and args.connect is None:
            _check_mock_inputs(args)
        from mavio.eventloop import loop_factory, run
        loop_factory(args.event_loop)
        log_dir = _log_dir(args, name)
    except (UsageError, ParamsError, TrajectoryFileError, ValueError) as exc:
        print(f"offboard: {exc}", file=sys.stderr)
        return 2
    try:
        return run(_fly(args, config, log_dir), args.event_loop)
    except (LinkError, LogDirError) as exc:
        print(f"offboard: {exc}", file=sys.stderr)
        return 2


#: what a flight writes in its --log folder; a folder holding any of them is refused
FLIGHT_OUTPUTS = ("flight.tlog", "flight.csv", "summary.json", "tracking.png", "inputs.png",
                  "mock.log", "mock")


def _log_dir(args: argparse.Namespace, name: str) -> Path:
    """The flight's log folder, made: --log DIR, refused when it holds a flight's outputs
    already (never merged or overwritten), or a new flights/<time>-<traj>[-k]. Also checks
    that --summary can be written."""
    import datetime as dt

    from mavio.tlog import LogDirError, prepare_log_dir
    if args.summary is not None:
        if args.summary.is_dir():
            raise UsageError(f"argument --summary: {args.summary} is a folder")
        try:
            prepare_log_dir(args.summary.parent)
        except LogDirError as exc:
            raise UsageError(f"argument --summary: {exc}") from None
    if args.log is not None:
        try:
            prepare_log_dir(args.log, FLIGHT_OUTPUTS)
        except LogDirError as exc:
            raise UsageError(f"argument --log: {exc}") from None
        return args.log
    base = Path("flights") / f"{dt.datetime.now():%Y%m%d-%H%M%S}-{name}"
    for k in range(1, 1000):  # a folder of its own, even for flights started in the same second
        path = base if k == 1 else base.with_name(f"{base.name}-{k}")
        try:
            path.mkdir(parents=True)
        except FileExistsError:
            continue
        except OSError as exc:
            raise UsageError(f"cannot make the log folder {path} ({exc.strerror})") from None
        return path
    raise UsageError(f"{base}: 999 log folders of this name already; give --log DIR")


def _check_mock_inputs(args: argparse.Namespace) -> None:
    """The embedded mock's files (--scenario, --mock-params), read as the mock will read them,
    so that a bad one is refused before the mock starts."""
    if args.scenario is None and args.mock_params is None:
        return
    from mock_autopilot.cli import load_params_file
    from mock_autopilot.params import ParamError
    from mock_autopilot.scenario import ScenarioError, load_scenario
    from quadmodel.params import ParamsError
    try:
        params = load_params_file(args.mock_params) if args.mock_params is not None else None
    except (ParamsError, ParamError) as exc:
        raise UsageError(f"argument --mock-params: {exc}") from None
    if args.scenario is None:
        return
    try:
        load_scenario(args.scenario)
    except ScenarioError as exc:
        raise UsageError(f"argument --scenario: {exc}") from None
    if params is not None and params.scenario is not None:
        raise UsageError(f"argument --scenario: the --mock-params file {params.source} has world "
                         "tables already; give one or the other")


def _compare(args: argparse.Namespace) -> int:
    from mock_autopilot.scenario import ScenarioError, load_scenario
    from offboard.compare import run_compare
    from quadmodel.params import ParamsError
    try:  # the inputs are checked before anything flies, as each flight will check them
        load_scenario(args.scenario)
        flight_config(_parser().parse_args(["--traj", args.traj]))
    except (ScenarioError, UsageError, ParamsError, ValueError) as exc:
        print(f"offboard compare: {exc}", file=sys.stderr)
        return 2
    try:
        data = run_compare(args.traj, args.scenario, args.controllers, args.out,
                           duration_s=args.duration, speed=args.speed, seed=args.seed,
                           plots=args.plot, progress=lambda name, r: print(
                               f"  flew {name}: ok {r['ok']}, rmse {r['rmse_m']}",
                               file=sys.stderr))
    except ValueError as exc:  # an --out folder of an earlier run
        print(f"offboard compare: {exc}", file=sys.stderr)
        return 2
    print((args.out / "compare.md").read_text("utf-8"))
    print(f"wrote {args.out / 'compare.json'}, compare.md and plots in {data['wall_time_s']} s")
    bad = [n for n, r in data["controllers"].items() if r["exit_code"] == 2]
    if bad:
        print(f"offboard compare: {', '.join(bad)} refused its input (exit 2)", file=sys.stderr)
        return 2
    return 0 if all(r["ok"] for r in data["controllers"].values()) else 1


def _study(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from offboard.simulate import SimConfig
    from quadmodel.params import ParamsError, load_vehicle
    try:
        vehicle_file = load_vehicle(args.vehicle) if args.vehicle else None
        sim = SimConfig(duration_s=args.duration, control_rate_hz=args.control_rate)
    except (ParamsError, ValueError) as exc:
        print(f"offboard study: {exc}", file=sys.stderr)
        return 2
    from offboard.study import StudyConfig, run_study  # the study's plots load matplotlib
    config = replace(StudyConfig(), sim=sim)
    results = run_study(args.out, config, vehicle_file, plots=args.plot,
                        progress=lambda name: print(f"  ran {name}", file=sys.stderr))
    print((args.out / "results.md").read_text("utf-8"))
    print(f"wrote {args.out / 'results.json'}, results.md and figures "
          f"in {results['wall_time_s']:.1f} s")
    return 0


def _identify(args: argparse.Namespace) -> int:
    from offboard.identify import (IdentifyError, identify, report, report_markdown,
                                   vehicle_toml)
    from offboard.flightlog import write_summary
    from offboard.logdata import LogError, read_log
    from quadmodel.params import ParamsError, load_vehicle
    report_dir = args.report or args.out.with_name(args.out.stem + "-report")
    try:
        base = load_vehicle(args.vehicle)
        if args.out.suffix != ".toml":
            raise UsageError(f"--out {args.out}: the vehicle file must end in .toml")
        data = [read_log(p) for p in args.logs]
        ident = identify(data, base.vehicle.gravity_m_s2)
    except (ParamsError, UsageError, LogError, IdentifyError) as exc:
        print(f"offboard identify: {exc}", file=sys.stderr)
        return 2
    text = vehicle_toml(ident, base, str(args.vehicle or "the shipped default"))
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        staged = args.out.with_name(args.out.name + ".part")
        staged.write_text(text, "utf-8")
        try:
            load_vehicle(staged)  # what --vehicle will read: checked before it replaces --out
        except ParamsError as exc:
            staged.unlink()
            print(f"offboard identify: the identified vehicle is not valid: {exc}",
                  file=sys.stderr)
            return 2
        staged.replace(args.out)
        report_dir.mkdir(parents=True, exist_ok=True)
        figures = report(ident)
        figures["inputs"] = {d.path: {"setpoint": d.sp_source, "estimate": d.estimate_source}
                             for d in data}
        write_summary(report_dir / "identify.json", figures)
        md = report_markdown(ident)
        (report_dir / "identify.md").write_text(md, "utf-8")
        if args.plot:
            from offboard.plots import identify_figure
            identify_figure(report_dir / "identify.png", ident)
    except OSError as exc:
        print(f"offboard identify: cannot write {exc.filename}: {exc.strerror}", file=sys.stderr)
        return 2
    print(md)
    for d in data:
        print(f"{d.path}: setpoint from {d.sp_source}, estimate from {d.estimate_source}")
    print(f"wrote {args.out} and the report in {report_dir}")
    return 0


def _load_flight_file(path: Path) -> dict[str, dict[str, Any]]:
    """The [trajectory], [flight] and [safety] tables of a flight file (each a table, ``{}``
    when absent; ``source``, a string saying what the file is, may stand beside them)."""
    from quadmodel.tomlcheck import check_keys, check_value
    from quadmodel.tomlcheck import table as toml_table
    try:
        data = tomllib.loads(path.read_text("utf-8"))
    except OSError as exc:
        raise UsageError(f"{path}: cannot read flight file ({exc.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"{path}: not valid TOML ({exc})") from None
    check_keys(data, FLIGHT_FILE_TABLES + ("source",), str(path), UsageError, noun="table")
    check_value(data.get("source", ""), "string", f"{path}: source (what the file is)",
                UsageError)
    return {name: toml_table(data, name, str(path), UsageError) for name in FLIGHT_FILE_TABLES}


def _file_trajectory(table: dict[str, Any], path: Path) -> tuple[str | None, str, dict[str, Any]]:
    """(CSV path or None, name, parameters) of a flight file's [trajectory]: ``name`` and its
    parameters, or ``file`` alone (relative to the flight file)."""
    from quadmodel.tomlcheck import check_value
    where = f"{path} [trajectory]"
    for key in ("name", "file"):
        if key in table:
            check_value(table[key], "string", f"{where} {key}", UsageError)
    if "file" in table:
        if others := sorted(set(table) - {"file"}):
            raise UsageError(f"{where}: file cannot be combined with {', '.join(others)} (a CSV "
                             "trajectory has no name and no parameters)")
        csv_path = path.parent / table["file"]
        return str(csv_path), csv_path.stem, {}
    params = dict(table)
    name = params.pop("name", None)
    if name is None:
        raise UsageError(f"{where}: needs name = 'helix'|... or file = 'x.csv'")
    if name not in TRAJECTORIES:
        raise UsageError(f"{where} name must be one of {', '.join(TRAJECTORIES)}, got {name!r}"
                         + (f" (a CSV file is given as file = {name!r})"
                            if name.endswith(".csv") else ""))
    return None, name, params


def _flight_tables(tables: dict[str, dict[str, Any]], path: Path
                   ) -> tuple[dict[str, Any], dict[str, str]]:
    """FlightConfig keyword arguments from a flight file's [flight] and [safety] tables (keys
    and types checked), and the table each came from."""
    from offboard.app import FlightConfig
    from quadmodel.tomlcheck import check_table, dataclass_kinds
    kinds = {k: v for k, v in dataclass_kinds(FlightConfig).items()
             if k not in ("trajectory", "vehicle", "weights")}
    check_table(tables["flight"], kinds, f"{path} [flight]", UsageError)
    check_table(tables["safety"], SAFETY_KEYS, f"{path} [safety]", UsageError)
    kwargs: dict[str, Any] = {}
    origins: dict[str, str] = {}
    for table, schema, fld_of in (("flight", kinds, {}), ("safety", SAFETY_KEYS, SAFETY_FIELDS)):
        for key, value in tables[table].items():
            fld = fld_of.get(key, key)
            if fld in kwargs:
                raise UsageError(f"{path}: {fld} is given in both [flight] and [safety] ({key});"
                                 " give it once")
            if schema[key] == "vec3":
                value = tuple(float(v) for v in value)
            kwargs[fld] = math.radians(value) if key == "max_tilt_deg" else value
            origins[fld] = f"{path} [{table}]"
    return kwargs, origins


def flight_config(args: argparse.Namespace) -> tuple[FlightConfig, str]:
    """The FlightConfig from the arguments (and a flight file); raises on bad input."""
    from offboard.app import FlightConfig
    from quadmodel.params import load_vehicle
    from trajectories import Sysid, make_trajectory
    from trajectories.file import FileTrajectory
    kwargs: dict[str, Any] = {}
    origins: dict[str, str] = {}
    traj_params: dict[str, Any] = {}
    csv_path: str | None = args.traj if args.traj.endswith(".csv") else None
    name, where = args.traj, f"--traj {args.traj}"
    if args.traj.endswith(".toml"):
        path = Path(args.traj)
        tables = _load_flight_file(path)
        csv_path, name, traj_params = _file_trajectory(tables["trajectory"], path)
        where = f"{path} [trajectory]"
        kwargs, origins = _flight_tables(tables, path)
    options = {opt: getattr(args, opt) for opt in TRAJ_OPTIONS if getattr(args, opt) is not None}
    for opt in options:
        if csv_path is not None or name not in TRAJ_OPTIONS[opt][1]:
            raise UsageError(f"--{opt.replace('_', '-')} does not apply to --traj "
                             f"{'FILE.csv' if csv_path is not None else name}")
        traj_params[TRAJ_OPTIONS[opt][0]] = options[opt]
    if csv_path is not None:
        trajectory: Any = FileTrajectory.load(csv_path)
        name = Path(csv_path).stem
    elif name in TRAJECTORIES:
        try:
            trajectory = make_trajectory(name, **traj_params)
        except ValueError as exc:
            with_options = " with " + ", ".join(f"--{o.replace('_', '-')}" for o in options)
            raise UsageError(f"{where}{with_options if options else ''}: {exc}") from None
    else:
        raise UsageError(f"--traj {args.traj!r}: not one of {', '.join(TRAJECTORIES)}, "
                         "a .csv file or a .toml flight file")
    if args.wind is not None and args.udp is None and args.connect is None:
        from mock_autopilot.scenario import wind_speed_problem
        if (text := wind_speed_problem(args.wind, "--wind")) is not None:
            raise UsageError(text)
    vehicle = load_vehicle(args.vehicle)
    overrides = {"duration_s": args.duration, "setpoint": args.setpoint,
                 "schedule": args.schedule, "takeoff_alt_m": args.takeoff_alt,
                 "hover_thrust": args.hover_thrust, "telemetry_rate_hz": args.rate,
                 "max_error_m": args.max_error}
    for key, value in overrides.items():
        if value is not None:
            kwargs[key] = value
            origins.pop(key, None)
    if isinstance(trajectory, FileTrajectory):  # the flight's ramp is the file's stop too
        if "ramp_s" in kwargs:
            trajectory = dataclasses.replace(trajectory, ramp_s=float(kwargs["ramp_s"]))
        # to rest on the last row, unless told otherwise: a shorter flight would stop the
        # file's motion with the flight's own (harder) stop
        kwargs.setdefault("duration_s", trajectory.duration_s)
    if args.no_integral:
        kwargs["integral"] = False
    if args.no_feedforward:
        kwargs["feedforward"] = False
    if args.no_delay_compensation:
        kwargs["compensate_delay"] = False
    if args.check:
        kwargs["check_only"] = True
    if isinstance(trajectory, Sysid):  # the excitation sets the length of the flight
        need = trajectory.duration_s
        kwargs.setdefault("duration_s", need)
        if kwargs["duration_s"] < need:
            raise UsageError(f"--duration {kwargs['duration_s']:g} s is shorter than the "
                             f"identification excitation ({need:.1f} s)")
        if kwargs.get("setpoint", "attitude") != "attitude":
            raise UsageError("--traj sysid excites the autopilot's attitude loops: it flies "
                             "--setpoint attitude only")
    if args.dedicated_link or (args.udp is None and args.connect is None):
        kwargs["dedicated_link"] = True  # the embedded mock's link is the app's alone
    try:
        config = FlightConfig(trajectory=trajectory, vehicle=vehicle, **kwargs)
    except TypeError as exc:
        raise UsageError(f"{args.traj}: {exc}") from None
    _validate(config, args.traj, origins)
    return config, name


#: [safety] keys of a flight file and their kinds (quadmodel.tomlcheck)
SAFETY_KEYS: dict[str, Kind] = {
    "geofence_min_enu_m": "vec3", "geofence_max_enu_m": "vec3", "max_tilt_deg": "number",
    "max_error_m": "number", "min_height_m": "number", "thrust_margin": "number"}
SAFETY_FIELDS = {"max_tilt_deg": "max_tilt_rad"}  #: [safety] key -> FlightConfig field, if other


#: FlightConfig number fields -> (low, high, low is open): the values a flight accepts.
NUMBER_RANGES: dict[str, tuple[float, float, bool]] = {
    "duration_s": (0.0, 3600.0, True), "takeoff_alt_m": (0.3, 100.0, False),
    "telemetry_rate_hz": (1.0, 1000.0, False), "ramp_s": (0.1, 60.0, False),
    "takeoff_speed_m_s": (0.1, 5.0, False), "hold_s": (0.0, 600.0, False),
    "max_tilt_rad": (math.radians(1.0), math.radians(60.0), False),
    "stale_s": (0.05, 10.0, False), "max_error_m": (0.1, 1000.0, False),
    "heartbeat_timeout_s": (0.5, 600.0, False), "thrust_margin": (0.1, 1.0, False),
    "min_height_m": (0.0, 100.0, False),
}
BOOL_FIELDS = ("integral", "feedforward", "trim_streams", "compensate_delay", "dedicated_link",
               "check_only")


def _validate(c: FlightConfig, source: str, origins: dict[str, str] | None = None) -> None:
    """Every field of the flight in its range and of its type; the error names the field, and
    the file and table it came from (``origins``: field -> "FILE [table]"; else ``source``)."""
    def at(key: str) -> str:
        return (origins or {}).get(key, source)
    for key, (lo, hi, open_lo) in NUMBER_RANGES.items():
        v = getattr(c, key)
        ok = (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
              and (v > lo if open_lo else v >= lo) and v <= hi)
        if not ok:
            raise UsageError(f"{at(key)}: {key} must be a number in {'(' if open_lo else '['}"
                             f"{lo:g}, {hi:g}], got {v!r}")
    if c.hover_thrust is not None and not (
            isinstance(c.hover_thrust, (int, float)) and not isinstance(c.hover_thrust, bool)
            and 0.05 <= c.hover_thrust <= 0.95):
        raise UsageError(f"{at('hover_thrust')}: hover_thrust must be a number in [0.05, 0.95] "
                         f"(normalized thrust), got {c.hover_thrust!r}")
    for key in BOOL_FIELDS:
        if not isinstance(getattr(c, key), bool):
            raise UsageError(f"{at(key)}: {key} must be true or false, got {getattr(c, key)!r}")
    lo_f, hi_f = c.geofence_min_enu_m, c.geofence_max_enu_m
    fence = at("geofence_min_enu_m")
    for axis, name in enumerate("ENU"):
        a, b = lo_f[axis], hi_f[axis]
        if not (math.isfinite(a) and math.isfinite(b) and a < b):
            raise UsageError(f"{fence}: geofence {name}: min {a!r} must be below max {b!r}")
        if not a <= 0.0 <= b:
            raise UsageError(f"{fence}: geofence {name} [{a:g}, {b:g}] m must contain the "
                             "take-off point (0)")
    if c.min_height_m >= c.takeoff_alt_m:
        raise UsageError(f"{at('min_height_m')}: min_height_m {c.min_height_m:g} must be below "
                         f"takeoff_alt_m {c.takeoff_alt_m:g}")
    if c.setpoint not in ("attitude", "rates", "position"):
        raise UsageError(f"{at('setpoint')}: setpoint must be attitude, rates or position, got "
                         f"{c.setpoint!r}")
    if c.schedule not in ("continuous", "discrete"):
        raise UsageError(f"{at('schedule')}: schedule must be continuous or discrete, got "
                         f"{c.schedule!r}")


async def _fly(args: argparse.Namespace, config: FlightConfig, log_dir: Path) -> int:
    import asyncio
    import contextlib
    import signal

    from mavio import TlogWriter, open_endpoint
    from mavio.endpoint import LinkError
    from mavio.eventloop import freeze_heap, split_cpus
    from mavio.signing import CLIENT_UNSIGNED_ALLOWED, SigningError, load_key
    from mavio.tlog import LogDirError, LogWriteError
    from offboard.app import Flight
    from offboard.embedded import EmbeddedMock
    from offboard.flightlog import FlightLog
    try:  # made and checked by _log_dir; another run may have taken it since
        tlog = TlogWriter(log_dir / "flight.tlog")
    except OSError as exc:
        raise LogDirError(f"argument --log: {exc.filename}: {exc.strerror}") from None
    embedded = args.udp is None and args.connect is None
    if embedded:
        url = "udpin:127.0.0.1:0"
    elif args.udp is not None:
        url = f"udpin:0.0.0.0:{args.udp}"
    else:
        url = args.connect
    key = None
    if args.signing_key is not None:
        try:
            key = load_key(args.signing_key)
        except SigningError as exc:
            tlog.close()
            raise LinkError(f"argument --signing-key: {exc}") from None
    try:
        ep = await open_endpoint(url, source_system=args.sysid or OUR_SYSID,
                                 source_component=args.compid or OUR_COMPID,
                                 tlog=tlog, baud=args.baud)
    except LinkError:
        tlog.close()
        raise
    if key is not None:
        try:
            ep.enable_signing(key, link_id=args.signing_link_id,
                              timestamp_file=Path(str(args.signing_key) + ".timestamp"),
                              unsigned_allowed=CLIENT_UNSIGNED_ALLOWED)
        except SigningError as exc:  # an impossible timestamp file: closed, named, exit 2
            ep.close()
            raise LinkError(f"argument --signing-key: {exc}") from None
    loop = asyncio.get_running_loop()
    mock_cm: Any = contextlib.nullcontext()
    if embedded:
        assert ep.local_address is not None
        mock_cm = EmbeddedMock(ep.local_address[1], speed=args.speed, lockstep=args.lockstep,
                               wind_enu_m_s=args.wind,
                               mass_scale=args.mass_scale, seed=args.seed, log_dir=log_dir,
                               vehicle=args.vehicle, scenario=args.scenario,
                               signing_key=args.signing_key, params=args.mock_params,
                               event_loop=args.event_loop)
        if args.verbose:
            print(f"offboard: embedded mock autopilot (speed {args.speed:g}x"
                  f"{', lockstep' if args.lockstep else ''}) sending to "
                  f"127.0.0.1:{ep.local_address[1]}", file=sys.stderr)
    try:
        async with mock_cm:
            split = None
            if embedded and args.pin_cpus == "auto":  # apart, as on a board of its own
                assert mock_cm.process is not None
                split = split_cpus(mock_cm.process.pid)
            try:
                # designed while the embedded mock boots in its own process (its first messages
                # wait in the socket's buffer)
                flight = Flight(ep, config, FlightLog(log_dir), progress=sys.stderr.isatty(),
                                verbose=args.verbose)
                for sig in (signal.SIGINT, signal.SIGTERM):
                    loop.add_signal_handler(sig, flight.interrupt)
                freeze_heap()  # set up: no full collection of the start-up heap in flight
                if not embedded:
                    result = await flight.run()
                else:  # a mock that refuses its arguments (a bad --scenario) ends the run
                    flying = asyncio.create_task(flight.run())
                    exited = asyncio.create_task(mock_cm.exited())
                    await asyncio.wait({flying, exited}, return_when=asyncio.FIRST_COMPLETED)
                    if exited.done() and exited.result() == 2 and not flying.done():
                        flying.cancel()
                        with contextlib.suppress(asyncio.CancelledError):
                            await flying
                        tlog.close()
                        print(f"offboard: the embedded mock autopilot refused its arguments: "
                              f"{mock_cm.error_text()}", file=sys.stderr)
                        return 2
                    exited.cancel()
                    result = await flying
            finally:
                try:
                    ep.close()
                except LogWriteError as exc:  # the .tlog: reported with the flight's outputs
                    flight.log_errors.append(str(exc))
            if embedded:  # it shuts down while the outputs are written; leaving the block waits
                mock_cm.terminate()
            result.summary["log_errors"] = list(flight.log_errors)
            result.summary["loop"]["cpus"] = None if split is None else split.as_dict()
            if split is not None:  # the flight is over: the outputs on every core again
                split.undo()
            return _outputs(args, config, flight, result, log_dir)
    except BaseException:
        ep.close()  # the mock did not start (or the outputs failed): the link is closed
        raise


def _outputs(args: argparse.Namespace, config: FlightConfig, flight: Flight,
             result: FlightResult, log_dir: Path) -> int:
    """Summary, the check's table, plots and the printed summary of a flown (or refused)
    flight; its exit code."""
    from offboard.flightlog import write_summary
    from offboard.preflight import table as check_table
    summary = result.summary
    write_summary(log_dir / "summary.json", summary)
    if args.summary is not None:
        write_summary(args.summary, summary)
    if config.check_only or result.exit_code == 2:
        if flight.check_rows:
            print(check_table(flight.check_rows))
        if result.ok:
            print("offboard: pre-flight check passed; nothing was armed")
            return 0
        print(f"offboard: {result.reason}; nothing was armed", file=sys.stderr)
        return result.exit_code
    if args.plot:
        _plots(flight.log, log_dir, config.setpoint)
    _print_summary(summary, log_dir)
    if not result.ok:
        print(f"offboard: flight failed: {result.reason}", file=sys.stderr)
    for error in flight.log_errors:  # the flight flew; its record is incomplete
        print(f"offboard: {error}", file=sys.stderr)
    return result.exit_code or (1 if flight.log_errors else 0)


def _plots(log: FlightLog, log_dir: Path, setpoint: str) -> None:
    from offboard.plots import inputs_figure, tracking_figure
    t, x, x_ref, u = log.arrays(None)
    if len(t) < 2:
        return
    tracking_figure(log_dir / "tracking.png", "Flight: states against references", t, x, x_ref)
    labels = (("u1 [m/s^2]", "p_sp [rad/s]", "q_sp [rad/s]", "r_sp [rad/s]")
              if setpoint == "rates" else
              ("u1 [m/s^2]", "phi_sp [rad]", "theta_sp [rad]", "psi_sp [rad]"))
    title = ("Flight: the autopilot's attitude target (position setpoints, ENU/FLU)"
             if setpoint == "position" else
             f"Flight: controller output ({setpoint} setpoints, ENU/FLU)")
    inputs_figure(log_dir / "inputs.png", title, {"": (t, u)}, labels=labels)


def _print_summary(s: dict[str, Any], log_dir: Path) -> None:
    def f(v: Any, unit: str = "") -> str:
        return "n/a" if v is None else (f"{v:.3f}{unit}" if isinstance(v, float) else f"{v}{unit}")
    ss = s.get("ss_error", {})
    loop = s.get("loop", {})
    rows = [("ok", s["ok"]), ("landed", s["landed"]), ("tracked", f(s["duration_s"], " s")),
            ("rmse", f(s["rmse_m"], " m")), ("max error", f(s["max_error_m"], " m")),
            ("ss error x/y/z", "/".join(f(ss.get(a), "") for a in ("x", "y", "z")) + " m"),
            ("ss error psi", f(ss.get("psi"), " rad")),
            ("setpoints sent", s["setpoints_sent"]),
            ("telemetry received", s["telemetry_received"]),
            ("loop latency p50/p99", f"{f(loop.get('latency_us_p50'))}/"
                                     f"{f(loop.get('latency_us_p99'))} us"),
            ("missed cycles", loop.get("missed")),
            ("speed achieved", f(loop.get("speed_achieved"), "x")),
            ("stale estimates skipped", loop.get("stale_skipped")), ("outputs", str(log_dir))]
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        print(f"{key:>{width}}  {value}")
    if loop.get("degraded"):  # the figures above are those of a loop that did not keep up
        print(f"offboard: warning: the control loop was degraded: {loop['degraded']}",
              file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
