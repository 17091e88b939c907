"""The mission as the SITL vehicle flies it: the uploaded items replayed into steps.

The mission is replayed with :func:`vpsim.mavlink.replay.items_to_captures` (positions, gimbal,
yaw, region of interest), probing the vehicle's position and camera direction after each
navigation item: each step is a take-off, a waypoint (goto, with its hold time), a capture,
a landing, a return to launch or a speed change, at the camera position and direction the
replay gives there. A mission is refused (``MissionRejected``, with the MAV_MISSION_RESULT of
its MISSION_ACK) when the replay cannot read an item (MAV_MISSION_INVALID, the first such
item named) or gives a position that is not finite or farther than ``MAX_RANGE_M`` from
home. Items are numbered from 0 (PX4's way); an item 0 that is a NAV_WAYPOINT at the launch
point (or home) with an AMSL altitude on the ground, as MAVProxy sends a WPL file's home line
to ArduPilot, is taken as the home position and not flown.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from vpsim.mavlink.constants import (
    AMSL_FRAMES,
    CMD_DO_CHANGE_SPEED,
    CMD_IMAGE_START_CAPTURE,
    CMD_NAV_LAND,
    CMD_NAV_LOITER_TIME,
    CMD_NAV_RETURN_TO_LAUNCH,
    CMD_NAV_TAKEOFF,
    CMD_NAV_WAYPOINT,
    FRAME_MISSION,
    MAX_RANGE_M,
    NAV_POSITION_COMMANDS,
    PROBE_SEQ,
)
from vpsim.mavlink.geodesy import Home, geodetic_to_enu
from vpsim.mavlink.items import MissionItem
from vpsim.mavlink.replay import items_to_captures

log = logging.getLogger(__name__)


class MissionRejected(Exception):
    """A mission (or one of its items) the vehicle will not store: ``result`` the
    MAV_MISSION_RESULT its MISSION_ACK carries, ``text`` why (short: it goes out as
    STATUSTEXT after "mission rejected: ")."""

    def __init__(self, result: int, text: str) -> None:
        super().__init__(text)
        self.result = result
        self.text = text


@dataclass(frozen=True)
class Step:
    """One thing the vehicle does: ``kind`` "takeoff", "goto", "capture", "land", "rtl" or
    "speed"; the item's ``seq``; the camera position (3,) ENU and unit direction (3,) the
    replay gives there; ``value`` the hold time (s) of a goto or the speed (m/s)."""

    kind: str
    seq: int
    position: np.ndarray
    direction: np.ndarray
    value: float = 0.0


def mission_steps(items: list[MissionItem], home: Home
                  ) -> tuple[list[Step], list[str]]:
    """The steps of a mission, in order, and the replay's notes on items it skipped.

    Positions and directions come from :func:`vpsim.mavlink.replay.items_to_captures`, run on
    the items with a one-image probe capture after every navigation item (so the probe reads
    where the replay has the vehicle and where its camera looks)."""
    nan = float("nan")
    probed: list[MissionItem] = []
    for item in items:
        probed.append(item)
        if item.command in NAV_POSITION_COMMANDS or \
                item.command == CMD_NAV_RETURN_TO_LAUNCH:
            probed.append(MissionItem(PROBE_SEQ + item.seq, FRAME_MISSION,
                                      CMD_IMAGE_START_CAPTURE, 0.0, 0.0, 1.0,
                                      0.0, 0.0, 0.0, nan))
    shots, notes = items_to_captures(probed, home)
    by_seq = {item.seq: item for item in items}
    steps: list[Step] = []
    for shot in shots:
        position = np.asarray(shot.position, dtype=np.float64)
        direction = np.asarray(shot.direction, dtype=np.float64)
        direction = direction / max(np.linalg.norm(direction), 1e-12)
        if shot.seq < PROBE_SEQ:
            steps.append(Step("capture", int(shot.seq), position, direction))
            continue
        item = by_seq[shot.seq - PROBE_SEQ]
        kind = {CMD_NAV_TAKEOFF: "takeoff", CMD_NAV_LAND: "land",
                CMD_NAV_RETURN_TO_LAUNCH: "rtl"}.get(item.command, "goto")
        hold = 0.0
        if item.command in (CMD_NAV_WAYPOINT, CMD_NAV_LOITER_TIME) and \
                math.isfinite(item.param1) and item.param1 > 0:
            hold = float(item.param1)
        steps.append(Step(kind, item.seq, position, direction, hold))
    for item in items:
        if item.command == CMD_DO_CHANGE_SPEED and math.isfinite(item.param2) and \
                item.param2 > 0:
            steps.append(Step("speed", item.seq, np.zeros(3), np.zeros(3), float(item.param2)))
    steps.sort(key=lambda s: s.seq)  # stable: the replay's order within an item is kept
    return steps, notes


def _first_unreadable(items: list[MissionItem], home: Home) -> int:
    """The seq of the first item :func:`mission_steps` fails on (bisected: the replay reads
    the items in order, so once a prefix fails every longer one does)."""
    lo, hi = 0, len(items) - 1
    while lo < hi:
        mid = (lo + hi) // 2
        try:
            mission_steps(items[:mid + 1], home)
            lo = mid + 1
        except Exception:
            hi = mid
    return items[lo].seq


def replay_mission(items: list[MissionItem], home: Home, launch: np.ndarray
                   ) -> tuple[list[Step], list[str]]:
    """The steps and replay notes of a mission flown from ``launch`` (3,) m ENU;
    MissionRejected when it cannot be flown: the replay fails on an item, or gives a position
    that is not finite or one farther than ``MAX_RANGE_M`` from home. An item 0 that is
    ArduPilot's home is not flown."""
    home_item = len(items) > 1 and is_home_item(items[0], home, launch)
    flown = items[1:] if home_item else items
    try:
        steps, notes = mission_steps(flown, home)
    except Exception as exc:  # a mission the replay cannot read
        seq = _first_unreadable(flown, home)
        log.warning("mission rejected: the replay fails on item %d (%s: %s)", seq,
                    type(exc).__name__, exc)
        raise MissionRejected(mavlink.MAV_MISSION_INVALID,
                              f"item {seq} unreadable") from exc
    for step in steps:
        if step.kind == "speed":
            continue
        bad = not (np.all(np.isfinite(step.position)) and np.all(np.isfinite(
            step.direction)))
        if bad or np.linalg.norm(step.position) > MAX_RANGE_M:
            what = "has no finite position" if bad else \
                f"is {np.linalg.norm(step.position):.0f} m from home"
            raise MissionRejected(mavlink.MAV_MISSION_INVALID, f"item {step.seq} {what}")
    if home_item:
        notes = ["item 0: a waypoint at the launch point, read as the home position "
                 "(ArduPilot's convention), not flown", *notes]
        log.info("mission: %s", notes[0])
    return steps, notes


def is_home_item(item: MissionItem, home: Home, launch: np.ndarray) -> bool:
    """Whether item 0 is ArduPilot's home: a NAV_WAYPOINT with an AMSL altitude within
    2 m of the launch point (3,) m ENU (or of home) on the ground."""
    if item.command != CMD_NAV_WAYPOINT or item.frame not in \
            AMSL_FRAMES or not all(map(math.isfinite, (item.x, item.y, item.z))):
        return False
    if abs(item.x) > 90 or abs(item.y) > 180:
        return False
    enu = geodetic_to_enu(np.array([item.x, item.y, item.z - home.alt_m]), home)
    near = min(np.linalg.norm(enu[:2] - launch[:2]), np.linalg.norm(enu[:2]))
    return bool(near < 2.0 and abs(enu[2]) < 2.0)
