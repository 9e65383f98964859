"""Complete loss of one rotor of a quad-X: detection and the relaxed-hover failure mode.

A quad with a rotor gone cannot make the yaw torque it needs, so no
allocation holds the attitude (every controller tips past 80° within half a
second).  The failure mode gives up yaw: the three remaining rotors control
the direction of the spin axis and the collective thrust while the vehicle
spins about that axis at the rate its yaw damping settles to (Mueller &
D'Andrea, ICRA 2014 "Stability and control of a quadrocopter despite the
complete loss of one, two, or three propellers"; ICRA 2016 "Relaxed hover
solutions for multicopters").  docs/ROTOR_LOSS.md has the derivation and the
measured envelope.

**Detection** (:func:`monitor`, every inner step, every architecture).  The
torque residual ``r = J ω̇ + ω × (J ω + h_r) + D_tw ω - W_M s`` (ω̇ from
consecutive gyro samples, ``s`` the applied thrusts through a motor-lag model
of what was sent, ``h_r`` the rotor momentum) is low-passed at ``P_RL_W_OBS``;
the applied thrusts through the same filter.  A thrust deficit ``α_i s_i`` on
rotor i alone gives ``r = -α_i s_i W_M[:, i]``, so each rotor's missing
fraction is ``α_i = -W_iᵀ r / (|W_i|² s_i)``.  Rotor k is declared lost when
``α_k ≥ P_RL_ALPHA_ON``, the single-rotor fit explains the residual
(relative misfit ≤ ``P_RL_FIT``) and both hold for ``P_RL_CONFIRM_S``.  In
the failure mode the model treats rotor k as lost and keeps sending it
``P_RL_PROBE``; when that probe thrust shows in the residual again
(``α_k ≤ P_RL_ALPHA_BACK`` for the confirmation time) the rotor is back and
the normal controller takes over, with the adaptive estimates of before the
loss (:func:`snapshot_estimates`, :func:`restore_estimates`): the laws adapt
during the tens of ms before the detection and are frozen in the failure
mode, so without the restore the normal controller would resume on
estimates of the fault transient (e.g. a neighbour's λ̂ at its bound).

**Failure mode** (:func:`failure_outer`, :func:`failure_inner`).  Outer:
hold the horizontal position of the detection, descend at ``P_RL_V_DESC``
(0: hold the altitude), desired thrust force ``f = m (a - g e3) + D_fv,z v_z e3``
with the tilt limited to ``P_RL_TILT_MAX``, falling linearly to 0 over the
last ``P_RL_FLARE_H`` above the ground (``P_RL_GROUND_Z``, the local origin's
height) so that the vehicle touches down upright, drifting with the wind.  Inner: the spin axis ``n̄``
(body, points up) is the relaxed-hover equilibrium for the measured spin
rate ω_s with the opposite rotor at the bias ``P_RL_RHO`` times a
neighbour's thrust: ``(ω_s n̄ × (J ω_s n̄ + h_r) + D ω_s n̄)_xy = τ_bias``,
solved to first order in the tilt.  With ``n_d`` the desired thrust direction
in body axes, the rate command is ``ω_d = ω_s n̄ + k_n (n̄ × n_d)`` (the
first term is the equilibrium spin, the second turns ``n̄`` onto ``n_d``) and
the roll/pitch torque ``τ = J k_w (ω_d - ω) + ω × (J ω + h_r) + D ω`` (the
gyroscopic terms cancelled).  Collective ``|f| / cos∠(n̄, body z)``.  The
three rotors solve [T, τ_x, τ_y] exactly (``P_RL_AINV``); above ``T_max`` the
collective gives way first.  On the ground every motor stops.
"""

from __future__ import annotations

import math

from ..jit import kernel
from .allocation import thrust_to_command
from .constants import G
from .layout import (
    MAX_ROTORS, P_DFV, P_DTW, P_FMAX, P_J, P_MASS, P_RL_AINV, P_RL_ALPHA_BACK, P_RL_ALPHA_ON, P_RL_CONFIRM_S, P_RL_ENABLE,
    P_RL_FIT, P_RL_FLARE_H, P_RL_GROUND_Z, P_RL_HROT, P_RL_KN, P_RL_KP_XY, P_RL_KV_XY, P_RL_KV_Z, P_RL_KW, P_RL_NTILT_MAX, P_RL_PROBE, P_RL_RHO,
    P_RL_S_MIN, P_RL_TAU, P_RL_TILT_MAX, P_RL_V_DESC, P_RL_W_OBS, P_THR_FAC, P_TMAX, P_WM,
    S_CMD, S_RL_ALPHA, S_RL_AXIS_ERR, S_RL_DHAT, S_RL_EVENTS, S_RL_F, S_RL_HOLD, S_RL_MODE, S_RL_NBAR, S_RL_ROTOR,
    S_RL_SF, S_RL_SLAG, S_RL_SPIN, S_RL_T_COND, S_RL_T_DETECT, S_TC, S_U, S_W_PREV, S_XIW,
    RL_EST_ATT, RL_EST_POS, S_LOW_T, S_RL_SNAP_A, S_RL_SNAP_B, S_RL_SNAP_N, S_RL_SNAP_T, S_LAM_ATT, S_LTT,
)
from .mathk import cross3, mat3T_vec, mat3_vec, quat_to_rotation


@kernel
def _momentum(P, S, lost):
    """Rotor angular momentum along body z (N m s) from the filtered applied thrusts; rotor ``lost`` counts 0."""
    h = 0.0
    for i in range(4):
        if i != lost:
            h += P[P_RL_HROT + i] * math.sqrt(max(S[S_RL_SF + i], 0.0))
    return h


@kernel
def monitor(S, P, t, omega, dt, active):
    """Torque residual, per-rotor missing fractions, the loss / back decision (see the module docstring).

    ``active``: armed, airborne, a previous sample exists.  Returns 1 on the
    step a rotor is declared lost, 2 on the step it is declared back, else 0.
    """
    tau = P[P_RL_TAU]
    mode = S[S_RL_MODE] > 0.5
    lost = int(S[S_RL_ROTOR]) - 1 if mode else -1
    if not active or dt <= 0.0:
        for i in range(4):
            S[S_RL_SLAG + i] = S[S_U + i]
            S[S_RL_SF + i] = S[S_U + i]
        for j in range(3):
            S[S_RL_DHAT + j] = 0.0
        S[S_RL_T_COND] = -1.0
        return 0
    b = 1.0 - math.exp(-P[P_RL_W_OBS] * dt)
    # applied thrust over the interval (motor lag, exact average) -> model torque
    m0 = 0.0
    m1 = 0.0
    m2 = 0.0
    for i in range(4):
        u = S[S_U + i]
        s0 = S[S_RL_SLAG + i]
        if tau > 0.0:
            a = math.exp(-dt / tau)
            S[S_RL_SLAG + i] = u + (s0 - u) * a
            sa = u + (s0 - u) * tau / dt * (1.0 - a)
        else:
            S[S_RL_SLAG + i] = u
            sa = u
        S[S_RL_SF + i] += b * (sa - S[S_RL_SF + i])
        if i != lost:
            m0 += P[P_WM + i] * sa
            m1 += P[P_WM + MAX_ROTORS + i] * sa
            m2 += P[P_WM + 2 * MAX_ROTORS + i] * sa
    p, q, r = omega[0], omega[1], omega[2]
    h = _momentum(P, S, lost)
    jx, jy, jz = mat3_vec(P, P_J, p, q, r)
    gx, gy, gz = cross3(p, q, r, jx, jy, jz + h)
    ax, ay, az = mat3_vec(P, P_J, (p - S[S_W_PREV]) / dt, (q - S[S_W_PREV + 1]) / dt, (r - S[S_W_PREV + 2]) / dt)
    r0 = ax + gx + P[P_DTW] * p - m0
    r1 = ay + gy + P[P_DTW + 1] * q - m1
    r2 = az + gz + P[P_DTW + 2] * r - m2
    S[S_RL_DHAT] += b * (r0 - S[S_RL_DHAT])
    S[S_RL_DHAT + 1] += b * (r1 - S[S_RL_DHAT + 1])
    S[S_RL_DHAT + 2] += b * (r2 - S[S_RL_DHAT + 2])
    d0, d1, d2 = S[S_RL_DHAT], S[S_RL_DHAT + 1], S[S_RL_DHAT + 2]
    dn = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    best = -1
    best_a = -1e9
    best_fit = 1e9
    for i in range(4):
        w0, w1, w2 = P[P_WM + i], P[P_WM + MAX_ROTORS + i], P[P_WM + 2 * MAX_ROTORS + i]
        sf = S[S_RL_SF + i]
        a_i = 0.0
        if sf >= P[P_RL_S_MIN]:
            a_i = -(w0 * d0 + w1 * d1 + w2 * d2) / ((w0 * w0 + w1 * w1 + w2 * w2) * sf)
        S[S_RL_ALPHA + i] = a_i
        if (not mode and a_i > best_a) or (mode and i == lost):
            e0 = d0 + a_i * sf * w0
            e1 = d1 + a_i * sf * w1
            e2 = d2 + a_i * sf * w2
            best = i
            best_a = a_i
            best_fit = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2) / max(dn, 1e-9)
    if mode:
        cond = (best_a <= P[P_RL_ALPHA_BACK] and S[S_RL_SF + lost] >= P[P_RL_S_MIN]
                and best_fit <= P[P_RL_FIT])
    else:
        cond = best >= 0 and best_a >= P[P_RL_ALPHA_ON] and best_fit <= P[P_RL_FIT]
    if not cond:
        S[S_RL_T_COND] = -1.0
        return 0
    if S[S_RL_T_COND] < 0.0:
        S[S_RL_T_COND] = t
    if t - S[S_RL_T_COND] < P[P_RL_CONFIRM_S] - 1e-9:
        return 0
    S[S_RL_T_COND] = -1.0
    if mode:
        # the rotor works again: back to the normal controller
        S[S_RL_MODE] = 0.0
        S[S_RL_ROTOR] = 0.0
        for j in range(3):
            S[S_XIW + j] = 0.0
            S[S_RL_DHAT + j] = 0.0
        return 2
    if S[S_RL_ROTOR] > 0.5:  # detect-only (failure mode disabled): the declaration latches
        return 0
    S[S_RL_ROTOR] = best + 1.0
    S[S_RL_T_DETECT] = t
    S[S_RL_EVENTS] += 1.0
    for j in range(3):
        S[S_RL_DHAT + j] = 0.0
    if P[P_RL_ENABLE] > 0.5:
        S[S_RL_MODE] = 1.0
        S[S_RL_HOLD + 2] = 0.0
        S[S_RL_NBAR] = 0.0
        S[S_RL_NBAR + 1] = 0.0
        S[S_RL_NBAR + 2] = -1.0
    return 1


SNAPSHOT_PERIOD_S = 0.1
"""Period of the estimate snapshots.  The restored (older) snapshot is one to two periods
old when a loss is declared, so it predates the loss whenever the detection takes less
than one period (measured detection delays: 18–76 ms, docs/ROTOR_LOSS.md)."""


@kernel
def snapshot_estimates(S, t):
    """Every :data:`SNAPSHOT_PERIOD_S` in the normal mode: older snapshot <- newer <- the effectiveness estimates now."""
    if t < S[S_RL_SNAP_T]:
        return
    S[S_RL_SNAP_T] = t + SNAPSHOT_PERIOD_S
    S[S_RL_SNAP_N] += 1.0
    for i in range(RL_EST_ATT + RL_EST_POS):
        S[S_RL_SNAP_A + i] = S[S_RL_SNAP_B + i]
    for i in range(RL_EST_ATT):
        S[S_RL_SNAP_B + i] = S[S_LAM_ATT + i]
    for i in range(RL_EST_POS):
        S[S_RL_SNAP_B + RL_EST_ATT + i] = S[S_LTT + i]


@kernel
def restore_estimates(S, t):
    """The rotor is back: the effectiveness estimates of the older snapshot (from before the
    loss: λ̂ of the attitude channel in every parametrisation, Λ̂_TT and the position
    channel's λ̂) replace those frozen at the detection; the allocation-floor timers start
    again.  The disturbance and state-dependent estimates (θ̂_Ap, θ̂_d) keep their values: the wind did not stop with the rotor, and restoring
    them measured worse on the outage cases (docs/ROTOR_LOSS.md)."""
    if S[S_RL_SNAP_N] < 1.5:
        return
    for i in range(RL_EST_ATT):
        S[S_LAM_ATT + i] = S[S_RL_SNAP_A + i]
    for i in range(RL_EST_POS):
        S[S_LTT + i] = S[S_RL_SNAP_A + RL_EST_ATT + i]
    for i in range(MAX_ROTORS):
        S[S_LOW_T + i] = 0.0
    S[S_RL_SNAP_N] = 0.0
    S[S_RL_SNAP_T] = t


@kernel
def _opposite(P, k):
    """The rotor diagonally opposite ``k`` (0-based): the one farthest from it."""
    best = k
    dmax = -1.0
    xk, yk = P[P_WM + MAX_ROTORS + k], -P[P_WM + k]
    for i in range(4):
        dx = P[P_WM + MAX_ROTORS + i] - xk
        dy = -P[P_WM + i] - yk
        d = dx * dx + dy * dy
        if d > dmax:
            dmax = d
            best = i
    return best


@kernel
def failure_outer(S, P, pos, vel):
    """Failure mode, position sample: hold the horizontal position of the detection, descend; ``S[S_RL_F]``."""
    if S[S_RL_HOLD + 2] < 0.5:
        S[S_RL_HOLD] = pos[0]
        S[S_RL_HOLD + 1] = pos[1]
        S[S_RL_HOLD + 2] = 1.0
    m = P[P_MASS]
    ax = P[P_RL_KP_XY] * (S[S_RL_HOLD] - pos[0]) - P[P_RL_KV_XY] * vel[0]
    ay = P[P_RL_KP_XY] * (S[S_RL_HOLD + 1] - pos[1]) - P[P_RL_KV_XY] * vel[1]
    az = P[P_RL_KV_Z] * (P[P_RL_V_DESC] - vel[2])
    # horizontal: no drag feed-forward (the air moves with an unknown wind; drifting with it costs no tilt)
    fx = m * ax
    fy = m * ay
    fz = m * (az - G) + P[P_DFV + 2] * vel[2]
    if fz > -0.2 * m * G:
        fz = -0.2 * m * G
    h = math.sqrt(fx * fx + fy * fy)
    # the last metres: level the commanded thrust direction (touch down upright, drift with the wind)
    height = P[P_RL_GROUND_Z] - pos[2]
    tilt = P[P_RL_TILT_MAX] * min(1.0, max(height, 0.0) / P[P_RL_FLARE_H])
    hmax = -fz * math.tan(tilt)
    if h > hmax:
        fx *= hmax / h
        fy *= hmax / h
    S[S_RL_F] = fx
    S[S_RL_F + 1] = fy
    S[S_RL_F + 2] = fz


@kernel
def failure_inner(S, P, q, omega, dt, landed):
    """Failure mode, attitude sample: spin-axis control and allocation to the three rotors; ``S[S_U]``, ``S[S_CMD]``.

    Returns 1 if a rotor is on a limit, else 0.
    """
    k = int(S[S_RL_ROTOR]) - 1
    tmax = P[P_TMAX]
    if landed:
        for i in range(4):
            S[S_U + i] = 0.0
            S[S_CMD + i] = 0.0
        S[S_TC] = 0.0
        return 0
    R = quat_to_rotation(q[0], q[1], q[2], q[3])
    fx, fy, fz = S[S_RL_F], S[S_RL_F + 1], S[S_RL_F + 2]
    if S[S_RL_HOLD + 2] < 0.5:  # no position sample since the detection yet: hold the weight, level
        fx = 0.0
        fy = 0.0
        fz = -P[P_MASS] * G
    fn = math.sqrt(fx * fx + fy * fy + fz * fz)
    # desired thrust direction in body axes (the thrust acts along -e3 of the body)
    nx, ny, nz = mat3T_vec(R, 0, fx / fn, fy / fn, fz / fn)
    p, q_, r = omega[0], omega[1], omega[2]
    b0, b1, b2 = S[S_RL_NBAR], S[S_RL_NBAR + 1], S[S_RL_NBAR + 2]
    ws = p * b0 + q_ * b1 + r * b2
    h = _momentum(P, S, k)
    # relaxed-hover spin axis for this spin rate: the opposite rotor at its bias
    o = _opposite(P, k)
    rho = P[P_RL_RHO]
    t_o = rho * fn / (2.0 + rho)
    tx0 = P[P_WM + o] * t_o
    ty0 = P[P_WM + MAX_ROTORS + o] * t_o
    jx, jy, jz = P[P_J], P[P_J + 4], P[P_J + 8]
    a00 = P[P_DTW] * ws
    a01 = ws * ws * (jy - jz) + ws * h
    a10 = ws * ws * (jz - jx) - ws * h
    a11 = P[P_DTW + 1] * ws
    det = a00 * a11 - a01 * a10
    tl = math.tan(P[P_RL_NTILT_MAX])
    ex = 0.0
    ey = 0.0
    if abs(det) > 1e-9:
        ex = (a11 * tx0 - a01 * ty0) / det
        ey = (-a10 * tx0 + a00 * ty0) / det
        e = math.sqrt(ex * ex + ey * ey)
        if e > tl:
            ex *= tl / e
            ey *= tl / e
    inv = 1.0 / math.sqrt(ex * ex + ey * ey + 1.0)
    b0, b1, b2 = ex * inv, ey * inv, -inv
    S[S_RL_NBAR] = b0
    S[S_RL_NBAR + 1] = b1
    S[S_RL_NBAR + 2] = b2
    S[S_RL_SPIN] = ws
    c = b0 * nx + b1 * ny + b2 * nz
    S[S_RL_AXIS_ERR] = math.acos(max(-1.0, min(1.0, c)))
    # rate command: equilibrium spin plus the turn of n̄ onto n_d
    cx, cy, cz = cross3(b0, b1, b2, nx, ny, nz)
    kn = P[P_RL_KN]
    wdx = ws * b0 + kn * cx
    wdy = ws * b1 + kn * cy
    # roll/pitch torque with the gyroscopic and damping terms cancelled
    Jx, Jy, Jz = mat3_vec(P, P_J, p, q_, r)
    gx, gy, gz = cross3(p, q_, r, Jx, Jy, Jz + h)
    kw = P[P_RL_KW]
    ux, uy, uz = mat3_vec(P, P_J, kw * (wdx - p), kw * (wdy - q_), 0.0)
    tx = ux + gx + P[P_DTW] * p
    ty = uy + gy + P[P_DTW + 1] * q_
    T = fn / max(inv, 0.5)
    T = min(T, P[P_FMAX])
    S[S_TC] = T
    # three rotors: [T, τx, τy] -> thrusts; above T_max the collective gives way
    base = P_RL_AINV + 9 * k
    x0 = P[base] * T + P[base + 1] * tx + P[base + 2] * ty
    x1 = P[base + 3] * T + P[base + 4] * tx + P[base + 5] * ty
    x2 = P[base + 6] * T + P[base + 7] * tx + P[base + 8] * ty
    d = 0.0
    if x0 > tmax and P[base] > 0.0:
        d = max(d, (x0 - tmax) / P[base])
    if x1 > tmax and P[base + 3] > 0.0:
        d = max(d, (x1 - tmax) / P[base + 3])
    if x2 > tmax and P[base + 6] > 0.0:
        d = max(d, (x2 - tmax) / P[base + 6])
    d = min(d, T)
    x0 -= d * P[base]
    x1 -= d * P[base + 3]
    x2 -= d * P[base + 6]
    sat = 0
    j = 0
    for i in range(4):
        if i == k:
            S[S_U + i] = P[P_RL_PROBE]
        else:
            v = x0 if j == 0 else (x1 if j == 1 else x2)
            j += 1
            if v < 0.0:
                v = 0.0
                sat = 1
            elif v > tmax:
                v = tmax
                sat = 1
            S[S_U + i] = v
        S[S_CMD + i] = thrust_to_command(S[S_U + i], tmax, P[P_THR_FAC])
    return sat
