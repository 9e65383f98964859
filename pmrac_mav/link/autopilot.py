"""The neutral autopilot boundary: typed samples in, typed commands out, one async link interface.

The companion's control code (:mod:`pmrac_mav.runtime.companion`) sees only
the types below; which wire carries them (MAVLink over UDP/TCP/serial, uXRCE-DDS,
an in-memory pair in tests) is the :class:`AutopilotLink` implementation's
business. Times are the autopilot's clock in integer microseconds (``t_us``;
MAVLink ``time_boot_ms * 1000``, PX4 uORB ``timestamp``), so a setpoint can
carry the time of the sample it answers; ``t_rx_s`` is the local
``time.perf_counter()`` at arrival (latency measurements only).

Samples (link -> companion), all immutable:

- :class:`AttitudeSample` ``(t_us, q (w, x, y, z), omega (rad/s, body FRD), t_rx_s)``
- :class:`PositionSample` ``(t_us, pos (m, NED), vel (m/s, NED), t_rx_s)``
- :class:`VehicleStatus` ``(system_id, armed, mode, offboard, t_rx_s)``: ``mode`` a
  readable PX4 mode name (``OFFBOARD``, ``AUTO_LOITER``, ...); one per autopilot
  heartbeat (MAVLink) or ``vehicle_status`` (DDS); also the liveness signal.
- :class:`LandedState` ``(landed, t_rx_s)``
- :class:`CommandAck` ``(family, result, t_rx_s)``: ``family`` one of :data:`FAMILIES`
  (the autopilot acknowledges per command id, so one command per family is in flight),
  ``result`` one of :class:`AckResult`.
- :class:`ActuatorStatus` ``(t_us, active, outputs, t_rx_s)``: what the autopilot
  applies to the motors (``ACTUATOR_OUTPUT_STATUS``, ``actuator_outputs``).
- :class:`StatusText` ``(severity, text, t_rx_s)``: text already made printable.

Commands (companion -> link):

- :class:`MotorCommand` ``(t_us, controls)``: per-motor 0..1 (NaN = stopped), motor
  order = this project's = PX4 quad-X; ``t_us`` = the answered attitude sample's time.
- :class:`RatesThrustCommand` ``(t_us, rates, thrust)``: body rates (rad/s) and
  collective thrust 0..1 (PX4's rate loop and allocator close the inner loop).
- :class:`Command` ``(kind, attempt, stream, hz)``: a vehicle command, one of
  :class:`CommandKind` (OFFBOARD, HOLD, LAND, ARM, DISARM, STREAM_RATE); acknowledged
  by a :class:`CommandAck` of its ``family``; ``attempt`` 1, 2, ... for retries.
- :class:`EstimateValues` ``(t_us, values)``: named adaptive estimates for a ground
  station (the link may pace or drop them; never in the way of a setpoint).

Interface (:class:`AutopilotLink`, async; one instance per autopilot)::

    link.set_receiver(callback)   # callback(sample) for every sample, callback(None) when the
                                  # link closes; called on the event loop, in arrival order
    await link.open()             # bind / connect; starts the link's own keep-alive (heartbeat)
    link.send(item)               # a MotorCommand | RatesThrustCommand | Command | EstimateValues;
                                  # never blocks; LinkClosed once closed
    await link.close()            # idempotent
    link.counters                 # collections.Counter of what the link dropped and why
    link.outputs                  # frozenset of the output kinds it can carry ("motors", "rates")
    link.name                     # "mavlink", "dds", ...

:class:`MavlinkAutopilot` implements it over a
:class:`~pmrac_mav.link.transport.Transport`. It locks onto the first
autopilot it hears (system id, component 1 and, on UDP, the address) and
ignores every other sender (counted): nothing is sent to anyone else.
"""

from __future__ import annotations

import asyncio
import enum
import math
from collections import Counter
from typing import Callable, NamedTuple

from .transport import (
    AUTOPILOT_COMPONENT_ID, DO_SET_MODE_BASE, PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD,
    PX4_MODE_OFFBOARD, Transport, TransportClosed, is_armed, mavlink as M, px4_mode_name,
)

LinkClosed = TransportClosed
"""Raised by :meth:`AutopilotLink.send` once the link is closed."""


# --------------------------------------------------------------------------- samples
def _t_s(sample) -> float:
    """The sample's autopilot time in seconds (``t_us`` / 1e6)."""
    return sample.t_us / 1e6


class AttitudeSample(NamedTuple):
    t_us: int
    q: tuple          # (w, x, y, z)
    omega: tuple      # (p, q, r) rad/s, body FRD
    t_rx_s: float = 0.0
    t_s = property(_t_s)


class PositionSample(NamedTuple):
    t_us: int
    pos: tuple        # NED, m
    vel: tuple        # NED, m/s
    t_rx_s: float = 0.0
    t_s = property(_t_s)


class VehicleStatus(NamedTuple):
    system_id: int
    armed: bool
    mode: str
    offboard: bool
    t_rx_s: float = 0.0


class LandedState(NamedTuple):
    landed: bool
    t_rx_s: float = 0.0


class AckResult(str, enum.Enum):
    ACCEPTED = "accepted"
    IN_PROGRESS = "in progress"
    TEMPORARILY_REJECTED = "temporarily rejected"
    DENIED = "denied"
    UNSUPPORTED = "unsupported"
    FAILED = "failed"
    CANCELLED = "cancelled"


class CommandAck(NamedTuple):
    family: str
    result: AckResult
    t_rx_s: float = 0.0


class ActuatorStatus(NamedTuple):
    t_us: int
    active: int       # bit mask of the outputs in use
    outputs: tuple
    t_rx_s: float = 0.0


class StatusText(NamedTuple):
    severity: int
    text: str
    t_rx_s: float = 0.0


# --------------------------------------------------------------------------- commands
class MotorCommand(NamedTuple):
    t_us: int
    controls: tuple   # 0..1 per motor, NaN = stopped


class RatesThrustCommand(NamedTuple):
    t_us: int
    rates: tuple      # body rates, rad/s
    thrust: float     # collective, 0..1


class CommandKind(str, enum.Enum):
    OFFBOARD = "OFFBOARD"
    HOLD = "HOLD"
    LAND = "LAND"
    ARM = "ARM"
    DISARM = "DISARM"
    STREAM_RATE = "STREAM_RATE"

    @property
    def family(self) -> str:
        return _FAMILY[self]


_FAMILY = {CommandKind.OFFBOARD: "mode", CommandKind.HOLD: "mode", CommandKind.LAND: "mode",
           CommandKind.ARM: "arm", CommandKind.DISARM: "arm", CommandKind.STREAM_RATE: "stream"}
FAMILIES = ("mode", "arm", "stream")
STREAMS = ("attitude", "position", "landed")


class Command(NamedTuple):
    kind: CommandKind
    attempt: int = 1
    stream: str | None = None   # STREAM_RATE: one of STREAMS
    hz: float = 0.0

    @property
    def family(self) -> str:
        return self.kind.family

    @property
    def name(self) -> str:
        if self.kind is CommandKind.STREAM_RATE:
            return f"STREAM_RATE({self.stream} {self.hz:g} Hz)"
        if self.kind in (CommandKind.OFFBOARD, CommandKind.HOLD, CommandKind.LAND):
            return f"SET_MODE({self.kind.value})"
        return self.kind.value

    def retry(self) -> "Command":
        return self._replace(attempt=self.attempt + 1)


class EstimateValues(NamedTuple):
    t_us: int
    values: tuple     # ((name, value), ...)


def printable(text, limit: int = 200) -> str:
    """``text`` (str or bytes) with every non-printable character shown as ``?``, at most ``limit`` long."""
    if isinstance(text, (bytes, bytearray)):
        text = bytes(text).split(b"\x00", 1)[0].decode("utf-8", errors="replace")
    text = str(text).split("\x00", 1)[0]
    return "".join(c if c.isprintable() else "?" for c in text[:limit])


# --------------------------------------------------------------------------- interface
class AutopilotLink:
    """What the companion needs from an autopilot connection (see module docstring)."""

    name = "abstract"
    outputs: frozenset = frozenset()

    def __init__(self):
        self.counters: Counter = Counter()
        self._receiver: Callable | None = None

    def set_receiver(self, callback: Callable | None) -> None:
        self._receiver = callback

    async def open(self) -> None:
        raise NotImplementedError

    def send(self, item) -> None:
        raise NotImplementedError

    async def close(self) -> None:
        raise NotImplementedError

    @property
    def closed(self) -> bool:
        raise NotImplementedError

    def _emit(self, sample) -> None:
        cb = self._receiver
        if cb is not None:
            cb(sample)


# --------------------------------------------------------------------------- MAVLink
_MAV_RESULT = {M.MAV_RESULT_ACCEPTED: AckResult.ACCEPTED, M.MAV_RESULT_IN_PROGRESS: AckResult.IN_PROGRESS,
               M.MAV_RESULT_TEMPORARILY_REJECTED: AckResult.TEMPORARILY_REJECTED,
               M.MAV_RESULT_DENIED: AckResult.DENIED, M.MAV_RESULT_UNSUPPORTED: AckResult.UNSUPPORTED,
               M.MAV_RESULT_FAILED: AckResult.FAILED, getattr(M, "MAV_RESULT_CANCELLED", 6): AckResult.CANCELLED}
_CMD_FAMILY = {M.MAV_CMD_DO_SET_MODE: "mode", M.MAV_CMD_COMPONENT_ARM_DISARM: "arm",
               M.MAV_CMD_SET_MESSAGE_INTERVAL: "stream"}
_STREAM_MSG = {"attitude": M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, "position": M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
               "landed": M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE}
_LANDED = (M.MAV_LANDED_STATE_ON_GROUND, M.MAV_LANDED_STATE_UNDEFINED)
HEARTBEAT_PERIOD_S = 1.0
ATTITUDE_TARGET_IGNORE_ATTITUDE = 128
"""``SET_ATTITUDE_TARGET.type_mask`` bit: attitude ignored (body rates + thrust only)."""


class MavlinkAutopilot(AutopilotLink):
    """:class:`AutopilotLink` over a MAVLink :class:`~pmrac_mav.link.transport.Transport`.

    ``system_id``/``component_id``: our ids (also the ids COMMAND_ACKs must be addressed to);
    ``target_system``: the autopilot's system id, 0 = the first autopilot heard;
    ``actuator_group`` / ``actuator_range`` (``unit`` 0..1 or ``symmetric`` -1..1): how
    :class:`MotorCommand` maps onto ``SET_ACTUATOR_CONTROL_TARGET``.
    """

    name = "mavlink"
    outputs = frozenset({"motors", "rates"})

    def __init__(self, transport: Transport, *, system_id: int = 1, component_id: int = 191,
                 target_system: int = 0, actuator_group: int = 0, actuator_range: str = "unit",
                 heartbeat_period_s: float = HEARTBEAT_PERIOD_S):
        super().__init__()
        self.transport = transport
        self.system_id = int(system_id)
        self.component_id = int(component_id)
        self.target_system = int(target_system) or None
        self.actuator_group = int(actuator_group)
        self.symmetric = actuator_range == "symmetric"
        self.heartbeat_period_s = float(heartbeat_period_s)
        # estimates waiting to be sent, one per setpoint: name -> (time ms, value); a newer value of a
        # name still waiting replaces it in place, so every name gets its turn even when a set has more
        # names than there are setpoints between two sets
        self._estimates: dict[str, tuple[int, float]] = {}
        self._hb_task: asyncio.Task | None = None
        self._att_cls = M.MAVLink_set_actuator_control_target_message
        self._zeros4 = [0.0] * 4

    # -- lifecycle -----------------------------------------------------------
    async def open(self) -> None:
        await self.transport.open()
        tr = self.transport
        try:
            while (queued := tr.recv_nowait()) is not None:
                self._on_message(queued)
        except TransportClosed:
            self._emit(None)
            return
        tr.set_receiver(self._on_message)
        self._hb_task = asyncio.get_running_loop().create_task(self._heartbeats(), name="heartbeat")

    async def close(self) -> None:
        if self._hb_task is not None:
            self._hb_task.cancel()
            await asyncio.gather(self._hb_task, return_exceptions=True)
            self._hb_task = None
        self.transport.set_receiver(None)
        await self.transport.close()

    @property
    def closed(self) -> bool:
        return self.transport.closed

    def heartbeat(self):
        return M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                           M.MAV_STATE_ACTIVE, 3)

    async def _heartbeats(self) -> None:
        while True:
            try:
                self.transport.send_nowait(self.heartbeat())
            except TransportClosed:
                return
            await asyncio.sleep(self.heartbeat_period_s)

    # -- receive -------------------------------------------------------------
    def _on_message(self, msg) -> None:
        if msg is None:
            self._emit(None)
            return
        sample = self.convert(msg)
        if sample is not None:
            self._emit(sample)

    def convert(self, msg):
        """The sample in MAVLink message ``msg`` from the locked autopilot, or None (counted)."""
        kind = msg._type
        hdr = msg._header
        src_sys, src_comp = hdr.srcSystem, hdr.srcComponent
        t_rx = getattr(msg, "t_rx_s", 0.0)
        if kind == "HEARTBEAT":
            if msg.autopilot == M.MAV_AUTOPILOT_INVALID or src_comp != AUTOPILOT_COMPONENT_ID:
                return None  # ground stations, other companions, cameras ...
            if self.target_system is None:
                self.target_system = src_sys
            if src_sys != self.target_system:
                self.counters["ignored_foreign"] += 1
                return None
            lock = getattr(self.transport, "lock_peer", None)
            if lock is not None:
                lock(getattr(msg, "src_addr", None))
            mode = int(msg.custom_mode)
            return VehicleStatus(src_sys, is_armed(msg), px4_mode_name(mode), mode == PX4_MODE_OFFBOARD, t_rx)
        if self.target_system is None:
            self.counters["before_heartbeat"] += 1
            return None
        if src_sys != self.target_system or src_comp != AUTOPILOT_COMPONENT_ID:
            self.counters["ignored_foreign"] += 1
            return None
        if kind == "ATTITUDE_QUATERNION":
            return AttitudeSample(int(msg.time_boot_ms) * 1000, (msg.q1, msg.q2, msg.q3, msg.q4),
                                  (msg.rollspeed, msg.pitchspeed, msg.yawspeed), t_rx)
        if kind == "LOCAL_POSITION_NED":
            return PositionSample(int(msg.time_boot_ms) * 1000, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz),
                                  t_rx)
        if kind == "COMMAND_ACK":
            if msg.target_system not in (0, self.system_id) or msg.target_component not in (0, self.component_id):
                self.counters["ack_not_for_us"] += 1
                return None
            family = _CMD_FAMILY.get(msg.command)
            if family is None:
                return None
            return CommandAck(family, _MAV_RESULT.get(msg.result, AckResult.FAILED), t_rx)
        if kind == "EXTENDED_SYS_STATE":
            return LandedState(msg.landed_state in _LANDED, t_rx)
        if kind == "ACTUATOR_OUTPUT_STATUS":
            return ActuatorStatus(int(msg.time_usec), int(msg.active), tuple(msg.actuator[:8]), t_rx)
        if kind == "STATUSTEXT":
            return StatusText(int(msg.severity), printable(getattr(msg, "_text_raw", None) or msg.text), t_rx)
        return None

    # -- send ----------------------------------------------------------------
    def send(self, item) -> None:
        tr = self.transport
        target = self.target_system or 1
        if type(item) is MotorCommand:
            c = item.controls
            if self.symmetric:
                controls = [2.0 * x - 1.0 if math.isfinite(x) else x for x in c[:4]]
            else:
                controls = list(c[:4])
            tr.send_nowait(self._att_cls(item.t_us, self.actuator_group, target, AUTOPILOT_COMPONENT_ID,
                                         controls + self._zeros4))
            if self._estimates:  # one estimate per setpoint: no burst in the control path
                tr.send_nowait(self._next_estimate())
        elif type(item) is RatesThrustCommand:
            r = item.rates
            tr.send_nowait(M.MAVLink_set_attitude_target_message(
                int(item.t_us // 1000) & 0xFFFFFFFF, target, AUTOPILOT_COMPONENT_ID, ATTITUDE_TARGET_IGNORE_ATTITUDE,
                [1.0, 0.0, 0.0, 0.0], float(r[0]), float(r[1]), float(r[2]), float(item.thrust)))
            if self._estimates:
                tr.send_nowait(self._next_estimate())
        elif type(item) is Command:
            tr.send_nowait(self.command_message(item))
        elif type(item) is EstimateValues:
            t_ms = int(item.t_us // 1000) & 0xFFFFFFFF
            for name, v in item.values:
                self._estimates[name] = (t_ms, float(v))
        else:
            raise TypeError(f"cannot send {type(item).__name__} to an autopilot")

    def _next_estimate(self):
        """The NAMED_VALUE_FLOAT of the oldest waiting estimate (removed from the queue)."""
        name = next(iter(self._estimates))
        t_ms, v = self._estimates.pop(name)
        return M.MAVLink_named_value_float_message(t_ms, name.encode("ascii"), v)

    def command_message(self, cmd: Command):
        """The COMMAND_LONG of a :class:`Command` (``confirmation`` = attempt - 1)."""
        k = cmd.kind
        if k is CommandKind.OFFBOARD:
            cid, p = M.MAV_CMD_DO_SET_MODE, (DO_SET_MODE_BASE, PX4_MAIN_OFFBOARD, 0)
        elif k is CommandKind.HOLD:
            cid, p = M.MAV_CMD_DO_SET_MODE, (DO_SET_MODE_BASE, PX4_MAIN_AUTO, PX4_AUTO_LOITER)
        elif k is CommandKind.LAND:
            cid, p = M.MAV_CMD_DO_SET_MODE, (DO_SET_MODE_BASE, PX4_MAIN_AUTO, PX4_AUTO_LAND)
        elif k is CommandKind.ARM:
            cid, p = M.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,)
        elif k is CommandKind.DISARM:
            cid, p = M.MAV_CMD_COMPONENT_ARM_DISARM, (0.0,)
        else:
            cid, p = M.MAV_CMD_SET_MESSAGE_INTERVAL, (_STREAM_MSG[cmd.stream], 1e6 / cmd.hz if cmd.hz > 0 else -1)
        params = [float(x) for x in p] + [0.0] * (7 - len(p))
        return M.MAVLink_command_long_message(self.target_system or 1, AUTOPILOT_COMPONENT_ID, cid,
                                              min(max(cmd.attempt - 1, 0), 255), *params)
