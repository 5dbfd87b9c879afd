"""Telemetry logs in pymavlink's .tlog format: each frame prefixed by a big-endian uint64 of
microseconds since the Unix epoch. mavlogdump, MAVExplorer and QGroundControl read it."""

from __future__ import annotations

import struct
import time
from pathlib import Path
from typing import BinaryIO


FLUSH_PERIOD_S = 0.1  #: a crash loses at most this much of the log


class TlogWriter:
    """Append raw MAVLink frames to a .tlog, flushed at least every FLUSH_PERIOD_S."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO | None = open(self.path, "ab")  # noqa: SIM115 (closed in close())
        self._last_flush = time.monotonic()

    def write(self, frame: bytes, t_unix_s: float | None = None) -> None:
        if self._file is None:
            return
        t = time.time() if t_unix_s is None else t_unix_s
        self._file.write(struct.pack(">Q", int(t * 1e6)) + bytes(frame))
        now = time.monotonic()
        if now - self._last_flush >= FLUSH_PERIOD_S:
            self._file.flush()
            self._last_flush = now

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
