"""The SITL vehicle's PX4-like MAVLink behaviour (INTERFACES §2).

Most tests drive :class:`sitl.mavlink_vehicle.MavlinkVehicle` synchronously
through an in-memory link with a fake wall clock, so they are fast and do not
depend on the machine's timing; a few go over real loopback UDP.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from pmrac_mav.config.scenario import scenario_from_dict
from pmrac_mav.config.sensors import SensorsConfig
from pmrac_mav.link.transport import (
    PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_MODE_HOLD, PX4_MODE_LAND, PX4_MODE_OFFBOARD, decode_param_int,
    encode_param_int, mavlink as M, open_mavlink, px4_custom_mode, px4_mode_name, read_messages,
)
from sitl.clock import LockstepClock, RealTimeClock
from sitl.mavlink_vehicle import (
    CAPABILITIES, PARAM_SPECS, MavlinkVehicle, MemoryLink, SitlOptions, SitlThread, build_sitl,
)
from sitl.plant import Plant
from pmrac_mav.core.constants import G

VEHICLE_FILE = "configs/vehicles/px4_sih_quadx.toml"
GCS = (255, 190)


class Gcs:
    """A scripted ground station on a MemoryLink, with a fake wall clock."""

    def __init__(self, sitl: MavlinkVehicle, sysid: int = GCS[0], compid: int = GCS[1]):
        self.v = sitl
        self.sysid, self.compid = sysid, compid
        self.link = MemoryLink()
        sitl.add_link(self.link)
        self.wall = 100.0
        self.log: list = []
        self._cursor = 0  # wait() looks at messages from here on

    def clear(self) -> None:
        self.log.clear()
        self._cursor = 0

    def send(self, msg) -> None:
        self.link.deliver(msg, self.sysid, self.compid)

    def step(self, dt: float = 0.01) -> list:
        self.wall += dt
        self.v.poll(self.wall)
        new = list(self.link.outbox)
        self.link.outbox.clear()
        self.log.extend(new)
        return new

    def run(self, sim_s: float, dt: float = 0.01, each=None) -> None:
        t_end = self.v.t_s + sim_s
        for _ in range(int(sim_s / dt * 4) + 100):
            new = self.step(dt)
            if each is not None:
                each(new)
            if self.v.t_s >= t_end - 1e-9:
                return
        raise AssertionError("simulated time did not advance")

    def wait(self, pred, sim_timeout_s: float = 5.0, dt: float = 0.01, each=None):
        """The first message from the cursor on that satisfies ``pred`` (stepping as needed)."""
        t_end = self.v.t_s + sim_timeout_s
        for _ in range(int(sim_timeout_s / dt * 4) + 100):
            while self._cursor < len(self.log):
                m = self.log[self._cursor]
                self._cursor += 1
                if pred(m):
                    return m
            if self.v.t_s > t_end:
                break
            new = self.step(dt)
            if each is not None:
                each(new)
        raise AssertionError(f"condition not met within {sim_timeout_s} s of simulated time")

    def command(self, cmd: int, *params: float, target=(1, 1)):
        p = list(params) + [0.0] * (7 - len(params))
        self._cursor = len(self.log)
        self.send(M.MAVLink_command_long_message(target[0], target[1], cmd, 0, *p))
        return self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, 1.0)

    def heartbeat(self):
        return self.wait(lambda m: m.get_type() == "HEARTBEAT", 3.0, dt=0.05)

    def param(self, name: str):
        self._cursor = len(self.log)
        self.send(M.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
        return self.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, 1.0)

    def set_param(self, name: str, value, int32: bool = False):
        wire = encode_param_int(value) if int32 else float(value)
        ptype = M.MAV_PARAM_TYPE_INT32 if int32 else M.MAV_PARAM_TYPE_REAL32
        self._cursor = len(self.log)
        self.send(M.MAVLink_param_set_message(1, 1, name.encode(), wire, ptype))
        return self.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, 1.0)

    def setpoint(self, controls, time_usec: int = 0):
        c = list(controls) + [0.0] * (8 - len(controls))
        self.send(M.MAVLink_set_actuator_control_target_message(time_usec, 0, 1, 1, c))


def make_sitl(vehicle_cfg, clock=None, events=(), sensors=None, **opts) -> MavlinkVehicle:
    plant = Plant(vehicle_cfg, seed=3, sensors=sensors or SensorsConfig(enabled=False))
    return MavlinkVehicle(plant, options=SitlOptions(**opts), clock=clock or RealTimeClock(), events=events)


def stream_setpoints(gcs: Gcs, controls, sim_s: float, rate_hz: float = 50.0) -> None:
    """Send ``controls`` at ``rate_hz`` of simulated time for ``sim_s``."""
    dt = 1.0 / rate_hz
    t_end = gcs.v.t_s + sim_s
    while gcs.v.t_s < t_end:
        gcs.setpoint(controls)
        gcs.run(dt, dt=dt / 2)


# --------------------------------------------------------------------------- identity and commands
def test_heartbeat_identifies_a_px4_quadrotor(vehicle_cfg):
    gcs = Gcs(make_sitl(vehicle_cfg))
    hb = gcs.heartbeat()
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.type == M.MAV_TYPE_QUADROTOR and hb.autopilot == M.MAV_AUTOPILOT_PX4
    assert hb.base_mode == M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.custom_mode == PX4_MODE_HOLD and px4_mode_name(hb.custom_mode) == "AUTO_LOITER"
    # at least 1 Hz of wall time
    n0 = sum(m.get_type() == "HEARTBEAT" for m in gcs.log)
    gcs.run(3.0, dt=0.05)
    assert sum(m.get_type() == "HEARTBEAT" for m in gcs.log) - n0 >= 2


def test_every_command_is_acked_to_its_sender(vehicle_cfg):
    gcs = Gcs(make_sitl(vehicle_cfg), sysid=42, compid=77)
    ack = gcs.command(31000)  # a MAV_CMD the SITL does not implement
    assert ack.result == M.MAV_RESULT_UNSUPPORTED
    assert (ack.target_system, ack.target_component) == (42, 77)
    ack = gcs.command(M.MAV_CMD_DO_SET_MODE, 0, 6)  # without the custom-mode flag
    assert ack.result == M.MAV_RESULT_UNSUPPORTED
    # a command for another component is not ours to answer
    gcs.send(M.MAVLink_command_long_message(1, 100, 31000, 0, 0, 0, 0, 0, 0, 0, 0))
    gcs.run(0.2)
    assert not [m for m in gcs.log[-50:] if m.get_type() == "COMMAND_ACK" and m.command == 31000
                and m is not ack]


def test_request_message_autopilot_version_and_home(vehicle_cfg):
    gcs = Gcs(make_sitl(vehicle_cfg))
    ack = gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    ver = gcs.wait(lambda m: m.get_type() == "AUTOPILOT_VERSION", 1.0)
    assert ver.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert ver.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert ver.capabilities == CAPABILITIES
    ack = gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    home = gcs.wait(lambda m: m.get_type() == "HOME_POSITION", 1.0)
    assert home.x == 0.0 and home.z == 0.0 and home.latitude != 0
    assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, 397).result == M.MAV_RESULT_UNSUPPORTED


def test_set_message_interval_sets_stream_rates_on_sim_time(vehicle_cfg):
    gcs = Gcs(make_sitl(vehicle_cfg))
    lpn = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    assert gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 100_000).result == M.MAV_RESULT_ACCEPTED
    gcs.clear()
    gcs.run(1.0)
    times = [m.time_boot_ms for m in gcs.log if m.get_type() == "LOCAL_POSITION_NED"]
    assert len(times) >= 8 and set(np.diff(times)) == {100}
    ack = gcs.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, lpn)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    iv = gcs.wait(lambda m: m.get_type() == "MESSAGE_INTERVAL", 1.0)
    assert iv.interval_us == 100_000
    gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, -1)  # disable
    gcs.clear()
    gcs.run(0.5)
    assert not [m for m in gcs.log if m.get_type() == "LOCAL_POSITION_NED"]
    gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 0)  # back to the default rate (50 Hz)
    gcs.clear()
    gcs.run(0.5)
    times = [m.time_boot_ms for m in gcs.log if m.get_type() == "LOCAL_POSITION_NED"]
    assert set(np.diff(times)) == {20}
    assert gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000).result == M.MAV_RESULT_UNSUPPORTED


def test_all_streams_are_sent(vehicle_cfg):
    gcs = Gcs(make_sitl(vehicle_cfg))
    gcs.run(2.5)
    kinds = {m.get_type() for m in gcs.log}
    for name in ("ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "HIGHRES_IMU", "EXTENDED_SYS_STATE",
                 "SYS_STATUS", "HOME_POSITION", "ACTUATOR_OUTPUT_STATUS", "HEARTBEAT"):
        assert name in kinds, name
    q = next(m for m in gcs.log if m.get_type() == "ATTITUDE_QUATERNION")
    assert math.isclose(q.q1 ** 2 + q.q2 ** 2 + q.q3 ** 2 + q.q4 ** 2, 1.0, rel_tol=1e-5)
    ess = next(m for m in reversed(gcs.log) if m.get_type() == "EXTENDED_SYS_STATE")
    assert ess.landed_state == M.MAV_LANDED_STATE_ON_GROUND
    imu = next(m for m in reversed(gcs.log) if m.get_type() == "HIGHRES_IMU")
    assert imu.zacc == pytest.approx(-G, abs=1e-3)  # resting: specific force up


def test_mission_protocol_stub(vehicle_cfg):
    gcs = Gcs(make_sitl(vehicle_cfg))
    gcs.send(M.MAVLink_mission_request_list_message(1, 1, 0))
    cnt = gcs.wait(lambda m: m.get_type() == "MISSION_COUNT", 1.0)
    assert cnt.count == 0 and (cnt.target_system, cnt.target_component) == GCS


# --------------------------------------------------------------------------- parameters
def test_param_protocol_list_read_and_px4_int32_encoding(vehicle_cfg):
    gcs = Gcs(make_sitl(vehicle_cfg))
    gcs.send(M.MAVLink_param_request_list_message(1, 1))
    gcs.run(0.1)
    values = {m.param_id: m for m in gcs.log if m.get_type() == "PARAM_VALUE"}
    assert set(values) == {s.name for s in PARAM_SPECS}
    assert all(m.param_count == len(PARAM_SPECS) for m in values.values())
    assert sorted(m.param_index for m in values.values()) == list(range(len(PARAM_SPECS)))
    for name in ("COM_OF_LOSS_T", "SYS_FAILURE_EN", "SIM_ENGINE_FAIL", "SIM_ENGINE_MUL", "SIM_WIND_SPD",
                 "SIM_WIND_DIR", "SIM_WIND_TURB", "SIM_WIND_TC", "SIM_MOT1_EFF", "SIM_MOT4_EFF"):
        assert name in values
    en = gcs.param("SYS_FAILURE_EN")
    assert en.param_type == M.MAV_PARAM_TYPE_INT32
    assert decode_param_int(en.param_value) == 1
    assert en.param_value != 1.0  # bytewise, not a cast: int 1 is the float 1.4e-45
    assert gcs.param("COM_OF_LOSS_T").param_value == pytest.approx(1.0)
    # by index too
    gcs.send(M.MAVLink_param_request_read_message(1, 1, b"", 0))
    first = gcs.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_index == 0, 1.0)
    assert first.param_id == PARAM_SPECS[0].name


def test_param_set_int32_and_float_live(vehicle_cfg):
    sitl = make_sitl(vehicle_cfg)
    gcs = Gcs(sitl)
    echo = gcs.set_param("SIM_ENGINE_FAIL", 4, int32=True)  # bit 2 = motor 3
    assert echo.param_type == M.MAV_PARAM_TYPE_INT32 and decode_param_int(echo.param_value) == 4
    gcs.set_param("SIM_ENGINE_MUL", 0.6)
    np.testing.assert_allclose(sitl.plant.efficiency, [1.0, 1.0, 0.6, 1.0])
    gcs.set_param("SIM_MOT1_EFF", 0.8)
    np.testing.assert_allclose(sitl.plant.efficiency, [0.8, 1.0, 0.6, 1.0], rtol=1e-6)
    gcs.set_param("SIM_ENGINE_FAIL", 0, int32=True)
    np.testing.assert_allclose(sitl.plant.efficiency, [0.8, 1.0, 1.0, 1.0], rtol=1e-6)
    # a float value for an integer parameter (as some tools send) is accepted when integral
    gcs.send(M.MAVLink_param_set_message(1, 1, b"SIM_ENGINE_FAIL", 1.0, M.MAV_PARAM_TYPE_REAL32))
    gcs.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "SIM_ENGINE_FAIL", 1.0)
    assert sitl.params["SIM_ENGINE_FAIL"] == 1


def test_param_set_out_of_range_is_refused_and_unknown_is_silent(vehicle_cfg):
    sitl = make_sitl(vehicle_cfg)
    gcs = Gcs(sitl)
    echo = gcs.set_param("SIM_MOT2_EFF", 1.5)
    assert echo.param_value == pytest.approx(1.0)  # unchanged value = refused
    assert sitl.plant.efficiency[1] == 1.0
    gcs.send(M.MAVLink_param_set_message(1, 1, b"NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32))
    gcs.send(M.MAVLink_param_request_read_message(1, 1, b"NO_SUCH_PARAM", -1))
    gcs.run(0.3)
    assert not [m for m in gcs.log if m.get_type() == "PARAM_VALUE" and m.param_id == "NO_SUCH_PARAM"]
    assert sitl.stats["param_unknown"] == 2


def test_wind_parameters_set_the_plant_wind(vehicle_cfg):
    sitl = make_sitl(vehicle_cfg)
    gcs = Gcs(sitl)
    gcs.set_param("SIM_WIND_SPD", 3.0)
    gcs.set_param("SIM_WIND_DIR", 270.0)  # from the west: blows toward +East
    np.testing.assert_allclose(sitl.plant.wind.mean_ned_m_s, [0.0, 3.0, 0.0], atol=1e-9)
    gcs.set_param("SIM_WIND_TURB", 0.5)
    gcs.set_param("SIM_WIND_TC", 3.0)
    assert sitl.plant.wind.prm[3:6].tolist() != [0.0, 0.0, 0.0]


# --------------------------------------------------------------------------- failure injection
def test_inject_failure_motor_off_restore_and_gate(vehicle_cfg):
    sitl = make_sitl(vehicle_cfg)
    gcs = Gcs(sitl)
    unit = 101
    ack = gcs.command(M.MAV_CMD_INJECT_FAILURE, unit, 1, 2)  # motor 2 OFF
    assert ack.result == M.MAV_RESULT_ACCEPTED
    np.testing.assert_allclose(sitl.plant.efficiency, [1, 0, 1, 1])
    assert gcs.command(M.MAV_CMD_INJECT_FAILURE, unit, 0, 2).result == M.MAV_RESULT_ACCEPTED  # OK
    np.testing.assert_allclose(sitl.plant.efficiency, [1, 1, 1, 1])
    assert gcs.command(M.MAV_CMD_INJECT_FAILURE, unit, 1, 0).result == M.MAV_RESULT_ACCEPTED  # all
    np.testing.assert_allclose(sitl.plant.efficiency, [0, 0, 0, 0])
    gcs.command(M.MAV_CMD_INJECT_FAILURE, unit, 0, 0)
    assert gcs.command(M.MAV_CMD_INJECT_FAILURE, unit, 2, 1).result == M.MAV_RESULT_UNSUPPORTED  # STUCK
    assert gcs.command(M.MAV_CMD_INJECT_FAILURE, 0, 1, 1).result == M.MAV_RESULT_UNSUPPORTED  # gyro
    assert gcs.command(M.MAV_CMD_INJECT_FAILURE, unit, 1, 7).result == M.MAV_RESULT_DENIED  # no motor 7
    gcs.set_param("SYS_FAILURE_EN", 0, int32=True)
    assert gcs.command(M.MAV_CMD_INJECT_FAILURE, unit, 1, 1).result == M.MAV_RESULT_DENIED
    np.testing.assert_allclose(sitl.plant.efficiency, [1, 1, 1, 1])


# --------------------------------------------------------------------------- arming, modes, offboard
def test_arm_disarm_and_modes(vehicle_cfg):
    sitl = make_sitl(vehicle_cfg)
    gcs = Gcs(sitl)
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    hb = gcs.wait(lambda m: m.get_type() == "HEARTBEAT", 2.0, dt=0.05)
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    ack = gcs.command(M.MAV_CMD_DO_SET_MODE, 129, PX4_MAIN_AUTO, 6)  # LAND
    assert ack.result == M.MAV_RESULT_ACCEPTED and sitl.custom_mode == PX4_MODE_LAND
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, 129, 42).result == M.MAV_RESULT_DENIED  # no such mode
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == M.MAV_RESULT_ACCEPTED
    assert not sitl.armed


def test_offboard_refused_without_setpoint_stream(vehicle_cfg):
    sitl = make_sitl(vehicle_cfg)
    gcs = Gcs(sitl)
    gcs.run(1.0)
    ack = gcs.command(M.MAV_CMD_DO_SET_MODE, 129, PX4_MAIN_OFFBOARD)
    assert ack.result == M.MAV_RESULT_DENIED and sitl.custom_mode != PX4_MODE_OFFBOARD
    gcs.setpoint([0.0] * 4)  # one setpoint is not a stream
    gcs.run(0.05)
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, 129, PX4_MAIN_OFFBOARD).result == M.MAV_RESULT_DENIED
    stream_setpoints(gcs, [0.0] * 4, 0.7)
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, 129, PX4_MAIN_OFFBOARD).result == M.MAV_RESULT_ACCEPTED
    hb = gcs.wait(lambda m: m.get_type() == "HEARTBEAT", 2.0, dt=0.05,
                  each=lambda new: gcs.setpoint([0.0] * 4))
    assert hb.custom_mode == px4_custom_mode(PX4_MAIN_OFFBOARD)


def test_setpoints_drive_motors_only_when_armed_in_offboard(vehicle_cfg):
    sitl = make_sitl(vehicle_cfg)
    gcs = Gcs(sitl)
    stream_setpoints(gcs, [0.3, 0.3, 0.3, 0.3], 0.7)
    assert sitl.motor_cmd.tolist() == [0, 0, 0, 0]  # disarmed, not in offboard
    gcs.command(M.MAV_CMD_DO_SET_MODE, 129, PX4_MAIN_OFFBOARD)
    stream_setpoints(gcs, [0.3, 0.3, 0.3, 0.3], 0.1)
    assert sitl.motor_cmd.tolist() == [0, 0, 0, 0]  # in offboard but disarmed
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    stream_setpoints(gcs, [0.1, 0.2, float("nan"), 0.4], 0.1)
    np.testing.assert_allclose(sitl.motor_cmd, [0.1, 0.2, 0.0, 0.4], rtol=1e-6)  # NaN = stopped
    out = gcs.wait(lambda m: m.get_type() == "ACTUATOR_OUTPUT_STATUS", 1.0,
                   each=lambda new: gcs.setpoint([0.1, 0.2, float("nan"), 0.4]))
    np.testing.assert_allclose(out.actuator[:4], [0.1, 0.2, 0.0, 0.4], rtol=1e-6)
    # thrust from the vehicle's thrust curve (factor 0 for the SIH quad: linear)
    np.testing.assert_allclose(sitl.core.thrust_cmd, np.array([0.1, 0.2, 0.0, 0.4]) * vehicle_cfg.thrust_max_n,
                               rtol=1e-6)
    # a non-linear thrust curve (THR_MDL_FAC-style): T = T_max (f c^2 + (1 - f) c)
    curved = vehicle_cfg.with_changes(thrust_curve_factor=0.5)
    sitl2 = make_sitl(curved)
    sitl2.commander.armed, sitl2.commander.custom_mode = True, PX4_MODE_OFFBOARD
    sitl2._on_set_actuator_control_target(M.MAVLink_set_actuator_control_target_message(
        0, 0, 1, 1, [0.5, 1.0, 0.0, 0.2, 0, 0, 0, 0]), None, 0.0)
    c = np.array([0.5, 1.0, 0.0, 0.2])
    np.testing.assert_allclose(sitl2.core.thrust_cmd, curved.thrust_max_n * (0.5 * c * c + 0.5 * c), rtol=1e-6)
    # a setpoint addressed to another system is ignored
    gcs.send(M.MAVLink_set_actuator_control_target_message(0, 0, 7, 1, [0.9] * 8))
    gcs.run(0.01)
    assert sitl.motor_cmd[0] == pytest.approx(0.1)


def test_offboard_loss_falls_back_to_hold_then_land_and_disarm(vehicle_cfg):
    sitl = make_sitl(vehicle_cfg, params={"SIM_OBL_HOLD_T": 1.0, "COM_OF_LOSS_T": 0.5})
    gcs = Gcs(sitl)
    stream_setpoints(gcs, [0.0] * 4, 0.7)
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, 129, PX4_MAIN_OFFBOARD).result == M.MAV_RESULT_ACCEPTED
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    stream_setpoints(gcs, [0.6] * 4, 1.2)  # climb on raw motor commands
    assert sitl.plant.truth().pos_ned_m[2] < -0.3
    last = sitl.motor_cmd.copy()
    t_stop = sitl.t_s
    modes = []

    def watch(new):
        for m in new:
            if m.get_type() == "HEARTBEAT":
                modes.append((sitl.t_s, m.custom_mode, bool(m.base_mode & 128), m.system_status))

    gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == PX4_MODE_HOLD, 3.0, dt=0.02,
             each=watch)
    assert sitl.failsafe and sitl.stats["offboard_losses"] == 1
    assert not np.allclose(sitl.motor_cmd, last)  # never left at the last command
    assert sitl.plant.truth().pos_ned_m[2] < -0.3  # still flying: the hold controller has it
    hb = gcs.wait(lambda m: m.get_type() == "HEARTBEAT", 2.0, dt=0.02)
    assert hb.system_status == M.MAV_STATE_CRITICAL
    gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == PX4_MODE_LAND, 4.0, dt=0.02,
             each=watch)
    gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and not m.base_mode & 128, 15.0, dt=0.05, each=watch)
    assert sitl.plant.on_ground and not sitl.plant.crashed
    t_hold = next(t for t, mode, _, _ in modes if mode == PX4_MODE_HOLD)
    assert t_hold - t_stop >= 0.5  # COM_OF_LOSS_T


def test_setpoints_from_the_companion_are_answers_in_lockstep(vehicle_cfg):
    clock = LockstepClock(timeout_s=1.0)
    sitl = make_sitl(vehicle_cfg, clock=clock)
    gcs = Gcs(sitl, sysid=1, compid=191)
    for _ in range(20):  # frozen until the first answer, however long we wait
        gcs.step(0.1)
    assert sitl.t_s == 0.0
    samples = [m for m in gcs.log if m.get_type() == "ATTITUDE_QUATERNION"]
    assert samples and all(m.time_boot_ms == 0 for m in samples)
    # each answer advances exactly one attitude sample (4 ms at the default 250 Hz)
    for k in range(5):
        last = [m for m in gcs.log if m.get_type() == "ATTITUDE_QUATERNION"][-1]
        gcs.setpoint([0.0] * 4, time_usec=last.time_boot_ms * 1000)
        gcs.step(0.001)
        assert sitl.t_s == pytest.approx(0.004 * (k + 1))
    # a stale answer (older sample time) does not advance
    gcs.setpoint([0.0] * 4, time_usec=1000)
    gcs.step(0.001)
    assert sitl.t_s == pytest.approx(0.020)
    # no answer: after the timeout, real time takes over (here the fake wall clock)
    gcs.step(0.5)
    assert sitl.t_s == pytest.approx(0.020)
    gcs.step(0.6)
    gcs.step(0.3)
    assert clock.free_running and clock.timeouts == 1 and sitl.t_s > 0.2
    last = [m for m in gcs.log if m.get_type() == "ATTITUDE_QUATERNION"][-1]
    gcs.setpoint([0.0] * 4, time_usec=last.time_boot_ms * 1000)
    gcs.step(0.001)
    assert not clock.free_running  # answers resumed: back to lockstep


def test_lockstep_handles_messages_after_the_answer_at_the_next_sample(vehicle_cfg):
    """A command that follows an answer belongs to the next instant, however datagrams batch."""
    sitl = make_sitl(vehicle_cfg, clock=LockstepClock(timeout_s=1.0))
    gcs = Gcs(sitl, sysid=1, compid=191)
    gcs.step(0.01)
    gcs.setpoint([0.0] * 4)  # answer to t = 0, then a command in the same batch
    gcs.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    gcs.step(0.001)
    text = next(m for m in gcs.log if m.get_type() == "STATUSTEXT" and m.text == "armed")
    assert text is not None and sitl.armed
    assert sitl.core.timeline_zero == pytest.approx(0.004)


def test_scenario_timeline_on_the_sitl_clock(vehicle_cfg):
    scn = scenario_from_dict({
        "duration_s": 10.0, "vehicle": str(__import__("pathlib").Path(VEHICLE_FILE).resolve()),
        "initial": {"position_ned_m": [0.0, 0.0, 0.0], "on_ground": True},
        "reference": {"kind": "hover", "position_ned_m": [0.0, 0.0, -2.0]},
        "sensors": {"enabled": False},
        "events": [
            {"t_s": 0.5, "type": "rotor", "motor": 3, "efficiency": 0.8},
            {"t_s": 0.8, "type": "wind", "speed_m_s": 2.0, "from_deg": 270.0},
            {"t_s": 1.0, "type": "motor_off", "motor": 1},
            {"t_s": 1.5, "type": "motor_on", "motor": 1},
            {"t_s": 1.5, "type": "rotor", "motor": 2, "efficiency": 0.5, "ramp_s": 1.0},
        ],
    })
    sitl = build_sitl(scenario=scn)
    gcs = Gcs(sitl)
    gcs.run(1.0)
    assert sitl.plant.efficiency.tolist() == [1, 1, 1, 1]  # timeline starts at the first arming
    gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    t_arm = sitl.core.timeline_zero
    gcs.run(t_arm + 0.6 - sitl.t_s)
    np.testing.assert_allclose(sitl.plant.efficiency, [1, 1, 0.8, 1])
    assert sitl.params["SIM_MOT3_EFF"] == pytest.approx(0.8)
    gcs.run(t_arm + 0.9 - sitl.t_s)
    np.testing.assert_allclose(sitl.plant.wind.mean_ned_m_s, [0, 2, 0], atol=1e-9)
    assert sitl.params["SIM_WIND_DIR"] == pytest.approx(270.0)
    gcs.run(t_arm + 1.2 - sitl.t_s)
    assert sitl.plant.efficiency[0] == 0.0
    gcs.run(t_arm + 2.0 - sitl.t_s)
    assert sitl.plant.efficiency[0] == 1.0
    assert 0.6 < sitl.plant.efficiency[1] < 0.9  # half way through the ramp to 0.5
    gcs.run(t_arm + 2.6 - sitl.t_s)
    assert sitl.plant.efficiency[1] == pytest.approx(0.5)


# --------------------------------------------------------------------------- real sockets
def test_udp_link_with_a_pymavlink_client(vehicle_cfg):
    sitl = build_sitl(vehicle=vehicle_cfg)
    sitl.open(["udpin:127.0.0.1:0"])
    port = sitl.links[0].conn.port.getsockname()[1]
    cli = open_mavlink(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
    try:
        with SitlThread(sitl):
            deadline = time.monotonic() + 30.0
            got = set()
            acked = None
            while time.monotonic() < deadline and acked is None:
                cli.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                if "HEARTBEAT" in got:
                    cli.mav.command_long_send(1, 1, 31000, 0, 0, 0, 0, 0, 0, 0, 0)
                for m in read_messages(cli) or []:
                    got.add(m.get_type())
                    if m.get_type() == "COMMAND_ACK":
                        acked = m
                time.sleep(0.05)
            assert acked is not None and acked.result == M.MAV_RESULT_UNSUPPORTED
            assert {"HEARTBEAT", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"} <= got
    finally:
        cli.close()
