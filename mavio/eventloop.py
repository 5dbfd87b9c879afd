"""The event loop a program runs on: asyncio's own (the default, nothing to install) or libuv's
through uvloop (the optional extra ``pip install '.[fast]'``; docs/performance.md has what it
changes). One place for the choice, so that the app and the mock pick it the same way."""

from __future__ import annotations

import asyncio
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
