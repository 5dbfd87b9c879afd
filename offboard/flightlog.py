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

from mavio.tlog import FILE_BUFFER, BackgroundWriter, open_new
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

    def blocks(self) -> list[np.ndarray]:
        """The filled rows, chunk by chunk (views, no copy)."""
        n, chunks = self._n, list(self._chunks)
        return [c[:n - i * CHUNK_ROWS] for i, c in enumerate(chunks)]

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
    its tracking errors on (x, y, z, psi), psi wrapped (32 bytes) -- all the summary needs, at
    full rate. The full rows (t, x, x_ref, u: 232 bytes) of at most PLOT_ROWS rows: a flight
    longer than that keeps every k-th row only (k doubles each time the limit is reached), which
    is plenty for a plot. About 49 bytes a row in a long flight, plus at most 11.7 MB.
    """

    def __init__(self) -> None:
        self.t_s = Column()
        self.latency_us = Column()
        self.phase_code = Column(dtype=np.uint8)
        self.phases: list[str] = []  #: code -> phase name
        self.track_errors = Column(4)  #: per track row: metrics.tracking_errors(x, x_ref)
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
            with np.errstate(invalid="ignore"):  # a non-finite state is logged as it is
                self.track_errors.extend(metrics.tracking_errors(x[track], x_ref[track]))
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
        """(t, x, x_ref, u) of one phase's full rows, or of all of them if None (copies)."""
        full = np.array(self.full)
        if phase is not None:
            full = full[np.array(self.full_phase) == self._code(phase)]
        if not len(full):
            return np.zeros(0), np.zeros((0, 12)), np.zeros((0, 12)), np.zeros((0, 4))
        return (full[:, 0].copy(), full[:, 1:13].copy(), full[:, 13:25].copy(),
                full[:, 25:29].copy())

    def times(self, phase: str) -> FloatArray:
        """t_s of every row of one phase (however long the flight)."""
        code = self._code(phase)
        blocks = list(zip(self.t_s.blocks(), self.phase_code.blocks()))
        out = np.empty(sum(int(np.count_nonzero(pc == code)) for _, pc in blocks))
        at = 0
        for tc, pc in blocks:  # filled in place: one copy of the phase's times, no more
            piece = tc[pc == code]
            out[at:at + len(piece)] = piece
            at += len(piece)
        return out

    def tracking_summary(self, skip_s: float = 5.0) -> dict[str, Any]:
        """tracking_summary() of every track row, from the stored errors a chunk at a time."""
        return _summary_of_errors(self.times(TRACK_PHASE), self.track_errors.blocks(), skip_s)

    def nbytes(self) -> int:
        """Bytes of the values held (the last chunk of each column is filled as it grows)."""
        return sum(c.nbytes() for c in (self.t_s, self.latency_us, self.phase_code,
                                         self.track_errors, self.full, self.full_phase))


class FlightLog:
    """The CSV (written in the background) plus the in-memory record.

    add() only queues the row (O(1 us)); a writer thread formats and writes the CSV at least
    every 0.5 s and fills the record; close() writes the rest and raises LogWriteError if
    writing the CSV failed. Reading `record` or `arrays()` first takes in the queued rows.
    A flight.csv already in ``directory`` is never overwritten (FileExistsError).
    """

    def __init__(self, directory: Path | None) -> None:
        self.directory = directory
        self._record = FlightRecord()
        file: IO[str] | None = None
        path = Path("flight.csv")
        if directory is not None:
            directory.mkdir(parents=True, exist_ok=True)
            path = directory / "flight.csv"
            file = open_new(path, "w", newline="", encoding="utf-8", buffering=FILE_BUFFER)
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
        """(t, x, x_ref, u) of one phase (all rows if None), float64 copies: exactly the rows
        added, up to PLOT_ROWS rows; a longer flight gives every k-th row (FlightRecord)."""
        self._bg.sync()
        with self._bg.lock:
            return self._record.arrays(phase)

    def tracking_summary(self, skip_s: float = 5.0) -> dict[str, Any]:
        """tracking_summary() of every track row (the record's errors, however long the
        flight), with duration_s, the track phase's span."""
        self._bg.sync()
        with self._bg.lock:
            t = self._record.times(TRACK_PHASE)
            return {"duration_s": float(t[-1] - t[0]) if len(t) > 1 else 0.0,
                    **_summary_of_errors(t, self._record.track_errors.blocks(), skip_s)}


def tracking_summary(t: FloatArray, x: FloatArray, x_ref: FloatArray,
                     skip_s: float = 5.0) -> dict[str, Any]:
    """rmse_m (3-D position RMSE after the first skip_s of tracking), max_error_m, ss_error.

    x and x_ref: all 12 states, or only the tracked ones (x, y, z, psi). Computed in blocks of
    SUMMARY_BLOCK rows and the steady state on its tail only: the same figures as on whole
    arrays, in a fraction of the memory.
    """
    tracked = x.shape[1] == len(S.TRACKED)

    def errors(i: int) -> FloatArray:
        xb, rb = x[i:i + SUMMARY_BLOCK], x_ref[i:i + SUMMARY_BLOCK]
        if not tracked:
            return metrics.tracking_errors(xb, rb)
        e = xb - rb  # as metrics.tracking_errors on the 12 states
        e[:, 3] = wrap_pi(e[:, 3])
        return e
    return _summary_of_errors(t, (errors(i) for i in range(0, len(t), SUMMARY_BLOCK)), skip_s)


def _summary_of_errors(t: FloatArray, blocks: Iterable[FloatArray], skip_s: float
                       ) -> dict[str, Any]:
    """tracking_summary's figures from the times and the tracking errors (metrics.
    tracking_errors), given as consecutive blocks of rows."""
    if len(t) < 2:
        return {"rmse_m": None, "max_error_m": None,
                "ss_error": {a: None for a in metrics.AXES}}
    keep = t >= t[0] + skip_s
    if keep.sum() < 2:
        keep = np.ones_like(t, dtype=bool)
    n_rows = len(t)
    n = max(1, int(round(n_rows * SS_TAIL)))  # metrics.ss_error's tail of the errors
    err = np.empty(int(np.count_nonzero(keep)))  # filled in place, block by block
    # column-major, as metrics.tracking_errors gives it: ss_error sums in the same order
    tail = np.empty((n, len(S.TRACKED)), order="F")
    at = done = 0
    for e in blocks:  # row by row: the same norms as on the whole (k, 3) difference
        m = len(e)
        norms = np.linalg.norm(e[keep[at:at + m], 0:3], axis=1)
        err[done:done + len(norms)] = norms
        done += len(norms)
        if at + m > n_rows - n:
            first = max(n_rows - n - at, 0)
            tail[at + first - (n_rows - n):at + m - (n_rows - n)] = e[first:]
        at += m
    if at != n_rows:
        raise ValueError(f"the tracking errors have {at} rows, the times {n_rows}")
    return {
        "rmse_m": float(np.sqrt(np.mean(err**2))),
        "max_error_m": float(err.max()),
        "ss_error": metrics.ss_error(tail, tail=1.0),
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
