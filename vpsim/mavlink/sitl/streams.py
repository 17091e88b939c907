"""The SITL vehicle's telemetry: the streamed messages and the ones sent on request.

The autopilot (component 1) sends HEARTBEAT as MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_GENERIC;
the camera (component 100) its own HEARTBEAT as MAV_TYPE_CAMERA, CAMERA_INFORMATION on
request and CAMERA_IMAGE_CAPTURED per shot. Streams, on the wall clock (the ground station
reads them in wall time; a flight faster than real time would flood it on the simulated
one): HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE and MISSION_CURRENT at 1 Hz,
GLOBAL_POSITION_INT at 5 Hz, ATTITUDE at 10 Hz (MAV_CMD_SET_MESSAGE_INTERVAL changes them).
Times since boot (``time_boot_ms``) are the vehicle's clock: simulated while the simulation
steps, wall time otherwise. Positions are WGS84 at ``home``; attitudes NED / FRD. SYS_STATUS
carries the battery left (the endurance less the simulated time flown on it; full again
after a swap between sorties) and a 4S pack's voltage for it.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from vpsim import __version__
from vpsim.core.records import Capture
from vpsim.fly.control import yaw_of
from vpsim.mavlink.constants import (
    CAMERA,
    CAPABILITIES,
    DEFAULT_STREAMS_HZ,
    ENU_TO_NED,
    FLU_TO_FRD,
    HOLD,
    LAND,
    MISSION,
    RTL,
    SENSORS,
    TAKEOFF,
)
from vpsim.mavlink.geodesy import enu_to_geodetic

if TYPE_CHECKING:
    from vpsim.mavlink.sitl.vehicle import SitlVehicle


class Streams:
    """The messages ``vehicle`` sends about itself: the streams' ``intervals`` (s; 0: off)
    and when each is due next (perf_counter s), and one sender per message."""

    def __init__(self, vehicle: SitlVehicle) -> None:
        self.vehicle = vehicle
        self.radio = vehicle.radio
        self.intervals = {k: 1.0 / v for k, v in DEFAULT_STREAMS_HZ.items()}
        self.next_due = dict.fromkeys(self.intervals, 0.0)

    def send_due(self) -> None:
        """Send the streams that are due, on the wall clock."""
        now = time.perf_counter()
        for msg_id, interval in self.intervals.items():
            if interval <= 0 or now < self.next_due[msg_id]:
                continue
            due = self.next_due[msg_id] + interval
            self.next_due[msg_id] = due if due > now else now + interval
            self.send_message(msg_id)

    def due_now(self, msg_id: int) -> None:
        """Send stream ``msg_id`` at the next :meth:`send_due`."""
        self.next_due[msg_id] = time.perf_counter()

    def set_interval(self, msg_id: int, interval_us: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL for a streamed message: < 0 off, 0 the default rate,
        else every ``interval_us`` microseconds (at most 1 kHz); due at once."""
        if interval_us < 0:
            self.intervals[msg_id] = 0.0
        elif interval_us == 0:
            self.intervals[msg_id] = 1.0 / DEFAULT_STREAMS_HZ[msg_id]
        else:
            self.intervals[msg_id] = max(interval_us * 1e-6, 0.001)
        self.due_now(msg_id)

    def interval_us(self, msg_id: int) -> int:
        """A streamed message's interval in microseconds (-1: off)."""
        interval = self.intervals[msg_id]
        return int(interval * 1e6) if interval > 0 else -1

    def send_message(self, msg_id: int) -> bool:
        """Send message ``msg_id`` now; False when the vehicle does not send it."""
        senders = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self.send_heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self.send_sys_status,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self.send_extended_state,
            mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: self.vehicle.protocol.send_current,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self.send_position,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self.send_attitude,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self.send_home,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.send_autopilot_version,
            mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION: self.send_camera_information,
        }
        sender = senders.get(msg_id)
        if sender is None:
            return False
        sender()
        return True

    def time_boot_ms(self) -> int:
        return int(self.vehicle.clock_s * 1000.0) & 0xFFFFFFFF

    def geodetic(self, enu: np.ndarray) -> tuple[int, int, int, int]:
        """lat, lon (degE7), altitude AMSL and relative to home (mm) of an ENU point (3,) m."""
        home = self.vehicle.home
        lat, lon, rel = enu_to_geodetic(np.asarray(enu, dtype=np.float64), home)
        return (int(round(lat * 1e7)), int(round(lon * 1e7)),
                int(round((rel + home.alt_m) * 1000.0)), int(round(rel * 1000.0)))

    def send_heartbeat(self) -> None:
        pilot = self.vehicle.autopilot
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if pilot.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if pilot.mode in (TAKEOFF, MISSION, RTL, LAND):
            base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        elif pilot.mode == HOLD:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        status = mavlink.MAV_STATE_ACTIVE if (pilot.armed or pilot.in_air) else \
            mavlink.MAV_STATE_STANDBY
        radio = self.radio
        radio.send(radio.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR,
                                              mavlink.MAV_AUTOPILOT_GENERIC, base, pilot.mode,
                                              status))
        radio.send(radio.camera_mav.heartbeat_encode(
            mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
            mavlink.MAV_STATE_ACTIVE), CAMERA)

    def send_sys_status(self) -> None:
        stats = self.radio.stats
        errors = sum(stats[k] for k in ("bad_crc", "bad_prefix", "bad_data", "truncated",
                                        "parse_errors", "bad_signature"))
        # health also carries GEOFENCE (no fence, so never breached): ArduPilot does the
        # same, and MAVProxy announces a "fence breach" when that bit is clear
        health = SENSORS | mavlink.MAV_SYS_STATUS_GEOFENCE
        left = self.vehicle.flight.battery_remaining()
        percent = -1 if left is None else int(round(100 * left))
        # a 4S pack: 4.2 V a cell full, 3.5 V empty (the endurance's end)
        millivolts = int(round(16800 - 2800 * (1.0 - (1.0 if left is None else left))))
        self.radio.send(self.radio.mav.sys_status_encode(SENSORS, SENSORS, health, 100,
                                                         millivolts, -1, percent, 0,
                                                         min(errors, 65535), 0, 0, 0, 0))

    def send_extended_state(self) -> None:
        pilot = self.vehicle.autopilot
        landed = (mavlink.MAV_LANDED_STATE_ON_GROUND if not pilot.in_air else
                  mavlink.MAV_LANDED_STATE_TAKEOFF if pilot.mode == TAKEOFF else
                  mavlink.MAV_LANDED_STATE_LANDING if pilot.mode == LAND else
                  mavlink.MAV_LANDED_STATE_IN_AIR)
        self.radio.send(self.radio.mav.extended_sys_state_encode(
            mavlink.MAV_VTOL_STATE_UNDEFINED, landed))

    def send_position(self) -> None:
        state = self.vehicle.flight.session.state()
        lat, lon, alt, rel = self.geodetic(state.position)
        v = state.velocity
        ned = ENU_TO_NED @ state.rotation @ FLU_TO_FRD
        heading = math.degrees(yaw_of(ned)) % 360.0
        self.radio.send(self.radio.mav.global_position_int_encode(
            self.time_boot_ms(), lat, lon, alt, rel, int(round(v[1] * 100)),
            int(round(v[0] * 100)), int(round(-v[2] * 100)), int(round(heading * 100)) % 36000))

    def send_attitude(self) -> None:
        state = self.vehicle.flight.session.state()
        m = ENU_TO_NED @ state.rotation @ FLU_TO_FRD
        roll = math.atan2(m[2, 1], m[2, 2])
        pitch = math.asin(max(-1.0, min(1.0, -m[2, 0])))
        yaw = yaw_of(m)
        w = state.angular_velocity
        self.radio.send(self.radio.mav.attitude_encode(self.time_boot_ms(), roll, pitch, yaw,
                                                       float(w[0]), float(-w[1]),
                                                       float(-w[2])))

    def send_home(self) -> None:
        launch = self.vehicle.flight.launch
        lat, lon, alt, _ = self.geodetic(launch)
        x, y, z = ENU_TO_NED @ launch
        self.radio.send(self.radio.mav.home_position_encode(
            lat, lon, alt, float(x), float(y), float(z), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            int(self.vehicle.clock_s * 1e6)))

    def send_autopilot_version(self) -> None:
        major, minor, patch = (int(p) if p.isdigit() else 0
                               for p in (__version__.split(".") + ["0", "0"])[:3])
        version = (major << 24) | (minor << 16) | (patch << 8) | 0xFF  # FIRMWARE_VERSION_TYPE
        self.radio.send(self.radio.mav.autopilot_version_encode(
            CAPABILITIES, version, 0, 0, 0, bytes(8), bytes(8), bytes(8), 0, 0, 0, bytes(18)))

    def send_camera_information(self) -> None:
        k = self.vehicle.plan.intrinsics
        sensor_w = 36.0  # a 35 mm-equivalent sensor: focal length fx / W x 36 mm
        self.radio.send(self.radio.camera_mav.camera_information_encode(
            self.time_boot_ms(), b"vpsim".ljust(32, b"\0"), b"sim camera".ljust(32, b"\0"),
            0, float(k.fx / k.width * sensor_w), sensor_w, float(sensor_w * k.height / k.width),
            int(k.width), int(k.height), 0, mavlink.CAMERA_CAP_FLAGS_CAPTURE_IMAGE, 0, b"", 0,
            0), CAMERA)

    def send_image_captured(self, capture: Capture, index: int) -> None:
        """CAMERA_IMAGE_CAPTURED for a capture (its captures.json entry, the ``index``-th
        image): where the telemetry puts the camera and how it is turned, and the image's
        path (relative to the flight folder when the absolute one does not fit)."""
        tel = capture.telemetry
        rotation = np.asarray(tel["cam_from_world"]["R"], dtype=np.float64)
        lat, lon, alt, rel = self.geodetic(tel["position"])
        # camera attitude: x along the optical axis, y right, z down, in NED
        frd = ENU_TO_NED @ rotation.T[:, [2, 0, 1]]
        url = str((self.vehicle.out_dir / capture.image).resolve())
        if len(url) > 204:
            url = capture.image
        vehicle = self.vehicle
        self.radio.send(self.radio.camera_mav.camera_image_captured_encode(
            self.time_boot_ms(), int((vehicle.boot_epoch + vehicle.clock_s) * 1e6), 0, lat, lon,
            alt, rel, quaternion(frd), index, 1, url.encode("utf-8")), CAMERA)


def quaternion(m: np.ndarray) -> list[float]:
    """(w, x, y, z), w >= 0, of a rotation matrix (3, 3) (Shepperd's method)."""
    m = np.asarray(m, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    if q[0] < 0:
        q = [-v for v in q]
    return [float(v) for v in q]
