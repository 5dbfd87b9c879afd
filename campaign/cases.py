"""From a campaign case's parameters to an in-process flight, and its metrics. Pure.

Each dispersed parameter goes where the field puts it: the plant (mass, inertia, drag, motor
lag), the autopilot (its attitude and rate P gains), the world (mean wind, Dryden turbulence),
the estimate (the gps preset's noise and drift, scaled), the link (a round-trip delay) and the
app (its hover thrust, wrong by a fraction). The controller is always designed from the vehicle
file: the dispersions are what it does not know.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

from campaign.batch import fly_cases
from campaign.inprocess import CaseConfig, fly_case
from mock_autopilot.estimator import PRESETS, EstimatorParams
from mock_autopilot.flight import hover_thrust_norm, mock_plant_params
from mock_autopilot.params import PARAMS
from mock_autopilot.scenario import Scenario
from quadmodel import default_vehicle
from quadmodel.params import AeroParams, VehicleFile
from quadmodel.power import PowerParams
from quadmodel.wind import WindParams
from quadmodel.world import WorldParams
from trajectories import make_trajectory

#: PX4 gains the inner-loop dispersion scales
INNER_LOOP_GAINS = ("MC_ROLL_P", "MC_PITCH_P", "MC_YAW_P", "MC_ROLLRATE_P", "MC_PITCHRATE_P",
                    "MC_YAWRATE_P")


def scaled_estimator(base: EstimatorParams, scale: float) -> EstimatorParams:
    """The sensors' errors times ``scale`` (EstimatorParams.scaled: rates, delays, correlation
    times and the filter's tuning kept)."""
    return base.scaled(scale)


def case_config(params: dict[str, float], controller: str, trajectory: str, duration_s: float,
                seed: int, vehicle: VehicleFile | None = None,
                control_rate_hz: float = 100.0) -> CaseConfig:
    vf = vehicle or default_vehicle()
    v = vf.vehicle
    plant = replace(v, inertia_kg_m2=tuple(params["inertia_scale"] * i for i in v.inertia_kg_m2))
    aero = AeroParams(tuple(params["drag_scale"] * d for d in vf.aero.rotor_drag_n_s_m),
                      vf.aero.angular_damping_n_m_s)
    speed, direction = params["wind_mean_m_s"], params["wind_direction_rad"]
    world = WorldParams(
        wind=WindParams(mean_enu_m_s=(speed * math.cos(direction), speed * math.sin(direction),
                                      0.0), turbulence=params["turbulence_sigma_m_s"]),
        power=PowerParams(motor_time_constant_s=params["motor_time_constant_s"]))
    estimator = scaled_estimator(PRESETS["gps"], params["estimator_noise_scale"])
    scenario = Scenario(name="campaign-case", world=world, estimator_preset="gps",
                        estimator=estimator)
    defaults = {d.name: d.default for d in PARAMS}
    gains = {name: float(defaults[name]) * params["inner_loop_gain_scale"]  # type: ignore[arg-type]
             for name in INNER_LOOP_GAINS}
    true_hover = hover_thrust_norm(mock_plant_params(plant, mass_scale=params["mass_scale"]))
    return CaseConfig(make_trajectory(trajectory), vf, controller=controller, scenario=scenario,
                      seed=seed, duration_s=duration_s, control_rate_hz=control_rate_hz,
                      delay_s=params["link_latency_s"], mass_scale=params["mass_scale"],
                      hover_thrust=true_hover * (1.0 + params["hover_thrust_error"]),
                      plant_vehicle=plant, plant_aero=aero, autopilot_params=gains)


def fly_many(params: list[dict[str, float]], controller: str, trajectory: str,
             duration_s: float, seeds: list[int], control_rate_hz: float = 100.0
             ) -> list[dict[str, Any]]:
    """Cases flown together by the batch simulator, one controller: their metrics (never
    raises for a bad flight); each case's are the same in any batch."""
    out: list[dict[str, Any] | None] = [None] * len(params)
    configs = []
    for i, (p, seed) in enumerate(zip(params, seeds)):
        try:
            configs.append((i, case_config(p, controller, trajectory, duration_s, seed,
                                           control_rate_hz=control_rate_hz)))
        except (ValueError, ArithmeticError) as exc:
            out[i] = _failed(exc)
    for (i, _), r in zip(configs, fly_cases([c for _, c in configs])):
        out[i] = r
    return out  # type: ignore[return-value]


def _failed(exc: Exception) -> dict[str, Any]:
    return {"ok": False, "reason": f"{type(exc).__name__}: {exc}", "rmse_m": None,
            "max_error_m": None, "rmse_est_m": None}


def fly(params: dict[str, float], controller: str, trajectory: str, duration_s: float,
        seed: int, control_rate_hz: float = 100.0) -> dict[str, Any]:
    """One case, one controller, on the single-vehicle path (the reference the batch is
    checked against): its metrics (never raises for a bad flight)."""
    try:
        return fly_case(case_config(params, controller, trajectory, duration_s, seed,
                                    control_rate_hz=control_rate_hz))
    except (ValueError, ArithmeticError) as exc:  # a plant that cannot fly, a diverged state
        return _failed(exc)
