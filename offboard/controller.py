"""The gain-scheduled LQI control law (Eqs. 23, 26-29), pure: no I/O, no clock of its own.

u = u_ss - K1(psi) (x - x_ref) - K2(psi) sigma,  sigma' = C x - r  (Eqs. 27, 29)

with the psi error wrapped to (-pi, pi] in both the feedback and the integrator. In the paper's
mode x_ref holds only the (x, y, z, psi) reference and u_ss = (g, 0, 0, 0); with feedforward the
full reference state and thrust come from the trajectory by differential flatness. The
integrator is frozen while the command saturates (conditional-integration anti-windup) and is
reset by reset() (the app does so whenever the autopilot is not in OFFBOARD).

LqiController runs on plain floats (numpy's per-call cost on 4-, 12- and 16-vectors was most of
a step): the state may be any 12-sequence, the reference a RefPoint or a scalar-time RefSample,
and every vector it returns is a tuple of floats. BatchLqi is the same law vectorized in numpy.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from offboard.design import Design
from offboard.schedule import GainSchedule
from quadmodel import state as S
from quadmodel.flatness import reference_point, reference_state
from quadmodel.frames import wrap_pi, wrap_pi_float
from quadmodel.mixer import Mixer
from trajectories import RefPoint, RefSample

FloatArray = NDArray[np.float64]
Floats = tuple[float, ...]
#: A limiter maps a requested u (plain floats) to (the u that will really act, saturated?).
Limiter = Callable[[list[float]], tuple[list[float] | tuple[float, ...], bool]]
ScheduleOn = Literal["state", "reference"]
assert (S.X, S.Y, S.Z, S.PSI, S.N_STATES) == (0, 1, 2, 8, 12)  # the step unpacks the state


def mixer_limiter(mixer: Mixer) -> Limiter:
    """The paper model's limits: rotor saturation through the mixer (Eqs. 10-13)."""
    allocate = mixer.allocate_floats

    def limit(u: list[float]) -> tuple[list[float], bool]:
        _, u_achieved, saturated = allocate(u)
        return u_achieved, saturated
    return limit


class ControlOutput(NamedTuple):
    """One controller step: the command and what it was made of (for logs), on plain floats."""

    u: Floats  #: (u1..u4) to command, after the limiter
    u_unlimited: Floats  #: the control law's value before the limiter
    saturated: bool
    x_ref: Floats  #: the reference state used, 12 values
    sigma: Floats  #: integrator state (sigma_x, sigma_y, sigma_z, sigma_psi)
    psi_sched_rad: float  #: the heading the gain was scheduled on


class LqiController:
    """Gain-scheduled LQR (integral=False) or LQI (integral=True) controller, on plain floats."""

    def __init__(self, design: Design, schedule: GainSchedule, limiter: Limiter, *,
                 feedforward: bool = False, schedule_on: ScheduleOn = "state") -> None:
        if schedule_on not in ("state", "reference"):
            raise ValueError(f"schedule_on must be 'state' or 'reference', got {schedule_on!r}")
        self.design = design
        self.schedule = schedule
        self.limiter = limiter
        self.feedforward = feedforward
        self.schedule_on = schedule_on
        self.sigma: list[float] = [0.0] * 4
        self._t_last: float | None = None
        self._on_state = schedule_on == "state"
        self._integral = design.integral
        self._model = design.model
        self._vehicle = design.model.vehicle

    def reset(self) -> None:
        """Zero the integrator and forget the last step time."""
        self.sigma = [0.0] * 4
        self._t_last = None

    def reference(self, ref: RefSample | RefPoint) -> tuple[Floats, Floats]:
        """x_ref (12) and u_ss (4) for a reference at one time: a RefPoint or a scalar-time
        RefSample. Paper mode: the hover state at the reference position and heading, u_ss =
        (g, 0, 0, 0) (Eqs. 18-19); feedforward: the flat state and thrust."""
        p = ref if isinstance(ref, RefPoint) else ref.point()
        if self.feedforward:
            x_ref, u1 = reference_point(p.pos_enu_m, p.vel_enu_m_s, p.acc_enu_m_s2,
                                        p.jerk_enu_m_s3, p.yaw_rad, p.yaw_rate_rad_s,
                                        self._vehicle)
        else:
            px, py, pz = p.pos_enu_m
            x_ref = (px, py, pz, 0.0, 0.0, 0.0, 0.0, 0.0, p.yaw_rad, 0.0, 0.0, 0.0)
            u1 = self._vehicle.gravity_m_s2
        return x_ref, self._model.trim_input_floats(x_ref, u1)

    def update(self, t_s: float, x: Sequence[float] | FloatArray,
               ref: RefSample | RefPoint) -> ControlOutput:
        """The control for state x (12 values) at time t_s (s, any monotonic clock) and
        reference ref: u = u_ss - K1(psi) (x - x_ref) - K2(psi) sigma (Eq. 29)."""
        xs = (x if type(x) is tuple else x.tolist() if isinstance(x, np.ndarray)
              else list(map(float, x)))
        if len(xs) != S.N_STATES or not math.isfinite(sum(xs)):
            _check_state(xs)
        x_ref, u_ss = self.reference(ref)
        x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11 = xs
        r0, r1, r2, r3, r4, r5, r6, r7, r8, r9, r10, r11 = x_ref
        sigma = self.sigma
        # the error (x - x_ref, psi wrapped, then sigma) of Eq. 29
        e = (x0 - r0, x1 - r1, x2 - r2, x3 - r3, x4 - r4, x5 - r5, x6 - r6, x7 - r7,
             wrap_pi_float(x8 - r8), x9 - r9, x10 - r10, x11 - r11, *sigma)
        psi_sched = x8 if self._on_state else r8
        f1, f2, f3, f4 = self.schedule.feedback(psi_sched, e)
        s1, s2, s3, s4 = u_ss
        u = [s1 - f1, s2 - f2, s3 - f3, s4 - f4]
        u_unlimited = tuple(u)
        u_lim, sat = self.limiter(u)
        saturated = bool(sat)
        t = float(t_s)
        if self._integral and self._t_last is not None and not saturated:
            dt = t - self._t_last
            if dt > 0.0 and math.isfinite(dt):  # Eq. 27, psi wrapped
                self.sigma = sigma = [sigma[0] + dt * e[0], sigma[1] + dt * e[1],
                                      sigma[2] + dt * e[2], sigma[3] + dt * e[8]]
        self._t_last = t
        u_out = tuple(u_lim.tolist() if isinstance(u_lim, np.ndarray) else u_lim)
        return ControlOutput(u_out, u_unlimited, saturated, x_ref, tuple(sigma), psi_sched)


def _check_state(xs: list[float]) -> None:
    """Raise ValueError unless xs is 12 finite numbers, naming what is wrong."""
    if len(xs) != S.N_STATES:
        raise ValueError(f"state must have {S.N_STATES} values, got {len(xs)}: {xs}")
    bad = [name for name, v in zip(S.STATE_NAMES, xs) if not math.isfinite(v)]
    if bad:
        raise ValueError(f"state must be finite, got {xs} (non-finite: {', '.join(bad)})")


class BatchLqi:
    """The same control law for N vehicles at once (a vectorized campaign), on the continuous
    gain's rotation identity K(psi) = K(0) T(psi) (RotationSchedule) and the app's setpoint
    limits (u1 in [0, g / hover_thrust], |phi|, |theta| <= max_tilt). Every vehicle has its own
    state, heading, hover thrust and integrator; they share the reference. Equal to
    LqiController per vehicle (tests/test_controller.py)."""

    def __init__(self, design: Design, n: int, *, hover_thrust: FloatArray,
                 max_tilt_rad: float, feedforward: bool = True) -> None:
        if not design.rotation_exact:
            raise ValueError("BatchLqi needs the rotation identity (Ktx = Kty, x/y-symmetric "
                             "weights)")
        self.design = design
        self.k0 = design.gain(0.0)
        self.n = n
        self.u1_max = design.model.vehicle.gravity_m_s2 / np.broadcast_to(
            np.asarray(hover_thrust, dtype=float), (n,))
        self.max_tilt = max_tilt_rad
        self.feedforward = feedforward
        self.sigma = np.zeros((n, 4))
        self._t_last: float | None = None
        self._single = LqiController(design, _NoSchedule(), lambda u: (u, False),
                                     feedforward=feedforward)  # for the shared reference

    def reference(self, ref: RefSample | RefPoint) -> tuple[FloatArray, FloatArray]:
        """x_ref (12,) and u_ss (4,) of the shared reference (LqiController.reference)."""
        x_ref, u_ss = self._single.reference(ref)
        return np.array(x_ref), np.array(u_ss)

    def references(self, ref: RefSample) -> tuple[FloatArray, FloatArray]:
        """reference() for a sample at M times at once: x_ref (M, 12), u_ss (M, 4)."""
        model = self.design.model
        vehicle = model.vehicle
        m = len(ref.yaw_rad)
        if self.feedforward:
            x_ref, u1 = reference_state(ref.pos_enu_m, ref.vel_enu_m_s, ref.acc_enu_m_s2,
                                        ref.jerk_enu_m_s3, ref.yaw_rad, ref.yaw_rate_rad_s,
                                        vehicle)
        else:
            x_ref = np.zeros((m, S.N_STATES))
            x_ref[:, S.POS] = ref.pos_enu_m
            x_ref[:, S.PSI] = ref.yaw_rad
            u1 = np.full(m, vehicle.gravity_m_s2)
        u_ss = np.zeros((m, 4))
        u_ss[:, 0] = u1
        if model.kind == "attitude":
            assert model.inner_loop is not None
            ka = np.asarray(model.inner_loop.attitude_p_1_s)
            u_ss[:, 1:] = x_ref[:, S.EULER] + x_ref[:, S.RATES] / ka
        elif model.kind == "rates":
            u_ss[:, 1:] = x_ref[:, S.RATES]
        return x_ref, u_ss

    def gains(self, psi_rad: FloatArray) -> FloatArray:
        """(N, 4, 12 or 16): K(0) with the (x, y), (vx, vy) and (sigma_x, sigma_y) column pairs
        rotated by each vehicle's psi."""
        c, s = np.cos(psi_rad)[:, None], np.sin(psi_rad)[:, None]
        k = np.broadcast_to(self.k0, (len(psi_rad), *self.k0.shape)).copy()
        pairs = [(S.X, S.Y), (S.VX, S.VY)] + ([(12, 13)] if self.k0.shape[1] == 16 else [])
        for i, j in pairs:
            ki, kj = self.k0[:, i][None, :], self.k0[:, j][None, :]
            k[:, :, i] = c * ki - s * kj
            k[:, :, j] = s * ki + c * kj
        return k

    def update(self, t_s: float, x: FloatArray,
               ref: RefSample | RefPoint | tuple[FloatArray, FloatArray]
               ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(u (N, 4) after the limits, saturated (N,), x_ref) for states x (N, 12) and the
        reference: one sample for all, or each vehicle's (x_ref (N, 12), u_ss (N, 4))."""
        x_ref, u_ss = (ref if isinstance(ref, tuple) and not isinstance(ref, RefPoint)
                       else self.reference(ref))
        dx = x - x_ref
        dx[:, S.PSI] = wrap_pi(dx[:, S.PSI])
        k = self.gains(x[:, S.PSI])
        u = u_ss - np.einsum("nij,nj->ni", k[:, :, :S.N_STATES], dx)
        if self.design.integral:
            u -= np.einsum("nij,nj->ni", k[:, :, S.N_STATES:], self.sigma)
        lim = u.copy()
        lim[:, 0] = np.clip(lim[:, 0], 0.0, self.u1_max)
        lim[:, 1:3] = np.clip(lim[:, 1:3], -self.max_tilt, self.max_tilt)
        saturated = np.any(lim != u, axis=1)
        if self.design.integral and self._t_last is not None:
            dt = t_s - self._t_last
            if dt > 0.0 and math.isfinite(dt):
                grow = ~saturated
                self.sigma[grow] += dt * dx[grow][:, list(S.TRACKED)]
        self._t_last = t_s
        return lim, saturated, x_ref


class _NoSchedule:
    kind = "continuous"

    def gain(self, psi_rad: float) -> FloatArray:
        raise AssertionError("the reference needs no gain")

    def feedback(self, psi_rad: float, error: Sequence[float]) -> list[float]:
        raise AssertionError("the reference needs no gain")
