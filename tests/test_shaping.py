"""Time shaping of references: SmoothStart, Transfer and Shifted keep analytic derivatives."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from trajectories import Helix, Lissajous, Shifted, SmoothStart, SmoothStop, Transfer

H = 1e-5
PAIRS = (("pos_enu_m", "vel_enu_m_s"), ("vel_enu_m_s", "acc_enu_m_s2"),
         ("acc_enu_m_s2", "jerk_enu_m_s3"), ("yaw_rad", "yaw_rate_rad_s"))


def assert_derivatives(traj, t: np.ndarray, tol: float = 1e-6) -> None:
    a, b, c = traj.sample(t), traj.sample(t + H), traj.sample(t - H)
    for f, g in PAIRS:
        fd = (getattr(b, f) - getattr(c, f)) / (2 * H)
        scale = 1.0 + np.abs(getattr(a, g)).max()
        assert np.abs(fd - getattr(a, g)).max() < tol * scale, (f, g)


finite = st.floats(-20, 20)


@settings(deadline=None, max_examples=30, derandomize=True)
@given(ramp=st.floats(0.5, 10.0), scale=st.floats(0.05, 0.3))
def test_smooth_start_derivatives_and_rest_start(ramp: float, scale: float) -> None:
    traj = SmoothStart(Lissajous(time_scale=scale), ramp)
    t = np.linspace(0.01, 3 * ramp, 400)
    t = t[np.abs(t - ramp) > 1e-3]  # jerk steps at the end of the ramp
    assert_derivatives(traj, t)
    s0 = traj.sample(0.0)
    assert np.allclose(s0.vel_enu_m_s, 0) and np.allclose(s0.acc_enu_m_s2, 0)
    late = traj.sample(ramp + 7.0)
    base = traj.base.sample(7.0 + ramp / 2.0)
    assert np.allclose(late.pos_enu_m, base.pos_enu_m)


@settings(deadline=None, max_examples=30, derandomize=True)
@given(p0=st.tuples(finite, finite, finite), p1=st.tuples(finite, finite, finite),
       y0=st.floats(-6, 6), y1=st.floats(-6, 6), dur=st.floats(0.5, 20))
def test_transfer_is_rest_to_rest(p0, p1, y0, y1, dur) -> None:
    traj = Transfer(p0, p1, y0, y1, dur)
    assert_derivatives(traj, np.linspace(0.01, dur - 0.01, 300), tol=1e-5)
    for t, p, y in ((0.0, p0, y0), (dur, p1, y1), (dur + 5.0, p1, y1)):
        s = traj.sample(t)
        assert np.allclose(s.pos_enu_m, p) and np.isclose(float(s.yaw_rad), y)
        assert np.allclose(s.vel_enu_m_s, 0) and np.allclose(s.acc_enu_m_s2, 0)


def test_transfer_rejects_bad_duration() -> None:
    with pytest.raises(ValueError, match="duration_s"):
        Transfer((0, 0, 0), (1, 0, 0), 0.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        Transfer((0, 0, float("nan")), (1, 0, 0), 0.0, 0.0, 1.0)


def test_shifted_moves_in_space_and_time() -> None:
    base = SmoothStart(Helix(), 3.0)
    traj = Shifted(base, (1.0, -2.0, 0.5), 4.0)
    t = np.linspace(0.0, 20.0, 200)
    s, b = traj.sample(t), base.sample(t - 4.0)
    assert np.allclose(s.pos_enu_m, b.pos_enu_m + [1.0, -2.0, 0.5])
    assert np.allclose(s.vel_enu_m_s, b.vel_enu_m_s)
    assert traj.name == "helix"
    assert_derivatives(traj, np.linspace(4.1, 20, 200))


@settings(deadline=None, max_examples=30, derandomize=True)
@given(ramp=st.floats(0.5, 8.0), stop=st.floats(0.0, 20.0))
def test_smooth_stop_comes_to_rest(ramp: float, stop: float) -> None:
    traj = SmoothStop(SmoothStart(Helix(), 2.0), stop, ramp)
    t = np.linspace(0.01, stop + 2 * ramp, 500)
    t = t[(np.abs(t - stop) > 1e-3) & (np.abs(t - stop - ramp) > 1e-3) & (np.abs(t - 2.0) > 1e-3)]
    assert_derivatives(traj, t)
    early = traj.sample(stop * 0.5)
    assert np.allclose(early.pos_enu_m, traj.base.sample(stop * 0.5).pos_enu_m)
    rest = traj.sample(np.array([traj.rest_s, traj.rest_s + 10.0]))
    assert np.allclose(rest.vel_enu_m_s, 0) and np.allclose(rest.acc_enu_m_s2, 0)
    assert np.allclose(rest.pos_enu_m[0], rest.pos_enu_m[1])
    assert np.allclose(rest.yaw_rate_rad_s, 0)


def test_scalar_fast_paths_agree_with_array_evaluation() -> None:
    """Scalar times take shortcuts (plain delay after a ramp, identity before a stop)."""
    traj = SmoothStop(Shifted(SmoothStart(Lissajous(), 3.0), (1.0, 2.0, 0.0), 2.0, 0.5), 40.0, 3.0)
    t = np.linspace(-1.0, 50.0, 511)
    arrays = traj.sample(t)
    for i in range(0, len(t), 7):
        scalar = traj.sample(float(t[i]))
        for f, _ in PAIRS:
            assert np.allclose(getattr(arrays, f)[i], getattr(scalar, f), atol=1e-12), (t[i], f)
        assert scalar.pos_enu_m.shape == (3,) and np.ndim(scalar.yaw_rad) == 0


def test_jerk_is_continuous_at_the_ends_of_every_ramp() -> None:
    """No jerk step: the attitude setpoints derived from the reference have no jumps."""
    eps = 1e-7
    start = SmoothStart(Helix(), 3.0)
    stop = SmoothStop(start, 10.0, 3.0)
    transfer = Transfer((0, 0, 0), (1, 2, 3), 0.0, 1.0, 4.0)
    for traj, t in ((start, 0.0), (start, 3.0), (stop, 10.0), (stop, 13.0), (transfer, 0.0),
                    (transfer, 4.0)):
        before, after = traj.sample(t - eps), traj.sample(t + eps)
        assert np.allclose(before.jerk_enu_m_s3, after.jerk_enu_m_s3, atol=1e-5), (traj, t)
    assert np.allclose(transfer.sample(0.0).jerk_enu_m_s3, 0.0)
    assert np.allclose(start.sample(0.0).jerk_enu_m_s3, 0.0)
