"""Hostile input to the SITL: no datagram ends it or changes its flight unasked, and signing keeps
unsigned, forged and replayed frames out (issue: "no single-datagram kills")."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from pmrac_mav.link.signing import enable_signing, setup_signing_message
from pmrac_mav.link.transport import PX4_MODE_HOLD, PX4_MODE_OFFBOARD, mavlink as M

from test_mavlink_sitl import Gcs, make_sitl, stream_setpoints

HOSTILE = (math.nan, math.inf, -math.inf, 1e38, -1e38, 2.0 ** 31, -(2.0 ** 31), 1e9, 3.4e38)
KEY = bytes(range(32))

SUPPORTED = (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, M.MAV_CMD_SET_MESSAGE_INTERVAL,
             M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_DO_SET_MODE,
             M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_DO_FLIGHTTERMINATION, M.MAV_CMD_INJECT_FAILURE,
             M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN)


def hostile_params(rng, n: int):
    """``n`` parameter sets from HOSTILE, each with at least one infinite or huge value."""
    out = []
    while len(out) < n:
        p = [float(HOSTILE[i]) for i in rng.integers(0, len(HOSTILE), 7)]
        if any(not math.isnan(v) for v in p):
            out.append(p)
    return out


def flying_in_hold(vehicle_cfg):
    """A vehicle hovering in HOLD at MIS_TAKEOFF_ALT (armed, built-in controller)."""
    gcs = Gcs(make_sitl(vehicle_cfg))
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0).result == M.MAV_RESULT_ACCEPTED
    assert gcs.command(M.MAV_CMD_NAV_TAKEOFF).result == M.MAV_RESULT_ACCEPTED
    gcs.run(4.0, dt=0.02)
    assert gcs.v.mode_name == "AUTO_LOITER" and gcs.v.armed
    return gcs


def test_every_supported_command_with_hostile_fields_is_denied_and_changes_nothing(vehicle_cfg):
    gcs = flying_in_hold(vehicle_cfg)
    v = gcs.v
    pos0 = v.plant.truth().pos_ned_m.copy()
    rng = np.random.default_rng(1)
    acks = 0
    for cmd in SUPPORTED:
        for p in hostile_params(rng, 12):
            for kind in ("long", "int"):
                gcs._cursor = len(gcs.log)
                if kind == "long":
                    gcs.send(M.MAVLink_command_long_message(1, 1, cmd, 0, *p))
                else:  # COMMAND_INT: x, y are int32 (degE7), the rest floats
                    x = int(max(min(p[4], 2 ** 31 - 1), -2 ** 31)) if math.isfinite(p[4]) else 2 ** 31 - 1
                    y = int(max(min(p[5], 2 ** 31 - 1), -2 ** 31)) if math.isfinite(p[5]) else -2 ** 31
                    gcs.send(M.MAVLink_command_int_message(1, 1, 0, cmd, 0, 0, *p[0:4], x, y, p[6]))
                ack = gcs.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, 0.5, dt=0.02)
                assert ack.result != M.MAV_RESULT_ACCEPTED or cmd in (M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,), \
                    (cmd, kind, p)
                acks += 1
    assert acks == len(SUPPORTED) * 24
    assert v.armed and v.mode_name == "AUTO_LOITER" and not v.plant.crashed
    assert np.linalg.norm(v.plant.truth().pos_ned_m - pos0) < 0.5
    assert v.stats["rx_rejected_malformed"] == 0  # every field was caught by a check, none by the last resort


def test_a_nan_take_off_in_flight_keeps_the_mode(vehicle_cfg):
    gcs = flying_in_hold(vehicle_cfg)
    nan = math.nan
    ack = gcs.command(M.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan, nan)
    assert ack.result == M.MAV_RESULT_DENIED and gcs.v.mode_name == "AUTO_LOITER"
    # in OFFBOARD too (the companion flying): a take-off request does not take the vehicle away
    gcs.setpoint([0.5] * 4)
    gcs.step(0.01)
    gcs.v.commander.set_mode(PX4_MODE_OFFBOARD, "test")
    ack = gcs.command(M.MAV_CMD_NAV_TAKEOFF, nan, 0, 0, nan, nan, nan, nan)
    assert ack.result == M.MAV_RESULT_DENIED and gcs.v.custom_mode == PX4_MODE_OFFBOARD


def test_hostile_param_sets_leave_every_value_unchanged(vehicle_cfg):
    gcs = Gcs(make_sitl(vehicle_cfg))
    v = gcs.v
    before = dict(v.params.values)
    for value in HOSTILE:
        for ptype in (M.MAV_PARAM_TYPE_REAL32, M.MAV_PARAM_TYPE_INT32, M.MAV_PARAM_TYPE_UINT8, 200):
            for name in ("COM_OF_LOSS_T", "COM_OBL_ACT", "SIM_MOT1_EFF", "MAV_SYS_ID"):
                gcs.send(M.MAVLink_param_set_message(1, 1, name.encode(), value, ptype))
    gcs.send(M.MAVLink_param_set_message(1, 1, b"\xff\xfe\x00\x01", 1.0, M.MAV_PARAM_TYPE_REAL32))
    gcs.send(M.MAVLink_param_request_read_message(1, 1, b"\xff\xfe", 32767))
    gcs.send(M.MAVLink_param_request_read_message(1, 1, b"\xff\xfe", -32768))
    gcs.run(0.2)
    assert v.params.values == before
    assert v.stats["param_rejected"] > 0 and v.stats["param_set"] == 0


def test_hostile_setpoints_and_intervals(vehicle_cfg):
    gcs = Gcs(make_sitl(vehicle_cfg))
    v = gcs.v
    stream_setpoints(gcs, [0.2] * 4, 1.0)
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == M.MAV_RESULT_ACCEPTED
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0).result == M.MAV_RESULT_ACCEPTED
    stream_setpoints(gcs, [0.2] * 4, 0.2)
    gcs.setpoint([math.inf, 0.3, -math.inf, 0.3])
    gcs.setpoint([1e38, -1e38, math.nan, 0.5])        # absurd: rejected
    gcs.setpoint([1.5, -0.5, math.nan, 0.5])          # clipped: 1, 0, stopped, 0.5
    gcs.run(0.01)
    assert v.stats["sp_rejected"] == 2
    np.testing.assert_allclose(v.motor_cmd, [1.0, 0.0, 0.0, 0.5])
    # SET_MESSAGE_INTERVAL: non-finite or absurd periods are denied, the stream keeps its rate
    before = v.streams["ATTITUDE_QUATERNION"].interval_steps
    for us in (math.nan, math.inf, 1e38):
        assert gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                           us).result == M.MAV_RESULT_DENIED
    assert v.streams["ATTITUDE_QUATERNION"].interval_steps == before


def test_random_bytes_and_truncated_frames_do_not_end_the_loop(vehicle_cfg):
    gcs = Gcs(make_sitl(vehicle_cfg))
    v = gcs.v
    rng = np.random.default_rng(5)
    frames = [M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
              M.MAVLink_param_set_message(1, 1, b"SIM_MOT1_EFF", 0.5, M.MAV_PARAM_TYPE_REAL32),
              M.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0.5] * 8)]
    peer = gcs.link.peer()
    for i in range(2000):
        if i % 2:
            gcs.link.deliver_raw(bytes(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8)))
        else:
            raw = frames[i % 3].pack(peer)
            gcs.link.deliver_raw(raw[:int(rng.integers(1, len(raw)))])
        if i % 100 == 0:
            gcs.step(0.01)
    gcs.run(0.2)
    assert not v.armed and v.params["SIM_MOT1_EFF"] == 1.0  # no truncated frame was taken for a whole one
    assert gcs.heartbeat() is not None


# --------------------------------------------------------------------------- signing
def signed_gcs(vehicle_cfg, key=KEY):
    v = make_sitl(vehicle_cfg)
    v.signing.__init__(key)   # a key given at construction: MavlinkVehicle(..., signing_key=key)
    gcs = Gcs(v)
    return gcs


def test_with_a_key_unsigned_forged_and_replayed_frames_are_dropped_and_counted(vehicle_cfg):
    plant_v = make_sitl(vehicle_cfg)
    from sitl.mavlink_vehicle import MavlinkVehicle

    v = MavlinkVehicle(plant_v.plant, signing_key=KEY)
    gcs = Gcs(v)
    arm = M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    gcs.send(arm)                                   # unsigned
    forger = M.MAVLink(None, 255, 190)
    enable_signing(forger, bytes(32 * [7]))         # wrong key
    gcs.link.deliver_raw(arm.pack(forger))
    gcs.run(0.2)
    assert not v.armed
    c = v.signing.counts()
    assert c["unsigned_dropped"] >= 1 and c["bad_signature"] >= 1
    # the right key: accepted; the same bytes again: a replay, dropped
    good = M.MAVLink(None, 255, 190)
    enable_signing(good, KEY)
    raw = M.MAVLink_command_long_message(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                         M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0).pack(good)
    gcs.clear()
    gcs.link.deliver_raw(raw)
    gcs.run(0.05)
    assert [m.result for m in gcs.log if m.get_type() == "COMMAND_ACK"] == [M.MAV_RESULT_ACCEPTED]
    gcs.link.deliver_raw(raw)
    gcs.run(0.05)
    assert v.signing.counts()["replayed"] >= 1
    assert [m.result for m in gcs.log if m.get_type() == "COMMAND_ACK"] == [M.MAV_RESULT_ACCEPTED]
    # what the vehicle sends is signed (incompat flag bit 0)
    assert all(m._header.incompat_flags & 1 for m in gcs.log)


def test_setup_signing_as_px4(vehicle_cfg):
    """No key: SETUP_SIGNING sets one (trust on first use); then only signed frames count; an
    unsigned attempt to change or clear the key is dropped; a signed blank key turns signing off."""
    gcs = Gcs(make_sitl(vehicle_cfg))
    v = gcs.v
    assert not v.signing.active
    gcs.send(setup_signing_message(KEY, 1, 1))
    gcs.run(0.05)
    assert v.signing.active and v.signing.key == KEY
    gcs.send(setup_signing_message(bytes(32), 1, 1, initial_timestamp=0))   # unsigned: dropped
    gcs.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    gcs.run(0.05)
    assert v.signing.active and not v.armed
    good = M.MAVLink(None, 255, 190)
    enable_signing(good, KEY)
    gcs.link.deliver_raw(setup_signing_message(bytes(32), 1, 1, initial_timestamp=0).pack(good))
    gcs.run(0.05)
    assert not v.signing.active
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0).result == M.MAV_RESULT_ACCEPTED


@pytest.mark.skipif(os.name != "posix", reason="loopback UDP")
def test_signing_over_udp_links(vehicle_cfg):
    from pmrac_mav.link.transport import free_udp_port, open_mavlink, read_messages
    from sitl.mavlink_vehicle import SitlThread, build_sitl
    import time

    port = free_udp_port()
    v = build_sitl(vehicle=vehicle_cfg, signing_key=KEY)
    v.open([f"udpout:127.0.0.1:{port}"])
    peer = open_mavlink(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    enable_signing(peer, KEY)
    got = []
    with SitlThread(v):
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not any(m.get_type() == "COMMAND_ACK" for m in got):
            peer.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                       0, 0, 0, 0, 0, 0)
            time.sleep(0.1)
            got.extend(read_messages(peer) or [])
    peer.close()
    assert any(m.get_type() == "COMMAND_ACK" and m.result == M.MAV_RESULT_ACCEPTED for m in got)
    assert v.signing.counts()["accepted"] >= 1
