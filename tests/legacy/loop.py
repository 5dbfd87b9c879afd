"""The offboard loop's conversions as they were on numpy arrays (frozen; see __init__)."""

from __future__ import annotations

import bisect
import math

import numpy as np

from offboard.design import heading_rotation
from quadmodel import state as S
from quadmodel.dynamics import hover_state
from quadmodel.frames import _ENU_NED, _FLU_FRD, rot_from_quat, tilt_at_heading, wrap_pi


def euler_from_rot(rot):  # type: ignore[no-untyped-def]
    theta = -math.asin(max(-1.0, min(1.0, float(rot[2, 0]))))
    return math.atan2(float(rot[2, 1]), float(rot[2, 2])), theta, math.atan2(float(rot[1, 0]),
                                                                              float(rot[0, 0]))


def euler_enu_from_quat_ned_frd(q):  # type: ignore[no-untyped-def]
    return euler_from_rot(_ENU_NED @ rot_from_quat(q) @ _FLU_FRD)


def rot_enu_from_flu(phi, theta, psi):  # type: ignore[no-untyped-def]
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return np.array([[ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp],
                     [ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp],
                     [-st, sf * ct, cf * ct]])


def quat_from_rot(rot):  # type: ignore[no-untyped-def]
    m = np.asarray(rot, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s,
                      (m[1, 0] - m[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = np.empty(4)
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0.0 else -q


def quat_ned_frd_from_euler_enu(phi, theta, psi):  # type: ignore[no-untyped-def]
    return quat_from_rot(_ENU_NED @ rot_enu_from_flu(phi, theta, psi) @ _FLU_FRD)


def paper_state(pos_ned, vel_ned, q, rates_frd):  # type: ignore[no-untyped-def]
    x = np.empty(12)
    x[S.POS] = np.asarray(pos_ned, dtype=float) @ _ENU_NED.T
    x[S.VEL] = np.asarray(vel_ned, dtype=float) @ _ENU_NED.T
    x[S.EULER] = euler_enu_from_quat_ned_frd(q)
    x[S.RATES] = np.asarray(rates_frd, dtype=float) @ _FLU_FRD.T
    return x


def odometry_state(msg, prev_psi):  # type: ignore[no-untyped-def]
    """The old tracker's x and q for one ODOMETRY (heading continued from prev_psi)."""
    a = np.array([msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, *msg.q, msg.rollspeed,
                  msg.pitchspeed, msg.yawspeed], dtype=float)
    pos, vel, q, rates = a[0:3], a[3:6], a[6:10], a[10:13]
    if msg.child_frame_id == 12:
        vel = rot_from_quat(q) @ vel
    x = paper_state(pos, vel, q, rates)
    if prev_psi is not None:
        x[S.PSI] = prev_psi + float(wrap_pi(x[S.PSI] - prev_psi))
    return x, q / np.linalg.norm(q)


def setpoint_limits(u, kind, g, hover, max_tilt):  # type: ignore[no-untyped-def]
    lim = np.array(u, dtype=float)
    lim[0] = min(max(lim[0], 0.0), g / hover)
    if kind == "rates":
        lim[1:4] = np.clip(lim[1:4], -3.0, 3.0)
    else:
        lim[1:3] = np.clip(lim[1:3], -max_tilt, max_tilt)
    return lim, bool(np.any(lim != u))


def make_setpoint(kind, u, hover, g, heading_rad=None):  # type: ignore[no-untyped-def]
    """(type_mask, q, rates, thrust)."""
    thrust = float(np.clip(hover * float(u[0]) / g, 0.0, 1.0))
    if kind == "attitude":
        phi, theta = float(u[1]), float(u[2])
        if heading_rad is not None:
            phi, theta = tilt_at_heading(phi, theta, float(heading_rad), float(u[3]))
        return 7, quat_ned_frd_from_euler_enu(phi, theta, float(u[3])), np.zeros(3), thrust
    return 128, np.array([1.0, 0, 0, 0]), np.asarray(u[1:4], dtype=float) @ _FLU_FRD.T, thrust


def predict(p, x, t_s, delay_s):  # type: ignore[no-untyped-def]
    """DelayPredictor.predict as it was (p: a DelayPredictor, for its history and matrices)."""
    delay = min(max(delay_s, 0.0), 0.5)
    steps = int(delay / 0.005 + 0.5)
    if steps == 0 or not p._sent:
        return np.array(x, dtype=float)
    psi = float(x[S.PSI])
    h = 0.005
    delay = steps * h
    p._discretize(psi)
    model = p.design.model
    hover = hover_state(x[S.POS], psi)
    u_hover = model.trim_input(hover, model.vehicle.gravity_m_s2)
    dx = np.array(x, dtype=float) - hover
    rot = heading_rotation(psi, 12) if p._rotation_exact else None
    if rot is not None:
        dx = rot @ dx
    sent, times = p._sent, p._times
    n = len(sent)
    k = max(bisect.bisect_right(times, t_s - delay + 1e-9) - 1, 0)
    du = None
    for i in range(steps):
        tau = t_s + i * h - delay + 1e-9
        if du is None or (k + 1 < n and times[k + 1] <= tau):
            while k + 1 < n and times[k + 1] <= tau:
                k += 1
            du = sent[k][1] - u_hover
            if model.kind == "attitude":
                du[3] = math.remainder(float(du[3]), math.tau)
        dx = p._ad @ dx + p._bd @ du
    if rot is not None:
        dx = rot.T @ dx
    return hover + dx
