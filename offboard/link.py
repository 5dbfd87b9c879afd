"""The offboard app's view of the autopilot over MAVLink: identity, mode, commands, parameters.

Owns the conversation rules: learn the autopilot's sysid/compid from its HEARTBEAT (PX4 or
ArduPilot), send our own HEARTBEAT as an onboard controller, COMMAND_LONG with COMMAND_ACK
matching and retries (TEMPORARILY_REJECTED retried with backoff; DENIED, FAILED and
UNSUPPORTED fail with the autopilot's last STATUSTEXT), PARAM_REQUEST_READ, and tracking of
armed state, PX4 mode and landed state. Messages from other systems are ignored, and so is
everything from another address than the autopilot's (the address the link was opened to, or
the one its first HEARTBEAT came from): on an unsigned UDP link anyone can send a HEARTBEAT
with the autopilot's ids, and a spoofed disarmed one must not end a flight. What is ignored
that way is counted (``foreign_messages``, ``foreign_senders``).
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import math
import statistics
from collections import deque
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from mavio import Endpoint, Px4Mode, decode_px4_mode

#: Our default ids: an onboard computer (MAV_COMP_ID_ONBOARD_COMPUTER) of system 1, PX4's default
#: MAV_SYS_ID (a companion shares its vehicle's system id).
OUR_SYSID, OUR_COMPID = 1, mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER
#: Sends of one command (or parameter request) while no answer comes (a lossy radio; see command()).
COMMAND_SENDS = 5
STEPS_KEPT = 2000  #: control steps measured on the autopilot's clock kept (loop.degraded)
#: TIMESYNC delays kept for the median.
TIMESYNC_WINDOW = 15
#: Distinct foreign addresses remembered for the count (a flood of senders must not grow it).
FOREIGN_SENDERS_MAX = 64
RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED",
                4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}


class FlightError(RuntimeError):
    """The flight cannot go on; the message says why (exit code 1)."""


@dataclass(slots=True)
class AutopilotState:
    """What the autopilot's messages have told us."""

    sysid: int = 0
    compid: int = 0
    autopilot: int = 0  #: MAV_AUTOPILOT (12 PX4, 3 ArduPilot)
    armed: bool = False
    custom_mode: int = 0
    mode: Px4Mode | None = None
    landed_state: int = 0  #: MAV_LANDED_STATE (1 on ground, 2 in air, ...)
    heartbeats: int = 0

    @property
    def is_px4(self) -> bool:
        return self.autopilot == mavlink2.MAV_AUTOPILOT_PX4

    @property
    def is_ardupilot(self) -> bool:
        return self.autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA


def _connected_address(ep: Endpoint) -> tuple[str, int] | None:
    """The address a udpout link sends to, when it is an IP address (a name is resolved by the
    OS: the autopilot's first HEARTBEAT gives its address then)."""
    url = ep.url
    if url.kind != "udpout":
        return None
    try:
        ipaddress.ip_address(url.host)
    except ValueError:
        return None
    return (url.host, url.port)


class AutopilotLink:
    """Commands and state over one Endpoint; feed() every received message to it."""

    def __init__(self, endpoint: Endpoint, target_sysid: int | None = None) -> None:
        self.ep = endpoint
        self.state = AutopilotState()
        self._target_sysid = target_sysid
        self.statustext: deque[str] = deque(maxlen=20)
        self.statustext_count = 0  #: STATUSTEXTs received in all
        self._acks: dict[int, asyncio.Future[Any]] = {}
        self._params: dict[str, asyncio.Future[float]] = {}
        self._intervals: dict[int, asyncio.Future[int]] = {}
        self.heartbeat_event = asyncio.Event()
        #: the autopilot's clock: the time of its newest estimate (ODOMETRY, LOCAL_POSITION_NED),
        #: None before any; clock_event is set at each
        self.autopilot_time_s: float | None = None
        self.clock_event = asyncio.Event()
        #: TIMESYNC requests unanswered: our request id (ts1) -> (the estimate time it goes
        #: with, the id of the request that marked its step's start; NaN, -1 for such a mark)
        self._timesync_sent: dict[int, tuple[float, int]] = {}
        self._timesync_id = 0
        self._delays_s: deque[float] = deque(maxlen=TIMESYNC_WINDOW)
        self._delay_s: float | None = None  #: their median, kept as they come
        self._step_marks: dict[int, float] = {}  #: a step's start mark answered: id -> tc1 s
        #: the app's steps on the autopilot's clock (s): from the start mark's answer to the
        #: setpoint's request's (loop.degraded)
        self.steps_s: deque[float] = deque(maxlen=STEPS_KEPT)
        #: where the autopilot's datagrams come from: the address a udpout link was opened to
        #: (when it names an IP), else the sender of the autopilot's first HEARTBEAT; None on a
        #: stream link (serial, TCP), which has one peer
        self.autopilot_addr: tuple[str, int] | None = _connected_address(endpoint)
        self.foreign_messages = 0  #: datagrams' messages from another address, ignored
        self._foreign_senders: set[tuple[str, int]] = set()

    # -- incoming -----------------------------------------------------------------------------

    @property
    def foreign_senders(self) -> int:
        """How many other addresses were heard (counted up to FOREIGN_SENDERS_MAX)."""
        return len(self._foreign_senders)

    def _from_autopilot_addr(self, msg: Any) -> bool:
        """The message came from the autopilot's address (always, on a stream link)."""
        addr = getattr(msg, "source_addr", None)
        if addr is None or self.autopilot_addr is None or addr == self.autopilot_addr:
            return True
        self.foreign_messages += 1
        if len(self._foreign_senders) < FOREIGN_SENDERS_MAX:
            self._foreign_senders.add(addr)
        return False

    def is_from_autopilot(self, msg: Any) -> bool:
        """From the autopilot's system, component and address (call after feed())."""
        return (self.state.sysid != 0 and msg.get_srcSystem() == self.state.sysid
                and msg.get_srcComponent() == self.state.compid
                and (self.autopilot_addr is None
                     or getattr(msg, "source_addr", None) in (None, self.autopilot_addr)))

    def feed(self, msg: Any) -> None:
        """Update the state from one message (anything not from the autopilot is ignored)."""
        if not self._from_autopilot_addr(msg):
            return
        kind = msg.get_type()
        if kind == "HEARTBEAT" and self.state.sysid == 0:
            if msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID or msg.get_srcComponent() != 1:
                return  # a GCS or another component, not an autopilot
            if self._target_sysid not in (None, msg.get_srcSystem()):
                return
            self.state.sysid, self.state.compid = msg.get_srcSystem(), msg.get_srcComponent()
            self.state.autopilot = msg.autopilot
            addr = getattr(msg, "source_addr", None)
            if addr is not None:
                self.autopilot_addr = addr  # from here on, the autopilot's address only
            self.ep.pin_peer(addr)  # no stray sender takes over
        if not self.is_from_autopilot(msg):
            return
        if kind == "HEARTBEAT":
            s = self.state
            s.armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
            s.custom_mode = msg.custom_mode
            s.mode = decode_px4_mode(msg.custom_mode) if s.is_px4 else None
            s.heartbeats += 1
            self.heartbeat_event.set()
        elif kind == "ODOMETRY":
            self._clock(msg.time_usec * 1e-6)
        elif kind == "LOCAL_POSITION_NED":
            self._clock(msg.time_boot_ms * 1e-3)
        elif kind == "EXTENDED_SYS_STATE":
            self.state.landed_state = msg.landed_state
        elif kind == "STATUSTEXT":
            self.statustext.append(str(msg.text).rstrip("\x00"))
            self.statustext_count += 1
        elif kind == "COMMAND_ACK":
            fut = self._acks.get(msg.command)
            if fut is not None and not fut.done() and self._for_us(msg):
                fut.set_result(msg)
        elif kind == "MESSAGE_INTERVAL":
            fut3 = self._intervals.get(msg.message_id)
            if fut3 is not None and not fut3.done():
                fut3.set_result(int(msg.interval_us))
        elif kind == "TIMESYNC":
            sent = self._timesync_sent.pop(msg.ts1, None) if msg.tc1 != 0 else None
            if sent is not None:  # the reply to one of ours: the autopilot's clock at it
                self._timesync_answer(msg.ts1, msg.tc1 * 1e-9, *sent)
        elif kind == "PARAM_VALUE":
            name = str(msg.param_id).rstrip("\x00")
            fut2 = self._params.get(name)
            if fut2 is not None and not fut2.done():
                fut2.set_result(float(msg.param_value))

    def _timesync_answer(self, ts1: int, tc1_s: float, t_est_s: float, mark: int) -> None:
        if mark == -1:  # a step's start
            self._step_marks[ts1] = tc1_s
            while len(self._step_marks) > TIMESYNC_WINDOW:
                del self._step_marks[next(iter(self._step_marks))]
            return
        delay = tc1_s - t_est_s
        if math.isfinite(delay) and 0.0 <= delay < 60.0:
            self._delays_s.append(delay)
            self._delay_s = float(statistics.median(self._delays_s))
        start_s = self._step_marks.pop(mark, None)
        if start_s is not None and 0.0 <= tc1_s - start_s < 60.0:
            self.steps_s.append(tc1_s - start_s)

    def _clock(self, t_s: float) -> None:
        last = self.autopilot_time_s
        if last is None or t_s > last:
            self.autopilot_time_s = t_s
            self.clock_event.set()

    def _for_us(self, ack: Any) -> bool:
        """An ACK addressed to us (target 0: an autopilot that does not fill the target)."""
        return (ack.target_system in (0, self.ep.mav.srcSystem)
                and ack.target_component in (0, self.ep.mav.srcComponent))

    async def wait_heartbeat(self, timeout_s: float) -> AutopilotState:
        """Wait for the first autopilot HEARTBEAT."""
        try:
            async with asyncio.timeout(timeout_s):
                while self.state.heartbeats == 0:
                    self.heartbeat_event.clear()
                    await self.heartbeat_event.wait()
        except TimeoutError:
            raise FlightError(f"no autopilot HEARTBEAT within {timeout_s:g} s on "
                              f"{self.ep.url} (is the autopilot sending to this port?)") from None
        return self.state

    async def wait_for(self, predicate: Any, timeout_s: float, what: str) -> None:
        """Wait until predicate() holds, re-checking on every autopilot heartbeat or 50 ms."""
        try:
            async with asyncio.timeout(timeout_s):
                while not predicate():
                    self.heartbeat_event.clear()
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(0.05):
                            await self.heartbeat_event.wait()
        except TimeoutError:
            raise FlightError(f"timed out after {timeout_s:g} s waiting for {what}"
                              + self._last_text()) from None

    # -- outgoing -----------------------------------------------------------------------------

    def send_timesync_mark(self) -> int:
        """A TIMESYNC request marking the start of a control step; its id, for the
        send_timesync that goes with the step's setpoint. The two answers' difference is the
        step on the autopilot's clock (``steps_s``): our step's wall time on a vehicle, what
        the world saw of it against a mock at any speed (none in lockstep)."""
        return self._timesync_request(math.nan, -1)

    def _timesync_request(self, t_est_s: float, mark: int) -> int:
        self._timesync_id += 1
        ts1 = self._timesync_id
        sent = self._timesync_sent
        sent[ts1] = (t_est_s, mark)
        while len(sent) > 2 * TIMESYNC_WINDOW:  # unanswered (lost): forget the oldest
            del sent[next(iter(sent))]
        self.ep.send(mavlink2.MAVLink_timesync_message(0, ts1))
        return ts1

    def send_timesync(self, t_est_s: float, mark: int = 0) -> None:
        """A TIMESYNC request sent just before the setpoint computed from the estimate of time
        t_est_s (the autopilot's clock). PX4 answers a request (tc1 = 0) with its boot clock as
        it handles it, in the same receive pass as the setpoint after it: tc1 - t_est_s is the
        delay from the estimate's sample to the setpoint's arrival, all on the autopilot's clock
        (its estimate's age, the link both ways and our step), whatever the speed of that
        clock against ours. ts1 is our request's id; mark, the step's start mark's
        (send_timesync_mark), if any."""
        self._timesync_request(t_est_s, mark)

    def forget_delays(self) -> None:
        """Drop the delays measured so far and the requests still unanswered (for a caller whose
        loop was blocked while they were answered: they measured its start-up)."""
        self._timesync_sent.clear()
        self._delays_s.clear()
        self._delay_s = None
        self._step_marks.clear()
        self.steps_s.clear()

    @property
    def delay_s(self) -> float | None:
        """Median delay of the recent TIMESYNC requests from their estimate's time to the
        autopilot's answer, on the autopilot's clock; None before any (kept up to date as the
        answers come: the control step reads it every time)."""
        return self._delay_s

    def send_heartbeat(self) -> None:
        self.ep.send(mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
            mavlink2.MAV_STATE_ACTIVE, 3))

    def _last_text(self) -> str:
        return f" (autopilot said: {self.statustext[-1]!r})" if self.statustext else ""

    async def command(self, command: int, *params: float, name: str, retries: int = 3,
                      timeout_s: float = 1.0, backoff_s: float = 0.25,
                      sends: int = COMMAND_SENDS, done: Any = None) -> None:
        """COMMAND_LONG until ACCEPTED; raises FlightError with the reason otherwise.

        Each attempt is sent up to ``sends`` times (confirmation 0, 1, ...) while no ACK
        comes: on a radio that loses 20 % each way a round trip fails 36 % of the time, and five
        sends bring a lost command below 1 %. ``done()``, if given, is the command's effect as
        the heartbeat shows it (armed, the mode): seen, it counts as the lost ACK would have."""
        p = list(params) + [math.nan] * (7 - len(params))
        attempt = 0
        while True:
            fut: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
            self._acks[command] = fut
            for confirmation in range(sends):  # re-send on a lost ACK, like MAVSDK
                self.ep.send(mavlink2.MAVLink_command_long_message(
                    self.state.sysid, self.state.compid, command, confirmation, *p))
                try:
                    ack = await self._ack_or_done(fut, timeout_s, done)
                    break
                except TimeoutError:
                    continue
            else:
                raise FlightError(f"{name}: no COMMAND_ACK after {sends} tries")
            if ack is None:  # no ACK, but the heartbeat shows the command took effect
                return
            result = ack.result
            if result == mavlink2.MAV_RESULT_ACCEPTED:
                return
            if result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED and attempt < retries:
                attempt += 1
                await asyncio.sleep(backoff_s * 2 ** (attempt - 1))  # backoff before retrying
                continue
            raise FlightError(f"{name} refused: {RESULT_NAMES.get(result, result)}"
                              + self._last_text())

    async def _ack_or_done(self, fut: asyncio.Future[Any], timeout_s: float,
                           done: Any) -> Any:
        """The COMMAND_ACK, or None once done() holds (re-checked on each heartbeat).

        The wait is timeout_s of the autopilot's clock once its estimates flow (as right on a
        vehicle, whose clock is ours, and the same against a mock at any speed or in
        lockstep: the re-send goes out at the same autopilot time), or timeout_s of ours in
        which its clock did not move (its telemetry stopped, or none yet)."""
        loop = asyncio.get_running_loop()
        t0 = self.autopilot_time_s
        wall_end = loop.time() + timeout_s
        while True:
            if done is not None and done():
                return None
            now = self.autopilot_time_s
            if t0 is not None and now is not None and now - t0 >= timeout_s:
                raise TimeoutError
            remaining = wall_end - loop.time()
            if remaining <= 0.0:
                raise TimeoutError
            self.heartbeat_event.clear()
            self.clock_event.clear()
            beat = asyncio.ensure_future(self.heartbeat_event.wait())
            tick = asyncio.ensure_future(self.clock_event.wait())
            try:
                await asyncio.wait({fut, beat, tick}, timeout=remaining,
                                   return_when=asyncio.FIRST_COMPLETED)
            finally:
                beat.cancel()
                tick.cancel()
            if fut.done():
                return fut.result()
            if t0 is not None and self.autopilot_time_s != now:  # its clock moved: ours waits
                wall_end = loop.time() + timeout_s

    async def set_mode(self, mode: Px4Mode, *, retries: int = 3) -> None:
        """DO_SET_MODE (base_mode custom-enabled, main, sub)."""
        await self.command(mavlink2.MAV_CMD_DO_SET_MODE,
                           mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode.main, mode.sub,
                           name=f"set mode {mode.name}", retries=retries,
                           done=lambda: self.state.mode == mode)

    async def arm(self, arm: bool = True) -> None:
        await self.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0,
                           name="arm" if arm else "disarm",
                           done=lambda: self.state.armed == arm)

    async def set_message_interval(self, message_id: int, rate_hz: float) -> None:
        """Stream message_id at rate_hz on this link (rate_hz <= 0: stop it)."""
        interval_us = 1e6 / rate_hz if rate_hz > 0 else -1.0
        await self.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, message_id, interval_us,
                           name=f"set message interval {message_id}")

    async def message_interval_us(self, message_id: int, timeout_s: float = 1.0) -> int | None:
        """MAV_CMD_GET_MESSAGE_INTERVAL: the stream's interval on this link (-1 off, 0 no such
        stream), None if the autopilot does not say."""
        fut: asyncio.Future[int] = asyncio.get_running_loop().create_future()
        self._intervals[message_id] = fut
        try:
            await self.command(mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL, message_id,
                               name=f"get message interval {message_id}", retries=1)
            async with asyncio.timeout(timeout_s):
                return await asyncio.shield(fut)
        except (FlightError, TimeoutError):
            return None
        finally:
            self._intervals.pop(message_id, None)

    async def set_message_interval_us(self, message_id: int, interval_us: float) -> None:
        """SET_MESSAGE_INTERVAL with an interval as MESSAGE_INTERVAL gives it (-1 off)."""
        await self.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, message_id, interval_us,
                           name=f"set message interval {message_id}")

    async def read_param(self, name: str, timeout_s: float = 1.0,
                         tries: int = COMMAND_SENDS) -> float:
        """PARAM_REQUEST_READ by name; raises FlightError if the autopilot never answers."""
        fut: asyncio.Future[float] = asyncio.get_running_loop().create_future()
        self._params[name] = fut
        for _ in range(tries):
            self.ep.send(mavlink2.MAVLink_param_request_read_message(
                self.state.sysid, self.state.compid, name.encode(), -1))
            try:
                async with asyncio.timeout(timeout_s):
                    return await asyncio.shield(fut)
            except TimeoutError:
                continue
        raise FlightError(f"parameter {name} not answered by the autopilot")
