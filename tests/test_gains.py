"""Gains derived from the vehicle's physics (pmrac_mav/model/gains.py, docs/GAINS.md) and `pmrac-mav gains`."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from pmrac_mav.cli import main
from pmrac_mav.config.controller import ControllerConfig, controller_from_dict
from pmrac_mav.config.scenario import load_scenario
from pmrac_mav.config.vehicle import load_vehicle
from pmrac_mav.model.gains import figures, resolve, resolve_with_origins
from pmrac_mav.sim.runner import result_json, simulate

#: The gains tuned by hand on the PX4 SIH quad-X before the derivation existed (the reference).
TUNED = {
    "position": {"kp": [1.8, 1.8, 2.0], "kv": [4.5, 4.5, 6.0], "kiv": [0.6, 0.6, 4.0],
                 "integrator_limit_n": [7.0, 7.0, 7.0]},
    "attitude": {"k_att": [7.0, 7.0, 3.0], "kw": [0.30, 0.30, 0.20], "kiw": [0.30, 0.30, 0.10],
                 "integrator_limit_n_m": [0.4, 0.4, 0.1]},
    "adaptive": {"attitude": {"k_pred": [40.0, 40.0, 40.0], "gamma_theta_d": [2e-4, 2e-4, 2e-4],
                              "gamma_lambda": 1.0, "theta_d_max": 0.5},
                 "position": {"k_pred": [5.0, 5.0, 5.0], "gamma_theta_d": [1200.0, 1200.0, 5.0],
                              "gamma_lambda": 1.0, "theta_d_max": 8.0}},
}


def _flat(d, prefix=""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _flat(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def test_default_targets_reproduce_the_tuned_gains_on_the_bundled_vehicle(vehicle):
    cfg, table = resolve_with_origins(vehicle, ControllerConfig())
    origins = {g.key: g.origin for g in table}
    for key, want in _flat(TUNED):
        got = cfg
        for part in key.split("."):
            got = getattr(got, part)
        np.testing.assert_allclose(got, want, rtol=1e-9, err_msg=key)
        assert origins[key].startswith("derived ("), key


def _step(vehicle, config, scenario="step_north", arch="baseline"):
    sc = replace(load_scenario(scenario), vehicle=vehicle)
    return result_json(simulate(sc, arch, config, duration_s=6.0))["step_response"]


def test_derived_response_matches_the_tuned_response_within_10_percent(vehicle):
    tuned = _step(vehicle, controller_from_dict(TUNED))
    derived = _step(vehicle, ControllerConfig())
    assert derived["settle_2pct_s"] == pytest.approx(tuned["settle_2pct_s"], rel=0.10)
    assert derived["rise_90pct_s"] == pytest.approx(tuned["rise_90pct_s"], rel=0.10)
    assert abs(derived["overshoot_frac"] - tuned["overshoot_frac"]) <= 0.10 * max(tuned["overshoot_frac"], 0.01)


@pytest.mark.parametrize("name", ["quad_0p5kg", "quad_2kg", "hexa_x"])
def test_step_targets_on_other_vehicles(name):
    """1 m North step: 2 % settle within 3 s, overshoot at most 10 % (issue targets), derived gains."""
    v = load_vehicle(name)
    for arch in ("baseline", "hierarchical" if v.n_rotors == 4 else "unified"):
        s = _step(v, None, arch=arch)
        assert s["settle_2pct_s"] is not None and s["settle_2pct_s"] <= 3.0, (name, arch, s)
        assert s["overshoot_frac"] <= 0.10, (name, arch, s)


def test_small_quad_hover_has_no_rotor_at_zero_thrust():
    """The 0.5 kg quad with absolute gains sat at 0 N; derived gains: never, and RMS under 1 cm."""
    sc = replace(load_scenario("hover"), vehicle=load_vehicle("quad_0p5kg"))
    for arch in ("baseline", "unified", "hierarchical"):
        j = result_json(simulate(sc, arch, None, duration_s=8.0))
        assert j["sat_low_frac"] == 0.0 and not j["crashed"], arch
        assert j["pos_err_rms_m"] <= 0.01, arch


def test_a_gain_in_the_file_overrides_its_derivation(vehicle):
    cfg = controller_from_dict({"position": {"kv": [3.0, 3.0, 5.0]},
                                "adaptive": {"position": {"gamma_theta_d": [100.0, 100.0, 1.0]}}})
    out, table = resolve_with_origins(load_vehicle("quad_2kg"), cfg)
    origins = {g.key: g.origin for g in table}
    assert out.position.kv == (3.0, 3.0, 5.0) and origins["position.kv"] == "controller file"
    assert out.adaptive.position.gamma_theta_d == (100.0, 100.0, 1.0)
    assert origins["adaptive.position.gamma_theta_d"] == "controller file"
    assert origins["position.kp"].startswith("derived") and origins["position.kiv"].startswith("derived")
    # K_iv is derived from the derived K_v, not from the file's (the targets define it)
    assert out.position.kiv[0] == pytest.approx((2.0 * 5.5 - 1.5) / 7.5)


def test_the_derivation_scales_with_the_physics(vehicle):
    big = load_vehicle("quad_2kg")
    a, b = resolve(vehicle, ControllerConfig()), resolve(big, ControllerConfig())
    assert b.position.kv[0] == pytest.approx(2.0 * 5.5 - 1.5)              # K_v = m ω_v - D
    assert b.attitude.kw[0] == pytest.approx(0.06 * 13.0 - 0.05)            # K_w = J ω_w - D_tw
    assert b.adaptive.position.gamma_theta_d[0] == pytest.approx(4 * a.adaptive.position.gamma_theta_d[0])
    assert b.position.integrator_limit_n[0] == pytest.approx(0.35 * 40.0)  # fraction of n T_max
    fa, fb = figures(vehicle, ControllerConfig()), figures(big, ControllerConfig())
    # the same estimator on both vehicles
    assert fa["disturbance_estimator_frequency_rad_s"] == pytest.approx(fb["disturbance_estimator_frequency_rad_s"])


def test_rate_bandwidth_is_capped_by_the_motor_lag(vehicle):
    slow = vehicle.with_changes(motor_tau_s=0.2)
    cfg = resolve(slow, ControllerConfig())
    assert cfg.attitude.kw[0] == pytest.approx(0.025 * (1.0 / 0.2) - 0.025)
    assert any("capped" in n for n in figures(slow, ControllerConfig())["notes"])


def test_gains_command(capsys):
    assert main(["gains", "quad_2kg", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    by_key = {g["key"]: g for g in rep["gains"]}
    assert by_key["position.kv"]["value"] == pytest.approx([9.5, 9.5, 12.5])
    assert by_key["position.kv"]["origin"].startswith("derived (K_v = m ω_v - D_fv")
    assert rep["figures"]["n_rotors"] == 4 and rep["targets"]["velocity_bandwidth_rad_s"] == [5.5, 7.0]
    assert main(["gains", "px4_sih_quadx"]) == 0
    assert "derived" in capsys.readouterr().out
    assert main(["gains", "no_such_vehicle"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("pmrac-mav: error:") and err.count("\n") == 1


def test_low_chatter_controller_meets_the_chatter_bar_and_switches_on_a_wind_step(vehicle):
    """controllers/low_chatter.toml: hover thrust-command std at most 1.5x the baseline's (default
    noise); a 3 m/s wind step hands f_c to the fast estimate within 50 ms."""
    from pmrac_mav.config.controller import load_controller_config
    from pmrac_mav.controller import Controller
    from pmrac_mav.core import layout as L

    cfg = load_controller_config("low_chatter")
    sc = load_scenario("hover")
    std = {a: result_json(simulate(sc, a, cfg, duration_s=10.0))["thrust_cmd_std_n"]
           for a in ("baseline", "unified", "hierarchical")}
    assert max(std["unified"], std["hierarchical"]) <= 1.5 * std["baseline"], std
    assert Controller(vehicle, ControllerConfig()).P[L.P_FAST_E] == 0.0   # default: the fast estimate only
    ctrl = Controller(vehicle, cfg, "hierarchical")
    assert ctrl.P[L.P_FAST_E] == pytest.approx(0.06)
    # by hand: still hover (no noise), then the velocity shows a 3 m/s² push East (a 3 N wind step)
    ctrl.start_in_hover(vehicle.mass_kg * 9.80665 / 4)
    ctrl.set_reference((0.0, 0.0, -2.0))
    q, w = (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    t, weights = 0.0, []
    for k in range(150):
        t = k * 0.01
        ve = 3.0 * max(0.0, t - 1.0)
        ctrl.step(t, (0.0, 0.5 * ve * max(0.0, t - 1.0), -2.0), (0.0, ve, 0.0), q, w)
        weights.append(ctrl.S[L.S_FAST_W])
    assert max(weights[:100]) == 0.0                    # quiet in a still hover
    first = next(i for i, x in enumerate(weights) if x == 1.0)
    assert 100 < first <= 105                           # the fast estimate within 50 ms of the push
