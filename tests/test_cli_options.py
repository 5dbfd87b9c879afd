"""Every option of both command lines, run and checked by what it does.

``COVERAGE`` maps each option string of every parser and subparser of ``offboard`` and
``mock-autopilot`` to the tests that pass it and assert its effect; the meta-test walks the
parsers the programs build and fails on an option the table does not name (a new option without
a test) or on a test that does not exist.

The flights are short (a few seconds of tracking at ``--speed max``, lockstepped) and one flight serves several
options whose effects show apart from each other (the summary, the CSV, the tlog the mock wrote,
what it printed). The mock's own options run the ``mock-autopilot`` program as a process that
sends to (or listens for) a test client on loopback, all of them at once; the client measures
the mock's world in simulated time (the autopilot's own time stamps), never wall time. Ports are
the programs' own (port 0) except where an option takes a port to listen on (``offboard --udp``,
``mock-autopilot --udp``): then a port the OS just gave out is reused. Every process is ended by
its id when a test is done with it.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import csv
import json
import math
import os
import re
import selectors
import signal
import socket
import subprocess
import sys
import termios
import tty
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

from mavio import Px4Mode, open_endpoint
from mock_autopilot import cli as mock_cli
from mock_autopilot.runner import MAX_BATCH_STEPS, STEP_S
from mock_client import Client, attitude_target
from offboard import cli as offboard_cli

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
SPEED = "max"  #: the embedded mock's speed bound in the flights (lockstepped: any load)
#: a mock started beside the app (its own process): lockstepped too, at a bound that leaves a
#: shared link's app the wall time it listens to the streams in (free until its first setpoint)
BESIDE = ["--speed", "10", "--lockstep"]
PNG = b"\x89PNG\r\n\x1a\n"
G = 9.81
HOLD = Px4Mode.HOLD.custom_mode
TAKEOFF = Px4Mode.TAKEOFF.custom_mode
APP = (7, 42)  #: --sysid / --compid of the helix flights


# -- the option table ----------------------------------------------------------------------------

#: (program, option string) -> the tests that pass the option and check what it does. Tests in
#: other files are named where they already did (checked: they pass the option).
COVERAGE: dict[tuple[str, str], tuple[str, ...]] = {
    **{(prog, flag): ("test_help_lists_every_option",)
       for prog in ("offboard", "offboard study", "offboard compare", "offboard campaign",
                    "offboard identify", "mock-autopilot") for flag in ("-h", "--help")},
    # offboard: the connection
    ("offboard", "--udp"): ("test_udp_listens_for_a_separate_mock_on_a_shared_link",),
    ("offboard", "--connect"): ("test_connect_udpout_to_a_separate_mock_on_a_dedicated_link",
                                "test_connect_serial_with_baud_and_check"),
    ("offboard", "--baud"): ("test_connect_serial_with_baud_and_check",),
    # the trajectory
    ("offboard", "--traj"): ("test_helix_options_shape_the_reference",
                             "test_lissajous_options_shape_the_reference",
                             "test_line_speed_and_position_setpoints"),
    ("offboard", "--radius"): ("test_helix_options_shape_the_reference",),
    ("offboard", "--omega"): ("test_helix_options_shape_the_reference",),
    ("offboard", "--climb-rate"): ("test_helix_options_shape_the_reference",),
    ("offboard", "--yaw-rate"): ("test_helix_options_shape_the_reference",
                                 "test_lissajous_options_shape_the_reference"),
    ("offboard", "--time-scale"): ("test_lissajous_options_shape_the_reference",),
    ("offboard", "--amplitude-x"): ("test_lissajous_options_shape_the_reference",),
    ("offboard", "--amplitude-y"): ("test_lissajous_options_shape_the_reference",),
    ("offboard", "--line-speed"): ("test_line_speed_and_position_setpoints",),
    ("offboard", "--duration"): ("test_helix_options_shape_the_reference",),
    ("offboard", "--takeoff-alt"): ("test_helix_options_shape_the_reference",),
    # control
    ("offboard", "--setpoint"): ("test_lissajous_flies_body_rates_without_feedforward",
                                 "test_line_speed_and_position_setpoints"),
    ("offboard", "--schedule"): ("test_helix_control_options",),
    ("offboard", "--no-integral"): ("test_no_integral_sags_and_max_error_ends_the_flight",),
    ("offboard", "--no-delay-compensation"): ("test_no_delay_compensation_lags_behind_latency",),
    ("offboard", "--no-feedforward"): ("test_lissajous_flies_body_rates_without_feedforward",),
    ("offboard", "--hover-thrust"): ("test_helix_control_options",
                                     "test_no_integral_sags_and_max_error_ends_the_flight"),
    ("offboard", "--rate"): ("test_helix_control_options",),
    ("offboard", "--max-error"): ("test_no_integral_sags_and_max_error_ends_the_flight",),
    ("offboard", "--vehicle"): ("test_udp_listens_for_a_separate_mock_on_a_shared_link",),
    ("offboard", "--event-loop"): ("test_event_loop_reaches_the_app_and_the_embedded_mock",),
    ("offboard", "--pin-cpus"): ("test_pin_cpus",),
    ("offboard", "--check"): ("test_connect_serial_with_baud_and_check",
                              "test_check_prints_the_envelope_and_flies_nothing"),
    # outputs
    ("offboard", "--summary"): ("test_outputs_log_summary_plot_and_verbose",),
    ("offboard", "--log"): ("test_outputs_log_summary_plot_and_verbose",),
    ("offboard", "--plot"): ("test_outputs_log_summary_plot_and_verbose",),
    ("offboard", "--no-plot"): ("test_outputs_log_summary_plot_and_verbose",),
    ("offboard", "-v"): ("test_outputs_log_summary_plot_and_verbose",),
    ("offboard", "--verbose"): ("test_outputs_log_summary_plot_and_verbose",),
    # the field link
    ("offboard", "--dedicated-link"): (
        "test_connect_udpout_to_a_separate_mock_on_a_dedicated_link",),
    ("offboard", "--sysid"): ("test_sysid_and_compid_are_what_the_mock_hears",),
    ("offboard", "--compid"): ("test_sysid_and_compid_are_what_the_mock_hears",),
    ("offboard", "--signing-key"): ("test_signing_key_and_link_id",),
    ("offboard", "--signing-link-id"): ("test_signing_key_and_link_id",),
    # the embedded mock
    ("offboard", "--speed"): ("test_embedded_mock_world_options",),
    ("offboard", "--wind"): ("test_embedded_mock_world_options",),
    ("offboard", "--mass-scale"): ("test_embedded_mock_world_options",),
    ("offboard", "--mock-params"): ("test_embedded_mock_world_options",),
    ("offboard", "--scenario"): ("test_embedded_mock_world_options",),
    ("offboard", "--seed"): ("test_seed_sets_the_embedded_mocks_world",),
    # offboard study (tests/test_study.py checks the refusals)
    ("offboard study", "--out"): ("test_study_options",),
    ("offboard study", "--duration"): ("test_study_options",
                                       "test_negative_duration_is_a_usage_error"),
    ("offboard study", "--control-rate"): ("test_study_options",
                                           "test_rate_that_does_not_divide_the_plant_rate"),
    ("offboard study", "--vehicle"): ("test_study_options", "test_missing_vehicle_file"),
    ("offboard study", "--no-plot"): ("test_study_options",),
    # offboard compare
    **{("offboard compare", opt): ("test_compare_options",)
       for opt in ("--traj", "--scenario", "--controllers", "--out", "--duration", "--speed",
                   "--seed", "--no-plot")},
    # offboard campaign (--validate flies over MAVLink: the slow test in tests/test_campaign.py)
    **{("offboard campaign", opt): ("test_campaign_options",)
       for opt in ("CONFIG.toml", "--out", "--n", "--dask", "--workers", "--chunk",
                   "--no-plot")},
    ("offboard campaign", "--validate"): (
        "test_validation_flies_cases_over_mavlink_and_they_agree",),
    ("offboard campaign", "--force"): (
        "test_a_resume_by_other_code_is_refused_unless_forced",),
    # offboard identify
    **{("offboard identify", opt): ("test_identify_options",)
       for opt in ("LOG.tlog", "--out", "--vehicle", "--report", "--no-plot")},
    # mock-autopilot: links
    ("mock-autopilot", "--udp"): ("test_mock_seed_estimator_and_sensor_noise",
                                  "test_udp_listens_for_a_separate_mock_on_a_shared_link"),
    ("mock-autopilot", "--connect"): ("test_mock_connect_instance_and_lint",
                                      "test_connect_udpout_to_a_separate_mock_on_a_dedicated_link"),
    ("mock-autopilot", "--link"): ("test_mock_link_adds_a_link_with_its_mode",),
    ("mock-autopilot", "--lint"): ("test_mock_connect_instance_and_lint",),
    ("mock-autopilot", "--instance"): ("test_mock_instance_offsets_the_sitl_ports",),
    ("mock-autopilot", "-i"): ("test_mock_connect_instance_and_lint",),
    ("mock-autopilot", "--streams-on-contact"): ("test_mock_streams_on_contact",),
    ("mock-autopilot", "--signing-key"): ("test_mock_identity_home_log_and_signing",),
    ("mock-autopilot", "--sysid"): ("test_mock_identity_home_log_and_signing",),
    ("mock-autopilot", "--home"): ("test_mock_identity_home_log_and_signing",),
    ("mock-autopilot", "--log"): ("test_mock_identity_home_log_and_signing",
                                  "test_log_writes_a_tlog_of_both_directions_and_sigterm_exits_cleanly"),
    ("mock-autopilot", "--event-loop"): ("test_mock_identity_home_log_and_signing",),
    ("mock-autopilot", "--speed"): ("test_mock_identity_home_log_and_signing",),
    ("mock-autopilot", "--duration"): ("test_mock_identity_home_log_and_signing",),
    # the mock's plant and world
    ("mock-autopilot", "--params"): (
        "test_connect_udpout_to_a_separate_mock_on_a_dedicated_link",),
    ("mock-autopilot", "--vehicle"): ("test_udp_listens_for_a_separate_mock_on_a_shared_link",),
    ("mock-autopilot", "--seed"): ("test_mock_seed_estimator_and_sensor_noise",),
    ("mock-autopilot", "--estimator"): ("test_mock_seed_estimator_and_sensor_noise",),
    ("mock-autopilot", "--sensor-noise"): ("test_mock_seed_estimator_and_sensor_noise",),
    ("mock-autopilot", "--scenario"): ("test_mock_scenario_resets_the_estimate",),
    ("mock-autopilot", "--wind"): ("test_mock_wind_and_mass_scale_in_hold",),
    ("mock-autopilot", "--mass-scale"): ("test_mock_wind_and_mass_scale_in_hold",),
    ("mock-autopilot", "--turbulence"): ("test_mock_turbulence_in_hold",),
    # the mock's radio
    ("mock-autopilot", "--link-loss"): ("test_mock_link_loss_duplicate_reorder",
                                        "test_mock_link_bursts_latency_jitter"),
    ("mock-autopilot", "--link-duplicate"): ("test_mock_link_loss_duplicate_reorder",),
    ("mock-autopilot", "--lockstep"): ("test_the_command_lines_turn_it_on",),
    ("mock-autopilot", "--lockstep-patience"): ("test_the_command_lines_turn_it_on",),
    ("offboard", "--no-lockstep"): ("test_the_command_lines_turn_it_on",),
    ("mock-autopilot", "--link-reorder"): ("test_mock_link_loss_duplicate_reorder",),
    ("mock-autopilot", "--link-burst-ms"): ("test_mock_link_bursts_latency_jitter",),
    ("mock-autopilot", "--link-latency-ms"): ("test_mock_link_bursts_latency_jitter",),
    ("mock-autopilot", "--link-jitter-ms"): ("test_mock_link_bursts_latency_jitter",),
}


def _build(module: Any) -> argparse.ArgumentParser:
    """The parser a program's main() parses with."""
    build = getattr(module, "build_parser", None) or module._parser
    parser: argparse.ArgumentParser = build()
    return parser


def all_parsers() -> dict[str, argparse.ArgumentParser]:
    """Program (with its subcommand) -> its parser, for both programs."""
    found: dict[str, argparse.ArgumentParser] = {}

    def walk(parser: argparse.ArgumentParser, prog: str) -> None:
        found[prog] = parser
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, f"{prog} {name}")

    walk(_build(offboard_cli), "offboard")
    walk(_build(mock_cli), "mock-autopilot")
    return found


def option_strings(parser: argparse.ArgumentParser) -> list[str]:
    """Every option string of a parser, and its positionals by metavar."""
    names: list[str] = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            continue
        names += action.option_strings or [str(action.metavar or action.dest)]
    return names


def defined_options() -> set[tuple[str, str]]:
    return {(prog, name) for prog, parser in all_parsers().items()
            for name in option_strings(parser)}


def test_every_option_has_a_test() -> None:
    defined = defined_options()
    missing = sorted(defined - COVERAGE.keys())
    assert not missing, f"options no test exercises (add a test and a COVERAGE row): {missing}"
    stale = sorted(COVERAGE.keys() - defined)
    assert not stale, f"COVERAGE rows for options the programs no longer have: {stale}"
    sources = {p: p.read_text("utf-8") for p in TESTS.glob("test_*.py")}
    for (prog, opt), tests in sorted(COVERAGE.items()):
        assert tests, (prog, opt)
        for name in tests:
            holders = [p for p, text in sources.items()
                       if re.search(rf"^(async )?def {re.escape(name)}\(", text, re.M)]
            assert holders, f"{prog} {opt}: no test called {name} in tests/"
            if opt.startswith("-"):  # the test's file passes the option itself
                assert any(f'"{opt}"' in sources[p] for p in holders), (prog, opt, name)


def test_help_lists_every_option(capsys: pytest.CaptureFixture[str]) -> None:
    for prog, parser in all_parsers().items():
        program, *sub = prog.split()
        main = offboard_cli.main if program == "offboard" else mock_cli.main
        for flag in ("-h", "--help"):
            with pytest.raises(SystemExit) as exc:
                main([*sub, flag])
            assert exc.value.code == 0, (prog, flag)
            out = capsys.readouterr().out
            assert out.startswith(f"usage: {prog}"), (prog, flag, out[:80])
            for name in option_strings(parser):
                assert name in out, (prog, flag, name)


# -- running the programs ------------------------------------------------------------------------


def _env(extra: dict[str, str] | None = None) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("PYTHONPROFILEIMPORTTIME", None)
    env.update(extra or {})
    return env


def _descendants(pid: int) -> list[int]:
    """The processes under pid (Linux /proc), deepest last."""
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        with contextlib.suppress(OSError, ValueError):
            for child in (task / "children").read_text().split():
                out += [int(child), *_descendants(int(child))]
    return out


def _kill_tree(pid: int) -> None:
    """SIGKILL a process this file started and what it started (the embedded mock runs in a
    session of its own), each by its id."""
    for p in [pid, *_descendants(pid)]:
        with contextlib.suppress(ProcessLookupError):
            os.kill(p, signal.SIGKILL)


def run(module: str, args: list[str], cwd: Path, env: dict[str, str] | None = None,
        timeout_s: float = 240.0) -> subprocess.CompletedProcess[str]:
    """``python -m module args`` to its end; killed with what it started on a timeout."""
    proc = subprocess.Popen([sys.executable, "-m", module, *args], stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd,
                            env=_env(env))
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except BaseException:
        _kill_tree(proc.pid)
        out, err = proc.communicate()
        raise AssertionError(f"{module} {' '.join(args)} did not end: {err[-3000:]}") from None
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def read_csv(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="", encoding="utf-8") as f:
        head, *body = list(csv.reader(f))
    cols = list(zip(*body, strict=True))
    return {k: np.array(v) if k == "phase" else np.array(v, dtype=float)
            for k, v in zip(head, cols, strict=True)}


def read_tlog(path: Path) -> list[Any]:
    log = mavutil.mavlink_connection(str(path))
    out = []
    try:
        while (msg := log.recv_match()) is not None:
            if msg.get_type() != "BAD_DATA":
                out.append(msg)
    finally:
        log.close()
    return out


def imported(stderr: str, module: str) -> bool:
    """Whether a process run with PYTHONPROFILEIMPORTTIME=1 imported module."""
    return re.search(rf"^import time:.*\|\s+{re.escape(module)}$", stderr, re.M) is not None


IMPORT_TIMES = {"PYTHONPROFILEIMPORTTIME": "1"}


@dataclass
class Flown:
    """One run of ``offboard``: its process and the outputs in its --log folder."""

    proc: subprocess.CompletedProcess[str]
    base: Path  #: the flight's folder: its inputs, and its outputs in log/
    log: Path

    @cached_property
    def summary(self) -> dict[str, Any]:
        return json.loads((self.log / "summary.json").read_text("utf-8"))

    @cached_property
    def rows(self) -> dict[str, np.ndarray]:
        return read_csv(self.log / "flight.csv")

    def col(self, name: str, *phases: str) -> np.ndarray:
        rows = self.rows
        return rows[name][np.isin(rows["phase"], phases)] if phases else rows[name]

    @cached_property
    def mock_log(self) -> str:
        return (self.log / "mock.log").read_text("utf-8", "replace")

    @cached_property
    def mock_tlog(self) -> list[Any]:
        """Every frame the embedded mock sent and heard."""
        (path,) = (self.log / "mock").glob("*.tlog")
        return read_tlog(path)

    def heard_from(self, src: tuple[int, int]) -> list[Any]:
        return [m for m in self.mock_tlog if (m.get_srcSystem(), m.get_srcComponent()) == src]


def fly(base: Path, args: list[str], env: dict[str, str] | None = None) -> Flown:
    """``offboard args --log base/log``, run in base."""
    log = base / "log"
    return Flown(run("offboard", [*args, "--log", str(log)], base, env), base, log)


def expect_ok(flight: Flown) -> dict[str, Any]:
    assert flight.proc.returncode == 0, flight.proc.stderr[-3000:]
    s = flight.summary
    assert s["ok"] and s["landed"], s["reason"]
    return s


def message_intervals(messages: list[Any]) -> list[tuple[int, float]]:
    """(message id, interval us) of every SET_MESSAGE_INTERVAL command among messages."""
    return [(int(m.param1), float(m.param2)) for m in messages
            if m.get_type() == "COMMAND_LONG" and m.command == M.MAV_CMD_SET_MESSAGE_INTERVAL]


def write(path: Path, text: str) -> Path:
    path.write_text(text, "utf-8")
    return path


def signed_link_id(msg: Any) -> int | None:
    """The link id of a MAVLink 2 frame's signature, None for an unsigned frame."""
    buf = bytes(msg.get_msgbuf())
    return buf[-13] if buf[0] == 0xFD and buf[2] & 0x01 else None


def thrust_axis_enu(rows: dict[str, np.ndarray] | Flown, *phases: str) -> np.ndarray:
    """The body z axis (the thrust's direction) in ENU, from the logged roll, pitch and yaw
    (ZYX Euler angles, FLU body in ENU)."""
    assert isinstance(rows, Flown)
    phi, theta, psi = (rows.col(k, *phases) for k in ("x_phi", "x_theta", "x_psi"))
    return np.column_stack([
        np.cos(psi) * np.sin(theta) * np.cos(phi) + np.sin(psi) * np.sin(phi),
        np.sin(psi) * np.sin(theta) * np.cos(phi) - np.cos(psi) * np.sin(phi),
        np.cos(theta) * np.cos(phi)])


# -- flights with the embedded mock --------------------------------------------------------------

LATENCY = 'description = "a radio 150 ms late each way"\n[link]\nlatency_ms = 150.0\n'
#: the helix flights: every trajectory option of the helix, control options, our ids
HELIX = ["--traj", "helix", "--radius", "1.5", "--omega", "0.8", "--climb-rate", "0.2",
         "--yaw-rate", "0.2", "--duration", "4", "--speed", SPEED, "--takeoff-alt", "1.5",
         "--rate", "50", "--sysid", str(APP[0]), "--compid", str(APP[1]), "--schedule",
         "discrete", "--hover-thrust", "0.45", "--pin-cpus", "off", "--event-loop", "uvloop"]


@pytest.fixture(scope="module")
def helix(tmp_path_factory: pytest.TempPathFactory) -> Flown:
    """The helix over a radio 150 ms late each way, with the delay compensation."""
    base = tmp_path_factory.mktemp("helix")
    scenario = write(base / "latency.toml", LATENCY)
    return fly(base, [*HELIX, "--scenario", str(scenario), "-v", "--plot", "--summary",
                      str(base / "summary.json")], IMPORT_TIMES)


@pytest.fixture(scope="module")
def helix_nocomp(tmp_path_factory: pytest.TempPathFactory) -> Flown:
    """The same flight without the delay compensation."""
    base = tmp_path_factory.mktemp("helix-nocomp")
    scenario = write(base / "latency.toml", LATENCY)
    return fly(base, [*HELIX, "--scenario", str(scenario), "--verbose", "--no-plot",
                      "--no-delay-compensation"])


KEY_HEX = "5a" * 32


@pytest.fixture(scope="module")
def lissajous(tmp_path_factory: pytest.TempPathFactory) -> Flown:
    """A small, fast Lissajous on body rates without feed-forward, signed, default ids."""
    base = tmp_path_factory.mktemp("lissajous")
    key = write(base / "key", KEY_HEX)
    return fly(base,
               ["--traj", "lissajous", "--amplitude-x", "1", "--amplitude-y", "0.5",
                "--time-scale", "0.5", "--yaw-rate", "0.3", "--no-feedforward", "--setpoint",
                "rates", "--duration", "4", "--speed", SPEED, "--pin-cpus", "auto",
                "--event-loop", "asyncio", "--signing-key", str(key), "--signing-link-id", "9",
                "--no-plot"], IMPORT_TIMES)


def test_helix_options_shape_the_reference(helix: Flown) -> None:
    s = expect_ok(helix)
    assert s["config"]["trajectory"] == "helix"
    assert s["duration_s"] == pytest.approx(4.0, abs=0.1)
    x, y, z = (helix.col(f"ref_{k}", "track") for k in "xyz")
    vx, vy, vz = (helix.col(f"ref_v{k}", "track") for k in "xyz")
    # the circle through the reference: x^2 + y^2 + D x + E y + F = 0
    (d, e, f), *_ = np.linalg.lstsq(np.column_stack([x, y, np.ones_like(x)]), -(x**2 + y**2),
                                    rcond=None)
    cx, cy = -d / 2, -e / 2
    radius = math.sqrt(cx**2 + cy**2 - f)
    assert radius == pytest.approx(1.5, abs=0.005)  # --radius
    assert np.ptp(np.hypot(x - cx, y - cy)) < 0.005
    # the smooth start's clock reaches rate 1 after 3 s of the 4 s: the helix's own speeds
    assert np.max(np.hypot(vx, vy)) / radius == pytest.approx(0.8, rel=0.01)  # --omega
    assert np.max(vz) == pytest.approx(0.2, abs=0.002)  # --climb-rate
    # the heading turns at --yaw-rate while the helix turns at --omega, whatever the clock
    angle = np.unwrap(np.arctan2(y - cy, x - cx))
    psi = np.unwrap(helix.col("ref_psi", "track"))
    assert np.polyfit(angle, psi, 1)[0] == pytest.approx(0.2 / 0.8, abs=0.005)
    # --takeoff-alt: the track starts 1.5 m above the take-off point
    assert z[0] - helix.col("x_z")[0] == pytest.approx(1.5, abs=0.05)


def test_helix_control_options(helix: Flown, lissajous: Flown) -> None:
    s = expect_ok(helix)
    assert s["config"]["schedule"] == "discrete"
    assert s["config"]["hover_thrust"] == 0.45
    assert s["config"]["hover_thrust_source"] == "argument"
    free = helix.col("saturated", "track", "hold") == 0
    u1 = helix.col("u1", "track", "hold")[free]
    thrust = helix.col("sp_thrust", "track", "hold")[free]
    np.testing.assert_allclose(thrust, 0.45 * u1 / G, rtol=1e-4)  # thrust = T u1 / g
    # --rate 50: ODOMETRY asked at 20 ms, and the loop ran at that rate; the default is 100 Hz
    assert s["loop"]["rate_hz"] == 50
    assert (M.MAVLINK_MSG_ID_ODOMETRY, 20000.0) in message_intervals(helix.heard_from(APP))
    assert (M.MAVLINK_MSG_ID_ODOMETRY, 10000.0) in message_intervals(lissajous.heard_from((1, 191)))


def test_outputs_log_summary_plot_and_verbose(helix: Flown, helix_nocomp: Flown,
                                              lissajous: Flown) -> None:
    s = expect_ok(helix)
    assert json.loads((helix.base / "summary.json").read_text("utf-8")) == s  # --summary: the same JSON
    names = {p.name for p in helix.log.iterdir()}
    assert {"flight.csv", "flight.tlog", "summary.json", "mock.log", "mock"} <= names  # --log
    for name in ("tracking.png", "inputs.png"):  # --plot
        assert (helix.log / name).read_bytes()[:8] == PNG, name
    expect_ok(helix_nocomp)
    assert not list(helix_nocomp.log.glob("*.png"))  # --no-plot
    for flight in (helix, helix_nocomp):  # -v and --verbose: each phase as it starts
        for phase in ("takeoff", "track", "hold", "land"):
            assert re.search(rf"^offboard: {phase}\b", flight.proc.stderr, re.M), phase
    assert not re.search(r"^offboard: track\b", lissajous.proc.stderr, re.M)


def test_no_delay_compensation_lags_behind_latency(helix: Flown, helix_nocomp: Flown) -> None:
    """Over 300 ms of round trip the compensated helix keeps to centimetres; without the
    prediction the loop lags by most of a metre (rmse measured 0.08-0.09 m against
    0.7-1.4 m)."""
    on, off = expect_ok(helix), expect_ok(helix_nocomp)
    assert on["max_error_m"] < 0.4
    assert off["rmse_m"] > 3 * on["rmse_m"]


def test_sysid_and_compid_are_what_the_mock_hears(helix: Flown, lissajous: Flown) -> None:
    heard = helix.heard_from(APP)
    beats = [m for m in heard if m.get_type() == "HEARTBEAT"]
    assert beats and all(m.type == M.MAV_TYPE_ONBOARD_CONTROLLER for m in beats)
    assert sum(m.get_type() == "SET_ATTITUDE_TARGET" for m in heard) > 100
    assert not helix.heard_from((1, 191))
    assert any(m.get_type() == "HEARTBEAT" for m in lissajous.heard_from((1, 191)))  # default


def test_event_loop_reaches_the_app_and_the_embedded_mock(helix: Flown, lissajous: Flown) -> None:
    expect_ok(helix)
    assert imported(helix.proc.stderr, "uvloop") and imported(helix.mock_log, "uvloop")
    expect_ok(lissajous)
    assert not imported(lissajous.proc.stderr, "uvloop")
    assert not imported(lissajous.mock_log, "uvloop")


def test_pin_cpus(helix: Flown, lissajous: Flown) -> None:
    assert expect_ok(helix)["loop"]["cpus"] is None  # off
    cpus = expect_ok(lissajous)["loop"]["cpus"]  # auto
    if len(os.sched_getaffinity(0)) < 2:
        assert cpus is None
    else:
        assert cpus["app"] and cpus["mock"] and not set(cpus["app"]) & set(cpus["mock"])


def test_lissajous_options_shape_the_reference(lissajous: Flown) -> None:
    s = expect_ok(lissajous)
    assert s["config"]["trajectory"] == "lissajous"
    x, y, psi = (lissajous.col(k, "track") for k in ("ref_x", "ref_y", "ref_psi"))
    psi = np.unwrap(psi)
    tau = (psi - psi[0]) / 0.3  # --yaw-rate: the heading is the figure's clock
    assert np.ptp(tau) > 2.0
    # x = A sin(a k t), y = B sin(b k t) with a, b = 2, 3 and k = --time-scale
    np.testing.assert_allclose(x - x[0], 1.0 * np.sin(2 * 0.5 * tau), atol=0.005)
    np.testing.assert_allclose(y - y[0], 0.5 * np.sin(3 * 0.5 * tau), atol=0.005)


def test_lissajous_flies_body_rates_without_feedforward(helix: Flown, lissajous: Flown) -> None:
    s = expect_ok(lissajous)
    assert s["config"]["setpoint"] == "rates" and s["config"]["feedforward"] is False
    assert np.ptp(lissajous.col("ref_x", "track")) > 0.5
    for k in ("ref_vx", "ref_vy", "ref_vz", "ref_phi", "ref_theta", "ref_p", "ref_q", "ref_r"):
        assert not np.any(lissajous.col(k, "track")), k  # x, y, z and psi only
    masks = [m.type_mask for m in lissajous.heard_from((1, 191))
             if m.get_type() == "SET_ATTITUDE_TARGET"]
    assert masks.count(128) > 200  # body rates and thrust
    assert np.any(lissajous.col("sp_rate_x", "track")) and np.any(lissajous.col("sp_rate_z", "track"))
    attitude = {m.type_mask for m in helix.heard_from(APP) if m.get_type() == "SET_ATTITUDE_TARGET"}
    assert attitude == {7}  # the default: quaternion and thrust


def test_signing_key_and_link_id(lissajous: Flown) -> None:
    s = expect_ok(lissajous)
    assert s["signing"]["signed_accepted"] > 100 and s["signing"]["bad_signature"] == 0
    assert (lissajous.base / "key.timestamp").exists()  # the last timestamp, kept beside the key
    ours = lissajous.heard_from((1, 191))
    assert len(ours) > 100 and {signed_link_id(m) for m in ours} == {9}
    # the embedded mock signs with the same key from its first frame
    assert all(signed_link_id(m) is not None for m in lissajous.heard_from((1, 1)))


MOCK_PARAMS = "[autopilot]\nMPC_THR_HOVER = 0.6\n"
#: position resets of the estimate every 3 s of simulated time, whenever the flight is (the
#: take-off lasts 4 s: one falls in it)
RESETS = 'description = "an rtk estimate that resets its position every 3 s"\n[estimator]\n' \
         'preset = "rtk"\nevents = [\n' + ",\n".join(
             f'  {{ t_s = {t}.0, kind = "position_reset", delta_ned_m = [0.3, -0.2, 0.0] }}'
             for t in range(1, 240, 3)) + "\n]\n"


def world_inputs(base: Path) -> tuple[Path, Path]:
    return write(base / "mock.toml", MOCK_PARAMS), write(base / "resets.toml", RESETS)


#: the embedded mock's world in the hover flight (and in the standalone mock the seed test
#: compares it with): 30 % heavier, 3 m/s of wind from the west, MPC_THR_HOVER 0.6
WORLD = ["--mass-scale", "1.3", "--wind", "3,0,0"]


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Flown:
    base = tmp_path_factory.mktemp("world")
    params, resets = world_inputs(base)
    return fly(base, ["--traj", "hover", "--duration", "3", "--speed", SPEED, *WORLD,
                      "--mock-params", str(params), "--scenario", str(resets), "--seed", "5",
                      "--no-plot"])


@pytest.fixture(scope="module")
def lqr(tmp_path_factory: pytest.TempPathFactory) -> Flown:
    """The same heavier mock flown without the integrators, with the same hover thrust."""
    return fly(tmp_path_factory.mktemp("lqr"),
               ["--traj", "hover", "--duration", "3", "--speed", SPEED, "--mass-scale", "1.3",
                "--hover-thrust", "0.6", "--no-integral", "--max-error", "0.15", "--no-plot"])


def test_embedded_mock_world_options(world: Flown) -> None:
    s = expect_ok(world)
    # --speed max and the embedded mock's lockstep
    assert re.search(r"PX4 mock sysid 1 on .*, speed max lockstep$", world.mock_log, re.M)
    assert re.search(r"lockstep: \d+ lock points, \d+ answered, 0 lost", world.mock_log)
    # --mock-params: the app read the mock's own MPC_THR_HOVER
    assert s["config"]["hover_thrust"] == pytest.approx(0.6, abs=1e-6)
    assert s["config"]["hover_thrust_source"] == "MPC_THR_HOVER"
    # --mass-scale 1.3: the hover thrust the app measured is 1.3 times the file's 0.5
    assert s["hover_thrust_estimated"] == pytest.approx(0.65, rel=0.04)
    # --wind 3,0,0 (blowing east): the thrust leans west against the rotor drag
    east, north, _ = thrust_axis_enu(world, "track", "hold").mean(axis=0)
    assert east < -0.08 and abs(north) < 0.03
    # --scenario: the file's position resets (0.3 m north, 0.2 m west), followed by the app
    # (measured with a sample of the rtk estimate's noise on them, most in height)
    assert len(s["estimator_resets"]) >= 2
    for reset in s["estimator_resets"]:
        east, north, up = reset["jump_enu_m"]
        assert east == pytest.approx(-0.2, abs=0.06) and north == pytest.approx(0.3, abs=0.06)
        assert abs(up) < 0.15


def test_no_integral_sags_and_max_error_ends_the_flight(lqr: Flown, world: Flown) -> None:
    """30 % more mass than the hover thrust carries: the LQI integrates it away (the hover
    flight, with the same hover thrust, holds its height); the plain LQR sags until the error
    passes --max-error 0.15 and the flight ends there as tracking lost."""
    assert lqr.proc.returncode == 1, lqr.proc.stderr[-3000:]
    s = lqr.summary
    assert not s["ok"] and s["landed"]
    assert s["reason"].startswith("tracking lost") and "exceeds 0.15 m" in s["reason"]
    assert s["config"]["integral"] is False
    assert s["config"]["hover_thrust"] == 0.6 and s["config"]["hover_thrust_source"] == "argument"
    airborne = ("takeoff", "track", "hold")
    ez = lqr.col("x_z", *airborne) - lqr.col("ref_z", *airborne)
    ex = lqr.col("x_x", *airborne) - lqr.col("ref_x", *airborne)
    ey = lqr.col("x_y", *airborne) - lqr.col("ref_y", *airborne)
    # it ended once the error passed 0.15 m, an error below the reference
    assert math.hypot(ex[-1], ey[-1], ez[-1]) > 0.15
    assert ez[-1] < -0.12 and math.hypot(ex[-1], ey[-1]) < abs(ez[-1]) / 3
    lqi = expect_ok(world)
    assert lqi["config"]["integral"] is True
    assert lqi["ss_error"]["z"] < 0.06  # the integrator carries the weight


def test_a_reset_during_the_takeoff_moves_the_track_too(world: Flown) -> None:
    """docs/field.md: no step of an estimator reset reaches the LQI, also when the reset comes
    during the take-off and tracking starts after it (the track is moved as the take-off was)."""
    s = expect_ok(world)
    takeoff = world.col("t_s", "takeoff")
    track0 = world.col("t_s", "track")[0]
    assert any(takeoff[0] < r["t_s"] < track0 for r in s["estimator_resets"])
    end_of_takeoff = [world.col(f"ref_{k}", "takeoff")[-1] for k in "xyz"]
    start_of_track = [world.col(f"ref_{k}", "track")[0] for k in "xyz"]
    assert math.dist(end_of_takeoff, start_of_track) < 0.05  # measured: the jump, 0.36 m


# -- mock-autopilot as a process, with a test client ---------------------------------------------

START_LINE = "PX4 mock sysid"


class MockProcess:
    """A ``mock-autopilot`` process; its stderr is read as it comes (so a chatty one never
    blocks on the pipe)."""

    def __init__(self, proc: asyncio.subprocess.Process) -> None:
        self.proc = proc
        self.lines: list[str] = []
        self._started = asyncio.Event()
        self._reader = asyncio.create_task(self._read())

    async def _read(self) -> None:
        assert self.proc.stderr is not None
        async for raw in self.proc.stderr:
            line = raw.decode("utf-8", "replace").rstrip("\n")
            self.lines.append(line)
            if START_LINE in line:
                self._started.set()
        self._started.set()  # it ended (without a start line, if it never started)

    @property
    def text(self) -> str:
        return "\n".join(self.lines)

    async def started(self, timeout_s: float = 60.0) -> str:
        """The start line (``PX4 mock sysid N on URL (local port P, mode); ...``)."""
        async with asyncio.timeout(timeout_s):
            await self._started.wait()
        line = next((ln for ln in self.lines if START_LINE in ln), None)
        assert line is not None, f"the mock did not start: {self.text[-3000:]}"
        return line

    async def port(self) -> int:
        return int(re.findall(r"local port (\d+)", await self.started())[0])

    async def finished(self, timeout_s: float = 60.0) -> int:
        """Its exit code, once it has ended by itself (--duration)."""
        async with asyncio.timeout(timeout_s):
            code = await self.proc.wait()
            await self._reader
        return code

    async def stop(self) -> int:
        """SIGTERM, and its exit code."""
        if self.proc.returncode is None:
            self.proc.terminate()
        return await self.finished(30.0)

    def stopped_at_sim_s(self) -> float:
        return float(re.findall(r"stopped at sim ([\d.]+) s", self.text)[-1])


@contextlib.asynccontextmanager
async def mock_process(*args: str, env: dict[str, str] | None = None
                       ) -> AsyncIterator[MockProcess]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "mock_autopilot", *args, stdin=asyncio.subprocess.DEVNULL,
        stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE, env=_env(env))
    mock = MockProcess(proc)
    try:
        yield mock
    finally:
        if proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            await proc.wait()
        with contextlib.suppress(asyncio.CancelledError):
            mock._reader.cancel()
            await mock._reader


async def connect_client(port: int) -> Client:
    """A test client that sends to a mock listening on 127.0.0.1:port (mock_client.Client, whose
    own constructor listens)."""
    ep = await open_endpoint(f"udpout:127.0.0.1:{port}", source_system=245,
                             source_component=190)
    client = Client(ep)
    client._task = asyncio.create_task(client._reader())
    return client


GCS_HEARTBEAT = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                            M.MAV_STATE_ACTIVE, 3)


@dataclass
class Heard:
    """What a mock printed and what its client received."""

    start: str
    code: int | None
    stderr: str
    client: Client
    extra: dict[str, Any] = field(default_factory=dict)

    def history(self, kind: str) -> list[Any]:
        return [m for m in self.client.history.get(kind, []) if m.get_srcComponent() == 1]


KEEP = ("ODOMETRY", "HIGHRES_IMU", "GLOBAL_POSITION_INT", "HEARTBEAT", "LOCAL_POSITION_NED",
        "ATTITUDE", "ATTITUDE_TARGET")


async def passive(*args: str, env: dict[str, str] | None = None) -> Heard:
    """A mock sending to a client that only listens, until it ends by itself (--duration)."""
    client = await Client.listen()
    client.keep = set(KEEP)
    try:
        async with mock_process("--udp", str(client.port), *args, env=env) as mock:
            start = await mock.started()
            code = await mock.finished()
    finally:
        await client.close()
    return Heard(start, code, mock.text, client)


async def timesync_bursts(client: Client, bursts: int, size: int = 8,
                          every_s: float = 0.5) -> list[list[float]]:
    """Bursts of TIMESYNC requests sent at once; per burst, the round trip of each answer on the
    autopilot's clock: its time when it answered (tc1) less the newest time stamp the client had
    from it when the burst went (so the round trip includes the way down)."""
    sent: dict[int, tuple[int, int]] = {}  # ts1 -> (burst, the client's newest stamp, ns)
    answers: dict[int, list[float]] = {}

    def on_reply(m: Any) -> None:
        if m.get_type() == "TIMESYNC" and m.tc1 != 0 and m.ts1 in sent:
            burst, stamp_ns = sent.pop(m.ts1)
            answers.setdefault(burst, []).append((m.tc1 - stamp_ns) * 1e-9)

    client.hooks.append(on_reply)
    try:
        for b in range(bursts):
            stamp_ns = client.sim_ms * 1_000_000
            for k in range(size):
                sent[stamp_ns + k] = (b, stamp_ns)
                client.send(M.MAVLink_timesync_message(0, stamp_ns + k))
            await client.wait_sim(every_s)
        await client.wait_sim(1.0)  # the last answers on their way
    finally:
        client.hooks.remove(on_reply)
    return [answers[b] for b in sorted(answers)]


async def connect_lint_run() -> Heard:
    """-i 4 listening (--connect udpin, port 0) with --lint: a client sends to it, then sends a
    thrust PX4 would take but that is out of [0, 1]."""
    async with mock_process("--connect", "udpin:127.0.0.1:0", "-i", "4", "--lint",
                            "--speed", "5") as mock:
        start = await mock.started()
        client = await connect_client(await mock.port())
        try:
            client.send(GCS_HEARTBEAT)
            beat = await client.heartbeat(timeout_s=30)
            client.send(M.MAVLink_set_attitude_target_message(0, 5, 1, 0b111, [1.0, 0, 0, 0],
                                                              0.0, 0.0, 0.0, 1.5))
            said = await client.wait_type("STATUSTEXT", lambda m: "lint" in m.text, timeout_s=30)
            code = await mock.stop()
        finally:
            await client.close()
    return Heard(start, code, mock.text, client, {"beat": beat, "lint": said.text})


async def streams_on_contact_run() -> Heard:
    """--streams-on-contact: silent (but for its heartbeat) until the client speaks; then the
    TIMESYNC bursts of a link with no impairment (the latency test's reference)."""
    client = await Client.listen()
    client.keep = set(KEEP)
    try:
        async with mock_process("--udp", str(client.port), "--streams-on-contact", "--speed",
                                "2") as mock:
            start = await mock.started()
            for _ in range(3):  # 2 s of simulated time or more
                await client.heartbeat(timeout_s=30)
            before = dict(client.counts)
            client.send(M.MAVLink_timesync_message(0, 1))  # the contact, and its time
            contact = await client.wait_type("TIMESYNC", lambda m: m.tc1 != 0 and m.ts1 == 1,
                                             timeout_s=30)
            first = await client.wait_type("ODOMETRY", timeout_s=30)
            bursts = await timesync_bursts(client, 6)
            code = await mock.stop()
    finally:
        await client.close()
    return Heard(start, code, mock.text, client,
                 {"before": before, "contact_s": contact.tc1 * 1e-9, "first_odometry": first,
                  "bursts": bursts})


async def link_run() -> Heard:
    """--udp for the onboard link and --link for a second one in the SITL GCS link's mode;
    the truth estimate (the default) with --sensor-noise."""
    onboard, gcs = await Client.listen(), await Client.listen()
    for c in (onboard, gcs):
        c.keep = {"LOCAL_POSITION_NED", "HEARTBEAT", "HIGHRES_IMU"}
    try:
        async with mock_process("--udp", str(onboard.port), "--link",
                                f"udpout:127.0.0.1:{gcs.port}=gcs", "--sensor-noise",
                                "--speed", "10", "--duration", "3") as mock:
            start = await mock.started()
            code = await mock.finished()
    finally:
        await onboard.close()
        await gcs.close()
    return Heard(start, code, mock.text, onboard, {"gcs": gcs})


async def impaired_run(*args: str) -> Heard:
    """A radio with the given --link-* flags: what arrives (ATTITUDE, stamped every 10 ms)
    and the round trips of bursts of TIMESYNC requests."""
    client = await Client.listen()
    client.keep = {"ATTITUDE", "HEARTBEAT"}
    try:
        async with mock_process("--udp", str(client.port), "--speed", "2", *args) as mock:
            start = await mock.started()
            await client.heartbeat(timeout_s=30)
            bursts = await timesync_bursts(client, 16)
            code = await mock.stop()
    finally:
        await client.close()
    return Heard(start, code, mock.text, client, {"bursts": bursts})


async def hold_run(*args: str) -> Heard:
    """Arm, NAV_TAKEOFF, and 4 s of the mock's own position hold (PX4's AUTO.LOITER)."""
    client = await Client.listen()
    client.keep = set(KEEP)
    try:
        async with mock_process("--udp", str(client.port), "--speed", "5", *args) as mock:
            start = await mock.started()
            await client.heartbeat(timeout_s=30)
            client.send(GCS_HEARTBEAT)
            assert await client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0,
                                        timeout_s=30) == M.MAV_RESULT_ACCEPTED
            assert await client.command(M.MAV_CMD_NAV_TAKEOFF,
                                        timeout_s=30) == M.MAV_RESULT_ACCEPTED
            await client.heartbeat(lambda m: m.custom_mode == TAKEOFF, timeout_s=30)
            await client.heartbeat(lambda m: m.custom_mode == HOLD, timeout_s=60)
            await client.wait_sim(3.0)  # settled
            client.history.clear()
            await client.wait_sim(4.0)
            held = {k: list(v) for k, v in client.history.items()}
            code = await mock.stop()
    finally:
        await client.close()
    return Heard(start, code, mock.text, client, {"held": held})


@dataclass
class MockRuns:
    base: Path
    results: dict[str, Heard | BaseException]

    def __getitem__(self, name: str) -> Heard:
        result = self.results[name]
        if isinstance(result, BaseException):
            raise result
        assert result.code == 0, f"{name}: exit {result.code}: {result.stderr[-3000:]}"
        return result


@pytest.fixture(scope="module")
def mocks(tmp_path_factory: pytest.TempPathFactory) -> MockRuns:
    """Every standalone mock-autopilot run of this file, a few at a time."""
    base = tmp_path_factory.mktemp("mocks")
    params, resets = world_inputs(base)
    key = write(base / "key", KEY_HEX)
    gps = ["--estimator", "gps", "--duration", "2", "--speed", "10"]
    world = [*WORLD, "--params", str(params), "--scenario", str(resets), "--speed", "10",
             "--duration", "1"]
    runs: dict[str, Callable[[], Awaitable[Heard]]] = {
        "seed 11": lambda: passive("--seed", "11", "--sensor-noise", *gps, env=IMPORT_TIMES),
        "seed 11 again": lambda: passive("--seed", "11", "--sensor-noise", *gps),
        "seed 12": lambda: passive("--seed", "12", "--sensor-noise", *gps),
        "seed 11 no sensor noise": lambda: passive("--seed", "11", *gps),
        "identity": lambda: passive("--sysid", "42", "--home", "10,20,100", "--log",
                                    str(base / "log"), "--event-loop", "uvloop",
                                    "--signing-key", str(key), "--duration", "2", "--speed",
                                    "10", env=IMPORT_TIMES),
        "ekf-reset": lambda: passive("--scenario", "ekf-reset", "--speed", "20", "--duration",
                                     "22"),
        "world seed 5": lambda: passive("--seed", "5", *world),
        "world seed 6": lambda: passive("--seed", "6", *world),
        "connect": connect_lint_run,
        "contact": streams_on_contact_run,
        "link": link_run,
        "lossy": lambda: impaired_run("--seed", "3", "--link-loss", "0.25", "--link-duplicate",
                                      "0.2", "--link-reorder", "0.2"),
        "late": lambda: impaired_run("--seed", "3", "--link-loss", "0.2", "--link-burst-ms",
                                     "300", "--link-latency-ms", "150", "--link-jitter-ms",
                                     "80"),
        "calm": lambda: hold_run("--seed", "1"),
        "windy and heavy": lambda: hold_run("--seed", "1", "--wind", "4,0,0", "--mass-scale",
                                            "1.4"),
        "turbulent": lambda: hold_run("--seed", "1", "--turbulence", "severe"),
    }

    async def all_runs() -> dict[str, Heard | BaseException]:
        # as many at once as there are cores: each free-running mock needs its share of one
        # to keep its speed, and its client the rest (16 at once lost messages and heartbeats
        # on a loaded 2-core machine)
        gate = asyncio.Semaphore(max(2, os.cpu_count() or 2))

        async def one(run: Callable[[], Awaitable[Heard]]) -> Heard:
            async with gate:
                return await run()

        done = await asyncio.gather(*(one(r) for r in runs.values()), return_exceptions=True)
        return dict(zip(runs, done, strict=True))

    return MockRuns(base, asyncio.run(all_runs()))


def stamped(h: Heard, kind: str, *fields: str) -> dict[int, tuple[float, ...]]:
    """time stamp -> fields, of the messages of one kind a client kept."""
    return {(m.time_usec if kind in ("ODOMETRY", "HIGHRES_IMU") else m.time_boot_ms):
            tuple(getattr(m, f) for f in fields) for m in h.history(kind)}


def same_at_common_stamps(a: dict[int, Any], b: dict[int, Any]) -> list[bool]:
    common = sorted(a.keys() & b.keys())
    assert len(common) >= 10, (len(a), len(b), len(common))
    return [a[k] == b[k] for k in common]


POS = ("x", "y", "z")
GYRO = ("xgyro", "ygyro", "zgyro")


def test_mock_seed_estimator_and_sensor_noise(mocks: MockRuns) -> None:
    a, again, other = mocks["seed 11"], mocks["seed 11 again"], mocks["seed 12"]
    quiet, truth = mocks["seed 11 no sensor noise"], mocks["identity"]
    assert re.search(r"on udpout:127\.0\.0\.1:\d+ \(local port \d+, onboard\)", a.start)  # --udp
    # --seed: the same seed, the same estimate and IMU at every time stamp; another, another
    for kind, fields in (("ODOMETRY", POS), ("HIGHRES_IMU", GYRO)):
        assert all(same_at_common_stamps(stamped(a, kind, *fields), stamped(again, kind, *fields)))
        assert not any(same_at_common_stamps(stamped(a, kind, *fields),
                                             stamped(other, kind, *fields))), kind
    # --estimator gps: the estimate of a vehicle at rest wanders; the truth (default) does not
    assert np.ptp([m.x for m in quiet.history("ODOMETRY")]) > 0.005
    assert np.ptp([m.x for m in truth.history("ODOMETRY")]) == 0.0
    # --sensor-noise: noise on the IMU from a stream of its own (the estimate is the same)
    assert all(same_at_common_stamps(stamped(a, "ODOMETRY", *POS),
                                     stamped(quiet, "ODOMETRY", *POS)))
    assert not any(same_at_common_stamps(stamped(a, "HIGHRES_IMU", *GYRO),
                                         stamped(quiet, "HIGHRES_IMU", *GYRO)))
    noisy_truth = mocks["link"]  # on the truth estimate, whose gyro is otherwise exact
    assert np.std([m.xgyro for m in noisy_truth.history("HIGHRES_IMU")]) > 1e-3
    assert np.std([m.xgyro for m in truth.history("HIGHRES_IMU")]) == 0.0


def test_mock_identity_home_log_and_signing(mocks: MockRuns) -> None:
    h = mocks["identity"]
    assert re.search(r"PX4 mock sysid 42 on .*, speed 10x$", h.start)  # --sysid, --speed
    beats = h.history("HEARTBEAT")
    assert beats and {m.get_srcSystem() for m in beats} == {42}
    # --home 10,20,100: the vehicle on the ground there (degE7, mm)
    gpi = h.history("GLOBAL_POSITION_INT")[-1]
    assert gpi.lat == pytest.approx(10e7, abs=20) and gpi.lon == pytest.approx(20e7, abs=20)
    assert gpi.alt == pytest.approx(100_000, abs=50)
    # --signing-key: every frame signed
    assert all(signed_link_id(m) is not None for m in beats + h.history("ODOMETRY"))
    # --log: the tlog, with what the mock sent
    (tlog,) = (mocks.base / "log").glob("mock-autopilot-*.tlog")
    assert {m.get_srcSystem() for m in read_tlog(tlog) if m.get_type() == "HEARTBEAT"} == {42}
    # --event-loop uvloop (asyncio's own by default)
    assert imported(h.stderr, "uvloop") and not imported(mocks["seed 11"].stderr, "uvloop")
    # --duration 2: it stopped by itself after 2 s of simulated time, exit 0
    assert h.code == 0 and 2.0 <= float(re.findall(r"stopped at sim ([\d.]+) s", h.stderr)[-1]) < 2.5


def test_mock_scenario_resets_the_estimate(mocks: MockRuns) -> None:
    """ekf-reset: the position estimate jumps by (0.8, -0.5, 0.2) m NED at 20 s; reset_counter
    is EKF2's sum, posNE and posD each count one."""
    odo = mocks["ekf-reset"].history("ODOMETRY")
    before = [m for m in odo if m.time_usec < 20_000_000]
    after = [m for m in odo if m.time_usec >= 20_100_000]
    assert before and after
    assert {m.reset_counter for m in before} == {0} and {m.reset_counter for m in after} == {2}
    jump = np.subtract([after[0].x, after[0].y, after[0].z], [before[-1].x, before[-1].y,
                                                              before[-1].z])
    assert jump == pytest.approx([0.8, -0.5, 0.2], abs=0.05)


def test_seed_sets_the_embedded_mocks_world(world: Flown, mocks: MockRuns) -> None:
    """The embedded mock's estimate on the ground, before the app arms, is a function of
    --seed: the same as mock-autopilot's with that seed in that world, unlike the next seed's.
    (Lockstepped, its clock stood at 0 until the app's first setpoint: the estimate up to the
    arming, at the stamps both sent, is the comparison.)"""
    arming = next(i for i, m in enumerate(world.mock_tlog)
                  if (m.get_srcSystem(), m.get_srcComponent()) == (1, 191)
                  and m.get_type() == "COMMAND_LONG"
                  and m.command == M.MAV_CMD_COMPONENT_ARM_DISARM)
    embedded = {m.time_usec: (m.x, m.y, m.z) for m in world.mock_tlog[:arming]
                if m.get_type() == "ODOMETRY"}
    assert all(same_at_common_stamps(embedded, stamped(mocks["world seed 5"], "ODOMETRY", *POS)))
    assert not any(same_at_common_stamps(embedded,
                                         stamped(mocks["world seed 6"], "ODOMETRY", *POS)))


def test_mock_connect_instance_and_lint(mocks: MockRuns) -> None:
    h = mocks["connect"]
    assert re.search(r"PX4 mock sysid 5 on udpin:127\.0\.0\.1:0 \(local port \d+", h.start)
    assert h.extra["beat"].get_srcSystem() == 5  # -i 4: MAV_SYS_ID 1 + 4
    assert "thrust 1.50 outside" in h.extra["lint"]  # --lint, said in STATUSTEXT
    assert re.search(r"^mock-autopilot: lint: thrust_range: 1 message", h.stderr, re.M)


def test_mock_instance_offsets_the_sitl_ports() -> None:
    parser = mock_cli.build_parser()
    for argv in (["--instance", "2"], ["-i", "2"]):
        cfg = mock_cli.build_config(parser.parse_args(argv), parser)
        assert (cfg.link, cfg.link_local_port, cfg.sysid) == ("udpout:127.0.0.1:14542", 14582, 3)
        (gcs,) = cfg.extra_links
        assert (gcs.url, gcs.mode, gcs.local_port) == ("udpout:127.0.0.1:14550", "gcs", 18572)
    default = mock_cli.build_config(parser.parse_args([]), parser)
    assert (default.link, default.link_local_port) == ("udpout:127.0.0.1:14540", 14580)


def test_mock_streams_on_contact(mocks: MockRuns) -> None:
    h = mocks["contact"]
    assert "HEARTBEAT" in h.extra["before"]
    assert set(h.extra["before"]) <= {"HEARTBEAT", "MISSION_CURRENT", "STATUSTEXT"}
    first = h.extra["first_odometry"].time_usec * 1e-6
    assert h.extra["contact_s"] >= 2.0  # three heartbeats went by without a stream
    # the streams start at the contact, at the world's time when it was handled; the TIMESYNC
    # is stamped with its arrival on the paced clock, ahead of that by at most the batch it
    # waited for (runner._clock_now)
    batch_s = MAX_BATCH_STEPS * STEP_S
    assert -batch_s - 1e-3 < first - h.extra["contact_s"] < 0.5


def rate_hz(messages: list[Any]) -> float:
    t = np.array([m.time_boot_ms for m in messages]) * 1e-3
    return (len(t) - 1) / (t[-1] - t[0])


def test_mock_link_adds_a_link_with_its_mode(mocks: MockRuns) -> None:
    h = mocks["link"]
    assert re.search(r"; udpout:127\.0\.0\.1:\d+ \(local port \d+, gcs\)", h.start)
    gcs = Heard(h.start, h.code, h.stderr, h.extra["gcs"])
    assert gcs.history("HEARTBEAT")
    # PX4's onboard link streams LOCAL_POSITION_NED at 30 Hz, SITL's GCS link at 50 Hz
    assert rate_hz(h.history("LOCAL_POSITION_NED")) == pytest.approx(30.0, rel=0.05)
    assert rate_hz(gcs.history("LOCAL_POSITION_NED")) == pytest.approx(50.0, rel=0.05)


def arrivals(h: Heard) -> dict[str, float]:
    """ATTITUDE (one every 10 ms of the autopilot's time) as it arrived: the share lost, the
    mean length of a run of losses, the share of duplicates and of late (overtaken) ones."""
    stamps = [m.time_boot_ms for m in h.history("ATTITUDE")]
    seen: set[int] = set()
    dup = late = 0
    newest = -1
    for t in stamps:
        if t in seen:
            dup += 1
        elif t < newest:
            late += 1
        seen.add(t)
        newest = max(newest, t)
    grid = sorted(seen)
    gaps = np.round(np.diff(grid) / 10.0).astype(int) - 1  # lost between two that arrived
    lost = int(gaps.sum())
    return {"loss": lost / (lost + len(grid)), "run": lost / max(1, int(np.sum(gaps > 0))),
            "duplicate": dup / len(seen), "late": late / len(seen)}


def test_mock_link_loss_duplicate_reorder(mocks: MockRuns) -> None:
    lossy = arrivals(mocks["lossy"])
    assert lossy["loss"] == pytest.approx(0.25, abs=0.05)  # --link-loss
    assert lossy["run"] < 2.0  # independent losses (no --link-burst-ms)
    assert lossy["duplicate"] == pytest.approx(0.2, abs=0.05)  # --link-duplicate
    assert lossy["late"] > 0.05  # --link-reorder: held back, overtaken
    late = arrivals(mocks["late"])  # the same loss in bursts, no duplicate or reordering
    assert late["duplicate"] == 0 and late["late"] == 0


def test_mock_link_bursts_latency_jitter(mocks: MockRuns) -> None:
    late, clean = mocks["late"], mocks["contact"]
    a = arrivals(late)
    assert 0.05 < a["loss"] < 0.6 and a["run"] > 5.0  # --link-burst-ms 300: runs of losses
    # --link-latency-ms 150 each way: round trips of 300 ms and more, against a few ms
    rt_late = np.concatenate(late.extra["bursts"])
    rt_clean = np.concatenate(clean.extra["bursts"])
    assert np.median(rt_late) > 0.25 and np.median(rt_clean) < 0.1
    # --link-jitter-ms 80: requests sent together are answered apart (measured 60-90 ms);
    # without, together (0, or the test process's own delay: 15 ms once on a busy machine)
    spread = [max(b) - min(b) for b in late.extra["bursts"] if len(b) > 1]
    assert len(spread) >= 2 and max(spread) > 0.05
    assert max(max(b) - min(b) for b in clean.extra["bursts"]) < 0.03


def hold_stats(h: Heard) -> dict[str, float]:
    held = h.extra["held"]
    att = [m for m in held["ATTITUDE"] if m.get_srcComponent() == 1]
    roll, pitch, yaw = (np.array([getattr(m, k) for m in att]) for k in ("roll", "pitch", "yaw"))
    # the thrust's direction (up the body z axis) in NED
    east = -(np.sin(yaw) * np.sin(pitch) * np.cos(roll) - np.cos(yaw) * np.sin(roll))
    north = -(np.cos(yaw) * np.sin(pitch) * np.cos(roll) + np.sin(yaw) * np.sin(roll))
    lpn = [m for m in held["LOCAL_POSITION_NED"] if m.get_srcComponent() == 1]
    return {"east": float(np.mean(east)), "north": float(np.mean(north)),
            "thrust": float(np.mean([m.thrust for m in held["ATTITUDE_TARGET"]])),
            "speed_std": float(np.hypot(np.std([m.vx for m in lpn]), np.std([m.vy for m in lpn])))}


def test_mock_wind_and_mass_scale_in_hold(mocks: MockRuns) -> None:
    calm, windy = hold_stats(mocks["calm"]), hold_stats(mocks["windy and heavy"])
    assert abs(calm["east"]) < 0.02 and abs(calm["north"]) < 0.02
    assert windy["east"] < -0.1 and abs(windy["north"]) < 0.03  # --wind 4,0,0: leans west
    assert windy["thrust"] / calm["thrust"] == pytest.approx(1.4, rel=0.06)  # --mass-scale 1.4


def test_mock_turbulence_in_hold(mocks: MockRuns) -> None:
    calm, rough = hold_stats(mocks["calm"]), hold_stats(mocks["turbulent"])
    assert rough["speed_std"] > 0.05 and rough["speed_std"] > 5 * calm["speed_std"]


# -- offboard against a mock-autopilot started on its own ----------------------------------------


class BesideMock:
    """``mock-autopilot args`` as a process of its own beside a flight (the flights run
    synchronously); stderr is read up to its start line, the rest when it stops."""

    def __init__(self, args: list[str], cwd: Path) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "mock_autopilot", *args],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, cwd=cwd, env=_env())
        self.err = b""

    def start_line(self, timeout_s: float = 60.0) -> str:
        assert self.proc.stderr is not None
        fd = self.proc.stderr.fileno()
        with selectors.DefaultSelector() as sel:
            sel.register(fd, selectors.EVENT_READ)
            while not re.search(rb"PX4 mock sysid[^\n]*\n", self.err):
                assert sel.select(timeout_s), f"no start line: {self.err.decode()[-2000:]}"
                chunk = os.read(fd, 65536)
                assert chunk, f"the mock ended: {self.err.decode()[-2000:]}"
                self.err += chunk
        return next(ln for ln in self.err.decode().splitlines() if START_LINE in ln)

    def port(self) -> int:
        return int(re.findall(r"local port (\d+)", self.start_line())[0])

    def stop(self) -> str:
        """SIGTERM; all it printed."""
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            _, rest = self.proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, rest = self.proc.communicate()
        self.err += rest or b""
        return self.err.decode("utf-8", "replace")


@contextlib.contextmanager
def beside(args: list[str], cwd: Path) -> Iterator[BesideMock]:
    mock = BesideMock(args, cwd)
    try:
        yield mock
    finally:
        mock.stop()


def free_udp_port() -> int:
    """A UDP port the OS gives out now, for a program that must be told the port it listens
    on (offboard --udp PORT)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("0.0.0.0", 0))
        return int(s.getsockname()[1])


@dataclass
class Beside:
    flight: Flown
    mock_start: str
    mock_err: str
    port: int


@pytest.fixture(scope="module")
def connected(tmp_path_factory: pytest.TempPathFactory) -> Beside:
    """offboard --connect udpout:... --dedicated-link to a mock listening on port 0, flying
    the line on PX4's position controller."""
    base = tmp_path_factory.mktemp("connected")
    params = write(base / "mock.toml", "[autopilot]\nMPC_THR_HOVER = 0.55\n")
    with beside(["--connect", "udpin:127.0.0.1:0", *BESIDE, "--log",
                 str(base / "mock"), "--params", str(params)], base) as mock:
        start = mock.start_line()
        port = mock.port()
        flight = fly(base, ["--connect", f"udpout:127.0.0.1:{port}", "--dedicated-link",
                            "--traj", "line", "--line-speed", "2", "--setpoint", "position",
                            "--duration", "3.5", "--no-plot"])
        err = mock.stop()
    return Beside(flight, start, err, port)


VEHICLE_06 = """source = "a 0.6 kg vehicle"
[vehicle]
mass_kg = 0.6
arm_m = 0.25
inertia_kg_m2 = [3.8278e-3, 3.8278e-3, 7.6566e-3]
rotor_inertia_kg_m2 = 2.8385e-5
thrust_coeff_n_s2 = 2.9842e-5
torque_coeff_n_m_s2 = 3.2320e-7
trans_drag_n_s_m = [5.567e-4, 5.567e-4, 6.354e-4]
rot_drag_n_m_s = [5.567e-4, 5.567e-4, 6.354e-4]
rotor_force_max_n = 2.38383
gravity_m_s2 = 9.81
motor_time_constant_s = 0.0
[inner_loop]
attitude_p_1_s = [6.5, 6.5, 2.8]
rate_bandwidth_rad_s = [25.0, 25.0, 10.0]
[thrust]
hover_thrust_norm = 0.62
"""
#: 0.6 kg on the default rotors (2 x 0.486 kg of thrust): hover at 0.6 / 0.972
HOVER_06 = 0.6 / (2 * 0.486)


@pytest.fixture(scope="module")
def shared(tmp_path_factory: pytest.TempPathFactory) -> Beside:
    """offboard --udp PORT (a shared link) with mock-autopilot --udp PORT sending to it, both
    on the 0.6 kg vehicle file."""
    base = tmp_path_factory.mktemp("shared")
    vehicle = write(base / "v06.toml", VEHICLE_06)
    port = free_udp_port()
    with beside(["--udp", str(port), *BESIDE, "--vehicle", str(vehicle)], base) as mock:
        start = mock.start_line()
        flight = fly(base, ["--udp", str(port), "--traj", "hover", "--duration", "3",
                            "--vehicle", str(vehicle), "--no-plot"])
        err = mock.stop()
    return Beside(flight, start, err, port)


def test_connect_udpout_to_a_separate_mock_on_a_dedicated_link(connected: Beside) -> None:
    s = expect_ok(connected.flight)
    assert re.search(r"on udpin:127\.0\.0\.1:0 \(local port \d+", connected.mock_start)
    rx = int(re.findall(r"rx (\d+) tx", connected.mock_err)[-1])
    assert rx > 500  # what the app sent to it
    # --params: the app read the mock's MPC_THR_HOVER
    assert s["config"]["hover_thrust"] == pytest.approx(0.55, abs=1e-6)
    assert s["config"]["hover_thrust_source"] == "MPC_THR_HOVER"
    # --dedicated-link: ODOMETRY at --rate (100 Hz) and the autopilot's attitude target at
    # 50 Hz asked for, the streams trimmed, and all given back at the end (30 Hz ODOMETRY)
    (tlog,) = (connected.flight.base / "mock").glob("*.tlog")
    asked = message_intervals([m for m in read_tlog(tlog)
                               if (m.get_srcSystem(), m.get_srcComponent()) == (1, 191)])
    assert (M.MAVLINK_MSG_ID_ODOMETRY, 10000.0) in asked
    assert (M.MAVLINK_MSG_ID_ATTITUDE_TARGET, 20000.0) in asked
    assert (M.MAVLINK_MSG_ID_HIGHRES_IMU, -1.0) in asked
    assert any(k == M.MAVLINK_MSG_ID_ODOMETRY and abs(v - 1e6 / 30) < 1 for k, v in asked)
    assert s["streams_not_restored"] == [] and s["loop"]["rate_hz"] == 100


def test_udp_listens_for_a_separate_mock_on_a_shared_link(shared: Beside) -> None:
    s = expect_ok(shared.flight)
    assert f"udpout:127.0.0.1:{shared.port} " in shared.mock_start  # it sent to our --udp
    # a shared link: no stream changed, the estimate flown at the rate PX4 streams it
    ours = [m for m in read_tlog(shared.flight.log / "flight.tlog")
            if (m.get_srcSystem(), m.get_srcComponent()) == (1, 191)]
    assert ours and not message_intervals(ours)
    assert s["loop"]["rate_hz"] == pytest.approx(30.0, rel=0.1)
    # offboard --vehicle: the controller's file, and its identified hover thrust
    assert s["config"]["vehicle"] == "a 0.6 kg vehicle"
    assert s["config"]["hover_thrust"] == 0.62
    assert s["config"]["hover_thrust_source"] == "vehicle file"
    # mock-autopilot --vehicle: the plant is that heavier vehicle (the default hovers at 0.5)
    assert s["hover_thrust_estimated"] == pytest.approx(HOVER_06, rel=0.04)


def test_line_speed_and_position_setpoints(connected: Beside) -> None:
    f = connected.flight
    s = expect_ok(f)
    assert s["config"]["trajectory"] == "line" and s["config"]["setpoint"] == "position"
    speed = np.hypot(f.col("ref_vx", "track"), f.col("ref_vy", "track"))
    assert np.max(speed) == pytest.approx(2.0, rel=0.005)  # --line-speed
    (tlog,) = (f.base / "mock").glob("*.tlog")
    kinds = [m.get_type() for m in read_tlog(tlog)
             if (m.get_srcSystem(), m.get_srcComponent()) == (1, 191)]
    assert kinds.count("SET_POSITION_TARGET_LOCAL_NED") > 200
    assert kinds.count("SET_ATTITUDE_TARGET") < kinds.count("SET_POSITION_TARGET_LOCAL_NED") / 10


def _relay(master: int, sock: socket.socket, stop: int, moved: list[int]) -> None:
    """Bytes between a pty's master side and a UDP socket, until stop is readable."""
    import select
    while True:
        ready, _, _ = select.select([master, sock, stop], [], [])
        if stop in ready:
            return
        if master in ready:
            with contextlib.suppress(OSError):
                data = os.read(master, 65536)
                sock.send(data)
                moved[0] += len(data)
        if sock in ready:
            with contextlib.suppress(OSError):  # BlockingIOError: nobody reads the line
                data = sock.recv(65536)
                os.write(master, data)
                moved[1] += len(data)


def test_connect_serial_with_baud_and_check(tmp_path: Path) -> None:
    """--connect /dev/pts/N --baud 115200 --check: a pseudo-terminal stands for the serial
    port, its other side relayed to a mock listening on UDP; the app sets the line to 115200
    baud, runs the pre-flight check, prints the table and arms nothing."""
    import threading
    master, slave = os.openpty()
    tty.setraw(slave)  # no echo before the app sets the line up
    os.set_blocking(master, False)  # once the app has gone, what the mock sends is dropped
    stop_r, stop_w = os.pipe()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    moved = [0, 0]
    try:
        with beside(["--connect", "udpin:127.0.0.1:0", *BESIDE], tmp_path) as mock:
            sock.connect(("127.0.0.1", mock.port()))
            relay = threading.Thread(target=_relay, args=(master, sock, stop_r, moved),
                                     daemon=True)
            relay.start()
            try:
                proc = run("offboard", ["--connect", os.ttyname(slave), "--baud", "115200",
                                        "--check", "--traj", "hover", "--log",
                                        str(tmp_path / "log")], tmp_path)
                speeds = termios.tcgetattr(slave)[4:6]
            finally:
                os.write(stop_w, b"x")
                relay.join(timeout=30)
    finally:
        sock.close()
        for fd in (master, slave, stop_r, stop_w):
            os.close(fd)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert speeds == [termios.B115200, termios.B115200]  # --baud (the default is 57600)
    assert "pre-flight check passed; nothing was armed" in proc.stdout  # --check
    assert "| tilt |" in proc.stdout
    assert moved[0] > 0 and moved[1] > 0
    sent = [m.command for m in read_tlog(tmp_path / "log" / "flight.tlog")
            if m.get_type() == "COMMAND_LONG" and m.get_srcComponent() == 191]
    assert M.MAV_CMD_COMPONENT_ARM_DISARM not in sent


# -- the subcommands -----------------------------------------------------------------------------


def test_compare_options(tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    proc = run("offboard", ["compare", "--traj", "hover", "--scenario", "gusty", "--controllers",
                            "lqi", "--duration", "2", "--speed", SPEED, "--seed", "5", "--out",
                            str(out), "--no-plot"], tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = json.loads((out / "compare.json").read_text("utf-8"))
    assert (data["traj"], data["scenario"], data["seed"], data["duration_s"]) == (
        "hover", "gusty", 5, 2.0)
    assert set(data["controllers"]) == {"lqi"} and data["controllers"]["lqi"]["ok"]
    command = data["commands"]["lqi"]
    for part in ("--traj hover", "--scenario gusty", "--seed 5", f"--speed {SPEED}",
                 "--duration 2"):
        assert part in command, (part, command)
    assert json.loads((out / "lqi" / "summary.json").read_text("utf-8"))["ok"]
    assert not list(out.glob("*.png"))  # --no-plot


CAMPAIGN = """[campaign]
controllers = ["lqi"]
trajectory = "helix"
duration_s = 1.0
n = 5
seed = 7

[dispersion]
mass_scale = { dist = "uniform", low = 0.9, high = 1.1 }
"""


def test_campaign_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """One case flown (a case costs seconds whatever the engine), on a Dask LocalCluster; the
    rerun on the process pool finds it done and flies nothing."""
    config = write(tmp_path / "c.toml", CAMPAIGN)
    out = tmp_path / "out"
    args = ["campaign", str(config), "--out", str(out), "--n", "1", "--chunk", "1"]
    assert offboard_cli.main([*args, "--dask", "local", "--workers", "1", "--no-plot"]) == 0
    first = json.loads((out / "results.json").read_text("utf-8"))
    assert first["engine"] == "dask local"
    assert first["n"] == 1 and [r["case"] for r in first["cases"]] == [0]  # --n 1 of 5
    stamp = json.loads((out / "campaign.json").read_text("utf-8"))
    assert stamp["config"]["chunk"] == 1  # --chunk
    assert not list(out.glob("*.png"))  # --no-plot
    assert offboard_cli.main([*args, "--workers", "1"]) == 0
    again = json.loads((out / "results.json").read_text("utf-8"))
    assert again["engine"] == "a process pool of 1"  # --workers
    assert again["cases"] == first["cases"]
    assert (out / "cdf_rmse.png").read_bytes()[:8] == PNG  # plots by default
    capsys.readouterr()
    # another chunk is another campaign: refused before anything flies
    assert offboard_cli.main([*args[:-1], "2", "--workers", "1", "--no-plot"]) == 2
    assert "another campaign" in capsys.readouterr().err


def test_identify_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from test_identify import write_tlog
    log = tmp_path / "f.tlog"
    write_tlog(log)
    base = write(tmp_path / "base.toml", VEHICLE_06)
    out, report = tmp_path / "out" / "v.toml", tmp_path / "report"
    assert offboard_cli.main(["identify", str(log), "--out", str(out), "--vehicle", str(base),
                              "--report", str(report), "--no-plot"]) == 0
    import tomllib
    assert tomllib.loads(out.read_text("utf-8"))["vehicle"]["mass_kg"] == 0.6  # --vehicle
    assert (report / "identify.json").exists() and (report / "identify.md").exists()
    assert not (report / "identify.png").exists()  # --no-plot
    assert not (tmp_path / "out" / "v-report").exists()  # --report instead of the default
    assert offboard_cli.main(["identify", str(log), "--out", str(tmp_path / "w.toml")]) == 0
    assert (tmp_path / "w-report" / "identify.png").read_bytes()[:8] == PNG
    assert tomllib.loads((tmp_path / "w.toml").read_text("utf-8"))["vehicle"]["mass_kg"] == 0.486
    capsys.readouterr()


def test_study_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    vehicle = write(tmp_path / "v.toml", VEHICLE_06.replace("0.6 kg", "study's 0.6 kg"))
    out = tmp_path / "study"
    assert offboard_cli.main(["study", "--out", str(out), "--duration", "1", "--control-rate",
                              "100", "--vehicle", str(vehicle), "--no-plot"]) == 0
    cfg = json.loads((out / "results.json").read_text("utf-8"))["config"]
    assert cfg["duration_s"] == 1.0 and cfg["control_rate_hz"] == 100.0
    assert cfg["vehicle"] == "a study's 0.6 kg vehicle"
    assert (out / "results.md").exists() and not list(out.glob("*.png"))
    capsys.readouterr()
