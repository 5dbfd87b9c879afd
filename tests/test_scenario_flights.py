"""The LQI app flies every shipped scenario end to end over MAVLink: the real command line with
its embedded mock (two processes), as a user runs it. Bounds sit about 2.5 times above the
figures these lockstepped flights measure, so a regression fails. Bad scenarios are refused with exit code 2 by both programs, naming the field.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: scenario -> (rmse_m bound, max_error_m bound, |z ss error| bound): about 2.5 times what these
#: flights measure (lockstepped, the same on any machine at any load; helix 25 s, seed 0), on
#: the world whose turbulence follows its mean wind and whose estimate is the filter's:
#: calm 0.0028 / 0.0069 / 0.0002, battery-sag 0.0149 / 0.0169 / 0.0131, motor-degraded
#: 0.0433 / 0.1571 / 0.0029, ekf-reset 0.0194 / 0.0442 / 0.0038, gusty 0.124 / 0.282 / 0.012,
#: field-gps 0.077 / 0.141 / 0.0053 (a z figure below 0.4 mm is bounded at 1 mm; battery-sag's
#: bounds were set at 2.5 times its old figures and still hold, at 2 times). storm is not here:
#: the LQI loses it (tests/test_scenario_flights.py::test_storm_ends_safely, docs/mock_autopilot.md)
BOUNDS = {
    "calm": (0.007, 0.018, 0.001),
    "battery-sag": (0.03, 0.036, 0.027),
    "motor-degraded": (0.11, 0.39, 0.0072),
    "ekf-reset": (0.049, 0.11, 0.0095),
    "gusty": (0.31, 0.70, 0.031),
    "field-gps": (0.19, 0.35, 0.013),
}


def run(module: str, args: list[str], timeout_s: float = 300.0) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True,
                          timeout=timeout_s, env=env, cwd=ROOT)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", list(BOUNDS))
def test_lqi_flies_every_shipped_scenario(tmp_path: Path, scenario: str) -> None:
    summary = tmp_path / "s.json"
    # lockstepped (the embedded mock's default): the app's step costs the world 2 ms whatever
    # the machine, so the figures are the flight's, not the machine's
    proc = run("offboard", ["--scenario", scenario, "--traj", "helix", "--duration", "25",
                            "--speed", "max", "--seed", "0", "--summary", str(summary),
                            "--log", str(tmp_path / "log"), "--no-plot"])
    assert proc.returncode == 0, proc.stderr[-2000:]
    s = json.loads(summary.read_text())
    rmse, max_error, z_ss = BOUNDS[scenario]
    print(f"{scenario}: rmse {s['rmse_m']:.4f} max {s['max_error_m']:.4f} "
          f"z ss {s['ss_error']['z']:.4f}")
    assert s["ok"] and s["landed"], s["reason"]
    assert s["rmse_m"] < rmse and s["max_error_m"] < max_error
    assert abs(s["ss_error"]["z"]) < z_ss
    if scenario == "ekf-reset":  # both resets seen and followed, with the jumps they made
        jumps = [r["jump_enu_m"] for r in s["estimator_resets"]]
        assert len(jumps) == 2
        assert jumps[0] == pytest.approx([-0.5, 0.8, -0.2], abs=0.05)  # NED (0.8, -0.5, 0.2)
        # one sample of rtk heading noise (0.5 deg) rides on the measured jump
        assert s["estimator_resets"][1]["jump_psi_rad"] == pytest.approx(-0.15, abs=0.03)


@pytest.mark.slow
def test_storm_ends_safely(tmp_path: Path) -> None:
    """storm (W20 15.4 m/s, moderate turbulence): holding the helix needs more tilt than the
    app's 35 deg limit, so the LQI loses the track; the app says so, ends the flight and lands
    the vehicle, before the error runs away (the 5 m tracking-loss guard)."""
    summary = tmp_path / "s.json"
    proc = run("offboard", ["--scenario", "storm", "--traj", "helix", "--duration", "25",
                            "--speed", "max", "--seed", "0", "--summary", str(summary),
                            "--log", str(tmp_path / "log"), "--no-plot"])
    assert proc.returncode == 1, proc.stderr[-2000:]
    s = json.loads(summary.read_text())
    assert not s["ok"] and s["reason"].startswith("tracking lost: position error")
    assert s["landed"] and s["max_error_m"] < 5.5
    assert "flight failed: tracking lost" in proc.stderr


def test_the_mock_refuses_a_bad_scenario_naming_the_field(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[wind]\nmean_enu_m_s = [1, 2]\n")
    proc = run("mock_autopilot", ["--scenario", str(bad), "--duration", "1"])
    assert proc.returncode == 2
    assert "argument --scenario" in proc.stderr and "mean_enu_m_s" in proc.stderr
    proc = run("mock_autopilot", ["--scenario", "windy", "--duration", "1"])
    assert proc.returncode == 2 and "unknown scenario 'windy'" in proc.stderr
    assert "field-gps" in proc.stderr  # the shipped names are listed
    proc = run("mock_autopilot", ["--link-loss", "1.0", "--duration", "1"])
    assert proc.returncode == 2 and "argument --link-loss" in proc.stderr


def test_the_app_reports_its_mocks_refusal_with_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[estimator]\npreset = 'gps'\nlag_s = 5.0\n")
    proc = run("offboard", ["--scenario", str(bad), "--duration", "5", "--speed", "10",
                            "--log", str(tmp_path / "log"), "--no-plot"], timeout_s=60.0)
    assert proc.returncode == 2
    # the app checks the scenario as the mock will, before anything starts
    assert "argument --scenario" in proc.stderr and "lag_s" in proc.stderr, proc.stderr
    assert not (tmp_path / "log").exists()
