"""The mock's main loop: a simulated clock, physics at 1 kHz, input between batches, telemetry.

Simulated time drives everything. The loop runs physics steps (1 ms of sim time each) in batches
paced to wall time x speed factor, drains and handles incoming messages between batches, and sends
each telemetry message at the sim time it is due (so its timestamp is exact). If the machine
cannot keep up, the clock slips (the deficit is dropped, not caught up in a burst) and the
achieved speed factor shows it. Each link has its own streams and peers (with a signing key,
only senders of good signatures, from the first datagram on); what is not for the
mock alone is forwarded between links, as PX4's ``mavlink start -f`` does. ``MockAutopilot`` is the in-process API (tests, embedded mock);
mock_autopilot.cli wraps it.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

import quadmodel
from mavio import Endpoint, TlogWriter, parse_url
from mavio.impair import ImpairedLink
from mavio.px4 import PX4_LINK_RATES_HZ
from mavio.signing import SigningError
from mock_autopilot import flight
from mock_autopilot.handlers import Handlers
from mock_autopilot.params import ParamStore
from mock_autopilot.scenario import Scenario
from mock_autopilot.telemetry import GeoOrigin, Streams, Telemetry
from mock_autopilot.vehicle import Core, Vehicle

STEP_S = 0.001  #: physics step (1 kHz of sim time)
MAX_BATCH_STEPS = 50  #: physics steps between two looks at the input
MAX_LAG_WALL_S = 0.1  #: behind by more than this, the clock slips instead of catching up
DATAGRAM_MAX_BYTES = 1200  #: frames are packed into datagrams up to this size (one per batch)
COMPID = 1  #: MAV_COMP_ID_AUTOPILOT1

CoreFactory = Callable[..., Core]


@dataclass(frozen=True, slots=True)
class LinkSpec:
    """One more MAVLink link, as PX4 runs one mavlink instance per link (px4-rc.mavlink)."""

    url: str  #: a mavio URL
    mode: str = "normal"  #: its streams: onboard, normal, or gcs (SITL's GCS link)
    local_port: int = 0  #: udpout: the port to bind (PX4 SITL: 18570 + i for the GCS link)
    lock_peer: bool = True  #: udpout: adopt the peers that answer (PX4 SITL)

    def __post_init__(self) -> None:
        if self.mode not in PX4_LINK_RATES_HZ:
            raise ValueError(f"link mode must be one of {', '.join(PX4_LINK_RATES_HZ)}, got "
                             f"{self.mode!r}")
        if not 0 <= self.local_port <= 65535:
            raise ValueError(f"link local port must be in 0-65535, got {self.local_port!r}")
        parse_url(self.url)


@dataclass(slots=True)
class _Link:
    """An open link: its endpoint, its streams and the frames waiting for the next flush."""

    endpoint: Endpoint
    streams: Streams
    name: str
    out: bytearray = field(default_factory=bytearray)
    count: int = 0


@dataclass(frozen=True, slots=True)
class MockConfig:
    """Everything a mock needs; defaults give PX4 SITL's behaviour on loopback."""

    link: str = "udpin:127.0.0.1:0"  #: a mavio URL: the onboard link
    lock_peer: bool = False  #: udpout: serve the first peer that answers (PX4 SITL)
    link_local_port: int = 0  #: udpout: the local port to bind (PX4 SITL: 14580 + i)
    speed: float = 1.0
    vehicle: quadmodel.VehicleParams | None = None  #: None: quadmodel's default vehicle
    autopilot_params: Mapping[str, object] = field(default_factory=dict)
    params_source: str = ""
    wind_enu_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mass_scale: float = 1.0
    seed: int = 0
    sysid: int | None = None  #: overrides MAV_SYS_ID
    home: GeoOrigin = field(default_factory=GeoOrigin)
    log_dir: Path | None = None
    sensor_noise: bool = False
    scenario: Scenario = field(default_factory=Scenario)  #: world, estimate, radio (calm)
    aero: quadmodel.AeroParams | None = None  #: None: the default vehicle file's (if vehicle
    #: is None), else none; a scenario's [aero] replaces it
    signing_key: bytes | None = None  #: MAVLink 2 signing from the start (else SETUP_SIGNING)
    signing_timestamp_file: Path | None = None
    #: more links beside ``link`` (the onboard one): each with its own streams, peers and
    #: SET_MESSAGE_INTERVAL; messages not for the mock are forwarded between links (PX4 -f)
    extra_links: tuple[LinkSpec, ...] = ()
    #: report client messages that PX4 accepts but that are likely bugs (STATUSTEXT, summary)
    lint: bool = False
    #: until the first message arrives on the onboard link only the heartbeat is sent (1 Hz),
    #: the streams start at that contact: a client still starting up (the embedded mock's app,
    #: designing its controller) is not sent a backlog of telemetry to read through first
    streams_on_contact: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed) and 0.0 < self.speed <= 1000.0):
            raise ValueError(f"speed must be in (0, 1000], got {self.speed!r}")
        if not (math.isfinite(self.mass_scale) and 0.2 <= self.mass_scale <= 5.0):
            raise ValueError(f"mass scale must be in [0.2, 5], got {self.mass_scale!r}")
        if self.sysid is not None and not 1 <= self.sysid <= 250:
            raise ValueError(f"sysid must be in 1-250, got {self.sysid!r}")
        parse_url(self.link)


@dataclass(slots=True)
class RunnerStats:
    steps: int = 0
    batches: int = 0
    slips: int = 0
    messages_handled: int = 0
    physics_wall_s: float = 0.0  #: wall time spent in the step batches


class MockAutopilot:
    """A PX4 stand-in on its MAVLink links (``config.link``, the onboard one, and
    ``config.extra_links``). ``async with MockAutopilot(cfg) as mock: ...``"""

    def __init__(self, config: MockConfig | None = None, *,
                 core_factory: CoreFactory | None = None) -> None:
        self.config = config or MockConfig()
        cfg = self.config
        nominal = cfg.vehicle or quadmodel.default_vehicle().vehicle
        # MPC_THR_HOVER defaults to the vehicle file's hover thrust, as if PX4's hover-thrust
        # estimator had converged on the nominal airframe (--mass-scale then makes it wrong)
        overrides: dict[str, object] = {"MPC_THR_HOVER": round(min(max(
            flight.hover_thrust_norm(nominal), 0.1), 0.8), 4)}
        overrides.update(cfg.autopilot_params)
        if cfg.sysid is not None:
            overrides["MAV_SYS_ID"] = cfg.sysid
        self.params = ParamStore(overrides, cfg.params_source)
        self.sysid = int(self.params.get("MAV_SYS_ID"))
        self.compid = int(self.params.get("MAV_COMP_ID"))
        # the plant differs from the design model: a 20 ms motor lag unless the vehicle file
        # has one, the mass scale, the PX4-like inner loops
        sc = cfg.scenario
        plant = flight.mock_plant_params(
            nominal, motor_time_constant_s=sc.world.power.motor_time_constant_s,
            mass_scale=cfg.mass_scale)
        world = sc.world
        if any(cfg.wind_enu_m_s):  # --wind: the mean wind (turbulence and gusts stay)
            world = replace(world, wind=replace(world.wind, mean_enu_m_s=cfg.wind_enu_m_s))
        aero = sc.aero or cfg.aero or (quadmodel.default_vehicle().aero if cfg.vehicle is None
                                       else quadmodel.NO_AERO)
        self.world_params, self.aero = world, aero
        disturbance = quadmodel.Disturbance(wind_enu_m_s=world.wind.mean_enu_m_s)
        # one seed, independent streams: the flight core (world, estimator, IMU) and the link
        core_seq, link_seq = np.random.SeedSequence(cfg.seed).spawn(2)
        field_world: dict[str, Any] = {} if core_factory else dict(
            world=world, aero=aero, estimator=sc.estimator, estimator_events=sc.events)
        factory = core_factory or flight.FlightCore
        self.core = factory(plant, self.params.flight_gains(), disturbance,
                            np.random.default_rng(core_seq), home_pos_ned_m=(0.0, 0.0, 0.0),
                            sensor_noise=cfg.sensor_noise, **field_world)
        self.link = ImpairedLink(sc.link_up, sc.link_down,
                                 int(link_seq.generate_state(1)[0]))
        self.plant = plant
        self.vehicle = Vehicle(self.params, self.core)
        self.telemetry = Telemetry(self.vehicle, cfg.home,
                                   mav_type=int(self.params.get("MAV_TYPE")), sysid=self.sysid)
        self.endpoint: Endpoint | None = None  #: the primary (onboard) link's
        self.links: list[_Link] = []
        self._reply: _Link | None = None  #: the link whose message is being handled
        self.handlers: Handlers | None = None
        self.stats = RunnerStats()
        self._task: asyncio.Task[None] | None = None
        self._gains_version = self.params.version
        self._wall_start = 0.0
        self._sim_start = 0.0
        self.tlog_path: Path | None = None
        self._up = self.link.up if sc.link_up.active else None
        self._down = self.link.down if sc.link_down.active else None
        self._awaiting_contact = cfg.streams_on_contact
        self._contact_beat_s = 0.0  #: sim time of the next heartbeat while awaiting contact

    # -- life cycle ---------------------------------------------------------------------------

    async def start(self) -> MockAutopilot:
        """Open the link and start the loop (returns at once)."""
        cfg = self.config
        tlog = None
        if cfg.log_dir is not None:
            stamp = time.strftime("%Y%m%d-%H%M%S")
            self.tlog_path = Path(cfg.log_dir) / f"mock-autopilot-{stamp}.tlog"
            tlog = TlogWriter(self.tlog_path)
        self.links = []
        try:
            self.endpoint = await self._open_link(cfg.link, cfg.lock_peer, cfg.link_local_port,
                                                  tlog)
            self.links.append(_Link(self.endpoint, self.telemetry.primary, "onboard"))
            for k, spec in enumerate(cfg.extra_links):
                ep = await self._open_link(spec.url, spec.lock_peer, spec.local_port)
                self.links.append(_Link(ep, Streams(self.telemetry,
                                                    PX4_LINK_RATES_HZ[spec.mode]),
                                        f"{spec.mode}{k + 1}"))
        except BaseException:
            for link in self.links:
                link.endpoint.close()
            if not self.links and tlog is not None:
                tlog.close()
            raise
        self.handlers = Handlers(self.vehicle, self.params, self.telemetry, cfg.home,
                                 sysid=self.sysid, compid=self.compid, send=self._send,
                                 setup_signing=self._setup_signing, lint=cfg.lint)
        self._task = asyncio.create_task(self._run(), name="mock-autopilot")
        return self

    async def _open_link(self, url: str, lock_peer: bool, local_port: int,
                         tlog: TlogWriter | None = None) -> Endpoint:
        """One link, every peer heard on it served; with a key, signing is on before the first
        datagram is read, so an unsigned sender never becomes a peer (SigningError: a stored
        timestamp no signature can carry)."""
        cfg = self.config
        ep = Endpoint(parse_url(url), source_system=self.sysid, source_component=self.compid,
                      lock_peer=lock_peer, tlog=tlog, local_port=local_port, multi_peer=True)
        if cfg.signing_key is not None:
            ep.enable_signing(cfg.signing_key, timestamp_file=cfg.signing_timestamp_file)
        return await ep.open()

    async def stop(self) -> None:
        """Stop the loop and close the link; re-raises a failure of the loop."""
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        for link in self.links:
            link.endpoint.close()

    async def wait(self) -> None:
        """Until the loop ends (it ends only on failure or stop())."""
        if self._task is not None:
            await self._task

    async def __aenter__(self) -> MockAutopilot:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    # -- where to reach it --------------------------------------------------------------------

    @property
    def port(self) -> int:
        """The local port of the link (the one to send to when it listens)."""
        assert self.endpoint is not None and self.endpoint.local_address is not None
        return int(self.endpoint.local_address[1])

    def link_port(self, index: int) -> int:
        """The local port of link ``index`` (0: the onboard link, then extra_links in order)."""
        ep = self.links[index].endpoint
        assert ep.local_address is not None
        return int(ep.local_address[1])

    @property
    def url(self) -> str:
        """A URL a client can use to reach a listening mock (udpin/tcpin)."""
        kind = self.endpoint.url.kind if self.endpoint is not None else "udpin"
        client = {"udpin": "udpout", "tcpin": "tcp"}.get(kind, kind)
        return f"{client}:127.0.0.1:{self.port}"

    # -- measures -----------------------------------------------------------------------------

    @property
    def sim_time_s(self) -> float:
        return self.vehicle.t_s

    @property
    def achieved_speed(self) -> float:
        """Simulated seconds per wall second since start."""
        wall = time.perf_counter() - self._wall_start
        return (self.vehicle.t_s - self._sim_start) / wall if wall > 0 else 0.0

    @property
    def step_cost_us(self) -> float:
        """Mean wall time per 1 ms step inside the batches (commander, flight core, telemetry
        building and sending), µs; 1000 / step_cost_us is the speed factor the loop can reach."""
        return 1e6 * self.stats.physics_wall_s / self.stats.steps if self.stats.steps else 0.0

    def _setup_signing(self, key: bytes, initial_timestamp: int) -> bool:
        """SETUP_SIGNING: taken only while no key is active (PX4 v1.17+); False: refused."""
        if not self.links or any(link.endpoint.signing is not None for link in self.links) \
                or not any(key):
            return False
        try:  # the same checks on every link: the first refuses, or none does
            for link in self.links:
                link.endpoint.enable_signing(key, initial_timestamp=int(initial_timestamp))
        except SigningError:  # a timestamp beyond the 48 bits a signature carries
            return False
        return True

    def counters(self) -> dict[str, Any]:
        """Input/output counters: link, handlers and loop."""
        out: dict[str, Any] = {}
        if self.endpoint is not None:
            s = self.endpoint.stats
            out.update(received=s.received, sent=s.sent, bad_frames=s.bad_frames,
                       dropped_queue_full=s.dropped_queue_full,
                       send_without_peer=s.send_without_peer)
            signing = self.endpoint.signing
            out["signing"] = (None if signing is None else
                              {"active": True, **signing.counters.as_dict()})
        if self.handlers is not None:
            h = self.handlers.stats
            out.update(handled=h.handled, foreign_target=h.foreign_target,
                       unknown_messages=h.unknown_messages,
                       rejected_setpoints=h.rejected_setpoints,
                       ignored_setpoints=h.ignored_setpoints,
                       unsupported_commands=h.unsupported_commands, own_echo=h.own_echo,
                       malformed=h.malformed, rejected_setup_signing=h.rejected_setup_signing,
                       reasons=dict(h.reasons))
            if self.config.lint:
                out["lint"] = {k: dict(v) for k, v in self.handlers.lint_findings.items()}
        out.update(sim_time_s=self.vehicle.t_s, steps=self.stats.steps, slips=self.stats.slips,
                   achieved_speed=self.achieved_speed, step_cost_us=self.step_cost_us)
        if self.link.active:
            out["link"] = {name: {"offered": p.stats.offered, "delivered": p.stats.delivered,
                                  "loss_rate": p.stats.loss_rate,
                                  "mean_delay_ms": 1e3 * p.stats.mean_delay_s,
                                  "duplicated": p.stats.duplicated,
                                  "reordered": p.stats.reordered}
                           for name, p in (("up", self.link.up), ("down", self.link.down))}
        return out

    # -- the loop -----------------------------------------------------------------------------

    def _drain_input(self) -> None:
        assert self.endpoint is not None and self.handlers is not None
        up = self._up
        for link in self.links:
            ep = link.endpoint
            while (msg := ep.recv_nowait()) is not None:
                if ep is self.endpoint:
                    self._awaiting_contact = False
                if up is not None and ep is self.endpoint:  # the radio: lost, late, doubled
                    up.push(msg, self.vehicle.t_s)  # or reordered on the way in
                    continue
                self._handle(msg, link)
        if up is not None:
            self._deliver_up()

    def _handle(self, msg: Any, link: _Link) -> None:
        """Forward what is not for the mock alone to the other links (PX4 -f), then act on it
        and reply on the link it came from."""
        assert self.handlers is not None
        if len(self.links) > 1 and self._routable(msg):
            frame = msg.get_msgbuf()
            for other in self.links:
                if other is not link:
                    self._queue_frame(other, bytes(frame))
        self._reply = link
        self.telemetry.current = link.streams
        try:
            self.handlers.handle(msg)
        finally:
            self._reply = None
            self.telemetry.current = self.telemetry.primary
        self.stats.messages_handled += 1

    def _routable(self, msg: Any) -> bool:
        """A message for other systems or for everyone (MAVLink routing), not our echo."""
        if (msg.get_srcSystem(), msg.get_srcComponent()) == (self.sysid, self.compid):
            return False  # our own echo
        target = getattr(msg, "target_system", 0)
        if target != self.sysid:
            return True  # another system's, or broadcast (0, or no target field)
        return getattr(msg, "target_component", 0) not in (0, self.compid)

    def _deliver_up(self) -> None:
        assert self.handlers is not None and self._up is not None
        for msg in self._up.pop_due(self.vehicle.t_s):
            self._handle(msg, self.links[0])

    def _deliver_down(self) -> None:
        assert self._down is not None
        for frame in self._down.pop_due(self.vehicle.t_s):
            self._queue_frame(self.links[0], frame)

    def _apply_params(self) -> None:
        if self.params.version != self._gains_version:
            self._gains_version = self.params.version
            self.core.gains = self.params.flight_gains()

    def _send(self, msg: Any) -> None:
        """A reply (to the link being served) or, outside a request, a message for every
        link."""
        if self._reply is not None:
            self._send_on(self._reply, msg)
        else:
            for link in self.links:
                self._send_on(link, msg)

    def _send_on(self, link: _Link, msg: Any) -> None:
        """Queue one message on one link; frames go out together at the next flush (or when a
        datagram is full), in order. Several MAVLink frames per UDP datagram is what ArduPilot
        does and every MAVLink parser accepts; it saves most of the per-datagram cost at high
        speed."""
        ep = link.endpoint
        frame = ep.encode(msg)
        if ep.tlog is not None:
            ep.tlog.write(frame)
        if self._down is not None and ep is self.endpoint:  # the radio on the way out
            self._down.push(frame, self.vehicle.t_s)
            if self._down.next_release_s <= self.vehicle.t_s:
                self._deliver_down()
            return
        self._queue_frame(link, frame)

    def _queue_frame(self, link: _Link, frame: bytes) -> None:
        if len(link.out) + len(frame) > DATAGRAM_MAX_BYTES:
            self._flush_link(link)
        link.out += frame
        link.count += 1

    def _send_all(self, messages: list[Any]) -> None:
        for msg in messages:
            self._send(msg)

    def _send_streams(self, t_s: float) -> None:
        """Each link's streams that are due, on that link. With streams_on_contact, before the
        first contact: the heartbeat alone (a client learns the link from it); the streams'
        schedules then start at that contact, all due at once."""
        if self._awaiting_contact:
            if t_s >= self._contact_beat_s:
                self._contact_beat_s = t_s + 1.0
                for link in self.links:
                    self._send_on(link, self.telemetry.heartbeat())
            return
        for link in self.links:
            if t_s >= link.streams.next_due_s:
                for msg in link.streams.due(t_s):
                    self._send_on(link, msg)

    def _flush(self) -> None:
        for link in self.links:
            self._flush_link(link)

    def _flush_link(self, link: _Link) -> None:
        ep = link.endpoint
        if not link.out:
            return
        if ep.send_raw(bytes(link.out)):
            ep.stats.sent += link.count
        else:
            ep.stats.send_without_peer += link.count
        link.out.clear()
        link.count = 0

    async def _run(self) -> None:
        speed = self.config.speed
        vehicle, tel, stats = self.vehicle, self.telemetry, self.stats
        clock = time.perf_counter
        links = self.links
        if len(links) == 1:
            def next_due() -> float:
                return tel.next_due_s
        else:
            def next_due() -> float:
                return min(link.streams.next_due_s for link in links)
        self._wall_start = wall0 = clock()
        self._sim_start = sim0 = vehicle.t_s
        self._send_streams(vehicle.t_s)  # PX4 streams from boot
        self._flush()
        while True:
            self._drain_input()
            self._apply_params()
            self._send_all(tel.statustexts())
            self._send_all(tel.mission_status())
            self._flush()
            now = clock()
            behind_s = sim0 + (now - wall0) * speed - vehicle.t_s
            if behind_s < STEP_S:
                await asyncio.sleep(max((STEP_S - behind_s) / speed, 0.0005))
                continue
            if behind_s > MAX_LAG_WALL_S * speed:  # cannot keep up: slip the clock
                stats.slips += 1
                wall0, sim0 = now, vehicle.t_s
                behind_s = STEP_S
            n = min(int(behind_s / STEP_S + 1e-9), MAX_BATCH_STEPS)
            t0 = clock()
            up, down = self._up, self._down
            for _ in range(n):
                vehicle.step(STEP_S)
                if vehicle.outbox:
                    self._send_all(tel.statustexts())
                if vehicle.t_s >= next_due():
                    self._send_streams(vehicle.t_s)
                if up is not None and up.next_release_s <= vehicle.t_s:
                    self._deliver_up()
                if down is not None and down.next_release_s <= vehicle.t_s:
                    self._deliver_down()
            self._flush()
            stats.physics_wall_s += clock() - t0
            stats.steps += n
            stats.batches += 1
            await asyncio.sleep(0)
