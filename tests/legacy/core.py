"""The pure core as it was on numpy arrays (frozen; see __init__): the LQI step and reference,
the continuous gain K(0) T(psi), the mixer's allocation (Eqs. 10-13), the flat reference state
and the design model's trim input."""

from __future__ import annotations

import math

import numpy as np

from quadmodel import state as S
from quadmodel.dynamics import hover_state
from quadmodel.frames import wrap_2pi, wrap_pi


def reference_state(pos_enu_m, vel_enu_m_s, acc_enu_m_s2, jerk_enu_m_s3, yaw_rad,  # type: ignore[no-untyped-def]
                    yaw_rate_rad_s, params):
    pos = np.asarray(pos_enu_m, dtype=float)
    vel = np.asarray(vel_enu_m_s, dtype=float)
    acc = np.asarray(acc_enu_m_s2, dtype=float)
    jerk = np.asarray(jerk_enu_m_s3, dtype=float)
    psi = np.asarray(yaw_rad, dtype=float)
    psi_dot = np.asarray(yaw_rate_rad_s, dtype=float)
    kt_m = np.asarray(params.trans_drag_n_s_m) / params.mass_kg
    a = acc + kt_m * vel
    a_dot = jerk + kt_m * acc
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2] + params.gravity_m_s2
    jx, jy, jz = a_dot[..., 0], a_dot[..., 1], a_dot[..., 2]
    sp, cp = np.sin(psi), np.cos(psi)
    hx = cp * ax + sp * ay
    hy = -sp * ax + cp * ay
    hz = az
    hx_dot = cp * jx + sp * jy + psi_dot * hy
    hy_dot = -sp * jx + cp * jy - psi_dot * hx
    hz_dot = jz
    u1 = np.sqrt(hx**2 + hy**2 + hz**2)
    rho2 = hx**2 + hz**2
    rho = np.sqrt(rho2)
    theta = np.arctan2(hx, hz)
    phi = np.arctan2(-hy, rho)
    theta_dot = (hx_dot * hz - hx * hz_dot) / rho2
    rho_dot = (hx * hx_dot + hz * hz_dot) / rho
    phi_dot = (-hy_dot * rho + hy * rho_dot) / (rho2 + hy**2)
    sf, cf = np.sin(phi), np.cos(phi)
    st, ct = np.sin(theta), np.cos(theta)
    p = phi_dot - psi_dot * st
    q = theta_dot * cf + psi_dot * sf * ct
    r = psi_dot * cf * ct - theta_dot * sf
    x_ref = np.zeros(np.shape(psi) + (S.N_STATES,))
    x_ref[..., S.POS] = pos
    x_ref[..., S.VEL] = vel
    x_ref[..., S.PHI], x_ref[..., S.THETA], x_ref[..., S.PSI] = phi, theta, psi
    x_ref[..., S.P], x_ref[..., S.Q], x_ref[..., S.R] = p, q, r
    return x_ref, u1


def trim_input(model, x_ref, u1_ref):  # type: ignore[no-untyped-def]
    u = np.zeros(4)
    u[0] = u1_ref
    if model.kind == "attitude":
        ka = np.asarray(model.inner_loop.attitude_p_1_s)
        u[1:] = x_ref[S.EULER] + x_ref[S.RATES] / ka
    elif model.kind == "rates":
        u[1:] = x_ref[S.RATES]
    return u


def rotation_gain(k0, psi_rad):  # type: ignore[no-untyped-def]
    """RotationSchedule.gain: rotate three column pairs of K(0)."""
    pairs = [(S.X, S.Y), (S.VX, S.VY)] + ([(12, 13)] if k0.shape[1] == 16 else [])
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    k = k0.copy()
    for i, j in pairs:
        ki, kj = k0[:, i], k0[:, j]
        k[:, i] = c * ki - s * kj
        k[:, j] = s * ki + c * kj
    return k


def discrete_sector(psi_rad):  # type: ignore[no-untyped-def]
    return int(float(wrap_2pi(psi_rad)) // (2.0 * math.pi / 12)) % 12


def _max_scale(a, b, upper):  # type: ignore[no-untyped-def]
    room = np.where(b > 0.0, upper - a, a)
    moves = np.abs(b) > 1e-12
    if not np.any(moves):
        return 1.0
    return float(np.clip((room[moves] / np.abs(b[moves])).min(), 0.0, 1.0))


def allocate(mixer, u):  # type: ignore[no-untyped-def]
    """Mixer.allocate: (forces, u_achieved, saturated)."""
    u = np.asarray(u, dtype=float)
    raw = mixer.inverse @ u
    fmax = mixer.force_max_n
    if np.all(raw >= 0.0) and np.all(raw <= fmax):
        return raw, u, False
    f_rp = mixer.inverse[:, 1:3] @ u[1:3]
    f_yaw = mixer.inverse[:, 3] * u[3]
    span_rp = float(f_rp.max() - f_rp.min())
    if span_rp > fmax:
        diff = f_rp * (fmax / span_rp)
        collective = float(np.clip(mixer.inverse[0, 0] * u[0], -diff.min(), fmax - diff.max()))
        forces = np.clip(collective + diff, 0.0, fmax)
    else:
        collective = float(np.clip(mixer.inverse[0, 0] * u[0], -f_rp.min(), fmax - f_rp.max()))
        base = collective + f_rp
        forces = np.clip(base + _max_scale(base, f_yaw, fmax) * f_yaw, 0.0, fmax)
    return forces, mixer.matrix @ forces, True


def mixer_limiter(mixer):  # type: ignore[no-untyped-def]
    def limit(u):  # type: ignore[no-untyped-def]
        _, u_achieved, saturated = allocate(mixer, u)
        return u_achieved, saturated
    return limit


class LqiController:
    """LqiController.update/reference on numpy arrays; ``gain(psi)`` is the schedule's K(psi)."""

    def __init__(self, design, gain, limiter, *, feedforward=False,  # type: ignore[no-untyped-def]
                 schedule_on="state"):
        self.design, self.gain, self.limiter = design, gain, limiter
        self.feedforward, self.schedule_on = feedforward, schedule_on
        self.sigma = np.zeros(4)
        self._t_last = None

    def reset(self):  # type: ignore[no-untyped-def]
        self.sigma = np.zeros(4)
        self._t_last = None

    def reference(self, ref):  # type: ignore[no-untyped-def]
        vehicle = self.design.model.vehicle
        if self.feedforward:
            x_ref, u1 = reference_state(ref.pos_enu_m, ref.vel_enu_m_s, ref.acc_enu_m_s2,
                                        ref.jerk_enu_m_s3, ref.yaw_rad, ref.yaw_rate_rad_s,
                                        vehicle)
            u1_ref = float(u1)
        else:
            x_ref = hover_state(ref.pos_enu_m, float(ref.yaw_rad))
            u1_ref = vehicle.gravity_m_s2
        return x_ref, trim_input(self.design.model, x_ref, u1_ref)

    def update(self, t_s, x, ref):  # type: ignore[no-untyped-def]
        if not np.all(np.isfinite(x)):
            raise ValueError(f"state must be finite, got {np.asarray(x).tolist()}")
        x_ref, u_ss = self.reference(ref)
        dx = x - x_ref
        dx[S.PSI] = float(wrap_pi(dx[S.PSI]))
        psi_sched = float(x[S.PSI] if self.schedule_on == "state" else x_ref[S.PSI])
        k = self.gain(psi_sched)
        u = u_ss - k[:, :S.N_STATES] @ dx
        if self.design.integral:
            u -= k[:, S.N_STATES:] @ self.sigma
        u_lim, saturated = self.limiter(u)
        if self.design.integral and self._t_last is not None and not saturated:
            dt = t_s - self._t_last
            if dt > 0.0 and math.isfinite(dt):
                self.sigma = self.sigma + dt * dx[list(S.TRACKED)]
        self._t_last = t_s
        return u_lim, u, saturated, x_ref, self.sigma.copy(), psi_sched
