"""Helpers of the interop tests with third-party clients (MAVSDK): a free loopback port for a
client that cannot bind port 0, and the first item of a client's telemetry stream that matches,
under a timeout that names what was awaited."""

from __future__ import annotations

import asyncio
import socket
from collections.abc import AsyncIterator, Callable
from typing import TypeVar

T = TypeVar("T")


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A loopback port free now (for clients that take a port number, not port 0)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def first(stream: AsyncIterator[T], pred: Callable[[T], bool], timeout_s: float,
                what: str) -> T:
    """The first item of stream for which pred holds; AssertionError naming what on a timeout."""
    try:
        async with asyncio.timeout(timeout_s):
            async for item in stream:
                if pred(item):
                    return item
    except TimeoutError:
        raise AssertionError(f"MAVSDK: timed out after {timeout_s} s waiting for {what}") from None
    raise AssertionError(f"MAVSDK: stream ended waiting for {what}")
