"""The mock's PX4 parameter table and store: names, MAVLink types, defaults, ranges, descriptions.

Names, types and defaults are PX4's (v1.14-v1.16 parameter reference; notes/px4-offboard.md
sections 4.5, 6.3, 7.5, 11). Values drive the mock: the commander rules (COM_*), the flight core
gains (MC_*, MPC_*, see ``flight_gains``), the takeoff altitude and the identity. Angles and rates
are in degrees as in PX4 and converted to SI only in ``flight_gains``. MAV_SYS_ID, MAV_COMP_ID and
MAV_TYPE are read at start (PX4 applies them after a reboot).

On the wire (PARAM_VALUE / PARAM_SET) INT32 values travel byte-wise in the float field, as PX4
sends them (AUTOPILOT_VERSION advertises PARAM_ENCODE_BYTEWISE).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

from mock_autopilot.gains import FlightGains

ParamType = Literal["INT32", "REAL32"]

#: MAV_PARAM_TYPE values (common.xml).
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9


class ParamError(ValueError):
    """A parameter name or value is invalid; the message names the parameter."""


@dataclass(frozen=True, slots=True)
class ParamDef:
    """One PX4 parameter: name (<= 16 chars), type, default, range, unit and meaning."""

    name: str
    type: ParamType
    default: float
    min: float
    max: float
    unit: str
    description: str

    @property
    def mav_type(self) -> int:
        return MAV_PARAM_TYPE_INT32 if self.type == "INT32" else MAV_PARAM_TYPE_REAL32


def _r(name: str, default: float, lo: float, hi: float, unit: str, text: str) -> ParamDef:
    return ParamDef(name, "REAL32", default, lo, hi, unit, text)


def _i(name: str, default: int, lo: int, hi: int, unit: str, text: str) -> ParamDef:
    return ParamDef(name, "INT32", default, lo, hi, unit, text)


#: The table, in PX4's order (alphabetical); a parameter's index is its position here.
PARAMS: tuple[ParamDef, ...] = tuple(sorted((
    _r("COM_DISARM_LAND", 2.0, -1.0, 20.0, "s",
       "Auto-disarm this long after landing is detected (<= 0 disables)"),
    _r("COM_DISARM_PRFLT", 10.0, -1.0, 20.0, "s",
       "Auto-disarm if no takeoff within this time after arming (<= 0 disables)"),
    _i("COM_DL_LOSS_T", 10, 5, 300, "s", "Data link loss time-out (stored; not emulated)"),
    _r("COM_FAIL_ACT_T", 5.0, 0.0, 25.0, "s",
       "Hold this long before a failsafe action (stored: PX4 gives it no offboard-loss "
       "fallback, and the mock emulates no other delayed failsafe)"),
    _i("COM_OBL_RC_ACT", 0, 0, 7, "",
       "Offboard loss action: 0 Position, 1 Altitude, 2 Stabilized, 3 Return, 4 Land, 5 Hold, "
       "6 Terminate (flown as a disarm), 7 Disarm; 0-2 without RC too (sticks centred)"),
    _r("COM_OF_LOSS_T", 1.0, 0.0, 60.0, "s", "Offboard signal loss time-out"),
    _i("GF_ACTION", 2, 0, 5, "", "Geofence breach action: 0 none, 1 warn, 2 Hold, 3 Return, "
       "4 terminate, 5 Land"),
    _r("GF_MAX_HOR_DIST", 0.0, 0.0, 10000.0, "m", "Max horizontal distance from home (0: off)"),
    _r("GF_MAX_VER_DIST", 0.0, 0.0, 10000.0, "m", "Max altitude above home (0: off)"),
    _i("MAV_COMP_ID", 1, 1, 250, "", "MAVLink component id (applied at start)"),
    _i("MAV_SYS_ID", 1, 1, 250, "", "MAVLink system id (applied at start)"),
    _i("MAV_TYPE", 2, 0, 43, "", "MAV_TYPE in HEARTBEAT (2 quadrotor; applied at start)"),
    _r("MC_PITCHRATE_D", 0.003, 0.0, 0.01, "", "Pitch rate D gain"),
    _r("MC_PITCHRATE_I", 0.2, 0.0, 1.5, "", "Pitch rate I gain"),
    _r("MC_PITCHRATE_MAX", 220.0, 0.0, 1800.0, "deg/s", "Max pitch rate"),
    _r("MC_PITCHRATE_P", 0.15, 0.01, 0.6, "", "Pitch rate P gain"),
    _r("MC_PITCH_P", 6.5, 0.0, 12.0, "1/s", "Pitch attitude P gain"),
    _r("MC_PR_INT_LIM", 0.3, 0.0, 1.0, "", "Pitch rate integrator limit"),
    _r("MC_ROLLRATE_D", 0.003, 0.0, 0.01, "", "Roll rate D gain"),
    _r("MC_ROLLRATE_I", 0.2, 0.0, 1.5, "", "Roll rate I gain"),
    _r("MC_ROLLRATE_MAX", 220.0, 0.0, 1800.0, "deg/s", "Max roll rate"),
    _r("MC_ROLLRATE_P", 0.15, 0.01, 0.5, "", "Roll rate P gain"),
    _r("MC_ROLL_P", 6.5, 0.0, 12.0, "1/s", "Roll attitude P gain"),
    _r("MC_RR_INT_LIM", 0.3, 0.0, 1.0, "", "Roll rate integrator limit"),
    _r("MC_YAWRATE_D", 0.0, 0.0, 0.05, "", "Yaw rate D gain"),
    _r("MC_YAWRATE_I", 0.1, 0.0, 1.5, "", "Yaw rate I gain"),
    _r("MC_YAWRATE_MAX", 200.0, 0.0, 1800.0, "deg/s", "Max yaw rate"),
    _r("MC_YAWRATE_P", 0.2, 0.0, 0.6, "", "Yaw rate P gain"),
    _r("MC_YAW_P", 2.8, 0.0, 5.0, "1/s", "Yaw attitude P gain"),
    _r("MC_YAW_WEIGHT", 0.4, 0.0, 1.0, "", "Yaw weight in the attitude error"),
    _r("MC_YR_INT_LIM", 0.3, 0.0, 1.0, "", "Yaw rate integrator limit"),
    _r("MIS_TAKEOFF_ALT", 2.5, 0.0, 100.0, "m", "Takeoff altitude above home"),
    _r("MPC_LAND_ALT1", 10.0, 0.0, 122.0, "m",
       "Auto landing: above this height MPC_Z_VEL_MAX_DN, below it slowing down"),
    _r("MPC_LAND_ALT2", 5.0, 0.0, 122.0, "m", "Auto landing: below this height MPC_LAND_SPEED"),
    _r("MPC_LAND_SPEED", 0.7, 0.1, 5.0, "m/s", "Landing descent speed"),
    _r("MPC_MANTHR_MIN", 0.08, 0.0, 1.0, "", "Min collective thrust in stabilized flight"),
    _r("MPC_THR_HOVER", 0.5, 0.1, 0.8, "",
       "Hover thrust (normalized collective); default: the vehicle file's hover thrust"),
    _r("MPC_THR_MAX", 1.0, 0.0, 1.0, "", "Max collective thrust in position control"),
    _r("MPC_THR_MIN", 0.12, 0.05, 0.5, "", "Min collective thrust in position control"),
    _r("MPC_THR_XY_MARG", 0.3, 0.0, 0.5, "", "Thrust margin kept for horizontal control"),
    _r("MPC_TILTMAX_AIR", 45.0, 20.0, 89.0, "deg", "Max tilt in the air"),
    _r("MPC_TKO_SPEED", 1.5, 0.1, 5.0, "m/s", "Takeoff climb speed"),
    _r("MPC_XY_CRUISE", 5.0, 3.0, 20.0, "m/s", "Default horizontal speed in missions"),
    _r("MPC_XY_P", 0.95, 0.0, 2.0, "1/s", "Horizontal position P gain"),
    _r("MPC_XY_VEL_D_ACC", 0.2, 0.0, 2.0, "", "Horizontal velocity D gain"),
    _r("MPC_XY_VEL_I_ACC", 0.4, 0.0, 60.0, "1/s", "Horizontal velocity I gain"),
    _r("MPC_XY_VEL_MAX", 12.0, 0.0, 20.0, "m/s", "Max horizontal velocity"),
    _r("MPC_XY_VEL_P_ACC", 1.8, 0.0, 5.0, "1/s", "Horizontal velocity P gain"),
    _r("MPC_Z_P", 1.0, 0.0, 1.5, "1/s", "Vertical position P gain"),
    _r("MPC_Z_VEL_D_ACC", 0.0, 0.0, 2.0, "", "Vertical velocity D gain"),
    _r("MPC_Z_VEL_I_ACC", 2.0, 0.0, 3.0, "1/s", "Vertical velocity I gain"),
    _r("MPC_Z_VEL_MAX_DN", 1.5, 0.5, 4.0, "m/s", "Max descent velocity"),
    _r("MPC_Z_VEL_MAX_UP", 3.0, 0.5, 8.0, "m/s", "Max climb velocity"),
    _r("MPC_Z_VEL_P_ACC", 4.0, 0.0, 15.0, "1/s", "Vertical velocity P gain"),
    _i("NAV_DLL_ACT", 0, 0, 6, "", "Data link loss action (stored; not emulated)"),
    _r("NAV_ACC_RAD", 10.0, 0.05, 200.0, "m", "Default waypoint acceptance radius"),
    _r("NAV_MC_ALT_RAD", 0.8, 0.05, 200.0, "m", "Waypoint altitude acceptance"),
    _i("RTL_CONE_ANG", 45, 0, 90, "deg",
       "Half-angle of the return altitude cone within RTL_MIN_DIST (0: no cone)"),
    _r("RTL_DESCEND_ALT", 30.0, 2.0, 100.0, "m",
       "Return: descend to this height above home before landing"),
    _r("RTL_LAND_DELAY", 0.0, -1.0, 300.0, "s",
       "Return: wait this long at RTL_DESCEND_ALT before landing (-1: loiter, no landing)"),
    _r("RTL_MIN_DIST", 10.0, 0.5, 100.0, "m",
       "Return: within this distance of home the return altitude follows RTL_CONE_ANG"),
    _r("RTL_RETURN_ALT", 60.0, 0.0, 150.0, "m", "Return altitude above home"),
), key=lambda d: d.name))

_BY_NAME: dict[str, ParamDef] = {d.name: d for d in PARAMS}

#: PX4 parameter -> (FlightGains field, scale to SI).
_GAINS: dict[str, tuple[str, float]] = {
    "MC_ROLL_P": ("mc_roll_p", 1.0), "MC_PITCH_P": ("mc_pitch_p", 1.0),
    "MC_YAW_P": ("mc_yaw_p", 1.0),
    "MC_ROLLRATE_P": ("mc_rollrate_p", 1.0), "MC_ROLLRATE_I": ("mc_rollrate_i", 1.0),
    "MC_ROLLRATE_D": ("mc_rollrate_d", 1.0),
    "MC_PITCHRATE_P": ("mc_pitchrate_p", 1.0), "MC_PITCHRATE_I": ("mc_pitchrate_i", 1.0),
    "MC_PITCHRATE_D": ("mc_pitchrate_d", 1.0),
    "MC_YAWRATE_P": ("mc_yawrate_p", 1.0), "MC_YAWRATE_I": ("mc_yawrate_i", 1.0),
    "MC_YAWRATE_D": ("mc_yawrate_d", 1.0),
    "MC_RR_INT_LIM": ("mc_rr_int_lim", 1.0), "MC_PR_INT_LIM": ("mc_pr_int_lim", 1.0),
    "MC_YR_INT_LIM": ("mc_yr_int_lim", 1.0),
    "MC_ROLLRATE_MAX": ("mc_rollrate_max_rad_s", math.pi / 180.0),
    "MC_PITCHRATE_MAX": ("mc_pitchrate_max_rad_s", math.pi / 180.0),
    "MC_YAWRATE_MAX": ("mc_yawrate_max_rad_s", math.pi / 180.0),
    "MPC_THR_HOVER": ("mpc_thr_hover", 1.0), "MC_YAW_WEIGHT": ("mc_yaw_weight", 1.0),
    "MPC_THR_MIN": ("mpc_thr_min", 1.0), "MPC_THR_MAX": ("mpc_thr_max", 1.0),
    "MPC_THR_XY_MARG": ("mpc_thr_xy_marg", 1.0), "MPC_MANTHR_MIN": ("mpc_manthr_min", 1.0),
    "MPC_XY_P": ("mpc_xy_p", 1.0), "MPC_Z_P": ("mpc_z_p", 1.0),
    "MPC_XY_VEL_P_ACC": ("mpc_xy_vel_p_acc", 1.0), "MPC_XY_VEL_I_ACC": ("mpc_xy_vel_i_acc", 1.0),
    "MPC_XY_VEL_D_ACC": ("mpc_xy_vel_d_acc", 1.0),
    "MPC_Z_VEL_P_ACC": ("mpc_z_vel_p_acc", 1.0), "MPC_Z_VEL_I_ACC": ("mpc_z_vel_i_acc", 1.0),
    "MPC_Z_VEL_D_ACC": ("mpc_z_vel_d_acc", 1.0),
    "MPC_TILTMAX_AIR": ("mpc_tiltmax_air_rad", math.pi / 180.0),
    "MPC_LAND_SPEED": ("mpc_land_speed_m_s", 1.0), "MPC_TKO_SPEED": ("mpc_tko_speed_m_s", 1.0),
    "MPC_XY_VEL_MAX": ("mpc_xy_vel_max_m_s", 1.0),
    "MPC_Z_VEL_MAX_UP": ("mpc_z_vel_max_up_m_s", 1.0),
    "MPC_Z_VEL_MAX_DN": ("mpc_z_vel_max_dn_m_s", 1.0),
}


def param_def(name: str) -> ParamDef:
    """The definition of a parameter; ParamError names an unknown one."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise ParamError(f"unknown parameter {name!r}") from None


def check_value(defn: ParamDef, value: object) -> float | int:
    """A valid value for defn (int for INT32) or ParamError naming the parameter."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParamError(f"{defn.name}: value must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ParamError(f"{defn.name}: value must be finite, got {value!r}")
    if defn.type == "INT32":
        if v != round(v):
            raise ParamError(f"{defn.name}: INT32 parameter needs an integer, got {value!r}")
        v = float(round(v))
    if not defn.min <= v <= defn.max:
        raise ParamError(f"{defn.name}: {value!r} out of range "
                         f"[{_fmt(defn.min)}, {_fmt(defn.max)}]")
    return int(v) if defn.type == "INT32" else v


def _fmt(v: float) -> str:
    return str(int(v)) if v == int(v) else repr(v)


def encode_wire(defn: ParamDef, value: float | int) -> float:
    """The PARAM_VALUE float for a value: INT32 byte-wise (as PX4), REAL32 as is."""
    if defn.type == "INT32":
        return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])
    return float(value)


def decode_wire(defn: ParamDef, wire: float) -> float | int:
    """The value a PARAM_SET float carries for defn.

    INT32 is read byte-wise as PX4 does; a client that casts instead (sends 5 as 5.0) is also
    understood when the byte-wise reading is out of range and the cast one is not.
    """
    if defn.type == "REAL32":
        return float(wire)
    if not math.isfinite(wire) and not math.isnan(wire):
        raise ParamError(f"{defn.name}: value must be finite, got {wire!r}")
    bytewise = struct.unpack("<i", struct.pack("<f", wire))[0]
    if defn.min <= bytewise <= defn.max:
        return int(bytewise)
    if math.isfinite(wire) and wire == round(wire) and defn.min <= wire <= defn.max:
        return int(wire)
    return int(bytewise)  # check_value names it as out of range


class ParamStore:
    """Current values of the table; ``version`` increases on every change."""

    def __init__(self, overrides: Mapping[str, object] | None = None, where: str = "") -> None:
        self._values: dict[str, float | int] = {
            d.name: (int(d.default) if d.type == "INT32" else float(d.default)) for d in PARAMS}
        self.version = 0
        for name, value in (overrides or {}).items():
            try:
                self.set(name, value)
            except ParamError as exc:
                raise ParamError(f"{where}: {exc}" if where else str(exc)) from None
        self.version = 0

    def __len__(self) -> int:
        return len(PARAMS)

    def get(self, name: str) -> float | int:
        try:
            return self._values[name]
        except KeyError:
            raise ParamError(f"unknown parameter {name!r}") from None

    def getf(self, name: str) -> float:
        return float(self.get(name))

    def set(self, name: str, value: object) -> float | int:
        """Validate and store; returns the stored value."""
        v = check_value(param_def(name), value)
        old = self._values[name]
        if old != v:
            self._values[name] = v
            try:
                self.flight_gains()
            except ParamError as exc:
                self._values[name] = old
                raise ParamError(f"{name}: {exc}") from None
            self.version += 1
        return v

    @staticmethod
    def index(name: str) -> int:
        return PARAMS.index(param_def(name))

    def items(self) -> list[tuple[ParamDef, float | int]]:
        return [(d, self._values[d.name]) for d in PARAMS]

    def flight_gains(self) -> FlightGains:
        """The flight core's gains from the current values (degrees converted to radians).

        Raises ParamError if the values together are inconsistent (e.g. MPC_THR_MIN above
        MPC_THR_MAX)."""
        try:
            return FlightGains(**{f: float(self._values[p]) * k for p, (f, k) in _GAINS.items()})
        except ValueError as exc:
            raise ParamError(str(exc)) from None
