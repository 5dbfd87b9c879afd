"""Benchmark of memory over a long flight: the resident memory of the app and of its embedded mock.

The app flies the helix (no climb, so that an hour stays inside the geofence) for an hour of
simulated time against the embedded mock, at --speed 40 (about 90 s of wall time). Every second
the bench reads VmRSS from /proc/PID/status of the app and of the mock (the app's child). It
prints, for each, the RSS at start, when tracking begins, at its peak and at the end, and the
growth over the tracking against the 50 MB target; beside them the floor: the RSS of a bare
interpreter that imports what the app imports. It then checks that the logs are whole: the CSV's
rows against the summary's setpoints and the duration x rate, and each .tlog readable with
pymavlink's mavutil and framed to its last byte. A flight that fails or misses cycles is
reported as measured, not retried. Last, in this process: the memory the app's record holds for
the same tracking at a true --rate (duration x rate rows, whatever speed the mock reached) and
the transient of its summary, measured with tracemalloc.

Run: ``python bench/bench_memory.py [--duration S] [--speed N] [--rate HZ] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

from pymavlink import mavutil

TARGET_GROWTH_MB = 50.0
ROOT = Path(__file__).resolve().parents[1]
FLOOR_IMPORTS = ("import numpy, scipy, control, pymavlink.mavutil, "
                 "pymavlink.dialects.v20.common, offboard.cli, offboard.app")


def rss_kb(pid: int) -> int | None:
    """VmRSS of a live process, in kB (None once it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return None


def children(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry))
    return out


def last_phase(csv_path: Path) -> str | None:
    """The phase column of the CSV's last complete row (reading only its tail)."""
    try:
        with open(csv_path, "rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - 4096))
            lines = f.read().split(b"\r\n")
    except OSError:
        return None
    rows = [ln.split(b",") for ln in lines[:-1] if ln.count(b",") > 2]
    return rows[-1][1].decode() if rows else None


def floor_kb() -> int:
    """RSS of a bare interpreter after the app's imports."""
    code = (f"{FLOOR_IMPORTS}; from pathlib import Path; "
            "print([ln for ln in Path('/proc/self/status').read_text().splitlines() "
            "if ln.startswith('VmRSS:')][0].split()[1])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True)
    return int(out.stdout.strip())


def tlog_check(path: Path) -> dict[str, Any]:
    """Frames read by mavutil, and whether the stamp+frame framing ends on the file's last byte."""
    data = path.read_bytes()
    off = frames = 0
    while off + 8 + 2 <= len(data):
        magic, n = data[off + 8], data[off + 9]
        if magic == 0xFD:
            size = 12 + n + (13 if data[off + 10] & 1 else 0)
        elif magic == 0xFE:
            size = 8 + n
        else:
            break
        if off + 8 + size > len(data):
            break
        off, frames = off + 8 + size, frames + 1
    mlog = mavutil.mavlink_connection(str(path), dialect="common")
    read, first, last = 0, None, None
    try:
        while (m := mlog.recv_match()) is not None:
            read += 1
            first = m._timestamp if first is None else first
            last = m._timestamp
    finally:
        mlog.close()
    return {"bytes": len(data), "framed_to_end": off == len(data), "frames": frames,
            "mavutil_messages": read, "span_s": (last - first) if read else 0.0}


def csv_check(path: Path) -> dict[str, Any]:
    """Rows, whether the file ends on a whole row, and the track phase's rows and span."""
    rows = track = 0
    first = last = 0.0
    whole = True
    with open(path, "rb") as f:
        next(f, None)
        for line in f:
            whole = line.endswith(b"\r\n")
            rows += 1
            t, phase = line.split(b",", 2)[:2]
            if phase == b"track":
                last = float(t)
                first = last if track == 0 else first
                track += 1
    return {"rows": rows, "whole": whole, "track_rows": track, "track_span_s": last - first}


def record_of(duration_s: float, rate_hz: float) -> tuple[int, int]:
    """(bytes held, bytes of the summary's transient) of the app's in-memory record of a
    tracking of duration_s at rate_hz, every row added (FlightLog with no files), measured with
    tracemalloc: what the app holds for that flight however fast the mock ran."""
    from types import SimpleNamespace

    from offboard.flightlog import FlightLog, latency_summary
    x = tuple(0.1 * i for i in range(12))
    sp = SimpleNamespace(q_ned_frd=(1.0, 0.0, 0.0, 0.0), rates_frd_rad_s=(0.0, 0.0, 0.0),
                         thrust_norm=0.5)
    tracemalloc.start()
    try:
        log = FlightLog(None)
        for i in range(int(duration_s * rate_hz)):
            log.add(i / rate_hz, "track", x, x, x[:4], sp, False, 50.0)
        log.close()
        held = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        log.tracking_summary()
        latency_summary(log.record.latency_us, rate_hz, 0)
        transient = tracemalloc.get_traced_memory()[1] - held
    finally:
        tracemalloc.stop()
    return held, transient


def mb(kb: float | None) -> str:
    return "n/a" if kb is None else f"{kb / 1024:7.1f} MB"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=3600.0, help="s of tracking (3600)")
    p.add_argument("--speed", type=float, default=40.0, help="the mock's speed (40)")
    p.add_argument("--rate", type=float, default=100.0, help="control rate, Hz (100)")
    p.add_argument("--traj", default="helix")
    p.add_argument("--out", type=Path, default=None, help="output folder (a temporary one)")
    args = p.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_memory_"))
    out.mkdir(parents=True, exist_ok=True)
    log_dir, summary_path = out / "log", out / "summary.json"
    cmd = [sys.executable, "-m", "offboard", "--traj", args.traj, "--duration",
           f"{args.duration:g}", "--speed", f"{args.speed:g}", "--rate", f"{args.rate:g}",
           "--no-plot", "--log", str(log_dir), "--summary", str(summary_path), "--seed", "0"]
    if args.traj == "helix":
        cmd += ["--climb-rate", "0"]  # an hour's climb would leave the geofence
    print("flight:", " ".join(cmd[1:]))
    floor = floor_kb()
    limit_s = max(args.duration / args.speed * 3, args.duration / 4) + 180.0  # a slow mock too
    samples: dict[str, list[tuple[float, int]]] = {"app": [], "mock": []}
    track_at: dict[str, int | None] = {"app": None, "mock": None}
    track_end: dict[str, int | None] = {"app": None, "mock": None}  # last sample in tracking
    t0 = time.monotonic()
    with open(out / "app.out", "wb") as app_out:
        app = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=app_out, stderr=app_out,
                               cwd=ROOT)
        mock: int | None = None
        try:
            while True:
                if mock is None:
                    mock = next(iter(children(app.pid)), None)
                tracking = last_phase(log_dir / "flight.csv") == "track"
                for name, pid in (("app", app.pid), ("mock", mock)):
                    kb = rss_kb(pid) if pid is not None else None
                    if kb is not None:
                        samples[name].append((time.monotonic() - t0, kb))
                        if tracking:
                            track_end[name] = len(samples[name]) - 1
                            if track_at[name] is None:
                                track_at[name] = track_end[name]
                try:
                    app.wait(timeout=1.0)
                    break
                except subprocess.TimeoutExpired:
                    if time.monotonic() - t0 > limit_s:
                        print(f"bench: the flight took over {limit_s:.0f} s; stopped")
                        app.kill()
                        app.wait()
                        break
        finally:
            if app.poll() is None:
                app.kill()
                app.wait()
    wall_s = time.monotonic() - t0
    print(f"exit code {app.returncode}, {wall_s:.0f} s of wall time, {len(samples['app'])} samples;"
          f" outputs in {out}")
    print(f"floor (a bare python after {FLOOR_IMPORTS.removeprefix('import ')}): {mb(floor)}")
    print(f"{'':5} {'start':>10} {'tracking':>10} {'track end':>10} {'peak':>10} {'end':>10} "
          f"{'growth':>10}  (tracking -> peak, with the landing and the summary; "
          f"target < {TARGET_GROWTH_MB:g} MB)")
    verdict = True
    for name in ("app", "mock"):
        s = samples[name]
        if not s:
            print(f"{name:5} no samples")
            verdict = False
            continue
        i = track_at[name] if track_at[name] is not None else 0
        base = s[i][1]
        peak = max(kb for _, kb in s[i:])
        growth = (peak - base) / 1024
        ok = growth < TARGET_GROWTH_MB
        verdict &= ok
        end = s[track_end[name]][1] if track_end[name] is not None else None
        print(f"{name:5} {mb(s[0][1])} {mb(base)} {mb(end)} {mb(peak)} {mb(s[-1][1])} "
              f"{growth:7.1f} MB  {'ok' if ok else 'OVER'}")
        third = max(1, (len(s) - i) // 3)  # growth per third of the tracking: steady or not
        marks = [s[min(len(s) - 1, i + k * third)][1] for k in range(4)]
        print(f"{'':5} along the tracking: " + " -> ".join(f"{m / 1024:.1f}" for m in marks)
              + " MB")
    (out / "rss_samples.json").write_text(json.dumps(samples))
    summary: dict[str, Any] = {}
    if summary_path.exists():
        summary = json.loads(summary_path.read_text())
        loop = summary.get("loop", {})
        print(f"summary: ok {summary.get('ok')}, reason {summary.get('reason')!r}, tracked "
              f"{summary.get('duration_s', 0):.1f} s, rmse {summary.get('rmse_m')}, setpoints "
              f"{summary.get('setpoints_sent')}, missed {loop.get('missed')}, latency p50/p99 "
              f"{loop.get('latency_us_p50')}/{loop.get('latency_us_p99')} us")
    else:
        print("summary: none written (see app.out)")
        verdict = False
    csv_path = log_dir / "flight.csv"
    rows = 0
    if csv_path.exists():
        c = csv_check(csv_path)
        rows, sent = c["rows"], summary.get("setpoints_sent") or 0
        tracked = summary.get("duration_s") or 0.0
        print(f"flight.csv: {rows} rows, ends on a whole row: {c['whole']}; setpoints sent {sent}"
              f" (the difference: the stream before OFFBOARD); track rows {c['track_rows']} over "
              f"{c['track_span_s']:.3f} s (summary: {tracked:.3f} s), "
              f"{c['track_rows'] / max(tracked, 1e-9):.1f} rows a second of {args.rate:g} Hz "
              f"requested ({args.duration * args.rate:.0f} = duration x rate)")
        verdict &= (c["whole"] and 0.95 * sent <= rows <= sent
                    and abs(c["track_span_s"] - tracked) < 1e-3)
    else:
        print("flight.csv: missing")
        verdict = False
    if rows and samples["app"] and track_at["app"] is not None:
        s = samples["app"]
        per_row = (max(kb for _, kb in s[track_at["app"]:]) - s[track_at["app"]][1]) * 1024 / rows
        print(f"app growth a row: {per_row:.0f} B (the first {50_000} rows are kept whole: "
              f"233 B each, then 49 B; with the summary's transient)")
    held, transient = record_of(args.duration, args.rate)
    mib = 1024.0 * 1024.0  # the unit of the RSS figures above (kB / 1024)
    ok = (held + transient) / mib < TARGET_GROWTH_MB
    verdict &= ok
    print(f"the record of {args.duration:g} s at a true {args.rate:g} Hz "
          f"({int(args.duration * args.rate)} rows, whatever speed the mock reached), in-process "
          f"(tracemalloc): held {held / mib:.1f} MB, the summary's transient "
          f"{transient / mib:.1f} MB, together {(held + transient) / mib:.1f} MB "
          f"({'ok' if ok else 'OVER'}, target < {TARGET_GROWTH_MB:g} MB)")
    for path in [log_dir / "flight.tlog", *sorted((log_dir / "mock").glob("*.tlog"))]:
        if not path.exists():
            print(f"{path.name}: missing")
            verdict = False
            continue
        c = tlog_check(path)
        print(f"{path.name}: {c['bytes'] / 1e6:.1f} MB, {c['frames']} frames, framed to its end: "
              f"{c['framed_to_end']}, mavutil read {c['mavutil_messages']} messages over "
              f"{c['span_s']:.1f} s")
        verdict &= c["framed_to_end"] and c["mavutil_messages"] > 0
    print("verdict:", "PASS" if verdict and app.returncode == 0 else "FAIL")
    return 0 if verdict and app.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
