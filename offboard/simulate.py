"""In-process closed-loop simulation: the nonlinear plant at 1 kHz, the controller at its own rate.

The controller's command is held between its steps (zero-order hold); the plant (quadmodel.plant)
saturates rotor forces at the mixer and may differ from the design model (mass scale, motor lag,
constant force or wind), which is how tests keep the controller honest. Everything is logged to
arrays in a SimLog.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from offboard.controller import LqiController
from quadmodel.dynamics import hover_state
from quadmodel.flatness import reference_state
from quadmodel.mixer import Mixer
from quadmodel.params import VehicleParams
from quadmodel.plant import Disturbance, Plant
from trajectories import Trajectory

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class SimConfig:
    """Timing and the ways the simulated plant differs from the design model."""

    duration_s: float = 60.0
    plant_rate_hz: float = 1000.0
    control_rate_hz: float = 200.0
    mass_scale: float = 1.0
    motor_time_constant_s: float | None = None  #: None keeps the vehicle's own value
    disturbance: Disturbance = field(default_factory=Disturbance)
    start_on_reference: bool = False  #: start on the reference's full state, else at rest at its start

    def __post_init__(self) -> None:
        for name in ("duration_s", "plant_rate_hz", "control_rate_hz", "mass_scale"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"SimConfig.{name} must be a finite number > 0, got {v!r}")
        ratio = self.plant_rate_hz / self.control_rate_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError("SimConfig.plant_rate_hz must be a whole multiple of control_rate_hz")


@dataclass(frozen=True, slots=True)
class SimLog:
    """Arrays at the controller rate: N samples."""

    t_s: FloatArray  #: (N,)
    x: FloatArray  #: plant state, (N, 12)
    x_ref: FloatArray  #: reference state the controller used, (N, 12)
    u_cmd: FloatArray  #: controller command, (N, 4)
    u_achieved: FloatArray  #: what the rotors produced over the following hold, (N, 4)
    saturated: NDArray[np.bool_]  #: (N,)
    sigma: FloatArray  #: integrator, (N, 4)


def plant_params(vehicle: VehicleParams, config: SimConfig) -> VehicleParams:
    """The simulated vehicle: the design vehicle changed as the config says."""
    p = vehicle.scaled(mass=config.mass_scale)
    if config.motor_time_constant_s is not None:
        p = replace(p, motor_time_constant_s=config.motor_time_constant_s)
    return p


def simulate(controller: LqiController, trajectory: Trajectory, vehicle: VehicleParams,
             config: SimConfig = SimConfig()) -> SimLog:
    """Fly ``trajectory`` with ``controller`` on the nonlinear model of ``vehicle``."""
    substeps = int(round(config.plant_rate_hz / config.control_rate_hz))
    dt_plant = 1.0 / config.plant_rate_hz
    n = int(round(config.duration_s * config.control_rate_hz)) + 1
    t = np.arange(n) / config.control_rate_hz
    ref0 = trajectory.sample(0.0)
    if config.start_on_reference:
        x0, _ = reference_state(ref0.pos_enu_m, ref0.vel_enu_m_s, ref0.acc_enu_m_s2,
                                ref0.jerk_enu_m_s3, ref0.yaw_rad, ref0.yaw_rate_rad_s, vehicle)
    else:
        x0 = hover_state(ref0.pos_enu_m, float(ref0.yaw_rad))
    # Rotor forces come from the design vehicle's mixer, so a mass or inertia error is felt.
    plant = Plant(plant_params(vehicle, config), x0, config.disturbance, Mixer(vehicle))
    controller.reset()
    # The loop runs on plain floats: the reference is sampled once and converted, the plant is
    # read through its float views, and the log is filled as lists and made arrays at the end.
    refs = trajectory.sample(t).points()
    xs: list[tuple[float, ...]] = [()] * n
    x_refs: list[tuple[float, ...]] = [()] * n
    u_cmd: list[tuple[float, ...]] = [()] * n
    u_ach: list[tuple[float, ...]] = [()] * n
    sigma: list[tuple[float, ...]] = [()] * n
    sat = [False] * n
    update, command, advance = controller.update, plant.command, plant.advance
    for i, (t_i, ref) in enumerate(zip(t.tolist(), refs)):
        x = plant.x_tuple
        xs[i] = x
        out = update(t_i, x, ref)
        x_refs[i], u_cmd[i], sigma[i] = out.x_ref, out.u_unlimited, out.sigma
        command(out.u_unlimited)
        sat[i] = plant.saturated
        s0 = s1 = s2 = s3 = 0.0
        for _ in range(substeps):
            advance(dt_plant)
            u = plant.u_list
            s0, s1, s2, s3 = s0 + u[0], s1 + u[1], s2 + u[2], s3 + u[3]
        u_ach[i] = (s0 / substeps, s1 / substeps, s2 / substeps, s3 / substeps)
    return SimLog(t, np.array(xs), np.array(x_refs), np.array(u_cmd), np.array(u_ach),
                  np.array(sat), np.array(sigma))
