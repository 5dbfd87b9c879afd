"""Time shaping of a reference: smooth start and stop, rest-to-rest transfer, shift.

``SmoothStart(base, ramp_s)`` plays ``base`` on a warped clock s(t) whose rate s'(t) rises from 0
to 1 over ``ramp_s`` seconds (smootherstep) and is 1 afterwards, so the reference
leaves its start point at rest with zero acceleration and then runs exactly as ``base``, delayed
by ramp_s / 2. ``SmoothStop`` is its mirror. Derivatives follow by the chain rule (jerk needs
only the base's jerk). ``base_time`` of each wrapper, and :func:`base_clock` through a stack of
them, give the base's own time at a time of the shaped reference.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from trajectories.base import RefPoint, RefSample, Trajectory, as_time, check_time


def base_clock(trajectory: Trajectory, t_s: float) -> tuple[Trajectory, float]:
    """The innermost trajectory under a stack of shaping wrappers (each with ``base`` and
    ``base_time``) and its own time at ``t_s`` of the outermost: s = c_1(c_2(...c_n(t)))."""
    t = float(t_s)
    while callable(clock := getattr(trajectory, "base_time", None)):
        t = clock(t)
        trajectory = trajectory.base  # type: ignore[attr-defined]
    return trajectory, t


def _smootherstep(tau: Any, T: float) -> tuple[Any, ...]:
    """The ramp clock's polynomials at tau = t / T in [0, 1] (float or array): s (before the
    ramp's end), its rate 10 tau^3 - 15 tau^4 + 6 tau^5 and the rate's first two derivatives."""
    return (T * (2.5 * tau**4 - 3 * tau**5 + tau**6),
            10 * tau**3 - 15 * tau**4 + 6 * tau**5,
            (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / T,
            (60 * tau - 180 * tau**2 + 120 * tau**3) / T**2)


def _ramp_clock(t: np.ndarray, ramp_s: float) -> tuple[np.ndarray, ...]:
    """A clock whose rate rises from 0 to 1 over [0, ramp_s] along smootherstep
    (10 tau^3 - 15 tau^4 + 6 tau^5), with its first three derivatives: rate, its change and the
    change of that are all continuous, so a warped reference has continuous jerk (no step in the
    attitude setpoints it implies). s = 0 before 0 and t - ramp_s / 2 after ramp_s."""
    T = float(ramp_s)
    s, s1, s2, s3 = _smootherstep(np.clip(t / T, 0.0, 1.0), T)
    return np.where(t >= T, t - T / 2.0, s), s1, s2, s3


def _ramp_clock_point(t: float, ramp_s: float) -> tuple[float, ...]:
    """_ramp_clock at one time, on plain floats."""
    T = float(ramp_s)
    s, s1, s2, s3 = _smootherstep(min(max(t / T, 0.0), 1.0), T)
    return (t - T / 2.0 if t >= T else s), s1, s2, s3


def _chain(v: Any, a: Any, j: Any, s1: Any, s2: Any, s3: Any) -> tuple[Any, Any, Any]:
    """Velocity, acceleration and jerk of a path (v, a, j along its own clock) played on a clock
    s(t) with derivatives s1, s2, s3: the chain rule (floats or broadcasting arrays)."""
    return v * s1, a * s1**2 + v * s2, j * s1**3 + 3 * a * s1 * s2 + v * s3


def _warped(base: Trajectory, t: np.ndarray, s: np.ndarray, s1: np.ndarray, s2: np.ndarray,
            s3: np.ndarray) -> RefSample:
    """base played on the clock s(t), derivatives by the chain rule."""
    b = base.sample(s)
    v1, v2, v3 = (np.asarray(k)[..., None] for k in (s1, s2, s3))
    vel, acc, jerk = _chain(b.vel_enu_m_s, b.acc_enu_m_s2, b.jerk_enu_m_s3, v1, v2, v3)
    return RefSample(t, b.pos_enu_m, vel, acc, jerk, b.yaw_rad,
                     np.asarray(b.yaw_rate_rad_s * s1, dtype=float))


def _warped_point(base: Trajectory, t: float, s: float, s1: float, s2: float,
                  s3: float) -> RefPoint:
    """_warped at one time, on plain floats."""
    b = base.point(s)
    (vx, ax, jx), (vy, ay, jy), (vz, az, jz) = (
        _chain(v, a, j, s1, s2, s3)
        for v, a, j in zip(b.vel_enu_m_s, b.acc_enu_m_s2, b.jerk_enu_m_s3))
    return RefPoint(t, b.pos_enu_m, (vx, vy, vz), (ax, ay, az), (jx, jy, jz), b.yaw_rad,
                    b.yaw_rate_rad_s * s1)


def _retimed(b: RefSample, t: np.ndarray) -> RefSample:
    """b with its time stamp replaced by t."""
    return RefSample(t, b.pos_enu_m, b.vel_enu_m_s, b.acc_enu_m_s2, b.jerk_enu_m_s3, b.yaw_rad,
                     b.yaw_rate_rad_s)


def _check_ramp(name: str, ramp_s: float) -> None:
    if not (isinstance(ramp_s, (int, float)) and np.isfinite(ramp_s) and ramp_s > 0):
        raise ValueError(f"{name}.ramp_s must be a finite number > 0, got {ramp_s!r}")


@dataclass(frozen=True, slots=True)
class SmoothStart:
    """``base`` with its clock ramped in over ``ramp_s`` seconds."""

    base: Trajectory
    ramp_s: float = 5.0

    def __post_init__(self) -> None:
        _check_ramp("SmoothStart", self.ramp_s)

    @property
    def name(self) -> str:
        return self.base.name

    def sample(self, t_s: ArrayLike) -> RefSample:
        t = as_time(t_s)
        if t.ndim == 0 and t >= self.ramp_s:  # past the ramp the clock is a plain delay
            return _retimed(self.base.sample(t - self.ramp_s / 2.0), t)
        return _warped(self.base, t, *_ramp_clock(t, self.ramp_s))

    def point(self, t_s: float) -> RefPoint:
        """sample() at one time, on plain floats."""
        t = check_time(t_s)
        if t >= self.ramp_s:
            return self.base.point(t - self.ramp_s / 2.0)._replace(t_s=t)
        return _warped_point(self.base, t, *_ramp_clock_point(t, self.ramp_s))

    def base_time(self, t_s: float) -> float:
        """The base's time s(t) at ``t_s``: 0 before the ramp, t - ramp_s / 2 after it."""
        return _ramp_clock_point(check_time(t_s), self.ramp_s)[0]


@dataclass(frozen=True, slots=True)
class SmoothStop:
    """``base`` until ``stop_s``, then its clock slows to a halt over ``ramp_s`` (the mirror of
    SmoothStart): the reference comes to rest at ``rest_s`` and stays there."""

    base: Trajectory
    stop_s: float
    ramp_s: float = 5.0

    def __post_init__(self) -> None:
        _check_ramp("SmoothStop", self.ramp_s)
        if not np.isfinite(self.stop_s):
            raise ValueError(f"SmoothStop.stop_s must be finite, got {self.stop_s!r}")

    @property
    def name(self) -> str:
        return self.base.name

    @property
    def rest_s(self) -> float:
        """When the reference is at rest."""
        return self.stop_s + self.ramp_s

    def sample(self, t_s: ArrayLike) -> RefSample:
        t = as_time(t_s)
        if t.ndim == 0 and t <= self.stop_s:  # before the stop the clock is the identity
            return self.base.sample(t)
        u, u1, u2, u3 = _ramp_clock(np.maximum(t - self.stop_s, 0.0), self.ramp_s)
        return _warped(self.base, t, t - u, 1.0 - u1, -u2, -u3)

    def point(self, t_s: float) -> RefPoint:
        """sample() at one time, on plain floats."""
        t = check_time(t_s)
        if t <= self.stop_s:
            return self.base.point(t)
        u, u1, u2, u3 = _ramp_clock_point(max(t - self.stop_s, 0.0), self.ramp_s)
        return _warped_point(self.base, t, t - u, 1.0 - u1, -u2, -u3)

    def base_time(self, t_s: float) -> float:
        """The base's time at ``t_s``: t until stop_s, then t - u(t - stop_s) (u the ramp
        clock), which stays at stop_s + ramp_s / 2 from rest_s on."""
        t = check_time(t_s)
        return t if t <= self.stop_s else t - _ramp_clock_point(t - self.stop_s, self.ramp_s)[0]


def _septic_poly(tau: Any, duration_s: float) -> tuple[Any, ...]:
    """s = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7 and its first three time derivatives'
    polynomials (float or array tau)."""
    t1, t2, t3 = duration_s, duration_s**2, duration_s**3
    return (35 * tau**4 - 84 * tau**5 + 70 * tau**6 - 20 * tau**7,
            (140 * tau**3 - 420 * tau**4 + 420 * tau**5 - 140 * tau**6) / t1,
            (420 * tau**2 - 1680 * tau**3 + 2100 * tau**4 - 840 * tau**5) / t2,
            (840 * tau - 5040 * tau**2 + 8400 * tau**3 - 4200 * tau**4) / t3)


def _septic(tau: np.ndarray, duration_s: float) -> tuple[np.ndarray, ...]:
    """s on [0, 1] and its first three time derivatives, all zero at both ends (rest to rest
    with continuous jerk)."""
    inside = (tau > 0.0) & (tau < 1.0)
    s, s1, s2, s3 = _septic_poly(tau, duration_s)
    return s, np.where(inside, s1, 0.0), np.where(inside, s2, 0.0), np.where(inside, s3, 0.0)


@dataclass(frozen=True, slots=True)
class Transfer:
    """A rest-to-rest move of position and heading over ``duration_s`` (septic profile: velocity,
    acceleration and jerk are zero at both ends).

    Velocity and acceleration are zero at both ends, so it joins a hover or a SmoothStart
    without a step; used for take-off and for the climb to a trajectory's start.
    """

    start_pos_enu_m: tuple[float, float, float]
    end_pos_enu_m: tuple[float, float, float]
    start_yaw_rad: float
    end_yaw_rad: float
    duration_s: float

    name = "transfer"

    def __post_init__(self) -> None:
        values = (*self.start_pos_enu_m, *self.end_pos_enu_m, self.start_yaw_rad,
                  self.end_yaw_rad, self.duration_s)
        if len(self.start_pos_enu_m) != 3 or len(self.end_pos_enu_m) != 3:
            raise ValueError("Transfer positions must be 3-vectors")
        if not all(np.isfinite(values)) or self.duration_s <= 0:
            raise ValueError(f"Transfer needs finite values and duration_s > 0, got {values}")

    def sample(self, t_s: ArrayLike) -> RefSample:
        t = as_time(t_s)
        s, s1, s2, s3 = _septic(np.clip(t / self.duration_s, 0.0, 1.0), self.duration_s)
        p0 = np.asarray(self.start_pos_enu_m, dtype=float)
        dp = np.asarray(self.end_pos_enu_m, dtype=float) - p0
        dyaw = self.end_yaw_rad - self.start_yaw_rad
        vs, v1, v2, v3 = (np.asarray(k)[..., None] for k in (s, s1, s2, s3))
        return RefSample(t, p0 + vs * dp, v1 * dp, v2 * dp, v3 * dp,
                         np.asarray(self.start_yaw_rad + s * dyaw, dtype=float),
                         np.asarray(s1 * dyaw, dtype=float))

    def point(self, t_s: float) -> RefPoint:
        """sample() at one time, on plain floats."""
        t = check_time(t_s)
        tau = min(max(t / self.duration_s, 0.0), 1.0)
        s, s1, s2, s3 = _septic_poly(tau, self.duration_s)
        if not 0.0 < tau < 1.0:
            s1 = s2 = s3 = 0.0
        p0, p1 = self.start_pos_enu_m, self.end_pos_enu_m
        dp = (p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2])
        y0 = self.start_yaw_rad
        dyaw = self.end_yaw_rad - y0
        return RefPoint(t, (p0[0] + s * dp[0], p0[1] + s * dp[1], p0[2] + s * dp[2]),
                        (s1 * dp[0], s1 * dp[1], s1 * dp[2]),
                        (s2 * dp[0], s2 * dp[1], s2 * dp[2]),
                        (s3 * dp[0], s3 * dp[1], s3 * dp[2]), y0 + s * dyaw, s1 * dyaw)


@dataclass(frozen=True, slots=True)
class Shifted:
    """``base`` started at ``t0_s``, moved by ``offset_enu_m`` and turned by ``yaw_offset_rad``
    (heading only): p(t) = base(t - t0) + offset, yaw(t) = base_yaw(t - t0) + yaw_offset."""

    base: Trajectory
    offset_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    t0_s: float = 0.0
    yaw_offset_rad: float = 0.0

    @property
    def name(self) -> str:
        return self.base.name

    def sample(self, t_s: ArrayLike) -> RefSample:
        t = as_time(t_s)
        b = self.base.sample(t - self.t0_s)
        return RefSample(t, b.pos_enu_m + np.asarray(self.offset_enu_m, dtype=float),
                         b.vel_enu_m_s, b.acc_enu_m_s2, b.jerk_enu_m_s3,
                         b.yaw_rad + self.yaw_offset_rad, b.yaw_rate_rad_s)

    def point(self, t_s: float) -> RefPoint:
        """sample() at one time, on plain floats."""
        t = check_time(t_s)
        b = self.base.point(t - self.t0_s)
        (px, py, pz), (ox, oy, oz) = b.pos_enu_m, self.offset_enu_m
        return RefPoint(t, (px + ox, py + oy, pz + oz), b.vel_enu_m_s, b.acc_enu_m_s2,
                        b.jerk_enu_m_s3, b.yaw_rad + self.yaw_offset_rad, b.yaw_rate_rad_s)

    def base_time(self, t_s: float) -> float:
        """The base's time at ``t_s``: t - t0_s."""
        return check_time(t_s) - self.t0_s
