"""The simulated vehicle: the paper's model (Eqs. 1-13) behind the mixer, motor lag and disturbances.

command() allocates a request through the mixer (saturation); step() advances one fixed RK4
step. The request is turned into rotor forces by the commanding side's mixer (``command_mixer``,
by default the plant's own): a plant whose mass or inertia differs from the design model then
feels the mismatch, as a real vehicle would. Rotor forces follow their command with a first-order
lag (VehicleParams.motor_time_constant_s; 0 is the paper's ideal rotors) and are held over the
step (zero-order hold), so the gyroscopic w_r and the achieved u are constant within it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from quadmodel.dynamics import derivative
from quadmodel.integrate import rk4_step
from quadmodel.mixer import Mixer
from quadmodel.params import VehicleParams

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Disturbance:
    """What the environment adds to the model: a constant force and a constant wind."""

    force_enu_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wind_enu_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("force_enu_n", "wind_enu_m_s"):
            v = getattr(self, name)
            if len(v) != 3 or not all(math.isfinite(c) for c in v):
                raise ValueError(f"Disturbance.{name} must be 3 finite numbers, got {v!r}")


class Plant:
    """State x (Eq. 15) and rotor forces of one vehicle, advanced by step()."""

    def __init__(self, params: VehicleParams, x0: ArrayLike,
                 disturbance: Disturbance = Disturbance(),
                 command_mixer: Mixer | None = None) -> None:
        self.params = params
        self.mixer = Mixer(params)
        #: turns a request into rotor forces: the controller's model of the vehicle
        self.command_mixer = command_mixer or self.mixer
        self.disturbance = disturbance
        self.x = np.array(x0, dtype=float)
        if self.x.shape != (12,) or not np.all(np.isfinite(self.x)):
            raise ValueError(f"x0 must be 12 finite numbers, got {self.x.tolist()}")
        hover = params.mass_kg * params.gravity_m_s2 / 4.0
        self.forces_n = np.full(4, hover)
        self.force_cmd_n = self.forces_n.copy()
        self.u_achieved = self.mixer.u_from_forces(self.forces_n)
        self.saturated = False

    def command(self, u_cmd: ArrayLike) -> None:
        """Request (u1..u4); the mixer turns it into saturated rotor force commands."""
        out = self.command_mixer.allocate(u_cmd)
        self.force_cmd_n = out.forces_n
        self.saturated = out.saturated

    def step(self, dt_s: float) -> FloatArray:
        """Advance dt_s under the last command; returns the new state."""
        tau = self.params.motor_time_constant_s
        if tau > 0.0:
            alpha = 1.0 - math.exp(-dt_s / tau)
            self.forces_n = self.forces_n + alpha * (self.force_cmd_n - self.forces_n)
        else:
            self.forces_n = self.force_cmd_n
        u = self.mixer.u_from_forces(self.forces_n)
        wr = self.mixer.rotor_speed_net(self.forces_n)
        d = self.disturbance
        self.x = rk4_step(
            lambda x: derivative(x, u, wr, self.params, d.force_enu_n, d.wind_enu_m_s),
            self.x, dt_s)
        self.u_achieved = u
        return self.x
