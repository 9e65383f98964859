"""The bundled SITL as a native DDS participant with PX4's uXRCE-DDS topics.

The SITL vehicle core (:class:`sitl.core.VehicleCore`: plant, parameters,
commander, scenario timeline) behind the topics a companion sees on real PX4
through the Micro XRCE-DDS agent -- here without any agent: this process is a
DDS participant itself (cyclonedds), so CI can fly ``--output actuators-dds``.
Types, names and versions come from :mod:`pmrac_mav.link.dds.px4_msgs`
(generated from the PX4 tree).

Publishes (simulated clock, µs since the SITL started, as PX4 does with
``UXRCE_DDS_SYNCT=0``):

- ``rt/fmu/out/vehicle_odometry``: position/velocity NED, q, body rates, at
  the inner-loop sample rate (PX4: 100 Hz rate limit);
- ``rt/fmu/out/sensor_combined``: gyro and specific force at the same
  instants (PX4: the IMU rate);
- ``rt/fmu/out/vehicle_status_v2`` at 2 Hz and on every change;
  ``rt/fmu/out/vehicle_land_detected`` at 1 Hz and on change;
  ``rt/fmu/out/vehicle_command_ack_v1`` for every ``vehicle_command`` addressed
  to it (to its sender).

Subscribes ``rt/fmu/in/offboard_control_mode`` (the offboard stream: only
``direct_actuator`` is supported, anything else is counted and ignored, as
PX4's control allocator would overwrite the motors), ``rt/fmu/in/actuator_motors``
(``control[0..3]`` in PX4's CA_ROTOR order = this project's rotor order,
0..1, NaN = stopped; applied when armed in OFFBOARD with a fresh
``direct_actuator`` mode) and ``rt/fmu/in/vehicle_command`` (DO_SET_MODE,
COMPONENT_ARM_DISARM, NAV_LAND, NAV_TAKEOFF, DO_FLIGHTTERMINATION,
INJECT_FAILURE; others are acknowledged UNSUPPORTED).

Lockstep (:class:`sitl.clock.LockstepClock`): an ``actuator_motors`` whose
``timestamp_sample`` is at least the last odometry sample's time (or 0)
answers it and lets the physics advance to the next sample; offboard loss,
SIM_ACT_LOSS_T and COM_OF_LOSS_T run on simulated time exactly as behind the
MAVLink face.

One loop: :class:`DdsFace` is a face of :class:`sitl.mavlink_vehicle.MavlinkVehicle`
(``add_face``): the same clock, boundaries, lockstep and reboot as the MAVLink face,
and the MAVLink links the vehicle opens beside it (by default the tool port
18570 + instance, where ``pmrac-mav inject`` and ``profile play`` connect).

Networking: loopback only by default (cyclonedds configured for 127.0.0.1,
multicast off, unicast discovery to 127.0.0.1), one DDS domain per vehicle.
"""

from __future__ import annotations

import collections
import math
import os
import threading
import time

from pmrac_mav.link.dds.participant import Participant
from pmrac_mav.link.transport import mavlink, px4_mode

from .core import SitlOptions

M = mavlink

DEFAULT_RATES_HZ = {"odometry": 250.0, "status": 2.0, "landed": 1.0}
"""Sample (odometry + sensor_combined), vehicle_status, vehicle_land_detected rates (simulated time)."""
OFFBOARD_MODE_FRESH_S = 0.5
"""An actuator_motors sample drives the motors only if a direct_actuator offboard_control_mode
arrived within this much simulated time (PX4 checks the mode against COM_OF_LOSS_T)."""

# PX4 main/sub mode -> vehicle_status.nav_state
_NAV_STATE = {(1, 0): 0, (2, 0): 1, (3, 0): 2, (4, 4): 3, (4, 3): 4, (4, 5): 5, (5, 0): 10, (6, 0): 14,
              (7, 0): 15, (4, 2): 17, (4, 6): 18, (4, 1): 4, (4, 8): 19, (4, 9): 20}
CMD_NAV_LAND, CMD_NAV_TAKEOFF, CMD_DO_SET_MODE, CMD_TERMINATE = 21, 22, 176, 185
CMD_ARM_DISARM, CMD_INJECT_FAILURE = 400, 420


def nav_state(custom_mode: int) -> int:
    main, sub = px4_mode(custom_mode)
    return _NAV_STATE.get((main, sub if main == 4 else 0), 4)


class DdsFace:
    """PX4's uXRCE-DDS topics on a :class:`sitl.mavlink_vehicle.MavlinkVehicle`'s core: a face of
    the vehicle's one loop (:meth:`~sitl.mavlink_vehicle.MavlinkVehicle.add_face`), beside its
    MAVLink links (see module docstring).

    Construction does no I/O; the vehicle's ``open()`` calls :meth:`open` (participant, wake pipe).
    ``position_hz``: the outer-loop rate whose bucket the companion's link takes as its position
    sample (scenario t = 0 starts on it).
    """

    def __init__(self, vehicle, *, domain_id: int = 0, namespace: str = "", interface: str | None = "127.0.0.1",
                 rates_hz: dict | None = None, position_hz: float | None = None):
        self.vehicle = vehicle
        self.core = vehicle.core
        self.commander = self.core.commander
        self.plant = vehicle.plant
        self.stats = vehicle.stats
        self.opt = vehicle.opt
        self.domain_id = int(domain_id)
        self.namespace = namespace
        self.interface = interface
        rates = {**DEFAULT_RATES_HZ, **(rates_hz or {})}
        unknown = set(rates) - set(DEFAULT_RATES_HZ)
        if unknown:
            raise ValueError(f"unknown DDS stream(s) {sorted(unknown)}; known: {', '.join(DEFAULT_RATES_HZ)}")
        self._dt = self.plant.dt_s
        self._steps = {k: max(1, int(round(1.0 / (v * self._dt)))) for k, v in rates.items()}
        self._next = {k: 0 for k in self._steps}
        self.position_hz = position_hz
        self.dp: Participant | None = None
        self._w = {}
        self._msgs = None
        self._inbox: collections.deque = collections.deque()
        self._rfd = self._wfd = None
        self._wake_armed = threading.Event()
        self._last_direct_t: float | None = None
        self._status_key = None
        self._landed_state = None

    # ------------------------------------------------------------------ lifecycle (face protocol)
    def open(self) -> None:
        self.dp = Participant(self.domain_id, interface=self.interface, namespace=self.namespace)
        for key, base, name in (("odometry", "fmu/out/vehicle_odometry", "VehicleOdometry"),
                                ("imu", "fmu/out/sensor_combined", "SensorCombined"),
                                ("status", "fmu/out/vehicle_status", "VehicleStatus"),
                                ("landed", "fmu/out/vehicle_land_detected", "VehicleLandDetected"),
                                ("ack", "fmu/out/vehicle_command_ack", "VehicleCommandAck")):
            self._w[key] = self.dp.writer(base, name)
        self._rfd, self._wfd = os.pipe()
        os.set_blocking(self._rfd, False)
        os.set_blocking(self._wfd, False)
        for key, base, name in (("offboard", "fmu/in/offboard_control_mode", "OffboardControlMode"),
                                ("motors", "fmu/in/actuator_motors", "ActuatorMotors"),
                                ("command", "fmu/in/vehicle_command", "VehicleCommand")):
            self.dp.reader(base, name, self._listener(key))
        self._msgs = self.dp.msgs

    def _listener(self, key: str):
        def cb(sample):  # cyclonedds' thread: queue it and wake the loop
            self._inbox.append((key, sample, time.perf_counter()))
            if not self._wake_armed.is_set():
                self._wake_armed.set()
                try:
                    os.write(self._wfd, b"x")
                except (BlockingIOError, OSError):
                    pass
        return cb

    def close(self) -> None:
        if self.dp is not None:
            self.dp.close()
            self.dp = None
        for fd in (self._rfd, self._wfd):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._rfd = self._wfd = None

    def fds(self) -> list:
        return [self._rfd] if self._rfd is not None else []

    def read(self, wall: float) -> list:
        """What arrived since the last call, as ``(item, t_rx)`` for :meth:`handle` (in arrival order)."""
        if self._wake_armed.is_set():
            self._wake_armed.clear()
            try:
                while os.read(self._rfd, 4096):
                    pass
            except (BlockingIOError, OSError):
                pass
        out = []
        while self._inbox:
            key, sample, t_rx = self._inbox.popleft()
            out.append(((key, sample), t_rx))
        return out

    def reset(self) -> None:
        """Back to boot (the vehicle rebooted): schedules from t = 0, no offboard mode seen."""
        self._next = {k: 0 for k in self._steps}
        self._last_direct_t = None
        self._status_key = None
        self._landed_state = None

    # ------------------------------------------------------------------ schedule (face protocol)
    def due_step(self) -> int:
        return min(self._next.values())

    def position_due(self, step: int) -> bool:
        """The companion's link takes the first sample of each outer period as its position sample
        (pmrac_mav.link.dds.link: a bucket rule on the sample time)."""
        if self.position_hz is None:
            return step >= self._next["odometry"]
        period = max(1, int(round(1.0 / (self.position_hz * self._dt))))
        return step % period == 0 and step >= self._next["odometry"]

    def emit(self, step: int, wall: float) -> bool:
        """Everything due at ``step``; True if the lockstep sample (odometry) went out."""
        state = self.commander.landed_state
        if state != self._landed_state or step >= self._next["landed"]:
            self._publish_landed()
        self._publish_status(force=step >= self._next["status"])
        if step < self._next["odometry"]:
            return False
        self._publish_sample()
        self._next["odometry"] = (step // self._steps["odometry"] + 1) * self._steps["odometry"]
        return True

    def resend(self) -> None:
        """Lockstep, before the first answer: the frozen t = 0 samples again."""
        self._publish_sample()
        self._publish_status(force=True)
        self._publish_landed()

    # ------------------------------------------------------------------ publishing
    def _t_us(self) -> int:
        return int(round(self.plant.t_s * 1e6))

    def _publish_sample(self) -> None:
        m, acc = self.core.sample()
        t = self._t_us()
        msgs = self._msgs
        self._w["odometry"](msgs.VehicleOdometry(
            timestamp=t, timestamp_sample=t, pose_frame=1, position=m[0:3], q=m[6:10], velocity_frame=1,
            velocity=m[3:6], angular_velocity=m[10:13], position_variance=[0.0] * 3,
            orientation_variance=[0.0] * 3, velocity_variance=[0.0] * 3, reset_counter=0, quality=100))
        period = self._steps["odometry"] * self._dt
        self._w["imu"](msgs.SensorCombined(
            timestamp=t, gyro_rad=m[10:13], gyro_integral_dt=int(round(period * 1e6)),
            accelerometer_timestamp_relative=0, accelerometer_m_s2=acc, accelerometer_integral_dt=int(
                round(period * 1e6))))

    def _publish_status(self, force: bool = False) -> None:
        c = self.commander
        key = (c.armed, c.custom_mode, c.failsafe)
        if not force and key == self._status_key:
            return
        self._status_key = key
        step = self.plant.step_count
        self._next["status"] = (step // self._steps["status"] + 1) * self._steps["status"]
        nav = nav_state(c.custom_mode)
        self._w["status"](self._msgs.VehicleStatus(
            timestamp=self._t_us(), arming_state=2 if c.armed else 1, nav_state=nav,
            nav_state_user_intention=nav, nav_state_display=nav, failsafe=bool(c.failsafe),
            system_id=self.opt.system_id, component_id=self.opt.component_id,
            pre_flight_checks_pass=not self.plant.crashed))

    def _publish_landed(self) -> None:
        step = self.plant.step_count
        self._next["landed"] = (step // self._steps["landed"] + 1) * self._steps["landed"]
        state = self._landed_state = self.commander.landed_state
        landed = state == M.MAV_LANDED_STATE_ON_GROUND
        self._w["landed"](self._msgs.VehicleLandDetected(
            timestamp=self._t_us(), ground_contact=landed, maybe_landed=landed, landed=landed, at_rest=landed))

    # ------------------------------------------------------------------ input (face protocol)
    def handle(self, item, _src, wall: float) -> None:
        key, s = item
        self.stats["rx_" + key] += 1
        t = self.plant.t_s
        if key == "motors":
            try:
                controls = [float(x) for x in s.control[:4]]
            except (TypeError, ValueError):
                self.stats["sp_rejected"] += 1
                return
            if any(math.isinf(x) for x in controls):
                self.stats["sp_rejected"] += 1  # NaN = stopped; infinity means nothing
                return
            self.vehicle._on_answer(int(s.timestamp_sample), wall)
            fresh = self._last_direct_t is not None and t - self._last_direct_t <= OFFBOARD_MODE_FRESH_S
            if not fresh:
                self.stats["sp_without_direct_actuator"] += 1
                return
            self.core.apply_motor_command(t, controls)
        elif key == "offboard":
            if s.direct_actuator:
                self._last_direct_t = t
                self.core.note_setpoint(t)
            else:
                self.stats["offboard_mode_unsupported"] += 1
        elif key == "command":
            self._command(s)

    def _command(self, s) -> None:
        if int(s.target_system) not in (0, self.opt.system_id):
            self.stats["cmd_foreign"] += 1  # PX4 ignores commands for other systems (no ack)
            return
        cmd = int(s.command)
        p = (s.param1, s.param2, s.param3, s.param4, s.param5, s.param6, s.param7)
        self.stats[f"cmd_{cmd}"] += 1
        c = self.commander
        if any(math.isinf(v) for v in p):
            result = M.MAV_RESULT_DENIED
        elif cmd == CMD_DO_SET_MODE:
            result = c.set_mode_command(p[0], p[1], p[2])
        elif cmd == CMD_ARM_DISARM:
            result = c.arm_disarm(p[0], p[1])
        elif cmd == CMD_NAV_LAND:
            result = c.land()
        elif cmd == CMD_NAV_TAKEOFF:
            result = c.takeoff()
        elif cmd == CMD_TERMINATE:
            result = c.terminate(p[0])
        elif cmd == CMD_INJECT_FAILURE:
            result = self.core.inject_failure_command(p[0], p[1], p[2])
        else:
            result = M.MAV_RESULT_UNSUPPORTED
        if result != M.MAV_RESULT_ACCEPTED:
            self.stats["cmd_not_accepted"] += 1
        self._w["ack"](self._msgs.VehicleCommandAck(
            timestamp=self._t_us(), command=cmd, result=int(result), target_system=int(s.source_system),
            target_component=int(s.source_component), from_external=False))
        self._publish_status()


def build_dds_sitl(*, scenario=None, vehicle=None, seed: int | None = None, lockstep: bool = False,
                   lockstep_timeout_s: float | None = None, options: SitlOptions | None = None, sensors=None,
                   log=None, domain_id: int = 0, namespace: str = "", interface: str | None = "127.0.0.1",
                   rates_hz: dict | None = None):
    """A :class:`~sitl.mavlink_vehicle.MavlinkVehicle` with a :class:`DdsFace`, ready to ``open(urls)``
    (the same set-up as :func:`sitl.mavlink_vehicle.build_sitl`: the sample rate is the scenario's
    inner-loop rate, the position bucket its outer-loop rate). ``open(())`` opens no MAVLink link;
    ``open([url])`` adds MAVLink links beside the DDS face (e.g. the tool port ``inject`` uses)."""
    from pmrac_mav.link.dds.participant import require

    from .mavlink_vehicle import build_sitl

    require()  # the dds extra: DdsUnavailable (one line) before anything is built
    v = build_sitl(scenario=scenario, vehicle=vehicle, seed=seed, lockstep=lockstep,
                   lockstep_timeout_s=lockstep_timeout_s, options=options, sensors=sensors, log=log)
    rates = dict(rates_hz or {})
    position_hz = None
    if scenario is not None:
        rates.setdefault("odometry", scenario.controller_rates.inner_hz)
        position_hz = scenario.controller_rates.outer_hz
    v.add_face(DdsFace(v, domain_id=domain_id, namespace=namespace, interface=interface, rates_hz=rates,
                       position_hz=position_hz))
    return v


def dds_face(vehicle) -> DdsFace | None:
    """The vehicle's DDS face (None without one)."""
    return next((f for f in vehicle.faces if isinstance(f, DdsFace)), None)


class DdsSitlThread:
    """Run a vehicle with a DDS face in a background thread (``with DdsSitlThread(v): ...``); ``urls``:
    MAVLink links beside the face (default none)."""

    def __init__(self, vehicle, *, urls=(), join_timeout_s: float = 30.0):
        from .mavlink_vehicle import SitlThread

        self.vehicle = vehicle
        self.urls = tuple(urls)
        self._thread = SitlThread(vehicle, join_timeout_s=join_timeout_s)

    def __enter__(self):
        self.vehicle.open(self.urls)
        return self._thread.__enter__()

    def __exit__(self, *exc) -> None:
        self._thread.__exit__(*exc)
