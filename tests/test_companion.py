"""The companion runtime over the in-memory transport: handshake, flight, safety at the edge.

The autopilot is the real SITL vehicle (lockstep clock) driven in the same
event loop through a bridge link, so there are no sockets and no timing
thresholds: every wait below is a generous upper bound on wall time, the
flight itself runs on simulated time.
"""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

from pmrac_mav.config.sensors import SensorsConfig
from pmrac_mav.controller import Controller
from pmrac_mav.core import layout as L
from pmrac_mav.link.autopilot import AckResult, CommandKind
from pmrac_mav.runtime.companion import (
    CommandFailed, CommandTimeout, Companion, CompanionCore, CompanionLog, ConnectionTimeout, Phase, RuntimeConfig,
    warm_up,
)
from pmrac_mav.link.transport import (
    PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_MAIN_AUTO, PX4_MODE_HOLD, PX4_MODE_OFFBOARD, MemoryTransport, mavlink as M,
    memory_pair, packer,
)
from pmrac_mav.sim.log import FlightLog
from sitl.clock import LockstepClock
from sitl.mavlink_vehicle import MavlinkVehicle, SitlOptions
from sitl.plant import Plant

WAIT_S = 120.0  # upper bound on wall time for anything below (slow CI); normally a second or two


@pytest.fixture(scope="module")
def warm_controller(vehicle_cfg):
    ctrl = Controller(vehicle_cfg, architecture="hierarchical")
    warm_up(ctrl)  # numba compile / cache load once per module
    return ctrl


class BridgeLink:
    """SITL-side link whose other end is the companion's MemoryTransport."""

    fd = None
    url = "bridge"

    def __init__(self, transport: MemoryTransport):
        self.t = transport
        transport.peer = self
        self.mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
        self._parser = M.MAVLink(None)
        self.inbox: list = []
        self.sent_by_companion: list = []
        self.drop = None          # predicate on companion messages to drop (tests)
        self.closed = False
        self._closed = False
        self.held: list | None = None  # a list: the companion is "stalled", packets wait for it

    def feed(self, packet: bytes) -> None:  # the companion sent something
        for m in self._parser.parse_buffer(bytearray(packet)) or []:
            self.sent_by_companion.append(m)
            if self.drop is None or not self.drop(m):
                self.inbox.append(m)

    def send(self, msg) -> None:
        self.write(msg.pack(self.mav))

    def write(self, raw: bytes) -> None:
        if self.held is not None:
            self.held.append(raw)
        else:
            self.t.feed(raw)

    def release(self) -> None:
        """The stalled companion wakes up and reads everything that queued meanwhile."""
        held, self.held = self.held or [], None
        for raw in held:
            self.t.feed(raw)

    def read(self) -> list:
        msgs, self.inbox = self.inbox, []
        return msgs

    def close(self) -> None:
        self.closed = True


class Rig:
    """SITL (lockstep) + companion in one event loop."""

    def __init__(self, vehicle_cfg, ctrl, tmp_path=None, sitl_params=None, lockstep_timeout_s=5.0, clock=None,
                 **cfg):
        plant = Plant(vehicle_cfg, seed=5, sensors=SensorsConfig(enabled=False))
        self.sitl = MavlinkVehicle(plant, options=SitlOptions(params=sitl_params or {}),
                                   clock=clock or LockstepClock(timeout_s=lockstep_timeout_s))
        self.tr = MemoryTransport(source_system=1, source_component=191,
                                  tlog=(tmp_path / "run.tlog") if tmp_path else None)
        self.link = BridgeLink(self.tr)
        self.sitl.add_link(self.link)
        ctrl.reset()
        self.ctrl = ctrl
        defaults = dict(arm=True, offboard=True, stream_before_offboard_s=0.6, takeoff_s=2.0, lockstep=True,
                        command_timeout_s=2.0)
        defaults.update(cfg)
        self.cfg = RuntimeConfig(**defaults)
        self.messages: list = []
        self.log = CompanionLog(tmp_path / "run.csv", {"source": "test"}) if tmp_path else None
        self.core = CompanionCore(ctrl, self.cfg, log=self.log, say=self.messages.append)
        self.comp = Companion(self.tr, self.core, exit_wait_s=1.0)
        self.polling = True
        self._driver = None
        self.task = None

    async def _drive(self):
        while True:
            if self.polling:
                self.sitl.poll(time.monotonic())
                await asyncio.sleep(0)  # let the companion answer, then step again
            else:
                await asyncio.sleep(0.001)

    async def start(self):
        self._driver = asyncio.create_task(self._drive())
        self.task = asyncio.create_task(self.comp.run())

    async def until(self, pred, what: str = "condition"):
        deadline = time.monotonic() + WAIT_S
        while not pred():
            if self.task is not None and self.task.done():
                self.task.result()  # raise the companion's error, if any
                if not pred():
                    raise AssertionError(f"companion ended before {what}")
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what}")
            await asyncio.sleep(0.002)

    async def fly_to_hover(self):
        await self.start()
        await self.until(lambda: self.core.flying, "flying")
        t0 = self.core._t0
        await self.until(lambda: self.sitl.t_s > t0 + self.cfg.takeoff_s + 1.0, "hover")

    async def hover_then_pause(self) -> int:
        """Fly to hover, then freeze the autopilot (no more samples); returns its last time (ms)
        so a test can feed its own samples after it."""
        await self.fly_to_hover()
        self.polling = False
        await asyncio.sleep(0.05)
        return int(self.core.latest_time_s * 1000)

    async def stop(self):
        self.comp.stop("test done")
        try:
            return await asyncio.wait_for(self.task, WAIT_S)
        finally:
            self._driver.cancel()
            await asyncio.gather(self._driver, return_exceptions=True)

    def companion_sent(self, kind: str) -> list:
        return [m for m in self.link.sent_by_companion if m.get_type() == kind]

    def mode_commands(self) -> list:
        return [(int(m.param2), int(m.param3)) for m in self.companion_sent("COMMAND_LONG")
                if m.command == M.MAV_CMD_DO_SET_MODE]

    def feed_as(self, msg, system: int = 1, component: int = 1) -> None:
        self.tr.feed(packer(system, component)(msg))


# --------------------------------------------------------------------------- flight
async def test_handshake_takeoff_and_hover(vehicle_cfg, warm_controller, tmp_path):
    rig = Rig(vehicle_cfg, warm_controller, tmp_path)
    await rig.fly_to_hover()
    sitl = rig.sitl
    assert sitl.armed and sitl.custom_mode == PX4_MODE_OFFBOARD
    pos = sitl.plant.truth().pos_ned_m
    assert abs(pos[2] + 2.0) < 0.3 and math.hypot(pos[0], pos[1]) < 0.3  # hover 2 m above take-off point
    # the handshake PX4 expects: stream first, then OFFBOARD, then ARM
    first_sp = rig.companion_sent("SET_ACTUATOR_CONTROL_TARGET")[0]
    cmds = [m.command for m in rig.companion_sent("COMMAND_LONG")]
    assert cmds[:3] == [M.MAV_CMD_SET_MESSAGE_INTERVAL] * 3
    assert cmds.index(M.MAV_CMD_DO_SET_MODE) < cmds.index(M.MAV_CMD_COMPONENT_ARM_DISARM)
    assert sitl.stats["offboard_refused"] == 0
    # setpoints answer attitude samples: time_usec is the sample's time
    sps = rig.companion_sent("SET_ACTUATOR_CONTROL_TARGET")
    assert first_sp.time_usec % 1000 == 0 and all(b.time_usec > a.time_usec for a, b in zip(sps, sps[1:]))
    # companion heartbeat identity
    hb = rig.companion_sent("HEARTBEAT")[0]
    assert hb.type == M.MAV_TYPE_ONBOARD_CONTROLLER and hb.autopilot == M.MAV_AUTOPILOT_INVALID
    assert hb.get_srcComponent() == 191
    # estimates on NAMED_VALUE_FLOAT
    names = {m.name for m in rig.companion_sent("NAMED_VALUE_FLOAT")}
    assert {"lam_hat_1", "lam_hat_4", "thd_pos_n", "thd_pos_d", "lam_coll", "lam_pat_1", "lam_pat_4"} <= names
    res = await rig.stop()
    assert res.flew and not res.safety_hold and res.reason == "test done"
    # on exit: LAND asked, no setpoint after it
    assert rig.mode_commands()[-1] == (PX4_MAIN_AUTO, PX4_AUTO_LAND)
    last_cmd = max(i for i, m in enumerate(rig.link.sent_by_companion) if m.get_type() == "COMMAND_LONG")
    assert not [m for m in rig.link.sent_by_companion[last_cmd:] if m.get_type() == "SET_ACTUATOR_CONTROL_TARGET"]
    # logs were flushed and are readable
    log = FlightLog.load(tmp_path / "run.csv")
    assert len(log) > 50 and np.all(np.diff(log.t) > 0)
    assert abs(log.col("pos_d")[-1] + 2.0) < 0.3
    lam = log.cols("lambda_hat", ("1", "2", "3", "4"))          # collective + pattern, the sim log's columns
    np.testing.assert_allclose(log.col("collective_hat"), lam.mean(axis=1), rtol=1e-5)
    np.testing.assert_allclose(log.cols("pattern_hat", ("1", "2", "3", "4")), lam / lam.mean(axis=1)[:, None],
                               rtol=1e-5)
    from pymavlink import mavutil

    tl = mavutil.mavlink_connection(str(tmp_path / "run.tlog"), dialect="common")
    kinds = set()
    while (m := tl.recv_match()) is not None:
        kinds.add(m.get_type())
    tl.close()
    assert {"ATTITUDE_QUATERNION", "SET_ACTUATOR_CONTROL_TARGET", "COMMAND_ACK", "HEARTBEAT"} <= kinds
    # nothing left running
    assert rig.task.done() and rig.core.phase is Phase.DONE
    assert [(a, b) for _, a, b, _ in rig.core.transitions][-2:] == [("flying", "exiting"), ("exiting", "done")]


async def test_lockstep_flight_is_deterministic(vehicle_cfg, warm_controller, tmp_path):
    runs = []
    for k in range(2):
        d = tmp_path / f"r{k}"
        d.mkdir()
        rig = Rig(vehicle_cfg, warm_controller, d, estimates_hz=0.0)
        await rig.start()
        await rig.until(lambda: rig.sitl.t_s > 3.0, "3 s of flight")
        rig.polling = False  # freeze the autopilot at a sample boundary, then stop
        t_end = rig.sitl.t_s
        await rig.stop()
        log = FlightLog.load(d / "run.csv")
        runs.append((t_end, log.data[log.t <= 2.9]))
    a, b = runs[0][1], runs[1][1]
    assert a.shape == b.shape and a.shape[0] > 50
    np.testing.assert_array_equal(np.nan_to_num(a, nan=-7.0), np.nan_to_num(b, nan=-7.0))


async def test_dt_comes_from_message_timestamps(vehicle_cfg, warm_controller):
    rig = Rig(vehicle_cfg, warm_controller)
    await rig.fly_to_hover()
    last = rig.companion_sent("SET_ACTUATOR_CONTROL_TARGET")[-1]
    assert rig.ctrl.S[L.S_T_INNER] == pytest.approx(last.time_usec * 1e-6)
    await rig.stop()


# --------------------------------------------------------------------------- safety at the edge
async def test_stale_attitude_freezes_adaptation_stops_setpoints_and_asks_hold(vehicle_cfg, warm_controller):
    rig = Rig(vehicle_cfg, warm_controller, lockstep_timeout_s=0.5, lockstep=False, attitude_timeout_s=0.3,
              position_timeout_s=0.3)
    await rig.fly_to_hover()
    rig.polling = False  # the autopilot goes silent
    await rig.until(lambda: rig.core.safety_hold, "safety hold")
    assert rig.ctrl.S[L.S_FROZEN] == 1.0
    assert rig.mode_commands()[-1] == (PX4_MAIN_AUTO, PX4_AUTO_LOITER)
    n_sp = len(rig.companion_sent("SET_ACTUATOR_CONTROL_TARGET"))
    # a rejected (NaN) attitude sample is no longer answered with the previous command either
    rig.feed_as(M.MAVLink_attitude_quaternion_message(int(rig.core.latest_time_s * 1000) + 5, float("nan"),
                                                      0, 0, 0, 0, 0, 0, [0] * 4))
    rig.polling = True  # telemetry is back: still no motor commands (latched); HOLD acked: the run ends
    res = await asyncio.wait_for(rig.task, WAIT_S)
    assert rig.sitl.custom_mode == PX4_MODE_HOLD
    assert len(rig.companion_sent("SET_ACTUATOR_CONTROL_TARGET")) == n_sp
    assert rig.core.counters["setpoints_withheld"] >= 1
    assert rig.sitl.plant.truth().pos_ned_m[2] < -1.0  # the autopilot's hold controller flies it
    assert res.safety_hold and res.exit_status == 3 and res.reason.startswith("safety hold")
    await rig.stop()


async def test_stale_position_on_message_time(vehicle_cfg, warm_controller):
    rig = Rig(vehicle_cfg, warm_controller, position_timeout_s=0.2)
    await rig.fly_to_hover()
    rig.sitl._streams["LOCAL_POSITION_NED"].interval_steps = 0  # position stops, attitude goes on
    t_cut = rig.sitl.t_s
    await rig.until(lambda: rig.core.safety_hold, "safety hold")
    assert rig.core.latest_time_s - t_cut == pytest.approx(0.2, abs=0.05)  # decided on message time
    assert "older than attitude" in " ".join(rig.messages)
    assert rig.mode_commands()[-1] == (PX4_MAIN_AUTO, PX4_AUTO_LOITER)
    await rig.stop()


async def test_non_finite_and_out_of_range_telemetry_rejected_and_counted(vehicle_cfg, warm_controller):
    rig = Rig(vehicle_cfg, warm_controller)
    t_ms = await rig.hover_then_pause()
    n_sp = len(rig.companion_sent("SET_ACTUATOR_CONTROL_TARGET"))
    last = rig.companion_sent("SET_ACTUATOR_CONTROL_TARGET")[-1]
    nan = float("nan")
    rig.feed_as(M.MAVLink_attitude_quaternion_message(t_ms + 1, nan, 0, 0, 0, 0, 0, 0, [0] * 4))
    rig.feed_as(M.MAVLink_attitude_quaternion_message(t_ms + 2, 2.0, 0, 0, 0, 0, 0, 0, [0] * 4))
    rig.feed_as(M.MAVLink_attitude_quaternion_message(t_ms + 3, 1.0, 0, 0, 0, 100.0, 0, 0, [0] * 4))
    rig.feed_as(M.MAVLink_local_position_ned_message(t_ms + 3, float("inf"), 0, -2, 0, 0, 0))
    rig.feed_as(M.MAVLink_local_position_ned_message(t_ms + 4, 0, 0, -2, 500.0, 0, 0))
    await rig.until(lambda: rig.core.counters["rejected_range"] >= 3, "rejections")
    c = rig.core.counters
    assert c["rejected_nonfinite"] == 2 and c["rejected_range"] == 3
    # rejected attitude samples are answered with the previous command (keeps a lockstep peer going)
    sps = rig.companion_sent("SET_ACTUATOR_CONTROL_TARGET")[n_sp:]
    assert [m.time_usec // 1000 for m in sps] == [t_ms + 1, t_ms + 2, t_ms + 3]
    assert all(list(m.controls[:4]) == list(last.controls[:4]) for m in sps)
    assert np.all(np.isfinite(rig.ctrl.S))  # nothing non-finite reached the controller
    rig.polling = True
    await rig.stop()


async def test_messages_from_other_systems_and_components_are_ignored(vehicle_cfg, warm_controller):
    rig = Rig(vehicle_cfg, warm_controller)
    t_ms = await rig.hover_then_pause()
    n_sp = len(rig.companion_sent("SET_ACTUATOR_CONTROL_TARGET"))
    before = rig.core.counters["ignored_foreign"]
    att = M.MAVLink_attitude_quaternion_message(t_ms + 10, 1, 0, 0, 0, 0, 0, 0, [0] * 4)
    rig.feed_as(att, system=2, component=1)     # another vehicle
    rig.feed_as(att, system=1, component=42)    # another component of ours
    rig.feed_as(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, 3, 3),
                system=2, component=1)
    rig.feed_as(M.MAVLink_command_ack_message(M.MAV_CMD_DO_SET_MODE, 0, 0, 0, 200, 191))  # not for us
    await rig.until(lambda: rig.core.counters["ignored_foreign"] >= before + 3, "ignored")
    assert len(rig.companion_sent("SET_ACTUATOR_CONTROL_TARGET")) == n_sp
    assert rig.core.target_system == 1 and rig.core.latest_time_s * 1000 == t_ms
    assert rig.core.counters["ack_not_for_us"] == 1
    rig.polling = True
    await rig.stop()


async def test_autopilot_leaving_offboard_is_noticed_and_logged(vehicle_cfg, warm_controller):
    rig = Rig(vehicle_cfg, warm_controller)
    await rig.fly_to_hover()
    rig.sitl._set_mode(PX4_MODE_HOLD, "test: pilot took over")
    await rig.until(lambda: rig.core.counters["offboard_left"] == 1, "offboard left noticed")
    await rig.until(lambda: rig.core.paused, "paused")
    assert rig.ctrl.S[L.S_FROZEN] == 1.0
    assert any("left OFFBOARD" in m for m in rig.messages)
    assert not rig.core.safety_hold  # not a safety event: the stream goes on so OFFBOARD can resume
    rig.sitl._set_mode(PX4_MODE_OFFBOARD, "test: back")
    await rig.until(lambda: not rig.core.paused, "resumed")
    assert rig.ctrl.S[L.S_FROZEN] == 0.0
    await rig.stop()


async def test_companion_stall_in_real_time_does_not_collapse_the_estimates(vehicle_cfg, warm_controller):
    """A real-time autopilot flies on its own after ~0.1 s without setpoints (PX4-like; SITL
    SIM_ACT_LOSS_T); the stalled companion then answers a backlog of samples. Without the setpoint-gap
    freeze this reproduced the field failure: four 0.2 s stalls in a rotor-3 fault + wind hover took
    lambda_hat_1 from 1.00 to 0.31 and others to their 1.2 bound. Now the estimates hold."""
    from sitl.clock import RealTimeClock

    rig = Rig(vehicle_cfg, warm_controller, lockstep=False, clock=RealTimeClock(),
              sitl_params={"SIM_WIND_SPD": 3.0, "SIM_WIND_DIR": 270.0, "SIM_MOT3_EFF": 0.8})
    await rig.fly_to_hover()
    lam0 = rig.ctrl.estimates().lambda_hat.copy()
    lo, hi = lam0.copy(), lam0.copy()
    for _ in range(4):
        rig.link.held = []
        await asyncio.sleep(0.2)         # the companion stalls 0.2 s of wall time
        rig.link.release()
        t_end = time.monotonic() + 0.8
        while time.monotonic() < t_end:
            lam = rig.ctrl.estimates().lambda_hat
            lo, hi = np.minimum(lo, lam), np.maximum(hi, lam)
            await asyncio.sleep(0.01)
    assert rig.sitl.stats["actuator_stale"] >= 3      # the autopilot really flew without us
    assert rig.core.counters["setpoint_gaps"] >= 3
    assert np.all(lam0 - lo < 0.05) and np.all(hi - lam0 < 0.05), (lam0, lo, hi)
    res = await rig.stop()
    assert res.flew and not res.safety_hold


async def test_signed_link_flies_and_unsigned_frames_are_never_acted_on(vehicle_cfg, warm_controller):
    from pmrac_mav.link.signing import enable_signing

    key = bytes(range(100, 132))
    rig = Rig(vehicle_cfg, warm_controller)
    rig.tr.enable_signing(key, link_id=1)
    enable_signing(rig.link.mav, key, link_id=2)      # the autopilot's end signs ...
    enable_signing(rig.link._parser, key)             # ... and checks what the companion sends
    await rig.fly_to_hover()
    assert rig.link._parser.signing_stats.accepted > 100 and rig.link._parser.signing_stats.dropped == 0
    rig.polling = False
    await asyncio.sleep(0.05)
    t_ms = int(rig.core.latest_time_s * 1000)
    n_sp = len(rig.companion_sent("SET_ACTUATOR_CONTROL_TARGET"))
    # believable but unsigned telemetry with the autopilot's ids (the 3 m position push of the attack)
    for k in range(50):
        rig.feed_as(M.MAVLink_local_position_ned_message(t_ms + 1 + k, 3.0, 0, -2, 0, 0, 0))
        rig.feed_as(M.MAVLink_attitude_quaternion_message(t_ms + 1 + k, 1, 0, 0, 0, 0, 0, 0, [0] * 4))
    rig.feed_as(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, 3, 3))
    await asyncio.sleep(0.05)
    assert rig.tr.signing_stats.unsigned == 101
    assert len(rig.companion_sent("SET_ACTUATOR_CONTROL_TARGET")) == n_sp
    assert rig.core.latest_time_s * 1000 == pytest.approx(t_ms, abs=1)
    assert abs(rig.core._pos[0]) < 0.5  # the forged 3 m never reached the controller
    rig.polling = True
    res = await rig.stop()
    assert res.flew and not res.safety_hold


# --------------------------------------------------------------------------- handshake failures
async def test_no_autopilot_is_a_connection_timeout(warm_controller):
    a, b = memory_pair()
    core = CompanionCore(warm_controller, RuntimeConfig(connect_timeout_s=0.3), say=lambda s: None)
    with pytest.raises(ConnectionTimeout):
        await asyncio.wait_for(Companion(b, core).run(), WAIT_S)


async def test_offboard_refused_is_retried_then_a_typed_error(vehicle_cfg, warm_controller):
    rig = Rig(vehicle_cfg, warm_controller, command_retries=3)
    rig.sitl.commander.set_mode_command = lambda *p: M.MAV_RESULT_DENIED  # this autopilot never agrees
    await rig.start()
    with pytest.raises(CommandFailed) as err:
        await asyncio.wait_for(rig.task, WAIT_S)
    assert err.value.kind is CommandKind.OFFBOARD and err.value.result is AckResult.DENIED
    assert "refused SET_MODE(OFFBOARD): denied" in str(err.value)
    assert len(rig.mode_commands()) == 3
    rig._driver.cancel()
    assert not rig.sitl.armed


async def test_unanswered_arm_times_out_with_a_typed_error(vehicle_cfg, warm_controller):
    rig = Rig(vehicle_cfg, warm_controller, command_timeout_s=0.1, command_retries=3, lockstep=False)
    rig.link.drop = lambda m: m.get_type() == "COMMAND_LONG" and m.command == M.MAV_CMD_COMPONENT_ARM_DISARM
    await rig.start()
    with pytest.raises(CommandTimeout):
        await asyncio.wait_for(rig.task, WAIT_S)
    arms = [m for m in rig.companion_sent("COMMAND_LONG") if m.command == M.MAV_CMD_COMPONENT_ARM_DISARM]
    assert len(arms) == 3 and [m.confirmation for m in arms] == [0, 1, 2]
    rig._driver.cancel()


async def test_one_old_timestamp_frame_is_an_outlier_not_a_clock_reset(vehicle_cfg, warm_controller):
    rig = Rig(vehicle_cfg, warm_controller)
    await rig.hover_then_pause()
    t_last = rig.core.latest_time_s
    nan = float("nan")
    rig.feed_as(M.MAVLink_attitude_quaternion_message(100, 1, 0, 0, 0, 0, 0, 0, [0] * 4))    # one old frame
    rig.feed_as(M.MAVLink_local_position_ned_message(100, 0, 0, -2, 0, 0, 0))
    for k in range(20):  # NaN frames from the past or the future do not move the clock either
        rig.feed_as(M.MAVLink_attitude_quaternion_message(200 + k, nan, 0, 0, 0, 0, 0, 0, [0] * 4))
        rig.feed_as(M.MAVLink_attitude_quaternion_message(int(t_last * 1000) + 5000 + k, nan, 0, 0, 0, 0, 0, 0,
                                                          [0] * 4))
    await rig.until(lambda: rig.core.counters["rejected_nonfinite"] >= 40, "rejections")
    assert not rig.core.safety_hold and rig.core.counters["time_resets"] == 0
    assert rig.core.counters["time_outliers"] == 2 and rig.core.latest_time_s == t_last
    rig.polling = True
    t = rig.sitl.t_s
    await rig.until(lambda: rig.sitl.t_s > t + 0.5, "0.5 s more flight")
    assert rig.core.flying and not rig.core.safety_hold
    res = await rig.stop()
    assert not res.safety_hold and res.exit_status == 0


async def test_autopilot_clock_reset_in_flight_is_a_safety_hold(vehicle_cfg, warm_controller):
    rig = Rig(vehicle_cfg, warm_controller)
    await rig.hover_then_pause()
    n = rig.cfg.clock_reset_samples
    for k in range(n):  # a rebooted autopilot: consistent samples on a new clock
        rig.feed_as(M.MAVLink_attitude_quaternion_message(100 + 4 * k, 1, 0, 0, 0, 0, 0, 0, [0] * 4))
    await rig.until(lambda: rig.core.safety_hold, "safety hold")
    assert rig.core.counters["time_resets"] == 1 and rig.core.counters["time_outliers"] == n - 1
    rig.polling = True
    await rig.stop()


def test_companion_log_as_ulog(tmp_path):
    pytest.importorskip("pyulog")
    from pyulog import ULog

    log = CompanionLog(None, {"source": "test"}, ulog=tmp_path / "c.ulg")
    for k in range(3):
        log.write({"t_s": 1.0 + 0.02 * k, "pos_n": 0.1 * k, "pos_d": -2.0, "lambda_hat_3": 0.8, "armed": True,
                   "motor_cmd_1": 0.5, "safety_hold": False})
    log.event("phase flying -> safety_hold: test", "WARNING")
    log.close()
    u = ULog(str(tmp_path / "c.ulg"))
    pos = u.get_dataset("vehicle_local_position").data
    assert list(pos["timestamp"]) == [1_000_000, 1_020_000, 1_040_000]
    assert pos["x"][2] == pytest.approx(0.2, abs=1e-6)
    comp = u.get_dataset("pmrac_companion").data
    assert list(comp["armed"]) == [1, 1, 1] and comp["cmd[0]"][0] == pytest.approx(0.5)
    assert any("safety_hold" in m.message for m in u.logged_messages)
