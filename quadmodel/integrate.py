"""Fixed-step classical Runge-Kutta (RK4) integration."""

from __future__ import annotations

from collections.abc import Callable, Sequence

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


def rk4_step_rigid(rates: Callable[..., tuple[float, ...]], x: Sequence[float],
                   u: Sequence[float], dt_s: float) -> list[float]:
    """One RK4 step of a 12-state rigid body on plain floats (a fused rk4_step).

    x = (position, velocity, six more states); position' = velocity and
    ``rates(*x[3:], u)`` gives the derivatives of the other nine. Position is not an argument
    of ``rates``, so the stages skip it. Same arithmetic as rk4_step, without numpy overhead.
    """
    x0, y0, z0, vx, vy, vz, a, b, c, p, q, r = x
    h = 0.5 * dt_s
    k0, k1, k2, k3, k4, k5, k6, k7, k8 = rates(vx, vy, vz, a, b, c, p, q, r, u)
    vx2, vy2, vz2 = vx + h * k0, vy + h * k1, vz + h * k2
    l0, l1, l2, l3, l4, l5, l6, l7, l8 = rates(vx2, vy2, vz2, a + h * k3, b + h * k4,
                                               c + h * k5, p + h * k6, q + h * k7,
                                               r + h * k8, u)
    vx3, vy3, vz3 = vx + h * l0, vy + h * l1, vz + h * l2
    m0, m1, m2, m3, m4, m5, m6, m7, m8 = rates(vx3, vy3, vz3, a + h * l3, b + h * l4,
                                               c + h * l5, p + h * l6, q + h * l7,
                                               r + h * l8, u)
    vx4, vy4, vz4 = vx + dt_s * m0, vy + dt_s * m1, vz + dt_s * m2
    n0, n1, n2, n3, n4, n5, n6, n7, n8 = rates(vx4, vy4, vz4, a + dt_s * m3, b + dt_s * m4,
                                               c + dt_s * m5, p + dt_s * m6, q + dt_s * m7,
                                               r + dt_s * m8, u)
    s = dt_s / 6.0
    return [x0 + s * (vx + 2.0 * vx2 + 2.0 * vx3 + vx4),
            y0 + s * (vy + 2.0 * vy2 + 2.0 * vy3 + vy4),
            z0 + s * (vz + 2.0 * vz2 + 2.0 * vz3 + vz4),
            vx + s * (k0 + 2.0 * l0 + 2.0 * m0 + n0),
            vy + s * (k1 + 2.0 * l1 + 2.0 * m1 + n1),
            vz + s * (k2 + 2.0 * l2 + 2.0 * m2 + n2),
            a + s * (k3 + 2.0 * l3 + 2.0 * m3 + n3),
            b + s * (k4 + 2.0 * l4 + 2.0 * m4 + n4),
            c + s * (k5 + 2.0 * l5 + 2.0 * m5 + n5),
            p + s * (k6 + 2.0 * l6 + 2.0 * m6 + n6),
            q + s * (k7 + 2.0 * l7 + 2.0 * m7 + n7),
            r + s * (k8 + 2.0 * l8 + 2.0 * m8 + n8)]
