"""The mock's per-step paths fly the trajectories they flew before they were optimized.

The mock is run in-process (commander, flight core, telemetry, handlers, as the runner drives
them, without sockets) through take-off, HOLD, offboard attitude setpoints with a turn, body
rates, a position setpoint and RTL to the auto-disarm, in the calm world and in a field world
(aerodynamics, turbulence, the gps estimator, battery sag, an estimator reset, IMU noise; fixed
seed); the flight core alone is stepped under direct requests with split steps. The plant state,
the rotor forces, the FlightState and every telemetry message's fields are compared with the
values recorded in tests/data/mock_step_equality.npz from the numpy-era code, to 1e-12.

Re-record (only when the behaviour is meant to change):
    PYTHONPATH=. python tests/test_mock_step_equality.py
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

import quadmodel
from mock_autopilot import flight
from mock_autopilot.estimator import PRESETS, EstimatorEvent
from mock_autopilot.handlers import Handlers
from mock_autopilot.params import ParamStore
from mock_autopilot.telemetry import GeoOrigin, Telemetry
from mock_autopilot.vehicle import Vehicle
from quadmodel.power import BatteryParams, PowerParams
from quadmodel.wind import WindParams
from quadmodel.world import WorldParams

FIXTURE = Path(__file__).parent / "data" / "mock_step_equality.npz"
TOL = 1e-12
STEPS = 26000  #: 26 s of sim time: ground, take-off, HOLD, offboard, RTL, landed, disarmed
STATE_EVERY = 50
PLANT_EVERY = 10  #: every step is flown; these are the rows recorded and compared
#: the field world's wind as recorded: field-gps's 3 m/s mean with the moderate level it had
#: before its turbulence followed its mean wind (the paths under test, not the scenario)
FIELD_WIND = WindParams((3.0, 0.0, 0.0), "moderate", 3.0)
#: the field world's pack as recorded: battery-sag's before its resistance fitted its C rating
FIELD_POWER = PowerParams(BatteryParams(cells=3, capacity_mah=80.0, initial_soc=0.9,
                                        internal_resistance_ohm=0.05, hover_current_a=4.0,
                                        thrust_from_voltage=True, ref_cell_v=3.8))


def _flat(values: Any) -> list[float]:
    """A message field or a FlightState field as floats (bytes and text as their codes)."""
    if isinstance(values, (bytes, bytearray)):
        return [float(b) for b in values]
    if isinstance(values, str):
        return [float(ord(c)) for c in values]
    if isinstance(values, (list, tuple, np.ndarray)):
        return [float(v) for v in np.asarray(values, dtype=float).ravel()]
    return [float(values)]


def _state_row(s: flight.FlightState) -> list[float]:
    row: list[float] = []
    for name in ("t_s", "pos_ned_m", "vel_ned_m_s", "q_ned_frd", "rates_frd_rad_s",
                 "specific_force_frd_m_s2", "thrust_norm", "motor_cmd", "landed",
                 "ground_contact", "height_agl_m", "estimate_t_s", "reset_counter",
                 "heading_valid", "battery_v", "battery_a", "battery_consumed_mah",
                 "battery_soc"):
        row += _flat(getattr(s, name))
    return row


class _Record:
    """What a run produced: per-step plant rows, FlightState rows and telemetry messages."""

    def __init__(self) -> None:
        self.plant: list[list[float]] = []
        self.state: list[list[float]] = []
        self.tel_step: list[int] = []
        self.tel_id: list[int] = []
        self.tel_len: list[int] = []
        self.tel_vals: list[float] = []

    def messages(self, k: int, msgs: list[Any], mav: Any) -> None:
        for msg in msgs:
            msg.pack(mav)  # what the runner sends: each message must pack
            vals: list[float] = []
            for name in msg.fieldnames:
                vals += _flat(getattr(msg, name))
            self.tel_step.append(k)
            self.tel_id.append(msg.get_msgId())
            self.tel_len.append(len(vals))
            self.tel_vals += vals

    def arrays(self, prefix: str) -> dict[str, np.ndarray]:
        return {f"{prefix}_plant": np.array(self.plant), f"{prefix}_state": np.array(self.state),
                f"{prefix}_tel_step": np.array(self.tel_step, dtype=np.int64),
                f"{prefix}_tel_id": np.array(self.tel_id, dtype=np.int64),
                f"{prefix}_tel_len": np.array(self.tel_len, dtype=np.int64),
                f"{prefix}_tel_vals": np.array(self.tel_vals)}


def _world(name: str) -> dict[str, Any]:
    if name == "calm":
        return {"world": WorldParams(), "seed": 0, "noise": False, "kw": {}}
    return {"world": WorldParams(wind=FIELD_WIND, power=FIELD_POWER), "seed": 7, "noise": True,
            "kw": {"aero": quadmodel.default_vehicle().aero, "estimator": PRESETS["gps"],
                   "estimator_events": (EstimatorEvent(9.0, "position_reset",
                                                       delta_ned_m=(0.3, -0.2, 0.1)),)}}


def run_mock(world: str, steps: int = STEPS, overrides: dict[str, object] | None = None
             ) -> _Record:
    """The whole mock step, as the runner drives it, under a scripted client."""
    w = _world(world)
    params = ParamStore({"RTL_RETURN_ALT": 4.0, "RTL_CONE_ANG": 0, **(overrides or {})})
    plant = flight.mock_plant_params(quadmodel.default_vehicle().vehicle)
    core = flight.FlightCore(plant, params.flight_gains(),
                             quadmodel.Disturbance(wind_enu_m_s=w["world"].wind.mean_enu_m_s),
                             np.random.default_rng(w["seed"]), (0.0, 0.0, 0.0), w["noise"],
                             world=w["world"], **w["kw"])
    vehicle = Vehicle(params, core)
    tel = Telemetry(vehicle, GeoOrigin(), mav_type=2, sysid=1)
    replies: list[Any] = []
    handlers = Handlers(vehicle, params, tel, GeoOrigin(), sysid=1, compid=1,
                        send=replies.append)
    out_mav = M.MAVLink(None, 1, 1)
    client = M.MAVLink(None, 245, 190)
    rec = _Record()
    latest: dict[str, Any] = {}

    def feed(msg: Any) -> None:
        handlers.handle(client.decode(bytearray(msg.pack(client))))

    def command(cmd: int, *p: float) -> None:
        feed(M.MAVLink_command_long_message(1, 1, cmd, 0,
                                            *(list(p) + [math.nan] * (7 - len(p)))))

    def thrust() -> float:
        lpn = latest.get("LOCAL_POSITION_NED")
        if lpn is None:
            return 0.5
        return min(max(0.5 + 0.08 * (lpn.z + 2.5) + 0.1 * lpn.vz, 0.0), 1.0)

    def client_step(k: int) -> None:
        t = k * 1e-3
        if k == 300:
            command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        elif k == 350:
            command(M.MAV_CMD_NAV_TAKEOFF)
        elif k == 4500:
            command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0)  # OFFBOARD (setpoints stream from 4000)
        elif k == 11000:
            command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH)
        if k % 20 or not 4000 <= k < 11000:
            return
        if k < 7000:  # attitude, a turn; yaw-rate feed-forward on the first half
            tt = t - 4.0
            roll, pitch, yaw = 0.08 * math.sin(2.0 * tt), 0.05, 0.6 * tt
            q = frames_q(roll, pitch, yaw)
            mask = 0b011 if k < 5500 else 0b111
            feed(M.MAVLink_set_attitude_target_message(0, 1, 1, mask, q, 0.0, 0.0, 0.3,
                                                       thrust()))
        elif k < 8500:  # body rates; the yaw rate first held (ignored)
            feed(M.MAVLink_set_attitude_target_message(
                0, 1, 1, 0b10000100 if k < 7750 else 0b10000000, [1.0, 0.0, 0.0, 0.0], 0.0,
                0.1 * math.sin(3.0 * (t - 7.0)), 0.4, thrust()))
        else:  # position with a heading, then velocity only
            if k < 10000:
                feed(M.MAVLink_set_position_target_local_ned_message(
                    0, 1, 1, M.MAV_FRAME_LOCAL_NED, 8 | 16 | 32 | 64 | 128 | 256 | 2048,
                    1.5, -1.0, -3.0, 0, 0, 0, 0, 0, 0, 0.7, 0.0))
            else:
                feed(M.MAVLink_set_position_target_local_ned_message(
                    0, 1, 1, M.MAV_FRAME_LOCAL_NED, 1 | 2 | 4 | 64 | 128 | 256 | 1024,
                    0, 0, 0, 0.5, 0.3, -0.2, 0, 0, 0, 0.0, 0.2))

    for k in range(steps):
        client_step(k)
        msgs = list(replies)
        replies.clear()
        vehicle.step(0.001)
        if vehicle.outbox:
            msgs += tel.statustexts()
        if vehicle.t_s >= tel.next_due_s:
            msgs += tel.due(vehicle.t_s)
        if k % 50 == 49:  # the runner's per-batch sends
            msgs += tel.statustexts() + tel.mission_status()
        for msg in msgs:
            latest[msg.get_type()] = msg
        rec.messages(k, msgs, out_mav)
        p = core.plant
        if k % PLANT_EVERY == 0:
            rec.plant.append(list(p.x_tuple) + list(p.forces_list)
                             + [float(vehicle.armed), float(vehicle.custom_mode)])
        if k % STATE_EVERY == 0:
            rec.state.append(_state_row(core.state))
    return rec


def frames_q(roll: float, pitch: float, yaw: float) -> list[float]:
    """NED ZYX Euler -> (w, x, y, z), the client's conversion."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


def run_core(world: str, steps: int = 12500) -> _Record:
    """The flight core alone under direct requests (numpy arrays, NaN components, split
    steps of 2.5 ms)."""
    w = _world(world)
    gains = ParamStore().flight_gains()
    plant = flight.mock_plant_params(quadmodel.default_vehicle().vehicle)
    core = flight.FlightCore(plant, gains, quadmodel.Disturbance(),
                             np.random.default_rng(w["seed"] + 1), (0.0, 0.0, -0.5), w["noise"],
                             world=w["world"], **w["kw"])
    core.set_pose((0.0, 0.0, -3.0), 0.3)
    rec = _Record()
    nan3 = np.full(3, math.nan)
    hold = flight.hold_target(core.state, gains)
    requests: list[tuple[int, Any]] = [
        (0, hold),
        (1000, flight.AttitudeTarget(np.array([0.99, 0.05, -0.03, 0.1]) / np.linalg.norm(
            [0.99, 0.05, -0.03, 0.1]), np.array([0.0, 0.0, 0.2]), 0.55)),
        (2000, flight.AttitudeTarget(None, np.array([math.nan, 0.2, -0.3]), 0.5)),
        (2600, flight.PositionTarget(np.array([1.0, math.nan, -2.0]),
                                     np.array([math.nan, 0.5, math.nan]), nan3, math.nan,
                                     0.3)),
        (4000, flight.land_target(core.state, gains)),
        (12000, flight.Idle()),
    ]
    k = 0
    request: Any = hold
    while k < steps:
        for at, req in requests:
            if k == at:
                request = req
                if at == 4000:
                    request = flight.land_target(core.state, gains)
        dt = 0.0025 if 3000 <= k < 3500 else 0.001
        core.step(dt, request)
        k += 1
        p = core.plant
        if k % PLANT_EVERY == 0:
            rec.plant.append(list(p.x_tuple) + list(p.forces_list)
                             + [core.t_s, float(core.landed)])
        if k % STATE_EVERY == 0:
            rec.state.append(_state_row(core.state))
    return rec


CASES = ("calm", "field", "core_calm", "core_field")


def _run(name: str) -> _Record:
    world = name.removeprefix("core_")
    return run_core(world) if name.startswith("core_") else run_mock(world)


def _compare(prefix: str, rec: _Record, ref: Any) -> None:
    got = rec.arrays(prefix)
    for key in ("plant", "state"):
        a, b = got[f"{prefix}_{key}"], ref[f"{prefix}_{key}"][:len(got[f"{prefix}_{key}"])]
        assert a.shape == b.shape, f"{prefix} {key}: shape {a.shape} != {b.shape}"
        bad = ~np.isclose(a, b, rtol=TOL, atol=TOL, equal_nan=True)
        if bad.any():
            i, j = np.argwhere(bad)[0]
            raise AssertionError(f"{prefix} {key}: first difference at row {i} column {j}: "
                                 f"{a[i, j]!r} != {b[i, j]!r} ({int(bad.sum())} values differ)")
    n = len(got[f"{prefix}_tel_id"])
    for key in ("tel_step", "tel_id", "tel_len"):
        a, b = got[f"{prefix}_{key}"], ref[f"{prefix}_{key}"][:n]
        assert a.shape == b.shape and np.array_equal(a, b), \
            f"{prefix} {key}: the messages differ (first at {np.argmax(a != b) if a.shape == b.shape else '?'})"
    a, b = got[f"{prefix}_tel_vals"], ref[f"{prefix}_tel_vals"][:len(got[f"{prefix}_tel_vals"])]
    bad = ~np.isclose(a, b, rtol=TOL, atol=TOL, equal_nan=True)
    if bad.any():
        i = int(np.argmax(bad))
        ends = np.cumsum(got[f"{prefix}_tel_len"])
        m = int(np.searchsorted(ends, i, side="right"))
        raise AssertionError(f"{prefix} telemetry: message {m} (id {got[f'{prefix}_tel_id'][m]},"
                             f" step {got[f'{prefix}_tel_step'][m]}) value {a[i]!r} != {b[i]!r}")


@pytest.fixture(scope="module")
def reference() -> Any:
    return np.load(FIXTURE)


@pytest.mark.parametrize("name", CASES)
def test_step_equals_recorded(name: str, reference: Any) -> None:
    rec = _run(name)
    assert len(rec.plant) == len(reference[f"{name}_plant"])
    _compare(name, rec, reference)


def test_the_comparison_sees_a_small_change(reference: Any) -> None:
    """A hover thrust parameter off by 1e-6 fails the comparison: it is not vacuous."""
    rec = run_mock("calm", steps=3000, overrides={"MPC_THR_HOVER": 0.500001})
    with pytest.raises(AssertionError, match="first difference|telemetry"):
        _compare("calm", rec, reference)


def record() -> None:
    arrays: dict[str, np.ndarray] = {}
    for name in CASES:
        arrays.update(_run(name).arrays(name))
    FIXTURE.parent.mkdir(exist_ok=True)
    np.savez_compressed(FIXTURE, **arrays)
    print(f"wrote {FIXTURE} ({FIXTURE.stat().st_size} bytes)")


if __name__ == "__main__":
    record()
