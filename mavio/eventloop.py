"""The run time a program's loop runs on: the event loop, asyncio's own (the default, nothing to
install) or libuv's through uvloop (the optional extra ``pip install '.[fast]'``), and the
garbage collector's pauses (frozen start-up heap, measured pauses). docs/performance.md has
what each changes. One place, so that the app and the mock run the same way."""

from __future__ import annotations

import asyncio
import gc
import time
from collections.abc import Callable, Coroutine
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
