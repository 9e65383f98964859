"""Telemetry streams of the SITL: one table (:data:`STREAMS`), one builder, one scheduler.

Each stream is a row of :data:`STREAMS`: its default rate and a function of the
vehicle's state snapshot that returns the message's fields in declaration
order (arrays flattened). :class:`StreamBuilder` turns those values into the
wire-order tuple the links' fast codec frames (the per-sample path) or into a
pymavlink message (REQUEST_MESSAGE answers, links without the fast path), so
a field is computed in one place whichever way it leaves. :class:`Streams`
schedules them on the simulated clock (steps of the physics rate);
``SET_MESSAGE_INTERVAL`` changes the rates.

The snapshot ``src`` a row reads is the vehicle core
(:class:`sitl.core.VehicleCore`): ``t_s``, ``sample()`` (measurement (13,)
and specific force (3,) at the current instant), ``motor_cmd``,
``landed_state_now()``, ``health``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

from pmrac_mav.core.mathk import euler
from pmrac_mav.link.transport import _info as msg_info, mavlink

M = mavlink

HOME_LAT_DEG = 47.397742
HOME_LON_DEG = 8.545594
HOME_ALT_M = 488.0
"""Geodetic origin of the local frame (PX4 SITL's default home, Zurich)."""
EARTH_RADIUS_M = 6371000.0

SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
           | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
           | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
           | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
           | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_BATTERY | M.MAV_SYS_STATUS_PREARM_CHECK)
"""SYS_STATUS sensor bits: present, enabled and (the pre-arm check not after a crash) healthy."""
PREARM_CHECK = M.MAV_SYS_STATUS_PREARM_CHECK

BATTERY_CELLS = 4
BATTERY_CELL_V = 4.05
"""The simulated battery: a 4S pack that neither drains nor sags (16.2 V, 100 %)."""


def _ms(t: float) -> int:
    return int(round(t * 1000.0))


def _us(t: float) -> int:
    return int(round(t * 1e6))


def geodetic(pos_ned) -> tuple[float, float, float]:
    """(lat deg, lon deg, AMSL altitude m) of a local NED position (flat earth at home)."""
    lat = HOME_LAT_DEG + math.degrees(pos_ned[0] / EARTH_RADIUS_M)
    lon = HOME_LON_DEG + math.degrees(pos_ned[1] / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
    return lat, lon, HOME_ALT_M - pos_ned[2]


# --------------------------------------------------------------------------- the table
def _attitude_quaternion(s):
    m, _ = s.sample()
    return (_ms(s.t_s), m[6], m[7], m[8], m[9], m[10], m[11], m[12], 0.0, 0.0, 0.0, 0.0)


def _attitude(s):
    m, _ = s.sample()
    r, p, y = euler(m[6:10])
    return (_ms(s.t_s), r, p, y, m[10], m[11], m[12])


def _local_position_ned(s):
    m, _ = s.sample()
    return (_ms(s.t_s), m[0], m[1], m[2], m[3], m[4], m[5])


def _highres_imu(s):
    m, a = s.sample()
    return (_us(s.t_s), a[0], a[1], a[2], m[10], m[11], m[12], 0.0, 0.0, 0.0, 1013.25, 0.0, -m[2], 20.0,
            0b111111, 0)


def _global_position_int(s):
    m, _ = s.sample()
    lat, lon, alt = geodetic(m[0:3])
    yaw = euler(m[6:10])[2]
    return (_ms(s.t_s), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
            int(round(-m[2] * 1000)), int(round(m[3] * 100)), int(round(m[4] * 100)), int(round(m[5] * 100)),
            int(round(math.degrees(yaw) % 360.0 * 100)) % 36000)


def _actuator_output_status(s):
    return (_us(s.t_s), 0b1111, *[float(c) for c in s.motor_cmd], *([0.0] * 28))


def _extended_sys_state(s):
    return (M.MAV_VTOL_STATE_UNDEFINED, s.landed_state_now())


def _sys_status(s):
    health = s.health()
    mv = int(round(BATTERY_CELLS * BATTERY_CELL_V * 1000))
    return (SENSORS, SENSORS, health, 100, mv, -1, 100, 0, 0, 0, 0, 0, 0, 0, 0, 0)


def _gps_raw_int(s):
    """A 3D fix at the true position (12 satellites, 0.5 m / 0.8 m accuracy)."""
    m, _ = s.sample()
    lat, lon, alt = geodetic(m[0:3])
    speed = math.hypot(m[3], m[4])
    cog = int(round(math.degrees(math.atan2(m[4], m[3])) % 360.0 * 100)) % 36000 if speed > 0.1 else 65535
    return (_us(s.t_s), M.GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round(alt * 1000)), 50, 80, int(round(speed * 100)), cog, 12, int(round(alt * 1000)),
            500, 800, 100, 0, 0)


def _battery_status(s):
    cells = [int(round(BATTERY_CELL_V * 1000))] * BATTERY_CELLS + [65535] * (10 - BATTERY_CELLS)
    return (0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 2500, *cells, -1, -1, -1, 100, 0,
            M.MAV_BATTERY_CHARGE_STATE_OK, 0, 0, 0, 0, 0, 0)


def _home_position(s):
    return (int(HOME_LAT_DEG * 1e7), int(HOME_LON_DEG * 1e7), int(HOME_ALT_M * 1000), 0.0, 0.0, 0.0,
            1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, _us(s.t_s))


def _system_time(s):
    return (int(time.time() * 1e6), _ms(s.t_s))


@dataclass(frozen=True)
class StreamDef:
    """One telemetry stream: default rate (Hz, simulated time) and its fields."""

    rate_hz: float
    fields: Callable


STREAMS: dict[str, StreamDef] = {
    "ATTITUDE_QUATERNION": StreamDef(250.0, _attitude_quaternion),
    "ATTITUDE": StreamDef(50.0, _attitude),
    "LOCAL_POSITION_NED": StreamDef(50.0, _local_position_ned),
    "GLOBAL_POSITION_INT": StreamDef(5.0, _global_position_int),
    "HIGHRES_IMU": StreamDef(50.0, _highres_imu),
    "ACTUATOR_OUTPUT_STATUS": StreamDef(10.0, _actuator_output_status),
    "EXTENDED_SYS_STATE": StreamDef(5.0, _extended_sys_state),
    "SYS_STATUS": StreamDef(2.0, _sys_status),
    "HOME_POSITION": StreamDef(0.5, _home_position),
    "GPS_RAW_INT": StreamDef(1.0, _gps_raw_int),
    "BATTERY_STATUS": StreamDef(0.5, _battery_status),
    "SYSTEM_TIME": StreamDef(1.0, _system_time),
}
"""Every stream the SITL sends, with PX4-like default rates."""

DEFAULT_RATES_HZ = {name: d.rate_hz for name, d in STREAMS.items()}
"""Default stream rates (Hz, simulated time); SET_MESSAGE_INTERVAL changes them."""

STREAM_ORDER = ("SYSTEM_TIME", "SYS_STATUS", "BATTERY_STATUS", "EXTENDED_SYS_STATE", "HOME_POSITION",
                "GPS_RAW_INT", "GLOBAL_POSITION_INT",
                "LOCAL_POSITION_NED", "HIGHRES_IMU", "ACTUATOR_OUTPUT_STATUS", "ATTITUDE",
                "ATTITUDE_QUATERNION")
"""Emission order within one instant: position before attitude, ATTITUDE_QUATERNION (the
inner-loop trigger and lockstep sample) last, so the companion's outer loop runs first."""

SAMPLE_STREAM = "ATTITUDE_QUATERNION"

ID_TO_STREAM = {getattr(M, f"MAVLINK_MSG_ID_{name}"): name for name in STREAMS}


# --------------------------------------------------------------------------- the builder
class _Plan:
    """How declaration-order values of one message type map onto its wire order."""

    __slots__ = ("info", "perm", "groups", "cls")

    def __init__(self, cls):
        self.cls = cls
        self.info = info = msg_info(cls)
        flat = []      # wire index of each flattened declaration value
        self.groups = []
        k = 0
        for _name, start, n in info.fields:
            flat.extend(range(start, start + (n or 1)))
            self.groups.append((k, n))
            k += n or 1
        inverse = [0] * len(flat)
        for decl_i, wire_i in enumerate(flat):
            inverse[wire_i] = decl_i
        self.perm = None if inverse == list(range(len(flat))) else tuple(inverse)

    def wire(self, values) -> tuple:
        return values if self.perm is None else tuple(values[i] for i in self.perm)

    def message(self, values):
        return self.cls(*[list(values[k:k + n]) if n else values[k] for k, n in self.groups])


class StreamBuilder:
    """Values of a stream from the table, as a wire-order tuple or a pymavlink message."""

    def __init__(self, table: dict = STREAMS):
        self.table = table
        self.plans = {name: _Plan(getattr(M, f"MAVLink_{name.lower()}_message")) for name in table}

    def info(self, name: str):
        return self.plans[name].info

    def values(self, name: str, src) -> tuple:
        """Declaration-order field values of stream ``name`` now."""
        return self.table[name].fields(src)

    def wire(self, name: str, src) -> tuple:
        return self.plans[name].wire(self.values(name, src))

    def message(self, name: str, src):
        return self.plans[name].message(self.values(name, src))

    def send(self, name: str, src, links) -> None:
        """Send stream ``name`` on every link (the fast path where a link has it); nothing is built
        when there is no link (a vehicle whose links have no peer yet)."""
        if not links:
            return
        plan = self.plans[name]
        vals = self.values(name, src)
        wire = None
        for link in links:
            send_values = getattr(link, "send_values", None)
            if send_values is not None:
                if wire is None:
                    wire = plan.wire(vals)
                send_values(plan.info, wire)
            else:
                link.send(plan.message(vals))


# --------------------------------------------------------------------------- the scheduler
@dataclass
class Stream:
    name: str
    interval_steps: int     # 0 = off
    next_step: int = 0


class Streams:
    """The stream schedule on the physics step grid (``dt_s``) and its emission."""

    def __init__(self, dt_s: float, overrides_hz: dict | None = None):
        self.dt_s = dt_s
        self.overrides_hz = dict(overrides_hz or {})
        unknown = set(self.overrides_hz) - set(STREAMS)
        if unknown:
            raise ValueError(f"unknown stream(s) {sorted(unknown)}; known: {', '.join(STREAMS)}")
        self.builder = StreamBuilder()
        self.table = {name: Stream(name, self.steps(self.default_hz(name))) for name in STREAMS}
        self.ordered = [self.table[n] for n in STREAM_ORDER]
        self._next: int | None = None   # earliest next_step of the active streams (None: recompute)

    def steps(self, rate_hz: float | None) -> int:
        """Physics steps per period of ``rate_hz`` (0: off)."""
        if rate_hz is None or not rate_hz > 0.0 or not math.isfinite(rate_hz):
            return 0
        return max(1, int(round(1.0 / (rate_hz * self.dt_s))))

    def default_hz(self, name: str) -> float:
        return self.overrides_hz.get(name, STREAMS[name].rate_hz)

    def __getitem__(self, name: str) -> Stream:
        return self.table[name]

    def due(self) -> int | None:
        """The earliest ``next_step`` of the active streams (cached until streams change)."""
        if self._next is None:
            self._next = min((st.next_step for st in self.ordered if st.interval_steps), default=None)
        return self._next

    def interval_us(self, name: str) -> int:
        steps = self.table[name].interval_steps
        return int(round(steps * self.dt_s * 1e6)) if steps else -1

    def set_interval(self, name: str, interval_us: float, step: int) -> None:
        """SET_MESSAGE_INTERVAL semantics: < 0 off, 0 default rate, else the period in us
        (finite, checked by the caller)."""
        st = self.table[name]
        if interval_us < 0:
            st.interval_steps = 0
        elif interval_us == 0:
            st.interval_steps = self.steps(self.default_hz(name))
        else:
            st.interval_steps = max(1, int(round(interval_us * 1e-6 / self.dt_s)))
        if st.interval_steps:
            st.next_step = (step // st.interval_steps + 1) * st.interval_steps
        self._next = None

    def position_due(self, step: int) -> bool:
        """True if the outer loop's sample (LOCAL_POSITION_NED, else ATTITUDE_QUATERNION) goes
        out at ``step`` (or neither stream is on)."""
        st = self.table["LOCAL_POSITION_NED"]
        if not st.interval_steps:
            st = self.table[SAMPLE_STREAM]
        return not st.interval_steps or step >= st.next_step

    def emit(self, step: int, src, links) -> bool:
        """Send every stream due at ``step``; True if the attitude sample went out."""
        due = self.due()
        if due is None or step < due:
            return False
        sample = False
        for st in self.ordered:
            if st.interval_steps and step >= st.next_step:
                self.builder.send(st.name, src, links)
                st.next_step = (step // st.interval_steps + 1) * st.interval_steps
                if st.name == SAMPLE_STREAM:
                    sample = True
        self._next = None
        return sample

    def emit_all(self, src, links) -> None:
        """Every active stream now, regardless of schedule (lockstep re-sends before the start)."""
        for st in self.ordered:
            if st.interval_steps:
                self.builder.send(st.name, src, links)
