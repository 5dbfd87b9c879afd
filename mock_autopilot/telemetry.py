"""Telemetry: PX4's onboard-link streams, scheduled on simulated time, and on-request messages.

Default rates are PX4's for a link in mode "onboard" (notes/px4-offboard.md section 3.1); each can
be changed with SET_MESSAGE_INTERVAL (-1 disables, 0 restores the default). Fields are filled as
PX4's streams/*.hpp fill them (section 3.2). Timestamps are simulated time since boot. Global
positions come from a flat-earth projection of the local NED position about the --home origin
(the EKF origin; PX4's map projection reduces to it over a few km). A message is built only when
its stream is due; builders read the state's floats and attitude, computed once per state.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavio import Px4Mode
from mavio.messages import MAVLINK_MSG_ID_PROTOCOL_VERSION, MAVLink_protocol_version_message
from mavio.px4 import PX4_ONBOARD_RATES_HZ
from mock_autopilot.flight import AttitudeTarget, FlightState
from mock_autopilot.position_control import body_z_to_attitude
from mock_autopilot.vehicle import ACCEPTED, DENIED, FAILED, Vehicle

M = mavlink2
EARTH_RADIUS_M = 6371000.0  #: PX4 CONSTANTS_RADIUS_OF_EARTH
MAG_NED_GAUSS_FLOATS = (0.21, 0.01, 0.43)  #: about Zurich (SIH's default location)
MAG_NED_GAUSS = np.array(MAG_NED_GAUSS_FLOATS)
#: ODOMETRY's covariances of the truth preset (no filter): 1e-4 on the diagonal of the upper
#: triangle, NaN (unknown) elsewhere; a filter's come from its covariance (_odometry)
_ODOMETRY_COVARIANCE = tuple(1e-4 if i in (0, 6, 11, 15, 18, 20) else math.nan
                             for i in range(21))
_DIAGONAL = (0, 6, 11, 15, 18, 20)  #: the diagonal of a 6x6 upper triangle, row-major
#: ESTIMATOR_STATUS.flags of a healthy EKF2 with GNSS (attitude, velocity, relative and absolute
#: position, predicted too) and without (no absolute horizontal position)
_EKF_FLAGS_GNSS = (M.ESTIMATOR_ATTITUDE | M.ESTIMATOR_VELOCITY_HORIZ | M.ESTIMATOR_VELOCITY_VERT
                   | M.ESTIMATOR_POS_HORIZ_REL | M.ESTIMATOR_POS_HORIZ_ABS
                   | M.ESTIMATOR_POS_VERT_ABS | M.ESTIMATOR_PRED_POS_HORIZ_REL
                   | M.ESTIMATOR_PRED_POS_HORIZ_ABS)
_EKF_FLAGS_LOCAL = _EKF_FLAGS_GNSS & ~(M.ESTIMATOR_POS_HORIZ_ABS | M.ESTIMATOR_PRED_POS_HORIZ_ABS)
UINT16_MAX = 65535
#: PX4's ATTITUDE_TARGET stream: with no new attitude setpoint for this long, a new rates
#: setpoint sends the last attitude setpoint again (streams/ATTITUDE_TARGET.hpp, 500 ms)
ATTITUDE_TARGET_STALE_S = 0.5
_ATTITUDE_TARGET_ID = M.MAVLINK_MSG_ID_ATTITUDE_TARGET

DEFAULT_RATES_HZ = PX4_ONBOARD_RATES_HZ

#: AUTOPILOT_VERSION.capabilities: PX4's (Mavlink::send_autopilot_capabilities) less what the
#: mock does not implement (FTP, SET_ACTUATOR_TARGET, FLIGHT_TERMINATION).
CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)
MISSION_STATUS_PERIOD_S = 1.0  #: PX4's mission manager: MISSION_CURRENT at its slow rate
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 0xFF  #: reported as PX4 v1.15.0 release

#: SYS_STATUS sensor bits (MAV_SYS_STATUS_SENSOR).
SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
           | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_BATTERY)
PREARM = M.MAV_SYS_STATUS_PREARM_CHECK
EXTENSION_USED = M.MAV_SYS_STATUS_EXTENSION_USED


@dataclass(frozen=True, slots=True)
class GeoOrigin:
    """The local NED origin on the globe (--home LAT,LON,ALT; altitude AMSL)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_amsl_m: float = 488.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lat_deg) and -89.0 <= self.lat_deg <= 89.0):
            raise ValueError(f"home latitude must be in [-89, 89] deg, got {self.lat_deg!r}")
        if not (math.isfinite(self.lon_deg) and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"home longitude must be in [-180, 180] deg, got {self.lon_deg!r}")
        if not (math.isfinite(self.alt_amsl_m) and -500.0 <= self.alt_amsl_m <= 9000.0):
            raise ValueError(f"home altitude must be in [-500, 9000] m, got {self.alt_amsl_m!r}")

    def local(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> np.ndarray:
        """The local NED position of a geodetic one (flat earth; geodetic's inverse)."""
        north = math.radians(lat_deg - self.lat_deg) * EARTH_RADIUS_M
        east = math.radians(lon_deg - self.lon_deg) * EARTH_RADIUS_M * math.cos(
            math.radians(self.lat_deg))
        return np.array([north, east, self.alt_amsl_m - alt_amsl_m])

    def geodetic(self, pos_ned_m: np.ndarray) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_amsl_m) of a local NED position (flat earth)."""
        lat = self.lat_deg + math.degrees(float(pos_ned_m[0]) / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(
            float(pos_ned_m[1]) / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))))
        return lat, lon, self.alt_amsl_m - float(pos_ned_m[2])


@dataclass(slots=True)
class _Stream:
    msg_id: int
    default_interval_s: float
    interval_s: float | None  #: None = disabled
    next_due_s: float


def _clamp_int(value: float, lo: int, hi: int) -> int:
    return int(min(max(round(value), lo), hi))


class Streams:
    """One link's streams: PX4 configures them per link (its mode's defaults, then
    SET_MESSAGE_INTERVAL on that link alone)."""

    def __init__(self, telemetry: Telemetry, rates_hz: dict[int, float]) -> None:
        self.telemetry = telemetry
        self.streams: dict[int, _Stream] = {
            mid: _Stream(mid, 1.0 / hz, 1.0 / hz, 0.0) for mid, hz in rates_hz.items()}
        self.next_due_s = 0.0
        #: the builders of this link's streams: the telemetry's, with ATTITUDE_TARGET gated by
        #: what this link has sent (PX4's stream subscribes per link)
        self.builders = dict(telemetry._builders)
        self.builders[_ATTITUDE_TARGET_ID] = self._attitude_target
        self._att_seen, self._att_seen_t, self._rates_seen = 0, 0.0, 0

    def _attitude_target(self, s: FlightState, t_s: float) -> Any:
        """ATTITUDE_TARGET as PX4's stream sends it (streams/ATTITUDE_TARGET.hpp,
        MavlinkStreamAttitudeTarget::send): when the attitude setpoint was published since
        this link last sent it; else, with none for ATTITUDE_TARGET_STALE_S, when a rates
        setpoint was (the last attitude setpoint again); never before the first attitude
        setpoint (get_size is 0 until the topic is advertised). Stamped with the setpoint's
        time."""
        v = self.telemetry.vehicle
        seq = v.attitude_setpoint_seq
        if seq == 0:
            return None
        if seq != self._att_seen:
            self._att_seen, self._att_seen_t = seq, v.attitude_setpoint_t
        elif not (t_s - self._att_seen_t > ATTITUDE_TARGET_STALE_S and (
                v.attitude_control_running or v.rates_setpoint_seq != self._rates_seen)):
            return None
        self._rates_seen = v.rates_setpoint_seq
        return self.telemetry._attitude_target(s, self._att_seen_t)

    # -- rates ------------------------------------------------------------------------------

    def set_interval(self, msg_id: int, interval_us: float) -> int:
        """SET_MESSAGE_INTERVAL: -1 disables, 0 restores the default, > 0 sets (µs), as PX4's
        MavlinkReceiver::set_message_interval (which refuses HEARTBEAT)."""
        if not math.isfinite(interval_us) or interval_us < -1:
            return DENIED
        if not self.telemetry.can_build(msg_id):
            return FAILED  # PX4: no such stream
        if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            return FAILED  # PX4 set_message_interval: HEARTBEAT is neither stopped nor changed
        t = self.telemetry.vehicle.t_s
        stream = self.streams.get(msg_id)
        if stream is None:
            stream = self.streams[msg_id] = _Stream(msg_id, math.inf, None, t)
        if interval_us == -1:
            stream.interval_s = None
        elif interval_us == 0:
            stream.interval_s = stream.default_interval_s if math.isfinite(
                stream.default_interval_s) else None
        else:
            stream.interval_s = max(interval_us * 1e-6, 1e-3)
        stream.next_due_s = t
        self.next_due_s = t
        return ACCEPTED

    def interval_us(self, msg_id: int) -> int:
        """MESSAGE_INTERVAL.interval_us as PX4 answers it: 0 for a stream not on the link
        (never configured, or stopped), else its interval in µs."""
        stream = self.streams.get(msg_id)
        if stream is None or stream.interval_s is None:
            return 0
        return int(round(stream.interval_s * 1e6))

    def rate_hz(self, msg_id: int) -> float:
        stream = self.streams.get(msg_id)
        return 0.0 if stream is None or stream.interval_s is None else 1.0 / stream.interval_s

    def snapshot(self, t_s: float) -> list[Any]:
        """One message of every stream on the link at t_s, the schedules unchanged (a
        lockstepped mock's boot hold answers a first contact with them)."""
        tel = self.telemetry
        out = [self.builders[st.msg_id](tel.vehicle.state, t_s)
               for st in self.streams.values() if st.interval_s is not None]
        return [m for m in out if m is not None]

    def due(self, t_s: float) -> list[Any]:
        """The messages due at sim time t_s (at most one per stream per call)."""
        out: list[Any] = []
        tel = self.telemetry
        builders = self.builders
        state = tel.vehicle.state
        soonest = math.inf
        for stream in self.streams.values():
            interval = stream.interval_s
            if interval is None:
                continue
            due = stream.next_due_s
            if due <= t_s:
                msg = builders[stream.msg_id](state, t_s)
                if msg is not None:
                    out.append(msg)
                due += interval
                if due <= t_s:  # fell behind: do not burst to catch up
                    due = t_s + interval
                stream.next_due_s = due
            if due < soonest:
                soonest = due
        self.next_due_s = soonest
        return out


class Telemetry:
    """Builds the messages and says which are due; the runner sends them."""

    def __init__(self, vehicle: Vehicle, origin: GeoOrigin, *, mav_type: int,
                 sysid: int, rates_hz: dict[int, float] | None = None) -> None:
        self.vehicle = vehicle
        #: the world's clock as a message is handled, if not its time (MockAutopilot)
        self.clock_s: Callable[[], float] | None = None
        self.origin = origin
        self.mav_type = mav_type
        self.sysid = sysid
        self._mission_status_due_s = 0.0
        self._reached_seen, self._reached_repeats = -1, 0
        self._builders: dict[int, Callable[[FlightState, float], Any]] = {
            M.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            M.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            M.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            M.MAVLINK_MSG_ID_HIGHRES_IMU: self._highres_imu,
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position_int,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position_ned,
            M.MAVLINK_MSG_ID_ODOMETRY: self._odometry,
            M.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw_int,
            M.MAVLINK_MSG_ID_ESTIMATOR_STATUS: self._estimator_status,
            M.MAVLINK_MSG_ID_TIMESYNC: self._timesync_request,
            M.MAVLINK_MSG_ID_ALTITUDE: self._altitude,
            M.MAVLINK_MSG_ID_ATTITUDE_TARGET: self._attitude_target,
            M.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            M.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
            MAVLINK_MSG_ID_PROTOCOL_VERSION: self._protocol_version,
            M.MAVLINK_MSG_ID_MISSION_CURRENT: self._mission_current,
        }
        self._att_of: FlightState | None = None
        self._att: tuple[Rot, float, float, float] = (((1.0, 0.0, 0.0),) * 3, 0.0, 0.0, 0.0)
        self._floats_of: FlightState | None = None
        self._floats: _StateFloats = ((0.0,) * 3, (0.0,) * 3, (1.0, 0.0, 0.0, 0.0), (0.0,) * 3,
                                      (0.0,) * 3)
        #: the primary link's streams; ``current`` is the link whose request is being handled
        self.primary = Streams(self, DEFAULT_RATES_HZ if rates_hz is None else rates_hz)
        self.current = self.primary

    @property
    def streams(self) -> dict[int, _Stream]:
        return self.primary.streams

    @property
    def next_due_s(self) -> float:
        return self.primary.next_due_s

    def set_interval(self, msg_id: int, interval_us: float) -> int:
        """SET_MESSAGE_INTERVAL on the link being served (Streams.set_interval)."""
        return self.current.set_interval(msg_id, interval_us)

    def interval_us(self, msg_id: int) -> int:
        return self.current.interval_us(msg_id)

    def rate_hz(self, msg_id: int) -> float:
        return self.current.rate_hz(msg_id)

    def due(self, t_s: float) -> list[Any]:
        """The primary link's messages due at sim time t_s."""
        return self.primary.due(t_s)

    def can_build(self, msg_id: int) -> bool:
        return msg_id in self._builders

    def _attitude_of(self, s: FlightState) -> tuple[Rot, float, float, float]:
        """(R_ned_frd as rows, roll, pitch, yaw) of a state, computed once per state:
        frames.rot_from_quat and frames.euler_from_rot on floats."""
        if s is not self._att_of:
            w, x, y, z = self._floats_of_state(s)[2]
            n = math.sqrt(w * w + x * x + y * y + z * z)
            if not math.isfinite(n) or n < 1e-9:
                raise ValueError(f"quaternion must be finite and non-zero, got {[w, x, y, z]}")
            w, x, y, z = w / n, x / n, y / n, z / n
            r20 = 2 * (x * z - w * y)
            rot = ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
                   (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
                   (r20, 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))
            pitch = -math.asin(max(-1.0, min(1.0, r20)))
            self._att = (rot, math.atan2(rot[2][1], rot[2][2]), pitch,
                         math.atan2(rot[1][0], rot[0][0]))
            self._att_of = s
        return self._att

    def _floats_of_state(self, s: FlightState) -> _StateFloats:
        """(pos, vel, q, rates, specific force) of a state as floats, once per state."""
        if s is not self._floats_of:
            self._floats = (_floats(s.pos_ned_m), _floats(s.vel_ned_m_s), _floats(s.q_ned_frd),
                            _floats(s.rates_frd_rad_s), _floats(s.specific_force_frd_m_s2))
            self._floats_of = s
        return self._floats

    # -- output -----------------------------------------------------------------------------

    def statustexts(self) -> list[Any]:
        """STATUSTEXT for everything the vehicle has said since the last call, and its mission
        progress as it happens: MISSION_ITEM_REACHED and MISSION_CURRENT (for every link)."""
        v = self.vehicle
        texts, events = v.outbox, v.mission_events
        if not texts and not events:
            return []
        v.outbox, v.mission_events = [], []
        out: list[Any] = [M.MAVLink_statustext_message(s.severity,
                                                       s.text.encode("ascii", "replace"), 0, 0)
                          for s in texts]
        for kind, seq in events:
            out.append(M.MAVLink_mission_item_reached_message(seq) if kind == "reached" else
                       self._mission_current_of(seq))
        return out

    @property
    def mission_status_due_s(self) -> float:
        """The sim time of the next mission_status() message."""
        return self._mission_status_due_s

    def mission_status(self) -> list[Any]:
        """What PX4's mission manager sends at its slow rate, for every link: MISSION_CURRENT
        every second, and the last item reached again, ten times."""
        v = self.vehicle
        out: list[Any] = []
        if v.t_s >= self._mission_status_due_s:
            self._mission_status_due_s = v.t_s + MISSION_STATUS_PERIOD_S
            out.append(self._mission_current_of(v.mission_current))
            if v.mission_reached != self._reached_seen:
                self._reached_seen, self._reached_repeats = v.mission_reached, 0
            if v.legs and v.mission_reached >= 0 and self._reached_repeats < 10:
                self._reached_repeats += 1
                out.append(M.MAVLink_mission_item_reached_message(v.mission_reached))
        return out

    def _mission_current_of(self, seq: int) -> Any:
        """MISSION_CURRENT as PX4 (MavlinkMissionManager): total UINT16_MAX without a mission;
        the state NOT_STARTED until an item is reached, then COMPLETE once the last is done,
        else ACTIVE in MISSION, PAUSED in HOLD and UNKNOWN otherwise."""
        v = self.vehicle
        n = len(v.legs)
        state = M.MISSION_STATE_UNKNOWN
        if n:
            if v.mission_reached < 0:
                state = M.MISSION_STATE_NOT_STARTED
            elif v.mission_finished:
                state = M.MISSION_STATE_COMPLETE
            elif v.nav_state == Px4Mode.MISSION:
                state = M.MISSION_STATE_ACTIVE
            elif v.nav_state == Px4Mode.HOLD:
                state = M.MISSION_STATE_PAUSED
        return M.MAVLink_mission_current_message(
            min(seq, max(n - 1, 0)), n if n else UINT16_MAX, state, 0)

    def _mission_current(self, s: FlightState, t: float) -> Any:
        return self._mission_current_of(self.vehicle.mission_current)

    def build(self, msg_id: int) -> Any | None:
        """One message on request (REQUEST_MESSAGE); None if it cannot be produced."""
        builder = self._builders.get(msg_id)
        if builder is None:
            return None
        return builder(self.vehicle.state, self.vehicle.t_s)

    # -- builders ---------------------------------------------------------------------------

    def heartbeat(self) -> Any:
        v = self.vehicle
        return M.MAVLink_heartbeat_message(self.mav_type, M.MAV_AUTOPILOT_PX4, v.base_mode,
                                           v.custom_mode, v.system_status, 3)

    def _heartbeat(self, s: FlightState, t: float) -> Any:
        return self.heartbeat()

    def _sys_status(self, s: FlightState, t: float) -> Any:
        sensors = SENSORS | PREARM | EXTENSION_USED
        health = SENSORS | EXTENSION_USED | (PREARM if self.vehicle.armable else 0)
        mv, ca, remaining = self._battery(s)
        return M.MAVLink_sys_status_message(
            sensors, sensors, health, 250, mv, ca, remaining, 0, 0, 0, 0, 0, 0, 0, 0, 0)

    def _extended_sys_state(self, s: FlightState, t: float) -> Any:
        return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED,
                                                    self.vehicle.landed_state)

    def _attitude(self, s: FlightState, t: float) -> Any:
        t = _sampled(s, t)
        _, roll, pitch, yaw = self._attitude_of(s)
        r = self._floats_of_state(s)[3]
        return M.MAVLink_attitude_message(_ms(t), roll, pitch, yaw, r[0], r[1], r[2])

    def _attitude_quaternion(self, s: FlightState, t: float) -> Any:
        t = _sampled(s, t)
        _, _, q, r, _ = self._floats_of_state(s)
        return M.MAVLink_attitude_quaternion_message(
            _ms(t), q[0], q[1], q[2], q[3], r[0], r[1], r[2], [0.0, 0.0, 0.0, 0.0])

    def _highres_imu(self, s: FlightState, t: float) -> Any:
        (r0, r1, r2) = self._attitude_of(s)[0]
        m0, m1, m2 = MAG_NED_GAUSS_FLOATS  # R^T mag
        mag_frd = (r0[0] * m0 + r1[0] * m1 + r2[0] * m2, r0[1] * m0 + r1[1] * m1 + r2[1] * m2,
                   r0[2] * m0 + r1[2] * m1 + r2[2] * m2)
        p, _, _, g, a = self._floats_of_state(s)
        alt = self.origin.alt_amsl_m - p[2]
        pressure_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
        return M.MAVLink_highres_imu_message(
            _us(t), a[0], a[1], a[2], g[0], g[1], g[2], mag_frd[0], mag_frd[1], mag_frd[2],
            pressure_hpa, 0.0, alt, 25.0, 0x1BFF, 0)

    def _global_position_int(self, s: FlightState, t: float) -> Any:
        p, v, _, _, _ = self._floats_of_state(s)
        lat, lon, alt = self.origin.geodetic(p)
        rel = float(self.vehicle.home_pos_ned_m[2]) - p[2]
        hdg = _clamp_int((math.degrees(self._attitude_of(s)[3]) % 360.0) * 100.0, 0, 35999)
        return M.MAVLink_global_position_int_message(
            _ms(t), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
            int(round(rel * 1000)), _clamp_int(v[0] * 100, -32768, 32767),
            _clamp_int(v[1] * 100, -32768, 32767), _clamp_int(v[2] * 100, -32768, 32767), hdg)

    def _local_position_ned(self, s: FlightState, t: float) -> Any:
        t = _sampled(s, t)
        p, v, _, _, _ = self._floats_of_state(s)
        return M.MAVLink_local_position_ned_message(_ms(t), p[0], p[1], p[2], v[0], v[1], v[2])

    def _odometry(self, s: FlightState, t: float) -> Any:
        t = _sampled(s, t)
        p, v, q, r, _ = self._floats_of_state(s)
        pose_cov, vel_cov = list(_ODOMETRY_COVARIANCE), list(_ODOMETRY_COVARIANCE)
        est = s.estimate
        if est is not None and est.pos_var_ned_m2[0] > 0.0:  # the filter's (EKF2::PublishOdometry)
            gyro_var = est.rates_var_rad2_s2
            for i, var in zip(_DIAGONAL, (*est.pos_var_ned_m2, *est.att_var_rad2)):
                pose_cov[i] = var
            for i, var in zip(_DIAGONAL, (*est.vel_var_ned_m2_s2, gyro_var, gyro_var, gyro_var)):
                vel_cov[i] = var
        # PX4 v1.14+ (mavlink_odometry.hpp): frame LOCAL_NED with a heading reference, else
        # LOCAL_FRD; reset_counter is the sum of EKF2's position and heading reset counters
        frame = M.MAV_FRAME_LOCAL_NED if s.heading_valid else M.MAV_FRAME_LOCAL_FRD
        return M.MAVLink_odometry_message(
            _us(t), frame, M.MAV_FRAME_LOCAL_NED, p[0], p[1], p[2],
            [q[0], q[1], q[2], q[3]], v[0], v[1], v[2], r[0], r[1], r[2], pose_cov, vel_cov,
            s.reset_counter & 0xFF, M.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)

    def _gps_raw_int(self, s: FlightState, t: float) -> Any:
        """The receiver's latest fix, not the estimate (PX4's GPS_RAW_INT is sensor_gps): its
        time, fix type, reported accuracies and DOPs; none without a receiver."""
        fix = None if s.estimate is None else s.estimate.gps
        if fix is None:
            return None
        p, v = fix.pos_ned_m, fix.vel_ned_m_s
        lat, lon, alt = self.origin.geodetic(p)
        speed = math.hypot(v[0], v[1])
        cog = _clamp_int(math.degrees(math.atan2(v[1], v[0]) % (2 * math.pi))
                         * 100.0, 0, 35999) if speed > 0.2 else 65535
        return M.MAVLink_gps_raw_int_message(
            _us(max(fix.t_s, 0.0)), fix.fix_type, int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round(alt * 1000)), _clamp_int(fix.hdop * 100.0, 0, 65534),
            _clamp_int(fix.vdop * 100.0, 0, 65534), _clamp_int(speed * 100, 0, 65534), cog,
            fix.satellites, int(round(alt * 1000)), _clamp_int(fix.h_acc_m * 1000.0, 0, 2**31),
            _clamp_int(fix.v_acc_m * 1000.0, 0, 2**31), _clamp_int(fix.s_acc_m_s * 1000.0, 0, 2**31),
            0, 0)

    def _estimator_status(self, s: FlightState, t: float) -> Any:
        """EKF2's health (PX4's ESTIMATOR_STATUS stream): the innovation test ratios and the
        position accuracy of the filter; the truth preset reports zeros."""
        est = s.estimate
        if est is None:
            return None
        st = est.status
        flags = _EKF_FLAGS_GNSS if est.gps is not None else _EKF_FLAGS_LOCAL
        if est.gps is not None and (st.pos_horiz_ratio > 1.0 or st.vel_ratio > 1.0):
            flags |= M.ESTIMATOR_GPS_GLITCH  # the GNSS innovations beyond their gates
        return M.MAVLink_estimator_status_message(
            _us(_sampled(s, t)), flags, st.vel_ratio, st.pos_horiz_ratio, st.pos_vert_ratio,
            st.mag_ratio, 0.0, 0.0, st.pos_horiz_accuracy_m, st.pos_vert_accuracy_m)

    def _timesync_request(self, s: FlightState, t: float) -> Any:
        return M.MAVLink_timesync_message(0, _ns(t))

    def timesync_reply(self, ts1: int) -> Any:
        """tc1: the boot clock as the request is handled (PX4 stamps it on arrival; the
        runner's clock_s gives the time between two batches of a free-running world)."""
        t_s = self.vehicle.t_s if self.clock_s is None else self.clock_s()
        return M.MAVLink_timesync_message(_ns(t_s), ts1)

    def _altitude(self, s: FlightState, t: float) -> Any:
        z = self._floats_of_state(s)[0][2]
        amsl = self.origin.alt_amsl_m - z
        rel = float(self.vehicle.home_pos_ned_m[2]) - z
        return M.MAVLink_altitude_message(_us(t), amsl, amsl, -z, rel, math.nan, max(-z, 0.0))

    def _attitude_target(self, s: FlightState, t: float) -> Any:
        """The attitude setpoint (the content; when to send it is Streams._attitude_target's):
        in OFFBOARD the client's attitude or rates setpoint, else the one the position
        controller (or STABILIZED) flies, level at the heading with zero thrust while idle (as
        PX4's mc_pos_control publishes it disarmed)."""
        v = self.vehicle
        request = v.offboard_request if v.nav_state == Px4Mode.OFFBOARD else None
        rates: tuple[float, ...]
        if isinstance(request, AttitudeTarget) and request.q_ned_frd is not None:
            q, mask = request.q_ned_frd, 0b111
            rates = (0.0, 0.0, float(request.rates_frd_rad_s[2]))
            thrust = request.thrust_norm
        elif isinstance(request, AttitudeTarget):
            q, mask = np.array([1.0, 0.0, 0.0, 0.0]), 0b10000000
            rates = tuple(float(x) for x in request.rates_frd_rad_s)
            thrust = request.thrust_norm
        else:  # the position controller's (or STABILIZED's) attitude setpoint
            flown = v.core.attitude_setpoint
            mask, rates = 0b111, (0.0, 0.0, 0.0)
            if flown is None:  # idle: PX4 asks for level at the heading and no thrust
                q, thrust = body_z_to_attitude((0.0, 0.0, 1.0), self._attitude_of(s)[3]), 0.0
            else:
                q, thrust = flown
        return M.MAVLink_attitude_target_message(
            _ms(t), mask, [float(x) for x in q], rates[0], rates[1], rates[2], float(thrust))

    def _home_position(self, s: FlightState, t: float) -> Any:
        home = self.vehicle.home_pos_ned_m
        lat, lon, alt = self.origin.geodetic(home)
        return M.MAVLink_home_position_message(
            int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
            float(home[0]), float(home[1]), float(home[2]), [1.0, 0.0, 0.0, 0.0],
            0.0, 0.0, 0.0, _us(t))

    @staticmethod
    def _battery(s: FlightState) -> tuple[int, int, int]:
        """SYS_STATUS (voltage mV, current cA, remaining %) of the world's pack; unknown is
        UINT16_MAX, -1, -1 as in common.xml."""
        if not math.isfinite(s.battery_v):
            return UINT16_MAX, -1, -1
        return (_clamp_int(s.battery_v * 1000.0, 0, UINT16_MAX - 1),
                _clamp_int(s.battery_a * 100.0, 0, 32767), _clamp_int(s.battery_soc * 100, 0, 100))

    def _battery_status(self, s: FlightState, t: float) -> Any:
        """BATTERY_STATUS of the world's pack: the pack voltage in the first cell slot and
        UINT16_MAX in the others (the form PX4 sends when cells are not measured one by one)."""
        mv, ca, remaining = self._battery(s)
        voltages = [mv] + [UINT16_MAX] * 9
        consumed = int(s.battery_consumed_mah) if math.isfinite(s.battery_consumed_mah) else -1
        state = (M.MAV_BATTERY_CHARGE_STATE_LOW if 0 <= remaining < 25
                 else M.MAV_BATTERY_CHARGE_STATE_OK)
        return M.MAVLink_battery_status_message(
            0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 32767, voltages, ca,
            consumed, -1, remaining, 0, state, [0, 0, 0, 0], 0, 0)

    def _protocol_version(self, s: FlightState, t: float) -> Any:
        """MAVLink 2 in use, 1 and 2 spoken (PX4's Mavlink::send_protocol_version); the mock
        has no spec or library hashes to report."""
        return MAVLink_protocol_version_message(200, 100, 200, [0] * 8, [0] * 8)

    def _autopilot_version(self, s: FlightState, t: float) -> Any:
        return M.MAVLink_autopilot_version_message(
            CAPABILITIES, FLIGHT_SW_VERSION, FLIGHT_SW_VERSION, 0, 0, [0] * 8, [0] * 8,
            [0] * 8, 0, 0, 0x4D4F434B00000000 | self.sysid, [0] * 18)


Rot = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
_StateFloats = tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...], tuple[float, ...],
                     tuple[float, ...]]


def _floats(v: Any) -> tuple[float, ...]:
    return tuple(v.tolist()) if isinstance(v, np.ndarray) else tuple(float(x) for x in v)


def _sampled(s: FlightState, t_s: float) -> float:
    """The time stamp of the estimate's messages: when it was sampled (PX4's timestamp_sample)."""
    return t_s if math.isnan(s.estimate_t_s) else s.estimate_t_s


def _ms(t_s: float) -> int:
    return int(t_s * 1000.0) & 0xFFFFFFFF


def _us(t_s: float) -> int:
    return int(t_s * 1e6)


def _ns(t_s: float) -> int:
    return int(t_s * 1e9)
