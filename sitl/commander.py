"""The SITL's commander: flight modes, arming, offboard entry and the offboard-loss failsafe,
the built-in controller's missions (hold, land, take-off), crash and landed state.

It knows nothing about MAVLink framing: its entry points take plain values
and return a ``MAV_RESULT`` code (the same numbers PX4's ``vehicle_command_ack``
uses), and it speaks to operators through ``core.status(severity, text)``.
A face (MAVLink, DDS) translates messages into these calls:

- :meth:`Commander.arm_disarm`, :meth:`set_mode`, :meth:`land`, :meth:`takeoff`,
  :meth:`terminate` (each validates its arguments);
- :meth:`note_setpoint` for every offboard setpoint that arrived (the
  stream that OFFBOARD entry needs and whose loss is the failsafe);
- :meth:`boundary_checks` and :meth:`auto_control` from the core's time advance.

As PX4 does it: OFFBOARD (mode or arming in it) is refused without a recent
setpoint stream (> 2 Hz for :data:`OFFBOARD_MIN_STREAM_S`); when setpoints
stop, after ``SIM_ACT_LOSS_T`` the built-in controller holds the position,
and after ``COM_OF_LOSS_T`` the mode switches to HOLD (``COM_OBL_ACT`` = 1)
for ``SIM_OBL_HOLD_T`` seconds, then LAND, touchdown, disarm.
"""

from __future__ import annotations

import math

import numpy as np

from pmrac_mav.link.transport import (
    PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_AUTO_READY, PX4_AUTO_RTL, PX4_AUTO_TAKEOFF, PX4_MAIN_ALTCTL,
    PX4_MAIN_AUTO, PX4_MAIN_MANUAL, PX4_MAIN_OFFBOARD, PX4_MAIN_POSCTL, PX4_MAIN_STABILIZED, PX4_MODE_HOLD,
    PX4_MODE_LAND, PX4_MODE_OFFBOARD, PX4_MODE_TAKEOFF, mavlink, px4_custom_mode, px4_mode, px4_mode_name,
)
from pmrac_mav.core.mathk import euler
from pmrac_mav.model.effectiveness import thrust_to_command

from .dynamics import CRASH_REASONS, W_IMPACT_MAX, crash_check
from .hold_controller import LAND_SPEED_M_S, TAKEOFF_SPEED_M_S, HoldController

M = mavlink

OFFBOARD_MIN_STREAM_S = 0.5
"""OFFBOARD needs setpoints streaming without a gap longer than OFFBOARD_MAX_GAP_S for this
long. (PX4 documents > 2 Hz for about a second; a client that streams about one second is
always accepted.)"""
OFFBOARD_MAX_GAP_S = 0.5
"""A longer gap breaks the setpoint stream (PX4's > 2 Hz)."""

AUTO_RATE_HZ = 250.0
"""Rate of the built-in hold/land/take-off controller (simulated time)."""

FORCE_MAGIC = 21196.0
"""ARM_DISARM param2: force (PX4)."""

TAKEOFF_REACHED_M = 0.15
"""TAKEOFF switches to HOLD within this distance of the take-off altitude."""


def mode_allowed(main: int, sub: int) -> bool:
    """The PX4 modes this SITL flies (the RC modes are flown as a position hold)."""
    if main == PX4_MAIN_AUTO:
        return sub in (PX4_AUTO_LOITER, PX4_AUTO_LAND, PX4_AUTO_TAKEOFF, PX4_AUTO_RTL, PX4_AUTO_READY)
    return main in (PX4_MAIN_OFFBOARD, PX4_MAIN_POSCTL, PX4_MAIN_ALTCTL, PX4_MAIN_MANUAL, PX4_MAIN_STABILIZED)


def finite(*values) -> bool:
    """True if every value is a finite number."""
    try:
        return all(math.isfinite(v) for v in values)
    except TypeError:
        return False


def as_int(value, lo: int, hi: int) -> int | None:
    """``value`` as an integer in [lo, hi] if it is a finite integral number, else None."""
    if not finite(value) or value != int(value):
        return None
    v = int(value)
    return v if lo <= v <= hi else None


class Commander:
    """Modes, arming and failsafes of one vehicle core (see the module docstring)."""

    def __init__(self, core):
        self.core = core
        self.plant = core.plant
        self.params = core.params
        self.stats = core.stats
        self.hold = HoldController(core.vehicle)
        self.armed = False
        self.custom_mode = PX4_MODE_HOLD
        self.failsafe = False
        self.failsafe_t = 0.0
        self.landed_state = M.MAV_LANDED_STATE_ON_GROUND
        self.act_stale = False     # OFFBOARD, setpoints older than SIM_ACT_LOSS_T: built-in control
        self.crash_reported = False
        self.auto_next_step = 0
        self.auto_steps = 1
        self._auto_target = np.zeros(3)
        self._auto_yaw = 0.0
        self._idle_on_ground = True
        self._landed_since: float | None = None
        self._last_auto_t: float | None = None
        self.last_sp_t: float | None = None
        self._stream_start_t: float | None = None
        self._zero3 = np.zeros(3)

    @property
    def mode_name(self) -> str:
        return px4_mode_name(self.custom_mode)

    @property
    def offboard_active(self) -> bool:
        """Setpoints drive the vehicle now (armed, OFFBOARD, not replaced by the built-in control)."""
        return self.armed and self.custom_mode == PX4_MODE_OFFBOARD and not self.act_stale

    @property
    def auto_active(self) -> bool:
        """The built-in controller flies now."""
        return self.armed and (self.custom_mode != PX4_MODE_OFFBOARD or self.act_stale)

    # ------------------------------------------------------------------ offboard stream
    def note_setpoint(self, t: float) -> None:
        """An offboard setpoint arrived at plant time ``t``."""
        if self.last_sp_t is None or t - self.last_sp_t > OFFBOARD_MAX_GAP_S:
            self._stream_start_t = t
        self.last_sp_t = t

    def resume_if_stale(self) -> None:
        """A setpoint that drives the motors arrived: leave the built-in stand-in control."""
        if self.act_stale:
            self.act_stale = False
            self.core.status(M.MAV_SEVERITY_INFO, "motor setpoints resumed")

    def stream_ok(self, t: float) -> bool:
        if self.last_sp_t is None or self._stream_start_t is None:
            return False
        fresh = t - self.last_sp_t <= min(OFFBOARD_MAX_GAP_S, max(self.params["COM_OF_LOSS_T"], 1e-3))
        return fresh and self.last_sp_t - self._stream_start_t >= OFFBOARD_MIN_STREAM_S - 1e-9

    # ------------------------------------------------------------------ modes
    def set_mode(self, custom_mode: int, reason: str = "") -> None:
        if custom_mode == self.custom_mode:
            return
        old = self.mode_name
        self.custom_mode = custom_mode
        self.stats["mode_changes"] += 1
        if custom_mode != PX4_MODE_OFFBOARD:
            self._enter_auto()
        else:
            self.failsafe = False
        self.core.status(M.MAV_SEVERITY_INFO, f"mode {old} -> {self.mode_name}{': ' + reason if reason else ''}")

    def _enter_auto(self) -> None:
        """Capture the hold point (current position and heading) for the built-in controller."""
        if self.act_stale and self.custom_mode in (PX4_MODE_HOLD, PX4_MODE_LAND):
            self.act_stale = False  # the built-in controller already flies: keep its hold point and state
            return
        self.act_stale = False
        m = self.plant.measure()
        self._auto_target = m.pos_ned_m.copy()
        self._auto_yaw = euler(m.q_wxyz)[2]
        self._idle_on_ground = self.plant.on_ground
        self._landed_since = None
        self._last_auto_t = None
        self.hold.reset()
        self.auto_next_step = self.plant.step_count
        if self.custom_mode == PX4_MODE_TAKEOFF:
            self._auto_target[2] = self.plant.ground_z_m - self.params["MIS_TAKEOFF_ALT"]
            self._idle_on_ground = False

    # ------------------------------------------------------------------ commands (MAV_RESULT)
    def arm_disarm(self, arm_value, force_value):
        if not finite(arm_value) or arm_value not in (0.0, 1.0):
            return M.MAV_RESULT_DENIED
        force = finite(force_value) and abs(force_value - FORCE_MAGIC) < 0.5  # unused params are NaN
        if arm_value == 1.0:
            if self.armed:
                return M.MAV_RESULT_ACCEPTED
            if self.plant.crashed and not force:
                self.core.status(M.MAV_SEVERITY_CRITICAL,
                                 f"arming denied: crashed ({self.plant.crash_reason}); restart the SITL")
                return M.MAV_RESULT_DENIED
            if self.custom_mode == PX4_MODE_OFFBOARD and not self.stream_ok(self.plant.t_s):
                self.core.status(M.MAV_SEVERITY_WARNING, "arming denied: no offboard setpoint stream")
                return M.MAV_RESULT_DENIED
            self.arm()
            return M.MAV_RESULT_ACCEPTED
        if not self.armed:
            return M.MAV_RESULT_ACCEPTED
        if not self.plant.on_ground and not force:
            self.core.status(M.MAV_SEVERITY_WARNING, "disarming denied: not landed")
            return M.MAV_RESULT_DENIED
        self.disarm("command")
        return M.MAV_RESULT_ACCEPTED

    def set_mode_command(self, base_value, main_value, sub_value):
        """DO_SET_MODE with PX4's (base mode, main mode, sub mode)."""
        base = as_int(base_value, 0, 255)
        main = as_int(main_value, 0, 255)
        sub = as_int(sub_value, 0, 255)
        if base is None or main is None or sub is None:
            return M.MAV_RESULT_DENIED
        if not base & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return M.MAV_RESULT_UNSUPPORTED
        if main == PX4_MAIN_AUTO and sub == 0:
            sub = PX4_AUTO_LOITER
        if not mode_allowed(main, sub):
            return M.MAV_RESULT_DENIED
        if main == PX4_MAIN_OFFBOARD and not self.stream_ok(self.plant.t_s):
            self.stats["offboard_refused"] += 1
            self.core.status(M.MAV_SEVERITY_WARNING, "OFFBOARD refused: no recent setpoint stream")
            return M.MAV_RESULT_DENIED
        if main == PX4_MAIN_AUTO and sub == PX4_AUTO_TAKEOFF and not self.armed:
            return M.MAV_RESULT_DENIED
        new = px4_custom_mode(main, sub if main == PX4_MAIN_AUTO else 0)
        if new != self.custom_mode:
            self.failsafe = False
            self.set_mode(new, "commanded")
        return M.MAV_RESULT_ACCEPTED

    def land(self):
        if not self.armed:
            return M.MAV_RESULT_DENIED
        self.set_mode(PX4_MODE_LAND, "NAV_LAND")
        return M.MAV_RESULT_ACCEPTED

    def takeoff(self):
        """NAV_TAKEOFF from the ground to MIS_TAKEOFF_ALT above it (the altitude parameter is not
        used); a vehicle already flying keeps its mode."""
        if not self.armed:
            return M.MAV_RESULT_DENIED
        if not self.plant.on_ground:
            self.core.status(M.MAV_SEVERITY_WARNING, "take-off denied: already flying")
            return M.MAV_RESULT_DENIED
        self.set_mode(PX4_MODE_TAKEOFF, "NAV_TAKEOFF")
        return M.MAV_RESULT_ACCEPTED

    def terminate(self, value: int):
        """DO_FLIGHTTERMINATION: 1 stops the motors at once (disarmed), 0 does nothing."""
        if value not in (0, 1):
            return M.MAV_RESULT_DENIED
        if value == 0:
            return M.MAV_RESULT_ACCEPTED
        self.armed = False
        self.core.set_motor_cmd(np.zeros(4))
        self.core.status(M.MAV_SEVERITY_CRITICAL, "flight termination")
        return M.MAV_RESULT_ACCEPTED

    # ------------------------------------------------------------------ arming
    def arm(self) -> None:
        self.armed = True
        self.stats["arms"] += 1
        self.core.set_motor_cmd(np.zeros(4))
        self.core.on_arm()
        if self.custom_mode != PX4_MODE_OFFBOARD:
            self._enter_auto()
        self.core.status(M.MAV_SEVERITY_INFO, "armed")

    def disarm(self, reason: str) -> None:
        if not self.armed:
            return
        self.armed = False
        self.failsafe = False
        self.act_stale = False
        self.core.set_motor_cmd(np.zeros(4))
        self.core.status(M.MAV_SEVERITY_INFO, f"disarmed ({reason})")

    # ------------------------------------------------------------------ time-driven
    def check_offboard(self, t: float) -> None:
        if self.custom_mode == PX4_MODE_OFFBOARD:
            act_t = self.params["SIM_ACT_LOSS_T"]
            if (self.armed and not self.act_stale and act_t > 0.0 and self.last_sp_t is not None
                    and t - self.last_sp_t > act_t):
                self._enter_auto()  # setpoints stale: stabilise here, do not hold the last command
                self.act_stale = True
                self.stats["actuator_stale"] += 1
                self.core.status(M.MAV_SEVERITY_WARNING, f"motor setpoints stale for > {act_t:g} s: stabilising")
            if self.last_sp_t is None or t - self.last_sp_t > self.params["COM_OF_LOSS_T"]:
                self.stats["offboard_losses"] += 1
                act = self.params["COM_OBL_ACT"]
                self.failsafe = self.armed
                self.failsafe_t = t
                self.set_mode(PX4_MODE_HOLD if act == 1 else PX4_MODE_LAND,
                              f"offboard setpoints lost for > {self.params['COM_OF_LOSS_T']:g} s")
        elif self.failsafe and self.custom_mode == PX4_MODE_HOLD:
            hold_t = self.params["SIM_OBL_HOLD_T"]
            if hold_t > 0.0 and t - self.failsafe_t >= hold_t:
                self.set_mode(PX4_MODE_LAND, "failsafe: hold time over")

    def auto_control(self, t: float) -> None:
        """The built-in controller (hold, land, take-off) at AUTO_RATE_HZ."""
        m = self.plant.measure()
        dt = 1.0 / AUTO_RATE_HZ if self._last_auto_t is None else t - self._last_auto_t
        self._last_auto_t = t
        main, sub = px4_mode(self.custom_mode)
        on_ground = self.plant.on_ground
        landing = main == PX4_MAIN_AUTO and sub in (PX4_AUTO_LAND, PX4_AUTO_RTL)
        if landing and on_ground:
            self.core.set_motor_cmd(np.zeros(4))  # touchdown: spool down, then disarm
            if self._landed_since is None:
                self._landed_since = t
            delay = self.params["COM_DISARM_LAND"]
            if delay >= 0.0 and t - self._landed_since >= delay:
                self.disarm("landed")
            return
        self._landed_since = None
        if self._idle_on_ground and on_ground:
            self.core.set_motor_cmd(np.zeros(4))  # armed on the ground in hold: idle
            return
        self._idle_on_ground = False
        vz = LAND_SPEED_M_S if landing else None
        vmax = TAKEOFF_SPEED_M_S if self.custom_mode == PX4_MODE_TAKEOFF else None
        thrust = self.hold.update(dt, m.pos_ned_m, m.vel_ned_m_s, m.q_wxyz, m.omega_frd_rad_s,
                                  self._auto_target, self._auto_yaw, vz_sp_m_s=vz, vel_max_z_m_s=vmax)
        v = self.core.vehicle
        self.core.set_motor_cmd(thrust_to_command(thrust, v.thrust_max_n, v.thrust_curve_factor))
        if (self.custom_mode == PX4_MODE_TAKEOFF
                and abs(m.pos_ned_m[2] - self._auto_target[2]) < TAKEOFF_REACHED_M):
            self.set_mode(PX4_MODE_HOLD, "take-off altitude reached")

    def check_crash(self, max_tilt_rad: float, max_touchdown_speed_m_s: float) -> None:
        """``Plant.check_crash(None, ...)`` with the compiled check called directly (every instant)."""
        p = self.plant
        code = int(crash_check(p.x, p.prm, self._zero3, max_tilt_rad, math.inf, max_touchdown_speed_m_s,
                               float(p.work[W_IMPACT_MAX])))
        p.work[W_IMPACT_MAX] = 0.0
        if code != 0 and not p.crashed:
            p.crashed = True
            p.crash_reason = CRASH_REASONS[code]
        reason = p.crash_reason if p.crashed else None
        if reason is not None and not self.crash_reported:
            self.crash_reported = True
            self.core.status(M.MAV_SEVERITY_EMERGENCY, f"crash: {reason}")
            self.disarm("crash")

    def landed_state_now(self) -> int:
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
