"""Linearization of the paper's model about hover at heading psi (Eqs. 17-22).

The analytic Jacobians correct the paper's printed matrices: B is 12x4 (u1 drives the z
acceleration row, u2..u4 the p, q, r rows) and x_ss has 12 entries. The gyroscopic and Coriolis
terms vanish at hover (p = q = r = 0, w_r = 0). A finite-difference twin checks them in tests.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from quadmodel import state as S
from quadmodel.dynamics import f, hover_input, hover_state
from quadmodel.mixer import Mixer
from quadmodel.params import VehicleParams

FloatArray = NDArray[np.float64]


def hover_jacobians(params: VehicleParams, psi_rad: float) -> tuple[FloatArray, FloatArray]:
    """A(psi) of Eq. 22 and the 12x4 B of Eq. 21 at hover with heading psi."""
    g = params.gravity_m_s2
    m = params.mass_kg
    sp, cp = math.sin(psi_rad), math.cos(psi_rad)
    a = np.zeros((S.N_STATES, S.N_STATES))
    a[S.X, S.VX] = a[S.Y, S.VY] = a[S.Z, S.VZ] = 1.0
    a[S.VX, S.VX], a[S.VY, S.VY], a[S.VZ, S.VZ] = (-k / m for k in params.trans_drag_n_s_m)
    a[S.VX, S.PHI], a[S.VX, S.THETA] = g * sp, g * cp
    a[S.VY, S.PHI], a[S.VY, S.THETA] = -g * cp, g * sp
    a[S.PHI, S.P] = a[S.THETA, S.Q] = a[S.PSI, S.R] = 1.0
    for row, kr, inertia in zip((S.P, S.Q, S.R), params.rot_drag_n_m_s, params.inertia_kg_m2):
        a[row, row] = -kr / inertia
    b = np.zeros((S.N_STATES, S.N_INPUTS))
    b[S.VZ, 0] = b[S.P, 1] = b[S.Q, 2] = b[S.R, 3] = 1.0
    return a, b


def numerical_jacobians(params: VehicleParams, x: FloatArray, u: FloatArray,
                        step: float = 1e-6) -> tuple[FloatArray, FloatArray]:
    """Central finite differences of f(x, u) (Eq. 14) at (x, u)."""
    mixer = Mixer(params)
    a = np.empty((S.N_STATES, S.N_STATES))
    b = np.empty((S.N_STATES, S.N_INPUTS))
    for j in range(S.N_STATES):
        e = np.zeros(S.N_STATES)
        e[j] = step
        a[:, j] = (f(x + e, u, params, mixer) - f(x - e, u, params, mixer)) / (2 * step)
    for j in range(S.N_INPUTS):
        e = np.zeros(S.N_INPUTS)
        e[j] = step
        b[:, j] = (f(x, u + e, params, mixer) - f(x, u - e, params, mixer)) / (2 * step)
    return a, b


def hover_numerical_jacobians(params: VehicleParams, psi_rad: float) -> tuple[FloatArray, FloatArray]:
    """numerical_jacobians at the trim point (x_ss(psi), u_ss) of Eqs. 18-19."""
    return numerical_jacobians(params, hover_state(psi_rad=psi_rad), hover_input(params))
