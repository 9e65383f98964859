"""Yaw after a complete rotor loss on n > 4 rotors: the exact prioritised allocation, the physics
of the attainable yaw (PNPNPN hexa-X one-sided, octo-X and PPNNPN hexa two-sided), and short
flights that fail if the yaw behaviour regresses (docs/ROTOR_LOSS.md, "n rotors: yaw")."""

import dataclasses
import itertools
import math

import numpy as np
import pytest

from pmrac_mav.config.scenario import load_scenario
from pmrac_mav.config.vehicle import load_vehicle
from pmrac_mav.controller import Controller
from pmrac_mav.core import layout as L
from pmrac_mav.core.allocation import allocate, exact_allocate
from pmrac_mav.core.constants import G
from pmrac_mav.model.attainable import vertices, yaw_certificate, yaw_loss_floor, yaw_range
from pmrac_mav.sim.runner import simulate

R = L.MAX_ROTORS


def _b4(ctrl, n):
    return np.array([ctrl.P[L.P_B4 + R * a:L.P_B4 + R * a + n] for a in range(4)])


@pytest.mark.parametrize("name", ["hexa_x", "octo_x"])
def test_exact_allocation_matches_brute_force_on_random_demands(name):
    """Thrust, roll, pitch exact whenever attainable (else refused), yaw = the closest attainable."""
    v = load_vehicle(name)
    ctrl = Controller(v, architecture="unified")
    n, ub = v.n_rotors, v.thrust_max_n
    B4 = _b4(ctrl, n)
    rng = np.random.default_rng(7)
    seen = {"feasible": 0, "clamped": 0, "refused": 0}
    for trial in range(120):
        lam = rng.uniform(0.5, 1.2, n)
        nu = np.array([rng.uniform(2.0, 25.0), rng.normal(0, 0.4), rng.normal(0, 0.4), rng.normal(0, 0.2)])
        S = ctrl.S.copy()
        u = np.zeros(R)
        ok = exact_allocate(S, ctrl.P, np.r_[lam, np.zeros(R - n)], *nu, u)
        C = B4 * lam
        verts = vertices(C, ub, nu)       # brute-force reference
        assert bool(ok) == bool(verts), trial
        if not ok:
            seen["refused"] += 1
            continue
        ys = [C[3] @ x for x in verts]
        ystar = min(max(nu[3], min(ys)), max(ys))
        seen["clamped" if ystar != nu[3] else "feasible"] += 1
        np.testing.assert_allclose(C @ u[:n], np.r_[nu[:3], ystar], atol=1e-7)
        assert u[:n].min() >= 0.0 and u[:n].max() <= ub and np.all(u[n:] == 0.0)
    assert min(seen.values()) >= 3, seen         # every branch exercised


def test_exact_allocation_is_the_least_norm_point():
    """Among all thrusts giving the achieved [T, l, m, n*] inside the limits, the least-norm one
    (checked against every free/lower/upper pattern of the six rotors)."""
    v = load_vehicle("hexa_x")
    ctrl = Controller(v, architecture="unified")
    n, ub = 6, v.thrust_max_n
    B4 = _b4(ctrl, n)
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(25):
        lam = rng.uniform(0.5, 1.2, n)
        nu = np.array([rng.uniform(4, 22), rng.normal(0, 0.3), rng.normal(0, 0.3), rng.normal(0, 0.15)])
        u = np.zeros(R)
        if not exact_allocate(ctrl.S.copy(), ctrl.P, np.r_[lam, np.zeros(R - n)], *nu, u):
            continue
        C = B4 * lam
        target = C @ u[:n]
        best = np.inf
        for pat in itertools.product((0, 1, 2), repeat=n):
            pat = np.array(pat)
            x = np.where(pat == 2, ub, 0.0)
            F = pat == 1
            if F.any():
                x[F] = np.linalg.lstsq(C[:, F], target - C[:, ~F] @ x[~F], rcond=None)[0]
            if np.abs(C @ x - target).max() < 1e-8 and x.min() >= -1e-9 and x.max() <= ub + 1e-9:
                best = min(best, x @ x)
        assert u[:n] @ u[:n] <= best + 1e-7
        checked += 1
    assert checked >= 15


def test_allocate_keeps_thrust_roll_pitch_that_px4_desaturation_gives_up():
    """Mode 3: a demand whose yaw is out of reach with rotor 1 released; thrust, roll and pitch are
    delivered exactly and yaw ends on the boundary of the attainable interval."""
    v = load_vehicle("hexa_x")
    ctrl = Controller(v, architecture="unified")
    B4 = _b4(ctrl, 6)
    lam = np.r_[0.0, np.ones(5), np.zeros(R - 6)]
    S = ctrl.S.copy()
    S[L.S_PROBE] = 2.0
    nu = np.array([v.mass_kg * G, -0.15, 0.05, -0.1])    # yaw < 0 is not attainable without rotor 1
    u = np.zeros(R)
    allocate(S, ctrl.P, 3, lam, *nu, np.zeros((4, R)), u)
    assert S[L.S_ALLOC_EXACT] == 1.0 and u[0] == 2.0
    got = B4[:, 1:] @ u[1:6]
    np.testing.assert_allclose(got[:3], nu[:3], atol=1e-9)
    lo = yaw_range(v, (1,), nu[0], nu[1], nu[2]).lo
    assert got[3] == pytest.approx(lo, abs=1e-9)


def test_quad_allocation_never_enters_the_exact_solver():
    v = load_vehicle("px4_sih_quadx")
    ctrl = Controller(v, architecture="unified")
    u = np.zeros(R)
    lam = np.r_[0.5, 1.0, 1.0, 1.0, np.zeros(R - 4)]
    allocate(ctrl.S, ctrl.P, 1, lam, 20.0, 0.5, -0.4, 0.3, np.zeros((4, R)), u)
    assert ctrl.S[L.S_ALLOC_EXACT] == 0.0


# ------------------------------------------------------------------ physics of the yaw range
def test_pnpnpn_hexa_yaw_range_is_one_sided_for_every_lost_rotor():
    """Du, Quan & Cai (JGCD 2015): with any one rotor of the alternating hexa-X stopped the hover
    yaw range ends at 0, on the side of the lost rotor's own reaction; the certificate is
    τ_z + c·τ = 3κ u_opposite, and the motor lag alone costs ≥ 13° of heading (> the 10° target)."""
    v = load_vehicle("hexa_x")
    kappa = v.kappa_m
    full = yaw_range(v)
    assert full.two_sided
    for k in range(1, 7):
        r = yaw_range(v, (k,))
        assert r.feasible and not r.two_sided
        s = v.spins[k - 1]
        # the attainable side is the lost rotor's own reaction sign s_k κ (FRD); the other ends at 0
        if s > 0:
            assert r.lo < -0.2 and abs(r.hi) < 1e-9
        else:
            assert r.hi > 0.2 and abs(r.lo) < 1e-9
        c, g = yaw_certificate(v, (k,))
        nonzero = {j: gj for j, gj in g.items() if abs(gj) > 1e-9}
        assert len(nonzero) == 1
        (j, gj), = nonzero.items()
        xy = v.rotor_xy_m
        assert np.allclose(xy[j - 1], -xy[k - 1])            # the opposite rotor
        assert abs(gj) == pytest.approx(3.0 * kappa, rel=1e-9)
        floor = yaw_loss_floor(v, k)
        expect = 3 * kappa * v.mass_kg * G / 6 * v.motor_tau_s / v.drag_rot_n_m_s_rad[2]
        assert floor == pytest.approx(expect, rel=1e-9)
        assert math.degrees(floor) > 10.0


def test_octo_and_ppnnpn_hexa_keep_a_two_sided_yaw_range():
    octo = load_vehicle("octo_x")
    for k in range(1, 9):
        assert yaw_range(octo, (k,)).two_sided and yaw_loss_floor(octo, k) is None
    pp = load_vehicle("hexa_x_ppnnpn")
    sides = {k: yaw_range(pp, (k,)) for k in range(1, 7)}
    assert {k for k, r in sides.items() if r.two_sided} == {1, 4, 5, 6}
    for k in (2, 3):                                     # 0 outside the range: it must spin
        assert yaw_loss_floor(pp, k) == math.inf


# ------------------------------------------------------------------ flights (short, lean)
def _fly(path, vehicle, motor, duration):
    sc = load_scenario(path)
    sc = dataclasses.replace(sc, vehicle=load_vehicle(vehicle), duration_s=duration,
                             events=(dataclasses.replace(sc.events[0], motor=motor),))
    r = simulate(sc, "unified")
    t = r.log.t
    after = t >= sc.events[0].t_s
    yaw = np.abs(np.degrees(np.angle(np.exp(1j * r.log.col("yaw")))))
    err = np.linalg.norm(r.log.cols("pos") - r.log.cols("ref"), axis=1)
    lam = r.log.col(f"lambda_hat_{motor}")
    t01 = t[after & (lam <= 0.1)]
    return r, float(yaw[after].max()), float(err[after].max()), (t01[0] - sc.events[0].t_s if len(t01) else None)


def test_hexa_rotor_loss_yaw_stays_within_its_measured_band_and_above_the_physics_floor():
    """hexa_x rotor 1 off in hover: no crash, peak ≤ 0.5 m, λ̂₁ ≤ 0.1 within 1 s; the heading
    error stays ≤ 26° (24.1° measured at 12 s, nearly all of it reached by 8 s) and, as the
    physics requires, above the motor-lag floor."""
    r, yaw, peak, t01 = _fly("configs/scenarios/edge/hexa_r1_off_hover.toml", "hexa_x", 1, 8.0)
    assert not r.crashed and peak <= 0.5 and t01 is not None and t01 <= 1.0
    # after the loss the yaw demand lies outside the attainable interval: the exact solver flies it
    assert r.metrics["allocation_exact_steps"] > 1000
    floor = math.degrees(yaw_loss_floor(load_vehicle("hexa_x"), 1))
    assert floor < yaw <= 26.0


@pytest.mark.parametrize("vehicle,motor", [("octo_x", 1), ("hexa_x_ppnnpn", 5)])
def test_two_sided_yaw_is_held_within_ten_degrees(vehicle, motor):
    r, yaw, peak, t01 = _fly("configs/scenarios/edge/hexa_r1_off_hover.toml", vehicle, motor, 8.0)
    assert not r.crashed and peak <= 0.5 and t01 is not None and t01 <= 1.0
    assert yaw <= 3.0
