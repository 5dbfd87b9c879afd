"""The embedded mock: the mock autopilot started as a separate process that talks MAVLink only.

``offboard`` with no --udp/--connect listens on a free loopback port and starts
``python -m mock_autopilot --udp PORT --lockstep`` to send to it, exactly as PX4 SITL would
(lockstep as SITL's simulator: its clock waits for each setpoint; ``--no-lockstep`` lets it run
free). The app never imports the mock; it only knows its command line.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import sys
from pathlib import Path
from typing import Any


#: the embedded mock's lockstep patience (wall s): its boot hold waits this long after the
#: app's last request for its first setpoint
LOCKSTEP_PATIENCE_S = 10.0


class EmbeddedMock:
    """Start and stop a mock-autopilot subprocess sending to 127.0.0.1:port."""

    def __init__(self, port: int, *, speed: float = 1.0, lockstep: bool = True,
                 wind_enu_m_s: tuple[float, ...] | None = None,
                 mass_scale: float = 1.0, seed: int = 0, log_dir: Path | None = None,
                 vehicle: Path | None = None, scenario: str | None = None,
                 signing_key: Path | None = None, params: Path | None = None,
                 event_loop: str = "asyncio") -> None:
        # free-running it streams from boot, as PX4 SITL does: the app reads through what was
        # sent while it designed (mock-autopilot --streams-on-contact would spare that, but a
        # real autopilot does not); lockstepped, its boot hold sends the heartbeat, and the
        # streams once at the app's first message
        self.args = [sys.executable, "-m", "mock_autopilot", "--udp", str(port),
                     "--speed", "max" if math.isinf(speed) else f"{speed:g}",
                     "--mass-scale", f"{mass_scale:g}", "--seed", str(seed)]
        if lockstep:  # its clock waits for each setpoint: the same flight at any load; the
            # boot hold outlasts the app's start-up on a loaded machine (its first setpoint
            # comes after the pre-flight check), and a stopped app is seen by its watchdog
            self.args += ["--lockstep", "--lockstep-patience", f"{LOCKSTEP_PATIENCE_S:g}"]
        if wind_enu_m_s is not None:
            self.args += ["--wind", ",".join(f"{w:g}" for w in wind_enu_m_s)]
        if log_dir is not None:
            self.args += ["--log", str(log_dir / "mock")]
        if params is not None:  # a plant and PX4 parameters of their own (mock --params)
            self.args += ["--params", str(params)]
        elif vehicle is not None:  # the same vehicle file as the controller's, then mass-scaled
            self.args += ["--vehicle", str(vehicle)]
        if scenario is not None:  # the mock validates it; a bad one ends it with exit code 2
            self.args += ["--scenario", scenario]
        if signing_key is not None:  # the same key: a signed link from the first frame
            self.args += ["--signing-key", str(signing_key)]
        if event_loop != "asyncio":  # the app's choice of event loop for the mock too
            self.args += ["--event-loop", event_loop]
        self.log_dir = log_dir
        self.process: asyncio.subprocess.Process | None = None
        self._log: Any = None
        self._terminated = False

    async def __aenter__(self) -> EmbeddedMock:
        out: Any = asyncio.subprocess.DEVNULL
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            out = self._log = open(self.log_dir / "mock.log", "wb")  # noqa: SIM115
        # Its own session: a Ctrl-C in the terminal reaches the app, which then lands the
        # vehicle through the still-running mock before stopping it.
        self.process = await asyncio.create_subprocess_exec(
            *self.args, stdin=asyncio.subprocess.DEVNULL, stdout=out, stderr=out,
            start_new_session=True)
        return self

    async def exited(self) -> int:
        """Wait until the mock process ends on its own; its exit code."""
        assert self.process is not None
        return await self.process.wait()

    def error_text(self) -> str:
        """The mock's last error line (from mock.log), for a mock that refused its arguments."""
        if self.log_dir is None or not (self.log_dir / "mock.log").exists():
            return "see its output"
        if self._log is not None:
            self._log.flush()
        lines = (self.log_dir / "mock.log").read_text("utf-8", "replace").strip().splitlines()
        errors = [ln for ln in lines if "error:" in ln]
        return (errors or lines or ["no output"])[-1]

    async def __aexit__(self, *exc: object) -> None:
        try:
            await self._stop()
        finally:
            if self._log is not None:
                self._log.close()

    def terminate(self) -> None:
        """Ask the mock to stop (SIGTERM, once) without waiting: it closes its log and exits
        while the app writes its own outputs; leaving the context then waits for the exit."""
        p = self.process
        if p is None or p.returncode is not None or self._terminated:
            return
        self._terminated = True
        with contextlib.suppress(ProcessLookupError):
            p.terminate()

    async def _stop(self) -> None:
        p = self.process
        if p is None or p.returncode is not None:
            return
        self.terminate()
        try:
            async with asyncio.timeout(5.0):
                await p.wait()
        except TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                p.kill()
            await p.wait()
