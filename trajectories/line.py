"""Straight-line reference at constant speed, then a hold at the end. Owns :class:`Line`."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from trajectories.base import RefPoint, RefSample, as_time, check_fields, check_time, make_sample


@dataclass(frozen=True, slots=True)
class Line:
    """Fly from ``start_pos_enu_m`` to ``end_pos_enu_m`` (ENU metres) at ``speed_m_s``, then hold.

    The velocity jumps from ``speed * u`` to zero on arrival at ``t = duration_s`` (and from
    zero at ``t = 0``): acceleration and jerk are zero everywhere except these kinks, where they
    are not defined and reported as zero. Before ``t = 0`` the reference holds at the start.
    """

    start_pos_enu_m: tuple[float, float, float] = (0.0, 0.0, 2.0)
    end_pos_enu_m: tuple[float, float, float] = (10.0, 0.0, 2.0)
    speed_m_s: float = 1.0
    yaw_rad: float = 0.0

    name = "line"

    def __post_init__(self) -> None:
        check_fields(self, positive=("speed_m_s",))
        if self.length_m == 0.0:
            raise ValueError(
                "Line.end_pos_enu_m must differ from Line.start_pos_enu_m, "
                f"got {self.end_pos_enu_m!r} for both"
            )

    @property
    def length_m(self) -> float:
        """Distance from start to end."""
        return math.dist(self.end_pos_enu_m, self.start_pos_enu_m)

    @property
    def duration_s(self) -> float:
        """Time of arrival at the end."""
        return self.length_m / self.speed_m_s

    def sample(self, t_s: ArrayLike) -> RefSample:
        """Position along the segment, constant velocity while moving, zero after arrival."""
        t = as_time(t_s)
        start = np.asarray(self.start_pos_enu_m)
        delta = np.asarray(self.end_pos_enu_m) - start
        frac = np.clip(t / self.duration_s, 0.0, 1.0)[..., None]
        moving = ((t >= 0.0) & (t < self.duration_s))[..., None]
        vel = np.where(moving, delta * (self.speed_m_s / self.length_m), 0.0)
        return make_sample(t, start + frac * delta, vel, 0.0, 0.0, self.yaw_rad, 0.0)

    def point(self, t_s: float) -> RefPoint:
        """sample() at one time, on plain floats."""
        t = check_time(t_s)
        start, end = self.start_pos_enu_m, self.end_pos_enu_m
        length = self.length_m
        duration = length / self.speed_m_s
        frac = min(max(t / duration, 0.0), 1.0)
        k = self.speed_m_s / length if 0.0 <= t < duration else 0.0
        d = (end[0] - start[0], end[1] - start[1], end[2] - start[2])
        zero = (0.0, 0.0, 0.0)
        return RefPoint(t, (start[0] + frac * d[0], start[1] + frac * d[1], start[2] + frac * d[2]),
                        (d[0] * k, d[1] * k, d[2] * k), zero, zero, self.yaw_rad, 0.0)
