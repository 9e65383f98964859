"""Motor chatter vs wind rejection of the position disturbance estimator (docs/GAINS.md).

    python scripts/gains_chatter.py vehicles            # per vehicle: default vs low_chatter targets
    python scripts/gains_chatter.py front 5:1200 50:625 # (K_pred 1/s : Γ' 1/s²) pairs on the SIH quad
    python scripts/gains_chatter.py sources             # which term / which noise carries the chatter
    python scripts/gains_chatter.py steps               # per vehicle: 1 m North / Down steps, hover

`steps`: the README's vehicle table — derived gains, 1 m North and Down steps (2 % settle,
overshoot; baseline, as ``tests/test_gains.py``) and the 15 s hover (RMS, rotors at 0 N) of every
bundled vehicle.

`vehicles`: hover 15 s with default noise on each bundled quad, thrust-command std of baseline,
unified and hierarchical (`thrust_cmd_std_n`), `sat_low_frac`, RMS; and the thesis_rotor3_wind
post-event peak ratio. `front`: for each pair the targets K_pred and τ_d = K_pred / Γ' (so
Γ_d,pos = m² Γ'), the wind-step ratio and the hover std on the SIH quad.
"""

import sys
from dataclasses import replace

from pmrac_mav.config.controller import controller_from_dict, load_controller_config
from pmrac_mav.config.scenario import load_scenario
from pmrac_mav.config.vehicle import load_vehicle
from pmrac_mav.sim.runner import result_json, simulate

VEHICLES = ("px4_sih_quadx", "quad_0p5kg", "quad_2kg", "generic_250", "hexa_x", "octo_x")
ARCHS = ("baseline", "unified", "hierarchical")


def archs(vehicle):
    """The hierarchical allocation needs the quad's structure (n = 4)."""
    return ARCHS if vehicle.n_rotors == 4 else ARCHS[:2]


def hover(vehicle, cfg):
    sc = replace(load_scenario("hover"), vehicle=vehicle)
    return {a: result_json(simulate(sc, a, cfg, duration_s=15.0)) for a in archs(vehicle)}


def wind_ratio(cfg):
    sc = load_scenario("thesis_rotor3_wind")
    r = {a: result_json(simulate(sc, a, cfg))["post_event_peak_m"] for a in ARCHS}
    return r["baseline"] / r["hierarchical"], r["baseline"] / r["unified"]


def vehicles():
    for name in ("default", "low_chatter"):
        cfg = load_controller_config(name)
        for vn in VEHICLES:
            h = hover(load_vehicle(vn), cfg)
            std = [h[a]["thrust_cmd_std_n"] for a in h]
            print(f"{name:12} {vn:14} std {' / '.join(f'{x:.3f}' for x in std)} N ({'/'.join(h)}) "
                  f"({max(std[1:]) / std[0]:.2f}x)  at 0 N {max(j['sat_low_frac'] for j in h.values()):.3f}  "
                  f"RMS {max(j['pos_err_rms_m'] for j in h.values()) * 100:.2f} cm", flush=True)
        print(f"{name:12} thesis_rotor3_wind peak ratio hierarchical {wind_ratio(cfg)[0]:.3f} "
              f"unified {wind_ratio(cfg)[1]:.3f}", flush=True)


def steps():
    cfg = load_controller_config("default")
    for vn in VEHICLES:
        v = load_vehicle(vn)
        resp = [result_json(simulate(replace(load_scenario(s), vehicle=v), "baseline", cfg))["step_response"]
                for s in ("step_north", "step_down")]
        h = hover(v, cfg)
        step = "  ".join(f"{s}: settle {r['settle_2pct_s']:.2f} s overshoot {100 * r['overshoot_frac']:.1f} %"
                         for s, r in zip(("North", "Down"), resp))
        rms = " / ".join(f"{100 * j['pos_err_rms_m']:.2f}" for j in h.values())
        low = max(j["sat_low_frac"] for j in h.values())
        print(f"{vn:14} {step}  hover RMS {rms} cm ({'/'.join(h)})  at 0 N {low:.3f}", flush=True)


def front(pairs):
    v = load_vehicle("px4_sih_quadx")
    for p in pairs:
        k, g = (float(x) for x in p.split(":"))
        cfg = controller_from_dict({"targets": {"position_predictor_rad_s": [k, 5.0],
                                                "position_disturbance_time_s": [k / g, 1.0]}})
        h = hover(v, cfg)
        b, s = h["baseline"]["thrust_cmd_std_n"], h["hierarchical"]["thrust_cmd_std_n"]
        print(f"K_pred {k:g} Gamma' {g:g}: wind-step ratio {wind_ratio(cfg)[0]:.3f}, hover std {s:.4f} N "
              f"({s / b:.2f}x)", flush=True)


def sources():
    """Hover on the SIH quad, hierarchical: one law or one noise channel off at a time."""
    sc = load_scenario("hover")
    s = sc.sensors
    cases = [("none", {}, s),
             ("attitude K_pred 10", {"targets": {"attitude_predictor_rad_s": [10.0, 10.0]}}, s),
             ("attitude Γ_d = 0", {"adaptive": {"attitude": {"gamma_theta_d": [0.0, 0.0, 0.0]}}}, s),
             ("position Γ_d = 0", {"adaptive": {"position": {"gamma_theta_d": [0.0, 0.0, 0.0]}}}, s)]
    for ch in ("velocity", "rates", "attitude", "position"):
        cases.append((f"{ch} noise 0", {}, replace(s, **{ch: replace(getattr(s, ch), noise=0.0)})))
    for label, d, sens in cases:
        cfg = controller_from_dict(d)
        r = {a: result_json(simulate(replace(sc, sensors=sens), a, cfg, duration_s=15.0))["thrust_cmd_std_n"]
             for a in ("baseline", "hierarchical")}
        print(f"{label:22} hierarchical {r['hierarchical']:.4f} N  baseline {r['baseline']:.4f} N", flush=True)


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "vehicles":
        vehicles()
    elif len(sys.argv) >= 2 and sys.argv[1] == "steps":
        steps()
    elif len(sys.argv) >= 2 and sys.argv[1] == "sources":
        sources()
    elif len(sys.argv) >= 3 and sys.argv[1] == "front":
        front(sys.argv[2:])
    else:
        sys.exit(__doc__)
