"""Interop: MAVProxy (headless) connects to the mock, sees a PX4 vehicle and lists its parameters.

MAVProxy runs as a subprocess with --non-interactive, listening where the mock sends (as it would
for PX4 SITL's GCS link), with only its param and mode modules. It downloads the parameters with
PARAM_REQUEST_LIST and saves them to mav.parm in its state directory.
"""

from __future__ import annotations

import asyncio
import importlib.util
import signal
import socket
import sys
from pathlib import Path

import pytest

from mock_autopilot.params import PARAMS
from mock_autopilot.runner import MockAutopilot, MockConfig

MAVPROXY = Path(sys.executable).with_name("mavproxy.py")
if importlib.util.find_spec("MAVProxy") is None or not MAVPROXY.exists():
    pytest.skip("MAVProxy is not installed (pip install MAVProxy)", allow_module_level=True)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _line_with(stream: asyncio.StreamReader, text: str, seen: list[str]) -> str:
    while line := (await stream.readline()).decode(errors="replace"):
        seen.append(line)
        if text in line:
            return line
    raise AssertionError(f"MAVProxy exited before printing {text!r}: {''.join(seen)}")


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
        async with asyncio.timeout(60):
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
async def test_mavproxy_loads_and_lists_a_mission(tmp_path: Path) -> None:
    from test_mock_mission import waypoints
    wps = waypoints()
    rows = ["QGC WPL 110"] + ["\t".join(map(str, [k, 0, 3, 16, 0, 1.0, 0, 0, f"{lat:.7f}",
                                                  f"{lon:.7f}", alt, 1]))
                              for k, (lat, lon, alt) in enumerate(wps)]
    (tmp_path / "m.txt").write_text("\n".join(rows) + "\n")
    port = _free_udp_port()
    proc = await asyncio.create_subprocess_exec(  # interactive: commands on its stdin
        sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{port}",
        f"--state-basedir={tmp_path}", "--default-modules=param,mode,wp", cwd=tmp_path,
        stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.STDOUT)
    mock = MockAutopilot(MockConfig(link=f"udpout:127.0.0.1:{port}", lock_peer=True, speed=2.0))
    seen: list[str] = []
    try:
        assert proc.stdout is not None and proc.stdin is not None
        await mock.start()
        assert mock.handlers is not None
        store = mock.handlers.mission
        async with asyncio.timeout(60):
            await _line_with(proc.stdout, "Detected vehicle 1:1", seen)
            proc.stdin.write(f"wp load {tmp_path / 'm.txt'}\n".encode())
            await proc.stdin.drain()
            await _line_with(proc.stdout, "Loaded 4 waypoints", seen)
            while len(store.mission) < 4:  # the upload ends on the mock's MISSION_ACK
                await asyncio.sleep(0.05)
            proc.stdin.write(b"wp list\n")
            await proc.stdin.drain()
            await _line_with(proc.stdout, "Saved 4 waypoints", seen)
    finally:
        await mock.stop()
        await _stop(proc)
    assert [(it.command, it.frame, round(it.lat_deg, 7), round(it.lon_deg, 7), it.z)
            for it in store.mission] == [(16, 3, round(lat, 7), round(lon, 7), alt)
                                        for lat, lon, alt in wps]
    listed = [row.split() for row in seen if row.startswith("16 3 ")]
    assert len(listed) == 4 and float(listed[1][2]) == pytest.approx(wps[1][0], abs=1e-6)
