"""Over-actuation: each rotor of a hexa- or octocopter off for good, in hover and at 3 m/s forward.

    python scripts/nrotor_rotor_loss.py [--vehicles hexa_x octo_x hexa_x_ppnnpn] [--json OUT.json]
                                        [--markdown]

For every vehicle, case, lost rotor and for the baseline and the unified controller (no
failure detector): crash, the peak position error after the fault, the largest yaw error after
it, and (adaptive) the time until the lost rotor's λ̂ is <= 0.1 and its largest value from 1 s
after the fault on.  Beside them the physics of the yaw (pmrac_mav.model.attainable): the
attainable yaw torque at hover with that rotor lost, the least heading change any controller
suffers when that range ends at 0 (``yaw_floor_deg``, from the thrusts just before the loss), and
``yaw_pred_deg`` = ``Σ g_j ∫ u_j dt / D_ψ`` from the logged rotor thrusts (the certificate
identity; it matches the measured final heading change when ``∫ τ_x dt ≈ 0``).  Also the short
outage hexa_outage_r2_0p3s (hexa_x only): time after the motor's return until λ̂ stays within
0.05 of the truth.  The scenarios are configs/scenarios/edge/hexa_r1_off_hover.toml and
hexa_r4_off_forward_3ms.toml with the vehicle and the motor of the event replaced.
"""

import argparse
import dataclasses
import json
import math

import numpy as np

from pmrac_mav.config.scenario import load_scenario
from pmrac_mav.config.vehicle import load_vehicle
from pmrac_mav.model.attainable import yaw_certificate, yaw_loss_floor, yaw_range
from pmrac_mav.sim.runner import simulate

CASES = (("hover", "configs/scenarios/edge/hexa_r1_off_hover.toml"),
         ("forward 3 m/s", "configs/scenarios/edge/hexa_r4_off_forward_3ms.toml"))
VEHICLES = ("hexa_x", "octo_x", "hexa_x_ppnnpn")


def _wrap_deg(a):
    return np.degrees(np.angle(np.exp(1j * a)))


def analyse(sc, arch):
    """One flight: the metrics of the module docstring."""
    r = simulate(sc, arch)
    log, t = r.log, r.log.t
    v = sc.vehicle
    t0 = min(e.t_s for e in sc.events)
    motor = next(e.motor for e in sc.events if e.type == "motor_off")
    on = [e.t_s for e in sc.events if e.type == "motor_on"]
    err = np.linalg.norm(log.cols("pos") - log.cols("ref"), axis=1)
    yaw_ref = math.radians(getattr(sc.reference, "yaw_deg", 0.0))
    yaw_err = _wrap_deg(log.col("yaw") - yaw_ref)
    after = t >= t0
    last = t >= t[-1] - 1.0
    out = {"crashed": bool(r.crashed), "post_event_peak_m": float(err[after].max()),
           "yaw_err_max_deg": float(np.abs(yaw_err[after]).max()),
           "yaw_err_final_deg": float(np.abs(yaw_err[last]).mean())}
    if not on:
        # the yaw physics: the loss's certificate over the logged (lagged, applied) thrusts
        act = np.stack([log.col(f"thrust_act_{i + 1}") * log.col(f"lambda_true_{i + 1}")
                        for i in range(v.n_rotors)], axis=1)
        i0 = int(np.searchsorted(t, t0)) - 1
        floor = yaw_loss_floor(v, motor, act[max(i0, 0)])
        out["yaw_floor_deg"] = None if floor is None else math.degrees(floor)
        cert = yaw_certificate(v, (motor,))
        if cert is not None and not r.crashed:
            dt = np.diff(t, append=t[-1])
            s = sum(abs(g) * float(np.sum(act[after, j - 1] * dt[after])) for j, g in cert[1].items())
            out["yaw_pred_deg"] = math.degrees(s / v.drag_rot_n_m_s_rad[2])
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


def scenario(path, vehicle, motor):
    """The case's scenario with ``vehicle`` and the motor of its ``motor_off`` event replaced."""
    sc = load_scenario(path)
    return dataclasses.replace(sc, vehicle=vehicle,
                               events=(dataclasses.replace(sc.events[0], motor=motor),))


def markdown(rows):
    lines = ["| vehicle | case | rotor | yaw range at hover (N m) | yaw floor | baseline: crash / peak / yaw | "
             "unified: crash / peak / yaw max / final | λ̂ ≤ 0.1 after | λ̂ max from 1 s |",
             "|---|---|---|---|---|---|---|---|---|"]
    by = {}
    for r in rows:
        by.setdefault((r["vehicle"], r["case"], r["motor"]), {})[r["controller"]] = r
    for (veh, case, m), d in by.items():
        b, u = d.get("baseline"), d.get("unified")
        if b is None or u is None:
            continue
        fl = u.get("yaw_floor_deg")
        fl = "two-sided" if fl is None else ("cannot hold" if math.isinf(fl) else f"{fl:.1f}°")
        t01 = u["t_lambda_le_0p1_s"]
        lines.append(
            f"| {veh} | {case} | {m} | [{u['yaw_lo_nm']:+.3f}, {u['yaw_hi_nm']:+.3f}] | {fl} | "
            f"{'crash' if b['crashed'] else 'ok'} / {b['post_event_peak_m']:.2f} m / {b['yaw_err_max_deg']:.1f}° | "
            f"{'crash' if u['crashed'] else 'ok'} / {u['post_event_peak_m']:.3f} m / {u['yaw_err_max_deg']:.1f}° / "
            f"{u['yaw_err_final_deg']:.1f}° | {'-' if t01 is None else f'{t01:.2f} s'} | "
            f"{u['lambda_max_after_1s']:.3f} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", nargs="+", default=list(VEHICLES))
    ap.add_argument("--json")
    ap.add_argument("--markdown", action="store_true", help="print a Markdown table at the end")
    args = ap.parse_args()
    rows = []
    for name in args.vehicles:
        v = load_vehicle(name)
        for kind, path in CASES:
            for m in range(1, v.n_rotors + 1):
                yr = yaw_range(v, (m,))
                s = scenario(path, v, m)
                for arch in ("baseline", "unified"):
                    rows.append({"vehicle": name, "case": kind, "motor": m, "controller": arch,
                                 "yaw_lo_nm": yr.lo, "yaw_hi_nm": yr.hi, **analyse(s, arch)})
                    print(json.dumps(rows[-1]), flush=True)
    if "hexa_x" in args.vehicles:
        sc = load_scenario("configs/scenarios/edge/hexa_outage_r2_0p3s.toml")
        rows.append({"vehicle": "hexa_x", "case": "outage 0.3 s", "motor": 2, "controller": "unified",
                     **analyse(sc, "unified")})
        print(json.dumps(rows[-1]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    if args.markdown:
        print(markdown(rows))


if __name__ == "__main__":
    main()
