"""The mock's world as a MAVLink client sees it: the estimate (noise as the preset says, never the
truth), estimator resets, battery telemetry, the radio's loss and latency, and PX4's own position
controller flying worse in wind. In-process mock, raw-pymavlink client, loopback, port 0.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
import pytest_asyncio
from mock_client import Client, attitude_target
from pymavlink.dialects.v20 import common as M

from mavio import Px4Mode, open_endpoint
from mavio.impair import ImpairmentParams
from mock_autopilot.estimator import PRESETS, EstimatorEvent
from mock_autopilot.runner import MockAutopilot, MockConfig
from mock_autopilot.scenario import Scenario, load_scenario, parse_scenario, shipped_scenarios
from offboard.link import AutopilotLink
from quadmodel import frames
from quadmodel.wind import KNOT_M_S, MEAN_WIND, WindParams
from trajectories import Helix, SmoothStart

SPEED = 20.0
Start = Callable[..., Awaitable[tuple[Client, MockAutopilot]]]


@pytest_asyncio.fixture
async def start() -> AsyncIterator[Start]:
    """start(scenario, speed=..., lockstep=False) -> (client, mock), connected. Lockstepped,
    the client answers every message that carries the autopilot's time with an idle attitude
    setpoint (each estimate a lock point, answered: the world waits for the client) until the
    test gives it a setpoint of its own."""
    opened: list[tuple[Client, MockAutopilot]] = []

    async def _start(scenario: Scenario, *, lockstep: bool = False,
                     **kwargs: Any) -> tuple[Client, MockAutopilot]:
        client = await Client.listen()
        mock = MockAutopilot(MockConfig(link=f"udpout:127.0.0.1:{client.port}", lock_peer=True,
                                        speed=kwargs.pop("speed", SPEED), scenario=scenario,
                                        lockstep=lockstep, **kwargs))
        opened.append((client, mock))
        await mock.start()
        await client.heartbeat(timeout_s=20.0)
        if lockstep:
            client.setpoint, client.setpoint_period_ms = lambda: attitude_target(0.0), 1
        # the contact: the boot hold's snapshot comes back, and the client's answer to it (its
        # setpoint callback, once: two answers to one estimate would run one lock point
        # ahead) starts the clock
        client.send(M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
        return client, mock

    yield _start
    for client, mock in opened:
        await client.close()
        await mock.stop()


async def stream(client: Client, name: str, hz: float) -> None:
    assert await client.command(M.MAV_CMD_SET_MESSAGE_INTERVAL,
                                getattr(M, f"MAVLINK_MSG_ID_{name}"), 1e6 / hz) == 0


# -- the estimate -------------------------------------------------------------------------------


@pytest.mark.parametrize("preset", ["mocap", "rtk", "gps"])
@pytest.mark.asyncio
async def test_odometry_is_the_filters_and_truth_never_leaks(start: Start, preset: str) -> None:
    client, mock = await start(Scenario(estimator_preset=preset, estimator=PRESETS[preset]))
    await stream(client, "ODOMETRY", 250.0)  # every estimator update
    await stream(client, "ESTIMATOR_STATUS", 10.0)
    client.keep |= {"ODOMETRY", "LOCAL_POSITION_NED", "GPS_RAW_INT", "ESTIMATOR_STATUS"}
    await client.wait_sim(12.0)
    odo = client.history["ODOMETRY"][100:]
    truth = mock.core.plant.x  # on the ground, disarmed: the truth does not move
    assert np.allclose(truth[0:6], 0.0)
    pos = np.array([[m.x, m.y, m.z] for m in odo])
    vel = np.array([[m.vx, m.vy, m.vz] for m in odo])
    # a filter's position moves about as its velocity says: over 0.1 s within 4 times the
    # velocity estimate's rate on the ground (the receiver's slow error it tracks adds the
    # rest); a white noise on the position would move it at sigma sqrt(2) / 0.1 s, 14 times
    # for the old gps model's 3 cm
    rate = (pos[25:] - pos[:-25]) / 0.1
    assert np.sqrt(np.mean(rate ** 2)) < 4.0 * np.sqrt(np.mean(vel ** 2)) + 0.002
    assert np.all(np.abs(pos).max(axis=0) > 0.0)  # never the truth (0, 0, 0)
    # the covariance is the filter's: it follows the preset's sensors
    var = np.array([[m.pose_covariance[i] for i in (0, 6, 11)] for m in odo])
    bound = {"mocap": (1e-7, 1e-4), "rtk": (1e-5, 1e-3), "gps": (1e-3, 1.0)}[preset]
    assert np.all((bound[0] < var) & (var < bound[1])), (preset, var.min(), var.max())
    status = client.history["ESTIMATOR_STATUS"][-1]
    at = next(m for m in odo if m.time_usec == status.time_usec)  # the same estimate
    assert status.pos_horiz_accuracy == pytest.approx(  # EKF2: sqrt(P_nn + P_ee)
        math.sqrt(at.pose_covariance[0] + at.pose_covariance[6]), rel=1e-6)
    assert status.flags & M.ESTIMATOR_POS_HORIZ_REL and status.pos_horiz_ratio < 1.0
    # GPS_RAW_INT is the receiver's, with its fix type and accuracy; none indoors on mocap
    fixes = client.history.get("GPS_RAW_INT", [])
    if preset == "mocap":
        assert not fixes and not status.flags & M.ESTIMATOR_POS_HORIZ_ABS
    else:
        p = PRESETS[preset]
        assert {m.fix_type for m in fixes} == {p.gps_fix_type}
        assert {m.h_acc for m in fixes} == {round(p.gps_h_acc_m * 1000)}
        assert {m.eph for m in fixes} == {round(p.gps_hdop * 100)}
    # every position message is the estimate: LOCAL_POSITION_NED agrees with ODOMETRY's sample
    odo_at = {m.time_usec // 1000: m for m in client.history["ODOMETRY"]}
    same = [(m, odo_at[m.time_boot_ms]) for m in client.history["LOCAL_POSITION_NED"]
            if m.time_boot_ms in odo_at]
    assert len(same) > 50
    for lp, od in same:
        assert (lp.x, lp.y, lp.z) == pytest.approx((od.x, od.y, od.z), abs=1e-6)
        assert (lp.x, lp.y, lp.z) != (0.0, 0.0, 0.0)
    assert all(m.frame_id == M.MAV_FRAME_LOCAL_NED and m.reset_counter == 0 for m in odo)


@pytest.mark.asyncio
async def test_truth_preset_sends_the_truth(start: Start) -> None:
    client, mock = await start(Scenario())
    await client.wait_sim(1.0)
    m = await client.wait_type("ODOMETRY")
    assert (m.x, m.y, m.z, m.vx) == (0.0, 0.0, 0.0, 0.0)


@pytest.mark.asyncio
async def test_resets_increment_reset_counter_and_show_the_jump(start: Start) -> None:
    events = (EstimatorEvent(3.0, "position_reset", delta_ned_m=(1.0, -0.5, 0.2)),
              EstimatorEvent(5.0, "yaw_reset", delta_yaw_rad=0.3),
              EstimatorEvent(7.0, "no_heading", duration_s=1.0))
    client, _ = await start(Scenario(estimator_preset="mocap", estimator=PRESETS["mocap"],
                                     events=events))
    await stream(client, "ODOMETRY", 250.0)
    client.keep.add("ODOMETRY")
    await client.wait_sim(9.0)
    odo = client.history["ODOMETRY"]

    def first(counter: int, t_s: float, counted: int) -> int:
        """The first message with reset_counter ``counter``: at the event's time, ``counted``
        more than the one before (EKF2's sum of its reset counters)."""
        k = next(i for i, m in enumerate(odo) if m.reset_counter == counter)
        assert odo[k].time_usec * 1e-6 == pytest.approx(t_s, abs=0.009)
        assert odo[k - 1].reset_counter == counter - counted
        return k

    k = first(2, 3.0, 2)  # posNE and posD
    jump = np.subtract((odo[k].x, odo[k].y, odo[k].z), (odo[k - 1].x, odo[k - 1].y, odo[k - 1].z))
    assert jump == pytest.approx((1.0, -0.5, 0.2), abs=0.005)  # mocap noise is 0.5 mm
    k = first(3, 5.0, 1)  # quat
    yaw = [frames.euler_from_rot(frames.rot_from_quat(list(m.q)))[2] for m in odo[k - 1:k + 1]]
    assert frames.wrap_pi(yaw[1] - yaw[0]) == pytest.approx(0.3, abs=0.005)
    inside = {m.frame_id for m in odo if 7.0 <= m.time_usec * 1e-6 < 8.0}
    outside = {m.frame_id for m in odo if not 7.0 <= m.time_usec * 1e-6 < 8.0}
    assert inside == {M.MAV_FRAME_LOCAL_FRD}  # no heading reference: PX4 v1.14+ sends FRD
    assert outside == {M.MAV_FRAME_LOCAL_NED}


@pytest.mark.asyncio
async def test_battery_telemetry_reports_the_sag(start: Start) -> None:
    client, _ = await start(load_scenario("battery-sag"))
    await stream(client, "BATTERY_STATUS", 5.0)
    first = await client.wait_type("BATTERY_STATUS")
    assert await client.arm() == 0
    assert await client.command(M.MAV_CMD_NAV_TAKEOFF) == 0
    await client.heartbeat(lambda m: m.custom_mode == Px4Mode.HOLD.custom_mode, timeout_s=20)
    await client.wait_sim(20.0)
    last = await client.wait_type("BATTERY_STATUS")
    sys_status = await client.wait_type("SYS_STATUS")
    assert last.voltages[0] < first.voltages[0] - 300  # mV: the pack sags in flight
    assert last.current_battery > 100  # cA: it is drawing the hover current
    assert last.battery_remaining < first.battery_remaining
    assert abs(sys_status.voltage_battery - last.voltages[0]) < 200


# -- the radio ----------------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_link_loss_and_latency_match_the_settings(start: Start) -> None:
    """Lockstepped (the delays are read on the mock's clock as the client handles each
    message: free-running, a loaded machine's scheduling would add to them), with ODOMETRY,
    the lock point, at 250 Hz: a reply the radio releases leaves with the next estimate, at
    most 4 ms later."""
    link = ImpairmentParams(loss=0.2, latency_s=0.05)
    client, mock = await start(Scenario(link_up=link, link_down=link), speed=2.0, lockstep=True)
    await stream(client, "ODOMETRY", 250.0)
    sent: dict[int, float] = {}  # TIMESYNC ts1 -> the mock's clock when sent
    up: list[float] = []
    down: list[float] = []

    def on_reply(m: Any) -> None:  # on arrival, in-process: the mock's clock now
        if m.get_type() == "TIMESYNC" and m.tc1 != 0 and m.ts1 in sent:
            up.append(m.tc1 * 1e-9 - sent[m.ts1])  # the mock stamps tc1 when it handles it
            down.append(mock.sim_time_s - m.tc1 * 1e-9)

    client.hooks.append(on_reply)
    n_seq = len(client.seqs)
    for k in range(1, 201):
        sent[k] = mock.sim_time_s
        client.send(M.MAVLink_timesync_message(0, k))
        await client.wait_sim(0.05)
    await client.wait_sim(0.5)
    assert len(up) / len(sent) == pytest.approx(0.8 * 0.8, abs=0.1)  # 20 % lost each way
    assert np.median(up) == pytest.approx(0.05, abs=0.01)
    assert np.median(down) == pytest.approx(0.05, abs=0.01)
    assert min(up) >= 0.05 - 1e-3 and min(down) >= 0.05 - 1e-3  # never early
    # downlink loss from the sequence numbers of everything that arrived
    gaps = np.diff(np.array(client.seqs[n_seq:], dtype=int)) % 256
    lost = int(np.sum(gaps - 1))
    assert lost / (lost + len(gaps)) == pytest.approx(0.2, abs=0.03)
    c = mock.counters()["link"]
    assert c["down"]["loss_rate"] == pytest.approx(0.2, abs=0.02)
    assert c["down"]["mean_delay_ms"] == pytest.approx(50.0, abs=0.5)
    assert c["up"]["offered"] >= 200


# -- PX4's own position controller in wind ------------------------------------------------------


async def helix_rmse_with_px4_position_control(start: Start, scenario: Scenario) -> float:
    """Stream the helix as SET_POSITION_TARGET_LOCAL_NED with velocity and acceleration
    feed-forward (what MAVSDK offboard users send); RMSE of LOCAL_POSITION_NED. Lockstepped
    from the ground up: the client prestreams the helix's start 2.5 m up, switches to OFFBOARD,
    arms, and PX4's position controller takes off to it; the helix starts 2 s after the
    vehicle is there. Every step is at a lock point, so the flight is the same on any machine
    (a take-off in AUTO.TAKEOFF and HOLD would run the clock free until OFFBOARD)."""
    client, _ = await start(scenario, speed=5.0, lockstep=True)
    start_enu_m = (0.0, 0.0, 2.5)
    helix = SmoothStart(Helix(start_pos_enu_m=start_enu_m), 3.0)
    t0: list[float] = [math.inf]  # the helix's start, on the autopilot's clock

    def setpoint() -> Any:
        r = helix.sample(max(client.sim_ms * 1e-3 - t0[0], 0.0))
        p, v, a = (frames.enu_to_ned(x) for x in (r.pos_enu_m, r.vel_enu_m_s, r.acc_enu_m_s2))
        return M.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, 1 << 11, *map(float, p), *map(float, v),
            *map(float, a), float(frames.yaw_enu_to_ned(float(r.yaw_rad))), 0.0)

    # what the client does at a time of the autopilot's clock is done as it reads the message
    # that brings that time (a hook), not when this coroutine next runs: the same lock point
    # on any machine
    commands = [(0.5, M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1,
                                                     Px4Mode.OFFBOARD.main, 0, 0, 0, 0, 0)),
                (0.6, M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                     1, 0, 0, 0, 0, 0, 0))]

    def on_message(m: Any) -> None:
        ms = getattr(m, "time_boot_ms", None)
        if ms is None or m.get_srcComponent() != 1:
            return
        while commands and ms * 1e-3 >= commands[0][0]:
            client.send(commands.pop(0)[1])
        if (math.isinf(t0[0]) and m.get_type() == "LOCAL_POSITION_NED"
                and m.z < -start_enu_m[2] + 0.1):
            t0[0] = ms * 1e-3 + 2.0  # 2 s after the vehicle is at the start

    client.hooks.append(on_message)
    # one setpoint per estimate (ODOMETRY at 30 Hz, the lock point): a client that answers
    # twice per estimate has its second answer read with that estimate or the next, as the
    # machine's scheduling has it
    client.setpoint, client.setpoint_period_ms, client.answer_to = setpoint, 1, "ODOMETRY"
    await client.heartbeat(lambda m: m.custom_mode == Px4Mode.OFFBOARD.custom_mode
                           and m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, timeout_s=30.0)
    assert [a.result for a in client.acks[-2:]] == [0, 0]
    await client.wait_for(lambda m: client.sim_ms * 1e-3 >= t0[0], 60.0, "the helix's start")
    client.keep.add("LOCAL_POSITION_NED")
    await client.wait_sim(35.0, timeout_s=120.0)
    errors = []
    for m in client.history["LOCAL_POSITION_NED"]:
        t = m.time_boot_ms * 1e-3 - t0[0]
        if 8.0 <= t <= 33.0:  # a fixed window: the flight runs on to where the test stops it
            ref = frames.enu_to_ned(helix.sample(t).pos_enu_m)
            errors.append(np.linalg.norm(np.subtract((m.x, m.y, m.z), ref)))
    assert len(errors) > 500
    return float(np.sqrt(np.mean(np.square(errors))))


@pytest.mark.asyncio
async def test_wind_matters_to_px4s_position_controller(start: Start) -> None:
    calm = await helix_rmse_with_px4_position_control(start, load_scenario("calm"))
    gusty = await helix_rmse_with_px4_position_control(start, load_scenario("gusty"))
    storm = await helix_rmse_with_px4_position_control(start, load_scenario("storm"))
    print(f"PX4 position control, helix RMSE: calm {calm:.3f} m, gusty {gusty:.3f} m, "
          f"storm {storm:.3f} m")
    # measured 0.419, 0.434 and 2.341 m, lockstepped from the ground up (a setpoint with each
    # estimate, 30 Hz; the same figures on any machine): PX4's cascade has no drag
    # feed-forward, so the rotor drag of the helix's 1.5 m/s already costs it in calm air;
    # gusty's 5 m/s wind and its turbulence cost it a little more, storm's 30 kt wind with
    # moderate turbulence (what gusty had before its turbulence followed its wind: 0.687 m
    # then) several times as much
    assert 0.1 < calm < 0.6
    assert gusty > calm
    assert storm > 1.5 * calm and storm > 1.5 * gusty


# -- scenarios ----------------------------------------------------------------------------------


def test_every_shipped_scenario_loads() -> None:
    names = ("battery-sag", "calm", "ekf-reset", "field-gps", "gusty", "motor-degraded", "storm")
    assert tuple(shipped_scenarios()) == names
    for name in names:
        sc = load_scenario(name)
        assert sc.name == name and sc.description
    gps = load_scenario("field-gps")
    assert gps.estimator == PRESETS["gps"] and gps.link_up.loss == 0.2
    assert gps.link_down.latency_s == pytest.approx(0.05)
    assert load_scenario("gusty").world.wind.turbulence == MEAN_WIND
    assert load_scenario("ekf-reset").events[0].kind == "position_reset"


#: gusty's wind before its turbulence followed its mean: 5 m/s with the moderate level
GUSTY_MODERATE = WindParams((4.0, 3.0, 0.0), "moderate", 3.0)


@pytest.mark.parametrize(("name", "sigma_uv_m_s", "sigma_w_m_s"), [
    ("gusty", 0.98149, 0.5), ("field-gps", 0.58889, 0.3), ("storm", 3.02953, 1.54333)])
def test_a_shipped_wind_is_as_turbulent_as_its_mean(name: str, sigma_uv_m_s: float,
                                                    sigma_w_m_s: float) -> None:
    """sigma_w = 0.1 W20, sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4 (MIL-F-8785C
    3.7; h = the 10 ft floor), W20 the mean wind's speed; figures by hand."""
    wind = load_scenario(name).world.wind
    w20 = math.hypot(*wind.mean_enu_m_s[:2])
    assert wind.dryden().sigma_m_s == pytest.approx((sigma_uv_m_s, sigma_uv_m_s, sigma_w_m_s),
                                                    rel=1e-5)
    assert wind.dryden().sigma_m_s[2] == pytest.approx(0.1 * w20, rel=1e-6)
    assert replace(wind, turbulence=MEAN_WIND).dryden().sigma_m_s == pytest.approx(
        wind.dryden().sigma_m_s, rel=1e-12)


def test_storm_is_gusty_as_it_was() -> None:
    """The moderate turbulence gusty had, on the 30 kt mean wind that has it; gusty's gusts."""
    storm, gusty = load_scenario("storm").world.wind, load_scenario("gusty").world.wind
    assert storm.dryden().sigma_m_s == GUSTY_MODERATE.dryden().sigma_m_s
    assert math.hypot(*storm.mean_enu_m_s) == pytest.approx(30 * KNOT_M_S, rel=1e-6)
    assert storm.mean_enu_m_s[0] / storm.mean_enu_m_s[1] == pytest.approx(4.0 / 3.0)
    assert storm.gusts == gusty.gusts and storm.altitude_m == gusty.altitude_m
    assert gusty.dryden().sigma_m_s[0] < 0.33 * storm.dryden().sigma_m_s[0]


def test_an_explicit_turbulence_overrides_the_mean_winds() -> None:
    text = "[wind]\nmean_enu_m_s = [5.0, 0.0, 0.0]\naltitude_m = 3.0\n"
    follows = parse_scenario(text, "x.toml", "x").world.wind
    assert follows.turbulence == MEAN_WIND and follows.dryden().sigma_m_s[0] == pytest.approx(
        0.98149, rel=1e-5)
    for given, sigma_uv in (("'severe'", 4.5443), ("0.7", 0.7), ("0", 0.0)):
        wind = parse_scenario(text + f"turbulence = {given}\n", "x.toml", "x").world.wind
        assert wind.dryden().sigma_m_s[0] == pytest.approx(sigma_uv, rel=1e-4), given


@pytest.mark.parametrize("text, match", [
    ("[wind]\nturbulence = 'mild'\n", r"x.toml \[wind\]: wind.turbulence must be light"),
    ("[wind]\nmean_enu_m_s = [5, 0, 0]\nturbulence = 'strong'\n",
     r"x.toml \[wind\]: wind.turbulence must be light, moderate, severe, mean-wind or a sigma"),
    ("[wind]\nturbulence = -1.0\n", r"x.toml \[wind\]: wind.turbulence must be"),
    ("[link]\nlatency_ms = -5\n", r"x.toml \[link\]: latency_ms must be"),
    ("[link.up]\nloss = 1.5\n", r"x.toml \[link\].up: link.loss must be in \[0, 1\)"),
    ("[estimator]\npreset = 'rtk2'\n", r"x.toml \[estimator\]: preset must be one of"),
    ("[estimator]\ngps_noise_m = [-1, 0]\n", r"estimator.gps_noise_m must be 2 numbers >= 0"),
    ("[[estimator.events]]\nt_s = 1\nkind = 'boom'\n", r"events\[0\].*kind"),
    ("[power]\nmotor_faults = [{t_s = 1, motor = 7, efficiency = 0.5}]\n", r"motor must be 1"),
    ("[aero]\nrotor_drag_n_s_m = [1, 2]\n", r"aero.rotor_drag_n_s_m must be 3"),
    ("[weather]\n", r"unknown table\(s\) weather"),
    ("wind = 3\n", r"\[wind\] must be a table"),
    ("[wind\n", r"not valid TOML"),
])
def test_bad_scenarios_name_the_field(text: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        parse_scenario(text, "x.toml", "x")


@pytest.mark.asyncio
async def test_the_app_measures_the_links_delay_with_timesync() -> None:
    """TIMESYNC sent with the estimate's time: the delay from the estimate's sample to the
    answer, on the autopilot's clock. 50 ms each way of simulated time: at least 0.1 s, and
    more only by the estimate's age and the app's own time (a speed-2 clock, whatever ours)."""
    link_params = ImpairmentParams(latency_s=0.05)
    app = await open_endpoint("udpin:127.0.0.1:0", source_system=1, source_component=191)
    assert app.local_address is not None
    mock = MockAutopilot(MockConfig(link=f"udpout:127.0.0.1:{app.local_address[1]}",
                                    lock_peer=True, speed=2.0,
                                    scenario=Scenario(link_up=link_params, link_down=link_params)))
    link = AutopilotLink(app)
    last_est_s: list[float] = []
    try:
        await mock.start()

        async def feed() -> None:
            async for msg in app:
                link.feed(msg)
                if msg.get_type() == "LOCAL_POSITION_NED":
                    last_est_s.append(msg.time_boot_ms * 1e-3)
                    if len(last_est_s) % 5 == 0:  # asked with the newest estimate's time
                        link.send_timesync(last_est_s[-1])

        reader = asyncio.create_task(feed())
        await link.wait_heartbeat(20.0)
        await link.wait_for(lambda: link.delay_s is not None and len(link._delays_s) >= 5, 10.0,
                            "five TIMESYNC replies")
        assert link.delay_s is not None
        assert 0.1 - 1e-3 <= link.delay_s < 0.1 + 0.2
        reader.cancel()
    finally:
        await mock.stop()
        app.close()
