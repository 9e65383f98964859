"""Why the 0.5 kg quad flies `small_quad_rotor2_0p8` worse with derived gains, and what would recover it.

    python scripts/small_quad_gains.py [SCENARIO]   # default configs/scenarios/edge/small_quad_rotor2_0p8.toml

For each gain set: the scenario's post-event peak (baseline / unified / hierarchical), the 15 s
hover thrust-command std (baseline / adaptive) and the fraction of hover steps with a rotor at 0 N,
and the baseline's 1 m North / Down steps (2 % settle, overshoot) on the scenario's vehicle.
The sets: the default derivation; the SIH quad's absolute gains (what the vehicle flew before the
derivation); and the derivation with the inner loops time-scaled to the motor, k = τ_ref / τ_m
(τ_ref the SIH quad's 0.05 s): rate loop only, rate + its integral, rate at the motor-pole cap,
and velocity + attitude + rate (the position loop absolute).  docs/ADAPTIVE_EDGES.md has the table.
"""

import sys
from dataclasses import replace
from pathlib import Path

from pmrac_mav.config.controller import GainTargets, controller_from_dict, load_controller_config
from pmrac_mav.config.scenario import load_scenario
from pmrac_mav.config.vehicle import load_vehicle
from pmrac_mav.model.gains import resolve
from pmrac_mav.sim.runner import result_json, simulate

ROOT = Path(__file__).resolve().parents[1]
ARCHS = ("baseline", "unified", "hierarchical")


def gain_sets(vehicle):
    t = GainTargets()
    ref = load_vehicle("px4_sih_quadx")
    k = ref.motor_tau_s / vehicle.motor_tau_s
    cap = t.rate_motor_limit / vehicle.motor_tau_s  # the derivation's cap: crossover at the motor pole
    sih = resolve(ref, load_controller_config("default"))  # the tuned SIH quad gains (derived = tuned there)

    def sc(x, f):
        return [f * v for v in x]

    rate = sc(t.rate_bandwidth_rad_s, k)
    return {
        "derived (default)": {},
        "SIH absolute attitude gains": {"attitude": {"kw": list(sih.attitude.kw), "kiw": list(sih.attitude.kiw),
                                                     "integrator_limit_n_m": list(sih.attitude.integrator_limit_n_m)}},
        "SIH absolute gains (position + attitude)": {
            "attitude": {"kw": list(sih.attitude.kw), "kiw": list(sih.attitude.kiw),
                         "integrator_limit_n_m": list(sih.attitude.integrator_limit_n_m)},
            "position": {"kv": list(sih.position.kv), "kiv": list(sih.position.kiv),
                         "integrator_limit_n": list(sih.position.integrator_limit_n)}},
        f"rate x {k:.3g} (w_w tau_m as SIH)": {"targets": {"rate_bandwidth_rad_s": rate}},
        f"rate + T_iw x {k:.3g}": {"targets": {"rate_bandwidth_rad_s": rate,
                                               "rate_integral_time_s": sc(t.rate_integral_time_s, 1 / k)}},
        "rate at the motor pole (w_w tau_m = 1)": {
            "targets": {"rate_bandwidth_rad_s": sc(t.rate_bandwidth_rad_s, cap / t.rate_bandwidth_rad_s[0]),
                        "rate_integral_time_s": sc(t.rate_integral_time_s, t.rate_bandwidth_rad_s[0] / cap)}},
        f"velocity + attitude + rate x {k:.3g}": {"targets": {
            "velocity_bandwidth_rad_s": sc(t.velocity_bandwidth_rad_s, k),
            "velocity_integral_time_s": sc(t.velocity_integral_time_s, 1 / k),
            "attitude_bandwidth_rad_s": sc(t.attitude_bandwidth_rad_s, k),
            "rate_bandwidth_rad_s": rate, "rate_integral_time_s": sc(t.rate_integral_time_s, 1 / k)}},
    }


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    path = argv[0] if argv else ROOT / "configs" / "scenarios" / "edge" / "small_quad_rotor2_0p8.toml"
    sc = load_scenario(path)
    v = sc.vehicle
    hover = replace(load_scenario("hover"), vehicle=v)
    print(f"{sc.name}: vehicle {v.name}, tau_m {v.motor_tau_s} s")
    print("| gains | peak baseline / unified / hierarchical (m) | hover thrust std baseline / adaptive (N) "
          "| at 0 N | North step settle / overshoot | Down step |")
    print("|---|---|---|---|---|---|")
    for name, d in gain_sets(v).items():
        cfg = controller_from_dict(d)
        peak = [result_json(simulate(sc, a, cfg))["post_event_peak_m"] for a in ARCHS]
        h = {a: result_json(simulate(hover, a, cfg, duration_s=15.0)) for a in ARCHS}
        steps = [result_json(simulate(replace(load_scenario(s), vehicle=v), "baseline", cfg))["step_response"]
                 for s in ("step_north", "step_down")]
        st = " | ".join(f"{r['settle_2pct_s']:.2f} s / {100 * r['overshoot_frac']:.1f} %" for r in steps)
        print(f"| {name} | {' / '.join(f'{p:.4f}' for p in peak)} | {h['baseline']['thrust_cmd_std_n']:.3f} / "
              f"{max(h[a]['thrust_cmd_std_n'] for a in ARCHS[1:]):.3f} | "
              f"{max(j['sat_low_frac'] for j in h.values()):.3f} | {st} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
