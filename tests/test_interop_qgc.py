"""Interop: QGroundControl's connect sequence, scripted with pymavlink from its source
(src/Vehicle/InitialConnectStateMachine.cc and the managers it starts), against the mock's GCS
link. Each request must be answered within 1 s of wall time (shorter than QGC's own command and
transfer timeouts), so QGC connects with no timeout and no fallback:

1. REQUEST_MESSAGE AUTOPILOT_VERSION (to component 1): ACK and the message, with the
   capabilities QGC then relies on (MAVLink 2, mission INT, fence, rally);
2. REQUEST_MESSAGE PROTOCOL_VERSION: ACK and the message (else QGC falls back to MAVLink 1);
3. REQUEST_MESSAGE COMPONENT_METADATA and AVAILABLE_MODES: an ACK (QGC moves on after a refusal);
4. PARAM_REQUEST_LIST: every parameter, indices 0 to count - 1;
5. MISSION_REQUEST_LIST for the mission, the fence and the rally points, each downloaded item by
   item and closed with MISSION_ACK;
6. then what QGC asks for while connected: HOME_POSITION, and SET_MESSAGE_INTERVAL on its link.
"""

from __future__ import annotations

import asyncio
import math

import pytest
from pymavlink.dialects.v20 import common as M
from test_mock_links import Client, until
from test_mock_mission import fence_circle, item, upload, waypoints

from mavio import open_endpoint
from mavio.messages import MAVLINK_MSG_ID_PROTOCOL_VERSION
from mock_autopilot.params import PARAMS
from mock_autopilot.runner import LinkSpec, MockAutopilot, MockConfig

QGC_IDS = (255, 190)
ANSWER_S = 1.0  #: QGC retries a command after 1.2 s and a mission transfer item after 1.5 s
COMPONENT_METADATA, AVAILABLE_MODES = 397, 435


async def answered(c: Client, kind: str, pred: object = None, after: float = 0.0) -> object:
    """The first message of kind (for which pred holds) since after, within ANSWER_S."""
    def found() -> object:
        return next((m for t, m in c.got if t >= after and m.get_type() == kind
                     and (pred is None or pred(m))), None)  # type: ignore[operator]
    try:
        await until(lambda: found() is not None, timeout_s=ANSWER_S)
    except TimeoutError:
        raise AssertionError(f"QGC would time out: no {kind} within {ANSWER_S} s") from None
    return found()


async def request_message(c: Client, msg_id: int) -> int:
    """REQUEST_MESSAGE to the autopilot; returns the ACK's result."""
    t = asyncio.get_running_loop().time()
    c.ep.send(M.MAVLink_command_long_message(1, M.MAV_COMP_ID_AUTOPILOT1,
                                             M.MAV_CMD_REQUEST_MESSAGE, 0, msg_id,
                                             0, 0, 0, 0, 0, 0))
    ack = await answered(c, "COMMAND_ACK", lambda m: m.command == M.MAV_CMD_REQUEST_MESSAGE
                         and m.target_system == QGC_IDS[0], after=t)
    return int(ack.result)  # type: ignore[attr-defined]


async def download(c: Client, mission_type: int) -> list[object]:
    """QGC's PlanManager download: REQUEST_LIST, COUNT, REQUEST_INT per item, ACK."""
    loop = asyncio.get_running_loop()
    t = loop.time()
    c.ep.send(M.MAVLink_mission_request_list_message(1, 1, mission_type))
    count = await answered(c, "MISSION_COUNT", lambda m: m.mission_type == mission_type, t)
    items = []
    for seq in range(count.count):  # type: ignore[attr-defined]
        t = loop.time()
        c.ep.send(M.MAVLink_mission_request_int_message(1, 1, seq, mission_type))
        items.append(await answered(c, "MISSION_ITEM_INT", lambda m, s=seq: m.seq == s
                                    and m.mission_type == mission_type, t))
    c.ep.send(M.MAVLink_mission_ack_message(1, 1, M.MAV_MISSION_ACCEPTED, mission_type))
    return items


@pytest.mark.asyncio
async def test_qgroundcontrols_connect_sequence_is_answered_with_no_timeout() -> None:
    gcs = LinkSpec("udpin:127.0.0.1:0", "gcs")
    async with MockAutopilot(MockConfig(link="udpin:127.0.0.1:0", extra_links=(gcs,))) as mock:
        # a previous session left a plan on the vehicle: 2 waypoints, a fence, a rally point
        planner = Client(await open_endpoint(f"udpout:127.0.0.1:{mock.link_port(0)}",
                                             source_system=254, source_component=190))
        wps = waypoints(2)
        lat, lon, _ = wps[0]
        try:
            assert await upload(planner, [item(k, *w) for k, w in enumerate(wps)]) == 0
            assert await upload(planner, [fence_circle(0, 0.0, 0.0, 50.0)], 1) == 0
            assert await upload(planner, [item(0, lat, lon, 10.0, M.MAV_CMD_NAV_RALLY_POINT,
                                               mission_type=2)], 2) == 0
        finally:
            await planner.close()
        c = Client(await open_endpoint(f"udpout:127.0.0.1:{mock.link_port(1)}",
                                       source_system=QGC_IDS[0], source_component=QGC_IDS[1]))
        try:
            await answered(c, "HEARTBEAT", lambda m: m.autopilot == M.MAV_AUTOPILOT_PX4)
            # 1. the autopilot's version and capabilities
            t = asyncio.get_running_loop().time()
            assert await request_message(c, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == \
                M.MAV_RESULT_ACCEPTED
            version = await answered(c, "AUTOPILOT_VERSION", after=t)
            caps = version.capabilities  # type: ignore[attr-defined]
            for cap in (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2, M.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
                        M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE,
                        M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY,
                        M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT):
                assert caps & cap, cap
            assert version.flight_sw_version >> 24 == 1  # type: ignore[attr-defined]
            # 2. the protocol version: MAVLink 2
            t = asyncio.get_running_loop().time()
            assert await request_message(c, MAVLINK_MSG_ID_PROTOCOL_VERSION) == \
                M.MAV_RESULT_ACCEPTED
            proto = await answered(c, "PROTOCOL_VERSION", after=t)
            assert proto.max_version == 200 and proto.min_version == 100  # type: ignore[attr-defined]
            # 3. component metadata and standard modes: refused at once, and QGC moves on
            for msg_id in (COMPONENT_METADATA, AVAILABLE_MODES):
                assert await request_message(c, msg_id) in (M.MAV_RESULT_DENIED,
                                                            M.MAV_RESULT_UNSUPPORTED)
            # 4. the parameters, all of them
            t = asyncio.get_running_loop().time()
            c.ep.send(M.MAVLink_param_request_list_message(1, M.MAV_COMP_ID_AUTOPILOT1))
            first = await answered(c, "PARAM_VALUE", after=t)
            n = first.param_count  # type: ignore[attr-defined]
            assert n == len(PARAMS)

            def indices() -> set[int]:
                return {m.param_index for s, m in c.got if s >= t
                        and m.get_type() == "PARAM_VALUE"}
            await until(lambda: indices() == set(range(n)), timeout_s=3.0)
            # 5. the mission, the fence and the rally points, as stored
            mission = await download(c, 0)
            assert [round(m.x * 1e-7, 6) for m in mission] == [round(w[0], 6) for w in wps]  # type: ignore[attr-defined]
            fence = await download(c, 1)
            assert [m.command for m in fence] == [M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION]  # type: ignore[attr-defined]
            assert fence[0].param1 == pytest.approx(50.0)  # type: ignore[attr-defined]
            rally = await download(c, 2)
            assert [m.command for m in rally] == [M.MAV_CMD_NAV_RALLY_POINT]  # type: ignore[attr-defined]
            # 6. connected: the home position on request, and a stream rate on its link
            t = asyncio.get_running_loop().time()
            assert await request_message(c, M.MAVLINK_MSG_ID_HOME_POSITION) == \
                M.MAV_RESULT_ACCEPTED
            home = await answered(c, "HOME_POSITION", after=t)
            assert math.isclose(home.latitude * 1e-7, mock.config.home.lat_deg,  # type: ignore[attr-defined]
                                abs_tol=1e-6)
            t = asyncio.get_running_loop().time()
            c.ep.send(M.MAVLink_command_long_message(
                1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, M.MAVLINK_MSG_ID_ATTITUDE, 50000,
                0, 0, 0, 0, 0))
            ack = await answered(c, "COMMAND_ACK", lambda m: m.command ==
                                 M.MAV_CMD_SET_MESSAGE_INTERVAL, after=t)
            assert ack.result == M.MAV_RESULT_ACCEPTED  # type: ignore[attr-defined]
            assert mock.links[1].streams.interval_us(M.MAVLINK_MSG_ID_ATTITUDE) == 50000
            assert mock.counters()["bad_frames"] == 0
        finally:
            await c.close()
