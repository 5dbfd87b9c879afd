"""The pytest plugin (mock_autopilot.pytest_plugin): its entry point, its options and their
errors, and the worked examples of docs/testing.md ("A pytest plugin for your own tests"):
pymavlink offboard, a MAVSDK 4 mission and the offboard app, each judged on the mock's truth.

Each mock is lockstepped and runs as fast as its client answers; every wait is on a condition
(the truth, a message) under a timeout.
"""

from __future__ import annotations

import importlib.metadata
import importlib.resources
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from interop import first
from pymavlink import mavutil

import quadmodel
from mavio.px4 import Px4Mode
from mock_autopilot import pytest_plugin
from mock_autopilot.pytest_plugin import MockFactory, MockOptionError, RunningMock, Truth

try:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    MAVSDK_MISSING = ""
except ImportError as exc:
    MAVSDK_MISSING = (f"MAVSDK 4.x (the native binding) cannot be imported ({exc}); "
                      "pip install '.[test]' installs it")

pytest_plugins = ("pytester",)

M = mavutil.mavlink
POSITION_ONLY = 0b0000_1101_1111_1000  #: type_mask: x, y, z (no velocity, acceleration, yaw)
FORCE = 21196  #: COMPONENT_ARM_DISARM param2: disarm in the air


def test_the_plugin_is_registered_under_pytest11(pytestconfig: pytest.Config) -> None:
    eps = {ep.name: ep.value for ep in importlib.metadata.entry_points(group="pytest11")}
    assert eps.get("mock_autopilot") == "mock_autopilot.pytest_plugin", eps
    assert pytestconfig.pluginmanager.get_plugin("mock_autopilot") is pytest_plugin


# -- a pymavlink client ------------------------------------------------------------------------

class Pymavlink:
    """A blocking pymavlink client in lockstep: each ODOMETRY (the mock's lock point) is
    answered with the current setpoint."""

    def __init__(self, mock: RunningMock) -> None:
        self.mock = mock
        self.conn = mavutil.mavlink_connection(mock.pymavlink_url, source_system=255,
                                               source_component=190)
        self.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        hb = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
        assert hb is not None, "no HEARTBEAT from the mock"
        self.target = (hb.get_srcSystem(), hb.get_srcComponent())
        self.setpoint = (0.0, 0.0, 0.0)
        self.sent = 0
        self.acks: dict[int, int] = {}

    def close(self) -> None:
        self.conn.close()

    def command(self, cmd: int, *params: float) -> None:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self.conn.mav.command_long_send(*self.target, cmd, 0, *p)

    def step(self) -> Any:
        """Read up to the next ODOMETRY and answer it with the setpoint."""
        while True:
            msg = self.conn.recv_match(blocking=True, timeout=10)
            assert msg is not None, f"no telemetry from the mock; {self.mock.truth.summary()}"
            if msg.get_type() == "COMMAND_ACK":
                self.acks[msg.command] = msg.result
            elif msg.get_type() == "ODOMETRY":
                north, east, down = self.setpoint
                self.conn.mav.set_position_target_local_ned_send(
                    0, *self.target, M.MAV_FRAME_LOCAL_NED, POSITION_ONLY, north, east, down,
                    0, 0, 0, 0, 0, 0, 0, 0)
                self.sent += 1
                return msg

    def until(self, pred: Any, max_steps: int, what: str) -> Truth:
        """Answer lock points until pred(truth) holds (within max_steps of them)."""
        for _ in range(max_steps):
            self.step()
            truth = self.mock.truth
            if pred(truth):
                return truth
        raise AssertionError(f"{what} not within {max_steps} setpoints; "
                             f"{self.mock.truth.summary()}")

    def offboard_and_arm(self) -> None:
        """Prestream, OFFBOARD (DO_SET_MODE, PX4's custom mode 6), arm: each acknowledged."""
        for _ in range(10):
            self.step()
        self.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)
        self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        self.until(lambda t: len(self.acks) == 2 and t.armed and t.mode == Px4Mode.OFFBOARD,
                   30, "both acknowledged, armed in OFFBOARD")
        assert self.acks == {M.MAV_CMD_DO_SET_MODE: M.MAV_RESULT_ACCEPTED,
                             M.MAV_CMD_COMPONENT_ARM_DISARM: M.MAV_RESULT_ACCEPTED}


# -- worked example 2: pymavlink offboard --------------------------------------------------------

@pytest.mark.mock_autopilot(seed=1, params={"MPC_XY_VEL_MAX": 4.0})
def test_pymavlink_offboard_climb_and_move(mock_autopilot: RunningMock) -> None:
    client = Pymavlink(mock_autopilot)
    try:
        client.setpoint = (0.0, 0.0, -3.0)
        client.offboard_and_arm()
        climbed = client.until(lambda t: t.now.pos_ned_m[2] < -2.9, 300, "the climb")
        client.setpoint = (3.0, 0.0, -3.0)
        client.until(lambda t: t.now.pos_ned_m[0] > 2.9, 300, "3 m north")
        client.command(M.MAV_CMD_NAV_LAND)  # out of OFFBOARD: the lockstep lets go
    finally:
        client.close()
    truth = mock_autopilot.wait_for(lambda t: t.landed and not t.armed, 30,
                                    "the landing and the auto-disarm")
    assert 2.9 < truth.max_height_m() < 3.3
    assert truth.max_height_m(end_s=climbed.t_s) == pytest.approx(climbed.max_height_m(),
                                                                  abs=0.01)  # sampled: 100 Hz
    truth.assert_max_tilt_below(30.0)
    assert truth.max_tilt_deg(end_s=climbed.t_s) < 2.0  # the climb is vertical
    assert truth.modes_entered == (Px4Mode.HOLD, Px4Mode.OFFBOARD, Px4Mode.LAND)
    assert truth.mode_names[1] == "OFFBOARD"
    assert truth.custom_modes_entered[1] == Px4Mode.OFFBOARD.custom_mode
    truth.assert_landed()
    truth.assert_no_crash()
    north, east, _ = truth.now.pos_ned_m
    assert math.hypot(north - 3.0, east) < 0.3  # landed under the last setpoint
    assert truth.message_count("SET_POSITION_TARGET_LOCAL_NED") == client.sent
    assert truth.message_count("COMMAND_LONG") == 3
    counters = mock_autopilot.counters()
    assert counters["rejected_setpoints"] == 0 and counters["lockstep"]["lost_answers"] == 0


def test_the_same_seed_flies_the_same_truth(mock_autopilot_factory: MockFactory) -> None:
    """In lockstep the same client meets the same world at the same simulated times: the same
    seed gives the same truth sample for sample, another seed another gust."""
    def fly(seed: int) -> Truth:
        # a patience that outlasts this client's start-up on a loaded machine: the boot hold
        # lets go only at its first setpoint (after 2 s without one it would run free)
        mock = mock_autopilot_factory(scenario="gusty", seed=seed, lockstep_patience_s=30.0)
        client = Pymavlink(mock)
        try:
            client.setpoint = (0.0, 0.0, -2.0)
            client.offboard_and_arm()
            for _ in range(120):  # 4 s of ODOMETRY at 30 Hz
                client.step()
            return mock.truth
        finally:
            client.close()
            mock.stop()  # at once: it waits at its next lock point meanwhile

    first_, again, other = fly(4), fly(4), fly(5)
    t_end = min(first_.t_s, again.t_s, other.t_s)
    assert t_end > 4.0

    def upto(truth: Truth) -> Any:
        return truth.positions_ned_m[truth.times_s <= t_end]
    assert upto(first_).tolist() == upto(again).tolist()
    assert first_.mode_changes == again.mode_changes
    assert upto(first_).shape == upto(other).shape and upto(first_).tolist() != upto(other).tolist()


def test_a_fall_is_a_crash(mock_autopilot: RunningMock) -> None:
    client = Pymavlink(mock_autopilot)
    try:
        client.setpoint = (0.0, 0.0, -4.0)
        client.offboard_and_arm()
        client.until(lambda t: t.now.pos_ned_m[2] < -3.9, 400, "the climb")
        client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE)  # motors off at 4 m
    finally:
        client.close()
    truth = mock_autopilot.wait_for(lambda t: bool(t.touchdowns), 30, "the fall")
    assert truth.crashed and truth.crash is truth.touchdowns[0]
    assert truth.crash.descent_m_s == pytest.approx(math.sqrt(2 * 9.81 * 4.0), rel=0.1)
    with pytest.raises(AssertionError, match=r"crashed at .* touchdown at 8\.\d\d m/s"):
        truth.assert_no_crash()


# -- worked example 1: a MAVSDK 4 mission ---------------------------------------------------------

@pytest.mark.skipif(bool(MAVSDK_MISSING), reason=MAVSDK_MISSING)
@pytest.mark.asyncio
@pytest.mark.mock_autopilot(lockstep_patience_s=0.5)
async def test_mavsdk4_mission_reaches_each_waypoint_and_lands(
        mock_autopilot: RunningMock) -> None:
    waypoints = [(6.0, 0.0, -3.0), (6.0, 6.0, -3.0), (0.0, 6.0, -3.0)]  # NED from home, m
    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        await mavsdk.add_any_connection(mock_autopilot.mavsdk_url)
        system = await mavsdk.first_autopilot(timeout_s=20.0)
        assert system is not None, "MAVSDK found no autopilot"
        action, mission = ActionAsync(system), MissionAsync(system)
        telemetry = TelemetryAsync(system)
        await first(telemetry.subscribe_health(), lambda h: h.is_global_position_ok
                    and h.is_home_position_ok and h.is_armable, 20, "health ok")
        items = []
        for k, (north, east, down) in enumerate(waypoints):
            lat, lon, _ = mock_autopilot.geodetic((north, east, down))
            items.append(MissionItem(
                latitude_deg=lat, longitude_deg=lon, relative_altitude_m=-down, speed_m_s=3.0,
                is_fly_through=False, acceptance_radius_m=0.5, yaw_deg=float("nan"),
                vehicle_action=(MissionItem.VehicleAction.LAND if k == len(waypoints) - 1
                                else MissionItem.VehicleAction.NONE)))
        await mission.upload_mission(MissionPlan(items))
        await action.arm()
        await mission.start_mission()
        truth = await mock_autopilot.wait_for_async(lambda t: t.landed and not t.armed, 60,
                                                    "the mission's landing and the disarm")
    finally:
        mavsdk.destroy()
    times = truth.assert_visited(waypoints, within_m=0.6)
    assert times == sorted(times)
    truth.assert_landed()
    truth.assert_no_crash()
    truth.assert_entered(Px4Mode.MISSION)
    truth.assert_max_tilt_below(45.0)  # MPC_TILTMAX_AIR
    north, east, _ = truth.now.pos_ned_m
    assert math.hypot(north - 0.0, east - 6.0) < 0.6  # it landed on the last item
    assert truth.message_count("MISSION_ITEM_INT") >= len(waypoints)


# -- worked example 3: the offboard app from a user's test ---------------------------------------

@pytest.mark.mock_autopilot(scenario="gusty", seed=3)
def test_the_offboard_app_hovers_in_gusts(mock_autopilot: RunningMock, tmp_path: Path) -> None:
    log = tmp_path / "flight"
    proc = subprocess.run(
        [sys.executable, "-m", "offboard", "--connect", mock_autopilot.url, "--traj", "hover",
         "--duration", "5", "--no-plot", "--log", str(log)],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((log / "summary.json").read_text())
    assert summary["ok"] and summary["landed"], summary["reason"]
    truth = mock_autopilot.wait_for(lambda t: t.landed and not t.armed, 30, "the disarm")
    truth.assert_landed()
    truth.assert_no_crash()
    truth.assert_max_tilt_below(40.0)
    truth.assert_entered(Px4Mode.OFFBOARD, Px4Mode.LAND)
    assert 1.8 < truth.max_height_m() < 2.5  # --takeoff-alt 2
    assert truth.message_count("SET_ATTITUDE_TARGET") == summary["setpoints_sent"]


# -- the options, the mark, the factory ------------------------------------------------------------

@pytest.mark.parametrize(("kwargs", "named"), [
    ({"scenario": "windy"}, r"argument scenario: unknown scenario 'windy'"),
    ({"scenario": 3}, r"argument scenario: must be"),
    ({"seed": "3"}, r"argument seed: must be an int >= 0, got '3' \(str\)"),
    ({"seed": True}, r"argument seed: must be an int"),
    ({"seed": -1}, r"argument seed: must be an int >= 0, got -1"),
    ({"vehicle": "missing.toml"}, r"argument vehicle: .*missing\.toml: cannot read"),
    ({"vehicle": "no_such_vehicle"}, r"argument vehicle: unknown vehicle 'no_such_vehicle'"),
    ({"params": {"NO_SUCH_PARAM": 1}}, r"argument params: unknown parameter 'NO_SUCH_PARAM'"),
    ({"params": {"MPC_XY_CRUISE": "fast"}}, r"argument params: MPC_XY_CRUISE: value must be"),
    ({"params": [("MPC_XY_CRUISE", 4)]}, r"argument params: must be a mapping"),
    ({"speed": 0.0}, r"speed must be in"),
    ({"sample_period_s": 0.0}, r"argument sample_period_s"),
    ({"sed": 3}, r"unknown argument 'sed' in mock_autopilot_factory\(\); known: scenario, "),
])
def test_a_bad_argument_is_named(mock_autopilot_factory: MockFactory, kwargs: dict[str, Any],
                                 named: str) -> None:
    with pytest.raises(MockOptionError, match=named):
        mock_autopilot_factory(**kwargs)


def test_a_relative_file_is_taken_from_the_base_dir(mock_autopilot_factory: MockFactory,
                                                     tmp_path: Path) -> None:
    (tmp_path / "breezy.toml").write_text('description = "a breeze"\n'
                                          "[wind]\nmean_enu_m_s = [2.0, 0.0, 0.0]\n")
    vehicle = importlib.resources.files("quadmodel").joinpath("data/sih_1kg.toml")
    (tmp_path / "quad.toml").write_text(vehicle.read_text("utf-8"))
    mock = mock_autopilot_factory(scenario="breezy.toml", vehicle="quad.toml", base_dir=tmp_path)
    assert mock.config.scenario.name == "breezy"
    assert mock.config.scenario.world.wind.mean_enu_m_s == (2.0, 0.0, 0.0)
    assert mock.config.vehicle == quadmodel.bundled_vehicle("sih_1kg").vehicle
    with pytest.raises(MockOptionError, match=r"argument scenario: .*breezy2\.toml"):
        mock_autopilot_factory(scenario="breezy2.toml", base_dir=tmp_path)


def test_lockstep_holds_the_clock_until_a_client_answers(
        mock_autopilot_factory: MockFactory) -> None:
    held = mock_autopilot_factory(seed=2)
    free = mock_autopilot_factory(lockstep=False, vehicle="sih_1kg", params={"MAV_SYS_ID": 7})
    assert held.port != free.port and held.url == f"udpout:127.0.0.1:{held.port}"
    assert held.mavsdk_url == f"udpout://127.0.0.1:{held.port}"
    truth = free.wait_for(lambda t: t.t_s >= 2.0, 30, "2 s of simulated time")
    assert held.truth.t_s == 0.0  # no client: the boot hold keeps the clock at 0
    assert truth.on_ground and not truth.has_flown and not truth.landed and not truth.crashed
    assert truth.modes_entered == (Px4Mode.HOLD,) and truth.max_tilt_deg() < 1e-6
    assert len(truth.samples) >= 200 and truth.times_s[1] - truth.times_s[0] == \
        pytest.approx(0.01)
    assert truth.positions_enu_m.shape == truth.velocities_ned_m_s.shape == (
        len(truth.samples), 3)
    assert free.config.sysid is None and free.call(lambda mock: mock.sysid) == 7
    with pytest.raises(AssertionError, match=r"timed out after 0.2 s \(wall\) waiting for a "
                       r"flight; truth at"):
        free.wait_for(lambda t: t.has_flown, 0.2, "a flight")
    final = free.stop()
    assert final.stopped and final.t_s >= truth.t_s and free.truth is final
    with pytest.raises(AssertionError, match="the mock autopilot stopped before a flight"):
        free.wait_for(lambda t: t.has_flown, 5, "a flight")


def test_a_failure_of_the_mock_reaches_the_test(mock_autopilot_factory: MockFactory) -> None:
    mock = mock_autopilot_factory(lockstep=False)

    def broken() -> list[Any]:
        raise RuntimeError("broken telemetry")
    mock.call(lambda m: setattr(m.telemetry, "statustexts", broken))
    with pytest.raises(AssertionError, match=r"stopped before a flight \(it failed: "
                       r"RuntimeError\('broken telemetry'\)\)"):
        mock.wait_for(lambda t: t.has_flown, 10, "a flight")
    mock_autopilot_factory.started.remove(mock)  # else its teardown raises it again
    with pytest.raises(RuntimeError, match="the mock autopilot failed: .*broken telemetry"):
        mock.stop()


INNER_TESTS = '''
import pytest

@pytest.mark.mock_autopilot(scenario="gusty", seed=2, params={"MPC_XY_CRUISE": 4.0})
def test_marked(mock_autopilot):
    assert mock_autopilot.options.scenario == "gusty"
    assert mock_autopilot.config.seed == 2 and mock_autopilot.config.scenario.name == "gusty"
    assert mock_autopilot.config.autopilot_params == {"MPC_XY_CRUISE": 4.0}
    assert mock_autopilot.truth.t_s == 0.0

@pytest.mark.parametrize("mock_autopilot", [{"seed": 5}], indirect=True)
def test_indirect(mock_autopilot):
    assert mock_autopilot.config.seed == 5

@pytest.mark.mock_autopilot(scenario="gusty", seed=1)
class TestClass:
    @pytest.mark.mock_autopilot(seed=2)
    def test_the_closest_mark_wins(self, mock_autopilot):
        assert mock_autopilot.config.seed == 2 and mock_autopilot.config.scenario.name == "gusty"

@pytest.mark.mock_autopilot(seed="3")
def test_bad_seed(mock_autopilot):
    pass

@pytest.mark.mock_autopilot("gusty")
def test_positional(mock_autopilot):
    pass
'''


def test_the_mark_in_a_project_of_its_own(pytester: pytest.Pytester) -> None:
    """A project with no conftest.py: the entry point brings the fixtures and the mark (under
    --strict-markers); a bad mark argument is a setup error that names it."""
    pytester.makepyfile(test_user=INNER_TESTS)
    result = pytester.runpytest("--strict-markers", "-p", "no:cacheprovider", "-p", "no:asyncio")
    result.assert_outcomes(passed=3, errors=2)
    result.stdout.fnmatch_lines([
        "*MockOptionError: mock_autopilot: argument seed: must be an int >= 0, got '3' (str)*",
        "*MockOptionError: mock_autopilot: the mock_autopilot mark takes keyword arguments "
        "only, got ('gusty',)*"])
