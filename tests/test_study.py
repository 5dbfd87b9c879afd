"""``offboard study`` end to end (short runs) and the command line's handling of bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from offboard import cli

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
AXES = ("x", "y", "z", "psi")
FIGURES = ("fig3_helix_lqr.png", "fig4_helix_lqi.png", "fig5_lissajous_lqr.png",
           "fig6_lissajous_lqi.png", "fig7_helix_inputs.png")


@pytest.fixture(scope="module")
def study_out(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    out = tmp_path_factory.mktemp("study")
    rc = cli.main(["study", "--out", str(out), "--duration", "8"])
    return out, rc


def test_study_succeeds(study_out: tuple[Path, int]) -> None:
    out, rc = study_out
    assert rc == 0 and (out / "results.json").exists() and (out / "results.md").exists()


@pytest.mark.slow
def test_the_documented_numbers(tmp_path: Path) -> None:
    """docs/results.md quotes these (60 s runs); the margins are the run-to-run and
    platform-to-platform spread of a deterministic 1 kHz simulation, not the claims' size."""
    assert cli.main(["study", "--out", str(tmp_path), "--no-plot"]) == 0
    r = json.loads((tmp_path / "results.json").read_text())
    c = r["cases"]
    ss = {k: v["ss_error"] for k, v in c.items()}
    assert ss["helix_lqr_discrete"]["psi"] == pytest.approx(0.173, rel=0.02)
    assert ss["helix_lqi_discrete"]["psi"] == pytest.approx(0.00132, rel=0.1)
    assert ss["helix_lqr_discrete"]["z"] == pytest.approx(0.0349, rel=0.02)
    assert ss["helix_lqi_discrete"]["z"] == pytest.approx(0.00027, rel=0.15)
    assert ss["lissajous_lqr_discrete"]["psi"] == pytest.approx(0.0341, rel=0.02)
    assert ss["lissajous_lqi_discrete"]["psi"] == pytest.approx(0.00217, rel=0.1)
    chat = c["helix_lqi_continuous"]["chattering"]["mean"] / \
        c["helix_lqi_discrete"]["chattering"]["mean"]
    assert chat == pytest.approx(0.013, abs=0.003)  # "1.3 % of the discrete gain's"
    ff = r["feedforward"]["helix_lqi_continuous"]["ss_error"]["x"]
    assert ss["helix_lqi_continuous"]["x"] == pytest.approx(0.67, rel=0.03)
    assert ff == pytest.approx(1.4e-4, rel=0.1)
    assert r["gain_check"]["max_rel_error_vs_care"] < 1e-12


def test_results_json_contract(study_out: tuple[Path, int]) -> None:
    out, _ = study_out
    results = json.loads((out / "results.json").read_text("utf-8"))
    expected = {f"{traj}_{law}_{kind}" for traj in ("helix", "lissajous")
                for law in ("lqr", "lqi") for kind in ("discrete", "continuous")}
    assert set(results["cases"]) == expected
    for key, case in results["cases"].items():
        for block in ("ss_error", "rmse"):
            assert set(case[block]) == set(AXES), (key, block)
            assert all(math.isfinite(v) and v >= 0 for v in case[block].values())
        assert set(case["chattering"]) >= {"u1", "u2", "u3", "u4", "mean"}
        assert case["chattering"]["mean"] > 0
        assert 0.0 <= case["saturated_fraction"] <= 1.0
    assert set(results["feedforward"]) == {"helix_lqi_continuous", "lissajous_lqi_continuous"}
    assert results["gain_check"]["max_rel_error_vs_care"] <= 1e-8
    assert results["config"]["duration_s"] == 8.0
    assert results["paper"]["helix"]["psi"] == {"lqr": 4.3854, "lqi": 0.222}


def test_results_are_plausible(study_out: tuple[Path, int]) -> None:
    out, _ = study_out
    cases = json.loads((out / "results.json").read_text("utf-8"))["cases"]
    for law in ("lqr", "lqi"):  # the helix turns through several sectors in 8 s
        d = cases[f"helix_{law}_discrete"]["chattering"]["mean"]
        c = cases[f"helix_{law}_continuous"]["chattering"]["mean"]
        assert c < d, law
    # the 8 s runs' z RMSE (deterministic): helix 0.0203 m, Lissajous 0.0011 m
    for traj, bound in (("helix", 0.05), ("lissajous", 0.003)):
        assert cases[f"{traj}_lqi_continuous"]["rmse"]["z"] < bound, traj


def test_results_markdown(study_out: tuple[Path, int]) -> None:
    out, _ = study_out
    md = (out / "results.md").read_text("utf-8")
    assert "4.3854" in md  # the paper's helix LQR psi error, beside ours
    assert "# Study results" in md
    assert "helix_lqi_continuous" in md


@pytest.mark.parametrize("name", FIGURES)
def test_figures_are_pngs(study_out: tuple[Path, int], name: str) -> None:
    out, _ = study_out
    data = (out / name).read_bytes()
    assert len(data) > 1000
    assert data[:8] == PNG_MAGIC


def test_negative_duration_is_a_usage_error(capsys: pytest.CaptureFixture[str],
                                            tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as info:
        cli.main(["study", "--out", str(tmp_path), "--duration", "-1"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "--duration" in err and "must be in (0" in err
    assert not (tmp_path / "results.json").exists()


@pytest.mark.parametrize("value", ["nan", "inf", "abc", "0"])
def test_bad_durations(capsys: pytest.CaptureFixture[str], value: str) -> None:
    with pytest.raises(SystemExit) as info:
        cli.main(["study", "--duration", value])
    assert info.value.code == 2
    assert "duration" in capsys.readouterr().err


def test_missing_vehicle_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    rc = cli.main(["study", "--out", str(tmp_path / "o"), "--vehicle", "missing.toml"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "missing.toml" in err
    assert "cannot read" in err
    assert not (tmp_path / "o").exists()


def test_invalid_vehicle_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicle]\nmass_kg = -1\n", "utf-8")
    rc = cli.main(["study", "--out", str(tmp_path / "o"), "--vehicle", str(bad)])
    assert rc == 2
    err = capsys.readouterr().err
    assert str(bad) in err


def test_rate_that_does_not_divide_the_plant_rate(capsys: pytest.CaptureFixture[str],
                                                  tmp_path: Path) -> None:
    rc = cli.main(["study", "--out", str(tmp_path / "o"), "--control-rate", "300"])
    assert rc == 2
    assert "whole multiple" in capsys.readouterr().err


def test_help_lists_the_study(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["--help"])
    assert exc.value.code == 0
    assert "study" in capsys.readouterr().out
