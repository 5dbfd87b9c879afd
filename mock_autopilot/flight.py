"""The flying part of the mock: plant, PX4-like inner loops and the mode controllers. Pure.

INTERFACE CONTRACT (implemented by this module; used by mock_autopilot.vehicle/runner):

    core = FlightCore(vehicle: quadmodel.VehicleParams, gains: FlightGains,
                      disturbance: quadmodel.Disturbance, rng: numpy.random.Generator,
                      home_pos_ned_m=(0, 0, 0), sensor_noise: bool = False, *,
                      world: WorldParams = calm, aero: AeroParams = none,
                      estimator: EstimatorParams = truth, estimator_events=())
    core.step(dt_s: float, request: ControlRequest) -> None   # called at 1 kHz of sim time
    core.state -> FlightState                                  # latest estimate + sensors
    core.plant, core.world                                     # the truth, the environment
    core.landed, core.t_s                                      # cheap per-step reads
    core.attitude_setpoint                                     # (q, thrust) flown, or None
    core.last_ground_contact_s                                 # NaN: airborne since placed
    core.hover_thrust_norm                                     # MPC_THR_HOVER's natural value
    core.gains = FlightGains(...)                              # PX4 parameters, changeable
    core.disturbance = quadmodel.Disturbance(...)              # wind / force, changeable
    core.reset_integrators(); core.set_pose(pos_ned_m, yaw_rad, vel_ned_m_s)
Helpers: hold_target / takeoff_target / land_target / altitude_hold_target (the mode
controllers' PositionTargets), stabilized_target (STABILIZED's AttitudeTarget),
hover_thrust_norm(vehicle), mock_plant_params(vehicle, ...), yaw_of(q).

ControlRequest is one of:
    Idle()                      disarmed or motors off: rotors at zero, vehicle rests on ground
    AttitudeTarget(...)         offboard SET_ATTITUDE_TARGET (attitude or body rates + thrust)
    PositionTarget(...)         offboard SET_POSITION_TARGET_LOCAL_NED, and what HOLD, TAKEOFF,
                                LAND and POSCTL generate internally
All vectors on this interface are PX4 frames: NED positions/velocities, FRD body rates,
quaternions (w, x, y, z) FRD -> NED. NaN in a PositionTarget component means "not set"
(PX4's ignore bits); a request never carries NaN where it is used (vehicle.py validates, and
step() rejects such a request whole, with a ValueError naming the field, before integrating).

What flies (PX4 behaviour from notes/px4-offboard.md sections 5 and 11):
- Plant: quadmodel.Plant (the paper's Eqs. 1-13, RK4) at 1 kHz with motor lag, the vehicle's
  rotor drag, an external force and a ground plane at the home altitude; quadmodel.World steps
  its wind (mean, Dryden turbulence, gusts), battery and motor faults beside it.
- Estimate (mock_autopilot.estimator, EKF2's stand-in) at ESTIMATOR_HZ from the truth: what the
  loops below fly on and what telemetry sends. The truth stays in the plant.
- Actuation as PX4's control allocation (ControlAllocationPseudoInverse normalization, linear
  thrust model THR_MDL_FAC = 0 as in SIH): collective thrust t in [0, 1] puts every rotor at
  t F_max; a normalized roll or pitch torque of 1 moves the rotors by +-F_max / sqrt(2), a
  yaw torque of 1 by +-F_max. quadmodel.Mixer allocates (and desaturates) the result.
- Inner loops (mock_autopilot.inner_loops): PX4 attitude P and rate PID at INNER_LOOP_HZ.
- Position controller (PX4 PositionControl, mc_pos_control) at POSITION_LOOP_HZ for
  PositionTargets: position P -> velocity PID -> acceleration -> tilt-limited thrust vector
  with the hover thrust -> attitude setpoint.
- Land detector (PX4 MulticopterLandDetector): ground contact -> maybe landed -> landed.
The controllers see the estimate (the truth with the truth preset); ``sensor_noise`` adds noise
to the reported IMU only.

Loop rates: the plant needs 1 kHz (RK4 on its fastest modes: the 20 ms rotor lag and a roll
rate loop near 30 rad/s on the default vehicle); the controllers do not: PX4 runs attitude and rates at the gyro rate (250-400 Hz; SIH realtime
builds at 250 Hz) and the position controller at the estimator rate. Running them at 250 Hz
and 50 Hz keeps a FlightCore.step near the cost of the plant step (bench/bench_flight.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from mock_autopilot.estimator import PRESETS, Estimate, Estimator, EstimatorEvent, EstimatorParams
from mock_autopilot.gains import FlightGains
from mock_autopilot.inner_loops import AttitudeControl, Quat, RateControl, Vec3, q_normalized
from mock_autopilot.land_detector import LandDetector
from mock_autopilot.position_control import PositionControl, body_z_to_attitude, PositionSetpoint
from quadmodel import Disturbance, ParamsError, Plant, VehicleParams, frames
from quadmodel.dynamics import hover_state
from quadmodel.params import NO_AERO, AeroParams
from quadmodel.world import World, WorldParams

FloatArray = NDArray[np.float64]

#: The plant's fixed RK4 step [s] (larger step() calls are split into steps of at most this).
PLANT_DT_S = 1e-3
#: Attitude and rate loops, and the mixer [Hz].
INNER_LOOP_HZ = 250.0
#: Position controller [Hz].
POSITION_LOOP_HZ = 50.0
#: Largest dt_s one step() accepts [s].
MAX_STEP_S = 1.0
#: Motor time constant of the mock's plant when the vehicle file has ideal rotors [s].
MOCK_MOTOR_TIME_CONSTANT_S = 0.02
#: Extra IMU noise on what telemetry reports (1 sigma, white, per sample) with sensor_noise; the
#: estimate the loops use has its own errors (mock_autopilot.estimator): gyro [rad/s],
#: accelerometer [m/s^2].
GYRO_NOISE_RAD_S = 0.003
ACCEL_NOISE_M_S2 = 0.03
#: The estimator's output rate [Hz] (PX4 EKF2 publishes at the IMU rate it is fed).
ESTIMATOR_HZ = INNER_LOOP_HZ
#: PX4 IMU_DGYRO_CUTOFF: low-pass on the angular acceleration of the rate D term [Hz].
DGYRO_CUTOFF_HZ = 30.0

TAKEOFF_MIN_ALT_M = 0.2  #: PX4 FlightTask::_checkTakeoff: a position this far up wants takeoff
TAKEOFF_MIN_VZ_M_S = 0.3  #: ... and so does an upward velocity setpoint faster than this
_NOISE_BLOCK = 1024
_HALF_PI = math.pi / 2
#: the rate D term's low-pass time constant [s]
_DGYRO_TAU_S = 1.0 / (2.0 * math.pi * DGYRO_CUTOFF_HZ)
_NO_SATURATION = (False, False, False)


@dataclass(frozen=True, slots=True)
class Idle:
    """Motors off (disarmed)."""


@dataclass(frozen=True, slots=True)
class AttitudeTarget:
    """SET_ATTITUDE_TARGET in PX4's semantics (after type_mask decoding).

    In attitude mode only the yaw rate is used, as PX4 does: a feed-forward about the earth
    (NED) z axis. In rates mode a NaN axis holds its current rate (PX4 mc_rate_control).
    """

    q_ned_frd: FloatArray | None  #: attitude setpoint (w, x, y, z); None = rates mode
    rates_frd_rad_s: FloatArray  #: body-rate setpoint (rates mode) or feed-forward (attitude)
    thrust_norm: float  #: collective thrust in [0, 1] along body -z


@dataclass(frozen=True, slots=True)
class PositionTarget:
    """Position/velocity/acceleration setpoint in local NED; NaN components are unset.

    On an axis with a position the velocity is a feed-forward, without one it is the
    setpoint; the acceleration is always a feed-forward (PX4 PositionControl). An axis with
    nothing set holds zero velocity. The speed limits default to MPC_Z_VEL_MAX_UP/_DN.
    """

    pos_ned_m: FloatArray
    vel_ned_m_s: FloatArray
    acc_ned_m_s2: FloatArray
    yaw_rad: float  #: NED yaw; NaN keeps the current heading
    yaw_rate_rad_s: float  #: NaN = none
    climb_rate_max_m_s: float | None = None  #: upward speed limit (TAKEOFF: MPC_TKO_SPEED)
    descent_rate_max_m_s: float | None = None  #: downward speed limit


ControlRequest = Idle | AttitudeTarget | PositionTarget


@dataclass(frozen=True, slots=True)
class FlightState:
    """What telemetry reports: the estimate (never the truth), the IMU and the actuators."""

    t_s: float
    pos_ned_m: FloatArray  #: estimated
    vel_ned_m_s: FloatArray  #: estimated
    q_ned_frd: FloatArray  #: estimated
    rates_frd_rad_s: FloatArray  #: estimated (filtered gyro)
    specific_force_frd_m_s2: FloatArray  #: accelerometer (about (0, 0, -g) at rest)
    thrust_norm: float  #: collective actually commanded
    motor_cmd: FloatArray  #: four motor commands in [0, 1] (PX4 order is not needed)
    landed: bool  #: PX4-like land detector
    ground_contact: bool  #: the body touches the ground plane (physical contact)
    height_agl_m: float = math.nan  #: height above the ground plane (a distance sensor)
    estimate_t_s: float = math.nan  #: when the estimate was sampled (NaN: t_s)
    reset_counter: int = 0  #: the estimator's reset counter (ODOMETRY.reset_counter)
    heading_valid: bool = True  #: False: no heading reference (ODOMETRY frame LOCAL_FRD)
    battery_v: float = math.nan  #: pack voltage (NaN: unknown)
    battery_a: float = math.nan  #: pack current
    battery_consumed_mah: float = math.nan
    battery_soc: float = math.nan  #: state of charge in [0, 1]
    estimate: Estimate | None = None  #: the estimator's whole output (covariances, status, GNSS)


# --- helpers ----------------------------------------------------------------------------------


def hover_thrust_norm(vehicle: VehicleParams) -> float:
    """The collective thrust in [0, 1] that hovers ``vehicle``: m g / (4 F_max)."""
    return vehicle.mass_kg * vehicle.gravity_m_s2 / (4.0 * vehicle.rotor_force_max_n)


def mock_plant_params(vehicle: VehicleParams, motor_time_constant_s: float | None = None,
                      mass_scale: float = 1.0) -> VehicleParams:
    """The mock's plant: ``vehicle`` with its mass scaled and a motor lag.

    ``motor_time_constant_s`` None keeps the vehicle's own lag, or MOCK_MOTOR_TIME_CONSTANT_S
    where the vehicle file has ideal rotors (the paper's model).
    """
    if not math.isfinite(mass_scale) or mass_scale <= 0.0:
        raise ValueError(f"mass_scale must be a finite number > 0, got {mass_scale!r}")
    tau = motor_time_constant_s
    if tau is None:
        tau = vehicle.motor_time_constant_s or MOCK_MOTOR_TIME_CONSTANT_S
    if not math.isfinite(tau) or tau < 0.0:
        raise ValueError(f"motor_time_constant_s must be finite and >= 0, got {tau!r}")
    try:
        return replace(vehicle.scaled(mass=mass_scale), motor_time_constant_s=tau)
    except ParamsError as exc:
        raise ValueError(f"mass_scale {mass_scale!r}: {exc}") from None


def yaw_of(q_ned_frd: FloatArray) -> float:
    """NED yaw of an attitude quaternion, in (-pi, pi]."""
    return frames.euler_from_rot(frames.rot_from_quat(q_ned_frd))[2]


def _nan3() -> FloatArray:
    return np.full(3, math.nan)


def hold_target(state: FlightState, gains: FlightGains = FlightGains()) -> PositionTarget:
    """HOLD: stop and hold. The point is where the position loop's P brings the current
    velocity to rest (pos + vel / MPC_*_P), so entering HOLD while moving does not jerk."""
    pos = np.asarray(state.pos_ned_m, dtype=float)
    vel = np.asarray(state.vel_ned_m_s, dtype=float)
    if state.landed:
        target = pos.copy()
    else:
        target = pos + vel / np.array([gains.mpc_xy_p, gains.mpc_xy_p, gains.mpc_z_p])
    return PositionTarget(target, _nan3(), _nan3(), yaw_of(state.q_ned_frd), math.nan)


def takeoff_target(state: FlightState, alt_m: float, gains: FlightGains = FlightGains(),
                   home_down_m: float = 0.0) -> PositionTarget:
    """TAKEOFF: climb at MPC_TKO_SPEED to ``alt_m`` above home (NED down ``home_down_m``)
    over the current position, keeping the heading."""
    if not math.isfinite(alt_m) or alt_m <= 0.0:
        raise ValueError(f"takeoff altitude must be a finite number > 0 m, got {alt_m!r}")
    pos = np.asarray(state.pos_ned_m, dtype=float)
    target = np.array([pos[0], pos[1], home_down_m - alt_m])
    return PositionTarget(target, _nan3(), _nan3(), yaw_of(state.q_ned_frd), math.nan,
                          climb_rate_max_m_s=gains.mpc_tko_speed_m_s)


def altitude_hold_target(state: FlightState, gains: FlightGains = FlightGains()) -> PositionTarget:
    """ALTCTL with the sticks centred (PX4 FlightTaskManualAltitude without manual control
    input): the altitude held where the vertical speed brings it to rest, no horizontal
    position or velocity control (zero horizontal acceleration: level), the heading kept."""
    pos = np.asarray(state.pos_ned_m, dtype=float)
    vel = np.asarray(state.vel_ned_m_s, dtype=float)
    z = float(pos[2]) if state.landed else float(pos[2] + vel[2] / gains.mpc_z_p)
    return PositionTarget(np.array([math.nan, math.nan, z]), _nan3(),
                          np.array([0.0, 0.0, math.nan]), yaw_of(state.q_ned_frd), math.nan)


def stabilized_target(state: FlightState, gains: FlightGains = FlightGains()) -> AttitudeTarget:
    """STABILIZED with the sticks centred (PX4 mc_att_control generate_attitude_setpoint, no
    manual control input): level at the heading held, the centred throttle stick's thrust
    (throttle_curve: MPC_THR_HOVER)."""
    return AttitudeTarget(np.array(body_z_to_attitude((0.0, 0.0, 1.0), yaw_of(state.q_ned_frd))),
                          np.zeros(3), gains.mpc_thr_hover)


def land_speed_m_s(height_m: float, gains: FlightGains, alt1_m: float, alt2_m: float) -> float:
    """PX4's auto-land descent speed (FlightTaskAuto::_prepareLandSetpoints): math::interpolate
    of the height above ground between MPC_LAND_ALT2 (MPC_LAND_SPEED at and below it) and
    MPC_LAND_ALT1 (MPC_Z_VEL_MAX_DN above it), linear between the two."""
    low, high = gains.mpc_land_speed_m_s, gains.mpc_z_vel_max_dn_m_s
    if height_m <= alt2_m:
        return low
    if height_m > alt1_m:
        return high
    return low + (high - low) * (height_m - alt2_m) / (alt1_m - alt2_m)


def land_target(state: FlightState, gains: FlightGains = FlightGains(),
                over_ne_m: tuple[float, float] | None = None,
                speed_m_s: float | None = None) -> PositionTarget:
    """LAND: descend at ``speed_m_s`` (None: MPC_LAND_SPEED; the vehicle gives
    land_speed_m_s of its height) over the current position (or over_ne_m: RTL lands at
    home), keeping the heading."""
    pos = np.asarray(state.pos_ned_m, dtype=float)
    north, east = (float(pos[0]), float(pos[1])) if over_ne_m is None else over_ne_m
    speed = gains.mpc_land_speed_m_s if speed_m_s is None else speed_m_s
    return PositionTarget(np.array([north, east, math.nan]),
                          np.array([math.nan, math.nan, speed]), _nan3(),
                          yaw_of(state.q_ned_frd), math.nan, descent_rate_max_m_s=speed)


# --- setpoint parsing -------------------------------------------------------------------------


def _vec3(value: object, name: str, allow_nan: bool) -> tuple[float, float, float]:
    a = np.asarray(value, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"{name} must have 3 components, got shape {a.shape}")
    bad = np.isinf(a) if allow_nan else ~np.isfinite(a)
    if np.any(bad):
        raise ValueError(f"{name} must be finite{' or NaN' if allow_nan else ''}, "
                         f"got {a.tolist()}")
    x, y, z = a.tolist()
    return (x, y, z)


def _scalar(value: object, name: str, allow_nan: bool) -> float:
    v = float(value)  # type: ignore[arg-type]
    if math.isinf(v) or (math.isnan(v) and not allow_nan):
        raise ValueError(f"{name} must be finite{' or NaN' if allow_nan else ''}, got {v!r}")
    return v


@dataclass(frozen=True, slots=True)
class _AttSp:
    """An attitude (or rates) setpoint as the inner loops use it."""

    q: Quat | None
    rates: Vec3
    yawspeed: float
    thrust: float


def _parse_attitude(t: AttitudeTarget) -> _AttSp:
    rates = _vec3(t.rates_frd_rad_s, "AttitudeTarget.rates_frd_rad_s", allow_nan=True)
    thrust = _scalar(t.thrust_norm, "AttitudeTarget.thrust_norm", allow_nan=False)
    q = None
    if t.q_ned_frd is not None:
        a = np.asarray(t.q_ned_frd, dtype=float)
        if a.shape != (4,):
            raise ValueError(f"AttitudeTarget.q_ned_frd must have 4 components, got {a.shape}")
        w, x, y, z = a.tolist()
        q = q_normalized((w, x, y, z), "AttitudeTarget.q_ned_frd")
    return _AttSp(q, rates, rates[2], min(max(thrust, 0.0), 1.0))


def _parse_position(t: PositionTarget, gains: FlightGains) -> PositionSetpoint:
    pos = _vec3(t.pos_ned_m, "PositionTarget.pos_ned_m", allow_nan=True)
    vel = list(_vec3(t.vel_ned_m_s, "PositionTarget.vel_ned_m_s", allow_nan=True))
    acc = _vec3(t.acc_ned_m_s2, "PositionTarget.acc_ned_m_s2", allow_nan=True)
    for k in range(3):  # nothing set on an axis: hold zero velocity on it
        if math.isnan(pos[k]) and math.isnan(vel[k]) and math.isnan(acc[k]):
            vel[k] = 0.0
    limits = []
    for name, value, default in (("climb_rate_max_m_s", t.climb_rate_max_m_s,
                                  gains.mpc_z_vel_max_up_m_s),
                                 ("descent_rate_max_m_s", t.descent_rate_max_m_s,
                                  gains.mpc_z_vel_max_dn_m_s)):
        v = default if value is None else _scalar(value, f"PositionTarget.{name}", False)
        if v <= 0.0:
            raise ValueError(f"PositionTarget.{name} must be > 0, got {v!r}")
        limits.append(v)
    return PositionSetpoint(pos, (vel[0], vel[1], vel[2]), acc,
                  _scalar(t.yaw_rad, "PositionTarget.yaw_rad", True),
                  _scalar(t.yaw_rate_rad_s, "PositionTarget.yaw_rate_rad_s", True),
                  limits[0], limits[1])



# --- the flight core --------------------------------------------------------------------------


class FlightCore:
    """One simulated PX4 multicopter: plant, controllers and land detector, stepped in sim time.

    Starts at home, on the ground, level, facing north, disarmed (landed).
    """

    def __init__(self, vehicle: VehicleParams, gains: FlightGains, disturbance: Disturbance,
                 rng: np.random.Generator, home_pos_ned_m: tuple[float, float, float]
                 = (0.0, 0.0, 0.0), sensor_noise: bool = False, *,
                 world: WorldParams = WorldParams(), aero: AeroParams = NO_AERO,
                 estimator: EstimatorParams = PRESETS["truth"],
                 estimator_events: tuple[EstimatorEvent, ...] = ()) -> None:
        if not isinstance(vehicle, VehicleParams):
            raise TypeError(f"vehicle must be a quadmodel.VehicleParams, got {type(vehicle)}")
        if not isinstance(gains, FlightGains):
            raise TypeError(f"gains must be a FlightGains, got {type(gains)}")
        if not isinstance(disturbance, Disturbance):
            raise TypeError(f"disturbance must be a quadmodel.Disturbance, got "
                            f"{type(disturbance)}")
        self.vehicle = vehicle
        self._rng = rng
        self._noise = bool(sensor_noise)
        self._home_ned = _vec3(home_pos_ned_m, "home_pos_ned_m", allow_nan=False)
        home_enu = frames.ned_to_enu(self._home_ned)
        at_home = hover_state(home_enu, float(frames.yaw_ned_to_enu(0.0)))
        self._ground_z = float(home_enu[2])
        self._plant = Plant(vehicle, at_home, disturbance, ground_z_enu_m=self._ground_z,
                            aero=aero)
        # independent seeded streams: the world, the estimator (IMU noise keeps ``rng``)
        world_rng, est_rng = rng.spawn(2)
        self.world = World(world, self._plant, world_rng, PLANT_DT_S)
        self._est_args = (estimator, est_rng, tuple(estimator_events))
        self._est_period = 1.0 / ESTIMATOR_HZ
        self._g = vehicle.gravity_m_s2
        self._f_max = vehicle.rotor_force_max_n
        self._u1_per_thrust = 4.0 * self._f_max / vehicle.mass_kg
        # PX4 ControlAllocationPseudoInverse normalization (see module doc), per FLU axis
        span = self._plant.mixer.input_range()
        self._u_per_torque = (float(span[1]) / math.sqrt(2.0), float(span[2]) / math.sqrt(2.0),
                              float(span[3]))
        self._att = AttitudeControl((0.0, 0.0, 0.0), 1.0, (1.0, 1.0, 1.0))
        zero = (0.0, 0.0, 0.0)
        self._rate = RateControl(zero, zero, zero, zero)
        self._pos = PositionControl(gains, self._g)
        self.gains = gains
        self._land = LandDetector()
        self._inner_period = 1.0 / INNER_LOOP_HZ
        self._pos_period = 1.0 / POSITION_LOOP_HZ
        # a loop runs when its time since the last run reaches its period (less a rounding)
        self._inner_due = self._inner_period - 1e-9
        self._est_due = self._est_period - 1e-9
        self._pos_due = self._pos_period - 1e-9
        self._t = 0.0
        self._k = 0
        self._dt_checked = math.nan  #: the last step length validated, and its split
        self._n_h = (1, PLANT_DT_S)
        # Sensor noise is drawn per plant step in blocks, so the noise of a step does not
        # depend on when or how often the state is read.
        self._noise_block = self._rng.standard_normal((_NOISE_BLOCK, 6)) if self._noise else None
        self._state: FlightState | None = None
        self._place(at_home.tolist())

    # --- public API ---------------------------------------------------------------------------

    @property
    def gains(self) -> FlightGains:
        """The PX4 parameters in use; assign a new FlightGains to change them in flight."""
        return self._gains

    @gains.setter
    def gains(self, g: FlightGains) -> None:
        if not isinstance(g, FlightGains):
            raise TypeError(f"gains must be a FlightGains, got {type(g)}")
        self._gains = g
        self._att.set_gains((g.mc_roll_p, g.mc_pitch_p, g.mc_yaw_p), g.mc_yaw_weight,
                            (g.mc_rollrate_max_rad_s, g.mc_pitchrate_max_rad_s,
                             g.mc_yawrate_max_rad_s))
        self._rate.set_gains((g.mc_rollrate_p, g.mc_pitchrate_p, g.mc_yawrate_p),
                             (g.mc_rollrate_i, g.mc_pitchrate_i, g.mc_yawrate_i),
                             (g.mc_rollrate_d, g.mc_pitchrate_d, g.mc_yawrate_d),
                             (g.mc_rr_int_lim, g.mc_pr_int_lim, g.mc_yr_int_lim))
        self._pos.set_gains(g)

    @property
    def disturbance(self) -> Disturbance:
        """Wind and external force on the plant; assign a new Disturbance to change them."""
        return self._plant.disturbance

    @disturbance.setter
    def disturbance(self, d: Disturbance) -> None:
        if not isinstance(d, Disturbance):
            raise TypeError(f"disturbance must be a quadmodel.Disturbance, got {type(d)}")
        self._plant.disturbance = d

    @property
    def hover_thrust_norm(self) -> float:
        """The collective thrust that hovers this plant (MPC_THR_HOVER's natural default)."""
        return hover_thrust_norm(self.vehicle)

    @property
    def t_s(self) -> float:
        """Simulated time since start [s]."""
        return self._t

    @property
    def last_ground_contact_s(self) -> float:
        """When the body last touched the ground (sim time; NaN: not since it was placed)."""
        return self._ground_t

    @property
    def landed(self) -> bool:
        """The land detector's verdict (cheap; FlightState.landed is the same)."""
        return self._land.landed.state

    @property
    def attitude_setpoint(self) -> tuple[Quat, float] | None:
        """(q_ned_frd, collective thrust) the attitude loop flies now: the position
        controller's output or an attitude request's; None when idle or in rates mode."""
        sp = self._att_sp
        if self._idle or sp is None or sp.q is None:
            return None
        return sp.q, sp.thrust

    @property
    def plant(self) -> Plant:
        """The simulated vehicle (ENU/FLU, the paper's frames)."""
        return self._plant

    def reset_integrators(self) -> None:
        """Zero the rate and velocity integrators (PX4 does on arming and before takeoff)."""
        self._rate.reset_integral()
        self._pos.reset_integral()

    def set_pose(self, pos_ned_m: tuple[float, float, float], yaw_rad: float = 0.0,
                 vel_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        """Put the vehicle level at a pose: airborne (rotors at hover, not landed) above the
        ground, resting (rotors stopped, landed) on it. Controllers are reset."""
        pos = _vec3(pos_ned_m, "pos_ned_m", allow_nan=False)
        vel = _vec3(vel_ned_m_s, "vel_ned_m_s", allow_nan=False)
        yaw = _scalar(yaw_rad, "yaw_rad", allow_nan=False)
        if pos[2] > self._home_ned[2]:
            raise ValueError(f"pos_ned_m {list(pos)} is below the ground "
                             f"(down {self._home_ned[2]} m)")
        x = list(hover_state(frames.ned_to_enu(pos), float(frames.yaw_ned_to_enu(yaw))))
        x[3:6] = frames.ned_to_enu(vel).tolist()
        self._place(x)

    def step(self, dt_s: float, request: ControlRequest) -> None:
        """Advance dt_s of simulated time under ``request`` (plant steps of PLANT_DT_S)."""
        if type(dt_s) is not float or dt_s != self._dt_checked:
            self._check_dt(dt_s)
        n, h = self._n_h
        if request is self._req and not self._idle:
            idle = False  # the request flying now: checked when it was accepted
        else:
            idle = self._take(request)
        plant = self._plant
        due, est_due = self._inner_due, self._est_due
        world = self.world
        for _ in range(n):
            self._since_est += h
            if self._since_est >= est_due:
                self._since_est = 0.0
                self._estimate()
            if not idle:
                self._since_inner += h
                self._since_pos += h
                if self._since_inner >= due:
                    self._inner()
            world.step()
            plant.advance(h)
            self._t += h
            self._k += 1
            if plant.ground_contact:
                self._ground_t = self._t
            if self._noise and self._k % _NOISE_BLOCK == 0:
                self._noise_block = self._rng.standard_normal((_NOISE_BLOCK, 6))
        self._state = None

    @property
    def state(self) -> FlightState:
        """The current state; built on first access after a step (tens of microseconds: read it
        at telemetry rates, use ``landed``/``t_s`` for per-step checks)."""
        if self._state is None:
            self._state = self._build_state()
        return self._state

    # --- internals ----------------------------------------------------------------------------

    def _check_dt(self, dt_s: float) -> None:
        """Validate a step length; remember it and its split into plant steps."""
        if isinstance(dt_s, bool) or not isinstance(dt_s, (int, float)) \
                or not math.isfinite(dt_s) or not 0.0 < dt_s <= MAX_STEP_S:
            raise ValueError(f"dt_s must be a number in (0, {MAX_STEP_S}] s, got {dt_s!r}")
        n = max(1, math.ceil(dt_s / PLANT_DT_S - 1e-9))
        self._n_h = (n, dt_s / n)
        self._dt_checked = dt_s if type(dt_s) is float else math.nan

    def _take(self, request: ControlRequest) -> bool:
        """A request other than the one flying: checked whole before anything moves, then
        made current (arming or idling the controllers as needed). True: idle."""
        if not isinstance(request, (Idle, AttitudeTarget, PositionTarget)):
            raise TypeError(f"request must be Idle, AttitudeTarget or PositionTarget, got "
                            f"{type(request).__name__}")
        idle = isinstance(request, Idle)
        att_sp = pos_sp = None
        if not idle and (self._idle or request is not self._req):
            if isinstance(request, PositionTarget):
                pos_sp = _parse_position(request, self._gains)
            else:
                att_sp = _parse_attitude(request)  # type: ignore[arg-type]
        if idle:
            if not self._idle:
                self._go_idle()
        elif self._idle:
            self._arm()
        if att_sp is not None or pos_sp is not None:
            self._accept(request, att_sp, pos_sp)
        return idle

    def _place(self, x: list[float]) -> None:
        params, est_rng, events = self._est_args
        self._estimator = Estimator(params, est_rng, events, rate_hz=ESTIMATOR_HZ)
        self._since_est = 0.0
        airborne = x[2] > self._ground_z + 1e-9
        self._ground_t = math.nan if airborne else self._t
        hover_force = self.vehicle.mass_kg * self._g / 4.0
        self._plant.set_state(x, [hover_force if airborne else 0.0] * 4)
        self._estimate()
        self._idle = not airborne
        self._thrust = self.hover_thrust_norm if airborne else 0.0
        self._land.force(not airborne)
        self._reset_controllers()
        self._state = None

    def _reset_controllers(self) -> None:
        self.reset_integrators()
        self._rate.set_saturation(_NO_SATURATION, _NO_SATURATION)
        self._since_inner = self._inner_period  # the next armed step runs the loops at once
        self._since_pos = self._pos_period
        self._rates_prev: Vec3 | None = None
        self._ang_acc: Vec3 = (0.0, 0.0, 0.0)
        self._req: object = None
        self._att_sp: _AttSp | None = None
        self._pos_sp: PositionSetpoint | None = None
        self._traj_vz = math.nan

    def _go_idle(self) -> None:
        self._idle = True
        self._thrust = 0.0
        self._plant.command((0.0, 0.0, 0.0, 0.0))
        self._land.force(True)
        self._reset_controllers()

    def _arm(self) -> None:
        self._idle = False
        self._reset_controllers()

    def _accept(self, request: object, att_sp: _AttSp | None, pos_sp: PositionSetpoint | None) -> None:
        """Make a checked request current; entering position control resets its integrators
        and runs it at once."""
        if pos_sp is not None and self._pos_sp is None:
            self._pos.reset_integral()
            self._since_pos = self._pos_period
        self._req = request
        self._pos_sp = pos_sp
        if att_sp is not None:
            self._att_sp = att_sp

    def _estimate(self) -> Estimate:
        """Run the estimator on the truth (at ESTIMATOR_HZ); the loops and telemetry use it."""
        x = self._plant.x_tuple
        # frames.euler_ned_frd_from_euler_enu, written out
        est = self._estimator.update(self._t, (x[1], x[0], -x[2]), (x[4], x[3], -x[5]),
                                     (x[6], -x[7], _HALF_PI - x[8]), (x[9], -x[10], -x[11]))
        self._est = est
        return est

    def _inner(self) -> None:
        """One cycle of the inner loops (and the position loop when due), on the estimate."""
        dt = self._since_inner
        self._since_inner = 0.0
        est = self._est
        q_now = est.q_ned_frd
        rx, ry, rz = est.rates_frd_rad_s
        rates = (rx, ry, rz)
        if self._rates_prev is not None:  # filtered derivative of the gyro (rate D term)
            a = dt / (dt + _DGYRO_TAU_S)
            (px, py, pz), (ax, ay, az) = self._rates_prev, self._ang_acc
            self._ang_acc = (ax + a * ((rx - px) / dt - ax), ay + a * ((ry - py) / dt - ay),
                             az + a * ((rz - pz) / dt - az))
        self._rates_prev = rates
        position_mode = self._pos_sp is not None
        if position_mode and self._since_pos >= self._pos_due:
            self._att_sp = self._position_loop(est, self._since_pos)
            self._since_pos = 0.0
        sp = self._att_sp
        assert sp is not None
        land = self._land
        landed = land.landed.state or land.maybe_landed.state
        if sp.q is None:  # rates mode; a NaN axis holds its current rate
            sx, sy, sz = sp.rates
            rate_sp = (sx if math.isfinite(sx) else rx, sy if math.isfinite(sy) else ry,
                       sz if math.isfinite(sz) else rz)
        else:
            rate_sp = self._att.update(q_now, sp.q, sp.yawspeed)
        torque = self._rate.update(rates, rate_sp, self._ang_acc, dt, landed)
        self._actuate(sp.thrust, torque)
        self._detect_landing(est, position_mode)

    def _actuate(self, thrust: float, torque_frd: Vec3) -> None:
        """Normalized thrust and torques -> u (Eqs. 10-13) -> the mixer; saturation feedback."""
        self._thrust = thrust
        tx, ty, tz = torque_frd  # FRD -> FLU: (x, -y, -z), as frames.frd_to_flu
        s0, s1, s2 = self._u_per_torque
        u = (thrust * self._u1_per_thrust, tx * s0, -ty * s1, -tz * s2)
        plant = self._plant
        plant.command(u)
        if not plant.saturated:
            self._rate.set_saturation(_NO_SATURATION, _NO_SATURATION)
            return
        ach = plant.u_allocated.tolist()
        lx, ly, lz = ach[1] - u[1], u[2] - ach[2], u[3] - ach[3]  # FLU -> FRD
        ex, ey, ez = 1e-6 * s0, 1e-6 * s1, 1e-6 * s2
        # achieved below the request: no more positive torque to give on that axis
        self._rate.set_saturation((lx < -ex, ly < -ey, lz < -ez), (lx > ex, ly > ey, lz > ez))

    def _position_loop(self, est: Estimate, dt: float) -> _AttSp:
        """PX4 mc_pos_control: the setpoint -> an attitude setpoint and collective thrust."""
        sp = self._pos_sp
        assert sp is not None
        g = self._gains
        acc = est.acc_ned_m_s2  # EKF2's bias-corrected acceleration, as mc_pos_control reads
        if acc[0] != acc[0]:  # NaN: the truth preset, whose acceleration is the plant's
            ae, an, au = self._plant.accel_enu_m_s2
            acc = (an, ae, -au)
        pos, vel = est.pos_ned_m, est.vel_ned_m_s
        yaw = est.yaw_rad
        yaw_sp = sp.yaw if math.isfinite(sp.yaw) else yaw
        yawspeed = sp.yawspeed if math.isfinite(sp.yawspeed) else 0.0
        land = self._land
        vel_sp = self._pos.velocity_setpoint(pos, sp)
        self._traj_vz = sp.vel[2]
        if land.landed.state:
            want_takeoff = ((math.isfinite(sp.pos[2]) and sp.pos[2] < pos[2] - TAKEOFF_MIN_ALT_M)
                            or (math.isfinite(sp.vel[2]) and sp.vel[2] < -TAKEOFF_MIN_VZ_M_S)
                            or (math.isfinite(sp.acc[2]) and sp.acc[2] < -TAKEOFF_MIN_VZ_M_S))
            if not want_takeoff:  # stay on the ground at idle (PX4: not taking off)
                self._pos.reset_integral()
                return _AttSp(body_z_to_attitude((0.0, 0.0, 1.0), yaw), (0.0, 0.0, 0.0),
                              math.nan, 0.0)
        flying = not land.landed.state
        thr = self._pos.thrust(vel_sp, vel, acc, sp.acc, dt, g.mpc_thr_hover,
                               g.mpc_thr_min if flying else 0.0, integrate=flying)
        if land.maybe_landed.state and flying:
            thr = (0.0, 0.0, 0.0)  # maybe landed: thrust off, let the detector confirm
        elif land.ground_contact.state and flying:
            thr = (0.0, 0.0, thr[2])  # ground contact: no horizontal thrust (no tipping over)
            self._pos.vel_int[0] = self._pos.vel_int[1] = 0.0
        coll = math.sqrt(thr[0] * thr[0] + thr[1] * thr[1] + thr[2] * thr[2])
        q_sp = body_z_to_attitude((-thr[0], -thr[1], -thr[2]) if coll > 0.0
                                   else (0.0, 0.0, 1.0), yaw_sp)
        return _AttSp(q_sp, (0.0, 0.0, 0.0), yawspeed, min(coll, 1.0))

    def _detect_landing(self, est: Estimate, position_mode: bool) -> None:
        plant = self._plant
        ax, ay, az = plant.accel_enu_m_s2
        f = math.sqrt(ax * ax + ay * ay + (az + self._g) ** 2)
        vn, ve, vd = est.vel_ned_m_s
        rx, ry, _ = est.rates_frd_rad_s
        self._land.update(self._t, True, self._thrust, self._gains, position_mode,
                          self._traj_vz if position_mode else math.nan, abs(vd),
                          math.hypot(vn, ve), math.hypot(rx, ry), math.nan, f)

    def _build_state(self) -> FlightState:
        plant = self._plant
        x = plant.x_tuple
        ax, ay, az = plant.accel_enu_m_s2
        az += self._g
        # the specific force in FRD: flu_to_frd(R_enu_flu(phi, theta, psi)^T a), written out
        cf, sf = math.cos(x[6]), math.sin(x[6])
        ct, st = math.cos(x[7]), math.sin(x[7])
        cp, sp = math.cos(x[8]), math.sin(x[8])
        fx = ct * cp * ax + ct * sp * ay - st * az
        fy = -((sf * st * cp - cf * sp) * ax + (sf * st * sp + cf * cp) * ay + sf * ct * az)
        fz = -((cf * st * cp + sf * sp) * ax + (cf * st * sp - sf * cp) * ay + cf * ct * az)
        est = self._est
        battery = self.world.battery
        rx, ry, rz = est.rates_frd_rad_s
        if self._noise:
            assert self._noise_block is not None
            n0, n1, n2, n3, n4, n5 = self._noise_block[self._k % _NOISE_BLOCK].tolist()
            rx, ry, rz = (rx + GYRO_NOISE_RAD_S * n0, ry + GYRO_NOISE_RAD_S * n1,
                          rz + GYRO_NOISE_RAD_S * n2)
            fx, fy, fz = (fx + ACCEL_NOISE_M_S2 * n3, fy + ACCEL_NOISE_M_S2 * n4,
                          fz + ACCEL_NOISE_M_S2 * n5)
        return FlightState(
            t_s=self._t,
            pos_ned_m=np.array(est.pos_ned_m),
            vel_ned_m_s=np.array(est.vel_ned_m_s),
            q_ned_frd=np.array(est.q_ned_frd),
            rates_frd_rad_s=np.array((rx, ry, rz)),
            specific_force_frd_m_s2=np.array((fx, fy, fz)),
            thrust_norm=self._thrust,
            motor_cmd=plant.force_cmd_n / self._f_max,
            landed=self._land.landed.state,
            ground_contact=plant.ground_contact,
            height_agl_m=x[2] - self._ground_z,
            estimate_t_s=est.t_s,
            reset_counter=est.reset_counter,
            heading_valid=est.heading_valid,
            battery_v=battery.voltage_v,
            battery_a=battery.current_a,
            battery_consumed_mah=battery.consumed_mah,
            battery_soc=battery.soc,
            estimate=est,
        )
