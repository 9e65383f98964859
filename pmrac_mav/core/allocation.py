"""Control allocation kernels (DESIGN §6, thesis (19), (20), (27), (28)).

``u = Λ̂⁻¹ pinv(B_a) ν`` with ``pinv(B_a) ν = B_4⁻¹ [T_c; τ]`` computed once.
``Λ̂⁻¹`` is applied, never formed: diagonal for ``unified`` (19), the
Sherman–Morrison form of ``D + 1 vᵀ`` for ``hierarchical`` (28), the identity
for ``baseline``.  Saturation follows PX4's sequential desaturation (roll and
pitch first, then thrust, yaw last).

The caller (:func:`pmrac_mav.core.step.inner_step`) hands these kernels the
estimates floored at the allocation floor (``P_ALLOC_LMIN``, 0.5 by default),
so rule (19) only acts for a floor below ``inverse_threshold``; and when the
``Λ̂⁻¹``-weighted allocation cannot deliver half of ``T_c`` it allocates that
step with the static mixer (docs/ADAPTIVE_EDGES.md, items 1–2).
"""

from __future__ import annotations

import math

from ..jit import kernel
from .layout import P_B4INV, P_INV_THR, P_TMAX, S_DINV, S_FALLBACKS, S_SMV

SM_DENOM_MIN = 1e-3
MINIMUM_YAW_MARGIN = 0.15
"""Headroom above full thrust given to yaw, as a fraction of ``T_max``: PX4's
``ControlAllocationSequentialDesaturation::MINIMUM_YAW_MARGIN`` (0.15)."""


@kernel
def diagonal_inverse(lam, thr, out):
    """(19): ``1/λ̂_i``, and 0 where ``λ̂_i`` is below ``thr`` (rotor treated as lost)."""
    for i in range(4):
        out[i] = 1.0 / lam[i] if lam[i] >= thr else 0.0


@kernel
def sherman_morrison_setup(S, P, lam_att, lam_pos):
    """Hierarchical ``Λ̂ = V_Mr Λ̂_MM V_Mᵀ + V_Tr Λ̂_TT V_Mᵀ = D + 1 vᵀ`` (27).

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
    """(28): ``out = (D + 1 vᵀ)⁻¹ y = D⁻¹ y - D⁻¹ 1 (vᵀ D⁻¹ y) / (1 + vᵀ D⁻¹ 1)``."""
    num = 0.0
    den = 1.0
    for i in range(4):
        num += v[i] * Dinv[i] * y[i]
        den += v[i] * Dinv[i]
    k = num / den
    for i in range(4):
        out[i] = Dinv[i] * y[i] - Dinv[i] * k


@kernel
def _desat_gain(sp, vec, lo, hi):
    """PX4 ``computeDesaturationGain``: the gain along ``vec`` that reduces saturation most."""
    k_min = 0.0
    k_max = 0.0
    for i in range(4):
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
def _desaturate(sp, vec, lo, hi, reduce_only):
    """PX4 ``desaturateActuators``; with ``reduce_only`` the gain may not be positive."""
    g = _desat_gain(sp, vec, lo, hi)
    if reduce_only and g > 0.0:
        return
    for i in range(4):
        sp[i] += g * vec[i]
    g = 0.5 * _desat_gain(sp, vec, lo, hi)
    if reduce_only and g > 0.0:
        return
    for i in range(4):
        sp[i] += g * vec[i]


@kernel
def allocate(S, P, mode, lam_diag, T_c, l, m, n, mix, u):
    """Rotor thrusts ``u`` (N) for ``ν = [T_c, l, m, n]``, desaturated and clipped.

    ``mode`` 0: static ``B_4⁻¹`` (baseline); 1: diagonal ``Λ̂⁻¹`` from
    ``lam_diag`` (19)–(20); 2: Sherman–Morrison with the ``D⁻¹, v`` stored by
    :func:`sherman_morrison_setup`.  ``mix`` is a 4×4 scratch array that
    receives the effective mixer columns ``Λ̂⁻¹ B_4⁻¹``.  Returns 1 if any
    rotor ended on a limit (0 or T_max).
    """
    Tmax = P[P_TMAX]
    thr = P[P_INV_THR]
    # effective mixer, column j = Λ̂⁻¹ B_4⁻¹[:, j]
    for j in range(4):
        for i in range(4):
            mix[j, i] = P[P_B4INV + 4 * i + j]
        if mode == 1:
            for i in range(4):
                mix[j, i] = mix[j, i] / lam_diag[i] if lam_diag[i] >= thr else 0.0
        elif mode == 2:
            sherman_morrison_apply(S[S_DINV:S_DINV + 4], S[S_SMV:S_SMV + 4], mix[j], mix[j])
    # roll/pitch + thrust, reduce thrust only, then roll, pitch; yaw last (PX4 airmode off)
    for i in range(4):
        u[i] = T_c * mix[0, i] + l * mix[1, i] + m * mix[2, i]
    _desaturate(u, mix[0], 0.0, Tmax, True)
    _desaturate(u, mix[1], 0.0, Tmax, False)
    _desaturate(u, mix[2], 0.0, Tmax, False)
    for i in range(4):
        u[i] += n * mix[3, i]
    _desaturate(u, mix[3], 0.0, Tmax * (1.0 + MINIMUM_YAW_MARGIN), False)
    _desaturate(u, mix[0], 0.0, Tmax, True)
    sat = 0
    for i in range(4):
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
