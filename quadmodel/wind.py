"""The wind a vehicle flies in: a mean wind, Dryden turbulence and discrete 1-cosine gusts.

Turbulence is the Dryden low-altitude form of MIL-F-8785C section 3.7 (also MIL-HDBK-1797 and
MATLAB's Dryden Wind Turbulence Model block). With h the altitude in feet, clipped to
[10, 1000] ft and k = 0.177 + 0.000823 h: L_w = h, L_u = L_v = h / k^1.2 (converted to metres),
sigma_w = 0.1 W20 and sigma_u = sigma_v = sigma_w / k^0.4, W20 being the wind speed at 20 ft.
W20 is a named level's (TURBULENCE_W20_M_S) or, for MEAN_WIND, the horizontal speed of the mean
wind itself: the mean wind here is the same at every height (no shear), so it is also the wind
at 20 ft. A numeric intensity is sigma_u = sigma_v itself; sigma_w = sigma_u k^0.4. A wind table
(from_table) that gives a mean wind and no turbulence has MEAN_WIND: a named wind is as
turbulent as its speed says.
The spectra are H_u(s) = sigma_u sqrt(2 L_u / (pi V)) / (1 + (L_u/V) s) and
H_v(s) = sigma_v sqrt(L_v / (pi V)) (1 + sqrt(3) (L_v/V) s) / (1 + (L_v/V) s)^2 (w alike).
u lies along the horizontal mean wind (east when it is below 0.1 m/s), v horizontal to its left,
w up; the output is rotated into ENU.

Simplifications: the frozen field is carried past a near-hovering vehicle by the mean wind
(Taylor's hypothesis), so V = max(|mean wind|, min_airspeed_m_s), not the vehicle's airspeed;
the scales use the fixed ``altitude_m``, not the vehicle's height, so the filters are
time-invariant. u is an exact AR(1); v and w are the second-order filter discretized exactly for
a zero-order-held white input and scaled to a stationary variance of exactly sigma^2. Every
filter starts in its stationary distribution (no warm-up transient).

A gust (MIL-F-8785C section 3.7.3, the full 1-cosine shape; CS-25.341(a) uses the same shape
with gradient H = half the length) adds A/2 (1 - cos(2 pi (t - t0) / T)) for t0 <= t <= t0 + T.

step() runs on plain floats with the white noise drawn in blocks, about 1 us per call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from scipy.linalg import expm, solve_discrete_lyapunov

from quadmodel.params import ParamsError

Vec3 = tuple[float, float, float]
KNOT_M_S = 0.514444
FOOT_M = 0.3048
TURBULENCE_W20_M_S = {"light": 15 * KNOT_M_S, "moderate": 30 * KNOT_M_S, "severe": 45 * KNOT_M_S}
#: the turbulence level of the mean wind: W20 = its horizontal speed (module docstring)
MEAN_WIND = "mean-wind"
TURBULENCE_LEVELS = (*TURBULENCE_W20_M_S, MEAN_WIND)
_NOISE_BLOCK = 1024


def _vec3(value: Any, name: str) -> Vec3:
    if (not isinstance(value, (tuple, list)) or len(value) != 3 or not all(
            isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c)
            for c in value)):
        raise ParamsError(f"{name} must be 3 finite numbers in m/s, got {value!r}")
    return (float(value[0]), float(value[1]), float(value[2]))


def _number(value: Any, name: str, rule: str) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or not (value > 0 if rule == "> 0" else value >= 0):
        raise ParamsError(f"{name} must be a finite number {rule}, got {value!r}")
    return float(value)


@dataclass(frozen=True, slots=True)
class Gust:
    """One discrete 1-cosine gust: starts at t_s, lasts duration_s, peaks at amplitude (ENU)."""

    t_s: float
    duration_s: float
    amplitude_enu_m_s: Vec3

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_s", _number(self.t_s, "gust.t_s", ">= 0"))
        object.__setattr__(self, "duration_s", _number(self.duration_s, "gust.duration_s", "> 0"))
        object.__setattr__(self, "amplitude_enu_m_s",
                           _vec3(self.amplitude_enu_m_s, "gust.amplitude_enu_m_s"))


@dataclass(frozen=True, slots=True)
class DrydenScales:
    """Dryden sigmas (u, v, w) [m/s], lengths (u, v, w) [m] and the airspeed V [m/s]."""

    sigma_m_s: Vec3
    length_m: Vec3
    airspeed_m_s: float


@dataclass(frozen=True, slots=True)
class WindParams:
    """The wind: mean (ENU), turbulence intensity ('light' | 'moderate' | 'severe' |
    'mean-wind', the level of the mean wind | a horizontal sigma in m/s, 0 = none), the altitude
    of the scales, the minimum airspeed V and the gusts."""

    mean_enu_m_s: Vec3 = (0.0, 0.0, 0.0)
    turbulence: str | float = 0.0
    altitude_m: float = 5.0
    min_airspeed_m_s: float = 1.0
    gusts: tuple[Gust, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "mean_enu_m_s", _vec3(self.mean_enu_m_s, "wind.mean_enu_m_s"))
        t = self.turbulence
        named = isinstance(t, str) and t in TURBULENCE_LEVELS
        sigma = (isinstance(t, (int, float)) and not isinstance(t, bool) and math.isfinite(t)
                 and t >= 0)
        if not (named or sigma):
            raise ParamsError("wind.turbulence must be light, moderate, severe, mean-wind or a "
                              f"sigma >= 0 in m/s, got {t!r}")
        object.__setattr__(self, "altitude_m", _number(self.altitude_m, "wind.altitude_m", ">= 0"))
        object.__setattr__(self, "min_airspeed_m_s",
                           _number(self.min_airspeed_m_s, "wind.min_airspeed_m_s", "> 0"))
        if not isinstance(self.gusts, (tuple, list)) or not all(
                isinstance(g, Gust) for g in self.gusts):
            raise ParamsError(f"wind.gusts must be a sequence of Gust, got {self.gusts!r}")
        object.__setattr__(self, "gusts", tuple(self.gusts))

    @property
    def turbulent(self) -> bool:
        """True when the turbulence has a sigma above zero."""
        return self.dryden().sigma_m_s[0] > 0.0

    @property
    def active(self) -> bool:
        """True when the wind is more than a constant mean (turbulence or gusts)."""
        return self.turbulent or bool(self.gusts)

    def w20_m_s(self) -> float | None:
        """W20, the wind speed at 20 ft the turbulence is set by [m/s] (None: a given sigma)."""
        t = self.turbulence
        if t == MEAN_WIND:
            return math.hypot(self.mean_enu_m_s[0], self.mean_enu_m_s[1])
        return TURBULENCE_W20_M_S[t] if isinstance(t, str) else None

    def dryden(self) -> DrydenScales:
        """The Dryden sigmas, lengths and airspeed V of this wind (module docstring)."""
        h_ft = min(max(self.altitude_m / FOOT_M, 10.0), 1000.0)
        k = 0.177 + 0.000823 * h_ft
        w20 = self.w20_m_s()
        if w20 is not None:
            sigma_w = 0.1 * w20
            sigma_uv = sigma_w / k ** 0.4
        else:
            sigma_uv = float(self.turbulence)
            sigma_w = sigma_uv * k ** 0.4
        l_uv = h_ft / k ** 1.2 * FOOT_M
        airspeed = max(math.sqrt(sum(c * c for c in self.mean_enu_m_s)), self.min_airspeed_m_s)
        return DrydenScales((sigma_uv, sigma_uv, sigma_w), (l_uv, l_uv, h_ft * FOOT_M), airspeed)

    @classmethod
    def from_table(cls, table: dict[str, Any], where: str) -> WindParams:
        """A WindParams from a TOML table; gusts = [{t_s=, duration_s=, amplitude_enu_m_s=}].
        A table with a mean wind and no turbulence has the turbulence of its mean (MEAN_WIND);
        turbulence = 0 asks for a steady wind."""
        _check_keys(table, {f.name for f in fields(cls)}, where)
        kwargs = {k: tuple(v) if isinstance(v, list) and k != "gusts" else v
                  for k, v in table.items()}
        if "mean_enu_m_s" in table and "turbulence" not in table:
            kwargs["turbulence"] = MEAN_WIND
        gusts = table.get("gusts", [])
        if not isinstance(gusts, list):
            raise ParamsError(f"{where}: wind.gusts must be a list of tables, got {gusts!r}")
        kwargs["gusts"] = tuple(_gust(g, f"{where} gusts[{i}]") for i, g in enumerate(gusts))
        try:
            return cls(**kwargs)
        except ParamsError as exc:
            raise ParamsError(f"{where}: {exc}") from None


def _check_keys(table: Any, known: set[str], where: str, required: bool = False) -> None:
    if not isinstance(table, dict):
        raise ParamsError(f"{where}: must be a table, got {table!r}")
    unknown = sorted(set(table) - known)
    if unknown:
        raise ParamsError(f"{where}: unknown field(s) {', '.join(unknown)}; "
                          f"known: {', '.join(sorted(known))}")
    missing = sorted(known - set(table)) if required else []
    if missing:
        raise ParamsError(f"{where}: missing field(s) {', '.join(missing)}")


def _gust(table: Any, where: str) -> Gust:
    _check_keys(table, {f.name for f in fields(Gust)}, where, required=True)
    try:
        return Gust(table["t_s"], table["duration_s"], table["amplitude_enu_m_s"])
    except ParamsError as exc:
        raise ParamsError(f"{where}: {exc}") from None


def _second_order(sigma: float, tau_s: float, dt_s: float
                  ) -> tuple[list[list[float]], list[float], list[float], list[list[float]]]:
    """(Ad, Bd, C, P): (1 + sqrt(3) tau s) / (1 + tau s)^2 with ZOH white input n_k / sqrt(dt),
    C scaled to a stationary output variance sigma^2, P the stationary state covariance."""
    a = np.array([[0.0, 1.0], [-1.0 / tau_s ** 2, -2.0 / tau_s]])
    m = np.zeros((3, 3))
    m[:2, :2], m[1, 2] = a, 1.0
    e = expm(m * dt_s)
    ad, bd = e[:2, :2], e[:2, 2:] / math.sqrt(dt_s)
    c = np.array([1.0, math.sqrt(3.0) * tau_s]) / tau_s ** 2
    p = solve_discrete_lyapunov(ad, bd @ bd.T)
    c = c * (sigma / math.sqrt(float(c @ p @ c)))
    return ad.tolist(), bd.ravel().tolist(), c.tolist(), p.tolist()


class WindField:
    """The wind of one run, advanced by step() at a fixed dt_s; seeded by rng."""

    __slots__ = ("_coef", "_gusts", "_i", "_k", "_mean", "_noise", "_rng", "_rot", "_s", "_t",
                 "_turb", "_uvw", "_wind", "dt_s", "params", "scales")

    def __init__(self, params: WindParams, rng: np.random.Generator, dt_s: float = 1e-3) -> None:
        self.params, self.scales = params, params.dryden()
        self.dt_s = _number(dt_s, "dt_s", "> 0")
        self._rng, self._k, self._t, self._mean = rng, 0, 0.0, params.mean_enu_m_s
        self._gusts = [(g.t_s, g.t_s + g.duration_s, 2.0 * math.pi / g.duration_s,
                        *g.amplitude_enu_m_s) for g in params.gusts]
        self._turb = params.turbulent
        self._uvw: Vec3 = (0.0, 0.0, 0.0)
        self._s = [0.0] * 5                      # u; v (2 states); w (2 states)
        self._noise: list[list[float]] = []
        self._i = _NOISE_BLOCK
        e, n = self._mean[0], self._mean[1]
        hn = math.hypot(e, n)
        self._rot = (e / hn, n / hn) if hn >= 0.1 else (1.0, 0.0)
        self._coef: tuple[float, ...] = ()
        if self._turb:
            (su, sv, sw), (lu, lv, lw) = self.scales.sigma_m_s, self.scales.length_m
            v = self.scales.airspeed_m_s
            au = math.exp(-v * dt_s / lu)
            coef: list[float] = [au, su * math.sqrt(1.0 - au * au)]
            s0 = [su * rng.standard_normal()]
            for sigma, length in ((sv, lv), (sw, lw)):
                ad, bd, c, p = _second_order(sigma, length / v, dt_s)
                coef += [*ad[0], *ad[1], *bd, *c]
                s0 += rng.multivariate_normal([0.0, 0.0], p, method="cholesky").tolist()
            self._s, self._coef = s0, tuple(coef)
            self._uvw = (s0[0], coef[8] * s0[1] + coef[9] * s0[2],
                         coef[16] * s0[3] + coef[17] * s0[4])
        self._wind = self._compose()

    def _compose(self) -> Vec3:
        e, n, up = self._mean
        if self._turb:
            tu, tv, tw = self._uvw
            c, s = self._rot
            e, n, up = e + c * tu - s * tv, n + s * tu + c * tv, up + tw
        t = self._t
        for t0, t1, w, ax, ay, az in self._gusts:
            if t0 <= t <= t1:
                g = 0.5 * (1.0 - math.cos(w * (t - t0)))
                e, n, up = e + g * ax, n + g * ay, up + g * az
        return (e, n, up)

    def step(self) -> Vec3:
        """Advance one dt_s; the wind ENU now (mean + turbulence + gusts) [m/s]."""
        self._k += 1
        self._t = self._k * self.dt_s
        if self._turb:
            i = self._i
            if i == _NOISE_BLOCK:
                self._noise, i = self._rng.standard_normal((_NOISE_BLOCK, 3)).tolist(), 0
            nu, nv, nw = self._noise[i]
            self._i = i + 1
            (au, bu, v11, v12, v21, v22, vb1, vb2, vc1, vc2,
             w11, w12, w21, w22, wb1, wb2, wc1, wc2) = self._coef
            u, v1, v2, w1, w2 = self._s
            u = au * u + bu * nu
            v1, v2 = v11 * v1 + v12 * v2 + vb1 * nv, v21 * v1 + v22 * v2 + vb2 * nv
            w1, w2 = w11 * w1 + w12 * w2 + wb1 * nw, w21 * w1 + w22 * w2 + wb2 * nw
            self._s = [u, v1, v2, w1, w2]
            self._uvw = (u, vc1 * v1 + vc2 * v2, wc1 * w1 + wc2 * w2)
        elif not self._gusts:
            return self._wind
        self._wind = self._compose()
        return self._wind

    @property
    def wind_enu_m_s(self) -> Vec3:
        """The wind ENU at t_s [m/s]."""
        return self._wind

    @property
    def t_s(self) -> float:
        """Time since the start of the run [s]."""
        return self._t

    def turbulence_uvw_m_s(self) -> Vec3:
        """The current Dryden components (u along the mean wind, v to its left, w up) [m/s]."""
        return self._uvw


class BatchWindField:
    """N WindFields stepped in lockstep (numpy), taken over as they stand: the same filters, the
    same random numbers, vehicle by vehicle. Gusts are not supported (a campaign has none)."""

    def __init__(self, fields: list[WindField | None], wind_enu_m_s: np.ndarray) -> None:
        """``fields`` (None: a constant wind), ``wind_enu_m_s`` (N, 3): the wind now."""
        if any(f is not None and f._gusts for f in fields):
            raise ParamsError("BatchWindField does not take gusts")
        turb = [i for i, f in enumerate(fields) if f is not None and f._turb]
        if len({fields[i]._i for i in turb}) > 1:  # type: ignore[union-attr]
            raise ParamsError("BatchWindField needs wind fields stepped in lockstep")
        n = len(fields)
        self._turb = turb
        self._mask = np.zeros((n, 1), dtype=bool)
        self._mask[turb] = True
        self._rngs = [fields[i]._rng for i in turb]  # type: ignore[union-attr]
        self._i = fields[turb[0]]._i if turb else _NOISE_BLOCK  # type: ignore[union-attr]
        coef = np.zeros((n, 18))
        state = np.zeros((n, 5))
        rot = np.tile([1.0, 0.0], (n, 1))
        mean = np.zeros((n, 3))
        noise = np.zeros((_NOISE_BLOCK, 3, n))  # (step, axis, vehicle): rows contiguous
        for i in turb:
            f = fields[i]
            assert f is not None
            coef[i], state[i], rot[i], mean[i] = f._coef, f._s, f._rot, f._mean
            if f._noise:
                noise[:, :, i] = f._noise
        wind = np.array(wind_enu_m_s, dtype=float)
        keep = ~self._mask[:, 0]
        mean[keep] = wind[keep]  # a constant wind: the mean alone, its filters at zero
        self._c = [coef[:, j] for j in range(18)]
        self._s = [state[:, j] for j in range(5)]
        self._cos, self._sin = rot[:, 0].copy(), rot[:, 1].copy()
        self._mean = [mean[:, j].copy() for j in range(3)]
        self._noise = noise
        self.wind_enu_m_s = [wind[:, j].copy() for j in range(3)]

    def step(self) -> list[np.ndarray]:
        """Advance one dt_s; the winds ENU [m/s] as three (N,) arrays (east, north, up); a
        constant one stays bit for bit what it was (its filters are zero)."""
        if not self._turb:
            return self.wind_enu_m_s
        i = self._i
        if i == _NOISE_BLOCK:
            for v, rng in zip(self._turb, self._rngs):
                self._noise[:, :, v] = rng.standard_normal((_NOISE_BLOCK, 3))
            i = 0
        nu, nv, nw = self._noise[i]
        self._i = i + 1
        (au, bu, v11, v12, v21, v22, vb1, vb2, vc1, vc2,
         w11, w12, w21, w22, wb1, wb2, wc1, wc2) = self._c
        u, v1, v2, w1, w2 = self._s
        u = au * u + bu * nu
        v1, v2 = v11 * v1 + v12 * v2 + vb1 * nv, v21 * v1 + v22 * v2 + vb2 * nv
        w1, w2 = w11 * w1 + w12 * w2 + wb1 * nw, w21 * w1 + w22 * w2 + wb2 * nw
        self._s = [u, v1, v2, w1, w2]
        tv, tw = vc1 * v1 + vc2 * v2, wc1 * w1 + wc2 * w2
        c, s = self._cos, self._sin
        e, n, up = self._mean
        self.wind_enu_m_s = [e + c * u - s * tv, n + s * u + c * tv, up + tw]
        return self.wind_enu_m_s
