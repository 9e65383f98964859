"""Windowed statistics of a flight log: drift checks for long flights.

    python scripts/log_stats.py LOG [--window 0:60 --window 300:600 ...]

prints, per time window, min / max / mean of diag(Λ̂) per rotor and mean / std of θ̂_d,pos
(N, NED), and the position error RMS and peak. LOG is a `pmrac-mav sim --log` file (.csv/.npz).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from pmrac_mav.sim.log import FlightLog


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("--window", action="append", metavar="T0:T1",
                    help="time window in s (repeatable; default: the whole flight)")
    args = ap.parse_args(argv)
    log = FlightLog.load(args.log)
    t = log.t
    windows = args.window or [f"{t[0]}:{t[-1] + 1e-9}"]
    lam = log.cols("lambda_hat", ("1", "2", "3", "4"))
    thd = log.cols("theta_d_pos")
    err = np.linalg.norm(log.cols("pos") - log.cols("ref"), axis=1)
    for w in windows:
        a, b = (float(x) for x in w.split(":"))
        m = (t >= a) & (t < b)
        if not m.any():
            print(f"{w}: no samples", file=sys.stderr)
            return 2
        print(f"{a:g}-{b:g} s: lambda_hat min {lam[m].min():.3f} max {lam[m].max():.3f} "
              f"mean {np.round(lam[m].mean(axis=0), 3).tolist()}; theta_d_pos mean "
              f"{np.round(thd[m].mean(axis=0), 2).tolist()} std {np.round(thd[m].std(axis=0), 2).tolist()} N; "
              f"error RMS {np.sqrt(np.mean(err[m] ** 2)):.4f} m peak {err[m].max():.4f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
