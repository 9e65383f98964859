"""Index layout of the controller's flat parameter (P) and state (S) arrays.

The compiled kernels take two float64 vectors instead of objects, so a
controller step allocates nothing and crosses the Python boundary once.  Each
constant is the offset of a block; the comment gives its size, unit and shape
(row-major).  Module-level ints are compile-time constants to numba.
"""

from __future__ import annotations

MAX_ROTORS = 8
"""Per-rotor blocks have this many slots; the vehicle's rotor count ``n`` is ``P[P_NROT]`` and
every per-rotor loop runs over ``n`` (slots ``n..MAX_ROTORS-1`` stay 0).  Matrices with a rotor
index are stored row-major with row stride ``MAX_ROTORS`` (``R = MAX_ROTORS`` below)."""
R = MAX_ROTORS
HIER_ROTORS = 4
"""The hierarchical architecture's blocks (V_M, B_Λ, Λ̂_TT, the 12-parameter Λ̂_MM) are quad-X
only: the structure (27) ``Λ̂ = D + 1 vᵀ`` needs the ±½ basis (docs/ADAPTIVE_EDGES.md)."""


class _Blocks:
    def __init__(self) -> None:
        self.size = 0
        self.names: dict[str, tuple[int, int]] = {}

    def __call__(self, name: str, n: int) -> int:
        i = self.size
        self.size += n
        self.names[name] = (i, n)
        return i


# ---------------------------------------------------------------- parameters
_p = _Blocks()
P_NROT = _p("n_rotors", 1)             # number of rotors n (4, 6 or 8)
P_MASS = _p("mass", 1)                 # kg
P_J = _p("J", 9)                       # kg m², 3×3
P_JINV = _p("Jinv", 9)                 # 3×3
P_DFV = _p("D_fv", 3)                  # N s/m, diagonal (nominal, body)
P_DTW = _p("D_tw", 3)                  # N m s/rad, diagonal (nominal)
P_KP = _p("kp", 3)
P_KV = _p("kv", 3)
P_KIV = _p("kiv", 3)
P_XIV_MAX = _p("xiv_max", 3)
P_VMAX_XY = _p("vmax_xy", 1)
P_VMAX_Z = _p("vmax_z", 1)
P_TILT_MAX = _p("tilt_max", 1)         # rad
P_FMAX = _p("fmax", 1)                 # N
P_FMIN = _p("fmin", 1)                 # N
P_KATT = _p("katt", 3)
P_WC_MAX = _p("wc_max", 3)
P_KW = _p("kw", 3)
P_KIW = _p("kiw", 3)
P_XIW_MAX = _p("xiw_max", 3)
P_WFF_TAU = _p("wff_tau", 1)           # s, 0 = no J w_c_dot feed-forward
P_WM = _p("W_M", 3 * R)                # 3×n, row stride R
P_B4INV = _p("B4inv", 4 * R)           # n×4 (row i at 4 i): pinv([1ᵀ; W_M]), [T_c, l, m, n] -> T
P_B4 = _p("B4", 4 * R)                 # 4×n, row stride R: [1ᵀ; W_M]
P_TMAX = _p("T_max", 1)                # N
P_THR_FAC = _p("thr_fac", 1)           # thrust-curve factor f
P_TAU_M = _p("tau_m", 1)               # s, motor lag used by the predictor (0 = none)
P_VM = _p("V_M", 16)                   # 4×4, columns: roll, pitch, yaw, null (hierarchical: quad)
P_UMR = _p("U_Mr", 9)                  # 3×3
P_DM = _p("D_M", 3)
P_BL = _p("B_L", 16)                   # B_Λ (22), 4×4
P_BLINV = _p("B_Linv", 16)
P_F2D = _p("full2diag", 48)            # 4×12 least-squares map Λ_MM -> λ
P_MM_LO = _p("mm_lo", 12)              # box of Λ_MM entries
P_MM_HI = _p("mm_hi", 12)
P_KPRED_ATT = _p("kpred_att", 3)
P_KPRED_POS = _p("kpred_pos", 3)
P_G_AP_ATT = _p("g_ap_att", 3)              # per axis
P_G_D_ATT = _p("g_d_att", 3)              # per axis
P_G_L_ATT = _p("g_l_att", 1)
P_G_AP_POS = _p("g_ap_pos", 3)              # per axis
P_G_D_POS = _p("g_d_pos", 3)              # per axis
P_G_L_POS = _p("g_l_pos", 1)
P_AP_MAX_ATT = _p("ap_max_att", 1)
P_D_MAX_ATT = _p("d_max_att", 1)
P_AP_MAX_POS = _p("ap_max_pos", 1)
P_D_MAX_POS = _p("d_max_pos", 1)
P_PROJ_EPS = _p("proj_eps", 1)
P_LMIN = _p("lam_min", 1)
P_LMAX = _p("lam_max", 1)
P_INV_THR = _p("inv_thr", 1)
P_DZ_ATT = _p("dz_att", 1)            # rad/s, dead zone on |e_att| (0 = off)
P_DZ_POS = _p("dz_pos", 1)            # m/s, dead zone on |e_pos| (0 = off)
P_SIGMA = _p("sigma", 1)
P_EMOD = _p("emod", 1)
P_DT_MIN = _p("dt_min", 1)
P_DT_MAX = _p("dt_max", 1)
P_ARCH = _p("arch", 1)                 # 0 baseline, 1 unified, 2 hierarchical
P_PARAM = _p("param", 1)               # 0 diagonal, 1 full, 2 symmetric
P_ALLOC_LMIN = _p("alloc_lam_min", 1)  # floor of λ̂ seen by the allocator (estimation keeps lam_min)
P_CANCEL_W = _p("cancel_w", 1)         # rad/s, bandwidth of the disturbance cancellation in f_c (0 = unfiltered)
P_LAM_HORIZ = _p("lam_horiz", 1)       # weight of the horizontal predictor error in the thrust-channel λ̂ law
P_D_LEAK_D = _p("d_leak_d", 1)         # 1/s, leakage of θ̂_d,pos,D towards 0
P_RELEASE_S = _p("release_s", 1)       # s, λ̂ below the allocation floor this long releases the rotor (0 = never)
P_SPARSE_EPS = _p("sparse_eps", 1)     # ε of the deviation-weighted λ̂ gains (n > 4; 0 = plain gradient)
P_SPARSE_LEAK = _p("sparse_leak", 1)   # 1/s, re-weighted leakage of λ̂ towards 1 (n > 4)
P_YAW_SPARSE = _p("yaw_sparse", 1)     # 1/s, pull of the quad's yaw pattern of λ̂ towards its sparsest value (0 = off)
P_KPRED_POS_Q = _p("kpred_pos_q", 1)   # 1/s, K_pred of the quiet horizontal disturbance estimator
P_G_D_POS_Q = _p("g_d_pos_q", 1)       # its Γ_d (N, E)
P_FAST_E = _p("fast_e", 1)             # m/s, |e_pos,NE| above which f_c takes the fast estimate (0: always)
P_FAST_HOLD = _p("fast_hold", 1)       # s, the fast estimate stays in f_c this long after the last trigger
P_FAST_OFF_TAU = _p("fast_off_tau", 1) # s, time constant of the hand-back to the quiet estimate
# complete rotor loss (pmrac_mav.core.rotor_loss): detection and the relaxed-hover failure mode
P_RL_ENABLE = _p("rl_enable", 1)       # 1: the failure mode engages on a detection (0: detect and report only)
P_RL_W_OBS = _p("rl_w_obs", 1)         # rad/s, bandwidth of the torque-residual filter
P_RL_ALPHA_ON = _p("rl_alpha_on", 1)   # missing fraction of one rotor's thrust that declares it lost
P_RL_ALPHA_BACK = _p("rl_alpha_back", 1)  # (failure mode) fraction below which the lost rotor counts as back (< 0)
P_RL_CONFIRM_S = _p("rl_confirm_s", 1) # s, the loss condition must hold this long
P_RL_S_MIN = _p("rl_s_min", 1)         # N, filtered thrust of a rotor below which its fraction is not judged
P_RL_FIT = _p("rl_fit", 1)             # max |residual - single-rotor fit| / |residual|
P_RL_TAU = _p("rl_tau", 1)             # s, motor lag of the monitor's thrust model
P_RL_HROT = _p("rl_hrot", 4)           # rotor momentum along body z per sqrt(N), signed (0: not modelled)
P_RL_AINV = _p("rl_ainv", 36)          # per lost rotor k: 3×3 map [T, τx, τy] -> thrusts of the others (ascending)
P_RL_RHO = _p("rl_rho", 1)             # bias thrust of the opposite rotor / one neighbour's
P_RL_KN = _p("rl_kn", 1)               # rad/s per rad: spin-axis direction error -> rate command
P_RL_KW = _p("rl_kw", 1)               # 1/s, rate-loop bandwidth
P_RL_KP_XY = _p("rl_kp_xy", 1)         # 1/s², horizontal position gain
P_RL_KV_XY = _p("rl_kv_xy", 1)         # 1/s, horizontal velocity gain
P_RL_KV_Z = _p("rl_kv_z", 1)           # 1/s, vertical velocity gain
P_RL_V_DESC = _p("rl_v_desc", 1)       # m/s, descent speed (0: hold the altitude)
P_RL_TILT_MAX = _p("rl_tilt_max", 1)   # rad, max angle of the commanded thrust direction
P_RL_NTILT_MAX = _p("rl_ntilt_max", 1) # rad, max angle between the spin axis and body z
P_RL_PROBE = _p("rl_probe", 1)         # N, thrust sent to the lost rotor (shows when it works again)
P_RL_GROUND_Z = _p("rl_ground_z", 1)   # m, NED z of the ground for the descent (the local origin: 0)
P_RL_FLARE_H = _p("rl_flare_h", 1)     # m, height over which the commanded tilt falls to 0 before touchdown
# loop latency seen by the predictors (pmrac_mav.core.step.applied_thrust)
P_IN_DELAY = _p("in_delay", 1)         # s, command -> its effect in the measurements, beyond the sample hold (0: none)
P_SIZE = _p.size

ARCH_BASELINE, ARCH_UNIFIED, ARCH_HIERARCHICAL = 0, 1, 2
PARAM_DIAGONAL, PARAM_FULL, PARAM_SYMMETRIC = 0, 1, 2

# --------------------------------------------------------------------- state
_s = _Blocks()
S_T_OUTER = _s("t_outer", 1)           # s, time of the last outer sample (-1: none)
S_T_INNER = _s("t_inner", 1)
S_ARMED = _s("armed", 1)               # 1 armed
S_LANDED = _s("landed", 1)             # 1 on ground (adaptation frozen)
S_FROZEN = _s("frozen", 1)             # 1 adaptation frozen by the caller
S_XIV = _s("xiv", 3)                   # position-loop integrator (m)
S_XIW = _s("xiw", 3)                   # rate-loop integrator (rad)
S_FC = _s("f_c", 3)                    # N, desired propeller force NED (after augmentation)
S_FC_BL = _s("f_c_bl", 3)              # N, baseline part
S_QD = _s("q_d", 4)                    # desired attitude
S_WC = _s("w_c", 3)                    # rad/s, rate command
S_WC_DOT = _s("w_c_dot", 3)            # filtered derivative
S_TAU = _s("tau_c", 3)                 # N m, torque request after augmentation
S_TC = _s("T_c", 1)                    # N, collective thrust request
S_U = _s("u", R)                       # N, rotor thrusts sent (after desaturation) = s
S_SLAG = _s("s_lag", R)                # N, motor-lag model of the applied thrusts
S_SAVG = _s("s_avg", R)                # N, applied thrust averaged over the last inner interval
S_CMD = _s("cmd", R)                   # normalised motor commands
S_W_PREV = _s("w_prev", 3)             # rad/s, last measured rate
S_W_HAT = _s("w_hat", 3)               # attitude predictor state
S_E_ATT = _s("e_att", 3)               # rad/s, attitude predictor error
S_TH_AP_ATT = _s("th_ap_att", 3)
S_TH_D_ATT = _s("th_d_att", 3)         # N m
S_LAM_ATT = _s("lam_att", R)           # per-rotor λ̂ of the attitude channel (diag/symmetric)
S_LMM_SYM = _s("lmm_sym", 4)           # λ̂_MM (24)
S_LMM_FULL = _s("lmm_full", 12)        # Λ̂_MM (3×4)
S_V_PREV = _s("v_prev", 3)
S_V_HAT = _s("v_hat", 3)               # position predictor state
S_E_POS = _s("e_pos", 3)
S_TH_AP_POS = _s("th_ap_pos", 3)
S_TH_D_POS = _s("th_d_pos", 3)         # N
S_LTT = _s("l_tt", 4)                  # Λ̂_TT (1×4)
S_LAM_POS = _s("lam_pos", R)           # unified: per-rotor λ̂ (shared) — hierarchical: 2 V_M Λ̂_TTᵀ
S_NACC = _s("n_acc", 3 * R)            # ∫ (-R e3) s_avgᵀ dt over the outer interval, 3×n, row stride R
S_NACC_T = _s("n_acc_t", 1)            # s, its duration
S_N_PREV = _s("n_prev", 3 * R)         # the average used for the last position forcing
S_LAM_HAT = _s("lam_hat", R)           # diag(Λ̂) reported per rotor
S_DINV = _s("Dinv", 4)                 # allocation: D⁻¹
S_SMV = _s("sm_v", 4)                  # allocation: v of D + r vᵀ
S_FALLBACKS = _s("fallbacks", 1)       # count of Sherman–Morrison fallbacks
S_REJECTED = _s("rejected", 1)         # count of rejected (non-finite) inputs
S_SATURATED = _s("saturated", 1)       # 1 if the last allocation clipped
S_PRED_INIT = _s("pred_init", 1)       # 1 once predictors are initialised
S_REF = _s("ref", 10)                  # last reference: p, v, a, yaw
S_TILT_LIMITED = _s("tilt_limited", 1)  # 1 if the last outer step clipped f_c by the tilt/thrust limit
S_THD_POS_F = _s("th_d_pos_f", 3)     # N, low-pass of θ̂_d,pos used in f_c
S_LAM_ALLOC = _s("lam_alloc", 2 * R)   # λ̂_att, λ̂_pos floored for the allocator (scratch), R each
S_ALLOC_STATIC = _s("alloc_static", 1) # count of inner steps allocated with the static mixer (infeasible Λ̂⁻¹ demand)
S_LOW_T = _s("low_t", R)               # s, how long each rotor's λ̂ has been below the allocation floor
S_PROBE = _s("probe", R)               # N, command of a released rotor (0: not released)
S_FIX = _s("fix", R)                   # N, allocation: command of a rotor fixed (released or at a limit), -1 free
S_SCR = _s("scr", R)                   # per-rotor scratch of the adaptive laws
S_GI = _s("gi", 32)                    # allocation scratch: B_4 W² B_4ᵀ and its inverse (4×4 each)
S_V_HAT_Q = _s("v_hat_q", 3)           # m/s, quiet predictor of the velocity (N, E used; D kept for the shared kernel)
S_TH_D_POS_Q = _s("th_d_pos_q", 2)     # N, quiet horizontal disturbance estimate (N, E)
S_FAST_T = _s("fast_t", 1)             # s, time left with the fast estimate in f_c
S_FAST_W = _s("fast_w", 1)             # weight of the fast estimate in f_c (1 fast, 0 quiet)
# complete rotor loss (pmrac_mav.core.rotor_loss)
S_RL_MODE = _s("rl_mode", 1)           # 0 normal, 1 failure mode (relaxed hover, descent)
S_RL_ROTOR = _s("rl_rotor", 1)         # rotor declared lost, 1-based (0: none)
S_RL_T_DETECT = _s("rl_t_detect", 1)   # s, time of the last detection (-1: none)
S_RL_T_COND = _s("rl_t_cond", 1)       # s, since when the loss (or, in the failure mode, back) condition holds (-1)
S_RL_EVENTS = _s("rl_events", 1)       # count of detections
S_RL_SLAG = _s("rl_slag", 4)           # N, the monitor's motor-lag model of the sent thrusts
S_RL_SF = _s("rl_sf", 4)               # N, applied thrust through the residual filter
S_RL_DHAT = _s("rl_dhat", 3)           # N m, filtered torque residual J w_dot + w × (J w + h) + D w - W_M s
S_RL_ALPHA = _s("rl_alpha", 4)         # per-rotor missing fraction of its thrust that explains the residual
S_RL_F = _s("rl_f", 3)                 # N, failure mode: desired thrust force NED
S_RL_HOLD = _s("rl_hold", 3)           # failure mode: hold point (N, E), 1 once set
S_RL_NBAR = _s("rl_nbar", 3)           # spin axis in body (FRD, points up)
S_RL_SPIN = _s("rl_spin", 1)           # rad/s, rate about the spin axis
S_RL_AXIS_ERR = _s("rl_axis_err", 1)   # rad, angle between the spin axis and the commanded thrust direction
# the effectiveness estimates (attitude channel S_LAM_ATT..S_LMM_FULL, position channel
# S_LTT..S_LAM_POS) from before a loss, restored when the rotor comes back
RL_EST_ATT = S_LMM_FULL + 12 - S_LAM_ATT
RL_EST_POS = S_LAM_POS + R - S_LTT
S_RL_SNAP_T = _s("rl_snap_t", 1)       # s, time of the next snapshot of the estimates
S_RL_SNAP_N = _s("rl_snap_n", 1)       # count of snapshots taken (restore needs 2)
S_RL_SNAP_A = _s("rl_snap_a", RL_EST_ATT + RL_EST_POS)  # the older snapshot (one to two periods old)
S_RL_SNAP_B = _s("rl_snap_b", RL_EST_ATT + RL_EST_POS)  # the newer snapshot
S_XA = _s("xa", 184)                   # exact prioritised allocation (n > 4) scratch, allocation.XA_* offsets
S_ALLOC_EXACT = _s("alloc_exact", 1)   # count of inner steps allocated by the exact prioritised solver (n > 4)
# the commands sent, with their times: the delayed motor-lag model of the predictors
U_HIST = 64                            # entries (covers P_IN_DELAY up to 63 inner periods)
UH_EMPTY = -1.0e30                     # send time of an empty entry
S_UH_T = _s("uh_t", U_HIST)            # s, send time of each entry (ring; UH_EMPTY: empty)
S_UH_U = _s("uh_u", U_HIST * R)        # N, the thrusts sent then (entry-major)
S_UH_HEAD = _s("uh_head", 1)           # index of the newest entry
S_SIZE = _s.size

# ----------------------------------------------------------------- reference
# The reference vector ``ref`` of :func:`pmrac_mav.core.step.outer_step`, as
# :func:`pmrac_mav.model.trajectory.reference_at` fills it.
REF_POS = 0                            # p_d, NED (m)
REF_VEL = 3                            # v_d, NED (m/s)
REF_ACC = 6                            # a_d, NED (m/s²), the feed-forward
REF_YAW = 9                            # yaw_d (rad)
REF_YAW_RATE = 10                      # yaw rate (rad/s), written only if the vector is long enough
REF_SIZE = 11

PARAM_BLOCKS = _p.names
STATE_BLOCKS = _s.names
