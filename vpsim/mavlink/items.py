"""MAVLink mission items: ``MissionItem``, command names, and the MISSION_ITEM_INT fields.

On the wire (MISSION_ITEM_INT) x/y are x 1e7 in the global frames (0, 3, 5, 6, 10, 11;
MAVProxy sends frame 3 with scaled x/y, not frame 6) and plain parameters otherwise:
``item_to_wire`` and ``item_from_message`` do that. In Python, ``MissionItem.x``/``y`` are
always degrees (or the raw param5/param6 of a command without a position).

pymavlink: the MAV_CMD enum comes from ``pymavlink.dialects.v20.ardupilotmega`` (a superset of
common), which does not import ``mavutil``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import cache

from vpsim.mavlink.constants import GLOBAL_FRAMES


@dataclass(frozen=True, eq=False)
class MissionItem:
    """One MAVLink mission item. ``x``/``y`` are latitude/longitude in degrees in the global
    frames (scaled by 1e7 only on the wire), else the raw param5/param6; ``z`` is the altitude
    (m, in ``frame``) or param7. ``seq`` counts from 0 at the first item after home. Equality
    treats NaN as equal to NaN (QGC writes NaN parameters as null)."""

    seq: int
    frame: int
    command: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: float
    y: float
    z: float
    autocontinue: int = 1
    current: int = 0

    @property
    def params(self) -> tuple[float, float, float, float, float, float, float]:
        """param1..param7 (param5..7 = x, y, z)."""
        return (self.param1, self.param2, self.param3, self.param4, self.x, self.y, self.z)

    @property
    def name(self) -> str:
        return command_name(self.command)

    def _key(self) -> tuple:
        return tuple(None if isinstance(v, float) and math.isnan(v) else v
                     for v in dataclasses.astuple(self))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MissionItem):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())


@cache
def _mav_cmd_enum() -> dict:
    from pymavlink.dialects.v20 import ardupilotmega

    return ardupilotmega.enums["MAV_CMD"]


def command_name(command: int) -> str:
    """The MAV_CMD name of a command number (pymavlink's enums), or ``"MAV_CMD <n>"``."""
    entry = _mav_cmd_enum().get(int(command))
    return entry.name if entry is not None else f"MAV_CMD {int(command)}"


def has_location(command: int) -> bool:
    """Whether param5..7 of this command are a position (pymavlink's ``has_location``)."""
    entry = _mav_cmd_enum().get(int(command))
    return bool(getattr(entry, "has_location", False)) if entry is not None else False


def _scaled_on_wire(frame: int, command: int) -> bool:
    """Whether MISSION_ITEM_INT carries x/y x 1e7: any item in a global frame, as MAVProxy
    sends them (a DO command written in frame 3, as Mission Planner writes them, too: put
    position-less commands in MAV_FRAME_MISSION, as the exporter does, to send them raw)."""
    return frame in GLOBAL_FRAMES


def item_to_wire(item: MissionItem, mission_type: int = 0) -> dict:
    """The fields of a MISSION_ITEM_INT for ``item`` (without target ids): x/y are degrees x
    1e7 (int) in a global frame, else the rounded param5/param6 (NaN -> 0)."""
    def as_int(v: float, scale: float) -> int:
        return int(round(v * scale)) if math.isfinite(v) else 0

    scale = 1e7 if _scaled_on_wire(item.frame, item.command) else 1.0
    return {"seq": item.seq, "frame": item.frame, "command": item.command,
            "current": item.current, "autocontinue": item.autocontinue,
            "param1": item.param1, "param2": item.param2, "param3": item.param3,
            "param4": item.param4, "x": as_int(item.x, scale), "y": as_int(item.y, scale),
            "z": item.z, "mission_type": mission_type}


def item_from_message(msg, seq: int | None = None) -> MissionItem:
    """A MissionItem from a pymavlink MISSION_ITEM_INT (x/y / 1e7 in the global frames, frame
    3 included, as MAVProxy sends it) or MISSION_ITEM (float degrees) message."""
    scale = 1e-7 if (msg.get_type() == "MISSION_ITEM_INT"
                     and _scaled_on_wire(int(msg.frame), int(msg.command))) else 1.0
    return MissionItem(int(msg.seq if seq is None else seq), int(msg.frame), int(msg.command),
                       float(msg.param1), float(msg.param2), float(msg.param3),
                       float(msg.param4), float(msg.x) * scale, float(msg.y) * scale,
                       float(msg.z), int(msg.autocontinue), int(msg.current))
