"""The SITL's MAVLink links: a pymavlink connection (:class:`Link`) or an in-process one
(:class:`MemoryLink`), each with its own sequence numbers and the struct-level codec
(:class:`pmrac_mav.link.transport.FastCodec`) for the per-sample messages.

A link has ``send(msg)``, ``send_values(info, values)`` (a message given as its
wire-order values), ``write(raw)``, ``read()`` and ``close()``; ``fd`` is what
the vehicle loop waits on (None for a memory link).
"""

from __future__ import annotations

import collections

from pmrac_mav.link.transport import (
    AUTOPILOT_COMPONENT_ID, FAST_SETPOINT_IDS, FastCodec, attach_codec, connection_fd, mavlink, open_mavlink,
    read_messages,
)

MAX_PEERS = 3
"""A listening (``udpin``) link sends to at most this many peers: the most recent senders."""


class Link:
    """One MAVLink connection of the vehicle (its own sequence numbers)."""

    def __init__(self, url: str, system_id: int, component_id: int):
        self.url = url
        self.conn = open_mavlink(url, source_system=system_id, source_component=component_id)
        self.codec = attach_codec(self.conn, FAST_SETPOINT_IDS)  # struct-level framing (transport.FastCodec)
        self.closed = False

    @property
    def fd(self) -> int:
        return connection_fd(self.conn)

    @property
    def mav_for_signing(self):
        return self.conn.mav

    @property
    def has_peer(self) -> bool:
        """Anything sent goes somewhere: not a listening (``udpin``) link that has heard no one yet."""
        return not getattr(self.conn, "udp_server", False) or bool(getattr(self.conn, "clients", None))

    def send(self, msg) -> None:
        if not self.closed:
            self.conn.write(self.codec.pack(msg))

    def send_values(self, info, values) -> None:
        """Send a message given as its wire-order values (the per-sample fast path)."""
        if not self.closed:
            self.conn.write(self.codec.pack_values(info, values))

    def write(self, raw: bytes) -> None:
        if not self.closed:
            self.conn.write(raw)

    def read(self) -> list:
        if self.closed:
            return []
        msgs = read_messages(self.conn)
        clients = getattr(self.conn, "clients", None)
        if clients is not None and len(clients) > MAX_PEERS:
            self._trim_peers(clients)
        return msgs if msgs is not None else []

    def _trim_peers(self, clients) -> None:
        """A listening link answers only its MAX_PEERS most recent senders (pymavlink's ``udpin``
        would send everything to every address it ever heard from: junk senders must not
        multiply the traffic)."""
        alive = getattr(self.conn, "clients_last_alive", {})
        keep = sorted(clients, key=lambda a: alive.get(a, 0.0), reverse=True)[:MAX_PEERS]
        for addr in set(clients) - set(keep):
            clients.discard(addr)
            alive.pop(addr, None)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self.conn.close()
            except OSError:
                pass


class MemoryLink:
    """An in-process link (tests, embedding): the same interface as :class:`Link`.

    Messages put with :meth:`deliver` are read by the vehicle; what it sends is
    packed, parsed back and appended to ``outbox`` (so it went through the wire format).
    """

    fd = None
    has_peer = True

    def __init__(self, system_id: int = 1, component_id: int = AUTOPILOT_COMPONENT_ID):
        self.url = "memory"
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._peers: dict[tuple[int, int], object] = {}
        self.inbox: collections.deque = collections.deque()
        self.outbox: collections.deque = collections.deque()
        self.closed = False
        self.codec = FastCodec(self.mav)

    def send(self, msg) -> None:
        if not self.closed:
            self.write(msg.pack(self.mav))

    def send_values(self, info, values) -> None:
        if not self.closed:
            self.write(self.codec.pack_values(info, values))

    def write(self, raw: bytes) -> None:
        self.outbox.extend(m for m in (self._parser.parse_buffer(bytearray(raw)) or [])
                           if m.get_type() != "BAD_DATA")

    @property
    def mav_for_signing(self):
        return self.mav   # signs what the vehicle sends and checks what is delivered

    def peer(self, system_id: int = 255, component_id: int = 190):
        """The pymavlink packer of a peer (a test may enable signing on it)."""
        mav = self._peers.get((system_id, component_id))
        if mav is None:
            mav = self._peers[(system_id, component_id)] = mavlink.MAVLink(None, system_id, component_id)
        return mav

    def deliver(self, msg, system_id: int = 255, component_id: int = 190) -> None:
        """Queue ``msg`` as sent by ``(system_id, component_id)``."""
        self.deliver_raw(msg.pack(self.peer(system_id, component_id)))

    def deliver_raw(self, raw: bytes) -> None:
        """Queue whatever valid frames ``raw`` holds, as the vehicle's parser sees them."""
        self.inbox.extend(m for m in (self.mav.parse_buffer(bytearray(raw)) or []) if m.get_type() != "BAD_DATA")

    def read(self) -> list:
        msgs = list(self.inbox)
        self.inbox.clear()
        return msgs

    def close(self) -> None:
        self.closed = True


# --------------------------------------------------------------------------- signing
UNSIGNED_ALLOWED = ("HEARTBEAT", "RADIO_STATUS")
"""Accepted unsigned while signing is on, as PX4 (``mavlink_sign_control.cpp``: link discovery and
radios that cannot sign); nothing the SITL acts on."""


class SignControl:
    """MAVLink 2 signing of every link of one vehicle, with PX4's ``SETUP_SIGNING`` semantics.

    Signing is on while a key is set (PX4 main: a stored key enables it; there
    is no separate switch). With a key every outgoing frame is signed; an
    incoming frame must carry a good signature and a fresh timestamp (else it
    is dropped and counted, :meth:`counts`), except :data:`UNSIGNED_ALLOWED`.
    The replay windows are shared by all links, as PX4 shares them between its
    instances, so a frame captured on one link cannot be replayed on another.

    ``SETUP_SIGNING`` (:meth:`setup`): without a key, a non-blank key is taken
    (trust on first use, as PX4); with a key the message itself had to pass the
    signature check (an unsigned one never reaches the handler), and then a new
    key replaces the old one and a blank key (all zero, timestamp 0) turns
    signing off. The key lives in memory only (PX4 keeps it on the SD card).
    """

    def __init__(self, key: bytes | None = None):
        from pmrac_mav.link.signing import KEY_LEN, SigningError

        if key is not None and len(bytes(key)) != KEY_LEN:
            raise SigningError(f"a signing key has {KEY_LEN} bytes, got {len(bytes(key))}")
        self.key = bytes(key) if key is not None else None
        self.initial_timestamp: int | None = None
        self._links: list = []
        self._streams: dict = {}
        self._retired = collections.Counter()   # counts of links whose signing was replaced

    @property
    def active(self) -> bool:
        return self.key is not None

    def attach(self, link) -> None:
        self._links.append(link)
        if self.active:
            self._enable(link)

    def _enable(self, link) -> None:
        from pmrac_mav.link.signing import enable_signing

        mav = link.mav_for_signing
        enable_signing(mav, self.key, link_id=self._links.index(link) & 0xFF, allow_unsigned=UNSIGNED_ALLOWED,
                       initial_timestamp=self.initial_timestamp)
        mav.signing.stream_timestamps = self._streams

    def _retire(self, link) -> None:
        from pmrac_mav.link.signing import disable_signing, signing_stats

        stats = signing_stats(link.mav_for_signing)
        if stats is not None:
            self._retired.update(stats.as_dict())
            disable_signing(link.mav_for_signing)

    def setup(self, secret_key, initial_timestamp: int) -> str:
        """Handle a SETUP_SIGNING addressed to this vehicle; returns what happened (for STATUSTEXT)."""
        key = bytes(secret_key)
        blank = initial_timestamp == 0 and not any(key)
        if blank:
            if not self.active:
                return "signing stays off (blank key)"
            for link in self._links:
                self._retire(link)
            self.key = None
            return "signing off (blank key)"
        for link in self._links:
            self._retire(link)
        self.key, self.initial_timestamp = key, int(initial_timestamp)
        self._streams = {}
        for link in self._links:
            self._enable(link)
        return "signing key set (SETUP_SIGNING)"

    def counts(self) -> dict:
        """Signing counters summed over the links (unsigned_dropped, bad_signature, replayed, accepted,
        unsigned_allowed)."""
        from pmrac_mav.link.signing import signing_stats

        total = collections.Counter(self._retired)
        for link in self._links:
            stats = signing_stats(link.mav_for_signing)
            if stats is not None:
                total.update(stats.as_dict())
        return dict(total)
