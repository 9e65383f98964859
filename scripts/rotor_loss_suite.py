"""Fly the rotor_loss scenario set and the false-alarm check (docs/ROTOR_LOSS.md).

    python scripts/rotor_loss_suite.py [--json OUT] [--controllers baseline,unified,hierarchical]

1. every ``configs/scenarios/rotor_loss/*.toml`` with each controller: detection delay, touchdown
   speed and tilt, success (no crash, ``rotor_loss_severity`` <= 1);
2. every scenario of ``configs/scenarios`` and ``configs/scenarios/edge`` (no-fault and partial-fault
   cases, turbulence and gusts included) with each controller: the count of complete-loss detections.
   A detection there is false unless the scenario really takes a rotor to efficiency 0 (the
   ``motor_off`` outages).

Exit status 1 if a rotor_loss case fails or a detection is false.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from pmrac_mav.config.scenario import load_scenario
from pmrac_mav.controller import ControllerError
from pmrac_mav.sim.runner import simulate

ROOT = Path(__file__).resolve().parents[1]
SCEN = ROOT / "configs" / "scenarios"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write every flight's figures here")
    ap.add_argument("--controllers", default="baseline,unified,hierarchical")
    a = ap.parse_args(argv)
    archs = a.controllers.split(",")
    rows, bad = [], 0
    print("| scenario | controller | ok | detection (ms) | touchdown (m/s) | tilt (deg) |")
    print("|---|---|---|---|---|---|")
    for f in sorted((SCEN / "rotor_loss").glob("*.toml")):
        sc = load_scenario(f)
        for arch in archs:
            r = simulate(sc, arch)
            m = r.metrics
            ok = (not r.crashed) and m["rotor_loss_severity"] is not None and m["rotor_loss_severity"] <= 1.0
            bad += not ok
            rows.append({"set": "rotor_loss", "scenario": sc.name, "controller": arch, "ok": ok,
                         "crash_reason": r.crash_reason, **{k: m[k] for k in (
                             "rotor_lost", "detection_delay_s", "touchdown_speed_m_s", "touchdown_tilt_deg",
                             "hold_err_m", "rotor_loss_severity")}})
            det = m["detection_delay_s"]
            td, tilt = m["touchdown_speed_m_s"], m["touchdown_tilt_deg"]
            print(f"| {sc.name} | {arch} | {'yes' if ok else 'NO'} | {det * 1e3 if det is not None else float('nan'):.0f}"
                  f" | {td if td is not None else float('nan'):.2f} | {tilt if tilt is not None else float('nan'):.1f} |",
                  flush=True)
    det = np.array([r["detection_delay_s"] for r in rows if r["detection_delay_s"] is not None])
    print(f"\nrotor_loss set: {sum(r['ok'] for r in rows)} / {len(rows)} survived; detection median "
          f"{np.median(det) * 1e3:.0f} ms, p95 {np.quantile(det, 0.95) * 1e3:.0f} ms, max {det.max() * 1e3:.0f} ms")
    false = 0
    for d in (SCEN, SCEN / "edge"):
        for f in sorted(d.glob("*.toml")):
            sc = load_scenario(f)
            real = any(e.type == "motor_off" or (e.type == "rotor" and e.efficiency <= 0.0) for e in sc.events)
            if sc.vehicle.n_rotors != 4:  # the detector is quad-specific (off on a hexa or octo)
                real = False
            for arch in archs:
                try:
                    r = simulate(sc, arch)
                except ControllerError:  # e.g. hierarchical on a hexa: not defined there
                    continue
                n = r.metrics["rotor_loss_events"]
                rows.append({"set": "suite", "scenario": sc.name, "controller": arch, "detections": n,
                             "complete_loss_in_scenario": real, "crashed": r.crashed})
                if n and not real:
                    false += n
                    print(f"FALSE DETECTION: {sc.name} {arch}: {n}", flush=True)
    n_suite = sum(1 for r in rows if r["set"] == "suite")
    n_real = sum(1 for r in rows if r["set"] == "suite" and r["complete_loss_in_scenario"])
    print(f"suite: {n_suite} flights, {n_suite - n_real} without a complete loss: {false} false detections; "
          f"{sum(r['detections'] > 0 for r in rows if r['set'] == 'suite' and r['complete_loss_in_scenario'])}"
          f" / {n_real} motor_off outages detected")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 1 if bad or false else 0


if __name__ == "__main__":
    sys.exit(main())
