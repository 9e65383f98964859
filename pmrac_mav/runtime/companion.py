"""The companion-computer flight controller process (INTERFACES §1).

Two layers, so the MAVLink logic is testable without sockets or sleeping:

- :class:`CompanionCore` is synchronous and does no I/O: ``handle(msg, wall_s)``
  for every received message and ``tick(wall_s)`` every few milliseconds; what
  it wants sent accumulates in ``outbox``. It is the "module around the
  control law" of STYLE §1: it converts MAVLink messages to plain typed state,
  checks them (sender, finiteness, ranges, staleness), drives the PX4
  handshake and calls the :class:`pmrac_mav.controller.Controller`.
- :class:`Companion` is the asyncio shell around it: one receive loop, a
  1 Hz heartbeat task, a ticker task, signal handling, logs, clean shutdown.

Loops and time. The inner loop (attitude, rates, allocation) runs on every
``ATTITUDE_QUATERNION``; the outer (position) loop once per
``LOCAL_POSITION_NED``, at the next attitude sample (the same instant: the
SITL sends position before attitude) and with that sample's attitude, so a
control tick is the in-process simulator's (landed flag, outer, inner). The
controller's ``dt`` comes from the messages' ``time_boot_ms``, never from
arrival times, and each motor setpoint carries the time of the attitude
sample it answers (``time_usec``), which is what a lockstep simulator waits
for. Everything that changes the flight (handshake
steps, reference time, estimate publishing, position staleness) is decided
on message time inside ``handle``, in message order, so a lockstep run is
reproducible; wall time is used only for the connection timeout, command
retries and the "no telemetry at all" check.

Handshake, as PX4 expects: wait for the autopilot's heartbeat; request the
stream rates (``SET_MESSAGE_INTERVAL``, acked); answer every attitude sample
with a motor setpoint (motors idle) for ``stream_before_offboard_s``; then
``DO_SET_MODE`` OFFBOARD and ``COMPONENT_ARM_DISARM`` (each acked, retried,
with a typed error on refusal or timeout). Without ``--offboard``/``--arm``
it waits for an operator to do the same from a ground station. Flying
starts when the vehicle is armed in OFFBOARD: the reference is a
minimum-jerk climb from where the vehicle is to the start of the reference
trajectory (hover point), then the trajectory, with its time zero at the
first position sample after that (the first instant the companion can
answer armed; the SITL starts a scenario timeline there too, so reference,
events and the in-process simulator share one clock). ``flight_duration_s``
ends the run at that reference time.

Safety at the edge:

- telemetry from any other system or component is ignored (counted);
- non-finite or out-of-range samples are rejected (counted); the previous
  motor command is repeated for a rejected attitude sample;
- stale attitude (wall clock) or stale position (message time, or wall
  clock) while flying: adaptation frozen, motor setpoints stop, the autopilot
  is asked to HOLD; latched until the process ends (exit status 2);
- the autopilot leaving OFFBOARD (or disarming) is noticed from its
  heartbeat and logged; the controller then holds the current position with
  adaptation frozen and keeps streaming, so OFFBOARD can be re-engaged.
"""

from __future__ import annotations

import asyncio
import math
import signal
import sys
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config.schema import build, load_toml, param
from ..config.scenario import HoverReference, InitialConfig
from ..model.trajectory import Trajectory
from ..core.mathk import quat_to_euler
from ..link.transport import (
    AUTOPILOT_COMPONENT_ID, DO_SET_MODE_BASE, PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD, PX4_MODE_OFFBOARD, Transport, TransportClosed, is_armed, mavlink as M,
    px4_mode_name,
)

# --------------------------------------------------------------------------- defaults
DEFAULT_INNER_HZ = 250.0
DEFAULT_OUTER_HZ = 50.0
DEFAULT_ESTIMATES_HZ = 5.0
DEFAULT_STATE_HZ = 10.0
DEFAULT_CONNECT_TIMEOUT_S = 30.0
DEFAULT_COMMAND_TIMEOUT_S = 1.0
DEFAULT_COMMAND_RETRIES = 5
DEFAULT_STREAM_BEFORE_OFFBOARD_S = 1.0
DEFAULT_ATTITUDE_TIMEOUT_S = 0.5
DEFAULT_POSITION_TIMEOUT_S = 0.5
DEFAULT_TAKEOFF_S = 4.0
DEFAULT_HOVER_ALT_M = 2.0
TICK_S = 0.02
HEARTBEAT_PERIOD_S = 1.0


# --------------------------------------------------------------------------- errors
class CompanionError(RuntimeError):
    """Base class of the runtime's typed errors (one line, for the CLI)."""


class ConnectionTimeout(CompanionError):
    """No autopilot heartbeat within the connection timeout."""


class CommandFailed(CompanionError):
    """The autopilot refused a command (``COMMAND_ACK`` result not ACCEPTED)."""

    def __init__(self, name: str, command: int, result: int):
        self.name, self.command, self.result = name, command, result
        res = _RESULT_NAMES.get(result, str(result))
        super().__init__(f"autopilot refused {name} (MAV_CMD {command}): {res}")


class CommandTimeout(CompanionError):
    """No ``COMMAND_ACK`` after all retries."""

    def __init__(self, name: str, command: int, tries: int, timeout_s: float):
        self.name, self.command = name, command
        super().__init__(f"no COMMAND_ACK for {name} (MAV_CMD {command}) after {tries} tries "
                         f"of {timeout_s:g} s")


_RESULT_NAMES = {v: k for k, v in vars(M).items() if k.startswith("MAV_RESULT_") and isinstance(v, int)}


# --------------------------------------------------------------------------- configuration
@dataclass(frozen=True, kw_only=True)
class RuntimeConfig:
    """Settings of the companion process (TOML table ``[runtime]`` of ``--config``, or CLI flags)."""

    system_id: int = param(1, lo=1, hi=255, doc="our MAVLink system id (the vehicle's)")
    component_id: int = param(191, lo=1, hi=255, doc="our component id (MAV_COMP_ID_ONBOARD_COMPUTER)")
    target_system: int = param(0, lo=0, hi=255, doc="autopilot system id; 0 = the first one heard")
    inner_hz: float = param(DEFAULT_INNER_HZ, unit="Hz", lo=10.0, hi=2000.0,
                            doc="ATTITUDE_QUATERNION rate requested (inner loop)")
    outer_hz: float = param(DEFAULT_OUTER_HZ, unit="Hz", lo=1.0, hi=1000.0,
                            doc="LOCAL_POSITION_NED rate requested (outer loop)")
    estimates_hz: float = param(DEFAULT_ESTIMATES_HZ, unit="Hz", lo=0.0, hi=100.0,
                                doc="NAMED_VALUE_FLOAT estimates rate (message time; 0 = off)")
    actuator_group: int = param(0, lo=0, hi=3, doc="SET_ACTUATOR_CONTROL_TARGET group_mlx")
    actuator_range: str = param("unit", choices=("unit", "symmetric"),
                                doc="unit: controls 0..1; symmetric: -1..1 (2c - 1)")
    connect_timeout_s: float = param(DEFAULT_CONNECT_TIMEOUT_S, unit="s", lo=0.1, hi=3600.0,
                                     doc="wait this long for the autopilot heartbeat")
    command_timeout_s: float = param(DEFAULT_COMMAND_TIMEOUT_S, unit="s", lo=0.05, hi=60.0,
                                     doc="wait for each COMMAND_ACK")
    command_retries: int = param(DEFAULT_COMMAND_RETRIES, lo=1, hi=100, doc="tries per command")
    stream_before_offboard_s: float = param(DEFAULT_STREAM_BEFORE_OFFBOARD_S, unit="s", lo=0.0, hi=60.0,
                                            doc="stream setpoints this long (message time) before OFFBOARD")
    attitude_timeout_s: float = param(DEFAULT_ATTITUDE_TIMEOUT_S, unit="s", lo=0.01, hi=3600.0,
                                      doc="no attitude sample for this long (wall clock) = stale")
    position_timeout_s: float = param(DEFAULT_POSITION_TIMEOUT_S, unit="s", lo=0.01, hi=3600.0,
                                      doc="position older than this (message time, or wall clock) = stale")
    lockstep: bool = param(False, doc="the autopilot is a lockstep simulator: judge staleness on "
                                      "message time only (wall-clock limits become 30x longer)")
    arm: bool = param(False, doc="arm the vehicle after entering OFFBOARD")
    offboard: bool = param(False, doc="switch the autopilot to OFFBOARD after streaming")
    duration_s: float = param(0.0, unit="s", lo=0.0, hi=1e6,
                              doc="stop after this much autopilot time from the first sample (0 = run until stopped)")
    flight_duration_s: float = param(0.0, unit="s", lo=0.0, hi=1e6,
                                     doc="stop after this much reference time from the start of the flight "
                                         "(scenario time; 0 = no limit)")
    on_exit: str = param("land", choices=("land", "hold", "none"), doc="what to ask the autopilot on exit")
    takeoff_s: float = param(DEFAULT_TAKEOFF_S, unit="s", lo=0.5, hi=120.0,
                             doc="minimum-jerk climb from the current position to the reference start")
    hover_alt_m: float = param(DEFAULT_HOVER_ALT_M, unit="m", lo=0.2, hi=500.0,
                               doc="default reference: hover this high above the take-off point")
    max_rate_rad_s: float = param(35.0, unit="rad/s", lo=1.0, hi=1000.0, doc="body rates above this are rejected")
    max_pos_m: float = param(10000.0, unit="m", lo=1.0, hi=1e7, doc="positions beyond this are rejected")
    max_vel_m_s: float = param(100.0, unit="m/s", lo=1.0, hi=1e4, doc="velocities beyond this are rejected")


def runtime_config_from_toml(path: str | Path | None, **overrides) -> RuntimeConfig:
    """``[runtime]`` table of a TOML file (other tables ignored), then keyword overrides."""
    data = {}
    if path is not None:
        data = dict(load_toml(path).get("runtime", {}))
    data.update({k: v for k, v in overrides.items() if v is not None})
    return build(RuntimeConfig, data, file=path)


# --------------------------------------------------------------------------- small state
@dataclass
class _Pending:
    name: str
    msg: object
    tries: int
    sent_wall: float
    on_ok: object = None


@dataclass
class RunResult:
    """How a run ended."""

    reason: str
    flew: bool = False
    safety_hold: bool = False
    counters: Counter = field(default_factory=Counter)
    latency_s: list = field(default_factory=list)
    sim_span_s: float = 0.0     # autopilot time from the first to the last attitude sample
    wall_span_s: float = 0.0    # wall time over the same samples
    flight_sim_s: float = 0.0   # autopilot time from reference time zero to the last attitude sample
    flight_wall_s: float = 0.0  # wall time over the same samples
    t0_s: float | None = None   # autopilot time of reference time zero (None if it never flew)
    estimates: dict | None = None  # the controller's adaptive estimates at the end (Estimates.as_dict)

    @property
    def realtime_factor(self) -> float | None:
        return self.sim_span_s / self.wall_span_s if self.wall_span_s > 0 else None

    @property
    def flight_realtime_factor(self) -> float | None:
        return self.flight_sim_s / self.flight_wall_s if self.flight_wall_s > 0 else None

    @property
    def exit_status(self) -> int:
        return 3 if self.safety_hold else 0  # the CLI exit status (2 is "bad input")

    def latency_percentiles_ms(self) -> dict:
        if not self.latency_s:
            return {}
        a = np.asarray(self.latency_s) * 1e3
        return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
                "p99": float(np.percentile(a, 99)), "max": float(a.max())}


class CompanionLog:
    """Controller log: CSV with the in-process simulator's columns (so ``plot`` reads it) plus
    companion columns; one row per outer-loop step, on message time, flushed twice a second.

    ``pos_*``/``vel_*``/attitude are the autopilot's estimates (the companion has no truth);
    ``thrust_act_*``, ``lambda_true_*`` and ``wind_*`` are NaN.
    """

    EXTRA = ("cmd_1", "cmd_2", "cmd_3", "cmd_4", "armed", "offboard", "flying", "safety_hold",
             "rejected", "q_w", "q_x", "q_y", "q_z", "omega_x", "omega_y", "omega_z")

    def __init__(self, path: str | Path, meta: dict):
        from ..sim.log import COLUMN_NAMES

        self.columns = tuple(COLUMN_NAMES) + self.EXTRA
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = self.path.open("w")
        for k, v in meta.items():
            self._fh.write(f"# {k}: {v}\n")
        self._fh.write(",".join(self.columns) + "\n")
        self._fh.flush()
        self._last_flush = time.monotonic()
        self.rows = 0

    def write(self, values: dict) -> None:
        if self._fh is None:
            return
        get = values.get
        nan = math.nan
        self._fh.write(",".join(["%.7g" % get(c, nan) for c in self.columns]) + "\n")  # bools: 1 / 0
        self.rows += 1
        now = time.monotonic()
        if now - self._last_flush > 0.5:
            self._fh.flush()
            self._last_flush = now

    def close(self) -> None:
        if self._fh is not None:
            self._fh.flush()
            self._fh.close()
            self._fh = None


def _euler(q) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad of q = [w, x, y, z] (the project's one conversion)."""
    return quat_to_euler(float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def _finite(*vals) -> bool:
    return all(math.isfinite(v) for v in vals)


# --------------------------------------------------------------------------- the core
class CompanionCore:
    """Synchronous, I/O-free companion logic (see module docstring).

    Parameters
    ----------
    controller : a :class:`pmrac_mav.controller.Controller` (or anything with its API)
    config : RuntimeConfig
    reference : ``(reference_cfg, hover default)`` source: a scenario reference config
        (``HoverReference`` etc.) or None for a hover ``hover_alt_m`` above the take-off point.
    log : CompanionLog or None
    say : callable(str) for human-readable events (stderr by default)
    """

    def __init__(self, controller, config: RuntimeConfig | None = None, *, reference=None, log=None,
                 say=None):
        self.ctrl = controller
        self.cfg = config or RuntimeConfig()
        self.reference_cfg = reference
        self.log = log
        self.say = say or (lambda text: print(text, file=sys.stderr, flush=True))
        self.outbox: list = []
        self.counters: Counter = Counter()
        self.phase = "connecting"
        self.error: CompanionError | None = None
        self.done_reason: str | None = None
        # autopilot
        self.target_system = self.cfg.target_system or None
        self.ap_armed = False
        self.ap_mode = 0
        self.ap_landed = True
        self._heartbeat_seen = False
        # commands
        self._pending: dict[int, _Pending] = {}
        self._config_left: set[int] = set()
        self._retry_mode_at: float | None = None
        # telemetry
        self._t_att: float | None = None          # last accepted attitude sample time (s)
        self._t_pos: float | None = None
        self._t_first: float | None = None
        self._wall_att: float | None = None
        self._wall_pos: float | None = None
        self._q = np.array([1.0, 0.0, 0.0, 0.0])
        self._w = np.zeros(3)
        self._pos = np.zeros(3)
        self._vel = np.zeros(3)
        self._stream_since: float | None = None
        # flight
        self.flying = False
        self.flew = False
        self.safety_hold = False
        self._paused = False
        self._outer_done = False
        self._pos_pending = False   # a position sample waits for the next attitude sample (outer loop)
        self._t0: float | None = None
        self._t0_pending = False    # the reference starts at the next position sample
        self._t_fly: float | None = None
        self._traj: Trajectory | None = None
        self._ref = (np.zeros(3), np.zeros(3), np.zeros(3), 0.0)
        self._cmd = np.zeros(4)
        self._cmd_sent = np.zeros(4)
        self._next_estimates_t = 0.0
        self._estimates_out: deque = deque()   # NAMED_VALUE_FLOATs of the latest snapshot still to send
        self._start_wall: float | None = None
        self._last_tick_wall: float | None = None
        self._wall = 0.0  # latest wall time seen by handle() / tick()
        self._wall_first: float | None = None
        self._wall_t0: float | None = None
        self._mode_tries = 0
        self._config_queue: deque = deque()
        self.ctrl.set_armed(False)

    # ------------------------------------------------------------------ small helpers
    def _send(self, msg) -> None:
        self.outbox.append(msg)

    def _fail(self, err: CompanionError) -> None:
        """Record the first error; the caller (the CLI) reports it once, on one line."""
        if self.error is None:
            self.error = err

    def _wall_limit(self, seconds: float) -> float:
        return seconds * 30.0 if self.cfg.lockstep else seconds

    @property
    def latest_time_s(self) -> float | None:
        return self._t_att

    # ------------------------------------------------------------------ commands
    def command(self, name: str, cmd: int, *params: float, wall: float, on_ok=None) -> None:
        """Send a COMMAND_LONG to the autopilot; retried until acked (see ``tick``)."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        msg = M.MAVLink_command_long_message(self.target_system or 1, AUTOPILOT_COMPONENT_ID, cmd, 0, *p)
        self._pending[cmd] = _Pending(name, msg, 1, wall, on_ok)
        self._send(msg)

    def _on_command_ack(self, msg, wall: float) -> None:
        if msg.target_system not in (0, self.cfg.system_id) or msg.target_component not in (0, self.cfg.component_id):
            self.counters["ack_not_for_us"] += 1
            return
        pend = self._pending.get(msg.command)
        if pend is None:
            return
        if msg.result == M.MAV_RESULT_IN_PROGRESS:
            pend.sent_wall = wall
            return
        del self._pending[msg.command]
        if msg.result == M.MAV_RESULT_ACCEPTED:
            if pend.on_ok is not None:
                pend.on_ok()
        else:
            self._on_command_refused(pend, msg)

    def _on_command_refused(self, pend: _Pending, msg) -> None:
        cmd = msg.command
        if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            self.say(f"warning: autopilot refused {pend.name}: {_RESULT_NAMES.get(msg.result, msg.result)}")
            self._config_done(int(pend.msg.param1))
        elif self.phase in ("exiting", "safety_hold") or self.done_reason is not None:
            self.say(f"warning: autopilot refused {pend.name}")
        elif (cmd == M.MAV_CMD_DO_SET_MODE and msg.result == M.MAV_RESULT_DENIED
              and pend.tries < self.cfg.command_retries):
            # PX4 refuses OFFBOARD until it has seen the stream long enough: stream on, ask again
            self.counters["offboard_denied"] += 1
            self._retry_mode_at = (self._t_att or 0.0) + 0.5
            self._mode_tries = pend.tries
        else:
            self._fail(CommandFailed(pend.name, cmd, msg.result))

    def _retry_commands(self, wall: float) -> None:
        for cmd, pend in list(self._pending.items()):
            if wall - pend.sent_wall < self.cfg.command_timeout_s:
                continue
            if pend.tries >= self.cfg.command_retries:
                del self._pending[cmd]
                if self.phase in ("exiting", "safety_hold"):
                    self.say(f"warning: no acknowledgement for {pend.name}")
                else:
                    self._fail(CommandTimeout(pend.name, cmd, pend.tries, self.cfg.command_timeout_s))
                continue
            pend.tries += 1
            pend.sent_wall = wall
            pend.msg.confirmation = min(pend.tries - 1, 255)
            self.counters["command_retries"] += 1
            self._send(pend.msg)

    # ------------------------------------------------------------------ periodic
    def tick(self, wall: float) -> None:
        """Wall-clock duties: connection timeout, command retries, 'no telemetry' check."""
        self._wall = wall
        if self._start_wall is None:
            self._start_wall = wall
        loop_was_late = self._last_tick_wall is not None and wall - self._last_tick_wall > 5 * TICK_S
        self._last_tick_wall = wall
        if self.phase == "connecting" and wall - self._start_wall > self.cfg.connect_timeout_s:
            self._fail(ConnectionTimeout(f"no heartbeat from an autopilot within {self.cfg.connect_timeout_s:g} s"))
            return
        self._retry_commands(wall)
        if self.flying and not self.safety_hold and not loop_was_late:
            # a stalled event loop is not stale telemetry: only judge after a punctual tick
            att_lim = self._wall_limit(self.cfg.attitude_timeout_s)
            pos_lim = self._wall_limit(self.cfg.position_timeout_s)
            if self._wall_att is not None and wall - self._wall_att > att_lim:
                self._enter_safety_hold(f"no attitude sample for {wall - self._wall_att:.2f} s", wall)
            elif self._wall_pos is not None and wall - self._wall_pos > pos_lim:
                self._enter_safety_hold(f"no position sample for {wall - self._wall_pos:.2f} s", wall)

    def heartbeat(self):
        return M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                           M.MAV_STATE_ACTIVE, 3)

    # ------------------------------------------------------------------ receive
    def handle(self, msg, wall: float) -> None:
        """Process one received message (in arrival order)."""
        self._wall = wall
        kind = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "HEARTBEAT":
            self._on_heartbeat(msg, src, wall)
            return
        if self.target_system is None:
            self.counters["before_heartbeat"] += 1
            return
        if src != (self.target_system, AUTOPILOT_COMPONENT_ID):
            self.counters["ignored_foreign"] += 1
            return
        if kind == "ATTITUDE_QUATERNION":
            self._on_attitude(msg, wall)
        elif kind == "LOCAL_POSITION_NED":
            self._on_position(msg, wall)
        elif kind == "COMMAND_ACK":
            self._on_command_ack(msg, wall)
        elif kind == "EXTENDED_SYS_STATE":
            self.ap_landed = msg.landed_state in (M.MAV_LANDED_STATE_ON_GROUND, M.MAV_LANDED_STATE_UNDEFINED)
        elif kind == "STATUSTEXT":
            self.counters["statustext"] += 1
            self.say(f"autopilot: {msg.text}")

    def _on_heartbeat(self, msg, src, wall: float) -> None:
        if msg.autopilot == M.MAV_AUTOPILOT_INVALID or src[1] != AUTOPILOT_COMPONENT_ID:
            return  # ground stations, other companions, cameras ...
        if self.target_system is None:
            self.target_system = src[0]
        if src[0] != self.target_system:
            self.counters["ignored_foreign"] += 1
            return
        armed, mode = is_armed(msg), int(msg.custom_mode)
        if self._heartbeat_seen:
            if self.flying and mode != PX4_MODE_OFFBOARD and self.ap_mode == PX4_MODE_OFFBOARD:
                self.counters["offboard_left"] += 1
                self.say(f"warning: autopilot left OFFBOARD (now {px4_mode_name(mode)})")
            if self.flying and self.ap_armed and not armed:
                self.say("warning: autopilot disarmed")
        self.ap_armed, self.ap_mode = armed, mode
        if not self._heartbeat_seen:
            self._heartbeat_seen = True
            self.say(f"autopilot system {src[0]} found (mode {px4_mode_name(mode)}, "
                     f"{'armed' if armed else 'disarmed'})")
            self._configure(wall)
        self._update_flight_state()

    def _configure(self, wall: float) -> None:
        self.phase = "configuring"
        rates = {M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self.cfg.inner_hz,
                 M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self.cfg.outer_hz,
                 M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: DEFAULT_STATE_HZ}
        self._config_left = set(rates)
        # one SET_MESSAGE_INTERVAL at a time (the pending table is keyed by command id)
        self._config_queue = deque(rates.items())
        self._next_config(wall)

    def _next_config(self, wall: float) -> None:
        if not self._config_queue:
            return
        msg_id, hz = self._config_queue.popleft()
        self.command(f"SET_MESSAGE_INTERVAL({msg_id})", M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz,
                     wall=wall, on_ok=lambda: self._config_done(msg_id))

    def _config_done(self, msg_id: int) -> None:
        self._config_left.discard(msg_id)
        if self._config_left:
            self._next_config(self._wall)
        elif self.phase == "configuring":
            self.phase = "streaming"
            self.say("streams configured; streaming setpoints")

    # ------------------------------------------------------------------ telemetry
    def _valid_attitude(self, msg) -> bool:
        q1, q2, q3, q4 = msg.q1, msg.q2, msg.q3, msg.q4
        w1, w2, w3 = msg.rollspeed, msg.pitchspeed, msg.yawspeed
        if not math.isfinite(q1 + q2 + q3 + q4 + w1 + w2 + w3):  # NaN/inf propagate through the sum
            self.counters["rejected_nonfinite"] += 1
            return False
        n = math.sqrt(q1 * q1 + q2 * q2 + q3 * q3 + q4 * q4)
        lim = self.cfg.max_rate_rad_s
        if abs(n - 1.0) > 0.1 or abs(w1) > lim or abs(w2) > lim or abs(w3) > lim:
            self.counters["rejected_range"] += 1
            return False
        return True

    def _valid_position(self, msg) -> bool:
        p = (msg.x, msg.y, msg.z)
        v = (msg.vx, msg.vy, msg.vz)
        if not _finite(*p, *v):
            self.counters["rejected_nonfinite"] += 1
            return False
        if any(abs(c) > self.cfg.max_pos_m for c in p) or any(abs(c) > self.cfg.max_vel_m_s for c in v):
            self.counters["rejected_range"] += 1
            return False
        return True

    def _time_jumped_back(self, t: float, last: float | None, wall: float) -> bool:
        """A clock more than 1 s behind the last sample: the autopilot rebooted. Start over on its
        new clock (and, in flight, hold: the vehicle state is no longer trusted)."""
        if last is None or t > last - 1.0:
            return False
        self.counters["time_resets"] += 1
        self.say(f"warning: autopilot time jumped back {last - t:.1f} s (reboot?)")
        self._t_att = self._t_pos = None
        if self.flying:
            self._enter_safety_hold("autopilot clock reset", wall)
        return True

    def _on_position(self, msg, wall: float) -> None:
        t = msg.time_boot_ms * 1e-3
        self._time_jumped_back(t, self._t_pos, wall)
        if self._t_pos is not None and t <= self._t_pos:
            self.counters["pos_old"] += 1
            return
        if not self._valid_position(msg):
            return
        self._t_pos = t
        self._wall_pos = wall
        self._pos[:] = (msg.x, msg.y, msg.z)
        self._vel[:] = (msg.vx, msg.vy, msg.vz)
        if not self.flying or self.safety_hold:
            return
        if self._t0_pending and not self._paused:
            self._retarget_from_here(t)  # reference time zero = this sample (= the SITL's scenario t = 0)
            self._t0_pending = False
            self._wall_t0 = wall
            p, _, _, _ = self._traj.at(self._traj.takeoff_s)
            self.say(f"flying: climb to {np.round(p, 2).tolist()} (NED, m) in {self._traj.takeoff_s:g} s")
        self._pos_pending = True  # the outer loop runs at the next attitude sample, with its attitude

    def _outer(self, t: float) -> None:
        """The position loop on the latest position sample (time ``t``) and the latest attitude."""
        p, v, a, yaw = self._traj.at(t - self._t0) if not self._paused else self._ref
        self._ref = (p, v, a, yaw)
        self.ctrl.set_reference(p, v, a, yaw)
        if not self.ctrl.update_outer(t, self._pos, self._vel, self._q):
            self.counters["ctrl_rejected_outer"] += 1
        self._outer_done = True
        self._log_row(t)

    def _on_attitude(self, msg, wall: float) -> None:
        t = msg.time_boot_ms * 1e-3
        t_us = int(msg.time_boot_ms) * 1000
        self._time_jumped_back(t, self._t_att, wall)
        if self._t_att is not None and t <= self._t_att:
            self.counters["att_old"] += 1  # duplicate or reordered: never answer twice
            return
        if self.phase in ("connecting", "configuring", "done"):
            return
        self._t_att = t
        self._wall_att = wall
        if self._t_first is None:
            self._t_first = t
            self._wall_first = wall
            self._next_estimates_t = t
        if not self._valid_attitude(msg):
            self._answer(t_us, self._cmd_sent)  # keep the stream (and a lockstep peer) going
            return
        self._q[:] = (msg.q1, msg.q2, msg.q3, msg.q4)
        self._w[:] = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        self._handshake(t, wall)
        if self.error is not None or self.done_reason is not None:
            return
        if self.safety_hold:
            return  # no more motor commands
        if self.flying:
            t_pos = self._t_pos if self._t_pos is not None else self._t_fly
            if t - t_pos > self.cfg.position_timeout_s:
                self._enter_safety_hold(f"position {t - t_pos:.3f} s older than attitude", wall)
                return
            # one control tick in the in-process simulator's order: landed flag, outer loop on a
            # new position sample (same instant when the streams are commensurate), inner loop
            self.ctrl.set_landed(self.ap_landed)
            if self._pos_pending and self._traj is not None:
                self._pos_pending = False
                self._outer(self._t_pos)
        if self.flying and self._outer_done:
            _, cmd = self.ctrl.update_inner(t, self._q, self._w)
            self._cmd[:] = cmd
        else:
            self._cmd[:] = 0.0  # idle: streaming before/without flight
        self._answer(t_us, self._cmd)
        if self._estimates_out:  # one estimate per answered sample: no burst in the control path
            self._send(self._estimates_out.popleft())
        if self.cfg.estimates_hz > 0.0 and self.flying and t >= self._next_estimates_t:
            self._next_estimates_t = t + 1.0 / self.cfg.estimates_hz
            self._publish_estimates(msg.time_boot_ms)
        if self.cfg.duration_s > 0.0 and t - self._t_first >= self.cfg.duration_s:
            self.finish("duration reached", wall)
        elif (self.cfg.flight_duration_s > 0.0 and self.flying and not self._t0_pending
              and t - self._t0 >= self.cfg.flight_duration_s - 1e-9):
            self.finish("flight duration reached", wall)

    def _answer(self, t_us: int, cmd) -> None:
        if self.cfg.actuator_range == "symmetric":
            c = np.asarray(cmd, dtype=float)
            controls = np.where(np.isfinite(c), 2.0 * c - 1.0, c)[:4].tolist() + [0.0] * 4
        else:
            controls = cmd[:4].tolist() + [0.0] * 4
        self._send(M.MAVLink_set_actuator_control_target_message(
            t_us, self.cfg.actuator_group, self.target_system, AUTOPILOT_COMPONENT_ID, controls))
        self._cmd_sent[:] = cmd
        self.counters["setpoints"] += 1

    # ------------------------------------------------------------------ handshake and flight
    def _handshake(self, t: float, wall: float) -> None:
        if self._stream_since is None:
            self._stream_since = t
        streamed = t - self._stream_since >= self.cfg.stream_before_offboard_s
        if self.phase == "streaming" and self.cfg.offboard and streamed:
            if self.ap_mode == PX4_MODE_OFFBOARD:
                self._offboard_ok(wall)
            else:
                self.phase = "offboard_wait"
                self._mode_tries = 0
                self._request_offboard(wall)
        elif self.phase == "offboard_wait" and self._retry_mode_at is not None and t >= self._retry_mode_at:
            self._retry_mode_at = None
            self._request_offboard(wall, tries=self._mode_tries + 1)

    def _request_offboard(self, wall: float, tries: int = 1) -> None:
        self.command("DO_SET_MODE(OFFBOARD)", M.MAV_CMD_DO_SET_MODE, DO_SET_MODE_BASE, PX4_MAIN_OFFBOARD, 0,
                     wall=wall, on_ok=lambda: self._offboard_ok(self._wall))
        self._pending[M.MAV_CMD_DO_SET_MODE].tries = tries

    def _offboard_ok(self, wall: float) -> None:
        self.ap_mode = PX4_MODE_OFFBOARD
        self.say("autopilot in OFFBOARD")
        if self.cfg.arm and not self.ap_armed:
            self.phase = "arm_wait"
            self.command("ARM", M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, wall=wall, on_ok=self._armed_ok)
        else:
            self.phase = "ready"
            self._update_flight_state()

    def _armed_ok(self) -> None:
        self.ap_armed = True
        self.phase = "ready"
        self.say("armed")
        self._update_flight_state()

    def _update_flight_state(self) -> None:
        """Fly while armed in OFFBOARD; pause (hold here, adaptation frozen) otherwise."""
        if self.phase in ("connecting", "configuring", "exiting", "done") or self.safety_hold:
            return
        if (self.phase == "streaming" and self.cfg.arm and not self.ap_armed
                and self.ap_mode == PX4_MODE_OFFBOARD and M.MAV_CMD_COMPONENT_ARM_DISARM not in self._pending):
            self.phase = "arm_wait"  # an operator chose OFFBOARD; we were asked to arm
            self.command("ARM", M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, wall=self._wall, on_ok=self._armed_ok)
            return
        engaged = self.ap_armed and self.ap_mode == PX4_MODE_OFFBOARD
        if engaged and not self.flying:
            self._start_flight()
        elif engaged and self._paused:
            self._paused = False
            self.ctrl.freeze_adaptation(False)
            self._retarget_from_here()
            self._t0_pending = False
            self.say("OFFBOARD re-engaged: resuming the reference")
        elif not engaged and self.flying and not self._paused:
            self._paused = True
            self.ctrl.freeze_adaptation(True)
            self._ref = (self._pos.copy(), np.zeros(3), np.zeros(3), _euler(self._q)[2])
            self.counters["paused"] += 1
            self.say("not armed in OFFBOARD: holding the current position, adaptation frozen")

    def _start_flight(self) -> None:
        self.flying = self.flew = True
        self.phase = "flying"
        self.ctrl.reset()
        self.ctrl.set_armed(True)
        self.ctrl.set_landed(self.ap_landed)
        self.ctrl.freeze_adaptation(False)
        self._outer_done = False
        self._pos_pending = False
        self._t_fly = self._t_att
        # reference time zero: the next position sample (the first instant answered armed, which
        # the SITL also takes as scenario t = 0); provisionally the last attitude sample
        self._t0 = self._t_att if self._t_att is not None else 0.0
        self._t0_pending = True
        self._traj = None
        if self._wall_pos is None:
            self._wall_pos = self._wall  # the wall-clock position check starts now

    def _retarget_from_here(self, t0: float | None = None) -> None:
        """Reference: minimum-jerk climb from the current position to the reference start, then it,
        with reference time zero at ``t0`` (default: the last attitude sample)."""
        here = (float(self._pos[0]), float(self._pos[1]), float(min(self._pos[2], 0.0)))
        yaw = _euler(self._q)[2]
        ref = self.reference_cfg
        if ref is None:
            ref = HoverReference(position_ned_m=(here[0], here[1], here[2] - self.cfg.hover_alt_m),
                                 yaw_deg=math.degrees(yaw), takeoff_s=self.cfg.takeoff_s)
        initial = InitialConfig(position_ned_m=here, yaw_deg=math.degrees(yaw), on_ground=True)
        self._traj = Trajectory.from_config(ref, initial)
        if t0 is None:
            t0 = self._t_att if self._t_att is not None else 0.0
        self._t0 = t0

    def _publish_estimates(self, time_boot_ms: int) -> None:
        est = self.ctrl.estimates()
        values = [(f"lam_hat_{i + 1}", est.lambda_hat[i]) for i in range(4)]
        values += [(f"thd_pos_{a}", est.theta_d_pos_n[i]) for i, a in enumerate("ned")]
        values += [(f"thd_att_{a}", est.theta_d_att_n_m[i]) for i, a in enumerate("xyz")]
        values += [(f"e_pos_{a}", est.e_pos_m_s[i]) for i, a in enumerate("ned")]
        values += [(f"e_att_{a}", est.e_att_rad_s[i]) for i, a in enumerate("xyz")]
        # one snapshot (all with its time_boot_ms), sent one message per answered attitude sample
        self._estimates_out = deque(M.MAVLink_named_value_float_message(time_boot_ms, name.encode("ascii"), float(v))
                                    for name, v in values)
        self.counters["estimates"] += 1

    def _log_row(self, t: float) -> None:
        if self.log is None:
            return
        est = self.ctrl.estimates()
        roll, pitch, yaw = _euler(self._q)
        p = self._ref[0]
        row = {"t_s": t, "pos_n": self._pos[0], "pos_e": self._pos[1], "pos_d": self._pos[2],
               "ref_n": p[0], "ref_e": p[1], "ref_d": p[2],
               "vel_n": self._vel[0], "vel_e": self._vel[1], "vel_d": self._vel[2],
               "roll": roll, "pitch": pitch, "yaw": yaw,
               "armed": self.ap_armed, "offboard": self.ap_mode == PX4_MODE_OFFBOARD, "flying": self.flying,
               "safety_hold": self.safety_hold,
               "rejected": self.counters["rejected_nonfinite"] + self.counters["rejected_range"]}
        thrust = self.ctrl.thrust_n
        for i in range(4):
            row[f"thrust_cmd_{i + 1}"] = thrust[i]
            row[f"lambda_hat_{i + 1}"] = est.lambda_hat[i]
            row[f"cmd_{i + 1}"] = self._cmd_sent[i]
        for i, a in enumerate("ned"):
            row[f"theta_d_pos_{a}"] = est.theta_d_pos_n[i]
            row[f"e_pos_{a}"] = est.e_pos_m_s[i]
        for i, a in enumerate("xyz"):
            row[f"theta_d_att_{a}"] = est.theta_d_att_n_m[i]
            row[f"e_att_{a}"] = est.e_att_rad_s[i]
            row[f"omega_{a}"] = self._w[i]
        for i, a in enumerate("wxyz"):
            row[f"q_{a}"] = self._q[i]
        row["saturated"] = float(self.ctrl.saturated) if hasattr(self.ctrl, "saturated") else math.nan
        self.log.write(row)

    # ------------------------------------------------------------------ safety and exit
    def _enter_safety_hold(self, why: str, wall: float) -> None:
        if self.safety_hold:
            return
        self.safety_hold = True
        self.phase = "safety_hold"
        self.counters["safety_holds"] += 1
        self.ctrl.freeze_adaptation(True)
        self.say(f"SAFETY: {why}: adaptation frozen, motor setpoints stopped, asking the autopilot to HOLD")
        self.command("DO_SET_MODE(HOLD)", M.MAV_CMD_DO_SET_MODE, DO_SET_MODE_BASE, PX4_MAIN_AUTO,
                     PX4_AUTO_LOITER, wall=wall)

    def finish(self, reason: str, wall: float) -> None:
        """End the run: ask the autopilot to land/hold (if flying), stop streaming."""
        if self.done_reason is not None:
            return
        self.done_reason = reason
        if self.flying and not self.safety_hold and self.ap_armed and self.cfg.on_exit != "none":
            sub = PX4_AUTO_LAND if self.cfg.on_exit == "land" else PX4_AUTO_LOITER
            self.command(f"DO_SET_MODE({self.cfg.on_exit.upper()})", M.MAV_CMD_DO_SET_MODE, DO_SET_MODE_BASE,
                         PX4_MAIN_AUTO, sub, wall=wall)
        self.phase = "exiting"
        self.say(f"stopping: {reason}")

    @property
    def exit_commands_pending(self) -> bool:
        return any(p.name.startswith("DO_SET_MODE") for p in self._pending.values())


# --------------------------------------------------------------------------- the asyncio shell
class Companion:
    """Run a :class:`CompanionCore` over a :class:`~pmrac_mav.link.transport.Transport`.

    ``await Companion(...).run()`` returns a :class:`RunResult` or raises a
    :class:`CompanionError`; :meth:`stop` (also wired to SIGINT/SIGTERM with
    ``handle_signals=True``) ends it cleanly: exit command, logs flushed,
    tasks cancelled and awaited, transport closed.
    """

    def __init__(self, transport: Transport, core: CompanionCore, *, handle_signals: bool = False,
                 exit_wait_s: float = 2.0):
        self.transport = transport
        self.core = core
        self.handle_signals = handle_signals
        self.exit_wait_s = exit_wait_s
        self.latency_s: deque = deque(maxlen=200_000)
        self._rx_task: asyncio.Task | None = None
        self._stop_reason: str | None = None

    def stop(self, reason: str = "stopped") -> None:
        """Request a clean stop (safe from a signal handler)."""
        if self._stop_reason is None:
            self._stop_reason = reason
        if self._rx_task is not None and not self._rx_task.done():
            self._rx_task.cancel()

    def _flush(self) -> float | None:
        """Send the outbox in order; returns the ``perf_counter`` just after the first motor
        setpoint went out (None if there was none), the end of the latency measurement."""
        out = self.core.outbox
        if not out:
            return None
        self.core.outbox = []
        t_sp = None
        for msg in out:
            try:
                self.transport.send_nowait(msg)
            except TransportClosed:
                return t_sp
            if t_sp is None and msg._type == "SET_ACTUATOR_CONTROL_TARGET":
                t_sp = time.perf_counter()
        return t_sp

    async def _receive(self) -> None:
        core = self.core
        tr = self.transport
        if tr.prefers_receiver:
            await self._receive_callbacks()
            return
        while core.error is None and core.done_reason is None:
            msg = await tr.recv()
            core.handle(msg, time.monotonic())
            if core.outbox:
                t_sp = self._flush()
                if t_sp is not None and msg.get_type() == "ATTITUDE_QUATERNION" and hasattr(msg, "t_rx_s"):
                    self.latency_s.append(t_sp - msg.t_rx_s)

    async def _receive_callbacks(self) -> None:
        """:meth:`_receive` with each message handled in the transport's read callback (one event-loop
        iteration per datagram instead of a queue hand-over to this task)."""
        core = self.core
        tr = self.transport
        done = asyncio.get_running_loop().create_future()
        latency = self.latency_s
        flush = self._flush
        mono = time.monotonic

        def on_message(msg) -> None:
            if done.done():
                return
            if msg is None:
                done.set_exception(TransportClosed("transport closed"))
                return
            try:
                core.handle(msg, mono())
                if core.outbox:
                    t_sp = flush()
                    if t_sp is not None and msg._type == "ATTITUDE_QUATERNION":
                        latency.append(t_sp - msg.t_rx_s)
            except BaseException as exc:  # noqa: BLE001 - surfaces in run(), not in the event loop's log
                done.set_exception(exc)
                return
            if core.error is not None or core.done_reason is not None:
                done.set_result(None)

        try:
            while not done.done() and (queued := tr.recv_nowait()) is not None:
                on_message(queued)
        except TransportClosed as exc:
            if not done.done():
                done.set_exception(exc)
        tr.set_receiver(on_message)
        try:
            await done
        finally:
            tr.set_receiver(None)

    async def _heartbeats(self) -> None:
        while True:
            try:
                self.transport.send_nowait(self.core.heartbeat())
            except TransportClosed:
                return
            await asyncio.sleep(HEARTBEAT_PERIOD_S)

    async def _ticker(self) -> None:
        while True:
            self.core.tick(time.monotonic())
            self._flush()
            if self.core.error is not None and self._rx_task is not None:
                self._rx_task.cancel()
                return
            await asyncio.sleep(TICK_S)

    async def run(self) -> RunResult:
        core = self.core
        loop = asyncio.get_running_loop()
        installed = []
        if self.handle_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                try:
                    loop.add_signal_handler(sig, self.stop, f"signal {signal.Signals(sig).name}")
                    installed.append(sig)
                except (NotImplementedError, RuntimeError):
                    pass
        try:
            await self.transport.open()
        except TransportClosed as exc:
            raise ConnectionTimeout(str(exc)) from None
        core.tick(time.monotonic())
        tasks = [asyncio.create_task(self._heartbeats(), name="heartbeat"),
                 asyncio.create_task(self._ticker(), name="ticker")]
        self._rx_task = asyncio.create_task(self._receive(), name="receive")
        try:
            try:
                await self._rx_task
            except asyncio.CancelledError:
                if self._stop_reason is None and core.error is None:
                    raise  # cancelled from outside: still clean up below
            except TransportClosed:
                core.finish("link closed", time.monotonic())
            if core.error is None:
                core.finish(self._stop_reason or core.done_reason or "stopped", time.monotonic())
                await self._wait_exit_commands()
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            for sig in installed:
                loop.remove_signal_handler(sig)
            if core.log is not None:
                core.log.close()
            await self.transport.close()
        if core.error is not None:
            raise core.error
        spans = {}
        if core._t_first is not None:
            spans = {"sim_span_s": core._t_att - core._t_first, "wall_span_s": core._wall_att - core._wall_first}
        if core.flew and core._wall_t0 is not None:
            spans.update(flight_sim_s=core._t_att - core._t0, flight_wall_s=core._wall_att - core._wall_t0,
                         t0_s=core._t0)
        if core.flew:
            try:
                spans["estimates"] = core.ctrl.estimates().as_dict()
            except AttributeError:
                pass
        return RunResult(reason=core.done_reason or "stopped", flew=core.flew, safety_hold=core.safety_hold,
                         counters=Counter(core.counters), latency_s=list(self.latency_s), **spans)

    async def _wait_exit_commands(self) -> None:
        """Give the exit command (land/hold) a moment to be acknowledged; no more setpoints."""
        deadline = time.monotonic() + self.exit_wait_s
        self._flush()
        while self.core.exit_commands_pending and time.monotonic() < deadline:
            try:
                msg = await asyncio.wait_for(self.transport.recv(), timeout=max(0.01, deadline - time.monotonic()))
            except (asyncio.TimeoutError, TransportClosed):
                break
            if msg.get_type() in ("COMMAND_ACK", "HEARTBEAT"):
                self.core.handle(msg, time.monotonic())
            self.core.tick(time.monotonic())
            self.core.outbox = [m for m in self.core.outbox if m.get_type() != "SET_ACTUATOR_CONTROL_TARGET"]
            self._flush()


def warm_up(controller) -> None:
    """Run each controller entry point once (numba compiles or loads its cache), then reset."""
    q = np.array([1.0, 0.0, 0.0, 0.0])
    controller.set_reference(np.zeros(3), np.zeros(3), np.zeros(3), 0.0)
    controller.update_outer(0.0, np.zeros(3), np.zeros(3), q)
    controller.update_inner(0.004, q, np.zeros(3))
    controller.estimates()
    controller.reset()
    controller.set_armed(False)
