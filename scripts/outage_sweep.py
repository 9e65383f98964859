"""Short motor outages and brown-outs over vehicles, rotors and durations: is adaptation ever worse?

    python scripts/outage_sweep.py [--vehicles px4_sih_quadx quad_0p5kg quad_2kg generic_250]
        [--rotors 1 2 3 4] [--outages 0.05 0.1 0.2 0.3 0.5] [--brownouts 0.05:0.3 0.15:0.3]
        [--config FILE] [--seed S] [--seeds N] [--json OUT.json] [--worst]

Every case is a hover at 2 m in which one rotor stops (``motor_off``) or drops to an
efficiency (``rotor``, brown-out) at t = 6 s and comes back after the given time; it is flown
by the baseline, unified and hierarchical controllers with the bundled default gains and
sensor noise.  Per case and controller: crash, the post-event peak position error, and the
λ̂ recovery time — the time after the rotor is back until every rotor's λ̂ stays within
0.05 of its true efficiency (issue #12 item 1: ≤ 2 s).  The issue's bar: where the baseline
survives, each adaptive controller survives with a smaller peak.  ``--worst`` prints only the
cases that miss it.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from pmrac_mav.config.controller import load_controller_config
from pmrac_mav.config.scenario import load_scenario
from pmrac_mav.sim.runner import result_json, simulate

T_EVENT_S = 6.0
DURATION_S = 12.0
LAMBDA_TOL = 0.05
CONTROLLERS = ("baseline", "unified", "hierarchical")


def scenario_text(vehicle: str, rotor: int, length_s: float, efficiency: float | None, seed: int) -> str:
    """One case as scenario TOML (efficiency None: a motor outage)."""
    if efficiency is None:
        ev = (f'[[events]]\nt_s = {T_EVENT_S}\ntype = "motor_off"\nmotor = {rotor}\n'
              f'[[events]]\nt_s = {T_EVENT_S + length_s}\ntype = "motor_on"\nmotor = {rotor}\n')
        kind = f"off{length_s:g}s"
    else:
        ev = (f'[[events]]\nt_s = {T_EVENT_S}\ntype = "rotor"\nmotor = {rotor}\nefficiency = {efficiency}\n'
              f'[[events]]\nt_s = {T_EVENT_S + length_s}\ntype = "rotor"\nmotor = {rotor}\nefficiency = 1.0\n')
        kind = f"brown{round(100 * efficiency)}pct{length_s:g}s"
    name = f"{vehicle}_r{rotor}_{kind}"
    return name, (f'name = "{name}"\nduration_s = {DURATION_S}\nseed = {seed}\nvehicle = "{vehicle}"\n'
                  f'[initial]\nposition_ned_m = [0.0, 0.0, -2.0]\non_ground = false\n'
                  f'[reference]\nkind = "hover"\nposition_ned_m = [0.0, 0.0, -2.0]\n' + ev)


def lambda_recovery_s(log, t_back: float) -> float | None:
    """Time after ``t_back`` from which every rotor's λ̂ stays within LAMBDA_TOL of the truth (None: never)."""
    cols = list(log.columns)
    t = log.col("t_s")
    if "lambda_hat_1" not in cols:
        return None
    nr = sum(1 for c in cols if c.startswith("lambda_hat_"))
    err = np.zeros_like(t)
    for i in range(1, nr + 1):
        err = np.maximum(err, np.abs(log.col(f"lambda_hat_{i}") - log.col(f"lambda_true_{i}")))
    after = t >= t_back
    bad = np.where(after & (err > LAMBDA_TOL))[0]
    if bad.size == 0:
        return 0.0
    if bad[-1] == len(t) - 1:
        return None
    return float(t[bad[-1] + 1] - t_back)


def fly_case(vehicle, rotor, length_s, efficiency, seed, tmp: Path, config=None) -> dict:
    name, text = scenario_text(vehicle, rotor, length_s, efficiency, seed)
    path = tmp / f"{name}.toml"
    path.write_text(text)
    sc = load_scenario(path)
    row = {"case": name, "vehicle": vehicle, "rotor": rotor, "length_s": length_s, "efficiency": efficiency}
    for c in CONTROLLERS:
        res = simulate(sc, c, config)
        j = result_json(res)
        row[c] = {"crashed": bool(j["crashed"]), "peak_m": j["post_event_peak_m"],
                  "lambda_recovery_s": None if c == "baseline" or j["crashed"]
                  else lambda_recovery_s(res.log, T_EVENT_S + length_s),
                  "failure_mode_engaged": int(j.get("rotor_loss_events") or 0) > 0}
    return row


def verdict(row: dict) -> list[str]:
    """The bar's misses for one case (empty: met)."""
    b = row["baseline"]
    if b["crashed"]:
        return []
    out = []
    for c in CONTROLLERS[1:]:
        a = row[c]
        if a["crashed"]:
            out.append(f"{c} crashed")
            continue
        if a["peak_m"] >= b["peak_m"]:
            out.append(f"{c} peak {a['peak_m']:.4f} >= baseline {b['peak_m']:.4f}")
        rec = a["lambda_recovery_s"]
        if rec is None or rec > 2.0:
            out.append(f"{c} λ̂ recovery {'never' if rec is None else f'{rec:.2f} s'}")
    return out


def cell(x: dict) -> str:
    if x["crashed"]:
        return "crash"
    s = f"{x['peak_m']:.4f}"
    if x.get("not_below") is not None:
        s += f" [{x['not_below']}/{x['n']}]"
    if x["lambda_recovery_s"] is not None:
        s += f" ({x['lambda_recovery_s']:.2f} s)"
    return s


def summarise(runs: list[dict]) -> dict:
    """Several seeds of one case.  Baseline "crashed": in every seed; an adaptive controller
    "crashed": in a seed the baseline survived.  Peaks are means over the seeds all three survived,
    λ̂ recovery the worst of them, ``not_below`` the count of those seeds whose adaptive peak was not
    below the baseline's."""
    row = {k: runs[0][k] for k in ("case", "vehicle", "rotor", "length_s", "efficiency")}
    ok = [r for r in runs if not any(r[c]["crashed"] for c in CONTROLLERS)]
    for c in CONTROLLERS:
        if c == "baseline":
            crashed = all(r[c]["crashed"] for r in runs)
        else:
            crashed = any(r[c]["crashed"] and not r["baseline"]["crashed"] for r in runs)
        rec = [r[c]["lambda_recovery_s"] for r in ok]
        row[c] = {"crashed": crashed or not ok,
                  "peak_m": float(np.mean([r[c]["peak_m"] for r in ok])) if ok else None,
                  "lambda_recovery_s": None if c == "baseline" or not ok or None in rec else float(max(rec)),
                  "failure_mode_engaged": any(r[c]["failure_mode_engaged"] for r in runs), "n": len(ok),
                  "not_below": None if c == "baseline" or not ok
                  else sum(r[c]["peak_m"] >= r["baseline"]["peak_m"] for r in ok)}
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--vehicles", nargs="+", default=["px4_sih_quadx", "quad_0p5kg", "quad_2kg", "generic_250"])
    p.add_argument("--rotors", nargs="+", type=int, default=[1, 2, 3, 4])
    p.add_argument("--outages", nargs="*", type=float, default=[0.05, 0.1, 0.2, 0.3, 0.5])
    p.add_argument("--brownouts", nargs="*", default=["0.05:0.3", "0.15:0.3", "0.05:0.1", "0.15:0.5"],
                   help="EFFICIENCY:SECONDS pairs")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="fly each case with seeds SEED .. SEED+N-1 and print means and how often the adaptive "
                        "peak was not below the baseline's (default 1)")
    p.add_argument("--config", metavar="FILE", help="controller file (default: the built-in default)")
    p.add_argument("--json", metavar="OUT")
    p.add_argument("--worst", action="store_true", help="print only the cases that miss the bar")
    a = p.parse_args(argv)
    try:
        brown = [(float(e), float(s)) for e, s in (x.split(":") for x in a.brownouts)]
    except ValueError:
        print(f"outage_sweep: --brownouts {a.brownouts}: expected EFFICIENCY:SECONDS, e.g. 0.05:0.3", file=sys.stderr)
        return 2
    config = load_controller_config(a.config) if a.config else None
    cases = []
    for v in a.vehicles:
        for r in a.rotors:
            cases += [(v, r, length, None) for length in a.outages]
            cases += [(v, r, length, eff) for eff, length in brown]
    rows = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for case in cases:
            runs = [fly_case(*case, a.seed + k, tmp, config) for k in range(a.seeds)]
            rows.append(runs[0] if a.seeds == 1 else summarise(runs))
    n_miss = 0
    n_flown = 0
    print(f"{'case':<34s} {'baseline':>9s} {'unified (λ̂ rec.)':>18s} {'hierarchical':>18s}  miss")
    for row in rows:
        miss = verdict(row)
        n_flown += not row["baseline"]["crashed"]
        n_miss += bool(miss)
        row["misses"] = miss
        if a.worst and not miss:
            continue
        fm = "*" if row["unified"]["failure_mode_engaged"] else " "
        print(f"{row['case']:<33s}{fm} {cell(row['baseline']):>9s} {cell(row['unified']):>18s} "
              f"{cell(row['hierarchical']):>18s}  {'; '.join(miss)}")
    what = "" if a.seeds == 1 else f" (means over {a.seeds} seeds; [k/N]: seeds with the adaptive peak >= the baseline's)"
    print(f"{len(rows)} cases, baseline survives {n_flown}, bar missed in {n_miss} (* = failure mode engaged){what}")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
