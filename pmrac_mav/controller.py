"""The controller as a library object: baseline, unified or hierarchical P-MRAC.

One :class:`Controller` is what the in-process simulator, the MAVLink
companion runtime and any other simulator call.  It is built purely from a
vehicle and a controller configuration (no I/O), holds its state in two
float64 vectors, and advances with two calls that mirror PX4's loops::

    ctrl = Controller(vehicle, config, architecture="hierarchical")
    ctrl.set_reference(p_d, v_d, a_d, yaw_d)
    ctrl.update_outer(t_s, pos_ned, vel_ned, q_wxyz)         # position sample
    thrust_n, command = ctrl.update_inner(t_s, q_wxyz, omega_frd)  # attitude sample

or both at once with :meth:`step`.  The math lives in :mod:`pmrac_mav.core`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .config.controller import ARCHITECTURES, PARAMETRISATIONS, ControllerConfig
from .config.vehicle import VehicleConfig
from .core import layout as L
from .core.collective import collective_and_pattern
from .core.step import inner_step, outer_step
from .model import effectiveness as eff
from .model.gains import quiet_estimator
from .model.gains import resolve as resolve_gains
from .model import rotor_loss as rl


#: Floor of the effectiveness the allocator acts on (the estimate itself keeps
#: ``lambda_min``): a rotor estimated as lost still gets at most 1/0.5 of its
#: nominal share, so it keeps being commanded and shows when it works again.
ALLOC_LAMBDA_FLOOR = 0.5
#: Over-actuated vehicles (n > 4): a rotor whose λ̂ stays below the allocation floor this
#: long (s) is released by the allocator (weight 0, probe command; docs/ADAPTIVE_EDGES.md).
#: Longer than the short outages a quad must ride through (0.1–0.3 s in the edge suite).
RELEASE_AFTER_S = 0.25
#: Over-actuated vehicles: ε of the deviation-weighted λ̂ gains (core.adaptive.sparse_update).
SPARSITY_EPS = 0.1
#: Over-actuated vehicles: rate (1/s) of the re-weighted leakage of λ̂ towards 1 (same function).
SPARSITY_LEAK_1_S = 2.0
#: Bandwidth (rad/s) of the low-pass through which θ̂_d,pos enters f_c.
CANCEL_BANDWIDTH_RAD_S = 0.0


#: Weight of the horizontal predictor error in the thrust-channel λ̂ law
#: (0: the collective learns from the vertical channel only).
LAMBDA_HORIZONTAL_WEIGHT = 0.0
#: Leakage (1/s) of the vertical disturbance estimate θ̂_d,pos,D towards 0.
VERTICAL_DISTURBANCE_LEAK_1_S = 0.5
#: Quad: rate (1/s) at which the yaw pattern of the attitude λ̂ (the spin-signed pattern only the
#: weak yaw moment shows) moves to its sparsest value (core.adaptive.yaw_pattern_pull;
#: docs/ADAPTIVE_EDGES.md). 2 1/s: back within 0.05 within 2 s after a rotor returns.
YAW_PATTERN_SPARSE_1_S = 1.0


def _state_copy(i: int, n: int, doc: str) -> property:
    """A read-only property: a copy of the controller state block ``S[i:i+n]``."""
    return property(lambda self: self.S[i:i + n].copy(), doc=doc)


class ControllerError(ValueError):
    """A controller cannot be built for this vehicle/configuration."""


def _state_limit(limit, gain) -> np.ndarray:
    """Integrator state clamp from a clamp on its output ``|K_i x_i| <= limit``."""
    lim = np.asarray(limit, dtype=float)
    k = np.asarray(gain, dtype=float)
    return np.where(k > 0.0, lim / np.where(k > 0.0, k, 1.0), 0.0)


def _design_constants() -> tuple:
    return (ALLOC_LAMBDA_FLOOR, CANCEL_BANDWIDTH_RAD_S, LAMBDA_HORIZONTAL_WEIGHT, VERTICAL_DISTURBANCE_LEAK_1_S,
            RELEASE_AFTER_S, SPARSITY_EPS, SPARSITY_LEAK_1_S, YAW_PATTERN_SPARSE_1_S, rl.DEFAULTS)


@functools.lru_cache(maxsize=32)
def _build_parameters_cached(vehicle, config, architecture, constants) -> np.ndarray:
    P = _build_parameters(vehicle, config, architecture)
    P.flags.writeable = False
    return P


def build_parameters(vehicle: VehicleConfig, config: ControllerConfig, architecture: str) -> np.ndarray:
    """Pack the parameter vector ``P`` (see :mod:`pmrac_mav.core.layout`); a fresh array.

    Memoised on (vehicle, config, architecture, the design constants above):
    a campaign builds the same controller thousands of times.
    """
    try:
        return _build_parameters_cached(vehicle, config, architecture, _design_constants()).copy()
    except TypeError:  # an unhashable (hand-built) configuration
        return _build_parameters(vehicle, config, architecture)


def _build_parameters(vehicle: VehicleConfig, config: ControllerConfig, architecture: str) -> np.ndarray:
    if architecture not in ARCHITECTURES:
        raise ControllerError(f"architecture must be one of {', '.join(ARCHITECTURES)}, got {architecture!r}")
    n = vehicle.n_rotors
    if n > L.MAX_ROTORS:
        raise ControllerError(f"{n} rotors: the controller flies at most {L.MAX_ROTORS}")
    if architecture == "hierarchical" and n != L.HIER_ROTORS:
        raise ControllerError(
            f"hierarchical allocation is defined for a quad-X (its D + 1 vᵀ structure (27) needs the ±1/2 "
            f"moment basis of 4 rotors); this vehicle has {n} rotors: use unified or baseline"
        )
    P = np.zeros(L.P_SIZE)
    # absent gains derived from the vehicle's physics (docs/GAINS.md)
    config = resolve_gains(vehicle, config)
    pos, att, ad = config.position, config.attitude, config.adaptive
    J = vehicle.inertia
    W_M = eff.moment_map(vehicle)
    basis = eff.moment_basis(W_M)
    if architecture == "hierarchical" and not basis.symmetric:
        raise ControllerError(
            "hierarchical allocation needs a rotor geometry whose moment map has a ±1/2 basis "
            "(rectangular quad-X); this vehicle has none"
        )
    if ad.parametrisation == "symmetric" and architecture == "hierarchical" and basis.B_Lambda is None:
        raise ControllerError("the symmetric parametrisation needs a symmetric quad-X")

    def put(i, values):
        a = np.asarray(values, dtype=float).ravel()
        P[i:i + a.size] = a

    put(L.P_NROT, n)
    put(L.P_MASS, vehicle.mass_kg)
    put(L.P_J, J)
    put(L.P_JINV, np.linalg.inv(J))
    put(L.P_DFV, vehicle.drag_lin_n_s_m)
    put(L.P_DTW, vehicle.drag_rot_n_m_s_rad)
    put(L.P_KP, pos.kp)
    put(L.P_KV, pos.kv)
    put(L.P_KIV, pos.kiv)
    put(L.P_XIV_MAX, _state_limit(pos.integrator_limit_n, pos.kiv))
    put(L.P_VMAX_XY, pos.vel_max_xy_m_s)
    put(L.P_VMAX_Z, pos.vel_max_z_m_s)
    put(L.P_TILT_MAX, math.radians(pos.tilt_max_deg))
    total = vehicle.n_rotors * vehicle.thrust_max_n
    put(L.P_FMAX, pos.thrust_max_frac * total)
    put(L.P_FMIN, pos.thrust_min_frac * total)
    put(L.P_KATT, att.k_att)
    put(L.P_WC_MAX, att.rate_max_rad_s)
    put(L.P_KW, att.kw)
    put(L.P_KIW, att.kiw)
    put(L.P_XIW_MAX, _state_limit(att.integrator_limit_n_m, att.kiw))
    put(L.P_WFF_TAU, att.rate_ff_tau_s)
    B4 = np.vstack([np.ones((1, n)), W_M])
    R = L.MAX_ROTORS
    for k in range(3):
        put(L.P_WM + R * k, W_M[k])
    for k in range(4):
        put(L.P_B4 + R * k, B4[k])
    put(L.P_B4INV, eff.allocation_matrix(vehicle))
    put(L.P_TMAX, vehicle.thrust_max_n)
    put(L.P_THR_FAC, vehicle.thrust_curve_factor)
    put(L.P_TAU_M, vehicle.motor_tau_s if ad.motor_lag_model else 0.0)
    put(L.P_IN_DELAY, getattr(ad, "loop_delay_s", 0.0))
    if n == L.HIER_ROTORS:
        # the hierarchical architecture's blocks (quad-X; unified and baseline do not read them)
        put(L.P_VM, basis.V_M)
        put(L.P_UMR, basis.U_Mr)
        put(L.P_DM, basis.D_M)
        if basis.B_Lambda is not None:
            put(L.P_BL, basis.B_Lambda)
            put(L.P_BLINV, np.linalg.inv(basis.B_Lambda))
        put(L.P_F2D, eff.full_to_diagonal(basis.V_M))
        lo, hi = eff.entry_bounds(basis.V_M, ad.lambda_min, ad.lambda_max)
        put(L.P_MM_LO, lo)
        put(L.P_MM_HI, hi)
    a, p = ad.attitude, ad.position
    put(L.P_KPRED_ATT, a.k_pred)
    put(L.P_KPRED_POS, p.k_pred)
    put(L.P_G_AP_ATT, a.gamma_theta_ap)
    # Γ's are physical (derived per vehicle by model.gains, or given in the file)
    put(L.P_G_D_ATT, a.gamma_theta_d)
    put(L.P_G_L_ATT, a.gamma_lambda)
    put(L.P_G_AP_POS, p.gamma_theta_ap)
    put(L.P_G_D_POS, p.gamma_theta_d)
    put(L.P_G_L_POS, p.gamma_lambda)
    # the quiet horizontal disturbance estimator (off by default; docs/GAINS.md)
    k_q, g_q, e_q, hold_q, off_q = quiet_estimator(vehicle, config.targets)
    put(L.P_KPRED_POS_Q, k_q)
    put(L.P_G_D_POS_Q, g_q)
    put(L.P_FAST_E, e_q)
    put(L.P_FAST_HOLD, hold_q)
    put(L.P_FAST_OFF_TAU, off_q)
    put(L.P_AP_MAX_ATT, a.theta_ap_max)
    put(L.P_D_MAX_ATT, a.theta_d_max)
    put(L.P_AP_MAX_POS, p.theta_ap_max)
    put(L.P_D_MAX_POS, p.theta_d_max)
    put(L.P_DZ_ATT, a.dead_zone)
    put(L.P_DZ_POS, p.dead_zone)
    put(L.P_PROJ_EPS, ad.projection_eps)
    put(L.P_LMIN, ad.lambda_min)
    put(L.P_LMAX, ad.lambda_max)
    put(L.P_INV_THR, ad.inverse_threshold)
    put(L.P_SIGMA, ad.sigma_mod)
    put(L.P_EMOD, ad.e_mod)
    put(L.P_DT_MIN, config.dt_min_s)
    put(L.P_DT_MAX, config.dt_max_s)
    put(L.P_ALLOC_LMIN, getattr(ad, "allocation_lambda_floor", ALLOC_LAMBDA_FLOOR))
    put(L.P_CANCEL_W, getattr(ad, "cancel_bandwidth_rad_s", CANCEL_BANDWIDTH_RAD_S))
    put(L.P_LAM_HORIZ, getattr(ad, "lambda_horizontal_weight", LAMBDA_HORIZONTAL_WEIGHT))
    put(L.P_D_LEAK_D, getattr(ad, "vertical_disturbance_leak_1_s", VERTICAL_DISTURBANCE_LEAK_1_S))
    put(L.P_RELEASE_S, getattr(ad, "release_after_s", RELEASE_AFTER_S) if n > 4 else 0.0)
    put(L.P_SPARSE_EPS, getattr(ad, "sparsity_eps", SPARSITY_EPS) if n > 4 else 0.0)
    put(L.P_SPARSE_LEAK, getattr(ad, "sparsity_leak_1_s", SPARSITY_LEAK_1_S) if n > 4 else 0.0)
    put(L.P_YAW_SPARSE, getattr(ad, "yaw_pattern_sparse_1_s", YAW_PATTERN_SPARSE_1_S) if n == 4 else 0.0)
    put(L.P_ARCH, ARCHITECTURES.index(architecture))
    put(L.P_PARAM, PARAMETRISATIONS.index(ad.parametrisation))
    rl.put_parameters(P, vehicle, getattr(config, "rotor_loss", rl.DEFAULTS))
    return P


def initial_state(P: np.ndarray) -> np.ndarray:
    """State vector ``S`` of a fresh controller: nominal estimates (Λ̂ = I), no history."""
    S = np.zeros(L.S_SIZE)
    S[L.S_T_OUTER] = -1.0
    S[L.S_T_INNER] = -1.0
    S[L.S_ARMED] = 1.0
    S[L.S_QD] = 1.0
    n = int(P[L.P_NROT])
    S[L.S_LAM_ATT:L.S_LAM_ATT + n] = 1.0
    S[L.S_LAM_POS:L.S_LAM_POS + n] = 1.0
    S[L.S_LAM_HAT:L.S_LAM_HAT + n] = 1.0
    V_M = P[L.P_VM:L.P_VM + 16].reshape(4, 4)   # hierarchical blocks: quad-X only (zero otherwise)
    S[L.S_LMM_FULL:L.S_LMM_FULL + 12] = eff.lambda_mm(V_M, np.ones(4)).ravel()
    S[L.S_LMM_SYM:L.S_LMM_SYM + 4] = P[L.P_BL:L.P_BL + 16].reshape(4, 4) @ np.ones(4)
    S[L.S_LTT:L.S_LTT + 4] = 0.5 * V_M.T @ np.ones(4)
    S[L.S_DINV:L.S_DINV + 4] = 1.0
    S[L.S_RL_T_DETECT] = -1.0
    S[L.S_RL_T_COND] = -1.0
    S[L.S_RL_NBAR + 2] = -1.0
    S[L.S_UH_T:L.S_UH_T + L.U_HIST] = L.UH_EMPTY
    return S


@dataclass(frozen=True)
class Estimates:
    """Snapshot of the adaptive estimates (all plain arrays; units in names)."""

    lambda_hat: np.ndarray          # diag(Λ̂) per rotor (1..4)
    lambda_att: np.ndarray          # attitude-channel λ̂ (rotor space)
    lambda_pos: np.ndarray          # thrust-channel λ̂ (rotor space)
    theta_d_pos_n: np.ndarray       # θ̂_d of the position subsystem, N (NED)
    theta_d_att_n_m: np.ndarray     # θ̂_d of the attitude subsystem, N m (FRD)
    theta_ap_pos: np.ndarray
    theta_ap_att: np.ndarray
    e_pos_m_s: np.ndarray           # position predictor error (v - v̂)
    e_att_rad_s: np.ndarray         # attitude predictor error (w - ŵ)
    allocation_fallbacks: int
    rejected_inputs: int
    collective_hat: float = 1.0     # mean of diag(Λ̂): thrust effectiveness, mass-ambiguous in hover
    pattern_hat: np.ndarray = None  # diag(Λ̂) / collective: per-rotor pattern (observable from torques)
    allocation_static_steps: int = 0  # inner steps allocated with the static mixer (infeasible demand)
    allocation_exact_steps: int = 0   # n > 4: inner steps allocated by the exact prioritised solver
    rotor_lost: int = 0             # rotor declared completely lost (1..4), 0: none
    rotor_loss_t_s: float | None = None  # time of the last complete-loss detection (controller clock), None: never
    rotor_loss_events: int = 0      # count of complete-loss detections
    failure_mode: bool = False      # the relaxed-hover failure mode flies the vehicle
    spin_rate_rad_s: float = 0.0    # failure mode: body rate about the spin axis
    spin_axis_err_rad: float = 0.0  # failure mode: angle between the spin axis and the commanded thrust direction

    def as_dict(self) -> dict:
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in self.__dict__.items()}


class Controller:
    """Baseline or P-MRAC-augmented quadrotor controller (see module docstring).

    Parameters
    ----------
    vehicle : VehicleConfig
    config : ControllerConfig, optional (defaults: the tuned baseline)
    architecture : ``"baseline"``, ``"unified"`` or ``"hierarchical"``
    """

    def __init__(self, vehicle: VehicleConfig, config: ControllerConfig | None = None,
                 architecture: str = "hierarchical"):
        self.vehicle = vehicle
        # the configuration with every absent gain derived for this vehicle
        self.config = resolve_gains(vehicle, config if config is not None else ControllerConfig())
        self.architecture = architecture
        self.P = build_parameters(vehicle, self.config, architecture)
        self.S = initial_state(self.P)
        self.n_rotors = vehicle.n_rotors
        self._mix = np.zeros((4, L.MAX_ROTORS))
        self._ref = np.zeros(10)
        self._pos = np.zeros(3)
        self._vel = np.zeros(3)
        self._q = np.zeros(4)
        self._w = np.zeros(3)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to the state of a fresh controller (estimates nominal, integrators zero)."""
        armed = self.S[L.S_ARMED]
        self.S[:] = initial_state(self.P)
        self.S[L.S_ARMED] = armed

    def start_in_hover(self, thrust_n) -> None:
        """Take over a vehicle already flying: the last sent rotor thrusts and the motor-lag
        model of the applied thrusts start at ``thrust_n`` (N, one value or one per rotor)."""
        n = self.n_rotors
        self.S[L.S_U:L.S_U + n] = thrust_n
        self.S[L.S_SLAG:L.S_SLAG + n] = thrust_n

    def set_armed(self, armed: bool) -> None:
        self.S[L.S_ARMED] = 1.0 if armed else 0.0

    def set_landed(self, landed: bool) -> None:
        """On the ground: integrators held, adaptation frozen (DESIGN §5.4)."""
        self.S[L.S_LANDED] = 1.0 if landed else 0.0

    def freeze_adaptation(self, frozen: bool = True) -> None:
        """Hold every estimate (e.g. on stale telemetry); the predictors track the measurement."""
        self.S[L.S_FROZEN] = 1.0 if frozen else 0.0

    @property
    def adaptive(self) -> bool:
        return self.architecture != "baseline"

    # -------------------------------------------------------------- the loops
    def set_reference(self, pos_ned, vel_ned=(0.0, 0.0, 0.0), acc_ned=(0.0, 0.0, 0.0), yaw_rad=0.0) -> None:
        r = self._ref
        r[L.REF_POS:L.REF_POS + 3] = pos_ned
        r[L.REF_VEL:L.REF_VEL + 3] = vel_ned
        r[L.REF_ACC:L.REF_ACC + 3] = acc_ned
        r[L.REF_YAW] = yaw_rad

    def update_outer(self, t_s: float, pos_ned, vel_ned, q_wxyz) -> bool:
        """Position sample: position loop and position predictor. False if rejected."""
        self._pos[:] = pos_ned
        self._vel[:] = vel_ned
        self._q[:] = q_wxyz
        return outer_step(self.S, self.P, float(t_s), self._pos, self._vel, self._q, self._ref) == 0

    def update_inner(self, t_s: float, q_wxyz, omega_frd) -> tuple[np.ndarray, np.ndarray]:
        """Attitude sample: returns (rotor thrusts N, normalised motor commands), copies."""
        self._q[:] = q_wxyz
        self._w[:] = omega_frd
        inner_step(self.S, self.P, float(t_s), self._q, self._w, self._mix)
        return self.thrust_n, self.command

    def step(self, t_s, pos_ned, vel_ned, q_wxyz, omega_frd, reference=None):
        """Both loops on one measurement; ``reference`` = (p, v, a, yaw) or None (keep)."""
        if reference is not None:
            self.set_reference(*reference)
        self.update_outer(t_s, pos_ned, vel_ned, q_wxyz)
        return self.update_inner(t_s, q_wxyz, omega_frd)

    # ---------------------------------------------------------------- outputs
    @property
    def thrust_n(self) -> np.ndarray:
        """Rotor thrusts (N, n values) sent by the last inner step (after desaturation), a copy."""
        return self.S[L.S_U:L.S_U + self.n_rotors].copy()

    @property
    def command(self) -> np.ndarray:
        """Normalised motor commands (0..1, n values) of the last inner step, a copy."""
        return self.S[L.S_CMD:L.S_CMD + self.n_rotors].copy()

    attitude_setpoint = _state_copy(L.S_QD, 4, "Desired attitude q_d [w, x, y, z] (FRD -> NED) of the last outer "
                                               "step, a copy.")
    rate_setpoint = _state_copy(L.S_WC, 3, "Body-rate command w_c (rad/s, FRD) of the last inner step, a copy.")

    @property
    def rotor_lost(self) -> int:
        """Rotor declared completely lost (1..4), 0 if none (cheap: no :meth:`estimates` snapshot)."""
        return int(self.S[L.S_RL_ROTOR])

    @property
    def rotor_loss_events(self) -> int:
        """Count of complete-rotor-loss detections so far."""
        return int(self.S[L.S_RL_EVENTS])

    @property
    def collective_thrust_n(self) -> float:
        """Collective thrust request ``T_c`` (N) of the last inner step."""
        return float(self.S[L.S_TC])

    @property
    def rotor_thrust_max_n(self) -> float:
        """Per-rotor maximum thrust ``T_max`` (N) the controller allocates against."""
        return float(self.P[L.P_TMAX])

    @property
    def saturated(self) -> bool:
        return bool(self.S[L.S_SATURATED] > 0.5)

    def estimates(self) -> Estimates:
        S = self.S

        def g(i, n):
            return S[i:i + n].copy()

        # In hover a uniform efficiency loss and an added mass (or a steady
        # vertical force) are the same thing to the thrust channel: the mean
        # of λ̂ is reported as a collective, mass-ambiguous effectiveness, and
        # the per-rotor pattern (what the torques observe) separately.
        n = self.n_rotors
        lam = g(L.S_LAM_HAT, n)
        coll, pattern = collective_and_pattern(lam)

        return Estimates(
            lambda_hat=g(L.S_LAM_HAT, n),
            lambda_att=g(L.S_LAM_ATT, n),
            lambda_pos=g(L.S_LAM_POS, n),
            theta_d_pos_n=g(L.S_TH_D_POS, 3),
            theta_d_att_n_m=g(L.S_TH_D_ATT, 3),
            theta_ap_pos=g(L.S_TH_AP_POS, 3),
            theta_ap_att=g(L.S_TH_AP_ATT, 3),
            e_pos_m_s=g(L.S_E_POS, 3),
            e_att_rad_s=g(L.S_E_ATT, 3),
            allocation_fallbacks=int(S[L.S_FALLBACKS]),
            rejected_inputs=int(S[L.S_REJECTED]),
            collective_hat=coll,
            pattern_hat=pattern,
            allocation_static_steps=int(S[L.S_ALLOC_STATIC]),
            allocation_exact_steps=int(S[L.S_ALLOC_EXACT]),
            rotor_lost=int(S[L.S_RL_ROTOR]),
            rotor_loss_t_s=float(S[L.S_RL_T_DETECT]) if S[L.S_RL_T_DETECT] >= 0.0 else None,
            rotor_loss_events=int(S[L.S_RL_EVENTS]),
            failure_mode=bool(S[L.S_RL_MODE] > 0.5),
            spin_rate_rad_s=float(S[L.S_RL_SPIN]),
            spin_axis_err_rad=float(S[L.S_RL_AXIS_ERR]),
        )
