"""Control allocation kernels (DESIGN §6, thesis (19), (20), (27), (28)) for n = 4, 6 or 8 rotors.

``u = pinv(B_a Λ̂) ν``.  The static part ``pinv(B_a) ν = B_4⁺ [T_c; τ]`` with
``B_4 = [1ᵀ; W_M]`` (4×n) is computed once (``P_B4INV``, n×4; ``B_4⁻¹`` for a
quad).  On a quad ``Λ̂⁻¹`` is applied, never formed: diagonal for
``unified`` (19), the Sherman–Morrison form of ``D + 1 vᵀ`` for
``hierarchical`` (28), the identity for ``baseline``.  With more rotors than
virtual controls (n > 4) ``Λ̂⁻¹ B_4⁺`` is no longer the pseudo-inverse of
``B_4 Λ̂``; :func:`generalised_inverse` forms it (``mode`` 3).  Saturation
follows PX4's sequential desaturation (roll and pitch first, then thrust,
yaw last) for any n.

The caller (:func:`pmrac_mav.core.step.inner_step`) hands these kernels the
estimates floored at the allocation floor (``P_ALLOC_LMIN``, 0.5 by default),
so rule (19) only acts for a floor below ``inverse_threshold``; and when the
``Λ̂⁻¹``-weighted allocation cannot deliver half of ``T_c`` it allocates that
step with the static mixer (docs/ADAPTIVE_EDGES.md, items 1–2).  On an
over-actuated vehicle a rotor whose estimate stays below the floor is
released (weight 0 in the generalised inverse, commanded with a probe
thrust; docs/ADAPTIVE_EDGES.md, "n rotors").
"""

from __future__ import annotations

import math

from ..jit import kernel
from .layout import (MAX_ROTORS, P_ALLOC_LMIN, P_B4, P_B4INV, P_INV_THR, P_NROT, P_TMAX, S_DINV,
                     S_FALLBACKS, S_FIX, S_GI, S_PROBE, S_SCR, S_SMV)

SM_DENOM_MIN = 1e-3
MINIMUM_YAW_MARGIN = 0.15
"""Headroom above full thrust given to yaw, as a fraction of ``T_max``: PX4's
``ControlAllocationSequentialDesaturation::MINIMUM_YAW_MARGIN`` (0.15)."""
GI_PIVOT_MIN = 1e-9
"""Smallest pivot of ``B_4 W² B_4ᵀ`` (relative to its largest diagonal entry) that
:func:`generalised_inverse` accepts; below it the weighted rotors cannot produce all four
virtual controls."""

MODE_STATIC, MODE_DIAGONAL, MODE_SHERMAN_MORRISON, MODE_GENERALISED = 0, 1, 2, 3


@kernel
def diagonal_inverse(lam, thr, out):
    """(19): ``1/λ̂_i``, and 0 where ``λ̂_i`` is below ``thr`` (rotor treated as lost); ``len(lam)`` rotors."""
    for i in range(lam.shape[0]):
        out[i] = 1.0 / lam[i] if lam[i] >= thr else 0.0


@kernel
def sherman_morrison_setup(S, P, lam_att, lam_pos):
    """Hierarchical ``Λ̂ = V_Mr Λ̂_MM V_Mᵀ + V_Tr Λ̂_TT V_Mᵀ = D + 1 vᵀ`` (27), quad-X only.

    For the symmetric basis (``V_Mr V_Mrᵀ = I - ¼ 11ᵀ``, ``V_Tr = ½·1``) and
    an attitude estimate that is diagonal in rotor space (``λ̂_a``) while the
    thrust channel gives ``λ̂_p = 2 V_M Λ̂_TTᵀ``, this is ``D = diag(λ̂_a)``
    and ``v = (λ̂_p - λ̂_a)/4``.  Stores ``D⁻¹`` (with rule (19)) and ``v`` in
    ``S`` and returns 1 when the Sherman–Morrison denominator
    ``1 + vᵀ D⁻¹ 1`` is usable; otherwise it stores the diagonal inverse of
    ``diag(Λ̂)`` with ``v = 0`` (the fallback), counts it and returns 0.
    """
    thr = P[P_INV_THR]
    denom = 1.0
    for i in range(4):
        d = lam_att[i]
        S[S_DINV + i] = 1.0 / d if d >= thr else 0.0
        v = 0.25 * (lam_pos[i] - lam_att[i])
        S[S_SMV + i] = v
        denom += v * S[S_DINV + i]
    if abs(denom) < SM_DENOM_MIN or not math.isfinite(denom):
        for i in range(4):
            d = 0.75 * lam_att[i] + 0.25 * lam_pos[i]
            S[S_DINV + i] = 1.0 / d if d >= thr else 0.0
            S[S_SMV + i] = 0.0
        S[S_FALLBACKS] += 1.0
        return 0
    return 1


@kernel
def sherman_morrison_apply(Dinv, v, y, out):
    """(28): ``out = (D + 1 vᵀ)⁻¹ y = D⁻¹ y - D⁻¹ 1 (vᵀ D⁻¹ y) / (1 + vᵀ D⁻¹ 1)`` (4 rotors)."""
    num = 0.0
    den = 1.0
    for i in range(4):
        num += v[i] * Dinv[i] * y[i]
        den += v[i] * Dinv[i]
    k = num / den
    for i in range(4):
        out[i] = Dinv[i] * y[i] - Dinv[i] * k


@kernel
def invert_spd(A, out, k):
    """``out = A⁻¹`` for a symmetric positive definite k×k ``A`` (k ≤ 4, flat, row stride 4), Gauss–Jordan.

    Returns 0 if a pivot falls below ``GI_PIVOT_MIN`` times the largest
    diagonal entry (rank < k), else 1.  No pivoting is needed for an SPD
    matrix; ``A`` is overwritten.
    """
    scale = 0.0
    for r in range(k):
        scale = max(scale, A[5 * r])
    if not (scale > 0.0) or not math.isfinite(scale):
        return 0
    for r in range(4):
        for j in range(4):
            out[4 * r + j] = 1.0 if r == j else 0.0
    for c in range(k):
        piv = A[5 * c]
        if piv < GI_PIVOT_MIN * scale:
            return 0
        inv = 1.0 / piv
        for j in range(k):
            A[4 * c + j] *= inv
            out[4 * c + j] *= inv
        for r in range(k):
            if r == c:
                continue
            f = A[4 * r + c]
            if f != 0.0:
                for j in range(k):
                    A[4 * r + j] -= f * A[4 * c + j]
                    out[4 * r + j] -= f * out[4 * c + j]
    return 1


@kernel
def generalised_inverse(P, w, mix, gram, ginv, k=4):
    """Mixer columns of ``pinv(B_k W) = W B_kᵀ (B_k W² B_kᵀ)⁻¹`` into ``mix`` (k×n), for n rotors.

    ``B_k`` is the first ``k`` rows of ``B_4 = [1ᵀ; W_M]`` (k = 4: thrust and
    three moments; k = 3: thrust, roll and pitch — yaw given up, PX4's
    priority; its ``mix`` row is then 0).  ``W = diag(w)`` are the rotor
    effectivenesses the allocator trusts (``w_i = 0`` removes rotor i).  For
    ``B_k W`` of full row rank this is its Moore–Penrose pseudo-inverse, the
    minimum-norm right inverse ``A⁺ = Aᵀ (A Aᵀ)⁻¹`` (Penrose 1955;
    Ben-Israel & Greville, *Generalized Inverses*, 2nd ed. 2003, ch. 1), so
    ``u = pinv(B_4 Λ̂) ν`` is the least-norm command whose estimated effect
    ``B_4 Λ̂ u`` is ``ν`` — the weighted pseudo-inverse allocation of
    over-actuated vehicles (Oppenheimer, Doman & Bolender, "Control
    allocation for over-actuated systems", 2006).  For n = 4 and ``W``
    invertible it equals ``W⁻¹ B_4⁻¹`` (rule (19)/(20)).  ``gram`` and
    ``ginv`` are 16-value scratch slices.  Returns 0 (``mix`` untouched) when
    the weighted rotors cannot produce the k virtual controls, else 1.
    """
    n = int(P[P_NROT])
    for a in range(k):
        for b in range(a, k):
            acc = 0.0
            for i in range(n):
                acc += P[P_B4 + MAX_ROTORS * a + i] * w[i] * w[i] * P[P_B4 + MAX_ROTORS * b + i]
            gram[4 * a + b] = acc
            gram[4 * b + a] = acc
    if invert_spd(gram, ginv, k) == 0:
        return 0
    for j in range(4):
        for i in range(n):
            acc = 0.0
            if j < k:
                for a in range(k):
                    acc += P[P_B4 + MAX_ROTORS * a + i] * ginv[4 * a + j]
            mix[j, i] = w[i] * acc
    return 1


@kernel
def _desat_gain(sp, vec, lo, hi, n):
    """PX4 ``computeDesaturationGain``: the gain along ``vec`` that reduces saturation most (n rotors)."""
    k_min = 0.0
    k_max = 0.0
    for i in range(n):
        if abs(vec[i]) < 1e-7:
            continue
        if sp[i] < lo:
            k = (lo - sp[i]) / vec[i]
            k_min = min(k_min, k)
            k_max = max(k_max, k)
        if sp[i] > hi:
            k = (hi - sp[i]) / vec[i]
            k_min = min(k_min, k)
            k_max = max(k_max, k)
    return k_min + k_max


@kernel
def _desaturate(sp, vec, lo, hi, reduce_only, n):
    """PX4 ``desaturateActuators``; with ``reduce_only`` the gain may not be positive."""
    g = _desat_gain(sp, vec, lo, hi, n)
    if reduce_only and g > 0.0:
        return
    for i in range(n):
        sp[i] += g * vec[i]
    g = 0.5 * _desat_gain(sp, vec, lo, hi, n)
    if reduce_only and g > 0.0:
        return
    for i in range(n):
        sp[i] += g * vec[i]


@kernel
def allocate(S, P, mode, lam_diag, T_c, l, m, yaw, mix, u):
    """Rotor thrusts ``u`` (N) for ``ν = [T_c, l, m, n]``, desaturated and clipped (n rotors).

    ``mode`` 0: static ``B_4⁺`` (baseline); 1: diagonal ``Λ̂⁻¹`` from
    ``lam_diag`` (19)–(20), a quad; 2: Sherman–Morrison with the ``D⁻¹, v``
    stored by :func:`sherman_morrison_setup`, a quad; 3: the generalised
    inverse ``pinv(B_4 Λ̂)`` of :func:`generalised_inverse` with weights
    ``lam_diag`` (rule (19): 0 below ``inverse_threshold``), any n.  In mode 3
    a rotor with ``S[S_PROBE + i] > 0`` is released: weight 0, commanded
    with that probe thrust, whose estimated effect ``lam_diag[i] p_i B_4[:, i]``
    is taken off ``ν`` first; if the rest cannot produce ``ν`` the probes are
    dropped and every rotor is weighted.  Then, as the redistributed
    pseudo-inverse (Virnig & Bodden, AIAA 94-3646, 1994; Bordignon, PhD
    thesis, Virginia Tech 1996), a rotor driven past 0 or ``T_max`` is fixed
    there and ``ν`` is re-solved over the others (at least four stay free);
    PX4's sequential desaturation handles what is still infeasible.  A
    feasible, unsaturated ``ν`` gives exactly ``pinv(B_4 Λ̂) ν``.  ``mix`` (4 × MAX_ROTORS scratch) receives the
    effective mixer columns.  Returns 1 if any rotor ended on a limit (0 or
    T_max).
    """
    Tmax = P[P_TMAX]
    thr = P[P_INV_THR]
    n = int(P[P_NROT])
    if mode == 3:
        w = S[S_SCR:S_SCR + MAX_ROTORS]
        fix = S[S_FIX:S_FIX + MAX_ROTORS]
        gram = S[S_GI:S_GI + 16]
        ginv = S[S_GI + 16:S_GI + 32]
        probing = False
        for i in range(n):
            p = S[S_PROBE + i]
            if p > 0.0:
                probing = True
                fix[i] = p
                w[i] = 0.0
            else:
                fix[i] = -1.0
                w[i] = lam_diag[i] if lam_diag[i] >= thr else 0.0
        ok = generalised_inverse(P, w, mix, gram, ginv)
        if not ok and probing:
            for i in range(n):
                S[S_PROBE + i] = 0.0
                fix[i] = -1.0
                w[i] = max(lam_diag[i], P[P_ALLOC_LMIN])
            probing = False
            ok = generalised_inverse(P, w, mix, gram, ginv)
        if not ok:
            mode = 0
        else:
            # the fixed rotors' estimated effect comes off ν (a released rotor: lam_diag = its λ̂ share)
            for i in range(n):
                if fix[i] > 0.0:
                    e = lam_diag[i] * fix[i]
                    T_c -= e * P[P_B4 + i]
                    l -= e * P[P_B4 + MAX_ROTORS + i]
                    m -= e * P[P_B4 + 2 * MAX_ROTORS + i]
                    yaw -= e * P[P_B4 + 3 * MAX_ROTORS + i]
            # redistributed pseudo-inverse: a rotor the generalised inverse drives past 0 or T_max is
            # fixed at that limit and ν re-solved over the others, while at least 4 stay free
            for _ in range(n - 4):
                worst = -1
                excess = 0.0
                bound = 0.0
                for i in range(n):
                    if fix[i] >= 0.0 or w[i] <= 0.0:
                        continue
                    ui = T_c * mix[0, i] + l * mix[1, i] + m * mix[2, i] + yaw * mix[3, i]
                    if -ui > excess:
                        worst, excess, bound = i, -ui, 0.0
                    elif ui - Tmax > excess:
                        worst, excess, bound = i, ui - Tmax, Tmax
                if worst < 0:
                    break
                wj = w[worst]
                w[worst] = 0.0
                if generalised_inverse(P, w, mix, gram, ginv) == 0:
                    # the others cannot produce all four: thrust, roll and pitch first (PX4's
                    # priority), yaw given up while this rotor sits on its limit
                    if generalised_inverse(P, w, mix, gram, ginv, 3) == 0:
                        w[worst] = wj      # not even that: keep the last mixer
                        generalised_inverse(P, w, mix, gram, ginv)
                        break
                fix[worst] = bound
                e = lam_diag[worst] * bound
                T_c -= e * P[P_B4 + worst]
                l -= e * P[P_B4 + MAX_ROTORS + worst]
                m -= e * P[P_B4 + 2 * MAX_ROTORS + worst]
                yaw -= e * P[P_B4 + 3 * MAX_ROTORS + worst]
    if mode != 3:
        # effective mixer, column j = Λ̂⁻¹ B_4⁺[:, j]
        for j in range(4):
            for i in range(n):
                mix[j, i] = P[P_B4INV + 4 * i + j]
            if mode == 1:
                for i in range(n):
                    mix[j, i] = mix[j, i] / lam_diag[i] if lam_diag[i] >= thr else 0.0
            elif mode == 2:
                sherman_morrison_apply(S[S_DINV:S_DINV + 4], S[S_SMV:S_SMV + 4], mix[j], mix[j])
    # roll/pitch + thrust, reduce thrust only, then roll, pitch; yaw last (PX4 airmode off)
    for i in range(n):
        u[i] = T_c * mix[0, i] + l * mix[1, i] + m * mix[2, i]
        if mode == 3 and S[S_FIX + i] > 0.0:
            u[i] += S[S_FIX + i]
    _desaturate(u, mix[0], 0.0, Tmax, True, n)
    _desaturate(u, mix[1], 0.0, Tmax, False, n)
    _desaturate(u, mix[2], 0.0, Tmax, False, n)
    for i in range(n):
        u[i] += yaw * mix[3, i]
    _desaturate(u, mix[3], 0.0, Tmax * (1.0 + MINIMUM_YAW_MARGIN), False, n)
    _desaturate(u, mix[0], 0.0, Tmax, True, n)
    sat = 0
    for i in range(n):
        if not math.isfinite(u[i]):
            u[i] = 0.0
        if u[i] <= 1e-6:
            u[i] = 0.0
            sat = 1
        elif u[i] >= Tmax - 1e-6:
            u[i] = Tmax
            sat = 1
    return sat


# ------------------------------------------------------------ thrust curve
# The one definition of the motor thrust curve ``T = T_max (f c² + (1-f) c)``
# (PX4 ``THR_MDL_FAC``), scalar; :mod:`pmrac_mav.model.effectiveness` applies
# these to arrays for the simulators.
@kernel
def thrust_curve(c, Tmax, f):
    """``T = T_max (f c² + (1-f) c)`` for a command ``c`` already in [0, 1] (also valid on arrays)."""
    return Tmax * (f * c * c + (1.0 - f) * c)


@kernel
def thrust_to_command(T, Tmax, f):
    """Normalised command ``c ∈ [0, 1]`` for thrust ``T``: inverse of ``T_max (f c² + (1-f) c)``."""
    t = T / Tmax
    if t <= 0.0:
        return 0.0
    if t >= 1.0:
        return 1.0
    if f < 1e-9:
        return t
    b = 1.0 - f
    return (-b + math.sqrt(b * b + 4.0 * f * t)) / (2.0 * f)
