"""Vehicle parameters of the paper's model (Eqs. 1-13): one frozen dataclass, TOML in and out.

The paper takes its parameters from its Ref. [10], which is not available; the default set
(``quadmodel/data/default.toml``) is the widely used Mokhtari/Benallegue set that matches the
paper's equation form (linear translational drag Kt, rotational drag Kr, rotor inertia Ir), with
a thrust-to-weight ratio of 2 (F_max = m g / 2 per rotor). See docs/model.md.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

from quadmodel.tomlcheck import check_keys, check_value, dataclass_kinds, describe, problem
from quadmodel.tomlcheck import table as toml_table

Vec3 = tuple[float, float, float]


class ParamsError(ValueError):
    """A parameter file or value is invalid; the message names the field and the source."""


@dataclass(frozen=True, slots=True)
class VehicleParams:
    """Physical parameters of an X-configuration quadcopter (paper notation in brackets).

    Attributes:
        mass_kg: vehicle mass [m].
        arm_m: moment arm of each rotor about the roll and pitch axes [l] (Eqs. 11-12).
        inertia_kg_m2: principal moments of inertia (Ix, Iy, Iz).
        rotor_inertia_kg_m2: inertia of one rotor about its axis [Ir] (Eqs. 7-8).
        thrust_coeff_n_s2: rotor thrust coefficient b, F_i = b w_i^2.
        torque_coeff_n_m_s2: rotor drag-torque coefficient d, T_i = d w_i^2 (Eq. 13).
        trans_drag_n_s_m: translational drag (Ktx, Kty, Ktz) (Eqs. 1-3).
        rot_drag_n_m_s: rotational drag (Krx, Kry, Krz) (Eqs. 7-9).
        rotor_force_max_n: per-rotor thrust limit; rotor forces are saturated in [0, F_max].
        gravity_m_s2: gravitational acceleration [g].
        motor_time_constant_s: first-order motor lag; 0 means ideal rotors (the paper's model).
    """

    mass_kg: float
    arm_m: float
    inertia_kg_m2: Vec3
    rotor_inertia_kg_m2: float
    thrust_coeff_n_s2: float
    torque_coeff_n_m_s2: float
    trans_drag_n_s_m: Vec3
    rot_drag_n_m_s: Vec3
    rotor_force_max_n: float
    gravity_m_s2: float
    motor_time_constant_s: float

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple) else (value,)
            if (f.type == "Vec3") != isinstance(value, tuple):
                kind = "3 numbers" if f.type == "Vec3" else "a number"
                raise ParamsError(f"{f.name} must be {kind}, got {value!r}")
            if isinstance(value, tuple) and len(value) != 3:
                raise ParamsError(f"{f.name} must have 3 entries, got {len(value)}")
            for v in values:
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ParamsError(f"{f.name} must be a finite number, got {value!r}")
        positive = ("mass_kg", "arm_m", "inertia_kg_m2", "thrust_coeff_n_s2",
                    "torque_coeff_n_m_s2", "gravity_m_s2")
        non_negative = ("rotor_inertia_kg_m2", "trans_drag_n_s_m", "rot_drag_n_m_s",
                        "motor_time_constant_s")
        for name in positive + non_negative:
            value = getattr(self, name)
            values = value if isinstance(value, tuple) else (value,)
            if any(v <= 0 for v in values) if name in positive else any(v < 0 for v in values):
                rule = "> 0" if name in positive else ">= 0"
                raise ParamsError(f"{name} must be {rule}, got {value!r}")
        hover_force_n = self.mass_kg * self.gravity_m_s2 / 4.0
        if self.rotor_force_max_n <= hover_force_n:
            raise ParamsError(
                f"rotor_force_max_n must exceed m g / 4 = {hover_force_n:.4g} N (the vehicle "
                f"must be able to hover), got {self.rotor_force_max_n!r}")

    @property
    def hover_rotor_speed_rad_s(self) -> float:
        """Rotor speed at hover, sqrt(m g / (4 b))."""
        return math.sqrt(self.mass_kg * self.gravity_m_s2 / (4.0 * self.thrust_coeff_n_s2))

    def scaled(self, *, mass: float = 1.0, inertia: float = 1.0) -> VehicleParams:
        """A copy with mass and inertia scaled (a plant that differs from the design model)."""
        return replace(self, mass_kg=self.mass_kg * mass,
                       inertia_kg_m2=tuple(i * inertia for i in self.inertia_kg_m2))  # type: ignore[arg-type]


@dataclass(frozen=True, slots=True)
class AeroParams:
    """Aerodynamics beyond the paper's Kt and Kr (the field's world; the study never uses it).

    Attributes:
        rotor_drag_n_s_m: linear drag per body axis (FLU x, y, z) on the air-relative velocity
            (Faessler et al. 2018's rotor-drag model, D = diag(dx, dy, dz) in the body frame).
        angular_damping_n_m_s: body-axis angular damping, added to the paper's Kr (Eqs. 7-9).
    """

    rotor_drag_n_s_m: Vec3 = (0.0, 0.0, 0.0)
    angular_damping_n_m_s: Vec3 = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("rotor_drag_n_s_m", "angular_damping_n_m_s"):
            value = getattr(self, name)
            if (not isinstance(value, tuple) or len(value) != 3
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                               and math.isfinite(v) and v >= 0 for v in value)):
                raise ParamsError(f"aero.{name} must be 3 finite numbers >= 0, got {value!r}")

    @property
    def active(self) -> bool:
        """Any term is non-zero."""
        return any(self.rotor_drag_n_s_m) or any(self.angular_damping_n_m_s)


NO_AERO = AeroParams()


@dataclass(frozen=True, slots=True)
class InnerLoopParams:
    """The autopilot's attitude and rate loops as the ``attitude``/``rates`` design models see them.

    Each axis is modelled as p' = kr (ka (phi_sp - phi) - p) (DESIGN.md section 5): ka is the
    attitude P gain (PX4 MC_ROLL_P, MC_PITCH_P, MC_YAW_P) and kr the rate-loop bandwidth.
    """

    attitude_p_1_s: Vec3
    rate_bandwidth_rad_s: Vec3

    def __post_init__(self) -> None:
        for name in ("attitude_p_1_s", "rate_bandwidth_rad_s"):
            value = getattr(self, name)
            if (not isinstance(value, tuple) or len(value) != 3
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                               and math.isfinite(v) and v > 0 for v in value)):
                raise ParamsError(f"inner_loop.{name} must be 3 finite numbers > 0, got {value!r}")


def dataclass_from_table(cls: type, table: Any, where: str,
                         required: set[str] | None = None) -> Any:
    """A frozen dataclass from a TOML table: unknown and missing keys (``required``; None: every
    field) and values of the wrong type (quadmodel.tomlcheck, from the field annotations) are
    errors naming ``where`` and the key; lists become tuples; the class validates the values."""
    if not isinstance(table, dict):
        raise ParamsError(f"{where}: must be a table, got {describe(table)}")
    kinds = dataclass_kinds(cls)
    check_keys(table, kinds, where, ParamsError, noun="field")
    missing = sorted((set(kinds) if required is None else required) - set(table))
    if missing:
        raise ParamsError(f"{where}: missing field(s) {', '.join(missing)}")
    wrong = next((text for key, value in table.items()
                  if (text := problem(value, kinds[key], f"{where}: {key}")) is not None), None)
    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in table.items()}
    try:  # the class's own message first: it knows the field's unit and range
        obj = cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ParamsError(f"{where}: {exc}") from None
    except Exception:
        if wrong is None:
            raise
        raise ParamsError(wrong) from None
    if wrong is not None:  # a type the class lets through (true for a number, 5 for 3 numbers)
        raise ParamsError(wrong)
    return obj


@dataclass(frozen=True, slots=True)
class ThrustParams:
    """The autopilot's thrust scale, as identified in flight (``offboard identify``).

    Attributes:
        hover_thrust_norm: the collective thrust in [0, 1] that hovers the vehicle, what PX4's
            hover-thrust estimator learns but never writes to MPC_THR_HOVER.
    """

    hover_thrust_norm: float

    def __post_init__(self) -> None:
        v = self.hover_thrust_norm
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                and 0.05 <= v <= 0.95):
            raise ParamsError(f"thrust.hover_thrust_norm must be a number in [0.05, 0.95], "
                              f"got {v!r}")


@dataclass(frozen=True, slots=True)
class VehicleFile:
    """A parsed vehicle file: the ``[vehicle]``, ``[inner_loop]`` and optional ``[aero]`` and
    ``[thrust]`` tables."""

    vehicle: VehicleParams
    inner_loop: InnerLoopParams
    source: str
    aero: AeroParams = NO_AERO
    thrust: ThrustParams | None = None  #: None: the app reads MPC_THR_HOVER

    @property
    def design_vehicle(self) -> VehicleParams:
        """The vehicle as a design model about hover sees it: the paper's parameters with the
        [aero] terms folded into Kt and Kr. At level attitude R diag(d) R^T = Rz diag(d) Rz^T,
        which is diag(d) for dx = dy (then exact at any heading, so the scheduled gains' rotation
        identity holds); tilt changes it only at second order. The study never uses this."""
        if not self.aero.active:
            return self.vehicle
        add = lambda a, b: tuple(x + y for x, y in zip(a, b))  # noqa: E731
        return replace(self.vehicle,
                       trans_drag_n_s_m=add(self.vehicle.trans_drag_n_s_m,
                                            self.aero.rotor_drag_n_s_m),
                       rot_drag_n_m_s=add(self.vehicle.rot_drag_n_m_s,
                                          self.aero.angular_damping_n_m_s))


#: a vehicle file's tables, and ``source``, a string saying where its values come from
VEHICLE_FILE_KEYS = frozenset({"vehicle", "inner_loop", "aero", "thrust", "source"})


def load_vehicle(path: str | Path | None = None) -> VehicleFile:
    """Load and validate a vehicle TOML file; ``None`` loads the shipped default set."""
    if path is None:
        text = resources.files("quadmodel").joinpath("data/default.toml").read_text("utf-8")
        where = "quadmodel/data/default.toml"
    else:
        where = str(path)
        try:
            text = Path(path).read_text("utf-8")
        except OSError as exc:
            raise ParamsError(f"{where}: cannot read vehicle file ({exc.strerror})") from None
        except UnicodeDecodeError as exc:
            raise ParamsError(f"{where}: not valid TOML ({exc})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ParamsError(f"{where}: not valid TOML ({exc})") from None
    check_keys(data, VEHICLE_FILE_KEYS, where, ParamsError, noun="table")
    check_value(data.get("source", where), "string", f"{where}: source", ParamsError)
    tables = {k: toml_table(data, k, where, ParamsError) for k in VEHICLE_FILE_KEYS - {"source"}}
    vehicle = dataclass_from_table(VehicleParams, tables["vehicle"], f"{where} [vehicle]")
    inner = dataclass_from_table(InnerLoopParams, tables["inner_loop"], f"{where} [inner_loop]")
    aero = load_aero(tables["aero"], f"{where} [aero]")
    thrust = (dataclass_from_table(ThrustParams, tables["thrust"], f"{where} [thrust]")
              if "thrust" in data else None)
    return VehicleFile(vehicle, inner, data.get("source", where), aero, thrust)


def load_aero(table: dict[str, Any], where: str) -> AeroParams:
    """An ``[aero]`` table (every field optional, zero by default)."""
    return dataclass_from_table(AeroParams, table, where, set())  # type: ignore[no-any-return]


def bundled_vehicle(name: str) -> VehicleFile:
    """One of the shipped vehicle files by name (``default``, ``sih_1kg``)."""
    files = resources.files("quadmodel").joinpath("data")
    names = sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))
    if name not in names:
        raise ParamsError(f"unknown vehicle {name!r}; shipped: {', '.join(names)}")
    with resources.as_file(files.joinpath(f"{name}.toml")) as p:
        return load_vehicle(p)


def default_vehicle() -> VehicleFile:
    """The shipped default vehicle (quadmodel/data/default.toml)."""
    return load_vehicle(None)
