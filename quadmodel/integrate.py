"""Fixed-step classical Runge-Kutta (RK4) integration."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def rk4_step(fun: Callable[[FloatArray], FloatArray], x: FloatArray, dt_s: float) -> FloatArray:
    """One RK4 step of x' = fun(x) over dt_s (inputs held constant over the step)."""
    k1 = fun(x)
    k2 = fun(x + 0.5 * dt_s * k1)
    k3 = fun(x + 0.5 * dt_s * k2)
    k4 = fun(x + dt_s * k3)
    return x + (dt_s / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
