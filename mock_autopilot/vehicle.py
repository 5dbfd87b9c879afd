"""The PX4-like vehicle state machine: arming, modes, offboard signal and failsafe, auto-disarm.

Owns what PX4's commander decides (notes/px4-offboard.md sections 2, 4.2-4.5, 6): the user's
mode intention and the actual nav_state, arming and disarming with PX4's rules and STATUSTEXT
reasons, the offboard keep-alive (fresh within COM_OF_LOSS_T), the offboard-loss fallback of
COM_OBL_RC_ACT (OFFBOARD_LOSS_ACTIONS) and the return to OFFBOARD when the signal comes back
(section 6.4), TAKEOFF to MIS_TAKEOFF_ALT then HOLD, LAND at PX4's landing speeds, RTL through
RTL_PHASES, auto-disarm after
landing (COM_DISARM_LAND) and when there is no takeoff after arming (COM_DISARM_PRFLT). It turns
the active mode into the flight core's request each step and resets the core's integrators when
the mode changes. No I/O: handlers call in, telemetry reads out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal, Protocol

import numpy as np

from mavio.px4 import Px4Mode
from mock_autopilot.flight import (AttitudeTarget, ControlRequest, FlightGains, FlightState,
                                   Idle, PositionTarget, altitude_hold_target, hold_target,
                                   land_speed_m_s, land_target, stabilized_target,
                                   takeoff_target)
from mock_autopilot.geofence import Geofence
from mock_autopilot.params import ParamStore

SetpointKind = Literal["position", "velocity", "acceleration", "attitude", "body_rate"]

# MAV_RESULT, MAV_SEVERITY, MAV_STATE, MAV_LANDED_STATE, MAV_MODE_FLAG values (common.xml).
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
#: NAV_TAKEOFF to within this of the vehicle's height: nothing to climb, the take-off is done
TAKEOFF_NOTHING_TO_CLIMB_M = 0.05
SEV_CRITICAL, SEV_WARNING, SEV_NOTICE, SEV_INFO = 2, 4, 5, 6
STATE_STANDBY, STATE_ACTIVE, STATE_CRITICAL = 3, 4, 5
LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 1, 2, 3, 4
FLAG_CUSTOM, FLAG_AUTO, FLAG_GUIDED, FLAG_STABILIZE, FLAG_MANUAL, FLAG_ARMED = 1, 4, 8, 16, 64, 128

#: The modes the mock flies; PX4's others (MANUAL, ALTCTL, STABILIZED, ACRO need RC; READY) are
#: refused.
SUPPORTED_MODES = (Px4Mode.OFFBOARD, Px4Mode.HOLD, Px4Mode.LAND, Px4Mode.TAKEOFF, Px4Mode.POSCTL,
                   Px4Mode.MISSION, Px4Mode.RTL)
#: PX4's names in its "Switching to ... is currently not possible" messages.
MODE_NAMES = {Px4Mode.MANUAL: "Manual", Px4Mode.ALTCTL: "Altitude", Px4Mode.POSCTL: "Position",
              Px4Mode.READY: "Ready", Px4Mode.TAKEOFF: "Takeoff", Px4Mode.HOLD: "Hold",
              Px4Mode.MISSION: "Mission", Px4Mode.RTL: "Return", Px4Mode.LAND: "Land",
              Px4Mode.ACRO: "Acro", Px4Mode.OFFBOARD: "Offboard",
              Px4Mode.STABILIZED: "Stabilized"}
FORCE_MAGIC = 21196
#: COM_OBL_RC_ACT -> (PX4's name, the nav_state it falls back to; None: the motors stop), as
#: PX4 v1.14-1.16 (commander/failsafe/failsafe.cpp Failsafe::fromOffboardLossActParam and
#: checkModeFallback, framework.cpp FailsafeBase::getSelectedAction): 0-2 run without RC too,
#: since FailsafeBase::modeCanRun does not check manual control (the sticks read centred: the
#: vehicle holds its position, its altitude, or its attitude at hover thrust); the mode
#: fallback is added with UserTakeoverAllowed::Always, so COM_FAIL_ACT_T's Hold delay (given to
#: UserTakeoverAllowed::Auto actions only) does not precede it; it clears when the signal
#: returns (ClearCondition::WhenConditionClears). 6 Terminate is flown as a disarm: PX4 stays
#: armed in TERMINATION with its outputs at their failsafe values (motors off) until a reboot.
OFFBOARD_LOSS_ACTIONS: dict[int, tuple[str, Px4Mode | None]] = {
    0: ("Position", Px4Mode.POSCTL), 1: ("Altitude", Px4Mode.ALTCTL),
    2: ("Stabilized", Px4Mode.STABILIZED), 3: ("Return", Px4Mode.RTL),
    4: ("Land", Px4Mode.LAND), 5: ("Hold", Px4Mode.HOLD), 6: ("Terminate", None),
    7: ("Disarm", None)}
#: the nav_states whose sticks-centred flight holds a position or altitude (base_mode MANUAL)
_MANUAL_MODES = (Px4Mode.POSCTL, Px4Mode.ALTCTL, Px4Mode.STABILIZED)
_IDLE = Idle()
_OFFBOARD, _TAKEOFF = Px4Mode.OFFBOARD, Px4Mode.TAKEOFF
TAKEOFF_ACCEPT_M = 0.15  #: altitude error at which TAKEOFF is complete and HOLD takes over
TAKEOFF_CHECK_STEPS = 10  #: steps between two looks at the altitude during TAKEOFF
STATUSTEXT_REPEAT_S = 0.5  #: the same text is not repeated within this much sim time
GUIDE_EVERY_STEPS = 20  #: MISSION, RTL and LAND recompute their setpoint at 50 Hz
#: PX4 RTL for a multicopter (navigator rtl_direct.cpp RtlDirect: climbing, moving to the land
#: approach, descending to it, holding RTL_LAND_DELAY, landing), phase -> the event that ends it
RTL_PHASES: dict[str, str] = {
    "climb": "at the return altitude (Vehicle._rtl_return_z; skipped at or above it)",
    "return": "over home (within RTL_HOME_RADIUS_M) at the return altitude",
    "descend": "at RTL_DESCEND_ALT above home (skipped at or below it)",
    "wait": "RTL_LAND_DELAY over (0: at once; below 0: never, loitering)",
    "land": "on the ground (COM_DISARM_LAND then disarms)",
}
RTL_HOME_RADIUS_M = 1.0  #: RTL: the return leg ends this near home (PX4 lands over home)
#: the nav_states PX4's position controller flies (mc_pos_control publishes the attitude
#: setpoint every cycle, armed or not: a disarmed one asks for zero thrust)
POSITION_CONTROLLED = frozenset({Px4Mode.HOLD, Px4Mode.TAKEOFF, Px4Mode.LAND, Px4Mode.POSCTL,
                                 Px4Mode.ALTCTL, Px4Mode.MISSION, Px4Mode.RTL})
#: steps between two attitude setpoints of the position controller (POSITION_LOOP_HZ) and of
#: STABILIZED's attitude controller (INNER_LOOP_HZ), at 1 ms steps
POSITION_SP_EVERY_STEPS, STABILIZED_SP_EVERY_STEPS = 20, 4
FENCE_CHECK_STEPS = 50  #: the geofence is checked at 20 Hz
#: GF_ACTION -> what a breach does (PX4 geofence_params: 4 terminates, 5 lands)
GF_ACTIONS = {0: "none", 1: "warning", 2: "Hold", 3: "Return", 4: "terminate", 5: "Land"}
#: MAV_CMD values of the mission items flown (others are passed over)
NAV_WAYPOINT, NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_TAKEOFF = 16, 20, 21, 22
DO_CHANGE_SPEED = 178


@dataclass(frozen=True, slots=True)
class Leg:
    """One mission item in local terms: where to go (NaN: keep that coordinate), how to
    accept it and how long to stay."""

    seq: int
    command: int
    pos_ned_m: tuple[float, float, float]
    accept_m: float = math.nan  #: NaN: NAV_ACC_RAD
    hold_s: float = 0.0
    speed_m_s: float = math.nan  #: DO_CHANGE_SPEED's speed (param2)


class Core(Protocol):
    """What the vehicle and runner need of mock_autopilot.flight.FlightCore."""

    gains: FlightGains  #: assigned when a parameter changes

    @property
    def state(self) -> FlightState: ...

    @property
    def landed(self) -> bool: ...

    @property
    def attitude_setpoint(self) -> tuple[tuple[float, float, float, float], float] | None: ...

    def step(self, dt_s: float, request: ControlRequest) -> None: ...

    def reset_integrators(self) -> None: ...


@dataclass(frozen=True, slots=True)
class StatusText:
    severity: int
    text: str


class Vehicle:
    """Commander state and the mode controllers' setpoints; ``step`` advances the core."""

    def __init__(self, params: ParamStore, core: Core, t_s: float = 0.0) -> None:
        self.params = params
        self._params_of: ParamStore | None = None
        self._params_version = -1
        self._param_cache: dict[str, float] = {}
        self.core = core
        self.t_s = t_s
        self.armed = False
        self.user_mode = Px4Mode.HOLD  # PX4 SITL without RC reports Hold after boot
        self.nav_state = Px4Mode.HOLD
        self.failsafe = False
        self.home_pos_ned_m = np.array(core.state.pos_ned_m, dtype=float)
        self.outbox: list[StatusText] = []
        self._said: dict[str, float] = {}
        self._sp_time_s = -math.inf
        self._sp_kind: SetpointKind | None = None
        self._sp_request: AttitudeTarget | PositionTarget | None = None
        self._armed_at_s = 0.0
        self._airborne = False
        self._landed_since_s: float | None = None
        self._target: ControlRequest = Idle()
        self._mode_target: PositionTarget | AttitudeTarget | None = None
        self._takeoff_alt_m: float | None = None
        self._steps = 0
        self.legs: list[Leg] = []  #: the mission, in local terms
        self.mission_current = 0  #: the leg being flown (MISSION_CURRENT)
        self.mission_reached = -1  #: the last item reached (-1: none since the upload)
        self.mission_finished = False  #: its last item done (MISSION_STATE_COMPLETE)
        self.geofence = Geofence()  #: the uploaded fence (mock_autopilot.geofence)
        self.fence_breaches = 0  #: breaches acted on
        self.breach_pos_ned_m = np.full(3, math.nan)  #: where the last breach was seen
        self._outside_fence = False
        self.mission_events: list[tuple[str, int]] = []  #: ("reached" | "current", seq)
        self._leg_phase = ""  #: MISSION: "climb" (a takeoff first), "go", "hold", "land"
        self._leg_hold_until = 0.0
        self._rtl_phase = ""  #: RTL: "" (not started) or one of RTL_PHASES
        self._rtl_z = 0.0  #: RTL: the return altitude (NED down)
        self._rtl_xy = (0.0, 0.0)  #: RTL: where the climb started (north, east)
        self._rtl_until = 0.0  #: RTL: the end of the wait (sim time)
        self._goto_goal: np.ndarray | None = None  #: DO_REPOSITION: where HOLD goes
        self._goto_speed = math.nan
        self.cruise_m_s = math.nan  #: DO_CHANGE_SPEED (NaN: MPC_XY_CRUISE)
        #: PX4's vehicle_attitude_setpoint: publications so far and the latest's time; offboard
        #: attitude setpoints publish as they arrive, the position controller and STABILIZED
        #: every _att_sp_every steps (0: neither runs)
        self._att_sp_seq, self._att_sp_t, self._att_sp_every = 0, 0.0, 0
        self._rates_sp_seq = 0  #: offboard body-rate setpoints published (vehicle_rates_setpoint)
        self._enter(self.nav_state)

    # -- queries (telemetry) ----------------------------------------------------------------

    @property
    def state(self) -> FlightState:
        return self.core.state

    @property
    def offboard_signal_ok(self) -> bool:
        """A setpoint arrived within COM_OF_LOSS_T (PX4 offboardCheck: freshness only)."""
        return self._sp_kind is not None and self.t_s - self._sp_time_s < self._param(
            "COM_OF_LOSS_T")

    def _param(self, name: str) -> float:
        """params.getf(name), read again only after a parameter changed (per-step reads)."""
        params = self.params
        if params is not self._params_of or params.version != self._params_version:
            self._params_of, self._params_version = params, params.version
            self._param_cache.clear()
        value = self._param_cache.get(name)
        if value is None:
            value = self._param_cache[name] = params.getf(name)
        return value

    @property
    def setpoint_kind(self) -> SetpointKind | None:
        return self._sp_kind

    @property
    def attitude_setpoint_seq(self) -> int:
        """How many attitude setpoints PX4 would have published (vehicle_attitude_setpoint):
        its ATTITUDE_TARGET stream sends when this changes (streams/ATTITUDE_TARGET.hpp)."""
        return self._att_sp_seq

    @property
    def attitude_setpoint_t(self) -> float:
        """When the latest attitude setpoint was published (sim time)."""
        return self._att_sp_t

    @property
    def rates_setpoint_seq(self) -> int:
        """How many offboard body-rate setpoints were published (vehicle_rates_setpoint)."""
        return self._rates_sp_seq

    @property
    def attitude_control_running(self) -> bool:
        """PX4's attitude controller runs (and publishes rate setpoints all the time): in the
        position-controlled modes, STABILIZED and OFFBOARD with anything but body rates."""
        return self._att_sp_every != 0 or (self.nav_state is _OFFBOARD
                                           and self._sp_kind == "attitude")

    def _att_sp_source(self) -> None:
        """Who publishes PX4's attitude setpoint in the current nav_state (see
        attitude_setpoint_seq): the position controller, STABILIZED's attitude controller, or
        (0) no loop: offboard attitude setpoints as they arrive, or nobody."""
        nav, kind = self.nav_state, self._sp_kind
        if nav in POSITION_CONTROLLED or (nav is _OFFBOARD and kind in (
                "position", "velocity", "acceleration")):
            self._att_sp_every = POSITION_SP_EVERY_STEPS
        elif nav == Px4Mode.STABILIZED:
            self._att_sp_every = STABILIZED_SP_EVERY_STEPS
        else:
            self._att_sp_every = 0

    @property
    def offboard_request(self) -> AttitudeTarget | PositionTarget | None:
        """The latest valid offboard setpoint (applied while nav_state is OFFBOARD)."""
        return self._sp_request

    @property
    def armable(self) -> bool:
        """Pre-arm checks pass in the current mode (SYS_STATUS PREARM_CHECK health)."""
        return self.user_mode != Px4Mode.OFFBOARD or self.offboard_signal_ok

    @property
    def base_mode(self) -> int:
        """HEARTBEAT base_mode from the actual nav_state (notes 2.2)."""
        flags = FLAG_CUSTOM | (FLAG_ARMED if self.armed else 0)
        mode = self.nav_state
        if mode.main == Px4Mode.HOLD.main:  # AUTO.*
            flags |= FLAG_AUTO | FLAG_GUIDED | FLAG_STABILIZE
        elif mode in _MANUAL_MODES:
            flags |= FLAG_MANUAL | FLAG_STABILIZE
        elif mode == Px4Mode.OFFBOARD and self._sp_kind not in (None, "body_rate"):
            flags |= FLAG_STABILIZE
        return flags

    @property
    def custom_mode(self) -> int:
        return self.nav_state.custom_mode

    @property
    def system_status(self) -> int:
        if not self.armed:
            return STATE_STANDBY
        return STATE_CRITICAL if self.failsafe else STATE_ACTIVE

    @property
    def landed_state(self) -> int:
        if self.core.landed:
            return LANDED_ON_GROUND
        if self.nav_state == Px4Mode.TAKEOFF:
            return LANDED_TAKEOFF
        if self.nav_state == Px4Mode.LAND:
            return LANDED_LANDING
        return LANDED_IN_AIR

    @property
    def target(self) -> ControlRequest:
        """What the core is asked to follow now."""
        return self._target

    # -- inputs (handlers) ------------------------------------------------------------------

    def say(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT (identical texts within STATUSTEXT_REPEAT_S are merged)."""
        last = self._said.get(text)
        if last is not None and self.t_s - last < STATUSTEXT_REPEAT_S:
            return
        self._said[text] = self.t_s
        self.outbox.append(StatusText(severity, text[:50]))

    def offboard_setpoint(self, kind: SetpointKind,
                          request: AttitudeTarget | PositionTarget) -> None:
        """A valid setpoint message: the keep-alive; applied while nav_state is OFFBOARD. In
        OFFBOARD an attitude one is published as PX4's attitude setpoint, body rates as its
        rates setpoint (MavlinkReceiver::handle_message_set_attitude_target)."""
        self._sp_time_s = self.t_s
        changed = kind != self._sp_kind
        self._sp_kind = kind
        self._sp_request = request
        if self.nav_state is _OFFBOARD:
            if kind == "attitude":
                self._att_sp_seq += 1
                self._att_sp_t = self.t_s
            elif kind == "body_rate":
                self._rates_sp_seq += 1
            if changed:
                self._att_sp_source()

    def set_mode(self, mode: Px4Mode | None, label: str = "") -> int:
        """DO_SET_MODE / SET_MODE (notes 4.2): any supported mode while disarmed; armed, the
        mode must be able to run. LAND is always accepted."""
        if mode is None or mode not in SUPPORTED_MODES:
            name = MODE_NAMES.get(mode, label or "this mode") if mode is not None else (
                label or "this mode")
            self.say(SEV_CRITICAL, f"Switching to {name} is currently not possible")
            return TEMPORARILY_REJECTED
        if self.armed and mode == Px4Mode.OFFBOARD and not self.offboard_signal_ok:
            self.say(SEV_CRITICAL, "Switching to Offboard is currently not possible")
            self.say(SEV_CRITICAL, "No offboard signal")
            return TEMPORARILY_REJECTED
        if self.armed and mode == Px4Mode.MISSION and not self.legs:
            self.say(SEV_CRITICAL, "Switching to Mission is currently not possible")
            self.say(SEV_CRITICAL, "No valid mission available")
            return TEMPORARILY_REJECTED
        if mode != self.user_mode or mode != self.nav_state:
            self.user_mode = mode
            self._update_nav()
        return ACCEPTED

    def set_mission(self, legs: list[Leg]) -> None:
        """A new mission (an upload completed); flying it starts at its first item."""
        self.legs = list(legs)
        self.mission_current, self.mission_reached, self.mission_finished = 0, -1, False
        self.cruise_m_s = math.nan  # a new plan flies at MPC_XY_CRUISE until it says otherwise
        self.mission_events.append(("current", 0))
        if self.nav_state == Px4Mode.MISSION:
            self._enter(Px4Mode.MISSION)

    def set_mission_current(self, seq: int) -> None:
        self.mission_current, self.mission_finished = seq, False
        self.mission_events.append(("current", seq))
        if self.nav_state == Px4Mode.MISSION:
            self._enter(Px4Mode.MISSION)

    def reposition(self, goal_ned_m: np.ndarray, speed_m_s: float) -> int:
        """DO_REPOSITION: HOLD, flying to goal (NaN: keep that coordinate) at speed (NaN: the
        cruise speed), then holding there. Disarmed, the mode changes and the point is not
        taken (PX4's Commander switches to AUTO.LOITER; its navigator repositions only an armed
        vehicle)."""
        if not self.armed:
            return self.set_mode(Px4Mode.HOLD)
        if self.core.landed:
            self.say(SEV_CRITICAL, "Reposition denied: not in the air")
            return TEMPORARILY_REJECTED
        pos = self._pos_ned_m()
        goal = np.where(np.isfinite(goal_ned_m), goal_ned_m, pos)
        result = self.set_mode(Px4Mode.HOLD)
        if result == ACCEPTED:
            self._goto_goal, self._goto_speed = goal, speed_m_s
        return result

    def change_speed(self, speed_m_s: float) -> int:
        """DO_CHANGE_SPEED: the horizontal speed of missions and repositions (-1: no change;
        0, -2 or any other value below 0: back to MPC_XY_CRUISE)."""
        if speed_m_s == -1.0:
            return ACCEPTED
        if math.isfinite(speed_m_s) and speed_m_s <= 0.0:
            self.cruise_m_s = math.nan
            return ACCEPTED
        if not (math.isfinite(speed_m_s) and 0.0 < speed_m_s <= 20.0):
            return DENIED
        self.cruise_m_s = speed_m_s
        return ACCEPTED

    @property
    def cruise(self) -> float:
        c = self.cruise_m_s
        return c if math.isfinite(c) else self.params.getf("MPC_XY_CRUISE")

    def takeoff(self, altitude_amsl_m: float | None, home_alt_amsl_m: float) -> int:
        """NAV_TAKEOFF as PX4 v1.14+ (Takeoff::set_takeoff_position): to param7 (AMSL) if given,
        else MIS_TAKEOFF_ALT above where the vehicle is ("Using default takeoff altitude");
        never down: an altitude below the vehicle keeps its height ("Already higher than
        takeoff altitude"), and with nothing to climb the take-off ends at once in HOLD."""
        height_m = float(self.home_pos_ned_m[2]) - float(self.core.state.pos_ned_m[2])
        if altitude_amsl_m is not None:
            rel = altitude_amsl_m - home_alt_amsl_m
        else:
            mis_m = self.params.getf("MIS_TAKEOFF_ALT")
            rel = height_m + mis_m
            self.say(SEV_INFO, f"Using default takeoff altitude: {mis_m:.1f} m")
        if rel < height_m:
            rel = height_m
            self.say(SEV_CRITICAL, "Already higher than takeoff altitude")
        if rel <= max(height_m, 0.0) + TAKEOFF_NOTHING_TO_CLIMB_M:  # reached as it starts
            return self.set_mode(Px4Mode.HOLD)
        self._takeoff_alt_m = rel
        result = self.set_mode(Px4Mode.TAKEOFF)
        if result == ACCEPTED and self.nav_state == Px4Mode.TAKEOFF:
            self._enter(Px4Mode.TAKEOFF)  # a new altitude restarts the climb
        return result

    def arm(self, arm: bool, force: bool = False) -> int:
        """COMPONENT_ARM_DISARM (notes 4.3): pre-arm checks always run for MAVLink commands;
        force only allows disarming in the air."""
        if arm:
            if self.armed:
                return ACCEPTED
            if self.user_mode == Px4Mode.OFFBOARD and not self.offboard_signal_ok:
                self.say(SEV_CRITICAL, "Arming denied: No offboard signal")
                return TEMPORARILY_REJECTED
            self.armed = True
            self._armed_at_s = self.t_s
            self._airborne = not self.core.landed
            self._landed_since_s = None
            self.home_pos_ned_m = np.array(self.core.state.pos_ned_m, dtype=float)
            self.say(SEV_INFO, "Armed by external command")
            self._update_nav(force_enter=True)
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if not force and not self.core.landed:
            self.say(SEV_CRITICAL, "Disarming denied: not landed")
            return TEMPORARILY_REJECTED
        self._disarm("Disarmed by external command")
        return ACCEPTED

    # -- time -------------------------------------------------------------------------------

    def step(self, dt_s: float) -> None:
        """Advance the commander logic and the flight core by dt_s."""
        self.t_s += dt_s
        self._steps = steps = self._steps + 1
        if self.armed:
            self._auto_disarm(self.core.landed)
        nav = self.user_mode
        if nav is not self.nav_state or self.failsafe or (nav is _OFFBOARD and self.armed):
            self._update_nav()  # else it has nothing to change
        if self.nav_state is _TAKEOFF and steps % TAKEOFF_CHECK_STEPS == 0:
            self._check_takeoff_done()
        if self.armed and steps % GUIDE_EVERY_STEPS == 0:
            if self.nav_state == Px4Mode.MISSION:
                self._guide_mission()
            elif self.nav_state == Px4Mode.RTL:
                self._guide_rtl()
            elif self.nav_state == Px4Mode.LAND:
                self._refresh_land()
            elif self.nav_state == Px4Mode.HOLD and self._goto_goal is not None:
                speed = self._goto_speed if self._goto_speed > 0.0 else self.cruise
                self._mode_target = self._goto(self._goto_goal, speed)
        if self.armed and steps % FENCE_CHECK_STEPS == 0:
            self._check_fence()
        self._target = target = self._request()
        self.core.step(dt_s, target)
        every = self._att_sp_every
        if every and steps % every == 0:  # the loop that publishes the attitude setpoint ran
            self._att_sp_seq += 1
            self._att_sp_t = self.t_s

    def _auto_disarm(self, landed: bool) -> None:
        if not landed:
            self._airborne = True
            self._landed_since_s = None
            return
        if self._landed_since_s is None:
            self._landed_since_s = self.t_s
        if self._airborne:
            limit = self.params.getf("COM_DISARM_LAND")
            if limit > 0.0 and self.t_s - self._landed_since_s >= limit:
                self._disarm("Disarmed by landing")
        else:
            limit = self.params.getf("COM_DISARM_PRFLT")
            if limit > 0.0 and self.t_s - self._armed_at_s >= limit:
                self._disarm("Disarmed by auto preflight disarming")

    def _pos_ned_m(self) -> np.ndarray:
        """The core's position, NED from the origin [m], as a float array."""
        return np.asarray(self.core.state.pos_ned_m, dtype=float)

    def set_geofence(self, fence: Geofence) -> None:
        """A new fence (an upload completed or a clear); a breach is judged afresh."""
        self.geofence, self._outside_fence = fence, False

    def _check_fence(self) -> None:
        """PX4's geofence: a breach in flight triggers GF_ACTION once, until back inside."""
        if self.core.landed:
            self._outside_fence = False
            return
        max_hor, max_ver = self._param("GF_MAX_HOR_DIST"), self._param("GF_MAX_VER_DIST")
        if max_hor <= 0.0 and max_ver <= 0.0 and not self.geofence.zones:
            self._outside_fence = False  # no limit and no zone: nothing can be breached
            return
        why = self.geofence.breach(self.core.state.pos_ned_m, self.home_pos_ned_m, max_hor,
                                   max_ver)
        if why is None or self._outside_fence:
            self._outside_fence = why is not None
            return
        self._outside_fence = True
        self.breach_pos_ned_m = np.array(self.core.state.pos_ned_m, dtype=float)
        action = GF_ACTIONS.get(int(self.params.get("GF_ACTION")), "Hold")
        if action == "none":
            return
        self.fence_breaches += 1
        self.say(SEV_CRITICAL, f"Geofence breached ({why}): {action}")
        if action == "terminate":  # flight termination: the motors stop
            self._disarm("Flight termination: geofence")
            return
        mode = {"Hold": Px4Mode.HOLD, "Return": Px4Mode.RTL, "Land": Px4Mode.LAND}.get(action)
        if mode is not None:
            self._goto_goal = None
            self.user_mode = mode
            self._update_nav(force_enter=True)

    def _disarm(self, reason: str) -> None:
        self.armed = False
        self.say(SEV_INFO, reason)
        self._update_nav()

    def _update_nav(self, force_enter: bool = False) -> None:
        """nav_state = user intention, unless armed in OFFBOARD without a signal (notes 6.4)."""
        nav = self.user_mode
        lost = self.armed and nav == Px4Mode.OFFBOARD and not self.offboard_signal_ok
        if lost:
            name, fallback = OFFBOARD_LOSS_ACTIONS.get(int(self.params.get("COM_OBL_RC_ACT")),
                                                       OFFBOARD_LOSS_ACTIONS[0])
            if fallback is None:  # Terminate, Disarm: motors off
                self.failsafe = False
                self.say(SEV_CRITICAL, "Failsafe activated: no offboard signal")
                self._disarm("Disarmed by failsafe" if name == "Disarm"
                             else "Flight termination: no offboard signal")
                return
            nav = fallback
            if not self.failsafe:
                self.say(SEV_CRITICAL, f"Failsafe activated: switching to {name}")
        elif self.failsafe:
            self.say(SEV_INFO, "Failsafe cleared: offboard signal regained")
        self.failsafe = lost
        if nav != self.nav_state or force_enter:
            self.nav_state = nav
            self._enter(nav)

    # -- mode controllers -------------------------------------------------------------------

    def _enter(self, mode: Px4Mode) -> None:
        """Capture what a mode holds on entry and reset the core's integrators."""
        s = self.core.state
        gains = self.params.flight_gains()
        if mode == Px4Mode.TAKEOFF:
            alt = self._takeoff_alt_m if self._takeoff_alt_m is not None else (
                self.params.getf("MIS_TAKEOFF_ALT"))
            self._mode_target = takeoff_target(s, alt, gains, float(self.home_pos_ned_m[2]))
        elif mode == Px4Mode.LAND:
            self._mode_target = self._land_target()
        elif mode == Px4Mode.ALTCTL:  # the offboard-loss fallback, sticks centred
            self._mode_target = altitude_hold_target(s, gains)
        elif mode == Px4Mode.STABILIZED:
            self._mode_target = stabilized_target(s, gains)
        else:  # HOLD, POSCTL, and MISSION and RTL until they guide; OFFBOARD until a setpoint
            self._mode_target = hold_target(s, gains)
        self._goto_goal = None
        if mode == Px4Mode.MISSION:
            self._leg_phase = ""
        if mode == Px4Mode.RTL:
            self._rtl_phase = ""
        self._att_sp_source()
        self.core.reset_integrators()

    # -- MISSION and RTL (PX4 navigator, simplified: straight legs at MPC_XY_CRUISE) ----------

    def _goto(self, goal_ned: np.ndarray, speed_m_s: float) -> PositionTarget:
        """A setpoint that carries the vehicle towards goal at about speed: the position P loop
        sees a point speed / MPC_XY_P ahead (a carrot), never past the goal."""
        pos = self._pos_ned_m()
        gains = self.params.flight_gains()
        d = goal_ned - pos
        reach_xy = speed_m_s / max(gains.mpc_xy_p, 1e-3)
        dist_xy = math.hypot(d[0], d[1])
        carrot = goal_ned.copy()
        if dist_xy > reach_xy:
            carrot[:2] = pos[:2] + d[:2] * (reach_xy / dist_xy)
        nan3 = np.full(3, math.nan)
        return PositionTarget(carrot, nan3, nan3, math.nan, math.nan)

    def _arrived(self, goal_ned: np.ndarray, accept_m: float) -> bool:
        pos = self._pos_ned_m()
        return (math.hypot(goal_ned[0] - pos[0], goal_ned[1] - pos[1]) <= accept_m
                and abs(goal_ned[2] - pos[2]) <= self.params.getf("NAV_MC_ALT_RAD"))

    def _leg_goal(self, leg: Leg) -> np.ndarray:
        pos = self._pos_ned_m()
        goal = np.array(leg.pos_ned_m, dtype=float)
        return np.where(np.isfinite(goal), goal, pos)

    def _guide_mission(self) -> None:
        """Fly the current leg; on arrival say MISSION_ITEM_REACHED and go to the next."""
        legs = self.legs
        if self.mission_current >= len(legs):
            return
        leg = legs[self.mission_current]
        gains = self.params.flight_gains()
        cruise = self.cruise
        home_z = float(self.home_pos_ned_m[2])
        if leg.command == NAV_RETURN_TO_LAUNCH:
            self._reached(leg)
            self.user_mode = Px4Mode.RTL
            self._update_nav()
            return
        if leg.command == DO_CHANGE_SPEED:  # the legs after it fly at its speed
            self.change_speed(leg.speed_m_s)
        if leg.command not in (NAV_WAYPOINT, NAV_TAKEOFF, NAV_LAND):
            self._reached(leg)  # not a navigation item the mock flies: passed over
            self._next_leg()
            return
        goal = self._leg_goal(leg)
        on_ground = self.core.landed or self._leg_phase == "climb"
        if on_ground and leg.command != NAV_LAND:  # PX4 takes off first, over where it is
            pos = self._pos_ned_m()
            alt = max(self.params.getf("MIS_TAKEOFF_ALT"), home_z - float(goal[2]))
            climb = np.array([pos[0], pos[1], home_z - alt])
            if leg.command == NAV_TAKEOFF:
                climb[:2] = goal[:2]
            self._leg_phase = "climb"
            self._mode_target = takeoff_target(self.core.state, alt, gains, home_z)
            if abs(float(pos[2]) - climb[2]) < max(TAKEOFF_ACCEPT_M, self.params.getf(
                    "NAV_MC_ALT_RAD")):
                self._leg_phase = "go"
                if leg.command == NAV_TAKEOFF:
                    self._reached(leg)
                    self._next_leg()
            return
        if leg.command == NAV_TAKEOFF:  # airborne already: a takeoff item is a climb to it
            goal[:2] = self._pos_ned_m()[:2]
        if leg.command == NAV_LAND:
            if self._leg_phase != "land":
                goal[2] = float(self.core.state.pos_ned_m[2])  # go there at this altitude
                if self._arrived(goal, self._accept(leg)):  # descend over the item (PX4)
                    self._leg_phase = "land"
                    self._mode_target = self._land_target((float(goal[0]), float(goal[1])))
                else:
                    self._mode_target = self._goto(goal, cruise)
            elif not self.core.landed:
                self._refresh_land()
            elif not self.mission_finished:  # PX4: reached once landed
                self._reached(leg)
                self.mission_finished = True
                self.say(SEV_INFO, "Mission finished, landed")
            return  # landing: the auto-disarm ends the flight
        if self._leg_phase == "hold":
            if self.t_s >= self._leg_hold_until:
                self._next_leg()
            return
        self._mode_target = self._goto(goal, cruise)
        if self._arrived(goal, self._accept(leg)):
            self._reached(leg)
            if leg.hold_s > 0.0:
                self._leg_phase, self._leg_hold_until = "hold", self.t_s + leg.hold_s
            else:
                self._next_leg()

    def _accept(self, leg: Leg) -> float:
        return leg.accept_m if leg.accept_m > 0.0 else self.params.getf("NAV_ACC_RAD")

    def _reached(self, leg: Leg) -> None:
        self.mission_reached = leg.seq
        self.mission_events.append(("reached", leg.seq))

    def _next_leg(self) -> None:
        self._leg_phase = ""
        self.mission_current += 1
        if self.mission_current >= len(self.legs):  # PX4: loiter at the last point
            self.mission_current = max(len(self.legs) - 1, 0)
            self.mission_finished = True
            self.say(SEV_INFO, "Mission finished, loitering")
            self.user_mode = Px4Mode.HOLD
            self._update_nav()
            return
        self.mission_events.append(("current", self.mission_current))

    def _rtl_return_z(self) -> float:
        """The return altitude (NED down) as PX4's RTL computes it on activation (navigator
        rtl.cpp, RTL::calculate_return_alt_from_cone_half_angle, multicopter): within
        NAV_ACC_RAD of home twice the distance above home; farther, RTL_RETURN_ALT above home,
        lowered to the RTL_CONE_ANG cone within RTL_MIN_DIST, but never below 2 NAV_ACC_RAD;
        RTL_CONE_ANG 0: RTL_RETURN_ALT. Never below the vehicle."""
        pos = self._pos_ned_m()
        home_z = float(self.home_pos_ned_m[2])
        dist = math.hypot(float(pos[0] - self.home_pos_ned_m[0]),
                          float(pos[1] - self.home_pos_ned_m[1]))
        height = self._param("RTL_RETURN_ALT")
        cone_deg = self._param("RTL_CONE_ANG")
        acc_rad = self._param("NAV_ACC_RAD")
        if cone_deg > 0.0:
            if dist <= acc_rad:
                height = 2.0 * dist
            else:
                if dist <= self._param("RTL_MIN_DIST"):
                    cone = math.radians(min(max(cone_deg, 1.0), 89.0))
                    height = min(dist / math.tan(cone), height)
                height = max(height, 2.0 * acc_rad)
        return min(home_z - height, float(pos[2]))

    def _guide_rtl(self) -> None:
        """PX4 RTL (navigator RtlDirect), one phase of RTL_PHASES at a time: each tick flies
        the phase and moves on when the event that ends it happens."""
        if self._rtl_phase == "land":
            self._refresh_land()
            return
        if self.core.landed:
            return  # PX4: no Return from the ground
        pos = self._pos_ned_m()
        home = np.asarray(self.home_pos_ned_m, dtype=float)
        alt_rad = self._param("NAV_MC_ALT_RAD")
        if self._rtl_phase == "":
            self._rtl_z = self._rtl_return_z()
            self._rtl_xy = (float(pos[0]), float(pos[1]))
            self._rtl_phase = "climb"
            self.say(SEV_INFO, "RTL: start return at "
                     f"{float(home[2]) - self._rtl_z:.0f} m above home")
        if self._rtl_phase == "climb":
            goal = np.array([self._rtl_xy[0], self._rtl_xy[1], self._rtl_z])
            if abs(float(pos[2]) - self._rtl_z) > alt_rad:
                self._mode_target = self._goto(goal, self.cruise)
                return
            self._rtl_phase = "return"
        if self._rtl_phase == "return":
            goal = np.array([home[0], home[1], self._rtl_z])
            self._mode_target = self._goto(goal, self.cruise)
            if math.hypot(goal[0] - pos[0], goal[1] - pos[1]) > RTL_HOME_RADIUS_M:
                return
            self._rtl_phase = "descend"
        # PX4: the land approach is RTL_DESCEND_ALT above home, never above the return altitude
        loiter_z = max(self._rtl_z, float(home[2]) - self._param("RTL_DESCEND_ALT"))
        if self._rtl_phase == "descend":
            self._mode_target = self._goto(np.array([home[0], home[1], loiter_z]), self.cruise)
            if abs(float(pos[2]) - loiter_z) > alt_rad:
                return
            delay = self._param("RTL_LAND_DELAY")
            self._rtl_phase, self._rtl_until = "wait", self.t_s + max(delay, 0.0)
            if delay < 0.0:
                self.say(SEV_INFO, "RTL: completed, loitering")
        if self._rtl_phase == "wait":
            if self._param("RTL_LAND_DELAY") < 0.0 or self.t_s < self._rtl_until:
                return
            self._rtl_phase = "land"
            self._mode_target = self._land_target((float(home[0]), float(home[1])))
            self.say(SEV_INFO, "RTL: land at home")

    def _land_speed(self) -> float:
        """PX4's auto-land descent speed at the current height above home (flight.land_speed_m_s:
        no distance sensor, so FlightTask's distance to ground is the height above home)."""
        height = float(self.home_pos_ned_m[2]) - float(self.core.state.pos_ned_m[2])
        return land_speed_m_s(height, self.params.flight_gains(), self._param("MPC_LAND_ALT1"),
                              self._param("MPC_LAND_ALT2"))

    def _land_target(self, over_ne_m: tuple[float, float] | None = None) -> PositionTarget:
        return land_target(self.core.state, self.params.flight_gains(), over_ne_m,
                           self._land_speed())

    def _refresh_land(self) -> None:
        """A landing's descent speed follows the height (PX4 recomputes it every cycle)."""
        target = self._mode_target
        if not isinstance(target, PositionTarget):
            return
        speed = self._land_speed()
        if speed != float(target.vel_ned_m_s[2]):
            self._mode_target = replace(target, vel_ned_m_s=np.array([math.nan, math.nan, speed]),
                                        descent_rate_max_m_s=speed)

    def _check_takeoff_done(self) -> None:
        """PX4 switches to loiter over the takeoff point once the altitude is reached."""
        goal = self._mode_target
        assert isinstance(goal, PositionTarget)
        if abs(float(self.core.state.pos_ned_m[2]) - float(goal.pos_ned_m[2])) < TAKEOFF_ACCEPT_M:
            self.user_mode = self.nav_state = Px4Mode.HOLD
            self.core.reset_integrators()
            self._mode_target = PositionTarget(goal.pos_ned_m, goal.vel_ned_m_s,
                                               goal.acc_ned_m_s2, goal.yaw_rad, math.nan)
            self.say(SEV_INFO, "Takeoff complete")

    def _request(self) -> ControlRequest:
        if not self.armed:
            return _IDLE
        if self.nav_state == Px4Mode.OFFBOARD and self._sp_request is not None:
            return self._sp_request
        assert self._mode_target is not None
        return self._mode_target
