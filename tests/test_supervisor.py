"""The supervisor's phase table (offboard.app.PHASES) against the in-process mock: a disarm, a
mode the app did not ask for and an arming by someone else, in each phase they can happen in;
a landing judged on the ground, never on the land detector's word after the disarm; a spoofed
HEARTBEAT from another address; a loop that falls behind said in ``loop.degraded``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M
from test_field_safety import FORCE_DISARM, command, second_client
from test_offboard_app import Harness, mode_requests

from mavio import Endpoint, Px4Mode, open_endpoint
from mavio.endpoint import parse_url
from offboard.app import PHASES, Flight, FlightConfig
from offboard.flightlog import FlightLog
from quadmodel import default_vehicle
from trajectories import Helix, Hover


def set_mode(ep: Any, mode: Px4Mode) -> None:
    command(ep, M.MAV_CMD_DO_SET_MODE, float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
            float(mode.main), float(mode.sub))


def height_m(h: Harness) -> float:
    last = h.flight.tracker.last
    return float(last.xs[2] - h.flight.origin_enu_m[2]) if last is not None else 0.0


def test_every_phase_has_a_rule_and_every_rule_a_phase() -> None:
    """The table is the supervisor's whole vocabulary: a phase it enters without a row would
    be judged by the fallback; each phase the supervisor enters is in it."""
    import inspect

    from offboard import app
    source = inspect.getsource(app.Flight)
    entered = set(__import__("re").findall(r'_enter_phase\("(\w+)"\)', source))
    assert entered == set(PHASES), entered ^ set(PHASES)
    for name in ("takeoff", "track", "hold"):
        assert PHASES[name].disarm == "fail" and PHASES[name].foreign_mode == "fail"
    assert PHASES["land"].disarm == "landing" and PHASES["land"].foreign_mode == "fail"
    assert PHASES["arm"].foreign_mode == "fail"


# -- a disarm: in the air it is a failure in every phase, at the end of LAND it must be a landing


@pytest.mark.asyncio
@pytest.mark.parametrize("phase", ["takeoff", "hold"])
async def test_a_disarm_in_the_air_fails_in_every_flight_phase(tmp_path: Path,
                                                               phase: str) -> None:
    """test_field_safety covers the track phase; the take-off and the hold are judged alike."""
    async with Harness(tmp_path, takeoff_alt_m=3.0, hold_s=8.0) as h:
        await h.until(lambda: h.flight.phase == phase and height_m(h) > 1.0)
        gcs = await second_client(h)
        command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE_DISARM)
        result = await h.result()
        gcs.close()
    assert not result.ok and result.exit_code == 1
    assert f"disarmed in flight at t" in result.reason and f"({phase})" in result.reason, \
        result.reason
    assert not result.summary["landed"]
    assert Px4Mode.LAND not in mode_requests(h.tlog)


@pytest.mark.asyncio
async def test_a_force_disarm_high_during_land_is_a_failure_not_a_landing(
        tmp_path: Path) -> None:
    """The land detector says ON_GROUND once disarmed (PX4's does too): a disarm 5 m up while
    LAND descends is not a landing, whatever the link says after it."""
    async with Harness(tmp_path, trajectory=Hover((0.0, 0.0, 1.5)), takeoff_alt_m=9.0,
                       duration_s=4.0) as h:
        await h.until(lambda: h.flight.phase == "land"
                      and h.mock.vehicle.nav_state == Px4Mode.LAND, timeout_s=90.0)
        assert height_m(h) > 5.0
        gcs = await second_client(h)
        command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE_DISARM)
        result = await h.result()
        gcs.close()
    assert not result.ok and result.exit_code == 1, result.reason
    assert not result.summary["landed"]
    assert "disarmed during LAND" in result.reason and "before it was seen on the ground" \
        in result.reason, result.reason
    assert mode_requests(h.tlog) == [Px4Mode.OFFBOARD, Px4Mode.LAND]  # nothing after it


@pytest.mark.asyncio
async def test_a_landing_is_seen_on_the_ground(tmp_path: Path) -> None:
    async with Harness(tmp_path, duration_s=2.0) as h:
        result = await h.result()
    assert result.ok and result.summary["landed"], result.reason
    assert result.reason == "flight complete"


# -- someone else's mode: before arming, during LAND --------------------------------------------


@pytest.mark.asyncio
async def test_a_mode_change_between_offboard_and_arm_ends_the_flight(tmp_path: Path) -> None:
    """Another client switches to POSCTL after the app's OFFBOARD is confirmed and just before
    its ARM is handled: the app must not go on as if it flew (it stays on the ground)."""
    async with Harness(tmp_path, duration_s=2.0) as h:
        handlers = h.mock.handlers
        assert handlers is not None
        original = handlers.handle

        def handle(msg: Any) -> Any:
            if (msg.get_type() == "COMMAND_LONG"
                    and msg.command == M.MAV_CMD_COMPONENT_ARM_DISARM and msg.param1 == 1.0):
                h.mock.vehicle.set_mode(Px4Mode.POSCTL)  # the other client's, just before
            return original(msg)

        handlers.handle = handle  # type: ignore[method-assign]
        result = await h.result()
    assert not result.ok and result.exit_code == 1, result.reason
    assert "left OFFBOARD (now POSCTL)" in result.reason and "(arm)" in result.reason, \
        result.reason
    assert result.summary["setpoints_sent"] > 0
    assert mode_requests(h.tlog) == [Px4Mode.OFFBOARD]  # never fought: no HOLD, no LAND


@pytest.mark.asyncio
async def test_the_pilot_taking_over_during_land_is_never_fought(tmp_path: Path) -> None:
    async with Harness(tmp_path, takeoff_alt_m=4.0, duration_s=2.0) as h:
        await h.until(lambda: h.flight.phase == "land"
                      and h.mock.vehicle.nav_state == Px4Mode.LAND, timeout_s=90.0)
        gcs = await second_client(h)
        set_mode(gcs, Px4Mode.POSCTL)
        result = await h.result()
        gcs.close()
    assert not result.ok and result.exit_code == 1, result.reason
    assert "(now POSCTL)" in result.reason and "(land)" in result.reason, result.reason
    assert "Armed by external command" not in result.reason  # no stale text as its cause
    assert mode_requests(h.tlog) == [Px4Mode.OFFBOARD, Px4Mode.LAND]


@pytest.mark.asyncio
async def test_an_arming_by_someone_else_before_the_app_arms_ends_it(tmp_path: Path) -> None:
    async with Harness(tmp_path, duration_s=2.0) as h:
        handlers = h.mock.handlers
        assert handlers is not None
        original = handlers.handle

        def handle(msg: Any) -> Any:  # armed by another client as OFFBOARD is asked for
            if (msg.get_type() == "COMMAND_LONG" and msg.command == M.MAV_CMD_DO_SET_MODE
                    and not h.mock.vehicle.armed):
                out = original(msg)
                h.mock.vehicle.arm(True)
                return out
            return original(msg)

        handlers.handle = handle  # type: ignore[method-assign]
        result = await h.result()
    assert not result.ok and "armed by someone else" in result.reason, result.reason
    assert mode_requests(h.tlog) == [Px4Mode.OFFBOARD]


# -- a spoofed HEARTBEAT from another address -----------------------------------------------------


@pytest.mark.asyncio
async def test_a_spoofed_disarmed_heartbeat_from_another_address_is_ignored(
        tmp_path: Path) -> None:
    async with Harness(tmp_path, duration_s=6.0) as h:
        await h.until(lambda: h.flight.phase == "track")
        port = h.ep.local_address[1]
        spoof = await open_endpoint(f"udpout:127.0.0.1:{port}", source_system=1,
                                    source_component=1)  # the autopilot's ids
        for _ in range(5):
            spoof.send(M.MAVLink_heartbeat_message(
                M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                Px4Mode.POSCTL.main << 16, M.MAV_STATE_STANDBY, 3))
        await h.until(lambda: h.flight.link.foreign_messages >= 5)
        result = await h.result()
        spoof.close()
    assert result.ok, result.reason
    assert result.summary["foreign_messages"] >= 5 and result.summary["foreign_senders"] == 1


def test_a_udpout_link_believes_only_the_address_it_was_opened_to() -> None:
    from offboard.link import AutopilotLink
    ep = Endpoint(parse_url("udpout:127.0.0.1:14580"), source_system=1, source_component=191)
    link = AutopilotLink(ep)
    beat = M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, 0, 3)
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = mav.parse_char(beat.pack(mav))
    msg.source_addr = ("127.0.0.1", 40000)  # not the autopilot's port
    link.feed(msg)
    assert link.state.sysid == 0 and link.foreign_messages == 1
    msg.source_addr = ("127.0.0.1", 14580)
    link.feed(msg)
    assert link.state.sysid == 1 and link.is_from_autopilot(msg)


# -- a loop that falls behind ---------------------------------------------------------------------


def flight_without_link() -> Flight:
    ep = Endpoint(parse_url("udpin:127.0.0.1:0"), source_system=1, source_component=191)
    return Flight(ep, FlightConfig(trajectory=Helix(), vehicle=default_vehicle()),
                  FlightLog(None))


def test_degraded_names_the_share_of_periods_acted_on() -> None:
    f = flight_without_link()
    st = f.stats
    st.flight_t0_s, st.flight_t1_s = 10.0, 39.99  # 3000 periods at 100 Hz
    st.flight_wall0_s, st.flight_wall1_s = 0.0, 3.0  # a mock at 10x
    st.flight_estimates, st.flight_acted = 3000, 690
    reason = f.degraded({"latency_us_p99": 300.0})
    assert reason is not None and "acted on 690 of 3000 control periods" in reason, reason
    assert "2310 estimates were skipped" in reason
    st.flight_acted = 2900  # 96.7 %: fine, but a p99 longer than the 1 ms wall period is not
    assert f.degraded({"latency_us_p99": 300.0}) is None
    running = {"latency_us_p99": 1200.0, "latency_us_p50": 400.0, "speed_achieved": 10.0}
    reason = f.degraded({**running, "step_autopilot_ms_p50": 4.0})  # the clock ran on: 10 x
    assert reason is not None and "latency p99 1200 us exceeds the control period" in reason
    assert f.degraded({**running, "step_autopilot_ms_p50": 0.11}) is not None
    # ... unless the autopilot's clock stood still while the app stepped (lockstep): no harm
    assert f.degraded({**running, "step_autopilot_ms_p50": 0.0}) is None
    assert f.degraded({**running, "step_autopilot_ms_p50": 0.1}) is None  # 1 % of 10 ms
    assert f.degraded({**running, "step_autopilot_ms_p50": None}) is not None  # unmeasured
    st.flight_estimates = st.flight_acted = 2800  # 93 %: the estimate itself was missing
    reason = f.degraded({"latency_us_p99": 300.0})
    assert reason is not None and "the estimate itself came for 2800" in reason, reason


def test_the_step_is_measured_on_the_autopilots_clock() -> None:
    """A TIMESYNC mark at the step's start and the request with its setpoint: the difference
    of the autopilot's answers is the step as the autopilot's clock saw it; p99 over 20 or
    more."""
    f = flight_without_link()
    link = f.link
    link.state.sysid, link.state.compid = 1, 1

    def answer(ts1: int, tc1_s: float) -> None:
        msg = M.MAVLink_timesync_message(int(round(tc1_s * 1e9)), ts1)
        msg._header.srcSystem, msg._header.srcComponent = 1, 1
        link.feed(msg)

    for k in range(30):
        t = 10.0 + 0.2 * k
        mark = link.send_timesync_mark()
        link.send_timesync(t, mark)
        answer(mark, t + 0.004)
        answer(mark + 1, t + 0.004 + (0.015 if k == 29 else 0.002))  # one 15 ms step in 30
    assert len(link.steps_s) == 30
    assert f._step_ms(99.0) == pytest.approx(
        float(np.percentile([2.0] * 29 + [15.0], 99.0)), abs=1e-6)
    assert f._step_ms(50.0) == pytest.approx(2.0)
    assert link.delay_s == pytest.approx(0.006)  # the setpoint's request: 6 ms after its estimate


@pytest.mark.asyncio
async def test_a_loop_that_acts_on_a_quarter_of_the_periods_says_so(tmp_path: Path) -> None:
    """Estimates handed over four at a time (a stalling companion computer): the app acts on
    the newest of each burst, and the summary says the loop was degraded, with the share.
    (The field's free-running clock: a lockstepped world would wait for the held ones.)"""
    async with Harness(tmp_path, mock={"lockstep": False, "speed": 5.0}, duration_s=4.0) as h:
        held: list[tuple[bytes, Any]] = []
        parser = M.MAVLink(None)
        deliver = h.ep._datagram
        count = [0]

        def hold(data: bytes, addr: Any) -> None:
            held.append((data, addr))
            count[0] += sum(m.get_type() == "ODOMETRY" for m in parser.parse_buffer(data) or [])
            if count[0] >= 4 or h.flight.phase not in ("takeoff", "track", "hold"):
                count[0] = 0
                for d, a in held:
                    deliver(d, a)
                held.clear()

        h.ep._datagram = hold  # type: ignore[method-assign]
        result = await h.result()
    degraded = result.summary["loop"]["degraded"]
    assert degraded is not None and "the app acted on" in degraded, result.summary["loop"]
    loop = result.summary["loop"]
    assert loop["flight_acted"] < 0.3 * loop["flight_estimates"] + 2, loop


def test_the_printed_table_warns_of_a_degraded_loop(capsys: pytest.CaptureFixture[str],
                                                     tmp_path: Path) -> None:
    """The summary table a user reads ends in a warning naming why the loop was degraded, and
    says nothing of the kind when it was not."""
    from offboard.cli import _print_summary
    summary: dict[str, Any] = {"ok": True, "landed": True, "duration_s": 30.0, "rmse_m": 0.003,
                               "max_error_m": 0.007, "ss_error": {}, "setpoints_sent": 690,
                               "telemetry_received": 3000,
                               "loop": {"missed": 0, "stale_skipped": 3542, "degraded": None}}
    _print_summary(summary, tmp_path)
    assert "degraded" not in capsys.readouterr().err
    summary["loop"]["degraded"] = "the app acted on 690 of 3000 control periods (23 %)"
    _print_summary(summary, tmp_path)
    err = capsys.readouterr().err
    assert "warning" in err and "acted on 690 of 3000 control periods" in err, err


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("side", ["low", "high"])
def test_the_geofence_holds_each_bound(axis: int, side: str) -> None:
    """Each of the six faces of the box ends the flight (the state just outside it)."""
    f = flight_without_link()
    lo, hi = f.config.geofence_min_enu_m, f.config.geofence_max_enu_m
    x = [0.0] * 12
    x[axis] = (lo[axis] - 0.01) if side == "low" else (hi[axis] + 0.01)
    f._check_safety(x, x)  # no tracking error: only the fence is broken
    assert f._abort is not None and f._abort.startswith("geofence"), f._abort
    inside = [0.0] * 12
    inside[axis] = (lo[axis] + 0.01) if side == "low" else (hi[axis] - 0.01)
    g = flight_without_link()
    g._check_safety(inside, inside)
    assert g._abort is None


def test_docs_field_md_states_the_phase_table_as_the_code_has_it() -> None:
    """docs/field.md's table of phases is the code's PHASES, cell by cell."""
    import re
    text = (Path(__file__).resolve().parents[1] / "docs" / "field.md").read_text("utf-8")
    rows: dict[str, list[str]] = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 5 and re.fullmatch(r"[a-z, ]+", cells[0]) and cells[0] != "phase":
            for name in cells[0].split(", "):
                rows[name] = cells[1:]
    assert set(rows) == set(PHASES), set(rows) ^ set(PHASES)
    word = {"-": "-", "fail": "fails"}
    for name, rule in PHASES.items():
        ends, disarm, mode, armed = rows[name]
        assert ends in (rule.ends_when, "the phase's end on the autopilot's clock"), name
        assert (disarm.startswith("a landing") if rule.disarm == "landing"
                else disarm == word[rule.disarm]), name
        assert mode == word[rule.foreign_mode] and armed == word[rule.armed_by_other], name
