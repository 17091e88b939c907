"""The SITL vehicle's flight recorder: the mission being flown, its captures, and the flight
folder written once it has landed.

The folder is in the format of ``vpsim fly`` (captures.json, images/, masks/, telemetry.csv,
route.json: the legs flown, route.png), plus mission.plan (the mission as flown, a
QGroundControl plan), so that ``vpsim reconstruct`` and ``vpsim evaluate`` take it as they
take any flight. Viewpoint ids are the capture items' seq; a capture item flown twice (a
jump back) keeps its last capture; captures not flown are listed as skipped (before the
start item) or missed (the mission was cut short). captures.json's ``sitl`` block records
the link, home and launch point, the replay's notes, the unsafe legs, the message counts,
what was dropped and the link-loss failsafe's events.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from vpsim.core import artifacts
from vpsim.core.records import Capture, CapturesRecord
from vpsim.fly.tour import PlannedView
from vpsim.mavlink.constants import SITL_ALGORITHM_VERSION
from vpsim.mavlink.files import write_qgc_plan
from vpsim.mavlink.sitl.protocol import StoredItem
from vpsim.mavlink.sitl.steps import Step

if TYPE_CHECKING:
    from vpsim.mavlink.sitl.vehicle import SitlVehicle

log = logging.getLogger(__name__)


@dataclass
class FlownMission:
    """A mission being flown: its stored ``items``, ``steps`` and replay ``notes``, the
    capture ``views`` it plans, the item it started from; the ``captures`` taken by item seq
    (in the ``order`` taken), the ``missed`` ones and the unsafe-leg ``warnings``."""

    items: list[StoredItem]
    steps: list[Step]
    notes: list[str]
    views: list[PlannedView]
    start_seq: int
    captures: dict[int, Capture] = field(default_factory=dict)
    order: list[int] = field(default_factory=list)
    missed: list[dict] = field(default_factory=list)
    warnings: list[dict] = field(default_factory=list)


class FlightRecorder:
    """What ``vehicle`` records: the mission being ``flown`` (None: none yet this flight) and,
    once written, the flight folder's ``captures_path`` and the wall-clock time it was
    written (``done_at``, perf_counter s)."""

    def __init__(self, vehicle: SitlVehicle) -> None:
        self.vehicle = vehicle
        self.flown: FlownMission | None = None
        self.captures_path: Path | None = None
        self.done_at: float | None = None

    def begin(self, snapshot: tuple, start_seq: int) -> FlownMission:
        """Record the mission of ``snapshot`` (items, steps, notes) flown from ``start_seq``."""
        items, steps, notes = snapshot
        views = [PlannedView(s.seq, s.position, s.direction) for s in steps
                 if s.kind == "capture"]
        self.flown = FlownMission(items, steps, notes, views, start_seq)
        return self.flown

    def warn(self, seq: int | None, clearance: float, text: str) -> None:
        """Record an unsafe leg (to item ``seq``; None: a return or landing)."""
        if self.flown is not None:
            self.flown.warnings.append({"seq": seq, "clearance_m": clearance, "text": text})

    def capture(self, step: Step, ok: bool) -> None:
        """The capture item ``step``: rendered and announced (CAMERA_IMAGE_CAPTURED, then
        MISSION_ITEM_REACHED) when the camera settled (``ok``), else recorded as missed."""
        vehicle, flown = self.vehicle, self.flown
        if not ok:
            reason = f"did not settle within {vehicle.settings.capture_timeout_s} s"
            log.warning("capture item %d missed: %s", step.seq, reason)
            flown.missed.append({"viewpoint_id": step.seq, "reason": reason})
            vehicle.radio.statustext(mavlink.MAV_SEVERITY_WARNING, f"capture {step.seq} missed")
            return
        capture = vehicle.flight.session.capture(PlannedView(step.seq, step.position,
                                                             step.direction))
        flown.captures[step.seq] = capture
        flown.order.append(step.seq)
        index = len(flown.order) - 1
        vehicle.streams.send_image_captured(capture, index)
        vehicle.protocol.reached(step.seq)
        log.info("captured item %d (%d of %d): %s", step.seq, index + 1, len(flown.views),
                 capture.image)

    def _lists(self) -> tuple[list[Capture], list[dict], list[dict]]:
        """captures.json's captures (the last of an item flown twice), missed and skipped."""
        flown = self.flown
        captures = [flown.captures[seq] for seq in flown.order]
        done = set(flown.captures) | {m["viewpoint_id"] for m in flown.missed}
        skipped, missed = [], list(flown.missed)
        cut_short = self.vehicle.failsafe.cut_short
        for view in flown.views:
            if view.id in done:
                continue
            if view.id < flown.start_seq:
                skipped.append({"viewpoint_id": view.id,
                                "reason": f"before the start item {flown.start_seq}"})
            else:
                why = f" ({cut_short})" if cut_short else ""
                missed.append({"viewpoint_id": view.id,
                               "reason": f"not flown: the mission was cut short{why}"})
        # duplicates (a jump back) keep the last capture of an item
        seen: dict[int, Capture] = {}
        for capture in captures:
            seen[capture.viewpoint_id] = capture
        return list(seen.values()), missed, skipped

    def _sitl_block(self) -> dict:
        """captures.json's ``sitl`` entry."""
        vehicle, flown = self.vehicle, self.flown
        home, radio = vehicle.home, vehicle.radio
        return {
            "listen": radio.link.listen,
            "home": [home.lat_deg, home.lon_deg, home.alt_m],
            "launch": vehicle.flight.launch,
            "realtime": vehicle.realtime,
            "signing": vehicle.signing,
            "n_items": len(flown.items),
            "start_seq": flown.start_seq,
            "replay_notes": flown.notes,
            "leg_warnings": flown.warnings,
            "messages_received": dict(radio.received),
            "messages_sent": dict(radio.sent),
            "datagrams_received": radio.datagrams,
            "dropped": dict(radio.stats),
            "link_loss": vehicle.failsafe.link_loss.to_json(),
            "failsafe": list(vehicle.failsafe.events),
        }

    def write(self, flight_wall_s: float) -> None:
        """Write the flight folder of the mission flown (the flight took ``flight_wall_s``
        wall seconds): telemetry, route, mission.plan, then captures.json."""
        vehicle, flown = self.vehicle, self.flown
        captures, missed, skipped = self._lists()
        session = vehicle.flight.session
        session.set_cruise_speed(vehicle.settings.cruise_speed_mps)
        outcome = vehicle.flight.finish(captures, missed, skipped, flown.views, flight_wall_s)
        home = vehicle.home
        mission_file = write_qgc_plan(vehicle.out_dir / "mission.plan",
                                      [s.item for s in flown.items], home)
        sitl = self._sitl_block()
        input_hash = artifacts.settings_hash(
            vehicle.plan.path, [dataclasses.astuple(s.item) for s in flown.items],
            [home.lat_deg, home.lon_deg, home.alt_m],
            dataclasses.asdict(vehicle.settings), dataclasses.asdict(vehicle.params),
            SITL_ALGORITHM_VERSION)
        wall = max(flight_wall_s, 1e-9)
        record = session.captures_record(outcome, input_hash, wall, mission_file.name, sitl)
        path = record.write(vehicle.out_dir / CapturesRecord.FILE)
        s = record.summary
        log.info("flight: %d of %d captures (%d missed, %d skipped); %.0f s simulated in "
                 "%.1f s", s["n_captured"], s["n_planned"], s["n_missed"], s["n_skipped"],
                 s["sim_time_s"], wall)
        log.info("wrote %s", path)
        self.captures_path = path
        self.done_at = time.perf_counter()
