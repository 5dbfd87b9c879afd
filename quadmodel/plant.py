"""The simulated vehicle: the paper's model (Eqs. 1-13) behind the mixer, motor lag and disturbances.

The field's additions (docs/mock_autopilot.md): rotor drag and angular damping (``aero``), a wind
that may change every step (set_wind, from quadmodel.wind), and a per-rotor thrust scale
(set_thrust_scale: battery voltage, motor efficiency) between the commanded and the actual force.

command() allocates a request through the mixer (saturation); step() advances one fixed RK4
step. The request is turned into rotor forces by the commanding side's mixer (``command_mixer``,
by default the plant's own): a plant whose mass or inertia differs from the design model then
feels the mismatch, as a real vehicle would. Rotor forces follow their command with a first-order
lag (VehicleParams.motor_time_constant_s; 0 is the paper's ideal rotors) and are held over the
step (zero-order hold), so the gyroscopic w_r and the achieved u are constant within it.

Optionally the world has a ground plane at ``ground_z_enu_m``: the body cannot pass below it.
Like PX4's SIH (sih.cpp: below ground and moving down -> v = 0, w = 0), a descending body that
reaches it stops there; while the rotors cannot lift it (thrust below weight) it rests: no
sliding, no rotation, roll and pitch settle level with GROUND_LEVEL_TIME_CONSTANT_S.

step() runs on plain floats (dynamics.model_rates, integrate.rk4_step_rigid), about 8 us where
numpy on 12-element arrays took about 30; advance() is step() without building the returned
array. The float reads ``x_tuple``, ``forces_list`` and ``u_list`` are for per-step loops; the
numpy views ``x``, ``forces_n``, ``u_achieved``, ``force_cmd_n`` and ``u_allocated``
are built on access and are read-only; set the state with set_state().
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from quadmodel.dynamics import model_rates
from quadmodel.integrate import rk4_step_rigid
from quadmodel.mixer import Mixer
from quadmodel.params import NO_AERO, AeroParams, VehicleParams

FloatArray = NDArray[np.float64]

#: Roll and pitch of a body resting on the ground decay to level with this time constant [s].
GROUND_LEVEL_TIME_CONSTANT_S = 0.05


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


def _read_only(values: list[float]) -> FloatArray:
    a = np.array(values)
    a.flags.writeable = False
    return a


class Plant:
    """State x (Eq. 15) and rotor forces of one vehicle, advanced by step()."""

    def __init__(self, params: VehicleParams, x0: ArrayLike,
                 disturbance: Disturbance = Disturbance(),
                 command_mixer: Mixer | None = None,
                 ground_z_enu_m: float | None = None, aero: AeroParams = NO_AERO) -> None:
        self.params = params
        #: the field's aerodynamics beyond the paper (rotor drag, angular damping)
        self.aero = aero
        self.mixer = Mixer(params)
        #: turns a request into rotor forces: the controller's model of the vehicle
        self.command_mixer = command_mixer or self.mixer
        self.disturbance = disturbance
        if ground_z_enu_m is not None and not math.isfinite(ground_z_enu_m):
            raise ValueError(f"ground_z_enu_m must be finite or None, got {ground_z_enu_m!r}")
        #: height of the ground plane (ENU z), or None for no ground
        self.ground_z_enu_m = ground_z_enu_m
        self._wind = list(disturbance.wind_enu_m_s)  # read by the rates at every evaluation
        self._rates = model_rates(params, disturbance.force_enu_n, self._wind, aero)
        self._rates_for = disturbance
        self._thrust_scale: list[float] | None = None
        self._lag_dt, self._lag_alpha = 0.0, 0.0
        hover = params.mass_kg * params.gravity_m_s2 / 4.0
        self.saturated = False
        self._set(x0, [hover] * 4, "x0")

    def set_state(self, x: ArrayLike, forces_n: ArrayLike) -> None:
        """Put the body in state x (Eq. 15) with the rotors at (and commanded to) forces_n."""
        self._set(x, forces_n, "x")

    def _set(self, x: ArrayLike, forces_n: ArrayLike, name: str) -> None:
        xs = np.array(x, dtype=float)
        if xs.shape != (12,) or not np.all(np.isfinite(xs)):
            raise ValueError(f"{name} must be 12 finite numbers, got {xs.tolist()}")
        f = np.array(forces_n, dtype=float)
        if f.shape != (4,) or not np.all(np.isfinite(f)) or np.any(f < 0.0):
            raise ValueError(f"forces_n must be 4 finite numbers >= 0, got {f.tolist()}")
        self._x: list[float] = xs.tolist()
        self._x_view: FloatArray | None = None
        self._v_prev = self._x[3:6]
        self._dt_prev = 0.0
        self._f: list[float] = f.tolist()
        self._fcmd = list(self._f)
        self._fcmd_alloc = self._fcmd
        self._update_u()
        self._u_alloc = self._u[:4]
        g = self.ground_z_enu_m
        if g is not None and self._x[2] < g:
            raise ValueError(f"{name} is below the ground (z {self._x[2]} < {g} m)")
        self.ground_contact = g is not None and self._x[2] == g and self._x[5] <= 0.0

    @property
    def x(self) -> FloatArray:
        """The state (Eq. 15), read-only; set it with set_state()."""
        if self._x_view is None:
            self._x_view = _read_only(self._x)
        return self._x_view

    @property
    def x_tuple(self) -> tuple[float, ...]:
        """The state (Eq. 15) as plain floats: the cheap read for per-step consumers."""
        return tuple(self._x)

    @property
    def forces_n(self) -> FloatArray:
        """Rotor forces F1..F4 in effect over the last step [N], read-only."""
        return _read_only(self._f)

    @property
    def forces_list(self) -> list[float]:
        """Rotor forces now acting [N], as the plant's own list (do not modify): the cheap read."""
        return self._f

    @property
    def u_achieved(self) -> FloatArray:
        """(u1..u4) the rotors produced over the last step, read-only."""
        return _read_only(self._u[:4])

    @property
    def u_list(self) -> list[float]:
        """(u1..u4) the rotors produced over the last step, then w_r (Eqs. 7-8), as the plant's
        own list (do not modify): the cheap read of u_achieved."""
        return self._u

    @property
    def accel_enu_m_s2(self) -> tuple[float, float, float]:
        """Mean acceleration over the last step (velocity change / dt), ENU; zero before any."""
        if self._dt_prev <= 0.0:
            return (0.0, 0.0, 0.0)
        v, v0, k = self._x, self._v_prev, 1.0 / self._dt_prev
        return ((v[3] - v0[0]) * k, (v[4] - v0[1]) * k, (v[5] - v0[2]) * k)

    @property
    def force_cmd_n(self) -> FloatArray:
        """Rotor force commands of the last command() [N], as allocated (before the thrust
        scale: what the autopilot asks of the motors), read-only."""
        return _read_only(self._fcmd_alloc)

    @property
    def wind_enu_m_s(self) -> tuple[float, float, float]:
        """The wind the body feels now (ENU)."""
        w = self._wind
        return (w[0], w[1], w[2])

    def set_wind(self, wind_enu_m_s: tuple[float, float, float]) -> None:
        """The wind from now on (a varying wind: turbulence, gusts); held over each step."""
        self._wind[0], self._wind[1], self._wind[2] = wind_enu_m_s

    @property
    def thrust_scale(self) -> tuple[float, ...]:
        """Actual / commanded force of each rotor (battery voltage, motor efficiency)."""
        return tuple(self._thrust_scale) if self._thrust_scale else (1.0,) * 4

    def set_thrust_scale(self, scale: tuple[float, float, float, float] | None) -> None:
        """Each rotor gives ``scale[i]`` times the force it is commanded (from the next
        command() on); None (or all ones) is the ideal rotor."""
        if scale is None or all(v == 1.0 for v in scale):
            self._thrust_scale = None
            return
        values = [float(v) for v in scale]
        if len(values) != 4 or not all(math.isfinite(v) and 0.0 <= v <= 2.0 for v in values):
            raise ValueError(f"thrust scale must be 4 numbers in [0, 2], got {values}")
        self._thrust_scale = values

    @property
    def u_allocated(self) -> FloatArray:
        """The u the last command's allocation produces (after saturation), read-only."""
        return _read_only(self._u_alloc)

    def command(self, u_cmd: ArrayLike) -> None:
        """Request (u1..u4); the mixer turns it into saturated rotor force commands."""
        if isinstance(u_cmd, (tuple, list)) and len(u_cmd) == 4:
            u = [float(v) for v in u_cmd]
        else:
            u = np.asarray(u_cmd, dtype=float).ravel().tolist()
        if len(u) != 4 or not all(map(math.isfinite, u)):
            raise ValueError(f"u_cmd must be 4 finite numbers, got {u}")
        forces, self._u_alloc, self.saturated = self.command_mixer.allocate_floats(u)
        self._fcmd_alloc = forces
        scale = self._thrust_scale
        self._fcmd = forces if scale is None else [f * k for f, k in zip(forces, scale)]

    def _update_u(self) -> None:
        """u = M F (Eqs. 10-13) and w_r (Eqs. 7-8) of the rotor forces now acting."""
        self._u = self.mixer.u_and_rotor_speed_net(self._f)

    def step(self, dt_s: float) -> FloatArray:
        """Advance dt_s under the last command; returns the new state (read-only)."""
        self.advance(dt_s)
        return self.x

    def advance(self, dt_s: float) -> None:
        """step() without building the returned array (for per-step loops)."""
        tau = self.params.motor_time_constant_s
        if tau > 0.0:
            if dt_s != self._lag_dt:
                self._lag_dt, self._lag_alpha = dt_s, 1.0 - math.exp(-dt_s / tau)
            alpha = self._lag_alpha
            f1, f2, f3, f4 = self._f
            c1, c2, c3, c4 = self._fcmd
            self._f = [f1 + alpha * (c1 - f1), f2 + alpha * (c2 - f2), f3 + alpha * (c3 - f3),
                       f4 + alpha * (c4 - f4)]
            self._u = self.mixer.u_and_rotor_speed_net(self._f)  # _update_u(), one call less
        elif self._f is not self._fcmd:
            self._f = self._fcmd
            self._update_u()
        d = self.disturbance
        if d is not self._rates_for:
            self._wind[:] = d.wind_enu_m_s
            self._rates = model_rates(self.params, d.force_enu_n, self._wind, self.aero)
            self._rates_for = d
        x_old = self._x
        x = rk4_step_rigid(self._rates, x_old, self._u, dt_s)
        if not math.isfinite(sum(x)):
            raise FloatingPointError(f"the state became non-finite: {x} (from {x_old})")
        ground = self.ground_z_enu_m
        self.ground_contact = False
        if ground is not None and x[2] <= ground:
            self._ground(x, ground, dt_s)
        self._v_prev = x_old[3:6]
        self._dt_prev = dt_s
        self._x = x
        self._x_view = None

    def _ground(self, x: list[float], ground: float, dt_s: float) -> None:
        """The ground plane: no passing below it; resting while the rotors cannot lift."""
        x[2] = ground
        if x[5] > 0.0:
            return  # climbing out (the plane only pushes up)
        self.ground_contact = True
        x[5] = 0.0
        if self._u[0] < self.params.gravity_m_s2:  # thrust below weight: resting on the ground
            k = math.exp(-dt_s / GROUND_LEVEL_TIME_CONSTANT_S)
            x[3] = x[4] = 0.0
            x[6] *= k
            x[7] *= k
            x[9] = x[10] = x[11] = 0.0
