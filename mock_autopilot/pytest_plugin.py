"""A pytest plugin for users' own tests: a lockstepped mock autopilot per test, and its truth.

Owns the ``mock_autopilot`` and ``mock_autopilot_factory`` fixtures, the ``mock_autopilot``
mark and what they hand to a test: MockOptions (a test's choice of scenario, seed, PX4
parameters and vehicle file), RunningMock (a mock on a free loopback port, its connection
URLs) and Truth (an immutable snapshot of what the simulated vehicle really did). The installed
package registers it under the ``pytest11`` entry point (pyproject.toml), so any project with
``gslqi-offboard`` installed has the fixtures without a conftest.py (docs/testing.md, "A pytest
plugin for your own tests").

Each mock runs in a thread of its own with its own asyncio event loop, so a blocking client
(pymavlink) and one with a loop or a server of its own (MAVSDK, a subprocess) can fly it alike.
The truth is recorded inside that loop, from the physics (the plant's state, not the estimate
the mock sends): the vehicle's step is wrapped on the instance (no change to the runner), a
sample of the state is kept every ``sample_period_s`` of simulated time, and the events
(modes, arming, ground contacts and lift-offs) and the largest tilt are tracked on every 1 ms
step. The test thread reads snapshots under a lock and waits on a condition the recorder
notifies; nothing sequences on sleeps.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields
from functools import cached_property
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, TypeVar, overload

import pytest

if TYPE_CHECKING:  # imported when used: pytest loads this plugin in every run, keep that light
    import numpy as np
    from numpy.typing import NDArray

    import quadmodel
    from mavio.px4 import Px4Mode
    from mock_autopilot.runner import MockAutopilot, MockConfig
    from mock_autopilot.scenario import Scenario

    FloatArray = NDArray[np.float64]

T = TypeVar("T")

MARK = "mock_autopilot"
#: a touchdown faster than this (3D speed the instant before contact) is a crash: a free fall
#: from about 0.45 m; PX4 touches down at MPC_LAND_SPEED, 0.7 m/s by default
CRASH_SPEED_M_S = 3.0
#: a touchdown tilted more than this is a crash (it lands on a rotor, not on its legs)
CRASH_TILT_DEG = 45.0
#: the body is airborne (a lift-off, then a touchdown at the next contact) once this high: the
#: contacts of a landing's last centimetres and of a take-off's first count once
LIFTOFF_HEIGHT_M = 0.05
#: the mock's thread blocks GIL_YIELD_S every GIL_YIELD_PERIOD_S of wall time: free-running
#: (no lock point to wait at) it would otherwise never block, only release the GIL for a
#: moment in each select(0) and take it back before a test thread woken meanwhile can run
#: (CPython's GIL hands over only after 5 ms without such a release), starving the test
GIL_YIELD_PERIOD_S = 0.005
GIL_YIELD_S = 0.0001
START_TIMEOUT_S = 20.0  #: wall bound of a mock's start (thread, loop, link)
STOP_TIMEOUT_S = 20.0  #: wall bound of a mock's stop and its thread's join


class MockOptionError(ValueError):
    """A bad argument of the mock_autopilot fixture, mark or factory; the message names it."""


def _fail(name: str, text: str) -> MockOptionError:
    return MockOptionError(f"mock_autopilot: argument {name}: {text}")


@dataclass(frozen=True)
class MockOptions:
    """A test's mock: its world, seed, PX4 parameters and vehicle, and how it is run.

    ``scenario`` is a shipped name (calm, gusty, ...), a scenario TOML file or a Scenario;
    ``vehicle`` a vehicle TOML file, a shipped vehicle name (default, sih_1kg) or a
    quadmodel.VehicleFile (None: the shipped default). A relative file is taken from
    ``base_dir`` (the fixture sets the test file's folder). ``params`` are PX4 parameters
    (name -> number) set at boot. With ``lockstep`` the mock's clock advances only as far as its
    peer has answered (mock_autopilot.runner); ``speed`` is then an upper bound (inf: as fast as
    the machine goes). Truth is sampled every ``sample_period_s`` of simulated time."""

    scenario: str | Path | Scenario = "calm"
    seed: int = 0
    params: Mapping[str, float | int] = field(default_factory=dict)
    vehicle: str | Path | quadmodel.VehicleFile | None = None
    speed: float = math.inf
    lockstep: bool = True
    lockstep_patience_s: float = 2.0
    mass_scale: float = 1.0
    wind_enu_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sensor_noise: bool = False
    sample_period_s: float = 0.01
    crash_speed_m_s: float = CRASH_SPEED_M_S
    crash_tilt_deg: float = CRASH_TILT_DEG
    base_dir: Path | None = None

    def __post_init__(self) -> None:
        import quadmodel
        from mock_autopilot.scenario import Scenario
        if not isinstance(self.scenario, (str, Path, Scenario)):
            raise _fail("scenario", "must be a shipped scenario's name, a .toml file or a "
                        f"Scenario, got {self.scenario!r} ({type(self.scenario).__name__})")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise _fail("seed", f"must be an int >= 0, got {self.seed!r} "
                        f"({type(self.seed).__name__})")
        if not isinstance(self.params, Mapping):
            raise _fail("params", "must be a mapping of PX4 parameter names to numbers, got "
                        f"{self.params!r} ({type(self.params).__name__})")
        object.__setattr__(self, "params", MappingProxyType(dict(self.params)))
        if self.vehicle is not None and not isinstance(self.vehicle, (str, Path,
                                                                      quadmodel.VehicleFile)):
            raise _fail("vehicle", "must be a vehicle .toml file, a shipped vehicle's name or a "
                        f"quadmodel.VehicleFile, got {self.vehicle!r} "
                        f"({type(self.vehicle).__name__})")
        for name in ("speed", "lockstep_patience_s", "mass_scale", "sample_period_s",
                     "crash_speed_m_s", "crash_tilt_deg"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
                raise _fail(name, f"must be a number, got {v!r} ({type(v).__name__})")
        if not 0.001 <= self.sample_period_s <= 1.0:
            raise _fail("sample_period_s", f"must be in [0.001, 1] s, got {self.sample_period_s!r}")
        for name in ("lockstep", "sensor_noise"):
            if not isinstance(getattr(self, name), bool):
                raise _fail(name, f"must be True or False, got {getattr(self, name)!r}")
        wind = self.wind_enu_m_s
        if (not isinstance(wind, (tuple, list)) or len(wind) != 3
                or not all(isinstance(c, (int, float)) and not isinstance(c, bool)
                           and math.isfinite(c) for c in wind)):
            raise _fail("wind_enu_m_s", f"must be 3 finite numbers (east, north, up m/s), got "
                        f"{wind!r}")
        object.__setattr__(self, "wind_enu_m_s", tuple(float(c) for c in wind))

    @classmethod
    def from_kwargs(cls, where: str, **kwargs: Any) -> MockOptions:
        """Options from keyword arguments; an unknown one is named, with the known ones."""
        known = [f.name for f in fields(cls)]
        for name in kwargs:
            if name not in known:
                raise MockOptionError(f"mock_autopilot: unknown argument {name!r} in {where}; "
                                      f"known: {', '.join(known)}")
        return cls(**kwargs)

    def _path(self, value: str | Path) -> Path:
        path = Path(value)
        return path if path.is_absolute() or self.base_dir is None else self.base_dir / path

    def config(self) -> MockConfig:
        """The MockConfig these options give (loopback, port 0); every file and value checked,
        a bad one named in a MockOptionError."""
        import quadmodel
        from mock_autopilot.params import ParamError, ParamStore
        from mock_autopilot.runner import MockConfig
        from mock_autopilot.scenario import Scenario, ScenarioError, load_scenario
        scenario = self.scenario
        if not isinstance(scenario, Scenario):
            local = self._path(scenario)
            try:
                scenario = load_scenario(local if Path(scenario).suffix == ".toml"
                                         or local.exists() else scenario)
            except ScenarioError as exc:
                raise _fail("scenario", str(exc)) from None
        vehicle = aero = None
        if isinstance(self.vehicle, quadmodel.VehicleFile):
            vehicle, aero = self.vehicle.vehicle, self.vehicle.aero
        elif self.vehicle is not None:
            local = self._path(self.vehicle)
            try:
                vfile = (quadmodel.load_vehicle(local) if local.suffix == ".toml"
                         or local.exists() else quadmodel.bundled_vehicle(str(self.vehicle)))
            except quadmodel.ParamsError as exc:
                raise _fail("vehicle", str(exc)) from None
            vehicle, aero = vfile.vehicle, vfile.aero
        try:
            ParamStore(self.params)
        except ParamError as exc:
            raise _fail("params", str(exc)) from None
        try:
            return MockConfig(link="udpin:127.0.0.1:0", speed=float(self.speed),
                              lockstep=self.lockstep,
                              lockstep_patience_s=float(self.lockstep_patience_s),
                              vehicle=vehicle, aero=aero, autopilot_params=dict(self.params),
                              params_source="the mock_autopilot fixture's params",
                              wind_enu_m_s=self.wind_enu_m_s,  # type: ignore[arg-type]
                              mass_scale=float(self.mass_scale), seed=self.seed,
                              sensor_noise=self.sensor_noise, scenario=scenario)
        except (ValueError, ParamError) as exc:
            raise MockOptionError(f"mock_autopilot: {exc}") from None


# -- the truth -----------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Sample:
    """The true state at one simulated time (NED from home; attitude ZYX Euler NED/FRD)."""

    t_s: float
    pos_ned_m: tuple[float, float, float]
    vel_ned_m_s: tuple[float, float, float]
    euler_rad: tuple[float, float, float]  #: roll, pitch, yaw (PX4's frames)
    tilt_deg: float  #: the body z axis from the vertical
    armed: bool
    mode: Px4Mode  #: the commander's nav_state
    ground_contact: bool
    landed: bool  #: the mock's land detector (PX4's MulticopterLandDetector)


@dataclass(frozen=True, slots=True)
class ModeChange:
    t_s: float
    mode: Px4Mode


@dataclass(frozen=True, slots=True)
class Contact:
    """The body reached the ground (a touchdown) at t_s after a flight (LIFTOFF_HEIGHT_M up at
    least), with the speed and tilt it had the instant before."""

    t_s: float
    speed_m_s: float
    descent_m_s: float
    tilt_deg: float
    pos_ned_m: tuple[float, float, float]


class _Samples(Sequence[Sample]):
    """The first ``n`` samples of the recorder's append-only list: a fixed, read-only view."""

    __slots__ = ("_items", "_n")

    def __init__(self, items: list[Sample], n: int) -> None:
        self._items, self._n = items, n

    def __len__(self) -> int:
        return self._n

    @overload
    def __getitem__(self, i: int) -> Sample: ...

    @overload
    def __getitem__(self, i: slice) -> Sequence[Sample]: ...

    def __getitem__(self, i: int | slice) -> Sample | Sequence[Sample]:
        if isinstance(i, slice):
            return tuple(self._items[:self._n][i])
        if not -self._n <= i < self._n:
            raise IndexError("sample index out of range")
        return self._items[i % self._n]

    def __iter__(self) -> Iterator[Sample]:
        items = self._items
        return (items[k] for k in range(self._n))


@dataclass(frozen=True, eq=False)
class Truth:
    """What the simulated vehicle really did up to ``t_s`` (simulated seconds since boot).

    ``samples`` every sample period; ``mode_changes``, ``arming`` and ``touchdowns`` and the
    largest tilt on every 1 ms step. Arrays (``times_s``, ``positions_ned_m``, ...) are built
    from the samples on first use. ``messages``: what the mock received, by type."""

    t_s: float
    now: Sample  #: the state at t_s (the latest step published: a sample or an event)
    samples: Sequence[Sample]
    mode_changes: tuple[ModeChange, ...]
    arming: tuple[tuple[float, bool], ...]  #: (t_s, armed) at each change
    touchdowns: tuple[Contact, ...]
    liftoffs: tuple[float, ...]  #: times the body left the ground (to LIFTOFF_HEIGHT_M up)
    peak_tilt_deg: float  #: over every step
    peak_tilt_t_s: float
    peak_height_m: float  #: over every step, above home
    messages: Mapping[str, int]
    crash_speed_m_s: float = CRASH_SPEED_M_S
    crash_tilt_deg: float = CRASH_TILT_DEG
    stopped: bool = False  #: the mock has stopped: this is the whole flight

    # -- now and the events ----------------------------------------------------------------------

    @property
    def armed(self) -> bool:
        return self.now.armed

    @property
    def mode(self) -> Px4Mode:
        """The nav state now."""
        return self.now.mode

    @property
    def ground_contact(self) -> bool:
        return self.now.ground_contact

    @property
    def modes_entered(self) -> tuple[Px4Mode, ...]:
        """The nav states in the order entered (the boot mode first)."""
        return tuple(c.mode for c in self.mode_changes)

    @property
    def mode_names(self) -> tuple[str, ...]:
        return tuple(m.name for m in self.modes_entered)

    @property
    def custom_modes_entered(self) -> tuple[int, ...]:
        """HEARTBEAT.custom_mode of each mode entered (PX4's main and sub mode)."""
        return tuple(m.custom_mode for m in self.modes_entered)

    @property
    def has_flown(self) -> bool:
        """The body left the ground at least once."""
        return bool(self.liftoffs)

    @property
    def on_ground(self) -> bool:
        """Resting on the ground now: in contact and landed by the land detector."""
        return self.now.ground_contact and self.now.landed

    @property
    def landed(self) -> bool:
        """It flew and is on the ground now."""
        return self.has_flown and self.on_ground

    @property
    def crash(self) -> Contact | None:
        """The first touchdown faster than crash_speed_m_s or tilted beyond crash_tilt_deg."""
        for c in self.touchdowns:
            if c.speed_m_s > self.crash_speed_m_s or c.tilt_deg > self.crash_tilt_deg:
                return c
        return None

    @property
    def crashed(self) -> bool:
        return self.crash is not None

    def message_count(self, name: str) -> int:
        """How many messages of type ``name`` (e.g. "SET_POSITION_TARGET_LOCAL_NED") came in."""
        return int(self.messages.get(name, 0))

    # -- arrays --------------------------------------------------------------------------------

    @cached_property
    def times_s(self) -> FloatArray:
        return _array([s.t_s for s in self.samples])

    @cached_property
    def positions_ned_m(self) -> FloatArray:
        return _array([s.pos_ned_m for s in self.samples], 3)

    @property
    def positions_enu_m(self) -> FloatArray:
        return self.positions_ned_m[:, [1, 0, 2]] * (1.0, 1.0, -1.0)

    @cached_property
    def velocities_ned_m_s(self) -> FloatArray:
        return _array([s.vel_ned_m_s for s in self.samples], 3)

    @property
    def velocities_enu_m_s(self) -> FloatArray:
        return self.velocities_ned_m_s[:, [1, 0, 2]] * (1.0, 1.0, -1.0)

    @cached_property
    def attitudes_rad(self) -> FloatArray:
        """Roll, pitch, yaw (ZYX Euler, NED/FRD: PX4's) per sample."""
        return _array([s.euler_rad for s in self.samples], 3)

    @cached_property
    def tilts_deg(self) -> FloatArray:
        return _array([s.tilt_deg for s in self.samples])

    @property
    def heights_m(self) -> FloatArray:
        """Height above home per sample."""
        return -self.positions_ned_m[:, 2]

    def _window(self, start_s: float | None, end_s: float | None) -> NDArray[np.bool_]:
        t = self.times_s
        return ((t >= (-math.inf if start_s is None else start_s))
                & (t <= (math.inf if end_s is None else end_s)))

    # -- measures ------------------------------------------------------------------------------

    def max_tilt_deg(self, start_s: float | None = None, end_s: float | None = None) -> float:
        """The largest tilt: over every step for the whole flight, over the samples in a
        window of simulated time."""
        if start_s is None and end_s is None:
            return self.peak_tilt_deg
        tilts = self.tilts_deg[self._window(start_s, end_s)]
        return float(tilts.max()) if tilts.size else math.nan

    def max_height_m(self, start_s: float | None = None, end_s: float | None = None) -> float:
        """The largest height above home: over every step, or over the samples in a window."""
        if start_s is None and end_s is None:
            return self.peak_height_m
        h = self.heights_m[self._window(start_s, end_s)]
        return float(h.max()) if h.size else math.nan

    def at(self, t_s: float) -> Sample:
        """The last sample at or before t_s (the first if t_s is before it)."""
        if not self.samples:
            raise LookupError("no sample recorded yet")
        import numpy as np
        k = int(np.searchsorted(self.times_s, t_s, side="right")) - 1
        return self.samples[max(k, 0)]

    def closest_approach(self, point_ned_m: Sequence[float], start_s: float | None = None
                         ) -> tuple[float, float]:
        """(distance m, t_s) of the samples nearest ``point_ned_m`` (from start_s on)."""
        import numpy as np
        mask = self._window(start_s, None)
        if not mask.any():
            return math.inf, math.nan
        d = np.linalg.norm(self.positions_ned_m[mask] - np.asarray(point_ned_m, float), axis=1)
        k = int(np.argmin(d))
        return float(d[k]), float(self.times_s[mask][k])

    # -- assertions ----------------------------------------------------------------------------

    def summary(self) -> str:
        """One line: time, position, tilt, modes, contacts; for assertion messages."""
        where = "at NED (" + ", ".join(f"{v:.2f}" for v in self.now.pos_ned_m) + ") m"
        return (f"truth at {self.t_s:.3f} s: {where}, {'armed' if self.armed else 'disarmed'} "
                f"in {self.mode.name}, modes {'>'.join(self.mode_names)}, peak tilt "
                f"{self.peak_tilt_deg:.1f} deg, peak height {self.peak_height_m:.2f} m, "
                f"{len(self.touchdowns)} touchdowns"
                f"{', on the ground' if self.on_ground else ''}")

    def assert_visited(self, points_ned_m: Sequence[Sequence[float]], within_m: float = 1.0,
                       in_order: bool = True) -> list[float]:
        """Each point came within ``within_m`` (in order: each after the previous was reached);
        returns the times. The message lists every point's closest approach."""
        times: list[float] = []
        start: float | None = None
        lines, ok = [], True
        for p in points_ned_m:
            d, t = self.closest_approach(p, start if in_order else None)
            hit = d <= within_m
            ok &= hit
            lines.append(f"  ({', '.join(f'{v:g}' for v in p)}): closest {d:.2f} m at {t:.2f} s"
                         f"{'' if hit else '  <- missed'}")
            times.append(t)
            if in_order and hit:
                start = t
        if not ok:
            raise AssertionError(f"the vehicle did not pass within {within_m:g} m of every point"
                                 f"{' in order' if in_order else ''} (NED m):\n"
                                 + "\n".join(lines) + f"\n{self.summary()}")
        return times

    def assert_landed(self) -> None:
        if not self.landed:
            why = ("it never left the ground" if not self.has_flown else
                   "it is not resting on the ground")
            raise AssertionError(f"the vehicle has not landed: {why}; {self.summary()}")

    def assert_no_crash(self) -> None:
        c = self.crash
        if c is not None:
            raise AssertionError(
                f"the vehicle crashed at {c.t_s:.3f} s: touchdown at {c.speed_m_s:.2f} m/s "
                f"(crash above {self.crash_speed_m_s:g}), tilted {c.tilt_deg:.1f} deg (crash "
                f"above {self.crash_tilt_deg:g}) at NED "
                f"({', '.join(f'{v:.2f}' for v in c.pos_ned_m)}) m; {self.summary()}")

    def assert_max_tilt_below(self, limit_deg: float) -> None:
        if not self.peak_tilt_deg < limit_deg:
            raise AssertionError(f"the vehicle tilted {self.peak_tilt_deg:.2f} deg at "
                                 f"{self.peak_tilt_t_s:.3f} s, not below {limit_deg:g} deg; "
                                 f"{self.summary()}")

    def assert_entered(self, *modes: Px4Mode) -> None:
        """Every mode in ``modes`` was entered (in any order)."""
        missing = [m.name for m in modes if m not in self.modes_entered]
        if missing:
            raise AssertionError(f"mode(s) {', '.join(missing)} never entered; entered "
                                 f"{' > '.join(self.mode_names)}; {self.summary()}")


# -- the recorder, inside the mock's loop ------------------------------------------------------

@dataclass(frozen=True, slots=True)
class _Published:
    """What the recorder last published: replaced whole (one assignment), never changed."""

    version: int
    last: Sample
    lengths: tuple[int, int, int, int, int]  #: samples, modes, arming, touchdowns, liftoffs
    peaks: tuple[float, float, float]  #: cos of the largest tilt, its time, the highest z
    messages: Mapping[str, int]
    stopped: bool = False


class _Recorder:
    """Tracks the truth on every step of ``mock.vehicle`` (its step wrapped on the instance),
    inside the mock's loop, and publishes it for the test thread without a lock on the hot
    path: the lists only grow, and each publication is one new _Published (their lengths, the
    peaks, the latest state) put in place by a single assignment. A waiter registers an Event,
    then checks the version; a publication sets the Events registered (a lock taken only
    then), so a waiting test thread is woken without competing for a lock the mock takes at
    every sample."""

    def __init__(self, mock: MockAutopilot, options: MockOptions) -> None:
        self.mock, self.options = mock, options
        self._every = max(1, round(options.sample_period_s / 0.001))
        self._k = 0
        self.samples: list[Sample] = []
        self.modes: list[ModeChange] = []
        self.arming: list[tuple[float, bool]] = []
        self.touchdowns: list[Contact] = []
        self.liftoffs: list[float] = []
        self._received = -1
        v = mock.vehicle
        plant = mock.core.plant  # type: ignore[attr-defined]
        self._plant = plant
        x = plant.x_tuple
        self._contact = bool(plant.ground_contact)
        self._airborne = not self._contact
        self._left_s = v.t_s  #: when the body last left the ground
        self._prev = x
        self._min_cos, self._min_cos_t_s = math.cos(x[6]) * math.cos(x[7]), v.t_s
        self._max_z = x[2]
        self._nav, self._armed = v.nav_state, v.armed
        self.modes.append(ModeChange(v.t_s, v.nav_state))
        first = self._sample()
        self.samples.append(first)
        self.published = _Published(0, first, (1, 1, 0, 0, 0),
                                    (self._min_cos, self._min_cos_t_s, self._max_z),
                                    MappingProxyType({}))
        self._waiters: list[threading.Event] = []
        self._waiters_lock = threading.Lock()
        self._next_yield = 0.0
        self._step = v.step

        def step(dt_s: float) -> None:
            self._step(dt_s)
            self._on_step()

        v.step = step  # type: ignore[method-assign]

    def _sample(self) -> Sample:
        v, x = self.mock.vehicle, self._plant.x_tuple
        return Sample(v.t_s, (x[1], x[0], -x[2]), (x[4], x[3], -x[5]),
                      (x[6], -x[7], math.remainder(math.pi / 2.0 - x[8], 2.0 * math.pi)),
                      _tilt_deg(x), v.armed, v.nav_state, bool(self._plant.ground_contact),
                      bool(self.mock.core.landed))

    def _on_step(self) -> None:
        plant, v = self._plant, self.mock.vehicle
        x = plant.x_tuple
        event = False
        c = math.cos(x[6]) * math.cos(x[7])
        if c < self._min_cos:
            self._min_cos, self._min_cos_t_s = c, v.t_s
        if x[2] > self._max_z:
            self._max_z = x[2]
        contact = plant.ground_contact
        if contact != self._contact:  # a lift-off counts once the body is LIFTOFF_HEIGHT_M up
            self._contact = contact
            if not contact:
                self._left_s = v.t_s
            elif self._airborne:  # a touchdown: the state the instant before the ground
                p = self._prev    # stopped it
                self._airborne, event = False, True
                self.touchdowns.append(Contact(v.t_s, math.sqrt(p[3] ** 2 + p[4] ** 2 + p[5] ** 2),
                                               max(-p[5], 0.0), _tilt_deg(p),
                                               (x[1], x[0], -x[2])))
        elif not contact and not self._airborne and x[2] > LIFTOFF_HEIGHT_M:
            self._airborne, event = True, True
            self.liftoffs.append(self._left_s)
        self._prev = x
        if v.nav_state is not self._nav:
            self._nav, event = v.nav_state, True
            self.modes.append(ModeChange(v.t_s, v.nav_state))
        if v.armed != self._armed:
            self._armed, event = v.armed, True
            self.arming.append((v.t_s, v.armed))
        self._k += 1
        due = self._k % self._every == 0
        if event or due:
            self.publish(sample=due)
        if self._k % 10 == 0 and time.perf_counter() >= self._next_yield:
            time.sleep(GIL_YIELD_S)  # fairness to the test thread (GIL_YIELD_PERIOD_S)
            self._next_yield = time.perf_counter() + GIL_YIELD_PERIOD_S

    def publish(self, sample: bool = True, stopped: bool = False) -> None:
        """The state now (a sample if ``sample``), the events and the message counts for the
        test thread; wakes its waiters. Called in the mock's thread (or once it has ended)."""
        last = self._sample()
        if sample:
            self.samples.append(last)
        old = self.published
        messages = old.messages
        ep = self.mock.endpoint
        if ep is not None and ep.stats.received != self._received:
            self._received = ep.stats.received
            messages = MappingProxyType(dict(ep.stats.by_type))
        self.published = _Published(
            old.version + 1, last, (len(self.samples), len(self.modes), len(self.arming),
                                    len(self.touchdowns), len(self.liftoffs)),
            (self._min_cos, self._min_cos_t_s, self._max_z), messages, old.stopped or stopped)
        if self._waiters:  # after the assignment: a waiter registers, then reads the version
            with self._waiters_lock:
                waiters, self._waiters = self._waiters, []
            for event in waiters:
                event.set()

    def waiter(self) -> threading.Event:
        """An Event set at the next publication (register, then check the version)."""
        event = threading.Event()
        with self._waiters_lock:
            self._waiters.append(event)
        return event

    def snapshot(self) -> Truth:
        """The truth as last published (from any thread)."""
        pub = self.published
        n_samples, n_modes, n_arming, n_down, n_up = pub.lengths
        min_cos, min_cos_t_s, max_z = pub.peaks
        return Truth(
            t_s=pub.last.t_s, now=pub.last, samples=_Samples(self.samples, n_samples),
            mode_changes=tuple(self.modes[:n_modes]), arming=tuple(self.arming[:n_arming]),
            touchdowns=tuple(self.touchdowns[:n_down]), liftoffs=tuple(self.liftoffs[:n_up]),
            peak_tilt_deg=math.degrees(math.acos(max(-1.0, min(1.0, min_cos)))),
            peak_tilt_t_s=min_cos_t_s, peak_height_m=max(max_z, 0.0), messages=pub.messages,
            crash_speed_m_s=self.options.crash_speed_m_s,
            crash_tilt_deg=self.options.crash_tilt_deg, stopped=pub.stopped)


def _array(rows: list[Any], width: int = 0) -> FloatArray:
    import numpy as np
    a = np.array(rows, dtype=float)
    return a.reshape(-1, width) if width else a


def _tilt_deg(x: Sequence[float]) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, math.cos(x[6]) * math.cos(x[7])))))


# -- a running mock ------------------------------------------------------------------------------

class RunningMock:
    """A mock autopilot flying in a thread of its own, listening on a free loopback UDP port.

    A client connects to ``url`` (``offboard --connect``, mavio, pymavlink's
    ``mavutil.mavlink_connection``) or ``mavsdk_url`` (MAVSDK's ``udpout://``); the mock learns
    the client from its first datagram. ``truth`` is a snapshot now; ``wait_for`` waits until a
    predicate on it holds. ``stop`` ends the flight and returns its whole truth."""

    def __init__(self, options: MockOptions, name: str = "mock-autopilot") -> None:
        self.options = options
        self.config = options.config()  # checks every argument before a thread starts
        self._ready = threading.Event()
        self._recorder: _Recorder | None = None
        self._mock: MockAutopilot | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_event: asyncio.Event | None = None
        self._error: BaseException | None = None
        self._final: Truth | None = None
        self.port = 0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    # -- life cycle ----------------------------------------------------------------------------

    def start(self, timeout_s: float = START_TIMEOUT_S) -> RunningMock:
        """Start the thread and wait until the link is open (its port known)."""
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise RuntimeError(f"the mock autopilot did not start within {timeout_s:g} s")
        if self._error is not None:
            raise RuntimeError(f"the mock autopilot failed to start: {self._error!r}") \
                from self._error
        return self

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # handed to the test thread (start, stop, wait_for)
            self._error = exc
        finally:
            recorder = self._recorder
            if recorder is not None and not recorder.published.stopped:  # it failed early
                recorder.publish(sample=False, stopped=True)
            self._ready.set()

    async def _main(self) -> None:
        from mock_autopilot.runner import MockAutopilot
        self._loop = asyncio.get_running_loop()
        self._stop_event = asyncio.Event()
        mock = self._mock = MockAutopilot(self.config)
        recorder = self._recorder = _Recorder(mock, self.options)
        await mock.start()
        self.port = mock.port
        self._ready.set()
        stopping = asyncio.create_task(self._stop_event.wait())
        running = asyncio.create_task(mock.wait())
        try:
            await asyncio.wait({stopping, running}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            stopping.cancel()
            try:
                await mock.stop()  # re-raises a failure of the mock's loop
            finally:
                for link in mock.links:  # stop() skips them when it re-raises (idempotent)
                    link.endpoint.close()
                running.cancel()
                await asyncio.gather(running, stopping, return_exceptions=True)
                recorder.publish(stopped=True)

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> Truth:
        """Stop the mock, join its thread and return the whole flight's truth; a failure of
        the mock is raised here."""
        if self._final is None:
            loop, event = self._loop, self._stop_event
            if loop is not None and event is not None and self._thread.is_alive():
                with contextlib.suppress(RuntimeError):  # the loop has closed meanwhile
                    loop.call_soon_threadsafe(event.set)
            if self._thread.ident is not None:
                self._thread.join(timeout_s)
                if self._thread.is_alive():
                    raise RuntimeError(f"the mock autopilot did not stop within {timeout_s:g} s")
            if self._recorder is None:  # it never ran: nothing flew
                raise RuntimeError("the mock autopilot did not start"
                                   f"{self._error_text()}") from self._error
            self._final = self._snapshot()
        if self._error is not None:
            raise RuntimeError(f"the mock autopilot failed: {self._error!r}") from self._error
        return self._final

    def __enter__(self) -> RunningMock:
        return self.start() if self._thread.ident is None else self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- where to reach it ---------------------------------------------------------------------

    @property
    def url(self) -> str:
        """``udpout:127.0.0.1:PORT``: for ``offboard --connect``, mavio and pymavlink."""
        return f"udpout:127.0.0.1:{self.port}"

    @property
    def pymavlink_url(self) -> str:
        """For ``pymavlink.mavutil.mavlink_connection(url, source_system=255)``."""
        return self.url

    @property
    def mavsdk_url(self) -> str:
        """``udpout://127.0.0.1:PORT``: MAVSDK's connection syntax (v2 and later):
        ``Mavsdk.add_any_connection`` (mavsdk 4) or ``System().connect(system_address=...)``."""
        return f"udpout://127.0.0.1:{self.port}"

    def geodetic(self, pos_ned_m: Sequence[float]) -> tuple[float, float, float]:
        """(lat deg, lon deg, altitude AMSL m) of a point NED from home (the mock's projection),
        for missions."""
        import numpy as np
        return self.config.home.geodetic(np.asarray(pos_ned_m, dtype=float))

    # -- the truth -----------------------------------------------------------------------------

    def _snapshot(self) -> Truth:
        if self._recorder is None:
            raise RuntimeError("the mock autopilot has not started")
        return self._recorder.snapshot()

    @property
    def truth(self) -> Truth:
        """What the vehicle really did up to now (an immutable snapshot)."""
        if self._final is not None:
            return self._final
        return self._snapshot()

    @property
    def sim_time_s(self) -> float:
        return self.truth.t_s

    def wait_for(self, predicate: Callable[[Truth], bool], timeout_s: float, what: str
                 ) -> Truth:
        """The first truth for which ``predicate`` holds, checked at every sample and event;
        AssertionError naming ``what`` (and the truth then) after ``timeout_s`` of wall time,
        or if the mock stops first."""
        deadline = time.monotonic() + timeout_s
        rec = self._recorder
        if rec is None:
            raise RuntimeError("the mock autopilot has not started")
        while True:
            seen = rec.published.version
            truth = rec.snapshot()
            if predicate(truth):
                return truth
            if truth.stopped:  # its thread ends: its failure, if any, is known then
                self._thread.join(STOP_TIMEOUT_S)
                raise AssertionError(f"the mock autopilot stopped before {what}"
                                     f"{self._error_text()}; {truth.summary()}")
            event = rec.waiter()
            while rec.published.version == seen:
                remaining = deadline - time.monotonic()
                if remaining <= 0.0:
                    raise AssertionError(f"timed out after {timeout_s:g} s (wall) waiting for "
                                         f"{what}; {rec.snapshot().summary()}")
                event.wait(remaining)

    async def wait_for_async(self, predicate: Callable[[Truth], bool], timeout_s: float,
                             what: str) -> Truth:
        """wait_for from a coroutine (an async test's loop keeps running meanwhile)."""
        return await asyncio.to_thread(self.wait_for, predicate, timeout_s, what)

    def _error_text(self) -> str:
        return f" (it failed: {self._error!r})" if self._error is not None else ""

    def call(self, fn: Callable[[MockAutopilot], T], timeout_s: float = 10.0) -> T:
        """``fn(mock)`` run inside the mock's loop (its MockAutopilot, safely), its result."""
        loop, mock = self._loop, self._mock
        if loop is None or mock is None or not self._thread.is_alive():
            raise RuntimeError("the mock autopilot is not running")

        async def run() -> T:
            return fn(mock)
        return asyncio.run_coroutine_threadsafe(run(), loop).result(timeout_s)

    def counters(self) -> dict[str, Any]:
        """MockAutopilot.counters(): the link's, the handlers' and the loop's counters."""
        return self.call(lambda mock: mock.counters())


# -- pytest: the mark, the fixtures ------------------------------------------------------------

def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", f"{MARK}(scenario='calm', seed=0, params={{}}, vehicle=None, ...): the "
        "options of the mock_autopilot fixture's mock (mock_autopilot.pytest_plugin.MockOptions)")


def _base_dir(request: pytest.FixtureRequest) -> Path | None:
    path = getattr(request, "path", None)
    return Path(path).parent if path is not None else None


def _mark_options(request: pytest.FixtureRequest) -> dict[str, Any]:
    kwargs: dict[str, Any] = {}
    for mark in reversed(list(request.node.iter_markers(MARK))):  # the closest wins
        if mark.args:
            raise MockOptionError(f"mock_autopilot: the {MARK} mark takes keyword arguments "
                                  f"only, got {mark.args!r}")
        kwargs.update(mark.kwargs)
    param = getattr(request, "param", None)  # parametrize(..., indirect=True)
    if param is not None:
        if not isinstance(param, Mapping):
            raise MockOptionError("mock_autopilot: an indirect parameter of the mock_autopilot "
                                  f"fixture must be a dict of options, got {param!r}")
        kwargs.update(param)
    return kwargs


class MockFactory:
    """``factory(**options) -> RunningMock``: a started mock per call (MockOptions' fields as
    keywords); ``stop_all`` stops them (the fixture's teardown)."""

    def __init__(self, base_dir: Path | None) -> None:
        self.base_dir = base_dir
        self.started: list[RunningMock] = []

    def __call__(self, **options: Any) -> RunningMock:
        return self.start("mock_autopilot_factory()", options)

    def start(self, where: str, options: dict[str, Any]) -> RunningMock:
        options.setdefault("base_dir", self.base_dir)
        running = RunningMock(MockOptions.from_kwargs(where, **options),
                              name=f"mock-autopilot-{len(self.started) + 1}")
        try:
            running.start()
        except BaseException:
            with contextlib.suppress(Exception):  # the thread, if it still runs
                running.stop()
            raise
        self.started.append(running)
        return running

    def stop_all(self) -> None:
        """Stop every mock started; the first failure is raised once all are stopped."""
        errors = []
        for running in self.started:
            try:
                running.stop()
            except Exception as exc:
                errors.append(exc)
        if errors:
            raise errors[0]


@pytest.fixture
def mock_autopilot_factory(request: pytest.FixtureRequest) -> Iterator[MockFactory]:
    """``mock_autopilot_factory(**options) -> RunningMock``: a started mock per call
    (MockOptions' fields as keywords), each stopped at teardown (a failure raised there)."""
    factory = MockFactory(_base_dir(request))
    yield factory
    factory.stop_all()


@pytest.fixture
def mock_autopilot(request: pytest.FixtureRequest, mock_autopilot_factory: MockFactory
                   ) -> RunningMock:
    """A started mock autopilot (lockstep, as fast as its peer answers) with the options of
    the test's ``mock_autopilot`` mark (or an indirect parameter); stopped at teardown."""
    return mock_autopilot_factory.start(f"the {MARK} mark", _mark_options(request))
