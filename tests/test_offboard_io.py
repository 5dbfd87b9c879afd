"""The app's MAVLink edges: telemetry -> the paper's state, and u -> SET_ATTITUDE_TARGET.

Pinned against PX4's conventions (NED/FRD, quaternion w first, FRD -> NED) and pymavlink's
wire encoding, not only round trips, so a symmetric frame bug cannot hide.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from offboard.estimate import EstimateTracker
from offboard.setpoints import MASK_IGNORE_ATTITUDE, MASK_IGNORE_RATES, make_setpoint, thrust_norm
from quadmodel import state as S
from quadmodel.frames import rot_from_quat

G = 9.81
NAN = math.nan


def odometry(t_us: int, pos=(1.0, 2.0, -3.0), vel=(0.5, -0.25, -1.0), q=(1.0, 0.0, 0.0, 0.0),
             rates=(0.1, 0.2, 0.3), child=M.MAV_FRAME_LOCAL_NED) -> M.MAVLink_odometry_message:
    msg = M.MAVLink_odometry_message(t_us, M.MAV_FRAME_LOCAL_NED, child, *pos, list(q), *vel,
                                     *rates, [NAN] * 21, [NAN] * 21, 0, 0, 100)
    wire = msg.pack(M.MAVLink(None, 1, 1))
    return M.MAVLink(None).decode(bytearray(wire))  # through the real codec


def quat_yaw_ned(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def test_odometry_becomes_the_paper_state() -> None:
    est = EstimateTracker().update(odometry(2_000_000))
    assert est is not None and est.t_s == pytest.approx(2.0)
    x = est.x
    assert x[S.POS] == pytest.approx([2.0, 1.0, 3.0])  # NED (1, 2, -3) is 3 m up, 1 m north
    assert x[S.VEL] == pytest.approx([-0.25, 0.5, 1.0])
    assert x[S.RATES] == pytest.approx([0.1, -0.2, -0.3])  # FRD -> FLU
    assert x[S.PSI] == pytest.approx(math.pi / 2)  # NED yaw 0 faces north = ENU yaw pi/2
    assert x[S.PHI] == pytest.approx(0.0) and x[S.THETA] == pytest.approx(0.0)


def test_heading_east_and_body_frame_velocity() -> None:
    q = quat_yaw_ned(math.pi / 2)  # facing east
    est = EstimateTracker().update(odometry(1000, vel=(2.0, 0.0, 0.0), q=q,
                                            child=M.MAV_FRAME_BODY_FRD))
    assert est is not None
    assert est.x[S.PSI] == pytest.approx(0.0, abs=1e-9)
    assert est.x[S.VEL] == pytest.approx([2.0, 0.0, 0.0], abs=1e-9)  # forward = east


def test_non_finite_and_stale_samples_are_rejected() -> None:
    tracker = EstimateTracker()
    assert tracker.update(odometry(1000, pos=(NAN, 0.0, 0.0))) is None
    assert tracker.update(odometry(1000, q=(0.0, 0.0, 0.0, 0.0))) is None
    assert tracker.rejected == 2
    assert tracker.update(odometry(5000)) is not None
    assert tracker.update(odometry(4000)) is None  # older than the last one
    assert tracker.update(odometry(5000)) is None  # duplicate


def test_heading_is_unwrapped_across_pi() -> None:
    tracker = EstimateTracker()
    headings = []
    for i, yaw_ned in enumerate(np.linspace(0.0, -4 * math.pi, 60)):  # turning left (ENU +)
        est = tracker.update(odometry(1000 * (i + 1), q=quat_yaw_ned(float(yaw_ned))))
        assert est is not None
        headings.append(est.x[S.PSI])
    assert np.all(np.diff(headings) > 0)
    assert headings[-1] - headings[0] == pytest.approx(4 * math.pi)


def test_local_position_with_attitude_quaternion() -> None:
    tracker = EstimateTracker()
    lpn = M.MAVLink_local_position_ned_message(100, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0)
    assert tracker.update(lpn) is None  # no attitude yet
    tracker.update(M.MAVLink_attitude_quaternion_message(90, 1, 0, 0, 0, 0.0, 0.0, 0.0, [0] * 4))
    est = tracker.update(M.MAVLink_local_position_ned_message(110, 1.0, 2.0, -3.0, 0, 0, 0))
    assert est is not None and est.x[S.Z] == pytest.approx(3.0)


def test_attitude_setpoint_follows_px4_conventions() -> None:
    # The paper's theta > 0 pitches the nose down (Eq. 1: it accelerates along +x of the heading).
    sp = make_setpoint("attitude", np.array([G, 0.0, 0.2, math.pi / 2]), 0.5, G)
    assert sp.type_mask == MASK_IGNORE_RATES
    assert sp.thrust_norm == pytest.approx(0.5)
    r_ned_frd = rot_from_quat(sp.q_ned_frd)
    forward_ned = r_ned_frd @ np.array([1.0, 0.0, 0.0])
    assert forward_ned[0] > 0.9  # ENU yaw pi/2 faces north
    assert forward_ned[2] == pytest.approx(math.sin(0.2))  # nose down: forward points down
    thrust_ned = r_ned_frd @ np.array([0.0, 0.0, -1.0])  # thrust along body -z (FRD)
    assert thrust_ned[0] > 0.15  # tilted to accelerate north
    wire = M.MAVLink_set_attitude_target_message(0, 1, 1, sp.type_mask, list(sp.q_ned_frd),
                                                 0, 0, 0, sp.thrust_norm).pack(M.MAVLink(None))
    back = M.MAVLink(None).decode(bytearray(wire))
    assert back.q[0] == pytest.approx(sp.q_ned_frd[0], abs=1e-6)  # w first on the wire


def test_rates_setpoint_and_thrust_limits() -> None:
    sp = make_setpoint("rates", np.array([2 * G, 0.1, 0.2, 0.3]), 0.6, G)
    assert sp.type_mask == MASK_IGNORE_ATTITUDE
    assert sp.rates_frd_rad_s == pytest.approx([0.1, -0.2, -0.3])
    assert sp.thrust_norm == 1.0  # 1.2 clipped
    assert thrust_norm(-3.0, 0.5, G) == 0.0
    with pytest.raises(ValueError, match="non-finite"):
        make_setpoint("attitude", np.array([G, NAN, 0.0, 0.0]), 0.5, G)
    with pytest.raises(ValueError):
        make_setpoint("torque", np.array([G, 0.0, 0.0, 0.0]), 0.5, G)
