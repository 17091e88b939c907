"""Hostile MAVLink (issue 12): while a mission flies, a second socket sends random and mutated
packets (random bytes, bit flips of valid packets, wrong CRCs, wrong lengths, truncated
packets, unknown message ids, well-formed messages with random fields, several in one
datagram; with signing on also unsigned commands, replays of the ground station's own signed
packets and packets whose signature block was tampered with). The vehicle must keep flying
and complete the mission, answer a valid ground station throughout, keep its memory bounded
(no table keyed by what an attacker sends grows without bound), and with signing on no
unsigned, forged or replayed packet may change its state (mission store, upload, mode,
armed, stream rates). Bounded in count and time; seeded. scripts/bench_fuzz.py runs
:func:`run_fuzz` with 100,000 packets."""

from __future__ import annotations

import hashlib
import json
import math
import random
import socket
import struct
import threading
import time
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink
from test_sitl import FAST, HOME, Gcs, Running, connect, free_port, upload

from vpsim.mavlink import constants as sc
from vpsim.mavlink.export import plan_to_mission
from vpsim.mavlink.replay import items_to_captures
from vpsim.mavlink.sitl import link as sitl_link
from vpsim.mavlink.sitl import vehicle as sitl_vehicle
from vpsim.mavlink.sitl.vehicle import SitlOptions

KEY = hashlib.sha256(b"vpsim hostile mavlink test").digest()
KINDS = ("random", "bitflip", "bad_crc", "wrong_length", "truncated", "unknown_id",
         "random_fields", "concatenated")
SIGNED_KINDS = ("replayed", "forged_signature", "unsigned_command")
# messages the vehicle answers without changing its state: an unsigned fuzzer may aim them at it
_READ_ONLY = ("PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "PARAM_SET", "TIMESYNC",
              "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_REQUEST", "HEARTBEAT",
              "COMMAND_LONG", "COMMAND_INT")
_READ_ONLY_COMMANDS = (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
                       mavlink.MAV_CMD_GET_HOME_POSITION,
                       mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                       mavlink.MAV_CMD_REQUEST_CAMERA_INFORMATION,
                       mavlink.MAV_CMD_IMAGE_START_CAPTURE, 31999)
_STATE_COMMANDS = (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH,
                   mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_DO_SET_MISSION_CURRENT,
                   mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_CMD_MISSION_START,
                   mavlink.MAV_CMD_NAV_TAKEOFF)
_FLOATS = (math.nan, math.inf, -math.inf, 0.0, -0.0, 1.0, 0.5, 1e38, -1e38, 1e-38, 242.0,
           148.0, 259.0, 65535.0)
_INT_RANGES = {"uint8_t": (0, 2**8 - 1), "int8_t": (-2**7, 2**7 - 1),
               "uint16_t": (0, 2**16 - 1), "int16_t": (-2**15, 2**15 - 1),
               "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1),
               "uint64_t": (0, 2**64 - 1), "int64_t": (-2**63, 2**63 - 1)}


class Fuzzer:
    """Seeded hostile datagrams, by kind. ``recorded``: signed packets the valid ground
    station sent (for the replay and tampering kinds)."""

    def __init__(self, seed: int, recorded: list[bytes] = (), signed: bool = False) -> None:
        self.rng = random.Random(seed)
        self.recorded = [bytes(p) for p in recorded]
        self.signed = signed
        self.kinds = KINDS + (SIGNED_KINDS if signed else ())
        self.mav = mavlink.MAVLink(None, 0, 0)
        self.types = sorted(mavlink.mavlink_map.values(), key=lambda t: t.id)
        self.by_name = {t.msgname: t for t in self.types}

    def datagrams(self, n: int) -> list[tuple[str, bytes]]:
        """``n`` datagrams (kind, bytes), the kinds in turn at random."""
        return [self.one(self.rng.choice(self.kinds)) for _ in range(n)]

    def one(self, kind: str) -> tuple[str, bytes]:
        rng = self.rng
        if kind == "random":
            return kind, rng.randbytes(rng.randint(1, 300))
        if kind == "concatenated":
            parts = [self.one(rng.choice(KINDS[:-1]))[1] for _ in range(rng.randint(2, 5))]
            return kind, b"".join(parts)
        if kind == "unknown_id":
            msg_id = rng.randrange(2**24)
            while msg_id in mavlink.mavlink_map:
                msg_id = rng.randrange(2**24)
            payload = rng.randbytes(rng.randint(0, 255))
            header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, rng.randrange(256),
                                 rng.randrange(256), rng.randrange(256), msg_id & 0xFFFF,
                                 msg_id >> 16)
            return kind, header + payload + rng.randbytes(2)
        if kind == "random_fields":
            return kind, self.random_message()
        if kind == "unsigned_command":  # state-changing, well-formed, aimed at the vehicle
            return kind, self.state_command()
        if kind in ("replayed", "forged_signature"):
            packet = bytearray(rng.choice(self.recorded))
            if kind == "forged_signature":  # tamper with the 13-byte signature block only:
                for _ in range(rng.randint(1, 4)):  # the CRC does not cover it
                    packet[len(packet) - 1 - rng.randrange(13)] ^= 1 << rng.randrange(8)
            return kind, bytes(packet)
        packet = bytearray(self.valid_packet())
        if kind == "bitflip":
            for _ in range(rng.randint(1, 3)):
                packet[rng.randrange(len(packet))] ^= 1 << rng.randrange(8)
        elif kind == "bad_crc":
            end = len(packet) - (13 if packet[2] & 1 else 0)
            packet[end - 2 + rng.randrange(2)] ^= rng.randint(1, 255)
        elif kind == "wrong_length":
            packet[1] = (packet[1] + rng.choice((-1, 1)) * rng.randint(1, 255)) % 256
        elif kind == "truncated":
            packet = packet[:rng.randrange(1, len(packet))]
        return kind, bytes(packet)

    def valid_packet(self) -> bytes:
        if self.recorded and self.rng.random() < 0.3:
            return self.rng.choice(self.recorded)
        return self.random_message()

    def _value(self, kind: str):
        rng = self.rng
        if kind in ("float", "double"):
            return rng.choice(_FLOATS) if rng.random() < 0.5 else rng.uniform(-1e4, 1e4)
        if kind == "char":
            return bytes(rng.randrange(32, 127) for _ in range(rng.randint(0, 16)))
        lo, hi = _INT_RANGES[kind.removesuffix("_mavlink_version")]
        return rng.choice((lo, hi, 0, 1, rng.randint(lo, hi)))

    def message(self, msgtype, aim: bool, source: tuple[int, int] | None = None,
                **fields) -> bytes:
        """A well-formed (unsigned; MAVLink 1 one time in ten where it can be) packet of
        ``msgtype`` with random fields (``fields`` override) from ``source`` (system,
        component; random when None); ``aim``: addressed to the vehicle (system 1 or 0,
        autopilot, camera or 0), else to another system."""
        values = []
        lengths = dict(zip(msgtype.ordered_fieldnames, msgtype.array_lengths, strict=True))
        for name, kind in zip(msgtype.fieldnames, msgtype.fieldtypes, strict=True):
            length = lengths[name]
            if name in fields:
                values.append(fields[name])
            elif name == "target_system":
                values.append(self.rng.choice((0, 1)) if aim else self.rng.randint(2, 255))
            elif aim and name == "target_component":
                values.append(self.rng.choice((0, 1, 100)))
            elif length and kind != "char":
                values.append([self._value(kind) for _ in range(length)])
            else:
                value = self._value(kind)
                values.append(value[:max(length, 1)] if kind == "char" else value)
        self.mav.srcSystem, self.mav.srcComponent = source or (self.rng.randrange(256),
                                                              self.rng.randrange(256))
        mavlink1 = msgtype.id < 256 and self.rng.random() < 0.1
        return bytes(msgtype(*values).pack(self.mav, force_mavlink1=mavlink1))

    def random_message(self) -> bytes:
        """Any message of the dialect with random fields; in an unsigned run, aimed at the
        vehicle only when it cannot change its state (read-only messages and commands)."""
        rng = self.rng
        if rng.random() < 0.5:
            name = rng.choice(_READ_ONLY)
            extra = {}
            if name.startswith("COMMAND"):
                extra["command"] = rng.choice(_READ_ONLY_COMMANDS)
            return self.message(self.by_name[name], True, **extra)
        while True:
            try:
                return self.message(rng.choice(self.types), False)
            except (struct.error, TypeError, ValueError):  # a field packing rejects
                continue

    def state_command(self) -> bytes:
        rng = self.rng
        choice = rng.randrange(4)
        if choice == 0:
            return self.message(self.by_name["COMMAND_LONG"], True,
                                command=rng.choice(_STATE_COMMANDS), param1=0.0)
        if choice == 1:
            return self.message(self.by_name["MISSION_CLEAR_ALL"], True, mission_type=0)
        if choice == 2:
            return self.message(self.by_name["MISSION_COUNT"], True, mission_type=0,
                                count=rng.randint(1, 20))
        return self.message(self.by_name["MISSION_SET_CURRENT"], True, seq=rng.randint(0, 5))


def memory_tables(vehicle: sitl_vehicle.SitlVehicle) -> dict[str, int]:
    """The size of every dict, list, set and buffer (what can grow) the vehicle, its parts,
    its link and its MAVLink parsers hold (name -> length)."""
    out = {}
    radio = vehicle.radio
    owners = {"vehicle": vehicle, "radio": radio, "link": radio.link, "mav": radio.mav,
              "mav.signing": radio.mav.signing, "camera_mav": radio.camera_mav,
              "camera_mav.signing": radio.camera_mav.signing, "protocol": vehicle.protocol,
              "streams": vehicle.streams, "commands": vehicle.commands,
              "autopilot": vehicle.autopilot, "failsafe": vehicle.failsafe,
              "recorder": vehicle.recorder}
    for owner, obj in owners.items():
        for name, value in vars(obj).items():
            if isinstance(value, (dict, list, set, bytearray)):
                out[f"{owner}.{name}"] = len(value)
    return out


def _rss_mb() -> tuple[float, float]:
    """(VmRSS, VmHWM) of this process, MB."""
    fields = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            fields[key] = int(value.split()[0]) / 1024.0
    return fields.get("VmRSS", math.nan), fields.get("VmHWM", math.nan)


@dataclass
class FuzzResult:
    """What one hostile run measured."""

    sent: Counter  # datagrams sent, by kind
    send_s: float  # wall seconds the fuzzer took to send them
    received_datagrams: int  # datagrams the vehicle read (all sources)
    dropped: dict  # the vehicle's counts of what it dropped, by reason
    asked: int  # requests of the valid ground station (TIMESYNC, PARAM_REQUEST_READ in turn)
    answered: int  # ... answered
    worst_answer_s: float  # the longest it waited for an answer
    heartbeats: int  # vehicle heartbeats the valid ground station got
    n_captured: int
    n_planned: int
    violations: list[str]  # state changes no valid command asked for
    tables: dict[str, int]  # memory_tables at the end
    rss_mb: tuple[float, float]  # VmRSS when the fuzz began and when it ended
    peak_rss_mb: float
    wall_s: float  # from mission start to the flight folder written
    captures: Path | None = None

    @property
    def completed(self) -> bool:
        return self.captures is not None and self.n_captured == self.n_planned > 0


#: how long the valid ground station waits for each answer (s). The vehicle answers between
#: control steps; it does not while it writes the flight folder after landing (~1 s) or
#: replans a leg, which on a loaded 2-core machine took longer than 2 s once in CI
REPLY_S = 10.0


def run_fuzz(plan_dir: Path, out_dir: Path, packets: int, rate_hz: float, seed: int = 0,
             signing: bool = True, realtime: bool = False,
             time_limit_s: float = 120.0) -> FuzzResult:
    """Fly the plan's mission from a valid ground station while ``packets`` hostile
    datagrams go to the vehicle at ``rate_hz`` from another socket; see :class:`FuzzResult`.
    With ``signing`` the vehicle requires a key the ground station has and the fuzzer not."""
    key = KEY if signing else None
    port = free_port()
    vehicle = sitl_vehicle.SitlVehicle(plan_dir, out_dir, SitlOptions(
        listen=f"udpin:127.0.0.1:{port}", home=HOME, realtime=realtime, signing_key=key,
        settings=FAST))
    running = Running(vehicle, timeout_s=time_limit_s, linger_s=0.3)
    gcs = Gcs(port, key=key, link_id=1, beat_s=0.5)
    recorded: list[bytes] = []
    gcs.mav.set_send_callback(lambda msg: recorded.append(bytes(msg.get_msgbuf())))
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setblocking(False)
    sent: Counter = Counter()
    violations: list[str] = []
    try:
        items = plan_to_mission(plan_dir, HOME).items
        # the last waypoint holds for an hour: the vehicle is still flying when the last
        # packet goes, however fast it flies; then the ground station skips the rest of it
        hold = max(a.seq for a, b in zip(items[:-1], items[1:], strict=True)
                   if (a.command, b.command) == (16, 2000))  # the last capture's waypoint
        items[hold] = replace(items[hold], param1=3600.0)
        connect(gcs)
        gcs.mav.mission_clear_all_send(1, 1, 0)  # recorded, replayed later: must do nothing
        assert gcs.wait("MISSION_ACK", 3.0, gcs.addressed) is not None
        assert upload(gcs, items[:3]) == mavlink.MAV_MISSION_ACCEPTED  # a decoy to replay
        assert upload(gcs, items) == mavlink.MAV_MISSION_ACCEPTED
        stored = vehicle.protocol.items
        intervals = dict(vehicle.streams.intervals)
        assert gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
        datagrams = Fuzzer(seed, recorded, signing).datagrams(packets)
        rss0 = _rss_mb()[0]
        start = time.perf_counter()
        assert gcs.command(mavlink.MAV_CMD_MISSION_START).result == 0
        sending = {"done_s": math.nan}

        def fuzz() -> None:
            t0 = time.perf_counter()
            for k, (kind, data) in enumerate(datagrams):
                while time.perf_counter() < t0 + k / rate_hz:
                    time.sleep(0.001)
                try:
                    raw.sendto(data, ("127.0.0.1", port))
                    sent[kind] += 1
                except OSError:  # the vehicle is gone (the flight ended)
                    sent["not_sent"] += 1
                try:  # drain what the vehicle sends back (the fuzzer is a peer too)
                    while raw.recv(65535):
                        pass
                except OSError:
                    pass
            sending["done_s"] = time.perf_counter() - t0

        sender = threading.Thread(target=fuzz, daemon=True)
        sender.start()
        asked = answered = 0
        worst = 0.0
        modes = [vehicle.autopilot.mode]
        skipped = False
        deadline = time.monotonic() + time_limit_s
        seq = vehicle.protocol.current_seq

        def skip_the_hold() -> None:
            """The fuzz over, skip the rest of the hold at once."""
            nonlocal skipped
            if not sender.is_alive() and vehicle.protocol.current_seq == hold and not skipped:
                gcs.mav.mission_set_current_send(1, 1, hold + 1)
                skipped = True

        def answer(kind: str, cond) -> object | None:
            """The first ``kind`` meeting ``cond`` within REPLY_S, the hold skipped meanwhile
            as soon as it may be."""
            until = time.monotonic() + REPLY_S
            while time.monotonic() < until:
                reply = gcs.wait(kind, min(0.25, until - time.monotonic()), cond)
                if reply is not None:
                    return reply
                skip_the_hold()
            return None

        while running.thread.is_alive() and time.monotonic() < deadline:
            skip_the_hold()
            asked += 1
            t = time.monotonic()
            if asked % 2:  # TIMESYNC, its answer told by the nonce
                nonce = 10**15 + asked
                gcs.mav.timesync_send(0, nonce)
                reply = answer("TIMESYNC", lambda m, n=nonce: m.ts1 == n)
            else:
                gcs.mav.param_request_read_send(1, 1, b"SYSID_THISMAV", -1)
                reply = answer("PARAM_VALUE", lambda m: m.param_id == "SYSID_THISMAV")
            if reply is not None:
                answered += 1
            elif not running.thread.is_alive():  # asked as the vehicle shut down
                asked -= 1
                break
            worst = max(worst, time.monotonic() - t)
            gcs.wait((), 0.1)  # listen a little between requests
            if vehicle.autopilot.mode != modes[-1]:
                modes.append(vehicle.autopilot.mode)
            if vehicle.autopilot.mode == sc.MISSION and \
                    vehicle.protocol.current_seq < seq:
                violations.append(f"the mission jumped back from item {seq}")
            seq = vehicle.protocol.current_seq
            if vehicle.protocol.items is not stored:
                violations.append("the mission store changed")
                stored = vehicle.protocol.items
            if vehicle.protocol.upload is not None and signing:
                violations.append("an upload was started")
            if vehicle.streams.intervals != intervals:
                violations.append(f"stream intervals changed: {vehicle.streams.intervals}")
                intervals = dict(vehicle.streams.intervals)
            if not vehicle.autopilot.armed and vehicle.autopilot.mode != sc.STANDBY:
                violations.append(f"disarmed in mode {vehicle.autopilot.mode}")
        sender.join(30.0)
        heartbeats = gcs.counts["HEARTBEAT"]
        tables = memory_tables(vehicle)
        rss1, peak = _rss_mb()
        path = running.finish()
        wall = time.perf_counter() - start
    finally:
        raw.close()
        gcs.close()
        if running.thread.is_alive():
            running.finish()
    flow = iter([sc.STANDBY, sc.MISSION, sc.RTL, sc.STANDBY])
    if not all(mode in flow for mode in modes):  # in this order, each at most once
        violations.append(f"modes {[sc.MODE_NAMES[m] for m in modes]}")
    n_planned = len(items_to_captures(items, HOME)[0])
    n_captured = json.loads(path.read_text())["summary"]["n_captured"] if path else 0
    return FuzzResult(sent, sending["done_s"], vehicle.radio.datagrams,
                      dict(vehicle.radio.stats), asked, answered, worst, heartbeats, n_captured,
                      n_planned, violations, tables, (rss0, rss1), peak, wall, path)


def _check(result: FuzzResult, packets: int) -> None:
    assert sum(v for k, v in result.sent.items() if k != "not_sent") == packets
    assert result.completed, (result.n_captured, result.n_planned)
    assert result.violations == []
    assert result.answered == result.asked > 5  # each within REPLY_S
    assert result.dropped.get("handler_errors", 0) == 0
    assert result.dropped.get("send_errors", 0) == 0
    bound = len(mavlink.mavlink_map)  # a table per message type at most
    assert max(result.tables.values()) <= bound, result.tables
    assert result.tables["link.peers"] <= sc.MAX_PEERS


def test_hostile_packets_while_a_signed_mission_flies(tmp_path, box_plan):
    """5,000 hostile datagrams (every kind, replays and tampered signatures included) at
    2,000 per second against a vehicle requiring signing: it flies the whole mission, the
    signed ground station is answered every time, nothing changes its state, its tables stay
    small, and the only signing stream it keeps is the ground station's."""
    packets = 5000
    result = run_fuzz(box_plan, tmp_path / "flight", packets, 2000.0, seed=1, signing=True)
    _check(result, packets)
    assert result.tables["mav.signing.stream_timestamps"] == 1
    assert result.dropped["bad_signature"] >= result.sent["replayed"] + \
        result.sent["unsigned_command"]


def test_hostile_packets_while_an_unsigned_mission_flies(tmp_path, box_plan):
    """The same without signing (the fuzzer aims only read-only messages at the vehicle: any
    well-formed command would be obeyed, by design): it keeps flying and answering."""
    packets = 5000
    result = run_fuzz(box_plan, tmp_path / "flight", packets, 2000.0, seed=2, signing=False)
    _check(result, packets)
    assert result.dropped["bad_crc"] > 0 and result.dropped["unknown_message"] > 0


def test_every_handler_survives_random_fields(tmp_path, box_plan):
    """Every message the vehicle handles, 300 times with random fields (NaN, infinities,
    extremes), addressed to it, plus random uploads completed in order (random items the
    replay must read or refuse): no handler fails, each upload is answered."""
    vehicle = sitl_vehicle.SitlVehicle(box_plan, tmp_path / "flight", SitlOptions(
        settings=FAST, listen=f"udpin:127.0.0.1:{free_port()}", home=HOME))
    fuzzer = Fuzzer(3)
    parse = mavlink.MAVLink(None, 0, 0)
    parse.robust_parsing = True
    commands = (16, 17, 19, 20, 21, 22, 115, 178, 195, 201, 205, 1000, 2000)
    try:
        for name in sorted(vehicle.handlers):
            for _ in range(300):
                extra = {"command": fuzzer.rng.choice(_READ_ONLY_COMMANDS + _STATE_COMMANDS)} \
                    if name.startswith("COMMAND") else {}
                vehicle.handle(_decoded(parse, fuzzer.message(fuzzer.by_name[name], True,
                                                              **extra)))
        vehicle.protocol.upload = None  # (the random MISSION_COUNTs above may have left one open)
        acks = 0
        for n in range(60):
            count = 1 + n % 5
            addressed = {"source": (255, 190), "mission_type": 0, "target_system": 1,
                         "target_component": 1}
            vehicle.handle(_decoded(parse, fuzzer.message(
                fuzzer.by_name["MISSION_COUNT"], True, count=count, **addressed)))
            for seq in range(count):
                kind = "MISSION_ITEM_INT" if seq % 2 else "MISSION_ITEM"
                before = vehicle.radio.sent["MISSION_ACK"]
                vehicle.handle(_decoded(parse, fuzzer.message(
                    fuzzer.by_name[kind], True, seq=seq, command=fuzzer.rng.choice(commands),
                    frame=fuzzer.rng.choice((0, 2, 3, 6, 10)), **addressed)))
                if vehicle.radio.sent["MISSION_ACK"] > before:
                    acks += 1
                    break
        assert acks == 60  # every upload ended with an answer (accepted or refused)
    finally:
        vehicle.close()
    assert vehicle.radio.stats["handler_errors"] == 0
    assert vehicle.radio.stats["send_errors"] == 0


def _decoded(parse: mavlink.MAVLink, packet: bytes):
    (msg,) = parse.parse_buffer(packet)
    return msg


def test_peers_are_bounded_and_the_ground_station_kept():
    """A flood from many addresses: the vehicle sends to at most MAX_PEERS of them, and
    addresses that sent only badly signed packets never displace one that sent valid ones."""
    link = sitl_link.MavlinkLink(f"udpin:127.0.0.1:{free_port()}")
    try:
        gcs = ("127.0.0.1", 1)
        link.heard(gcs)
        for port in range(1000, 1500):
            link.heard(("127.0.0.1", port), valid=False)
            assert len(link.peers) <= sc.MAX_PEERS and gcs in link.peers
        for port in range(2000, 2100):  # valid newcomers take the oldest places
            link.heard(("127.0.0.1", port))
        assert len(link.peers) == sc.MAX_PEERS and gcs not in link.peers
    finally:
        link.close()


def test_fuzzer_is_seeded():
    a = Fuzzer(7, [b"\xfd" + bytes(40)], True).datagrams(200)
    b = Fuzzer(7, [b"\xfd" + bytes(40)], True).datagrams(200)
    assert a == b and {k for k, _ in a} == set(KINDS + SIGNED_KINDS)
