"""LQR and LQI design on the linearized model (Eqs. 20-33) with python-control.

A design model is a family A(psi), B with the paper's output map C on (x, y, z, psi):
``paper`` (u2..u4 are body angular accelerations, Eqs. 21-22), ``attitude`` (u2..u4 are attitude
setpoints through the autopilot's attitude and rate loops) and ``rates`` (u2..u4 are body-rate
setpoints). The integral augmentation follows python-control's ``lqr(..., integral_action=C)``,
which integrates +C x: the paper's sigma' = C x - r (Eq. 27). MATLAB's lqi integrates r - y, so
its integral columns have the opposite sign; the two are never mixed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from quadmodel import state as S
from quadmodel.linearize import hover_jacobians
from quadmodel.params import InnerLoopParams, VehicleParams

FloatArray = NDArray[np.float64]
ModelKind = Literal["paper", "attitude", "rates"]
MODEL_KINDS: tuple[ModelKind, ...] = ("paper", "attitude", "rates")

#: C of Eq. 27: selects the tracked outputs (x, y, z, psi).
C_TRACKED = np.zeros((4, S.N_STATES))
C_TRACKED[range(4), S.TRACKED] = 1.0


def _diag(values: tuple[float, ...], n: int, name: str) -> FloatArray:
    v = np.asarray(values, dtype=float)
    if v.shape != (n,) or not np.all(np.isfinite(v)) or np.any(v < 0):
        raise ValueError(f"{name} must be {n} finite non-negative numbers, got {values!r}")
    return np.diag(v)


@dataclass(frozen=True, slots=True)
class Weights:
    """Diagonal LQR weights: Q on the 12 states, R on the 4 inputs, Q_sigma on the integrals.

    The defaults are the paper's (Section 4): Q = diag(10, 10, 10, 1, 1, 1, 1, 1, 10, 1, 1, 1),
    R = 0.001 I, Q_sigma = diag(0.001, 0.001, 0.1, 0.1).
    """

    q_diag: tuple[float, ...] = (10, 10, 10, 1, 1, 1, 1, 1, 10, 1, 1, 1)
    r_diag: tuple[float, ...] = (1e-3, 1e-3, 1e-3, 1e-3)
    q_sigma_diag: tuple[float, ...] = (1e-3, 1e-3, 0.1, 0.1)

    def __post_init__(self) -> None:
        _diag(self.q_diag, S.N_STATES, "Weights.q_diag")
        _diag(self.q_sigma_diag, 4, "Weights.q_sigma_diag")
        if min(_diag(self.r_diag, 4, "Weights.r_diag").diagonal()) <= 0:
            raise ValueError(f"Weights.r_diag must be > 0, got {self.r_diag!r}")

    @property
    def q(self) -> FloatArray:
        return np.diag(np.asarray(self.q_diag, dtype=float))

    @property
    def r(self) -> FloatArray:
        return np.diag(np.asarray(self.r_diag, dtype=float))

    @property
    def q_aug(self) -> FloatArray:
        """Q_delta of Eq. 32: blkdiag(Q_x, Q_sigma)."""
        return np.diag(np.concatenate([np.asarray(self.q_diag, dtype=float),
                                       np.asarray(self.q_sigma_diag, dtype=float)]))

    @property
    def xy_symmetric(self) -> bool:
        """Equal weights on the (x, y), (vx, vy) and (sigma_x, sigma_y) pairs."""
        q, qs = self.q_diag, self.q_sigma_diag
        return q[S.X] == q[S.Y] and q[S.VX] == q[S.VY] and qs[0] == qs[1]


@dataclass(frozen=True, slots=True)
class DesignModel:
    """The linear model family the gains are designed on."""

    kind: ModelKind
    vehicle: VehicleParams
    inner_loop: InnerLoopParams | None = None

    def __post_init__(self) -> None:
        if self.kind not in MODEL_KINDS:
            raise ValueError(f"design model must be one of {', '.join(MODEL_KINDS)}, "
                             f"got {self.kind!r}")
        if self.kind != "paper" and self.inner_loop is None:
            raise ValueError(f"design model {self.kind!r} needs inner-loop parameters")

    def jacobians(self, psi_rad: float) -> tuple[FloatArray, FloatArray]:
        """A(psi), B of this model at hover with heading psi."""
        a, b = hover_jacobians(self.vehicle, psi_rad)
        if self.kind == "paper":
            return a, b
        assert self.inner_loop is not None
        ka, kr = self.inner_loop.attitude_p_1_s, self.inner_loop.rate_bandwidth_rad_s
        for axis, (rate, angle) in enumerate(zip((S.P, S.Q, S.R), (S.PHI, S.THETA, S.PSI))):
            a[rate, :] = 0.0
            a[rate, rate] = -kr[axis]
            if self.kind == "attitude":  # p' = kr (ka (phi_sp - phi) - p)
                a[rate, angle] = -ka[axis] * kr[axis]
                b[rate, 1 + axis] = ka[axis] * kr[axis]
            else:  # p' = kr (p_sp - p)
                b[rate, 1 + axis] = kr[axis]
        return a, b

    def trim_input(self, x_ref: FloatArray, u1_ref: float) -> FloatArray:
        """u_ss that holds x_ref in this model (Eq. 19 for ``paper``: (g, 0, 0, 0))."""
        return np.array(self.trim_input_floats(np.asarray(x_ref, dtype=float).tolist(),
                                               float(u1_ref)))

    def trim_input_floats(self, x_ref: Sequence[float], u1_ref: float
                          ) -> tuple[float, float, float, float]:
        """trim_input on plain floats (the per-control-step path): for ``attitude`` the Euler
        angles plus rates / ka, for ``rates`` the rates, for ``paper`` zeros after u1."""
        if self.kind == "attitude":
            assert self.inner_loop is not None
            ka = self.inner_loop.attitude_p_1_s
            return (u1_ref, x_ref[S.PHI] + x_ref[S.P] / ka[0],
                    x_ref[S.THETA] + x_ref[S.Q] / ka[1], x_ref[S.PSI] + x_ref[S.R] / ka[2])
        if self.kind == "rates":
            return (u1_ref, x_ref[S.P], x_ref[S.Q], x_ref[S.R])
        return (u1_ref, 0.0, 0.0, 0.0)

    @property
    def rotation_symmetric(self) -> bool:
        """Ktx = Kty: A(psi) = T(psi)^T A(0) T(psi) (docs/controller.md)."""
        ktx, kty, _ = self.vehicle.trans_drag_n_s_m
        return ktx == kty


def lqr_gain(a: FloatArray, b: FloatArray, q: FloatArray, r: FloatArray,
             integral_c: FloatArray | None = None) -> FloatArray:
    """K minimizing Eq. 24 (or Eq. 31 with integral_c: K = (K1 K2), Eq. 28), by python-control.
    python-control (with the scipy.signal and matplotlib it loads, about 2 s) is imported
    here, at the first design, so that a command line that designs nothing starts fast."""
    import control as ct
    k, _, _ = ct.lqr(a, b, q, r, integral_action=integral_c)
    return np.asarray(k, dtype=float)


@dataclass(frozen=True, slots=True)
class Design:
    """A design problem: model, weights and whether the integral term (LQI) is included."""

    model: DesignModel
    weights: Weights = field(default_factory=Weights)
    integral: bool = True

    @property
    def n_aug(self) -> int:
        """Columns of K: 12 (LQR) or 16 (LQI)."""
        return S.N_STATES + (4 if self.integral else 0)

    def gain(self, psi_rad: float) -> FloatArray:
        """A fresh Riccati solution at heading psi: 4x12 (LQR) or 4x16 (LQI, Eq. 28)."""
        a, b = self.model.jacobians(psi_rad)
        w = self.weights
        if self.integral:
            return lqr_gain(a, b, w.q_aug, w.r, C_TRACKED)
        return lqr_gain(a, b, w.q, w.r)

    def closed_loop(self, psi_rad: float, k: FloatArray) -> FloatArray:
        """Closed-loop matrix of the (augmented) linear model at psi under gain k."""
        a, b = self.model.jacobians(psi_rad)
        if self.integral:
            a = np.block([[a, np.zeros((S.N_STATES, 4))], [C_TRACKED, np.zeros((4, 4))]])
            b = np.vstack([b, np.zeros((4, 4))])
        return a - b @ k

    @property
    def rotation_exact(self) -> bool:
        """K(psi) = K(0) T(psi) holds exactly (Ktx = Kty and x/y-symmetric weights)."""
        return self.model.rotation_symmetric and self.weights.xy_symmetric


def heading_rotation(psi_rad: float, n: int) -> FloatArray:
    """T(psi): applies R(psi)^T to the (x, y), (vx, vy) and (sigma_x, sigma_y) pairs, n = 12 or 16."""
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    t = np.eye(n)
    pairs = [(S.X, S.Y), (S.VX, S.VY)] + ([(12, 13)] if n == 16 else [])
    for i, j in pairs:
        t[i, i], t[i, j], t[j, i], t[j, j] = c, s, -s, c
    return t
