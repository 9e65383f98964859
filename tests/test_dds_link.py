"""DDS link (pmrac_mav.link.dds) and the SITL's DDS face (sitl.dds_face), on loopback.

Needs the ``dds`` extra (cyclonedds); skipped with that reason otherwise. Every
test that opens a participant uses its own DDS domain (derived from the
process id) and cyclonedds configured for 127.0.0.1 only (no multicast).
"""

from __future__ import annotations

import asyncio
import math
import os
import time
from pathlib import Path

import pytest

pytest.importorskip("cyclonedds", reason="DDS tests need the dds extra: pip install 'pmrac-mav[dds]'")

from pmrac_mav.link.autopilot import (  # noqa: E402
    AckResult, AttitudeSample, Command, CommandAck, CommandKind, LandedState, MotorCommand, PositionSample,
    VehicleStatus,
)
from pmrac_mav.link.dds import gen_px4_msgs, px4_msgs as P  # noqa: E402
from pmrac_mav.link.dds.link import DdsAutopilot, diagnose_topics, motor_map, propagate  # noqa: E402
from pmrac_mav.link.dds.participant import DdsError, DdsUnavailable, network_config, topic_name  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
_DOMAIN = [100 + (os.getpid() % 40) * 3]


def next_domain() -> int:
    _DOMAIN[0] += 1
    return _DOMAIN[0] % 233


# --------------------------------------------------------------------------- types and names
def test_wire_sizes_match_px4_micro_cdr():
    # the layout PX4's Micro-CDR serialiser writes (its size algorithm, in the generator) is what
    # cyclonedds puts after the 4-byte encapsulation header, for every generated message
    for name, cls in P.MESSAGES.items():
        assert len(cls().serialize()) - 4 == cls.UCDR_SIZE, name
    assert P.ActuatorMotors.UCDR_SIZE == 68  # 8 + 8 + 2 + 2 (padding) + 12 x 4
    m = P.ActuatorMotors(timestamp=7, timestamp_sample=9, control=[math.nan] + [0.25] * 11)
    back = P.ActuatorMotors.deserialize(m.serialize())
    assert back.timestamp == 7 and back.timestamp_sample == 9 and math.isnan(back.control[0])
    assert back.control[1] == 0.25


def test_topic_names_carry_px4_message_versions():
    assert topic_name("fmu/out/vehicle_status", P.VehicleStatus) == f"rt/fmu/out/vehicle_status_v{P.VehicleStatus.MESSAGE_VERSION}"
    assert topic_name("/fmu/in/actuator_motors", P.ActuatorMotors) == "rt/fmu/in/actuator_motors"
    assert topic_name("fmu/out/vehicle_odometry", P.VehicleOdometry, "px4_1") == "rt/px4_1/fmu/out/vehicle_odometry"
    names = {t[0] for t in P.TOPICS}
    assert {"fmu/in/actuator_motors", "fmu/in/offboard_control_mode", "fmu/out/vehicle_odometry"} <= names


def test_generated_module_matches_the_px4_tree():
    from sitl.dds_px4 import px4_source_dir
    src = px4_source_dir()
    if src is None:
        pytest.skip("PX4_SITL_DIR is not set to a PX4-Autopilot tree: cannot check px4_msgs.py against its .msg files")
    text = gen_px4_msgs.generate(src)
    checked_in = (ROOT / "pmrac_mav" / "link" / "dds" / "px4_msgs.py").read_text()
    assert text == checked_in, "px4_msgs.py differs from the PX4 tree: python -m pmrac_mav.link.dds.gen_px4_msgs " + str(src)


def test_msg_parser_rejects_what_it_cannot_represent(tmp_path):
    (tmp_path / "msg" / "versioned").mkdir(parents=True)
    (tmp_path / "msg" / "Bad.msg").write_text("uint64 timestamp\nEscReport[8] esc\n")
    with pytest.raises(gen_px4_msgs.MsgError, match="nested type"):
        gen_px4_msgs.parse_msg(tmp_path / "msg" / "Bad.msg")
    (tmp_path / "msg" / "Ok.msg").write_text("uint32 MESSAGE_VERSION = 3\nuint64 timestamp # c\nfloat32[4] q\n")
    fields, consts = gen_px4_msgs.parse_msg(tmp_path / "msg" / "Ok.msg")
    assert fields == [("uint64", None, "timestamp"), ("float32", 4, "q")] and consts["MESSAGE_VERSION"] == 3


def test_loopback_network_config():
    xml = network_config()
    assert 'address="127.0.0.1"' in xml and "<AllowMulticast>false</AllowMulticast>" in xml
    assert '<Peer address="127.0.0.1"/>' in xml


# --------------------------------------------------------------------------- motor order, attitude propagation
def test_motor_map_from_geometry():
    from pmrac_mav.config.vehicle import load_vehicle
    v = load_vehicle(ROOT / "configs" / "vehicles" / "px4_sih_quadx.toml")
    assert motor_map([(r.x_m, r.y_m) for r in v.rotors]) == (0, 1, 2, 3)  # this project's order = CA_ROTOR0..3
    # a vehicle numbered FL, FR, RR, RL maps onto PX4's FR, RL, FL, RR slots
    assert motor_map([(0.2, -0.2), (0.2, 0.2), (-0.2, 0.2), (-0.2, -0.2)]) == (2, 0, 3, 1)
    with pytest.raises(DdsError, match="same quad-X corner"):
        motor_map([(0.2, 0.2), (0.3, 0.1), (-0.2, 0.2), (-0.2, -0.2)])
    with pytest.raises(DdsError, match="not a PX4 quad-X corner"):
        motor_map([(0.0, 0.2), (0.2, 0.2), (-0.2, 0.2), (-0.2, -0.2)])


def test_attitude_propagation_is_exact_for_constant_rates():
    q = propagate((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.5)  # 0.5 rad about body z
    assert q[0] == pytest.approx(math.cos(0.25), abs=1e-12) and q[3] == pytest.approx(math.sin(0.25), abs=1e-12)
    q2 = propagate(propagate((1.0, 0.0, 0.0, 0.0), (0.3, -0.2, 0.1), 0.01), (0.3, -0.2, 0.1), 0.01)
    q1 = propagate((1.0, 0.0, 0.0, 0.0), (0.3, -0.2, 0.1), 0.02)
    assert max(abs(a - b) for a, b in zip(q1, q2)) < 1e-12


# --------------------------------------------------------------------------- link logic without a network
class _Writer:
    def __init__(self):
        self.items = []

    def __call__(self, sample):
        self.items.append(sample)


def _offline_link(**kw):
    link = DdsAutopilot(**kw)
    link._msgs = P
    link._w = {k: _Writer() for k in ("offboard", "motors", "command", "thrust")}
    link._closed = False
    got = []
    link.set_receiver(got.append)
    return link, got


def _odom(t_us, pos=(0.0, 0.0, -1.0), q=(1.0, 0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0)):
    return P.VehicleOdometry(timestamp=t_us, timestamp_sample=t_us, pose_frame=1, velocity_frame=1,
                             position=list(pos), q=list(q), velocity=[0.0, 0.1, 0.0], angular_velocity=list(w))


def test_link_samples_times_and_position_decimation():
    link, got = _offline_link()
    base = 1_797_000_000_000_000  # PX4 stamps in the agent's (UNIX) time base
    for k in range(100):  # 500 Hz odometry, position asked at 50 Hz (the default)
        link._on_odometry(_odom(base + 2000 * k), 0.0)
    att = [s for s in got if type(s) is AttitudeSample]
    pos = [s for s in got if type(s) is PositionSample]
    assert len(att) == 100
    assert 10 <= len(pos) <= 12  # one per 20 ms bucket (+ the first samples before the rate is known)
    assert att[0].t_us > 0 and att[0].t_us < 20_000_000  # small times of one clock
    assert att[1].t_us - att[0].t_us == 2000
    late = [s.t_us + link._base_us for s in pos[3:]]
    assert all(t % 20_000 == 0 for t in late)  # the first sample of each outer period: the SITL's grid
    # PX4's real stream: 100 Hz with 8/12 ms jitter, inner loop asked at 100 Hz: nothing is dropped
    link2, got2 = _offline_link()
    link2._period_us["attitude"] = 10_000
    t = base
    for k in range(60):
        t += 8000 if k % 2 else 12000
        link2._on_odometry(_odom(t), 0.0)
    assert sum(type(s) is AttitudeSample for s in got2) == 60


def test_auto_inner_source_prefers_px4_attitude_and_rates_and_falls_back_to_odometry():
    """inner="auto": odometry drives the inner loop until vehicle_attitude + vehicle_angular_velocity
    arrive (a PX4 built with them in dds_topics.yaml); then one sample per rate sample, its attitude
    propagated over a gap; stale or missing attitude -> counted, no sample; rates gone -> odometry again."""
    link, got = _offline_link()
    base = 1_797_000_000_000_000
    for k in range(3):
        link._on_odometry(_odom(base + 8000 * k), 0.0)
    assert sum(type(s) is AttitudeSample for s in got) == 3 and link.counters["inner_from_odometry"] == 3
    t = base + 24_000
    link._on_rates(P.VehicleAngularVelocity(timestamp_sample=t, xyz=[0.0, 0.0, 1.0]), 0.0)
    assert link.counters["rates_before_attitude"] == 1
    link._on_attitude(P.VehicleAttitude(timestamp_sample=t - 4000, q=[1.0, 0.0, 0.0, 0.0]), 0.0)
    got.clear()
    link._on_rates(P.VehicleAngularVelocity(timestamp_sample=t, xyz=[0.0, 0.0, 1.0]), 0.0)
    a = got[-1]
    assert type(a) is AttitudeSample and a.t_us == t - link._base_us and a.omega == (0.0, 0.0, 1.0)
    assert a.q[3] == pytest.approx(math.sin(0.002), abs=1e-9)  # propagated 4 ms at 1 rad/s about z
    link._on_odometry(_odom(t + 1000), 0.0)  # while rate pairs arrive odometry gives positions only
    assert not any(type(s) is AttitudeSample for s in got[1:])
    link._on_rates(P.VehicleAngularVelocity(timestamp_sample=t + 30_000, xyz=[0.0, 0.0, 0.0]), 0.0)
    assert link.counters["rates_attitude_unpaired"] == 1  # attitude 34 ms old: not paired
    link._on_rates(P.VehicleAngularVelocity(timestamp_sample=t + 4000, xyz=[math.nan, 0.0, 0.0]), 0.0)
    assert math.isnan(got[-1].omega[0])  # the companion's gate rejects and counts it
    link._on_odometry(_odom(t + 100_000), 0.0)  # no pair for 96 ms: odometry drives the inner loop again
    assert type(got[-1]) is AttitudeSample and got[-1].t_us == t + 100_000 - link._base_us
    # inner="attitude" on a PX4 without vehicle_angular_velocity: the diagnosis names the topic
    line = diagnose_topics({topic_name(b, P.MESSAGES[n]) for b, n in (
        ("fmu/out/vehicle_odometry", "VehicleOdometry"), ("fmu/out/vehicle_status", "VehicleStatus"),
        ("fmu/out/vehicle_land_detected", "VehicleLandDetected"), ("fmu/out/vehicle_command_ack", "VehicleCommandAck"),
        ("fmu/out/vehicle_attitude", "VehicleAttitude"))}, P, "", 0, ("attitude", "rates"))
    assert "vehicle_angular_velocity" in line and "dds_topics.yaml" in line


def test_link_rejects_non_ned_odometry_and_maps_status_and_acks():
    link, got = _offline_link(system_id=1, component_id=191)
    s = _odom(1000)
    s.pose_frame = 2  # FRD: not a frame the controller can use
    link._on_odometry(s, 0.0)
    assert not got and link.counters["odometry_frame_not_ned"] == 1
    link._on_status(P.VehicleStatus(arming_state=2, nav_state=14, system_id=1), 0.0)
    link._on_status(P.VehicleStatus(arming_state=1, nav_state=4, system_id=7), 0.0)  # another vehicle
    assert got == [VehicleStatus(1, True, "OFFBOARD", True, 0.0)] and link.counters["ignored_foreign"] == 1
    link._on_ack(P.VehicleCommandAck(command=400, result=2, target_system=1, target_component=191), 0.0)
    link._on_ack(P.VehicleCommandAck(command=400, result=0, target_system=1, target_component=55), 0.0)
    assert got[-1] == CommandAck("arm", AckResult.DENIED, 0.0) and link.counters["ack_not_for_us"] == 1
    link._on_landed(P.VehicleLandDetected(landed=True), 0.0)
    assert got[-1] == LandedState(True, 0.0)


def test_link_motor_commands_and_vehicle_commands():
    link, _ = _offline_link(rotor_xy=[(0.2, -0.2), (0.2, 0.2), (-0.2, 0.2), (-0.2, -0.2)], system_id=1)
    link.send(MotorCommand(5000, (0.1, 0.2, math.nan, 1.7)))
    m = link._w["motors"].items[-1]
    assert m.control[2] == pytest.approx(0.1) and m.control[0] == pytest.approx(0.2)  # FL -> slot 2, FR -> 0
    assert math.isnan(m.control[3]) and m.control[1] == 1.0  # NaN = stopped; 1.7 clipped
    assert all(math.isnan(c) for c in m.control[4:]) and m.timestamp == 0 and m.timestamp_sample == 5000
    assert link._w["offboard"].items[-1].direct_actuator
    assert link._w["thrust"].items[-1].xyz[2] == pytest.approx(-(0.1 + 0.2 + 1.0) / 4)
    link.target_system = 4
    link.send(Command(CommandKind.OFFBOARD))
    link.send(Command(CommandKind.ARM, attempt=3))
    off, arm = link._w["command"].items
    assert (off.command, off.param1, off.param2, off.target_system, off.source_component) == (176, 1.0, 6.0, 4, 191)
    assert (arm.command, arm.param1, arm.confirmation, arm.from_external) == (400, 1.0, 2, True)
    with pytest.raises(TypeError):
        link.send("motors please")


def test_diagnosis_of_missing_agent_and_wrong_versions():
    assert "Micro XRCE-DDS agent" in diagnose_topics(set(), P, "", 5)
    wrong = {"rt/fmu/out/vehicle_odometry", "rt/fmu/out/vehicle_status_v3", "rt/fmu/out/vehicle_land_detected",
             "rt/fmu/out/vehicle_command_ack_v1"}
    line = diagnose_topics(wrong, P, "", 0)
    assert "rt/fmu/out/vehicle_status_v3" in line and "vehicle_status_v2" in line and "\n" not in line
    assert "namespace" in diagnose_topics({"rt/px4_1/fmu/out/vehicle_odometry"}, P, "", 0)
    ok = {topic_name(b, P.MESSAGES[n]) for b, n in (("fmu/out/vehicle_odometry", "VehicleOdometry"),
                                                     ("fmu/out/vehicle_status", "VehicleStatus"),
                                                     ("fmu/out/vehicle_land_detected", "VehicleLandDetected"),
                                                     ("fmu/out/vehicle_command_ack", "VehicleCommandAck"))}
    assert diagnose_topics(ok, P, "", 0) is None


def test_missing_extra_is_one_clear_line(monkeypatch):
    import builtins

    from pmrac_mav.link.dds import participant
    real = builtins.__import__

    def fake(name, *a, **kw):
        if name.startswith("cyclonedds"):
            raise ImportError("No module named 'cyclonedds'")
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(DdsUnavailable, match=r"pip install 'pmrac-mav\[dds\]'"):
        participant.require()


# --------------------------------------------------------------------------- over loopback DDS
def _scenario():
    from pmrac_mav.config.scenario import load_scenario
    return load_scenario(ROOT / "configs" / "scenarios" / "hover.toml")


async def _wait(pred, timeout_s):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        await asyncio.sleep(0.02)
    return False


@pytest.mark.slow
def test_face_and_link_handshake_motors_and_offboard_loss():
    """Lockstep SITL DDS face + companion link: OFFBOARD/ARM over vehicle_command, motors applied,
    then the setpoints stop (a lost link): the SITL's failsafe leaves OFFBOARD, reported over DDS."""
    from sitl.dds_face import DdsSitlThread, build_dds_sitl

    dom = next_domain()
    v = build_dds_sitl(scenario=_scenario(), lockstep=True, lockstep_timeout_s=0.3, domain_id=dom)

    async def fly():
        link = DdsAutopilot(domain_id=dom)
        got = {"att": 0, "acks": [], "status": None, "answer": True}

        def rx(s):
            if type(s) is AttitudeSample:
                got["att"] += 1
                if got["answer"]:
                    link.send(MotorCommand(s.t_us, (0.3,) * 4))
            elif type(s) is CommandAck:
                got["acks"].append(s)
            elif type(s) is VehicleStatus:
                got["status"] = s
        link.set_receiver(rx)
        await link.open()
        try:
            assert await _wait(lambda: got["att"] > 400, 30), "no odometry from the SITL's DDS face"
            link.send(Command(CommandKind.OFFBOARD))
            assert await _wait(lambda: got["acks"], 10)
            link.send(Command(CommandKind.ARM))
            assert await _wait(lambda: len(got["acks"]) >= 2, 10)
            assert [a.result for a in got["acks"]] == [AckResult.ACCEPTED, AckResult.ACCEPTED]
            assert await _wait(lambda: got["status"] is not None and got["status"].armed and got["status"].offboard, 10)
            assert await _wait(lambda: v.stats["sp_applied"] > 50, 10)
            assert list(v.core.motor_cmd) == pytest.approx([0.3] * 4)
            got["answer"] = False  # the companion goes silent
            assert await _wait(lambda: got["status"] is not None and not got["status"].offboard, 20)
            assert got["status"].mode in ("AUTO_LOITER", "AUTO_LAND")
            assert v.stats["offboard_losses"] >= 1
        finally:
            await link.close()

    with DdsSitlThread(v):
        asyncio.run(fly())


@pytest.mark.slow
def test_face_rejects_bad_input_and_answers_every_command():
    from sitl.dds_face import DdsSitlThread, build_dds_sitl

    dom = next_domain()
    v = build_dds_sitl(scenario=_scenario(), lockstep=False, domain_id=dom)

    async def go():
        link = DdsAutopilot(domain_id=dom)
        acks = []
        link.set_receiver(lambda s: acks.append(s) if type(s) is CommandAck else None)
        await link.open()
        try:
            assert await _wait(lambda: v.stats["rx_offboard"] >= 0 and link.target_system is not None, 20)
            link._w["motors"](P.ActuatorMotors(control=[math.inf] * 12))  # forged: infinite control
            link.vehicle_command(31000, 1.0)  # unknown command: acknowledged UNSUPPORTED
            link._w["command"](P.VehicleCommand(command=400, param1=1.0, target_system=99, source_system=1,
                                                source_component=191))  # another vehicle's: ignored
            link.vehicle_command(400, math.inf)  # infinite parameter: DENIED
            assert await _wait(lambda: v.stats["sp_rejected"] >= 1 and v.stats["cmd_foreign"] >= 1
                               and v.stats["cmd_not_accepted"] >= 2, 10)
            assert not v.armed
        finally:
            await link.close()

    with DdsSitlThread(v):
        asyncio.run(go())


def test_a_writer_that_goes_away_is_not_a_sample():
    """A disposed / unregistered instance (the peer's writer deleted, its process ending) arrives at
    a reader as a sample without data fields: it is counted and dropped, never handed to a callback
    that reads fields (the SITL's DDS face died on one with an AttributeError)."""
    from cyclonedds.pub import DataWriter

    from pmrac_mav.link.dds.participant import Participant

    dom = next_domain()
    rx, tx = Participant(dom), Participant(dom)
    got = []
    try:
        rx.reader("fmu/in/offboard_control_mode", "OffboardControlMode", got.append)
        w = DataWriter(tx.dp, tx.topic("fmu/in/offboard_control_mode", "OffboardControlMode"), qos=tx.qos)
        end = time.monotonic() + 10.0
        while not tx.matched(w) and time.monotonic() < end:
            time.sleep(0.02)
        sample = tx.msgs.OffboardControlMode(timestamp=1, direct_actuator=True)
        w.write(sample)
        w.dispose(sample)
        w.unregister_instance(sample)
        end = time.monotonic() + 10.0
        while (not got or rx.invalid_samples == 0) and time.monotonic() < end:
            time.sleep(0.02)
        assert [s.direct_actuator for s in got] == [True]
        assert rx.invalid_samples >= 1
    finally:
        tx.close()
        rx.close()
