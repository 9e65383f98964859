"""The companion-computer flight controller process (INTERFACES §1).

Two layers, so the flight logic is testable without sockets or sleeping:

- :class:`CompanionCore` is synchronous and does no I/O: ``handle(sample, wall_s)``
  for every sample from the autopilot and ``tick(wall_s)`` every few
  milliseconds; what it wants sent accumulates in ``outbox``. It speaks only
  the neutral types of :mod:`pmrac_mav.link.autopilot` (attitude/position
  samples, vehicle status, acks in; motor or rates commands and vehicle
  commands out), so it does not know whether MAVLink or DDS carries them. It
  checks the samples (finiteness, ranges, staleness, clock), drives the PX4
  handshake through an explicit state machine (:class:`Phase`, one logged
  transition method) and calls the :class:`pmrac_mav.controller.Controller`.
- :class:`Companion` is the asyncio shell around it over an
  :class:`~pmrac_mav.link.autopilot.AutopilotLink` (a bare MAVLink
  :class:`~pmrac_mav.link.transport.Transport` is wrapped in a
  :class:`~pmrac_mav.link.autopilot.MavlinkAutopilot`): the link's receive
  callback, a ticker task, signal handling, logs, clean shutdown.

Loops and time. The inner loop (attitude, rates, allocation) runs on every
attitude sample; the outer (position) loop once per position sample, at the
next attitude sample (the same instant: the SITL sends position before
attitude) and with that sample's attitude, so a control tick is the in-process
simulator's (landed flag, outer, inner). The controller's ``dt`` comes from
the samples' autopilot timestamps, never from arrival times, and each motor
setpoint carries the time of the attitude sample it answers, which is what a
lockstep simulator waits for. Everything that changes the flight (handshake
steps, reference time, estimate publishing, position staleness) is decided on
message time inside ``handle``, in message order, so a lockstep run is
reproducible; wall time is used only for the connection and heartbeat
timeouts, command retries, the "no telemetry at all" check and setpoint gaps.

Handshake, as PX4 expects: wait for the autopilot's heartbeat; request the
stream rates (acked); answer every attitude sample with a motor setpoint
(motors idle) for ``stream_before_offboard_s``; then OFFBOARD and ARM (each
acked, retried, with a typed error on refusal or timeout). Without
``--offboard``/``--arm`` it waits for an operator to do the same from a
ground station. Flying starts when the vehicle is armed in OFFBOARD: the
reference is a minimum-jerk climb from where the vehicle is to the start of
the reference trajectory (hover point), then the trajectory, with its time
zero at the first position sample after that (the first instant the companion
can answer armed; the SITL starts a scenario timeline there too, so reference,
events and the in-process simulator share one clock). ``flight_duration_s``
ends the run at that reference time.

Outputs (``RuntimeConfig.output``): ``actuators-mavlink`` / ``actuators-dds``
answer each attitude sample with per-motor commands (the whole controller,
adaptive allocation included, runs here); ``rates-mavlink`` answers with body
rates and a collective thrust (the position P-MRAC and the attitude loop run
here, PX4's rate loop and allocator close the inner loop; the effectiveness
estimates are not adapted, see :func:`rates_controller_config`).

Safety at the edge:

- samples from anything but the autopilot the link locked onto never get here
  (the link counts them); non-finite or out-of-range samples are rejected
  (counted) and move neither the clock nor the staleness timers; the previous
  motor command is repeated for a rejected attitude sample (never after a hold);
- a sample more than 1 s behind the last one is an outlier (dropped, counted);
  only ``clock_reset_samples`` consecutive, mutually consistent such samples
  declare an autopilot clock reset (reboot): start over on the new clock, and
  in flight a safety hold; warnings are rate-limited;
- stale attitude (wall clock) or stale position (message time, or wall clock)
  while flying: safety hold — adaptation frozen, no motor setpoint leaves the
  companion any more, the autopilot is asked to HOLD; the run then ends with
  exit status 3;
- a gap between two answered attitude samples longer than ``setpoint_gap_s``
  (the autopilot flew without our setpoints): adaptation frozen for
  ``gap_recovery_s`` of message time, so the estimator never learns from
  thrusts that were not applied;
- no autopilot heartbeat for ``heartbeat_timeout_s``: the run ends with a
  one-line error (exit status 1), whatever ``--duration`` says;
- the autopilot leaving OFFBOARD (or disarming) is noticed from its
  heartbeat and logged; the controller then holds the current position with
  adaptation frozen and keeps streaming, so OFFBOARD can be re-engaged.
"""

from __future__ import annotations

import asyncio
import enum
import math
import signal
import sys
import time
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from ..config.scenario import HoverReference, InitialConfig
from ..core.mathk import euler as _euler
from ..core.mathk import quat_to_euler
from ..link.autopilot import (
    AckResult, ActuatorStatus, AttitudeSample, AutopilotLink, Command, CommandAck, CommandKind, EstimateValues,
    LandedState, MavlinkAutopilot, MotorCommand, PositionSample, RatesThrustCommand, StatusText, VehicleStatus,
)
from ..link.transport import Transport, TransportClosed
from ..model.trajectory import Trajectory
from .commands import (  # noqa: F401 - re-exported: the runtime's typed errors
    CommandFailed, CommandSender, CommandTimeout, CompanionError, ConnectionTimeout, LinkLost, Pending,
)
from .companion_log import CompanionLog  # noqa: F401 - re-exported
from .telemetry import INVALID, NEW, RESET, SampleGate
from .config import (  # noqa: F401 - re-exported defaults
    DEFAULT_ATTITUDE_TIMEOUT_S, DEFAULT_COMMAND_RETRIES, DEFAULT_COMMAND_TIMEOUT_S, DEFAULT_CONNECT_TIMEOUT_S,
    DEFAULT_ESTIMATES_HZ, DEFAULT_HEARTBEAT_TIMEOUT_S, DEFAULT_HOVER_ALT_M, DEFAULT_INNER_HZ, DEFAULT_OUTER_HZ,
    DEFAULT_POSITION_TIMEOUT_S, DEFAULT_STATE_HZ, DEFAULT_STREAM_BEFORE_OFFBOARD_S, DEFAULT_TAKEOFF_S,
    RuntimeConfig, runtime_config_from_toml,
)

TICK_S = 0.02
WARN_EVERY_S = 5.0
"""At most one warning of a kind per this much wall time (the rest are counted)."""


# --------------------------------------------------------------------------- the state machine
class Phase(str, enum.Enum):
    """Where the companion is in its flight (``phase == "flying"`` works too: a str enum)."""

    CONNECTING = "connecting"        # waiting for the autopilot's heartbeat
    CONFIGURING = "configuring"      # stream rates requested, waiting for acks
    STREAMING = "streaming"          # idle setpoints, before OFFBOARD
    OFFBOARD_WAIT = "offboard_wait"  # OFFBOARD asked
    ARM_WAIT = "arm_wait"            # ARM asked
    READY = "ready"                  # OFFBOARD (and armed if asked): flying as soon as both hold
    FLYING = "flying"                # armed in OFFBOARD: tracking the reference
    PAUSED = "paused"                # flew, then not armed in OFFBOARD: holding here, adaptation frozen
    SAFETY_HOLD = "safety_hold"      # latched: no setpoints, HOLD asked
    EXITING = "exiting"              # exit command (land/hold) sent, no more setpoints
    DONE = "done"                    # the run is over (link closed)


_ALLOWED = {
    Phase.CONNECTING: {Phase.CONFIGURING},
    Phase.CONFIGURING: {Phase.STREAMING},
    Phase.STREAMING: {Phase.OFFBOARD_WAIT, Phase.ARM_WAIT, Phase.READY, Phase.FLYING},
    Phase.OFFBOARD_WAIT: {Phase.ARM_WAIT, Phase.READY, Phase.FLYING},
    Phase.ARM_WAIT: {Phase.READY, Phase.FLYING},
    Phase.READY: {Phase.FLYING, Phase.ARM_WAIT},
    Phase.FLYING: {Phase.PAUSED, Phase.SAFETY_HOLD},
    Phase.PAUSED: {Phase.FLYING, Phase.SAFETY_HOLD},
    Phase.SAFETY_HOLD: set(),
    Phase.EXITING: set(),
    Phase.DONE: set(),
}
for _p in Phase:  # every phase can end
    if _p is not Phase.DONE:
        _ALLOWED[_p] |= {Phase.EXITING, Phase.DONE}
_IN_FLIGHT = frozenset({Phase.FLYING, Phase.PAUSED})
_NO_SETPOINTS = frozenset({Phase.SAFETY_HOLD, Phase.EXITING, Phase.DONE})
_NO_SAMPLES = frozenset({Phase.CONNECTING, Phase.CONFIGURING, Phase.DONE})


class TransitionError(RuntimeError):
    """A phase change the state machine does not allow (a programming error)."""


# --------------------------------------------------------------------------- results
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
    hold_reason: str | None = None
    output: str = "actuators-mavlink"
    layers: list = field(default_factory=list)

    @property
    def realtime_factor(self) -> float | None:
        return self.sim_span_s / self.wall_span_s if self.wall_span_s > 0 else None

    @property
    def flight_realtime_factor(self) -> float | None:
        return self.flight_sim_s / self.flight_wall_s if self.flight_wall_s > 0 else None

    @property
    def exit_status(self) -> int:
        return 3 if self.safety_hold else 0  # the CLI exit status (1 failure, 2 bad input)

    def latency_percentiles_ms(self) -> dict:
        if not self.latency_s:
            return {}
        a = np.asarray(self.latency_s) * 1e3
        return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
                "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def rates_controller_config(cfg):
    """The controller configuration for ``--output rates-mavlink``: the autopilot's rate loop and allocator
    apply the thrusts, so every law that learns from the companion's own rotor thrusts or torques is off
    (attitude θ̂_Ap, θ̂_d and Λ̂; the position channel's Λ̂: adaptive allocation off, λ̂ stays 1); the
    position disturbance estimate θ̂_d (position P-MRAC on the collective thrust) stays on."""
    from dataclasses import replace

    ad = cfg.adaptive
    att = replace(ad.attitude, gamma_theta_ap=(0.0, 0.0, 0.0), gamma_theta_d=(0.0, 0.0, 0.0), gamma_lambda=0.0)
    pos = replace(ad.position, gamma_theta_ap=(0.0, 0.0, 0.0), gamma_lambda=0.0)
    return replace(cfg, adaptive=replace(ad, attitude=att, position=pos))


def layers_for(output: str) -> list[str]:
    """Which control layers run on the companion for an ``--output`` mode (the rest: the autopilot's)."""
    if output == "rates-mavlink":
        return ["position (P-MRAC: disturbance estimate)", "attitude"]
    return ["position (P-MRAC)", "attitude", "rates (P-MRAC)", "allocation (adaptive)"]


def rates_thrust(ctrl) -> tuple[tuple, float]:
    """(body-rate command w_c in rad/s, collective thrust 0..1) of the controller's last inner step, for
    ``--output rates-mavlink``. The thrust is PX4's normalised collective: thrust relative to the
    maximum, T_c / (4 T_max) (PX4's THR_MDL_FAC model turns relative thrust into the motor signal)."""
    w = tuple(float(v) for v in ctrl.rate_setpoint)
    thrust = min(max(ctrl.collective_thrust_n / (4.0 * ctrl.rotor_thrust_max_n), 0.0), 1.0)
    return w, thrust


class _Warnings:
    """Rate-limited warnings: at most ``burst`` of a kind every :data:`WARN_EVERY_S` of wall time; the
    rest are counted (``warnings_suppressed``) and the next one says how many were left out."""

    def __init__(self, say, counters):
        self.say = say
        self.counters = counters
        self._times: dict[str, deque] = {}
        self._suppressed: Counter = Counter()

    def __call__(self, kind: str, text: str, wall: float, prefix: str = "warning: ", burst: int = 1) -> None:
        times = self._times.get(kind)
        if times is None:
            times = self._times[kind] = deque()
        while times and wall - times[0] >= WARN_EVERY_S:
            times.popleft()
        if len(times) >= burst:
            self._suppressed[kind] += 1
            self.counters["warnings_suppressed"] += 1
            return
        times.append(wall)
        n = self._suppressed.pop(kind, 0)
        self.say(f"{prefix}{text}" + (f" ({n} more like it suppressed)" if n else ""))


# --------------------------------------------------------------------------- the core
class CompanionCore:
    """Synchronous, I/O-free companion logic (see module docstring).

    Parameters
    ----------
    controller : a :class:`pmrac_mav.controller.Controller` (or anything with its API)
    config : RuntimeConfig
    reference : a scenario reference config (``HoverReference`` etc.) or None for a hover
        ``hover_alt_m`` above the take-off point.
    log : CompanionLog or None
    say : callable(str) for human-readable events (stderr by default)
    """

    def __init__(self, controller, config: RuntimeConfig | None = None, *, reference=None, log=None,
                 say=None):
        n = getattr(controller, "n_rotors", 4)
        if n != 4:
            raise ValueError(f"the companion drives 4 motors (PX4 quad-X actuator outputs over MAVLink/DDS); "
                             f"this vehicle has {n} rotors: fly it in-process with `pmrac-mav sim`")
        self.ctrl = controller
        self.cfg = config or RuntimeConfig()
        self.reference_cfg = reference
        self.log = log
        self.say = say or (lambda text: print(text, file=sys.stderr, flush=True))
        self.outbox: list = []
        self.counters: Counter = Counter()
        self._rotor_lost = 0  # rotor the controller declared lost (0: none), for the event line
        self.phase = Phase.CONNECTING
        self.transitions: deque = deque(maxlen=100)   # (wall, from, to, why)
        self.error: CompanionError | None = None
        self.done_reason: str | None = None
        self.hold_reason: str | None = None
        self._warn = _Warnings(self.say, self.counters)
        self.commands = CommandSender(self.outbox_append, timeout_s=self.cfg.command_timeout_s,
                                      retries=self.cfg.command_retries, counters=self.counters)
        self.rates_output = self.cfg.output == "rates-mavlink"
        # autopilot
        self.target_system = self.cfg.target_system or None
        self.ap_armed = False
        self.ap_offboard = False
        self.ap_mode = "UNKNOWN"
        self.ap_landed = True
        self._wall_status: float | None = None
        # commands / handshake
        self._streams_left: deque = deque()
        self._retry_mode_at: float | None = None
        self._mode_tries = 0
        # telemetry
        self.gate = SampleGate(self.cfg, self.counters, self._warn, self.say)
        self._t_first: float | None = None
        self._t_answered: float | None = None      # last attitude sample answered (s)
        self._wall_answered: float | None = None
        self._wall_att: float | None = None
        self._wall_pos: float | None = None
        self._q = np.array([1.0, 0.0, 0.0, 0.0])
        self._w = np.zeros(3)
        self._pos = np.zeros(3)
        self._vel = np.zeros(3)
        self._stream_since: float | None = None
        # flight
        self._frozen_by: set[str] = set()
        self._gap_until: float | None = None
        self._outer_done = False
        self._pos_pending = False   # a position sample waits for the next attitude sample (outer loop)
        self._t0: float | None = None
        self._t0_pending = False    # the reference starts at the next position sample
        self._t_fly: float | None = None
        self._traj: Trajectory | None = None
        self._ref = (np.zeros(3), np.zeros(3), np.zeros(3), 0.0)
        self._cmd = np.zeros(4)
        self._cmd_sent = np.zeros(4)
        self._rt = ((0.0, 0.0, 0.0), 0.0)   # rates-mavlink: the last (body rates, thrust) command
        self._next_estimates_t = 0.0
        self._start_wall: float | None = None
        self._last_tick_wall: float | None = None
        self._wall = 0.0  # latest wall time seen by handle() / tick()
        self._wall_first: float | None = None
        self._wall_t0: float | None = None
        self.ctrl.set_armed(False)

    # ------------------------------------------------------------------ state
    def _to(self, phase: Phase, why: str = "") -> None:
        """The one place the phase changes (logged in ``transitions``; ``why`` also said)."""
        old = self.phase
        if phase is old:
            return
        if phase not in _ALLOWED[old]:
            raise TransitionError(f"companion phase {old.value} -> {phase.value} is not allowed")
        self.phase = phase
        self.transitions.append((self._wall, old.value, phase.value, why))
        if self.log is not None and hasattr(self.log, "event"):
            self.log.event(f"phase {old.value} -> {phase.value}" + (f": {why}" if why else ""),
                           "WARNING" if phase is Phase.SAFETY_HOLD else "INFO")
        if why:
            self.say(why)

    @property
    def flying(self) -> bool:
        """In flight under our control or paused in it (not after a hold or the exit)."""
        return self.phase in _IN_FLIGHT

    @property
    def flew(self) -> bool:
        return self._t_fly is not None

    @property
    def paused(self) -> bool:
        return self.phase is Phase.PAUSED

    @property
    def safety_hold(self) -> bool:
        return self.hold_reason is not None

    @property
    def latest_time_s(self) -> float | None:
        return self.gate.t_att

    def _set_frozen(self, reason: str, on: bool) -> None:
        before = bool(self._frozen_by)
        if on:
            self._frozen_by.add(reason)
        else:
            self._frozen_by.discard(reason)
        after = bool(self._frozen_by)
        if after != before:
            self.ctrl.freeze_adaptation(after)

    # ------------------------------------------------------------------ small helpers
    def outbox_append(self, item) -> None:
        self.outbox.append(item)

    def _fail(self, err: CompanionError) -> None:
        """Record the first error; the caller (the CLI) reports it once, on one line."""
        if self.error is None:
            self.error = err

    def _wall_limit(self, seconds: float) -> float:
        return seconds * 30.0 if self.cfg.lockstep else seconds

    # ------------------------------------------------------------------ commands
    def command(self, command: Command, wall: float, on_ok=None) -> None:
        """Send a vehicle command; retried until acknowledged (see ``tick``)."""
        self.commands.send(command, wall, on_ok)

    def _on_ack(self, ack: CommandAck, wall: float) -> None:
        answer = self.commands.on_ack(ack, wall)
        if answer is None:
            return
        pend, result = answer
        if result is AckResult.ACCEPTED:
            if pend.on_ok is not None:
                pend.on_ok()
            return
        cmd = pend.command
        if cmd.kind is CommandKind.STREAM_RATE:
            self._warn("stream", f"autopilot refused {cmd.name}: {result.value}", wall)
            self._next_stream(wall)
        elif self.phase in (Phase.EXITING, Phase.SAFETY_HOLD, Phase.DONE) or self.done_reason is not None:
            self.say(f"warning: autopilot refused {cmd.name}: {result.value}")
        elif (cmd.kind is CommandKind.OFFBOARD and result in (AckResult.DENIED, AckResult.TEMPORARILY_REJECTED)
              and pend.tries < self.cfg.command_retries):
            # PX4 refuses OFFBOARD until it has seen the stream long enough: stream on, ask again
            self.counters["offboard_denied"] += 1
            self._retry_mode_at = (self.gate.t_att or 0.0) + 0.5
            self._mode_tries = pend.tries
        else:
            self._fail(CommandFailed(cmd, result))

    # ------------------------------------------------------------------ periodic
    def tick(self, wall: float) -> None:
        """Wall-clock duties: connection and heartbeat timeouts, command retries, 'no telemetry' check,
        ending the run after a safety hold."""
        self._wall = wall
        if self._start_wall is None:
            self._start_wall = wall
        loop_was_late = self._last_tick_wall is not None and wall - self._last_tick_wall > 5 * TICK_S
        self._last_tick_wall = wall
        if loop_was_late and self._wall_status is not None:
            # we stalled (not the autopilot): its heartbeats may be queued behind a backlog or lost in an
            # overflowing socket buffer; judge its silence from now on
            self._wall_status = max(self._wall_status, wall)
        if self.phase is Phase.CONNECTING:
            if wall - self._start_wall > self.cfg.connect_timeout_s:
                self._fail(ConnectionTimeout(f"no heartbeat from an autopilot within "
                                             f"{self.cfg.connect_timeout_s:g} s"))
            return
        if (self._wall_status is not None and not loop_was_late and self.phase is not Phase.DONE
                and wall - self._wall_status > self.cfg.heartbeat_timeout_s):
            self._fail(LinkLost(f"autopilot heartbeat lost for {wall - self._wall_status:.1f} s "
                                f"(limit {self.cfg.heartbeat_timeout_s:g} s)"))
            return
        for pend in self.commands.poll(wall):
            if self.phase in (Phase.EXITING, Phase.SAFETY_HOLD, Phase.DONE):
                self.say(f"warning: no acknowledgement for {pend.command.name}")
            elif pend.command.kind is CommandKind.STREAM_RATE:
                self._warn("stream", f"no acknowledgement for {pend.command.name}", wall)
                self._next_stream(wall)
            else:
                self._fail(CommandTimeout(pend.command, pend.tries, self.cfg.command_timeout_s))
        if self.phase is Phase.SAFETY_HOLD and not self.commands.busy("mode"):
            self.finish(f"safety hold ({self.hold_reason})", wall)  # HOLD answered: the run is over
            return
        if self.flying and not loop_was_late:
            # a stalled event loop is not stale telemetry: only judge after a punctual tick
            att_lim = self._wall_limit(self.cfg.attitude_timeout_s)
            pos_lim = self._wall_limit(self.cfg.position_timeout_s)
            if self._wall_att is not None and wall - self._wall_att > att_lim:
                self._enter_safety_hold(f"no attitude sample for {wall - self._wall_att:.2f} s", wall)
            elif self._wall_pos is not None and wall - self._wall_pos > pos_lim:
                self._enter_safety_hold(f"no position sample for {wall - self._wall_pos:.2f} s", wall)

    # ------------------------------------------------------------------ receive
    def handle(self, sample, wall: float) -> None:
        """Process one sample from the autopilot (in arrival order)."""
        self._wall = wall
        kind = type(sample)
        if kind is AttitudeSample:
            self._on_attitude(sample, wall)
        elif kind is PositionSample:
            self._on_position(sample, wall)
        elif kind is VehicleStatus:
            self._on_status(sample, wall)
        elif kind is CommandAck:
            self._on_ack(sample, wall)
        elif kind is LandedState:
            self.ap_landed = bool(sample.landed)
        elif kind is StatusText:
            self.counters["statustext"] += 1
            self._warn("statustext", f"autopilot: {sample.text}", wall, prefix="", burst=5)
        elif kind is ActuatorStatus:
            self.counters["actuator_status"] += 1

    def _on_status(self, st: VehicleStatus, wall: float) -> None:
        first = self._wall_status is None
        self._wall_status = wall
        if self.target_system is None:
            self.target_system = st.system_id
        if not first:
            if self.flying and not st.offboard and self.ap_offboard:
                self.counters["offboard_left"] += 1
                self.say(f"warning: autopilot left OFFBOARD (now {st.mode})")
            if self.flying and self.ap_armed and not st.armed:
                self.say("warning: autopilot disarmed")
        self.ap_armed, self.ap_offboard, self.ap_mode = bool(st.armed), bool(st.offboard), st.mode
        if first:
            self.say(f"autopilot system {st.system_id} found (mode {st.mode}, "
                     f"{'armed' if st.armed else 'disarmed'})")
            if self.phase is Phase.CONNECTING:
                self._configure(wall)
        self._update_flight_state()

    def _configure(self, wall: float) -> None:
        self._to(Phase.CONFIGURING)
        # one stream request at a time (an autopilot acknowledges by command id)
        self._streams_left = deque([("attitude", self.cfg.inner_hz), ("position", self.cfg.outer_hz),
                                    ("landed", DEFAULT_STATE_HZ)])
        self._next_stream(wall)

    def _next_stream(self, wall: float) -> None:
        if self._streams_left:
            stream, hz = self._streams_left.popleft()
            self.command(Command(CommandKind.STREAM_RATE, stream=stream, hz=hz), wall,
                         on_ok=lambda: self._next_stream(self._wall))
        elif self.phase is Phase.CONFIGURING:
            self._to(Phase.STREAMING, "streams configured; streaming setpoints")

    # ------------------------------------------------------------------ telemetry
    def _on_position(self, s: PositionSample, wall: float) -> None:
        t = s.t_us / 1e6
        verdict = self.gate.position(s.pos, s.vel, t, wall)
        if verdict is RESET:
            self._clock_reset(wall)
        elif verdict is not NEW:
            return  # rejected, old or an outlier: moves neither the clock nor the staleness timers
        self._wall_pos = wall
        self._pos[:] = s.pos
        self._vel[:] = s.vel
        if not self.flying:
            return
        if self._t0_pending and self.phase is Phase.FLYING:
            self._retarget_from_here(t)  # reference time zero = this sample (= the SITL's scenario t = 0)
            self._t0_pending = False
            self._wall_t0 = wall
            p, _, _, _ = self._traj.at(self._traj.takeoff_s)
            self.say(f"flying: climb to {np.round(p, 2).tolist()} (NED, m) in {self._traj.takeoff_s:g} s")
        self._pos_pending = True  # the outer loop runs at the next attitude sample, with its attitude

    def _clock_reset(self, wall: float) -> None:
        """The autopilot rebooted: start over on its new clock; in flight the vehicle state is no longer
        trusted (safety hold)."""
        if self.flying:
            self._enter_safety_hold("autopilot clock reset", wall)

    def _outer(self, t: float) -> None:
        """The position loop on the latest position sample (time ``t``) and the latest attitude."""
        p, v, a, yaw = self._traj.at(t - self._t0) if self.phase is Phase.FLYING else self._ref
        self._ref = (p, v, a, yaw)
        self.ctrl.set_reference(p, v, a, yaw)
        if not self.ctrl.update_outer(t, self._pos, self._vel, self._q):
            self.counters["ctrl_rejected_outer"] += 1
        self._outer_done = True
        self._log_row(t)

    def _on_attitude(self, s: AttitudeSample, wall: float) -> None:
        t = s.t_us / 1e6
        if self.phase in _NO_SAMPLES:
            return
        verdict = self.gate.attitude(s.q, s.omega, t, wall)
        if verdict is INVALID:
            # keep the stream (and a lockstep peer) going with the previous command: once per sample time
            if self._t_answered is None or t > self._t_answered:
                self._answer(s.t_us, self._cmd_sent, t, wall)
            return
        if verdict is RESET:
            self._clock_reset(wall)
        elif verdict is not NEW:
            return
        self._wall_att = wall
        if self._t_first is None:
            self._t_first = t
            self._wall_first = wall
            self._next_estimates_t = t
        self._q[:] = s.q
        self._w[:] = s.omega
        self._handshake(t, wall)
        if self.error is not None or self.done_reason is not None or self.phase in _NO_SETPOINTS:
            return  # no more motor commands
        if self.flying:
            t_pos = self.gate.t_pos if self.gate.t_pos is not None else self._t_fly
            if t - t_pos > self.cfg.position_timeout_s:
                self._enter_safety_hold(f"position {t - t_pos:.3f} s older than attitude", wall)
                return
            self._check_gap(t, wall)
            # one control tick in the in-process simulator's order: landed flag, outer loop on a
            # new position sample (same instant when the streams are commensurate), inner loop
            self.ctrl.set_landed(self.ap_landed)
            if self._pos_pending and self._traj is not None:
                self._pos_pending = False
                self._outer(self.gate.t_pos)
        if self.flying and self._outer_done:
            _, cmd = self.ctrl.update_inner(t, self._q, self._w)
            self._cmd[:] = cmd
            if getattr(self.ctrl, "rotor_lost", 0) != self._rotor_lost:  # a controller without the detector: 0
                self._rotor_loss_changed(t)
            if self.rates_output:
                self._rt = rates_thrust(self.ctrl)
        else:
            self._cmd[:] = 0.0  # idle: streaming before/without flight
            self._rt = ((0.0, 0.0, 0.0), 0.0)
        self._answer(s.t_us, self._cmd, t, wall)
        if self.cfg.estimates_hz > 0.0 and self.flying and t >= self._next_estimates_t:
            self._next_estimates_t = t + 1.0 / self.cfg.estimates_hz
            self._publish_estimates(s.t_us)
        if self.cfg.duration_s > 0.0 and t - self._t_first >= self.cfg.duration_s:
            self.finish("duration reached", wall)
        elif (self.cfg.flight_duration_s > 0.0 and self.flying and not self._t0_pending
              and t - self._t0 >= self.cfg.flight_duration_s - 1e-9):
            self.finish("flight duration reached", wall)

    def _check_gap(self, t: float, wall: float) -> None:
        """Freeze adaptation after a setpoint gap (the autopilot flew without our commands)."""
        if self._t_answered is not None:
            gap_msg = t - self._t_answered
            gap_wall = wall - self._wall_answered
            if gap_msg > self.cfg.setpoint_gap_s or gap_wall > self._wall_limit(self.cfg.setpoint_gap_s):
                self.counters["setpoint_gaps"] += 1
                self._warn("gap", f"{max(gap_msg, gap_wall) * 1e3:.0f} ms without setpoints: the autopilot "
                                  f"flew on its own, adaptation frozen for {self.cfg.gap_recovery_s:g} s", wall)
                self._gap_until = t + self.cfg.gap_recovery_s
                self._set_frozen("gap", True)
                return
        if self._gap_until is not None and t >= self._gap_until:
            self._gap_until = None
            self._set_frozen("gap", False)

    def _answer(self, t_us: int, cmd, t: float, wall: float) -> None:
        if self.phase in _NO_SETPOINTS:
            self.counters["setpoints_withheld"] += 1
            return
        if self.rates_output:
            rates, thrust = self._rt
            self.outbox.append(RatesThrustCommand(t_us, rates, thrust))
        else:
            self.outbox.append(MotorCommand(t_us, tuple(cmd[:4].tolist())))
        self._cmd_sent[:] = cmd
        self._t_answered = t
        self._wall_answered = wall
        self.counters["setpoints"] += 1

    # ------------------------------------------------------------------ handshake and flight
    def _handshake(self, t: float, wall: float) -> None:
        if self._stream_since is None:
            self._stream_since = t
        streamed = t - self._stream_since >= self.cfg.stream_before_offboard_s
        if self.phase is Phase.STREAMING and self.cfg.offboard and streamed:
            if self.ap_offboard:
                self._offboard_ok(wall)
            else:
                self._to(Phase.OFFBOARD_WAIT)
                self._mode_tries = 0
                self._request_offboard(wall)
        elif (self.phase is Phase.OFFBOARD_WAIT and self._retry_mode_at is not None
              and t >= self._retry_mode_at):
            self._retry_mode_at = None
            self._request_offboard(wall, tries=self._mode_tries + 1)

    def _request_offboard(self, wall: float, tries: int = 1) -> None:
        self.command(Command(CommandKind.OFFBOARD, attempt=tries), wall, on_ok=lambda: self._offboard_ok(self._wall))

    def _offboard_ok(self, wall: float) -> None:
        if self.phase not in (Phase.STREAMING, Phase.OFFBOARD_WAIT):
            return
        self.ap_offboard = True
        self.say("autopilot in OFFBOARD")
        if self.cfg.arm and not self.ap_armed:
            self._to(Phase.ARM_WAIT)
            self.command(Command(CommandKind.ARM), wall, on_ok=self._armed_ok)
        else:
            self._to(Phase.READY)
            self._update_flight_state()

    def _armed_ok(self) -> None:
        if self.phase is not Phase.ARM_WAIT:
            return
        self.ap_armed = True
        self._to(Phase.READY, "armed")
        self._update_flight_state()

    def _update_flight_state(self) -> None:
        """Fly while armed in OFFBOARD; pause (hold here, adaptation frozen) otherwise."""
        ph = self.phase
        if ph in (Phase.CONNECTING, Phase.CONFIGURING, Phase.SAFETY_HOLD, Phase.EXITING, Phase.DONE):
            return
        if (ph is Phase.STREAMING and self.cfg.arm and not self.ap_armed and self.ap_offboard
                and not self.commands.busy("arm")):
            self._to(Phase.ARM_WAIT)  # an operator chose OFFBOARD; we were asked to arm
            self.command(Command(CommandKind.ARM), self._wall, on_ok=self._armed_ok)
            return
        engaged = self.ap_armed and self.ap_offboard
        if engaged and ph not in _IN_FLIGHT:
            self._start_flight()
        elif engaged and ph is Phase.PAUSED:
            self._set_frozen("paused", False)
            self._retarget_from_here()
            self._t0_pending = False
            self._to(Phase.FLYING, "OFFBOARD re-engaged: resuming the reference")
        elif not engaged and ph is Phase.FLYING:
            self._set_frozen("paused", True)
            self._ref = (self._pos.copy(), np.zeros(3), np.zeros(3), _euler(self._q)[2])
            self.counters["paused"] += 1
            self._to(Phase.PAUSED, "not armed in OFFBOARD: holding the current position, adaptation frozen")

    def _start_flight(self) -> None:
        self._to(Phase.FLYING)
        self.ctrl.reset()
        self.ctrl.set_armed(True)
        self.ctrl.set_landed(self.ap_landed)
        self._frozen_by.clear()
        self.ctrl.freeze_adaptation(False)
        self._outer_done = False
        self._pos_pending = False
        self._t_fly = self.gate.t_att if self.gate.t_att is not None else 0.0
        # reference time zero: the next position sample (the first instant answered armed, which
        # the SITL also takes as scenario t = 0); provisionally the last attitude sample
        self._t0 = self.gate.t_att if self.gate.t_att is not None else 0.0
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
            t0 = self.gate.t_att if self.gate.t_att is not None else 0.0
        self._t0 = t0

    def _rotor_loss_changed(self, t: float) -> None:
        """A complete rotor loss declared (or the rotor working again): one line, a log event."""
        k = getattr(self.ctrl, "rotor_lost", 0)
        if k:
            text = (f"ROTOR LOSS: rotor {k} lost at t = {t:.3f} s: relaxed-hover failure mode "
                    f"(yaw given up), descending to land")
        else:
            text = f"ROTOR LOSS: rotor {self._rotor_lost} works again at t = {t:.3f} s: normal control"
        self._rotor_lost = k
        self.counters["rotor_loss_events"] = getattr(self.ctrl, "rotor_loss_events", 0)
        self.say(text)
        if self.log is not None:
            self.log.event(text, "CRITICAL" if k else "WARNING")

    def _publish_estimates(self, t_us: int) -> None:
        est = self.ctrl.estimates()
        values = [(f"lam_hat_{i + 1}", est.lambda_hat[i]) for i in range(4)]
        values += [(f"thd_pos_{a}", est.theta_d_pos_n[i]) for i, a in enumerate("ned")]
        values += [(f"thd_att_{a}", est.theta_d_att_n_m[i]) for i, a in enumerate("xyz")]
        values += [(f"e_pos_{a}", est.e_pos_m_s[i]) for i, a in enumerate("ned")]
        values += [(f"e_att_{a}", est.e_att_rad_s[i]) for i, a in enumerate("xyz")]
        coll = getattr(est, "collective_hat", None)   # collective + pattern form, where the controller has it
        if coll is not None:
            values.append(("lam_coll", coll))
        pattern = getattr(est, "pattern_hat", None)
        if pattern is not None:
            values += [(f"lam_pat_{i + 1}", pattern[i]) for i in range(len(pattern))]
        if hasattr(est, "rotor_lost"):   # complete rotor loss, where the controller has the detector
            values += [("rotor_lost", est.rotor_lost), ("fail_mode", float(est.failure_mode)),
                       ("spin_rate", est.spin_rate_rad_s)]
        self.outbox.append(EstimateValues(t_us, tuple((n, float(v)) for n, v in values)))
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
               "armed": self.ap_armed, "offboard": self.ap_offboard, "flying": self.flying,
               "safety_hold": self.safety_hold, "adaptation_frozen": bool(self._frozen_by),
               "rejected": self.counters["rejected_nonfinite"] + self.counters["rejected_range"]}
        thrust = self.ctrl.thrust_n
        for i in range(4):
            row[f"thrust_cmd_{i + 1}"] = thrust[i]
            row[f"lambda_hat_{i + 1}"] = est.lambda_hat[i]
            row[f"motor_cmd_{i + 1}"] = self._cmd_sent[i]
        row["collective_hat"] = est.collective_hat
        for i, p in enumerate(est.pattern_hat):
            row[f"pattern_hat_{i + 1}"] = p
        for i, a in enumerate("ned"):
            row[f"theta_d_pos_{a}"] = est.theta_d_pos_n[i]
            row[f"e_pos_{a}"] = est.e_pos_m_s[i]
        for i, a in enumerate("xyz"):
            row[f"theta_d_att_{a}"] = est.theta_d_att_n_m[i]
            row[f"e_att_{a}"] = est.e_att_rad_s[i]
            row[f"omega_{a}"] = self._w[i]
        for i, a in enumerate("wxyz"):
            row[f"q{a}"] = self._q[i]
        row["saturated"] = float(self.ctrl.saturated) if hasattr(self.ctrl, "saturated") else math.nan
        row["rotor_lost"] = getattr(est, "rotor_lost", math.nan)
        row["failure_mode"] = float(getattr(est, "failure_mode", math.nan))
        row["spin_rate"] = getattr(est, "spin_rate_rad_s", math.nan)
        for i, a in enumerate("xyz"):
            row[f"rate_{a}"] = self._w[i]
        self.log.write(row)

    # ------------------------------------------------------------------ safety and exit
    def _enter_safety_hold(self, why: str, wall: float) -> None:
        if self.safety_hold or self.phase not in _IN_FLIGHT:
            return
        self.hold_reason = why
        self.counters["safety_holds"] += 1
        self._set_frozen("hold", True)
        self._to(Phase.SAFETY_HOLD, f"SAFETY: {why}: adaptation frozen, motor setpoints stopped, "
                                    f"asking the autopilot to HOLD")
        self.command(Command(CommandKind.HOLD), wall)

    def finish(self, reason: str, wall: float) -> None:
        """End the run: ask the autopilot to land/hold (if flying), stop streaming."""
        if self.done_reason is not None:
            return
        self.done_reason = reason
        if self.flying and self.ap_armed and self.cfg.on_exit != "none":
            kind = CommandKind.LAND if self.cfg.on_exit == "land" else CommandKind.HOLD
            self.command(Command(kind), wall)
        if self.phase is not Phase.DONE:
            self._to(Phase.EXITING, f"stopping: {reason}")

    def close(self) -> None:
        """The run is over (the shell closed the link)."""
        self._to(Phase.DONE)

    @property
    def exit_commands_pending(self) -> bool:
        return self.commands.busy("mode")

    def summary(self) -> dict:
        """What :class:`RunResult` reports about the run (no private state needed outside)."""
        out = {"reason": self.done_reason or "stopped", "flew": self.flew, "safety_hold": self.safety_hold,
               "hold_reason": self.hold_reason, "counters": Counter(self.counters), "output": self.cfg.output,
               "layers": layers_for(self.cfg.output)}
        if self._t_first is not None:
            out.update(sim_span_s=self.gate.t_att - self._t_first if self.gate.t_att is not None else 0.0,
                       wall_span_s=(self._wall_att or self._wall_first) - self._wall_first)
        if self.flew and self._wall_t0 is not None and self.gate.t_att is not None:
            out.update(flight_sim_s=self.gate.t_att - self._t0, flight_wall_s=self._wall_att - self._wall_t0,
                       t0_s=self._t0)
        if self.flew:
            try:
                out["estimates"] = self.ctrl.estimates().as_dict()
            except AttributeError:
                pass
        return out


# --------------------------------------------------------------------------- the asyncio shell
class Companion:
    """Run a :class:`CompanionCore` over an :class:`~pmrac_mav.link.autopilot.AutopilotLink` (or a bare
    MAVLink :class:`~pmrac_mav.link.transport.Transport`, wrapped in a ``MavlinkAutopilot``).

    ``await Companion(...).run()`` returns a :class:`RunResult` or raises a
    :class:`CompanionError`; :meth:`stop` (also wired to SIGINT/SIGTERM with
    ``handle_signals=True``) ends it cleanly: exit command, logs flushed,
    tasks cancelled and awaited, link closed.
    """

    def __init__(self, link: AutopilotLink | Transport, core: CompanionCore, *, handle_signals: bool = False,
                 exit_wait_s: float = 2.0):
        if isinstance(link, Transport):
            cfg = core.cfg
            link = MavlinkAutopilot(link, system_id=cfg.system_id, component_id=cfg.component_id,
                                    target_system=cfg.target_system, actuator_group=cfg.actuator_group,
                                    actuator_range=cfg.actuator_range)
        self.link = link
        self.transport = getattr(link, "transport", None)
        link.counters = core.counters  # one set of counters for the run
        self.core = core
        self.handle_signals = handle_signals
        self.exit_wait_s = exit_wait_s
        self.latency_s: deque = deque(maxlen=200_000)
        self._done: asyncio.Future | None = None
        self._stop_reason: str | None = None

    def stop(self, reason: str = "stopped") -> None:
        """Request a clean stop (safe from a signal handler)."""
        if self._stop_reason is None:
            self._stop_reason = reason
        if self._done is not None and not self._done.done():
            self._done.set_result(None)

    def _flush(self) -> float | None:
        """Send the outbox in order; returns the ``perf_counter`` just after the first setpoint went out
        (None if there was none), the end of the latency measurement."""
        out = self.core.outbox
        if not out:
            return None
        self.core.outbox = []
        t_sp = None
        send = self.link.send
        for item in out:
            try:
                send(item)
            except TransportClosed:
                return t_sp
            if t_sp is None and type(item) in (MotorCommand, RatesThrustCommand):
                t_sp = time.perf_counter()
        return t_sp

    def _on_sample(self, sample) -> None:
        done = self._done
        if done is None or done.done():
            if sample is not None and self.core.phase is Phase.EXITING:
                try:
                    self.core.handle(sample, time.monotonic())  # acks of the exit command
                except Exception as exc:  # noqa: BLE001 - the run is ending: report, do not raise in the loop
                    self.core.counters["exit_handler_errors"] += 1
                    self.core.say(f"warning: while stopping: {exc}")
                self.core.outbox = [m for m in self.core.outbox if type(m) is Command]
                self._flush()
            return
        if sample is None:
            done.set_exception(TransportClosed("link closed"))
            return
        core = self.core
        try:
            core.handle(sample, time.monotonic())
            if core.outbox:
                t_sp = self._flush()
                if t_sp is not None and type(sample) is AttitudeSample:
                    self.latency_s.append(t_sp - sample.t_rx_s)
        except BaseException as exc:  # noqa: BLE001 - surfaces in run(), not in the event loop's log
            done.set_exception(exc)
            return
        if core.error is not None or core.done_reason is not None:
            done.set_result(None)

    async def _ticker(self) -> None:
        core = self.core
        while True:
            core.tick(time.monotonic())
            self._flush()
            if (core.error is not None or core.done_reason is not None) and self._done is not None \
                    and not self._done.done():
                self._done.set_result(None)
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
        self._done = loop.create_future()
        if self._stop_reason is not None:
            self._done.set_result(None)
        self.link.set_receiver(self._on_sample)
        ticker = None
        try:
            try:
                await self.link.open()
            except TransportClosed as exc:
                raise ConnectionTimeout(str(exc)) from None
            core.tick(time.monotonic())
            ticker = asyncio.create_task(self._ticker(), name="ticker")
            try:
                await self._done
            except TransportClosed:
                core.finish("link closed", time.monotonic())
            if core.error is None:
                core.finish(self._stop_reason or core.done_reason or "stopped", time.monotonic())
                await self._wait_exit_commands()
        finally:
            if ticker is not None:
                ticker.cancel()
                await asyncio.gather(ticker, return_exceptions=True)
            for sig in installed:
                loop.remove_signal_handler(sig)
            if core.log is not None:
                core.log.close()
            self.link.set_receiver(None)
            await self.link.close()
            if core.phase is not Phase.DONE:
                core.close()
        if core.error is not None:
            raise core.error
        s = core.summary()
        s["latency_s"] = list(self.latency_s)
        return RunResult(**{k: v for k, v in s.items() if k in RunResult.__dataclass_fields__})

    async def _wait_exit_commands(self) -> None:
        """Give the exit command (land/hold) a moment to be acknowledged; no more setpoints."""
        deadline = time.monotonic() + self.exit_wait_s
        core = self.core
        core.outbox = [m for m in core.outbox if type(m) is Command]
        self._flush()
        while core.exit_commands_pending and time.monotonic() < deadline and not self.link.closed:
            await asyncio.sleep(0.01)
            core.tick(time.monotonic())
            core.outbox = [m for m in core.outbox if type(m) is Command]
            self._flush()


def flight_kernels() -> list:
    """Every compiled kernel a flight calls: the controller's steps, the reference trajectory and the
    attitude conversion (for "compiling kernels" notices: ``jit.is_cached`` of each)."""
    from ..core.step import inner_step, outer_step
    from ..model.trajectory import reference_at

    return [inner_step, outer_step, reference_at, quat_to_euler]


def warm_up(controller, reference=None) -> None:
    """Run every kernel a flight needs once (numba compiles or loads its cache), then reset: the
    controller's entry points, the reference trajectory (``reference``: a scenario reference config, or
    None for the default hover) and the attitude conversion. Call it before connecting: compiling after
    arming stalls the companion for seconds (stale telemetry, a safety hold, a failed take-off)."""
    ref = reference or HoverReference(position_ned_m=(0.0, 0.0, -2.0), yaw_deg=0.0, takeoff_s=DEFAULT_TAKEOFF_S)
    traj = Trajectory.from_config(ref, InitialConfig(position_ned_m=(0.0, 0.0, 0.0), yaw_deg=0.0, on_ground=True))
    traj.at(0.5)
    traj.at(traj.takeoff_s + 1.0)
    _euler((1.0, 0.0, 0.0, 0.0))
    q = np.array([1.0, 0.0, 0.0, 0.0])
    controller.set_reference(np.zeros(3), np.zeros(3), np.zeros(3), 0.0)
    controller.update_outer(0.0, np.zeros(3), np.zeros(3), q)
    controller.update_inner(0.004, q, np.zeros(3))
    controller.estimates()
    controller.reset()
    controller.set_armed(False)
