"""A scenario's compare figures over many noise seeds: is a single-seed row typical?

    python scripts/seed_sweep.py configs/scenarios/thesis_rotor3_wind.toml [--seeds 1-20]
        [--adaptive unified hierarchical] [--bar 3] [--json]

For each seed the scenario is flown as ``pmrac-mav compare`` flies it (same
scenario, only ``seed`` replaced: the sensor noise and the turbulence
change), and per adaptive controller it prints the peak ratio baseline /
adaptive (post-event peak, as in ``compare``'s table) over the seeds — mean,
min, max and the share of seeds at or above ``--bar`` — and the largest error
of the 10 s mean of λ̂ against the true efficiency over all rotors and seeds.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

import numpy as np

from pmrac_mav.config.scenario import load_scenario
from pmrac_mav.sim.runner import result_json, simulate


def _seeds(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    if not out:
        raise ValueError("no seeds")
    return out


def sweep(path: str, seeds: list[int], adaptive=("unified", "hierarchical"), bar: float = 3.0) -> dict:
    sc0 = load_scenario(path)
    rows = []
    for seed in seeds:
        sc = dataclasses.replace(sc0, seed=seed)
        res = {a: result_json(simulate(sc, a)) for a in ("baseline",) + tuple(adaptive)}
        rows.append({"seed": seed, **{a: {k: res[a][k] for k in ("post_event_peak_m", "pos_err_peak_m", "crashed",
                                                                    "lambda_hat_mean10", "lambda_true_mean10")}
                                      for a in res}})
    out = {"scenario": sc0.name, "seeds": seeds, "bar": bar, "controllers": {}}
    for a in adaptive:
        ratio = np.array([r["baseline"]["post_event_peak_m"] / r[a]["post_event_peak_m"] for r in rows
                          if r[a]["post_event_peak_m"] and r["baseline"]["post_event_peak_m"]])
        lam_err = max(float(np.max(np.abs(np.subtract(r[a]["lambda_hat_mean10"], r[a]["lambda_true_mean10"]))))
                      for r in rows if r[a]["lambda_hat_mean10"] is not None)
        out["controllers"][a] = {"ratio_mean": float(ratio.mean()), "ratio_min": float(ratio.min()),
                                 "ratio_max": float(ratio.max()), "share_at_bar": float(np.mean(ratio >= bar)),
                                 "lambda_mean10_err_max": lam_err,
                                 "crashes": sum(bool(r[a]["crashed"]) for r in rows)}
    out["baseline_crashes"] = sum(bool(r["baseline"]["crashed"]) for r in rows)
    out["rows"] = rows
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenario")
    p.add_argument("--seeds", default="1-20", help="e.g. 1-20 or 1,5,13 (default 1-20)")
    p.add_argument("--adaptive", nargs="+", default=["unified", "hierarchical"])
    p.add_argument("--bar", type=float, default=3.0, help="ratio bar whose share is counted (default 3)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    try:
        seeds = _seeds(a.seeds)
    except ValueError:
        print(f"seed_sweep: --seeds {a.seeds!r}: expected e.g. 1-20 or 1,5,13", file=sys.stderr)
        return 2
    out = sweep(a.scenario, seeds, tuple(a.adaptive), a.bar)
    if a.json:
        print(json.dumps(out))
        return 0
    print(f"{out['scenario']}: seeds {seeds[0]}..{seeds[-1]} ({len(seeds)}), peak ratio baseline / adaptive "
          f"(post-event peak)")
    for c, v in out["controllers"].items():
        print(f"  {c:<13s} mean {v['ratio_mean']:.3f}  min {v['ratio_min']:.3f}  max {v['ratio_max']:.3f}  "
              f"seeds >= {a.bar:g}: {100 * v['share_at_bar']:.0f} %  max |mean10 λ̂ - λ| {v['lambda_mean10_err_max']:.4f}"
              f"  crashes {v['crashes']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
