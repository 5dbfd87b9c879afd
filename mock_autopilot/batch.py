"""The flight core for N vehicles at once (numpy): what a campaign flies, at scale. Pure.

BatchFlightCore takes over N FlightCores, built and placed as the mock builds them (their
vehicles, PX4 parameters, worlds, estimators and random streams), and steps them in lockstep
with the same order of work as FlightCore.step: the estimator at ESTIMATOR_HZ, PX4's attitude
and rate loops and the mixer at INNER_LOOP_HZ (with the gyro-derivative filter and the
mixer's saturation fed back to the rate integrators), the position controller at
POSITION_LOOP_HZ, then the wind and the plant at PLANT_DT_S. Every piece is the batch form of
the single-vehicle one (quadmodel.batch, quadmodel.wind.BatchWindField,
mock_autopilot.estimator.BatchEstimator, inner_loops.Batch*, position_control.Batch*), so a
vehicle here follows its FlightCore to rounding (tests/test_batch_flight.py).

What it leaves out, being for airborne tracking flights: the ground plane and the land
detector (a vehicle that reaches the ground is reported by ``touched_ground``), battery sag,
motor faults, gusts, estimator events, telemetry's IMU noise and an external force; a core that has any of them is
refused. Every vehicle flies the same kind of request: attitude setpoints (q, yaw rate, thrust)
or full position setpoints (position, velocity, acceleration, yaw, yaw rate).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import fields
from types import SimpleNamespace

import numpy as np
from numpy.typing import NDArray

from mock_autopilot.estimator import BatchEstimator
from mock_autopilot.flight import (DGYRO_CUTOFF_HZ, ESTIMATOR_HZ, INNER_LOOP_HZ, PLANT_DT_S,
                                   POSITION_LOOP_HZ, FlightCore)
from mock_autopilot.inner_loops import BatchAttitudeControl, BatchRateControl
from mock_autopilot.position_control import BatchPositionControl, batch_body_z_to_attitude
from quadmodel.batch import BatchPlant, batch_params
from quadmodel.params import AeroParams, VehicleParams
from quadmodel.wind import BatchWindField

FloatArray = NDArray[np.float64]

_F = np.array([1.0, -1.0, -1.0])  # FLU <-> FRD on (N, 3) stacks


def _stack(objs: Sequence[object], cls: type) -> dict[str, object]:
    """The fields of N dataclasses: equal ones as they are, the others as (N,) arrays (tuples of
    (N,) arrays for tuple fields)."""
    out: dict[str, object] = {}
    for f in fields(cls):  # type: ignore[arg-type]
        values = [getattr(o, f.name) for o in objs]
        if all(v == values[0] for v in values):
            out[f.name] = values[0]
        elif isinstance(values[0], tuple):
            out[f.name] = tuple(np.array(c, dtype=float) for c in zip(*values))
        else:
            out[f.name] = np.array(values, dtype=float)
    return out


class BatchFlightCore:
    """N FlightCores stepped together; read the estimate arrays, step with arrays of requests."""

    def __init__(self, cores: Sequence[FlightCore], mode: str) -> None:
        if mode not in ("attitude", "position"):
            raise ValueError(f"mode must be 'attitude' or 'position', got {mode!r}")
        if not cores:
            raise ValueError("BatchFlightCore needs at least one FlightCore")
        for c in cores:
            p = c.plant
            w = c.world.params
            if c._k != 0 or c._idle or c._req is not None:
                raise ValueError("BatchFlightCore takes over placed, airborne cores not yet "
                                 "stepped (FlightCore.set_pose)")
            if w.power.motor_faults or w.power.battery.thrust_from_voltage or w.wind.gusts:
                raise ValueError("BatchFlightCore has no motor faults, battery sag or gusts")
            if p.thrust_scale != (1.0,) * 4 or any(p.disturbance.force_enu_n):
                raise ValueError("BatchFlightCore has no thrust scale or external force")
            if c._noise:
                raise ValueError("BatchFlightCore has no IMU noise on telemetry (sensor_noise)")
            if p.command_mixer is not p.mixer:
                raise ValueError("BatchFlightCore needs each plant's own mixer")
        self.n = n = len(cores)
        self.mode = mode
        vehicle = _stack([c.vehicle for c in cores], VehicleParams)
        aero = _stack([c.plant.aero for c in cores], AeroParams)
        self.params = batch_params(cores[0].vehicle, **vehicle)
        x0 = np.array([c.plant.x for c in cores])
        self.plant = BatchPlant(self.params, SimpleNamespace(**aero), x0,
                                [np.array(c) for c in zip(*(c.plant.wind_enu_m_s for c in cores))])
        self.plant.forces = np.array([c.plant.forces_list for c in cores])
        self.plant.force_cmd = np.array([c.plant._fcmd for c in cores])
        self.wind = BatchWindField([c.world._wind for c in cores],
                                   np.array([c.plant.wind_enu_m_s for c in cores]))
        self.estimator = BatchEstimator([c._estimator for c in cores])
        e = [c._est for c in cores]
        self.pos_ned_m = np.array([x.pos_ned_m for x in e])
        self.vel_ned_m_s = np.array([x.vel_ned_m_s for x in e])
        self.q_ned_frd = np.array([x.q_ned_frd for x in e])
        self.yaw_rad = np.array([x.yaw_rad for x in e])
        self.rates_frd_rad_s = np.array([x.rates_frd_rad_s for x in e])
        self.acc_ned_m_s2 = np.array([x.acc_ned_m_s2 for x in e])
        self.ground_z_enu_m = np.array([c._ground_z for c in cores])
        self._touched = np.zeros(n, dtype=bool)
        gains = [c.gains for c in cores]
        g0 = gains[0]
        self._att = BatchAttitudeControl(
            np.array([(g.mc_roll_p, g.mc_pitch_p, g.mc_yaw_p) for g in gains]),
            np.array([g.mc_yaw_weight for g in gains]),
            np.array([(g.mc_rollrate_max_rad_s, g.mc_pitchrate_max_rad_s,
                       g.mc_yawrate_max_rad_s) for g in gains]))
        self._rate = BatchRateControl(
            n, np.array([(g.mc_rollrate_p, g.mc_pitchrate_p, g.mc_yawrate_p) for g in gains]),
            np.array([(g.mc_rollrate_i, g.mc_pitchrate_i, g.mc_yawrate_i) for g in gains]),
            np.array([(g.mc_rollrate_d, g.mc_pitchrate_d, g.mc_yawrate_d) for g in gains]),
            np.array([(g.mc_rr_int_lim, g.mc_pr_int_lim, g.mc_yr_int_lim) for g in gains]))
        if mode == "position":
            for g in gains:
                if any(getattr(g, f.name) != getattr(g0, f.name) for f in fields(g)
                       if f.name.startswith("mpc_") and f.name != "mpc_thr_hover"):
                    raise ValueError("BatchFlightCore: the position controller's gains must be "
                                     "the same on every vehicle (MPC_THR_HOVER may differ)")
        self._pos = BatchPositionControl(g0, self.params.gravity_m_s2, n)
        self._hover = np.array([g.mpc_thr_hover for g in gains])
        self._thr_min = g0.mpc_thr_min
        self._u1_per_thrust = np.array([c._u1_per_thrust for c in cores])
        self._u_per_torque = np.array([c._u_per_torque for c in cores])
        self._u_per_torque_frd = self._u_per_torque * _F
        self._since_est = cores[0]._since_est
        self._since_inner = cores[0]._since_inner
        self._since_pos = cores[0]._since_pos
        self._est_period = 1.0 / ESTIMATOR_HZ
        self._inner_period = 1.0 / INNER_LOOP_HZ
        self._pos_period = 1.0 / POSITION_LOOP_HZ
        self._rates_prev: FloatArray | None = None
        self._ang_acc = np.zeros((n, 3))
        self._v_prev: list[FloatArray] = []
        self._dt_prev = 0.0
        self._sp: tuple[FloatArray, ...] | None = None  # the request now in force
        self._att_sp: tuple[FloatArray, FloatArray, FloatArray] | None = None  # q, yawspeed, T
        self.t_s = cores[0].t_s

    # --- public API ---------------------------------------------------------------------------

    @property
    def x(self) -> FloatArray:
        """(N, 12) true states (the paper's, ENU/FLU)."""
        return self.plant.state

    @property
    def touched_ground(self) -> FloatArray:
        """(N,) True where a vehicle has reached its home altitude since it was taken over (a
        plant step that ends at or below it: where the single core's ground would have stopped
        it, FlightCore.last_ground_contact_s)."""
        return self._touched

    def step(self, dt_s: float, *request: FloatArray) -> None:
        """Advance dt_s under one request per vehicle, as (N, ...) arrays.

        attitude mode: q_ned_frd (N, 4), yaw_rate_rad_s (N,) (NED, a feed-forward), thrust (N,);
        position mode: pos_ned_m, vel_ned_m_s, acc_ned_m_s2 (N, 3), yaw_rad, yaw_rate_rad_s (N,).
        Requests are used as given (the app's setpoints are finite by construction)."""
        n = max(1, math.ceil(dt_s / PLANT_DT_S - 1e-9))
        h = dt_s / n
        if self.mode == "attitude":
            q, yaw_rate, thrust = request
            norm = np.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2]
                           + q[:, 3] * q[:, 3])
            self._att_sp = (q / norm[:, None], np.asarray(yaw_rate, dtype=float),
                            np.clip(thrust, 0.0, 1.0))
        else:
            if self._sp is None:  # entering position control: its integrators start at zero
                self._pos.vel_int[:] = 0.0
                self._since_pos = self._pos_period
            self._sp = request
        due = self._inner_period - 1e-9
        est_due = self._est_period - 1e-9
        plant = self.plant
        for _ in range(n):
            self._since_est += h
            if self._since_est >= est_due:
                self._since_est = 0.0
                self._estimate()
            self._since_inner += h
            self._since_pos += h
            if self._since_inner >= due:
                self._inner()
            plant.wind[:] = self.wind.step()
            self._v_prev, self._dt_prev = plant.x[3:6], h
            plant.advance(h)
            self._touched |= plant.x[2] <= self.ground_z_enu_m
            self.t_s += h

    # --- internals ----------------------------------------------------------------------------

    def _estimate(self) -> None:
        x = self.plant.x
        pos = np.stack((x[1], x[0], -x[2]), axis=1)
        vel = np.stack((x[4], x[3], -x[5]), axis=1)
        eul = np.stack((x[6], -x[7], math.pi / 2 - x[8]), axis=1)
        rates = np.stack((x[9], -x[10], -x[11]), axis=1)
        (self.pos_ned_m, self.vel_ned_m_s, self.q_ned_frd, self.yaw_rad,
         self.rates_frd_rad_s, self.acc_ned_m_s2) = self.estimator.update(pos, vel, eul, rates)

    def _inner(self) -> None:
        dt = self._since_inner
        self._since_inner = 0.0
        rates = self.rates_frd_rad_s
        if self._rates_prev is not None:  # filtered derivative of the gyro (rate D term)
            a = dt / (dt + 1.0 / (2.0 * math.pi * DGYRO_CUTOFF_HZ))
            self._ang_acc = self._ang_acc + a * ((rates - self._rates_prev) / dt - self._ang_acc)
        self._rates_prev = rates
        if self.mode == "position" and self._since_pos >= self._pos_period - 1e-9:
            self._att_sp = self._position_loop(self._since_pos)
            self._since_pos = 0.0
        assert self._att_sp is not None
        q_sp, yawspeed, thrust = self._att_sp
        rate_sp = self._att.update(self.q_ned_frd, q_sp, yawspeed)
        torque = self._rate.update(rates, rate_sp, self._ang_acc, dt,
                                   np.zeros(self.n, dtype=bool))
        self._actuate(thrust, torque)

    def _actuate(self, thrust: FloatArray, torque_frd: FloatArray) -> None:
        u = np.empty((self.n, 4))
        u[:, 0] = thrust * self._u1_per_thrust
        u[:, 1:] = torque_frd * self._u_per_torque_frd
        plant = self.plant
        plant.command(u)
        sat = plant.saturated
        rate = self._rate
        if not sat.any():
            rate.sat_pos[:] = False
            rate.sat_neg[:] = False
            return
        ach = np.einsum("nij,nj->ni", plant.mixer.matrix, plant.force_cmd)
        lim = (ach[:, 1:] - u[:, 1:]) * _F
        eps = 1e-6 * self._u_per_torque
        # achieved below the request: no more positive torque to give on that axis
        rate.sat_pos = sat[:, None] & (lim < -eps)
        rate.sat_neg = sat[:, None] & (lim > eps)

    def _position_loop(self, dt: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """PX4 mc_pos_control on every vehicle, airborne (FlightCore._position_loop)."""
        assert self._sp is not None
        sp_pos, sp_vel, sp_acc, sp_yaw, sp_yawrate = self._sp
        if self._dt_prev > 0.0:  # the mean acceleration over the last plant step (Plant's)
            k = 1.0 / self._dt_prev
            x, v0 = self.plant.x, self._v_prev
            acc = np.stack(((x[4] - v0[1]) * k, (x[3] - v0[0]) * k, -((x[5] - v0[2]) * k)), 1)
        else:
            acc = np.zeros((self.n, 3))
        # EKF2's acceleration where a filter runs (NaN: the truth preset, the plant's)
        acc = np.where(np.isnan(self.acc_ned_m_s2), acc, self.acc_ned_m_s2)
        yaw_sp = np.where(np.isfinite(sp_yaw), sp_yaw, self.yaw_rad)
        yawspeed = np.where(np.isfinite(sp_yawrate), sp_yawrate, 0.0)
        g = self._pos.gains
        vel_sp = self._pos.velocity_setpoint(self.pos_ned_m, sp_pos, sp_vel,
                                             g.mpc_z_vel_max_up_m_s, g.mpc_z_vel_max_dn_m_s)
        thr = self._pos.thrust(vel_sp, self.vel_ned_m_s, acc, sp_acc, dt, self._hover,
                               self._thr_min, integrate=True)
        coll = np.sqrt(thr[:, 0] * thr[:, 0] + thr[:, 1] * thr[:, 1] + thr[:, 2] * thr[:, 2])
        body_z = np.where((coll > 0.0)[:, None], -thr, np.array([0.0, 0.0, 1.0]))
        return batch_body_z_to_attitude(body_z, yaw_sp), yawspeed, np.minimum(coll, 1.0)
