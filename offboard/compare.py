"""``offboard compare``: controllers against one another over MAVLink, in identical worlds.

Each controller is one flight of this app, as a user runs it (two processes: the app and its
embedded mock autopilot), with the same trajectory, scenario and seed, so the mock's world
(wind, turbulence, estimate noise) is the same for every one; the radio's loss draws follow the
traffic, which differs between controllers:

- ``lqi``: the gain-scheduled LQI (SET_ATTITUDE_TARGET);
- ``lqr``: the same without the integral term (``--no-integral``);
- ``position``: the reference as SET_POSITION_TARGET_LOCAL_NED with velocity, acceleration, yaw
  and yaw-rate feed-forward, flown by the autopilot's own position controller with PX4's
  default gains (the baseline every MAVSDK offboard user has).

Outputs in DIR: compare.json, compare.md, path.png, error.png, attitude.png, and each flight's
folder (flight.csv, flight.tlog, summary.json).
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from quadmodel import state as S

#: controller name -> the flight options that make it
CONTROLLERS: dict[str, list[str]] = {
    "lqi": [],
    "lqr": ["--no-integral"],
    "position": ["--setpoint", "position"],
}
FLIGHT_TIMEOUT_S = 1800.0


def flight_command(name: str, traj: str, scenario: str, seed: int, duration_s: float,
                   speed: float, out: Path, extra: list[str]) -> list[str]:
    """The ``offboard`` command line that flies controller ``name``."""
    return ["offboard", "--traj", traj, "--scenario", scenario, "--seed", str(seed),
            "--duration", f"{duration_s:g}", "--speed", "max" if math.isinf(speed) else f"{speed:g}",
            *CONTROLLERS[name],
            *extra, "--no-plot", "--log", str(out / name), "--summary",
            str(out / name / "summary.json")]


def read_track(csv_path: Path) -> dict[str, np.ndarray]:
    """The tracking phase of a flight's CSV: t, state, reference, u (commanded)."""
    with open(csv_path, newline="", encoding="utf-8") as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "track"]

    def col(names: list[str]) -> np.ndarray:
        return np.array([[float(r[n]) for n in names] for r in rows]).reshape(len(rows), -1)

    return {"t": col(["t_s"])[:, 0],
            "x": col([f"x_{n}" for n in S.STATE_NAMES]),
            "x_ref": col([f"ref_{n}" for n in S.STATE_NAMES]),
            "u": col([f"u{i}" for i in range(1, 5)])}


def run_compare(traj: str, scenario: str, controllers: list[str], out: Path, *,
                duration_s: float = 30.0, speed: float = 10.0, seed: int = 0,
                extra: list[str] | None = None, plots: bool = True,
                progress: Any = None) -> dict[str, Any]:
    """Fly each controller and write the comparison; returns compare.json's content. An out
    folder that holds an earlier comparison or flight is refused (ValueError naming it):
    a comparison never merges with, or overwrites, another run."""
    from offboard.cli import FLIGHT_OUTPUTS
    earlier = [out / "compare.json"] + [out / name / f for name in controllers
                                        for f in FLIGHT_OUTPUTS]
    if found := [p for p in earlier if p.exists()]:
        raise ValueError(f"argument --out: {out} holds an earlier run ({found[0]}): choose a "
                         "new folder")
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {}
    commands: dict[str, str] = {}
    t0 = time.perf_counter()
    for name in controllers:
        cmd = flight_command(name, traj, scenario, seed, duration_s, speed, out, extra or [])
        commands[name] = " ".join(cmd)
        proc = subprocess.run([sys.executable, "-m", "offboard", *cmd[1:]], capture_output=True,
                              text=True, timeout=FLIGHT_TIMEOUT_S, check=False)
        summary_path = out / name / "summary.json"
        if summary_path.exists():
            s = json.loads(summary_path.read_text("utf-8"))
        else:
            s = {"ok": False, "reason": proc.stderr.strip().splitlines()[-1:] or ["no summary"]}
        results[name] = {"ok": bool(s.get("ok")), "rmse_m": s.get("rmse_m"),
                         "max_error_m": s.get("max_error_m"), "ss_error": s.get("ss_error"),
                         "reason": s.get("reason"), "exit_code": proc.returncode}
        if progress is not None:
            progress(name, results[name])
    data = {"traj": traj, "scenario": scenario, "seed": seed, "duration_s": duration_s,
            "speed": "max" if math.isinf(speed) else speed, "controllers": results, "commands": commands,
            "wall_time_s": round(time.perf_counter() - t0, 1)}
    (out / "compare.json").write_text(json.dumps(data, indent=2) + "\n", "utf-8")
    (out / "compare.md").write_text(markdown(data), "utf-8")
    if plots:
        tracks = {n: read_track(out / n / "flight.csv") for n in controllers
                  if (out / n / "flight.csv").exists()}
        figures(out, {n: t for n, t in tracks.items() if len(t["t"]) > 1},
                f"{traj} in {scenario} (seed {seed})")
    return data


def markdown(data: dict[str, Any]) -> str:
    def f(v: Any) -> str:
        return "n/a" if v is None else f"{v:.4f}"
    lines = [f"# {data['traj']} in {data['scenario']} (seed {data['seed']}, "
             f"{data['duration_s']:g} s of tracking)", "",
             "| controller | ok | rmse_m | max_error_m | ss x | ss y | ss z | ss psi |",
             "|---|---|---|---|---|---|---|---|"]
    for name, r in data["controllers"].items():
        ss = r.get("ss_error") or {}
        lines.append(f"| {name} | {r['ok']} | {f(r['rmse_m'])} | {f(r['max_error_m'])} | "
                     + " | ".join(f(ss.get(a)) for a in ("x", "y", "z", "psi")) + " |")
    lines += ["", "Each row is one flight over MAVLink against the embedded mock:", ""]
    lines += [f"- {name}: `{cmd}`" for name, cmd in data["commands"].items()]
    return "\n".join(lines) + "\n"


def figures(out: Path, tracks: dict[str, dict[str, np.ndarray]], title: str) -> None:
    """Overlays: the path (top view), the position error over time, the commanded tilt."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    if not tracks:
        return
    fig, ax = plt.subplots(figsize=(7, 6), constrained_layout=True)
    ref = next(iter(tracks.values()))["x_ref"]
    ax.plot(ref[:, S.X], ref[:, S.Y], color="k", linestyle=":", linewidth=1.6, label="reference")
    for name, tr in tracks.items():
        ax.plot(tr["x"][:, S.X], tr["x"][:, S.Y], linewidth=1.0, label=name)
    ax.set(xlabel="x east [m]", ylabel="y north [m]", title=f"Path: {title}", aspect="equal")
    ax.legend(loc="best", fontsize=8)
    fig.savefig(out / "path.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(9, 4), constrained_layout=True)
    for name, tr in tracks.items():
        err = np.linalg.norm(tr["x"][:, S.POS] - tr["x_ref"][:, S.POS], axis=1)
        ax.plot(tr["t"] - tr["t"][0], err, linewidth=1.0, label=name)
    ax.set(xlabel="t from the track's start [s]", ylabel="position error [m]",
           title=f"Position error: {title}")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.savefig(out / "error.png", dpi=110)
    plt.close(fig)
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True, constrained_layout=True)
    for name, tr in tracks.items():
        for ax, i, label in ((axes[0], 1, "phi_sp [rad]"), (axes[1], 2, "theta_sp [rad]")):
            ax.plot(tr["t"] - tr["t"][0], tr["u"][:, i], linewidth=1.0, label=name)
            ax.set(ylabel=label)
            ax.grid(alpha=0.3)
    axes[0].set_title(f"Commanded attitude (ENU/FLU; the autopilot's for position): {title}")
    axes[1].set(xlabel="t from the track's start [s]")
    axes[0].legend(loc="best", fontsize=8)
    fig.savefig(out / "attitude.png", dpi=110)
    plt.close(fig)
