"""The SITL vehicle: the simulated plant behind a PX4-like MAVLink endpoint (INTERFACES §2).

MAVSDK, MAVProxy and the companion connect to it unchanged. What it does,
as PX4 does it:

- ``HEARTBEAT`` at 1 Hz (wall clock): ``MAV_TYPE_QUADROTOR``,
  ``MAV_AUTOPILOT_PX4``, ``base_mode`` 1 (+128 armed), PX4 ``custom_mode``
  (``main << 16 | sub << 24``).
- Every ``COMMAND_LONG`` / ``COMMAND_INT`` addressed to it gets a
  ``COMMAND_ACK`` back to the sender; unknown commands get
  ``MAV_RESULT_UNSUPPORTED``. Supported: ``REQUEST_MESSAGE`` (512),
  ``SET_MESSAGE_INTERVAL`` (511), ``GET_MESSAGE_INTERVAL`` (510), ARM/DISARM
  (400), ``DO_SET_MODE`` (176), ``INJECT_FAILURE`` (420), ``NAV_LAND`` (21),
  ``NAV_TAKEOFF`` (22), ``DO_FLIGHTTERMINATION`` (185),
  ``REQUEST_AUTOPILOT_CAPABILITIES`` (520).
- Parameter protocol, integers encoded bytewise like PX4 (see
  :data:`PARAM_SPECS` for the parameters: PX4's offboard-loss and failure
  injection ones, ArduPilot SITL's ``SIM_ENGINE_*`` / ``SIM_WIND_*`` and the
  per-motor ``SIM_MOTn_EFF``). All take effect immediately, in flight.
- Telemetry streams on the simulated clock, rates settable with
  ``SET_MESSAGE_INTERVAL``: ATTITUDE, ATTITUDE_QUATERNION,
  LOCAL_POSITION_NED, GLOBAL_POSITION_INT, HIGHRES_IMU, EXTENDED_SYS_STATE,
  SYS_STATUS, HOME_POSITION, ACTUATOR_OUTPUT_STATUS, SYSTEM_TIME.
- Offboard: ``SET_ACTUATOR_CONTROL_TARGET`` (``controls[0..3]`` = motors
  1..4, normalised 0..1, NaN = stopped) drives the motors only when armed and
  in OFFBOARD; OFFBOARD (mode or arming in it) is refused without a recent
  setpoint stream (> 2 Hz for :data:`OFFBOARD_MIN_STREAM_S`); when setpoints
  stop, the motors are never left at the last command: after
  ``SIM_ACT_LOSS_T`` (0.1 s) the built-in controller (:mod:`sitl.hold_controller`)
  holds the position (direct motor commands held open loop would tip the
  vehicle over within the second PX4 waits), and after ``COM_OF_LOSS_T`` the
  mode switches: HOLD (``COM_OBL_ACT`` = 1, the default) for
  ``SIM_OBL_HOLD_T`` seconds, then LAND, touchdown, disarm.
  The built-in controller also flies HOLD, LAND and TAKEOFF when commanded;
  the RC modes (POSCTL, ALTCTL, STABILIZED, MANUAL) are accepted and flown as
  a position hold, since there is no RC.
- Mission protocol stub (count 0), ``TIMESYNC`` answers, forwarding of the
  companion's NAMED_VALUE_FLOAT / DEBUG_FLOAT_ARRAY / STATUSTEXT to the other
  links (so a ground station's tlog records the adaptive estimates).
- A scenario timeline (rotor efficiency, motor off/on, wind, gusts,
  payload) played on the simulated clock, by default from the first
  position sample after the first arming (the instant the companion's
  reference starts, so scenario time is the in-process simulator's time).
- ``EXTENDED_SYS_STATE`` also goes out whenever the landed state changes,
  ahead of that instant's samples; ON_GROUND means the ground holds the
  vehicle (the plant's resting flag, the in-process simulator's "landed").

Efficiency of rotor i seen by the plant:
``lambda_i = SIM_MOTi_EFF x (SIM_ENGINE_MUL if bit i-1 of SIM_ENGINE_FAIL) x (0 if failed OFF)``,
where a failure is set by ``INJECT_FAILURE`` type OFF and cleared by type
OK. The scenario timeline (the shared :class:`sitl.timeline.TimelinePlayer`)
writes ``SIM_MOTi_EFF`` (a ``motor_off`` event sets it to 0 until
``motor_on``) and the wind parameters, so live PARAM_SETs and the timeline
act on one state (last writer wins). Wind: ``SIM_WIND_SPD`` /
``SIM_WIND_DIR`` (from-direction) / ``SIM_WIND_TURB`` / ``SIM_WIND_TC``.

Normalised commands become thrust with the vehicle's thrust curve
``T = T_max (f c^2 + (1 - f) c)``. Clocks: :mod:`sitl.clock`. In lockstep an
answer to an attitude sample is a ``SET_ACTUATOR_CONTROL_TARGET`` whose
``time_usec`` is at least the sample's time (or 0); messages that arrive after
the answer are handled after the physics advanced, so a run does not depend
on how the operating system batches datagrams.
"""

from __future__ import annotations

import collections
import csv
import math
import select
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pmrac_mav.core.mathk import quat_to_euler
from pmrac_mav.model.effectiveness import command_to_thrust, thrust_to_command
from pmrac_mav.model.wind import horizontal_wind
from pmrac_mav.link.transport import (
    FAST_SETPOINT_IDS, FastCodec, _info as _msg_info, attach_codec, AUTOPILOT_COMPONENT_ID, PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_AUTO_READY, PX4_AUTO_RTL,
    PX4_AUTO_TAKEOFF, PX4_MAIN_ALTCTL, PX4_MAIN_AUTO, PX4_MAIN_MANUAL, PX4_MAIN_OFFBOARD,
    PX4_MAIN_POSCTL, PX4_MAIN_STABILIZED, PX4_MODE_HOLD, PX4_MODE_LAND, PX4_MODE_OFFBOARD,
    PX4_MODE_TAKEOFF, connection_fd, decode_param_int, encode_param_int, mavlink, open_mavlink,
    param_id_str, px4_custom_mode, px4_mode, px4_mode_name, read_messages,
)

from .clock import LockstepClock, RealTimeClock
from .dynamics import CRASH_REASONS, W_IMPACT_MAX, crash_check
from .plant import advance
from .hold_controller import LAND_SPEED_M_S, TAKEOFF_SPEED_M_S, HoldController
from .timeline import TimelinePlayer
from .wind import wind_from_speed_dir

M = mavlink

DEFAULT_URLS = ("udpout:127.0.0.1:14540", "udpout:127.0.0.1:14550")
"""Like PX4 SITL: the offboard/API port (MAVSDK, the companion) and the ground-station port."""

DEFAULT_RATES_HZ = {
    "ATTITUDE_QUATERNION": 250.0,
    "ATTITUDE": 50.0,
    "LOCAL_POSITION_NED": 50.0,
    "GLOBAL_POSITION_INT": 5.0,
    "HIGHRES_IMU": 50.0,
    "ACTUATOR_OUTPUT_STATUS": 10.0,
    "EXTENDED_SYS_STATE": 5.0,
    "SYS_STATUS": 2.0,
    "HOME_POSITION": 0.5,
    "SYSTEM_TIME": 1.0,
}
"""Default stream rates (Hz, simulated time); SET_MESSAGE_INTERVAL changes them."""

STREAM_ORDER = ("SYSTEM_TIME", "SYS_STATUS", "EXTENDED_SYS_STATE", "HOME_POSITION", "GLOBAL_POSITION_INT",
                "LOCAL_POSITION_NED", "HIGHRES_IMU", "ACTUATOR_OUTPUT_STATUS", "ATTITUDE",
                "ATTITUDE_QUATERNION")
"""Emission order within one instant: position before attitude, ATTITUDE_QUATERNION (the
inner-loop trigger and lockstep sample) last, so the companion's outer loop runs first."""

HEARTBEAT_PERIOD_S = 1.0
RESEND_PERIOD_S = 0.5
"""Lockstep, before the first answer: how often (wall clock) the frozen t = 0 telemetry is re-sent."""

OFFBOARD_MIN_STREAM_S = 0.5
"""OFFBOARD needs setpoints streaming without a gap longer than OFFBOARD_MAX_GAP_S for this
long. (PX4 documents > 2 Hz for about a second; a client that streams about one second is
always accepted.)"""
OFFBOARD_MAX_GAP_S = 0.5
"""A longer gap breaks the setpoint stream (PX4's > 2 Hz)."""

AUTO_RATE_HZ = 250.0
"""Rate of the built-in hold/land/take-off controller (simulated time)."""
MAX_CHUNK_S = 0.01
"""Longest physics chunk between two checks (failsafes, timeline ramps)."""
LOG_RATE_HZ = 50.0
"""Truth log (``--log``) rate, simulated time."""

HOME_LAT_DEG = 47.397742
HOME_LON_DEG = 8.545594
HOME_ALT_M = 488.0
"""Geodetic origin of the local frame (PX4 SITL's default home, Zurich)."""
EARTH_RADIUS_M = 6371000.0

FLIGHT_SW_VERSION = (1 << 24) | (13 << 16) | (3 << 8) | 255   # reported as PX4 v1.13.3 release
CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | M.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2)

FAILURE_UNIT_SYSTEM_MOTOR = 101
FAILURE_TYPE_OK = 0
FAILURE_TYPE_OFF = 1
FORCE_MAGIC = 21196.0  # ARM_DISARM param2: force (PX4)

SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
           | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
           | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
           | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)

FORWARDED = frozenset({"NAMED_VALUE_FLOAT", "NAMED_VALUE_INT", "DEBUG_FLOAT_ARRAY", "DEBUG_VECT",
                       "DEBUG", "STATUSTEXT"})
"""Messages from other components that are forwarded to the other links (PX4 MAV_x_FORWARD)."""


# --------------------------------------------------------------------------- parameters
@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name (<= 16 chars), type, default, bounds, unit, description."""

    name: str
    type: str        # "INT32" or "REAL32"
    default: float
    lo: float
    hi: float
    unit: str
    doc: str

    @property
    def mav_type(self) -> int:
        return M.MAV_PARAM_TYPE_INT32 if self.type == "INT32" else M.MAV_PARAM_TYPE_REAL32


PARAM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("COM_OF_LOSS_T", "REAL32", 1.0, 0.0, 60.0, "s",
              "PX4: offboard setpoints older than this trigger the offboard-loss failsafe"),
    ParamSpec("COM_OBL_ACT", "INT32", 1, 0, 2, "",
              "PX4: offboard-loss action: 0 land, 1 hold (then land after SIM_OBL_HOLD_T), 2 return (here: land)"),
    ParamSpec("COM_DISARM_LAND", "REAL32", 2.0, -1.0, 20.0, "s",
              "PX4: disarm this long after landing (-1: never)"),
    ParamSpec("MIS_TAKEOFF_ALT", "REAL32", 2.5, 0.5, 100.0, "m", "PX4: NAV_TAKEOFF altitude above home"),
    ParamSpec("SYS_FAILURE_EN", "INT32", 1, 0, 1, "",
              "PX4: allow MAV_CMD_INJECT_FAILURE (PX4 default 0; this simulator defaults to 1)"),
    ParamSpec("MAV_SYS_ID", "INT32", 1, 1, 250, "", "PX4: MAVLink system id (read only here)"),
    ParamSpec("SIM_ACT_LOSS_T", "REAL32", 0.1, 0.0, 60.0, "s",
              "SITL: in OFFBOARD, motor setpoints older than this are replaced by the built-in controller "
              "(holding position) until they resume or COM_OF_LOSS_T switches to HOLD (0: hold the last one)"),
    ParamSpec("SIM_OBL_HOLD_T", "REAL32", 5.0, 0.0, 3600.0, "s",
              "SITL: after an offboard loss, hold this long before landing (0: hold until disarmed)"),
    ParamSpec("SIM_ENGINE_FAIL", "INT32", 0, 0, 15, "",
              "ArduPilot SITL: bitmask of motors scaled by SIM_ENGINE_MUL (bit 0 = motor 1)"),
    ParamSpec("SIM_ENGINE_MUL", "REAL32", 1.0, 0.0, 1.0, "", "ArduPilot SITL: thrust multiplier of the masked motors"),
    ParamSpec("SIM_WIND_SPD", "REAL32", 0.0, 0.0, 50.0, "m/s", "ArduPilot SITL: horizontal mean wind speed"),
    ParamSpec("SIM_WIND_DIR", "REAL32", 0.0, 0.0, 360.0, "deg",
              "ArduPilot SITL: direction the wind comes FROM (270 = blowing East)"),
    ParamSpec("SIM_WIND_TURB", "REAL32", 0.0, 0.0, 20.0, "m/s", "ArduPilot SITL: turbulence intensity (1-sigma)"),
    ParamSpec("SIM_WIND_TC", "REAL32", 2.0, 0.01, 600.0, "s", "ArduPilot SITL: turbulence time constant"),
    ParamSpec("SIM_MOT1_EFF", "REAL32", 1.0, 0.0, 1.0, "", "SITL: efficiency lambda of motor 1 (1 nominal, 0 off)"),
    ParamSpec("SIM_MOT2_EFF", "REAL32", 1.0, 0.0, 1.0, "", "SITL: efficiency lambda of motor 2"),
    ParamSpec("SIM_MOT3_EFF", "REAL32", 1.0, 0.0, 1.0, "", "SITL: efficiency lambda of motor 3"),
    ParamSpec("SIM_MOT4_EFF", "REAL32", 1.0, 0.0, 1.0, "", "SITL: efficiency lambda of motor 4"),
)


class Params:
    """The parameter table: typed values, bounds, PX4 wire encoding."""

    def __init__(self, specs=PARAM_SPECS, overrides: dict | None = None):
        self.specs = {s.name: s for s in specs}
        self.names = [s.name for s in specs]
        self.values: dict[str, float | int] = {}
        for s in specs:
            self.values[s.name] = int(s.default) if s.type == "INT32" else float(s.default)
        for k, v in (overrides or {}).items():
            if k not in self.specs:
                raise ValueError(f"unknown parameter {k} (known: {', '.join(self.names)})")
            if not self.set(k, v):
                raise ValueError(f"parameter {k}: value {v!r} out of range {self.range_text(k)}")

    def range_text(self, name: str) -> str:
        s = self.specs.get(name)
        return f"[{s.lo:g}, {s.hi:g}] {s.unit}".strip() if s else "?"

    def __getitem__(self, name: str):
        return self.values[name]

    def set(self, name: str, value) -> bool:
        """Set a known parameter to an in-range value; False (unchanged) otherwise."""
        s = self.specs.get(name)
        if s is None:
            return False
        try:
            v = float(value)
        except (TypeError, ValueError):
            return False
        if not math.isfinite(v) or not s.lo <= v <= s.hi:
            return False
        if s.type == "INT32":
            if v != int(v):
                return False
            self.values[name] = int(v)
        else:
            self.values[name] = v
        return True

    def wire_value(self, name: str) -> float:
        s = self.specs[name]
        v = self.values[name]
        return encode_param_int(int(v)) if s.type == "INT32" else float(v)

    def decode(self, name: str, param_value: float, param_type: int):
        """The value a PARAM_SET carries for ``name`` (bytewise INT32 as PX4; a float for an
        integer parameter is rounded when it is integral, so tools that send 1.0 work too)."""
        s = self.specs[name]
        if param_type in (M.MAV_PARAM_TYPE_INT32, M.MAV_PARAM_TYPE_UINT32, M.MAV_PARAM_TYPE_INT16,
                          M.MAV_PARAM_TYPE_UINT16, M.MAV_PARAM_TYPE_INT8, M.MAV_PARAM_TYPE_UINT8):
            return decode_param_int(param_value)
        if s.type == "INT32":
            return param_value if math.isfinite(param_value) else float("nan")
        return float(param_value)


# --------------------------------------------------------------------------- options
@dataclass(frozen=True)
class SitlOptions:
    """Everything about the endpoint that is not physics (the plant is built separately)."""

    system_id: int = 1
    component_id: int = AUTOPILOT_COMPONENT_ID
    rates_hz: dict = field(default_factory=dict)   # overrides of DEFAULT_RATES_HZ (Hz, 0 = off)
    actuator_group: int = 0
    timeline_start: str = "arm"       # "arm": t = 0 at the first arming; "boot": at start
    timeline_delay_s: float = 0.0     # added to every event time
    log_path: str | None = None
    params: dict = field(default_factory=dict)
    max_tilt_rad: float = math.radians(80.0)
    max_touchdown_speed_m_s: float = 3.0

    def __post_init__(self):
        if self.timeline_start not in ("arm", "boot"):
            raise ValueError(f"timeline_start must be 'arm' or 'boot', got {self.timeline_start!r}")
        unknown = set(self.rates_hz) - set(DEFAULT_RATES_HZ)
        if unknown:
            raise ValueError(f"unknown stream(s) {sorted(unknown)}; known: {', '.join(DEFAULT_RATES_HZ)}")


# --------------------------------------------------------------------------- links
class Link:
    """One MAVLink connection of the vehicle (its own sequence numbers)."""

    def __init__(self, url: str, system_id: int, component_id: int):
        self.url = url
        self.conn = open_mavlink(url, source_system=system_id, source_component=component_id)
        self.codec = attach_codec(self.conn, FAST_SETPOINT_IDS)  # struct-level framing (transport.FastCodec)
        self.closed = False

    @property
    def fd(self) -> int:
        return connection_fd(self.conn)

    def send(self, msg) -> None:
        if not self.closed:
            self.conn.write(self.codec.pack(msg))

    def send_values(self, info, values) -> None:
        """Send a message given as its wire-order values (the per-sample fast path)."""
        if not self.closed:
            self.conn.write(self.codec.pack_values(info, values))

    def write(self, raw: bytes) -> None:
        if not self.closed:
            self.conn.write(raw)

    def read(self) -> list:
        if self.closed:
            return []
        msgs = read_messages(self.conn)
        return msgs if msgs is not None else []

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self.conn.close()
            except OSError:
                pass


class MemoryLink:
    """An in-process link (tests, embedding): the same interface as :class:`Link`.

    Messages put with :meth:`deliver` are read by the vehicle; what it sends is
    packed, parsed back and appended to ``outbox`` (so it went through the wire format).
    """

    fd = None

    def __init__(self, system_id: int = 1, component_id: int = AUTOPILOT_COMPONENT_ID):
        self.url = "memory"
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._peers: dict[tuple[int, int], object] = {}
        self.inbox: collections.deque = collections.deque()
        self.outbox: collections.deque = collections.deque()
        self.closed = False
        self.codec = FastCodec(self.mav)

    def send(self, msg) -> None:
        if not self.closed:
            self.write(msg.pack(self.mav))

    def send_values(self, info, values) -> None:
        if not self.closed:
            self.write(self.codec.pack_values(info, values))

    def write(self, raw: bytes) -> None:
        self.outbox.extend(m for m in (self._parser.parse_buffer(bytearray(raw)) or [])
                           if m.get_type() != "BAD_DATA")

    def deliver(self, msg, system_id: int = 255, component_id: int = 190) -> None:
        """Queue ``msg`` as sent by ``(system_id, component_id)``."""
        mav = self._peers.get((system_id, component_id))
        if mav is None:
            mav = self._peers[(system_id, component_id)] = mavlink.MAVLink(None, system_id, component_id)
        parser = mavlink.MAVLink(None)
        self.inbox.extend(parser.parse_buffer(bytearray(msg.pack(mav))) or [])

    def read(self) -> list:
        msgs = list(self.inbox)
        self.inbox.clear()
        return msgs

    def close(self) -> None:
        self.closed = True


# --------------------------------------------------------------------------- helpers
def _euler(q) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad of q = [w, x, y, z] (the project's one conversion)."""
    return quat_to_euler(float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def _mode_allowed(main: int, sub: int) -> bool:
    if main == PX4_MAIN_AUTO:
        return sub in (PX4_AUTO_LOITER, PX4_AUTO_LAND, PX4_AUTO_TAKEOFF, PX4_AUTO_RTL, PX4_AUTO_READY)
    return main in (PX4_MAIN_OFFBOARD, PX4_MAIN_POSCTL, PX4_MAIN_ALTCTL, PX4_MAIN_MANUAL, PX4_MAIN_STABILIZED)


@dataclass
class _Stream:
    name: str
    interval_steps: int     # 0 = off
    next_step: int = 0


class _TimelineTarget:
    """What :class:`sitl.timeline.TimelinePlayer` drives in the SITL: the parameters.

    The shared player (the same one the in-process simulator uses) sets
    efficiencies and wind; here they land in ``SIM_MOTn_EFF`` / ``SIM_WIND_*``,
    so the scenario timeline and live PARAM_SETs act on one state (last writer
    wins) and a ground station reads the values back. Gusts and payload go to
    the plant (gust start times converted from timeline to plant time).
    """

    def __init__(self, sitl: "MavlinkVehicle"):
        self.sitl = sitl

    @property
    def efficiency(self) -> np.ndarray:
        p = self.sitl.params
        return np.array([p[f"SIM_MOT{i}_EFF"] for i in range(1, 5)])

    def set_efficiency(self, index0: int, value: float) -> None:
        self.sitl.params.values[f"SIM_MOT{index0 + 1}_EFF"] = float(value)
        self.sitl._apply_efficiency()

    def set_wind(self, mean_ned_m_s, turbulence_m_s, tau_s) -> None:
        s = self.sitl
        s._set_wind_vector(mean_ned_m_s)
        s.params.values["SIM_WIND_TURB"] = min(float(turbulence_m_s), 20.0)
        s.params.values["SIM_WIND_TC"] = min(max(float(tau_s), 0.01), 600.0)
        s._apply_wind()

    def add_gust(self, amplitude_ned_m_s, start_s: float, duration_s: float) -> None:
        s = self.sitl
        s.plant.add_gust(amplitude_ned_m_s, s._timeline_origin_s() + start_s, duration_s)

    def set_mass(self, mass_kg: float, inertia_diag=None) -> None:
        self.sitl.plant.set_mass(mass_kg, inertia_diag)


# --------------------------------------------------------------------------- the vehicle
class MavlinkVehicle:
    """A PX4 impersonation around a :class:`sitl.plant.Plant` (see module docstring).

    Construction does no I/O; :meth:`open` (or :meth:`add_link`) creates the
    links, :meth:`run` loops until :meth:`stop`, :meth:`close` releases
    everything. :meth:`poll` is one loop iteration (for tests and embedding).
    """

    def __init__(self, plant, *, options: SitlOptions | None = None, clock=None, events=(),
                 log=None):
        self.plant = plant
        self.vehicle = plant.vehicle
        self.opt = options or SitlOptions()
        self.clock = clock or RealTimeClock()
        self.params = Params(PARAM_SPECS, self.opt.params)
        self.links: list[Link] = []
        self.hold = HoldController(self.vehicle)
        self.log = log or (lambda text: None)
        dt = plant.dt_s
        self._dt = dt
        self._streams = {name: _Stream(name, self._interval_steps(hz)) for name, hz in DEFAULT_RATES_HZ.items()}
        for name, hz in self.opt.rates_hz.items():
            self._streams[name].interval_steps = self._interval_steps(hz)
        self._ordered = [self._streams[n] for n in STREAM_ORDER]
        self._auto_steps = self._interval_steps(AUTO_RATE_HZ)
        self._chunk_steps = self._interval_steps(1.0 / MAX_CHUNK_S)
        self._log_steps = self._interval_steps(LOG_RATE_HZ)
        # flight state
        self.armed = False
        self.custom_mode = PX4_MODE_HOLD
        self.failsafe = False
        self._failsafe_t = 0.0
        self.landed_state = M.MAV_LANDED_STATE_ON_GROUND
        self.motor_cmd = np.zeros(4)          # normalised command actually applied (0 = stopped)
        self._thrust_cmd = np.zeros(4)
        self._auto_next_step = 0
        self._act_stale = False   # OFFBOARD, motor setpoints older than SIM_ACT_LOSS_T: built-in control
        self._auto_target = np.zeros(3)
        self._auto_yaw = 0.0
        self._idle_on_ground = True
        self._landed_since: float | None = None
        self._last_auto_t: float | None = None
        # offboard stream
        self._last_sp_t: float | None = None
        self._stream_start_t: float | None = None
        # lockstep
        self._awaited_us: int | None = None
        self.answered = False
        self._boundary_done = False
        self._pending: collections.deque = collections.deque()
        # faults and environment
        self.motor_off = np.zeros(4, dtype=bool)
        self._wind_down_m_s = 0.0
        self.timeline = TimelinePlayer(events, self.vehicle)
        self._timeline_target = _TimelineTarget(self)
        self._timeline_zero: float | None = 0.0 if self.opt.timeline_start == "boot" else None
        self._timeline_start: float | None = self._timeline_zero
        """Plant time of scenario t = 0 (before the delay): boot, or the first position sample
        emitted after the first arming (see :meth:`_timeline_origin_s`)."""
        self._broadcast_t = -math.inf
        # bookkeeping
        self._wall_hb = -math.inf
        self._wall_resend = -math.inf
        self._stop_requested = threading.Event()
        self._log_next_step = 0
        self._log_fh = None
        self._log_writer = None
        self._last_flush = 0.0
        self.crash_reported = False
        self.stats = collections.Counter()
        self.answer_latency_s: collections.deque = collections.deque(maxlen=1_000_000)
        self._sample_sent_perf = 0.0
        self._t_rx = 0.0
        self._streams_next: int | None = None   # earliest next_step of the streams (None: recompute)
        self._meas_step = -1
        self._meas_cache: tuple = ([], [])
        self._zero3 = np.zeros(3)
        self._apply_efficiency()
        self._apply_wind()
        self._broadcast_values = dict(self.params.values)

    # ------------------------------------------------------------------ setup
    def _interval_steps(self, rate_hz: float) -> int:
        if rate_hz is None or rate_hz <= 0.0:
            return 0
        return max(1, int(round(1.0 / (rate_hz * self._dt))))

    def open(self, urls=DEFAULT_URLS) -> None:
        for url in urls:
            self.add_link(Link(url, self.opt.system_id, self.opt.component_id))
        if self.opt.log_path:
            path = Path(self.opt.log_path)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._log_fh = path.open("w", newline="")
            self._log_writer = csv.writer(self._log_fh)
            self._log_writer.writerow(TRUTH_LOG_COLUMNS)

    def add_link(self, link: Link) -> None:
        self.links.append(link)

    def close(self) -> None:
        for link in self.links:
            link.close()
        if self._log_fh is not None:
            self._log_fh.flush()
            self._log_fh.close()
            self._log_fh = None

    def stop(self) -> None:
        """Ask :meth:`run` to return (thread-safe, may be called before it starts)."""
        self._stop_requested.set()

    @property
    def t_s(self) -> float:
        return self.plant.t_s

    @property
    def mode_name(self) -> str:
        return px4_mode_name(self.custom_mode)

    def answer_latency_ms(self) -> dict:
        """Percentiles of attitude sample sent -> matching setpoint received (wall clock, ms)."""
        if not self.answer_latency_s:
            return {}
        a = np.asarray(self.answer_latency_s) * 1e3
        return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                "max": float(a.max())}

    # ------------------------------------------------------------------ loop
    def run(self, *, duration_s: float | None = None, wall_timeout_s: float | None = None) -> None:
        """Loop until :meth:`stop`, ``duration_s`` of simulated time or ``wall_timeout_s``."""
        wall0 = time.monotonic()
        while not self._stop_requested.is_set():
            now = time.monotonic()
            if wall_timeout_s is not None and now - wall0 > wall_timeout_s:
                break
            if duration_s is not None and self.plant.t_s >= duration_s:
                break
            wait = self.poll(now)
            fds = [link.fd for link in self.links if not link.closed and link.fd is not None]
            if wait > 0.0:
                if fds:
                    select.select(fds, [], [], wait)
                else:
                    time.sleep(wait)

    def poll(self, wall_s: float | None = None) -> float:
        """One iteration: read, handle, advance per the clock. Returns the wall time to wait."""
        wall = time.monotonic() if wall_s is None else wall_s
        t_rx = time.perf_counter()
        for link in self.links:
            for msg in link.read():
                self._pending.append((msg, link, t_rx))
        if wall - self._wall_hb >= HEARTBEAT_PERIOD_S:
            self._wall_hb = wall
            self._send_all(self._heartbeat())
        lock = self.clock.lockstep
        while self._pending:
            msg, link, self._t_rx = self._pending.popleft()
            self._handle(msg, link, wall)
            if lock and self.answered:
                self._advance(math.inf, stop_at_sample=True, wall=wall)
        target = self.clock.may_step(wall, self.plant.t_s, self.answered)
        if target is None:
            if not self._boundary_done:
                self._advance(self.plant.t_s, stop_at_sample=True, wall=wall)
            elif lock and not self.clock.engaged and wall - self._wall_resend >= RESEND_PERIOD_S:
                self._wall_resend = wall
                self._emit_all()
        else:
            self._advance(target, stop_at_sample=lock and not self.clock.free_running, wall=wall)
        self._flush_log(wall)
        return self.clock.wait_s(wall, self.plant.t_s, self._next_boundary_step() * self._dt)

    # ------------------------------------------------------------------ time advance
    def _next_boundary_step(self) -> int:
        s = self.plant.step_count
        nxt = s + self._chunk_steps
        due = self._streams_due()
        if due is not None and due < nxt:
            nxt = due
        if self.armed and (self.custom_mode != PX4_MODE_OFFBOARD or self._act_stale) and self._auto_next_step < nxt:
            nxt = self._auto_next_step
        if self._log_writer is not None and self._log_next_step < nxt:
            nxt = self._log_next_step
        if not self.timeline.done and self._timeline_start is not None:
            t_ev = self._timeline_origin_s() + self.timeline.events[len(self.timeline.applied)].t_s
            nxt = min(nxt, int(math.ceil(t_ev / self._dt - 1e-9)))
        return max(nxt, s + 1) if self._boundary_done else max(nxt, s)

    def _advance(self, until_s: float, *, stop_at_sample: bool, wall: float) -> None:
        """Process boundaries and integrate physics up to ``until_s`` (or the next sample)."""
        limit = self.plant.t_s + 1.0 if math.isinf(until_s) else until_s  # a safety bound
        while True:
            if not self._boundary_done:
                self._boundary_done = True
                if self._boundary(wall) and stop_at_sample:
                    return
            nxt = self._next_boundary_step()
            if nxt * self._dt > limit + 1e-9:
                return
            self._plant_step(nxt - self.plant.step_count)
            self._boundary_done = False

    def _streams_due(self) -> int | None:
        """The earliest ``next_step`` of the active streams (cached until streams change)."""
        if self._streams_next is None:
            self._streams_next = min((st.next_step for st in self._ordered if st.interval_steps), default=None)
        return self._streams_next

    def _plant_step(self, n: int) -> None:
        """``Plant.step`` holding the current thrust command, without its per-call argument checks
        (the command is always finite and clipped here): the compiled ``advance`` directly."""
        p = self.plant
        w = p.wind
        while n > 0:
            w.ensure_noise(n)
            row0 = int(w.noise_idx[0])
            k = min(n, w.noise.shape[0] - row0)
            p.contact = int(advance(p.x, p.cmd, p.lam, p.lam_target, p.lam_rate, w.state, w.prm, w.noise, row0,
                                    w.wind_ned, p.force_ext_ned, p.torque_ext_frd, p.prm, p.work, p.step_count,
                                    p.dt_s, k, p.sensors.hist_t, p.sensors.hist_x, p.sensors.hist_head,
                                    p.accel_frd))
            w.noise_idx[0] = row0 + k
            p.step_count += k
            n -= k

    def _boundary(self, wall: float) -> bool:
        """Everything due at the current instant; True if an attitude sample went out."""
        t = self.plant.t_s
        step = self.plant.step_count
        if self._timeline_start is None and self._timeline_zero is not None:
            self._start_timeline_if_due(t, step)
        self._timeline(t)
        self._check_offboard(t)
        self._check_crash()
        if self.armed and (self.custom_mode != PX4_MODE_OFFBOARD or self._act_stale) and step >= self._auto_next_step:
            self._auto_control(t)
            self._auto_next_step = step + self._auto_steps
        if self._log_writer is not None and step >= self._log_next_step:
            self._log_truth(t)
            self._log_next_step = step + self._log_steps
        landed = self._update_landed_state()
        if landed != self.landed_state:  # on change, ahead of the samples of this instant
            self.landed_state = landed
            self._send_all(M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, landed))
        sample = False
        due = self._streams_due()
        if due is not None and step >= due:
            for st in self._ordered:
                if st.interval_steps and step >= st.next_step:
                    fast = _FAST_STREAMS.get(st.name)
                    if fast is not None:
                        vals = self._values(st.name)
                        msg = None
                        for link in self.links:
                            send_values = getattr(link, "send_values", None)
                            if send_values is not None:
                                send_values(fast, vals)
                            else:  # a link without the fast path gets the message object
                                if msg is None:
                                    msg = self._build(st.name)
                                link.send(msg)
                    else:
                        self._send_all(self._build(st.name))
                    st.next_step = (step // st.interval_steps + 1) * st.interval_steps
                    if st.name == "ATTITUDE_QUATERNION":
                        sample = True
            self._streams_next = None
        if sample:
            self._awaited_us = int(round(t * 1e6))
            self._sample_sent_perf = time.perf_counter()
            self.answered = False
            self.clock.on_sample_sent(wall)
        return sample

    def _emit_all(self) -> None:
        for st in self._ordered:
            if st.interval_steps:
                self._send_all(self._build(st.name))

    # ------------------------------------------------------------------ motors
    def _set_motor_cmd(self, cmd) -> None:
        c = np.asarray(cmd, dtype=float)
        c = np.where(np.isfinite(c), np.clip(c, 0.0, 1.0), 0.0)
        self.motor_cmd[:] = c
        v = self.vehicle
        self._thrust_cmd[:] = command_to_thrust(c, v.thrust_max_n, v.thrust_curve_factor)
        self.plant.cmd[:] = self._thrust_cmd

    def _set_motor_cmd_list(self, cmd) -> None:
        """:meth:`_set_motor_cmd` for 4 Python floats (the setpoint path; same arithmetic as
        :func:`command_to_thrust`, element by element)."""
        v = self.vehicle
        tmax, f = v.thrust_max_n, v.thrust_curve_factor
        c = [min(max(x, 0.0), 1.0) if x == x and abs(x) != math.inf else 0.0 for x in cmd]
        self.motor_cmd[:] = c
        thrust = [tmax * (f * x * x + (1.0 - f) * x) for x in c]
        self._thrust_cmd[:] = thrust
        self.plant.cmd[:] = thrust

    def _apply_efficiency(self) -> None:
        p = self.params
        mask, mul = p["SIM_ENGINE_FAIL"], p["SIM_ENGINE_MUL"]
        for i in range(4):
            lam = p[f"SIM_MOT{i + 1}_EFF"]
            if mask & (1 << i):
                lam *= mul
            if self.motor_off[i]:
                lam = 0.0
            lam = min(max(lam, 0.0), 1.0)
            if self.plant.efficiency[i] != lam:
                self.plant.set_efficiency(i, lam)

    def _wind_vector(self) -> np.ndarray:
        p = self.params
        return wind_from_speed_dir(p["SIM_WIND_SPD"], p["SIM_WIND_DIR"], self._wind_down_m_s)

    def _apply_wind(self) -> None:
        p = self.params
        self.plant.set_wind(mean_ned_m_s=self._wind_vector(), turbulence_m_s=p["SIM_WIND_TURB"],
                            tau_s=p["SIM_WIND_TC"])

    def _set_wind_vector(self, mean_ned) -> None:
        speed, from_deg = horizontal_wind(mean_ned)
        self.params.values["SIM_WIND_SPD"] = min(speed, 50.0)
        if speed > 1e-9:
            self.params.values["SIM_WIND_DIR"] = from_deg
        self._wind_down_m_s = float(mean_ned[2])

    # ------------------------------------------------------------------ modes
    def _set_mode(self, custom_mode: int, reason: str = "") -> None:
        if custom_mode == self.custom_mode:
            return
        old = self.mode_name
        self.custom_mode = custom_mode
        self.stats["mode_changes"] += 1
        if custom_mode != PX4_MODE_OFFBOARD:
            self._enter_auto()
        else:
            self.failsafe = False
        self._status(M.MAV_SEVERITY_INFO, f"mode {old} -> {self.mode_name}{': ' + reason if reason else ''}")

    def _enter_auto(self) -> None:
        """Capture the hold point (current position and heading) for the built-in controller."""
        if self._act_stale and self.custom_mode in (PX4_MODE_HOLD, PX4_MODE_LAND):
            self._act_stale = False  # the built-in controller already flies: keep its hold point and state
            return
        self._act_stale = False
        m = self.plant.measure()
        self._auto_target = m.pos_ned_m.copy()
        self._auto_yaw = _euler(m.q_wxyz)[2]
        self._idle_on_ground = self.plant.on_ground
        self._landed_since = None
        self._last_auto_t = None
        self.hold.reset()
        self._auto_next_step = self.plant.step_count
        if self.custom_mode == PX4_MODE_TAKEOFF:
            self._auto_target[2] = self.plant.ground_z_m - self.params["MIS_TAKEOFF_ALT"]
            self._idle_on_ground = False

    def _stream_ok(self, t: float) -> bool:
        if self._last_sp_t is None or self._stream_start_t is None:
            return False
        fresh = t - self._last_sp_t <= min(OFFBOARD_MAX_GAP_S, max(self.params["COM_OF_LOSS_T"], 1e-3))
        return fresh and self._last_sp_t - self._stream_start_t >= OFFBOARD_MIN_STREAM_S - 1e-9

    def _check_offboard(self, t: float) -> None:
        if self.custom_mode == PX4_MODE_OFFBOARD:
            act_t = self.params["SIM_ACT_LOSS_T"]
            if (self.armed and not self._act_stale and act_t > 0.0 and self._last_sp_t is not None
                    and t - self._last_sp_t > act_t):
                self._enter_auto()  # motor setpoints stale: stabilise here, do not hold the last command
                self._act_stale = True
                self.stats["actuator_stale"] += 1
                self._status(M.MAV_SEVERITY_WARNING, f"motor setpoints stale for > {act_t:g} s: stabilising")
            if self._last_sp_t is None or t - self._last_sp_t > self.params["COM_OF_LOSS_T"]:
                self.stats["offboard_losses"] += 1
                act = self.params["COM_OBL_ACT"]
                self.failsafe = self.armed
                self._failsafe_t = t
                self._set_mode(PX4_MODE_HOLD if act == 1 else PX4_MODE_LAND,
                               f"offboard setpoints lost for > {self.params['COM_OF_LOSS_T']:g} s")
        elif self.failsafe and self.custom_mode == PX4_MODE_HOLD:
            hold_t = self.params["SIM_OBL_HOLD_T"]
            if hold_t > 0.0 and t - self._failsafe_t >= hold_t:
                self._set_mode(PX4_MODE_LAND, "failsafe: hold time over")

    def _auto_control(self, t: float) -> None:
        """The built-in controller (hold, land, take-off) at AUTO_RATE_HZ."""
        m = self.plant.measure()
        dt = 1.0 / AUTO_RATE_HZ if self._last_auto_t is None else t - self._last_auto_t
        self._last_auto_t = t
        main, sub = px4_mode(self.custom_mode)
        on_ground = self.plant.on_ground
        landing = main == PX4_MAIN_AUTO and sub in (PX4_AUTO_LAND, PX4_AUTO_RTL)
        if landing and on_ground:
            self._set_motor_cmd(np.zeros(4))  # touchdown: spool down, then disarm
            if self._landed_since is None:
                self._landed_since = t
            delay = self.params["COM_DISARM_LAND"]
            if delay >= 0.0 and t - self._landed_since >= delay:
                self._disarm("landed")
            return
        self._landed_since = None
        if self._idle_on_ground and on_ground:
            self._set_motor_cmd(np.zeros(4))  # armed on the ground in hold: idle
            return
        self._idle_on_ground = False
        vz = LAND_SPEED_M_S if landing else None
        vmax = TAKEOFF_SPEED_M_S if self.custom_mode == PX4_MODE_TAKEOFF else None
        thrust = self.hold.update(dt, m.pos_ned_m, m.vel_ned_m_s, m.q_wxyz, m.omega_frd_rad_s,
                                  self._auto_target, self._auto_yaw, vz_sp_m_s=vz, vel_max_z_m_s=vmax)
        v = self.vehicle
        self._set_motor_cmd(thrust_to_command(thrust, v.thrust_max_n, v.thrust_curve_factor))
        if self.custom_mode == PX4_MODE_TAKEOFF and abs(m.pos_ned_m[2] - self._auto_target[2]) < 0.15:
            self._set_mode(PX4_MODE_HOLD, "take-off altitude reached")

    def _arm(self) -> None:
        self.armed = True
        self.stats["arms"] += 1
        self._set_motor_cmd(np.zeros(4))
        if self._timeline_zero is None:
            self._timeline_zero = self.plant.t_s
        if self.custom_mode != PX4_MODE_OFFBOARD:
            self._enter_auto()
        self._status(M.MAV_SEVERITY_INFO, "armed")

    def _disarm(self, reason: str) -> None:
        if not self.armed:
            return
        self.armed = False
        self.failsafe = False
        self._act_stale = False
        self._set_motor_cmd(np.zeros(4))
        self._status(M.MAV_SEVERITY_INFO, f"disarmed ({reason})")

    def _check_crash(self) -> None:
        """``Plant.check_crash(None, ...)`` with the compiled check called directly (every instant)."""
        p = self.plant
        code = int(crash_check(p.x, p.prm, self._zero3, self.opt.max_tilt_rad, math.inf,
                               self.opt.max_touchdown_speed_m_s, float(p.work[W_IMPACT_MAX])))
        p.work[W_IMPACT_MAX] = 0.0
        if code != 0 and not p.crashed:
            p.crashed = True
            p.crash_reason = CRASH_REASONS[code]
        reason = p.crash_reason if p.crashed else None
        if reason is not None and not self.crash_reported:
            self.crash_reported = True
            self._status(M.MAV_SEVERITY_EMERGENCY, f"crash: {reason}")
            self._disarm("crash")

    def _update_landed_state(self) -> int:
        """ON_GROUND while the ground holds the vehicle (the plant's resting flag, which is
        also what the in-process simulator gives the controller as "landed")."""
        if self.plant.resting:
            return M.MAV_LANDED_STATE_ON_GROUND
        main, sub = px4_mode(self.custom_mode)
        if self.armed and main == PX4_MAIN_AUTO and sub == PX4_AUTO_LAND:
            return M.MAV_LANDED_STATE_LANDING
        if self.armed and self.custom_mode == PX4_MODE_TAKEOFF:
            return M.MAV_LANDED_STATE_TAKEOFF
        return M.MAV_LANDED_STATE_IN_AIR

    # ------------------------------------------------------------------ timeline
    def _timeline_origin_s(self) -> float:
        """Plant time of timeline t = 0, plus the configured delay.

        ``timeline_start = "boot"``: plant t = 0. ``"arm"``: the first
        LOCAL_POSITION_NED emitted after the first arming (ATTITUDE_QUATERNION if
        that stream is off). The samples of that instant are the first a
        controller can answer armed (the ARM acknowledgement follows the samples
        of the instant it was handled at), and the companion starts its reference
        there too (:mod:`pmrac_mav.runtime.companion`), so scenario time, the
        reference and the in-process simulator's t = 0 coincide.
        """
        return (self._timeline_start or 0.0) + self.opt.timeline_delay_s

    @property
    def timeline_start_s(self) -> float | None:
        """Plant time of scenario t = 0 (None until it is known); the delay not included."""
        return self._timeline_start

    def _start_timeline_if_due(self, t: float, step: int) -> None:
        st = self._streams["LOCAL_POSITION_NED"]
        if not st.interval_steps:
            st = self._streams["ATTITUDE_QUATERNION"]
        if not st.interval_steps or step >= st.next_step:
            self._timeline_start = t
            self.log(f"t={t:8.3f} s  scenario timeline t = 0 (first position sample after arming)")

    def _timeline(self, t: float) -> None:
        if self._timeline_start is None or not self.timeline.events:
            return
        new = self.timeline.apply(self._timeline_target, t - self._timeline_origin_s())
        for ev in new:
            self.stats["events"] += 1
            self._status(M.MAV_SEVERITY_NOTICE, f"scenario t={ev.t_s:g}s: {ev.type}")
        if new or t - self._broadcast_t >= 0.5:  # tell ground stations what the timeline changed
            self._broadcast_t = t
            for name, value in self.params.values.items():
                if self._broadcast_values[name] != value:
                    self._broadcast_values[name] = value
                    self._send_all(self._param_value(name))

    # ------------------------------------------------------------------ messages in
    def _handle(self, msg, link: Link, wall: float) -> None:
        kind = msg.get_type()
        self.stats["rx_" + kind] += 1
        handler = getattr(self, "_on_" + kind.lower(), None)
        if handler is not None:
            handler(msg, link, wall)
        elif kind in FORWARDED and msg.get_srcSystem() == self.opt.system_id:
            raw = msg.get_msgbuf()
            for other in self.links:
                if other is not link:
                    other.write(raw)

    def _for_me(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.opt.system_id) and tc in (0, self.opt.component_id)

    def _ack(self, link: Link, msg, command: int, result: int, param2: int = 0) -> None:
        link.send(M.MAVLink_command_ack_message(command, result, 0, param2, msg.get_srcSystem(),
                                                msg.get_srcComponent()))

    def _on_heartbeat(self, msg, link, wall) -> None:
        pass

    def _on_set_actuator_control_target(self, msg, link, wall) -> None:
        if not self._for_me(msg):
            self.stats["sp_foreign"] += 1
            return
        t = self.plant.t_s
        if self._last_sp_t is None or t - self._last_sp_t > OFFBOARD_MAX_GAP_S:
            self._stream_start_t = t
        self._last_sp_t = t
        if (not self.answered and self._awaited_us is not None
                and (msg.time_usec == 0 or msg.time_usec >= self._awaited_us)):
            self.answered = True
            self.clock.on_answer(wall, t)
            if msg.time_usec == self._awaited_us:  # sample out -> its answer in, as the autopilot sees it
                self.answer_latency_s.append(self._t_rx - self._sample_sent_perf)
        if msg.group_mlx != self.opt.actuator_group:
            self.stats["sp_wrong_group"] += 1
            return
        if self.armed and self.custom_mode == PX4_MODE_OFFBOARD:
            if self._act_stale:
                self._act_stale = False
                self._status(M.MAV_SEVERITY_INFO, "motor setpoints resumed")
            self._set_motor_cmd_list(msg.controls[0:4])
            self.stats["sp_applied"] += 1
        else:
            self.stats["sp_ignored"] += 1

    def _on_command_long(self, msg, link, wall) -> None:
        self._command(msg, link, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                               msg.param5, msg.param6, msg.param7))

    def _on_command_int(self, msg, link, wall) -> None:
        self._command(msg, link, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                               float(msg.x), float(msg.y), msg.z))

    def _command(self, msg, link, cmd: int, p) -> None:
        if not self._for_me(msg):
            return
        self.stats[f"cmd_{cmd}"] += 1
        name = _COMMANDS.get(cmd)
        if name is None:
            self._ack(link, msg, cmd, M.MAV_RESULT_UNSUPPORTED)
            return
        result, after = getattr(self, name)(p)
        self._ack(link, msg, cmd, result)
        for out in after:
            link.send(out)

    # -- commands: each returns (MAV_RESULT, messages to send after the ACK)
    def _cmd_request_message(self, p):
        msg_id = int(p[0])
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return M.MAV_RESULT_ACCEPTED, [self._autopilot_version()]
        name = _ID_TO_STREAM.get(msg_id)
        if name is None:
            return M.MAV_RESULT_UNSUPPORTED, []
        return M.MAV_RESULT_ACCEPTED, [self._build(name)]

    def _cmd_capabilities(self, p):
        return M.MAV_RESULT_ACCEPTED, [self._autopilot_version()]

    def _cmd_set_message_interval(self, p):
        name = _ID_TO_STREAM.get(int(p[0]))
        if name is None:
            return M.MAV_RESULT_UNSUPPORTED, []
        interval_us = p[1]
        st = self._streams[name]
        if interval_us < 0:
            if self.clock.lockstep and name == "ATTITUDE_QUATERNION":
                return M.MAV_RESULT_DENIED, []  # lockstep needs its sample stream
            st.interval_steps = 0
        elif interval_us == 0:
            st.interval_steps = self._interval_steps(self.opt.rates_hz.get(name, DEFAULT_RATES_HZ[name]))
        else:
            st.interval_steps = max(1, int(round(interval_us * 1e-6 / self._dt)))
        if st.interval_steps:
            step = self.plant.step_count
            st.next_step = (step // st.interval_steps + 1) * st.interval_steps
        self._streams_next = None
        return M.MAV_RESULT_ACCEPTED, []

    def _cmd_get_message_interval(self, p):
        msg_id = int(p[0])
        name = _ID_TO_STREAM.get(msg_id)
        if name is None:
            return M.MAV_RESULT_UNSUPPORTED, []
        steps = self._streams[name].interval_steps
        us = int(round(steps * self._dt * 1e6)) if steps else -1
        return M.MAV_RESULT_ACCEPTED, [M.MAVLink_message_interval_message(msg_id, us)]

    def _cmd_arm_disarm(self, p):
        arm = p[0] >= 0.5
        force = abs(p[1] - FORCE_MAGIC) < 0.5
        if arm:
            if self.armed:
                return M.MAV_RESULT_ACCEPTED, []
            if self.plant.crashed and not force:
                return M.MAV_RESULT_DENIED, []
            if self.custom_mode == PX4_MODE_OFFBOARD and not self._stream_ok(self.plant.t_s):
                self._status(M.MAV_SEVERITY_WARNING, "arming denied: no offboard setpoint stream")
                return M.MAV_RESULT_DENIED, []
            self._arm()
            return M.MAV_RESULT_ACCEPTED, []
        if not self.armed:
            return M.MAV_RESULT_ACCEPTED, []
        if not self.plant.on_ground and not force:
            self._status(M.MAV_SEVERITY_WARNING, "disarming denied: not landed")
            return M.MAV_RESULT_DENIED, []
        self._disarm("command")
        return M.MAV_RESULT_ACCEPTED, []

    def _cmd_do_set_mode(self, p):
        base = int(p[0])
        if not base & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return M.MAV_RESULT_UNSUPPORTED, []
        main, sub = int(p[1]), int(p[2])
        if main == PX4_MAIN_AUTO and sub == 0:
            sub = PX4_AUTO_LOITER
        if not _mode_allowed(main, sub):
            return M.MAV_RESULT_DENIED, []
        if main == PX4_MAIN_OFFBOARD and not self._stream_ok(self.plant.t_s):
            self.stats["offboard_refused"] += 1
            self._status(M.MAV_SEVERITY_WARNING, "OFFBOARD refused: no recent setpoint stream")
            return M.MAV_RESULT_DENIED, []
        if main == PX4_MAIN_AUTO and sub == PX4_AUTO_TAKEOFF and not self.armed:
            return M.MAV_RESULT_DENIED, []
        new = px4_custom_mode(main, sub if main == PX4_MAIN_AUTO else 0)
        if new != self.custom_mode:
            self.failsafe = False
            self._set_mode(new, "commanded")
        return M.MAV_RESULT_ACCEPTED, []

    def _cmd_land(self, p):
        if not self.armed:
            return M.MAV_RESULT_DENIED, []
        self._set_mode(PX4_MODE_LAND, "NAV_LAND")
        return M.MAV_RESULT_ACCEPTED, []

    def _cmd_takeoff(self, p):
        if not self.armed:
            return M.MAV_RESULT_DENIED, []
        self._set_mode(PX4_MODE_TAKEOFF, "NAV_TAKEOFF")  # target: MIS_TAKEOFF_ALT above the ground
        return M.MAV_RESULT_ACCEPTED, []

    def _cmd_terminate(self, p):
        if p[0] < 0.5:
            return M.MAV_RESULT_ACCEPTED, []
        self.armed = False
        self._set_motor_cmd(np.zeros(4))
        self._status(M.MAV_SEVERITY_CRITICAL, "flight termination")
        return M.MAV_RESULT_ACCEPTED, []

    def _cmd_inject_failure(self, p):
        if not self.params["SYS_FAILURE_EN"]:
            self._status(M.MAV_SEVERITY_WARNING, "failure injection disabled (SYS_FAILURE_EN = 0)")
            return M.MAV_RESULT_DENIED, []
        unit, ftype, instance = int(p[0]), int(p[1]), int(p[2])
        if unit != FAILURE_UNIT_SYSTEM_MOTOR or ftype not in (FAILURE_TYPE_OK, FAILURE_TYPE_OFF):
            return M.MAV_RESULT_UNSUPPORTED, []
        if instance == 0:
            motors = range(4)
        elif 1 <= instance <= 4:
            motors = [instance - 1]
        else:
            return M.MAV_RESULT_DENIED, []
        for i in motors:
            self.motor_off[i] = ftype == FAILURE_TYPE_OFF
        self._apply_efficiency()
        what = "off" if ftype == FAILURE_TYPE_OFF else "restored"
        self._status(M.MAV_SEVERITY_WARNING, f"failure injected: motor {instance or 'all'} {what}")
        self.stats["failures_injected"] += 1
        return M.MAV_RESULT_ACCEPTED, []

    # -- parameters
    def _param_value(self, name: str):
        s = self.params.specs[name]
        return M.MAVLink_param_value_message(name.encode("ascii"), self.params.wire_value(name), s.mav_type,
                                             len(self.params.names), self.params.names.index(name))

    def _param_broadcast(self, *names: str) -> None:
        for n in names:
            self._send_all(self._param_value(n))

    def _on_param_request_list(self, msg, link, wall) -> None:
        if self._for_me(msg):
            for n in self.params.names:
                link.send(self._param_value(n))

    def _on_param_request_read(self, msg, link, wall) -> None:
        if not self._for_me(msg):
            return
        if msg.param_index >= 0:
            if msg.param_index < len(self.params.names):
                link.send(self._param_value(self.params.names[msg.param_index]))
            return
        name = param_id_str(msg.param_id)
        if name in self.params.specs:
            link.send(self._param_value(name))
        else:
            self.stats["param_unknown"] += 1  # PX4 stays silent on unknown names

    def _on_param_set(self, msg, link, wall) -> None:
        if not self._for_me(msg):
            return
        name = param_id_str(msg.param_id)
        if name not in self.params.specs:
            self.stats["param_unknown"] += 1
            return
        if name == "MAV_SYS_ID" or not self.params.set(name, self.params.decode(name, msg.param_value,
                                                                                   msg.param_type)):
            self.stats["param_rejected"] += 1
            link.send(self._param_value(name))  # the unchanged value tells the sender it was refused
            return
        self.stats["param_set"] += 1
        if name.startswith("SIM_MOT") or name.startswith("SIM_ENGINE"):
            self._apply_efficiency()
        elif name.startswith("SIM_WIND"):
            self._apply_wind()
        self._broadcast_values[name] = self.params[name]
        self._send_all(self._param_value(name))

    # -- missions (stub), time sync
    def _on_mission_request_list(self, msg, link, wall) -> None:
        if self._for_me(msg):
            link.send(M.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                      msg.mission_type))

    def _on_mission_clear_all(self, msg, link, wall) -> None:
        if self._for_me(msg):
            link.send(M.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(),
                                                    M.MAV_MISSION_ACCEPTED, msg.mission_type))

    def _on_mission_count(self, msg, link, wall) -> None:
        if self._for_me(msg):
            result = M.MAV_MISSION_ACCEPTED if msg.count == 0 else M.MAV_MISSION_UNSUPPORTED
            link.send(M.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(), result,
                                                    msg.mission_type))

    def _on_timesync(self, msg, link, wall) -> None:
        if msg.tc1 == 0:
            link.send(M.MAVLink_timesync_message(int(self.plant.t_s * 1e9), msg.ts1))

    # ------------------------------------------------------------------ messages out
    def _send_all(self, msg) -> None:
        for link in self.links:
            link.send(msg)

    def _status(self, severity: int, text: str) -> None:
        self.log(f"t={self.plant.t_s:8.3f} s  {text}")
        self._send_all(M.MAVLink_statustext_message(severity, text[:50].encode("ascii", "replace")))

    def _heartbeat(self):
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        if self.plant.crashed:
            status = M.MAV_STATE_EMERGENCY
        elif self.failsafe:
            status = M.MAV_STATE_CRITICAL
        else:
            status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, self.custom_mode,
                                           status, 3)

    def _autopilot_version(self):
        return M.MAVLink_autopilot_version_message(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8,
                                                   [0] * 8, 0, 0, 0x504D524143 + self.opt.system_id)

    def _meas(self) -> tuple[list, list]:
        """Sensor outputs at the current instant as float lists (measurement (13,), specific
        force (3,)); computed once per instant (sampling again at the same time is idempotent)."""
        step = self.plant.step_count
        if self._meas_step != step:
            m13, acc = self.plant.sensors.latest(self.plant.t_s)
            self._meas_cache = (m13.tolist(), acc.tolist())
            self._meas_step = step
        return self._meas_cache

    def _values(self, name: str) -> tuple:
        """Wire-order payload values of a per-sample stream (see ``_FAST_STREAMS``): the same
        fields as :meth:`_build`, without building a pymavlink message."""
        t = self.plant.t_s
        ms = int(round(t * 1000.0))
        m, a = self._meas()
        if name == "ATTITUDE_QUATERNION":
            return (ms, m[6], m[7], m[8], m[9], m[10], m[11], m[12], 0.0, 0.0, 0.0, 0.0)
        if name == "LOCAL_POSITION_NED":
            return (ms, m[0], m[1], m[2], m[3], m[4], m[5])
        if name == "ATTITUDE":
            r, pch, y = _euler(m[6:10])
            return (ms, r, pch, y, m[10], m[11], m[12])
        # HIGHRES_IMU
        return (int(round(t * 1e6)), a[0], a[1], a[2], m[10], m[11], m[12], 0.0, 0.0, 0.0, 1013.25, 0.0,
                -m[2], 20.0, 0b111111, 0)

    def _build(self, name: str):
        t = self.plant.t_s
        ms = int(round(t * 1000.0))
        us = int(round(t * 1e6))
        if name in ("ATTITUDE_QUATERNION", "ATTITUDE", "HIGHRES_IMU", "LOCAL_POSITION_NED",
                    "GLOBAL_POSITION_INT"):
            m = self.plant.measure()
            q, w = m.q_wxyz, m.omega_frd_rad_s
            if name == "ATTITUDE_QUATERNION":
                return M.MAVLink_attitude_quaternion_message(ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2],
                                                             [0.0, 0.0, 0.0, 0.0])
            if name == "ATTITUDE":
                r, pch, y = _euler(q)
                return M.MAVLink_attitude_message(ms, r, pch, y, w[0], w[1], w[2])
            p, v = m.pos_ned_m, m.vel_ned_m_s
            if name == "LOCAL_POSITION_NED":
                return M.MAVLink_local_position_ned_message(ms, p[0], p[1], p[2], v[0], v[1], v[2])
            if name == "HIGHRES_IMU":
                a = m.accel_frd_m_s2
                return M.MAVLink_highres_imu_message(us, a[0], a[1], a[2], w[0], w[1], w[2], 0.0, 0.0, 0.0,
                                                     1013.25, 0.0, float(-p[2]), 20.0, 0b111111, 0)
            lat = HOME_LAT_DEG + math.degrees(p[0] / EARTH_RADIUS_M)
            lon = HOME_LON_DEG + math.degrees(p[1] / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
            yaw = _euler(q)[2]
            return M.MAVLink_global_position_int_message(
                ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round((HOME_ALT_M - p[2]) * 1000)),
                int(round(-p[2] * 1000)), int(round(v[0] * 100)), int(round(v[1] * 100)),
                int(round(v[2] * 100)), int(round(math.degrees(yaw) % 360.0 * 100)) % 36000)
        if name == "ACTUATOR_OUTPUT_STATUS":
            act = [0.0] * 32
            act[0:4] = [float(c) for c in self.motor_cmd]
            return M.MAVLink_actuator_output_status_message(us, 0b1111, act)
        if name == "EXTENDED_SYS_STATE":
            self.landed_state = self._update_landed_state()
            return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, self.landed_state)
        if name == "SYS_STATUS":
            return M.MAVLink_sys_status_message(SENSORS, SENSORS, SENSORS, 100, 16200, -1, 100, 0, 0, 0, 0, 0, 0)
        if name == "HOME_POSITION":
            return M.MAVLink_home_position_message(int(HOME_LAT_DEG * 1e7), int(HOME_LON_DEG * 1e7),
                                                   int(HOME_ALT_M * 1000), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                                   0.0, 0.0, 0.0, us)
        if name == "SYSTEM_TIME":
            return M.MAVLink_system_time_message(int(time.time() * 1e6), ms)
        raise KeyError(name)

    # ------------------------------------------------------------------ truth log
    def _log_truth(self, t: float) -> None:
        x = self.plant.truth()
        row = [f"{t:.4f}", int(self.armed), self.mode_name]
        row += [f"{v:.5f}" for v in np.concatenate([x.pos_ned_m, x.vel_ned_m_s, x.q_wxyz, x.omega_frd_rad_s])]
        row += [f"{v:.4f}" for v in self.plant.efficiency]
        row += [f"{v:.4f}" for v in self.motor_cmd]
        row += [f"{v:.4f}" for v in self.plant.applied_thrust_n]
        row += [f"{v:.3f}" for v in self.plant.wind.wind_ned]
        row.append(f"{t - self._timeline_origin_s():.4f}" if self._timeline_start is not None else "nan")
        self._log_writer.writerow(row)

    def _flush_log(self, wall: float) -> None:
        if self._log_fh is not None and wall - self._last_flush > 0.5:
            self._last_flush = wall
            self._log_fh.flush()


TRUTH_LOG_COLUMNS = (["t_s", "armed", "mode", "pos_n_m", "pos_e_m", "pos_d_m", "vel_n_m_s", "vel_e_m_s",
                      "vel_d_m_s", "qw", "qx", "qy", "qz", "p_rad_s", "q_rad_s", "r_rad_s"]
                     + [f"lambda_{i}" for i in range(1, 5)] + [f"cmd_{i}" for i in range(1, 5)]
                     + [f"thrust_{i}_n" for i in range(1, 5)] + ["wind_n_m_s", "wind_e_m_s", "wind_d_m_s"]
                     + ["scenario_t_s"])
"""Columns of the SITL's truth log (``--log``); ``scenario_t_s`` is the scenario timeline's time
(NaN before it starts), i.e. the in-process simulator's ``t_s``."""

_ID_TO_STREAM = {getattr(M, f"MAVLINK_MSG_ID_{name}"): name for name in DEFAULT_RATES_HZ}

_FAST_STREAMS = {name: _msg_info(getattr(M, f"MAVLink_{name.lower()}_message"))
                 for name in ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ATTITUDE", "HIGHRES_IMU")}
"""Streams sent from plain values (:meth:`MavlinkVehicle._values`) through the links' fast codec."""

_COMMANDS = {  # MAV_CMD -> handler method (looked up on the instance)
    M.MAV_CMD_REQUEST_MESSAGE: "_cmd_request_message",
    M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: "_cmd_capabilities",
    M.MAV_CMD_SET_MESSAGE_INTERVAL: "_cmd_set_message_interval",
    M.MAV_CMD_GET_MESSAGE_INTERVAL: "_cmd_get_message_interval",
    M.MAV_CMD_COMPONENT_ARM_DISARM: "_cmd_arm_disarm",
    M.MAV_CMD_DO_SET_MODE: "_cmd_do_set_mode",
    M.MAV_CMD_NAV_LAND: "_cmd_land",
    M.MAV_CMD_NAV_TAKEOFF: "_cmd_takeoff",
    M.MAV_CMD_DO_FLIGHTTERMINATION: "_cmd_terminate",
    M.MAV_CMD_INJECT_FAILURE: "_cmd_inject_failure",
}



# --------------------------------------------------------------------------- factory
def build_sitl(*, scenario=None, vehicle=None, seed: int | None = None, lockstep: bool = False,
               lockstep_timeout_s: float | None = None, options: SitlOptions | None = None,
               sensors=None, log=None) -> MavlinkVehicle:
    """A vehicle ready to :meth:`~MavlinkVehicle.open`: from a scenario (vehicle, sensors, seed,
    physics rate, timeline, initial horizontal position and heading) or a bare vehicle config.

    The SITL always starts on the ground. A scenario that starts in hover has
    its timeline delayed by the reference's take-off time, so events keep their
    time relative to the hover (the companion climbs first).
    """
    from .clock import DEFAULT_LOCKSTEP_TIMEOUT_S
    from .plant import Plant

    warm_up_plant(scenario.vehicle if scenario is not None else vehicle)
    opt = options or SitlOptions()
    events = ()
    if scenario is not None:
        ini = scenario.initial
        pos = (ini.position_ned_m[0], ini.position_ned_m[1], 0.0)
        plant = Plant(scenario.vehicle, physics_rate_hz=scenario.physics_rate_hz, sensors=scenario.sensors,
                      seed=scenario.seed if seed is None else seed, initial_pos_ned=pos,
                      initial_yaw_rad=math.radians(ini.yaw_deg))
        events = scenario.events
        rates = {"ATTITUDE_QUATERNION": scenario.controller_rates.inner_hz,
                 "LOCAL_POSITION_NED": scenario.controller_rates.outer_hz, **opt.rates_hz}
        delay = opt.timeline_delay_s + (0.0 if ini.on_ground else scenario.reference.takeoff_s)
        opt = SitlOptions(**{**opt.__dict__, "rates_hz": rates, "timeline_delay_s": delay})
    else:
        if vehicle is None:
            raise ValueError("build_sitl needs a scenario or a vehicle")
        plant = Plant(vehicle, sensors=sensors, seed=0 if seed is None else seed)
    clock = (LockstepClock(lockstep_timeout_s or DEFAULT_LOCKSTEP_TIMEOUT_S) if lockstep
             else RealTimeClock())
    return MavlinkVehicle(plant, options=opt, clock=clock, events=events, log=log)


def warm_up_plant(vehicle) -> None:
    """Run the compiled plant kernels once on a throw-away plant (numba compiles or loads its
    cache on first use), so the first real step does not stall the MAVLink loop."""
    from .plant import Plant

    p = Plant(vehicle, seed=0)
    p.step(np.zeros(4), 2)
    p.measure()
    p.check_crash(None)


class SitlThread:
    """Run a :class:`MavlinkVehicle` in a background thread (``with SitlThread(v): ...``).

    Leaving the block stops the loop, joins the thread and closes the links.
    """

    def __init__(self, vehicle: MavlinkVehicle, *, join_timeout_s: float = 30.0):
        self.vehicle = vehicle
        self.join_timeout_s = join_timeout_s
        self.thread = threading.Thread(target=vehicle.run, name="sitl", daemon=True)
        self.error: BaseException | None = None

    def __enter__(self) -> MavlinkVehicle:
        self.thread.start()
        return self.vehicle

    def __exit__(self, *exc) -> None:
        self.vehicle.stop()
        self.thread.join(self.join_timeout_s)
        self.vehicle.close()
