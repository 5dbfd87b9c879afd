"""Frames and angle conventions: the only place where frames are converted.

Paper/world frame: ENU (x east, y north, z up); body frame FLU (x forward, y left, z up); attitude
as ZYX Euler angles (phi roll, theta pitch, psi yaw) with R_enu_from_flu = Rz(psi) Ry(theta) Rx(phi),
which is the rotation behind Eqs. 1-3. MAVLink side: local NED, body FRD, quaternions
(w, x, y, z) rotating FRD vectors into NED. NED yaw = pi/2 - ENU yaw. See docs/frames.md.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

# ENU <-> NED swaps x and y and flips z; FLU <-> FRD flips y and z. Both are involutions.
_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_FLU_FRD = np.diag([1.0, -1.0, -1.0])


def wrap_pi(angle_rad: ArrayLike) -> FloatArray:
    """Wrap an angle to (-pi, pi]."""
    a = np.asarray(angle_rad, dtype=float)
    w = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    return w + 2.0 * np.pi * (w <= -np.pi)  # mod may round up to 2 pi: keep -pi out


def wrap_pi_float(angle_rad: float) -> float:
    """wrap_pi on a plain float (the same arithmetic: Python's float % is numpy's mod)."""
    w = math.pi - (math.pi - angle_rad) % math.tau
    return w + math.tau if w <= -math.pi else w


def wrap_2pi(angle_rad: ArrayLike) -> FloatArray:
    """Wrap an angle to [0, 2 pi)."""
    w = np.mod(np.asarray(angle_rad, dtype=float), 2.0 * np.pi)
    return w - 2.0 * np.pi * (w >= 2.0 * np.pi)  # tiny negatives round up to 2 pi


def enu_to_ned(v_enu: ArrayLike) -> FloatArray:
    """A vector (or (N, 3) stack) from ENU to NED."""
    return np.asarray(v_enu, dtype=float) @ _ENU_NED.T


def ned_to_enu(v_ned: ArrayLike) -> FloatArray:
    """A vector (or (N, 3) stack) from NED to ENU."""
    return np.asarray(v_ned, dtype=float) @ _ENU_NED.T


def flu_to_frd(v_flu: ArrayLike) -> FloatArray:
    """A body vector (or (N, 3) stack) from FLU to FRD."""
    return np.asarray(v_flu, dtype=float) @ _FLU_FRD.T


frd_to_flu = flu_to_frd


def yaw_enu_to_ned(yaw_enu_rad: ArrayLike) -> FloatArray:
    """ENU yaw (from east, counter-clockwise) to NED yaw (from north, clockwise)."""
    return np.pi / 2.0 - np.asarray(yaw_enu_rad, dtype=float)


yaw_ned_to_enu = yaw_enu_to_ned


def rot_enu_from_flu(phi_rad: float, theta_rad: float, psi_rad: float) -> FloatArray:
    """R_enu_from_flu = Rz(psi) Ry(theta) Rx(phi) (ZYX Euler, the paper's Eqs. 1-3)."""
    cf, sf = math.cos(phi_rad), math.sin(phi_rad)
    ct, st = math.cos(theta_rad), math.sin(theta_rad)
    cp, sp = math.cos(psi_rad), math.sin(psi_rad)
    return np.array([
        [ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp],
        [ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp],
        [-st, sf * ct, cf * ct],
    ])


def tilt_at_heading(phi_rad: float, theta_rad: float, from_psi_rad: float,
                    to_psi_rad: float) -> tuple[float, float]:
    """The roll and pitch that, at heading ``to_psi``, point the body z axis (the thrust) where
    (phi, theta) point it at heading ``from_psi``: R(phi', theta', to) e_z = R(phi, theta, from)
    e_z. Ry(theta) Rx(phi) e_z = (cos phi sin theta, -sin phi, cos phi cos theta), turned about z
    by from - to."""
    cf = math.cos(phi_rad)
    bx, by, bz = cf * math.sin(theta_rad), -math.sin(phi_rad), cf * math.cos(theta_rad)
    d = from_psi_rad - to_psi_rad
    cd, sd = math.cos(d), math.sin(d)
    ex, ey = cd * bx - sd * by, sd * bx + cd * by
    return math.asin(max(-1.0, min(1.0, -ey))), math.atan2(ex, bz)


def tilt_at_heading_batch(phi_rad: FloatArray, theta_rad: FloatArray, from_psi_rad: FloatArray,
                          to_psi_rad: FloatArray) -> tuple[FloatArray, FloatArray]:
    """tilt_at_heading for arrays, the same arithmetic element by element."""
    cf = np.cos(phi_rad)
    bx, by, bz = cf * np.sin(theta_rad), -np.sin(phi_rad), cf * np.cos(theta_rad)
    d = from_psi_rad - to_psi_rad
    cd, sd = np.cos(d), np.sin(d)
    ex, ey = cd * bx - sd * by, sd * bx + cd * by
    return np.arcsin(np.clip(-ey, -1.0, 1.0)), np.arctan2(ex, bz)


def euler_from_rot(rot: FloatArray) -> tuple[float, float, float]:
    """ZYX Euler angles (phi, theta, psi) of a rotation matrix; psi in (-pi, pi]."""
    theta = -math.asin(max(-1.0, min(1.0, float(rot[2, 0]))))
    phi = math.atan2(float(rot[2, 1]), float(rot[2, 2]))
    psi = math.atan2(float(rot[1, 0]), float(rot[0, 0]))
    return phi, theta, psi


def quat_from_rot(rot: FloatArray) -> FloatArray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method)."""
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


def rot_from_quat(q_wxyz: ArrayLike) -> FloatArray:
    """Rotation matrix of a quaternion (w, x, y, z); the quaternion is normalized first."""
    q = np.asarray(q_wxyz, dtype=float)
    n = float(np.linalg.norm(q))
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion must be finite and non-zero, got {q.tolist()}")
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quat_ned_frd_from_euler_enu(phi_rad: float, theta_rad: float, psi_rad: float) -> FloatArray:
    """Quaternion (w, x, y, z) FRD -> NED of the paper's ZYX Euler attitude (ENU/FLU), w >= 0."""
    return np.array(quat_ned_frd_from_euler_enu_tuple(phi_rad, theta_rad, psi_rad))


def quat_ned_frd_from_euler_enu_tuple(phi_rad: float, theta_rad: float,
                                      psi_rad: float) -> tuple[float, float, float, float]:
    """quat_ned_frd_from_euler_enu on plain floats (the per-step path): through the identity of
    euler_ned_frd_from_euler_enu, qz(pi/2 - psi) qy(-theta) qx(phi), the same arithmetic as
    quat_from_euler_ned_batch, with w >= 0."""
    hr, hp, hy = 0.5 * phi_rad, -0.5 * theta_rad, 0.5 * (math.pi / 2 - psi_rad)
    cr, sr = math.cos(hr), math.sin(hr)
    cp, sp = math.cos(hp), math.sin(hp)
    cy, sy = math.cos(hy), math.sin(hy)
    w, x = cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy
    y, z = cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy
    return (-w, -x, -y, -z) if w < 0.0 else (w, x, y, z)


def euler_ned_frd_from_euler_enu(phi_rad: float, theta_rad: float,
                                 psi_rad: float) -> tuple[float, float, float]:
    """PX4's ZYX Euler (roll, pitch, yaw; NED/FRD) of the paper's (ENU/FLU), on plain floats.

    R_ned_frd = P R_enu_flu F with P the ENU/NED swap and F = diag(1, -1, -1); since
    P F = Rz(pi/2), Ry(t) F = F Ry(-t) and Rz(p) F = F Rz(-p), this is exactly
    Rz(pi/2 - psi) Ry(-theta) Rx(phi): (phi, -theta, pi/2 - psi). Yaw is not wrapped.
    """
    return (phi_rad, -theta_rad, math.pi / 2 - psi_rad)


def euler_enu_from_quat_ned_frd(q_wxyz: ArrayLike) -> tuple[float, float, float]:
    """The paper's ZYX Euler attitude (ENU/FLU) of a quaternion FRD -> NED (normalized first),
    on plain floats: euler_from_rot of R_enu_flu = P R_ned_frd F, written out (the same
    arithmetic as euler_enu_from_quat_ned_frd_batch)."""
    w, x, y, z = q_wxyz.tolist() if isinstance(q_wxyz, np.ndarray) else map(float, q_wxyz)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion must be finite and non-zero, got {[w, x, y, z]}")
    w, x, y, z = w / n, x / n, y / n, z / n
    r20 = -(2 * (x * z - w * y))
    return (math.atan2(2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
            -math.asin(max(-1.0, min(1.0, r20))),
            math.atan2(1 - 2 * (y * y + z * z), 2 * (x * y + w * z)))


# --- the same conversions on (N, ...) stacks (a batch of vehicles) ---------------------------


def quat_from_euler_ned_batch(roll_rad: FloatArray, pitch_rad: FloatArray,
                              yaw_rad: FloatArray) -> FloatArray:
    """(N, 4) quaternions FRD -> NED, qz(yaw) qy(pitch) qx(roll), of (N,) NED ZYX Euler angles
    (PX4's Quatf(Eulerf); not sign-normalized)."""
    cr, sr = np.cos(0.5 * roll_rad), np.sin(0.5 * roll_rad)
    cp, sp = np.cos(0.5 * pitch_rad), np.sin(0.5 * pitch_rad)
    cy, sy = np.cos(0.5 * yaw_rad), np.sin(0.5 * yaw_rad)
    return np.stack((cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy), axis=-1)


def quat_ned_frd_from_euler_enu_batch(euler_enu_rad: FloatArray) -> FloatArray:
    """quat_ned_frd_from_euler_enu for (N, 3) Euler angles: (N, 4) with w >= 0 (through the
    identity of euler_ned_frd_from_euler_enu: NED Euler (phi, -theta, pi/2 - psi))."""
    e = np.asarray(euler_enu_rad, dtype=float)
    q = quat_from_euler_ned_batch(e[:, 0], -e[:, 1], math.pi / 2 - e[:, 2])
    return np.where(q[:, :1] < 0.0, -q, q)


def euler_enu_from_quat_ned_frd_batch(q_wxyz: FloatArray) -> FloatArray:
    """euler_enu_from_quat_ned_frd for (N, 4) quaternions: (N, 3) (phi, theta, psi), the same
    arithmetic as rot_from_quat and euler_from_rot element by element."""
    q = np.asarray(q_wxyz, dtype=float)
    q = q / np.sqrt(np.sum(q * q, axis=1, keepdims=True))
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    # R_enu_flu = P R_ned_frd F: rows 0 and 1 of R_ned_frd swap, row 2 and columns 1, 2 flip
    r20 = -(2 * (x * z - w * y))
    r21 = 2 * (y * z + w * x)
    r22 = 1 - 2 * (x * x + y * y)
    r00 = 2 * (x * y + w * z)
    r10 = 1 - 2 * (y * y + z * z)
    return np.stack((np.arctan2(r21, r22), -np.arcsin(np.clip(r20, -1.0, 1.0)),
                     np.arctan2(r10, r00)), axis=1)


def quat_from_rot_batch(rot: FloatArray) -> FloatArray:
    """quat_from_rot for (N, 3, 3) rotation matrices: (N, 4), w >= 0, the same branches."""
    m = np.asarray(rot, dtype=float)
    n = len(m)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cand = np.empty((4, n, 4))
    with np.errstate(invalid="ignore", divide="ignore"):  # branches not taken may be NaN
        s = 2.0 * np.sqrt(tr + 1.0)
        cand[3] = np.stack((0.25 * s, (m[:, 2, 1] - m[:, 1, 2]) / s,
                            (m[:, 0, 2] - m[:, 2, 0]) / s, (m[:, 1, 0] - m[:, 0, 1]) / s), 1)
        for i in range(3):
            j, k = (i + 1) % 3, (i + 2) % 3
            s = 2.0 * np.sqrt(1.0 + m[:, i, i] - m[:, j, j] - m[:, k, k])
            cand[i, :, 0] = (m[:, k, j] - m[:, j, k]) / s
            cand[i, :, 1 + i] = 0.25 * s
            cand[i, :, 1 + j] = (m[:, j, i] + m[:, i, j]) / s
            cand[i, :, 1 + k] = (m[:, k, i] + m[:, i, k]) / s
    case = np.where(tr > 0.0, 3, np.argmax(np.stack((m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]), 1),
                                          axis=1))
    q = cand[case, np.arange(n)]
    q = q / np.sqrt(np.sum(q * q, axis=1, keepdims=True))
    return np.where(q[:, :1] >= 0.0, q, -q)
