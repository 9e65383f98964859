"""Serial links end to end over pseudo-terminals: the SITL on one serial device, a client on another.

A companion computer talks to PX4 over a UART (``/dev/ttyAMA0``, ``/dev/ttyTHS1``,
a USB adapter).  Here two pseudo-terminal pairs stand in for the cable: a
small forwarder thread copies bytes between their master ends, so both
programs open an ordinary serial device path through pyserial, as they would
on the vehicle.  (``os.openpty`` gives one pair; ``socat`` is not needed.)
"""

from __future__ import annotations

import os
import select
import subprocess
import sys
import threading
import time
import tty

import pytest

serial = pytest.importorskip("serial", reason="pyserial is a dependency of pmrac-mav")

from pymavlink import mavutil  # noqa: E402

from sitl.mavlink_vehicle import SitlThread, build_sitl  # noqa: E402

BAUD = 921600
WAIT_S = 60.0


class PtyCable:
    """Two pty pairs whose masters are joined: bytes written on one slave arrive on the other."""

    def __init__(self):
        self._a_master, self._a_slave = os.openpty()
        self._b_master, self._b_slave = os.openpty()
        for fd in (self._a_slave, self._b_slave):
            tty.setraw(fd)  # no echo, no line editing before pyserial opens the device
        self.ends = (os.ttyname(self._a_slave), os.ttyname(self._b_slave))
        self.bytes = [0, 0]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="pty-cable", daemon=True)
        self._thread.start()

    def _run(self):
        pairs = {self._a_master: (self._b_master, 0), self._b_master: (self._a_master, 1)}
        while not self._stop.is_set():
            ready, _, _ = select.select(list(pairs), [], [], 0.05)
            for fd in ready:
                try:
                    data = os.read(fd, 65536)
                except OSError:
                    continue
                dst, k = pairs[fd]
                os.write(dst, data)
                self.bytes[k] += len(data)

    def close(self):
        self._stop.set()
        self._thread.join(timeout=5)
        for fd in (self._a_master, self._a_slave, self._b_master, self._b_slave):
            try:
                os.close(fd)
            except OSError:
                pass


@pytest.fixture
def cable():
    c = PtyCable()
    yield c
    c.close()


@pytest.fixture
def sitl_on_serial(cable, vehicle):
    sitl = build_sitl(vehicle=vehicle)
    sitl.open([f"serial:{cable.ends[0]}:{BAUD}"])
    with SitlThread(sitl):
        yield sitl, cable.ends[1]


def _wait(conn, kind, deadline, **match):
    while time.monotonic() < deadline:
        m = conn.recv_match(type=kind, blocking=True, timeout=0.5)
        if m is not None and all(getattr(m, k) == v for k, v in match.items()):
            return m
    raise AssertionError(f"no {kind} {match} within the time limit")


def test_pymavlink_ground_station_over_serial(sitl_on_serial, cable):
    """Heartbeat, telemetry streams and a command round trip over the serial devices."""
    _, device = sitl_on_serial
    gcs = mavutil.mavlink_connection(device, baud=BAUD, source_system=255, source_component=190)
    try:
        deadline = time.monotonic() + WAIT_S
        hb = _wait(gcs, "HEARTBEAT", deadline)
        assert gcs.target_system == hb.get_srcSystem() == 1
        assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
        att = _wait(gcs, "ATTITUDE", deadline)
        assert abs(att.roll) < 0.1 and abs(att.pitch) < 0.1
        gcs.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                  mavutil.mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
        ack = _wait(gcs, "COMMAND_ACK", deadline, command=mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE)
        assert ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED
        _wait(gcs, "AUTOPILOT_VERSION", deadline)
        assert cable.bytes[0] > 100 and cable.bytes[1] > 0  # both directions crossed the cable
    finally:
        gcs.close()


@pytest.mark.slow
def test_companion_flies_over_serial(sitl_on_serial, tmp_path):
    """`pmrac-mav run --connect DEVICE:BAUD --arm --offboard` takes off and holds over serial."""
    sitl, device = sitl_on_serial
    log = tmp_path / "companion.csv"
    r = subprocess.run([sys.executable, "-m", "pmrac_mav.cli", "run", "--connect", f"{device}:{BAUD}",
                        "--arm", "--offboard", "--flight-duration", "6", "--on-exit", "land",
                        "--log", str(log)],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    from pmrac_mav.sim.log import FlightLog

    flight = FlightLog.load(log)
    airborne = flight.col("pos_d") < -1.0
    assert airborne.any(), "never climbed above 1 m"
    assert "Traceback" not in r.stderr


def test_missing_serial_device_is_one_line_error():
    r = subprocess.run([sys.executable, "-m", "pmrac_mav.cli", "run", "--connect", "/dev/ttyNOPE_pmrac:921600",
                        "--duration", "1"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1
    assert "Traceback" not in r.stderr and "ModuleNotFoundError" not in r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("pmrac-mav run: error: cannot open") and "/dev/ttyNOPE_pmrac" in last
