"""Hover reference: a fixed position and heading. Owns :class:`Hover`."""

from __future__ import annotations

from dataclasses import dataclass

from numpy.typing import ArrayLike

from trajectories.base import RefPoint, RefSample, as_time, check_fields, check_time, make_sample


@dataclass(frozen=True, slots=True)
class Hover:
    """Hold ``pos_enu_m`` (ENU metres) at heading ``yaw_rad``; all derivatives are zero."""

    pos_enu_m: tuple[float, float, float] = (0.0, 0.0, 2.0)
    yaw_rad: float = 0.0

    name = "hover"

    def __post_init__(self) -> None:
        check_fields(self)

    def sample(self, t_s: ArrayLike) -> RefSample:
        """The constant reference, shaped like ``t_s``."""
        return make_sample(as_time(t_s), self.pos_enu_m, 0.0, 0.0, 0.0, self.yaw_rad, 0.0)

    def point(self, t_s: float) -> RefPoint:
        """The constant reference on plain floats."""
        zero = (0.0, 0.0, 0.0)
        return RefPoint(check_time(t_s), self.pos_enu_m, zero, zero, zero, self.yaw_rad, 0.0)
