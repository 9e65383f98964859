"""Known answers for the input map, its SVD basis and the thrust curve (DESIGN §2, §5.3)."""

import numpy as np
import pytest

from pmrac_mav.model import effectiveness as eff



def test_moment_map_matches_hand_written_quad_x(vehicle):
    # DESIGN §2 known answer (PX4 SIH computes its moments the same way)
    expected = np.array([
        [-0.2, 0.2, 0.2, -0.2],
        [0.2, -0.2, 0.2, -0.2],
        [0.02, 0.02, -0.02, -0.02],
    ])
    np.testing.assert_allclose(eff.moment_map(vehicle), expected, atol=1e-15)
    B = eff.input_map(vehicle)
    np.testing.assert_array_equal(B[0:2], 0.0)
    np.testing.assert_array_equal(B[2], 1.0)


def test_allocation_is_inverse_of_b4(vehicle):
    Binv = eff.allocation_matrix(vehicle)
    B4 = np.vstack([np.ones(4), eff.moment_map(vehicle)])
    np.testing.assert_allclose(B4 @ Binv, np.eye(4), atol=1e-12)
    # hand-written inverse of the SIH quad-X: thrust share 1/4, roll 1/(4*0.2), yaw 1/(4*0.02)
    expected = np.array([
        [0.25, -1.25, 1.25, 12.5],
        [0.25, 1.25, -1.25, 12.5],
        [0.25, 1.25, 1.25, -12.5],
        [0.25, -1.25, -1.25, -12.5],
    ])
    np.testing.assert_allclose(Binv, expected, atol=1e-12)
    # equals pinv(B_a) applied to [0, 0, T_c, tau]
    nu = np.array([0.0, 0.0, 9.8, 0.01, -0.02, 0.003])
    np.testing.assert_allclose(np.linalg.pinv(eff.input_map(vehicle)) @ nu, Binv @ nu[2:], atol=1e-12)


def test_all_zero_command_gives_zero_wrench(vehicle):
    np.testing.assert_array_equal(eff.input_map(vehicle) @ np.zeros(4), np.zeros(6))


def test_svd_basis_is_deterministic_and_exact(vehicle):
    W = eff.moment_map(vehicle)
    b = eff.moment_basis(W)
    assert b.symmetric
    np.testing.assert_allclose(b.U_Mr @ np.diag(b.D_M) @ b.V_Mr.T, W, atol=1e-14)
    np.testing.assert_allclose(b.V_M.T @ b.V_M, np.eye(4), atol=1e-14)
    np.testing.assert_allclose(b.null, 0.5 * np.ones(4), atol=1e-14)
    np.testing.assert_allclose(W @ b.null, 0.0, atol=1e-14)
    # equal roll/pitch singular values; the basis is the roll/pitch/yaw patterns, not a rotation of them
    assert b.D_M[0] == pytest.approx(b.D_M[1])
    np.testing.assert_allclose(np.abs(b.V_M), 0.5, atol=1e-14)
    b2 = eff.moment_basis(W.copy())
    np.testing.assert_array_equal(b.V_M, b2.V_M)


def test_structure_21_holds_for_every_diagonal_lambda(vehicle):
    b = eff.moment_basis(eff.moment_map(vehicle))
    rng = np.random.default_rng(1)
    for _ in range(50):
        lam = rng.uniform(0.0, 1.2, 4)
        L_mm = eff.lambda_mm(b.V_M, lam)
        lm = b.B_Lambda @ lam
        np.testing.assert_allclose(L_mm, eff.structure_21(lm), atol=1e-14)
        # the explicit pattern of (21)
        a, bb, c, d = L_mm[0]
        np.testing.assert_allclose(L_mm[1], [bb, a, d, c], atol=1e-14)
        np.testing.assert_allclose(L_mm[2], [c, d, a, bb], atol=1e-14)
    # B_Λ is a scaled Hadamard matrix: B_Λ B_Λᵀ = I/4, entries ±1/4
    np.testing.assert_allclose(b.B_Lambda @ b.B_Lambda.T, 0.25 * np.eye(4), atol=1e-14)
    np.testing.assert_allclose(np.abs(b.B_Lambda), 0.25, atol=1e-14)


def test_non_symmetric_geometry_is_detected():
    W = np.array([[-0.2, 0.25, 0.2, -0.25], [0.2, -0.2, 0.15, -0.15], [0.02, 0.02, -0.02, -0.02]])
    b = eff.moment_basis(W)
    assert not b.symmetric and b.B_Lambda is None
    np.testing.assert_allclose(b.U_Mr @ np.diag(b.D_M) @ b.V_Mr.T, W, atol=1e-12)


def test_entry_bounds_contain_every_admissible_lambda(vehicle):
    b = eff.moment_basis(eff.moment_map(vehicle))
    lo, hi = eff.entry_bounds(b.V_M, 0.05, 1.2)
    rng = np.random.default_rng(2)
    for _ in range(200):
        L_mm = eff.lambda_mm(b.V_M, rng.uniform(0.05, 1.2, 4))
        assert np.all(L_mm >= lo - 1e-12) and np.all(L_mm <= hi + 1e-12)
    # and the bounds are attained at corners
    np.testing.assert_allclose(eff.lambda_mm(b.V_M, np.full(4, 1.2))[0, 0], hi[0, 0])


def test_full_to_diagonal_recovers_lambda(vehicle):
    b = eff.moment_basis(eff.moment_map(vehicle))
    F = eff.full_to_diagonal(b.V_M)
    lam = np.array([0.9, 1.0, 0.8, 0.7])
    np.testing.assert_allclose(F @ eff.lambda_mm(b.V_M, lam).ravel(), lam, atol=1e-12)


@pytest.mark.parametrize("factor", [0.0, 0.3, 1.0])
def test_thrust_curve_inversion(factor):
    T = np.linspace(0.0, 5.0, 11)
    c = eff.thrust_to_command(T, 5.0, factor)
    np.testing.assert_allclose(eff.command_to_thrust(c, 5.0, factor), T, atol=1e-12)
    assert np.all((c >= 0) & (c <= 1))
    from pmrac_mav.core.allocation import thrust_to_command as kernel_t2c

    for Ti, ci in zip(T, c):
        assert kernel_t2c(Ti, 5.0, factor) == pytest.approx(ci, abs=1e-12)
