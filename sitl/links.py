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
        return msgs if msgs is not None else []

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

    def __init__(self, system_id: int = 1, component_id: int = AUTOPILOT_COMPONENT_ID):
        self.url = "memory"
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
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

    def deliver(self, msg, system_id: int = 255, component_id: int = 190) -> None:
        """Queue ``msg`` as sent by ``(system_id, component_id)``."""
        mav = self._peers.get((system_id, component_id))
        if mav is None:
            mav = self._peers[(system_id, component_id)] = mavlink.MAVLink(None, system_id, component_id)
        parser = mavlink.MAVLink(None)
        self.inbox.extend(parser.parse_buffer(bytearray(msg.pack(mav))) or [])

    def read(self) -> list:
        msgs = list(self.inbox)
        self.inbox.clear()
        return msgs

    def close(self) -> None:
        self.closed = True
