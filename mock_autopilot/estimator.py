"""The mock's stand-in for PX4's EKF2 output: the state estimate made from the truth. Pure.

Owns the estimate that the mock's telemetry sends and its own PX4-like loops use: position,
velocity, attitude and body rates with seeded errors, PX4's ODOMETRY reset_counter and whether a
heading reference exists. Each channel's error is white noise + a bias + a pure delay:

    estimate_k = truth_(k - n) + b_k + sigma_w w_k,      n = round(lag_s rate_hz)
    b_(k+1) = a b_k + sigma_b sqrt(1 - a^2) v_k,         a = exp(-dt / bias_tau_s)

with w, v standard normals, dt = 1 / rate_hz and sigma_b = walk sqrt(tau / 2) the stationary
sigma of the first-order Gauss-Markov bias (exact discretisation; tau = inf is a pure random walk
with increments walk sqrt(dt)). Biases start at zero, so they grow like a random walk for
t << tau. The delay applies to position and velocity (the GNSS/vision path), not to attitude and
rates: EKF2 propagates those from the IMU at its rate, and PX4's own attitude loops fly on them
(a GNSS-sized delay there would be an attitude estimate no autopilot flies with). The attitude
errors add to the NED ZYX Euler angles. Events: ``position_reset`` and ``yaw_reset`` add a
jump to the position or yaw bias (it then decays with the bias) and increment reset_counter
(uint8); ``no_heading`` clears heading_valid for a window (telemetry then sends ODOMETRY in
MAV_FRAME_LOCAL_FRD, as PX4 v1.14+ does without a heading reference).

All vectors are PX4 frames: NED position/velocity, FRD rates, quaternions (w, x, y, z) FRD -> NED.
update() runs on plain floats (a few microseconds); normals are drawn in blocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from quadmodel import frames
from quadmodel.params import dataclass_from_table

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Pair = tuple[float, float]

EVENT_KINDS = ("position_reset", "yaw_reset", "no_heading")
_BLOCK = 256
_EPS_S = 1e-9  #: an event at t_s applies at the update whose time is within this of t_s
_PAIRS = ("pos_noise_m", "pos_bias_walk_m_sqrt_s", "vel_noise_m_s", "vel_bias_walk_m_s_sqrt_s")


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and not math.isnan(v)


@dataclass(frozen=True, slots=True)
class EstimatorParams:
    """Error magnitudes (1 sigma); pairs are (horizontal N and E, vertical D)."""

    pos_noise_m: Pair = (0.0, 0.0)  #: white
    pos_bias_walk_m_sqrt_s: Pair = (0.0, 0.0)
    vel_noise_m_s: Pair = (0.0, 0.0)
    vel_bias_walk_m_s_sqrt_s: Pair = (0.0, 0.0)
    tilt_noise_rad: float = 0.0  #: roll and pitch
    tilt_bias_walk_rad_sqrt_s: float = 0.0
    yaw_noise_rad: float = 0.0
    yaw_bias_walk_rad_sqrt_s: float = 0.0
    gyro_noise_rad_s: float = 0.0  #: rates as reported (after PX4's gyro filter)
    gyro_bias_walk_rad_s_sqrt_s: float = 0.0
    bias_tau_s: float = 300.0  #: correlation time of every bias (math.inf allowed)
    lag_s: float = 0.0  #: delay of position and velocity (not attitude, not rates)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in _PAIRS:
                if not isinstance(v, (tuple, list)) or len(v) != 2 \
                        or not all(_number(x) and 0.0 <= x < math.inf for x in v):
                    raise ValueError(f"estimator.{f.name} must be 2 numbers >= 0, got {v!r}")
                object.__setattr__(self, f.name, (float(v[0]), float(v[1])))
            elif f.name == "bias_tau_s":
                if not _number(v) or v <= 0.0:
                    raise ValueError(f"estimator.bias_tau_s must be a number > 0 (inf allowed), "
                                     f"got {v!r}")
            elif not _number(v) or not 0.0 <= v < math.inf:
                raise ValueError(f"estimator.{f.name} must be a finite number >= 0, got {v!r}")
        if self.lag_s > 1.0:
            raise ValueError(f"estimator.lag_s must be <= 1 s, got {self.lag_s!r}")

    @property
    def is_truth(self) -> bool:
        """No error at all: the estimate is the truth and no random numbers are drawn."""
        return all(getattr(self, f.name) in (0.0, (0.0, 0.0))
                   for f in fields(self) if f.name != "bias_tau_s")

    @classmethod
    def from_table(cls, table: dict, where: str, base: EstimatorParams) -> EstimatorParams:
        """``base`` with the fields of a TOML table overridden (lists become tuples)."""
        if not isinstance(table, dict):
            raise ValueError(f"{where}: must be a table")
        if unknown := sorted(set(table) - {f.name for f in fields(cls)}):
            raise ValueError(f"{where}: unknown key(s) {', '.join(unknown)}")
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in table.items()}
        try:
            return replace(base, **kwargs)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None


# Presets. Figures are approximate, typical published values; the errors model EKF2's fused
# output (smoother than a raw sensor: IMU prediction filters the noise), and lag_s is an
# uncompensated delay of the estimate (EKF2's output predictor removes most of the sensor delay).
# Attitude: roll/pitch and yaw errors of EKF2 with a MEMS IMU (a few 0.1 deg; yaw from the
# magnetometer, degrees of slow error, EKF2_MAG_NOISE 0.05 gauss default); gyro noise 0.003 rad/s
# as flight.GYRO_NOISE_RAD_S, with a small residual of EKF2's gyro bias estimate. With the
# default bias_tau_s = 300 s a walk w has the stationary sigma w sqrt(150) ~ 12.2 w.
PRESETS: dict[str, EstimatorParams] = {"truth": EstimatorParams()}

# mocap: Vicon/OptiTrack external vision. Merriaux et al. 2017, "A Study of Vicon System
# Positioning Performance", Sensors 17(7) 1591: static jitter well under 1 mm, dynamic errors of
# a few mm; vendors state ~5-10 ms latency. Noise 0.5 mm, bias ~1 mm (calibration), attitude
# from the marker pose (~0.03 deg tilt, ~0.06 deg yaw); delay 5 ms (1 sample at 250 Hz).
PRESETS["mocap"] = EstimatorParams(
    pos_noise_m=(0.0005, 0.0005), pos_bias_walk_m_sqrt_s=(0.0001, 0.0001),
    vel_noise_m_s=(0.01, 0.01), vel_bias_walk_m_s_sqrt_s=(0.0002, 0.0002),
    tilt_noise_rad=0.0005, tilt_bias_walk_rad_sqrt_s=0.00005,
    yaw_noise_rad=0.001, yaw_bias_walk_rad_sqrt_s=0.0001,
    gyro_noise_rad_s=0.003, gyro_bias_walk_rad_s_sqrt_s=0.0001, lag_s=0.005)

# rtk: u-blox ZED-F9P datasheet: RTK 0.01 m + 1 ppm CEP horizontal (vertical about twice that),
# velocity 0.05 m/s. Fused by EKF2: noise 1 cm h / 2 cm v, bias ~2.5 cm h / ~3.7 cm v, velocity
# noise 2-3 cm/s; heading from the magnetometer (0.5 deg noise, ~1.4 deg bias); delay 20 ms.
PRESETS["rtk"] = EstimatorParams(
    pos_noise_m=(0.01, 0.02), pos_bias_walk_m_sqrt_s=(0.002, 0.003),
    vel_noise_m_s=(0.02, 0.03), vel_bias_walk_m_s_sqrt_s=(0.001, 0.0015),
    tilt_noise_rad=math.radians(0.1), tilt_bias_walk_rad_sqrt_s=0.0002,
    yaw_noise_rad=math.radians(0.5), yaw_bias_walk_rad_sqrt_s=0.002,
    gyro_noise_rad_s=0.003, gyro_bias_walk_rad_s_sqrt_s=0.0001, lag_s=0.02)

# gps: u-blox M8/M9 standard GNSS: ~2-2.5 m CEP absolute, mostly slow (atmosphere, multipath).
# PX4 defaults EKF2_GPS_P_NOISE 0.5 m, EKF2_GPS_V_NOISE 0.3 m/s are what EKF2 assumes of the
# receiver; its fused output is far smoother than the receiver (IMU prediction between 5-10 Hz
# GNSS fixes): the receiver's metre-level error shows as a slow bias, a drift of ~0.6 m h in a
# minute (stationary ~1 m h / ~1.5 m v), over a short-term jitter of 3 cm h / 5 cm v (baro
# height); velocity noise 3-5 cm/s; magnetometer heading (0.5 deg noise, ~2 deg bias), tilt
# 0.2 deg; position and velocity 50 ms late (13 samples at 250 Hz).
PRESETS["gps"] = EstimatorParams(
    pos_noise_m=(0.03, 0.05), pos_bias_walk_m_sqrt_s=(0.08, 0.12),
    vel_noise_m_s=(0.03, 0.05), vel_bias_walk_m_s_sqrt_s=(0.002, 0.003),
    tilt_noise_rad=math.radians(0.2), tilt_bias_walk_rad_sqrt_s=0.0003,
    yaw_noise_rad=math.radians(0.5), yaw_bias_walk_rad_sqrt_s=0.003,
    gyro_noise_rad_s=0.003, gyro_bias_walk_rad_s_sqrt_s=0.0001, lag_s=0.05)


@dataclass(frozen=True, slots=True)
class EstimatorEvent:
    """An estimator event at t_s; which fields apply depends on ``kind`` (EVENT_KINDS)."""

    t_s: float
    kind: str
    delta_ned_m: Vec3 = (0.0, 0.0, 0.0)  #: position_reset: jump of the position estimate
    delta_yaw_rad: float = 0.0  #: yaw_reset: jump of the heading estimate
    duration_s: float = math.inf  #: no_heading: length of the window without a heading

    def __post_init__(self) -> None:
        if not _number(self.t_s) or not 0.0 <= self.t_s < math.inf:
            raise ValueError(f"estimator event.t_s must be a finite number >= 0, got {self.t_s!r}")
        if self.kind not in EVENT_KINDS:
            raise ValueError(f"estimator event.kind must be one of {', '.join(EVENT_KINDS)}, "
                             f"got {self.kind!r}")
        d = self.delta_ned_m
        if not isinstance(d, (tuple, list)) or len(d) != 3 \
                or not all(_number(x) and math.isfinite(x) for x in d):
            raise ValueError(f"estimator event.delta_ned_m must be 3 finite numbers, got {d!r}")
        object.__setattr__(self, "delta_ned_m", tuple(float(x) for x in d))
        if not _number(self.delta_yaw_rad) or not math.isfinite(self.delta_yaw_rad):
            raise ValueError(f"estimator event.delta_yaw_rad must be a finite number, "
                             f"got {self.delta_yaw_rad!r}")
        if not _number(self.duration_s) or self.duration_s <= 0.0:
            raise ValueError(f"estimator event.duration_s must be a number > 0 (inf allowed), "
                             f"got {self.duration_s!r}")
        for name, owner, unset in (("delta_ned_m", "position_reset", (0.0, 0.0, 0.0)),
                                   ("delta_yaw_rad", "yaw_reset", 0.0),
                                   ("duration_s", "no_heading", math.inf)):
            if self.kind != owner and getattr(self, name) != unset:
                raise ValueError(f"estimator event.{name} applies to {owner} only, "
                                 f"not to {self.kind}")

    @classmethod
    def from_table(cls, table: dict, where: str) -> EstimatorEvent:
        """An event from a TOML table (t_s and kind required; lists become tuples)."""
        return dataclass_from_table(cls, table, where, {"t_s", "kind"})  # type: ignore[no-any-return]


@dataclass(frozen=True, slots=True)
class Estimate:
    """One state estimate, as EKF2 would publish it at t_s."""

    t_s: float
    pos_ned_m: Vec3
    vel_ned_m_s: Vec3
    q_ned_frd: Quat  #: unit quaternion
    yaw_rad: float  #: NED yaw of the estimate, wrapped to (-pi, pi]
    rates_frd_rad_s: Vec3
    reset_counter: int  #: ODOMETRY.reset_counter (uint8, wraps at 256)
    heading_valid: bool  #: False: no heading reference (ODOMETRY frame_id MAV_FRAME_LOCAL_FRD)


def _q_from_euler_ned(roll: float, pitch: float, yaw: float) -> Quat:
    """q = qz(yaw) qy(pitch) qx(roll): FRD -> NED of NED ZYX Euler angles (PX4 Quatf(Eulerf))."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def _wrap(a: float) -> float:
    w = math.remainder(a, 2.0 * math.pi)
    return math.pi if w <= -math.pi else w


def _plain(v: Any) -> tuple[float, ...]:
    return tuple(v.tolist()) if isinstance(v, np.ndarray) else tuple(map(float, v))


class Estimator:
    """EKF2 stand-in: update() with the truth at rate_hz, read the latest estimate."""

    def __init__(self, params: EstimatorParams, rng: np.random.Generator,
                 events: tuple[EstimatorEvent, ...] = (), rate_hz: float = 250.0) -> None:
        if not isinstance(params, EstimatorParams):
            raise ValueError(f"estimator params must be EstimatorParams, got {params!r}")
        if not _number(rate_hz) or not 0.0 < rate_hz <= 10000.0:
            raise ValueError(f"estimator rate_hz must be a number in (0, 10000], got {rate_hz!r}")
        if not all(isinstance(e, EstimatorEvent) for e in events):
            raise ValueError(f"estimator events must be EstimatorEvents, got {events!r}")
        p = params
        dt = 1.0 / rate_hz
        self._truth = p.is_truth
        self._rng = rng
        self._events = sorted(events, key=lambda e: e.t_s)  # stable: same time, given order
        self._next_event_t = self._events[0].t_s if self._events else math.inf
        self._a = math.exp(-dt / p.bias_tau_s)
        step = math.sqrt(dt) if math.isinf(p.bias_tau_s) else \
            math.sqrt(0.5 * p.bias_tau_s * -math.expm1(-2.0 * dt / p.bias_tau_s))
        # channels N E D, vN vE vD, roll pitch yaw, p q r: columns 0-11 bias steps, 12-23 white
        scale = []
        for pos, vel, tilt, yaw, gyro in (
                (p.pos_bias_walk_m_sqrt_s, p.vel_bias_walk_m_s_sqrt_s, p.tilt_bias_walk_rad_sqrt_s,
                 p.yaw_bias_walk_rad_sqrt_s, p.gyro_bias_walk_rad_s_sqrt_s),
                (p.pos_noise_m, p.vel_noise_m_s, p.tilt_noise_rad, p.yaw_noise_rad,
                 p.gyro_noise_rad_s)):
            scale += [pos[0], pos[0], pos[1], vel[0], vel[0], vel[1], tilt, tilt, yaw, *[gyro] * 3]
        self._scale = np.array(scale) * ([step] * 12 + [1.0] * 12)
        self._block: list[list[float]] = []
        self._k = _BLOCK
        self._b = [0.0] * 12
        self._jumped = False
        self._lag_n = int(p.lag_s * rate_hz + 0.5)
        self._ring: list[tuple[Vec3, Vec3, Vec3]] | None = None
        self._ring_i = 0
        self._reset_counter = 0
        self._no_heading_until = -math.inf
        self._estimate: Estimate | None = None

    @property
    def estimate(self) -> Estimate | None:
        """The latest estimate (None before the first update)."""
        return self._estimate

    @property
    def reset_counter(self) -> int:
        return self._reset_counter

    def _apply_events(self, t_s: float) -> None:
        ev = self._events
        while ev and t_s + _EPS_S >= ev[0].t_s:
            e = ev.pop(0)
            if e.kind == "no_heading":
                self._no_heading_until = max(self._no_heading_until, e.t_s + e.duration_s)
                continue
            b = self._b
            if e.kind == "position_reset":
                b[0] += e.delta_ned_m[0]
                b[1] += e.delta_ned_m[1]
                b[2] += e.delta_ned_m[2]
            else:
                b[8] += e.delta_yaw_rad
            self._jumped = True
            self._reset_counter = (self._reset_counter + 1) % 256
        self._next_event_t = ev[0].t_s if ev else math.inf

    def update(self, t_s: float, pos_ned_m: Any, vel_ned_m_s: Any,
               euler_ned_rad: tuple[float, float, float], rates_frd_rad_s: Any) -> Estimate:
        """The estimate at t_s from the truth (NED ZYX Euler roll, pitch, yaw); one call per
        1 / rate_hz of sim time. Tuples of floats are used as they are, arrays are converted."""
        pos = pos_ned_m if type(pos_ned_m) is tuple else _plain(pos_ned_m)
        vel = vel_ned_m_s if type(vel_ned_m_s) is tuple else _plain(vel_ned_m_s)
        eul = euler_ned_rad if type(euler_ned_rad) is tuple else _plain(euler_ned_rad)
        rates = rates_frd_rad_s if type(rates_frd_rad_s) is tuple else _plain(rates_frd_rad_s)
        a = self._a
        b = self._b
        if self._truth:  # no error model: the truth, plus the events' jumps (decaying like biases)
            if self._jumped:
                b[0] *= a
                b[1] *= a
                b[2] *= a
                b[8] *= a
            if t_s + _EPS_S >= self._next_event_t:
                self._apply_events(t_s)
            roll, pitch, yaw = eul
            if self._jumped:
                pos = (pos[0] + b[0], pos[1] + b[1], pos[2] + b[2])
                yaw += b[8]
            est = Estimate(t_s, pos, vel, _q_from_euler_ned(roll, pitch, yaw), _wrap(yaw), rates,
                           self._reset_counter, t_s + _EPS_S >= self._no_heading_until)
            self._estimate = est
            return est
        n = self._lag_n
        if n:  # pure delay of n samples; until the ring is full, the first sample
            if self._ring is None:
                self._ring = [(pos, vel)] * n
            ring, i = self._ring, self._ring_i
            dpos, dvel = ring[i]
            ring[i] = (pos, vel)
            self._ring_i = i + 1 if i + 1 < n else 0
        else:
            dpos, dvel = pos, vel
        k = self._k
        if k == _BLOCK:
            self._block = (self._rng.standard_normal((_BLOCK, 24)) * self._scale).tolist()
            k = 0
        r = self._block[k]
        self._k = k + 1
        b0, b1, b2, b3, b4, b5, b6, b7, b8, b9, b10, b11 = b
        self._b = b = [a * b0 + r[0], a * b1 + r[1], a * b2 + r[2], a * b3 + r[3],
                       a * b4 + r[4], a * b5 + r[5], a * b6 + r[6], a * b7 + r[7],
                       a * b8 + r[8], a * b9 + r[9], a * b10 + r[10], a * b11 + r[11]]
        if t_s + _EPS_S >= self._next_event_t:
            self._apply_events(t_s)
        roll, pitch, yaw = eul[0] + b[6] + r[18], eul[1] + b[7] + r[19], eul[2] + b[8] + r[20]
        est = Estimate(
            t_s, (dpos[0] + b[0] + r[12], dpos[1] + b[1] + r[13], dpos[2] + b[2] + r[14]),
            (dvel[0] + b[3] + r[15], dvel[1] + b[4] + r[16], dvel[2] + b[5] + r[17]),
            _q_from_euler_ned(roll, pitch, yaw), _wrap(yaw),
            (rates[0] + b[9] + r[21], rates[1] + b[10] + r[22], rates[2] + b[11] + r[23]),
            self._reset_counter, t_s + _EPS_S >= self._no_heading_until)
        self._estimate = est
        return est


def _wrap_batch(a: np.ndarray) -> np.ndarray:
    """_wrap for an array, bit for bit: math.remainder through the exact fmod."""
    two_pi = 2.0 * math.pi
    r = np.fmod(a, two_pi)
    r = np.where(r > math.pi, r - two_pi, np.where(r < -math.pi, r + two_pi, r))
    return np.where(r <= -math.pi, math.pi, r)


class BatchEstimator:
    """Estimator for N vehicles at once, taken over from N Estimators (their parameters, random
    streams, biases and delay lines, as they stand) and updated in lockstep; the same arithmetic
    and the same random numbers, vehicle by vehicle. Events are not supported (a campaign's
    estimates have none)."""

    def __init__(self, estimators: list[Estimator]) -> None:
        if any(e._events or e._jumped or e._no_heading_until != -math.inf for e in estimators):
            raise ValueError("BatchEstimator does not take estimator events")
        n = len(estimators)
        self.n = n
        noisy = [i for i, e in enumerate(estimators) if not e._truth]
        ks = {estimators[i]._k for i in noisy}
        if len(ks) > 1:
            raise ValueError("BatchEstimator needs estimators updated in lockstep")
        self._k = ks.pop() if ks else _BLOCK
        self._noisy = noisy
        self._rngs = [estimators[i]._rng for i in noisy]
        self._a = np.array([e._a for e in estimators])[:, None]
        self._scale = np.array([e._scale for e in estimators])
        self._b = np.array([e._b for e in estimators])
        self._block = np.zeros((_BLOCK, n, 24))  # (update, vehicle, channel)
        for i in noisy:
            if estimators[i]._block:
                self._block[:, i] = estimators[i]._block
        lag = np.array([e._lag_n for e in estimators])
        self._lag = lag
        self._hist = np.zeros((int(lag.max()) + 1, n, 6))
        self._j = 1  # the next sample's index (every estimator has made one estimate)
        for v, e in enumerate(estimators):
            if e._estimate is None:
                raise ValueError("BatchEstimator takes over estimators that have estimated")
            if e._lag_n:
                ring = e._ring
                assert ring is not None
                for m in range(1, e._lag_n + 1):
                    pos, vel = ring[(e._ring_i - m) % e._lag_n]
                    self._hist[(self._j - m) % len(self._hist), v] = (*pos, *vel)
        self._cols = np.arange(n)
        self.reset_counter = np.array([e._reset_counter for e in estimators])

    def update(self, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray, euler_ned_rad: np.ndarray,
               rates_frd_rad_s: np.ndarray) -> tuple[np.ndarray, ...]:
        """The truth (N, 3) each -> (pos, vel, q (N, 4), yaw (N,), rates) estimates."""
        k = self._k
        if k == _BLOCK:
            for i, rng in zip(self._noisy, self._rngs):
                self._block[:, i] = rng.standard_normal((_BLOCK, 24)) * self._scale[i]
            k = 0
        r = self._block[k]
        self._k = k + 1
        self._b = b = self._a * self._b + r[:, :12]
        hist = self._hist
        hist[self._j % len(hist)] = np.concatenate((pos_ned_m, vel_ned_m_s), axis=1)
        delayed = hist[(self._j - self._lag) % len(hist), self._cols]
        self._j += 1
        pos = delayed[:, :3] + b[:, 0:3] + r[:, 12:15]
        vel = delayed[:, 3:] + b[:, 3:6] + r[:, 15:18]
        eul = euler_ned_rad + b[:, 6:9] + r[:, 18:21]
        rates = rates_frd_rad_s + b[:, 9:12] + r[:, 21:24]
        q = frames.quat_from_euler_ned_batch(eul[:, 0], eul[:, 1], eul[:, 2])
        return pos, vel, q, _wrap_batch(eul[:, 2]), rates
