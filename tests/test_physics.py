"""Plant physics (sitl.dynamics, sitl.plant) against closed-form answers (DESIGN §2–3)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pmrac_mav.core.layout import MAX_ROTORS
from sitl.dynamics import (
    CRASH_REASONS, G, PL_DFV, PL_DTW, PL_GROUND_Z, PL_J, PL_JINV, PL_MASS, PL_TAU_M, PL_TMAX, PL_WM,
    PARAM_SIZE, STATE_SIZE, W_IMPACT, X_MOTOR, X_OMEGA, X_POS, X_Q, X_VEL, crash_check, make_state,
    moment_map, new_work, plant_params, rk4_step, rotation_ned_frd, specific_force_frd,
)
from sitl.plant import Plant
from conftest import quat_mul

Z3 = np.zeros(3)


def hover_thrust(v):
    return v.mass_kg * G / 4.0


def airborne_hover(v, rate_hz=500.0, z=-10.0, **kw):
    p = Plant(v, physics_rate_hz=rate_hz, seed=1, **kw)
    h = hover_thrust(p.vehicle)
    p.reset((0.0, 0.0, z), motor_thrust_n=[h] * 4)
    return p, h


# --- parameters -------------------------------------------------------------------
def test_moment_map_known_answer(vehicle):
    """DESIGN §2's hand-written W_M for the PX4 SIH quad-X."""
    expected = np.array([[-0.2, 0.2, 0.2, -0.2],
                         [0.2, -0.2, 0.2, -0.2],
                         [0.02, 0.02, -0.02, -0.02]])
    np.testing.assert_allclose(moment_map(vehicle), expected, atol=1e-15)
    prm = plant_params(vehicle, ground_z_m=-3.0)
    assert prm.shape == (PARAM_SIZE,) and prm.dtype == np.float64
    R = MAX_ROTORS  # W_M is stored 3×n with row stride MAX_ROTORS
    np.testing.assert_allclose(prm[PL_WM:PL_WM + 3 * R].reshape(3, R)[:, :4], expected, atol=1e-15)
    assert np.all(prm[PL_WM:PL_WM + 3 * R].reshape(3, R)[:, 4:] == 0.0)
    assert prm[PL_MASS] == 1.0 and prm[PL_TMAX] == 5.0 and prm[PL_TAU_M] == 0.05
    assert prm[PL_GROUND_Z] == -3.0
    J = prm[PL_J:PL_J + 9].reshape(3, 3)
    np.testing.assert_allclose(J @ prm[PL_JINV:PL_JINV + 9].reshape(3, 3), np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.diag(prm[PL_DFV:PL_DFV + 9].reshape(3, 3)), [1, 1, 1])
    np.testing.assert_allclose(np.diag(prm[PL_DTW:PL_DTW + 9].reshape(3, 3)), [0.025] * 3)


def test_rotation_convention():
    """R(q) maps FRD to NED: a 90° yaw turns body-forward into east."""
    q = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
    np.testing.assert_allclose(rotation_ned_frd(q) @ [1, 0, 0], [0, 1, 0], atol=1e-15)


# --- translational dynamics ------------------------------------------------------------
def test_free_fall_without_drag(vehicle):
    v = vehicle.with_changes(drag_lin_n_s_m=(0.0, 0.0, 0.0))
    p = Plant(v, physics_rate_hz=500.0, sensors=None, initial_pos_ned=(0, 0, -100.0))
    p.step([0, 0, 0, 0], 1000)  # 2 s
    t = p.t_s
    assert t == pytest.approx(2.0)
    x = p.truth()
    assert x.pos_ned_m[2] == pytest.approx(-100.0 + 0.5 * G * t * t, abs=1e-9)
    assert x.vel_ned_m_s[2] == pytest.approx(G * t, abs=1e-9)
    np.testing.assert_allclose(x.pos_ned_m[:2], 0.0, atol=1e-12)
    np.testing.assert_allclose(x.accel_frd_m_s2, 0.0, atol=1e-12)  # free fall reads zero
    assert not p.on_ground


def test_free_fall_with_drag_reaches_terminal_velocity(vehicle):
    p = Plant(vehicle, physics_rate_hz=500.0, initial_pos_ned=(0, 0, -500.0))
    m, d = vehicle.mass_kg, vehicle.drag_lin_n_s_m[2]
    vt, tc = m * G / d, m / d
    p.step([0, 0, 0, 0], 500)  # 1 s
    t = p.t_s
    assert p.x[X_VEL + 2] == pytest.approx(vt * (1 - math.exp(-t / tc)), abs=1e-9)
    assert p.x[X_POS + 2] == pytest.approx(-500 + vt * (t - tc * (1 - math.exp(-t / tc))), abs=1e-8)
    p.step([0, 0, 0, 0], 4500)  # 10 s in total
    assert p.x[X_VEL + 2] == pytest.approx(vt, rel=1e-4)


def test_hover_equilibrium_stays_put(vehicle):
    p, h = airborne_hover(vehicle)
    p.step([h] * 4, 1000)  # 2 s
    x = p.truth()
    np.testing.assert_allclose(x.pos_ned_m, [0, 0, -10], atol=1e-9)
    np.testing.assert_allclose(x.vel_ned_m_s, 0.0, atol=1e-9)
    np.testing.assert_allclose(x.q_wxyz, [1, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(x.omega_frd_rad_s, 0.0, atol=1e-12)
    np.testing.assert_allclose(x.accel_frd_m_s2, [0, 0, -G], atol=1e-9)
    np.testing.assert_allclose(p.motor_thrust_n, h, rtol=1e-12)


def test_steady_wind_drifts_level_vehicle_downwind(vehicle):
    """An east wind pushes the hovering vehicle east with force D_fv w (DESIGN §3)."""
    p, h = airborne_hover(vehicle)
    wind = np.array([0.0, 3.0, 0.0])
    p.set_wind(mean_ned_m_s=wind)
    p.step([h] * 4, 1)
    m = vehicle.mass_kg
    force0 = vehicle.drag_lin @ wind
    # specific force after one step, ≈ D w / m (the vehicle has barely started to move)
    np.testing.assert_allclose(p.truth().accel_frd_m_s2[:2], force0[:2] / m, rtol=5e-3)
    p.step([h] * 4, 499)  # 1 s in total
    t, tc = p.t_s, m / vehicle.drag_lin_n_s_m[1]
    x = p.truth()
    assert x.vel_ned_m_s[1] == pytest.approx(3.0 * (1 - math.exp(-t / tc)), abs=1e-8)
    assert x.pos_ned_m[1] == pytest.approx(3.0 * (t - tc * (1 - math.exp(-t / tc))), abs=1e-8)
    np.testing.assert_allclose(x.vel_ned_m_s[[0, 2]], 0.0, atol=1e-12)
    np.testing.assert_allclose(x.q_wxyz, [1, 0, 0, 0], atol=1e-12)  # drag acts at the CoM


def test_external_force_and_mass_change(vehicle):
    p, h = airborne_hover(vehicle)
    p.set_mass(1.5)
    p.step([h] * 4, 50)  # 0.1 s
    a = G - 4 * h / 1.5  # = g/3 down, drag slows it a little
    assert 0.95 * a * p.t_s < p.x[X_VEL + 2] < a * p.t_s
    p.set_mass(1.0)
    p.reset((0, 0, -10), motor_thrust_n=[h] * 4)
    p.set_disturbance(force_ned_n=(0.5, 0, 0))
    p.step([h] * 4, 1)
    assert p.x[X_VEL] == pytest.approx(0.5 * p.dt_s, rel=1e-3)
    with pytest.raises(ValueError, match="mass"):
        p.set_mass(-1.0)


# --- rotational dynamics --------------------------------------------------------------
def test_known_torque_gives_j_inverse_tau(vehicle):
    v = vehicle.with_changes(inertia_products_kg_m2=(0.001, 0.002, -0.0015))
    prm = plant_params(v)
    x = make_state(pos_ned_m=(0, 0, -10))
    tau = np.array([0.01, -0.02, 0.005])
    dt = 1e-4
    rk4_step(x, np.zeros(4), np.ones(4), Z3, Z3, tau, prm, dt, new_work())
    expected = np.linalg.solve(v.inertia, tau)
    np.testing.assert_allclose(x[X_OMEGA:X_OMEGA + 3] / dt, expected, rtol=1e-3)


def test_constant_rate_rotation_is_exact(vehicle):
    """Isotropic inertia, no damping: w stays constant and q = q0 ⊗ exp(w t)."""
    v = vehicle.with_changes(inertia_kg_m2=(0.03, 0.03, 0.03), drag_rot_n_m_s_rad=(0.0, 0.0, 0.0))
    prm = plant_params(v)
    w = np.array([0.7, -1.1, 2.3])
    q0 = np.array([0.9, 0.1, -0.3, 0.2])
    q0 /= np.linalg.norm(q0)
    x = make_state((0, 0, -10), q_wxyz=q0, omega_frd_rad_s=w)
    work = new_work()
    dt, n = 2e-3, 500
    for _ in range(n):
        rk4_step(x, np.zeros(4), np.ones(4), Z3, Z3, Z3, prm, dt, work)
    t = dt * n
    ang = np.linalg.norm(w) * t
    dq = np.concatenate([[math.cos(ang / 2)], math.sin(ang / 2) * w / np.linalg.norm(w)])
    np.testing.assert_allclose(x[X_Q:X_Q + 4], quat_mul(q0, dq), atol=1e-9)
    np.testing.assert_allclose(x[X_OMEGA:X_OMEGA + 3], w, atol=1e-12)


def test_quaternion_stays_unit_with_random_rates(vehicle):
    rng = np.random.default_rng(7)
    prm = plant_params(vehicle)
    x = make_state((0, 0, -1e6), omega_frd_rad_s=(3.0, -2.0, 5.0))
    work = new_work()
    worst = 0.0
    for _ in range(3000):
        tau = rng.normal(0.0, 0.3, 3)
        rk4_step(x, rng.uniform(0, 5, 4), np.ones(4), Z3, Z3, tau, prm, 1e-3, work)
        worst = max(worst, abs(np.linalg.norm(x[X_Q:X_Q + 4]) - 1.0))
    assert worst < 1e-14
    assert np.all(np.isfinite(x))


# ↓ expected signs of (p_dot, q_dot, r_dot) when rotor i (0-based) stops at hover:
#   the lost moment is -W_M[:, i] T (rotor 1 front-right CCW, 2 rear-left CCW,
#   3 front-left CW, 4 rear-right CW; a CCW rotor yaws the body CW = +yaw in FRD).
@pytest.mark.parametrize("rotor, signs", [
    (0, (+1, -1, -1)),   # front-right lost: roll right, nose down, CCW reaction lost -> yaw left
    (1, (-1, +1, -1)),   # rear-left lost: roll left, nose up, yaw left
    (2, (-1, -1, +1)),   # front-left (CW) lost: roll left, nose down, yaw right
    (3, (+1, +1, +1)),   # rear-right (CW) lost: roll right, nose up, yaw right
])
def test_dead_rotor_rotates_body_the_right_way(vehicle, rotor, signs):
    p, h = airborne_hover(vehicle, rate_hz=1000.0)
    p.set_efficiency(rotor, 0.0)
    p.step([h] * 4, 20)
    rates = p.truth().omega_frd_rad_s
    assert tuple(np.sign(rates).astype(int)) == signs
    # yaw acceleration at the first instant: (kappa T) / Izz, the reaction torque of the lost rotor
    r_dot = -vehicle.spins[rotor] * vehicle.kappa_m * h / vehicle.inertia[2, 2]
    assert rates[2] / p.t_s == pytest.approx(r_dot, rel=0.05)
    np.testing.assert_allclose(p.applied_thrust_n[rotor], 0.0)


# --- motors ---------------------------------------------------------------------------
def test_motor_lag_reaches_63_percent_at_tau(vehicle):
    prm = plant_params(vehicle)
    x = make_state((0, 0, -10))
    work = new_work()
    dt = 1e-3
    tau = vehicle.motor_tau_s
    cmd = np.full(4, 4.0)
    for _ in range(round(tau / dt)):
        rk4_step(x, cmd, np.ones(4), Z3, Z3, Z3, prm, dt, work)
    np.testing.assert_allclose(x[X_MOTOR:X_MOTOR + 4], 4.0 * (1 - math.exp(-1.0)), rtol=1e-12)


def test_zero_motor_time_constant_is_instantaneous(vehicle):
    prm = plant_params(vehicle.with_changes(motor_tau_s=0.0))
    x = make_state((0, 0, -10))
    rk4_step(x, np.array([1.0, 2.0, 3.0, 4.0]), np.ones(4), Z3, Z3, Z3, prm, 1e-3, new_work())
    np.testing.assert_allclose(x[X_MOTOR:X_MOTOR + 4], [1, 2, 3, 4])


def test_thrust_clipped_to_range(vehicle):
    prm = plant_params(vehicle.with_changes(motor_tau_s=0.0))
    x = make_state((0, 0, -10))
    rk4_step(x, np.array([10.0, -3.0, np.nan, np.inf]), np.ones(4), Z3, Z3, Z3, prm, 1e-3, new_work())
    np.testing.assert_array_equal(x[X_MOTOR:X_MOTOR + 4], [5.0, 0.0, 0.0, 5.0])
    # at the Plant edge non-finite commands mean "motor stopped" and are counted
    p = Plant(vehicle, physics_rate_hz=500.0)
    p.step([10.0, -3.0, np.nan, np.inf], 500)
    np.testing.assert_allclose(p.motor_thrust_n, [5.0, 0.0, 0.0, 0.0], atol=1e-6)
    assert p.nonfinite_cmd_count == 2
    with pytest.raises(ValueError, match="4 values"):
        p.step([1.0, 2.0, 3.0])


def test_efficiency_validation_and_ramp(vehicle):
    p = Plant(vehicle, physics_rate_hz=500.0)
    for bad in (1.5, -0.1, float("nan")):
        with pytest.raises(ValueError, match=r"efficiency must be in \[0, 1\]"):
            p.set_efficiency(0, bad)
    with pytest.raises(ValueError, match="rotor index"):
        p.set_efficiency(4, 0.5)
    p.set_efficiency(2, 0.8)
    assert p.efficiency[2] == 0.8
    with pytest.raises(ValueError):
        p.efficiency[0] = 3.0  # read-only view
    p.ramp_efficiency(0, 0.5, 1.0)
    p.step([0] * 4, 250)
    assert p.efficiency[0] == pytest.approx(0.75, abs=1e-9)
    p.step([0] * 4, 300)
    assert p.efficiency[0] == 0.5
    np.testing.assert_allclose(p.efficiency, [0.5, 1.0, 0.8, 1.0])


# --- ground -----------------------------------------------------------------------------
def test_rests_on_ground_at_zero_thrust(vehicle):
    p = Plant(vehicle, physics_rate_hz=500.0)
    p.set_wind(mean_ned_m_s=(2.0, 0.0, 0.0))  # wind does not make it slide
    p.step([0, 0, 0, 0], 500)
    x = p.truth()
    assert p.on_ground and p.resting
    np.testing.assert_array_equal(x.pos_ned_m, [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(x.vel_ned_m_s, [0.0, 0.0, 0.0])
    np.testing.assert_allclose(x.accel_frd_m_s2, [0, 0, -G], atol=1e-12)
    assert p.check_crash() is None


def test_ground_on_elevated_plane(vehicle):
    p = Plant(vehicle, physics_rate_hz=500.0, ground_z_m=-5.0, initial_pos_ned=(1.0, 2.0, 0.0))
    assert p.x[X_POS + 2] == -5.0  # start clamped onto the ground
    p.step([1.0] * 4, 200)
    assert p.on_ground and p.x[X_POS + 2] == -5.0


def test_drop_does_not_tunnel_and_hard_landing_is_a_crash(vehicle):
    p = Plant(vehicle, physics_rate_hz=500.0, initial_pos_ned=(0, 0, -2.0))
    deepest = -np.inf
    for _ in range(500):
        p.step([0, 0, 0, 0])
        deepest = max(deepest, p.x[X_POS + 2])
    assert deepest <= 0.0
    assert p.on_ground and p.x[X_POS + 2] == 0.0 and p.x[X_VEL + 2] == 0.0
    assert p.check_crash() == CRASH_REASONS[1]
    assert p.crashed and p.crash_reason == "hit the ground too fast"
    p.step([0, 0, 0, 0], 10)  # keeps running, crash stays reported
    assert p.check_crash() == CRASH_REASONS[1]


def test_soft_landing_is_not_a_crash(vehicle):
    p = Plant(vehicle, physics_rate_hz=500.0, initial_pos_ned=(0, 0, -0.1))
    p.step([0, 0, 0, 0], 200)
    assert p.on_ground
    assert p.check_crash() is None and not p.crashed


def test_lifts_off_with_thrust_above_weight(vehicle):
    p = Plant(vehicle, physics_rate_hz=500.0)
    h = hover_thrust(vehicle)
    p.step([0.9 * h] * 4, 100)
    assert p.on_ground and p.x[X_POS + 2] == 0.0
    p.step([1.5 * h] * 4, 250)
    assert not p.on_ground and p.x[X_POS + 2] < -0.1 and p.x[X_VEL + 2] < 0.0


# --- crash check ------------------------------------------------------------------------
def test_crash_check_codes(vehicle):
    prm = plant_params(vehicle)
    ref = np.array([0.0, 0.0, -10.0])
    inf = math.inf
    x = make_state((0, 0, -10))
    assert crash_check(x, prm, ref, 1.0, 1.0, 2.0, 0.0) == 0
    assert crash_check(x, prm, ref, 1.0, 1.0, 2.0, 2.5) == 1
    tilted = make_state((0, 0, -10), q_wxyz=(math.cos(0.6), math.sin(0.6), 0, 0))  # 1.2 rad roll
    assert crash_check(tilted, prm, ref, 1.0, inf, inf, 0.0) == 2
    assert crash_check(tilted, prm, ref, 1.3, inf, inf, 0.0) == 0
    far = make_state((3, 0, -10))
    assert crash_check(far, prm, ref, 1.0, 2.0, inf, 0.0) == 3
    bad = make_state((0, 0, -10))
    bad[X_VEL] = np.nan
    assert crash_check(bad, prm, ref, 1.0, 1.0, 2.0, 0.0) == 4
    assert len(CRASH_REASONS) == 5
    p, h = airborne_hover(vehicle)
    assert p.check_crash((0, 0, -10), max_pos_err_m=0.5) is None
    assert p.check_crash((0, 0, -5), max_pos_err_m=0.5) == "position error beyond limit"


# --- compiled vs interpreted -------------------------------------------------------------
def test_compiled_kernels_match_python(vehicle):
    rng = np.random.default_rng(3)
    prm = plant_params(vehicle.with_changes(inertia_products_kg_m2=(0.001, -0.002, 0.0005)))
    q = rng.normal(size=4)
    x0 = make_state(rng.normal(0, 5, 3) - [0, 0, 20], rng.normal(0, 3, 3), q, rng.normal(0, 2, 3),
                    rng.uniform(0, 5, 4))
    args = (rng.uniform(0, 6, 4), rng.uniform(0.3, 1, 4), rng.normal(0, 3, 3), rng.normal(0, 1, 3),
            rng.normal(0, 0.1, 3), prm, 1e-3)
    xa, xb = x0.copy(), x0.copy()
    wa, wb = new_work(), new_work()
    for _ in range(5):
        fa = rk4_step(xa, *args, wa)
        fb = rk4_step.py_func(xb, *args, wb)
    assert fa == fb == 0
    np.testing.assert_allclose(xa, xb, rtol=0, atol=1e-9)
    sa, sb = np.zeros(3), np.zeros(3)
    specific_force_frd(xa, args[1], args[2], args[3], prm, 0.0, sa)
    specific_force_frd.py_func(xa, args[1], args[2], args[3], prm, 0.0, sb)
    np.testing.assert_allclose(sa, sb, rtol=0, atol=1e-9)
    ref = np.zeros(3)
    lim = (0.5, 3.0, 1.0, 0.0)
    assert crash_check(xa, prm, ref, *lim) == crash_check.py_func(xa, prm, ref, *lim)
    assert xa.shape == (STATE_SIZE,)


def test_step_reports_impact_speed(vehicle):
    prm = plant_params(vehicle)
    x = make_state((0, 0, -1e-4), vel_ned_m_s=(1.0, 0.0, 4.0))
    work = new_work()
    assert rk4_step(x, np.zeros(4), np.ones(4), Z3, Z3, Z3, prm, 1e-3, work) == 1
    assert work[W_IMPACT] == pytest.approx(4.0, abs=0.05)
    assert x[X_POS + 2] == 0.0 and x[X_VEL + 2] == 0.0 and x[X_VEL] == 0.0
