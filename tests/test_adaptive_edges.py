"""Edge cases of the adaptive layer (configs/scenarios/edge/): adaptation never worse than the baseline.

A few representative cases fly here; the whole suite, with every metric, is
``pmrac-mav compare configs/scenarios/edge --markdown`` (README table).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pmrac_mav.config.scenario import load_scenario
from pmrac_mav.sim.runner import result_json, simulate

EDGE = Path(__file__).resolve().parents[1] / "pmrac_mav" / "data" / "scenarios" / "edge"


def _fly(name, arch):
    sc = load_scenario(EDGE / f"{name}.toml")
    r = simulate(sc, arch)
    return r, result_json(r)


def test_every_edge_scenario_loads():
    files = sorted(EDGE.glob("*.toml"))
    assert len(files) >= 15
    for f in files:
        assert load_scenario(f).name == f.stem


@pytest.mark.parametrize("name", ["outage_r3_0p3s", "brownout_r3_5pct_0p3s"])
def test_outage_does_not_latch_the_rotor_off(name):
    """The baseline survives; so does the adaptive controller, with a smaller peak, and λ̂ comes back."""
    _, base = _fly(name, "baseline")
    assert not base["crashed"]
    r, j = _fly(name, "hierarchical")
    assert not j["crashed"], j["crash_reason"]
    assert j["pos_err_peak_m"] < base["pos_err_peak_m"]
    sc = r.scenario
    t_back = max(e.t_s for e in sc.events)
    t = r.log.t
    lam = r.log.cols("lambda_hat", ("1", "2", "3", "4"))
    m = t >= t_back + 2.0
    assert np.abs(lam[m] - 1.0).max() < 0.05


def test_small_quad_hover_is_not_a_limit_cycle():
    """0.5 kg quad: before the mass-normalised disturbance law a rotor sat at 0 N 67 % of the time."""
    _, base = _fly("small_quad_hover", "baseline")
    _, j = _fly("small_quad_hover", "hierarchical")
    assert not j["crashed"]
    assert j["sat_low_frac"] < 0.05
    assert j["pos_err_rms_m"] < 2.0 * base["pos_err_rms_m"]


def test_payload_reads_as_collective_not_pattern():
    _, j = _fly("payload_30pct", "hierarchical")
    assert np.abs(np.array(j["pattern_hat_mean10"]) - 1.0).max() < 0.05
    assert j["collective_hat_mean10"] < 0.9


def test_new_metrics_are_reported():
    _, j = _fly("wind_9ms_default_tilt", "baseline")
    for k in ("thrust_cmd_std_n", "sat_low_frac", "sat_high_frac", "tilt_limited_frac", "crash_t_s",
              "lambda_hat_mean10", "theta_d_pos_mean10_n"):
        assert k in j
    assert not j["crashed"]            # 9 N of wind fits in the 45° default tilt limit
    assert 0.0 <= j["tilt_limited_frac"] < 1.0


def test_vertical_gusts_leave_no_lasting_bias():
    """Collective back within 0.05 of 1 within 10 s of the last gust; pattern within 0.05 of 1."""
    r, j = _fly("vertical_gusts_5ms", "hierarchical")
    t = r.log.t
    lam = r.log.cols("lambda_hat", ("1", "2", "3", "4"))
    t_last = max(e.t_s + e.duration_s for e in r.scenario.events)
    m = t >= t_last + 10.0
    assert np.abs(lam[m].mean(axis=1) - 1.0).max() < 0.05
    assert np.abs(np.array(j["pattern_hat_mean10"]) - 1.0).max() < 0.05


def test_disturbance_bound_does_not_leak_into_lambda():
    """12 N of wind against an 8 N bound on θ̂_d: the collective stays at 1 (it read 0.79 before)."""
    _, base = _fly("strong_wind_12ms", "baseline")
    _, j = _fly("strong_wind_12ms", "hierarchical")
    assert abs(j["collective_hat_mean10"] - 1.0) < 0.05
    assert j["pos_err_peak_m"] < base["pos_err_peak_m"]


def test_cancellation_filter_reduces_thrust_chatter(monkeypatch):
    """The optional low-pass on θ̂_d,pos in f_c (off by default: it costs wind-step rejection)."""
    import pmrac_mav.controller as C

    from dataclasses import replace

    from pmrac_mav.config.controller import ControllerConfig

    sc = load_scenario(EDGE.parent / "hover.toml")
    off = result_json(simulate(sc, "hierarchical"))["thrust_cmd_std_n"]
    cfg = ControllerConfig()
    if hasattr(cfg.adaptive, "cancel_bandwidth_rad_s"):   # once the configuration carries it
        cfg = replace(cfg, adaptive=replace(cfg.adaptive, cancel_bandwidth_rad_s=10.0))
    else:
        monkeypatch.setattr(C, "CANCEL_BANDWIDTH_RAD_S", 10.0)
    on = result_json(simulate(sc, "hierarchical", cfg))["thrust_cmd_std_n"]
    assert on < 0.5 * off


def test_rotorpy_plant_one_short_trial():
    """A foreign plant (RotorPy's Hummingbird, rotor drag, 5 ms motors) at its own 100 Hz step,
    one rotor at 50 % from 1 s: the hierarchical controller flies and beats the baseline.
    The seeded multi-trial table is ``python examples/rotorpy_trials.py``."""
    pytest.importorskip("rotorpy", reason="RotorPy not installed (pip install -e '.[bench]')")
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    try:
        import rotorpy_trials as T
    finally:
        sys.path.pop(0)
    qp = T.plants()["hummingbird_0.5kg"]
    rng = np.random.default_rng(3)
    ref = T.Reference(rng, 1.0)
    wind = np.array([1.0, 0.5, 0.0])
    base = T.trial(qp, "baseline", 100.0, 0.5, 2, ref, wind, duration_s=3.0)
    hier = T.trial(qp, "hierarchical", 100.0, 0.5, 2, ref, wind, duration_s=3.0)
    assert not base[0] and not hier[0]
    assert hier[1] < base[1]
    assert abs(hier[2][2] - 0.5) < 0.1          # the weak rotor is recognised
