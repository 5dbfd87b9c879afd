"""Tracking and control-quality figures (DESIGN.md section 9), computed from logged arrays.

- ss_error: mean absolute error over the last 25 % of the run, per tracked output
  (x, y, z in m; psi in rad, wrapped). The references are time-varying, so this is a tracking
  error at the end of the run, which is how the paper's "steady-state error" reads.
- rmse: root-mean-square error over the whole run, same outputs and units.
- chattering: mean absolute change of each input per second, divided by that input's admissible
  range (from the mixer's rotor limits); ``mean`` averages the four channels.
- saturated_fraction: share of control steps during which any rotor force was clipped.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from quadmodel import state as S
from quadmodel.frames import wrap_pi

FloatArray = NDArray[np.float64]
AXES = ("x", "y", "z", "psi")


def tracking_errors(x: FloatArray, x_ref: FloatArray) -> FloatArray:
    """(N, 4) errors on (x, y, z, psi), psi wrapped to (-pi, pi]."""
    e = x[:, list(S.TRACKED)] - x_ref[:, list(S.TRACKED)]
    e[:, 3] = wrap_pi(e[:, 3])
    return e


def ss_error(errors: FloatArray, tail: float = 0.25) -> dict[str, float]:
    """Mean absolute error over the last ``tail`` of the samples, per axis."""
    n = max(1, int(round(len(errors) * tail)))
    return dict(zip(AXES, np.abs(errors[-n:]).mean(axis=0).tolist()))


def rmse(errors: FloatArray) -> dict[str, float]:
    """Root-mean-square error per axis."""
    return dict(zip(AXES, np.sqrt((errors**2).mean(axis=0)).tolist()))


def chattering(t_s: FloatArray, u: FloatArray, input_range: FloatArray) -> dict[str, float]:
    """Mean |du|/dt per channel, normalized by the channel's range, and their mean."""
    duration = float(t_s[-1] - t_s[0])
    per = np.abs(np.diff(u, axis=0)).sum(axis=0) / duration / np.asarray(input_range)
    out = {f"u{i + 1}": float(v) for i, v in enumerate(per)}
    out["mean"] = float(per.mean())
    return out


def reduction_percent(before: float, after: float) -> float | None:
    """100 (before - after) / before; None when before is 0."""
    return None if before == 0.0 else 100.0 * (before - after) / before
