"""The MAVLink edge: one small transport interface plus PX4 conventions.

The runtime talks to the autopilot only through :class:`Transport` (async
``recv`` / ``send`` of pymavlink message objects, ``close``), so a DDS or any
other link can be added without touching the control code (INTERFACES §1).
Two implementations:

- :class:`PymavlinkTransport`: a pymavlink connection (``udpin``,
  ``udpout``, ``tcp``, ``tcpin``, serial) driven by the asyncio loop through
  ``loop.add_reader`` on its file descriptor (no threads, no polling).
- :func:`memory_pair`: two connected in-memory ends for tests. Messages are
  really packed and parsed (MAVLink 2 wire format), so float32 rounding, NaN
  and the header's system/component ids behave as on a socket.

Either can record a telemetry log (``tlog``: each packet prefixed by its
big-endian 64-bit UNIX time in microseconds, the MAVProxy/QGroundControl
format) of all traffic in both directions.

Also here, shared by the companion, the injection tools and the SITL (which
imports them; the companion never imports the SITL):

- PX4 flight modes in ``HEARTBEAT.custom_mode = main << 16 | sub << 24``;
- PX4's bytewise parameter encoding of integers in the float field;
- connection URLs in both the pymavlink (``udpin:host:port``) and the MAVSDK
  (``udpin://host:port``) spelling.

Importing this module selects MAVLink 2 with the ``common`` dialect for
pymavlink (sets ``MAVLINK20=1`` before ``mavutil`` is imported).
"""

from __future__ import annotations

import asyncio
import os
import struct
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

os.environ["MAVLINK20"] = "1"  # before pymavlink.mavutil: MAVLink 2 framing and dialects

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from .signing import sign_frame as _sign_frame, verify as _verify  # noqa: E402

mavutil.set_dialect("common")

MAVLink_message = mavlink.MAVLink_message

try:  # the CRC pymavlink itself uses when fastcrc is installed (a pymavlink dependency)
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except ImportError:  # pragma: no cover - pure-Python fallback
    def _mcrf4xx(data: bytes, crc: int = 0xFFFF) -> int:
        c = mavlink.x25crc(data)
        return c.crc

# --------------------------------------------------------------------------- ids
AUTOPILOT_COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1          # 1
ONBOARD_COMPONENT_ID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER      # 191
GCS_SYSTEM_ID = 255
DEFAULT_VEHICLE_SYSTEM_ID = 1

# --------------------------------------------------------------------------- PX4 modes
PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_ACRO = 5
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_STABILIZED = 7
PX4_AUTO_READY = 1
PX4_AUTO_TAKEOFF = 2
PX4_AUTO_LOITER = 3
PX4_AUTO_MISSION = 4
PX4_AUTO_RTL = 5
PX4_AUTO_LAND = 6

_MAIN_NAMES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
               7: "STABILIZED", 8: "RATTITUDE"}
_AUTO_NAMES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND",
               8: "FOLLOW_TARGET", 9: "PRECLAND"}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 ``custom_mode`` of a main/sub mode pair (``main << 16 | sub << 24``)."""
    return (int(main) & 0xFF) << 16 | (int(sub) & 0xFF) << 24


def px4_mode(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 ``custom_mode``."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


def px4_mode_name(custom_mode: int) -> str:
    """Readable name, e.g. ``OFFBOARD``, ``AUTO_LOITER`` (MAVSDK calls that HOLD)."""
    main, sub = px4_mode(custom_mode)
    name = _MAIN_NAMES.get(main, f"MAIN{main}")
    if main == PX4_MAIN_AUTO:
        name += "_" + _AUTO_NAMES.get(sub, f"SUB{sub}")
    return name


PX4_MODE_OFFBOARD = px4_custom_mode(PX4_MAIN_OFFBOARD)
PX4_MODE_HOLD = px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER)
PX4_MODE_LAND = px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_LAND)
PX4_MODE_TAKEOFF = px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF)
PX4_MODE_POSCTL = px4_custom_mode(PX4_MAIN_POSCTL)

DO_SET_MODE_BASE = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
"""``DO_SET_MODE`` param1 as MAVSDK/QGroundControl send it (129, INTERFACES §1)."""


def is_armed(heartbeat) -> bool:
    return bool(heartbeat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


# --------------------------------------------------------------------------- parameters
def encode_param_int(value: int) -> float:
    """PX4's bytewise encoding: the int32's four bytes reinterpreted as the float field."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def decode_param_int(value: float) -> int:
    return struct.unpack("<i", struct.pack("<f", float(value)))[0]


def param_id_str(param_id) -> str:
    """PARAM_* ``param_id`` (16 chars, NUL-padded, str or bytes) as a plain string."""
    if isinstance(param_id, (bytes, bytearray)):
        param_id = param_id.decode("ascii", errors="replace")
    return param_id.split("\x00", 1)[0]


# --------------------------------------------------------------------------- URLs
@dataclass(frozen=True)
class LinkUrl:
    """A parsed connection URL; ``kind`` is udpin, udpout, tcp, tcpin or serial."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 57600

    def pymavlink(self) -> str:
        """``device`` argument of ``mavutil.mavlink_connection`` (serial: the device path)."""
        if self.kind == "serial":
            return self.device
        return f"{self.kind}:{self.host}:{self.port}"

    def mavsdk(self) -> str:
        """The same endpoint in MAVSDK's URL spelling."""
        if self.kind == "serial":
            return f"serial://{self.device}:{self.baud}"
        kind = "tcpout" if self.kind == "tcp" else self.kind
        return f"{kind}://{self.host}:{self.port}"

    def __str__(self) -> str:
        return self.pymavlink() if self.kind != "serial" else f"serial:{self.device}:{self.baud}"


_URL_KINDS = {"udpin": "udpin", "udpout": "udpout", "udp": "udpin", "tcp": "tcp", "tcpout": "tcp",
              "tcpin": "tcpin", "serial": "serial"}


def parse_url(url: str) -> LinkUrl:
    """Parse ``udpin:H:P``, ``udpin://H:P``, ``udp://:P`` (listen, as MAVSDK), ``udpout:H:P``,
    ``tcp:H:P`` / ``tcpout://H:P``, ``tcpin:H:P``, ``serial:///dev/ttyX:BAUD``, ``/dev/ttyX[:BAUD]``.

    Raises ``ValueError`` with a one-line explanation.
    """
    text = str(url).strip()
    if text.startswith("/dev/") or text.startswith("COM"):
        text = "serial://" + text
    if "://" in text:
        scheme, rest = text.split("://", 1)
    elif ":" in text:
        scheme, rest = text.split(":", 1)
    else:
        raise ValueError(f"bad connection URL {url!r}: expected e.g. udpin:0.0.0.0:14540, "
                         f"udpout:127.0.0.1:14540, tcp:127.0.0.1:5760 or serial:///dev/ttyUSB0:921600")
    scheme = scheme.lower()
    if scheme not in _URL_KINDS:
        raise ValueError(f"bad connection URL {url!r}: unknown scheme {scheme!r} "
                         f"(allowed: {', '.join(sorted(_URL_KINDS))})")
    kind = _URL_KINDS[scheme]
    if kind == "serial":
        dev, _, baud = rest.rpartition(":")
        if not dev or not baud.isdigit():
            dev, baud = rest, "57600"
        if not dev:
            raise ValueError(f"bad connection URL {url!r}: missing serial device")
        return LinkUrl("serial", device=dev, baud=int(baud))
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"bad connection URL {url!r}: expected HOST:PORT with a port 0..65535")
    if not host:
        host = "0.0.0.0" if kind in ("udpin", "tcpin") else "127.0.0.1"
    if kind in ("udpout", "tcp") and int(port) == 0:
        raise ValueError(f"bad connection URL {url!r}: an outgoing link needs a port > 0")
    return LinkUrl(kind, host=host, port=int(port))


def open_mavlink(url: str | LinkUrl, *, source_system: int, source_component: int, retries: int = 3):
    """Open a (synchronous) pymavlink connection, MAVLink 2, robust parsing.

    ``retries``: TCP client connection attempts, one second apart. Raises ``OSError``.
    """
    link = url if isinstance(url, LinkUrl) else parse_url(url)
    conn = mavutil.mavlink_connection(link.pymavlink(), baud=link.baud, source_system=source_system,
                                      source_component=source_component, robust_parsing=True,
                                      autoreconnect=False, retries=max(1, int(retries)))
    conn.mav.robust_parsing = True
    return conn


def bound_port(conn) -> int:
    """Local port of a pymavlink UDP/TCP connection (e.g. after binding port 0)."""
    sock = getattr(conn, "port", None)
    return int(sock.getsockname()[1]) if hasattr(sock, "getsockname") else 0


# --------------------------------------------------------------------------- fast codec
_HDR2 = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_MAGIC2 = 0xFD


class _MsgInfo:
    """Wire layout of one message type (from pymavlink's generated class)."""

    __slots__ = ("cls", "msgid", "extra", "unpacker", "size", "wire", "fields", "simple", "packable")

    def __init__(self, cls):
        self.cls = cls
        self.msgid = cls.id
        self.extra = bytes([cls.crc_extra])
        self.unpacker = cls.unpacker
        self.size = cls.unpacker.size
        lengths = list(cls.lengths)            # wire order
        starts = [sum(lengths[:k]) for k in range(len(lengths))]
        arrays = list(cls.array_lengths)
        chars = [t.startswith("char") for t in cls.fieldtypes]
        self.packable = not any(chars)         # char arrays: left to pymavlink
        # fieldnames order: (name, start in the unpacked tuple, array length or 0)
        # (lengths, array_lengths are in wire order; orders[i] is the wire index of fieldnames[i])
        self.fields = tuple((name, starts[cls.orders[i]], arrays[cls.orders[i]])
                            for i, name in enumerate(cls.fieldnames))
        self.simple = all(n == 0 for _, _, n in self.fields)
        self.wire = tuple(zip(cls.ordered_fieldnames, arrays))


_INFO: dict = {}

DROPPED = object()
"""What :meth:`FastCodec.decode` returns for a frame that signing rejects (already counted)."""


def _info(cls) -> _MsgInfo:
    info = _INFO.get(cls)
    if info is None:
        info = _INFO[cls] = _MsgInfo(cls)
    return info


class FastCodec:
    """MAVLink 2 framing with ``struct`` and the C CRC, for the per-sample messages.

    pymavlink builds a header object, a CRC object and byte arrays for every
    message it packs, and parses byte by byte; at 500 Hz that is most of a
    MAVLink endpoint's time. This codec produces the same bytes
    (:meth:`pack`: payload truncated as MAVLink 2 requires, the connection's
    sequence number, system and component ids) and decodes a datagram that
    holds exactly one unsigned MAVLink 2 frame of a known type into the same
    pymavlink message object (:meth:`decode`; ``None`` for anything else, which
    the caller hands to pymavlink). Types with ``char`` fields are left to
    pymavlink.

    Signing (:mod:`pmrac_mav.link.signing`, state in ``mav.signing``, shared
    with pymavlink's own packing and parsing): with a key, :meth:`pack` signs
    every frame and :meth:`decode` verifies signed frames (signature, then
    timestamp per stream) and returns :data:`DROPPED` for an unsigned, badly
    signed or replayed frame (counted in ``mav.signing_stats``).
    """

    def __init__(self, mav, decode_ids=None):
        self.mav = mav
        ids = decode_ids if decode_ids is not None else ()
        self._decode = {i: _info(mavlink.mavlink_map[i]) for i in ids if i in mavlink.mavlink_map}
        self._header = mavlink.MAVLink_header

    def pack_values(self, info: _MsgInfo, values) -> bytes:
        """Frame a payload given as the wire-order values (arrays flattened)."""
        mav = self.mav
        payload = info.unpacker.pack(*values)
        body = payload.rstrip(b"\x00") or payload[:1]
        msgid = info.msgid
        signing = mav.signing
        signed = signing.sign_outgoing
        hdr = _HDR2.pack(_MAGIC2, len(body), 1 if signed else 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                         msgid & 0xFFFF, msgid >> 16)
        mav.seq = (mav.seq + 1) & 0xFF
        frame = hdr + body
        frame += _CRC.pack(_mcrf4xx(frame[1:] + info.extra, 0xFFFF))
        if signed:
            return _sign_frame(mav, frame)
        return frame

    def pack(self, msg) -> bytes:
        """The wire bytes of a pymavlink message (and the sequence number advanced)."""
        mav = self.mav
        info = _INFO.get(type(msg)) or _info(type(msg))
        if not info.packable:
            raw = msg.pack(mav)  # pymavlink signs too when signing is on
            mav.seq = (mav.seq + 1) & 0xFF
            return raw
        vals = []
        for name, n in info.wire:
            v = getattr(msg, name)
            if n:
                vals.extend(v[:n])
            else:
                vals.append(v)
        return self.pack_values(info, vals)

    def decode(self, data):
        """The message in ``data`` (one whole datagram); None if it is not a single valid MAVLink 2
        frame of a type this codec decodes (the caller hands it to pymavlink); :data:`DROPPED` if
        signing is on and the frame is unsigned, badly signed or replayed (counted)."""
        n = len(data)
        if n < 12 or data[0] != _MAGIC2:
            return None
        flags = data[2]
        plen = data[1]
        mav = self.mav
        key = mav.signing.secret_key
        if flags == 0:
            if n != plen + 12:
                return None
            end = n
        elif flags == 1 and key is not None:
            if n != plen + 25:
                return None
            end = n - 13
        else:
            return None
        msgid = data[7] | data[8] << 8 | data[9] << 16
        info = self._decode.get(msgid)
        if info is None:
            return None
        crc = data[end - 2] | data[end - 1] << 8
        if _mcrf4xx(bytes(data[1:end - 2]) + info.extra, 0xFFFF) != crc:
            return None
        if key is not None:
            if flags == 0:
                if msgid not in mav.signing_allowed_ids:
                    mav.signing_stats.unsigned += 1
                    return DROPPED
                mav.signing_stats.unsigned_allowed += 1
            elif not _verify(mav, data, data[5], data[6]):
                return DROPPED
        n = end
        payload = data[10:n - 2]
        if plen < info.size:
            payload = bytes(payload) + bytes(info.size - plen)
        t = info.unpacker.unpack(payload[:info.size])
        cls = info.cls
        m = cls.__new__(cls)
        d = m.__dict__
        if info.simple:
            for name, i, _ in info.fields:
                d[name] = t[i]
        else:
            for name, i, k in info.fields:
                d[name] = list(t[i:i + k]) if k else t[i]
        d["_fieldnames"] = cls.fieldnames
        d["_type"] = cls.msgname
        d["_signed"] = flags == 1
        d["_link_id"] = data[n] if flags == 1 else None
        d["_instances"] = None
        d["_instance_field"] = cls.instance_field
        d["_instance_offset"] = cls.instance_offset
        d["_msgbuf"] = bytearray(data)
        d["_payload"] = data[10:n - 2]
        d["_crc"] = crc
        d["_header"] = self._header(info.msgid, flags, 0, plen, data[4], data[5], data[6])
        return m


FAST_TELEMETRY_IDS = (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                      mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
                      mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                      mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
                      mavlink.MAVLINK_MSG_ID_SYS_STATUS, mavlink.MAVLINK_MSG_ID_HEARTBEAT)
"""What an autopilot streams: decoded by :class:`FastCodec` on the companion side."""
FAST_SETPOINT_IDS = (mavlink.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET, mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET,
                     mavlink.MAVLINK_MSG_ID_HEARTBEAT)
"""What a companion streams: decoded by :class:`FastCodec` on the SITL side."""


def attach_codec(conn, decode_ids=()) -> FastCodec:
    """A :class:`FastCodec` on a pymavlink connection (kept as ``conn.fast_codec``)."""
    codec = FastCodec(conn.mav, decode_ids)
    conn.fast_codec = codec
    return codec


def read_messages(conn) -> list | None:
    """All messages that can be read from ``conn`` now without blocking (robust parsing).

    Returns ``None`` when a TCP client connection reached end of file. A TCP
    server (``tcpin``) whose client left goes back to listening.
    """
    out = []
    if isinstance(conn, mavutil.mavudp):
        codec = getattr(conn, "fast_codec", None)
        for _ in range(256):  # one datagram per read; bounded so a flood cannot starve the loop
            data = conn.recv()
            if not data:
                break
            m = codec.decode(data) if codec is not None else None
            if m is DROPPED:
                continue
            if m is not None:
                out.append(m)
            else:
                out.extend(_parse(conn, data))
        return out
    if isinstance(conn, (mavutil.mavtcp, mavutil.mavtcpin)):
        return _read_tcp(conn)
    data = conn.recv(4096)  # serial and others: whatever is there
    return _parse(conn, data) if data else out


def _read_tcp(conn) -> list | None:
    """Read a TCP link on its socket directly (pymavlink cannot tell 'no data' from EOF)."""
    import socket

    if isinstance(conn, mavutil.mavtcpin) and conn.port is None:
        try:
            sock, _ = conn.listen.accept()
        except (BlockingIOError, InterruptedError, OSError):
            return []
        sock.setblocking(False)
        sock.setsockopt(socket.SOL_TCP, socket.TCP_NODELAY, 1)
        conn.port = sock
        conn.fd = sock.fileno()
    if conn.port is None:
        return None
    try:
        data = conn.port.recv(65536)
    except (BlockingIOError, InterruptedError):
        return []
    except OSError:
        data = b""
    if data:
        return _parse(conn, data)
    if isinstance(conn, mavutil.mavtcpin):  # our client left: listen for the next one
        conn.port.close()
        conn.port = None
        conn.fd = conn.listen.fileno()
        return []
    return None  # the server closed the connection


def _parse(conn, data) -> list:
    msgs = conn.mav.parse_buffer(bytearray(data.encode("latin-1") if isinstance(data, str) else data))
    return [m for m in (msgs or ()) if m.get_type() != "BAD_DATA"]


def connection_fd(conn) -> int:
    """The file descriptor to wait on (changes for a TCP server once a client connects)."""
    fd = getattr(conn, "fd", None)
    return int(fd) if fd is not None else conn.port.fileno()


# --------------------------------------------------------------------------- tlog
class Tlog:
    """Telemetry log writer: ``>Q`` UNIX time (us) then the raw packet, for every packet."""

    FLUSH_EVERY_S = 0.5

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = self.path.open("wb")
        self._last_flush = time.monotonic()
        self.packets = 0

    def write(self, packet: bytes, unix_s: float | None = None) -> None:
        if self._fh is None:
            return
        t_us = int((time.time() if unix_s is None else unix_s) * 1e6)
        self._fh.write(struct.pack(">Q", t_us) + bytes(packet))
        self.packets += 1
        now = time.monotonic()
        if now - self._last_flush > self.FLUSH_EVERY_S:
            self._fh.flush()
            self._last_flush = now

    def close(self) -> None:
        if self._fh is not None:
            self._fh.flush()
            self._fh.close()
            self._fh = None


# --------------------------------------------------------------------------- transports
class TransportClosed(ConnectionError):
    """The link is closed (by us or, for stream links, by the peer)."""


class Transport:
    """Async MAVLink link: the only thing the runtime needs from the outside world.

    ``recv()`` returns the next decoded message (with ``t_rx_s``, the
    ``time.perf_counter()`` of its arrival, as an attribute), ``send(msg)``
    packs a pymavlink message with this end's system/component id and sequence
    number. ``close()`` is idempotent; ``recv`` then raises :class:`TransportClosed`.
    """

    prefers_receiver = False
    """True if handing messages to a callback (:meth:`set_receiver`) saves work over ``recv``."""

    def __init__(self, *, source_system: int, source_component: int, tlog: str | Path | None = None):
        self.source_system = int(source_system)
        self.source_component = int(source_component)
        self.tlog = Tlog(tlog) if tlog is not None else None
        self.sent = 0
        self.received = 0
        self._queue: asyncio.Queue | None = None
        self._closed = False
        self._receiver: Callable | None = None
        self._signing: tuple | None = None
        self.signing_stats = None
        """:class:`~pmrac_mav.link.signing.SigningStats` once signing is enabled and the link open."""

    def enable_signing(self, key: bytes | None, *, link_id: int = 0, allow_unsigned=()) -> None:
        """MAVLink 2 signing on this link (:mod:`pmrac_mav.link.signing`); ``None``: unsigned.
        Takes effect at :meth:`open` (at once if already open)."""
        self._signing = None if key is None else (bytes(key), int(link_id), tuple(allow_unsigned))
        mav = self._signing_mav()
        if mav is not None and self._signing is not None:
            self._apply_signing(mav)

    def _signing_mav(self):
        return None

    def _apply_signing(self, mav) -> None:
        from .signing import enable_signing

        key, link_id, allow = self._signing
        self.signing_stats = enable_signing(mav, key, link_id=link_id, allow_unsigned=allow)

    def set_receiver(self, callback: Callable | None) -> None:
        """Hand each received message to ``callback(msg)`` as it arrives, instead of queueing it for
        :meth:`recv` (``callback(None)``: the link closed); ``None`` goes back to queueing. Messages
        queued before are not replayed: drain them with :meth:`recv_nowait` first."""
        self._receiver = callback

    # -- to implement --------------------------------------------------------
    async def open(self) -> None:
        """Start the link (bind / connect); construction does no I/O."""
        self._ensure_queue()

    def _write(self, packet: bytes) -> None:
        raise NotImplementedError

    def _pack(self, msg) -> bytes:
        raise NotImplementedError

    # -- common --------------------------------------------------------------
    def _ensure_queue(self) -> asyncio.Queue:
        if self._queue is None:
            self._queue = asyncio.Queue()
        return self._queue

    def _deliver(self, msgs, t_rx_s: float) -> None:
        q = self._ensure_queue()
        for m in msgs:
            m.t_rx_s = t_rx_s
            self.received += 1
            if self.tlog is not None:
                self.tlog.write(m.get_msgbuf())
            receiver = self._receiver
            if receiver is not None:
                receiver(m)
            else:
                q.put_nowait(m)

    async def recv(self):
        q = self._ensure_queue()
        if self._closed and q.empty():
            raise TransportClosed("transport closed")
        msg = await q.get()
        if msg is None:
            q.put_nowait(None)  # wake other readers too
            raise TransportClosed("transport closed")
        return msg

    def recv_nowait(self):
        """The next queued message or ``None`` (no waiting)."""
        q = self._ensure_queue()
        if q.empty():
            return None
        msg = q.get_nowait()
        if msg is None:
            q.put_nowait(None)
            raise TransportClosed("transport closed")
        return msg

    async def send(self, msg) -> None:
        self.send_nowait(msg)

    def send_nowait(self, msg) -> None:
        if self._closed:
            raise TransportClosed("transport closed")
        packet = self._pack(msg)
        self._write(packet)
        self.sent += 1
        if self.tlog is not None:
            self.tlog.write(packet)

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._ensure_queue().put_nowait(None)
        if self._receiver is not None:
            self._receiver(None)
        if self.tlog is not None:
            self.tlog.close()

    @property
    def closed(self) -> bool:
        return self._closed

    async def __aenter__(self):
        await self.open()
        return self

    async def __aexit__(self, *exc):
        await self.close()


class PymavlinkTransport(Transport):
    """A pymavlink connection on the asyncio loop (udpin/udpout/tcp/tcpin/serial).

    Frames are packed, and single-frame UDP datagrams of the telemetry streams
    decoded, by :class:`FastCodec` (the same bytes and message objects as
    pymavlink, a fraction of the time); ``t_rx_s`` is taken before the datagram
    is read, so latencies measured from it include reading and decoding.
    """

    prefers_receiver = True

    def __init__(self, url: str | LinkUrl, *, source_system: int = DEFAULT_VEHICLE_SYSTEM_ID,
                 source_component: int = ONBOARD_COMPONENT_ID, tlog: str | Path | None = None,
                 connect_timeout_s: float = 10.0):
        super().__init__(source_system=source_system, source_component=source_component, tlog=tlog)
        self.url = url if isinstance(url, LinkUrl) else parse_url(url)
        self.connect_timeout_s = float(connect_timeout_s)
        self.conn = None
        self._codec: FastCodec | None = None
        self._fd: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._peer = None
        self._udp = False
        self.foreign_datagrams = 0
        """UDP datagrams dropped because they came from another address than the locked peer."""

    @property
    def peer(self):
        """The address :meth:`lock_peer` locked onto (None before / on stream links)."""
        return self._peer

    async def open(self) -> None:
        self._ensure_queue()
        if self.conn is not None:
            return
        self._loop = asyncio.get_running_loop()
        try:
            if self.url.kind == "tcp":  # connecting may block (retries): keep the loop free
                self.conn = await asyncio.to_thread(open_mavlink, self.url, source_system=self.source_system,
                                                    source_component=self.source_component,
                                                    retries=self.connect_timeout_s)
            else:
                self.conn = open_mavlink(self.url, source_system=self.source_system,
                                         source_component=self.source_component)
        except OSError as exc:
            raise TransportClosed(f"cannot open {self.url}: {exc.strerror or exc}") from None
        self._codec = attach_codec(self.conn, FAST_TELEMETRY_IDS)
        self._udp = isinstance(self.conn, mavutil.mavudp)
        if self._signing is not None:
            self._apply_signing(self.conn.mav)
        self._attach()

    def _signing_mav(self):
        return self.conn.mav if self.conn is not None else None

    @property
    def local_port(self) -> int:
        return bound_port(self.conn) if self.conn is not None else 0

    def _attach(self) -> None:
        self._fd = connection_fd(self.conn)
        self._loop.add_reader(self._fd, self._on_readable)

    def lock_peer(self, addr) -> None:
        """Talk only to ``addr`` from now on (UDP): datagrams from any other address are dropped
        (counted in ``foreign_datagrams``) and everything is sent to it alone. pymavlink's own UDP
        server sends every packet to every address it ever heard from, so 300 junk senders turn
        one setpoint into 300 datagrams; this is the companion's defence. No effect on stream links."""
        if addr is None or self._peer is not None or not isinstance(self.conn, mavutil.mavudp):
            return
        self._peer = addr
        if self.conn.udp_server:
            self.conn.clients = {addr}
            self.conn.clients_last_alive = {addr: time.time()}

    def _read_udp(self) -> list:
        conn = self.conn
        sock = conn.port
        codec = self._codec
        peer = self._peer
        out = []
        for _ in range(256):  # bounded so a flood cannot starve the loop
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable from an earlier send
                break
            if peer is not None and addr != peer:
                self.foreign_datagrams += 1
                continue
            m = codec.decode(data)
            if m is DROPPED:
                continue
            msgs = [m] if m is not None else _parse(conn, data)
            if not msgs:
                continue
            if peer is None and conn.udp_server and addr not in conn.clients and len(conn.clients) < 16:
                conn.clients.add(addr)  # before the lock: answer (heartbeats) whoever speaks MAVLink
                conn.clients_last_alive[addr] = time.time()
            for m in msgs:
                m.src_addr = addr
            out.extend(msgs)
        return out

    def _on_readable(self) -> None:
        t_rx = time.perf_counter()
        msgs = self._read_udp() if self._udp else read_messages(self.conn)
        if msgs is None:  # stream peer went away
            self._detach()
            self._closed = True
            self._ensure_queue().put_nowait(None)
            if self._receiver is not None:
                self._receiver(None)
            return
        if connection_fd(self.conn) != self._fd:  # TCP server: accepted / lost a client
            self._detach()
            self._attach()
        if msgs:
            self._deliver(msgs, t_rx)

    def _pack(self, msg) -> bytes:
        return self._codec.pack(msg)

    def _write(self, packet: bytes) -> None:
        conn = self.conn
        if conn is None:
            raise TransportClosed("transport not open")
        if self._peer is not None and conn.udp_server:
            try:
                conn.port.sendto(packet, self._peer)
            except OSError:
                pass  # as pymavlink: a UDP send error is a lost datagram, not a dead link
            return
        conn.write(packet)

    def _detach(self) -> None:
        if self._fd is not None and self._loop is not None:
            try:
                self._loop.remove_reader(self._fd)
            except (ValueError, RuntimeError):
                pass
        self._fd = None

    async def close(self) -> None:
        if self._closed and self.conn is None:
            return
        self._detach()
        if self.conn is not None:
            try:
                self.conn.close()
            except OSError:
                pass
            self.conn = None
        await super().close()


class MemoryTransport(Transport):
    """One end of an in-memory link (see :func:`memory_pair`)."""

    def __init__(self, *, source_system: int, source_component: int, tlog: str | Path | None = None):
        super().__init__(source_system=source_system, source_component=source_component, tlog=tlog)
        self.mav = mavlink.MAVLink(None, srcSystem=self.source_system, srcComponent=self.source_component)
        self.mav.robust_parsing = True
        self._parser = self.mav  # one MAVLink object packs and parses, as on a pymavlink connection
        self.peer: MemoryTransport | None = None
        self.filter: Callable[[bytes], bool] | None = None
        """Optional test hook on packets *leaving* this end: return False to drop one."""

    def _signing_mav(self):
        return self.mav

    def _pack(self, msg) -> bytes:
        return msg.pack(self.mav)

    def _write(self, packet: bytes) -> None:
        if self.filter is not None and not self.filter(packet):
            return
        if self.peer is not None and not self.peer._closed:
            self.peer.feed(packet)

    def feed(self, packet: bytes) -> None:
        """Deliver raw bytes to this end as if they arrived on the wire."""
        msgs = self._parser.parse_buffer(bytearray(packet)) or []
        self._deliver([m for m in msgs if m.get_type() != "BAD_DATA"], time.perf_counter())


def memory_pair(a: tuple[int, int] = (DEFAULT_VEHICLE_SYSTEM_ID, AUTOPILOT_COMPONENT_ID),
                b: tuple[int, int] = (DEFAULT_VEHICLE_SYSTEM_ID, ONBOARD_COMPONENT_ID),
                *, tlog_a=None, tlog_b=None) -> tuple[MemoryTransport, MemoryTransport]:
    """Two connected in-memory ends with (system, component) ids ``a`` and ``b``."""
    ta = MemoryTransport(source_system=a[0], source_component=a[1], tlog=tlog_a)
    tb = MemoryTransport(source_system=b[0], source_component=b[1], tlog=tlog_b)
    ta.peer, tb.peer = tb, ta
    return ta, tb


def packer(system_id: int, component_id: int) -> Callable[[object], bytes]:
    """A function packing messages as ``(system_id, component_id)`` (e.g. to forge a foreign sender)."""
    mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    return lambda msg: msg.pack(mav)


def new_message(name: str, *args, **kwargs):
    """``new_message("HEARTBEAT", ...)`` -> ``mavlink.MAVLink_heartbeat_message(...)``."""
    cls = getattr(mavlink, f"MAVLink_{name.lower()}_message")
    return cls(*args, **kwargs)


def monotonic_s() -> float:
    return time.monotonic()


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that was free a moment ago (for tests and tools that need a fixed URL)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])
