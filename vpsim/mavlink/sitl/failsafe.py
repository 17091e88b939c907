"""The SITL vehicle's data-link-loss failsafe (``LinkLoss``; PX4's COM_DL_LOSS_T and
NAV_DLL_ACT).

The ground station whose command started the flight (take-off, mission start; a later
flight command hands control to its sender) is watched: ``timeout_s`` (5 s) without a
HEARTBEAT from it (same system and component) while flying, and the vehicle applies
``action``: "rtl" (default, as PX4: return along the collision-free path and land), "land"
(straight down where it is; a descent through the target is flown and reported as any
unsafe leg) or "continue" (the mission, or the hold, goes on). It says so by STATUSTEXT
("data link lost: returning to launch") and records the event in captures.json
(``sitl.failsafe``: event, simulated ``time_s``, wall-clock ``silent_s``, mode, the item
``seq`` it was at, the action); the captures taken are written as after any flight, the
ones not flown listed as missed ("cut short (data link lost: ...)"). A HEARTBEAT from it
again before landing is announced ("data link regained") and recorded; the return or
landing goes on (a ground station may then command again: a mission cannot be restarted
from a return). During a return or landing a loss is only reported. A ground station that
never sent a HEARTBEAT is not watched (warned at take-off), as PX4 does.

The timeout is wall-clock time, not simulated time: the ground station sends its heartbeats
on the wall clock (1 Hz), and as fast as it can the simulation runs many simulated seconds
per wall second, so a simulated timeout would cut a healthy link. With ``realtime`` both
clocks agree; as fast as it can, the vehicle flies farther (in simulated time) before it
reacts than a real one would. Datagrams are read before the check, and no loss is declared
while unread ones may still hold the heartbeat.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from vpsim.core.errors import InputError
from vpsim.mavlink.constants import (
    HOLD,
    LINK_LOSS_ACTIONS,
    LINK_LOSS_TIMEOUT_S,
    MAX_GCS_TRACKED,
    MISSION,
    MODE_NAMES,
    TAKEOFF,
)

if TYPE_CHECKING:
    from vpsim.mavlink.sitl.vehicle import SitlVehicle

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LinkLoss:
    """The data-link-loss failsafe (PX4's COM_DL_LOSS_T and NAV_DLL_ACT): after
    ``timeout_s`` seconds of wall-clock time without a HEARTBEAT from the ground station that
    commands the flight, ``action``: "rtl" (return to launch and land), "land" (land straight
    below) or "continue" (fly on)."""

    timeout_s: float = LINK_LOSS_TIMEOUT_S
    action: str = "rtl"

    def validate(self) -> LinkLoss:
        """This failsafe, or InputError naming the bad value."""
        t = self.timeout_s
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not (
                math.isfinite(t) and t > 0):
            raise InputError(f"link-loss timeout must be a positive number of seconds, not "
                             f"{t!r}")
        if self.action not in LINK_LOSS_ACTIONS:
            raise InputError(f"link-loss action must be one of {', '.join(LINK_LOSS_ACTIONS)}, "
                             f"not {self.action!r}")
        return self

    def to_json(self) -> dict:
        return {"timeout_s": float(self.timeout_s), "action": self.action, "clock": "wall"}


class LinkWatch:
    """``vehicle``'s watch on the data link: the last HEARTBEAT (perf_counter s) of the
    latest ground stations, the sender of the command being handled (``commander``), the
    ground station whose commands the flight follows (``controller``), whether its link is
    ``lost``, this flight's link ``events`` and why the mission was ``cut_short`` ("": it
    was not)."""

    def __init__(self, vehicle: SitlVehicle, link_loss: LinkLoss) -> None:
        self.vehicle = vehicle
        self.link_loss = link_loss
        self.heartbeats: dict[tuple[int, int], float] = {}
        self.commander: tuple[int, int] | None = None
        self.controller: tuple[int, int] | None = None
        self.lost = False
        self.lost_since = 0.0
        self.events: list[dict] = []
        self.cut_short = ""

    def start_flight(self) -> None:
        """A flight begins: no loss, no events; warn when the controller is not watched."""
        self.lost = False
        self.events = []
        self.cut_short = ""
        if self.controller not in self.heartbeats:
            log.warning("no HEARTBEAT heard from the ground station that commanded the flight "
                        "(%s): the link-loss failsafe is off for this flight", self.controller)
            self.vehicle.radio.statustext(mavlink.MAV_SEVERITY_WARNING,
                                          "no GCS heartbeat: link-loss failsafe off")

    def on_heartbeat(self, msg) -> None:
        """Note the sender's HEARTBEAT (the latest ``MAX_GCS_TRACKED`` senders are kept); the
        controlling ground station's ends a link loss."""
        key = (msg.get_srcSystem(), msg.get_srcComponent())
        now = time.perf_counter()
        self.heartbeats.pop(key, None)
        self.heartbeats[key] = now
        while len(self.heartbeats) > MAX_GCS_TRACKED:
            del self.heartbeats[next(iter(self.heartbeats))]
        if self.lost and key == self.controller:
            self.lost = False
            self._event("regained", now - self.lost_since, None)
            mode = MODE_NAMES[self.vehicle.autopilot.mode]
            self.vehicle.radio.statustext(mavlink.MAV_SEVERITY_NOTICE,
                                          f"data link regained ({mode})")

    def check(self, now: float) -> None:
        """The failsafe: while flying, ``link_loss.timeout_s`` wall seconds (``now``:
        perf_counter s) without a HEARTBEAT from the controlling ground station apply
        ``link_loss.action`` (in take-off, hold or mission; a return or landing goes on)."""
        pilot = self.vehicle.autopilot
        if not pilot.stepping or self.lost or self.controller is None:
            return
        last = self.heartbeats.get(self.controller)
        if last is None or now - last <= self.link_loss.timeout_s:
            return
        self.lost = True
        self.lost_since = last
        action = self.link_loss.action if pilot.mode in (TAKEOFF, HOLD, MISSION) else "none"
        if action in ("rtl", "land"):
            pilot.override((action,))
            self.cut_short = "data link lost: " + ("return to launch" if action == "rtl"
                                                   else "landed")
        self._event("lost", now - last, action)
        mode = MODE_NAMES[pilot.mode]
        doing = {"rtl": "returning to launch", "land": "landing",
                 "continue": f"continuing ({mode})", "none": f"already in {mode}"}[action]
        log.warning("no HEARTBEAT from ground station %d/%d for %.1f s: data link lost, %s",
                    *self.controller, now - last, doing)
        self.vehicle.radio.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"data link lost: {doing}")

    def _event(self, event: str, silent_s: float, action: str | None) -> None:
        """Record a link loss or its end for captures.json: simulated ``time_s``, the
        wall-clock seconds ``silent_s`` since the last HEARTBEAT, mode and item."""
        vehicle = self.vehicle
        record = {"event": f"data link {event}", "time_s": vehicle.flight.session.time_s,
                  "silent_s": round(silent_s, 3), "mode": MODE_NAMES[vehicle.autopilot.mode],
                  "seq": vehicle.protocol.current_seq}
        if action is not None:
            record["action"] = action
        self.events.append(record)
