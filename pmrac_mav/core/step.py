"""The two entry points of the controller: the outer (position) and inner (attitude/rate) step.

``outer_step`` runs on each position sample, ``inner_step`` on each attitude
sample (PX4: vehicle_local_position and vehicle_attitude/angular_velocity).
Both take the time stamp of the sample, clamp the measured ``dt`` to
``[dt_min, dt_max]`` and reject non-finite inputs (counted in
``S[S_REJECTED]``; the previous output stays).
"""

from __future__ import annotations

import math

from ..jit import kernel
from .adaptive import attitude_predictor, position_predictor, combine_hierarchical
from .allocation import allocate, sherman_morrison_setup, thrust_to_command
from .baseline import attitude_loop, desired_attitude, limit_force, position_loop, rate_loop
from .layout import (
    MAX_ROTORS, P_NROT, P_RELEASE_S, P_RL_ENABLE, S_LOW_T, S_PROBE, P_B4INV,
    ARCH_BASELINE, ARCH_HIERARCHICAL, ARCH_UNIFIED, P_ALLOC_LMIN, P_ARCH, P_CANCEL_W, P_DT_MAX, P_DT_MIN, P_FAST_E,
    P_FMAX, P_PARAM,
    P_TAU_M, P_THR_FAC, P_TMAX, PARAM_DIAGONAL, REF_YAW,
    S_ALLOC_STATIC, S_ARMED, S_CMD, S_FC, S_FC_BL, S_FROZEN, S_LAM_ALLOC, S_LAM_ATT, S_LAM_HAT, S_LAM_POS, S_LANDED, S_NACC,
    S_NACC_T, S_N_PREV, S_REF, S_REJECTED, S_RL_MODE, S_SATURATED, S_SAVG, S_SLAG, S_T_INNER, S_T_OUTER, S_TAU,
    S_TC, S_TH_AP_ATT, S_TH_AP_POS, S_TH_D_ATT, S_TH_D_POS, S_TH_D_POS_Q, S_THD_POS_F, S_FAST_W, S_U, S_V_PREV,
    S_W_PREV, S_XIV, S_XIW, P_IN_DELAY, S_SCR, S_UH_HEAD, S_UH_T, S_UH_U, U_HIST, UH_EMPTY,
)
from .mathk import clamp, quat_body_z
from .rotor_loss import failure_inner, failure_outer, monitor, restore_estimates, snapshot_estimates


@kernel
def _finite(a, b, c, d, e, f, g):
    return (math.isfinite(a) and math.isfinite(b) and math.isfinite(c) and math.isfinite(d)
            and math.isfinite(e) and math.isfinite(f) and math.isfinite(g))


QUAT_NORM_TOL = 0.1
"""A measured attitude quaternion whose norm is off 1 by more than this is rejected (a zero or
garbage quaternion is no attitude; the companion's sample gate uses the same bound)."""


@kernel
def _unit_quat(q):
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return abs(n - 1.0) <= QUAT_NORM_TOL


@kernel
def _dt(S, i_t, P, t):
    prev = S[i_t]
    S[i_t] = t
    if prev < 0.0:
        return -1.0
    return clamp(t - prev, P[P_DT_MIN], P[P_DT_MAX])


@kernel
def _adapting(S, P):
    return (int(P[P_ARCH]) != ARCH_BASELINE and S[S_ARMED] > 0.5 and S[S_LANDED] < 0.5
            and S[S_FROZEN] < 0.5 and S[S_RL_MODE] < 0.5)


@kernel
def cancel_filter(S, P, dt, reset):
    """Low-pass of ``θ̂_d,pos`` before it enters ``f_c`` (first order, ``P_CANCEL_W`` rad/s).

    The estimator itself stays fast; the command only gets its content below
    the cancellation bandwidth (L1-adaptive-control style separation of
    estimation and control).  Exact discretisation; ``P_CANCEL_W = 0``
    passes θ̂_d through unchanged.
    """
    w = P[P_CANCEL_W]
    # horizontally the fast estimate weighted with the quiet one (adaptive.select_estimate)
    fw = S[S_FAST_W] if P[P_FAST_E] > 0.0 else 1.0
    src0 = fw * S[S_TH_D_POS] + (1.0 - fw) * S[S_TH_D_POS_Q]
    src1 = fw * S[S_TH_D_POS + 1] + (1.0 - fw) * S[S_TH_D_POS_Q + 1]
    src = (src0, src1, S[S_TH_D_POS + 2])
    if w <= 0.0 or reset:
        for j in range(3):
            S[S_THD_POS_F + j] = src[j]
        return
    a = math.exp(-w * dt)
    for j in range(3):
        S[S_THD_POS_F + j] = a * S[S_THD_POS_F + j] + (1.0 - a) * src[j]


@kernel
def outer_step(S, P, t, pos, vel, q, ref):
    """Position loop (14) with the position P-MRAC augmentation (§5.2).

    ``pos``/``vel`` NED, ``q`` [w,x,y,z] FRD→NED, ``ref`` = p_d(3), v_d(3),
    a_d(3), yaw_d.  Leaves ``f_c`` and ``q_d`` in ``S``.  Returns 0, or -1 if
    the input was rejected.
    """
    if not (_finite(t, pos[0], pos[1], pos[2], vel[0], vel[1], vel[2])
            and _finite(q[0], q[1], q[2], q[3], ref[0], ref[1], ref[2])
            and _finite(ref[3], ref[4], ref[5], ref[6], ref[7], ref[8], ref[9]) and _unit_quat(q)):
        S[S_REJECTED] += 1.0
        return -1
    for i in range(10):
        S[S_REF + i] = ref[i]
    dt = _dt(S, S_T_OUTER, P, t)
    arch = int(P[P_ARCH])
    first = dt < 0.0
    if first:
        dt = 0.0
    # interval average of (-R e3) sᵀ accumulated by the inner loop; without it
    # (no inner sample since the last outer one) the predictor only re-syncs
    have_n = S[S_NACC_T] > 0.0
    if have_n:
        for j in range(3 * MAX_ROTORS):
            S[S_N_PREV + j] = S[S_NACC + j] / S[S_NACC_T]
            S[S_NACC + j] = 0.0
        S[S_NACC_T] = 0.0
    if arch == ARCH_HIERARCHICAL and _adapting(S, P):
        combine_hierarchical(S, P, int(P[P_PARAM]))
    if arch != ARCH_BASELINE:
        position_predictor(S, P, arch == ARCH_UNIFIED, vel[0], vel[1], vel[2], dt,
                           _adapting(S, P) and not first and have_n)
    integrate = S[S_ARMED] > 0.5 and S[S_LANDED] < 0.5
    position_loop(S, P, pos[0], pos[1], pos[2], vel[0], vel[1], vel[2], ref, dt, integrate)
    fx = S[S_FC_BL]
    fy = S[S_FC_BL + 1]
    fz = S[S_FC_BL + 2]
    if arch != ARCH_BASELINE:
        # f_c <- f_c,bl - (φ_x θ̂_Ap + θ̂_d), θ̂_d through the cancellation filter
        cancel_filter(S, P, dt, first)
        fx -= vel[0] * S[S_TH_AP_POS] + S[S_THD_POS_F]
        fy -= vel[1] * S[S_TH_AP_POS + 1] + S[S_THD_POS_F + 1]
        fz -= vel[2] * S[S_TH_AP_POS + 2] + S[S_THD_POS_F + 2]
    limit_force(S, P, fx, fy, fz)
    desired_attitude(S, ref[REF_YAW])
    if S[S_RL_MODE] > 0.5:
        failure_outer(S, P, pos, vel)
    S[S_V_PREV] = vel[0]
    S[S_V_PREV + 1] = vel[1]
    S[S_V_PREV + 2] = vel[2]
    return 0


@kernel
def release_rotors(S, P, Tc, l, m, yaw, dt, lam_alloc):
    """Over-actuated vehicles (n > 4): release a rotor that stays estimated lost.

    A rotor whose attitude-channel ``λ̂`` has been below the allocation floor
    for ``P_RELEASE_S`` seconds is released: the generalised inverse gets
    weight 0 for it (the others carry its share) and it is commanded with a
    probe thrust, its nominal static share ``(B_4⁺ ν)_i``, so that it shows —
    and ``λ̂`` learns — as soon as it works again; once ``λ̂`` is back above
    the floor it rejoins.  ``lam_alloc[i]`` of a released rotor becomes its
    unfloored ``λ̂`` (the allocator takes ``λ̂_i p_i`` off ``ν``).  Shorter
    dips keep the floor (a short outage on a quad, docs/ADAPTIVE_EDGES.md).
    """
    nr = int(P[P_NROT])
    hold = P[P_RELEASE_S]
    lo = P[P_ALLOC_LMIN]
    for i in range(nr):
        lam = S[S_LAM_ATT + i]
        if lam < lo:
            S[S_LOW_T + i] += dt
        else:
            S[S_LOW_T + i] = 0.0
        S[S_PROBE + i] = 0.0
        if hold > 0.0 and S[S_LOW_T + i] >= hold:
            p = clamp(Tc / nr, 0.0, P[P_TMAX])
            if p > 0.0:
                S[S_PROBE + i] = p
                lam_alloc[i] = 0.0


@kernel
def _lag_segment(S, i, u, h, tau):
    """Motor lag of rotor ``i`` over ``h`` seconds at command ``u``; returns the integral of its thrust."""
    s0 = S[S_SLAG + i]
    if tau > 0.0:
        a = math.exp(-h / tau)
        S[S_SLAG + i] = u + (s0 - u) * a
        return u * h + (s0 - u) * tau * (1.0 - a)
    S[S_SLAG + i] = u
    return u * h


@kernel
def applied_thrust(S, P, t, dt, nr, first):
    """Thrust applied over the interval the new measurement describes, into ``S_SAVG`` (and ``S_SLAG``).

    The motor-lag model (``τ_m``) driven by what was sent.  Without a loop delay the interval is
    ``(t - dt, t]`` and the command in force is the last one sent.  With a loop delay
    ``D = D_act + D_meas`` (``P_IN_DELAY``; a command reaches the motors ``D_act`` after it is sent,
    a measurement reaches the controller ``D_meas`` after it is taken) the measurement that
    arrives at ``t`` was made by the commands sent over ``(t - dt - D, t - D]``: the command sent
    at ``t_j`` is in force, as the measurements see it, from ``t_j + D`` on.  The lag is integrated
    over the interval piecewise over the commands in force in it (the history ``S_UH_*`` of what
    was sent, with its send times) and ``S_SAVG`` is the interval's mean — so the predictors
    compare each measurement with the thrust that made it, not with thrust the vehicle has not
    felt yet.  ``D`` up to ``U_HIST - 1`` inner periods; before the first command the lag holds.
    """
    tau = P[P_TAU_M]
    D = P[P_IN_DELAY]
    if D <= 0.0:
        for i in range(nr):
            u = S[S_U + i]
            s0 = S[S_SLAG + i]
            if tau > 0.0 and dt > 0.0:
                a = math.exp(-dt / tau)
                S[S_SLAG + i] = u + (s0 - u) * a
                S[S_SAVG + i] = u + (s0 - u) * tau / dt * (1.0 - a)
            else:
                S[S_SLAG + i] = u
                S[S_SAVG + i] = u
        return
    # record the command in force since the previous step (sent then, at t - dt)
    h = int(S[S_UH_HEAD])
    if not first:
        h = (h + 1) % U_HIST
        S[S_UH_HEAD] = h
        S[S_UH_T + h] = t - dt
        for i in range(nr):
            S[S_UH_U + h * MAX_ROTORS + i] = S[S_U + i]
    if dt <= 0.0:
        for i in range(nr):
            S[S_SAVG + i] = S[S_SLAG + i]
        return
    x0 = t - dt
    x1 = t
    acc = S[S_SCR:S_SCR + MAX_ROTORS]
    for i in range(nr):
        acc[i] = 0.0
    cur = -1          # entry in force at the start of the window (-1: none known: hold the lag state)
    seg = x0
    for k in range(U_HIST):          # oldest to newest
        j = (h + 1 + k) % U_HIST
        tj = S[S_UH_T + j]
        if tj <= UH_EMPTY:
            continue
        on = tj + D                  # this command shows from here
        if on <= x0:
            cur = j
            continue
        if on >= x1:
            break
        for i in range(nr):
            u = S[S_UH_U + cur * MAX_ROTORS + i] if cur >= 0 else S[S_SLAG + i]
            acc[i] += _lag_segment(S, i, u, on - seg, tau)
        seg = on
        cur = j
    for i in range(nr):
        u = S[S_UH_U + cur * MAX_ROTORS + i] if cur >= 0 else S[S_SLAG + i]
        acc[i] += _lag_segment(S, i, u, x1 - seg, tau)
        S[S_SAVG + i] = acc[i] / dt


@kernel
def inner_step(S, P, t, q, omega, mix):
    """Attitude and rate loops (15), attitude P-MRAC (§5.1), adaptive allocation (§6).

    Leaves the rotor thrusts (N) in ``S[S_U]`` and the normalised motor
    commands in ``S[S_CMD]``.  Returns 1 if a rotor is on a limit, 0 if not,
    -1 if the input was rejected.
    """
    if not (_finite(t, q[0], q[1], q[2], q[3], omega[0], omega[1]) and math.isfinite(omega[2])
            and _unit_quat(q)):
        S[S_REJECTED] += 1.0
        return -1
    dt = _dt(S, S_T_INNER, P, t)
    first = dt < 0.0
    if first:
        dt = 0.0
    arch = int(P[P_ARCH])
    armed = S[S_ARMED] > 0.5
    landed = S[S_LANDED] > 0.5
    nr = int(P[P_NROT])
    applied_thrust(S, P, t, dt, nr, first)
    bzx, bzy, bzz = quat_body_z(q[0], q[1], q[2], q[3])
    for i in range(nr):
        sa = S[S_SAVG + i] * dt
        S[S_NACC + i] -= bzx * sa
        S[S_NACC + MAX_ROTORS + i] -= bzy * sa
        S[S_NACC + 2 * MAX_ROTORS + i] -= bzz * sa
    S[S_NACC_T] += dt
    if monitor(S, P, t, omega, dt, armed and not landed and not first) == 2:
        restore_estimates(S, t)
    elif S[S_RL_MODE] < 0.5 and P[P_RL_ENABLE] > 0.5 and arch != ARCH_BASELINE:
        snapshot_estimates(S, t)  # only a failure mode hands back, only adaptive laws have estimates
    if arch != ARCH_BASELINE:
        param = int(P[P_PARAM]) if arch == ARCH_HIERARCHICAL else PARAM_DIAGONAL
        attitude_predictor(S, P, param, omega[0], omega[1], omega[2], S[S_SAVG:S_SAVG + MAX_ROTORS], dt,
                           _adapting(S, P) and not first)
    S[S_W_PREV] = omega[0]
    S[S_W_PREV + 1] = omega[1]
    S[S_W_PREV + 2] = omega[2]
    if not armed:
        for i in range(3):
            S[S_XIW + i] = 0.0
            S[S_XIV + i] = 0.0
        for i in range(nr):
            S[S_U + i] = 0.0
            S[S_CMD + i] = 0.0
        S[S_TC] = 0.0
        return 0
    attitude_loop(S, P, q[0], q[1], q[2], q[3], dt)
    t0, t1, t2 = rate_loop(S, P, omega[0], omega[1], omega[2], dt, not landed)
    if arch != ARCH_BASELINE:
        # τ_c <- τ_c,bl - (φ_x θ̂_Ap + θ̂_d)
        t0 -= omega[0] * S[S_TH_AP_ATT] + S[S_TH_D_ATT]
        t1 -= omega[1] * S[S_TH_AP_ATT + 1] + S[S_TH_D_ATT + 1]
        t2 -= omega[2] * S[S_TH_AP_ATT + 2] + S[S_TH_D_ATT + 2]
    S[S_TAU] = t0
    S[S_TAU + 1] = t1
    S[S_TAU + 2] = t2
    # collective thrust: projection of f_c on the current body axis, T_c = -f_cᵀ R e3
    Tc = clamp(-(S[S_FC] * bzx + S[S_FC + 1] * bzy + S[S_FC + 2] * bzz), 0.0, P[P_FMAX])
    S[S_TC] = Tc
    # the allocator acts on λ̂ floored at P_ALLOC_LMIN: a rotor estimated lost
    # is still commanded, so it shows (and λ̂ learns) when it works again
    lo = P[P_ALLOC_LMIN]
    for i in range(nr):
        S[S_LAM_ALLOC + i] = max(S[S_LAM_ATT + i], lo)
        S[S_LAM_ALLOC + MAX_ROTORS + i] = max(S[S_LAM_POS + i], lo)
    lam_att = S[S_LAM_ALLOC:S_LAM_ALLOC + MAX_ROTORS]
    lam_pos = S[S_LAM_ALLOC + MAX_ROTORS:S_LAM_ALLOC + 2 * MAX_ROTORS]
    mode = 0
    if arch == ARCH_UNIFIED:
        mode = 1 if nr == 4 else 3
        for i in range(nr):
            S[S_LAM_HAT + i] = S[S_LAM_ATT + i]
        if mode == 3:
            release_rotors(S, P, Tc, t0, t1, t2, dt, lam_att)
    elif arch == ARCH_HIERARCHICAL:
        mode = 2
        sherman_morrison_setup(S, P, lam_att, lam_pos)
        for i in range(4):
            S[S_LAM_HAT + i] = 0.75 * S[S_LAM_ATT + i] + 0.25 * S[S_LAM_POS + i]
    u = S[S_U:S_U + MAX_ROTORS]
    sat = allocate(S, P, mode, lam_att, Tc, t0, t1, t2, mix, u)
    if mode != 0 and sat:
        # Λ̂⁻¹ amplifies the demand on a weak rotor; when that demand is
        # infeasible, PX4's sequential desaturation gives roll/pitch priority and
        # can lower every rotor to nothing (a stopped rotor at 1/0.3 of its share).
        # If the estimated delivered collective thrust falls below half of
        # T_c, allocate with the static mixer instead, as the baseline does.
        t_hat = 0.0
        for i in range(nr):
            t_hat += lam_pos[i] * u[i]
        if t_hat < 0.5 * Tc:
            sat = allocate(S, P, 0, lam_att, Tc, t0, t1, t2, mix, u)
            S[S_ALLOC_STATIC] += 1.0
    for i in range(nr):
        S[S_CMD + i] = thrust_to_command(u[i], P[P_TMAX], P[P_THR_FAC])
    if S[S_RL_MODE] > 0.5:
        sat = failure_inner(S, P, q, omega, dt, landed)
    S[S_SATURATED] = sat
    return sat
