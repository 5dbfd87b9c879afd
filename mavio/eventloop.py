"""The run time a program's loop runs on: the event loop, asyncio's own (the default, nothing to
install) or libuv's through uvloop (the optional extra ``pip install '.[fast]'``), and the
garbage collector's pauses (frozen start-up heap, measured pauses), and the cores a program and
the autopilot it starts run on. docs/performance.md has what each changes. One place, so that
the app and the mock run the same way."""

from __future__ import annotations

import asyncio
import contextlib
import gc
import os
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")
EVENT_LOOPS = ("asyncio", "uvloop")


def loop_factory(name: str) -> Callable[[], asyncio.AbstractEventLoop] | None:
    """The factory of the named loop (None: asyncio's default); ValueError naming the loop if it
    is unknown or not installed."""
    if name == "asyncio":
        return None
    if name == "uvloop":
        try:
            import uvloop
        except ImportError:
            raise ValueError("--event-loop uvloop: uvloop is not installed "
                             "(pip install '.[fast]', or uvloop itself)") from None
        return uvloop.new_event_loop
    raise ValueError(f"--event-loop must be one of {', '.join(EVENT_LOOPS)}, got {name!r}")


def run(main: Coroutine[Any, Any, T], event_loop: str = "asyncio") -> T:
    """asyncio.run(main) on the named loop."""
    try:
        factory = loop_factory(event_loop)
    except ValueError:
        main.close()  # never awaited: no warning about it
        raise
    with asyncio.Runner(loop_factory=factory) as runner:
        return runner.run(main)


@dataclass(frozen=True)
class CpuSplit:
    """The cores of a program and of a process it started: disjoint sets of CPU numbers."""

    app: frozenset[int]
    other: frozenset[int]
    before: frozenset[int]  #: the program's own set before the split

    def as_dict(self) -> dict[str, list[int]]:
        return {"app": sorted(self.app), "mock": sorted(self.other)}

    def undo(self) -> None:
        """Give this program's threads their set from before the split back, once the pair is
        done with (the app's outputs after the flight; a bench's next pair)."""
        _set_threads(self.before)


def _set_threads(cpus: set[int] | frozenset[int]) -> bool:
    """Every thread of this program on ``cpus`` (threads it starts later inherit the set of
    the thread that starts them); False if the OS refused."""
    try:
        tasks = [int(t) for t in os.listdir("/proc/self/task")]
    except (OSError, ValueError):
        return False
    for task in tasks:
        try:
            os.sched_setaffinity(task, cpus)
        except ProcessLookupError:
            continue  # a thread that ended meanwhile
        except OSError:
            return False
    return True


def _current_cpu() -> int | None:
    """The CPU the calling thread last ran on (Linux: field 39 of /proc/thread-self/stat),
    else None."""
    try:
        stat = Path("/proc/thread-self/stat").read_text()
        return int(stat[stat.rindex(")") + 2:].split()[36])
    except (OSError, ValueError, IndexError):
        return None


def split_cpus(pid: int) -> CpuSplit | None:
    """Keep this program and process ``pid`` (an autopilot it started on the same machine) on
    separate cores: this program on the CPU it runs on now, ``pid`` on the others it may use.

    A setpoint sent over loopback wakes the receiver inside the sender's ``sendto``. When the
    scheduler wakes it on the sender's core, it can run there at once, and the send then lasts
    as long as the receiver does: 85-210 us at p50 on 2 cores, against 22-25 us with the two
    processes apart (docs/performance.md). A real autopilot is a board of its own, so this is
    what the field does. Every thread of this program moves (its log writers too). None,
    changing nothing (what was moved is moved back), where the OS has no affinity call, fewer
    than two CPUs are usable or a move is refused."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    try:
        usable = os.sched_getaffinity(0)
    except OSError:
        return None
    if len(usable) < 2:
        return None
    here = _current_cpu()
    app = {here if here in usable else min(usable)}
    other = usable - app
    try:
        os.sched_setaffinity(pid, other)
    except OSError:
        return None
    if not _set_threads(app):
        with contextlib.suppress(OSError):
            os.sched_setaffinity(pid, usable)
        _set_threads(usable)
        return None
    return CpuSplit(frozenset(app), frozenset(other), frozenset(usable))


def freeze_heap() -> int:
    """Move every object alive (the modules, the design) to the collector's permanent
    generation (gc.freeze), for a program whose set-up is done. Its full collections then
    traverse only what was made since: with scipy and python-control loaded, a full collection
    otherwise pauses the program 40-55 ms, the loss of 1 s of the mock's clock at --speed 40,
    and five control cycles at 100 Hz in the field. No collection first: after the app's
    set-up one finds nothing to free (measured) and would cost 50-100 ms of start-up. Returns
    the objects frozen."""
    gc.freeze()
    return gc.get_freeze_count()


class GcPauses:
    """The garbage collector's pauses while started: the longest (ms) and their count."""

    def __init__(self) -> None:
        self.longest_ms = 0.0
        self.count = 0
        self._t0 = 0.0

    def _callback(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
            return
        pause_ms = (time.perf_counter() - self._t0) * 1e3
        self.count += 1
        if pause_ms > self.longest_ms:
            self.longest_ms = pause_ms

    def start(self) -> None:
        if self._callback not in gc.callbacks:
            gc.callbacks.append(self._callback)

    def stop(self) -> None:
        if self._callback in gc.callbacks:
            gc.callbacks.remove(self._callback)
