"""Closed-loop behaviour on the bundled plant (in-process, no network).

Thresholds here are deliberately looser than the figures in the README (those
are measured by ``pmrac-mav compare``); these tests guard behaviour, not the
tuning's last percent.
"""

from dataclasses import replace

import numpy as np
import pytest

from pmrac_mav.config.controller import ControllerConfig, load_controller_config
from pmrac_mav.config.scenario import RotorEvent, load_scenario
from pmrac_mav.sim.metrics import step_response
from pmrac_mav.sim.runner import result_json, simulate
from pmrac_mav.core.constants import G

S = "configs/scenarios/"
pytestmark = pytest.mark.slow


def _run(name, arch, **kw):
    return simulate(load_scenario(S + name), arch, **kw)


def test_default_controller_file_equals_builtin_defaults():
    assert load_controller_config("configs/controllers/default.toml") == ControllerConfig()


def test_hover_holds_within_2_cm_under_default_noise():
    r = _run("hover.toml", "baseline")
    j = result_json(r)
    assert not j["crashed"]
    assert j["pos_err_peak_m"] < 0.02
    assert j["lambda_hat_final"] is None and j["theta_d_pos_hat_final_n"] is None


@pytest.mark.parametrize("name,axis", [("step_north.toml", 0), ("step_down.toml", 2)])
def test_baseline_step_response(name, axis):
    sc = load_scenario(S + name)
    r = simulate(sc, "baseline")
    ref = sc.reference
    y0 = ref.position_ned_m[axis]
    y1 = y0 + ref.step_ned_m[axis]
    sr = step_response(r.log.t, r.log.col("pos_" + "ned"[axis]), ref.step_t_s, y0, y1)
    assert sr["overshoot_frac"] <= 0.10
    assert sr["settle_2pct_s"] is not None and sr["settle_2pct_s"] <= 3.0


@pytest.mark.parametrize("name", ["thesis_uniform_degradation.toml", "thesis_rotor3_severe.toml",
                                  "thesis_rotor3_wind.toml", "thesis_all_wind.toml"])
def test_thesis_scenarios_fly_and_adaptation_beats_baseline(name):
    base = result_json(_run(name, "baseline"))
    hier = result_json(_run(name, "hierarchical"))
    assert not base["crashed"] and not hier["crashed"]
    assert hier["post_event_peak_m"] < 0.8 * base["post_event_peak_m"]
    assert np.all(np.isfinite(hier["lambda_hat_final"]))


def test_rotor3_wind_identifies_the_fault_and_the_wind():
    r = _run("thesis_rotor3_wind.toml", "hierarchical")
    j = result_json(r)
    lam = np.array(j["lambda_hat_final"])
    assert abs(lam[2] - 0.8) < 0.05
    assert np.all(np.abs(lam[[0, 1, 3]] - 1.0) < 0.06)
    # 3 m/s east wind on 1 N s/m drag: about 3 N east (the 10 s mean: one sample of θ̂_d moves ±0.8 N
    # with the sensor noise)
    assert j["theta_d_pos_mean10_n"][1] == pytest.approx(3.0, abs=0.3)


def test_unified_flies_the_same_scenario():
    j = result_json(_run("thesis_rotor3_wind.toml", "unified"))
    assert not j["crashed"]
    assert abs(j["lambda_hat_final"][2] - 0.8) < 0.08


@pytest.mark.parametrize("param", ["diagonal", "full", "symmetric"])
def test_fault_identified_on_a_persistently_exciting_manoeuvre(param):
    """Figure-eight with rotor 2 at 0.7: every parametrisation converges to the truth."""
    sc = load_scenario(S + "figure8.toml")
    sc = replace(sc, events=(RotorEvent(t_s=8.0, motor=2, efficiency=0.7),))
    base = ControllerConfig()
    cfg = replace(base, adaptive=replace(base.adaptive, parametrisation=param))
    r = simulate(sc, "hierarchical", cfg)
    assert not r.crashed
    lam = r.log.cols("lambda_hat", "1234")
    tail = lam[r.log.t > 30.0].mean(axis=0)
    np.testing.assert_allclose(tail, [1.0, 0.7, 1.0, 1.0], atol=0.06)


def test_rotor3_at_half_stays_airborne_and_close():
    base = result_json(_run("rotor3_half.toml", "baseline"))
    hier = result_json(_run("rotor3_half.toml", "hierarchical"))
    assert not hier["crashed"]
    assert hier["pos_err_peak_m"] < 0.8
    assert hier["pos_err_peak_m"] < base["pos_err_peak_m"]


def test_turbulent_hover_estimates_stay_bounded():
    sc = load_scenario(S + "long_turbulent_hover.toml")
    r = simulate(sc, "hierarchical", duration_s=120.0)
    assert not r.crashed
    lam = r.log.cols("lambda_hat", "1234")
    thd = r.log.cols("theta_d_pos")
    assert np.all(np.isfinite(lam)) and np.all(np.isfinite(thd))
    late = r.log.t > 60.0
    # no drift: the second minute stays near nominal and inside the projection bound
    assert np.all(np.abs(lam[late] - 1.0) < 0.15)
    assert np.all(np.linalg.norm(thd, axis=1) <= 8.0 + 1e-9)


def test_payload_and_gust_events_are_applied():
    sc = load_scenario(S + "hover.toml")
    from pmrac_mav.config.scenario import GustEvent, PayloadEvent

    sc = replace(sc, events=(PayloadEvent(t_s=5.0, mass_kg=0.2), GustEvent(t_s=10.0, amplitude_ned_m_s=(0.0, 4.0, 0.0), duration_s=2.0)))
    r = simulate(sc, "hierarchical", duration_s=20.0)
    assert not r.crashed
    assert [e.type for e in r.events_applied] == ["payload", "gust"]
    # after the payload the rotors carry 1.2 kg, and the altitude is held
    t = r.log.t
    window = (t > 8.0) & (t < 9.9)
    total = r.log.cols("thrust_act", "1234").sum(axis=1)
    assert total[window].mean() == pytest.approx(1.2 * G, abs=0.3)
    assert np.abs(r.log.col("pos_d")[window] + 2.0).max() < 0.1
    # the gust reached the plant's wind: peak 4 m/s east in the middle of its 2 s
    assert float(np.max(r.log.col("wind_e"))) == pytest.approx(4.0, abs=0.1)


def test_compiled_closed_loop_equals_interpreted_source(tmp_path):
    """The fused loop and every kernel it calls, compiled vs interpreted (PMRAC_NO_JIT=1): same flight."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from pmrac_mav.sim.log import FlightLog

    text = Path(S + "thesis_rotor3_severe.toml").read_text()
    vehicle = Path("configs/vehicles/px4_sih_quadx.toml").resolve()
    text = text.replace('"../vehicles/px4_sih_quadx.toml"', f'"{vehicle}"').replace("t_s = 10.0", "t_s = 0.4")
    sc = tmp_path / "short.toml"
    sc.write_text(text)
    logs = {}
    for mode in ("0", "1"):
        log = tmp_path / f"jit{mode}.npz"
        env = dict(os.environ, PMRAC_NO_JIT=mode)
        subprocess.run([sys.executable, "-m", "pmrac_mav.cli", "sim", str(sc), "--duration", "1.0",
                        "--log", str(log)], check=True, env=env, timeout=600, capture_output=True)
        logs[mode] = FlightLog.load(log)
    assert logs["0"].data.shape == logs["1"].data.shape
    np.testing.assert_allclose(logs["0"].data, logs["1"].data, rtol=1e-9, atol=1e-9)
    assert logs["0"].col("lambda_true_3")[-1] == 0.6  # the fault was applied
