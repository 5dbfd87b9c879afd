"""Reference trajectories (flat outputs: ENU position and heading, with analytic derivatives).

Exports the sample type, the :class:`Trajectory` protocol, the concrete trajectories and
:func:`make_trajectory`, which builds one by name.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any

from trajectories.base import RefPoint, RefSample, Trajectory
from trajectories.helix import Helix
from trajectories.hover import Hover
from trajectories.line import Line
from trajectories.lissajous import Lissajous
from trajectories.shaping import Shifted, SmoothStart, SmoothStop, Transfer
from trajectories.sysid import Sysid

__all__ = ["Helix", "Hover", "Line", "Lissajous", "RefPoint", "RefSample", "Shifted", "SmoothStart", "SmoothStop", "Sysid", "Trajectory", "Transfer", "make_trajectory"]

_BY_NAME: dict[str, type[Any]] = {cls.name: cls for cls in (Helix, Lissajous, Hover, Line, Sysid)}


def make_trajectory(name: str, **params: Any) -> Trajectory:
    """Build the trajectory called ``name`` with keyword ``params`` (its dataclass fields)."""
    cls = _BY_NAME.get(name)
    if cls is None:
        raise ValueError(f"unknown trajectory {name!r}; valid names: {', '.join(sorted(_BY_NAME))}")
    valid = {f.name for f in fields(cls)}
    unknown = sorted(set(params) - valid)
    if unknown:
        raise ValueError(
            f"unknown parameter(s) for {name!r}: {', '.join(unknown)}; "
            f"valid: {', '.join(sorted(valid))}"
        )
    traj: Trajectory = cls(**params)
    return traj
