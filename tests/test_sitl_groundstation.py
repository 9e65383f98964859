"""Ground-station friendliness of the SITL: FTP answered at once, health and version reported,
a crashed vehicle says why it will not arm and recovers by a reboot, PX4 SITL's instance ports."""

from __future__ import annotations

import struct

import pytest

from pmrac_mav.link.transport import mavlink as M

from sitl.mavlink_vehicle import (
    DEFAULT_URLS, PACKAGE_VERSION, instance_system_id, instance_urls,
)
from test_mavlink_sitl import Gcs, make_sitl


def test_mavlink_ftp_requests_get_an_immediate_nak_or_ack(vehicle_cfg):
    gcs = Gcs(make_sitl(vehicle_cfg))
    hdr = struct.Struct("<HBBBBBBI")

    def ftp(opcode: int, seq: int):
        payload = hdr.pack(seq, 0, opcode, 0, 0, 0, 0, 0) + b"@PARAM/param.pck\0"
        gcs._cursor = len(gcs.log)
        gcs.send(M.MAVLink_file_transfer_protocol_message(0, 1, 1, list(payload.ljust(251, b"\0"))))
        m = gcs.wait(lambda m: m.get_type() == "FILE_TRANSFER_PROTOCOL", 0.2)
        assert m.target_system == 255 and m.target_component == 190
        return hdr.unpack_from(bytes(m.payload)), bytes(m.payload)[hdr.size]

    (seq, _, op, size, req, *_), err = ftp(4, 7)            # OpenFileRO: NAK FileNotFound
    assert (seq, op, size, req, err) == (8, 129, 1, 4, 10)
    (seq, _, op, size, req, *_), _ = ftp(2, 9)              # ResetSessions: ACK
    assert (seq, op, size, req) == (10, 128, 0, 2)
    (_, _, op, _, req, *_), err = ftp(77, 1)                # unknown opcode: NAK UnknownCommand
    assert (op, req, err) == (129, 77, 7)


def test_autopilot_version_carries_the_package_version(vehicle_cfg):
    gcs = Gcs(make_sitl(vehicle_cfg))
    assert any(m.get_type() == "STATUSTEXT" and PACKAGE_VERSION in m.text for m in gcs.step(0.01))
    gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    av = gcs.wait(lambda m: m.get_type() == "AUTOPILOT_VERSION", 0.2)
    assert av.flight_sw_version >> 24 == 1 and (av.flight_sw_version >> 16) & 0xFF == 13  # as PX4 v1.13
    major, minor, patch = (int(x) for x in PACKAGE_VERSION.split("+")[0].split(".")[:3])
    assert av.middleware_sw_version == major << 24 | minor << 16 | patch << 8 | 255
    assert bytes(av.middleware_custom_version).rstrip(b"\0").decode() == PACKAGE_VERSION[:8]


def test_a_crashed_vehicle_says_why_it_refuses_to_arm_and_a_reboot_recovers_it(vehicle_cfg):
    gcs = Gcs(make_sitl(vehicle_cfg))
    v = gcs.v
    v.plant.crashed, v.plant.crash_reason = True, "tilt beyond limit"
    gcs.run(0.6)
    ss = gcs.wait(lambda m: m.get_type() == "SYS_STATUS", 1.0)
    assert not ss.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
    gcs.clear()
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0).result == M.MAV_RESULT_DENIED
    texts = [m.text for m in gcs.log if m.get_type() == "STATUSTEXT"]
    assert any("crashed" in t and "tilt" in t for t in texts), texts
    v.params.set("SIM_WIND_SPD", 3.0)
    assert gcs.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1.0).result == M.MAV_RESULT_ACCEPTED
    assert not v.plant.crashed and v.t_s < 0.1 and v.params["SIM_WIND_SPD"] == 3.0  # parameters kept
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0).result == M.MAV_RESULT_ACCEPTED
    # armed: no reboot
    assert gcs.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1.0).result == M.MAV_RESULT_DENIED
    ss = gcs.wait(lambda m: m.get_type() == "SYS_STATUS", 1.0)
    assert ss.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK


def test_instance_ports_follow_px4_sitl():
    assert DEFAULT_URLS == instance_urls(0) == ("udpout:127.0.0.1:14540", "udpout:127.0.0.1:14550",
                                                "udpin:127.0.0.1:18570")
    assert instance_urls(3) == ("udpout:127.0.0.1:14543", "udpout:127.0.0.1:14550", "udpin:127.0.0.1:18573")
    assert instance_urls(12)[0] == "udpout:127.0.0.1:14549"  # PX4: one shared port beyond instance 9
    assert instance_system_id(3) == 4
    for bad in (-1, 255, 1.5, float("nan"), "2", True):
        with pytest.raises(ValueError, match="instance must be"):
            instance_urls(bad)


def test_truth_log_speaks_the_sim_log_vocabulary(vehicle_cfg, tmp_path):
    from pmrac_mav.sim.log import COLUMN_NAMES, FlightLog
    from sitl.truth_log import TRUTH_LOG_COLUMNS

    shared = {c for c in COLUMN_NAMES if c.split("_")[0] in ("pos", "vel", "roll", "pitch", "yaw", "wind")
              or c.startswith(("thrust_cmd", "thrust_act", "lambda_true"))} | {"t_s"}
    assert shared <= set(TRUTH_LOG_COLUMNS), shared - set(TRUTH_LOG_COLUMNS)
    path = tmp_path / "truth.csv"
    sitl = make_sitl(vehicle_cfg, log_path=str(path))
    sitl.core.open_log(path)
    gcs = Gcs(sitl)
    gcs.run(0.5)
    sitl.close()
    log = FlightLog.load(path)
    assert len(log) >= 20 and abs(log.col("pos_d")[-1]) < 0.05 and log.col("lambda_true_3")[-1] == 1.0


def test_sitl_thread_reports_a_loop_that_died(vehicle_cfg):
    from sitl.mavlink_vehicle import SitlThread

    v = make_sitl(vehicle_cfg)

    def broken(wall_s=None):
        raise OverflowError("test")

    v.poll = broken
    with pytest.raises(RuntimeError, match="OverflowError: test"):
        with SitlThread(v) as running:
            import time
            time.sleep(0.2)
            assert running is v


def test_a_listening_link_answers_only_its_latest_peers():
    import socket
    import time

    from pmrac_mav.link.transport import free_udp_port
    from sitl.links import MAX_PEERS, Link

    port = free_udp_port()
    link = Link(f"udpin:127.0.0.1:{port}", 1, 1)
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(MAX_PEERS + 3)]
    try:
        hb = M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(M.MAVLink(None, 250, 1))
        for s in socks:
            s.sendto(hb, ("127.0.0.1", port))
            time.sleep(0.01)
            link.read()
        assert len(link.conn.clients) == MAX_PEERS
        assert {s.getsockname()[1] for s in socks[-MAX_PEERS:]} == {a[1] for a in link.conn.clients}
    finally:
        for s in socks:
            s.close()
        link.close()


def test_mav_sys_id_reports_the_instance_system_id(vehicle_cfg):
    from sitl.mavlink_vehicle import instance_system_id

    v = make_sitl(vehicle_cfg, system_id=instance_system_id(2))
    assert v.params["MAV_SYS_ID"] == 3
