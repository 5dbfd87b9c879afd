"""Property tests for the reference trajectories (analytic derivatives, shapes, validation)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from trajectories import Helix, Hover, Line, Lissajous, RefSample, Trajectory, make_trajectory

H = 1e-5  # central-difference step, s
VECTORS = ("pos_enu_m", "vel_enu_m_s", "acc_enu_m_s2", "jerk_enu_m_s3")
FIELDS = ("t_s", *VECTORS, "yaw_rad", "yaw_rate_rad_s")
# (quantity, its analytic derivative) pairs checked against central differences
DERIVATIVES = (
    ("pos_enu_m", "vel_enu_m_s"),
    ("vel_enu_m_s", "acc_enu_m_s2"),
    ("acc_enu_m_s2", "jerk_enu_m_s3"),
    ("yaw_rad", "yaw_rate_rad_s"),
)


def real(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


angle = real(-math.pi, math.pi)
point = st.tuples(real(-10, 10), real(-10, 10), real(0, 10))

helices = st.builds(
    Helix,
    radius_m=real(0.1, 10),
    omega_rad_s=real(-2, 2),
    climb_rate_m_s=real(-1, 1),
    start_pos_enu_m=point,
    phase_rad=angle,
    yaw0_rad=angle,
    yaw_rate_rad_s=st.none() | real(-2, 2),
)
lissajous = st.builds(
    Lissajous,
    amplitude_x_m=real(0, 15),
    amplitude_y_m=real(0, 15),
    freq_x=real(-4, 4),
    freq_y=real(-4, 4),
    phase_rad=angle,
    time_scale=real(0.05, 1),
    center_enu_m=point,
    yaw0_rad=angle,
    yaw_rate_rad_s=real(-2, 2),
)
hovers = st.builds(Hover, pos_enu_m=point, yaw_rad=angle)
lines = st.tuples(point, point, real(0.1, 5), angle).filter(
    lambda a: math.dist(a[0], a[1]) > 0.1
).map(lambda a: Line(start_pos_enu_m=a[0], end_pos_enu_m=a[1], speed_m_s=a[2], yaw_rad=a[3]))

ALL = {"helix": helices, "lissajous": lissajous, "hover": hovers, "line": lines}
by_name = pytest.mark.parametrize("name", sorted(ALL))
prop = settings(deadline=None, max_examples=50)


def yaw_rate_of(traj: Trajectory) -> float:
    return float(np.max(np.abs(traj.sample(0.0).yaw_rate_rad_s)))


@by_name
@prop
@given(data=st.data())
def test_derivatives_match_central_differences(name: str, data: st.DataObject) -> None:
    traj = data.draw(ALL[name], label="trajectory")
    t = data.draw(real(0, 100), label="t")
    if isinstance(traj, Line):  # the velocity is discontinuous at departure and arrival
        assume(t > 2 * H and abs(t - traj.duration_s) > 2 * H)
    lo, mid, hi = traj.sample(t - H), traj.sample(t), traj.sample(t + H)
    for quantity, derivative in DERIVATIVES:
        f_lo, f_hi = getattr(lo, quantity), getattr(hi, quantity)
        fd = (f_hi - f_lo) / (2 * H)
        scale = 1.0 + max(np.max(np.abs(f_lo)), np.max(np.abs(f_hi)))
        np.testing.assert_allclose(
            getattr(mid, derivative), fd, rtol=1e-6, atol=1e-7 * scale, err_msg=quantity
        )


@by_name
@prop
@given(data=st.data())
def test_shapes_and_array_equals_scalar(name: str, data: st.DataObject) -> None:
    traj = data.draw(ALL[name], label="trajectory")
    t = np.array(data.draw(st.lists(real(-5, 100), min_size=1, max_size=20), label="t"))
    batch = traj.sample(t)
    assert traj.name == name and isinstance(traj, Trajectory) and isinstance(batch, RefSample)
    for i, ti in enumerate(t):
        single = traj.sample(float(ti))
        for field in FIELDS:
            value = getattr(single, field)
            assert value.shape == ((3,) if field in VECTORS else ())
            assert value.dtype == np.float64
            assert getattr(batch, field).shape == ((len(t), 3) if field in VECTORS else (len(t),))
            np.testing.assert_allclose(getattr(batch, field)[i], value, rtol=0, atol=1e-12)


@by_name
@prop
@given(data=st.data())
def test_yaw_is_continuous(name: str, data: st.DataObject) -> None:
    traj = data.draw(ALL[name], label="trajectory")
    dt = 0.01
    yaw = traj.sample(np.arange(0.0, 60.0, dt)).yaw_rad
    assert np.max(np.abs(np.diff(yaw))) <= yaw_rate_of(traj) * dt + 1e-9


@prop
@given(traj=helices)
def test_helix_starts_at_start(traj: Helix) -> None:
    np.testing.assert_allclose(traj.sample(0.0).pos_enu_m, traj.start_pos_enu_m, atol=1e-12)


def test_helix_defaults_speed_and_heading() -> None:
    traj = Helix()
    s = traj.sample(np.linspace(0.0, 60.0, 6001))
    horizontal = np.linalg.norm(s.vel_enu_m_s[:, :2], axis=1)
    np.testing.assert_allclose(horizontal, 1.5, rtol=1e-12)
    np.testing.assert_allclose(s.vel_enu_m_s[:, 2], 0.1)
    assert s.yaw_rad[-1] - s.yaw_rad[0] >= 2 * math.pi
    np.testing.assert_allclose(s.yaw_rate_rad_s, traj.omega_rad_s)
    assert np.all(Helix(yaw_rate_rad_s=0.0).sample(s.t_s).yaw_rad == 0.0)


def test_lissajous_time_scale_makes_it_flyable() -> None:
    t = np.linspace(0.0, 2 * math.pi / 0.2, 200_001)  # one full period of the default
    default = Lissajous().sample(t)
    assert np.max(np.abs(default.acc_enu_m_s2)) < 2.0  # per-axis peak 1.8 m/s^2 (y)
    np.testing.assert_allclose(np.max(np.abs(default.vel_enu_m_s)), 4.0, rtol=1e-6)
    assert np.max(np.linalg.norm(default.acc_enu_m_s2, axis=1)) < 2.5
    literal = Lissajous(time_scale=1.0).sample(t / 5)
    assert np.max(np.abs(literal.acc_enu_m_s2)) > 40.0
    np.testing.assert_allclose(default.pos_enu_m[:, 2], 2.0)


def test_lissajous_is_the_paper_curve() -> None:
    t = np.linspace(0.0, 10.0, 101)
    s = Lissajous(time_scale=1.0, phase_rad=0.3, center_enu_m=(0.0, 0.0, 0.0)).sample(t)
    np.testing.assert_allclose(s.pos_enu_m[:, 0], 10.0 * np.sin(2.0 * t + 0.3), atol=1e-12)
    np.testing.assert_allclose(s.pos_enu_m[:, 1], 5.0 * np.sin(3.0 * t), atol=1e-12)


@prop
@given(traj=lines, extra=real(0, 100))
def test_line_holds_at_end_after_arrival(traj: Line, extra: float) -> None:
    t = traj.duration_s + extra
    s = traj.sample(np.array([t, t + 1.0]))
    np.testing.assert_allclose(s.pos_enu_m, [traj.end_pos_enu_m] * 2, atol=1e-9)
    assert np.all(s.vel_enu_m_s == 0.0)
    mid = traj.sample(traj.duration_s / 2)
    np.testing.assert_allclose(np.linalg.norm(mid.vel_enu_m_s), traj.speed_m_s, rtol=1e-12)


def test_hover_is_constant() -> None:
    s = Hover(pos_enu_m=(1.0, 2.0, 3.0), yaw_rad=0.5).sample(np.linspace(0, 10, 11))
    np.testing.assert_array_equal(s.pos_enu_m, np.tile([1.0, 2.0, 3.0], (11, 1)))
    for field in ("vel_enu_m_s", "acc_enu_m_s2", "jerk_enu_m_s3", "yaw_rate_rad_s"):
        assert np.all(getattr(s, field) == 0.0)
    assert np.all(s.yaw_rad == 0.5)


@pytest.mark.parametrize(
    ("cls", "params", "message"),
    [
        (Helix, {"radius_m": -1.0}, "Helix.radius_m must be > 0, got -1.0"),
        (Helix, {"omega_rad_s": math.nan}, "Helix.omega_rad_s must be finite"),
        (Helix, {"yaw_rate_rad_s": math.inf}, "Helix.yaw_rate_rad_s must be finite"),
        (Helix, {"start_pos_enu_m": (0.0, 1.0)}, "Helix.start_pos_enu_m must be a 3-vector"),
        (Lissajous, {"time_scale": 0.0}, "Lissajous.time_scale must be > 0"),
        (Lissajous, {"amplitude_y_m": -0.5}, "Lissajous.amplitude_y_m must be >= 0"),
        (Lissajous, {"freq_x": "fast"}, "Lissajous.freq_x must be numeric"),
        (Hover, {"pos_enu_m": (0.0, math.inf, 2.0)}, "Hover.pos_enu_m must be finite"),
        (Hover, {"yaw_rad": True}, "Hover.yaw_rad must be a real number"),
        (Line, {"speed_m_s": 0.0}, "Line.speed_m_s must be > 0"),
        (Line, {"end_pos_enu_m": (0.0, 0.0, 2.0)}, "Line.end_pos_enu_m must differ"),
    ],
)
def test_validation_names_the_field(cls: type, params: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        cls(**params)


def test_vectors_are_normalised_and_frozen() -> None:
    traj = Line(start_pos_enu_m=[0, 0, 1], end_pos_enu_m=np.array([3, 4, 1]))  # type: ignore[arg-type]
    assert traj.start_pos_enu_m == (0.0, 0.0, 1.0) and traj.duration_s == 5.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        traj.speed_m_s = 2.0  # type: ignore[misc]


def test_time_must_be_scalar_or_1d_and_finite() -> None:
    with pytest.raises(ValueError, match="1-D"):
        Hover().sample(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="finite"):
        Helix().sample([0.0, math.nan])


def test_make_trajectory() -> None:
    traj = make_trajectory("helix", radius_m=2.0)
    assert traj == Helix(radius_m=2.0)
    assert make_trajectory("line", speed_m_s=2.0) == Line(speed_m_s=2.0)
    assert isinstance(make_trajectory("lissajous"), Lissajous)
    assert isinstance(make_trajectory("hover"), Hover)
    with pytest.raises(ValueError, match="unknown trajectory 'spiral'.*helix, hover, line, lissajous"):
        make_trajectory("spiral")
    with pytest.raises(ValueError, match="unknown parameter.*'helix'.*bogus, radius"):
        make_trajectory("helix", radius=2.0, bogus=1)
    with pytest.raises(ValueError, match="Helix.radius_m must be > 0"):
        make_trajectory("helix", radius_m=0.0)
