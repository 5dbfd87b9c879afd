"""Frame and angle conventions: ENU/FLU (paper) <-> NED/FRD (MAVLink), quaternions, wrapping."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadmodel import frames as F

prop = settings(deadline=None, max_examples=60, derandomize=True)


def real(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


vec3 = st.tuples(real(-100, 100), real(-100, 100), real(-100, 100))
euler = st.tuples(real(-math.pi + 1e-6, math.pi), real(-1.5, 1.5), real(-math.pi + 1e-6, math.pi))


def angle_close(a: float, b: float, tol: float = 1e-9) -> bool:
    return abs(float(F.wrap_pi(a - b))) < tol


# --- wrapping --------------------------------------------------------------------------------


@prop
@given(a=real(-1e3, 1e3))
def test_wrap_pi_range_offset_and_idempotence(a: float) -> None:
    w = float(F.wrap_pi(a))
    assert -math.pi < w <= math.pi
    k = (a - w) / (2 * math.pi)
    assert abs(k - round(k)) < 1e-9  # differs by whole turns
    assert float(F.wrap_pi(w)) == pytest.approx(w, abs=1e-12)


def test_wrap_pi_edges() -> None:
    assert float(F.wrap_pi(math.pi)) == pytest.approx(math.pi)
    assert float(F.wrap_pi(-math.pi)) == pytest.approx(math.pi)  # -pi is outside (-pi, pi]
    assert float(F.wrap_pi(3 * math.pi)) == pytest.approx(math.pi)
    assert float(F.wrap_pi(0.0)) == 0.0
    assert float(F.wrap_pi(2 * math.pi + 0.1)) == pytest.approx(0.1)
    assert float(F.wrap_pi(-2 * math.pi - 0.1)) == pytest.approx(-0.1)
    arr = F.wrap_pi(np.array([0.5, 7.0, -7.0]))
    np.testing.assert_allclose(arr, [0.5, 7.0 - 2 * math.pi, -7.0 + 2 * math.pi])


@pytest.mark.parametrize("a", [np.nextafter(math.pi, 4.0), np.nextafter(3 * math.pi, 10.0),
                               np.nextafter(-math.pi, -4.0), -1e-300, 1e-300])
def test_wrap_edges_where_mod_rounds_to_a_full_turn(a: float) -> None:
    w = float(F.wrap_pi(a))
    assert -math.pi < w <= math.pi
    assert angle_close(w, a)
    w2 = float(F.wrap_2pi(a))
    assert 0.0 <= w2 < 2 * math.pi
    assert angle_close(w2, a)


@prop
@given(a=real(-1e3, 1e3))
def test_wrap_2pi_range(a: float) -> None:
    w = float(F.wrap_2pi(a))
    assert 0.0 <= w < 2 * math.pi
    assert angle_close(w, a)


# --- vector frames ---------------------------------------------------------------------------


@prop
@given(v=vec3)
def test_enu_ned_and_flu_frd_round_trips(v: tuple[float, float, float]) -> None:
    np.testing.assert_array_equal(F.ned_to_enu(F.enu_to_ned(v)), v)
    np.testing.assert_array_equal(F.enu_to_ned(F.ned_to_enu(v)), v)
    np.testing.assert_array_equal(F.frd_to_flu(F.flu_to_frd(v)), v)
    # lengths are preserved
    assert np.linalg.norm(F.enu_to_ned(v)) == pytest.approx(np.linalg.norm(v))


def test_axis_mapping() -> None:
    np.testing.assert_array_equal(F.enu_to_ned([1, 0, 0]), [0, 1, 0])  # east
    np.testing.assert_array_equal(F.enu_to_ned([0, 1, 0]), [1, 0, 0])  # north
    np.testing.assert_array_equal(F.enu_to_ned([0, 0, 1]), [0, 0, -1])  # up
    np.testing.assert_array_equal(F.flu_to_frd([1, 2, 3]), [1, -2, -3])
    stack = np.arange(12.0).reshape(4, 3)
    np.testing.assert_array_equal(F.ned_to_enu(F.enu_to_ned(stack)), stack)
    np.testing.assert_array_equal(F.enu_to_ned(stack)[:, 0], stack[:, 1])


@prop
@given(yaw=real(-10, 10))
def test_yaw_conversion_round_trip(yaw: float) -> None:
    assert float(F.yaw_ned_to_enu(F.yaw_enu_to_ned(yaw))) == pytest.approx(yaw, abs=1e-12)


# --- rotations and quaternions ---------------------------------------------------------------


@prop
@given(e=euler)
def test_rotation_euler_round_trip(e: tuple[float, float, float]) -> None:
    rot = F.rot_enu_from_flu(*e)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    back = F.euler_from_rot(rot)
    for a, b in zip(back, e):
        assert angle_close(a, b, 1e-8)


@prop
@given(e=euler)
def test_quaternion_rotation_round_trip(e: tuple[float, float, float]) -> None:
    rot = F.rot_enu_from_flu(*e)
    q = F.quat_from_rot(rot)
    assert np.linalg.norm(q) == pytest.approx(1.0)
    assert q[0] >= 0.0
    np.testing.assert_allclose(F.rot_from_quat(q), rot, atol=1e-12)


@prop
@given(q=st.tuples(real(-1, 1), real(-1, 1), real(-1, 1), real(-1, 1)).filter(
    lambda q: np.linalg.norm(q) > 0.1))
def test_quaternion_from_its_rotation(q: tuple[float, float, float, float]) -> None:
    qn = np.asarray(q) / np.linalg.norm(q)
    back = F.quat_from_rot(F.rot_from_quat(q))
    sign = 1.0 if np.dot(back, qn) >= 0 else -1.0  # q and -q are the same rotation
    np.testing.assert_allclose(back, sign * qn, atol=1e-9)


def test_rot_from_quat_rejects_bad_quaternions() -> None:
    with pytest.raises(ValueError, match="quaternion"):
        F.rot_from_quat([0, 0, 0, 0])
    with pytest.raises(ValueError, match="quaternion"):
        F.rot_from_quat([1, math.nan, 0, 0])


@prop
@given(e=euler)
def test_mavlink_quaternion_round_trip(e: tuple[float, float, float]) -> None:
    q = F.quat_ned_frd_from_euler_enu(*e)
    assert np.linalg.norm(q) == pytest.approx(1.0)
    back = F.euler_enu_from_quat_ned_frd(q)
    for a, b in zip(back, e):
        assert angle_close(a, b, 1e-8)


@prop
@given(e=euler, v=vec3)
def test_mavlink_quaternion_rotates_like_the_enu_rotation(e: tuple[float, float, float],
                                                         v: tuple[float, float, float]) -> None:
    """A body vector rotated in ENU/FLU equals the same vector rotated in NED/FRD."""
    r_ned_frd = F.rot_from_quat(F.quat_ned_frd_from_euler_enu(*e))
    expected = F.enu_to_ned(F.rot_enu_from_flu(*e) @ np.asarray(v))
    np.testing.assert_allclose(r_ned_frd @ F.flu_to_frd(v), expected, atol=1e-9)


# --- physical sanity -------------------------------------------------------------------------


def test_facing_east_is_ned_yaw_half_pi() -> None:
    assert float(F.yaw_enu_to_ned(0.0)) == pytest.approx(math.pi / 2)
    q = F.quat_ned_frd_from_euler_enu(0.0, 0.0, 0.0)
    r = F.rot_from_quat(q)
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # nose points east
    roll, pitch, yaw = F.euler_from_rot(r)  # aerospace NED/FRD angles
    assert (roll, pitch) == pytest.approx((0.0, 0.0), abs=1e-12)
    assert yaw == pytest.approx(math.pi / 2)
    # facing north (ENU yaw pi/2) is NED yaw 0
    _, _, yaw_n = F.euler_from_rot(F.rot_from_quat(F.quat_ned_frd_from_euler_enu(0, 0, math.pi / 2)))
    assert yaw_n == pytest.approx(0.0, abs=1e-12)


def test_nose_down_heading_north_accelerates_north() -> None:
    pitch_down = 0.2  # positive pitch about FLU y (left) puts the nose down
    q = F.quat_ned_frd_from_euler_enu(0.0, pitch_down, float(F.yaw_ned_to_enu(0.0)))
    r_ned_frd = F.rot_from_quat(q)
    nose = r_ned_frd @ [1.0, 0.0, 0.0]
    assert nose[0] > 0 and nose[2] > 0  # forward is north and below the horizon
    assert abs(nose[1]) < 1e-12
    thrust = r_ned_frd @ [0.0, 0.0, -1.0]  # rotor thrust: up in FRD
    assert thrust[0] == pytest.approx(math.sin(pitch_down))  # north component > 0
    assert thrust[2] == pytest.approx(-math.cos(pitch_down))  # still mostly up
    # in NED/FRD aerospace angles the same attitude is a negative (nose-down) pitch, yaw 0
    roll, pitch, yaw = F.euler_from_rot(r_ned_frd)
    assert (roll, pitch, yaw) == pytest.approx((0.0, -pitch_down, 0.0), abs=1e-12)
    # and the paper's Eq. 1-2 agree: at psi = pi/2, theta > 0 gives vy' = g theta > 0 (north)
    r_enu = F.rot_enu_from_flu(0.0, pitch_down, math.pi / 2)
    assert (r_enu @ [0, 0, 1])[1] == pytest.approx(math.sin(pitch_down))


@pytest.mark.parametrize("psi", [0.0, 1.0, -2.5, math.pi])
def test_level_thrust_points_up(psi: float) -> None:
    up_enu = F.rot_enu_from_flu(0.0, 0.0, psi) @ [0.0, 0.0, 1.0]
    np.testing.assert_allclose(up_enu, [0, 0, 1], atol=1e-12)
    r_ned_frd = F.rot_from_quat(F.quat_ned_frd_from_euler_enu(0.0, 0.0, psi))
    np.testing.assert_allclose(r_ned_frd @ [0.0, 0.0, -1.0], [0, 0, -1], atol=1e-12)


def test_positive_roll_banks_to_the_right_in_frd() -> None:
    # ENU/FLU roll phi > 0 lifts the right side... check via thrust: Eq. 2 at psi=0 gives
    # vy' = -u1 sin(phi): the vehicle accelerates to the south-side (right when facing east).
    r_enu = F.rot_enu_from_flu(0.2, 0.0, 0.0)
    assert (r_enu @ [0, 0, 1])[1] == pytest.approx(-math.sin(0.2))
    roll_frd, _, _ = F.euler_from_rot(F.rot_from_quat(F.quat_ned_frd_from_euler_enu(0.2, 0, 0)))
    assert roll_frd == pytest.approx(0.2)  # FLU roll and FRD roll share the x axis
