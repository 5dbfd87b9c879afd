"""The mock's main loop: a simulated clock, physics at 1 kHz, input between batches, telemetry.

Simulated time drives everything. The loop runs physics steps (1 ms of sim time each) in batches
paced to wall time x speed factor, drains and handles incoming messages between batches, and sends
each telemetry message at the sim time it is due (so its timestamp is exact). If the machine
cannot keep up, the clock slips (the deficit is dropped, not caught up in a burst) and the
achieved speed factor shows it. ``speed = inf`` (``--speed max``) does not pace at all.

With ``lockstep`` the clock advances only as far as the peer has answered (PX4 SITL's lockstep
between PX4 and its simulator, here between the simulated world and its MAVLink peer):

- at boot the clock is held at 0 until the peer's first setpoint (or an arming, or
  LOCKSTEP_HOLD patience after the peer's last request, for a client that sends no setpoint);
  while held, the heartbeat goes out every wall second and the streams once at first contact;
- while the peer streams setpoints (the vehicle in OFFBOARD, or disarmed and prestreamed), each
  estimate (ODOMETRY or LOCAL_POSITION_NED on the onboard link) is a lock point: the world
  simulates on to its time plus ``lockstep_latency_s`` and waits, within
  ``lockstep_patience_s`` of wall time, for the next setpoint. Input is handled in arrival
  order up to that setpoint, the rest at the next lock point, and replies leave with the next
  estimate in one datagram, so the same peer meets the same world at the same simulated times
  whatever the machine's load. A setpoint that never comes counts as lost and the lockstep lets
  go (the offboard-loss failsafe then follows in simulated time); the next setpoint engages it
  again. ``speed`` is then an upper bound. Each link has its own streams and peers (with a signing key,
only senders of good signatures, from the first datagram on); what is not for the
mock alone is forwarded between links, as PX4's ``mavlink start -f`` does. ``MockAutopilot`` is the in-process API (tests, embedded mock);
mock_autopilot.cli wraps it.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

import quadmodel
from mavio import Endpoint, TlogWriter, parse_url
from mavio.impair import ImpairedLink
from mavio.px4 import PX4_LINK_RATES_HZ, Px4Mode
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
#: lockstep: a lock point's frames leave in one datagram (loopback), so a reply and the estimate
#: after it are read together by the peer, never split by its scheduling
LOCKSTEP_DATAGRAM_MAX_BYTES = 60000
#: the setpoints that answer a lock point (the offboard signal, PX4 MavlinkReceiver)
ANSWERS = frozenset({"SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED",
                     "SET_POSITION_TARGET_GLOBAL_INT"})
_ODOMETRY_ID = 331
_LOCAL_POSITION_NED_ID = 32
#: lockstep out of OFFBOARD while the peer still answers (trailing): wall seconds to wait for
#: the setpoint before letting go (the peer stops once it sees the mode change)
LOCKSTEP_TRAIL_S = 0.25
#: lockstep at --speed max with no lock point due: steps per batch (the next estimate ends it)
LOCKSTEP_BATCH_STEPS = 1000
#: lockstep: messages that keep the boot hold (a client setting up); a heartbeat or a TIMESYNC
#: alone does not
_SETUP_IDLE = frozenset({"HEARTBEAT", "TIMESYNC", "RADIO_STATUS"})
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
    #: the (system, component) pairs heard on the link (PX4 MavlinkReceiver's component states)
    seen: set[tuple[int, int]] = field(default_factory=set)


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
    #: the clock advances only as far as the peer has answered (module doc); speed: a bound
    lockstep: bool = False
    #: lockstep: wall seconds to wait for a setpoint before counting it lost, and after the
    #: peer's last request before the boot hold lets go
    lockstep_patience_s: float = 2.0
    #: lockstep: simulated seconds from an estimate to the setpoint that answers it (the peer's
    #: step and its link; a radio's own latency comes on top, from the scenario's [link])
    lockstep_latency_s: float = 0.002

    def __post_init__(self) -> None:
        if not (0.0 < self.speed <= 1000.0 or self.speed == math.inf):
            raise ValueError(f"speed must be in (0, 1000] or inf (max), got {self.speed!r}")
        if not (math.isfinite(self.lockstep_patience_s) and 0.05 <= self.lockstep_patience_s
                <= 600.0):
            raise ValueError("lockstep patience must be in [0.05, 600] s, got "
                             f"{self.lockstep_patience_s!r}")
        if not (math.isfinite(self.lockstep_latency_s) and 0.0 <= self.lockstep_latency_s
                <= 1.0):
            raise ValueError("lockstep latency must be in [0, 1] s, got "
                             f"{self.lockstep_latency_s!r}")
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
    lock_points: int = 0  #: lockstep: estimates that waited for their setpoint
    answers: int = 0  #: lockstep: lock points answered
    lost_answers: int = 0  #: lockstep: lock points whose setpoint did not come in patience
    held_wall_s: float = 0.0  #: lockstep: wall time the boot hold lasted
    wait_wall_s: float = 0.0  #: lockstep: wall time spent waiting for answers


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
        self._lockstep = cfg.lockstep
        #: lockstep: the peer streams setpoints (a setpoint came since the last lost answer)
        self._engaged = False
        self._lock_due: list[float] = []  #: lockstep: sim times of the lock points to wait at
        self._last_stamp_s = -math.inf  #: the newest estimate sent on the onboard link
        self._lock_open = False  #: a lock point's datagram is being filled
        self._armed_once = False
        self._trailing = False  #: lockstepped when the vehicle left OFFBOARD: still locked
        self._holding = False  #: lockstep's boot hold: the radio's impairment waits too
        #: lockstep: onboard input read at a lock point but left for the next one
        self._held_input: deque[Any] = deque()
        self._between_batches = False  #: handling direct input between two free batches
        self._pace0 = (0.0, 0.0)  #: the pacing's origin (wall s, sim s)
        self._arrival_ns = 0  #: perf_counter_ns of the message being handled between batches
        self._answer_at = -1
        self._datagram_max = LOCKSTEP_DATAGRAM_MAX_BYTES if cfg.lockstep else DATAGRAM_MAX_BYTES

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
        self.telemetry.clock_s = self._clock_now
        self.handlers = Handlers(self.vehicle, self.params, self.telemetry, cfg.home,
                                 sysid=self.sysid, compid=self.compid, send=self._send,
                                 setup_signing=self._setup_signing, lint=cfg.lint)
        self.handlers.forwarded = self._seen_elsewhere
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
        try:
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        finally:  # a failed loop's links are closed too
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
        if self._lockstep:
            st = self.stats
            out["lockstep"] = {"lock_points": st.lock_points, "answers": st.answers,
                               "lost_answers": st.lost_answers,
                               "held_wall_s": round(st.held_wall_s, 3),
                               "wait_wall_s": round(st.wait_wall_s, 3)}
        if self.link.active:
            out["link"] = {name: {"offered": p.stats.offered, "delivered": p.stats.delivered,
                                  "loss_rate": p.stats.loss_rate,
                                  "mean_delay_ms": 1e3 * p.stats.mean_delay_s,
                                  "duplicated": p.stats.duplicated,
                                  "reordered": p.stats.reordered}
                           for name, p in (("up", self.link.up), ("down", self.link.down))}
        return out

    # -- the loop -----------------------------------------------------------------------------

    def _clock_now(self) -> float:
        """The world's clock as a message is handled: its time; between two batches of a
        paced, free-running world, the time the pacing gives our clock now (input waits for
        the batch's end: PX4 stamps a TIMESYNC as it arrives), never behind the world's time
        nor past the next batch: the message's arrival on our clock, mapped)."""
        t_s = self.vehicle.t_s
        if not self._between_batches:
            return t_s
        wall0, sim0 = self._pace0
        paced = sim0 + (self._arrival_ns * 1e-9 - wall0) * self.config.speed
        return min(max(t_s, paced), t_s + MAX_BATCH_STEPS * STEP_S)

    def _drain_input(self) -> bool:
        """Handle everything waiting on every link; True if a setpoint came on the onboard
        link (lockstep engages on it)."""
        assert self.endpoint is not None and self.handlers is not None
        up = self._up
        setpoint = False
        self._between_batches = math.isfinite(self.config.speed)  # (direct input: _clock_now)
        for link in self.links:
            ep = link.endpoint
            while (msg := (self._next_input() if ep is self.endpoint
                           else ep.recv_nowait())) is not None:
                if ep is self.endpoint:
                    self._awaiting_contact = False
                    setpoint = setpoint or msg.get_type() in ANSWERS
                if up is not None and ep is self.endpoint:  # the radio: lost, late, doubled
                    up.push(msg, self.vehicle.t_s)  # or reordered on the way in
                    continue
                self._arrival_ns = getattr(msg, "arrival_ns", time.perf_counter_ns())
                self._handle(msg, link)
        self._between_batches = False
        if up is not None:
            self._deliver_up()
        return setpoint

    def _handle(self, msg: Any, link: _Link) -> None:
        """Forward what is not for the mock alone to the other links (PX4 -f), then act on it
        and reply on the link it came from."""
        assert self.handlers is not None
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        if source not in link.seen:
            link.seen.add(source)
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

    def _seen_elsewhere(self, system: int, component: int) -> bool:
        """PX4's Mavlink::component_was_seen(system, component, self): a link other than the one
        being served has heard that component (system 0: anyone; component 0: any component of
        the system). Every link forwards, as PX4 SITL's -f links do."""
        here = self._reply
        for link in self.links:
            if link is here or not link.seen:
                continue
            if system == 0 or (system, component) in link.seen:
                return True
            if component == 0 and any(s == system for s, _ in link.seen):
                return True
        return False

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
        t_s = self.vehicle.t_s
        for frame in self._down.pop_due(t_s):
            self._queue_frame(self.links[0], frame)
            if self._lockstep:
                self._estimate_out(frame)  # the estimate leaves the radio now

    # -- lockstep -----------------------------------------------------------------------------

    def _lock_message(self) -> str:
        """The estimate the peer answers: ODOMETRY where it is streamed on the onboard link
        (what a PX4 offboard client flies on), else LOCAL_POSITION_NED."""
        on = self.links[0].streams.rate_hz(_ODOMETRY_ID) > 0.0
        return "ODOMETRY" if on else "LOCAL_POSITION_NED"

    def _lock_wanted(self) -> bool:
        """The peer owes a setpoint for each estimate: the vehicle in OFFBOARD, or disarmed
        before its first arming (the prestream PX4 asks for before OFFBOARD), or out of
        OFFBOARD for as long as the peer, lockstepped when it left, still answers (it streams
        until it sees the mode change: trailing, with LOCKSTEP_TRAIL_S of patience), so that
        what it sends until then does not follow the machine's timing either."""
        v = self.vehicle
        if v.armed:
            self._armed_once = True
            if v.nav_state == Px4Mode.OFFBOARD:
                self._trailing = self._engaged
                return True
            return self._trailing
        return not self._armed_once

    def _trailing_now(self) -> bool:
        """Lockstepped out of OFFBOARD: a peer that stops answering is no lost answer."""
        v = self.vehicle
        return self._trailing and v.armed and v.nav_state != Px4Mode.OFFBOARD

    def _estimate_out(self, frame: bytes) -> None:
        """A frame queued on the onboard link: an estimate newer than any sent before makes
        its datagram a lock point while engaged. The peer answers each datagram with a new
        estimate once (from its newest estimate: not a repeat, not an older one the radio
        reordered); its setpoint is waited for at now + latency, when the datagram leaves."""
        stamp_s = _estimate_time_s(frame, self._lock_message())
        if stamp_s is None or stamp_s <= self._last_stamp_s:
            return
        self._last_stamp_s = stamp_s
        if self._engaged and not self._lock_open and self._lock_wanted():
            self._lock_open = True  # until the datagram leaves
            self._lock_due.append(self.vehicle.t_s + self.config.lockstep_latency_s)
            self.stats.lock_points += 1

    def _take(self, msg: Any, link: _Link) -> bool:
        """Handle one message as it comes in (through the radio on the onboard link); True if
        it is a setpoint (the answer to a lock point)."""
        answer = link is self.links[0] and msg.get_type() in ANSWERS
        if link is self.links[0]:
            self._awaiting_contact = False
            if self._up is not None and not self._holding:
                self._up.push(msg, self.vehicle.t_s)
                self._deliver_up()
                return answer
        self._handle(msg, link)
        return answer

    def _drain_others(self) -> None:
        for link in self.links[1:]:
            while (msg := link.endpoint.recv_nowait()) is not None:
                self._take(msg, link)

    def _next_input(self) -> Any:
        """The onboard link's next message: those a lock point left for the next first."""
        held = self._held_input
        if held:
            return held.popleft()
        assert self.endpoint is not None
        return self.endpoint.recv_nowait()

    def _upto_last_answer(self) -> None:
        """Of the onboard input waiting now, keep what follows its last setpoint for the next
        lock point. A peer that answers once per estimate (the offboard app) is handled up to
        its answer as if read one by one; one that sends setpoints at a rate of its own (a
        MAVSDK offboard plugin, several per estimate) has its backlog handled at once, so its
        commands are never starved behind setpoints."""
        assert self.endpoint is not None
        held = self._held_input
        while (msg := self.endpoint.recv_nowait()) is not None:
            held.append(msg)
        self._answer_at = max((i for i, m in enumerate(held) if m.get_type() in ANSWERS),
                              default=-1)

    async def _answer(self) -> bool:
        """At a lock point: handle the onboard link's input in arrival order up to the last
        setpoint waiting now, or up to the next one to come, waiting for it within the
        patience. False: none came (lost), or the vehicle no longer wants one (it left
        OFFBOARD while the input was handled)."""
        assert self.endpoint is not None
        ep, primary = self.endpoint, self.links[0]
        clock = time.perf_counter
        start = clock()
        self._drain_others()
        self._upto_last_answer()
        skip = self._answer_at  # setpoints before the last one waiting do not end the wait
        patience = self.config.lockstep_patience_s
        if self.vehicle.armed and self.vehicle.nav_state != Px4Mode.OFFBOARD:
            patience = min(patience, LOCKSTEP_TRAIL_S)  # trailing: the peer is about to stop
        try:
            while True:
                msg = self._next_input()
                if msg is None:
                    self._flush_gcs()
                    remaining = start + patience - clock()
                    if remaining <= 0.0:
                        return False
                    try:
                        msg = await ep.recv(remaining)
                    except TimeoutError:
                        return False
                    if msg is None:  # closed
                        return False
                if self._take(msg, primary) and skip <= 0:
                    return True
                skip -= 1
                if not self._lock_wanted():
                    return False
        finally:
            self.stats.wait_wall_s += clock() - start

    def _flush_gcs(self) -> None:
        """The other links are not lockstepped: their replies go out at once."""
        for link in self.links[1:]:
            self._flush_link(link)

    async def _hold(self) -> None:
        """Lockstep's boot: the clock stays at its start until the peer's first setpoint, an
        arming, or the patience after the peer's last request (a client that sends no
        setpoint). Meanwhile the heartbeat goes out every wall second, and one message of each
        stream at the first contact; the radio's loss and latency start with the clock."""
        assert self.endpoint is not None
        ep, primary = self.endpoint, self.links[0]
        clock = time.perf_counter
        start = last_request = next_beat = clock()
        contact = False
        patience = self.config.lockstep_patience_s
        self._holding = True
        try:
            while True:
                now = clock()
                if now >= next_beat:
                    next_beat = now + 1.0
                    for link in self.links:
                        self._send_on(link, self.telemetry.heartbeat())
                self._drain_others()
                msg = ep.recv_nowait()
                if msg is None:
                    self._flush()
                    if self._engaged or self.vehicle.armed or (
                            contact and now - last_request > patience):
                        return
                    wake = min(next_beat, last_request + patience + 1e-3) if contact \
                        else next_beat
                    try:
                        msg = await ep.recv(max(wake - clock(), 1e-4))
                    except TimeoutError:
                        continue
                    if msg is None:  # closed
                        return
                if not contact:
                    contact = True
                    for link in self.links:
                        for m in link.streams.snapshot(self.vehicle.t_s):
                            self._send_on(link, m)
                if msg.get_type() not in _SETUP_IDLE:
                    last_request = clock()
                if self._take(msg, primary):
                    self._engaged = True
        finally:
            self._holding = False
            self.stats.held_wall_s = clock() - start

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
        if self._lockstep and ep is self.endpoint and (self._down is None or self._holding):
            self._estimate_out(frame)  # (the boot hold's snapshot bypasses the radio)
        if self._down is not None and ep is self.endpoint and not self._holding:  # the radio
            self._down.push(frame, self.vehicle.t_s)
            if self._down.next_release_s <= self.vehicle.t_s:
                self._deliver_down()
            return
        self._queue_frame(link, frame)

    def _queue_frame(self, link: _Link, frame: bytes) -> None:
        if len(link.out) + len(frame) > self._datagram_max:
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
        if ep is self.endpoint:
            self._lock_open = False  # the lock point's datagram is out
        if ep.send_raw(bytes(link.out)):
            ep.stats.sent += link.count
        else:
            ep.stats.send_without_peer += link.count
        link.out.clear()
        link.count = 0

    async def _run(self) -> None:
        speed = self.config.speed
        paced = math.isfinite(speed)
        vehicle, tel, stats = self.vehicle, self.telemetry, self.stats
        clock = time.perf_counter
        links = self.links
        if len(links) == 1:
            def next_due() -> float:
                return tel.next_due_s
        else:
            def next_due() -> float:
                return min(link.streams.next_due_s for link in links)
        self._wall_start = clock()
        self._sim_start = vehicle.t_s
        if not self._lockstep:
            self._send_streams(vehicle.t_s)  # PX4 streams from boot
            self._flush()
        else:  # the schedules start at boot, but the hold's first contact gets the boot
            # instant's messages: a peer known already (udpout, a quick client) would read the
            # same estimate twice, and a client answering both would run one answer ahead
            # (with streams_on_contact too: the hold's clock stands at the boot instant, so its
            # contact is there; schedules due at once after it would repeat the snapshot)
            for link in links:
                link.streams.due(vehicle.t_s)
            await self._hold()
        wall0, sim0 = clock(), vehicle.t_s  #: the pacing's origin
        self._pace0 = (wall0, sim0)
        lock_due = self._lock_due
        while True:
            if vehicle.armed:
                self._armed_once = True
            if self._engaged and not self._lock_wanted():  # out of OFFBOARD: nothing owed
                self._engaged = self._trailing = False
                lock_due.clear()
            locked = self._engaged  # lockstep, and the peer streams setpoints
            if locked and lock_due and vehicle.t_s >= lock_due[0] - 1e-9:
                del lock_due[0]
                if await self._answer():
                    stats.answers += 1
                else:  # lost, or the peer stopped once out of OFFBOARD: let go
                    if self._lock_wanted() and not self._trailing_now():
                        stats.lost_answers += 1
                    self._engaged = self._trailing = False
                    lock_due.clear()
            elif not locked:
                if self._drain_input() and self._lockstep and self._lock_wanted():
                    self._engaged = True
            self._apply_params()
            self._send_all(tel.statustexts())
            self._send_all(tel.mission_status())
            if not self._engaged:
                self._flush()
            now = clock()
            if paced:
                behind_s = sim0 + (now - wall0) * speed - vehicle.t_s
                if behind_s < STEP_S:
                    await asyncio.sleep(max((STEP_S - behind_s) / speed, 0.0005))
                    continue
                if behind_s > MAX_LAG_WALL_S * speed:  # cannot keep up (or waited): no burst
                    if not self._lockstep:
                        stats.slips += 1
                    wall0, sim0 = now, vehicle.t_s
                    self._pace0 = (wall0, sim0)
                    behind_s = STEP_S
                n = min(int(behind_s / STEP_S + 1e-9), MAX_BATCH_STEPS)
            else:
                n = MAX_BATCH_STEPS
            if self._engaged:  # to the lock point, however far (its estimate ends the batch)
                n = (max(int(math.ceil((lock_due[0] - vehicle.t_s) / STEP_S - 1e-9)), 1)
                     if lock_due else max(n, LOCKSTEP_BATCH_STEPS if not paced else n))
            t0 = clock()
            up, down = self._up, self._down
            k = 0
            # a lock point that opens during the batch extends it to its time: its datagram
            # leaves whole then, with every estimate released meanwhile, never split in two
            # (two datagrams read in one burst get one answer, from the newer)
            while k < n or lock_due:
                vehicle.step(STEP_S)
                k += 1
                if vehicle.outbox or vehicle.mission_events:  # at the step they happen in
                    self._send_all(tel.statustexts())
                if vehicle.t_s >= tel.mission_status_due_s:  # (not where a batch ended)
                    self._send_all(tel.mission_status())
                if vehicle.t_s >= next_due():
                    self._send_streams(vehicle.t_s)
                if up is not None and up.next_release_s <= vehicle.t_s:
                    self._deliver_up()
                if down is not None and down.next_release_s <= vehicle.t_s:
                    self._deliver_down()
                if lock_due and vehicle.t_s >= lock_due[0] - 1e-9:
                    break  # a lock point: its estimate and the replies go out together
            if self._engaged:  # the onboard link's frames leave only with a lock point's
                # estimate: what the peer reads between two of them never depends on where
                # a batch ended (on the speed bound, or on the machine)
                for link in links[1:]:
                    self._flush_link(link)
                if lock_due:
                    self._flush_link(links[0])
            else:
                self._flush()
            stats.physics_wall_s += clock() - t0
            stats.steps += k
            stats.batches += 1
            if not (self._engaged and lock_due):  # (a lock point's wait yields anyway)
                await asyncio.sleep(0)


def _estimate_time_s(frame: bytes, kind: str) -> float | None:
    """The time of a ``kind`` frame, ODOMETRY (time_usec) or LOCAL_POSITION_NED (time_boot_ms),
    None for any other frame (MAVLink 2: the payload starts after a 10-byte header, and its
    leading fields are never truncated)."""
    if len(frame) < 14 or frame[0] != 0xFD:
        return None
    msg_id = frame[7] | frame[8] << 8 | frame[9] << 16
    if kind == "ODOMETRY" and msg_id == _ODOMETRY_ID and len(frame) >= 18:
        return int.from_bytes(frame[10:18], "little") * 1e-6
    if kind == "LOCAL_POSITION_NED" and msg_id == _LOCAL_POSITION_NED_ID:
        return int.from_bytes(frame[10:14], "little") * 1e-3
    return None
