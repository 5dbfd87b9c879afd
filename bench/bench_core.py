"""Benchmark of the pure core: one controller step vs one Riccati solve, and the simulation speed,
each beside its floor measured in the same run.

Prints: the median cost of one LQI controller step with the continuous gain (K(0) T(psi), paper
mode, mixer limiter) as the simulation calls it (a RefPoint and the plant's float state) and
with a numpy state and a RefSample, beside the 4x16 product of the law alone (numpy: K @ z and
the law's form; and on plain floats); one continuous-time Riccati solve for the same 16-state design (python-control
``lqr``) and its ratio to the step (target >= 100); the in-process simulation's real-time factor
(plant at 1 kHz, controller at 200 Hz; target >= 60) beside the plant's alone (the same number
of RK4 steps with a held command), each the best of 5 interleaved runs.
Run: ``python bench/bench_core.py`` (about 10 s).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np

from offboard.controller import LqiController, mixer_limiter
from offboard.design import Design, DesignModel
from offboard.schedule import gain_rows, make_schedule, times_rows
from offboard.simulate import SimConfig, plant_params, simulate
from quadmodel import Mixer, default_vehicle, hover_state
from quadmodel.plant import Plant
from trajectories import Helix, SmoothStart

STEP_TARGET_US = 10.0
CARE_RATIO_TARGET = 100.0
RTF_TARGET = 60.0


def _median_us(fn: Callable[[], object], repeats: int, warmup: int = 20) -> float:
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        fn()
        samples.append((time.perf_counter_ns() - t0) / 1e3)
    return statistics.median(samples)


def _plant_only_s(vehicle: object, cfg: SimConfig, x0: object) -> float:
    """Wall time of the plant alone over cfg's duration: the simulation's RK4 steps with the
    command held at hover (no controller, no log)."""
    plant = Plant(plant_params(vehicle, cfg), x0, cfg.disturbance, Mixer(vehicle))  # type: ignore[arg-type]
    plant.command((vehicle.gravity_m_s2, 0.0, 0.0, 0.0))  # type: ignore[attr-defined]
    steps = (int(round(cfg.duration_s * cfg.control_rate_hz)) + 1) * int(
        round(cfg.plant_rate_hz / cfg.control_rate_hz))
    dt, advance = 1.0 / cfg.plant_rate_hz, plant.advance
    t0 = time.perf_counter()
    for _ in range(steps):
        advance(dt)
    return time.perf_counter() - t0


def main() -> None:
    vehicle = default_vehicle().vehicle
    design = Design(DesignModel("paper", vehicle), integral=True)
    schedule = make_schedule(design, "continuous")
    controller = LqiController(design, schedule, mixer_limiter(Mixer(vehicle)))
    traj = Helix()
    ref = traj.sample(3.0)
    point = traj.point(3.0)
    x = hover_state(ref.pos_enu_m + 0.1, float(ref.yaw_rad) + 0.05)
    x_floats = tuple(x.tolist())
    clock = iter(np.arange(1e7) * 0.005)

    step_us = _median_us(lambda: controller.update(next(clock), x_floats, point), 20000)
    step_np_us = _median_us(lambda: controller.update(next(clock), x.copy(), ref), 5000)
    k, z = schedule.gain(1.234), np.linspace(-1.0, 1.0, 16)
    rows, z_floats = gain_rows(k), z.tolist()
    law_np_us = _median_us(lambda: k @ z, 20000)
    dx, sigma, u_ss = z[:12].copy(), z[12:].copy(), np.array([9.81, 0.0, 0.0, 0.0])
    law_form_us = _median_us(lambda: u_ss - k[:, :12] @ dx - k[:, 12:] @ sigma, 20000)
    law_float_us = _median_us(lambda: times_rows(rows, z_floats), 20000)
    gain_us = _median_us(lambda: schedule.gain(1.234), 20000)
    feedback_us = _median_us(lambda: schedule.feedback(1.234, z_floats), 20000)
    care_us = _median_us(lambda: design.gain(1.234), 300)
    ok = lambda good: "ok" if good else "MISSED"  # noqa: E731
    print(f"controller step (continuous gain, LQI, mixer limiter; RefPoint, float state): "
          f"{step_us:7.1f} us  (target <= {STEP_TARGET_US:.0f} us: {ok(step_us <= STEP_TARGET_US)})")
    print(f"  the same with a numpy state and a RefSample:                          "
          f"{step_np_us:7.1f} us")
    print(f"  floor: the law's 4x16 product alone, numpy K @ z:                     "
          f"{law_np_us:7.1f} us")
    print(f"  floor: the law in numpy, u_ss - K1 dx - K2 sigma (Eq. 29):            "
          f"{law_form_us:7.1f} us")
    print(f"  floor: the same product on plain floats (unrolled):                   "
          f"{law_float_us:7.1f} us")
    print(f"  the scheduled gain K(0)T(psi) as an array (not in the step):          "
          f"{gain_us:7.1f} us")
    print(f"  the step's feedback K(0)(T(psi) e) on floats:                         "
          f"{feedback_us:7.1f} us")
    ratio = care_us / step_us
    print(f"one CARE solve (python-control lqr, 16 states):                         "
          f"{care_us:7.1f} us")
    print(f"ratio CARE / controller step:                                           "
          f"{ratio:7.1f}     (target >= {CARE_RATIO_TARGET:.0f}: {ok(ratio >= CARE_RATIO_TARGET)})")

    duration_s = 20.0
    cfg = SimConfig(duration_s=duration_s)
    shaped = SmoothStart(traj, 5.0)
    x0 = hover_state(shaped.sample(0.0).pos_enu_m, 0.0)
    sim_s, plant_s = [], []
    for _ in range(5):  # interleaved, the best of each: a load spike slows one run, not all
        t0 = time.perf_counter()
        simulate(controller, shaped, vehicle, cfg)
        sim_s.append(time.perf_counter() - t0)
        plant_s.append(_plant_only_s(vehicle, cfg, x0))
    rtf, rtf_plant = duration_s / min(sim_s), duration_s / min(plant_s)
    print(f"in-process simulation: {duration_s:.0f} s simulated in {min(sim_s):.2f} s wall: "
          f"real-time factor {rtf:.1f}x (target >= {RTF_TARGET:.0f}: {ok(rtf >= RTF_TARGET)}; "
          f"plant 1 kHz RK4, controller 200 Hz)")
    print(f"  floor: the plant alone, the same RK4 steps with a held command:       "
          f"{rtf_plant:5.1f}x ({min(plant_s):.2f} s)")


if __name__ == "__main__":
    main()
