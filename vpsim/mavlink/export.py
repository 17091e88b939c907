"""Export: plan.json as the mission a real autopilot flies.

``plan_to_mission`` and ``export_mission`` turn plan.json into the *flown* route of ``vpsim fly``
(the same take-off point, visiting order and collision-free legs: ``vpsim.fly.tour.plan_tour``
with the default FlySettings, so ``airspace.ObstacleMap``, the plan's take-off point and
``route.plan_route`` with the plan's safety margin, by default 0.8 x FOD min) as a list of MAVLink
mission items, and write it as a QGroundControl ``.plan`` (JSON) or a ``QGC WPL 110`` waypoint
file (``vpsim.mavlink.files``). A route longer than one battery (``ExportOptions.endurance_min``,
as ``vpsim fly`` splits it) is one mission per sortie, each from take-off to landing at the
take-off spot, written as one file per sortie; the capture sequence numbers go on counting
from one sortie to the next, so every shot of the flight has its own number.

A sortie's mission as written (``plan_to_mission``; ``seq`` counts from 0 without a home item)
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
    puts the camera there, as ``vpsim fly`` does. Angles as in ``vpsim.mavlink.geodesy``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vpsim.core.errors import InputError
from vpsim.core.settings import CAPTURE_MODES, ConditionsSettings, FlySettings
from vpsim.mavlink.constants import (
    CMD_CONDITION_YAW,
    CMD_DO_CHANGE_SPEED,
    CMD_DO_GIMBAL_MANAGER_PITCHYAW,
    CMD_DO_MOUNT_CONTROL,
    CMD_IMAGE_START_CAPTURE,
    CMD_NAV_LAND,
    CMD_NAV_RETURN_TO_LAUNCH,
    CMD_NAV_TAKEOFF,
    CMD_NAV_WAYPOINT,
    FRAME_GLOBAL_RELATIVE_ALT,
    FRAME_MISSION,
    GIMBAL_MANAGER_FLAGS_YAW_LOCK,
    MAV_MOUNT_MODE_MAVLINK_TARGETING,
)
from vpsim.mavlink.files import write_qgc_plan, write_wpl
from vpsim.mavlink.geodesy import Home, direction_to_pitch_yaw, enu_to_geodetic
from vpsim.mavlink.items import MissionItem

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ExportOptions:
    """How the flown route becomes items: ``gimbal`` "manager" or "mount"; ``hold_s`` the hold
    at each viewpoint (s); ``cruise_speed_mps`` None: FlySettings' speed for the route and no
    DO_CHANGE_SPEED; ``condition_yaw`` a CONDITION_YAW after each view's waypoint (None: only
    in WPL files, see :func:`export_mission`); ``finish`` "land" or "rtl";
    ``endurance_min`` one battery's flight time (None: one mission however long), the
    reserve FlySettings'; ``capture_mode`` the route's timing, as ``vpsim fly`` flies it
    ("fly-through": no stop time at the viewpoints; give ``hold_s`` 0 for it)."""

    gimbal: str = "manager"
    hold_s: float = 2.0
    cruise_speed_mps: float | None = None
    condition_yaw: bool | None = None
    finish: str = "land"
    endurance_min: float | None = FlySettings.endurance_min
    capture_mode: str = "stop"

    def validate(self) -> ExportOptions:
        """These options, or InputError for an unknown gimbal or finish or a bad hold."""
        if self.gimbal not in ("manager", "mount"):
            raise InputError(f"gimbal must be 'manager' or 'mount', not {self.gimbal!r}")
        if self.finish not in ("land", "rtl"):
            raise InputError(f"finish must be 'land' or 'rtl', not {self.finish!r}")
        if self.capture_mode not in CAPTURE_MODES:
            raise InputError(f"capture mode must be one of {', '.join(CAPTURE_MODES)}, not "
                             f"{self.capture_mode!r}")
        hold = self.hold_s
        if not (isinstance(hold, (int, float)) and math.isfinite(hold) and hold >= 0):
            raise InputError(f"hold time must be a non-negative number of seconds, not {hold}")
        return self


@dataclass
class SortieMission:
    """One sortie's ``items``, from take-off to landing; ``viewpoint_ids`` the plan's
    viewpoint ids in visiting order (capture sequence number ``first_capture + k`` is
    ``viewpoint_ids[k]``)."""

    items: list[MissionItem]
    viewpoint_ids: list[int]
    first_capture: int = 1


@dataclass
class ExportedMission:
    """The flown route as missions: ``sorties`` (one mission each, in flying order);
    ``takeoff_enu`` (3,) m; ``skipped`` and ``unreachable`` the viewpoints ``vpsim fly`` would
    leave out too (id, reason); ``cruise_speed_mps`` the route's speed."""

    sorties: list[SortieMission]
    takeoff_enu: np.ndarray
    skipped: list[dict]
    unreachable: list[int]
    cruise_speed_mps: float

    @property
    def items(self) -> list[MissionItem]:
        """The mission's items (ValueError when the route takes several sorties)."""
        return self._only().items

    @property
    def viewpoint_ids(self) -> list[int]:
        """The viewpoint ids in visiting order, sortie after sortie."""
        return [vid for sortie in self.sorties for vid in sortie.viewpoint_ids]

    def _only(self) -> SortieMission:
        if len(self.sorties) != 1:
            raise ValueError(f"the route takes {len(self.sorties)} sorties: one mission each")
        return self.sorties[0]


def plan_to_mission(plan_path: Path, home: Home, options: ExportOptions | None = None
                    ) -> ExportedMission:
    """The missions of the route ``vpsim fly`` flies for plan.json, one per sortie (see the
    module docstring for the item sequence; ``home`` anchors the world origin), the viewpoint
    ids of the captures and what was left out."""
    from vpsim.fly.control import QuadParams
    from vpsim.fly.tour import load_plan, plan_tour

    options = (options or ExportOptions()).validate()
    home = home.check()
    fly_settings = FlySettings(endurance_min=options.endurance_min,
                               conditions=ConditionsSettings(capture_mode=options.capture_mode))
    if options.cruise_speed_mps is not None:
        fly_settings = dataclasses.replace(fly_settings,
                                           cruise_speed_mps=float(options.cruise_speed_mps))
    fly_settings.validate()
    plan = load_plan(Path(plan_path))
    params = QuadParams()
    flyable, route, skipped = plan_tour(plan, fly_settings, params)  # as `vpsim fly` flies
    unreachable = [flyable[int(i)].id for i in route.unreachable]
    for vid in unreachable:
        log.warning("viewpoint %d left out of the mission: unreachable (no free path)", vid)
    if not len(route.order):
        raise InputError("no viewpoint of the plan can be flown (all skipped or unreachable)",
                         plan.path)
    sorties, first = [], 1
    for sortie in route.sorties():
        views = [flyable[int(i)] for i in sortie.order]
        items = _sortie_items(route.takeoff, sortie.legs, views, home,
                              params.min_camera_height_m, options, first)
        sorties.append(SortieMission(items, [v.id for v in views], first))
        first += len(views)
    log.info("mission: %d sorties, %d items, %d captures (%d viewpoints skipped, "
             "%d unreachable)", len(sorties), sum(len(x.items) for x in sorties),
             first - 1, len(skipped), len(unreachable))
    return ExportedMission(sorties, np.asarray(route.takeoff, dtype=np.float64), list(skipped),
                           unreachable, fly_settings.cruise_speed_mps)


class _Items:
    """Mission items under construction, numbered from 0; positions ENU m at ``home``."""

    def __init__(self, home: Home) -> None:
        self.home = home
        self.items: list[MissionItem] = []

    def add(self, frame: int, command: int, *params: float) -> None:
        """An item with param1..param7 ``params`` (missing ones 0)."""
        values = [float(p) for p in params] + [0.0] * (7 - len(params))
        self.items.append(MissionItem(len(self.items), frame, command, *values))

    def add_nav(self, command: int, point: np.ndarray, p1: float = 0.0, p4: float = 0.0) -> None:
        """A positional item at ``point`` (3,) ENU m, relative altitude (frame 3)."""
        lat, lon, alt = enu_to_geodetic(np.asarray(point, dtype=np.float64), self.home)
        self.add(FRAME_GLOBAL_RELATIVE_ALT, command, p1, 0.0, 0.0, p4, lat, lon, alt)


def _sortie_items(takeoff: np.ndarray, legs: list[np.ndarray], views: list, home: Home,
                  min_camera_height_m: float, options: ExportOptions,
                  first_capture: int) -> list[MissionItem]:
    """The items of one sortie: its ``legs`` (fly.route.Sortie's) over ``views`` in visiting
    order from ``takeoff`` (3,) m, captures numbered from ``first_capture``."""
    out = _Items(home)
    angles = [direction_to_pitch_yaw(v.direction) for v in views]
    legs = [np.asarray(leg, dtype=np.float64) for leg in legs]
    takeoff = np.asarray(takeoff, dtype=np.float64)
    first = legs[0]
    climbs = (len(first) >= 2 and np.allclose(first[1, :2], takeoff[:2], atol=1e-9)
              and first[1, 2] > takeoff[2])
    climb = first[1] if climbs else np.array([*takeoff[:2],
                                              max(takeoff[2], min_camera_height_m)])
    out.add_nav(CMD_NAV_TAKEOFF, climb, p4=angles[0][1])
    if options.cruise_speed_mps is not None:
        out.add(FRAME_MISSION, CMD_DO_CHANGE_SPEED, 1.0, float(options.cruise_speed_mps), -1.0)
    for k, view in enumerate(views):
        leg = legs[k]
        if np.linalg.norm(leg[-1] - view.position) > 1e-6:  # pragma: no cover - route contract
            raise RuntimeError(f"leg {k} does not end at viewpoint {view.id}")
        inner = leg[2:-1] if (k == 0 and climbs) else leg[1:-1]
        _add_view(out, angles[k], inner, view.position, first_capture + k, options)
    last_yaw = angles[-1][1]
    if options.finish == "land":
        for point in legs[-1][1:-1]:
            out.add_nav(CMD_NAV_WAYPOINT, point, 0.0, last_yaw)
        out.add_nav(CMD_NAV_LAND, legs[-1][-1], 0.0, last_yaw)
    else:
        out.add(FRAME_MISSION, CMD_NAV_RETURN_TO_LAUNCH)
    return out.items


def _add_view(out: _Items, angles: tuple[float, float], inner: np.ndarray,
              position: np.ndarray, number: int, options: ExportOptions) -> None:
    """Items a-d of the module docstring for one viewpoint: the gimbal at ``angles`` (pitch,
    yaw deg), the leg's ``inner`` points (K, 3), the waypoint at ``position`` (3,), capture
    sequence ``number``."""
    pitch, yaw = angles
    nan = float("nan")
    if options.gimbal == "manager":
        out.add(FRAME_MISSION, CMD_DO_GIMBAL_MANAGER_PITCHYAW, pitch, _signed(yaw), nan, nan,
                GIMBAL_MANAGER_FLAGS_YAW_LOCK)
    else:
        out.add(FRAME_MISSION, CMD_DO_MOUNT_CONTROL, pitch, 0.0, 0.0, 0.0, 0.0, 0.0,
                MAV_MOUNT_MODE_MAVLINK_TARGETING)
    for point in inner:
        out.add_nav(CMD_NAV_WAYPOINT, point, 0.0, yaw)
    out.add_nav(CMD_NAV_WAYPOINT, position, float(options.hold_s), yaw)
    if options.condition_yaw:
        out.add(FRAME_MISSION, CMD_CONDITION_YAW, yaw)
    out.add(FRAME_MISSION, CMD_IMAGE_START_CAPTURE, 0.0, 0.0, 1.0, number, 0.0, 0.0, nan)


def _signed(deg: float) -> float:
    """An angle in (-180, 180]."""
    a = math.fmod(deg, 360.0)
    if a > 180.0:
        a -= 360.0
    elif a <= -180.0:
        a += 360.0
    return a


def export_mission(plan_path: Path, out: Path, home: Home, fmt: str = "plan",
                   options: ExportOptions | None = None) -> list[Path]:
    """Write the flown route of plan.json (or its folder) as mission files, one per sortie:
    ``fmt`` "plan" (QGC .plan, PX4) or "wpl" (QGC WPL 110, the ArduPilot ground stations'
    format). ``options.condition_yaw`` None: only for WPL. ``out`` is the file, or an existing
    folder (then mission.plan / mission.waypoints in it); with several sorties, sortie k's
    file is the name with ``_sortie<k>`` before the suffix. Returns the files' paths."""
    if fmt not in ("plan", "wpl"):
        raise InputError(f"mission format must be 'plan' or 'wpl', not {fmt!r}")
    options = options or ExportOptions()
    if options.condition_yaw is None:
        options = dataclasses.replace(options, condition_yaw=fmt == "wpl")
    exported = plan_to_mission(plan_path, home, options)
    out = Path(out)
    if out.is_dir():
        out = out / ("mission.plan" if fmt == "plan" else "mission.waypoints")
    paths = []
    for k, sortie in enumerate(exported.sorties, start=1):
        target = out if len(exported.sorties) == 1 else \
            out.with_name(f"{out.stem}_sortie{k}{out.suffix}")
        if fmt == "plan":
            path = write_qgc_plan(target, sortie.items, home, exported.cruise_speed_mps)
        else:
            path = write_wpl(target, sortie.items, home)
        log.info("wrote %s: %d items, captures %d-%d", path, len(sortie.items),
                 sortie.first_capture, sortie.first_capture + len(sortie.viewpoint_ids) - 1)
        paths.append(path)
    return paths
