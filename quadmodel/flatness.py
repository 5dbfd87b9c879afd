"""Differential flatness of the paper's model: reference state and thrust from a flat output.

Beyond the paper (its stated future work): given position, velocity, acceleration and jerk in
ENU and the heading psi with its rate, Eqs. 1-3 give the collective thrust u1 and the roll and
pitch that realise the acceleration (drag included), and Eqs. 4-6 invert to body rates. Writing
h = Rz(-psi) (a + Kt v / m + g e_z):  u1 = |h|, theta = atan2(h_x, h_z), phi = -asin(h_y / |h|).

The map is written once (_flat_map) on either plain floats (reference_point, the per-control-step
path) or arrays (reference_state, for one time or N at once).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from quadmodel import state as S
from quadmodel.params import VehicleParams

FloatArray = NDArray[np.float64]


def _flat_map(a: tuple[Any, Any, Any], a_dot: tuple[Any, Any, Any], psi: Any, psi_dot: Any,
              fn: ModuleType) -> tuple[Any, ...]:
    """(u1, phi, theta, p, q, r) from the drag-corrected acceleration a (gravity included) and
    its rate a_dot, per axis, and the heading with its rate; ``fn`` is math (floats) or numpy
    (arrays), whose sin, cos, sqrt and arctan2 / atan2 it uses."""
    ax, ay, az = a
    jx, jy, jz = a_dot
    atan2 = fn.atan2 if fn is math else fn.arctan2
    sp, cp = fn.sin(psi), fn.cos(psi)
    # h = Rz(-psi) a_total, components in the heading frame; h_y = -u1 sin(phi).
    hx = cp * ax + sp * ay
    hy = -sp * ax + cp * ay
    hz = az
    hx_dot = cp * jx + sp * jy + psi_dot * hy
    hy_dot = -sp * jx + cp * jy - psi_dot * hx
    hz_dot = jz
    u1 = fn.sqrt(hx * hx + hy * hy + hz * hz)
    rho2 = hx * hx + hz * hz
    rho = fn.sqrt(rho2)
    theta = atan2(hx, hz)
    phi = atan2(-hy, rho)
    theta_dot = (hx_dot * hz - hx * hz_dot) / rho2
    rho_dot = (hx * hx_dot + hz * hz_dot) / rho
    phi_dot = (-hy_dot * rho + hy * rho_dot) / (rho2 + hy * hy)
    # Invert Eqs. 4-6 for body rates.
    sf, cf = fn.sin(phi), fn.cos(phi)
    st, ct = fn.sin(theta), fn.cos(theta)
    p = phi_dot - psi_dot * st
    q = theta_dot * cf + psi_dot * sf * ct
    r = psi_dot * cf * ct - theta_dot * sf
    return u1, phi, theta, p, q, r


def reference_point(pos_enu_m: Sequence[float], vel_enu_m_s: Sequence[float],
                    acc_enu_m_s2: Sequence[float], jerk_enu_m_s3: Sequence[float],
                    yaw_rad: float, yaw_rate_rad_s: float, params: VehicleParams
                    ) -> tuple[tuple[float, ...], float]:
    """reference_state() at one time on plain floats: x_ref as a 12-tuple and u1_ref [m/s^2]."""
    px, py, pz = pos_enu_m
    vx, vy, vz = vel_enu_m_s
    ax, ay, az = acc_enu_m_s2
    jx, jy, jz = jerk_enu_m_s3
    m = params.mass_kg
    ktx, kty, ktz = params.trans_drag_n_s_m
    kx, ky, kz = ktx / m, kty / m, ktz / m
    u1, phi, theta, p, q, r = _flat_map(
        (ax + kx * vx, ay + ky * vy, (az + kz * vz) + params.gravity_m_s2),
        (jx + kx * ax, jy + ky * ay, jz + kz * az), yaw_rad, yaw_rate_rad_s, math)
    return (px, py, pz, vx, vy, vz, phi, theta, yaw_rad, p, q, r), u1


def reference_state(pos_enu_m: ArrayLike, vel_enu_m_s: ArrayLike, acc_enu_m_s2: ArrayLike,
                    jerk_enu_m_s3: ArrayLike, yaw_rad: ArrayLike, yaw_rate_rad_s: ArrayLike,
                    params: VehicleParams) -> tuple[FloatArray, FloatArray]:
    """Full reference state x_ref (12,) or (N, 12) and thrust u1_ref () or (N,) [m/s^2].

    Vectors are (3,) or (N, 3); headings () or (N,). Body-angular accelerations (which need
    snap) are not part of the flat map here: their feedforward is zero.
    """
    pos = np.asarray(pos_enu_m, dtype=float)
    vel = np.asarray(vel_enu_m_s, dtype=float)
    acc = np.asarray(acc_enu_m_s2, dtype=float)
    jerk = np.asarray(jerk_enu_m_s3, dtype=float)
    psi = np.asarray(yaw_rad, dtype=float)
    psi_dot = np.asarray(yaw_rate_rad_s, dtype=float)
    kt_m = np.asarray(params.trans_drag_n_s_m) / params.mass_kg
    a = acc + kt_m * vel
    a_dot = jerk + kt_m * acc
    u1, phi, theta, p, q, r = _flat_map(
        (a[..., 0], a[..., 1], a[..., 2] + params.gravity_m_s2),
        (a_dot[..., 0], a_dot[..., 1], a_dot[..., 2]), psi, psi_dot, np)
    x_ref = np.zeros(np.shape(psi) + (S.N_STATES,))
    x_ref[..., S.POS] = pos
    x_ref[..., S.VEL] = vel
    x_ref[..., S.PHI], x_ref[..., S.THETA], x_ref[..., S.PSI] = phi, theta, psi
    x_ref[..., S.P], x_ref[..., S.Q], x_ref[..., S.R] = p, q, r
    return x_ref, u1
