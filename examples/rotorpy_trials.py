"""Seeded random trials of pmrac-mav's controllers inside RotorPy plants (``pip install -e '.[bench]'``).

A foreign plant for the adaptive layer: RotorPy's multirotor (its own rotor
speed dynamics, rotor drag / induced inflow, parasitic drag, optional wind)
flown through the library API (:class:`rotorpy_bridge.PmracRotorPyController`
is not used: here the controller is called once per RotorPy step, at the
plant's own rate).  A rotor's efficiency is imposed by scaling that rotor's
thrust between the controller and RotorPy (pip RotorPy has no such option).

Each trial: a random smooth 5 s trajectory (sum of two sinusoids per axis
from a seeded RNG, amplitude up to ``--amp`` m, ramped in over 1 s) from
hover, a random constant wind up to ``--wind`` m/s, and one of the fault
cases ``nominal`` / ``r80`` (one random rotor at 80 % from t = 1 s) /
``r50`` (at 50 %).  Control at ``--rate`` Hz (100: both loops on every
RotorPy step, as a plant stepping at 100 Hz would call them; 500: inner
loop every step, outer every 5th).  A crash: |position error| > 2 m, tilt >
80°, or a non-finite state.

    python examples/rotorpy_trials.py --trials 6 --rate 100 500

prints, per plant, rate and case, the crash count and the median / max RMSE
of each controller, and whether each adaptive controller met both bars
(no crash where the baseline flew; RMSE below the baseline's under a fault).
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rotorpy_bridge import FLIP, ROTORPY_G, vehicle_from_rotorpy  # noqa: E402

from pmrac_mav.controller import Controller  # noqa: E402

ARCHS = ("baseline", "unified", "hierarchical")
CASES = {"nominal": None, "r80": 0.8, "r50": 0.5}
FAULT_T_S = 1.0
AERO = True


def plants():
    """RotorPy quad presets: the AscTec Hummingbird, a heavier 0.83 kg variant of it, the PX4 SIH quad."""
    from rotorpy.vehicles.hummingbird_params import quad_params as hb
    from rotorpy.vehicles.px4_sihsim_quadx_params import quad_params as sih

    heavy = copy.deepcopy(hb)
    s = 0.83 / hb["mass"]
    heavy["mass"] = 0.83
    for k in ("Ixx", "Iyy", "Izz"):
        heavy[k] = hb[k] * s
    heavy["rotor_pos"] = {k: v * (0.166 / 0.17) for k, v in hb["rotor_pos"].items()}
    return {"hummingbird_0.5kg": hb, "hummingbird_0.83kg": heavy, "px4_sih_1kg": sih}


class Reference:
    """Random smooth trajectory: p(t) = r(t) Σ a sin(ω t + φ) - p(0), r a C¹ ramp over 1 s."""

    def __init__(self, rng, amp_m: float):
        self.a = rng.uniform(-amp_m, amp_m, size=(2, 3)) / 2.0
        self.a[:, 2] *= 0.5
        self.w = rng.uniform(0.6, 2.0, size=(2, 3))
        self.phi = rng.uniform(0.0, 2 * math.pi, size=(2, 3))

    def at(self, t):
        T = 1.0
        if t < T:
            x = t / T
            r, rd, rdd = 3 * x * x - 2 * x ** 3, (6 * x - 6 * x * x) / T, (6 - 12 * x) / T ** 2
        else:
            r, rd, rdd = 1.0, 0.0, 0.0
        ph = self.w * t + self.phi
        s = (self.a * (np.sin(ph) - np.sin(self.phi))).sum(axis=0)
        sd = (self.a * self.w * np.cos(ph)).sum(axis=0)
        sdd = (-self.a * self.w ** 2 * np.sin(ph)).sum(axis=0)
        return r * s, rd * s + r * sd, rdd * s + 2 * rd * sd + r * sdd


def trial(quad_params, arch, rate_hz, eff, rotor, ref, wind, duration_s=5.0, config=None):
    """One flight; returns (crashed, rmse_m, final λ̂ or None)."""
    from rotorpy.vehicles.multirotor import Multirotor

    veh = vehicle_from_rotorpy(quad_params)
    ctrl = Controller(veh, config, architecture=arch)
    hover_w = math.sqrt(quad_params["mass"] * ROTORPY_G / (4 * quad_params["k_eta"]))
    state = {"x": np.zeros(3), "v": np.zeros(3), "q": np.array([0.0, 0.0, 0.0, 1.0]), "w": np.zeros(3),
             "wind": np.array(wind, dtype=float), "rotor_speeds": np.full(4, hover_w)}
    plant = Multirotor(quad_params, initial_state=state, control_abstraction="cmd_motor_thrusts", aero=AERO)
    hover_t = quad_params["mass"] * ROTORPY_G / 4
    ctrl.start_in_hover(hover_t)
    dt = 1.0 / rate_hz
    outer_every = max(1, int(round(rate_hz / 100.0)))
    n = int(round(duration_s / dt))
    err2 = []
    scale = np.ones(4)
    for k in range(n):
        t = k * dt
        p_d, v_d, a_d = ref.at(t)
        qx, qy, qz, qw = state["q"]
        q_ned = np.array([qw, qx, -qy, -qz])
        if k % outer_every == 0:
            ctrl.set_reference(FLIP * p_d, FLIP * v_d, FLIP * a_d, 0.0)
            ctrl.update_outer(t, FLIP * state["x"], FLIP * state["v"], q_ned)
        thrust, _ = ctrl.update_inner(t, q_ned, FLIP * state["w"])
        if eff is not None and t >= FAULT_T_S:
            scale[rotor] = eff
        state = plant.step(state, {"cmd_motor_thrusts": thrust * scale}, dt)
        state["wind"] = np.array(wind, dtype=float)
        e = state["x"] - p_d
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (state["q"][0] ** 2 + state["q"][1] ** 2)))))
        if not np.all(np.isfinite(e)) or np.linalg.norm(e) > 2.0 or tilt > 80.0:
            return True, float("nan"), None
        err2.append(float(e @ e))
    lam = ctrl.estimates().lambda_hat if arch != "baseline" else None
    return False, math.sqrt(float(np.mean(err2))), lam


def run(trials: int, rates, amp_m: float, wind_max: float, seed: int, plant_names=None, out=print):
    """Fly every (plant, rate, case, trial, controller); returns the rows and prints the table."""
    rows = []
    for pname, qp in plants().items():
        if plant_names and pname not in plant_names:
            continue
        for rate in rates:
            for case, eff in CASES.items():
                rng = np.random.default_rng([seed, trials, int(rate)])
                res = {a: [] for a in ARCHS}
                for _ in range(trials):
                    ref = Reference(rng, amp_m)
                    wdir = rng.uniform(0, 2 * math.pi)
                    wind = rng.uniform(0, wind_max) * np.array([math.cos(wdir), math.sin(wdir), 0.0])
                    rotor = int(rng.integers(0, 4))
                    for a in ARCHS:
                        res[a].append(trial(qp, a, rate, eff, rotor, ref, wind))
                row = {"plant": pname, "rate_hz": rate, "case": case}
                for a in ARCHS:
                    crashed = [c for c, _, _ in res[a]]
                    rmse = [r for c, r, _ in res[a] if not c]
                    row[a] = {"crashes": int(sum(crashed)), "rmse_median": float(np.median(rmse)) if rmse else None,
                              "rmse_max": float(np.max(rmse)) if rmse else None}
                for a in ARCHS[1:]:
                    ok = True
                    for (cb, rb, _), (ca, ra, _) in zip(res["baseline"], res[a]):
                        if not cb and ca:
                            ok = False          # crashed where the baseline flew
                        if eff is not None and not cb and not ca and ra >= rb:
                            ok = False          # not more accurate under a fault
                    row[a]["meets_bar"] = ok
                rows.append(row)
                out(_fmt_row(row))
    return rows


def _fmt_row(r):
    def cell(a):
        c = r[a]
        med = "-" if c["rmse_median"] is None else f"{c['rmse_median']:.4f}"
        mx = "-" if c["rmse_max"] is None else f"{c['rmse_max']:.4f}"
        bar = "" if a == "baseline" else (" ok" if c["meets_bar"] else " FAIL")
        return f"{c['crashes']} crashed, RMSE med {med} max {mx}{bar}"
    return (f"| {r['plant']} | {r['rate_hz']:.0f} Hz | {r['case']} | " + " | ".join(cell(a) for a in ARCHS) + " |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=6)
    ap.add_argument("--rate", type=float, nargs="+", default=[100.0, 500.0])
    ap.add_argument("--amp", type=float, default=1.5, help="trajectory amplitude per axis (m)")
    ap.add_argument("--wind", type=float, default=2.0, help="largest constant wind speed (m/s)")
    ap.add_argument("--seed", type=int, default=12)
    ap.add_argument("--plant", nargs="*", help="only these plants")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    print("| plant | control | case | " + " | ".join(ARCHS) + " |")
    print("|---|---|---|" + "---|" * len(ARCHS))
    rows = run(args.trials, args.rate, args.amp, args.wind, args.seed, args.plant)
    bad = [r for r in rows for a in ARCHS[1:] if not r[a]["meets_bar"]]
    print(f"{args.trials} trials per row, {time.perf_counter() - t0:.0f} s; rows failing a bar: {len(bad)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
