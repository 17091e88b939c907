"""Mission files: QGroundControl ``.plan`` (JSON) and ``QGC WPL 110`` waypoint files, read and
written.

A ``.plan`` holds fileType "Plan", version 1; its mission (version 2) has firmwareType (PX4 12,
ArduPilot 3), vehicleType, plannedHomePosition [lat, lon, alt AMSL] and one SimpleItem per item
(params 1..7, NaN as null; ComplexItems such as surveys are skipped with a note). A WPL file is
MAVWPLoader's tab-separated columns (seq, current, frame, command, param1..4, x, y, z,
autocontinue) under the header line; line 0 is home. Items read from either are numbered from
0, home excluded; the format is told by the content, not the name.

pymavlink: reading a WPL file imports ``pymavlink.mavwp`` and so ``mavutil``, which fixes
MAVLink 1 or 2 from MAVLINK20 at that moment.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vpsim.core import artifacts
from vpsim.core.errors import InputError
from vpsim.core.settings import FlySettings
from vpsim.mavlink.constants import (
    CMD_NAV_LAND,
    CMD_NAV_LOITER_TIME,
    CMD_NAV_LOITER_TO_ALT,
    CMD_NAV_LOITER_UNLIM,
    CMD_NAV_TAKEOFF,
    CMD_NAV_WAYPOINT,
    FRAME_GLOBAL,
    GLOBAL_FRAMES,
    QGC_ALTITUDE_MODE,
    QGC_FIRMWARE_PX4,
    QGC_VEHICLE_MULTIROTOR,
    RELATIVE_FRAMES,
)
from vpsim.mavlink.geodesy import Home
from vpsim.mavlink.items import MissionItem, has_location

log = logging.getLogger(__name__)

WPL_HEADER = "QGC WPL 110"
# commands whose NaN (or 0, 0) latitude/longitude means "where the vehicle is"
_HERE_ALLOWED = frozenset({CMD_NAV_TAKEOFF, CMD_NAV_LAND, CMD_NAV_LOITER_UNLIM,
                           CMD_NAV_LOITER_TIME, CMD_NAV_LOITER_TO_ALT})


@dataclass
class MissionFile:
    """A mission file as read: items (seq from 0, home excluded), home (or None), the
    format ("qgc-plan" or "wpl"), notes on what was skipped while reading, and the .plan's
    firmwareType (None for WPL)."""

    path: Path
    items: list[MissionItem]
    home: Home | None
    format: str
    notes: list[str] = field(default_factory=list)
    firmware_type: int | None = None


# -- writing ------------------------------------------------------------------------------------

def _json_number(v: float) -> float | None:
    return None if not math.isfinite(v) else v


def write_qgc_plan(path: Path, items: list[MissionItem], home: Home,
                   cruise_speed_mps: float | None = None, hover_speed_mps: float | None = None,
                   firmware_type: int = QGC_FIRMWARE_PX4) -> Path:
    """Write a QGroundControl .plan (fileType "Plan", version 1; mission version 2, PX4
    firmwareType 12 by default, multirotor, plannedHomePosition = ``home``, one SimpleItem per
    item with doJumpId = seq + 1 and NaN parameters as null) atomically; returns ``path``."""
    home = home.check(path)
    speed = cruise_speed_mps if cruise_speed_mps is not None else FlySettings().cruise_speed_mps
    simple = []
    for k, item in enumerate(items):
        entry: dict = {"autoContinue": bool(item.autocontinue), "command": int(item.command),
                       "doJumpId": k + 1, "frame": int(item.frame),
                       "params": [_json_number(float(v)) for v in item.params],
                       "type": "SimpleItem"}
        if item.frame in GLOBAL_FRAMES and has_location(item.command):
            entry.update({"AMSLAltAboveTerrain": None, "Altitude": _json_number(item.z),
                          "AltitudeMode": QGC_ALTITUDE_MODE[item.frame]})
        simple.append(dict(sorted(entry.items())))
    plan = {
        "fileType": "Plan",
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "groundStation": "vpsim",
        "mission": {
            "cruiseSpeed": speed,
            "firmwareType": int(firmware_type),
            "globalPlanAltitudeMode": 1,
            "hoverSpeed": hover_speed_mps if hover_speed_mps is not None else speed,
            "items": simple,
            "plannedHomePosition": [home.lat_deg, home.lon_deg, home.alt_m],
            "vehicleType": QGC_VEHICLE_MULTIROTOR,
            "version": 2,
        },
        "rallyPoints": {"points": [], "version": 2},
        "version": 1,
    }
    text = json.dumps(plan, indent=4, allow_nan=False) + "\n"
    return artifacts.write_bytes(Path(path), text.encode("utf-8"))


def _wpl_number(v: float) -> str:
    """Shortest exact decimal, never an exponent (``repr`` precision; MAVWPLoader.save's %f
    keeps 6 decimals, up to 5.6 cm of latitude); NaN as "NaN", which Python's float() and
    .NET's double.Parse (Mission Planner) both read."""
    v = float(v)
    return "NaN" if math.isnan(v) else np.format_float_positional(v, trim="-")


def write_wpl(path: Path, items: list[MissionItem], home: Home) -> Path:
    """Write a ``QGC WPL 110`` file atomically: MAVWPLoader.save's tab-separated columns
    (seq, current, frame, command, param1..4, x, y, z, autocontinue), line 0 = home (current 1,
    frame 0, AMSL altitude), items renumbered from 1, numbers at full precision."""
    home = home.check(path)
    lines = [WPL_HEADER,
             "\t".join(["0", "1", str(FRAME_GLOBAL), str(CMD_NAV_WAYPOINT), "0", "0", "0", "0",
                        _wpl_number(home.lat_deg), _wpl_number(home.lon_deg),
                        _wpl_number(home.alt_m), "1"])]
    for k, item in enumerate(items):
        lines.append("\t".join([str(k + 1), str(int(item.current)), str(int(item.frame)),
                                str(int(item.command))]
                               + [_wpl_number(v) for v in item.params]
                               + [str(int(item.autocontinue))]))
    return artifacts.write_bytes(Path(path), ("\n".join(lines) + "\n").encode("ascii"))


# -- reading ------------------------------------------------------------------------------------

def read_mission_file(path: Path) -> MissionFile:
    """The items (seq from 0, home excluded), home, format, the reader's notes (ComplexItems
    skipped) and the .plan's firmware type of a QGC .plan or a WPL 110 file (the format is
    told by the content, not the name); bad files raise InputError naming the file."""
    path = Path(path)
    raw = artifacts.read_input(path, "the mission file")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError("not a mission file: not UTF-8 text", path) from exc
    head = text.lstrip()
    if head.startswith(("{", "[")):
        mission = _read_plan(path, text)
    elif head.startswith("QGC WPL"):
        mission = _read_wpl(path, head)
    else:
        first = head.splitlines()[0][:40] if head else "(empty)"
        raise InputError(f"not a mission file: expected a QGroundControl .plan (JSON) or a "
                         f"'{WPL_HEADER}' file, the first line is {first!r}", path)
    for item in mission.items:
        _check_item(item, path)
    return mission


def _number(value, what: str, path: Path) -> float:
    if value is None:
        return float("nan")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{what} is not a number ({value!r})", path)
    return float(value)


def _read_plan(path: Path, text: str) -> MissionFile:
    mission = _plan_mission(path, text)
    home = _plan_home(mission.get("plannedHomePosition"), path)
    items: list[MissionItem] = []
    notes: list[str] = []
    for k, entry in enumerate(mission["items"]):
        where = f"mission item {k + 1}"
        if isinstance(entry, dict) and entry.get("type") == "ComplexItem":
            complex_type = entry.get("complexItemType", "unknown")
            text = f"{where}: {complex_type} ComplexItem not supported, skipped"
            log.warning("%s: %s", path, text)
            notes.append(text)
            continue
        items.append(_plan_item(entry, len(items), where, path))
    firmware = mission.get("firmwareType")
    return MissionFile(path, items, home, "qgc-plan", notes,
                       firmware if isinstance(firmware, int) else None)


def _plan_mission(path: Path, text: str) -> dict:
    """The "mission" object of a .plan's JSON ``text``, its items a list."""
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise InputError(f"not a valid QGC .plan: corrupt JSON ({exc})", path) from exc
    if not isinstance(data, dict) or data.get("fileType") != "Plan":
        kind = data.get("fileType") if isinstance(data, dict) else type(data).__name__
        raise InputError(f"not a QGC .plan: fileType is {kind!r}, expected 'Plan'", path)
    mission = data.get("mission")
    if not isinstance(mission, dict) or not isinstance(mission.get("items"), list):
        raise InputError("QGC .plan has no mission.items list", path)
    if mission.get("version", 2) != 2:
        log.warning("%s: mission version %r, read as version 2", path, mission.get("version"))
    return mission


def _plan_home(planned, path: Path) -> Home | None:
    """plannedHomePosition [lat, lon, alt] as a checked Home, None when absent."""
    if planned is None:
        return None
    if not (isinstance(planned, list) and len(planned) == 3):
        raise InputError("plannedHomePosition must be [lat, lon, alt]", path)
    values = [_number(v, "plannedHomePosition", path) for v in planned]
    return Home(*values).check(path)


def _plan_item(entry, seq: int, where: str, path: Path) -> MissionItem:
    """A SimpleItem of a .plan as item ``seq`` (null parameters as NaN)."""
    if not isinstance(entry, dict):
        raise InputError(f"{where} is not a JSON object", path)
    kind = entry.get("type")
    if kind != "SimpleItem":
        raise InputError(f"{where} has type {kind!r}, expected 'SimpleItem' or "
                         f"'ComplexItem'", path)
    params = entry.get("params")
    if not (isinstance(params, list) and len(params) == 7):
        raise InputError(f"{where}: params must be a list of 7 values", path)
    command, frame = entry.get("command"), entry.get("frame")
    if not (isinstance(command, int) and isinstance(frame, int)) or isinstance(
            command, bool) or isinstance(frame, bool):
        raise InputError(f"{where}: command and frame must be integers", path)
    p = [_number(v, f"{where} param{i + 1}", path) for i, v in enumerate(params)]
    return MissionItem(seq, frame, command, *p,
                       autocontinue=int(bool(entry.get("autoContinue", True))))


def _read_wpl(path: Path, text: str) -> MissionFile:
    lines = text.splitlines()
    header = lines[0].strip()
    if header != WPL_HEADER:
        raise InputError(f"unsupported waypoint file header {header!r} (expected "
                         f"{WPL_HEADER!r})", path)
    _check_wpl_columns(lines, path)
    from pymavlink import mavwp

    loader = mavwp.MAVWPLoader()
    try:
        loader.load(str(path))
    except (mavwp.MAVWPError, ValueError, IndexError) as exc:
        raise InputError(f"not a valid {WPL_HEADER} file (truncated or corrupt: {exc})",
                         path) from exc
    points = list(loader.wpoints)
    if not points:
        raise InputError(f"{WPL_HEADER} file has no home line", path)
    first = points[0]
    home = None
    if not (first.x == 0 and first.y == 0):
        if first.frame in RELATIVE_FRAMES:
            log.warning("%s: home line is in a relative frame; its altitude %g m is taken as "
                        "home's", path, first.z)
        home = Home(float(first.x), float(first.y), float(first.z)).check(path)
    items = [MissionItem(k, int(w.frame), int(w.command), float(w.param1), float(w.param2),
                         float(w.param3), float(w.param4), float(w.x), float(w.y), float(w.z),
                         int(w.autocontinue), int(w.current))
             for k, w in enumerate(points[1:])]
    return MissionFile(path, items, home, "wpl")


def _check_wpl_columns(lines: list[str], path: Path) -> None:
    """InputError naming the first line after the header without 12 numeric columns: checked
    before mavwp (which leaves its file open when it raises) reads the file."""
    for number, line in enumerate(lines[1:], start=2):
        fields = line.split()
        if not fields or line.startswith("#"):
            continue
        try:
            if len(fields) != 12:
                raise ValueError(f"{len(fields)} values, expected 12")
            [int(fields[i]) for i in (0, 1, 2, 3, 11)]
            [float(v) for v in fields[4:11]]
        except ValueError as exc:
            raise InputError(f"not a valid {WPL_HEADER} file (truncated or corrupt: line "
                             f"{number}: {exc})", path) from None


def _check_item(item: MissionItem, path: Path) -> None:
    """InputError for a positional item with NaN or impossible coordinates."""
    if item.frame not in GLOBAL_FRAMES or not has_location(item.command):
        return
    where = f"item {item.seq} ({item.name})"
    finite = math.isfinite(item.x) and math.isfinite(item.y)
    if not finite and not (item.command in _HERE_ALLOWED and math.isnan(item.x)
                           and math.isnan(item.y)):
        raise InputError(f"{where} has NaN or infinite coordinates ({item.x}, {item.y})", path)
    if finite and (abs(item.x) > 90.0 or abs(item.y) > 180.0):
        raise InputError(f"{where} is off the globe (lat {item.x}, lon {item.y})", path)
    if not math.isfinite(item.z) and item.command not in (CMD_NAV_LAND,):
        raise InputError(f"{where} has a NaN or infinite altitude", path)
