"""mavio: link URLs, the serial transport (on a pseudo-terminal) and UDP peer pinning."""

from __future__ import annotations

import asyncio
import os
import pty

import pytest
from pymavlink.dialects.v20 import common as M

from mavio import open_endpoint, parse_url
from mavio.endpoint import LinkError


@pytest.mark.parametrize("url, kind, port", [
    ("udpin:0.0.0.0:14540", "udpin", 14540), ("udp://:14550", "udpin", 14550),
    ("udpout:127.0.0.1:14580", "udpout", 14580), ("tcp:localhost:5760", "tcp", 5760),
    ("tcpin:0.0.0.0:5760", "tcpin", 5760)])
def test_urls(url: str, kind: str, port: int) -> None:
    link = parse_url(url)
    assert (link.kind, link.port) == (kind, port)


@pytest.mark.parametrize("url", ["udpout:127.0.0.1:0", "udpin:1.2.3.4:99999", "pigeon:1",
                                 "/dev/ttyUSB0:1234"])
def test_bad_urls_name_the_url(url: str) -> None:
    with pytest.raises(LinkError, match="link URL"):
        parse_url(url)


@pytest.mark.asyncio
async def test_serial_link_on_a_pty_carries_whole_frames_both_ways() -> None:
    master, slave = pty.openpty()
    ep = await open_endpoint(f"{os.ttyname(slave)}:115200", source_system=1,
                             source_component=191)
    try:
        for _ in range(300):  # more than a pty takes at once: the rest waits for writability
            assert ep.send(M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))
        os.set_blocking(master, False)
        parser = M.MAVLink(None)
        got: list[object] = []
        loop = asyncio.get_running_loop()
        async with asyncio.timeout(5.0):
            while len(got) < 300:
                ready = asyncio.Event()
                loop.add_reader(master, ready.set)
                try:
                    await ready.wait()
                finally:
                    loop.remove_reader(master)
                got += parser.parse_buffer(os.read(master, 65536)) or []
        assert all(m.get_type() == "HEARTBEAT" for m in got)
        os.write(master, M.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3).pack(M.MAVLink(None, 1, 1)))
        msg = await ep.recv(2.0)
        assert msg.get_type() == "HEARTBEAT" and msg.autopilot == 12
    finally:
        ep.close()
        os.close(master)
        os.close(slave)


@pytest.mark.asyncio
async def test_udpin_pinned_peer_ignores_stray_senders() -> None:
    app = await open_endpoint("udpin:127.0.0.1:0", source_system=1, source_component=191)
    port = app.local_address[1]
    autopilot = await open_endpoint(f"udpout:127.0.0.1:{port}", source_system=1,
                                    source_component=1)
    stray = await open_endpoint(f"udpout:127.0.0.1:{port}", source_system=9,
                                source_component=1)
    try:
        autopilot.send(M.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3))
        first = await app.recv(2.0)
        app.pin_peer(first.source_addr)
        stray.send(M.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3))
        assert (await app.recv(2.0)).get_srcSystem() == 9
        app.send(M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))
        assert (await autopilot.recv(2.0)).type == 18  # still sent to the pinned autopilot
        with pytest.raises(TimeoutError):
            await stray.recv(0.2)
    finally:
        for ep in (app, autopilot, stray):
            ep.close()
