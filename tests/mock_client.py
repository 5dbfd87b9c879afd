"""A raw-pymavlink test client for the mock autopilot: records what arrives, waits on conditions.

The client listens (udpin on 127.0.0.1, port 0) like a GCS or MAVSDK; the mock sends to it like
PX4 SITL. A background reader records the latest message of each type, every COMMAND_ACK and
STATUSTEXT, and can stream a setpoint clocked on the autopilot's time_boot_ms (so the stream is
at a fixed rate of simulated time whatever the speed factor). Waits are on conditions, under
asyncio.timeout.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as M

from mavio import Endpoint, open_endpoint

NAN = math.nan
GCS_SYSID, GCS_COMPID = 245, 190  #: MAVSDK's ids


class Client:
    def __init__(self, endpoint: Endpoint) -> None:
        self.ep = endpoint
        self.latest: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        self.acks: list[Any] = []
        self.texts: list[str] = []
        self.history: dict[str, list[Any]] = {}
        self.keep: set[str] = set()
        self.sim_ms = 0
        self.setpoint: Callable[[], Any] | None = None
        self.setpoint_period_ms = 50
        #: answer only messages of this type (the lock point's estimate: one answer per lock
        #: point), or every message that carries the autopilot's time (None)
        self.answer_to: str | None = None
        self.setpoints_sent = 0
        self._next_sp_ms = 0
        self._waiters: list[tuple[Callable[[Any], bool], asyncio.Future[Any]]] = []
        self.hooks: list[Callable[[Any], None]] = []  #: called with every message on arrival
        self.seqs: list[int] = []  #: MAVLink sequence numbers of the autopilot's messages
        self._task: asyncio.Task[None] | None = None

    @classmethod
    async def listen(cls) -> Client:
        ep = await open_endpoint("udpin:127.0.0.1:0", source_system=GCS_SYSID,
                                 source_component=GCS_COMPID)
        client = cls(ep)
        client._task = asyncio.create_task(client._reader())
        return client

    @property
    def port(self) -> int:
        assert self.ep.local_address is not None
        return int(self.ep.local_address[1])

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        self.ep.close()

    # -- receiving ----------------------------------------------------------------------------

    async def _reader(self) -> None:
        async for msg in self.ep:
            name = msg.get_type()
            self.latest[name] = msg
            self.counts[name] = self.counts.get(name, 0) + 1
            if name in self.keep:
                self.history.setdefault(name, []).append(msg)
            if name == "COMMAND_ACK":
                self.acks.append(msg)
            elif name == "STATUSTEXT":
                self.texts.append(msg.text)
            if msg.get_srcComponent() == 1:
                self.seqs.append(msg.get_seq())
            for hook in self.hooks:
                hook(msg)
            ms = getattr(msg, "time_boot_ms", None)
            if ms is None and name == "ODOMETRY":  # the estimate (a lock point): its time too
                ms = msg.time_usec // 1000
            if ms is not None and msg.get_srcComponent() == 1:
                self.sim_ms = max(self.sim_ms, int(ms))
                if (self.setpoint is not None and self.sim_ms >= self._next_sp_ms
                        and self.answer_to in (None, name)):
                    self._next_sp_ms = self.sim_ms + self.setpoint_period_ms
                    self.send(self.setpoint())
                    self.setpoints_sent += 1
            for pred, fut in list(self._waiters):
                if not fut.done() and pred(msg):
                    fut.set_result(msg)

    async def wait_for(self, pred: Callable[[Any], bool], timeout_s: float = 10.0,
                       what: str = "condition") -> Any:
        """The first message from now on for which pred is true."""
        fut: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        entry = (pred, fut)
        self._waiters.append(entry)
        try:
            async with asyncio.timeout(timeout_s):
                return await fut
        except TimeoutError:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}") from None
        finally:
            self._waiters.remove(entry)

    async def wait_type(self, name: str, pred: Callable[[Any], bool] = lambda m: True,
                        timeout_s: float = 10.0) -> Any:
        return await self.wait_for(lambda m: m.get_type() == name and pred(m), timeout_s, name)

    async def wait_sim(self, seconds: float, timeout_s: float = 30.0) -> None:
        """Until the autopilot's clock has advanced by seconds."""
        end = self.sim_ms + int(seconds * 1000)
        await self.wait_for(lambda m: self.sim_ms >= end, timeout_s, f"{seconds} s of sim time")

    async def heartbeat(self, pred: Callable[[Any], bool] = lambda m: True,
                        timeout_s: float = 10.0) -> Any:
        return await self.wait_type("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and pred(m),
                                    timeout_s)

    # -- sending ------------------------------------------------------------------------------

    def send(self, msg: Any) -> None:
        assert self.ep.send(msg), "no peer yet: wait for the autopilot's heartbeat first"

    async def command(self, cmd: int, *params: float, target: tuple[int, int] = (1, 1),
                      timeout_s: float = 5.0, use_int: bool = False) -> int:
        """Send COMMAND_LONG (or COMMAND_INT) and return the ACK result."""
        p = list(params) + [NAN] * (7 - len(params))
        if use_int:
            msg = M.MAVLink_command_int_message(target[0], target[1], 0, cmd, 0, 0, p[0], p[1],
                                                p[2], p[3], 0, 0, 0.0 if math.isnan(p[6]) else p[6])
        else:
            msg = M.MAVLink_command_long_message(target[0], target[1], cmd, 0, *p)
        n = len(self.acks)
        self.send(msg)
        await self.wait_for(lambda m: any(a.command == cmd for a in self.acks[n:]), timeout_s,
                            f"COMMAND_ACK of {cmd}")
        return next(a.result for a in self.acks[n:] if a.command == cmd)

    async def set_mode(self, main: int, sub: int = 0) -> int:
        return await self.command(M.MAV_CMD_DO_SET_MODE, 1, main, sub)

    async def arm(self, arm: bool = True) -> int:
        return await self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0)


def attitude_target(thrust: float, q: tuple[float, float, float, float] = (1.0, 0, 0, 0),
                    mask: int = 0b111) -> Any:
    """SET_ATTITUDE_TARGET as MAVSDK's set_attitude sends it (mask 7: attitude + thrust)."""
    return M.MAVLink_set_attitude_target_message(0, 1, 1, mask, list(q), 0.0, 0.0, 0.0, thrust)
