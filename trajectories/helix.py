"""Helix reference: a circle of constant radius around a vertical axis with a steady climb.

Owns the :class:`Helix` trajectory. The centre of the circle is derived from the start point,
so ``p(0) == start_pos_enu_m`` for any phase.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from trajectories.base import AxesTrajectory, check_fields, heading_ramp


@dataclass(frozen=True, slots=True)
class Helix(AxesTrajectory):
    """``p(t) = c + (R cos(w t + phase), R sin(w t + phase), climb * t)`` in ENU metres.

    Path speed is ``R * |w| * sqrt(1 + (climb / (R w))**2)``, about 1.5 m/s by default. The
    heading is ``yaw0 + yaw_rate * t``; ``yaw_rate_rad_s=None`` means it turns with the helix
    (rate ``omega_rad_s``: one full turn every ``2 pi / omega``, 12.6 s by default).
    """

    radius_m: float = 3.0
    omega_rad_s: float = 0.5
    climb_rate_m_s: float = 0.1
    start_pos_enu_m: tuple[float, float, float] = (0.0, 0.0, 2.0)
    phase_rad: float = 0.0
    yaw0_rad: float = 0.0
    yaw_rate_rad_s: float | None = None

    name = "helix"

    def __post_init__(self) -> None:
        check_fields(self, positive=("radius_m",))

    @property
    def center_enu_m(self) -> tuple[float, float, float]:
        """Centre of the circle at ``t = 0`` (the axis passes through it)."""
        x0, y0, z0 = self.start_pos_enu_m
        r, ph = self.radius_m, self.phase_rad
        return (x0 - r * math.cos(ph), y0 - r * math.sin(ph), z0)

    def _axes(self, t: Any, cos: Callable[[Any], Any], sin: Callable[[Any], Any]
              ) -> tuple[Any, ...]:
        """The helix per axis, for a float or an array t (AxesTrajectory)."""
        r, w = self.radius_m, self.omega_rad_s
        th = w * t + self.phase_rad
        c, s = cos(th), sin(th)
        cx, cy, cz = self.center_enu_m
        climb = self.climb_rate_m_s
        rate = w if self.yaw_rate_rad_s is None else self.yaw_rate_rad_s
        return ((cx + r * c, cy + r * s, cz + climb * t),
                (-r * w * s, r * w * c, climb),
                (-r * w**2 * c, -r * w**2 * s, 0.0),
                (r * w**3 * s, -r * w**3 * c, 0.0),
                *heading_ramp(t, self.yaw0_rad, rate))
