"""The truth an identification is judged against: the mock's own step responses.

The mock's PX4 attitude and rate loops (mock_autopilot.inner_loops) are not the design model's
two-constant loop, so their "true" ka, kr and delay are what the design model fits to a clean
step response: the mock's core stepped in-process, the truth estimator, calm air, no link.
"""

from __future__ import annotations

import math

import numpy as np

from mock_autopilot.flight import AttitudeTarget, FlightCore, hover_thrust_norm, mock_plant_params
from mock_autopilot.params import ParamStore
from offboard.estimate import paper_state_batch
from offboard.identify import AxisFit, Series, fit_axis
from quadmodel import Disturbance, bundled_vehicle
from quadmodel.frames import euler_enu_from_quat_ned_frd_batch, quat_ned_frd_from_euler_enu

DT_S = 1e-3
SAMPLE_S = 0.01
STEPS = {"roll": (math.radians(6.0), 0.0, 0.0), "pitch": (0.0, math.radians(6.0), 0.0),
         "yaw": (0.0, 0.0, math.radians(15.0))}


def step_series(autopilot: dict[str, float], mass_scale: float, axis: str) -> Series:
    """Hover 2 s, then a step of ``axis`` (the ENU Euler angle of STEPS) held 3 s, then back
    for 3 s; sampled at 100 Hz."""
    base = bundled_vehicle("default")
    core = FlightCore(mock_plant_params(base.vehicle, mass_scale=mass_scale),
                      ParamStore(autopilot, "truth").flight_gains(), Disturbance(),
                      np.random.default_rng(0), aero=base.aero)
    core.set_pose((0.0, 0.0, -40.0))
    psi0 = math.pi / 2.0  # facing north
    thrust = hover_thrust_norm(core.vehicle)
    t, x, sp = [], [], []
    for start, length, on in ((0.0, 2.0, False), (2.0, 3.0, True), (5.0, 3.0, False)):
        d = STEPS[axis] if on else (0.0, 0.0, 0.0)
        euler = (d[0], d[1], psi0 + d[2])
        target = AttitudeTarget(quat_ned_frd_from_euler_enu(*euler), np.zeros(3), thrust)
        every = round(SAMPLE_S / DT_S)
        for k in range(round(length / DT_S)):
            core.step(DT_S, target)
            if (k + 1) % every == 0:
                s = core.state
                t.append(s.t_s)
                x.append((s.pos_ned_m, s.vel_ned_m_s, s.q_ned_frd, s.rates_frd_rad_s))
                sp.append(euler)
    pos, vel, q, rates = (np.array([row[i] for row in x]) for i in range(4))
    state = paper_state_batch(pos, vel, q, rates)
    state[:, 8] = np.unwrap(state[:, 8])
    t_arr = np.array(t)
    sp_arr = np.array(sp)
    return Series("mock step response", t_arr, state, t_arr, sp_arr, np.full(len(t_arr), thrust))


def truth(autopilot: dict[str, float], mass_scale: float) -> dict[str, AxisFit]:
    """The design model fitted to the mock's step response of each axis."""
    return {axis: fit_axis([step_series(autopilot, mass_scale, axis)], axis) for axis in STEPS}


def hover_truth(mass_scale: float) -> float:
    """The mock's hover thrust: m g / (4 F_max) of the scaled plant."""
    return hover_thrust_norm(mock_plant_params(bundled_vehicle("default").vehicle,
                                               mass_scale=mass_scale))


__all__ = ["euler_enu_from_quat_ned_frd_batch", "hover_truth", "step_series", "truth"]
