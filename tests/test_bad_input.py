"""Bad input to both programs exits 2 before anything connects, with a message that names the
file, the table and the key: every TOML file they read (flight, vehicle, params, scenario and
campaign files), the trajectory's parameters, the wind, and --log folders that would merge or
overwrite a run's logs."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from mavio.tlog import TlogWriter
from mock_autopilot import cli as mock_cli
from mock_autopilot.scenario import MAX_WIND_M_S, load_scenario
from offboard import cli
from offboard.flightlog import FlightLog

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_VEHICLE = (ROOT / "quadmodel" / "data" / "default.toml").read_text("utf-8")
CSV = "t,x,y,z,yaw\n0,0,0,1,0\n1,1,0,1,0\n2,2,0,1,0\n3,3,0,1,0\n"
HOVER = '[trajectory]\nname = "hover"\n'


def offboard_exit_2(args: list[str], capsys: pytest.CaptureFixture[str], *needles: str) -> str:
    """``offboard ARGS`` exits 2 (no traceback) with a message naming every needle."""
    try:
        code = cli.main(args)
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith("offboard") and "Traceback" not in err
    for needle in needles:
        assert needle in err, (needle, err)
    return err


def mock_exit_2(args: list[str], capsys: pytest.CaptureFixture[str], *needles: str) -> str:
    """``mock-autopilot ARGS`` exits 2 with a message naming every needle."""
    try:
        code = mock_cli.main(args)
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert "mock-autopilot: error:" in err and "Traceback" not in err
    for needle in needles:
        assert needle in err, (needle, err)
    return err


# -- flight files --------------------------------------------------------------------------------


@pytest.mark.parametrize("text, needles", [
    # tracebacks before
    ('[trajectory]\nname = 5\n', ("[trajectory] name", "must be a string")),
    ("trajectory = 5\n", ("[trajectory]", "must be a table")),
    (HOVER + '[safety]\ngeofence_min_enu_m = "abc"\n', ("[safety] geofence_min_enu_m",)),
    (HOVER + '[flight]\ngeofence_min_enu_m = "abc"\n', ("[flight] geofence_min_enu_m",)),
    ('[trajectory]\nname = "helix"\nomega_rad_s = 1e308\n', ("[trajectory]", "omega_rad_s")),
    ("[[safety]]\nmax_tilt_deg = 30\n" + HOVER, ("[safety]", "[[safety]]")),
    (HOVER + '[flight]\nsetpoint = ["attitude", 1]\n', ("setpoint",)),
    # silently accepted before
    ('[trajectory]\nname = "helix"\ndurration_s = 30\n', ("[trajectory]", "durration_s")),
    (HOVER + "[source]\ndurration_s = 30\n", ("source", "durration_s")),
    ('[trajectory]\nname = "helix"\nradius_m = "3"\n', ("[trajectory]", "radius_m", "'3'")),
    ('[trajectory]\nname = "line"\nend_pos_enu_m = [1, "a", 3]\n',
     ("[trajectory]", "end_pos_enu_m")),
    ('[trajectory]\nfile = "t.csv"\nradius_m = 3\n', ("[trajectory]", "file", "radius_m")),
    ('[trajectory]\nfile = "t.csv"\nname = "helix"\n', ("[trajectory]", "file", "name")),
    ('[trajectory]\nname = "t.csv"\n', ("[trajectory] name", "file = 't.csv'")),
    (HOVER + "[flight]\nmax_error_m = 3\n[safety]\nmax_error_m = 4\n",
     ("[flight]", "[safety]", "max_error_m")),
    (HOVER + "[flight]\nmax_tilt_rad = 0.5\n[safety]\nmax_tilt_deg = 30\n",
     ("[flight]", "[safety]", "max_tilt_deg")),
    # checked before, the table now named too
    (HOVER + "[flight]\ndurration_s = 30\n", ("[flight]", "durration_s")),
    (HOVER + '[flight]\nduration_s = "30"\n', ("[flight] duration_s", "'30'")),
    (HOVER + "[flight]\nstale_s = -1\n", ("[flight]", "stale_s")),
    (HOVER + "[safety]\nmax_tilt = 30\n", ("[safety]", "max_tilt")),
    (HOVER + "[safety]\ngeofence_max_enu_m = [1, 2]\n",
     ("[safety] geofence_max_enu_m", "3 entries")),
    (HOVER + "[weather]\nwind = 3\n", ("unknown table(s) weather",)),
    ("source = 5\n" + HOVER, ("source", "must be a string")),
])
def test_bad_flight_files_exit_2_naming_file_table_and_key(
        tmp_path: Path, text: str, needles: tuple[str, ...],
        capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "t.csv").write_text(CSV)
    path = tmp_path / "flight.toml"
    path.write_text(text)
    log = tmp_path / "log"
    offboard_exit_2(["--traj", str(path), "--log", str(log)], capsys, str(path), *needles)
    assert not log.exists()  # refused before the flight's folder, let alone its link


def test_a_good_flight_file_gives_the_config_it_says(tmp_path: Path) -> None:
    (tmp_path / "t.csv").write_text(CSV)
    path = tmp_path / "flight.toml"
    path.write_text('source = "a test"\n[trajectory]\nfile = "t.csv"\n[flight]\nduration_s = 20\n'
                    "[safety]\nmax_tilt_deg = 30\ngeofence_min_enu_m = [-5, -5, -1]\n")
    config, name = cli.flight_config(cli._parser().parse_args(["--traj", str(path)]))
    assert name == "t" and config.duration_s == 20
    assert config.max_tilt_rad == pytest.approx(0.5235987756)
    assert config.geofence_min_enu_m == (-5.0, -5.0, -1.0)


@pytest.mark.parametrize("args, needles", [
    (["--traj", "CSV", "--radius", "3"], ("--radius", "FILE.csv")),
    (["--traj", "hover", "--omega", "0.5"], ("--omega", "hover")),
    (["--wind", "1e9,0,0"], ("--wind", f"{MAX_WIND_M_S:g} m/s")),
    (["--wind", "40,40,0"], ("--wind", "56.57 m/s")),
])
def test_bad_trajectory_options_and_wind_exit_2(
        tmp_path: Path, args: list[str], needles: tuple[str, ...],
        capsys: pytest.CaptureFixture[str]) -> None:
    csv = tmp_path / "t.csv"
    csv.write_text(CSV)
    args = [str(csv) if a == "CSV" else a for a in args]
    offboard_exit_2([*args, "--log", str(tmp_path / "log")], capsys, *needles)
    assert not (tmp_path / "log").exists()


# -- vehicle, params, scenario and campaign files ------------------------------------------------


@pytest.mark.parametrize("edit, needles", [
    (("source = \"Mokhtari", "source = 5\n#"), ("source", "must be a string")),
    (("inertia_kg_m2 = [3.8278e-3, 3.8278e-3, 7.6566e-3]", "inertia_kg_m2 = 5"),
     ("[vehicle]", "inertia_kg_m2", "3 numbers")),
    (("mass_kg = 0.486", "mass_kg = 0.486\nmass_kgs = 1"), ("[vehicle]", "mass_kgs")),
    (("mass_kg = 0.486", 'mass_kg = "0.486"'), ("[vehicle]", "mass_kg")),
    (("[aero]", "[[aero]]"), ("[aero]", "[[aero]]")),
    (("[inner_loop]", "[inner_loop]\nattitude_p = 3"), ("[inner_loop]", "attitude_p")),
    (("[aero]", '[thrust]\nhover_thrust_norm = "0.5"\n[aero]'),
     ("[thrust]", "hover_thrust_norm")),
])
def test_bad_vehicle_files_exit_2_naming_file_table_and_key(
        tmp_path: Path, edit: tuple[str, str], needles: tuple[str, ...],
        capsys: pytest.CaptureFixture[str]) -> None:
    assert edit[0] in DEFAULT_VEHICLE
    path = tmp_path / "vehicle.toml"
    path.write_text(DEFAULT_VEHICLE.replace(edit[0], edit[1], 1))
    offboard_exit_2(["--traj", "hover", "--vehicle", str(path), "--log", str(tmp_path / "log")],
                    capsys, str(path), *needles)


@pytest.mark.parametrize("text, needles", [
    ("source = 5\n", ("source", "must be a string")),
    (DEFAULT_VEHICLE.replace("[inner_loop]", "[inner_loop]\nattitude_p = 3"),
     ("[inner_loop]", "attitude_p")),
    ("autopilot = 5\n", ("[autopilot]", "must be a table")),
    ("[[autopilot]]\nCOM_OF_LOSS_T = 1.0\n", ("[autopilot]", "[[autopilot]]")),
    ("[autopilot]\nCOM_OF_LOSS_T = '1.0'\n", ("[autopilot]", "COM_OF_LOSS_T")),
    ("[wind]\nmean_enu_m_s = [1e9, 0, 0]\n", ("[wind]", "mean_enu_m_s")),
])
def test_bad_params_files_exit_2_naming_file_table_and_key(
        tmp_path: Path, text: str, needles: tuple[str, ...],
        capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "params.toml"
    path.write_text(text)
    mock_exit_2(["--params", str(path)], capsys, "--params", str(path), *needles)
    offboard_exit_2(["--traj", "hover", "--mock-params", str(path), "--log",
                     str(tmp_path / "log")], capsys, "--mock-params", str(path), *needles)
    assert not (tmp_path / "log").exists()


@pytest.mark.parametrize("text, needles", [
    ("[wind]\nmean_enu_m_s = [1e9, 0, 0]\n", ("[wind] mean_enu_m_s", "50 m/s")),
    ("[wind]\nmean_enu_m_s = [40, 40, 0]\n", ("[wind] mean_enu_m_s", "56.57 m/s")),
    ("[wind]\ngusts = [{t_s = 1, duration_s = 2, amplitude_enu_m_s = [0, 60, 0]}]\n",
     ("[wind] gusts[0].amplitude_enu_m_s",)),
    ("[wind]\nturbulence = 1e9\n", ("[wind] turbulence",)),
    ("[wind]\nmin_airspeed_m_s = 1e9\n", ("[wind] min_airspeed_m_s",)),
    ("[wind]\nmean_enu_m_ss = [1, 0, 0]\n", ("[wind]", "mean_enu_m_ss")),
    ("[[wind]]\nmean_enu_m_s = [1, 0, 0]\n", ("[wind]", "[[wind]]")),
    ("description = 5\n", ("description", "must be a string")),
    ("[estimator]\npreset = ['gps']\n", ("[estimator]", "preset")),
    ("[power.battery]\ncells = true\n", ("[power] battery", "cells")),
    ("[power]\nmotor_faults = [{t_s = true, motor = 1, efficiency = 0.5}]\n",
     ("[power] motor_faults[0]", "t_s")),
    ("[link]\nup = 5\n", ("[link]", "[up]")),
])
def test_bad_scenarios_exit_2_naming_file_table_and_key(
        tmp_path: Path, text: str, needles: tuple[str, ...],
        capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "world.toml"
    path.write_text(text)
    mock_exit_2(["--scenario", str(path)], capsys, "--scenario", str(path), *needles)
    offboard_exit_2(["--traj", "hover", "--scenario", str(path), "--log",
                     str(tmp_path / "log")], capsys, "--scenario", str(path), *needles)


@pytest.mark.parametrize("mean", [[30.0, 0.0, 0.0], [MAX_WIND_M_S, 0.0, 0.0], [0.0, 35.0, 35.0]])
def test_winds_up_to_the_bound_are_accepted(tmp_path: Path, mean: list[float]) -> None:
    path = tmp_path / "world.toml"
    path.write_text(f"[wind]\nmean_enu_m_s = {mean}\nturbulence = 'severe'\n")
    assert load_scenario(path).world.wind.mean_enu_m_s == tuple(mean)


@pytest.mark.parametrize("text, needles", [
    ("[campaign]\ncontrollers = [{}]\n", ("[campaign] controllers",)),
    ("[campaign]\nn = '10'\n", ("[campaign] n", "an integer")),
    ("[campaign]\ndurration_s = 5\n", ("[campaign]", "durration_s")),
    ("[[campaign]]\nn = 3\n", ("[campaign]", "[[campaign]]")),
    ("campaign = 5\n", ("[campaign]", "must be a table")),
    ("[campaign]\n[dispersion]\nmass = 1\n", ("[dispersion]", "mass")),
    ("[campaign]\ndispersion = 1\n", ("[campaign]", "dispersion")),
])
def test_bad_campaign_configs_exit_2_naming_file_table_and_key(
        tmp_path: Path, text: str, needles: tuple[str, ...],
        capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "campaign.toml"
    path.write_text(text)
    offboard_exit_2(["campaign", str(path), "--out", str(tmp_path / "o")], capsys, str(path),
                    *needles)


# -- log folders ---------------------------------------------------------------------------------


@pytest.mark.parametrize("output", cli.FLIGHT_OUTPUTS)
def test_a_log_folder_holding_a_flight_is_refused(
        tmp_path: Path, output: str, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "log"
    log.mkdir()
    earlier = log / output
    if output == "mock":
        earlier.mkdir()
    else:
        earlier.write_bytes(b"the first flight")
    offboard_exit_2(["--traj", "hover", "--log", str(log)], capsys, "--log", str(earlier),
                    "never merged or overwritten")
    assert sorted(p.name for p in log.iterdir()) == [output]  # nothing added or changed
    assert earlier.is_dir() or earlier.read_bytes() == b"the first flight"


@pytest.mark.parametrize("where, needle", [
    ("a-file", "is a file, not a folder"),
    ("a-file/log", "cannot write in the folder"),
])
def test_an_unusable_log_folder_is_refused_by_both_programs(
        tmp_path: Path, where: str, needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "a-file").write_text("not a folder")
    log = tmp_path / where
    offboard_exit_2(["--traj", "hover", "--log", str(log)], capsys, "--log", str(log), needle)
    mock_exit_2(["--log", str(log)], capsys, "--log", str(log), needle)


def test_summary_into_a_folder_is_refused(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    offboard_exit_2(["--traj", "hover", "--summary", str(tmp_path), "--log",
                     str(tmp_path / "log")], capsys, "--summary", str(tmp_path))
    assert not (tmp_path / "log").exists()


def test_default_log_folders_are_new_for_each_flight(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    args = cli._parser().parse_args(["--traj", "hover"])
    folders = [cli._log_dir(args, "hover") for _ in range(3)]  # within one second, likely
    assert len(set(folders)) == 3
    assert all(f.is_dir() and not any(f.iterdir()) for f in folders)


def test_the_mock_never_appends_to_a_log_of_the_same_name(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    earlier = tmp_path / "mock-autopilot-20250101-000000.tlog"
    earlier.write_bytes(b"an earlier run")
    monkeypatch.setattr(time, "strftime", lambda *a: "20250101-000000")  # its start's stamp
    mock_exit_2(["--connect", "udpin:127.0.0.1:0", "--duration", "0.1", "--log",
                 str(tmp_path)], capsys, "--log", str(earlier), "never merged")
    assert earlier.read_bytes() == b"an earlier run"


def test_the_log_writers_refuse_a_file_that_exists(tmp_path: Path) -> None:
    tlog, csv = tmp_path / "flight.tlog", tmp_path / "flight.csv"
    tlog.write_bytes(b"first")
    csv.write_text("first")
    with pytest.raises(FileExistsError) as info:
        TlogWriter(tlog)
    assert info.value.filename == str(tlog)
    with pytest.raises(FileExistsError):
        FlightLog(tmp_path)
    assert tlog.read_bytes() == b"first" and csv.read_text() == "first"
    TlogWriter(tmp_path / "new.tlog").close()  # a new one is written
    assert (tmp_path / "new.tlog").exists()


def test_the_mock_wind_flag_is_bounded(capsys: pytest.CaptureFixture[str]) -> None:
    mock_exit_2(["--wind", "1e9,0,0"], capsys, "--wind", "50 m/s")


def test_the_mock_turbulence_flag_overrides_the_scenarios(
        capsys: pytest.CaptureFixture[str]) -> None:
    mock_exit_2(["--turbulence", "strong"], capsys, "--turbulence", "mean-wind", "'strong'")
    mock_exit_2(["--turbulence", "-1"], capsys, "--turbulence", "[0, 50]")
    parser = mock_cli.build_parser()
    for flag, level in (("severe", "severe"), ("0.4", 0.4), ("mean-wind", "mean-wind")):
        args = parser.parse_args(["--scenario", "storm", "--turbulence", flag])
        assert mock_cli.build_scenario(args, None).world.wind.turbulence == level


def test_compare_checks_a_flight_file_before_flying(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "flight.toml"
    path.write_text('[trajectory]\nname = "helix"\nradius_m = "3"\n')
    offboard_exit_2(["compare", "--traj", str(path), "--out", str(tmp_path / "o")], capsys,
                    str(path), "[trajectory]", "radius_m")
    assert not (tmp_path / "o").exists()
