"""Known answers for the P-MRAC kernels: projection, Sherman–Morrison, (27), predictor decay."""

import math

import numpy as np
import pytest

from pmrac_mav.config.controller import AdaptiveConfig, ControllerConfig
from pmrac_mav.controller import Controller
from pmrac_mav.core import layout as L
from pmrac_mav.core.adaptive import attitude_predictor, position_predictor, projection, update_theta
from pmrac_mav.core.allocation import allocate, sherman_morrison_apply, sherman_morrison_setup
from pmrac_mav.core.step import inner_step, outer_step
from pmrac_mav.model import effectiveness as eff
from pmrac_mav.core.constants import G



def _config(**adaptive):
    return ControllerConfig(adaptive=AdaptiveConfig(**adaptive))


# ------------------------------------------------------------------ projection
def test_projection_inequality():
    """(θ - θ*)ᵀ (Proj(θ, y) - y) ≤ 0 for every admissible θ* (Lavretsky & Wise, Lemma 11.3)."""
    rng = np.random.default_rng(0)
    theta_max, eps = 2.0, 0.1
    inner = theta_max / math.sqrt(1.0 + eps)
    worst = -np.inf
    for _ in range(5000):
        th = rng.normal(size=3)
        th *= rng.uniform(0.0, theta_max) / np.linalg.norm(th)
        star = rng.normal(size=3)
        star *= rng.uniform(0.0, inner) / np.linalg.norm(star)
        y = rng.normal(size=3) * 3.0
        p = np.array(projection(*th, *y, theta_max, eps))
        worst = max(worst, float((th - star) @ (p - y)))
    assert worst <= 1e-12


def test_projection_is_identity_inside_and_tangent_on_boundary():
    theta_max, eps = 1.0, 0.1
    y = np.array([0.3, -0.2, 0.5])
    th = np.array([0.1, 0.0, 0.0])
    np.testing.assert_array_equal(projection(*th, *y, theta_max, eps), y)
    # on the boundary |θ| = θ_max with y pointing outwards: the result is tangent
    th = np.array([1.0, 0.0, 0.0])
    p = np.array(projection(*th, 1.0, 0.4, 0.0, theta_max, eps))
    assert abs(p @ th) < 1e-12
    np.testing.assert_allclose(p, [0.0, 0.4, 0.0], atol=1e-12)
    # pointing inwards: untouched
    np.testing.assert_array_equal(projection(*th, -1.0, 0.4, 0.0, theta_max, eps), (-1.0, 0.4, 0.0))


def test_update_theta_keeps_the_bound(vehicle):
    ctrl = Controller(vehicle, architecture="hierarchical")
    S, P = ctrl.S, ctrl.P
    theta_max = 0.5
    P[L.P_G_D_POS:L.P_G_D_POS + 3] = 50.0
    for _ in range(20000):
        update_theta(S, L.S_TH_D_POS, 3.0, -2.0, 1.0, P, L.P_G_D_POS, theta_max, 1.0, 0.001)
    n = np.linalg.norm(S[L.S_TH_D_POS:L.S_TH_D_POS + 3])
    assert n <= theta_max + 1e-12
    assert n > 0.9 * theta_max  # it did move to the boundary


# ------------------------------------------------------------ Sherman–Morrison
def test_sherman_morrison_matches_numpy_inverse():
    rng = np.random.default_rng(3)
    checked = 0
    while checked < 500:
        d = rng.uniform(0.2, 1.5, 4)
        v = rng.uniform(-0.3, 0.3, 4)
        A = np.diag(d) + np.outer(np.ones(4), v)
        if abs(1.0 + v @ (1.0 / d)) < 0.05:
            continue
        y = rng.normal(size=4)
        out = np.zeros(4)
        sherman_morrison_apply(1.0 / d, v, y, out)
        np.testing.assert_allclose(out, np.linalg.solve(A, y), rtol=1e-10, atol=1e-10)
        checked += 1


def _combined_lambda(V_M, lam_mm_3x4, l_tt):
    """Λ̂ = V_Mr Λ̂_MM V_Mᵀ + V_Tr Λ̂_TT V_Mᵀ (thesis 3.7)."""
    V_Tr = 0.5 * np.ones((4, 1))
    return V_M[:, :3] @ lam_mm_3x4 @ V_M.T + V_Tr @ l_tt.reshape(1, 4) @ V_M.T


def test_structure_27_and_setup(vehicle):
    b = eff.moment_basis(eff.moment_map(vehicle))
    ctrl = Controller(vehicle, _config(parametrisation="symmetric"), "hierarchical")
    rng = np.random.default_rng(4)
    for _ in range(50):
        lam_a = rng.uniform(0.3, 1.1, 4)
        lam_p = rng.uniform(0.3, 1.1, 4)
        L_mm = eff.lambda_mm(b.V_M, lam_a)
        L_tt = 0.5 * lam_p @ b.V_M  # V_Trᵀ diag(λ_p) V_M
        Lh = _combined_lambda(b.V_M, L_mm, L_tt)
        # (27): every column's off-diagonal entries are equal -> Λ̂ = D + 1 vᵀ
        for j in range(4):
            off = [Lh[i, j] for i in range(4) if i != j]
            assert max(off) - min(off) < 1e-12
        v = Lh[(np.arange(4) + 1) % 4, np.arange(4)]
        D = np.diag(Lh) - v
        np.testing.assert_allclose(Lh, np.diag(D) + np.outer(np.ones(4), v), atol=1e-12)
        # the kernel builds the same D and v
        S = ctrl.S
        assert sherman_morrison_setup(S, ctrl.P, lam_a, lam_p) == 1
        np.testing.assert_allclose(1.0 / S[L.S_DINV:L.S_DINV + 4], D, atol=1e-12)
        np.testing.assert_allclose(S[L.S_SMV:L.S_SMV + 4], v, atol=1e-12)
        # and the allocation inverts it: Λ̂ u = B_4⁻¹ ν for an unsaturated request
        u = np.zeros(4)
        mix = np.zeros((4, L.MAX_ROTORS))
        nu = np.array([4.0, 0.02, -0.01, 0.002])  # small enough to stay unsaturated
        allocate(S, ctrl.P, 2, lam_a, *nu, mix, u)
        Binv = eff.allocation_matrix(vehicle)
        np.testing.assert_allclose(Lh @ u, Binv @ nu, atol=1e-9)


def test_sherman_morrison_guard_falls_back_and_counts(vehicle):
    ctrl = Controller(vehicle, architecture="hierarchical")
    S = ctrl.S
    lam_a = np.array([1.0, 1.0, 1.0, 1.0])
    # 1 + vᵀ D⁻¹ 1 = 1 + Σ (λp - λa)/4 = 0 when the thrust channel reads zero: Λ̂ singular
    lam_p = np.zeros(4)
    assert sherman_morrison_setup(S, ctrl.P, lam_a, lam_p) == 0
    assert S[L.S_FALLBACKS] == 1
    assert np.all(np.isfinite(S[L.S_DINV:L.S_DINV + 4]))
    np.testing.assert_array_equal(S[L.S_SMV:L.S_SMV + 4], 0.0)


def test_unified_inverse_drops_lost_rotor(vehicle):
    ctrl = Controller(vehicle, architecture="unified")
    u = np.zeros(4)
    mix = np.zeros((4, L.MAX_ROTORS))
    lam = np.array([1.0, 1.0, 0.01, 1.0])  # below the (19) threshold
    allocate(ctrl.S, ctrl.P, 1, lam, 8.0, 0.0, 0.0, 0.0, mix, u)
    assert u[2] == 0.0


# ------------------------------------------------------------------ predictor
@pytest.mark.parametrize("k_dt", [0.2, 2.0, 5.0])
def test_predictor_error_decays_like_minus_k_e(vehicle, k_dt):
    """True parameters, no adaptation: e(t) = e(0) exp(-K t), also for K dt >= 2."""
    cfg = _config()
    ctrl = Controller(vehicle, cfg, "hierarchical")
    S, P = ctrl.S, ctrl.P
    dt = 0.01
    k = k_dt / dt
    P[L.P_KPRED_ATT:L.P_KPRED_ATT + 3] = k
    P[L.P_KPRED_POS:L.P_KPRED_POS + 3] = k
    for i in (L.P_G_AP_ATT, L.P_G_D_ATT, L.P_G_AP_POS, L.P_G_D_POS):
        P[i:i + 3] = 0.0
    P[L.P_G_L_ATT] = 0.0
    P[L.P_G_L_POS] = 0.0
    hover = vehicle.mass_kg * G / 4
    s = np.full(4, hover)  # zero torque, thrust balances gravity: the true plant stays at rest
    S[L.S_W_PREV:L.S_W_PREV + 3] = 0.0
    S[L.S_W_HAT:L.S_W_HAT + 3] = [0.3, -0.2, 0.1]
    S[L.S_V_PREV:L.S_V_PREV + 3] = 0.0
    S[L.S_V_HAT:L.S_V_HAT + 3] = [0.5, 0.4, -0.3]
    # N = avg((-R e3) sᵀ) at level attitude
    R = L.MAX_ROTORS  # 3×n, row stride MAX_ROTORS
    S[L.S_N_PREV:L.S_N_PREV + 3 * R].reshape(3, R)[:, :4] = np.outer([0.0, 0.0, -1.0], s)
    e_att0 = -S[L.S_W_HAT:L.S_W_HAT + 3].copy()
    e_pos0 = -S[L.S_V_HAT:L.S_V_HAT + 3].copy()
    for n in range(1, 30):
        attitude_predictor(S, P, 2, 0.0, 0.0, 0.0, s, dt, True)
        position_predictor(S, P, False, 0.0, 0.0, 0.0, dt, True)
        np.testing.assert_allclose(S[L.S_E_ATT:L.S_E_ATT + 3], e_att0 * math.exp(-k * n * dt), atol=1e-12)
        np.testing.assert_allclose(S[L.S_E_POS:L.S_E_POS + 3], e_pos0 * math.exp(-k * n * dt), atol=1e-12)



# -------------------------------------------------- compiled vs interpreted
def _drive(ctrl, inner, outer, n=400):
    rng = np.random.default_rng(5)
    ctrl.set_reference([0.3, -0.2, -2.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0], 0.2)
    t = 0.0
    q = np.array([1.0, 0.0, 0.0, 0.0])
    mix = np.zeros((4, L.MAX_ROTORS))
    for k in range(n):
        t += 0.002
        w = rng.normal(scale=0.3, size=3)
        qq = q + rng.normal(scale=0.05, size=4)
        qq /= np.linalg.norm(qq)
        if k % 5 == 0:
            outer(ctrl.S, ctrl.P, t, rng.normal(size=3), rng.normal(size=3), qq, ctrl._ref)
        inner(ctrl.S, ctrl.P, t, qq, w, mix)
    return ctrl.S.copy()


@pytest.mark.parametrize("arch,param", [("baseline", "symmetric"), ("unified", "diagonal"),
                                        ("hierarchical", "diagonal"), ("hierarchical", "full"),
                                        ("hierarchical", "symmetric")])
def test_compiled_and_interpreted_agree(vehicle, arch, param):
    if not hasattr(inner_step, "py_func") or inner_step.py_func is inner_step:
        pytest.skip("running without numba (PMRAC_NO_JIT)")
    cfg = _config(parametrisation=param)
    a = _drive(Controller(vehicle, cfg, arch), inner_step, outer_step)
    b = _drive(Controller(vehicle, cfg, arch), inner_step.py_func, outer_step.py_func)
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)
    assert np.all(np.isfinite(a))


def test_non_finite_input_is_rejected_and_counted(vehicle):
    ctrl = Controller(vehicle, architecture="hierarchical")
    ctrl.set_reference([0, 0, -2])
    ctrl.update_outer(0.0, [0, 0, -2], [0, 0, 0], [1, 0, 0, 0])
    before, _ = ctrl.update_inner(0.0, [1, 0, 0, 0], [0, 0, 0])
    assert not ctrl.update_outer(0.01, [np.nan, 0, -2], [0, 0, 0], [1, 0, 0, 0])
    after, _ = ctrl.update_inner(0.002, [1, 0, 0, 0], [np.inf, 0, 0])
    np.testing.assert_array_equal(before, after)
    assert ctrl.estimates().rejected_inputs == 2


def test_zero_or_garbage_quaternion_is_rejected_and_counted(vehicle):
    ctrl = Controller(vehicle, architecture="hierarchical")
    ctrl.set_reference([0, 0, -2])
    ctrl.update_outer(0.0, [0, 0, -2], [0, 0, 0], [1, 0, 0, 0])
    before, _ = ctrl.update_inner(0.0, [1, 0, 0, 0], [0, 0, 0])
    assert not ctrl.update_outer(0.01, [0, 0, -2], [0, 0, 0], [0, 0, 0, 0])
    zero, _ = ctrl.update_inner(0.002, [0, 0, 0, 0], [0, 0, 0])
    big, _ = ctrl.update_inner(0.004, [2, 0, 0, 0], [0, 0, 0])
    np.testing.assert_array_equal(before, zero)
    np.testing.assert_array_equal(before, big)
    assert ctrl.estimates().rejected_inputs == 3
    # float32 rounding of a unit quaternion (as MAVLink carries it) is an attitude, not garbage
    q32 = np.array([0.70710677, 0.0, 0.0, 0.70710677], dtype=np.float32).astype(float)
    assert ctrl.update_outer(0.02, [0, 0, -2], [0, 0, 0], q32)
    assert ctrl.estimates().rejected_inputs == 3


def test_adaptation_frozen_on_ground_and_disarmed(vehicle):
    ctrl = Controller(vehicle, architecture="hierarchical")
    ctrl.set_reference([0, 0, -2])
    ctrl.set_landed(True)
    t = 0.0
    for k in range(500):
        t += 0.002
        if k % 5 == 0:
            ctrl.update_outer(t, [0, 0, 0], [0, 0, 0], [1, 0, 0, 0])
        ctrl.update_inner(t, [1, 0, 0, 0], [0.0, 0.0, 0.0])
    e = ctrl.estimates()
    np.testing.assert_array_equal(e.lambda_hat, 1.0)
    np.testing.assert_array_equal(e.theta_d_pos_n, 0.0)
    ctrl.set_landed(False)
    ctrl.set_armed(False)
    thrust, cmd = ctrl.update_inner(t + 0.002, [1, 0, 0, 0], [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(thrust, 0.0)
    np.testing.assert_array_equal(ctrl.estimates().theta_d_pos_n, 0.0)


# ------------------------------------------------- optional robust modifications
def test_dead_zone_freezes_small_errors(vehicle):
    from pmrac_mav.config.controller import SubsystemAdaptation

    base = AdaptiveConfig().position
    dz = SubsystemAdaptation(**{**base.__dict__, "dead_zone": 0.5})
    cfg = ControllerConfig(adaptive=AdaptiveConfig(position=dz))
    ctrl = Controller(vehicle, cfg, "hierarchical")
    S, P = ctrl.S, ctrl.P
    S[L.S_TH_D_POS] = 0.3
    S[L.S_V_HAT:L.S_V_HAT + 3] = 0.0
    # |e| well inside the dead zone: nothing learned
    position_predictor(S, P, False, 0.01, 0.0, 0.0, 1e-6, True)
    assert S[L.S_TH_D_POS] == 0.3
    # outside it: learning resumes
    S[L.S_V_HAT:L.S_V_HAT + 3] = 0.0
    position_predictor(S, P, False, 2.0, 0.0, 0.0, 1e-6, True)
    assert S[L.S_TH_D_POS] > 0.3


@pytest.mark.parametrize("mod", ["sigma_mod", "e_mod"])
def test_leakage_pulls_estimates_toward_zero(vehicle, mod):
    ctrl = Controller(vehicle, _config(**{mod: 5.0}), "hierarchical")
    S, P = ctrl.S, ctrl.P
    S[L.S_TH_D_POS:L.S_TH_D_POS + 3] = [1.0, -0.5, 0.2]
    before = np.linalg.norm(S[L.S_TH_D_POS:L.S_TH_D_POS + 3])
    # a zero-mean error that gives no net gradient: the leakage term alone acts
    for k in range(200):
        y = 0.05 if k % 2 == 0 else -0.05
        update_theta(S, L.S_TH_D_POS, y, -y, y, P, L.P_G_D_POS, 8.0, 1.0, 1e-4)
    after = np.linalg.norm(S[L.S_TH_D_POS:L.S_TH_D_POS + 3])
    assert after < before * 0.95
    # off by default: the same sequence leaves the estimate where it was (up to the zero-mean wiggle)
    ctrl2 = Controller(vehicle, _config(), "hierarchical")
    S2 = ctrl2.S
    S2[L.S_TH_D_POS:L.S_TH_D_POS + 3] = [1.0, -0.5, 0.2]
    for k in range(200):
        y = 0.05 if k % 2 == 0 else -0.05
        update_theta(S2, L.S_TH_D_POS, y, -y, y, ctrl2.P, L.P_G_D_POS, 8.0, 1.0, 1e-4)
    assert np.linalg.norm(S2[L.S_TH_D_POS:L.S_TH_D_POS + 3]) == pytest.approx(before, abs=1e-3)
