"""The simulated quadrotor as one object: dynamics + motors + wind + sensors (DESIGN §3).

:class:`Plant` is what the MAVLink SITL and the tests drive step by step.
The fast in-process runner may instead call the kernels directly on the
arrays this class holds (``x``, ``prm``, ``work``, ``lam``, ``wind.*``,
``sensors.*``, ``force_ext_ned``, ``torque_ext_frd``), e.g. :func:`advance`.
All arrays are updated in place, never replaced, so references stay valid
(``set_mass`` rewrites ``prm`` in place).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pmrac_mav.config.sensors import SensorsConfig
from pmrac_mav.core.constants import G
from pmrac_mav.jit import kernel

from .dynamics import (
    CRASH_REASONS, PL_GROUND_Z, STATE_SIZE, W_IMPACT, W_IMPACT_MAX, W_RESTING, X_MOTOR, X_POS, X_Q,
    crash_check, make_state, new_work, plant_params, quat_from_yaw, rk4_step,
    specific_force_frd,
)
from .sensors import M_OMEGA, M_POS, M_Q, M_VEL, MEAS_SIZE, SensorModel, history_push
from .wind import WindModel, wind_step

DEFAULT_PHYSICS_RATE_HZ = 1000.0
DEFAULT_MAX_TILT_RAD = math.radians(75.0)
DEFAULT_MAX_TOUCHDOWN_SPEED_M_S = 3.0
DEFAULT_MAX_POS_ERR_M = math.inf


@dataclass(frozen=True)
class Measurement:
    """Sensor outputs (or truth) at time ``t_s``; arrays are private copies."""

    t_s: float
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    q_wxyz: np.ndarray
    omega_frd_rad_s: np.ndarray
    accel_frd_m_s2: np.ndarray  # specific force (accelerometer), hover: (0, 0, -g)


def _measurement(t_s: float, m13: np.ndarray, accel3: np.ndarray) -> Measurement:
    return Measurement(
        t_s=float(t_s),
        pos_ned_m=m13[M_POS:M_POS + 3].copy(),
        vel_ned_m_s=m13[M_VEL:M_VEL + 3].copy(),
        q_wxyz=m13[M_Q:M_Q + 4].copy(),
        omega_frd_rad_s=m13[M_OMEGA:M_OMEGA + 3].copy(),
        accel_frd_m_s2=np.array(accel3, dtype=float),
    )


@kernel
def advance(x, cmd, lam, lam_target, lam_rate, wind_state, wind_prm, wind_noise, wind_row0, wind_ned,
            force_ext_ned, torque_ext_frd, prm, work, step0, dt, n, hist_t, hist_x, hist_head, accel3):
    """Advance the plant ``n`` physics steps holding ``cmd``; returns the last contact flag.

    Per step k (time ``t = (step0 + k) dt``): efficiency ramps move ``lam``
    toward ``lam_target`` at ``lam_rate`` (1/s, 0 = no ramp); the wind is
    stepped with noise row ``wind_row0 + k``; one :func:`rk4_step`; the running
    max touchdown speed goes to ``work[W_IMPACT_MAX]``; the specific force to
    ``accel3``; the truth at ``t + dt`` into the sensor history.
    """
    contact = 0
    nr = lam.shape[0]
    for k in range(n):
        t = (step0 + k) * dt
        for j in range(nr):
            rate = lam_rate[j]
            if rate > 0.0:
                d = lam_target[j] - lam[j]
                st = rate * dt
                if abs(d) <= st:
                    lam[j] = lam_target[j]
                    lam_rate[j] = 0.0
                elif d > 0.0:
                    lam[j] += st
                else:
                    lam[j] -= st
        wind_step(wind_state, wind_prm, wind_noise[wind_row0 + k], t, dt, wind_ned)
        contact = rk4_step(x, cmd, lam, wind_ned, force_ext_ned, torque_ext_frd, prm, dt, work)
        if work[W_IMPACT] > work[W_IMPACT_MAX]:
            work[W_IMPACT_MAX] = work[W_IMPACT]
        specific_force_frd(x, lam, wind_ned, force_ext_ned, prm, work[W_RESTING], accel3)
        history_push(hist_t, hist_x, hist_head, (step0 + k + 1) * dt, x, accel3)
    return contact


def _finite_vec(value, n: int, name: str) -> np.ndarray:
    v = np.asarray(value, dtype=float).reshape(-1)
    if v.shape != (n,):
        raise ValueError(f"{name} must have {n} values, got {v.shape[0]}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be finite, got {v.tolist()}")
    return v


class Plant:
    """Simulated quadrotor (DESIGN §3), stepped at a fixed physics rate.

    Rotor indices in this API are 0-based (rotor 1 = index 0).  ``sensors=None``
    uses the project's default sensor noise (``SensorsConfig()``); pass
    ``SensorsConfig(enabled=False)`` for perfect measurements.  The seed
    drives two independent generators (wind, sensors) spawned from one
    ``numpy.random.SeedSequence``.
    """

    def __init__(self, vehicle, *, physics_rate_hz: float = DEFAULT_PHYSICS_RATE_HZ,
                 sensors: SensorsConfig | None = None, seed: int = 0, ground_z_m: float = 0.0,
                 initial_pos_ned=(0.0, 0.0, 0.0), initial_yaw_rad: float = 0.0):
        if not (math.isfinite(physics_rate_hz) and physics_rate_hz > 0.0):
            raise ValueError(f"physics_rate_hz must be > 0, got {physics_rate_hz!r}")
        self.vehicle = vehicle
        self.dt_s = 1.0 / float(physics_rate_hz)
        self.seed = int(seed)
        self.ground_z_m = float(ground_z_m)
        wind_seq, sens_seq = np.random.SeedSequence(self.seed).spawn(2)
        self.prm = plant_params(vehicle, self.ground_z_m)
        self.x = np.zeros(STATE_SIZE)
        self.work = new_work()
        self.n_rotors = nr = vehicle.n_rotors
        self.lam = np.ones(nr)
        self.lam_target = np.ones(nr)
        self.lam_rate = np.zeros(nr)
        self.cmd = np.zeros(nr)
        self.force_ext_ned = np.zeros(3)
        self.torque_ext_frd = np.zeros(3)
        self.accel_frd = np.zeros(3)
        self.wind = WindModel(np.random.default_rng(wind_seq))
        self.sensors = SensorModel(sensors, np.random.default_rng(sens_seq), dt_s=self.dt_s)
        self.step_count = 0
        self.nonfinite_cmd_count = 0
        self.contact = 0
        self.crashed = False
        self.crash_reason: str | None = None
        self.reset(initial_pos_ned, initial_yaw_rad)

    # --- lifecycle -------------------------------------------------------------------
    def reset(self, pos_ned=(0.0, 0.0, 0.0), yaw_rad: float = 0.0, *, vel_ned_m_s=(0.0, 0.0, 0.0),
              motor_thrust_n=0.0) -> None:
        """Back to t = 0 at ``pos_ned`` (clamped to the ground), level, at rest.

        Keeps the vehicle (including a changed mass) and the wind settings
        (mean, turbulence, gusts; the turbulence state restarts calm);
        restores nominal efficiencies; clears crash state, history, external
        disturbances and the command.  ``motor_thrust_n``
        sets the initial lagged motor thrust (e.g. hover thrust for an
        airborne start; one value for all rotors or one per rotor).
        """
        pos = _finite_vec(pos_ned, 3, "initial position (m)")
        pos[2] = min(pos[2], self.ground_z_m)
        m = np.asarray(motor_thrust_n, dtype=float).reshape(-1)
        motors = _finite_vec(np.full(self.n_rotors, m[0]) if m.size == 1 else m, self.n_rotors,
                             "initial motor thrust (N)")
        self.x[:] = make_state(pos, _finite_vec(vel_ned_m_s, 3, "initial velocity (m/s)"),
                               quat_from_yaw(float(yaw_rad)), (0.0, 0.0, 0.0),
                               np.clip(motors, 0.0, self.vehicle.thrust_max_n))
        self.work[:] = 0.0
        self.lam[:] = 1.0
        self.lam_target[:] = 1.0
        self.lam_rate[:] = 0.0
        self.cmd[:] = 0.0
        self.force_ext_ned[:] = 0.0
        self.torque_ext_frd[:] = 0.0
        self.step_count = 0
        self.crashed = False
        self.crash_reason = None
        self.wind.reset()
        self.contact = 1 if self.x[X_POS + 2] >= self.ground_z_m else 0
        resting = 1.0 if (self.contact and self._vertical_accel() >= 0.0) else 0.0
        self.work[W_RESTING] = resting
        specific_force_frd(self.x, self.lam, self.wind.wind_ned, self.force_ext_ned, self.prm, resting,
                           self.accel_frd)
        self.sensors.reset()
        self.sensors.push(0.0, self.x, self.accel_frd)

    def _vertical_accel(self) -> float:
        tsum = float(np.dot(self.lam, self.x[X_MOTOR:X_MOTOR + self.n_rotors]))
        q = self.x[X_Q:X_Q + 4]
        r22 = 1.0 - 2.0 * (q[1] ** 2 + q[2] ** 2)
        return G - tsum * r22 / self.vehicle.mass_kg + self.force_ext_ned[2] / self.vehicle.mass_kg

    # --- time and stepping -----------------------------------------------------------
    @property
    def t_s(self) -> float:
        return self.step_count * self.dt_s

    def step(self, thrust_cmd_n, n: int = 1) -> None:
        """Advance ``n`` physics steps holding the per-rotor thrust command (N, one per rotor).

        Non-finite entries mean "motor stopped" (0 N) and are counted in
        ``nonfinite_cmd_count``; values are clipped to [0, T_max] by the motors.
        """
        cmd = np.asarray(thrust_cmd_n, dtype=float).reshape(-1)
        if cmd.shape != (self.n_rotors,):
            raise ValueError(f"thrust command must have {self.n_rotors} values (rotors 1..{self.n_rotors}), "
                             f"got {cmd.shape[0]}")
        n = int(n)
        if n < 0:
            raise ValueError(f"step count must be >= 0, got {n}")
        bad = ~np.isfinite(cmd)
        if bad.any():
            self.nonfinite_cmd_count += int(bad.sum())
            cmd = np.where(bad, 0.0, cmd)
        self.cmd[:] = cmd
        w = self.wind
        while n > 0:
            w.ensure_noise(n)
            row0 = int(w.noise_idx[0])
            k = min(n, w.noise.shape[0] - row0)
            self.contact = int(advance(
                self.x, self.cmd, self.lam, self.lam_target, self.lam_rate, w.state, w.prm, w.noise,
                row0, w.wind_ned, self.force_ext_ned, self.torque_ext_frd, self.prm, self.work,
                self.step_count, self.dt_s, k, self.sensors.hist_t, self.sensors.hist_x,
                self.sensors.hist_head, self.accel_frd))
            w.noise_idx[0] = row0 + k
            self.step_count += k
            n -= k

    # --- outputs ---------------------------------------------------------------------
    def measure(self) -> Measurement:
        """Sensor outputs visible at ``t_s`` (noise, bias, rate hold and delay applied)."""
        m13, acc = self.sensors.latest(self.t_s)
        return _measurement(self.t_s, m13, acc)

    def truth(self) -> Measurement:
        """The exact state at ``t_s``."""
        return _measurement(self.t_s, self.x[:MEAS_SIZE], self.accel_frd)

    @property
    def motor_thrust_n(self) -> np.ndarray:
        """Lagged motor thrust (N), before efficiency."""
        return self.x[X_MOTOR:X_MOTOR + self.n_rotors].copy()

    @property
    def applied_thrust_n(self) -> np.ndarray:
        """Thrust actually produced (N): efficiency x motor thrust."""
        return self.lam * self.x[X_MOTOR:X_MOTOR + self.n_rotors]

    @property
    def on_ground(self) -> bool:
        return bool(self.contact)

    @property
    def resting(self) -> bool:
        """On the ground and held by it (thrust does not lift the vehicle)."""
        return bool(self.work[W_RESTING])

    # --- faults ----------------------------------------------------------------------
    @property
    def efficiency(self) -> np.ndarray:
        """True rotor efficiencies lambda (n,), read-only view; use set_efficiency()."""
        v = self.lam.view()
        v.flags.writeable = False
        return v

    def _check_rotor(self, rotor_index0) -> int:
        n = self.n_rotors
        if isinstance(rotor_index0, bool) or int(rotor_index0) != rotor_index0 or not 0 <= rotor_index0 < n:
            raise ValueError(f"rotor index must be 0..{n - 1} (0-based; rotor 1 = 0), got {rotor_index0!r}")
        return int(rotor_index0)

    @staticmethod
    def _check_eff(value) -> float:
        v = float(value)
        if not (math.isfinite(v) and 0.0 <= v <= 1.0):
            raise ValueError(f"rotor efficiency must be in [0, 1] (1 = nominal, 0 = off), got {value!r}")
        return v

    def set_efficiency(self, rotor_index0: int, value: float) -> None:
        """Set rotor efficiency now (cancels a ramp on that rotor)."""
        i = self._check_rotor(rotor_index0)
        v = self._check_eff(value)
        self.lam[i] = v
        self.lam_target[i] = v
        self.lam_rate[i] = 0.0

    def ramp_efficiency(self, rotor_index0: int, value: float, duration_s: float) -> None:
        """Move rotor efficiency linearly to ``value`` over ``duration_s`` starting now."""
        i = self._check_rotor(rotor_index0)
        v = self._check_eff(value)
        if not (math.isfinite(duration_s) and duration_s >= 0.0):
            raise ValueError(f"ramp duration must be >= 0 s, got {duration_s!r}")
        if duration_s == 0.0 or v == self.lam[i]:
            self.set_efficiency(i, v)
            return
        self.lam_target[i] = v
        self.lam_rate[i] = abs(v - self.lam[i]) / duration_s

    # --- environment ----------------------------------------------------------------
    def set_wind(self, mean_ned_m_s=(0.0, 0.0, 0.0), turbulence_m_s=0.0, tau_s=1.0) -> None:
        """Mean wind (NED m/s) and Gauss–Markov turbulence (intensity m/s, time constant s)."""
        self.wind.set_mean(mean_ned_m_s)
        self.wind.set_turbulence(turbulence_m_s, tau_s)

    def add_gust(self, amplitude_ned_m_s, start_s: float, duration_s: float) -> None:
        """A 1-cos gust of peak ``amplitude_ned_m_s`` from ``start_s`` for ``duration_s``."""
        self.wind.add_gust(amplitude_ned_m_s, start_s, duration_s, now_s=self.t_s)

    def set_disturbance(self, force_ned_n=(0.0, 0.0, 0.0), torque_frd_n_m=(0.0, 0.0, 0.0)) -> None:
        """External force d_f (NED, N) and torque d_tau (FRD, N m), held until changed."""
        self.force_ext_ned[:] = _finite_vec(force_ned_n, 3, "external force (N)")
        self.torque_ext_frd[:] = _finite_vec(torque_frd_n_m, 3, "external torque (N m)")

    def set_mass(self, mass_kg: float, inertia_diag=None) -> None:
        """Payload change: new mass (kg) and optionally principal inertia (kg m²); rebuilds prm in place."""
        m = float(mass_kg)
        if not (math.isfinite(m) and m > 0.0):
            raise ValueError(f"mass must be > 0 kg, got {mass_kg!r}")
        changes = {"mass_kg": m}
        if inertia_diag is not None:
            j = _finite_vec(inertia_diag, 3, "inertia (kg m^2)")
            if np.any(j <= 0.0):
                raise ValueError(f"inertia must be > 0 kg m^2, got {j.tolist()}")
            changes["inertia_kg_m2"] = tuple(float(v) for v in j)
        self.vehicle = self.vehicle.with_changes(**changes)
        self.prm[:] = plant_params(self.vehicle, self.prm[PL_GROUND_Z])

    # --- crash -----------------------------------------------------------------------
    def check_crash(self, pos_ref_ned=None, *, max_tilt_rad: float = DEFAULT_MAX_TILT_RAD,
                    max_pos_err_m: float = DEFAULT_MAX_POS_ERR_M,
                    max_touchdown_speed_m_s: float = DEFAULT_MAX_TOUCHDOWN_SPEED_M_S) -> str | None:
        """Check for a crash since the last check; sticky until reset. Returns the reason or None.

        ``pos_ref_ned=None`` disables the position limit.  Never raises on a
        bad state (a non-finite state is a crash).
        """
        ref = np.zeros(3) if pos_ref_ned is None else np.asarray(pos_ref_ned, dtype=float)
        max_err = math.inf if pos_ref_ned is None else float(max_pos_err_m)
        code = int(crash_check(self.x, self.prm, ref, float(max_tilt_rad), max_err,
                               float(max_touchdown_speed_m_s), float(self.work[W_IMPACT_MAX])))
        self.work[W_IMPACT_MAX] = 0.0
        if code != 0 and not self.crashed:
            self.crashed = True
            self.crash_reason = CRASH_REASONS[code]
        return self.crash_reason if self.crashed else None


__all__ = [
    "Plant", "Measurement", "advance", "DEFAULT_PHYSICS_RATE_HZ", "DEFAULT_MAX_TILT_RAD",
    "DEFAULT_MAX_TOUCHDOWN_SPEED_M_S", "DEFAULT_MAX_POS_ERR_M",
]
