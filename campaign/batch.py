"""Many in-process flights at once: the campaign's simulator. Pure.

fly_cases flies N cases of one controller together, as fly_case flies one: each case's mock
core is built and placed by the same ``prepare``, then all of them are taken over by the
mock's BatchFlightCore and driven at the control rate by the batch forms of the app's pieces
(BatchLqi with the app's limits, BatchDelayPredictor, the setpoint conversion), each vehicle
with its own link delay. A vehicle's metrics equal its fly_case's to rounding
(tests/test_batch_flight.py); a case that cannot be built is a result, as in fly_case.
What the batch core leaves out (the ground, the land detector) is in mock_autopilot.batch: a
vehicle that reaches the ground fails there, as in fly_case.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from campaign.inprocess import (MAX_TILT_RAD, CaseConfig, Prepared, ground_reason, lost_reason,
                                outcome, prepare)
from mock_autopilot.batch import BatchFlightCore
from offboard.controller import BatchLqi
from offboard.estimate import paper_state_batch
from offboard.predictor import BatchDelayPredictor
from offboard.setpoints import position_setpoint
from quadmodel import state as S
from quadmodel.frames import quat_ned_frd_from_euler_enu_batch, tilt_at_heading_batch

_TRACKED = list(S.TRACKED)


def fly_cases(cases: Sequence[CaseConfig], weights: Any = None) -> list[dict[str, Any]]:
    """Fly ``cases`` (one controller, trajectory, duration, control rate and vehicle file)
    together; their results in order."""
    if not cases:
        return []
    c0 = cases[0]
    for c in cases:
        if (c.controller, c.trajectory, c.duration_s, c.control_rate_hz, c.vehicle) != (
                c0.controller, c0.trajectory, c0.duration_s, c0.control_rate_hz, c0.vehicle):
            raise ValueError("fly_cases flies cases of one controller, trajectory, duration, "
                             "control rate and vehicle file")
    results: list[dict[str, Any] | None] = [None] * len(cases)
    ready: list[tuple[int, Prepared]] = []
    for i, c in enumerate(cases):
        try:
            ready.append((i, prepare(c, weights)))
        except (ValueError, ArithmeticError) as exc:  # a plant that cannot fly
            results[i] = {"ok": False, "reason": f"{type(exc).__name__}: {exc}",
                          "rmse_m": None, "max_error_m": None, "rmse_est_m": None}
    if ready:
        max_error = np.array([cases[i].max_error_m for i, _ in ready])
        for i, r in zip([i for i, _ in ready], _fly([p for _, p in ready], c0, max_error)):
            results[i] = r
    return results  # type: ignore[return-value]


def _fly(prepared: list[Prepared], case: CaseConfig, max_error_m: np.ndarray
         ) -> list[dict[str, Any]]:
    n = len(prepared)
    p0 = prepared[0]
    design, plan, dt = p0.design, p0.plan, p0.dt_s
    position = case.controller == "position"
    core = BatchFlightCore([p.core for p in prepared], "position" if position else "attitude")
    g = case.vehicle.vehicle.gravity_m_s2
    hover = np.array([p.hover_thrust for p in prepared])
    ctl = BatchLqi(design, n, hover_thrust=hover, max_tilt_rad=MAX_TILT_RAD, feedforward=True)
    n_delay = np.array([p.n_delay for p in prepared])
    delay = n_delay * dt
    predictor = BatchDelayPredictor(design, delay) if not position and delay.any() else None
    delays, group = np.unique(delay, return_inverse=True)
    cols = np.arange(n)
    # what the link holds: the requests of the last n_delay + 1 periods, per vehicle
    depth = int(n_delay.max()) + 1
    if position:
        held = [np.zeros((depth, n, 3)) for _ in range(3)] + [np.zeros((depth, n))
                                                               for _ in range(2)]
    else:
        held = [np.zeros((depth, n, 4)), np.zeros((depth, n)), np.zeros((depth, n))]
    no_metrics = np.zeros(n, dtype=bool)
    t1 = plan.track_start_s
    steps = int(math.ceil((plan.end_s - t1) / dt))
    n_rec = sum(1 for k in range(steps) if t1 + k * dt <= plan.track.stop_s)
    ts = np.empty(n_rec)
    refs = np.empty((n_rec, S.N_STATES))
    rec_true = np.empty((n_rec, n, 4))
    rec_est = np.empty((n_rec, n, 4))
    alive = np.ones(n, dtype=bool)
    n_samples = np.full(n, n_rec)
    reasons = ["flight complete"] * n
    hover_u = np.tile([g, 0.0, 0.0, 0.0], (n, 1))
    with np.errstate(all="ignore"):  # a diverging vehicle is a result, not a warning
        for k in range(steps):
            t = t1 + k * dt
            x = paper_state_batch(core.pos_ned_m, core.vel_ned_m_s, core.q_ned_frd,
                                  core.rates_frd_rad_s)
            ref = plan.track.sample(t)
            x_ref = ctl.reference(ref)[0]
            if position:
                sp = position_setpoint(ref.pos_enu_m, ref.vel_enu_m_s, ref.acc_enu_m_s2,
                                       float(ref.yaw_rad), float(ref.yaw_rate_rad_s))
                request: list[Any] = [np.broadcast_to(sp.pos_ned_m, (n, 3)),
                                      np.broadcast_to(sp.vel_ned_m_s, (n, 3)),
                                      np.broadcast_to(sp.acc_ned_m_s2, (n, 3)),
                                      np.full(n, sp.yaw_rad), np.full(n, sp.yaw_rate_rad_s)]
            else:
                x_ctl = x  # the state the control acts on, whose heading its tilt refers to
                if predictor is not None:  # as the app: act on the state the setpoint will meet
                    xr, us = ctl.references(plan.track.sample(t + delays))
                    x_ctl = predictor.predict(x, t)
                    u, _, _ = ctl.update(t, x_ctl, (xr[group], us[group]))
                    predictor.command_sent(t, u)
                else:
                    u, _, _ = ctl.update(t, x, ref)
                bad = ~np.all(np.isfinite(u), axis=1)
                if bad.any():  # the app makes no setpoint of a non-finite control
                    for v in np.flatnonzero(bad & alive):
                        alive[v] = False
                        n_samples[v] = min(k, n_rec)
                        no_metrics[v] = True
                        reasons[v] = (f"ValueError: non-finite control {u[v].tolist()}: "
                                      "no setpoint made")
                    u = np.where(bad[:, None], hover_u, u)
                heading = np.where(bad, u[:, 3], x_ctl[:, S.PSI])  # a lost one: hover, level
                phi, theta = tilt_at_heading_batch(u[:, 1], u[:, 2], heading, u[:, 3])
                request = [quat_ned_frd_from_euler_enu_batch(np.column_stack((phi, theta,
                                                                              u[:, 3]))),
                           np.zeros(n),
                           np.clip(hover * u[:, 0] / g, 0.0, 1.0)]
            xt = core.x
            if k < n_rec:
                ts[k] = t
                refs[k] = x_ref
                rec_true[k] = xt[:, _TRACKED]
                rec_est[k] = x[:, _TRACKED]
            diverged = alive & ~np.all(np.isfinite(xt), axis=1)
            for v in np.flatnonzero(diverged):  # as the single plant: it raises, no metrics
                alive[v] = False
                no_metrics[v] = True
                reasons[v] = "FloatingPointError: the state became non-finite"
            err = np.sqrt(np.sum((xt[:, S.POS] - x_ref[S.POS]) ** 2, axis=1))
            lost = alive & ~(np.isfinite(err) & (err <= max_error_m))
            ground = alive & ~lost & core.touched_ground
            for v in np.flatnonzero(lost | ground):
                alive[v] = False
                n_samples[v] = min(k + 1, n_rec)
                reasons[v] = (lost_reason(t - t1, float(err[v])) if lost[v] else
                              ground_reason(t - t1))
            if not alive.any():
                break
            slot = k % depth
            for h, r in zip(held, request):
                h[slot] = r
            act = np.maximum(k - n_delay, 0) % depth
            core.step(dt, *[h[act, cols] for h in held])
    out = []
    for v in range(n):
        if no_metrics[v]:  # as fly_case: the flight stops on an error, no metrics
            out.append({"ok": False, "reason": reasons[v], "rmse_m": None, "max_error_m": None,
                        "rmse_est_m": None})
            continue
        m = n_samples[v]
        x_true = np.zeros((m, S.N_STATES))
        x_est = np.zeros((m, S.N_STATES))
        x_true[:, _TRACKED] = rec_true[:m, v]
        x_est[:, _TRACKED] = rec_est[:m, v]
        out.append(outcome(reasons[v] == "flight complete", reasons[v], ts[:m], x_true,
                           x_est, refs[:m]))
    return out
