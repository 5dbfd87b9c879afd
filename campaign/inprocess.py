"""One flight in-process, without MAVLink: the mock's flight core and the app's controller.

The single-vehicle reference path for flights at scale: the mock autopilot's FlightCore
(the full nonlinear plant with its world, estimate, PX4-like inner loops and position
controller), built exactly as the mock builds it (MockAutopilot, not started), driven at the
control rate by the same pieces the app uses over MAVLink: the LQI with its limits and
setpoint conversion, or the position setpoint of the baseline. The link becomes a fixed delay
of whole control periods. The flight starts hovering at the track's start and flies the app's
flight plan from there (track, smooth stop, hold).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mock_autopilot.flight import AttitudeTarget, PositionTarget
from mock_autopilot.runner import MockAutopilot, MockConfig
from mock_autopilot.scenario import Scenario
from offboard.controller import LqiController
from offboard.design import Design, DesignModel
from offboard.estimate import paper_state
from offboard.flightlog import tracking_summary
from offboard.predictor import DelayPredictor
from offboard.preflight import flight_plan
from offboard.schedule import make_schedule
from offboard.setpoints import make_setpoint, position_setpoint, setpoint_limits
from quadmodel import state as S
from quadmodel.frames import enu_to_ned, yaw_enu_to_ned
from quadmodel.params import AeroParams, VehicleFile, VehicleParams
from trajectories import Trajectory

CONTROLLER_KINDS = ("lqi", "lqr", "position")
#: a case fails when its true position error passes this (the app's "tracking lost",
#: offboard.app.FlightConfig.max_error_m, which the app judges on its estimate)
MAX_ERROR_M = 5.0


@dataclass(frozen=True, slots=True)
class CaseConfig:
    """One in-process flight: the controller, the world and what differs from the file."""

    trajectory: Trajectory
    vehicle: VehicleFile  #: the controller's vehicle file (the plant is scaled from it)
    controller: str = "lqi"  #: lqi, lqr or position
    scenario: Scenario = field(default_factory=Scenario)
    seed: int = 0
    duration_s: float = 60.0
    control_rate_hz: float = 100.0
    delay_s: float = 0.0  #: the link's round trip, as whole control periods
    mass_scale: float = 1.0  #: the plant's mass over the file's
    hover_thrust: float | None = None  #: the app's value; None: the plant's true one
    max_error_m: float = MAX_ERROR_M
    plant_vehicle: VehicleParams | None = None  #: None: the file's (then mass-scaled)
    plant_aero: AeroParams | None = None  #: None: the file's
    autopilot_params: Mapping[str, object] = field(default_factory=dict)  #: PX4 parameters

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLER_KINDS:
            raise ValueError(f"controller must be one of {', '.join(CONTROLLER_KINDS)}, got "
                             f"{self.controller!r}")


@dataclass(frozen=True, slots=True)
class Prepared:
    """A case made ready to fly: the mock's core placed at the track's start, and the app."""

    core: Any  #: mock_autopilot.flight.FlightCore
    design: Design
    plan: Any  #: offboard.preflight.FlightPlan
    hover_thrust: float  #: the app's
    n_delay: int  #: the link's round trip in control periods
    dt_s: float  #: the control period

    @property
    def delay_s(self) -> float:
        """The round trip the link holds, which the app compensates (it knows it exactly)."""
        return self.n_delay * self.dt_s


MAX_TILT_RAD = math.radians(35.0)


def prepare(case: CaseConfig, weights: Any = None) -> Prepared:
    """The mock's core as MockAutopilot builds it, placed hovering at the track's start; the
    app's design and flight plan (track, smooth stop, hold)."""
    from offboard.app import flight_weights
    mock = MockAutopilot(MockConfig(
        scenario=case.scenario, seed=case.seed, mass_scale=case.mass_scale,
        vehicle=case.plant_vehicle or case.vehicle.vehicle,
        aero=case.plant_aero if case.plant_aero is not None else case.vehicle.aero,
        autopilot_params=case.autopilot_params))
    core = mock.core
    design = Design(DesignModel("attitude", case.vehicle.design_vehicle,
                                case.vehicle.inner_loop),
                    weights or flight_weights("attitude"), integral=case.controller == "lqi")
    plan = flight_plan(case.trajectory, origin_enu_m=np.zeros(3), yaw0_rad=float(
        case.trajectory.sample(0.0).yaw_rad), t0_s=0.0, takeoff_alt_m=2.0,
        takeoff_speed_m_s=1.0, duration_s=case.duration_s, ramp_s=3.0, hold_s=3.0)
    start = plan.track.sample(plan.track_start_s)
    core.set_pose(tuple(float(v) for v in enu_to_ned(start.pos_enu_m)),
                  float(yaw_enu_to_ned(float(start.yaw_rad))))
    dt = 1.0 / case.control_rate_hz
    return Prepared(core, design, plan, case.hover_thrust or core.hover_thrust_norm,
                    int(round(case.delay_s / dt)), dt)


def fly_case(case: CaseConfig, weights: Any = None) -> dict[str, Any]:
    """Fly one case; returns the summary's tracking figures and the outcome."""
    p = prepare(case, weights)
    core, design, plan, hover, dt = p.core, p.design, p.plan, p.hover_thrust, p.dt_s
    g = case.vehicle.vehicle.gravity_m_s2
    ctl = LqiController(design, make_schedule(design, "continuous"),
                        lambda u: setpoint_limits(u, "attitude", g, hover, MAX_TILT_RAD),
                        feedforward=True)
    t1 = plan.track_start_s
    in_flight: deque[Any] = deque()
    n_delay, delay = p.n_delay, p.delay_s
    ts, xs, xs_true, refs = [], [], [], []
    predictor = (DelayPredictor(design) if delay > 0.0 and case.controller != "position"
                 else None)
    reason, ok = "flight complete", True
    steps = int(math.ceil((plan.end_s - t1) / dt))
    for k in range(steps):
        t = t1 + k * dt
        st = core.state
        x = paper_state(st.pos_ned_m, st.vel_ned_m_s, st.q_ned_frd, st.rates_frd_rad_s)
        ref = plan.track.point(t)
        if case.controller == "position":
            sp = position_setpoint(ref.pos_enu_m, ref.vel_enu_m_s, ref.acc_enu_m_s2,
                                   float(ref.yaw_rad), float(ref.yaw_rate_rad_s))
            target: Any = PositionTarget(sp.pos_ned_m, sp.vel_ned_m_s, sp.acc_ned_m_s2,
                                         sp.yaw_rad, sp.yaw_rate_rad_s)
            x_ref = ctl.reference(ref)[0]
        elif predictor is not None:  # as the app: act on the state the setpoint will meet
            t_ctl = t + delay
            x_ctl = predictor.predict_floats(x, t, delay)
            out = ctl.update(t_ctl, x_ctl, plan.track.point(t_ctl))
            predictor.command_sent(t, out.u)
            asp = make_setpoint("attitude", out.u, hover, g, heading_rad=float(x_ctl[S.PSI]))
            target = AttitudeTarget(asp.q_ned_frd, asp.rates_frd_rad_s, asp.thrust_norm)
            x_ref = ctl.reference(ref)[0]
        else:
            out = ctl.update(t, x, ref)
            asp = make_setpoint("attitude", out.u, hover, g, heading_rad=float(x[S.PSI]))
            target = AttitudeTarget(asp.q_ned_frd, asp.rates_frd_rad_s, asp.thrust_norm)
            x_ref = out.x_ref
        x_true = np.asarray(core.plant.x)
        if t <= plan.track.stop_s:
            ts.append(t)
            xs.append(x)
            xs_true.append(x_true)
            refs.append(x_ref)
        error_m = float(np.linalg.norm(x_true[S.POS] - x_ref[S.POS]))  # where it really is
        if not (math.isfinite(error_m) and error_m <= case.max_error_m):
            ok, reason = False, lost_reason(t - t1, error_m)
            break
        if math.isfinite(core.last_ground_contact_s):  # flown into the ground: a crash
            ok, reason = False, ground_reason(t - t1)
            break
        in_flight.append(target)  # what acts now is what was sent n_delay periods ago
        core.step(dt, in_flight.popleft() if len(in_flight) > n_delay else in_flight[0])
    return outcome(ok, reason, np.array(ts), np.array(xs_true), np.array(xs), np.array(refs))


def lost_reason(t_s: float, error_m: float) -> str:
    return f"tracking lost at t {t_s:.2f} s: error {error_m:.1f} m"


def ground_reason(t_s: float) -> str:
    return f"reached the ground at t {t_s:.2f} s"


def outcome(ok: bool, reason: str, t: Any, x_true: Any, x_est: Any, x_ref: Any
            ) -> dict[str, Any]:
    """The metrics are the truth's; rmse_est_m is what the app's own summary would say (its
    estimate against the reference), for comparison with flights over MAVLink."""
    truth = tracking_summary(t, x_true, x_ref)
    seen = tracking_summary(t, x_est, x_ref)
    return {"ok": ok, "reason": reason, **truth, "rmse_est_m": seen["rmse_m"],
            "max_error_est_m": seen["max_error_m"]}
