"""The mock's EKF2: simulated sensors fused by a Kalman filter, as PX4 has it. Pure.

Owns the sensors of the world (IMU, GNSS receiver, barometer, magnetometer, motion capture) and
the filter whose output the mock's telemetry sends and its own PX4-like loops fly on: position,
velocity, accelerometer bias and heading estimated from those sensors, with the filter's own
covariance, innovation test ratios, EKF2's reset counters and whether a heading reference exists.
The truth enters only through the sensors' models; no message carries it.

Sensors (sampled from the truth at the filter's rate ``rate_hz``, 250 Hz in the mock):
- accelerometer: the kinematic acceleration + bias (first-order Gauss-Markov, stationary sigma
  ``imu_accel_bias_m_s2``, correlation time ``bias_tau_s``) + white noise + the tilt error's
  share of gravity (cross(dtheta, f): a tilt error of 1 mrad reads as 1 mm/s^2 per m/s^2);
- gyroscope: body rates + Gauss-Markov bias + white noise; its yaw rate drives the heading;
- GNSS at ``gps_rate_hz``: position + a Gauss-Markov error (``gps_drift_m``, ``gps_tau_s``;
  zero at the first fix, where the local origin is set) + white noise, velocity + white noise,
  with the receiver's reported accuracy (``gps_h_acc_m``...), fix type, HDOP/VDOP;
- barometer at ``baro_rate_hz``: height + Gauss-Markov drift + white noise;
- magnetometer heading at ``mag_rate_hz``: yaw + Gauss-Markov interference + white noise;
- external vision (motion capture) at ``ev_rate_hz``: position and yaw + white noise, with
  dropouts (start rate ``ev_dropout_per_s``, geometric lengths of mean ``ev_dropout_mean_s``).

Filter (EKF2's structure, reduced to what is linear): per NED axis the states position, velocity
and accelerometer bias, predicted with the accelerometer,

    p += v h + (a - b) h^2 / 2,   v += (a - b) h,   P = F P F^T + diag(0, (n_a h)^2, (n_b h)^2)

and a heading state with a gyro-bias state, predicted with the gyro's yaw rate. Measurements are
fused one scalar at a time, EKF2's noise being max(reported accuracy, EKF2_*_NOISE) as in
EKF2's gnss/baro/ev/mag control. As EKF2, the filter runs on a delayed horizon (the largest
sensor delay, ``gps_delay_s`` or ``ev_delay_s``) where every measurement is fused at its own
sample time, and an output predictor carries it to the present with the newest IMU samples; the
filter is linear, so the output predictor is exact: a correction d of the delayed state moves the
output by F(T) d, T the horizon. Roll and pitch are not filtered here: their error is the
Gauss-Markov + white model of EKF2's tilt error (``tilt_*``), and roll/pitch rates are the gyro's
minus a residual bias. The yaw rate is the gyro's minus the filter's bias estimate.

Events: ``position_reset`` moves the position estimate by delta_ned_m and keeps it there (the
position reference moved: the GNSS/vision measurement takes the same offset, as after a GNSS
glitch EKF2 resets to), counting posNE and/or posD resets; ``yaw_reset`` likewise for the heading
(quaternion reset count); ``no_heading`` clears heading_valid for a window (telemetry then sends
ODOMETRY in MAV_FRAME_LOCAL_FRD, as PX4 v1.14+ does without a heading reference).
ODOMETRY.reset_counter is EKF2's sum quat + velNE + velD + posNE + posD (EKF2::PublishOdometry).

One arithmetic serves one vehicle (Estimator) and many (BatchEstimator): a ``_Fusion`` on (N, ...)
arrays, element by element, so a vehicle flies the same estimate alone or in a batch.
All vectors are PX4 frames: NED position/velocity, FRD rates, quaternions (w, x, y, z) FRD -> NED.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from statistics import NormalDist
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
G_M_S2 = 9.80665  #: the accelerometer's gravity (PX4 CONSTANTS_ONE_G)

#: ESTIMATOR_STATUS innovation gates (PX4 defaults, in standard deviations): EKF2_GPS_V_GATE,
#: EKF2_GPS_P_GATE (EKF2_EVP_GATE is also 5), EKF2_BARO_GATE, EKF2_HDG_GATE.
VEL_GATE, POS_GATE, BARO_GATE, HDG_GATE = 5.0, 5.0, 5.0, 2.6
#: The output predictor's correction time constant (EKF2_TAU_POS = EKF2_TAU_VEL = 0.25 s).
OUTPUT_TAU_S = 0.25

_PAIRS = ("gps_noise_m", "gps_drift_m", "gps_vel_noise_m_s")
#: the sensors' error magnitudes (what a campaign's estimator_noise_scale scales)
ERROR_FIELDS = ("imu_accel_noise_m_s2", "imu_accel_bias_m_s2", "gyro_noise_rad_s",
                "gyro_bias_rad_s", "tilt_noise_rad", "tilt_bias_rad", "gps_noise_m",
                "gps_drift_m", "gps_vel_noise_m_s", "baro_noise_m", "baro_drift_m",
                "mag_noise_rad", "mag_drift_rad", "ev_pos_noise_m", "ev_yaw_noise_rad")
_INTS = ("gps_fix_type", "gps_satellites")
_RATES = ("gps_rate_hz", "baro_rate_hz", "mag_rate_hz", "ev_rate_hz")


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and not math.isnan(v)


@dataclass(frozen=True, slots=True)
class EstimatorParams:
    """The sensors (1-sigma errors; pairs are (horizontal N and E, vertical D)) and the filter's
    EKF2 parameters. A rate of 0 means the sensor is absent."""

    # IMU (the accelerometer's noise per filter sample, vibration included)
    imu_accel_noise_m_s2: float = 0.0
    imu_accel_bias_m_s2: float = 0.0  #: stationary sigma of the Gauss-Markov bias
    gyro_noise_rad_s: float = 0.0  #: rates as reported (after PX4's gyro filter)
    gyro_bias_rad_s: float = 0.0  #: stationary sigma
    bias_tau_s: float = 300.0  #: correlation time of the IMU biases and the tilt error
    tilt_noise_rad: float = 0.0  #: EKF2's roll/pitch error, white part
    tilt_bias_rad: float = 0.0  #: ... and slow part (stationary sigma)
    # GNSS receiver
    gps_rate_hz: float = 0.0
    gps_noise_m: Pair = (0.0, 0.0)  #: white
    gps_drift_m: Pair = (0.0, 0.0)  #: Gauss-Markov, stationary sigma
    gps_tau_s: float = 300.0
    gps_vel_noise_m_s: Pair = (0.0, 0.0)
    gps_delay_s: float = 0.0  #: EKF2_GPS_DELAY as set to the receiver's latency
    #: the receiver's reported accuracy (GPS_RAW_INT h_acc...); the defaults are the truth
    #: preset's ideal receiver's nominal figures
    gps_h_acc_m: float = 0.5
    gps_v_acc_m: float = 0.8
    gps_s_acc_m_s: float = 0.2
    gps_hdop: float = 0.8
    gps_vdop: float = 1.2
    gps_fix_type: int = 3  #: GPS_FIX_TYPE: 3 3-D, 5 RTK float, 6 RTK fixed
    gps_satellites: int = 12
    # barometer, magnetometer heading
    baro_rate_hz: float = 0.0
    baro_noise_m: float = 0.0
    baro_drift_m: float = 0.0  #: Gauss-Markov, stationary sigma, correlation bias_tau_s
    mag_rate_hz: float = 0.0
    mag_noise_rad: float = 0.0
    mag_drift_rad: float = 0.0  #: interference, Gauss-Markov, stationary sigma
    # external vision (motion capture): position and yaw
    ev_rate_hz: float = 0.0
    ev_pos_noise_m: float = 0.0
    ev_yaw_noise_rad: float = 0.0
    ev_delay_s: float = 0.0  #: EKF2_EV_DELAY as set to the system's latency
    ev_dropout_per_s: float = 0.0
    ev_dropout_mean_s: float = 0.1
    # the filter: PX4 v1.14 defaults of the EKF2 parameters of the same names
    ekf2_acc_noise: float = 0.35
    ekf2_acc_b_noise: float = 0.003
    ekf2_gyr_noise: float = 0.015
    ekf2_gyr_b_noise: float = 0.001
    ekf2_gps_p_noise: float = 0.5
    ekf2_gps_v_noise: float = 0.3
    ekf2_baro_noise: float = 3.5
    ekf2_head_noise: float = 0.3
    ekf2_evp_noise: float = 0.1
    ekf2_eva_noise: float = 0.05

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in _PAIRS:
                if not isinstance(v, (tuple, list)) or len(v) != 2 \
                        or not all(_number(x) and 0.0 <= x < math.inf for x in v):
                    raise ValueError(f"estimator.{f.name} must be 2 numbers >= 0, got {v!r}")
                object.__setattr__(self, f.name, (float(v[0]), float(v[1])))
            elif f.name in _INTS:
                if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 255:
                    raise ValueError(f"estimator.{f.name} must be an integer in [0, 255], "
                                     f"got {v!r}")
            elif f.name == "bias_tau_s":
                if not _number(v) or v <= 0.0:
                    raise ValueError(f"estimator.{f.name} must be a number > 0 (inf allowed: "
                                     f"constant IMU biases), got {v!r}")
            elif f.name == "gps_tau_s":  # the receiver's error starts at zero: tau inf is none
                if not _number(v) or not 0.0 < v < math.inf:
                    raise ValueError(f"estimator.{f.name} must be a finite number > 0, "
                                     f"got {v!r}")
            elif not _number(v) or not 0.0 <= v < math.inf:
                raise ValueError(f"estimator.{f.name} must be a finite number >= 0, got {v!r}")
        for name in ("gps_delay_s", "ev_delay_s"):
            if getattr(self, name) > 0.5:
                raise ValueError(f"estimator.{name} must be <= 0.5 s, got {getattr(self, name)!r}")
        if self.ev_dropout_per_s > 0.0 and self.ev_dropout_mean_s <= 0.0:
            raise ValueError("estimator.ev_dropout_mean_s must be > 0 with dropouts")
        for name in ("ekf2_acc_noise", "ekf2_gyr_noise", "ekf2_gps_p_noise", "ekf2_gps_v_noise",
                     "ekf2_baro_noise", "ekf2_head_noise", "ekf2_evp_noise", "ekf2_eva_noise"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"estimator.{name} must be > 0, got {getattr(self, name)!r}")
        if not self.is_truth and self.gps_rate_hz == 0.0 and self.ev_rate_hz == 0.0:
            raise ValueError("estimator: a filter needs a position sensor (gps_rate_hz or "
                             "ev_rate_hz > 0)")
        if not self.is_truth and self.mag_rate_hz == 0.0 and self.ev_rate_hz == 0.0:
            raise ValueError("estimator: a filter needs a heading sensor (mag_rate_hz or "
                             "ev_rate_hz > 0)")

    @property
    def is_truth(self) -> bool:
        """No sensor error at all: the estimate is the truth and no random numbers are drawn."""
        return all(getattr(self, name) in (0.0, (0.0, 0.0)) for name in ERROR_FIELDS)

    @property
    def has_gps(self) -> bool:
        """A GNSS receiver (GPS_RAW_INT is sent): gps_rate_hz > 0, or the truth preset's ideal
        receiver."""
        return self.gps_rate_hz > 0.0 or (self.is_truth and self.ev_rate_hz == 0.0)

    def scaled(self, scale: float) -> EstimatorParams:
        """Every sensor error (ERROR_FIELDS) times ``scale``; rates, delays, correlation times,
        reported accuracies and the filter's parameters kept."""
        changes: dict[str, Any] = {}
        for name in ERROR_FIELDS:
            v = getattr(self, name)
            changes[name] = tuple(scale * x for x in v) if isinstance(v, tuple) else scale * v
        return replace(self, **changes)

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


# Presets: the sensors from their data sheets (sources in docs/mock_autopilot.md, "Estimator"),
# the filter at PX4's defaults unless said. Shared: an InvenSense ICM-42688-P class IMU (accel
# noise density 70 ug/sqrt(Hz), gyro 2.8 mdps/sqrt(Hz)); in flight the accelerometer reads the
# frame's vibration, a few 0.1 m/s^2 before PX4's 30 Hz IMU_ACCEL_CUTOFF: 0.1 m/s^2 per
# 250 Hz sample after it, and a slow bias of 0.02 m/s^2 (the data sheet's offset drift over
# temperature, less the factory calibration). Gyro noise 0.003 rad/s as reported after PX4's
# gyro filter (flight.GYRO_NOISE_RAD_S), residual bias 0.001 rad/s; EKF2's tilt error 0.1 deg
# white + 0.2 deg slow. Barometer: a TDK ICP-20100 / MS5611 class sensor, 0.05 m rms noise at
# 50 Hz with a slow drift of 0.5 m (weather, temperature and the propellers' pressure field).
_IMU = dict(imu_accel_noise_m_s2=0.1, imu_accel_bias_m_s2=0.02, gyro_noise_rad_s=0.003,
            gyro_bias_rad_s=0.001, tilt_noise_rad=0.0,
            tilt_bias_rad=math.radians(0.2))
_BARO = dict(baro_rate_hz=50.0, baro_noise_m=0.05, baro_drift_m=0.5)
# The magnetometer's heading: 0.5 deg noise, 2 deg of slow interference (motor currents, the
# site); EKF2's heading noise EKF2_HEAD_NOISE 0.3 rad.
_MAG = dict(mag_rate_hz=50.0, mag_noise_rad=math.radians(0.5), mag_drift_rad=math.radians(2.0))

PRESETS: dict[str, EstimatorParams] = {"truth": EstimatorParams()}

# gps: a u-blox NEO-M9N (data sheet UBX-19014285: 1.5 m CEP horizontal, 0.05 m/s velocity,
# up to 25 Hz; PX4 runs u-blox at 10 Hz). CEP = 1.1774 sigma per axis: 1.27 m; vertical about
# 1.5 times that. The error is slow (atmosphere, multipath: a correlation time of minutes),
# over a white jitter of 5 cm h / 10 cm v. Reported hAcc 1.5 m, vAcc 2.5 m, sAcc 0.2 m/s, HDOP
# 0.8, VDOP 1.2, 16 satellites; EKF2_GPS_DELAY 110 ms (PX4's default).
PRESETS["gps"] = EstimatorParams(
    **_IMU, **_BARO, **_MAG, gps_rate_hz=10.0, gps_noise_m=(0.05, 0.1), gps_drift_m=(1.27, 1.9),
    gps_tau_s=300.0, gps_vel_noise_m_s=(0.05, 0.08), gps_delay_s=0.11, gps_h_acc_m=1.5,
    gps_v_acc_m=2.5, gps_s_acc_m_s=0.2, gps_hdop=0.8, gps_vdop=1.2, gps_fix_type=3,
    gps_satellites=16)

# rtk: a u-blox ZED-F9P with RTK fixed (data sheet UBX-17051259: 0.01 m + 1 ppm CEP horizontal,
# vertical about 1.5 times, 0.05 m/s velocity, RTK up to 20 Hz; 10 Hz here): 0.85 cm sigma per
# axis h (1 km baseline: + 1 mm), 1.3 cm v, mostly slow; reported hAcc 14 mm, vAcc 20 mm.
# EKF2_GPS_P_NOISE set to 0.02 m and EKF2_GPS_V_NOISE to 0.1 m/s, as an RTK vehicle is tuned
# (PX4's defaults of 0.5 m / 0.3 m/s would ignore the receiver's accuracy).
PRESETS["rtk"] = EstimatorParams(
    **_IMU, **_BARO, **_MAG, gps_rate_hz=10.0, gps_noise_m=(0.003, 0.005),
    gps_drift_m=(0.0085, 0.013), gps_tau_s=60.0, gps_vel_noise_m_s=(0.03, 0.05),
    gps_delay_s=0.11, gps_h_acc_m=0.014, gps_v_acc_m=0.02, gps_s_acc_m_s=0.05, gps_hdop=0.6,
    gps_vdop=0.9, gps_fix_type=6, gps_satellites=24, ekf2_gps_p_noise=0.02,
    ekf2_gps_v_noise=0.1)

# mocap: a Vicon / OptiTrack system as external vision (Merriaux et al. 2017, Sensors 17(7)
# 1591: static jitter well under 1 mm, dynamic errors of a few mm; vendors: 100-360 Hz,
# 5-10 ms latency): 120 Hz (every 2nd filter sample: 125 Hz), 0.5 mm and 0.05 deg noise,
# 10 ms latency (EKF2_EV_DELAY 10 ms), a marker occlusion every 20 s on average lasting 0.1 s.
# No GNSS, no magnetometer (EKF2_MAG_TYPE none indoors), heading from the vision yaw.
# EKF2_EVP_NOISE 0.01 m and EKF2_EVA_NOISE 0.01 rad as a mocap vehicle is tuned.
PRESETS["mocap"] = EstimatorParams(
    **_IMU, **_BARO, ev_rate_hz=125.0, ev_pos_noise_m=0.0005,
    ev_yaw_noise_rad=math.radians(0.05), ev_delay_s=0.01, ev_dropout_per_s=0.05,
    ev_dropout_mean_s=0.1, ekf2_evp_noise=0.01, ekf2_eva_noise=0.01)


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
class GpsFix:
    """The receiver's latest solution (GPS_RAW_INT): NED position of the antenna, velocity."""

    t_s: float  #: when it arrived (PX4's sensor_gps timestamp), its delay after its sample
    pos_ned_m: Vec3
    vel_ned_m_s: Vec3
    fix_type: int
    h_acc_m: float
    v_acc_m: float
    s_acc_m_s: float
    hdop: float
    vdop: float
    satellites: int


@dataclass(frozen=True, slots=True)
class EstimatorStatus:
    """ESTIMATOR_STATUS: the latest innovation test ratios (1: at the gate) and the position
    accuracy."""

    vel_ratio: float
    pos_horiz_ratio: float
    pos_vert_ratio: float
    mag_ratio: float
    pos_horiz_accuracy_m: float
    pos_vert_accuracy_m: float


_NO_STATUS = EstimatorStatus(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
_ZERO3 = (0.0, 0.0, 0.0)
_NAN3 = (math.nan, math.nan, math.nan)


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
    #: the bias-corrected acceleration (vehicle_local_position.ax...); NaN from the truth
    #: preset, whose user takes the plant's
    acc_ned_m_s2: Vec3 = _NAN3
    pos_var_ned_m2: Vec3 = _ZERO3  #: the filter's variances (ODOMETRY's covariances)
    vel_var_ned_m2_s2: Vec3 = _ZERO3
    att_var_rad2: Vec3 = _ZERO3  #: roll, pitch, yaw
    rates_var_rad2_s2: float = 0.0  #: of each body rate (the gyro's noise and residual bias)
    status: EstimatorStatus = _NO_STATUS
    gps: GpsFix | None = None  #: the receiver's latest fix (None: no receiver or none yet)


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


def _wrap_batch(a: np.ndarray) -> np.ndarray:
    """_wrap for an array, bit for bit: math.remainder through the exact fmod."""
    two_pi = 2.0 * math.pi
    r = np.fmod(a, two_pi)
    r = np.where(r > math.pi, r - two_pi, np.where(r < -math.pi, r + two_pi, r))
    return np.where(r <= -math.pi, math.pi, r)


def _wrap_fast(a: np.ndarray) -> np.ndarray:
    """An angle difference to [-pi, pi) (inside the filter; its outputs use _wrap_batch)."""
    return np.remainder(a + math.pi, 2.0 * math.pi) - math.pi


def _plain(v: Any) -> tuple[float, ...]:
    return tuple(v.tolist()) if isinstance(v, np.ndarray) else tuple(map(float, v))


def _gm(tau_s: float, dt: float) -> tuple[float, float]:
    """(a, s): x' = a x + s sigma v is the exact step of a Gauss-Markov process of stationary
    sigma and correlation time tau_s (tau inf: a = 1, s = 0, the error stays where it starts)."""
    if math.isinf(tau_s):
        return 1.0, 0.0
    a = math.exp(-dt / tau_s)
    return a, math.sqrt(-math.expm1(-2.0 * dt / tau_s))


def _quantile(p: float) -> float:
    """The standard normal's p-quantile (-inf at 0, inf at 1)."""
    if p <= 0.0:
        return -math.inf
    return math.inf if p >= 1.0 else NormalDist().inv_cdf(p)


def _every(rate_hz: float, sensor_hz: float, what: str) -> int:
    """A sensor's period in filter samples (0: absent)."""
    if sensor_hz == 0.0:
        return 0
    n = round(rate_hz / sensor_hz)
    if n < 1:
        raise ValueError(f"estimator.{what} must be at most the filter's {rate_hz:g} Hz, "
                         f"got {sensor_hz!r}")
    return int(n)


# random columns of one filter sample
_C_ACC, _C_ACC_B, _C_TILT, _C_TILT_B, _C_GYR, _C_GYR_B = 0, 3, 6, 8, 10, 13
_C_GPS, _C_GPS_B, _C_GPS_V, _C_BARO, _C_BARO_B, _C_MAG, _C_MAG_B = 16, 19, 22, 25, 26, 27, 28
_C_EV, _C_EV_YAW, _C_EV_START, _C_EV_END = 29, 32, 33, 34
_COLUMNS = 35


class _Fusion:
    """The sensors and the filter of N vehicles with the same parameters' shape, as (N, ...)
    arrays; every operation is element by element (no sum across vehicles or axes)."""

    def __init__(self, params: list[EstimatorParams], rngs: list[np.random.Generator],
                 rate_hz: float) -> None:
        n = len(params)
        self.n = n
        self.h = h = 1.0 / rate_hz
        self.rngs = rngs
        col = lambda vals: np.array(vals, dtype=float).reshape(n, -1)  # noqa: E731
        pick = lambda name: [getattr(p, name) for p in params]  # noqa: E731
        # per-column scale of the standard normals: white sigmas and GM step sigmas
        a_imu, s_imu = zip(*(_gm(p.bias_tau_s, h) for p in params))
        a_gps, s_gps = zip(*(_gm(p.gps_tau_s, h) for p in params))
        scale = np.zeros((n, _COLUMNS))
        for i, p in enumerate(params):
            si, sg = s_imu[i], s_gps[i]
            scale[i, _C_ACC:_C_ACC + 3] = p.imu_accel_noise_m_s2
            scale[i, _C_ACC_B:_C_ACC_B + 3] = p.imu_accel_bias_m_s2 * si
            scale[i, _C_TILT:_C_TILT + 2] = p.tilt_noise_rad
            scale[i, _C_TILT_B:_C_TILT_B + 2] = p.tilt_bias_rad * si
            scale[i, _C_GYR:_C_GYR + 3] = p.gyro_noise_rad_s
            scale[i, _C_GYR_B:_C_GYR_B + 3] = p.gyro_bias_rad_s * si
            scale[i, _C_GPS:_C_GPS + 3] = (p.gps_noise_m[0],) * 2 + (p.gps_noise_m[1],)
            scale[i, _C_GPS_B:_C_GPS_B + 3] = np.array((p.gps_drift_m[0],) * 2
                                                        + (p.gps_drift_m[1],)) * sg
            scale[i, _C_GPS_V:_C_GPS_V + 3] = (p.gps_vel_noise_m_s[0],) * 2 \
                + (p.gps_vel_noise_m_s[1],)
            scale[i, _C_BARO] = p.baro_noise_m
            scale[i, _C_BARO_B] = p.baro_drift_m * si
            scale[i, _C_MAG] = p.mag_noise_rad
            scale[i, _C_MAG_B] = p.mag_drift_rad * si
            scale[i, _C_EV:_C_EV + 3] = p.ev_pos_noise_m
            scale[i, _C_EV_YAW] = p.ev_yaw_noise_rad
            scale[i, _C_EV_START:] = 1.0
        self.scale = scale
        gm_imu = [_C_ACC_B, _C_ACC_B + 1, _C_ACC_B + 2, _C_TILT_B, _C_TILT_B + 1, _C_GYR_B,
                  _C_GYR_B + 1, _C_GYR_B + 2, _C_BARO_B, _C_MAG_B]
        gm_gps = [_C_GPS_B, _C_GPS_B + 1, _C_GPS_B + 2]
        self.a_col = np.zeros((n, _COLUMNS))
        self.a_col[:, gm_imu] = np.array(a_imu)[:, None]
        self.a_col[:, gm_gps] = np.array(a_gps)[:, None]
        self.start_cols = [_C_ACC_B, _C_ACC_B + 1, _C_ACC_B + 2, _C_TILT_B, _C_TILT_B + 1,
                           _C_GYR_B, _C_GYR_B + 1, _C_GYR_B + 2, _C_MAG_B]
        self.start_sigma = np.array([[p.imu_accel_bias_m_s2] * 3 + [p.tilt_bias_rad] * 2
                                     + [p.gyro_bias_rad_s] * 3 + [p.mag_drift_rad]
                                     for p in params])
        self.gm_mask = np.zeros(_COLUMNS)
        self.gm_mask[gm_imu + gm_gps] = 1.0
        self.block = np.zeros((_BLOCK, n, _COLUMNS))
        self.k_block = _BLOCK
        # sensor schedules (filter samples; all vehicles of one _Fusion share them)
        p0 = params[0]

        def schedule(p: EstimatorParams) -> tuple[dict[str, int], int]:
            """The sensors' periods and the delayed horizon (the largest delay of a sensor
            present), in filter samples, the nearest."""
            every = {name: _every(rate_hz, getattr(p, name), name) for name in _RATES}
            horizon_s = max(p.gps_delay_s if every["gps_rate_hz"] else 0.0,
                            p.ev_delay_s if every["ev_rate_hz"] else 0.0)
            return every, round(horizon_s * rate_hz)

        self.every, self.lag = schedule(p0)
        if any(schedule(p) != (self.every, self.lag) for p in params[1:]):
            raise ValueError("estimators fused together need the same sensor rates and delays")
        big_t = self.lag * h
        self.gps_lag_s = round(p0.gps_delay_s * rate_hz) * h  # a fix's age when it arrives
        # the covariance prediction's columns (F = [[1, h, c], [0, 1, d], [0, 0, 1]], c = -h^2/2,
        # d = -h) on (p00 p01 p02 p11 p12 p22), less the identity; the heading's likewise
        c, d = -0.5 * h * h, -h
        self.a_cols = [np.array(col)[:, None, None] for col in (
            (2 * h, 0, 0, 0, 0, 0), (2 * c, d, 0, 0, 0, 0), (h * h, h, 0, 0, 0, 0),
            (2 * h * c, h * d + c, h, 2 * d, 0, 0), (c * c, c * d, c, d * d, d, 0))]
        self.ay1 = np.array((-2 * h, 0.0, 0.0))[:, None]
        self.ay2 = np.array((h * h, -h, 0.0))[:, None]
        self.alpha = min(1.0, h / OUTPUT_TAU_S)
        self.big_t = big_t
        # EKF2 noises
        # process noise per step: velocity (accelerometer), bias; heading (gyro), gyro bias
        q_v = (col(pick("ekf2_acc_noise")) * h) ** 2 * np.ones((1, 3))
        q_b = (col(pick("ekf2_acc_b_noise")) * h) ** 2 * np.ones((1, 3))
        zero = np.zeros((n, 3))
        self.q = np.stack((zero, zero, zero, q_v, zero, q_b))
        self.qy = np.stack((((col(pick("ekf2_gyr_noise")) * h) ** 2)[:, 0], np.zeros(n),
                            ((col(pick("ekf2_gyr_b_noise")) * h) ** 2)[:, 0]))
        hp = np.maximum(col(pick("gps_h_acc_m")), col(pick("ekf2_gps_p_noise")))
        vp = np.maximum(col(pick("gps_v_acc_m")), 1.5 * col(pick("ekf2_gps_p_noise")))
        self.r_gps_p = np.concatenate((hp, hp, vp), axis=1) ** 2
        sv = np.maximum(col(pick("gps_s_acc_m_s")), col(pick("ekf2_gps_v_noise")))
        self.r_gps_v = np.concatenate((sv, sv, 1.5 * sv), axis=1) ** 2
        self.r_baro = col(pick("ekf2_baro_noise")) ** 2
        self.r_head = col(pick("ekf2_head_noise")) ** 2
        self.r_ev_p = np.maximum(col(pick("ev_pos_noise_m")), col(pick("ekf2_evp_noise"))) ** 2
        self.r_ev_y = np.maximum(col(pick("ev_yaw_noise_rad")),
                                 col(pick("ekf2_eva_noise"))) ** 2
        rate = col(pick("ev_dropout_per_s"))[:, 0]
        mean = col(pick("ev_dropout_mean_s"))[:, 0]
        # a dropout starts with probability rate h a sample and ends with h / mean: thresholds
        # on a standard normal draw (its quantiles)
        self.z_start = np.array([_quantile(rt * h) for rt in rate])
        self.z_end = np.array([_quantile(h / max(m, h)) for m in mean])
        self.gps_meta = [(p.gps_fix_type, p.gps_h_acc_m, p.gps_v_acc_m, p.gps_s_acc_m_s,
                          p.gps_hdop, p.gps_vdop, p.gps_satellites) for p in params]
        self.offset = np.zeros((n, 3))  # the position reference's offsets (resets)
        self.yaw_offset = np.zeros(n)
        self.started = False

    def start(self, pos: np.ndarray, vel: np.ndarray, yaw: np.ndarray) -> None:
        """The filter's first sample: its states at the truth, biases zero; its covariance at
        the first fix's accuracy."""
        n, T = self.n, self.big_t
        # the delayed state whose output-predicted present is the truth (see the module)
        self.x = np.stack((pos - T * vel, vel.copy(), np.zeros((n, 3))))  # (3 states, N, 3 axes)
        self.x_out = np.stack((pos.copy(), vel.copy(), np.zeros((n, 3))))
        p0 = self.r_gps_p if self.every["gps_rate_hz"] else self.r_ev_p * np.ones((n, 3))
        # the covariance's six distinct elements per axis: p00 p01 p02 p11 p12 p22
        self.P = np.stack((p0, np.zeros((n, 3)), np.zeros((n, 3)), np.full((n, 3), 0.25),
                           np.zeros((n, 3)), np.full((n, 3), 0.01)))
        self.yaw = yaw.copy()  # delayed heading and gyro-bias states
        self.bg = np.zeros(n)
        self.yaw_out = yaw.copy()
        self.bg_out = np.zeros(n)
        self.Py = np.stack((np.full(n, 0.01), np.zeros(n), np.full(n, 1e-4)))  # pyy pyb pbb
        # the sensors' Gauss-Markov states, by column: the IMU's biases, the tilt error and the
        # magnetic interference start from their stationary distribution (a turn-on bias);
        # the GNSS and barometer errors from zero (the local origin is set at the first fix)
        self.err = np.zeros((n, _COLUMNS))
        for i, rng in enumerate(self.rngs):
            self.err[i, self.start_cols] = rng.standard_normal(len(self.start_cols)) \
                * self.start_sigma[i]
        self.vel_prev = vel.copy()
        self.yaw_prev = yaw.copy()
        self.ring = np.repeat(np.concatenate((pos, vel, np.zeros((n, 3)), yaw[:, None],
                                              np.zeros((n, 1))), axis=1)[None],
                              max(self.lag, 1), axis=0)
        self.ring_i = 0
        self.k = 0
        self.ev_out = np.zeros(n, dtype=bool)
        self.corr = np.zeros((2, n, 3))  # the output predictor's pending corrections
        self.corr_yaw = np.zeros(n)
        self.ratios = np.zeros((n, 4))  # vel, pos h, pos v, mag
        self.gps: list[tuple[float, np.ndarray, np.ndarray]] | None = None
        self.started = True

    def _normals(self) -> np.ndarray:
        if self.k_block == _BLOCK:
            for i, rng in enumerate(self.rngs):
                self.block[:, i] = rng.standard_normal((_BLOCK, _COLUMNS))
            self.k_block = 0
        r = self.block[self.k_block]
        self.k_block += 1
        return r

    def _fuse(self, state: int, z: np.ndarray, r: np.ndarray, mask: np.ndarray | None
              ) -> tuple[np.ndarray, np.ndarray]:
        """One scalar measurement per axis of the delayed state ``state`` (0 position,
        1 velocity): z (N, 3), noise variance r; mask (N, 3) where it is fused. Returns the
        innovation and its variance."""
        x, P = self.x, self.P
        p00, p01, p02, p11, p12, p22 = P
        if state == 0:
            c0, c1, c2 = p00, p01, p02
        else:
            c0, c1, c2 = p01, p11, p12
        s = (c0 if state == 0 else c1) + r
        y = z - x[state]
        g = y / s if mask is None else np.where(mask, y / s, 0.0)
        w = 1.0 / s if mask is None else np.where(mask, 1.0 / s, 0.0)
        x[0] += c0 * g
        x[1] += c1 * g
        x[2] += c2 * g
        self.P = P - np.stack((c0 * c0, c0 * c1, c0 * c2, c1 * c1, c1 * c2, c2 * c2)) * w
        return y, s

    def _fuse_yaw(self, z: np.ndarray, r: np.ndarray, mask: np.ndarray | None
                  ) -> tuple[np.ndarray, np.ndarray]:
        pyy, pyb, pbb = self.Py
        s = pyy + r
        y = _wrap_fast(z - self.yaw)
        w = 1.0 / s if mask is None else np.where(mask, 1.0 / s, 0.0)
        g = y * w
        self.yaw = self.yaw + pyy * g
        self.bg = self.bg + pyb * g
        self.Py = self.Py - np.stack((pyy * pyy, pyy * pyb, pyb * pyb)) * w
        return y, s

    def step(self, t_s: float, pos: np.ndarray, vel: np.ndarray, eul: np.ndarray,
             rates: np.ndarray) -> tuple[np.ndarray, ...]:
        """One filter sample from the truth (N, 3) each -> (pos, vel, acc, roll, pitch, yaw,
        rates) of the output, NED / FRD."""
        h = self.h
        r = self._normals() * self.scale
        err = self.err
        err *= self.a_col  # the sensors' slow errors (Gauss-Markov), one step
        err += r * self.gm_mask
        # IMU: kinematic acceleration, the tilt error's share of gravity, bias, noise
        acc = (vel - self.vel_prev) / h
        self.vel_prev = vel
        yaw_true = eul[:, 2]
        yaw_rate = _wrap_fast(yaw_true - self.yaw_prev) / h
        self.yaw_prev = yaw_true
        # EKF2's tilt error, about the N and E axes (its error state is in the navigation frame,
        # where velocity aiding holds it), seen in the body as roll and pitch errors
        tn = err[:, _C_TILT_B] + r[:, _C_TILT]
        te = err[:, _C_TILT_B + 1] + r[:, _C_TILT + 1]
        cy, sy = np.cos(yaw_true), np.sin(yaw_true)
        d_roll, d_pitch = cy * tn + sy * te, cy * te - sy * tn
        fd = acc[:, 2] - G_M_S2
        tilt_acc = np.stack((te * fd, -tn * fd, tn * acc[:, 1] - te * acc[:, 0]), axis=1)
        a_meas = acc + tilt_acc + err[:, _C_ACC_B:_C_ACC_B + 3] + r[:, _C_ACC:_C_ACC + 3]
        gyro_z = yaw_rate + err[:, _C_GYR_B + 2] + r[:, _C_GYR + 2]
        # the delayed horizon: the truth and the IMU of `lag` samples ago
        lag = self.lag
        now = np.concatenate((pos, vel, a_meas, yaw_true[:, None], gyro_z[:, None]), axis=1)
        if lag:
            old = self.ring[self.ring_i].copy()
            self.ring[self.ring_i] = now
            self.ring_i = (self.ring_i + 1) % lag
        else:
            old = now
        pos_d, vel_d, a_d, yaw_d, gz_d = old[:, 0:3], old[:, 3:6], old[:, 6:9], old[:, 9], old[:, 10]
        self._predict(a_d, gz_d)
        x_pred = self.x.copy()
        yaw_pred, bg_pred = self.yaw, self.bg
        fused = self._measure(t_s, r, pos_d, vel_d, yaw_d)
        # the output predictor: the present from the newest IMU sample, moved by F(T) dx
        xo = self.x_out
        a_c = a_meas - xo[2]
        xo[0] += xo[1] * h + 0.5 * h * h * a_c
        xo[1] += a_c * h
        # corrections pending (c: position, velocity), carried by the dynamics so that x_out + c
        # is the exact output at every sample, and applied at the rate 1 / OUTPUT_TAU_S; the
        # bias' correction is applied at once (so c needs no bias term)
        c = self.corr
        c[0] += c[1] * h
        dbg = None
        if fused:
            T = self.big_t
            dx = self.x - x_pred
            dbg = self.bg - bg_pred
            c[0] += dx[0] + T * dx[1] - 0.5 * T * T * dx[2]
            c[1] += dx[1] - T * dx[2]
            xo[2] += dx[2]
            self.corr_yaw = self.corr_yaw + (self.yaw - yaw_pred) - T * dbg
        dc = c * self.alpha
        c -= dc
        dcy = self.corr_yaw * self.alpha
        self.corr_yaw = self.corr_yaw - dcy
        xo[:2] += dc
        # this sample's yaw rate with the bias it was measured against; the bias' correction
        # takes effect from the next (the F(T) term above counts T samples of it)
        self.yaw_out = self.yaw_out + (gyro_z - self.bg_out) * h + dcy
        if dbg is not None:
            self.bg_out = self.bg_out + dbg
        self.k += 1
        roll = eul[:, 0] + d_roll
        pitch = eul[:, 1] + d_pitch
        rates_out = rates + err[:, _C_GYR_B:_C_GYR_B + 3] + r[:, _C_GYR:_C_GYR + 3]
        rates_out[:, 2] -= self.bg_out
        yaw_pub = math.pi - np.remainder(math.pi - (self.yaw_out + self.yaw_offset), 2 * math.pi)
        return xo[0] + self.offset, xo[1].copy(), a_c, roll, pitch, yaw_pub, rates_out

    def _predict(self, a: np.ndarray, gz: np.ndarray) -> None:
        h = self.h
        x = self.x
        a_c = a - x[2]
        x[0] += x[1] * h + 0.5 * h * h * a_c
        x[1] += a_c * h
        P = self.P  # P = F P F^T + Q, written on the six distinct elements: P += A' P + Q
        a1, a2, a3, a4, a5 = self.a_cols
        self.P = P + a1 * P[1] + a2 * P[2] + a3 * P[3] + a4 * P[4] + a5 * P[5] + self.q
        self.yaw = self.yaw + (gz - self.bg) * h  # unwrapped: innovations are wrapped
        Py = self.Py
        self.Py = Py + self.ay1 * Py[1] + self.ay2 * Py[2] + self.qy

    def _measure(self, t_s: float, r: np.ndarray, pos: np.ndarray, vel: np.ndarray,
                 yaw: np.ndarray) -> bool:
        """Fuse the measurements sampled at the delayed horizon (every sensor on its period);
        False if none was due."""
        k, every, err = self.k, self.every, self.err
        ratios = self.ratios
        fused = False
        g = every["gps_rate_hz"]
        if g and k % g == 0:
            fused = True
            zp = pos + self.offset + err[:, _C_GPS_B:_C_GPS_V] + r[:, _C_GPS:_C_GPS + 3]
            zv = vel + r[:, _C_GPS_V:_C_GPS_V + 3]
            y, s = self._fuse(0, zp - self.offset, self.r_gps_p, None)
            ratios[:, 1] = np.maximum(y[:, 0] ** 2 / s[:, 0], y[:, 1] ** 2 / s[:, 1]) / POS_GATE ** 2
            ratios[:, 2] = y[:, 2] ** 2 / s[:, 2] / POS_GATE ** 2
            y, s = self._fuse(1, zv, self.r_gps_v, None)
            ratios[:, 0] = np.max(y * y / s, axis=1) / VEL_GATE ** 2
            self.gps = (t_s - self.big_t + self.gps_lag_s, zp, zv)  # published on arrival
        b = every["baro_rate_hz"]
        if b and k % b == 0:
            fused = True
            zb = pos[:, 2] - err[:, _C_BARO_B] - r[:, _C_BARO]  # down from the height measured
            z = np.stack((pos[:, 0], pos[:, 1], zb), axis=1)
            mask = np.zeros((self.n, 3), dtype=bool)
            mask[:, 2] = True
            rr = np.concatenate((self.r_baro, self.r_baro, self.r_baro), axis=1)
            y, s = self._fuse(0, np.where(mask, z, self.x[0]), rr, mask)
            if not g:
                ratios[:, 2] = y[:, 2] ** 2 / s[:, 2] / BARO_GATE ** 2
        m = every["mag_rate_hz"]
        if m and k % m == 0:
            fused = True
            zy = yaw + err[:, _C_MAG_B] + r[:, _C_MAG]
            y, s = self._fuse_yaw(zy, self.r_head[:, 0], None)
            ratios[:, 3] = y * y / s / HDG_GATE ** 2
        e = every["ev_rate_hz"]
        if e:
            ended = r[:, _C_EV_END] < self.z_end
            started = r[:, _C_EV_START] < self.z_start
            self.ev_out = np.where(self.ev_out, ~ended, started)
            if k % e == 0 and not self.ev_out.all():
                fused = True
                ok = ~self.ev_out
                mask = np.repeat(ok[:, None], 3, axis=1)
                zp = pos + r[:, _C_EV:_C_EV + 3]
                y, s = self._fuse(0, zp, self.r_ev_p * np.ones((1, 3)), mask)
                ratios[:, 1] = np.where(ok, np.maximum(y[:, 0] ** 2 / s[:, 0],
                                                       y[:, 1] ** 2 / s[:, 1]) / POS_GATE ** 2,
                                        ratios[:, 1])
                zy = yaw + r[:, _C_EV_YAW]
                y, s = self._fuse_yaw(zy, self.r_ev_y[:, 0], ok)
                ratios[:, 3] = np.where(ok, y * y / s / HDG_GATE ** 2, ratios[:, 3])
        return fused

    def variances(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position (N, 3), velocity (N, 3), heading (N,)) variances of the filter."""
        return self.P[0], self.P[3], self.Py[0]


TRUTH_GPS_HZ = 10.0  #: the truth preset's ideal receiver (GPS_RAW_INT at PX4's 10 Hz)
#: fusion arrays and the axis along which they hold vehicles (for BatchEstimator)
_VEHICLE_AXIS = {"x": 1, "x_out": 1, "corr": 1, "corr_yaw": 0, "ring": 1, "block": 1, "scale": 0,
                 "a_col": 0, "err": 0, "P": 1, "Py": 1, "q": 1, "qy": 1, "r_gps_p": 0,
                 "r_gps_v": 0, "r_baro": 0, "r_head": 0, "r_ev_p": 0, "r_ev_y": 0,
                 "z_start": 0, "z_end": 0, "yaw": 0, "bg": 0, "yaw_out": 0, "bg_out": 0,
                 "vel_prev": 0, "yaw_prev": 0, "offset": 0, "yaw_offset": 0, "ev_out": 0,
                 "ratios": 0}


class Estimator:
    """EKF2 for one vehicle: update() with the truth at rate_hz, read the latest estimate."""

    def __init__(self, params: EstimatorParams, rng: np.random.Generator,
                 events: tuple[EstimatorEvent, ...] = (), rate_hz: float = 250.0) -> None:
        if not isinstance(params, EstimatorParams):
            raise ValueError(f"estimator params must be EstimatorParams, got {params!r}")
        if not _number(rate_hz) or not 0.0 < rate_hz <= 10000.0:
            raise ValueError(f"estimator rate_hz must be a number in (0, 10000], got {rate_hz!r}")
        if not all(isinstance(e, EstimatorEvent) for e in events):
            raise ValueError(f"estimator events must be EstimatorEvents, got {events!r}")
        self.params = params
        self._fusion = None if params.is_truth else _Fusion([params], [rng], rate_hz)
        self._truth_gps_every = _every(rate_hz, TRUTH_GPS_HZ, "gps_rate_hz")
        self._truth_gps = params.has_gps
        self._tilt_var = params.tilt_noise_rad ** 2 + params.tilt_bias_rad ** 2
        self._rates_var = params.gyro_noise_rad_s ** 2 + params.gyro_bias_rad_s ** 2
        self._k = 0
        self._events = sorted(events, key=lambda e: e.t_s)  # stable: same time, given order
        self._next_event_t = self._events[0].t_s if self._events else math.inf
        self._offset = [0.0, 0.0, 0.0]
        self._yaw_offset = 0.0
        self._counts = {"quat": 0, "velNE": 0, "velD": 0, "posNE": 0, "posD": 0}
        self._reset_counter = 0
        self._no_heading_until = -math.inf
        self._gps: GpsFix | None = None
        self._gps_src: object = None
        self._estimate: Estimate | None = None

    @property
    def estimate(self) -> Estimate | None:
        """The latest estimate (None before the first update)."""
        return self._estimate

    @property
    def reset_counter(self) -> int:
        return self._reset_counter

    @property
    def reset_counts(self) -> dict[str, int]:
        """EKF2's reset counters (quat, velNE, velD, posNE, posD)."""
        return dict(self._counts)

    def _apply_events(self, t_s: float) -> None:
        ev = self._events
        counts = self._counts
        while ev and t_s + _EPS_S >= ev[0].t_s:
            e = ev.pop(0)
            if e.kind == "no_heading":
                self._no_heading_until = max(self._no_heading_until, e.t_s + e.duration_s)
                continue
            if e.kind == "position_reset":
                dn, de, dd = e.delta_ned_m
                self._offset = [self._offset[0] + dn, self._offset[1] + de, self._offset[2] + dd]
                counts["posNE"] += dn != 0.0 or de != 0.0
                counts["posD"] += dd != 0.0
            else:
                self._yaw_offset += e.delta_yaw_rad
                counts["quat"] += 1
            if self._fusion is not None:
                self._fusion.offset[0] = self._offset
                self._fusion.yaw_offset[0] = self._yaw_offset
        self._reset_counter = sum(counts.values()) % 256
        self._next_event_t = ev[0].t_s if ev else math.inf

    def update(self, t_s: float, pos_ned_m: Any, vel_ned_m_s: Any,
               euler_ned_rad: tuple[float, float, float], rates_frd_rad_s: Any) -> Estimate:
        """The estimate at t_s from the truth (NED ZYX Euler roll, pitch, yaw); one call per
        1 / rate_hz of sim time. Tuples of floats are used as they are, arrays are converted."""
        pos = pos_ned_m if type(pos_ned_m) is tuple else _plain(pos_ned_m)
        vel = vel_ned_m_s if type(vel_ned_m_s) is tuple else _plain(vel_ned_m_s)
        eul = euler_ned_rad if type(euler_ned_rad) is tuple else _plain(euler_ned_rad)
        rates = rates_frd_rad_s if type(rates_frd_rad_s) is tuple else _plain(rates_frd_rad_s)
        if t_s + _EPS_S >= self._next_event_t:
            self._apply_events(t_s)
        heading = t_s + _EPS_S >= self._no_heading_until
        f = self._fusion
        if f is None:  # no sensor error: the truth, plus the resets' offsets (they stay)
            roll, pitch, yaw = eul
            o = self._offset
            if o[0] or o[1] or o[2] or self._yaw_offset:
                pos = (pos[0] + o[0], pos[1] + o[1], pos[2] + o[2])
                yaw += self._yaw_offset
            if self._truth_gps and self._k % self._truth_gps_every == 0:
                p = self.params
                self._gps = GpsFix(t_s, pos, vel, p.gps_fix_type, p.gps_h_acc_m, p.gps_v_acc_m,
                                   p.gps_s_acc_m_s, p.gps_hdop, p.gps_vdop, p.gps_satellites)
            self._k += 1
            est = Estimate(t_s, pos, vel, _q_from_euler_ned(roll, pitch, yaw), _wrap(yaw), rates,
                           self._reset_counter, heading, _NAN3, gps=self._gps)
            self._estimate = est
            return est
        a = np.array((pos,)), np.array((vel,)), np.array((eul,)), np.array((rates,))
        if not f.started:
            f.start(a[0], a[1], a[2][:, 2])
            f.offset[0] = self._offset
            f.yaw_offset[0] = self._yaw_offset
        p_o, v_o, acc, roll, pitch, yaw, r_o = f.step(t_s, *a)
        roll_f, pitch_f, yaw_f = float(roll[0]), float(pitch[0]), float(yaw[0])
        pv, vv, yv = f.variances()
        tilt_var = self._tilt_var
        # EKF2's innovation test ratios as PX4 sends them, sqrt(y^2 / (gate^2 S)) (the filter
        # keeps their squares); the horizontal accuracy sqrt(P_nn + P_ee), the vertical sqrt(P_dd)
        rt = np.sqrt(f.ratios[0]).tolist()
        status = EstimatorStatus(rt[0], rt[1], rt[2], rt[3], math.sqrt(pv[0, 0] + pv[0, 1]),
                                 math.sqrt(pv[0, 2]))
        if f.gps is not None and f.gps is not self._gps_src:
            self._gps_src = f.gps
            t_fix, zp, zv = f.gps
            meta = f.gps_meta[0]
            self._gps = GpsFix(t_fix, tuple(zp[0].tolist()), tuple(zv[0].tolist()), *meta)
        est = Estimate(
            t_s, tuple(p_o[0].tolist()), tuple(v_o[0].tolist()),
            _q_from_euler_ned(roll_f, pitch_f, yaw_f), yaw_f, tuple(r_o[0].tolist()),
            self._reset_counter, heading, tuple(acc[0].tolist()), tuple(pv[0].tolist()),
            tuple(vv[0].tolist()), (tilt_var, tilt_var, float(yv[0])), self._rates_var, status,
            self._gps)
        self._estimate = est
        return est


class BatchEstimator:
    """Estimator for N vehicles at once, taken over from N Estimators (their parameters, random
    streams, sensor and filter states, as they stand) and updated in lockstep; the same
    arithmetic and the same random numbers, vehicle by vehicle (one _Fusion over the vehicles
    of each sensor schedule; the truth presets pass the truth). Events are not supported (a campaign's
    estimates have none)."""

    def __init__(self, estimators: list[Estimator]) -> None:
        if any(e._events or e._reset_counter or e._no_heading_until != -math.inf
               for e in estimators):
            raise ValueError("BatchEstimator does not take estimator events")
        if any(e._estimate is None for e in estimators):
            raise ValueError("BatchEstimator takes over estimators that have estimated")
        self.n = len(estimators)
        # one _Fusion per sensor schedule (rates, delays, where in its block and ring it is)
        groups: dict[tuple, list[int]] = {}
        for i, e in enumerate(estimators):
            f = e._fusion
            if f is not None:
                key = (tuple(sorted(f.every.items())), f.lag, f.k, f.k_block, f.ring_i)
                groups.setdefault(key, []).append(i)
        self._groups: list[tuple[np.ndarray, _Fusion]] = []
        for members in groups.values():
            parts = [estimators[i]._fusion for i in members]
            first = parts[0]
            assert first is not None
            merged = object.__new__(_Fusion)
            merged.__dict__.update(first.__dict__)
            for name, axis in _VEHICLE_AXIS.items():
                merged.__dict__[name] = np.concatenate([p.__dict__[name] for p in parts
                                                        if p is not None], axis=axis)
            merged.n = len(parts)
            merged.rngs = [p.rngs[0] for p in parts if p is not None]
            merged.gps_meta = [p.gps_meta[0] for p in parts if p is not None]
            self._groups.append((np.array(members, dtype=int), merged))
        self.reset_counter = np.zeros(self.n, dtype=int)

    def update(self, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray, euler_ned_rad: np.ndarray,
               rates_frd_rad_s: np.ndarray) -> tuple[np.ndarray, ...]:
        """The truth (N, 3) each -> (pos, vel, q (N, 4), yaw (N,), rates, acc) estimates; acc
        is the filter's bias-corrected acceleration (NaN for a vehicle given the truth)."""
        pos = np.array(pos_ned_m, dtype=float)
        vel = np.array(vel_ned_m_s, dtype=float)
        eul = np.array(euler_ned_rad, dtype=float)
        rates = np.array(rates_frd_rad_s, dtype=float)
        acc = np.full((self.n, 3), np.nan)
        for i, f in self._groups:
            p_o, v_o, a_o, roll, pitch, yaw, r_o = f.step(0.0, pos[i], vel[i], eul[i], rates[i])
            pos[i], vel[i], rates[i], acc[i] = p_o, v_o, r_o, a_o
            eul[i, 0], eul[i, 1], eul[i, 2] = roll, pitch, yaw
        q = frames.quat_from_euler_ned_batch(eul[:, 0], eul[:, 1], eul[:, 2])
        return pos, vel, q, _wrap_batch(eul[:, 2]), rates, acc
