"""The flight plan and its pre-flight check (pure: no I/O).

The plan is the whole reference a flight will follow, built once from the take-off point and
heading: a rest-to-rest take-off to the trajectory's start, the trajectory (smooth start and
stop), and the hold at its end. The supervisor flies exactly this plan; the check samples it
before anything is armed and compares what it asks of the vehicle with what the vehicle and the
autopilot allow:

- acceleration, tilt and collective thrust: the flat-output relations of the model (Eqs. 1-3):
  the thrust vector is m (a + g e_z), its tilt from vertical is the attitude the reference needs;
- horizontal and vertical speed and yaw rate against PX4's limits (MPC_XY_VEL_MAX,
  MPC_Z_VEL_MAX_UP/DN, MC_YAWRATE_MAX) and the app's tilt limit against MPC_TILTMAX_AIR;
- collective thrust against the rotors' limit (vehicle file, rotor_force_max_n) with a margin
  kept for attitude control, and the normalized command against MPC_THR_MAX;
- height above the take-off point (a floor once the take-off is done) and the geofence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from quadmodel.frames import wrap_pi
from trajectories import Shifted, SmoothStart, SmoothStop, Sysid, Trajectory, Transfer
from trajectories.base import RefPoint, RefSample
from trajectories.shaping import base_clock

CHECK_RATE_HZ = 100.0  #: samples per second of the reference in the check
TAKEOFF_SETTLE_S = 1.0  #: rest at the trajectory's start between take-off and tracking

#: PX4 defaults of the limits the check reads from the autopilot (PX4 parameter reference).
PX4_LIMIT_DEFAULTS: dict[str, float] = {
    "MPC_TILTMAX_AIR": 45.0,  # deg
    "MPC_XY_VEL_MAX": 12.0,  # m/s
    "MPC_Z_VEL_MAX_UP": 3.0,  # m/s
    "MPC_Z_VEL_MAX_DN": 1.5,  # m/s
    "MC_YAWRATE_MAX": 200.0,  # deg/s
    "MPC_THR_MAX": 1.0,  # normalized
}


@dataclass(frozen=True, slots=True)
class FlightPlan:
    """The references of one flight, on the autopilot's clock."""

    takeoff: Trajectory  #: from the take-off point to the trajectory's start, then at rest
    track: SmoothStop  #: the trajectory, moved to start at the take-off's end, brought to rest
    t0_s: float  #: take-off starts
    track_start_s: float  #: tracking starts
    hold_s: float  #: seconds at rest after the track

    @property
    def takeoff_end_s(self) -> float:
        return self.track_start_s - TAKEOFF_SETTLE_S

    @property
    def end_s(self) -> float:
        """When the hold ends and the landing starts."""
        return self.track.rest_s + self.hold_s

    def sample(self, t_s: np.ndarray) -> RefSample:
        """The plan's reference at times t_s (take-off before track_start_s, then the track)."""
        t = np.asarray(t_s, dtype=float)
        a, b = self.takeoff.sample(t), self.track.sample(t)
        before = t < self.track_start_s
        pick = (lambda u, v: np.where(before, u, v) if u.ndim == 1 else
                np.where(before[:, None], u, v))
        return RefSample(t, pick(a.pos_enu_m, b.pos_enu_m), pick(a.vel_enu_m_s, b.vel_enu_m_s),
                         pick(a.acc_enu_m_s2, b.acc_enu_m_s2),
                         pick(a.jerk_enu_m_s3, b.jerk_enu_m_s3), pick(a.yaw_rad, b.yaw_rad),
                         pick(a.yaw_rate_rad_s, b.yaw_rate_rad_s))

    def point(self, t_s: float) -> RefPoint:
        """sample() at one time, on plain floats."""
        return (self.takeoff if t_s < self.track_start_s else self.track).point(t_s)


def flight_plan(trajectory: Trajectory, *, origin_enu_m: np.ndarray, yaw0_rad: float,
                t0_s: float, takeoff_alt_m: float, takeoff_speed_m_s: float,
                duration_s: float, ramp_s: float, hold_s: float) -> FlightPlan:
    """The plan from the take-off point ``origin_enu_m`` and heading ``yaw0_rad`` at ``t0_s``.

    The trajectory's start is put ``takeoff_alt_m`` above the take-off point; its heading is
    continued from the take-off's final heading (the shortest turn from yaw0)."""
    origin = np.asarray(origin_enu_m, dtype=float)
    start = trajectory.sample(0.0)
    offset = origin + np.array([0.0, 0.0, takeoff_alt_m]) - start.pos_enu_m
    start_pos = start.pos_enu_m + offset
    climb_m = float(np.linalg.norm(start_pos - origin))
    t_takeoff = max(3.0, climb_m / takeoff_speed_m_s)
    yaw_start = yaw0_rad + float(wrap_pi(float(start.yaw_rad) - yaw0_rad))
    takeoff = Shifted(Transfer(tuple(float(v) for v in origin), tuple(float(v) for v in start_pos),
                               yaw0_rad, yaw_start, t_takeoff), t0_s=t0_s)
    t1 = t0_s + t_takeoff + TAKEOFF_SETTLE_S
    yaw_offset = yaw_start - float(start.yaw_rad)
    track = Shifted(SmoothStart(trajectory, ramp_s), tuple(float(v) for v in offset), t1,
                    yaw_offset)
    return FlightPlan(takeoff, SmoothStop(track, t1 + duration_s, ramp_s), t0_s, t1, hold_s)


@dataclass(frozen=True, slots=True)
class Envelope:
    """What the vehicle and the autopilot allow (units in the names)."""

    max_tilt_rad: float  #: the app's tilt limit (never above MPC_TILTMAX_AIR)
    max_speed_xy_m_s: float
    max_speed_up_m_s: float
    max_speed_down_m_s: float
    max_yaw_rate_rad_s: float
    max_thrust_n: float  #: collective thrust the rotors give, times the margin
    max_thrust_norm: float  #: MPC_THR_MAX
    min_height_m: float  #: floor above the take-off point once the take-off is done
    geofence_min_enu_m: tuple[float, float, float]
    geofence_max_enu_m: tuple[float, float, float]
    autopilot_tilt_rad: float = math.inf  #: MPC_TILTMAX_AIR


@dataclass(frozen=True, slots=True)
class CheckRow:
    """One line of the envelope table."""

    name: str
    value: float
    limit: float
    unit: str
    t_s: float  #: when the value peaks, from the take-off's start
    source: str  #: where the limit comes from
    low: bool = False  #: the limit is a floor (value must stay above it)
    where: str = ""  #: t_s on the trajectory's own clock, if it tells (a CSV's t and line)

    @property
    def ok(self) -> bool:
        return self.value >= self.limit if self.low else self.value <= self.limit


def envelope(cfg: Any, params: dict[str, float]) -> Envelope:
    """The envelope of a flight config (FlightConfig) and the autopilot's limits ``params``
    (PX4 names; missing ones take PX4's defaults)."""
    p = {**PX4_LIMIT_DEFAULTS, **params}
    veh = cfg.vehicle.vehicle
    return Envelope(
        max_tilt_rad=cfg.max_tilt_rad,
        max_speed_xy_m_s=p["MPC_XY_VEL_MAX"], max_speed_up_m_s=p["MPC_Z_VEL_MAX_UP"],
        max_speed_down_m_s=p["MPC_Z_VEL_MAX_DN"],
        max_yaw_rate_rad_s=math.radians(p["MC_YAWRATE_MAX"]),
        max_thrust_n=cfg.thrust_margin * 4.0 * veh.rotor_force_max_n,
        max_thrust_norm=p["MPC_THR_MAX"], min_height_m=cfg.min_height_m,
        geofence_min_enu_m=cfg.geofence_min_enu_m, geofence_max_enu_m=cfg.geofence_max_enu_m,
        autopilot_tilt_rad=math.radians(p["MPC_TILTMAX_AIR"]))


def check_plan(plan: FlightPlan, env: Envelope, *, mass_kg: float, gravity_m_s2: float,
               hover_thrust: float, origin_enu_m: np.ndarray,
               excitation: Sysid | None = None) -> list[CheckRow]:
    """Sample the whole plan and compare it with the envelope; one row per limit (and, for an
    identification flight, its excitation's)."""
    t = np.arange(plan.t0_s, plan.end_s + 0.5 / CHECK_RATE_HZ, 1.0 / CHECK_RATE_HZ)
    ref = plan.sample(t)
    rel = ref.pos_enu_m - np.asarray(origin_enu_m, dtype=float)
    g = gravity_m_s2
    f = ref.acc_enu_m_s2 + np.array([0.0, 0.0, g])  # specific thrust the reference needs
    f_norm = np.linalg.norm(f, axis=1)
    tilt = np.arccos(np.clip(f[:, 2] / np.maximum(f_norm, 1e-9), -1.0, 1.0))
    tilt[f[:, 2] <= 0.0] = math.pi  # asks for less than free fall: not flyable
    speed_xy = np.linalg.norm(ref.vel_enu_m_s[:, :2], axis=1)
    acc_xy = np.linalg.norm(ref.acc_enu_m_s2[:, :2], axis=1)
    after_takeoff = t >= plan.takeoff_end_s
    t_rel = t - plan.t0_s

    def peak(name: str, values: np.ndarray, limit: float, unit: str, source: str,
             mask: np.ndarray | None = None, low: bool = False) -> CheckRow:
        v = values if mask is None else np.where(mask, values, np.inf if low else -np.inf)
        i = int(np.argmin(v) if low else np.argmax(v))
        return CheckRow(name, float(v[i]), float(limit), unit, float(t_rel[i]), source, low)

    tilt_limit = min(env.max_tilt_rad, env.autopilot_tilt_rad)
    # the horizontal acceleration the tilt limit leaves at the vertical thrust then asked for
    acc_margin = acc_xy - np.maximum(f[:, 2], 0.0) * math.tan(tilt_limit)
    i_acc = int(np.argmax(acc_margin))
    rows = [
        CheckRow("horizontal acceleration", float(acc_xy[i_acc]),
                 float(max(f[i_acc, 2], 0.0) * math.tan(tilt_limit)), "m/s^2",
                 float(t_rel[i_acc]), "(g + a_z) tan(tilt limit)"),
        peak("tilt", np.degrees(tilt), math.degrees(tilt_limit), "deg",
             "max_tilt_deg, MPC_TILTMAX_AIR"),
        peak("collective thrust", mass_kg * f_norm, env.max_thrust_n, "N",
             "thrust_margin x 4 rotor_force_max_n"),
        peak("thrust command", hover_thrust * f_norm / g, env.max_thrust_norm, "",
             "MPC_THR_MAX (hover thrust x norm(a + g) / g)"),
        peak("horizontal speed", speed_xy, env.max_speed_xy_m_s, "m/s", "MPC_XY_VEL_MAX"),
        peak("climb speed", ref.vel_enu_m_s[:, 2], env.max_speed_up_m_s, "m/s",
             "MPC_Z_VEL_MAX_UP"),
        peak("descent speed", -ref.vel_enu_m_s[:, 2], env.max_speed_down_m_s, "m/s",
             "MPC_Z_VEL_MAX_DN"),
        peak("yaw rate", np.degrees(np.abs(ref.yaw_rate_rad_s)),
             math.degrees(env.max_yaw_rate_rad_s), "deg/s", "MC_YAWRATE_MAX"),
        peak("height above take-off", rel[:, 2], env.min_height_m, "m", "min_height_m",
             mask=after_takeoff, low=True),
    ]
    lo, hi = np.asarray(env.geofence_min_enu_m), np.asarray(env.geofence_max_enu_m)
    for axis, name in enumerate("ENU"):
        rows.append(peak(f"geofence {name} max", rel[:, axis], float(hi[axis]), "m",
                         "geofence_max_enu_m"))
        rows.append(peak(f"geofence {name} min", rel[:, axis], float(lo[axis]), "m",
                         "geofence_min_enu_m", low=True))
    if excitation is not None:
        rows += excitation_rows(excitation, rel[after_takeoff], env, tilt_limit, hover_thrust, g)
    if not np.all(np.isfinite(ref.pos_enu_m)):
        rows.append(CheckRow("finite reference", 0.0, 1.0, "", 0.0, "the trajectory", True))
    return [replace(r, where=trajectory_time(plan, plan.t0_s + r.t_s)) for r in rows]


def trajectory_time(plan: FlightPlan, t_s: float) -> str:
    """Time ``t_s`` of the plan in the trajectory's own words (its ``describe_time`` at its own
    time, through the plan's shift, smooth start and stop); "" during the take-off or when the
    trajectory has no such words."""
    if t_s < plan.track_start_s:
        return ""
    base, s = base_clock(plan.track, t_s)
    words = getattr(base, "describe_time", None)
    return str(words(s)) if callable(words) else ""


def excitation_rows(sysid: Sysid, rel_enu_m: np.ndarray, env: Envelope, tilt_limit_rad: float,
                    hover_thrust: float, gravity_m_s2: float) -> list[CheckRow]:
    """The identification excitation against the envelope: its tilt within half the tilt limit
    (the other half stays the controller's), its thrust within MPC_THR_MAX, and its excursion
    (Sysid.excursion_bound_m) inside the geofence and above the floor."""
    hor, ver = sysid.excursion_bound_m(gravity_m_s2)
    lo, hi = np.asarray(env.geofence_min_enu_m), np.asarray(env.geofence_max_enu_m)
    room_xy = float(min(np.min(rel_enu_m[:, :2] - lo[:2]), np.min(hi[:2] - rel_enu_m[:, :2])))
    tilt = max(sysid.peak("roll"), sysid.peak("pitch"))
    return [
        CheckRow("excitation tilt", math.degrees(tilt), math.degrees(tilt_limit_rad) / 2.0,
                 "deg", 0.0, "half of max_tilt_deg, MPC_TILTMAX_AIR"),
        CheckRow("excitation thrust command", hover_thrust * (1.0 + sysid.peak("thrust")),
                 env.max_thrust_norm, "", 0.0, "MPC_THR_MAX"),
        CheckRow("excitation horizontal excursion", hor, room_xy, "m", 0.0,
                 "geofence room around the hover point"),
        CheckRow("excitation height", float(np.min(rel_enu_m[:, 2])) - ver, env.min_height_m,
                 "m", 0.0, "min_height_m (hover height - vertical excursion)", low=True),
        CheckRow("excitation top", float(np.max(rel_enu_m[:, 2])) + ver,
                 float(hi[2]), "m", 0.0, "geofence_max_enu_m (hover height + excursion)"),
    ]


def violations(rows: list[CheckRow]) -> list[CheckRow]:
    return [r for r in rows if not r.ok or not math.isfinite(r.value)]


def describe(row: CheckRow) -> str:
    """One violation as a sentence: the limit, the value and the time (and the trajectory's own
    time, e.g. a CSV's t and line, when it tells)."""
    rel = "below" if row.low else "above"
    where = f" of the flight ({row.where})" if row.where else ""
    return (f"pre-flight check: {row.name} {row.value:.3g} {row.unit} at t = {row.t_s:.2f} s"
            f"{where} is {rel} the limit {row.limit:.3g} {row.unit} ({row.source})"
            ).replace("  ", " ")


def table(rows: list[CheckRow]) -> str:
    """The envelope as a Markdown table."""
    lines = ["| check | peak | limit | unit | at t s | limit from | ok |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.name} | {r.value:.4g} | {'>=' if r.low else '<='} {r.limit:.4g} | "
                     f"{r.unit} | {r.t_s:.2f} | {r.source} | {'yes' if r.ok else 'NO'} |")
    return "\n".join(lines)
