"""Flight logs as arrays for identification: reads a .tlog (ours or any GCS's) with pymavlink.

Owns :class:`FlightData` and :func:`read_log`. The estimate comes from ODOMETRY, else from
LOCAL_POSITION_NED with ATTITUDE_QUATERNION or ATTITUDE, converted to the paper's state (ENU,
FLU, ZYX Euler; offboard.estimate). The input is the autopilot's ATTITUDE_TARGET (the setpoint
its attitude loop flew, on its own clock), else the SET_ATTITUDE_TARGET an offboard client sent
that the log holds (restamped from the log's wall time onto the autopilot's clock, so its delay includes the
link's).
Times are the autopilot's (time_usec, time_boot_ms), never the log's wall clock.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from offboard.estimate import MAV_FRAME_BODY_FRD, MAV_FRAME_LOCAL_NED, paper_state_batch
from quadmodel.frames import (euler_enu_from_quat_ned_frd_batch, quat_from_euler_ned_batch,
                              rot_from_quat)

FloatArray = NDArray[np.float64]
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_GCS = 6
MAV_LANDED_STATE_IN_AIR = 2
ATTITUDE_IGNORE = 0b10000000  #: SET_ATTITUDE_TARGET / ATTITUDE_TARGET type_mask bits
THROTTLE_IGNORE = 0b01000000
MIN_SAMPLES = 50
MIN_SETPOINT_HZ = 20.0  #: a slower setpoint cannot resolve an attitude loop


class LogError(ValueError):
    """A log that cannot be read or lacks what identification needs; names the file."""


@dataclass(frozen=True)
class FlightData:
    """One log's samples on the autopilot's clock (seconds)."""

    path: str
    t_s: FloatArray  #: estimate times (N,)
    x: FloatArray  #: the paper's state (N, 12); psi unwrapped
    sp_t_s: FloatArray  #: attitude-setpoint times (M,)
    sp_euler_enu_rad: FloatArray  #: (M, 3) phi, theta, psi (psi unwrapped)
    sp_thrust_norm: FloatArray  #: (M,) collective thrust in [0, 1]
    sp_source: str  #: ATTITUDE_TARGET or SET_ATTITUDE_TARGET
    estimate_source: str  #: ODOMETRY or LOCAL_POSITION_NED + ATTITUDE_QUATERNION|ATTITUDE
    in_air: NDArray[np.bool_]  #: (N,) the vehicle in the air at each estimate
    reset_t_s: FloatArray = field(default_factory=lambda: np.empty(0))  #: estimator resets


def _rows(rows: list[tuple[float, ...]], *, last: bool = False) -> FloatArray:
    """Sample rows sorted by time, non-finite rows dropped, and of rows with the same time the
    first (or the ``last``) kept."""
    a = np.array(rows, dtype=float).reshape(len(rows), -1) if rows else np.empty((0, 1))
    a = a[np.all(np.isfinite(a), axis=1)]
    a = a[np.argsort(a[:, 0], kind="stable")]
    if len(a):
        step = np.diff(a[:, 0]) > 0.0
        keep = np.concatenate((step, [True])) if last else np.concatenate(([True], step))
        a = a[keep]
    return a


def _autopilot(messages: list[Any], where: str) -> tuple[int, int]:
    for msg in messages:
        if (msg.get_type() == "HEARTBEAT" and msg.autopilot == MAV_AUTOPILOT_PX4
                and msg.type != MAV_TYPE_GCS):
            return msg.get_srcSystem(), msg.get_srcComponent()
    for msg in messages:  # no PX4 heartbeat: the sender of the estimate
        if msg.get_type() in ("ODOMETRY", "LOCAL_POSITION_NED"):
            return msg.get_srcSystem(), msg.get_srcComponent()
    raise LogError(f"{where}: no autopilot in the log (no PX4 HEARTBEAT, no ODOMETRY or "
                   "LOCAL_POSITION_NED)")


def read_log(path: str | Path) -> FlightData:
    """Read a .tlog. Raises LogError naming the file and what is missing."""
    where = str(path)
    p = Path(path)
    if not p.is_file():
        raise LogError(f"{where}: no such log file")
    if p.suffix.lower() == ".ulg":
        raise LogError(f"{where}: PX4 .ulg logs are not read (yet); give the flight's .tlog "
                       "(docs/identify.md)")
    from pymavlink import mavutil  # the .tlog reader
    try:
        log = mavutil.mavlink_connection(where, dialect="common", robust_parsing=True)
        messages = []
        while (msg := log.recv_msg()) is not None:
            if msg.get_type() != "BAD_DATA":
                messages.append(msg)
        log.close()
    except (OSError, ValueError, struct.error) as exc:  # pymavlink's errors on a bad file
        raise LogError(f"{where}: cannot read as a .tlog ({exc})") from None
    if not messages:
        raise LogError(f"{where}: no MAVLink messages in it (not a .tlog?)")
    ap = _autopilot(messages, where)
    odom: list[tuple[float, ...]] = []
    lpn: list[tuple[float, ...]] = []
    attq: list[tuple[float, ...]] = []
    att: list[tuple[float, ...]] = []
    target: list[tuple[float, ...]] = []
    sent: list[tuple[float, ...]] = []  #: stamped with the log's wall time, mapped below
    clock: list[tuple[float, ...]] = []  #: (log wall time, autopilot time) of the estimates
    #: (autopilot time of the newest estimate before it in the log, MAV_LANDED_STATE):
    #: EXTENDED_SYS_STATE has no time of its own
    landed: list[tuple[float, ...]] = []
    newest_s = -math.inf
    resets: list[tuple[float, ...]] = []  #: (autopilot time, ODOMETRY reset_counter)
    for msg in messages:
        kind = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "SET_ATTITUDE_TARGET" and msg.target_system == ap[0] and src != ap:
            if _attitude_set(msg):
                sent.append((msg._timestamp, *msg.q, msg.thrust))
            continue
        if src != ap:
            continue
        if kind == "ODOMETRY" and msg.frame_id == MAV_FRAME_LOCAL_NED and _quat_ok(msg.q):
            vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
            q = np.array(msg.q, dtype=float)
            if msg.child_frame_id == MAV_FRAME_BODY_FRD:
                vel = rot_from_quat(q / np.linalg.norm(q)) @ vel
            t = msg.time_usec * 1e-6
            clock.append((msg._timestamp, t))
            newest_s = max(newest_s, t)
            resets.append((t, float(msg.reset_counter)))
            odom.append((t, msg.x, msg.y, msg.z, *vel, *q, msg.rollspeed, msg.pitchspeed,
                         msg.yawspeed))
        elif kind == "EXTENDED_SYS_STATE":
            landed.append((newest_s, float(msg.landed_state)))
        elif kind == "LOCAL_POSITION_NED":
            clock.append((msg._timestamp, msg.time_boot_ms * 1e-3))
            newest_s = max(newest_s, msg.time_boot_ms * 1e-3)
            lpn.append((msg.time_boot_ms * 1e-3, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
        elif kind == "ATTITUDE_QUATERNION" and _quat_ok((msg.q1, msg.q2, msg.q3, msg.q4)):
            attq.append((msg.time_boot_ms * 1e-3, msg.q1, msg.q2, msg.q3, msg.q4,
                         msg.rollspeed, msg.pitchspeed, msg.yawspeed))
        elif kind == "ATTITUDE":
            att.append((msg.time_boot_ms * 1e-3, msg.roll, msg.pitch, msg.yaw, msg.rollspeed,
                        msg.pitchspeed, msg.yawspeed))
        elif kind == "ATTITUDE_TARGET" and _attitude_set(msg):
            target.append((msg.time_boot_ms * 1e-3, *msg.q, msg.thrust))
    _check_one_boot(where, clock)
    t_s, x, est_source = _estimate(where, _rows(odom), _rows(lpn), _rows(attq), _rows(att))
    clock_rows = _rows(clock)
    mapped = _to_autopilot_time(clock_rows, _rows(sent))
    sp_rows, sp_source = _rows(target), "ATTITUDE_TARGET"
    if _rate_hz(sp_rows) < MIN_SETPOINT_HZ and _rate_hz(mapped) >= MIN_SETPOINT_HZ:
        sp_rows, sp_source = mapped, "SET_ATTITUDE_TARGET"
    if len(sp_rows) < MIN_SAMPLES or _rate_hz(sp_rows) < MIN_SETPOINT_HZ:
        raise LogError(
            f"{where}: no attitude setpoint fast enough: the log has {len(target)} "
            f"ATTITUDE_TARGET ({_rate_hz(_rows(target)):.0f} Hz) and {len(sent)} "
            f"SET_ATTITUDE_TARGET ({_rate_hz(mapped):.0f} Hz) with an attitude and a thrust "
            f"(needs {MIN_SAMPLES} at {MIN_SETPOINT_HZ:g} Hz or more); stream ATTITUDE_TARGET "
            "at 50 Hz or more (docs/identify.md)")
    q = sp_rows[:, 1:5]
    euler = euler_enu_from_quat_ned_frd_batch(q / np.linalg.norm(q, axis=1, keepdims=True))
    euler[:, 2] = np.unwrap(euler[:, 2])
    in_air = _in_air(t_s, x, _rows(landed, last=True))  # several after one estimate: the last
    r = _rows(resets)
    reset_t = r[1:, 0][np.diff(r[:, 1]) != 0] if len(r) > 1 else np.empty(0)
    return FlightData(where, t_s, x, sp_rows[:, 0], euler, sp_rows[:, 5], sp_source,
                      est_source, in_air, reset_t)


def _quat_ok(q: Any) -> bool:
    """Four finite components of a usable norm (the app's tracker rejects the same)."""
    a = np.asarray(q, dtype=float)
    return a.shape == (4,) and bool(np.all(np.isfinite(a))) and float(np.linalg.norm(a)) >= 0.5


def _attitude_set(msg: Any) -> bool:
    """An attitude setpoint with its attitude and its thrust (type_mask bits 7 and 6 clear)."""
    return (not msg.type_mask & (ATTITUDE_IGNORE | THROTTLE_IGNORE) and _quat_ok(msg.q)
            and math.isfinite(msg.thrust))


def _rate_hz(rows: FloatArray) -> float:
    return 0.0 if len(rows) < 2 else 1.0 / float(np.median(np.diff(rows[:, 0])))


def _check_one_boot(where: str, clock: list[tuple[float, ...]]) -> None:
    """The autopilot's clock must not run back (a reboot) within a log."""
    t = np.array([c[1] for c in clock], dtype=float)
    back = np.flatnonzero(np.diff(t) < -1.0)
    if len(back):
        raise LogError(f"{where}: the autopilot's clock runs back from {t[back[0]]:.1f} s to "
                       f"{t[back[0] + 1]:.1f} s (a reboot): split the log at it and give the "
                       "parts as separate logs")


def _to_autopilot_time(clock: FloatArray, rows: FloatArray) -> FloatArray:
    """Rows stamped with the log's wall time, restamped on the autopilot's clock by a line
    through the estimates' (log, autopilot) times: sent setpoints carry their sender's clock."""
    if len(rows) == 0 or len(clock) < 2 or np.ptp(clock[:, 0]) <= 0.0:
        return np.empty((0, rows.shape[1] if rows.ndim == 2 else 1))
    rate, offset = np.polyfit(clock[:, 0], clock[:, 1], 1)
    out = rows.copy()
    out[:, 0] = offset + rate * rows[:, 0]
    return _rows([tuple(r) for r in out])


def _estimate(where: str, odom: FloatArray, lpn: FloatArray, attq: FloatArray,
              att: FloatArray) -> tuple[FloatArray, FloatArray, str]:
    if len(odom) >= MIN_SAMPLES:
        x = paper_state_batch(odom[:, 1:4], odom[:, 4:7], odom[:, 7:11]
                              / np.linalg.norm(odom[:, 7:11], axis=1, keepdims=True),
                              odom[:, 11:14])
        source, t = "ODOMETRY", odom[:, 0]
    elif len(lpn) >= MIN_SAMPLES and (len(attq) >= MIN_SAMPLES or len(att) >= MIN_SAMPLES):
        if len(attq) >= MIN_SAMPLES:
            a_t, q, rates, name = attq[:, 0], attq[:, 1:5], attq[:, 5:8], "ATTITUDE_QUATERNION"
        else:
            a_t, name = att[:, 0], "ATTITUDE"
            q = quat_from_euler_ned_batch(att[:, 1], att[:, 2], att[:, 3])
            rates = att[:, 4:7]
        t = lpn[:, 0]
        i = np.clip(np.searchsorted(a_t, t, side="right") - 1, 0, len(a_t) - 1)  # latest
        q = q[i] / np.linalg.norm(q[i], axis=1, keepdims=True)
        x = paper_state_batch(lpn[:, 1:4], lpn[:, 4:7], q, rates[i])
        source = f"LOCAL_POSITION_NED + {name}"
    else:
        raise LogError(f"{where}: no state estimate: the log has {len(odom)} ODOMETRY (LOCAL_NED), "
                       f"{len(lpn)} LOCAL_POSITION_NED, {len(attq)} ATTITUDE_QUATERNION and "
                       f"{len(att)} ATTITUDE from the autopilot (needs {MIN_SAMPLES} ODOMETRY, or "
                       "LOCAL_POSITION_NED with ATTITUDE_QUATERNION or ATTITUDE)")
    x[:, 8] = np.unwrap(x[:, 8])
    return t, x, source


def _in_air(t_s: FloatArray, x: FloatArray, landed: FloatArray) -> NDArray[np.bool_]:
    """In the air by the autopilot's land detector (EXTENDED_SYS_STATE, each at the time of
    the newest estimate before it in the log: its place among the autopilot's messages, not
    the log's wall clock, which a lockstepped or loaded simulation does not run in proportion
    to); without it, 0.3 m above the flight's lowest estimate."""
    if len(landed):
        i = np.searchsorted(landed[:, 0], t_s, side="right") - 1
        state = np.where(i >= 0, landed[np.clip(i, 0, None), 1], 0.0)
        return np.asarray(state == MAV_LANDED_STATE_IN_AIR)
    z = x[:, 2]
    return np.asarray(z > float(np.percentile(z, 1.0)) + 0.3)
