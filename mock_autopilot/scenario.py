"""Scenarios: one TOML file that composes the mock's world, its estimate and its radio, with times.

A scenario is what a test engineer writes to say how hard the world is (docs/mock_autopilot.md,
"Scenarios"). Tables, all optional (an empty file is the calm world):

    description = "..."
    [wind]       mean_enu_m_s, turbulence (light|moderate|severe|mean-wind|sigma m/s; with a
                 mean wind and no turbulence, mean-wind: the level of that wind), altitude_m,
                 min_airspeed_m_s, gusts = [{t_s, duration_s, amplitude_enu_m_s}]  (quadmodel.wind)
    [aero]       rotor_drag_n_s_m, angular_damping_n_m_s: replaces the vehicle file's [aero]
    [estimator]  preset = truth|mocap|rtk|gps, any EstimatorParams field to override,
                 events = [{t_s, kind = position_reset|yaw_reset|no_heading, ...}]
    [power]      battery = {...}, motor_faults = [{t_s, motor, efficiency}],
                 motor_time_constant_s  (quadmodel.power)
    [link]       loss, burst_ms, latency_ms, jitter_ms, duplicate, reorder, reorder_delay_ms,
                 outages = [[start_s, end_s], ...] for both directions; [link.up] (to the
                 vehicle) and [link.down] (from it) override per direction  (mavio.impair)

Every error names the file, the table and the key: an unknown key, a value of the wrong type or
out of its range. A wind speed (the mean, a gust's amplitude, the turbulence sigma, the minimum
airspeed) may not exceed MAX_WIND_M_S, 50 m/s: hurricane force begins at 32.7 m/s (Beaufort 12)
and multicopters fly in a third of it, so more is a slip of the keyboard. Times are simulated
seconds since the mock started. Shipped scenarios live in mock_autopilot/scenarios/ and are
named by their file stem.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from mavio.impair import ImpairmentParams
from mock_autopilot.estimator import PRESETS, EstimatorEvent, EstimatorParams
from quadmodel.params import AeroParams, ParamsError, load_aero
from quadmodel.power import PowerParams
from quadmodel.tomlcheck import check_keys, check_value
from quadmodel.tomlcheck import table as toml_table
from quadmodel.wind import WindParams
from quadmodel.world import WorldParams

TABLES = ("description", "wind", "aero", "estimator", "power", "link")
#: m/s: the strongest wind speed a scenario (or --wind) may give (module docstring)
MAX_WIND_M_S = 50.0


class ScenarioError(ValueError):
    """A scenario name or file is invalid; the message names the file and the field."""


@dataclass(frozen=True, slots=True)
class Scenario:
    """The world, estimate and radio of one mock run. The default is ``calm``."""

    name: str = "calm"
    description: str = "no wind, a perfect estimate, a perfect link"
    world: WorldParams = field(default_factory=WorldParams)
    aero: AeroParams | None = None  #: None: the vehicle file's
    estimator_preset: str = "truth"
    estimator: EstimatorParams = PRESETS["truth"]
    events: tuple[EstimatorEvent, ...] = ()
    link_up: ImpairmentParams = field(default_factory=ImpairmentParams)  #: to the vehicle
    link_down: ImpairmentParams = field(default_factory=ImpairmentParams)  #: from the vehicle
    source: str = ""


def shipped_scenarios() -> list[str]:
    """Names of the scenarios shipped with the mock."""
    files = resources.files("mock_autopilot").joinpath("scenarios")
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A shipped scenario by name, or a scenario TOML file."""
    text_name = str(name_or_path)
    path = Path(text_name)
    if path.suffix != ".toml" and not path.exists():
        names = shipped_scenarios()
        if text_name not in names:
            raise ScenarioError(f"unknown scenario {text_name!r}; shipped: {', '.join(names)} "
                                "(or give a .toml file)")
        res = resources.files("mock_autopilot").joinpath(f"scenarios/{text_name}.toml")
        return parse_scenario(res.read_text("utf-8"), f"scenario {text_name}", text_name)
    try:
        text = path.read_text("utf-8")
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read scenario file ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML ({exc})") from None
    return parse_scenario(text, str(path), path.stem)


def parse_scenario(text: str, where: str, name: str) -> Scenario:
    """Parse and validate a scenario's TOML text (``where`` names it in errors)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{where}: not valid TOML ({exc})") from None
    return scenario_from_tables(data, where, name)


def scenario_from_tables(data: dict[str, Any], where: str, name: str) -> Scenario:
    """A scenario from parsed TOML tables (a scenario file, or a --params file's world tables)."""
    check_keys(data, TABLES, where, ScenarioError, noun="table")
    try:
        check_value(data.get("description", ""), "string", f"{where}: description")
        wind = WindParams.from_table(_table(data, "wind", where), f"{where} [wind]")
        check_wind(wind, f"{where} [wind]")
        aero = (load_aero(_table(data, "aero", where), f"{where} [aero]")
                if "aero" in data else None)
        power = PowerParams.from_table(_table(data, "power", where), f"{where} [power]")
        preset, estimator, events = _estimator(_table(data, "estimator", where),
                                               f"{where} [estimator]")
        up, down = _link(_table(data, "link", where), f"{where} [link]")
    except (ValueError, ParamsError) as exc:
        raise ScenarioError(str(exc)) from None
    return Scenario(name, data.get("description", ""), WorldParams(wind, power), aero, preset,
                    estimator, events, up, down, where)


def wind_speed_problem(vector_enu_m_s: tuple[float, ...], what: str) -> str | None:
    """What is wrong with a wind vector above MAX_WIND_M_S (None: nothing)."""
    speed = math.hypot(*vector_enu_m_s)
    if speed <= MAX_WIND_M_S:
        return None
    return (f"{what}: {speed:.4g} m/s is above the {MAX_WIND_M_S:g} m/s a wind may have "
            "(hurricane force is 32.7 m/s)")


def check_wind(wind: WindParams, where: str) -> None:
    """Every speed of ``wind`` within MAX_WIND_M_S; the error names the key."""
    vectors = {"mean_enu_m_s": wind.mean_enu_m_s} | {
        f"gusts[{i}].amplitude_enu_m_s": g.amplitude_enu_m_s for i, g in enumerate(wind.gusts)}
    speeds = {"min_airspeed_m_s": (wind.min_airspeed_m_s,)}
    if not isinstance(wind.turbulence, str):
        speeds["turbulence"] = (float(wind.turbulence),)
    for key, v in (vectors | speeds).items():
        if (text := wind_speed_problem(v, f"{where} {key}")) is not None:
            raise ScenarioError(text)


def _table(data: dict[str, Any], key: str, where: str) -> dict[str, Any]:
    return toml_table(data, key, where, ScenarioError)


def _estimator(table: dict[str, Any], where: str
               ) -> tuple[str, EstimatorParams, tuple[EstimatorEvent, ...]]:
    table = dict(table)
    preset = table.pop("preset", "truth")
    if not isinstance(preset, str) or preset not in PRESETS:
        raise ValueError(f"{where}: preset must be one of {', '.join(PRESETS)}, got {preset!r}")
    events = table.pop("events", [])
    if not isinstance(events, list):
        raise ValueError(f"{where}: events must be a list of tables")
    params = EstimatorParams.from_table(table, where, PRESETS[preset])
    parsed = tuple(EstimatorEvent.from_table(e, f"{where} events[{i}]")
                   for i, e in enumerate(events))
    return preset, params, parsed


def _link(table: dict[str, Any], where: str) -> tuple[ImpairmentParams, ImpairmentParams]:
    common = {k: v for k, v in table.items() if k not in ("up", "down")}
    out = []
    for direction in ("up", "down"):
        own = toml_table(table, direction, where)
        out.append(ImpairmentParams.from_table({**common, **own},
                                               f"{where}" if not own else f"{where}.{direction}"))
    return out[0], out[1]
