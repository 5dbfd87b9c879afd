"""The plant for N vehicles at once (numpy): the mixer with its saturation (Eqs. 10-13), the
motor lag and the model's equations (dynamics.model_rates(batch=True), integrated by
integrate.rk4_step_rigid), each vehicle with its own mass, inertia, drag and wind.

The same arithmetic as Mixer.allocate and Plant.advance, vehicle by vehicle (tests/
test_batch_physics.py); what a campaign's airborne flights need and no more: no ground plane
(a vehicle below the ground is reported, not stopped) and no per-rotor thrust scale.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import fields
from types import SimpleNamespace

import numpy as np
from numpy.typing import NDArray

from quadmodel.dynamics import model_rates
from quadmodel.integrate import rk4_step_rigid
from quadmodel.mixer import _PITCH, _ROLL, _YAW
from quadmodel.params import AeroParams, VehicleParams

FloatArray = NDArray[np.float64]


def batch_params(base: VehicleParams, **arrays: object) -> SimpleNamespace:
    """``base``'s fields, with the given ones replaced by (N,) arrays (or tuples of them)."""
    out = {f.name: getattr(base, f.name) for f in fields(base)}
    out.update(arrays)
    return SimpleNamespace(**out)


class BatchMixer:
    """Mixer.allocate for N vehicles: (N, 4) requests -> (N, 4) rotor forces in [0, F_max]."""

    def __init__(self, params: SimpleNamespace, n: int) -> None:
        m = np.broadcast_to(np.asarray(params.mass_kg, dtype=float), (n,))
        ix, iy, iz = (np.broadcast_to(np.asarray(v, dtype=float), (n,))
                      for v in params.inertia_kg_m2)
        arm = np.broadcast_to(np.asarray(params.arm_m, dtype=float), (n,))
        yaw_arm = np.broadcast_to(np.asarray(params.torque_coeff_n_m_s2, dtype=float)
                                  / np.asarray(params.thrust_coeff_n_s2, dtype=float), (n,))
        self.matrix = np.stack([np.outer(1.0 / m, np.ones(4)), np.outer(arm / ix, _ROLL),
                                np.outer(arm / iy, _PITCH), np.outer(yaw_arm / iz, _YAW)],
                               axis=1)  # (N, 4 channels, 4 rotors)
        self.inverse = np.linalg.inv(self.matrix)
        self.fmax = np.broadcast_to(np.asarray(params.rotor_force_max_n, dtype=float), (n,))

    def allocate(self, u: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(rotor forces (N, 4), saturated (N,)) with Mixer.allocate's priorities (worked out
        only for the vehicles whose exact forces do not fit)."""
        raw = np.einsum("nij,nj->ni", self.inverse, u)
        exact = np.all((raw >= 0.0) & (raw <= self.fmax[:, None]), axis=1)
        if exact.all():
            return raw, ~exact
        out = np.flatnonzero(~exact)
        raw[out] = self._saturated(self.inverse[out], self.fmax[out], u[out])
        return raw, ~exact

    @staticmethod
    def _saturated(inv: FloatArray, fmax_n: FloatArray, u: FloatArray) -> FloatArray:
        fmax = fmax_n[:, None]
        f_rp = inv[:, :, 1] * u[:, 1:2] + inv[:, :, 2] * u[:, 2:3]
        f_yaw = inv[:, :, 3] * u[:, 3:4]
        span = f_rp.max(axis=1) - f_rp.min(axis=1)
        wanted = inv[:, 0, 0] * u[:, 0]
        # roll/pitch alone do not fit: scale them down, centre the collective
        diff = f_rp * (fmax_n / np.where(span > 0.0, span, 1.0))[:, None]
        coll_a = np.clip(wanted, -diff.min(axis=1), fmax_n - diff.max(axis=1))
        forces_a = np.clip(coll_a[:, None] + diff, 0.0, fmax)
        # roll/pitch fit: shift the collective only as far as they need, yaw gets the rest
        coll_b = np.clip(wanted, -f_rp.min(axis=1), fmax_n - f_rp.max(axis=1))
        base = coll_b[:, None] + f_rp
        room = np.where(f_yaw > 0.0, fmax - base, base)
        moves = np.abs(f_yaw) > 1e-12
        ratio = np.where(moves, room / np.where(moves, np.abs(f_yaw), 1.0), np.inf)
        k = np.clip(np.where(np.any(moves, axis=1), ratio.min(axis=1), 1.0), 0.0, 1.0)
        forces_b = np.clip(base + k[:, None] * f_yaw, 0.0, fmax)
        return np.where((span > fmax_n)[:, None], forces_a, forces_b)


class BatchPlant:
    """N rigid bodies behind their mixers and motor lags (Plant.command and Plant.advance)."""

    def __init__(self, params: SimpleNamespace, aero: AeroParams | SimpleNamespace,
                 x0: FloatArray, wind_enu_m_s: Sequence[FloatArray] | None = None) -> None:
        n = x0.shape[0]
        self.n = n
        self.params = params
        self.mixer = BatchMixer(params, n)
        self.wind = list(wind_enu_m_s) if wind_enu_m_s is not None else [np.zeros(n)] * 3
        self._rates = model_rates(params, wind_enu_m_s=self.wind, aero=aero,  # type: ignore[arg-type]
                                  batch=True)
        self.x = [x0[:, k].astype(float) for k in range(12)]
        hover = np.asarray(params.mass_kg, dtype=float) * float(params.gravity_m_s2) / 4.0
        self.forces = np.tile(np.broadcast_to(hover, (n,))[:, None], (1, 4)).astype(float)
        self.force_cmd = self.forces.copy()
        self.saturated = np.zeros(n, dtype=bool)
        self.tau = np.broadcast_to(np.asarray(params.motor_time_constant_s, dtype=float), (n,))
        self.b = float(params.thrust_coeff_n_s2)
        self._lag_dt, self._alpha = math.nan, np.ones((n, 1))

    def command(self, u: FloatArray) -> None:
        self.force_cmd, self.saturated = self.mixer.allocate(u)

    def u_achieved(self) -> FloatArray:
        return np.einsum("nij,nj->ni", self.mixer.matrix, self.forces)

    def advance(self, dt_s: float) -> None:
        if dt_s != self._lag_dt:
            lag = self.tau > 0.0
            self._lag_dt = dt_s
            self._alpha = np.where(lag, 1.0 - np.exp(-dt_s / np.where(lag, self.tau, 1.0)),
                                   1.0)[:, None]
        self.forces = self.forces + self._alpha * (self.force_cmd - self.forces)
        u = self.u_achieved()
        w = np.sqrt(np.maximum(self.forces, 0.0) / self.b)
        wr = w[:, 0] - w[:, 1] + w[:, 2] - w[:, 3]
        self.x = rk4_step_rigid(self._rates, self.x, [u[:, 0], u[:, 1], u[:, 2], u[:, 3], wr],
                                dt_s)

    @property
    def state(self) -> FloatArray:
        """(N, 12)."""
        return np.stack(self.x, axis=1)

    @property
    def finite(self) -> FloatArray:
        return np.all(np.isfinite(self.state), axis=1)


