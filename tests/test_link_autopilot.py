"""The neutral autopilot boundary (pmrac_mav.link.autopilot) and the companion core on it: the MAVLink
implementation's conversions, the single-peer UDP lock (no amplification), heartbeat loss, setpoint gaps."""

from __future__ import annotations

import asyncio
import math
import socket
import time

import pytest

from pmrac_mav.link import transport as T
from pmrac_mav.link.autopilot import (
    AckResult, AttitudeSample, Command, CommandAck, CommandKind, EstimateValues, LandedState, MavlinkAutopilot,
    MotorCommand, PositionSample, RatesThrustCommand, StatusText, VehicleStatus, printable,
)
from pmrac_mav.runtime.companion import CompanionCore, LinkLost, Phase, RuntimeConfig
from pmrac_mav.core.constants import G

M = T.mavlink
PX4_HB = M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, M.MAV_STATE_STANDBY, 3)
ATT = M.MAVLink_attitude_quaternion_message(1000, 1, 0, 0, 0, 0.1, 0.2, 0.3, [0] * 4)


def _link():
    a, b = T.memory_pair()
    return a, MavlinkAutopilot(b, system_id=1, component_id=191)


def _wire(msg, sysid=1, compid=1):
    return T.packer(sysid, compid)(msg)


def test_mavlink_conversions_and_sender_lock():
    asyncio.run(_conversions())


async def _conversions():
    ap, link = _link()
    got = []
    link.set_receiver(got.append)
    await link.open()
    link.transport.feed(_wire(ATT))                                   # before any heartbeat: dropped
    link.transport.feed(_wire(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 255, 190))  # a GCS: not an autopilot
    link.transport.feed(_wire(PX4_HB))
    link.transport.feed(_wire(ATT))
    link.transport.feed(_wire(ATT, 2, 1))                              # another vehicle
    link.transport.feed(_wire(ATT, 1, 42))                             # another component
    link.transport.feed(_wire(M.MAVLink_local_position_ned_message(20, 1, 2, -3, 0.1, 0.2, 0.3)))
    link.transport.feed(_wire(M.MAVLink_command_ack_message(M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_DENIED, 0, 0,
                                                            1, 191)))
    link.transport.feed(_wire(M.MAVLink_command_ack_message(M.MAV_CMD_DO_SET_MODE, 0, 0, 0, 200, 191)))  # not us
    link.transport.feed(_wire(M.MAVLink_statustext_message(4, b"\x1b[2Jevil\x07text\x00junk")))
    kinds = [type(s) for s in got]
    assert kinds == [VehicleStatus, AttitudeSample, PositionSample, CommandAck, StatusText]
    st, att, pos, ack, txt = got
    assert st.system_id == 1 and not st.armed and not st.offboard
    assert att.t_us == 1_000_000 and att.q == (1.0, 0.0, 0.0, 0.0) and att.omega[2] == pytest.approx(0.3)
    assert pos.pos == (1.0, 2.0, -3.0) and pos.t_us == 20_000
    assert ack == CommandAck("mode", AckResult.DENIED, ack.t_rx_s)
    assert txt.text == "?[2Jevil?text"            # terminal escapes and NULs cannot reach the console
    c = link.counters
    assert c["before_heartbeat"] == 1 and c["ignored_foreign"] == 2 and c["ack_not_for_us"] == 1
    await link.close()


def test_mavlink_commands_on_the_wire():
    a, b = T.memory_pair()
    sent = []
    a.set_receiver(sent.append)
    link = MavlinkAutopilot(b, actuator_range="symmetric")
    link.target_system = 1

    async def go():
        await a.open()
        await b.open()
        link.send(EstimateValues(5_000, (("lam_hat_1", 0.9), ("lam_hat_2", 1.0))))
        link.send(MotorCommand(4_000, (0.0, 0.5, 1.0, math.nan)))
        link.send(RatesThrustCommand(8_000, (0.1, -0.2, 0.3), 0.55))
        link.send(Command(CommandKind.OFFBOARD, attempt=3))
        link.send(Command(CommandKind.STREAM_RATE, stream="attitude", hz=250.0))
        with pytest.raises(TypeError):
            link.send("junk")

    asyncio.run(go())
    names = [m.get_type() for m in sent]
    assert names == ["SET_ACTUATOR_CONTROL_TARGET", "NAMED_VALUE_FLOAT", "SET_ATTITUDE_TARGET",
                     "NAMED_VALUE_FLOAT", "COMMAND_LONG", "COMMAND_LONG"]  # estimates paced, one per setpoint
    sp, est1, rt, est2, mode, rate = sent
    assert (est1.name, est2.name) == ("lam_hat_1", "lam_hat_2") and est1.value == pytest.approx(0.9)
    assert sp.time_usec == 4_000 and sp.controls[:3] == [-1.0, 0.0, 1.0] and math.isnan(sp.controls[3])
    assert rt.type_mask == 128 and rt.time_boot_ms == 8 and rt.thrust == pytest.approx(0.55)
    assert (rt.body_roll_rate, rt.body_yaw_rate) == (pytest.approx(0.1), pytest.approx(0.3))
    assert mode.command == M.MAV_CMD_DO_SET_MODE and mode.confirmation == 2 and mode.param2 == 6
    assert rate.param1 == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION and rate.param2 == pytest.approx(4000.0)


def test_printable():
    assert printable(b"ok\x00rest") == "ok" and printable("a\nb") == "a?b" and len(printable("x" * 500)) == 200


def test_udp_companion_talks_only_to_the_autopilot_it_locked_onto():
    """pymavlink's UDP server answers every address it ever heard from: 30 junk senders would get a copy
    of every setpoint (the x300 amplification). After the lock they get nothing and are dropped unread."""

    async def go():
        port = T.free_udp_port()
        tr = T.PymavlinkTransport(f"udpin:127.0.0.1:{port}", source_system=1, source_component=191)
        link = MavlinkAutopilot(tr, heartbeat_period_s=0.05)
        got = []
        link.set_receiver(got.append)
        await link.open()
        ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        ap.bind(("127.0.0.1", 0))
        ap.setblocking(False)
        junk = []
        for _ in range(30):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            junk.append(s)
        try:
            # junk first (valid MAVLink from a "GCS"), then the autopilot, then junk again, even with its ids
            gcs = _wire(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 255, 190)
            for s in junk:
                s.sendto(gcs, ("127.0.0.1", port))
            ap.sendto(_wire(PX4_HB), ("127.0.0.1", port))
            async with asyncio.timeout(5):
                while not any(type(x) is VehicleStatus for x in got):
                    await asyncio.sleep(0.01)
            assert tr.peer == ap.getsockname()
            for _ in range(3):
                await asyncio.sleep(0.02)
                for s in junk:
                    s.sendto(_wire(ATT), ("127.0.0.1", port))   # spoofed autopilot ids, wrong address
            ap.sendto(_wire(ATT), ("127.0.0.1", port))
            async with asyncio.timeout(5):
                while not any(type(x) is AttitudeSample for x in got):
                    await asyncio.sleep(0.01)
            for drain in junk:  # whatever reached a junk sender before the lock
                while True:
                    try:
                        drain.recv(4096)
                    except BlockingIOError:
                        break
            for k in range(20):
                link.send(MotorCommand(1_000 + k, (0.1, 0.1, 0.1, 0.1)))
            await asyncio.sleep(0.2)  # heartbeats keep going out too
            leaked = 0
            for s in junk:
                while True:
                    try:
                        s.recv(4096)
                        leaked += 1
                    except BlockingIOError:
                        break
            to_ap = 0
            while True:
                try:
                    ap.recv(4096)
                    to_ap += 1
                except BlockingIOError:
                    break
            assert leaked == 0 and to_ap >= 20
            assert [type(x) for x in got].count(AttitudeSample) == 1
            assert tr.foreign_datagrams == 90
        finally:
            for s in junk + [ap]:
                s.close()
            await link.close()

    asyncio.run(go())


# --------------------------------------------------------------------------- the core on typed samples
class _Ctrl:
    """The Controller API, recording calls (enough for the core's state machine)."""

    def __init__(self):
        self.frozen = []
        self.inner = 0

    def set_armed(self, a): pass
    def set_landed(self, landed): pass
    def reset(self): pass
    def freeze_adaptation(self, f=True): self.frozen.append(bool(f))
    def set_reference(self, *a): pass
    def update_outer(self, *a): return True

    def update_inner(self, t, q, w):
        self.inner += 1
        return [0.0] * 4, __import__("numpy").full(4, 0.4)

    thrust_n = [0.0] * 4
    saturated = False
    rotor_lost = 0  # Controller.rotor_lost: no rotor declared lost

    def estimates(self):
        import numpy as np
        from types import SimpleNamespace
        return SimpleNamespace(lambda_hat=np.ones(4), theta_d_pos_n=np.zeros(3), theta_d_att_n_m=np.zeros(3),
                               e_pos_m_s=np.zeros(3), e_att_rad_s=np.zeros(3), as_dict=lambda: {})


def _flying_core(**cfg):
    cfg = {"arm": True, "offboard": True, "stream_before_offboard_s": 0.0, "estimates_hz": 0.0, **cfg}
    core = CompanionCore(_Ctrl(), RuntimeConfig(**cfg), say=lambda s: None)
    wall = 0.0
    core.tick(wall)
    core.handle(VehicleStatus(1, False, "POSCTL", False), wall)
    for _ in range(3):  # three stream-rate requests, acked
        core.handle(CommandAck("stream", AckResult.ACCEPTED), wall)
    assert core.phase is Phase.STREAMING
    t_us = 1_000_000
    core.handle(PositionSample(t_us, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), wall)
    core.handle(AttitudeSample(t_us, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), wall)
    core.handle(CommandAck("mode", AckResult.ACCEPTED), wall)
    core.handle(CommandAck("arm", AckResult.ACCEPTED), wall)
    core.handle(VehicleStatus(1, True, "OFFBOARD", True), wall)
    assert core.phase is Phase.FLYING
    return core, t_us, wall


def test_heartbeat_loss_ends_the_run_with_a_clear_error():
    core, t_us, wall = _flying_core(heartbeat_timeout_s=2.0)
    for k in range(1, 100):  # telemetry goes on but the heartbeat stopped: the link is judged lost
        wall = k * 0.02
        core.tick(wall)
    assert core.error is None
    core.tick(2.01)
    assert isinstance(core.error, LinkLost) and "heartbeat lost for 2.0 s" in str(core.error)


def test_setpoint_gap_freezes_adaptation_then_recovers():
    core, t_us, wall = _flying_core(setpoint_gap_s=0.1, gap_recovery_s=0.5)
    ctrl = core.ctrl

    def sample(dt_us, dwall):
        nonlocal t_us, wall
        t_us += dt_us
        wall += dwall
        core.handle(PositionSample(t_us, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0)), wall)
        core.handle(AttitudeSample(t_us, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), wall)
        core.handle(VehicleStatus(1, True, "OFFBOARD", True), wall)

    for _ in range(10):
        sample(4_000, 0.004)
    assert ctrl.frozen[-1] is False and core.counters["setpoint_gaps"] == 0
    sample(4_000, 0.25)          # the companion stalled 0.25 s (wall clock), the samples are in sequence
    assert ctrl.frozen[-1] is True and core.counters["setpoint_gaps"] == 1
    for _ in range(100):         # 0.4 s of message time later: still frozen
        sample(4_000, 0.004)
    assert ctrl.frozen[-1] is True
    for _ in range(30):
        sample(4_000, 0.004)
    assert ctrl.frozen[-1] is False and core.phase is Phase.FLYING
    sample(300_000, 0.004)       # samples missing for 0.3 s of autopilot time (lost datagrams)
    assert ctrl.frozen[-1] is True and core.counters["setpoint_gaps"] == 2


def test_run_ends_with_link_lost_when_the_autopilot_disappears():
    """--duration counts autopilot time: without the heartbeat check a vanished autopilot hung the run."""
    from pmrac_mav.runtime.companion import Companion

    async def go():
        ap, comp_end = T.memory_pair()
        await ap.open()
        core = CompanionCore(_Ctrl(), RuntimeConfig(duration_s=100.0, heartbeat_timeout_s=0.5,
                                                    attitude_timeout_s=0.2), say=lambda s: None)
        comp = Companion(comp_end, core)
        task = asyncio.create_task(comp.run())
        t0 = time.monotonic()
        for k in range(25):  # 0.25 s of an autopilot, then silence
            ap.send_nowait(PX4_HB)
            ap.send_nowait(M.MAVLink_attitude_quaternion_message(1000 + 10 * k, 1, 0, 0, 0, 0, 0, 0, [0] * 4))
            await asyncio.sleep(0.01)
        with pytest.raises(LinkLost, match="heartbeat lost"):
            await asyncio.wait_for(task, 30)
        assert time.monotonic() - t0 < 10
        assert core.phase is Phase.DONE
        await ap.close()

    asyncio.run(go())


def test_rates_output_sends_body_rates_and_collective_thrust_with_allocation_adaptation_off():
    import numpy as np

    from pmrac_mav.config.controller import ControllerConfig
    from pmrac_mav.config.vehicle import load_vehicle
    from pmrac_mav.controller import Controller
    from pmrac_mav.runtime.companion import layers_for, rates_controller_config, warm_up

    veh = load_vehicle("px4_sih_quadx")
    ctrl = Controller(veh, rates_controller_config(ControllerConfig()), architecture="hierarchical")
    warm_up(ctrl)
    core = CompanionCore(ctrl, RuntimeConfig(output="rates-mavlink", arm=True, offboard=True,
                                             stream_before_offboard_s=0.0, estimates_hz=0.0), say=lambda s: None)
    wall, t_us = 0.0, 1_000_000
    core.tick(wall)
    core.handle(VehicleStatus(1, False, "POSCTL", False), wall)
    for _ in range(3):
        core.handle(CommandAck("stream", AckResult.ACCEPTED), wall)
    core.handle(LandedState(False), wall)

    def sample(tilt=0.0):
        nonlocal t_us, wall
        t_us += 4_000
        wall += 0.004
        core.handle(PositionSample(t_us, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0)), wall)
        c, s_ = math.cos(tilt / 2), math.sin(tilt / 2)
        core.handle(AttitudeSample(t_us, (c, s_, 0.0, 0.0), (0.0, 0.0, 0.0)), wall)

    sample()
    idle = core.outbox[-1]
    assert type(idle) is RatesThrustCommand and idle.thrust == 0.0 and idle.rates == (0.0, 0.0, 0.0)
    core.handle(CommandAck("mode", AckResult.ACCEPTED), wall)
    core.handle(CommandAck("arm", AckResult.ACCEPTED), wall)
    core.handle(VehicleStatus(1, True, "OFFBOARD", True), wall)
    assert core.phase is Phase.FLYING
    for _ in range(250):  # 1 s, rolled 0.2 rad: the attitude loop asks to roll back
        sample(tilt=0.2)
    out = [m for m in core.outbox if type(m) is RatesThrustCommand]
    assert out and not any(type(m) is MotorCommand for m in core.outbox)
    last = out[-1]
    from pmrac_mav.core import layout as L

    hover = veh.mass_kg * G / (4 * ctrl.P[L.P_TMAX])
    assert 0.5 * hover < last.thrust <= 1.0  # climbing: above the hover thrust
    # normalised as PX4 reads it: thrust relative to the maximum, T_c / (4 T_max)
    assert last.thrust == pytest.approx(ctrl.S[L.S_TC] / (4 * ctrl.P[L.P_TMAX]), rel=1e-9)
    assert last.rates[0] < -0.1 and all(math.isfinite(r) for r in last.rates)
    np.testing.assert_allclose(ctrl.estimates().lambda_hat, np.ones(4), atol=1e-9)  # adaptive allocation off
    assert layers_for("rates-mavlink") == ["position (P-MRAC: disturbance estimate)", "attitude"]


class _Capture:
    """A transport that keeps what is sent (send side only)."""

    def __init__(self):
        self.sent = []

    def send_nowait(self, msg):
        self.sent.append(msg)

    def set_receiver(self, fn):
        pass


def test_estimates_coalesce_so_every_name_gets_its_turn():
    """More names per set than setpoints between two sets: a waiting name takes the newer value in place,
    the rest of the queue keeps its order, so no name is starved (the tail of a long set is not dropped)."""
    link = MavlinkAutopilot(_Capture(), actuator_range="symmetric")
    link.target_system = 1
    names = [f"v{i}" for i in range(6)]
    seen = []
    for k in range(6):
        link.send(EstimateValues(1_000 * k, tuple((n, float(k)) for n in names)))
        for _ in range(2):                                          # two setpoints per set of six names
            link.send(MotorCommand(1_000 * k, (0.5, 0.5, 0.5, 0.5)))
        seen += [(m.name, m.value) for m in link.transport.sent if m.get_type() == "NAMED_VALUE_FLOAT"]
        link.transport.sent.clear()
    assert [n for n, _ in seen] == (names * 2)[:12]                  # round robin over all six names
    assert seen[-1] == ("v5", 5.0)                                   # with the newest value of each
