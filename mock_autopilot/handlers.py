"""Incoming MAVLink: commands with PX4's ACKs, setpoints, parameters, PING and TIMESYNC.

Implements PX4's receiver rules (notes/px4-offboard.md sections 1.4, 3.1, 3.3, 4, 5, 7.5):
targets are checked (a command for another system is answered FAILED, or left to the component
it is forwarded to when another link has heard it), COMMAND_LONG and
COMMAND_INT share one dispatcher, unused NaN params are tolerated, unhandled commands are ACKed
UNSUPPORTED.
SET_ATTITUDE_TARGET and SET_POSITION_TARGET_LOCAL_NED are decoded with PX4's type_mask and frame
semantics; a valid one is the offboard keep-alive. Unlike PX4, non-finite or out-of-range values
in a used field reject the whole message (counted), so they never reach the flight core.
Everything ignored or rejected is counted in ``InputStats``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavio.messages import MAVLINK_MSG_ID_PROTOCOL_VERSION, set_attitude_thrust_body
from mavio.px4 import MAIN_AUTO, SUB_AUTO_MISSION, Px4Mode, decode_px4_mode
from mock_autopilot import params as pm
from mock_autopilot.flight import AttitudeTarget, PositionTarget, yaw_of
from mock_autopilot.geofence import fence_from_items, fence_upload_result
from mock_autopilot.mission import FENCE, MISSION, MissionStore
from mock_autopilot.telemetry import GeoOrigin, Telemetry
from mock_autopilot.vehicle import (ACCEPTED, DENIED, FAILED, FLAG_AUTO, FLAG_CUSTOM,
                                    FLAG_GUIDED, DO_CHANGE_SPEED, FLAG_MANUAL, FLAG_STABILIZE, FORCE_MAGIC,
                                    NAV_WAYPOINT,
                                    SEV_CRITICAL, SEV_INFO, SEV_WARNING, TEMPORARILY_REJECTED,
                                    UNSUPPORTED,
                                    Leg, SetpointKind, Vehicle)
from quadmodel import frames

M = mavlink2
INT32_MAX = 2147483647
NAN_BITS_INT = 0x7FF80000  #: COMMAND_INT x/y holding the bits of a NaN (PX4 denies it)
#: Bounds beyond which a setpoint field is rejected as out of range.
MAX_POS_M = 1.0e4
MAX_VEL_M_S = 100.0
MAX_ACC_M_S2 = 100.0
#: MAV_FRAME values with latitude and longitude (the relative ones: altitude above home)
GLOBAL_FRAMES = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                 M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT,
                 M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)
RELATIVE_FRAMES = (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                   M.MAV_FRAME_GLOBAL_TERRAIN_ALT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)
MAX_RATE_RAD_S = 50.0
Q_NORM_TOL = 1e-3  #: --lint: a quaternion whose norm is further than this from 1
Q_NORM_MIN = 1e-6  #: a quaternion this short cannot be normalized: rejected
SETPOINT_MIN_HZ = 2.0  #: PX4: offboard needs setpoints faster than this
LINT_REPEAT_S = 5.0  #: a lint finding of one kind is said at most this often

# SET_ATTITUDE_TARGET type_mask (ATTITUDE_TARGET_TYPEMASK)
ATT_ROLL_RATE_IGNORE, ATT_PITCH_RATE_IGNORE, ATT_YAW_RATE_IGNORE = 1, 2, 4
ATT_THRUST_BODY_SET, ATT_THROTTLE_IGNORE, ATT_ATTITUDE_IGNORE = 32, 64, 128
# SET_POSITION_TARGET_* type_mask (POSITION_TARGET_TYPEMASK)
POS_IGNORE = (1, 2, 4)
VEL_IGNORE = (8, 16, 32)
ACC_IGNORE = (64, 128, 256)
FORCE_SET, YAW_IGNORE, YAW_RATE_IGNORE = 512, 1024, 2048


@dataclass(slots=True)
class InputStats:
    """What arrived and what became of it."""

    handled: int = 0
    foreign_target: int = 0  #: addressed to another system or component
    unknown_messages: int = 0  #: message types the mock does not handle
    rejected_setpoints: int = 0  #: NaN, out of range, bad frame or mask
    ignored_setpoints: int = 0  #: valid but carrying nothing PX4 acts on (no keep-alive)
    unsupported_commands: int = 0
    own_echo: int = 0  #: came from the mock's own ids
    malformed: int = 0  #: decoded but with field values the handler could not use
    rejected_setup_signing: int = 0  #: SETUP_SIGNING while a key is active or armed
    reasons: dict[str, int] = field(default_factory=dict)

    def count(self, what: str, reason: str) -> None:
        setattr(self, what, getattr(self, what) + 1)
        self.reasons[reason] = self.reasons.get(reason, 0) + 1


class Handlers:
    """Dispatches one decoded message at a time; replies go through ``send``."""

    def __init__(self, vehicle: Vehicle, params: pm.ParamStore, telemetry: Telemetry,
                 origin: GeoOrigin, *, sysid: int, compid: int,
                 send: Callable[[Any], object],
                 setup_signing: Callable[[bytes, int], bool] | None = None,
                 lint: bool = False) -> None:
        self.vehicle = vehicle
        self._setup_signing_cb = setup_signing
        self.params = params
        self.telemetry = telemetry
        self.origin = origin
        self.sysid = sysid
        self.compid = compid
        self.send = send
        self.stats = InputStats()
        #: (system, component) -> a link other than the one being served heard that component
        #: (the runner's; PX4 forwards a command for it there instead of answering FAILED)
        self.forwarded: Callable[[int, int], bool] | None = None
        self.lint_enabled = lint
        self.lint_findings: dict[str, dict[str, object]] = {}  #: kind -> count, example
        self._lint_said: dict[str, float] = {}
        self._last_setpoint_s = -math.inf
        self._dispatch: dict[str, Callable[[Any], None]] = {
            "COMMAND_LONG": self._command_long,
            "COMMAND_INT": self._command_int,
            "SET_MODE": self._set_mode,
            "SET_ATTITUDE_TARGET": self._set_attitude_target,
            "SET_POSITION_TARGET_LOCAL_NED": self._set_position_target_local_ned,
            "SET_POSITION_TARGET_GLOBAL_INT": self._set_position_target_global_int,
            "PARAM_REQUEST_LIST": self._param_request_list,
            "PARAM_REQUEST_READ": self._param_request_read,
            "PARAM_SET": self._param_set,
            "PING": self._ping,
            "TIMESYNC": self._timesync,
            "SETUP_SIGNING": self._setup_signing,
            "HEARTBEAT": lambda msg: None,
            "COMMAND_ACK": lambda msg: None,
        }
        self.mission = MissionStore({FENCE: fence_upload_result})
        self._mission_list = self.mission.lists[MISSION]  #: the lists the vehicle was given
        self._fence_list = self.mission.lists[FENCE]
        for kind in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST_LIST",
                     "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_CLEAR_ALL",
                     "MISSION_SET_CURRENT", "MISSION_ACK"):
            self._dispatch[kind] = self._mission

    def handle(self, msg: Any) -> None:
        """Act on one message; never raises for hostile content."""
        if (msg.get_srcSystem(), msg.get_srcComponent()) == (self.sysid, self.compid):
            self.stats.count("own_echo", "same sysid/compid as the autopilot")
            return
        handler = self._dispatch.get(msg.get_type())
        if handler is None:
            target = getattr(msg, "target_system", None)
            if target is not None and target not in (0, self.sysid):
                self.stats.count("foreign_target", msg.get_type())
            else:
                self.stats.count("unknown_messages", msg.get_type())
            return
        try:
            handler(msg)
        except (ValueError, TypeError, OverflowError, AttributeError) as exc:
            self.stats.count("malformed", f"{msg.get_type()}: {type(exc).__name__}: {exc}"[:120])
            return
        self.stats.handled += 1

    def _for_me(self, msg: Any, *, any_component: bool = False,
                broadcast_ok: bool = False) -> bool:
        """PX4's target rules (notes 1.4): our sysid (or 0 where broadcast_ok, as for setpoints)
        and our component or 0."""
        systems = (self.sysid, 0) if broadcast_ok else (self.sysid,)
        ok = msg.target_system in systems and (
            any_component or msg.target_component in (0, self.compid))
        if not ok:
            self.stats.count("foreign_target", msg.get_type())
        return ok

    # -- missions -----------------------------------------------------------------------------

    def _mission(self, msg: Any) -> None:
        """The mission protocol (mock_autopilot.mission); a completed mission upload is handed
        to the vehicle in local terms."""
        # PX4's CHECK_SYSID_COMPID_MISSION: our system or 0, and our component, 0 or the
        # mission planner's (190)
        if msg.target_system not in (0, self.sysid) or msg.target_component not in (
                0, self.compid, M.MAV_COMP_ID_MISSIONPLANNER):
            self.stats.count("foreign_target", msg.get_type())
            return
        store = self.mission
        version = store.version
        for reply in store.handle(msg):
            self.send(reply)
        if store.version != version:
            if store.lists[FENCE] is not self._fence_list:
                self._fence_list = store.lists[FENCE]
                fence, problems = fence_from_items(self._fence_list, lambda lat, lon: (
                    self.origin.local(lat, lon, self.origin.alt_amsl_m)))
                self.vehicle.set_geofence(fence)
                for text in problems:
                    self.vehicle.say(SEV_WARNING, f"Geofence: {text} ignored")
            if store.lists[MISSION] is not self._mission_list:
                self._mission_list = store.lists[MISSION]
                self.vehicle.set_mission(self._legs())
        if msg.get_type() == "MISSION_SET_CURRENT" and store.current < len(store.mission):
            self.vehicle.set_mission_current(store.current)

    def _legs(self) -> list[Leg]:
        """The mission's items as the vehicle flies them (local NED; global frames through the
        home origin, relative altitudes above home)."""
        home = self.vehicle.home_pos_ned_m
        home_alt = self.origin.alt_amsl_m - float(home[2])
        legs = []
        for it in self.mission.mission:
            nan = math.nan
            pos = [nan, nan, nan]
            if it.frame in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT,
                            M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                            M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
                relative = it.frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                        M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
                alt_amsl = home_alt + it.z if relative else it.z
                local = self.origin.local(it.lat_deg, it.lon_deg, alt_amsl)
                if it.x != 0 or it.y != 0:  # 0, 0: here (a takeoff or landing in place)
                    pos[0], pos[1] = float(local[0]), float(local[1])
                pos[2] = float(local[2])
            elif it.frame == M.MAV_FRAME_LOCAL_NED:
                pos = [it.x * 1e-4, it.y * 1e-4, it.z]
            hold = it.params[0] if it.command == NAV_WAYPOINT and math.isfinite(
                it.params[0]) else 0.0
            accept = it.params[1] if it.command == NAV_WAYPOINT and math.isfinite(
                it.params[1]) else nan
            speed = it.params[1] if it.command == DO_CHANGE_SPEED else nan
            legs.append(Leg(it.seq, it.command, (pos[0], pos[1], pos[2]), accept, hold, speed))
        return legs

    def _setup_signing(self, msg: Any) -> None:
        """SETUP_SIGNING: a key only while none is active (PX4 v1.17+), never while armed."""
        if not self._for_me(msg):
            return
        key = bytes(msg.secret_key)
        if (self._setup_signing_cb is None or self.vehicle.armed or len(key) != 32
                or not self._setup_signing_cb(key, int(msg.initial_timestamp))):
            self.stats.count("rejected_setup_signing", "a key is active, or armed, or zero")
            return
        self.vehicle.say(SEV_INFO, "MAVLink signing key set")

    # -- commands -----------------------------------------------------------------------------

    def _command_long(self, msg: Any) -> None:
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        self._command(msg, p, looks_like_int=(
            _near(msg.param5, INT32_MAX) and _near(msg.param6, INT32_MAX)))

    def _command_int(self, msg: Any) -> None:
        p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        self._command(msg, p, looks_like_int=(msg.x == NAN_BITS_INT and msg.y == NAN_BITS_INT))

    def _command(self, msg: Any, p: list[float], *, looks_like_int: bool) -> None:
        """A command (PX4 MavlinkReceiver::handle_message_command_both): one for another
        system or component (evaluate_target_ok) is answered FAILED, unless that component
        was heard on another (forwarding) link: PX4 then stays silent and forwards it, its
        target answers (Mavlink::component_was_seen; PX4 PR #17871 of 2021)."""
        cmd = msg.command
        if cmd in (M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, M.MAV_CMD_REQUEST_PROTOCOL_VERSION):
            target_ok = msg.target_system in (0, self.sysid)  # broadcast, any component
            if not target_ok:
                self.stats.count("foreign_target", msg.get_type())
        else:
            target_ok = self._for_me(msg)
        if not target_ok:
            forwarded = self.forwarded
            if forwarded is None or not forwarded(msg.target_system, msg.target_component):
                self._ack(msg, cmd, FAILED)
            return
        if looks_like_int:
            result = DENIED
        elif cmd == M.MAV_CMD_DO_REPOSITION:
            result = self._reposition(msg, p)
        else:
            result = self._run_command(cmd, p)
        if result == UNSUPPORTED:
            self.stats.count("unsupported_commands", f"command {cmd}")
        self._ack(msg, cmd, result)

    def _reposition(self, msg: Any, p: list[float]) -> int:
        """DO_REPOSITION (MAVSDK goto_location): COMMAND_INT in its frame (degE7, AMSL or
        relative altitude), COMMAND_LONG with degrees and AMSL; NaN keeps a coordinate.
        param2 must be MAV_DO_REPOSITION_FLAGS_CHANGE_MODE and no other bit, else UNSUPPORTED
        (PX4 Commander::handle_command)."""
        flags = int(p[1]) if math.isfinite(p[1]) and 0.0 <= p[1] < 2.0 ** 32 else 0
        if flags & 1 == 0 or flags & ~1:
            return UNSUPPORTED
        if msg.get_type() == "COMMAND_INT":
            frame = int(msg.frame)
            if frame not in GLOBAL_FRAMES:
                return UNSUPPORTED
            lat, lon, alt = msg.x * 1e-7, msg.y * 1e-7, float(msg.z)
            relative = frame in RELATIVE_FRAMES
        else:
            lat, lon, alt, relative = p[4], p[5], p[6], False
        if not all(math.isfinite(v) or math.isnan(v) for v in (lat, lon, alt, p[0])):
            return DENIED
        home_alt = self.origin.alt_amsl_m - float(self.vehicle.home_pos_ned_m[2])
        alt_amsl = home_alt + alt if relative else alt
        local = self.origin.local(lat if math.isfinite(lat) else self.origin.lat_deg,
                                  lon if math.isfinite(lon) else self.origin.lon_deg,
                                  alt_amsl if math.isfinite(alt_amsl) else 0.0)
        goal = np.array([local[0] if math.isfinite(lat) else math.nan,
                         local[1] if math.isfinite(lon) else math.nan,
                         local[2] if math.isfinite(alt_amsl) else math.nan])
        return self.vehicle.reposition(goal, p[0] if math.isfinite(p[0]) else math.nan)

    def _mission_start(self, first: float) -> int:
        """MISSION_START (PX4 Commander::handle_command, VEHICLE_CMD_MISSION_START): DENIED
        without a valid mission or with a first item outside it (-1 up to its last); else
        AUTO.MISSION and the arming, TEMPORARILY_REJECTED if either is refused. The navigator
        starts at ``first`` where it is an item (-1: where the mission stands)."""
        v = self.vehicle
        if not v.legs:
            v.say(SEV_CRITICAL, "Mission start denied! No valid mission")
            return DENIED
        if not (math.isfinite(first) and -1 <= first < len(v.legs)):
            return DENIED
        if first >= 0:  # the navigator's part (Navigator::run), whatever the commander's
            v.set_mission_current(int(first))
        if v.set_mode(Px4Mode.MISSION) != ACCEPTED or v.arm(True) != ACCEPTED:
            v.say(SEV_CRITICAL, "Mission start denied")
            return TEMPORARILY_REJECTED
        return ACCEPTED

    def _ack(self, msg: Any, cmd: int, result: int) -> None:
        """COMMAND_ACK to the requester, after the STATUSTEXT explaining it."""
        for text in self.telemetry.statustexts():
            self.send(text)
        self.send(M.MAVLink_command_ack_message(cmd, result, 0, 0, msg.get_srcSystem(),
                                                msg.get_srcComponent()))

    def _run_command(self, cmd: int, p: list[float]) -> int:
        v = self.vehicle
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(p[0]) or round(p[0]) not in (0, 1):
                v.say(SEV_CRITICAL, "Unsupported ARM_DISARM param")
                return UNSUPPORTED
            force = math.isfinite(p[1]) and round(p[1]) == FORCE_MAGIC
            return v.arm(round(p[0]) == 1, force)
        if cmd == M.MAV_CMD_DO_SET_MODE:
            return self._do_set_mode(p[0], p[1], p[2])
        if cmd == M.MAV_CMD_NAV_TAKEOFF:
            alt = p[6] if math.isfinite(p[6]) else None
            return v.takeoff(alt, self.origin.alt_amsl_m - float(v.home_pos_ned_m[2]))
        if cmd == M.MAV_CMD_NAV_LAND:
            return v.set_mode(Px4Mode.LAND)
        if cmd == M.MAV_CMD_DO_CHANGE_SPEED:
            return v.change_speed(p[1])
        if cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return v.set_mode(Px4Mode.RTL)
        if cmd == M.MAV_CMD_MISSION_START:
            return self._mission_start(p[0])
        if cmd == M.MAV_CMD_REQUEST_MESSAGE:
            return self._send_message(p[0])
        if cmd == M.MAV_CMD_GET_HOME_POSITION:
            return self._send_message(M.MAVLINK_MSG_ID_HOME_POSITION)
        if cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._send_message(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        if cmd == M.MAV_CMD_REQUEST_PROTOCOL_VERSION:
            return self._send_message(MAVLINK_MSG_ID_PROTOCOL_VERSION)
        if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            if not math.isfinite(p[0]) or not 0 <= p[0] < 2 ** 24:
                return DENIED
            return self.telemetry.set_interval(int(p[0]), p[1])
        if cmd == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            if not math.isfinite(p[0]) or not 0 <= p[0] < 2 ** 24:
                return DENIED
            self.send(M.MAVLink_message_interval_message(
                int(p[0]), self.telemetry.interval_us(int(p[0]))))
            return ACCEPTED
        return UNSUPPORTED

    def _send_message(self, msg_id: float) -> int:
        if not math.isfinite(msg_id) or not 0 <= msg_id < 2 ** 24:
            return DENIED
        msg = self.telemetry.build(int(msg_id))
        if msg is None:
            return DENIED
        self.send(msg)  # PX4 sends the message before the ACK
        return ACCEPTED

    def _do_set_mode(self, base: float, main: float, sub: float) -> int:
        """DO_SET_MODE / SET_MODE decoding as PX4's commander (notes 4.2)."""
        base_i = int(base) if math.isfinite(base) else 0
        if base_i & FLAG_CUSTOM:
            main_i = int(main) if math.isfinite(main) else 0
            sub_i = int(sub) if math.isfinite(sub) else 0
            if main_i == MAIN_AUTO and sub_i == 0:
                sub_i = SUB_AUTO_MISSION
            mode = decode_px4_mode(((sub_i & 0xFF) << 24) | ((main_i & 0xFF) << 16))
            label = "Unsupported auto mode" if main_i == MAIN_AUTO else f"mode {main_i}"
            if mode is None:
                self.vehicle.say(SEV_CRITICAL, label)
                return TEMPORARILY_REJECTED
            return self.vehicle.set_mode(mode)
        if base_i & FLAG_AUTO:
            return self.vehicle.set_mode(Px4Mode.MISSION)
        if base_i & FLAG_MANUAL:
            if base_i & FLAG_GUIDED:
                return self.vehicle.set_mode(Px4Mode.POSCTL)
            if base_i & FLAG_STABILIZE:
                return self.vehicle.set_mode(Px4Mode.STABILIZED)
            return self.vehicle.set_mode(Px4Mode.MANUAL)
        return self.vehicle.set_mode(None, f"base mode {base_i}")

    def _set_mode(self, msg: Any) -> None:
        """SET_MODE: converted to DO_SET_MODE and ACKed as one, as PX4's receiver does."""
        if msg.target_system != self.sysid:
            self.stats.count("foreign_target", "SET_MODE")
            return
        cm = int(msg.custom_mode)
        result = self._do_set_mode(float(msg.base_mode), float((cm >> 16) & 0xFF),
                                   float((cm >> 24) & 0xFF))
        self._ack(msg, M.MAV_CMD_DO_SET_MODE, result)

    # -- setpoints ----------------------------------------------------------------------------

    def _reject(self, reason: str) -> None:
        self.stats.count("rejected_setpoints", reason)

    def _set_attitude_target(self, msg: Any) -> None:
        """PX4 handle_message_set_attitude_target (notes 5.1)."""
        if not self._for_me(msg, broadcast_ok=True):
            return
        mask = int(msg.type_mask)
        use_att = not mask & ATT_ATTITUDE_IGNORE
        use_rates = not mask & ATT_ROLL_RATE_IGNORE and not mask & ATT_PITCH_RATE_IGNORE
        if not use_att and not use_rates:
            self.stats.count("ignored_setpoints", "SET_ATTITUDE_TARGET: no attitude or rates")
            return
        thrust = float(msg.thrust)
        if use_att and mask & ATT_THRUST_BODY_SET:
            # PX4 copies thrust_body into the attitude setpoint; a multicopter flies its z
            # (body FRD: up is negative). With rates alone PX4 takes the scalar thrust.
            thrust = -set_attitude_thrust_body(msg)[2]
        elif mask & ATT_THROTTLE_IGNORE:  # PX4 v1.14-1.16: a keep-alive all the same, thrust 0
            self.lint("throttle_ignore", "SET_ATTITUDE_TARGET ignores thrust (bit 64): PX4 "
                      "v1.14-1.16 flies thrust 0")
            thrust = 0.0
        if not math.isfinite(thrust):
            self._reject("SET_ATTITUDE_TARGET: thrust not finite")
            return
        if not 0.0 <= thrust <= 1.0:  # PX4 passes it on; the allocation saturates it
            self.lint("thrust_range", f"SET_ATTITUDE_TARGET thrust {thrust:.2f} outside [0, 1]")
        yaw_rate_used = not mask & ATT_YAW_RATE_IGNORE
        rates = np.array([msg.body_roll_rate, msg.body_pitch_rate,
                          msg.body_yaw_rate if yaw_rate_used else 0.0], dtype=float)
        if use_att:  # PX4: if (attitude) {...} else if (body_rates) {...}: never both
            rates[:2] = 0.0  # attitude wins; only the yaw rate is a feed-forward
        elif not yaw_rate_used:
            rates[2] = math.nan  # rates mode, yaw ignored: hold the current yaw rate (as PX4)
        used = rates if use_att else rates[:2 + int(yaw_rate_used)]
        if not (np.all(np.isfinite(used)) and np.all(np.abs(used) <= MAX_RATE_RAD_S)):
            self._reject("SET_ATTITUDE_TARGET: body rates not finite or too large")
            return
        q: np.ndarray | None = None
        kind: SetpointKind = "body_rate"
        if use_att:
            q = np.array(msg.q, dtype=float)
            norm = float(np.linalg.norm(q)) if np.all(np.isfinite(q)) else math.nan
            if not (math.isfinite(norm) and norm > Q_NORM_MIN):
                self._reject("SET_ATTITUDE_TARGET: quaternion not finite or zero")
                return
            if abs(norm - 1.0) > Q_NORM_TOL:  # PX4 copies it; its attitude control normalizes
                self.lint("quaternion_norm", f"SET_ATTITUDE_TARGET quaternion norm {norm:.3f}")
            q = q / norm
            kind = "attitude"
        self._setpoint_rate_lint()
        self.vehicle.offboard_setpoint(kind, AttitudeTarget(q, rates, thrust))

    def lint(self, kind: str, text: str) -> None:
        """A client message PX4 accepts but that is likely a bug: counted, and with --lint said
        in STATUSTEXT (once per kind every LINT_REPEAT_S) and in the summary."""
        if not self.lint_enabled:
            return
        entry = self.lint_findings.setdefault(kind, {"count": 0, "example": text})
        entry["count"] = int(entry["count"]) + 1
        t = self.vehicle.t_s
        if t - self._lint_said.get(kind, -math.inf) >= LINT_REPEAT_S:
            self._lint_said[kind] = t
            self.vehicle.say(SEV_WARNING, f"lint: {text}")

    def _setpoint_rate_lint(self) -> None:
        """PX4 wants offboard setpoints faster than 2 Hz: a longer gap in a stream is flagged."""
        t = self.vehicle.t_s
        gap = t - self._last_setpoint_s
        if 1.0 / SETPOINT_MIN_HZ < gap < self.params.getf("COM_OF_LOSS_T") * 5.0:
            self.lint("setpoint_rate", f"offboard setpoints {gap:.2f} s apart (PX4 wants "
                      f"> {SETPOINT_MIN_HZ:g} Hz)")
        self._last_setpoint_s = t

    def _set_position_target_global_int(self, msg: Any) -> None:
        """PX4 handle_message_set_position_target_global_int: the position through the home
        origin into local NED, then the same as SET_POSITION_TARGET_LOCAL_NED."""
        if not self._for_me(msg, broadcast_ok=True):
            return
        frame = int(msg.coordinate_frame)
        if frame not in GLOBAL_FRAMES or frame in (M.MAV_FRAME_GLOBAL,
                                                   M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                                   M.MAV_FRAME_GLOBAL_TERRAIN_ALT):
            self._reject(f"SET_POSITION_TARGET_GLOBAL_INT: frame {frame} not supported")
            return
        home_alt = self.origin.alt_amsl_m - float(self.vehicle.home_pos_ned_m[2])
        alt = float(msg.alt)
        alt_amsl = home_alt + alt if frame in RELATIVE_FRAMES else alt
        if not math.isfinite(alt_amsl):
            self._reject("SET_POSITION_TARGET_GLOBAL_INT: altitude not finite")
            return
        x, y, z = self.origin.local(msg.lat_int * 1e-7, msg.lon_int * 1e-7, alt_amsl)
        local = M.MAVLink_set_position_target_local_ned_message(
            msg.time_boot_ms, msg.target_system, msg.target_component, M.MAV_FRAME_LOCAL_NED,
            msg.type_mask, float(x), float(y), float(z), msg.vx, msg.vy, msg.vz, msg.afx,
            msg.afy, msg.afz, msg.yaw, msg.yaw_rate)
        self._set_position_target_local_ned(local)

    def _set_position_target_local_ned(self, msg: Any) -> None:
        """PX4 handle_message_set_position_target_local_ned (notes 5.2)."""
        if not self._for_me(msg, broadcast_ok=True):
            return
        mask = int(msg.type_mask)
        frame = int(msg.coordinate_frame)
        name = "SET_POSITION_TARGET_LOCAL_NED"
        if frame not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_NED):
            self.vehicle.say(SEV_CRITICAL, f"coordinate frame {frame} unsupported")
            self._reject(f"{name}: frame {frame} unsupported")
            return
        pos = _component(mask, POS_IGNORE, (msg.x, msg.y, msg.z))
        vel = _component(mask, VEL_IGNORE, (msg.vx, msg.vy, msg.vz))
        acc = _component(mask, ACC_IGNORE, (msg.afx, msg.afy, msg.afz))
        yaw = math.nan if mask & YAW_IGNORE else float(msg.yaw)
        yaw_rate = math.nan if mask & YAW_RATE_IGNORE else float(msg.yaw_rate)
        for values, ignore, limit, what in ((pos, POS_IGNORE, MAX_POS_M, "position"),
                                            (vel, VEL_IGNORE, MAX_VEL_M_S, "velocity"),
                                            (acc, ACC_IGNORE, MAX_ACC_M_S2, "acceleration")):
            used = np.array([not mask & bit for bit in ignore])
            if np.any(used) and not (np.all(np.isfinite(values[used]))
                                     and np.all(np.abs(values[used]) <= limit)):
                self._reject(f"{name}: {what} not finite or out of range")
                return
        if not mask & YAW_IGNORE and not math.isfinite(yaw):
            self._reject(f"{name}: yaw not finite")
            return
        if not mask & YAW_RATE_IGNORE and not (math.isfinite(yaw_rate)
                                               and abs(yaw_rate) <= MAX_RATE_RAD_S):
            self._reject(f"{name}: yaw rate not finite or too large")
            return
        if mask & FORCE_SET and not np.all(np.isnan(acc)):
            self.vehicle.say(SEV_CRITICAL, "SET_POSITION_TARGET: force not supported")
            self._reject(f"{name}: force setpoints not supported")
            return
        if frame == M.MAV_FRAME_BODY_NED:
            q = self.vehicle.state.q_ned_frd
            pos = np.full(3, np.nan)  # body position setpoints are unsupported in PX4
            vel = np.full(3, np.nan) if np.any(np.isnan(vel)) else (
                frames.rot_enu_from_flu(0.0, 0.0, yaw_of(q)) @ vel)  # Rz(yaw): heading only
            acc = np.full(3, np.nan) if np.any(np.isnan(acc)) else frames.rot_from_quat(q) @ acc
        present = [not np.all(np.isnan(v)) for v in (pos, vel, acc)]
        if not any(present):
            self.stats.count("ignored_setpoints", f"{name} invalid: nothing set")
            return
        kind: SetpointKind = ("position" if present[0] else
                              "velocity" if present[1] else "acceleration")
        self._setpoint_rate_lint()
        self.vehicle.offboard_setpoint(kind, PositionTarget(pos, vel, acc, yaw, yaw_rate))

    # -- parameters ---------------------------------------------------------------------------

    def _param_value(self, defn: pm.ParamDef, value: float | int) -> Any:
        return M.MAVLink_param_value_message(
            defn.name.encode("ascii"), pm.encode_wire(defn, value), defn.mav_type,
            len(self.params), self.params.index(defn.name))

    def _param_request_list(self, msg: Any) -> None:
        if not self._for_me(msg):
            return
        for defn, value in self.params.items():
            self.send(self._param_value(defn, value))

    def _param_request_read(self, msg: Any) -> None:
        if not self._for_me(msg):
            return
        index = int(msg.param_index)
        if index >= 0:
            if index >= len(self.params):
                self.stats.count("unknown_messages", "PARAM_REQUEST_READ: index out of range")
                return
            defn = pm.PARAMS[index]
        else:
            try:
                defn = pm.param_def(_param_name(msg.param_id))
            except pm.ParamError:
                self.stats.count("unknown_messages", "PARAM_REQUEST_READ: unknown name")
                return
        self.send(self._param_value(defn, self.params.get(defn.name)))

    def _param_set(self, msg: Any) -> None:
        if not self._for_me(msg):
            return
        name = _param_name(msg.param_id)
        try:
            defn = pm.param_def(name)
        except pm.ParamError:
            self.vehicle.say(SEV_CRITICAL, f"[pm] unknown param: {name}"[:50])
            self.stats.count("unknown_messages", "PARAM_SET: unknown name")
            return
        wire_type = M.MAV_PARAM_TYPE_INT32 if defn.type == "INT32" else M.MAV_PARAM_TYPE_REAL32
        if int(msg.param_type) != wire_type:  # PX4: "param types mismatch", the set is dropped
            self.vehicle.say(SEV_CRITICAL, f"param types mismatch param: {name}"[:50])
            self.stats.count("rejected_setpoints", "PARAM_SET: param_type mismatch")
            return
        try:
            self.params.set(name, pm.decode_wire(defn, float(msg.param_value)))
        except pm.ParamError as exc:
            self.vehicle.say(SEV_CRITICAL, str(exc)[:50])
            self.stats.count("rejected_setpoints", "PARAM_SET: invalid value")
        else:
            if name in ("MAV_SYS_ID", "MAV_COMP_ID", "MAV_TYPE"):
                self.vehicle.say(SEV_INFO, f"{name} applies after a restart")
        # PX4 answers with the value now in force (the old one if the set was refused)
        for text in self.telemetry.statustexts():
            self.send(text)
        self.send(self._param_value(defn, self.params.get(name)))

    # -- link services ------------------------------------------------------------------------

    def _ping(self, msg: Any) -> None:
        """PX4 echoes a PING addressed to everyone, targeted at the sender."""
        if msg.target_system == 0 and msg.target_component == 0:
            self.send(M.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                             msg.get_srcComponent()))

    def _timesync(self, msg: Any) -> None:
        """Answer requests (tc1 = 0) with our boot clock in ns; replies to ours are ignored."""
        if msg.tc1 == 0:
            self.send(self.telemetry.timesync_reply(int(msg.ts1)))


def _near(value: float, target: float) -> bool:
    return math.isfinite(value) and abs(value - target) <= 2.0


def _component(mask: int, bits: tuple[int, int, int], values: tuple[float, float, float]
               ) -> np.ndarray:
    return np.array([math.nan if mask & b else float(v) for b, v in zip(bits, values)])


def _param_name(raw: Any) -> str:
    text = raw.decode("ascii", "replace") if isinstance(raw, (bytes, bytearray)) else str(raw)
    return text.split("\x00", 1)[0].strip()
