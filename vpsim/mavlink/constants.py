"""The MAVLink wing's numbers, in one module that imports none of the others but geodesy (so
that no split of the wing makes an import circle).

Mission files: MAVLink numbers the mission modules use (values of
``pymavlink.dialects.v20.ardupilotmega``, a superset of common, listed here so readers see them),
the frame and command groups built from them, and QGroundControl's .plan numbers.

The SITL vehicle: its MAVLink identity, custom modes, streams, limits and timeouts.

Identity
    MAVLink 2 only (the ``pymavlink.dialects.v20.common`` module, whatever MAVLINK20 says;
    importing it changes nothing in the process: a caller's own mavutil keeps the protocol
    its MAVLINK20 chose). System 1: the autopilot, component 1, and the camera, component 100.
    Custom modes (HEARTBEAT.custom_mode): 0 standby (on the ground), 1 take-off, 2 hold,
    3 mission, 4 return to launch, 5 land (the link-loss failsafe's landing).
"""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from vpsim.mavlink.geodesy import Home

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

QGC_FIRMWARE_PX4 = 12
QGC_FIRMWARE_ARDUPILOT = 3
QGC_VEHICLE_MULTIROTOR = 2
QGC_ALTITUDE_MODE = {3: 1, 6: 1, 0: 2, 5: 2, 10: 4, 11: 4}  # frame -> QGC AltitudeMode


# -- the SITL vehicle -----------------------------------------------------------------------------

DEFAULT_LISTEN = "udpin:127.0.0.1:14550"
DEFAULT_HOME = Home(47.397742, 8.545594, 488.0)  # PX4 SITL's default, Zurich
SYSTEM_ID = 1
AUTOPILOT = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1
CAMERA = mavlink.MAV_COMP_ID_CAMERA  # 100
SITL_ALGORITHM_VERSION = 1
ITEM_TIMEOUT_S = 1.5
ITEM_RETRIES = 5
MAX_MISSION_ITEMS = 10_000
HOLD_TIMEOUT_S = 600.0  # holding in the air this long (simulated, paced) returns to launch
LINK_LOSS_TIMEOUT_S = 5.0  # PX4's COM_DL_LOSS_T default
LINK_LOSS_ACTIONS = ("rtl", "land", "continue")
MAX_GCS_TRACKED = 16  # ground stations whose last HEARTBEAT time is kept (the latest)
MAX_TAKEOFF_M = 120.0
MAX_RANGE_M = 2000.0  # a mission position farther than this from home is refused
PEER_TIMEOUT_S = 60.0
MAX_PEERS = 8  # addresses (udpin) the vehicle sends to
RECEIVE_BUFFER_BYTES = 4 << 20  # asked of the kernel (it may give less): a burst waits there
MAX_DATAGRAMS_PER_POLL = 256
SIGNING_EPOCH = 1420070400  # MAVLink signing timestamps count 10 us from 2015-01-01
SIGNING_NEW_STREAM_LAG = 60 * 100_000  # a new stream may start a minute behind (10 us units)
PROBE_SEQ = 1 << 24  # seq offset of the position probes inserted into the mission replay
INT32_MAX = 2**31 - 1

# custom modes (HEARTBEAT.custom_mode)
STANDBY, TAKEOFF, HOLD, MISSION, RTL, LAND = 0, 1, 2, 3, 4, 5
MODE_NAMES = {STANDBY: "standby", TAKEOFF: "take-off", HOLD: "hold", MISSION: "mission",
              RTL: "return to launch", LAND: "land"}

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
MISSION_TYPE = mavlink.MAV_MISSION_TYPE_MISSION

# streamed messages: id -> default rate (Hz, wall clock)
DEFAULT_STREAMS_HZ = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 10.0,
}
SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
           | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mavlink.MAV_SYS_STATUS_SENSOR_GPS
           | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
           | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
PARAMS = {"SYSID_THISMAV": (float(SYSTEM_ID), mavlink.MAV_PARAM_TYPE_INT32)}
ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])
