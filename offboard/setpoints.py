"""From the controller's u to PX4's SET_ATTITUDE_TARGET, and from a reference sample to PX4's
SET_POSITION_TARGET_LOCAL_NED (the baseline: PX4's own position controller flies it), never with
a non-finite value.

``attitude`` design model: u = (u1, phi_sp, theta_sp, psi_sp) -> quaternion FRD -> NED (w first)
and thrust; body rates ignored (type_mask 7, as MAVSDK's set_attitude), because the design model
has no rate feed-forward (its trim input carries it). ``rates`` model: u = (u1, p_sp, q_sp,
r_sp) in FLU -> FRD body rates and thrust, attitude ignored (type_mask 128).
Thrust: thrust_norm = hover_thrust * u1 / g (PX4 MPC_THR_HOVER semantics), clipped to [0, 1]; the
z integrator absorbs a wrong hover-thrust value.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from quadmodel.frames import (enu_to_ned, quat_ned_frd_from_euler_enu_tuple, tilt_at_heading,
                              wrap_pi, yaw_enu_to_ned)

FloatArray = NDArray[np.float64]
MASK_IGNORE_RATES = 1 | 2 | 4
MASK_IGNORE_ATTITUDE = 128


@dataclass(frozen=True, slots=True)
class AttitudeSetpoint:
    """A SET_ATTITUDE_TARGET payload in PX4 frames, as plain floats."""

    type_mask: int
    q_ned_frd: tuple[float, float, float, float]  #: (w, x, y, z); identity when ignored
    rates_frd_rad_s: tuple[float, float, float]  #: zeros when ignored
    thrust_norm: float


_NO_RATES = (0.0, 0.0, 0.0)
_IDENTITY = (1.0, 0.0, 0.0, 0.0)


def setpoint_limits(u: Sequence[float], kind: str, gravity_m_s2: float, hover_thrust: float,
                    max_tilt_rad: float) -> tuple[list[float], bool]:
    """What a setpoint can carry: u1 within what thrust_norm in [0, 1] asks for; the tilt
    within max_tilt (attitude), the body rates within 3 rad/s (rates). Returns (u, clipped?)."""
    u1, u2, u3, u4 = (float(v) for v in u)
    lim = [min(max(u1, 0.0), gravity_m_s2 / hover_thrust), u2, u3, u4]
    if kind == "rates":
        lim[1:4] = (min(max(v, -3.0), 3.0) for v in (u2, u3, u4))
    else:
        lim[1], lim[2] = (min(max(u2, -max_tilt_rad), max_tilt_rad),
                          min(max(u3, -max_tilt_rad), max_tilt_rad))
    # elementwise != (a list comparison would call NaN equal to itself)
    return lim, lim[0] != u1 or lim[1] != u2 or lim[2] != u3 or lim[3] != u4


def thrust_norm(u1_m_s2: float, hover_thrust: float, gravity_m_s2: float) -> float:
    """Collective command in [0, 1] for a specific thrust u1 (Eq. 10)."""
    return min(max(hover_thrust * u1_m_s2 / gravity_m_s2, 0.0), 1.0)


def make_setpoint(kind: str, u: Sequence[float], hover_thrust: float,
                  gravity_m_s2: float, heading_rad: float | None = None) -> AttitudeSetpoint:
    """The setpoint for the design model ``kind`` ('attitude' or 'rates'); raises on NaN.

    ``heading_rad``: the vehicle's heading psi, to which the design model's roll and pitch
    refer (its position dynamics tilt the thrust about the heading the vehicle has). The
    quaternion then carries that thrust direction with the heading setpoint u4: PX4 aligns the
    thrust axis first and turns to the heading after (reduced attitude), so a heading setpoint
    ahead of the vehicle (the trim's r / ka lead while turning) does not also turn the thrust.
    None: (u2, u3, u4) as plain ZYX Euler angles. Plain floats throughout (the per-step path)."""
    u1, u2, u3, u4 = (float(v) for v in u)
    if not (math.isfinite(u1) and math.isfinite(u2) and math.isfinite(u3)
            and math.isfinite(u4)):
        raise ValueError(f"non-finite control {[u1, u2, u3, u4]}: no setpoint made")
    thrust = thrust_norm(u1, hover_thrust, gravity_m_s2)
    if kind == "attitude":
        phi, theta = u2, u3
        if heading_rad is not None:
            phi, theta = tilt_at_heading(phi, theta, float(heading_rad), u4)
        return AttitudeSetpoint(MASK_IGNORE_RATES, quat_ned_frd_from_euler_enu_tuple(phi, theta, u4),
                                _NO_RATES, thrust)
    if kind == "rates":  # FLU -> FRD
        return AttitudeSetpoint(MASK_IGNORE_ATTITUDE, _IDENTITY, (u2, -u3, -u4), thrust)
    raise ValueError(f"setpoint kind must be 'attitude' or 'rates', got {kind!r}")


def hold_setpoint(q_ned_frd: Sequence[float], hover_thrust: float, thrust_scale: float = 1.0
                  ) -> AttitudeSetpoint:
    """Hold an attitude (the current one before takeoff) at a fraction of hover thrust."""
    w, x, y, z = (float(v) for v in q_ned_frd)
    return AttitudeSetpoint(MASK_IGNORE_RATES, (w, x, y, z), _NO_RATES,
                            min(max(hover_thrust * thrust_scale, 0.0), 1.0))


@dataclass(frozen=True, slots=True)
class PositionSetpoint:
    """A SET_POSITION_TARGET_LOCAL_NED payload (frame LOCAL_NED): position, velocity,
    acceleration feed-forward, yaw and yaw rate, all used (type_mask 0), as MAVSDK offboard
    users send them."""

    pos_ned_m: FloatArray
    vel_ned_m_s: FloatArray
    acc_ned_m_s2: FloatArray
    yaw_rad: float  #: NED heading (0 north, clockwise)
    yaw_rate_rad_s: float  #: about NED down

    type_mask = 0

    @property
    def values(self) -> list[float]:
        return [*map(float, self.pos_ned_m), *map(float, self.vel_ned_m_s),
                *map(float, self.acc_ned_m_s2), float(self.yaw_rad), float(self.yaw_rate_rad_s)]


def position_setpoint(pos_enu_m: FloatArray, vel_enu_m_s: FloatArray, acc_enu_m_s2: FloatArray,
                      yaw_enu_rad: float, yaw_rate_enu_rad_s: float) -> PositionSetpoint:
    """One reference sample (ENU, heading from east anticlockwise) in PX4's NED terms; raises
    on a non-finite value."""
    sp = PositionSetpoint(enu_to_ned(pos_enu_m), enu_to_ned(vel_enu_m_s), enu_to_ned(acc_enu_m_s2),
                          float(wrap_pi(yaw_enu_to_ned(yaw_enu_rad))),
                          -float(yaw_rate_enu_rad_s))
    if not all(math.isfinite(v) for v in sp.values):
        raise ValueError(f"non-finite position setpoint {sp.values}: not sent")
    return sp
