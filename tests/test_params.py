"""Vehicle parameter files: the shipped default set and the validation of user files."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import pytest

from quadmodel import (ParamsError, VehicleParams, bundled_vehicle, default_vehicle,
                       load_vehicle)

G = 9.81


def _toml_value(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    if isinstance(v, str):
        return f'"{v}"'
    return repr(v)


def _tables(vehicle: VehicleParams, inner: Any) -> dict[str, dict[str, Any]]:
    return {"vehicle": dataclasses.asdict(vehicle), "inner_loop": dataclasses.asdict(inner)}


def write_toml(path: Path, tables: dict[str, dict[str, Any]], source: str | None = None) -> Path:
    lines = [f'source = "{source}"'] if source is not None else []
    for name, table in tables.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    path.write_text("\n".join(lines) + "\n", "utf-8")
    return path


@pytest.fixture
def tables(vehicle_file: Any) -> dict[str, dict[str, Any]]:
    """Editable copies of the default [vehicle] and [inner_loop] tables."""
    return _tables(vehicle_file.vehicle, vehicle_file.inner_loop)


def load_edited(tmp_path: Path, tables: dict[str, dict[str, Any]]) -> tuple[Path, Any]:
    path = write_toml(tmp_path / "vehicle.toml", tables)
    return path, load_vehicle(path)


def expect_error(tmp_path: Path, tables: dict[str, dict[str, Any]], *needles: str) -> str:
    """Loading the edited tables fails; the message names the file and every needle."""
    path = write_toml(tmp_path / "vehicle.toml", tables)
    with pytest.raises(ParamsError) as info:
        load_vehicle(path)
    msg = str(info.value)
    assert str(path) in msg
    for needle in needles:
        assert needle in msg, f"{needle!r} not in {msg!r}"
    return msg


# --- the shipped default ---------------------------------------------------------------------


def test_default_matches_documented_values(vehicle: VehicleParams) -> None:
    assert vehicle.mass_kg == 0.486
    assert vehicle.gravity_m_s2 == G
    assert vehicle.arm_m == 0.25
    assert vehicle.inertia_kg_m2 == (3.8278e-3, 3.8278e-3, 7.6566e-3)
    assert vehicle.motor_time_constant_s == 0.0  # the paper's ideal rotors
    # thrust-to-weight 2: F_max = m g / 2 per rotor
    assert vehicle.rotor_force_max_n == pytest.approx(vehicle.mass_kg * G / 2, rel=1e-9)
    assert 4 * vehicle.rotor_force_max_n == pytest.approx(2 * vehicle.mass_kg * G, rel=1e-9)
    assert vehicle.hover_rotor_speed_rad_s == pytest.approx(
        math.sqrt(vehicle.mass_kg * G / (4 * vehicle.thrust_coeff_n_s2)))


def test_default_inner_loop_and_source(vehicle_file: Any) -> None:
    assert vehicle_file.inner_loop.attitude_p_1_s == (6.5, 6.5, 2.8)
    assert vehicle_file.inner_loop.rate_bandwidth_rad_s == (25.0, 25.0, 10.0)
    assert "0.486" in vehicle_file.source


def test_default_vehicle_is_bundled_default() -> None:
    assert bundled_vehicle("default").vehicle == default_vehicle().vehicle
    assert bundled_vehicle("default").inner_loop == default_vehicle().inner_loop


def test_round_trip_through_a_user_file(tmp_path: Path, tables: dict, vehicle_file: Any) -> None:
    path = write_toml(tmp_path / "copy.toml", tables, source="my copy")
    loaded = load_vehicle(path)
    assert loaded.vehicle == vehicle_file.vehicle
    assert loaded.inner_loop == vehicle_file.inner_loop
    assert loaded.source == "my copy"
    # without a source line the file path is the source
    path2 = write_toml(tmp_path / "nosource.toml", tables)
    assert load_vehicle(str(path2)).source == str(path2)


def test_integer_values_are_accepted(tmp_path: Path, tables: dict) -> None:
    tables["vehicle"]["gravity_m_s2"] = 10
    _, loaded = load_edited(tmp_path, tables)
    assert loaded.vehicle.gravity_m_s2 == 10


# --- value validation ------------------------------------------------------------------------


def test_negative_mass(tmp_path: Path, tables: dict) -> None:
    tables["vehicle"]["mass_kg"] = -0.5
    expect_error(tmp_path, tables, "mass_kg", "> 0", "[vehicle]")


def test_zero_inertia_entry(tmp_path: Path, tables: dict) -> None:
    tables["vehicle"]["inertia_kg_m2"] = [3.8e-3, 0.0, 7.6e-3]
    expect_error(tmp_path, tables, "inertia_kg_m2", "> 0")


@pytest.mark.parametrize("name", ["mass_kg", "arm_m", "rotor_force_max_n", "trans_drag_n_s_m",
                                  "rot_drag_n_m_s", "motor_time_constant_s"])
def test_nan_names_the_field(tmp_path: Path, tables: dict, name: str) -> None:
    value = tables["vehicle"][name]
    tables["vehicle"][name] = ([math.nan, *value[1:]] if isinstance(value, tuple)
                               else math.nan)
    expect_error(tmp_path, tables, name, "finite")


def test_negative_drag_is_rejected_but_zero_allowed(tmp_path: Path, tables: dict) -> None:
    tables["vehicle"]["rot_drag_n_m_s"] = [0.0, 0.0, 0.0]
    _, loaded = load_edited(tmp_path, tables)
    assert loaded.vehicle.rot_drag_n_m_s == (0.0, 0.0, 0.0)
    tables["vehicle"]["rot_drag_n_m_s"] = [0.0, -1e-4, 0.0]
    expect_error(tmp_path, tables, "rot_drag_n_m_s", ">= 0")


@pytest.mark.parametrize("factor", [0.5, 1.0])
def test_force_max_must_exceed_quarter_weight(tmp_path: Path, tables: dict,
                                              factor: float) -> None:
    v = tables["vehicle"]
    v["rotor_force_max_n"] = factor * v["mass_kg"] * v["gravity_m_s2"] / 4.0
    expect_error(tmp_path, tables, "rotor_force_max_n", "m g / 4")


def test_force_max_just_above_quarter_weight_is_accepted(tmp_path: Path, tables: dict) -> None:
    v = tables["vehicle"]
    v["rotor_force_max_n"] = 1.001 * v["mass_kg"] * v["gravity_m_s2"] / 4.0
    _, loaded = load_edited(tmp_path, tables)
    assert loaded.vehicle.rotor_force_max_n == v["rotor_force_max_n"]


@pytest.mark.parametrize("value", [[1e-3, 1e-3], [1e-3, 1e-3, 1e-3, 1e-3]])
def test_wrong_vector_length(tmp_path: Path, tables: dict, value: list) -> None:
    tables["vehicle"]["trans_drag_n_s_m"] = value
    expect_error(tmp_path, tables, "trans_drag_n_s_m", "3 entries", str(len(value)))


@pytest.mark.parametrize("value", ["heavy", True])
def test_non_numeric_value(tmp_path: Path, tables: dict, value: Any) -> None:
    tables["vehicle"]["mass_kg"] = value
    expect_error(tmp_path, tables, "mass_kg", "finite number")


def test_inner_loop_validation(tmp_path: Path, tables: dict) -> None:
    tables["inner_loop"]["rate_bandwidth_rad_s"] = [25.0, 0.0, 10.0]
    expect_error(tmp_path, tables, "inner_loop.rate_bandwidth_rad_s", "[inner_loop]")


# --- file structure --------------------------------------------------------------------------


def test_unknown_field(tmp_path: Path, tables: dict) -> None:
    tables["vehicle"]["mass_lb"] = 1.0
    expect_error(tmp_path, tables, "unknown field", "mass_lb", "[vehicle]")


def test_missing_field(tmp_path: Path, tables: dict) -> None:
    del tables["vehicle"]["arm_m"]
    msg = expect_error(tmp_path, tables, "missing field", "arm_m")
    assert "mass_kg" not in msg.split("missing field")[1]


def test_missing_table(tmp_path: Path, tables: dict) -> None:
    del tables["inner_loop"]
    expect_error(tmp_path, tables, "[inner_loop]", "missing field", "attitude_p_1_s")


def test_unknown_table(tmp_path: Path, tables: dict) -> None:
    tables["battery"] = {"cells": 3}
    expect_error(tmp_path, tables, "unknown table", "battery")


def test_unreadable_path(tmp_path: Path) -> None:
    path = tmp_path / "does_not_exist.toml"
    with pytest.raises(ParamsError, match="cannot read") as info:
        load_vehicle(path)
    assert str(path) in str(info.value)
    with pytest.raises(ParamsError, match="cannot read"):
        load_vehicle(tmp_path)  # a directory


def test_malformed_toml(tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    path.write_text("[vehicle\nmass_kg = = 1\n", "utf-8")
    with pytest.raises(ParamsError, match="not valid TOML") as info:
        load_vehicle(path)
    assert str(path) in str(info.value)


def test_params_error_is_a_value_error() -> None:
    assert issubclass(ParamsError, ValueError)


def test_direct_construction_validates(vehicle: VehicleParams) -> None:
    with pytest.raises(ParamsError, match="arm_m"):
        dataclasses.replace(vehicle, arm_m=0.0)
    with pytest.raises(ParamsError, match="gravity_m_s2"):
        dataclasses.replace(vehicle, gravity_m_s2=math.inf)


# --- bundled vehicles and scaling ------------------------------------------------------------


def test_bundled_vehicle_unknown_name() -> None:
    with pytest.raises(ParamsError) as info:
        bundled_vehicle("no_such_vehicle")
    msg = str(info.value)
    assert "no_such_vehicle" in msg
    assert "default" in msg  # lists what is shipped


def test_scaled(vehicle: VehicleParams) -> None:
    heavy = vehicle.scaled(mass=1.1)
    assert heavy.mass_kg == pytest.approx(1.1 * vehicle.mass_kg, rel=1e-12)
    assert heavy.inertia_kg_m2 == vehicle.inertia_kg_m2
    assert dataclasses.replace(heavy, mass_kg=vehicle.mass_kg) == vehicle
    assert vehicle.mass_kg == 0.486  # the original is untouched
    both = vehicle.scaled(mass=0.9, inertia=2.0)
    assert both.mass_kg == pytest.approx(0.9 * vehicle.mass_kg, rel=1e-12)
    assert both.inertia_kg_m2 == pytest.approx(tuple(2 * i for i in vehicle.inertia_kg_m2))
    assert isinstance(both.inertia_kg_m2, tuple)
    assert vehicle.scaled() == vehicle


def test_scaled_past_the_thrust_limit_is_rejected(vehicle: VehicleParams) -> None:
    # F_max = m g / 2: doubling the mass leaves no margin to hover
    with pytest.raises(ParamsError, match="rotor_force_max_n"):
        vehicle.scaled(mass=2.0)
