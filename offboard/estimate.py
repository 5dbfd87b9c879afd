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
                              frd_to_flu, ned_to_enu, rot_from_quat,
                              wrap_pi)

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
    q_ned_frd: FloatArray  #: attitude as received (w, x, y, z)
    #: the estimator reset at this sample: (jump of the ENU position [m], jump of psi [rad])
    reset: tuple[FloatArray, float] | None = None


def _fields(*values: Any) -> FloatArray | None:
    """The values as one float array, or None if any is not finite."""
    a = np.array(values, dtype=float).ravel()
    return a if np.isfinite(a).all() else None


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
            a = _fields(msg.q1, msg.q2, msg.q3, msg.q4, msg.rollspeed, msg.pitchspeed,
                        msg.yawspeed)
            if a is None or np.linalg.norm(a[0:4]) < 0.5:
                self.rejected += 1
                return None
            self._att = (msg.time_boot_ms * 1e-3, a[0:4], a[4:7])
            return None
        if kind == "LOCAL_POSITION_NED":
            a = _fields(msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
            if a is None:
                self.rejected += 1
                return None
            if self._att is None:
                return None
            _, q, rates = self._att
            return self._publish(msg.time_boot_ms * 1e-3, a[0:3], a[3:6], q, rates)
        return None

    def _odometry(self, msg: Any) -> Estimate | None:
        a = _fields(msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, *msg.q, msg.rollspeed,
                    msg.pitchspeed, msg.yawspeed) if len(msg.q) == 4 else None
        if a is None or np.linalg.norm(a[6:10]) < 0.5 or msg.frame_id != MAV_FRAME_LOCAL_NED:
            self.rejected += 1  # non-finite, or a frame this app does not fly in (e.g. LOCAL_FRD)
            if msg.frame_id == MAV_FRAME_LOCAL_FRD:
                self.frd_samples += 1
            return None
        pos, vel, q, rates = a[0:3], a[3:6], a[6:10], a[10:13]
        if msg.child_frame_id == MAV_FRAME_BODY_FRD:  # velocity in body axes (PX4 <= 1.13)
            vel = rot_from_quat(q) @ vel
        return self._publish(msg.time_usec * 1e-6, pos, vel, q, rates,
                             reset_counter=int(msg.reset_counter))

    def _publish(self, t_s: float, pos_ned: FloatArray, vel_ned: FloatArray, q: FloatArray,
                 rates_frd: FloatArray, reset_counter: int | None = None) -> Estimate | None:
        if self.last is not None and t_s <= self.last.t_s:
            return None  # duplicate or out-of-order sample
        reset = (reset_counter is not None and self._reset_counter is not None
                 and reset_counter != self._reset_counter)
        if reset_counter is not None:
            self._reset_counter = reset_counter
        x = paper_state(pos_ned, vel_ned, q, rates_frd)
        if self.last is not None:  # keep the heading continuous, as the references are
            prev = float(self.last.x[S.PSI])
            x[S.PSI] = prev + float(wrap_pi(x[S.PSI] - prev))
        jump = None
        if reset and self.last is not None:
            prev, dt = self.last.x, t_s - self.last.t_s
            psi_rate = (prev[S.Q] * math.sin(prev[S.PHI]) + prev[S.R] * math.cos(prev[S.PHI])) \
                / math.cos(prev[S.THETA])  # Eq. 6
            jump = (x[S.POS] - (prev[S.POS] + prev[S.VEL] * dt),
                    float(x[S.PSI] - (prev[S.PSI] + psi_rate * dt)))
            self.resets += 1
        self.last = Estimate(t_s, x, q / np.linalg.norm(q), jump)
        return self.last
