"""Campaigns: seeded dispersions, the engines (process pool and a real Dask LocalCluster) giving
identical results, kill and resume, bad configs, and the MAVLink validation."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from test_offboard_app import ROOT

from campaign.cases import case_config, fly
from campaign.config import CampaignError, parse_campaign
from campaign.engine import CASES_FILE, case_seed, read_done, run_cases, run_chunk
from offboard import cli

SMALL = """
[campaign]
controllers = ["lqi", "position"]
trajectory = "helix"
duration_s = {duration}
n = {n}
seed = 7

[dispersion]
mass_scale = {{ dist = "uniform", low = 0.9, high = 1.1 }}
wind_mean_m_s = {{ dist = "uniform", low = 0.0, high = 3.0 }}
turbulence_sigma_m_s = {{ dist = "loguniform", low = 0.1, high = 1.0 }}
hover_thrust_error = {{ dist = "normal", mean = 0.0, std = 0.05, low = -0.1, high = 0.1 }}
link_latency_s = 0.02
"""


def small(tmp_path: Path, n: int = 4, duration: float = 3.0) -> Path:
    path = tmp_path / "c.toml"
    path.write_text(SMALL.format(n=n, duration=duration))
    return path


def metrics(rows: list[dict]) -> list[tuple]:
    return [(r["case"], r["controller"], r["ok"], r["rmse_m"], r["max_error_m"]) for r in rows]


def test_dispersions_sample_what_the_config_says() -> None:
    import tomllib
    cfg = parse_campaign(tomllib.loads(SMALL.format(n=4000, duration=3.0)), "test")
    draws = {k: np.array([cfg.case_params(i)[k] for i in range(4000)])
             for k in ("mass_scale", "turbulence_sigma_m_s", "hover_thrust_error",
                       "link_latency_s", "inertia_scale")}
    m = draws["mass_scale"]
    assert m.min() >= 0.9 and m.max() <= 1.1 and abs(m.mean() - 1.0) < 0.005
    assert abs(np.std(m) - 0.2 / math.sqrt(12)) < 0.003  # uniform
    t = draws["turbulence_sigma_m_s"]
    assert t.min() >= 0.1 and t.max() <= 1.0
    assert abs(np.log(t).mean() - 0.5 * (np.log(0.1) + np.log(1.0))) < 0.03  # log-uniform
    h = draws["hover_thrust_error"]
    assert h.min() >= -0.1 and h.max() <= 0.1 and abs(h.mean()) < 0.003
    assert 0.04 < np.std(h) < 0.05  # a normal of std 0.05 truncated at 2 sigma: 0.044
    assert np.all(draws["link_latency_s"] == 0.02)  # fixed
    assert np.all(draws["inertia_scale"] == 1.0)  # not dispersed: nominal
    # a case is its index, and a parameter's draw does not depend on what else is dispersed
    fewer = tomllib.loads(SMALL.format(n=4000, duration=3.0))
    del fewer["dispersion"]["wind_mean_m_s"]
    other = parse_campaign(fewer, "test")
    for i in (0, 17, 3999):
        a, b = cfg.case_params(i), other.case_params(i)
        assert a["mass_scale"] == b["mass_scale"] and a["hover_thrust_error"] == \
            b["hover_thrust_error"]
        assert b["wind_mean_m_s"] == 0.0 and a["wind_mean_m_s"] > 0.0
    assert cfg.case_params(17) != cfg.case_params(18)


def test_a_truncated_normal_puts_no_mass_on_its_bounds() -> None:
    """Bounds that cut deep (the mean 3 std above high): drawn by the inverse CDF, no draw sits
    on a bound (redrawing 1000 times and then clipping put 26 % there) and the draws are
    scipy's truncated normal."""
    import tomllib
    from scipy import stats
    data = tomllib.loads(SMALL.format(n=2000, duration=3.0))
    data["dispersion"] = {"hover_thrust_error": {"dist": "normal", "mean": 0.45, "std": 0.05,
                                                 "low": 0.1, "high": 0.3}}
    cfg = parse_campaign(data, "test")
    h = np.array([cfg.case_params(i)["hover_thrust_error"] for i in range(2000)])
    assert h.min() > 0.1 and h.max() < 0.3
    assert np.count_nonzero(h == 0.3) == 0 and len(np.unique(h)) == len(h)
    ref = stats.truncnorm((0.1 - 0.45) / 0.05, (0.3 - 0.45) / 0.05, loc=0.45, scale=0.05)
    assert stats.kstest(h, ref.cdf).pvalue > 0.01
    assert h.mean() == pytest.approx(ref.mean(), abs=0.002)  # 0.2866: most of it near high


def test_streams_are_keyed_by_name_not_position(monkeypatch: pytest.MonkeyPatch) -> None:
    """A parameter added to the code, ahead of the others, leaves their draws (and the wind's
    direction) as they were; the world's and the validation's streams are none of a case's."""
    import tomllib
    import zlib

    import campaign.config as cc
    cfg = parse_campaign(tomllib.loads(SMALL.format(n=20, duration=3.0)), "test")
    before = [cfg.case_params(i) for i in range(20)]
    names = [*cc.DISPERSIONS, *cc.STREAMS]
    monkeypatch.setattr(cc, "DISPERSIONS", {"added_s": ("a new parameter", (0.0, 1.0)),
                                            **cc.DISPERSIONS})
    monkeypatch.setattr(cc, "NOMINAL", {"added_s": 0.5, **cc.NOMINAL})
    data = tomllib.loads(SMALL.format(n=20, duration=3.0))
    data["dispersion"] = {"added_s": {"dist": "uniform", "low": 0.0, "high": 1.0},
                          **data["dispersion"]}
    more = parse_campaign(data, "test")
    after = [more.case_params(i) for i in range(20)]
    for a, b in zip(before, after):
        assert {k: b[k] for k in a} == a
    assert len({b["added_s"] for b in after}) == 20
    assert len({zlib.crc32(x.encode()) for x in names}) == len(names)  # distinct spawn keys
    seen = {tuple(cc.seed_sequence(7, x, i).generate_state(2)) for x in names[:-1]
            for i in range(20)}
    assert not seen & {tuple(cc.seed_sequence(7, "validation", k).generate_state(2))
                       for k in range(20)}


def test_a_chunk_flies_the_single_vehicle_case(tmp_path: Path) -> None:
    import tomllib
    cfg = parse_campaign(tomllib.loads(SMALL.format(n=2, duration=3.0)), "test")
    rows = run_chunk(cfg, [1, 0])
    assert [(r["case"], r["controller"]) for r in rows] == [
        (1, "lqi"), (0, "lqi"), (1, "position"), (0, "position")]
    for row in rows:
        one = fly(cfg.case_params(row["case"]), row["controller"], cfg.trajectory,
                  cfg.duration_s, case_seed(cfg, row["case"]))
        assert row["ok"] == one["ok"] and row["params"] == cfg.case_params(row["case"])
        for key in ("rmse_m", "max_error_m", "rmse_est_m"):  # the batch is the single path
            assert row[key] == pytest.approx(one[key], rel=1e-9, abs=1e-12)
    # every dispersion reaches the flight core the case flies
    from mock_autopilot.runner import MockAutopilot, MockConfig
    from quadmodel import default_vehicle
    p = {**cfg.case_params(1), "inertia_scale": 1.2, "inner_loop_gain_scale": 1.5,
         "drag_scale": 0.5, "motor_time_constant_s": 0.04, "estimator_noise_scale": 2.0}
    case = case_config(p, "lqi", "helix", 3.0, 0)
    assert case.mass_scale == p["mass_scale"] and case.delay_s == 0.02
    wind = case.scenario.world.wind.mean_enu_m_s
    assert math.hypot(wind[0], wind[1]) == pytest.approx(p["wind_mean_m_s"])
    mock = MockAutopilot(MockConfig(scenario=case.scenario, mass_scale=case.mass_scale,
                                    vehicle=case.plant_vehicle, aero=case.plant_aero,
                                    autopilot_params=case.autopilot_params))
    vf = default_vehicle()
    plant = mock.core.plant
    assert plant.params.inertia_kg_m2[0] == pytest.approx(1.2 * vf.vehicle.inertia_kg_m2[0])
    assert plant.params.mass_kg == pytest.approx(p["mass_scale"] * vf.vehicle.mass_kg)
    assert plant.params.motor_time_constant_s == pytest.approx(0.04)
    assert plant.aero.rotor_drag_n_s_m[0] == pytest.approx(0.5 * vf.aero.rotor_drag_n_s_m[0])
    assert mock.params.get("MC_ROLL_P") == pytest.approx(1.5 * 6.5)
    assert mock.params.get("MC_YAWRATE_P") == pytest.approx(1.5 * 0.2)
    assert case.scenario.estimator.gps_drift_m[0] == pytest.approx(2.0 * 1.27)


def test_dask_local_cluster_gives_what_the_process_pool_gives(tmp_path: Path) -> None:
    pytest.importorskip("distributed")  # the [campaign] extra; CI installs it
    import tomllib
    cfg = parse_campaign(tomllib.loads(SMALL.format(n=4, duration=3.0)), "test")
    # one controller in two blocks: work for both workers (a block costs the same whatever
    # its size, so the test flies as few as show the engines agree)
    cfg = replace(cfg, chunk=2, controllers=("lqi",))
    pool = run_cases(cfg, tmp_path / "pool", workers=1)
    dask = run_cases(cfg, tmp_path / "dask", dask="local", workers=2)
    assert len(pool) == 4
    assert metrics(pool) == metrics(dask)


def test_a_killed_campaign_resumes_and_loses_nothing(tmp_path: Path) -> None:
    config = small(tmp_path, n=8)  # two blocks of 4 per controller
    config.write_text(config.read_text().replace("seed = 7", "seed = 7\nchunk = 4"))
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    args = [sys.executable, "-m", "offboard", "campaign", str(config), "--out", str(out),
            "--workers", "1", "--no-plot"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                            cwd=ROOT, start_new_session=True)
    cases = out / CASES_FILE
    try:
        import asyncio

        async def first_chunk() -> None:
            async with asyncio.timeout(120.0):
                while not (cases.exists() and len(read_done(cases)) >= 4):
                    await asyncio.sleep(0.05)  # polling a file another process writes
        asyncio.run(first_chunk())
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # no chance to tidy up
        proc.wait(timeout=30)
    partial = len(read_done(cases))
    assert 4 <= partial < 16
    kept = cases.read_text().splitlines()[:-2]  # a block half written when the kill came
    cases.write_text("\n".join(kept) + "\n")
    with open(cases, "a", encoding="utf-8") as f:
        f.write('{"case": 7, "contr')  # a line torn by the kill
    rerun = subprocess.run(args, capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    lines = [json.loads(x) for x in cases.read_text().splitlines()
             if x != '{"case": 7, "contr']  # every other line is a whole record
    keys = [(r["case"], r["controller"]) for r in lines]
    assert len(keys) == len(set(keys)) == 16  # every case once, none twice
    import tomllib
    cfg = parse_campaign(tomllib.loads(config.read_text()), "test")
    fresh = run_cases(cfg, tmp_path / "fresh", workers=2)
    results = json.loads((out / "results.json").read_text())
    assert metrics(results["cases"]) == metrics(fresh)
    assert set(results["controllers"]["lqi"]) >= {"success_rate", "rmse_m", "max_error_m",
                                                  "failures"}
    assert set(results["controllers"]["lqi"]["rmse_m"]) == {"p50", "p95", "p99"}
    for other in (args + ["--chunk", "3"], args + ["--n", "6"]):  # other blocks: refused
        again = subprocess.run(other, capture_output=True, text=True, env=env, cwd=ROOT,
                               timeout=60)
        assert again.returncode == 2 and "another campaign" in again.stderr
    config.write_text(config.read_text().replace("seed = 7", "seed = 8"))
    again = subprocess.run(args, capture_output=True, text=True, env=env, cwd=ROOT, timeout=60)
    assert again.returncode == 2 and "another campaign" in again.stderr


@pytest.mark.parametrize("text, needle", [
    ("[campaign]\nn = 0\n", "n must be"),
    ("[campaign]\ncontrollers = ['lqi', 'pid']\n", "controllers"),
    ("[campaign]\n[dispersion]\nmass_scale = { dist = 'gauss', low = 0.9, high = 1.1 }\n",
     "mass_scale.dist"),
    ("[campaign]\n[dispersion]\nmass_scale = { dist = 'uniform', low = 1.1, high = 0.9 }\n",
     "mass_scale"),
    ("[campaign]\n[dispersion]\nweather = 3\n", "weather"),
    ("[campaign]\n[dispersion]\nlink_latency_s = -1\n", "link_latency_s"),
    ("[campaign]\nduration_s = 'long'\n", "duration_s"),
    ("[campaign]\nchunk = 0\n", "chunk"),
    ("[campaign]\n[dispersion]\ninner_loop_gain_scale = 2.5\n", "inner_loop_gain_scale"),
    ("[campaign\n", "not valid TOML"),
])
def test_a_bad_config_exits_2_naming_the_field(tmp_path: Path, text: str, needle: str,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert cli.main(["campaign", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert needle in err and str(path) in err
    assert not (tmp_path / "o" / "results.json").exists()
    with pytest.raises(CampaignError):
        parse_campaign({"campaign": {"n": -1}}, "x")


@pytest.mark.slow
def test_validation_flies_cases_over_mavlink_and_they_agree(tmp_path: Path) -> None:
    out = tmp_path / "v"
    code = cli.main(["campaign", str(small(tmp_path, n=3, duration=10.0)), "--out", str(out),
                     "--workers",
                     "1", "--validate", "1"])
    assert code == 0
    results = json.loads((out / "results.json").read_text())
    v = results["validation"]
    assert len(v["cases"]) == 2 and all(c["ok_mavlink"] for c in v["cases"])
    print(f"validation: {v['cases']}")
    # the same case flown both ways: within 30 % (the link's jitter and the take-off differ)
    assert 0.7 < v["ratio_p50"] < 1.3
    for c in v["cases"]:
        assert 0.7 < c["rmse_inprocess_m"] / c["rmse_mavlink_m"] < 1.3, c
    for name in ("cdf_rmse.png", "rmse_vs_params.png", "failures.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG", name
    assert "MAVLink validation" in (out / "report.md").read_text()
