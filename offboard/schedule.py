"""Gain scheduling on the heading psi (Eq. 25 and the paper's continuous gain).

``discrete``: 12 gains designed at psi_k = pi/12 + k pi/6, gain k used while the wrapped heading
is in [k pi/6, (k+1) pi/6) (Eq. 25, with its last design point read as 23 pi/12).
``continuous``: K(psi) = K(0) T(psi), exact when Ktx = Kty and the x/y weights are equal
(docs/controller.md); otherwise a periodic cubic spline through a fine table of Riccati solutions.
All three meet one interface, so the controller does not care which it has: ``gain(psi)`` gives
K(psi) as an array; ``feedback(psi, e)`` gives the law's feedback K(psi) e on plain floats (the
per-step path; the continuous gain rotates the error, K(0) (T(psi) e), instead of K).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from offboard.design import Design
from quadmodel import state as S
from quadmodel.frames import wrap_2pi

FloatArray = NDArray[np.float64]
#: A gain as 4 rows of 16 plain floats (an LQR gain padded with zero sigma columns).
GainRows = tuple[tuple[float, ...], ...]
ScheduleKind = Literal["discrete", "continuous"]
SCHEDULE_KINDS: tuple[ScheduleKind, ...] = ("discrete", "continuous")

N_DISCRETE = 12
SECTOR_RAD = 2.0 * math.pi / N_DISCRETE


class GainSchedule(Protocol):
    """K(psi): 4 x 12 (LQR) or 4 x 16 (LQI)."""

    kind: ScheduleKind

    def gain(self, psi_rad: float) -> FloatArray:
        """The gain to use at heading psi (any real value: it is wrapped here)."""
        ...

    def feedback(self, psi_rad: float, error: Sequence[float]) -> list[float]:
        """K(psi) e for the 16 errors e = (x - x_ref, sigma) (sigma zero for LQR), the feedback
        of Eq. 29 on plain floats: equal to gain(psi) @ e."""
        ...


def gain_rows(k: FloatArray) -> GainRows:
    """K (4 x 12 or 4 x 16) as rows of 16 plain floats, zero-padded."""
    pad = [0.0] * (S.N_STATES + 4 - k.shape[1])
    return tuple(tuple(row + pad) for row in np.asarray(k, dtype=float).tolist())


def times_rows(rows: GainRows, e: Sequence[float]) -> list[float]:
    """The 4 x 16 product rows @ e on plain floats (unrolled: a third of a generic loop's cost)."""
    e0, e1, e2, e3, e4, e5, e6, e7, e8, e9, e10, e11, e12, e13, e14, e15 = e
    out = []
    for k0, k1, k2, k3, k4, k5, k6, k7, k8, k9, k10, k11, k12, k13, k14, k15 in rows:
        out.append(k0 * e0 + k1 * e1 + k2 * e2 + k3 * e3 + k4 * e4 + k5 * e5 + k6 * e6
                   + k7 * e7 + k8 * e8 + k9 * e9 + k10 * e10 + k11 * e11 + k12 * e12
                   + k13 * e13 + k14 * e14 + k15 * e15)
    return out


class DiscreteSchedule:
    """Eq. 25: 12 gains at sector centres, switched by the wrapped heading."""

    kind: ScheduleKind = "discrete"

    def __init__(self, design: Design) -> None:
        self.points_rad = SECTOR_RAD * (np.arange(N_DISCRETE) + 0.5)
        self.gains = np.stack([design.gain(float(p)) for p in self.points_rad])
        self._rows = [gain_rows(k) for k in self.gains]

    def sector(self, psi_rad: float) -> int:
        w = float(psi_rad) % math.tau  # wrap_2pi on a float: Python's % is numpy's mod
        if w >= math.tau:
            w -= math.tau
        return int(w // SECTOR_RAD) % N_DISCRETE

    def gain(self, psi_rad: float) -> FloatArray:
        return self.gains[self.sector(psi_rad)]

    def feedback(self, psi_rad: float, error: Sequence[float]) -> list[float]:
        return times_rows(self._rows[self.sector(psi_rad)], error)


class RotationSchedule:
    """Continuous gain K(psi) = K(0) T(psi): rotate three column pairs of K(0)."""

    kind: ScheduleKind = "continuous"

    def __init__(self, design: Design) -> None:
        if not design.rotation_exact:
            raise ValueError("the rotation identity needs Ktx = Kty and x/y-symmetric weights")
        self.k0 = design.gain(0.0)
        n = self.k0.shape[1]
        self._pairs = [(S.X, S.Y), (S.VX, S.VY)] + ([(12, 13)] if n == 16 else [])
        self._rows0 = gain_rows(self.k0)

    def gain(self, psi_rad: float) -> FloatArray:
        c, s = math.cos(psi_rad), math.sin(psi_rad)
        k = self.k0.copy()
        for i, j in self._pairs:
            ki, kj = self.k0[:, i], self.k0[:, j]
            k[:, i] = c * ki - s * kj
            k[:, j] = s * ki + c * kj
        return k

    def feedback(self, psi_rad: float, error: Sequence[float]) -> list[float]:
        """K(psi) e = K(0) (T(psi) e): T(psi) applies R(psi)^T to the (x, y), (vx, vy) and
        (sigma_x, sigma_y) pairs of the error (indices 0-1, 3-4, 12-13), so K is never rotated."""
        c, s = math.cos(psi_rad), math.sin(psi_rad)
        e0, e1, e2, e3, e4, e5, e6, e7, e8, e9, e10, e11, e12, e13, e14, e15 = error
        # T(psi) e, then times_rows's product written out here (one call less per step)
        e0, e1 = c * e0 + s * e1, c * e1 - s * e0
        e3, e4 = c * e3 + s * e4, c * e4 - s * e3
        e12, e13 = c * e12 + s * e13, c * e13 - s * e12
        out = []
        for k0, k1, k2, k3, k4, k5, k6, k7, k8, k9, k10, k11, k12, k13, k14, k15 in self._rows0:
            out.append(k0 * e0 + k1 * e1 + k2 * e2 + k3 * e3 + k4 * e4 + k5 * e5 + k6 * e6
                       + k7 * e7 + k8 * e8 + k9 * e9 + k10 * e10 + k11 * e11 + k12 * e12
                       + k13 * e13 + k14 * e14 + k15 * e15)
        return out


class TableSchedule:
    """Continuous gain from a periodic cubic spline through Riccati solutions every 360/n deg."""

    kind: ScheduleKind = "continuous"

    def __init__(self, design: Design, n_points: int = 72) -> None:
        from scipy.interpolate import CubicSpline  # scipy loads only for a table schedule
        psi = np.linspace(0.0, 2.0 * math.pi, n_points + 1)
        gains = [design.gain(float(p)) for p in psi[:-1]]
        gains.append(gains[0])
        self._spline = CubicSpline(psi, np.stack(gains), axis=0, bc_type="periodic")

    def gain(self, psi_rad: float) -> FloatArray:
        return np.asarray(self._spline(float(wrap_2pi(psi_rad))), dtype=float)

    def feedback(self, psi_rad: float, error: Sequence[float]) -> list[float]:
        return times_rows(gain_rows(self.gain(psi_rad)), error)


def make_schedule(design: Design, kind: ScheduleKind) -> GainSchedule:
    """The schedule of the given kind; ``continuous`` is exact where the symmetry holds."""
    if kind == "discrete":
        return DiscreteSchedule(design)
    if kind == "continuous":
        return RotationSchedule(design) if design.rotation_exact else TableSchedule(design)
    raise ValueError(f"schedule must be one of {', '.join(SCHEDULE_KINDS)}, got {kind!r}")


def max_rel_error_vs_care(design: Design, schedule: GainSchedule,
                          headings_rad: FloatArray) -> float:
    """max over headings of max|K_sched - K_care| / max|K_care| (a fresh CARE at each)."""
    worst = 0.0
    for psi in headings_rad:
        k_care = design.gain(float(psi))
        err = np.abs(schedule.gain(float(psi)) - k_care).max() / np.abs(k_care).max()
        worst = max(worst, float(err))
    return worst
