"""PX4's multicopter position controller (mc_pos_control, PositionControl and ControlMath), ported.

Owns the local-NED position setpoint as the loop uses it (PositionSetpoint) and the loop itself:
position P -> velocity PID -> acceleration -> tilt-limited thrust vector with the hover
thrust, and bodyzToAttitude for the attitude setpoint. Pure: the flight core calls it at
POSITION_LOOP_HZ with the estimated state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mock_autopilot.gains import FlightGains
from mock_autopilot.inner_loops import Quat, Vec3
from quadmodel import frames


@dataclass(frozen=True, slots=True)
class PositionSetpoint:
    pos: Vec3
    vel: Vec3
    acc: Vec3
    yaw: float
    yawspeed: float
    lim_up: float
    lim_down: float



def _add_if_not_nan(setpoint: float, addition: float) -> float:
    """PX4 ControlMath::addIfNotNan."""
    if math.isfinite(setpoint) and math.isfinite(addition):
        return setpoint + addition
    return addition if not math.isfinite(setpoint) else setpoint


def _constrain_xy(v0: tuple[float, float], v1: tuple[float, float],
                  vmax: float) -> tuple[float, float]:
    """PX4 ControlMath::constrainXY: |v0 + v1| <= vmax, giving v0 priority."""
    sx, sy = v0[0] + v1[0], v0[1] + v1[1]
    n0 = math.hypot(*v0)
    if math.hypot(sx, sy) <= vmax:
        return (sx, sy)
    if n0 >= vmax:
        return (v0[0] / n0 * vmax, v0[1] / n0 * vmax)
    if math.hypot(v1[0] - v0[0], v1[1] - v0[1]) < 0.001:
        return (v0[0] / n0 * vmax, v0[1] / n0 * vmax) if n0 > 0.0 else (0.0, 0.0)
    n1 = math.hypot(*v1)
    if n0 < 0.001:
        return (v1[0] / n1 * vmax, v1[1] / n1 * vmax)
    ux, uy = v1[0] / n1, v1[1] / n1
    m = ux * v0[0] + uy * v0[1]
    c = v0[0] * v0[0] + v0[1] * v0[1] - vmax * vmax
    s = -m + math.sqrt(m * m - c)
    return (v0[0] + ux * s, v0[1] + uy * s)


def _limit_tilt(bz: Vec3, max_angle: float) -> Vec3:
    """PX4 ControlMath::limitTilt about the world z axis (0, 0, 1)."""
    dot = bz[2]
    angle = math.acos(min(1.0, max(-1.0, dot)))
    if angle <= max_angle:
        return bz
    rx, ry = bz[0], bz[1]
    n = math.hypot(rx, ry)
    if n * n < 1e-12:
        rx, ry, n = 1.0, 0.0, 1.0
    s = math.sin(max_angle)
    return (s * rx / n, s * ry / n, math.cos(max_angle))


def body_z_to_attitude(body_z: Vec3, yaw_sp: float) -> Quat:
    """PX4 ControlMath::bodyzToAttitude: attitude with body z along body_z and heading yaw_sp."""
    zx, zy, zz = body_z
    n = math.sqrt(zx * zx + zy * zy + zz * zz)
    if n * n < 1e-12:
        zx, zy, zz, n = 0.0, 0.0, 1.0, 1.0
    zx, zy, zz = zx / n, zy / n, zz / n
    yc = (-math.sin(yaw_sp), math.cos(yaw_sp), 0.0)  # desired yaw direction turned by pi/2
    xx, xy, xz = yc[1] * zz - yc[2] * zy, yc[2] * zx - yc[0] * zz, yc[0] * zy - yc[1] * zx
    if zz < 0.0:
        xx, xy, xz = -xx, -xy, -xz
    if abs(zz) < 1e-6:
        xx, xy, xz = 0.0, 0.0, 1.0
    nx = math.sqrt(xx * xx + xy * xy + xz * xz)
    xx, xy, xz = xx / nx, xy / nx, xz / nx
    yx, yy, yz = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx
    return _quat_from_rot(((xx, yx, zx), (xy, yy, zy), (xz, yz, zz)))


def _quat_from_rot(m: tuple[Vec3, Vec3, Vec3]) -> Quat:
    """frames.quat_from_rot on a row-major 3x3 of floats: Shepperd's method, w >= 0."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = m
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s]
    else:
        diag = (m00, m11, m22)
        i = diag.index(max(diag))  # the first largest, as numpy's argmax
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + m[i][i] - m[j][j] - m[k][k])
        q = [(m[k][j] - m[j][k]) / s, 0.0, 0.0, 0.0]
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j][i] + m[i][j]) / s
        q[1 + k] = (m[k][i] + m[i][k]) / s
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return (w, x, y, z) if w >= 0.0 else (-w, -x, -y, -z)


class PositionControl:
    """PX4 PositionControl (mc_pos_control): local NED setpoint -> thrust vector.

    The thrust vector is normalized (|thr| = collective in [0, 1]) and points where the
    rotors push (up is -z).
    """

    def __init__(self, gains: FlightGains, gravity_m_s2: float) -> None:
        self.g = gravity_m_s2
        self.set_gains(gains)
        self.reset_integral()

    def set_gains(self, g: FlightGains) -> None:
        self.gains = g
        self._kp = (g.mpc_xy_p, g.mpc_xy_p, g.mpc_z_p)
        self._kvp = (g.mpc_xy_vel_p_acc, g.mpc_xy_vel_p_acc, g.mpc_z_vel_p_acc)
        self._kvi = (g.mpc_xy_vel_i_acc, g.mpc_xy_vel_i_acc, g.mpc_z_vel_i_acc)
        self._kvd = (g.mpc_xy_vel_d_acc, g.mpc_xy_vel_d_acc, g.mpc_z_vel_d_acc)

    def reset_integral(self) -> None:
        self.vel_int = [0.0, 0.0, 0.0]

    def velocity_setpoint(self, pos: Vec3, sp: PositionSetpoint) -> Vec3:
        """PositionControl::_positionControl: P on position plus the velocity feed-forward."""
        kx, ky, kz = self._kp
        (px, py, pz), (sx, sy, sz), (fx, fy, fz) = pos, sp.pos, sp.vel
        vx, vy, vz = (sx - px) * kx, (sy - py) * ky, (sz - pz) * kz  # NaN where unset
        wx, wy, wz = _add_if_not_nan(fx, vx), _add_if_not_nan(fy, vy), _add_if_not_nan(fz, vz)
        isfinite = math.isfinite
        if isfinite(wx) and isfinite(wy):
            vx, vy = vx if isfinite(vx) else 0.0, vy if isfinite(vy) else 0.0
            wx, wy = _constrain_xy((vx, vy), (wx - vx, wy - vy), self.gains.mpc_xy_vel_max_m_s)
        if isfinite(wz):
            wz = min(max(wz, -sp.lim_up), sp.lim_down)
        return (wx, wy, wz)

    def thrust(self, vel_sp: Vec3, vel: Vec3, acc: Vec3, acc_ff: Vec3, dt_s: float,
               hover: float, thr_min: float, integrate: bool) -> Vec3:
        """PositionControl::_velocityControl and _accelerationControl."""
        g, gn = self.gains, self.g
        vi = self.vel_int
        vi[2] = min(max(vi[2], -gn), gn)
        isfinite = math.isfinite
        ex, ey, ez = vel_sp[0] - vel[0], vel_sp[1] - vel[1], vel_sp[2] - vel[2]
        (px, py, pz), (dx, dy, dz) = self._kvp, self._kvd
        ax = _add_if_not_nan(acc_ff[0], ex * px + vi[0] - acc[0] * dx)
        ay = _add_if_not_nan(acc_ff[1], ey * py + vi[1] - acc[1] * dy)
        az = _add_if_not_nan(acc_ff[2], ez * pz + vi[2] - acc[2] * dz)
        ax, ay, az = ax if isfinite(ax) else 0.0, ay if isfinite(ay) else 0.0, \
            az if isfinite(az) else 0.0
        # acceleration -> tilt-limited body z and collective thrust (hover thrust makes g)
        bx, by, bz = -ax, -ay, gn
        n = math.sqrt(bx * bx + by * by + bz * bz)
        bx, by, bz = _limit_tilt((bx / n, by / n, bz / n), g.mpc_tiltmax_air_rad)
        coll = az * (hover / gn) - hover
        coll = min(coll / bz, -thr_min)
        tx, ty, tz = bx * coll, by * coll, bz * coll
        # anti-windup in z
        thr_max = g.mpc_thr_max
        if (tz >= -thr_min and ez >= 0.0) or (tz <= -thr_max and ez <= 0.0):
            ez = 0.0
        # vertical first, keeping a horizontal margin
        thr_xy = math.hypot(tx, ty)
        margin = min(thr_xy, g.mpc_thr_xy_marg)
        tz = max(tz, -math.sqrt(thr_max * thr_max - margin * margin))
        xy_left = thr_max * thr_max - tz * tz
        thr_xy_max = math.sqrt(xy_left) if xy_left > 0.0 else 0.0
        if thr_xy > thr_xy_max:
            tx, ty = tx / thr_xy * thr_xy_max, ty / thr_xy * thr_xy_max
        # tracking anti-windup in xy (Rundqwist 1990, as PX4)
        per_thrust = gn / hover
        qx, qy = tx * per_thrust, ty * per_thrust
        lx, ly = (qx, qy) if ax * ax + ay * ay > qx * qx + qy * qy else (ax, ay)
        arw = 2.0 / px if px > 0.0 else 0.0
        ex -= arw * (ax - lx)
        ey -= arw * (ay - ly)
        if integrate:
            ix, iy, iz = self._kvi
            if isfinite(ex):
                vi[0] += ex * ix * dt_s
            if isfinite(ey):
                vi[1] += ey * iy * dt_s
            if isfinite(ez):
                vi[2] += ez * iz * dt_s
        return (tx, ty, tz)



# --- the same controller on N vehicles at once (numpy; a vectorized campaign) -------------------


def _batch_constrain_xy(v0: np.ndarray, v1: np.ndarray, vmax: float) -> np.ndarray:
    """ControlMath::constrainXY per row of (N, 2) arrays."""
    s = v0 + v1
    n0 = np.hypot(v0[:, 0], v0[:, 1])
    n1 = np.hypot(v1[:, 0], v1[:, 1])
    safe0 = np.where(n0 > 0.0, n0, 1.0)[:, None]
    safe1 = np.where(n1 > 0.0, n1, 1.0)[:, None]
    u = v1 / safe1
    m = np.sum(u * v0, axis=1)
    c = np.sum(v0 * v0, axis=1) - vmax * vmax
    root = -m + np.sqrt(np.maximum(m * m - c, 0.0))
    out = v0 + u * root[:, None]  # the general case
    out = np.where((n0 < 0.001)[:, None], v1 / safe1 * vmax, out)
    close = np.hypot(v1[:, 0] - v0[:, 0], v1[:, 1] - v0[:, 1]) < 0.001
    out = np.where(close[:, None], np.where((n0 > 0.0)[:, None], v0 / safe0 * vmax, 0.0), out)
    out = np.where((n0 >= vmax)[:, None], v0 / safe0 * vmax, out)
    return np.where((np.hypot(s[:, 0], s[:, 1]) <= vmax)[:, None], s, out)


def batch_body_z_to_attitude(body_z: np.ndarray, yaw_sp: np.ndarray) -> np.ndarray:
    """bodyzToAttitude per row: (N, 3) body z axes and (N,) headings -> (N, 4) quaternions."""
    n = np.linalg.norm(body_z, axis=1, keepdims=True)
    z = np.where(n ** 2 < 1e-12, np.array([0.0, 0.0, 1.0]), body_z / np.where(n > 0, n, 1.0))
    yc = np.column_stack((-np.sin(yaw_sp), np.cos(yaw_sp), np.zeros(len(z))))
    x = np.cross(yc, z)
    x = np.where((z[:, 2] < 0.0)[:, None], -x, x)
    x = np.where((np.abs(z[:, 2]) < 1e-6)[:, None], np.array([0.0, 0.0, 1.0]), x)
    x = x / np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    rot = np.stack((x, y, z), axis=2)  # columns: body x, y, z in NED
    return frames.quat_from_rot_batch(rot)


class BatchPositionControl:
    """PositionControl for N vehicles whose setpoints set every component (position, velocity,
    acceleration: what a position baseline streams); equal to PositionControl per vehicle."""

    def __init__(self, gains: FlightGains, gravity_m_s2: float, n: int) -> None:
        self.g, self.gains = gravity_m_s2, gains
        self.kp = np.array([gains.mpc_xy_p, gains.mpc_xy_p, gains.mpc_z_p])
        self.kvp = np.array([gains.mpc_xy_vel_p_acc, gains.mpc_xy_vel_p_acc,
                             gains.mpc_z_vel_p_acc])
        self.kvi = np.array([gains.mpc_xy_vel_i_acc, gains.mpc_xy_vel_i_acc,
                             gains.mpc_z_vel_i_acc])
        self.kvd = np.array([gains.mpc_xy_vel_d_acc, gains.mpc_xy_vel_d_acc,
                             gains.mpc_z_vel_d_acc])
        self.vel_int = np.zeros((n, 3))

    def velocity_setpoint(self, pos: np.ndarray, sp_pos: np.ndarray, sp_vel: np.ndarray,
                          lim_up: float, lim_down: float) -> np.ndarray:
        vp = (sp_pos - pos) * self.kp
        vsp = sp_vel + vp
        out = vsp.copy()
        out[:, :2] = _batch_constrain_xy(vp[:, :2], vsp[:, :2] - vp[:, :2],
                                         self.gains.mpc_xy_vel_max_m_s)
        out[:, 2] = np.clip(vsp[:, 2], -lim_up, lim_down)
        return out

    def thrust(self, vel_sp: np.ndarray, vel: np.ndarray, acc: np.ndarray, acc_ff: np.ndarray,
               dt_s: float, hover: float, thr_min: float, integrate: bool) -> np.ndarray:
        g, gn = self.gains, self.g
        vi = self.vel_int
        vi[:, 2] = np.clip(vi[:, 2], -gn, gn)
        err = vel_sp - vel
        acc_sp = acc_ff + err * self.kvp + vi - acc * self.kvd
        bz = np.column_stack((-acc_sp[:, 0], -acc_sp[:, 1], np.full(len(acc_sp), gn)))
        bz = bz / np.linalg.norm(bz, axis=1, keepdims=True)
        angle = np.arccos(np.clip(bz[:, 2], -1.0, 1.0))
        tilt = g.mpc_tiltmax_air_rad
        nxy = np.hypot(bz[:, 0], bz[:, 1])
        tiny = nxy ** 2 < 1e-12
        rx = np.where(tiny, 1.0, bz[:, 0]) / np.where(tiny, 1.0, nxy)
        ry = np.where(tiny, 0.0, bz[:, 1]) / np.where(tiny, 1.0, nxy)
        limited = np.column_stack((math.sin(tilt) * rx, math.sin(tilt) * ry,
                                   np.full(len(bz), math.cos(tilt))))
        bz = np.where((angle > tilt)[:, None], limited, bz)
        coll = acc_sp[:, 2] * (hover / gn) - hover
        coll = np.minimum(coll / bz[:, 2], -thr_min)
        thr = bz * coll[:, None]
        thr_max = g.mpc_thr_max
        stop = ((thr[:, 2] >= -thr_min) & (err[:, 2] >= 0.0)) | \
            ((thr[:, 2] <= -thr_max) & (err[:, 2] <= 0.0))
        err[:, 2] = np.where(stop, 0.0, err[:, 2])
        thr_xy = np.hypot(thr[:, 0], thr[:, 1])
        margin = np.minimum(thr_xy, g.mpc_thr_xy_marg)
        thr[:, 2] = np.maximum(thr[:, 2], -np.sqrt(thr_max * thr_max - margin * margin))
        xy_left = thr_max * thr_max - thr[:, 2] ** 2
        thr_xy_max = np.sqrt(np.maximum(xy_left, 0.0))
        scale = np.where(thr_xy > thr_xy_max, thr_xy_max / np.where(thr_xy > 0, thr_xy, 1.0),
                         1.0)
        thr[:, :2] *= scale[:, None]
        per_thrust = np.reshape(gn / np.asarray(hover, dtype=float), (-1, 1))  # hover: (N,) or 1
        p = thr[:, :2] * per_thrust
        a = acc_sp[:, :2]
        bigger = np.sum(a * a, axis=1) > np.sum(p * p, axis=1)
        lim = np.where(bigger[:, None], p, a)
        arw = 2.0 / self.kvp[0] if self.kvp[0] > 0.0 else 0.0
        err[:, :2] -= arw * (a - lim)
        if integrate:
            vi += err * self.kvi * dt_s
        return thr
