"""The benchmark runs and reports every figure (no timing thresholds: those belong to the bench)."""

import json

from pmrac_mav.cli import main


def test_bench_json_structure(capsys):
    assert main(["bench", "--json", "--calls", "300", "--reps", "1", "--no-mavlink", "--no-rotorpy"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert set(res["controller"]) == {"baseline/symmetric", "unified/diagonal", "hierarchical/diagonal",
                                      "hierarchical/full", "hierarchical/symmetric"}
    for r in res["controller"].values():
        assert r["inner"]["median_us"] > 0 and r["inner"]["p99_us"] >= r["inner"]["median_us"]
    assert res["plant"]["python_call"]["median_us"] > 0
    assert res["closed_loop"]["rtf_median"] > 0
    assert res["rotorpy"] is None and res["mavlink"] is None
    assert {"controller_hierarchical_median_us", "closed_loop_rtf", "closed_loop_outside_kernel_ms"} <= set(res["targets"])
    c = res["closed_loop"]   # the part of a flight outside the compiled kernel: positive, below the whole flight
    assert 0 < c["outside_kernel_ms_median"] < 1e3 * c["simulated_s"] / c["rtf_median"] + 50


def test_bench_table(capsys):
    assert main(["bench", "--calls", "200", "--reps", "1", "--no-mavlink", "--no-rotorpy"]) == 0
    out = capsys.readouterr().out
    assert "controller step" in out and "targets:" in out
