"""``mock-autopilot``: the command line of the PX4 stand-in (DESIGN.md 9, docs/mock_autopilot.md).

Parses and validates the arguments (a bad one exits 2 with a message naming it), loads the
params file, runs a MockAutopilot until SIGINT/SIGTERM (or --duration of sim time) and prints a
one-line summary on exit. Exit codes: 0 clean exit, 1 run failure, 2 bad usage or input.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import signal
import sys
import tomllib
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

import quadmodel
from mavio.cliargs import floats, link_spec, link_url, number, speed
from mavio.endpoint import LinkError, parse_url
from mavio.px4 import sitl_ports
from mavio.signing import SigningError, load_key
from mock_autopilot.estimator import PRESETS
from mock_autopilot.params import ParamError, ParamStore

if TYPE_CHECKING:
    from mock_autopilot.runner import MockAutopilot, MockConfig
    from mock_autopilot.scenario import Scenario

# The world (scenarios, wind, the flight core) and the runner are imported when a mock is built,
# not for --help or a bad argument.

PROG = "mock-autopilot"


@dataclass(frozen=True, slots=True)
class ParamsFile:
    """A --params file: an optional vehicle and PX4 parameter overrides."""

    vehicle: quadmodel.VehicleParams | None
    autopilot: dict[str, object]
    source: str
    scenario: Scenario | None = None  #: the file's world tables (wind, estimator, ...), if any


def load_params_file(path: str | Path) -> ParamsFile:
    """Read and validate a params TOML file (format in docs/mock_autopilot.md)."""
    from mock_autopilot.scenario import TABLES, ScenarioError, scenario_from_tables
    from quadmodel.params import dataclass_from_table
    from quadmodel.tomlcheck import check_keys, check_value
    from quadmodel.tomlcheck import table as toml_table
    where = str(path)
    try:
        data = tomllib.loads(Path(path).read_text("utf-8"))
    except OSError as exc:
        raise quadmodel.ParamsError(f"{where}: cannot read params file ({exc.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise quadmodel.ParamsError(f"{where}: not valid TOML ({exc})") from None
    world_tables = set(TABLES) - {"description"}
    check_keys(data, {"vehicle", "inner_loop", "autopilot", "source"} | world_tables, where,
               quadmodel.ParamsError, noun="table")
    check_value(data.get("source", ""), "string", f"{where}: source", quadmodel.ParamsError)
    vehicle = None
    if "vehicle" in data:
        vehicle = dataclass_from_table(quadmodel.VehicleParams, data["vehicle"],
                                       f"{where} [vehicle]")
        if "inner_loop" in data:  # a vehicle file's, not flown by the mock: checked all the same
            dataclass_from_table(quadmodel.InnerLoopParams, data["inner_loop"],
                                 f"{where} [inner_loop]")
    elif "inner_loop" in data:
        raise quadmodel.ParamsError(f"{where}: [inner_loop] given without [vehicle]")
    autopilot = toml_table(data, "autopilot", where, quadmodel.ParamsError)
    ParamStore(autopilot, f"{where} [autopilot]")  # validates names and values
    scenario = None
    if world := {k: v for k, v in data.items() if k in world_tables}:
        try:
            scenario = scenario_from_tables(world, where, Path(where).stem)
        except ScenarioError as exc:
            raise quadmodel.ParamsError(str(exc)) from None
    return ParamsFile(vehicle, dict(autopilot), where, scenario)




# -- argument types (argparse names the argument in its error) ----------------------------------


def _turbulence(text: str) -> str | float:
    if text in ("light", "moderate", "severe", "mean-wind"):  # quadmodel.wind.TURBULENCE_LEVELS
        return text
    try:
        sigma = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be light, moderate, severe, mean-wind or a sigma in m/s, got {text!r}"
        ) from None
    if not (sigma >= 0.0 and sigma <= 50.0):  # scenario.MAX_WIND_M_S (not loaded for --help)
        raise argparse.ArgumentTypeError(f"sigma must be in [0, 50] m/s, got {text!r}")
    return sigma


_LINK_FLAGS = {"link_loss": ("loss", 1.0), "link_burst_ms": ("burst_s", 1e-3),
               "link_latency_ms": ("latency_s", 1e-3), "link_jitter_ms": ("jitter_s", 1e-3),
               "link_duplicate": ("duplicate", 1.0), "link_reorder": ("reorder", 1.0)}


def build_scenario(args: argparse.Namespace, params: ParamsFile | None) -> Scenario:
    """The scenario of --scenario (or the --params file's world tables), then the flags."""
    from mock_autopilot.scenario import Scenario, ScenarioError, load_scenario
    if args.scenario is not None and params is not None and params.scenario is not None:
        raise ScenarioError("--scenario and a --params file with world tables "
                            f"({params.source}) cannot be combined")
    if args.scenario is not None:
        sc = load_scenario(args.scenario)
    elif params is not None and params.scenario is not None:
        sc = params.scenario
    else:
        sc = Scenario()
    if args.turbulence is not None:
        sc = replace(sc, world=replace(sc.world, wind=replace(sc.world.wind,
                                                              turbulence=args.turbulence)))
    if args.estimator is not None:
        sc = replace(sc, estimator_preset=args.estimator, estimator=PRESETS[args.estimator])
    link = {name: getattr(args, flag) * k for flag, (name, k) in _LINK_FLAGS.items()
            if getattr(args, flag) is not None}
    if link:
        try:
            sc = replace(sc, link_up=replace(sc.link_up, **link),
                         link_down=replace(sc.link_down, **link))
        except ValueError as exc:
            raise ScenarioError(f"--link-*: {exc}") from None
    return sc




def _shipped_scenario_names() -> list[str]:
    """The shipped scenarios' names (mock_autopilot.scenario.shipped_scenarios, without loading
    the world models)."""
    files = resources.files("mock_autopilot").joinpath("scenarios")
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, description="A PX4 stand-in over MAVLink: heartbeat, modes, arming, offboard, "
        "telemetry at PX4 rates, flying the paper's nonlinear model at 1 kHz.")
    link = p.add_mutually_exclusive_group()
    link.add_argument("--udp", metavar="PORT", type=number(1, 65535, integer=True),
                      help="one link: send to 127.0.0.1:PORT like PX4 SITL's onboard link and "
                      "serve the peers that answer")
    link.add_argument("--connect", metavar="URL", type=link_url,
                      help="one link, any URL: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
                      "tcpin:HOST:PORT, /dev/ttyX[:BAUD]")
    p.add_argument("--link", metavar="URL[=MODE]", type=link_spec, action="append",
                   help="a link (repeatable): a URL as for --connect, with its streams' mode "
                   "onboard, normal or gcs (default: onboard for the first link, normal for the "
                   "others). With --udp/--connect, links beside that one. With none of the "
                   "three: PX4 SITL's two links, onboard (bind 14580+i, send to 14540+i) and "
                   "GCS (bind 18570+i, send to 14550)")
    p.add_argument("--lint", action="store_true",
                   help="report client messages PX4 accepts but that are likely bugs (thrust "
                   "outside [0, 1], a non-unit quaternion, SET_ATTITUDE_TARGET ignoring thrust, "
                   "setpoints below 2 Hz) in STATUSTEXT and in the summary")
    p.add_argument("--instance", "-i", metavar="I", type=number(0, 255, integer=True),
                   default=0, help="PX4 SITL instance: port offsets and MAV_SYS_ID 1+I "
                   "(default 0)")
    p.add_argument("--speed", metavar="N|max", type=speed(1000.0), default=1.0,
                   help="simulated time runs N times faster than wall time (default 1); max: "
                   "as fast as the machine goes. With --lockstep an upper bound")
    p.add_argument("--lockstep", action="store_true",
                   help="the clock advances only as far as the onboard peer has answered: "
                   "after each estimate the world waits for the setpoint that answers it "
                   "(PX4 SITL's lockstep; the same flight whatever the machine's load)")
    p.add_argument("--lockstep-patience", metavar="S", type=number(0.05, 600.0), default=2.0,
                   help="with --lockstep, wall seconds to wait for an answer before counting "
                   "it lost and running free until the next setpoint (default 2)")
    p.add_argument("--params", metavar="FILE.toml", help="[vehicle] and [autopilot] parameters")
    p.add_argument("--vehicle", metavar="NAME|FILE",
                   help="a shipped vehicle name or a vehicle TOML file (default: the default "
                   "vehicle with a 20 ms motor lag)")
    p.add_argument("--wind", metavar="E,N,U", type=floats(3, "E,N,U in m/s"),
                   default=(0.0, 0.0, 0.0), help="constant wind, m/s")
    p.add_argument("--mass-scale", metavar="K", type=number(0.2, 5.0), default=1.0,
                   help="plant mass = K x the vehicle file's mass")
    p.add_argument("--seed", metavar="N", type=number(0, 2 ** 32 - 1, integer=True), default=0,
                   help="seed of the world, the estimate, the radio and the sensor noise")
    p.add_argument("--sysid", metavar="N", type=number(1, 250, integer=True),
                   help="MAVLink system id (overrides MAV_SYS_ID; default 1)")
    p.add_argument("--home", metavar="LAT,LON,ALT", type=floats(3, "LAT,LON,ALT (deg, deg, m)"),
                   help="origin of the local frame (default 47.397742,8.545594,488)")
    p.add_argument("--log", metavar="DIR", help="write a .tlog of all traffic into DIR "
                   "(DIR/mock-autopilot-<time>.tlog, never appended to)")
    p.add_argument("--event-loop", choices=("asyncio", "uvloop"), default="asyncio",
                   help="asyncio's own event loop (default) or uvloop, the optional extra "
                   "pip install '.[fast]'")
    p.add_argument("--sensor-noise", action="store_true",
                   help="extra seeded noise on the reported IMU and rates (the estimate's own "
                   "errors are set with --estimator)")
    world = p.add_argument_group("the world (docs/mock_autopilot.md; flags override --scenario)")
    world.add_argument("--scenario", metavar="NAME|FILE",
                       help="a scenario: " + ", ".join(_shipped_scenario_names())
                       + " or a scenario TOML file (default calm)")
    world.add_argument("--turbulence", metavar="LEVEL|SIGMA", type=_turbulence,
                       help="Dryden turbulence: light, moderate, severe, mean-wind (the level "
                       "of the mean wind) or a horizontal sigma in m/s")
    world.add_argument("--estimator", choices=sorted(PRESETS),
                       help="the estimate the mock sends and flies on (default truth)")
    world.add_argument("--link-loss", metavar="P", type=number(0.0, 1.0, open_hi=True),
                       help="fraction of messages lost, each direction")
    world.add_argument("--link-burst-ms", metavar="MS", type=number(0.0, 60000.0),
                       help="mean duration of a loss burst (Gilbert-Elliott; 0 = independent)")
    world.add_argument("--link-latency-ms", metavar="MS", type=number(0.0, 10000.0),
                       help="one-way latency, each direction")
    world.add_argument("--link-jitter-ms", metavar="MS", type=number(0.0, 10000.0),
                       help="standard deviation of the latency")
    world.add_argument("--link-duplicate", metavar="P", type=number(0.0, 1.0),
                       help="probability a message arrives twice")
    world.add_argument("--link-reorder", metavar="P", type=number(0.0, 1.0),
                       help="probability a message is overtaken by later ones")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing key: 32 raw bytes, 64 hex digits or a passphrase "
                   "(SHA-256, as MAVProxy); without it, SETUP_SIGNING can set one")
    p.add_argument("--duration", metavar="S", type=number(0.0, 1e7, open_lo=True),
                   help="exit after S seconds of simulated time")
    p.add_argument("--streams-on-contact", action="store_true",
                   help="start the telemetry streams when the first message arrives on the "
                   "onboard link instead of at boot (a client that is still starting is not "
                   "sent a backlog; offboard's embedded mock)")
    return p


def build_config(args: argparse.Namespace, parser: argparse.ArgumentParser) -> MockConfig:
    """A MockConfig from parsed arguments; bad files or values exit 2 through parser.error."""
    from mock_autopilot.runner import LinkSpec, MockConfig
    from mavio.tlog import LogDirError, prepare_log_dir
    from mock_autopilot.scenario import ScenarioError, wind_speed_problem
    from mock_autopilot.telemetry import GeoOrigin
    params = None
    if args.params is not None:
        try:
            params = load_params_file(args.params)
        except (quadmodel.ParamsError, ParamError) as exc:
            parser.error(f"argument --params: {exc}")
    vehicle = params.vehicle if params else None
    aero = None
    if args.vehicle is not None:
        if vehicle is not None:
            parser.error("argument --vehicle: the --params file already has a [vehicle] table")
        try:
            path = Path(args.vehicle)
            vfile = (quadmodel.load_vehicle(path) if path.suffix == ".toml" or path.exists()
                     else quadmodel.bundled_vehicle(args.vehicle))
            vehicle, aero = vfile.vehicle, vfile.aero
        except quadmodel.ParamsError as exc:
            parser.error(f"argument --vehicle: {exc}")
    try:
        scenario = build_scenario(args, params)
    except ScenarioError as exc:
        parser.error(f"argument --scenario: {exc}")
    if (text := wind_speed_problem(args.wind, "argument --wind")) is not None:
        parser.error(text)
    log_dir = Path(args.log) if args.log else None
    if log_dir is not None:
        try:  # each run writes a .tlog of its own, named by its start time (never appended to)
            prepare_log_dir(log_dir)
        except LogDirError as exc:
            parser.error(f"argument --log: {exc}")
    try:
        home = GeoOrigin(*args.home) if args.home else GeoOrigin()
    except ValueError as exc:
        parser.error(f"argument --home: {exc}")
    key = None
    if args.signing_key is not None:
        try:
            key = load_key(Path(args.signing_key))
        except SigningError as exc:
            parser.error(f"argument --signing-key: {exc}")
    extra: list[LinkSpec] = []
    local_port = 0
    specs = list(args.link or [])
    if args.connect:
        link, lock = args.connect, False
    elif args.udp:
        link, lock = f"udpout:127.0.0.1:{args.udp}", True
    elif specs:  # the first --link is the onboard one
        (link, mode), specs = specs[0], specs[1:]
        lock = parse_url(link).kind == "udpout"
        if mode not in (None, "onboard"):
            parser.error(f"argument --link: the first link is the onboard link, got mode "
                         f"{mode}")
    else:  # PX4 SITL: the onboard and the GCS links of instance i
        ports = sitl_ports(args.instance)
        (local_port, remote) = ports["onboard"]
        link, lock = f"udpout:127.0.0.1:{remote}", True
        gcs_local, gcs_remote = ports["gcs"]
        extra.append(LinkSpec(f"udpout:127.0.0.1:{gcs_remote}", "gcs", gcs_local))
    for url, mode in specs:
        extra.append(LinkSpec(url, mode or "normal",
                              lock_peer=parse_url(url).kind == "udpout"))
    sysid = args.sysid if args.sysid is not None else (
        1 + args.instance if args.instance else None)
    try:
        return MockConfig(link=link, lock_peer=lock, speed=args.speed,
                          lockstep=args.lockstep,
                          lockstep_patience_s=args.lockstep_patience,
                          link_local_port=local_port, extra_links=tuple(extra),
                          lint=args.lint, streams_on_contact=args.streams_on_contact,
                          vehicle=vehicle,
                          autopilot_params=params.autopilot if params else {},
                          params_source=params.source if params else "",
                          wind_enu_m_s=tuple(args.wind),  # type: ignore[arg-type]
                          mass_scale=args.mass_scale, seed=args.seed, sysid=sysid,
                          home=home, log_dir=log_dir,
                          sensor_noise=args.sensor_noise, scenario=scenario, aero=aero,
                          signing_key=key,
                          signing_timestamp_file=(Path(args.signing_key + ".mock-timestamp")
                                                  if key is not None else None))
    except (ValueError, ParamError) as exc:
        parser.error(str(exc))
    raise AssertionError("unreachable")


async def serve(config: MockConfig, duration_s: float | None = None) -> int:
    """Run a mock until SIGINT/SIGTERM or duration_s of sim time; returns the exit code."""
    from mavio.eventloop import freeze_heap
    from mock_autopilot.runner import MockAutopilot
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        mock = MockAutopilot(config)
    except ValueError as exc:  # e.g. a mass the rotors cannot lift (--mass-scale, --params)
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    freeze_heap()  # set up: no full collection of the start-up heap while serving
    try:
        await mock.start()
    except SigningError as exc:  # an impossible timestamp file (before LinkError: it is one)
        print(f"{PROG}: error: argument --signing-key: {exc}", file=sys.stderr)
        return 2
    except LinkError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # its .tlog: one of the same name there already, or unwritable
        if config.log_dir is None or exc.filename is None or (
                Path(exc.filename).parent != Path(config.log_dir)):
            raise
        print(f"{PROG}: error: argument --log: {exc.filename}: {exc.strerror}", file=sys.stderr)
        return 2
    links = [f"{config.link} (local port {mock.port}, onboard)"] + [
        f"{spec.url} (local port {mock.link_port(k + 1)}, {spec.mode})"
        for k, spec in enumerate(config.extra_links)]
    print(f"{PROG}: PX4 mock sysid {mock.sysid} on {'; '.join(links)}, "
          f"speed {'max' if math.isinf(config.speed) else f'{config.speed:g}x'}"
          f"{' lockstep' if config.lockstep else ''}", file=sys.stderr, flush=True)
    code = 0
    try:
        waiter = asyncio.create_task(stop.wait())
        runner = asyncio.create_task(mock.wait())
        tasks = {waiter, runner}
        if duration_s is not None:
            tasks.add(asyncio.create_task(_until_sim(mock, duration_s)))
        done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in pending:
            task.cancel()
        if runner in done and runner.exception() is not None:
            print(f"{PROG}: error: the simulation failed: {runner.exception()!r}",
                  file=sys.stderr)
            code = 1
    finally:
        await mock.stop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
    c = mock.counters()
    print(f"{PROG}: stopped at sim {c['sim_time_s']:.1f} s, speed achieved "
          f"{c['achieved_speed']:.2f}x, step {c['step_cost_us']:.1f} us, rx {c.get('received', 0)}"
          f" tx {c.get('sent', 0)} bad {c.get('bad_frames', 0)} rejected "
          f"{c.get('rejected_setpoints', 0)} foreign {c.get('foreign_target', 0)}"
          + (f", log {mock.tlog_path}" if mock.tlog_path else ""), file=sys.stderr, flush=True)
    if (ls := c.get("lockstep")) is not None:
        print(f"{PROG}: lockstep: {ls['lock_points']} lock points, {ls['answers']} answered, "
              f"{ls['lost_answers']} lost; waited {ls['wait_wall_s']:.2f} s of wall time for "
              f"answers, held {ls['held_wall_s']:.2f} s at boot", file=sys.stderr, flush=True)
    for kind, finding in c.get("lint", {}).items():
        print(f"{PROG}: lint: {kind}: {finding['count']} message(s), e.g. {finding['example']}",
              file=sys.stderr, flush=True)
    return code


async def _until_sim(mock: MockAutopilot, duration_s: float) -> None:
    while mock.sim_time_s < duration_s:
        await asyncio.sleep(0.01)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from mavio.eventloop import loop_factory, run
    try:
        loop_factory(args.event_loop)
    except ValueError as exc:
        parser.error(str(exc))
    config = build_config(args, parser)
    return run(serve(config, args.duration), args.event_loop)


if __name__ == "__main__":
    sys.exit(main())
