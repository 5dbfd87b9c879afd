"""Log writing off the caller's path: the flight CSV and the .tlogs are written by writer threads,
byte for byte as before, drained by close(), with a writer's error reported naming the file; the
in-memory record gives the same arrays and summary as before in bounded memory; and a kill -9 of
a flight loses at most about a second of either log. Waits are on conditions under timeouts."""

from __future__ import annotations

import csv
import gc
import io
import os
import signal
import struct
import subprocess
import sys
import threading
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil

from mavio import tlog as tlog_mod
from mavio.tlog import LogWriteError, TlogWriter
from offboard import flightlog as fl
from offboard import metrics
from offboard.flightlog import FlightLog, latency_summary, tracking_summary

ROOT = Path(__file__).resolve().parents[1]
PHASES = ("takeoff", "track", "hold")


def wait_for(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Poll cond until it holds, or fail after timeout_s."""
    deadline = time.monotonic() + timeout_s
    idle = threading.Event()
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")
        idle.wait(0.05)


# -- the former formatting and record, as references ----------------------------------------


def reference_csv(rows: list[tuple[Any, ...]]) -> bytes:
    """flight.csv as the synchronous writer wrote it (csv.writer, one row per add())."""
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(fl.COLUMNS)
    for t_s, phase, x, x_ref, u, sp, saturated, latency_us in rows:
        w.writerow([f"{t_s:.4f}", phase, *(f"{v:.6g}" for v in x),
                    *(f"{v:.6g}" for v in x_ref), *(f"{v:.6g}" for v in u),
                    *(f"{v:.6g}" for v in sp.q_ned_frd), *(f"{v:.6g}" for v in sp.rates_frd_rad_s),
                    f"{sp.thrust_norm:.5f}", int(saturated), f"{latency_us:.1f}"])
    return buf.getvalue().encode("utf-8")


def reference_arrays(rows: list[tuple[Any, ...]], phase: str | None) -> tuple[np.ndarray, ...]:
    """FlightLog.arrays as the list-of-rows record computed it."""
    idx = [i for i, r in enumerate(rows) if phase is None or r[1] == phase]
    if not idx:
        return np.zeros(0), np.zeros((0, 12)), np.zeros((0, 12)), np.zeros((0, 4))
    return (np.asarray([r[0] for r in rows])[idx],
            np.asarray([np.asarray(r[2]) for r in rows])[idx],
            np.asarray([np.asarray(r[3]) for r in rows])[idx],
            np.asarray([np.asarray(r[4]) for r in rows])[idx])


def reference_tracking_summary(t: np.ndarray, x: np.ndarray, x_ref: np.ndarray,
                               skip_s: float = 5.0) -> dict[str, Any]:
    """tracking_summary as it was, on whole 12-state arrays (of 2 rows or more)."""
    keep = t >= t[0] + skip_s
    keep = keep if keep.sum() >= 2 else np.ones_like(t, dtype=bool)
    err3 = np.linalg.norm(x[keep, 0:3] - x_ref[keep, 0:3], axis=1)
    return {"rmse_m": float(np.sqrt(np.mean(err3**2))), "max_error_m": float(err3.max()),
            "ss_error": metrics.ss_error(metrics.tracking_errors(x, x_ref))}


def make_rows(n: int, seed: int, phases: list[str] | None = None,
              wild: bool = True) -> list[tuple[Any, ...]]:
    """n control steps in varied containers, wild: with awkward values (tiny, huge, nan, inf,
    -0.0)."""
    rng = np.random.default_rng(seed)
    specials = np.array([np.nan, np.inf, -np.inf, -0.0, 0.0, 1e-300, 123456789.0])
    rows = []
    for i in range(n):
        def vec(k: int) -> np.ndarray:
            v = rng.normal(size=k)
            if wild:
                v *= 10.0 ** rng.integers(-7, 7, size=k)
            if wild and rng.random() < 0.05:
                v[rng.integers(k)] = rng.choice(specials)
            return v
        x, x_ref, u = vec(12), vec(12), vec(4)
        kind = i % 3  # numpy arrays, tuples, lists (the control step's plain floats)
        conv: Callable[[np.ndarray], Any] = ((lambda a: a) if kind == 0 else
                                             (lambda a: tuple(a.tolist())) if kind == 1 else
                                             (lambda a: a.tolist()))
        sp = SimpleNamespace(q_ned_frd=conv(vec(4)), rates_frd_rad_s=conv(vec(3)),
                             thrust_norm=float(rng.random()) if kind else np.float64(rng.random()))
        phase = phases[i] if phases is not None else PHASES[min(2, i * 3 // n)]
        saturated = bool(rng.random() < 0.3) if kind else np.bool_(rng.random() < 0.3)
        latency = float("nan") if i % 97 == 5 else float(rng.uniform(20.0, 400.0))
        rows.append((i * 0.01 + 0.00004, phase, conv(x), conv(x_ref), conv(u), sp, saturated,
                     latency))
    return rows


def fill(log: FlightLog, rows: list[tuple[Any, ...]]) -> None:
    for r in rows:
        log.add(*r)


# -- the CSV ----------------------------------------------------------------------------------


def test_csv_is_byte_identical_to_the_synchronous_writer(tmp_path: Path) -> None:
    rows = make_rows(3000, seed=1)
    rows[10] = (rows[10][0], 'odd, "quoted" phase', *rows[10][2:])  # csv.writer's quoting
    log = FlightLog(tmp_path)
    fill(log, rows)
    log.close()  # drains: well within the writer's period, nothing was written yet
    assert (tmp_path / "flight.csv").read_bytes() == reference_csv(rows)


def test_rows_reach_the_file_without_close_and_off_the_callers_thread(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    writers: set[threading.Thread] = set()
    real = fl._write_rows

    def spy(file: Any, rows: list[Any]) -> None:
        writers.add(threading.current_thread())
        real(file, rows)
    monkeypatch.setattr(fl, "_write_rows", spy)
    rows = make_rows(500, seed=2)
    log = FlightLog(tmp_path)
    try:
        fill(log, rows)
        want = reference_csv(rows)
        wait_for(lambda: (tmp_path / "flight.csv").read_bytes() == want, 5.0,
                 "the writer thread to write and flush the rows")
        assert writers and threading.current_thread() not in writers
    finally:
        log.close()


def test_add_copies_its_arguments(tmp_path: Path) -> None:
    x, u = np.zeros(12), [0.0] * 4
    sp = SimpleNamespace(q_ned_frd=np.array([1.0, 0.0, 0.0, 0.0]), rates_frd_rad_s=[0.0] * 3,
                         thrust_norm=0.5)
    log = FlightLog(tmp_path)
    log.add(0.0, "track", x, x, u, sp, False, 10.0)
    x[:] = 7.0  # the caller reuses its buffers before the row is written
    u[0] = 7.0
    sp.q_ned_frd[:] = 7.0
    log.close()
    row = (tmp_path / "flight.csv").read_text().splitlines()[1].split(",")
    assert "7" not in row


def test_a_csv_writer_error_is_raised_at_close_naming_the_file(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def full(file: Any, rows: list[Any]) -> None:
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(fl, "_write_rows", full)
    rows = make_rows(100, seed=3)
    log = FlightLog(tmp_path)
    fill(log, rows)
    with pytest.raises(LogWriteError, match=r"flight\.csv.*No space left"):
        log.close()
    log.close()  # once
    assert len(log.arrays(None)[0]) == 100  # the record is whole all the same


# -- the .tlog --------------------------------------------------------------------------------


def test_tlog_is_byte_identical_and_stamped_at_the_call(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    gate, written_at = threading.Event(), []
    real = tlog_mod._write_frames

    def held(file: Any, items: list[Any]) -> None:  # the writer is late
        assert gate.wait(10.0)
        written_at.append(time.time())
        real(file, items)
    monkeypatch.setattr(tlog_mod, "_write_frames", held)
    rng = np.random.default_rng(4)
    frames = [bytes(rng.integers(0, 256, size=rng.integers(12, 280), dtype=np.uint8))
              for _ in range(2000)]
    stamps = [1.7e9 + i * 0.0012345 + 1e-7 for i in range(len(frames))]
    w = TlogWriter(tmp_path / "a.tlog")
    for f, t in zip(frames[:-1], stamps[:-1]):
        w.write(bytearray(f), t)  # endpoint.py passes pymavlink's bytearray msgbufs
    before = time.time()
    w.write(frames[-1])
    after = time.time()
    gate.set()
    w.close()
    data = (tmp_path / "a.tlog").read_bytes()
    n = len(data) - len(frames[-1]) - 8
    want = b"".join(struct.pack(">Q", int(t * 1e6)) + f for t, f in zip(stamps, frames))
    assert data[:n] == want[:n] and data[n + 8:] == frames[-1]
    stamp = struct.unpack(">Q", data[n:n + 8])[0] * 1e-6
    assert before - 1e-6 <= stamp <= after < written_at[-1]


def test_tlog_writer_error_is_raised_at_close_naming_the_file() -> None:
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    w = TlogWriter("/dev/full")  # every write: ENOSPC, as on a full disk
    for _ in range(100):
        w.write(b"\xfd" + bytes(40))
    with pytest.raises(LogWriteError, match="/dev/full"):
        w.close()


def test_a_busy_caller_does_not_outrun_the_writer(tmp_path: Path) -> None:
    w = TlogWriter(tmp_path / "a.tlog")
    frame, peak, n = bytes(150), 0, 0
    end = time.monotonic() + 3.0
    try:
        while time.monotonic() < end:  # as a simulation at full speed: it never waits
            sum(i * i for i in range(300))  # a step of work (tens of us)
            w.write(frame)
            n += 1
            assert w._bg is not None
            peak = max(peak, len(w._bg._items))
    finally:
        w.close()
    assert (tmp_path / "a.tlog").stat().st_size == n * 158
    assert peak < 4 * tlog_mod.WAKE_ITEMS, (peak, n)


def test_a_writer_left_open_is_written_at_exit(tmp_path: Path) -> None:
    path = tmp_path / "a.tlog"
    code = ("import sys; from mavio import TlogWriter; w = TlogWriter(sys.argv[1]); "
            "[w.write(bytes([i % 256]) * 10, 1.0) for i in range(1000)]")
    subprocess.run([sys.executable, "-c", code, str(path)], check=True, cwd=ROOT, timeout=60)
    assert path.stat().st_size == 1000 * 18


# -- the record ---------------------------------------------------------------------------------


def assert_arrays_equal(got: tuple[np.ndarray, ...], want: tuple[np.ndarray, ...]) -> None:
    for g, w in zip(got, want):
        assert g.dtype == np.float64 and g.shape == w.shape
        np.testing.assert_array_equal(g, w)


def test_record_arrays_equal_the_former_ones(tmp_path: Path) -> None:
    rows = make_rows(4500, seed=5)  # more than a column's chunk (CHUNK_ROWS)
    log = FlightLog(None)
    fill(log, rows)
    t_s = log.record.t_s  # read live
    assert len(t_s) == 4500 and t_s[7] == rows[7][0] and t_s[-1] == rows[-1][0]
    assert t_s[4090:4100] == [r[0] for r in rows[4090:4100]] == list(t_s)[4090:4100]
    for phase in (None, *PHASES, "land"):
        assert_arrays_equal(log.arrays(phase), reference_arrays(rows, phase))
    log.close()
    assert_arrays_equal(log.arrays("track"), reference_arrays(rows, "track"))


@pytest.mark.parametrize("n", [100, 101, 1000, 4321])
def test_long_flights_keep_every_kth_row_and_the_exact_summary(
        n: int, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(fl, "PLOT_ROWS", 100)
    monkeypatch.setattr(fl, "CHUNK_ROWS", 7)  # every column over many chunks
    monkeypatch.setattr(fl, "SUMMARY_BLOCK", 64)  # and the summary over many blocks
    phases = ["takeoff"] * (n // 10) + ["track"] * (n - n // 5) + ["hold"] * (n // 10)
    rows = make_rows(len(phases), seed=n, phases=phases, wild=False)  # summaries compare with ==
    log = FlightLog(None)
    fill(log, rows)
    log.close()
    t, x, x_ref, u = log.arrays(None)
    k = log.record.stride
    if len(rows) <= 100:
        assert k == 1
    assert len(t) <= 100 and k & (k - 1) == 0 and len(t) == len(range(0, len(rows), k))
    assert_arrays_equal((t, x, x_ref, u), tuple(a[::k] for a in reference_arrays(rows, None)))
    want = reference_arrays(rows, "track")
    tt, xt, xrt, ut = log.arrays("track")  # the kept full rows of the phase
    keep = [i for i in range(0, len(rows), k) if rows[i][1] == "track"]
    assert_arrays_equal((tt, xt, xrt, ut), tuple(a[keep] for a in reference_arrays(rows, None)))
    # the summary is on every track row, exactly
    summary = log.tracking_summary()
    assert summary.pop("duration_s") == float(want[0][-1] - want[0][0])
    assert summary == reference_tracking_summary(*want[:3])
    assert (latency_summary(log.record.latency_us, 100.0, 3)
            == latency_summary([r[7] for r in rows], 100.0, 3))


@pytest.mark.parametrize("n, block", [(2, 1), (3, 64), (500, 7), (1003, 64), (20_000, 65_536),
                                      (200_001, 65_536)])
def test_tracking_summary_in_blocks_is_exactly_the_whole_arrays_one(
        n: int, block: int, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(fl, "SUMMARY_BLOCK", block)
    rng = np.random.default_rng(n)
    t = np.cumsum(rng.uniform(0.005, 0.015, size=n))
    x, x_ref = rng.normal(size=(n, 12)) * 3.0, rng.normal(size=(n, 12)) * 3.0
    want = reference_tracking_summary(t, x, x_ref)
    assert tracking_summary(t, x, x_ref) == want
    tracked = [0, 1, 2, 8]
    assert tracking_summary(t, x[:, tracked], x_ref[:, tracked]) == want


def test_a_summary_of_errors_that_do_not_match_the_times_is_refused() -> None:
    with pytest.raises(ValueError, match="4 rows, the times 5"):
        fl._summary_of_errors(np.arange(5.0), [np.zeros((4, 4))], 0.0)


def test_record_memory_per_row_is_bounded() -> None:
    n = 120_000  # beyond PLOT_ROWS: the full rows are decimated
    x = tuple(float(i) for i in range(12))
    sp = SimpleNamespace(q_ned_frd=(1.0, 0.0, 0.0, 0.0), rates_frd_rad_s=(0.0, 0.0, 0.0),
                         thrust_norm=0.5)
    gc.collect()
    tracemalloc.start()
    try:
        log = FlightLog(None)
        for i in range(n):
            log.add(i * 0.01, "track", x, x, x[:4], sp, False, 50.0)
        log.close()
        gc.collect()
        used = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        summary = log.tracking_summary()
        latency_summary(log.record.latency_us, 100.0, 0)
        summary_peak = tracemalloc.get_traced_memory()[1] - used
    finally:
        tracemalloc.stop()
    assert summary["duration_s"] == pytest.approx((n - 1) * 0.01) and summary["rmse_m"] == 0.0
    # the summary of every row costs a few columns of one value a row, not the rows' copies
    assert summary_peak < n * 40, summary_peak / n
    assert log.record.stride > 1
    # 49 bytes a row (t, latency, phase, 4 tracking errors) and at most PLOT_ROWS full rows
    assert log.record.nbytes() <= n * 49 + fl.PLOT_ROWS * 233
    assert used < n * 49 * 1.15 + fl.PLOT_ROWS * 233 + 1_000_000, used / n


# -- a kill -9 in flight ------------------------------------------------------------------------


def _children(pid: int) -> list[int]:
    """The processes that pid's main thread started (the kernel's list)."""
    return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def _complete_rows(path: Path) -> list[list[str]]:
    text = path.read_bytes().decode("utf-8", "replace")
    lines = text.split("\r\n")[1:-1]  # the header; a line cut by the kill
    return [ln.split(",") for ln in lines]


def _tlog(path: Path) -> tuple[list[float], list[tuple[float, float]]]:
    """Every frame's unix stamp, and (stamp, time_usec s) of each ODOMETRY."""
    stamps, odometry = [], []
    mlog = mavutil.mavlink_connection(str(path), dialect="common")
    try:
        while (m := mlog.recv_match()) is not None:
            stamps.append(m._timestamp)
            if m.get_type() == "ODOMETRY":
                odometry.append((m._timestamp, m.time_usec * 1e-6))
    finally:
        mlog.close()
    return stamps, odometry


@pytest.mark.slow
def test_a_kill_loses_at_most_a_second_of_log(tmp_path: Path) -> None:
    speed, log = 2.0, tmp_path / "log"
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    with open(tmp_path / "stderr.txt", "wb") as err:
        app = subprocess.Popen(
            [sys.executable, "-m", "offboard", "--traj", "hover", "--duration", "60",
             "--speed", f"{speed:g}", "--seed", "0", "--log", str(log), "--no-plot"],
            stdin=subprocess.DEVNULL, stdout=err, stderr=err, env=env, cwd=ROOT)
    mock: list[int] = []
    try:
        csv_path = log / "flight.csv"

        def tracked_s() -> float:
            if app.poll() is not None:
                pytest.fail(f"the app ended: {(tmp_path / 'stderr.txt').read_text()}")
            if not csv_path.exists():
                return 0.0
            t = [float(r[0]) for r in _complete_rows(csv_path) if len(r) > 1 and r[1] == "track"]
            return t[-1] - t[0] if t else 0.0
        wait_for(lambda: tracked_s() >= 3.0 * speed, 120.0, "3 s of tracking in flight.csv")
        mock = _children(app.pid)
        assert mock, "no embedded mock process"
        t_kill = time.time()
        app.send_signal(signal.SIGKILL)
        for pid in mock:
            os.kill(pid, signal.SIGKILL)
        app.wait(10.0)
    finally:
        if app.poll() is None:
            app.kill()
            app.wait(10.0)
        for pid in mock:
            try:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, os.WNOHANG)
            except (ProcessLookupError, ChildProcessError):
                pass
    stamps, odometry = _tlog(log / "flight.tlog")
    assert t_kill - stamps[-1] <= 1.0, t_kill - stamps[-1]
    mock_tlogs = list((log / "mock").glob("*.tlog"))
    assert mock_tlogs, "no mock .tlog"
    mock_stamps, _ = _tlog(mock_tlogs[0])
    assert t_kill - mock_stamps[-1] <= 1.0, t_kill - mock_stamps[-1]
    # the last CSV row's autopilot time, on the wall clock: through the ODOMETRY it came with
    t_last = float(_complete_rows(log / "flight.csv")[-1][0])
    stamp, t_odo = min(odometry, key=lambda o: abs(o[1] - t_last))
    wall_last = stamp + (t_last - t_odo) / speed
    assert t_kill - wall_last <= 1.0, t_kill - wall_last


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full (a full disk)")
def test_a_full_disk_is_reported_with_the_flights_outputs(tmp_path: Path) -> None:
    """The CSV on a full disk: the flight still flies, lands and writes its summary; the failed
    log is named in it and on stderr, and the exit code is 1 (no traceback)."""
    log = tmp_path / "log"
    summary = tmp_path / "s.json"
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    # the program as installed, its CSV opened on /dev/full (every write fails with ENOSPC); a
    # folder holding a flight.csv already is refused, so the disk fills after the check
    full_disk = (
        "import sys, offboard.flightlog as fl\n"
        "real = fl.open_new\n"
        "def full(path, *a, **k):\n"
        "    return open('/dev/full', 'w', newline='', encoding='utf-8', buffering=k.get("
        "'buffering', -1)) if path.name == 'flight.csv' else real(path, *a, **k)\n"
        "fl.open_new = full\n"
        "from offboard.cli import main\n"
        "sys.exit(main(sys.argv[1:]))\n")
    proc = subprocess.run([sys.executable, "-c", full_disk, "--traj", "hover", "--duration", "2",
                           "--speed", "10", "--log", str(log), "--summary", str(summary),
                           "--no-plot"], capture_output=True, text=True, timeout=240, env=env,
                          cwd=ROOT)
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "flight.csv failed" in proc.stderr and "No space left" in proc.stderr
    import json
    s = json.loads(summary.read_text())
    assert s["ok"] and s["landed"]
    assert len(s["log_errors"]) == 1 and "flight.csv" in s["log_errors"][0]
    assert (log / "flight.tlog").stat().st_size > 1000  # the other log is whole
