"""Parameters of the complete-rotor-loss detector and failure mode (kernels: :mod:`pmrac_mav.core.rotor_loss`).

:data:`DEFAULTS` are the design values (docs/ROTOR_LOSS.md says where each
comes from); :func:`put_parameters` writes them and the vehicle-derived
blocks into the controller's parameter vector.  :func:`relaxed_hover` solves
the full (not linearised) relaxed-hover equilibrium for a vehicle, the
number the analysis and the README quote.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core import layout as L
from ..core.constants import G


@dataclass(frozen=True)
class RotorLossDesign:
    enable: bool = True             # the failure mode engages on a detection
    w_obs_rad_s: float = 250.0      # residual filter bandwidth
    alpha_on: float = 0.975         # missing fraction that declares a rotor lost
    alpha_back: float = -0.5        # failure mode: the probe thrust is at least half there -> back
    confirm_s: float = 0.006        # the condition must hold this long (3 inner steps at 500 Hz)
    s_min_n: float = 0.4            # thrust below which a rotor's fraction is not judged
    fit_max: float = 0.35           # relative misfit of the single-rotor explanation
    rho: float = 0.03               # opposite rotor's bias / a neighbour's thrust
    kn_rad_s: float = 4.0           # spin-axis direction -> rate command
    kw_1_s: float = 25.0            # rate loop
    kp_xy: float = 0.6              # horizontal position gain (1/s²)
    kv_xy: float = 1.2              # horizontal velocity gain (1/s)
    kv_z: float = 2.0               # vertical velocity gain (1/s)
    v_desc_m_s: float = 0.8         # descent speed; 0 = hold the altitude
    tilt_max_deg: float = 15.0      # commanded thrust direction
    flare_h_m: float = 1.5          # height over which that tilt falls to 0 before touchdown
    ntilt_max_deg: float = 30.0     # spin axis vs body z
    probe_n: float = 0.8            # thrust kept on the lost rotor


DEFAULTS = RotorLossDesign()


def remaining_allocation(vehicle) -> np.ndarray:
    """Per lost rotor k (4 blocks of 3×3): the map [T, τx, τy] -> thrusts of the other three (ascending)."""
    xy = vehicle.rotor_xy_m
    out = np.zeros((4, 3, 3))
    for k in range(4):
        idx = [i for i in range(4) if i != k]
        A = np.array([[1.0] * 3, [-xy[i, 1] for i in idx], [xy[i, 0] for i in idx]])
        out[k] = np.linalg.inv(A)
    return out


def put_parameters(P: np.ndarray, vehicle, design: RotorLossDesign = DEFAULTS) -> None:
    """Write the P_RL_* blocks for ``vehicle`` (a quad-X) into ``P``.

    The detector and the failure mode are quad-specific (a hexa or octo keeps yaw authority after one
    rotor loss and needs no relaxed hover): on another vehicle both are off (threshold > 1, no
    failure mode)."""
    d = design
    P[L.P_RL_W_OBS] = d.w_obs_rad_s
    if vehicle.n_rotors != 4:
        P[L.P_RL_ENABLE] = 0.0
        P[L.P_RL_ALPHA_ON] = math.inf
        P[L.P_RL_CONFIRM_S] = math.inf
        return
    P[L.P_RL_ENABLE] = 1.0 if d.enable else 0.0
    P[L.P_RL_ALPHA_ON] = d.alpha_on
    P[L.P_RL_ALPHA_BACK] = d.alpha_back
    P[L.P_RL_CONFIRM_S] = d.confirm_s
    P[L.P_RL_S_MIN] = d.s_min_n
    P[L.P_RL_FIT] = d.fit_max
    P[L.P_RL_TAU] = vehicle.motor_tau_s
    P[L.P_RL_HROT:L.P_RL_HROT + 4] = -vehicle.spins * vehicle.rotor_momentum_coeff
    P[L.P_RL_AINV:L.P_RL_AINV + 36] = remaining_allocation(vehicle).ravel()
    P[L.P_RL_RHO] = d.rho
    P[L.P_RL_KN] = d.kn_rad_s
    P[L.P_RL_KW] = d.kw_1_s
    P[L.P_RL_KP_XY] = d.kp_xy
    P[L.P_RL_KV_XY] = d.kv_xy
    P[L.P_RL_KV_Z] = d.kv_z
    P[L.P_RL_V_DESC] = d.v_desc_m_s
    P[L.P_RL_TILT_MAX] = math.radians(d.tilt_max_deg)
    P[L.P_RL_NTILT_MAX] = math.radians(d.ntilt_max_deg)
    P[L.P_RL_PROBE] = d.probe_n
    P[L.P_RL_GROUND_Z] = 0.0
    P[L.P_RL_FLARE_H] = d.flare_h_m


def relaxed_hover(vehicle, lost: int, rho: float, thrust_n: float | None = None) -> dict | None:
    """Full relaxed-hover equilibrium with rotor ``lost`` (1-based) off (Mueller & D'Andrea 2016).

    Unknowns: the two neighbours' thrusts (by symmetry equal), the spin axis
    n̄ (body, unit, up) and the spin rate ω; the opposite rotor at ``rho``
    times a neighbour.  Equations: ``n̄ · (thrust) = thrust_n`` (default: the
    weight) and ``ω n̄ × (J ω n̄ + h_r) + D ω n̄ = W_M T``.  Newton from a few
    starts; None if none converges.
    """
    k = lost - 1
    J = vehicle.inertia
    D = vehicle.drag_rot
    W = np.array([-vehicle.rotor_xy_m[:, 1], vehicle.rotor_xy_m[:, 0], vehicle.spins * vehicle.kappa_m])
    hc = -vehicle.spins * vehicle.rotor_momentum_coeff
    xy = vehicle.rotor_xy_m
    o = int(np.argmax(((xy - xy[k]) ** 2).sum(axis=1)))
    need = vehicle.mass_kg * G if thrust_n is None else thrust_n

    def thrusts(z):
        T = np.full(4, z[0])
        T[k] = 0.0
        T[o] = rho * z[0]
        return T

    def F(z):
        T = thrusts(z)
        nx, ny, w = z[1], z[2], z[3]
        nz = -math.sqrt(max(1.0 - nx * nx - ny * ny, 1e-12))
        n = np.array([nx, ny, nz])
        om = w * n
        h = np.array([0.0, 0.0, float(hc @ np.sqrt(np.maximum(T, 0.0)))])
        res = np.cross(om, J @ om + h) + D @ om - W @ T
        return np.array([res[0], res[1], res[2], -nz * T.sum() - need])

    for w0 in (8.0, -8.0, 20.0, -20.0, 3.0, -3.0):
        for n0 in (0.1, -0.1, 0.3, -0.3):
            z = np.array([need / 2.0, n0, -n0, w0])
            for _ in range(60):
                f = F(z)
                if np.max(np.abs(f)) < 1e-11:
                    break
                Jm = np.empty((4, 4))
                for j in range(4):
                    dz = np.zeros(4)
                    dz[j] = 1e-7
                    Jm[:, j] = (F(z + dz) - f) / 1e-7
                try:
                    z = z + np.linalg.solve(Jm, -f)
                except np.linalg.LinAlgError:
                    break
                if not np.all(np.isfinite(z)) or abs(z[1]) >= 1 or abs(z[2]) >= 1:
                    break
            if np.all(np.isfinite(z)) and np.max(np.abs(F(z))) < 1e-8 and z[0] > 0:
                T = thrusts(z)
                nz = -math.sqrt(1.0 - z[1] ** 2 - z[2] ** 2)
                return {"thrust_n": T.tolist(), "axis_body": [z[1], z[2], nz],
                        "axis_tilt_deg": math.degrees(math.acos(-nz)), "spin_rad_s": float(z[3]),
                        "max_thrust_frac": float(T.max() / vehicle.thrust_max_n)}
    return None


__all__ = ["RotorLossDesign", "DEFAULTS", "put_parameters", "relaxed_hover", "remaining_allocation"]
