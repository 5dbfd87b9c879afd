"""System identification from flight data: the design model's constants of a real vehicle.

Owns the fits and the identified vehicle file. Pure: arrays in (offboard.logdata reads logs),
results out; scipy does the optimizing and the least squares.

- **Attitude loops** (roll, pitch, yaw): the design model of the autopilot's attitude and rate
  loops, DESIGN.md section 5, with an input delay tau,

      angle'' = kr (ka (angle_sp(t - tau) - angle) - angle'),

  is simulated (exact zero-order-hold discretization, scipy.signal) from the logged setpoint
  and fitted to the measured angle and rate by scipy.optimize.least_squares over (ka, kr, tau).
- **Thrust**: PX4's thrust model (offboard.hover), a_z + g = g T cos(phi) cos(theta) / T_hover
  - d_z v_z, fitted by linear least squares over windows of WINDOW_S: the hover thrust and the
  vertical drag.
- **Horizontal drag**: a_xy = (g T / T_hover) (R e_z)_xy - d_xy v_xy + c (c: the mean wind's
  drag), the same way.

Fit quality: VAF (variance accounted for, 1 - var(e) / var(y)), NRMSE (rms(e) / std(y)) and 95 %
confidence intervals from the Jacobian, widened by the residuals' integrated autocorrelation
time.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from quadmodel import state as S
from quadmodel.params import VehicleFile

FloatArray = NDArray[np.float64]
ANGLE_AXES = ("roll", "pitch", "yaw")
ANGLE_INDEX = {"roll": (S.PHI, S.P, 0), "pitch": (S.THETA, S.Q, 1), "yaw": (S.PSI, S.R, 2)}
#: the smallest rms of the setpoint's variation (over EXCITATION_WINDOW_S) that identifies an
#: axis, radians
MIN_EXCITATION = {"roll": math.radians(0.5), "pitch": math.radians(0.5),
                  "yaw": math.radians(1.0)}
EXCITATION_WINDOW_S = 2.0
EXCITED_SHARE = 0.3
EXCITED_PAD_S = 2.0
MIN_EXCITED_S = 5.0
MIN_USABLE_S = 5.0  #: of samples an axis's fit needs
MAX_LAG = 2000  #: autocorrelation lags the confidence intervals look at
MAX_GAP = 2.5  #: samples of the median interval: a longer gap is a fade, not data
#: the longest setpoint gap over which the last setpoint is taken to hold: PX4's COM_OF_LOSS_T
#: default (the autopilot flies the last setpoint it had until then)
SETPOINT_HOLD_S = 1.0
LINEAR_ERROR_RAD = math.radians(20.0)
LINEAR_PAD_S = 2.0
WINDOW_S = 0.5  #: the thrust and drag fits' averaging window
MIN_SEGMENT_S = 10.0  #: airborne spans shorter than this are not used
TRIM_S = 1.0  #: cut from each end of an airborne span (take-off and touch-down)
MAX_DELAY_S = 0.3
Z95 = 1.959964


class IdentifyError(ValueError):
    """Data that cannot identify what was asked: names the log and what is missing."""


@dataclass(frozen=True)
class Series:
    """One airborne span resampled on a uniform grid: what every fit reads."""

    path: str
    t_s: FloatArray  #: (N,) uniform
    x: FloatArray  #: (N, 12) the paper's state
    sp_t_s: FloatArray  #: the setpoint's own times (for the delayed interpolation)
    sp_euler_enu_rad: FloatArray
    sp_thrust_norm: FloatArray
    #: (N, 3) phi', theta', psi' from the body rates (Eqs. 4-6); None: the body rates (level)
    euler_rate_rad_s: FloatArray | None = None
    #: (N,) samples with data on both sides (not across a radio fade); None: all
    valid: NDArray[np.bool_] | None = None
    #: (N,) for the thrust's window averages: the estimate as in ``valid``, the setpoint across
    #: a gap up to SETPOINT_HOLD_S (held); None: ``valid``
    valid_windows: NDArray[np.bool_] | None = None


@dataclass(frozen=True)
class Estimate1:
    """A parameter with its 95 % confidence half-width."""

    value: float
    ci95: float

    @property
    def rel_ci(self) -> float:
        return abs(self.ci95 / self.value) if self.value else math.inf

    def as_dict(self, digits: int = 4) -> dict[str, float]:
        return {"value": round(self.value, digits), "ci95": round(self.ci95, digits)}


@dataclass(frozen=True)
class AxisFit:
    """The attitude model of one axis."""

    axis: str
    ka_1_s: Estimate1
    kr_rad_s: Estimate1
    delay_s: Estimate1
    vaf: float  #: of the angle, 0-1
    nrmse: float  #: of the angle
    vaf_rate: float
    n: int
    excitation: float  #: rms of the setpoint's variation, rad
    #: for plots: time, measured and modelled angle of every span, concatenated
    trace: tuple[FloatArray, FloatArray, FloatArray] = field(repr=False, default=(
        np.empty(0), np.empty(0), np.empty(0)))


@dataclass(frozen=True)
class LinearFit:
    """A windowed linear fit: the thrust (hover thrust, vertical drag) or the horizontal drag."""

    name: str
    params: dict[str, Estimate1]
    vaf: float
    nrmse: float
    n: int
    excitation: float
    trace: tuple[FloatArray, FloatArray, FloatArray] = field(repr=False, default=(
        np.empty(0), np.empty(0), np.empty(0)))


@dataclass(frozen=True)
class Identification:
    axes: dict[str, AxisFit]
    thrust: LinearFit
    drag_xy: LinearFit
    logs: list[str]
    gravity_m_s2: float

    @property
    def hover_thrust_norm(self) -> Estimate1:
        return self.thrust.params["hover_thrust_norm"]


# -- data preparation ---------------------------------------------------------------------------


def airborne_series(data: Any) -> list[Series]:
    """The airborne spans of a FlightData (offboard.logdata), each on a uniform grid at the
    estimate's median rate, TRIM_S cut from both ends; spans under MIN_SEGMENT_S dropped."""
    t, air = data.t_s, data.in_air.copy()
    if len(t) < 2:
        return []
    dt_s = float(np.median(np.diff(t)))
    sp_dt_s = float(np.median(np.diff(data.sp_t_s))) if len(data.sp_t_s) > 1 else math.inf
    sp_t, sp_tilt, sp_thrust = held_across_gaps(data.sp_t_s, tilt_setpoint(data),
                                                np.asarray(data.sp_thrust_norm, dtype=float))
    # an estimator reset (a jump of the estimate) ends a span: the next one starts after it
    air[np.clip(np.searchsorted(t, getattr(data, "reset_t_s", np.empty(0))), 0, len(t) - 1)] = False
    out = []
    edges = np.flatnonzero(np.diff(np.concatenate(([0], air.astype(int), [0]))))
    for start, stop in zip(edges[::2], edges[1::2]):
        t0, t1 = t[start] + TRIM_S, t[stop - 1] - TRIM_S
        if t1 - t0 < MIN_SEGMENT_S:
            continue
        grid = np.arange(t0, t1, dt_s)
        x = np.column_stack([np.interp(grid, t, data.x[:, k]) for k in range(S.N_STATES)])
        estimate = covered(grid, t, dt_s)
        valid = estimate & covered(grid, data.sp_t_s, sp_dt_s)
        windows = estimate & covered(grid, data.sp_t_s, SETPOINT_HOLD_S / MAX_GAP)
        out.append(Series(data.path, grid, x, sp_t, sp_tilt, sp_thrust, euler_rates(x), valid,
                          windows))
    return out


def held_across_gaps(sp_t_s: FloatArray, *values: FloatArray) -> tuple[FloatArray, ...]:
    """The setpoints with each held through a gap of more than MAX_GAP of their median
    interval: a copy one interval before the next. PX4 sends ATTITUDE_TARGET only when a new
    setpoint comes, so such a gap is a fade: on the uplink the autopilot flew the last setpoint
    it had, and the simulated responses are fed that, not a ramp to the next. (A fade of the
    downlink alone hides setpoints that did arrive: the samples of any gap are left out of the
    attitude fits by ``valid``; the thrust's window averages take gaps up to SETPOINT_HOLD_S.)"""
    t = np.asarray(sp_t_s, dtype=float)
    if len(t) < 3:
        return (t, *values)
    dt = float(np.median(np.diff(t)))
    at = np.flatnonzero(np.diff(t) > MAX_GAP * dt) + 1
    if not len(at):
        return (t, *values)
    return (np.insert(t, at, t[at] - dt),
            *(np.insert(np.asarray(v), at, np.asarray(v)[at - 1], axis=0) for v in values))


def covered(grid: FloatArray, t_s: FloatArray, dt_s: float) -> NDArray[np.bool_]:
    """Grid points whose neighbouring samples in ``t_s`` are at most MAX_GAP of their median
    interval ``dt_s`` apart: an interpolation across a radio fade is not data (the fits skip
    it)."""
    i = np.clip(np.searchsorted(t_s, grid), 1, len(t_s) - 1)
    return np.asarray(t_s[i] - t_s[i - 1] <= MAX_GAP * dt_s)


def euler_rates(x: FloatArray) -> FloatArray:
    """phi', theta', psi' of states (N, 12) from their body rates: the kinematics of Eqs. 4-6,
    evaluated by the model's one copy of the equations (quadmodel.dynamics)."""
    from quadmodel.dynamics import model_rates
    from quadmodel.params import default_vehicle
    z = np.zeros(len(x))
    rates = model_rates(default_vehicle().vehicle, batch=True)
    out = rates(z, z, z, *(x[:, k] for k in (S.PHI, S.THETA, S.PSI, S.P, S.Q, S.R)),
                (z, z, z, z, z))
    return np.column_stack(out[3:6])


def tilt_setpoint(data: Any) -> FloatArray:
    """The setpoint's roll and pitch as the tilt it asks for at the heading the vehicle has
    (tilt_at_heading): PX4 aligns the thrust axis first and the heading after, so while the
    heading lags its setpoint the vehicle's roll and pitch follow this, not the setpoint's own
    Euler angles. The design model's roll and pitch mean the same (offboard.setpoints)."""
    from quadmodel.frames import tilt_at_heading_batch
    sp = np.array(data.sp_euler_enu_rad, dtype=float)
    psi = np.interp(data.sp_t_s, data.t_s, data.x[:, S.PSI])
    sp[:, 0], sp[:, 1] = tilt_at_heading_batch(sp[:, 0], sp[:, 1], sp[:, 2], psi)
    return sp


def _setpoint(s: Series, column: int, t_s: FloatArray) -> FloatArray:
    return np.interp(t_s, s.sp_t_s, s.sp_euler_enu_rad[:, column])


def _excitation(values: FloatArray, dt_s: float) -> float:
    """rms of a signal about its moving average over EXCITATION_WINDOW_S."""
    from scipy.ndimage import uniform_filter1d
    n = max(1, int(round(EXCITATION_WINDOW_S / dt_s)))
    return float(np.sqrt(np.mean((values - uniform_filter1d(values, n, mode="nearest")) ** 2)))


def excited(sp: FloatArray, dt_s: float) -> NDArray[np.bool_]:
    """The samples an axis's fit judges: within EXCITED_PAD_S of where its setpoint moves at
    least EXCITED_SHARE of its largest move (about its moving average over
    EXCITATION_WINDOW_S), so an axis excited in turn is judged on its excitation, not on the
    other axes' (PX4 couples the heading to the tilt); all samples if that leaves under
    MIN_EXCITED_S."""
    from scipy.ndimage import maximum_filter1d, uniform_filter1d
    n = max(1, int(round(EXCITATION_WINDOW_S / dt_s)))
    move = maximum_filter1d(np.abs(sp - uniform_filter1d(sp, n, mode="nearest")), n)
    mask = move >= EXCITED_SHARE * float(np.max(move, initial=0.0))
    pad = max(1, int(round(2.0 * EXCITED_PAD_S / dt_s)))
    mask = maximum_filter1d(mask.astype(np.uint8), pad).astype(bool)
    return mask if mask.sum() * dt_s >= MIN_EXCITED_S else np.ones(len(sp), dtype=bool)


def linear(sp: FloatArray, angle: FloatArray, dt_s: float) -> NDArray[np.bool_]:
    """The samples within the design model's linear range: not within LINEAR_PAD_S of a
    tracking error over LINEAR_ERROR_RAD (a large turn, where PX4 limits the rate setpoint)."""
    from scipy.ndimage import maximum_filter1d
    big = np.abs(sp - angle) > LINEAR_ERROR_RAD
    pad = max(1, int(round(2.0 * LINEAR_PAD_S / dt_s)))
    return ~maximum_filter1d(big.astype(np.uint8), pad).astype(bool)


def _correlation_inflation(residual: FloatArray) -> float:
    """Variance inflation for residuals correlated in time (turbulence, model error): the
    integrated autocorrelation time 1 + 2 sum rho_k, summed until rho_k first drops below
    0.05 (at most MAX_LAG lags), so n samples count as n / inflation independent ones."""
    r = residual - residual.mean()
    n = len(r)
    denom = float(r @ r)
    if n < 4 or denom <= 0.0:
        return 1.0
    spectrum = np.fft.rfft(r, 2 * n)
    acf = np.fft.irfft(spectrum * np.conj(spectrum))[:min(n, MAX_LAG)] / denom
    below = np.flatnonzero(acf[1:] < 0.05)
    last = int(below[0]) if len(below) else len(acf) - 1
    return max(1.0, 1.0 + 2.0 * float(np.sum(acf[1:last + 1])))


def _confidence(jac: FloatArray, residual: FloatArray, n_params: int,
                streams: int = 1) -> FloatArray:
    """95 % half-widths of least-squares parameters from the Jacobian at the optimum.
    ``streams``: the residual interleaves that many signals (e, n, u), each judged on its own
    autocorrelation."""
    n = len(residual)
    inflation = max(_correlation_inflation(residual[k::streams]) for k in range(streams))
    s2 = float(residual @ residual) / max(n - n_params, 1) * inflation
    try:
        cov = np.linalg.inv(jac.T @ jac) * s2
    except np.linalg.LinAlgError:
        return np.full(n_params, math.inf)
    return np.asarray(Z95 * np.sqrt(np.clip(np.diag(cov), 0.0, None)))


def _vaf(y: FloatArray, y_model: FloatArray) -> tuple[float, float]:
    var = float(np.var(y))
    e = y - y_model
    if var <= 0.0:
        return 0.0, math.inf
    return 1.0 - float(np.var(e)) / var, float(np.sqrt(np.mean(e ** 2)) / math.sqrt(var))


# -- the attitude loops -------------------------------------------------------------------------


def simulate_axis(t_s: FloatArray, sp_t_s: FloatArray, sp_rad: FloatArray, ka: float, kr: float,
                  delay_s: float, angle0: float, rate0: float = 0.0
                  ) -> tuple[FloatArray, FloatArray]:
    """The design model's angle and rate on the uniform grid ``t_s`` from (angle0, rate0),
    driven by the setpoint delayed by ``delay_s`` (zero-order hold between grid points): the
    forced response (scipy.signal.lfilter on the exact discretization) plus the free response
    of the initial rate (Ad^k x0 through Ad's eigenvectors)."""
    from scipy.signal import cont2discrete, lfilter, ss2tf
    dt_s = float(t_s[1] - t_s[0])
    a = np.array([[0.0, 1.0], [-kr * ka, -kr]])
    b = np.array([[0.0], [kr * ka]])
    ad, bd, *_ = cont2discrete((a, b, np.eye(2), np.zeros((2, 1))), dt_s, method="zoh")
    u = np.interp(t_s - delay_s, sp_t_s, sp_rad) - angle0
    out = []
    for row in range(2):
        num, den = ss2tf(ad, bd, np.eye(2)[row:row + 1], np.zeros((1, 1)))
        out.append(lfilter(num[0], den, u))
    if rate0 != 0.0:
        w, v = np.linalg.eig(ad)
        if np.linalg.cond(v) < 1e8:
            c = np.linalg.solve(v, np.array([0.0, rate0]))
            free = np.real((v * c) @ (w[:, None] ** np.arange(len(t_s))))
        else:  # a repeated eigenvalue: step the free response
            free = np.empty((2, len(t_s)))
            x = np.array([0.0, rate0])
            for k in range(len(t_s)):
                free[:, k] = x
                x = ad @ x
        out[0] = out[0] + free[0]
        out[1] = out[1] + free[1]
    return angle0 + out[0], out[1]


def fit_axis(series: list[Series], axis: str, *, ka0: float = 5.0, kr0: float | None = None
             ) -> AxisFit:
    """Fit (ka, kr, delay) of ``axis`` to every span at once. Raises IdentifyError if the
    setpoint does not excite the axis."""
    from scipy.optimize import least_squares
    i_angle, i_rate, col = ANGLE_INDEX[axis]
    if kr0 is None:
        kr0 = 5.0 if axis == "yaw" else 20.0
    spans = []
    for s in series:
        dt_s = float(s.t_s[1] - s.t_s[0])
        sp = _setpoint(s, col, s.t_s)
        angle = s.x[:, i_angle].copy()
        if axis == "yaw":  # the setpoint's branch of the angle
            angle += 2.0 * math.pi * np.round((sp[0] - angle[0]) / (2.0 * math.pi))
        rate = s.x[:, i_rate] if s.euler_rate_rad_s is None else s.euler_rate_rad_s[:, col]
        mask = excited(sp, dt_s) & linear(sp, angle, dt_s)
        if s.valid is not None:
            mask &= s.valid
        spans.append((s, dt_s, sp, angle, rate, mask))
    excitation = max((_excitation(sp, dt_s) for _, dt_s, sp, _, _, _ in spans), default=0.0)
    if not spans or excitation < MIN_EXCITATION[axis]:
        raise IdentifyError(
            f"{', '.join(sorted({s.path for s in series})) or 'the logs'}: {axis} is not excited: "
            f"its setpoint varies by {math.degrees(excitation):.2f} deg rms over "
            f"{EXCITATION_WINDOW_S:g} s windows, below the {math.degrees(MIN_EXCITATION[axis]):g} "
            "deg that identifies it; fly offboard --traj sysid (docs/identify.md)")
    usable_s = sum(float(m.sum()) * dt for _, dt, _, _, _, m in spans)
    if usable_s < MIN_USABLE_S:
        raise IdentifyError(
            f"{', '.join(sorted({s.path for s in series}))}: {axis} has {usable_s:.1f} s of "
            f"usable samples (needs {MIN_USABLE_S:g} s): the rest is outside its excitation, "
            f"beyond {math.degrees(LINEAR_ERROR_RAD):g} deg of tracking error or across radio "
            "fades")
    scale_a = max(float(np.concatenate([a - a.mean() for *_, a, _, _ in spans]).std()), 1e-6)
    scale_r = float(np.concatenate([r for *_, r, _ in spans]).std())
    # a log whose rates are missing (zero) or wrong is fitted on the angle alone
    derivative = float(np.concatenate([np.gradient(a, dt) for _, dt, _, a, _, _ in spans]).std())
    w_rate = 1.0 / scale_r if scale_r > 0.2 * derivative and scale_r > 0.0 else 0.0

    def residual(theta: FloatArray) -> FloatArray:
        ka, kr, tau = math.exp(theta[0]), math.exp(theta[1]), theta[2]
        parts = []
        for s, _, _, angle, rate, mask in spans:
            m_angle, m_rate = simulate_axis(s.t_s, s.sp_t_s, s.sp_euler_enu_rad[:, col], ka, kr,
                                            tau, angle[0], float(rate[0]))
            parts += [((m_angle - angle) / scale_a)[mask], ((m_rate - rate) * w_rate)[mask]]
        return np.concatenate(parts)

    best = None
    for tau0 in (0.01, 0.06):
        x0 = np.array([math.log(ka0), math.log(kr0), tau0])
        res = least_squares(residual, x0, bounds=([math.log(0.05), math.log(0.1), 0.0],
                                                   [math.log(100.0), math.log(500.0), MAX_DELAY_S]),
                            x_scale=np.array([0.3, 0.3, 0.02]))
        if best is None or res.cost < best.cost:
            best = res
    assert best is not None
    ci = _confidence(best.jac, best.fun, 3)
    ka, kr, tau = math.exp(best.x[0]), math.exp(best.x[1]), float(best.x[2])
    ts, meas, model, rate_m, rate_s = [], [], [], [], []
    for s, _, _, angle, rate, mask in spans:
        m_angle, m_rate = simulate_axis(s.t_s, s.sp_t_s, s.sp_euler_enu_rad[:, col], ka, kr, tau,
                                        angle[0], float(rate[0]))
        ts.append(s.t_s[mask])
        meas.append(angle[mask])
        model.append(m_angle[mask])
        rate_m.append(rate[mask])
        rate_s.append(m_rate[mask])
    y, ym = np.concatenate(meas), np.concatenate(model)
    vaf, nrmse = _vaf(y, ym)
    vaf_rate, _ = _vaf(np.concatenate(rate_m), np.concatenate(rate_s))
    return AxisFit(axis, Estimate1(ka, ka * float(ci[0])), Estimate1(kr, kr * float(ci[1])),
                   Estimate1(tau, float(ci[2])), vaf, nrmse, vaf_rate, len(y), excitation,
                   (np.concatenate(ts), y, ym))


# -- thrust and drag ------------------------------------------------------------------------


def _windows(s: Series, delay_s: float, gravity_m_s2: float) -> tuple[FloatArray, FloatArray,
                                                                        FloatArray]:
    """The thrust-and-drag regression of one span, per WINDOW_S window: the rows (3 per window:
    east, north, up) of X and y in y = X b, and the windows' mid times.

    b = (1 / T_hover, d_xy, d_z, d_xy w_e, d_xy w_n, d_z w_e, d_z w_n): the body-axis drag of
    the design model (DESIGN.md section 5, docs/model.md), -R diag(d) R^T (v - w), with a mean
    horizontal wind w, so that a tilted vehicle's drag in a wind is not taken for thrust."""
    from quadmodel.frames import rot_enu_from_flu
    dt_s = float(s.t_s[1] - s.t_s[0])
    n = max(2, int(round(WINDOW_S / dt_s)))
    k = (len(s.t_s) - 1) // n
    if k < 1:
        return np.empty((0, 7)), np.empty(0), np.empty(0)
    thrust = np.interp(s.t_s - delay_s, s.sp_t_s, s.sp_thrust_norm)
    e_z = np.array([rot_enu_from_flu(float(a), float(b), float(c))[:, 2]
                    for a, b, c in s.x[:, S.EULER]])
    v = s.x[:, S.VEL]
    p_z = e_z[:, :, None] * e_z[:, None, :]  # e_z e_z^T
    p_xy = np.eye(3) - p_z
    per_sample = np.concatenate([
        (gravity_m_s2 * thrust[:, None] * e_z)[:, :, None],
        -np.einsum("kij,kj->ki", p_xy, v)[:, :, None],
        -np.einsum("kij,kj->ki", p_z, v)[:, :, None],
        p_xy[:, :, 0:2], p_z[:, :, 0:2]], axis=2)  # (N, 3, 7)
    idx = np.arange(k) * n
    xm = np.add.reduceat(per_sample[:k * n], idx, axis=0) / n
    acc = (v[idx + n] - v[idx]) / (s.t_s[idx + n] - s.t_s[idx])[:, None]
    y = acc + np.array([0.0, 0.0, gravity_m_s2])
    valid = s.valid if s.valid_windows is None else s.valid_windows
    if valid is not None:  # a window that spans a radio fade is not data
        ok = (np.add.reduceat((~valid[:k * n]).astype(int), idx) == 0) & valid[idx + n]
        xm, y, idx = xm[ok], y[ok], idx[ok]
    return xm.reshape(-1, 7), y.reshape(-1), s.t_s[idx + n // 2]


def fit_thrust_drag(series: list[Series], delay_s: float, gravity_m_s2: float
                    ) -> tuple[LinearFit, LinearFit]:
    """The hover thrust and the drag by linear least squares (scipy.linalg.lstsq) over every
    span's windows: (thrust fit: hover thrust and vertical drag, judged on the vertical
    acceleration; horizontal fit: drag and mean wind, judged on the horizontal acceleration)."""
    from scipy.linalg import lstsq
    parts = [_windows(s, delay_s, gravity_m_s2) for s in series]
    xm = np.concatenate([p[0] for p in parts])
    y = np.concatenate([p[1] for p in parts])
    t = np.concatenate([p[2] for p in parts])
    windows = len(t)
    logs = ", ".join(sorted({s.path for s in series}))
    if windows < 10:
        raise IdentifyError(f"{logs}: too little airborne flight to identify the hover thrust: "
                            f"{windows} windows of {WINDOW_S:g} s (needs 10)")
    b, *_ = lstsq(xm, y)
    y_fit = xm @ b
    ci = _confidence(xm, y - y_fit, xm.shape[1], streams=3)
    if not (b[0] > 0.0 and 0.05 <= 1.0 / b[0] <= 0.95):
        raise IdentifyError(f"{logs}: the thrust does not explain the vertical acceleration "
                            f"(fitted 1 / hover thrust {b[0]:.3g}; a hover thrust must be in "
                            "[0.05, 0.95]): is the thrust in the log normalized?")
    hover = 1.0 / b[0]
    up, hor = slice(2, None, 3), np.arange(len(y)) % 3 != 2
    vaf_z, nrmse_z = _vaf(y[up], y_fit[up])
    vaf_xy, nrmse_xy = _vaf(y[hor], y_fit[hor])
    g = gravity_m_s2
    d_xy, d_z = float(b[1]), float(b[2])
    wind = [b[3] / d_xy, b[4] / d_xy] if d_xy > 0 else [math.nan, math.nan]
    speed = float(np.sqrt(np.mean(np.concatenate([s.x[:, S.VX:S.VY + 1] for s in series]) ** 2)))
    thrust_fit = LinearFit(
        "thrust", {"hover_thrust_norm": Estimate1(hover, hover ** 2 * float(ci[0])),
                   "drag_z_1_s": Estimate1(d_z, float(ci[2]))},
        vaf_z, nrmse_z, windows,
        max(_excitation(np.interp(s.t_s, s.sp_t_s, s.sp_thrust_norm),
                        float(s.t_s[1] - s.t_s[0])) for s in series),
        (t, y[up] - g, y_fit[up] - g))
    drag_fit = LinearFit(
        "drag_xy", {"drag_xy_1_s": Estimate1(d_xy, float(ci[1])),
                    "wind_east_m_s": Estimate1(float(wind[0]), math.nan),
                    "wind_north_m_s": Estimate1(float(wind[1]), math.nan)},
        vaf_xy, nrmse_xy, windows, speed,
        (t, y[0::3], y_fit[0::3]))  # east, for the plot
    return thrust_fit, drag_fit


def identify(data: list[Any], gravity_m_s2: float) -> Identification:
    """Every fit over every log (FlightData from offboard.logdata)."""
    series = [s for d in data for s in airborne_series(d)]
    if not series:
        raise IdentifyError(f"{', '.join(d.path for d in data)}: no airborne span of "
                            f"{MIN_SEGMENT_S:g} s or more (0.3 m above the ground)")
    axes = {}
    for axis in ANGLE_AXES:
        axes[axis] = fit_axis(series, axis)
    delay = float(np.mean([axes[a].delay_s.value for a in ("roll", "pitch")]))
    thrust, drag = fit_thrust_drag(series, delay, gravity_m_s2)
    return Identification(axes, thrust, drag, [d.path for d in data], gravity_m_s2)


# -- outputs --------------------------------------------------------------------------------

#: a drag whose 95 % interval is wider than this share of it is reported but not written
MAX_REL_CI_WRITTEN = 0.5


def identified_vehicle(ident: Identification, base: VehicleFile) -> tuple[dict[str, Any], list[str]]:
    """The tables of the identified vehicle file (base's [vehicle], identified [inner_loop],
    [thrust] and, where identified, [aero] drag) and notes on what was kept from ``base``."""
    notes = []
    veh = base.vehicle
    inner = {"attitude_p_1_s": [round(ident.axes[a].ka_1_s.value, 3) for a in ANGLE_AXES],
             "rate_bandwidth_rad_s": [round(ident.axes[a].kr_rad_s.value, 3) for a in ANGLE_AXES]}
    rotor = list(base.aero.rotor_drag_n_s_m)
    for name, idx, fit in (("drag_xy_1_s", (0, 1), ident.drag_xy), ("drag_z_1_s", (2,),
                                                                      ident.thrust)):
        est = fit.params[name]
        if est.value <= 0.0 or est.rel_ci > MAX_REL_CI_WRITTEN:
            notes.append(f"{name} {est.value:.3g} +- {est.ci95:.2g} 1/s is not identified "
                         f"well enough (95 % interval over {MAX_REL_CI_WRITTEN:.0%}); the base "
                         "file's drag is kept")
            continue
        for i in idx:  # mass-normalized drag d = (Kt + rotor drag) / m, the file's mass kept
            rotor[i] = max(0.0, est.value * veh.mass_kg - veh.trans_drag_n_s_m[i])
    tables: dict[str, Any] = {
        "vehicle": {f: getattr(veh, f) for f in veh.__dataclass_fields__},
        "inner_loop": inner,
        "aero": {"rotor_drag_n_s_m": [round(r, 5) for r in rotor],
                 "angular_damping_n_m_s": list(base.aero.angular_damping_n_m_s)},
        "thrust": {"hover_thrust_norm": round(ident.hover_thrust_norm.value, 4)},
    }
    return tables, notes


def _toml_value(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'


def vehicle_toml(ident: Identification, base: VehicleFile, base_name: str) -> str:
    """The identified vehicle file's text (offboard --vehicle reads it)."""
    tables, notes = identified_vehicle(ident, base)
    when = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [f"# Identified by offboard identify on {when} from:"]
    lines += [f"#   {p}" for p in ident.logs]
    lines += [f"# Base vehicle file: {base_name} ([vehicle] and the angular damping kept).",
              "# Fit quality (VAF of the angle, 95 % intervals) is in the report."]
    lines += [f"# Note: {n}" for n in notes]
    lines.append(f"source = {_toml_value('identified: ' + ', '.join(ident.logs))}")
    for name, table in tables.items():
        lines.append("")
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def report(ident: Identification) -> dict[str, Any]:
    """The figures as a JSON-ready dict."""
    axes = {a: {"ka_1_s": f.ka_1_s.as_dict(), "kr_rad_s": f.kr_rad_s.as_dict(),
                "delay_s": f.delay_s.as_dict(), "vaf_angle": round(f.vaf, 4),
                "vaf_rate": round(f.vaf_rate, 4), "nrmse_angle": round(f.nrmse, 4),
                "excitation_deg_rms": round(math.degrees(f.excitation), 3), "samples": f.n}
            for a, f in ident.axes.items()}
    lin = {f.name: {**{k: e.as_dict() for k, e in f.params.items()}, "vaf": round(f.vaf, 4),
                    "nrmse": round(f.nrmse, 4), "windows": f.n}
           for f in (ident.thrust, ident.drag_xy)}
    return {"logs": ident.logs, "axes": axes, **lin}


def report_markdown(ident: Identification) -> str:
    """The report's tables."""
    rows = ["| axis | ka 1/s | kr rad/s | delay ms | VAF angle | VAF rate | NRMSE | excitation deg rms |",
            "|---|---|---|---|---|---|---|---|"]
    for a, f in ident.axes.items():
        rows.append(f"| {a} | {f.ka_1_s.value:.3f} +- {f.ka_1_s.ci95:.3f} | "
                    f"{f.kr_rad_s.value:.2f} +- {f.kr_rad_s.ci95:.2f} | "
                    f"{1e3 * f.delay_s.value:.1f} +- {1e3 * f.delay_s.ci95:.1f} | "
                    f"{100 * f.vaf:.1f} % | {100 * f.vaf_rate:.1f} % | {f.nrmse:.3f} | "
                    f"{math.degrees(f.excitation):.2f} |")
    h = ident.hover_thrust_norm
    dz = ident.thrust.params["drag_z_1_s"]
    dxy = ident.drag_xy.params["drag_xy_1_s"]
    rows += ["", "| fit | value (95 %) | VAF | NRMSE | windows |", "|---|---|---|---|---|",
             f"| hover thrust | {h.value:.4f} +- {h.ci95:.4f} | {100 * ident.thrust.vaf:.1f} % | "
             f"{ident.thrust.nrmse:.3f} | {ident.thrust.n} |",
             f"| vertical drag 1/s | {dz.value:.3f} +- {dz.ci95:.3f} | (same fit) | | |",
             f"| horizontal drag 1/s | {dxy.value:.3f} +- {dxy.ci95:.3f} | "
             f"{100 * ident.drag_xy.vaf:.1f} % | {ident.drag_xy.nrmse:.3f} | {ident.drag_xy.n} |"]
    return "\n".join(rows) + "\n"
