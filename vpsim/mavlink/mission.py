"""MAVLink missions: export a plan as the mission a real autopilot flies, import one back.

Export (``plan_to_items``, ``export_mission``) turns plan.json into the *flown* route of
``vpsim fly`` (the same take-off point, visiting order and collision-free legs:
``vpsim.fly.stage.Mission._route`` with the default FlySettings, so ``route.ObstacleMap``,
``route.takeoff_point`` and ``route.plan_route`` with the default safety margin of
0.8 x FOD min) as a list of MAVLink mission items, and writes it as a QGroundControl ``.plan``
(JSON) or a ``QGC WPL 110`` waypoint file. Import (``read_mission``, ``items_to_captures``,
``import_mission``) replays a mission file item by item, rebuilds the capture viewpoints and
writes a plan.json (schema ``vpsim.plan/1``, method ``"imported"``) scored with the planner's
own visibility model, so that ``vpsim fly`` and ``vpsim evaluate`` take a hand-made or
ground-station-made mission like any plan.

Geodesy
    ``Home`` is the WGS84 point of the world frame's origin (x = y = z = 0: the ground under the
    target's centre), *not* the take-off spot (the take-off item says where that is; it lies on
    the same ground, z = 0). Its ``alt_m`` is taken as given by the file (QGC's
    ``plannedHomePosition`` and WPL line 0 hold AMSL) and used as the ellipsoidal height of the
    topocentric origin: the geoid undulation (|N| < 110 m) only rescales horizontal distances by
    N / R < 2e-5 (< 2 mm per 100 m). The world frame is the exact local ENU (topocentric) frame
    at home: ``+proj=cart`` then ``+proj=topocentric`` on the WGS84 ellipsoid (pyproj). Item
    altitudes are *relative to home* (MAV_FRAME_GLOBAL_RELATIVE_ALT, frame 3, as QGC writes
    .plan files; frame 6 is its _INT twin, and frames 0 / 5 (AMSL) are read as AMSL - home
    altitude): relative altitude = ellipsoidal height - home height, which is the ENU z up to
    the curvature drop d^2 / 2R (0.8 mm at 100 m); both directions use the exact topocentric
    coordinates, so a round trip is exact to well under a millimetre.

The mission as written (``plan_to_items``; ``seq`` counts from 0 without a home item)
    0. NAV_TAKEOFF at the take-off spot to the climb height of ``vpsim fly``'s first leg.
    (DO_CHANGE_SPEED to ``cruise_speed_mps`` when one is given: None leaves the vehicle's own
    speed.) Then for every viewpoint, in visiting order:
    a. the gimbal command, at the start of the leg (the simulated flight points the gimbal for
       the whole leg too, and the gimbal slews while the vehicle travels): ``gimbal="manager"``
       DO_GIMBAL_MANAGER_PITCHYAW (param1 pitch deg, negative down; param2 yaw deg from north,
       clockwise; param3/4 rates NaN (unused); param5 flags = GIMBAL_MANAGER_FLAGS_YAW_LOCK so
       the yaw is earth-frame; param7 gimbal 0 = all), or ``gimbal="mount"``
       DO_MOUNT_CONTROL (param1 pitch, param3 yaw *relative to the vehicle* = 0, since the
       vehicle itself faces the view; param7 MAV_MOUNT_MODE_MAVLINK_TARGETING);
    b. NAV_WAYPOINT for every intermediate point of a detoured leg (hold 0, yaw of the coming
       view);
    c. NAV_WAYPOINT at the viewpoint: param1 = hold time (s), param4 = vehicle yaw (deg, 0 =
       north, clockwise) = the gimbal's yaw, so no CONDITION_YAW is needed where param4 is
       honoured (PX4); the hold lets the gimbal settle; with ``condition_yaw=True`` (the
       default for WPL files) a CONDITION_YAW (absolute) follows it, for autopilots that
       ignore a waypoint's yaw (ArduCopter turns to the direction of travel). ArduPilot starts
       the next leg while the DO and condition items after a waypoint run, so there the shot
       is taken as the vehicle leaves; the earth-frame gimbal-manager yaw does not depend on
       the vehicle's heading, which makes ``gimbal="manager"`` the safer choice there too;
    d. IMAGE_START_CAPTURE (param1 camera 0 = all, param2 interval 0, param3 1 image, param4
       capture sequence number 1, 2, ...): DO items run once the waypoint (hold included) is
       complete, so the shot is taken at the viewpoint.
    Finally the checked return leg as NAV_WAYPOINTs and NAV_LAND at the take-off spot
    (``finish="land"``, the default, as ``vpsim fly`` ends), or NAV_RETURN_TO_LAUNCH alone
    (``finish="rtl"``). RTL is not the default: autopilots climb to their own RTL altitude and
    fly straight home, not along the collision-checked leg; RTL followed by LAND is redundant
    (RTL lands by itself).

    Waypoint positions are *camera* positions (the plan's viewpoints), not the vehicle's: the
    mission does not know the airframe. A vehicle that flies its centre of mass to a waypoint
    puts the camera off by its lever arm (QuadParams: 6 cm below and 3 cm ahead of the centre
    of mass, ~7 cm); ``vpsim.fly.control.body_position_for_camera`` gives the body setpoint that
    puts the camera there, as ``vpsim fly`` does.

    Direction <-> angles: pitch = asin(d_z) (deg, negative down), yaw = atan2(d_east, d_north)
    (deg, clockwise from north, [0, 360)); a vertical view gets yaw 0 (image up = north), as
    ``vpsim.fly.control.yaw_for_direction`` has it. Zero roll throughout.

On the wire (MISSION_ITEM_INT) x/y are x 1e7 in the global frames (0, 3, 5, 6, 10, 11;
MAVProxy sends frame 3 with scaled x/y, not frame 6) and plain parameters otherwise:
``item_to_wire`` and ``item_from_message`` do that. In Python, ``MissionItem.x``/``y`` are
always degrees (or the raw param5/param6 of a command without a position).

pymavlink: enums come from ``pymavlink.dialects.v20.ardupilotmega`` (a superset of common),
which does not import ``mavutil``; reading a WPL file imports ``pymavlink.mavwp`` and so
``mavutil``, which fixes MAVLink 1 or 2 from MAVLINK20 at that moment.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass, field
from functools import cache, lru_cache
from pathlib import Path

import numpy as np

from vpsim.core import artifacts
from vpsim.core.errors import InputError
from vpsim.core.settings import CameraSettings, FlySettings, PlanSettings, SceneFile

log = logging.getLogger(__name__)

# -- MAVLink numbers (pymavlink.dialects.v20.ardupilotmega; listed here so readers see them) ---

FRAME_GLOBAL = 0  # MAV_FRAME_GLOBAL: altitude AMSL
FRAME_MISSION = 2  # MAV_FRAME_MISSION: a command without a position
FRAME_GLOBAL_RELATIVE_ALT = 3  # MAV_FRAME_GLOBAL_RELATIVE_ALT: altitude above home
FRAME_GLOBAL_INT = 5
FRAME_GLOBAL_RELATIVE_ALT_INT = 6
FRAME_GLOBAL_TERRAIN_ALT = 10
FRAME_GLOBAL_TERRAIN_ALT_INT = 11
GLOBAL_FRAMES = frozenset({0, 3, 5, 6, 10, 11})
RELATIVE_FRAMES = frozenset({3, 6})
AMSL_FRAMES = frozenset({0, 5})
TERRAIN_FRAMES = frozenset({10, 11})

CMD_NAV_WAYPOINT = 16
CMD_NAV_LOITER_UNLIM = 17
CMD_NAV_LOITER_TURNS = 18
CMD_NAV_LOITER_TIME = 19
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_NAV_LOITER_TO_ALT = 31
CMD_NAV_SPLINE_WAYPOINT = 82
CMD_NAV_DELAY = 93
CMD_CONDITION_DELAY = 112
CMD_CONDITION_YAW = 115
CMD_DO_JUMP = 177
CMD_DO_CHANGE_SPEED = 178
CMD_DO_SET_ROI_LOCATION = 195
CMD_DO_SET_ROI_NONE = 197
CMD_DO_SET_ROI = 201
CMD_DO_DIGICAM_CONTROL = 203
CMD_DO_MOUNT_CONTROL = 205
CMD_DO_SET_CAM_TRIGG_DIST = 206
CMD_DO_GIMBAL_MANAGER_PITCHYAW = 1000
CMD_IMAGE_START_CAPTURE = 2000
CMD_IMAGE_STOP_CAPTURE = 2001

GIMBAL_MANAGER_FLAGS_RETRACT = 1
GIMBAL_MANAGER_FLAGS_NEUTRAL = 2
GIMBAL_MANAGER_FLAGS_YAW_LOCK = 16
GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME = 32
GIMBAL_MANAGER_FLAGS_YAW_IN_EARTH_FRAME = 64
MAV_MOUNT_MODE_RETRACT = 0
MAV_MOUNT_MODE_NEUTRAL = 1
MAV_MOUNT_MODE_MAVLINK_TARGETING = 2
MAV_ROI_NONE = 0
MAV_ROI_LOCATION = 3

# positions the vehicle flies to (x, y, z = lat, lon, alt)
NAV_POSITION_COMMANDS = frozenset({CMD_NAV_WAYPOINT, CMD_NAV_LOITER_UNLIM, CMD_NAV_LOITER_TURNS,
                                   CMD_NAV_LOITER_TIME, CMD_NAV_LAND, CMD_NAV_TAKEOFF,
                                   CMD_NAV_LOITER_TO_ALT, CMD_NAV_SPLINE_WAYPOINT})
# commands whose NaN (or 0, 0) latitude/longitude means "where the vehicle is"
_HERE_ALLOWED = frozenset({CMD_NAV_TAKEOFF, CMD_NAV_LAND, CMD_NAV_LOITER_UNLIM,
                           CMD_NAV_LOITER_TIME, CMD_NAV_LOITER_TO_ALT})
# understood, without effect on where the captures are
_NO_EFFECT = frozenset({CMD_DO_CHANGE_SPEED, CMD_IMAGE_STOP_CAPTURE, CMD_CONDITION_DELAY,
                        CMD_NAV_DELAY})

QGC_FIRMWARE_PX4 = 12
QGC_FIRMWARE_ARDUPILOT = 3
QGC_VEHICLE_MULTIROTOR = 2
QGC_ALTITUDE_MODE = {3: 1, 6: 1, 0: 2, 5: 2, 10: 4, 11: 4}  # frame -> QGC AltitudeMode
WPL_HEADER = "QGC WPL 110"
IMPORT_ALGORITHM_VERSION = 1


# -- home and the local ENU frame ---------------------------------------------------------------

@dataclass(frozen=True)
class Home:
    """The WGS84 point of the world frame's origin: latitude and longitude (degrees) and the
    altitude (m) the mission file gives (AMSL in QGC's plannedHomePosition and WPL line 0),
    used as the ellipsoidal height of the topocentric origin. Item altitudes are relative to
    it."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def check(self, source: str | Path | None = None) -> Home:
        """This home, or InputError (naming ``source``) when it is not finite or off the
        globe (|lat| > 90, |lon| > 180)."""
        try:
            finite = all(math.isfinite(float(v)) for v in (self.lat_deg, self.lon_deg,
                                                            self.alt_m))
        except (TypeError, ValueError):
            finite = False
        if not finite:
            raise InputError(f"home {self.text()} is not three finite numbers", source)
        if abs(self.lat_deg) > 90.0 or abs(self.lon_deg) > 180.0:
            raise InputError(f"home {self.text()} is off the globe (latitude within +-90, "
                             f"longitude within +-180 degrees)", source)
        if abs(self.alt_m) > 100_000.0:
            raise InputError(f"home altitude {self.alt_m} m is not a place to fly from", source)
        return self

    def text(self) -> str:
        return f"{self.lat_deg!r},{self.lon_deg!r},{self.alt_m!r}"


def parse_home(text: str, source: str | Path | None = None) -> Home:
    """``"LAT,LON,ALT"`` (degrees, degrees, metres) -> Home; bad text or a point off the globe
    raises InputError (naming ``source`` when given)."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        if len(parts) != 3:
            raise ValueError
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise InputError(f"home must be LAT,LON,ALT (degrees, degrees, metres), not {text!r}",
                         source) from None
    return Home(lat, lon, alt).check(source)


@lru_cache(maxsize=32)
def _transformer(home: Home):
    """The pyproj pipeline geodetic (lon, lat deg, h m) -> topocentric ENU (m) at ``home``."""
    from pyproj import Transformer

    home.check()
    return Transformer.from_pipeline(
        "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad "
        "+step +proj=cart +ellps=WGS84 "
        f"+step +proj=topocentric +ellps=WGS84 +lat_0={home.lat_deg!r} "
        f"+lon_0={home.lon_deg!r} +h_0={home.alt_m!r}")


def enu_to_geodetic(enu: np.ndarray, home: Home) -> np.ndarray:
    """World-frame points (N, 3) or (3,) (ENU metres, origin at ``home``) -> (N, 3) or (3,)
    [lat_deg, lon_deg, alt_m], alt_m relative to home (ellipsoidal height - home's); exact."""
    enu = np.asarray(enu, dtype=np.float64)
    points = enu.reshape(-1, 3)
    lon, lat, h = _transformer(home).transform(points[:, 0], points[:, 1], points[:, 2],
                                               direction="INVERSE")
    out = np.column_stack([lat, lon, np.asarray(h) - home.alt_m])
    return out.reshape(enu.shape)


def geodetic_to_enu(lla: np.ndarray, home: Home) -> np.ndarray:
    """[lat_deg, lon_deg, alt_m relative to home] (N, 3) or (3,) -> world-frame ENU metres
    of the same shape; the exact inverse of :func:`enu_to_geodetic`."""
    lla = np.asarray(lla, dtype=np.float64)
    points = lla.reshape(-1, 3)
    e, n, u = _transformer(home).transform(points[:, 1], points[:, 0],
                                           points[:, 2] + home.alt_m)
    return np.column_stack([e, n, u]).reshape(lla.shape)


# -- directions and angles ----------------------------------------------------------------------

def direction_to_pitch_yaw(direction: np.ndarray) -> tuple[float, float]:
    """Unit direction (3,) ENU -> (pitch deg, negative down; yaw deg clockwise from north in
    [0, 360)); a vertical direction gets yaw 0 (``control.yaw_for_direction``'s +Y)."""
    from vpsim.fly.control import yaw_for_direction

    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, float(d[2])))))
    yaw = (90.0 - math.degrees(yaw_for_direction(d))) % 360.0
    return pitch, yaw


def pitch_yaw_to_direction(pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """(pitch deg, yaw deg from north, clockwise) -> unit direction (3,) ENU."""
    p, y = math.radians(pitch_deg), math.radians(yaw_deg)
    return np.array([math.cos(p) * math.sin(y), math.cos(p) * math.cos(y), math.sin(p)])


# -- mission items ------------------------------------------------------------------------------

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


@dataclass(frozen=True)
class CaptureView:
    """A shot of a replayed mission: camera position (3,) ENU m, unit viewing direction (3,),
    and ``seq`` of the item that took it."""

    position: np.ndarray
    direction: np.ndarray
    seq: int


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


# -- export: plan.json -> mission items ---------------------------------------------------------

@dataclass
class ExportedMission:
    """``items`` of the flown route; ``viewpoint_ids`` the plan's viewpoint ids in visiting
    order (capture sequence number k + 1 is ``viewpoint_ids[k]``); ``skipped`` and
    ``unreachable`` the viewpoints ``vpsim fly`` would leave out too (id, reason)."""

    items: list[MissionItem]
    viewpoint_ids: list[int]
    takeoff_enu: np.ndarray
    skipped: list[dict] = field(default_factory=list)
    unreachable: list[int] = field(default_factory=list)
    cruise_speed_mps: float = 0.0


def plan_to_items(plan_path: Path, home: Home, gimbal: str = "manager", hold_s: float = 2.0,
                  cruise_speed_mps: float | None = None, condition_yaw: bool = False,
                  finish: str = "land") -> list[MissionItem]:
    """The mission items of the route ``vpsim fly`` flies for plan.json (see the module
    docstring for the item sequence). ``home`` anchors the world origin; ``gimbal``
    ``"manager"`` or ``"mount"``; ``hold_s`` the hold at each viewpoint (s);
    ``cruise_speed_mps`` None: FlySettings' speed for the route, no DO_CHANGE_SPEED."""
    return plan_to_mission(plan_path, home, gimbal, hold_s, cruise_speed_mps, condition_yaw,
                           finish).items


def plan_to_mission(plan_path: Path, home: Home, gimbal: str = "manager", hold_s: float = 2.0,
                    cruise_speed_mps: float | None = None, condition_yaw: bool = False,
                    finish: str = "land") -> ExportedMission:
    """:func:`plan_to_items` with the viewpoint ids of the captures and what was left out."""
    from vpsim.fly.control import QuadParams
    from vpsim.fly.stage import Mission, load_plan

    if gimbal not in ("manager", "mount"):
        raise InputError(f"gimbal must be 'manager' or 'mount', not {gimbal!r}")
    if finish not in ("land", "rtl"):
        raise InputError(f"finish must be 'land' or 'rtl', not {finish!r}")
    if not (isinstance(hold_s, (int, float)) and math.isfinite(hold_s) and hold_s >= 0):
        raise InputError(f"hold time must be a non-negative number of seconds, not {hold_s}")
    home = home.check()
    fly_settings = FlySettings() if cruise_speed_mps is None else \
        FlySettings(cruise_speed_mps=float(cruise_speed_mps))
    fly_settings.validate()
    plan = load_plan(Path(plan_path))
    params = QuadParams()
    flight = Mission(plan, plan.path.parent, fly_settings, params)
    flyable, route, skipped = flight.route()  # the very route `vpsim fly` flies
    unreachable = [flyable[int(i)].id for i in route.unreachable]
    for vid in unreachable:
        log.warning("viewpoint %d left out of the mission: unreachable (no free path)", vid)
    order = [int(i) for i in route.order]
    if not order:
        raise InputError("no viewpoint of the plan can be flown (all skipped or unreachable)",
                         plan.path)
    views = [flyable[i] for i in order]
    angles = [direction_to_pitch_yaw(v.direction) for v in views]

    items: list[MissionItem] = []
    nan = float("nan")

    def add(frame: int, command: int, p1: float = 0.0, p2: float = 0.0, p3: float = 0.0,
            p4: float = 0.0, x: float = 0.0, y: float = 0.0, z: float = 0.0) -> None:
        items.append(MissionItem(len(items), frame, command, float(p1), float(p2), float(p3),
                                 float(p4), float(x), float(y), float(z)))

    def add_nav(command: int, point: np.ndarray, p1: float = 0.0, p4: float = 0.0) -> None:
        lat, lon, alt = enu_to_geodetic(np.asarray(point, dtype=np.float64), home)
        add(FRAME_GLOBAL_RELATIVE_ALT, command, p1, 0.0, 0.0, p4, lat, lon, alt)

    legs = [np.asarray(leg, dtype=np.float64) for leg in route.legs]
    takeoff = np.asarray(route.takeoff, dtype=np.float64)
    first = legs[0]
    climbs = (len(first) >= 2 and np.allclose(first[1, :2], takeoff[:2], atol=1e-9)
              and first[1, 2] > takeoff[2])
    climb = first[1] if climbs else np.array([*takeoff[:2],
                                              max(takeoff[2], params.min_camera_height_m)])
    add_nav(CMD_NAV_TAKEOFF, climb, p4=angles[0][1])
    if cruise_speed_mps is not None:
        add(FRAME_MISSION, CMD_DO_CHANGE_SPEED, 1.0, float(cruise_speed_mps), -1.0, 0.0)
    for k, view in enumerate(views):
        pitch, yaw = angles[k]
        if gimbal == "manager":
            add(FRAME_MISSION, CMD_DO_GIMBAL_MANAGER_PITCHYAW, pitch, _signed(yaw), nan, nan,
                GIMBAL_MANAGER_FLAGS_YAW_LOCK, 0.0, 0.0)
        else:
            add(FRAME_MISSION, CMD_DO_MOUNT_CONTROL, pitch, 0.0, 0.0, 0.0, 0.0, 0.0,
                MAV_MOUNT_MODE_MAVLINK_TARGETING)
        leg = legs[k]
        inner = leg[2:-1] if (k == 0 and climbs) else leg[1:-1]
        for point in inner:
            add_nav(CMD_NAV_WAYPOINT, point, 0.0, yaw)
        if np.linalg.norm(leg[-1] - view.position) > 1e-6:  # pragma: no cover - route contract
            raise RuntimeError(f"leg {k} does not end at viewpoint {view.id}")
        add_nav(CMD_NAV_WAYPOINT, view.position, float(hold_s), yaw)
        if condition_yaw:
            add(FRAME_MISSION, CMD_CONDITION_YAW, yaw, 0.0, 0.0, 0.0)
        add(FRAME_MISSION, CMD_IMAGE_START_CAPTURE, 0.0, 0.0, 1.0, k + 1, 0.0, 0.0, nan)
    last_yaw = angles[-1][1]
    if finish == "land":
        for point in legs[-1][1:-1]:
            add_nav(CMD_NAV_WAYPOINT, point, 0.0, last_yaw)
        add_nav(CMD_NAV_LAND, legs[-1][-1], 0.0, last_yaw)
    else:
        add(FRAME_MISSION, CMD_NAV_RETURN_TO_LAUNCH)
    log.info("mission: %d items, %d captures (%d viewpoints skipped, %d unreachable)",
             len(items), len(views), len(skipped), len(unreachable))
    return ExportedMission(items, [v.id for v in views], takeoff, list(skipped), unreachable,
                           fly_settings.cruise_speed_mps)


def _signed(deg: float) -> float:
    """An angle in (-180, 180]."""
    a = math.fmod(deg, 360.0)
    if a > 180.0:
        a -= 360.0
    elif a <= -180.0:
        a += 360.0
    return a


# -- replay: mission items -> capture views -----------------------------------------------------

def items_to_captures(items: list[MissionItem], home: Home, waypoint_yaw: bool = True
                      ) -> tuple[list[CaptureView], list[str]]:
    """Replay a mission in order (once: DO_JUMP is not followed) and return its shots and
    one note per item not understood ("item <seq>: <NAME> (<number>) skipped: <why>").

    Tracked state: the position (the last NAV_WAYPOINT, SPLINE_WAYPOINT, TAKEOFF, LOITER_*,
    LAND; the vehicle starts at home, the world origin; a NaN or 0, 0 latitude/longitude of a
    take-off or land means "here"), the vehicle yaw (with ``waypoint_yaw``, PX4's reading, a
    finite param4 of a waypoint, take-off or land; otherwise, or when it is NaN, the bearing
    of the move to it, as ArduCopter's default WP_YAW_BEHAVIOR has it; then CONDITION_YAW,
    absolute or relative), the gimbal pitch and yaw (DO_GIMBAL_MANAGER_PITCHYAW: earth-frame
    yaw with the YAW_LOCK or YAW_IN_EARTH_FRAME flag, else relative to the vehicle;
    DO_MOUNT_CONTROL in MAVLINK_TARGETING mode: yaw relative to the vehicle; neutral and
    retract: level ahead) and a region of interest (DO_SET_ROI_LOCATION, DO_SET_ROI with
    MAV_ROI_LOCATION: the camera looks at it; DO_SET_ROI_NONE or explicit gimbal angles end
    it). A shot is IMAGE_START_CAPTURE of one image, DO_DIGICAM_CONTROL with param5 (shoot)
    = 1, or DO_SET_CAM_TRIGG_DIST with param3 (trigger once) = 1. Altitudes: frames 3 and 6
    relative to home, 0 and 5 AMSL (minus home's altitude), 10 and 11 (terrain) read as
    relative (flat ground at home's altitude).
    The reading is sequential: each item takes effect in file order (ArduPilot runs the DO
    items after a waypoint alongside the next leg; that overlap is not modelled)."""
    position = np.zeros(3)
    launch: np.ndarray | None = None
    yaw = 0.0  # vehicle heading, degrees from north, clockwise
    pitch = 0.0
    gimbal_yaw = 0.0
    gimbal_earth = False  # True: gimbal_yaw is from north; False: relative to the vehicle
    roi: np.ndarray | None = None
    captures: list[CaptureView] = []
    notes: list[str] = []
    terrain_noted = False

    def note(item: MissionItem, why: str) -> None:
        text = f"item {item.seq}: {item.name} ({item.command}) skipped: {why}"
        log.warning("mission replay: %s", text)
        notes.append(text)

    def location(item: MissionItem) -> np.ndarray | None:
        """ENU of the item's x, y, z (current x/y where it says "here"), None if unusable."""
        nonlocal terrain_noted
        if item.frame in RELATIVE_FRAMES:
            rel = item.z
        elif item.frame in AMSL_FRAMES:
            rel = item.z - home.alt_m
        elif item.frame in TERRAIN_FRAMES:
            rel = item.z
            if not terrain_noted:
                log.info("terrain-frame altitudes read as relative altitudes (flat ground)")
                terrain_noted = True
        else:
            note(item, f"frame {item.frame} is not a global frame")
            return None
        if not math.isfinite(rel):
            rel = 0.0 if item.command == CMD_NAV_LAND else position[2]
        if not (math.isfinite(item.x) and math.isfinite(item.y)) or (item.x == 0 and
                                                                     item.y == 0):
            point = position.copy()
            point[2] = float(geodetic_to_enu(np.array([*enu_to_geodetic(point, home)[:2], rel]),
                                             home)[2])
        elif abs(item.x) > 90 or abs(item.y) > 180:
            note(item, f"latitude {item.x:g}, longitude {item.y:g} is off the globe")
            return None
        else:
            point = geodetic_to_enu(np.array([item.x, item.y, rel]), home)
        if not np.all(np.isfinite(point)):
            note(item, f"altitude {rel:g} m gives no finite position")
            return None
        return point

    def shoot(item: MissionItem) -> None:
        if roi is not None and np.linalg.norm(roi - position) > 1e-9:
            direction = (roi - position) / np.linalg.norm(roi - position)
        else:
            direction = pitch_yaw_to_direction(pitch, gimbal_yaw if gimbal_earth
                                               else yaw + gimbal_yaw)
        captures.append(CaptureView(position.copy(), direction, item.seq))

    for item in items:
        c = item.command
        if c in NAV_POSITION_COMMANDS:
            point = location(item)
            if point is None:
                continue
            move = point[:2] - position[:2]
            if c == CMD_NAV_TAKEOFF and launch is None:
                launch = np.array([point[0], point[1], 0.0])
            position = point
            if waypoint_yaw and c in (CMD_NAV_WAYPOINT, CMD_NAV_TAKEOFF, CMD_NAV_LAND) and \
                    math.isfinite(item.param4):
                yaw = item.param4 % 360.0
            elif np.linalg.norm(move) > 0.1:
                yaw = math.degrees(math.atan2(move[0], move[1])) % 360.0
            if c == CMD_NAV_LOITER_UNLIM:
                log.info("item %d: LOITER_UNLIM would hold the vehicle there for good; the "
                         "replay goes on", item.seq)
        elif c == CMD_NAV_RETURN_TO_LAUNCH:
            position = launch.copy() if launch is not None else np.zeros(3)
        elif c == CMD_CONDITION_YAW:
            if not math.isfinite(item.param1):
                note(item, "target angle is not a number")
            elif item.param4 == 1:
                sign = -1.0 if item.param3 == -1 else 1.0
                yaw = (yaw + sign * item.param1) % 360.0
            else:
                yaw = item.param1 % 360.0
        elif c == CMD_DO_GIMBAL_MANAGER_PITCHYAW:
            flags = int(item.x) if math.isfinite(item.x) else 0
            if flags & (GIMBAL_MANAGER_FLAGS_RETRACT | GIMBAL_MANAGER_FLAGS_NEUTRAL):
                pitch, gimbal_yaw, gimbal_earth = 0.0, 0.0, False
            else:
                if math.isfinite(item.param1):
                    pitch = item.param1
                if math.isfinite(item.param2):
                    gimbal_yaw = item.param2
                    gimbal_earth = bool(flags & (GIMBAL_MANAGER_FLAGS_YAW_LOCK
                                                 | GIMBAL_MANAGER_FLAGS_YAW_IN_EARTH_FRAME)) \
                        and not flags & GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME
            roi = None
        elif c == CMD_DO_MOUNT_CONTROL:
            mode = int(item.z) if math.isfinite(item.z) else MAV_MOUNT_MODE_MAVLINK_TARGETING
            if mode == MAV_MOUNT_MODE_MAVLINK_TARGETING:
                pitch = item.param1 if math.isfinite(item.param1) else pitch
                gimbal_yaw = item.param3 if math.isfinite(item.param3) else gimbal_yaw
                gimbal_earth = False
                roi = None
            elif mode in (MAV_MOUNT_MODE_NEUTRAL, MAV_MOUNT_MODE_RETRACT):
                pitch, gimbal_yaw, gimbal_earth, roi = 0.0, 0.0, False, None
            else:
                note(item, f"mount mode {mode} is not supported (only MAVLINK_TARGETING, "
                           f"NEUTRAL, RETRACT)")
        elif c in (CMD_DO_SET_ROI_LOCATION, CMD_DO_SET_ROI):
            mode = int(item.param1) if c == CMD_DO_SET_ROI and math.isfinite(item.param1) \
                else MAV_ROI_LOCATION  # (NaN: unused, as ArduPilot reads DO_SET_ROI)
            if mode == MAV_ROI_NONE:
                roi = None
            elif mode == MAV_ROI_LOCATION:
                point = location(item)
                if point is not None:
                    roi = point
            else:
                note(item, f"ROI mode {mode} is not supported (only a location)")
        elif c == CMD_DO_SET_ROI_NONE:
            roi = None
        elif c == CMD_IMAGE_START_CAPTURE:
            if item.param3 == 1:
                shoot(item)
            else:
                count = "unlimited" if item.param3 == 0 else f"{item.param3:g}"
                note(item, f"interval capture ({count} images every {item.param2:g} s) is "
                           f"not supported, only single shots (param3 = 1)")
        elif c == CMD_DO_DIGICAM_CONTROL:
            if item.x == 1:
                shoot(item)
        elif c == CMD_DO_SET_CAM_TRIGG_DIST:
            if item.param3 == 1:
                shoot(item)
            if item.param1 > 0:
                note(item, f"distance triggering every {item.param1:g} m is not supported")
        elif c == CMD_DO_JUMP:
            note(item, f"jump to item {item.param1:g} ({item.param2:g} repeats) not followed: "
                       f"the mission is replayed once, in order")
        elif c in _NO_EFFECT:
            pass
        else:
            note(item, "not understood")
    return captures, notes


# -- files --------------------------------------------------------------------------------------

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


def read_mission(path: Path) -> tuple[list[MissionItem], Home | None]:
    """Items (seq from 0, home excluded) and home of a QGC .plan or a WPL 110 file (the format
    is told by the content, not the name); bad files raise InputError naming the file."""
    mission = read_mission_file(path)
    return mission.items, mission.home


def read_mission_file(path: Path) -> MissionFile:
    """:func:`read_mission` with the format, the reader's notes (ComplexItems skipped) and the
    .plan's firmware type."""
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
    firmware = mission.get("firmwareType")
    home = None
    planned = mission.get("plannedHomePosition")
    if planned is not None:
        if not (isinstance(planned, list) and len(planned) == 3):
            raise InputError("plannedHomePosition must be [lat, lon, alt]", path)
        values = [_number(v, "plannedHomePosition", path) for v in planned]
        home = Home(*values).check(path)
    items: list[MissionItem] = []
    notes: list[str] = []
    for k, entry in enumerate(mission["items"]):
        where = f"mission item {k + 1}"
        if not isinstance(entry, dict):
            raise InputError(f"{where} is not a JSON object", path)
        kind = entry.get("type")
        if kind == "ComplexItem":
            complex_type = entry.get("complexItemType", "unknown")
            text = f"{where}: {complex_type} ComplexItem not supported, skipped"
            log.warning("%s: %s", path, text)
            notes.append(text)
            continue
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
        items.append(MissionItem(len(items), frame, command, *p,
                                 autocontinue=int(bool(entry.get("autoContinue", True)))))
    return MissionFile(path, items, home, "qgc-plan", notes,
                       firmware if isinstance(firmware, int) else None)


def _read_wpl(path: Path, text: str) -> MissionFile:
    lines = text.splitlines()
    header = lines[0].strip()
    if header != WPL_HEADER:
        raise InputError(f"unsupported waypoint file header {header!r} (expected "
                         f"{WPL_HEADER!r})", path)
    # the columns checked here first, so that mavwp (which leaves its file open when it
    # raises) only ever reads a well-formed file, and the message names the line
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


# -- stage-level entry points -------------------------------------------------------------------

def export_mission(plan_path: Path, out: Path, home: Home, fmt: str = "plan",
                   gimbal: str = "manager", hold_s: float = 2.0,
                   cruise_speed_mps: float | None = None, condition_yaw: bool | None = None,
                   finish: str = "land") -> Path:
    """Write the flown route of plan.json (or its folder) as a mission file: ``fmt`` "plan"
    (QGC .plan, PX4) or "wpl" (QGC WPL 110, the ArduPilot ground stations' format).
    ``condition_yaw`` None: only for WPL. ``out`` is the file, or an existing folder (then
    mission.plan / mission.waypoints in it). Returns the file's path."""
    if fmt not in ("plan", "wpl"):
        raise InputError(f"mission format must be 'plan' or 'wpl', not {fmt!r}")
    if condition_yaw is None:
        condition_yaw = fmt == "wpl"
    exported = plan_to_mission(plan_path, home, gimbal, hold_s, cruise_speed_mps,
                               condition_yaw, finish)
    out = Path(out)
    if out.is_dir():
        out = out / ("mission.plan" if fmt == "plan" else "mission.waypoints")
    if fmt == "plan":
        path = write_qgc_plan(out, exported.items, home, exported.cruise_speed_mps)
    else:
        path = write_wpl(out, exported.items, home)
    log.info("wrote %s: %d items, %d captures", path, len(exported.items),
             len(exported.viewpoint_ids))
    return path


def settings_from_plan(plan_path: Path) -> tuple[CameraSettings, PlanSettings]:
    """The camera (its exact K) and plan settings a plan.json was made with, e.g. to score an
    imported mission like that plan."""
    plan_path = artifacts.plan_json_path(plan_path)
    data = artifacts.read_record(plan_path, artifacts.PLAN_SCHEMA)
    try:
        cam = data["camera"]
        camera = CameraSettings(int(cam["width"]), int(cam["height"]), None, float(cam["fx"]),
                                float(cam["fy"]), float(cam["cx"]), float(cam["cy"]))
        names = {f.name for f in dataclasses.fields(PlanSettings)}
        settings = PlanSettings(**{k: v for k, v in data.get("settings", {}).items()
                                   if k in names})
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"plan.json lacks or mangles its camera or settings ({exc!r})",
                         plan_path) from exc
    return camera, settings


def import_mission(mission_path: Path, scene_dir: Path, out_dir: Path, home: Home | None = None,
                   camera: CameraSettings | None = None, settings: PlanSettings | None = None,
                   waypoint_yaw: bool | None = None) -> Path:
    """Replay a mission file (.plan or WPL) and write its capture viewpoints as
    ``out_dir/plan.json`` (with candidates.npz and visibility.npz, as ``vpsim plan`` writes
    them; method "imported"), scored with the planner's visibility model on the built scene in
    ``scene_dir`` with ``camera`` and ``settings`` (defaults: CameraSettings(),
    PlanSettings()). Home: ``home`` if given, else the file's; neither, or no capture in the
    mission, raises InputError. ``waypoint_yaw`` (see :func:`items_to_captures`) None: False
    for WPL files and ArduPilot .plan files (firmwareType 3), True otherwise (PX4). Skipped
    when plan.json is current. Returns plan.json's path."""
    from vpsim.core.camera import Intrinsics
    from vpsim.plan.cover import CoverResult, patch_counts
    from vpsim.plan.stage import Candidates, PlanResult, plan_constraints, write_plan
    from vpsim.plan.visibility import PatchArrays, VisibilityModel
    from vpsim.scene.stage import load_scene

    mission_path = Path(mission_path)
    mission = read_mission_file(mission_path)
    home_source = "given" if home is not None else "file"
    home = home.check() if home is not None else mission.home
    if home is None:
        raise InputError("the mission has no home position (plannedHomePosition or WPL line "
                         "0): give one as LAT,LON,ALT", mission_path)
    if waypoint_yaw is None:
        waypoint_yaw = not (mission.format == "wpl"
                            or mission.firmware_type == QGC_FIRMWARE_ARDUPILOT)
    captures, replay_notes = items_to_captures(mission.items, home, waypoint_yaw)
    notes = mission.notes + replay_notes
    if not captures:
        raise InputError("the mission takes no pictures (no IMAGE_START_CAPTURE of one image, "
                         "DO_DIGICAM_CONTROL shoot or DO_SET_CAM_TRIGG_DIST trigger-once)",
                         mission_path)
    camera = camera or CameraSettings()
    settings = settings or PlanSettings()
    camera.validate()
    dataclasses.replace(settings, method="sampling").validate()  # all but the method
    scene = load_scene(Path(scene_dir))
    out_dir = Path(out_dir)
    plan_path = out_dir / "plan.json"
    settings = dataclasses.replace(settings, method="imported")
    input_hash = artifacts.settings_hash(mission_path, [home.lat_deg, home.lon_deg, home.alt_m],
                                         waypoint_yaw,
                                         scene.info.get("input_hash"),
                                         dataclasses.asdict(camera), dataclasses.asdict(settings),
                                         IMPORT_ALGORITHM_VERSION)
    if artifacts.current_record(plan_path, artifacts.PLAN_SCHEMA, input_hash) is not None:
        log.info("imported plan is up to date: %s", plan_path)
        return plan_path
    start = time.perf_counter()
    positions = np.array([c.position for c in captures], dtype=np.float64)
    directions = np.array([c.direction for c in captures], dtype=np.float64)
    intrinsics = Intrinsics.from_settings(camera)
    patches = PatchArrays(scene.patch_corners, scene.patch_centroids, scene.patch_normals)
    model = VisibilityModel(scene.target, patches, intrinsics, plan_constraints(settings))
    scored = time.perf_counter()
    matrix = model.matrix(positions, directions)
    timings = {"candidates": 0.0, "visibility": time.perf_counter() - scored, "cover": 0.0}
    counts = patch_counts(matrix)
    cover = CoverResult(selected=np.arange(len(captures)), counts=counts,
                        coverable=counts >= settings.gamma, gamma=settings.gamma)
    candidates = Candidates.empty()
    candidates.extend(positions, directions, 0)
    warnings = list(notes)
    low = [c.seq for c in captures if c.position[2] < settings.min_altitude_m]
    if low:
        warnings.append(f"{len(low)} captures lie below the minimum altitude "
                        f"({settings.min_altitude_m:g} m): items {low[:20]}")
    if cover.coverage < 1.0:
        missing = int((counts < settings.gamma).sum())
        warnings.append(f"{missing} of {len(patches)} patches are seen by fewer than gamma = "
                        f"{settings.gamma} of the mission's viewpoints")
    for text in warnings[len(notes):]:
        log.warning(text)
    timings["total"] = time.perf_counter() - start
    details = {"imported_from": artifacts.relative_path(mission_path, out_dir),
               "format": mission.format, "firmware_type": mission.firmware_type,
               "home": [home.lat_deg, home.lon_deg, home.alt_m], "home_source": home_source,
               "waypoint_yaw": "param4 (PX4)" if waypoint_yaw else "direction of travel "
               "(ArduCopter)",
               "n_items": len(mission.items), "capture_items": [c.seq for c in captures],
               "skipped": notes}
    history = [{"iteration": 1, "n_candidates": len(captures), "n_selected": len(captures),
                "coverable": float(cover.coverable.mean()) if len(counts) else 0.0,
                "coverage": cover.coverage}]
    result = PlanResult(candidates, matrix, cover, timings, history, warnings, details)
    write_plan(out_dir, scene, intrinsics, settings, result, input_hash)
    log.info("imported %d viewpoints from %s: coverage %.4f", len(captures), mission_path,
             cover.coverage)
    return plan_path


def import_mission_for_target(mission_path: Path, target_scene_file: SceneFile, out_dir: Path,
                              home: Home | None = None) -> Path:
    """For ``vpsim mission import FILE --scene TARGET -o DIR [--home ...]``: build the scene
    of a resolved TARGET (``cli.resolve_target``) into DIR/scene, as ``vpsim plan`` does, then
    :func:`import_mission` into DIR with the scene file's camera and plan settings."""
    from vpsim.scene.stage import build_scene

    out_dir = Path(out_dir)
    read_mission_file(mission_path)  # a bad mission file fails before the scene is built
    scene_json = build_scene(target_scene_file.mesh, out_dir / "scene", target_scene_file.scene,
                             target_scene_file.name)
    return import_mission(mission_path, scene_json.parent, out_dir, home,
                          target_scene_file.camera, target_scene_file.plan)
