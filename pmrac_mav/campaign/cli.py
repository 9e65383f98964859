"""``pmrac-mav campaign``: run, resume, report, re-fly and benchmark Monte-Carlo campaigns.

    pmrac-mav campaign SPEC.toml [--out DIR] [--workers N | --scheduler tcp://HOST:8786] [--resume]
    pmrac-mav campaign report DIR
    pmrac-mav campaign fly SPEC.toml --draw N [--controller X] [--json] [--write-scenario FILE]
    pmrac-mav campaign --bench [SPEC.toml] [--json] [--full] [--tradeoff]
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2
USAGE = """\
pmrac-mav campaign SPEC.toml [--out DIR] [--workers N | --scheduler tcp://HOST:PORT] [--resume]
       pmrac-mav campaign report DIR
       pmrac-mav campaign fly SPEC.toml --draw N [--controller X] [--json] [--write-scenario FILE]
       pmrac-mav campaign --bench [SPEC.toml] [--json] [--full] [--tradeoff]"""


def _usage_error(msg: str):
    from ..cli import CliError

    return CliError(msg)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, like every other pmrac-mav error
        raise _usage_error(f"campaign: {message} (usage: {self.usage_line})")


def _parser(kind: str) -> _Parser:
    p = _Parser(prog={"run": "pmrac-mav campaign", "bench": "pmrac-mav campaign --bench"}.get(kind, f"pmrac-mav campaign {kind}"), add_help=True,
                description="Monte-Carlo campaigns of fault/wind flights.")
    p.usage_line = USAGE.splitlines()[{"run": 0, "report": 1, "fly": 2, "bench": 3}[kind]].strip()
    if kind == "run":
        p.add_argument("spec", help="campaign spec TOML (configs/campaigns/...)")
        p.add_argument("--out", metavar="DIR", help="results directory (default: runs/<campaign name>)")
        p.add_argument("--workers", type=int, metavar="N", help="local worker processes (default: all cores)")
        p.add_argument("--scheduler", metavar="ADDRESS", help="Dask distributed scheduler, tcp://HOST:PORT")
        p.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                       help="seconds to wait for the scheduler and its first worker (default 10)")
        p.add_argument("--resume", action="store_true", help="fly only the flights missing from DIR")
        p.add_argument("--chunk", type=int, metavar="FLIGHTS", help="flights per chunk (default: about 2 s "
                       "of compute each)")
        p.add_argument("--quiet", action="store_true", help="no progress bar")
    elif kind == "report":
        p.add_argument("dir", help="campaign results directory")
        p.add_argument("--worst", type=int, default=5, metavar="K", help="worst draws listed per controller")
    elif kind == "fly":
        p.add_argument("spec", help="campaign spec TOML")
        p.add_argument("--draw", type=int, required=True, metavar="N", help="draw index (0-based)")
        p.add_argument("--controller", default="hierarchical", help="controller architecture")
        p.add_argument("--json", action="store_true", help="print the row as one JSON object")
        p.add_argument("--write-scenario", metavar="FILE",
                       help="also write the draw as a scenario file for 'pmrac-mav sim'")
    else:
        p.add_argument("spec", nargs="?", help="spec to benchmark (default: the bundled thesis envelope)")
        p.add_argument("--json", action="store_true", help="print one JSON object")
        p.add_argument("--full", action="store_true", help="also fly the whole spec (1000 draws x 3 "
                       "controllers for the thesis envelope) on 2 local workers and time it")
        p.add_argument("--draws", type=int, default=40, help="draws of the timed runs (default 40)")
        p.add_argument("--rounds", type=int, default=3, help="interleaved rounds, the best counts (default 3)")
        p.add_argument("--no-dask", action="store_true", help="skip the Dask measurement")
        p.add_argument("--tradeoff", action="store_true", help="also fly the flights saved per chunk only and "
                       "as one flight per chunk (the cost of each way of persisting)")
    return p


def _need_extras(*mods):
    missing = []
    for m in mods:
        try:
            __import__(m)
        except ImportError:
            missing.append(m)
    if missing:
        raise _usage_error(f"campaigns need {', '.join(missing)}: pip install 'pmrac-mav[campaign]'")


def _spec(path):
    from .spec import load_spec

    return load_spec(path)


def cmd_run(a) -> int:
    from . import execute as ex

    spec = _spec(a.spec)
    _need_extras("pyarrow")
    if a.scheduler and a.workers is not None:
        raise _usage_error("campaign: give --workers or --scheduler, not both")
    if a.workers is not None and not 1 <= a.workers <= 4096:
        raise _usage_error(f"campaign: --workers must be in [1, 4096], got {a.workers}")
    if a.chunk is not None and not 1 <= a.chunk <= 100000:
        raise _usage_error(f"campaign: --chunk must be in [1, 100000], got {a.chunk}")
    if a.scheduler and not re.fullmatch(r"(tcp|tls)://[^\s:/]+:\d{1,5}", a.scheduler):
        raise _usage_error(f"campaign: --scheduler {a.scheduler!r}: expected tcp://HOST:PORT")
    out = Path(a.out) if a.out else Path("runs") / spec.name
    try:
        ex.check_out(spec, out, a.resume)
    except (FileExistsError, ValueError) as exc:
        raise _usage_error(str(exc)) from None
    if a.resume and ex.store.read_manifest(out) is not None:
        if not ex.missing_flights(spec, ex.store.done_flights(out)):
            print(f"{out}: all {spec.n_flights} flights already done; report: pmrac-mav campaign report {out}")
            return EXIT_OK
    if a.scheduler:
        _need_extras("distributed")
        try:
            backend = ex.DaskBackend(spec, a.scheduler, a.connect_timeout)
        except ex.SchedulerUnreachable as exc:
            print(f"pmrac-mav: error: {exc}", file=sys.stderr)
            return EXIT_FAIL
    else:
        try:
            backend = ex.LocalBackend(spec, a.workers or ex.default_workers())
        except RuntimeError as exc:
            print(f"pmrac-mav: error: {exc}", file=sys.stderr)
            return EXIT_FAIL
    try:
        todo, before = ex.prepare_out(spec, out, a.resume)
    except (FileExistsError, ValueError) as exc:
        backend.close(cancel=True)
        raise _usage_error(str(exc)) from None
    except OSError as exc:
        backend.close(cancel=True)
        raise _usage_error(f"cannot write the results to {out}: {exc.strerror or exc}") from None
    print(f"campaign {spec.name}: {spec.n_draws} draws x {len(spec.controllers)} controllers = "
          f"{spec.n_flights} flights, {len(todo)} to fly ({before} already in {out}); {backend.description} "
          f"(ready in {backend.startup_s:.1f} s)",
          file=sys.stderr)
    try:
        st = ex.run(spec, out, backend, todo, chunk_flights=a.chunk, quiet=a.quiet, already=before)
    except KeyboardInterrupt:
        done = len(ex.store.done_flights(out))
        print(f"pmrac-mav: interrupted: {done} flights saved in {out}; finish with "
              f"'pmrac-mav campaign {a.spec} --out {out} --resume'", file=sys.stderr)
        return 130
    except Exception as exc:  # a dead worker pool or cluster: what finished is on disk
        from concurrent.futures.process import BrokenProcessPool

        kind = "a worker process died" if isinstance(exc, BrokenProcessPool) else type(exc).__name__
        msg = " ".join(str(exc).split())[:200]
        print(f"pmrac-mav: error: {kind}: {msg}; the finished flights are saved in {out}, "
              f"finish with --resume", file=sys.stderr)
        return EXIT_FAIL
    backend.close()
    rate = st.flights_done / st.wall_s if st.wall_s > 0 else float("nan")
    share = st.scheduling_share
    print(f"{st.flights_done} flights in {st.wall_s:.1f} s ({rate:.1f} flights/s, {st.chunks} chunks, "
          f"{len(st.worker_names)} workers"
          + (f", scheduling/I-O/idle {100 * share:.1f} % of worker time" if share is not None else "")
          + (f", {st.errors} flights failed with an error" if st.errors else "")
          + (f"; each flight journaled {1e3 * sorted(st.persist_latency_s)[len(st.persist_latency_s) // 2]:.0f} ms "
             f"after it ended (median)" if st.persist_latency_s else "")
          + f"); results in {out}/results; report: pmrac-mav campaign report {out}")
    return EXIT_FAIL if st.errors else EXIT_OK


def cmd_report(a) -> int:
    from .report import write_report

    _need_extras("pyarrow")
    d = Path(a.dir)
    try:
        md, figs = write_report(d, worst=a.worst)
    except ValueError as exc:
        raise _usage_error(str(exc)) from None
    print(md)
    for f in figs:
        print(f)
    return EXIT_OK


def cmd_fly(a) -> int:
    from ..config.controller import ARCHITECTURES
    from .execute import fly
    from .spec import scenario_toml

    spec = _spec(a.spec)
    if a.controller not in ARCHITECTURES:
        raise _usage_error(f"campaign fly: --controller {a.controller!r} is not one of {', '.join(ARCHITECTURES)}")
    if not 0 <= a.draw < spec.n_draws:
        raise _usage_error(f"campaign fly: --draw {a.draw} out of range [0, {spec.n_draws - 1}]")
    if a.write_scenario:
        p = Path(a.write_scenario)
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(scenario_toml(spec, a.draw), encoding="utf-8")
        except OSError as exc:
            raise _usage_error(f"cannot write {p}: {exc.strerror}") from None
    row = fly(spec, a.draw, a.controller)
    if a.json:
        print(json.dumps(row))
    else:
        keys = [k for k in ("draw", "controller", "fault_rotor", "efficiency", "fault_time_s", "wind_speed_m_s",
                            "wind_from_deg", "wind_time_s", "wind_turbulence_m_s", "payload_kg", "vehicle", "seed",
                            "crashed", "crash_reason", "success", "pos_err_peak_m", "pos_err_rms_m",
                            "post_event_peak_m", "settle_s", "lambda_hat_final", "error") if k in row]
        w = max(len(k) for k in keys)
        for k in keys:
            print(f"{k:<{w}}  {row[k]}")
        if a.write_scenario:
            print(f"{'scenario':<{w}}  {a.write_scenario}  (pmrac-mav sim {a.write_scenario} --controller "
                  f"{a.controller}" + (f" --parametrisation {spec.parametrisation}" if spec.parametrisation
                                       else "") + ")")
    return EXIT_FAIL if row.get("error") else EXIT_OK


def cmd_bench(a) -> int:
    from .bench import format_bench, run_bench

    _need_extras("pyarrow")
    if not 1 <= a.rounds <= 100 or not 1 <= a.draws <= 100000:
        raise _usage_error("campaign --bench: --rounds must be in [1, 100] and --draws in [1, 100000]")
    res = run_bench(a.spec, draws=a.draws, dask=not a.no_dask, full=a.full, rounds=a.rounds, tradeoff=a.tradeoff)
    print(json.dumps(res) if a.json else format_bench(res))
    return EXIT_OK


def cmd_campaign(args) -> int:
    argv = list(args.campaign_args)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: " + USAGE + "\n\n" + __doc__.split("\n\n")[0] +
              "\nEach form has its own --help (e.g. pmrac-mav campaign report --help, "
              "pmrac-mav campaign x.toml --help).")
        return EXIT_OK if argv else EXIT_USAGE
    if argv[0] == "report":
        return cmd_report(_parser("report").parse_args(argv[1:]))
    if argv[0] == "fly":
        return cmd_fly(_parser("fly").parse_args(argv[1:]))
    if "--bench" in argv:
        argv.remove("--bench")
        return cmd_bench(_parser("bench").parse_args(argv))
    return cmd_run(_parser("run").parse_args(argv))


class _PassThrough(argparse.ArgumentParser):
    """Hands every argument after ``campaign`` to :func:`cmd_campaign` (which has three forms)."""

    def parse_known_args(self, args=None, namespace=None):
        ns = namespace if namespace is not None else argparse.Namespace()
        ns.campaign_args = list(args or [])
        ns.func = cmd_campaign
        return ns, []


def add_subcommand(sub) -> None:
    c = sub.add_parser("campaign", add_help=False, usage=USAGE,
                       help="Monte-Carlo campaigns: fault/wind draws x controllers, local or on Dask")
    c.__class__ = _PassThrough
