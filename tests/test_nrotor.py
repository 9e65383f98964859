"""n-rotor vehicles (4, 6, 8 coplanar rotors): the vehicle model and its validation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pmrac_mav.config.schema import ConfigError
from pmrac_mav.config.vehicle import RotorConfig, load_vehicle


@pytest.mark.parametrize("name, n", [("px4_sih_quadx", 4), ("hexa_x", 6), ("octo_x", 8)])
def test_bundled_vehicles_load(name, n):
    v = load_vehicle(name)
    assert v.n_rotors == n
    assert v.spins.sum() == 0
    # all rotors on one circle (the PX4 X geometries are regular)
    r = np.hypot(v.rotor_xy_m[:, 0], v.rotor_xy_m[:, 1])
    assert np.allclose(r, r[0], rtol=0.01)


def _with_rotors(rotors):
    return dataclasses.replace(load_vehicle("hexa_x"), rotors=tuple(rotors))


def test_rejects_unsupported_counts_and_bad_geometry():
    v = load_vehicle("hexa_x")
    with pytest.raises(ConfigError, match="5 rotors: supported are 4, 6, 8"):
        _with_rotors(v.rotors[:5]).validate()
    bad = list(v.rotors)
    bad[1] = dataclasses.replace(bad[1], z_m=0.1)
    with pytest.raises(ConfigError, match="not coplanar"):
        _with_rotors(bad).validate()
    bad = list(v.rotors)
    bad[1] = dataclasses.replace(bad[0], spin=-bad[0].spin)
    with pytest.raises(ConfigError, match="same position"):
        _with_rotors(bad).validate()
    bad = list(v.rotors)
    bad[1] = dataclasses.replace(bad[1], spin=-bad[1].spin)
    with pytest.raises(ConfigError, match="as many of each"):
        _with_rotors(bad).validate()
    # six rotors on one line: no pitch moment
    line = [RotorConfig(x_m=0.0, y_m=0.1 * (i - 2.5), spin=(-1) ** i) for i in range(6)]
    with pytest.raises(ConfigError, match="rank < 4"):
        _with_rotors(line).validate()


# ------------------------------------------------------------------ input map and allocation
from pmrac_mav.controller import Controller, ControllerError  # noqa: E402
from pmrac_mav.core import layout as L  # noqa: E402
from pmrac_mav.core.allocation import allocate, generalised_inverse  # noqa: E402
from pmrac_mav.model import effectiveness as eff  # noqa: E402

K = 0.02  # kappa of the bundled hexa/octo (m)
# hand-written from the PX4 airframes (6001_hexa_x, 8001_octo_x) scaled by 0.5:
# column i = [0, 0, 1, -y_i, x_i, spin_i * kappa]
HEXA_BA = np.array([
    [0, 0, 0, 0, 0, 0],
    [0, 0, 0, 0, 0, 0],
    [1, 1, 1, 1, 1, 1],
    [-0.25, 0.25, 0.125, -0.125, -0.125, 0.125],
    [0.0, 0.0, 0.215, -0.215, 0.215, -0.215],
    [-K, K, -K, K, K, -K],
])
OCTO_BA = np.array([
    [0, 0, 0, 0, 0, 0, 0, 0],
    [0, 0, 0, 0, 0, 0, 0, 0],
    [1, 1, 1, 1, 1, 1, 1, 1],
    [-0.095, 0.095, -0.23, -0.095, 0.095, 0.23, 0.23, -0.23],
    [0.23, -0.23, 0.095, -0.23, 0.23, -0.095, 0.095, -0.095],
    [-K, -K, K, K, K, K, -K, -K],
])


@pytest.mark.parametrize("name, expected", [("hexa_x", HEXA_BA), ("octo_x", OCTO_BA)])
def test_input_map_known_answer(name, expected):
    np.testing.assert_allclose(eff.input_map(load_vehicle(name)), expected, atol=1e-12)


def _B4(v):
    return np.vstack([np.ones(v.n_rotors), eff.moment_map(v)])


@pytest.mark.parametrize("name", ["hexa_x", "octo_x"])
def test_static_mixer_is_the_pseudo_inverse(name):
    v = load_vehicle(name)
    B4 = _B4(v)
    M = eff.allocation_matrix(v)
    np.testing.assert_allclose(M, np.linalg.pinv(B4), atol=1e-12)
    np.testing.assert_allclose(B4 @ M, np.eye(4), atol=1e-12)
    # pinv(B_a) applied to [0, 0, T, l, m, n] is the same thing
    nu = np.array([9.0, 0.1, -0.2, 0.03])
    np.testing.assert_allclose(np.linalg.pinv(eff.input_map(v)) @ np.r_[0.0, 0.0, nu], M @ nu, atol=1e-12)


@pytest.mark.parametrize("name", ["px4_sih_quadx", "hexa_x", "octo_x"])
def test_generalised_inverse_matches_numpy_pinv(name):
    v = load_vehicle(name)
    ctrl = Controller(v, architecture="unified")
    n, R = v.n_rotors, L.MAX_ROTORS
    B4 = _B4(v)
    rng = np.random.default_rng(3)
    for trial in range(6):
        w = rng.uniform(0.3, 1.2, n)
        if trial % 2 and n > 4:
            w[trial % n] = 0.0            # a removed rotor
        mix = np.zeros((4, R))
        scratch = np.zeros(32)
        assert generalised_inverse(ctrl.P, np.r_[w, np.zeros(R - n)], mix, scratch[:16], scratch[16:]) == 1
        np.testing.assert_allclose(mix[:, :n].T, np.linalg.pinv(B4 @ np.diag(w)), rtol=1e-9, atol=1e-12)
        if n == 4:   # square: the pseudo-inverse is Λ̂⁻¹ B_4⁻¹ (19)-(20)
            np.testing.assert_allclose(mix[:, :n].T, np.diag(1 / w) @ np.linalg.inv(B4), rtol=1e-9)
    # too few rotors left for four virtual controls: refused
    w = np.zeros(R)
    w[:3] = 1.0
    assert generalised_inverse(ctrl.P, w, np.zeros((4, R)), np.zeros(16), np.zeros(16)) == 0


def test_allocate_n_rotors_exact_when_feasible_and_bounded_when_not():
    v = load_vehicle("hexa_x")
    ctrl = Controller(v, architecture="unified")
    n, R = 6, L.MAX_ROTORS
    B4 = _B4(v)
    lam = np.r_[np.array([1.0, 0.8, 1.0, 0.9, 1.0, 0.7]), np.zeros(R - n)]
    u = np.zeros(R)
    nu = (12.0, 0.05, -0.04, 0.01)
    assert allocate(ctrl.S, ctrl.P, 3, lam, *nu, np.zeros((4, R)), u) == 0
    np.testing.assert_allclose(B4 @ (lam[:n] * u[:n]), nu, atol=1e-9)
    assert np.all(u[n:] == 0.0)
    # PX4 sequential desaturation for n rotors: an infeasible roll at high thrust stays in [0, T_max]
    u[:] = 0.0
    sat = allocate(ctrl.S, ctrl.P, 0, lam, 27.0, 2.0, 0.0, 0.3, np.zeros((4, R)), u)
    assert sat == 1 and np.all(u[:n] >= 0.0) and np.all(u[:n] <= v.thrust_max_n)
    assert (B4 @ u[:n])[1] > 0.3          # roll keeps its sign and most of its priority


# ------------------------------------------------------------------ SVD reduction (4)-(5), (8)
@pytest.mark.parametrize("name", ["hexa_x", "octo_x"])
def test_svd_reduction_structure_overactuated(name):
    v = load_vehicle(name)
    n = v.n_rotors
    W = eff.moment_map(v)
    b = eff.moment_basis(W)
    V, U, D = b.V_M, b.U_Mr, b.D_M
    assert V.shape == (n, n) and U.shape == (3, 3) and D.shape == (3,)
    np.testing.assert_allclose(V.T @ V, np.eye(n), atol=1e-12)          # orthogonal
    np.testing.assert_allclose(U.T @ U, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(U @ np.diag(D) @ b.V_Mr.T, W, atol=1e-12)  # (4)
    np.testing.assert_allclose(W @ b.null_space, 0.0, atol=1e-12)        # n-3 null columns
    np.testing.assert_allclose(b.null, np.ones(n) / np.sqrt(n), atol=1e-12)  # first: the collective
    assert not b.symmetric and b.B_Lambda is None
    rng = np.random.default_rng(5)
    lo_b, hi_b = eff.entry_bounds(V, 0.05, 1.2)
    F = eff.full_to_diagonal(V)
    assert F.shape == (n, 3 * n)
    for _ in range(5):
        lam = rng.uniform(0.05, 1.2, n)
        s = rng.uniform(0.0, 5.0, n)
        lmm = eff.lambda_mm(V, lam)                                          # Λ_MM = V_Mrᵀ Λ V_M, 3×n
        assert lmm.shape == (3, n)
        # (5): W_M Λ s = U_Mr D_M Λ_MM V_Mᵀ s — the reduced parametrisation is exact
        np.testing.assert_allclose(W @ (lam * s), U @ (D * (lmm @ (V.T @ s))), atol=1e-12)
        assert np.all(lmm >= lo_b - 1e-12) and np.all(lmm <= hi_b + 1e-12)
        np.testing.assert_allclose(F @ lmm.ravel(), lam, atol=1e-10)      # diagonal recovered exactly


# ------------------------------------------------------------------ plant and closed loop
def test_plant_n_rotors_hover_equilibrium_and_rotor_torque():
    from sitl.dynamics import W_K1, X_MOTOR, make_state, new_work, plant_params, rk4_step

    for name in ("hexa_x", "octo_x"):
        v = load_vehicle(name)
        n = v.n_rotors
        prm = plant_params(v, ground_z_m=100.0)
        hover = v.mass_kg * 9.80665 / n
        x = make_state((0, 0, -2), motor_thrust_n=np.full(n, hover))
        work = new_work()
        rk4_step(x, np.full(n, hover), np.ones(n), np.zeros(3), np.zeros(3), np.zeros(3), prm, 0.001, work)
        np.testing.assert_allclose(x[3:6], 0.0, atol=1e-12)
        np.testing.assert_allclose(x[10:13], 0.0, atol=1e-12)
        # rotor 1 off: the angular acceleration is J⁻¹ times minus rotor 1's moment column
        lam = np.ones(n)
        lam[0] = 0.0
        x = make_state((0, 0, -2), motor_thrust_n=np.full(n, hover))
        rk4_step(x, np.full(n, hover), lam, np.zeros(3), np.zeros(3), np.zeros(3), prm, 1e-6, work)
        expect = np.linalg.solve(v.inertia, -eff.moment_map(v)[:, 0] * hover)
        np.testing.assert_allclose(work[W_K1 + 10:W_K1 + 13], expect, rtol=1e-9)
        assert np.all(x[X_MOTOR + n:X_MOTOR + L.MAX_ROTORS] == 0.0)


def test_controller_refuses_hierarchical_on_hexa_and_releases_only_when_overactuated():
    with pytest.raises(ControllerError, match="quad-X"):
        Controller(load_vehicle("hexa_x"), architecture="hierarchical")
    assert Controller(load_vehicle("px4_sih_quadx"), architecture="unified").P[L.P_RELEASE_S] == 0.0
    assert Controller(load_vehicle("hexa_x"), architecture="unified").P[L.P_RELEASE_S] > 0.0


def _fly(scenario, arch, duration=None):
    from pmrac_mav.config.scenario import load_scenario
    from pmrac_mav.sim.runner import result_json, simulate

    r = simulate(load_scenario(scenario), arch, duration_s=duration)
    return r, result_json(r)


def _lam_after(log, motor, t0):
    t = log.t
    lh = log.col(f"lambda_hat_{motor}")
    below = np.where((t >= t0) & (lh <= 0.1))[0]
    return (t[below[0]] - t0) if len(below) else None, lh


@pytest.mark.parametrize("scenario, motor, t_ev", [
    ("configs/scenarios/edge/hexa_r1_off_hover.toml", 1, 4.0),
    ("configs/scenarios/edge/octo_r1_off_hover.toml", 1, 4.0),
])
def test_rotor_loss_flown_by_adaptation_without_detector(scenario, motor, t_ev):
    """Item 4 (short CI version): a rotor off for good at t = 4 s, 2.5 s after it."""
    r_ad, j_ad = _fly(scenario, "unified", duration=6.5)
    r_bl, j_bl = _fly(scenario, "baseline", duration=6.5)
    assert not j_ad["crashed"]
    assert j_ad["post_event_peak_m"] <= 0.5
    assert j_ad["post_event_peak_m"] < 0.5 * j_bl["post_event_peak_m"]
    n = len(r_ad.log.rotors)
    assert n == r_ad.scenario.vehicle.n_rotors and f"thrust_cmd_{n}" in r_ad.log.columns
    assert len(j_ad["lambda_hat_final"]) == n
    t_low, lh = _lam_after(r_ad.log, motor, t_ev)
    assert t_low is not None and t_low <= 1.0                   # λ̂ of the lost rotor ≤ 0.1 within 1 s
    assert lh[r_ad.log.t >= t_ev + 1.0].max() <= 0.1           # and it stays there
    others = [float(r_ad.log.col(f"lambda_hat_{i}")[-1]) for i in r_ad.log.rotors if i != str(motor)]
    assert np.all(np.abs(np.array(others) - 1.0) <= 0.1)        # the loss is not spread over the others
    # released, the lost rotor is still commanded (the probe), so it would show if it came back
    assert r_ad.log.col(f"thrust_cmd_{motor}")[-1] > 0.0


def test_short_outage_on_hexa_recovers():
    """A rotor off for 0.3 s comes back: λ̂ within 0.05 of the truth within 2 s."""
    r, j = _fly("configs/scenarios/edge/hexa_outage_r2_0p3s.toml", "unified", duration=7.0)
    assert not j["crashed"]
    t = r.log.t
    lh = r.log.col("lambda_hat_2")
    assert lh[(t >= 4.0) & (t <= 4.3)].min() < 0.5              # it was seen
    late = t >= 4.3 + 2.0
    assert np.all(np.abs(lh[late] - 1.0) <= 0.05)


def test_redistributed_pseudo_inverse_fixes_a_rotor_at_zero():
    """Hexa with rotor 1 released: a roll demand that drives rotor 2 below 0 is re-solved over the others."""
    v = load_vehicle("hexa_x")
    ctrl = Controller(v, architecture="unified")
    R = L.MAX_ROTORS
    B4 = _B4(v)
    lam = np.r_[np.array([0.0, 1.0, 1.0, 1.0, 1.0, 1.0]), np.zeros(R - 6)]
    ctrl.S[L.S_PROBE] = 2.0                       # rotor 1 released, probe 2 N
    u = np.zeros(R)
    nu = np.array([11.8, -0.05, 0.0, 0.0])       # negative roll: needs rotor 1 (lost) or rotor 2 < 0
    allocate(ctrl.S, ctrl.P, 3, lam, *nu, np.zeros((4, R)), u)
    assert u[0] == 2.0 and u[1] == 0.0 and np.all(u[2:6] > 0.0)
    got = B4[:3] @ (lam[:6] * u[:6])              # thrust, roll and pitch delivered; yaw is what is left
    np.testing.assert_allclose(got, nu[:3], atol=1e-9)


def test_quad_only_faces_refuse_more_rotors_in_one_line():
    """The MAVLink/DDS companion and SITL drive four PX4 quad-X outputs: a hexa is refused, not truncated."""
    from pmrac_mav.runtime.companion import CompanionCore
    from sitl.core import VehicleCore
    from sitl.plant import Plant

    v = load_vehicle("hexa_x")
    with pytest.raises(ValueError, match="drives 4 motors"):
        CompanionCore(Controller(v, architecture="unified"))
    with pytest.raises(ValueError, match="quadrotors"):
        VehicleCore(Plant(v))
