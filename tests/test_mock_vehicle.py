"""The mock's parameter table, commander state machine and setpoint decoding, on a fake core.

tests/mock_fake_core.py stands in for the flight core (a point mass), so these tests pin the
PX4 rules (notes/px4-offboard.md sections 4-6) without flying the full model.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M
from pymavlink.generator.mavcrc import x25crc

from mavio import Px4Mode
from mock_autopilot import params as pm
from mock_autopilot.flight import AttitudeTarget, FlightGains, Idle, PositionTarget
from mock_autopilot.handlers import Handlers
from mock_autopilot.telemetry import GeoOrigin, Telemetry
from mock_autopilot.vehicle import ACCEPTED, TEMPORARILY_REJECTED, Vehicle
from mock_fake_core import FakeCore


class Rig:
    """A vehicle on a fake core with handlers whose replies are collected."""

    def __init__(self, **overrides: Any) -> None:
        self.params = pm.ParamStore(overrides)
        self.core = FakeCore(None, self.params.flight_gains(), None, None)
        self.vehicle = Vehicle(self.params, self.core)
        self.telemetry = Telemetry(self.vehicle, GeoOrigin(), mav_type=2, sysid=1)
        self.sent: list[Any] = []
        self.handlers = Handlers(self.vehicle, self.params, self.telemetry, GeoOrigin(),
                                 sysid=1, compid=1, send=self.sent.append)
        self.mav = M.MAVLink(None, 245, 190)

    def feed(self, msg: Any) -> None:
        """Through the codec, as on the wire."""
        decoded = self.mav.decode(bytearray(msg.pack(self.mav)))
        self.handlers.handle(decoded)

    def run(self, seconds: float, setpoint: Any = None) -> None:
        for i in range(int(round(seconds / 0.001))):
            if setpoint is not None and i % 50 == 0:
                self.feed(setpoint)
            self.vehicle.step(0.001)


def att(thrust: float = 0.5, mask: int = 7, q: Any = (1.0, 0, 0, 0), rates: Any = (0, 0, 0),
        target: int = 1) -> Any:
    return M.MAVLink_set_attitude_target_message(0, target, 1, mask, list(q), *rates, thrust)


def pos_msg(frame: int, mask: int, xyz: Any = (0, 0, 0), vel: Any = (0, 0, 0),
            acc: Any = (0, 0, 0), yaw: float = 0.0) -> Any:
    return M.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *xyz, *vel,
                                                           *acc, yaw, 0.0)


# -- parameters ---------------------------------------------------------------------------------

def test_param_table_drives_every_flight_gain() -> None:
    store = pm.ParamStore({"MC_ROLLRATE_MAX": 180.0, "MPC_TILTMAX_AIR": 30.0})
    gains = store.flight_gains()
    assert {f.name for f in dataclasses.fields(FlightGains)} == set(dataclasses.asdict(gains))
    assert gains.mc_rollrate_max_rad_s == pytest.approx(math.pi)
    assert gains.mpc_tiltmax_air_rad == pytest.approx(math.pi / 6)
    defaults = pm.ParamStore().flight_gains()
    for f in dataclasses.fields(FlightGains):
        assert getattr(defaults, f.name) == pytest.approx(getattr(FlightGains(), f.name), rel=3e-3)
    assert all(len(d.name) <= 16 for d in pm.PARAMS)
    assert [d.name for d in pm.PARAMS] == sorted(d.name for d in pm.PARAMS)


def test_param_validation_and_wire_encoding() -> None:
    store = pm.ParamStore()
    with pytest.raises(pm.ParamError, match="COM_OF_LOSS_T"):
        store.set("COM_OF_LOSS_T", 61.0)
    with pytest.raises(pm.ParamError, match="COM_OF_LOSS_T"):
        store.set("COM_OF_LOSS_T", math.nan)
    with pytest.raises(pm.ParamError, match="COM_OBL_RC_ACT"):
        store.set("COM_OBL_RC_ACT", 2.5)
    with pytest.raises(pm.ParamError, match="NOPE"):
        store.set("NOPE", 1)
    version = store.version
    assert store.set("COM_OBL_RC_ACT", 5) == 5 and store.version == version + 1
    d = pm.param_def("COM_OBL_RC_ACT")
    wire = pm.encode_wire(d, 5)
    assert wire != 5.0 and pm.decode_wire(d, wire) == 5  # byte-wise, as PX4
    assert pm.decode_wire(d, 5.0) == 5  # a client that casts is understood too
    assert pm.encode_wire(pm.param_def("MPC_THR_HOVER"), 0.42) == 0.42


# -- commander ----------------------------------------------------------------------------------

def test_arming_rules() -> None:
    rig = Rig()
    v = rig.vehicle
    assert v.set_mode(Px4Mode.OFFBOARD) == ACCEPTED  # any mode while disarmed
    assert v.arm(True) == TEMPORARILY_REJECTED
    assert "Arming denied: No offboard signal" in [t.text for t in v.outbox]
    assert not v.armable
    rig.feed(att(0.3))
    assert v.armable and v.arm(True) == ACCEPTED
    assert v.base_mode == 1 | 16 | 128 and v.custom_mode == Px4Mode.OFFBOARD.custom_mode
    rig.run(0.5, att(0.9))  # climbs: not landed, so disarming is refused unless forced
    assert not rig.core.state.landed
    assert v.arm(False) == TEMPORARILY_REJECTED
    assert v.arm(False, force=True) == ACCEPTED  # forced: an in-air kill
    rig.run(0.01)
    assert not v.armed and isinstance(v.target, Idle)


def test_body_rate_offboard_has_no_stabilize_flag() -> None:
    rig = Rig()
    rig.feed(att(0.3, mask=128, rates=(0.1, 0.0, -0.2)))
    assert rig.vehicle.setpoint_kind == "body_rate"
    rig.vehicle.set_mode(Px4Mode.OFFBOARD)
    assert rig.vehicle.arm(True) == ACCEPTED
    assert rig.vehicle.base_mode == 1 | 128
    rig.run(0.01)
    target = rig.vehicle.target
    assert isinstance(target, AttitudeTarget) and target.q_ned_frd is None
    assert target.rates_frd_rad_s.tolist() == pytest.approx([0.1, 0.0, -0.2])


@pytest.mark.parametrize(("action", "fallback", "flies"), [
    (0, Px4Mode.POSCTL, PositionTarget), (1, Px4Mode.ALTCTL, PositionTarget),
    (2, Px4Mode.STABILIZED, AttitudeTarget), (3, Px4Mode.RTL, PositionTarget),
    (4, Px4Mode.LAND, PositionTarget), (5, Px4Mode.HOLD, PositionTarget), (6, None, None),
    (7, None, None)])
def test_offboard_loss_fallback_follows_com_obl_rc_act(action: int, fallback: Px4Mode | None,
                                                       flies: type | None) -> None:
    """PX4 v1.14-1.16 (Failsafe::fromOffboardLossActParam, FailsafeBase::getSelectedAction):
    each COM_OBL_RC_ACT at COM_OF_LOSS_T, without RC too (0-2 run: modeCanRun does not check
    manual control) and without COM_FAIL_ACT_T's Hold first (the mode fallback is
    UserTakeoverAllowed::Always); 6 and 7 stop the motors; the signal's return clears it."""
    rig = Rig(COM_OBL_RC_ACT=action, COM_OF_LOSS_T=0.5, COM_FAIL_ACT_T=5.0)
    v = rig.vehicle
    rig.feed(att(0.6))
    v.set_mode(Px4Mode.OFFBOARD)
    assert v.arm(True) == ACCEPTED
    rig.run(1.0, att(0.6))
    resets = rig.core.resets
    rig.run(0.45)
    assert v.nav_state == Px4Mode.OFFBOARD
    rig.run(0.1)
    if fallback is None:
        assert not v.armed
        return
    assert v.nav_state == fallback and v.user_mode == Px4Mode.OFFBOARD
    assert v.failsafe and v.system_status == 5 and rig.core.resets == resets + 1
    assert flies is not None and isinstance(v.target, flies)
    if fallback in (Px4Mode.POSCTL, Px4Mode.ALTCTL, Px4Mode.STABILIZED):
        assert v.base_mode == 1 | 16 | 64 | 128  # MANUAL | STABILIZE, armed (notes 2.2)
    rig.run(0.1, att(0.6))  # the signal returns: back to OFFBOARD
    assert v.nav_state == Px4Mode.OFFBOARD and not v.failsafe


def test_offboard_loss_fallbacks_hold_with_the_sticks_centred() -> None:
    """Without RC the fallback modes read centred sticks: Altitude keeps the altitude with no
    horizontal control (level), Stabilized flies level at the heading with MPC_THR_HOVER."""
    for action in (1, 2):
        rig = Rig(COM_OBL_RC_ACT=action, COM_OF_LOSS_T=0.5, MPC_THR_HOVER=0.45)
        v = rig.vehicle
        rig.feed(att(0.6))
        v.set_mode(Px4Mode.OFFBOARD)
        assert v.arm(True) == ACCEPTED
        rig.run(1.0, att(0.6))
        rig.core.q = np.array([math.cos(0.3), 0.0, 0.0, math.sin(0.3)])  # heading 0.6 rad
        rig.run(0.6)
        target = v.target
        if action == 1:
            assert isinstance(target, PositionTarget) and v.nav_state == Px4Mode.ALTCTL
            assert np.all(np.isnan(target.pos_ned_m[:2])) and np.all(np.isnan(target.vel_ned_m_s))
            assert target.acc_ned_m_s2[:2].tolist() == [0.0, 0.0]
            assert math.isfinite(target.pos_ned_m[2]) and target.yaw_rad == pytest.approx(0.6)
        else:
            assert isinstance(target, AttitudeTarget) and v.nav_state == Px4Mode.STABILIZED
            assert target.q_ned_frd is not None and target.thrust_norm == pytest.approx(0.45)
            assert target.q_ned_frd.tolist() == pytest.approx([math.cos(0.3), 0, 0,
                                                               math.sin(0.3)])


def test_takeoff_then_hold_then_land_and_auto_disarm() -> None:
    rig = Rig(MIS_TAKEOFF_ALT=1.0, MPC_TKO_SPEED=2.0)
    v = rig.vehicle
    assert v.takeoff(None, 488.0) == ACCEPTED  # accepted disarmed; climbs once armed
    rig.run(0.5)
    assert rig.core.state.pos_ned_m[2] == pytest.approx(0.0)
    assert v.arm(True) == ACCEPTED
    rig.run(3.0)
    assert v.nav_state == Px4Mode.HOLD
    assert rig.core.state.pos_ned_m[2] == pytest.approx(-1.0, abs=0.2)
    assert v.set_mode(Px4Mode.LAND) == ACCEPTED
    for _ in range(50):
        rig.run(0.1)
        if rig.core.state.landed:
            break
    assert rig.core.state.landed and v.armed
    rig.run(1.8)
    assert v.armed
    rig.run(0.3)
    assert not v.armed and any("landing" in t.text for t in v.outbox)


def land_rule(height_m: float) -> float:
    """PX4's auto-land speed at PX4's defaults: MPC_LAND_SPEED 0.7 m/s at and below
    MPC_LAND_ALT2 5 m, MPC_Z_VEL_MAX_DN 1.5 m/s above MPC_LAND_ALT1 10 m, linear between."""
    if height_m <= 5.0:
        return 0.7
    return 1.5 if height_m > 10.0 else 0.7 + 0.8 * (height_m - 5.0) / 5.0


def test_land_descends_at_px4s_speeds_by_height() -> None:
    """FlightTaskAuto::_prepareLandSetpoints: the descent speed interpolates the height above
    home between MPC_LAND_ALT2 and MPC_LAND_ALT1 (math::interpolate), recomputed as it goes."""
    rig = Rig()
    v = rig.vehicle
    assert v.arm(True) == ACCEPTED  # on the ground: home here
    rig.core.pos = np.array([0.0, 0.0, -20.0])
    assert v.set_mode(Px4Mode.LAND) == ACCEPTED
    seen: list[tuple[float, float]] = []
    for _ in range(40000):
        rig.vehicle.step(0.001)
        target = v.target
        assert isinstance(target, PositionTarget)
        seen.append((-float(rig.core.pos[2]), float(target.vel_ned_m_s[2])))
        if rig.core.state.landed:
            break
    assert rig.core.state.landed
    for height, vz in seen:
        assert vz == pytest.approx(land_rule(height), abs=0.01), height
    assert {round(vz, 1) for _, vz in seen} >= {1.5, 1.1, 0.7}  # all three stretches flown


def test_rtl_climbs_returns_descends_waits_and_lands_as_px4() -> None:
    """PX4 RTL (RtlDirect): the return altitude (RTL_RETURN_ALT, at least 2 NAV_ACC_RAD),
    home at it, down to RTL_DESCEND_ALT, RTL_LAND_DELAY there, then the landing speeds."""
    rig = Rig(RTL_RETURN_ALT=40.0, RTL_DESCEND_ALT=15.0, RTL_LAND_DELAY=2.0)
    v = rig.vehicle
    assert v.arm(True) == ACCEPTED  # on the ground: home here
    rig.core.pos = np.array([30.0, 0.0, -5.0])
    assert v.set_mode(Px4Mode.RTL) == ACCEPTED
    phases: list[tuple[str, float, float, float]] = []  # phase, t, height, distance from home
    for _ in range(120000):
        rig.vehicle.step(0.001)
        if v._rtl_phase and (not phases or phases[-1][0] != v._rtl_phase):
            pos = rig.core.pos
            phases.append((v._rtl_phase, v.t_s, -float(pos[2]), math.hypot(pos[0], pos[1])))
        if not v.armed:
            break
    assert [p[0] for p in phases] == ["climb", "return", "descend", "wait", "land"]
    (_, _, h0, d0), (_, _, h1, d1), (_, t2, h2, d2), (_, t3, h3, _), (_, t4, h4, _) = phases
    assert h0 == pytest.approx(5.0, abs=0.1) and d0 == pytest.approx(30.0, abs=0.1)
    assert h1 == pytest.approx(40.0, abs=0.8) and d1 == pytest.approx(30.0, abs=0.5)
    assert h2 == pytest.approx(40.0, abs=0.8) and d2 <= 1.0  # home at the return altitude
    assert h3 == pytest.approx(15.0, abs=0.8)  # down to RTL_DESCEND_ALT
    assert t4 - t3 == pytest.approx(2.0, abs=0.05) and h4 == pytest.approx(15.0, abs=0.8)
    assert not v.armed and rig.core.state.landed  # landed, then disarmed (COM_DISARM_LAND)
    assert "RTL: land at home" in [t.text for t in v.outbox]


def test_rtl_return_altitude_follows_px4s_cone_and_a_negative_delay_loiters() -> None:
    """RTL::calculate_return_alt_from_cone_half_angle: within NAV_ACC_RAD twice the distance,
    within RTL_MIN_DIST the RTL_CONE_ANG cone, never below 2 NAV_ACC_RAD outside NAV_ACC_RAD nor
    below the vehicle; RTL_LAND_DELAY -1 loiters at RTL_DESCEND_ALT ('RTL: completed,
    loitering')."""
    rig = Rig(NAV_ACC_RAD=2.0, RTL_MIN_DIST=30.0, RTL_RETURN_ALT=60.0)
    v = rig.vehicle
    for north, down, height in ((1.5, -1.0, 3.0), (20.0, -1.0, 20.0), (3.0, -1.0, 4.0),
                                (40.0, -1.0, 60.0), (1.0, -9.0, 9.0)):
        rig.core.pos = np.array([north, 0.0, down])
        assert -v._rtl_return_z() == pytest.approx(height), (north, down)
    rig.params.set("RTL_CONE_ANG", 0)  # no cone: RTL_RETURN_ALT
    rig.core.pos = np.array([1.5, 0.0, -1.0])
    assert -v._rtl_return_z() == pytest.approx(60.0)
    rig = Rig(RTL_RETURN_ALT=20.0, RTL_DESCEND_ALT=10.0, RTL_LAND_DELAY=-1.0)
    v = rig.vehicle
    assert v.arm(True) == ACCEPTED
    rig.core.pos = np.array([30.0, 0.0, -25.0])  # above the return altitude: no climb
    assert v.set_mode(Px4Mode.RTL) == ACCEPTED
    rig.run(60.0)
    assert v._rtl_phase == "wait" and v.armed
    assert -rig.core.pos[2] == pytest.approx(10.0, abs=0.8) and np.hypot(*rig.core.pos[:2]) < 1
    assert "RTL: completed, loitering" in [t.text for t in v.outbox]


def attitude_targets(rig: Rig, seconds: float, setpoint: Any = None, every_ms: int = 20
                     ) -> list[Any]:
    """Step the rig's vehicle (1 ms), feed ``setpoint`` every ``every_ms`` and collect the
    ATTITUDE_TARGET messages its telemetry sends (PX4's default 10 Hz)."""
    out = []
    tel = rig.telemetry
    for i in range(int(round(seconds / 0.001))):
        if setpoint is not None and i % every_ms == 0:
            rig.feed(setpoint)
        rig.vehicle.step(0.001)
        if rig.vehicle.t_s >= tel.next_due_s:
            out += [m for m in tel.due(rig.vehicle.t_s) if m.get_type() == "ATTITUDE_TARGET"]
    return out


def test_attitude_target_follows_the_setpoints_updates_at_most_at_its_rate() -> None:
    """PX4's ATTITUDE_TARGET stream (MavlinkStreamAttitudeTarget::send) sends when the attitude
    setpoint was published since its last message: offboard attitude setpoints at 5 Hz give
    5 Hz, at 50 Hz the stream's 10 Hz; stamped with the setpoint's time."""
    rig = Rig()
    v = rig.vehicle
    rig.feed(att(0.6))
    assert v.set_mode(Px4Mode.OFFBOARD) == ACCEPTED and v.arm(True) == ACCEPTED
    slow = attitude_targets(rig, 2.0, att(0.6), every_ms=200)
    assert len(slow) == 10
    sent_ms = [round(v.t_s * 1000) - 2000 + k * 200 for k in range(10)]
    got_ms = sorted(m.time_boot_ms for m in slow)  # one per setpoint, at its time (to the ms)
    assert all(abs(a - b) <= 1 for a, b in zip(got_ms, sent_ms)), (got_ms, sent_ms)
    fast = attitude_targets(rig, 2.0, att(0.6), every_ms=20)
    assert len(fast) == 20 and all(m.thrust == pytest.approx(0.6) for m in fast)


def test_attitude_target_is_silent_without_an_attitude_setpoint() -> None:
    """Disarmed in HOLD PX4's position controller still publishes (level at the heading, no
    thrust): ATTITUDE_TARGET at its rate. Disarmed in OFFBOARD with no setpoint nothing
    publishes an attitude or rates setpoint: no ATTITUDE_TARGET."""
    rig = Rig()
    v = rig.vehicle
    held = attitude_targets(rig, 1.0)
    assert len(held) == 10 and all(m.thrust == 0.0 for m in held)
    assert held[-1].q == pytest.approx([1.0, 0.0, 0.0, 0.0])
    assert v.set_mode(Px4Mode.OFFBOARD) == ACCEPTED
    assert attitude_targets(rig, 1.0) == []
    assert len(attitude_targets(rig, 1.0, att(0.3))) == 10  # the prestream's attitude setpoints


def test_attitude_target_with_body_rates_waits_half_a_second_then_resends_the_last() -> None:
    """Body-rate setpoints publish no attitude setpoint: PX4's stream sends nothing for 500 ms
    after the last one, then the last attitude setpoint again (its time) at each rates
    setpoint, at the stream's rate."""
    rig = Rig()
    v = rig.vehicle
    rig.feed(att(0.6))
    assert v.set_mode(Px4Mode.OFFBOARD) == ACCEPTED and v.arm(True) == ACCEPTED
    attitude_targets(rig, 1.0, att(0.6))
    t_att_ms = round(v.attitude_setpoint_t * 1000)
    rates = att(0.6, mask=128, rates=(0.1, 0.0, 0.0))
    quiet = attitude_targets(rig, 0.45, rates)
    assert quiet == []
    later = attitude_targets(rig, 1.0, rates)
    assert len(later) in (10, 11) and all(m.time_boot_ms == t_att_ms for m in later)


def test_unsupported_modes_are_refused() -> None:
    rig = Rig()
    assert rig.vehicle.set_mode(Px4Mode.STABILIZED) == TEMPORARILY_REJECTED  # needs RC
    assert rig.vehicle.nav_state == Px4Mode.HOLD
    assert rig.vehicle.arm(True) == 0
    assert rig.vehicle.set_mode(Px4Mode.MISSION) == TEMPORARILY_REJECTED  # armed, no mission
    assert rig.vehicle.nav_state == Px4Mode.HOLD


def test_modes_change_while_disarmed_as_px4_allows() -> None:
    rig = Rig()
    for mode in (Px4Mode.MISSION, Px4Mode.RTL, Px4Mode.POSCTL, Px4Mode.OFFBOARD, Px4Mode.HOLD):
        assert rig.vehicle.set_mode(mode) == 0 and rig.vehicle.nav_state == mode


# -- setpoint decoding --------------------------------------------------------------------------

def test_set_attitude_target_decoding() -> None:
    """Attitude and body rates both set (type_mask 0): PX4's handle_message_set_attitude_target
    publishes the attitude setpoint only (``if (attitude) ... else if (body_rates)``), the body
    yaw rate riding along as its yaw feed-forward; the roll and pitch rates are dropped."""
    rig = Rig()
    q = (math.cos(0.2), 0.0, 0.0, math.sin(0.2))
    rig.feed(att(0.4, mask=0, q=q, rates=(1.0, 1.0, 0.3)))  # attitude wins, yaw feed-forward
    req = rig.vehicle.offboard_request
    assert isinstance(req, AttitudeTarget) and req.q_ned_frd is not None
    assert rig.vehicle.setpoint_kind == "attitude"  # no rates setpoint beside it
    assert req.rates_frd_rad_s.tolist() == pytest.approx([0.0, 0.0, 0.3])
    stats = rig.handlers.stats
    rig.feed(att(0.4, mask=128 | 1 | 2))  # neither attitude nor rates
    rig.feed(att(0.4, target=2))
    assert (stats.rejected_setpoints, stats.ignored_setpoints, stats.foreign_target) == (0, 1, 1)
    rig.feed(att(0.4, q=(0.0, 0.0, 0.0, 0.0)))  # cannot be normalized
    rig.feed(att(math.nan))
    assert stats.rejected_setpoints == 2
    # what PX4 v1.14-1.16 accepts: flown as PX4 flies it
    rig.feed(att(0.4, mask=7 | 64))  # thrust ignored: a keep-alive, thrust 0
    req = rig.vehicle.offboard_request
    assert isinstance(req, AttitudeTarget) and req.thrust_norm == 0.0
    rig.feed(att(1.3))  # passed on: the allocation saturates it
    req = rig.vehicle.offboard_request
    assert isinstance(req, AttitudeTarget) and req.thrust_norm == pytest.approx(1.3)
    rig.feed(att(0.4, q=(0.5, 0.0, 0.0, 0.0)))  # copied; attitude control normalizes it
    req = rig.vehicle.offboard_request
    assert isinstance(req, AttitudeTarget) and req.q_ned_frd is not None
    assert req.q_ned_frd.tolist() == pytest.approx([1.0, 0.0, 0.0, 0.0])
    assert stats.rejected_setpoints == 2


def with_thrust_body(msg: Any, mav: Any, thrust_body: tuple[float, float, float]) -> bytes:
    """msg packed as a MAVLink 2 frame with SET_ATTITUDE_TARGET's thrust_body extension (which
    pymavlink's dialect does not pack): the 39-byte base payload, then three floats."""
    buf = bytearray(msg.pack(mav))
    payload = bytes(buf[10:10 + buf[1]]).ljust(39, b"\0") + struct.pack("<3f", *thrust_body)
    header = bytearray(buf[:10])
    header[1] = len(payload)
    crc = x25crc(bytes(header[1:]) + payload)
    crc.accumulate(bytes([msg.crc_extra]))
    return bytes(header) + payload + struct.pack("<H", crc.crc)


def test_thrust_body_is_flown_with_an_attitude_and_not_with_rates() -> None:
    """Bit 32 (ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET), as PX4's receiver takes it: with an
    attitude the thrust is thrust_body's (a multicopter flies -z, body FRD), the scalar thrust
    unused; with body rates alone PX4 takes the scalar thrust."""
    rig = Rig()
    frame = with_thrust_body(att(0.1, mask=7 | 32), rig.mav, (0.0, 0.0, -0.55))
    rig.handlers.handle(rig.mav.decode(bytearray(frame)))
    req = rig.vehicle.offboard_request
    assert isinstance(req, AttitudeTarget) and req.q_ned_frd is not None
    assert req.thrust_norm == pytest.approx(0.55)
    rates = with_thrust_body(att(0.3, mask=128 | 32, rates=(0.1, 0.0, 0.0)), rig.mav,
                             (0.0, 0.0, -0.9))
    rig.handlers.handle(rig.mav.decode(bytearray(rates)))
    req = rig.vehicle.offboard_request
    assert isinstance(req, AttitudeTarget) and req.q_ned_frd is None
    assert req.thrust_norm == pytest.approx(0.3)
    assert rig.handlers.stats.rejected_setpoints == 0


def test_set_position_target_frames() -> None:
    rig = Rig()
    rig.core.q = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])  # yaw 90 deg
    rig.feed(pos_msg(M.MAV_FRAME_BODY_NED, 1479, vel=(1.0, 0.0, 0.5)))  # MAVSDK velocity_body
    req = rig.vehicle.offboard_request
    assert isinstance(req, PositionTarget) and rig.vehicle.setpoint_kind == "velocity"
    assert np.all(np.isnan(req.pos_ned_m))
    assert req.vel_ned_m_s.tolist() == pytest.approx([0.0, 1.0, 0.5], abs=1e-9)  # nose east
    rig.feed(pos_msg(M.MAV_FRAME_LOCAL_NED, 2552, xyz=(1.0, 2.0, -3.0), yaw=0.5))
    req = rig.vehicle.offboard_request
    assert isinstance(req, PositionTarget)
    assert req.pos_ned_m.tolist() == [1.0, 2.0, -3.0] and np.all(np.isnan(req.vel_ned_m_s))
    assert req.yaw_rad == pytest.approx(0.5) and math.isnan(req.yaw_rate_rad_s)
    stats = rig.handlers.stats
    rig.feed(pos_msg(M.MAV_FRAME_LOCAL_OFFSET_NED, 2552))
    rig.feed(pos_msg(M.MAV_FRAME_LOCAL_NED, 3135 | 512, acc=(1.0, 0, 0)))  # force + accel
    rig.feed(pos_msg(M.MAV_FRAME_LOCAL_NED, 2552, xyz=(math.nan, 0.0, 0.0)))
    assert stats.rejected_setpoints == 3
    rig.feed(pos_msg(M.MAV_FRAME_LOCAL_NED, 0b111111111))  # nothing set
    assert stats.ignored_setpoints == 1
