"""The offboard loop's per-step paths on plain floats equal the numpy code they replaced (frozen
in tests/legacy/loop.py) to 1e-12: frames, the estimate from ODOMETRY, the setpoint limits and
setpoints, and the delay predictor. Seeded random inputs, including the edges (headings across
pi and far from zero, saturated commands, the body-frame velocity of PX4 <= 1.13)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from offboard.app import flight_weights
from offboard.design import Design, DesignModel
from offboard.estimate import EstimateTracker
from offboard.predictor import STEP_S, DelayPredictor
from offboard.setpoints import hold_setpoint, make_setpoint, setpoint_limits
from quadmodel import VehicleFile
from quadmodel import frames as F
from legacy import loop as old

TOL = 1e-12
RNG_SEED = 12


def close(a, b, tol: float = TOL) -> bool:  # type: ignore[no-untyped-def]
    return bool(np.max(np.abs(np.asarray(a, dtype=float) - np.asarray(b, dtype=float))) <= tol)


def test_frames_on_floats_equal_the_matrix_forms() -> None:
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(3000):
        q = rng.normal(size=4) * rng.uniform(0.5, 3.0)
        assert close(F.euler_enu_from_quat_ned_frd(q), old.euler_enu_from_quat_ned_frd(q))
        assert close(F.euler_enu_from_quat_ned_frd(tuple(q)),
                     old.euler_enu_from_quat_ned_frd(q))
        e = (rng.uniform(-math.pi, math.pi), rng.uniform(-1.5, 1.5), rng.uniform(-10, 10))
        assert close(F.quat_ned_frd_from_euler_enu_tuple(*e), old.quat_ned_frd_from_euler_enu(*e))
        a = float(rng.normal() * rng.choice([1.0, 10.0, 1e3, 1e6]))
        assert F.wrap_pi_float(a) == float(F.wrap_pi(a))
    for a in (math.pi, -math.pi, 3 * math.pi, -3 * math.pi, 0.0, 2 * math.pi, 1e-300):
        assert F.wrap_pi_float(a) == float(F.wrap_pi(a))
    with pytest.raises(ValueError, match="quaternion"):
        F.euler_enu_from_quat_ned_frd((0.0, 0.0, 0.0, 0.0))


def odometry(t_us: int, a: np.ndarray, child: int) -> M.MAVLink_odometry_message:
    return M.MAVLink_odometry_message(t_us, M.MAV_FRAME_LOCAL_NED, child, *a[0:3],
                                      list(a[6:10]), *a[3:6], *a[10:13],
                                      [float("nan")] * 21, [float("nan")] * 21, 0, 0, 100)


@pytest.mark.parametrize("child", [M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD])
def test_the_estimate_equals_the_array_conversion(child: int) -> None:
    rng = np.random.default_rng(RNG_SEED + child)
    tracker = EstimateTracker()
    prev_psi = None
    psi_ned = 0.0
    for k in range(2000):
        psi_ned += rng.normal(0.0, 0.8)  # turns far past +-pi: the heading is continued
        q = F.quat_from_euler_ned_batch(np.array([rng.normal(0, 0.3)]),
                                        np.array([rng.normal(0, 0.3)]), np.array([psi_ned]))[0]
        a = np.concatenate([rng.normal(0, 20, 3), rng.normal(0, 5, 3),
                            q * rng.uniform(0.8, 1.2), rng.normal(0, 2, 3)]).astype(np.float32)
        msg = odometry(1000 * (k + 1), a.astype(float), child)
        msg = M.MAVLink(None).decode(bytearray(msg.pack(M.MAVLink(None, 1, 1))))  # as received
        est = tracker.update(msg)
        assert est is not None
        x_old, q_old = old.odometry_state(msg, prev_psi)
        assert close(est.x, x_old) and close(est.xs, x_old) and close(est.q_ned_frd, q_old)
        prev_psi = float(x_old[8])


def test_limits_and_setpoints_equal_the_array_forms() -> None:
    rng = np.random.default_rng(RNG_SEED)
    g, hover, tilt = 9.81, 0.43, math.radians(35.0)
    for _ in range(3000):
        u = [g * rng.uniform(-0.5, 3.0), *rng.normal(0.0, 0.8, 2), rng.normal(0.0, 10.0)]
        for kind in ("attitude", "rates"):
            lim, clipped = setpoint_limits(u, kind, g, hover, tilt)
            lim_old, clipped_old = old.setpoint_limits(u, kind, g, hover, tilt)
            assert close(lim, lim_old, 0.0) and clipped == clipped_old
            for heading in (None, float(rng.normal(0.0, 10.0))):
                if kind == "rates" and heading is not None:
                    continue
                sp = make_setpoint(kind, lim, hover, g, heading_rad=heading)
                mask, q, rates, thrust = old.make_setpoint(kind, lim, hover, g, heading)
                assert sp.type_mask == mask and close(sp.q_ned_frd, q)
                assert close(sp.rates_frd_rad_s, rates, 0.0) and sp.thrust_norm == thrust
    sp = hold_setpoint(np.array([0.5, 0.5, 0.5, 0.5]), hover, 2.0 / hover)
    assert sp.q_ned_frd == (0.5, 0.5, 0.5, 0.5) and sp.thrust_norm == 1.0
    assert setpoint_limits([math.nan, 0.0, 0.0, 0.0], "attitude", g, hover, tilt)[1]


@pytest.mark.parametrize("symmetric", [True, False])
def test_the_prediction_equals_the_matrix_rotation(vehicle_file: VehicleFile,
                                                   symmetric: bool) -> None:
    """On the rotation identity (one discretization turned to each heading) and without it
    (Ktx != Kty: a discretization per heading bucket, no rotation)."""
    vehicle = vehicle_file.design_vehicle
    if not symmetric:
        ktx, kty, ktz = vehicle.trans_drag_n_s_m
        vehicle = replace(vehicle, trans_drag_n_s_m=(ktx, 1.5 * kty + 0.05, ktz))
    design = Design(DesignModel("attitude", vehicle, vehicle_file.inner_loop),
                    flight_weights("attitude"))
    assert design.rotation_exact == symmetric
    p = DelayPredictor(design)
    rng = np.random.default_rng(RNG_SEED)
    for k in range(300):
        t = 0.01 * k
        p.command_sent(t, np.array([9.81 + rng.normal(0, 0.5), *rng.normal(0, 0.05, 2),
                                    rng.normal(0, 8.0)]))
        x = np.concatenate([rng.normal(0, 10, 3), rng.normal(0, 3, 3), rng.normal(0, 0.2, 2),
                            [rng.normal(0, 20.0)], rng.normal(0, 1, 3)])
        delay = float(rng.uniform(0.0, 0.6))
        got = p.predict(x.tolist(), t, delay)
        want = old.predict(p, x, t, delay)
        assert close(got, want, TOL * max(1.0, float(np.abs(want).max())))


def test_the_prediction_with_irregular_commands_equals_the_step_by_step_one(
        vehicle_file: VehicleFile) -> None:
    """Commands at jittered intervals (some closer than a 5 ms step, some gaps of 50 ms) and
    jittered delays: every pattern of command changes, against the step-by-step code; the
    kept matrices are one per number of steps, not one per pattern."""
    design = Design(DesignModel("attitude", vehicle_file.design_vehicle,
                                vehicle_file.inner_loop), flight_weights("attitude"))
    p = DelayPredictor(design)
    rng = np.random.default_rng(RNG_SEED + 1)
    t, steps_seen = 0.0, set()
    for _ in range(600):
        t += float(rng.choice([rng.uniform(0.0005, 0.004), rng.uniform(0.008, 0.012), 0.05],
                              p=[0.3, 0.65, 0.05]))
        p.command_sent(t, np.array([9.81 + rng.normal(0, 0.5), *rng.normal(0, 0.05, 2),
                                    rng.normal(0, 4.0)]))
        x = np.concatenate([rng.normal(0, 10, 3), rng.normal(0, 3, 3), rng.normal(0, 0.2, 2),
                            [rng.normal(0, 4.0)], rng.normal(0, 1, 3)])
        delay = max(0.0, 0.1 + float(rng.normal(0, 0.02)))
        t_est = t + float(rng.uniform(0.0, 0.003))
        steps_seen.add(int(delay / STEP_S + 0.5))
        got = p.predict_floats(x.tolist(), t_est, delay)
        want = old.predict(p, x, t_est, delay)
        assert close(got, want, TOL * max(1.0, float(np.abs(want).max())))
    assert 1 <= len(p._stacked) <= len(steps_seen)
