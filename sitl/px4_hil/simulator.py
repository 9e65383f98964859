"""The lockstep loop: the plant as PX4's external simulator (TCP, PX4 is the client).

One iteration per 4 ms of simulated time (sample ``k``, plant time
``t = k·4 ms``, PX4 time ``time_usec = 4000·(k + 1)`` µs):

1. the scenario timeline and the injection port act on the plant at ``t``;
2. ``HIL_SENSOR`` (always), ``HIL_GPS`` (every ``gps_every`` samples),
   optionally ``ODOMETRY`` (an external-vision position fix, every
   ``vision_every``) and ``HIL_STATE_QUATERNION`` (every ``state_every``) go
   out in one write;
3. the simulator waits for PX4's ``HIL_ACTUATOR_CONTROLS`` with
   ``time_usec >= `` the sample's (older ones update the command but do not
   release the step). PX4 does not answer the first samples while it boots:
   until the first answer each sample waits only ``boot_wait_s`` (5 ms), then
   steps with the motors stopped; from the first answer on the loop is in
   lockstep and waits up to ``answer_timeout_s`` — no answer by then is an
   error (PX4 frozen or dead), not a silent step. With ``hold_last`` (paced
   runs only) a sample PX4 has not answered by the end of its wall-clock
   slot steps with PX4's last outputs held, as real motors do: PX4 answers
   only when its ``actuator_outputs`` change, and with an offboard
   controller commanding the motors directly (``actuator_motors`` over DDS)
   that is at the controller's rate, not at every sample -- strict lockstep
   would wait for a command that waits for the next sample. PX4 silent for
   ``answer_timeout_s`` is still an error; such a run is not repeatable;
4. ``controls[n]`` (PX4 output n = ``CA_ROTORn``, 0..1) goes to vehicle rotor
   ``rotor_map[n]`` through the vehicle's thrust curve; disarmed
   (``mode & 128 == 0``) means all motors stopped; a non-finite control is a
   stopped motor, an out-of-range one is clamped (both counted);
5. the plant integrates 4 ms (``4 ms · physics_rate_hz`` RK4 steps; the rate
   must divide into 4 ms), then optionally sleeps to hold ``speed`` × real
   time (``speed=None``: as fast as PX4 answers).

The plant's own physics, motor lag, rotor efficiency, wind and gusts and
payload (``sitl.plant``, ``sitl.timeline``) are used unchanged; only the
sensors (:mod:`.sensors`) are specific to this path. Given the same commands
the run is deterministic (seeded noise, fixed sample times); which sample PX4
first answers depends on how fast it boots, so two runs with real PX4 agree
only from then on if PX4 itself behaves the same.

Live injection (:class:`InjectionPort`): a MAVLink endpoint of the plant's
own (``udpout:127.0.0.1:14570`` by default, a separate port from PX4's) with the
SITL's parameters ``SIM_MOTn_EFF``, ``SIM_ENGINE_FAIL``/``SIM_ENGINE_MUL``,
``SIM_WIND_SPD``/``DIR``/``TURB``/``TC`` and ``SYS_FAILURE_EN``, and
``MAV_CMD_INJECT_FAILURE`` motor OFF/OK acting on the plant (PX4 does not see
it, like a real broken propeller). ``pmrac-mav inject --connect
udpin:0.0.0.0:14570 ...`` and ``pmrac-mav profile play --connect ...`` work
against it unchanged (it sends HEARTBEAT with PX4's armed flag and
SYSTEM_TIME on the simulated clock). Everything else (arming, modes,
missions) belongs to PX4's own MAVLink ports.
"""

from __future__ import annotations

import collections
import csv
import errno
import math
import select
import socket
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pmrac_mav.model.effectiveness import command_to_thrust

from ..plant import Plant
from ..timeline import TimelinePlayer
from ..wind import wind_from_speed_dir
from .airframe import rotor_map as default_rotor_map
from .defaults import DEFAULT_INJECT_URL, DEFAULT_PORT  # noqa: F401  (re-exported)
from .messages import ARMED_FLAG, LOCKSTEP_FLAG, M, HilCodec
from .sensors import SAMPLE_PERIOD_US, HilNoise, HilSensors

BOOT_WAIT_S = 0.005
HOLD_MIN_WAIT_S = 0.0005
PACE_SLIP_S = 2 * 0.004
"""Paced runs: a sample more than this behind its wall-clock slot (the simulator's process did not get
the CPU) does not catch up: the pacing clock slips by the lag, so simulated time (and with it PX4's
lockstep clock) stands still while the process was starved. Catching up would step the plant
through the missed samples back to back on PX4's stale outputs -- up to 0.3 s of open-loop flight
measured on the loaded 2-core machine, enough to flip the vehicle."""
DEFAULT_ANSWER_TIMEOUT_S = 10.0
DEFAULT_FIRST_ANSWER_TIMEOUT_S = 120.0
DEFAULT_CONNECT_TIMEOUT_S = 60.0
MAX_BAD_FRAMES_IN_A_ROW = 200
STATE_EVERY = 5          # HIL_STATE_QUATERNION at 50 Hz
LOG_RATE_HZ = 50.0
SAMPLE_S = SAMPLE_PERIOD_US * 1e-6


class HilError(RuntimeError):
    """A failure of the simulator link: one line for the user, exit status 1."""


@dataclass
class HilOptions:
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    speed: float | None = 1.0                  # None: free-running (as fast as PX4 answers)
    duration_s: float = 0.0                    # 0: until stopped or PX4 disconnects
    connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S
    first_answer_timeout_s: float = DEFAULT_FIRST_ANSWER_TIMEOUT_S
    answer_timeout_s: float = DEFAULT_ANSWER_TIMEOUT_S
    boot_wait_s: float = BOOT_WAIT_S
    state_every: int = STATE_EVERY
    log_path: str | None = None
    inject_url: str | None = DEFAULT_INJECT_URL
    timeline_start: str = "arm"                # "arm": first armed answer; "boot": t = 0
    timeline_delay_s: float = 0.0
    hold_last: bool = False                    # paced: step on the wall clock, PX4's last outputs held
    vision_every: int = 0                      # >0: ODOMETRY (external vision position) every N samples

    def __post_init__(self):
        if not (isinstance(self.port, int) and 0 <= self.port <= 65535):   # 0: any free port (tests)
            raise ValueError(f"--px4-port must be 1..65535, got {self.port!r}")
        if self.speed is not None and not (math.isfinite(self.speed) and 0.01 <= self.speed <= 1000.0):
            raise ValueError(f"--speed must be in [0.01, 1000], got {self.speed!r}")
        for name in ("duration_s", "timeline_delay_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be >= 0, got {v!r}")
        for name in ("connect_timeout_s", "first_answer_timeout_s", "answer_timeout_s", "boot_wait_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be > 0, got {v!r}")
        if self.hold_last and self.speed is None:
            raise ValueError("holding PX4's last outputs needs a paced run (a speed), not a free-running one")
        if not (isinstance(self.vision_every, int) and 0 <= self.vision_every <= 250):
            raise ValueError(f"vision odometry every N samples: N must be 0 (off) .. 250, got {self.vision_every!r}")
        if self.timeline_start not in ("arm", "boot"):
            raise ValueError(f"timeline start must be 'arm' or 'boot', got {self.timeline_start!r}")


# --------------------------------------------------------------------------- SITL parameters
@dataclass(frozen=True)
class _Spec:
    kind: str       # "f" REAL32, "i" INT32
    default: float
    lo: float
    hi: float
    doc: str


SIM_PARAMS = {
    "SYS_FAILURE_EN": _Spec("i", 1, 0, 1, "MAV_CMD_INJECT_FAILURE on the plant's motors allowed"),
    "SIM_ENGINE_FAIL": _Spec("i", 0, 0, 15, "bitmask of motors scaled by SIM_ENGINE_MUL (bit 0 = motor 1)"),
    "SIM_ENGINE_MUL": _Spec("f", 1.0, 0.0, 1.0, "thrust multiplier of the masked motors"),
    "SIM_WIND_SPD": _Spec("f", 0.0, 0.0, 50.0, "horizontal mean wind speed (m/s)"),
    "SIM_WIND_DIR": _Spec("f", 0.0, 0.0, 360.0, "direction the wind comes from (deg)"),
    "SIM_WIND_TURB": _Spec("f", 0.0, 0.0, 20.0, "turbulence intensity, 1-sigma (m/s)"),
    "SIM_WIND_TC": _Spec("f", 2.0, 0.01, 600.0, "turbulence time constant (s)"),
    **{f"SIM_MOT{i}_EFF": _Spec("f", 1.0, 0.0, 1.0, f"efficiency of motor {i} (1 nominal, 0 off)")
       for i in range(1, 5)},
}
"""The SITL's fault/wind parameters (same names, ranges and meaning as ``pmrac-mav sitl``);
motor numbers are the vehicle file's."""


def _f2i(v: float) -> int:
    """PX4's bytewise INT32-in-float decoding."""
    return struct.unpack("<i", struct.pack("<f", float(v)))[0]


def _i2f(v: int) -> float:
    return struct.unpack("<f", struct.pack("<i", int(v)))[0]


class SimState:
    """The fault and wind state of the plant: SITL parameters + motors failed OFF."""

    def __init__(self, plant: Plant):
        self.plant = plant
        self.values = {k: s.default for k, s in SIM_PARAMS.items()}
        self.motor_off = [False] * 4
        self.wind_down_m_s = 0.0
        self.apply()

    def set(self, name: str, value) -> bool:
        s = SIM_PARAMS.get(name)
        if s is None:
            return False
        v = float(value)
        if not (math.isfinite(v) and s.lo <= v <= s.hi) or (s.kind == "i" and v != int(v)):
            return False
        self.values[name] = int(v) if s.kind == "i" else v
        self.apply()
        return True

    def apply(self) -> None:
        p, plant = self.values, self.plant
        for i in range(4):
            lam = p[f"SIM_MOT{i + 1}_EFF"]
            if int(p["SIM_ENGINE_FAIL"]) & (1 << i):
                lam *= p["SIM_ENGINE_MUL"]
            if self.motor_off[i]:
                lam = 0.0
            lam = min(max(lam, 0.0), 1.0)
            if plant.efficiency[i] != lam:
                plant.set_efficiency(i, lam)
        plant.set_wind(wind_from_speed_dir(p["SIM_WIND_SPD"], p["SIM_WIND_DIR"], self.wind_down_m_s),
                       turbulence_m_s=p["SIM_WIND_TURB"], tau_s=p["SIM_WIND_TC"])


class _TimelineTarget:
    """What the shared :class:`sitl.timeline.TimelinePlayer` drives here: the SITL parameters
    (so the timeline and live PARAM_SETs act on one state, last writer wins), gusts and payload."""

    def __init__(self, sim: "HilSimulator"):
        self.sim = sim

    @property
    def efficiency(self) -> np.ndarray:
        v = self.sim.state.values
        return np.array([v[f"SIM_MOT{i}_EFF"] for i in range(1, 5)])

    def set_efficiency(self, index0: int, value: float) -> None:
        self.sim.state.values[f"SIM_MOT{index0 + 1}_EFF"] = float(value)
        self.sim.state.apply()

    def set_wind(self, mean_ned_m_s, turbulence_m_s, tau_s) -> None:
        st = self.sim.state
        n, e, d = (float(v) for v in mean_ned_m_s)
        speed = math.hypot(n, e)
        st.values["SIM_WIND_SPD"] = min(speed, 50.0)
        if speed > 0.0:
            st.values["SIM_WIND_DIR"] = math.degrees(math.atan2(-e, -n)) % 360.0
        st.wind_down_m_s = d
        st.values["SIM_WIND_TURB"] = min(float(turbulence_m_s), 20.0)
        st.values["SIM_WIND_TC"] = min(max(float(tau_s), 0.01), 600.0)
        st.apply()

    def add_gust(self, amplitude_ned_m_s, start_s: float, duration_s: float) -> None:
        self.sim.plant.add_gust(amplitude_ned_m_s, self.sim.timeline_origin_s + start_s, duration_s)

    def set_mass(self, mass_kg: float, inertia_diag=None) -> None:
        self.sim.plant.set_mass(mass_kg, inertia_diag)


# --------------------------------------------------------------------------- injection port
class InjectionPort:
    """The plant's own small MAVLink endpoint for live faults and wind (see module docstring)."""

    def __init__(self, url: str, sim: "HilSimulator", system_id: int = 1):
        from pymavlink import mavutil

        try:
            self.conn = mavutil.mavlink_connection(url, source_system=system_id, source_component=1,
                                                   dialect="common", autoreconnect=False)
        except OSError as exc:
            raise HilError(f"injection port {url}: {exc.strerror or exc}") from None
        self.url = url
        self.sim = sim
        self.system_id = system_id
        self._hb_wall = -math.inf
        self._time_next_k = 0
        self.stats = collections.Counter()

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass

    def _send(self, msg) -> None:
        try:
            self.conn.mav.send(msg)
        except OSError:
            self.stats["send_errors"] += 1   # nobody listening yet (ICMP refused): harmless

    def poll(self, k: int, armed: bool) -> None:
        now = time.monotonic()
        if now - self._hb_wall >= 1.0:
            self._hb_wall = now
            base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
            self._send(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, 0,
                                                   M.MAV_STATE_ACTIVE, 3))
        if k >= self._time_next_k:   # SYSTEM_TIME at 5 Hz of simulated time: the vehicle clock for profiles
            self._time_next_k = k + 50
            self._send(M.MAVLink_system_time_message(0, int(round(k * SAMPLE_S * 1000.0))))
        while True:
            try:
                msg = self.conn.recv_msg()
            except (OSError, M.MAVError):
                self.stats["rx_errors"] += 1
                msg = None
            if msg is None:
                return
            self._handle(msg)

    def _value(self, name: str):
        s = SIM_PARAMS[name]
        names = list(SIM_PARAMS)
        v = self.sim.state.values[name]
        wire = _i2f(int(v)) if s.kind == "i" else float(v)
        ptype = M.MAV_PARAM_TYPE_INT32 if s.kind == "i" else M.MAV_PARAM_TYPE_REAL32
        return M.MAVLink_param_value_message(name.encode(), wire, ptype, len(names), names.index(name))

    def _for_me(self, msg) -> bool:
        return getattr(msg, "target_system", 0) in (0, self.system_id)

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        self.stats["rx_" + kind] += 1
        if kind == "PARAM_REQUEST_LIST" and self._for_me(msg):
            for n in SIM_PARAMS:
                self._send(self._value(n))
        elif kind == "PARAM_REQUEST_READ" and self._for_me(msg):
            names = list(SIM_PARAMS)
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
            name = name.rstrip("\x00")
            if 0 <= msg.param_index < len(names):
                name = names[msg.param_index]
            if name in SIM_PARAMS:
                self._send(self._value(name))
        elif kind == "PARAM_SET" and self._for_me(msg):
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
            name = name.rstrip("\x00")
            if name not in SIM_PARAMS:
                self.stats["param_unknown"] += 1
                return
            s = SIM_PARAMS[name]
            value = _f2i(msg.param_value) if (s.kind == "i" and msg.param_type == M.MAV_PARAM_TYPE_INT32) \
                else msg.param_value
            if self.sim.state.set(name, value):
                self.stats["param_set"] += 1
                self.sim.note(f"injection: {name} = {self.sim.state.values[name]:g}")
            else:
                self.stats["param_rejected"] += 1
            self._send(self._value(name))   # the (possibly unchanged) value answers the sender
        elif kind in ("COMMAND_LONG", "COMMAND_INT") and self._for_me(msg):
            result = self._command(msg)
            self._send(M.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                     msg.get_srcComponent()))

    def _command(self, msg) -> int:
        if msg.command != M.MAV_CMD_INJECT_FAILURE:
            return M.MAV_RESULT_UNSUPPORTED     # arming, modes, ...: PX4's own MAVLink ports
        st = self.sim.state
        if not st.values["SYS_FAILURE_EN"]:
            return M.MAV_RESULT_DENIED
        unit, ftype, inst = int(msg.param1), int(msg.param2), int(msg.param3)
        if unit != 101 or ftype not in (0, 1):      # FAILURE_UNIT_SYSTEM_MOTOR; OK / OFF
            return M.MAV_RESULT_UNSUPPORTED
        if not 0 <= inst <= 4:
            return M.MAV_RESULT_DENIED
        for i in (range(4) if inst == 0 else [inst - 1]):
            st.motor_off[i] = ftype == 1
        st.apply()
        self.stats["failures_injected"] += 1
        self.sim.note(f"injection: motor {inst or 'all'} {'off' if ftype == 1 else 'restored'}")
        return M.MAV_RESULT_ACCEPTED


# --------------------------------------------------------------------------- the simulator
TRUTH_LOG_COLUMNS = (["t_s", "px4_time_us", "armed", "pos_n_m", "pos_e_m", "pos_d_m", "vel_n_m_s", "vel_e_m_s",
                      "vel_d_m_s", "qw", "qx", "qy", "qz", "p_rad_s", "q_rad_s", "r_rad_s"]
                     + [f"lambda_{i}" for i in range(1, 5)] + [f"cmd_{i}" for i in range(1, 5)]
                     + [f"thrust_{i}_n" for i in range(1, 5)] + ["wind_n_m_s", "wind_e_m_s", "wind_d_m_s"]
                     + ["scenario_t_s"])
"""Truth log columns: motors in the vehicle file's order (``cmd_i`` = PX4's output after the rotor
map); ``scenario_t_s`` is the scenario timeline's time (NaN before it starts)."""


class HilSimulator:
    """The plant behind PX4's simulator API. ``listen()``, then ``run()`` (blocks); ``stop()`` from
    another thread; ``summary()`` after. Construction does no I/O."""

    def __init__(self, vehicle, *, events=(), physics_rate_hz: float = 1000.0, seed: int = 0,
                 noise: HilNoise | None = None, rotor_map=None, options: HilOptions | None = None,
                 initial_pos_ne=(0.0, 0.0), initial_yaw_rad: float = 0.0, crash=None, log=None):
        self.opt = options or HilOptions()
        n_phys = SAMPLE_S * float(physics_rate_hz)
        if abs(n_phys - round(n_phys)) > 1e-9 or round(n_phys) < 1:
            raise ValueError(f"physics rate {physics_rate_hz:g} Hz does not divide into the 4 ms HIL step")
        self.n_phys = int(round(n_phys))
        self.vehicle = vehicle
        self.plant = Plant(vehicle, physics_rate_hz=physics_rate_hz, seed=seed,
                           initial_pos_ned=(float(initial_pos_ne[0]), float(initial_pos_ne[1]), 0.0),
                           initial_yaw_rad=initial_yaw_rad)
        self.sensors = HilSensors(noise, np.random.default_rng(np.random.SeedSequence([int(seed), 4560])))
        self.rotor_map = tuple(rotor_map) if rotor_map is not None else default_rotor_map(vehicle)
        self.state = SimState(self.plant)
        self.timeline = TimelinePlayer(events, vehicle)
        self._target = _TimelineTarget(self)
        self.crash = crash
        self.say = log or (lambda text: None)
        self.codec = HilCodec()
        self._stop = threading.Event()
        self._server: socket.socket | None = None
        self._sock: socket.socket | None = None
        self.inject: InjectionPort | None = None
        # state
        self.k = 0
        self.armed = False
        self.controls = np.zeros(4)        # last PX4 outputs, PX4 order
        self.motor_cmd = np.zeros(4)       # applied normalised command, vehicle order
        self.engaged = False               # lockstep after PX4's first answer
        self.lockstep_flag: bool | None = None
        self.timeline_start_s: float | None = 0.0 if self.opt.timeline_start == "boot" else None
        self.stats = collections.Counter()
        self.latency_s: list[float] = []
        self.wall_connect = None
        self.wall_engaged = None
        self.k_engaged = None
        self.wall_end = None
        self.crash_reason: str | None = None
        self.first_armed_s: float | None = None
        self.messages: list[str] = []
        self._log_fh = None
        self._log = None
        self._log_every = max(1, int(round(1.0 / (LOG_RATE_HZ * SAMPLE_S))))
        self._rx_buf: collections.deque = collections.deque()
        self.port = self.opt.port
        self._inject_stats: dict = {}
        self.wait_s = 0.0          # wall time spent waiting for PX4's answers (lockstep phase)
        self._wall_answer = None   # wall time of PX4's last HIL_ACTUATOR_CONTROLS
        self.trace: list = []      # (t_s, N, E, D, armed) at LOG_RATE_HZ, truth
        self.pace_late_max_s = 0.0 # paced runs: the largest lag of a sample behind its wall-clock slot
        self.slipped_s = 0.0       # paced runs: wall time the pacing clock slipped (see PACE_SLIP_S)

    # ------------------------------------------------------------------ helpers
    @property
    def t_s(self) -> float:
        return self.k * SAMPLE_S

    @property
    def timeline_origin_s(self) -> float:
        return (self.timeline_start_s or 0.0) + self.opt.timeline_delay_s

    def note(self, text: str) -> None:
        line = f"t={self.t_s:8.3f} s  {text}"
        self.messages.append(line)
        self.say(line)

    def stop(self) -> None:
        self._stop.set()

    # ------------------------------------------------------------------ sockets
    def listen(self) -> int:
        """Bind the TCP server (and the injection port); returns the port (0 in options: any free)."""
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((self.opt.host, self.opt.port))
        except OSError as exc:
            s.close()
            if exc.errno == errno.EADDRINUSE:
                raise HilError(f"{self.opt.host}:{self.opt.port} is already in use (another simulator, "
                               f"or a PX4 instance's simulator port?)") from None
            raise HilError(f"cannot listen on {self.opt.host}:{self.opt.port}: {exc.strerror or exc}") from None
        s.listen(1)
        self._server = s
        self.port = s.getsockname()[1]
        if self.opt.inject_url:
            self.inject = InjectionPort(self.opt.inject_url, self)
        return self.port

    def _accept(self) -> None:
        deadline = time.monotonic() + self.opt.connect_timeout_s
        while not self._stop.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                raise HilError(f"PX4 did not connect to {self.opt.host}:{self.port} within "
                               f"{self.opt.connect_timeout_s:g} s (is PX4 SITL running with PX4_SIM_MODEL=none_iris "
                               f"and this port = 4560 + its instance?)")
            r, _, _ = select.select([self._server], [], [], min(left, 0.2))
            if r:
                sock, addr = self._server.accept()
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._sock = sock
                self.wall_connect = time.monotonic()
                self.note(f"PX4 connected from {addr[0]}:{addr[1]}")
                return

    def close(self) -> None:
        for s in (self._sock, self._server):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        self._sock = self._server = None
        if self.inject is not None:
            self._inject_stats = dict(self.inject.stats)
            self.inject.close()
            self.inject = None
        if self._log_fh is not None:
            try:
                self._log_fh.close()
            except OSError:
                pass
            self._log_fh = None

    # ------------------------------------------------------------------ loop
    def run(self) -> None:
        """Serve PX4 until ``stop()``, ``duration_s`` or PX4 hanging up; raises HilError on link failures."""
        try:
            if self._server is None:
                self.listen()
            if self.opt.log_path:
                path = Path(self.opt.log_path)
                self._log_fh = path.open("w", newline="")
                self._log = csv.writer(self._log_fh)
                self._log.writerow(TRUTH_LOG_COLUMNS)
            self._accept()
            if self._sock is None:
                return
            wall0 = time.monotonic()
            while not self._stop.is_set():
                if self.opt.duration_s and self.t_s >= self.opt.duration_s - 1e-9:
                    break
                if not self._step(wall0):
                    break
        finally:
            self.wall_end = time.monotonic()
            self.close()

    def _step(self, wall0: float) -> bool:
        k = self.k
        t = self.t_s
        plant = self.plant
        self._timeline(t)
        if self.inject is not None:
            self.inject.poll(k, self.armed)
        # --- sensors out
        x = plant.x
        pos, vel, q, omega = x[0:3], x[3:6], x[6:10], x[10:13]
        acc = plant.accel_frd
        t_us = SAMPLE_PERIOD_US * (k + 1)
        vals, fields = self.sensors.hil_sensor(k, pos, q, omega, acc)
        frame = self.codec.hil_sensor(t_us, vals, fields)
        if self.sensors.gps_due(k):
            frame += self.codec.hil_gps(self.sensors.hil_gps(t, pos, vel))
        if self.opt.vision_every and k % self.opt.vision_every == 0:   # after HIL_SENSOR: stamped with t_us
            frame += self.codec.odometry(self.sensors.vision_odometry(t_us, pos))
        if k % self.opt.state_every == 0:
            frame += self.codec.hil_state_quaternion(self.sensors.hil_state(t_us, pos, vel, q, omega, acc))
        if self.opt.speed is not None and self.engaged:   # pacing: simulated time at `speed` x wall
            ahead = (t - self.k_engaged * SAMPLE_S) / self.opt.speed - (time.monotonic() - self.wall_engaged)
            if ahead > 0:
                time.sleep(ahead)
            elif -ahead > PACE_SLIP_S:                   # behind the wall clock (this process starved)
                self.pace_late_max_s = max(self.pace_late_max_s, -ahead)
                self.stats["late_samples"] += 1
                self.slipped_s += -ahead
                self.wall_engaged += -ahead              # slip: no open-loop catch-up
        sent = time.monotonic()
        try:
            self._sock.sendall(frame)
        except OSError as exc:
            self.note(f"PX4 closed the simulator connection ({exc.strerror or exc})")
            self.stats["disconnected"] = 1
            return False
        self.stats["samples"] += 1
        # --- wait for the answer
        answered = self._await(t_us, sent)
        if self.engaged:
            self.wait_s += time.monotonic() - sent
        if answered is None:
            return False
        if answered:
            self.latency_s.append(time.monotonic() - sent)
        # --- apply the outputs
        self._apply_controls()
        plant.step(self._thrust, self.n_phys)
        self.k += 1
        if self.crash is not None and self.crash_reason is None:
            reason = plant.check_crash(None, max_tilt_rad=math.radians(self.crash.max_tilt_deg),
                                       max_touchdown_speed_m_s=self.crash.max_touchdown_speed_m_s)
            if reason:
                self.crash_reason = reason
                self.note(f"plant: crashed ({reason})")
        if self.k % self._log_every == 0:
            self.trace.append((self.t_s, float(plant.x[0]), float(plant.x[1]), float(plant.x[2]), self.armed))
            if self._log is not None:
                self._log_row()
        return True

    def _await(self, t_us: int, sent: float):
        """Read until PX4 answers sample ``t_us``: True answered, False not (boot phase), None: stop."""
        sock = self._sock
        timeout = self.opt.answer_timeout_s if self.engaged else self.opt.boot_wait_s
        deadline = sent + timeout
        hold = self.engaged and self.opt.hold_last
        if hold:   # until the end of this sample's wall-clock slot (pacing), then PX4's last outputs hold
            slot_end = self.wall_engaged + (self.t_s + SAMPLE_S - self.k_engaged * SAMPLE_S) / self.opt.speed
            deadline = max(slot_end, sent + HOLD_MIN_WAIT_S)
        while True:
            for msg in self._drain():
                if msg.get_type() != "HIL_ACTUATOR_CONTROLS":
                    self.stats["rx_" + msg.get_type()] += 1
                    continue
                self.stats["answers"] += 1
                self._wall_answer = time.monotonic()
                self._take_controls(msg)
                if msg.time_usec >= t_us:
                    if not self.engaged:
                        self.engaged = True
                        self.wall_engaged = time.monotonic()
                        self.k_engaged = self.k
                        self.stats["unanswered_boot_samples"] = self.k
                        self.lockstep_flag = bool(msg.flags & LOCKSTEP_FLAG)
                        self.note(f"PX4 answers: lockstep from sample {self.k}"
                                  + ("" if self.lockstep_flag else " (PX4 reports no lockstep scheduler)"))
                    return True
                self.stats["stale_answers"] += 1
            if self.codec.bad_frames - self.stats["bad_frames_seen"] > 0:
                new_bad = self.codec.bad_frames - self.stats["bad_frames_seen"]
                self.stats["bad_frames_seen"] = self.codec.bad_frames
                self.stats["bad_in_a_row"] += new_bad
                if self.stats["bad_in_a_row"] >= MAX_BAD_FRAMES_IN_A_ROW:
                    raise HilError(f"PX4 link: {self.stats['bad_in_a_row']} malformed MAVLink frames in a row "
                                   f"on {self.opt.host}:{self.port} (not PX4's simulator stream?)")
            if self._stop.is_set():
                return None
            now = time.monotonic()
            if now >= deadline:
                if hold and now - (self._wall_answer or self.wall_engaged) < self.opt.answer_timeout_s:
                    self.stats["held_samples"] += 1
                    return False
                if self.engaged:
                    raise HilError(f"PX4 stopped answering: no HIL_ACTUATOR_CONTROLS for "
                                   f"{self.opt.answer_timeout_s:g} s at PX4 time {t_us} us (PX4 frozen or dead)")
                if now - self.wall_connect > self.opt.first_answer_timeout_s:
                    bad = self.codec.bad_frames
                    raise HilError(f"PX4 connected but sent no HIL_ACTUATOR_CONTROLS within "
                                   f"{self.opt.first_answer_timeout_s:g} s "
                                   + (f"({bad} malformed MAVLink frames: not PX4's simulator stream?)" if bad
                                      else "(wrong airframe, or not PX4?)"))
                self.stats["unanswered"] += 1
                return False
            r, _, _ = select.select([sock], [], [], min(deadline - now, 0.5))
            if r:
                try:
                    data = sock.recv(65536)
                except OSError as exc:
                    data = b""
                    self.note(f"PX4 link error: {exc.strerror or exc}")
                if not data:
                    self.note("PX4 closed the simulator connection")
                    self.stats["disconnected"] = 1
                    return None
                self._rx_buf.append(data)

    def _drain(self):
        while self._rx_buf:
            msgs = self.codec.feed(self._rx_buf.popleft())
            if msgs:
                self.stats["bad_in_a_row"] = 0
            yield from msgs

    def _take_controls(self, msg) -> None:
        armed = bool(msg.mode & ARMED_FLAG)
        if armed != self.armed:
            self.armed = armed
            self.note("PX4 armed" if armed else "PX4 disarmed")
            if armed and self.first_armed_s is None:
                self.first_armed_s = self.t_s
                if self.opt.timeline_start == "arm" and self.timeline_start_s is None:
                    self.timeline_start_s = self.t_s
                    if self.timeline.events:
                        self.note(f"scenario timeline t = 0 at arming (+{self.opt.timeline_delay_s:g} s delay)")
        c = self.controls
        for n in range(4):
            v = msg.controls[n]
            if not math.isfinite(v):
                self.stats["nonfinite_controls"] += 1
                v = 0.0
            elif v < -1e-6 or v > 1.0 + 1e-6:
                self.stats["clamped_controls"] += 1
            c[n] = min(max(v, 0.0), 1.0)

    def _apply_controls(self) -> None:
        cmd = self.motor_cmd
        cmd[:] = 0.0
        if self.armed:
            for n, i in enumerate(self.rotor_map):
                cmd[i] = self.controls[n]
        v = self.vehicle
        self._thrust = command_to_thrust(cmd, v.thrust_max_n, v.thrust_curve_factor)

    def _timeline(self, t: float) -> None:
        if self.timeline_start_s is None or not self.timeline.events:
            return
        for ev in self.timeline.apply(self._target, t - self.timeline_origin_s):
            self.stats["events"] += 1
            self.note(f"scenario t={ev.t_s:g} s: {ev.type}")

    def _log_row(self) -> None:
        p = self.plant
        x = p.x
        row = [f"{self.t_s:.4f}", SAMPLE_PERIOD_US * (self.k + 1), int(self.armed)]
        row += [f"{v:.5f}" for v in x[0:13]]
        row += [f"{v:.4f}" for v in p.efficiency]
        row += [f"{v:.4f}" for v in self.motor_cmd]
        row += [f"{v:.4f}" for v in p.applied_thrust_n]
        row += [f"{v:.3f}" for v in p.wind.wind_ned]
        row.append(f"{self.t_s - self.timeline_origin_s:.4f}" if self.timeline_start_s is not None else "nan")
        self._log.writerow(row)

    # ------------------------------------------------------------------ results
    def summary(self) -> dict:
        lat = np.asarray(self.latency_s) * 1e3
        engaged_sim = (self.k - self.k_engaged) * SAMPLE_S if self.k_engaged is not None else 0.0
        engaged_wall = ((self.wall_end or time.monotonic()) - self.wall_engaged) if self.wall_engaged else 0.0
        total_wall = ((self.wall_end or time.monotonic()) - self.wall_connect) if self.wall_connect else 0.0
        return {
            "simulated_s": round(self.t_s, 4),
            "wall_s": round(total_wall, 3),
            "samples": int(self.stats["samples"]),
            "answers": int(self.stats["answers"]),
            "unanswered_boot_samples": int(self.stats["unanswered_boot_samples"] if self.engaged
                                           else self.stats["unanswered"]),
            "lockstep_s": round(engaged_sim, 3),
            "lockstep_realtime_factor": round(engaged_sim / engaged_wall, 3) if engaged_wall > 0 else None,
            "px4_wait_fraction": round(self.wait_s / engaged_wall, 3) if engaged_wall > 0 else None,
            "answer_latency_ms_p50": float(np.percentile(lat, 50)) if lat.size else None,
            "answer_latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
            "px4_lockstep_flag": self.lockstep_flag,
            "first_armed_s": self.first_armed_s,
            "stale_answers": int(self.stats["stale_answers"]),
            "held_samples": int(self.stats["held_samples"]),
            "late_samples": int(self.stats["late_samples"]),
            "pace_late_max_ms": round(self.pace_late_max_s * 1e3, 1) if self.opt.speed is not None else None,
            "pace_slipped_ms": round(self.slipped_s * 1e3, 1) if self.opt.speed is not None else None,
            "malformed_frames": int(self.codec.bad_frames),
            "nonfinite_controls": int(self.stats["nonfinite_controls"]),
            "clamped_controls": int(self.stats["clamped_controls"]),
            "events_applied": int(self.stats["events"]),
            "injections": dict(self.inject.stats) if self.inject is not None else self._inject_stats,
            "crashed": self.crash_reason is not None,
            "crash_reason": self.crash_reason,
            "rotor_map": list(self.rotor_map),
            "final_position_ned_m": [round(float(v), 4) for v in self.plant.x[0:3]],
            "disconnected": bool(self.stats["disconnected"]),
        }


def from_scenario(scenario, *, vehicle=None, seed: int | None = None, noise: HilNoise | None = None,
                  rotor_map=None, options: HilOptions | None = None, log=None) -> HilSimulator:
    """A simulator for a loaded scenario (vehicle, seed, physics rate, timeline, start position/heading).

    The plant always starts on the ground: PX4 takes off itself. A scenario
    that starts in hover gets ``timeline_delay_s`` as given in the options.
    """
    veh = vehicle if vehicle is not None else scenario.vehicle
    ini = scenario.initial
    return HilSimulator(veh, events=scenario.events, physics_rate_hz=scenario.physics_rate_hz,
                        seed=scenario.seed if seed is None else seed, noise=noise, rotor_map=rotor_map,
                        options=options, initial_pos_ne=ini.position_ned_m[:2],
                        initial_yaw_rad=math.radians(ini.yaw_deg), crash=scenario.crash, log=log)
