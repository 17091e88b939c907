"""Replay of a mission: its items, in order, to the shots it takes (camera positions and viewing
directions in the world frame), one handler per MAV_CMD over a shared replay state."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from vpsim.mavlink.constants import (
    AMSL_FRAMES,
    CMD_CONDITION_DELAY,
    CMD_CONDITION_YAW,
    CMD_DO_CHANGE_SPEED,
    CMD_DO_DIGICAM_CONTROL,
    CMD_DO_GIMBAL_MANAGER_PITCHYAW,
    CMD_DO_JUMP,
    CMD_DO_MOUNT_CONTROL,
    CMD_DO_SET_CAM_TRIGG_DIST,
    CMD_DO_SET_ROI,
    CMD_DO_SET_ROI_LOCATION,
    CMD_DO_SET_ROI_NONE,
    CMD_IMAGE_START_CAPTURE,
    CMD_IMAGE_STOP_CAPTURE,
    CMD_NAV_DELAY,
    CMD_NAV_LAND,
    CMD_NAV_LOITER_UNLIM,
    CMD_NAV_RETURN_TO_LAUNCH,
    CMD_NAV_TAKEOFF,
    CMD_NAV_WAYPOINT,
    GIMBAL_MANAGER_FLAGS_NEUTRAL,
    GIMBAL_MANAGER_FLAGS_RETRACT,
    GIMBAL_MANAGER_FLAGS_YAW_IN_EARTH_FRAME,
    GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME,
    GIMBAL_MANAGER_FLAGS_YAW_LOCK,
    MAV_MOUNT_MODE_MAVLINK_TARGETING,
    MAV_MOUNT_MODE_NEUTRAL,
    MAV_MOUNT_MODE_RETRACT,
    MAV_ROI_LOCATION,
    MAV_ROI_NONE,
    NAV_POSITION_COMMANDS,
    RELATIVE_FRAMES,
    TERRAIN_FRAMES,
)
from vpsim.mavlink.geodesy import Home, enu_to_geodetic, geodetic_to_enu, pitch_yaw_to_direction
from vpsim.mavlink.items import MissionItem

log = logging.getLogger(__name__)

# the commands whose param4 is the vehicle's yaw in PX4's reading
_YAW_IN_PARAM4 = frozenset({CMD_NAV_WAYPOINT, CMD_NAV_TAKEOFF, CMD_NAV_LAND})


@dataclass(frozen=True)
class CaptureView:
    """A shot of a replayed mission: camera position (3,) ENU m, unit viewing direction (3,),
    and ``seq`` of the item that took it."""

    position: np.ndarray
    direction: np.ndarray
    seq: int


@dataclass
class _Replay:
    """What the replay tracks: ``position`` (3,) ENU m (home, the world origin, at the start),
    ``launch`` (3,) the first take-off's ground point, ``yaw`` the vehicle heading (deg from
    north, clockwise), the gimbal's ``pitch`` and ``gimbal_yaw`` (deg; from north when
    ``gimbal_earth``, else relative to the vehicle), ``roi`` (3,) the point looked at, and
    the shots and notes so far."""

    home: Home
    waypoint_yaw: bool
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    launch: np.ndarray | None = None
    yaw: float = 0.0
    pitch: float = 0.0
    gimbal_yaw: float = 0.0
    gimbal_earth: bool = False
    roi: np.ndarray | None = None
    captures: list[CaptureView] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    terrain_noted: bool = False

    def note(self, item: MissionItem, why: str) -> None:
        text = f"item {item.seq}: {item.name} ({item.command}) skipped: {why}"
        log.warning("mission replay: %s", text)
        self.notes.append(text)

    def _relative_altitude(self, item: MissionItem) -> float | None:
        """The item's altitude (m) relative to home, None (noted) in a non-global frame."""
        if item.frame in RELATIVE_FRAMES:
            return item.z
        if item.frame in AMSL_FRAMES:
            return item.z - self.home.alt_m
        if item.frame in TERRAIN_FRAMES:
            if not self.terrain_noted:
                log.info("terrain-frame altitudes read as relative altitudes (flat ground)")
                self.terrain_noted = True
            return item.z
        self.note(item, f"frame {item.frame} is not a global frame")
        return None

    def location(self, item: MissionItem) -> np.ndarray | None:
        """ENU (3,) of the item's x, y, z (current x/y where it says "here"), None (noted) if
        unusable."""
        rel = self._relative_altitude(item)
        if rel is None:
            return None
        if not math.isfinite(rel):
            rel = 0.0 if item.command == CMD_NAV_LAND else self.position[2]
        if not (math.isfinite(item.x) and math.isfinite(item.y)) or (item.x == 0 and
                                                                     item.y == 0):
            point = self.position.copy()
            here = enu_to_geodetic(point, self.home)[:2]
            point[2] = float(geodetic_to_enu(np.array([*here, rel]), self.home)[2])
        elif abs(item.x) > 90 or abs(item.y) > 180:
            self.note(item, f"latitude {item.x:g}, longitude {item.y:g} is off the globe")
            return None
        else:
            point = geodetic_to_enu(np.array([item.x, item.y, rel]), self.home)
        if not np.all(np.isfinite(point)):
            self.note(item, f"altitude {rel:g} m gives no finite position")
            return None
        return point

    def level_gimbal(self) -> None:
        """Neutral or retracted: level, straight ahead of the vehicle, no ROI."""
        self.pitch, self.gimbal_yaw, self.gimbal_earth, self.roi = 0.0, 0.0, False, None

    def shoot(self, item: MissionItem) -> None:
        offset = self.roi - self.position if self.roi is not None else None
        if offset is not None and np.linalg.norm(offset) > 1e-9:
            direction = offset / np.linalg.norm(offset)
        else:
            direction = pitch_yaw_to_direction(self.pitch, self.gimbal_yaw if self.gimbal_earth
                                               else self.yaw + self.gimbal_yaw)
        self.captures.append(CaptureView(self.position.copy(), direction, item.seq))


# -- one handler per command --------------------------------------------------------------------

def _nav_position(state: _Replay, item: MissionItem) -> None:
    """NAV_WAYPOINT, SPLINE_WAYPOINT, TAKEOFF, LOITER_*, LAND: the vehicle flies there."""
    point = state.location(item)
    if point is None:
        return
    move = point[:2] - state.position[:2]
    if item.command == CMD_NAV_TAKEOFF and state.launch is None:
        state.launch = np.array([point[0], point[1], 0.0])
    state.position = point
    if state.waypoint_yaw and item.command in _YAW_IN_PARAM4 and math.isfinite(item.param4):
        state.yaw = item.param4 % 360.0
    elif np.linalg.norm(move) > 0.1:
        state.yaw = math.degrees(math.atan2(move[0], move[1])) % 360.0
    if item.command == CMD_NAV_LOITER_UNLIM:
        log.info("item %d: LOITER_UNLIM would hold the vehicle there for good; the replay goes "
                 "on", item.seq)


def _return_to_launch(state: _Replay, item: MissionItem) -> None:
    state.position = state.launch.copy() if state.launch is not None else np.zeros(3)


def _condition_yaw(state: _Replay, item: MissionItem) -> None:
    """param1 target angle (deg), param3 direction (-1 counter-clockwise), param4 1 relative."""
    if not math.isfinite(item.param1):
        state.note(item, "target angle is not a number")
    elif item.param4 == 1:
        sign = -1.0 if item.param3 == -1 else 1.0
        state.yaw = (state.yaw + sign * item.param1) % 360.0
    else:
        state.yaw = item.param1 % 360.0


def _gimbal_manager_pitchyaw(state: _Replay, item: MissionItem) -> None:
    """param1 pitch, param2 yaw (deg; NaN: unchanged), param5 flags; ends an ROI."""
    flags = int(item.x) if math.isfinite(item.x) else 0
    if flags & (GIMBAL_MANAGER_FLAGS_RETRACT | GIMBAL_MANAGER_FLAGS_NEUTRAL):
        state.level_gimbal()
        return
    if math.isfinite(item.param1):
        state.pitch = item.param1
    if math.isfinite(item.param2):
        state.gimbal_yaw = item.param2
        state.gimbal_earth = bool(flags & (GIMBAL_MANAGER_FLAGS_YAW_LOCK
                                           | GIMBAL_MANAGER_FLAGS_YAW_IN_EARTH_FRAME)) \
            and not flags & GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME
    state.roi = None


def _mount_control(state: _Replay, item: MissionItem) -> None:
    """param1 pitch, param3 yaw relative to the vehicle (deg; NaN: unchanged), param7 mode."""
    mode = int(item.z) if math.isfinite(item.z) else MAV_MOUNT_MODE_MAVLINK_TARGETING
    if mode == MAV_MOUNT_MODE_MAVLINK_TARGETING:
        state.pitch = item.param1 if math.isfinite(item.param1) else state.pitch
        state.gimbal_yaw = item.param3 if math.isfinite(item.param3) else state.gimbal_yaw
        state.gimbal_earth = False
        state.roi = None
    elif mode in (MAV_MOUNT_MODE_NEUTRAL, MAV_MOUNT_MODE_RETRACT):
        state.level_gimbal()
    else:
        state.note(item, f"mount mode {mode} is not supported (only MAVLINK_TARGETING, "
                         f"NEUTRAL, RETRACT)")


def _set_roi(state: _Replay, item: MissionItem) -> None:
    """DO_SET_ROI_LOCATION, or DO_SET_ROI with param1 the ROI mode (NaN: unused, a location,
    as ArduPilot reads it): the camera looks at x, y, z."""
    mode = int(item.param1) if item.command == CMD_DO_SET_ROI and math.isfinite(item.param1) \
        else MAV_ROI_LOCATION
    if mode == MAV_ROI_NONE:
        state.roi = None
    elif mode == MAV_ROI_LOCATION:
        point = state.location(item)
        if point is not None:
            state.roi = point
    else:
        state.note(item, f"ROI mode {mode} is not supported (only a location)")


def _set_roi_none(state: _Replay, item: MissionItem) -> None:
    state.roi = None


def _image_start_capture(state: _Replay, item: MissionItem) -> None:
    """param3 = 1: one image; interval capture is noted."""
    if item.param3 == 1:
        state.shoot(item)
    else:
        count = "unlimited" if item.param3 == 0 else f"{item.param3:g}"
        state.note(item, f"interval capture ({count} images every {item.param2:g} s) is not "
                         f"supported, only single shots (param3 = 1)")


def _digicam_control(state: _Replay, item: MissionItem) -> None:
    """param5 (shoot) = 1: one image."""
    if item.x == 1:
        state.shoot(item)


def _cam_trigger_distance(state: _Replay, item: MissionItem) -> None:
    """param3 (trigger once) = 1: one image; distance triggering (param1 > 0) is noted."""
    if item.param3 == 1:
        state.shoot(item)
    if item.param1 > 0:
        state.note(item, f"distance triggering every {item.param1:g} m is not supported")


def _jump(state: _Replay, item: MissionItem) -> None:
    state.note(item, f"jump to item {item.param1:g} ({item.param2:g} repeats) not followed: "
                     f"the mission is replayed once, in order")


def _no_effect(state: _Replay, item: MissionItem) -> None:
    """Understood, without effect on where the captures are."""


_HANDLERS: dict[int, Callable[[_Replay, MissionItem], None]] = {
    **dict.fromkeys(NAV_POSITION_COMMANDS, _nav_position),
    CMD_NAV_RETURN_TO_LAUNCH: _return_to_launch,
    CMD_CONDITION_YAW: _condition_yaw,
    CMD_DO_GIMBAL_MANAGER_PITCHYAW: _gimbal_manager_pitchyaw,
    CMD_DO_MOUNT_CONTROL: _mount_control,
    CMD_DO_SET_ROI_LOCATION: _set_roi,
    CMD_DO_SET_ROI: _set_roi,
    CMD_DO_SET_ROI_NONE: _set_roi_none,
    CMD_IMAGE_START_CAPTURE: _image_start_capture,
    CMD_DO_DIGICAM_CONTROL: _digicam_control,
    CMD_DO_SET_CAM_TRIGG_DIST: _cam_trigger_distance,
    CMD_DO_JUMP: _jump,
    **dict.fromkeys((CMD_DO_CHANGE_SPEED, CMD_IMAGE_STOP_CAPTURE, CMD_CONDITION_DELAY,
                     CMD_NAV_DELAY), _no_effect),
}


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
    state = _Replay(home, waypoint_yaw)
    for item in items:
        handler = _HANDLERS.get(item.command)
        if handler is None:
            state.note(item, "not understood")
        else:
            handler(state, item)
    return state.captures, state.notes
