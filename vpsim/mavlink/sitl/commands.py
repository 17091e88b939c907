"""The SITL vehicle's commands, parameters and time sync.

Commands (COMMAND_LONG and COMMAND_INT; every one is answered with COMMAND_ACK)
    COMPONENT_ARM_DISARM (no disarming in the air), NAV_TAKEOFF (param7: altitude above the
    launch point, or AMSL when above home's altitude; the vehicle climbs and holds),
    MISSION_START (param1: first item; armed; flies the uploaded mission from the ground or
    from a hold), NAV_RETURN_TO_LAUNCH and NAV_LAND (both: back along a collision-free path to
    the launch point and land), DO_SET_MISSION_CURRENT, REQUEST_MESSAGE (HOME_POSITION,
    AUTOPILOT_VERSION, CAMERA_INFORMATION and the streamed messages), GET_HOME_POSITION,
    REQUEST_AUTOPILOT_CAPABILITIES, SET_MESSAGE_INTERVAL, GET_MESSAGE_INTERVAL; to the camera:
    REQUEST_MESSAGE CAMERA_INFORMATION, REQUEST_CAMERA_INFORMATION. Anything else:
    MAV_RESULT_UNSUPPORTED. Target ids 0 mean "any"; messages for another system or component
    are counted and ignored. A flight command (take-off, mission start, return) hands control
    of the flight to its sender (the ground station the link-loss failsafe watches).
Parameters and time
    PARAM_REQUEST_LIST/READ see one read-only parameter (SYSID_THISMAV; PARAM_SET echoes
    it); TIMESYNC is answered.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from vpsim.mavlink.constants import (
    ACCEPTED,
    AUTOPILOT,
    CAMERA,
    DEFAULT_STREAMS_HZ,
    DENIED,
    LAND,
    MAX_TAKEOFF_M,
    MISSION,
    PARAMS,
    RTL,
    UNSUPPORTED,
)
from vpsim.mavlink.items import command_name

if TYPE_CHECKING:
    from vpsim.mavlink.sitl.vehicle import SitlVehicle

log = logging.getLogger(__name__)

#: a command's answer: its MAV_RESULT and what to do once the COMMAND_ACK has gone (or None)
Answer = tuple[int, Callable[[], None] | None]


def message_id(param: float) -> int:
    """The message id a command parameter names (-1 when it is not a finite number)."""
    return int(param) if math.isfinite(param) else -1


class Commands:
    """The commands ``vehicle``'s autopilot and camera obey, its parameters and time sync."""

    def __init__(self, vehicle: SitlVehicle) -> None:
        self.vehicle = vehicle
        self.radio = vehicle.radio
        streams = vehicle.streams
        self.table: dict[int, Callable[[tuple], Answer]] = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self.arm,
            mavlink.MAV_CMD_NAV_TAKEOFF: self.takeoff,
            mavlink.MAV_CMD_MISSION_START: self.mission_start,
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: self.rtl,
            mavlink.MAV_CMD_NAV_LAND: self.rtl,
            mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: self.set_current,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self.request_message,
            mavlink.MAV_CMD_GET_HOME_POSITION: lambda p: (ACCEPTED, streams.send_home),
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
                lambda p: (ACCEPTED, streams.send_autopilot_version),
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self.set_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self.get_interval,
        }

    def on_command_long(self, msg) -> None:
        component = self.radio.addressed(msg)
        if component is not None:
            self._command(msg, component, msg.command,
                          (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5,
                           msg.param6, msg.param7))

    def on_command_int(self, msg) -> None:
        component = self.radio.addressed(msg)
        if component is not None:
            self._command(msg, component, msg.command,
                          (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x),
                           float(msg.y), msg.z))

    def _command(self, msg, component: int, command: int, params: tuple) -> None:
        self.vehicle.failsafe.commander = (msg.get_srcSystem(), msg.get_srcComponent())
        if component == CAMERA:
            result, after = self._camera_command(command, params)
        else:
            handler = self.table.get(command)
            result, after = handler(params) if handler is not None else (UNSUPPORTED, None)
        if result != ACCEPTED:
            log.info("command %d (%s) -> %s", command, command_name(command),
                     "denied" if result == DENIED else "unsupported")
        mav = self.radio.camera_mav if component == CAMERA else self.radio.mav
        self.radio.send(mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                               msg.get_srcComponent()), component)
        if after is not None:
            after()

    def _camera_command(self, command: int, params: tuple) -> Answer:
        info = mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION
        if command == mavlink.MAV_CMD_REQUEST_CAMERA_INFORMATION or (
                command == mavlink.MAV_CMD_REQUEST_MESSAGE and message_id(params[0]) == info):
            return ACCEPTED, self.vehicle.streams.send_camera_information
        if command in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_IMAGE_START_CAPTURE):
            return DENIED, None  # images come from the mission's capture items
        return UNSUPPORTED, None

    # -- the autopilot's commands ------------------------------------------------------------

    def arm(self, params: tuple) -> Answer:
        pilot = self.vehicle.autopilot
        if params[0] >= 0.5:
            if not pilot.armed:
                pilot.armed = True
                self.radio.statustext(mavlink.MAV_SEVERITY_INFO, "armed")
            return ACCEPTED, None
        if pilot.in_air:
            return DENIED, None
        if pilot.armed:
            pilot.armed = False
            self.radio.statustext(mavlink.MAV_SEVERITY_INFO, "disarmed")
        return ACCEPTED, None

    def takeoff(self, params: tuple) -> Answer:
        pilot = self.vehicle.autopilot
        if not pilot.armed or pilot.in_air or pilot.stepping or pilot.pending is not None:
            return DENIED, None
        home = self.vehicle.home
        altitude = float(params[6])
        if not math.isfinite(altitude) or altitude <= 0:
            altitude = 0.0
        elif home.alt_m > 0 and altitude > home.alt_m:
            altitude -= home.alt_m  # AMSL (PX4's reading) -> above the launch point
        pilot.request(("takeoff", min(altitude, MAX_TAKEOFF_M)), False)
        return ACCEPTED, None

    def mission_start(self, params: tuple) -> Answer:
        pilot, protocol = self.vehicle.autopilot, self.vehicle.protocol
        if pilot.mode == MISSION:
            return ACCEPTED, None
        if pilot.mode in (RTL, LAND):
            return DENIED, None
        if self.vehicle.recorder.done_at is not None:
            self.radio.statustext(mavlink.MAV_SEVERITY_WARNING,
                                  "flight recorded: restart vpsim sitl to fly again")
            return DENIED, None
        if not pilot.armed:
            self.radio.statustext(mavlink.MAV_SEVERITY_WARNING,
                                  "mission start denied: not armed")
            return DENIED, None
        if not protocol.items:
            self.radio.statustext(mavlink.MAV_SEVERITY_WARNING,
                                  "mission start denied: no mission")
            return DENIED, None
        snapshot = protocol.snapshot()
        first = params[0]
        start = int(first) if math.isfinite(first) and first >= 1 else protocol.current_seq
        pilot.request(("mission", start, snapshot), True)
        return ACCEPTED, None

    def rtl(self, params: tuple) -> Answer:
        pilot = self.vehicle.autopilot
        if not pilot.in_air and not (pilot.stepping or pilot.pending) or pilot.mode == LAND:
            return DENIED, None
        if pilot.mode != RTL:
            pilot.request(("rtl",), True)
        return ACCEPTED, None

    def set_current(self, params: tuple) -> Answer:
        protocol = self.vehicle.protocol
        seq = params[0]
        if not (math.isfinite(seq) and 0 <= int(seq) < len(protocol.items)):
            return DENIED, None
        protocol.set_current(int(seq))
        return ACCEPTED, None

    def request_message(self, params: tuple) -> Answer:
        streams = self.vehicle.streams
        msg_id = message_id(params[0])
        if msg_id == mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION:
            return ACCEPTED, streams.send_camera_information
        if msg_id in DEFAULT_STREAMS_HZ or msg_id in (mavlink.MAVLINK_MSG_ID_HOME_POSITION,
                                                      mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION):
            return ACCEPTED, lambda: streams.send_message(msg_id)
        return DENIED, None

    def set_interval(self, params: tuple) -> Answer:
        msg_id = message_id(params[0])
        if msg_id not in DEFAULT_STREAMS_HZ or not math.isfinite(params[1]):
            return DENIED, None
        self.vehicle.streams.set_interval(msg_id, params[1])
        return ACCEPTED, None

    def get_interval(self, params: tuple) -> Answer:
        msg_id = message_id(params[0])
        if msg_id not in DEFAULT_STREAMS_HZ:
            return DENIED, None
        interval_us = self.vehicle.streams.interval_us(msg_id)
        return ACCEPTED, lambda: self.radio.send(self.radio.mav.message_interval_encode(
            msg_id, interval_us))

    # -- parameters, time --------------------------------------------------------------------

    def _param_value(self, index: int) -> None:
        name = list(PARAMS)[index]
        value, kind = PARAMS[name]
        self.radio.send(self.radio.mav.param_value_encode(name.encode("ascii"), value, kind,
                                                          len(PARAMS), index))

    def on_param_list(self, msg) -> None:
        if self.radio.addressed(msg) == AUTOPILOT:
            for index in range(len(PARAMS)):
                self._param_value(index)

    def on_param_read(self, msg) -> None:
        if self.radio.addressed(msg) != AUTOPILOT:
            return
        names = list(PARAMS)
        name = msg.param_id if isinstance(msg.param_id, str) else ""
        if 0 <= msg.param_index < len(names):
            self._param_value(msg.param_index)
        elif name in names:
            self._param_value(names.index(name))

    def on_param_set(self, msg) -> None:
        if self.radio.addressed(msg) == AUTOPILOT and msg.param_id in PARAMS:
            self._param_value(list(PARAMS).index(msg.param_id))  # read-only: echo the value

    def on_timesync(self, msg) -> None:
        if msg.tc1 == 0:
            self.radio.send(self.radio.mav.timesync_encode(time.monotonic_ns(), msg.ts1))
