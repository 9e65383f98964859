"""``pmrac-mav gains`` and ``pmrac-mav vehicle from-px4``: the vehicle-side subcommands.

``gains VEHICLE [--config FILE] [--json]`` prints every vehicle-dependent gain
with its origin — ``derived (…)`` from the targets (docs/GAINS.md) or
``controller file`` — and the closed-loop figures of the set.
``vehicle from-px4 FILE.params --mass KG --inertia IXX IYY IZZ [--out FILE]``
writes a validated vehicle TOML from a PX4 / QGroundControl parameter file.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from .config.schema import ConfigError


def _fmt(v) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, float):
        return f"{v:.5g}"
    return str(v)


def cmd_gains(args) -> int:
    from .config.controller import load_controller_config
    from .config.vehicle import load_vehicle
    from .model.gains import gains_report

    vehicle = load_vehicle(args.vehicle)
    cfg = load_controller_config(args.config)
    if not (args.outer_hz > 0 and args.inner_hz > 0 and args.velocity_noise >= 0):
        raise ConfigError("<command line>", "--outer-hz/--inner-hz/--velocity-noise", "must be > 0 (noise >= 0)")
    rep = gains_report(vehicle, cfg, velocity_noise_m_s=args.velocity_noise, outer_hz=args.outer_hz,
                       inner_hz=args.inner_hz)
    if args.json:
        print(json.dumps(rep, ensure_ascii=False))
        return 0
    print(f"gains for {vehicle.name} ({vehicle.n_rotors} rotors, {vehicle.mass_kg:g} kg), "
          f"controller {args.config or 'default'}")
    w = max(len(g["key"]) for g in rep["gains"])
    for g in rep["gains"]:
        print(f"  {g['key']:<{w}}  {_fmt(g['value']):<34} {g['unit']:<11} {g['origin']}")
    f = rep["figures"]
    print("closed-loop figures (N/E/D; roll/pitch/yaw):")
    for key in ("hover_throttle", "torque_authority_n_m", "position_natural_frequency_rad_s", "position_damping",
                "rate_bandwidth_rad_s", "rate_bandwidth_x_tau_m", "disturbance_estimator_frequency_rad_s",
                "disturbance_estimator_damping", "disturbance_time_constant_s", "disturbance_estimate_noise_n"):
        print(f"  {key:<40} {_fmt(f[key])}")
    if f["quiet_disturbance_estimator"]:
        print(f"  {'quiet_disturbance_estimator':<40} " + ", ".join(f"{k} {_fmt(v)}" for k, v in
                                                                   f["quiet_disturbance_estimator"].items()))
    for note in f["notes"]:
        print(f"  note: {note}")
    return 0


def cmd_from_px4(args) -> int:
    from .config.schema import load_toml
    from .config.vehicle import vehicle_from_dict
    from .model.px4_params import read_params, to_toml, vehicle_from_params

    params = read_params(args.params)
    imp = vehicle_from_params(params, mass_kg=args.mass, inertia_kg_m2=args.inertia, file=args.params,
                              name=args.name, thrust_max_n=args.thrust_max, motor_tau_s=args.motor_tau)
    text = to_toml(imp, args.params)
    # validate exactly what is written: parse the text back through the vehicle schema
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d) / "vehicle.toml"
        tmp.write_text(text, encoding="utf-8")
        vehicle_from_dict(load_toml(tmp), file=args.out or "<output>")
    if args.out:
        out = Path(args.out)
        if out.exists() and not args.force:
            raise ConfigError(out, "<file>", "exists; pass --force to overwrite")
        out.write_text(text, encoding="utf-8")
        print(f"wrote {out} ({len(imp.rotors)} rotors, T_max {imp.values['thrust_max_n']:.4g} N)", file=sys.stderr)
    else:
        sys.stdout.write(text)
    for note in imp.notes:
        print(f"note: {note}", file=sys.stderr)
    return 0


def add_subcommands(sub) -> None:
    g = sub.add_parser("gains", help="the gains of a vehicle with each value's origin (derived or file)")
    g.add_argument("vehicle", help="vehicle: a bundled name (px4_sih_quadx, ...) or a TOML file")
    g.add_argument("--config", metavar="FILE", help="controller TOML (default: the built-in targets)")
    g.add_argument("--json", action="store_true", help="print one JSON object")
    g.add_argument("--outer-hz", type=float, default=100.0, help="position loop rate for the figures (100)")
    g.add_argument("--inner-hz", type=float, default=500.0, help="attitude loop rate for the figures (500)")
    g.add_argument("--velocity-noise", type=float, default=0.01, metavar="M_S",
                   help="white velocity noise (1 sigma) for the disturbance-estimate noise figure (0.01)")
    g.set_defaults(func=cmd_gains)

    v = sub.add_parser("vehicle", help="vehicle files: from-px4 (import a PX4 parameter file)")
    what = v.add_subparsers(dest="what", metavar="WHAT")
    what.required = True
    f = what.add_parser("from-px4", help="a vehicle TOML from a QGroundControl/PX4 .params file")
    f.add_argument("params", help="the .params file (QGroundControl 'Save to file', MAVProxy 'param save')")
    f.add_argument("--mass", type=float, required=True, metavar="KG", help="take-off mass (kg)")
    f.add_argument("--inertia", type=float, nargs=3, required=True, metavar=("IXX", "IYY", "IZZ"),
                   help="principal inertia (kg m^2, FRD)")
    f.add_argument("--out", metavar="FILE", help="write the vehicle TOML here (default: stdout)")
    f.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    f.add_argument("--name", help="vehicle name (default: the file's stem)")
    f.add_argument("--thrust-max", type=float, metavar="N", help="rotor thrust limit (N), if the file has no "
                   "SIH_T_MAX; MPC_THR_HOVER then cross-checks it")
    f.add_argument("--motor-tau", type=float, metavar="S", help="motor time constant (s), if the file has "
                   "no SIH_T_TAU")
    f.set_defaults(func=cmd_from_px4)
