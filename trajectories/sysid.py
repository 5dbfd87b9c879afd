"""The identification flight: a hover reference and the excitation added to the controller's
command, one axis at a time. Owns :class:`Sysid` and :class:`AxisExcitation`.

Each axis gets, after a hold, a doublet (+A for w seconds, then -A for w seconds) and, after
another hold, an exponential chirp from f0 to f1 Hz with cosine-tapered ends (no step at either
end). Roll, pitch and yaw add radians to the attitude setpoint; thrust adds a fraction of g to
the collective specific thrust u1 (Eq. 10). The position reference stays put, so the LQI keeps
the vehicle over its point at frequencies below the excitation's: the excitation identifies the
autopilot's attitude loops (ka, kr of the design model, docs/identify.md), the thrust and the
drag, while the excursion stays within about a metre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from trajectories.base import (RefPoint, RefSample, as_time, check_fields, check_time,
                               make_sample)
from trajectories.shaping import Transfer

FloatArray = NDArray[np.float64]
AXES = ("roll", "pitch", "yaw", "thrust")
#: index in the paper's input u = (u1, phi, theta, psi) (Eq. 16 with the attitude inner loop)
AXIS_INPUT = {"thrust": 0, "roll": 1, "pitch": 2, "yaw": 3}
TAPER_S = 1.0  #: cosine fade at each end of a chirp


@dataclass(frozen=True, slots=True)
class AxisExcitation:
    """One axis: amplitudes in rad (roll, pitch, yaw) or in g (thrust), times in s, Hz."""

    doublet: float
    doublet_width_s: float
    chirp: float
    chirp_f0_hz: float
    chirp_f1_hz: float
    chirp_s: float

    def duration_s(self, hold_s: float) -> float:
        return hold_s + 2.0 * self.doublet_width_s + hold_s + self.chirp_s

    def value(self, t_s: float, hold_s: float) -> float:
        """The excitation ``t_s`` after the axis's start (0 outside it)."""
        t = t_s - hold_s
        w = self.doublet_width_s
        if 0.0 <= t < w:
            return self.doublet
        if w <= t < 2.0 * w:
            return -self.doublet
        t -= 2.0 * w + hold_s
        if not 0.0 <= t < self.chirp_s:
            return 0.0
        k = self.chirp_f1_hz / self.chirp_f0_hz
        phase = 2.0 * math.pi * self.chirp_f0_hz * self.chirp_s / math.log(k) * (
            k ** (t / self.chirp_s) - 1.0)
        fade = min(1.0, t / TAPER_S, (self.chirp_s - t) / TAPER_S)
        return self.chirp * 0.5 * (1.0 - math.cos(math.pi * fade)) * math.sin(phase)


#: Defaults: about 6 deg of roll/pitch through the attitude and rate loops' bandwidths (0.3-8 Hz:
#: the rate loop's kr, some 50 rad/s, needs the top octave), 15 deg
#: of yaw through the slower yaw loop's (0.1-1.5 Hz), 10 % of g of thrust.
ROLL_PITCH = AxisExcitation(math.radians(6.0), 0.4, math.radians(4.0), 0.3, 8.0, 15.0)
YAW = AxisExcitation(math.radians(15.0), 1.5, math.radians(12.0), 0.1, 1.5, 15.0)
THRUST = AxisExcitation(0.12, 0.5, 0.08, 0.2, 3.0, 10.0)
DEFAULT_EXCITATION = {"roll": ROLL_PITCH, "pitch": ROLL_PITCH, "yaw": YAW, "thrust": THRUST}


@dataclass(frozen=True, slots=True)
class Sysid:
    """Hold ``pos_enu_m`` at ``yaw_rad`` while the axes are excited in turn (roll, pitch, yaw,
    thrust), each preceded by ``hold_s`` of hover, with ``hold_s`` of hover at the end.
    ``amplitude_scale`` scales every amplitude (0.5 for a cautious first flight)."""

    pos_enu_m: tuple[float, float, float] = (0.0, 0.0, 2.0)
    yaw_rad: float = 0.0
    hold_s: float = 2.5
    amplitude_scale: float = 1.0
    drag_m: float = 12.0  #: length of the drag leg (east and back); 0: none
    drag_s: float = 6.0  #: duration of each way (peak speed 2.19 drag_m / drag_s)
    drag_laps: float = 2.0  #: out-and-back laps of the drag leg

    name = "sysid"

    def __post_init__(self) -> None:
        check_fields(self, positive=("hold_s", "amplitude_scale", "drag_s"),
                     nonnegative=("drag_m", "drag_laps"))
        if self.amplitude_scale > 2.0:
            raise ValueError(f"Sysid.amplitude_scale must be <= 2, got {self.amplitude_scale!r}")
        if self.drag_laps != int(self.drag_laps) or self.drag_laps > 10:
            raise ValueError(f"Sysid.drag_laps must be a whole number <= 10, got "
                             f"{self.drag_laps!r}")

    def _moves(self) -> list[tuple[float, Transfer]]:
        """The drag leg's rest-to-rest moves (start time, move), each followed by hold_s."""
        t = self.segments()[-1][2] + self.hold_s
        home = self.pos_enu_m
        far = (home[0] + self.drag_m, home[1], home[2])
        out = []
        for k in range(2 * int(self.drag_laps) if self.drag_m > 0.0 else 0):
            a, b = (home, far) if k % 2 == 0 else (far, home)
            out.append((t, Transfer(a, b, self.yaw_rad, self.yaw_rad, self.drag_s)))
            t += self.drag_s + self.hold_s
        return out

    def sample(self, t_s: ArrayLike) -> RefSample:
        """The hover point, then the drag leg: out east and back, with a hold after each move
        (the attitude and thrust excitation is on the command, not on the reference)."""
        t = as_time(t_s)
        moves = self._moves()
        if not moves:
            return make_sample(t, self.pos_enu_m, 0.0, 0.0, 0.0, self.yaw_rad, 0.0)
        if t.ndim == 0:  # the per-control-step case: the move under way or last begun
            start, move = self._move_at(float(t), moves)
            return replace(move.sample(float(t) - start), t_s=t)
        out = moves[0][1].sample(t - moves[0][0])
        fields_ = ("pos_enu_m", "vel_enu_m_s", "acc_enu_m_s2", "jerk_enu_m_s3", "yaw_rad",
                   "yaw_rate_rad_s")
        values = {f: getattr(out, f) for f in fields_}
        for start, move in moves[1:]:
            later = t >= start
            ref = move.sample(t - start)
            for f in fields_:
                v = getattr(ref, f)
                values[f] = np.where(later[:, None] if v.ndim == 2 else later, v, values[f])
        return RefSample(t, **values)

    @staticmethod
    def _move_at(t: float, moves: list[tuple[float, Transfer]]) -> tuple[float, Transfer]:
        """The move under way at t or last begun (the first before any)."""
        start, move = moves[0]
        for start_k, move_k in moves:
            if t >= start_k:
                start, move = start_k, move_k
        return start, move

    def point(self, t_s: float) -> RefPoint:
        """sample() at one time, on plain floats."""
        t = check_time(t_s)
        moves = self._moves()
        if not moves:
            zero = (0.0, 0.0, 0.0)
            return RefPoint(t, self.pos_enu_m, zero, zero, zero, self.yaw_rad, 0.0)
        start, move = self._move_at(t, moves)
        return move.point(t - start)._replace(t_s=t)

    def segments(self) -> list[tuple[str, float, float]]:
        """(axis, start, end) of each axis's excitation, seconds from the trajectory's start."""
        out, t = [], 0.0
        for axis in AXES:
            d = DEFAULT_EXCITATION[axis].duration_s(self.hold_s)
            out.append((axis, t, t + d))
            t += d
        return out

    @property
    def duration_s(self) -> float:
        """The flight's length: the excitation, the drag leg, and a hold after each."""
        moves = self._moves()
        return (moves[-1][0] + self.drag_s + self.hold_s if moves
                else self.segments()[-1][2] + self.hold_s)

    def peak(self, axis: str) -> float:
        """The largest excitation of ``axis`` (rad, or g for thrust)."""
        e = DEFAULT_EXCITATION[axis]
        return self.amplitude_scale * max(e.doublet, e.chirp)

    def excursion_bound_m(self, gravity_m_s2: float) -> tuple[float, float]:
        """(horizontal, vertical) metres the excitation alone moves the vehicle: the doublet's
        g A w^2 plus the chirp's g A / (2 pi f0)^2 at its slowest frequency. The LQI holding the
        point only reduces it, so the pre-flight check budgets it against the geofence and the
        floor."""
        def bound(e: AxisExcitation, tilt: bool) -> float:
            a = self.amplitude_scale
            d, c = (math.tan(a * e.doublet), math.tan(a * e.chirp)) if tilt else (
                a * e.doublet, a * e.chirp)
            return gravity_m_s2 * (d * e.doublet_width_s ** 2
                                   + c / (2.0 * math.pi * e.chirp_f0_hz) ** 2)
        return bound(ROLL_PITCH, True), bound(THRUST, False)

    def excitation(self, t_s: float, gravity_m_s2: float) -> tuple[float, float, float, float]:
        """What is added to u = (u1 [m/s^2], phi, theta, psi [rad]) at ``t_s``."""
        du = [0.0, 0.0, 0.0, 0.0]
        for axis, start, end in self.segments():
            if start <= t_s < end:
                v = self.amplitude_scale * DEFAULT_EXCITATION[axis].value(t_s - start, self.hold_s)
                du[AXIS_INPUT[axis]] = v * gravity_m_s2 if axis == "thrust" else v
                break
        return (du[0], du[1], du[2], du[3])

    def excitation_batch(self, t_s: FloatArray, gravity_m_s2: float) -> FloatArray:
        """excitation over an array of times: (N, 4)."""
        return np.array([self.excitation(float(t), gravity_m_s2) for t in np.ravel(t_s)])
