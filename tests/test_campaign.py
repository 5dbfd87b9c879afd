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
    lqi = results["controllers"]["lqi"]
    assert set(lqi) >= {"success_rate", "success_rate_ci95", "rmse_m", "max_error_m",
                        "rmse_est_m", "undetected_failures", "failures"}
    assert set(lqi["rmse_m"]) == {"p50", "p50_ci95", "p95", "p95_ci95", "p95_note", "p99",
                                  "p99_ci95", "p99_note"}  # 8 cases resolve the p50 only
    assert set(results["paired"]) == {"lqi_vs_position"}
    runs = results["runs"]  # the killed run's time counts: up to its last chunk written
    assert len(runs) == 2 and runs[0]["flights"] >= 4 and not results["forced"]
    assert results["total_wall_time_s"] == pytest.approx(runs[0]["wall_time_s"] +
                                                         runs[1]["wall_time_s"])
    assert results["total_wall_time_s"] > results["wall_time_s"] == runs[1]["wall_time_s"]
    assert "runs into this DIR (it was resumed) took" in (out / "report.md").read_text()
    for other in (args + ["--chunk", "3"], args + ["--n", "6"]):  # other blocks: refused
        again = subprocess.run(other, capture_output=True, text=True, env=env, cwd=ROOT,
                               timeout=60)
        assert again.returncode == 2 and "another campaign" in again.stderr
    config.write_text(config.read_text().replace("seed = 7", "seed = 8"))
    again = subprocess.run(args, capture_output=True, text=True, env=env, cwd=ROOT, timeout=60)
    assert again.returncode == 2 and "another campaign" in again.stderr


def _children(pid: int) -> dict[int, str]:
    """The live child processes of ``pid``, each with its start time (/proc/PID/stat)."""
    out = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue  # gone meanwhile
            if int(fields[1]) == pid:  # fields[0] is the state, [1] the ppid, [19] the start
                out[int(entry.name)] = fields[19]
    return out


def _alive(pid: int, start: str) -> bool:
    """Whether the process ``pid`` that started at ``start`` still runs (a zombie does not)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return False
    return fields[19] == start and fields[0] not in ("Z", "X")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_the_pool_workers_die_with_a_killed_campaign(tmp_path: Path) -> None:
    import asyncio
    config = small(tmp_path, n=4, duration=60.0)  # two tasks of 4 x 60 s: busy for a while
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "offboard", "campaign", str(config), "--out",
                             str(tmp_path / "out"), "--workers", "2", "--no-plot"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                            cwd=ROOT, start_new_session=True)
    workers: dict[int, str] = {}
    try:
        async def until(condition: object, timeout: float) -> None:
            async with asyncio.timeout(timeout):
                while not condition():  # type: ignore[operator]
                    await asyncio.sleep(0.05)  # polling processes another process starts

        def pool_started() -> bool:
            workers.update(_children(proc.pid))
            return len(workers) >= 2
        asyncio.run(until(pool_started, 120.0))
        assert proc.poll() is None  # still flying: the workers are busy
        proc.kill()  # the campaign alone, by SIGKILL: no chance to stop its workers
        proc.wait(timeout=30)
        try:
            asyncio.run(until(lambda: not any(_alive(p, s) for p, s in workers.items()), 20.0))
        except TimeoutError:
            pass
        survivors = [p for p, s in workers.items() if _alive(p, s)]
        assert not survivors, f"pool workers {survivors} outlived the campaign"
    finally:
        for pid, start in workers.items():
            if _alive(pid, start):
                os.kill(pid, signal.SIGKILL)
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)


def test_rates_and_percentiles_carry_scipys_intervals() -> None:
    from scipy import stats

    from campaign.stats import percentiles, rate_ci
    for k, n in ((7, 8), (996, 1000), (0, 20), (20, 20)):
        ci = stats.binomtest(k, n).proportion_ci(0.95, method="wilson")
        assert rate_ci(k, n) == [ci.low, ci.high]
    assert rate_ci(0, 0) is None
    x = np.random.default_rng(3).permutation(np.arange(1.0, 101.0))
    p = percentiles(list(x))
    assert p["p50"] == 51.0 and p["p50_ci95"] == [40.0, 61.0]  # the 40th and 61st of 100
    assert p["p95"] == 96.0 and p["p95_ci95"] == [90.0, 100.0]
    # x(l) <= the quantile <= x(u) holds when l <= B < u cases lie below it, B ~ Bin(n, q)
    for (lo, hi), q in (((40, 61), 0.5), ((90, 100), 0.95)):
        assert stats.binom.cdf(hi - 1, 100, q) - stats.binom.cdf(lo - 1, 100, q) >= 0.95
    for q in (50, 95):
        ci = stats.quantile_test(x, p=q / 100).confidence_interval(0.95)
        assert p[f"p{q}_ci95"] == [ci.low, ci.high]
    assert p["p99"] is None and p["p99_ci95"] is None and p["p99_note"].startswith(
        "n too small")
    # failures count as worse than any success: a percentile or bound on them is null
    y = list(np.arange(1.0, 395.0)) + [None] * 6
    p = percentiles(y)
    assert p["p50"] == 201.0 and "p50_note" not in p
    assert p["p99"] is None and p["p99_note"] == "failed" and p["p99_ci95"][1] is None
    assert p["p99_ci95"][0] == stats.quantile_test(np.r_[np.arange(1.0, 395.0), [np.inf] * 6],
                                                   p=0.99).confidence_interval().low < 395


def test_a_percentile_that_n_cannot_resolve_has_no_value() -> None:
    """With 8 cases the p95 and p99 would be the worst case: not resolved, no number."""
    from campaign.stats import cases_needed, percentiles
    p = percentiles([0.3, 0.1, 0.5, 0.2, 0.8, 0.4, 0.6, 0.7])
    assert p["p50"] == 0.5 and p["p50_ci95"] == [0.1, 0.8]  # min and max: 99.2 %
    for q in (95, 99):
        assert p[f"p{q}"] is None and p[f"p{q}_ci95"] is None
        assert p[f"p{q}_note"] == f"n too small (needs n >= {cases_needed(q)})"
    assert (cases_needed(50), cases_needed(95), cases_needed(99)) == (6, 72, 368)
    assert percentiles([0.1] * 71)["p95"] is None and percentiles([0.1] * 72)["p95"] == 0.1
    assert percentiles([])["p50"] is None


def _row(case: int, controller: str, rmse: float | None, ok: bool = True,
         est_max: float = 0.5) -> dict:
    return {"case": case, "controller": controller, "ok": ok,
            "reason": "flight complete" if ok else "tracking lost", "params": {},
            "rmse_m": rmse, "max_error_m": None if rmse is None else 2 * rmse,
            "rmse_est_m": 0.5 * est_max, "max_error_est_m": est_max}


def test_paired_statistics_of_a_controller_always_10_percent_better() -> None:
    from scipy import stats

    from campaign.stats import paired, rate_ci
    b = np.random.default_rng(5).uniform(0.2, 2.0, 60)
    rows_b = {i: _row(i, "b", float(v)) for i, v in enumerate(b)}
    rows_a = {i: _row(i, "a", 0.9 * float(v)) for i, v in enumerate(b)}
    p = paired("a", "b", rows_a, rows_b, np.random.default_rng(0))
    assert p["cases"] == 60 and p["rmse_ratio"]["cases"] == 60
    assert p["rmse_ratio"]["median"] == pytest.approx(0.9)
    assert p["rmse_ratio"]["median_ci95"] == pytest.approx([0.9, 0.9])
    assert p["wins"]["a"]["share"] == 1.0 and p["wins"]["b"]["share"] == 0.0
    assert p["wins"]["a"]["share_ci95"] == rate_ci(60, 60)
    w = stats.wilcoxon(0.9 * b, b)
    assert p["wilcoxon"]["p_value"] == pytest.approx(w.pvalue) and w.pvalue < 1e-6
    assert p["mcnemar"] == {"a_only_failed": 0, "b_only_failed": 0, "both_failed": 0,
                            "p_value": 1.0}
    # failures: b fails 5 cases a finishes, a fails 1, both fail 1 (a win each way, a tie)
    for i in range(5):
        rows_b[i] = _row(i, "b", None, ok=False)
    rows_a[5], rows_a[6], rows_b[6] = (_row(5, "a", None, ok=False),
                                      _row(6, "a", None, ok=False), _row(6, "b", None, ok=False))
    del rows_b[59]  # a case b did not fly (an engine error): no pair
    p = paired("a", "b", rows_a, rows_b, np.random.default_rng(0))
    assert p["cases"] == 59 and p["rmse_ratio"]["cases"] == 52
    assert p["mcnemar"] == {"a_only_failed": 1, "b_only_failed": 5, "both_failed": 1,
                            "p_value": stats.binomtest(1, 6).pvalue}
    assert p["wins"]["a"]["count"] == 57 and p["wins"]["b"]["count"] == 1
    assert p["wins"]["ties"] == 1
    # the bootstrap's interval is scipy's percentile bootstrap of the median
    r = np.random.default_rng(1).lognormal(0.0, 0.3, 40)
    rows_a = {i: _row(i, "a", float(v)) for i, v in enumerate(r)}
    rows_b = {i: _row(i, "b", 1.0) for i in range(40)}
    got = paired("a", "b", rows_a, rows_b, np.random.default_rng(2))["rmse_ratio"]
    ci = stats.bootstrap((r,), np.median, method="percentile", n_resamples=9999,
                         rng=np.random.default_rng(2)).confidence_interval
    assert got["median_ci95"] == pytest.approx([ci.low, ci.high])
    assert got["median_ci95"][0] < np.median(r) < got["median_ci95"][1]


def test_undetected_failures_and_the_estimates_view(tmp_path: Path) -> None:
    """The truth failed while the estimate stayed within the app's 5 m: undetected; engine
    errors are in no rate or percentile."""
    import tomllib

    from campaign.report import aggregate
    cfg = parse_campaign(tomllib.loads(SMALL.format(n=10, duration=3.0)), "test")
    rows = [_row(i, "lqi", 0.1 * (i + 1)) for i in range(7)]
    rows += [_row(7, "lqi", 2.0, ok=False, est_max=0.4),  # the app saw nothing wrong
             _row(8, "lqi", 3.0, ok=False, est_max=6.0),  # the app saw it (tracking lost)
             {"case": 9, "controller": "lqi", "params": {}, "error": "ZeroDivisionError: x"}]
    s = aggregate(cfg, rows)["lqi"]
    assert s["cases"] == 9 and s["success_rate"] == pytest.approx(7 / 9)
    assert s["undetected_failures"]["count"] == 1 and s["undetected_failures"]["cases"] == [7]
    from campaign.stats import rate_ci
    assert s["undetected_failures"]["rate_ci95"] == rate_ci(1, 9)
    assert s["success_rate_ci95"] == rate_ci(7, 9)
    assert [f["case"] for f in s["failures"]] == [7, 8]
    assert s["rmse_est_m"]["p50"] == pytest.approx(0.25)  # case 7 counted, case 8 failed
    from campaign.config import DISPERSIONS
    from campaign.report import UNITS
    assert set(UNITS) == set(DISPERSIONS)  # every parameter's axis has its unit


def test_the_cases_that_raise_are_found_and_memory_errors_are_no_cases() -> None:
    from campaign.engine import fly_isolating
    calls = []

    def fly(idx: list[int]) -> list[dict]:
        calls.append(len(idx))
        if 5 in idx:
            raise ZeroDivisionError("a bug")
        return [{"ok": True, "case": i} for i in idx]
    rows = fly_isolating(fly, list(range(8)))
    assert [("error" in r) for r in rows] == [False] * 5 + [True] + [False] * 2
    assert rows[5]["error"] == "ZeroDivisionError: a bug" and "fly" in rows[5]["traceback"]
    assert [r["case"] for r in rows if "error" not in r] == [0, 1, 2, 3, 4, 6, 7]
    assert calls == [8, 4, 4, 2, 1, 1, 2]  # halves, not one vehicle at a time

    def together(idx: list[int]) -> list[dict]:  # raises only with all four
        if len(idx) == 4:
            raise IndexError("shapes")
        return [{"ok": True} for _ in idx]
    rows = fly_isolating(together, [0, 1, 2, 3])
    assert all(r["error"].startswith("IndexError: shapes (raised by 4 cases") for r in rows)

    def no_memory(idx: list[int]) -> list[dict]:
        raise MemoryError
    with pytest.raises(MemoryError):
        fly_isolating(no_memory, [0, 1])


def test_an_engine_exception_is_an_error_not_a_failure(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """A flight that raises (a bug) is recorded under errors, counts in no rate, is not written
    as a result (a rerun flies it again), and the campaign exits 1 naming it."""
    import tomllib

    import campaign.engine as engine
    config = small(tmp_path, n=4, duration=1.0)
    cfg = parse_campaign(tomllib.loads(config.read_text()), "test")
    bad, real = cfg.case_params(2), engine.fly_many

    def flaky(params: list[dict], controller: str, *args: object) -> list[dict]:
        if controller == "lqi" and bad in params:
            raise ZeroDivisionError("a bug in the engine")
        return real(params, controller, *args)
    monkeypatch.setattr(engine, "fly_many", flaky)  # the pool's forked workers inherit it
    out = tmp_path / "o"
    code = cli.main(["campaign", str(config), "--out", str(out), "--workers", "1", "--no-plot"])
    assert code == 1
    err = capsys.readouterr().err
    assert "case 2 (lqi): ZeroDivisionError: a bug in the engine" in err
    results = json.loads((out / "results.json").read_text())
    assert [(e["case"], e["controller"], e["error"]) for e in results["errors"]] == [
        (2, "lqi", "ZeroDivisionError: a bug in the engine")]
    assert "flaky" in results["errors"][0]["traceback"]
    lqi, position = results["controllers"]["lqi"], results["controllers"]["position"]
    assert lqi["cases"] == 3 and position["cases"] == 4
    assert all(f["case"] != 2 for f in lqi["failures"])
    ok = sum(r["ok"] for r in results["cases"] if r["controller"] == "lqi")
    assert lqi["success_rate"] == ok / 3
    assert (2, "lqi") not in {(r["case"], r["controller"]) for r in results["cases"]}
    assert (2, "lqi") not in read_done(out / CASES_FILE) and len(read_done(out / CASES_FILE)) == 7
    assert results["paired"]["lqi_vs_position"]["cases"] == 3
    assert "raised an error in the engine" in (out / "report.md").read_text()


def test_a_resume_by_other_code_is_refused_unless_forced(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The package's version and its source's hash are part of a DIR's identity: a resume by
    other code exits 2 naming what differs, --force adds to the results and says so."""
    from campaign.engine import CONFIG_FILE, code_identity
    config = small(tmp_path, n=2, duration=0.5)
    out = tmp_path / "o"
    args = ["campaign", str(config), "--out", str(out), "--workers", "1", "--no-plot"]
    assert cli.main(args) == 0
    stamp = json.loads((out / CONFIG_FILE).read_text())
    code = code_identity()
    assert stamp["code"] == code and "campaign/batch.py" in code["files"]
    assert "quadmodel/data/default.toml" in code["files"]  # the vehicle a case flies
    assert "offboard/controller.py" in code["files"] and "mavio/endpoint.py" in code["files"]
    # as if these results had been flown by an older batch.py of version 0.0.9
    stamp["code"]["files"]["campaign/batch.py"] = "0" * 64
    stamp["code"]["version"] = "0.0.9"
    (out / CONFIG_FILE).write_text(json.dumps(stamp))
    capsys.readouterr()
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert "other code" in err and "changed campaign/batch.py" in err
    assert f"0.0.9 -> {code['version']}" in err and "--force" in err
    assert cli.main(args + ["--force"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["forced"] is True and len(results["runs"]) == 2
    forced = results["runs"][1]
    assert forced["forced"] and forced["flights"] == 0
    assert any("changed campaign/batch.py" in d for d in forced["differs"])
    assert "added to results flown by other code (--force)" in (out / "report.md").read_text()
    assert cli.main(args) == 0  # the stamp now holds this code
    # a stamp from before the code was recorded (the config alone) is other code
    (out / CONFIG_FILE).write_text(json.dumps(stamp["config"]))
    assert cli.main(args) == 2 and "not recorded" in capsys.readouterr().err
    # --force accepts other code, never another config
    config.write_text(config.read_text().replace("seed = 7", "seed = 8"))
    assert cli.main(args + ["--force"]) == 2
    assert "another campaign" in capsys.readouterr().err


def test_the_figures_show_failures_with_units_and_binned_rates(tmp_path: Path) -> None:
    import tomllib

    from campaign.report import failure_bins, rmse_points, write_results
    from campaign.stats import rate_ci
    cfg = parse_campaign(tomllib.loads(SMALL.format(n=60, duration=3.0)), "test")
    rows = []
    for i in range(60):
        p = cfg.case_params(i)
        for c in cfg.controllers:  # fails above 2 m/s of wind; case 5 has no metrics
            ok = p["wind_mean_m_s"] < 2.0
            r = _row(i, c, None if i == 5 else 0.1 + p["wind_mean_m_s"], ok=ok and i != 5)
            rows.append({**r, "params": p})
    ok, bad = rmse_points(rows, "lqi", "wind_mean_m_s", top=9.0)
    failed = [r for r in rows if r["controller"] == "lqi" and not r["ok"]]
    assert len(ok) + len(bad) == 60 and len(bad) == len(failed) > 5  # failed cases included
    assert (cfg.case_params(5)["wind_mean_m_s"], 9.0) in bad
    wind = [r["params"]["wind_mean_m_s"] for r in rows if r["controller"] == "lqi"]
    bins = failure_bins(wind, [not r["ok"] for r in rows if r["controller"] == "lqi"], 3)
    assert [b["cases"] for b in bins] == [20, 20, 20]  # equal-count
    assert bins[0]["failures"] <= 1 and bins[-1]["rate"] == 1.0
    for b in bins:
        assert b["rate_ci95"] == rate_ci(b["failures"], b["cases"])  # Wilson per bin
    write_results(cfg, rows, tmp_path, {"wall_time_s": 1.0, "engine": "test"})
    for name in ("cdf_rmse.png", "rmse_vs_params.png", "failures.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG", name
    report = (tmp_path / "report.md").read_text()
    assert "wind_mean_m_s [m/s]" in report and "True RMSE [m]" in report
    assert "failure rate [%] in equal-count bins" in report
    assert "| lqi vs position | 60 |" in report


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
    # the same case flown both ways: within a factor 2. The link's jitter and the take-off
    # differ, so the MAVLink flight meets other gusts of the same turbulence: over the three
    # cases of this config the ratio is 0.66-1.63 (case 1, drawn, has sigma 0.92 m/s: 0.66 for
    # both controllers; without turbulence the LQI's 1-2 cm RMSE still differs up to 2x)
    assert 0.5 < v["ratio_p50"] < 2.0
    for c in v["cases"]:
        assert 0.5 < c["rmse_inprocess_m"] / c["rmse_mavlink_m"] < 2.0, c
    for name in ("cdf_rmse.png", "rmse_vs_params.png", "failures.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG", name
    assert "MAVLink validation" in (out / "report.md").read_text()
