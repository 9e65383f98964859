"""The SITL autopilot's own flight controller: hold, land and take-off.

This is what the impersonated PX4 flies with when the companion is not in
charge: after an offboard loss (hold, then land), on ``DO_SET_MODE`` hold /
land, ``MAV_CMD_NAV_LAND`` and ``MAV_CMD_NAV_TAKEOFF``. It is deliberately
simple and independent of the companion's controller (an autopilot's
failsafe must not depend on the code it protects): the usual PX4 cascade
with fixed gains for the nominal vehicle and no adaptation.

    position P      v_sp   = sat(K_p (p_sp - p)) (+ a commanded vertical speed)
    velocity PI     a_sp   = K_v (v_sp - v) + K_iv ∫(v_sp - v)
    thrust vector   f      = m (a_sp - g e3),  tilt-limited, T_c = |f| (projected on the body z axis)
    attitude P      w_sp   = 2 K_att sign(q_e.w) q_e.xyz,  q_e = q⁻¹ ⊗ q_d(b3 = -f/|f|, yaw_sp)
    rate PI         tau    = J (K_w (w_sp - w) + K_iw ∫(w_sp - w)) + w × J w
    mixer           T_i    = B_4⁻¹ [T_c; tau], clipped to [0, T_max]

Frames and conventions as everywhere (DESIGN §1): NED world, FRD body,
q = [w, x, y, z] rotating FRD into NED. It runs at the SITL's attitude-sample
rate on the sensor outputs (like PX4 on its estimator output).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pmrac_mav.core.mathk import bodyz_to_attitude, quat_body_z, quat_mul
from pmrac_mav.model.effectiveness import allocation_matrix

from .dynamics import G

LAND_SPEED_M_S = 0.7
"""Descent speed in LAND (PX4 ``MPC_LAND_SPEED`` default)."""

TAKEOFF_SPEED_M_S = 1.0
"""Climb speed limit in TAKEOFF (PX4 ``MPC_TKO_SPEED`` is 1.5 m/s)."""


@dataclass(frozen=True)
class HoldGains:
    """Fixed gains for a ~1 kg quad (PX4 multicopter defaults, rounded)."""

    kp_xy: float = 0.95          # 1/s        MPC_XY_P
    kp_z: float = 1.0            # 1/s        MPC_Z_P
    kv_xy: float = 1.8           # 1/s        MPC_XY_VEL_P_ACC
    kv_z: float = 4.0            # 1/s        MPC_Z_VEL_P_ACC
    kiv_xy: float = 0.4          # 1/s^2      MPC_XY_VEL_I_ACC
    kiv_z: float = 2.0           # 1/s^2      MPC_Z_VEL_I_ACC
    vel_max_xy_m_s: float = 3.0  # m/s
    vel_max_z_m_s: float = 1.5   # m/s
    tilt_max_rad: float = math.radians(30.0)
    k_att: tuple[float, float, float] = (6.5, 6.5, 2.8)     # 1/s   MC_ROLL_P, MC_PITCH_P, MC_YAW_P
    rate_max_rad_s: tuple[float, float, float] = (3.8, 3.8, 1.6)
    kw: tuple[float, float, float] = (12.0, 12.0, 8.0)      # 1/s   (times J: N m s/rad)
    kiw: tuple[float, float, float] = (6.0, 6.0, 2.0)       # 1/s^2
    int_v_max: float = 3.0       # m/s^2      velocity-integrator clamp
    int_w_max: float = 2.0       # rad/s^2    rate-integrator clamp


class HoldController:
    """Cascaded position / attitude / rate controller of the SITL autopilot."""

    def __init__(self, vehicle, gains: HoldGains | None = None):
        self.vehicle = vehicle
        self.gains = gains or HoldGains()
        self.mass_kg = float(vehicle.mass_kg)
        self.J = vehicle.inertia
        self.alloc = allocation_matrix(vehicle)  # B_4^-1: [T_c, l, m, n] -> rotor thrusts
        self.thrust_max_n = float(vehicle.thrust_max_n)
        self.reset()

    def reset(self) -> None:
        self._iv = np.zeros(3)
        self._iw = np.zeros(3)

    def update(self, dt_s: float, pos_ned, vel_ned, q_wxyz, omega_frd, pos_sp_ned, yaw_sp_rad: float,
               *, vz_sp_m_s: float | None = None, vel_max_z_m_s: float | None = None) -> np.ndarray:
        """Rotor thrusts (N, (4,)) that move the vehicle to ``pos_sp_ned`` with heading ``yaw_sp_rad``.

        ``vz_sp_m_s`` replaces the vertical position loop by a vertical speed
        (Down positive; LAND descends with +LAND_SPEED_M_S).
        """
        g = self.gains
        dt = min(max(float(dt_s), 1e-4), 0.05)
        p = np.asarray(pos_ned, dtype=float)
        v = np.asarray(vel_ned, dtype=float)
        w = np.asarray(omega_frd, dtype=float)
        qw, qx, qy, qz = (float(c) for c in q_wxyz)

        # position -> velocity setpoint
        err = np.asarray(pos_sp_ned, dtype=float) - p
        v_sp = np.array([g.kp_xy * err[0], g.kp_xy * err[1], g.kp_z * err[2]])
        n_xy = math.hypot(v_sp[0], v_sp[1])
        if n_xy > g.vel_max_xy_m_s:
            v_sp[:2] *= g.vel_max_xy_m_s / n_xy
        vz_max = g.vel_max_z_m_s if vel_max_z_m_s is None else vel_max_z_m_s
        v_sp[2] = min(max(v_sp[2], -vz_max), vz_max)
        if vz_sp_m_s is not None:
            v_sp[2] = float(vz_sp_m_s)

        # velocity -> acceleration -> thrust vector
        ev = v_sp - v
        self._iv = np.clip(self._iv + ev * dt, -g.int_v_max, g.int_v_max)
        kv = np.array([g.kv_xy, g.kv_xy, g.kv_z])
        kiv = np.array([g.kiv_xy, g.kiv_xy, g.kiv_z])
        a_sp = kv * ev + kiv * self._iv
        f = self.mass_kg * (a_sp - np.array([0.0, 0.0, G]))
        f[2] = min(f[2], -0.1 * self.mass_kg * G)  # always some upward thrust
        horiz = math.hypot(f[0], f[1])
        max_h = -f[2] * math.tan(g.tilt_max_rad)
        if horiz > max_h:
            f[:2] *= max_h / horiz
        f_norm = float(np.linalg.norm(f))
        b3 = -f / f_norm
        zb = quat_body_z(qw, qx, qy, qz)
        thrust_c = max(0.0, -float(np.dot(f, zb)))  # thrust along the current body z axis

        # attitude -> rate setpoint
        dw, dx, dy, dz = bodyz_to_attitude(b3[0], b3[1], b3[2], float(yaw_sp_rad))
        ew, ex, ey, ez = quat_mul(qw, -qx, -qy, -qz, dw, dx, dy, dz)
        sgn = 1.0 if ew >= 0.0 else -1.0
        w_sp = 2.0 * sgn * np.array(g.k_att) * np.array([ex, ey, ez])
        w_sp = np.clip(w_sp, -np.array(g.rate_max_rad_s), np.array(g.rate_max_rad_s))

        # rate -> torque
        ew_rate = w_sp - w
        self._iw = np.clip(self._iw + ew_rate * dt, -g.int_w_max, g.int_w_max)
        alpha = np.array(g.kw) * ew_rate + np.array(g.kiw) * self._iw
        tau = self.J @ alpha + np.cross(w, self.J @ w)

        thrust = self.alloc @ np.array([thrust_c, tau[0], tau[1], tau[2]])
        return np.clip(thrust, 0.0, self.thrust_max_n)
