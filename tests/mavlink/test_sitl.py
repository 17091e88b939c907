"""`vpsim sitl`: a pymavlink ground station over loopback uploads a mission exported from a
plan, downloads it back, arms, starts it and receives a CAMERA_IMAGE_CAPTURED per capture;
the flight folder is a `vpsim fly` flight folder. Malformed, truncated, mis-addressed and
out-of-order traffic does not hurt the vehicle; signing is enforced; a port in use is bad
input. The vehicle runs in a background thread; every wait is bounded."""

import dataclasses
import json
import logging
import math
import os
import socket
import threading
import time
from collections import Counter

import numpy as np
import pytest

from vpsim.core.errors import InputError
from vpsim.core.settings import FlySettings
from vpsim.mavlink import constants as sc
from vpsim.mavlink import sitl
from vpsim.mavlink.export import plan_to_mission
from vpsim.mavlink.geodesy import Home, enu_to_geodetic
from vpsim.mavlink.items import MissionItem, item_from_message, item_to_wire
from vpsim.mavlink.replay import items_to_captures
from vpsim.mavlink.sitl import failsafe as sitl_failsafe
from vpsim.mavlink.sitl import link as sitl_link
from vpsim.mavlink.sitl import vehicle as sitl_vehicle
from vpsim.mavlink.sitl.vehicle import SitlOptions

os.environ.setdefault("MAVLINK20", "1")  # the ground station speaks MAVLink 2 (mavutil below)
from pymavlink import mavutil  # noqa: E402  # isort: skip

HOME = Home(47.397742, 8.545594, 488.0)
FAST = FlySettings(image_scale=0.1, wind_mps=0.0, gust_mps=0.0)
log = logging.getLogger(__name__)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Gcs:
    """A pymavlink ground station (system 255) talking to the vehicle's udpin port; while it
    waits it sends a HEARTBEAT every ``beat_s`` seconds, as a ground station does (None:
    silent)."""

    def __init__(self, port: int, key: bytes | None = None, link_id: int = 1,
                 component: int = 190, beat_s: float | None = 1.0) -> None:
        if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # mavutil came first, as MAVLink 1
            os.environ["MAVLINK20"] = "1"
            mavutil.set_dialect(mavutil.current_dialect)
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255,
                                               source_component=component)
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True, link_id=link_id)
        self.counts: Counter = Counter()
        self.texts: list[str] = []  # every STATUSTEXT received
        self.beat_s = beat_s
        self._last_beat = -math.inf

    @property
    def mav(self):
        return self.conn.mav

    def addressed(self, msg) -> bool:
        """Whether ``msg`` is for this ground station (the vehicle sends to every peer)."""
        return msg.target_component in (0, self.mav.srcComponent)

    def hello(self) -> None:
        self.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS,
                                mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        self._last_beat = time.monotonic()

    def wait(self, types, timeout: float = 5.0, cond=lambda m: True):
        """The first message of one of ``types`` meeting ``cond`` within ``timeout``, else
        None; every message received is counted."""
        types = {types} if isinstance(types, str) else set(types)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.beat_s is not None and time.monotonic() - self._last_beat >= self.beat_s:
                self.hello()
            msg = self.conn.recv_msg()
            if msg is None:
                self.conn.select(0.02)
                continue
            kind = msg.get_type()
            self.counts[kind] += 1
            if kind == "STATUSTEXT":
                self.texts.append(msg.text)
            if kind in types and msg.get_srcSystem() == 1 and cond(msg):
                return msg
        return None

    def wait_mode(self, mode: int, timeout: float) -> bool:
        """Whether the autopilot's HEARTBEAT reports custom mode ``mode`` within ``timeout``."""
        return self.wait("HEARTBEAT", timeout, lambda m: m.get_srcComponent() == 1 and
                         m.custom_mode == mode) is not None

    def command(self, command: int, *params: float, component: int = 1, timeout=3.0):
        params = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(1, component, command, 0, *params)
        return self.wait("COMMAND_ACK", timeout, lambda m: m.command == command)

    def close(self) -> None:
        self.conn.close()


class Running:
    """A vehicle serving in a background thread."""

    def __init__(self, vehicle: sitl_vehicle.SitlVehicle, timeout_s: float, linger_s: float = 0.5):
        self.vehicle = vehicle
        self.result: list = []
        self.error: list = []

        def serve():
            try:
                self.result.append(vehicle.serve(timeout_s, linger_s))
            except BaseException as exc:  # pragma: no cover - reported by the test
                self.error.append(exc)

        self.thread = threading.Thread(target=serve, daemon=True)
        self.thread.start()

    def finish(self, timeout: float = 30.0):
        self.vehicle.stop()
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "the vehicle did not stop"
        self.vehicle.close()
        assert not self.error, self.error
        return self.result[0] if self.result else None


def vehicle_for(plan_dir, out, port, **kwargs) -> sitl_vehicle.SitlVehicle:
    kwargs.setdefault("settings", FAST)
    return sitl_vehicle.SitlVehicle(plan_dir, out, SitlOptions(
        listen=f"udpin:127.0.0.1:{port}", home=HOME, **kwargs))


def connect(gcs: Gcs) -> None:
    for _ in range(20):
        gcs.hello()
        if gcs.wait("HEARTBEAT", 0.5, lambda m: m.get_srcComponent() == 1):
            return
    raise AssertionError("no heartbeat from the vehicle")


def upload(gcs: Gcs, items, out_of_order: bool = False, ignore_seq: int | None = None,
           legacy: bool = False) -> int:
    """Upload ``items``; with ``out_of_order`` answer the first request with a later item,
    with ``ignore_seq`` leave the first request for that item unanswered. The ACK type."""
    gcs.mav.mission_count_send(1, 1, len(items), 0)
    ignored = False
    for _ in range(4 * len(items) + 10):
        msg = gcs.wait(("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"), 5.0,
                       gcs.addressed)
        assert msg is not None, "the vehicle stopped asking for items"
        if msg.get_type() == "MISSION_ACK":
            return msg.type
        seq = msg.seq
        if out_of_order and seq == 0:
            out_of_order = False
            seq = min(2, len(items) - 1)  # the wrong one: it must ask for 0 again
        if seq == ignore_seq and not ignored:
            ignored = True
            continue
        wire = item_to_wire(items[seq])
        if legacy:
            item = items[seq]
            gcs.mav.mission_item_send(1, 1, seq, item.frame, item.command, item.current,
                                      item.autocontinue, item.param1, item.param2, item.param3,
                                      item.param4, item.x, item.y, item.z, 0)
        else:
            gcs.mav.mission_item_int_send(1, 1, *[wire[k] for k in (
                "seq", "frame", "command", "current", "autocontinue", "param1", "param2",
                "param3", "param4", "x", "y", "z", "mission_type")])
    raise AssertionError("upload did not end")


def download(gcs: Gcs, legacy: bool = False) -> list:
    gcs.mav.mission_request_list_send(1, 1, 0)
    count = gcs.wait("MISSION_COUNT", 3.0)
    assert count is not None
    out = []
    kind = "MISSION_ITEM" if legacy else "MISSION_ITEM_INT"
    for seq in range(count.count):
        for _ in range(3):
            if legacy:
                gcs.mav.mission_request_send(1, 1, seq, 0)
            else:
                gcs.mav.mission_request_int_send(1, 1, seq, 0)
            msg = gcs.wait(kind, 2.0, lambda m, s=seq: m.seq == s)
            if msg is not None:
                out.append(msg)
                break
        else:
            raise AssertionError(f"item {seq} not sent")
    gcs.mav.mission_ack_send(1, 1, 0, 0)
    return out


def same_wire(msg, item) -> bool:
    wire = item_to_wire(item)
    for key, value in wire.items():
        got = getattr(msg, key)
        if isinstance(value, float):
            f32 = float(np.float32(value))
            if not (got == f32 or (math.isnan(got) and math.isnan(f32))):
                return False
        elif got != value:
            return False
    return True


def test_mission_upload_fly_capture_download(tmp_path, box_plan):
    from vpsim.recon.flight import load_flight

    items = plan_to_mission(box_plan, HOME).items
    shots, _ = items_to_captures(items, HOME)
    port = free_port()
    start = time.perf_counter()
    vehicle = vehicle_for(box_plan, tmp_path / "flight", port, item_timeout_s=0.5)
    running = Running(vehicle, timeout_s=150.0, linger_s=1.0)
    gcs = Gcs(port)
    try:
        connect(gcs)
        hb = gcs.wait("HEARTBEAT", 3.0, lambda m: m.get_srcComponent() == 1)
        assert hb.type == mavutil.mavlink.MAV_TYPE_QUADROTOR
        assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2
        assert not hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert gcs.wait("HEARTBEAT", 3.0, lambda m: m.get_srcComponent() == 100).type == \
            mavutil.mavlink.MAV_TYPE_CAMERA
        # upload: an out-of-order item and an unanswered request on the way
        t0 = time.perf_counter()
        assert upload(gcs, items, out_of_order=True, ignore_seq=3) == \
            mavutil.mavlink.MAV_MISSION_ACCEPTED
        upload_s = time.perf_counter() - t0
        assert vehicle.radio.stats["out_of_order_items"] >= 1
        assert vehicle.radio.stats["item_rerequests"] >= 1
        back = download(gcs)
        assert len(back) == len(items)
        # exactly the uploaded wire values (float32 params, degE7 integers)
        assert all(same_wire(m, item) for m, item in zip(back, items, strict=True))
        assert [item_from_message(m).command for m in back] == [i.command for i in items]
        # fly it
        assert gcs.command(mavutil.mavlink.MAV_CMD_MISSION_START).result == \
            mavutil.mavlink.MAV_RESULT_DENIED  # not armed
        assert gcs.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == \
            mavutil.mavlink.MAV_RESULT_ACCEPTED
        t0 = time.perf_counter()
        assert gcs.command(mavutil.mavlink.MAV_CMD_MISSION_START).result == \
            mavutil.mavlink.MAV_RESULT_ACCEPTED
        images, reached = [], set()
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and running.thread.is_alive():
            msg = gcs.wait(("CAMERA_IMAGE_CAPTURED", "MISSION_ITEM_REACHED"), 0.5)
            if msg is None:
                continue
            if msg.get_type() == "MISSION_ITEM_REACHED":
                reached.add(msg.seq)
            else:
                assert msg.get_srcComponent() == 100
                images.append(msg)
        flight_s = time.perf_counter() - t0
        path = running.finish()
    finally:
        gcs.close()
        if running.thread.is_alive():
            running.finish()
    assert path == tmp_path / "flight" / "captures.json"
    # one CAMERA_IMAGE_CAPTURED per capture item, in order, with the file and the pose
    n_views = json.loads((box_plan / "plan.json").read_text())["n_viewpoints"]
    assert len(images) == len(shots) == n_views
    assert [m.image_index for m in images] == list(range(len(shots)))
    assert all(m.capture_result == 1 for m in images)
    for msg, shot in zip(images, shots, strict=True):
        # (the default conditions, overcast, write JPEG images)
        assert (tmp_path / "flight" / "images" / f"vp_{shot.seq:04d}.jpg").samefile(
            msg.file_url)
        lat, lon, rel = enu_to_geodetic(shot.position, HOME)
        assert abs(msg.lat - lat * 1e7) < 20 and abs(msg.lon - lon * 1e7) < 20  # ~ 5 cm
        assert abs(msg.relative_alt - rel * 1000) < 50
        assert abs(np.linalg.norm(msg.q) - 1.0) < 1e-5
    assert {s.seq for s in shots} <= reached
    # the flight folder of `vpsim fly`
    record = json.loads(path.read_text())
    assert record["schema"] == "vpsim.captures/1"
    assert record["summary"]["n_captured"] == len(record["captures"]) == len(shots)
    assert record["missed"] == [] and record["skipped"] == []
    assert record["sitl"]["leg_warnings"] == []
    for capture, shot in zip(record["captures"], shots, strict=True):
        assert capture["viewpoint_id"] == shot.seq
        assert capture["error"]["position_m"] <= 0.031
    for name in ("telemetry.csv", "route.json", "route.png", "mission.plan"):
        assert (path.parent / name).is_file(), name
    flight = load_flight(path.parent)
    assert len(flight.images) == len(shots)
    # the record lists its files with their digests, as vpsim fly's does: a damaged image is
    # named by the reconstruction (a flight folder has one format whoever wrote it)
    assert {f"images/{im.name}" for im in flight.images} <= set(record["outputs"])
    image = flight.images[0].image
    image.write_bytes(image.read_bytes()[:100])
    with pytest.raises(InputError, match="damaged"):
        load_flight(path.parent)
    log.warning("sitl mission: vehicle start-up + flight %.1f s wall (upload %.2f s, "
                "flight %.1f s, %.0f s simulated); ground station got %s",
                time.perf_counter() - start, upload_s, flight_s,
                record["summary"]["sim_time_s"], dict(gcs.counts))
    log.warning("vehicle received %s, sent %s, dropped %s", record["sitl"]["messages_received"],
                record["sitl"]["messages_sent"], record["sitl"]["dropped"])


def test_a_flight_of_two_sorties_with_a_battery_swap(tmp_path, box_plan):
    """The missions `vpsim mission export` writes for a battery shorter than the route, one
    per sortie, flown one after the other: the vehicle lands, swaps its battery (SYS_STATUS
    full again) and takes the next; the flight folder holds every sortie's captures under
    their own ids, with each sortie's record."""
    from vpsim.fly.control import QuadParams
    from vpsim.fly.tour import load_plan, plan_tour
    from vpsim.mavlink.export import ExportOptions
    from vpsim.mavlink.sitl.recorder import SORTIE_ID_STRIDE

    whole = plan_tour(load_plan(box_plan), FlySettings(endurance_min=None), QuadParams()).route
    minutes = 0.6 * whole.est_time_s / 60.0 / (1.0 - FlySettings.battery_reserve)
    mission = plan_to_mission(box_plan, HOME, ExportOptions(endurance_min=minutes))
    sorties = mission.sorties[:2]
    assert len(mission.sorties) >= 2
    port = free_port()
    settings = dataclasses.replace(FAST, endurance_min=minutes)
    vehicle = vehicle_for(box_plan, tmp_path / "flight", port, settings=settings,
                          item_timeout_s=0.5, sorties=2)
    running = Running(vehicle, timeout_s=200.0, linger_s=1.0)
    gcs = Gcs(port)
    at_start = []
    try:
        connect(gcs)
        for k, sortie in enumerate(sorties):
            assert upload(gcs, sortie.items) == mavutil.mavlink.MAV_MISSION_ACCEPTED
            at_start.append(gcs.wait("SYS_STATUS", 3.0).battery_remaining)
            assert gcs.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == \
                mavutil.mavlink.MAV_RESULT_ACCEPTED
            seen = len(gcs.texts)
            assert gcs.command(mavutil.mavlink.MAV_CMD_MISSION_START).result == \
                mavutil.mavlink.MAV_RESULT_ACCEPTED
            landed = "battery swapped" if k == 0 else "landed and disarmed"
            deadline = time.monotonic() + 90.0
            while time.monotonic() < deadline and not any(landed in t
                                                          for t in gcs.texts[seen:]):
                gcs.wait("STATUSTEXT", 0.5)
            assert any(landed in t for t in gcs.texts[seen:]), gcs.texts
        at_end = gcs.wait("SYS_STATUS", 3.0).battery_remaining
        path = running.finish()
    finally:
        gcs.close()
        if running.thread.is_alive():
            running.finish()
    record = json.loads(path.read_text())
    # full at the start of each sortie (swapped after the first), drained by the last
    assert at_start == [100, 100]
    assert at_end == pytest.approx(100 * (1 - record["summary"]["sorties"][1]["battery_used"]),
                                   abs=1.5)
    assert at_end < 90
    summary = record["summary"]
    assert summary["n_sorties"] == record["sitl"]["n_sorties"] == 2
    n = sum(len(x.viewpoint_ids) for x in sorties)
    assert summary["n_captured"] == n and record["missed"] == []
    ids = [c["viewpoint_id"] for c in record["captures"]]
    first = [i for i in ids if i < SORTIE_ID_STRIDE]
    second = [i - SORTIE_ID_STRIDE for i in ids if i >= SORTIE_ID_STRIDE]
    assert len(first) == len(sorties[0].viewpoint_ids) and len(second) == \
        len(sorties[1].viewpoint_ids)
    assert len(set(ids)) == n and all((path.parent / c["image"]).is_file()
                                      for c in record["captures"])
    for flown in summary["sorties"]:
        assert flown["flight_time_s"] > 0 and flown["length_m"] > 0
        assert 0 < flown["battery_used"] < 1
    assert summary["sim_time_s"] >= summary["flight_time_s"] + settings.battery_swap_s
    assert (path.parent / "mission_sortie1.plan").is_file()
    assert (path.parent / "mission_sortie2.plan").is_file()


def valid_command_packet(target_system: int = 1, command: int = 512, param1: float = 242.0):
    mav = mavutil.mavlink.MAVLink(None, 255, 190)
    msg = mav.command_long_encode(target_system, 1, command, 0, param1, 0, 0, 0, 0, 0, 0)
    return bytes(msg.pack(mav))


def test_bad_traffic_does_not_hurt_and_legacy_protocol(tmp_path, box_plan):
    port = free_port()
    vehicle = vehicle_for(box_plan, tmp_path / "flight", port)
    running = Running(vehicle, timeout_s=60.0)
    gcs = Gcs(port)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        connect(gcs)
        good = valid_command_packet()
        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0xFF
        for datagram in (b"\x00\x01garbage\xff" * 5, good[: len(good) // 2], bytes(bad_crc),
                         bytes(range(256)), b"\xfd", b"\xfd\xff\x00\x00" + b"\x00" * 300,
                         b"\xfe\x05\x00\x01\x01"):
            raw.sendto(datagram, ("127.0.0.1", port))
        # a truncated packet, then a good one: the good one must still be read
        raw.sendto(good[:20], ("127.0.0.1", port))
        gcs.mav.command_long_send(1, 1, 512, 0, 242.0, 0, 0, 0, 0, 0, 0)
        ack = gcs.wait("COMMAND_ACK", 3.0, lambda m: m.command == 512)
        assert ack is not None and ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED
        home = gcs.wait("HOME_POSITION", 3.0)
        gcs.mav.command_int_send(1, 1, 0, 512, 0, 0, 242.0, 0, 0, 0, 0, 0, 0)
        ack = gcs.wait("COMMAND_ACK", 3.0, lambda m: m.command == 512)
        assert ack is not None and ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED
        launch = enu_to_geodetic(vehicle.flight.launch, HOME)
        assert abs(home.latitude - launch[0] * 1e7) < 2 and home.altitude == 488000
        # for another system or component: ignored, not acknowledged
        gcs.mav.command_long_send(7, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        gcs.mav.command_long_send(1, 55, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        assert gcs.wait("COMMAND_ACK", 1.0, lambda m: m.command == 400) is None
        # items nobody asked for, a fence upload, an unknown command, a rejected start
        gcs.mav.mission_item_int_send(1, 1, 5, 3, 16, 0, 1, 0, 0, 0, 0, 1, 2, 3, 0)
        gcs.mav.mission_count_send(1, 1, 3, mavutil.mavlink.MAV_MISSION_TYPE_FENCE)
        ack = gcs.wait("MISSION_ACK", 3.0)
        assert ack.type == mavutil.mavlink.MAV_MISSION_UNSUPPORTED
        assert gcs.command(31999).result == mavutil.mavlink.MAV_RESULT_UNSUPPORTED
        assert gcs.command(mavutil.mavlink.MAV_CMD_MISSION_START).result == \
            mavutil.mavlink.MAV_RESULT_DENIED
        # legacy MISSION_ITEM upload and download, exact floats; set current; clear
        items = plan_to_mission(box_plan, HOME).items[:4]
        assert upload(gcs, items, legacy=True) == mavutil.mavlink.MAV_MISSION_ACCEPTED
        back = download(gcs, legacy=True)
        for msg, item in zip(back, items, strict=True):
            for key in ("x", "y", "z", "param1", "param2"):
                want, got = float(np.float32(getattr(item, key))), getattr(msg, key)
                assert got == want or (math.isnan(got) and math.isnan(want)), key
        gcs.mav.mission_set_current_send(1, 1, 2)
        assert gcs.wait("MISSION_CURRENT", 3.0, lambda m: m.seq == 2) is not None
        # MAVProxy's ArduPilot-style home as item 0: stored, not flown
        lat, lon, _ = enu_to_geodetic(vehicle.flight.launch, HOME)
        home_item = MissionItem(0, 0, 16, 0.0, 0.0, 0.0, 0.0, lat, lon, HOME.alt_m)
        with_home = [home_item] + [dataclasses.replace(i, seq=i.seq + 1)
                                   for i in plan_to_mission(box_plan, HOME).items]
        assert upload(gcs, with_home) == mavutil.mavlink.MAV_MISSION_ACCEPTED
        _, steps, notes = vehicle.protocol.snapshot()
        assert "home" in notes[0] and steps[0].kind == "takeoff" and steps[0].seq == 1
        n_views = json.loads((box_plan / "plan.json").read_text())["n_viewpoints"]
        assert sum(step.kind == "capture" for step in steps) == n_views
        gcs.mav.mission_clear_all_send(1, 1, 0)
        assert gcs.wait("MISSION_ACK", 3.0).type == mavutil.mavlink.MAV_MISSION_ACCEPTED
        assert download(gcs) == []
        # still alive: heartbeats and answers
        assert gcs.wait("HEARTBEAT", 3.0) is not None
        assert gcs.command(mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 148).result == \
            mavutil.mavlink.MAV_RESULT_ACCEPTED
        assert gcs.wait("AUTOPILOT_VERSION", 3.0).capabilities & \
            mavutil.mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        assert gcs.command(512, 259, component=100).result == \
            mavutil.mavlink.MAV_RESULT_ACCEPTED
        assert gcs.wait("CAMERA_INFORMATION", 3.0).resolution_h == \
            vehicle.plan.intrinsics.width
        assert running.thread.is_alive()
    finally:
        raw.close()
        gcs.close()
        assert running.finish() is None
    stats = vehicle.radio.stats
    assert stats["truncated"] >= 2 and stats["bad_crc"] >= 1 and stats["bad_prefix"] >= 1
    assert stats["other_target"] >= 2 and stats["unexpected_items"] >= 1
    assert stats["handler_errors"] == 0


def test_an_unflyable_upload_is_refused_and_the_stored_mission_kept(tmp_path, box_plan):
    """Issue 12, defect 2: an upload with a waypoint 5 km away, one with a latitude off the
    globe and a legacy item whose x does not fit MISSION_ITEM_INT: each gets MISSION_ACK with
    its MAV_MISSION_RESULT and a STATUSTEXT saying why, and the mission stored before stays
    stored (download gives it back, it is what would fly). A DO_SET_ROI whose ROI mode
    (param1) is NaN, as QGC writes unused parameters, once left the upload unacknowledged (the
    replay failed before the ACK): it is a location ROI, and the upload is accepted."""
    port = free_port()
    vehicle = vehicle_for(box_plan, tmp_path / "flight", port)
    running = Running(vehicle, timeout_s=60.0)
    gcs = Gcs(port)
    nan = float("nan")
    good = plan_to_mission(box_plan, HOME).items
    takeoff = good[0]
    far = enu_to_geodetic(np.array([5000.0, 0.0, 5.0]), HOME)
    bad = {
        "far": [takeoff, MissionItem(1, 3, 16, 0.0, 0.0, 0.0, nan, *far)],
        "off the globe": [takeoff, MissionItem(1, 3, 16, 0.0, 0.0, 0.0, nan, 95.0, 8.5, 5.0)],
    }
    want = {"far": (mavutil.mavlink.MAV_MISSION_INVALID, "item 1 is 5000 m from home"),
            "off the globe": (mavutil.mavlink.MAV_MISSION_INVALID_PARAM5_X,
                              "item 1 x out of range")}
    try:
        connect(gcs)
        assert upload(gcs, good) == mavutil.mavlink.MAV_MISSION_ACCEPTED
        for name, items in bad.items():
            result, text = want[name]
            assert upload(gcs, items) == result, name
            assert any(text in t for t in gcs.texts), name  # sent just before the ACK
        # a legacy MISSION_ITEM (float x) that MISSION_ITEM_INT could not carry back
        gcs.mav.mission_count_send(1, 1, 2, 0)
        assert gcs.wait("MISSION_REQUEST_INT", 3.0, lambda m: m.seq == 0) is not None
        gcs.mav.mission_item_send(1, 1, 0, 2, 2000, 0, 1, 0.0, 0.0, 1.0, 0.0, 1e30, 0.0, nan, 0)
        ack = gcs.wait("MISSION_ACK", 3.0)
        assert ack is not None and ack.type == mavutil.mavlink.MAV_MISSION_INVALID_PARAM5_X
        back = download(gcs)
        assert len(back) == len(good) and all(map(same_wire, back, good))
        steps = vehicle.protocol.snapshot()[1]
        assert sum(s.kind == "capture" for s in steps) == \
            len(items_to_captures(good, HOME)[0])
        roi = MissionItem(1, 2, 201, nan, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        with_roi = [dataclasses.replace(item, seq=k) for k, item in
                    enumerate([takeoff, roi, *good[1:]])]
        assert upload(gcs, with_roi) == mavutil.mavlink.MAV_MISSION_ACCEPTED
    finally:
        gcs.close()
        assert running.finish() is None
    assert vehicle.radio.stats["handler_errors"] == 0


def partial_upload(gcs: Gcs, items, n: int) -> None:
    """Start uploading ``items``, answer the requests for the first ``n``, then go quiet."""
    gcs.mav.mission_count_send(1, 1, len(items), 0)
    for seq in range(n):
        msg = gcs.wait("MISSION_REQUEST_INT", 3.0, lambda m, s=seq: m.seq == s)
        assert msg is not None, f"no request for item {seq}"
        wire = item_to_wire(items[seq])
        gcs.mav.mission_item_int_send(1, 1, *[wire[k] for k in (
            "seq", "frame", "command", "current", "autocontinue", "param1", "param2",
            "param3", "param4", "x", "y", "z", "mission_type")])
    assert gcs.wait("MISSION_REQUEST_INT", 3.0, lambda m: m.seq == n) is not None


def test_interrupted_uploads(tmp_path, box_plan):
    """A ground station that stops half-way through an upload: the vehicle asks again, gives
    up after its retries (MISSION_ACK OPERATION_CANCELLED), keeps the mission it had and
    takes the next upload; another ground station is denied while the upload is pending. A
    ground station that starts again mid-upload (a new MISSION_COUNT) restarts it at once."""
    port = free_port()
    timeout_s, retries = 0.3, 2
    vehicle = vehicle_for(box_plan, tmp_path / "flight", port, item_timeout_s=timeout_s,
                          item_retries=retries)
    running = Running(vehicle, timeout_s=60.0)
    gcs, other = Gcs(port), Gcs(port, component=191)
    items = plan_to_mission(box_plan, HOME).items
    first, second, third = items, items[:6], items[:4]
    try:
        connect(gcs)
        connect(other)
        assert upload(gcs, first) == mavutil.mavlink.MAV_MISSION_ACCEPTED
        t0 = time.monotonic()
        partial_upload(gcs, second, 3)
        other.mav.mission_count_send(1, 1, len(third), 0)  # busy with gcs's upload
        denied = other.wait("MISSION_ACK", 2.0, other.addressed)
        assert denied is not None and denied.type == mavutil.mavlink.MAV_MISSION_DENIED
        cancelled = gcs.wait("MISSION_ACK", 5.0, gcs.addressed)
        waited = time.monotonic() - t0
        assert cancelled is not None and \
            cancelled.type == mavutil.mavlink.MAV_MISSION_OPERATION_CANCELLED
        assert waited >= timeout_s * (retries + 1) - 0.05 and waited < 4.0
        assert vehicle.radio.stats["item_rerequests"] == retries
        back = download(gcs)  # the mission stored before
        assert len(back) == len(first) and all(map(same_wire, back, first))
        assert upload(gcs, second) == mavutil.mavlink.MAV_MISSION_ACCEPTED
        assert len(download(gcs)) == len(second)
        # half-way through, the same ground station starts again: at once, no cancel
        partial_upload(gcs, second, 2)
        t0 = time.monotonic()
        assert upload(gcs, third) == mavutil.mavlink.MAV_MISSION_ACCEPTED
        assert time.monotonic() - t0 < timeout_s
        back = download(gcs)
        assert len(back) == len(third) and all(map(same_wire, back, third))
        assert vehicle.radio.stats["upload_restarts"] == 1
        assert other.wait("MISSION_ACK", 0.5, other.addressed) is None  # no stray acks
    finally:
        gcs.close()
        other.close()
        assert running.finish() is None
    assert vehicle.radio.stats["handler_errors"] == 0


def test_signing_required(tmp_path, box_plan):
    key = sitl_link.read_signing_key(_write(tmp_path / "key.txt", b"correct horse battery\n"))
    port = free_port()
    vehicle = vehicle_for(box_plan, tmp_path / "flight", port, signing_key=key)
    running = Running(vehicle, timeout_s=60.0)
    plain, wrong, signed = Gcs(port), Gcs(port, key=b"x" * 32, link_id=2, component=191), \
        Gcs(port, key=key, link_id=3, component=192)
    try:
        connect(plain)  # the vehicle's (signed) heartbeats reach an unsigned listener
        hb = plain.wait("HEARTBEAT", 3.0, lambda m: m.get_srcComponent() == 1)
        assert hb.get_msgbuf()[2] & mavutil.mavlink.MAVLINK_IFLAG_SIGNED  # signed
        arm = mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM
        assert plain.command(arm, 1, timeout=1.0) is None  # unsigned: ignored
        assert wrong.command(arm, 1, timeout=1.0) is None  # wrongly signed: ignored
        assert plain.wait("HEARTBEAT", 3.0, lambda m: m.get_srcComponent() == 1 and not (
            m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)) is not None
        assert not vehicle.autopilot.armed
        assert signed.command(arm, 1).result == mavutil.mavlink.MAV_RESULT_ACCEPTED
        assert signed.wait("HEARTBEAT", 3.0, lambda m: m.get_srcComponent() == 1 and (
            m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)) is not None
        # take off, hold, return and land, all signed
        assert signed.command(mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0
                              ).result == mavutil.mavlink.MAV_RESULT_ACCEPTED
        assert signed.wait("GLOBAL_POSITION_INT", 20.0,
                           lambda m: m.relative_alt > 1800) is not None
        assert signed.wait("HEARTBEAT", 5.0, lambda m: m.custom_mode == sc.HOLD) is not None
        assert signed.command(mavutil.mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH).result == \
            mavutil.mavlink.MAV_RESULT_ACCEPTED
        assert signed.wait("HEARTBEAT", 30.0, lambda m: m.custom_mode == sc.STANDBY and not (
            m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)) is not None
    finally:
        for gcs in (plain, wrong, signed):
            gcs.close()
        assert running.finish() is None  # no mission flown: no flight folder
    assert vehicle.radio.stats["bad_signature"] >= 3
    assert not (tmp_path / "flight" / "captures.json").exists()


def _write(path, data: bytes):
    path.write_bytes(data)
    return path


def test_port_in_use_and_addresses(tmp_path, box_plan, caplog):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        with pytest.raises(InputError, match=f"port {port} already in use") as info:
            sitl_vehicle.SitlVehicle(box_plan, tmp_path / "f",
                                     SitlOptions(listen=f"udpin:127.0.0.1:{port}"))
        assert "\n" not in str(info.value)
        with pytest.raises(InputError, match="already in use"):
            sitl.run_sitl(box_plan, tmp_path / "f",
                          SitlOptions(listen=f"udpin:127.0.0.1:{port}"), timeout_s=1)
    for bad in ("tcp:127.0.0.1:5760", "udpin:127.0.0.1", "udpin:127.0.0.1:99999", "serial"):
        with pytest.raises(InputError, match="listen address"):
            sitl_link.parse_listen(bad)
    assert sitl_link.parse_listen("127.0.0.1:14550") == \
        sitl_link.Endpoint("udpin", "127.0.0.1", 14550)
    with caplog.at_level(logging.WARNING, logger="vpsim.mavlink.sitl.link"):
        sitl_link.MavlinkLink(f"udpin:0.0.0.0:{free_port()}").close()
    assert "not on loopback" in caplog.text
    with pytest.raises(InputError, match="scene folder has no camera"):
        sitl_vehicle.resolve_target(box_plan / "scene")


def _connected_clients() -> set[int]:
    import pybullet

    return {k for k in range(1024)
            if pybullet.getConnectionInfo(physicsClientId=k)["isConnected"]}


def test_a_failed_start_releases_the_socket_and_the_simulation(tmp_path, box_plan,
                                                               monkeypatch):
    """Issue 12, defect 5: whatever step of the constructor fails after the link is bound
    and the PyBullet world is up (a launch point too far from home to fly any mission; a
    failure in its very last step), no PyBullet client stays connected and the port is free
    again (bound here right after)."""
    before = _connected_clients()
    port = free_port()
    listen = f"udpin:127.0.0.1:{port}"
    with monkeypatch.context() as patch:
        patch.setattr(sitl_vehicle, "MAX_RANGE_M", 0.01)
        with pytest.raises(InputError, match="launch point is .* from the world origin"):
            sitl_vehicle.SitlVehicle(box_plan, tmp_path / "f",
                                     SitlOptions(listen=listen, settings=FAST))
    assert _connected_clients() == before
    with monkeypatch.context() as patch:
        def fail(*args, **kwargs):
            raise RuntimeError("injected")

        patch.setattr(sitl_vehicle, "enu_to_geodetic", fail)  # the constructor's last step
        with pytest.raises(RuntimeError, match="injected"):
            sitl_vehicle.SitlVehicle(box_plan, tmp_path / "f",
                                     SitlOptions(listen=listen, settings=FAST))
    assert _connected_clients() == before
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as again:
        again.bind(("127.0.0.1", port))  # free
    # a corrupt plan.json fails after the bind, before the simulation
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "plan.json").write_text("{")
    with pytest.raises(InputError):
        sitl_vehicle.SitlVehicle(bad, tmp_path / "f", SitlOptions(listen=listen))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as again:
        again.bind(("127.0.0.1", port))


def test_signing_key_files(tmp_path):
    raw = bytes(range(32))
    assert sitl_link.read_signing_key(_write(tmp_path / "raw", raw)) == raw
    assert sitl_link.read_signing_key(_write(tmp_path / "hex", raw.hex().encode() + b"\n")) == raw
    import hashlib
    assert sitl_link.read_signing_key(_write(tmp_path / "pass", b"secret\n")) == \
        hashlib.sha256(b"secret").digest()
    with pytest.raises(InputError, match="empty"):
        sitl_link.read_signing_key(_write(tmp_path / "empty", b"\n"))
    with pytest.raises(InputError, match="no such file"):
        sitl_link.read_signing_key(tmp_path / "missing")


def test_start_later_and_return_to_launch_midway(tmp_path, box_plan):

    items = plan_to_mission(box_plan, HOME).items
    shots, _ = items_to_captures(items, HOME)
    first = shots[4].seq - 1  # the waypoint of the fifth capture
    port = free_port()
    vehicle = vehicle_for(box_plan, tmp_path / "flight", port)
    running = Running(vehicle, timeout_s=90.0)
    gcs = Gcs(port)
    try:
        connect(gcs)
        assert upload(gcs, items) == mavutil.mavlink.MAV_MISSION_ACCEPTED
        assert gcs.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == \
            mavutil.mavlink.MAV_RESULT_ACCEPTED
        assert gcs.command(mavutil.mavlink.MAV_CMD_MISSION_START, first).result == \
            mavutil.mavlink.MAV_RESULT_ACCEPTED
        images = []
        while len(images) < 2:
            msg = gcs.wait("CAMERA_IMAGE_CAPTURED", 30.0)
            assert msg is not None
            images.append(msg)
        assert gcs.command(mavutil.mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH).result == \
            mavutil.mavlink.MAV_RESULT_ACCEPTED
        assert gcs.wait_mode(sc.STANDBY, 30.0)
        running.thread.join(30.0)
    finally:
        gcs.close()
        path = running.finish()
    record = json.loads(path.read_text())
    captured = [c["viewpoint_id"] for c in record["captures"]]
    assert captured[:2] == [shots[4].seq, shots[5].seq] and len(captured) <= 3
    assert {s["viewpoint_id"] for s in record["skipped"]} == {s.seq for s in shots[:4]}
    assert {m["viewpoint_id"] for m in record["missed"]} == \
        {s.seq for s in shots[4:]} - set(captured)
    assert all("cut short" in m["reason"] for m in record["missed"])
    assert record["summary"]["n_planned"] == len(shots)


def test_unsafe_leg_is_flown_and_reported(tmp_path, box_plan):

    port = free_port()
    vehicle = vehicle_for(box_plan, tmp_path / "flight", port)
    launch = vehicle.flight.launch
    far = np.array([-launch[0], -launch[1], 1.0])  # straight across the box's top
    nan = float("nan")
    (lat0, lon0, _), (lat1, lon1, _) = enu_to_geodetic(np.array([launch, far]), HOME)
    items = [MissionItem(0, 3, 22, 0.0, 0.0, 0.0, nan, lat0, lon0, 0.8),
             MissionItem(1, 3, 16, 1.0, 0.0, 0.0, nan, lat1, lon1, 1.0),
             MissionItem(2, 2, 2000, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, nan),
             MissionItem(3, 2, 177, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0)]  # DO_JUMP: a note
    running = Running(vehicle, timeout_s=60.0)
    gcs = Gcs(port)
    try:
        connect(gcs)
        assert upload(gcs, items) == mavutil.mavlink.MAV_MISSION_ACCEPTED
        assert gcs.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
        assert gcs.command(mavutil.mavlink.MAV_CMD_MISSION_START).result == 0
        text = gcs.wait("STATUSTEXT", 20.0, lambda m: "through the target" in m.text)
        assert text is not None and text.severity == mavutil.mavlink.MAV_SEVERITY_WARNING
        assert gcs.wait("CAMERA_IMAGE_CAPTURED", 20.0) is not None
        running.thread.join(30.0)
    finally:
        gcs.close()
        path = running.finish()
    record = json.loads(path.read_text())
    assert record["summary"]["n_captured"] == 1
    warnings = record["sitl"]["leg_warnings"]
    assert [w["seq"] for w in warnings] == [1] and warnings[0]["clearance_m"] == 0.0
    assert any("DO_JUMP" in note for note in record["sitl"]["replay_notes"])


LONG_HOLD_SEQ = 5  # the box mission's second waypoint (after the first capture, item 3)


def _fly_until_silent(gcs: Gcs, box_plan) -> list:
    """Upload the box mission with an hour's hold at its second waypoint (so that the loss
    comes there however fast the machine flies), arm, start; after the first image, stop
    the heartbeats. The mission's items."""
    items = plan_to_mission(box_plan, HOME).items
    assert items[LONG_HOLD_SEQ].command == 16 and items[LONG_HOLD_SEQ - 2].command == 2000
    items[LONG_HOLD_SEQ] = dataclasses.replace(items[LONG_HOLD_SEQ], param1=3600.0)
    connect(gcs)
    assert upload(gcs, items) == mavutil.mavlink.MAV_MISSION_ACCEPTED
    assert gcs.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
    assert gcs.command(mavutil.mavlink.MAV_CMD_MISSION_START).result == 0
    assert gcs.wait("CAMERA_IMAGE_CAPTURED", 30.0) is not None
    gcs.beat_s = None  # the ground station goes silent (it still listens)
    return items


@pytest.mark.parametrize("action", ["rtl", "land"])
def test_lost_link_failsafe(tmp_path, box_plan, action):
    """A ground station that stops sending HEARTBEAT mid-mission: after the link-loss
    timeout (wall clock) the vehicle says so by STATUSTEXT, returns to launch (or lands where
    it is), and writes a valid flight folder with the captures it took; captures.json
    records the event (time, action, the item it was at) and why the rest were not flown."""
    from vpsim.recon.flight import load_flight

    port = free_port()
    timeout = 1.0
    vehicle = vehicle_for(box_plan, tmp_path / "flight", port,
                          link_loss=sitl_failsafe.LinkLoss(timeout, action))
    running = Running(vehicle, timeout_s=90.0)
    gcs = Gcs(port, beat_s=0.25)
    try:
        items = _fly_until_silent(gcs, box_plan)
        silent_from = gcs._last_beat
        text = gcs.wait("STATUSTEXT", 10.0, lambda m: "data link lost" in m.text)
        assert text is not None and text.severity == mavutil.mavlink.MAV_SEVERITY_CRITICAL
        # (two processes' wall clocks and a vehicle busy rendering between its polls: 0.98 s
        # was measured once under load; 50 ms of slack)
        assert time.monotonic() - silent_from >= timeout - 0.05
        assert text.text == ("data link lost: returning to launch" if action == "rtl"
                             else "data link lost: landing")
        mode = sc.RTL if action == "rtl" else sc.LAND
        assert gcs.wait_mode(mode, 5.0)
        assert gcs.wait_mode(sc.STANDBY, 30.0)
        running.thread.join(30.0)
    finally:
        gcs.close()
        path = running.finish()
    record = json.loads(path.read_text())
    shots = items_to_captures(items, HOME)[0]
    (event,) = record["sitl"]["failsafe"]
    assert event["event"] == "data link lost" and event["action"] == action
    assert event["mode"] == "mission" and event["silent_s"] >= timeout
    assert event["seq"] == LONG_HOLD_SEQ and event["time_s"] > 0
    assert record["sitl"]["link_loss"] == {"timeout_s": timeout, "action": action,
                                           "clock": "wall"}
    n = record["summary"]["n_captured"]
    assert n == 1 and n + record["summary"]["n_missed"] == len(shots)
    assert all("data link lost" in m["reason"] for m in record["missed"])
    flight = load_flight(path.parent)  # what vpsim reconstruct reads
    assert len(flight.images) == n
    telemetry = np.loadtxt(path.parent / "telemetry.csv", delimiter=",", skiprows=1)
    end = telemetry[-1, 1:4]
    from_launch = np.linalg.norm(end[:2] - vehicle.flight.launch[:2])
    assert (from_launch < 0.3) if action == "rtl" else (from_launch > 0.5)
    assert end[2] < 0.5


def test_lost_link_continue_and_regained(tmp_path, box_plan):
    """``continue``: the loss is said and recorded, the mission goes on; heartbeats again
    before landing: "data link regained", recorded; the ground station, back, skips the
    long hold and every capture is taken."""
    port = free_port()
    vehicle = vehicle_for(box_plan, tmp_path / "flight", port,
                          link_loss=sitl_failsafe.LinkLoss(0.5, "continue"))
    running = Running(vehicle, timeout_s=90.0)
    gcs = Gcs(port, beat_s=0.2)
    try:
        items = _fly_until_silent(gcs, box_plan)
        lost = gcs.wait("STATUSTEXT", 10.0, lambda m: "data link lost" in m.text)
        assert lost is not None and lost.text == "data link lost: continuing (mission)"
        assert vehicle.autopilot.mode == sc.MISSION and \
            vehicle.protocol.current_seq == LONG_HOLD_SEQ
        gcs.beat_s = 0.2
        back = gcs.wait("STATUSTEXT", 5.0, lambda m: "data link regained" in m.text)
        assert back is not None and back.text == "data link regained (mission)"
        gcs.mav.mission_set_current_send(1, 1, LONG_HOLD_SEQ + 1)  # on to the capture
        assert gcs.wait_mode(sc.STANDBY, 60.0)
        running.thread.join(30.0)
    finally:
        gcs.close()
        path = running.finish()
    record = json.loads(path.read_text())
    lost, regained = record["sitl"]["failsafe"]
    assert lost["event"] == "data link lost" and lost["action"] == "continue"
    assert regained["event"] == "data link regained" and "action" not in regained
    assert regained["time_s"] >= lost["time_s"] and regained["silent_s"] >= 0.5
    assert lost["seq"] == regained["seq"] == LONG_HOLD_SEQ
    assert record["summary"]["n_captured"] == len(items_to_captures(items, HOME)[0])


def test_link_loss_options_are_checked(tmp_path, box_plan, capsys):
    from vpsim.cli import main

    for flag, value, message in (("--link-loss-timeout", "0", "positive number of seconds"),
                                 ("--link-loss-timeout", "nan", "positive number of seconds")):
        assert main(["-q", "sitl", str(box_plan), "-o", str(tmp_path / "f"), flag, value,
                     "--listen", f"udpin:127.0.0.1:{free_port()}"]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1
    with pytest.raises(InputError, match="link-loss action must be one of rtl, land"):
        sitl_failsafe.LinkLoss(5.0, "hover").validate()


def test_the_vpsim_sitl_command_flies_an_uploaded_mission(tmp_path, box_plan):
    """`vpsim sitl` as a user starts it (its own process): a ground station uploads, arms and
    starts; the command writes the flight folder and exits 0. A port in use exits 2."""
    import subprocess
    import sys

    port = free_port()
    out = tmp_path / "flight"
    proc = subprocess.Popen(
        [sys.executable, "-m", "vpsim.cli", "-q", "sitl", str(box_plan), "-o", str(out),
         "--listen", f"udpin:127.0.0.1:{port}", "--home", "47.0,8.0,500", "--calm",
         "--image-scale", "0.1", "--timeout", "120", "--link-loss-timeout", "30",
         "--link-loss-action", "land"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    gcs = Gcs(port)
    try:
        connect(gcs)
        # the same port again: refused with one line, exit 2
        busy = subprocess.run(
            [sys.executable, "-m", "vpsim.cli", "sitl", str(box_plan), "-o",
             str(tmp_path / "other"), "--listen", f"udpin:127.0.0.1:{port}"],
            capture_output=True, text=True, timeout=60)
        assert busy.returncode == 2
        assert len(busy.stderr.strip().splitlines()) == 1 and "in use" in busy.stderr
        home = Home(47.0, 8.0, 500.0)
        items = plan_to_mission(box_plan, home).items
        assert upload(gcs, items) == mavutil.mavlink.MAV_MISSION_ACCEPTED
        assert gcs.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == \
            mavutil.mavlink.MAV_RESULT_ACCEPTED
        assert gcs.command(mavutil.mavlink.MAV_CMD_MISSION_START).result == \
            mavutil.mavlink.MAV_RESULT_ACCEPTED
        shots = 0
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and proc.poll() is None:
            if gcs.wait("CAMERA_IMAGE_CAPTURED", 0.5) is not None:
                shots += 1
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        gcs.close()
        if proc.poll() is None:
            proc.kill()
    n = len(items_to_captures(items, home)[0])
    assert proc.returncode == 0, stderr
    assert shots == n and f"sitl flight: {n} of {n} captures" in stdout
    record = json.loads((out / "captures.json").read_text())
    assert record["sitl"]["link_loss"] == {"timeout_s": 30.0, "action": "land",
                                           "clock": "wall"}
    assert record["sitl"]["failsafe"] == []
