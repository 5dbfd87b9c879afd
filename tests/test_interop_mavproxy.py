"""Interop: MAVProxy (headless) against the mock: it connects, sees a PX4 vehicle and lists its
parameters; it loads and lists a mission and a fence, sets and fetches a parameter and changes
modes.

MAVProxy runs as a subprocess listening where the mock sends (as it would for PX4 SITL's GCS
link), with only the modules each test needs, and is driven as a user drives it: commands typed
on its stdin, its output read line by line.
"""

from __future__ import annotations

import asyncio
import importlib.util
import os
import signal
import socket
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from mavio import Px4Mode
from mock_autopilot.params import PARAMS
from mock_autopilot.runner import MockAutopilot, MockConfig

MAVPROXY = Path(sys.executable).with_name("mavproxy.py")
if importlib.util.find_spec("MAVProxy") is None or not MAVPROXY.exists():
    pytest.skip("MAVProxy is not installed (pip install MAVProxy)", allow_module_level=True)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


#: Each step's wait: a bound on a hang, never on speed (it was one 60 s bound on a whole test).
#: A whole test took 3-6 s here (2 cores, shared), most of it MAVProxy's start-up (its imports)
#: and the parameter list; with the test and MAVProxy on one core beside a busy process, 5-11 s.
#: A step that has not happened in this long is not going to.
STEP_TIMEOUT_S = 120.0


async def _line_with(stream: asyncio.StreamReader, text: str, seen: list[str]) -> str:
    try:
        async with asyncio.timeout(STEP_TIMEOUT_S):
            while line := (await stream.readline()).decode(errors="replace"):
                seen.append(line)
                if text in line:
                    return line
    except TimeoutError:
        raise AssertionError(f"MAVProxy did not print {text!r} in {STEP_TIMEOUT_S:.0f} s: "
                             f"{''.join(seen)}") from None
    raise AssertionError(f"MAVProxy exited before printing {text!r}: {''.join(seen)}")


async def _until(predicate: Callable[[], bool], what: str, seen: list[str]) -> None:
    """Poll the mock's state until it shows what MAVProxy was told to do."""
    try:
        async with asyncio.timeout(STEP_TIMEOUT_S):
            while not predicate():
                await asyncio.sleep(0.05)  # the mock's handlers run in this loop
    except TimeoutError:
        raise AssertionError(f"the mock did not see {what} in {STEP_TIMEOUT_S:.0f} s; MAVProxy "
                             f"printed: {''.join(seen)}") from None


async def _stop(proc: asyncio.subprocess.Process) -> None:
    """SIGINT, as a user quits MAVProxy; killed if it does not exit within 15 s."""
    if proc.returncode is None:
        proc.send_signal(signal.SIGINT)
        try:
            async with asyncio.timeout(15):
                await proc.wait()
        except TimeoutError:
            proc.kill()
            await proc.wait()


@pytest.mark.asyncio
async def test_mavproxy_connects_and_lists_the_parameters(tmp_path: Path) -> None:
    port = _free_udp_port()
    proc = await asyncio.create_subprocess_exec(
        sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{port}", "--non-interactive",
        f"--state-basedir={tmp_path}", "--default-modules=param,mode", cwd=tmp_path,
        stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.STDOUT)
    mock = MockAutopilot(MockConfig(link=f"udpout:127.0.0.1:{port}", lock_peer=True, speed=2.0))
    seen: list[str] = []
    try:
        assert proc.stdout is not None
        await mock.start()
        await _line_with(proc.stdout, "Detected vehicle 1:1", seen)
        line = await _line_with(proc.stdout, "Received", seen)
        await _line_with(proc.stdout, "Saved", seen)
        assert f"Received {len(PARAMS)} parameters" in line, line
    finally:
        await mock.stop()
        await _stop(proc)
    saved = {}
    for row in (tmp_path / "mav.parm").read_text().splitlines():
        name, value = row.split()[:2]
        saved[name] = float(value)
    assert set(saved) == {d.name for d in PARAMS}
    assert saved["COM_OF_LOSS_T"] == 1.0 and saved["MAV_SYS_ID"] == 1  # ints decoded byte-wise
    assert any("LOITER" in s for s in seen)  # PX4 AUTO.LOITER, decoded by MAVProxy


@pytest.mark.asyncio
async def test_mavproxy_missions_fences_parameters_and_modes(tmp_path: Path) -> None:
    """wp load and wp list of 4 waypoints, fence load and fence list of a circle, param set and
    param fetch, mode changes: each seen on the mock and in MAVProxy's output."""
    from test_mock_mission import HOME, waypoints
    wps = waypoints()
    rows = ["QGC WPL 110"] + ["\t".join(map(str, [k, 0, 3, 16, 0, 1.0, 0, 0, f"{lat:.7f}",
                                                  f"{lon:.7f}", alt, 1]))
                              for k, (lat, lon, alt) in enumerate(wps)]
    (tmp_path / "m.txt").write_text("\n".join(rows) + "\n")
    circle = [0, 0, 0, 5003, 30.0, 0, 0, 0, f"{HOME.lat_deg:.7f}", f"{HOME.lon_deg:.7f}", 0, 1]
    (tmp_path / "f.txt").write_text("QGC WPL 110\n" + "\t".join(map(str, circle)) + "\n")
    port = _free_udp_port()
    proc = await asyncio.create_subprocess_exec(  # interactive: commands on its stdin
        sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{port}",
        f"--state-basedir={tmp_path}", "--default-modules=param,mode,wp,fence,cmdlong",
        cwd=tmp_path, env={**os.environ, "PYTHONUNBUFFERED": "1"}, stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.STDOUT)
    mock = MockAutopilot(MockConfig(link=f"udpout:127.0.0.1:{port}", lock_peer=True, speed=2.0))
    seen: list[str] = []
    try:
        assert proc.stdout is not None and proc.stdin is not None
        await mock.start()
        assert mock.handlers is not None
        store = mock.handlers.mission

        async def say(command: bytes) -> None:  # a line typed at MAVProxy's prompt
            assert proc.stdin is not None
            proc.stdin.write(command)
            await proc.stdin.drain()
        await _line_with(proc.stdout, "Detected vehicle 1:1", seen)
        await _line_with(proc.stdout, "Received", seen)  # its parameter list, to set one
        await say(f"wp load {tmp_path / 'm.txt'}\n".encode())
        await _line_with(proc.stdout, "Loaded 4 waypoints", seen)
        # the upload ends on the mock's MISSION_ACK
        await _until(lambda: len(store.mission) >= 4, "4 waypoints", seen)
        await say(b"wp list\n")
        await _line_with(proc.stdout, "Saved 4 waypoints", seen)
        # the fence: uploaded, enforced, and listed back
        await say(f"fence load {tmp_path / 'f.txt'}\n".encode())
        await _line_with(proc.stdout, "Loaded 1 fence items", seen)
        await _until(lambda: len(mock.vehicle.geofence.zones) >= 1, "the fence", seen)
        assert mock.vehicle.geofence.zones[0].radius_m == pytest.approx(30.0)
        await say(b"fence list\n")
        await _line_with(proc.stdout, "Saved fence items", seen)
        # a parameter set, then fetched back
        await say(b"param set MPC_XY_CRUISE 7.5\n")
        await _until(lambda: mock.params.get("MPC_XY_CRUISE") == pytest.approx(7.5),
                     "PARAM_SET MPC_XY_CRUISE 7.5", seen)
        await say(b"param fetch MPC_XY_CRUISE\n")
        fetched = await _line_with(proc.stdout, "MPC_XY_CRUISE = ", seen)
        # mode changes while disarmed, as PX4 allows them. MAVProxy 1.8's `mode NAME` cannot
        # change a PX4 vehicle's mode (it hands pymavlink's (base, main, sub) tuple to
        # set_mode: "required argument is not a float"), so they go as MAVProxy's users
        # send them then: DO_SET_MODE and NAV_RETURN_TO_LAUNCH with its `long` command
        for line, mode in (("long DO_SET_MODE 1 4 4", Px4Mode.MISSION),
                           ("long NAV_RETURN_TO_LAUNCH", Px4Mode.RTL),
                           ("long DO_SET_MODE 1 4 3", Px4Mode.HOLD)):
            await say(f"{line}\n".encode())
            await _until(lambda mode=mode: mock.vehicle.user_mode == mode, f"mode {mode.name}",
                         seen)
    finally:
        await mock.stop()
        await _stop(proc)
    assert [(it.command, it.frame, round(it.lat_deg, 7), round(it.lon_deg, 7), it.z)
            for it in store.mission] == [(16, 3, round(lat, 7), round(lon, 7), alt)
                                        for lat, lon, alt in wps]
    listed = [row.split() for row in seen if row.startswith("16 3 ")]
    assert len(listed) == 4 and float(listed[1][2]) == pytest.approx(wps[1][0], abs=1e-6)
    fence_rows = [row.split() for row in seen if row.startswith("5003 ")]
    assert fence_rows and fence_rows[-1][5] == "p1=30.0"  # a circle of 30 m
    assert "7.5" in fetched, fetched
