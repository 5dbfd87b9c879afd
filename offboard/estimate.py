"""The vehicle's state estimate from MAVLink telemetry, as the paper's 12-state vector (Eq. 15).

ODOMETRY alone, or LOCAL_POSITION_NED with the latest ATTITUDE_QUATERNION, is converted through
quadmodel.frames (NED/FRD/quaternion -> ENU/FLU/ZYX Euler). A new estimate is produced when a
position-bearing message arrives, timestamped with the autopilot's clock, so the control loop
runs at the telemetry rate on the autopilot's time (N times faster against a sped-up mock).
Messages with non-finite fields are rejected and counted, never used.

Estimator resets: PX4 increments ODOMETRY.reset_counter when EKF2 resets its position or heading
(a jump of the estimate, not of the vehicle). The tracker reports the jump with the estimate that
shows it: the change beyond what the previous velocity and yaw rate predict over the sample
interval, so the app can move its reference by the same amount (as PX4's own controllers apply
EKF2's reset deltas) and no step reaches the controller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from quadmodel import state as S
from quadmodel.frames import (euler_enu_from_quat_ned_frd, euler_enu_from_quat_ned_frd_batch,
                              frd_to_flu, ned_to_enu, rot_from_quat, wrap_pi_float)

FloatArray = NDArray[np.float64]
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12
MAV_FRAME_LOCAL_FRD = 20


@dataclass(frozen=True, slots=True)
class Estimate:
    """One state estimate."""

    t_s: float  #: autopilot time (time_boot_ms or time_usec) in seconds
    x: FloatArray  #: the paper's state: ENU position/velocity, ZYX Euler, FLU body rates;
    #: psi is unwrapped (continuous from one estimate to the next)
    q_ned_frd: tuple[float, float, float, float]  #: attitude as received (w, x, y, z), unit
    #: the estimator reset at this sample: (jump of the ENU position [m], jump of psi [rad])
    reset: tuple[FloatArray, float] | None = None
    xs: tuple[float, ...] = ()  #: x as plain floats (the control step's read)


def _finite(values: tuple[float, ...]) -> bool:
    """Every value finite (math.fsum would raise on inf - inf; a plain sum propagates NaN)."""
    return all(map(math.isfinite, values))


def paper_state(pos_ned_m: FloatArray, vel_ned_m_s: FloatArray, q_ned_frd: FloatArray,
                rates_frd_rad_s: FloatArray) -> FloatArray:
    """PX4's estimate (NED, FRD, quaternion) as the paper's state (ENU, FLU, ZYX Euler)."""
    x = np.empty(S.N_STATES)
    x[S.POS] = ned_to_enu(pos_ned_m)
    x[S.VEL] = ned_to_enu(vel_ned_m_s)
    x[S.EULER] = euler_enu_from_quat_ned_frd(q_ned_frd)
    x[S.RATES] = frd_to_flu(rates_frd_rad_s)
    return x


def paper_state_batch(pos_ned_m: FloatArray, vel_ned_m_s: FloatArray, q_ned_frd: FloatArray,
                      rates_frd_rad_s: FloatArray) -> FloatArray:
    """paper_state for (N, ...) stacks: (N, 12)."""
    x = np.empty((len(pos_ned_m), S.N_STATES))
    x[:, S.POS] = ned_to_enu(pos_ned_m)
    x[:, S.VEL] = ned_to_enu(vel_ned_m_s)
    x[:, S.EULER] = euler_enu_from_quat_ned_frd_batch(q_ned_frd)
    x[:, S.RATES] = frd_to_flu(rates_frd_rad_s)
    return x


class EstimateTracker:
    """Assembles estimates from telemetry; counts what it rejects."""

    def __init__(self) -> None:
        self.rejected = 0
        self._att: tuple[float, FloatArray, FloatArray] | None = None  # t_s, q, rates_frd
        self.last: Estimate | None = None
        self.resets = 0  #: reset_counter changes seen
        self._reset_counter: int | None = None
        self.frd_samples = 0  #: ODOMETRY in LOCAL_FRD: the autopilot has no heading reference

    def update(self, msg: Any) -> Estimate | None:
        """Feed one message; returns a new estimate when it completes one."""
        kind = msg.get_type()
        if kind == "ODOMETRY":
            return self._odometry(msg)
        if kind == "ATTITUDE_QUATERNION":
            a = (float(msg.q1), float(msg.q2), float(msg.q3), float(msg.q4),
                 float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed))
            if not _finite(a) or math.hypot(*a[0:4]) < 0.5:
                self.rejected += 1
                return None
            self._att = (msg.time_boot_ms * 1e-3, a[0:4], a[4:7])
            return None
        if kind == "LOCAL_POSITION_NED":
            b = (float(msg.x), float(msg.y), float(msg.z), float(msg.vx), float(msg.vy),
                 float(msg.vz))
            if not _finite(b):
                self.rejected += 1
                return None
            if self._att is None:
                return None
            _, q, rates = self._att
            return self._publish(msg.time_boot_ms * 1e-3, b[0:3], b[3:6], q, rates)
        return None

    def _odometry(self, msg: Any) -> Estimate | None:
        q = msg.q
        a = (float(msg.x), float(msg.y), float(msg.z), float(msg.vx), float(msg.vy),
             float(msg.vz), *map(float, q), float(msg.rollspeed), float(msg.pitchspeed),
             float(msg.yawspeed)) if len(q) == 4 else ()
        if (not a or not _finite(a) or math.hypot(*a[6:10]) < 0.5
                or msg.frame_id != MAV_FRAME_LOCAL_NED):
            self.rejected += 1  # non-finite, or a frame this app does not fly in (e.g. LOCAL_FRD)
            if msg.frame_id == MAV_FRAME_LOCAL_FRD:
                self.frd_samples += 1
            return None
        vel = a[3:6]
        if msg.child_frame_id == MAV_FRAME_BODY_FRD:  # velocity in body axes (PX4 <= 1.13)
            vel = tuple((rot_from_quat(a[6:10]) @ np.array(vel)).tolist())
        return self._publish(msg.time_usec * 1e-6, a[0:3], vel, a[6:10], a[10:13],
                             reset_counter=int(msg.reset_counter))

    def _publish(self, t_s: float, pos_ned: tuple[float, ...], vel_ned: tuple[float, ...],
                 q: tuple[float, ...], rates_frd: tuple[float, ...],
                 reset_counter: int | None = None) -> Estimate | None:
        """The estimate, on plain floats: the same conversions as paper_state (ENU = (y, x, -z)
        of NED, FLU = (x, -y, -z) of FRD), then the heading made continuous."""
        last = self.last
        if last is not None and t_s <= last.t_s:
            return None  # duplicate or out-of-order sample
        reset = (reset_counter is not None and self._reset_counter is not None
                 and reset_counter != self._reset_counter)
        if reset_counter is not None:
            self._reset_counter = reset_counter
        phi, theta, psi = euler_enu_from_quat_ned_frd(q)
        if last is not None:  # keep the heading continuous, as the references are
            prev = last.xs[S.PSI]
            psi = prev + wrap_pi_float(psi - prev)
        xs = (pos_ned[1], pos_ned[0], -pos_ned[2], vel_ned[1], vel_ned[0], -vel_ned[2],
              phi, theta, psi, rates_frd[0], -rates_frd[1], -rates_frd[2])
        x = np.array(xs)
        jump = None
        if reset and last is not None:
            prev_x, dt = last.x, t_s - last.t_s
            psi_rate = (prev_x[S.Q] * math.sin(prev_x[S.PHI])
                        + prev_x[S.R] * math.cos(prev_x[S.PHI])) / math.cos(prev_x[S.THETA])  # Eq. 6
            jump = (x[S.POS] - (prev_x[S.POS] + prev_x[S.VEL] * dt),
                    float(x[S.PSI] - (prev_x[S.PSI] + psi_rate * dt)))
            self.resets += 1
        w, qx, qy, qz = q
        n = math.sqrt(w * w + qx * qx + qy * qy + qz * qz)
        self.last = Estimate(t_s, x, (w / n, qx / n, qy / n, qz / n), jump, xs)
        return self.last
