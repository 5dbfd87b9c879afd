"""Flight logs as arrays for identification: reads a .tlog (ours or any GCS's) with pymavlink.

Owns :class:`FlightData` and :func:`read_log`. The estimate comes from ODOMETRY, else from
LOCAL_POSITION_NED with ATTITUDE_QUATERNION or ATTITUDE, converted to the paper's state (ENU,
FLU, ZYX Euler; offboard.estimate). The input is the autopilot's ATTITUDE_TARGET (the setpoint
its attitude loop flew, on its own clock), else the SET_ATTITUDE_TARGET an offboard client sent
that the log holds (stamped with the estimate it answered, so its delay includes the link's).
Times are the autopilot's (time_usec, time_boot_ms), never the log's wall clock.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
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
ATTITUDE_IGNORE = 0b10000000  #: SET_ATTITUDE_TARGET / ATTITUDE_TARGET type_mask bit
MIN_SAMPLES = 50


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


def _rows(rows: list[tuple[float, ...]]) -> FloatArray:
    """Sample rows sorted by time, duplicates and non-finite rows dropped."""
    a = np.array(rows, dtype=float).reshape(len(rows), -1) if rows else np.empty((0, 1))
    a = a[np.all(np.isfinite(a), axis=1)]
    a = a[np.argsort(a[:, 0], kind="stable")]
    if len(a):
        keep = np.concatenate(([True], np.diff(a[:, 0]) > 0.0))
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
    sent: list[tuple[float, ...]] = []
    clock: list[tuple[float, ...]] = []  #: (log wall time, autopilot time) of the estimates
    landed: list[tuple[float, ...]] = []  #: (log wall time, MAV_LANDED_STATE)
    for msg in messages:
        kind = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "SET_ATTITUDE_TARGET" and msg.target_system == ap[0] and src != ap:
            if not msg.type_mask & ATTITUDE_IGNORE and len(msg.q) == 4:
                sent.append((msg.time_boot_ms * 1e-3, *msg.q, msg.thrust))
            continue
        if src != ap:
            continue
        if kind == "ODOMETRY" and msg.frame_id == MAV_FRAME_LOCAL_NED and len(msg.q) == 4:
            vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
            q = np.array(msg.q, dtype=float)
            if msg.child_frame_id == MAV_FRAME_BODY_FRD and np.all(np.isfinite(q)):
                vel = rot_from_quat(q / max(np.linalg.norm(q), 1e-9)) @ vel
            clock.append((msg._timestamp, msg.time_usec * 1e-6))
            odom.append((msg.time_usec * 1e-6, msg.x, msg.y, msg.z, *vel, *q, msg.rollspeed,
                         msg.pitchspeed, msg.yawspeed))
        elif kind == "EXTENDED_SYS_STATE":
            landed.append((msg._timestamp, float(msg.landed_state)))
        elif kind == "LOCAL_POSITION_NED":
            clock.append((msg._timestamp, msg.time_boot_ms * 1e-3))
            lpn.append((msg.time_boot_ms * 1e-3, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
        elif kind == "ATTITUDE_QUATERNION":
            attq.append((msg.time_boot_ms * 1e-3, msg.q1, msg.q2, msg.q3, msg.q4,
                         msg.rollspeed, msg.pitchspeed, msg.yawspeed))
        elif kind == "ATTITUDE":
            att.append((msg.time_boot_ms * 1e-3, msg.roll, msg.pitch, msg.yaw, msg.rollspeed,
                        msg.pitchspeed, msg.yawspeed))
        elif kind == "ATTITUDE_TARGET":
            if not msg.type_mask & ATTITUDE_IGNORE and len(msg.q) == 4:
                target.append((msg.time_boot_ms * 1e-3, *msg.q, msg.thrust))
    est = _estimate(where, _rows(odom), _rows(lpn), _rows(attq), _rows(att))
    t_s, x, est_source = est
    sp_rows, sp_source = _rows(target), "ATTITUDE_TARGET"
    if len(sp_rows) < MIN_SAMPLES:
        sp_rows, sp_source = _rows(sent), "SET_ATTITUDE_TARGET"
    if len(sp_rows) < MIN_SAMPLES:
        raise LogError(f"{where}: no attitude setpoint: the log has {len(target)} "
                       f"ATTITUDE_TARGET and {len(sent)} SET_ATTITUDE_TARGET with an attitude "
                       f"(needs {MIN_SAMPLES}); stream ATTITUDE_TARGET at the control rate")
    q = sp_rows[:, 1:5]
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-9)
    euler = euler_enu_from_quat_ned_frd_batch(q)
    euler[:, 2] = np.unwrap(euler[:, 2])
    in_air = _in_air(t_s, x, _rows(clock), _rows(landed))
    return FlightData(where, t_s, x, sp_rows[:, 0], euler, sp_rows[:, 5], sp_source,
                      est_source, in_air)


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


def _in_air(t_s: FloatArray, x: FloatArray, clock: FloatArray,
            landed: FloatArray) -> NDArray[np.bool_]:
    """In the air by the autopilot's land detector (EXTENDED_SYS_STATE, whose log stamps are
    mapped to the autopilot's clock by a line through the estimates' (log, autopilot) times);
    without it, 0.3 m above the flight's lowest estimate."""
    if len(landed) >= 2 and len(clock) >= 2 and np.ptp(clock[:, 0]) > 0.0:
        rate, offset = np.polyfit(clock[:, 0], clock[:, 1], 1)
        t_landed = offset + rate * landed[:, 0]
        i = np.searchsorted(t_landed, t_s, side="right") - 1
        state = np.where(i >= 0, landed[np.clip(i, 0, None), 1], 0.0)
        return np.asarray(state == MAV_LANDED_STATE_IN_AIR)
    z = x[:, 2]
    return np.asarray(z > float(np.percentile(z, 1.0)) + 0.3)
