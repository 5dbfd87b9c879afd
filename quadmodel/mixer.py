"""X-configuration mixer (Eqs. 10-13): rotor forces <-> (u1..u4), with rotor saturation.

Rotor layout implied by Eqs. 11-13 (body FLU, seen from above): 1 front-right, 2 front-left,
3 rear-left, 4 rear-right, each at moment arm l from the roll and pitch axes; rotors 1 and 3
spin clockwise (their reaction torque T_i = (d/b) F_i yaws the body counter-clockwise).

Rotor forces are limited to [0, F_max] after the mixer, so the limits of u1..u4 follow from the
mixer and are never clamped separately; the achieved u is reported. When a request does not fit,
the allocation gives up what matters least first, as PX4's allocator does: yaw torque, then
collective thrust (shifted so the roll/pitch differential fits), then roll/pitch (scaled down).
The allocation runs on plain floats (allocate_floats, the per-step path); allocate() wraps it
in arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from quadmodel.params import VehicleParams

FloatArray = NDArray[np.float64]

#: Sign pattern of Eqs. 11-13 for rotors 1..4: roll (u2), pitch (u3), yaw (u4).
_ROLL = np.array([-1.0, 1.0, 1.0, -1.0])
_PITCH = np.array([-1.0, -1.0, 1.0, 1.0])
_YAW = np.array([1.0, -1.0, 1.0, -1.0])


@dataclass(frozen=True, slots=True)
class MixerOutput:
    """Result of allocating a requested input u."""

    forces_n: FloatArray  #: rotor forces after saturation, (4,)
    u_achieved: FloatArray  #: (u1..u4) the saturated forces produce, (4,)
    saturated: bool  #: any rotor force was clipped
    rotor_speed_net_rad_s: float  #: w_r = w1 - w2 + w3 - w4 (Eqs. 7-8)


class Mixer:
    """Linear map u = M F of Eqs. 10-13 and its inverse, for one vehicle."""

    def __init__(self, params: VehicleParams) -> None:
        ix, iy, iz = params.inertia_kg_m2
        yaw_arm_m = params.torque_coeff_n_m_s2 / params.thrust_coeff_n_s2
        self.params = params
        self.matrix = np.vstack([
            np.full(4, 1.0 / params.mass_kg),
            _ROLL * params.arm_m / ix,
            _PITCH * params.arm_m / iy,
            _YAW * yaw_arm_m / iz,
        ])
        self.inverse = np.linalg.inv(self.matrix)
        self.force_max_n = params.rotor_force_max_n
        # Plain-float copies for the per-step paths (a 4x4 product is faster without numpy).
        self._flat = tuple(float(v) for v in self.matrix.ravel())  #: M, row by row
        self._inverse_flat = tuple(float(v) for v in self.inverse.ravel())  #: M^-1, row by row
        self._b = float(params.thrust_coeff_n_s2)

    def u_from_forces(self, forces_n: ArrayLike) -> FloatArray:
        """(u1..u4) produced by rotor forces F1..F4 (Eqs. 10-13)."""
        return self.matrix @ np.asarray(forces_n, dtype=float)

    def forces_from_u(self, u: ArrayLike) -> FloatArray:
        """Rotor forces that produce u exactly, before saturation (may be negative)."""
        return self.inverse @ np.asarray(u, dtype=float)

    def rotor_speed_net(self, forces_n: FloatArray) -> float:
        """w_r = w1 - w2 + w3 - w4 with w_i = sqrt(F_i / b)."""
        w = np.sqrt(np.maximum(forces_n, 0.0) / self.params.thrust_coeff_n_s2)
        return float(w[0] - w[1] + w[2] - w[3])

    def u_and_rotor_speed_net(self, forces_n: list[float]) -> list[float]:
        """[u1, u2, u3, u4, w_r] for rotor forces, on plain floats (Eqs. 10-13 and 7-8)."""
        f1, f2, f3, f4 = forces_n
        m00, m01, m02, m03, m10, m11, m12, m13, m20, m21, m22, m23, m30, m31, m32, m33 = (
            self._flat)
        b, sqrt = self._b, math.sqrt
        w1 = sqrt(f1 / b) if f1 > 0.0 else 0.0
        w2 = sqrt(f2 / b) if f2 > 0.0 else 0.0
        w3 = sqrt(f3 / b) if f3 > 0.0 else 0.0
        w4 = sqrt(f4 / b) if f4 > 0.0 else 0.0
        return [m00 * f1 + m01 * f2 + m02 * f3 + m03 * f4,
                m10 * f1 + m11 * f2 + m12 * f3 + m13 * f4,
                m20 * f1 + m21 * f2 + m22 * f3 + m23 * f4,
                m30 * f1 + m31 * f2 + m32 * f3 + m33 * f4,
                w1 - w2 + w3 - w4]

    def allocate(self, u: ArrayLike) -> MixerOutput:
        """Rotor forces in [0, F_max] for u, with the u they really produce (see module doc)."""
        u_req = np.asarray(u, dtype=float)
        forces, _, saturated = self.allocate_floats(u_req.ravel().tolist())
        f = np.array(forces)
        return MixerOutput(f, self.matrix @ f if saturated else u_req, saturated,
                           self.rotor_speed_net(f))

    def allocate_floats(self, u: list[float]) -> tuple[list[float], list[float], bool]:
        """allocate() on plain floats: (rotor forces, achieved u, saturated?) for u1..u4.
        Written out in full (no helper calls): it is on every control step."""
        u1, u2, u3, u4 = u
        a0, b0, c0, d0, a1, b1, c1, d1, a2, b2, c2, d2, a3, b3, c3, d3 = self._inverse_flat
        fmax = self.force_max_n
        # the forces that produce u exactly: the answer when they are within [0, F_max]
        f1, f2 = a0 * u1 + b0 * u2 + c0 * u3 + d0 * u4, a1 * u1 + b1 * u2 + c1 * u3 + d1 * u4
        f3, f4 = a2 * u1 + b2 * u2 + c2 * u3 + d2 * u4, a3 * u1 + b3 * u2 + c3 * u3 + d3 * u4
        if 0.0 <= f1 <= fmax and 0.0 <= f2 <= fmax and 0.0 <= f3 <= fmax and 0.0 <= f4 <= fmax:
            return [f1, f2, f3, f4], list(u), False
        # the roll/pitch differential of each rotor
        p0, p1, p2, p3 = b0 * u2 + c0 * u3, b1 * u2 + c1 * u3, b2 * u2 + c2 * u3, b3 * u2 + c3 * u3
        lo = hi = p0  # min() and max() of the four, compared in their order (NaN as they do)
        if p1 < lo:
            lo = p1
        if p2 < lo:
            lo = p2
        if p3 < lo:
            lo = p3
        if p1 > hi:
            hi = p1
        if p2 > hi:
            hi = p2
        if p3 > hi:
            hi = p3
        span_rp = hi - lo
        fit = span_rp <= fmax
        if not fit:  # roll/pitch alone do not fit: scaled down, no room for yaw
            k = fmax / span_rp
            p0, p1, p2, p3 = p0 * k, p1 * k, p2 * k, p3 * k
            lo, hi = lo * k, hi * k  # a positive scale keeps the order (and the rounding)
        # Thrust is shifted only as far as roll/pitch need; yaw gets what room is left.
        collective, floor, ceiling = a0 * u1, -lo, fmax - hi  # min(max(a0 u1, -lo), fmax - hi)
        if floor > collective:
            collective = floor
        if ceiling < collective:
            collective = ceiling
        f1, f2, f3, f4 = collective + p0, collective + p1, collective + p2, collective + p3
        if fit:
            # the largest k in [0, 1] with 0 <= f_i + k y_i <= F_max for every rotor
            y1, y2, y3, y4 = d0 * u4, d1 * u4, d2 * u4, d3 * u4
            k = 1.0
            for fi, yi in ((f1, y1), (f2, y2), (f3, y3), (f4, y4)):
                r = (fmax - fi) / yi if yi > 1e-12 else fi / -yi if yi < -1e-12 else 1.0
                if r < k:
                    k = r
            if not k > 0.0:
                k = 0.0
            f1, f2, f3, f4 = f1 + k * y1, f2 + k * y2, f3 + k * y3, f4 + k * y4
        # clipped to [0, F_max] (NaN passes, as np.clip lets it)
        f1 = 0.0 if f1 < 0.0 else fmax if f1 > fmax else f1
        f2 = 0.0 if f2 < 0.0 else fmax if f2 > fmax else f2
        f3 = 0.0 if f3 < 0.0 else fmax if f3 > fmax else f3
        f4 = 0.0 if f4 < 0.0 else fmax if f4 > fmax else f4
        m00, m01, m02, m03, m10, m11, m12, m13, m20, m21, m22, m23, m30, m31, m32, m33 = (
            self._flat)
        return [f1, f2, f3, f4], [m00 * f1 + m01 * f2 + m02 * f3 + m03 * f4,
                                  m10 * f1 + m11 * f2 + m12 * f3 + m13 * f4,
                                  m20 * f1 + m21 * f2 + m22 * f3 + m23 * f4,
                                  m30 * f1 + m31 * f2 + m32 * f3 + m33 * f4], True

    def input_range(self) -> FloatArray:
        """Span (max - min) of each u channel over the admissible rotor forces, (4,)."""
        return self.force_max_n * np.abs(self.matrix).sum(axis=1)

