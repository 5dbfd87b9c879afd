"""Lissajous reference of the paper (Eqs. 34-35), slowed by a time scale to be flyable.

Owns the :class:`Lissajous` trajectory.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from trajectories.base import AxesTrajectory, check_fields, heading_ramp


@dataclass(frozen=True, slots=True)
class Lissajous(AxesTrajectory):
    """Paper Eqs. 34-35, ``x = A sin(a t + omega)``, ``y = B sin(b t)``, with ``t -> k t``.

    ``x = cx + A sin(a k t + phase)``, ``y = cy + B sin(b k t)``, ``z = cz`` (ENU metres),
    ``k = time_scale``. The literal paper form (``k = 1``) with the defaults needs per-axis
    accelerations up to 40/45 m/s^2 (x/y); ``k = 0.2`` brings the per-axis peaks down to
    1.6/1.8 m/s^2 and 4/3 m/s (the norms peak at about 2.3 m/s^2 and 5 m/s). The heading
    ramps continuously: ``yaw0 + yaw_rate * t``.
    """

    amplitude_x_m: float = 10.0
    amplitude_y_m: float = 5.0
    freq_x: float = 2.0
    freq_y: float = 3.0
    phase_rad: float = 0.0
    time_scale: float = 0.2
    center_enu_m: tuple[float, float, float] = (0.0, 0.0, 2.0)
    yaw0_rad: float = 0.0
    yaw_rate_rad_s: float = 0.1

    name = "lissajous"

    def __post_init__(self) -> None:
        check_fields(
            self, positive=("time_scale",), nonnegative=("amplitude_x_m", "amplitude_y_m")
        )

    def _axes(self, t: Any, cos: Callable[[Any], Any], sin: Callable[[Any], Any]
              ) -> tuple[Any, ...]:
        """The Lissajous figure per axis, for a float or an array t (AxesTrajectory)."""
        ax, ay = self.amplitude_x_m, self.amplitude_y_m
        wx, wy = self.freq_x * self.time_scale, self.freq_y * self.time_scale
        thx, thy = wx * t + self.phase_rad, wy * t
        sx, cx, sy, cy = sin(thx), cos(thx), sin(thy), cos(thy)
        x0, y0, z0 = self.center_enu_m
        return ((x0 + ax * sx, y0 + ay * sy, z0 + 0.0),
                (ax * wx * cx, ay * wy * cy, 0.0),
                (-ax * wx**2 * sx, -ay * wy**2 * sy, 0.0),
                (-ax * wx**3 * cx, -ay * wy**3 * cy, 0.0),
                *heading_ramp(t, self.yaw0_rad, self.yaw_rate_rad_s))
