"""Short motor outages and brown-outs on other vehicles (scripts/outage_sweep.py, docs/ADAPTIVE_EDGES.md).

CI flies two short cases on the bundled 0.5 kg quad; the whole sweep (4 vehicles × 4 rotors ×
outages 0.05–0.5 s and brown-outs to 5 % / 15 %, optionally over seeds) is the script.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "outage_sweep.py"


@pytest.fixture(scope="module")
def sweep():
    spec = importlib.util.spec_from_file_location("outage_sweep", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class _Log:
    """The two things lambda_recovery_s reads from a flight log."""

    def __init__(self, t, lam_hat, lam_true):
        self._c = {"t_s": np.asarray(t)}
        for i in range(lam_hat.shape[1]):
            self._c[f"lambda_hat_{i + 1}"] = lam_hat[:, i]
            self._c[f"lambda_true_{i + 1}"] = lam_true[:, i]
        self.columns = tuple(self._c)

    def col(self, name):
        return self._c[name]


def test_lambda_recovery_is_the_last_exit_from_the_band(sweep):
    t = np.arange(0.0, 10.0, 0.01)
    lam_true = np.ones((t.size, 4))
    lam_hat = np.ones((t.size, 4))
    lam_hat[:, 2] = 1.0 - 0.5 * np.exp(-(t - 5.0).clip(0.0) / 0.5)  # back after 0.5 ln 10 = 1.15 s
    lam_hat[t < 5.0, 2] = 0.5
    assert sweep.lambda_recovery_s(_Log(t, lam_hat, lam_true), 5.0) == pytest.approx(0.5 * np.log(10.0), abs=0.011)
    lam_hat[(t > 7.0) & (t < 7.5), 0] = 0.9  # a later excursion counts
    assert sweep.lambda_recovery_s(_Log(t, lam_hat, lam_true), 5.0) == pytest.approx(2.5, abs=0.011)
    lam_hat[-1, 3] = 0.0  # never settles
    assert sweep.lambda_recovery_s(_Log(t, lam_hat, lam_true), 5.0) is None


def test_short_brownout_small_quad_adaptation_beats_the_baseline(sweep, tmp_path):
    """0.5 kg quad, rotor 1 to 5 % for 0.1 s: a partial fault, no failure mode; the adaptive
    controllers recover with a smaller peak (0.072 / 0.080 m vs 0.140 m) and λ̂ is back in < 2 s."""
    row = sweep.fly_case("quad_0p5kg", 1, 0.1, 0.05, 7, tmp_path)
    assert not row["baseline"]["crashed"]
    assert not row["unified"]["failure_mode_engaged"]
    assert sweep.verdict(row) == []
    for c in ("unified", "hierarchical"):
        assert row[c]["peak_m"] < 0.8 * row["baseline"]["peak_m"]


def test_short_motor_off_is_bridged_by_the_failure_mode_for_every_controller(sweep, tmp_path):
    """0.5 kg quad, motor 4 off for 0.2 s: a complete loss while it lasts, so every controller flies
    the relaxed-hover failure mode and hands back (docs/ROTOR_LOSS.md); with the same law between
    detection and hand-back the peaks are the same within a few per cent (which one is lower is the
    noise draw: docs/ADAPTIVE_EDGES.md), and the restored λ̂ is within 0.05 of the truth at once."""
    row = sweep.fly_case("quad_0p5kg", 4, 0.2, None, 7, tmp_path)
    base = row["baseline"]["peak_m"]
    for c in sweep.CONTROLLERS:
        assert not row[c]["crashed"]
        assert row[c]["failure_mode_engaged"]
    for c in ("unified", "hierarchical"):
        assert abs(row[c]["peak_m"] / base - 1.0) < 0.05
        assert row[c]["lambda_recovery_s"] is not None and row[c]["lambda_recovery_s"] < 0.5


def _quad_P():
    from pmrac_mav.config.controller import load_controller_config
    from pmrac_mav.config.vehicle import load_vehicle
    from pmrac_mav.controller import build_parameters

    return build_parameters(load_vehicle("quad_2kg"), load_controller_config("default"), "unified")


@pytest.mark.parametrize("lam, expect", [
    ([0.5, 1.0, 1.0, 1.0], [0.5, 1.0, 1.0, 1.0]),        # one rotor: already the sparsest, kept
    ([0.8, 0.8, 0.8, 0.8], [0.8, 0.8, 0.8, 0.8]),        # uniform loss / payload: no yaw part, kept
    ([1.05, 1.05, 0.95, 0.95], [1.0, 1.0, 1.0, 1.0]),    # a spin-signed pattern after a transient: removed
    ([0.55, 1.05, 0.95, 0.95], [0.5, 1.0, 1.0, 1.0]),    # one rotor plus that pattern: the rotor's part stays
])
def test_yaw_pattern_pull_goes_to_the_sparse_explanation(lam, expect):
    from pmrac_mav.core.adaptive import yaw_pattern_pull

    P = _quad_P()
    x = np.array(lam + [1.0] * 4)
    for _ in range(2000):  # 2 s at 1 kHz, 2 1/s: e^-4 of the way left
        yaw_pattern_pull(x, P, 1e-3)
    np.testing.assert_allclose(x[:4], expect, atol=0.02)
    # it moves along the yaw pattern d ∝ [1, 1, -1, -1] only (quad_2kg: rotors 1, 2 spin one way)
    step = x[:4] - np.array(lam)
    assert step @ np.array([1.0, -1.0, 0.0, 0.0]) == pytest.approx(0.0, abs=1e-12)
    assert step @ np.array([0.0, 0.0, 1.0, -1.0]) == pytest.approx(0.0, abs=1e-12)
    assert np.sum(step) == pytest.approx(0.0, abs=1e-12)


def test_lambda_returns_within_2_s_on_the_2kg_quad(sweep, tmp_path, monkeypatch):
    """2 kg quad, rotor 1 to 5 % for 0.1 s, hierarchical: with the yaw-pattern pull λ̂ is within
    0.05 of the truth 1.03 s after the rotor is back; without it the spin-signed pattern
    [0.93, 0.93, 1.11, 1.10] needs 3.56 s (its only evidence is the weak yaw moment)."""
    from pmrac_mav import controller

    row = sweep.fly_case("quad_2kg", 1, 0.1, 0.05, 7, tmp_path)
    assert not row["hierarchical"]["crashed"]
    assert row["hierarchical"]["lambda_recovery_s"] < 2.0
    assert row["hierarchical"]["peak_m"] < row["baseline"]["peak_m"]
    monkeypatch.setattr(controller, "YAW_PATTERN_SPARSE_1_S", 0.0)
    without = sweep.fly_case("quad_2kg", 1, 0.1, 0.05, 7, tmp_path)
    assert without["hierarchical"]["lambda_recovery_s"] > 2.0
