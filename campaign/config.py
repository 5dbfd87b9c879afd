"""A campaign's configuration (TOML) and the seeded sampling of its cases. Pure.

```toml
[campaign]
controllers = ["lqi", "position"]   # from lqi, lqr, position
trajectory = "helix"                # helix, lissajous, hover, line
duration_s = 60.0                   # seconds of tracking per case
n = 1000                            # cases (each flown by every controller)
seed = 1

[dispersion]                        # each: a distribution with bounds, or a fixed number
mass_scale = { dist = "uniform", low = 0.85, high = 1.15 }
hover_thrust_error = { dist = "normal", mean = 0.0, std = 0.05, low = -0.15, high = 0.15 }
turbulence_sigma_m_s = { dist = "loguniform", low = 0.1, high = 1.5 }
link_latency_s = 0.05
```

Case i draws each parameter from a stream of its own, keyed by the parameter's name (stream: the
campaign's seed, the CRC-32 of the name and i, as a numpy SeedSequence's spawn key): a case is
the same whatever engine, chunking or order flies it, and adding or removing a dispersion, here
or in a campaign file, leaves the other parameters' draws as they were. The case's world and
the MAVLink validation's choice draw from streams of their own names.
"""

from __future__ import annotations

import math
import tomllib
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from campaign.inprocess import CONTROLLER_KINDS
from quadmodel.tomlcheck import Kind, check_keys, check_table, is_finite
from quadmodel.tomlcheck import table as toml_table

TRAJECTORIES = ("helix", "lissajous", "hover", "line")
#: dispersed parameter -> (what it is, the range a value must lie in)
DISPERSIONS: dict[str, tuple[str, tuple[float, float]]] = {
    "mass_scale": ("the plant's mass over the vehicle file's", (0.2, 5.0)),
    "inertia_scale": ("the plant's inertia over the file's", (0.2, 5.0)),
    # PX4's limits: MC_YAW_P <= 5 (default 2.8), MC_ROLL_P and MC_PITCH_P <= 12 (6.5)
    "inner_loop_gain_scale": ("PX4's attitude and rate P gains over their defaults",
                              (0.2, 1.78)),
    "motor_time_constant_s": ("the motors' first-order time constant", (0.0, 0.2)),
    "drag_scale": ("the rotor drag over the file's", (0.0, 5.0)),
    "wind_mean_m_s": ("mean wind speed, from a uniformly drawn direction", (0.0, 20.0)),
    "turbulence_sigma_m_s": ("Dryden turbulence sigma (horizontal)", (0.0, 5.0)),
    "estimator_noise_scale": ("the gps estimate's noise and drift, scaled", (0.0, 10.0)),
    "link_latency_s": ("the link's round trip", (0.0, 1.0)),
    "hover_thrust_error": ("relative error of the app's hover thrust", (-0.5, 0.5)),
}
DISTRIBUTIONS = ("uniform", "normal", "loguniform")
#: the streams a campaign draws from besides its parameters': the wind's direction, each case's
#: world (turbulence, estimate noise) and the cases the MAVLink validation picks
STREAMS = ("wind_direction_rad", "world", "validation")


def seed_sequence(seed: int, name: str, i: int) -> np.random.SeedSequence:
    """Stream ``name`` of case i (or of the validation's draw i): the campaign's seed, spawned by
    the CRC-32 of the name and by i. A stream depends on nothing else drawn."""
    return np.random.SeedSequence(seed, spawn_key=(zlib.crc32(name.encode("utf-8")), i))


def stream(seed: int, name: str, i: int) -> np.random.Generator:
    return np.random.default_rng(seed_sequence(seed, name, i))


class CampaignError(ValueError):
    """A bad campaign file; the message names the file and the field."""


@dataclass(frozen=True, slots=True)
class Dispersion:
    """One parameter's distribution: uniform/loguniform on [low, high], or normal(mean, std)
    truncated to [low, high] (drawn by its inverse CDF); ``fixed`` when it is a number."""

    name: str
    dist: str
    low: float
    high: float
    mean: float = 0.0
    std: float = 0.0

    def sample(self, rng: np.random.Generator) -> float:
        if self.dist == "fixed":
            return self.low
        if self.dist == "uniform":
            return float(rng.uniform(self.low, self.high))
        if self.dist == "loguniform":
            return float(math.exp(rng.uniform(math.log(self.low), math.log(self.high))))
        a, b = (self.low - self.mean) / self.std, (self.high - self.mean) / self.std
        return float(stats.truncnorm.ppf(rng.random(), a, b, loc=self.mean, scale=self.std))


@dataclass(frozen=True, slots=True)
class CampaignConfig:
    controllers: tuple[str, ...]
    trajectory: str
    duration_s: float
    n: int
    seed: int
    dispersions: dict[str, Dispersion] = field(default_factory=dict)
    control_rate_hz: float = 100.0
    source: str = ""
    #: cases flown together (one block, one controller, per task): blocks are fixed by the
    #: case index, so every engine, worker count and resume flies the same batches
    chunk: int = 1000

    def case_params(self, i: int) -> dict[str, float]:
        """The parameters of case i (every dispersion; nominal values for the rest)."""
        out = {name: NOMINAL[name] for name in DISPERSIONS}
        for name, d in self.dispersions.items():  # each parameter from a stream of its own
            out[name] = d.sample(stream(self.seed, name, i))
        out["wind_direction_rad"] = float(stream(self.seed, "wind_direction_rad", i).uniform(
            -math.pi, math.pi))
        return out

    def fingerprint(self) -> dict[str, Any]:
        """What a case's results depend on in the config (a rerun may add to DIR only if this
        matches; the code's part is the engine's), as JSON data."""
        return {"controllers": list(self.controllers), "trajectory": self.trajectory,
                "duration_s": self.duration_s, "seed": self.seed, "n": self.n,
                "control_rate_hz": self.control_rate_hz, "chunk": self.chunk,
                "dispersions": {k: [v.dist, v.low, v.high, v.mean, v.std]
                                for k, v in sorted(self.dispersions.items())}}


NOMINAL: dict[str, float] = {
    "mass_scale": 1.0, "inertia_scale": 1.0, "inner_loop_gain_scale": 1.0,
    "motor_time_constant_s": 0.02, "drag_scale": 1.0, "wind_mean_m_s": 0.0,
    "turbulence_sigma_m_s": 0.0, "estimator_noise_scale": 0.0, "link_latency_s": 0.0,
    "hover_thrust_error": 0.0,
}


#: [campaign] keys and their kinds (quadmodel.tomlcheck); controllers: a list of names
CAMPAIGN_KEYS: dict[str, Kind] = {
    "controllers": "any", "trajectory": "string", "duration_s": "number", "n": "integer",
    "seed": "integer", "control_rate_hz": "number", "chunk": "integer"}


def _dispersion(name: str, v: Any, where: str) -> Dispersion:
    lo_ok, hi_ok = DISPERSIONS[name][1]
    if is_finite(v):
        if not lo_ok <= v <= hi_ok:
            raise CampaignError(f"{where} [dispersion] {name} = {v!r} is outside "
                                f"[{lo_ok:g}, {hi_ok:g}]")
        return Dispersion(name, "fixed", float(v), float(v))
    if not isinstance(v, dict):
        raise CampaignError(f"{where} [dispersion] {name}: a number or a table "
                            "{ dist = ..., low = ..., high = ... }")
    if unknown := sorted(set(v) - {"dist", "low", "high", "mean", "std"}):
        raise CampaignError(f"{where} [dispersion] {name}: unknown key(s) {', '.join(unknown)}")
    dist = v.get("dist")
    if dist not in DISTRIBUTIONS:
        raise CampaignError(f"{where} [dispersion] {name}.dist must be one of "
                            f"{', '.join(DISTRIBUTIONS)}, got {dist!r}")
    for key in ("low", "high") + (("mean", "std") if dist == "normal" else ()):
        if not is_finite(v.get(key)):
            raise CampaignError(f"{where} [dispersion] {name}.{key} must be a number, got "
                                f"{v.get(key)!r}")
    low, high = float(v["low"]), float(v["high"])
    if not (lo_ok <= low < high <= hi_ok):
        raise CampaignError(f"{where} [dispersion] {name}: need {lo_ok:g} <= low < high <= "
                            f"{hi_ok:g}, got low {low:g}, high {high:g}")
    if dist == "loguniform" and low <= 0.0:
        raise CampaignError(f"{where} [dispersion] {name}: loguniform needs low > 0")
    mean, std = float(v.get("mean", 0.0)), float(v.get("std", 0.0))
    if dist == "normal" and not (std > 0.0 and low - 3 * std <= mean <= high + 3 * std):
        raise CampaignError(f"{where} [dispersion] {name}: normal needs std > 0 and a mean "
                            "within 3 std of [low, high]")
    return Dispersion(name, dist, low, high, mean, std)


def parse_campaign(data: dict[str, Any], where: str) -> CampaignConfig:
    check_keys(data, ("campaign", "dispersion"), where, CampaignError, noun="table")
    if "campaign" not in data:
        raise CampaignError(f"{where}: needs a [campaign] table")
    c = toml_table(data, "campaign", where, CampaignError)
    check_table(c, CAMPAIGN_KEYS, f"{where} [campaign]", CampaignError)
    ctl = c.get("controllers", ["lqi", "position"])
    if (not isinstance(ctl, list) or not ctl or not all(isinstance(x, str) for x in ctl)
            or len(set(ctl)) != len(ctl) or any(x not in CONTROLLER_KINDS for x in ctl)):
        raise CampaignError(f"{where} [campaign] controllers must be a list of distinct names "
                            f"from {', '.join(CONTROLLER_KINDS)}, got {ctl!r}")
    traj = c.get("trajectory", "helix")
    if traj not in TRAJECTORIES:
        raise CampaignError(f"{where} [campaign] trajectory must be one of "
                            f"{', '.join(TRAJECTORIES)}, got {traj!r}")
    duration = c.get("duration_s", 60.0)
    if not (is_finite(duration) and 0.0 < duration <= 3600.0):
        raise CampaignError(f"{where} [campaign] duration_s must be in (0, 3600], got "
                            f"{duration!r}")
    n, seed = c.get("n", 100), c.get("seed", 0)
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 10_000_000:
        raise CampaignError(f"{where} [campaign] n must be an integer in 1-1e7, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2 ** 63:
        raise CampaignError(f"{where} [campaign] seed must be an integer >= 0, got {seed!r}")
    rate = c.get("control_rate_hz", 100.0)
    if not (is_finite(rate) and 10.0 <= rate <= 500.0):
        raise CampaignError(f"{where} [campaign] control_rate_hz must be in [10, 500], got "
                            f"{rate!r}")
    chunk = c.get("chunk", 1000)
    if isinstance(chunk, bool) or not isinstance(chunk, int) or not 1 <= chunk <= 100_000:
        raise CampaignError(f"{where} [campaign] chunk must be an integer in 1-100000, got "
                            f"{chunk!r}")
    disp = toml_table(data, "dispersion", where, CampaignError)
    check_keys(disp, DISPERSIONS, f"{where} [dispersion]", CampaignError, noun="parameter")
    return CampaignConfig(tuple(ctl), traj, float(duration), n, seed,
                          {k: _dispersion(k, v, where) for k, v in disp.items()}, float(rate),
                          where, chunk)


def load_campaign(path: Path) -> CampaignConfig:
    try:
        data = tomllib.loads(Path(path).read_text("utf-8"))
    except OSError as exc:
        raise CampaignError(f"{path}: cannot read ({exc.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise CampaignError(f"{path}: not valid TOML ({exc})") from None
    return parse_campaign(data, str(path))
