"""A reference read from a CSV file: header ``t,x,y,z,yaw`` (s, ENU m, rad), one sample a row.

The samples are interpolated by cubic splines (scipy), which give continuous velocity and
acceleration and piecewise-constant jerk; before the first and after the last sample the
reference holds still. Bad files get an error naming the file and the line.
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

HEADER = ("t", "x", "y", "z", "yaw")


class TrajectoryFileError(ValueError):
    """A trajectory file cannot be used; the message names the file and the line."""


@dataclass(frozen=True)
class FileTrajectory:
    """Cubic-spline reference through the samples of a CSV file (t from 0 at the first row)."""

    path: Path
    t_s: np.ndarray = field(repr=False)
    samples: np.ndarray = field(repr=False)  #: (N, 4): x, y, z, yaw
    name: str = "file"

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
        data = []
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
        if len(data) < 4:
            raise TrajectoryFileError(f"{p}: needs at least 4 samples, got {len(data)}")
        arr = np.asarray(data)
        if np.any(np.diff(arr[:, 0]) <= 0):
            bad = int(np.argmax(np.diff(arr[:, 0]) <= 0)) + 3
            raise TrajectoryFileError(f"{p}: line {bad}: t must increase strictly")
        return cls(p, arr[:, 0] - arr[0, 0], arr[:, 1:])

    def __post_init__(self) -> None:
        object.__setattr__(self, "_spline", CubicSpline(self.t_s, self.samples, axis=0,
                                                        bc_type="clamped"))

    def sample(self, t_s: ArrayLike) -> RefSample:
        t = as_time(t_s)
        tc = np.clip(t, 0.0, self.t_s[-1])
        inside = ((t >= 0.0) & (t <= self.t_s[-1]))[..., None]
        spline = self._spline  # type: ignore[attr-defined]
        d = [spline(tc, nu) for nu in range(4)]
        d[1:] = [np.where(inside, di, 0.0) for di in d[1:]]
        pos = stack_xyz(d[0][..., 0], d[0][..., 1], d[0][..., 2])
        vel, acc, jerk = (stack_xyz(di[..., 0], di[..., 1], di[..., 2]) for di in d[1:])
        return RefSample(t, pos, vel, acc, jerk, np.asarray(d[0][..., 3], dtype=float),
                         np.asarray(d[1][..., 3], dtype=float))

    def point(self, t_s: float) -> RefPoint:
        """sample() at one time, on plain floats (converted from it: the spline is scipy's)."""
        return self.sample(check_time(t_s)).point()
