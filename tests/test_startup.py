"""Start-up: the command lines answer --help without loading what only a run needs.

A behaviour test, not a timing test: which modules a fresh interpreter has loaded after
``--help``.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

HEAVY = ("control", "scipy", "matplotlib")

_PROBE = """
import json, sys
from {module} import main
try:
    main({argv!r})
except SystemExit:
    pass
print(json.dumps(sorted({{m.split(".")[0] for m in sys.modules}})))
"""


def _loaded_after(module: str, argv: list[str]) -> set[str]:
    out = subprocess.run([sys.executable, "-c", _PROBE.format(module=module, argv=argv)],
                         capture_output=True, text=True, timeout=60, check=True)
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


@pytest.mark.parametrize("argv", [["--help"], ["study", "--help"], ["compare", "--help"],
                                  ["identify", "--help"], ["campaign", "--help"]])
def test_offboard_help_loads_no_science_stack(argv: list[str]) -> None:
    loaded = _loaded_after("offboard.cli", argv)
    assert not loaded & set(HEAVY), f"offboard {' '.join(argv)} loaded {loaded & set(HEAVY)}"


def test_offboard_bad_argument_loads_no_science_stack() -> None:
    loaded = _loaded_after("offboard.cli", ["--speed", "-1"])
    assert not loaded & set(HEAVY)


def test_mock_help_loads_no_science_stack() -> None:
    loaded = _loaded_after("mock_autopilot.cli", ["--help"])
    assert not loaded & set(HEAVY), f"mock-autopilot --help loaded {loaded & set(HEAVY)}"


def test_mock_help_lists_the_shipped_scenarios() -> None:
    from mock_autopilot import cli
    from mock_autopilot.scenario import shipped_scenarios
    assert cli._shipped_scenario_names() == shipped_scenarios()
    text = cli.build_parser().format_help()
    for name in shipped_scenarios():
        assert name in text


@pytest.mark.asyncio
@pytest.mark.parametrize("on_contact", [True, False])
async def test_mock_streams_on_contact_heartbeat_only_until_the_client_speaks(
        on_contact: bool) -> None:
    import asyncio

    from pymavlink.dialects.v20 import common as M

    from mavio import open_endpoint
    from mock_autopilot.runner import MockAutopilot, MockConfig
    client = await open_endpoint("udpin:127.0.0.1:0", source_system=245, source_component=190)
    assert client.local_address is not None
    config = MockConfig(link=f"udpout:127.0.0.1:{client.local_address[1]}", lock_peer=True,
                        speed=10.0, streams_on_contact=on_contact)
    try:
        async with MockAutopilot(config) as mock:
            async with asyncio.timeout(30.0):
                while mock.sim_time_s < 3.0:  # three heartbeats' worth of simulated time
                    await asyncio.sleep(0.01)
            before = {m.get_type() for m in client.drain_nowait() if m is not None}
            if not on_contact:  # PX4: every stream from boot
                assert {"HEARTBEAT", "ODOMETRY", "ATTITUDE"} <= before
                return
            # the heartbeat, and the loop's own slow messages, none of the streams
            assert "HEARTBEAT" in before
            assert before <= {"HEARTBEAT", "MISSION_CURRENT", "STATUSTEXT"}
            client.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER,
                                                    M.MAV_AUTOPILOT_INVALID, 0, 0,
                                                    M.MAV_STATE_ACTIVE, 3))
            contact_s = mock.sim_time_s
            seen: dict[str, float] = {}
            async with asyncio.timeout(30.0):
                while not {"ODOMETRY", "HEARTBEAT", "SYS_STATUS"} <= seen.keys():
                    msg = await client.recv()
                    seen.setdefault(msg.get_type(), mock.sim_time_s)
            # the streams start at the contact, all at once, and not a second later
            assert seen["ODOMETRY"] - contact_s < 0.5
    finally:
        client.close()
