"""Latency compensation for a controller whose loop runs through a link (a Smith-predictor form).

An offboard controller acts on an estimate that is already old when it arrives, and its setpoint
acts later still: the loop holds the round trip D of the link (50 ms each way on a telemetry
radio, more in a fade). The gains are designed for a loop without that delay. The predictor
gives the controller the state at t + D instead of the state at t: it integrates the design
model (the same A(psi), B the gains come from, exactly discretized) from the estimate, under the
commands that act over [t, t + D], which are the ones computed from the estimates of [t - D, t).
Pure: no clock of its own; the app gives it D, measured with TIMESYNC (offboard.link).
"""

from __future__ import annotations

import bisect
import math
from collections import deque

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import expm

from offboard.design import Design
from quadmodel import state as S
from quadmodel.dynamics import hover_state

FloatArray = NDArray[np.float64]

#: Integration step of the prediction [s]; the delay is rounded to a whole number of steps.
STEP_S = 0.005
#: Headings closer than this share one discretization [rad] (A(psi) changes little over it).
PSI_BUCKET_RAD = 0.01
#: Longest delay predicted over [s]; a longer one is clipped (a link that slow is not flown on).
MAX_DELAY_S = 0.5
#: Commands kept [s of autopilot time].
HISTORY_S = 2.0


class DelayPredictor:
    """The state at t + delay from the estimate at t and the commands sent."""

    def __init__(self, design: Design) -> None:
        self.design = design
        self._sent: deque[tuple[float, tuple[float, float, float, float]]] = deque()  # (t, u)
        self._times: deque[float] = deque()  # the same estimate times, for bisect
        self._key: float = math.nan  # the heading bucket of the cached discretization
        self._rotation_exact = design.rotation_exact
        self._ad = np.eye(S.N_STATES)
        self._bd = np.zeros((S.N_STATES, 4))
        #: m -> [Ad^m | sum_{i<m} Ad^i Bd] (12 x 16): m steps under one held command at once
        self._held: list[FloatArray] = [np.hstack([self._ad, np.zeros((S.N_STATES, 4))])]
        #: N -> [Ad^N | G_N | G_(N-1) | ... | G_1] (_stack)
        self._stacked: dict[int, FloatArray] = {}

    def reset(self) -> None:
        """Forget the commands (the controller is not flying)."""
        self._sent.clear()
        self._times.clear()

    def command_sent(self, t_s: float, u: ArrayLike) -> None:
        """The command computed from the estimate at t_s (it acts from t_s + delay on)."""
        sent = self._sent
        if sent and t_s <= sent[-1][0]:
            return
        u1, u2, u3, u4 = (float(v) for v in u)  # type: ignore[union-attr]
        sent.append((t_s, (u1, u2, u3, u4)))
        self._times.append(t_s)
        while sent[0][0] < t_s - HISTORY_S:
            sent.popleft()
            self._times.popleft()

    def _discretize(self, psi_rad: float) -> None:
        """Ad, Bd of the design model at heading psi for one STEP_S (zero-order hold, exact).

        Where the gains' rotation identity holds (A(psi) = T^T A(0) T, B(psi) = T^T B(0)), so
        does Ad(psi) = T^T Ad(0) T, Bd(psi) = T^T Bd(0): one expm serves every heading."""
        if self._rotation_exact:
            if self._key == 0:
                return
            bucket = 0
        else:
            bucket = round(psi_rad / PSI_BUCKET_RAD)
            if bucket == self._key:
                return
        a, b = self.design.model.jacobians(bucket * PSI_BUCKET_RAD)
        n, m = a.shape[0], b.shape[1]
        block = np.zeros((n + m, n + m))
        block[:n, :n], block[:n, n:] = a * STEP_S, b * STEP_S
        e = expm(block)
        self._ad, self._bd, self._key = e[:n, :n], e[:n, n:], bucket
        self._held = self._held[:1]
        self._stacked = {}

    def _held_steps(self, m: int) -> FloatArray:
        """[Ad^m | G_m] with G_m = Ad G_{m-1} + Bd (G_0 = 0): m steps of x' = Ad x + Bd du with
        du held, as one product (built once per m and discretization)."""
        held = self._held
        while len(held) <= m:
            prev = held[-1]
            held.append(np.hstack([self._ad @ prev[:, :S.N_STATES],
                                   self._ad @ prev[:, S.N_STATES:] + self._bd]))
        return held[m]

    def _stack(self, steps: int) -> FloatArray:
        """[Ad^N | G_N | G_(N-1) | ... | G_1] for N steps (12 x (12 + 4N)): the operand
        (dx_0, then at the 4 columns of each step a_r where a command's run starts its du_r -
        du_(r-1), zeros elsewhere) gives the prediction in one product. Kept per N until the
        next discretization: at most MAX_DELAY_S / STEP_S of them, about 2 MB in all."""
        held = self._held_steps(steps)
        n = S.N_STATES
        out = self._stacked[steps] = np.hstack(
            [held] + [self._held[steps - a][:, n:] for a in range(1, steps)])
        return out

    def predict(self, x: ArrayLike, t_s: float, delay_s: float) -> FloatArray:
        """predict_floats() as an array."""
        return np.array(self.predict_floats(x, t_s, delay_s))

    def predict_floats(self, x: ArrayLike, t_s: float, delay_s: float) -> list[float]:
        """The state at t_s + delay_s (delay clipped to MAX_DELAY_S) from the estimate x at t_s.
        Linear about hover at the estimate's heading: dx' = A dx + B (u - u_hover); the commands
        in effect at tau are those computed at tau - delay (the latest before it).

        N steps of dx' = Ad dx + Bd du_i, with du_i held over runs that start at steps
        a_1 = 0 < a_2 < ... < a_R, sum to dx_N = Ad^N dx_0 + sum_r G_(N-a_r) (du_r - du_(r-1))
        (du_0 = 0; G_m = sum_(l<m) Ad^l Bd): one product, whatever the delay."""
        xs = (x.tolist() if isinstance(x, np.ndarray)
              else [float(v) for v in x])  # type: ignore[union-attr]
        delay = min(max(delay_s, 0.0), MAX_DELAY_S)
        steps = int(delay / STEP_S + 0.5)
        if steps == 0 or not self._sent:
            return xs
        px, py, pz, vx, vy, vz, phi, theta, psi, p, q, r = xs
        h = STEP_S
        delay = steps * h
        self._discretize(psi)
        model = self.design.model
        # about hover at (position, psi): dx is zero in position and heading
        h1, h2, h3, h4 = model.trim_input_floats(
            (px, py, pz, 0.0, 0.0, 0.0, 0.0, 0.0, psi, 0.0, 0.0, 0.0), model.vehicle.gravity_m_s2)
        rotate = self._rotation_exact
        if rotate:  # into the heading frame, where the psi = 0 model holds: T(psi) dx
            c, s = math.cos(psi), math.sin(psi)
            vx, vy = c * vx + s * vy, -s * vx + c * vy
        operand = [0.0, 0.0, 0.0, vx, vy, vz, phi, theta, 0.0, p, q, r] + [0.0] * (4 * steps)
        sent, times = self._sent, self._times
        n = len(sent)
        k = max(bisect.bisect_right(times, t_s - delay + 1e-9) - 1, 0)
        attitude = model.kind == "attitude"
        e1 = e2 = e3 = e4 = 0.0  # the previous run's du
        i = 0
        while i < steps:  # the runs of steps under one command
            tau = t_s + i * h - delay + 1e-9  # the command computed at or before tau acts now
            while k + 1 < n and times[k + 1] <= tau:
                k += 1
            m = 1
            while i + m < steps and not (k + 1 < n
                                         and times[k + 1] <= t_s + (i + m) * h - delay + 1e-9):
                m += 1
            u1, u2, u3, u4 = sent[k][1]
            d1, d2, d3, d4 = u1 - h1, u2 - h2, u3 - h3, u4 - h4
            if attitude:  # u4 is a heading: the wrapped difference
                d4 = math.remainder(d4, math.tau)
            at = S.N_STATES + 4 * i  # the columns of G_(N-i)
            operand[at:at + 4] = (d1 - e1, d2 - e2, d3 - e3, d4 - e4)
            e1, e2, e3, e4 = d1, d2, d3, d4
            i += m
        stacked = self._stacked.get(steps)
        if stacked is None:
            stacked = self._stack(steps)
        o0, o1, o2, o3, o4, o5, o6, o7, o8, o9, o10, o11 = (stacked @ np.array(operand)).tolist()
        if rotate:  # back: T(psi)^T dx on the position and velocity pairs
            o0, o1 = c * o0 - s * o1, s * o0 + c * o1
            o3, o4 = c * o3 - s * o4, s * o3 + c * o4
        return [px + o0, py + o1, pz + o2, o3, o4, o5, o6, o7, psi + o8, o9, o10, o11]


class BatchDelayPredictor:
    """DelayPredictor for N vehicles with delays of their own, on the rotation identity (one
    discretization for every heading); the same prediction vehicle by vehicle, to rounding.
    The commands sent are kept in a preallocated ring, the work arrays are reused."""

    #: commands kept (at least the last MAX_DELAY_S of them at the control rate)
    RING = 256

    def __init__(self, design: Design, delay_s: FloatArray) -> None:
        if not design.rotation_exact:
            raise ValueError("BatchDelayPredictor needs the rotation identity (Ktx = Kty)")
        single = DelayPredictor(design)
        single._discretize(0.0)
        # x' = Ad x + Bd du on (12, vehicles) columns with einsum (no BLAS: no threads, the
        # same sums on every machine for the same batch)
        self._ad, self._bd = single._ad.copy(), single._bd.copy()
        self.design = design
        model = design.model
        self._u_hover0 = model.trim_input(hover_state(np.zeros(3), 0.0),
                                          model.vehicle.gravity_m_s2)
        delay = np.clip(np.asarray(delay_s, dtype=float), 0.0, MAX_DELAY_S)
        n = len(delay)
        self.steps = (delay / STEP_S + 0.5).astype(int)
        self._delay = self.steps * STEP_S
        self._delays, self._group = np.unique(self._delay, return_inverse=True)
        # vehicles by decreasing steps: at step i the first active[i] of them still predict
        self._order = np.argsort(-self.steps, kind="stable")
        self._active = [int(np.sum(self.steps > i)) for i in range(int(self.steps.max()))]
        self._cols_sorted = self._order
        self._group_sorted = self._group[self._order]
        self._times: deque[float] = deque()
        self._slot0 = 0  # the ring slot of the oldest command kept
        self._ring = np.zeros((4, self.RING * n))  # (channel, slot * N + vehicle)
        self._du = np.zeros((4, n))
        self._n = n

    def command_sent(self, t_s: float, u: FloatArray) -> None:
        """The (N, 4) commands computed from the estimates at t_s."""
        times = self._times
        if times and t_s <= times[-1]:
            return
        if len(times) == self.RING:  # full: the oldest goes
            times.popleft()
            self._slot0 = (self._slot0 + 1) % self.RING
        slot = (self._slot0 + len(times)) % self.RING
        self._ring[:, slot * self._n:(slot + 1) * self._n] = np.asarray(u, dtype=float).T
        times.append(t_s)
        while len(times) > 2 and times[1] < t_s - MAX_DELAY_S - 2 * STEP_S:
            times.popleft()
            self._slot0 = (self._slot0 + 1) % self.RING

    def predict(self, x: FloatArray, t_s: float) -> FloatArray:
        """(N, 12): each vehicle's state at t_s + its delay from its estimate x at t_s."""
        steps = self.steps
        if not self._times or not steps.any():
            return np.array(x, dtype=float)
        attitude = self.design.model.kind == "attitude"
        order = self._order
        xs = x[order]  # in the order of decreasing steps
        psi = xs[:, S.PSI]
        c, s = np.cos(psi), np.sin(psi)
        dx = xs.T.copy()  # (12, N)
        dx[S.POS] = 0.0  # x - hover(x): the hover point at the vehicle's position, heading
        dx[S.PSI] = 0.0
        for i, j in ((S.X, S.Y), (S.VX, S.VY)):  # into each heading's frame: T(psi) dx
            a, b = dx[i].copy(), dx[j].copy()
            dx[i], dx[j] = c * a + s * b, -s * a + c * b
        times = np.array(self._times)
        n_steps = len(self._active)
        # the command in force at each step: the latest computed at or before tau - delay
        # (worked out per distinct delay)
        tau = t_s + np.arange(n_steps)[:, None] * STEP_S - self._delays + 1e-9
        ks = np.maximum(np.searchsorted(times, tau, side="right") - 1, 0)
        slots = ((ks + self._slot0) % self.RING)[:, self._group_sorted] * self._n \
            + self._cols_sorted
        u_hover = self._u_hover0[:, None]
        for i in range(n_steps):
            m = self._active[i]
            du = self._du[:, :m]
            np.take(self._ring, slots[i, :m], axis=1, out=du)
            du -= u_hover
            if attitude:  # u4 is a heading: the wrapped difference from the current one
                d4 = du[3] - psi[:m]
                du[3] = d4 - math.tau * np.round(d4 / math.tau)
            dx[:, :m] = np.einsum("ij,jn->in", self._ad, dx[:, :m]) + \
                np.einsum("ij,jn->in", self._bd, du)
        for i, j in ((S.X, S.Y), (S.VX, S.VY)):  # back: T(psi)^T dx
            a, b = dx[i].copy(), dx[j].copy()
            dx[i], dx[j] = c * a - s * b, s * a + c * b
        hover = np.zeros_like(xs)
        hover[:, S.POS] = xs[:, S.POS]
        hover[:, S.PSI] = psi
        pred = hover + dx.T
        out = np.empty_like(pred)
        out[order] = np.where((steps[order] > 0)[:, None], pred, xs)
        return out
