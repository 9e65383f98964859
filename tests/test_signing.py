"""MAVLink 2 signing (pmrac_mav.link.signing) against pymavlink's own implementation, through the fast
codec, the pymavlink parser and a real loopback UDP link."""

from __future__ import annotations

import asyncio
import base64
import hashlib
import os

import pytest

from pmrac_mav.link import transport as T
from pmrac_mav.link.signing import (
    SigningError, disable_signing, enable_signing, load_key, now_timestamp, signing_stats,
)

M = T.mavlink
KEY = bytes(range(1, 33))


def _pymavlink_signer(key=KEY, link_id=0, ts=None, sysid=1, compid=1):
    mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id
    mav.signing.timestamp = now_timestamp() if ts is None else ts
    return mav


def _att(t_ms=1000):
    return M.MAVLink_attitude_quaternion_message(t_ms, 1.0, 0.0, 0.0, 0.0, 0.1, -0.2, 0.3, [0, 0, 0, 0])


def _receiver(allow=()):
    mav = M.MAVLink(None)
    mav.robust_parsing = True
    stats = enable_signing(mav, KEY, allow_unsigned=allow)
    return mav, T.FastCodec(mav, T.FAST_TELEMETRY_IDS), stats


# --------------------------------------------------------------------------- keys
def _keyfile(tmp_path, content, mode=0o600, name="key"):
    p = tmp_path / name
    p.write_bytes(content if isinstance(content, bytes) else content.encode())
    os.chmod(p, mode)
    return p


def test_load_key_hex_base64_passphrase(tmp_path):
    assert load_key(_keyfile(tmp_path, KEY.hex() + "\n", name="h")) == KEY
    assert load_key(_keyfile(tmp_path, base64.b64encode(KEY).decode(), name="b")) == KEY
    # MAVProxy 'signing setup PASSPHRASE': key = sha256(passphrase)
    assert load_key(_keyfile(tmp_path, "correct horse battery\n", name="p")) == \
        hashlib.sha256(b"correct horse battery").digest()


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o660])
def test_load_key_refuses_group_or_other_access(tmp_path, mode):
    p = _keyfile(tmp_path, KEY.hex(), mode=mode)
    with pytest.raises(SigningError, match="chmod 600"):
        load_key(p)


def test_load_key_bad_files(tmp_path):
    with pytest.raises(SigningError, match="No such file"):
        load_key(tmp_path / "missing")
    with pytest.raises(SigningError, match="empty"):
        load_key(_keyfile(tmp_path, "  \n", name="e"))
    with pytest.raises(SigningError, match="not text"):
        load_key(_keyfile(tmp_path, b"\xff\xfe\x00", name="x"))
    with pytest.raises(SigningError, match="regular file"):
        os.chmod(tmp_path, 0o700)
        load_key(tmp_path)


# --------------------------------------------------------------------------- wire format
def test_fast_codec_signed_frames_are_byte_identical_to_pymavlink():
    ts = now_timestamp()
    theirs = _pymavlink_signer(link_id=7, ts=ts)
    ours = M.MAVLink(None, srcSystem=1, srcComponent=1)
    enable_signing(ours, KEY, link_id=7, initial_timestamp=ts)
    codec = T.FastCodec(ours)
    for msg in (_att(), M.MAVLink_local_position_ned_message(20, 1.0, 2.0, -3.0, 0.1, 0.2, 0.0),
                M.MAVLink_set_actuator_control_target_message(123456, 0, 1, 1, [0.5, 0.5, 0.5, 0.5, 0, 0, 0, 0]),
                M.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3)):
        assert codec.pack(msg) == msg.pack(theirs)
        theirs.seq = (theirs.seq + 1) & 0xFF
    assert ours.signing.timestamp == theirs.signing.timestamp == ts + 4


def test_pymavlink_accepts_ours_and_we_accept_pymavlinks():
    ours = M.MAVLink(None, srcSystem=1, srcComponent=1)
    enable_signing(ours, KEY, link_id=1)
    frame = T.FastCodec(ours).pack(_att())
    theirs = M.MAVLink(None)
    theirs.signing.secret_key = KEY
    got = theirs.parse_buffer(bytearray(frame))
    assert [m.get_type() for m in got] == ["ATTITUDE_QUATERNION"] and got[0].get_signed()
    assert theirs.signing.goodsig_count == 1

    mav, codec, stats = _receiver()
    m = codec.decode(_att().pack(_pymavlink_signer(link_id=2)))
    assert m.get_type() == "ATTITUDE_QUATERNION" and m._signed and m._link_id == 2
    assert abs(m.pitchspeed + 0.2) < 1e-6
    # and through pymavlink's parser (a type the fast codec leaves to it)
    text = M.MAVLink_statustext_message(6, b"hello").pack(_pymavlink_signer(link_id=3))
    assert [x.get_type() for x in mav.parse_buffer(bytearray(text))] == ["STATUSTEXT"]
    assert stats.accepted == 2 and stats.dropped == 0


def test_unsigned_forged_and_replayed_frames_are_dropped_and_counted():
    mav, codec, stats = _receiver()
    sender = _pymavlink_signer()
    good = _att(1000).pack(sender)
    assert codec.decode(good) not in (None, T.DROPPED)
    assert codec.decode(good) is T.DROPPED                                       # replay
    assert codec.decode(_att(2000).pack(M.MAVLink(None, 1, 1))) is T.DROPPED      # unsigned
    wrong = _pymavlink_signer(key=bytes(32))
    assert codec.decode(_att(3000).pack(wrong)) is T.DROPPED                      # other key
    flipped = bytearray(_att(4000).pack(sender))
    flipped[-1] ^= 0x40
    assert codec.decode(bytes(flipped)) is T.DROPPED                              # corrupted signature
    old = _pymavlink_signer(ts=now_timestamp() - 200 * 100_000, link_id=9)       # a recording 200 s old
    assert codec.decode(_att(5000).pack(old)) is T.DROPPED
    assert stats.as_dict() == {"unsigned_dropped": 1, "bad_signature": 2, "replayed": 2, "accepted": 1,
                               "unsigned_allowed": 0}
    # the same through pymavlink's parser (types the fast codec does not decode)
    rejected = mav.parse_buffer(bytearray(M.MAVLink_statustext_message(6, b"x").pack(M.MAVLink(None, 1, 1))))
    assert all(m.get_type() == "BAD_DATA" for m in rejected or [])
    assert stats.unsigned == 2


def test_forged_future_timestamp_does_not_lock_out_the_real_sender():
    """pymavlink stores a frame's timestamp before checking its signature; one forged frame far in the
    future would then make every genuine frame a 'replay'. Ours checks the signature first."""
    _, codec, stats = _receiver()
    real = _pymavlink_signer(link_id=0)
    forger = _pymavlink_signer(key=bytes(32), link_id=0, ts=now_timestamp() + 10 ** 9)
    assert codec.decode(_att(1).pack(forger)) is T.DROPPED
    for k in range(3):
        assert codec.decode(_att(10 + k).pack(real)) not in (None, T.DROPPED)
    assert stats.bad_signature == 1 and stats.accepted == 3


def test_allow_unsigned_names_and_disable():
    mav, codec, stats = _receiver(allow=("HEARTBEAT",))
    hb = M.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(M.MAVLink(None, 1, 1))
    assert codec.decode(hb).get_type() == "HEARTBEAT"
    assert stats.unsigned_allowed == 1
    with pytest.raises(SigningError, match="unknown message"):
        enable_signing(M.MAVLink(None), KEY, allow_unsigned=("NO_SUCH",))
    with pytest.raises(SigningError, match="32 bytes"):
        enable_signing(M.MAVLink(None), b"short")
    disable_signing(mav)
    assert signing_stats(mav) is None
    assert codec.decode(_att().pack(M.MAVLink(None, 1, 1))).get_type() == "ATTITUDE_QUATERNION"


def test_signed_udp_link_between_two_pymavlink_connections():
    """A real loopback link: our transport (fast codec) against a plain pymavlink connection signing with
    pymavlink's own code; a third, unsigned sender on the same port is dropped."""

    async def go():
        port = T.free_udp_port()
        tr = T.PymavlinkTransport(f"udpin:127.0.0.1:{port}", source_system=1, source_component=191)
        tr.enable_signing(KEY, link_id=5)
        await tr.open()
        peer = T.open_mavlink(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        peer.setup_signing(KEY, sign_outgoing=True, link_id=4)
        junk = T.open_mavlink(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        try:
            for k in range(5):
                junk.mav.send(_att(k + 1))
                peer.mav.send(_att(100 + k))
            got = []
            async with asyncio.timeout(5):
                while len(got) < 5:
                    got.append(await tr.recv())
            assert [m.time_boot_ms for m in got] == [100, 101, 102, 103, 104]
            assert all(m._signed for m in got)
            await tr.send(M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))
            back = None
            for _ in range(200):
                back = peer.recv_match(type="HEARTBEAT", blocking=False)
                if back is not None:
                    break
                await asyncio.sleep(0.01)
            assert back is not None and back.get_signed() and back.get_link_id() == 5
            assert tr.signing_stats.unsigned == 5 and tr.signing_stats.accepted == 5
        finally:
            peer.close()
            junk.close()
            await tr.close()

    asyncio.run(go())


def test_memory_pair_signing():
    async def go():
        a, b = T.memory_pair()
        a.enable_signing(KEY, link_id=1)
        b.enable_signing(KEY, link_id=2)
        await a.open()
        await b.open()
        a.send_nowait(_att(5))
        m = await asyncio.wait_for(b.recv(), 1)
        assert m.time_boot_ms == 5 and m.get_signed()
        b.feed(_att(6).pack(M.MAVLink(None, 1, 1)))  # unsigned injection
        assert b.recv_nowait() is None and b.signing_stats.unsigned == 1
        await a.close()
        await b.close()

    asyncio.run(go())
