"""The paper's nonlinear 6-DOF model (Eqs. 1-9) and its input map f(x, u) (Eq. 14).

Written once (model_rates, on plain floats) and used by the in-process simulation, the mock
autopilot's plant (through integrate.rk4_step_rigid) and, through finite differences in the
tests, to check the analytic linearization.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from quadmodel.mixer import Mixer
from quadmodel.params import NO_AERO, AeroParams, VehicleParams

FloatArray = NDArray[np.float64]


RatesFn = Callable[..., tuple[float, ...]]


def model_rates(params: VehicleParams, force_ext_enu_n: Sequence[float] = (0.0, 0.0, 0.0),
                wind_enu_m_s: Sequence[float] = (0.0, 0.0, 0.0),
                aero: AeroParams = NO_AERO, *, batch: bool = False) -> RatesFn:
    """Eqs. 1-9 on plain floats, for one vehicle and disturbance: the one copy of the equations.

    Returns ``rates(vx, vy, vz, phi, theta, psi, p, q, r, u) -> (vx', vy', vz', phi', theta',
    psi', p', q', r')`` with ``u = (u1, u2, u3, u4, w_r)``; the position derivative is the
    velocity. Floats and closures keep one evaluation near a microsecond (numpy's per-call
    overhead on 12-element arrays would dominate).

    ``wind_enu_m_s`` is read at every call: pass a list and change its items in place for a
    wind that varies (turbulence, gusts). ``aero`` adds, beyond the paper, linear drag per body
    axis on the air-relative velocity, F = -R diag(d) R^T (v - wind) (Faessler et al. 2018), and
    body angular damping added to Kr; with the default (none) the equations are the paper's.

    ``batch=True`` evaluates the same equations on numpy arrays: N vehicles at once, each
    parameter (of ``params``, ``aero``, the force and the wind) a number or an (N,) array, the
    states and inputs (N,) arrays (a vectorized campaign; integrate.rk4_step_rigid takes them
    as they are).
    """
    num: Callable[[Any], Any] = (lambda v: np.asarray(v, dtype=float)) if batch else float
    m = num(params.mass_kg)
    g = num(params.gravity_m_s2)
    ktx, kty, ktz = (num(k) for k in params.trans_drag_n_s_m)
    krx, kry, krz = (num(k) for k in params.rot_drag_n_m_s)
    ix, iy, iz = (num(i) for i in params.inertia_kg_m2)
    ir = num(params.rotor_inertia_kg_m2)
    fx, fy, fz = (num(v) for v in force_ext_enu_n)
    wind = wind_enu_m_s if isinstance(wind_enu_m_s, list) else [num(v) for v in wind_enu_m_s]
    dbx, dby, dbz = (num(k) for k in aero.rotor_drag_n_s_m)
    body_drag = bool(np.any(np.asarray(dbx) > 0.0) or np.any(np.asarray(dby) > 0.0)
                     or np.any(np.asarray(dbz) > 0.0))
    krx, kry, krz = (k + num(a) for k, a in zip((krx, kry, krz), aero.angular_damping_n_m_s))
    sin, cos = (np.sin, np.cos) if batch else (math.sin, math.cos)
    # constant terms, computed once (the same values each evaluation would compute)
    nkrx, nkry, nkrz = -krx, -kry, -krz
    iyz, izx, ixy = iy - iz, iz - ix, ix - iy
    no_force = not (np.any(np.asarray(fx) != 0.0) or np.any(np.asarray(fy) != 0.0)
                    or np.any(np.asarray(fz) != 0.0))

    def rates(vx: float, vy: float, vz: float, phi: float, theta: float, psi: float,
              p: float, q: float, r: float, u: Sequence[float]) -> tuple[float, ...]:
        u1, u2, u3, u4, wr = u
        ir_wr = ir * wr
        sf, cf = sin(phi), cos(phi)
        st, ct = sin(theta), cos(theta)
        sp, cp = sin(psi), cos(psi)
        tt = st / ct
        wx, wy, wz = wind
        ax, ay, az = vx - wx, vy - wy, vz - wz  # air-relative velocity
        ex, ey, ez = fx, fy, fz
        if body_drag:  # R = R_enu_flu(phi, theta, psi), ZYX; drag = -R diag(d) R^T v_air
            r00, r01, r02 = cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf
            r10, r11, r12 = sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf
            r20, r21, r22 = -st, ct * sf, ct * cf
            bx = -dbx * (r00 * ax + r10 * ay + r20 * az)
            by = -dby * (r01 * ax + r11 * ay + r21 * az)
            bz = -dbz * (r02 * ax + r12 * ay + r22 * az)
            if no_force:  # 0 + a is a: the same sums without adding the zero force
                ex = r00 * bx + r01 * by + r02 * bz
                ey = r10 * bx + r11 * by + r12 * bz
                ez = r20 * bx + r21 * by + r22 * bz
            else:
                ex = ex + r00 * bx + r01 * by + r02 * bz  # not +=: a 0-d array must broadcast
                ey = ey + r10 * bx + r11 * by + r12 * bz
                ez = ez + r20 * bx + r21 * by + r22 * bz
        return (
            u1 * (sf * sp + cf * st * cp) - (ktx * ax - ex) / m,   # Eq. 1
            -u1 * (sf * cp - cf * st * sp) - (kty * ay - ey) / m,  # Eq. 2
            u1 * ct * cf - g - (ktz * az - ez) / m,  # Eq. 3
            p + r * cf * tt + q * sf * tt,  # Eq. 4
            q * cf - r * sf,  # Eq. 5
            (r * cf + q * sf) / ct,  # Eq. 6
            u2 + (nkrx * p + iyz * q * r - ir_wr * q) / ix,  # Eq. 7
            u3 + (nkry * q + izx * p * r + ir_wr * p) / iy,  # Eq. 8
            u4 + (nkrz * r + ixy * p * q) / iz,  # Eq. 9
        )

    return rates


def derivative(x: FloatArray, u: ArrayLike, rotor_speed_net_rad_s: float,
               params: VehicleParams, force_ext_enu_n: ArrayLike = (0.0, 0.0, 0.0),
               wind_enu_m_s: ArrayLike = (0.0, 0.0, 0.0)) -> FloatArray:
    """State derivative of Eqs. 1-9 (evaluated by model_rates).

    Args:
        x: the 12-state vector of Eq. 15 (quadmodel.state).
        u: (u1..u4) of Eqs. 10-13 as achieved by the rotors.
        rotor_speed_net_rad_s: w_r = w1 - w2 + w3 - w4 for the gyroscopic term (Eqs. 7-8).
        params: vehicle parameters.
        force_ext_enu_n: an external force on the body (disturbance), ENU [N].
        wind_enu_m_s: air velocity; the drag of Eqs. 1-3 acts on the airspeed v - wind.
    """
    _, _, _, vx, vy, vz, phi, theta, psi, p, q, r = (float(v) for v in x)
    u1, u2, u3, u4 = (float(v) for v in u)
    rates = model_rates(params, np.asarray(force_ext_enu_n, dtype=float).tolist(),
                        np.asarray(wind_enu_m_s, dtype=float).tolist())
    d = rates(vx, vy, vz, phi, theta, psi, p, q, r,
              (u1, u2, u3, u4, float(rotor_speed_net_rad_s)))
    return np.array((vx, vy, vz) + d)


def f(x: FloatArray, u: ArrayLike, params: VehicleParams,
      mixer: Mixer | None = None) -> FloatArray:
    """x' = f(x, u) of Eq. 14, with w_r from the rotor speeds that realise u (no saturation)."""
    mixer = mixer or Mixer(params)
    forces = mixer.forces_from_u(u)
    if np.any(forces < 0.0):
        raise ValueError(f"u = {np.asarray(u).tolist()} needs negative rotor forces")
    return derivative(x, u, mixer.rotor_speed_net(forces), params)


def hover_state(pos_enu_m: ArrayLike = (0.0, 0.0, 0.0), psi_rad: float = 0.0) -> FloatArray:
    """The trim state x_ss of Eq. 18 (with all 12 entries): at rest at a position and heading."""
    x = np.zeros(12)
    x[0:3] = np.asarray(pos_enu_m, dtype=float)
    x[8] = psi_rad
    return x


def hover_input(params: VehicleParams) -> FloatArray:
    """The trim input u_ss = (g, 0, 0, 0) of Eq. 19."""
    return np.array([params.gravity_m_s2, 0.0, 0.0, 0.0])
