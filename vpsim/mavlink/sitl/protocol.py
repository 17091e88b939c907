"""The SITL vehicle's mission protocol (https://mavlink.io/en/services/mission.html), mission
type MISSION: the mission store, its upload and download.

Upload
    MISSION_COUNT -> MISSION_REQUEST_INT per item (MISSION_ITEM_INT or the legacy
    MISSION_ITEM accepted), re-requested after ``item_timeout_s`` (1.5 s) up to
    ``item_retries`` (5) times and whenever an item comes out of order, abandoned after the
    last retry (MISSION_ACK MAV_MISSION_OPERATION_CANCELLED); a new MISSION_COUNT from the
    same ground station restarts it at once (as ArduPilot does), one from another is denied
    (MAV_MISSION_DENIED) until the upload ends or is abandoned; MISSION_ACK at the end:
    MAV_MISSION_ACCEPTED once the mission replays as flyable (``steps``), else the
    MAV_MISSION_RESULT saying why (MAV_MISSION_INVALID: an item the replay cannot read, a
    position not finite or farther than ``MAX_RANGE_M`` from home;
    MAV_MISSION_INVALID_PARAM5_X / PARAM6_Y: a latitude / longitude off the globe, or a
    legacy float x / y that MISSION_ITEM_INT cannot carry), with a STATUSTEXT naming the
    item; the mission stored before is kept.
Download
    MISSION_REQUEST_LIST -> MISSION_COUNT, MISSION_REQUEST_INT / MISSION_REQUEST answered
    with the items exactly as uploaded. MISSION_CLEAR_ALL, MISSION_SET_CURRENT.
Fence and rally
    Empty; an upload of a non-empty one gets MAV_MISSION_UNSUPPORTED.

MISSION_CURRENT (streamed, and sent whenever the mission or its current item changes)
follows the item being flown, MISSION_ITEM_REACHED each navigation item reached.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from vpsim.mavlink.constants import (
    AUTOPILOT,
    GLOBAL_FRAMES,
    INT32_MAX,
    MAX_MISSION_ITEMS,
    MISSION,
    MISSION_TYPE,
)
from vpsim.mavlink.items import MissionItem, has_location, item_from_message
from vpsim.mavlink.sitl.steps import MissionRejected, Step, replay_mission

if TYPE_CHECKING:
    from vpsim.mavlink.sitl.vehicle import SitlVehicle

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StoredItem:
    """An uploaded item exactly as it came (x, y as the MISSION_ITEM_INT integers; the floats
    too when it came as a legacy MISSION_ITEM) and as a :class:`items.MissionItem`."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float
    legacy_xy: tuple[float, float] | None
    item: MissionItem

    @classmethod
    def from_message(cls, msg) -> StoredItem:
        """The item a MISSION_ITEM_INT or MISSION_ITEM carries; MissionRejected (with the
        MAV_MISSION_INVALID_PARAM5_X / PARAM6_Y result) when its x or y cannot be flown or
        sent back: a latitude off +-90 or a longitude off +-180 degrees of a positional item
        in a global frame, or a legacy float that does not fit MISSION_ITEM_INT's int32."""
        legacy = msg.get_type() == "MISSION_ITEM"
        if legacy:
            scale = 1e7 if msg.frame in GLOBAL_FRAMES else 1.0
            x = int(round(msg.x * scale)) if math.isfinite(msg.x) else 0
            y = int(round(msg.y * scale)) if math.isfinite(msg.y) else 0
        else:
            x, y = int(msg.x), int(msg.y)
        item = item_from_message(msg)
        located = msg.frame in GLOBAL_FRAMES and has_location(msg.command)
        for name, wire, value, limit, result in (
                ("x", x, item.x, 90.0, mavlink.MAV_MISSION_INVALID_PARAM5_X),
                ("y", y, item.y, 180.0, mavlink.MAV_MISSION_INVALID_PARAM6_Y)):
            if abs(wire) > INT32_MAX or (located and math.isfinite(value) and abs(value) > limit):
                raise MissionRejected(result, f"item {msg.seq} {name} out of range")
        return cls(int(msg.seq), int(msg.frame), int(msg.command), int(msg.current),
                   int(msg.autocontinue), (msg.param1, msg.param2, msg.param3, msg.param4),
                   x, y, float(msg.z), (msg.x, msg.y) if legacy else None, item)

    def legacy_floats(self) -> tuple[float, float]:
        if self.legacy_xy is not None:
            return self.legacy_xy
        scale = 1e-7 if self.frame in GLOBAL_FRAMES else 1.0
        return self.x * scale, self.y * scale


@dataclass
class Upload:
    """An upload under way: from ``partner`` (system, component), ``count`` items, the
    ``items`` received so far, the wall-clock ``deadline`` (perf_counter s) of the next one
    and the ``retries`` of it so far."""

    partner: tuple[int, int]
    count: int
    items: list[StoredItem]
    deadline: float
    retries: int = 0


class MissionProtocol:
    """The mission store of ``vehicle`` and the protocol that fills and reads it: the stored
    ``items`` and their replay, the ``current_seq`` item, the ``mission_state`` of
    MISSION_CURRENT and the ``upload`` under way (None: none)."""

    def __init__(self, vehicle: SitlVehicle, item_timeout_s: float, item_retries: int) -> None:
        self.vehicle = vehicle
        self.radio = vehicle.radio
        self.item_timeout_s = float(item_timeout_s)
        self.item_retries = int(item_retries)
        self.items: list[StoredItem] = []
        self.replayed: tuple[list[Step], list[str]] = ([], [])
        self.current_seq = 0
        self.mission_state = mavlink.MISSION_STATE_NO_MISSION
        self.upload: Upload | None = None

    def snapshot(self) -> tuple | None:
        """(items, steps, replay notes) of the stored mission (replayed when it was stored),
        None when there is none."""
        if not self.items:
            return None
        return (self.items, *self.replayed)

    def send_current(self) -> None:
        """MISSION_CURRENT: the current item, the mission's size and state, and whether the
        vehicle flies it."""
        total = len(self.items) if self.items else 0xFFFF
        state = mavlink.MISSION_STATE_NO_MISSION if not self.items else self.mission_state
        mode = 1 if self.vehicle.autopilot.mode == MISSION else 2
        self.radio.send(self.radio.mav.mission_current_encode(min(self.current_seq, 0xFFFF),
                                                              total, state, mode))

    def set_current(self, seq: int) -> None:
        """Make item ``seq`` current (a mission being flown jumps there)."""
        self.current_seq = seq
        self.vehicle.autopilot.jump(seq)
        self.send_current()

    def reached(self, seq: int) -> None:
        """MISSION_ITEM_REACHED for item ``seq``."""
        self.radio.send(self.radio.mav.mission_item_reached_encode(seq))

    # -- upload ------------------------------------------------------------------------------

    def _ack(self, msg, result: int, mission_type: int = MISSION_TYPE) -> None:
        self.radio.send(self.radio.mav.mission_ack_encode(
            msg.get_srcSystem(), msg.get_srcComponent(), result, mission_type))

    def _request_item(self) -> None:
        up = self.upload
        self.radio.send(self.radio.mav.mission_request_int_encode(
            up.partner[0], up.partner[1], len(up.items), MISSION_TYPE))

    def on_mission_count(self, msg) -> None:
        if self.radio.addressed(msg) != AUTOPILOT:
            return
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.mission_type != MISSION_TYPE:
            self._ack(msg, mavlink.MAV_MISSION_ACCEPTED if msg.count == 0
                      else mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)
            return
        if self.upload is not None and self.upload.partner != partner:
            self._ack(msg, mavlink.MAV_MISSION_DENIED)  # busy with another upload
            return
        if msg.count > MAX_MISSION_ITEMS:
            self._ack(msg, mavlink.MAV_MISSION_NO_SPACE)
            return
        if msg.count == 0:
            self.upload = None
            self.store([])
            self._ack(msg, mavlink.MAV_MISSION_ACCEPTED)
            return
        if self.upload is not None:  # the same partner starts again (ArduPilot's way)
            log.info("mission upload restarted by %d/%d after %d of %d items", *partner,
                     len(self.upload.items), self.upload.count)
            self.radio.stats["upload_restarts"] += 1
        log.info("mission upload: %d items from %d/%d", msg.count, *partner)
        self.upload = Upload(partner, int(msg.count), [],
                             time.perf_counter() + self.item_timeout_s)
        self._request_item()

    def on_mission_item(self, msg) -> None:
        if self.radio.addressed(msg) != AUTOPILOT:
            return
        up = self.upload
        if msg.mission_type != MISSION_TYPE or up is None or \
                up.partner != (msg.get_srcSystem(), msg.get_srcComponent()):
            self.radio.stats["unexpected_items"] += 1
            return
        if msg.seq != len(up.items):
            self.radio.stats["out_of_order_items"] += 1
            log.debug("mission item %d while expecting %d: asking again", msg.seq,
                      len(up.items))
            self._request_item()
            return
        try:
            up.items.append(StoredItem.from_message(msg))
            up.deadline = time.perf_counter() + self.item_timeout_s
            up.retries = 0
            if len(up.items) < up.count:
                self._request_item()
                return
            self.upload = None
            replayed = replay_mission([s.item for s in up.items], self.vehicle.home,
                                      self.vehicle.flight.launch)
        except MissionRejected as exc:
            self.upload = None
            log.warning("mission upload from %d/%d rejected: %s (the stored mission is kept)",
                        *up.partner, exc.text)
            self.radio.statustext(mavlink.MAV_SEVERITY_ERROR, f"mission rejected: {exc.text}")
            self._ack(msg, exc.result)
            return
        self.store(up.items, replayed)
        self._ack(msg, mavlink.MAV_MISSION_ACCEPTED)

    def check_timeout(self, now: float) -> None:
        """Ask again for the item an upload waits for once its deadline (``now``,
        perf_counter s) has passed; abandon the upload after the last retry."""
        up = self.upload
        if up is None or now < up.deadline:
            return
        if up.retries >= self.item_retries:
            log.warning("mission upload abandoned: no item %d after %d requests",
                        len(up.items), up.retries + 1)
            self.radio.send(self.radio.mav.mission_ack_encode(
                up.partner[0], up.partner[1], mavlink.MAV_MISSION_OPERATION_CANCELLED,
                MISSION_TYPE))
            self.upload = None
            return
        up.retries += 1
        up.deadline = time.perf_counter() + self.item_timeout_s
        self.radio.stats["item_rerequests"] += 1
        self._request_item()

    def store(self, items: list[StoredItem],
              replayed: tuple[list[Step], list[str]] | None = None) -> None:
        """Store a mission (its items and :func:`steps.replay_mission`'s steps and
        notes); [] clears."""
        self.items = list(items)
        self.replayed = replayed or ([], [])
        self.current_seq = 0
        self.mission_state = (mavlink.MISSION_STATE_NOT_STARTED if items
                              else mavlink.MISSION_STATE_NO_MISSION)
        if items:
            steps, notes = replayed
            n = sum(s.kind == "capture" for s in steps)
            log.info("mission stored: %d items, %d captures%s", len(items), n,
                     f"; {len(notes)} items skipped by the replay" if notes else "")
        else:
            log.info("mission cleared")
        self.send_current()

    # -- download and the rest -----------------------------------------------------------------

    def on_request_list(self, msg) -> None:
        if self.radio.addressed(msg) != AUTOPILOT:
            return
        count = len(self.items) if msg.mission_type == MISSION_TYPE else 0
        self.radio.send(self.radio.mav.mission_count_encode(
            msg.get_srcSystem(), msg.get_srcComponent(), count, msg.mission_type))

    def on_mission_request(self, msg) -> None:
        if self.radio.addressed(msg) != AUTOPILOT:
            return
        if msg.mission_type != MISSION_TYPE or not 0 <= msg.seq < len(self.items):
            self._ack(msg, mavlink.MAV_MISSION_INVALID_SEQUENCE, msg.mission_type)
            return
        s = self.items[msg.seq]
        target = (msg.get_srcSystem(), msg.get_srcComponent())
        mav = self.radio.mav
        if msg.get_type() == "MISSION_REQUEST_INT":
            out = mav.mission_item_int_encode(*target, s.seq, s.frame, s.command, s.current,
                                              s.autocontinue, *s.params, s.x, s.y, s.z,
                                              MISSION_TYPE)
        else:
            out = mav.mission_item_encode(*target, s.seq, s.frame, s.command, s.current,
                                          s.autocontinue, *s.params, *s.legacy_floats(),
                                          s.z, MISSION_TYPE)
        self.radio.send(out)

    def on_mission_ack(self, msg) -> None:
        if self.radio.addressed(msg) != AUTOPILOT:
            return
        up = self.upload
        if up is not None and up.partner == (msg.get_srcSystem(), msg.get_srcComponent()):
            log.info("mission upload cancelled by the ground station (ack %d)", msg.type)
            self.upload = None

    def on_clear_all(self, msg) -> None:
        if self.radio.addressed(msg) != AUTOPILOT:
            return
        if msg.mission_type in (MISSION_TYPE, mavlink.MAV_MISSION_TYPE_ALL):
            self.upload = None
            self.store([])
        self._ack(msg, mavlink.MAV_MISSION_ACCEPTED, msg.mission_type)

    def on_set_current(self, msg) -> None:
        if self.radio.addressed(msg) != AUTOPILOT:
            return
        if 0 <= msg.seq < len(self.items):
            self.set_current(int(msg.seq))
        else:
            self.send_current()
