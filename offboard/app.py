"""The offboard flight: supervisor, control loop and safety over one MAVLink link (asyncio).

Tasks: receive (every message updates the link state; each new state estimate
runs one control step at once and sends SET_ATTITUDE_TARGET, so the loop's clock is the
autopilot's), heartbeat (1 Hz, as an onboard controller), watchdog (stale estimate) and the
supervisor, which walks the offboard protocol:

    heartbeat -> streams -> estimate -> stream setpoints -> OFFBOARD -> arm -> take-off ->
    track -> hold -> LAND -> wait for disarm

PHASES is the one table of what the autopilot's heartbeat may do in each phase: what a disarm
means, whether a mode the app did not ask for (the pilot, another client, a failsafe) ends it,
and whether an arming by someone else does. Every wait has a timeout, or is bounded by the
stale-estimate watchdog while setpoints stream; a background task that dies ends the flight; a
refusal fails with the autopilot's STATUSTEXT. Once someone else has the vehicle the app sends
nothing more that changes its mode, in any phase. A stale estimate commands HOLD and fails. An
interrupt commands HOLD, then LAND, and waits for the landing.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import math
import sys
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavio import Endpoint, Px4Mode
from mavio.eventloop import GcPauses
from mavio.px4 import PX4_ONBOARD_RATES_HZ
from mavio.tlog import LogWriteError
from offboard.controller import LqiController
from offboard.design import Design, DesignModel, Weights
from offboard.estimate import Estimate, EstimateTracker
from offboard.flightlog import FlightLog, latency_summary
from offboard.hover import HoverThrustEstimator
from offboard.link import AutopilotLink, FlightError
from offboard.predictor import DelayPredictor
from offboard.preflight import (PX4_LIMIT_DEFAULTS, CheckRow, FlightPlan, check_plan, describe,
                                envelope, flight_plan, violations)
from offboard.schedule import ScheduleKind, make_schedule
from offboard.setpoints import (AttitudeSetpoint, PositionSetpoint, hold_setpoint,
                                make_setpoint, position_setpoint, setpoint_limits)
from quadmodel import state as S
from quadmodel.frames import euler_enu_from_quat_ned_frd
from quadmodel.params import VehicleFile
from trajectories import Shifted, SmoothStart, SmoothStop, Sysid, Trajectory, Transfer

#: attitude, rates: the LQI through SET_ATTITUDE_TARGET; position: the reference as
#: SET_POSITION_TARGET_LOCAL_NED, flown by the autopilot's own position controller (the baseline)
SetpointKind = Literal["attitude", "rates", "position"]


@dataclass(frozen=True, slots=True)
class PhaseRule:
    """What the autopilot's heartbeat means in one phase of the flight.

    ``disarm``: "-" (nothing to judge: not armed by the app yet, or over), "fail" (a disarm in
    the air: the flight failed, hands off) or "landing" (the end of LAND: a landing only if the
    vehicle was on the ground when it disarmed, else a failure). ``foreign_mode``: "fail" when
    a mode the app did not ask for ends the flight, hands off (judged once the heartbeat has
    shown OFFBOARD). ``armed_by_other``: "fail" when an arming the app did not command ends it.
    """

    ends_when: str
    disarm: Literal["-", "fail", "landing"]
    foreign_mode: Literal["-", "fail"]
    armed_by_other: Literal["-", "fail"]


#: The supervisor's phases, in order, and what ends each. A disarm, another's mode and another's
#: arming are judged on every heartbeat by this table (Flight._on_heartbeat); the stale estimate
#: (watchdog), the tracking error, the geofence and the tilt (every estimate while the
#: controller flies) and an interrupt end any phase they occur in.
PHASES: dict[str, PhaseRule] = {
    "connect": PhaseRule("the autopilot's first HEARTBEAT", "-", "-", "-"),
    "estimate": PhaseRule("a state estimate (already armed: refused)", "-", "-", "-"),
    "check": PhaseRule("the pre-flight check passes (else exit 2)", "-", "-", "fail"),
    "prestream": PhaseRule("10 setpoints streamed", "-", "-", "fail"),
    "offboard": PhaseRule("OFFBOARD in the heartbeat", "-", "fail", "fail"),
    "arm": PhaseRule("armed in the heartbeat, still in OFFBOARD", "-", "fail", "-"),
    "takeoff": PhaseRule("the take-off's end on the autopilot's clock", "fail", "fail", "-"),
    "track": PhaseRule("the trajectory's end", "fail", "fail", "-"),
    "hold": PhaseRule("the hold's end", "fail", "fail", "-"),
    "land": PhaseRule("disarmed on the ground", "landing", "fail", "-"),
    "landed": PhaseRule("-", "-", "-", "-"),
}
FLIGHT_PHASES = ("takeoff", "track", "hold")
#: Phases in which the controller flies while the autopilot is in OFFBOARD. "land" is one: until
#: the autopilot confirms LAND, the vehicle keeps holding its reference (never zero thrust).
CONTROL_PHASES = FLIGHT_PHASES + ("land",)
MAV_LANDED_STATE_ON_GROUND = 1
MAV_LANDED_STATE_IN_AIR = 2
#: On the ground, for a disarm at the end of LAND: the land detector said ON_GROUND while the
#: vehicle was still armed (at the last armed heartbeat), and every estimate since that heartbeat
#: is within this height of the estimate at it and below this vertical speed. PX4's land detector
#: asks for less than LNDMC_Z_VEL_MAX (0.5 m/s) of vertical speed. The height is taken over the
#: window, not from the take-off point: an estimate's vertical drift over a flight (GPS: up to a
#: metre or more) must not turn a landing into a failure. Without EXTENDED_SYS_STATE (an autopilot
#: that does not stream it), the window's first estimate must also be within this height of the
#: take-off point.
LANDED_MAX_HEIGHT_M = 1.0
LANDED_MAX_VZ_M_S = 0.5
#: A flight whose vehicle never climbed this share of the take-off height never left the ground.
LEFT_GROUND_SHARE = 0.5
#: loop.degraded: the share of control periods the app must act on, free-running
MIN_ACTED_SHARE = 0.95
LANDING_TIMEOUT_WALL_S = 300.0  #: bound of the disarm wait even if telemetry stops
#: loop.degraded: the fewest steps measured on the autopilot's clock for their median to count,
#: and the share of a control period under which that median says its clock waited for the step
MIN_STEP_SAMPLES = 20
WAITED_SHARE = 0.01
HEARTBEAT_PERIOD_S = 1.0  #: the app's heartbeat (autopilot seconds, ours without telemetry)
#: autopilot seconds between two TIMESYNC requests (each sent with a setpoint: the link's delay)
TIMESYNC_PERIOD_S = 0.2
#: High-rate onboard-link streams the app never reads (PX4 defaults 50-100 Hz): stopped on our
#: link so that decoding them does not delay the control loop.
RESTORE_TIMEOUT_S = 10.0  #: wall bound of giving the stream rates back at the end
SHARED_LINK_LISTEN_S = 1.0  #: autopilot seconds of a shared link's streams the app listens to
SHARED_LINK_MIN_SAMPLES = 10
MIN_STREAMED_RATE_HZ = 20.0  #: the slowest estimate stream the controller flies on
UNUSED_STREAMS = (mavlink2.MAVLINK_MSG_ID_ATTITUDE, mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU,
                  mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink2.MAVLINK_MSG_ID_ALTITUDE)


@dataclass(frozen=True, slots=True)
class FlightConfig:
    """Everything a flight needs besides the link."""

    trajectory: Trajectory
    vehicle: VehicleFile
    duration_s: float = 60.0
    setpoint: SetpointKind = "attitude"
    schedule: ScheduleKind = "continuous"
    integral: bool = True
    feedforward: bool = True
    takeoff_alt_m: float = 2.0  #: height of the trajectory's start above the take-off point
    hover_thrust: float | None = None  #: None: read MPC_THR_HOVER from the autopilot
    telemetry_rate_hz: float = 100.0
    ramp_s: float = 3.0  #: smooth start of the trajectory from rest
    takeoff_speed_m_s: float = 1.0
    hold_s: float = 3.0
    max_tilt_rad: float = math.radians(35.0)
    geofence_min_enu_m: tuple[float, float, float] = (-50.0, -50.0, -1.0)  #: from take-off
    geofence_max_enu_m: tuple[float, float, float] = (50.0, 50.0, 30.0)
    stale_s: float = 0.5
    max_error_m: float = 5.0  #: position error that ends the flight as "tracking lost"
    heartbeat_timeout_s: float = 15.0
    weights: Weights | None = None  #: None: the flight weights of the design model
    dedicated_link: bool = False  #: the link is the app's alone: it may set stream rates
    trim_streams: bool = True  #: dedicated: stop high-rate streams the app never reads
    compensate_delay: bool = True  #: predict the state over the link's round trip (predictor)
    thrust_margin: float = 0.8  #: share of the rotors' collective thrust a plan may use
    min_height_m: float = 0.5  #: floor above the take-off point once the take-off is done
    check_only: bool = False  #: run the pre-flight check against the autopilot, never arm


def flight_weights(kind: SetpointKind) -> Weights:
    """LQR weights for flying through an autopilot (Bryson-style; docs/controller.md).

    The paper's weights (R = 0.001) give ~100 rad/s^2 per metre, fine for its angular-
    acceleration inputs but several radians of tilt per metre for attitude setpoints.
    The thrust weight keeps the vertical velocity loop near 4 rad/s, so it keeps its phase margin
    over a radio (100 ms of round trip and 100 ms fades, scenario field-gps); the horizontal
    integrators are weighted to reject a wind that changes over seconds (Dryden turbulence).
    """
    if kind == "attitude":
        return Weights(q_diag=(6, 6, 8, 1, 1, 2, 0.5, 0.5, 4, 0.1, 0.1, 0.1),
                       r_diag=(0.3, 40.0, 40.0, 4.0), q_sigma_diag=(3.0, 3.0, 4.0, 0.5))
    return Weights(q_diag=(6, 6, 8, 1, 1, 2, 1, 1, 4, 0.1, 0.1, 0.1),
                   r_diag=(0.3, 10.0, 10.0, 4.0), q_sigma_diag=(3.0, 3.0, 4.0, 0.5))


@dataclass
class LoopStats:
    missed: int = 0
    stale_skipped: int = 0  #: estimates not acted on, a newer one having come with them
    setpoints_sent: int = 0
    last_t_s: float | None = None
    #: take-off to the end of the hold: estimates received, estimates acted on (a setpoint
    #: sent), and the autopilot times of the first and last of them (loop.degraded)
    flight_estimates: int = 0
    flight_acted: int = 0
    flight_t0_s: float | None = None
    flight_t1_s: float | None = None
    flight_wall0_s: float = math.nan  #: monotonic wall times of the same two estimates
    flight_wall1_s: float = math.nan
    track_steps: int = 0  #: control steps in the track phase (a flight that never tracked)


@dataclass
class FlightResult:
    ok: bool
    reason: str
    summary: dict[str, Any] = field(default_factory=dict)
    exit_code: int = 0  #: 0 flown, 1 failed, 2 refused before arming (bad plan or input)


class PreflightError(FlightError):
    """The plan asks for more than the vehicle or the autopilot allows (exit 2, nothing armed)."""


class Flight:
    """One flight over one endpoint."""

    def __init__(self, endpoint: Endpoint, config: FlightConfig, log: FlightLog,
                 progress: bool = False, verbose: bool = False) -> None:
        self.ep = endpoint
        self.config = config
        self.log = log
        self.link = AutopilotLink(endpoint)
        self.tracker = EstimateTracker()
        self.stats = LoopStats()
        self._gc = GcPauses()  #: the collector's pauses while flying (the summary's loop)
        self.progress = progress
        self.verbose = verbose
        self.phase = "connect"
        self.streaming = False
        self.reference: Trajectory | None = None
        thrust_file = config.vehicle.thrust
        #: the hover thrust's source: the argument, the vehicle file (identified), else the
        #: autopilot's MPC_THR_HOVER (read on connecting)
        self.hover_thrust_source = ("argument" if config.hover_thrust is not None else
                                    "vehicle file" if thrust_file is not None else "MPC_THR_HOVER")
        self.hover_thrust = config.hover_thrust or (
            thrust_file.hover_thrust_norm if thrust_file is not None else 0.5)
        self.origin_enu_m = np.zeros(3)
        #: the modes the app has asked for; once the heartbeat has shown OFFBOARD (mode_watch),
        #: any other mode is someone else's (the pilot, another client, a failsafe)
        self._modes_requested: set[Px4Mode] = set()
        self._mode_watch = False
        self._mode_last: Px4Mode | None = None  #: the last of the app's modes the beat showed
        #: the STATUSTEXT count at the last three heartbeats (a reason quotes only a fresh text)
        self._text_marks: deque[int] = deque([0], maxlen=3)
        self._armed_by_app = False  #: the app's arm command went out
        self._hands_off = False  #: someone else has the vehicle: no more mode commands
        self._armed_seen = False  #: the autopilot's heartbeat showed it armed
        self._armed_last = False  #: the armed state of the last heartbeat
        self._ground_window = False  #: on the ground at every estimate since the last armed beat
        #: the window's height (ENU m): the estimate's at the last armed heartbeat in LAND
        self._ground_ref_m = 0.0
        self._detector_on_ground = False  #: the land detector's word at the last armed heartbeat
        self._max_height_m = 0.0  #: the highest the estimate went above the take-off point
        self._frd_reported = False
        self._pending_est: tuple[Estimate, int] | None = None  #: the burst's newest estimate
        self._landed_seen = False  #: the app saw the vehicle land and disarm
        self._abort: str | None = None
        self._recovery = "land"  #: after a failure: "land" (HOLD, then LAND), "hold" or "none"
        self._wake = asyncio.Event()  #: set by every estimate, abort and interrupt
        self._interrupt = asyncio.Event()
        self._last_est_wall = math.inf
        self._last_progress = 0.0
        self._estimate_source = "ODOMETRY"
        self.resets: list[dict[str, Any]] = []  #: estimator resets the reference followed
        #: the logs that could not be written (disk full, the medium gone), each naming its file
        self.log_errors: list[str] = []
        self.hover = HoverThrustEstimator(config.vehicle.vehicle.gravity_m_s2)
        self._heard: dict[str, list[float]] | None = None  #: stream stamps, while listening
        self._changed_streams: dict[int, int] = {}  #: message id -> interval before (us)
        self.telemetry_rate_hz = config.telemetry_rate_hz  #: what the estimate comes at
        #: the estimate's period the missed cycles are judged at; None while its rate is not
        #: the app's (before it is set or measured, and once it is being given back)
        self._missed_period_s: float | None = None
        self.check_rows: list[CheckRow] = []  #: the pre-flight check's envelope table
        self.limits_read: dict[str, float] = {}  #: the autopilot's limits it answered
        vehicle = config.vehicle
        kind = "attitude" if config.setpoint == "position" else config.setpoint
        # the vehicle's drag (the file's [aero]) is in the design model and the feedforward
        design = Design(DesignModel(kind, vehicle.design_vehicle, vehicle.inner_loop),
                        config.weights or flight_weights(kind), integral=config.integral)
        self.design = design
        self.controller = LqiController(design, make_schedule(design, config.schedule),
                                        self._limit, feedforward=config.feedforward)
        self.predictor = (DelayPredictor(design) if config.compensate_delay
                          and config.setpoint != "position" else None)
        #: the autopilot's ATTITUDE_TARGET (what its controller commands): u and the setpoint
        self._att_target: tuple[tuple[float, ...], AttitudeSetpoint] | None = None
        self._next_timesync_s = -math.inf  #: the autopilot time of the next TIMESYNC request
        self._next_beat_s = -math.inf  #: the autopilot time of the next heartbeat
        self._step_mark = 0  #: the TIMESYNC request that marked this step's start, if any
        #: estimator resets (ENU jump, heading jump) since the flight plan was placed
        self._plan_shifts: list[tuple[tuple[float, ...], float]] = []
        self._beat_wall_s = -math.inf  #: our time of the last heartbeat sent
        #: an identification flight: its excitation is added to the command while tracking
        self._sysid = config.trajectory if isinstance(config.trajectory, Sysid) else None
        self.gravity_m_s2 = config.vehicle.vehicle.gravity_m_s2
        #: the geofence's (min, max) ENU corners from take-off, as floats
        self._fence = (tuple(float(v) for v in config.geofence_min_enu_m),
                       tuple(float(v) for v in config.geofence_max_enu_m))
        self._track_start_s = math.inf

    # -- limits and safety --------------------------------------------------------------------

    def _limit(self, u: Sequence[float]) -> tuple[list[float], bool]:
        return setpoint_limits(u, self.config.setpoint, self.gravity_m_s2, self.hover_thrust,
                               self.config.max_tilt_rad)

    def _enter_phase(self, phase: str) -> None:
        self.phase = phase
        if self.verbose:
            t = self._t()
            when = f" at t = {t:.2f} s" if math.isfinite(t) else ""
            sys.stderr.write(f"{chr(10) if self.progress else ''}offboard: {phase}{when}\n")

    def abort(self, reason: str, recovery: str = "land") -> None:
        """End the flight: the supervisor raises FlightError(reason) and then recovers by
        ``land`` (HOLD, then LAND), ``hold`` (HOLD only) or ``none`` (hands off)."""
        if self._abort is None:
            self._abort = reason
            self._recovery = recovery
            self._wake.set()

    def _release(self, reason: str) -> None:
        """Someone else has the vehicle (its mode or its arming is not the app's doing): stop
        commanding and end the flight; no mode command goes out from here on."""
        self.streaming = False
        self.controller.reset()
        self._hands_off = True
        self.abort(reason, recovery="none")

    def interrupt(self) -> None:
        """Ctrl-C / SIGTERM: hold, then land."""
        self._interrupt.set()
        self._wake.set()

    def _check_safety(self, x: Sequence[float], x_ref: Sequence[float]) -> None:
        """The tracking error, the geofence and the tilt, on plain floats (every estimate)."""
        ex, ey, ez = x[0] - x_ref[0], x[1] - x_ref[1], x[2] - x_ref[2]
        error_m = math.sqrt(ex * ex + ey * ey + ez * ez)
        if error_m > self.config.max_error_m:
            self.abort(f"tracking lost: position error {error_m:.1f} m exceeds "
                       f"{self.config.max_error_m:g} m")
        o = self.origin_enu_m
        rel = (x[0] - float(o[0]), x[1] - float(o[1]), x[2] - float(o[2]))
        lo, hi = self._fence
        if any(r < a or r > b for r, a, b in zip(rel, lo, hi)):
            self.abort(f"geofence: position {[round(v, 2) for v in rel]} m from take-off is "
                       f"outside {list(lo)}..{list(hi)}")
        tilt = math.acos(max(-1.0, min(1.0, math.cos(x[S.PHI]) * math.cos(x[S.THETA]))))
        if tilt > self.config.max_tilt_rad + math.radians(15.0):
            self.abort(f"tilt {math.degrees(tilt):.0f} deg exceeds the limit "
                       f"{math.degrees(self.config.max_tilt_rad):.0f} + 15 deg")

    # -- receive and control ------------------------------------------------------------------

    async def _receive(self) -> None:
        """Handle what arrives until the link closes. The endpoint hands each read's messages
        to _on_messages from its reader, so a state message is acted on as it is read, not
        when this task is next scheduled; the queue is the fallback (what came before)."""
        self.ep.set_consumer(self._on_messages)
        try:
            while (msg := await self.ep.recv()) is not None:
                self._on_messages([msg, *self.ep.drain_nowait()])
        finally:
            self.ep.set_consumer(None)

    def _on_messages(self, msgs: list[Any]) -> None:
        """One burst, oldest first. When the loop falls behind the telemetry (a slow companion
        computer, a sped-up mock), only the newest estimate of the burst is acted on. A setpoint
        computed from a stale state would only add delay; the older estimates still keep the
        clock, the missed-cycle count, the estimator resets and the safety limits."""
        for m in msgs:
            try:
                self._handle(m)
            except Exception as exc:  # a bug must not leave the vehicle without a supervisor
                self.streaming = False
                self.abort(f"internal error while handling {m.get_type()}: {exc!r}")
        pending, self._pending_est = self._pending_est, None
        if pending is not None:
            try:
                self._act(*pending)
            except Exception as exc:
                self.streaming = False
                self.abort(f"internal error while acting on an estimate: {exc!r}")

    def _handle(self, msg: Any) -> None:
        self.link.feed(msg)
        if not self.link.is_from_autopilot(msg):
            return
        kind = msg.get_type()
        if self._heard is not None and kind in self._heard:  # listening to a shared link
            self._heard[kind].append(msg.time_usec * 1e-6 if kind == "ODOMETRY"
                                     else msg.time_boot_ms * 1e-3)
        if kind == "HEARTBEAT":
            self._on_heartbeat()
        elif kind == "ATTITUDE_TARGET":
            self._on_attitude_target(msg)
        elif kind == "ODOMETRY" or (kind in ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION")
                                     and self._estimate_source == "LOCAL_POSITION_NED"):
            est = self.tracker.update(msg)
            if self.tracker.frd_samples and not self._frd_reported:
                self._frd_reported = True
                self.streaming = False
                self.controller.reset()
                self.abort(f"ODOMETRY came in frame LOCAL_FRD at t {self._t():.2f} s: the "
                           "autopilot has no heading reference (no magnetometer or no yaw "
                           "fusion), and the scheduled gains and the references need a heading in "
                           "NED; fix the heading source (EKF2_MAG_TYPE, EKF2_EV_CTRL) and retry")
            elif est is not None:
                if self._pending_est is not None:  # a newer one came in the same burst
                    self._check_stale(self._pending_est[0])
                self._on_estimate(est)
                self._pending_est = (est, getattr(msg, "arrival_ns", time.perf_counter_ns()))

    def _on_heartbeat(self) -> None:
        """Judge the heartbeat by the phase's rule (PHASES): a disarm, a mode the app did not
        ask for, an arming it did not command."""
        self._wake.set()  # waits on armed/mode re-check on every heartbeat too
        s = self.link.state
        rule = PHASES.get(self.phase, PHASES["landed"])
        was_armed, self._armed_last = self._armed_last, s.armed
        self._armed_seen = self._armed_seen or s.armed
        if s.mode == Px4Mode.OFFBOARD and Px4Mode.OFFBOARD in self._modes_requested:
            self._mode_watch = True
        # what the autopilot said since the heartbeat before this one (an older text is
        # about something else)
        marks = self._text_marks
        marks.append(self.link.statustext_count)
        said = (f"; autopilot said: {self.link.statustext[-1]!r}"
                if self.link.statustext and marks[-1] != marks[0] else "")
        if s.armed and not self._armed_by_app and rule.armed_by_other == "fail":
            self._release(f"the vehicle was armed by someone else at t {self._t():.2f} s "
                          f"({self.phase}), before the app armed it; the app stopped")
            return
        if was_armed and not s.armed:
            if rule.disarm == "fail":
                self._release(f"the vehicle disarmed in flight at t {self._t():.2f} s "
                              f"({self.phase}): kill switch, failsafe or auto-disarm" + said)
                return
            if rule.disarm == "landing":
                self._judge_landing(said)
                return
        if (rule.foreign_mode == "fail" and self._mode_watch and not self._landed_seen
                and s.mode not in self._modes_requested):
            name = s.mode.name if s.mode else f"custom_mode {s.custom_mode}"
            left = self._mode_last.name if self._mode_last else "OFFBOARD"
            self._release(f"the autopilot left {left} (now {name}) at t {self._t():.2f} s "
                          f"({self.phase}): the pilot, another client or a failsafe took "
                          "over; the app stopped commanding" + said)
            return
        self._mode_last = s.mode if self._mode_watch else self._mode_last
        if s.armed and self.phase == "land" and self.tracker.last is not None:  # a new window
            last = self.tracker.last
            self._detector_on_ground = s.landed_state == MAV_LANDED_STATE_ON_GROUND
            if s.landed_state in (MAV_LANDED_STATE_ON_GROUND, MAV_LANDED_STATE_IN_AIR):
                self._ground_ref_m = float(last.xs[S.Z])
            else:  # no land detector heard: the take-off point's height is the reference
                self._detector_on_ground = True
                self._ground_ref_m = float(self.origin_enu_m[2])
            self._ground_window = self._on_ground(last)

    def _on_ground(self, est: Estimate) -> bool:
        """The estimate is at the window's height and still (a landing's end)."""
        height = est.xs[S.Z] - self._ground_ref_m
        return abs(height) <= LANDED_MAX_HEIGHT_M and abs(est.xs[S.VZ]) <= LANDED_MAX_VZ_M_S

    def _judge_landing(self, said: str) -> None:
        """The disarm that ends LAND: a landing only if the land detector said ON_GROUND at the
        last armed heartbeat and every estimate since was still, at its height (and the land
        detector does not say in air now). PX4's land detector says ON_GROUND once disarmed, so
        its word after the disarm proves nothing; before it, PX4 disarms only once landed."""
        last = self.tracker.last
        in_air = self.link.state.landed_state == MAV_LANDED_STATE_IN_AIR
        if self._ground_window and self._detector_on_ground and not in_air:
            self._landed_seen = True
            return
        height = (float(last.xs[S.Z] - self.origin_enu_m[2]) if last is not None
                  else math.nan)
        self._release(f"the vehicle disarmed during LAND at t {self._t():.2f} s, "
                      f"{height:.1f} m above the take-off point, before it was seen on the "
                      "ground: a kill switch, a force-disarm or a failsafe" + said)

    @property
    def loop_delay_s(self) -> float:
        """The link's delay on the autopilot's clock: from an estimate's sample to the arrival
        of the setpoint computed from it (TIMESYNC requests sent with the setpoints; 0 before
        any is answered)."""
        delay = self.link.delay_s
        return delay if delay is not None else 0.0

    def _on_estimate(self, est: Estimate) -> None:
        """Every estimate: the autopilot's clock, the heartbeat, missed cycles, estimator
        resets."""
        self._last_est_wall = time.monotonic()
        if est.t_s >= self._next_beat_s:
            self._next_beat_s = est.t_s + HEARTBEAT_PERIOD_S
            self._beat()
        st = self.stats
        period = self._missed_period_s
        if period is not None and st.last_t_s is not None and est.t_s - st.last_t_s > 1.5 * period:
            st.missed += int(round((est.t_s - st.last_t_s) / period)) - 1
        st.last_t_s = est.t_s
        if self.phase in CONTROL_PHASES:
            self._max_height_m = max(self._max_height_m,
                                     est.xs[S.Z] - float(self.origin_enu_m[2]))
            if self.phase == "land":
                self._ground_window = self._ground_window and self._on_ground(est)
            else:
                st.flight_estimates += 1
                if st.flight_t0_s is None:
                    st.flight_t0_s, st.flight_wall0_s = est.t_s, self._last_est_wall
                st.flight_t1_s, st.flight_wall1_s = est.t_s, self._last_est_wall
        self._wake.set()
        if self.streaming and est.reset is not None:
            self._reanchor(est)

    def _check_stale(self, est: Estimate) -> None:
        """An estimate a newer one superseded: no control step, but the safety limits still
        judge it (a tilt or an excursion inside a burst must not go unseen)."""
        if not self.streaming:
            return
        self.stats.stale_skipped += 1
        if (self.phase in CONTROL_PHASES and self.link.state.armed
                and self.link.state.mode == Px4Mode.OFFBOARD and self.reference is not None):
            self._check_safety(est.xs, self.controller.reference(
                self.reference.point(est.t_s))[0])

    def _act(self, est: Estimate, arrival_ns: int) -> None:
        """The newest estimate of a burst: the control step and its setpoint. On plain floats up
        to the setpoint's send (the latency is measured there); the log, the hover-thrust
        estimate and the safety limits come after it."""
        if not self.streaming:
            return
        if est.t_s >= self._next_timesync_s and self.phase in FLIGHT_PHASES:
            self._step_mark = self.link.send_timesync_mark()  # the step on the autopilot's clock
        state = self.link.state
        reference = self.reference
        in_flight = (self.phase in CONTROL_PHASES and state.armed
                     and state.mode == Px4Mode.OFFBOARD and reference is not None)
        if in_flight and self.config.setpoint == "position":
            assert reference is not None
            ref = reference.sample(est.t_s)
            try:
                psp = position_setpoint(ref.pos_enu_m, ref.vel_enu_m_s, ref.acc_enu_m_s2,
                                        float(ref.yaw_rad), float(ref.yaw_rate_rad_s))
            except ValueError as exc:
                self.abort(str(exc))
                return
            self._send_position(psp, est.t_s)
            latency = (time.perf_counter_ns() - arrival_ns) / 1e3
            self._count_step()
            xs = est.xs
            x_ref_now = self.controller.reference(ref)[0]
            u, att = self._att_target or ((math.nan,) * 4, hold_setpoint(est.q_ned_frd, 0.0))
            if self.phase in ("track", "hold") and self._att_target is not None:
                self.hover.add(est.t_s, xs[S.VZ], att.thrust_norm, xs[S.PHI], xs[S.THETA])
            self.log.add(est.t_s, self.phase, xs, x_ref_now, u, att, False, latency)
            self._check_safety(xs, x_ref_now)
        elif in_flight:
            assert reference is not None
            xs = est.xs
            delay = self.loop_delay_s
            predictor = self.predictor
            compensate = predictor is not None and delay > 0.0
            if compensate:
                # act on the state the setpoint will meet: t + the link's round trip
                assert predictor is not None
                t_ctl = est.t_s + delay
                x_ctl = predictor.predict_floats(xs, est.t_s, delay)
                out = self.controller.update(t_ctl, x_ctl, reference.point(t_ctl))
            else:
                x_ctl = xs  #: the state the control acts on (and whose heading its tilt uses)
                out = self.controller.update(est.t_s, xs, reference.point(est.t_s))
            u = out.u
            if self._sysid is not None and self.phase == "track":  # the identification input
                exc_u = self._sysid.excitation(est.t_s - self._track_start_s, self.gravity_m_s2)
                u, _ = self._limit([a + float(b) for a, b in zip(u, exc_u)])
            try:
                sp = make_setpoint(self.config.setpoint, u, self.hover_thrust,
                                   self.gravity_m_s2, heading_rad=x_ctl[S.PSI])
            except ValueError as exc:
                self.abort(str(exc))
                return
            self._send(sp, est.t_s)
            latency = (time.perf_counter_ns() - arrival_ns) / 1e3
            # the setpoint is out: the bookkeeping
            self._count_step()
            if compensate:
                assert predictor is not None
                predictor.command_sent(est.t_s, u)
            x_ref_now = (self.controller.reference(reference.point(est.t_s))[0] if compensate
                         else out.x_ref)
            if self.phase in ("track", "hold"):  # airborne and away from the ground effect
                self.hover.add(est.t_s, xs[S.VZ], sp.thrust_norm, xs[S.PHI], xs[S.THETA])
            self.log.add(est.t_s, self.phase, xs, x_ref_now, u, sp, out.saturated, latency)
            self._check_safety(xs, x_ref_now)
        elif self.phase not in CONTROL_PHASES:  # on the ground, before take-off
            self.controller.reset()  # no integration outside OFFBOARD flight
            if self.config.setpoint == "position":  # stay where it is
                x = est.x
                self._send_position(position_setpoint(x[S.POS], np.zeros(3), np.zeros(3),
                                                      float(x[S.PSI]), 0.0), est.t_s)
            else:
                self._send(hold_setpoint(est.q_ned_frd, self.hover_thrust, 0.0), est.t_s)
        if self.progress:
            self._show_progress(est)

    def _count_step(self) -> None:
        """A control step acted on in flight (loop.degraded, and a flight that never tracked)."""
        st = self.stats
        if self.phase in FLIGHT_PHASES:
            st.flight_acted += 1
            if self.phase == "track":
                st.track_steps += 1

    def _reanchor(self, est: Estimate) -> None:
        """An estimator reset: move the reference, the take-off point and the geofence with
        the estimate's jump, so the tracking error (and so every integrator) is unchanged."""
        assert est.reset is not None
        jump_m, jump_psi = est.reset
        self.origin_enu_m = self.origin_enu_m + jump_m
        self._ground_ref_m += float(jump_m[2])  # a landing's window moves with it too
        shift = (tuple(float(v) for v in jump_m), jump_psi)
        self._plan_shifts.append(shift)  # the plan's later references move with it too
        if self.reference is not None:
            self.reference = Shifted(self.reference, shift[0], 0.0, shift[1])
        self.resets.append({"t_s": est.t_s, "jump_enu_m": [round(float(v), 4) for v in jump_m],
                            "jump_psi_rad": round(jump_psi, 4)})
        if self.verbose:
            print(f"\noffboard: estimator reset at t {est.t_s:.2f} s: position jump "
                  f"{np.round(jump_m, 3).tolist()} m, heading jump {jump_psi:.3f} rad; "
                  "reference re-anchored", file=sys.stderr)

    def _send(self, sp: AttitudeSetpoint, t_s: float) -> None:
        q, rates, thrust = sp.q_ned_frd, sp.rates_frd_rad_s, sp.thrust_norm
        if not (all(map(math.isfinite, q)) and all(map(math.isfinite, rates))
                and math.isfinite(thrust)):
            self.abort("refused to send a non-finite setpoint")
            return
        self._timesync(t_s)
        s = self.link.state
        self.ep.send(mavlink2.MAVLink_set_attitude_target_message(
            int(t_s * 1e3) & 0xFFFFFFFF, s.sysid, s.compid, sp.type_mask,
            [float(v) for v in q], float(rates[0]), float(rates[1]), float(rates[2]),
            float(thrust)))
        self.stats.setpoints_sent += 1

    def _timesync(self, t_s: float) -> None:
        """Every TIMESYNC_PERIOD_S of the autopilot's clock, a TIMESYNC request just before
        the setpoint for the estimate of t_s: the link's delay (AutopilotLink.send_timesync)."""
        if t_s >= self._next_timesync_s:
            self._next_timesync_s = t_s + TIMESYNC_PERIOD_S
            self.link.send_timesync(t_s, self._step_mark)
            self._step_mark = 0

    def _send_position(self, sp: PositionSetpoint, t_s: float) -> None:
        self._timesync(t_s)
        s = self.link.state
        self.ep.send(mavlink2.MAVLink_set_position_target_local_ned_message(
            int(t_s * 1e3) & 0xFFFFFFFF, s.sysid, s.compid, mavlink2.MAV_FRAME_LOCAL_NED,
            sp.type_mask, *sp.values))
        self.stats.setpoints_sent += 1

    def _on_attitude_target(self, msg: Any) -> None:
        """What the autopilot's own controller commands (logged for the position baseline)."""
        w, x, y, z = (float(v) for v in msg.q)
        rates = (float(msg.body_roll_rate), float(msg.body_pitch_rate),
                 float(msg.body_yaw_rate))
        thrust = float(msg.thrust)
        n = math.sqrt(w * w + x * x + y * y + z * z)
        if not (math.isfinite(n) and n > 0.5 and all(map(math.isfinite, rates))
                and math.isfinite(thrust)):
            return
        q = (w / n, x / n, y / n, z / n)
        phi, theta, psi = euler_enu_from_quat_ned_frd(q)
        u = (self.gravity_m_s2 * thrust / self.hover_thrust, phi, theta, psi)
        self._att_target = (u, AttitudeSetpoint(0, q, rates, thrust))

    def _show_progress(self, est: Estimate) -> None:
        now = time.monotonic()
        if now - self._last_progress < 0.2:
            return
        self._last_progress = now
        err = ""
        if self.reference is not None and self.phase in FLIGHT_PHASES:
            ref = self.reference.sample(est.t_s)
            err = f"  error {np.linalg.norm(est.x[S.POS] - ref.pos_enu_m):5.2f} m"
        pos = est.x[S.POS] - self.origin_enu_m
        sys.stderr.write(f"\r{self.phase:>9}  t {est.t_s:7.2f} s  pos "
                         f"({pos[0]:6.2f}, {pos[1]:6.2f}, {pos[2]:6.2f}) m{err}   ")
        sys.stderr.flush()

    # -- periodic tasks -----------------------------------------------------------------------

    def _beat(self) -> None:
        self.link.send_heartbeat()
        self._beat_wall_s = time.monotonic()

    async def _heartbeat(self) -> None:
        """The 1 Hz heartbeat: each second of the autopilot's clock with the estimate that
        crosses it (_on_estimate: the same autopilot times whatever the speed of its clock
        against ours), and each second of ours while its clock stops (no telemetry)."""
        while True:
            if time.monotonic() - self._beat_wall_s >= HEARTBEAT_PERIOD_S:
                self._beat()
            await asyncio.sleep(0.25)  # the fallback's look at the stream, not sequencing

    async def _watchdog(self) -> None:
        while True:
            await asyncio.sleep(0.05)  # polling period of the staleness check
            if self.streaming and time.monotonic() - self._last_est_wall > self.config.stale_s:
                self.streaming = False
                self.controller.reset()
                self.abort(f"state estimate stale for more than {self.config.stale_s:g} s "
                           "(telemetry stopped)", recovery="hold")

    # -- the supervisor -----------------------------------------------------------------------

    async def _until(self, predicate: Any, what: str, timeout_s: float | None = None) -> None:
        """Wait for predicate(), re-checked on each new estimate; raise on abort, interrupt or
        timeout."""
        try:
            async with asyncio.timeout(timeout_s):
                while not predicate():
                    if self._abort is not None:
                        raise FlightError(self._abort)
                    if self._interrupt.is_set():
                        raise KeyboardInterrupt
                    self._wake.clear()
                    await self._wake.wait()
        except TimeoutError:
            raise FlightError(f"timed out after {timeout_s:g} s waiting for {what}") from None
        if self._abort is not None:
            raise FlightError(self._abort)

    def _t(self) -> float:
        last = self.tracker.last
        return -math.inf if last is None else last.t_s

    def _signing_hint(self) -> str:
        """Why nothing may have got through the signing layer (unsigned, bad, replayed)."""
        sg = self.ep.signing
        return "" if sg is None else sg.rejection_hint()

    async def _connect(self) -> None:
        try:
            state = await self.link.wait_heartbeat(self.config.heartbeat_timeout_s)
        except FlightError as exc:
            raise FlightError(str(exc) + self._signing_hint()) from None
        if state.is_ardupilot:
            raise FlightError(
                "ArduPilot detected: its GUIDED mode reads SET_ATTITUDE_TARGET thrust as a "
                "climb rate unless GUID_OPTIONS bit 3 is set, and it has no PX4 offboard "
                "failsafe; this app flies PX4 only (docs/field.md)")
        if not state.is_px4:
            raise FlightError(f"autopilot type {state.autopilot} is not PX4")
        if self.config.dedicated_link:
            await self._set_streams()
        else:
            await self._pick_streamed_estimate()
        if self.hover_thrust_source == "MPC_THR_HOVER":
            value = await self.link.read_param("MPC_THR_HOVER")
            if not (math.isfinite(value) and 0.05 < value < 0.95):
                raise FlightError(f"MPC_THR_HOVER = {value} is not a usable hover thrust; "
                                  "give --hover-thrust")
            self.hover_thrust = value

    async def _set_rate(self, message_id: int, rate_hz: float) -> None:
        """Set a stream's rate on this (dedicated) link, first noting the rate it had."""
        if message_id not in self._changed_streams:
            before = await self.link.message_interval_us(message_id)
            if before == 0:  # PX4: not streamed on this link; giving it back means off
                before = -1
            elif before is None:  # not answered: PX4's default on an onboard link
                hz = PX4_ONBOARD_RATES_HZ.get(message_id)
                before = -1 if hz is None else int(round(1e6 / hz))
            self._changed_streams[message_id] = before
        await self.link.set_message_interval(message_id, rate_hz)

    async def _set_streams(self) -> None:
        """On a link the app owns: the estimate at the control rate, the rest trimmed."""
        rate = self.config.telemetry_rate_hz
        try:
            await self._set_rate(mavlink2.MAVLINK_MSG_ID_ODOMETRY, rate)
        except FlightError:
            self._estimate_source = "LOCAL_POSITION_NED"
            await self._set_rate(mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, rate)
            await self._set_rate(mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, rate)
        with contextlib.suppress(FlightError):
            await self._set_rate(mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0)
        if self.config.setpoint == "position":  # what the autopilot's controller commands
            with contextlib.suppress(FlightError):
                await self._set_rate(mavlink2.MAVLINK_MSG_ID_ATTITUDE_TARGET, 50.0)
        elif self._sysid is not None:  # the setpoint the attitude loop flew, for identify
            with contextlib.suppress(FlightError):
                await self._set_rate(mavlink2.MAVLINK_MSG_ID_ATTITUDE_TARGET, rate)
        if self.config.trim_streams:  # PX4 applies SET_MESSAGE_INTERVAL to the link it came on
            unused = list(UNUSED_STREAMS)
            if self._estimate_source == "ODOMETRY":
                unused += [mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                           mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION]
            for message_id in unused:
                with contextlib.suppress(FlightError):
                    await self._set_rate(message_id, 0.0)
        self._stream_rate_known(rate)

    def _stream_rate_known(self, rate_hz: float) -> None:
        """The estimate's rate is now known (set on a dedicated link, measured on a shared one):
        missed cycles count from the next estimate on, at that rate. What came before came at
        the autopilot's own rate (PX4's onboard default for ODOMETRY is 30 Hz, and the
        embedded mock's first messages wait in the socket while the app starts): judged at the
        control rate, each of those gaps would count as two missed cycles that never were.

        The link's delay starts afresh too: until its first TIMESYNC is answered, the step
        acts on the estimate as it is."""
        self.telemetry_rate_hz = rate_hz
        self._missed_period_s = 1.0 / rate_hz
        self.stats.last_t_s = None
        self.link.forget_delays()

    async def _pick_streamed_estimate(self) -> None:
        """On a shared link: change nothing, fly on what the autopilot streams (ODOMETRY, else
        LOCAL_POSITION_NED with ATTITUDE_QUATERNION) at the rate it streams it."""
        heard = self._heard = {"ODOMETRY": [], "LOCAL_POSITION_NED": [],
                               "ATTITUDE_QUATERNION": []}

        def spans(kind: str) -> bool:  # enough samples over the whole listening window
            v = heard[kind]
            return len(v) >= SHARED_LINK_MIN_SAMPLES and v[-1] - v[0] >= SHARED_LINK_LISTEN_S

        def usable() -> str | None:
            if spans("ODOMETRY"):
                return "ODOMETRY"
            if spans("LOCAL_POSITION_NED") and spans("ATTITUDE_QUATERNION"):
                return "LOCAL_POSITION_NED"
            return None

        with contextlib.suppress(FlightError):
            await self.link.wait_for(lambda: usable() is not None, 5 * SHARED_LINK_LISTEN_S,
                                     "a streamed estimate")
        self._heard = None
        kind = usable()
        if kind is None:
            raise FlightError(
                "the autopilot streams neither ODOMETRY nor LOCAL_POSITION_NED with "
                f"ATTITUDE_QUATERNION at {MIN_STREAMED_RATE_HZ:g} Hz or more on this link, and "
                "on a shared link the app changes no stream: configure the streams on the "
                "autopilot (MAV_x_MODE onboard) or give --dedicated-link if this link is the "
                "app's alone" + self._signing_hint())
        stamps = heard[kind]
        self._estimate_source = kind
        rate = (len(stamps) - 1) / max(stamps[-1] - stamps[0], 1e-6)  # on the autopilot's clock
        if rate < MIN_STREAMED_RATE_HZ:
            raise FlightError(
                f"the estimate ({kind}) is streamed at {rate:.0f} Hz on this shared link, below "
                f"the {MIN_STREAMED_RATE_HZ:g} Hz the controller needs: raise it on the "
                "autopilot or give --dedicated-link")
        self._stream_rate_known(rate)

    async def _restore_streams(self) -> None:
        """Give back every stream rate the app changed, as it was: the interval read before
        the change is sent, not 0 (PX4's set_message_interval maps 0 to the stream's default,
        which is not the rate it had where the link's mode or another client set one). From
        here the estimate slows to the autopilot's rate: no more missed cycles are counted."""
        self._missed_period_s = None
        for message_id, interval_us in list(self._changed_streams.items()):
            with contextlib.suppress(FlightError):
                await self.link.set_message_interval_us(message_id, interval_us)
                del self._changed_streams[message_id]

    async def _supervise(self) -> str:
        cfg = self.config
        self._enter_phase("connect")
        await self._connect()
        self._enter_phase("estimate")
        await self._until(lambda: self.tracker.last is not None, "a state estimate", 5.0)
        est0 = self.tracker.last
        assert est0 is not None
        if self.link.state.armed:
            raise FlightError("the vehicle is already armed: start from the ground, disarmed")
        self._enter_phase("check")
        await self._preflight(est0)
        if cfg.check_only:
            return "pre-flight check passed"
        self._enter_phase("prestream")
        self.streaming = True
        last = self.tracker.last  # the first setpoint at once, from the last estimate
        if last is not None:
            self._act(last, time.perf_counter_ns())
        n0 = self.stats.setpoints_sent
        await self._until(lambda: self.stats.setpoints_sent - n0 >= 10, "setpoint stream", 5.0)
        self._enter_phase("offboard")
        await self._set_mode(Px4Mode.OFFBOARD, retries=5)
        await self._until(lambda: self.link.state.mode == Px4Mode.OFFBOARD,
                          "the OFFBOARD mode in the autopilot's heartbeat", 5.0)
        self._enter_phase("arm")
        if self._abort is not None:  # someone else changed the mode meanwhile: never arm
            raise FlightError(self._abort)
        self._armed_by_app = True
        await self.link.arm(True)
        await self._until(lambda: self.link.state.armed
                          and self.link.state.mode == Px4Mode.OFFBOARD,
                          "armed in OFFBOARD in the autopilot's heartbeat", 5.0)
        # Take off along a rest-to-rest transfer to the trajectory's start, track, hold.
        est = self.tracker.last
        assert est is not None
        self.origin_enu_m = est.x[S.POS].copy()
        plan = self.plan(self.origin_enu_m, float(est.x[S.PSI]), est.t_s)
        self.reference = plan.takeoff
        self._plan_shifts = []  # the estimator resets since the plan was placed
        self.controller.reset()
        self._enter_phase("takeoff")
        await self._until(lambda: self._t() >= plan.track_start_s, "take-off")
        track: Any = plan.track  # moved by every reset during the take-off, as the take-off was
        for offset, psi in self._plan_shifts:
            track = Shifted(track, offset, 0.0, psi)
        self.reference = track
        self._track_start_s = plan.track_start_s
        self._enter_phase("track")
        await self._until(lambda: self._t() >= plan.track.stop_s, "the trajectory's end")
        # Come smoothly to rest on the trajectory, hold there, then land.
        self._enter_phase("hold")
        await self._until(lambda: self._t() >= plan.end_s, "hold")
        self._check_flown(plan)
        await self._land()
        return "flight complete"

    def _check_flown(self, plan: FlightPlan) -> None:
        """The plan's time has passed: it must also have been flown (a vehicle left on the
        ground, or a track with no control step, is not a flight)."""
        if self._max_height_m < LEFT_GROUND_SHARE * self.config.takeoff_alt_m:
            raise FlightError(
                f"the vehicle never left the ground: {self._max_height_m:.2f} m at most above "
                f"the take-off point, for a take-off to {self.config.takeoff_alt_m:g} m")
        if self.stats.track_steps == 0:
            raise FlightError("the flight never tracked: no control step ran in the track "
                              "phase")

    async def _set_mode(self, mode: Px4Mode, *, retries: int = 3) -> None:
        """Ask for a mode, unless someone else has the vehicle (never fight them)."""
        if self._hands_off:
            raise FlightError(self._abort or "someone else has the vehicle")
        self._modes_requested.add(mode)
        await self.link.set_mode(mode, retries=retries)

    def plan(self, origin_enu_m: np.ndarray, yaw0_rad: float, t0_s: float) -> FlightPlan:
        """The whole reference of this flight from the take-off point and heading."""
        c = self.config
        trajectory = c.trajectory
        if isinstance(trajectory, Sysid):  # excite about the take-off heading: no turn first
            trajectory = replace(trajectory, yaw_rad=yaw0_rad)
        return flight_plan(trajectory, origin_enu_m=origin_enu_m, yaw0_rad=yaw0_rad,
                           t0_s=t0_s, takeoff_alt_m=c.takeoff_alt_m,
                           takeoff_speed_m_s=c.takeoff_speed_m_s, duration_s=c.duration_s,
                           ramp_s=c.ramp_s, hold_s=c.hold_s)

    async def _preflight(self, est: Estimate) -> None:
        """Sample the plan from here and check it against the vehicle file and the autopilot's
        limits (read from it; PX4's defaults where it does not answer). Raises PreflightError
        naming the first violated limit, its value and its time."""
        params: dict[str, float] = {}
        for name in PX4_LIMIT_DEFAULTS:
            with contextlib.suppress(FlightError):
                value = await self.link.read_param(name, tries=2)
                if math.isfinite(value):
                    params[name] = value
        self.limits_read = params
        veh = self.config.vehicle.vehicle
        rows = check_plan(self.plan(est.x[S.POS], float(est.x[S.PSI]), est.t_s),
                          envelope(self.config, params), mass_kg=veh.mass_kg,
                          gravity_m_s2=veh.gravity_m_s2, hover_thrust=self.hover_thrust,
                          origin_enu_m=est.x[S.POS], excitation=self._sysid)
        self.check_rows = rows
        if bad := violations(rows):
            raise PreflightError(describe(bad[0]) + (
                f" (and {len(bad) - 1} more; offboard --check prints the table)"
                if len(bad) > 1 else ""))

    async def _land(self) -> None:
        """LAND, then wait for the disarm; the heartbeat judges it (PHASES["land"])."""
        self._enter_phase("land")
        self._ground_window = self._detector_on_ground = False
        await self._set_mode(Px4Mode.LAND, retries=5)
        self.streaming = False
        self.controller.reset()
        height = max(0.0, float(self.tracker.last.x[S.Z] - self.origin_enu_m[2])
                     if self.tracker.last is not None else 0.0)
        t_land = self._t()
        deadline = t_land + height / 0.3 + 20.0
        await self._until(lambda: not self.link.state.armed or self._t() > deadline,
                          "landing and disarm", timeout_s=LANDING_TIMEOUT_WALL_S)
        if self.link.state.armed:
            raise FlightError(f"not disarmed {deadline - t_land:.0f} s (autopilot time) after "
                              "LAND")
        if not self._landed_seen:  # the heartbeat judged the disarm a landing, or aborted
            raise FlightError(self._abort or "disarmed during LAND, not seen on the ground")
        self._enter_phase("landed")

    async def _recover(self) -> bool:
        """After a failure or an interrupt: HOLD, then LAND (as self._recovery says).
        Returns whether the vehicle ended landed and disarmed."""
        s = self.link.state
        self.streaming = False
        self.controller.reset()
        if not s.armed or s.sysid == 0 or self._recovery == "none" or self._hands_off:
            return not s.armed  # on the ground, never connected, or the pilot has it: hands off
        self._abort = None
        self._interrupt.clear()
        with contextlib.suppress(FlightError):
            await self._set_mode(Px4Mode.HOLD)
        if self._recovery == "land":
            with contextlib.suppress(FlightError, KeyboardInterrupt):  # a 2nd Ctrl-C: stop here
                await self._land()
        return not self.link.state.armed

    def _task_done(self, task: asyncio.Task[Any]) -> None:
        """A background task must never end on its own: that is a failure of the flight."""
        if task.cancelled():
            return
        exc = task.exception()
        self.streaming = False
        self.abort(f"{task.get_coro().__name__} stopped: {exc!r}" if exc else
                   f"{task.get_coro().__name__} ended (link closed)", recovery="hold")

    async def run(self) -> FlightResult:
        """Fly; always returns a result with the summary (never raises FlightError)."""
        ok, reason, exit_code = False, "", 1
        tasks: list[asyncio.Task[Any]] = []
        self._gc.start()
        try:
            tasks = [asyncio.create_task(c) for c in
                     (self._receive(), self._heartbeat(), self._watchdog())]
            for task in tasks:
                task.add_done_callback(self._task_done)
            try:
                reason = await self._supervise()
                ok = True
            except PreflightError as exc:  # nothing was armed
                reason, exit_code = str(exc), 2
            except KeyboardInterrupt:
                self._recovery = "land"
                landed = await self._recover()
                reason = ("interrupted: held, then landed" if landed else
                          "interrupted: HOLD and LAND were commanded but no landing was seen")
            except FlightError as exc:
                reason = str(exc)
                await self._recover()
            except Exception as exc:  # a bug: still try to leave the vehicle in HOLD
                reason = f"internal error: {exc!r}"
                self._recovery = "hold"
                await self._recover()
            self._abort = None
            # a silent autopilot (telemetry stale) cannot be given its streams back: the
            # summary lists them (streams_not_restored) instead of waiting RESTORE_TIMEOUT_S
            if time.monotonic() - self._last_est_wall <= max(self.config.stale_s, 1.0):
                with contextlib.suppress(TimeoutError, FlightError, KeyboardInterrupt):
                    async with asyncio.timeout(RESTORE_TIMEOUT_S):
                        await self._restore_streams()
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            try:
                self.log.close()
            except LogWriteError as exc:  # the flight is over either way: said in the summary
                self.log_errors.append(str(exc))
            if self.progress:
                sys.stderr.write("\n")
            self._gc.stop()
        return FlightResult(ok, reason, self.summary(ok, reason), 0 if ok else exit_code)

    def degraded(self, loop: dict[str, Any]) -> str | None:
        """Why the loop fell behind from take-off to the end of the hold, or None: it acted on
        fewer than MIN_ACTED_SHARE of the control periods, or its latency p99 is longer than a
        control period (on the wall clock: the autopilot's period over its clock's rate),
        unless the autopilot's clock waited for the step (_world_waited: lockstep)."""
        st = self.stats
        if st.flight_t0_s is None or st.flight_t1_s is None:
            return None
        rate = self.telemetry_rate_hz
        span_s = st.flight_t1_s - st.flight_t0_s
        periods = int(round(span_s * rate)) + 1
        if periods < 10:
            return None
        reasons = []
        if st.flight_acted < MIN_ACTED_SHARE * periods:
            why = (f"; the estimate itself came for {st.flight_estimates} of them"
                   if st.flight_estimates < MIN_ACTED_SHARE * periods else
                   f"; {st.flight_estimates - st.flight_acted} estimates were skipped")
            reasons.append(f"the app acted on {st.flight_acted} of {periods} control periods "
                           f"at {rate:g} Hz ({100.0 * st.flight_acted / periods:.0f} %){why}")
        wall_s = st.flight_wall1_s - st.flight_wall0_s
        p99 = loop.get("latency_us_p99")
        if (p99 is not None and math.isfinite(wall_s) and wall_s > 0.0
                and not self._world_waited(loop)):
            period_us = 1e6 / rate * wall_s / span_s  # a control period on the wall clock
            if p99 > period_us:
                reasons.append(f"latency p99 {p99:.0f} us exceeds the control period "
                               f"({period_us:.0f} us on the wall clock)")
        return "; ".join(reasons) or None

    def _world_waited(self, loop: dict[str, Any]) -> bool:
        """The autopilot's clock stood still while the app stepped (a lockstepped mock): the
        median step on its clock (TIMESYNC marks, AutopilotLink.steps_s) is at most
        WAITED_SHARE of a control period. Its step then cost the flight nothing, however long
        on the wall clock. (The median: a radio's jitter on the two requests cancels in it.)"""
        median_ms = loop.get("step_autopilot_ms_p50")
        return median_ms is not None and median_ms <= WAITED_SHARE * 1e3 / self.telemetry_rate_hz

    def _step_ms(self, percentile: float) -> float | None:
        """A percentile of the steps measured on the autopilot's clock in flight (ms), or None
        with fewer than MIN_STEP_SAMPLES of them."""
        steps = self.link.steps_s
        if len(steps) < MIN_STEP_SAMPLES:
            return None
        return round(float(np.percentile(np.fromiter(steps, float), percentile)) * 1e3, 3)

    def speed_achieved(self) -> float | None:
        """The autopilot's clock over ours from take-off to the end of the hold (1 on a
        vehicle; a mock's speed, whether its clock ran free or in lockstep), or None."""
        st = self.stats
        if st.flight_t0_s is None or st.flight_t1_s is None:
            return None
        wall_s = st.flight_wall1_s - st.flight_wall0_s
        if not (math.isfinite(wall_s) and wall_s > 0.0):
            return None
        return round((st.flight_t1_s - st.flight_t0_s) / wall_s, 2)

    def hover_estimate(self) -> float | None:
        h = self.hover.estimate
        return None if h is None else round(h, 4)

    def _loop_summary(self) -> dict[str, Any]:
        st = self.stats
        loop = {**latency_summary(self.log.record.latency_us, self.telemetry_rate_hz,
                                  st.missed, st.stale_skipped),
                "flight_estimates": st.flight_estimates, "flight_acted": st.flight_acted,
                "speed_achieved": self.speed_achieved(),
                "step_autopilot_ms_p50": self._step_ms(50.0),
                "gc_pauses": self._gc.count,
                "gc_longest_pause_ms": round(self._gc.longest_ms, 3),
                "gc_frozen_objects": gc.get_freeze_count()}
        loop["degraded"] = self.degraded(loop)
        return loop

    def summary(self, ok: bool, reason: str) -> dict[str, Any]:
        s = self.link.state
        # landed: seen landing and disarming, or never armed (it never left the ground)
        landed = self._landed_seen or (not self._armed_seen and not s.armed and s.sysid != 0)
        return {
            "ok": ok,
            "landed": bool(landed),
            "reason": reason,
            **self.log.tracking_summary(),  # duration_s, rmse_m, max_error_m, ss_error
            "setpoints_sent": self.stats.setpoints_sent,
            "telemetry_received": self.ep.stats.received,
            "bad_frames": self.ep.stats.bad_frames,
            "telemetry_rejected": self.tracker.rejected,
            "estimator_resets": self.resets,
            "streams_not_restored": sorted(self._changed_streams),
            "log_errors": list(self.log_errors),
            "hover_thrust_estimated": self.hover_estimate(),
            "signing": (self.ep.signing.counters.as_dict() if self.ep.signing is not None
                        else None),
            "foreign_messages": self.link.foreign_messages,
            "foreign_senders": self.link.foreign_senders,
            "loop": self._loop_summary(),
            "config": {"trajectory": self.config.trajectory.name,
                       "setpoint": self.config.setpoint, "schedule": self.config.schedule,
                       "integral": self.config.integral,
                       "feedforward": self.config.feedforward,
                       "hover_thrust": self.hover_thrust,
                       "hover_thrust_source": self.hover_thrust_source,
                       "vehicle": self.config.vehicle.source},
        }

