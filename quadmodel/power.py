"""Power and actuators of the field's world: the battery pack and its voltage sag, motor faults.

The pack is a LiPo with an open-circuit voltage curve over the state of charge and an internal
resistance (the usual equivalent-circuit model: V = n OCV(SoC) - I R). The power it gives follows
the rotor forces by momentum theory (rotor power ~ F^1.5), calibrated by the pack current at
hover at the reference voltage; the current is that power over the terminal voltage
(I = P / (n OCV - I R)), so a sagging pack draws more current for the same thrust.
A motor's speed at a fixed throttle scales with the voltage its ESC is given, and its thrust
with the speed squared: with ``thrust_from_voltage`` every rotor gives (V / V_ref)^2 of its
commanded force, so a sagging pack lowers the thrust at a given throttle (PX4's optional
MC_BAT_SCALE_EN compensation is off by default, as here). A motor fault scales one rotor's force
from a chosen time (a damaged propeller, a weak ESC). Pure; the mock's flight core steps it.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass, fields
from typing import Any

from quadmodel.params import dataclass_from_table

#: Open-circuit voltage of one LiPo cell against state of charge (a typical resting-voltage
#: table for LiPo packs, e.g. as used by PX4's and ArduPilot's battery docs; 3.27 V empty,
#: 4.20 V full).
LIPO_OCV_V = ((0.0, 3.27), (0.05, 3.61), (0.10, 3.69), (0.20, 3.73), (0.30, 3.77),
              (0.40, 3.79), (0.50, 3.82), (0.60, 3.87), (0.70, 3.92), (0.80, 3.98),
              (0.90, 4.06), (1.00, 4.20))
_SOC = [s for s, _ in LIPO_OCV_V]


def cell_ocv_v(soc: float) -> float:
    """Open-circuit cell voltage at a state of charge in [0, 1] (linear in LIPO_OCV_V)."""
    soc = min(max(soc, 0.0), 1.0)
    i = min(bisect_right(_SOC, soc), len(LIPO_OCV_V) - 1)
    (s0, v0), (s1, v1) = LIPO_OCV_V[i - 1], LIPO_OCV_V[i]
    return v0 + (v1 - v0) * (soc - s0) / (s1 - s0)


@dataclass(frozen=True, slots=True)
class BatteryParams:
    """A LiPo pack. Defaults: the default vehicle's own pack, part of its 0.486 kg: 3S 1500 mAh
    (16.7 Wh, about 0.11 kg at 150 Wh/kg), 10 mOhm a cell, 4 A at hover (45.6 W at 3 x 3.8 V);
    the reasoning is in docs/mock_autopilot.md, "Power and actuators"."""

    cells: int = 3
    capacity_mah: float = 1500.0
    initial_soc: float = 1.0  #: state of charge at start, (0, 1]
    internal_resistance_ohm: float = 0.03  #: whole pack (3 cells of 10 mOhm)
    #: pack current when the rotors hold the vehicle's weight, at ref_cell_v per cell
    hover_current_a: float = 4.0
    idle_current_a: float = 0.5  #: avionics, rotors stopped (at ref_cell_v per cell)
    thrust_from_voltage: bool = False  #: rotor thrust scales with (V / V_ref)^2
    #: cell voltage (loaded) at which the vehicle's rotor_force_max_n holds and hover_current_a
    #: is given: a cell at half charge (3.82 V open-circuit) less its sag at hover
    ref_cell_v: float = 3.8

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "thrust_from_voltage":
                if not isinstance(v, bool):
                    raise ValueError(f"power.battery.{f.name} must be true or false, got {v!r}")
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"power.battery.{f.name} must be a finite number, got {v!r}")
        if not isinstance(self.cells, int) or not 1 <= self.cells <= 14:
            raise ValueError(f"power.battery.cells must be a whole number in 1-14, got "
                             f"{self.cells!r}")
        for name in ("capacity_mah", "ref_cell_v"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"power.battery.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("internal_resistance_ohm", "hover_current_a", "idle_current_a"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"power.battery.{name} must be >= 0, got "
                                 f"{getattr(self, name)!r}")
        if not 0.0 < self.initial_soc <= 1.0:
            raise ValueError(f"power.battery.initial_soc must be in (0, 1], got "
                             f"{self.initial_soc!r}")


@dataclass(frozen=True, slots=True)
class MotorFault:
    """From ``t_s`` on, rotor ``motor`` (1-4, the mixer's order) gives ``efficiency`` of its
    commanded force."""

    t_s: float
    motor: int
    efficiency: float

    def __post_init__(self) -> None:
        if not math.isfinite(self.t_s) or self.t_s < 0.0:
            raise ValueError(f"power.motor_faults.t_s must be a finite number >= 0, got "
                             f"{self.t_s!r}")
        if isinstance(self.motor, bool) or self.motor not in (1, 2, 3, 4):
            raise ValueError(f"power.motor_faults.motor must be 1, 2, 3 or 4, got {self.motor!r}")
        if not (math.isfinite(self.efficiency) and 0.0 <= self.efficiency <= 1.0):
            raise ValueError(f"power.motor_faults.efficiency must be in [0, 1], got "
                             f"{self.efficiency!r}")


@dataclass(frozen=True, slots=True)
class PowerParams:
    """The ``[power]`` table of a scenario."""

    battery: BatteryParams = BatteryParams()
    motor_faults: tuple[MotorFault, ...] = ()
    motor_time_constant_s: float | None = None  #: None: the vehicle's (or the mock's default)

    def __post_init__(self) -> None:
        tau = self.motor_time_constant_s
        if tau is not None and (isinstance(tau, bool) or not math.isfinite(tau)
                                or not 0.0 <= tau <= 1.0):
            raise ValueError(f"power.motor_time_constant_s must be in [0, 1] s, got {tau!r}")

    @classmethod
    def from_table(cls, table: dict[str, Any], where: str) -> PowerParams:
        """``[power]``: battery = {...}, motor_faults = [{t_s, motor, efficiency}, ...],
        motor_time_constant_s."""
        table = dict(table)
        battery = dataclass_from_table(BatteryParams, table.pop("battery", {}),
                                       f"{where} battery", set())
        faults = table.pop("motor_faults", [])
        if not isinstance(faults, list):
            raise ValueError(f"{where}: motor_faults must be a list of tables")
        table["motor_faults"] = tuple(
            dataclass_from_table(MotorFault, f, f"{where} motor_faults[{i}]")
            for i, f in enumerate(faults))
        return dataclass_from_table(cls, {"battery": battery, **table}, where,  # type: ignore
                                    set())


class Battery:
    """The pack's state: charge drawn, current and terminal voltage."""

    def __init__(self, params: BatteryParams, hover_force_n: float) -> None:
        self.params = params
        self._hover_force_n = hover_force_n
        self.consumed_mah = params.capacity_mah * (1.0 - params.initial_soc)
        self._ref_v = params.cells * params.ref_cell_v
        self.power_w = params.idle_current_a * self._ref_v
        self.current_a = self.voltage_v = 0.0
        self._draw(self.power_w)

    @property
    def soc(self) -> float:
        """State of charge in [0, 1]."""
        return max(0.0, 1.0 - self.consumed_mah / self.params.capacity_mah)

    @property
    def thrust_factor(self) -> float:
        """(V / V_ref)^2 when thrust follows the voltage, else 1."""
        if not self.params.thrust_from_voltage:
            return 1.0
        return (self.voltage_v / self._ref_v) ** 2

    def _draw(self, power_w: float) -> None:
        """The current that gives power_w at the terminal, and the terminal voltage, at the
        charge now: R I^2 - OCV I + P = 0, the smaller root, as 2P / (OCV + sqrt(OCV^2 - 4RP))
        (no cancellation for a small R; P / OCV at R = 0); past the pack's largest power
        (OCV^2 / 4R) the current of that largest power."""
        ocv = self.params.cells * cell_ocv_v(self.soc)
        r = self.params.internal_resistance_ohm
        disc = ocv * ocv - 4.0 * r * power_w
        if disc < 0.0:
            current = ocv / (2.0 * r)
        else:
            root = ocv + math.sqrt(disc)
            current = 2.0 * power_w / root if root > 0.0 else 0.0
        self.current_a = current
        self.voltage_v = max(ocv - current * r, 0.0)

    def step(self, dt_s: float, forces_n: list[float] | tuple[float, ...]) -> None:
        """Give the power of the rotor forces for dt_s; update the current and voltage."""
        p = self.params
        k = 0.25 * p.hover_current_a
        h = self._hover_force_n
        amps_at_ref = p.idle_current_a + sum(k * (f / h) ** 1.5 for f in forces_n if f > 0.0)
        self.power_w = amps_at_ref * self._ref_v
        self._draw(self.power_w)  # at the charge before this step's draw
        self.consumed_mah += self.current_a * dt_s / 3.6
