"""Baseline hierarchical controller kernels (DESIGN §4, thesis (14)–(15)).

Each kernel reads gains from the parameter vector ``P`` and keeps its state
(integrators, commands) in ``S``; see :mod:`pmrac_mav.core.layout`.
"""

from __future__ import annotations

import math

from ..jit import kernel
from .layout import (
    P_FMAX, P_FMIN, P_J, P_KATT, P_KIV, P_KIW, P_KP, P_KV, P_KW, P_MASS, P_TILT_MAX,
    P_VMAX_XY, P_VMAX_Z, P_WC_MAX, P_WFF_TAU, P_XIV_MAX, P_XIW_MAX, REF_ACC, REF_POS, REF_VEL,
    S_FC, S_FC_BL, S_QD, S_TILT_LIMITED, S_WC, S_WC_DOT, S_XIV, S_XIW,
)
from .constants import G
from .mathk import bodyz_to_attitude, clamp, cross3, mat3_vec, quat_mul


@kernel
def integrate_clamped(S, i, P, i_max, e0, e1, e2, dt):
    """``x += e dt`` for the integrator ``S[i:i+3]``, each axis clamped to ``±P[i_max + axis]`` (anti-windup)."""
    S[i] = clamp(S[i] + e0 * dt, -P[i_max], P[i_max])
    S[i + 1] = clamp(S[i + 1] + e1 * dt, -P[i_max + 1], P[i_max + 1])
    S[i + 2] = clamp(S[i + 2] + e2 * dt, -P[i_max + 2], P[i_max + 2])


@kernel
def position_loop(S, P, p0, p1, p2, v0, v1, v2, ref, dt, integrate):
    """Thesis (14): baseline force request ``f_c,bl`` (NED, N) into ``S[S_FC_BL]``.

    ``v_c = -sat_vmax(K_p (p - p_d)) + v_d``, ``ẋ_iv = v - v_c`` (clamped),
    ``f_c = -K_v (v - v_c) - K_iv x_iv + m (a_d - g e3)``.  ``ref`` holds
    ``p_d, v_d, a_d, yaw_d``.  The horizontal and vertical parts of the
    velocity command are saturated separately (PX4 style).  The force
    saturation ``sat_fmax`` is applied later, after the adaptive augmentation
    (see :func:`limit_force`).
    """
    m = P[P_MASS]
    cx = -P[P_KP] * (p0 - ref[REF_POS])
    cy = -P[P_KP + 1] * (p1 - ref[REF_POS + 1])
    cz = -P[P_KP + 2] * (p2 - ref[REF_POS + 2])
    h = math.sqrt(cx * cx + cy * cy)
    vmax = P[P_VMAX_XY]
    if h > vmax:
        cx *= vmax / h
        cy *= vmax / h
    cz = clamp(cz, -P[P_VMAX_Z], P[P_VMAX_Z])
    ex = v0 - (cx + ref[REF_VEL])
    ey = v1 - (cy + ref[REF_VEL + 1])
    ez = v2 - (cz + ref[REF_VEL + 2])
    if integrate:
        integrate_clamped(S, S_XIV, P, P_XIV_MAX, ex, ey, ez, dt)
    S[S_FC_BL] = -P[P_KV] * ex - P[P_KIV] * S[S_XIV] + m * ref[REF_ACC]
    S[S_FC_BL + 1] = -P[P_KV + 1] * ey - P[P_KIV + 1] * S[S_XIV + 1] + m * ref[REF_ACC + 1]
    S[S_FC_BL + 2] = -P[P_KV + 2] * ez - P[P_KIV + 2] * S[S_XIV + 2] + m * (ref[REF_ACC + 2] - G)


@kernel
def limit_force(S, P, fx, fy, fz):
    """``sat_fmax`` of (14) and the tilt limit, PX4 priority: vertical thrust first.

    The upward component is clamped to ``[f_min, f_max]``; the horizontal
    part gets what is left of ``f_max`` and at most ``tan(tilt_max)`` of the
    vertical part.  Writes ``S[S_FC]``.
    """
    up = clamp(-fz, P[P_FMIN], P[P_FMAX])
    h = math.sqrt(fx * fx + fy * fy)
    hmax = up * math.tan(P[P_TILT_MAX])
    rest = P[P_FMAX] * P[P_FMAX] - up * up
    if rest < 0.0:
        rest = 0.0
    rest = math.sqrt(rest)
    if rest < hmax:
        hmax = rest
    S[S_TILT_LIMITED] = 0.0
    if h > hmax and h > 0.0:
        fx *= hmax / h
        fy *= hmax / h
        S[S_TILT_LIMITED] = 1.0
    S[S_FC] = fx
    S[S_FC + 1] = fy
    S[S_FC + 2] = -up


@kernel
def desired_attitude(S, yaw):
    """``b3_d = -f_c / |f_c|`` and yaw → ``q_d`` (PX4 bodyzToAttitude); writes ``S[S_QD]``."""
    fx = S[S_FC]
    fy = S[S_FC + 1]
    fz = S[S_FC + 2]
    n = math.sqrt(fx * fx + fy * fy + fz * fz)
    if n < 1e-9:
        bx, by, bz = 0.0, 0.0, 1.0
    else:
        bx, by, bz = -fx / n, -fy / n, -fz / n
    qw, qx, qy, qz = bodyz_to_attitude(bx, by, bz, yaw)
    # keep the hemisphere continuous with the previous set point
    if qw * S[S_QD] + qx * S[S_QD + 1] + qy * S[S_QD + 2] + qz * S[S_QD + 3] < 0.0:
        qw, qx, qy, qz = -qw, -qx, -qy, -qz
    S[S_QD] = qw
    S[S_QD + 1] = qx
    S[S_QD + 2] = qy
    S[S_QD + 3] = qz


@kernel
def attitude_loop(S, P, qw, qx, qy, qz, dt):
    """Rate command ``w_c = 2 K_att sign(q_e.w) q_e.xyz``, ``q_e = q⁻¹ ⊗ q_d`` (clamped).

    Also updates the filtered derivative ``w_c_dot`` used by the
    ``J w_c_dot`` feed-forward of (15) when ``P_WFF_TAU > 0``.
    """
    ew, ex, ey, ez = quat_mul(qw, -qx, -qy, -qz, S[S_QD], S[S_QD + 1], S[S_QD + 2], S[S_QD + 3])
    sgn = 1.0 if ew >= 0.0 else -1.0
    tau = P[P_WFF_TAU]
    e = (ex, ey, ez)
    for i in range(3):
        wc = clamp(2.0 * P[P_KATT + i] * sgn * e[i], -P[P_WC_MAX + i], P[P_WC_MAX + i])
        if tau > 0.0 and dt > 0.0:
            raw = (wc - S[S_WC + i]) / dt
            a = dt / (tau + dt)
            S[S_WC_DOT + i] += a * (raw - S[S_WC_DOT + i])
        else:
            S[S_WC_DOT + i] = 0.0
        S[S_WC + i] = wc


@kernel
def rate_loop(S, P, wx, wy, wz, dt, integrate):
    """Thesis (15): ``τ_c = -K_w w_e - K_iw x_iw + w_c^× J w + J w_c_dot`` (FRD, N m).

    Returns the baseline torque as a tuple; the integrator ``x_iw`` is
    clamped (anti-windup) and held while ``integrate`` is false (landed).
    """
    wcx = S[S_WC]
    wcy = S[S_WC + 1]
    wcz = S[S_WC + 2]
    e0 = wx - wcx
    e1 = wy - wcy
    e2 = wz - wcz
    if integrate:
        integrate_clamped(S, S_XIW, P, P_XIW_MAX, e0, e1, e2, dt)
    jw0, jw1, jw2 = mat3_vec(P, P_J, wx, wy, wz)
    jd0, jd1, jd2 = mat3_vec(P, P_J, S[S_WC_DOT], S[S_WC_DOT + 1], S[S_WC_DOT + 2])
    c0, c1, c2 = cross3(wcx, wcy, wcz, jw0, jw1, jw2)
    t0 = -P[P_KW] * e0 - P[P_KIW] * S[S_XIW] + c0 + jd0
    t1 = -P[P_KW + 1] * e1 - P[P_KIW + 1] * S[S_XIW + 1] + c1 + jd1
    t2 = -P[P_KW + 2] * e2 - P[P_KIW + 2] * S[S_XIW + 2] + c2 + jd2
    return t0, t1, t2
