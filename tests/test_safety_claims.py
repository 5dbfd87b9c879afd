"""The safety claims the mutation run found untested (docs/testing.md, "Mutation testing"), as
fast tests on the functions themselves: the supervisor's judgement of each heartbeat, its
landing, recovery and watchdog; the pre-flight check's limits; signing's replay and signature
checks; the endpoint's peers. Each test states a behaviour a broken line would change.
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from mavio import Endpoint, Px4Mode
from mavio.endpoint import parse_url
from offboard.app import PHASES, Flight, FlightConfig
from offboard.estimate import Estimate
from offboard.flightlog import FlightLog
from offboard.link import AutopilotState, FlightError
from offboard.setpoints import AttitudeSetpoint
from quadmodel import default_vehicle
from quadmodel import state as S
from trajectories import Hover

# -- the supervisor, on a flight without a link ------------------------------------------------


def flight(**config: Any) -> Flight:
    """A Flight whose link is never opened: its state is set by the test, its commands are
    recorded (FakeCommands)."""
    ep = Endpoint(parse_url("udpin:127.0.0.1:0"), source_system=1, source_component=191)
    defaults: dict[str, Any] = dict(trajectory=Hover((0.0, 0.0, 1.5)), vehicle=default_vehicle())
    defaults.update(config)
    f = Flight(ep, FlightConfig(**defaults), FlightLog(None))
    f.link.state.sysid, f.link.state.compid = 1, 1
    f.link.state.autopilot = 12  # PX4
    return f


class FakeCommands:
    """Stands in for the link's commands: records the modes and arming asked for; a LAND
    request can run a scripted landing (a list of heartbeats and estimates)."""

    def __init__(self, f: Flight, *, forbid: bool = False,
                 refuse: tuple[Px4Mode, ...] = ()) -> None:
        self.f = f
        self.modes: list[tuple[Px4Mode, int]] = []
        self.on_land: list[Any] = []
        self.forbid = forbid  #: any mode command fails the test at once (never a hang)
        self.refuse = refuse  #: modes the autopilot denies (FlightError, as the link raises)
        f.link.set_mode = self.set_mode  # type: ignore[method-assign]

    async def set_mode(self, mode: Px4Mode, *, retries: int = 3) -> None:
        assert isinstance(mode, Px4Mode), mode
        assert not self.forbid, f"{mode.name} commanded where no mode may be"
        self.modes.append((mode, retries))
        if mode in self.refuse:
            raise FlightError(f"{mode.name} denied")
        self.f.link.state.mode = mode
        if mode == Px4Mode.LAND:
            asyncio.get_running_loop().call_soon(self._step, 0)

    def _step(self, i: int) -> None:
        """Step i of the landing, then the next one loop turn later: the supervisor, woken by
        each step, judges it before the next. After the last, a guard: a supervisor still
        waiting GUARD_TURNS loop turns later would wait for ever (the flight is aborted, so
        that the test fails at once rather than hang)."""
        if i >= len(self.on_land):
            self._guard(self.GUARD_TURNS)
            return
        try:
            self.on_land[i]()
        except Exception as exc:  # the flight's code raised in a step: fail, never hang
            self.f.abort(f"scripted step {i} raised {exc!r}")
            return
        asyncio.get_running_loop().call_soon(self._step, i + 1)

    GUARD_TURNS = 50

    def _guard(self, turns: int) -> None:
        if turns:
            asyncio.get_running_loop().call_soon(self._guard, turns - 1)
        else:
            self.f.abort("the supervisor was still waiting after the landing's last step")


def estimate(t_s: float = 1.0, z: float = 0.0, vz: float = 0.0, phi: float = 0.0,
             theta: float = 0.0, xy: tuple[float, float] = (0.0, 0.0)) -> Estimate:
    x = np.zeros(S.N_STATES)
    x[S.X], x[S.Y], x[S.Z], x[S.VZ], x[S.PHI], x[S.THETA] = (*xy, z, vz, phi, theta)
    return Estimate(t_s, x, (1.0, 0.0, 0.0, 0.0), None, tuple(float(v) for v in x))


def beat(f: Flight, *, armed: bool, mode: Px4Mode | None,
         landed_state: int | None = None) -> None:
    """A heartbeat of the autopilot with this armed state and mode."""
    s = f.link.state
    s.armed, s.mode = armed, mode
    s.custom_mode = mode.custom_mode if mode is not None else 0x7F0000
    if landed_state is not None:
        s.landed_state = landed_state
    f._on_heartbeat()


def airborne(phase: str) -> Flight:
    """A flight the app armed in OFFBOARD, now in ``phase``."""
    f = flight()
    f._modes_requested.add(Px4Mode.OFFBOARD)
    f._armed_by_app = True
    f.phase = "arm"
    beat(f, armed=True, mode=Px4Mode.OFFBOARD)
    f.phase = phase
    f.streaming = True
    return f


def released(f: Flight, *needles: str) -> None:
    """The app let go: the flight ends with each of ``needles`` in its reason, no more
    setpoints, and no mode command ever goes out again (a recovery does nothing)."""
    reason = f._abort
    assert reason is not None and all(n in reason for n in needles), (needles, reason)
    assert not f.streaming
    cmds = FakeCommands(f, forbid=True)
    assert asyncio.run(f._recover()) is (not f.link.state.armed)
    assert cmds.modes == [], cmds.modes
    cmds.forbid = False
    with pytest.raises(FlightError) as info:
        asyncio.run(f._set_mode(Px4Mode.HOLD))
    assert str(info.value) == reason
    assert cmds.modes == []


@pytest.mark.parametrize("phase", ["takeoff", "track", "hold"])
def test_a_disarm_in_the_air_releases_in_each_flight_phase(phase: str) -> None:
    f = airborne(phase)
    beat(f, armed=True, mode=Px4Mode.OFFBOARD)
    assert f._abort is None
    beat(f, armed=False, mode=Px4Mode.OFFBOARD)
    released(f, "disarmed in flight", f"({phase})")
    assert f._abort.endswith("auto-disarm")  # type: ignore[union-attr]


def said(f: Flight, text: str) -> None:
    """A STATUSTEXT of the autopilot (system 1, component 1), through the link."""
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = mav.parse_char(M.MAVLink_statustext_message(M.MAV_SEVERITY_CRITICAL,
                                                      text.encode()).pack(mav))
    f.link.feed(msg)


def test_a_disarm_quotes_the_autopilots_last_text() -> None:
    f = airborne("track")
    beat(f, armed=True, mode=Px4Mode.OFFBOARD)
    for text in ("first", "second", "Kill switch engaged"):
        said(f, text)
    beat(f, armed=False, mode=Px4Mode.OFFBOARD)
    released(f, "disarmed in flight")
    assert f._abort.endswith("; autopilot said: 'Kill switch engaged'")  # type: ignore[union-attr]


@pytest.mark.parametrize("phase", ["connect", "estimate", "check", "prestream", "offboard"])
def test_before_the_app_arms_a_disarmed_heartbeat_is_no_event(phase: str) -> None:
    f = flight()
    f.phase = phase
    f._modes_requested.add(Px4Mode.OFFBOARD)
    for _ in range(2):
        beat(f, armed=False, mode=Px4Mode.POSCTL)
    assert f._abort is None and not f._hands_off


@pytest.mark.parametrize("phase", ["check", "prestream", "offboard"])
def test_an_arming_by_someone_else_before_the_app_arms_releases(phase: str) -> None:
    f = flight()
    f.phase = phase
    beat(f, armed=False, mode=Px4Mode.POSCTL)
    assert f._abort is None
    beat(f, armed=True, mode=Px4Mode.POSCTL)
    released(f, "armed by someone else", f"({phase})")


def test_the_apps_own_arming_is_not_someone_elses() -> None:
    f = flight()
    f._modes_requested.add(Px4Mode.OFFBOARD)
    f.phase = "offboard"
    beat(f, armed=False, mode=Px4Mode.OFFBOARD)
    f.phase = "arm"
    f._armed_by_app = True
    beat(f, armed=True, mode=Px4Mode.OFFBOARD)
    f.phase = "takeoff"
    beat(f, armed=True, mode=Px4Mode.OFFBOARD)
    assert f._abort is None and not f._hands_off


@pytest.mark.parametrize("phase", ["offboard", "arm", "takeoff", "track", "hold", "land"])
def test_a_mode_the_app_did_not_ask_for_releases_once_offboard_was_seen(phase: str) -> None:
    f = flight()
    f.phase = "offboard"
    f._modes_requested.add(Px4Mode.OFFBOARD)
    beat(f, armed=False, mode=Px4Mode.POSCTL)  # the mode before the switch is not judged
    assert f._abort is None
    beat(f, armed=False, mode=Px4Mode.OFFBOARD)
    f._armed_by_app = True
    f.phase = phase
    armed = phase != "offboard"
    beat(f, armed=armed, mode=Px4Mode.OFFBOARD)
    if phase == "land":
        f._modes_requested.add(Px4Mode.LAND)
        beat(f, armed=armed, mode=Px4Mode.LAND)
    assert f._abort is None
    beat(f, armed=armed, mode=Px4Mode.POSCTL)
    released(f, f"({phase}", "POSCTL", "took over")


def test_a_mode_not_in_px4s_list_is_named_by_its_number() -> None:
    f = airborne("track")
    beat(f, armed=True, mode=None)
    released(f, "now custom_mode 8323072")


def test_a_mode_change_after_the_landing_is_no_event() -> None:
    f = airborne("track")
    landing(f, [0.0, 0.0])
    assert f._landed_seen
    beat(f, armed=False, mode=Px4Mode.POSCTL)
    assert f._abort is None


def test_before_offboard_is_seen_no_mode_is_judged() -> None:
    f = flight()
    f.phase = "offboard"
    beat(f, armed=False, mode=Px4Mode.OFFBOARD)  # someone else's OFFBOARD, not asked for
    beat(f, armed=False, mode=Px4Mode.POSCTL)
    assert f._abort is None


# -- the landing -------------------------------------------------------------------------------


def landing(f: Flight, heights: list[float], *, landed_state: int = 1,
            vz: float = 0.0, detector: int = 1) -> None:
    """In LAND: an armed heartbeat (the land detector saying ``detector``), estimates at these
    heights, a disarm (the land detector then saying ``landed_state``)."""
    f.phase = "land"
    f._modes_requested.add(Px4Mode.LAND)
    f._ground_window = False
    f.tracker.last = estimate(5.0, z=heights[0] + float(f.origin_enu_m[2]), vz=vz)
    beat(f, armed=True, mode=Px4Mode.LAND, landed_state=detector)
    for i, h in enumerate(heights[1:]):
        est = estimate(5.1 + 0.1 * i, z=h + float(f.origin_enu_m[2]), vz=vz)
        f.tracker.last = est
        f._on_estimate(est)
    beat(f, armed=False, mode=Px4Mode.LAND, landed_state=landed_state)


def test_a_disarm_on_the_ground_ends_land_as_a_landing() -> None:
    f = airborne("track")
    f.origin_enu_m = np.array([3.0, -2.0, 120.0])  # the take-off point's height is not 0
    landing(f, [0.2, 0.1, 0.0, -0.3])
    assert f._landed_seen and f._abort is None


def test_a_disarm_high_or_after_a_climb_in_land_is_a_failure() -> None:
    f = airborne("track")  # in the air at the last armed heartbeat, still: a kill switch
    f.origin_enu_m = np.array([0.0, 0.0, 50.0])
    landing(f, [5.0, 5.0], detector=2)
    assert not f._landed_seen
    released(f, "disarmed during LAND", ", 5.0 m above the take-off point")
    g = airborne("track")  # on the ground at the armed heartbeat, then 3 m up before the disarm
    landing(g, [0.0, 3.0, 0.0])
    assert not g._landed_seen
    released(g, "before it was seen on the ground")
    h = airborne("track")  # on the ground by the detector's word, but descending at 0.7 m/s
    landing(h, [2.0, 1.9, 1.8], vz=-0.7)
    assert not h._landed_seen
    released(h, "before it was seen on the ground")


def test_a_landing_is_judged_on_its_window_not_on_a_drifted_take_off_height() -> None:
    """An estimate that drifted 1.8 m down over the flight (GPS) still lands: still, at one
    height, the land detector ON_GROUND while armed."""
    f = airborne("track")
    f.origin_enu_m = np.array([0.0, 0.0, 20.0])
    landing(f, [-1.8, -1.85, -1.75, -1.8])
    assert f._landed_seen and f._abort is None


def test_without_the_land_detector_the_take_off_height_decides() -> None:
    """An autopilot that streams no EXTENDED_SYS_STATE (landed state undefined): the window is
    judged against the take-off point's height."""
    f = airborne("track")
    f.origin_enu_m = np.array([0.0, 0.0, 20.0])
    landing(f, [0.1, 0.0, -0.1], detector=0, landed_state=0)
    assert f._landed_seen and f._abort is None
    g = airborne("track")
    g.origin_enu_m = np.array([0.0, 0.0, 20.0])
    landing(g, [5.0, 5.0], detector=0, landed_state=0)
    assert not g._landed_seen
    released(g, "disarmed during LAND")


def test_a_disarm_while_the_land_detector_says_in_air_is_a_failure() -> None:
    f = airborne("track")
    landing(f, [0.0, 0.0], landed_state=2)
    assert not f._landed_seen
    released(f, "disarmed during LAND")


def test_each_armed_heartbeat_in_land_opens_a_new_window() -> None:
    """Estimates in the air before the last armed heartbeat do not spoil a later landing."""
    f = airborne("track")
    f.phase = "land"
    f._modes_requested.add(Px4Mode.LAND)
    f.tracker.last = estimate(5.0, z=4.0)
    beat(f, armed=True, mode=Px4Mode.LAND)
    f._on_estimate(estimate(5.1, z=2.0))
    f.tracker.last = estimate(6.0, z=0.0)
    beat(f, armed=True, mode=Px4Mode.LAND)
    f._on_estimate(f.tracker.last)
    beat(f, armed=False, mode=Px4Mode.LAND, landed_state=1)
    assert f._landed_seen and f._abort is None


@pytest.mark.parametrize("z, vz, on_ground", [
    (0.0, 0.0, True), (1.0, 0.0, True), (-1.0, 0.0, True), (0.0, 0.5, True), (0.0, -0.5, True),
    (1.01, 0.0, False), (-1.01, 0.0, False), (0.0, 0.51, False), (0.0, -0.51, False),
    (5.0, 0.0, False), (0.0, 3.0, False)])
def test_on_the_ground_is_within_a_metre_and_half_a_metre_per_second(
        z: float, vz: float, on_ground: bool) -> None:
    f = flight()
    f._ground_ref_m = 40.0  # the window's height
    assert f._on_ground(estimate(z=40.0 + z, vz=vz)) is on_ground


# -- recovery, LAND and the flight's end -------------------------------------------------------


def scripted_landing(f: Flight, cmds: FakeCommands, end_height_m: float = 0.0) -> None:
    """On LAND: an armed heartbeat on the ground, an estimate there, a disarm."""
    def armed() -> None:
        f.tracker.last = estimate(f._t() + 0.1, z=float(f.origin_enu_m[2]) + end_height_m)
        beat(f, armed=True, mode=Px4Mode.LAND)

    def est() -> None:
        e = estimate(f._t() + 0.1, z=float(f.origin_enu_m[2]) + end_height_m)
        f.tracker.last = e
        f._on_estimate(e)

    def disarm() -> None:
        beat(f, armed=False, mode=Px4Mode.LAND, landed_state=1)

    cmds.on_land = [armed, est, disarm]


def test_recovery_holds_then_lands_and_waits_for_the_landing() -> None:
    f = airborne("track")
    f.tracker.last = estimate(3.0, z=2.0)
    cmds = FakeCommands(f)
    scripted_landing(f, cmds)
    f.abort("tracking lost: test")
    assert asyncio.run(f._recover()) is True
    assert [m for m, _ in cmds.modes] == [Px4Mode.HOLD, Px4Mode.LAND]
    assert f._landed_seen and f.phase == "landed" and not f.streaming


def test_a_hold_recovery_sends_hold_only() -> None:
    f = airborne("track")
    cmds = FakeCommands(f)
    f.abort("state estimate stale", recovery="hold")
    assert asyncio.run(f._recover()) is False  # still armed: it holds
    assert [m for m, _ in cmds.modes] == [Px4Mode.HOLD]


@pytest.mark.parametrize("state", ["disarmed", "never connected", "hands off"])
def test_recovery_sends_nothing_on_the_ground_unconnected_or_hands_off(state: str) -> None:
    f = airborne("track")
    cmds = FakeCommands(f, forbid=True)
    if state == "disarmed":
        f.link.state.armed = False
    elif state == "never connected":
        f.link.state.sysid = 0
    else:
        f._hands_off = True
    f.abort("test")
    assert asyncio.run(f._recover()) is (state == "disarmed")
    assert cmds.modes == []


def test_a_recovery_whose_landing_fails_or_is_interrupted_again_ends_without_raising() -> None:
    """The recovery is the last thing a failed flight does: a landing that fails (disarmed
    high) or a second Ctrl-C during it ends the recovery, never the program's summary."""
    f = airborne("track")
    f.tracker.last = estimate(3.0, z=2.0)
    cmds = FakeCommands(f)
    scripted_landing(f, cmds, end_height_m=4.0)  # the disarm is not a landing
    f.abort("tracking lost: test")
    assert asyncio.run(f._recover()) is True  # disarmed: on the ground or not, it is over
    assert [m for m, _ in cmds.modes] == [Px4Mode.HOLD, Px4Mode.LAND]
    assert not f._landed_seen
    g = airborne("track")
    g.tracker.last = estimate(3.0, z=2.0)
    cmds = FakeCommands(g)
    cmds.on_land = [g.interrupt]  # Ctrl-C again while it lands
    g.abort("tracking lost: test")

    async def recover() -> bool | str:
        try:
            return await g._recover()
        except KeyboardInterrupt:  # caught here: it must never reach the loop (or pytest)
            return "raised"

    assert asyncio.run(recover()) is False  # still armed, landing: said so, not raised
    assert [m for m, _ in cmds.modes] == [Px4Mode.HOLD, Px4Mode.LAND]


def test_a_refused_hold_does_not_stop_the_recovery_from_landing() -> None:
    f = airborne("track")
    f.tracker.last = estimate(3.0, z=2.0)
    cmds = FakeCommands(f, refuse=(Px4Mode.HOLD,))
    scripted_landing(f, cmds)
    f.abort("tracking lost: test")
    assert asyncio.run(f._recover()) is True
    assert [m for m, _ in cmds.modes] == [Px4Mode.HOLD, Px4Mode.LAND] and f._landed_seen


def test_land_asks_for_land_stops_the_setpoints_and_sees_the_landing() -> None:
    f = airborne("hold")
    f.tracker.last = estimate(10.0, z=2.0)
    cmds = FakeCommands(f)
    scripted_landing(f, cmds)
    asyncio.run(f._land())
    assert cmds.modes == [(Px4Mode.LAND, 5)]
    assert not f.streaming and f._landed_seen and f.phase == "landed"


def test_land_fails_when_the_disarm_was_not_a_landing() -> None:
    f = airborne("hold")
    f.tracker.last = estimate(10.0, z=2.0)
    cmds = FakeCommands(f)
    scripted_landing(f, cmds, end_height_m=4.0)
    with pytest.raises(FlightError, match="disarmed during LAND"):
        asyncio.run(f._land())
    assert not f._landed_seen


@pytest.mark.parametrize("start_z_m, late_s, fails, limit", [
    (10.0, 29.9, False, "30"), (10.0, 30.1, True, "30"),  # from 3 m: 3 / 0.3 + 20 = 30 s
    (6.5, 19.9, False, "20"), (6.5, 20.1, True, "20"),  # below the take-off point: height 0
])
def test_land_waits_height_over_0_3_m_s_plus_20_s_of_autopilot_time(
        start_z_m: float, late_s: float, fails: bool, limit: str) -> None:
    """LAND waits the height (above the take-off point, at least 0) over 0.3 m/s plus 20 s of
    the autopilot's clock, then "not disarmed"."""
    f = airborne("hold")
    f.origin_enu_m = np.array([0.0, 0.0, 7.0])
    f.tracker.last = estimate(10.0, z=start_z_m)
    cmds = FakeCommands(f)

    def late() -> None:
        e = estimate(10.0 + late_s, z=7.0)
        f.tracker.last = e
        f._on_estimate(e)

    def disarm() -> None:
        beat(f, armed=True, mode=Px4Mode.LAND)
        beat(f, armed=False, mode=Px4Mode.LAND, landed_state=1)

    cmds.on_land = [late, disarm]  # the supervisor judges the late estimate before the disarm
    if fails:
        with pytest.raises(FlightError, match=f"not disarmed {limit} s"):
            asyncio.run(f._land())
    else:
        asyncio.run(f._land())
        assert f._landed_seen


def test_a_disarm_before_any_armed_heartbeat_in_land_is_not_a_landing() -> None:
    """LAND starts with no window: a disarm at its first heartbeat (a kill switch as LAND was
    commanded) is a failure, even after an earlier LAND's window was on the ground."""
    f = airborne("hold")
    f.tracker.last = estimate(10.0, z=0.0)
    f._ground_window = f._detector_on_ground = True  # as an earlier LAND left them
    cmds = FakeCommands(f)
    cmds.on_land = [lambda: beat(f, armed=False, mode=Px4Mode.LAND, landed_state=1)]
    with pytest.raises(FlightError, match="disarmed during LAND"):
        asyncio.run(f._land())
    assert not f._landed_seen




def test_land_without_any_estimate_still_waits_for_the_disarm() -> None:
    """A recovery can land a vehicle whose estimate never came (armed by someone else, no
    stream): no height to wait on, the disarm is judged all the same."""
    f = flight()
    f.link.state.armed, f._armed_last = True, True
    cmds = FakeCommands(f)
    cmds.on_land = [lambda: beat(f, armed=False, mode=Px4Mode.LAND, landed_state=1)]
    with pytest.raises(FlightError, match="disarmed during LAND at t -inf s, nan m above"):
        asyncio.run(f._land())


def test_the_wait_for_the_disarm_is_bounded_on_our_clock_when_telemetry_stops(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """No estimate comes after LAND (the autopilot's clock stopped): the wait ends on ours
    (LANDING_TIMEOUT_WALL_S, here 0 s), never hangs."""
    import offboard.app as app
    monkeypatch.setattr(app, "LANDING_TIMEOUT_WALL_S", 0.0)
    f = airborne("hold")
    f.tracker.last = estimate(10.0, z=2.0)
    FakeCommands(f)  # nothing comes after LAND (its guard fails a wait without a bound)
    with pytest.raises(FlightError, match="^timed out after 0 s waiting for landing and "
                       "disarm$"):
        asyncio.run(f._land())


def test_a_disarm_the_heartbeat_did_not_judge_is_not_a_landing() -> None:
    f = airborne("hold")
    f.tracker.last = estimate(10.0, z=2.0)
    cmds = FakeCommands(f)

    def disarmed() -> None:  # the state says disarmed, no heartbeat judged it a landing
        f.link.state.armed = False
        f._wake.set()

    cmds.on_land = [disarmed]
    with pytest.raises(FlightError, match="^disarmed during LAND, not seen on the ground$"):
        asyncio.run(f._land())


def test_a_plan_flown_on_the_ground_or_without_tracking_fails() -> None:
    f = flight(takeoff_alt_m=2.0)
    f._max_height_m, f.stats.track_steps = 1.0, 1  # half the take-off height: flown
    f._check_flown(None)  # type: ignore[arg-type]
    f._max_height_m = 0.99
    with pytest.raises(FlightError, match="never left the ground: 0.99 m"):
        f._check_flown(None)  # type: ignore[arg-type]
    f._max_height_m, f.stats.track_steps = 2.0, 0
    with pytest.raises(FlightError, match="never tracked"):
        f._check_flown(None)  # type: ignore[arg-type]


def test_set_mode_records_the_request_and_never_fights_once_hands_off() -> None:
    f = flight()
    cmds = FakeCommands(f)
    asyncio.run(f._set_mode(Px4Mode.OFFBOARD, retries=5))
    asyncio.run(f._set_mode(Px4Mode.HOLD))
    assert cmds.modes == [(Px4Mode.OFFBOARD, 5), (Px4Mode.HOLD, 3)]
    assert f._modes_requested == {Px4Mode.OFFBOARD, Px4Mode.HOLD}
    f._hands_off = True
    with pytest.raises(FlightError, match="someone else has the vehicle"):
        asyncio.run(f._set_mode(Px4Mode.LAND))
    f._abort = "the pilot took over"
    with pytest.raises(FlightError, match="the pilot took over"):
        asyncio.run(f._set_mode(Px4Mode.LAND))
    assert len(cmds.modes) == 2


# -- the limits checked on every estimate ------------------------------------------------------


def test_the_tracking_error_limit_is_the_distance_in_three_axes() -> None:
    f = flight(max_error_m=5.0)
    ref = [1.0, 2.0, 3.0] + [0.0] * 9
    f._check_safety([4.0, 6.0, 3.0] + [0.0] * 9, ref)  # 3-4-0: exactly 5 m, not beyond
    assert f._abort is None
    for x in ([4.01, 6.0, 3.0], [1.0, 2.0, 8.01], [1.0, -3.01, 3.0], [-2.01, -2.0, 3.0]):
        g = flight(max_error_m=5.0)
        g._check_safety(x + [0.0] * 9, ref)
        assert g._abort is not None and g._abort.startswith("tracking lost"), (x, g._abort)


def test_the_geofence_is_from_the_take_off_point_and_its_faces_are_inside() -> None:
    lo, hi = (-10.0, -20.0, -1.0), (30.0, 40.0, 50.0)
    origin = np.array([100.0, 200.0, 300.0])
    for axis in range(3):
        for bound, inside in ((lo[axis], True), (hi[axis], True), (lo[axis] - 0.01, False),
                              (hi[axis] + 0.01, False)):
            f = flight(geofence_min_enu_m=lo, geofence_max_enu_m=hi, max_error_m=1e9)
            f.origin_enu_m = origin
            x = [float(v) for v in origin] + [0.0] * 9
            x[axis] += bound
            f._check_safety(x, x)
            assert (f._abort is None) is inside, (axis, bound, f._abort)
            if not inside:
                assert f._abort is not None and f._abort.startswith("geofence: position")
    f = flight(geofence_min_enu_m=lo, geofence_max_enu_m=hi, max_error_m=1e9)
    f._check_safety([30.0123, -0.4567, 2.0] + [0.0] * 9, [0.0] * 12)
    assert f._abort == ("geofence: position [30.01, -0.46, 2.0] m from take-off is outside "
                        "[-10.0, -20.0, -1.0]..[30.0, 40.0, 50.0]")


@pytest.mark.parametrize("phi_deg, theta_deg", [(50.5, 0.0), (0.0, 50.5), (-50.5, 0.0),
                                                (0.0, -50.5), (38.0, 38.0), (170.0, 0.0)])
def test_a_tilt_over_the_limit_plus_15_deg_ends_the_flight(phi_deg: float,
                                                            theta_deg: float) -> None:
    f = flight(max_tilt_rad=math.radians(35.0))
    x = [0.0] * 12
    x[S.PHI], x[S.THETA] = math.radians(phi_deg), math.radians(theta_deg)
    f._check_safety(x, x)
    assert f._abort is not None and f._abort.startswith("tilt ")
    assert "exceeds the limit 35 + 15 deg" in f._abort, f._abort


@pytest.mark.parametrize("phi_deg, theta_deg", [(49.5, 0.0), (0.0, -49.5), (30.0, 30.0),
                                                (0.0, 0.0)])
def test_a_tilt_within_the_limit_plus_15_deg_flies_on(phi_deg: float, theta_deg: float) -> None:
    f = flight(max_tilt_rad=math.radians(35.0))
    x = [0.0] * 12
    x[S.PHI], x[S.THETA] = math.radians(phi_deg), math.radians(theta_deg)
    f._check_safety(x, x)
    assert f._abort is None, f._abort


@pytest.mark.parametrize("age_s, streaming, stale", [(0.6, True, True), (0.4, True, False),
                                                    (5.0, False, False)])
def test_the_watchdog_ends_a_flight_whose_estimate_is_stale(
        monkeypatch: pytest.MonkeyPatch, age_s: float, streaming: bool, stale: bool) -> None:
    """The staleness is the time since the last estimate, against stale_s (0.5 s), while
    setpoints stream; the clock and the watchdog's period are the test's."""
    import offboard.app as app
    clock = FakeClock(1000.0)
    monkeypatch.setattr(app, "time", clock)
    monkeypatch.setattr(app, "asyncio", clock)
    f = flight(stale_s=0.5)
    f.streaming = streaming
    f._last_est_wall = 1000.0 - age_s

    async def run() -> None:
        task = asyncio.create_task(f._watchdog())
        await asyncio.sleep(0)
        assert not task.done()  # it watches as long as the flight lasts
        await clock.periods(3)
        task.cancel()

    asyncio.run(run())
    assert clock.durations and max(clock.durations) <= 0.05  # it looks every 50 ms
    if stale:
        assert f._abort is not None and f._abort.startswith(
            "state estimate stale for more than 0.5 s"), f._abort
        assert f._recovery == "hold" and not f.streaming
    else:
        assert f._abort is None and f.streaming is streaming


class FakeClock:
    """The app module's ``time`` and ``asyncio`` for the watchdog: a fixed monotonic time and
    a sleep that only yields, counting the watchdog's periods."""

    def __init__(self, now: float) -> None:
        self.now, self.slept = now, 0
        self.durations: list[float] = []  #: what each sleep asked for

    def monotonic(self) -> float:
        return self.now

    async def sleep(self, s: float) -> None:
        self.slept += 1
        self.durations.append(s)
        await asyncio.sleep(0)

    async def periods(self, n: int) -> None:
        """Until the task under test has slept n times; a task that stopped sleeping (it died)
        fails the test within a bounded number of loop turns instead of hanging it."""
        for _ in range(10_000):
            if self.slept > n:
                return
            await asyncio.sleep(0)
        raise AssertionError(f"the task slept {self.slept} times, not {n + 1}: it stopped")

    def __getattr__(self, name: str) -> Any:
        import time
        return getattr(asyncio, name, None) or getattr(time, name)


# -- what is sent --------------------------------------------------------------------------------


class Sent:
    def __init__(self, f: Flight) -> None:
        self.msgs: list[Any] = []
        f.ep.send = lambda msg: self.msgs.append(msg) or True  # type: ignore[method-assign]


def test_a_setpoint_goes_out_whole_to_the_autopilot() -> None:
    f = flight()
    f.link.state.sysid, f.link.state.compid = 7, 9
    sent = Sent(f)
    q = (0.9, 0.1, -0.2, 0.3)
    f._send(AttitudeSetpoint(0b111, q, (0.4, -0.5, 0.6), 0.55), 4294967.2961)
    sync, m = sent.msgs  # the link's delay asked just before the setpoint (TIMESYNC_PERIOD_S)
    assert sync.get_type() == "TIMESYNC" and sync.tc1 == 0
    assert m.get_type() == "SET_ATTITUDE_TARGET"
    assert (m.target_system, m.target_component, m.type_mask) == (7, 9, 0b111)
    assert m.time_boot_ms == int(4294967.2961 * 1e3) & 0xFFFFFFFF == 0  # wraps at 2^32 ms
    assert list(m.q) == list(q) and m.thrust == 0.55
    assert (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate) == (0.4, -0.5, 0.6)
    assert f.stats.setpoints_sent == 1 and f._abort is None


@pytest.mark.parametrize("bad", ["q", "rates", "thrust"])
def test_a_non_finite_setpoint_is_never_sent(bad: str) -> None:
    f = flight()
    sent = Sent(f)
    q, rates, thrust = [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.5
    if bad == "q":
        q[2] = math.nan
    elif bad == "rates":
        rates[1] = math.inf
    else:
        thrust = math.nan
    f._send(AttitudeSetpoint(0, tuple(q), tuple(rates), thrust), 1.0)  # type: ignore[arg-type]
    assert sent.msgs == [] and f.stats.setpoints_sent == 0
    assert f._abort == "refused to send a non-finite setpoint"


# -- connecting ------------------------------------------------------------------------------------


def connect(f: Flight, *, autopilot: int = 12, hover: float = 0.5,
            fail_heartbeat: bool = False) -> list[str]:
    """_connect against a scripted autopilot; returns what it did."""
    did: list[str] = []

    async def wait_heartbeat(timeout_s: float) -> AutopilotState:
        did.append(f"wait {timeout_s:g}")
        if fail_heartbeat:
            raise FlightError("no autopilot HEARTBEAT")
        f.link.state.autopilot = autopilot
        return f.link.state

    async def read_param(name: str, **_: Any) -> float:
        did.append(f"read {name}")
        return hover

    async def streams() -> None:
        did.append("set streams")

    async def listen() -> None:
        did.append("listen")

    f.link.wait_heartbeat = wait_heartbeat  # type: ignore[method-assign]
    f.link.read_param = read_param  # type: ignore[method-assign]
    f._set_streams = streams  # type: ignore[method-assign]
    f._pick_streamed_estimate = listen  # type: ignore[method-assign]
    asyncio.run(f._connect())
    return did


def test_connect_sets_the_streams_on_a_dedicated_link_and_reads_mpc_thr_hover() -> None:
    f = flight(dedicated_link=True, heartbeat_timeout_s=7.0)
    assert connect(f, hover=0.31) == ["wait 7", "set streams", "read MPC_THR_HOVER"]
    assert f.hover_thrust == 0.31
    g = flight(hover_thrust=0.4)  # given: not read; a shared link is listened to
    assert connect(g, hover=0.9) == ["wait 15", "listen"]
    assert g.hover_thrust == 0.4


@pytest.mark.parametrize("value", [0.05, 0.95, 0.0, 1.0, math.nan, math.inf])
def test_an_unusable_mpc_thr_hover_is_refused(value: float) -> None:
    with pytest.raises(FlightError, match="is not a usable hover thrust"):
        connect(flight(), hover=value)


@pytest.mark.parametrize("autopilot, needle", [(3, "ArduPilot detected"),
                                               (0, "autopilot type 0 is not PX4"),
                                               (8, "autopilot type 8 is not PX4")])
def test_only_px4_is_flown(autopilot: int, needle: str) -> None:
    f = flight(dedicated_link=True)
    with pytest.raises(FlightError, match=needle):
        connect(f, autopilot=autopilot)


def test_no_heartbeat_on_a_signed_link_says_what_signing_rejected() -> None:
    with pytest.raises(FlightError) as info:
        connect(flight(), fail_heartbeat=True)  # an unsigned link: nothing to add
    assert str(info.value) == "no autopilot HEARTBEAT"
    f = flight()
    f.ep.enable_signing(bytes(range(32)))
    c = f.ep.signing.counters  # type: ignore[union-attr]
    with pytest.raises(FlightError) as info:
        connect(f, fail_heartbeat=True)
    assert str(info.value) == "no autopilot HEARTBEAT"  # nothing rejected: nothing to say
    c.unsigned_rejected, c.bad_signature = 3, 0
    with pytest.raises(FlightError) as info:
        connect(f, fail_heartbeat=True)
    assert str(info.value).endswith(
        " (3 unsigned and 0 badly signed messages were rejected: does the autopilot sign, "
        "with this key?)")
    c.unsigned_rejected, c.bad_signature = 0, 2
    with pytest.raises(FlightError, match="0 unsigned and 2 badly signed"):
        connect(f, fail_heartbeat=True)


# -- the pre-flight check ----------------------------------------------------------------------

from offboard.preflight import (PX4_LIMIT_DEFAULTS, CheckRow, FlightPlan,  # noqa: E402
                                check_plan, describe, envelope, flight_plan, table,
                                violations)
from trajectories import Helix, Lissajous, Sysid  # noqa: E402
from trajectories.shaping import base_clock  # noqa: E402

G = 9.81
#: reported limits, none of them PX4's default, so that a limit read from the wrong place shows
REPORTED = {"MPC_TILTMAX_AIR": 30.0, "MPC_XY_VEL_MAX": 7.0, "MPC_Z_VEL_MAX_UP": 2.5,
            "MPC_Z_VEL_MAX_DN": 1.2, "MC_YAWRATE_MAX": 90.0, "MPC_THR_MAX": 0.9}


def config(trajectory: Any = None, **kw: Any) -> FlightConfig:
    return FlightConfig(trajectory=trajectory or Helix(), vehicle=default_vehicle(), **kw)


def plan_of(cfg: FlightConfig, origin: Any = (0.0, 0.0, 0.0), yaw0: float = 0.0,
            t0: float = 10.0) -> FlightPlan:
    return flight_plan(cfg.trajectory, origin_enu_m=np.asarray(origin, dtype=float),
                       yaw0_rad=yaw0, t0_s=t0, takeoff_alt_m=cfg.takeoff_alt_m,
                       takeoff_speed_m_s=cfg.takeoff_speed_m_s, duration_s=cfg.duration_s,
                       ramp_s=cfg.ramp_s, hold_s=cfg.hold_s)


def rows_of(cfg: FlightConfig, params: dict[str, float] | None = None,
            origin: Any = (0.0, 0.0, 0.0), hover: float = 0.5,
            excitation: Sysid | None = None) -> dict[str, CheckRow]:
    veh = cfg.vehicle.vehicle
    rows = check_plan(plan_of(cfg, origin), envelope(cfg, params or {}), mass_kg=veh.mass_kg,
                      gravity_m_s2=veh.gravity_m_s2, hover_thrust=hover,
                      origin_enu_m=np.asarray(origin, dtype=float), excitation=excitation)
    return {r.name: r for r in rows}


def test_the_envelope_takes_each_limit_the_autopilot_reports() -> None:
    cfg = config(max_tilt_rad=math.radians(25.0), thrust_margin=0.7, min_height_m=0.8,
                 geofence_min_enu_m=(-5.0, -6.0, -0.5), geofence_max_enu_m=(7.0, 8.0, 9.0))
    env = envelope(cfg, REPORTED)
    assert env.autopilot_tilt_rad == pytest.approx(math.radians(30.0))
    assert env.max_tilt_rad == pytest.approx(math.radians(25.0))
    assert (env.max_speed_xy_m_s, env.max_speed_up_m_s, env.max_speed_down_m_s) == (7.0, 2.5,
                                                                                    1.2)
    assert env.max_yaw_rate_rad_s == pytest.approx(math.radians(90.0))
    assert env.max_thrust_norm == 0.9
    assert env.max_thrust_n == pytest.approx(0.7 * 4.0 * cfg.vehicle.vehicle.rotor_force_max_n)
    assert env.min_height_m == 0.8
    assert env.geofence_min_enu_m == (-5.0, -6.0, -0.5)
    assert env.geofence_max_enu_m == (7.0, 8.0, 9.0)
    one = envelope(cfg, {"MPC_XY_VEL_MAX": 3.0})  # the rest: PX4's defaults
    assert one.max_speed_xy_m_s == 3.0 and one.max_speed_up_m_s == 3.0
    assert one.autopilot_tilt_rad == pytest.approx(math.radians(45.0))


def test_without_answers_the_check_holds_px4s_defaults() -> None:
    env = envelope(config(), {})
    assert PX4_LIMIT_DEFAULTS == {"MPC_TILTMAX_AIR": 45.0, "MPC_XY_VEL_MAX": 12.0,
                                  "MPC_Z_VEL_MAX_UP": 3.0, "MPC_Z_VEL_MAX_DN": 1.5,
                                  "MC_YAWRATE_MAX": 200.0, "MPC_THR_MAX": 1.0}
    assert (env.max_speed_xy_m_s, env.max_speed_up_m_s, env.max_speed_down_m_s,
            env.max_thrust_norm) == (12.0, 3.0, 1.5, 1.0)
    assert env.max_yaw_rate_rad_s == pytest.approx(math.radians(200.0))
    assert env.autopilot_tilt_rad == pytest.approx(math.radians(45.0))


def oracle(plan: FlightPlan, cfg: FlightConfig, params: dict[str, float], origin: Any,
           hover: float) -> dict[str, tuple[float, float, bool, Any]]:
    """The check recomputed point by point (plan.point, plain floats): per row its peak, its
    limit, whether it is a floor, and the value as a function of the row's time."""
    env = envelope(cfg, params)
    veh = cfg.vehicle.vehicle
    tl = min(env.max_tilt_rad, env.autopilot_tilt_rad)
    n = int(round((plan.end_s - plan.t0_s) * 100.0)) + 1
    ts = [plan.t0_s + i / 100.0 for i in range(n)]
    pts = {round(t - plan.t0_s, 6): plan.point(t) for t in ts}

    def f(p: Any) -> tuple[float, float, float]:
        a = p.acc_enu_m_s2
        return a[0], a[1], a[2] + G

    def norm(v: Any) -> float:
        return math.sqrt(sum(c * c for c in v))

    def tilt(p: Any) -> float:
        fx, fy, fz = f(p)
        return math.pi if fz <= 0 else math.acos(min(1.0, fz / norm((fx, fy, fz))))

    def rel(p: Any, axis: int) -> float:
        return p.pos_enu_m[axis] - origin[axis]

    lo, hi = cfg.geofence_min_enu_m, cfg.geofence_max_enu_m
    funcs: dict[str, tuple[Any, float, bool]] = {
        "tilt": (lambda p: math.degrees(tilt(p)), math.degrees(tl), False),
        "collective thrust": (lambda p: veh.mass_kg * norm(f(p)), env.max_thrust_n, False),
        "thrust command": (lambda p: hover * norm(f(p)) / G, env.max_thrust_norm, False),
        "horizontal speed": (lambda p: math.hypot(*p.vel_enu_m_s[:2]), env.max_speed_xy_m_s,
                             False),
        "climb speed": (lambda p: p.vel_enu_m_s[2], env.max_speed_up_m_s, False),
        "descent speed": (lambda p: -p.vel_enu_m_s[2], env.max_speed_down_m_s, False),
        "yaw rate": (lambda p: math.degrees(abs(p.yaw_rate_rad_s)),
                     math.degrees(env.max_yaw_rate_rad_s), False),
    }
    for axis, name in enumerate("ENU"):
        funcs[f"geofence {name} max"] = (lambda p, a=axis: rel(p, a), hi[axis], False)
        funcs[f"geofence {name} min"] = (lambda p, a=axis: rel(p, a), lo[axis], True)
    out: dict[str, tuple[float, float, bool, Any]] = {}
    for name, (fn, limit, low) in funcs.items():
        values = [fn(p) for p in pts.values()]
        out[name] = ((min if low else max)(values), limit, low,
                     lambda t, fn=fn: fn(pts[round(t, 6)]))
    after = [p for t, p in pts.items() if t + plan.t0_s >= plan.takeoff_end_s]
    out["height above take-off"] = (min(rel(p, 2) for p in after), cfg.min_height_m, True,
                                    lambda t: rel(pts[round(t, 6)], 2))

    def acc_margin(p: Any) -> float:
        return math.hypot(*p.acc_enu_m_s2[:2]) - max(f(p)[2], 0.0) * math.tan(tl)

    worst = max(pts.values(), key=acc_margin)
    out["horizontal acceleration"] = (math.hypot(*worst.acc_enu_m_s2[:2]),
                                      max(f(worst)[2], 0.0) * math.tan(tl), False,
                                      lambda t: math.hypot(*pts[round(t, 6)].acc_enu_m_s2[:2]))
    return out


@pytest.mark.parametrize("case", ["helix", "lissajous fast", "descending tight fence"])
def test_every_row_of_the_check_is_the_plans_peak_against_its_limit(case: str) -> None:
    origin = (4.0, -3.0, 100.0)  # the take-off point is not the origin of the frame
    if case == "helix":
        cfg, params = config(Helix(), duration_s=20.0), REPORTED
    elif case == "lissajous fast":
        cfg, params = config(Lissajous(time_scale=0.6), duration_s=15.0, hold_s=2.0), {}
    else:
        cfg = config(Helix(radius_m=2.0, climb_rate_m_s=-0.3, start_pos_enu_m=(0.0, 0.0, 6.0)),
                     duration_s=12.0, takeoff_alt_m=6.0, geofence_min_enu_m=(-1.0, -2.5, 0.5),
                     geofence_max_enu_m=(1.5, 2.0, 5.0), min_height_m=2.5,
                     max_tilt_rad=math.radians(10.0))
        params = {"MPC_Z_VEL_MAX_DN": 0.2, "MPC_TILTMAX_AIR": 8.0}
    plan = plan_of(cfg, origin)
    rows = rows_of(cfg, params, origin, hover=0.45)
    expected = oracle(plan, cfg, params, origin, hover=0.45)
    assert set(rows) == set(expected)
    for name, (value, limit, low, at) in expected.items():
        r = rows[name]
        assert r.low is low, name
        assert r.value == pytest.approx(value, rel=1e-6, abs=1e-6), name
        assert r.limit == pytest.approx(limit, rel=1e-9, abs=1e-9), name
        assert at(r.t_s) == pytest.approx(r.value, rel=1e-6, abs=1e-6), (name, r.t_s)
    bad = {r.name for r in violations(list(rows.values()))}
    assert bad == {n for n, (v, lim, low, _) in expected.items()
                   if (v < lim if low else v > lim)}, bad
    if case == "descending tight fence":  # each lower bound, the descent and the floor
        assert bad == {"descent speed", "geofence E min", "geofence U min", "geofence U max",
                       "height above take-off"}, bad


def test_the_tilt_limit_is_the_tighter_of_the_apps_and_mpc_tiltmax_air() -> None:
    cfg = config(Lissajous(time_scale=0.3), max_tilt_rad=math.radians(35.0))
    tilt = rows_of(cfg, {})["tilt"]
    assert tilt.limit == pytest.approx(35.0) and tilt.ok, tilt
    assert 25.0 < tilt.value < 35.0
    tight = rows_of(cfg, {"MPC_TILTMAX_AIR": tilt.value - 1.0})
    assert tight["tilt"].limit == pytest.approx(tilt.value - 1.0) and not tight["tilt"].ok
    assert "tilt" in {r.name for r in violations(list(tight.values()))}
    assert not rows_of(cfg, {"MPC_TILTMAX_AIR": 80.0})["tilt"].limit > 35.0


@pytest.mark.parametrize("param, row", [("MPC_XY_VEL_MAX", "horizontal speed"),
                                        ("MPC_Z_VEL_MAX_UP", "climb speed"),
                                        ("MC_YAWRATE_MAX", "yaw rate"),
                                        ("MPC_THR_MAX", "thrust command"),
                                        ("MPC_TILTMAX_AIR", "tilt")])
def test_a_plan_over_a_reported_limit_is_refused(param: str, row: str) -> None:
    """A plan within PX4's defaults, against an autopilot that reports 10 % under its peak."""
    cfg = config(Helix(climb_rate_m_s=0.5, yaw_rate_rad_s=0.8), duration_s=20.0)
    ok = rows_of(cfg, {})
    assert not violations(list(ok.values()))
    refused = rows_of(cfg, {param: 0.9 * ok[row].value})
    bad = [r.name for r in violations(list(refused.values()))]
    # the tilt limit also bounds the horizontal acceleration at the thrust then asked for
    assert bad == (["horizontal acceleration", "tilt"] if row == "tilt" else [row]), bad


def test_the_check_covers_the_hold_and_the_take_off() -> None:
    """The plan is sampled from the take-off's start to the hold's end."""
    cfg = config(Helix(), duration_s=10.0, hold_s=4.0)
    plan = plan_of(cfg)
    rows = rows_of(cfg)
    assert not violations(list(rows.values()))
    assert plan.end_s == pytest.approx(plan.track.rest_s + 4.0)
    assert plan.takeoff_end_s == pytest.approx(plan.track_start_s - 1.0)
    assert max(r.t_s for r in rows.values()) <= plan.end_s - plan.t0_s + 1e-9
    assert rows["climb speed"].t_s < plan.takeoff_end_s - plan.t0_s  # the take-off's climb
    # the floor is judged once the take-off is done, never on the ground before it
    assert rows["height above take-off"].t_s >= plan.takeoff_end_s - plan.t0_s - 1e-9
    assert rows["height above take-off"].value == pytest.approx(2.0, abs=0.05)


def test_the_plan_climbs_from_the_take_off_point_to_the_trajectorys_start() -> None:
    origin = np.array([4.0, -3.0, 100.0])
    cfg = config(Helix(start_pos_enu_m=(9.0, 9.0, 9.0), phase_rad=0.0), takeoff_alt_m=5.0,
                 takeoff_speed_m_s=0.5)
    plan = plan_of(cfg, origin, yaw0=3.0, t0=20.0)
    first = plan.point(20.0)
    assert first.pos_enu_m == pytest.approx(tuple(origin)) and first.yaw_rad == pytest.approx(
        3.0)
    assert first.vel_enu_m_s == pytest.approx((0.0, 0.0, 0.0))
    climb_s = 5.0 / 0.5  # above the 3 s minimum
    assert plan.track_start_s == pytest.approx(20.0 + climb_s + 1.0)
    top = plan.point(20.0 + climb_s)
    start = cfg.trajectory.sample(0.0)
    assert top.pos_enu_m == pytest.approx((4.0, -3.0, 105.0))
    assert top.vel_enu_m_s == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    heading = 3.0 + math.remainder(float(start.yaw_rad) - 3.0, 2 * math.pi)
    assert top.yaw_rad == pytest.approx(heading)  # the shortest turn from the take-off heading
    track = plan.point(plan.track_start_s)
    assert track.pos_enu_m == pytest.approx((4.0, -3.0, 105.0))
    assert plan.track.rest_s >= plan.track_start_s + cfg.duration_s
    short = plan_of(config(Hover((0.0, 0.0, 1.0)), takeoff_alt_m=1.0), origin, t0=0.0)
    assert short.track_start_s == pytest.approx(3.0 + 1.0)  # at least 3 s to climb
    s = plan.sample(np.array([plan.track_start_s - 0.5, plan.track_start_s + 0.5]))
    for i, t in enumerate((plan.track_start_s - 0.5, plan.track_start_s + 0.5)):
        p = plan.point(t)
        for got, want in ((s.pos_enu_m[i], p.pos_enu_m), (s.vel_enu_m_s[i], p.vel_enu_m_s),
                          (s.acc_enu_m_s2[i], p.acc_enu_m_s2),
                          (s.jerk_enu_m_s3[i], p.jerk_enu_m_s3)):
            assert tuple(got) == pytest.approx(want, abs=1e-9)
        assert float(s.yaw_rad[i]) == pytest.approx(p.yaw_rad)
        assert float(s.yaw_rate_rad_s[i]) == pytest.approx(p.yaw_rate_rad_s)


def test_a_non_finite_reference_is_a_violation() -> None:
    row = CheckRow("finite reference", 0.0, 1.0, "", 0.0, "the trajectory", True)
    assert violations([row]) == [row]
    inf_floor = CheckRow("height", math.inf, 0.5, "m", 0.0, "x", low=True)
    nan = CheckRow("tilt", math.nan, 35.0, "deg", 0.0, "x")
    fine = CheckRow("tilt", 10.0, 35.0, "deg", 0.0, "x")
    assert violations([fine, inf_floor, nan]) == [inf_floor, nan]


def test_an_excitation_is_held_to_half_the_tilt_and_inside_the_fence() -> None:
    sysid = Sysid(pos_enu_m=(0.0, 0.0, 2.0))
    cfg = config(sysid, duration_s=sysid.duration_s, geofence_min_enu_m=(-3.0, -4.0, -1.0),
                 geofence_max_enu_m=(5.0, 6.0, 2.5))
    origin = (1.0, 2.0, 50.0)
    rows = rows_of(cfg, REPORTED, origin, hover=0.4, excitation=sysid)
    plan = plan_of(cfg, origin)
    hor, ver = sysid.excursion_bound_m(G)
    after = [plan.point(plan.t0_s + i / 100.0) for i in range(
        int(round((plan.end_s - plan.t0_s) * 100.0)) + 1)
        if plan.t0_s + i / 100.0 >= plan.takeoff_end_s]
    rel = [tuple(p.pos_enu_m[a] - origin[a] for a in range(3)) for p in after]
    room = min(min(r[0] + 3.0, r[1] + 4.0, 5.0 - r[0], 6.0 - r[1]) for r in rel)
    tl = math.degrees(min(cfg.max_tilt_rad, math.radians(30.0)))
    want = {
        "excitation tilt": (math.degrees(max(sysid.peak("roll"), sysid.peak("pitch"))),
                            tl / 2.0, False),
        "excitation thrust command": (0.4 * (1.0 + sysid.peak("thrust")), 0.9, False),
        "excitation horizontal excursion": (hor, room, False),
        "excitation height": (min(r[2] for r in rel) - ver, cfg.min_height_m, True),
        "excitation top": (max(r[2] for r in rel) + ver, 2.5, False),
    }
    for name, (value, limit, low) in want.items():
        r = rows[name]
        assert (r.value, r.limit, r.low) == (pytest.approx(value, abs=1e-6),
                                             pytest.approx(limit, abs=1e-6), low), name
    assert "excitation top" in {r.name for r in violations(list(rows.values()))}


def test_a_violation_reads_as_value_limit_time_and_source() -> None:
    high = CheckRow("tilt", 41.26, 35.0, "deg", 12.345, "max_tilt_deg, MPC_TILTMAX_AIR")
    assert describe(high) == ("pre-flight check: tilt 41.3 deg at t = 12.35 s is above the "
                              "limit 35 deg (max_tilt_deg, MPC_TILTMAX_AIR)")
    low = CheckRow("height above take-off", -5.0, 0.5, "m", 3.0, "min_height_m", low=True,
                   where="CSV t = 2.00 s, near line 4 of down.csv")
    assert describe(low) == ("pre-flight check: height above take-off -5 m at t = 3.00 s of "
                             "the flight (CSV t = 2.00 s, near line 4 of down.csv) is below "
                             "the limit 0.5 m (min_height_m)")
    assert describe(CheckRow("thrust command", 1.2, 1.0, "", 0.5, "MPC_THR_MAX")) == (
        "pre-flight check: thrust command 1.2 at t = 0.50 s is above the limit 1 (MPC_THR_MAX)")
    assert table([high, low]).splitlines() == [
        "| check | peak | limit | unit | at t s | limit from | ok |",
        "|---|---|---|---|---|---|---|",
        "| tilt | 41.26 | <= 35 | deg | 12.35 | max_tilt_deg, MPC_TILTMAX_AIR | NO |",
        "| height above take-off | -5 | >= 0.5 | m | 3.00 | min_height_m | NO |"]


def test_a_row_after_the_take_off_says_the_trajectorys_own_time() -> None:
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Told(Helix):
        def describe_time(self, s: float) -> str:
            return f"own t = {s:.2f}"

    cfg = config(Told(), duration_s=20.0)
    plan = plan_of(cfg)
    for r in rows_of(cfg).values():
        t = plan.t0_s + r.t_s
        want = "" if t < plan.track_start_s else f"own t = {base_clock(plan.track, t)[1]:.2f}"
        assert r.where == want, (r.name, r.t_s)
    assert any(r.where for r in rows_of(cfg).values())


# -- signing: replays, bad signatures, the unsigned allow-list ---------------------------------

from mavio.signing import (CLIENT_UNSIGNED_ALLOWED, NEW_STREAM_WINDOW,  # noqa: E402
                           PX4_UNSIGNED_ALLOWED, SAVE_EVERY_S, STORED_MARGIN, TIMESTAMP_LIMIT,
                           SigningError, now_timestamp)

KEY = bytes(range(32))
WRONG_KEY = bytes(range(1, 33))
SENDER = ("127.0.0.1", 40001)


def signed_endpoint(unsigned_allowed: Any = CLIENT_UNSIGNED_ALLOWED, **kw: Any) -> Endpoint:
    """A signing endpoint that is never opened: frames are handed to it as datagrams."""
    ep = Endpoint(parse_url(kw.pop("url", "udpin:127.0.0.1:0")), source_system=1,
                  source_component=191, **kw)
    ep.enable_signing(KEY, unsigned_allowed=unsigned_allowed)
    return ep


def signed(msg: Any, stamp: int | None, *, key: bytes = KEY, sysid: int = 1,
           compid: int = 1, link_id: int = 0) -> bytes:
    """msg as a frame of system sysid: signed with key at stamp, or unsigned (stamp None)."""
    mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if stamp is not None:
        mav.signing.secret_key, mav.signing.link_id = key, link_id
        mav.signing.sign_outgoing, mav.signing.timestamp = True, stamp
    return bytes(msg.pack(mav))


def status(text: str = "x") -> Any:
    return M.MAVLink_statustext_message(M.MAV_SEVERITY_INFO, text.encode())


def heartbeat_msg(armed: bool = False) -> Any:
    return M.MAVLink_heartbeat_message(
        M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4,
        M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0),
        Px4Mode.POSCTL.custom_mode, M.MAV_STATE_STANDBY, 3)


def delivered(ep: Endpoint, data: bytes, source: tuple[str, int] = SENDER) -> list[str]:
    """The message types the endpoint delivers from one datagram."""
    ep._datagram(data, source)
    out = []
    while (m := ep.recv_nowait()) is not None:
        out.append(m.get_type())
    return out


def counters(ep: Endpoint) -> dict[str, int]:
    assert ep.signing is not None
    return ep.signing.counters.as_dict()


def test_a_frame_again_or_at_the_streams_last_timestamp_is_a_replay_and_dropped() -> None:
    ep = signed_endpoint()
    t = ep.mav.signing.timestamp
    first = signed(status("a"), t + 10)
    assert delivered(ep, first) == ["STATUSTEXT"]
    assert delivered(ep, first) == []  # the same frame again
    assert delivered(ep, signed(status("b"), t + 10)) == []  # another, at the same timestamp
    assert delivered(ep, signed(status("c"), t + 5)) == []  # older
    assert counters(ep) == {"signed_accepted": 1, "unsigned_accepted": 0,
                            "unsigned_rejected": 0, "bad_signature": 0, "replay": 3}
    assert delivered(ep, signed(status("d"), t + 11)) == ["STATUSTEXT"]
    assert counters(ep)["signed_accepted"] == 2
    assert ep.stats.bad_frames == 0  # signing's rejections are its own, not garbage


def test_each_stream_has_its_own_timestamps() -> None:
    """A stream is (link id, system, component): another's later frames do not age this one."""
    ep = signed_endpoint()
    t = ep.mav.signing.timestamp
    assert delivered(ep, signed(status(), t + 100, sysid=1)) == ["STATUSTEXT"]
    assert delivered(ep, signed(status(), t + 50, sysid=2)) == ["STATUSTEXT"]
    assert delivered(ep, signed(status(), t + 60, compid=2)) == ["STATUSTEXT"]
    assert delivered(ep, signed(status(), t + 70, link_id=3)) == ["STATUSTEXT"]
    assert delivered(ep, signed(status(), t + 100, sysid=2)) == ["STATUSTEXT"]
    assert counters(ep)["replay"] == 0


def test_a_bad_signature_neither_moves_nor_opens_a_stream() -> None:
    ep = signed_endpoint()
    t = ep.mav.signing.timestamp
    assert delivered(ep, signed(status(), t + 100)) == ["STATUSTEXT"]
    assert delivered(ep, signed(status(), t + 900, key=WRONG_KEY)) == []  # forged, far ahead
    assert delivered(ep, signed(status(), t + 200)) == ["STATUSTEXT"]  # not taken for a replay
    assert delivered(ep, signed(status(), t + 900, key=WRONG_KEY, sysid=7)) == []  # a new one
    assert delivered(ep, signed(status(), t + 50, sysid=7)) == ["STATUSTEXT"]
    assert counters(ep) == {"signed_accepted": 3, "unsigned_accepted": 0,
                            "unsigned_rejected": 0, "bad_signature": 2, "replay": 0}


def test_a_new_stream_a_minute_behind_is_accepted_and_older_is_a_replay() -> None:
    ep = signed_endpoint()
    t = ep.mav.signing.timestamp
    assert NEW_STREAM_WINDOW == 60 * 100_000  # one minute of 10 us units
    assert delivered(ep, signed(status(), t - NEW_STREAM_WINDOW - 1, sysid=3)) == []
    assert counters(ep)["replay"] == 1 and counters(ep)["bad_signature"] == 0
    assert delivered(ep, signed(status(), t - NEW_STREAM_WINDOW, sysid=4)) == ["STATUSTEXT"]
    assert counters(ep)["signed_accepted"] == 1


def test_the_app_takes_no_unsigned_heartbeat_on_a_signed_link() -> None:
    """A forged, unsigned HEARTBEAT could say disarmed or another mode: the app's allow-list
    (CLIENT_UNSIGNED_ALLOWED) is the radio's status only."""
    assert CLIENT_UNSIGNED_ALLOWED == {M.MAVLINK_MSG_ID_RADIO_STATUS}
    ep = signed_endpoint(CLIENT_UNSIGNED_ALLOWED)
    assert delivered(ep, signed(heartbeat_msg(), None)) == []
    radio = M.MAVLink_radio_status_message(200, 180, 90, 50, 40, 0, 0)
    assert delivered(ep, signed(radio, None)) == ["RADIO_STATUS"]
    assert counters(ep) == {"signed_accepted": 0, "unsigned_accepted": 1,
                            "unsigned_rejected": 1, "bad_signature": 0, "replay": 0}
    f = airborne("track")  # the app's flight on such a link: its state does not move
    f.ep = ep
    ep._datagram(signed(heartbeat_msg(armed=False), None), SENDER)
    assert ep.recv_nowait() is None and f.link.state.armed and f._abort is None


def test_px4s_allow_list_takes_its_four_messages_unsigned_and_no_other() -> None:
    assert PX4_UNSIGNED_ALLOWED == {M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_RADIO_STATUS,
                                    M.MAVLINK_MSG_ID_ADSB_VEHICLE, M.MAVLINK_MSG_ID_COLLISION}
    ep = signed_endpoint(PX4_UNSIGNED_ALLOWED)
    assert delivered(ep, signed(heartbeat_msg(), None)) == ["HEARTBEAT"]
    assert delivered(ep, signed(status(), None)) == []
    assert counters(ep)["unsigned_accepted"] == 1 and counters(ep)["unsigned_rejected"] == 1


def test_a_badly_signed_or_replayed_allowed_message_is_not_let_through_unsigned() -> None:
    ep = signed_endpoint(PX4_UNSIGNED_ALLOWED)
    t = ep.mav.signing.timestamp
    assert delivered(ep, signed(heartbeat_msg(), t + 10, key=WRONG_KEY)) == []
    assert delivered(ep, signed(heartbeat_msg(), t + 20)) == ["HEARTBEAT"]
    assert delivered(ep, signed(heartbeat_msg(), t + 20)) == []  # replayed
    assert delivered(ep, signed(heartbeat_msg(), None)) == ["HEARTBEAT"]  # truly unsigned
    assert counters(ep) == {"signed_accepted": 1, "unsigned_accepted": 1,
                            "unsigned_rejected": 0, "bad_signature": 1, "replay": 1}


def test_outgoing_timestamps_follow_the_clock_and_never_pass_48_bits(tmp_path: Any) -> None:
    ep = signed_endpoint()
    s = ep.mav.signing
    s.timestamp = 5  # behind the clock: brought up to it
    ep.encode(heartbeat_msg())
    assert now_timestamp() - 100_000 <= s.timestamp - 1 <= now_timestamp()
    ahead = now_timestamp() + 10**9  # ahead of it (a stored timestamp): kept, one per frame
    s.timestamp = ahead
    ep.encode(heartbeat_msg())
    ep.encode(heartbeat_msg())
    assert s.timestamp == ahead + 2
    s.timestamp = TIMESTAMP_LIMIT - 1
    ep.encode(heartbeat_msg())  # the last one a signature carries
    with pytest.raises(SigningError, match="48 bits"):
        ep.encode(heartbeat_msg())
    assert TIMESTAMP_LIMIT == 1 << 48


def test_a_run_starts_after_the_stored_timestamp_with_the_unsaved_frames_margin(
        tmp_path: Any) -> None:
    stored = tmp_path / "key.timestamp"
    ahead = now_timestamp() + 10**10
    stored.write_text(f"{ahead}\n")
    ep = Endpoint(parse_url("udpin:127.0.0.1:0"), source_system=1, source_component=191)
    sg = ep.enable_signing(KEY, timestamp_file=stored)
    assert STORED_MARGIN >= int(SAVE_EVERY_S * 1e5)  # a clock's worth of SAVE_EVERY_S
    assert ep.mav.signing.timestamp == ahead + STORED_MARGIN
    sg._next_save = 0.0  # the save is due: before the frame, its timestamp
    ep.encode(heartbeat_msg())
    assert int(stored.read_text()) == ep.mav.signing.timestamp - 1
    ep.mav.signing.timestamp += 7
    sg.save()
    assert int(stored.read_text()) == ep.mav.signing.timestamp
    later = Endpoint(parse_url("udpin:127.0.0.1:0"), source_system=1, source_component=191)
    later.enable_signing(KEY, timestamp_file=stored)
    assert later.mav.signing.timestamp == ep.mav.signing.timestamp + STORED_MARGIN
    stored.write_text(f"{TIMESTAMP_LIMIT - STORED_MARGIN}\n")  # no signature could follow it
    with pytest.raises(SigningError, match="48-bit"):
        Endpoint(parse_url("udpin:127.0.0.1:0"), source_system=1,
                 source_component=191).enable_signing(KEY, timestamp_file=stored)


# -- the endpoint's peers ------------------------------------------------------------------------


class FakeSocket:
    """A UDP socket that records what is sent (and can fail as a full buffer does)."""

    def __init__(self, fail: type[Exception] | None = None) -> None:
        self.sent: list[tuple[bytes, tuple[str, int]]] = []
        self.fail = fail

    def sendto(self, data: bytes, addr: tuple[str, int]) -> int:
        if self.fail is not None:
            raise self.fail()
        self.sent.append((data, addr))
        return len(data)


def udp(url: str, *, key: bool = False, **kw: Any) -> tuple[Endpoint, FakeSocket]:
    ep = Endpoint(parse_url(url), source_system=1, source_component=191, **kw)
    if url.startswith("udpout"):
        ep.peer = (ep.url.host, ep.url.port)  # as open() sets it
    if key:
        ep.enable_signing(KEY, unsigned_allowed=PX4_UNSIGNED_ALLOWED)
    sock = FakeSocket()
    ep._udp = sock  # type: ignore[assignment]
    return ep, sock


A, B, C = ("127.0.0.1", 41001), ("127.0.0.1", 41002), ("127.0.0.1", 41003)


def test_an_unsigned_udpin_link_answers_the_last_sender_until_pinned() -> None:
    ep, sock = udp("udpin:127.0.0.1:0")
    assert not ep.send(heartbeat_msg()) and ep.stats.send_without_peer == 1  # nobody yet
    ep._datagram(b"garbage", A)  # even garbage tells who is there
    ep._datagram(signed(status(), None), B)
    assert ep.send(heartbeat_msg()) and sock.sent[-1][1] == B
    ep.pin_peer(A)
    ep._datagram(signed(status(), None), C)
    assert ep.send(heartbeat_msg()) and sock.sent[-1][1] == A and ep.peer == A
    assert ep.peers == {B: 1, C: 1}  # heard (the garbage made no peer entry)


def test_pinning_without_a_socket_or_an_address_changes_nothing() -> None:
    ep = Endpoint(parse_url("udpin:127.0.0.1:0"), source_system=1, source_component=191)
    ep.pin_peer(A)  # not open: nothing to pin
    assert ep.peer is None and not ep._pinned
    ep2, _ = udp("udpin:127.0.0.1:0")
    ep2.pin_peer(None)
    assert ep2.peer is None and not ep2._pinned
    ep2._datagram(signed(status(), None), B)
    assert ep2.peer == B


def test_a_locking_udpout_link_keeps_the_first_answer() -> None:
    ep, sock = udp("udpout:127.0.0.1:14550", lock_peer=True)
    ep._datagram(signed(status(), None), A)
    ep._datagram(signed(status(), None), B)
    assert ep.peer == A
    plain, _ = udp("udpout:127.0.0.1:14550")  # without lock_peer: the address it was given
    plain._datagram(signed(status(), None), A)
    assert plain.peer == ("127.0.0.1", 14550)


def test_on_a_signed_link_only_a_good_signature_makes_a_peer() -> None:
    ep, sock = udp("udpin:127.0.0.1:0", key=True)
    t = ep.mav.signing.timestamp
    ep._datagram(signed(heartbeat_msg(), None), A)  # allowed unsigned: delivered, no peer
    ep._datagram(signed(status(), t + 5, key=WRONG_KEY), B)
    ep._datagram(b"garbage", B)
    assert ep.peer is None and ep.peers == {}
    assert not ep.send(heartbeat_msg()) and sock.sent == []
    ep._datagram(signed(status(), t + 10, sysid=5), C)
    assert ep.peer == C and ep.peers == {C: 5}
    ep._datagram(signed(heartbeat_msg(), None), A)
    assert ep.peer == C  # an unsigned sender never takes the link over
    lock, _ = udp("udpout:127.0.0.1:14550", key=True, lock_peer=True)
    lock._datagram(signed(heartbeat_msg(), None), A)
    lock._datagram(signed(status(), t + 10), B)
    lock._datagram(signed(status(), t + 20), C)
    assert lock.peer == B


def test_the_peer_table_keeps_the_most_recently_heard() -> None:
    from mavio.endpoint import PEERS_MAX
    ep, _ = udp("udpin:127.0.0.1:0")
    addrs = [("127.0.0.1", 42000 + i) for i in range(PEERS_MAX + 2)]
    for i, a in enumerate(addrs[:PEERS_MAX]):
        ep._datagram(signed(status(), None, sysid=i + 1), a)
    ep._datagram(signed(status(), None, sysid=99), addrs[0])  # heard again: the newest
    for a in addrs[PEERS_MAX:]:
        ep._datagram(signed(status(), None), a)
    assert len(ep.peers) == PEERS_MAX
    assert addrs[1] not in ep.peers and addrs[2] not in ep.peers  # the two heard longest ago
    assert ep.peers[addrs[0]] == 99 and list(ep.peers)[-3:] == [addrs[0], *addrs[PEERS_MAX:]]


def test_a_multi_peer_link_sends_to_every_peer_until_pinned() -> None:
    ep, sock = udp("udpin:127.0.0.1:0", multi_peer=True)
    for a in (A, B):
        ep._datagram(signed(status(), None), a)
    assert ep.send(heartbeat_msg())
    assert [addr for _, addr in sock.sent] == [A, B]
    assert sock.sent[0][0] == sock.sent[1][0]
    ep.pin_peer(C)
    sock.sent.clear()
    ep.send(heartbeat_msg())
    assert [addr for _, addr in sock.sent] == [C]
    single, s2 = udp("udpin:127.0.0.1:0")
    for a in (A, B):
        single._datagram(signed(status(), None), a)
    single.send(heartbeat_msg())
    assert [addr for _, addr in s2.sent] == [B]


@pytest.mark.parametrize("error, counted", [(BlockingIOError, 1), (OSError, 0)])
def test_a_send_the_socket_refuses_is_dropped_not_raised(error: type[Exception],
                                                         counted: int) -> None:
    ep, sock = udp("udpin:127.0.0.1:0")
    ep._datagram(signed(status(), None), A)
    sock.fail = error
    assert ep.send(heartbeat_msg())  # UDP: handed over, whatever became of it
    assert ep.stats.dropped_send_full == counted and ep.stats.sent == 1


# -- signing: the clock, the arguments, the timestamp file, the hint -----------------------------

import mavio.signing as signing_module  # noqa: E402
from mavio.signing import EPOCH_2015_S, Signing, load_key  # noqa: E402


class FakeTime:
    """The signing module's ``time``: a wall clock and a monotonic clock set by the test."""

    def __init__(self, wall_s: float, mono_s: float = 100.0) -> None:
        self.wall_s, self.mono_s = wall_s, mono_s

    def time(self) -> float:
        return self.wall_s

    def monotonic(self) -> float:
        return self.mono_s


def test_the_signing_clock_is_10_us_units_since_2015(monkeypatch: pytest.MonkeyPatch) -> None:
    """A clock that ran fast would put this link's timestamps ahead of the autopilot's, and its
    new stream would then look more than a minute old: every frame a replay."""
    clock = FakeTime(EPOCH_2015_S + 3.5e8)  # eleven years after the epoch
    monkeypatch.setattr(signing_module, "time", clock)
    assert now_timestamp() == 35_000_000_000_000
    clock.wall_s = EPOCH_2015_S + 0.00001
    assert now_timestamp() == 1


def test_a_key_a_link_id_and_an_initial_timestamp_out_of_range_are_refused() -> None:
    def make(**kw: Any) -> Signing:
        return Signing(M.MAVLink(None, 1, 191), kw.pop("key", KEY), **kw)

    assert make(link_id=255).mav.signing.link_id == 255  # a link id is one byte
    with pytest.raises(SigningError, match=r"^signing link id must be 0-255, got 256$"):
        make(link_id=256)
    with pytest.raises(SigningError, match=r"^signing link id must be 0-255, got -1$"):
        make(link_id=-1)
    with pytest.raises(SigningError, match=r"^a signing key is 32 bytes, got 31$"):
        make(key=KEY[:31])
    last = make(initial_timestamp=TIMESTAMP_LIMIT - 1)  # the last a signature carries
    assert last.mav.signing.timestamp == TIMESTAMP_LIMIT - 1
    with pytest.raises(SigningError, match=rf"^initial signing timestamp {TIMESTAMP_LIMIT} is "
                       r"outside the 48 bits a signature carries \(0 to 2\^48 - 1\)$"):
        make(initial_timestamp=TIMESTAMP_LIMIT)
    with pytest.raises(SigningError, match="outside the 48 bits"):
        make(initial_timestamp=-1)
    ahead = now_timestamp() + 10**9  # SETUP_SIGNING's timestamp, ahead of the clock: kept
    assert make(initial_timestamp=ahead).mav.signing.timestamp == ahead


def test_the_timestamp_is_stored_every_save_period_of_sending(
        tmp_path: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every SAVE_EVERY_S (the monotonic clock) while sending, not at each frame and never
    stopping; a killed run so leaves a timestamp at most SAVE_EVERY_S old (STORED_MARGIN)."""
    clock = FakeTime(EPOCH_2015_S + 3.5e8, mono_s=100.0)
    monkeypatch.setattr(signing_module, "time", clock)
    stored = tmp_path / "key.timestamp"
    mav = M.MAVLink(None, 1, 191)
    sg = Signing(mav, KEY, timestamp_file=stored)

    def frame() -> int:
        sg.before_send()
        mav.signing.timestamp += 1  # pymavlink: one per frame
        return mav.signing.timestamp - 1

    clock.mono_s = 100.0 + SAVE_EVERY_S - 0.1
    frame()
    assert not stored.exists()  # not due yet
    clock.mono_s = 100.0 + SAVE_EVERY_S
    first = frame()
    assert int(stored.read_text()) == first  # due: stored before the frame went out
    clock.mono_s = 100.0 + 2 * SAVE_EVERY_S - 0.1
    frame()
    assert int(stored.read_text()) == first  # the next is SAVE_EVERY_S later
    clock.mono_s = 100.0 + 2 * SAVE_EVERY_S
    third = frame()
    assert int(stored.read_text()) == third and third > first


def test_an_unreadable_or_corrupt_timestamp_file_is_reported_and_the_clock_used(
        tmp_path: Any, caplog: pytest.LogCaptureFixture,
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(signing_module, "time", FakeTime(EPOCH_2015_S + 3.5e8))

    def start(content: bytes | None, *, directory: bool = False) -> Signing:
        path = tmp_path / "key.timestamp"
        if path.is_dir():
            path.rmdir()
        path.unlink(missing_ok=True)
        if directory:
            path.mkdir()
        elif content is not None:
            path.write_bytes(content)
        sg = Signing(M.MAVLink(None, 1, 191), KEY, timestamp_file=path)
        assert sg.mav.signing.timestamp == now_timestamp() == 35_000_000_000_000
        return sg

    path = tmp_path / "key.timestamp"
    caplog.set_level("WARNING", logger="mavio.signing")
    assert start(b"0\n").warnings == []  # a stored 0 is a timestamp, not a corrupt file
    assert start(None).warnings == []  # the first run with this key
    assert start(b"", directory=True).warnings == [
        f"signing timestamp file {path}: cannot read (Is a directory); timestamps start from "
        "the clock"]
    assert start("12\u00e9".encode()).warnings == [
        f"signing timestamp file {path}: cannot read (not text); timestamps start from the "
        "clock"]
    text = "x" * 50
    assert start(text.encode()).warnings == [
        f"signing timestamp file {path} is corrupt ({text[:40]!r} is not a timestamp); "
        "timestamps start from the clock"]
    assert start(b"-5").warnings[0].startswith(f"signing timestamp file {path} is corrupt")
    assert [r.getMessage() for r in caplog.records][-1].startswith(
        f"warning: signing timestamp file {path} is corrupt ('-5'")


def test_a_key_file_that_cannot_be_read_is_named(tmp_path: Any) -> None:
    missing = tmp_path / "no.key"
    with pytest.raises(SigningError, match=r"^signing key .*no\.key: cannot read \(No such "
                       r"file or directory\)$"):
        load_key(missing)


def test_the_replay_hint_says_whose_clock_to_check(tmp_path: Any) -> None:
    """Every signed frame rejected as a replay: the autopilot's clock is behind ours (or the
    stored timestamp ahead); with rejected unsigned frames too, both are said."""
    sg = Signing(M.MAVLink(None, 1, 191), KEY)
    sg.counters.replay = 4
    assert sg.rejection_hint() == (
        " (4 messages were rejected as replays: the autopilot's signing timestamps are more "
        "than a minute older than this link's (this computer's clock); is the autopilot's "
        "clock behind?)")
    stored = tmp_path / "key.timestamp"
    filed = Signing(M.MAVLink(None, 1, 191), KEY, timestamp_file=stored)
    filed.counters.replay, filed.counters.unsigned_rejected = 2, 3
    assert filed.rejection_hint() == (
        " (3 unsigned and 0 badly signed messages were rejected: does the autopilot sign, with "
        "this key?; 2 messages were rejected as replays: the autopilot's signing timestamps are "
        "more than a minute older than this link's (the later of this computer's clock and "
        f"{stored}); is the autopilot's clock behind, or key.timestamp ahead?)")
    filed.counters.signed_accepted = 1  # some got through: the replays are replays
    assert "replays" not in filed.rejection_hint()


# -- the heartbeat and TIMESYNC on the autopilot's clock, superseded estimates, resets ---------

from offboard.app import HEARTBEAT_PERIOD_S, TIMESYNC_PERIOD_S  # noqa: E402
from offboard.setpoints import PositionSetpoint  # noqa: E402


def test_the_heartbeat_goes_out_each_second_of_the_autopilots_clock(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """With the estimate that reaches each second of the autopilot's clock, whatever the speed
    of that clock against ours; and the watchdog's clock is ours at each estimate."""
    import offboard.app as app
    clock = FakeClock(500.0)
    monkeypatch.setattr(app, "time", clock)
    f = flight()
    beats: list[float] = []
    f.link.send_heartbeat = lambda: beats.append(t)  # type: ignore[method-assign]
    assert HEARTBEAT_PERIOD_S == 1.0
    for t in (10.0, 10.5, 10.99, 11.0, 11.5, 12.2, 13.1, 13.2):
        clock.now += 0.001
        f._on_estimate(estimate(t))
        assert f._last_est_wall == clock.now
    assert beats == [10.0, 11.0, 12.2, 13.2]
    assert f._beat_wall_s == clock.now  # the fallback counts from the last beat sent


def test_without_telemetry_the_heartbeat_goes_out_each_second_of_ours(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import offboard.app as app
    clock = FakeClock(1000.0)
    monkeypatch.setattr(app, "time", clock)
    monkeypatch.setattr(app, "asyncio", clock)
    f = flight()
    beats: list[float] = []
    f.link.send_heartbeat = lambda: beats.append(clock.now)  # type: ignore[method-assign]

    async def run() -> None:
        task = asyncio.create_task(f._heartbeat())
        await asyncio.sleep(0)
        assert not task.done()  # it beats as long as the flight lasts
        await clock.periods(2)  # at once: the first beat
        clock.now = 1000.0 + HEARTBEAT_PERIOD_S - 0.01
        await clock.periods(4)
        clock.now = 1000.0 + HEARTBEAT_PERIOD_S
        await clock.periods(6)
        f._on_estimate(estimate(50.0))  # telemetry again: its clock's beat resets ours
        clock.now = 1000.0 + 2 * HEARTBEAT_PERIOD_S - 0.01
        await clock.periods(8)
        assert not task.done()
        task.cancel()

    asyncio.run(run())
    assert beats == [1000.0, 1001.0, 1001.0]
    assert max(clock.durations) <= 0.25  # a beat at most a quarter second late


def test_a_timesync_request_goes_with_a_setpoint_each_period_of_the_autopilots_clock() -> None:
    f = flight()
    sent: list[tuple[float, int]] = []
    f.link.send_timesync = (  # type: ignore[method-assign]
        lambda t_s, mark=0: sent.append((t_s, mark)))
    f._step_mark = 7  # the step's start was marked: the request names it, once
    t0 = 20.0
    for t in (t0, t0 + 0.1, t0 + TIMESYNC_PERIOD_S, t0 + TIMESYNC_PERIOD_S + 0.05, t0 + 0.5):
        f._timesync(t)
    assert sent == [(t0, 7), (t0 + TIMESYNC_PERIOD_S, 0), (t0 + 0.5, 0)]
    assert f._step_mark == 0


def test_a_position_setpoint_goes_out_whole_after_its_timesync() -> None:
    f = flight(setpoint="position")
    f.link.state.sysid, f.link.state.compid = 7, 9
    sent = Sent(f)
    sp = PositionSetpoint(np.array([1.0, 2.0, -3.0]), np.array([0.1, -0.2, 0.3]),
                          np.array([0.01, 0.02, -0.03]), 0.7, -0.4)
    f._send_position(sp, 4294967.2961)
    sync, m = sent.msgs
    assert sync.get_type() == "TIMESYNC" and sync.tc1 == 0
    assert m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert (m.target_system, m.target_component, m.coordinate_frame, m.type_mask) == (
        7, 9, M.MAV_FRAME_LOCAL_NED, 0)
    assert m.time_boot_ms == 0  # wraps at 2^32 ms
    assert [m.x, m.y, m.z, m.vx, m.vy, m.vz, m.afx, m.afy, m.afz, m.yaw, m.yaw_rate] == (
        pytest.approx(sp.values))
    assert f.stats.setpoints_sent == 1
    f._send_position(sp, 4294967.3)  # within TIMESYNC_PERIOD_S: the setpoint alone
    assert [x.get_type() for x in sent.msgs[2:]] == ["SET_POSITION_TARGET_LOCAL_NED"]
    assert f.stats.setpoints_sent == 2


def reference_flight(phase: str) -> Flight:
    f = airborne(phase)
    f.reference = Hover((0.0, 0.0, 2.0))
    f.origin_enu_m = np.array([0.0, 0.0, 0.0])
    return f


@pytest.mark.parametrize("phase", ["takeoff", "track", "hold", "land"])
def test_a_superseded_estimate_is_still_judged_by_the_limits(phase: str) -> None:
    """An estimate a newer one came with in the same burst: no control step, but its tilt or
    its excursion ends the flight all the same."""
    f = reference_flight(phase)
    f._check_stale(estimate(1.0, z=2.0, phi=math.radians(70.0)))
    f._check_stale(estimate(1.01, z=2.0))
    assert f.stats.stale_skipped == 2
    assert f._abort is not None and f._abort.startswith("tilt 70 deg"), f._abort
    g = reference_flight(phase)
    g._check_stale(estimate(1.0, z=2.0, xy=(60.0, 0.0)))
    assert g._abort is not None and "geofence" in g._abort or "tracking lost" in g._abort


@pytest.mark.parametrize("case", ["not streaming", "on the ground", "not in OFFBOARD",
                                  "disarmed", "no reference"])
def test_a_superseded_estimate_is_not_judged_outside_the_controlled_flight(case: str) -> None:
    f = reference_flight("track")
    if case == "not streaming":
        f.streaming = False
    elif case == "on the ground":
        f.phase = "prestream"
    elif case == "not in OFFBOARD":
        f.link.state.mode = Px4Mode.HOLD
    elif case == "disarmed":
        f.link.state.armed = False
    else:
        f.reference = None
    f._check_stale(estimate(1.0, z=2.0, phi=math.radians(70.0)))
    assert f._abort is None
    assert f.stats.stale_skipped == (0 if case == "not streaming" else 1)


def test_the_height_flown_is_the_highest_estimate_above_the_take_off_point() -> None:
    f = reference_flight("takeoff")
    f.origin_enu_m = np.array([1.0, 2.0, 100.0])
    for z in (100.5, 102.0, 101.0):
        f._on_estimate(estimate(1.0, z=z))
    assert f._max_height_m == pytest.approx(2.0)
    f.phase = "land"
    f._on_estimate(estimate(2.0, z=103.0))  # LAND is still flown by the controller
    assert f._max_height_m == pytest.approx(3.0)
    g = reference_flight("prestream")  # on the ground, before the take-off: not counted
    g._on_estimate(estimate(1.0, z=5.0))
    assert g._max_height_m == 0.0


def test_an_estimator_reset_moves_the_reference_the_take_off_point_and_the_landing_window(
        capsys: pytest.CaptureFixture[str]) -> None:
    """The jump moves everything the estimate is judged against, at the same time of the
    reference (no step of the reference), and is said in the summary and with --verbose."""
    f = reference_flight("land")
    f.verbose = True
    f.reference = base = Helix()  # a reference that moves: a shift in time would show
    f.origin_enu_m = np.array([1.0, 2.0, 100.0])
    f._ground_ref_m = 100.0
    jump = np.array([0.123456, -1.0, 2.0])
    est = Estimate(3.0, estimate(3.0).x, (1.0, 0.0, 0.0, 0.0), (jump, 0.123456),
                   estimate(3.0).xs)
    f._on_estimate(est)
    assert f.origin_enu_m == pytest.approx([1.123456, 1.0, 102.0])
    assert f._ground_ref_m == pytest.approx(102.0)
    assert f.reference is not None
    for t in (1.0, 7.5):
        p, b = f.reference.point(t), base.point(t)
        assert p.pos_enu_m == pytest.approx(tuple(np.add(b.pos_enu_m, jump)))
        assert p.vel_enu_m_s == pytest.approx(b.vel_enu_m_s)
        assert p.yaw_rad == pytest.approx(b.yaw_rad + 0.123456)
    assert f._plan_shifts == [((0.123456, -1.0, 2.0), 0.123456)]
    assert f.resets == [{"t_s": 3.0, "jump_enu_m": [0.1235, -1.0, 2.0], "jump_psi_rad": 0.1235}]
    assert capsys.readouterr().err == (
        "\noffboard: estimator reset at t 3.00 s: position jump [0.123, -1.0, 2.0] m, heading "
        "jump 0.123 rad; reference re-anchored\n")
    g = reference_flight("land")  # not streaming: nothing is flown, nothing moves
    g.streaming = False
    g._on_estimate(est)
    assert g.resets == [] and g.origin_enu_m == pytest.approx([0.0, 0.0, 0.0])
    h = reference_flight("track")  # streaming, no reset: nothing moves
    h._on_estimate(estimate(3.0))
    assert h.resets == [] and h._plan_shifts == []


# -- the pre-flight check: what each row tells its reader ----------------------------------------


def test_each_row_of_the_check_says_its_unit_and_where_its_limit_comes_from() -> None:
    """What a refused plan's reader is told to change (offboard --check's table, the exit-2
    message): each row's unit and the parameter or option its limit comes from."""
    sysid = Sysid(pos_enu_m=(0.0, 0.0, 2.0))
    cfg = config(sysid, duration_s=sysid.duration_s)
    rows = rows_of(cfg, REPORTED, excitation=sysid)
    got = {name: (r.unit, r.source, r.low) for name, r in rows.items()}
    want = {
        "horizontal acceleration": ("m/s^2", "(g + a_z) tan(tilt limit)", False),
        "tilt": ("deg", "max_tilt_deg, MPC_TILTMAX_AIR", False),
        "collective thrust": ("N", "thrust_margin x 4 rotor_force_max_n", False),
        "thrust command": ("", "MPC_THR_MAX (hover thrust x norm(a + g) / g)", False),
        "horizontal speed": ("m/s", "MPC_XY_VEL_MAX", False),
        "climb speed": ("m/s", "MPC_Z_VEL_MAX_UP", False),
        "descent speed": ("m/s", "MPC_Z_VEL_MAX_DN", False),
        "yaw rate": ("deg/s", "MC_YAWRATE_MAX", False),
        "height above take-off": ("m", "min_height_m", True),
        **{f"geofence {a} max": ("m", "geofence_max_enu_m", False) for a in "ENU"},
        **{f"geofence {a} min": ("m", "geofence_min_enu_m", True) for a in "ENU"},
        "excitation tilt": ("deg", "half of max_tilt_deg, MPC_TILTMAX_AIR", False),
        "excitation thrust command": ("", "MPC_THR_MAX", False),
        "excitation horizontal excursion": ("m", "geofence room around the hover point", False),
        "excitation height": ("m", "min_height_m (hover height - vertical excursion)", True),
        "excitation top": ("m", "geofence_max_enu_m (hover height + excursion)", False),
    }
    assert got == want
    assert all(rows[n].t_s == 0.0 for n in want if n.startswith("excitation"))  # the whole
    assert {r.where for r in rows.values()} == {""}  # a trajectory with no time words of its own
    assert table([rows["tilt"]]).splitlines()[-1].endswith(" | yes |")


def test_the_excitations_room_is_to_the_nearest_face_of_the_fence_low_or_high() -> None:
    """The excursion an identification flight may make is bounded by the nearest geofence face,
    a lower one (west, south) as much as an upper one."""
    sysid = Sysid(pos_enu_m=(0.0, 0.0, 2.0))
    for lo, hi, room in (((-1.5, -2.5, -1.0), (50.0, 50.0, 30.0), 1.5),  # west is nearest
                         ((-50.0, -2.5, -1.0), (50.0, 50.0, 30.0), 2.5),  # south
                         ((-50.0, -50.0, -1.0), (50.0, 3.5, 30.0), 3.5)):  # north
        cfg = config(sysid, duration_s=sysid.duration_s, geofence_min_enu_m=lo,
                     geofence_max_enu_m=hi)
        row = rows_of(cfg, {}, (1.0, 2.0, 50.0), excitation=sysid)[
            "excitation horizontal excursion"]
        assert row.limit == pytest.approx(room), (lo, hi, row)


def test_the_take_offs_turn_is_in_the_checked_samples_and_the_track_goes_on_from_it() -> None:
    """The take-off turns from the take-off heading to the trajectory's; the check's samples
    (FlightPlan.sample) carry that turn's yaw rate, and the track starts at the heading the
    take-off ended at, its stop ramp the configured one."""
    origin = np.array([4.0, -3.0, 100.0])
    cfg = config(Helix(yaw0_rad=1.0, yaw_rate_rad_s=0.0), takeoff_alt_m=5.0,
                 takeoff_speed_m_s=0.5, ramp_s=1.5)
    plan = plan_of(cfg, origin, yaw0=3.0, t0=20.0)
    mid = 20.0 + 5.0  # half-way up the 10 s climb, turning
    s = plan.sample(np.array([mid, plan.track_start_s + 2.0]))
    assert list(s.t_s) == [mid, plan.track_start_s + 2.0]
    p = plan.point(mid)
    assert abs(p.yaw_rate_rad_s) > 0.05  # the turn from 3.0 rad to 1.0 rad
    assert float(s.yaw_rad[0]) == pytest.approx(p.yaw_rad)
    assert float(s.yaw_rate_rad_s[0]) == pytest.approx(p.yaw_rate_rad_s)
    top = plan.point(plan.track_start_s - 0.5)
    assert top.yaw_rad == pytest.approx(1.0)
    assert plan.point(plan.track_start_s).yaw_rad == pytest.approx(top.yaw_rad)
    assert plan.point(plan.track_start_s + 2.0).yaw_rad == pytest.approx(top.yaw_rad)
    assert plan.track.ramp_s == 1.5
    # a trajectory heading more than half a turn from the take-off heading: the take-off turns
    # the short way, and the track goes on from where it ended (the same heading unwrapped),
    # never a full turn back to its own unwrapped value
    far = plan_of(config(Helix(yaw0_rad=-3.0, yaw_rate_rad_s=0.0), takeoff_alt_m=2.0), origin,
                  yaw0=3.0, t0=0.0)
    end = far.point(far.track_start_s - 0.5).yaw_rad
    assert end == pytest.approx(-3.0 + 2.0 * math.pi)
    assert far.point(far.track_start_s + 1.0).yaw_rad == pytest.approx(end)
    assert plan.track.rest_s == pytest.approx(plan.track_start_s + cfg.duration_s + 1.5, abs=0.5)


def test_a_non_finite_reference_is_refused_by_a_row_of_its_own() -> None:
    from dataclasses import dataclass
    from dataclasses import replace as replaced

    @dataclass(frozen=True)
    class Broken(Helix):  # a trajectory whose positions are NaN after 2 s of its own time
        def sample(self, t_s: Any) -> Any:
            s = super().sample(t_s)
            pos = np.array(s.pos_enu_m, dtype=float)
            pos[np.asarray(s.t_s) > 2.0] = math.nan
            return replaced(s, pos_enu_m=pos)

    cfg = config(Broken(), duration_s=5.0)
    rows = rows_of(cfg, {})
    row = rows["finite reference"]
    assert (row.value, row.limit, row.unit, row.t_s, row.source, row.low) == (
        0.0, 1.0, "", 0.0, "the trajectory", True)
    assert not row.ok and row in violations(list(rows.values()))
    assert "finite reference" not in rows_of(config(Helix(), duration_s=5.0), {})


def test_a_value_at_its_limit_is_within_it_for_a_ceiling_and_a_floor() -> None:
    assert CheckRow("tilt", 35.0, 35.0, "deg", 0.0, "x").ok
    assert CheckRow("height", 0.5, 0.5, "m", 0.0, "x", low=True).ok
    assert not CheckRow("tilt", 35.0 + 1e-9, 35.0, "deg", 0.0, "x").ok
    assert not CheckRow("height", 0.5 - 1e-9, 0.5, "m", 0.0, "x", low=True).ok


# -- the endpoint: the peer table, IPv6 senders, TCP and serial sends ----------------------------


def test_a_peer_heard_again_in_a_full_table_moves_to_the_end_and_evicts_nobody() -> None:
    from mavio.endpoint import PEERS_MAX
    ep, _ = udp("udpin:127.0.0.1:0")
    addrs = [("127.0.0.1", 43000 + i) for i in range(PEERS_MAX)]
    for a in addrs:
        ep._datagram(signed(status(), None), a)
    ep._datagram(signed(status(), None, sysid=42), addrs[5])
    assert len(ep.peers) == PEERS_MAX and addrs[0] in ep.peers
    assert list(ep.peers)[-1] == addrs[5] and ep.peers[addrs[5]] == 42


def test_an_ipv6_sender_is_its_host_and_port() -> None:
    """A datagram's IPv6 address comes as (host, port, flowinfo, scope id): the peer, the table
    and the message's source are (host, port), as the link's own address is."""
    ep, _ = udp("udpin:127.0.0.1:0")
    ep._datagram(signed(status(), None), ("::1", 41001, 0, 0))
    assert ep.peer == ("::1", 41001) and ep.peers == {("::1", 41001): 1}
    assert ep.recv_nowait().source_addr == ("::1", 41001)


def test_a_full_socket_buffer_counts_each_dropped_send() -> None:
    ep, sock = udp("udpin:127.0.0.1:0")
    ep._datagram(signed(status(), None), A)
    sock.fail = BlockingIOError
    for _ in range(3):
        assert ep.send(heartbeat_msg())
    assert ep.stats.dropped_send_full == 3


def test_a_tcp_link_writes_each_frame_whole() -> None:
    class Writer:
        def __init__(self) -> None:
            self.data: list[bytes] = []

        def write(self, data: bytes) -> None:
            self.data.append(data)

    ep = Endpoint(parse_url("tcp:127.0.0.1:5760"), source_system=1, source_component=191)
    ep._writer = writer = Writer()  # type: ignore[assignment]
    msg = heartbeat_msg()
    assert ep.send(msg) and ep.stats.sent == 1 and ep.stats.send_without_peer == 0
    assert len(writer.data) == 1 and type(writer.data[0]) is bytes
    assert M.MAVLink(None).parse_char(writer.data[0]).get_type() == "HEARTBEAT"
    closed = Endpoint(parse_url("tcp:127.0.0.1:5760"), source_system=1, source_component=191)
    assert not closed.send(msg) and closed.stats.send_without_peer == 1  # nowhere to send


def test_a_serial_link_writes_at_once_and_drops_frames_past_its_buffer() -> None:
    import os

    from mavio.endpoint import _SERIAL_BUFFER_MAX
    r, w = os.pipe()
    os.set_blocking(r, False)
    os.set_blocking(w, False)
    ep = Endpoint(parse_url("/dev/ttyUSB0"), source_system=1, source_component=191)
    ep._serial_fd = w
    frame = len(ep.encode(heartbeat_msg()))

    async def run() -> None:
        assert ep.send(heartbeat_msg())  # nothing pending: written at once
        data = os.read(r, 4096)
        assert M.MAVLink(None).parse_char(data).get_type() == "HEARTBEAT"
        assert not ep._serial_out
        ep._serial_out = bytearray(_SERIAL_BUFFER_MAX - frame)  # the port is behind
        assert ep.send(heartbeat_msg())  # exactly fills the buffer: queued
        assert len(ep._serial_out) == _SERIAL_BUFFER_MAX
        for n in (1, 2):
            assert not ep.send(heartbeat_msg())  # past it: dropped, whole
            assert ep.stats.dropped_serial_full == n
        assert len(ep._serial_out) == _SERIAL_BUFFER_MAX
        asyncio.get_running_loop().remove_writer(w)

    try:
        asyncio.run(run())
    finally:
        os.close(r)
        os.close(w)
    assert ep.stats.sent == 2 and ep.stats.send_without_peer == 2


def test_a_foreign_mode_names_the_last_of_the_apps_modes_it_left() -> None:
    """The reason says which of the app's modes was left (the last one the heartbeat showed)
    and the one it is in now."""
    f = airborne("track")
    beat(f, armed=True, mode=Px4Mode.POSCTL)
    released(f, "the autopilot left OFFBOARD (now POSCTL) at t ", "(track)",
             "the pilot, another client or a failsafe took over; the app stopped commanding")
    g = airborne("land")
    g._modes_requested.add(Px4Mode.LAND)
    beat(g, armed=True, mode=Px4Mode.LAND)
    beat(g, armed=True, mode=Px4Mode.ALTCTL)
    released(g, "the autopilot left LAND (now ALTCTL)", "(land)")
    h = flight()  # OFFBOARD asked for, never shown by the heartbeat: no mode is the app's yet
    h._modes_requested.add(Px4Mode.OFFBOARD)
    h.phase = "offboard"
    beat(h, armed=False, mode=Px4Mode.POSCTL)
    assert h._mode_last is None and h._abort is None


# -- loop.degraded --------------------------------------------------------------------------------


def judged(acted: int, estimates: int, wall_s: tuple[float, float] = (100.0, 103.0),
           t1_s: float | None = 39.99) -> Flight:
    """A flight of 3000 control periods at 100 Hz (10 s to 39.99 s of the autopilot's clock),
    flown in the given wall span (100 s to 103 s: a mock at 10x, a 1 ms period on the wall)."""
    f = flight()
    st = f.stats
    st.flight_t0_s, st.flight_t1_s = 10.0, t1_s
    st.flight_wall0_s, st.flight_wall1_s = wall_s
    st.flight_estimates, st.flight_acted = estimates, acted
    return f


def test_degraded_gives_the_share_acted_on_and_at_95_percent_is_not() -> None:
    assert judged(2850, 2850).degraded({}) is None  # "fewer than 95 %": 95 % is enough
    reason = judged(2700, 3000).degraded({})
    assert reason == ("the app acted on 2700 of 3000 control periods at 100 Hz (90 %); "
                      "300 estimates were skipped"), reason
    reason = judged(2000, 2850).degraded({})  # the estimate came for 95 %: the app skipped
    assert reason is not None and reason.endswith("; 850 estimates were skipped"), reason
    reason = judged(2000, 2849).degraded({})
    assert reason is not None and reason.endswith("the estimate itself came for 2849 of them")


def test_degraded_judges_the_p99_against_the_wall_period_of_the_flight() -> None:
    """The wall period is the autopilot's over the wall span's rate (3 s for 29.99 s: 1 ms);
    both reasons are given, joined; a flight with no wall span, or no end, is not judged."""
    slow = {"latency_us_p99": 1200.0, "step_autopilot_ms_p50": None}
    reason = judged(2700, 3000).degraded(slow)
    assert reason is not None and reason.endswith(
        "(90 %); 300 estimates were skipped; latency p99 1200 us exceeds the control period "
        "(1000 us on the wall clock)"), reason
    assert judged(3000, 3000).degraded({**slow, "latency_us_p99": 900.0}) is None
    short = judged(3000, 3000, wall_s=(100.0, 100.5))  # 60x: a 167 us period on the wall
    assert short.degraded({**slow, "latency_us_p99": 300.0}) == (
        "latency p99 300 us exceeds the control period (167 us on the wall clock)")
    assert judged(3000, 3000, wall_s=(100.0, 100.0)).degraded(slow) is None  # no wall span
    assert judged(2000, 3000, t1_s=None).degraded(slow) is None  # the flight never ended
