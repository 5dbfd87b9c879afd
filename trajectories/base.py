"""Reference trajectories: the sample types (RefSample on arrays, RefPoint on plain floats) and
the protocol every trajectory meets.

A trajectory maps time to a flat output of the quadcopter (position and heading) with its
analytic time derivatives. Positions are in the paper's world frame (ENU, z up, metres); the
heading ``yaw_rad`` is the paper's psi (ENU yaw, counter-clockwise from east) and is
continuous (never wrapped), so a heading that turns for a minute is a ramp, not a saw-tooth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
Vec3 = tuple[float, float, float]


class RefPoint(NamedTuple):
    """A reference at one time ``t_s``, on plain floats (the per-control-step form of
    :class:`RefSample`): ENU vectors as 3-tuples, the continuous heading and its rate."""

    t_s: float
    pos_enu_m: Vec3
    vel_enu_m_s: Vec3
    acc_enu_m_s2: Vec3
    jerk_enu_m_s3: Vec3
    yaw_rad: float
    yaw_rate_rad_s: float


@dataclass(frozen=True, slots=True)
class RefSample:
    """A reference evaluated at time ``t_s``.

    For a scalar ``t_s`` the vectors have shape (3,) and the heading terms are 0-d arrays; for
    ``t_s`` of shape (N,) the vectors have shape (N, 3) and the heading terms shape (N,).
    """

    t_s: FloatArray
    pos_enu_m: FloatArray
    vel_enu_m_s: FloatArray
    acc_enu_m_s2: FloatArray
    jerk_enu_m_s3: FloatArray
    yaw_rad: FloatArray
    yaw_rate_rad_s: FloatArray

    def at(self, i: int) -> RefSample:
        """The i-th scalar-time sample of an array-time sample."""
        return RefSample(self.t_s[i], self.pos_enu_m[i], self.vel_enu_m_s[i],
                         self.acc_enu_m_s2[i], self.jerk_enu_m_s3[i], self.yaw_rad[i],
                         self.yaw_rate_rad_s[i])

    def point(self) -> RefPoint:
        """This scalar-time sample on plain floats."""
        p, v, a, j = (w.tolist() for w in (self.pos_enu_m, self.vel_enu_m_s,
                                           self.acc_enu_m_s2, self.jerk_enu_m_s3))
        return RefPoint(float(self.t_s), (p[0], p[1], p[2]), (v[0], v[1], v[2]),
                        (a[0], a[1], a[2]), (j[0], j[1], j[2]), float(self.yaw_rad),
                        float(self.yaw_rate_rad_s))

    def points(self) -> list[RefPoint]:
        """An array-time sample as one RefPoint per time (converted once, for a loop)."""
        vecs = [zip(*w.T.tolist()) for w in
                (self.pos_enu_m, self.vel_enu_m_s, self.acc_enu_m_s2, self.jerk_enu_m_s3)]
        return list(map(RefPoint._make, zip(self.t_s.tolist(), *vecs, self.yaw_rad.tolist(),
                                            self.yaw_rate_rad_s.tolist())))


@runtime_checkable
class Trajectory(Protocol):
    """What the controller and the simulation need of a reference."""

    @property
    def name(self) -> str:
        """Short name used in logs and file names (``helix``, ``lissajous``, ...)."""
        ...

    def sample(self, t_s: ArrayLike) -> RefSample:
        """Evaluate the reference at ``t_s`` (scalar or 1-D array, seconds since its start)."""
        ...

    def point(self, t_s: float) -> RefPoint:
        """The reference at one time ``t_s`` on plain floats, equal to ``sample(t_s)``."""
        ...


class AxesTrajectory:
    """sample() and point() of a trajectory written once as ``_axes(t, cos, sin)``: per-axis
    position, velocity, acceleration and jerk, then heading and its rate, for a float or an
    array ``t`` with ``cos``/``sin`` from math or numpy."""

    __slots__ = ()

    def _axes(self, t: Any, cos: Callable[[Any], Any], sin: Callable[[Any], Any]
              ) -> tuple[Any, ...]:
        raise NotImplementedError

    def sample(self, t_s: ArrayLike) -> RefSample:
        """Analytic position, velocity, acceleration, jerk and heading at ``t_s``."""
        t = as_time(t_s)
        p, v, a, j, yaw, rate = self._axes(t, np.cos, np.sin)
        return make_sample(t, stack_xyz(*p), stack_xyz(*v), stack_xyz(*a), stack_xyz(*j),
                           yaw, rate)

    def point(self, t_s: float) -> RefPoint:
        """sample() at one time, on plain floats."""
        t = check_time(t_s)
        return RefPoint(t, *self._axes(t, math.cos, math.sin))


def as_time(t_s: ArrayLike) -> FloatArray:
    """``t_s`` as a float array (0-d or 1-D); anything else or a non-finite time is an error."""
    t = np.asarray(t_s, dtype=float)
    if t.ndim > 1:
        raise ValueError(f"t_s must be a scalar or a 1-D array, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("t_s must be finite")
    return t


def stack_xyz(x: FloatArray, y: FloatArray, z: FloatArray) -> FloatArray:
    """Stack per-axis arrays into (3,) for 0-d input or (N, 3) for 1-D input."""
    if np.ndim(x) == np.ndim(y) == np.ndim(z) == 0:  # the per-control-step case: no broadcasting
        return np.array((float(x), float(y), float(z)))
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1).astype(float)


# --- helpers shared by the concrete trajectories -------------------------------------------


def check_fields(
    obj: object, *, positive: tuple[str, ...] = (), nonnegative: tuple[str, ...] = ()
) -> None:
    """Validate a trajectory dataclass in ``__post_init__``.

    Every field must be a finite number (or ``None``); a field whose default is a tuple is a
    3-vector and is normalised in place to a tuple of three floats. Names in ``positive`` must
    be > 0 and names in ``nonnegative`` >= 0. Errors name the field, e.g.
    ``Helix.radius_m must be > 0, got -1.0``.
    """
    cls = type(obj).__name__
    for f in fields(obj):  # type: ignore[arg-type]
        value = getattr(obj, f.name)
        if value is None:
            continue
        is_vec = isinstance(f.default, tuple)
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{cls}.{f.name} must be numeric, got {value!r}") from None
        if isinstance(value, (bool, np.bool_)) or arr.shape != ((3,) if is_vec else ()):
            kind = "a 3-vector" if is_vec else "a real number"
            raise ValueError(f"{cls}.{f.name} must be {kind}, got {value!r}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{cls}.{f.name} must be finite, got {value!r}")
        object.__setattr__(obj, f.name, tuple(arr.tolist()) if is_vec else float(arr))
    for name in positive:
        if not getattr(obj, name) > 0:
            raise ValueError(f"{cls}.{name} must be > 0, got {getattr(obj, name)!r}")
    for name in nonnegative:
        if not getattr(obj, name) >= 0:
            raise ValueError(f"{cls}.{name} must be >= 0, got {getattr(obj, name)!r}")


def make_sample(
    t: FloatArray,
    pos: ArrayLike,
    vel: ArrayLike,
    acc: ArrayLike,
    jerk: ArrayLike,
    yaw: ArrayLike,
    yaw_rate: ArrayLike,
) -> RefSample:
    """Build a :class:`RefSample`, broadcasting constants to the shapes implied by ``t``."""
    if t.ndim == 0:  # the per-control-step case: plain conversions are much cheaper
        vec3 = [np.array(v, dtype=float) * np.ones(3) if np.ndim(v) == 0 else
                np.array(v, dtype=float) for v in (pos, vel, acc, jerk)]
        return RefSample(t, *vec3, np.array(float(yaw)), np.array(float(yaw_rate)))
    vec = t.shape + (3,)
    return RefSample(
        t_s=t,
        pos_enu_m=np.broadcast_to(pos, vec).astype(float),
        vel_enu_m_s=np.broadcast_to(vel, vec).astype(float),
        acc_enu_m_s2=np.broadcast_to(acc, vec).astype(float),
        jerk_enu_m_s3=np.broadcast_to(jerk, vec).astype(float),
        yaw_rad=np.broadcast_to(yaw, t.shape).astype(float),
        yaw_rate_rad_s=np.broadcast_to(yaw_rate, t.shape).astype(float),
    )


def check_time(t_s: float) -> float:
    """``t_s`` as a finite float (the scalar form of :func:`as_time`)."""
    t = float(t_s)
    if not math.isfinite(t):
        raise ValueError("t_s must be finite")
    return t


def heading_ramp(t: FloatArray, yaw0_rad: float, yaw_rate_rad_s: float) -> tuple[FloatArray, float]:
    """Continuous heading ``yaw0 + rate * t`` and its (constant) rate."""
    return yaw0_rad + yaw_rate_rad_s * t, yaw_rate_rad_s
