"""The mock's links as PX4 SITL's: the onboard and GCS links by default (with -i offsets), each
with its own streams and peers, forwarding between them, and a GCS beside an offboard app."""

from __future__ import annotations

import asyncio
import contextlib
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as M
from test_offboard_app import Harness

from mavio import open_endpoint
from mavio.px4 import PX4_ONBOARD_RATES_HZ, PX4_SITL_GCS_RATES_HZ
from mock_autopilot import cli
from mock_autopilot.runner import LinkSpec, MockAutopilot, MockConfig
from trajectories import Helix

GCS_IDS = (255, 190)  #: QGroundControl's system and component


def config(*argv: str) -> MockConfig:
    parser = cli.build_parser()
    return cli.build_config(parser.parse_args(list(argv)), parser)


def test_the_links_are_px4_sitls_by_default_with_instance_offsets() -> None:
    c = config()
    assert (c.link, c.link_local_port, c.lock_peer) == ("udpout:127.0.0.1:14540", 14580, True)
    assert c.extra_links == (LinkSpec("udpout:127.0.0.1:14550", "gcs", 18570),)
    c = config("-i", "3")
    assert (c.link, c.link_local_port, c.sysid) == ("udpout:127.0.0.1:14543", 14583, 4)
    assert c.extra_links == (LinkSpec("udpout:127.0.0.1:14550", "gcs", 18573),)
    c = config("--udp", "14600")  # one link, as before
    assert (c.link, c.extra_links) == ("udpout:127.0.0.1:14600", ())
    c = config("--link", "udpin:0.0.0.0:14540", "--link", "tcpin:127.0.0.1:5760=gcs",
               "--link", "udpout:127.0.0.1:14551")
    assert c.link == "udpin:0.0.0.0:14540"
    assert [(x.url, x.mode) for x in c.extra_links] == [
        ("tcpin:127.0.0.1:5760", "gcs"), ("udpout:127.0.0.1:14551", "normal")]


@pytest.mark.parametrize("argv, needle", [
    (["--link", "udpin:127.0.0.1:1=fast"], "link mode"),
    (["--link", "pigeon:1"], "pigeon"),
    (["--link", "udpin:127.0.0.1:1=normal"], "the first link is the onboard link"),
    (["--instance", "256"], "--instance"),
])
def test_bad_links_exit_2_naming_the_argument(argv: list[str], needle: str,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        config(*argv)
    assert exc.value.code == 2 and needle in capsys.readouterr().err


class Client:
    """A MAVLink client on one link: sends heartbeats, records what arrives (wall time)."""

    def __init__(self, ep: Any) -> None:
        self.ep = ep
        self.got: list[tuple[float, Any]] = []
        self.task = asyncio.create_task(self._run())

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        beat = 0.0
        while True:
            if loop.time() - beat > 0.5:
                beat = loop.time()
                self.ep.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS,
                                                         M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
            with contextlib.suppress(TimeoutError):
                msg = await self.ep.recv(timeout_s=0.1)
                if msg is None:
                    return
                self.got.append((loop.time(), msg))

    def seen(self, kind: str, src: tuple[int, int] | None = None, after: float = 0.0) -> int:
        return sum(1 for t, m in self.got if m.get_type() == kind and t >= after and (
            src is None or (m.get_srcSystem(), m.get_srcComponent()) == src))

    async def close(self) -> None:
        self.task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self.task
        self.ep.close()


async def until(predicate: Any, timeout_s: float = 20.0) -> None:
    async with asyncio.timeout(timeout_s):
        while not predicate():
            await asyncio.sleep(0.02)  # polling what the clients recorded


@pytest.mark.asyncio
async def test_a_gcs_and_an_offboard_app_fly_together_each_on_its_link(tmp_path: Path) -> None:
    gcs_link = LinkSpec("udpin:127.0.0.1:0", "gcs")
    async with Harness(tmp_path, mock={"extra_links": (gcs_link,)},
                       trajectory=Helix(), duration_s=12.0) as h:
        gcs = Client(await open_endpoint(f"udpout:127.0.0.1:{h.mock.link_port(1)}",
                                         source_system=GCS_IDS[0],
                                         source_component=GCS_IDS[1]))
        try:
            # the GCS asks for the autopilot version on its link, and gets it there
            gcs.ep.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                                       M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                                       0, 0, 0, 0, 0, 0))
            await until(lambda: gcs.seen("AUTOPILOT_VERSION") and gcs.seen("COMMAND_ACK"))
            onboard, gcs_streams = h.mock.links[0].streams, h.mock.links[1].streams

            def changed() -> bool:  # a stream of the onboard link off its default
                default = {m: round(1e6 / hz) for m, hz in PX4_ONBOARD_RATES_HZ.items()}
                return any(onboard.interval_us(m) != default.get(m, 0) for m in onboard.streams)

            # the app (a dedicated link) sets the rates it wants on its link ...
            await until(changed, timeout_s=30.0)
            # ... and the GCS link keeps its own
            for m, hz in PX4_SITL_GCS_RATES_HZ.items():
                assert gcs_streams.interval_us(m) == round(1e6 / hz), m
            result = await h.result()
            assert result.ok and result.summary["landed"], result.reason
            # on the autopilot's clock (lockstepped: ours says how fast the pair went)
            timed = [(m.time_boot_ms * 1e-3, m) for _, m in gcs.got
                     if (m.get_srcSystem(), m.get_srcComponent()) == (1, 1)
                     and hasattr(m, "time_boot_ms")]
            sim0, sim1 = timed[0][0], timed[-1][0]
            quarter = (sim1 - sim0) / 4
            for k in range(4):  # the GCS saw the vehicle throughout the flight
                t0 = sim0 + k * quarter
                kinds = {m.get_type() for t, m in timed if t0 <= t < t0 + quarter}
                assert {"LOCAL_POSITION_NED", "ATTITUDE"} <= kinds, (k, kinds)
            # and its 1 Hz heartbeat (which carries no time) all along
            assert gcs.seen("HEARTBEAT", src=(1, 1)) >= 0.8 * (sim1 - sim0)
            # forwarding (PX4 -f): the app's heartbeats reach the GCS, the GCS's reach the app
            assert gcs.seen("HEARTBEAT", src=h.app_ids) > 0
            assert h.mock.handlers is not None
            # and the GCS link carried its own rates: ATTITUDE at 50 Hz, not the app's choice
            att_s = [t for t, m in timed if m.get_type() == "ATTITUDE"]
            att_hz = (len(att_s) - 1) / (att_s[-1] - att_s[0])
            assert 40.0 < att_hz < 60.0, att_hz
        finally:
            await gcs.close()


@pytest.mark.asyncio
async def test_two_peers_on_one_link_both_get_the_telemetry() -> None:
    async with MockAutopilot(MockConfig(speed=2.0)) as mock:
        a = Client(await open_endpoint(mock.url, source_system=255, source_component=190))
        b = Client(await open_endpoint(mock.url, source_system=254, source_component=191))
        try:
            await until(lambda: a.seen("HEARTBEAT") and b.seen("HEARTBEAT"))
            t = asyncio.get_running_loop().time()
            await until(lambda: a.seen("ATTITUDE", after=t) > 20
                        and b.seen("ATTITUDE", after=t) > 20)
            assert set(mock.endpoint.peers.values()) == {254, 255}
        finally:
            await a.close()
            await b.close()


@pytest.mark.asyncio
async def test_a_command_for_a_component_heard_on_another_link_is_forwarded_not_failed(
        ) -> None:
    """PX4's MavlinkReceiver::handle_message_command_both answers a command for another target
    FAILED only when no other forwarding link has heard that component
    (Mavlink::component_was_seen); for one that was heard it stays silent and forwards the
    command, whose target answers."""
    gcs_link = LinkSpec("udpin:127.0.0.1:0", "gcs")
    async with MockAutopilot(MockConfig(speed=2.0, extra_links=(gcs_link,))) as mock:
        app = Client(await open_endpoint(mock.url, source_system=245, source_component=190))
        # a second vehicle (system 2) and a camera of ours (1/100) behind the GCS link
        other = Client(await open_endpoint(f"udpout:127.0.0.1:{mock.link_port(1)}",
                                           source_system=2, source_component=1))
        camera = Client(await open_endpoint(f"udpout:127.0.0.1:{mock.link_port(1)}",
                                            source_system=1, source_component=100))
        try:
            await until(lambda: app.seen("HEARTBEAT", src=(1, 1))
                        and other.seen("HEARTBEAT", src=(1, 1))
                        and camera.seen("HEARTBEAT", src=(1, 1)))
            await until(lambda: {(2, 1), (1, 100)} <= mock.links[1].seen)

            def acks(command: int) -> list[Any]:
                return [m for _, m in app.got if m.get_type() == "COMMAND_ACK"
                        and m.command == command and (m.get_srcSystem(),
                                                      m.get_srcComponent()) == (1, 1)]

            for target, command in (((2, 1), M.MAV_CMD_COMPONENT_ARM_DISARM),
                                    ((1, 100), M.MAV_CMD_DO_DIGICAM_CONTROL),
                                    ((2, 0), M.MAV_CMD_DO_SET_SERVO)):
                app.ep.send(M.MAVLink_command_long_message(*target, command, 0, 1, 0, 0, 0, 0,
                                                           0, 0))
                receiver = camera if target == (1, 100) else other
                await until(lambda: any(m.get_type() == "COMMAND_LONG" and m.command == command
                                        for _, m in receiver.got))  # forwarded to it
                t = asyncio.get_running_loop().time()
                await until(lambda: asyncio.get_running_loop().time() > t + 0.5)
                assert acks(command) == [], target  # and not answered by the autopilot
            # never heard anywhere: answered FAILED, as before
            app.ep.send(M.MAVLink_command_long_message(3, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                       1, 0, 0, 0, 0, 0, 0))
            await until(lambda: len(acks(M.MAV_CMD_COMPONENT_ARM_DISARM)) == 1)
            assert acks(M.MAV_CMD_COMPONENT_ARM_DISARM)[0].result == M.MAV_RESULT_FAILED
            assert not mock.vehicle.armed
        finally:
            for c in (app, other, camera):
                await c.close()
