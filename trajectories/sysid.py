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
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from trajectories.base import RefSample, as_time, check_fields, make_sample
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


#: Defaults: about 6 deg of roll/pitch through the attitude loop's bandwidth (0.3-4 Hz), 15 deg
#: of yaw through the slower yaw loop's (0.1-1.5 Hz), 10 % of g of thrust.
ROLL_PITCH = AxisExcitation(math.radians(6.0), 0.4, math.radians(4.0), 0.3, 4.0, 12.0)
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
    drag_m: float = 8.0  #: length of the drag leg (east and back); 0: none
    drag_s: float = 6.0  #: duration of each way (peak speed 2.19 drag_m / drag_s)

    name = "sysid"

    def __post_init__(self) -> None:
        check_fields(self, positive=("hold_s", "amplitude_scale", "drag_s"),
                     nonnegative=("drag_m",))
        if self.amplitude_scale > 2.0:
            raise ValueError(f"Sysid.amplitude_scale must be <= 2, got {self.amplitude_scale!r}")

    def _legs(self) -> tuple[float, Transfer, Transfer]:
        """Start of the drag leg and its two rest-to-rest moves (out, back)."""
        t0 = self.segments()[-1][2] + self.hold_s
        far = (self.pos_enu_m[0] + self.drag_m, self.pos_enu_m[1], self.pos_enu_m[2])
        return (t0, Transfer(self.pos_enu_m, far, self.yaw_rad, self.yaw_rad, self.drag_s),
                Transfer(far, self.pos_enu_m, self.yaw_rad, self.yaw_rad, self.drag_s))

    def sample(self, t_s: ArrayLike) -> RefSample:
        """The hover point, then the drag leg: out east, a hold, back (the attitude and
        thrust excitation is on the command, not on the reference)."""
        t = as_time(t_s)
        if self.drag_m == 0.0:
            return make_sample(t, self.pos_enu_m, 0.0, 0.0, 0.0, self.yaw_rad, 0.0)
        t0, out, back = self._legs()
        t_back = t0 + self.drag_s + self.hold_s
        if t.ndim == 0:  # the per-control-step case
            return (out.sample(float(t) - t0) if float(t) < t_back
                    else back.sample(float(t) - t_back))
        a, b = out.sample(t - t0), back.sample(t - t_back)
        sel = t < t_back
        pick = lambda x, y: np.where(sel[:, None] if x.ndim == 2 else sel, x, y)  # noqa: E731
        return RefSample(t, *(pick(getattr(a, f), getattr(b, f)) for f in (
            "pos_enu_m", "vel_enu_m_s", "acc_enu_m_s2", "jerk_enu_m_s3", "yaw_rad",
            "yaw_rate_rad_s")))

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
        end = self.segments()[-1][2] + self.hold_s
        if self.drag_m > 0.0:
            end += 2.0 * (self.drag_s + self.hold_s)
        return end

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
