"""Reference trajectories (flat outputs: ENU position and heading, with analytic derivatives).

Exports the sample type, the :class:`Trajectory` protocol, the concrete trajectories and
:func:`make_trajectory`, which builds one by name.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any

from quadmodel.tomlcheck import check_value
from trajectories.base import RefPoint, RefSample, Trajectory
from trajectories.helix import Helix
from trajectories.hover import Hover
from trajectories.line import Line
from trajectories.lissajous import Lissajous
from trajectories.shaping import Shifted, SmoothStart, SmoothStop, Transfer
from trajectories.sysid import Sysid

__all__ = ["Helix", "Hover", "Line", "Lissajous", "RefPoint", "RefSample", "Shifted", "SmoothStart", "SmoothStop", "Sysid", "Trajectory", "Transfer", "make_trajectory"]

#: the largest magnitude of a parameter make_trajectory accepts (m, s, rad, as the command
#: line's --radius, --omega, ...): far beyond any flyable reference, and far below where the
#: reference's derivatives (omega^3 r) overflow
MAX_PARAM = 1e4
_BY_NAME: dict[str, type[Any]] = {cls.name: cls for cls in (Helix, Lissajous, Hover, Line, Sysid)}


def make_trajectory(name: str, **params: Any) -> Trajectory:
    """Build the trajectory called ``name`` with keyword ``params`` (its dataclass fields).

    Each parameter must be a number (a 3-vector field: 3 numbers) of magnitude at most
    MAX_PARAM, the bound of the command line's trajectory options: the feasibility of what is
    left is the pre-flight check's (offboard.preflight). Errors name the parameter."""
    cls = _BY_NAME.get(name)
    if cls is None:
        raise ValueError(f"unknown trajectory {name!r}; valid names: {', '.join(sorted(_BY_NAME))}")
    defaults = {f.name: f.default for f in fields(cls)}
    unknown = sorted(set(params) - set(defaults))
    if unknown:
        raise ValueError(
            f"unknown parameter(s) for {name!r}: {', '.join(unknown)}; "
            f"valid: {', '.join(sorted(defaults))}"
        )
    for key, value in params.items():
        check_value(value, "vec3" if isinstance(defaults[key], tuple) else "number", key,
                    ValueError)
        if not all(abs(v) <= MAX_PARAM for v in (value if isinstance(value, list | tuple)
                                                  else (value,))):
            raise ValueError(f"{key} must be within +-{MAX_PARAM:g}, got {value!r}")
    traj: Trajectory = cls(**params)
    return traj
