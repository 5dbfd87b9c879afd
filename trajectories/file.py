"""A reference read from a CSV file: header ``t,x,y,z,yaw`` (s, ENU m, rad), one sample a row.

The samples are interpolated by not-a-knot cubic splines (scipy), which give continuous
velocity and acceleration and piecewise-constant jerk. The end conditions follow the data: a
clamped spline (zero end velocity) brakes a file that ends in motion within its last sample
interval (tens of m/s^2), a natural one (zero end acceleration) flattens a file that ends in a
turn; not-a-knot (continuous jerk at the second and the last-but-one knot) assumes neither and
reproduces any cubic exactly, end intervals included. The heading is unwrapped first, so a
wrapped yaw column that crosses +-pi is a steady turn, not a jump of 2 pi.

Rest at the ends is the time shaping's, not the spline's: the flight plan's SmoothStart brings
the reference from rest into the file's first sample, and the reference itself comes to rest on
the file's last sample along a SmoothStop over its last ``ramp_s / 2`` seconds (of the file's
clock; the stop lasts ramp_s). Either peaks at (15/8) v / ramp_s along the path at speed v (the
smootherstep clock's s'' = 30 tau^2 (1 - tau)^2 / ramp_s at tau = 1/2), as the built-in
trajectories' start and stop do, so a file that ends in motion is flown to rest however long the
flight runs past its end. Before its start and after its stop the reference holds still. Bad
files get an error naming the file and the line.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike
from scipy.interpolate import CubicSpline

from trajectories.base import RefPoint, RefSample, as_time, check_time, stack_xyz
from trajectories.shaping import SmoothStop, _check_ramp

HEADER = ("t", "x", "y", "z", "yaw")
STOP_RAMP_S = 3.0  #: the smooth stop at the file's end (FlightConfig.ramp_s's default)


class TrajectoryFileError(ValueError):
    """A trajectory file cannot be used; the message names the file and the line."""


@dataclass(frozen=True)
class _Spline:
    """The spline through the samples, still before 0 and after the last sample's time."""

    spline: CubicSpline
    end_s: float
    name: str = "file"

    def sample(self, t_s: ArrayLike) -> RefSample:
        t = as_time(t_s)
        tc = np.clip(t, 0.0, self.end_s)
        inside = ((t >= 0.0) & (t <= self.end_s))[..., None]
        d = [self.spline(tc, nu) for nu in range(4)]
        d[1:] = [np.where(inside, di, 0.0) for di in d[1:]]
        pos = stack_xyz(d[0][..., 0], d[0][..., 1], d[0][..., 2])
        vel, acc, jerk = (stack_xyz(di[..., 0], di[..., 1], di[..., 2]) for di in d[1:])
        return RefSample(t, pos, vel, acc, jerk, np.asarray(d[0][..., 3], dtype=float),
                         np.asarray(d[1][..., 3], dtype=float))

    def point(self, t_s: float) -> RefPoint:
        """sample() at one time, on plain floats (converted from it: the spline is scipy's)."""
        return self.sample(check_time(t_s)).point()


@dataclass(frozen=True)
class FileTrajectory:
    """Cubic-spline reference through the samples of a CSV file (t from 0 at the first row),
    brought to rest on the last sample over its last ``ramp_s / 2`` seconds (module docstring).
    """

    path: Path
    t_s: np.ndarray = field(repr=False)
    samples: np.ndarray = field(repr=False)  #: (N, 4): x, y, z, yaw (continuous, unwrapped)
    name: str = "file"
    t_first_s: float = 0.0  #: the file's own t at its first sample
    lines: tuple[int, ...] = field(default=(), repr=False)  #: each sample's line in the file
    ramp_s: float = STOP_RAMP_S  #: length of the smooth stop at the end (SmoothStop.ramp_s)

    @classmethod
    def load(cls, path: str | Path) -> FileTrajectory:
        p = Path(path)
        try:
            text = p.read_text("utf-8")
        except OSError as exc:
            raise TrajectoryFileError(f"{p}: cannot read trajectory file ({exc.strerror})") from None
        except UnicodeDecodeError:
            raise TrajectoryFileError(f"{p}: not a text (UTF-8) file") from None
        rows = list(csv.reader(text.splitlines()))
        if not rows or tuple(c.strip().lower() for c in rows[0]) != HEADER:
            got = ",".join(rows[0]) if rows else "an empty file"
            raise TrajectoryFileError(f"{p}: line 1 must be the header 't,x,y,z,yaw', got {got!r}")
        data, lines = [], []
        for lineno, row in enumerate(rows[1:], start=2):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != 5:
                raise TrajectoryFileError(f"{p}: line {lineno}: expected 5 values, got {len(row)}")
            try:
                values = [float(c) for c in row]
            except ValueError:
                raise TrajectoryFileError(f"{p}: line {lineno}: not a number in {row!r}") from None
            if not all(math.isfinite(v) for v in values):
                raise TrajectoryFileError(f"{p}: line {lineno}: non-finite value in {row!r}")
            data.append(values)
            lines.append(lineno)
        if len(data) < 4:
            raise TrajectoryFileError(f"{p}: needs at least 4 samples, got {len(data)}")
        arr = np.asarray(data)
        if np.any(np.diff(arr[:, 0]) <= 0):
            bad = lines[int(np.argmax(np.diff(arr[:, 0]) <= 0)) + 1]
            raise TrajectoryFileError(f"{p}: line {bad}: t must increase strictly")
        arr[:, 4] = np.unwrap(arr[:, 4])  # a yaw column wrapped to (-pi, pi] made continuous
        return cls(p, arr[:, 0] - arr[0, 0], arr[:, 1:], t_first_s=float(arr[0, 0]),
                   lines=tuple(lines))

    def __post_init__(self) -> None:
        _check_ramp("FileTrajectory", self.ramp_s)
        end = float(self.t_s[-1])
        spline = CubicSpline(self.t_s, self.samples, axis=0, bc_type="not-a-knot")
        ramp = min(self.ramp_s, 2.0 * end)  # a file shorter than the ramp brakes from its start
        object.__setattr__(self, "_spline", spline)
        object.__setattr__(self, "_ref", SmoothStop(_Spline(spline, end), end - ramp / 2.0, ramp))

    @property
    def spline(self) -> CubicSpline:
        """The interpolant through the samples on the file's clock (no time shaping)."""
        return self._spline  # type: ignore[attr-defined,no-any-return]

    @property
    def duration_s(self) -> float:
        """When the reference is at rest on the last sample (its span + ramp_s / 2)."""
        return float(self._ref.rest_s)  # type: ignore[attr-defined]

    def sample(self, t_s: ArrayLike) -> RefSample:
        """The spline, played on the file's clock until ramp_s / 2 before its last sample,
        then on SmoothStop's slowing clock (chain rule, shaping module) to rest there."""
        return self._ref.sample(t_s)  # type: ignore[attr-defined,no-any-return]

    def point(self, t_s: float) -> RefPoint:
        """sample() at one time, on plain floats."""
        return self._ref.point(t_s)  # type: ignore[attr-defined,no-any-return]

    def describe_time(self, t_s: float) -> str:
        """Time ``t_s`` of this reference as the file's own t and the line of its nearest
        sample, e.g. ``CSV t = 12.30 s, near line 125 of path.csv``."""
        s = self._ref.base_time(t_s)  # type: ignore[attr-defined]
        i = int(np.argmin(np.abs(self.t_s - s)))
        line = self.lines[i] if len(self.lines) == len(self.t_s) else i + 2
        return f"CSV t = {s + self.t_first_s:.2f} s, near line {line} of {self.path}"
