"""The plant as PX4's external simulator: message encoding, airframe, and the lockstep loop
against a minimal fake PX4 over real loopback TCP sockets (no PX4 needed)."""

from __future__ import annotations

import csv
import math
import socket
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from conftest import hover_scenario_toml

from pmrac_mav.cli import main
from pmrac_mav.config.scenario import load_scenario
from pmrac_mav.config.vehicle import load_vehicle
from sitl.dynamics import moment_map
from sitl.px4_hil import airframe as af
from sitl.px4_hil.messages import HilCodec
from sitl.px4_hil.sensors import (FIELDS_BARO, FIELDS_IMU, FIELDS_MAG, HOME_ALT_M, HOME_LAT_DEG, HOME_LON_DEG,
                                  MAG_STRENGTH_GAUSS, HilNoise, HilSensors)
from sitl.px4_hil.simulator import HilError, HilOptions, HilSimulator, from_scenario

DATA = Path(__file__).resolve().parents[1] / "pmrac_mav" / "data"
VEHICLE = load_vehicle(DATA / "vehicles" / "px4_sih_quadx.toml")
G = 9.80665


def _decode_all(raw: bytes) -> list:
    """Decode with a plain (non-robust) pymavlink parser: any framing/CRC error raises."""
    mav = M.MAVLink(None)
    return mav.parse_buffer(raw) or []


# ------------------------------------------------------------------ encoding
def test_hil_messages_decode_with_pymavlink_and_carry_px4_units():
    s = HilSensors(HilNoise.perfect())
    yaw = math.radians(90.0)
    q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))      # heading East
    codec = HilCodec()
    vals, fields = s.hil_sensor(0, (0.0, 0.0, -10.0), q, (0.01, -0.02, 0.03), (0.0, 0.0, -G))
    raw = codec.hil_sensor(4000, vals, fields)
    gps = s.hil_gps(1.5, (100.0, 0.0, -10.0), (1.0, 2.0, -0.5))
    raw += codec.hil_gps(gps)
    raw += codec.hil_state_quaternion(s.hil_state(4000, (0.0, 0.0, -10.0), (0.0, 0.0, 0.0), q, (0, 0, 0),
                                                  (0.0, 0.0, -G)))
    msgs = _decode_all(raw)
    assert [m.get_type() for m in msgs] == ["HIL_SENSOR", "HIL_GPS", "HIL_STATE_QUATERNION"]
    hs, hg, hq = msgs
    assert [m.get_header().seq for m in msgs] == [0, 1, 2]
    assert hs.time_usec == 4000 and hs.id == 0
    # every group complete on sample 0 (PX4 checks the group's bits together)
    assert hs.fields_updated & FIELDS_IMU == FIELDS_IMU
    assert hs.fields_updated & FIELDS_MAG == FIELDS_MAG
    assert hs.fields_updated & FIELDS_BARO == FIELDS_BARO
    assert hs.fields_updated & 0x0400 == 0          # no differential pressure
    assert (hs.xacc, hs.yacc) == (0.0, 0.0) and hs.zacc == pytest.approx(-G, abs=1e-5)
    assert (hs.xgyro, hs.ygyro, hs.zgyro) == pytest.approx((0.01, -0.02, 0.03), abs=1e-7)
    mag = np.array([hs.xmag, hs.ymag, hs.zmag])
    assert np.linalg.norm(mag) == pytest.approx(MAG_STRENGTH_GAUSS, rel=1e-5)
    # heading East: the field's North component appears on body -y, East on body +x
    ned = s.mag_ned
    assert mag == pytest.approx([ned[1], -ned[0], ned[2]], abs=1e-6)
    alt = HOME_ALT_M + 10.0
    assert hs.pressure_alt == pytest.approx(alt, abs=1e-3)
    assert hs.abs_pressure == pytest.approx(1013.25 * (1 - 2.25577e-5 * alt) ** 5.25588, rel=1e-6)
    assert 950.0 < hs.abs_pressure < 960.0 and hs.temperature == pytest.approx(15 - 0.0065 * alt, abs=1e-4)
    # GPS: fix 3D, >= 6 satellites, a point 100 m north of home
    assert hg.fix_type == 3 and hg.satellites_visible >= 6 and hg.eph > 0 and hg.epv > 0
    dlat = math.radians(hg.lat * 1e-7 - HOME_LAT_DEG)
    assert dlat * 6371000.0 == pytest.approx(100.0, abs=0.02)
    assert hg.lon * 1e-7 == pytest.approx(HOME_LON_DEG, abs=1e-7)
    assert hg.alt == round(alt * 1000) and (hg.vn, hg.ve, hg.vd) == (100, 200, -50)
    assert hg.cog == round(math.degrees(math.atan2(2.0, 1.0)) * 100)
    assert hq.attitude_quaternion == pytest.approx(q, abs=1e-7) and hq.zacc == -1000
    # mag and baro refresh at their own rates, groups flagged only then
    _, f1 = s.hil_sensor(1, (0, 0, 0), q, (0, 0, 0), (0, 0, -G))
    assert f1 == FIELDS_IMU


def test_actuator_controls_stream_parsing_is_robust():
    ref = M.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = b"".join(M.MAVLink_hil_actuator_controls_message(4000 * i, [0.1 * i] * 4 + [0.0] * 12, 129, 1).pack(ref)
                      for i in range(1, 6))
    bad = bytearray(frames[:30])
    bad[-3] ^= 0xFF                                  # first frame corrupted (CRC fails)
    codec = HilCodec()
    got = []
    data = bytes(b"\x00\x13garbage" + bad + frames[30:])
    for i in range(0, len(data), 7):                # arbitrary TCP chunking
        got += codec.feed(data[i:i + 7])
    assert [m.time_usec for m in got] == [8000, 12000, 16000, 20000]
    assert got[0].controls[:4] == pytest.approx([0.2] * 4) and got[0].mode & 128
    assert codec.bad_frames >= 1


# ------------------------------------------------------------------ airframe
def test_airframe_matches_vehicle_and_plant_yaw_convention():
    p = af.px4_params(VEHICLE)
    assert p["CA_ROTOR_COUNT"] == 4
    wm = moment_map(VEHICLE)     # plant: column i = [-y_i, x_i, s_i kappa]
    for n in range(4):
        assert (p[f"CA_ROTOR{n}_PX"], p[f"CA_ROTOR{n}_PY"]) == (VEHICLE.rotors[n].x_m, VEHICLE.rotors[n].y_m)
        assert p[f"CA_ROTOR{n}_KM"] == pytest.approx(wm[2, n])       # PX4 yaw torque KM*T about FRD z
    assert p["MPC_THR_HOVER"] == pytest.approx(VEHICLE.mass_kg * G / 4 / VEHICLE.thrust_max_n, abs=1e-4)
    # the shipped files are what the generator makes of the bundled vehicle
    assert (DATA / "px4" / "22100_none_pmrac_quadx").read_text() == af.airframe_text(VEHICLE)
    env_lines = (DATA / "px4" / "px4_sih_quadx.env").read_text().splitlines()
    assert env_lines == [f"{k}={v}" for k, v in af.px4_env(VEHICLE).items()]
    assert af.rotor_map(VEHICLE, af.read_airframe(DATA / "px4" / "22100_none_pmrac_quadx")) == (0, 1, 2, 3)


def test_rotor_map_follows_the_airframe_and_rejects_a_foreign_one(tmp_path):
    p = af.px4_params(VEHICLE)
    swapped = dict(p)
    for key in ("PX", "PY", "KM"):  # PX4 numbering with rotors 0 and 2 exchanged
        swapped[f"CA_ROTOR0_{key}"], swapped[f"CA_ROTOR2_{key}"] = p[f"CA_ROTOR2_{key}"], p[f"CA_ROTOR0_{key}"]
    assert af.rotor_map(VEHICLE, swapped) == (2, 1, 0, 3)
    iris = tmp_path / "iris"
    iris.write_text("param set-default CA_ROTOR_COUNT 4\n" + "".join(
        f"param set-default CA_ROTOR{n}_PX {x}\nparam set-default CA_ROTOR{n}_PY {y}\n"
        for n, (x, y) in enumerate([(0.1515, 0.245), (-0.1515, -0.1875), (0.1515, -0.245), (-0.1515, 0.1875)])))
    with pytest.raises(ValueError, match="CA_ROTOR0 .* matches no single rotor"):
        af.rotor_map(VEHICLE, af.read_airframe(iris))


# ------------------------------------------------------------------ fake PX4 over TCP
class FakePx4:
    """Minimal PX4 simulator_mavlink stand-in: TCP client, answers each HIL_SENSOR after the first
    ``silent`` ones with HIL_ACTUATOR_CONTROLS (armed, hover thrust + altitude PD on the barometer)."""

    def __init__(self, port: int, *, silent: int = 12, alt_ref_m: float = 1.0, stop_after: int | None = None,
                 nan_at: tuple = (), garbage: bool = False, pause_at: int | None = None, answer_every: int = 1):
        self.port, self.silent, self.alt_ref = port, silent, alt_ref_m
        self.answer_every = answer_every
        self.stop_after, self.nan_at, self.garbage = stop_after, set(nan_at), garbage
        self.pause_at, self.paused, self.resume = pause_at, threading.Event(), threading.Event()
        self.sensor_times: list[int] = []
        self.fields: list[int] = []
        self.gps_at: list[int] = []
        self.vision: list[tuple] = []        # (sample number, x, y, z, estimator_type, frame, x variance)
        self.state_n = 0
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.hover = af.hover_command(VEHICLE)
        self._alt0 = None
        self._vd = 0.0

    def start(self):
        self.thread.start()
        return self

    def _run(self):
        try:
            self._loop()
        except BaseException as exc:  # noqa: BLE001 - re-raised by the test
            self.error = exc

    def _loop(self):
        deadline = time.monotonic() + 120.0  # the simulator may compile its kernels first (cold cache)
        while True:
            try:
                sock = socket.create_connection(("127.0.0.1", self.port), timeout=5.0)
                break
            except ConnectionRefusedError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(120.0)   # lockstep like PX4: wait for the plant (it may be compiling its kernels)
        mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
        with sock:
            while True:
                if self.garbage:
                    sock.sendall(b"\xfd\x09" + bytes(range(40)))
                try:
                    data = sock.recv(65536)
                except (ConnectionResetError, socket.timeout):
                    return
                if not data:
                    return
                for m in mav.parse_buffer(data) or []:
                    kind = m.get_type()
                    if kind == "HIL_GPS":
                        self.gps_at.append(len(self.sensor_times))
                        self._vd = m.vd / 100.0
                    elif kind == "HIL_STATE_QUATERNION":
                        self.state_n += 1
                    elif kind == "ODOMETRY":
                        self.vision.append((len(self.sensor_times), m.x, m.y, m.z, m.estimator_type, m.frame_id,
                                            m.pose_covariance[0]))
                    elif kind == "HIL_SENSOR":
                        self.sensor_times.append(m.time_usec)
                        self.fields.append(m.fields_updated)
                        if m.fields_updated & FIELDS_BARO == FIELDS_BARO:
                            if self._alt0 is None:
                                self._alt0 = m.pressure_alt
                            self._alt = m.pressure_alt - self._alt0
                        n = len(self.sensor_times)
                        if self.garbage or n <= self.silent:
                            continue
                        if self.stop_after is not None and n > self.stop_after:
                            continue
                        if n % self.answer_every:
                            continue
                        if n == self.pause_at:
                            self.paused.set()
                            self.resume.wait(30)
                        u = self.hover + 0.15 * (self.alt_ref - self._alt) + 0.15 * self._vd
                        u = min(max(u, 0.0), 1.0)
                        c = [math.nan if n in self.nan_at else u] + [u] * 3
                        sock.sendall(M.MAVLink_hil_actuator_controls_message(
                            m.time_usec, c + [0.0] * 12, 128 | 1, 1).pack(mav))


def _scenario_file(tmp_path) -> Path:
    f = tmp_path / "hil.toml"
    f.write_text(hover_scenario_toml(DATA / "vehicles" / "px4_sih_quadx.toml", 10.0, head='name = "hil_fake"\nseed = 3',
                                     altitude_m=1.0,
                                     events=[dict(t_s=1.0, type="wind", speed_m_s=2.0, from_deg=270.0)]))
    return f


def test_lockstep_against_a_fake_px4_rises_holds_and_injects(tmp_path):
    sc = load_scenario(_scenario_file(tmp_path))
    # the injection port: we listen like a ground station / `pmrac-mav inject` would
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(0.01)
    log = tmp_path / "truth.csv"
    opt = HilOptions(port=0, speed=None, duration_s=6.0, log_path=str(log), boot_wait_s=0.02,
                     inject_url=f"udpout:127.0.0.1:{gcs.getsockname()[1]}", timeline_start="boot")
    sim = from_scenario(sc, options=opt)
    port = sim.listen()
    fake = FakePx4(port, nan_at=(300, 301), pause_at=876).start()
    run = threading.Thread(target=sim.run, daemon=True)
    run.start()
    # live injection while it flies, over the plant's own port: the fake PX4 holds sample 875 (t = 3.5 s)
    # until the PARAM_SETs are on their way, so they land at a known instant (lockstep: the plant waits)
    gm = M.MAVLink(None, srcSystem=255, srcComponent=190)
    peer, values, t0 = None, {}, time.monotonic()
    while time.monotonic() - t0 < 150 and len(values) < 2 and run.is_alive():  # cold cache: compiles first
        if peer is not None and fake.paused.is_set() and not fake.resume.is_set():
            # all four motors at 0.9 (SIM_ENGINE_FAIL mask, INT32 bytewise as PX4): thrust stays symmetric
            gcs.sendto(M.MAVLink_param_set_message(1, 1, b"SIM_ENGINE_MUL", 0.9, M.MAV_PARAM_TYPE_REAL32)
                       .pack(gm), peer)
            gcs.sendto(M.MAVLink_param_set_message(1, 1, b"SIM_ENGINE_FAIL", struct.unpack("<f", struct.pack(
                "<i", 15))[0], M.MAV_PARAM_TYPE_INT32).pack(gm), peer)
            time.sleep(0.05)
            fake.resume.set()
        try:
            data, addr = gcs.recvfrom(4096)
        except socket.timeout:
            continue
        for m in gm.parse_buffer(data) or []:
            if m.get_type() == "HEARTBEAT":
                assert m.autopilot == M.MAV_AUTOPILOT_PX4
                peer = addr
            elif m.get_type() == "PARAM_VALUE":
                values[m.param_id] = m.param_value
    fake.resume.set()
    run.join(60)
    gcs.close()
    assert not run.is_alive()
    fake.thread.join(10)
    assert fake.error is None
    s = sim.summary()
    assert values["SIM_ENGINE_MUL"] == pytest.approx(0.9)
    assert struct.unpack("<i", struct.pack("<f", values["SIM_ENGINE_FAIL"]))[0] == 15
    assert sim.plant.efficiency == pytest.approx([0.9] * 4)
    assert s["injections"]["param_set"] == 2
    # PX4's clock: starts at 4000 us, exactly +4000 per sample
    t = np.array(fake.sensor_times)
    assert t[0] == 4000 and np.all(np.diff(t) == 4000)
    assert len(t) == s["samples"] == 1500
    # lockstep: once answered, every sample was answered before the plant stepped
    assert s["unanswered_boot_samples"] >= 12
    assert s["answers"] == s["samples"] - s["unanswered_boot_samples"]
    assert s["stale_answers"] == 0 and s["nonfinite_controls"] == 2 and not s["crashed"]
    # rates: GPS every 25 samples (10 Hz), mag every 2, baro every 5
    assert np.all(np.diff(fake.gps_at) == 25)
    f = np.array(fake.fields)
    assert np.all(((f & FIELDS_MAG) == FIELDS_MAG) == (np.arange(len(f)) % 2 == 0))
    assert np.all(((f & FIELDS_BARO) == FIELDS_BARO) == (np.arange(len(f)) % 5 == 0))
    assert fake.state_n == 300
    # the vehicle rose to the fake's 1 m and held it (truth log)
    rows = list(csv.DictReader(log.open()))
    d = np.array([float(r["pos_d_m"]) for r in rows])
    tt = np.array([float(r["t_s"]) for r in rows])
    assert d.min() < -0.6
    assert np.all(np.abs(d[(tt > 3.0) & (tt <= 3.5)] + 1.0) < 0.25)
    # after all four efficiencies drop to 0.9 the fake's P-only altitude loop sags (about 0.33 m)
    assert np.all((d[tt > 5.0] > -1.0) & (d[tt > 5.0] < -0.5)) and d[-1] > d[tt <= 3.5][-1] + 0.15
    # the scenario timeline acted on the plant: 2 m/s wind towards East from t = 1 s
    we = np.array([float(r["wind_e_m_s"]) for r in rows])
    assert np.all(we[tt < 0.99] == 0.0) and np.all(we[tt > 1.01] == pytest.approx(2.0))
    assert float(rows[-1]["pos_e_m"]) > 0.5
    lam = np.array([[float(r[f"lambda_{i}"]) for i in range(1, 5)] for r in rows])
    assert np.all(lam[tt <= 3.5] == 1.0) and np.all(lam[tt > 3.51] == pytest.approx(0.9))


def test_controls_reach_vehicle_rotors_through_the_map():
    sim = HilSimulator(VEHICLE, rotor_map=(2, 1, 0, 3), options=HilOptions(inject_url=None))
    msg = M.MAVLink_hil_actuator_controls_message(4000, [0.1, 0.2, 0.3, 1.7] + [0.0] * 12, 128, 1)
    sim._take_controls(msg)
    sim._apply_controls()
    assert sim.motor_cmd == pytest.approx([0.3, 0.2, 0.1, 1.0]) and sim.stats["clamped_controls"] == 1
    sim._take_controls(M.MAVLink_hil_actuator_controls_message(8000, [0.5] * 16, 0, 1))   # disarmed
    sim._apply_controls()
    assert not sim.armed and np.all(sim.motor_cmd == 0.0)


# ------------------------------------------------------------------ bad input: one line, exit 1/2
def _cli(args, capsys):
    rc = main(["px4sim", "--quiet", "--no-inject", *args])
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err


HOVER = str(DATA / "scenarios" / "hover.toml")


def test_port_in_use_and_px4_never_connecting(capsys):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    port = s.getsockname()[1]
    try:
        rc, err = _cli(["--scenario", HOVER, "--px4-port", str(port)], capsys)
    finally:
        s.close()
    assert rc == 1 and len(err) == 1 and "already in use" in err[0]
    rc, err = _cli(["--scenario", HOVER, "--px4-port", str(port), "--connect-timeout", "0.3"], capsys)
    assert rc == 1 and len(err) == 1 and "did not connect" in err[0]


@pytest.mark.parametrize("kind", ["silent", "stops", "garbage"])
def test_px4_not_answering_or_malformed(kind, capsys):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    fake = FakePx4(port, silent=10 ** 9 if kind == "silent" else 12, stop_after=40 if kind == "stops" else None,
                   garbage=kind == "garbage").start()
    rc, err = _cli(["--scenario", HOVER, "--px4-port", str(port), "--free", "--first-answer-timeout", "0.5",
                    "--answer-timeout", "0.5"], capsys)
    fake.thread.join(10)
    assert rc == 1 and len(err) == 1, err
    assert {"silent": "sent no HIL_ACTUATOR_CONTROLS", "stops": "stopped answering",
            "garbage": "malformed MAVLink frames"}[kind] in err[0]


def test_bad_arguments_and_missing_px4(tmp_path, capsys, monkeypatch):
    rc, err = _cli(["--scenario", HOVER, "--speed", "-1"], capsys)
    assert rc == 2 and len(err) == 1 and "--speed" in err[0]
    bad = tmp_path / "bad.toml"
    bad.write_text("duration_s = 'x'\n")
    rc, err = _cli(["--scenario", str(bad)], capsys)
    assert rc == 2 and len(err) == 1
    rc, err = _cli(["--scenario", HOVER, "--log", str(tmp_path / "no" / "such" / "dir.csv")], capsys)
    assert rc == 2 and len(err) == 1 and "does not exist" in err[0]
    monkeypatch.setenv("PX4_SITL_DIR", str(tmp_path / "nowhere"))
    rc, err = _cli(["--scenario", HOVER, "--with-px4"], capsys)
    assert rc == 1 and len(err) == 1 and "PX4 not found at PX4_SITL_DIR" in err[0]
    monkeypatch.delenv("PX4_SITL_DIR")
    rc, err = _cli(["--scenario", HOVER, "--with-px4"], capsys)
    assert rc == 1 and len(err) == 1 and "set PX4_SITL_DIR" in err[0]


def test_same_answers_same_flight(tmp_path):
    """Deterministic: two runs against the same (deterministic) autopilot give identical truth logs."""
    sc = load_scenario(_scenario_file(tmp_path))
    logs = []
    for i in range(2):
        log = tmp_path / f"truth{i}.csv"
        sim = from_scenario(sc, options=HilOptions(port=0, speed=None, duration_s=1.5, log_path=str(log),
                                                   boot_wait_s=0.5, inject_url=None, timeline_start="boot"))
        fake = FakePx4(sim.listen(), silent=2).start()
        sim.run()
        fake.thread.join(10)
        assert sim.summary()["unanswered_boot_samples"] == 2
        logs.append(log.read_text())
    assert logs[0] == logs[1] and len(logs[0].splitlines()) == 76


def test_vision_odometry_encoding_and_stream(tmp_path):
    """The external-vision option: ODOMETRY position fixes PX4's simulator_mavlink publishes as
    vehicle_visual_odometry (estimator type VISION, NED, variance = the noise), after the sample's
    HIL_SENSOR (so PX4 stamps them with that sample's time), every ``vision_every`` samples, near the
    truth; and the EKF2 parameters that go with it."""
    s = HilSensors(HilNoise(vision_pos_m=0.02), np.random.default_rng(1))
    fix = s.vision_odometry(8000, (1.0, -2.0, -3.0))
    (m,) = _decode_all(HilCodec().odometry(fix))
    assert m.get_type() == "ODOMETRY" and m.time_usec == 8000
    assert m.estimator_type == M.MAV_ESTIMATOR_TYPE_VISION and m.frame_id == M.MAV_FRAME_LOCAL_NED
    assert (m.x, m.y, m.z) == pytest.approx((1.0, -2.0, -3.0), abs=0.1) and (m.x, m.y, m.z) != (1.0, -2.0, -3.0)
    assert m.pose_covariance[0] == m.pose_covariance[6] == m.pose_covariance[11] == pytest.approx(4e-4)
    assert all(math.isnan(v) for v in (*m.q, m.vx, m.rollspeed))          # position only
    assert HilSensors(HilNoise.perfect()).vision_odometry(0, (1.0, 2.0, 3.0))["x"] == 1.0
    with pytest.raises(ValueError, match="vision_pos_m"):
        HilNoise(vision_pos_m=-1.0)
    with pytest.raises(ValueError, match="vision odometry"):
        HilOptions(vision_every=-1)
    # on the wire: one fix every 5 samples, in the same write right after that sample's HIL_SENSOR
    sc = load_scenario(_scenario_file(tmp_path))
    sim = from_scenario(sc, options=HilOptions(port=0, speed=None, duration_s=0.4, boot_wait_s=0.5, inject_url=None,
                                               timeline_start="boot", vision_every=af.VISION_EVERY))
    fake = FakePx4(sim.listen(), silent=2).start()
    sim.run()
    fake.thread.join(10)
    assert fake.error is None
    assert [v[0] for v in fake.vision] == list(range(1, 101, 5))
    assert all(v[4] == M.MAV_ESTIMATOR_TYPE_VISION and v[5] == M.MAV_FRAME_LOCAL_NED for v in fake.vision)
    assert max(abs(v[1]) + abs(v[2]) for v in fake.vision) < 0.1        # near the take-off point
    # EKF2 set-ups: PX4 defaults, noise floors matched to the plant, motion capture
    assert af.estimator_params("gps") == {}
    n = HilNoise()
    assert af.estimator_params("gps-matched", n) == {"EKF2_GPS_P_NOISE": n.gps_h_white_m,
                                                     "EKF2_GPS_V_NOISE": n.gps_vel_m_s,
                                                     "EKF2_BARO_NOISE": n.baro_alt_m}
    vis = af.estimator_params("vision", n)
    assert vis["EKF2_GPS_CTRL"] == 0 and vis["EKF2_EV_CTRL"] == 3 and vis["EKF2_HGT_REF"] == 3
    assert vis["EKF2_EVP_NOISE"] == n.vision_pos_m
    assert af.px4_env(VEHICLE, vis)["PX4_PARAM_EKF2_EV_CTRL"] == "3"
    assert "param set-default EKF2_GPS_CTRL 0" in af.airframe_text(VEHICLE, vis)
    with pytest.raises(ValueError, match="estimator source"):
        af.estimator_params("lidar")


def test_estimator_options_on_the_command_line(capsys):
    assert main(["px4sim", "--print-airframe", "env", "--estimator", "vision"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "PX4_PARAM_EKF2_GPS_CTRL=0" in out and "PX4_PARAM_CA_ROTOR_COUNT=4" in out
    assert main(["px4sim", "--print-airframe", "file", "--estimator", "gps-matched"]) == 0
    assert "param set-default EKF2_GPS_P_NOISE 0.05" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        main(["px4sim", "--print-airframe", "env", "--estimator", "lidar"])
    assert exc.value.code == 2
    capsys.readouterr()
    assert main(["fly", "hover", "--px4-estimator", "vision"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--px4-estimator is for --autopilot px4" in err[0]


def test_a_starved_paced_simulator_slips_instead_of_flying_open_loop(tmp_path):
    """The simulator's process losing the CPU for 0.3 s (a loaded machine) must not make it catch up by
    stepping the missed samples back to back on PX4's stale outputs: the pacing clock slips, every
    sample still waits for its answer, and the slip is reported."""
    sc = load_scenario(_scenario_file(tmp_path))
    sim = from_scenario(sc, options=HilOptions(port=0, speed=1.0, duration_s=1.0, boot_wait_s=0.5, inject_url=None,
                                               timeline_start="boot", hold_last=True, answer_timeout_s=2.0))
    step = sim.plant.step
    calls = {"n": 0}
    walls: list[float] = []

    def starved_step(*a, **kw):
        calls["n"] += 1
        if calls["n"] == 100:
            time.sleep(0.3)
        walls.append(time.monotonic())
        return step(*a, **kw)

    sim.plant.step = starved_step
    fake = FakePx4(sim.listen(), silent=2).start()
    t0 = time.monotonic()
    sim.run()
    fake.thread.join(10)
    s = sim.summary()
    assert time.monotonic() - t0 >= 1.25           # 1 s simulated + the 0.3 s the process was starved
    after = np.asarray(walls[100:]) - walls[99]    # plant steps after the starved one, wall time
    assert np.count_nonzero(after < 0.06) <= 25, after[:40]   # paced (4 ms), not the 75-sample backlog at once
    assert s["late_samples"] >= 1 and s["pace_slipped_ms"] >= 250.0, s     # more on a loaded machine
    assert s["pace_late_max_ms"] >= 250.0


def test_hold_last_steps_on_the_wall_clock_when_px4_answers_at_a_lower_rate(tmp_path):
    """PX4 fed by an offboard controller answers only when that controller commands (here every 3rd
    sample): with hold_last the paced plant holds the last outputs in between; PX4 falling silent is
    still an error; a free-running run cannot hold."""
    sc = load_scenario(_scenario_file(tmp_path))
    with pytest.raises(ValueError, match="paced run"):
        HilOptions(speed=None, hold_last=True)
    sim = from_scenario(sc, options=HilOptions(port=0, speed=4.0, duration_s=1.2, boot_wait_s=0.5, inject_url=None,
                                               timeline_start="boot", hold_last=True, answer_timeout_s=2.0))
    fake = FakePx4(sim.listen(), silent=2, answer_every=3).start()
    t0 = time.monotonic()
    sim.run()
    fake.thread.join(10)
    s = sim.summary()
    assert s["simulated_s"] == pytest.approx(1.2)
    assert 80 <= s["answers"] <= 110 and s["held_samples"] >= 180, s     # 300 samples, a third answered
    assert time.monotonic() - t0 < 20.0
    sim = from_scenario(sc, options=HilOptions(port=0, speed=4.0, duration_s=5.0, boot_wait_s=0.5, inject_url=None,
                                               timeline_start="boot", hold_last=True, answer_timeout_s=0.5))
    fake = FakePx4(sim.listen(), silent=2, stop_after=60).start()
    with pytest.raises(HilError, match="PX4 stopped answering"):
        sim.run()
    fake.thread.join(10)


def _fake_px4_build(tmp_path, body: str) -> Path:
    """A directory that looks like a PX4 SITL build; bin/px4 is a small Python script."""
    import sys

    build = tmp_path / "build"
    (build / "bin").mkdir(parents=True)
    (build / "etc" / "init.d-posix").mkdir(parents=True)
    (build / "etc" / "init.d-posix" / "rcS").write_text("# fake\n")
    exe = build / "bin" / "px4"
    exe.write_text(f"#!{sys.executable}\nimport os, sys, time\n{body}\n")
    exe.chmod(0o755)
    return build


@pytest.mark.parametrize("kind", ["exits", "hangs"])
def test_with_px4_failures_end_every_process(kind, tmp_path, capsys, monkeypatch):
    pidfile = tmp_path / "px4.pid"
    body = (f"open({str(pidfile)!r}, 'w').write(str(os.getpid()))\n"
            + ("print('ERROR [px4] boom', flush=True); sys.exit(3)" if kind == "exits" else "time.sleep(300)"))
    monkeypatch.setenv("PX4_SITL_DIR", str(_fake_px4_build(tmp_path, body)))
    rc, err = _cli(["--scenario", HOVER, "--with-px4", "--connect-timeout", "1"], capsys)
    assert rc == 1 and len(err) == 1, err
    assert ("PX4 exited (status 3)" in err[0] and "boom" in err[0]) if kind == "exits" else "did not connect" in err[0]
    pid = int(pidfile.read_text())
    with pytest.raises(ProcessLookupError):     # ended (and reaped) by px4sim
        import os

        os.kill(pid, 0)


def test_sigterm_ends_cleanly_with_the_truth_log(tmp_path):
    import signal
    import subprocess
    import sys

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    log = tmp_path / "truth.csv"
    proc = subprocess.Popen([sys.executable, "-m", "pmrac_mav.cli", "px4sim", "--scenario", HOVER, "--px4-port",
                             str(port), "--speed", "1", "--no-inject", "--log", str(log)],
                            stderr=subprocess.PIPE, text=True)
    try:
        fake = FakePx4(port).start()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 150 and len(fake.sensor_times) < 150:
            time.sleep(0.05)
        assert len(fake.sensor_times) >= 150
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    fake.thread.join(10)
    assert proc.returncode == 130
    assert err.strip().splitlines()[-1] == "pmrac-mav px4sim: interrupted"
    assert "lockstep" in err and "Traceback" not in err
    rows = log.read_text().splitlines()
    assert rows[0].startswith("t_s,px4_time_us,armed") and len(rows) > 10


def test_px4_running_reads_px4s_own_lock(tmp_path):
    """An instance is taken while a process holds the POSIX record lock on /tmp/px4_lock-N (what a
    running PX4 holds); a lock file or shell socket left by a killed PX4 does not block it."""
    import subprocess
    import sys

    from sitl.px4_hil.px4 import px4_running

    n = 97                                   # outside every range this project starts PX4 in
    lock = Path(f"/tmp/px4_lock-{n}")
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, os, sys, time\n"
        f"fd = os.open('{lock}', os.O_RDWR | os.O_CREAT, 0o666)\n"
        "fcntl.lockf(fd, fcntl.LOCK_EX)\nprint('held', flush=True)\ntime.sleep(60)\n")],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert px4_running(n)
    finally:
        holder.kill()
        holder.wait()
    assert lock.exists() and not px4_running(n)      # the file stays behind, the lock went with the process
    lock.unlink()
    assert not px4_running(n)
