"""The SITL vehicle's MAVLink link: the UDP socket, MAVLink 2 signing, and the vehicle's two
MAVLink endpoints on it (``Radio``: parsing, sending, counting).

Link (``listen``)
    ``udpin:HOST:PORT`` (default ``udpin:127.0.0.1:14550``): the vehicle binds there and
    answers every peer it has heard from (MAVProxy ``--master=udpout:127.0.0.1:14550``, a
    pymavlink ``udpout:`` connection). ``udpout:HOST:PORT``: the vehicle sends to a ground
    station listening there (QGroundControl listens on UDP 14550, so with QGC running use
    ``udpout:127.0.0.1:14550``). Loopback is the default; any other address is taken because
    it was asked for, with a warning (anyone on that network can command the vehicle; use
    signing). A port already bound raises InputError.

Signing
    With a 32-byte key, every message the vehicle sends is signed and only correctly signed
    messages are accepted (unsigned or wrongly signed ones, MAVLink 1 included, are counted
    and dropped). Replays are refused: a signed packet must be newer than the last one of its
    stream (link id, system, component), and a stream the vehicle has not heard yet must
    start at most a minute behind its clock (the MAVLink signing rules). The signature is
    checked before any of that state is touched (pymavlink's own check records the timestamp
    of a forged packet first, which lets one forged packet lock a ground station out; see
    ``SignedMAVLink``), so forged, tampered and replayed packets change nothing. Not covered: a
    packet captured less than a minute before the vehicle started, from a stream it has not
    heard since, is accepted once (the spec's window); without a key anyone who reaches the
    port commands the vehicle. :func:`read_signing_key` reads the CLI's key file: 64 hex
    digits; or exactly 32 bytes (not ending in a newline) as the raw key; or else a
    passphrase (the file's text without its trailing newline) hashed with SHA-256, as
    MAVProxy's ``signing setup PASSPHRASE`` does.

Datagrams
    Each UDP datagram is parsed on its own (a truncated packet cannot swallow the next one);
    bad prefixes, bad CRCs, truncated and unknown messages, bad signatures and messages for
    other targets are counted (``Radio.stats``, and in captures.json) and dropped. The peers
    the vehicle sends to are at most ``MAX_PEERS`` addresses (a sender of only badly signed
    packets never displaces a valid one); the socket asks for a ``RECEIVE_BUFFER_BYTES``
    receive buffer, so a burst waits rather than pushing the ground station's packets out.
"""

from __future__ import annotations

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
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from vpsim.core import artifacts
from vpsim.core.errors import InputError
from vpsim.mavlink.constants import (
    AUTOPILOT,
    CAMERA,
    MAX_DATAGRAMS_PER_POLL,
    MAX_PEERS,
    PEER_TIMEOUT_S,
    RECEIVE_BUFFER_BYTES,
    SIGNING_EPOCH,
    SIGNING_NEW_STREAM_LAG,
    SYSTEM_ID,
)

log = logging.getLogger(__name__)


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


class SignedMAVLink(mavlink.MAVLink):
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
        """Whether the signed packet ``msgbuf`` is authentic and new: pymavlink's own
        ``MAVLink.check_signature``, which its parser calls, overridden."""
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


def setup_signing(mav: mavlink.MAVLink, key: bytes, link_id: int) -> None:
    """Sign everything ``mav`` sends and accept only correctly signed messages."""
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.allow_unsigned_callback = lambda _mav, _msg_id: False
    mav.signing.link_id = link_id
    mav.signing.timestamp = int((max(time.time(), SIGNING_EPOCH) - SIGNING_EPOCH) * 100_000)


class Radio:
    """The vehicle's MAVLink endpoints on the link at ``listen`` (bound here, first): the
    autopilot's (``mav``, also the parser of what comes) and the camera's (``camera_mav``),
    both signing with ``signing_key`` when given; the counts of the messages ``received`` and
    ``sent`` by type, of the ``datagrams`` read, and ``stats``: what was dropped or went wrong,
    by kind."""

    def __init__(self, listen: str, signing_key: bytes | None) -> None:
        self.link = MavlinkLink(listen)
        self.mav = SignedMAVLink(self.link, SYSTEM_ID, AUTOPILOT)
        self.camera_mav = SignedMAVLink(self.link, SYSTEM_ID, CAMERA)
        self.mav.robust_parsing = True
        if signing_key is not None:
            setup_signing(self.mav, bytes(signing_key), 1)
            setup_signing(self.camera_mav, bytes(signing_key), 1)
        self.stats: Counter = Counter()
        self.datagrams = 0
        self.received: Counter = Counter()
        self.sent: Counter = Counter()

    def parse(self, data: bytes, addr: tuple) -> list:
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

    def addressed(self, msg) -> int | None:
        """The component a message is for (AUTOPILOT for broadcasts), None if not for us."""
        system = getattr(msg, "target_system", 0)
        component = getattr(msg, "target_component", 0)
        if system not in (0, SYSTEM_ID) or component not in (0, AUTOPILOT, CAMERA):
            self.stats["other_target"] += 1
            return None
        return CAMERA if component == CAMERA else AUTOPILOT

    def send(self, msg, component: int = AUTOPILOT) -> None:
        """Send ``msg`` from ``component`` (an error is logged and counted, never raised)."""
        try:
            (self.camera_mav if component == CAMERA else self.mav).send(msg)
            self.sent[msg.get_type()] += 1
        except Exception:
            log.exception("could not send %s", msg.get_type())
            self.stats["send_errors"] += 1

    def statustext(self, severity: int, text: str) -> None:
        """A STATUSTEXT from the autopilot (at most 50 ASCII characters), logged too."""
        log.info("statustext: %s", text)
        self.send(self.mav.statustext_encode(severity, text.encode("ascii", "replace")[:50]))

    def close(self) -> None:
        self.link.close()
