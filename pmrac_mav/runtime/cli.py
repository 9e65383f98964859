"""Command-line entry points of the MAVLink layer: ``sitl``, ``run``, ``inject``, ``profile``, ``fly``.

:func:`add_subcommands` registers them on the ``pmrac-mav`` parser; each
subparser sets ``func`` to a function ``(args) -> exit status`` that maps
one-to-one onto the library (:mod:`sitl.mavlink_vehicle`,
:mod:`pmrac_mav.runtime.companion`, :mod:`pmrac_mav.runtime.inject`,
:mod:`pmrac_mav.runtime.fly`).

Exit status: 0 success; 1 a runtime failure (no autopilot, a refused or
unanswered command), printed as one line; bad input (files, values) raises
``ValueError`` / ``ConfigError`` for the main program to report (status 2);
``run`` ends with 3 if its safety hold fired.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import json
import signal
import sys
import time
from pathlib import Path

EXIT_OK = 0
EXIT_FAIL = 1
EXIT_SAFETY_HOLD = 3

DEFAULT_VEHICLE_NAME = "px4_sih_quadx.toml"
DEFAULT_COMPANION_URL = "udpin:0.0.0.0:14540"
DEFAULT_GCS_URL = "udpout:127.0.0.1:18570"
"""Where ``inject`` / ``profile play`` connect: the SITL's local tool port (PX4 SITL's 18570), so they never
take 14550 from a ground station."""
OUTPUT_CHOICES = ("actuators-mavlink", "rates-mavlink", "actuators-dds")


def default_vehicle_path() -> Path:
    """The PX4 SIH quad-X vehicle file (repository checkout or installed package data)."""
    from ..resources import find_vehicle

    return find_vehicle()


def check_number(flag: str, value, lo: float | None = None, hi: float | None = None, *,
                 lo_open: bool = False) -> None:
    """One-line ValueError (exit 2) unless ``value`` is None or a finite number in range."""
    if value is None:
        return
    ok = isinstance(value, (int, float)) and math.isfinite(value)
    if ok and lo is not None:
        ok = value > lo if lo_open else value >= lo
    if ok and hi is not None:
        ok = value <= hi
    if not ok:
        lo_txt = "" if lo is None else (f"> {lo:g}" if lo_open else f">= {lo:g}")
        hi_txt = "" if hi is None else f"<= {hi:g}"
        rng = " and ".join(t for t in (lo_txt, hi_txt) if t)
        raise ValueError(f"{flag} must be a finite number{' ' + rng if rng else ''}, got {value!r}")


def check_writable(flag: str, path) -> None:
    """One-line ValueError (exit 2) if ``path`` cannot be written (checked before anything starts)."""
    if not path:
        return
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{flag} {path}: is a directory")
    existed = p.exists()
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        with p.open("a"):
            pass
    except OSError as exc:
        raise ValueError(f"{flag} {path}: cannot write: {exc.strerror or exc}") from None
    if not existed:
        try:
            p.unlink()
        except OSError:
            pass


def signing_key_of(args) -> bytes | None:
    """The key of ``--signing-key FILE`` (SigningError, a ValueError, on a bad file: exit 2)."""
    path = getattr(args, "signing_key", None)
    if not path:
        return None
    from ..link.signing import load_key

    return load_key(path)


def _add_signing(p) -> None:
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing: sign every frame, accept only frames signed with this key (file: 64 hex "
                        "digits, base64 of 32 bytes, or a passphrase as in MAVProxy 'signing setup'; mode 600)")


def peak_rss_mb() -> float | None:
    """Peak resident memory of this process (MB), None where ``resource`` is unavailable."""
    try:
        import resource
    except ImportError:
        return None
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024.0 if sys.platform != "darwin" else kb / (1024.0 * 1024.0)


def _fail(cmd: str, exc: BaseException) -> int:
    print(f"pmrac-mav {cmd}: error: {exc}", file=sys.stderr, flush=True)
    return EXIT_FAIL


def _run_injector(cmd: str, go, report) -> int:
    """Run the coroutine function ``go`` (an injector session); print ``report(result)`` or the
    one-line error of a refused injection or a dead link."""
    from .inject import InjectError

    try:
        result = asyncio.run(go())
    except (InjectError, OSError) as exc:
        return _fail(cmd, exc)
    print(report(result), file=sys.stderr, flush=True)
    return EXIT_OK


def _say(prefix: str, quiet: bool = False):
    if quiet:
        return lambda text: None
    return lambda text: print(f"{prefix}: {text}", file=sys.stderr, flush=True)


def _key_values(items, what: str, cast=float, lo: float | None = None, hi: float | None = None) -> dict:
    out = {}
    for item in items or ():
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ValueError(f"{what}: expected NAME=VALUE, got {item!r}")
        try:
            v = cast(value)
        except ValueError:
            raise ValueError(f"{what}: {name}: not a number: {value!r}") from None
        if lo is not None or hi is not None:
            check_number(f"{what} {name.strip()}", v, lo, hi)
        out[name.strip()] = v
    return out


MAX_STREAM_HZ = 2000.0
"""Highest stream rate ``sitl --rate`` accepts (the companion's inner loop asks for at most as much)."""


# --------------------------------------------------------------------------- sitl
def cmd_sitl(args) -> int:
    """Run the SITL vehicle until SIGINT/SIGTERM (or ``--duration`` of simulated time)."""
    from ..config.scenario import load_scenario
    from ..config.sensors import SensorsConfig
    from ..config.vehicle import load_vehicle
    from ..link.transport import parse_url
    from sitl.mavlink_vehicle import DEFAULT_RATES_HZ, SitlOptions, build_sitl, instance_system_id, instance_urls

    from dataclasses import replace

    # the DDS face carries the companion; by default MAVLink keeps only the tool port (inject, profile play)
    default_urls = instance_urls(args.instance)  # bad instance: one-line ValueError
    urls = args.connect or (list(default_urls) if args.dds_domain is None else [default_urls[2]])
    for u in urls:
        parse_url(u)  # bad URL: one-line ValueError
    check_number("--speed", args.speed, 0.0, 1000.0, lo_open=True)
    check_number("--duration", args.duration, 0.0)
    check_number("--lockstep-timeout", args.lockstep_timeout, 0.0, 3600.0, lo_open=True)
    check_number("--timeline-delay", args.timeline_delay, 0.0)
    check_writable("--log", args.log)
    check_writable("--stats", args.stats)
    key = signing_key_of(args)
    rates = _key_values(args.rate, "--rate", lo=0.0, hi=MAX_STREAM_HZ)
    unknown = set(rates) - set(DEFAULT_RATES_HZ)
    if unknown:
        raise ValueError(f"--rate: unknown stream {sorted(unknown)[0]} (known: {', '.join(DEFAULT_RATES_HZ)})")
    params = _key_values(args.param, "--param")
    opts = SitlOptions(rates_hz=rates, params=params, timeline_start=args.timeline_start,
                       system_id=instance_system_id(args.instance),
                       timeline_delay_s=args.timeline_delay, log_path=args.log,
                       actuator_group=args.actuator_group)
    say = _say("sitl", args.quiet)
    scenario = load_scenario(args.scenario) if args.scenario else None
    if scenario is not None and args.perfect_sensors:
        scenario = replace(scenario, sensors=SensorsConfig(enabled=False))
    vehicle = None
    if scenario is None:
        vehicle = load_vehicle(args.vehicle or default_vehicle_path())
    kwargs = dict(scenario=scenario, vehicle=vehicle, seed=args.seed, lockstep=args.lockstep,
                  lockstep_timeout_s=args.lockstep_timeout, options=opts, log=say,
                  sensors=SensorsConfig(enabled=False) if args.perfect_sensors else None)
    if args.dds_domain is not None:
        if not 0 <= args.dds_domain <= 232:
            raise ValueError(f"--dds-domain must be 0..232 (DDS domain id), got {args.dds_domain}")
        if key is not None:
            raise ValueError("--signing-key signs MAVLink; the DDS face is not MAVLink (use DDS Security or a "
                             "private network)")
        from pmrac_mav.link.dds import DdsUnavailable
        from sitl.dds_face import build_dds_sitl

        try:
            sitl = build_dds_sitl(**kwargs, domain_id=args.dds_domain)
        except DdsUnavailable as exc:
            raise ValueError(str(exc)) from None
    else:
        if key is not None:
            import inspect

            if "signing_key" not in inspect.signature(build_sitl).parameters:
                raise ValueError("--signing-key: this SITL build cannot sign MAVLink yet")
            kwargs["signing_key"] = key
        sitl = build_sitl(**kwargs)
    if not args.lockstep and args.speed != 1.0:
        sitl.clock.speed = args.speed
    try:
        sitl.open(urls)
    except OSError as exc:
        sitl.close()
        return _fail("sitl", f"cannot open a link: {exc.strerror or exc}")
    stop = lambda *_: sitl.stop()  # noqa: E731
    old = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    clock = f"lockstep (timeout {sitl.clock.timeout_s:g} s)" if args.lockstep else f"real time x{args.speed:g}"
    say(f"vehicle {sitl.vehicle.name}, {clock}, links {', '.join(urls)}"
        + (f", scenario {scenario.name}" if scenario else ""))
    try:
        sitl.run(duration_s=args.duration or None)
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
        sitl.close()
        lat = sitl.answer_latency_ms()
        if args.stats:
            Path(args.stats).parent.mkdir(parents=True, exist_ok=True)
            Path(args.stats).write_text(json.dumps({
                "t_s": sitl.t_s, "timeline_start_s": sitl.timeline_start_s, "latency_ms": lat,
                "lockstep_timeouts": getattr(sitl.clock, "timeouts", 0), "counters": dict(sitl.stats),
                "crashed": bool(sitl.plant.crashed), "peak_rss_mb": peak_rss_mb()}, indent=1) + "\n")
        timeouts = f" ({sitl.clock.timeouts} lockstep timeouts)" if args.lockstep else ""
        say(f"stopped at t = {sitl.t_s:.3f} s{timeouts}"
            + (f"; attitude sample -> setpoint {lat['n']} answers, p50 {lat['p50']:.3f} ms p99 {lat['p99']:.3f} ms"
               if lat else ""))
    return EXIT_OK


def _add_sitl(sub) -> None:
    from sitl.clock import DEFAULT_LOCKSTEP_TIMEOUT_S
    from sitl.mavlink_vehicle import DEFAULT_RATES_HZ, DEFAULT_URLS, PARAM_SPECS

    params = ", ".join(s.name for s in PARAM_SPECS)
    p = sub.add_parser(
        "sitl", help="start the PX4-like SITL vehicle (MAVLink endpoint around the simulated plant)",
        description="The simulated quadrotor behind a PX4-like MAVLink endpoint: MAVSDK, MAVProxy and "
                    "'pmrac-mav run' connect to it unchanged.",
        epilog=f"Parameters (PARAM_SET, live): {params}. Streams (--rate NAME=HZ): "
               + ", ".join(f"{k} {v:g}" for k, v in DEFAULT_RATES_HZ.items()) + " Hz.")
    p.add_argument("--connect", action="append", metavar="URL",
                   help=f"link (repeatable); default: {', '.join(DEFAULT_URLS)} "
                        "(the offboard/API port, the ground-station port and the local tool port, as PX4 SITL)")
    p.add_argument("-i", "--instance", type=int, default=0, metavar="N",
                   help="instance N like PX4 SITL: API port 14540+N, GCS 14550, local tool port 18570+N, "
                        "system id 1+N")
    p.add_argument("--lockstep", action="store_true",
                   help="advance physics only as the controller answers each attitude sample (deterministic, "
                        "faster than real time); default: real time")
    p.add_argument("--lockstep-timeout", type=float, default=DEFAULT_LOCKSTEP_TIMEOUT_S, metavar="S",
                   help=f"wall-clock wait for an answer before falling back to real time "
                        f"(default {DEFAULT_LOCKSTEP_TIMEOUT_S:g})")
    p.add_argument("--speed", type=float, default=1.0, metavar="X", help="real-time clock: simulate X times "
                   "faster than the wall clock (default 1)")
    p.add_argument("--scenario", metavar="FILE", help="scenario TOML: vehicle, sensors, seed, physics rate, "
                   "controller rates, timeline (played on the SITL clock)")
    p.add_argument("--vehicle", metavar="FILE",
                   help=f"vehicle TOML without a scenario (default {DEFAULT_VEHICLE_NAME})")
    p.add_argument("--seed", type=int, help="RNG seed (sensor noise, turbulence); default: the scenario's, else 0")
    p.add_argument("--perfect-sensors", action="store_true", help="no sensor noise or bias")
    p.add_argument("--timeline-start", choices=("arm", "boot"), default="arm",
                   help="scenario time 0 at the first arming (default) or at start")
    p.add_argument("--timeline-delay", type=float, default=0.0, metavar="S",
                   help="add S seconds to every event time")
    p.add_argument("--rate", action="append", metavar="NAME=HZ", help="default rate of a stream (0 = off)")
    p.add_argument("--param", action="append", metavar="NAME=VALUE", help="initial parameter value")
    p.add_argument("--actuator-group", type=int, default=0, help="SET_ACTUATOR_CONTROL_TARGET group accepted")
    p.add_argument("--log", metavar="FILE", help="truth log CSV (50 Hz of simulated time)")
    p.add_argument("--duration", type=float, default=0.0, metavar="S", help="stop after S s of simulated time")
    p.add_argument("--stats", metavar="FILE", help="write counters, answer latency and peak memory as JSON at exit")
    p.add_argument("--dds-domain", type=int, metavar="N", help="speak uXRCE-DDS (PX4's topics, a native DDS "
                   "participant in domain N) to the companion (needs the dds extra); MAVLink keeps only the "
                   "tool port 18570+instance for inject / profile play unless --connect says otherwise")
    _add_signing(p)
    p.add_argument("--quiet", action="store_true", help="no status lines on stderr")
    p.set_defaults(func=cmd_sitl)


# --------------------------------------------------------------------------- run
def build_companion(args):
    """(link, core) for ``run``: controller, reference, runtime settings and autopilot link from the flags."""
    from dataclasses import replace

    from ..config.controller import load_controller_config
    from ..config.scenario import load_scenario
    from ..config.vehicle import load_vehicle
    from ..controller import Controller
    from ..jit import is_cached
    from ..link.autopilot import MavlinkAutopilot
    from ..link.transport import PymavlinkTransport, parse_url
    from .. import __version__
    from .companion import CompanionCore, CompanionLog, flight_kernels, runtime_config_from_toml, warm_up

    for flag, path in (("--log", args.log), ("--ulog", args.ulog), ("--tlog", args.tlog), ("--stats", args.stats)):
        check_writable(flag, path)
    key = signing_key_of(args)
    output = args.output or "actuators-mavlink"
    if output not in OUTPUT_CHOICES:
        raise ValueError(f"--output must be one of {', '.join(OUTPUT_CHOICES)}, got {output!r}")
    if output == "actuators-dds":
        if key is not None:
            raise ValueError("--signing-key signs MAVLink; DDS needs DDS Security or a private network")
        if args.tlog:
            raise ValueError("--tlog records MAVLink traffic; there is none with --output actuators-dds")
    else:
        parse_url(args.connect)
    scenario = load_scenario(args.scenario) if args.scenario else None
    if args.vehicle:
        vehicle = load_vehicle(args.vehicle)
    elif scenario is not None:
        vehicle = scenario.vehicle
    else:
        vehicle = load_vehicle(default_vehicle_path())
    ctrl_path = args.config or (scenario.controller_path if scenario else None)
    ctrl_cfg = load_controller_config(ctrl_path)
    if args.parametrisation:
        ctrl_cfg = replace(ctrl_cfg, adaptive=replace(ctrl_cfg.adaptive, parametrisation=args.parametrisation))
    if args.loop_delay is not None:
        check_number("--loop-delay", args.loop_delay, 0.0, 0.1)
        ctrl_cfg = replace(ctrl_cfg, adaptive=replace(ctrl_cfg.adaptive, loop_delay_s=float(args.loop_delay)))
    if output == "rates-mavlink":
        from .companion import rates_controller_config

        ctrl_cfg = rates_controller_config(ctrl_cfg)
    overrides = dict(
        system_id=args.system_id, target_system=args.target_system, arm=args.arm or None,
        offboard=args.offboard or None, duration_s=args.duration, flight_duration_s=args.flight_duration,
        inner_hz=args.inner_hz, output=args.output,
        outer_hz=args.outer_hz, estimates_hz=args.estimates_hz, lockstep=args.lockstep or None,
        attitude_timeout_s=args.attitude_timeout, position_timeout_s=args.position_timeout,
        connect_timeout_s=args.connect_timeout, heartbeat_timeout_s=args.heartbeat_timeout,
        on_exit=args.on_exit, hover_alt_m=args.hover_alt,
        takeoff_s=args.takeoff, actuator_group=args.actuator_group, actuator_range=args.actuator_range,
        stream_before_offboard_s=args.stream_before_offboard)
    if scenario is not None:
        if args.inner_hz is None:
            overrides["inner_hz"] = scenario.controller_rates.inner_hz
        if args.outer_hz is None:
            overrides["outer_hz"] = scenario.controller_rates.outer_hz
        if args.takeoff is None:
            overrides["takeoff_s"] = scenario.reference.takeoff_s
    cfg = runtime_config_from_toml(args.runtime_config, **overrides)
    say = _say("run", args.quiet)
    controller = Controller(vehicle, ctrl_cfg, architecture=args.controller)
    # every kernel the controller needs, before connecting (a first flight must not compile after arming)
    if not all(is_cached(k) for k in flight_kernels()):
        say("compiling kernels (first run only, typically 15-60 s) ...")
    t_warm = time.perf_counter()
    warm_up(controller, scenario.reference if scenario else None)
    if time.perf_counter() - t_warm > 2.0:
        say(f"kernels ready in {time.perf_counter() - t_warm:.1f} s (cached for later runs)")
    log = None
    if args.log or args.ulog:
        log = CompanionLog(args.log, ulog=args.ulog, meta={
            "source": "pmrac-mav run", "pmrac_mav_version": __version__, "controller": args.controller,
            "vehicle": vehicle.name,
            "scenario": scenario.name if scenario else "companion", "connect": args.connect,
            "output": cfg.output, "inner_hz": cfg.inner_hz, "outer_hz": cfg.outer_hz,
            "note": "pos/vel/attitude are the autopilot's estimates; truth columns are NaN"})
    core = CompanionCore(controller, cfg, reference=scenario.reference if scenario else None, log=log, say=say)
    if cfg.output == "actuators-dds":
        from ..link.dds import DdsAutopilot

        iface = args.dds_interface if args.dds_interface != "" else None
        link = DdsAutopilot(domain_id=args.dds_domain, namespace=args.dds_namespace, interface=iface,
                            inner=args.dds_inner, rotor_xy=[(r.x_m, r.y_m) for r in vehicle.rotors],
                            system_id=cfg.system_id, component_id=cfg.component_id,
                            target_system=cfg.target_system)
        say(link.notes)
    else:
        transport = PymavlinkTransport(args.connect, source_system=cfg.system_id,
                                       source_component=cfg.component_id, tlog=args.tlog,
                                       connect_timeout_s=cfg.connect_timeout_s)
        if key is not None:
            transport.enable_signing(key)
        link = MavlinkAutopilot(transport, system_id=cfg.system_id, component_id=cfg.component_id,
                                target_system=cfg.target_system, actuator_group=cfg.actuator_group,
                                actuator_range=cfg.actuator_range)
    from .companion import layers_for

    say(f"pmrac-mav {__version__}, output {cfg.output}: on the companion: {', '.join(layers_for(cfg.output))}"
        + ("; PX4's rate loop and allocator close the inner loop, adaptive allocation off"
           if cfg.output == "rates-mavlink" else ""))
    return link, core


def link_figures(link) -> dict:
    """What the link dropped at its edge: signing counters, datagrams from foreign addresses."""
    tr = getattr(link, "transport", None)
    out = {}
    stats = getattr(tr, "signing_stats", None)
    if stats is not None:
        out["signing"] = stats.as_dict()
    if tr is not None and hasattr(tr, "foreign_datagrams"):
        out["foreign_datagrams"] = tr.foreign_datagrams
    return out


def cmd_run(args) -> int:
    """The companion flight controller process."""
    from .companion import Companion, CompanionError, ConnectionTimeout

    from .gc_pauses import GcPauses, freeze_heap

    link, core = build_companion(args)
    comp = Companion(link, core, handle_signals=True)
    freeze_heap()                        # start-up objects out of the collector's way (see gc_pauses)
    gc_pauses = GcPauses().install()
    try:
        result = asyncio.run(comp.run())
    except ConnectionTimeout as exc:
        diag = link.diagnose() if hasattr(link, "diagnose") else None
        return _fail("run", diag or exc)
    except (CompanionError, OSError) as exc:
        return _fail("run", exc)
    except RuntimeError as exc:  # the DDS link's typed errors (the dds extra is optional)
        if type(exc).__name__ == "DdsUnavailable":
            print(f"pmrac-mav run: error: {exc}", file=sys.stderr, flush=True)
            return 2
        if type(exc).__name__ == "DdsError":
            return _fail("run", exc)
        raise
    lat = result.latency_percentiles_ms()
    summary = {"reason": result.reason, "flew": result.flew, "safety_hold": result.safety_hold,
               "hold_reason": result.hold_reason, "output": result.output, "layers": result.layers,
               "counters": dict(result.counters), "latency_ms": lat, "sim_span_s": result.sim_span_s,
               "wall_span_s": result.wall_span_s, "realtime_factor": result.realtime_factor,
               "flight_sim_s": result.flight_sim_s, "flight_wall_s": result.flight_wall_s,
               "flight_realtime_factor": result.flight_realtime_factor, "t0_s": result.t0_s,
               "estimates_final": result.estimates, "peak_rss_mb": peak_rss_mb(), "gc": gc_pauses.as_dict(),
               **link_figures(link)}
    if "foreign_datagrams" in summary:  # dropped by the peer lock before any decoding or signature check
        summary["counters"]["foreign_address"] = summary["foreign_datagrams"]
    if args.stats:
        try:
            Path(args.stats).parent.mkdir(parents=True, exist_ok=True)
            Path(args.stats).write_text(json.dumps(summary, indent=1) + "\n")
        except OSError as exc:
            return _fail("run", f"--stats {args.stats}: {exc.strerror or exc}")
    if not args.quiet:
        lat_text = (f", telemetry->setpoint p50 {lat['p50']:.3f} ms p99 {lat['p99']:.3f} ms" if lat else "")
        rtf = result.realtime_factor
        print(f"run: {result.reason}; {result.counters.get('setpoints', 0)} setpoints, "
              f"{result.sim_span_s:.1f} s of autopilot time in {result.wall_span_s:.1f} s"
              + (f" ({rtf:.1f}x real time)" if rtf else "") + lat_text, file=sys.stderr, flush=True)
    return result.exit_status


def _add_run(sub) -> None:
    from ..config.controller import ARCHITECTURES, PARAMETRISATIONS
    from . import companion as C

    p = sub.add_parser(
        "run", help="the companion flight controller: connect to the autopilot and fly",
        description="Connect to a PX4(-like) autopilot over MAVLink, stream motor setpoints "
                    "(SET_ACTUATOR_CONTROL_TARGET), optionally switch to OFFBOARD and arm, take off to the "
                    "reference and track it with the chosen controller.",
        epilog="Exit status: 0 done, 1 connection/handshake failure, 2 bad input, 3 safety hold.")
    p.add_argument("--connect", default=DEFAULT_COMPANION_URL, metavar="URL",
                   help=f"autopilot link (default {DEFAULT_COMPANION_URL}; udpin/udpout/tcp/tcpin/serial)")
    p.add_argument("--controller", choices=ARCHITECTURES, default="hierarchical",
                   help="controller architecture (default hierarchical)")
    p.add_argument("--config", metavar="FILE", help="controller gains TOML (default: the scenario's, else built-in)")
    p.add_argument("--parametrisation", choices=PARAMETRISATIONS, help="attitude effectiveness parametrisation")
    p.add_argument("--scenario", metavar="FILE", help="take vehicle, reference, loop rates and take-off time "
                   "from a scenario file")
    p.add_argument("--vehicle", metavar="FILE",
                   help=f"vehicle TOML (default: the scenario's, else {DEFAULT_VEHICLE_NAME})")
    p.add_argument("--runtime-config", metavar="FILE", help="TOML with a [runtime] table (RuntimeConfig keys)")
    p.add_argument("--arm", action="store_true", help="arm after entering OFFBOARD")
    p.add_argument("--offboard", action="store_true", help="switch the autopilot to OFFBOARD after streaming")
    p.add_argument("--duration", type=float, metavar="S",
                   help="stop after S s of autopilot time from the first sample (default: until SIGINT/SIGTERM)")
    p.add_argument("--flight-duration", type=float, metavar="S",
                   help="stop after S s of reference (scenario) time from the start of the flight")
    p.add_argument("--on-exit", choices=("land", "hold", "none"), help="ask the autopilot to land (default), "
                   "hold or nothing when stopping")
    p.add_argument("--lockstep", action="store_true", help="the autopilot is a lockstep SITL: judge telemetry "
                   "staleness on message time (wall-clock limits 30x longer)")
    p.add_argument("--inner-hz", type=float, help=f"attitude sample rate requested (default {C.DEFAULT_INNER_HZ:g})")
    p.add_argument("--loop-delay", type=float, metavar="S",
                   help="latency from a motor command to its effect in the autopilot's telemetry, for the "
                        "predictors (overrides [adaptive] loop_delay_s; 0-0.1 s; see README 'Loop delay')")
    p.add_argument("--outer-hz", type=float, help=f"position sample rate requested (default {C.DEFAULT_OUTER_HZ:g})")
    p.add_argument("--estimates-hz", type=float, help=f"NAMED_VALUE_FLOAT estimates rate "
                   f"(default {C.DEFAULT_ESTIMATES_HZ:g}, 0 = off)")
    p.add_argument("--attitude-timeout", type=float, metavar="S",
                   help=f"attitude staleness limit (default {C.DEFAULT_ATTITUDE_TIMEOUT_S:g})")
    p.add_argument("--position-timeout", type=float, metavar="S",
                   help=f"position staleness limit (default {C.DEFAULT_POSITION_TIMEOUT_S:g})")
    p.add_argument("--connect-timeout", type=float, metavar="S",
                   help=f"wait for the autopilot (default {C.DEFAULT_CONNECT_TIMEOUT_S:g})")
    p.add_argument("--stream-before-offboard", type=float, metavar="S",
                   help=f"setpoint stream before asking for OFFBOARD (default {C.DEFAULT_STREAM_BEFORE_OFFBOARD_S:g})")
    p.add_argument("--hover-alt", type=float, metavar="M", help="without a scenario: hover this high above the "
                   f"take-off point (default {C.DEFAULT_HOVER_ALT_M:g})")
    p.add_argument("--takeoff", type=float, metavar="S", help=f"take-off climb time (default {C.DEFAULT_TAKEOFF_S:g})")
    p.add_argument("--heartbeat-timeout", type=float, metavar="S",
                   help=f"autopilot heartbeat lost this long = exit 1 (default {C.DEFAULT_HEARTBEAT_TIMEOUT_S:g})")
    p.add_argument("--output", metavar="MODE",
                   help="actuators-mavlink (default: per-motor SET_ACTUATOR_CONTROL_TARGET, PX4 <= v1.13), "
                        "rates-mavlink (SET_ATTITUDE_TARGET body rates + thrust: PX4's rate loop and allocator, "
                        "adaptive allocation off) or actuators-dds (per-motor actuator_motors over uXRCE-DDS)")
    p.add_argument("--dds-domain", type=int, default=0, metavar="N", help="DDS domain (PX4 UXRCE_DDS_DOM_ID, default 0)")
    p.add_argument("--dds-namespace", default="", metavar="NS", help="PX4 topic namespace (default none)")
    p.add_argument("--dds-interface", default="127.0.0.1", metavar="ADDR",
                   help="network interface for DDS (default 127.0.0.1; '' = leave CYCLONEDDS_URI alone)")
    p.add_argument("--dds-inner", choices=("auto", "odometry", "attitude", "imu"), default="auto",
                   help="inner-loop samples: auto (default: vehicle_attitude + vehicle_angular_velocity when PX4 "
                        "sends them, else vehicle_odometry), odometry, attitude, or imu (sensor_combined gyro "
                        "with propagated attitude)")
    _add_signing(p)
    p.add_argument("--system-id", type=int, help="our MAVLink system id (default 1, the vehicle's)")
    p.add_argument("--target-system", type=int, help="autopilot system id (default: the first heard)")
    p.add_argument("--actuator-group", type=int, help="SET_ACTUATOR_CONTROL_TARGET group_mlx (default 0)")
    p.add_argument("--actuator-range", choices=("unit", "symmetric"), help="controls 0..1 (default) or -1..1")
    p.add_argument("--log", metavar="FILE", help="controller log CSV (one row per outer step, flushed)")
    p.add_argument("--ulog", metavar="FILE", help="the controller log as ULog (PX4's format: Flight Review, "
                   "PlotJuggler, 'pmrac-mav plot'), with phase changes as log messages")
    p.add_argument("--tlog", metavar="FILE", help="telemetry log of all MAVLink traffic")
    p.add_argument("--stats", metavar="FILE", help="write counters and latency percentiles as JSON at exit")
    p.add_argument("--quiet", action="store_true", help="no status lines on stderr")
    p.set_defaults(func=cmd_run)


# --------------------------------------------------------------------------- inject / profile
def _check_inject_args(args) -> None:
    """Refuse out-of-range values before touching the link (one-line error, exit 2)."""
    def finite_in(name, v, lo, hi, unit=""):
        if v is not None and not (math.isfinite(v) and lo <= v <= hi):
            raise ValueError(f"{name} must be in [{lo:g}, {hi:g}]{unit}, got {v!r}")

    if args.what == "motor":
        if not 1 <= args.motor <= 4:
            raise ValueError(f"motor must be 1..4 (PX4 quad-X numbering), got {args.motor}")
        finite_in("--efficiency", args.efficiency, 0.0, 1.0)
    else:
        finite_in("--speed", args.speed, 0.0, 100.0, " m/s")
        finite_in("--from", args.from_deg, -360.0, 360.0, " deg")
        finite_in("--turb", args.turb, 0.0, 50.0, " m/s")
        finite_in("--tc", args.tc, 0.0, 3600.0, " s")
    check_number("--timeout", args.timeout, 0.0, 3600.0, lo_open=True)
    parse_url_or_fail(args.connect)


def parse_url_or_fail(url: str) -> None:
    from ..link.transport import parse_url

    parse_url(url)  # one-line ValueError


def cmd_inject(args) -> int:
    from .inject import make_injector

    async def go():
        if args.what == "motor":
            backend = args.backend if args.backend != "auto" else ("mavsdk" if args.efficiency is None else "pymavlink")
        else:
            backend = "pymavlink" if args.backend == "auto" else args.backend
        if key is not None and args.backend == "auto":
            backend = "pymavlink"  # MAVSDK's Python API cannot sign
        inj = make_injector(args.connect, backend, timeout_s=args.timeout, verbose=args.verbose, signing_key=key)
        async with inj:
            if args.what == "motor":
                if args.efficiency is not None:
                    await inj.motor_efficiency(args.motor, args.efficiency)
                    return f"motor {args.motor} efficiency {args.efficiency:g} (SIM_MOT{args.motor}_EFF)"
                await inj.motor_failure(args.motor, off=args.off)
                return f"motor {args.motor} {'off' if args.off else 'on'} (MAV_CMD_INJECT_FAILURE, {backend})"
            await inj.wind(args.speed, args.from_deg, args.turb, args.tc)
            return (f"wind {args.speed:g} m/s from {args.from_deg:g} deg"
                    + (f", turbulence {args.turb:g} m/s" if args.turb is not None else ""))

    _check_inject_args(args)
    key = signing_key_of(args)
    return _run_injector("inject", go, lambda done: f"inject: {done}")


def cmd_profile_play(args) -> int:
    from ..config.scenario import load_scenario
    from .inject import make_injector, play_profile

    check_number("--timeout", args.timeout, 0.0, 3600.0, lo_open=True)
    check_number("--delay", args.delay, 0.0, 1e6)
    parse_url_or_fail(args.connect)
    key = signing_key_of(args)
    sc = load_scenario(args.file)
    delay = args.delay if args.delay is not None else (0.0 if sc.initial.on_ground else sc.reference.takeoff_s)

    async def go():
        async with make_injector(args.connect, args.backend, timeout_s=args.timeout, verbose=args.verbose,
                                 signing_key=key) as inj:
            return await play_profile(sc.events, inj, start=args.start, delay_s=delay,
                                      say=_say("profile", args.quiet))

    return _run_injector("profile play", go,
                         lambda n: f"profile: {sc.name}: {len(sc.events)} events played, {n} updates sent")


def _add_connect(p, default, suppress: bool = False) -> None:
    p.add_argument("--connect", default=argparse.SUPPRESS if suppress else default, metavar="URL",
                   help=f"link to the vehicle (default {default}; MAVSDK-style URLs work too)")


def _add_inject(sub) -> None:
    from .inject import DEFAULT_TIMEOUT_S

    p = sub.add_parser("inject", help="one live fault or wind event over MAVLink",
                       description="Send one event: motor efficiency (PARAM_SET SIM_MOTn_EFF), motor off/on "
                                   "(MAV_CMD_INJECT_FAILURE) or wind (PARAM_SET SIM_WIND_*).")
    _add_connect(p, DEFAULT_GCS_URL)
    common = argparse.ArgumentParser(add_help=False)
    _add_connect(common, DEFAULT_GCS_URL, suppress=True)
    common.add_argument("--backend", choices=("auto", "pymavlink", "mavsdk"), default="auto",
                        help="auto: MAVSDK FailureAsync for off/on, pymavlink for parameters")
    common.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, metavar="S",
                        help=f"connection / answer timeout (default {DEFAULT_TIMEOUT_S:g})")
    common.add_argument("--verbose", action="store_true", help="show MAVSDK's own log")
    _add_signing(common)
    what = p.add_subparsers(dest="what", metavar="EVENT")
    what.required = True
    m = what.add_parser("motor", parents=[common], help="motor N --efficiency X | --off | --on")
    m.add_argument("motor", type=int, help="motor number 1..4 (PX4 quad-X)")
    g = m.add_mutually_exclusive_group(required=True)
    g.add_argument("--efficiency", type=float, metavar="X", help="efficiency lambda in [0, 1]")
    g.add_argument("--off", action="store_true", help="stop the motor (failure type OFF)")
    g.add_argument("--on", action="store_true", help="restore the motor (failure type OK)")
    w = what.add_parser("wind", parents=[common], help="wind --speed S --from DEG [--turb T]")
    w.add_argument("--speed", type=float, required=True, metavar="S", help="mean speed (m/s)")
    w.add_argument("--from", dest="from_deg", type=float, required=True, metavar="DEG",
                   help="direction the wind comes FROM (deg; 270 blows towards East)")
    w.add_argument("--turb", type=float, metavar="T", help="turbulence intensity (m/s)")
    w.add_argument("--tc", type=float, metavar="S", help="turbulence time constant (s)")
    p.set_defaults(func=cmd_inject)


def _add_profile(sub) -> None:
    from .inject import DEFAULT_TIMEOUT_S

    p = sub.add_parser("profile", help="fault/wind test profiles (a scenario's timeline) over MAVLink")
    what = p.add_subparsers(dest="action", metavar="ACTION")
    what.required = True
    pl = what.add_parser("play", help="play a scenario's timeline live",
                         description="Send a scenario's events at their times (vehicle clock) with "
                                     "MAV_CMD_INJECT_FAILURE and PARAM_SET; ramps and gusts as series of updates.")
    pl.add_argument("file", help="scenario TOML file")
    _add_connect(pl, DEFAULT_GCS_URL)
    pl.add_argument("--backend", choices=("pymavlink", "mavsdk"), default="pymavlink",
                    help="pymavlink (default; follows the vehicle clock) or mavsdk (wall clock)")
    pl.add_argument("--start", choices=("now", "arm"), default="now",
                    help="profile time 0 now (default) or when the vehicle is first armed")
    pl.add_argument("--delay", type=float, metavar="S", help="extra delay; default: the take-off time for "
                    "scenarios that start in hover (the vehicle climbs first), else 0")
    pl.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, metavar="S",
                    help=f"connection / answer timeout (default {DEFAULT_TIMEOUT_S:g})")
    pl.add_argument("--verbose", action="store_true", help="show MAVSDK's own log")
    _add_signing(pl)
    pl.add_argument("--quiet", action="store_true", help="no progress lines")
    pl.set_defaults(func=cmd_profile_play)


# --------------------------------------------------------------------------- fly
def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def cmd_fly(args) -> int:
    """SITL and companion as two processes over loopback UDP; fly the scenario; summary.

    SIGTERM ends the flight as Ctrl-C does: every process started is ended by its PID on the way
    out (``pmrac-mav: interrupted``, exit 130), none is left behind.
    """
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        return _cmd_fly(args)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _cmd_fly(args) -> int:
    from .fly import FlyError, fly, format_summary

    check_number("--duration", args.duration, 0.0, 1e6, lo_open=True)
    if args.log_dir:
        d = Path(args.log_dir)
        if d.exists() and not d.is_dir():
            raise ValueError(f"--log-dir {args.log_dir}: not a directory")
        check_writable("--log-dir", d / "truth.csv")
    signing_key_of(args)  # a bad key file: one line, exit 2, before anything starts
    if args.autopilot == "px4":
        return _fly_px4(args)
    if args.autopilot != "sitl":
        raise ValueError(f"--autopilot must be sitl or px4, got {args.autopilot!r}")
    if args.px4_estimator is not None:
        raise ValueError("--px4-estimator is for --autopilot px4 (PX4's EKF2 on this project's plant)")
    check_number("--loop-delay", args.loop_delay, 0.0, 0.1)
    run_args = () if args.loop_delay is None else ("--loop-delay", repr(float(args.loop_delay)))
    try:
        res = fly(args.scenario, controller=args.controller, lockstep=not args.realtime, log_dir=args.log_dir,
                  run_args=run_args,
                  duration_s=args.duration, seed=args.seed, perfect_sensors=args.perfect_sensors,
                  gcs_url=args.gcs, output=args.output or "actuators-mavlink", signing_key_file=args.signing_key,
                  say=_say("fly", args.quiet or args.json))
    except (FlyError, OSError) as exc:
        return _fail("fly", exc)
    print(json.dumps(res.summary) if args.json else format_summary(res.summary), flush=True)
    return EXIT_OK


def _fly_px4(args) -> int:
    """``fly --autopilot px4``: real PX4 SITL (PX4_SITL_DIR) with its own controllers on this project's
    plant (:func:`sitl.px4_hil.flight.fly_px4`); no companion."""
    if args.output:
        from .fly_px4 import fly_px4_command  # the companion through real PX4 on the plant

        return fly_px4_command(args)
    from ..config.scenario import load_scenario
    from ..resources import find_scenario

    if args.signing_key:
        raise ValueError("--autopilot px4 without --output flies PX4's own controllers: --signing-key does not apply")
    from sitl.px4_hil.flight import fly_px4
    from sitl.px4_hil.simulator import HilError

    sc = load_scenario(find_scenario(args.scenario))
    try:
        res = fly_px4(sc, seed=args.seed, hover_s=args.duration, estimator=args.px4_estimator or "gps",
                      say=_say("fly", args.quiet or args.json))
    except (HilError, OSError) as exc:
        return _fail("fly", exc)
    if args.json:
        print(json.dumps(res), flush=True)
    else:
        w = max(len(str(k)) for k in res) if res else 0
        print("\n".join(f"{k:<{w}}  {v}" for k, v in res.items()), flush=True)
    return EXIT_OK


def _add_fly(sub) -> None:
    from ..config.controller import ARCHITECTURES

    p = sub.add_parser(
        "fly", help="fly a scenario over MAVLink: the SITL and the companion as two processes",
        description="Start 'pmrac-mav sitl' with the scenario (its vehicle, sensors, seed and timeline) and "
                    "'pmrac-mav run' on one loopback UDP port, fly the scenario for its duration (lockstep "
                    "by default), stop both and print a summary: position error from the SITL's truth, "
                    "the adaptive estimates, real-time factor and latency.",
        epilog="Exit status: 0 done, 1 a process failed, 2 bad input.")
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--controller", choices=ARCHITECTURES, default="hierarchical",
                   help="controller architecture (default hierarchical)")
    p.add_argument("--realtime", action="store_true", help="real-time SITL clock (default: lockstep, as fast "
                   "as the two processes go)")
    p.add_argument("--log-dir", metavar="DIR", help="keep the logs here (truth.csv, companion.csv, *.out, "
                   "*_stats.json); default: a temporary directory, removed")
    p.add_argument("--duration", type=float, metavar="S", help="fly only the first S s of the scenario")
    p.add_argument("--seed", type=int, help="override the scenario's RNG seed")
    p.add_argument("--perfect-sensors", action="store_true", help="no sensor noise or bias")
    p.add_argument("--gcs", metavar="URL", help="also stream to a ground station, e.g. udpout:127.0.0.1:14550")
    p.add_argument("--output", metavar="MODE", help="actuators-mavlink (default), rates-mavlink or actuators-dds "
                   "(see 'pmrac-mav run --help')")
    p.add_argument("--autopilot", default="sitl", metavar="NAME",
                   help="sitl (default: the bundled PX4-like SITL and the companion) or px4 (real PX4 SITL from "
                        "PX4_SITL_DIR on this project's plant: PX4's own controllers, or with --output "
                        "actuators-dds|rates-mavlink the companion through PX4; MICROXRCE_AGENT for DDS)")
    from sitl.px4_hil.defaults import ESTIMATOR_SOURCES

    p.add_argument("--loop-delay", type=float, metavar="S",
                   help="the companion's loop delay for its predictors ('pmrac-mav run --loop-delay'; "
                        "default: the controller file's, with --autopilot px4 the one measured on that path)")
    p.add_argument("--px4-estimator", choices=ESTIMATOR_SOURCES, metavar="SOURCE",
                   help="--autopilot px4: what PX4's EKF2 fuses for position: gps (default, PX4's EKF2 defaults), "
                        "gps-matched (EKF2's GPS/baro noise floors set to the plant's sensors) or vision (the plant "
                        "sends motion-capture position fixes, GPS fusion off)")
    _add_signing(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=cmd_fly)


def add_subcommands(subparsers) -> None:
    """Register ``sitl``, ``run``, ``inject``, ``profile`` and ``fly`` on the ``pmrac-mav`` parser."""
    _add_sitl(subparsers)
    _add_run(subparsers)
    _add_inject(subparsers)
    _add_profile(subparsers)
    _add_fly(subparsers)
