"""``pmrac-mav``: one console script, one subcommand per job (INTERFACES §4).

Each subcommand maps onto a library function; bad input (a malformed file, a
value out of range) ends with a one-line ``pmrac-mav: error: ...`` on stderr
and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from .config.controller import ARCHITECTURES, PARAMETRISATIONS
from .config.schema import ConfigError

EXIT_OK = 0
EXIT_FAIL = 1
EXIT_USAGE = 2
DEFAULT_ADAPTIVE = ("unified", "hierarchical")
SCALAR_METRICS = ("pos_err_peak_m", "pos_err_rms_m", "post_event_peak_m", "settle_s",
                  "motor_saturation_frac")


class CliError(Exception):
    """A user-facing error: printed on one line, exit status 2."""


# ----------------------------------------------------------------- helpers
def _load(scenario_path: str, controller_path: str | None, parametrisation: str | None,
          seed: int | None = None):
    from dataclasses import replace

    from .config.controller import load_controller_config
    from .config.scenario import load_scenario

    sc = load_scenario(scenario_path)
    if seed is not None:
        if seed < 0:
            raise CliError(f"--seed must be >= 0, got {seed}")
        sc = replace(sc, seed=seed)
    cfg = load_controller_config(controller_path if controller_path else sc.controller_path)
    if parametrisation:
        cfg = replace(cfg, adaptive=replace(cfg.adaptive, parametrisation=parametrisation))
    return sc, cfg


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


def _summary(j: dict) -> str:
    rows = [
        ("scenario", j["scenario"]), ("controller", j["controller"]),
        ("simulated", f"{j['duration_s']:.1f} s in {j['wall_s']:.2f} s wall ({j['realtime_factor']:.0f}x real time)"),
        ("crashed", _fmt(j["crashed"]) + (f" ({j['crash_reason']})" if j["crashed"] else "")),
        ("position error peak", f"{_fmt(j['pos_err_peak_m'])} m  (N, E, D: {_fmt(j['pos_err_peak_ned_m'])} m)"),
        ("position error RMS", f"{_fmt(j['pos_err_rms_m'])} m"),
        ("peak after first event", f"{_fmt(j['post_event_peak_m'])} m"),
        ("settled (<0.1 m) after last event", f"{_fmt(j['settle_s'])} s"),
        ("motor saturation", f"{100 * j['motor_saturation_frac']:.1f} % of airborne inner steps"),
        ("true efficiency, final", _fmt(j["lambda_true_final"])),
        ("estimated diag(Λ̂), final", _fmt(j["lambda_hat_final"])),
        ("max |λ̂ - λ| from 5 s after the last event", _fmt(j["lambda_err_max_after_5s"])),
        ("θ̂_d,pos final (N, NED)", _fmt(j["theta_d_pos_hat_final_n"])),
    ]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


def _event_times(sc) -> list[float]:
    return sorted({e.t_s for e in sc.events})


# --------------------------------------------------------------- commands
def _check_output_paths(log: str | None = None, plot_dir: str | None = None) -> None:
    """Fail before flying, not after, when an output cannot be written."""
    try:
        if log:
            p = Path(log)
            if p.suffix not in (".csv", ".npz"):
                raise CliError(f"{log}: the log must end in .csv or .npz")
            p.parent.mkdir(parents=True, exist_ok=True)
            with p.open("a"):
                pass
        if plot_dir:
            Path(plot_dir).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"cannot write {exc.filename}: {exc.strerror}") from None


def cmd_sim(args) -> int:
    from .sim.plot import plot_flight
    from .sim.runner import result_json, simulate

    _check_output_paths(args.log, args.plot)
    sc, cfg = _load(args.scenario, args.config, args.parametrisation, args.seed)
    res = simulate(sc, args.controller, cfg, duration_s=args.duration)
    j = result_json(res)
    if args.log:
        p = res.log.save(args.log)
        j["log"] = str(p)
    if args.plot:
        j["plots"] = [str(p) for p in plot_flight(res.log, args.plot, _event_times(sc))]
    if args.json:
        print(json.dumps(j))
    else:
        print(_summary(j))
        for k in ("log", "plots"):
            if k in j:
                print(f"{k}: {_fmt(j[k])}")
    return EXIT_FAIL if (args.fail_on_crash and res.crashed) else EXIT_OK


def compare(scenario_path, adaptive=DEFAULT_ADAPTIVE, controller_path=None, parametrisation=None,
            seed=None, duration_s=None):
    """Run the baseline and each adaptive architecture; returns ({arch: json}, {arch: SimResult}, scenario)."""
    from .sim.runner import result_json, simulate

    sc, cfg = _load(scenario_path, controller_path, parametrisation, seed)
    results = {}
    out = {}
    for arch in ("baseline", *adaptive):
        r = simulate(sc, arch, cfg, duration_s=duration_s)
        results[arch] = r
        out[arch] = result_json(r)
    return out, results, sc


def compare_table(out: dict) -> str:
    archs = list(out)
    base = out["baseline"]
    head = ["metric"] + archs + [f"{a}/baseline" for a in archs if a != "baseline"]
    rows = []
    for m in SCALAR_METRICS + ("crashed",):
        row = [m] + [_fmt(out[a][m]) for a in archs]
        for a in archs:
            if a == "baseline":
                continue
            b, v = base[m], out[a][m]
            if isinstance(b, bool) or b is None or v is None or isinstance(v, bool) or b == 0:
                row.append("-")
            else:
                row.append(f"{v / b:.2f}")
        rows.append(row)
    for m in ("lambda_true_final", "lambda_hat_final", "lambda_err_max_after_5s", "theta_d_pos_hat_final_n"):
        rows.append([m] + [_fmt(out[a][m]) for a in archs] + ["" for a in archs if a != "baseline"])
    widths = [max(len(str(r[i])) for r in [head] + rows) for i in range(len(head))]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(head, widths))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(str(c).ljust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join(lines)


def compare_markdown(name: str, out: dict) -> str:
    """Rows of the README results table: one per controller."""
    base = out["baseline"]
    lines = []
    for arch, j in out.items():
        def ratio(m):
            b, v = base[m], j[m]
            if arch == "baseline" or b in (None, 0) or v is None:
                return ""
            return f" ({v / b:.2f}×)"
        lines.append(
            f"| {name} | {arch} | {_fmt(j['post_event_peak_m'])}{ratio('post_event_peak_m')} "
            f"| {_fmt(j['pos_err_rms_m'])}{ratio('pos_err_rms_m')} | {_fmt(j['settle_s'])} "
            f"| {_fmt(j['lambda_hat_final'])} | {_fmt(j['lambda_err_max_after_5s'])} "
            f"| {_fmt(j['theta_d_pos_hat_final_n'])} "
            f"| {100 * j['motor_saturation_frac']:.1f} % | {_fmt(j['crashed'])} |")
    return "\n".join(lines)


def cmd_compare(args) -> int:
    from .sim.plot import plot_compare

    adaptive = tuple(args.adaptive) if args.adaptive else DEFAULT_ADAPTIVE
    _check_output_paths(plot_dir=args.plot)
    out, results, sc = compare(args.scenario, adaptive, args.config, args.parametrisation, args.seed,
                               args.duration)
    if args.json:
        print(json.dumps(out))
    elif args.markdown:
        print(compare_markdown(sc.name, out))
    else:
        print(f"scenario {sc.name}: {sc.description}".rstrip(": "))
        print(compare_table(out))
    if args.plot:
        files = plot_compare({a: r.log for a, r in results.items()}, args.plot, _event_times(sc), sc.name)
        if not args.json:
            print("plots: " + ", ".join(str(f) for f in files))
    return EXIT_OK


def cmd_plot(args) -> int:
    from .sim.log import FlightLog
    from .sim.plot import plot_flight

    path = Path(args.log)
    if not path.is_file():
        raise CliError(f"{path}: no such log file")
    try:
        log = FlightLog.load(path)
    except (ValueError, KeyError, OSError) as exc:
        raise CliError(f"{path}: not a pmrac-mav flight log ({exc})") from None
    missing = [c for c in ("t_s", "pos_n", "ref_n") if c not in log.columns]
    if missing:
        raise CliError(f"{path}: not a pmrac-mav flight log (missing columns {', '.join(missing)})")
    _check_output_paths(plot_dir=args.out)
    for f in plot_flight(log, args.out):
        print(f)
    return EXIT_OK


# ------------------------------------------------------------------ parser
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="pmrac-mav",
        description="Quadrotor P-MRAC flight controller with adaptive control allocation, "
                    "and a PX4-like SITL.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    def common(sp):
        sp.add_argument("scenario", help="scenario TOML file (configs/scenarios/...)")
        sp.add_argument("--config", metavar="FILE", help="controller gains TOML (default: the scenario's, "
                        "else the built-in tuned defaults)")
        sp.add_argument("--parametrisation", choices=PARAMETRISATIONS,
                        help="attitude effectiveness parametrisation (default: from the config, symmetric)")
        sp.add_argument("--seed", type=int, help="override the scenario's RNG seed")
        sp.add_argument("--duration", type=float, metavar="S", help="simulate only the first S seconds")
        sp.add_argument("--json", action="store_true", help="print one JSON object")
        sp.add_argument("--plot", metavar="DIR", help="write PNG figures to DIR")

    s = sub.add_parser("sim", help="in-process closed-loop flight of a scenario (no network)")
    common(s)
    s.add_argument("--controller", choices=ARCHITECTURES, default="hierarchical",
                   help="controller architecture (default: hierarchical)")
    s.add_argument("--log", metavar="FILE", help="write the flight log (.csv or .npz)")
    s.add_argument("--fail-on-crash", action="store_true", help="exit status 1 if the vehicle crashed")
    s.set_defaults(func=cmd_sim)

    c = sub.add_parser("compare", help="baseline vs adaptive on one scenario: metrics table and ratios")
    common(c)
    c.add_argument("--adaptive", nargs="+", choices=("unified", "hierarchical"),
                   help="adaptive architectures to run (default: unified hierarchical)")
    c.add_argument("--markdown", action="store_true", help="print rows of the README results table")
    c.set_defaults(func=cmd_compare)

    pl = sub.add_parser("plot", help="figures from a flight log")
    pl.add_argument("log", help="flight log written by 'sim --log' (.csv or .npz)")
    pl.add_argument("-o", "--out", required=True, metavar="DIR", help="output directory")
    pl.set_defaults(func=cmd_plot)

    try:
        from .bench import add_subcommand as add_bench
    except ImportError:
        add_bench = None
    if add_bench is not None:
        add_bench(sub)
    from .campaign.cli import add_subcommand as add_campaign

    add_campaign(sub)
    try:
        from .runtime.cli import add_subcommands as add_runtime
    except ImportError:
        add_runtime = None
    if add_runtime is not None:
        add_runtime(sub)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ConfigError, CliError) as exc:
        print(f"pmrac-mav: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ValueError as exc:  # e.g. ControllerError: a controller that cannot be built
        print(f"pmrac-mav: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:  # an output that became unwritable mid-run, a vanished input file
        print(f"pmrac-mav: error: {exc}", file=sys.stderr)
        return EXIT_FAIL
    except KeyboardInterrupt:
        print("pmrac-mav: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
