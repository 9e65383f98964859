"""Predictor-based MRAC kernels (DESIGN §5, thesis (2)–(11), 3.4–3.6).

Discretisation (DESIGN §5.5).  With ``L = A + K_pred`` the predictor
``x̂' = A x̂ + B(ν̂_act + φθ̂) + k(x) + L(x - x̂)`` is
``x̂' = -K_pred x̂ + K_pred x + F`` with the forcing
``F = A x + B(ν̂_act + φθ̂) + k(x)`` built from *measured* quantities.  Over
one sample interval the forcing is held, the measured state moves linearly
between its two samples, and the ``-K_pred`` part is integrated exactly (see
:func:`predictor_propagate`), which is stable for any ``K_pred·dt``.  The interval's forcing uses the
thrusts actually applied over it (the motor-lag model of the thrusts that
were sent, averaged over the interval), the estimates valid during it and the
state at its start; the update laws use the error at its end, forward Euler.

Every θ̂ is updated through the Lavretsky–Wise projection; every
effectiveness estimate is saturated to ``[λ_min, λ_max]`` in rotor space.

Beyond the thesis (docs/ADAPTIVE_EDGES.md): the thrust-channel λ̂ law learns
from the vertical predictor error only (``P_LAM_HORIZ``), and θ̂_d,pos,D
leaks to zero (``P_D_LEAK_D``), so that the collective (mass-ambiguous)
effectiveness, the per-rotor pattern and the disturbance stay apart; on a quad
the attitude λ̂'s yaw pattern, which only the weak yaw moment shows, moves to
its sparsest value (``P_YAW_SPARSE``, :func:`yaw_pattern_pull`); an optional
quiet horizontal disturbance estimator runs beside the thesis' one and is what
``f_c`` uses while the fast predictor's error is sensor noise (docs/GAINS.md,
off by default); the
gains in ``P`` are already normalised to the vehicle by
:func:`pmrac_mav.controller.build_parameters`.
"""

from __future__ import annotations

import math

from ..jit import kernel
from .constants import G
from .mathk import cross3, mat3T_vec, mat3_vec, mat34_vec, mat3n_col_dot, mat3n_vec, mat4T_vec, mat4_vec
from .layout import (
    MAX_ROTORS, P_NROT, P_SPARSE_EPS, P_SPARSE_LEAK, P_YAW_SPARSE, S_SCR,
    P_AP_MAX_ATT, P_AP_MAX_POS, P_BL, P_BLINV, P_D_MAX_ATT, P_D_MAX_POS, P_DFV, P_DM, P_DTW,
    P_D_LEAK_D, P_DZ_ATT, P_DZ_POS, P_FAST_E, P_FAST_HOLD, P_FAST_OFF_TAU, P_G_D_POS_Q, P_KPRED_POS_Q, P_EMOD, P_F2D, P_G_AP_ATT, P_G_AP_POS, P_G_D_ATT, P_G_D_POS,
    P_G_L_ATT, P_G_L_POS, P_J, P_JINV, P_LAM_HORIZ, P_KPRED_ATT, P_KPRED_POS, P_LMAX, P_LMIN, P_MASS,
    P_MM_HI, P_MM_LO, P_PROJ_EPS, P_SIGMA, P_UMR, P_VM, P_WM,
    PARAM_FULL, PARAM_SYMMETRIC,
    S_E_ATT, S_E_POS, S_FAST_T, S_FAST_W, S_LAM_ATT, S_LAM_POS, S_LMM_FULL, S_LMM_SYM, S_LTT, S_N_PREV,
    S_TH_AP_ATT, S_TH_AP_POS, S_TH_D_ATT, S_TH_D_POS, S_TH_D_POS_Q, S_V_HAT, S_V_HAT_Q, S_V_PREV, S_W_HAT,
    S_W_PREV,
)


@kernel
def projection(t0, t1, t2, y0, y1, y2, theta_max, eps):
    """Lavretsky–Wise projection ``Proj(θ, y)`` (Robust and Adaptive Control, §11.4).

    ``f(θ) = ((1+ε)|θ|² - θ_max²)/(ε θ_max²)``, ``∇f = 2(1+ε)θ/(ε θ_max²)``;
    if ``f > 0`` and ``yᵀ∇f > 0`` return ``y - ∇f ∇fᵀ y f / |∇f|²``, else ``y``.
    Properties (tested): ``(θ - θ*)ᵀ (Proj(θ, y) - y) ≤ 0`` for ``|θ*| ≤ θ_max/√(1+ε)``,
    and ``θ' = Proj(θ, y)`` keeps ``|θ| ≤ θ_max``.
    """
    tm2 = theta_max * theta_max
    n2 = t0 * t0 + t1 * t1 + t2 * t2
    f = ((1.0 + eps) * n2 - tm2) / (eps * tm2)
    if f <= 0.0:
        return y0, y1, y2
    c = 2.0 * (1.0 + eps) / (eps * tm2)
    g0 = c * t0
    g1 = c * t1
    g2 = c * t2
    gy = g0 * y0 + g1 * y1 + g2 * y2
    if gy <= 0.0:
        return y0, y1, y2
    gg = g0 * g0 + g1 * g1 + g2 * g2
    k = gy * f / gg
    return y0 - k * g0, y1 - k * g1, y2 - k * g2


@kernel
def update_theta(S, i0, y0, y1, y2, P, i_gamma, theta_max, e_norm, dt):
    """``θ̂ += dt Γ Proj(θ̂, y - σθ̂ - σ_e|e|θ̂)`` for the 3-vector at ``S[i0:i0+3]``.

    ``Γ = diag(P[i_gamma:i_gamma+3])``; the projection is applied to ``y``
    (Lavretsky–Wise with a diagonal Γ project ``Γ y``; with the bound
    enforced radially below this makes no difference to the guarantee).

    The optional σ- and e-modification leakages (off by default) are applied
    before projection.  Forward Euler can step a hair past the projection
    boundary, so the result is finally clamped radially to ``θ_max``.
    """
    g0 = P[i_gamma]
    g1 = P[i_gamma + 1]
    g2 = P[i_gamma + 2]
    if g0 <= 0.0 and g1 <= 0.0 and g2 <= 0.0:
        return
    t0 = S[i0]
    t1 = S[i0 + 1]
    t2 = S[i0 + 2]
    leak = P[P_SIGMA] + P[P_EMOD] * e_norm
    if leak > 0.0:
        y0 -= leak * t0
        y1 -= leak * t1
        y2 -= leak * t2
    p0, p1, p2 = projection(t0, t1, t2, y0, y1, y2, theta_max, P[P_PROJ_EPS])
    t0 += dt * g0 * p0
    t1 += dt * g1 * p1
    t2 += dt * g2 * p2
    n = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
    if n > theta_max:
        t0 *= theta_max / n
        t1 *= theta_max / n
        t2 *= theta_max / n
    S[i0] = t0
    S[i0 + 1] = t1
    S[i0 + 2] = t2


@kernel
def predictor_propagate(S, i_hat, i_meas_prev, k0, k1, k2, F0, F1, F2, x0, x1, x2, dt):
    """Exact solution of ``x̂' = -K x̂ + K x(t) + F`` over ``dt``.

    ``F`` is held; the measured state ``x(t)`` goes linearly from its value at
    the start of the interval (``S[i_meas_prev]``) to the new sample ``x``
    (first-order hold), so that a vehicle that accelerates does not leave a
    lag of ``a·dt/2`` in the predictor error for the laws to learn::

        x̂⁺ = a x̂ + (1 - a)(x_prev + F/K) + (x - x_prev)(1 - (1 - a)/(K dt)),  a = e^{-K dt}

    Stable for any ``K dt``; ``K → 0`` gives ``x̂⁺ = x̂ + F dt``.
    """
    ks = (k0, k1, k2)
    Fs = (F0, F1, F2)
    xs = (x0, x1, x2)
    for i in range(3):
        k = ks[i]
        xp = S[i_meas_prev + i]
        if k > 1e-9 and dt > 0.0:
            a = math.exp(-k * dt)
            S[i_hat + i] = (a * S[i_hat + i] + (1.0 - a) * (xp + Fs[i] / k)
                            + (xs[i] - xp) * (1.0 - (1.0 - a) / (k * dt)))
        else:
            S[i_hat + i] += dt * Fs[i]


@kernel
def predictor_error(S, P, i_hat, i_meas_prev, i_kpred, i_err, F0, F1, F2, x0, x1, x2, dt):
    """Propagate the predictor over the interval, store ``e = x - x̂`` at ``S[i_err]``, return ``|e|``."""
    predictor_propagate(S, i_hat, i_meas_prev, P[i_kpred], P[i_kpred + 1], P[i_kpred + 2], F0, F1, F2,
                        x0, x1, x2, dt)
    e0 = x0 - S[i_hat]
    e1 = x1 - S[i_hat + 1]
    e2 = x2 - S[i_hat + 2]
    S[i_err] = e0
    S[i_err + 1] = e1
    S[i_err + 2] = e2
    return math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)


@kernel
def predictor_reset(S, i_hat, i_err, x0, x1, x2):
    """Not adapting: the predictor state is the measurement and its error is zero."""
    S[i_hat] = x0
    S[i_hat + 1] = x1
    S[i_hat + 2] = x2
    S[i_err] = 0.0
    S[i_err + 1] = 0.0
    S[i_err + 2] = 0.0


@kernel
def clip_lambda(lam, P):
    lo = P[P_LMIN]
    hi = P[P_LMAX]
    for i in range(int(P[P_NROT])):
        if lam[i] < lo:
            lam[i] = lo
        elif lam[i] > hi:
            lam[i] = hi


@kernel
def set_lmm_sym(S, P, lam):
    """``λ̂_MM = B_Λ λ̂`` (22): the symmetric attitude estimate of a per-rotor ``λ̂``."""
    lmm = mat4_vec(P, P_BL, lam)
    for k in range(4):
        S[S_LMM_SYM + k] = lmm[k]


# --------------------------------------------------------------- attitude (3.5)
@kernel
def torque_hat(S, P, param, s):
    """Estimated applied torque ``W_M Λ̂ s`` for the attitude parametrisation in use."""
    if param == PARAM_FULL:
        # U_Mr diag(D_M) Λ̂_MM V_Mᵀ s
        c0, c1, c2, c3 = mat4T_vec(P, P_VM, s)
        l0, l1, l2 = mat34_vec(S, S_LMM_FULL, c0, c1, c2, c3)
        return mat3_vec(P, P_UMR, P[P_DM] * l0, P[P_DM + 1] * l1, P[P_DM + 2] * l2)
    t0 = 0.0
    t1 = 0.0
    t2 = 0.0
    for i in range(int(P[P_NROT])):
        a = S[S_LAM_ATT + i] * s[i]
        t0 += P[P_WM + i] * a
        t1 += P[P_WM + MAX_ROTORS + i] * a
        t2 += P[P_WM + 2 * MAX_ROTORS + i] * a
    return t0, t1, t2


@kernel
def attitude_predictor(S, P, param, wx, wy, wz, s_avg, dt, adapt):
    """Attitude predictor and laws (DESIGN §5.1; thesis 3.5, (11), (24)).

    ``x = w``, ``A = -J⁻¹ D_tw``, ``B = J⁻¹``, ``k(w) = -J⁻¹ w^× J w`` with the
    measured ``w`` (the thesis writes ŵ there, which leaves an uncancelled
    term in (7)); ``φ θ = diag(w) θ_Ap + θ_d``.  Laws with ``Bᵀ e = J⁻¹ e``:

    - ``θ̂_Ap' = Γ Proj(diag(w) J⁻¹ e)``, ``θ̂_d' = Γ Proj(J⁻¹ e)``;
    - ``diagonal`` (11): ``λ̂' = Γ_λ diag(s) W_Mᵀ J⁻¹ e``;
    - ``symmetric`` (24): ``λ̂_MM' = Γ_Λ B_Λ⁻ᵀ diag(s) W_Mᵀ J⁻¹ e``, ``λ̂ = B_Λ⁻¹ λ̂_MM``;
    - ``full`` (law after (20)): ``Λ̂_MM' = Γ_Λ D_M U_Mrᵀ J⁻¹ e sᵀ V_M``
      (the thesis writes ``D_Mᵀ``; ``D_M`` is diagonal so they agree).

    ``s_avg`` is the applied rotor thrust over the interval.  Writes the
    error to ``S[S_E_ATT]``.  With ``adapt`` false the predictor is reset to
    the measurement and nothing is learned (on the ground, disarmed, frozen).
    """
    if not adapt:
        predictor_reset(S, S_W_HAT, S_E_ATT, wx, wy, wz)
        return
    # forcing over the interval, from the rate at its start (S_W_PREV)
    w0 = S[S_W_PREV]
    w1 = S[S_W_PREV + 1]
    w2 = S[S_W_PREV + 2]
    th0, th1, th2 = torque_hat(S, P, param, s_avg)
    jw0, jw1, jw2 = mat3_vec(P, P_J, w0, w1, w2)
    c0, c1, c2 = cross3(w0, w1, w2, jw0, jw1, jw2)
    # total torque: τ̂ + diag(w)θ_Ap + θ_d - D_tw w - w × J w
    m0 = th0 + w0 * S[S_TH_AP_ATT] + S[S_TH_D_ATT] - P[P_DTW] * w0 - c0
    m1 = th1 + w1 * S[S_TH_AP_ATT + 1] + S[S_TH_D_ATT + 1] - P[P_DTW + 1] * w1 - c1
    m2 = th2 + w2 * S[S_TH_AP_ATT + 2] + S[S_TH_D_ATT + 2] - P[P_DTW + 2] * w2 - c2
    F0, F1, F2 = mat3_vec(P, P_JINV, m0, m1, m2)
    en = predictor_error(S, P, S_W_HAT, S_W_PREV, P_KPRED_ATT, S_E_ATT, F0, F1, F2, wx, wy, wz, dt)
    if en <= P[P_DZ_ATT]:
        return
    # Bᵀ e = J⁻¹ e (J symmetric)
    b0, b1, b2 = mat3_vec(P, P_JINV, S[S_E_ATT], S[S_E_ATT + 1], S[S_E_ATT + 2])
    update_theta(S, S_TH_AP_ATT, w0 * b0, w1 * b1, w2 * b2, P, P_G_AP_ATT, P[P_AP_MAX_ATT], en, dt)
    update_theta(S, S_TH_D_ATT, b0, b1, b2, P, P_G_D_ATT, P[P_D_MAX_ATT], en, dt)
    gl = P[P_G_L_ATT]
    if gl <= 0.0:
        return
    lam = S[S_LAM_ATT:S_LAM_ATT + MAX_ROTORS]
    if param == PARAM_FULL:
        # Λ̂_MM' = Γ_Λ D_M U_Mrᵀ J⁻¹ e sᵀ V_M, clipped to its box
        r0, r1, r2 = mat3T_vec(P, P_UMR, b0, b1, b2)
        gj = (P[P_DM] * r0, P[P_DM + 1] * r1, P[P_DM + 2] * r2)
        cs = mat4T_vec(P, P_VM, s_avg)
        for k in range(4):
            ck = cs[k]
            for j in range(3):
                idx = 4 * j + k
                v = S[S_LMM_FULL + idx] + dt * gl * gj[j] * ck
                if v < P[P_MM_LO + idx]:
                    v = P[P_MM_LO + idx]
                elif v > P[P_MM_HI + idx]:
                    v = P[P_MM_HI + idx]
                S[S_LMM_FULL + idx] = v
        # closest diagonal λ (least squares) for the allocator
        for i in range(4):
            acc = 0.0
            for idx in range(12):
                acc += P[P_F2D + 12 * i + idx] * S[S_LMM_FULL + idx]
            lam[i] = acc
        clip_lambda(lam, P)
        return
    # g_i = s_i (W_Mᵀ J⁻¹ e)_i
    nr = int(P[P_NROT])
    g = S[S_SCR:S_SCR + MAX_ROTORS]
    for i in range(nr):
        g[i] = s_avg[i] * mat3n_col_dot(P, P_WM, MAX_ROTORS, i, b0, b1, b2)
    if param == PARAM_SYMMETRIC:
        # λ̂_MM += dt Γ B_Λ⁻ᵀ g ; λ̂ = B_Λ⁻¹ λ̂_MM ; saturate in rotor space ; λ̂_MM = B_Λ λ̂
        dm = mat4T_vec(P, P_BLINV, g)
        for k in range(4):
            S[S_LMM_SYM + k] += dt * gl * dm[k]
        lam_new = mat4_vec(P, P_BLINV, S[S_LMM_SYM:S_LMM_SYM + 4])
        for i in range(4):
            lam[i] = lam_new[i]
        yaw_pattern_pull(lam, P, dt)
        clip_lambda(lam, P)
        set_lmm_sym(S, P, lam)
        return
    if nr > 4 and P[P_SPARSE_EPS] > 0.0:
        sparse_update(lam, P, g, gl, dt, P[P_SPARSE_LEAK])
    else:
        for i in range(nr):
            lam[i] += dt * gl * g[i]
        if nr == 4:
            yaw_pattern_pull(lam, P, dt)
    clip_lambda(lam, P)


@kernel
def yaw_pattern_pull(lam, P, dt):
    """Quad: pull the yaw pattern of ``λ̂`` towards its sparsest value (``P_YAW_SPARSE`` 1/s; 0: off).

    With ``d = W_M[2, :] / |W_M[2, :]|`` (the rotors' spin signs / 2) a change
    of ``λ`` along ``d`` moves neither the thrust nor the roll/pitch torque in
    hover, only the weak yaw moment: its share of the law's gradient is
    1/150 (0.5 kg quad) to 1/1000 (2 kg quad), so after a brown-out a ±0.05 –
    0.1 spin-signed error of ``λ̂`` took 3 – 4 s to decay (docs/ADAPTIVE_EDGES.md).
    Split ``δ = λ̂ - 1 = x + α d`` (``α = dᵀδ``); every ``α`` explains the
    well-observed part ``x`` equally, and the rotors' faults are sparse (one
    rotor, rarely two), so the prior picks ``α* = argmin ‖x + α d‖₁`` — the
    median of ``-x_i / d_i`` (equal weights ``|d_i|`` on a quad-X), as
    re-weighted ℓ1 / FOCUSS do for the n > 4 law (:func:`sparse_update`).
    One rotor at 0.5: ``α*`` is its true yaw part; a uniform loss or a
    payload: 0; after the rotor is back: 0.  ``α`` moves to ``α*`` at
    ``P_YAW_SPARSE``.
    """
    k = P[P_YAW_SPARSE]
    if k <= 0.0:
        return
    n2 = 0.0
    for i in range(4):
        n2 += P[P_WM + 2 * MAX_ROTORS + i] * P[P_WM + 2 * MAX_ROTORS + i]
    if n2 <= 0.0:
        return
    inv = 1.0 / math.sqrt(n2)
    a = 0.0
    for i in range(4):
        a += P[P_WM + 2 * MAX_ROTORS + i] * inv * (lam[i] - 1.0)
    r0 = r1 = r2 = r3 = 0.0
    for i in range(4):
        di = P[P_WM + 2 * MAX_ROTORS + i] * inv
        if abs(di) < 1e-12:
            return
        v = -((lam[i] - 1.0) - a * di) / di
        if i == 0:
            r0 = v
        elif i == 1:
            r1 = v
        elif i == 2:
            r2 = v
        else:
            r3 = v
    # median of four: the mean of the middle two
    lo1 = min(r0, r1)
    hi1 = max(r0, r1)
    lo2 = min(r2, r3)
    hi2 = max(r2, r3)
    target = 0.5 * (max(lo1, lo2) + min(hi1, hi2))
    step = min(1.0, dt * k) * (target - a)
    for i in range(4):
        lam[i] += step * P[P_WM + 2 * MAX_ROTORS + i] * inv


@kernel
def sparse_update(lam, P, g, gl, dt, leak):
    """Over-actuated vehicles (n > 4): the per-rotor λ̂ step with re-weighted gains and leakage.

    With more rotors than the four observed wrench components (thrust and
    three moments), one thrust pattern leaves n - 4 directions of ``λ``
    unobservable, and the plain gradient law settles on the minimum-norm
    explanation: a lost rotor of a hexa-X reads ``λ̂ ≈ 1 - 4/6`` and its
    deficit is spread over the others, for good.  Two terms favour the sparse
    explanation (few rotors off nominal), as re-weighted least squares does
    for sparse recovery (FOCUSS: Gorodnitsky & Rao, IEEE Trans. Signal
    Processing 45(3), 1997; re-weighted ℓ1: Candès, Wakin & Boyd, J. Fourier
    Anal. Appl. 14, 2008), with ``d_i = |1 - λ̂_i|`` and
    ``w_i = (ε + d_i) / (ε + max_j d_j)`` (``ε = P_SPARSE_EPS``):

    - the gradient step of rotor i is scaled by ``w_i`` (the most deviated
      rotor keeps the full gain);
    - with ``leak`` (``P_SPARSE_LEAK``, 1/s; the attitude law only) every
      ``λ̂_i`` leaks towards 1 at ``leak (λ̂_i - 1) (1/w_i - 1)``: none for the
      rotor that explains the data, an ℓ1-like pull (``≈ leak (ε + d_max)``)
      for the others.  In the observed directions the gradient dominates; in
      the unobserved ones the leakage picks the sparse solution.

    Multiplies ``g`` by ``w`` and updates ``lam`` (not clipped).
    """
    eps = P[P_SPARSE_EPS]
    nr = int(P[P_NROT])
    dmax = 0.0
    for i in range(nr):
        dmax = max(dmax, abs(1.0 - lam[i]))
    for i in range(nr):
        w = (eps + abs(1.0 - lam[i])) / (eps + dmax)
        g[i] *= w
        lam[i] += dt * (gl * g[i] - leak * (lam[i] - 1.0) * (1.0 / w - 1.0))


@kernel
def thrust_channel_to_rotors(S, P):
    """``λ̂_p = 2 V_M Λ̂_TTᵀ``, saturated in rotor space, and ``Λ̂_TT = ½ V_Mᵀ λ̂_p`` back."""
    lam = S[S_LAM_POS:S_LAM_POS + 4]
    lam_p = mat4_vec(P, P_VM, S[S_LTT:S_LTT + 4])
    for i in range(4):
        lam[i] = 2.0 * lam_p[i]
    clip_lambda(lam, P)
    ltt = mat4T_vec(P, P_VM, lam)
    for k in range(4):
        S[S_LTT + k] = 0.5 * ltt[k]


@kernel
def combine_hierarchical(S, P, param):
    """Hierarchical estimate: each independent parameter from the predictor that observes it.

    For a diagonal ``Λ`` (what the allocator's form (27) assumes) the 4×4
    matrix ``M = V_Mᵀ Λ V_M`` is symmetric with four distinct entries (22):
    its first three rows are ``Λ_MM``, its last row is ``Λ_TT``.  In hover
    (``V_Mᵀ s ≈ (0, 0, 0, 2 s̄)``):

    - the attitude predictor sees ``Λ_MM[:, 3]`` (a weak rotor at hover
      thrust is a torque) — the three pattern entries ``λ_MM2..4``;
    - the position predictor sees ``Λ_TT[3]`` (collective thrust) — the
      mean ``λ_MM1``; its cross terms ``Λ_TT[0:3]`` are not excited;
    - the attitude predictor sees ``λ_MM1`` only through the torque gain,
      weakly, so it drifts on sensor noise (measured: +15 % over 60 s of
      noisy hover).

    So the combined estimate takes ``Λ_TT[0:3] := Λ_MM[0:3, 3]`` from the
    attitude channel and the mean from the position channel, and writes the
    consistent per-rotor ``λ̂`` back to both channels.  A deviation from the
    thesis, which combines the two estimates as they are; with it
    ``Λ̂ = V_Mr Λ̂_MM V_Mᵀ + V_Tr Λ̂_TT V_Mᵀ`` is diagonal (``v = 0`` in (27)).
    """
    # Λ_TT[0:3] from the attitude estimate
    if param == PARAM_FULL:
        for k in range(3):
            S[S_LTT + k] = S[S_LMM_FULL + 4 * k + 3]
    else:
        for k in range(3):
            acc = 0.0
            for i in range(4):
                acc += P[P_VM + 4 * i + k] * S[S_LAM_ATT + i] * P[P_VM + 4 * i + 3]
            S[S_LTT + k] = acc
    # λ̂ = 2 V_M Λ_TTᵀ (mean from Λ_TT[3], patterns from the attitude channel)
    lam = S[S_LAM_POS:S_LAM_POS + 4]
    thrust_channel_to_rotors(S, P)
    # write the same λ̂ back to the attitude channel
    for i in range(4):
        S[S_LAM_ATT + i] = lam[i]
    if param == PARAM_SYMMETRIC:
        set_lmm_sym(S, P, lam)
    elif param == PARAM_FULL:
        # keep the 12-parameter estimate, shift its mean entries (the diagonal of Λ_MM)
        for j in range(3):
            acc = 0.0
            for i in range(4):
                acc += P[P_VM + 4 * i + j] * lam[i] * P[P_VM + 4 * i + j]
            S[S_LMM_FULL + 4 * j + j] = acc


# ---------------------------------------------------------- position (3.6, NED)
@kernel
def quiet_estimator(S, P, F0, F1, vx, vy, vz, dt):
    """The quiet horizontal disturbance estimator, beside the thesis' one (docs/GAINS.md).

    The same predictor and law (``θ̂' = Γ_q Proj(e_q / m)``) with its own ``K_pred,q``, ``Γ_q``,
    state ``v̂_q`` and estimate ``θ̂_d,q`` (N, E): ``F0``, ``F1`` are the forcing without any
    disturbance estimate.  A damped estimator of lower bandwidth: in hover its output carries a
    fraction of the fast one's sensor noise.  Off (held at the fast estimate) when ``P_FAST_E = 0``.
    """
    if P[P_FAST_E] <= 0.0:
        S[S_TH_D_POS_Q] = S[S_TH_D_POS]
        S[S_TH_D_POS_Q + 1] = S[S_TH_D_POS + 1]
        return
    m = P[P_MASS]
    k = P[P_KPRED_POS_Q]
    g = P[P_G_D_POS_Q]
    predictor_propagate(S, S_V_HAT_Q, S_V_PREV, k, k, k, F0 + S[S_TH_D_POS_Q] / m, F1 + S[S_TH_D_POS_Q + 1] / m,
                        0.0, vx, vy, vz, dt)
    t0 = S[S_TH_D_POS_Q] + dt * g * (vx - S[S_V_HAT_Q]) / m
    t1 = S[S_TH_D_POS_Q + 1] + dt * g * (vy - S[S_V_HAT_Q + 1]) / m
    n = math.sqrt(t0 * t0 + t1 * t1)
    if n > P[P_D_MAX_POS]:
        t0 *= P[P_D_MAX_POS] / n
        t1 *= P[P_D_MAX_POS] / n
    S[S_TH_D_POS_Q] = t0
    S[S_TH_D_POS_Q + 1] = t1


@kernel
def select_estimate(S, P, dt):
    """Weight ``S_FAST_W`` of the fast horizontal estimate in ``f_c`` (the rest: the quiet one).

    1 at once when the fast predictor's horizontal error exceeds ``P_FAST_E`` (a disturbance
    the sensor noise does not explain: a gust, a wind step, a fault), and for ``P_FAST_HOLD``
    seconds after; then back towards 0 with the time constant ``P_FAST_OFF_TAU``.
    """
    thr = P[P_FAST_E]
    if thr <= 0.0:
        S[S_FAST_W] = 1.0
        return
    e0 = S[S_E_POS]
    e1 = S[S_E_POS + 1]
    if e0 * e0 + e1 * e1 > thr * thr:
        S[S_FAST_T] = P[P_FAST_HOLD]
    if S[S_FAST_T] > 0.0:
        S[S_FAST_W] = 1.0
        S[S_FAST_T] = max(S[S_FAST_T] - dt, 0.0)
    else:
        tau = P[P_FAST_OFF_TAU]
        S[S_FAST_W] *= math.exp(-dt / tau) if tau > 0.0 else 0.0


@kernel
def position_predictor(S, P, unified, vx, vy, vz, dt, adapt):
    """Position predictor and laws in NED (DESIGN §5.2; thesis 3.6 resolved in NED).

    ``x = v``, ``A = -D_fv/m``, ``B = I/m``, ``k = g e3``, and the applied
    force ``f_act = -(1ᵀ Λ s) R e3``, whose interval average is
    ``N λ`` with ``N = avg((-R e3) sᵀ)`` (3×4, accumulated by the inner loop
    in ``S[S_N_PREV]``).

    - ``hierarchical``: ``1ᵀ Λ̂ s = D_T Λ̂_TT V_Tᵀ s`` with ``D_T = 2``,
      ``V_T = V_M``; law ``Λ̂_TT' = Γ_T D_T ((-R e3)ᵀ Bᵀ e) sᵀ V_T``, i.e.
      ``2 Γ_T (N V_M)ᵀ e / m`` on the interval; saturated through
      ``λ̂_p = 2 V_M Λ̂_TTᵀ``.
    - ``unified`` (16)–(18), velocity block: the shared diagonal ``λ̂`` gets
      ``Γ_λ,pos diag(s) 1 (-R e3)ᵀ e / m`` = ``Γ_λ,pos Nᵀ e / m`` (the
      attitude block adds its own part at the inner rate: a multi-rate
      Euler discretisation of (18) with a block-diagonal Lyapunov weight).
    - both: ``θ̂_Ap' = Γ Proj(diag(v) e / m)``, ``θ̂_d' = Γ Proj(e / m)``.
    """
    if not adapt:
        predictor_reset(S, S_V_HAT, S_E_POS, vx, vy, vz)
        S[S_V_HAT_Q] = vx
        S[S_V_HAT_Q + 1] = vy
        S[S_V_HAT_Q + 2] = vz
        return
    m = P[P_MASS]
    # forcing over the interval, from the velocity at its start (S_V_PREV)
    v0 = S[S_V_PREV]
    v1 = S[S_V_PREV + 1]
    v2 = S[S_V_PREV + 2]
    # per-rotor collective effectiveness used by the force estimate
    nr = int(P[P_NROT])
    lam = S[S_LAM_ATT:S_LAM_ATT + MAX_ROTORS] if unified else S[S_LAM_POS:S_LAM_POS + MAX_ROTORS]
    # the interval's average applied force N λ̂
    f0, f1, f2 = mat3n_vec(S, S_N_PREV, MAX_ROTORS, nr, lam)
    F0 = (f0 + v0 * S[S_TH_AP_POS] + S[S_TH_D_POS] - P[P_DFV] * v0) / m
    F1 = (f1 + v1 * S[S_TH_AP_POS + 1] + S[S_TH_D_POS + 1] - P[P_DFV + 1] * v1) / m
    F2 = (f2 + v2 * S[S_TH_AP_POS + 2] + S[S_TH_D_POS + 2] - P[P_DFV + 2] * v2) / m + G
    quiet_estimator(S, P, F0 - S[S_TH_D_POS] / m, F1 - S[S_TH_D_POS + 1] / m, vx, vy, vz, dt)
    en = predictor_error(S, P, S_V_HAT, S_V_PREV, P_KPRED_POS, S_E_POS, F0, F1, F2, vx, vy, vz, dt)
    select_estimate(S, P, dt)
    if en <= P[P_DZ_POS]:
        return
    b0 = S[S_E_POS] / m
    b1 = S[S_E_POS + 1] / m
    b2 = S[S_E_POS + 2] / m
    update_theta(S, S_TH_AP_POS, v0 * b0, v1 * b1, v2 * b2, P, P_G_AP_POS, P[P_AP_MAX_POS], en, dt)
    update_theta(S, S_TH_D_POS, b0, b1, b2, P, P_G_D_POS, P[P_D_MAX_POS], en, dt)
    # In hover a vertical force and a collective effectiveness change are the
    # same thing (the null direction of the thrust channel).  θ̂_d,D leaks to
    # 0, so a transient (a vertical gust) ends up as neither, and a
    # persistent offset settles in the collective λ̂ (mass-ambiguous).
    S[S_TH_D_POS + 2] *= math.exp(-P[P_D_LEAK_D] * dt)
    gl = P[P_G_L_POS]
    if gl <= 0.0:
        return
    # The thrust effectiveness learns from the vertical error: a horizontal
    # residual (wind beyond the θ̂_d bound, or its transient) would otherwise
    # leak into λ̂ through the tilt of the thrust axis.
    b0 *= P[P_LAM_HORIZ]
    b1 *= P[P_LAM_HORIZ]
    # Nᵀ e / m  (per rotor)
    g = S[S_SCR:S_SCR + MAX_ROTORS]
    for i in range(nr):
        g[i] = mat3n_col_dot(S, S_N_PREV, MAX_ROTORS, i, b0, b1, b2)
    if unified:
        if nr > 4 and P[P_SPARSE_EPS] > 0.0:
            sparse_update(lam, P, g, gl, dt, 0.0)
        else:
            for i in range(nr):
                lam[i] += dt * gl * g[i]
        clip_lambda(lam, P)
        return
    # Λ̂_TT += dt Γ_T 2 V_Mᵀ g ; λ̂_p = 2 V_M Λ̂_TTᵀ ; saturate ; back
    dltt = mat4T_vec(P, P_VM, g)
    for k in range(4):
        S[S_LTT + k] += dt * gl * 2.0 * dltt[k]
    thrust_channel_to_rotors(S, P)
