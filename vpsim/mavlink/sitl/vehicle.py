"""The SITL vehicle: its parts put together and the loop that serves MAVLink.

``SitlVehicle`` holds, one per job: the link (``link.Radio``), the body in the
simulation (``flight.SitlFlight``), the mission store and protocol
(``protocol``), the telemetry streams (``streams``), the commands
(``commands``), the autopilot's state machine (``autopilot``), the link-loss
failsafe (``failsafe``) and the flight recorder (``recorder``); each part reaches
the others through the vehicle. Each received message goes to its handler; between control
steps of a flight (and while idle on the ground) the vehicle reads what came, runs the
mission-protocol timeouts and the failsafe, and sends the streams that are due.

Target
    A plan.json, a plan folder holding one, or a ``vpsim run`` folder (``DIR/plan/plan.json``).
    Its scene (the target mesh for rendering and the obstacle map) and its camera (K, scaled
    by ``FlySettings.image_scale``) are used; its viewpoints only pick the launch point (the
    take-off spot ``vpsim fly`` would use, which is also where ``vpsim mission export`` puts
    the NAV_TAKEOFF). The uploaded mission says what is flown. A scene folder alone is refused:
    it has no camera.

Robustness
    An exception in a handler is logged and counted (``Radio.stats``), never fatal. Every wait
    is bounded in time. Memory is bounded whatever arrives: the tables keyed by what a sender
    chooses hold at most ``MAX_PEERS`` addresses, ``MAX_GCS_TRACKED`` heartbeat senders, one
    counter per message type and, with signing, authentic streams only.
    tests/mavlink/test_sitl_faults.py floods a flying vehicle with random and mutated packets.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vpsim.core import artifacts
from vpsim.core.errors import InputError
from vpsim.core.settings import FlySettings
from vpsim.fly.control import QuadParams
from vpsim.fly.tour import load_plan
from vpsim.mavlink.constants import (
    AUTOPILOT,
    CAMERA,
    DEFAULT_HOME,
    DEFAULT_LISTEN,
    ITEM_RETRIES,
    ITEM_TIMEOUT_S,
    MAX_DATAGRAMS_PER_POLL,
    MAX_RANGE_M,
    SYSTEM_ID,
)
from vpsim.mavlink.geodesy import Home, enu_to_geodetic, parse_home
from vpsim.mavlink.sitl.autopilot import Autopilot
from vpsim.mavlink.sitl.commands import Commands
from vpsim.mavlink.sitl.failsafe import LinkLoss, LinkWatch
from vpsim.mavlink.sitl.flight import SitlFlight
from vpsim.mavlink.sitl.link import Radio
from vpsim.mavlink.sitl.protocol import MissionProtocol
from vpsim.mavlink.sitl.recorder import FlightRecorder
from vpsim.mavlink.sitl.streams import Streams

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SitlOptions:
    """How a SITL vehicle runs: its MAVLink link (``listen``, see ``link``), the WGS84
    ``home`` of the world origin ("LAT,LON,ALT" or a Home; None: ``DEFAULT_HOME``),
    ``realtime`` (pace the flight to the wall clock), the 32-byte ``signing_key`` that
    MAVLink 2 signing requires (None: no signing), the flight ``settings`` and vehicle
    ``params`` (None: the defaults), the mission upload's ``item_timeout_s`` and
    ``item_retries``, the ``link_loss`` failsafe (None: return to launch after 5 s) and the
    number of ``sorties`` (missions, each flown from a take-off to a landing, with a battery
    swap between) the flight takes before its folder is complete."""

    listen: str = DEFAULT_LISTEN
    home: Home | str | None = None
    realtime: bool = False
    signing_key: bytes | None = None
    settings: FlySettings | None = None
    params: QuadParams | None = None
    item_timeout_s: float = ITEM_TIMEOUT_S
    item_retries: int = ITEM_RETRIES
    link_loss: LinkLoss | None = None
    sorties: int = 1


def resolve_target(target: str | Path) -> Path:
    """The plan.json of a TARGET (``artifacts.plan_json_path``); none raises InputError."""
    path = artifacts.plan_json_path(target)
    if not path.is_file():
        raise InputError("no such file or folder" if not Path(target).exists() else
                         "no plan.json in this folder (nor in its plan/)", Path(target))
    return path


def _home(home: Home | str | None) -> Home:
    if home is None:
        return DEFAULT_HOME
    if isinstance(home, Home):
        return home.check()
    return parse_home(home)


class SitlVehicle:
    """The simulated vehicle for TARGET, writing its flight folder into ``out_dir``.

    Construct it (binds the link first, so a port in use fails fast), then :meth:`serve`
    until a mission has been flown and the flight folder written; :meth:`stop` from another
    thread ends serving early; :meth:`close` releases the socket and the simulation. Bad
    options and targets raise InputError."""

    def __init__(self, target: str | Path, out_dir: str | Path,
                 options: SitlOptions | None = None) -> None:
        options = options or SitlOptions()
        self.home = _home(options.home)
        settings = options.settings or FlySettings()
        settings.validate()
        link_loss = (options.link_loss or LinkLoss()).validate()
        if not (isinstance(options.sorties, int) and options.sorties >= 1):
            raise InputError(f"sorties must be a whole number >= 1, not {options.sorties!r}")
        key = options.signing_key
        if key is not None and len(key) != 32:
            raise InputError(f"a signing key has 32 bytes, not {len(key)}")
        plan_path = resolve_target(target)
        self.settings = settings
        self.params = options.params or QuadParams()
        self.realtime = bool(options.realtime)
        self.signing = key is not None
        self.flight: SitlFlight | None = None
        self.radio = Radio(options.listen, key)
        try:  # whatever fails from here on, the socket and the simulation are released
            self._start(plan_path, Path(out_dir), options, link_loss)
        except BaseException:
            self.close()
            raise

    def _start(self, plan_path: Path, out_dir: Path, options: SitlOptions,
               link_loss: LinkLoss) -> None:
        """The rest of the constructor, once the link is bound: the plan, the flight folder,
        the simulation (:class:`SitlFlight`) and the vehicle's parts."""
        self.plan = load_plan(plan_path, self.settings.image_scale)
        self.out_dir = out_dir
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.autopilot = Autopilot(self)
        try:
            self.flight = SitlFlight(self.plan, self.out_dir, self.settings, self.params,
                                     self.autopilot.on_step)
        except ValueError as exc:  # no free launch point beside the target
            raise InputError(f"no launch point: {exc}", self.plan.path) from exc
        reach = float(np.linalg.norm(self.flight.launch[:2]))
        if reach > MAX_RANGE_M:
            raise InputError(f"the launch point is {reach:.0f} m from the world origin (home): "
                             f"every mission would be refused (farther than {MAX_RANGE_M:g} m "
                             f"from home); plan the scene centred, without keep_position",
                             self.plan.path)
        self.protocol = MissionProtocol(self, options.item_timeout_s, options.item_retries)
        self.streams = Streams(self)
        self.commands = Commands(self)
        self.failsafe = LinkWatch(self, link_loss)
        self.recorder = FlightRecorder(self, options.sorties)
        self.deadline: float | None = None
        self.stop_requested = False
        self.idle_s = 0.0
        self.last_wall = time.perf_counter()
        self.boot_epoch = time.time()
        self.handlers = self._handlers()
        launch = enu_to_geodetic(self.flight.launch, self.home)
        log.info("sitl vehicle on %s (MAVLink 2, system %d, autopilot component %d, camera "
                 "component %d%s); home %s; launch point (%.2f, %.2f) m = %.7f, %.7f; images "
                 "%dx%d; %s", self.radio.link.listen, SYSTEM_ID, AUTOPILOT, CAMERA,
                 ", signing required" if self.signing else "", self.home.text(),
                 *self.flight.launch[:2], launch[0], launch[1], self.plan.intrinsics.width,
                 self.plan.intrinsics.height,
                 "real time" if self.realtime else "as fast as it can")

    def _handlers(self) -> dict[str, Callable]:
        """The handler of each message type the vehicle reads."""
        protocol, commands = self.protocol, self.commands
        return {
            "HEARTBEAT": self.failsafe.on_heartbeat,
            "COMMAND_LONG": commands.on_command_long,
            "COMMAND_INT": commands.on_command_int,
            "MISSION_COUNT": protocol.on_mission_count,
            "MISSION_ITEM_INT": protocol.on_mission_item,
            "MISSION_ITEM": protocol.on_mission_item,
            "MISSION_REQUEST_LIST": protocol.on_request_list,
            "MISSION_REQUEST_INT": protocol.on_mission_request,
            "MISSION_REQUEST": protocol.on_mission_request,
            "MISSION_ACK": protocol.on_mission_ack,
            "MISSION_CLEAR_ALL": protocol.on_clear_all,
            "MISSION_SET_CURRENT": protocol.on_set_current,
            "PARAM_REQUEST_LIST": commands.on_param_list,
            "PARAM_REQUEST_READ": commands.on_param_read,
            "PARAM_SET": commands.on_param_set,
            "TIMESYNC": commands.on_timesync,
        }

    # -- serving ---------------------------------------------------------------------------

    @property
    def port(self) -> int:
        """The local UDP port."""
        return self.radio.link.port

    @property
    def clock_s(self) -> float:
        """Time since boot (s): simulated while the simulation steps, wall time otherwise."""
        return self.idle_s + self.flight.session.time_s

    def stop(self) -> None:
        """Ask :meth:`serve` to end (thread-safe: a flag; a flight returns to launch first)."""
        self.stop_requested = True

    def serve(self, timeout_s: float | None = None, linger_s: float = 3.0) -> Path | None:
        """Serve MAVLink until the flight's missions (``SitlOptions.sorties``) have been flown,
        landed and written (then ``linger_s``
        more seconds, for the ground station to see the vehicle landed), ``timeout_s`` wall
        seconds have passed (a flight then returns to launch and is written) or :meth:`stop`
        is called. Returns captures.json's path, or None when no mission was flown."""
        start = time.perf_counter()
        self.deadline = None if timeout_s is None else start + float(timeout_s)
        self.last_wall = time.perf_counter()
        while True:
            self.autopilot.fly_pending()
            now = time.perf_counter()
            done_at = self.recorder.done_at
            if done_at is not None and now >= done_at + linger_s:
                break
            if self.stop_requested or (self.deadline is not None and now >= self.deadline):
                break
            wait = 0.05 if self.deadline is None else min(0.05, self.deadline - now)
            self.service(wait)
        self._log_counts()
        return self.recorder.captures_path

    def close(self) -> None:
        """Release the socket and the simulation (idempotent; also of a vehicle whose
        constructor failed half-way)."""
        self.radio.close()
        if self.flight is not None:
            self.flight.close()

    def __enter__(self) -> SitlVehicle:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _log_counts(self) -> None:
        radio = self.radio
        log.info("sitl: received %d messages (%s); sent %d; dropped: %s",
                 sum(radio.received.values()),
                 ", ".join(f"{k} {v}" for k, v in radio.received.most_common(8)),
                 sum(radio.sent.values()),
                 ", ".join(f"{k} {v}" for k, v in sorted(radio.stats.items())) or "none")

    def service(self, block_s: float = 0.0) -> None:
        """Receive and handle what came, run the mission-protocol timeouts and the link-loss
        failsafe, send the streams that are due; wait up to ``block_s`` for a datagram
        first."""
        link = self.radio.link
        if block_s > 0:
            link.wait(block_s)
        datagrams = link.receive()
        for data, addr in datagrams:
            for msg in self.radio.parse(data, addr):
                self.handle(msg)
        now = time.perf_counter()
        if not self.autopilot.stepping:
            self.idle_s += now - self.last_wall
        self.last_wall = now
        self.protocol.check_timeout(now)
        if len(datagrams) < MAX_DATAGRAMS_PER_POLL:  # (else a heartbeat may wait unread)
            self.failsafe.check(now)
        self.streams.send_due()

    def handle(self, msg) -> None:
        """Hand a received message to its handler (counted; errors logged and counted)."""
        kind = msg.get_type()
        self.radio.received[kind] += 1
        handler = self.handlers.get(kind)
        if handler is None:
            self.radio.stats["unhandled"] += 1
            return
        try:
            handler(msg)
        except Exception:
            log.exception("error handling %s (ignored)", kind)
            self.radio.stats["handler_errors"] += 1
