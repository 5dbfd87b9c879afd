"""PX4's flight modes on the wire: custom_mode = (sub_mode << 24) | (main_mode << 16).

Main modes: 1 MANUAL, 2 ALTCTL, 3 POSCTL, 4 AUTO (subs 1 READY, 2 TAKEOFF, 3 LOITER, 4 MISSION,
5 RTL, 6 LAND), 5 ACRO, 6 OFFBOARD, 7 STABILIZED (PX4 src/modules/commander/px4_custom_mode.h).
"""

from __future__ import annotations

from enum import Enum

from pymavlink.dialects.v20 import common as mavlink2

MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = range(1, 8)
SUB_AUTO_READY, SUB_AUTO_TAKEOFF, SUB_AUTO_LOITER, SUB_AUTO_MISSION, SUB_AUTO_RTL, SUB_AUTO_LAND = range(1, 7)


class Px4Mode(Enum):
    """The PX4 modes this project uses, valued by (main, sub)."""

    MANUAL = (MAIN_MANUAL, 0)
    ALTCTL = (MAIN_ALTCTL, 0)
    POSCTL = (MAIN_POSCTL, 0)
    READY = (MAIN_AUTO, SUB_AUTO_READY)
    TAKEOFF = (MAIN_AUTO, SUB_AUTO_TAKEOFF)
    HOLD = (MAIN_AUTO, SUB_AUTO_LOITER)
    MISSION = (MAIN_AUTO, SUB_AUTO_MISSION)
    RTL = (MAIN_AUTO, SUB_AUTO_RTL)
    LAND = (MAIN_AUTO, SUB_AUTO_LAND)
    ACRO = (MAIN_ACRO, 0)
    OFFBOARD = (MAIN_OFFBOARD, 0)
    STABILIZED = (MAIN_STABILIZED, 0)

    @property
    def main(self) -> int:
        return self.value[0]

    @property
    def sub(self) -> int:
        return self.value[1]

    @property
    def custom_mode(self) -> int:
        return px4_custom_mode(self.main, self.sub)


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT.custom_mode for a PX4 (main, sub) mode."""
    return ((sub & 0xFF) << 24) | ((main & 0xFF) << 16)


def decode_px4_mode(custom_mode: int) -> Px4Mode | None:
    """The mode of a PX4 custom_mode, or None if it is not one of Px4Mode."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    if main == MAIN_AUTO and sub == 0:
        sub = SUB_AUTO_MISSION  # PX4 reads AUTO with sub 0 as MISSION
    for mode in Px4Mode:
        if mode.value == (main, sub if main == MAIN_AUTO else 0):
            return mode
    return None


#: message id -> default rate in Hz on an onboard link (PX4 configure_streams_to_default).
PX4_ONBOARD_RATES_HZ: dict[int, float] = {
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink2.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: 100.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink2.MAVLINK_MSG_ID_ODOMETRY: 30.0,
    mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT: 10.0,  # PX4: at the GPS rate
    mavlink2.MAVLINK_MSG_ID_TIMESYNC: 10.0,
    mavlink2.MAVLINK_MSG_ID_ALTITUDE: 10.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE_TARGET: 10.0,
    mavlink2.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink2.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
}

#: message id -> default rate in Hz on a link in mode "normal" (PX4 mavlink_main.cpp
#: configure_streams_to_default, MAVLINK_MODE_NORMAL), for the messages this project sends.
PX4_NORMAL_RATES_HZ: dict[int, float] = {
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink2.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: 15.0,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0,
    mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    mavlink2.MAVLINK_MSG_ID_ALTITUDE: 1.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE_TARGET: 2.0,
    mavlink2.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink2.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    mavlink2.MAVLINK_MSG_ID_ESTIMATOR_STATUS: 0.5,
}

#: The SITL GCS link: mode normal with the streams px4-rc.mavlink raises to 50 Hz on it.
PX4_SITL_GCS_RATES_HZ: dict[int, float] = {
    **PX4_NORMAL_RATES_HZ,
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: 50.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE_TARGET: 50.0,
}

#: Link modes and their default streams.
PX4_LINK_RATES_HZ: dict[str, dict[int, float]] = {
    "onboard": PX4_ONBOARD_RATES_HZ, "normal": PX4_NORMAL_RATES_HZ, "gcs": PX4_SITL_GCS_RATES_HZ}


def sitl_ports(instance: int) -> dict[str, tuple[int, int]]:
    """PX4 SITL's UDP links of instance i (px4-rc.mavlink): name -> (local, remote) port."""
    if not 0 <= instance <= 255:
        raise ValueError(f"instance must be in 0-255, got {instance!r}")
    onboard_remote = 14540 + instance if instance <= 9 else 14549
    return {"onboard": (14580 + instance, onboard_remote), "gcs": (18570 + instance, 14550)}
