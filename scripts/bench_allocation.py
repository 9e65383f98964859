"""Micro-benchmark of the allocation kernel per vehicle and state (median ns per call from Python).

    python scripts/bench_allocation.py [--calls N] [--json]

Cases: the quad's diagonal Λ̂⁻¹ allocation (mode 1); the hexa-X and octo-X with every rotor
healthy at hover (the redistributed pseudo-inverse delivers ν: the exact solver is not
entered); and the same vehicles with rotor 1 released (probe thrust, λ̂ = 0) and a yaw demand
beyond the attainable interval, where :func:`pmrac_mav.core.allocation.exact_allocate` runs
(phase 1, phase 2 to the boundary vertex, least-norm polish).  The time includes the Python →
compiled call (~0.2–0.4 µs); compare cases with each other, not with ``pmrac-mav bench``'s
in-loop step times.
"""

import argparse
import json
import time

import numpy as np

from pmrac_mav.config.vehicle import load_vehicle
from pmrac_mav.controller import Controller
from pmrac_mav.core import layout as L
from pmrac_mav.core.allocation import allocate
from pmrac_mav.core.constants import G


def case(name, lost, calls):
    v = load_vehicle(name)
    c = Controller(v, architecture="unified")
    R, n = L.MAX_ROTORS, v.n_rotors
    lam = np.r_[np.ones(n), np.zeros(R - n)]
    S = c.S.copy()
    nu = [v.mass_kg * G, 0.01, -0.01, 0.0]
    if lost:
        lam[0] = 0.0
        S[L.S_PROBE] = v.mass_kg * G / n
        nu[3] = 0.25 * float(v.spins[0])       # the lost rotor's own sense: beyond the attainable interval
    mode = 1 if n == 4 else 3
    mix = np.zeros((4, R))
    u = np.zeros(R)
    ex0 = S[L.S_ALLOC_EXACT]
    clock = time.perf_counter_ns
    ts = np.empty(calls, dtype=np.int64)
    for k in range(-200, calls):
        a = clock()
        allocate(S, c.P, mode, lam, nu[0], nu[1], nu[2], nu[3], mix, u)
        b = clock()
        if k >= 0:
            ts[k] = b - a
    return {"vehicle": name, "rotor_1_lost": lost, "median_ns": float(np.median(ts)),
            "p99_ns": float(np.percentile(ts, 99)), "exact_solver_calls": int(S[L.S_ALLOC_EXACT] - ex0)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=20000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = [case("px4_sih_quadx", False, args.calls)]
    for name in ("hexa_x", "octo_x"):
        rows += [case(name, False, args.calls), case(name, True, args.calls)]
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        for r in rows:
            print(f"{r['vehicle']:15s} rotor 1 lost: {str(r['rotor_1_lost']):5s} median {r['median_ns']:7.0f} ns "
                  f"p99 {r['p99_ns']:7.0f} ns  exact solver calls {r['exact_solver_calls']}")


if __name__ == "__main__":
    main()
