"""Per-flight outputs: a CSV of every control step (formatted and written off the control step by
a writer thread, flushed at least every 0.5 s), the compact in-memory record of the flight and
the summary JSON. Owns the summary's figures (DESIGN.md section 9)."""

from __future__ import annotations

import csv
import functools
import inspect
import io
import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from mavio.tlog import FILE_BUFFER, BackgroundWriter
from offboard import metrics
from quadmodel import state as S
from quadmodel.frames import wrap_pi

FloatArray = NDArray[np.float64]
TRACK_PHASE = "track"  #: the phase the summary's tracking figures are on
PLOT_ROWS = 50_000  #: rows of the full record kept; longer flights keep every k-th row
CHUNK_ROWS = 4096  #: rows a record column allocates at a time
SUMMARY_BLOCK = 65_536  #: rows tracking_summary takes at a time
SS_TAIL = inspect.signature(metrics.ss_error).parameters["tail"].default  #: its share of rows

COLUMNS = (["t_s", "phase"] + [f"x_{n}" for n in S.STATE_NAMES]
           + [f"ref_{n}" for n in S.STATE_NAMES] + [f"u{i}" for i in range(1, 5)]
           + ["sp_q_w", "sp_q_x", "sp_q_y", "sp_q_z", "sp_rate_x", "sp_rate_y", "sp_rate_z",
              "sp_thrust", "saturated", "latency_us"])
_WIDTH = 1 + 12 + 12 + 4  # a full row: t, x, x_ref, u
_TRACKED = list(S.TRACKED)
_ROW = "{:.4f},{}," + ",".join(["{:.6g}"] * 35) + ",{:.5f},{},{:.1f}\r\n"  # csv.writer's bytes

#: one control step: t, phase, x, x_ref, u, sp quaternion, sp rates, sp thrust, saturated, latency
Row = tuple[float, str, Sequence[float], Sequence[float], Sequence[float], Sequence[float],
            Sequence[float], float, bool, float]


def _floats(v: Any) -> Sequence[float]:
    """An immutable copy of a sequence of floats (a tuple passes as it is)."""
    if type(v) is tuple:
        return v
    if type(v) is np.ndarray:
        return v.tolist()  # type: ignore[no-any-return]
    return tuple(v)


@functools.lru_cache(maxsize=64)
def _phase_field(phase: str) -> str:
    """The phase as csv.writer writes it inside a row (quoted if it needs to be)."""
    buf = io.StringIO()
    csv.writer(buf).writerow(["", phase])
    return buf.getvalue()[1:-2]


def _write_rows(file: IO[str], rows: list[Row]) -> None:
    file.write("".join([_ROW.format(r[0], _phase_field(r[1]), *r[2], *r[3], *r[4], *r[5],
                                    *r[6], r[7], int(r[8]), r[9]) for r in rows]))


class Column:
    """A growing column of rows of `width` values, in fixed chunks of CHUNK_ROWS rows.

    Each chunk is allocated once (its pages become resident as they are filled), so growing
    never copies nor leaves freed blocks behind. len(), [i] and iteration as a sequence of
    values (width 1); np.array(column) gives a copy, shape (n,) or (n, width).
    """

    def __init__(self, width: int = 1, dtype: Any = np.float64) -> None:
        self.width, self.dtype = width, np.dtype(dtype)
        self._chunks: list[np.ndarray] = []
        self._n = 0

    def extend(self, values: np.ndarray) -> None:
        done, m = 0, len(values)
        while done < m:
            at = self._n % CHUNK_ROWS
            if at == 0:
                shape = (CHUNK_ROWS,) if self.width == 1 else (CHUNK_ROWS, self.width)
                self._chunks.append(np.empty(shape, self.dtype))
            k = min(m - done, CHUNK_ROWS - at)
            self._chunks[-1][at:at + k] = values[done:done + k]
            done += k
            self._n += k

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int | slice) -> Any:
        if isinstance(i, slice):
            return self.__array__()[i].tolist()
        if i < 0:
            i += self._n
        if not 0 <= i < self._n:
            raise IndexError("column index out of range")
        return self._chunks[i // CHUNK_ROWS][i % CHUNK_ROWS].item()

    def __iter__(self) -> Any:
        return iter(self.__array__().tolist())

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        n, chunks = self._n, list(self._chunks)  # n first: its rows are written (a writer)
        shape = (0,) if self.width == 1 else (0, self.width)
        out = np.concatenate(chunks)[:n] if chunks else np.empty(shape, self.dtype)
        return out if dtype is None else out.astype(dtype, copy=False)

    def nbytes(self) -> int:
        return self._n * self.width * self.dtype.itemsize

    def every_other(self) -> Column:
        """A column of rows 0, 2, 4, ...; built (and this one emptied) a chunk at a time."""
        out, offset = Column(self.width, self.dtype), 0
        while self._chunks:
            chunk = self._chunks.pop(0)[:self._n - offset]
            out.extend(chunk[offset % 2::2])
            offset += len(chunk)
        self._n = 0
        return out


class FlightRecord:
    """The flight kept in memory for the summary and the plots, in float64 columns.

    Every row: t_s, latency_us (8 bytes each) and a phase code (1 byte). Every track-phase row:
    the tracked states (x, y, z, psi) of x and x_ref (64 bytes) -- all the summary needs, at
    full rate. The full rows (t, x, x_ref, u: 232 bytes) of at most PLOT_ROWS rows: a flight
    longer than that keeps every k-th row only (k doubles each time the limit is reached), which
    is plenty for a plot. About 81 bytes a row in a long flight, plus at most 11.7 MB.
    """

    def __init__(self) -> None:
        self.t_s = Column()
        self.latency_us = Column()
        self.phase_code = Column(dtype=np.uint8)
        self.phases: list[str] = []  #: code -> phase name
        self.track = Column(8)  #: per track row: x[TRACKED], x_ref[TRACKED]
        self.full = Column(_WIDTH)  #: per kept row: t, x, x_ref, u
        self.full_phase = Column(dtype=np.uint8)
        self.stride = 1  #: the full rows are those whose index is a multiple of this
        self._codes: dict[str, int] = {}

    @property
    def phase(self) -> list[str]:
        return [self.phases[c] for c in self.phase_code]

    def _code(self, phase: str) -> int:
        code = self._codes.get(phase)
        if code is None:
            code = self._codes[phase] = len(self.phases)
            self.phases.append(phase)
        return code

    def extend(self, rows: list[Row]) -> None:
        n0, m = len(self.t_s), len(rows)
        t = np.array([r[0] for r in rows], dtype=np.float64)
        codes = np.array([self._code(r[1]) for r in rows], dtype=np.uint8)
        x = np.array([r[2] for r in rows], dtype=np.float64).reshape(m, 12)
        x_ref = np.array([r[3] for r in rows], dtype=np.float64).reshape(m, 12)
        self.t_s.extend(t)
        self.latency_us.extend(np.array([r[9] for r in rows], dtype=np.float64))
        self.phase_code.extend(codes)
        track = codes == self._code(TRACK_PHASE)
        if track.any():
            self.track.extend(np.hstack([x[track][:, _TRACKED], x_ref[track][:, _TRACKED]]))
        keep = np.arange(n0, n0 + m) % self.stride == 0
        if keep.any():
            u = np.array([r[4] for r in rows], dtype=np.float64).reshape(m, 4)
            self.full.extend(np.column_stack([t, x, x_ref, u])[keep])
            self.full_phase.extend(codes[keep])
        while len(self.full_phase) > PLOT_ROWS:
            self._decimate()

    def _decimate(self) -> None:
        """Keep every other full row: those whose index is a multiple of twice the stride."""
        self.full, self.full_phase = self.full.every_other(), self.full_phase.every_other()
        self.stride *= 2

    def arrays(self, phase: str | None) -> tuple[FloatArray, FloatArray, FloatArray,
                                                 FloatArray]:
        """(t, x, x_ref, u) of one phase, or of all rows if None (copies)."""
        if self.stride > 1 and phase == TRACK_PHASE:  # every row, the summary's columns only
            t = np.array(self.t_s)[np.array(self.phase_code) == self._code(phase)]
            tracked = np.array(self.track)
            return t, tracked[:, :4], tracked[:, 4:], np.broadcast_to(np.nan, (len(t), 4))
        full = np.array(self.full)
        if phase is not None:
            full = full[np.array(self.full_phase) == self._code(phase)]
        if not len(full):
            return np.zeros(0), np.zeros((0, 12)), np.zeros((0, 12)), np.zeros((0, 4))
        return (full[:, 0].copy(), full[:, 1:13].copy(), full[:, 13:25].copy(),
                full[:, 25:29].copy())

    def nbytes(self) -> int:
        """Bytes of the values held (the last chunk of each column is filled as it grows)."""
        return sum(c.nbytes() for c in (self.t_s, self.latency_us, self.phase_code,
                                         self.track, self.full, self.full_phase))


class FlightLog:
    """The CSV (written in the background) plus the in-memory record.

    add() only queues the row (O(1 us)); a writer thread formats and writes the CSV at least
    every 0.5 s and fills the record; close() writes the rest and raises LogWriteError if
    writing the CSV failed. Reading `record` or `arrays()` first takes in the queued rows.
    """

    def __init__(self, directory: Path | None) -> None:
        self.directory = directory
        self._record = FlightRecord()
        file: IO[str] | None = None
        path = Path("flight.csv")
        if directory is not None:
            directory.mkdir(parents=True, exist_ok=True)
            path = directory / "flight.csv"
            file = open(path, "w", newline="", encoding="utf-8",  # noqa: SIM115 (writer closes)
                        buffering=FILE_BUFFER)
            csv.writer(file).writerow(COLUMNS)
        self._bg: BackgroundWriter[Row] = BackgroundWriter(path, file, _write_rows,
                                                           self._record.extend)

    def add(self, t_s: float, phase: str, x: Iterable[float], x_ref: Iterable[float],
            u: Iterable[float], sp: Any, saturated: bool, latency_us: float) -> None:
        """Queue one control step; x, x_ref, u (12, 12, 4) and sp's .q_ned_frd (4),
        .rates_frd_rad_s (3) any sequences of floats, copied now."""
        self._bg.put((t_s, phase, _floats(x), _floats(x_ref), _floats(u), _floats(sp.q_ned_frd),
                      _floats(sp.rates_frd_rad_s), sp.thrust_norm, saturated, latency_us))

    @property
    def record(self) -> FlightRecord:
        self._bg.sync()
        return self._record

    def close(self) -> None:
        self._bg.close()

    def arrays(self, phase: str | None = None) -> tuple[FloatArray, FloatArray, FloatArray,
                                                        FloatArray]:
        """(t, x, x_ref, u) of one phase (all rows if None), float64 copies.

        Exactly the rows added, up to PLOT_ROWS rows. A longer flight gives every k-th row
        (FlightRecord), except arrays(TRACK_PHASE): every track row, but x and x_ref only as
        their tracked columns (x, y, z, psi; shape (n, 4)) and u NaN (read-only) -- what
        tracking_summary needs, without 12-column copies of an hour's flight.
        """
        self._bg.sync()
        with self._bg.lock:
            return self._record.arrays(phase)


def tracking_summary(t: FloatArray, x: FloatArray, x_ref: FloatArray,
                     skip_s: float = 5.0) -> dict[str, Any]:
    """rmse_m (3-D position RMSE after the first skip_s of tracking), max_error_m, ss_error.

    x and x_ref: all 12 states, or only the tracked ones (x, y, z, psi; a long flight's
    FlightLog.arrays(TRACK_PHASE)). Computed in blocks of SUMMARY_BLOCK rows and the steady
    state on its tail only: the same figures as on whole arrays, in a fraction of the memory.
    """
    if len(t) < 2:
        return {"rmse_m": None, "max_error_m": None,
                "ss_error": {a: None for a in metrics.AXES}}
    keep = t >= t[0] + skip_s
    if keep.sum() < 2:
        keep = np.ones_like(t, dtype=bool)
    err3 = np.concatenate([  # row by row: the same norms as on the whole (k, 3) difference
        np.linalg.norm(x[i:i + SUMMARY_BLOCK][keep[i:i + SUMMARY_BLOCK], 0:3]
                       - x_ref[i:i + SUMMARY_BLOCK][keep[i:i + SUMMARY_BLOCK], 0:3], axis=1)
        for i in range(0, len(t), SUMMARY_BLOCK)])
    n = max(1, int(round(len(x) * SS_TAIL)))  # metrics.ss_error's tail of the errors
    if x.shape[1] == len(S.TRACKED):  # as metrics.tracking_errors on the 12 states (its
        cols = list(range(len(S.TRACKED)))  # indexing: its memory order, so the same sums)
        errors = x[-n:][:, cols] - x_ref[-n:][:, cols]
        errors[:, 3] = wrap_pi(errors[:, 3])
    else:
        errors = metrics.tracking_errors(x[-n:], x_ref[-n:])
    return {
        "rmse_m": float(np.sqrt(np.mean(err3**2))),
        "max_error_m": float(err3.max()),
        "ss_error": metrics.ss_error(errors, tail=1.0),
    }


def latency_summary(latency_us: Iterable[float], rate_hz: float, missed: int,
                    stale_skipped: int = 0) -> dict[str, Any]:
    lat = np.array(latency_us, dtype=np.float64)  # a copy: the record keeps growing
    lat = lat[np.isfinite(lat)]
    return {"rate_hz": rate_hz,
            "latency_us_p50": float(np.percentile(lat, 50)) if lat.size else None,
            "latency_us_p99": float(np.percentile(lat, 99)) if lat.size else None,
            "missed": int(missed), "stale_skipped": int(stale_skipped)}


def write_summary(path: Path, summary: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=2) + "\n", "utf-8")
