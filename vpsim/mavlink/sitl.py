"""`vpsim sitl`: a MAVLink 2 vehicle backed by the PyBullet flight of :mod:`vpsim.fly.stage`.

Ground-control software (QGroundControl, MAVProxy, a pymavlink script) connects to it, uploads
a mission, arms, starts it and gets images: the vehicle flies the mission item by item in the
simulation, renders a calibrated image at every capture command and, once it has landed,
writes a flight folder in the format of ``vpsim fly`` (captures.json, images/, masks/,
telemetry.csv, route.json, route.png, plus mission.plan: the mission as flown), so that
``vpsim reconstruct`` and ``vpsim evaluate`` take it as they take any flight.

Target
    A plan.json, a plan folder holding one, or a ``vpsim run`` folder (``DIR/plan/plan.json``).
    Its scene (the target mesh for rendering and the obstacle map) and its camera (K, scaled
    by ``FlySettings.image_scale``) are used; its viewpoints only pick the launch point (the
    take-off spot ``vpsim fly`` would use, which is also where ``mission.plan_to_items`` puts
    the NAV_TAKEOFF). The uploaded mission says what is flown. A scene folder alone is refused:
    it has no camera.

Link (``listen``)
    ``udpin:HOST:PORT`` (default ``udpin:127.0.0.1:14550``): the vehicle binds there and
    answers every peer it has heard from (MAVProxy ``--master=udpout:127.0.0.1:14550``, a
    pymavlink ``udpout:`` connection). ``udpout:HOST:PORT``: the vehicle sends to a ground
    station listening there (QGroundControl listens on UDP 14550, so with QGC running use
    ``udpout:127.0.0.1:14550``). Loopback is the default; any other address is taken because
    it was asked for, with a warning (anyone on that network can command the vehicle; use
    signing). A port already bound raises InputError.

Identity and messages
    MAVLink 2 only (the ``pymavlink.dialects.v20.common`` module, whatever MAVLINK20 says;
    importing this module changes nothing in the process: a caller's own mavutil keeps the
    protocol its MAVLINK20 chose). System 1:
    the autopilot, component 1 (HEARTBEAT as MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_GENERIC), and
    the camera, component 100 (its own HEARTBEAT as MAV_TYPE_CAMERA, CAMERA_INFORMATION on
    request, CAMERA_IMAGE_CAPTURED per shot). Streams, in simulated time: HEARTBEAT,
    SYS_STATUS, EXTENDED_SYS_STATE and MISSION_CURRENT at 1 Hz, GLOBAL_POSITION_INT at 5 Hz,
    ATTITUDE at 10 Hz (MAV_CMD_SET_MESSAGE_INTERVAL changes them). Target ids 0 mean "any";
    messages for another system or component are counted and ignored. Custom modes
    (HEARTBEAT.custom_mode): 0 standby (on the ground), 1 take-off, 2 hold, 3 mission,
    4 return to launch, 5 land (the link-loss failsafe's landing).

Commands (COMMAND_LONG and COMMAND_INT; every one is answered with COMMAND_ACK)
    COMPONENT_ARM_DISARM (no disarming in the air), NAV_TAKEOFF (param7: altitude above the
    launch point, or AMSL when above home's altitude; the vehicle climbs and holds),
    MISSION_START (param1: first item; armed; flies the uploaded mission from the ground or
    from a hold), NAV_RETURN_TO_LAUNCH and NAV_LAND (both: back along a collision-free path to
    the launch point and land), DO_SET_MISSION_CURRENT, REQUEST_MESSAGE (HOME_POSITION,
    AUTOPILOT_VERSION, CAMERA_INFORMATION and the streamed messages), GET_HOME_POSITION,
    REQUEST_AUTOPILOT_CAPABILITIES, SET_MESSAGE_INTERVAL, GET_MESSAGE_INTERVAL; to the camera:
    REQUEST_MESSAGE CAMERA_INFORMATION, REQUEST_CAMERA_INFORMATION. Anything else:
    MAV_RESULT_UNSUPPORTED. PARAM_REQUEST_LIST/READ see one read-only parameter
    (SYSID_THISMAV); TIMESYNC is answered.

Mission protocol (https://mavlink.io/en/services/mission.html), mission type MISSION
    Upload: MISSION_COUNT -> MISSION_REQUEST_INT per item (MISSION_ITEM_INT or the legacy
    MISSION_ITEM accepted), re-requested after ``item_timeout_s`` (1.5 s) up to
    ``item_retries`` (5) times and whenever an item comes out of order, abandoned after the
    last retry (MISSION_ACK MAV_MISSION_OPERATION_CANCELLED); a new MISSION_COUNT from the
    same ground station restarts it at once (as ArduPilot does), one from another is denied
    (MAV_MISSION_DENIED) until the upload ends or is abandoned; MISSION_ACK at the
    end: MAV_MISSION_ACCEPTED once the mission replays as flyable (below), else the
    MAV_MISSION_RESULT saying why (MAV_MISSION_INVALID: an item the replay cannot read, a
    position not finite or farther than ``MAX_RANGE_M`` from home;
    MAV_MISSION_INVALID_PARAM5_X / PARAM6_Y: a latitude / longitude off the globe, or a
    legacy float x / y that MISSION_ITEM_INT cannot carry), with a STATUSTEXT naming the
    item; the mission stored before is kept. Download: MISSION_REQUEST_LIST ->
    MISSION_COUNT, MISSION_REQUEST_INT / MISSION_REQUEST answered with the items exactly as
    uploaded. MISSION_CLEAR_ALL, MISSION_SET_CURRENT. Fence and rally: empty; an upload of a
    non-empty one gets MAV_MISSION_UNSUPPORTED. Items are numbered from 0 (PX4's way); an
    item 0 that is a NAV_WAYPOINT at the launch point (or home) with an AMSL altitude on the
    ground, as MAVProxy sends a WPL file's home line to ArduPilot, is taken as the home
    position and not flown.

The flight
    The mission is replayed with :func:`vpsim.mavlink.mission.items_to_captures` (positions, gimbal,
    yaw, region of interest), probing the vehicle's position and camera direction after each
    navigation item. The vehicle then flies it item by item: NAV_TAKEOFF climbs straight up
    (a mission without one starts with that climb too), NAV_WAYPOINT (and the LOITER kinds)
    flies the straight segment and holds for param1 s, a capture command settles the camera on
    its viewpoint and direction (``vpsim fly``'s settle thresholds and timeout) and renders the
    image, DO_CHANGE_SPEED sets the cruise speed, NAV_LAND lands there, NAV_RETURN_TO_LAUNCH
    and the end of the mission return along vpsim's collision-free path and land. Each leg is
    checked against the obstacle map: one that passes within the safety margin of the target
    (the drone flies through it: the target has no collision shape) is logged, reported by
    STATUSTEXT and listed in captures.json. MISSION_CURRENT follows the item being flown,
    MISSION_ITEM_REACHED each navigation item reached. The flight runs in simulated time as
    fast as it can, or paced to the wall clock with ``realtime``; holding after a take-off
    command is always paced (the vehicle waits for a person) and ends after
    ``HOLD_TIMEOUT_S`` with a return to launch. Viewpoint ids are the capture items' seq.

Data-link loss (``LinkLoss``; PX4's COM_DL_LOSS_T and NAV_DLL_ACT)
    The ground station whose command started the flight (take-off, mission start; a later
    flight command hands control to its sender) is watched: ``timeout_s`` (5 s) without a
    HEARTBEAT from it (same system and component) while flying, and the vehicle applies
    ``action``: "rtl" (default, as PX4: return along the collision-free path and land), "land"
    (straight down where it is; a descent through the target is flown and reported as any
    unsafe leg) or "continue" (the mission, or the hold, goes on). It says so by STATUSTEXT
    ("data link lost: returning to launch") and records the event in captures.json
    (``sitl.failsafe``: event, simulated ``time_s``, wall-clock ``silent_s``, mode, the item
    ``seq`` it was at, the action); the captures taken are written as after any flight, the
    ones not flown listed as missed ("cut short (data link lost: ...)"). A HEARTBEAT from it
    again before landing is announced ("data link regained") and recorded; the return or
    landing goes on (a ground station may then command again: a mission cannot be restarted
    from a return). During a return or landing a loss is only reported. A ground station that
    never sent a HEARTBEAT is not watched (warned at take-off), as PX4 does.
    The timeout is wall-clock time, not simulated time: the ground station sends its
    heartbeats on the wall clock (1 Hz), and as fast as it can the simulation runs many
    simulated seconds per wall second, so a simulated timeout would cut a healthy link. With
    ``realtime`` both clocks agree; as fast as it can, the vehicle flies farther (in simulated
    time) before it reacts than a real one would. Datagrams are read before the check, and
    no loss is declared while unread ones may still hold the heartbeat.

Signing
    With a 32-byte key, every message the vehicle sends is signed and only correctly signed
    messages are accepted (unsigned or wrongly signed ones, MAVLink 1 included, are counted
    and dropped). Replays are refused: a signed packet must be newer than the last one of its
    stream (link id, system, component), and a stream the vehicle has not heard yet must
    start at most a minute behind its clock (the MAVLink signing rules). The signature is
    checked before any of that state is touched (pymavlink's own check records the timestamp
    of a forged packet first, which lets one forged packet lock a ground station out; see
    ``_MAVLink``), so forged, tampered and replayed packets change nothing. Not covered: a
    packet captured less than a minute before the vehicle started, from a stream it has not
    heard since, is accepted once (the spec's window); without a key anyone who reaches the
    port commands the vehicle. :func:`read_signing_key` reads the CLI's key file: 64 hex
    digits; or exactly 32 bytes (not ending in a newline) as the raw key; or else a
    passphrase (the file's text without its trailing newline) hashed with SHA-256, as
    MAVProxy's ``signing setup PASSPHRASE`` does.

Robustness
    Each UDP datagram is parsed on its own (a truncated packet cannot swallow the next one);
    bad prefixes, bad CRCs, truncated and unknown messages, bad signatures and messages for
    other targets are counted (``SitlVehicle.stats``, and in captures.json) and dropped; an
    exception in a handler is logged and counted, never fatal. Every wait is bounded in time.
    Memory is bounded whatever arrives: the tables keyed by what a sender chooses hold at most
    ``MAX_PEERS`` addresses (a sender of only badly signed packets never displaces a valid
    one), ``MAX_GCS_TRACKED`` heartbeat senders, one counter per message type and, with
    signing, authentic streams only. The socket asks for a ``RECEIVE_BUFFER_BYTES`` receive
    buffer, so a burst waits rather than pushing the ground station's packets out.
    tests/mavlink/test_sitl_faults.py floods a flying vehicle with random and mutated packets.
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import hmac
import ipaddress
import logging
import math
import select
import socket
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from vpsim import __version__
from vpsim.core import artifacts
from vpsim.core.errors import InputError
from vpsim.core.settings import FlySettings
from vpsim.fly.control import QuadParams, QuadState
from vpsim.fly.route import Route, polyline_length, route_figure
from vpsim.fly.session import LANDING_HEIGHT_M, FlightOutcome, FlightSession
from vpsim.fly.tour import LoadedPlan, PlannedView, airspace, load_plan, obstacle_map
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
    GLOBAL_FRAMES,
    NAV_POSITION_COMMANDS,
)
from vpsim.mavlink.files import write_qgc_plan
from vpsim.mavlink.geodesy import Home, enu_to_geodetic, geodetic_to_enu, parse_home
from vpsim.mavlink.items import MissionItem, command_name, has_location, item_from_message
from vpsim.mavlink.replay import items_to_captures

log = logging.getLogger(__name__)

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
_PROBE = 1 << 24  # seq offset of the position probes inserted into the mission replay

# custom modes (HEARTBEAT.custom_mode)
STANDBY, TAKEOFF, HOLD, MISSION, RTL, LAND = 0, 1, 2, 3, 4, 5
MODE_NAMES = {STANDBY: "standby", TAKEOFF: "take-off", HOLD: "hold", MISSION: "mission",
              RTL: "return to launch", LAND: "land"}

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
MISSION_TYPE = mavlink.MAV_MISSION_TYPE_MISSION

# streamed messages: id -> default rate (Hz, simulated time)
DEFAULT_STREAMS_HZ = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 10.0,
}
_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
            | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mavlink.MAV_SYS_STATUS_SENSOR_GPS
            | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
            | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
_CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
                 | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                 | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
_PARAMS = {"SYSID_THISMAV": (float(SYSTEM_ID), mavlink.MAV_PARAM_TYPE_INT32)}
_ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])


# -- keys, targets, home ------------------------------------------------------------------------

def read_signing_key(path: str | Path) -> bytes:
    """The 32-byte signing key in a file: 64 hex digits; exactly 32 bytes not ending in a
    newline (the raw key); else a passphrase (the text without its trailing newline) hashed
    with SHA-256, as MAVProxy's ``signing setup`` does. Bad files raise InputError."""
    path = Path(path)
    data = artifacts.read_input(path, "the signing key")
    stripped = data.strip()
    if len(stripped) == 64:
        try:
            return bytes.fromhex(stripped.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(data) == 32 and not data.endswith(b"\n"):
        return data
    try:
        passphrase = data.decode("utf-8").rstrip("\r\n")
    except UnicodeDecodeError as exc:
        raise InputError("a signing key file holds 64 hex digits, 32 raw bytes or a text "
                         "passphrase", path) from exc
    if not passphrase:
        raise InputError("the signing key file is empty", path)
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def resolve_target(target: str | Path) -> Path:
    """The plan.json of a TARGET (``artifacts.plan_json_path``); none raises InputError."""
    path = artifacts.plan_json_path(target)
    if not path.is_file():
        raise InputError("no such file or folder" if not Path(target).exists() else
                         "no plan.json in this folder (nor in its plan/)", Path(target))
    return path


def _home(home: Home | str | None) -> Home:
    if home is None:
        return DEFAULT_HOME
    if isinstance(home, Home):
        return home.check()
    return parse_home(home)


# -- the link -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Endpoint:
    """``mode`` "udpin" (bind host:port) or "udpout" (send to host:port)."""

    mode: str
    host: str
    port: int


def parse_listen(text: str) -> Endpoint:
    """``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``udp:HOST:PORT`` (= udpin) or ``HOST:PORT``
    (= udpin); InputError otherwise."""
    parts = str(text).strip().split(":")
    mode = "udpin"
    if parts and parts[0] in ("udpin", "udpout", "udp"):
        mode = "udpin" if parts[0] == "udp" else parts[0]
        parts = parts[1:]
    try:
        if len(parts) != 2 or not parts[0]:
            raise ValueError
        port = int(parts[1])
        if not 0 < port < 65536:
            raise ValueError
    except ValueError:
        raise InputError(f"bad listen address {text!r}: expected udpin:HOST:PORT or "
                         f"udpout:HOST:PORT (TCP and serial links are not supported)") from None
    return Endpoint(mode, parts[0], port)


class MavlinkLink:
    """A UDP socket carrying MAVLink datagrams: bound at ``udpin:HOST:PORT`` (replies go to
    every peer heard from in the last minute) or sending to ``udpout:HOST:PORT``. ``write``
    is what a pymavlink ``MAVLink`` object sends through."""

    def __init__(self, listen: str) -> None:
        self.listen = listen
        self.endpoint = ep = parse_listen(listen)
        try:
            address = socket.gethostbyname(ep.host)
        except OSError as exc:
            raise InputError(f"cannot resolve host {ep.host!r} ({exc})", listen) from None
        self.address = (address, ep.port)
        if not ipaddress.ip_address(address).is_loopback:
            log.warning("MAVLink link %s is not on loopback: anyone who can reach %s can "
                        "command the simulated vehicle (use a signing key)", listen, address)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:  # no SO_REUSEADDR: a port in use must fail here
            if ep.mode == "udpin":
                self.sock.bind(self.address)
            else:
                local = "127.0.0.1" if ipaddress.ip_address(address).is_loopback else "0.0.0.0"
                self.sock.bind((local, 0))
        except OSError as exc:
            self.sock.close()
            if exc.errno == errno.EADDRINUSE:
                raise InputError(f"port {ep.port} already in use", listen) from None
            raise InputError(f"cannot bind {ep.host}:{ep.port} ({exc.strerror})",
                             listen) from None
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        # address -> (time last heard, monotonic s; whether it sent a valid message)
        self.peers: dict[tuple, tuple[float, bool]] = {}
        if ep.mode == "udpout":
            self.peers[self.address] = (math.inf, True)
        self.bytes_sent = 0
        self.send_errors = 0

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def heard(self, addr: tuple, valid: bool = True) -> None:
        """Remember ``addr`` as a peer (udpin; ``valid``: it sent a message the vehicle
        accepts, not only a badly signed one). At most ``MAX_PEERS``: a newcomer displaces a
        peer silent for ``PEER_TIMEOUT_S``, else the least recently heard of those that
        sent nothing valid; an invalid newcomer never displaces a valid peer (so a flood
        from many addresses cannot cut the ground station off its telemetry)."""
        if self.endpoint.mode != "udpin":
            return
        now = time.monotonic()
        if addr not in self.peers and len(self.peers) >= MAX_PEERS:
            for old in [a for a, (t, _) in self.peers.items() if now - t >= PEER_TIMEOUT_S]:
                del self.peers[old]
            if len(self.peers) >= MAX_PEERS:
                victims = [a for a, (_, ok) in self.peers.items() if not ok] or \
                    (list(self.peers) if valid else [])
                if not victims:
                    return
                del self.peers[min(victims, key=lambda a: self.peers[a][0])]
        self.peers[addr] = (now, valid or self.peers.get(addr, (0.0, False))[1])

    def write(self, buf: bytes) -> None:
        now = time.monotonic()
        live = [a for a, (t, _) in self.peers.items() if now - t < PEER_TIMEOUT_S]
        if not live and self.peers:  # keep the most recent one
            live = [max(self.peers, key=lambda a: self.peers[a][0])]
        for addr in live:
            try:
                self.sock.sendto(buf, addr)
                self.bytes_sent += len(buf)
            except OSError:
                self.send_errors += 1

    def wait(self, timeout_s: float) -> None:
        """Block until a datagram arrives or ``timeout_s`` passes."""
        try:
            select.select([self.sock], [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            time.sleep(min(max(0.0, timeout_s), 0.05))

    def receive(self) -> list[tuple[bytes, tuple]]:
        """The datagrams waiting (at most ``MAX_DATAGRAMS_PER_POLL``)."""
        out = []
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable from a peer that went away
                continue
            out.append((data, addr))
        return out

    def close(self) -> None:
        self.sock.close()


class _MAVLink(mavlink.MAVLink):
    """pymavlink's MAVLink (v2 common dialect) with a signature check that lets no forged
    packet touch the replay protection. pymavlink 2.4.50 records a packet's timestamp for
    its stream (link id, system, component) *before* it checks the signature: one forged
    packet with a timestamp far ahead locks the real sender's stream out for good (its
    timestamps are all "old" from then on), and forged packets of made-up streams fill the
    table without bound. Here the signature is checked first (in constant time); only an
    authentic packet is then held to the timestamp rules of the MAVLink signing spec (newer
    than the last one of its stream; a new stream at most a minute behind the vehicle's
    clock) and recorded."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        signing = self.signing
        digest = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            return False
        low, high = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
        timestamp = low + (high << 32)  # 10 us since 2015-01-01
        stream = (msgbuf[-13], srcSystem, srcComponent)
        last = signing.stream_timestamps.get(stream)
        if (timestamp <= last) if last is not None else \
                (timestamp + SIGNING_NEW_STREAM_LAG < signing.timestamp):
            return False  # a replay, or a new stream's packet from too long ago
        signing.stream_timestamps[stream] = timestamp
        signing.timestamp = max(signing.timestamp, timestamp)
        return True


def _setup_signing(mav: mavlink.MAVLink, key: bytes, link_id: int) -> None:
    """Sign everything ``mav`` sends and accept only correctly signed messages."""
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.allow_unsigned_callback = lambda _mav, _msg_id: False
    mav.signing.link_id = link_id
    mav.signing.timestamp = int((max(time.time(), SIGNING_EPOCH) - SIGNING_EPOCH) * 100_000)


# -- the mission as stored and as flown ---------------------------------------------------------

class MissionRejected(Exception):
    """A mission (or one of its items) the vehicle will not store: ``result`` the
    MAV_MISSION_RESULT its MISSION_ACK carries, ``text`` why (short: it goes out as
    STATUSTEXT after "mission rejected: ")."""

    def __init__(self, result: int, text: str) -> None:
        super().__init__(text)
        self.result = result
        self.text = text


_INT32 = 2**31 - 1


@dataclass(frozen=True)
class StoredItem:
    """An uploaded item exactly as it came (x, y as the MISSION_ITEM_INT integers; the floats
    too when it came as a legacy MISSION_ITEM) and as a :class:`mission.MissionItem`."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float
    legacy_xy: tuple[float, float] | None
    item: MissionItem

    @classmethod
    def from_message(cls, msg) -> StoredItem:
        """The item a MISSION_ITEM_INT or MISSION_ITEM carries; MissionRejected (with the
        MAV_MISSION_INVALID_PARAM5_X / PARAM6_Y result) when its x or y cannot be flown or
        sent back: a latitude off +-90 or a longitude off +-180 degrees of a positional item
        in a global frame, or a legacy float that does not fit MISSION_ITEM_INT's int32."""
        legacy = msg.get_type() == "MISSION_ITEM"
        if legacy:
            scale = 1e7 if msg.frame in GLOBAL_FRAMES else 1.0
            x = int(round(msg.x * scale)) if math.isfinite(msg.x) else 0
            y = int(round(msg.y * scale)) if math.isfinite(msg.y) else 0
        else:
            x, y = int(msg.x), int(msg.y)
        item = item_from_message(msg)
        located = msg.frame in GLOBAL_FRAMES and has_location(msg.command)
        for name, wire, value, limit, result in (
                ("x", x, item.x, 90.0, mavlink.MAV_MISSION_INVALID_PARAM5_X),
                ("y", y, item.y, 180.0, mavlink.MAV_MISSION_INVALID_PARAM6_Y)):
            if abs(wire) > _INT32 or (located and math.isfinite(value) and abs(value) > limit):
                raise MissionRejected(result, f"item {msg.seq} {name} out of range")
        return cls(int(msg.seq), int(msg.frame), int(msg.command), int(msg.current),
                   int(msg.autocontinue), (msg.param1, msg.param2, msg.param3, msg.param4),
                   x, y, float(msg.z), (msg.x, msg.y) if legacy else None, item)

    def legacy_floats(self) -> tuple[float, float]:
        if self.legacy_xy is not None:
            return self.legacy_xy
        scale = 1e-7 if self.frame in GLOBAL_FRAMES else 1.0
        return self.x * scale, self.y * scale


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

    Positions and directions come from :func:`vpsim.mavlink.mission.items_to_captures`, run on the
    items with a one-image probe capture after every navigation item (so the probe reads
    where the replay has the vehicle and where its camera looks)."""
    nan = float("nan")
    probed: list[MissionItem] = []
    for item in items:
        probed.append(item)
        if item.command in NAV_POSITION_COMMANDS or \
                item.command == CMD_NAV_RETURN_TO_LAUNCH:
            probed.append(MissionItem(_PROBE + item.seq, FRAME_MISSION,
                                               CMD_IMAGE_START_CAPTURE, 0.0, 0.0, 1.0,
                                               0.0, 0.0, 0.0, nan))
    shots, notes = items_to_captures(probed, home)
    by_seq = {item.seq: item for item in items}
    steps: list[Step] = []
    for shot in shots:
        position = np.asarray(shot.position, dtype=np.float64)
        direction = np.asarray(shot.direction, dtype=np.float64)
        direction = direction / max(np.linalg.norm(direction), 1e-12)
        if shot.seq < _PROBE:
            steps.append(Step("capture", int(shot.seq), position, direction))
            continue
        item = by_seq[shot.seq - _PROBE]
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


# -- the flight ---------------------------------------------------------------------------------

class SitlFlight:
    """A :class:`vpsim.fly.session.FlightSession` kept alive for a vehicle: one PyBullet world
    from start-up on, legs flown on command, the drone resting on the launch point until it
    takes off; the obstacle map the legs are checked against, the legs flown and the point
    the camera holds."""

    def __init__(self, plan: LoadedPlan, out_dir: Path, settings: FlySettings,
                 params: QuadParams, on_step: Callable[[float, QuadState], bool]) -> None:
        self.session = FlightSession(plan, out_dir, settings, params, on_step=on_step)
        self.plan = plan
        self.margin = self.session.limits.margin_m
        space = airspace(plan, self.session.limits)
        self.obstacle = space.obstacle
        self.launch = space.takeoff(plan)
        # where the climb from the launch point ends (route._climb_point for z = 0)
        self.climb = np.array([self.launch[0], self.launch[1],
                               max(self.session.limits.min_altitude_m, self.margin)])
        self.look = np.array([1.0, 0.0, 0.0])
        self.stop: np.ndarray | None = None  # the point the camera holds (None: on the ground)
        self.legs: list[np.ndarray] = []
        self.leg_index = 0
        self.session.start(self.launch)  # last: what it acquires, it releases on failure

    def camera_position(self) -> np.ndarray:
        return self.session.camera_position()

    def cover(self, points: np.ndarray) -> None:
        """Make the obstacle map cover ``points`` (K, 3) with room for detours (rebuilt over
        the target, the launch point and them when it does not)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        lo = self.obstacle.origin + self.margin
        hi = self.obstacle.origin + np.array(self.obstacle.shape) * self.obstacle.pitch \
            - self.margin
        if np.all((points >= lo) & (points <= hi)):
            return
        self.obstacle, _ = obstacle_map(self.plan, self.session.limits,
                                        np.vstack([points, self.launch[None]]))

    def fly_path(self, path: np.ndarray, look: np.ndarray | None, hold: bool,
                 timeout_extra: float) -> bool:
        """Fly the camera along ``path`` (K, 3) looking along ``look`` (level ahead when
        None); with ``hold`` wait until settled. True when it got there (settled)."""
        path = np.asarray(path, dtype=np.float64).reshape(-1, 3)
        if look is None:
            state = self.session.state()
            look = np.array([state.rotation[0, 0], state.rotation[1, 0], 0.0])
            look = look / np.linalg.norm(look) if np.linalg.norm(look) > 1e-9 \
                else np.array([1.0, 0.0, 0.0])
        self.legs.append(path)
        self.look = np.asarray(look, dtype=np.float64)
        self.stop = path[-1].copy()
        ok = self.session.fly_leg(path, self.look, self.leg_index, hold, timeout_extra)
        self.leg_index += 1
        return ok

    def settled_at(self, point: np.ndarray, direction: np.ndarray) -> bool:
        """Whether the camera is settled on ``point`` looking along ``direction``."""
        return self.session.settled(np.asarray(point, float), np.asarray(direction, float))

    def hover(self) -> None:
        """One control step holding the camera on ``stop``, looking along ``look``."""
        point = self.stop if self.stop is not None else self.camera_position()
        self.session.fly_leg(np.array([point, point]), self.look, self.leg_index, hold=False,
                             timeout_extra=0.0)

    def clearance(self, path: np.ndarray) -> float:
        """The least clearance (m, a lower bound; 0 inside) from the target along ``path``."""
        path = np.asarray(path, dtype=np.float64).reshape(-1, 3)
        if len(path) < 2:
            return float(self.obstacle.clearance(path)[0])
        samples = []
        step = 0.5 * self.obstacle.pitch
        for a, b in zip(path[:-1], path[1:], strict=True):
            n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
            samples.append(a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a))
        points = np.vstack(samples)
        return float(self.obstacle.clearance(points, self.margin).min())

    def _anchor(self) -> list[np.ndarray]:
        """The start of a planned path: the camera, then the free point it holds, if any."""
        here = self.camera_position()
        if self.stop is not None and self.obstacle.is_free(self.stop)[0]:
            return [here, self.stop]
        return [here]

    def path_home(self) -> np.ndarray:
        """A collision-free path (K, 3) from the camera back over the launch point, down to
        the landing height: back to the free point it holds (the start of the leg flown),
        vpsim's free path from there to the climb point, then straight down."""
        anchor = self._anchor()
        landing = np.array([self.launch[0], self.launch[1], LANDING_HEIGHT_M])
        if len(anchor) == 1:  # on the ground or low over the launch point
            return np.array([anchor[0], landing])
        middle = self.obstacle.free_path(anchor[-1], self.climb)
        if middle is None:
            log.warning("no free path back to the launch point: flying straight")
            middle = np.array([anchor[-1], self.climb])
        return np.vstack([anchor[:1], middle, landing[None]])

    def finish(self, captures: list[dict], missed: list[dict], skipped: list[dict],
               views: list[PlannedView], flight_wall_s: float) -> FlightOutcome:
        """Write telemetry.csv, route.json (the legs flown) and route.png; the flight's
        outcome for the captures.json record (``views``: the mission's captures)."""
        session = self.session
        session.write_telemetry()
        legs = self.legs or [np.array([self.launch, self.launch])]
        captured = {c["viewpoint_id"] for c in captures}
        sim_time = session.time_s
        route = Route(takeoff=self.launch,
                      order=np.array([k for k, v in enumerate(views) if v.id in captured],
                                     dtype=np.int64),
                      legs=legs, length_m=float(sum(polyline_length(leg) for leg in legs)),
                      est_time_s=float(sim_time), straight=[len(leg) <= 2 for leg in legs],
                      cruise_speed_mps=session.settings.cruise_speed_mps, stop_time_s=0.0)
        artifacts.write_json(session.out_dir / "route.json", route.to_json())
        route_figure(route, self.plan.scene.target,
                     np.array([v.position for v in views]).reshape(-1, 3),
                     np.array([v.direction for v in views]).reshape(-1, 3),
                     session.out_dir / "route.png")
        return FlightOutcome(captures, missed, skipped, route, len(views), sim_time,
                             flight_wall_s)

    def close(self) -> None:
        self.session.close()


# -- the vehicle --------------------------------------------------------------------------------

@dataclass(frozen=True)
class LinkLoss:
    """The data-link-loss failsafe (PX4's COM_DL_LOSS_T and NAV_DLL_ACT): after
    ``timeout_s`` seconds of wall-clock time without a HEARTBEAT from the ground station that
    commands the flight, ``action``: "rtl" (return to launch and land), "land" (land straight
    below) or "continue" (fly on)."""

    timeout_s: float = LINK_LOSS_TIMEOUT_S
    action: str = "rtl"

    def validate(self) -> LinkLoss:
        """This failsafe, or InputError naming the bad value."""
        t = self.timeout_s
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not (
                math.isfinite(t) and t > 0):
            raise InputError(f"link-loss timeout must be a positive number of seconds, not "
                             f"{t!r}")
        if self.action not in LINK_LOSS_ACTIONS:
            raise InputError(f"link-loss action must be one of {', '.join(LINK_LOSS_ACTIONS)}, "
                             f"not {self.action!r}")
        return self

    def to_json(self) -> dict:
        return {"timeout_s": float(self.timeout_s), "action": self.action, "clock": "wall"}


@dataclass
class _Upload:
    partner: tuple[int, int]
    count: int
    items: list[StoredItem]
    deadline: float
    retries: int = 0


class SitlVehicle:
    """The simulated vehicle: a MAVLink link, a mission store and a :class:`SitlFlight`.

    Construct it (binds the link first, so a port in use fails fast), then :meth:`serve`
    until a mission has been flown and the flight folder written; :meth:`stop` from another
    thread ends serving early; :meth:`close` releases the socket and the simulation."""

    def __init__(self, target: str | Path, out_dir: str | Path, listen: str = DEFAULT_LISTEN,
                 home: Home | str | None = None, realtime: bool = False,
                 signing_key: bytes | None = None, settings: FlySettings | None = None,
                 params: QuadParams | None = None, item_timeout_s: float = ITEM_TIMEOUT_S,
                 item_retries: int = ITEM_RETRIES, link_loss: LinkLoss | None = None) -> None:
        self.home = _home(home)
        settings = settings or FlySettings()
        settings.validate()
        self.link_loss = (link_loss or LinkLoss()).validate()
        if signing_key is not None and len(signing_key) != 32:
            raise InputError(f"a signing key has 32 bytes, not {len(signing_key)}")
        plan_path = resolve_target(target)
        self.settings = settings
        self.params = params or QuadParams()
        self.realtime = bool(realtime)
        self.item_timeout_s = float(item_timeout_s)
        self.item_retries = int(item_retries)
        self.signing = signing_key is not None
        self.flight: SitlFlight | None = None
        self.link = MavlinkLink(listen)
        try:  # whatever fails from here on, the socket and the simulation are released
            self._start(plan_path, Path(out_dir), signing_key)
        except BaseException:
            self.close()
            raise

    def _start(self, plan_path: Path, out_dir: Path, signing_key: bytes | None) -> None:
        """The rest of the constructor, once the link is bound: the plan, the flight folder,
        the MAVLink endpoints, the simulation (:class:`SitlFlight`) and the vehicle state."""
        self.plan = load_plan(plan_path, self.settings.image_scale)
        self.out_dir = out_dir
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.mav = _MAVLink(self.link, SYSTEM_ID, AUTOPILOT)
        self.camera_mav = _MAVLink(self.link, SYSTEM_ID, CAMERA)
        self.mav.robust_parsing = True
        if signing_key is not None:
            _setup_signing(self.mav, bytes(signing_key), 1)
            _setup_signing(self.camera_mav, bytes(signing_key), 1)
        try:
            self.flight = SitlFlight(self.plan, self.out_dir, self.settings, self.params,
                                     self._on_step)
        except ValueError as exc:  # no free launch point beside the target
            raise InputError(f"no launch point: {exc}", self.plan.path) from exc
        reach = float(np.linalg.norm(self.flight.launch[:2]))
        if reach > MAX_RANGE_M:
            raise InputError(f"the launch point is {reach:.0f} m from the world origin (home): "
                             f"every mission would be refused (farther than {MAX_RANGE_M:g} m "
                             f"from home); plan the scene centred, without keep_position",
                             self.plan.path)
        self.stats: Counter = Counter()  # what was dropped or went wrong, by kind
        self.datagrams = 0
        self.received: Counter = Counter()
        self.sent: Counter = Counter()
        self.items: list[StoredItem] = []
        self._replayed: tuple[list[Step], list[str]] = ([], [])
        self.current_seq = 0
        self.mission_state = mavlink.MISSION_STATE_NO_MISSION
        self._upload: _Upload | None = None
        self.armed = False
        self.in_air = False
        self.mode = STANDBY
        self.captures_path: Path | None = None
        self._flown: dict | None = None
        self.done_at: float | None = None
        self._pending: tuple | None = None
        self._interrupt = False
        self._interruptible = False
        self._jump: int | None = None
        self._stop_requested = False
        self._deadline: float | None = None
        # the data link: the last HEARTBEAT (perf_counter s) of the latest ground stations,
        # the one whose command the flight follows, and this flight's link events
        self._heartbeats: dict[tuple[int, int], float] = {}
        self._commander: tuple[int, int] | None = None  # of the command being handled
        self._controller: tuple[int, int] | None = None
        self._link_lost = False
        self._lost_since = 0.0
        self._link_events: list[dict] = []
        self._cut_short = ""  # why the mission ended early, for the captures not flown
        self._stepping = False
        self._pace = False
        self._pace_wall0 = self._pace_sim0 = 0.0
        self._idle_s = 0.0
        self._last_wall = time.perf_counter()
        self._boot_epoch = time.time()
        self._intervals = {k: 1.0 / v for k, v in DEFAULT_STREAMS_HZ.items()}
        self._next_due = dict.fromkeys(self._intervals, 0.0)
        self._handlers: dict[str, Callable] = {
            "HEARTBEAT": self._on_heartbeat,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "MISSION_COUNT": self._on_mission_count,
            "MISSION_ITEM_INT": self._on_mission_item,
            "MISSION_ITEM": self._on_mission_item,
            "MISSION_REQUEST_LIST": self._on_request_list,
            "MISSION_REQUEST_INT": self._on_mission_request,
            "MISSION_REQUEST": self._on_mission_request,
            "MISSION_ACK": self._on_mission_ack,
            "MISSION_CLEAR_ALL": self._on_clear_all,
            "MISSION_SET_CURRENT": self._on_set_current,
            "PARAM_REQUEST_LIST": self._on_param_list,
            "PARAM_REQUEST_READ": self._on_param_read,
            "PARAM_SET": self._on_param_set,
            "TIMESYNC": self._on_timesync,
        }
        self._commands: dict[int, Callable] = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_MISSION_START: self._cmd_mission_start,
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
            mavlink.MAV_CMD_NAV_LAND: self._cmd_rtl,
            mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: self._cmd_set_current,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_GET_HOME_POSITION: lambda p: (ACCEPTED, self._send_home),
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
                lambda p: (ACCEPTED, self._send_autopilot_version),
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_interval,
        }
        launch = enu_to_geodetic(self.flight.launch, self.home)
        log.info("sitl vehicle on %s (MAVLink 2, system %d, autopilot component %d, camera "
                 "component %d%s); home %s; launch point (%.2f, %.2f) m = %.7f, %.7f; images "
                 "%dx%d; %s", self.link.listen, SYSTEM_ID, AUTOPILOT, CAMERA,
                 ", signing required" if self.signing else "", self.home.text(),
                 *self.flight.launch[:2], launch[0], launch[1], self.plan.intrinsics.width,
                 self.plan.intrinsics.height,
                 "real time" if self.realtime else "as fast as it can")

    # -- serving ---------------------------------------------------------------------------

    @property
    def port(self) -> int:
        """The local UDP port."""
        return self.link.port

    @property
    def clock_s(self) -> float:
        """Time since boot (s): simulated while the simulation steps, wall time otherwise."""
        return self._idle_s + self.flight.session.time_s

    def stop(self) -> None:
        """Ask :meth:`serve` to end (thread-safe: a flag; a flight returns to launch first)."""
        self._stop_requested = True

    def serve(self, timeout_s: float | None = None, linger_s: float = 3.0) -> Path | None:
        """Serve MAVLink until a mission has been flown, landed and written (then ``linger_s``
        more seconds, for the ground station to see the vehicle landed), ``timeout_s`` wall
        seconds have passed (a flight then returns to launch and is written) or :meth:`stop`
        is called. Returns captures.json's path, or None when no mission was flown."""
        start = time.perf_counter()
        self._deadline = None if timeout_s is None else start + float(timeout_s)
        self._last_wall = time.perf_counter()
        while True:
            if self._pending is not None and not self._stepping:
                action, self._pending = self._pending, None
                if self.armed:  # (a disarm may have come right after the command)
                    self._fly(action)
            now = time.perf_counter()
            if self.done_at is not None and now >= self.done_at + linger_s:
                break
            if self._stop_requested or (self._deadline is not None and now >= self._deadline):
                break
            wait = 0.05 if self._deadline is None else min(0.05, self._deadline - now)
            self._service(wait)
        self._log_counts()
        return self.captures_path

    def close(self) -> None:
        """Release the socket and the simulation (idempotent; also of a vehicle whose
        constructor failed half-way)."""
        self.link.close()
        if self.flight is not None:
            self.flight.close()

    def __enter__(self) -> SitlVehicle:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _log_counts(self) -> None:
        log.info("sitl: received %d messages (%s); sent %d; dropped: %s",
                 sum(self.received.values()),
                 ", ".join(f"{k} {v}" for k, v in self.received.most_common(8)),
                 sum(self.sent.values()),
                 ", ".join(f"{k} {v}" for k, v in sorted(self.stats.items())) or "none")

    def _service(self, block_s: float = 0.0) -> None:
        """Receive and handle what came, run the mission-protocol timeouts, send the streams
        that are due; wait up to ``block_s`` for a datagram first."""
        if block_s > 0:
            self.link.wait(block_s)
        datagrams = self.link.receive()
        for data, addr in datagrams:
            for msg in self._parse(data, addr):
                self._handle(msg)
        now = time.perf_counter()
        if not self._stepping:
            self._idle_s += now - self._last_wall
        self._last_wall = now
        if self._upload is not None and now >= self._upload.deadline:
            self._upload_timeout()
        if len(datagrams) < MAX_DATAGRAMS_PER_POLL:  # (else a heartbeat may wait unread)
            self._check_link(now)
        self._send_streams()

    def _parse(self, data: bytes, addr: tuple) -> list:
        """The well-formed messages of one datagram (counting everything dropped)."""
        self.datagrams += 1
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises on some garbage
            log.debug("unparsable datagram from %s: %s", addr, exc)
            self.stats["parse_errors"] += 1
            msgs = []
        if self.mav.buf_len() > 0:  # a truncated packet: drop it with the datagram
            self.stats["truncated"] += 1
            self.mav.buf = bytearray()
            self.mav.buf_index = 0
            self.mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        good = []
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                reason = str(getattr(msg, "reason", ""))
                key = ("bad_signature" if "signature" in reason else
                       "bad_crc" if "CRC" in reason else
                       "bad_prefix" if "prefix" in reason else "bad_data")
                self.stats[key] += 1
                if key == "bad_signature":
                    self.link.heard(addr, valid=False)
                continue
            if kind.startswith("UNKNOWN") or msg.get_msgId() < 0:
                self.stats["unknown_message"] += 1
                continue
            self.link.heard(addr)
            good.append(msg)
        return good

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        self.received[kind] += 1
        handler = self._handlers.get(kind)
        if handler is None:
            self.stats["unhandled"] += 1
            return
        try:
            handler(msg)
        except Exception:
            log.exception("error handling %s (ignored)", kind)
            self.stats["handler_errors"] += 1

    def _addressed(self, msg) -> int | None:
        """The component a message is for (AUTOPILOT for broadcasts), None if not for us."""
        system = getattr(msg, "target_system", 0)
        component = getattr(msg, "target_component", 0)
        if system not in (0, SYSTEM_ID) or component not in (0, AUTOPILOT, CAMERA):
            self.stats["other_target"] += 1
            return None
        return CAMERA if component == CAMERA else AUTOPILOT

    def _send(self, msg, component: int = AUTOPILOT) -> None:
        try:
            (self.camera_mav if component == CAMERA else self.mav).send(msg)
            self.sent[msg.get_type()] += 1
        except Exception:
            log.exception("could not send %s", msg.get_type())
            self.stats["send_errors"] += 1

    def _statustext(self, severity: int, text: str) -> None:
        log.info("statustext: %s", text)
        self._send(self.mav.statustext_encode(severity, text.encode("ascii", "replace")[:50]))

    # -- streams ---------------------------------------------------------------------------

    def _send_streams(self) -> None:
        """Send the streams that are due, on the wall clock: the ground station reads them in
        wall time, and a flight faster than real time would flood it on the simulated one."""
        now = time.perf_counter()
        for msg_id, interval in self._intervals.items():
            if interval <= 0 or now < self._next_due[msg_id]:
                continue
            due = self._next_due[msg_id] + interval
            self._next_due[msg_id] = due if due > now else now + interval
            self._send_message(msg_id)

    def _send_message(self, msg_id: int) -> bool:
        senders = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._send_heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._send_sys_status,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._send_extended_state,
            mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: self._send_mission_current,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._send_position,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._send_attitude,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._send_home,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._send_autopilot_version,
            mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION: self._send_camera_information,
        }
        sender = senders.get(msg_id)
        if sender is None:
            return False
        sender()
        return True

    def _time_boot_ms(self) -> int:
        return int(self.clock_s * 1000.0) & 0xFFFFFFFF

    def _send_heartbeat(self) -> None:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode in (TAKEOFF, MISSION, RTL, LAND):
            base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        elif self.mode == HOLD:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        status = mavlink.MAV_STATE_ACTIVE if (self.armed or self.in_air) else \
            mavlink.MAV_STATE_STANDBY
        self._send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR,
                                             mavlink.MAV_AUTOPILOT_GENERIC, base, self.mode,
                                             status))
        self._send(self.camera_mav.heartbeat_encode(
            mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
            mavlink.MAV_STATE_ACTIVE), CAMERA)

    def _send_sys_status(self) -> None:
        errors = sum(self.stats[k] for k in ("bad_crc", "bad_prefix", "bad_data", "truncated",
                                             "parse_errors", "bad_signature"))
        # health also carries GEOFENCE (no fence, so never breached): ArduPilot does the
        # same, and MAVProxy announces a "fence breach" when that bit is clear
        health = _SENSORS | mavlink.MAV_SYS_STATUS_GEOFENCE
        self._send(self.mav.sys_status_encode(_SENSORS, _SENSORS, health, 100, 16800, -1, 100,
                                              0, min(errors, 65535), 0, 0, 0, 0))

    def _send_extended_state(self) -> None:
        landed = (mavlink.MAV_LANDED_STATE_ON_GROUND if not self.in_air else
                  mavlink.MAV_LANDED_STATE_TAKEOFF if self.mode == TAKEOFF else
                  mavlink.MAV_LANDED_STATE_LANDING if self.mode == LAND else
                  mavlink.MAV_LANDED_STATE_IN_AIR)
        self._send(self.mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, landed))

    def _send_mission_current(self) -> None:
        total = len(self.items) if self.items else 0xFFFF
        state = mavlink.MISSION_STATE_NO_MISSION if not self.items else self.mission_state
        self._send(self.mav.mission_current_encode(min(self.current_seq, 0xFFFF), total, state,
                                                   1 if self.mode == MISSION else 2))

    def _geodetic(self, enu: np.ndarray) -> tuple[int, int, int, int]:
        """lat, lon (degE7), altitude AMSL and relative to home (mm) of an ENU point."""
        lat, lon, rel = enu_to_geodetic(np.asarray(enu, dtype=np.float64), self.home)
        return (int(round(lat * 1e7)), int(round(lon * 1e7)),
                int(round((rel + self.home.alt_m) * 1000.0)), int(round(rel * 1000.0)))

    def _send_position(self) -> None:
        state = self.flight.session.state()
        lat, lon, alt, rel = self._geodetic(state.position)
        v = state.velocity
        ned = _ENU_TO_NED @ state.rotation @ _FLU_TO_FRD
        heading = math.degrees(math.atan2(ned[1, 0], ned[0, 0])) % 360.0
        self._send(self.mav.global_position_int_encode(
            self._time_boot_ms(), lat, lon, alt, rel, int(round(v[1] * 100)),
            int(round(v[0] * 100)), int(round(-v[2] * 100)), int(round(heading * 100)) % 36000))

    def _send_attitude(self) -> None:
        state = self.flight.session.state()
        m = _ENU_TO_NED @ state.rotation @ _FLU_TO_FRD
        roll = math.atan2(m[2, 1], m[2, 2])
        pitch = math.asin(max(-1.0, min(1.0, -m[2, 0])))
        yaw = math.atan2(m[1, 0], m[0, 0])
        w = state.angular_velocity
        self._send(self.mav.attitude_encode(self._time_boot_ms(), roll, pitch, yaw,
                                            float(w[0]), float(-w[1]), float(-w[2])))

    def _send_home(self) -> None:
        lat, lon, alt, _ = self._geodetic(self.flight.launch)
        x, y, z = _ENU_TO_NED @ self.flight.launch
        self._send(self.mav.home_position_encode(lat, lon, alt, float(x), float(y), float(z),
                                                 [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                                 int(self.clock_s * 1e6)))

    def _send_autopilot_version(self) -> None:
        major, minor, patch = (int(p) if p.isdigit() else 0
                               for p in (__version__.split(".") + ["0", "0"])[:3])
        version = (major << 24) | (minor << 16) | (patch << 8) | 0xFF  # FIRMWARE_VERSION_TYPE
        self._send(self.mav.autopilot_version_encode(
            _CAPABILITIES, version, 0, 0, 0, bytes(8), bytes(8), bytes(8), 0, 0, 0, bytes(18)))

    def _send_camera_information(self) -> None:
        k = self.plan.intrinsics
        sensor_w = 36.0  # a 35 mm-equivalent sensor: focal length fx / W x 36 mm
        self._send(self.camera_mav.camera_information_encode(
            self._time_boot_ms(), b"vpsim".ljust(32, b"\0"), b"sim camera".ljust(32, b"\0"),
            0, float(k.fx / k.width * sensor_w), sensor_w, float(sensor_w * k.height / k.width),
            int(k.width), int(k.height), 0, mavlink.CAMERA_CAP_FLAGS_CAPTURE_IMAGE, 0, b"", 0,
            0), CAMERA)

    # -- commands --------------------------------------------------------------------------

    def _on_command_long(self, msg) -> None:
        component = self._addressed(msg)
        if component is not None:
            self._command(msg, component, msg.command,
                          (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5,
                           msg.param6, msg.param7))

    def _on_command_int(self, msg) -> None:
        component = self._addressed(msg)
        if component is not None:
            self._command(msg, component, msg.command,
                          (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x),
                           float(msg.y), msg.z))

    def _command(self, msg, component: int, command: int, params: tuple) -> None:
        self._commander = (msg.get_srcSystem(), msg.get_srcComponent())
        if component == CAMERA:
            result, after = self._camera_command(command, params)
        else:
            handler = self._commands.get(command)
            result, after = handler(params) if handler is not None else (UNSUPPORTED, None)
        if result != ACCEPTED:
            log.info("command %d (%s) -> %s", command, command_name(command),
                     "denied" if result == DENIED else "unsupported")
        mav = self.camera_mav if component == CAMERA else self.mav
        self._send(mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                          msg.get_srcComponent()), component)
        if after is not None:
            after()

    def _camera_command(self, command: int, params: tuple) -> tuple[int, Callable | None]:
        info = mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION
        if command == mavlink.MAV_CMD_REQUEST_CAMERA_INFORMATION or (
                command == mavlink.MAV_CMD_REQUEST_MESSAGE and _message_id(params[0]) == info):
            return ACCEPTED, self._send_camera_information
        if command in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_IMAGE_START_CAPTURE):
            return DENIED, None  # images come from the mission's capture items
        return UNSUPPORTED, None

    def _request(self, action: tuple, interrupt: bool) -> None:
        """Queue a commanded flight action; the commanding ground station controls it."""
        self._controller = self._commander
        self._pending = action
        if interrupt and self._stepping:
            self._interrupt = True

    def _cmd_arm(self, params: tuple) -> tuple[int, Callable | None]:
        if params[0] >= 0.5:
            if not self.armed:
                self.armed = True
                self._statustext(mavlink.MAV_SEVERITY_INFO, "armed")
            return ACCEPTED, None
        if self.in_air:
            return DENIED, None
        if self.armed:
            self.armed = False
            self._statustext(mavlink.MAV_SEVERITY_INFO, "disarmed")
        return ACCEPTED, None

    def _cmd_takeoff(self, params: tuple) -> tuple[int, Callable | None]:
        if not self.armed or self.in_air or self._stepping or self._pending is not None:
            return DENIED, None
        altitude = float(params[6])
        if not math.isfinite(altitude) or altitude <= 0:
            altitude = 0.0
        elif self.home.alt_m > 0 and altitude > self.home.alt_m:
            altitude -= self.home.alt_m  # AMSL (PX4's reading) -> above the launch point
        self._request(("takeoff", min(altitude, MAX_TAKEOFF_M)), False)
        return ACCEPTED, None

    def _cmd_mission_start(self, params: tuple) -> tuple[int, Callable | None]:
        if self.mode == MISSION:
            return ACCEPTED, None
        if self.mode in (RTL, LAND):
            return DENIED, None
        if self.captures_path is not None:
            self._statustext(mavlink.MAV_SEVERITY_WARNING,
                             "flight recorded: restart vpsim sitl to fly again")
            return DENIED, None
        if not self.armed:
            self._statustext(mavlink.MAV_SEVERITY_WARNING, "mission start denied: not armed")
            return DENIED, None
        if not self.items:
            self._statustext(mavlink.MAV_SEVERITY_WARNING, "mission start denied: no mission")
            return DENIED, None
        snapshot = self._checked_mission()
        first = params[0]
        start = int(first) if math.isfinite(first) and first >= 1 else self.current_seq
        self._request(("mission", start, snapshot), True)
        return ACCEPTED, None

    def _checked_mission(self) -> tuple | None:
        """(items, steps, replay notes) of the stored mission (checked by :meth:`_replay`
        when it was stored), None when there is none."""
        if not self.items:
            return None
        return (self.items, *self._replayed)

    def _replay(self, items: list[StoredItem]) -> tuple[list[Step], list[str]]:
        """The steps and replay notes of a mission; MissionRejected when it cannot be flown:
        the replay fails on an item, or gives a position that is not finite or one farther
        than ``MAX_RANGE_M`` from home. An item 0 that is ArduPilot's home is not flown."""
        replay = [s.item for s in items]
        home_item = len(replay) > 1 and self._is_home_item(replay[0])
        flown = replay[1:] if home_item else replay
        try:
            steps, notes = mission_steps(flown, self.home)
        except Exception as exc:  # a mission the replay cannot read
            seq = _first_unreadable(flown, self.home)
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

    def _is_home_item(self, item: MissionItem) -> bool:
        """Whether item 0 is ArduPilot's home: a NAV_WAYPOINT with an AMSL altitude within
        2 m of the launch point (or of home) on the ground."""
        if item.command != CMD_NAV_WAYPOINT or item.frame not in \
                AMSL_FRAMES or not all(map(math.isfinite, (item.x, item.y, item.z))):
            return False
        if abs(item.x) > 90 or abs(item.y) > 180:
            return False
        enu = geodetic_to_enu(np.array([item.x, item.y, item.z - self.home.alt_m]),
                                       self.home)
        near = min(np.linalg.norm(enu[:2] - self.flight.launch[:2]), np.linalg.norm(enu[:2]))
        return bool(near < 2.0 and abs(enu[2]) < 2.0)

    def _cmd_rtl(self, params: tuple) -> tuple[int, Callable | None]:
        if not self.in_air and not (self._stepping or self._pending) or self.mode == LAND:
            return DENIED, None
        if self.mode != RTL:
            self._request(("rtl",), True)
        return ACCEPTED, None

    def _cmd_set_current(self, params: tuple) -> tuple[int, Callable | None]:
        seq = params[0]
        if not (math.isfinite(seq) and 0 <= int(seq) < len(self.items)):
            return DENIED, None
        self._set_current(int(seq))
        return ACCEPTED, None

    def _cmd_request_message(self, params: tuple) -> tuple[int, Callable | None]:
        msg_id = _message_id(params[0])
        if msg_id == mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION:
            return ACCEPTED, self._send_camera_information
        if msg_id in DEFAULT_STREAMS_HZ or msg_id in (mavlink.MAVLINK_MSG_ID_HOME_POSITION,
                                                      mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION):
            return ACCEPTED, lambda: self._send_message(msg_id)
        return DENIED, None

    def _cmd_set_interval(self, params: tuple) -> tuple[int, Callable | None]:
        msg_id = _message_id(params[0])
        if msg_id not in DEFAULT_STREAMS_HZ or not math.isfinite(params[1]):
            return DENIED, None
        interval_us = params[1]
        if interval_us < 0:
            self._intervals[msg_id] = 0.0
        elif interval_us == 0:
            self._intervals[msg_id] = 1.0 / DEFAULT_STREAMS_HZ[msg_id]
        else:
            self._intervals[msg_id] = max(interval_us * 1e-6, 0.001)
        self._next_due[msg_id] = time.perf_counter()
        return ACCEPTED, None

    def _cmd_get_interval(self, params: tuple) -> tuple[int, Callable | None]:
        msg_id = _message_id(params[0])
        if msg_id not in DEFAULT_STREAMS_HZ:
            return DENIED, None
        interval = self._intervals[msg_id]
        interval_us = int(interval * 1e6) if interval > 0 else -1
        return ACCEPTED, lambda: self._send(self.mav.message_interval_encode(msg_id,
                                                                             interval_us))

    # -- parameters, time --------------------------------------------------------------------

    def _param_value(self, index: int) -> None:
        name = list(_PARAMS)[index]
        value, kind = _PARAMS[name]
        self._send(self.mav.param_value_encode(name.encode("ascii"), value, kind, len(_PARAMS),
                                               index))

    def _on_param_list(self, msg) -> None:
        if self._addressed(msg) == AUTOPILOT:
            for index in range(len(_PARAMS)):
                self._param_value(index)

    def _on_param_read(self, msg) -> None:
        if self._addressed(msg) != AUTOPILOT:
            return
        names = list(_PARAMS)
        name = msg.param_id if isinstance(msg.param_id, str) else ""
        if 0 <= msg.param_index < len(names):
            self._param_value(msg.param_index)
        elif name in names:
            self._param_value(names.index(name))

    def _on_param_set(self, msg) -> None:
        if self._addressed(msg) == AUTOPILOT and msg.param_id in _PARAMS:
            self._param_value(list(_PARAMS).index(msg.param_id))  # read-only: echo the value

    def _on_timesync(self, msg) -> None:
        if msg.tc1 == 0:
            self._send(self.mav.timesync_encode(time.monotonic_ns(), msg.ts1))

    # -- mission protocol ------------------------------------------------------------------

    def _mission_ack(self, msg, result: int, mission_type: int = MISSION_TYPE) -> None:
        self._send(self.mav.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                               result, mission_type))

    def _request_item(self) -> None:
        up = self._upload
        self._send(self.mav.mission_request_int_encode(up.partner[0], up.partner[1],
                                                       len(up.items), MISSION_TYPE))

    def _on_mission_count(self, msg) -> None:
        if self._addressed(msg) != AUTOPILOT:
            return
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.mission_type != MISSION_TYPE:
            self._mission_ack(msg, mavlink.MAV_MISSION_ACCEPTED if msg.count == 0
                              else mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)
            return
        if self._upload is not None and self._upload.partner != partner:
            self._mission_ack(msg, mavlink.MAV_MISSION_DENIED)  # busy with another upload
            return
        if msg.count > MAX_MISSION_ITEMS:
            self._mission_ack(msg, mavlink.MAV_MISSION_NO_SPACE)
            return
        if msg.count == 0:
            self._upload = None
            self._store([])
            self._mission_ack(msg, mavlink.MAV_MISSION_ACCEPTED)
            return
        if self._upload is not None:  # the same partner starts again (ArduPilot's way)
            log.info("mission upload restarted by %d/%d after %d of %d items", *partner,
                     len(self._upload.items), self._upload.count)
            self.stats["upload_restarts"] += 1
        log.info("mission upload: %d items from %d/%d", msg.count, *partner)
        self._upload = _Upload(partner, int(msg.count), [],
                               time.perf_counter() + self.item_timeout_s)
        self._request_item()

    def _on_mission_item(self, msg) -> None:
        if self._addressed(msg) != AUTOPILOT:
            return
        up = self._upload
        if msg.mission_type != MISSION_TYPE or up is None or \
                up.partner != (msg.get_srcSystem(), msg.get_srcComponent()):
            self.stats["unexpected_items"] += 1
            return
        if msg.seq != len(up.items):
            self.stats["out_of_order_items"] += 1
            log.debug("mission item %d while expecting %d: asking again", msg.seq,
                      len(up.items))
            self._request_item()
            return
        try:
            up.items.append(StoredItem.from_message(msg))
            up.deadline = time.perf_counter() + self.item_timeout_s
            up.retries = 0
            if len(up.items) < up.count:
                self._request_item()
                return
            self._upload = None
            replayed = self._replay(up.items)
        except MissionRejected as exc:
            self._upload = None
            log.warning("mission upload from %d/%d rejected: %s (the stored mission is kept)",
                        *up.partner, exc.text)
            self._statustext(mavlink.MAV_SEVERITY_ERROR, f"mission rejected: {exc.text}")
            self._mission_ack(msg, exc.result)
            return
        self._store(up.items, replayed)
        self._mission_ack(msg, mavlink.MAV_MISSION_ACCEPTED)

    def _upload_timeout(self) -> None:
        up = self._upload
        if up.retries >= self.item_retries:
            log.warning("mission upload abandoned: no item %d after %d requests",
                        len(up.items), up.retries + 1)
            self._send(self.mav.mission_ack_encode(up.partner[0], up.partner[1],
                                                   mavlink.MAV_MISSION_OPERATION_CANCELLED,
                                                   MISSION_TYPE))
            self._upload = None
            return
        up.retries += 1
        up.deadline = time.perf_counter() + self.item_timeout_s
        self.stats["item_rerequests"] += 1
        self._request_item()

    def _store(self, items: list[StoredItem],
               replayed: tuple[list[Step], list[str]] | None = None) -> None:
        """Store a mission (its items and :meth:`_replay`'s steps and notes); [] clears."""
        self.items = list(items)
        self._replayed = replayed or ([], [])
        self.current_seq = 0
        self.mission_state = (mavlink.MISSION_STATE_NOT_STARTED if items
                              else mavlink.MISSION_STATE_NO_MISSION)
        if items:
            steps, notes = replayed
            n = sum(s.kind == "capture" for s in steps)
            log.info("mission stored: %d items, %d captures%s", len(items), n,
                     f"; {len(notes)} items skipped by the replay" if notes else "")
        else:
            log.info("mission cleared")
        self._send_mission_current()

    def _on_request_list(self, msg) -> None:
        if self._addressed(msg) != AUTOPILOT:
            return
        count = len(self.items) if msg.mission_type == MISSION_TYPE else 0
        self._send(self.mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                                 count, msg.mission_type))

    def _on_mission_request(self, msg) -> None:
        if self._addressed(msg) != AUTOPILOT:
            return
        if msg.mission_type != MISSION_TYPE or not 0 <= msg.seq < len(self.items):
            self._mission_ack(msg, mavlink.MAV_MISSION_INVALID_SEQUENCE, msg.mission_type)
            return
        s = self.items[msg.seq]
        target = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.get_type() == "MISSION_REQUEST_INT":
            out = self.mav.mission_item_int_encode(*target, s.seq, s.frame, s.command, s.current,
                                                   s.autocontinue, *s.params, s.x, s.y, s.z,
                                                   MISSION_TYPE)
        else:
            out = self.mav.mission_item_encode(*target, s.seq, s.frame, s.command, s.current,
                                               s.autocontinue, *s.params, *s.legacy_floats(),
                                               s.z, MISSION_TYPE)
        self._send(out)

    def _on_mission_ack(self, msg) -> None:
        if self._addressed(msg) != AUTOPILOT:
            return
        up = self._upload
        if up is not None and up.partner == (msg.get_srcSystem(), msg.get_srcComponent()):
            log.info("mission upload cancelled by the ground station (ack %d)", msg.type)
            self._upload = None

    def _on_clear_all(self, msg) -> None:
        if self._addressed(msg) != AUTOPILOT:
            return
        if msg.mission_type in (MISSION_TYPE, mavlink.MAV_MISSION_TYPE_ALL):
            self._upload = None
            self._store([])
        self._mission_ack(msg, mavlink.MAV_MISSION_ACCEPTED, msg.mission_type)

    def _on_set_current(self, msg) -> None:
        if self._addressed(msg) != AUTOPILOT:
            return
        if 0 <= msg.seq < len(self.items):
            self._set_current(int(msg.seq))
        else:
            self._send_mission_current()

    def _set_current(self, seq: int) -> None:
        self.current_seq = seq
        if self.mode == MISSION:
            self._jump = seq
            self._interrupt = True
        self._send_mission_current()

    # -- flying ----------------------------------------------------------------------------

    def _on_step(self, sim_time_s: float, state: QuadState) -> bool:
        """FlightSession.on_step: serve MAVLink at every control step (paced to the wall clock when
        asked); True interrupts the leg (a command changed the plan)."""
        if self._pace:
            target = self._pace_wall0 + (sim_time_s - self._pace_sim0)
            while True:
                remaining = target - time.perf_counter()
                if remaining <= 0.0005:
                    break
                self._service(min(remaining, 0.05))
            if remaining < -1.0:  # fell behind: do not race to catch up
                self._set_pace(True)
        else:
            self._service(0.0)
        if self._deadline is not None and time.perf_counter() >= self._deadline or \
                self._stop_requested:
            if self._pending is None and self.mode in (TAKEOFF, HOLD, MISSION):
                log.warning("sitl: time is up: returning to launch")
                self._pending = ("rtl",)
                self._interrupt = True
        return self._interrupt and self._interruptible

    # -- the data link -------------------------------------------------------------------

    def _on_heartbeat(self, msg) -> None:
        """Note the sender's HEARTBEAT (the latest ``MAX_GCS_TRACKED`` senders are kept); the
        controlling ground station's ends a link loss."""
        key = (msg.get_srcSystem(), msg.get_srcComponent())
        now = time.perf_counter()
        self._heartbeats.pop(key, None)
        self._heartbeats[key] = now
        while len(self._heartbeats) > MAX_GCS_TRACKED:
            del self._heartbeats[next(iter(self._heartbeats))]
        if self._link_lost and key == self._controller:
            self._link_lost = False
            self._link_event("regained", now - self._lost_since, None)
            self._statustext(mavlink.MAV_SEVERITY_NOTICE,
                             f"data link regained ({MODE_NAMES[self.mode]})")

    def _check_link(self, now: float) -> None:
        """The failsafe: while flying, ``link_loss.timeout_s`` wall seconds without a
        HEARTBEAT from the controlling ground station apply ``link_loss.action`` (in
        take-off, hold or mission; a return or landing goes on)."""
        if not self._stepping or self._link_lost or self._controller is None:
            return
        last = self._heartbeats.get(self._controller)
        if last is None or now - last <= self.link_loss.timeout_s:
            return
        self._link_lost = True
        self._lost_since = last
        action = self.link_loss.action if self.mode in (TAKEOFF, HOLD, MISSION) else "none"
        if action in ("rtl", "land"):
            self._pending = (action,)
            self._interrupt = True
            self._cut_short = "data link lost: " + ("return to launch" if action == "rtl"
                                                    else "landed")
        self._link_event("lost", now - last, action)
        doing = {"rtl": "returning to launch", "land": "landing",
                 "continue": f"continuing ({MODE_NAMES[self.mode]})",
                 "none": f"already in {MODE_NAMES[self.mode]}"}[action]
        log.warning("no HEARTBEAT from ground station %d/%d for %.1f s: data link lost, %s",
                    *self._controller, now - last, doing)
        self._statustext(mavlink.MAV_SEVERITY_CRITICAL, f"data link lost: {doing}")

    def _link_event(self, event: str, silent_s: float, action: str | None) -> None:
        """Record a link loss or its end for captures.json: simulated ``time_s``, the
        wall-clock seconds ``silent_s`` since the last HEARTBEAT, mode and item."""
        record = {"event": f"data link {event}", "time_s": self.flight.session.time_s,
                  "silent_s": round(silent_s, 3), "mode": MODE_NAMES[self.mode],
                  "seq": self.current_seq}
        if action is not None:
            record["action"] = action
        self._link_events.append(record)

    def _set_pace(self, on: bool) -> None:
        self._pace = on
        self._pace_wall0 = time.perf_counter()
        self._pace_sim0 = self.flight.session.time_s

    def _set_mode(self, mode: int, paced: bool, interruptible: bool) -> None:
        self.mode = mode
        self._set_pace(paced)
        self._interruptible = interruptible
        self._next_due[mavlink.MAVLINK_MSG_ID_HEARTBEAT] = time.perf_counter()  # announce it now

    def _take_interrupt(self) -> bool:
        if self._interrupt:
            self._interrupt = False
            return True
        return False

    def _fly(self, action: tuple) -> None:
        """From a take-off or mission start on the ground until landed again."""
        self._stepping = True
        self.in_air = True
        self._flown = None
        self._link_lost = False
        self._link_events = []
        self._cut_short = ""
        if self._controller not in self._heartbeats:
            log.warning("no HEARTBEAT heard from the ground station that commanded the flight "
                        "(%s): the link-loss failsafe is off for this flight",
                        self._controller)
            self._statustext(mavlink.MAV_SEVERITY_WARNING,
                             "no GCS heartbeat: link-loss failsafe off")
        wall_start = time.perf_counter()
        try:
            while action is not None:
                if action[0] == "takeoff":
                    action = self._takeoff(action[1])
                elif action[0] == "mission":
                    action = self._mission(*action[1:])
                elif action[0] == "hold":
                    action = self._hold()
                elif action[0] == "land":
                    self._land_here()
                    action = None
                else:
                    self._return_to_launch()
                    action = None
        finally:
            self._stepping = False
            self._interrupt = False
            self._set_mode(STANDBY, False, False)
            self.in_air = False
            self._pending = None
            self._last_wall = time.perf_counter()
        self.armed = False
        self._statustext(mavlink.MAV_SEVERITY_INFO, "landed and disarmed")
        if self._flown is not None:
            self._write_flight(time.perf_counter() - wall_start)

    def _takeoff(self, altitude: float) -> tuple:
        self._set_mode(TAKEOFF, self.realtime, True)
        here = self.flight.camera_position()
        top = np.array([here[0], here[1], max(altitude, self.flight.climb[2])])
        self._statustext(mavlink.MAV_SEVERITY_INFO, f"taking off to {top[2]:.1f} m")
        self.flight.fly_path(np.array([here, top]), None, True, self.settings.capture_timeout_s)
        if self._take_interrupt() and self._pending is not None:
            action, self._pending = self._pending, None
            return action
        return ("hold",)

    def _hold(self) -> tuple:
        self._set_mode(HOLD, True, True)
        start = self.flight.session.time_s
        while True:
            if self._pending is not None:
                action, self._pending = self._pending, None
                self._interrupt = False
                return action
            if self.flight.session.time_s - start > HOLD_TIMEOUT_S:
                self._statustext(mavlink.MAV_SEVERITY_WARNING, "hold timed out: returning")
                return ("rtl",)
            self.flight.hover()

    def _return_to_launch(self) -> None:
        self._set_mode(RTL, self.realtime, False)
        self._statustext(mavlink.MAV_SEVERITY_INFO, "returning to launch")
        self._fly_and_check(self.flight.path_home(), None, False, None)

    def _land_here(self) -> None:
        """Land straight below the camera (the link-loss failsafe's "land")."""
        self._set_mode(LAND, self.realtime, False)
        here = self.flight.camera_position()
        self._fly_and_check(np.array([here, [here[0], here[1], LANDING_HEIGHT_M]]), None,
                            False, None, "landing leg")

    def _fly_and_check(self, path: np.ndarray, look: np.ndarray | None, hold: bool,
                       seq: int | None, what: str | None = None) -> bool:
        """Fly a leg (``what``, for the warnings: by default the leg to item ``seq``, or the
        return leg), after checking it against the obstacle map (warnings recorded)."""
        clearance = self.flight.clearance(path)
        if clearance < self.flight.margin:
            what = what or (f"leg to item {seq}" if seq is not None else "return leg")
            text = (f"{what} passes through the target" if clearance <= 0 else
                    f"{what} passes {clearance:.2f} m from the target (safety margin "
                    f"{self.flight.margin:.2f} m)")
            log.warning(text)
            self._statustext(mavlink.MAV_SEVERITY_WARNING, text)
            if self._flown is not None:
                self._flown["warnings"].append({"seq": seq, "clearance_m": clearance,
                                                "text": text})
        return self.flight.fly_path(path, look, hold, self.settings.capture_timeout_s)

    def _mission(self, start_seq: int, snapshot: tuple | None = None) -> tuple | None:
        """Fly the mission (``snapshot``: items, steps, notes of :meth:`_checked_mission`;
        None: the one being flown) from item ``start_seq``; the next action (a return to
        launch at its end, or what a command asked for), None once landed."""
        if self._flown is None or snapshot is not None:
            items, steps, notes = snapshot
            views = [PlannedView(s.seq, s.position, s.direction) for s in steps
                     if s.kind == "capture"]
            self.flight.cover(np.array([s.position for s in steps
                                        if s.kind != "speed"]).reshape(-1, 3))
            self._flown = {"items": items, "steps": steps, "notes": notes, "views": views,
                           "captures": {}, "missed": [], "warnings": [],
                           "start_seq": start_seq, "order": []}
            self._statustext(mavlink.MAV_SEVERITY_INFO,
                             f"mission: {len(items)} items, {len(views)} captures")
        flown = self._flown
        steps = flown["steps"]
        self._set_mode(MISSION, self.realtime, True)
        self.mission_state = mavlink.MISSION_STATE_ACTIVE
        index = next((k for k, s in enumerate(steps) if s.seq >= start_seq), len(steps))
        while index < len(steps):
            step = steps[index]
            index += 1
            if step.seq != self.current_seq:
                self.current_seq = step.seq
                self._send_mission_current()
            if step.kind == "speed":
                self.flight.session.set_cruise_speed(step.value)
                continue
            if step.kind == "rtl":
                self._reached(step.seq)
                return ("rtl",)
            if step.kind == "land":
                here = self.flight.camera_position()
                ground = np.array([step.position[0], step.position[1], LANDING_HEIGHT_M])
                self._fly_and_check(np.array([here, [*ground[:2], here[2]], ground]), None,
                                    False, step.seq)
                if self._take_interrupt():
                    return self._after_interrupt(steps, index)
                self._reached(step.seq)
                self.mission_state = mavlink.MISSION_STATE_COMPLETE
                self._statustext(mavlink.MAV_SEVERITY_INFO, "mission complete: landed")
                return None
            here = self.flight.camera_position()
            if step.kind == "takeoff":
                if here[2] >= step.position[2] - 0.05:
                    self._reached(step.seq)  # already up there
                    continue
                target = np.array([here[0], here[1], max(step.position[2], LANDING_HEIGHT_M)])
                path = np.array([here, target])
                hold = False
            else:
                target = step.position
                path = self._path_from_stop(here, target)
                hold = step.kind == "capture" or step.value > 0 or self._next_is_capture(
                    steps, index, target)
            if step.kind == "capture" and self.flight.stop is not None and \
                    np.linalg.norm(self.flight.stop - target) < 1e-6 and \
                    self.flight.settled_at(target, step.direction):
                ok = True  # already settled there, looking that way
            else:
                ok = self._fly_and_check(path, step.direction, hold, step.seq)
                if self._take_interrupt():
                    return self._after_interrupt(steps, index)
            if step.kind == "capture":
                self._capture(step, ok, flown)
                continue
            if step.value > 0:
                end = self.flight.session.time_s + step.value
                while self.flight.session.time_s < end:
                    self.flight.hover()
                    if self._take_interrupt():
                        return self._after_interrupt(steps, index)
            self._reached(step.seq)
        self.mission_state = mavlink.MISSION_STATE_COMPLETE
        self._statustext(mavlink.MAV_SEVERITY_INFO, "mission complete")
        return ("rtl",)

    def _after_interrupt(self, steps: list[Step], index: int) -> tuple | None:
        """What to do after a command interrupted the mission: a jump, or the pending one."""
        if self._jump is not None:
            seq, self._jump = self._jump, None
            log.info("mission: jumping to item %d", seq)
            return ("mission", seq)
        action, self._pending = self._pending, None
        if action is not None and action[0] == "mission":  # already flying it
            return ("mission", steps[index - 1].seq)
        return action or ("rtl",)

    def _next_is_capture(self, steps: list[Step], index: int, target: np.ndarray) -> bool:
        for step in steps[index:]:
            if step.kind == "speed":
                continue
            return step.kind == "capture" and np.linalg.norm(step.position - target) < 1e-6
        return False

    def _path_from_stop(self, here: np.ndarray, target: np.ndarray) -> np.ndarray:
        """The mission's straight segment to ``target`` from where the camera holds (from the
        ground: straight up to the target's height first, as after a take-off)."""
        if self.flight.stop is None:
            top = np.array([here[0], here[1], max(target[2], self.flight.climb[2])])
            return np.array([here, top, target])
        return np.array([here, target])

    def _reached(self, seq: int) -> None:
        self._send(self.mav.mission_item_reached_encode(seq))

    def _capture(self, step: Step, ok: bool, flown: dict) -> None:
        view = PlannedView(step.seq, step.position, step.direction)
        if not ok:
            reason = f"did not settle within {self.settings.capture_timeout_s} s"
            log.warning("capture item %d missed: %s", step.seq, reason)
            flown["missed"].append({"viewpoint_id": step.seq, "reason": reason})
            self._statustext(mavlink.MAV_SEVERITY_WARNING, f"capture {step.seq} missed")
            return
        record = self.flight.session.capture(view)
        flown["captures"][step.seq] = record
        flown["order"].append(step.seq)
        index = len(flown["order"]) - 1
        tel = record["telemetry"]
        rotation = np.asarray(tel["cam_from_world"]["R"], dtype=np.float64)
        lat, lon, alt, rel = self._geodetic(tel["position"])
        # camera attitude: x along the optical axis, y right, z down, in NED
        frd = _ENU_TO_NED @ rotation.T[:, [2, 0, 1]]
        url = str((self.out_dir / record["image"]).resolve())
        if len(url) > 204:
            url = record["image"]
        self._send(self.camera_mav.camera_image_captured_encode(
            self._time_boot_ms(), int((self._boot_epoch + self.clock_s) * 1e6), 0, lat, lon,
            alt, rel, _quaternion(frd), index, 1, url.encode("utf-8")), CAMERA)
        self._reached(step.seq)
        log.info("captured item %d (%d of %d): %s", step.seq, index + 1, len(flown["views"]),
                 record["image"])

    def _write_flight(self, flight_wall_s: float) -> None:
        flown = self._flown
        views = flown["views"]
        captures = [flown["captures"][seq] for seq in flown["order"]]
        done = set(flown["captures"]) | {m["viewpoint_id"] for m in flown["missed"]}
        skipped, missed = [], list(flown["missed"])
        for view in views:
            if view.id in done:
                continue
            if view.id < flown["start_seq"]:
                skipped.append({"viewpoint_id": view.id,
                                "reason": f"before the start item {flown['start_seq']}"})
            else:
                why = f" ({self._cut_short})" if self._cut_short else ""
                missed.append({"viewpoint_id": view.id,
                               "reason": f"not flown: the mission was cut short{why}"})
        # duplicates (a jump back) keep the last capture of an item
        seen: dict[int, dict] = {}
        for record in captures:
            seen[record["viewpoint_id"]] = record
        captures = list(seen.values())
        self.flight.session.set_cruise_speed(self.settings.cruise_speed_mps)
        outcome = self.flight.finish(captures, missed, skipped, views, flight_wall_s)
        items = flown["items"]
        mission_file = write_qgc_plan(self.out_dir / "mission.plan",
                                               [s.item for s in items], self.home)
        sitl = {
            "listen": self.link.listen,
            "home": [self.home.lat_deg, self.home.lon_deg, self.home.alt_m],
            "launch": self.flight.launch,
            "realtime": self.realtime,
            "signing": self.signing,
            "n_items": len(items),
            "start_seq": flown["start_seq"],
            "replay_notes": flown["notes"],
            "leg_warnings": flown["warnings"],
            "messages_received": dict(self.received),
            "messages_sent": dict(self.sent),
            "datagrams_received": self.datagrams,
            "dropped": dict(self.stats),
            "link_loss": self.link_loss.to_json(),
            "failsafe": list(self._link_events),
        }
        input_hash = artifacts.settings_hash(
            self.plan.path, [dataclasses.astuple(s.item) for s in items],
            [self.home.lat_deg, self.home.lon_deg, self.home.alt_m],
            dataclasses.asdict(self.settings), dataclasses.asdict(self.params),
            SITL_ALGORITHM_VERSION)
        wall = max(flight_wall_s, 1e-9)
        record = self.flight.session.captures_record(
            outcome, input_hash, wall, {"mission": mission_file.name, "sitl": sitl})
        path = artifacts.write_json(self.out_dir / "captures.json", record)
        s = record["summary"]
        log.info("flight: %d of %d captures (%d missed, %d skipped); %.0f s simulated in "
                 "%.1f s", s["n_captured"], s["n_planned"], s["n_missed"], s["n_skipped"],
                 s["sim_time_s"], wall)
        log.info("wrote %s", path)
        self.captures_path = path
        self.done_at = time.perf_counter()


def _message_id(param: float) -> int:
    """The message id a command parameter names (-1 when it is not a finite number)."""
    return int(param) if math.isfinite(param) else -1


def _quaternion(m: np.ndarray) -> list[float]:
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


def run_sitl(target: str | Path, out_dir: str | Path, listen: str = DEFAULT_LISTEN,
             home: Home | str | None = None, realtime: bool = False,
             signing_key: bytes | None = None, timeout_s: float | None = None,
             settings: FlySettings | None = None, linger_s: float = 3.0,
             link_loss: LinkLoss | None = None) -> Path:
    """Run the simulated vehicle for TARGET (a plan.json or a folder holding one) on
    ``listen`` until a mission has been flown; return the flight's captures.json path.

    ``home``: the WGS84 point of the world origin ("LAT,LON,ALT" or a Home; default
    ``DEFAULT_HOME``); ``realtime``: pace the flight to the wall clock; ``signing_key``: 32
    bytes (see :func:`read_signing_key`) to require MAVLink 2 signing; ``timeout_s``: give up
    after this many wall seconds (a flight in progress returns to launch and is written;
    with no flight, TimeoutError); ``link_loss``: the data-link-loss failsafe (default: return
    to launch after 5 s). Bad input (a port in use, a bad plan) raises InputError."""
    with SitlVehicle(target, out_dir, listen, home, realtime, signing_key, settings,
                     link_loss=link_loss) as vehicle:
        path = vehicle.serve(timeout_s, linger_s)
    if path is None:
        raise TimeoutError(f"no mission was flown within {timeout_s:g} s" if timeout_s
                           else "stopped before a mission was flown")
    return path
