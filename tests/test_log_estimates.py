"""The collective / pattern form of the effectiveness estimate in the logs (sim --log CSV/NPZ/ULog,
the companion's log) and in the companion's telemetry, one definition (pmrac_mav.core.collective)."""

from __future__ import annotations

import numpy as np
import pytest

from pmrac_mav.cli import main
from pmrac_mav.config.scenario import load_scenario
from pmrac_mav.core.collective import collective_and_pattern, collective_pattern
from pmrac_mav.sim.log import FlightLog, log_columns
from pmrac_mav.sim.runner import simulate


def test_one_definition_compiled_and_interpreted():
    lam = np.array([0.9, 1.1, 0.7, 1.0, 0.0, 0.0])
    coll, pat = collective_and_pattern(lam[:4])
    assert coll == pytest.approx(0.925) and np.mean(pat) == pytest.approx(1.0)
    np.testing.assert_allclose(pat * coll, lam[:4])
    out = np.zeros(6)
    assert getattr(collective_pattern, "py_func", collective_pattern)(lam, 6, out) == pytest.approx(lam.mean())
    assert collective_and_pattern(np.zeros(4))[1].tolist() == [1.0] * 4   # no estimate left: pattern 1


def test_per_rotor_columns_follow_the_rotor_count():
    six = [c for c, _ in log_columns(6)]
    assert [c for c in six if c.startswith("pattern_hat_")] == [f"pattern_hat_{i}" for i in range(1, 7)]
    assert "collective_hat" in six and "pattern_hat_7" not in six
    assert [c for c, _ in log_columns(4)].count("collective_hat") == 1


def test_sim_log_collective_and_pattern_columns_round_trip(tmp_path):
    """Rotor 3 to 0.6 at 10 s: the pattern shows which rotor, the collective how much; the columns are
    diag(Λ̂)'s mean and ratio row by row, and CSV, NPZ and ULog give them back."""
    sc = load_scenario("configs/scenarios/thesis_rotor3_severe.toml")
    res = simulate(sc, "hierarchical", duration_s=14.0)
    log = res.log
    lam = log.cols("lambda_hat", ("1", "2", "3", "4"))
    coll = log.col("collective_hat")
    pat = log.cols("pattern_hat", ("1", "2", "3", "4"))
    np.testing.assert_allclose(coll, lam.mean(axis=1), rtol=1e-12)
    np.testing.assert_allclose(pat, lam / coll[:, None], rtol=1e-12)
    late = log.t > log.t[-1] - 1.0
    p3 = pat[late, 2].mean()
    assert p3 < 0.8 and np.all(pat[late][:, [0, 1, 3]].mean(axis=0) > 1.05)  # rotor 3 is the weak one
    assert coll[late].mean() == pytest.approx((3 + 0.6) / 4, abs=0.03)
    for suffix in (".csv", ".npz", ".ulg"):
        if suffix == ".ulg":
            pytest.importorskip("pyulog")
        back = FlightLog.load(log.save(tmp_path / f"f{suffix}"))
        tol = 1e-6 if suffix == ".ulg" else 1e-8                            # ULog stores float32
        np.testing.assert_allclose(back.col("collective_hat"), coll, rtol=tol)
        np.testing.assert_allclose(back.cols("pattern_hat", ("1", "2", "3", "4")), pat, rtol=tol)
    base = simulate(sc, "baseline", duration_s=2.0).log
    assert np.all(base.col("collective_hat") == 1.0) and np.all(base.cols("pattern_hat", ("1", "2", "3", "4")) == 1.0)


def test_ulog_fields_and_cli_log(tmp_path):
    pytest.importorskip("pyulog")
    from pyulog import ULog

    f = tmp_path / "h.ulg"
    assert main(["sim", "hover", "--controller", "unified", "--duration", "1", "--log", str(f), "-q", "--json"]) == 0
    est = {d.name: d for d in ULog(str(f)).data_list}["pmrac_estimates"].data
    assert {"collective_hat", "pattern_hat[0]", "pattern_hat[3]"} <= set(est) and "pattern_hat[4]" not in est
    np.testing.assert_allclose(est["collective_hat"], np.mean([est[f"lambda_hat[{i}]"] for i in range(4)], axis=0),
                               rtol=1e-6)
