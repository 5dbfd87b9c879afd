"""X-configuration mixer (Eqs. 10-13): rotor forces <-> (u1..u4), with rotor saturation.

Rotor layout implied by Eqs. 11-13 (body FLU, seen from above): 1 front-right, 2 front-left,
3 rear-left, 4 rear-right, each at moment arm l from the roll and pitch axes; rotors 1 and 3
spin clockwise (their reaction torque T_i = (d/b) F_i yaws the body counter-clockwise).

Rotor forces are limited to [0, F_max] after the mixer, so the limits of u1..u4 follow from the
mixer and are never clamped separately; the achieved u is reported. When a request does not fit,
the allocation gives up what matters least first, as PX4's allocator does: yaw torque, then
collective thrust (shifted so the roll/pitch differential fits), then roll/pitch (scaled down).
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
        self._rows = [[float(v) for v in row] for row in self.matrix]
        self._inverse_rows = [[float(v) for v in row] for row in self.inverse]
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

    def exact_forces(self, u: list[float]) -> list[float] | None:
        """Rotor forces for u on plain floats when they are within [0, F_max], else None
        (the unsaturated case of allocate(), for per-step use)."""
        u1, u2, u3, u4 = u
        forces = [a * u1 + b * u2 + c * u3 + d * u4 for a, b, c, d in self._inverse_rows]
        return forces if min(forces) >= 0.0 and max(forces) <= self.force_max_n else None

    def u_and_rotor_speed_net(self, forces_n: list[float]) -> list[float]:
        """[u1, u2, u3, u4, w_r] for rotor forces, on plain floats (Eqs. 10-13 and 7-8)."""
        f1, f2, f3, f4 = forces_n
        out = [r0 * f1 + r1 * f2 + r2 * f3 + r3 * f4 for r0, r1, r2, r3 in self._rows]
        b, sqrt = self._b, math.sqrt
        w1, w2, w3, w4 = (sqrt(fi / b) if fi > 0.0 else 0.0 for fi in forces_n)
        out.append(w1 - w2 + w3 - w4)
        return out

    def allocate(self, u: ArrayLike) -> MixerOutput:
        """Rotor forces in [0, F_max] for u, with the u they really produce (see module doc)."""
        u = np.asarray(u, dtype=float)
        raw = self.inverse @ u
        fmax = self.force_max_n
        if np.all(raw >= 0.0) and np.all(raw <= fmax):
            return MixerOutput(raw, u, False, self.rotor_speed_net(raw))
        f_rp = self.inverse[:, 1:3] @ u[1:3]
        f_yaw = self.inverse[:, 3] * u[3]
        span_rp = float(f_rp.max() - f_rp.min())
        if span_rp > fmax:
            diff = f_rp * (fmax / span_rp)
            collective = float(np.clip(self.inverse[0, 0] * u[0], -diff.min(), fmax - diff.max()))
            forces = np.clip(collective + diff, 0.0, fmax)
        else:
            # Thrust is shifted only as far as roll/pitch need; yaw gets what room is left.
            collective = float(np.clip(self.inverse[0, 0] * u[0], -f_rp.min(), fmax - f_rp.max()))
            base = collective + f_rp
            forces = np.clip(base + _max_scale(base, f_yaw, fmax) * f_yaw, 0.0, fmax)
        return MixerOutput(forces, self.matrix @ forces, True, self.rotor_speed_net(forces))

    def input_range(self) -> FloatArray:
        """Span (max - min) of each u channel over the admissible rotor forces, (4,)."""
        return self.force_max_n * np.abs(self.matrix).sum(axis=1)


def _max_scale(a: FloatArray, b: FloatArray, upper: float) -> float:
    """Largest k in [0, 1] with 0 <= a + k b <= upper (given 0 <= a <= upper)."""
    room = np.where(b > 0.0, upper - a, a)
    moves = np.abs(b) > 1e-12
    if not np.any(moves):
        return 1.0
    return float(np.clip((room[moves] / np.abs(b[moves])).min(), 0.0, 1.0))
