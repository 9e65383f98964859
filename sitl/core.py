"""The SITL vehicle core: plant, parameters, commander, scenario timeline, truth log.

This is the part of the impersonated autopilot that does not depend on how it
is talked to. A face (the MAVLink endpoint in :mod:`sitl.mavlink_vehicle`, a
DDS participant with PX4's topic names) translates messages into the core's
entry points and reads its state for telemetry:

- inputs: :meth:`VehicleCore.apply_motor_command` (normalised 0..1 per motor,
  NaN = stopped), :meth:`VehicleCore.apply_rates_command` (body rates and
  collective thrust, closed by PX4's rate loop and allocation in
  :mod:`sitl.rate_control`), :meth:`VehicleCore.note_setpoint`, and the commander's entry points
  (:class:`sitl.commander.Commander`: ``arm_disarm``, ``set_mode_command``,
  ``land``, ``takeoff``, ``terminate``) plus :meth:`inject_failure_command`;
- outputs: :meth:`sample` (the sensor outputs at this instant),
  :meth:`truth`, ``motor_cmd``, :meth:`landed_state_now`, :meth:`health`, and
  ``status_sinks`` (callables ``(severity, text)`` for operator messages);
- time: :meth:`boundary` (everything due at the current instant),
  :meth:`next_step` (the next step something is due) and :meth:`plant_step`.

Efficiency of rotor i seen by the plant:
``lambda_i = SIM_MOTi_EFF x (SIM_ENGINE_MUL if bit i-1 of SIM_ENGINE_FAIL) x (0 if failed OFF)``.
The scenario timeline (the shared :class:`sitl.timeline.TimelinePlayer`)
writes ``SIM_MOTi_EFF`` (a ``motor_off`` event sets it to 0 until
``motor_on``) and the wind parameters, so live PARAM_SETs and the timeline act
on one state (last writer wins).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

import numpy as np

from pmrac_mav.core.allocation import thrust_curve
from pmrac_mav.core.mathk import euler
from pmrac_mav.link.transport import AUTOPILOT_COMPONENT_ID, PX4_MODE_OFFBOARD, mavlink
from pmrac_mav.model.effectiveness import command_to_thrust
from pmrac_mav.model.wind import horizontal_wind

from .commander import AUTO_RATE_HZ, Commander
from .params import PARAM_SPECS, Params
from .plant import advance
from .rate_control import RATE_LOOP_HZ, RateController
from .sensors import M_OMEGA
from .streams import PREARM_CHECK, SENSORS
from .timeline import TimelinePlayer
from .truth_log import TruthLog
from .wind import wind_from_speed_dir

M = mavlink

FAILURE_UNIT_SYSTEM_MOTOR = 101
FAILURE_TYPE_OK = 0
FAILURE_TYPE_OFF = 1
"""MAV_CMD_INJECT_FAILURE: FAILURE_UNIT_SYSTEM_MOTOR, FAILURE_TYPE_OK, FAILURE_TYPE_OFF."""

MAX_CHUNK_S = 0.01
"""Longest physics chunk between two checks (failsafes, timeline ramps)."""
LOG_RATE_HZ = 50.0
"""Truth log (``--log``) rate, simulated time."""

_thrust_curve = thrust_curve.py_func  # the curve on Python floats (no numba dispatch per call)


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
        from .streams import STREAMS

        if self.timeline_start not in ("arm", "boot"):
            raise ValueError(f"timeline_start must be 'arm' or 'boot', got {self.timeline_start!r}")
        unknown = set(self.rates_hz) - set(STREAMS)
        if unknown:
            raise ValueError(f"unknown stream(s) {sorted(unknown)}; known: {', '.join(STREAMS)}")


class _TimelineTarget:
    """What :class:`sitl.timeline.TimelinePlayer` drives in the SITL: the parameters.

    The shared player (the same one the in-process simulator uses) sets
    efficiencies and wind; here they land in ``SIM_MOTn_EFF`` / ``SIM_WIND_*``,
    so the scenario timeline and live PARAM_SETs act on one state (last writer
    wins) and a ground station reads the values back. Gusts and payload go to
    the plant (gust start times converted from timeline to plant time).
    """

    def __init__(self, core: "VehicleCore"):
        self.core = core

    @property
    def efficiency(self) -> np.ndarray:
        p = self.core.params
        return np.array([p[f"SIM_MOT{i}_EFF"] for i in range(1, 5)])

    def set_efficiency(self, index0: int, value: float) -> None:
        self.core.params.values[f"SIM_MOT{index0 + 1}_EFF"] = float(value)
        self.core.apply_efficiency()

    def set_wind(self, mean_ned_m_s, turbulence_m_s, tau_s) -> None:
        c = self.core
        c.set_wind_vector(mean_ned_m_s)
        c.params.values["SIM_WIND_TURB"] = min(float(turbulence_m_s), 20.0)
        c.params.values["SIM_WIND_TC"] = min(max(float(tau_s), 0.01), 600.0)
        c.apply_wind()

    def add_gust(self, amplitude_ned_m_s, start_s: float, duration_s: float) -> None:
        c = self.core
        c.plant.add_gust(amplitude_ned_m_s, c.timeline_origin_s() + start_s, duration_s)

    def set_mass(self, mass_kg: float, inertia_diag=None) -> None:
        self.core.plant.set_mass(mass_kg, inertia_diag)


class VehicleCore:
    """Plant + parameters + commander + timeline of one simulated vehicle (module docstring)."""

    def __init__(self, plant, *, options: SitlOptions | None = None, events=(), log=None, stats=None):
        if plant.vehicle.n_rotors != 4:
            raise ValueError(f"the MAVLink/DDS SITL flies quadrotors (PX4 quad-X outputs); vehicle "
                             f"{plant.vehicle.name!r} has {plant.vehicle.n_rotors} rotors (use `pmrac-mav sim`)")
        self.plant = plant
        self.vehicle = plant.vehicle
        self.opt = options or SitlOptions()
        self.params = Params(PARAM_SPECS, self.opt.params)
        self.params.values["MAV_SYS_ID"] = int(self.opt.system_id)   # what the links send (read only)
        self.log = log or (lambda text: None)
        self.stats = stats if stats is not None else collections.Counter()
        self.status_sinks: list = []          # callables (severity, text)
        self.timeline_sinks: list = []        # callables (t, new events) after each timeline tick
        self.dt_s = plant.dt_s
        self._chunk_steps = self._steps(1.0 / MAX_CHUNK_S)
        self._log_steps = self._steps(LOG_RATE_HZ)
        self._log_next_step = 0
        self.truth_log: TruthLog | None = None
        self.motor_cmd = np.zeros(4)          # normalised command actually applied (0 = stopped)
        self.thrust_cmd = np.zeros(4)
        self.motor_off = np.zeros(4, dtype=bool)
        self._wind_down_m_s = 0.0
        self.commander = Commander(self)
        self.commander.auto_steps = self._steps(AUTO_RATE_HZ)
        self.rate_controller = RateController(self.vehicle, self.params)
        self.rates_active = False     # OFFBOARD body-rate setpoints drive the motors (through the rate loop)
        self._rate_steps = self._steps(RATE_LOOP_HZ)
        self._rate_next_step = 0
        self.timeline = TimelinePlayer(events, self.vehicle)
        self._timeline_target = _TimelineTarget(self)
        self.timeline_zero: float | None = 0.0 if self.opt.timeline_start == "boot" else None
        self.timeline_start: float | None = self.timeline_zero
        """Plant time of scenario t = 0 (before the delay): boot, or the first position sample
        emitted after the first arming (see :meth:`timeline_origin_s`)."""
        self._meas_step = -1
        self._meas_cache: tuple = ([], [])
        x0 = plant.truth()
        self._boot_pose = (x0.pos_ned_m.copy(), euler(x0.q_wxyz)[2])
        self._events = events
        self.apply_efficiency()
        self.apply_wind()

    def reboot(self) -> None:
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN on a disarmed vehicle: back to boot (plant at its start
        pose at rest, t = 0, crash and injected failures cleared, commander in HOLD, the scenario
        timeline from its start). Parameters keep their values (PX4 keeps them across a reboot);
        the truth log goes on with t_s restarting at 0, as the autopilot's boot time does."""
        pos, yaw = self._boot_pose
        self.plant.reset(pos, yaw)
        self.motor_cmd[:] = 0.0
        self.thrust_cmd[:] = 0.0
        self.motor_off[:] = False
        auto_steps = self.commander.auto_steps
        self.commander = Commander(self)
        self.commander.auto_steps = auto_steps
        self.timeline = TimelinePlayer(self._events, self.vehicle)
        self.timeline_zero = 0.0 if self.opt.timeline_start == "boot" else None
        self.timeline_start = self.timeline_zero
        self._log_next_step = 0
        self.rates_active = False
        self._meas_step = -1
        self.apply_efficiency()
        self.apply_wind()
        self.stats["reboots"] += 1

    def _steps(self, rate_hz: float) -> int:
        return max(1, int(round(1.0 / (rate_hz * self.dt_s))))

    @property
    def t_s(self) -> float:
        return self.plant.t_s

    # ------------------------------------------------------------------ operator messages
    def status(self, severity: int, text: str) -> None:
        self.log(f"t={self.plant.t_s:8.3f} s  {text}")
        for sink in self.status_sinks:
            sink(severity, text)

    # ------------------------------------------------------------------ state for telemetry
    def sample(self) -> tuple[list, list]:
        """Sensor outputs at the current instant as float lists (measurement (13,): position,
        velocity NED, q [w, x, y, z], body rates FRD; specific force FRD (3,)); computed once
        per instant (sampling again at the same time is idempotent)."""
        step = self.plant.step_count
        if self._meas_step != step:
            m13, acc = self.plant.sensors.latest(self.plant.t_s)
            self._meas_cache = (m13.tolist(), acc.tolist())
            self._meas_step = step
        return self._meas_cache

    def truth(self):
        return self.plant.truth()

    def landed_state_now(self) -> int:
        """The landed state now (MAV_LANDED_STATE), remembered as the last one reported."""
        c = self.commander
        c.landed_state = c.landed_state_now()
        return c.landed_state

    def health(self) -> int:
        """SYS_STATUS health bits: sensors and controllers healthy and the pre-arm check passed
        (what MAVSDK's ``is_armable`` and QGroundControl's "Ready" read), unless crashed (then the
        pre-arm check fails: arming is refused with a STATUSTEXT saying why). The geofence bit
        is healthy although no fence is present (a ground station that reads an absent fence's
        health bit, as MAVProxy does, would report a breach otherwise)."""
        ok = SENSORS & ~PREARM_CHECK if self.plant.crashed else SENSORS
        return ok | M.MAV_SYS_STATUS_GEOFENCE   # no fence (not present): nothing breached

    # ------------------------------------------------------------------ inputs
    def note_setpoint(self, t: float) -> None:
        self.commander.note_setpoint(t)

    def apply_motor_command(self, t: float, controls) -> bool:
        """Per-motor setpoint (4 values, 0..1, NaN = stopped) at plant time ``t``: noted for the
        offboard stream, applied if armed in OFFBOARD. Returns True if applied."""
        c = self.commander
        c.note_setpoint(t)
        if c.armed and c.custom_mode == PX4_MODE_OFFBOARD:
            c.resume_if_stale()
            self.rates_active = False
            self.set_motor_cmd_list(controls)
            self.stats["sp_applied"] += 1
            return True
        self.stats["sp_ignored"] += 1
        return False

    def apply_rates_command(self, t: float, rates_frd, thrust: float) -> bool:
        """Body-rate (rad/s FRD, (3,), finite) and collective-thrust (normalised 0..1) setpoint at
        plant time ``t``: noted for the offboard stream; if armed in OFFBOARD the rate loop flies it
        from now on (at RATE_LOOP_HZ). Returns True if applied."""
        c = self.commander
        c.note_setpoint(t)
        if not (c.armed and c.custom_mode == PX4_MODE_OFFBOARD):
            self.stats["sp_ignored"] += 1
            return False
        c.resume_if_stale()
        if not self.rates_active:
            self.rates_active = True
            self.rate_controller.reset()
            self._rate_next_step = self.plant.step_count
        self.rate_controller.set_setpoint(rates_frd, thrust)
        self.stats["sp_applied"] += 1
        return True

    def _rate_step(self, t: float) -> None:
        m, _ = self.sample()
        self.set_motor_cmd(self.rate_controller.step(t, m[M_OMEGA:M_OMEGA + 3], self.plant.on_ground))

    # ------------------------------------------------------------------ motors
    def set_motor_cmd(self, cmd) -> None:
        c = np.asarray(cmd, dtype=float)
        c = np.where(np.isfinite(c), np.clip(c, 0.0, 1.0), 0.0)
        self.motor_cmd[:] = c
        v = self.vehicle
        self.thrust_cmd[:] = command_to_thrust(c, v.thrust_max_n, v.thrust_curve_factor)
        self.plant.cmd[:] = self.thrust_cmd

    def set_motor_cmd_list(self, cmd) -> None:
        """:meth:`set_motor_cmd` for 4 Python floats (the setpoint path; the thrust curve
        :func:`~pmrac_mav.core.allocation.thrust_curve`, element by element)."""
        v = self.vehicle
        tmax, f = v.thrust_max_n, v.thrust_curve_factor
        c = [min(max(x, 0.0), 1.0) if x == x and abs(x) != math.inf else 0.0 for x in cmd]
        self.motor_cmd[:] = c
        thrust = [_thrust_curve(x, tmax, f) for x in c]
        self.thrust_cmd[:] = thrust
        self.plant.cmd[:] = thrust

    # ------------------------------------------------------------------ faults and environment
    def inject_failure_command(self, unit_value, type_value, instance_value) -> int:
        """MAV_CMD_INJECT_FAILURE (param 1 unit, 2 type, 3 instance) -> MAV_RESULT: motors only
        (FAILURE_UNIT_SYSTEM_MOTOR), types OK and OFF, instance 0 (all) or 1..4; needs
        SYS_FAILURE_EN = 1 (as PX4)."""
        from .commander import as_int

        if not self.params["SYS_FAILURE_EN"]:
            self.status(M.MAV_SEVERITY_WARNING, "failure injection disabled (SYS_FAILURE_EN = 0)")
            return M.MAV_RESULT_DENIED
        unit, ftype, instance = as_int(unit_value, 0, 255), as_int(type_value, 0, 255), as_int(instance_value, 0, 255)
        if unit is None or ftype is None or instance is None:
            return M.MAV_RESULT_DENIED
        if unit != FAILURE_UNIT_SYSTEM_MOTOR or ftype not in (FAILURE_TYPE_OK, FAILURE_TYPE_OFF):
            return M.MAV_RESULT_UNSUPPORTED
        if instance > 4:
            return M.MAV_RESULT_DENIED
        self.inject_motor_failure(instance, ftype == FAILURE_TYPE_OFF)
        return M.MAV_RESULT_ACCEPTED

    def inject_motor_failure(self, instance: int, off: bool) -> None:
        """Motor ``instance`` (1..4, 0 = all) off or restored (MAV_CMD_INJECT_FAILURE)."""
        for i in (range(4) if instance == 0 else [instance - 1]):
            self.motor_off[i] = off
        self.apply_efficiency()
        self.stats["failures_injected"] += 1
        self.status(M.MAV_SEVERITY_WARNING,
                    f"failure injected: motor {instance or 'all'} {'off' if off else 'restored'}")

    def on_param_change(self, name: str) -> None:
        if name.startswith("SIM_MOT") or name.startswith("SIM_ENGINE"):
            self.apply_efficiency()
        elif name.startswith("SIM_WIND"):
            self.apply_wind()

    def apply_efficiency(self) -> None:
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

    def apply_wind(self) -> None:
        p = self.params
        mean = wind_from_speed_dir(p["SIM_WIND_SPD"], p["SIM_WIND_DIR"], self._wind_down_m_s)
        self.plant.set_wind(mean_ned_m_s=mean, turbulence_m_s=p["SIM_WIND_TURB"], tau_s=p["SIM_WIND_TC"])

    def set_wind_vector(self, mean_ned) -> None:
        speed, from_deg = horizontal_wind(mean_ned)
        self.params.values["SIM_WIND_SPD"] = min(speed, 50.0)
        if speed > 1e-9:
            self.params.values["SIM_WIND_DIR"] = from_deg
        self._wind_down_m_s = float(mean_ned[2])

    # ------------------------------------------------------------------ timeline
    def on_arm(self) -> None:
        if self.timeline_zero is None:
            self.timeline_zero = self.plant.t_s

    def timeline_origin_s(self) -> float:
        """Plant time of timeline t = 0, plus the configured delay.

        ``timeline_start = "boot"``: plant t = 0. ``"arm"``: the first
        LOCAL_POSITION_NED emitted after the first arming (ATTITUDE_QUATERNION if
        that stream is off). The samples of that instant are the first a
        controller can answer armed (the ARM acknowledgement follows the samples
        of the instant it was handled at), and the companion starts its reference
        there too (:mod:`pmrac_mav.runtime.companion`), so scenario time, the
        reference and the in-process simulator's t = 0 coincide.
        """
        return (self.timeline_start or 0.0) + self.opt.timeline_delay_s

    def _play_timeline(self, t: float) -> None:
        if self.timeline_start is None or not self.timeline.events:
            return
        new = self.timeline.apply(self._timeline_target, t - self.timeline_origin_s())
        for ev in new:
            self.stats["events"] += 1
            self.status(M.MAV_SEVERITY_NOTICE, f"scenario t={ev.t_s:g}s: {ev.type}")
        for sink in self.timeline_sinks:
            sink(t, new)

    # ------------------------------------------------------------------ time advance
    def open_log(self, path) -> None:
        self.truth_log = TruthLog(path)

    def close(self) -> None:
        if self.truth_log is not None:
            self.truth_log.close()
            self.truth_log = None

    def next_step(self) -> int:
        """The next physics step at which the core has something to do."""
        s = self.plant.step_count
        nxt = s + self._chunk_steps
        c = self.commander
        if c.auto_active and c.auto_next_step < nxt:
            nxt = c.auto_next_step
        if self.truth_log is not None and self._log_next_step < nxt:
            nxt = self._log_next_step
        if self.rates_active and c.offboard_active and self._rate_next_step < nxt:
            nxt = self._rate_next_step
        if not self.timeline.done and self.timeline_start is not None:
            t_ev = self.timeline_origin_s() + self.timeline.events[len(self.timeline.applied)].t_s
            nxt = min(nxt, int(math.ceil(t_ev / self.dt_s - 1e-9)))
        return nxt

    def boundary(self, position_due) -> int | None:
        """Everything the core does at the current instant (timeline, failsafes, crash check,
        built-in control, truth log). ``position_due()`` tells whether the outer loop's sample
        goes out now (the scenario timeline starts there). Returns the new landed state if it
        changed (the faces report it ahead of this instant's samples), else None."""
        t = self.plant.t_s
        step = self.plant.step_count
        if self.timeline_start is None and self.timeline_zero is not None and position_due():
            self.timeline_start = t
            self.log(f"t={t:8.3f} s  scenario timeline t = 0 (first position sample after arming)")
        self._play_timeline(t)
        c = self.commander
        c.check_offboard(t)
        c.check_crash(self.opt.max_tilt_rad, self.opt.max_touchdown_speed_m_s)
        if c.auto_active and step >= c.auto_next_step:
            c.auto_control(t)
            c.auto_next_step = step + c.auto_steps
        if not c.offboard_active:
            self.rates_active = False
        elif self.rates_active and step >= self._rate_next_step:
            self._rate_step(t)
            self._rate_next_step = step + self._rate_steps
        if self.truth_log is not None and step >= self._log_next_step:
            self.truth_log.write(self, t)
            self._log_next_step = step + self._log_steps
        landed = c.landed_state_now()
        if landed != c.landed_state:
            c.landed_state = landed
            return landed
        return None

    def plant_step(self, n: int) -> None:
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
