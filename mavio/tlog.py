"""Log files written off the caller's path: `BackgroundWriter` (items queued in O(1), written and
flushed by a writer thread at least every WRITE_PERIOD_S) and `TlogWriter`, telemetry logs in
pymavlink's .tlog format: each frame prefixed by a big-endian uint64 of microseconds since the
Unix epoch. mavlogdump, MAVExplorer and QGroundControl read it. A log is never merged into or
overwritten: `open_new` refuses a file that exists, and `prepare_log_dir` a --log folder that
holds a run's logs (LogDirError, bad input)."""

from __future__ import annotations

import atexit
import errno
import struct
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import IO, Any, Generic, TypeVar

WRITE_PERIOD_S = 0.5  #: written and flushed at least this often: a kill loses about this much
CHUNK = 64  #: items taken at a time
SLICE_S = 1e-3  #: work between two yields of the GIL to the caller's thread
WAKE_ITEMS = 4096  #: this many queued wakes the writer before its period (bounds the queue)
FILE_BUFFER = 1 << 20  #: bytes: a write into the buffer keeps the GIL (an OS write hands it
#: to the caller's thread, and a busy caller keeps it for a whole switch interval, 5 ms)
YIELD_S = 1e-4  #: a real sleep: sleep(0) does not reliably hand the GIL over

T = TypeVar("T")
_TLOG_STAMP = struct.Struct(">Q").pack


class LogWriteError(OSError):
    """Writing a log file failed in the background; raised by close(), naming the file."""


class BackgroundWriter(Generic[T]):
    """A queue of items handed to a writer thread, which writes them to `file` in order.

    put() is a deque append (thread-safe, no lock). Every `period_s`, when WAKE_ITEMS are
    queued and at close, the thread takes the queued items in chunks, passes each chunk to
    `absorb` (an in-memory copy; under `lock`, so readers can `sync()`), then to
    `write(file, chunk)`, yielding the GIL every SLICE_S; then it flushes the file.
    The first exception of absorb/write/flush/close is kept, stops further writing (items are
    still absorbed) and is raised by close() as LogWriteError naming the file.
    """

    def __init__(self, path: Path, file: IO[Any] | None,
                 write: Callable[[IO[Any], list[T]], None] | None = None,
                 absorb: Callable[[list[T]], None] | None = None,
                 period_s: float = WRITE_PERIOD_S) -> None:
        self.path = path
        self.error: BaseException | None = None
        self.lock = threading.Lock()  #: held while absorbing
        self._file = file
        self._write = write if file is not None else None
        self._absorb = absorb
        self._period_s = period_s
        self._items: deque[T] = deque()
        self._held: list[T] = []  # absorbed by sync(), not yet written
        self._wake = threading.Event()
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._closed = False

    def put(self, item: T) -> None:
        q = self._items
        q.append(item)
        if len(q) == WAKE_ITEMS:
            self._wake.set()
        if self._thread is None and not self._closed:
            self._start()

    def _start(self) -> None:
        with self.lock:
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, daemon=True,
                                                name=f"log writer {self.path.name}")
                _OPEN.add(self)
                self._thread.start()

    def sync(self) -> None:
        """Absorb everything queued now (for a reader of the in-memory copy)."""
        with self.lock:
            self._held.extend(self._take(len(self._items)))

    def _take(self, n: int) -> list[T]:
        """(lock held) Pop and absorb up to n items; return those still to be written."""
        q = self._items
        items = [q.popleft() for _ in range(min(n, len(q)))]
        if items and self._absorb is not None:
            self._guard(self._absorb, items)
        return items if self._write is not None and self.error is None else []

    def _run(self) -> None:
        try:
            while True:
                self._wake.wait(self._period_s)
                self._wake.clear()
                if self._stopping:
                    break
                self._cycle(yielding=True)
            self._cycle(yielding=False)
        except BaseException as exc:  # kept for close(), as the writes' own errors
            self.error = self.error or exc

    def _cycle(self, yielding: bool) -> None:
        """Write what is queued at the start of the cycle (in chunks), then flush."""
        left = len(self._items)
        slice_end = time.perf_counter() + SLICE_S
        while True:
            with self.lock:
                items = self._held + self._take(CHUNK)
                self._held = []
            left -= CHUNK
            if items and self._write is not None and self.error is None:
                self._guard(self._write, self._file, items)
            if left <= 0:
                break
            if yielding and time.perf_counter() > slice_end:
                time.sleep(YIELD_S)
                slice_end = time.perf_counter() + SLICE_S
        if self._file is not None and self.error is None:
            self._guard(self._file.flush)

    def _guard(self, fn: Callable[..., Any], *args: Any) -> None:
        try:
            fn(*args)
        except Exception as exc:  # disk full, file gone: kept for close()
            if self.error is None:
                self.error = exc

    def close(self) -> None:
        """Write everything queued, flush, close the file and join; raise the writer's error."""
        if self._closed:
            return
        self._closed = True
        with self.lock:
            thread = self._thread
        if thread is not None:
            self._stopping = True
            self._wake.set()
            thread.join()
        else:
            self._cycle(yielding=False)
        _OPEN.discard(self)
        if self._file is not None:
            self._guard(self._file.close)
            self._file = None
        if self.error is not None:
            raise LogWriteError(f"writing {self.path} failed: {self.error}") from self.error


_OPEN: set[BackgroundWriter[Any]] = set()


@atexit.register
def _close_open_writers() -> None:
    """An interpreter that exits without close() still writes its logs to the end."""
    for w in list(_OPEN):
        try:
            w.close()
        except LogWriteError as exc:
            print(f"log: {exc}", file=sys.stderr)


def _write_frames(file: IO[bytes], items: list[tuple[float, bytes]]) -> None:
    file.write(b"".join([_TLOG_STAMP(int(t * 1e6)) + f for t, f in items]))


class LogDirError(ValueError):
    """A log folder cannot be used (bad input: exit 2); the message names the folder and, when
    one is there already, the file."""


def open_new(path: Path, mode: str = "wb", **kwargs: Any) -> IO[Any]:
    """Create the log file ``path`` for writing; one that exists is never appended to or
    overwritten (FileExistsError naming it). A device (/dev/null, /dev/full) is opened as is."""
    try:
        return open(path, mode.replace("w", "x"), **kwargs)  # noqa: SIM115 (the caller closes)
    except FileExistsError:
        if path.is_file() or path.is_dir():
            raise FileExistsError(errno.EEXIST, "a log is there already; logs are never merged "
                                  "or overwritten", str(path)) from None
    return open(path, mode, **kwargs)  # noqa: SIM115


def prepare_log_dir(path: Path, outputs: Iterable[str] = ()) -> None:
    """Make the log folder ``path`` (and its parents) and check that a file can be created in
    it; refuse one that holds any of ``outputs`` already (a run's logs are never merged into
    another's). Raises LogDirError."""
    if path.exists() and not path.is_dir():
        raise LogDirError(f"{path} is a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise LogDirError(f"cannot write in the folder {path} ({exc.strerror})") from None
    for name in outputs:
        if (path / name).exists():
            raise LogDirError(f"the folder {path} already holds a run's logs ({path / name}); "
                              "give a new folder: logs are never merged or overwritten")


class TlogWriter:
    """Write raw MAVLink frames to a new .tlog (an existing one is refused, FileExistsError);
    write() queues, a writer thread writes and flushes at least every WRITE_PERIOD_S, close()
    writes the rest (and raises LogWriteError if writing failed)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        file = open_new(self.path, "wb", buffering=FILE_BUFFER)
        self._bg: BackgroundWriter[tuple[float, bytes]] | None = BackgroundWriter(
            self.path, file, _write_frames)

    def write(self, frame: bytes, t_unix_s: float | None = None) -> None:
        """Queue one frame, stamped now (or at t_unix_s)."""
        if self._bg is not None:
            self._bg.put((time.time() if t_unix_s is None else t_unix_s, bytes(frame)))

    def close(self) -> None:
        bg, self._bg = self._bg, None
        if bg is not None:
            bg.close()
