"""Signing on the links: who becomes a UDP peer (only good signatures, on a signing link), the
bounded peer table, impossible timestamps, the rejection hint, key and timestamp files, and the
replay checks, each asserted on frames signed here with pymavlink. Loopback only, port 0; waits
are on conditions under a timeout.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import random
import socket
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import pytest_asyncio
from pymavlink.dialects.v20 import common as M

from mavio import Endpoint, open_endpoint, parse_url
from mavio.endpoint import PEERS_MAX, LinkError
from mavio.signing import (CLIENT_UNSIGNED_ALLOWED, NEW_STREAM_WINDOW, STORED_MARGIN,
                           TIMESTAMP_LIMIT, Signing,
                           SigningError, load_key, now_timestamp)
from mock_autopilot.runner import MockAutopilot, MockConfig

KEY = hashlib.sha256(b"test signing links").digest()
OTHER_KEY = bytes(32 * [7])


def frame(msg: Any, *, key: bytes | None = None, timestamp: int | None = None,
          sysid: int = 245, compid: int = 190, link_id: int = 0) -> bytes:
    """One frame as pymavlink packs it: signed with key (at timestamp, default now), or not."""
    mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.link_id = link_id
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = now_timestamp() if timestamp is None else timestamp
    return bytes(msg.pack(mav))


def heartbeat() -> Any:
    return M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)


def arm() -> Any:
    return M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0,
                                          0, 0, 0)


def udp_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    return sock


def received_nothing(sock: socket.socket) -> bool:
    """Nothing waits in sock (loopback delivers as it sends: what was sent is there)."""
    try:
        sock.recv(65535)
    except BlockingIOError:
        return True
    return False


async def until(predicate: Callable[[], bool], timeout_s: float = 10.0) -> None:
    async with asyncio.timeout(timeout_s):
        while not predicate():
            await asyncio.sleep(0.005)  # polling what the endpoint counted


def handled(ep: Endpoint) -> int:
    """Frames the endpoint has dealt with: delivered, undecodable or rejected by signing."""
    n = ep.stats.received + ep.stats.bad_frames
    if ep.signing is not None:
        c = ep.signing.counters
        n += c.unsigned_rejected + c.bad_signature + c.replay
    return n


async def deliver(ep: Endpoint, sock: socket.socket, data: bytes) -> None:
    """Send one datagram to ep and wait until ep has dealt with it."""
    before = handled(ep)
    assert ep.local_address is not None
    sock.sendto(data, ("127.0.0.1", ep.local_address[1]))
    await until(lambda: handled(ep) > before)


async def mavlink_from(ep: Endpoint, kind: str, timeout_s: float = 10.0) -> Any:
    """The next message of kind that ep receives."""
    async with asyncio.timeout(timeout_s):
        while True:
            msg = await ep.recv()
            assert msg is not None, "closed"
            if msg.get_type() == kind:
                return msg


@pytest_asyncio.fixture
async def signed_link() -> AsyncIterator[tuple[Endpoint, socket.socket]]:
    """A signing udpin endpoint (PX4's allow-list) and a socket to send it frames from."""
    ep = await open_endpoint("udpin:127.0.0.1:0", source_system=1, source_component=1)
    ep.enable_signing(KEY)
    sock = udp_socket()
    yield ep, sock
    sock.close()
    ep.close()


def counts(ep: Endpoint) -> dict[str, int]:
    assert ep.signing is not None
    return ep.signing.counters.as_dict()


# -- 1. only good signatures make peers -------------------------------------------------------


@pytest.mark.asyncio
async def test_on_a_signing_link_unsigned_senders_are_not_peers(signed_link: Any) -> None:
    ep, intruder = signed_link
    await deliver(ep, intruder, frame(heartbeat()))  # on the allow-list: accepted, no peer
    await deliver(ep, intruder, frame(arm()))
    await deliver(ep, intruder, frame(heartbeat(), key=OTHER_KEY))
    await deliver(ep, intruder, b"\xfd\x09garbage")
    assert counts(ep)["unsigned_accepted"] == 1 and counts(ep)["bad_signature"] == 1
    assert ep.peers == {} and ep.peer is None
    assert not ep.send(heartbeat())  # nowhere to send: the intruder gets nothing
    client = udp_socket()
    try:
        await deliver(ep, client, frame(heartbeat(), key=KEY, sysid=250))
        assert ep.peers == {client.getsockname(): 250} and ep.peer == client.getsockname()
        await deliver(ep, intruder, frame(heartbeat()))  # it does not take the link back
        assert ep.peer == client.getsockname()
        assert ep.send(heartbeat())
        assert not received_nothing(client) and received_nothing(intruder)
    finally:
        client.close()


async def signed_mock_heartbeat(ep: Endpoint) -> None:
    """The mock's next HEARTBEAT reaches ep, signed."""
    beat = await mavlink_from(ep, "HEARTBEAT")
    assert beat.get_srcSystem() == 1 and beat.get_signed()


async def assert_served_alone(mock: MockAutopilot, ep: Endpoint,
                              intruder: socket.socket) -> None:
    """ep, answering each signed HEARTBEAT of the mock, keeps getting them and is its only
    peer; the intruder was never sent anything."""
    for _ in range(2):
        ep.send(heartbeat())
        await signed_mock_heartbeat(ep)
    assert mock.endpoint is not None and list(mock.endpoint.peers) == [ep.local_address]
    assert received_nothing(intruder)


async def _intrude(mock: MockAutopilot, intruder: socket.socket) -> None:
    """Unsigned datagrams to the mock, before anyone else speaks to it; waits until taken."""
    assert mock.endpoint is not None and mock.endpoint.signing is not None
    for data in (frame(heartbeat()), frame(arm()), frame(heartbeat(), sysid=1, compid=1),
                 b"\xfd\x09garbage"):
        intruder.sendto(data, ("127.0.0.1", mock.port))
    c = mock.endpoint.signing.counters
    await until(lambda: c.unsigned_accepted >= 2 and c.unsigned_rejected >= 1
                and mock.endpoint.stats.bad_frames >= 1)


@pytest.mark.asyncio
async def test_an_unsigned_sender_first_does_not_take_a_signed_mocks_listening_link() -> None:
    intruder = udp_socket()
    async with MockAutopilot(MockConfig(speed=5.0, signing_key=KEY)) as mock:
        await _intrude(mock, intruder)
        client = await open_endpoint(mock.url, source_system=245, source_component=190)
        client.enable_signing(KEY)
        try:
            await assert_served_alone(mock, client, intruder)
        finally:
            client.close()
    intruder.close()


@pytest.mark.asyncio
async def test_an_unsigned_sender_first_does_not_lock_a_signed_mocks_udpout_link() -> None:
    """``mock-autopilot --udp PORT --signing-key FILE``: it sends to PORT and locks onto the
    first peer that answers; an unsigned answer must not be that peer."""
    app = await open_endpoint("udpin:127.0.0.1:0", source_system=1, source_component=191)
    app.enable_signing(KEY)
    intruder = udp_socket()
    assert app.local_address is not None
    cfg = MockConfig(link=f"udpout:127.0.0.1:{app.local_address[1]}", lock_peer=True,
                     speed=5.0, signing_key=KEY)
    try:
        async with MockAutopilot(cfg) as mock:
            await _intrude(mock, intruder)
            app.drain_nowait()  # what came before the intruder spoke
            for _ in range(2):  # still sent to PORT: the intruder did not lock the link
                await signed_mock_heartbeat(app)
            await assert_served_alone(mock, app, intruder)  # the app answers: locked onto it
    finally:
        app.close()
        intruder.close()


# -- 2. a bounded peer table ----------------------------------------------------------------


@pytest.mark.asyncio
async def test_the_peer_table_keeps_the_senders_heard_last() -> None:
    ep = await open_endpoint("udpin:127.0.0.1:0", source_system=1, source_component=1,
                             multi_peer=True)
    senders = [udp_socket() for _ in range(PEERS_MAX + 24)]
    try:
        for k, sock in enumerate(senders):
            await deliver(ep, sock, frame(heartbeat(), sysid=1 + k))
        addrs = [s.getsockname() for s in senders]
        assert list(ep.peers) == addrs[-PEERS_MAX:]  # the first ones fell out, oldest first
        oldest = senders[-PEERS_MAX]
        await deliver(ep, oldest, frame(heartbeat(), sysid=99))  # heard again: kept
        newcomer = udp_socket()
        senders.append(newcomer)
        await deliver(ep, newcomer, frame(heartbeat()))
        assert len(ep.peers) == PEERS_MAX
        assert oldest.getsockname() in ep.peers and ep.peers[oldest.getsockname()] == 99
        assert addrs[-PEERS_MAX + 1] not in ep.peers  # the one silent for longest went
        assert ep.send(heartbeat())  # sent to the table only
        served = [not received_nothing(s) for s in senders]
        assert sum(served) == PEERS_MAX and not any(served[:-PEERS_MAX - 1])
    finally:
        for sock in senders:
            sock.close()
        ep.close()


@pytest.mark.asyncio
async def test_a_mock_flooded_with_senders_keeps_a_bounded_table() -> None:
    async with MockAutopilot(MockConfig(speed=5.0)) as mock:
        assert mock.endpoint is not None
        senders = [udp_socket() for _ in range(4 * PEERS_MAX)]
        try:
            for k, sock in enumerate(senders):
                sock.sendto(frame(heartbeat(), sysid=1 + k), ("127.0.0.1", mock.port))
            await until(lambda: mock.endpoint.stats.received >= len(senders))
            assert len(mock.endpoint.peers) == PEERS_MAX
        finally:
            for sock in senders:
                sock.close()


# -- 3. impossible timestamps and the rejection hint --------------------------------------------


@pytest.mark.parametrize("stored", [TIMESTAMP_LIMIT, TIMESTAMP_LIMIT - STORED_MARGIN, 1 << 64])
def test_an_impossible_stored_timestamp_is_refused_naming_the_file(tmp_path: Path,
                                                                   stored: int) -> None:
    stamp_file = tmp_path / "key.timestamp"
    stamp_file.write_text(f"{stored}\n")
    with pytest.raises(SigningError, match="48-bit") as exc:
        Signing(M.MAVLink(None, 1, 191), KEY, timestamp_file=stamp_file)
    assert str(stamp_file) in str(exc.value)
    assert stamp_file.read_text() == f"{stored}\n"  # left for the user to look at


def test_a_link_with_an_impossible_timestamp_file_does_not_open(tmp_path: Path) -> None:
    stamp_file = tmp_path / "key.timestamp"
    stamp_file.write_text(f"{TIMESTAMP_LIMIT}\n")
    ep = Endpoint(parse_url("udpin:127.0.0.1:0"), source_system=1, source_component=191)
    with pytest.raises(LinkError, match="48-bit") as exc:  # what the programs report
        ep.enable_signing(KEY, timestamp_file=stamp_file)
    assert isinstance(exc.value, SigningError) and ep.signing is None


def test_the_largest_usable_stored_timestamp_is_taken(tmp_path: Path) -> None:
    stamp_file = tmp_path / "key.timestamp"
    stored = TIMESTAMP_LIMIT - STORED_MARGIN - 2
    stamp_file.write_text(f"{stored}\n")
    signing = Signing(M.MAVLink(None, 1, 191), KEY, timestamp_file=stamp_file)
    assert signing.mav.signing.timestamp == TIMESTAMP_LIMIT - 2


def test_a_send_past_the_48_bits_raises_a_signing_error_not_struct_error() -> None:
    ep = Endpoint(parse_url("udpin:127.0.0.1:0"), source_system=1, source_component=191)
    ep.enable_signing(KEY)
    ep.mav.signing.timestamp = 1 << 64
    with pytest.raises(SigningError, match="48 bits"):
        ep.encode(heartbeat())
    ep.mav.signing.timestamp = TIMESTAMP_LIMIT - 1  # the last one a signature carries
    ep.encode(heartbeat())
    with pytest.raises(SigningError):
        ep.encode(heartbeat())


@pytest.mark.asyncio
async def test_setup_signing_with_an_impossible_timestamp_is_refused() -> None:
    async with MockAutopilot(MockConfig(speed=5.0)) as mock:
        gcs = await open_endpoint(mock.url, source_system=255, source_component=190)
        try:
            gcs.send(M.MAVLink_setup_signing_message(1, 1, list(KEY), (1 << 64) - 1))
            await until(lambda: mock.counters()["rejected_setup_signing"] >= 1)
            assert mock.endpoint is not None and mock.endpoint.signing is None
            gcs.send(M.MAVLink_setup_signing_message(1, 1, list(KEY), now_timestamp()))
            await until(lambda: mock.endpoint.signing is not None)
            gcs.enable_signing(KEY, unsigned_allowed=CLIENT_UNSIGNED_ALLOWED)
            gcs.drain_nowait()  # what came unsigned, before
            gcs.send(heartbeat())
            await signed_mock_heartbeat(gcs)
        finally:
            gcs.close()


@pytest.mark.asyncio
async def test_the_hint_says_every_frame_was_a_replay(tmp_path: Path) -> None:
    stamp_file = tmp_path / "key.timestamp"
    stamp_file.write_text(f"{now_timestamp() + 10**8}\n")  # a run whose clock was 1000 s ahead
    ep = await open_endpoint("udpin:127.0.0.1:0", source_system=1, source_component=191)
    signing = ep.enable_signing(KEY, timestamp_file=stamp_file)
    assert signing.rejection_hint() == ""
    sock = udp_socket()
    for _ in range(3):  # the autopilot signs with its clock: a minute and more behind ours
        await deliver(ep, sock, frame(heartbeat(), key=KEY, sysid=1, compid=1))
    assert counts(ep)["replay"] == 3 and ep.stats.received == 0
    hint = signing.rejection_hint()
    assert hint.startswith(" (3 messages were rejected as replays") and str(stamp_file) in hint
    await deliver(ep, sock, frame(arm()))
    hint = signing.rejection_hint()
    assert "1 unsigned and 0 badly signed messages were rejected" in hint and "replays" in hint
    sock.close()
    ep.close()


@pytest.mark.asyncio
async def test_the_hint_names_unsigned_and_badly_signed_frames(signed_link: Any) -> None:
    ep, sock = signed_link
    await deliver(ep, sock, frame(arm()))
    await deliver(ep, sock, frame(arm(), key=OTHER_KEY))
    assert ep.signing is not None
    assert ep.signing.rejection_hint() == (
        " (1 unsigned and 1 badly signed messages were rejected: does the autopilot sign, with "
        "this key?)")


# -- 4. key and timestamp files -------------------------------------------------------------


def write_key(path: Path, data: bytes, mode: int = 0o600) -> Path:
    path.write_bytes(data)
    path.chmod(mode)
    return path


def test_key_file_forms(tmp_path: Path) -> None:
    raw = bytes(random.Random(5).randrange(256) for _ in range(32))
    assert load_key(write_key(tmp_path / "raw.bin", raw)) == raw
    assert load_key(write_key(tmp_path / "hex", raw.hex().encode() + b"\n")) == raw
    assert load_key(write_key(tmp_path / "words", b"correct horse battery staple\n")) == \
        hashlib.sha256(b"correct horse battery staple").digest()  # MAVProxy's signing setup
    assert load_key(write_key(tmp_path / "explicit", b"passphrase:" + b"x" * 32 + b"\n")) == \
        hashlib.sha256(b"x" * 32).digest()
    assert load_key(write_key(tmp_path / "hex-phrase", b"passphrase:" + raw.hex().encode())) \
        == hashlib.sha256(raw.hex().encode()).digest()


@pytest.mark.parametrize("data", [b"p" * 32, b"a 31-character passphrase here!\n"])
def test_32_bytes_of_text_are_ambiguous(tmp_path: Path, data: bytes) -> None:
    assert len(data) == 32
    path = write_key(tmp_path / "key", data)
    with pytest.raises(SigningError, match="raw key or a passphrase") as exc:
        load_key(path)
    assert str(path) in str(exc.value)


@pytest.mark.parametrize("data, needle", [(b"", "empty"), (b"passphrase:\n", "no passphrase"),
                                          (b"\xff" * 31, "binary")])
def test_unusable_key_files_name_the_file(tmp_path: Path, data: bytes, needle: str) -> None:
    path = write_key(tmp_path / "key", data)
    with pytest.raises(SigningError, match=needle) as exc:
        load_key(path)
    assert str(path) in str(exc.value)


@pytest.fixture
def signing_log(caplog: pytest.LogCaptureFixture) -> Iterator[pytest.LogCaptureFixture]:
    with caplog.at_level(logging.WARNING, logger="mavio.signing"):
        yield caplog


def test_a_key_others_can_read_is_reported(tmp_path: Path,
                                           signing_log: pytest.LogCaptureFixture) -> None:
    private = write_key(tmp_path / "private", b"correct horse battery staple\n", 0o600)
    load_key(private)
    assert signing_log.messages == []
    shared = write_key(tmp_path / "shared", b"correct horse battery staple\n", 0o640)
    load_key(shared)
    assert len(signing_log.messages) == 1
    assert str(shared) in signing_log.messages[0] and "0640" in signing_log.messages[0]


@pytest.mark.parametrize("text", ["", "12x4\n", "-5\n"])
def test_a_corrupt_timestamp_file_is_reported(tmp_path: Path, text: str,
                                              signing_log: pytest.LogCaptureFixture) -> None:
    stamp_file = tmp_path / "key.timestamp"
    stamp_file.write_text(text)
    signing = Signing(M.MAVLink(None, 1, 191), KEY, timestamp_file=stamp_file)
    assert len(signing.warnings) == 1 and "corrupt" in signing.warnings[0]
    assert str(stamp_file) in signing_log.text


def test_a_timestamp_file_that_cannot_be_written_is_reported_once(
        tmp_path: Path, signing_log: pytest.LogCaptureFixture) -> None:
    stamp_file = tmp_path / "key.timestamp"
    stamp_file.write_text(f"{now_timestamp()}\n")
    (tmp_path / "key.timestamp.tmp").mkdir()  # where it is written first: taken (even for root)
    signing = Signing(M.MAVLink(None, 1, 191), KEY, timestamp_file=stamp_file)
    assert signing.warnings == []
    signing.save()
    signing.save()
    assert len(signing.warnings) == 1 and "cannot write" in signing.warnings[0]
    assert len(signing_log.messages) == 1 and str(stamp_file) in signing_log.messages[0]


def test_the_saved_timestamp_is_read_back(tmp_path: Path) -> None:
    stamp_file = tmp_path / "key.timestamp"
    first = Signing(M.MAVLink(None, 1, 191), KEY, timestamp_file=stamp_file)
    first.mav.signing.timestamp += 12345
    first.save()
    assert int(stamp_file.read_text()) == first.mav.signing.timestamp
    second = Signing(M.MAVLink(None, 1, 191), KEY, timestamp_file=stamp_file)
    assert second.mav.signing.timestamp >= first.mav.signing.timestamp + STORED_MARGIN
    assert second.warnings == [] and list(tmp_path.iterdir()) == [stamp_file]


# -- 5. the replay checks, frame by frame ---------------------------------------------------


@pytest.mark.asyncio
async def test_a_frame_sent_again_is_a_replay(signed_link: Any) -> None:
    ep, sock = signed_link
    t = now_timestamp()
    first = frame(arm(), key=KEY, timestamp=t)
    await deliver(ep, sock, first)
    assert ep.stats.received == 1 and counts(ep)["signed_accepted"] == 1
    await deliver(ep, sock, first)  # the same timestamp again
    await deliver(ep, sock, frame(arm(), key=KEY, timestamp=t - 1))  # an older one
    assert ep.stats.received == 1
    assert counts(ep)["replay"] == 2 and counts(ep)["bad_signature"] == 0
    await deliver(ep, sock, frame(arm(), key=KEY, timestamp=t + 1))
    assert ep.stats.received == 2 and counts(ep)["signed_accepted"] == 2
    got = ep.drain_nowait()
    assert [m.get_type() for m in got] == ["COMMAND_LONG"] * 2 and all(m.get_signed() for m in got)


@pytest.mark.asyncio
async def test_a_bad_signature_on_a_new_stream_does_not_open_it(signed_link: Any) -> None:
    ep, sock = signed_link
    t = now_timestamp()
    await deliver(ep, sock, frame(arm(), key=OTHER_KEY, timestamp=t + 10**6))  # forged, ahead
    assert counts(ep)["bad_signature"] == 1 and ep.stats.received == 0
    await deliver(ep, sock, frame(arm(), key=KEY, timestamp=t))
    assert ep.stats.received == 1 and counts(ep)["replay"] == 0


@pytest.mark.asyncio
async def test_a_bad_signature_does_not_move_a_streams_timestamp(signed_link: Any) -> None:
    ep, sock = signed_link
    t = now_timestamp()
    await deliver(ep, sock, frame(arm(), key=KEY, timestamp=t))
    await deliver(ep, sock, frame(arm(), key=OTHER_KEY, timestamp=t + 10**6))  # forged, ahead
    await deliver(ep, sock, frame(arm(), key=KEY, timestamp=t + 1))
    assert ep.stats.received == 2
    assert counts(ep)["bad_signature"] == 1 and counts(ep)["replay"] == 0


@pytest.mark.asyncio
async def test_a_new_stream_more_than_a_minute_old_is_a_replay(signed_link: Any) -> None:
    ep, sock = signed_link
    ours = ep.mav.signing.timestamp  # the clock's at start, and no frame has raised it
    await deliver(ep, sock, frame(arm(), key=KEY, timestamp=ours - NEW_STREAM_WINDOW - 10**5,
                                  sysid=10))
    assert ep.stats.received == 0
    assert counts(ep)["replay"] == 1 and counts(ep)["bad_signature"] == 0
    await deliver(ep, sock, frame(arm(), key=KEY, timestamp=ours - NEW_STREAM_WINDOW + 10**5,
                                  sysid=11))  # within the minute: a new stream
    assert ep.stats.received == 1 and counts(ep)["signed_accepted"] == 1
