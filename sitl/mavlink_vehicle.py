"""The SITL vehicle: the simulated plant behind a PX4-like MAVLink endpoint (INTERFACES §2).

MAVSDK, MAVProxy and the companion connect to it unchanged. The vehicle is a
composition of parts a reader can name:

- :mod:`sitl.core` — plant, parameters, scenario timeline, motors (the part
  a DDS face shares), with :mod:`sitl.commander` (modes, arming, offboard entry
  and loss failsafe, built-in hold/land/take-off) and :mod:`sitl.truth_log`;
- :mod:`sitl.params` — the parameter table and the MAVLink parameter protocol;
- :mod:`sitl.streams` — the telemetry table, its one builder and the scheduler;
- :mod:`sitl.links` — the MAVLink connections and their signing;
- :mod:`sitl.mavlink_services` — command translation, MAVLink FTP answers, version;
- this module — the MAVLink face (message handlers, HEARTBEAT, forwarding,
  the offboard setpoint source) and the one loop that advances time per the clock;
  other faces (:mod:`sitl.dds_face`) join that loop with :meth:`MavlinkVehicle.add_face`
  (a vehicle may run a face and no MAVLink link, or a face beside the tool port).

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
  ``SETUP_SIGNING`` handled as PX4 does. Frames carrying the vehicle's own ids
  are dropped. MAVLink FTP is answered at once (NAK: no file system).
- Parameter protocol (:mod:`sitl.params`), telemetry streams on the simulated
  clock (:mod:`sitl.streams`), rates settable with ``SET_MESSAGE_INTERVAL``.
- Offboard: ``SET_ACTUATOR_CONTROL_TARGET`` (``controls[0..3]`` = motors
  1..4, normalised 0..1, NaN = stopped) or ``SET_ATTITUDE_TARGET`` with the
  attitude ignored (body rates + collective thrust, flown by PX4's rate loop
  and allocation, :mod:`sitl.rate_control`) drive the motors only when armed
  and in OFFBOARD; either stream counts for OFFBOARD entry; entry and loss as
  in :mod:`sitl.commander`. Setpoints come from one source at a time (unlike
  PX4, which takes them from anyone).
- Mission protocol stub (count 0), ``TIMESYNC`` answers, forwarding of the
  companion's NAMED_VALUE_FLOAT / DEBUG_FLOAT_ARRAY / STATUSTEXT to the other
  links (so a ground station's tlog records the adaptive estimates).
- A scenario timeline played on the simulated clock (:mod:`sitl.core`).
- ``EXTENDED_SYS_STATE`` also goes out whenever the landed state changes,
  ahead of that instant's samples.

Clocks: :mod:`sitl.clock`. In lockstep an answer to an attitude sample is a
``SET_ACTUATOR_CONTROL_TARGET`` whose ``time_usec`` is at least the sample's
time (or 0), or a ``SET_ATTITUDE_TARGET`` whose ``time_boot_ms`` is at least
the sample's (ms); messages that arrive after the answer are handled after the
physics advanced, so a run does not depend on how the operating system batches
datagrams.
"""

from __future__ import annotations

import collections
import math
import select
import threading
import time

import numpy as np

from pmrac_mav.link.transport import PX4_MODE_OFFBOARD, mavlink, px4_mode_name

from .clock import LockstepClock, RealTimeClock
from .commander import OFFBOARD_MAX_GAP_S, as_int
from .core import SitlOptions, VehicleCore
from .mavlink_services import (  # noqa: F401  (CAPABILITIES, PACKAGE_VERSION: part of this module's interface)
    CAPABILITIES, PACKAGE_VERSION, MavlinkCommands, ftp_reply,
)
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

ATT_IGNORE = M.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
RATES_IGNORE = (M.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE | M.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                | M.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)


SETPOINT_LIMIT = 1e3
"""A SET_ACTUATOR_CONTROL_TARGET control beyond this magnitude is rejected, not clipped."""

FORWARDED = frozenset({"NAMED_VALUE_FLOAT", "NAMED_VALUE_INT", "DEBUG_FLOAT_ARRAY", "DEBUG_VECT",
                       "DEBUG", "STATUSTEXT"})
"""Messages from other components that are forwarded to the other links (PX4 MAV_x_FORWARD)."""

def _view(get, doc: str) -> property:
    """A read-only property of the vehicle that reads one of its parts."""
    return property(get, doc=doc)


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
        self._position_face = None
        self.streams = Streams(plant.dt_s, self.opt.rates_hz)
        self.commands = MavlinkCommands(self)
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

    t_s = _view(lambda self: self.plant.t_s, "plant time (s)")
    armed = _view(lambda self: self.commander.armed, "armed (commander)")
    custom_mode = _view(lambda self: self.commander.custom_mode, "PX4 custom mode (commander)")
    mode_name = _view(lambda self: px4_mode_name(self.commander.custom_mode), "PX4 mode name")
    failsafe = _view(lambda self: self.commander.failsafe, "in failsafe (commander)")
    motor_cmd = _view(lambda self: self.core.motor_cmd, "normalised motor commands (the core's array)")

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
        """Open the MAVLink links ``urls`` (may be empty when a face carries the companion) and every face."""
        for url in urls:
            self.add_link(Link(url, self.opt.system_id, self.opt.component_id))
        for face in self.faces:
            face.open()
        if self.opt.log_path:
            self.core.open_log(self.opt.log_path)

    def add_link(self, link) -> None:
        self.links.append(link)
        self.signing.attach(link)

    def add_face(self, face) -> None:
        """Another face on this vehicle's core, served by the same loop (:class:`sitl.dds_face.DdsFace`):
        ``face.open()`` (from :meth:`open`), ``face.fds()`` (file descriptors to wait on),
        ``face.read(wall)`` (what arrived, as ``(item, t_rx)``; queued with the MAVLink messages and
        handled in arrival order by ``face.handle(item, face, wall)``, which calls the core and
        commander entry points and, for a lockstep answer, :meth:`_on_answer`), ``face.emit(step,
        wall)`` (at every boundary, after the MAVLink streams; True if it sent the lockstep sample),
        ``face.due_step()`` (next step it has something to send, or None), ``face.resend()``
        (lockstep, before the first answer), ``face.reset()`` (reboot), ``face.close()``; optional
        ``face.position_due(step)`` (the outer loop's sample goes out at ``step``: the timeline starts
        there) replaces the MAVLink streams' rule."""
        self.faces.append(face)
        if self._position_face is None and hasattr(face, "position_due"):
            self._position_face = face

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
                self._pending.append((self._handle, msg, link, t_rx))
        for face in self.faces:
            for item, t_item in face.read(wall):
                self._pending.append((face.handle, item, face, t_item))
        if wall - self._wall_hb >= HEARTBEAT_PERIOD_S:
            first = self._wall_hb == -math.inf
            self._wall_hb = wall
            self._send_all(self._heartbeat())
            if first:
                self._statustext(M.MAV_SEVERITY_INFO, f"pmrac-mav SITL {PACKAGE_VERSION} (as PX4 v1.13.3)")
        lock = self.clock.lockstep
        while self._pending:
            handler, msg, src, self._t_rx = self._pending.popleft()
            handler(msg, src, wall)
            if lock and self.answered:
                self._advance(math.inf, stop_at_sample=True, wall=wall)
        target = self.clock.may_step(wall, self.plant.t_s, self.answered)
        if target is None:
            if not self._boundary_done:
                self._advance(self.plant.t_s, stop_at_sample=True, wall=wall)
            elif lock and not self.clock.engaged and wall - self._wall_resend >= RESEND_PERIOD_S:
                self._wall_resend = wall
                self.streams.emit_all(self.core, self.links)
                for face in self.faces:
                    face.resend()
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
        pos = self._position_face
        landed = self.core.boundary(lambda: pos.position_due(step) if pos is not None else self.streams.position_due(step))
        if landed is not None:  # on change, ahead of the samples of this instant
            self._send_all(M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, landed))
        sample = self.streams.emit(step, self.core, [ln for ln in self.links if getattr(ln, "has_peer", True)])
        for face in self.faces:
            sample = face.emit(step, wall) or sample
        if sample:
            self._awaited_us = int(round(self.plant.t_s * 1e6))
            self._sample_sent_perf = time.perf_counter()
            self.answered = False
            self.clock.on_sample_sent(wall)
        return sample

    def position_due(self, step: int) -> bool:
        """True if the outer loop's sample goes out at ``step`` (see :meth:`sitl.streams.Streams.position_due`,
        or the face's rule when a face carries the companion)."""
        pos = self._position_face
        return pos.position_due(step) if pos is not None else self.streams.position_due(step)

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
        if self._for_me(msg):
            reply = ftp_reply(msg)
            if reply is not None:
                self.stats["ftp_requests"] += 1
                link.send(reply)

    def _on_timesync(self, msg, link, wall) -> None:
        if msg.tc1 == 0:
            link.send(M.MAVLink_timesync_message(int(self.plant.t_s * 1e9), msg.ts1))

    # ------------------------------------------------------------------ commands
    def _on_command_long(self, msg, link, wall) -> None:
        self.commands.handle(msg, link, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                                      msg.param5, msg.param6, msg.param7), wall)

    def _on_command_int(self, msg, link, wall) -> None:
        # x, y: latitude and longitude in degE7 -> degrees, as COMMAND_LONG carries them
        self.commands.handle(msg, link, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                                      msg.x * 1e-7, msg.y * 1e-7, msg.z), wall)

    def _reboot(self, wall: float) -> None:
        """Back to boot (:meth:`sitl.core.VehicleCore.reboot`), the streams and the clock from t = 0."""
        self.core.reboot()
        for st in self.streams.ordered:
            st.next_step = 0
        self.streams._next = None
        for face in self.faces:
            face.reset()
        self.clock.start(wall, 0.0)
        self._awaited_us = None
        self.answered = False
        self._boundary_done = False
        self.core.status(M.MAV_SEVERITY_NOTICE, "rebooted")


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

    Leaving the block stops the loop, joins the thread and closes the links. An exception that
    ended the loop is kept in ``error`` and raised when the block is left (unless the block
    itself raised), so a test cannot pass on a vehicle that died in its thread.
    """

    def __init__(self, vehicle: MavlinkVehicle, *, join_timeout_s: float = 30.0):
        self.vehicle = vehicle
        self.join_timeout_s = join_timeout_s
        self.thread = threading.Thread(target=self._run, name="sitl", daemon=True)
        self.error: BaseException | None = None

    def _run(self) -> None:
        try:
            self.vehicle.run()
        except BaseException as exc:  # noqa: BLE001 - handed to the owner of the thread
            self.error = exc

    def __enter__(self) -> MavlinkVehicle:
        self.thread.start()
        return self.vehicle

    def __exit__(self, exc_type, *exc) -> None:
        self.vehicle.stop()
        self.thread.join(self.join_timeout_s)
        self.vehicle.close()
        if self.error is not None and exc_type is None:
            raise RuntimeError(f"the SITL loop ended with {type(self.error).__name__}: {self.error}") from self.error
