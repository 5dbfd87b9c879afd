"""``offboard study``: the paper's three simulation cases, in-process, beside the paper's numbers.

Cases (paper mode, design model ``paper``): helix and Lissajous x {LQR, LQI} x {discrete,
continuous} gain; plus the feedforward variant (beyond the paper) of the LQI with continuous
gain. Writes results.json (DESIGN.md section 9), results.md and PNG figures like Figs. 3-7.
"""

from __future__ import annotations

import json
import math
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from offboard import metrics
from offboard.controller import LqiController, mixer_limiter
from offboard.design import Design, DesignModel, Weights
from offboard.plots import error_figure, inputs_figure, tracking_figure
from offboard.schedule import SCHEDULE_KINDS, make_schedule, max_rel_error_vs_care
from offboard.simulate import SimConfig, SimLog, simulate
from quadmodel.mixer import Mixer
from quadmodel.params import VehicleFile, default_vehicle
from trajectories import Helix, Lissajous, SmoothStart, Trajectory

#: The paper's steady-state errors (Section 4): (gain-scheduled LQR, gain-scheduled LQI).
PAPER_SS_ERROR = {
    "helix": {"psi": (4.3854, 0.222), "z": (0.1155, 0.0059)},
    "lissajous": {"psi": (0.0865, 0.0376), "z": (0.00, 0.04)},
}
#: The reductions as the paper prints them (they do not all follow from its values).
PAPER_PRINTED_REDUCTION = {("helix", "psi"): "95.6 %", ("helix", "z"): "94.8 %",
                           ("lissajous", "psi"): "56.5 %", ("lissajous", "z"): "4 % increase"}
LAWS = ("lqr", "lqi")


@dataclass(frozen=True, slots=True)
class StudyConfig:
    """What the study flies: the simulation (duration, rates) and the two references."""

    sim: SimConfig = field(default_factory=SimConfig)
    helix: Helix = field(default_factory=Helix)
    lissajous: Lissajous = field(default_factory=Lissajous)
    ramp_s: float = 5.0  #: smooth start from rest (trajectories.shaping), same for every case
    gain_check_headings: int = 64
    seed: int = 0

    def trajectories(self) -> dict[str, Trajectory]:
        return {"helix": SmoothStart(self.helix, self.ramp_s),
                "lissajous": SmoothStart(self.lissajous, self.ramp_s)}


def _case_metrics(log: SimLog, mixer: Mixer) -> dict[str, Any]:
    errors = metrics.tracking_errors(log.x, log.x_ref)
    return {
        "ss_error": metrics.ss_error(errors),
        "rmse": metrics.rmse(errors),
        "chattering": metrics.chattering(log.t_s, log.u_cmd, mixer.input_range()),
        "saturated_fraction": float(log.saturated.mean()),
    }


def run_study(out_dir: Path, config: StudyConfig = StudyConfig(),
              vehicle_file: VehicleFile | None = None, plots: bool = True,
              progress: Any = None) -> dict[str, Any]:
    """Run every case, write results.json, results.md and the figures into out_dir."""
    out_dir.mkdir(parents=True, exist_ok=True)
    vf = vehicle_file or default_vehicle()
    vehicle = vf.vehicle
    mixer = Mixer(vehicle)
    sim = config.sim
    model = DesignModel("paper", vehicle)
    weights = Weights()
    designs = {law: Design(model, weights, integral=(law == "lqi")) for law in LAWS}
    schedules = {(law, kind): make_schedule(designs[law], kind)
                 for law in LAWS for kind in SCHEDULE_KINDS}
    t_start = time.perf_counter()
    cases: dict[str, Any] = {}
    logs: dict[str, SimLog] = {}
    runs = [(traj, law, kind, False) for traj in ("helix", "lissajous") for law in LAWS
            for kind in SCHEDULE_KINDS]
    runs += [(traj, "lqi", "continuous", True) for traj in ("helix", "lissajous")]
    for traj_name, law, kind, ff in runs:
        key = f"{traj_name}_{law}_{kind}"
        controller = LqiController(designs[law], schedules[(law, kind)], mixer_limiter(mixer),
                                   feedforward=ff)
        log = simulate(controller, config.trajectories()[traj_name], vehicle, sim)
        logs[f"ff_{key}" if ff else key] = log
        if not ff:
            cases[key] = _case_metrics(log, mixer)
        if progress:
            progress(f"{'ff ' if ff else ''}{key}")
    feedforward = {key[3:]: _case_metrics(log, mixer) for key, log in logs.items()
                   if key.startswith("ff_")}
    rng = np.random.default_rng(config.seed)
    headings = rng.uniform(-4 * math.pi, 4 * math.pi, config.gain_check_headings)
    gain_err = max(max_rel_error_vs_care(designs[law], schedules[(law, "continuous")], headings)
                   for law in LAWS)
    results: dict[str, Any] = {
        "cases": cases,
        "feedforward": feedforward,
        "gain_check": {"max_rel_error_vs_care": gain_err,
                       "headings": int(config.gain_check_headings),
                       "method": "RotationSchedule K(0)T(psi)" if designs["lqi"].rotation_exact
                       else "periodic spline table"},
        "paper": {traj: {axis: {"lqr": v[0], "lqi": v[1]} for axis, v in d.items()}
                  for traj, d in PAPER_SS_ERROR.items()},
        "config": {
            "vehicle": vf.source,
            "design_model": "paper",
            "weights": asdict(weights),
            "duration_s": sim.duration_s,
            "plant_rate_hz": sim.plant_rate_hz,
            "control_rate_hz": sim.control_rate_hz,
            "helix": asdict(config.helix),
            "lissajous": asdict(config.lissajous),
            "ramp_s": config.ramp_s,
        },
        "wall_time_s": time.perf_counter() - t_start,
        "platform": platform.platform(),
    }
    (out_dir / "results.json").write_text(json.dumps(results, indent=2) + "\n", "utf-8")
    (out_dir / "results.md").write_text(results_markdown(results), "utf-8")
    if plots:
        write_figures(out_dir, logs)
    return results


def write_figures(out_dir: Path, logs: dict[str, SimLog]) -> list[Path]:
    """Figs. 3-7 of the paper from our runs, plus the feedforward comparison."""
    figs = [
        ("fig3_helix_lqr.png", "Fig. 3: helix, gain-scheduled LQR", "helix_lqr_discrete"),
        ("fig4_helix_lqi.png", "Fig. 4: helix, gain-scheduled integral LQR", "helix_lqi_discrete"),
        ("fig5_lissajous_lqr.png", "Fig. 5: Lissajous, gain-scheduled LQR",
         "lissajous_lqr_discrete"),
        ("fig6_lissajous_lqi.png", "Fig. 6: Lissajous, gain-scheduled integral LQR",
         "lissajous_lqi_discrete"),
    ]
    paths = [tracking_figure(out_dir / name, title, logs[key].t_s, logs[key].x, logs[key].x_ref)
             for name, title, key in figs]
    paths.append(inputs_figure(
        out_dir / "fig7_helix_inputs.png", "Fig. 7: control input on the helix (LQI)",
        {"(a) gain-scheduled (discrete)": (logs["helix_lqi_discrete"].t_s,
                                           logs["helix_lqi_discrete"].u_cmd),
         "(b) continuous gain": (logs["helix_lqi_continuous"].t_s,
                                 logs["helix_lqi_continuous"].u_cmd)}))
    for traj in ("helix", "lissajous"):
        runs = {name: (logs[key].t_s, metrics.tracking_errors(logs[key].x, logs[key].x_ref))
                for name, key in (("LQI, paper mode", f"{traj}_lqi_continuous"),
                                  ("LQI + feedforward", f"ff_{traj}_lqi_continuous"))}
        paths.append(error_figure(out_dir / f"feedforward_{traj}.png",
                                  f"{traj}: tracking error with and without feedforward", runs))
    return paths


def _fmt(v: float | None, digits: int = 4) -> str:
    return "n/a" if v is None else f"{v:.{digits}g}"


def results_markdown(results: dict[str, Any]) -> str:
    """results.md: our figures beside the paper's."""
    cases = results["cases"]
    lines = ["# Study results", "",
             "Steady-state error = mean |error| over the last 25 % of the run (m; psi in rad). "
             "See docs/results.md for definitions and why our numbers differ from the paper's.", "",
             "## Integral term: gain-scheduled LQR vs LQI (discrete gain, paper mode)", "",
             "| trajectory | output | paper LQR | paper LQI | paper reduction (printed; from its values) "
             "| ours LQR | ours LQI | ours reduction |",
             "|---|---|---|---|---|---|---|---|"]
    for traj, axes in PAPER_SS_ERROR.items():
        for axis, (p_lqr, p_lqi) in axes.items():
            o_lqr = cases[f"{traj}_lqr_discrete"]["ss_error"][axis]
            o_lqi = cases[f"{traj}_lqi_discrete"]["ss_error"][axis]
            p_red = metrics.reduction_percent(p_lqr, p_lqi)
            o_red = metrics.reduction_percent(o_lqr, o_lqi)
            from_values = "n/a" if p_red is None else f"{p_red:.3g} %"
            lines.append(f"| {traj} | {axis} | {p_lqr} | {p_lqi} "
                         f"| {PAPER_PRINTED_REDUCTION[(traj, axis)]}; {from_values} "
                         f"| {_fmt(o_lqr)} | {_fmt(o_lqi)} | {_fmt(o_red, 3)} % |")
    lines += ["", "## All cases", "",
              "| case | ss x | ss y | ss z | ss psi | rmse x | rmse y | rmse z | rmse psi "
              "| chattering | saturated |", "|---" * 11 + "|"]
    for key, c in cases.items():
        ss, rm = c["ss_error"], c["rmse"]
        lines.append(f"| {key} | " + " | ".join(_fmt(ss[a]) for a in metrics.AXES) + " | "
                     + " | ".join(_fmt(rm[a]) for a in metrics.AXES)
                     + f" | {_fmt(c['chattering']['mean'])} | {c['saturated_fraction']:.3f} |")
    lines += ["", "## Chattering: discrete vs continuous gain (mean normalized |du|/dt, 1/s)", "",
              "| case | discrete | continuous | continuous / discrete |", "|---|---|---|---|"]
    for traj in ("helix", "lissajous"):
        for law in LAWS:
            d = cases[f"{traj}_{law}_discrete"]["chattering"]["mean"]
            c = cases[f"{traj}_{law}_continuous"]["chattering"]["mean"]
            lines.append(f"| {traj} {law} | {_fmt(d)} | {_fmt(c)} | {_fmt(c / d, 3)} |")
    lines += ["", "## Feedforward (beyond the paper): LQI, continuous gain", "",
              "| trajectory | axis | paper-mode LQI | with feedforward | reduction |",
              "|---|---|---|---|---|"]
    for traj in ("helix", "lissajous"):
        base = cases[f"{traj}_lqi_continuous"]["ss_error"]
        ff = results["feedforward"][f"{traj}_lqi_continuous"]["ss_error"]
        for axis in metrics.AXES:
            lines.append(f"| {traj} | {axis} | {_fmt(base[axis])} | {_fmt(ff[axis])} "
                         f"| {_fmt(metrics.reduction_percent(base[axis], ff[axis]), 4)} % |")
    g = results["gain_check"]
    lines += ["", "## Gain check", "",
              f"Continuous gain vs a fresh Riccati solution at {g['headings']} random headings "
              f"({g['method']}): max relative error {g['max_rel_error_vs_care']:.2e}.", "",
              f"Wall time {results['wall_time_s']:.1f} s.", ""]
    return "\n".join(lines)
