"""Benchmark of the mock's physics: the cost of one plant step and one FlightCore step.

Prints the median cost of quadmodel.Plant.step (1 kHz RK4 with motor lag and the ground plane)
and of mock_autopilot.flight.FlightCore.step (plant plus the PX4-like controllers at their own
rates, sensor noise on) in each kind of request, and the speed factor each implies if physics
had the CPU to itself (1 s of simulated time is 1000 steps). Reading FlightCore.state builds the
numpy state once per step; telemetry reads it at its own rates, not every step.
Run: ``python bench/bench_flight.py``.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np

from mock_autopilot.flight import (AttitudeTarget, FlightCore, FlightGains, Idle, PLANT_DT_S,
                                   hold_target, hover_thrust_norm, mock_plant_params)
from quadmodel import Disturbance, Plant, default_vehicle, hover_input, hover_state

STEPS_PER_BATCH = 1000  # one simulated second per sample


def _median_us_per_step(fn: Callable[[], object], batches: int = 15, warmup: int = 2) -> float:
    """Median over batches of the mean cost of one call [us]."""
    for _ in range(warmup):
        for _ in range(STEPS_PER_BATCH):
            fn()
    samples = []
    for _ in range(batches):
        t0 = time.perf_counter_ns()
        for _ in range(STEPS_PER_BATCH):
            fn()
        samples.append((time.perf_counter_ns() - t0) / 1e3 / STEPS_PER_BATCH)
    return statistics.median(samples)


def _line(name: str, us: float) -> None:
    print(f"{name:<52s} {us:7.2f} us/step  (max speed factor {1e6 / (us * 1e3):6.1f}x)")


def main() -> None:
    vehicle = mock_plant_params(default_vehicle().vehicle)
    plant = Plant(vehicle, hover_state((0.0, 0.0, 2.0)), Disturbance(wind_enu_m_s=(1, 2, 0)),
                  ground_z_enu_m=0.0)
    plant.command(hover_input(vehicle))
    _line("quadmodel.Plant.step (RK4, motor lag, ground)", _median_us_per_step(
        lambda: plant.step(PLANT_DT_S)))
    _line("quadmodel.Plant.advance (the same, no array returned)", _median_us_per_step(
        lambda: plant.advance(PLANT_DT_S)))

    gains = FlightGains(mpc_thr_hover=hover_thrust_norm(vehicle))

    def core_at(alt_m: float) -> FlightCore:
        core = FlightCore(vehicle, gains, Disturbance(wind_enu_m_s=(1.0, 2.0, 0.0)),
                          np.random.default_rng(1), sensor_noise=True)
        if alt_m > 0:
            core.set_pose((0.0, 0.0, -alt_m))
        return core

    idle = core_at(0.0)
    _line("FlightCore.step, Idle (disarmed on the ground)", _median_us_per_step(
        lambda: idle.step(PLANT_DT_S, Idle())))
    att = core_at(5.0)
    target = AttitudeTarget(np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3),
                            hover_thrust_norm(vehicle))
    _line("FlightCore.step, AttitudeTarget (offboard attitude)", _median_us_per_step(
        lambda: att.step(PLANT_DT_S, target)))
    rates = core_at(5.0)
    rates_target = AttitudeTarget(None, np.array([0.0, 0.0, 0.2]), hover_thrust_norm(vehicle))
    _line("FlightCore.step, AttitudeTarget (offboard body rates)", _median_us_per_step(
        lambda: rates.step(PLANT_DT_S, rates_target)))
    pos = core_at(5.0)
    hold = hold_target(pos.state, gains)
    _line("FlightCore.step, PositionTarget (HOLD)", _median_us_per_step(
        lambda: pos.step(PLANT_DT_S, hold)))
    def step_and_read() -> None:
        pos.step(PLANT_DT_S, hold)
        _ = pos.state

    _line("FlightCore.step + reading FlightCore.state each step", _median_us_per_step(
        step_and_read))


if __name__ == "__main__":
    main()
