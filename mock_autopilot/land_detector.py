"""PX4's multicopter land detector (MulticopterLandDetector), ported: ground contact -> maybe
landed -> landed, each stage held for LNDMC_TRIG_TIME / 3, plus the free-fall check. Pure.
"""

from __future__ import annotations

import math

from mock_autopilot.gains import FlightGains

# PX4 MulticopterLandDetector constants and parameter defaults.
LNDMC_Z_VEL_MAX_M_S = 0.25
LNDMC_XY_VEL_MAX_M_S = 1.5
LNDMC_ROT_MAX_RAD_S = math.radians(20.0)
LNDMC_TRIG_TIME_S = 1.0  #: each of the three stages holds a third of it
CLOSE_TO_GROUND_M = 1.0  #: distance sensor reading below which the vehicle may be landed
DESCENT_VZ_M_S = 0.3  #: a velocity setpoint down faster than this counts as a commanded descent
FREEFALL_ACCEL_M_S2 = 2.0
FREEFALL_TIME_S = 0.3


class _Hysteresis:
    """PX4 systemlib::Hysteresis with a delay only from false to true."""

    def __init__(self, delay_s: float, state: bool) -> None:
        self.delay_s, self.state, self._since = delay_s, state, math.nan

    def update(self, condition: bool, t_s: float) -> None:
        if not condition:
            self.state, self._since = False, math.nan
        elif not self.state:
            if math.isnan(self._since):
                self._since = t_s
            if t_s - self._since >= self.delay_s - 1e-9:
                self.state = True

    def force(self, state: bool) -> None:
        self.state, self._since = state, math.nan


class LandDetector:
    """PX4 MulticopterLandDetector: ground contact -> maybe landed -> landed, each held for
    LNDMC_TRIG_TIME / 3; leaving any stage is immediate. Disarmed means landed."""

    def __init__(self) -> None:
        stage = LNDMC_TRIG_TIME_S / 3.0
        self.ground_contact = _Hysteresis(stage, True)
        self.maybe_landed = _Hysteresis(stage, True)
        self.landed = _Hysteresis(stage, True)
        self.freefall = _Hysteresis(FREEFALL_TIME_S, False)

    def force(self, landed: bool) -> None:
        for h in (self.ground_contact, self.maybe_landed, self.landed):
            h.force(landed)
        self.freefall.force(False)

    def update(self, t_s: float, armed: bool, thrust: float, gains: FlightGains,
               climb_rate_control: bool, traj_vz: float, speed_z: float, speed_xy: float,
               rate_xy: float, agl_m: float, specific_force: float) -> None:
        """One detector cycle from the estimate (speeds, rates, height above the ground) and the
        thrust command.

        speed_z and speed_xy are the vertical and horizontal speeds, rate_xy the roll/pitch
        rate magnitude, agl_m a distance sensor's reading (NaN: none, the mock's vehicle),
        specific_force the accelerometer's magnitude; traj_vz is the velocity setpoint's down
        component (NaN for none)."""
        maybe, landed = self.maybe_landed.state, self.landed.state
        freefall = specific_force < FREEFALL_ACCEL_M_S2
        hover, thr_min = gains.mpc_thr_hover, gains.mpc_thr_min
        # ground contact: low thrust, not moving, close to the ground (distance sensor)
        vz_max = LNDMC_Z_VEL_MAX_M_S * (2.5 if maybe else 1.0)
        still = speed_z <= vz_max and speed_xy <= LNDMC_XY_VEL_MAX_M_S
        contact = thrust <= thr_min + (hover - thr_min) * 0.3
        if climb_rate_control and not maybe and not landed:
            contact = contact and math.isfinite(traj_vz) and traj_vz > DESCENT_VZ_M_S
        # close to the ground by a distance sensor; without one (NaN) PX4 skips the check
        # (MulticopterLandDetector: skip_close_to_ground_check without dist_bottom)
        close = agl_m < CLOSE_TO_GROUND_M or math.isnan(agl_m)
        contact = not armed or (contact and still and close)
        # maybe landed: minimal thrust, not rotating, ground contact held
        if not armed:
            maybe_c = True
        else:
            low = (thr_min + (hover - thr_min) * 0.1 if climb_rate_control
                   else gains.mpc_manthr_min + 0.01)
            rot_max = LNDMC_ROT_MAX_RAD_S * (2.5 if maybe else 1.0)
            maybe_c = (thrust <= low and not self.freefall.state and rate_xy <= rot_max
                       and self.ground_contact.state)
        landed_c = not armed or maybe
        self.freefall.update(freefall, t_s)
        self.ground_contact.update(contact, t_s)
        self.maybe_landed.update(maybe_c, t_s)
        self.landed.update(landed_c, t_s)

