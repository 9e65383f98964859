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
                     S_ALLOC_EXACT, S_FALLBACKS, S_FIX, S_GI, S_PROBE, S_SCR, S_SMV, S_XA)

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


# ------------------------------------------------- exact prioritised allocation (n > 4)
# Scratch offsets inside S[S_XA:], for at most MAX_ROTORS structural variables and the 3
# artificial variables of phase 1 (XA_NV_MAX columns).
XA_NV_MAX = MAX_ROTORS + 3
XA_C = 0                               # 4 × MAX_ROTORS: columns B_4 w_i of the free rotors (T, l, m, n rows)
XA_UB = XA_C + 4 * MAX_ROTORS          # XA_NV_MAX upper bounds (lower bounds are 0)
XA_X = XA_UB + XA_NV_MAX               # XA_NV_MAX values
XA_T = XA_X + XA_NV_MAX                # 3 × XA_NV_MAX simplex tableau B⁻¹ [C_3 | diag(s)]
XA_B = XA_T + 3 * XA_NV_MAX            # 3 basis indices
XA_COST = XA_B + 3                     # XA_NV_MAX costs
XA_IDX = XA_COST + XA_NV_MAX           # MAX_ROTORS: rotor of each structural variable
XA_FIX = XA_IDX + MAX_ROTORS           # MAX_ROTORS: 1 = held at its bound by the polish
XA_G = XA_FIX + MAX_ROTORS             # 16: Gram matrix of the selected rows
XA_GA = XA_G + 16                      # 16: its working copy (invert_spd overwrites it)
XA_GI = XA_GA + 16                     # 16: its inverse
XA_ROW = XA_GI + 16                    # 4: selected (independent) rows
XA_MU = XA_ROW + 4                     # 4: multipliers
XA_RHS = XA_MU + 4                     # 4: right-hand side over the free variables
XA_SIZE = XA_RHS + 4
XA_TOL = 1e-9
"""Feasibility and optimality tolerance of the exact allocation (N, N m; the demands are O(1–50))."""
XA_MAX_PIVOTS = 64
"""Cap on simplex pivots per phase and on active-set iterations of the polish (never reached in
the tests: the LP has 3 rows and at most 11 columns)."""


@kernel
def _lp_is_basic(X, j):
    for r in range(3):
        if int(X[XA_B + r]) == j:
            return True
    return False


@kernel
def _simplex(X, nv, use_target, target, sense):
    """Bounded-variable primal simplex (Dantzig 1963, ch. 18; Bland's rule against cycling).

    Minimises ``Σ cost_j x_j`` over ``C_3 x + diag(s) a = e``, ``0 ≤ x_j ≤ ub_j`` from the
    tableau in ``X`` (columns ``0..nv-1`` the rotors, ``nv..nv+2`` the artificials).  With
    ``use_target`` the cost is ``sense · n(x)`` (the yaw row) and the walk stops as soon as
    ``n(x)`` reaches ``target``.  Returns 1 when optimal or on the target, 0 at the pivot cap.
    """
    N = nv + 3
    for _ in range(XA_MAX_PIVOTS):
        j = -1
        dirn = 0.0
        dj = 0.0
        for k in range(N):
            if _lp_is_basic(X, k):
                continue
            d = X[XA_COST + k]
            for r in range(3):
                d -= X[XA_COST + int(X[XA_B + r])] * X[XA_T + XA_NV_MAX * r + k]
            if d < -XA_TOL and X[XA_X + k] < X[XA_UB + k] - XA_TOL:
                j, dirn, dj = k, 1.0, d
                break
            if d > XA_TOL and X[XA_X + k] > XA_TOL:
                j, dirn, dj = k, -1.0, d
                break
        if j < 0:
            return 1
        step = X[XA_UB + j]                # a bound flip of the entering variable
        leave = -1
        to_upper = False
        for r in range(3):
            a = dirn * X[XA_T + XA_NV_MAX * r + j]
            b = int(X[XA_B + r])
            if a > XA_TOL:
                t = max(X[XA_X + b], 0.0) / a
                if t < step or (t == step and leave >= 0 and b < int(X[XA_B + leave])):
                    step, leave, to_upper = t, r, False
            elif a < -XA_TOL:
                t = max(X[XA_UB + b] - X[XA_X + b], 0.0) / (-a)
                if t < step or (t == step and leave >= 0 and b < int(X[XA_B + leave])):
                    step, leave, to_upper = t, r, True
        reached = False
        if use_target:
            yaw = 0.0
            for k in range(nv):
                yaw += X[XA_C + 3 * MAX_ROTORS + k] * X[XA_X + k]
            rate = sense * dj * dirn       # d(yaw)/d(step) along this edge (cost = sense · yaw)
            if rate != 0.0:
                t = (target - yaw) / rate
                if 0.0 <= t <= step:
                    step, leave, reached = t, -1, True
        X[XA_X + j] += dirn * step
        for r in range(3):
            b = int(X[XA_B + r])
            X[XA_X + b] -= dirn * step * X[XA_T + XA_NV_MAX * r + j]
        if reached:
            return 1
        if leave < 0:
            X[XA_X + j] = X[XA_UB + j] if dirn > 0.0 else 0.0
            continue
        b = int(X[XA_B + leave])
        X[XA_X + b] = X[XA_UB + b] if to_upper else 0.0
        piv = X[XA_T + XA_NV_MAX * leave + j]
        for k in range(N):
            X[XA_T + XA_NV_MAX * leave + k] /= piv
        for r in range(3):
            if r == leave:
                continue
            f = X[XA_T + XA_NV_MAX * r + j]
            if f != 0.0:
                for k in range(N):
                    X[XA_T + XA_NV_MAX * r + k] -= f * X[XA_T + XA_NV_MAX * leave + k]
        X[XA_B + leave] = j
    return 0


@kernel
def _gram_inverse(X, k):
    """``X[XA_GI] = G⁻¹`` of the leading k×k block of the Gram matrix ``X[XA_G]``; 0 if singular."""
    for i in range(16):
        X[XA_GA + i] = X[XA_G + i]
    return invert_spd(X[XA_GA:XA_GA + 16], X[XA_GI:XA_GI + 16], k)


@kernel
def _ctmu(X, k, nsel):
    """``(C_selᵀ μ)_k``: variable k of the equality-constrained minimiser (or the multiplier test)."""
    acc = 0.0
    for b in range(nsel):
        acc += X[XA_C + MAX_ROTORS * int(X[XA_ROW + b]) + k] * X[XA_MU + b]
    return acc


@kernel
def _polish(X, nv, nrows, e0, e1, e2, e3):
    """Least-norm point of the optimal set: ``min ½‖x‖²`` s.t. the first ``nrows`` rows of
    ``C x = e`` and ``0 ≤ x ≤ ub``, variables with ``XA_FIX = 1`` held where they are.

    Primal active-set method for a strictly convex QP (Nocedal & Wright, *Numerical
    Optimization*, 2nd ed. 2006, Alg. 16.3; the form Härkegård uses for control allocation,
    "Efficient active set algorithms for solving constrained least squares problems in aircraft
    control allocation", IEEE CDC 2002), started from the feasible simplex point, so every
    iterate stays feasible.  Rows that are dependent over the free variables (e.g. yaw = -c·roll
    on the boundary face) are dropped by Gram–Schmidt, which is exact because the iterate already
    satisfies them.  Stops at the optimum or the iteration cap (then the last feasible iterate).
    """
    e = (e0, e1, e2, e3)
    for _ in range(XA_MAX_PIVOTS):
        # right-hand side over the free variables; the working set are the held variables and
        # those sitting on a bound
        for a in range(nrows):
            acc = e[a]
            for k in range(nv):
                if X[XA_FIX + k] > 0.5:
                    acc -= X[XA_C + MAX_ROTORS * a + k] * X[XA_X + k]
            X[XA_RHS + a] = acc
        # independent rows over the free variables (Gram–Schmidt on the row vectors)
        nsel = 0
        for a in range(nrows):
            X[XA_ROW + nsel] = a
            nsel += 1
            for b in range(nsel):
                ra = int(X[XA_ROW + b])
                acc = 0.0
                for k in range(nv):
                    if X[XA_FIX + k] < 0.5:
                        acc += X[XA_C + MAX_ROTORS * a + k] * X[XA_C + MAX_ROTORS * ra + k]
                X[XA_G + 4 * (nsel - 1) + b] = acc
                X[XA_G + 4 * b + (nsel - 1)] = acc
            # keep row a only if the Gram matrix stays invertible
            if _gram_inverse(X, nsel) == 0:
                nsel -= 1
        if nsel == 0:
            return
        _gram_inverse(X, nsel)
        # μ = G⁻¹ rhs; the equality-constrained minimiser over the free set is C_Fᵀ μ
        for b in range(nsel):
            acc = 0.0
            for c in range(nsel):
                acc += X[XA_GI + 4 * b + c] * X[XA_RHS + int(X[XA_ROW + c])]
            X[XA_MU + b] = acc
        alpha = 1.0
        block = -1
        moved = 0.0
        for k in range(nv):
            if X[XA_FIX + k] > 0.5:
                continue
            p = _ctmu(X, k, nsel) - X[XA_X + k]
            moved = max(moved, abs(p))
            if p < 0.0 and X[XA_X + k] + alpha * p < 0.0:
                alpha = max(X[XA_X + k], 0.0) / -p
                block = k
            elif p > 0.0 and X[XA_X + k] + alpha * p > X[XA_UB + k]:
                alpha = max(X[XA_UB + k] - X[XA_X + k], 0.0) / p
                block = k
        if moved > XA_TOL:
            for k in range(nv):
                if X[XA_FIX + k] > 0.5:
                    continue
                X[XA_X + k] += alpha * (_ctmu(X, k, nsel) - X[XA_X + k])
            if block >= 0:
                X[XA_X + block] = 0.0 if X[XA_X + block] < 0.5 * X[XA_UB + block] else X[XA_UB + block]
                X[XA_FIX + block] = 1.0
            continue
        # stationary on the free set: release the held bound variable whose multiplier is
        # most negative (held variables of the simplex face, XA_FIX = 2, stay)
        worst = -1
        viol = XA_TOL
        for k in range(nv):
            if X[XA_FIX + k] < 0.5 or X[XA_FIX + k] > 1.5:
                continue
            g = _ctmu(X, k, nsel)
            if X[XA_X + k] <= 0.5 * X[XA_UB + k]:
                v = g - X[XA_X + k]        # > 0: raising it from 0 lowers the cost
            else:
                v = X[XA_X + k] - g        # > 0: lowering it from ub lowers the cost
            if v > viol:
                worst, viol = k, v
        if worst < 0:
            return
        X[XA_FIX + worst] = 0.0


@kernel
def exact_allocate(S, P, lam_diag, T_c, l, m, yaw, u):
    """Exact prioritised allocation for n > 4: ``T_c``, roll and pitch exactly, yaw the closest
    attainable value, then the least-norm rotor thrusts.

    The rotors the allocator trusts (weight ``w_i = lam_diag_i ≥ inverse_threshold``, not
    released) are the variables ``0 ≤ u_i ≤ T_max`` with estimated effect ``B_4 W u``; a released
    rotor keeps its probe thrust and its estimated effect comes off ``ν`` first.  Three stages,
    each exact in exact arithmetic:

    1. phase 1 of the simplex: is ``[T_c, l, m]`` attainable at all?  If not, return 0 (the
       caller falls back to PX4's sequential desaturation, which trades roll/pitch and thrust);
    2. phase 2: walk the polytope ``{u : B_3 W u = [T_c, l, m], 0 ≤ u ≤ T_max}`` towards the
       yaw demand ``n`` and stop on it; if it lies outside the attainable interval the walk
       ends on the boundary vertex ``n* = min or max`` — the closest attainable yaw;
    3. among all thrusts that give ``[T_c, l, m, n*]`` (on the boundary: the optimal face of
       stage 2, fixed by the nonzero reduced costs) the least-norm one (:func:`_polish`), so
       the result is continuous with the pseudo-inverse solution and no rotor is pushed to a
       limit it does not need to be at.

    This is the lexicographic (priority) formulation of constrained control allocation
    (Bodson, "Evaluation of optimization methods for control allocation", JGCD 25(4), 2002;
    Härkegård 2002, sequential least squares) with the yaw stage solved as a linear programme
    (the attainable yaw at fixed thrust, roll and pitch is an interval).  Writes ``u`` (N)
    and returns 1 on success; 0 when ``[T_c, l, m]`` is not attainable or fewer than four
    rotors are trusted.
    """
    X = S[S_XA:S_XA + XA_SIZE]
    n = int(P[P_NROT])
    Tmax = P[P_TMAX]
    thr = P[P_INV_THR]
    e0, e1, e2, e3 = T_c, l, m, yaw
    nv = 0
    for i in range(n):
        p = S[S_PROBE + i]
        if p > 0.0:
            e = lam_diag[i] * p
            e0 -= e * P[P_B4 + i]
            e1 -= e * P[P_B4 + MAX_ROTORS + i]
            e2 -= e * P[P_B4 + 2 * MAX_ROTORS + i]
            e3 -= e * P[P_B4 + 3 * MAX_ROTORS + i]
        elif lam_diag[i] >= thr:
            X[XA_IDX + nv] = i
            for a in range(4):
                X[XA_C + MAX_ROTORS * a + nv] = lam_diag[i] * P[P_B4 + MAX_ROTORS * a + i]
            X[XA_UB + nv] = Tmax
            nv += 1
    if nv < 4:
        return 0
    # phase 1 from u = 0: artificials a_r = |e_r| in the basis, tableau diag(s) [C_3 | diag(s)]
    ev = (e0, e1, e2)
    for k in range(nv):
        X[XA_X + k] = 0.0
        X[XA_COST + k] = 0.0
    for r in range(3):
        sg = 1.0 if ev[r] >= 0.0 else -1.0
        X[XA_UB + nv + r] = 1e30
        X[XA_X + nv + r] = abs(ev[r])
        X[XA_COST + nv + r] = 1.0
        X[XA_B + r] = nv + r
        for k in range(nv):
            X[XA_T + XA_NV_MAX * r + k] = sg * X[XA_C + MAX_ROTORS * r + k]
        for q in range(3):
            X[XA_T + XA_NV_MAX * r + nv + q] = 1.0 if q == r else 0.0
    if _simplex(X, nv, False, 0.0, 1.0) == 0:
        return 0
    infeasible = 0.0
    for r in range(3):
        infeasible += X[XA_X + nv + r]
    if infeasible > XA_TOL * (1.0 + abs(e0) + abs(e1) + abs(e2)):
        return 0
    for r in range(3):
        X[XA_UB + nv + r] = 0.0            # artificials stay at 0 from here on
        X[XA_X + nv + r] = 0.0
        X[XA_COST + nv + r] = 0.0
    # phase 2: towards the yaw demand, stopping on it
    y0 = 0.0
    for k in range(nv):
        y0 += X[XA_C + 3 * MAX_ROTORS + k] * X[XA_X + k]
    reached = abs(e3 - y0) <= XA_TOL
    if not reached:
        sense = 1.0 if e3 < y0 else -1.0
        for k in range(nv):
            X[XA_COST + k] = sense * X[XA_C + 3 * MAX_ROTORS + k]
        _simplex(X, nv, True, e3, sense)
        y1 = 0.0
        for k in range(nv):
            y1 += X[XA_C + 3 * MAX_ROTORS + k] * X[XA_X + k]
        reached = abs(e3 - y1) <= XA_TOL
        e3 = e3 if reached else y1
    # the polish: on the yaw boundary the nonbasic variables with a nonzero reduced cost
    # define the optimal face and stay (2); other variables on a bound start in the working set (1)
    for k in range(nv):
        X[XA_FIX + k] = 0.0
        x = X[XA_X + k]
        lo_b = x <= XA_TOL
        hi_b = x >= X[XA_UB + k] - XA_TOL
        if lo_b or hi_b:
            X[XA_X + k] = 0.0 if lo_b else X[XA_UB + k]
            X[XA_FIX + k] = 1.0
            if not reached and not _lp_is_basic(X, k):
                d = X[XA_COST + k]
                for r in range(3):
                    d -= X[XA_COST + int(X[XA_B + r])] * X[XA_T + XA_NV_MAX * r + k]
                if abs(d) > XA_TOL:
                    X[XA_FIX + k] = 2.0
    _polish(X, nv, 4 if reached else 3, e0, e1, e2, e3)
    for i in range(n):
        u[i] = S[S_PROBE + i] if S[S_PROBE + i] > 0.0 else 0.0
    for k in range(nv):
        u[int(X[XA_IDX + k])] = min(max(X[XA_X + k], 0.0), Tmax)
    return 1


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
    o0, o1, o2, o3 = T_c, l, m, yaw
    nu0, nu1, nu2, nu3 = T_c, l, m, yaw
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
            nu0, nu1, nu2, nu3 = T_c, l, m, yaw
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
    if mode == 3 and not _delivers(S, P, lam_diag, nu0, nu1, nu2, nu3, yaw, mix, u, n, Tmax):
        # the redistributed pseudo-inverse does not deliver ν inside the limits: the exact
        # prioritised solution (thrust, roll, pitch exact, yaw closest) when thrust, roll and
        # pitch are attainable; PX4's sequential desaturation when they are not
        if exact_allocate(S, P, lam_diag, o0, o1, o2, o3, u) == 1:
            S[S_ALLOC_EXACT] += 1.0
            return _clip_report(u, n, Tmax)
        for i in range(n):
            u[i] = T_c * mix[0, i] + l * mix[1, i] + m * mix[2, i]
            if S[S_FIX + i] > 0.0:
                u[i] += S[S_FIX + i]
    _desaturate(u, mix[0], 0.0, Tmax, True, n)
    _desaturate(u, mix[1], 0.0, Tmax, False, n)
    _desaturate(u, mix[2], 0.0, Tmax, False, n)
    for i in range(n):
        u[i] += yaw * mix[3, i]
    _desaturate(u, mix[3], 0.0, Tmax * (1.0 + MINIMUM_YAW_MARGIN), False, n)
    _desaturate(u, mix[0], 0.0, Tmax, True, n)
    return _clip_report(u, n, Tmax)


@kernel
def _clip_report(u, n, Tmax):
    """Final clip of the rotor thrusts to ``[0, T_max]`` (non-finite → 0); 1 if any is on a limit."""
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


@kernel
def _delivers(S, P, lam_diag, nu0, nu1, nu2, nu3, yaw, mix, u, n, Tmax):
    """Mode 3: does ``u + yaw · mix[3]`` (the redistributed pseudo-inverse) lie in ``[0, T_max]``
    and give the estimated yaw ``nu3`` (it does not when the redistribution gave yaw up)?"""
    thr = P[P_INV_THR]
    y = 0.0
    for i in range(n):
        ui = u[i] + yaw * mix[3, i]
        if ui < -XA_TOL or ui > Tmax + XA_TOL:
            return False
        if S[S_PROBE + i] <= 0.0 and lam_diag[i] >= thr:
            y += lam_diag[i] * P[P_B4 + 3 * MAX_ROTORS + i] * ui
    return abs(y - nu3) <= 1e-7 * (1.0 + abs(nu3))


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
