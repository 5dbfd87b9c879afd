"""A kinematic stand-in for mock_autopilot.flight.FlightCore, for state-machine tests.

It honours the FlightCore contract (constructor, step, state, landed,
reset_integrators, a gains attribute) with
a point mass: attitude requests give vertical acceleration g (thrust / hover - 1), position
requests a first-order velocity response. It never models attitude.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mock_autopilot.flight import (AttitudeTarget, ControlRequest, FlightGains, FlightState, Idle,
                                   PositionTarget)

G = 9.81


class FakeCore:
    def __init__(self, vehicle: Any, gains: FlightGains, disturbance: Any, rng: Any,
                 home_pos_ned_m: Any = (0.0, 0.0, 0.0), sensor_noise: bool = False) -> None:
        self.gains = gains
        self.pos = np.array(home_pos_ned_m, dtype=float)
        self.vel = np.zeros(3)
        self.t = 0.0
        self.thrust = 0.0
        self.q = np.array([1.0, 0.0, 0.0, 0.0])
        self.resets = 0
        self.requests: list[ControlRequest] = []
        self._still_s = 0.0

    @property
    def state(self) -> FlightState:
        on_ground = self.pos[2] >= -1e-3
        return FlightState(self.t, self.pos.copy(), self.vel.copy(), self.q.copy(),
                           np.zeros(3), np.array([0.0, 0.0, -G]), self.thrust, np.zeros(4),
                           on_ground and self._still_s > 0.1, bool(on_ground))

    @property
    def landed(self) -> bool:
        return self.state.landed

    @property
    def attitude_setpoint(self) -> tuple[Any, float] | None:
        return None  # no attitude modelled

    def reset_integrators(self) -> None:
        self.resets += 1

    def step(self, dt_s: float, request: ControlRequest) -> None:
        self.t += dt_s
        acc = np.zeros(3)
        if isinstance(request, Idle):
            self.thrust = 0.0
            acc[2] = G
        elif isinstance(request, AttitudeTarget):
            self.thrust = request.thrust_norm
            acc[2] = G * (1.0 - request.thrust_norm / self.gains.mpc_thr_hover)
        elif isinstance(request, PositionTarget):
            cmd = np.zeros(3)
            for i in range(3):
                p, v = request.pos_ned_m[i], request.vel_ned_m_s[i]
                cmd[i] = (1.0 * (p - self.pos[i]) if math.isfinite(p) else 0.0) + (
                    v if math.isfinite(v) else 0.0)
            acc = (cmd - self.vel) / 0.2
            self.thrust = self.gains.mpc_thr_hover
        self.vel += acc * dt_s
        self.pos += self.vel * dt_s
        if self.pos[2] >= 0.0 and self.vel[2] > 0.0:
            self.pos[2] = 0.0
            self.vel[:] = 0.0
        moving = float(np.linalg.norm(self.vel)) > 0.05
        self._still_s = 0.0 if moving or self.pos[2] < -1e-3 else self._still_s + dt_s
