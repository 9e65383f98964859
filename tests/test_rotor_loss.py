"""Complete loss of one rotor: detection, the relaxed-hover failure mode, the plant's rotor gyroscopics.

CI flies two rotor_loss scenarios in-process, one over MAVLink, and the false-alarm check on two
partial-fault edge cases; the whole set is ``scripts/rotor_loss_suite.py`` (docs/ROTOR_LOSS.md).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from pmrac_mav.config.scenario import load_scenario
from pmrac_mav.config.vehicle import load_vehicle
from pmrac_mav.controller import Controller
from pmrac_mav.core.constants import G
from pmrac_mav.model.rotor_loss import relaxed_hover
from pmrac_mav.sim.metrics import TOUCHDOWN_SPEED_OK_M_S, TOUCHDOWN_TILT_OK_DEG
from pmrac_mav.sim.runner import simulate

ROOT = Path(__file__).resolve().parents[1]
SCEN = ROOT / "configs/scenarios"
VEHICLE = ROOT / "configs/vehicles/px4_sih_quadx.toml"


def _survived(m: dict) -> bool:
    return (m["touchdown_speed_m_s"] is not None and m["touchdown_speed_m_s"] <= TOUCHDOWN_SPEED_OK_M_S
            and m["touchdown_tilt_deg"] <= TOUCHDOWN_TILT_OK_DEG)


@pytest.mark.parametrize("name, controller", [("rotor_loss_hover2_r2", "baseline"),
                                              ("rotor_loss_forward3_r3_wind3", "hierarchical")])
def test_a_lost_rotor_is_detected_within_tens_of_ms_and_the_vehicle_lands(name, controller):
    sc = load_scenario(SCEN / "rotor_loss" / f"{name}.toml")
    lost = next(e.motor for e in sc.events if e.type == "motor_off")
    res = simulate(sc, controller)
    m = res.metrics
    assert not res.crashed, res.crash_reason
    assert m["rotor_loss_events"] == 1 and m["rotor_lost"] == lost and m["failure_mode"]
    assert 0.0 < m["detection_delay_s"] < 0.08, m["detection_delay_s"]
    assert _survived(m), (m["touchdown_speed_m_s"], m["touchdown_tilt_deg"])
    assert m["rotor_loss_severity"] <= 1.0
    # after the loss the vehicle spins (yaw given up) and the lost rotor produces nothing
    log = res.log
    after = log.t > m["detection_delay_s"] + m["rotor_loss_t_s"] + 1.5
    air = after & (log.t < m["touchdown_t_s"] - 0.1)
    assert np.all(log.col(f"thrust_act_{lost}")[after] == 0.0)
    assert np.median(np.abs(log.col("rate_z")[air])) > 4.0
    # the same number as the controller's estimates (one source)
    assert np.all(log.col("rotor_lost")[after] == lost)


def test_without_the_failure_mode_every_controller_still_tips_over():
    """The reason for the failure mode: detection alone (failure mode disabled) does not save the vehicle."""
    import pmrac_mav.model.rotor_loss as rl

    sc = load_scenario(SCEN / "rotor_loss" / "rotor_loss_hover10_r1.toml")
    saved = rl.DEFAULTS
    try:
        rl.DEFAULTS = dataclasses.replace(saved, enable=False)
        res = simulate(sc, "hierarchical", duration_s=8.0)
    finally:
        rl.DEFAULTS = saved
    assert res.crashed and res.crash_reason == "tilt beyond limit"
    assert res.metrics["rotor_loss_events"] == 1 and not res.metrics["failure_mode"]


@pytest.mark.parametrize("name", ["edge/brownout_r3_5pct_0p3s", "edge/turbulence_8ms_2ms"])
def test_no_false_alarm_on_a_95_percent_brownout_or_in_turbulence(name):
    sc = load_scenario(SCEN / f"{name}.toml")
    for arch in ("baseline", "hierarchical"):
        res = simulate(sc, arch, duration_s=min(sc.duration_s, 20.0))
        assert res.metrics["rotor_loss_events"] == 0, (name, arch)


def test_a_short_outage_is_bridged_and_the_rotor_taken_back():
    """A 0.2 s motor_off is a complete loss while it lasts: detected, then the probe thrust shows the
    rotor working again and the normal controller takes over (no spinning landing)."""
    res = simulate(load_scenario(SCEN / "edge" / "outage_r3_0p2s.toml"), "hierarchical")
    m = res.metrics
    assert not res.crashed and m["rotor_loss_events"] == 1
    assert m["rotor_lost"] == 0 and not m["failure_mode"] and m["touchdown_t_s"] is None
    assert m["pos_err_peak_m"] < 0.5
    fm = res.log.col("failure_mode")
    on = res.log.t[fm > 0.5]
    assert 0.0 < on[-1] - on[0] < 0.5  # in the failure mode only around the outage


def test_after_the_hand_back_the_estimates_are_those_of_before_the_loss():
    """λ̂ adapts during the ~25 ms before the detection and is frozen in the failure mode; at the
    hand-back the normal controller must resume on the estimates of before the loss (healthy
    rotors: λ̂ = 1), not on those of the fault transient — and then fly the outage no worse
    than the baseline."""
    sc = load_scenario(SCEN / "edge" / "outage_r3_0p3s.toml")
    base = simulate(sc, "baseline").metrics["post_event_peak_m"]
    res = simulate(sc, "unified")
    log = res.log
    fm = log.col("failure_mode")
    on = np.flatnonzero(fm > 0.5)
    assert on.size, "the outage was not flown in the failure mode"
    frozen = np.array([log.col(f"lambda_hat_{j}")[on[-1]] for j in range(1, 5)])
    resumed = np.array([log.col(f"lambda_hat_{j}")[on[-1] + 1] for j in range(1, 5)])
    assert np.max(np.abs(frozen - 1.0)) > 0.1, frozen      # the transient moved the estimates
    assert np.max(np.abs(resumed - 1.0)) < 0.02, resumed   # the hand-back restored them
    assert res.metrics["post_event_peak_m"] <= base, (res.metrics["post_event_peak_m"], base)


def test_relaxed_hover_equilibrium_without_the_opposite_rotor_is_the_two_rotor_spin():
    """ρ = 0, no rotor inertia: the neighbours carry m g / 2 each and the spin settles where the yaw
    damping balances their reaction torque, ω = κ m g / D_z (Mueller & D'Andrea 2014)."""
    v = dataclasses.replace(load_vehicle(VEHICLE), rotor_inertia_kg_m2=0.0)
    e = relaxed_hover(v, 1, 0.0)
    assert e is not None
    assert e["thrust_n"][0] == 0.0 and e["thrust_n"][1] == 0.0
    assert abs(e["thrust_n"][2] - v.mass_kg * G / 2) < 1e-9 and e["axis_tilt_deg"] < 1e-6
    assert abs(abs(e["spin_rad_s"]) - v.kappa_m * v.mass_kg * G / v.drag_rot_n_m_s_rad[2]) < 1e-9
    # an opposite-rotor bias tilts the spin axis, the rotor momentum (opposite to the body spin) more so
    e1 = relaxed_hover(v, 1, 0.05)
    e2 = relaxed_hover(load_vehicle(VEHICLE), 1, 0.05)
    assert 0.0 < e1["axis_tilt_deg"] < e2["axis_tilt_deg"] < 30.0


def test_plant_rotor_gyroscopic_torque_is_minus_omega_cross_h():
    from sitl.dynamics import PL_HROT, _deriv, make_state, plant_params

    v = load_vehicle(VEHICLE)
    prm = plant_params(v)
    T = np.array([0.0, 0.0, 4.0, 4.0])  # rotors 3, 4 (spin -1) turning: h along +z body
    x = make_state(omega_frd_rad_s=(1.0, 0.0, 0.0), motor_thrust_n=T)
    out = np.zeros(13)
    lam = np.ones(4)
    z3 = np.zeros(3)
    _deriv(x, 0, x, 13, lam, z3, z3, z3, prm, out, 0)
    prm0 = prm.copy()
    prm0[PL_HROT:PL_HROT + 4] = 0.0
    out0 = np.zeros(13)
    _deriv(x, 0, x, 13, lam, z3, z3, z3, prm0, out0, 0)
    h = sum(prm[PL_HROT + i] * math.sqrt(T[i]) for i in range(4))
    assert h > 0.0 and abs(h - 2 * v.rotor_inertia_kg_m2 * v.rotor_speed_max_rad_s * math.sqrt(4.0 / 5.0)) < 1e-12
    # -(w × h)_y = -(w_z h_x - w_x h_z) = w_x h_z
    assert abs((out[11] - out0[11]) * v.inertia_kg_m2[1] - 1.0 * h) < 1e-12
    assert abs(out[10] - out0[10]) < 1e-15 and abs(out[12] - out0[12]) < 1e-15


def test_estimates_report_the_loss():
    ctrl = Controller(load_vehicle(VEHICLE), architecture="baseline")
    est = ctrl.estimates()
    assert est.rotor_lost == 0 and est.rotor_loss_t_s is None and not est.failure_mode
    assert ctrl.rotor_loss_events == 0
    d = est.as_dict()
    assert {"rotor_lost", "rotor_loss_t_s", "failure_mode", "spin_rate_rad_s"} <= set(d)


@pytest.mark.slow
def test_the_companion_over_mavlink_survives_the_loss_as_in_process(tmp_path):
    from pmrac_mav.runtime.fly import fly

    path = SCEN / "rotor_loss" / "rotor_loss_hover2_r2.toml"
    inproc = simulate(load_scenario(path), "hierarchical").metrics
    res = fly(path, log_dir=tmp_path, sitl_args=("--lockstep-timeout", "60"))
    s = res.summary
    assert not s["crashed"]
    assert s["rotor_loss_events"] == 1 and s["rotor_lost"] == inproc["rotor_lost"] == 2
    assert 0.0 <= s["detection_delay_s"] < 0.08
    assert _survived(s) and _survived(inproc)
    # not the same noise samples (the SITL draws noise during the handshake): the same outcome
    assert abs(s["touchdown_speed_m_s"] - inproc["touchdown_speed_m_s"]) < 0.4
    assert abs(s["touchdown_tilt_deg"] - inproc["touchdown_tilt_deg"]) < 10.0
    text = (tmp_path / "companion.out").read_text()
    assert "ROTOR LOSS: rotor 2 lost" in text


def test_campaign_spec_draws_the_altitude_and_bounds_the_severity(tmp_path):
    from pmrac_mav.campaign.spec import draw, flight_scenario, load_spec, spec_from_dict
    from pmrac_mav.config.schema import ConfigError

    spec = load_spec(ROOT / "configs/campaigns/rotor_loss.toml")
    assert spec.success.metric == "rotor_loss_severity" and spec.n_draws == 200
    alts = []
    for n in range(20):
        v = draw(spec, n)
        sc = flight_scenario(spec, v)
        assert sc.initial.position_ned_m[2] == sc.reference.position_ned_m[2] == -v["altitude_m"]
        assert [(e.motor, e.efficiency) for e in sc.events if e.type == "rotor"] == [(v["fault_rotor"], 0.0)]
        alts.append(v["altitude_m"])
    assert 2.0 <= min(alts) < max(alts) <= 20.0
    # the altitude moves a hover reference only
    with pytest.raises(ConfigError, match="altitude_m"):
        spec_from_dict({"name": "x", "scenario": str(SCEN / "figure8.toml"), "controllers": ["baseline"],
                        "draws": 1, "seed": 1, "params": {"altitude_m": 5.0}}, file=tmp_path / "x.toml")
