"""``pmrac-mav``: one console script, one subcommand per job (INTERFACES §4).

Each subcommand maps onto a library function; bad input (a malformed file, a
value out of range) ends with a one-line ``pmrac-mav: error: ...`` on stderr
and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

from . import __version__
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
          seed: int | None = None, duration_s: float | None = None):
    from dataclasses import replace

    from .config.controller import load_controller_config
    from .config.scenario import load_scenario

    sc = load_scenario(scenario_path)
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise CliError(f"duration must be > 0 s, got {duration_s!r}")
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


def _event_marks(sc) -> list[tuple[float, str]]:
    from .sim.plot import event_marks

    return event_marks(sc.events)


def _figure_meta(sc) -> dict:
    """Log metadata the figures use later (`plot LOG`): thrust limit, drag, payload timeline."""
    v = sc.vehicle
    payload = " ".join(f"{e.t_s:g}:{e.mass_kg:g}" for e in sc.events if e.type == "payload")
    meta = {"thrust_max_n": f"{v.thrust_max_n:g}",
            "drag_lin_n_s_m": " ".join(f"{d:g}" for d in v.drag_lin_n_s_m),
            "pmrac_mav_version": __version__,
            "events": json.dumps([[t, text] for t, text in _event_marks(sc)], ensure_ascii=False)}
    if payload:
        meta["payload_kg"] = payload
    return meta


def _progress(args):
    """A one-line progress printer on stderr (silent with ``--quiet``)."""
    if getattr(args, "quiet", False):
        return lambda text: None
    return lambda text: print(f"pmrac-mav {args.command}: {text}", file=sys.stderr, flush=True)


def warm_kernels(sc, cfg, architecture: str = "hierarchical", say=None) -> float:
    """Load (or, on the first run after a change, compile) the closed-loop kernels before timing.

    Flies the first 0.1 s of ``sc`` once, so the real-time factor of the runs
    that follow excludes compile and cache-load time. Says "compiling kernels"
    when the on-disk cache does not hold them yet; returns the seconds spent.
    """
    from .jit import is_cached
    from .sim.runner import closed_loop, simulate

    say = say or (lambda text: None)
    cold = not is_cached(closed_loop)
    if cold:
        say("compiling kernels (first run only, typically 15-60 s)")
    t0 = time.perf_counter()
    simulate(sc, architecture, cfg, duration_s=min(0.1, sc.duration_s))
    dt = time.perf_counter() - t0
    if cold:
        say(f"kernels compiled in {dt:.1f} s (cached for later runs)")
    return dt


# --------------------------------------------------------------- commands
def _check_output_paths(log: str | None = None, plot_dir: str | None = None) -> None:
    """Fail before flying, not after, when an output cannot be written."""
    try:
        if log:
            p = Path(log)
            if p.suffix not in (".csv", ".npz", ".ulg"):
                raise CliError(f"{log}: the log must end in .csv, .npz or .ulg")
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
    sc, cfg = _load(args.scenario, args.config, args.parametrisation, args.seed, args.duration)
    say = _progress(args)
    warm_kernels(sc, cfg, args.controller, say)
    res = simulate(sc, args.controller, cfg, duration_s=args.duration)
    j = result_json(res)
    res.log.meta.update(_figure_meta(sc))
    if args.log:
        p = res.log.save(args.log)
        j["log"] = str(p)
    if args.plot:
        j["plots"] = [str(p) for p in plot_flight(res.log, args.plot, _event_marks(sc))]
    if args.json:
        print(json.dumps(j))
    else:
        print(_summary(j))
        for k in ("log", "plots"):
            if k in j:
                print(f"{k}: {_fmt(j[k])}")
    return EXIT_FAIL if (args.fail_on_crash and res.crashed) else EXIT_OK


def compare(scenario_path, adaptive=DEFAULT_ADAPTIVE, controller_path=None, parametrisation=None,
            seed=None, duration_s=None, say=None, reference_run=True):
    """Run the baseline and each adaptive architecture; returns ({arch: json}, {arch: SimResult}, scenario).

    ``say`` (optional) receives one progress line per finished run.  With
    ``reference_run`` each architecture also flies the scenario without its
    events (same seed): ``event_deviation_m`` is the peak of the difference
    of the two position-error histories after the first event (what the
    events cost, not what the manoeuvre costs).
    """
    from dataclasses import replace

    from .sim.metrics import event_deviation
    from .sim.runner import result_json, simulate

    sc, cfg = _load(scenario_path, controller_path, parametrisation, seed, duration_s)
    say = say or (lambda text: None)
    if tuple(adaptive) == DEFAULT_ADAPTIVE and sc.vehicle.n_rotors != 4:
        # hierarchical allocation is defined for a quad-X only (docs/ADAPTIVE_EDGES.md, "n rotors")
        adaptive = tuple(a for a in adaptive if a != "hierarchical")
    warm_kernels(sc, cfg, adaptive[0] if adaptive else "baseline", say)
    results = {}
    out = {}
    t_ev = min((e.t_s for e in sc.events), default=None)
    archs = ("baseline", *adaptive)
    walls = []
    for i, arch in enumerate(archs, 1):
        r = simulate(sc, arch, cfg, duration_s=duration_s)
        results[arch] = r
        out[arch] = result_json(r)
        dev = None
        if reference_run and sc.events:
            r0 = simulate(replace(sc, events=()), arch, cfg, duration_s=duration_s)
            dev = event_deviation(r.log, r0.log, t_ev)
        out[arch]["event_deviation_m"] = dev
        walls.append(r.wall_s)
        sim_s = out[arch]["duration_s"]
        rtf = out[arch]["realtime_factor"]
        eta = (len(archs) - i) * sum(walls) / len(walls)
        say(f"[{i}/{len(archs)}] {arch}: {sim_s:.1f} s simulated in {r.wall_s:.2f} s"
            + (f" ({rtf:.0f}x real time)" if rtf else "") + (f", ETA {eta:.0f} s" if i < len(archs) and eta >= 1.0 else ""))
    return out, results, sc


def compare_suite(path, adaptive=DEFAULT_ADAPTIVE, controller_path=None, parametrisation=None,
                  seed=None, duration_s=None, say=None):
    """:func:`compare` on every ``*.toml`` scenario of a directory (sorted); {name: out}."""
    files = sorted(Path(path).glob("*.toml"))
    if not files:
        raise CliError(f"{path}: no scenario files (*.toml) in this directory")
    suite = {}
    say = say or (lambda text: None)
    for k, f in enumerate(files, 1):
        say(f"scenario {k}/{len(files)}: {f.stem}")
        out, _, sc = compare(str(f), adaptive, controller_path, parametrisation, seed, duration_s)
        suite[sc.name] = {"description": sc.description, "results": out}
    return suite


def _crash_text(j) -> str:
    if not j["crashed"]:
        return "no"
    return f"{j['crash_reason']} at {j['crash_t_s']:.2f} s"


def compare_table(out: dict) -> str:
    archs = list(out)
    base = out["baseline"]
    head = ["metric"] + archs + [f"{a}/baseline" for a in archs if a != "baseline"]
    rows = []
    for m in SCALAR_METRICS + ("event_deviation_m", "thrust_cmd_std_n", "sat_low_frac", "sat_high_frac",
                               "tilt_limited_frac"):
        row = [m] + [_fmt(out[a].get(m)) for a in archs]
        for a in archs:
            if a == "baseline":
                continue
            b, v = base.get(m), out[a].get(m)
            if isinstance(b, bool) or b is None or v is None or isinstance(v, bool) or b == 0:
                row.append("-")
            else:
                row.append(f"{v / b:.2f}")
        rows.append(row)
    rows.append(["crashed"] + [_crash_text(out[a]) for a in archs] + ["" for a in archs if a != "baseline"])
    for m in ("lambda_true_final", "lambda_hat_mean10", "collective_hat_mean10", "pattern_hat_mean10",
              "lambda_err_max_after_5s", "theta_d_pos_mean10_n"):
        rows.append([m] + [_fmt(out[a].get(m)) for a in archs] + ["" for a in archs if a != "baseline"])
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
            f"| {_fmt(j['lambda_hat_mean10'])} | {_fmt(j['lambda_err_max_after_5s'])} "
            f"| {_fmt(j['theta_d_pos_mean10_n'])} "
            f"| {100 * j['motor_saturation_frac']:.1f} % | {_crash_text(j)} |")
    return "\n".join(lines)


SUITE_MD_HEAD = ("| scenario | controller | peak (m) | RMS (m) | event deviation (m) | thrust cmd std (N) "
                 "| at 0 N | collective (10 s) | pattern (10 s) | crashed |\n"
                 "|---|---|---|---|---|---|---|---|---|---|")


def compare_suite_markdown(suite: dict) -> str:
    """The README table of a scenario suite: baseline vs each adaptive architecture."""
    lines = [SUITE_MD_HEAD]
    for name, entry in suite.items():
        out = entry["results"]
        base = out["baseline"]
        for arch, j in out.items():
            def r(m):
                b, v = base.get(m), j.get(m)
                if arch == "baseline" or not b or v is None or base["crashed"] or j["crashed"]:
                    return ""
                return f" ({v / b:.2f}×)"
            pat = j.get("pattern_hat_mean10")
            lines.append(
                f"| {name} | {arch} | {_fmt(j['pos_err_peak_m'])}{r('pos_err_peak_m')} "
                f"| {_fmt(j['pos_err_rms_m'])}{r('pos_err_rms_m')} "
                f"| {_fmt(j.get('event_deviation_m'))}{r('event_deviation_m')} "
                f"| {_fmt(j['thrust_cmd_std_n'])} | {100 * j['sat_low_frac']:.1f} % "
                f"| {_fmt(j.get('collective_hat_mean10'))} "
                f"| {_fmt([round(x, 3) for x in pat]) if pat else '-'} | {_crash_text(j)} |")
    return "\n".join(lines)


def cmd_compare(args) -> int:
    from .sim.plot import plot_compare

    adaptive = tuple(args.adaptive) if args.adaptive else DEFAULT_ADAPTIVE
    _check_output_paths(plot_dir=args.plot)
    if Path(args.scenario).is_dir():
        if args.plot:
            raise CliError("--plot takes one scenario file, not a directory")
        suite = compare_suite(args.scenario, adaptive, args.config, args.parametrisation, args.seed,
                              args.duration, say=_progress(args))
        if args.json:
            print(json.dumps(suite))
        elif args.markdown:
            print(compare_suite_markdown(suite))
        else:
            for name, entry in suite.items():
                print(f"scenario {name}: {entry['description']}".rstrip(": "))
                print(compare_table(entry["results"]))
                print()
        return EXIT_OK
    out, results, sc = compare(args.scenario, adaptive, args.config, args.parametrisation, args.seed,
                               args.duration, say=_progress(args))
    if args.json:
        print(json.dumps(out))
    elif args.markdown:
        print(compare_markdown(sc.name, out))
    else:
        print(f"scenario {sc.name}: {sc.description}".rstrip(": "))
        print(compare_table(out))
    if args.plot:
        for r in results.values():
            r.log.meta.update(_figure_meta(sc))
        files = plot_compare({a: r.log for a, r in results.items()}, args.plot, _event_marks(sc), sc.name)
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
    missing = [c for c in ("t_s", "pos_n", "pos_e", "pos_d") if c not in log.columns]
    if missing:
        raise CliError(f"{path}: not a pmrac-mav flight log (missing columns {', '.join(missing)})")
    if args.vehicle:
        from .config.vehicle import load_vehicle

        v = load_vehicle(args.vehicle)
        log.meta["thrust_max_n"] = f"{v.thrust_max_n:g}"
        log.meta["drag_lin_n_s_m"] = " ".join(f"{d:g}" for d in v.drag_lin_n_s_m)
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
    p.add_argument("--version", action="version", version=f"pmrac-mav {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    def common(sp):
        sp.add_argument("scenario", help="scenario: a bundled name (hover, thesis_rotor3_wind, ...; an unknown "
                        "name lists them) or a TOML file")
        sp.add_argument("--config", metavar="FILE", help="controller gains TOML (default: the scenario's, "
                        "else the built-in tuned defaults)")
        sp.add_argument("--parametrisation", choices=PARAMETRISATIONS,
                        help="attitude effectiveness parametrisation (default: from the config, symmetric)")
        sp.add_argument("--seed", type=int, help="override the scenario's RNG seed")
        sp.add_argument("--duration", type=float, metavar="S", help="simulate only the first S seconds")
        sp.add_argument("--json", action="store_true", help="print one JSON object")
        sp.add_argument("--plot", metavar="DIR", help="write PNG figures to DIR")
        sp.add_argument("-q", "--quiet", action="store_true", help="no progress lines on stderr")

    s = sub.add_parser("sim", help="in-process closed-loop flight of a scenario (no network)")
    common(s)
    s.add_argument("--controller", choices=ARCHITECTURES, default="hierarchical",
                   help="controller architecture (default: hierarchical)")
    s.add_argument("--log", metavar="FILE", help="write the flight log (.csv, .npz, or .ulg for "
                   "Flight Review / PlotJuggler)")
    s.add_argument("--fail-on-crash", action="store_true", help="exit status 1 if the vehicle crashed")
    s.set_defaults(func=cmd_sim)

    c = sub.add_parser("compare", help="baseline vs adaptive on one scenario: metrics table and ratios")
    common(c)
    c.add_argument("--adaptive", nargs="+", choices=("unified", "hierarchical"),
                   help="adaptive architectures to run (default: unified hierarchical)")
    c.add_argument("--markdown", action="store_true", help="print rows of the README results table")
    c.set_defaults(func=cmd_compare)

    pl = sub.add_parser("plot", help="figures from a flight log")
    pl.add_argument("log", help="flight log: 'sim --log' (.csv, .npz, .ulg), the companion's --log, "
                    "or the SITL's truth log")
    pl.add_argument("-o", "--out", required=True, metavar="DIR", help="output directory")
    pl.add_argument("--vehicle", metavar="NAME|FILE", help="vehicle for thrust limits and the true disturbance "
                    "when the log does not record them (e.g. px4_sih_quadx for a companion or truth log)")
    pl.set_defaults(func=cmd_plot)

    from .vehicle_cli import add_subcommands as add_vehicle  # gains, vehicle from-px4
    add_vehicle(sub)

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
    from sitl.px4_hil.cli import add_subcommand as add_px4sim  # PX4's external simulator (px4sim)
    add_px4sim(sub)
    return p


def _stdout_gone() -> int:
    """The reader of stdout went away (``| head``): stop quietly, without a second error at exit."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    return EXIT_OK


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except BrokenPipeError:  # --help | head
        return _stdout_gone()
    try:
        return int(args.func(args) or 0)
    except BrokenPipeError:
        return _stdout_gone()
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


if __name__ == "__main__":
    sys.exit(main())
