"""Attainable moments of a multirotor with rotors lost: the yaw range at a trim, its certificate,
and the yaw error a complete rotor loss costs at least (numpy; analysis, not flight code).

For the remaining rotors with effectiveness ``B_4`` (4 × n: thrust and the three moments,
:mod:`pmrac_mav.model.effectiveness`) and thrusts ``0 ≤ u ≤ T_max``, the yaw torques compatible
with a given thrust, roll and pitch form an interval, the range of a linear function over a
polytope.  :func:`yaw_range` computes it by brute-force vertex enumeration (every basic
solution: three rotors solve the three equalities, the others sit on a bound), exact for the
n ≤ 8 rotors of the bundled vehicles and independent of the compiled allocator
(:func:`pmrac_mav.core.allocation.exact_allocate`), which the tests check against it.

Du, Quan & Cai ("Controllability analysis for multirotor helicopter rotor degradation and
failure", JGCD 38(5), 2015) show with their available control authority index that the
alternating hexa-X (PNPNPN) loses controllability with any one rotor stopped: the yaw range at
hover ends exactly at 0.  :func:`yaw_certificate` gives the reason as a vector: a combination
``τ_z + c_x τ_x + c_y τ_y = Σ_j g_j u_j`` with every ``g_j ≥ 0`` (Farkas), so the remaining
rotors can only make that combination positive (for rotor 1 of the PX4 hexa-X,
``τ_z + 0.16 τ_x = 0.06 u_2``: only the opposite rotor 2 enters).  Integrating the plant's
``J_zz ṙ = τ_z − D_ψ r`` over the whole recovery (``∫ τ_x dt ≈ 0``: the roll rate and angle
end where they began) gives the heading change after the loss

    ``Δψ_∞ = (Σ_j g_j ∫ u_j dt − c_x ∫ τ_x dt − c_y ∫ τ_y dt) / D_ψ``,

and with first-order motors (time constant ``τ_m``) a thrust cannot fall faster than
``u_j(t_0) e^{-(t − t_0)/τ_m}``, so even a controller that knew the loss at once loses at least

    ``Δψ_min = Σ_j g_j u_j(t_0) τ_m / D_ψ``     (:func:`yaw_loss_floor`).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from ..core.constants import G
from .effectiveness import input_map


@dataclass(frozen=True)
class YawRange:
    lo: float          # N m, least attainable yaw torque (nan if the trim itself is not attainable)
    hi: float          # N m
    feasible: bool

    @property
    def two_sided(self) -> bool:
        """Both signs of yaw torque are attainable with margin (> 1e-9 N m)."""
        return self.feasible and self.lo < -1e-9 and self.hi > 1e-9


def _remaining(vehicle, lost):
    B = input_map(vehicle)[2:6]            # B_4 = [1ᵀ; W_M]
    keep = [j for j in range(vehicle.n_rotors) if j + 1 not in set(lost)]
    return B[:, keep], keep


def vertices(C, ub: float, e) -> list:
    """Every basic feasible solution of ``{0 ≤ x ≤ ub, C[:3] x = e[:3]}`` (brute force: three
    variables solve the three equalities, every other one sits on a bound)."""
    C = np.asarray(C, dtype=float)
    e = np.asarray(e, dtype=float)[:3]
    n = C.shape[1]
    out = []
    for basic in itertools.combinations(range(n), 3):
        M = C[:3, list(basic)]
        if abs(np.linalg.det(M)) < 1e-12:
            continue
        rest = [k for k in range(n) if k not in basic]
        for pat in itertools.product((0.0, ub), repeat=len(rest)):
            x = np.zeros(n)
            x[rest] = pat
            x[list(basic)] = np.linalg.solve(M, e - C[:3, rest] @ x[rest])
            if np.all(x >= -1e-9) and np.all(x <= ub + 1e-9):
                out.append(x)
    return out


def yaw_range(vehicle, lost=(), thrust_n: float | None = None, roll_nm: float = 0.0,
              pitch_nm: float = 0.0) -> YawRange:
    """Interval of yaw torque (N m) the rotors not in ``lost`` (1-based) give at the thrust
    ``thrust_n`` (default ``m g``), roll and pitch torque, each rotor in ``[0, T_max]``."""
    B, _ = _remaining(vehicle, lost)
    T = vehicle.mass_kg * G if thrust_n is None else float(thrust_n)
    ys = [float(B[3] @ x) for x in vertices(B, vehicle.thrust_max_n, (T, roll_nm, pitch_nm))]
    if not ys:
        return YawRange(float("nan"), float("nan"), False)
    return YawRange(min(ys), max(ys), True)


def yaw_certificate(vehicle, lost=()):
    """``(c, g)`` with ``[0, c_x, c_y, 1] B_4 = g`` over the remaining rotors and ``g ≥ 0`` (or
    ``g ≤ 0``: the yaw torque can only be made ≥ or ≤ ``-c_x τ_x - c_y τ_y``), when one exists.

    Found as the least-squares combination that makes ``g`` vanish on the rotors that are free
    (strictly between their bounds) at the hover vertex of least |yaw|; returns ``None`` when
    that combination does not leave ``g`` of one sign (yaw is two-sided).
    """
    B, keep = _remaining(vehicle, lost)
    r = yaw_range(vehicle, lost)
    if not r.feasible or r.two_sided:
        return None
    # rotors with g_j = 0 are those that can move without changing τ_z + c·τ: solve c from the
    # roll/pitch/yaw rows of all remaining rotors, weighting out the one(s) with the largest g
    best = None
    for drop in range(B.shape[1]):
        idx = [k for k in range(B.shape[1]) if k != drop]
        A = B[1:3, idx].T                  # roll, pitch columns
        c, *_ = np.linalg.lstsq(A, -B[3, idx], rcond=None)
        g = B[3] + c @ B[1:3]
        if np.abs(g[idx]).max() < 1e-9 and abs(g[drop]) > 1e-9:
            best = (np.r_[0.0, c, 1.0], g, keep)
            break
    if best is None:
        return None
    c, g, keep = best
    if not (np.all(g >= -1e-9) or np.all(g <= 1e-9)):
        return None
    return c, dict(zip((k + 1 for k in keep), g))


def yaw_loss_floor(vehicle, lost_rotor: int, thrust_before_n=None) -> float | None:
    """Least heading change (rad) a complete loss of ``lost_rotor`` costs on a vehicle whose
    yaw range then ends at 0: ``Σ_j g_j u_j(t_0) τ_m / D_ψ`` (module docstring), with the
    pre-loss thrusts ``thrust_before_n`` (default: hover, ``m g / n`` each).  ``None`` when the
    yaw range stays two-sided (the loss can be held), ``inf`` when it excludes 0 (the vehicle
    cannot stop yawing) or the trim is not attainable at all."""
    r = yaw_range(vehicle, (lost_rotor,))
    if r.two_sided:
        return None
    if not r.feasible or r.lo > 1e-9 or r.hi < -1e-9:
        return math.inf
    cert = yaw_certificate(vehicle, (lost_rotor,))
    if cert is None:
        return math.inf
    _, g = cert
    n = vehicle.n_rotors
    u0 = (np.full(n, vehicle.mass_kg * G / n) if thrust_before_n is None
          else np.asarray(thrust_before_n, dtype=float))
    s = sum(abs(gj) * u0[j - 1] for j, gj in g.items())
    return float(s * vehicle.motor_tau_s / vehicle.drag_rot_n_m_s_rad[2])
