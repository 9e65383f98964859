"""6-DOF rigid-body multirotor dynamics (4, 6 or 8 rotors), DESIGN §3 (thesis (12)).

Everything the SITL integrates lives in one flat float64 state vector ``x``
and one flat float64 parameter vector ``prm``; the kernels below are numba
``@kernel`` functions in explicit scalar arithmetic and allocate nothing.

State layout (``STATE_SIZE = 17``)::

    x[X_POS   : X_POS+3]    position NED (m)
    x[X_VEL   : X_VEL+3]    velocity NED (m/s)
    x[X_Q     : X_Q+4]      attitude quaternion [w, x, y, z] (Hamilton), R(q) maps FRD -> NED
    x[X_OMEGA : X_OMEGA+3]  body rates FRD (rad/s)
    x[X_MOTOR : X_MOTOR+n]  motor thrust after the first-order lag, before efficiency (N); n rotors of MAX_ROTORS slots

Equations (DESIGN §3)::

    p_dot   = v
    m v_dot = m g e3 - R D_fv Rᵀ (v - w_wind) + f_prop + f_ext
    J w_dot = -w × (J w + h_r) - D_tw w + tau_prop + tau_ext
    h_r     = Σ_i -s_i J_r Omega_i e3,  Omega_i = Omega_max sqrt(T_act,i / T_max)  (rotor gyroscopic term)
    q_dot   = ½ q ⊗ (0, w)
    f_prop  = -(Σ T_act,i) R e3,   tau_prop = W_M T_act,   T_act,i = lam_i T_m,i
    T_m_dot = (clip(T_cmd, 0, T_max) - T_m) / tau_m

The rigid body is integrated with classical fixed-step RK4.  The motor lag is
linear with a command held over the step, so it is solved exactly
(``T_m(t+h) = c + (T_m(t) - c) e^{-h/tau_m}``) and the RK4 stages use the
exact motor thrust at their stage times; this is stable for any
``dt / tau_m`` and ``tau_m = 0`` means an instantaneous motor.  ``D_fv`` is
given in the body frame (PX4 SIH's ``SIH_KDV`` is isotropic, where the
rotation does not matter).  The quaternion is renormalised after each step.

Ground model (simple, deliberately): the ground is the plane
``z = ground_z`` (NED, so "below ground" means ``z > ground_z``).  After each
step, if the vehicle is at or below the ground its height is clamped to the
ground and any downward velocity is removed (the removed speed is stored in
``work[W_IMPACT]`` for the crash check).  While touching the ground with a
net force that does not lift it (vertical acceleration ``>= 0`` in NED) it
*rests*: the step's horizontal motion and rotation are undone and horizontal
velocity and body rates are zeroed (no sliding, no tipping over).  The
attitude is not levelled on touchdown.  The vehicle leaves the ground as
soon as the thrust exceeds the weight.
"""

from __future__ import annotations

import math

import numpy as np

from pmrac_mav.core.constants import G
from pmrac_mav.core.layout import MAX_ROTORS
from pmrac_mav.core.mathk import cross3, mat3T_vec, mat3_vec, quat_to_rotation
from pmrac_mav.jit import kernel

# --- state layout --------------------------------------------------------------
X_POS = 0
X_VEL = 3
X_Q = 6
X_OMEGA = 10
X_MOTOR = 13
STATE_SIZE = 13 + MAX_ROTORS
RIGID_SIZE = 13
"""The first 13 entries (pos, vel, q, omega) are the RK4-integrated rigid body."""

# --- parameter layout -----------------------------------------------------------
PL_MASS = 0  # kg
PL_J = 1  # 9, inertia (kg m²), row-major 3x3, FRD
PL_JINV = 10  # 9, inverse inertia, row-major
PL_DFV = 19  # 9, linear drag D_fv (N s/m), body frame, row-major
PL_DTW = 28  # 9, rotational damping D_tw (N m s/rad), row-major
PL_WM = 37  # 3*MAX_ROTORS, moment map W_M (3xn, row stride MAX_ROTORS): column i = [-y_i, x_i, s_i kappa]
PL_TMAX = PL_WM + 3 * MAX_ROTORS  # N, per-rotor max thrust
PL_TAU_M = PL_TMAX + 1  # s, motor time constant
PL_GROUND_Z = PL_TAU_M + 1  # m, NED z of the ground plane
PL_NROT = PL_GROUND_Z + 1  # number of rotors n
PL_HROT = PL_NROT + 1  # MAX_ROTORS, rotor angular momentum about body z per sqrt(N) of applied thrust, signed:
#                        -s_i J_r Omega_max / sqrt(T_max) (the rotor turns against the yaw reaction on the body)
PARAM_SIZE = PL_HROT + MAX_ROTORS

# --- work (scratch) layout ------------------------------------------------------
W_K1 = 0  # 13, RK4 stage derivatives
W_K2 = 13
W_K3 = 26
W_K4 = 39
W_XS = 52  # 13, stage state
W_TM_HALF = 65  # MAX_ROTORS, motor thrust at t + dt/2
W_TM_END = W_TM_HALF + MAX_ROTORS  # MAX_ROTORS, motor thrust at t + dt
W_IMPACT = W_TM_END + MAX_ROTORS  # downward speed (m/s) removed by the ground clamp in the last step (0 if none)
W_IMPACT_MAX = W_IMPACT + 1  # running max of W_IMPACT, maintained and reset by the caller (Plant)
W_RESTING = W_IMPACT_MAX + 1  # 1.0 if the vehicle rests on the ground after the last step
W_X0 = W_RESTING + 1  # 7, start-of-step horizontal position (2) and quaternion (4), spare (1)
WORK_SIZE = W_X0 + 7

CRASH_OK = 0
CRASH_TOUCHDOWN = 1
CRASH_TILT = 2
CRASH_POSITION = 3
CRASH_NONFINITE = 4
CRASH_REASONS = (
    "ok",
    "hit the ground too fast",
    "tilt beyond limit",
    "position error beyond limit",
    "non-finite state",
)
"""Text for each :func:`crash_check` return code (index = code)."""


# --- Python-side helpers (not in the hot path) ----------------------------------
def moment_map(vehicle) -> np.ndarray:
    """W_M (3xn) from the rotor geometry, DESIGN §2: column i = [-y_i, x_i, s_i·kappa]."""
    xy = vehicle.rotor_xy_m
    s = vehicle.spins
    return np.array([-xy[:, 1], xy[:, 0], s * vehicle.kappa_m], dtype=float)


def plant_params(vehicle, ground_z_m: float = 0.0) -> np.ndarray:
    """Flat parameter vector for the kernels (layout: the ``PL_*`` constants; the controller's
    own parameter vector is :mod:`pmrac_mav.core.layout`'s ``P_*``).

    Pure function of the vehicle; rebuild it (and copy it into the live array
    in place, ``prm[:] = plant_params(...)``) to change mass or inertia in flight.
    """
    n = vehicle.n_rotors
    if not 1 <= n <= MAX_ROTORS:
        raise ValueError(f"the plant supports 1..{MAX_ROTORS} rotors, got {n}")
    if not math.isfinite(ground_z_m):
        raise ValueError(f"ground_z_m must be finite, got {ground_z_m!r}")
    J = vehicle.inertia
    prm = np.zeros(PARAM_SIZE, dtype=float)
    prm[PL_MASS] = vehicle.mass_kg
    prm[PL_J:PL_J + 9] = J.ravel()
    prm[PL_JINV:PL_JINV + 9] = np.linalg.inv(J).ravel()
    prm[PL_DFV:PL_DFV + 9] = vehicle.drag_lin.ravel()
    prm[PL_DTW:PL_DTW + 9] = vehicle.drag_rot.ravel()
    W = moment_map(vehicle)
    for k in range(3):
        prm[PL_WM + MAX_ROTORS * k:PL_WM + MAX_ROTORS * k + n] = W[k]
    prm[PL_NROT] = n
    prm[PL_TMAX] = vehicle.thrust_max_n
    prm[PL_TAU_M] = vehicle.motor_tau_s
    prm[PL_GROUND_Z] = ground_z_m
    prm[PL_HROT:PL_HROT + n] = -vehicle.spins * vehicle.rotor_momentum_coeff
    return prm


def new_work() -> np.ndarray:
    """A scratch array for :func:`rk4_step` (one per integrated vehicle)."""
    return np.zeros(WORK_SIZE, dtype=float)


def make_state(pos_ned_m=(0.0, 0.0, 0.0), vel_ned_m_s=(0.0, 0.0, 0.0), q_wxyz=(1.0, 0.0, 0.0, 0.0),
               omega_frd_rad_s=(0.0, 0.0, 0.0), motor_thrust_n=(0.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    """A state vector from its parts (q is normalised; one motor thrust per rotor)."""
    x = np.zeros(STATE_SIZE, dtype=float)
    x[X_POS:X_POS + 3] = pos_ned_m
    x[X_VEL:X_VEL + 3] = vel_ned_m_s
    q = np.asarray(q_wxyz, dtype=float)
    x[X_Q:X_Q + 4] = q / np.linalg.norm(q)
    x[X_OMEGA:X_OMEGA + 3] = omega_frd_rad_s
    m = np.asarray(motor_thrust_n, dtype=float).ravel()
    x[X_MOTOR:X_MOTOR + m.size] = m
    return x


def quat_from_yaw(yaw_rad: float) -> np.ndarray:
    """Level attitude with heading ``yaw_rad`` (rotation about NED down)."""
    return np.array([math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad)])


def rotation_ned_frd(q_wxyz) -> np.ndarray:
    """R_ned_frd (3x3) of a unit quaternion (Python/numpy helper for tests and tools)."""
    w, x, y, z = np.asarray(q_wxyz, dtype=float) / np.linalg.norm(q_wxyz)
    return np.array(quat_to_rotation.py_func(w, x, y, z)).reshape(3, 3)


# --- kernels ----------------------------------------------------------------------
@kernel
def _deriv(s, so, tm, to, lam, wind, fext, text, prm, out, oo):
    """Rigid-body derivative of s[so:so+13] with motor thrust tm[to:to+n] into out[oo:oo+13]."""
    vx = s[so + 3]
    vy = s[so + 4]
    vz = s[so + 5]
    qw = s[so + 6]
    qx = s[so + 7]
    qy = s[so + 8]
    qz = s[so + 9]
    p = s[so + 10]
    q = s[so + 11]
    r = s[so + 12]

    # rotation from the normalised quaternion (stage quaternions drift slightly off unit)
    inv = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    R = quat_to_rotation(qw * inv, qx * inv, qy * inv, qz * inv)

    # applied thrust T_act,i = lam_i T_m,i (recomputed in each sum below: no scratch)
    nr = int(prm[PL_NROT])
    tsum = 0.0
    for i in range(nr):
        tsum += lam[i] * tm[to + i]

    # drag on the air-relative velocity, in the body frame: D_fv Rᵀ (v - w)
    ub, vb, wb = mat3T_vec(R, 0, vx - wind[0], vy - wind[1], vz - wind[2])
    dbx, dby, dbz = mat3_vec(prm, PL_DFV, ub, vb, wb)
    # body force except gravity, -drag - tsum e3, in NED
    fn, fe, fd = mat3_vec(R, 0, -dbx, -dby, -dbz - tsum)
    fn += fext[0]
    fe += fext[1]
    fd += fext[2]
    im = 1.0 / prm[PL_MASS]

    out[oo] = vx
    out[oo + 1] = vy
    out[oo + 2] = vz
    out[oo + 3] = fn * im
    out[oo + 4] = fe * im
    out[oo + 5] = G + fd * im

    # q_dot = ½ q ⊗ (0, w)
    out[oo + 6] = -0.5 * (qx * p + qy * q + qz * r)
    out[oo + 7] = 0.5 * (qw * p + qy * r - qz * q)
    out[oo + 8] = 0.5 * (qw * q - qx * r + qz * p)
    out[oo + 9] = 0.5 * (qw * r + qx * q - qy * p)

    # J w_dot = -w × (J w + h_r) - D_tw w + W_M T_act + tau_ext; h_r = rotor momentum along body z
    jx, jy, jz = mat3_vec(prm, PL_J, p, q, r)
    hz = 0.0
    tx = 0.0
    ty = 0.0
    tz = 0.0
    for i in range(nr):
        ti = lam[i] * tm[to + i]
        hz += prm[PL_HROT + i] * math.sqrt(max(ti, 0.0))
        tx += prm[PL_WM + i] * ti
        ty += prm[PL_WM + MAX_ROTORS + i] * ti
        tz += prm[PL_WM + 2 * MAX_ROTORS + i] * ti
    jz += hz
    gx, gy, gz = cross3(p, q, r, jx, jy, jz)
    dx, dy, dz = mat3_vec(prm, PL_DTW, p, q, r)
    wx, wy, wz = mat3_vec(prm, PL_JINV, tx - gx - dx + text[0], ty - gy - dy + text[1], tz - gz - dz + text[2])
    out[oo + 10] = wx
    out[oo + 11] = wy
    out[oo + 12] = wz


@kernel
def rk4_step(x, cmd_thrust_n, lam, wind_ned, force_ext_ned, torque_ext_frd, prm, dt, work):
    """Advance ``x`` by one fixed RK4 step of ``dt`` seconds, in place.

    ``cmd_thrust_n`` (n,) is the commanded per-rotor thrust (N), clipped to
    ``[0, T_max]`` (NaN counts as 0) and held over the step; ``lam`` (n,) the
    true rotor efficiencies; ``wind_ned`` (3,) the wind (m/s) held over the
    step; ``force_ext_ned`` (3, N) and ``torque_ext_frd`` (3, N m) external
    disturbances d_f, d_tau; ``work`` a :func:`new_work` scratch array.

    Returns 1 if the vehicle touches the ground after the step, else 0
    (see the module docstring for the ground model).
    """
    tmax = prm[PL_TMAX]
    tau = prm[PL_TAU_M]
    if tau > 0.0:
        e_half = math.exp(-0.5 * dt / tau)
    else:
        e_half = 0.0
    e_full = e_half * e_half
    nr = int(prm[PL_NROT])
    for i in range(nr):
        c = cmd_thrust_n[i]
        if not (c >= 0.0):  # negative or NaN
            c = 0.0
        if c > tmax:
            c = tmax
        tm0 = x[X_MOTOR + i]
        work[W_TM_HALF + i] = c + (tm0 - c) * e_half
        work[W_TM_END + i] = c + (tm0 - c) * e_full

    work[W_X0] = x[X_POS]
    work[W_X0 + 1] = x[X_POS + 1]
    for j in range(4):
        work[W_X0 + 2 + j] = x[X_Q + j]

    h2 = 0.5 * dt
    # k1 at (x, T_m(t))
    _deriv(x, 0, x, X_MOTOR, lam, wind_ned, force_ext_ned, torque_ext_frd, prm, work, W_K1)
    for j in range(RIGID_SIZE):
        work[W_XS + j] = x[j] + h2 * work[W_K1 + j]
    _deriv(work, W_XS, work, W_TM_HALF, lam, wind_ned, force_ext_ned, torque_ext_frd, prm, work, W_K2)
    for j in range(RIGID_SIZE):
        work[W_XS + j] = x[j] + h2 * work[W_K2 + j]
    _deriv(work, W_XS, work, W_TM_HALF, lam, wind_ned, force_ext_ned, torque_ext_frd, prm, work, W_K3)
    for j in range(RIGID_SIZE):
        work[W_XS + j] = x[j] + dt * work[W_K3 + j]
    _deriv(work, W_XS, work, W_TM_END, lam, wind_ned, force_ext_ned, torque_ext_frd, prm, work, W_K4)
    h6 = dt / 6.0
    for j in range(RIGID_SIZE):
        x[j] += h6 * (work[W_K1 + j] + 2.0 * (work[W_K2 + j] + work[W_K3 + j]) + work[W_K4 + j])
    for i in range(nr):
        x[X_MOTOR + i] = work[W_TM_END + i]

    # renormalise q
    qn = math.sqrt(x[X_Q] * x[X_Q] + x[X_Q + 1] * x[X_Q + 1] + x[X_Q + 2] * x[X_Q + 2]
                   + x[X_Q + 3] * x[X_Q + 3])
    if qn > 0.0:
        inv = 1.0 / qn
        x[X_Q] *= inv
        x[X_Q + 1] *= inv
        x[X_Q + 2] *= inv
        x[X_Q + 3] *= inv

    # ground contact
    work[W_IMPACT] = 0.0
    work[W_RESTING] = 0.0
    gz = prm[PL_GROUND_Z]
    if x[X_POS + 2] >= gz:
        x[X_POS + 2] = gz
        if x[X_VEL + 2] > 0.0:
            work[W_IMPACT] = x[X_VEL + 2]
            x[X_VEL + 2] = 0.0
        # does the net force lift the vehicle? (vertical acceleration at the clamped state)
        _deriv(x, 0, x, X_MOTOR, lam, wind_ned, force_ext_ned, torque_ext_frd, prm, work, W_XS)
        if work[W_XS + 5] >= 0.0 and x[X_VEL + 2] >= 0.0:
            work[W_RESTING] = 1.0
            x[X_POS] = work[W_X0]
            x[X_POS + 1] = work[W_X0 + 1]
            for j in range(4):
                x[X_Q + j] = work[W_X0 + 2 + j]
            x[X_VEL] = 0.0
            x[X_VEL + 1] = 0.0
            x[X_OMEGA] = 0.0
            x[X_OMEGA + 1] = 0.0
            x[X_OMEGA + 2] = 0.0
        return 1
    return 0


@kernel
def specific_force_frd(x, lam, wind_ned, force_ext_ned, prm, resting, out3):
    """Accelerometer specific force (m/s², FRD) at state ``x``: Rᵀ (v_dot - g e3).

    Airborne it is the non-gravitational force over the mass,
    ``(-D_fv Rᵀ (v - w) - Σ T_act e3 + Rᵀ f_ext) / m`` (hover: ``(0, 0, -g)``).
    ``resting != 0`` (``work[W_RESTING]`` after a step): the ground holds the
    vehicle still, so the reading is ``-g Rᵀ e3``.
    """
    R = quat_to_rotation(x[X_Q], x[X_Q + 1], x[X_Q + 2], x[X_Q + 3])
    if resting != 0:
        out3[0] = -G * R[6]
        out3[1] = -G * R[7]
        out3[2] = -G * R[8]
        return
    ub, vb, wb = mat3T_vec(R, 0, x[X_VEL] - wind_ned[0], x[X_VEL + 1] - wind_ned[1], x[X_VEL + 2] - wind_ned[2])
    d0, d1, d2 = mat3_vec(prm, PL_DFV, ub, vb, wb)
    tsum = 0.0
    for i in range(int(prm[PL_NROT])):
        tsum += lam[i] * x[X_MOTOR + i]
    f0 = force_ext_ned[0]
    f1 = force_ext_ned[1]
    f2 = force_ext_ned[2]
    im = 1.0 / prm[PL_MASS]
    # (-D_fv Rᵀ(v - w) - Σ T e3 + Rᵀ f_ext) / m
    out3[0] = im * (-d0 + R[0] * f0 + R[3] * f1 + R[6] * f2)
    out3[1] = im * (-d1 + R[1] * f0 + R[4] * f1 + R[7] * f2)
    out3[2] = im * (-d2 - tsum + R[2] * f0 + R[5] * f1 + R[8] * f2)


@kernel
def crash_check(x, prm, pos_ref_ned, max_tilt_rad, max_pos_err_m, max_touchdown_speed_m_s,
                impact_speed_m_s):
    """Crash code for state ``x`` (index into :data:`CRASH_REASONS`); never raises.

    4 = non-finite state; 1 = the ground clamp removed a downward speed
    ``impact_speed_m_s`` (``work[W_IMPACT]`` of the step, or its running max
    ``work[W_IMPACT_MAX]``) above ``max_touchdown_speed_m_s``; 2 = tilt (angle
    between body z and NED down) above ``max_tilt_rad``; 3 = distance to
    ``pos_ref_ned`` above ``max_pos_err_m`` (pass ``inf`` to disable a limit).
    """
    for i in range(STATE_SIZE):
        if not math.isfinite(x[i]):
            return 4
    if impact_speed_m_s > max_touchdown_speed_m_s:
        return 1
    qx = x[X_Q + 1]
    qy = x[X_Q + 2]
    cos_tilt = 1.0 - 2.0 * (qx * qx + qy * qy)  # R22 = (R e3) . e3
    if cos_tilt > 1.0:
        cos_tilt = 1.0
    if cos_tilt < -1.0:
        cos_tilt = -1.0
    if math.acos(cos_tilt) > max_tilt_rad:
        return 2
    dx = x[X_POS] - pos_ref_ned[0]
    dy = x[X_POS + 1] - pos_ref_ned[1]
    dz = x[X_POS + 2] - pos_ref_ned[2]
    if math.sqrt(dx * dx + dy * dy + dz * dz) > max_pos_err_m:
        return 3
    return 0
