"""An asyncio MAVLink endpoint on pymavlink's generated codec (MAVLink 2, common dialect).

Transports, named by pymavlink-style URLs (also accepted with ``://``):

- ``udpin:HOST:PORT`` (``udp:`` too): bind HOST:PORT and reply to whoever last sent to it (what a
  GCS or companion does), until pin_peer() fixes the destination; with ``multi_peer`` to every
  peer heard (an autopilot's link shared by a GCS and an app);
- ``udpout:HOST:PORT``: send to HOST:PORT from an ephemeral port (or ``local_port``). With
  ``lock_peer=True`` the first peer that answers becomes the destination, as PX4 SITL does
  (with ``multi_peer``, the peers that follow are added to it);

UDP peers: the table (``peers``) keeps the PEERS_MAX senders heard most recently, the one heard
least recently dropped for a new one. Without signing any sender is a peer. With signing
(enable_signing, before open() for a link that must not hear an unsigned sender first) a peer is
learned, followed or locked only from a frame whose signature checked: an unsigned frame, even
one on the allow-list, authenticates nobody, and such senders are never sent anything.
- ``tcp:HOST:PORT`` connects; ``tcpin:HOST:PORT`` listens and serves the first client;
- ``serial:DEVICE[:BAUD]`` or a ``/dev/...`` path: a serial port in raw mode (termios).

The transport feeds bytes to the codec. Undecodable input (garbage, bad CRC, truncated frames) is
counted in ``stats`` and dropped, never raised. A datagram is a unit: a frame cut short at the end
of a datagram is discarded with it. UDP sockets are read until empty on every wake-up, so a busy
event loop cannot let datagrams queue into a delay. Each message carries ``arrival_ns``
(time.perf_counter_ns() at arrival) and ``source_addr`` (the UDP sender). Frames in and out can be
logged to a .tlog.

Messages wait in a queue for recv(), or, with a consumer set (set_consumer), are handed to it
as each read's list, synchronously from the transport's reader: a control loop then acts on a
state message without waiting for its task to be scheduled.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import re
import socket
import termios
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from pymavlink.dialects.v20 import common as mavlink2

from mavio.signing import PX4_UNSIGNED_ALLOWED, Signing, SigningError
from mavio.tlog import TlogWriter

Kind = Literal["udpin", "udpout", "tcp", "tcpin", "serial"]
_QUEUE_MAX = 20000
_SERIAL_BUFFER_MAX = 65536  #: bytes queued for a serial port before new frames are dropped
_UDP_READS_PER_WAKE = 512  #: datagrams read per readiness callback before yielding
#: UDP peers kept per link. The MAVLink C library that PX4 builds on keeps a fixed table of 16
#: signing streams (MAVLINK_MAX_SIGNING_STREAMS in mavlink_types.h) and PX4 serves one partner
#: per UDP link; 16 covers a GCS, an app and their helpers, and bounds what each send costs.
PEERS_MAX = 16


class LinkError(ValueError):
    """A link URL is malformed or its transport cannot be opened."""


class SigningSetupError(LinkError, SigningError):
    """Signing cannot start on a link (its key, link id or timestamp file); the message names
    what. Both a LinkError and a SigningError: a caller that reports either reports it."""


@dataclass(frozen=True, slots=True)
class LinkUrl:
    """A parsed link URL."""

    kind: Kind
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 57600

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"serial:{self.device}:{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


_NET = re.compile(r"^(udpin|udpout|udp|tcpin|tcp):(?://)?(\[[^\]]*\]|[^:/]*):(\d+)$")


def parse_url(url: str, baud: int | None = None) -> LinkUrl:
    """Parse a link URL (see the module doc); errors name the URL."""
    text = url.strip()
    m = _NET.match(text)
    if m:
        kind = "udpin" if m.group(1) == "udp" else m.group(1)
        host = m.group(2).strip("[]") or "0.0.0.0"
        port = int(m.group(3))
        if not 0 <= port <= 65535:
            raise LinkError(f"link URL {url!r}: port {port} out of range 0-65535")
        if kind in ("udpout", "tcp") and port == 0:
            raise LinkError(f"link URL {url!r}: a destination port cannot be 0")
        return LinkUrl(kind, host, port)  # type: ignore[arg-type]
    serial = re.match(r"^(?:serial:(?://)?)?(/dev/[^:]+)(?::(\d+))?$", text)
    if serial:
        rate = int(serial.group(2)) if serial.group(2) else (baud or 57600)
        if _baud_constant(rate) is None:
            raise LinkError(f"link URL {url!r}: unsupported baud rate {rate}")
        return LinkUrl("serial", device=serial.group(1), baud=rate)
    raise LinkError(
        f"link URL {url!r} not understood; use udpin:HOST:PORT, udpout:HOST:PORT, "
        "tcp:HOST:PORT, tcpin:HOST:PORT or a serial device such as /dev/ttyACM0[:BAUD]")


def _baud_constant(baud: int) -> int | None:
    return getattr(termios, f"B{baud}", None)


@dataclass(slots=True)
class EndpointStats:
    """Counters of what crossed the link."""

    received: int = 0
    sent: int = 0
    bad_frames: int = 0  #: garbage, bad CRC, bad flags, or truncated at a datagram end
    dropped_queue_full: int = 0
    send_without_peer: int = 0
    dropped_serial_full: int = 0
    dropped_send_full: int = 0
    consumer_errors: int = 0  #: reads whose consumer raised (their messages were dropped)
    by_type: dict[str, int] = field(default_factory=dict)


class Endpoint:
    """A MAVLink link: send() messages, recv() or iterate over what arrives."""

    def __init__(self, url: LinkUrl, *, source_system: int, source_component: int,
                 lock_peer: bool = False, tlog: TlogWriter | None = None,
                 local_port: int = 0, multi_peer: bool = False) -> None:
        self.url = url
        #: udpout: the local port to bind (0: any), as PX4 SITL binds 14580 and sends to 14540
        self.local_port = local_port
        #: UDP: send to every peer heard (a GCS and an app on one link), not only the last
        self.multi_peer = multi_peer
        #: UDP peers heard, address -> the system id they last sent as, the most recently heard
        #: last (at most PEERS_MAX; with signing, only senders of good signatures)
        self.peers: dict[tuple[str, int], int] = {}
        self.mav = mavlink2.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True
        self.stats = EndpointStats()
        self.lock_peer = lock_peer
        self.tlog = tlog
        self.peer: tuple[str, int] | None = None
        self.local_address: tuple[str, int] | None = None
        self._queue: asyncio.Queue[Any] = asyncio.Queue(_QUEUE_MAX)
        self._udp: Any = None
        self._writer: asyncio.StreamWriter | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._server: asyncio.AbstractServer | None = None
        self._serial_fd: int | None = None
        self._serial_out = bytearray()  #: bytes a non-blocking serial write has not taken yet
        self._closed = asyncio.Event()
        self._peer_locked = False
        self._pinned = False
        self.signing: Signing | None = None
        self._consumer: Callable[[list[Any]], None] | None = None
        self._batch: list[Any] | None = None  #: the messages of the read in progress

    def set_consumer(self, consumer: Callable[[list[Any]], None] | None) -> None:
        """Hand every read's messages (oldest first) to ``consumer`` instead of the queue; None
        goes back to the queue. The consumer runs inside the transport's reader: it must not
        raise (an exception is counted in stats.consumer_errors and the messages dropped)."""
        self._consumer = consumer

    def _deliver(self) -> None:
        """The read is over: hand its messages to the consumer."""
        batch, self._batch = self._batch, None
        if batch and self._consumer is not None:
            try:
                self._consumer(batch)
            except Exception:  # the reader must survive a consumer's bug
                self.stats.consumer_errors += 1

    def enable_signing(self, key: bytes, *, link_id: int = 0, timestamp_file: Any = None,
                       unsigned_allowed: Any = PX4_UNSIGNED_ALLOWED,
                       initial_timestamp: int = 0) -> Signing:
        """Sign every frame sent and accept only good signatures (and ``unsigned_allowed``);
        from now on only good signatures make UDP peers. SigningSetupError if it cannot start
        (the link stays as it was)."""
        try:
            self.signing = Signing(self.mav, key, link_id=link_id,
                                   timestamp_file=timestamp_file,
                                   unsigned_allowed=unsigned_allowed,
                                   initial_timestamp=initial_timestamp)
        except SigningError as exc:
            raise SigningSetupError(str(exc)) from None
        return self.signing

    def encode(self, msg: Any) -> bytes:
        """One message as a frame (signed if signing is on); advances the sequence number."""
        if self.signing is not None:
            self.signing.before_send()
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return bytes(buf)

    # -- opening and closing ------------------------------------------------------------------

    async def open(self) -> Endpoint:
        loop = asyncio.get_running_loop()
        u = self.url
        try:
            if u.kind in ("udpin", "udpout"):
                local = (u.host, u.port) if u.kind == "udpin" else ("0.0.0.0", 0)
                if u.kind == "udpout":
                    self.peer = (u.host, u.port)
                    local = ("127.0.0.1" if u.host.startswith("127.") else "0.0.0.0",
                             self.local_port)
                self._udp = _open_udp(local)
                self.local_address = self._udp.getsockname()[:2]
                loop.add_reader(self._udp.fileno(), self._udp_readable)
            elif u.kind == "tcp":
                reader, self._writer = await asyncio.open_connection(u.host, u.port)
                self.local_address = self._writer.get_extra_info("sockname")[:2]
                self.peer = self._writer.get_extra_info("peername")[:2]
                self._tasks.append(asyncio.create_task(self._read_stream(reader)))
            elif u.kind == "tcpin":
                self._server = await asyncio.start_server(self._accept, u.host, u.port)
                self.local_address = self._server.sockets[0].getsockname()[:2]
            else:
                self._open_serial(loop)
        except OSError as exc:
            raise LinkError(f"cannot open {u}: {exc.strerror or exc}") from None
        return self

    def _open_serial(self, loop: asyncio.AbstractEventLoop) -> None:
        fd = os.open(self.url.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        attrs = termios.tcgetattr(fd)
        speed = _baud_constant(self.url.baud)
        attrs[0] = 0  # iflag: raw
        attrs[1] = 0  # oflag
        attrs[2] = termios.CS8 | termios.CREAD | termios.CLOCAL
        attrs[3] = 0  # lflag
        attrs[4] = attrs[5] = speed
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
        self._serial_fd = fd
        self.peer = (self.url.device, 0)
        loop.add_reader(fd, self._serial_readable)

    def _serial_writable(self) -> None:
        """Write what the port takes now; wait for writability for the rest (whole frames)."""
        assert self._serial_fd is not None
        loop = asyncio.get_running_loop()
        try:
            n = os.write(self._serial_fd, self._serial_out)
        except BlockingIOError:
            n = 0
        except OSError:
            self.close()
            return
        del self._serial_out[:n]
        if self._serial_out:
            loop.add_writer(self._serial_fd, self._serial_writable)
        else:
            loop.remove_writer(self._serial_fd)

    def _serial_readable(self) -> None:
        assert self._serial_fd is not None
        try:
            data = os.read(self._serial_fd, 4096)
        except BlockingIOError:
            return
        except OSError:
            self.close()
            return
        self._feed(data, datagram=False)
        self._deliver()

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self._writer is not None:  # serve the first client only
            writer.close()
            return
        self._writer = writer
        self.peer = writer.get_extra_info("peername")[:2]
        await self._read_stream(reader)

    async def _read_stream(self, reader: asyncio.StreamReader) -> None:
        with contextlib.suppress(ConnectionError, asyncio.IncompleteReadError):
            while data := await reader.read(4096):
                self._feed(data, datagram=False)
                self._deliver()
        self._writer = None

    def close(self) -> None:
        """Close the transport and the tlog; pending recv() calls end."""
        if self._udp is not None:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(self._udp.fileno())
            self._udp.close()
            self._udp = None
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if self._server is not None:
            self._server.close()
            self._server = None
        if self._serial_fd is not None:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(self._serial_fd)
                asyncio.get_running_loop().remove_writer(self._serial_fd)
            os.close(self._serial_fd)
            self._serial_fd = None
        for task in self._tasks:
            task.cancel()
        try:  # a .tlog that could not be written raises here (LogWriteError), after the rest
            if self.tlog is not None:
                self.tlog.close()
        finally:
            if self.signing is not None:
                self.signing.save()
            self._closed.set()
            with contextlib.suppress(asyncio.QueueFull):
                self._queue.put_nowait(None)

    async def __aenter__(self) -> Endpoint:
        return await self.open()

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    # -- receiving ----------------------------------------------------------------------------

    def _feed(self, data: bytes, *, datagram: bool, source: tuple[str, int] | None = None
              ) -> None:
        arrival_ns = time.perf_counter_ns()
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # hostile input must never escape the codec
            msgs = []
            self.stats.bad_frames += 1
            self._reset_parser()
        if datagram and self.mav.buf_len() > 0:
            self.stats.bad_frames += 1  # a frame cut short at the end of the datagram
            self._reset_parser()
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                if getattr(msg, "reason", "") != "Invalid signature":  # signing counts those
                    self.stats.bad_frames += 1
                continue
            self.stats.received += 1
            msg.arrival_ns = arrival_ns  # for latency measurements
            msg.source_addr = source  # the datagram's sender (UDP), else None
            if source is not None and (self.signing is None or msg.get_signed()):
                self._heard(source, msg.get_srcSystem())
            name = msg.get_type()
            self.stats.by_type[name] = self.stats.by_type.get(name, 0) + 1
            if self.tlog is not None:
                self.tlog.write(msg.get_msgbuf())
            if self._consumer is not None:
                if self._batch is None:
                    self._batch = [msg]
                else:
                    self._batch.append(msg)
                continue
            if self._queue.full():
                self._queue.get_nowait()
                self.stats.dropped_queue_full += 1
            self._queue.put_nowait(msg)

    def _reset_parser(self) -> None:
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def _heard(self, source: tuple[str, int], sysid: int) -> None:
        """A message from source that may make it a peer (any, or a good signature)."""
        peers = self.peers
        if peers.pop(source, None) is None and len(peers) >= PEERS_MAX:
            del peers[next(iter(peers))]  # the one heard least recently
        peers[source] = sysid  # last: the most recently heard
        if self.signing is not None:
            self._learn(source)

    def _learn(self, source: tuple[str, int]) -> None:
        """Follow (udpin) or lock onto (lock_peer) source, unless pinned or locked."""
        if not self._peer_locked and (self.url.kind == "udpin" or self.lock_peer):
            self.peer = source
            self._peer_locked = self.lock_peer

    def _datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        source = addr[:2]
        if self.signing is None:  # unsigned: any sender, even of garbage (with signing: _heard)
            self._learn(source)
        self._feed(data, datagram=True, source=source)

    def _udp_readable(self) -> None:
        """Read every datagram waiting (up to a bound), not one per loop turn: a busy loop must
        not let the socket queue grow into a delay."""
        sock = self._udp
        for _ in range(_UDP_READS_PER_WAKE):
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable from an earlier send
                continue
            self._datagram(data, addr)
            if self._udp is None:
                break
        self._deliver()

    def pin_peer(self, addr: tuple[str, int] | None) -> None:
        """Send only to addr from now on (a udpin link otherwise follows the last sender)."""
        if addr is not None and self._udp is not None:
            self.peer = addr
            self._peer_locked = True
            self._pinned = True

    async def recv(self, timeout_s: float | None = None) -> Any:
        """The next message (None once closed); TimeoutError after timeout_s."""
        if self._closed.is_set() and self._queue.empty():
            return None
        async with asyncio.timeout(timeout_s):
            return await self._queue.get()

    def recv_nowait(self) -> Any:
        """A queued message or None."""
        try:
            return self._queue.get_nowait()
        except asyncio.QueueEmpty:
            return None

    def drain_nowait(self) -> list[Any]:
        """Every message queued now, oldest first (a burst to handle at once)."""
        out = []
        while True:
            try:
                msg = self._queue.get_nowait()
            except asyncio.QueueEmpty:
                return out
            if msg is None:  # closed: leave the end mark for recv
                self._queue.put_nowait(None)
                return out
            out.append(msg)

    async def __aiter__(self) -> AsyncIterator[Any]:
        while (msg := await self.recv()) is not None:
            yield msg

    # -- sending ------------------------------------------------------------------------------

    def send(self, msg: Any) -> bool:
        """Encode and send one message; False if there is nowhere to send it yet."""
        buf = self.encode(msg)
        sent = self._write(buf)
        if sent:
            self.stats.sent += 1
            if self.tlog is not None:
                self.tlog.write(buf)
        else:
            self.stats.send_without_peer += 1
        return sent

    def send_raw(self, data: bytes) -> bool:
        """Send bytes as they are (tests use this for malformed input)."""
        return self._write(data)

    def _write(self, buf: bytes) -> bool:
        if self._udp is not None:
            if self.peer is None:
                return False
            data = bytes(buf)
            for peer in (self.peers if self.multi_peer and self.peers and not self._pinned
                         else (self.peer,)):
                try:
                    self._udp.sendto(data, peer)
                except (BlockingIOError, InterruptedError):
                    self.stats.dropped_send_full += 1  # the socket buffer is full: UDP drops
                except OSError:
                    pass  # e.g. ICMP port unreachable reported on a connected peer: keep going
            return True
        if self._writer is not None:
            self._writer.write(bytes(buf))
            return True
        if self._serial_fd is not None:
            if len(self._serial_out) + len(buf) > _SERIAL_BUFFER_MAX:
                self.stats.dropped_serial_full += 1  # the link is slower than what we send
                return False
            pending = bool(self._serial_out)
            self._serial_out += buf
            if not pending:
                self._serial_writable()
            return True
        return False


def _open_udp(local: tuple[str, int]) -> socket.socket:
    """A non-blocking UDP socket bound to local, with a large receive buffer."""
    sock = socket.socket(socket.AF_INET6 if ":" in local[0] else socket.AF_INET,
                         socket.SOCK_DGRAM)
    try:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        sock.setblocking(False)
        sock.bind(local)
    except OSError:
        sock.close()
        raise
    return sock


async def open_endpoint(url: str | LinkUrl, *, source_system: int, source_component: int,
                        lock_peer: bool = False, tlog: TlogWriter | None = None,
                        baud: int | None = None, local_port: int = 0,
                        multi_peer: bool = False) -> Endpoint:
    """Parse (if needed) and open an endpoint."""
    link = url if isinstance(url, LinkUrl) else parse_url(url, baud)
    ep = Endpoint(link, source_system=source_system, source_component=source_component,
                  lock_peer=lock_peer, tlog=tlog, local_port=local_port,
                  multi_peer=multi_peer)
    return await ep.open()
