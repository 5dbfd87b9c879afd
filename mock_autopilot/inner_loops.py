"""PX4's multicopter attitude and rate controllers, on plain floats. Pure.

Ports of PX4 ``AttitudeControl::update`` (mc_att_control: quaternion-error P with the tilt
prioritised over yaw by MC_YAW_WEIGHT, yaw-rate feed-forward about the earth z axis, rate
limits MC_*RATE_MAX) and ``RateControl::update`` (mc_rate_control: PID on the body-rate error,
D on the filtered angular acceleration, integrator limited by MC_*_INT_LIM, frozen while the
vehicle may be landed and in the direction the control allocator saturates).

Everything here lives in PX4's frames: quaternions (w, x, y, z) rotate FRD vectors into NED,
rates and torques are FRD. The quaternion algebra below is the controller's math; conversions
between the model's frames (ENU/FLU Euler) and these go through quadmodel.frames only.
Floats rather than numpy: one update costs a few microseconds, where numpy's per-call overhead
on 3- and 4-vectors would cost tens.
"""

from __future__ import annotations

import math

import numpy as np

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


# --- quaternion algebra (Hamilton product, w first) -------------------------------------------


def q_mul(a: Quat, b: Quat) -> Quat:
    """Hamilton product a * b."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def q_conj(q: Quat) -> Quat:
    """Conjugate (the inverse of a unit quaternion)."""
    return (q[0], -q[1], -q[2], -q[3])


def q_normalized(q: Quat, name: str = "quaternion") -> Quat:
    """q / |q|; a zero or non-finite quaternion is an error naming ``name``."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not math.isfinite(n) or n < 1e-6:
        raise ValueError(f"{name} must be finite and non-zero, got {list(q)}")
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def q_canonical(q: Quat) -> Quat:
    """The same rotation with w >= 0 (PX4 Quaternion::canonical)."""
    return q if q[0] >= 0.0 else (-q[0], -q[1], -q[2], -q[3])


def q_dcm_z(q: Quat) -> Vec3:
    """Third column of the rotation matrix of unit q: the body z axis in the outer frame."""
    w, x, y, z = q
    return (2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y))


def q_from_two_vectors(src: Vec3, dst: Vec3) -> Quat:
    """Shortest rotation taking direction src to dst (PX4 Quaternion(src, dst))."""
    sx, sy, sz = src
    dx, dy, dz = dst
    cx, cy, cz = sy * dz - sz * dy, sz * dx - sx * dz, sx * dy - sy * dx
    dot = sx * dx + sy * dy + sz * dz
    if math.sqrt(cx * cx + cy * cy + cz * cz) < 1e-5 and dot < 0.0:
        # opposite vectors: rotate by pi about an axis orthogonal to src
        ax, ay, az = abs(sx), abs(sy), abs(sz)
        if ax < ay:
            cx, cy, cz = (0.0, sz, -sy) if ax < az else (sy, -sx, 0.0)
        else:
            cx, cy, cz = (-sz, 0.0, sx) if ay < az else (sy, -sx, 0.0)
        w = 0.0
    else:
        w = dot + math.sqrt((sx * sx + sy * sy + sz * sz) * (dx * dx + dy * dy + dz * dz))
    return q_normalized((w, cx, cy, cz))


def q_rotate_inverse(q: Quat, v: Vec3) -> Vec3:
    """q^-1 v q: an outer-frame vector in the body frame (R^T v)."""
    w, x, y, z = q
    r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    r10, r11, r12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    r20, r21, r22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    a, b, c = v
    return (r00 * a + r10 * b + r20 * c, r01 * a + r11 * b + r21 * c,
            r02 * a + r12 * b + r22 * c)


def _clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


# --- attitude control -------------------------------------------------------------------------


class AttitudeControl:
    """PX4 AttitudeControl: attitude setpoint -> body-rate setpoint (FRD, rad/s)."""

    def __init__(self, p_gain: Vec3, yaw_weight: float, rate_limit: Vec3) -> None:
        self.set_gains(p_gain, yaw_weight, rate_limit)

    def set_gains(self, p_gain: Vec3, yaw_weight: float, rate_limit: Vec3) -> None:
        """MC_ROLL_P, MC_PITCH_P, MC_YAW_P; MC_YAW_WEIGHT; MC_*RATE_MAX [rad/s]."""
        self._yaw_w = _clamp(yaw_weight, 0.0, 1.0)
        kp, kq, kr = p_gain
        # compensate the yaw weight's rescaling of the output (PX4 setProportionalGain)
        self._p = (kp, kq, kr / self._yaw_w if self._yaw_w > 1e-4 else kr)
        self._limit = rate_limit

    def update(self, q: Quat, qd: Quat, yawspeed_ff: float) -> Vec3:
        """Rate setpoint for attitude q towards qd (both unit, FRD -> NED).

        yawspeed_ff is a yaw rate about the earth (NED) z axis, NaN for none.

        The quaternion algebra of the helpers above, written out (the same operations in the
        same order; only the zero terms of products with (c, 0, 0, s) and with a conjugate's
        signs are folded, which is exact): this runs at INNER_LOOP_HZ.
        """
        w, x, y, z = q
        dw, dx, dy, dz = qd
        # the shortest rotation from the current thrust axis to the desired one
        ex, ey, ez = 2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)
        fx, fy, fz = (2.0 * (dx * dz + dw * dy), 2.0 * (dy * dz - dw * dx),
                      1.0 - 2.0 * (dx * dx + dy * dy))
        cx, cy, cz = ey * fz - ez * fy, ez * fx - ex * fz, ex * fy - ey * fx
        dot = ex * fx + ey * fy + ez * fz
        if math.sqrt(cx * cx + cy * cy + cz * cz) < 1e-5 and dot < 0.0:
            aw, ax, ay, az = q_from_two_vectors((ex, ey, ez), (fx, fy, fz))
        else:
            aw = dot + math.sqrt((ex * ex + ey * ey + ez * ez) * (fx * fx + fy * fy + fz * fz))
            n = math.sqrt(aw * aw + cx * cx + cy * cy + cz * cz)
            if not math.isfinite(n) or n < 1e-6:
                aw, ax, ay, az = q_normalized((aw, cx, cy, cz))  # raises
            aw, ax, ay, az = aw / n, cx / n, cy / n, cz / n
        if abs(ax) > 1.0 - 1e-5 or abs(ay) > 1.0 - 1e-5:
            aw, ax, ay, az = qd  # thrust vectors opposite: full attitude control takes over
        else:  # red * q: the current attitude with the desired thrust axis
            aw, ax, ay, az = (aw * w - ax * x - ay * y - az * z, aw * x + ax * w + ay * z - az * y,
                              aw * y - ax * z + ay * w + az * x, aw * z + ax * y - ay * x + az * w)
        # the yaw part of red^-1 qd, weighted by MC_YAW_WEIGHT
        mw = aw * dw + ax * dx + ay * dy + az * dz
        mz = aw * dz - ax * dy + ay * dx - az * dw
        if mw < 0.0:
            mw, mz = -mw, -mz
        mw = -1.0 if mw < -1.0 else 1.0 if mw > 1.0 else mw
        mz = -1.0 if mz < -1.0 else 1.0 if mz > 1.0 else mz
        yw = self._yaw_w
        bw, bz = math.cos(yw * math.acos(mw)), math.sin(yw * math.asin(mz))
        dw, dx, dy, dz = aw * bw - az * bz, ax * bw + ay * bz, ay * bw - ax * bz, aw * bz + az * bw
        # the error q^-1 qd (canonical)
        ew = w * dw + x * dx + y * dy + z * dz
        ex = w * dx - x * dw - y * dz + z * dy
        ey = w * dy + x * dz - y * dw - z * dx
        ez = w * dz - x * dy + y * dx - z * dw
        if ew < 0.0:
            ex, ey, ez = -ex, -ey, -ez
        kp, kq, kr = self._p
        rx, ry, rz = 2.0 * ex * kp, 2.0 * ey * kq, 2.0 * ez * kr
        if math.isfinite(yawspeed_ff):
            rx += 2.0 * (x * z - w * y) * yawspeed_ff  # the earth z axis in the body frame
            ry += 2.0 * (y * z + w * x) * yawspeed_ff
            rz += (1.0 - 2.0 * (x * x + y * y)) * yawspeed_ff
        lx, ly, lz = self._limit
        return (-lx if rx < -lx else lx if rx > lx else rx,
                -ly if ry < -ly else ly if ry > ly else ry,
                -lz if rz < -lz else lz if rz > lz else rz)


# --- rate control -----------------------------------------------------------------------------

#: PX4 RateControl: the I gain fades out for rate errors approaching 400 deg/s.
_I_FADE_RAD_S = math.radians(400.0)


class RateControl:
    """PX4 RateControl: body-rate setpoint -> normalized torque (FRD, about [-1, 1])."""

    def __init__(self, p: Vec3, i: Vec3, d: Vec3, int_limit: Vec3) -> None:
        self.set_gains(p, i, d, int_limit)
        self.reset_integral()
        self.set_saturation((False, False, False), (False, False, False))

    def set_gains(self, p: Vec3, i: Vec3, d: Vec3, int_limit: Vec3) -> None:
        """MC_*RATE_P, _I, _D and MC_*R_INT_LIM per axis (roll, pitch, yaw)."""
        self._p, self._i, self._d, self._lim = p, i, d, int_limit

    def reset_integral(self) -> None:
        self.integral = [0.0, 0.0, 0.0]

    def set_saturation(self, positive: tuple[bool, bool, bool],
                       negative: tuple[bool, bool, bool]) -> None:
        """Axes on which the allocator could not deliver more (positive) or less torque."""
        self._sat_pos, self._sat_neg = positive, negative

    def update(self, rate: Vec3, rate_sp: Vec3, ang_accel: Vec3, dt_s: float,
               landed: bool) -> Vec3:
        """Torque for the rate error; the integral does not grow while ``landed``."""
        integral = self.integral
        e0, e1, e2 = rate_sp[0] - rate[0], rate_sp[1] - rate[1], rate_sp[2] - rate[2]
        p, d = self._p, self._d
        torque = (p[0] * e0 + integral[0] - d[0] * ang_accel[0],
                  p[1] * e1 + integral[1] - d[1] * ang_accel[1],
                  p[2] * e2 + integral[2] - d[2] * ang_accel[2])
        if landed:
            return torque
        isfinite = math.isfinite
        for k, err, sat_pos, sat_neg, gain, hi in zip(range(3), (e0, e1, e2), self._sat_pos,
                                                      self._sat_neg, self._i, self._lim):
            if sat_pos and err > 0.0:
                err = 0.0
            if sat_neg and err < 0.0:
                err = 0.0
            fade = err / _I_FADE_RAD_S
            fade = 1.0 - fade * fade
            value = integral[k] + (fade if fade > 0.0 else 0.0) * gain * err * dt_s
            if isfinite(value):
                integral[k] = -hi if value < -hi else hi if value > hi else value
        return torque


# --- the same controllers on N vehicles at once (numpy; a vectorized campaign) -------------------


Rows = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _rows(q: np.ndarray) -> Rows:
    """(N, 4) quaternions as four contiguous (N,) rows (w, x, y, z)."""
    w, x, y, z = np.ascontiguousarray(q.T)
    return w, x, y, z


def _tmul(a: Rows, b: Rows) -> Rows:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _tconj(q: Rows) -> Rows:
    return (q[0], -q[1], -q[2], -q[3])


def _tcanonical(q: Rows) -> Rows:
    sign = np.where(q[0] >= 0.0, 1.0, -1.0)
    return (q[0] * sign, q[1] * sign, q[2] * sign, q[3] * sign)


def _tdcm_z(q: Rows) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    w, x, y, z = q
    return (2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y))


def _tfrom_two_vectors(src: tuple[np.ndarray, ...], dst: tuple[np.ndarray, ...]) -> Rows:
    """q_from_two_vectors on rows, the same arithmetic."""
    sx, sy, sz = src
    dx, dy, dz = dst
    cx, cy, cz = sy * dz - sz * dy, sz * dx - sx * dz, sx * dy - sy * dx
    dot = sx * dx + sy * dy + sz * dz
    w = dot + np.sqrt((sx * sx + sy * sy + sz * sz) * (dx * dx + dy * dy + dz * dz))
    opposite = (np.sqrt(cx * cx + cy * cy + cz * cz) < 1e-5) & (dot < 0.0)
    if opposite.any():  # rotate by pi about an axis orthogonal to src
        ax, ay, az = np.abs(sx), np.abs(sy), np.abs(sz)
        zero = np.zeros_like(sx)
        first = ax < ay
        pick_a = np.where(first, ax < az, ay < az)
        ox = np.where(first, np.where(pick_a, zero, sy), np.where(pick_a, -sz, sy))
        oy = np.where(first, np.where(pick_a, sz, -sx), np.where(pick_a, zero, -sx))
        oz = np.where(first, np.where(pick_a, -sy, zero), np.where(pick_a, sx, zero))
        cx, cy, cz = (np.where(opposite, o, c) for o, c in ((ox, cx), (oy, cy), (oz, cz)))
        w = np.where(opposite, 0.0, w)
    n = np.sqrt(w * w + cx * cx + cy * cy + cz * cz)
    return (w / n, cx / n, cy / n, cz / n)


class BatchAttitudeControl:
    """AttitudeControl for N vehicles: (N, 4) attitudes and setpoints -> (N, 3) rate setpoints.
    Gains are (N, 3) or (3,) arrays; the same arithmetic as AttitudeControl per vehicle (on
    contiguous rows: one (N,) array per quaternion component)."""

    def __init__(self, p_gain: np.ndarray, yaw_weight: np.ndarray, rate_limit: np.ndarray
                 ) -> None:
        self._yaw_w = np.clip(np.asarray(yaw_weight, dtype=float), 0.0, 1.0)
        p = np.array(p_gain, dtype=float, ndmin=2)
        yw = np.broadcast_to(self._yaw_w, p.shape[:1])
        p[:, 2] = np.where(yw > 1e-4, p[:, 2] / np.where(yw > 1e-4, yw, 1.0), p[:, 2])
        self._p = np.ascontiguousarray(p.T)
        self._limit = np.ascontiguousarray(np.array(rate_limit, dtype=float, ndmin=2).T)

    def update(self, q: np.ndarray, qd: np.ndarray, yawspeed_ff: np.ndarray) -> np.ndarray:
        q4, qd4 = _rows(q), _rows(qd)
        red = _tfrom_two_vectors(_tdcm_z(q4), _tdcm_z(qd4))
        full = (np.abs(red[1]) > 1.0 - 1e-5) | (np.abs(red[2]) > 1.0 - 1e-5)
        rq = _tmul(red, q4)
        if full.any():  # thrust vectors opposite: full attitude control takes over
            rq = tuple(np.where(full, a, b) for a, b in zip(qd4, rq))  # type: ignore[assignment]
        mix = _tcanonical(_tmul(_tconj(rq), qd4))
        mw, mz = np.clip(mix[0], -1.0, 1.0), np.clip(mix[3], -1.0, 1.0)
        yw = self._yaw_w
        bw, bz = np.cos(yw * np.arccos(mw)), np.sin(yw * np.arcsin(mz))
        aw, ax, ay, az = rq  # rq * (bw, 0, 0, bz), the zero terms dropped (they are exact)
        qd2 = (aw * bw - az * bz, ax * bw + ay * bz, ay * bw - ax * bz, aw * bz + az * bw)
        qe = _tcanonical(_tmul(_tconj(q4), qd2))
        kp, kq, kr = self._p
        rx, ry, rz = 2.0 * qe[1] * kp, 2.0 * qe[2] * kq, 2.0 * qe[3] * kr
        ff = np.broadcast_to(np.asarray(yawspeed_ff, dtype=float), rx.shape)
        has_ff = np.isfinite(ff)
        if has_ff.any():
            w, x, y, z = q4
            f = np.where(has_ff, ff, 0.0)
            rx = np.where(has_ff, rx + 2 * (x * z - w * y) * f, rx)
            ry = np.where(has_ff, ry + 2 * (y * z + w * x) * f, ry)
            rz = np.where(has_ff, rz + (1 - 2 * (x * x + y * y)) * f, rz)
        lx, ly, lz = self._limit
        return np.stack((np.clip(rx, -lx, lx), np.clip(ry, -ly, ly), np.clip(rz, -lz, lz)),
                        axis=1)


class BatchRateControl:
    """RateControl for N vehicles: (N, 3) rates -> (N, 3) torques; gains (N, 3) or (3,)."""

    def __init__(self, n: int, p: np.ndarray, i: np.ndarray, d: np.ndarray,
                 int_limit: np.ndarray) -> None:
        self._p, self._i, self._d = (np.asarray(v, dtype=float) for v in (p, i, d))
        self._lim = np.asarray(int_limit, dtype=float)
        self.integral = np.zeros((n, 3))
        self.sat_pos = np.zeros((n, 3), dtype=bool)
        self.sat_neg = np.zeros((n, 3), dtype=bool)

    def update(self, rate: np.ndarray, rate_sp: np.ndarray, ang_accel: np.ndarray,
               dt_s: float, landed: np.ndarray) -> np.ndarray:
        err = rate_sp - rate
        torque = self._p * err + self.integral - self._d * ang_accel
        e = np.where(self.sat_pos, np.minimum(err, 0.0), err)
        e = np.where(self.sat_neg, np.maximum(e, 0.0), e)
        fade = np.maximum(0.0, 1.0 - (e / _I_FADE_RAD_S) ** 2)
        value = self.integral + fade * self._i * e * dt_s
        grow = ~np.asarray(landed, dtype=bool)[:, None] & np.isfinite(value)
        self.integral = np.where(grow, np.clip(value, -self._lim, self._lim), self.integral)
        return torque
