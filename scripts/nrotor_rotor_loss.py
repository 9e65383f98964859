"""Over-actuation: each rotor of the hexa-X off for good, in hover and at 3 m/s forward flight.

    python scripts/nrotor_rotor_loss.py [--json OUT.json]

For every case and for the baseline and the unified controller: crash, the peak position
error after the fault, the largest yaw error after it, and (adaptive) the time until the lost
rotor's λ̂ is <= 0.1 and its largest value from 1 s after the fault on.  Also the short outage
(hexa_outage_r2_0p3s): time after the motor's return until λ̂ stays within 0.05 of the truth.
The scenarios are configs/scenarios/edge/hexa_r1_off_hover.toml and
hexa_r4_off_forward_3ms.toml with the motor of the event replaced.
"""

import argparse
import dataclasses
import json
import math

import numpy as np

from pmrac_mav.config.scenario import load_scenario
from pmrac_mav.sim.runner import simulate

CASES = (("hover", "configs/scenarios/edge/hexa_r1_off_hover.toml"),
         ("forward 3 m/s", "configs/scenarios/edge/hexa_r4_off_forward_3ms.toml"))


def analyse(sc, arch):
    r = simulate(sc, arch)
    log, t = r.log, r.log.t
    t0 = min(e.t_s for e in sc.events)
    motor = next(e.motor for e in sc.events if e.type == "motor_off")
    on = [e.t_s for e in sc.events if e.type == "motor_on"]
    err = np.linalg.norm(log.cols("pos") - log.cols("ref"), axis=1)
    yaw_ref = math.radians(getattr(sc.reference, "yaw_deg", 0.0))
    yaw = np.degrees(np.abs(np.angle(np.exp(1j * (log.col("yaw") - yaw_ref)))))
    after = t >= t0
    out = {"crashed": bool(r.crashed), "post_event_peak_m": float(err[after].max()),
           "yaw_err_max_deg": float(yaw[after].max())}
    if arch != "baseline":
        lh = log.col(f"lambda_hat_{motor}")
        t_end = on[0] if on else t[-1]
        w = (t >= t0) & (t <= t_end)
        below = np.where(w & (lh <= 0.1))[0]
        out["t_lambda_le_0p1_s"] = float(t[below[0]] - t0) if len(below) else None
        w1 = (t >= t0 + 1.0) & (t <= t_end)
        out["lambda_max_after_1s"] = float(lh[w1].max()) if w1.any() else None
        if on:
            lt = log.col(f"lambda_true_{motor}")
            idx = np.where(t >= on[0])[0]
            bad = idx[np.abs(lh[idx] - lt[idx]) > 0.05]
            out["t_recover_s"] = (0.0 if len(bad) == 0 else
                                  None if bad[-1] == len(t) - 1 else float(t[bad[-1]] - on[0]))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json")
    args = ap.parse_args()
    rows = []
    for kind, path in CASES:
        sc = load_scenario(path)
        for m in range(1, sc.vehicle.n_rotors + 1):
            s = dataclasses.replace(sc, events=(dataclasses.replace(sc.events[0], motor=m),))
            for arch in ("baseline", "unified"):
                rows.append({"case": kind, "motor": m, "controller": arch, **analyse(s, arch)})
                print(json.dumps(rows[-1]), flush=True)
    sc = load_scenario("configs/scenarios/edge/hexa_outage_r2_0p3s.toml")
    rows.append({"case": "outage 0.3 s", "motor": 2, "controller": "unified", **analyse(sc, "unified")})
    print(json.dumps(rows[-1]))
    if args.json:
        json.dump(rows, open(args.json, "w"), indent=1)


if __name__ == "__main__":
    main()
