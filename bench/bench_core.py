"""Benchmark of the pure core: one controller step vs one Riccati solve, and the simulation speed.

Prints: the median cost of one LQI controller step with the continuous gain (K(0) T(psi)), of one
continuous-time Riccati solve for the same 16-state design (python-control ``lqr``), their
ratio, and the in-process simulation's real-time factor (simulated s per wall s; plant at 1 kHz,
controller at 200 Hz). Run: ``python bench/bench_core.py``.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from offboard.controller import LqiController, mixer_limiter
from offboard.design import Design, DesignModel
from offboard.schedule import make_schedule
from offboard.simulate import SimConfig, simulate
from quadmodel import Mixer, default_vehicle, hover_state
from trajectories import Helix, SmoothStart


def _median_us(fn, repeats: int, warmup: int = 20) -> float:  # type: ignore[no-untyped-def]
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        fn()
        samples.append((time.perf_counter_ns() - t0) / 1e3)
    return statistics.median(samples)


def main() -> None:
    vehicle = default_vehicle().vehicle
    design = Design(DesignModel("paper", vehicle), integral=True)
    schedule = make_schedule(design, "continuous")
    controller = LqiController(design, schedule, mixer_limiter(Mixer(vehicle)))
    traj = Helix()
    ref = traj.sample(3.0)
    x = hover_state(ref.pos_enu_m + 0.1, float(ref.yaw_rad) + 0.05)
    clock = iter(np.arange(1e7) * 0.005)

    step_us = _median_us(lambda: controller.update(next(clock), x.copy(), ref), 5000)
    gain_us = _median_us(lambda: schedule.gain(1.234), 20000)
    care_us = _median_us(lambda: design.gain(1.234), 300)
    print(f"controller step (continuous gain, LQI, incl. mixer limiter): {step_us:9.1f} us")
    print(f"  of which the scheduled gain K(0)T(psi):                   {gain_us:9.1f} us")
    print(f"one CARE solve (python-control lqr, 16 states):              {care_us:9.1f} us")
    print(f"ratio CARE / controller step:                                {care_us / step_us:9.1f}")

    duration_s = 20.0
    cfg = SimConfig(duration_s=duration_s)
    t0 = time.perf_counter()
    simulate(controller, SmoothStart(traj, 5.0), vehicle, cfg)
    wall = time.perf_counter() - t0
    print(f"in-process simulation: {duration_s:.0f} s simulated in {wall:.2f} s wall "
          f"(real-time factor {duration_s / wall:.1f}x; plant 1 kHz RK4, controller 200 Hz)")


if __name__ == "__main__":
    main()
