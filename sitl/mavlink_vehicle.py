"""The SITL vehicle: the simulated plant behind a PX4-like MAVLink endpoint (INTERFACES §2).

MAVSDK, MAVProxy and the companion connect to it unchanged. The vehicle is a
composition of parts a reader can name:

- :mod:`sitl.core` — plant, parameters, scenario timeline, motors (the part
  a DDS face shares), with :mod:`sitl.commander` (modes, arming, offboard entry
  and loss failsafe, built-in hold/land/take-off) and :mod:`sitl.truth_log`;
- :mod:`sitl.params` — the parameter table and the MAVLink parameter protocol;
- :mod:`sitl.streams` — the telemetry table, its one builder and the scheduler;
- :mod:`sitl.links` — the MAVLink connections;
- this module — the MAVLink face (message handlers, command translation,
  HEARTBEAT, forwarding) and the loop that advances time per the clock.

What it does, as PX4 does it:

- ``HEARTBEAT`` at 1 Hz (wall clock): ``MAV_TYPE_QUADROTOR``,
  ``MAV_AUTOPILOT_PX4``, ``base_mode`` 1 (+128 armed), PX4 ``custom_mode``
  (``main << 16 | sub << 24``).
- Every ``COMMAND_LONG`` / ``COMMAND_INT`` addressed to it gets a
  ``COMMAND_ACK`` back to the sender; unknown commands get
  ``MAV_RESULT_UNSUPPORTED``, fields out of range (NaN/inf/huge) ``MAV_RESULT_DENIED``.
  Supported: ``REQUEST_MESSAGE`` (512), ``SET_MESSAGE_INTERVAL`` (511),
  ``GET_MESSAGE_INTERVAL`` (510), ARM/DISARM (400), ``DO_SET_MODE`` (176),
  ``INJECT_FAILURE`` (420), ``NAV_LAND`` (21), ``NAV_TAKEOFF`` (22),
  ``DO_FLIGHTTERMINATION`` (185), ``REQUEST_AUTOPILOT_CAPABILITIES`` (520),
  ``PREFLIGHT_REBOOT_SHUTDOWN`` (246: reboot when disarmed, back to boot state).
  Reserved parameters must be 0 or NaN.
- MAVLink 2 signing (``signing_key``; :class:`sitl.links.SignControl`): with a
  key, unsigned, wrongly signed and replayed frames are dropped and counted;
  ``SETUP_SIGNING`` handled as PX4 does.
- Parameter protocol (:mod:`sitl.params`), telemetry streams on the simulated
  clock (:mod:`sitl.streams`), rates settable with ``SET_MESSAGE_INTERVAL``.
- Offboard: ``SET_ACTUATOR_CONTROL_TARGET`` (``controls[0..3]`` = motors
  1..4, normalised 0..1, NaN = stopped) or ``SET_ATTITUDE_TARGET`` with the
  attitude ignored (body rates + collective thrust, flown by PX4's rate loop
  and allocation, :mod:`sitl.rate_control`) drive the motors only when armed
  and in OFFBOARD; either stream counts for OFFBOARD entry; entry and loss as
  in :mod:`sitl.commander`.
- Mission protocol stub (count 0), ``TIMESYNC`` answers, forwarding of the
  companion's NAMED_VALUE_FLOAT / DEBUG_FLOAT_ARRAY / STATUSTEXT to the other
  links (so a ground station's tlog records the adaptive estimates).
- A scenario timeline played on the simulated clock (:mod:`sitl.core`).
- ``EXTENDED_SYS_STATE`` also goes out whenever the landed state changes,
  ahead of that instant's samples.

Clocks: :mod:`sitl.clock`. In lockstep an answer to an attitude sample is a
``SET_ACTUATOR_CONTROL_TARGET`` whose ``time_usec`` is at least the sample's
time (or 0); messages that arrive after the answer are handled after the
physics advanced, so a run does not depend on how the operating system batches
datagrams.
"""

from __future__ import annotations

import collections
import math
import select
import struct
import threading
import time

import numpy as np

from pmrac_mav.link.transport import PX4_MODE_OFFBOARD, mavlink, px4_mode_name

from .clock import LockstepClock, RealTimeClock
from .commander import OFFBOARD_MAX_GAP_S, as_int, finite
from .core import SitlOptions, VehicleCore
from .links import Link, MemoryLink, SignControl  # noqa: F401  (MemoryLink: part of this module's interface)
from .params import PARAM_SPECS, ParamProtocol  # noqa: F401  (PARAM_SPECS: part of this module's interface)
from .streams import DEFAULT_RATES_HZ, ID_TO_STREAM, Streams  # noqa: F401

M = mavlink

def instance_urls(instance: int = 0) -> tuple[str, str, str]:
    """The links of SITL instance ``instance`` (0..254), with PX4 SITL's port plan
    (``ROMFS/px4fmu_common/init.d-posix/px4-rc.mavlink``): the offboard/API link sends to
    14540 + N (14549 beyond instance 9, as PX4), the ground-station link sends to 14550 (one
    ground station sees every instance, told apart by system id 1 + N), and the vehicle
    listens on PX4's local ground-station port 18570 + N, where tools (``inject``,
    ``profile play``, a second ground station) connect with ``udpout:127.0.0.1:18570``
    without taking port 14550 from the ground station."""
    n = instance_number(instance)
    api = 14540 + n if n <= 9 else 14549
    return (f"udpout:127.0.0.1:{api}", "udpout:127.0.0.1:14550", f"udpin:127.0.0.1:{18570 + n}")


def instance_number(instance) -> int:
    """``instance`` checked: an integer 0..254 (system id 1 + N must fit); ValueError otherwise."""
    n = as_int(instance, 0, 254) if not isinstance(instance, bool) else None
    if n is None:
        raise ValueError(f"instance must be an integer 0..254, got {instance!r}")
    return n


def instance_system_id(instance: int = 0) -> int:
    """MAV_SYS_ID of instance N: 1 + N, as PX4 SITL (``init.d-posix/rcS``)."""
    return 1 + instance_number(instance)


DEFAULT_URLS = instance_urls(0)
"""Like PX4 SITL instance 0: the offboard/API port (MAVSDK, the companion), the ground-station
port, and the local port tools connect to (see :func:`instance_urls`)."""

HEARTBEAT_PERIOD_S = 1.0
RESEND_PERIOD_S = 0.5
"""Lockstep, before the first answer: how often (wall clock) the frozen t = 0 telemetry is re-sent."""

FLIGHT_SW_VERSION = (1 << 24) | (13 << 16) | (3 << 8) | 255   # reported as PX4 v1.13.3 release
CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | M.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2)


def _package_version() -> str:
    try:
        from pmrac_mav import __version__
        return str(__version__)
    except ImportError:  # pragma: no cover - the package is always importable here
        from importlib.metadata import version
        return version("pmrac-mav")


def _encode_version(text: str) -> int:
    """``major.minor.patch`` as PX4 encodes a version: major << 24 | minor << 16 | patch << 8 | 255
    (255: a release; 0 for anything that is not plain numbers)."""
    parts = text.split("+")[0].split(".")[:3]
    try:
        major, minor, patch = (int(x) for x in (parts + ["0", "0"])[:3])
    except ValueError:
        return 0
    return (major & 0xFF) << 24 | (minor & 0xFF) << 16 | (patch & 0xFF) << 8 | 255


PACKAGE_VERSION = _package_version()
PACKAGE_SW_VERSION = _encode_version(PACKAGE_VERSION)
PACKAGE_VERSION_TEXT = PACKAGE_VERSION.encode("ascii", "replace")[:8].ljust(8, b"\0")

ATT_IGNORE = M.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
RATES_IGNORE = (M.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE | M.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                | M.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)


FTP_HEADER = struct.Struct("<HBBBBBBI")
"""MAVLink FTP payload header: seq, session, opcode, size, req_opcode, burst_complete, padding, offset."""
FTP_ACK, FTP_NAK = 128, 129
FTP_TERMINATE_SESSION, FTP_RESET_SESSIONS = 1, 2
FTP_PATH_OPCODES = frozenset({3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15})
"""Opcodes that name a file or a session of one (list, open, read, create, write, remove, ...)."""
FTP_ERR_UNKNOWN_COMMAND, FTP_ERR_FILE_NOT_FOUND = 7, 10

SETPOINT_LIMIT = 1e3
"""A SET_ACTUATOR_CONTROL_TARGET control beyond this magnitude is rejected, not clipped."""

MAX_INTERVAL_US = 3600e6
"""SET_MESSAGE_INTERVAL: longest period accepted (an hour); longer is denied."""

FORWARDED = frozenset({"NAMED_VALUE_FLOAT", "NAMED_VALUE_INT", "DEBUG_FLOAT_ARRAY", "DEBUG_VECT",
                       "DEBUG", "STATUSTEXT"})
"""Messages from other components that are forwarded to the other links (PX4 MAV_x_FORWARD)."""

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
    M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: "_cmd_reboot",
}


class MavlinkVehicle:
    """A PX4 impersonation around a :class:`sitl.plant.Plant` (see module docstring).

    Construction does no I/O; :meth:`open` (or :meth:`add_link`) creates the
    links, :meth:`run` loops until :meth:`stop`, :meth:`close` releases
    everything. :meth:`poll` is one loop iteration (for tests and embedding).
    ``core`` is the face-independent vehicle, ``commander`` its mode logic.
    """

    def __init__(self, plant, *, options: SitlOptions | None = None, clock=None, events=(), log=None,
                 signing_key: bytes | None = None):
        self.opt = options or SitlOptions()
        self.stats = collections.Counter()
        self.core = VehicleCore(plant, options=self.opt, events=events, log=log, stats=self.stats)
        self.plant = plant
        self.vehicle = plant.vehicle
        self.params = self.core.params
        self.log = self.core.log
        self.clock = clock or RealTimeClock()
        self.links: list = []
        self.signing = SignControl(signing_key)   # MAVLink 2 signing of every link (off without a key)
        self.faces: list = []     # other faces on the same core (e.g. DDS): see add_face
        self.streams = Streams(plant.dt_s, self.opt.rates_hz)
        self.param_protocol = ParamProtocol(self.params, for_me=self._for_me, send_all=self._send_all,
                                            on_change=self.core.on_param_change, stats=self.stats)
        self.core.status_sinks.append(self._statustext)
        self.core.timeline_sinks.append(lambda t, new: self.param_protocol.broadcast_changes(t, bool(new)))
        self._dt = plant.dt_s
        # lockstep
        self._awaited_us: int | None = None
        self.answered = False
        self._boundary_done = False
        self._pending: collections.deque = collections.deque()
        self.answer_latency_s: collections.deque = collections.deque(maxlen=1_000_000)
        self._sample_sent_perf = 0.0
        self._t_rx = 0.0
        # bookkeeping
        self._wall_hb = -math.inf
        self._wall_resend = -math.inf
        self._stop_requested = threading.Event()
        self._sp_owner: tuple | None = None      # (link, system id, component id) of the setpoint stream
        self.rx_by_system = collections.Counter()  # messages handled per source system id

    # ------------------------------------------------------------------ state (read-only views)
    @property
    def commander(self):
        return self.core.commander

    @property
    def t_s(self) -> float:
        return self.plant.t_s

    @property
    def armed(self) -> bool:
        return self.commander.armed

    @property
    def custom_mode(self) -> int:
        return self.commander.custom_mode

    @property
    def mode_name(self) -> str:
        return px4_mode_name(self.commander.custom_mode)

    @property
    def failsafe(self) -> bool:
        return self.commander.failsafe

    @property
    def motor_cmd(self) -> np.ndarray:
        return self.core.motor_cmd

    @property
    def _thrust_cmd(self) -> np.ndarray:
        return self.core.thrust_cmd

    @property
    def _timeline_zero(self) -> float | None:
        return self.core.timeline_zero

    @property
    def _streams(self):
        return self.streams.table

    @property
    def timeline_start_s(self) -> float | None:
        """Plant time of scenario t = 0 (None until it is known); the delay not included."""
        return self.core.timeline_start

    def _set_mode(self, custom_mode: int, reason: str = "") -> None:
        self.commander.set_mode(custom_mode, reason)

    def answer_latency_ms(self) -> dict:
        """Percentiles of attitude sample sent -> matching setpoint received (wall clock, ms)."""
        if not self.answer_latency_s:
            return {}
        a = np.asarray(self.answer_latency_s) * 1e3
        return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                "max": float(a.max())}

    # ------------------------------------------------------------------ setup
    def open(self, urls=DEFAULT_URLS) -> None:
        for url in urls:
            self.add_link(Link(url, self.opt.system_id, self.opt.component_id))
        if self.opt.log_path:
            self.core.open_log(self.opt.log_path)

    def add_link(self, link) -> None:
        self.links.append(link)
        self.signing.attach(link)

    def add_face(self, face) -> None:
        """Another face on this vehicle's core, served by the same loop: ``face.fds()`` (file
        descriptors to wait on), ``face.read(wall)`` (handle what arrived: core and commander
        entry points; a lockstep answer calls :meth:`_on_answer`), ``face.emit(step, wall)``
        (at every boundary, after the MAVLink streams; True if it sent the lockstep sample),
        ``face.due_step()`` (next step it has something to send, or None), ``face.close()``."""
        self.faces.append(face)

    def close(self) -> None:
        if self.signing.active or any(self.signing.counts().values()):
            self.stats.update({f"signing_{k}": v for k, v in self.signing.counts().items()})
        self.stats.update({f"rx_from_system_{k}": v for k, v in self.rx_by_system.items()})
        for link in self.links:
            link.close()
        for face in self.faces:
            face.close()
        self.core.close()

    def stop(self) -> None:
        """Ask :meth:`run` to return (thread-safe, may be called before it starts)."""
        self._stop_requested.set()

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
            for face in self.faces:
                fds.extend(face.fds())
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
        for face in self.faces:
            face.read(wall)
        if wall - self._wall_hb >= HEARTBEAT_PERIOD_S:
            first = self._wall_hb == -math.inf
            self._wall_hb = wall
            self._send_all(self._heartbeat())
            if first:
                self._statustext(M.MAV_SEVERITY_INFO, f"pmrac-mav SITL {PACKAGE_VERSION} (as PX4 v1.13.3)")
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
                self.streams.emit_all(self.core, self.links)
        else:
            self._advance(target, stop_at_sample=lock and not self.clock.free_running, wall=wall)
        if self.core.truth_log is not None:
            self.core.truth_log.flush(wall)
        return self.clock.wait_s(wall, self.plant.t_s, self._next_boundary_step() * self._dt)

    def _next_boundary_step(self) -> int:
        s = self.plant.step_count
        nxt = self.core.next_step()
        due = self.streams.due()
        if due is not None and due < nxt:
            nxt = due
        for face in self.faces:
            due = face.due_step()
            if due is not None and due < nxt:
                nxt = due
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
            self.core.plant_step(nxt - self.plant.step_count)
            self._boundary_done = False

    def _boundary(self, wall: float) -> bool:
        """Everything due at the current instant; True if an attitude sample went out."""
        step = self.plant.step_count
        landed = self.core.boundary(lambda: self.streams.position_due(step))
        if landed is not None:  # on change, ahead of the samples of this instant
            self._send_all(M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, landed))
        sample = self.streams.emit(step, self.core, self.links)
        for face in self.faces:
            sample = face.emit(step, wall) or sample
        if sample:
            self._awaited_us = int(round(self.plant.t_s * 1e6))
            self._sample_sent_perf = time.perf_counter()
            self.answered = False
            self.clock.on_sample_sent(wall)
        return sample

    def position_due(self, step: int) -> bool:
        """True if the outer loop's sample goes out at ``step`` (see :meth:`sitl.streams.Streams.position_due`)."""
        return self.streams.position_due(step)

    def _on_answer(self, time_usec: int, wall: float, resolution_us: int = 1) -> None:
        """A setpoint stamped ``time_usec`` arrived: it answers the awaited sample (lockstep). A stamp of
        coarser resolution (SET_ATTITUDE_TARGET: ms) matches the sample's time rounded to it."""
        awaited = self._awaited_us
        if awaited is None or self.answered:
            return
        if resolution_us > 1:
            awaited = int(round(awaited / resolution_us)) * resolution_us
        if time_usec == 0 or time_usec >= awaited:
            self.answered = True
            self.clock.on_answer(wall, self.plant.t_s)
            if time_usec == awaited:  # sample out -> its answer in, as the autopilot sees it
                self.answer_latency_s.append(self._t_rx - self._sample_sent_perf)

    # ------------------------------------------------------------------ messages out
    def _send_all(self, msg) -> None:
        for link in self.links:
            link.send(msg)

    def _statustext(self, severity: int, text: str) -> None:
        self._send_all(M.MAVLink_statustext_message(severity, text[:50].encode("ascii", "replace")))

    def _heartbeat(self):
        c = self.commander
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if c.armed else 0)
        if self.plant.crashed:
            status = M.MAV_STATE_EMERGENCY
        elif c.failsafe:
            status = M.MAV_STATE_CRITICAL
        else:
            status = M.MAV_STATE_ACTIVE if c.armed else M.MAV_STATE_STANDBY
        return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, c.custom_mode,
                                           status, 3)

    def _autopilot_version(self):
        """PX4's version as this SITL impersonates it (flight_sw_version), this package's version
        as the middleware (``middleware_sw_version`` encoded like PX4's, the version text in
        ``middleware_custom_version``)."""
        return M.MAVLink_autopilot_version_message(
            CAPABILITIES, FLIGHT_SW_VERSION, PACKAGE_SW_VERSION, 0, 0, [0] * 8, list(PACKAGE_VERSION_TEXT),
            [0] * 8, 0, 0, 0x504D524143 + self.opt.system_id)

    # ------------------------------------------------------------------ messages in
    def _handle(self, msg, link, wall: float) -> None:
        kind = msg.get_type()
        if msg.get_srcSystem() == self.opt.system_id and msg.get_srcComponent() == self.opt.component_id:
            self.stats["rx_own_id_dropped"] += 1  # our own frames coming back (a loop or a replay)
            return
        self.stats["rx_" + kind] += 1
        self.rx_by_system[msg.get_srcSystem()] += 1
        handler = getattr(self, "_on_" + kind.lower(), None)
        if handler is not None:
            try:
                handler(msg, link, wall)
            except (ValueError, TypeError, OverflowError, ArithmeticError, IndexError, KeyError) as exc:
                # a field no handler check foresaw: drop the message, count it, never end the loop
                self.stats["rx_rejected_malformed"] += 1
                if self.stats["rx_rejected_malformed"] <= 3:
                    self.log(f"dropped a malformed {kind} ({type(exc).__name__}: {exc})")
        elif kind in FORWARDED and msg.get_srcSystem() == self.opt.system_id:
            raw = msg.get_msgbuf()
            for other in self.links:
                if other is not link:
                    other.write(raw)

    def _for_me(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.opt.system_id) and tc in (0, self.opt.component_id)

    def _on_heartbeat(self, msg, link, wall) -> None:
        pass

    def _on_set_actuator_control_target(self, msg, link, wall) -> None:
        if not self._for_me(msg):
            self.stats["sp_foreign"] += 1
            return
        controls = msg.controls[0:4]
        if any(math.isinf(c) or abs(c) > SETPOINT_LIMIT for c in controls if c == c):
            self.stats["sp_rejected"] += 1  # NaN means "stopped"; an infinite or absurd value means nothing
            return
        t = self.plant.t_s
        if not self._setpoint_source_ok(msg, link, t):
            return
        self._on_answer(msg.time_usec, wall)
        if msg.group_mlx != self.opt.actuator_group:
            self.core.note_setpoint(t)
            self.stats["sp_wrong_group"] += 1
            return
        self.core.apply_motor_command(t, controls)

    def _on_set_attitude_target(self, msg, link, wall) -> None:
        """Body rates + collective thrust with the attitude ignored (type_mask ATTITUDE_IGNORE), as PX4
        flies them in OFFBOARD (:mod:`sitl.rate_control`); other uses of the message are not simulated."""
        if not self._for_me(msg):
            self.stats["sp_foreign"] += 1
            return
        mask = msg.type_mask
        rates = (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
        if not mask & ATT_IGNORE or mask & RATES_IGNORE:
            self.stats["sp_attitude_unsupported"] += 1
            return
        if not all(math.isfinite(v) for v in rates) or not math.isfinite(msg.thrust):
            self.stats["sp_rejected"] += 1
            return
        t = self.plant.t_s
        if not self._setpoint_source_ok(msg, link, t):
            return
        self._on_answer(msg.time_boot_ms * 1000, wall, resolution_us=1000)
        self.core.apply_rates_command(t, rates, msg.thrust)

    def _setpoint_source_ok(self, msg, link, t: float) -> bool:
        """Offboard setpoints are taken from one source (link, system id, component id) at a time:
        the one streaming. Another source is ignored (counted) while the vehicle flies OFFBOARD on
        the current one or its stream is alive; it can take over once the stream has stopped
        outside OFFBOARD. (PX4 takes setpoints from any sender; a second sender, or a forger on
        another link, would fight the companion for the motors.)"""
        src = (id(link), msg.get_srcSystem(), msg.get_srcComponent())
        owner = self._sp_owner
        if owner == src:
            return True
        c = self.commander
        if owner is not None and ((c.armed and c.custom_mode == PX4_MODE_OFFBOARD)
                                  or (c.last_sp_t is not None and t - c.last_sp_t <= OFFBOARD_MAX_GAP_S)):
            self.stats["sp_other_source"] += 1
            return False
        self._sp_owner = src
        return True

    def _on_param_request_list(self, msg, link, wall) -> None:
        self.param_protocol.on_request_list(msg, link)

    def _on_param_request_read(self, msg, link, wall) -> None:
        self.param_protocol.on_request_read(msg, link)

    def _on_param_set(self, msg, link, wall) -> None:
        self.param_protocol.on_set(msg, link)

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

    def _on_setup_signing(self, msg, link, wall) -> None:
        if not self._for_me(msg):
            return
        self.stats["setup_signing"] += 1
        self.core.status(M.MAV_SEVERITY_NOTICE, self.signing.setup(msg.secret_key, msg.initial_timestamp))

    def _on_file_transfer_protocol(self, msg, link, wall) -> None:
        """MAVLink FTP: there is no file system; answer at once so clients fall back (MAVProxy's
        parameter download, QGroundControl's component metadata) instead of waiting for a timeout."""
        if not self._for_me(msg) or len(msg.payload) < FTP_HEADER.size:
            return
        seq, session, opcode, _size, _req, _burst, _pad, _offset = FTP_HEADER.unpack_from(bytes(msg.payload))
        if opcode in (FTP_ACK, FTP_NAK):
            return  # a reply, not a request
        self.stats["ftp_requests"] += 1
        if opcode in (FTP_TERMINATE_SESSION, FTP_RESET_SESSIONS):
            reply, data = FTP_ACK, b""
        else:
            reply = FTP_NAK
            data = bytes([FTP_ERR_FILE_NOT_FOUND if opcode in FTP_PATH_OPCODES else FTP_ERR_UNKNOWN_COMMAND])
        payload = FTP_HEADER.pack((seq + 1) & 0xFFFF, session, reply, len(data), opcode, 0, 0, 0) + data
        link.send(M.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                                           list(payload.ljust(251, b"\0"))))

    def _on_timesync(self, msg, link, wall) -> None:
        if msg.tc1 == 0:
            link.send(M.MAVLink_timesync_message(int(self.plant.t_s * 1e9), msg.ts1))

    # ------------------------------------------------------------------ commands
    def _on_command_long(self, msg, link, wall) -> None:
        self._command(msg, link, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                               msg.param5, msg.param6, msg.param7), wall)

    def _on_command_int(self, msg, link, wall) -> None:
        # x, y: latitude and longitude in degE7 -> degrees, as COMMAND_LONG carries them
        self._command(msg, link, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                               msg.x * 1e-7, msg.y * 1e-7, msg.z), wall)

    def _command(self, msg, link, cmd: int, p, wall: float) -> None:
        if not self._for_me(msg):
            return
        self.stats[f"cmd_{cmd}"] += 1
        name = _COMMANDS.get(cmd)
        if name is None:
            result, after = M.MAV_RESULT_UNSUPPORTED, []
        elif any(math.isinf(v) for v in p):
            result, after = M.MAV_RESULT_DENIED, []  # no command gives an infinite parameter a meaning
        else:
            result, after = getattr(self, name)(p)
        if result != M.MAV_RESULT_ACCEPTED:
            self.stats["cmd_not_accepted"] += 1
        link.send(M.MAVLink_command_ack_message(cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        for out in after:
            if callable(out):
                out(wall)   # an action that follows the ACK (reboot)
            else:
                link.send(out)

    # each returns (MAV_RESULT, messages to send after the ACK); fields are finite or NaN here
    def _cmd_request_message(self, p):
        msg_id = as_int(p[0], 0, 0xFFFFFF)
        if msg_id is None:
            return M.MAV_RESULT_DENIED, []
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return M.MAV_RESULT_ACCEPTED, [self._autopilot_version()]
        name = ID_TO_STREAM.get(msg_id)
        if name is None:
            return M.MAV_RESULT_UNSUPPORTED, []
        return M.MAV_RESULT_ACCEPTED, [self.streams.builder.message(name, self.core)]

    def _cmd_capabilities(self, p):
        return M.MAV_RESULT_ACCEPTED, [self._autopilot_version()]

    def _cmd_set_message_interval(self, p):
        msg_id = as_int(p[0], 0, 0xFFFFFF)
        if msg_id is None or not finite(p[1]) or p[1] > MAX_INTERVAL_US:
            return M.MAV_RESULT_DENIED, []
        name = ID_TO_STREAM.get(msg_id)
        if name is None:
            return M.MAV_RESULT_UNSUPPORTED, []
        if p[1] < 0 and self.clock.lockstep and name == "ATTITUDE_QUATERNION":
            return M.MAV_RESULT_DENIED, []  # lockstep needs its sample stream
        self.streams.set_interval(name, p[1], self.plant.step_count)
        return M.MAV_RESULT_ACCEPTED, []

    def _cmd_get_message_interval(self, p):
        msg_id = as_int(p[0], 0, 0xFFFFFF)
        if msg_id is None:
            return M.MAV_RESULT_DENIED, []
        name = ID_TO_STREAM.get(msg_id)
        if name is None:
            return M.MAV_RESULT_UNSUPPORTED, []
        return M.MAV_RESULT_ACCEPTED, [M.MAVLink_message_interval_message(msg_id, self.streams.interval_us(name))]

    def _cmd_arm_disarm(self, p):
        if not _reserved(p, 2, 3, 4, 5, 6):
            return M.MAV_RESULT_DENIED, []
        return self.commander.arm_disarm(p[0], p[1]), []

    def _cmd_do_set_mode(self, p):
        if not _reserved(p, 3, 4, 5, 6):
            return M.MAV_RESULT_DENIED, []
        return self.commander.set_mode_command(p[0], p[1], p[2]), []

    def _cmd_land(self, p):
        if not (_reserved(p, 0, 1, 2) and _position_ok(p)):
            return M.MAV_RESULT_DENIED, []
        return self.commander.land(), []

    def _cmd_takeoff(self, p):
        if not (_reserved(p, 1, 2) and _optional_in(p[0], -90.0, 90.0) and _position_ok(p)):
            return M.MAV_RESULT_DENIED, []
        return self.commander.takeoff(), []

    def _cmd_terminate(self, p):
        value = as_int(p[0], 0, 1)
        if value is None or not _reserved(p, 1, 2, 3, 4, 5, 6):
            return M.MAV_RESULT_DENIED, []
        return self.commander.terminate(value), []

    def _cmd_reboot(self, p):
        action = as_int(p[0], 0, 3)
        if action is None or not _reserved(p, 1, 2, 3, 4, 5, 6):
            return M.MAV_RESULT_DENIED, []
        if action == 0:
            return M.MAV_RESULT_ACCEPTED, []
        if action != 1:
            return M.MAV_RESULT_UNSUPPORTED, []   # shutdown, bootloader: nothing to do in a simulator
        if self.commander.armed:
            self.core.status(M.MAV_SEVERITY_WARNING, "reboot denied: armed")
            return M.MAV_RESULT_DENIED, []
        if self.clock.lockstep:
            self.core.status(M.MAV_SEVERITY_WARNING, "reboot denied: not in lockstep (restart the SITL)")
            return M.MAV_RESULT_DENIED, []
        return M.MAV_RESULT_ACCEPTED, [self._reboot]

    def _reboot(self, wall: float) -> None:
        """Back to boot (:meth:`sitl.core.VehicleCore.reboot`), the streams and the clock from t = 0."""
        self.core.reboot()
        for st in self.streams.ordered:
            st.next_step = 0
        self.streams._next = None
        self.clock.start(wall, 0.0)
        self._awaited_us = None
        self.answered = False
        self._boundary_done = False
        self.core.status(M.MAV_SEVERITY_NOTICE, "rebooted")

    def _cmd_inject_failure(self, p):
        return self.core.inject_failure_command(p[0], p[1], p[2]), []


def _reserved(p, *indices) -> bool:
    """Reserved command parameters are 0 or NaN (anything else: a malformed command)."""
    return all(p[i] == 0.0 or p[i] != p[i] for i in indices)


def _optional_in(v, lo: float, hi: float) -> bool:
    """NaN ("use the default") or a value in [lo, hi]."""
    return v != v or lo <= v <= hi


def _position_ok(p) -> bool:
    """Yaw (param 4, deg), latitude, longitude (5, 6, deg) and altitude (7, m) of a NAV command:
    NaN (current) or in range."""
    return (_optional_in(p[3], -360.0, 360.0) and _optional_in(p[4], -90.0, 90.0)
            and _optional_in(p[5], -180.0, 180.0) and _optional_in(p[6], -1000.0, 100000.0))


# --------------------------------------------------------------------------- factory
def build_sitl(*, scenario=None, vehicle=None, seed: int | None = None, lockstep: bool = False,
               lockstep_timeout_s: float | None = None, options: SitlOptions | None = None,
               sensors=None, log=None, signing_key: bytes | None = None) -> MavlinkVehicle:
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
    return MavlinkVehicle(plant, options=opt, clock=clock, events=events, log=log, signing_key=signing_key)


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
