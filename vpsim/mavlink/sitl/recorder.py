"""The SITL vehicle's flight recorder: the mission being flown, its captures, and the flight
folder written once it has landed.

The folder is in the format of ``vpsim fly`` (captures.json, images/, masks/, telemetry.csv,
route.json: the legs flown, route.png), plus mission.plan (the mission as flown, a
QGroundControl plan), so that ``vpsim reconstruct`` and ``vpsim evaluate`` take it as they
take any flight. Viewpoint ids are the capture items' seq; a capture item flown twice (a
jump back) keeps its last capture; captures not flown are listed as skipped (before the
start item) or missed (the mission was cut short). A flight of several sorties (one mission
each, ``SitlOptions.sorties``, a battery swap after each landing) is one folder: sortie k's
viewpoint ids are ``SORTIE_ID_STRIDE`` x k + seq, its mission mission_sortie<k+1>.plan, and
the folder is written again after every landing. captures.json's ``sitl`` block records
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
from vpsim.fly.route import polyline_length
from vpsim.fly.session import sortie_record
from vpsim.fly.tour import PlannedView
from vpsim.mavlink.constants import SITL_ALGORITHM_VERSION
from vpsim.mavlink.files import write_qgc_plan
from vpsim.mavlink.sitl.protocol import StoredItem
from vpsim.mavlink.sitl.steps import Step

if TYPE_CHECKING:
    from vpsim.mavlink.sitl.vehicle import SitlVehicle

log = logging.getLogger(__name__)

SORTIE_ID_STRIDE = 100_000  # above any mission seq (uint16)


@dataclass
class FlownMission:
    """A mission being flown: its stored ``items``, ``steps`` and replay ``notes``, the
    capture ``views`` it plans (ids: seq + ``id_offset``), the item it started from, when
    (``start_s``) and from which leg, when it ended (``end_s``); the ``captures`` taken by
    viewpoint id (in the ``order`` taken), the ``missed`` ones and the unsafe-leg
    ``warnings``."""

    items: list[StoredItem]
    steps: list[Step]
    notes: list[str]
    views: list[PlannedView]
    start_seq: int
    id_offset: int = 0  # added to item seqs for viewpoint ids (a later sortie's)
    start_s: float = 0.0  # simulated time at its start ...
    first_leg: int = 0  # ... and its first leg in the flight's legs
    end_s: float = 0.0  # ... and once landed, at its end
    end_leg: int = 0  # ... and the leg after its last
    captures: dict[int, Capture] = field(default_factory=dict)
    order: list[int] = field(default_factory=list)
    missed: list[dict] = field(default_factory=list)
    warnings: list[dict] = field(default_factory=list)


class FlightRecorder:
    """What ``vehicle`` records: the mission being ``flown`` (None: none yet this sortie),
    the ``sorties`` flown before it, the number of sorties the flight takes (``n_sorties``)
    and, once written, the flight folder's ``captures_path`` and the wall-clock time the
    last sortie's was written (``done_at``, perf_counter s)."""

    def __init__(self, vehicle: SitlVehicle, n_sorties: int = 1) -> None:
        self.vehicle = vehicle
        self.n_sorties = n_sorties
        self.flown: FlownMission | None = None
        self.sorties: list[FlownMission] = []
        self.captures_path: Path | None = None
        self.done_at: float | None = None

    @property
    def more_sorties(self) -> bool:
        """Whether the flight takes another sortie after the one landing now."""
        return len(self.sorties) + (self.flown is not None) < self.n_sorties

    def begin(self, snapshot: tuple, start_seq: int) -> FlownMission:
        """Record the mission of ``snapshot`` (items, steps, notes) flown from ``start_seq``."""
        items, steps, notes = snapshot
        offset = SORTIE_ID_STRIDE * len(self.sorties)
        views = [PlannedView(s.seq + offset, s.position, s.direction) for s in steps
                 if s.kind == "capture"]
        flight = self.vehicle.flight
        self.flown = FlownMission(items, steps, notes, views, start_seq, offset,
                                  flight.session.time_s, len(flight.legs))
        return self.flown

    def warn(self, seq: int | None, clearance: float, text: str) -> None:
        """Record an unsafe leg (to item ``seq``; None: a return or landing)."""
        if self.flown is not None:
            self.flown.warnings.append({"seq": seq, "clearance_m": clearance, "text": text})

    def capture(self, step: Step, ok: bool) -> None:
        """The capture item ``step``: rendered and announced (CAMERA_IMAGE_CAPTURED, then
        MISSION_ITEM_REACHED) when the camera settled (``ok``), else recorded as missed."""
        vehicle, flown = self.vehicle, self.flown
        vid = step.seq + flown.id_offset
        if not ok:
            reason = f"did not settle within {vehicle.settings.capture_timeout_s} s"
            log.warning("capture item %d missed: %s", step.seq, reason)
            flown.missed.append({"viewpoint_id": vid, "reason": reason})
            vehicle.radio.statustext(mavlink.MAV_SEVERITY_WARNING, f"capture {step.seq} missed")
            return
        capture = vehicle.flight.session.capture(PlannedView(vid, step.position,
                                                             step.direction))
        flown.captures[vid] = capture
        flown.order.append(vid)
        index = len(flown.order) - 1
        vehicle.streams.send_image_captured(capture, index)
        vehicle.protocol.reached(step.seq)
        log.info("captured item %d (%d of %d): %s", step.seq, index + 1, len(flown.views),
                 capture.image)

    def _lists(self, flown: FlownMission) -> tuple[list[Capture], list[dict], list[dict]]:
        """captures.json's captures (the last of an item flown twice), missed and skipped of
        the sortie ``flown``."""
        captures = [flown.captures[vid] for vid in flown.order]
        done = set(flown.captures) | {m["viewpoint_id"] for m in flown.missed}
        skipped, missed = [], list(flown.missed)
        cut_short = self.vehicle.failsafe.cut_short
        for view in flown.views:
            if view.id in done:
                continue
            if view.id - flown.id_offset < flown.start_seq:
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
        """captures.json's ``sitl`` entry (the item counts and notes of the last sortie's
        mission)."""
        vehicle, flown = self.vehicle, self.flown
        home, radio = vehicle.home, vehicle.radio
        return {
            "n_sorties": len(self.sorties),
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
        """The sortie flown has landed (it took ``flight_wall_s`` wall seconds): write the
        flight folder of every sortie so far: telemetry, route, the missions, then
        captures.json. The flight is done (``done_at``) after its last sortie."""
        vehicle, flown = self.vehicle, self.flown
        session = vehicle.flight.session
        flown.end_s, flown.end_leg = session.time_s, len(vehicle.flight.legs)
        self.sorties.append(flown)
        captures, missed, skipped, views, sorties = [], [], [], [], []
        for sortie in self.sorties:
            c, m, s = self._lists(sortie)
            captures += c
            missed += m
            skipped += s
            views += sortie.views
            legs = vehicle.flight.legs[sortie.first_leg:sortie.end_leg]
            sorties.append(sortie_record(len(sortie.views), len(c),
                                         sum(polyline_length(leg) for leg in legs), None,
                                         sortie.end_s - sortie.start_s, vehicle.settings))
        session.set_cruise_speed(vehicle.settings.cruise_speed_mps)
        outcome = vehicle.flight.finish(captures, missed, skipped, views, flight_wall_s,
                                        sorties)
        home = vehicle.home
        names = ["mission.plan"] if self.n_sorties == 1 else \
            [f"mission_sortie{k}.plan" for k in range(1, len(self.sorties) + 1)]
        for name, sortie in zip(names, self.sorties, strict=True):
            write_qgc_plan(vehicle.out_dir / name, [s.item for s in sortie.items], home)
        sitl = self._sitl_block()
        input_hash = artifacts.settings_hash(
            vehicle.plan.path, [[dataclasses.astuple(s.item) for s in sortie.items]
                                for sortie in self.sorties],
            [home.lat_deg, home.lon_deg, home.alt_m],
            dataclasses.asdict(vehicle.settings), dataclasses.asdict(vehicle.params),
            SITL_ALGORITHM_VERSION)
        wall = max(flight_wall_s, 1e-9)
        record = session.captures_record(outcome, input_hash, wall, names[0], sitl)
        path = record.write(vehicle.out_dir / CapturesRecord.FILE)
        s = record.summary
        log.info("flight: sortie %d of %d landed; %d of %d captures (%d missed, %d skipped); "
                 "%.0f s simulated in %.1f s", len(self.sorties), self.n_sorties,
                 s["n_captured"], s["n_planned"], s["n_missed"], s["n_skipped"],
                 s["sim_time_s"], wall)
        log.info("wrote %s", path)
        self.captures_path = path
        self.flown = None
        if len(self.sorties) >= self.n_sorties:
            self.done_at = time.perf_counter()
