"""MAVLink 2 message signing for every link of the project (companion, SITL, inject, profile, fly).

A signed MAVLink 2 frame carries, after its CRC, a 13-byte signature block:
``link_id`` (1 byte), a 48-bit ``timestamp`` (10 µs units since
2015-01-01 00:00:00 UTC) and the first 6 bytes of
``SHA-256(secret_key + header + payload + CRC + link_id + timestamp)``; the
header's ``incompat_flags`` has bit 0 (``MAVLINK_IFLAG_SIGNED``) set. A
receiver drops a frame whose signature does not match, and a frame whose
timestamp is not newer than the last one it accepted from the same
``(link_id, system id, component id)`` stream (a replay). This is the MAVLink
signing specification as pymavlink, PX4 and MAVProxy implement it.

API (exact; the SITL vehicle, the companion and the tools use only this)::

    from pmrac_mav.link.signing import SigningError, enable_signing, load_key

    key = load_key("/path/to/key")            # 32 bytes; SigningError (one line) on a bad file
    stats = enable_signing(conn, key, link_id=0, allow_unsigned=())
    # conn: a pymavlink connection (mavutil.mavfile; its .mav is used) or a mavlink.MAVLink object.
    # From now on every frame this connection sends is signed -- both pymavlink's own
    # msg.pack(conn.mav) / conn.mav.send(...) and transport.FastCodec.pack / pack_values --
    # and every frame it receives through transport.read_messages / FastCodec.decode /
    # conn.mav.parse_buffer must carry a good signature and a fresh timestamp; anything
    # else is dropped and counted:
    stats.unsigned        # unsigned frames dropped (message types not in allow_unsigned)
    stats.bad_signature   # signed frames with a wrong signature (wrong key, forged, corrupted)
    stats.replayed        # signed frames with an old timestamp for their stream (replays)
    stats.accepted        # signed frames accepted
    stats.as_dict()       # the four counters as a dict (for --stats JSON)
    signing_stats(conn)   # the SigningStats of a connection (None if signing is off)
    disable_signing(conn)

Key files (``load_key``): 64 hexadecimal characters, or the base64 encoding
of exactly 32 bytes; any other content is a passphrase and the key is its
SHA-256, as MAVProxy's ``signing setup PASSPHRASE`` derives it (so the same
passphrase provisions MAVProxy, QGroundControl and this project alike). The
file must not be readable or writable by group or others (``chmod 600``),
else :class:`SigningError`.

Differences from pymavlink's own verifier (which this module replaces on the
connections it is enabled on; the wire format is identical):

- the stream timestamp advances only after the signature has been checked
  (pymavlink stores the timestamp of any signed-looking frame first, so one
  forged frame with a timestamp far in the future made the real sender's
  frames look like replays until that time);
- unsigned, badly signed and replayed frames have separate counters.

What signing does not do: it authenticates and protects against replay, it
does not encrypt (anyone on the link can still read the telemetry), and it
does not cover the DDS link (use DDS Security or a private network there).
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import os
import stat
import struct
import time
from pathlib import Path

SIGNATURE_LEN = 13
"""Bytes of the signature block: link id, 6-byte timestamp, 6-byte signature."""
IFLAG_SIGNED = 0x01
KEY_LEN = 32
EPOCH_2015_S = 1420070400
"""The signing timestamp counts from 2015-01-01 00:00:00 UTC (10 µs units)."""
NEW_STREAM_WINDOW = 6000 * 1000
"""A new stream is accepted if its timestamp is at most 60 s behind ours (10 µs units; pymavlink/PX4)."""

_sha256 = hashlib.sha256
_TS = struct.Struct("<IH")      # timestamp low 32 bits, high 16 bits
_LINK_TS = struct.Struct("<BQ")


class SigningError(ValueError):
    """A key file cannot be used (one line, for the CLI: exit status 2)."""


def key_from_passphrase(passphrase: str) -> bytes:
    """MAVProxy's ``signing setup``: the key is the SHA-256 of the passphrase (UTF-8)."""
    return _sha256(passphrase.encode("utf-8")).digest()


def parse_key(text: str) -> bytes:
    """32-byte key from a key file's text: 64 hex digits, base64 of 32 bytes, else a passphrase."""
    s = text.strip()
    if not s:
        raise SigningError("the signing key is empty")
    if len(s) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(s)
        except ValueError:
            pass
    if len(s) in (43, 44):
        try:
            raw = base64.b64decode(s + "=" * (-len(s) % 4), validate=True)
        except (binascii.Error, ValueError):
            raw = b""
        if len(raw) == KEY_LEN:
            return raw
    return key_from_passphrase(s)


def load_key(path: str | os.PathLike) -> bytes:
    """The 32-byte secret in ``path`` (see module docstring); :class:`SigningError` if unusable."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        raise SigningError(f"signing key {p}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise SigningError(f"signing key {p}: not a regular file")
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SigningError(f"signing key {p}: mode {stat.S_IMODE(st.st_mode):04o} lets group/others access it; "
                           f"run 'chmod 600 {p}'")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise SigningError(f"signing key {p}: {exc.strerror or exc}") from None
    if len(data) > 4096:
        raise SigningError(f"signing key {p}: {len(data)} bytes; expected 64 hex digits, base64 of 32 bytes "
                           f"or a passphrase")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise SigningError(f"signing key {p}: not text; expected 64 hex digits, base64 of 32 bytes "
                           f"or a passphrase") from None
    return parse_key(text)


def now_timestamp() -> int:
    """The signing clock now: 10 µs units since 2015-01-01 UTC."""
    return int((max(time.time(), EPOCH_2015_S) - EPOCH_2015_S) * 100_000)


class SigningStats:
    """Counters of one signed connection (see module docstring)."""

    __slots__ = ("unsigned", "bad_signature", "replayed", "accepted", "unsigned_allowed")

    def __init__(self):
        self.unsigned = 0
        self.bad_signature = 0
        self.replayed = 0
        self.accepted = 0
        self.unsigned_allowed = 0

    @property
    def dropped(self) -> int:
        return self.unsigned + self.bad_signature + self.replayed

    def as_dict(self) -> dict:
        return {"unsigned_dropped": self.unsigned, "bad_signature": self.bad_signature,
                "replayed": self.replayed, "accepted": self.accepted,
                "unsigned_allowed": self.unsigned_allowed}


def _mav(conn):
    return getattr(conn, "mav", conn)


def verify(mav, frame, src_system: int, src_component: int) -> bool:
    """Check the signature block of a whole signed frame (bytes or bytearray) against ``mav``'s key and
    stream timestamps; counts into ``mav.signing_stats``. Signature first, then freshness."""
    sg = mav.signing
    stats = mav.signing_stats
    n = len(frame)
    if n < SIGNATURE_LEN + 12:
        stats.bad_signature += 1
        return False
    tlow, thigh = _TS.unpack_from(frame, n - 12)
    timestamp = tlow | thigh << 32
    h = _sha256(sg.secret_key)
    h.update(memoryview(frame)[:n - 6])
    if h.digest()[:6] != bytes(frame[n - 6:]):
        stats.bad_signature += 1
        return False
    key = (frame[n - SIGNATURE_LEN], src_system, src_component)
    last = sg.stream_timestamps.get(key)
    if last is not None:
        if timestamp <= last:
            stats.replayed += 1
            return False
    elif timestamp + NEW_STREAM_WINDOW < sg.timestamp:
        stats.replayed += 1  # a "new" stream far in the past: an old recording
        return False
    sg.stream_timestamps[key] = timestamp
    if timestamp > sg.timestamp:
        sg.timestamp = timestamp  # we send with the max of ours and every accepted timestamp
    stats.accepted += 1
    return True


def sign_frame(mav, frame: bytes) -> bytes:
    """Append the signature block to ``frame`` (header with the signed flag set, payload and CRC);
    advances ``mav.signing.timestamp`` by one, as pymavlink does."""
    sg = mav.signing
    buf = frame + _LINK_TS.pack(sg.link_id, sg.timestamp)[:7]
    sg.timestamp += 1
    h = _sha256(sg.secret_key)
    h.update(buf)
    return buf + h.digest()[:6]


def enable_signing(conn, key: bytes, *, link_id: int = 0, allow_unsigned=(),
                   initial_timestamp: int | None = None) -> SigningStats:
    """Sign everything ``conn`` sends and accept only well-signed, fresh frames (module docstring).

    ``allow_unsigned``: message type names (e.g. ``("RADIO_STATUS",)``) accepted unsigned; default none.
    ``initial_timestamp``: the signing clock to start from (default: now).
    """
    key = bytes(key)
    if len(key) != KEY_LEN:
        raise SigningError(f"a signing key has {KEY_LEN} bytes, got {len(key)}")
    if not 0 <= int(link_id) <= 255:
        raise SigningError(f"signing link id must be 0..255, got {link_id}")
    mav = _mav(conn)
    from .transport import mavlink  # the dialect module (after the MAVLink 2 set-up)

    allowed_ids = set()
    for name in allow_unsigned or ():
        mid = getattr(mavlink, f"MAVLINK_MSG_ID_{str(name).upper()}", None)
        if mid is None:
            raise SigningError(f"allow_unsigned: unknown message {name!r}")
        allowed_ids.add(int(mid))
    stats = SigningStats()

    def allow(_mav, msg_id: int) -> bool:
        if msg_id in allowed_ids:
            stats.unsigned_allowed += 1
            return True
        stats.unsigned += 1
        return False

    sg = mav.signing
    sg.secret_key = key
    sg.sign_outgoing = True
    sg.link_id = int(link_id)
    sg.timestamp = now_timestamp() if initial_timestamp is None else int(initial_timestamp)
    sg.stream_timestamps = {}
    sg.allow_unsigned_callback = allow
    mav.signing_stats = stats
    mav.signing_allowed_ids = frozenset(allowed_ids)
    # pymavlink's parser calls self.check_signature(msgbuf, srcSystem, srcComponent): ours instead
    mav.check_signature = lambda msgbuf, s, c: verify(mav, msgbuf, s, c)
    return stats


def disable_signing(conn) -> None:
    mav = _mav(conn)
    sg = mav.signing
    sg.secret_key = None
    sg.sign_outgoing = False
    sg.allow_unsigned_callback = None
    sg.link_id = 0
    sg.timestamp = 0
    mav.signing_stats = None
    mav.__dict__.pop("check_signature", None)


def signing_stats(conn) -> SigningStats | None:
    """The counters of a connection with signing enabled, else None."""
    return getattr(_mav(conn), "signing_stats", None)


def setup_signing_message(key: bytes, target_system: int, target_component: int,
                          initial_timestamp: int | None = None):
    """A ``SETUP_SIGNING`` message provisioning ``key`` on an autopilot (PX4 stores it on its SD card);
    send it over a private, trusted link (it carries the key in clear)."""
    from .transport import mavlink

    ts = now_timestamp() if initial_timestamp is None else int(initial_timestamp)
    return mavlink.MAVLink_setup_signing_message(int(target_system), int(target_component), list(bytes(key)), ts)
