"""Per-flight outputs: a CSV of every control step (flushed as written), the summary JSON and
the plots. Owns the summary's figures (DESIGN.md section 9)."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from offboard import metrics
from quadmodel import state as S

FloatArray = NDArray[np.float64]
_FLUSH_EVERY = 20  # rows: at 100 Hz a crash loses at most 0.2 s

COLUMNS = (["t_s", "phase"] + [f"x_{n}" for n in S.STATE_NAMES]
           + [f"ref_{n}" for n in S.STATE_NAMES] + [f"u{i}" for i in range(1, 5)]
           + ["sp_q_w", "sp_q_x", "sp_q_y", "sp_q_z", "sp_rate_x", "sp_rate_y", "sp_rate_z",
              "sp_thrust", "saturated", "latency_us"])


@dataclass
class FlightRecord:
    """Rows kept in memory for the summary and plots (tracking phase only needs a few MB)."""

    t_s: list[float] = field(default_factory=list)
    phase: list[str] = field(default_factory=list)
    x: list[FloatArray] = field(default_factory=list)
    x_ref: list[FloatArray] = field(default_factory=list)
    u: list[FloatArray] = field(default_factory=list)
    latency_us: list[float] = field(default_factory=list)


class FlightLog:
    """CSV writer plus the in-memory record."""

    def __init__(self, directory: Path | None) -> None:
        self.directory = directory
        self.record = FlightRecord()
        self._file: TextIO | None = None
        self._writer: Any = None
        self._rows = 0
        if directory is not None:
            directory.mkdir(parents=True, exist_ok=True)
            self._file = open(directory / "flight.csv", "w", newline="", encoding="utf-8")  # noqa: SIM115
            self._writer = csv.writer(self._file)
            self._writer.writerow(COLUMNS)

    def add(self, t_s: float, phase: str, x: FloatArray, x_ref: FloatArray, u: FloatArray,
            sp: Any, saturated: bool, latency_us: float) -> None:
        r = self.record
        r.t_s.append(t_s)
        r.phase.append(phase)
        r.x.append(x)
        r.x_ref.append(x_ref)
        r.u.append(u)
        r.latency_us.append(latency_us)
        if self._writer is not None:
            self._writer.writerow([f"{t_s:.4f}", phase, *(f"{v:.6g}" for v in x),
                                   *(f"{v:.6g}" for v in x_ref), *(f"{v:.6g}" for v in u),
                                   *(f"{v:.6g}" for v in sp.q_ned_frd),
                                   *(f"{v:.6g}" for v in sp.rates_frd_rad_s),
                                   f"{sp.thrust_norm:.5f}", int(saturated), f"{latency_us:.1f}"])
            self._rows += 1
            if self._rows % _FLUSH_EVERY == 0:
                self._file.flush()  # type: ignore[union-attr]

    def close(self) -> None:
        if self._file is not None:
            self._file.flush()
            self._file.close()
            self._file = None

    def arrays(self, phase: str | None = None) -> tuple[FloatArray, FloatArray, FloatArray,
                                                        FloatArray]:
        """(t, x, x_ref, u) of one phase (all rows if None)."""
        r = self.record
        idx = [i for i, p in enumerate(r.phase) if phase is None or p == phase]
        if not idx:
            return np.zeros(0), np.zeros((0, 12)), np.zeros((0, 12)), np.zeros((0, 4))
        return (np.asarray(r.t_s)[idx], np.asarray(r.x)[idx], np.asarray(r.x_ref)[idx],
                np.asarray(r.u)[idx])


def tracking_summary(t: FloatArray, x: FloatArray, x_ref: FloatArray,
                     skip_s: float = 5.0) -> dict[str, Any]:
    """rmse_m (3-D position RMSE after the first skip_s of tracking), max_error_m, ss_error."""
    if len(t) < 2:
        return {"rmse_m": None, "max_error_m": None,
                "ss_error": {a: None for a in metrics.AXES}}
    keep = t >= t[0] + skip_s
    if keep.sum() < 2:
        keep = np.ones_like(t, dtype=bool)
    err3 = np.linalg.norm(x[keep, 0:3] - x_ref[keep, 0:3], axis=1)
    return {
        "rmse_m": float(np.sqrt(np.mean(err3**2))),
        "max_error_m": float(err3.max()),
        "ss_error": metrics.ss_error(metrics.tracking_errors(x, x_ref)),
    }


def latency_summary(latency_us: list[float], rate_hz: float, missed: int,
                    stale_skipped: int = 0) -> dict[str, Any]:
    lat = np.asarray([v for v in latency_us if math.isfinite(v)])
    return {"rate_hz": rate_hz,
            "latency_us_p50": float(np.percentile(lat, 50)) if lat.size else None,
            "latency_us_p99": float(np.percentile(lat, 99)) if lat.size else None,
            "missed": int(missed), "stale_skipped": int(stale_skipped)}


def write_summary(path: Path, summary: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=2) + "\n", "utf-8")
