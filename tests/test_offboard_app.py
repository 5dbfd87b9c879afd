"""The offboard app against the mock autopilot, over MAVLink on loopback (port 0).

Full flights run the real command line with the embedded mock (two processes, as in the
field); the failure cases drive an in-process mock so the test can make the autopilot refuse,
go silent or be taken over at a chosen moment. Waits are on conditions under timeouts.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as M

from mavio import Px4Mode, TlogWriter, open_endpoint
from mavio.signing import CLIENT_UNSIGNED_ALLOWED
from mock_autopilot.runner import MockAutopilot, MockConfig
from mock_autopilot.scenario import parse_scenario
from offboard import cli
from offboard.app import Flight, FlightConfig
from offboard.flightlog import FlightLog
from quadmodel import default_vehicle
from trajectories import Helix, Hover

SPEED = 5.0  #: a flight a test interrupts while it tracks (Ctrl-C, SIGTERM): time to see it
#: the embedded mock's speed bound in a flight a test only reads the outcome of: lockstepped, the
#: same flight at any speed, as fast as the pair goes
FAST = "max"
ROOT = Path(__file__).resolve().parents[1]


def run_cli(args: list[str], timeout_s: float = 240.0) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-m", "offboard", *args], capture_output=True,
                          text=True, timeout=timeout_s, env=env, cwd=ROOT)


# -- full flights through the command line ---------------------------------------------------


@pytest.mark.slow
def test_embedded_helix_flight_lands_and_tracks(tmp_path: Path) -> None:
    summary = tmp_path / "s.json"
    proc = run_cli(["--traj", "helix", "--duration", "15", "--speed", FAST,
                    "--summary", str(summary), "--log", str(tmp_path / "log"), "--no-plot"])
    assert proc.returncode == 0, proc.stderr
    s = json.loads(summary.read_text())
    assert s["ok"] and s["landed"]
    assert s["rmse_m"] <= 0.009  # 0.00285 m measured (lockstepped: the same at any load), x3
    assert s["setpoints_sent"] > 1000 and s["telemetry_received"] > 1000
    assert 0.0 < s["loop"]["latency_us_p50"] < 5000.0  # a control step, well under a period
    # the start-up heap was frozen before the flight; the collector's pauses were measured
    assert s["loop"]["gc_frozen_objects"] > 10_000 and s["loop"]["gc_pauses"] >= 0
    cpus = s["loop"]["cpus"]  # the embedded mock on cores apart from the app's (--pin-cpus)
    if hasattr(os, "sched_getaffinity") and len(os.sched_getaffinity(0)) >= 2:
        assert cpus["app"] and cpus["mock"] and not set(cpus["app"]) & set(cpus["mock"])
    else:
        assert cpus is None
    rows = (tmp_path / "log" / "flight.csv").read_text().splitlines()
    assert rows[0].startswith("t_s,phase,x_x") and len(rows) > 1000
    assert (tmp_path / "log" / "flight.tlog").stat().st_size > 10000


@pytest.mark.slow
def test_the_same_flight_on_uvloop(tmp_path: Path) -> None:
    """The optional event loop (the fast extra, which CI installs) flies the app and the
    embedded mock the same way."""
    pytest.importorskip("uvloop")
    summary = tmp_path / "s.json"
    proc = run_cli(["--traj", "helix", "--duration", "8", "--speed", FAST,
                    "--event-loop", "uvloop", "--summary", str(summary),
                    "--log", str(tmp_path / "log"), "--no-plot"])
    assert proc.returncode == 0, proc.stderr
    s = json.loads(summary.read_text())
    assert s["ok"] and s["landed"] and s["rmse_m"] <= 0.011  # 0.0036 m measured on asyncio, x3
    assert 0.0 < s["loop"]["latency_us_p50"] < 5000.0


def test_gc_pauses_are_measured_while_started_and_the_heap_freezes() -> None:
    import gc

    from mavio.eventloop import GcPauses, freeze_heap
    pauses = GcPauses()
    pauses.start()
    pauses.start()  # one callback however often it is started
    try:
        gc.collect()
    finally:
        pauses.stop()
    assert pauses.count >= 1 and pauses.longest_ms > 0.0
    count = pauses.count
    gc.collect()
    assert pauses.count == count  # stopped: nothing more is counted
    try:
        assert freeze_heap() == gc.get_freeze_count() > 1000
    finally:
        gc.unfreeze()


@pytest.mark.asyncio
async def test_missed_cycles_count_at_the_rate_set_not_before() -> None:
    """Before the app sets the estimate's rate, it comes at the autopilot's own (PX4's onboard
    default for ODOMETRY: 30 Hz; the embedded mock's first messages wait in the socket while
    the app starts), and again once the app gives the streams back: those gaps are no missed
    cycle. While the rate is the app's (here 50 Hz, set or measured: not the configured
    100 Hz), a gap of three periods is two missed cycles."""
    import numpy as np

    from offboard.estimate import Estimate
    ep = await open_endpoint("udpin:127.0.0.1:0", source_system=245, source_component=190)
    try:
        flight = Flight(ep, FlightConfig(trajectory=Hover(), vehicle=default_vehicle(),
                                         telemetry_rate_hz=100.0), FlightLog(None))

        def estimate(t_s: float) -> None:
            xs = (0.0,) * 12
            flight._on_estimate(Estimate(t_s, np.zeros(12), (1.0, 0.0, 0.0, 0.0), None, xs))
        for k in range(10):  # at PX4's default, before the app's rate is set
            estimate(k / 30.0)
        assert flight.stats.missed == 0
        flight._stream_rate_known(50.0)  # not the configured 100 Hz: what the link gives
        for k in range(10):
            estimate(1.0 + k * 0.02)
        assert flight.stats.missed == 0
        estimate(1.18 + 0.06)  # two estimates lost
        estimate(1.26)
        assert flight.stats.missed == 2
        assert flight.telemetry_rate_hz == 50.0
        await flight._restore_streams()  # back to the autopilot's rate: nothing more counted
        for k in range(1, 10):
            estimate(1.26 + k / 10.0)
        assert flight.stats.missed == 2
    finally:
        ep.close()


@pytest.mark.asyncio
async def test_the_links_delay_is_measured_afresh_once_the_streams_are_set() -> None:
    """While the app starts, its loop is blocked: TIMESYNC answers that waited meanwhile
    measure its start-up, not the link. They must not drive the delay predictor once flying:
    the delay is measured afresh from the moment the streams are set, and a request from
    before that moment is not counted when its answer comes after it."""
    ep = await open_endpoint("udpin:127.0.0.1:0", source_system=245, source_component=190)
    try:
        flight = Flight(ep, FlightConfig(trajectory=Hover(), vehicle=default_vehicle()),
                        FlightLog(None))
        link = flight.link
        link.state.sysid, link.state.compid = 1, 1

        def reply(ts1: int, tc1_s: float) -> Any:
            msg = M.MAVLink_timesync_message(int(tc1_s * 1e9), ts1)
            msg._header.srcSystem, msg._header.srcComponent = 1, 1
            return msg

        link.send_timesync(10.0)  # asked for the estimate of t = 10 s during start-up
        early = max(link._timesync_sent)
        link.feed(reply(early, 10.9))  # a start-up's 0.9 s
        assert flight.loop_delay_s == pytest.approx(0.9)
        link.send_timesync(11.0)
        late = reply(max(link._timesync_sent), 11.6)
        flight._stream_rate_known(100.0)
        assert flight.loop_delay_s == 0.0  # until measured again: act on the estimate as it is
        link.feed(late)
        assert link.delay_s is None  # asked before the reset: it measured the start-up
        link.send_timesync(12.0)  # asked and answered after the reset: measured
        ask = max(link._timesync_sent)
        link.feed(reply(ask, 12.02))
        assert flight.loop_delay_s == pytest.approx(0.02)
        link.feed(reply(ask, 12.5))  # the same answer twice: counted once
        assert flight.loop_delay_s == pytest.approx(0.02)
    finally:
        ep.close()


@pytest.mark.slow
def test_a_fast_mock_is_tracked_from_the_start(tmp_path: Path) -> None:
    """At --speed 40 take-off and the start of tracking take 0.2 s of wall time, inside the
    window where start-up's burst made the link's delay look 20-50 times longer (a thrust limit
    cycle with errors of 0.08-0.29 m); measured afresh, the error stays that of the track.
    (Lockstepped, as the embedded mock is by default: free-running at 40x, the figure measured
    the machine's load, 0.52 m beside another test run.)"""
    summary = tmp_path / "s.json"
    proc = run_cli(["--traj", "helix", "--duration", "20", "--speed", "40", "--climb-rate", "0",
                    "--summary", str(summary), "--log", str(tmp_path / "log"), "--no-plot"])
    assert proc.returncode == 0, proc.stderr
    s = json.loads(summary.read_text())
    assert s["ok"] and s["landed"]
    assert s["max_error_m"] <= 0.06, s["max_error_m"]


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="no CPU affinity on this OS")
def test_the_app_and_its_autopilot_get_cores_apart() -> None:
    """split_cpus: this program on one core, the process it started on the others (what the
    embedded mock gets by default), and undo() gives this program its set back."""
    import threading

    from mavio.eventloop import split_cpus
    child = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"],
                             stdin=subprocess.PIPE)
    started = threading.Event()
    stop = threading.Event()

    def worker() -> None:  # a thread alive at the split moves too
        started.set()
        stop.wait(30.0)
    thread = threading.Thread(target=worker)
    thread.start()
    started.wait(10.0)
    usable = os.sched_getaffinity(0)
    split = None
    try:
        split = split_cpus(child.pid)
        if len(usable) < 2:
            assert split is None and os.sched_getaffinity(0) == usable
            return
        assert split is not None
        assert split.app and split.other and not split.app & split.other
        assert split.app | split.other == usable
        assert os.sched_getaffinity(child.pid) == split.other
        assert os.sched_getaffinity(0) == split.app
        assert os.sched_getaffinity(thread.native_id) == split.app
        assert split.as_dict() == {"app": sorted(split.app), "mock": sorted(split.other)}
        split.undo()
        assert os.sched_getaffinity(0) == usable
    finally:
        if split is not None:
            split.undo()  # every thread of the test process, as it was
        stop.set()
        thread.join()
        assert child.stdin is not None
        child.stdin.close()
        child.wait(10)


def test_event_loop_names_are_checked() -> None:
    from mavio.eventloop import loop_factory, run
    assert loop_factory("asyncio") is None
    with pytest.raises(ValueError, match="--event-loop must be one of asyncio, uvloop, got 'trio'"):
        loop_factory("trio")

    async def answer() -> int:
        return 42
    assert run(answer()) == 42
    with pytest.raises(ValueError, match="trio"):
        run(answer(), "trio")  # the coroutine is closed, not left un-awaited


@pytest.mark.slow
def test_ctrl_c_holds_then_lands(tmp_path: Path) -> None:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    log = tmp_path / "log"
    proc = subprocess.Popen([sys.executable, "-m", "offboard", "--traj", "helix", "--duration",
                             "60", "--speed", str(SPEED), "--log", str(log), "--no-plot"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            cwd=ROOT, start_new_session=True)
    csv_path = log / "flight.csv"
    try:
        _wait_file_contains(csv_path, ",track,", timeout_s=120.0)
        os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the whole process group
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, err
    s = json.loads((log / "summary.json").read_text())
    assert s["landed"] and not s["ok"]
    assert "interrupted" in s["reason"]
    assert mode_requests(log / "flight.tlog")[-2:] == [Px4Mode.HOLD, Px4Mode.LAND]


def mode_requests(tlog: Path) -> list[Px4Mode]:
    """The DO_SET_MODE requests the app sent, in order, read back from its .tlog."""
    from pymavlink import mavutil
    log = mavutil.mavlink_connection(str(tlog))
    modes = []
    try:
        while (msg := log.recv_match(type="COMMAND_LONG")) is not None:
            if msg.command == M.MAV_CMD_DO_SET_MODE and msg.confirmation == 0:
                modes += [m for m in Px4Mode
                          if (m.main, m.sub) == (int(msg.param2), int(msg.param3))]
    finally:
        log.close()
    return modes


def _wait_file_contains(path: Path, text: str, timeout_s: float) -> None:
    async def wait() -> None:
        async with asyncio.timeout(timeout_s):
            while not (path.exists() and text in path.read_text()):
                await asyncio.sleep(0.1)  # polling a file another process writes
    asyncio.run(wait())


# -- bad input -------------------------------------------------------------------------------


@pytest.mark.parametrize("args, needle", [
    (["--traj", "missing.csv"], "missing.csv"),
    (["--traj", "spiral"], "spiral"),
    (["--udp", "70000"], "--udp"),
    (["--connect", "carrier-pigeon:1"], "carrier-pigeon"),
    (["--duration", "nan"], "--duration"),
    (["--udp", "0"], "--udp"),
    (["--sysid", "0"], "--sysid"),
    (["--signing-link-id", "300"], "--signing-link-id"),
    (["--traj", "lissajous", "--radius", "2"], "--radius"),
])
def test_bad_arguments_exit_2_naming_the_input(args: list[str], needle: str,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    try:
        code = cli.main(args)
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err
    assert needle in err


@pytest.mark.parametrize("content, needle", [
    ("t,x,y,z\n0,0,0,1\n", "header"),
    ("t,x,y,z,yaw\n0,0,0,1,0\n1,0,0,1,nan\n2,0,0,1,0\n3,0,0,1,0\n", "line 3"),
    ("t,x,y,z,yaw\n0,0,0,1,0\n1,0,zero,1,0\n2,0,0,1,0\n3,0,0,1,0\n", "line 3"),
    ("t,x,y,z,yaw\n0,0,0,1,0\n1,0,0,1,0\n", "at least 4"),
    ("t,x,y,z,yaw\n0,0,0,1,0\n2,0,0,1,0\n1,0,0,1,0\n3,0,0,1,0\n", "increase"),
])
def test_bad_trajectory_files_exit_2(tmp_path: Path, content: str, needle: str,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "traj.csv"
    path.write_text(content)
    assert cli.main(["--traj", str(path), "--log", str(tmp_path / "log")]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and needle in err


def test_bad_flight_file_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "flight.toml"
    path.write_text('[trajectory]\nname = "helix"\nradius_m = -3\n')
    assert cli.main(["--traj", str(path)]) == 2
    assert "radius_m" in capsys.readouterr().err
    path.write_text('[flight]\nduration = 3\n[trajectory]\nname = "hover"\n')
    assert cli.main(["--traj", str(path)]) == 2
    assert "duration" in capsys.readouterr().err


# -- failure cases against an in-process mock -------------------------------------------------


class Harness:
    """An app Flight and an in-process mock on loopback, lockstepped at full speed unless the
    test says otherwise (``mock=dict(lockstep=False, speed=...)``: the field's free-running
    clock)."""

    def __init__(self, tmp_path: Path, mock: dict[str, Any] | None = None,
                 app_ids: tuple[int, int] = (1, 191), **config: Any) -> None:
        self.mock_kwargs = dict(mock or {})
        self.app_ids = app_ids
        vf = default_vehicle()
        defaults: dict[str, Any] = dict(trajectory=Hover((0.0, 0.0, 1.5)), vehicle=vf,
                                        duration_s=20.0, hold_s=1.0, telemetry_rate_hz=50.0,
                                        dedicated_link=True)
        defaults.update(config)
        self.config = FlightConfig(**defaults)
        self.tmp_path = tmp_path

    async def __aenter__(self) -> Harness:
        self.tlog = self.tmp_path / "app.tlog"
        self.ep = await open_endpoint("udpin:127.0.0.1:0", source_system=self.app_ids[0],
                                      source_component=self.app_ids[1],
                                      tlog=TlogWriter(self.tlog))
        if (key := self.mock_kwargs.pop("app_signing_key", None)) is not None:
            self.ep.enable_signing(key, unsigned_allowed=CLIENT_UNSIGNED_ALLOWED)
        port = self.ep.local_address[1]
        self.mock = await MockAutopilot(MockConfig(link=f"udpout:127.0.0.1:{port}",
                                                   lock_peer=True,
                                                   **{"speed": math.inf, "lockstep": True,
                                                      **self.mock_kwargs})).start()
        self.flight = Flight(self.ep, self.config, FlightLog(self.tmp_path / "log"))
        self.task = asyncio.create_task(self.flight.run())
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self.task
        await self.mock.stop()
        self.ep.close()

    async def until(self, predicate: Any, timeout_s: float = 60.0) -> None:
        async with asyncio.timeout(timeout_s):
            while not predicate():
                await asyncio.sleep(0.02)  # polling the flight's state

    async def result(self, timeout_s: float = 120.0) -> Any:
        async with asyncio.timeout(timeout_s):
            return await asyncio.shield(self.task)


    def refuse_mode(self, mode: Px4Mode, times: int) -> list[float]:
        """Make the mock answer the first ``times`` DO_SET_MODE requests for ``mode`` with
        TEMPORARILY_REJECTED; returns the list of sim times at which it refused."""
        handlers = self.mock.handlers
        assert handlers is not None
        original = handlers.handle
        refused: list[float] = []

        def handle(msg: Any) -> Any:
            if (msg.get_type() == "COMMAND_LONG" and msg.command == M.MAV_CMD_DO_SET_MODE
                    and (int(msg.param2), int(msg.param3)) == mode.value
                    and len(refused) < times):
                refused.append(self.mock.vehicle.t_s)
                self.mock.endpoint.send(M.MAVLink_command_ack_message(
                    msg.command, M.MAV_RESULT_TEMPORARILY_REJECTED, 0, 0,
                    msg.get_srcSystem(), msg.get_srcComponent()))
                return None
            return original(msg)

        handlers.handle = handle  # type: ignore[method-assign]
        return refused


@pytest.mark.asyncio
async def test_offboard_refused_then_retried(tmp_path: Path) -> None:
    async with Harness(tmp_path, duration_s=2.0) as h:
        refused = h.refuse_mode(Px4Mode.OFFBOARD, 1)
        result = await h.result()
    assert refused, "the mock never saw an OFFBOARD request"
    assert result.ok, result.reason
    assert result.summary["landed"]


@pytest.mark.asyncio
async def test_telemetry_stall_holds_and_fails(tmp_path: Path) -> None:
    async with Harness(tmp_path) as h:
        await h.until(lambda: h.flight.phase == "track")
        await h.mock.stop()  # the autopilot goes silent mid-flight
        result = await h.result()
    assert not result.ok
    assert "stale" in result.reason
    assert not h.flight.streaming
    assert mode_requests(h.tlog)[-1] == Px4Mode.HOLD  # HOLD only: no supervised landing
    # a silent autopilot cannot be given its streams back: they are listed, not waited for
    assert result.summary["streams_not_restored"]


@pytest.mark.asyncio
async def test_pilot_takeover_stops_commanding(tmp_path: Path) -> None:
    async with Harness(tmp_path) as h:
        await h.until(lambda: h.flight.phase == "track")
        gcs = await open_endpoint(f"udpout:127.0.0.1:{h.mock.endpoint.local_address[1]}",
                                  source_system=255, source_component=190)
        gcs.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                                M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                                Px4Mode.HOLD.main, Px4Mode.HOLD.sub, 0, 0, 0, 0))
        result = await h.result()
        # The app stopped streaming when it saw HOLD; the mock keeps flying HOLD by itself.
        received = h.mock.endpoint.stats.by_type.get("SET_ATTITUDE_TARGET", 0)
        t_end = h.mock.vehicle.t_s + 2.0
        await h.until(lambda: h.mock.vehicle.t_s > t_end)
        assert h.mock.endpoint.stats.by_type.get("SET_ATTITUDE_TARGET", 0) == received
        assert h.mock.vehicle.nav_state == Px4Mode.HOLD and h.mock.vehicle.armed
        gcs.close()
    assert not result.ok
    assert "left OFFBOARD" in result.reason
    assert not h.flight.streaming
    assert mode_requests(h.tlog) == [Px4Mode.OFFBOARD]  # never asked for OFFBOARD back, no LAND


@pytest.mark.asyncio
async def test_refused_land_keeps_flying_the_reference(tmp_path: Path) -> None:
    """While LAND is being asked for (here refused twice), the vehicle must keep holding."""
    async with Harness(tmp_path, duration_s=2.0) as h:
        refused = h.refuse_mode(Px4Mode.LAND, 2)
        await h.until(lambda: len(refused) == 2)
        height_m = -float(h.mock.vehicle.state.pos_ned_m[2])
        result = await h.result()
    assert height_m > 1.3  # still at the 1.5 m hold point after two refusals
    assert result.ok and result.summary["landed"], result.reason


def gust_from_west(duration_s: float) -> Any:
    """A 12 m/s 1-cosine gust toward the east from 12 s of sim time (after the take-off)."""
    return parse_scenario(f"[wind]\ngusts = [{{ t_s = 12.0, duration_s = {duration_s}, "
                          "amplitude_enu_m_s = [12.0, 0.0, 0.0] }]\n", "test", "gust")


@pytest.mark.asyncio
async def test_geofence_breach_holds_then_lands(tmp_path: Path) -> None:
    # The plan (a hover over the take-off point) is inside a fence 0.3 m to the east; a 12 m/s
    # gust from the west pushes the vehicle through it.
    async with Harness(tmp_path, mock={"scenario": gust_from_west(8.0)},
                       geofence_max_enu_m=(0.3, 50.0, 30.0)) as h:
        result = await h.result()
    assert not result.ok and "geofence" in result.reason
    assert result.summary["landed"]
    assert mode_requests(h.tlog)[-2:] == [Px4Mode.HOLD, Px4Mode.LAND]


@pytest.mark.asyncio
async def test_rates_setpoints_fly_a_helix(tmp_path: Path) -> None:
    async with Harness(tmp_path, setpoint="rates", trajectory=Helix(), duration_s=8.0) as h:
        result = await h.result()
    assert result.ok, result.reason
    assert result.summary["rmse_m"] < 0.03  # docs/controller.md: 0.007 m over 40 s at speed 10
    assert result.summary["config"]["setpoint"] == "rates"
